"""Assembly and solution of the per-task covariance-steering SDPs (docs/method.md sections 3-4, S-6 to S-13).

Task ``i`` owns the torque ``δu_{i,τ} = Z_{i,τ}(v_{i,τ} + Σ_{s≤τ} L_i(τ,s) ζ_s)`` (S-6). With the fixed
higher-priority policies inside a *base* closed loop (state factor ``X^0``, mean ``x̄^0``) the stacked joint
state is affine in the task's variables::

    X(𝐋_i) = X^0 + ℬ 𝒵_i 𝐋_i,     x̄(𝐯_i) = x̄^0 + ℬ 𝒵_i 𝐯_i                                       (S-8)

and every task output is a row selection of it: ``F_{j,τ} = G_{j,τ} X_τ``. Column ``c`` of ``X`` depends
only on column ``c`` of ``𝐋_i``, whose free entries are the row blocks ``τ ≥ τ_c`` (``τ_c`` = stage at
which ``ζ``'s column ``c`` is revealed): only these causal entries are decision variables.

The SDP (S-9)-(S-12) is written straight into a :class:`~hccbench.conic.ConicProblem`:

* cost: ``J = ‖𝓡_x^{1/2} m‖² + ‖𝓡_x^{1/2} F‖_F² + ‖𝓡_u^{1/2} U^m‖² + ‖𝓡_u^{1/2} U‖_F²``. It is separable by
  columns of ``ζ``, so its Hessian in the free entries is block diagonal with one block of size
  ``p(N − τ_c)`` per column (``cost_form="hessian"``, default: 263k nonzeros for the DIPC task 1 at N = 30).
  Alternatively (``cost_form="aux"``) every variable-dependent entry of the four affine expressions gets an
  auxiliary variable ``t = s·(affine)`` (zero-cone rows) with ``P = 2I`` on ``t``. Entries that depend on no
  variable (e.g. the τ = 0 state term) go to ``offset``. ``s = 1/√scale`` with ``scale = max(1, J(0))``
  conditions the objective (docs/method.md section 11); the reported ``J`` is recomputed from the dense policy.
* terminal (S-11): ``[Σ̂ − D Dᵀ, F_var; F_varᵀ, I] ⪰ 0`` where ``F_var`` are the columns of
  ``S^pos F_{i,N}`` that depend on variables and ``D`` the constant ones (the latest noise), which is the
  same constraint ``S^pos F F ᵀ S^posᵀ ⪯ Σ̂`` with a smaller cone; a 1-D bound is the SOC
  ``‖F_var‖ ≤ √(Σ̂ − ‖D‖²)``.
* chance (S-12)/(S-13): the same form with ``Σ̂ = c_i I``, ``c_i = ε_i²/χ²_{d_i}(η_i)``, or the
  Markov/trace SOC ``‖F_var‖_F ≤ √((1−η)ε² − ‖D‖_F²)``; imposed by constraint generation.
  Every bound is written in its own units (``Σ̂^{-1/2} F``, bound ``I``), which Clarabel needs.
* preservation (§3.5): the terminal and chance constraints of every higher task ``j < i`` written with
  ``F_j(𝐋_i)``, and ``S^pos m_{j,N}`` kept unchanged.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
import scipy.sparse as sp

from hccbench import conic
from hccbench.conic import Cone, ConicProblem, SDPSolver
from hccbench.controller import TaskPrediction
from hccbench.errors import UsageError
from hccbench.hcc.chi import chance_radii, chi2_quantile
from hccbench.hcc.lifting import HCCModel, LiftedModel, TaskModel
from hccbench.hcc.torque import TorqueLimits, level_factor, reference_violation
from hccbench.sim import psd_factor

if TYPE_CHECKING:
    from hccbench.taskfile import TaskSpec, TaskStack

# Statuses a task solve may end with and still be used by the lower tasks.
ACCEPTED = (conic.OPTIMAL, conic.INACCURATE)
# Native settings of the first attempt on a preserve-constrained SDP (tasks i >= 2), per back-end name (explicit
# settings of the back-end instance win). Clarabel: equilibration off (docs/method-notes.md item 5: the failures
# of the preserve-constrained task 2 are in its equilibration, and the retry ladder tried this first after a
# failed attempt); measured on the DIPC paper scenario, N = 30, chance on: task 2 without the failed attempt
# (about 2.5 s CPU less), objectives equal to 1e-6. (Task 1 also gained, 18 -> 13 iterations, but its solution
# then differed at the 1e-5 level that tests/test_hcc_sdp.py's Markov-residual check resolves: left as it was.)
FIRST_SETTINGS: dict[str, dict[str, Any]] = {"clarabel": {"equilibrate_enable": False}}


def first_attempt(solver: SDPSolver) -> SDPSolver:
    """The back-end with :data:`FIRST_SETTINGS` added (an explicit setting of ``solver`` wins)."""
    extra = FIRST_SETTINGS.get(solver.name, {})
    if not extra or all(k in solver.settings for k in extra):
        return solver
    return type(solver)(solver.option, **{**extra, **solver.settings})


# Extra option keys of solve_stack beyond stack.hcc.
EXTRA_OPTIONS = {
    "cost_scale": "objective divisor (default max(1, J at zero))",
    "cg_tol": "relative tolerance of a violated chance stage (default 1e-6)",
    "max_rounds": "constraint-generation rounds per task (default N + 1)",
    "accept_tol": "residual tolerance (x data scale) for accepting an inaccurate point (default 1e-5)",
    "cost_form": "'hessian' (block-diagonal P, default) or 'aux' (auxiliary variables, diagonal P)",
    "chance_margin": "factor on the own chance bound c_i when preserving (default: margin)",
    "warm_start": "warm-start each constraint-generation round from the previous one on back-ends that support it "
    "(SCS; default true)",
    "chance_start": "initial chance stages per task, {task: {constrained task: [stages]}} (e.g. predicted by "
    "hccbench.hcc.riccati_dual.predict_active_stages) for the own task and added to a preserved task's (default: "
    "none for the own task, the higher task's final stages for a preserved one)",
}


def _sdp_kwargs(opts: dict[str, Any]) -> dict[str, Any]:
    """Keyword arguments of :func:`solve_sdp` from resolved options (None: the default)."""
    keys = ("cost_scale", "cg_tol", "max_rounds", "accept_tol", "cost_form", "warm_start")
    return {k: opts[k] for k in keys if opts.get(k) is not None}


def _json(x: Any) -> Any:
    """JSON-ready copy: arrays to (nested) lists, numpy scalars to Python scalars."""
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, dict):
        return {str(k): _json(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_json(v) for v in x]
    return x


# ============================================================================================ closed loops
@dataclass
class ClosedLoop:
    """An affine causal policy on the linear model: ``δu = K δx + ff + 𝐋 ζ`` (lifted on ``A + B K``).

    Attributes:
        lifted: Lifted model on ``A + B K`` (``K = lifted.K``).
        ff: (nN,) stacked feedforward torque.
        Lz: (nN, r) stacked causal disturbance feedback (torque per unit ``ζ``).
        mu0: (2n,) initial mean deviation.
    """

    lifted: LiftedModel
    ff: np.ndarray
    Lz: np.ndarray
    mu0: np.ndarray

    def state_factor(self) -> np.ndarray:
        """``X = 𝒜_ζ + ℬ 𝐋`` (2n(N+1) x r): ``Cov(δx_τ) = X_τ X_τᵀ``."""
        return self.lifted.calAz + self.lifted.calB @ self.Lz

    def state_mean(self) -> np.ndarray:
        """``x̄ = 𝒜 μ_{δ0} + ℬ ff`` (2n(N+1),)."""
        return self.lifted.calA @ self.mu0 + self.lifted.calB @ self.ff

    def torque_factor(self) -> np.ndarray:
        """``U = 𝒦 X + 𝐋`` (nN x r): the total torque deviation factor."""
        return self.lifted.calK @ self.state_factor() + self.Lz

    def torque_mean(self) -> np.ndarray:
        """``ū = 𝒦 x̄ + ff`` (nN,)."""
        return self.lifted.calK @ self.state_mean() + self.ff


def stage_rows(X: np.ndarray, t: int, size: int) -> np.ndarray:
    """Rows of stage ``t`` of a stacked array whose stages have ``size`` rows."""
    return X[t * size : (t + 1) * size]


def markov_gains(loop: ClosedLoop, rcond: float = 1e-10) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Markov state-feedback realisation ``δu_τ = K_τ δx_τ + k_τ`` of a closed loop (docs/method.md section 5).

    ``K_τ = Cov(δu_τ, δx_τ) Cov(δx_τ)^+ = U_τ X_τ^+`` and ``k_τ = ū_τ − K_τ x̄_τ`` (exact means).

    Returns:
        ``K`` (N, n, 2n), ``k`` (N, n) and the relative residual ``‖U_τ − K_τ X_τ‖_F / ‖U_τ‖_F`` per stage
        (N,): zero iff ``Cov(δu_τ | δx_τ) = 0``, i.e. iff the Markov realisation reproduces the loop.
    """
    N, n, nx = loop.lifted.K.shape
    X, U = loop.state_factor(), loop.torque_factor()
    xb, ub = loop.state_mean(), loop.torque_mean()
    K = np.empty((N, n, nx))
    k = np.empty((N, n))
    res = np.empty(N)
    for t in range(N):
        Xt, Ut = stage_rows(X, t, nx), stage_rows(U, t, n)
        K[t] = Ut @ np.linalg.pinv(Xt, rcond=rcond)
        k[t] = stage_rows(ub, t, n) - K[t] @ stage_rows(xb, t, nx)
        nu = np.linalg.norm(Ut)
        res[t] = np.linalg.norm(Ut - K[t] @ Xt) / nu if nu > 0 else 0.0
    return K, k, res


