"""The linear model along the reference and its lifted (stacked) form (docs/method.md sections 1-3).

Deviation coordinates ``δx_τ = x_τ − x^d_τ``, ``δu_τ = u_τ − u^d_τ`` around the noise-free reference::

    δx_{τ+1} = A_τ δx_τ + B_τ δu_τ + C w_τ,   w_τ = W^{1/2} ζ_{τ+1},   δx_0 = μ_{δ0} + S_0 ζ_0     (S-2)

With a fixed state-feedback part ``δu_τ = K_τ δx_τ + (rest)`` (the TV-LQR pre-stabiliser, or under the
"state" hierarchy definition the higher-priority gains) the model is lifted on ``Ā_τ = A_τ + B_τ K_τ``::

    δ𝐱 = 𝒜 δx_0 + ℬ (rest) + 𝒞 𝐰,   𝒜 = [Φ(t,0)]_t,   ℬ[t,s] = Φ(t,s+1) B_s,   𝒞[t,s] = Φ(t,s+1) C   (S-4)
    𝒜_ζ = [𝒜 S_0, 𝒞 (I_N ⊗ W^{1/2})]  (2n(N+1) x r, r = r_0 + N n_w)                                 (S-5)

``Φ(t,s) = Ā_{t−1}⋯Ā_s``. Stage ``t`` of a stacked state vector occupies rows ``2n t .. 2n(t+1)−1``, stage
``τ`` of a stacked torque vector rows ``n τ .. n(τ+1)−1``. Causality: ``δx_t`` depends only on the first
``r_t = r_0 + t n_w`` columns of ``ζ`` (column ``c`` enters at stage :func:`column_stages`).

All factors are thin (``S_0``: ``rank Σ_q0`` columns, ``W^{1/2}``: ``rank W`` columns); the
``(N+1)d x (N+1)d`` second-moment matrix is never formed.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from hccbench.hcc.nullspace import nullspace_basis
from hccbench.hcc.prestab import tvlqr_gain
from hccbench.sim import linearize, psd_factor

if TYPE_CHECKING:
    from hccbench.robot import Robot, TaskMapSpec
    from hccbench.scenario import Scenario


# ---------------------------------------------------------------------------------------------- causality
def stage_columns(N: int, r0: int, nw: int) -> np.ndarray:
    """Causal column counts ``r_t = r_0 + t n_w`` for ``t = 0..N`` (int array of length N+1)."""
    return r0 + nw * np.arange(N + 1)


def column_stages(N: int, r0: int, nw: int) -> np.ndarray:
    """Stage at which each column of ``ζ`` is revealed: 0 for ``ζ_0``, ``s`` for ``ζ_s = W^{-1/2} w_{s−1}``.

    Row block ``τ`` of a causal ``𝐋`` may use column ``c`` iff ``column_stages[c] ≤ τ``.
    """
    return np.concatenate([np.zeros(r0, dtype=int), np.repeat(np.arange(1, N + 1), nw)])


# ---------------------------------------------------------------------------------------------- factors
def initial_factor(q_cov: np.ndarray) -> np.ndarray:
    """Thin initial-state factor ``S_0 = [Σ_q0^{1/2}; 0]`` (2n x r_0, ``r_0 = rank Σ_q0``), ``q̇_0 = 0``."""
    L = psd_factor(q_cov)
    return np.vstack([L, np.zeros_like(L)])


def noise_factor(W: np.ndarray) -> np.ndarray:
    """Thin noise factor ``W^{1/2}`` (n x n_w, ``n_w = rank W``, ``W^{1/2} W^{1/2ᵀ} = W``)."""
    return psd_factor(W)


# ---------------------------------------------------------------------------------------------- task maps
def task_output_maps(robot: Robot, X: np.ndarray, spec: TaskMapSpec) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Task output Jacobians along a trajectory (S-3).

    ``G_τ = ∂h/∂x (x^d_τ) = [[J, 0], [∂(J q̇)/∂q, J]]``, ``h(x) = [g(q); J(q) q̇]``.

    Args:
        robot: Robot model.
        X: States (N+1, 2n).
        spec: Task map.

    Returns:
        ``G`` (N+1, 2n_i, 2n), the reference task state ``h(x^d_τ)`` (N+1, 2n_i) and ``J`` (N+1, n_i, n).
    """
    n = robot.n
    Gs, hs, Js = [], [], []
    for x in X:
        q, v = x[:n], x[n:]
        g, J, _ = robot.task_quantities(q, v, [spec])[0]
        Gs.append(robot.task_output_jacobian(q, v, spec))
        hs.append(np.concatenate([g, J @ v]))
        Js.append(J)
    return np.asarray(Gs), np.asarray(hs), np.asarray(Js)


