"""Assembly of the per-stage covariance SDP of one level (docs/method.md section 11, ``hcc-sf``).

Variables ``Σ_τ`` (τ = 1..N), ``Ũ_τ = K̃_τ Σ_τ`` and ``Ỹ_τ`` (τ = 0..N−1), with ``Ā_τ``, ``B̄_τ`` of the level's
:class:`~hccbench.hcc.perstage.system.TaskSystem` and ``D_τ = C̄_τ C̄_τᵀ``::

    [Ỹ_τ  Ũ_τ; Ũ_τᵀ  Σ_τ] ⪰ 0                                                   (S-14, size p + na)
    Σ_{τ+1} − Ā Σ_τ Āᵀ − Ā Ũ_τᵀ B̄ᵀ − B̄ Ũ_τ Āᵀ − B̄ Ỹ_τ B̄ᵀ − D_τ ⪰ 0               (S-15, size na)
    min  Σ_τ tr(Q_τ Σ_τ) + Σ_τ tr(R_τ Ỹ_τ)          (Q, R: :func:`cost_mats`)
    terminal / chance bounds of :func:`hccbench.hcc.bounds.level_bounds`, linear in Σ

The singular ``Σ_0`` is handled with a thin factor ``S̄_0`` (na x r0): ``Ũ_0 = V_0 S̄_0ᵀ`` and the stage-0
relaxation ``[Ỹ_0  V_0; V_0ᵀ  I_{r0}] ⪰ 0``. Torque limits (issue 7) are one linear row per stage and joint in the
relaxation variables (:func:`input_constraint_rows`); state row bounds (joint limits) one row per bound in ``Σ_τ``
(:func:`state_constraint_rows`).

Conditioning (docs/method.md §11): the covariance variables are scaled by the level's unconstrained LQR closed
loop (:func:`scalings`), the objective by the largest entry of its cost vector. The assembly is one function of
about 170 lines (:func:`assemble_task`) because its blocks share the scaled-coordinate helpers; each block is
commented with its equation.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.sparse as sp

from hccbench.conic import PER_STAGE, Cone, ConicProblem
from hccbench.hcc.bounds import level_bounds
from hccbench.hcc.model import Problem
from hccbench.hcc.perstage.options import SDPOptions
from hccbench.hcc.perstage.system import TaskSystem
from hccbench.hcc.riccati import lqr_value, propagate, stage
from hccbench.hcc.rows import RowBound
from hccbench.hcc.torque import TorqueLimits

_SQRT2 = float(np.sqrt(2.0))


def input_constraint_rows(
    asm: Assembler,
    sys: TaskSystem,
    Z: list[np.ndarray],
    lim: TorqueLimits,
    mean_dev: np.ndarray,
    kappa: float,
    Ts: list[np.ndarray],
    Ss: list[np.ndarray],
    sig: Any,
    backoff: float = 0.0,
) -> int:
    """Torque chance constraints (T-1) of :mod:`hccbench.hcc.torque`: one linear row per stage and joint.

    With ``δu_τ = H^f ξ + Z K̃ ξ`` (higher levels fixed) the torque covariance has the affine upper bound
    (the relaxation (S-14), ``Ỹ ⪰ Ũ Σ^{-1} Ũᵀ``, and ``Σ^true ⪯ Σ``)

        Cov(δu_τ) ⪯ H^f Σ_τ H^fᵀ + H^f Ũ_τᵀ Zᵀ + Z Ũ_τ H^fᵀ + Z Ỹ_τ Zᵀ,

    so with the mean ``μ = u^d + mean_dev`` fixed (the mean part is solved first, in closed form) the
    constraint ``z σ ≤ κ (u_max − |μ|)`` becomes, for joint ``j``, the row ``e_jᵀ(…)e_j ≤ b²``,
    ``b = κ (u_max,j − |μ_j|)/z · √(1 − backoff)``: linear in ``Σ, Ũ, Ỹ`` and conservative. At τ = 0 ``Σ_0`` is
    data and ``Ũ_0 = V_0 S̄_0ᵀ``. Rows are written in units of ``b²`` (scaled coordinates of :func:`scalings`).

    Returns:
        The number of rows added.
    """
    N = len(Z)
    r0 = sys.S0.shape[1]
    mu = np.abs(lim.u_ref + mean_dev)
    count = 0
    for t in range(N):
        p = Z[t].shape[1]
        for j in lim.joints:
            b = kappa * (lim.u_max[j] - mu[t, j]) / lim.z * np.sqrt(max(1.0 - backoff, 0.0))
            h = sys.Hf[t][j][None, :] * Ts[t][None, :] / b  # e_jᵀ H^f T, in units of b
            a = Z[t][j][None, :] * Ss[t][None, :] / b  # e_jᵀ Z S
            if t == 0:
                h0 = sys.Hf[0][j][None, :] / b
                const = np.ones((1, 1)) - h0 @ sys.Sigma0 @ h0.T
                terms = []
                if p and r0:
                    terms = [(-a, "V0", h0 @ sys.S0, True), (-a, "Y0", a, False)]
            else:
                st, sc_ = sig(-h, t, h)
                const = np.ones((1, 1)) + sc_
                terms = list(st)
                if p:
                    terms += [(-a, f"U{t}", h, True), (-a, f"Y{t}", a, False)]
            asm.lmi(f"torque:{int(j)}:{t}", 1, const, terms)
            count += 1
    return count


def state_constraint_rows(
    asm: Assembler,
    sys: TaskSystem,
    rows: tuple[RowBound, ...],
    mean_dx: np.ndarray,
    kappa: float,
    Ts: list[np.ndarray],
    sig: Any,
    backoff: float = 0.0,
) -> int:
    """State row bounds (R-1) of :mod:`hccbench.hcc.rows` (joint position limits): one linear row per bound.

    With the mean fixed, ``z σ ≤ κ · room`` is ``r E Σ_τ Eᵀ rᵀ ≤ b²``, ``b = κ · room / z · √(1 − backoff)``: linear in
    ``Σ_τ`` and conservative (``Σ^true ⪯ Σ``). Written in units of ``b²`` in scaled coordinates. Stage-0 rows are
    data (only checked after the solve).

    Returns:
        The number of rows added.
    """
    count = 0
    for rb in rows:
        t = rb.stage
        if t == 0:
            continue
        b = rb.std_bound(float(rb.row @ mean_dx[t]), kappa) * np.sqrt(max(1.0 - backoff, 0.0))
        h = (sys.lift(rb.row[None, :]) * Ts[t][None, :]) / b
        st, sc_ = sig(-h, t, h)
        asm.lmi(rb.label, 1, np.ones((1, 1)) + sc_, st)
        count += 1
    return count


@dataclass
class Var:
    """One variable block of the SDP: its offset in ``x``, kind and shape."""

    offset: int
    kind: str  # "sym" (svec of k x k) or "gen" (column-major vec of p x q)
    shape: tuple[int, int]

    @property
    def size(self) -> int:
        """Entries of ``x`` the block occupies."""
        p, q = self.shape
        return p * (p + 1) // 2 if self.kind == "sym" else p * q


def svec_idx(k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Upper column-major indices of a k x k symmetric matrix and the svec weights (1 or √2)."""
    rows = np.array([i for j in range(k) for i in range(j + 1)], dtype=int)
    cols = np.array([j for j in range(k) for _ in range(j + 1)], dtype=int)
    w = np.where(rows == cols, 1.0, _SQRT2)
    return rows, cols, w