# ============================================================================================ SDP data
@dataclass
class SDPBlock:
    """One task's part of an SDP (its own constraints/cost, or a preserved higher task).

    Attributes:
        name: Task name.
        task: Task index (priority order, 0-based).
        role: ``"own"`` or ``"preserve"``.
        G: (N+1, d, 2n) output Jacobians.
        Spos: (n_i, d) position selector.
        Rx_root: (k, d) with ``Rx_rootᵀ Rx_root = R_x``; None: not costed.
        terminal_bound: (n_i, n_i) bound ``Σ̂`` of (S-11) (``margin · Σ^d`` or ``Σ^d``), None: none.
        mean_target: (n_i,) right-hand side of (S-10) in deviation coordinates; None with role
            ``"preserve"`` keeps ``S^pos m_N`` unchanged.
        chance_kind: ``"lmax"``, ``"trace"`` or ``"off"``.
        chance_sel: (d_c, d) selector of the chance-constrained components.
        chance_bound: ``c_i`` (lmax) or ``(1−η)ε²`` (trace).
        chance_candidates: Stages checked by constraint generation.
        chance_initial: Stages imposed from the first round.
    """

    name: str
    task: int
    role: str
    G: np.ndarray
    Spos: np.ndarray
    Rx_root: np.ndarray | None
    terminal_bound: np.ndarray | None
    mean_target: np.ndarray | None
    chance_kind: str = "off"
    chance_sel: np.ndarray | None = None
    chance_bound: float = math.inf
    chance_candidates: tuple[int, ...] = ()
    chance_initial: tuple[int, ...] = ()


@dataclass
class TorqueData:
    """Torque chance constraints (T-1) of one task SDP (:mod:`hccbench.hcc.torque`).

    The *total* torque deviation of the levels solved so far is affine in the task's variables: factor
    ``T0 + Tv 𝐋`` (nN x r) and mean ``t0 + Tv 𝐯`` (``Tv = 𝒦ℬ𝒵 + 𝒵``, the base loop's feedback reacting to
    the task's own torque, plus that torque); stage ``τ``, joint ``j`` is row ``τ n + j``.

    Attributes:
        lim: Bounds, reference torques and ``η``.
        kappa: Share ``κ`` of the stochastic room this level may use (:func:`hccbench.hcc.torque.level_factor`).
        T0: (nN, r) base torque factor.
        t0: (nN,) base torque mean deviation.
        Tv: (nN, P) torque per unit of the task's stacked variables.
        initial: ``(τ, j)`` pairs imposed from the first round (those a higher level had to impose).
    """

    lim: TorqueLimits
    kappa: float
    T0: np.ndarray
    t0: np.ndarray
    Tv: np.ndarray
    initial: tuple[tuple[int, int], ...] = ()


@dataclass
class SDPData:
    """Everything one SDP needs, independent of the back-end.

    Attributes:
        name: Label.
        N: Horizon.
        n: Joints.
        col_stage: (r,) stage at which each column of ``ζ`` is revealed.
        X0: (2n(N+1), r) base state factor.
        xbar0: (2n(N+1),) base state mean.
        BZ: (2n(N+1), P) ``ℬ 𝒵``: stacked state per unit of the task's stacked variables.
        pofs: (N+1,) row offsets of the stage blocks of ``𝐋`` (``P = pofs[N]``).
        U0: (nN, r) base torque factor charged to the task's cost.
        Ubar0: (nN,) its mean.
        Uv: (nN, P) charged torque per unit of the task's variables.
        Ru_root: (k, n) with ``Ru_rootᵀ Ru_root = R_u``.
        blocks: Task blocks.
        torque: Torque chance constraints on the total torque of the levels so far (None: no limits).
    """

    name: str
    N: int
    n: int
    col_stage: np.ndarray
    X0: np.ndarray
    xbar0: np.ndarray
    BZ: np.ndarray
    pofs: np.ndarray
    U0: np.ndarray
    Ubar0: np.ndarray
    Uv: np.ndarray
    Ru_root: np.ndarray
    blocks: list[SDPBlock]
    torque: TorqueData | None = None

    @property
    def P(self) -> int:
        """Rows of ``𝐋`` (= length of ``𝐯``)."""
        return int(self.pofs[-1])

    @property
    def r(self) -> int:
        """Columns of ``ζ``."""
        return int(self.col_stage.shape[0])

    @property
    def col_start(self) -> np.ndarray:
        """First variable row of each column of ``𝐋``: ``pofs[τ_c]`` (r,)."""
        return self.pofs[np.minimum(self.col_stage, self.N)]

    @property
    def l_offsets(self) -> np.ndarray:
        """Offsets of each column's free entries inside the ``l`` vector (r+1,)."""
        counts = self.P - self.col_start
        return np.concatenate([[0], np.cumsum(counts)])

    def unpack(self, lvec: np.ndarray) -> np.ndarray:
        """Dense causal ``𝐋`` (P x r) from the vector of free entries."""
        L = np.zeros((self.P, self.r))
        off, st = self.l_offsets, self.col_start
        for c in range(self.r):
            L[st[c] :, c] = lvec[off[c] : off[c + 1]]
        return L

    def pack(self, L: np.ndarray) -> np.ndarray:
        """Vector of free entries of a causal ``𝐋`` (P x r) (entries above the causal boundary ignored)."""
        st = self.col_start
        return np.concatenate([L[st[c] :, c] for c in range(self.r)]) if self.r else np.zeros(0)


def _block_rows(mats: Sequence[np.ndarray]) -> np.ndarray:
    """Block-diagonal matrix of per-stage row operators."""
    from hccbench.hcc.lifting import block_diag_stages

    return block_diag_stages(list(mats))


def cost_operators(data: SDPData) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """The affine expressions whose squared norms make (S-9).

    Returns:
        Triples ``(O0, o0, Ov)``: the expression is ``O0 + Ov 𝐋`` (factor part, R x r) and ``o0 + Ov 𝐯``
        (mean part, R,).
    """
    ops = []
    for blk in data.blocks:
        if blk.Rx_root is None:
            continue
        R = _block_rows([blk.Rx_root @ G for G in blk.G])
        ops.append((R @ data.X0, R @ data.xbar0, R @ data.BZ))
    Ru = np.kron(np.eye(data.N), data.Ru_root)
    ops.append((Ru @ data.U0, Ru @ data.Ubar0, Ru @ data.Uv))
    return ops


def explicit_cost(data: SDPData, L: np.ndarray | None, v: np.ndarray | None) -> float:
    """``J`` of (S-9) from dense ``𝐋``, ``𝐯`` (None: zero), independently of the conic data."""
    J = 0.0
    for O0, o0, Ov in cost_operators(data):
        F = O0 if L is None else O0 + Ov @ L
        m = o0 if v is None else o0 + Ov @ v
        J += float(np.sum(F * F) + m @ m)
    return J


# ============================================================================================ assembly
@dataclass
class _Piece:
    """Rows of the conic problem: sparse ``A`` (COO triplets), ``b`` and their cones."""

    rows: np.ndarray
    cols: np.ndarray
    vals: np.ndarray
    b: np.ndarray
    cones: list[Cone]

    @property
    def m(self) -> int:
        return int(self.b.shape[0])


def _empty_piece() -> _Piece:
    z = np.zeros(0)
    return _Piece(z.astype(int), z.astype(int), z, z, [])


class _Layout:
    """Variable layout ``x = [𝐯 (P) | l (free entries of 𝐋) | t (cost auxiliaries)]``."""

    def __init__(self, data: SDPData):
        self.data = data
        self.P = data.P
        self.start = data.col_start
        self.loff = data.l_offsets + self.P  # global offsets of each column's entries
        self.n_l = int(data.l_offsets[-1])
        self.t0 = self.P + self.n_l

    def var_columns(self, Ov: np.ndarray) -> tuple[np.ndarray, list[np.ndarray]]:
        """Columns ``c`` whose rows of ``O0 + Ov 𝐋`` depend on variables, with their coefficient blocks."""
        cols, subs = [], []
        for c in range(self.data.r):
            sub = Ov[:, self.start[c] :]
            if sub.size and np.any(sub != 0.0):
                cols.append(c)
                subs.append(sub)
        return np.asarray(cols, dtype=int), subs


