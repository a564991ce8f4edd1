"""The data of one history SDP: its blocks (own level, preserved levels), torque rows and cost (§3.3-3.5, S-8, S-9).

Level ``i`` owns the torque ``δu_{i,τ} = Z_{i,τ}(v_{i,τ} + Σ_{s≤τ} L_i(τ,s) ζ_s)`` (S-6). With the fixed
higher-priority policies inside a *base* closed loop (state factor ``X^0``, mean ``x̄^0``) the stacked joint state is
affine in the level's variables::

    X(𝐋_i) = X^0 + ℬ 𝒵_i 𝐋_i,     x̄(𝐯_i) = x̄^0 + ℬ 𝒵_i 𝐯_i                                       (S-8)

and every task output is a row selection of it: ``F_{j,τ} = G_{j,τ} X_τ``. :class:`SDPData` holds these affine maps,
the blocks (:func:`level_blocks`: the level's own bounds at the margins, the preserved ones as they are, from
:func:`hccbench.hcc.bounds.level_bounds`) and the torque rows; :func:`cost_operators` the affine expressions whose
squared norms make the cost (S-9).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from hccbench.hcc.bounds import level_bounds
from hccbench.hcc.history.lifting import HistoryModel, block_diag_stages
from hccbench.hcc.history.loop import ClosedLoop
from hccbench.hcc.model import CostTerm, Problem
from hccbench.hcc.riccati import stage
from hccbench.hcc.torque import TorqueLimits
from hccbench.sim import psd_factor


@dataclass
class SDPBlock:
    """One task's part of an SDP (its own constraints/cost, or a preserved higher task).

    Attributes:
        name: Level name.
        task: Level index (priority order, 0-based).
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
        extra_rows: Stage row operators (N+1, k, 2n) on ``δx`` of the level's extra state cost terms
            (``W^{1/2} C_τ``, :class:`hccbench.hcc.model.CostTerm`); costed like ``R_x^{1/2} G_τ``.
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
    extra_rows: tuple[np.ndarray, ...] = ()


@dataclass
class TorqueData:
    """Torque chance constraints (T-1) of one task SDP (:mod:`hccbench.hcc.torque`).

    The *total* torque deviation of the levels solved so far is affine in the task's variables: factor
    ``T0 + Tv 𝐋`` (nN x r) and mean ``t0 + Tv 𝐯`` (``Tv = 𝒦ℬ𝒵 + 𝒵``, the base loop's feedback reacting to
    the task's own torque, plus that torque); stage ``τ``, joint ``j`` is row ``τ n + j``.

    Attributes:
        lim: Bounds, reference torques and ``η``.
        kappa: Share ``κ`` of the stochastic room this level may use (:func:`hccbench.hcc.bounds.row_share`).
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
        Ru_root: (k, n) with ``Ru_rootᵀ Ru_root = R_u``, or one (k_τ, n) factor per stage.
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
    Ru_root: np.ndarray | list[np.ndarray]
    blocks: list[SDPBlock]
    torque: TorqueData | None = None

    @property
    def nx(self) -> int:
        """State dimension (rows of a stage block of ``X0``)."""
        return int(self.X0.shape[0] // (self.N + 1))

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
        for rows in blk.extra_rows:
            R = _block_rows(list(rows))
            ops.append((R @ data.X0, R @ data.xbar0, R @ data.BZ))
    if isinstance(data.Ru_root, np.ndarray):
        Ru = np.kron(np.eye(data.N), data.Ru_root)
    else:
        Ru = _block_rows(data.Ru_root)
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


def root(R: np.ndarray) -> np.ndarray:
    """``R^{1/2}`` as a thin row factor ``F`` with ``FᵀF = R``."""
    return psd_factor(R).T


def _state_rows(c: CostTerm, T: int) -> np.ndarray:
    """Stage row operators ``W_τ^{1/2} C_τ`` (T, k, nx) of a state cost term."""
    rows = []
    for t in range(T):
        W = root(np.atleast_2d(stage(c.W, t)))
        C = c.output(t)
        rows.append(W if C is None else W @ C)
    return np.stack(rows)


def make_block(
    problem: Problem,
    k: int,
    role: str,
    terminal_bound: np.ndarray,
    chance_bound: float,
    initial: Sequence[int] = (),
) -> SDPBlock:
    """The SDP block of level ``k``: its own (``role = "own"``: costed, with its mean target) or preserved.

    The bounds come from :func:`hccbench.hcc.bounds.level_bounds` (own at the margins, preserved as they are).
    """
    lv = problem.levels[k]
    ch = lv.chance
    own = role == "own"
    extra = tuple(_state_rows(c, lv.G.shape[0]) for c in lv.extra_costs if own and c.on == "state")
    return SDPBlock(
        name=lv.name,
        task=k,
        role=role,
        G=lv.G,
        Spos=lv.Spos,
        Rx_root=root(lv.Rx) if own else None,
        terminal_bound=terminal_bound,
        mean_target=lv.mean_offset if own else None,
        chance_kind=ch.form,
        chance_sel=ch.selector,
        chance_bound=chance_bound,
        chance_candidates=tuple(ch.stages) if ch.on else (),
        chance_initial=tuple(initial) if ch.on else (),
        extra_rows=extra,
    )


def level_blocks(
    problem: Problem, i: int, initial: Mapping[int, Sequence[int]] | None = None, margins: bool = True
) -> list[SDPBlock]:
    """The blocks of level ``i``'s SDP: its own, then (when preserving) every higher level's.

    Args:
        problem: The problem.
        i: Level (0-based).
        initial: Chance stages imposed from the first round, per level index.
        margins: Own bounds at the margins (False: at the real bounds, e.g. the single SDP of cs-weighted).
    """
    bounds = level_bounds(problem, i, margins=margins)
    term = {b.level: b.bound for b in bounds if b.kind == "terminal"}
    chance = {b.level: float(b.bound) for b in bounds if b.kind == "chance"}
    init = initial or {}
    out = []
    for k in [i, *(range(i) if problem.preserve else [])]:
        role = "own" if k == i else "preserve"
        out.append(make_block(problem, k, role, np.asarray(term[k]), chance.get(k, math.inf), init.get(k, ())))
    return out


def make_data(
    name: str,
    model: HistoryModel,
    base: ClosedLoop,
    Z: Sequence[np.ndarray],
    blocks: list[SDPBlock],
    Ru: np.ndarray | Sequence[np.ndarray],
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
    (whatever is charged to the cost), with the share ``torque_kappa`` of the stochastic room. ``Ru``: the
    weight on the charged torque, (n, n) or one per stage.
    """
    lm = base.lifted
    Zb = block_diag_stages(list(Z))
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
    Ru_root = root(Ru) if isinstance(Ru, np.ndarray) and Ru.ndim == 2 else [root(R) for R in Ru]
    return SDPData(name, model.N, model.n, model.col_stage, X0, xb0, BZ, pofs, U0, Ub0, Uv, Ru_root, blocks, td)