class Assembler:
    """Collects variables and cone rows of ``b − A x ∈ K`` (canonical svec layout)."""

    def __init__(self) -> None:
        self.vars: dict[str, Var] = {}
        self.nvar = 0
        self.cones: list[Cone] = []
        self.labels: list[str] = []
        self._I: list[np.ndarray] = []
        self._J: list[np.ndarray] = []
        self._V: list[np.ndarray] = []
        self._b: list[np.ndarray] = []
        self.nrows = 0

    def var(self, name: str, kind: str, shape: tuple[int, int]) -> Var:
        """Declare a variable block (``"sym"``: svec of a symmetric matrix; ``"gen"``: column-major vec)."""
        v = Var(self.nvar, kind, shape)
        self.vars[name] = v
        self.nvar += v.size
        return v

    @staticmethod
    def _coef(a: np.ndarray, b: np.ndarray, L: np.ndarray, v: Var, R: np.ndarray, both: bool) -> np.ndarray:
        """Coefficients of entries ``(a, b)`` of ``L X Rᵀ`` (+ ``R Xᵀ Lᵀ`` if ``both``) w.r.t. X's entries."""
        if v.kind == "gen":
            p, q = v.shape
            # [row, c, r] = L[a, r] R[b, c]  -> column index r + c p (column-major vec)
            coef = (L[a][:, None, :] * R[b][:, :, None]).reshape(len(a), q * p)
            if both:
                coef = coef + (R[a][:, :, None] * L[b][:, None, :]).reshape(len(a), q * p)
            return coef
        k = v.shape[0]
        r, c, w = svec_idx(k)
        wt = np.where(r == c, 0.5, 1.0 / _SQRT2)
        coef = (L[np.ix_(a, r)] * R[np.ix_(b, c)] + L[np.ix_(a, c)] * R[np.ix_(b, r)]) * wt
        if both:
            coef = coef + (R[np.ix_(a, r)] * L[np.ix_(b, c)] + R[np.ix_(a, c)] * L[np.ix_(b, r)]) * wt
        del w
        return coef

    def lmi(
        self,
        label: str,
        size: int,
        const: np.ndarray,
        terms: list[tuple[np.ndarray, str, np.ndarray, bool]],
        form: str = "psd",
        sub: np.ndarray | None = None,
    ) -> None:
        """Add ``M = const + Σ L X Rᵀ (+ transposes) ⪰ 0`` (``form="psd"``) or ``tr M ≥ 0`` (``"trace"``).

        ``sub`` restricts the cone to the principal sub-block ``M[sub, sub]`` (``size = len(sub)``). A 1 x 1
        ``psd`` block is written as a nonnegative row.
        """
        if form == "trace":
            a = b = np.arange(size)
            scale = np.ones(size)
        else:
            a, b, scale = svec_idx(size)
        if sub is not None:
            a, b = sub[a], sub[b]
        rows_b = const[a, b] * scale
        blocks = []
        for L, name, R, both in terms:
            v = self.vars[name]
            coef = self._coef(a, b, L, v, R, both) * scale[:, None]
            blocks.append((v, coef))
        if form == "trace":
            rows_b = np.array([rows_b.sum()])
            blocks = [(v, coef.sum(axis=0, keepdims=True)) for v, coef in blocks]
        self._rows(rows_b, blocks)
        if form == "trace" or size == 1:
            self.cones.append(Cone("nonneg", 1))
        else:
            self.cones.append(Cone("psd", size))
        self.labels.append(label)

    def equal(
        self,
        label: str,
        const: np.ndarray,
        terms: list[tuple[np.ndarray, str, np.ndarray, bool]],
        rows: np.ndarray,
        cols: np.ndarray,
    ) -> None:
        """Add the zero-cone rows ``M[r, c] = 0`` for all ``r ∈ rows``, ``c ∈ cols`` (an off-diagonal block)."""
        a = np.repeat(rows, len(cols))
        b = np.tile(cols, len(rows))
        blocks = [(self.vars[n], self._coef(a, b, L, self.vars[n], R, both)) for L, n, R, both in terms]
        self._rows(const[a, b], blocks)
        self.cones.append(Cone("zero", len(a)))
        self.labels.append(label)

    def _rows(self, rows_b: np.ndarray, blocks: list[tuple[Var, np.ndarray]]) -> None:
        for v, coef in blocks:
            ii, jj = np.nonzero(coef)
            self._I.append(ii + self.nrows)
            self._J.append(jj + v.offset)
            self._V.append(-coef[ii, jj])
        self._b.append(rows_b)
        self.nrows += rows_b.shape[0]

    def problem(self, c: np.ndarray, offset: float, name: str) -> ConicProblem:
        """The assembled conic problem with cost vector ``c`` and constant ``offset``."""
        rows = np.concatenate(self._I) if self._I else np.zeros(0, dtype=int)
        J = np.concatenate(self._J) if self._J else np.zeros(0, dtype=int)
        V = np.concatenate(self._V) if self._V else np.zeros(0)
        A = sp.csc_matrix((V, (rows, J)), shape=(self.nrows, self.nvar))
        var_map = {k: slice(v.offset, v.offset + v.size) for k, v in self.vars.items()}
        return ConicProblem(c, A, np.concatenate(self._b), list(self.cones), None, offset, var_map, name, PER_STAGE)