def _cost_piece(data: SDPData, lay: _Layout, s: float) -> tuple[_Piece, int, float]:
    """Rows ``t = s·(affine)`` (zero cone) of each variable-dependent cost entry; ``t`` count; offset."""
    rows, cols, vals, b = [], [], [], []
    offset, m, nt = 0.0, 0, 0
    for O0, o0, Ov in cost_operators(data):
        # factor part: column c of O0 + Ov L uses the free entries of column c of L
        for c in range(data.r):
            sub = Ov[:, lay.start[c] :]
            nz = np.any(sub != 0.0, axis=1) if sub.size else np.zeros(Ov.shape[0], dtype=bool)
            offset += s * s * float(np.sum(O0[~nz, c] ** 2))
            k = int(nz.sum())
            if not k:
                continue
            ii, jj = np.nonzero(sub[nz])
            rows += [m + ii, m + np.arange(k)]
            cols += [lay.loff[c] + jj, lay.t0 + nt + np.arange(k)]
            vals += [s * sub[nz][ii, jj], -np.ones(k)]
            b.append(-s * O0[nz, c])
            m += k
            nt += k
        # mean part: o0 + Ov v
        nz = np.any(Ov != 0.0, axis=1) if Ov.size else np.zeros(Ov.shape[0], dtype=bool)
        offset += s * s * float(np.sum(o0[~nz] ** 2))
        k = int(nz.sum())
        if k:
            ii, jj = np.nonzero(Ov[nz])
            rows += [m + ii, m + np.arange(k)]
            cols += [jj, lay.t0 + nt + np.arange(k)]
            vals += [s * Ov[nz][ii, jj], -np.ones(k)]
            b.append(-s * o0[nz])
            m += k
            nt += k
    if not m:
        return _empty_piece(), 0, offset
    piece = _Piece(
        np.concatenate(rows), np.concatenate(cols), np.concatenate(vals), np.concatenate(b), [Cone("zero", m)]
    )
    return piece, nt, offset


def _cost_hessian(data: SDPData, lay: _Layout, s: float) -> tuple[sp.csc_matrix, np.ndarray, float]:
    """The same cost as :func:`_cost_piece` written as ``½xᵀPx + qᵀx + offset`` in the ``(𝐯, l)`` variables.

    The cost is column-separable (column ``c`` of every expression uses only column ``c`` of ``𝐋``), so
    ``P = 2s² blkdiag_c(Σ_ops O_{v,c}ᵀ O_{v,c})`` is block diagonal with one block per column of ``ζ``.
    """
    nvar = lay.t0
    q = np.zeros(nvar)
    offset = 0.0
    blocks: dict[int, np.ndarray] = {}
    vblock = np.zeros((lay.P, lay.P))
    for O0, o0, Ov in cost_operators(data):
        for c in range(data.r):
            sub = Ov[:, lay.start[c] :]
            if sub.size:
                blocks[c] = blocks.get(c, 0.0) + 2.0 * s * s * (sub.T @ sub)
                q[lay.loff[c] : lay.loff[c] + sub.shape[1]] += 2.0 * s * s * (sub.T @ O0[:, c])
            offset += s * s * float(O0[:, c] @ O0[:, c])
        vblock += 2.0 * s * s * (Ov.T @ Ov)
        q[: lay.P] += 2.0 * s * s * (Ov.T @ o0)
        offset += s * s * float(o0 @ o0)
    mats = [sp.csc_matrix(vblock)] + [sp.csc_matrix(blocks[c]) for c in sorted(blocks)]
    P = sp.block_diag(mats, format="csc") if mats else sp.csc_matrix((nvar, nvar))
    return P, q, offset


def _mean_piece(blk: SDPBlock, data: SDPData) -> tuple[_Piece, str]:
    """(S-10) ``S^pos G_N (x̄^0_N + ℬ_N 𝒵 𝐯) = target`` (own) or ``S^pos G_N ℬ_N 𝒵 𝐯 = 0`` (preserve)."""
    nx = 2 * data.n
    N = data.N
    if blk.role == "own" and blk.mean_target is None:
        return _empty_piece(), ""
    Sel = blk.Spos @ blk.G[N]
    Av = Sel @ stage_rows(data.BZ, N, nx)
    if blk.role == "own":
        rhs = blk.mean_target - Sel @ stage_rows(data.xbar0, N, nx)
    else:
        rhs = np.zeros(Sel.shape[0])
    keep = np.any(Av != 0.0, axis=1)
    bad = ~keep & (np.abs(rhs) > 1e-9 * max(1.0, float(np.abs(rhs).max(initial=0.0))))
    if np.any(bad):
        return _empty_piece(), (
            f"task '{blk.name}': terminal mean target not reachable (no input influence on component(s) "
            f"{np.flatnonzero(bad).tolist()})"
        )
    Av, rhs = Av[keep], rhs[keep]
    if not Av.shape[0]:
        return _empty_piece(), ""
    ii, jj = np.nonzero(Av)
    return _Piece(ii, jj, Av[ii, jj], rhs, [Cone("zero", Av.shape[0])]), ""


NORMALIZE_BOUNDS = True  # write bound constraints in units of the bound (conditioning)


