"""Riccati dual method for the per-stage covariance problem of docs/method.md section 11 (``hcc-fast``).

Task ``i``'s problem on its system ``ξ_{τ+1} = Ā_τ ξ_τ + B̄_τ ũ_τ + C̄ w_τ`` (:class:`hccbench.hcc.sf.TaskSystem`)
is, with the policy ``ũ_τ = K_τ ξ_τ``,

    min_K  Σ_{τ=0}^{N} tr(Q_τ Σ_τ) + Σ_{τ=0}^{N−1} tr(R_τ K_τ Σ_τ K_τᵀ)
    s.t.   Σ_{τ+1} = (Ā + B̄K) Σ_τ (Ā + B̄K)ᵀ + D,   H_j Σ_{τ_j} H_jᵀ ⪯ I   (j = terminal and chance bounds)

with every bound written in its own units (``H_j = bound^{-1/2} S G`` for the terminal bounds,
``H_j = c^{-1/2} Φ G`` for the chance bounds, own tasks at the preservation margins, exactly as the SDP of
:func:`hccbench.hcc.sf.assemble_task`). Its SDP (S-14)/(S-15) is convex; when it is strictly feasible (the
preservation margins make the zero policy of a lower task strictly feasible for the preserved bounds) it
equals its Lagrange dual. For multipliers ``Λ_j ⪰ 0`` the Lagrangian's minimum over ``(Σ, Ũ, Ỹ)`` subject to
(S-14)/(S-15) is an LQG problem with the state cost ``Q̃_τ = Q_τ + Σ_{j: τ_j = τ} H_jᵀ Λ_j H_j``, solved exactly
by the backward Riccati recursion (:func:`lqr_sweep`)::

    P_N = Q̃_N,  K_τ = −(R_τ + B̄ᵀ P_{τ+1} B̄)^{-1} B̄ᵀ P_{τ+1} Ā,
    P_τ = Q̃_τ + (Ā + B̄K)ᵀ P_{τ+1} (Ā + B̄K) + Kᵀ R K,    V(Λ) = tr(P_0 Σ_0) + Σ_τ tr(P_{τ+1} D),

so the dual function ``g(Λ) = V(Λ) − Σ_j tr Λ_j`` is concave with the gradient
``∇_{Λ_j} g = H_j Σ_{τ_j}(Λ) H_jᵀ − I`` at the LQR closed loop's covariance (forward Lyapunov recursion).
Each evaluation costs O(N n_ξ³). The dual is maximised over ``Λ ⪰ 0`` by L-BFGS (:func:`lbfgs`) on the factor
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
constraint checks are those of :mod:`hccbench.hcc.sf`.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy.linalg import lapack, solve_triangular

from hccbench import conic
from hccbench.hcc import sf, torque

DUAL = "riccati-dual"
# A dual value above this many unconstrained optima (J_0) proves nothing by itself but, since g(Λ) ≤ J* for every
# Λ, it means the optimum is above 1e8 J_0: treated as infeasible bounds (the dual is unbounded when they are).
INFEASIBLE_RATIO = 1e8


# ------------------------------------------------------------ LQR sweeps
_POSV = lapack.get_lapack_funcs("posv", dtype=np.float64)


def _spd_solve(H: np.ndarray, M: np.ndarray) -> np.ndarray:
    """``H^{-1} M`` for a symmetric positive definite ``H`` (Cholesky; least squares if it is not PD)."""
    _, x, info = _POSV(H, M)
    if info != 0:
        return np.linalg.lstsq(H, M, rcond=None)[0]
    return x


def lqr_sweep(
    A: np.ndarray,
    B: list[np.ndarray],
    Q: np.ndarray,
    R: list[np.ndarray],
    Sigma0: np.ndarray,
    D: np.ndarray,
    AB: list[np.ndarray] | None = None,
    Nx: list[np.ndarray | None] | None = None,
) -> tuple[float, list[np.ndarray], np.ndarray]:
    """Finite-horizon LQG with time-varying data: value, optimal gains and closed-loop covariances.

    Backward: ``P_N = Q_N``, ``K_τ = −(R_τ + B_τᵀ P_{τ+1} B_τ)^{-1} B_τᵀ P_{τ+1} A_τ``,
    ``P_τ = Q_τ + A_τᵀ P_{τ+1} A_τ + (B_τᵀ P_{τ+1} A_τ)ᵀ K_τ`` (symmetrised).
    Value ``tr(P_0 Σ_0) + Σ_{τ<N} tr(P_{τ+1} D)``. Forward: ``Σ_{τ+1} = A_cl Σ_τ A_clᵀ + D`` with
    ``A_cl = A_τ + B_τ K_τ``.

    Args:
        A: (N, na, na) state matrices.
        B: N input matrices (na, p_τ); ``p_τ = 0`` is allowed (no input at that stage).
        Q: (N+1, na, na) PSD state weights.
        R: N input weights (p_τ, p_τ), positive definite.
        Sigma0: (na, na) initial covariance.
        D: (na, na) per-step noise covariance.
        AB: Optional precomputed ``[A_τ, B_τ]`` (na x (na + p_τ)) per stage (one product gives ``ĀᵀPĀ``,
            ``B̄ᵀPĀ`` and ``B̄ᵀPB̄``).
        Nx: Optional cross weights (na x p_τ, or None) of the stage cost ``ξᵀQξ + 2ξᵀN ũ + ũᵀRũ``: then
            ``M = B̄ᵀPĀ + Nᵀ``, ``K = −(R + B̄ᵀPB̄)^{-1} M``, ``P = Q + ĀᵀPĀ + Mᵀ K``.

    Returns:
        ``(value, K, Σ)`` with ``K`` a list of N gains (p_τ, na) and ``Σ`` (N+1, na, na).
    """
    N, na = A.shape[0], A.shape[1]
    Ps = np.empty((N + 1, na, na))
    P = Q[N]
    Ps[N] = P
    K: list[np.ndarray] = [np.zeros((0, na))] * N
    Acl = np.empty_like(A)
    if AB is None:
        AB = [np.hstack([A[t], B[t]]) for t in range(N)]
    for t in range(N - 1, -1, -1):
        Bt, ABt = B[t], AB[t]
        W = ABt.T @ (P @ ABt)  # [[ĀᵀPĀ, ĀᵀPB̄], [B̄ᵀPĀ, B̄ᵀPB̄]]
        if Bt.shape[1]:
            M = W[na:, :na]  # B̄ᵀ P Ā
            if Nx is not None and Nx[t] is not None:
                M = M + Nx[t].T
            Kt = -_spd_solve(R[t] + W[na:, na:], M)
            K[t] = Kt
            P = Q[t] + W[:na, :na] + M.T @ Kt
            Acl[t] = A[t] + Bt @ Kt
        else:
            P = Q[t] + W
            Acl[t] = A[t]
        P = 0.5 * (P + P.T)  # keeps g(Λ) smooth to round-off (L-BFGS line searches need it)
        Ps[t] = P
    value = float(np.vdot(Ps[0], Sigma0)) + float(np.einsum("tij,ij->", Ps[1:], D))
    S = np.empty((N + 1, na, na))
    S[0] = Sigma0
    St = Sigma0
    AclT = np.swapaxes(Acl, 1, 2)
    for t in range(N):
        St = Acl[t] @ St @ AclT[t] + D
        S[t + 1] = St
    S = 0.5 * (S + np.swapaxes(S, 1, 2))
    return value, K, S


# ------------------------------------------------------------ the dual problem
@dataclass(frozen=True)
class Bound:
    """One normalised upper bound ``H Σ_τ Hᵀ ⪯ I`` (``kind="psd"``) or ``tr(H Σ_τ Hᵀ) ≤ 1`` (``"trace"``).

    Attributes:
        label: ``term:{task}`` or ``chance:{task}:{τ}``.
        task: Task index (0-based).
        stage: Stage ``τ`` (1..N).
        H: (d, na) normalised output map on ``ξ``.
        kind: ``"psd"`` (λ_max form, d x d multiplier) or ``"trace"`` (scalar multiplier).
    """

    label: str
    task: int
    stage: int
    H: np.ndarray
    kind: str = "psd"

    @property
    def d(self) -> int:
        """Multiplier size (1 for the trace form)."""
        return 1 if self.kind == "trace" else int(self.H.shape[0])


def task_bounds(
    model: sf.LinearModel, tasks: list[sf.SFTask], i: int, sys: sf.TaskSystem, opts: sf.SFOptions
) -> list[Bound]:
    """Task ``i``'s terminal and chance bounds, as :func:`hccbench.hcc.sf.assemble_task` writes them.

    Own terminal ``margin·Σ^d`` (when preserving), preserved higher tasks at ``Σ^d``; chance bounds at every
    stage of ``opts.chance_stages`` (default 1..N−1), own at ``chance_margin·c``, higher at ``c``; every bound
    times ``1 − opts.backoff``.
    """
    N = model.N
    higher = list(range(i)) if opts.preserve else []
    out: list[Bound] = []
    for k in [*higher, i]:
        tk = tasks[k]
        SG = sys.lift(model.G[k][N, : tk.n_pos])
        bound = tk.sigma_d * (opts.margin if (k == i and opts.preserve) else 1.0) * (1.0 - opts.backoff)
        ev, V = np.linalg.eigh(np.atleast_2d(bound))
        if ev.min() <= 0:
            raise ValueError(f"task '{tk.name}': sigma_d must be positive definite")
        T = (V / np.sqrt(ev)) @ V.T
        out.append(Bound(f"term:{tk.name}", k, N, T @ SG))
    if opts.chance == "off":
        return out
    stages = list(opts.chance_stages if opts.chance_stages is not None else range(1, N))
    cm = sf._chance_margin(opts)
    for k in [*higher, i]:
        tk = tasks[k]
        if tk.chance_bound is None:
            continue
        cb = tk.chance_bound * (cm if k == i else 1.0) * (1.0 - opts.backoff)
        G = sys.lift(model.G[k])
        for t in stages:
            H = tk.chance_sel @ G[t] / math.sqrt(cb)
            out.append(Bound(f"chance:{tk.name}:{t}", k, t, H, "trace" if opts.chance == "trace" else "psd"))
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
    model: sf.LinearModel,
    i: int,
    sys: sf.TaskSystem,
    lim: Any,
    mean_dev: np.ndarray,
    kappa: float,
    backoff: float = 0.0,
) -> InputBounds:
    """The torque chance constraints of level ``i`` as :class:`InputBounds` (as :func:`sf.input_constraint_rows`).

    Args:
        model: Linear model.
        i: Level (0-based).
        sys: Its system (``H^f`` the higher levels' total torque gain on ``ξ``).
        lim: :class:`hccbench.hcc.torque.TorqueLimits`.
        mean_dev: (N, n) mean total torque deviation of levels ``1..i`` (fixed by the mean part).
        kappa: Share ``κ`` of the stochastic room this level may use.
        backoff: Relative tightening of the variance bound.
    """
    N = model.N
    mu = np.abs(lim.u_ref + mean_dev)
    hs, as_, labs = [], [], []
    for t in range(N):
        Z = model.Z[i][t]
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
        sys: sf.TaskSystem,
        Q: np.ndarray,
        R: list[np.ndarray],
        bounds: list[Bound],
        inputs: InputBounds | None = None,
    ):
        self.sys, self.Q, self.R, self.bounds = sys, np.ascontiguousarray(Q), R, bounds
        self.inputs = inputs if inputs is not None and inputs.rows else None
        self.A = np.ascontiguousarray(sys.A)
        self.B = [np.ascontiguousarray(b) for b in sys.B]
        self.AB = [np.ascontiguousarray(np.hstack([self.A[t], self.B[t]])) for t in range(len(self.B))]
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
            g = _Group(kind, d, np.asarray(js), np.asarray([bounds[j].stage for j in js]), H, HtH, slice(off, off + n))
            for q, j in enumerate(js):
                self.where[j] = (len(self.groups), q)
            self.groups.append(g)
            off += n
        self.n_state = off
        if self.inputs is not None:  # one scalar factor per input row, after the state bounds
            self.in_off = np.concatenate([[0], np.cumsum([h.shape[0] for h in self.inputs.h])]).astype(int) + off
            off += self.inputs.rows
        self.nx = off
        J0, _, _ = lqr_sweep(self.A, self.B, self.Q, R, self.Sigma0, self.D)
        self.J0 = float(J0) if J0 > 0 else 1.0
        self.ls = self.J0  # Λ = J_0 · L Lᵀ: the factors are O(1) whatever the cost's units
        self.last: tuple[np.ndarray, float, list[np.ndarray], np.ndarray] | None = None
        self.last_tr = self.last_J = 0.0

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
                np.add.at(Qt, g.stages, lam[:, 0, 0][:, None, None] * g.HtH)
            else:
                np.add.at(Qt, g.stages, np.swapaxes(g.H, 1, 2) @ lam @ g.H)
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
        V, K, S = lqr_sweep(self.A, self.B, Qt, R, self.Sigma0, self.D, self.AB, Nx)
        self.nevals += 1
        return V, tr, K, S, self._values(S, K)

    def fun(self, x: np.ndarray) -> tuple[float, np.ndarray]:
        """``f(x) = −g_δ(J_0 L Lᵀ)/J_0`` and its gradient ``−2 (H Σ Hᵀ − (1−δ) I) L`` per block."""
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
        self.last_tr, self.last_J = tr, V - lagr
        return -(V - rhs * tr) / self.J0, grad

    def violation(self, S: np.ndarray, K: list[np.ndarray] | None = None) -> float:
        """Largest ``λ_max(H Σ Hᵀ) − 1`` (trace: ``tr − 1``; input rows: variance − 1) over the bounds (unbacked)."""
        v = -np.inf
        for C in self._values(S, K):
            v = max(v, float(np.linalg.eigvalsh(C)[:, -1].max()) - 1.0)
        return float(v)


@dataclass(frozen=True)
class DualOptions:
    """Settings of the dual maximisation.

    Attributes:
        max_iter: Dual evaluations per (back-off) round.
        gap_tol: Stop a round once the exact closed loop meets the real bounds (``feas_tol``) and the
            relative duality gap of the round's backed-off problem is below this.
        feas_tol: Relative violation of the (unbacked) bounds accepted as met (the SDP path's exact check
            uses ``accept_tol`` = 1e-4; this is far tighter).
        backoff0: Back-off of the first round (relative): the exact closed loop then meets the real bounds
            as soon as it is within ``backoff0`` of the backed-off ones.
        stall: Iterations a round may spend with its gap below ``gap_tol`` in magnitude but the exact closed
            loop still outside the real bounds (by at most ``stall_violation``) before it ends and the next
            round backs off further (the back-off costs about ``backoff · Σ tr Λ / J`` relative, included in
            the reported gap).
        stall_violation: See ``stall``.
        max_rounds: Back-off rounds (each warm-started from the previous multipliers).
        init: Initial multipliers ``Λ_j = init · J_0 · I`` (``J_0`` the unconstrained LQR value; the factored
            parameterisation needs a nonzero start, and one far below the optimum grows only slowly:
            measured on the DIPC at N = 40, 580 evaluations from ``Λ = 10⁻² I`` in cost units).
        memory: L-BFGS memory.
    """

    max_iter: int = 4000
    gap_tol: float = 1e-6
    feas_tol: float = 1e-9
    backoff0: float = 1e-7
    stall: int = 20
    stall_violation: float = 1e-5
    max_rounds: int = 8
    init: float = 1e-2
    memory: int = 60


@dataclass
class DualSolution:
    """Outcome of :func:`solve_dual`.

    Attributes:
        status: ``"optimal"`` (feasible, certified gap), ``"inaccurate"`` (feasible, gap above tolerance),
            ``"infeasible"`` (the dual grew past :data:`INFEASIBLE_RATIO` J_0) or ``"numerical_error"`` (no
            feasible closed loop found).
        K: N gains (p_τ x na) of the recovered policy.
        Sigma: (N+1, na, na) its exact closed-loop covariance.
        lams: The multipliers.
        cost: Its exact cost ``J``.
        dual_value: ``g(Λ) = V(Λ) − Σ tr Λ_j`` of the real (unbacked) bounds: a lower bound of the optimum.
        info: JSON-ready diagnostics.
    """

    status: str
    K: list[np.ndarray]
    Sigma: np.ndarray
    lams: list[np.ndarray]
    cost: float
    dual_value: float
    info: dict[str, Any] = field(default_factory=dict)


class _Stop(Exception):
    pass


def _two_loop(g: np.ndarray, S: np.ndarray, Y: np.ndarray, SY: np.ndarray) -> np.ndarray:
    """``H g`` of the L-BFGS two-loop recursion, written with the k x k matrix ``SY = S Yᵀ`` (rows = pairs).

    First loop ``a_i = ρ_i s_iᵀ(g − Σ_{j>i} a_j y_j)`` is the upper-triangular system
    ``(diag(SY) + triu(SY, 1)) a = S g``; with ``r_0 = γ (g − Yᵀ a)``, ``γ = s_kᵀy_k / y_kᵀy_k``, the second
    loop ``c_i = a_i − ρ_i y_iᵀ(r_0 + Σ_{j<i} c_j s_j)`` is the lower-triangular system
    ``(diag(SY) + tril(SYᵀ, −1)) c = diag(SY) a − Y r_0``, and ``H g = r_0 + Sᵀ c`` (six matrix-vector
    products instead of 4k vector operations).
    """
    dg = np.diag(SY)
    a = solve_triangular(np.triu(SY), S @ g, lower=False, check_finite=False)
    gamma = float(dg[-1]) / float(Y[-1] @ Y[-1])
    r0 = gamma * (g - Y.T @ a)
    c = solve_triangular(np.tril(SY.T), dg * a - Y @ r0, lower=True, check_finite=False)
    return r0 + S.T @ c


def lbfgs(
    fun: Any,
    x0: np.ndarray,
    callback: Any,
    max_evals: int,
    memory: int = 30,
    c1: float = 1e-4,
) -> tuple[np.ndarray, str, int]:
    """Minimise a smooth ``fun(x) -> (f, ∇f)`` by L-BFGS with a backtracking (Armijo) line search.

    Written out (instead of ``scipy.optimize``'s L-BFGS-B) for two measured reasons: its Fortran core's BLAS
    calls slowed down 3-10x under a multi-threaded BLAS on a loaded 2-core machine (measured; the evaluations here
    cost 0.1-1 ms, so the optimiser's overhead matters), and its line search gave up on round-off-level
    noise. Here, where ``f`` is within round-off of the current value, a step is accepted when it does not
    overshoot the minimum along the direction, judged by the slope (the gradient stays accurate where ``f``
    cancels). Two-loop recursion (:func:`_two_loop`) with ``H_0 = (sᵀy / yᵀy) I``; a pair is stored only
    when ``sᵀy > 0`` (curvature); a non-descent direction resets the memory. ``callback(x)`` is called after
    every accepted step and may raise to stop.

    Returns:
        ``(x, message, iterations)``.
    """
    x = np.array(x0, dtype=float)
    f, g = fun(x)
    nev = 1
    n = x.shape[0]
    S = np.empty((0, n))
    Y = np.empty((0, n))
    SY = np.empty((0, 0))
    it = 0
    while nev < max_evals:
        if S.shape[0]:
            d = -_two_loop(g, S, Y, SY)
        else:
            gn = float(np.linalg.norm(g))
            if gn == 0.0:
                return x, "zero gradient", it
            d = -g * min(1.0, 1.0 / gn)
        gd = float(g @ d)
        if not gd < 0.0:  # not a descent direction: restart from the scaled gradient
            S, Y, SY = S[:0], Y[:0], SY[:0, :0]
            d = -g * min(1.0, 1.0 / max(float(np.linalg.norm(g)), 1e-300))
            gd = float(g @ d)
        step = 1.0
        noise = 1e-12 * max(1.0, abs(f))  # f = V − Σ tr Λ cancels: differences below this are round-off
        while True:
            xn = x + step * d
            fn, gn_ = fun(xn)
            nev += 1
            if np.isfinite(fn):
                dn = float(gn_ @ d)
                if fn <= f + c1 * step * gd:  # Armijo
                    break
                if fn <= f + noise and dn <= 0.9 * abs(gd):  # within round-off: the slope decides (no overshoot)
                    break
            if nev >= max_evals or step < 1e-10:
                return x, "line search failed", it
            if not np.isfinite(fn):
                step *= 0.25
            elif fn <= f + noise:  # secant on the slope
                step *= max(0.1, min(0.5, -gd / (dn - gd)))
            else:  # quadratic interpolation of f
                step *= max(0.1, min(0.5, -0.5 * gd * step / (fn - f - gd * step)))
        sv, yv = xn - x, gn_ - g
        sy = float(sv @ yv)
        if sy > 1e-12 * float(np.linalg.norm(sv) * np.linalg.norm(yv)):
            k = S.shape[0]
            keep = slice(1, None) if k >= memory else slice(None)
            S, Y = np.vstack([S[keep], sv]), np.vstack([Y[keep], yv])
            new = np.zeros((S.shape[0], S.shape[0]))
            new[:-1, :-1] = SY[keep, keep]
            new[:-1, -1] = S[:-1] @ yv
            new[-1, :] = Y @ sv
            SY = new
        x, f, g = xn, fn, gn_
        it += 1
        callback(x)
    return x, "evaluation limit", it


def primal_cost(prob: DualProblem, K: list[np.ndarray], S: np.ndarray) -> float:
    """``Σ tr(Q Σ) + Σ tr(R K Σ Kᵀ)`` of a closed loop (exact, unscaled)."""
    N = len(K)
    J = float(sum(np.vdot(prob.Q[t], S[t]) for t in range(N + 1)))
    J += float(sum(np.vdot(prob.R[t], K[t] @ S[t] @ K[t].T) for t in range(N) if K[t].shape[0]))
    return J


def solve_dual(prob: DualProblem, opts: DualOptions | None = None, x0: np.ndarray | None = None) -> DualSolution:
    """Maximise the dual of one task by L-BFGS, recover the LQR gain and back off until it is feasible.

    Args:
        prob: The dual problem.
        opts: Settings.
        x0: Warm start (factor vector), else ``Λ_j = init · I``.

    Returns:
        The :class:`DualSolution`; never raises for non-convergence (the status says it).
    """
    opts = opts or DualOptions()
    t0 = time.perf_counter()
    if x0 is None:
        x0 = prob.initial(opts.init)
    x = x0.copy()
    rounds: list[dict[str, Any]] = []
    best: DualSolution | None = None
    backoff = opts.backoff0
    for _rnd in range(opts.max_rounds):
        prob.backoff = backoff
        state: dict[str, Any] = {"it": 0}

        def cb(xk: np.ndarray, state: dict[str, Any] = state, backoff: float = backoff) -> None:
            state["it"] += 1
            last = prob.last
            if last is None or not np.array_equal(last[0], xk):
                prob.fun(xk)
                last = prob.last
            assert last is not None
            _, g, K, S = last
            viol = prob.violation(S, K)
            J = prob.last_J
            state["x"] = xk.copy()
            if g > INFEASIBLE_RATIO * prob.J0:  # the dual grows without bound: the bounds are infeasible
                state["unbounded"] = True
                raise _Stop
            # gap of the backed-off problem: g_δ = g_0 + δ Σ tr Λ
            gap = (J - g - backoff * prob.last_tr) / abs(J) if J else 0.0
            if viol <= opts.feas_tol and gap <= opts.gap_tol:
                raise _Stop
            if abs(gap) <= opts.gap_tol and viol <= opts.stall_violation:
                # converged in cost, a hair outside the real bounds: the last digits of the multipliers come
                # slowly (measured: DIPC N = 40, gap after 36 evaluations, feasible after 580), so after
                # `stall` such iterations the round ends and the next backs off further
                state["stall"] = state.get("stall", 0) + 1
                if state["stall"] > opts.stall:
                    raise _Stop

        nev0 = prob.nevals
        msgs: list[str] = []
        # a line search that round-off defeats ends a run: restart (fresh memory) while it still makes progress
        while prob.nevals - nev0 < opts.max_iter:
            it0 = state["it"]
            try:
                x, msg, _ = lbfgs(prob.fun, x, cb, opts.max_iter - (prob.nevals - nev0), opts.memory)
                msgs.append(msg)
                if state["it"] - it0 < 3:
                    break
            except _Stop:
                x = state["x"]
                msgs.append(
                    "unbounded"
                    if state.get("unbounded")
                    else "stalled"
                    if state.get("stall", 0) > opts.stall
                    else "certified"
                )
                break
        prob.fun(x)
        assert prob.last is not None
        _, g, K, S = prob.last
        viol = prob.violation(S, K)
        J = prob.last_J
        lams = prob.lambdas(x)
        gap_backed = (J - g - backoff * prob.last_tr) / abs(J) if J else 0.0
        rounds.append(
            {
                "backoff": backoff,
                "iterations": state["it"],
                "evaluations": prob.nevals - nev0,
                "violation": viol,
                "cost": J,
                "dual_value": g,
                "gap_rel": (J - g) / abs(J) if J else 0.0,
                "gap_backed_rel": gap_backed,
                "messages": msgs,
            }
        )
        if state.get("unbounded"):
            best = DualSolution(conic.INFEASIBLE, K, S, lams, J, g, {})
            break
        if viol <= opts.feas_tol:
            status = conic.OPTIMAL if gap_backed <= 10.0 * opts.gap_tol else conic.INACCURATE
            best = DualSolution(status, K, S, lams, J, g, {})
            break
        # back off every bound by a little more than the violation (at least doubling it: a round that stalls
        # at the accuracy its evaluations allow needs the backed-off optimum further inside), warm start
        backoff = max(backoff + 2.0 * viol, 4.0 * backoff)
    if best is None:
        best = DualSolution(conic.NUMERICAL_ERROR, K, S, lams, J, g, {})
    best.info = {
        "method": DUAL,
        "rounds": rounds,
        "backoff": backoff,
        "evaluations": prob.nevals,
        "n_multipliers": prob.nx,
        "n_bounds": len(prob.bounds),
        "active_bounds": [b.label for b, lam in zip(prob.bounds, best.lams) if np.trace(lam) > 1e-8 * prob.J0],
        "dual_gap": (best.cost - best.dual_value) / abs(best.cost) if best.cost else 0.0,
        "violation": rounds[-1]["violation"],
        "J0": prob.J0,
        "time": time.perf_counter() - t0,
    }
    return best


# ------------------------------------------------------------ one task, the stack


def solve_task(
    model: sf.LinearModel,
    tasks: list[sf.SFTask],
    i: int,
    sys: sf.TaskSystem,
    opts: sf.SFOptions,
    dopts: DualOptions | None = None,
    fallback: conic.SDPSolver | None = None,
    deadline: float | None = None,
) -> sf.TaskResult:
    """Priority level ``i`` by the dual method (same problem, checks and result as :func:`sf.solve_task`).

    The recovered gains are evaluated exactly (:func:`sf.evaluate_policy`) and every constraint of the task
    and of the preserved higher tasks re-checked (:func:`sf.check_constraints`). When the dual method finds no
    feasible closed loop and ``fallback`` is given, the level is solved by the SDP path with that back-end
    (``info["method"] = "sdp-fallback"``).
    """
    N = model.N
    task = tasks[i]
    t0 = time.perf_counter()
    ks = [*range(i), i] if opts.preserve else [i]
    floor_msg = sf.noise_floor_violation(model, tasks, i, sys, opts)
    if floor_msg:
        info0 = {"name": task.name, "hierarchy": sys.hierarchy, "method": DUAL, "time": time.perf_counter() - t0}
        return sf.TaskResult(task.name, conic.INFEASIBLE, floor_msg, sys=sys, info=info0)
    lim, t_mean, t_kappa, inputs = opts.torque, None, 1.0, None
    if lim is not None:  # torque chance constraints (as sf.solve_task): the mean part fixes μ_u, then the room
        ub0, m0, _, _ = sf.solve_mean(model, tasks, i, sys, opts.preserve)
        t_mean = sf.torque_mean_deviation(model, i, sys, ub0, m0)
        fixed = t_mean if np.abs(t_mean).max(initial=0.0) > 1e-12 else None
        tmsg = torque.reference_violation(lim, fixed, f"task '{task.name}'")
        if tmsg:
            info0 = {"name": task.name, "hierarchy": sys.hierarchy, "method": DUAL, "time": time.perf_counter() - t0}
            return sf.TaskResult(task.name, conic.INFEASIBLE, tmsg, sys=sys, info=info0)
        t_kappa = torque.level_factor(i, len(tasks), sf._chance_margin(opts))
        inputs = torque_bounds(model, i, sys, lim, t_mean, t_kappa, opts.backoff)
    Q, R = sf._cost_mats(model, sys, i, task)
    bounds = task_bounds(model, tasks, i, sys, opts)
    prob = DualProblem(sys, Q, R, bounds, inputs)
    build_time = time.perf_counter() - t0
    ts = time.perf_counter()
    dsol = solve_dual(prob, dopts)
    solve_time = time.perf_counter() - ts
    info: dict[str, Any] = {
        "name": task.name,
        "hierarchy": sys.hierarchy,
        "method": DUAL,
        "backend": DUAL,
        "solver_status": dsol.status,
        "build_time": build_time,
        "solver_setup_time": 0.0,
        "solve_time": solve_time,
        "iterations": sum(max(int(r["iterations"]), 0) for r in dsol.info["rounds"]),
        "dual": dsol.info,
        "sizes": {
            "n_multipliers": prob.nx,
            "n_bounds": len(bounds),
            "n_input_rows": 0 if inputs is None else inputs.rows,
            "state_dim": sys.na,
            "horizon": N,
        },
    }
    if dsol.status not in (conic.OPTIMAL, conic.INACCURATE):
        if fallback is not None and dsol.status != conic.INFEASIBLE:
            r = sf.solve_task(model, tasks, i, sys, fallback, opts, deadline)
            r.info["method"] = "sdp-fallback"
            r.info["dual"] = dsol.info
            r.info["build_time"] = r.info.get("build_time", 0.0) + build_time
            r.info["solve_time"] = r.info.get("solve_time", 0.0) + solve_time
            return r
        info["time"] = time.perf_counter() - t0
        msg = (
            f"task '{task.name}': the bounds are infeasible (the dual is unbounded)"
            if dsol.status == conic.INFEASIBLE
            else f"task '{task.name}': the dual method found no feasible closed loop (violation "
            f"{dsol.info['violation']:.3g})"
        )
        return sf.TaskResult(task.name, dsol.status, msg, sys=sys, info=info)
    K = dsol.K
    ubar, m_i, mean_cost, mstat = sf.solve_mean(model, tasks, i, sys, opts.preserve)
    v_own = [ubar[t] - K[t] @ m_i[t] for t in range(N)]
    loop, m, Sig, cov_cost, exact_mean = sf.evaluate_policy(model, tasks, i, sys, K, v_own)
    chk = sf.check_constraints(model, tasks, ks, sys.dx_cov(Sig), opts)
    viol = sf._violation(chk)
    if lim is not None:  # torque chance constraints on the exact closed loop (levels 1..i)
        t_std = sf.torque_std(loop.H, Sig)
        t_mu = np.einsum("tja,ta->tj", loop.H, m[:N]) + loop.v
        t_viol = sf._torque_violation(lim, t_kappa, t_mu, t_std)
        viol = max(viol, t_viol)
        info["torque"] = {**lim.report(t_mu, t_std), "kappa": t_kappa, "violation": t_viol}
    SG = sf._outputs(model, sys, i)[N, : task.n_pos]
    info.update(
        {
            "objective": dsol.cost + mean_cost,
            "objective_sdp": dsol.cost,
            "dual_value": dsol.dual_value + mean_cost,
            "dual_gap": dsol.info["dual_gap"],
            "exact_cost": cov_cost + exact_mean,
            "exact_cost_cov": cov_cost,
            "mean_cost": exact_mean,
            "mean_status": mstat,
            "terminal_eig": np.linalg.eigvalsh(task.sigma_d - SG @ Sig[N] @ SG.T).tolist(),
            "constraints_exact": chk,
            "max_violation": viol,
            "chance_stages": {
                tasks[k].name: sorted({b.stage for b in bounds if b.task == k and b.label.startswith("chance")})
                for k in ks
            },
            "time": time.perf_counter() - t0,
        }
    )
    exact_ok = viol <= opts.accept_tol
    info["constraints_met"] = bool(exact_ok)
    result = sf.TaskResult(task.name, "ok", "", list(K), v_own, sys, loop, None, Sig, m, info)
    if mstat != "ok":
        result.status, result.message = (
            conic.INFEASIBLE,
            f"task '{task.name}': terminal mean targets are not reachable on the linear model",
        )
    elif not exact_ok:
        result.status = conic.INACCURATE
        result.message = f"task '{task.name}': the recovered gains violate a constraint by {viol:.2g} (relative)"
    elif dsol.status != conic.OPTIMAL:
        result.message = f"duality gap {dsol.info['dual_gap']:.2g} (relative) above the tolerance"
    info["accepted"] = result.status == "ok"
    return result


def solve_stack(
    model: sf.LinearModel,
    tasks: list[sf.SFTask],
    opts: sf.SFOptions | None = None,
    hierarchy: str = "state",
    dopts: DualOptions | None = None,
    fallback: conic.SDPSolver | None = None,
    time_limit: float | None = None,
) -> sf.StackResult:
    """The priorities in order by the dual method, each with the higher policies fixed (as :func:`sf.solve_stack`).

    Args:
        model: Linear model.
        tasks: Tasks in priority order.
        opts: Formulation options (default :class:`sf.SFOptions`; ``generation`` is ignored: the dual
            method carries every chance stage at no extra cost).
        hierarchy: ``"state"`` or ``"noise"`` (exact, on the augmented state of :class:`sf.TaskSystem`).
        dopts: Dual-method settings.
        fallback: SDP back-end for a level the dual method cannot certify (None: none).
        time_limit: Seconds for the whole stack (checked between levels and by the fallback).

    Returns:
        The :class:`sf.StackResult`; a failing level stops the sequence with its status.
    """
    if hierarchy not in ("state", "noise"):
        raise ValueError(f"unknown hierarchy '{hierarchy}' (valid: state, noise)")
    opts = opts or sf.SFOptions()
    N = model.N
    out: list[sf.TaskResult] = []
    t0 = time.perf_counter()
    deadline = None if time_limit is None else t0 + float(time_limit)
    sys = sf.first_system(model)
    loop: sf.ClosedLoop | None = None
    for i in range(len(tasks)):
        if i > 0:
            assert loop is not None
            sys = sf.next_system(model, i, loop, hierarchy)
        if deadline is not None and time.perf_counter() > deadline:
            r = sf.TaskResult(tasks[i].name, conic.TIME_LIMIT, "time limit reached", sys=sys, info={})
        else:
            r = solve_task(model, tasks, i, sys, opts, dopts, fallback, deadline)
        out.append(r)
        if r.status != "ok":
            return sf.StackResult(r.status, r.message, hierarchy, out, info={"time": time.perf_counter() - t0})
        loop = r.loop
    final = out[-1]
    assert final.Sigma is not None and final.mean is not None and final.sys is not None
    S_fin = final.sys.dx_cov(final.Sigma)
    drift = {}
    for i, r in enumerate(out):
        SG = model.G[i][N, : tasks[i].n_pos]
        assert r.Sigma is not None and r.sys is not None
        drift[r.name] = (SG @ (S_fin[N] - r.sys.dx_cov(r.Sigma[N])) @ SG.T).tolist()
    info = {"time": time.perf_counter() - t0, "terminal_change_by_lower": drift}
    return sf.StackResult("ok", "", hierarchy, out, loop, final.sys.dx_mean(final.mean), S_fin, info)


def predict_active_stages(scenario: Any, hierarchy: str = "noise") -> dict[str, dict[str, list[int]]]:
    """Chance stages with a positive multiplier at the dual optimum, per task and constrained task.

    A cheap prediction (tenths of a second) of which chance LMIs bind, for the history formulation's
    constraint generation (``hcc``'s ``chance_start="predict"``): its round 0 then imposes these stages instead
    of none, and constraint generation still adds every stage found violated, so the prediction changes the
    number of rounds, never the optimum. The per-stage problem is the history problem for task 1 and, with
    ``hierarchy="noise"``, up to the pre-stabiliser's reaction for the lower tasks.

    Returns:
        ``{task name: {constrained task name: sorted stages}}`` (own task and preserved higher tasks); empty
        when the per-stage solve fails.
    """
    model = sf.linear_model(scenario)
    tasks = sf.tasks_from_scenario(scenario)
    opts = sf.options_from_stack(scenario)
    res = solve_stack(model, tasks, opts, hierarchy=hierarchy)
    out: dict[str, dict[str, list[int]]] = {}
    for r in res.tasks:
        act = (r.info.get("dual") or {}).get("active_bounds", [])
        per: dict[str, list[int]] = {}
        for lab in act:
            if lab.startswith("chance:"):
                _, name, t = lab.rsplit(":", 2)
                per.setdefault(name, []).append(int(t))
        out[r.name] = {k: sorted(v) for k, v in per.items()}
    return out