@dataclass
class TaskSDP:
    """An assembled task SDP with what is needed to read its solution.

    Attributes:
        problem: The conic program (objective divided by ``scale``).
        scale: Objective scale.
        vars: Variable blocks by name (``S{τ}``, ``U{τ}``, ``Y{τ}``, ``V0``).
        labels: One label per cone (``relax{τ}``, ``rec{τ}``, ``term:{task}``, ``chance:{task}:{τ}``).
        chance: Imposed chance stages per task index.
        sys: The task's system.
        T: N+1 diagonal state scalings (as vectors) of the variables.
        S: N diagonal input scalings.
    """

    problem: ConicProblem
    scale: float
    vars: dict[str, Var]
    labels: list[str]
    chance: dict[int, list[int]]
    sys: TaskSystem
    T: list[np.ndarray]
    S: list[np.ndarray]


def lqr_covariance(sys: TaskSystem, Q: np.ndarray, R: list[np.ndarray]) -> tuple[float, np.ndarray]:
    """Value and closed-loop covariance of the unconstrained finite-horizon LQR of a task's system."""
    N = len(sys.B)
    J, K = lqr_value(sys.A, sys.B, Q, R, sys.Sigma0, sys.D)
    F = np.stack([sys.A[t] + sys.B[t] @ K[t] for t in range(N)])
    _, Sig = propagate(F, np.zeros((N, sys.na)), np.zeros(sys.na), sys.Sigma0, sys.D)
    return J, Sig