def _bound_piece(
    Y0: np.ndarray, Yv: np.ndarray, bound: np.ndarray, lay: _Layout, kind: str, what: str
) -> tuple[_Piece, str]:
    """``(Y0 + Yv 𝐋)(·)ᵀ ⪯ bound`` (kind ``"psd"``) or ``‖Y0 + Yv 𝐋‖_F² ≤ bound`` (kind ``"trace"``).

    Constant columns ``D`` are folded into the bound; infeasible when the bound minus ``D Dᵀ`` is already
    violated (message naming ``what``). For conditioning the constraint is written in units of the bound:
    ``T = bound^{-1/2}``, ``(T Y)(T Y)ᵀ ⪯ I`` (a congruence, same feasible set).
    """
    if NORMALIZE_BOUNDS:
        if kind == "trace":
            sc = 1.0 / math.sqrt(float(bound))
            Y0, Yv, bound = sc * Y0, sc * Yv, np.asarray(1.0)
        else:
            ev, V = np.linalg.eigh(np.atleast_2d(bound))
            if ev.min() > 0:
                T = (V / np.sqrt(ev)) @ V.T
                Y0, Yv, bound = T @ Y0, T @ Yv, np.eye(ev.shape[0])
    cols, subs = lay.var_columns(Yv)
    const = np.setdiff1d(np.arange(Y0.shape[1]), cols)
    D = Y0[:, const]
    ds = Y0.shape[0]
    if kind == "trace":
        rest = float(bound) - float(np.sum(D * D))
        if rest < 0.0:
            return (
                _empty_piece(),
                f"{what}: uncontrollable part tr = {float(np.sum(D * D)):.4g} > bound {float(bound):.4g}",
            )
        if not len(cols):
            return _empty_piece(), ""
        # SOC rows: [√rest; vec(F_var)], entry (a, q) at row 1 + q·ds + a
        rows, cc, vv = [], [], []
        b = [np.array([math.sqrt(rest)])]
        for q, (c, sub) in enumerate(zip(cols, subs, strict=True)):
            ii, jj = np.nonzero(sub)
            rows.append(1 + q * ds + ii)
            cc.append(lay.loff[c] + jj)
            vv.append(-sub[ii, jj])
            b.append(Y0[:, c])
        m = 1 + ds * len(cols)
        return _Piece(
            np.concatenate(rows), np.concatenate(cc), np.concatenate(vv), np.concatenate(b), [Cone("soc", m)]
        ), ""
    S = np.atleast_2d(bound) - D @ D.T
    lam = float(np.linalg.eigvalsh(S)[0])
    if lam < -1e-12 * max(1.0, float(np.abs(np.atleast_2d(bound)).max())):
        lmax = float(np.linalg.eigvalsh(D @ D.T)[-1])
        unit = "x the bound" if NORMALIZE_BOUNDS else "(absolute)"
        return _empty_piece(), (
            f"{what}: the covariance no input can influence already violates the bound "
            f"(its largest eigenvalue is {lmax:.4g} {unit})"
        )
    k = len(cols)
    if not k:
        return _empty_piece(), ""
    if ds == 1:  # SOC ‖F_var‖ ≤ √(bound − ‖D‖²)
        rows, cc, vv = [], [], []
        b = [np.array([math.sqrt(max(float(S[0, 0]), 0.0))])]
        for q, (c, sub) in enumerate(zip(cols, subs, strict=True)):
            jj = np.flatnonzero(sub[0])
            rows.append(np.full(jj.shape[0], 1 + q))
            cc.append(lay.loff[c] + jj)
            vv.append(-sub[0, jj])
            b.append(Y0[:, c])
        return _Piece(
            np.concatenate(rows),
            np.concatenate(cc),
            np.concatenate(vv),
            np.concatenate(b),
            [Cone("soc", 1 + k)],
        ), ""
    # PSD [[S, F_var], [F_varᵀ, I_k]] in the canonical layout (upper triangle, column-major, √2 off-diagonal)
    M = np.zeros((ds + k, ds + k))
    M[:ds, :ds] = S
    M[:ds, ds:] = Y0[:, cols]
    M[ds:, :ds] = Y0[:, cols].T
    M[ds:, ds:] = np.eye(k)
    b = conic.svec(M)
    rows, cc, vv = [], [], []
    r2 = math.sqrt(2.0)
    for q, (c, sub) in enumerate(zip(cols, subs, strict=True)):
        j = ds + q
        ii, jj = np.nonzero(sub)
        rows.append(j * (j + 1) // 2 + ii)
        cc.append(lay.loff[c] + jj)
        vv.append(-r2 * sub[ii, jj])
    return _Piece(np.concatenate(rows), np.concatenate(cc), np.concatenate(vv), b, [Cone("psd", ds + k)]), ""


def _terminal_piece(blk: SDPBlock, data: SDPData, lay: _Layout) -> tuple[_Piece, str]:
    """(S-11) for one block."""
    if blk.terminal_bound is None:
        return _empty_piece(), ""
    nx, N = 2 * data.n, data.N
    Sel = blk.Spos @ blk.G[N]
    Y0 = Sel @ stage_rows(data.X0, N, nx)
    Yv = Sel @ stage_rows(data.BZ, N, nx)
    return _bound_piece(Y0, Yv, blk.terminal_bound, lay, "psd", f"task '{blk.name}' terminal covariance (τ = {N})")


def _chance_piece(blk: SDPBlock, t: int, data: SDPData, lay: _Layout) -> tuple[_Piece, str]:
    """(S-12) (lmax) or the trace SOC for one block and stage ``t``."""
    nx = 2 * data.n
    Sel = blk.chance_sel @ blk.G[t]
    Y0 = Sel @ stage_rows(data.X0, t, nx)
    Yv = Sel @ stage_rows(data.BZ, t, nx)
    what = f"task '{blk.name}' chance constraint at stage τ = {t}"
    if blk.chance_kind == "trace":
        return _bound_piece(Y0, Yv, np.asarray(blk.chance_bound), lay, "trace", what)
    return _bound_piece(Y0, Yv, blk.chance_bound * np.eye(Sel.shape[0]), lay, "psd", what)


def _torque_pieces(td: TorqueData, t: int, j: int, n: int, lay: _Layout) -> list[_Piece]:
    """(T-1) for stage ``t``, joint ``j``: ``z σ ≤ κ (u_max − |μ|)`` as two second-order cones.

    With ``F = T0_row + Tv_row 𝐋`` (1 x r) and ``μ = u^d + t0 + Tv_row 𝐯``: ``‖F‖/u ≤ κ(1 − sμ/u)/z`` for
    ``s = ±1``, written in units of ``u = u_max,j``. The columns of ``F`` that no variable touches are folded
    into one constant entry ``‖D‖`` (the norm is unchanged). Cone rows: ``[head; ‖D‖/u; F_var/u]``.
    """
    row = t * n + j
    u = float(td.lim.u_max[j])
    z, kap = td.lim.z, td.kappa
    Y0 = td.T0[row : row + 1] / u
    Yv = td.Tv[row : row + 1] / u
    cols, subs = lay.var_columns(Yv)
    const = np.setdiff1d(np.arange(Y0.shape[1]), cols)
    dnorm = float(np.linalg.norm(Y0[0, const]))
    mu0 = (float(td.lim.u_ref[t, j]) + float(td.t0[row])) / u
    vrow = Yv[0, : lay.P]  # mean per unit 𝐯 (in units of u)
    jv = np.flatnonzero(vrow)
    tail_r, tail_c, tail_v = [], [], []
    tail_b = [np.array([dnorm])]
    for q, (c, sub) in enumerate(zip(cols, subs, strict=True)):
        jj = np.flatnonzero(sub[0])
        tail_r.append(np.full(jj.shape[0], 2 + q))
        tail_c.append(lay.loff[c] + jj)
        tail_v.append(-sub[0, jj])
        tail_b.append(Y0[0, [c]])
    pieces = []
    for sgn in (1.0, -1.0):
        head_b = np.array([kap / z * (1.0 - sgn * mu0)])
        rows = np.concatenate([np.zeros(jv.shape[0], dtype=int), *tail_r]) if tail_r else np.zeros(jv.shape[0], int)
        cc = np.concatenate([jv, *tail_c]) if tail_c else jv
        vv = np.concatenate([kap * sgn / z * vrow[jv], *tail_v]) if tail_v else kap * sgn / z * vrow[jv]
        b = np.concatenate([head_b, *tail_b])
        pieces.append(_Piece(rows.astype(int), cc.astype(int), vv, b, [Cone("soc", b.shape[0])]))
    return pieces


def torque_statistics(td: TorqueData, L: np.ndarray | None, v: np.ndarray | None, N: int, n: int) -> tuple:
    """Mean deviation and standard deviation (N, n) of the total torque for dense ``𝐋``, ``𝐯`` (None: zero)."""
    F = td.T0 if L is None else td.T0 + td.Tv @ L
    mean = td.t0 if v is None else td.t0 + td.Tv @ v
    return mean.reshape(N, n), np.sqrt(np.sum(F * F, axis=1)).reshape(N, n)


def _torque_violations(td: TorqueData, mean: np.ndarray, std: np.ndarray, tol: float) -> set[tuple[int, int]]:
    """``(τ, j)`` with ``z σ > κ (u_max − |μ|)`` (relative tolerance ``tol`` of ``u_max``)."""
    mu = np.abs(td.lim.u_ref + mean)
    out = set()
    for t, j in td.lim.candidates():
        u = td.lim.u_max[j]
        if td.lim.z * std[t, j] > td.kappa * (u - mu[t, j]) + tol * u:
            out.add((t, j))
    return out


def _piece_rows(pieces: list[_Piece]) -> dict[int, tuple[int, int]]:
    """Row range of each piece (by ``id``) in the order :func:`_stack_pieces` stacks them."""
    order = {"zero": 0, "nonneg": 1, "soc": 2, "psd": 3}
    out, off = {}, 0
    for p in sorted([p for p in pieces if p.m], key=lambda p: order[p.cones[0].kind]):
        out[id(p)] = (off, off + p.m)
        off += p.m
    return out


def _warm_point(
    pieces: list[_Piece], prev: tuple[np.ndarray, np.ndarray, dict[int, tuple[int, int]]] | None
) -> dict[str, np.ndarray] | None:
    """Warm start of a constraint-generation round.

    The previous ``x`` and its duals on the rows it had (zero on the rows added since); the slack defaults to
    ``b − Ax`` in the back-end.
    """
    if prev is None:
        return None
    x, y_prev, rows_prev = prev
    rows = _piece_rows(pieces)
    y = np.zeros(max((b for _, b in rows.values()), default=0))
    for pid, (a, b) in rows.items():
        if pid in rows_prev:
            pa, pb = rows_prev[pid]
            y[a:b] = y_prev[pa:pb]
    return {"x": x, "y": y}


def _stack_pieces(pieces: list[_Piece], nvar: int) -> tuple[sp.csc_matrix, np.ndarray, list[Cone]]:
    """Stack pieces in cone order zero, soc, psd (the order every back-end accepts)."""
    order = {"zero": 0, "nonneg": 1, "soc": 2, "psd": 3}
    pieces = sorted([p for p in pieces if p.m], key=lambda p: order[p.cones[0].kind])
    rows, cols, vals, bs, cones = [], [], [], [], []
    off = 0
    for p in pieces:
        rows.append(p.rows + off)
        cols.append(p.cols)
        vals.append(p.vals)
        bs.append(p.b)
        for k in p.cones:
            if cones and k.kind == "zero" and cones[-1].kind == "zero":
                cones[-1] = Cone("zero", cones[-1].dim + k.dim)
            else:
                cones.append(k)
        off += p.m
    if not pieces:
        return sp.csc_matrix((0, nvar)), np.zeros(0), []
    A = sp.coo_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(off, nvar))
    return A.tocsc(), np.concatenate(bs), cones


# ============================================================================================ one SDP
@dataclass
class SDPOutcome:
    """Result of one task SDP (after constraint generation).

    Attributes:
        status: Project status (``optimal``, ``inaccurate``, ``infeasible``, …).
        message: Reason for a failure.
        objective: ``J`` of (S-9) at the returned policy (dense formula, including the constant terms).
        L: (P, r) dense causal ``𝐋`` (None on failure).
        v: (P,) ``𝐯`` (None on failure).
        active: Stages with an imposed chance constraint, per block name.
        info: JSON-ready diagnostics.
    """

    status: str
    message: str
    objective: float
    L: np.ndarray | None
    v: np.ndarray | None
    active: dict[str, list[int]]
    info: dict[str, Any] = field(default_factory=dict)


def chance_values(blk: SDPBlock, X: np.ndarray, n: int, stages: Sequence[int]) -> dict[int, float]:
    """``λ_max(F_τ F_τᵀ)`` (lmax) or ``tr(F_τ F_τᵀ)`` (trace) of the chance-selected task state per stage."""
    out = {}
    for t in stages:
        F = blk.chance_sel @ blk.G[t] @ stage_rows(X, t, 2 * n)
        if blk.chance_kind == "trace":
            out[t] = float(np.sum(F * F))
        else:
            out[t] = float(np.linalg.norm(F, 2) ** 2) if F.size else 0.0
    return out


