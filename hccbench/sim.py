"""The discrete stochastic plant (docs/method.md S-1), its exact Jacobians, noise banks and rollouts.

One control interval ``Δt``, zero-order-hold torque, ``n_sub`` substeps of semi-implicit Euler
(``h = Δt / n_sub``), optional joint viscous friction ``D`` (N·m·s/rad, zero for the controllers' model)::

    repeat n_sub:  q̇ ← q̇ + h M(q)^{-1}(u − D q̇ − b(q, q̇));   q ← q + h q̇        =: F(x, u)

Two noise models (``noise_model``), both driven by the same standard-normal draws ``ξ_τ`` of a
:class:`NoiseBank` (common random numbers):

- ``"position"`` (the paper's reading, S-1): ``x_{τ+1} = F(x_τ, u_τ) + C w_τ``, ``w_τ = W^{1/2} ξ_τ``,
  ``C = √Δt [I; 0]`` (intensity W in rad²/s) or ``[I; 0]`` (per-step, erratum E12);
- ``"actuator"``: the noise enters through the torques, held over the interval like the command:
  ``x_{τ+1} = F(x_τ, u_τ + w_τ)``, ``w_τ = s W^{1/2} ξ_τ`` with ``s = 1/√Δt`` (intensity W in (N·m)²·s:
  the interval average of a torque white noise of that intensity, variance ``W/Δt``) or ``s = 1`` (per-step
  variance W in (N·m)²). Linearised about ``(x^d_τ, u^d_τ)`` it is ``C_τ w̃_τ`` with ``w̃_τ ~ N(0, W)`` and
  the *per-stage* noise input ``C_τ = s B_τ`` (exact for a plant linear in u, e.g. tests/fixtures'
  linear2.urdf; to first order otherwise): :func:`noise_inputs`.

The Jacobians ``A = ∂F/∂x``, ``B = ∂F/∂u`` are the chain rule over the same substeps with Pinocchio's
``computeABADerivatives``, so every linearisation uses the same map as the simulation. A simulation plant may
also delay the actuation by one interval (``delay = 1``, see :func:`rollout`); controllers never model it.
"""

from __future__ import annotations

import abc
from dataclasses import dataclass

import numpy as np

from hccbench.robot import Robot

DIVERGENCE_BOUND = 1e3  # |x| above this (rad, m, rad/s) flags a run as diverged (docs/method.md section 7)
NOISE_MODELS = ("position", "actuator")
NOISE_MODES = ("intensity", "per-step")


