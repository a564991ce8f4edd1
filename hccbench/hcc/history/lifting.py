"""The lifted (stacked) linear model of the history formulation (docs/method.md sections 2-3, ``hcc``).

Deviation coordinates ``δx_τ = x_τ − x^d_τ``, ``δu_τ = u_τ − u^d_τ`` around the reference
(:class:`hccbench.hcc.model.LinearModel`)::

    δx_{τ+1} = A_τ δx_τ + B_τ δu_τ + C_τ ζ_{τ+1},   δx_0 = μ_{δ0} + S_0 ζ_0                            (S-2)

With a fixed state-feedback part ``δu_τ = K_τ δx_τ + (rest)`` (the TV-LQR pre-stabiliser, or under the
"state" hierarchy definition the higher-priority gains) the model is lifted on ``Ā_τ = A_τ + B_τ K_τ``::

    δ𝐱 = 𝒜 δx_0 + ℬ (rest) + 𝒞 ζ,   𝒜 = [Φ(t,0)]_t,   ℬ[t,s] = Φ(t,s+1) B_s,   𝒞[t,s] = Φ(t,s+1) C_s   (S-4)
    𝒜_ζ = [𝒜 S_0, 𝒞]  (2n(N+1) x r, r = r_0 + N n_w)                                                 (S-5)

``Φ(t,s) = Ā_{t−1}⋯Ā_s``. Stage ``t`` of a stacked state vector occupies rows ``2n t .. 2n(t+1)−1``, stage
``τ`` of a stacked torque vector rows ``n τ .. n(τ+1)−1``. Causality: ``δx_t`` depends only on the first
``r_t = r_0 + t n_w`` columns of ``ζ`` (column ``c`` enters at stage :func:`column_stages`).

All factors are thin (``S_0``: ``rank Σ_q0`` columns, ``C_τ``: ``rank W`` columns); the
``(N+1)d x (N+1)d`` second-moment matrix is never formed. :class:`HistoryModel` is a problem's model with the
pre-stabiliser ``K^pre`` (TV-LQR, docs/method.md §2) and its lift.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from hccbench.hcc.model import Level, LinearModel, Problem
from hccbench.hcc.riccati import tvlqr_gain
from hccbench.sim import psd_factor


# ---------------------------------------------------------------------------------------------- causality
def stage_columns(N: int, r0: int, nw: int) -> np.ndarray:
    """Causal column counts ``r_t = r_0 + t n_w`` for ``t = 0..N`` (int array of length N+1)."""
    return r0 + nw * np.arange(N + 1)


def column_stages(N: int, r0: int, nw: int) -> np.ndarray:
    """Stage at which each column of ``ζ`` is revealed: 0 for ``ζ_0``, ``s`` for ``ζ_s = W^{-1/2} w_{s−1}``.

    Row block ``τ`` of a causal ``𝐋`` may use column ``c`` iff ``column_stages[c] ≤ τ``.
    """
    return np.concatenate([np.zeros(r0, dtype=int), np.repeat(np.arange(1, N + 1), nw)])


def initial_factor(q_cov: np.ndarray) -> np.ndarray:
    """Thin initial-state factor ``S_0 = [Σ_q0^{1/2}; 0]`` (2n x r_0, ``r_0 = rank Σ_q0``), ``q̇_0 = 0``."""
    L = psd_factor(q_cov)
    return np.vstack([L, np.zeros_like(L)])


# ---------------------------------------------------------------------------------------------- lifting
def closed_loop_matrices(A: np.ndarray, B: np.ndarray, K: np.ndarray | None) -> np.ndarray:
    """``Ā_τ = A_τ + B_τ K_τ`` (N, 2n, 2n); ``A`` itself when ``K`` is None."""
    return A.copy() if K is None else A + B @ K


def lifted_state_matrix(Abar: np.ndarray) -> np.ndarray:
    """``𝒜 = [Φ(0,0); Φ(1,0); …; Φ(N,0)]`` (nx(N+1) x nx), ``Φ(t,0) = Ā_{t−1}⋯Ā_0``."""
    N, nx, _ = Abar.shape
    out = np.empty(((N + 1) * nx, nx))
    out[:nx] = np.eye(nx)
    for t in range(1, N + 1):
        out[t * nx : (t + 1) * nx] = Abar[t - 1] @ out[(t - 1) * nx : t * nx]
    return out


def lifted_input_matrix(Abar: np.ndarray, B: np.ndarray) -> np.ndarray:
    """Strictly block-lower-triangular ``ℬ[t, s] = Φ(t, s+1) B_s`` (t ≥ s+1), (nx(N+1) x nu N).

    Args:
        Abar: (N, nx, nx) closed-loop state matrices.
        B: (N, nx, nu) per-stage inputs (or (nx, nu), the same at every stage, e.g. ``C W^{1/2}``).

    Recursion: stage-``t+1`` rows ``= Ā_t · (stage-t rows) + [0 … B_t … 0]``.
    """
    N, nx, _ = Abar.shape
    Bs = np.broadcast_to(B, (N, *B.shape[-2:])) if B.ndim == 2 else B
    nu = Bs.shape[2]
    out = np.zeros(((N + 1) * nx, nu * N))
    for t in range(N):
        prev = out[t * nx : (t + 1) * nx, : nu * t]
        out[(t + 1) * nx : (t + 2) * nx, : nu * t] = Abar[t] @ prev
        out[(t + 1) * nx : (t + 2) * nx, nu * t : nu * (t + 1)] = Bs[t]
    return out


def lifted_noise_factor(calA: np.ndarray, S0: np.ndarray, Abar: np.ndarray, Cw: np.ndarray) -> np.ndarray:
    """Thin open-loop noise factor ``𝒜_ζ = [𝒜 S_0, 𝒞]`` (S-5), (nx(N+1) x r), ``𝒞[t,s] = Φ(t,s+1) C_s``.

    ``Cw``: the noise factor, (nx, n_w) constant or (N, nx, n_w) per stage.
    """
    return np.hstack([calA @ S0, lifted_input_matrix(Abar, Cw)])


def stage_gain_matrix(K: np.ndarray) -> np.ndarray:
    """``𝒦 = [blkdiag(K_0, …, K_{N−1}), 0]`` (nu N x nx(N+1)): stacked torques from stacked states."""
    N, nu, nx = K.shape
    out = np.zeros((nu * N, nx * (N + 1)))
    for t in range(N):
        out[t * nu : (t + 1) * nu, t * nx : (t + 1) * nx] = K[t]
    return out


def block_diag_stages(mats: list[np.ndarray]) -> np.ndarray:
    """``blkdiag(M_0, …, M_{N−1})`` of per-stage matrices with possibly different column counts."""
    rows = sum(m.shape[0] for m in mats)
    cols = sum(m.shape[1] for m in mats)
    out = np.zeros((rows, cols))
    r = c = 0
    for m in mats:
        out[r : r + m.shape[0], c : c + m.shape[1]] = m
        r += m.shape[0]
        c += m.shape[1]
    return out


@dataclass
class LiftedModel:
    """Lifted matrices of (S-2) on ``Ā = A + B K`` (S-4, S-5).

    Attributes:
        K: (N, n, 2n) fixed state-feedback part (zeros: none).
        Abar: (N, 2n, 2n) ``A_τ + B_τ K_τ``.
        calA: (2n(N+1), 2n) ``𝒜``.
        calB: (2n(N+1), nN) ``ℬ`` (built with the open-loop ``B_τ``).
        calAz: (2n(N+1), r) ``𝒜_ζ``.
        calK: (nN, 2n(N+1)) ``𝒦`` (stacked torque of the fixed feedback per unit stacked state).
    """

    K: np.ndarray
    Abar: np.ndarray
    calA: np.ndarray
    calB: np.ndarray
    calAz: np.ndarray
    calK: np.ndarray


def lift(A: np.ndarray, B: np.ndarray, Cw: np.ndarray, S0: np.ndarray, K: np.ndarray | None) -> LiftedModel:
    """Lift (S-2) with the fixed feedback ``K`` (None: zero) into (S-4)/(S-5)."""
    N, nx, nu = B.shape
    Kf = np.zeros((N, nu, nx)) if K is None else np.asarray(K, dtype=float)
    Abar = closed_loop_matrices(A, B, Kf)
    calA = lifted_state_matrix(Abar)
    return LiftedModel(
        K=Kf,
        Abar=Abar,
        calA=calA,
        calB=lifted_input_matrix(Abar, B),
        calAz=lifted_noise_factor(calA, S0, Abar, Cw),
        calK=stage_gain_matrix(Kf),
    )


# ---------------------------------------------------------------------------------------------- model
@dataclass
class HistoryModel:
    """A problem's linear model with the pre-stabiliser and its lift (what the history formulation solves on).

    Attributes:
        problem: The problem.
        K_pre: (N, n, 2n) pre-stabilising gain (zeros when off).
        prestabilized: Whether ``K_pre`` is a stabilising gain (TV-LQR or given).
        lifted: Lifted model on ``A + B K_pre``.
    """

    problem: Problem
    K_pre: np.ndarray
    prestabilized: bool
    lifted: LiftedModel = field(repr=False)

    @property
    def model(self) -> LinearModel:
        """The linear model (S-2)."""
        return self.problem.model

    @property
    def levels(self) -> tuple[Level, ...]:
        """The levels in priority order."""
        return self.problem.levels

    @property
    def N(self) -> int:
        """Horizon."""
        return self.problem.N

    @property
    def x_ref(self) -> np.ndarray:
        """(N+1, 2n) reference states (absolute)."""
        assert self.model.x_ref is not None
        return self.model.x_ref

    @property
    def u_ref(self) -> np.ndarray:
        """(N, n) reference torques (absolute)."""
        assert self.model.u_ref is not None
        return self.model.u_ref

    @property
    def n(self) -> int:
        """Joints (inputs)."""
        return self.model.n

    @property
    def nx(self) -> int:
        """State dimension (2n for a robot)."""
        return self.model.nx

    @property
    def r0(self) -> int:
        """Columns of ``S_0``."""
        return self.model.r0

    @property
    def nw(self) -> int:
        """Noise columns per stage."""
        return self.model.nw

    @property
    def r(self) -> int:
        """Total columns ``r = r_0 + N n_w`` of ``ζ``."""
        return self.r0 + self.N * self.nw

    @property
    def r_t(self) -> np.ndarray:
        """Causal column counts ``r_t`` (N+1,)."""
        return stage_columns(self.N, self.r0, self.nw)

    @property
    def col_stage(self) -> np.ndarray:
        """Stage at which each column of ``ζ`` is revealed (r,)."""
        return column_stages(self.N, self.r0, self.nw)

    def lift_with(self, K: np.ndarray | None) -> LiftedModel:
        """Lifted model on ``A + B K`` (e.g. the higher-priority gains of the "state" hierarchy)."""
        m = self.model
        return lift(m.A, m.B, m.Cw, m.S0, K)


def build_model(problem: Problem, prestabilize: bool | None = None, K_pre: np.ndarray | None = None) -> HistoryModel:
    """The history formulation's model of a problem: pre-stabiliser and lift.

    Args:
        problem: The problem (its ``prestabilized`` flag is the default).
        prestabilize: TV-LQR pre-stabilisation (``Q = I``, ``R = 10⁻² I``, docs/method.md §2).
        K_pre: Explicit pre-stabilising gain (N, n, 2n) overriding the TV-LQR one.
    """
    m = problem.model
    if prestabilize is None:
        prestabilize = problem.prestabilized
    if K_pre is not None:
        Kp, prestabilize = np.asarray(K_pre, dtype=float), True
    elif prestabilize:
        Kp = tvlqr_gain(m.A, m.B, 1.0, 1e-2)
    else:
        Kp = np.zeros((m.N, m.n, m.nx))
    return HistoryModel(problem, Kp, bool(prestabilize), lift(m.A, m.B, m.Cw, m.S0, Kp))