def solve_sdp(
    data: SDPData,
    solver: SDPSolver,
    *,
    accuracy: str = "default",
    deadline: float | None = None,
    cost_scale: float | None = None,
    cg_tol: float = 1e-6,
    max_rounds: int | None = None,
    accept_tol: float = 1e-5,
    cost_form: str = "hessian",
    warm_start: bool = True,
) -> SDPOutcome:
    """Solve one task SDP with constraint generation for the chance stages (docs/method.md section 4).

    Round 0 imposes each block's ``chance_initial`` stages; after every solve the chance value of every
    candidate stage is evaluated on the exact factor and the violated stages (value > bound·(1 + cg_tol))
    are added, until none is violated.

    Args:
        data: The SDP data.
        solver: Back-end.
        accuracy: Back-end accuracy level.
        deadline: ``time.perf_counter()`` value after which no new solve starts (None: none).
        cost_scale: Objective divisor (default ``max(1, J(0))``).
        cg_tol: Relative violation tolerance of constraint generation.
        max_rounds: Maximum solves (default N + 1).
        accept_tol: An ``inaccurate`` point is accepted if its cone residuals are below this (× data scale).
        cost_form: ``"hessian"`` (block-diagonal ``P`` in the free entries, default) or ``"aux"`` (auxiliary
            variables with diagonal ``P``); same problem, the first has 3x fewer variables.
        warm_start: Start each round after the first from the previous round's point and duals (zero duals
            on the added rows) on a back-end with ``supports_warm_start`` (SCS).

    Returns:
        The outcome; failures are statuses, never exceptions.
    """
    t_start = time.perf_counter()
    if any(blk.role == "preserve" for blk in data.blocks):
        solver = first_attempt(solver)
    lay = _Layout(data)
    J0 = explicit_cost(data, None, None)
    scale = float(cost_scale) if cost_scale is not None else max(1.0, J0)
    s = 1.0 / math.sqrt(scale)
    if cost_form == "hessian":
        Pmat, qvec, offset = _cost_hessian(data, lay, s)
        cost, nt = _empty_piece(), 0
        nvar = lay.t0
    else:
        cost, nt, offset = _cost_piece(data, lay, s)
        nvar = lay.t0 + nt
        Pmat = sp.diags(np.concatenate([np.zeros(lay.t0), 2.0 * np.ones(nt)]), format="csc")
        qvec = np.zeros(nvar)
    fixed: list[_Piece] = [cost]
    for blk in data.blocks:
        for piece, msg in (_mean_piece(blk, data), _terminal_piece(blk, data, lay)):
            if msg:
                return SDPOutcome(conic.INFEASIBLE, msg, math.nan, None, None, {}, {"J_zero": J0})
            fixed.append(piece)
    active: dict[int, set[int]] = {b: set(blk.chance_initial) for b, blk in enumerate(data.blocks)}
    cache: dict[tuple[int, int], _Piece] = {}
    rounds: list[dict[str, Any]] = []
    max_rounds = max_rounds if max_rounds is not None else data.N + 1
    # pre-check: a candidate stage whose uncontrollable part violates its bound makes the SDP infeasible
    for b, blk in enumerate(data.blocks):
        if blk.chance_kind == "off":
            continue
        for t in blk.chance_candidates:
            piece, msg = _chance_piece(blk, t, data, lay)
            if msg:
                return SDPOutcome(conic.INFEASIBLE, msg + " (raise eps)", math.nan, None, None, {}, {"J_zero": J0})
            cache[(b, t)] = piece
    # torque chance constraints (T-1), by constraint generation like the chance stages
    td = data.torque
    t_active: set[tuple[int, int]] = set()
    t_cache: dict[tuple[int, int], list[_Piece]] = {}
    if td is not None:
        md = td.t0.reshape(data.N, data.n)
        msg = reference_violation(td.lim, md if np.abs(md).max(initial=0.0) > 1e-12 else None, data.name)
        if msg:
            return SDPOutcome(conic.INFEASIBLE, msg, math.nan, None, None, {}, {"J_zero": J0})
        t_active = set(td.initial) | _torque_violations(td, *torque_statistics(td, None, None, data.N, data.n), 0.0)
    res = None
    prob = None
    L = v = None
    values: dict[int, dict[int, float]] = {}
    total_iter, setup_t, solve_t = 0, 0.0, 0.0
    status, message = conic.NUMERICAL_ERROR, "no solve"
    prev: tuple[np.ndarray, np.ndarray, dict[int, tuple[int, int]]] | None = None
    for rnd in range(max_rounds):
        pieces = fixed + [cache[(b, t)] for b in sorted(active) for t in sorted(active[b])]
        if td is not None:
            for key in sorted(t_active):
                if key not in t_cache:
                    t_cache[key] = _torque_pieces(td, key[0], key[1], data.n, lay)
                pieces += t_cache[key]
        A, bvec, cones = _stack_pieces(pieces, nvar)
        prob = ConicProblem(qvec, A, bvec, cones, P=Pmat, offset=offset, name=data.name)
        remaining = None if deadline is None else deadline - time.perf_counter()
        if remaining is not None and remaining <= 0:
            status, message = conic.TIME_LIMIT, "time limit reached before the solve"
            L = v = None
            break
        warm = _warm_point(pieces, prev) if warm_start and getattr(solver, "supports_warm_start", False) else None
        res = conic.solve_and_verify(solver, prob, accuracy=accuracy, time_limit=remaining, warm_start=warm)
        if res.x is not None and res.y is not None:
            prev = (res.x, res.y, _piece_rows(pieces))
        total_iter += res.iterations
        setup_t += res.setup_time
        solve_t += res.solve_time
        rnd_info: dict[str, Any] = {
            "round": rnd,
            "status": res.status,
            "iterations": res.iterations,
            "setup_time": res.setup_time,
            "solve_time": res.solve_time,
            "warm_start": warm is not None,
            "chance_stages": {data.blocks[b].name: sorted(active[b]) for b in active if active[b]},
        }
        rounds.append(rnd_info)
        status, message = res.status, res.message
        if res.status == conic.INACCURATE and res.verification is not None:
            tol = accept_tol * max(1.0, float(np.abs(prob.b).max(initial=0.0)))
            if not res.verification.feasible(tol):
                status = conic.NUMERICAL_ERROR
                message = (message + "; " if message else "") + "inaccurate point fails the residual check"
        if status not in ACCEPTED or res.x is None:
            L = v = None
            break
        v = res.x[: lay.P].copy()
        L = data.unpack(res.x[lay.P : lay.t0])
        X = data.X0 + data.BZ @ L
        added = 0
        values = {}
        for b, blk in enumerate(data.blocks):
            if blk.chance_kind == "off":
                continue
            values[b] = chance_values(blk, X, data.n, blk.chance_candidates)
            viol = {t for t, val in values[b].items() if val > blk.chance_bound * (1.0 + cg_tol) and t not in active[b]}
            if viol:
                active[b] |= viol
                added += len(viol)
        if td is not None:
            tviol = _torque_violations(td, *torque_statistics(td, L, v, data.N, data.n), cg_tol) - t_active
            t_active |= tviol
            added += len(tviol)
            rnd_info["torque_pairs"] = len(t_active)
        rnd_info["violated_added"] = added
        if not added:
            break
    else:
        status, message = (
            conic.ITERATION_LIMIT,
            f"constraint generation did not converge in {max_rounds} rounds",
        )
        L = v = None
    info: dict[str, Any] = {
        "status": status,
        "cost_scale": scale,
        "J_zero": J0,
        "iterations": total_iter,
        "setup_time": setup_t,
        "solve_time": solve_t,
        "wall_time": time.perf_counter() - t_start,
        "cg_rounds": len(rounds),
        "rounds": rounds,
        "n_free_L": lay.n_l,
        "n_v": lay.P,
        "n_cost_aux": nt,
    }
    if prob is not None:
        info["sizes"] = prob.sizes()
    if res is not None:
        info["solver"] = res.info()
        if res.verification is not None:
            info["verification"] = res.verification.as_dict()
    act = {data.blocks[b].name: sorted(active[b]) for b in active}
    info["active_chance_stages"] = act
    if td is not None:
        info["torque_active"] = [[int(t), int(j)] for t, j in sorted(t_active)]
        info["torque_kappa"] = td.kappa
        if L is not None:
            info["torque"] = td.lim.report(*torque_statistics(td, L, v, data.N, data.n))
    if values:
        info["chance_values"] = {data.blocks[b].name: [values[b][t] for t in sorted(values[b])] for b in values}
        info["chance_stages_checked"] = {data.blocks[b].name: sorted(values[b]) for b in values}
    if L is None:
        message = message or status
        imposed = {k: v for k, v in act.items() if v}
        if status == conic.INFEASIBLE and imposed:
            message += f" (with the chance constraints of stages {imposed} imposed)"
        return SDPOutcome(status, message, math.nan, None, None, act, info)
    # J of (S-9) at the returned policy, from the dense 𝐋, 𝐯 (exact for what is executed); the solver's
    # own (scaled back) objective is kept for comparison
    J = explicit_cost(data, L, v)
    info["objective_solver"] = (res.objective if res is not None else math.nan) * scale
    info["objective_check"] = J
    return SDPOutcome(status, message, J, L, v, act, info)