@dataclass(frozen=True)
class Plant:
    """The discrete plant ``F`` with its noise input.

    Attributes:
        robot: The robot model.
        dt: Control interval Δt (s).
        substeps: Semi-implicit Euler substeps per interval.
        W: Noise covariance (n x n): position model rad²/s (intensity) or rad² per step (per-step); actuator
            model (N·m)²·s (intensity) or (N·m)² per step (per-step).
        noise_mode: ``"intensity"`` or ``"per-step"`` (erratum E12).
        noise_model: ``"position"`` (noise added to the joint positions after F) or ``"actuator"`` (noise
            added to the torques inside F).
        friction: Joint viscous friction coefficients ``D`` (n,), N·m·s/rad (None: none).
        delay: Actuation delay in control intervals, 0 or 1 (simulation plants only, see :func:`rollout`).
    """

    robot: Robot
    dt: float
    substeps: int = 4
    W: np.ndarray | None = None
    noise_mode: str = "intensity"
    noise_model: str = "position"
    friction: np.ndarray | None = None
    delay: int = 0

    def __post_init__(self) -> None:
        if self.noise_model not in NOISE_MODELS:
            raise ValueError(f"noise_model '{self.noise_model}' is not one of {', '.join(NOISE_MODELS)}")
        if self.noise_mode not in NOISE_MODES:
            raise ValueError(f"noise_mode '{self.noise_mode}' is not one of {', '.join(NOISE_MODES)}")
        if self.delay not in (0, 1):
            raise ValueError(f"delay must be 0 or 1 control intervals, got {self.delay!r}")

    @property
    def n(self) -> int:
        """Joint count."""
        return self.robot.n

    @property
    def noise_scale(self) -> float:
        """``s`` of the noise reading: position √Δt or 1; actuator 1/√Δt or 1 (intensity or per-step)."""
        if self.noise_mode != "intensity":
            return 1.0
        return float(np.sqrt(self.dt)) if self.noise_model == "position" else float(1.0 / np.sqrt(self.dt))

    @property
    def C(self) -> np.ndarray:
        """Noise input matrix ``C`` (2n x n) of the position model, ``s [I; 0]``.

        Raises:
            ValueError: Under the actuator model, whose noise input is per stage (:func:`noise_inputs`).
        """
        if self.noise_model != "position":
            raise ValueError("the actuator noise model has a per-stage noise input C_τ = s B_τ: use noise_inputs")
        n = self.n
        return np.vstack([self.noise_scale * np.eye(n), np.zeros((n, n))])

    def noise_input(self, B: np.ndarray) -> np.ndarray:
        """Linearised noise input ``C_τ`` (2n x n) at a stage with input Jacobian ``B_τ`` (2n x n).

        ``x_{τ+1} ≈ F(x^d, u^d) + A δx + B δu + C_τ w̃``, ``w̃ ~ N(0, W)``: ``s [I; 0]`` (position) or ``s B_τ``
        (actuator).
        """
        if self.noise_model == "actuator":
            return self.noise_scale * np.asarray(B, dtype=float)
        return self.C

    def _damping(self, v: np.ndarray) -> np.ndarray:
        return self.friction * v if self.friction is not None else 0.0

    def step(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Noise-free ``F(x, u)`` for one state (2n,)."""
        n, h = self.n, self.dt / self.substeps
        q, v = x[:n].copy(), x[n:].copy()
        fd = self.robot.forward_dynamics
        for _ in range(self.substeps):
            v = v + h * fd(q, v, u - self._damping(v))
            q = q + h * v
        return np.concatenate([q, v])

    def step_jacobians(self, x: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``F(x, u)`` and its exact Jacobians ``A = ∂F/∂x`` (2n x 2n), ``B = ∂F/∂u`` (2n x n).

        Per substep ``(q, v) → (q + h v', v')``, ``v' = v + h a(q, v, u)``::

            ∂v'/∂q = h a_q,  ∂v'/∂v = I + h a_v,  ∂q'/∂· = [I, 0] + h ∂v'/∂·,
            ∂v'/∂u = h M^{-1},  ∂q'/∂u = h² M^{-1}

        chained over the substeps; with friction ``a = ABA(q, v, u − D v)`` and ``a_v`` gains ``−M^{-1} D``.
        """
        n, h = self.n, self.dt / self.substeps
        q, v = x[:n].copy(), x[n:].copy()
        A = np.eye(2 * n)
        B = np.zeros((2 * n, n))
        eye = np.eye(n)
        for _ in range(self.substeps):
            a, a_q, a_v, Minv = self.robot.aba_derivatives(q, v, u - self._damping(v))
            if self.friction is not None:
                a_v = a_v - Minv * self.friction[None, :]
            # local Jacobian of one substep w.r.t. (q, v) and u
            dv_dx = np.hstack([h * a_q, eye + h * a_v])
            dq_dx = np.hstack([eye, np.zeros((n, n))]) + h * dv_dx
            Jx = np.vstack([dq_dx, dv_dx])
            dv_du = h * Minv
            Ju = np.vstack([h * dv_du, dv_du])
            A = Jx @ A
            B = Jx @ B + Ju
            v = v + h * a
            q = q + h * v
        return np.concatenate([q, v]), A, B


def linearize(plant: Plant, X: np.ndarray, U: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``A_τ, B_τ`` along a trajectory.

    Args:
        plant: The plant.
        X: States (N+1, 2n) (only the first N are used).
        U: Inputs (N, n).

    Returns:
        ``A`` (N, 2n, 2n) and ``B`` (N, 2n, n).
    """
    N = U.shape[0]
    n = plant.n
    A = np.empty((N, 2 * n, 2 * n))
    B = np.empty((N, 2 * n, n))
    for k in range(N):
        _, A[k], B[k] = plant.step_jacobians(X[k], U[k])
    return A, B


def noise_inputs(plant: Plant, X: np.ndarray, U: np.ndarray, B: np.ndarray | None = None) -> np.ndarray:
    """Per-stage linearised noise inputs ``C_τ`` (N, 2n, n) along a trajectory (see :meth:`Plant.noise_input`).

    Args:
        plant: The plant.
        X: States (N+1, 2n) (the first N are used).
        U: Inputs (N, n).
        B: Input Jacobians ``B_τ`` (N, 2n, n) if already computed (:func:`linearize`).
    """
    N = U.shape[0]
    if plant.noise_model == "position":
        return np.broadcast_to(plant.C, (N, 2 * plant.n, plant.n)).copy()
    if B is None:
        B = linearize(plant, X, U)[1]
    return plant.noise_scale * np.asarray(B, dtype=float)


def last_step_floor(J_N: np.ndarray, C_last: np.ndarray, W: np.ndarray) -> np.ndarray:
    """Last-step noise floor ``J_N [I 0] C_{N−1} W C_{N−1}ᵀ [I 0]ᵀ J_Nᵀ`` of a task's terminal position covariance.

    The noise of the last interval enters ``x_N`` after the last control, so no policy can remove it. For the
    position model ``C = √Δt [I; 0]`` this is ``J W Jᵀ Δt``; for the actuator model ``C_{N−1} = s B_{N−1}``
    (its position rows are about ``c Δt² M^{-1}``, so the floor is of order ``Δt³ J M^{-1} W M^{-1} Jᵀ``).

    Args:
        J_N: Task Jacobian at the terminal configuration (n_i, n).
        C_last: Noise input of the last interval (2n, n).
        W: Noise covariance (n, n).

    Returns:
        The floor (n_i, n_i), symmetric PSD.
    """
    n = J_N.shape[1]
    G = J_N @ C_last[:n]
    F = G @ W @ G.T
    return 0.5 * (F + F.T)


def psd_factor(S: np.ndarray, tol: float = 1e-12) -> np.ndarray:
    """Thin factor ``L`` (n x r, r = rank S) with ``L Lᵀ = S`` from an eigendecomposition (no zero cols)."""
    S = 0.5 * (S + S.T)
    ev, V = np.linalg.eigh(S)
    keep = ev > tol * max(1.0, float(ev.max(initial=0.0)))
    return V[:, keep] * np.sqrt(ev[keep])


@dataclass(frozen=True)
class NoiseBank:
    """Common random numbers: standard-normal draws shared by every controller of a comparison.

    ``q0 = μ_q0 + S0 ζ0`` with ``S0 S0ᵀ = Σ_q0`` and ``w_τ = W^{1/2} ξ_τ``; the same bank gives bit-identical
    samples to every controller.

    Attributes:
        zeta0: (S, r0) initial-state draws.
        xi: (S, N, nw) noise draws.
        seed: The seed.
    """

    zeta0: np.ndarray
    xi: np.ndarray
    seed: int

    @classmethod
    def draw(cls, seed: int, samples: int, horizon: int, r0: int, nw: int) -> NoiseBank:
        """Draw a bank from ``numpy.random.default_rng(seed)`` (initial draws first, then noise)."""
        if samples < 1:
            raise ValueError(f"samples must be >= 1, got {samples}")
        rng = np.random.default_rng(seed)
        z0 = rng.standard_normal((samples, r0))
        xi = rng.standard_normal((samples, horizon, nw))
        return cls(z0, xi, seed)

    @property
    def samples(self) -> int:
        """Number of Monte-Carlo runs."""
        return int(self.zeta0.shape[0])


@dataclass
class Rollouts:
    """Batched Monte-Carlo rollouts.

    Attributes:
        X: States (S, N+1, 2n).
        U: Applied torques (S, N, n) (after clipping, if any).
        diverged: (S,) bool, runs that left the bounds or became non-finite (frozen from then on).
        clipped: (S, N) int, number of torque components clipped at each step.
    """

    X: np.ndarray
    U: np.ndarray
    diverged: np.ndarray
    clipped: np.ndarray


class BatchPolicy(abc.ABC):
    """Interface of a policy executed on a batch of samples (see :mod:`hccbench.controller`)."""

    def reset(self, X0: np.ndarray) -> None:  # noqa: B027 - optional hook, default no-op
        """Start a batch of runs from initial states ``X0`` (S, 2n); default: nothing."""

    @abc.abstractmethod
    def act(self, k: int, X: np.ndarray) -> np.ndarray:
        """Torques (S, n) at stage ``k`` for states ``X`` (S, 2n)."""

    def observe(self, k: int, X: np.ndarray, U: np.ndarray, Xnext: np.ndarray) -> None:  # noqa: B027
        """Called after each step (for disturbance reconstruction); default: nothing."""


def initial_states(q_mean: np.ndarray, q_cov: np.ndarray, bank: NoiseBank) -> np.ndarray:
    """Initial states ``[q0; 0]`` (S, 2n) from the bank's ``ζ0``."""
    S0 = psd_factor(q_cov)
    n = q_mean.shape[0]
    X0 = np.zeros((bank.samples, 2 * n))
    X0[:, :n] = q_mean + bank.zeta0[:, : S0.shape[1]] @ S0.T
    return X0


def rollout(
    plant: Plant,
    policy: BatchPolicy,
    X0: np.ndarray,
    bank: NoiseBank | None,
    horizon: int,
    torque_limit: np.ndarray | None = None,
) -> Rollouts:
    """Run a policy on the nonlinear plant for every sample of a bank (common random numbers).

    Args:
        plant: The plant ``F``.
        policy: Batch policy.
        X0: Initial states (S, 2n).
        bank: Noise bank (None: noise-free).
        horizon: Number of steps N.
        torque_limit: Symmetric bound (n,) applied by clipping after the policy (counted), or None.

    The noise of stage ``k`` is ``W^{1/2} ξ_k`` from the bank (the same draws for every controller), scaled and
    entered as the plant's noise model says (module docstring). With ``plant.delay = 1`` the torque held over
    interval ``k`` is the command of interval ``k − 1`` (over interval 0 the first command: the actuator starts
    from it); the recorded ``U`` are the commands, after clipping.

    Returns:
        The rollouts; diverged runs are frozen at their last finite state and flagged.
    """
    S, n2 = X0.shape
    n = n2 // 2
    X = np.empty((S, horizon + 1, n2))
    U = np.zeros((S, horizon, n))
    X[:, 0] = X0
    diverged = np.zeros(S, dtype=bool)
    clipped = np.zeros((S, horizon), dtype=int)
    Wh = psd_factor(plant.W) if (bank is not None and plant.W is not None) else None
    actuator = plant.noise_model == "actuator"
    scale = plant.noise_scale
    C = None if actuator else plant.C
    policy.reset(X0.copy())
    held: np.ndarray | None = None  # the command in the actuator (delay = 1)
    for k in range(horizon):
        Xk = X[:, k]
        Uk = np.asarray(policy.act(k, Xk), dtype=float)
        if torque_limit is not None:
            lim = np.broadcast_to(torque_limit, (n,))
            over = np.abs(Uk) > lim
            clipped[:, k] = over.sum(axis=1)
            Uk = np.clip(Uk, -lim, lim)
        Uk = np.where(diverged[:, None], 0.0, Uk)
        U[:, k] = Uk
        applied = Uk
        if plant.delay:
            applied = Uk if held is None else held
            held = Uk
        noise = None if Wh is None else bank.xi[:, k, : Wh.shape[1]] @ Wh.T  # (S, n): W^{1/2} ξ_k
        if actuator and noise is not None:
            applied = applied + scale * noise
        Xn = np.empty_like(Xk)
        for s in range(S):
            if diverged[s]:
                Xn[s] = Xk[s]
                continue
            with np.errstate(all="ignore"):
                try:
                    Xn[s] = plant.step(Xk[s], applied[s])
                except (ValueError, RuntimeError, FloatingPointError):
                    Xn[s] = np.nan
        if noise is not None and not actuator:
            Xn = Xn + noise @ C.T
        finite = np.all(np.isfinite(Xn), axis=1)
        bad = ~finite | (np.abs(np.where(finite[:, None], Xn, 0.0)).max(axis=1) > DIVERGENCE_BOUND)
        diverged |= bad
        Xn[diverged] = Xk[diverged]  # freeze diverged runs at their last accepted state
        policy.observe(k, Xk, Uk, Xn)
        X[:, k + 1] = Xn
    return Rollouts(X, U, diverged, clipped)
