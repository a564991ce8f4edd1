"""The Lagrange dual of a per-stage level, evaluated by one Riccati sweep (docs/method.md section 11, ``hcc-fast``).

Level ``i``'s problem on its system ``ξ_{τ+1} = Ā_τ ξ_τ + B̄_τ ũ_τ + C̄_τ w_τ``
(:class:`hccbench.hcc.perstage.system.TaskSystem`)
is, with the policy ``ũ_τ = K_τ ξ_τ``,

    min_K  Σ_{τ=0}^{N} tr(Q_τ Σ_τ) + Σ_{τ=0}^{N−1} tr(R_τ K_τ Σ_τ K_τᵀ)
    s.t.   Σ_{τ+1} = (Ā + B̄K) Σ_τ (Ā + B̄K)ᵀ + D,   H_j Σ_{τ_j} H_jᵀ ⪯ I   (j = terminal and chance bounds)

with every bound written in its own units (``H_j = bound^{-1/2} S G`` for the terminal bounds,
``H_j = c^{-1/2} Φ G`` for the chance bounds, own tasks at the preservation margins, exactly as the SDP of
:func:`hccbench.hcc.perstage.assembly.assemble_task`). Its SDP (S-14)/(S-15) is convex; when it is strictly
feasible (the preservation margins make the zero policy of a lower task strictly feasible for the preserved bounds) it
equals its Lagrange dual. For multipliers ``Λ_j ⪰ 0`` the Lagrangian's minimum over ``(Σ, Ũ, Ỹ)`` subject to
(S-14)/(S-15) is an LQG problem with the state cost ``Q̃_τ = Q_τ + Σ_{j: τ_j = τ} H_jᵀ Λ_j H_j``, solved exactly
by the backward Riccati recursion (:func:`hccbench.hcc.riccati.lqr_sweep`)::

    P_N = Q̃_N,  K_τ = −(R_τ + B̄ᵀ P_{τ+1} B̄)^{-1} B̄ᵀ P_{τ+1} Ā,
    P_τ = Q̃_τ + (Ā + B̄K)ᵀ P_{τ+1} (Ā + B̄K) + Kᵀ R K,    V(Λ) = tr(P_0 Σ_0) + Σ_τ tr(P_{τ+1} D),

so the dual function ``g(Λ) = V(Λ) − Σ_j tr Λ_j`` is concave with the gradient
``∇_{Λ_j} g = H_j Σ_{τ_j}(Λ) H_jᵀ − I`` at the LQR closed loop's covariance (forward Lyapunov recursion).
Each evaluation costs O(N n_ξ³). The dual is maximised over ``Λ ⪰ 0`` by L-BFGS (:mod:`hccbench.hcc.perstage.lbfgs`,
:mod:`hccbench.hcc.perstage.dual_solve`) on the factor
``Λ_j = J_0 L_j L_jᵀ`` (``L_j`` square, so the parameterisation loses nothing; a strictly inactive block is a
strongly convex quadratic ``tr((I − HΣHᵀ) L Lᵀ)`` near ``L = 0``, which L-BFGS drives to zero).

Primal recovery: the LQR gain at ``Λ`` is unique (``R_τ = Zᵀ R_u Z ≻ 0``); at the optimal ``Λ*`` its
exactly propagated closed loop is primal optimal (every Lagrangian minimiser has the LQR gain on its
support, and the equality-propagated covariance is the smallest of them, so it is feasible and no more
costly). For an approximate ``Λ`` the exact propagation may miss a bound by a tolerance-sized amount: the
dual is then re-maximised with every bound backed off by a little more than the violation (warm start), until
the exact closed loop meets every bound. Certificate: for a feasible gain the cost ``J`` and any dual value
``g(Λ)`` of the real (unbacked) bounds bracket the optimum, ``g ≤ J* ≤ J``; ``(J − g)/J`` is reported
(``dual_gap``) and includes what the back-off costs.

Torque limits (issue 7, as hcc-sf imposes them): with the mean fixed by the mean part, each bounded
``(τ, joint)`` is an upper bound on the variance of an input row ``h ξ_τ + a ũ_τ`` (:class:`InputBounds`); its
scalar multiplier adds the stage cost ``ν (h ξ + a ũ)²``, i.e. LQR weights with a cross term.

The hierarchy (tasks ``i ≥ 2``, higher policies fixed inside ``sys``: ``Ā = A + B K^f``, ``B̄ = B Z``) has
the same structure, and so has the exact noise hierarchy on the augmented state (:class:`TaskSystem` with a
known trailing block: the LQR propagates it exactly). The mean part, the exact evaluation and the
constraint checks are those of the SDP path (:mod:`hccbench.hcc.perstage.mean`, :mod:`~hccbench.hcc.perstage.recovery`).
This module holds the dual function (:class:`DualProblem`, about 200 lines: its evaluation and gradient share the
batched bound groups); the maximisation and the level solve are in :mod:`hccbench.hcc.perstage.dual_solve`.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from hccbench.hcc import sweep
from hccbench.hcc.bounds import level_bounds
from hccbench.hcc.model import Problem
from hccbench.hcc.perstage.system import TaskSystem
from hccbench.hcc.riccati import lqr_sweep
from hccbench.hcc.rows import RowBound
from hccbench.hcc.torque import TorqueLimits

DUAL = "riccati-dual"
# A dual value above this many unconstrained optima (J_0) proves nothing by itself but, since g(Λ) ≤ J* for every
# Λ, it means the optimum is above 1e8 J_0: treated as infeasible bounds (the dual is unbounded when they are).
INFEASIBLE_RATIO = 1e8


@dataclass(frozen=True)
class Bound:
    """One normalised upper bound ``H Σ_τ Hᵀ ⪯ I`` (``kind="psd"``) or ``tr(H Σ_τ Hᵀ) ≤ 1`` (``"trace"``).

    Attributes:
        label: ``term:{level}`` or ``chance:{level}:{τ}``.
        level: Level index (0-based).
        stage: Stage ``τ`` (1..N).
        H: (d, na) normalised output map on ``ξ``.
        kind: ``"psd"`` (λ_max form, d x d multiplier) or ``"trace"`` (scalar multiplier).
    """

    label: str
    level: int
    stage: int
    H: np.ndarray
    kind: str = "psd"

    @property
    def d(self) -> int:
        """Multiplier size (1 for the trace form)."""
        return 1 if self.kind == "trace" else int(self.H.shape[0])


def task_bounds(problem: Problem, i: int, sys: TaskSystem, backoff: float = 0.0) -> list[Bound]:
    """Level ``i``'s terminal and chance bounds (:func:`hccbench.hcc.bounds.level_bounds`) in their own units.

    Own terminal ``margin·Σ^d`` (when preserving), preserved higher levels at ``Σ^d``; chance bounds at every
    constrained stage, own at ``chance_margin·c``, higher at ``c``; every bound times ``1 − backoff``. The terminal
    map is ``H = Σ̂^{-1/2} S^pos G_N`` and a chance map ``H = Φ G_τ / √c``, both on ``ξ``.
    """
    N = problem.N
    out: list[Bound] = []
    lifted: dict[int, np.ndarray] = {}
    for b in level_bounds(problem, i, backoff):
        lv = problem.levels[b.level]
        if b.kind == "terminal":
            SG = sys.lift(lv.G[N, : lv.n_pos])
            ev, V = np.linalg.eigh(np.atleast_2d(b.bound))
            if ev.min() <= 0:
                raise ValueError(f"level '{lv.name}': sigma_d must be positive definite")
            T = (V / np.sqrt(ev)) @ V.T
            out.append(Bound(b.label, b.level, N, T @ SG))
            continue
        if b.level not in lifted:
            lifted[b.level] = sys.lift(lv.G)
        H = b.rows @ lifted[b.level][b.stage] / math.sqrt(float(b.bound))
        out.append(Bound(b.label, b.level, b.stage, H, b.form))
    return out


def row_bounds(
    rows: Sequence[RowBound], level: int, sys: TaskSystem, mean_dx: np.ndarray, kappa: float, backoff: float = 0.0
) -> list[Bound]:
    """State row bounds (R-1) (:mod:`hccbench.hcc.rows`, joint limits) as normalised bounds ``h Σ_τ hᵀ ≤ 1``.

    With the mean fixed, ``z σ ≤ κ · room`` is ``(r E / b) Σ_τ (r E / b)ᵀ ≤ 1``, ``b = κ · room / z · √(1 − backoff)``:
    a 1 x 1 :class:`Bound` of the level (its multiplier adds ``λ hᵀh`` to the stage's state weight). Stage-0 rows
    are data (only checked).
    """
    out: list[Bound] = []
    for rb in rows:
        if rb.stage == 0:
            continue
        b = rb.std_bound(float(rb.row @ mean_dx[rb.stage]), kappa) * math.sqrt(max(1.0 - backoff, 0.0))
        out.append(Bound(rb.label, level, rb.stage, sys.lift(rb.row[None, :]) / b))
    return out


@dataclass(frozen=True)
class InputBounds:
    """Normalised bounds on the variance of input rows: ``(h ξ_τ + a ũ_τ)`` has variance at most 1.

    For torque limits (issue 7, :mod:`hccbench.hcc.torque`) row ``j`` of stage ``τ`` is
    ``e_jᵀ(H^f_τ ξ + Z_τ ũ)/b_{τ,j}``, ``b = κ (u_max,j − |μ_{τ,j}|)/z`` with the mean fixed by the mean part:
    the (T-1) constraint ``z σ ≤ κ (u_max − |μ|)``. In the Lagrangian a multiplier ``ν ≥ 0`` adds the stage cost
    ``ν (h ξ + a ũ)²``: ``Q += ν hᵀh``, ``R += ν aᵀa`` and the cross term ``N += ν hᵀa`` of :func:`lqr_sweep`;
    the gradient is the row's variance minus 1 at the LQR closed loop.

    Attributes:
        h: Per stage τ = 0..N−1, (m_τ, na).
        a: Per stage, (m_τ, p_τ).
        labels: Per stage, the row labels (``torque:{joint}:{τ}``).
    """

    h: list[np.ndarray]
    a: list[np.ndarray]
    labels: list[list[str]]

    @property
    def rows(self) -> int:
        """Number of bounded rows."""
        return int(sum(x.shape[0] for x in self.h))


def torque_bounds(
    problem: Problem,
    i: int,
    sys: TaskSystem,
    lim: TorqueLimits,
    mean_dev: np.ndarray,
    kappa: float,
    backoff: float = 0.0,
) -> InputBounds:
    """The torque chance constraints of level ``i`` as :class:`InputBounds`.

    The same rows as the SDP's (:func:`hccbench.hcc.perstage.assembly.input_constraint_rows`).

    Args:
        problem: The problem.
        i: Level (0-based).
        sys: Its system (``H^f`` the higher levels' total torque gain on ``ξ``).
        lim: :class:`hccbench.hcc.torque.TorqueLimits`.
        mean_dev: (N, n) mean total torque deviation of levels ``1..i`` (fixed by the mean part).
        kappa: Share ``κ`` of the stochastic room this level may use.
        backoff: Relative tightening of the variance bound.
    """
    N = problem.N
    mu = np.abs(lim.u_ref + mean_dev)
    hs, as_, labs = [], [], []
    for t in range(N):
        Z = problem.levels[i].Z[t]
        rows_h, rows_a, lab = [], [], []
        for j in lim.joints:
            b = kappa * (lim.u_max[j] - mu[t, j]) / lim.z * math.sqrt(max(1.0 - backoff, 0.0))
            rows_h.append(sys.Hf[t][j] / b)
            rows_a.append(Z[j] / b)
            lab.append(f"torque:{int(j)}:{t}")
        hs.append(np.array(rows_h).reshape(len(lab), sys.na))
        as_.append(np.array(rows_a).reshape(len(lab), Z.shape[1]))
        labs.append(lab)
    return InputBounds(hs, as_, labs)


@dataclass
class _Group:
    """Bounds of one multiplier size and kind, stacked: ``H`` (g, d_H, na), stages (g,), x slice."""

    kind: str
    d: int
    idx: np.ndarray
    stages: np.ndarray
    H: np.ndarray
    HtH: np.ndarray | None
    sl: slice
    unique: bool = False  # no two bounds of the group at one stage: Q[stages] += X instead of np.add.at


class DualProblem:
    """``g(Λ)`` and its gradient for one task, in the factor coordinates ``Λ_j = L_j L_jᵀ``.

    The objective handed to the optimiser is ``f(L) = −g_δ(L Lᵀ)/J_0`` (``J_0`` the unconstrained LQR value)
    for the backed-off bounds ``H Σ Hᵀ ⪯ (1 − δ) I`` (``δ`` = :attr:`backoff`): ``g_δ = V − (1 − δ) Σ tr Λ``.
    The factors of the bounds are stored group by group (same size and kind) so that every bound operation
    is one batched call.

    Args:
        sys: The task's system.
        Q: (N+1, na, na) cost weights ``Gᵀ R_x G`` on ``ξ``.
        R: N input weights ``Zᵀ R_u Z``.
        bounds: The normalised bounds.
    """

    def __init__(
        self,
        sys: TaskSystem,
        Q: np.ndarray,
        R: list[np.ndarray],
        bounds: list[Bound],
        inputs: InputBounds | None = None,
    ):
        self.sys, self.Q, self.R, self.bounds = sys, np.ascontiguousarray(Q), R, bounds
        self.inputs = inputs if inputs is not None and inputs.rows else None
        self.A = np.ascontiguousarray(sys.A)
        self.B = [np.ascontiguousarray(b) for b in sys.B]
        self._AB: list[np.ndarray] | None = None  # [A_τ, B_τ] of the numpy sweep, built on its first use
        self.D, self.Sigma0 = sys.D, sys.Sigma0
        self.backoff = 0.0
        self.nevals = 0
        keys: dict[tuple[str, int, int], list[int]] = {}
        for j, b in enumerate(bounds):
            keys.setdefault((b.kind, b.d, int(b.H.shape[0])), []).append(j)
        self.groups: list[_Group] = []
        off = 0
        self.where: list[tuple[int, int]] = [(0, 0)] * len(bounds)  # bound -> (group, position)
        for (kind, d, _dh), js in keys.items():
            H = np.stack([bounds[j].H for j in js])
            HtH = np.einsum("gka,gkb->gab", H, H) if kind == "trace" else None
            n = len(js) * d * d
            stages = np.asarray([bounds[j].stage for j in js])
            g = _Group(kind, d, np.asarray(js), stages, H, HtH, slice(off, off + n), len(set(stages)) == len(js))
            for q, j in enumerate(js):
                self.where[j] = (len(self.groups), q)
            self.groups.append(g)
            off += n
        self.n_state = off
        for g in self.groups:  # int64 stages and contiguous maps for the compiled kernels
            g.stages = np.ascontiguousarray(g.stages, dtype=np.int64)
            g.H = np.ascontiguousarray(g.H, dtype=float)
        self.all_psd = self.inputs is None and all(g.kind == "psd" for g in self.groups)
        if self.inputs is not None:  # one scalar factor per input row, after the state bounds
            self.in_off = np.concatenate([[0], np.cumsum([h.shape[0] for h in self.inputs.h])]).astype(int) + off
            off += self.inputs.rows
        self.nx = off
        self.D3 = np.ascontiguousarray(self.D)
        self.compiled = sweep.available()
        if self.compiled:  # packed stage data of the compiled sweep (hccbench.hcc.sweep), B fixed for the level
            self.Bs, self.Rs, _, self.widths = sweep.pack(self.B, R, None, self.A.shape[1])
            self.Ns0 = np.zeros_like(self.Bs)
        J0, _, _ = self._sweep(self.Q, R, None)
        self.J0 = float(J0) if J0 > 0 else 1.0
        self.ls = self.J0  # Λ = J_0 · L Lᵀ: the factors are O(1) whatever the cost's units
        self.last: tuple[np.ndarray, float, list[np.ndarray], np.ndarray] | None = None
        self.last_tr = self.last_J = 0.0
        self.last_vals: list[np.ndarray] = []

    # -- coordinates
    def _factors(self, x: np.ndarray, inputs: bool = False) -> list[np.ndarray]:
        out = [x[g.sl].reshape(len(g.idx), g.d, g.d) for g in self.groups]
        if inputs and self.inputs is not None:
            out.append(x[self.n_state :].reshape(-1, 1, 1))
        return out

    def lambdas(self, x: np.ndarray) -> list[np.ndarray]:
        """The multipliers ``Λ_j = J_0 L_j L_jᵀ`` in bound order (trace bounds: 1 x 1)."""
        lam = [self.ls * (L @ np.swapaxes(L, 1, 2)) for L in self._factors(x)]
        return [lam[g][q] for g, q in self.where]

    def factor_of(self, lams: list[np.ndarray]) -> np.ndarray:
        """A factor vector ``x`` with ``J_0 L_j L_jᵀ = Λ_j`` (symmetric square roots of the PSD parts)."""
        x = np.zeros(self.nx)
        Ls = self._factors(x)
        for j, lam in enumerate(lams):
            ev, V = np.linalg.eigh(0.5 * (lam + lam.T))
            g, q = self.where[j]
            Ls[g][q] = (V * np.sqrt(np.maximum(ev, 0.0) / self.ls)) @ V.T
        return x

    def warm_factor(self, lams: Mapping[str, np.ndarray], scale: float, floor: float | None = None) -> np.ndarray:
        """A warm start: the multipliers ``lams`` of earlier bounds by label, ``scale · J_0 · I`` for the others.

        The eigenvalues of a given ``Λ_j`` are floored at ``floor · J_0`` (default ``scale``, the cold start's): a
        zero factor has a zero gradient in these coordinates, so an inactive bound must keep room to become
        active. Input rows start cold.
        """
        x = self.initial(scale)
        Ls = self._factors(x)
        low = (scale if floor is None else floor) * self.ls
        for gi, g in enumerate(self.groups):  # one batched eigh per group
            qs, mats = [], []
            for q, j in enumerate(g.idx):
                lam = lams.get(self.bounds[j].label)
                if lam is not None and np.shape(lam) == (g.d, g.d):
                    qs.append(q)
                    mats.append(lam)
            if not qs:
                continue
            lam = np.asarray(mats, dtype=float)
            ev, V = np.linalg.eigh(0.5 * (lam + np.swapaxes(lam, 1, 2)))
            Ls[gi][qs] = (V * np.sqrt(np.maximum(ev, low) / self.ls)[:, None, :]) @ np.swapaxes(V, 1, 2)
        return x

    def initial(self, scale: float) -> np.ndarray:
        """``Λ_j = scale · J_0 · I`` for every bound."""
        x = np.zeros(self.nx)
        for L in self._factors(x, inputs=True):
            L[:] = math.sqrt(scale) * np.eye(L.shape[1])
        return x

    # -- evaluation
    def input_values(self, S: np.ndarray, K: list[np.ndarray]) -> np.ndarray:
        """Variances of the input rows ``(h + a K_τ) Σ_τ (h + a K_τ)ᵀ`` (rows,) (empty without input bounds)."""
        if self.inputs is None:
            return np.zeros(0)
        out = []
        for t, (h, a) in enumerate(zip(self.inputs.h, self.inputs.a)):
            if h.shape[0]:
                Gt = h + a @ K[t] if a.shape[1] else h
                out.append(np.einsum("ia,ab,ib->i", Gt, S[t], Gt))
        return np.concatenate(out) if out else np.zeros(0)

    def _values(self, S: np.ndarray, K: list[np.ndarray] | None = None) -> list[np.ndarray]:
        """Per group the constraint values ``H Σ_τ Hᵀ`` (g, d, d) (trace bounds: (g, 1, 1)).

        With ``K`` and input bounds, the input rows' variances follow as a last (rows, 1, 1) entry.
        """
        out = []
        for g in self.groups:
            if g.kind == "trace":
                assert g.HtH is not None
                out.append(np.einsum("gab,gab->g", g.HtH, S[g.stages])[:, None, None])
            else:
                C = g.H @ S[g.stages] @ np.swapaxes(g.H, 1, 2)
                out.append(0.5 * (C + np.swapaxes(C, 1, 2)))
        if self.inputs is not None and K is not None:
            out.append(self.input_values(S, K)[:, None, None])
        return out

    def evaluate_x(self, x: np.ndarray) -> tuple[float, float, list[np.ndarray], np.ndarray, list[np.ndarray]]:
        """``(V(Λ), Σ tr Λ, K, Σ, per-group values)`` at the factor vector ``x``."""
        Qt = self.Q.copy()
        tr = 0.0
        Ls = self._factors(x)
        for g, L in zip(self.groups, Ls):
            lam = self.ls * (L @ np.swapaxes(L, 1, 2))
            tr += float(np.einsum("gii->", lam))
            if g.kind == "trace":
                assert g.HtH is not None
                add = lam[:, 0, 0][:, None, None] * g.HtH
            else:
                add = np.swapaxes(g.H, 1, 2) @ lam @ g.H
            if g.unique:
                Qt[g.stages] += add
            else:
                np.add.at(Qt, g.stages, add)
        R, Nx = self.R, None
        if self.inputs is not None:
            R, Nx = list(self.R), [None] * len(self.R)
            nu_all = self.ls * x[self.n_state :] ** 2
            tr += float(nu_all.sum())
            for t, (h, a) in enumerate(zip(self.inputs.h, self.inputs.a)):
                if not h.shape[0]:
                    continue
                nu = nu_all[self.in_off[t] - self.n_state : self.in_off[t + 1] - self.n_state][:, None]
                Qt[t] += h.T @ (nu * h)
                R[t] = R[t] + a.T @ (nu * a)
                Nx[t] = h.T @ (nu * a)
        V, K, S = self._sweep(Qt, R, Nx)
        self.nevals += 1
        return V, tr, K, S, self._values(S, K)

    def _sweep(
        self, Qt: np.ndarray, R: list[np.ndarray], Nx: list[np.ndarray | None] | None
    ) -> tuple[float, list[np.ndarray], np.ndarray]:
        """``(V, K, Σ)`` of :func:`hccbench.hcc.riccati.lqr_sweep`, by the compiled sweep when available."""
        if self.compiled:
            if Nx is None:
                Rs, Ns = self.Rs, self.Ns0
            else:
                _, Rs, Ns, _ = sweep.pack(self.B, R, Nx, self.A.shape[1])
            out = sweep.lqr_sweep_packed(self.A, self.Bs, Qt, Rs, Ns, self.Sigma0, self.D3, self.widths)
            if out is not None:
                return out
        if self._AB is None:
            self._AB = [np.ascontiguousarray(np.hstack([self.A[t], self.B[t]])) for t in range(len(self.B))]
        return lqr_sweep(self.A, self.B, Qt, R, self.Sigma0, self.D, self._AB, Nx)

    def _fun_compiled(self, x: np.ndarray) -> tuple[float, np.ndarray]:
        """:meth:`fun` with the bound groups' work compiled too (no input bounds, every group ``psd``).

        The same arithmetic as :meth:`evaluate_x` + :meth:`fun` (:func:`hccbench.hcc.sweep.group_pre`,
        :func:`~hccbench.hcc.sweep.group_post`), without a dozen numpy calls per group and evaluation.
        """
        Qt = self.Q.copy()
        Ls = self._factors(x)
        tr = 0.0
        for g, L in zip(self.groups, Ls):
            tr += sweep.group_pre(Qt, L, g.H, g.stages, self.ls)
        V, K, S = self._sweep(Qt, self.R, None)
        self.nevals += 1
        rhs = 1.0 - self.backoff
        gscale = -2.0 * self.ls / self.J0
        grad = np.empty_like(x)
        vals, lagr = [], 0.0
        for g, L in zip(self.groups, Ls):
            C, G, lg = sweep.group_post(S, L, g.H, g.stages, self.ls, gscale, rhs)
            grad[g.sl] = G.ravel()
            vals.append(C)
            lagr += lg
        self.last = (x.copy(), V - tr, K, S)
        self.last_vals = vals
        self.last_tr, self.last_J = tr, V - lagr
        return -(V - rhs * tr) / self.J0, grad

    def fun(self, x: np.ndarray) -> tuple[float, np.ndarray]:
        """``f(x) = −g_δ(J_0 L Lᵀ)/J_0`` and its gradient ``−2 (H Σ Hᵀ − (1−δ) I) L`` per block."""
        if self.compiled and self.all_psd:
            return self._fun_compiled(x)
        V, tr, K, S, vals = self.evaluate_x(x)
        rhs = 1.0 - self.backoff
        grad = np.empty_like(x)
        sls = [g.sl for g in self.groups] + ([slice(self.n_state, self.nx)] if self.inputs is not None else [])
        for sl, L, C in zip(sls, self._factors(x, inputs=True), vals):
            Gm = C - rhs * np.eye(C.shape[1])
            grad[sl] = (-2.0 * self.ls / self.J0 * (Gm @ L)).ravel()
        # the certificate uses the unbacked dual value g_0 = V − Σ tr Λ ≤ J* (a lower bound of the real problem);
        # the closed loop's own cost is J = V − Σ ⟨Λ_j, H_j Σ H_jᵀ⟩ (V is the Lagrangian at the LQR loop)
        lagr = self.ls * sum(
            float(np.einsum("gij,gij->", L @ np.swapaxes(L, 1, 2), C))
            for L, C in zip(self._factors(x, inputs=True), vals)
        )
        self.last = (x.copy(), V - tr, K, S)
        self.last_vals = vals
        self.last_tr, self.last_J = tr, V - lagr
        return -(V - rhs * tr) / self.J0, grad

    def violation(self, S: np.ndarray, K: list[np.ndarray] | None = None) -> float:
        """Largest ``λ_max(H Σ Hᵀ) − 1`` (trace: ``tr − 1``; input rows: variance − 1) over the bounds (unbacked).

        At the last evaluated point (``S``, ``K`` of :attr:`last`) the constraint values of that evaluation are
        reused; 1 x 1 values need no eigenvalue solve.
        """
        vals = self.last_vals if self.last is not None and S is self.last[3] else self._values(S, K)
        return max_eigenvalue(vals) - 1.0


def max_eigenvalue(mats: Sequence[np.ndarray]) -> float:
    """``max_j λ_max(C_j)`` over stacks of symmetric matrices (g, d, d), with eigenvalue solves only where needed.

    Every ``λ_max(C_j)`` lies in ``[max_i C_j,ii, max_i Σ_k |C_j,ik|]`` (Rayleigh quotient, Gershgorin). The matrix
    with the largest diagonal entry is solved first; its ``λ_max`` is a lower bound of the maximum, and only the
    matrices whose Gershgorin bound reaches it can hold a larger one (exactly the same maximum; most bounds are
    inactive, far inside, and skipped).
    """
    mats = [C for C in mats if C.shape[0]]
    if not mats:
        return -np.inf
    diag = [np.einsum("gii->gi", C).max(axis=1) for C in mats]
    k = int(np.argmax([d.max() for d in diag]))
    j = int(np.argmax(diag[k]))
    best = float(np.linalg.eigvalsh(mats[k][j])[-1]) if mats[k].shape[1] > 1 else float(mats[k][j, 0, 0])
    for C in mats:
        if C.shape[1] == 1:
            best = max(best, float(C[:, 0, 0].max()))
            continue
        cand = C[np.abs(C).sum(axis=2).max(axis=1) >= best]
        if cand.shape[0]:
            best = max(best, float(np.linalg.eigvalsh(cand)[:, -1].max()))
    return best


def shift_multipliers(lams: Mapping[str, np.ndarray], k: int) -> dict[str, np.ndarray]:
    """Multipliers of a solve keyed for a re-solve ``k`` stages later (receding horizon).

    A bound's label ends in its stage (``chance:{level}:{τ}``, ``{row}:{τ}``) counted from the solve's start, so
    ``τ ↦ τ − k``; a bound whose stage is no longer ahead (``τ − k < 1``) is dropped; ``term:{level}`` is kept.
    """
    out: dict[str, np.ndarray] = {}
    for label, lam in lams.items():
        head, _, tail = label.rpartition(":")
        if label.startswith("term:") or not tail.isdigit():
            out[label] = lam
        elif int(tail) - k >= 1:
            out[f"{head}:{int(tail) - k}"] = lam
    return out