# ============================================================================================ the stack
@dataclass
class TaskResult:
    """One priority level's solution.

    Attributes:
        index: Priority index (0-based).
        name: Task name.
        status: Status of its SDP.
        objective: Unscaled ``J_i`` of (S-9) (including the constant τ = 0 term), NaN on failure.
        info: JSON-ready diagnostics.
        Z: Null-space bases ``Z_{i,τ}`` (n x p_τ), τ = 0..N−1.
        L: (P, r) dense causal ``𝐋_i`` (None on failure).
        v: (P,) feedforward ``𝐯_i`` (None on failure).
        K_fixed: (N, n, 2n) state-feedback part of the model the task was solved on (``K^pre`` or, for
            the "state" hierarchy, ``K^f``).
    """

    index: int
    name: str
    status: str
    objective: float
    info: dict[str, Any]
    Z: list[np.ndarray]
    L: np.ndarray | None
    v: np.ndarray | None
    K_fixed: np.ndarray | None = None

    @property
    def Zbig(self) -> np.ndarray:
        """``𝒵_i`` (nN x P)."""
        from hccbench.hcc.lifting import block_diag_stages

        return block_diag_stages(self.Z)


@dataclass
class HCCSolution:
    """The solved stack and its linear-model predictions.

    Attributes:
        model: The linear model.
        hierarchy: ``"noise"``, ``"state"`` or ``"weighted"`` (single SDP, cs-weighted).
        status: ``"ok"`` or the status of the first failed task.
        message: Failure reason.
        tasks: Per-task results (up to and including a failed one).
        loop: The closed loop after the last solved task (what the policy executes).
        info: JSON-ready diagnostics of the whole stack.
    """

    model: HCCModel
    hierarchy: str
    status: str
    message: str
    tasks: list[TaskResult]
    loop: ClosedLoop
    info: dict[str, Any]

    @property
    def ok(self) -> bool:
        """Whether every task was solved."""
        return self.status == "ok"

    # --------------------------------------------------------------- joint space
    def state_mean(self) -> np.ndarray:
        """Predicted mean deviation ``E δx_τ`` (N+1, 2n)."""
        return self.loop.state_mean().reshape(self.model.N + 1, 2 * self.model.n)

    def state_factor(self, t: int) -> np.ndarray:
        """Joint-space state factor at stage ``t`` (2n x r_t): ``Cov(δx_t) = X_t X_tᵀ``."""
        return stage_rows(self.loop.state_factor(), t, 2 * self.model.n)[:, : self.model.r_t[t]]

    def state_cov(self) -> np.ndarray:
        """``Cov(δx_τ)`` (N+1, 2n, 2n)."""
        X = self.loop.state_factor().reshape(self.model.N + 1, 2 * self.model.n, -1)
        return np.einsum("tik,tjk->tij", X, X)

    def torque_mean(self) -> np.ndarray:
        """Predicted mean torque deviation ``E δu_τ`` (N, n)."""
        return self.loop.torque_mean().reshape(self.model.N, self.model.n)

    def torque_factor(self, t: int) -> np.ndarray:
        """Torque factor at stage ``t`` (n x r_t): ``Cov(δu_t) = U_t U_tᵀ``."""
        return stage_rows(self.loop.torque_factor(), t, self.model.n)[:, : self.model.r_t[t]]

    # --------------------------------------------------------------- task space
    def task_mean(self, i: int) -> np.ndarray:
        """Predicted mean task state (absolute: ``h_i(x^d_τ) + G_{i,τ} E δx_τ``), (N+1, d_i)."""
        tm = self.model.tasks[i]
        return tm.h_ref + np.einsum("tij,tj->ti", tm.G, self.state_mean())

    def task_cov(self, i: int) -> np.ndarray:
        """Predicted task-state covariance ``G_{i,τ} Cov(δx_τ) G_{i,τ}ᵀ`` (N+1, d_i, d_i)."""
        tm = self.model.tasks[i]
        X = self.loop.state_factor().reshape(self.model.N + 1, 2 * self.model.n, -1)
        F = np.einsum("tij,tjk->tik", tm.G, X)
        return np.einsum("tik,tjk->tij", F, F)

    def predictions(self) -> dict[str, TaskPrediction]:
        """Per task name the predicted mean and covariance of the task state (absolute coordinates)."""
        return {tm.name: TaskPrediction(self.task_mean(i), self.task_cov(i)) for i, tm in enumerate(self.model.tasks)}

    def markov_gains(self) -> tuple[np.ndarray, np.ndarray]:
        """Markov realisation ``δu_τ = K_τ δx_τ + k_τ``: ``K`` (N, n, 2n), ``k`` (N, n) (docs/method.md §5)."""
        K, k, _ = markov_gains(self.loop)
        return K, k

    # --------------------------------------------------------------- policy arrays
    def feedback_gain(self) -> np.ndarray:
        """State-feedback part ``K^base_τ`` (N, n, 2n) of the executed policy."""
        return self.loop.lifted.K

    def feedforward(self) -> np.ndarray:
        """Feedforward ``(N, n)`` of the executed policy."""
        return self.loop.ff.reshape(self.model.N, self.model.n)

    def disturbance_feedback(self) -> np.ndarray:
        """Stacked causal disturbance feedback ``𝐋`` (nN x r) of the executed policy."""
        return self.loop.Lz


def markov_loop(model: HCCModel, loop: ClosedLoop) -> ClosedLoop:
    """The Markov realisation ``δu = K^M δx + k^M`` of a closed loop, as a closed loop of its own.

    Exact on the linear model: lifted on ``A + B K^M`` with no disturbance feedback.
    """
    K, k, _ = markov_gains(loop)
    return ClosedLoop(model.lift_with(K), k.ravel(), np.zeros_like(loop.Lz), loop.mu0)


def markov_report(
    model: HCCModel, stack: TaskStack, loop: ClosedLoop, chance: list[dict[str, Any]], opts: dict[str, Any]
) -> dict[str, Any]:
    """How the Markov realisation propagates on the linear model.

    Per task: its terminal position covariance, ``λ_max(Σ^d^{-1/2} Σ_N Σ^d^{-1/2})`` and the worst chance
    value / bound over τ = 1..N−1.
    """
    N, n = model.N, model.n
    mk = markov_loop(model, loop)
    X = mk.state_factor()
    out: dict[str, Any] = {}
    for i, (tm, spec) in enumerate(zip(model.tasks, stack.tasks, strict=True)):
        Sig = _terminal_pos_cov(tm, mk, N, n)
        ev, V = np.linalg.eigh(spec.sigma_d)
        T = (V / np.sqrt(ev)) @ V.T
        rep: dict[str, Any] = {"terminal_cov": Sig, "terminal_ratio": float(np.linalg.eigvalsh(T @ Sig @ T)[-1])}
        if chance[i]["kind"] != "off":
            sel = np.eye(tm.d) if opts["chance_state"] == "full" else tm.Spos
            blk = SDPBlock(tm.name, i, "own", tm.G, tm.Spos, None, None, None, chance[i]["kind"], sel)
            vals = chance_values(blk, X, n, range(1, N))
            rep["chance_ratio_max"] = max(vals.values()) / chance[i]["bound"] if vals else 0.0
        out[tm.name] = rep
    return out


def resolve_options(stack: TaskStack, options: dict[str, Any] | None) -> dict[str, Any]:
    """``stack.hcc`` merged with ``options`` (validated: unknown keys and bad choices raise UsageError)."""
    from hccbench.taskfile import _CHOICES, HCC_DEFAULTS

    opts = dict(HCC_DEFAULTS)
    opts.update(stack.hcc)
    opts.update({k: None for k in EXTRA_OPTIONS if k not in opts})
    for k, v in (options or {}).items():
        if k not in HCC_DEFAULTS and k not in EXTRA_OPTIONS:
            valid = ", ".join(sorted([*HCC_DEFAULTS, *EXTRA_OPTIONS]))
            raise UsageError(f"unknown HCC option '{k}' (valid: {valid})")
        if ("hcc", k) in _CHOICES and v not in _CHOICES[("hcc", k)]:
            raise UsageError(f"HCC option {k}={v!r} is not one of {', '.join(_CHOICES[('hcc', k)])}")
        opts[k] = v
    if opts.get("hierarchy") == "auto":  # each formulation's own definition (docs/method.md 8.1): the paper's
        opts["hierarchy"] = "noise"
    return opts