def scalings(sys: TaskSystem, Sig: np.ndarray, mode: str) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Diagonal state scalings ``T_τ`` of the SDP variables (and unit input scalings ``S_τ``).

    ``mode="lqr"``: ``T_τ = diag(√Σ^lqr_τ,jj)`` from the task's unconstrained LQR closed loop
    (:func:`lqr_covariance`), floored at 1e-3 of its largest entry (1e-6 in variance), so that the covariance
    variables are O(1) entrywise; ``"none"``: no scaling. Measured with the task-1 gains fixed, task 2 of the
    DIPC (N = 10 / 30, chance on) and of a UR5 stack, against cvxpy + CLARABEL: without scaling 12978 /
    21373.8 / 1.16886 (2-3 re-solves), with it 11377.7 / 21374.1 / 1.16886 (reference 11371.2 / 21373.9 /
    1.16862-1.16887); the DIPC covariances span 6e-6..4e2 (positions vs terminal velocities). A scaling
    from an LQR with constraint penalties was measured worse (UR5: 1.263), and so was scaling the inputs.
    """
    N = len(sys.B)
    if mode == "none":
        return [np.ones(sys.na)] * (N + 1), [np.ones(Bt.shape[1]) for Bt in sys.B]
    if mode != "lqr":
        raise ValueError(f"unknown scaling '{mode}' (valid: lqr, none)")

    def floor(d: np.ndarray) -> np.ndarray:
        d = np.maximum(d, 0.0)
        return np.sqrt(np.maximum(d, max(1e-6 * float(d.max(initial=0.0)), 1e-12)))

    T = [floor(np.diag(Sig[t])) for t in range(N + 1)]
    T[0] = np.ones(sys.na)  # Σ_0 is data, not a variable
    S = [np.ones(Bt.shape[1]) for Bt in sys.B]
    return T, S


def outputs(problem: Problem, sys: TaskSystem, k: int) -> np.ndarray:
    """(N+1, d_k, na) task-state Jacobians of level ``k`` on ``ξ``."""
    return sys.lift(problem.levels[k].G)


def cost_mats(problem: Problem, sys: TaskSystem, i: int, matmul: bool = False) -> tuple[np.ndarray, list[np.ndarray]]:
    """``Q_τ`` on ``ξ`` (τ = 0..N) and ``R_τ = Zᵀ R_u Z`` (τ = 0..N−1) of level ``i``'s cost terms.

    ``Q_τ = (G_τ E)ᵀ R_x (G_τ E)`` plus ``(C_τ E)ᵀ W (C_τ E)`` for every extra state term; ``R_τ`` adds the input terms
    (:class:`hccbench.hcc.model.CostTerm`).

    ``matmul=True`` forms ``GᵀR_xG`` by matrix products (the Riccati dual's choice: the unoptimised 3-operand
    einsum costs 5-8 ms per level); the default keeps the einsum's round-off, which the SDP path depends on
    (measured: with the matmul round-off, hcc-sf on Clarabel lands on a 0.4 % costlier point of the UR5 torque
    stack, tests/test_riccati_dual.py).
    """
    lv = problem.levels[i]
    G = outputs(problem, sys, i)
    Q = np.swapaxes(G, 1, 2) @ (lv.Rx @ G) if matmul else np.einsum("tda,de,teb->tab", G, lv.Rx, G)
    for c in lv.extra_costs:
        if c.on == "state":
            Q = Q + np.stack([sys.E.T @ c.weight(t) @ sys.E for t in range(Q.shape[0])])
    R = [Z.T @ lv.input_weight(t) @ Z for t, Z in enumerate(lv.Z)]
    return Q, R


def assemble_task(
    problem: Problem,
    i: int,
    sys: TaskSystem,
    opts: SDPOptions,
    chance: dict[int, list[int]] | None = None,
    scale: float | None = None,
    backoff: float = 0.0,
    torque_mean: np.ndarray | None = None,
    torque_kappa: float = 1.0,
    state_mean: np.ndarray | None = None,
) -> TaskSDP:
    """Assemble the covariance SDP of level ``i`` (0-based) on its system ``sys`` (docs/method.md §11).

    The bounds are those of :func:`hccbench.hcc.bounds.level_bounds` (own at the margins, preserved higher
    levels as they are, every one times ``1 − backoff``): terminal LMIs of size ``n_i``, chance LMIs of size
    ``d_c`` (λ_max form) or one row (trace form).

    Args:
        problem: The problem.
        i: Level index.
        sys: The system with the higher-priority policies fixed (:func:`hccbench.hcc.perstage.system.first_system`,
            :func:`~hccbench.hcc.perstage.system.next_system`).
        opts: SDP settings.
        chance: Chance stages per level index ``k ≤ i`` (default: every constrained stage of the own level and,
            when preserving, of every higher level; none with constraint generation).
        scale: Objective scale (default: ``opts.objective_scale`` or the largest cost-vector entry).
        backoff: Relative tightening of every upper bound (terminal, chance and torque).
        torque_mean: (N, n) mean total torque deviation of levels ``1..i``; with ``problem.torque`` the torque
            chance constraints are added (:func:`input_constraint_rows`).
        torque_kappa: Share ``κ`` of the stochastic room (``u_max − |μ|``, and the room of the state rows) this
            level may use.
        state_mean: (N+1, nx) fixed mean state deviation ``E δx_τ`` of levels ``1..i``; with ``problem.rows`` the
            state row bounds (R-1) are added (:func:`state_constraint_rows`).

    Returns:
        The assembled :class:`TaskSDP`.
    """
    model = problem.model
    N, na = model.N, sys.na
    nfix = sys.nfix
    nf = na - nfix
    S0 = sys.S0
    r0 = S0.shape[1]
    task = problem.levels[i]
    ps = [Bt.shape[1] for Bt in sys.B]
    Q, R = cost_mats(problem, sys, i)
    _, Sig_lqr = lqr_covariance(sys, Q, R)
    if scale is None:
        scale = opts.objective_scale
    Ts, Ss = scalings(sys, Sig_lqr, opts.scaling)
    bounds = level_bounds(problem, i, backoff)
    if chance is None:
        chance = {}
        if not opts.generation:
            for b in bounds:
                if b.kind == "chance":
                    chance.setdefault(b.level, []).append(b.stage)
    asm = Assembler()
    for t in range(N):  # variables, stage by stage (banded KKT)
        if t == 0:
            if ps[0] and r0:
                asm.var("V0", "gen", (ps[0], r0))
                asm.var("Y0", "sym", (ps[0], ps[0]))
        elif ps[t]:
            asm.var(f"U{t}", "gen", (ps[t], na))
            asm.var(f"Y{t}", "sym", (ps[t], ps[t]))
        asm.var(f"S{t + 1}", "sym", (nf, nf))
        if nfix:
            asm.var(f"C{t + 1}", "gen", (nf, nfix))
    eye = np.eye(na)
    D = sys.D
    Ef, Ec = eye[:, :nf], eye[:, nf:]
    Pfix = [None] * (N + 1) if sys.P is None else [sys.P[t] / np.outer(Ts[t][nf:], Ts[t][nf:]) for t in range(N + 1)]

    def sig(L: np.ndarray, t: int, R: np.ndarray | None = None) -> tuple[list, np.ndarray]:
        """Terms and constant of ``L Σ'_t Rᵀ`` (``R = L`` unless given; ``Σ'_t`` a variable, t ≥ 1)."""
        R = L if R is None else R
        terms = [(L @ Ef, f"S{t}", R @ Ef, False)]
        const = np.zeros((L.shape[0], R.shape[0]))
        if nfix:
            terms.append((L @ Ef, f"C{t}", R @ Ec, True))
            const = L @ Ec @ Pfix[t] @ Ec.T @ R.T
        return terms, const

    # All blocks below are in scaled coordinates Σ' = T⁻¹ΣT⁻¹, Ũ' = S⁻¹ŨT⁻¹, Ỹ' = S⁻¹ỸS⁻¹, V_0' = S⁻¹V_0
    # (congruences of every LMI): Ā' = T_{τ+1}⁻¹ Ā T_τ, B̄' = T_{τ+1}⁻¹ B̄ S_τ, outputs G' = G T_τ.
    for t in range(N):  # stage relaxations (S-14) and covariance recursions (S-15)
        p = ps[t]
        has_u = p > 0 and (t > 0 or r0 > 0)
        if has_u:
            if t == 0:
                sz = p + r0
                Et, Eb = np.eye(sz)[:, :p], np.eye(sz)[:, p:]
                const = np.zeros((sz, sz))
                const[p:, p:] = np.eye(r0)
                asm.lmi("relax0", sz, const, [(Et, "Y0", Et, False), (Et, "V0", Eb, True)])
            else:
                sz = p + na
                Et, Eb = np.eye(sz)[:, :p], np.eye(sz)[:, p:]
                st, sc_ = sig(Eb, t)
                terms = [(Et, f"Y{t}", Et, False), (Et, f"U{t}", Eb, True), *st]
                asm.lmi(f"relax{t}", sz, sc_, terms)
        Ab = sys.A[t] * Ts[t][None, :] / Ts[t + 1][:, None]
        Bb = sys.B[t] * Ss[t][None, :] / Ts[t + 1][:, None]
        terms, const = sig(eye, t + 1)
        const = const - stage(D, t) / np.outer(Ts[t + 1], Ts[t + 1])
        if t == 0:
            AS = (sys.A[t] @ S0) / Ts[t + 1][:, None]
            const -= AS @ AS.T
            if has_u:
                terms += [(-Bb, "V0", AS, True), (-Bb, "Y0", Bb, False)]
        else:
            st, sc_ = sig(-Ab, t, Ab)
            terms += st
            const = const + sc_
            if has_u:
                terms += [(-Bb, f"U{t}", Ab, True), (-Bb, f"Y{t}", Bb, False)]
        asm.lmi(f"rec{t}", nf, const, terms, sub=np.arange(nf))
        if nfix:  # the ec block of the slack is zero (its cc block is identically zero)
            asm.equal(f"rec{t}x", const, terms, np.arange(nf), np.arange(nf, na))
    # terminal and chance bounds (λ_max form: PSD cone of size d_c; trace form: one row)
    outs = {k: outputs(problem, sys, k) for k in problem.constrained(i)}
    for b in bounds:
        lv = problem.levels[b.level]
        if b.kind == "terminal":
            SG = outs[b.level][N, : lv.n_pos] * Ts[N][None, :]
            st, sc_ = sig(-SG, N, SG)
            asm.lmi(b.label, lv.n_pos, b.bound + sc_, st)
        elif b.stage in chance.get(b.level, ()):
            dc = b.rows.shape[0]
            PG = (b.rows @ outs[b.level][b.stage]) * Ts[b.stage][None, :]
            # λ_max form: c I − Φ G Σ Gᵀ Φᵀ ⪰ 0; trace form: tr(c/d_c I − Φ G Σ Gᵀ Φᵀ) = c − tr(…) ≥ 0
            bnd = b.bound * np.eye(dc) / (dc if b.form == "trace" else 1.0)
            st, sc_ = sig(-PG, b.stage, PG)
            asm.lmi(b.label, dc, bnd + sc_, st, form=b.form)
    # input constraints (torque limits, issue 7): one row per stage and joint
    if problem.torque is not None:
        tm = np.zeros((N, model.n)) if torque_mean is None else torque_mean
        input_constraint_rows(asm, sys, list(task.Z), problem.torque, tm, torque_kappa, Ts, Ss, sig, backoff)
    if problem.rows:  # state row bounds (joint limits, issue 12): one row per bound
        sm = np.zeros((N + 1, model.nx)) if state_mean is None else state_mean
        state_constraint_rows(asm, sys, problem.rows, sm, torque_kappa, Ts, sig, backoff)
    c = np.zeros(asm.nvar)
    r, cc, w = svec_idx(nf)
    offset = float(np.trace(Q[0] @ sys.Sigma0))
    for t in range(1, N + 1):
        Qs = Q[t] * np.outer(Ts[t], Ts[t])
        v = asm.vars[f"S{t}"]
        c[v.offset : v.offset + v.size] += Qs[:nf, :nf][r, cc] * w
        if nfix:  # tr(QΣ) = tr(Q_ee S_ee) + 2 tr(Q_ce S_ec) + tr(Q_cc P)
            v = asm.vars[f"C{t}"]
            c[v.offset : v.offset + v.size] += 2.0 * Qs[:nf, nf:].ravel(order="F")
            offset += float(np.trace(Qs[nf:, nf:] @ Pfix[t]))
    for t in range(N):
        name = "Y0" if t == 0 else f"Y{t}"
        if name in asm.vars:
            v = asm.vars[name]
            rp, cp, wp = svec_idx(ps[t])
            c[v.offset : v.offset + v.size] += (R[t] * np.outer(Ss[t], Ss[t]))[rp, cp] * wp
    if scale is None:  # normalise the cost vector of the (state-scaled) variables: max |c| = 1
        cmax = float(np.abs(c).max(initial=0.0))
        scale = cmax if np.isfinite(cmax) and cmax > 0 else 1.0
    prob = asm.problem(c / scale, offset / scale, name=f"hcc-sf level {task.name}")
    return TaskSDP(prob, float(scale), asm.vars, asm.labels, chance, sys, Ts, Ss)