def nullspace_bases(robot: Robot, X: np.ndarray, J_higher: list[np.ndarray]) -> list[np.ndarray]:
    """Null-space bases ``Z_τ`` (n x p_τ) of ``ker(J_{<i}(q^d_τ) M(q^d_τ)^{-1})`` for ``τ = 0..N−1`` (S-7).

    Args:
        robot: Robot model.
        X: Reference states (N+1, 2n) (only the first N are used).
        J_higher: Jacobians of the higher-priority tasks, each (N+1, n_k, n); empty for task 1 (``Z = I``).
    """
    n = robot.n
    N = X.shape[0] - 1
    out = []
    for t in range(N):
        if not J_higher:
            out.append(np.eye(n))
            continue
        Jh = np.vstack([J[t] for J in J_higher])
        out.append(nullspace_basis(Jh, robot.minv(X[t, :n])))
    return out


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


def lifted_noise_factor(
    calA: np.ndarray, S0: np.ndarray, Abar: np.ndarray, C: np.ndarray, Wh: np.ndarray
) -> np.ndarray:
    """Thin open-loop noise factor ``𝒜_ζ = [𝒜 S_0, 𝒞 (I_N ⊗ W^{1/2})]`` (S-5), (nx(N+1) x r)."""
    return np.hstack([calA @ S0, lifted_input_matrix(Abar, C @ Wh)])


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


def lift(
    A: np.ndarray, B: np.ndarray, C: np.ndarray, Wh: np.ndarray, S0: np.ndarray, K: np.ndarray | None
) -> LiftedModel:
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
        calAz=lifted_noise_factor(calA, S0, Abar, C, Wh),
        calK=stage_gain_matrix(Kf),
    )


# ---------------------------------------------------------------------------------------------- model
@dataclass
class TaskModel:
    """One task's linearised output data along the reference.

    Attributes:
        name: Task name.
        dim: Position dimension ``n_i`` (task state dimension ``d_i = 2 n_i``).
        G: (N+1, 2n_i, 2n) output Jacobians ``G_{i,τ}`` (S-3).
        h_ref: (N+1, 2n_i) reference task state ``[g_i(q^d_τ); J_i q̇^d_τ]``.
        J: (N+1, n_i, n) task Jacobians ``J_i(q^d_τ)``.
        Z: Null-space bases ``Z_{i,τ}`` (n x p_τ), ``τ = 0..N−1`` (identity for task 1).
    """

    name: str
    dim: int
    G: np.ndarray
    h_ref: np.ndarray
    J: np.ndarray
    Z: list[np.ndarray]

    @property
    def d(self) -> int:
        """Task state dimension ``d_i = 2 n_i``."""
        return 2 * self.dim

    @property
    def Spos(self) -> np.ndarray:
        """Position selector ``S^pos = [I_{n_i}, 0]`` (n_i x 2n_i)."""
        return np.hstack([np.eye(self.dim), np.zeros((self.dim, self.dim))])

    @property
    def Zbig(self) -> np.ndarray:
        """``𝒵_i = blkdiag(Z_{i,0}, …, Z_{i,N−1})`` (nN x Σ p_τ)."""
        return block_diag_stages(self.Z)

    @property
    def p(self) -> np.ndarray:
        """Null-space dimensions ``p_τ`` (N,)."""
        return np.asarray([z.shape[1] for z in self.Z], dtype=int)