def chance_setup(stack: TaskStack, opts: dict[str, Any]) -> list[dict[str, Any]]:
    """Per task: chance dimension, ε_i (nested rule), η_i and the bound (``c_i`` or ``(1−η)ε²``)."""
    full = opts["chance_state"] == "full"
    dims = [2 * t.dim if full else t.dim for t in stack.tasks]
    etas = [t.eta for t in stack.tasks]
    eps = chance_radii(etas, dims, [t.eps for t in stack.tasks])
    out = []
    for d, eta, e in zip(dims, etas, eps, strict=True):
        c = e**2 / chi2_quantile(eta, d) if opts["chance"] != "trace" else (1.0 - eta) * e**2
        out.append({"dim": d, "eta": eta, "eps": e, "bound": c, "kind": opts["chance"]})
    return out


def _root(R: np.ndarray) -> np.ndarray:
    """``R^{1/2}`` as a thin row factor ``F`` with ``FᵀF = R``."""
    return psd_factor(R).T


def make_block(
    tm: TaskModel,
    spec: TaskSpec,
    index: int,
    role: str,
    opts: dict[str, Any],
    chance: dict[str, Any],
    target: np.ndarray,
    N: int,
    *,
    margin: float = 1.0,
    chance_margin: float = 1.0,
    initial: Sequence[int] = (),
) -> SDPBlock:
    """The SDP block of one task.

    Own: costed, terminal bound ``margin·Σ^d``, chance bound ``chance_margin·c_i``; preserve: not costed,
    ``Σ^d`` and ``c_i`` (so that the task's own solution is strictly inside what lower tasks must keep).
    """
    stages = list(range(1, N)) + ([N] if opts.get("terminal_chance") else [])
    sel = np.eye(tm.d) if opts["chance_state"] == "full" else tm.Spos
    return SDPBlock(
        name=tm.name,
        task=index,
        role=role,
        G=tm.G,
        Spos=tm.Spos,
        Rx_root=_root(spec.Rx) if role == "own" else None,
        terminal_bound=(margin if role == "own" else 1.0) * spec.sigma_d,
        mean_target=(target - tm.h_ref[N, : tm.dim]) if role == "own" else None,
        chance_kind=chance["kind"],
        chance_sel=sel,
        chance_bound=(chance_margin if role == "own" else 1.0) * chance["bound"],
        chance_candidates=tuple(stages) if chance["kind"] != "off" else (),
        chance_initial=tuple(initial) if chance["kind"] != "off" else (),
    )


def make_data(
    name: str,
    model: HCCModel,
    base: ClosedLoop,
    Z: list[np.ndarray],
    blocks: list[SDPBlock],
    Ru: np.ndarray,
    torque_cost: str,
    torque_limits: TorqueLimits | None = None,
    torque_kappa: float = 1.0,
    torque_initial: Sequence[tuple[int, int]] = (),
) -> SDPData:
    """SDP data for a task whose contribution ``𝒵(𝐯 + 𝐋ζ)`` is added to the closed loop ``base``.

    ``torque_cost``: ``"total"`` charges ``𝒦X + 𝐋_base + 𝒵𝐋`` (task 1: pre-stabiliser included),
    ``"own+reaction"`` charges ``𝒵𝐋 + 𝒦ℬ𝒵𝐋`` (noise hierarchy, i ≥ 2: the pre-stabiliser's reaction to the
    task's own torque), ``"own"`` charges ``𝒵𝐋`` only (state hierarchy, i ≥ 2, as docs/method.md section 11).
    With ``torque_limits`` the torque chance constraints (T-1) act on the *total* torque of the levels so far
    (whatever is charged to the cost), with the share ``torque_kappa`` of the stochastic room.
    """
    from hccbench.hcc.lifting import block_diag_stages

    lm = base.lifted
    Zb = block_diag_stages(Z)
    BZ = lm.calB @ Zb
    X0, xb0 = base.state_factor(), base.state_mean()
    nN = model.n * model.N
    if torque_cost == "total":
        U0, Ub0, Uv = lm.calK @ X0 + base.Lz, lm.calK @ xb0 + base.ff, lm.calK @ BZ + Zb
    elif torque_cost == "own+reaction":
        U0, Ub0, Uv = np.zeros((nN, model.r)), np.zeros(nN), lm.calK @ BZ + Zb
    elif torque_cost == "own":
        U0, Ub0, Uv = np.zeros((nN, model.r)), np.zeros(nN), Zb
    else:
        raise ValueError(f"torque_cost '{torque_cost}' is not one of total, own+reaction, own")
    pofs = np.concatenate([[0], np.cumsum([z.shape[1] for z in Z])]).astype(int)
    td = None
    if torque_limits is not None:
        T0, t0, Tv = lm.calK @ X0 + base.Lz, lm.calK @ xb0 + base.ff, lm.calK @ BZ + Zb
        td = TorqueData(torque_limits, float(torque_kappa), T0, t0, Tv, tuple(torque_initial))
    return SDPData(name, model.N, model.n, model.col_stage, X0, xb0, BZ, pofs, U0, Ub0, Uv, _root(Ru), blocks, td)


def _terminal_pos_cov(tm: TaskModel, loop: ClosedLoop, N: int, n: int) -> np.ndarray:
    F = tm.Spos @ tm.G[N] @ stage_rows(loop.state_factor(), N, 2 * n)
    return F @ F.T


def _targets(model: HCCModel, stack: TaskStack) -> list[np.ndarray]:
    """Terminal mean targets μ^d_{i,N}: reference terminal task positions or the goals (stack.hcc target)."""
    if stack.hcc.get("target", "reference") == "goal":
        return [t.goal.copy() for t in stack.tasks]
    return [tm.h_ref[model.N, : tm.dim].copy() for tm in model.tasks]


def _task_report(
    model: HCCModel,
    stack: TaskStack,
    i: int,
    before: ClosedLoop,
    after: ClosedLoop,
    chance: list[dict[str, Any]],
) -> dict[str, Any]:
    """Terminal covariance, slack eigenvalues and the change of every higher task's terminal covariance."""
    N, n = model.N, model.n
    tm, spec = model.tasks[i], stack.tasks[i]
    Sig = _terminal_pos_cov(tm, after, N, n)
    rep: dict[str, Any] = {
        "terminal_cov": Sig,
        "sigma_d": spec.sigma_d,
        "terminal_slack_eig": np.linalg.eigvalsh(spec.sigma_d - Sig),
        "chance": chance[i],
    }
    mean_N = tm.h_ref[N, : tm.dim] + tm.Spos @ tm.G[N] @ stage_rows(after.state_mean(), N, 2 * n)
    rep["terminal_mean"] = mean_N
    changes = {}
    for j in range(i):
        tj = model.tasks[j]
        changes[tj.name] = _terminal_pos_cov(tj, after, N, n) - _terminal_pos_cov(tj, before, N, n)
    if changes:
        rep["higher_terminal_cov_change"] = changes
    return rep


def solve_stack(
    model: HCCModel,
    stack: TaskStack,
    solver: SDPSolver,
    *,
    accuracy: str = "default",
    time_limit: float | None = None,
    options: dict[str, Any] | None = None,
    fixed_gains: Sequence[np.ndarray | None] | None = None,
    torque_limits: TorqueLimits | None = None,
) -> HCCSolution:
    """Solve the task SDPs in priority order (docs/method.md section 3.6).

    Hierarchy definitions (``stack.hcc["hierarchy"]`` or ``options``): ``"noise"`` (the paper's, §3.3) fixes
    the higher policies as disturbance feedback (task i's base loop
    ``δu = K^pre δx + Σ_{k<i} 𝒵_k(𝐯_k + 𝐋_k ζ)``);
    ``"state"`` fixes them as their Markov state-feedback gains (task i's model is built on
    ``A + B K^f_i``, ``K^f_i`` = Markov gain of the closed loop after task i−1, ``K^pre`` included).

    Torque charged to task i's cost: task 1 its own torque plus the whole pre-stabiliser torque; i ≥ 2 under
    "noise" its own torque plus the pre-stabiliser's reaction to it (docs/method.md §3.4), under "state" its own
    torque only (as docs/method.md §11). With preservation (default) each task's own terminal bound is
    ``margin·Σ^d`` and its own chance bound ``chance_margin·c_i`` (default: the same 0.95), while the
    higher tasks are re-imposed at ``Σ^d``, ``c_k`` on all their chance stages imposed so far (constraint
    generation also checks their other stages).

    Args:
        model: Linear model (:func:`hccbench.hcc.lifting.build_model`).
        stack: Task stack (weights, bounds, chance levels, HCC options).
        solver: SDP back-end.
        accuracy: Back-end accuracy level.
        time_limit: Seconds for the whole stack (None: no limit).
        options: Overrides of ``stack.hcc`` keys and of :data:`EXTRA_OPTIONS`.
        fixed_gains: "state" hierarchy only: entry ``i`` (0-based, i ≥ 1), if not None, replaces the computed
            ``K^f_i`` (N, n, 2n) (total gain of all higher-priority policies, e.g. from another formulation).
        torque_limits: Torque chance constraints (:mod:`hccbench.hcc.torque`, issue 7), None: none. Level ``i``
            imposes (T-1) on the total torque of levels ``1..i`` with the share ``κ_i = chance_margin^{m−1−i}``
            of the stochastic room (1 at the last level); the pairs a level imposed start the next level.
            Predicted ``P(|u_{τ,j}| ≤ u_max,j)`` per stage and joint: ``info["torque_limits"]`` (final loop)
            and ``info["tasks"][name]["torque"]`` (after that level).

    Returns:
        The solution; a failed or infeasible task stops the sequence with its status (never raises for
        solver failures).
    """
    opts = resolve_options(stack, options)
    hier = opts["hierarchy"]
    if fixed_gains is not None and hier != "state":
        raise UsageError("fixed_gains needs the 'state' hierarchy (hierarchy = \"state\")")
    preserve = bool(opts["preserve"])
    margin = float(opts["margin"]) if preserve else 1.0
    cm = opts.get("chance_margin")
    chance_margin = (margin if cm is None else float(cm)) if preserve else 1.0
    chance = chance_setup(stack, opts)
    targets = _targets(model, stack)
    deadline = None if time_limit is None else time.perf_counter() + float(time_limit)
    N, n = model.N, model.n
    loop = ClosedLoop(model.lifted, np.zeros(n * N), np.zeros((n * N, model.r)), model.mu0)
    results: list[TaskResult] = []
    active: dict[int, list[int]] = {}
    t_initial: list[tuple[int, int]] = []
    status, message = "ok", ""
    t0 = time.perf_counter()
    for i, (tm, spec) in enumerate(zip(model.tasks, stack.tasks, strict=True)):
        if hier == "state" and i > 0:
            given = fixed_gains[i] if fixed_gains is not None and i < len(fixed_gains) else None
            Kf, kf, _ = markov_gains(loop)
            if given is not None:
                Kf = np.asarray(given, dtype=float)
                kf = loop.torque_mean().reshape(N, n) - np.einsum(
                    "tij,tj->ti", Kf, loop.state_mean().reshape(N + 1, 2 * n)[:N]
                )
            lm = model.lift_with(Kf)
            base = ClosedLoop(lm, kf.ravel(), np.zeros((n * N, model.r)), model.mu0)
            torque_cost = "own"
        else:
            base = loop
            torque_cost = "total" if i == 0 else "own+reaction"
        start = opts.get("chance_start")  # predicted initial stages (speed only: generation still checks all)
        own0 = start.get(tm.name, {}).get(tm.name, ()) if isinstance(start, dict) else ()
        blocks = [
            make_block(
                tm,
                spec,
                i,
                "own",
                opts,
                chance[i],
                targets[i],
                N,
                margin=margin,
                chance_margin=chance_margin,
                initial=own0,
            )
        ]
        if preserve:
            for j in range(i):
                nj = model.tasks[j].name
                pre0 = set(active.get(j, []))  # the higher task's final stages (a prediction adds to them)
                pre0 |= set(start.get(tm.name, {}).get(nj, ())) if isinstance(start, dict) else set()
                blocks.append(
                    make_block(
                        model.tasks[j],
                        stack.tasks[j],
                        j,
                        "preserve",
                        opts,
                        chance[j],
                        targets[j],
                        N,
                        initial=sorted(pre0),
                    )
                )
        tkw: dict[str, Any] = {}
        if torque_limits is not None:
            tkw = {
                "torque_limits": torque_limits,
                "torque_kappa": level_factor(i, len(model.tasks), chance_margin),
                "torque_initial": t_initial,
            }
        data = make_data(f"hcc task {i + 1} '{tm.name}'", model, base, tm.Z, blocks, spec.Ru, torque_cost, **tkw)
        out = solve_sdp(data, solver, accuracy=accuracy, deadline=deadline, **_sdp_kwargs(opts))
        info = dict(out.info)
        info["torque_cost"] = torque_cost
        info["hierarchy"] = hier
        info["margin"] = margin
        info["chance_margin"] = chance_margin
        tr = TaskResult(i, tm.name, out.status, out.objective, info, tm.Z, out.L, out.v, base.lifted.K)
        results.append(tr)
        if out.L is None:
            status, message = out.status, f"task {i + 1} '{tm.name}': {out.message}"
            tr.info = _json(info)
            break
        Zb = tr.Zbig
        new_loop = ClosedLoop(base.lifted, base.ff + Zb @ out.v, base.Lz + Zb @ out.L, model.mu0)
        if hier == "state" and i > 0:
            info["markov_conversion_cov_change"] = {
                model.tasks[j].name: _terminal_pos_cov(model.tasks[j], base, N, n)
                - _terminal_pos_cov(model.tasks[j], loop, N, n)
                for j in range(i)
            }
        info.update(_task_report(model, stack, i, base, new_loop, chance))
        for blk in blocks:
            active[blk.task] = out.active.get(blk.name, [])
        t_initial = [tuple(p) for p in info.get("torque_active", [])]
        tr.info = _json(info)
        loop = new_loop
    _, _, mres = markov_gains(loop)
    final = {}
    if status == "ok":
        for tm, spec in zip(model.tasks, stack.tasks, strict=True):
            Sig = _terminal_pos_cov(tm, loop, N, n)
            final[tm.name] = {"terminal_cov": Sig, "terminal_slack_eig": np.linalg.eigvalsh(spec.sigma_d - Sig)}
    sinfo = {
        "final": final,
        "markov_check": markov_report(model, stack, loop, chance, opts) if status == "ok" else {},
        "status": status,
        "message": message,
        "hierarchy": hier,
        "prestabilized": model.prestabilized,
        "preserve": preserve,
        "margin": margin,
        "chance_margin": chance_margin,
        "chance": opts["chance"],
        "chance_state": opts["chance_state"],
        "accuracy": accuracy,
        "backend": solver.spec,
        "wall_time": time.perf_counter() - t0,
        "markov_residual_max": float(mres.max(initial=0.0)),
        "tasks": {r.name: r.info | {"objective": r.objective} for r in results},
    }
    if torque_limits is not None and status == "ok":
        sinfo["torque_limits"] = torque_report(torque_limits, loop, N, n)
    return HCCSolution(model, hier, status, message, results, loop, _json(sinfo))


def torque_report(lim: TorqueLimits, loop: ClosedLoop, N: int, n: int) -> dict[str, Any]:
    """Predicted torque statistics of a closed loop against (T-1): per stage and joint ``P(|u| ≤ u_max)``."""
    F = loop.torque_factor()
    std = np.sqrt(np.sum(F * F, axis=1)).reshape(N, n)
    return lim.report(loop.torque_mean().reshape(N, n), std)


def solve_weighted(
    model: HCCModel,
    stack: TaskStack,
    solver: SDPSolver,
    *,
    accuracy: str = "default",
    time_limit: float | None = None,
    options: dict[str, Any] | None = None,
) -> HCCSolution:
    """One covariance-steering SDP over all tasks (the cs-weighted ablation).

    The cost is the sum of every task's cost (``R_{x_i}`` on its task state, ``Σ_i R_{u_i}`` on the total
    torque), with all terminal, mean and chance constraints and a single policy with ``Z = I`` (no null-space
    projection, no preservation, no margin).
    """
    opts = resolve_options(stack, options)
    chance = chance_setup(stack, opts)
    targets = _targets(model, stack)
    N, n = model.N, model.n
    base = ClosedLoop(model.lifted, np.zeros(n * N), np.zeros((n * N, model.r)), model.mu0)
    blocks = [
        make_block(tm, spec, i, "own", opts, chance[i], targets[i], N)
        for i, (tm, spec) in enumerate(zip(model.tasks, stack.tasks, strict=True))
    ]
    Ru = sum((s.Ru for s in stack.tasks), np.zeros((n, n)))
    Z = [np.eye(n) for _ in range(N)]
    data = make_data("cs-weighted", model, base, Z, blocks, Ru, "total")
    deadline = None if time_limit is None else time.perf_counter() + float(time_limit)
    out = solve_sdp(data, solver, accuracy=accuracy, deadline=deadline, **_sdp_kwargs(opts))
    info = dict(out.info)
    info["torque_cost"] = "total"
    tr = TaskResult(0, "weighted", out.status, out.objective, info, Z, out.L, out.v, base.lifted.K)
    status, message, loop = "ok", "", base
    if out.L is None:
        status, message = out.status, f"cs-weighted SDP: {out.message}"
    else:
        Zb = tr.Zbig
        loop = ClosedLoop(base.lifted, base.ff + Zb @ out.v, base.Lz + Zb @ out.L, model.mu0)
        for i in range(len(model.tasks)):
            info[f"task_{model.tasks[i].name}"] = _task_report(model, stack, i, base, loop, chance)
    tr.info = _json(info)
    sinfo = {
        "status": status,
        "message": message,
        "hierarchy": "weighted",
        "prestabilized": model.prestabilized,
        "chance": opts["chance"],
        "chance_state": opts["chance_state"],
        "accuracy": accuracy,
        "backend": solver.spec,
        "tasks": {"weighted": tr.info | {"objective": tr.objective}},
    }
    return HCCSolution(model, "weighted", status, message, [tr], loop, _json(sinfo))