@dataclass
class HCCModel:
    """The linear stochastic model (S-2) along the reference, with the task outputs and lifted matrices.

    Attributes:
        N: Horizon.
        n: Joints.
        dt: Control interval (s).
        x_ref: (N+1, 2n) reference states ``x^d``.
        u_ref: (N, n) reference torques ``u^d``.
        A: (N, 2n, 2n) ``A_τ`` (open loop, exact Jacobians of the discrete map).
        B: (N, 2n, n) ``B_τ``.
        C: (2n, n) noise input.
        Wh: (n, n_w) thin ``W^{1/2}``.
        S0: (2n, r_0) thin initial factor.
        mu0: (2n,) initial mean deviation ``μ_{δ0}``.
        K_pre: (N, n, 2n) pre-stabilising gain (zeros when off).
        prestabilized: Whether ``K_pre`` is the TV-LQR gain.
        tasks: Per-task output data (priority order).
        lifted: Lifted model on ``A + B K_pre``.
    """

    N: int
    n: int
    dt: float
    x_ref: np.ndarray
    u_ref: np.ndarray
    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    Wh: np.ndarray
    S0: np.ndarray
    mu0: np.ndarray
    K_pre: np.ndarray
    prestabilized: bool
    tasks: list[TaskModel]
    lifted: LiftedModel = field(repr=False)

    @property
    def r0(self) -> int:
        """Columns of ``S_0``."""
        return int(self.S0.shape[1])

    @property
    def nw(self) -> int:
        """Columns of ``W^{1/2}``."""
        return int(self.Wh.shape[1])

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
        return lift(self.A, self.B, self.C, self.Wh, self.S0, K)


def build_model(
    scenario: Scenario,
    prestabilize: bool | None = None,
    K_pre: np.ndarray | None = None,
) -> HCCModel:
    """Linearise the scenario's plant along ``scenario.X_ref, U_ref`` and lift it.

    Args:
        scenario: The scenario (its ``X_ref``/``U_ref`` is the noise-free OSC rollout).
        prestabilize: TV-LQR pre-stabilisation (``Q = I``, ``R = 10⁻² I``); default
            ``stack.hcc["prestabilize"]``.
        K_pre: Explicit pre-stabilising gain (N, n, 2n) overriding the TV-LQR one.

    Returns:
        The model; ``μ_{δ0} = [μ_q0 − q^d_0; 0]`` (zero when the reference starts at ``μ_q0``).
    """
    stack, robot, plant = scenario.stack, scenario.robot, scenario.plant
    if prestabilize is None:
        prestabilize = bool(stack.hcc.get("prestabilize", True))
    X, U = scenario.X_ref, scenario.U_ref
    N, n = U.shape
    A, B = linearize(plant, X, U)
    C = plant.C
    Wh = noise_factor(stack.W)
    S0 = initial_factor(stack.q_cov)
    mu0 = np.concatenate([scenario.q_mean - X[0, :n], np.zeros(n)])
    if K_pre is not None:
        Kp, prestabilize = np.asarray(K_pre, dtype=float), True
    elif prestabilize:
        Kp = tvlqr_gain(A, B, 1.0, 1e-2)
    else:
        Kp = np.zeros((N, n, 2 * n))
    tasks: list[TaskModel] = []
    Js: list[np.ndarray] = []
    for t in stack.tasks:
        G, h, J = task_output_maps(robot, X, t.map)
        tasks.append(TaskModel(t.name, t.dim, G, h, J, nullspace_bases(robot, X, Js)))
        Js.append(J)
    return HCCModel(
        N=N,
        n=n,
        dt=stack.dt,
        x_ref=X.copy(),
        u_ref=U.copy(),
        A=A,
        B=B,
        C=C,
        Wh=Wh,
        S0=S0,
        mu0=mu0,
        K_pre=Kp,
        prestabilized=bool(prestabilize),
        tasks=tasks,
        lifted=lift(A, B, C, Wh, S0, Kp),
    )
