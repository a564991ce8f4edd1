"""The discrete stochastic plant (docs/method.md S-1), its exact Jacobians, noise banks and rollouts.

One control interval ``Δt``, zero-order-hold torque, ``n_sub`` substeps of semi-implicit Euler
(``h = Δt / n_sub``)::

    repeat n_sub:  q̇ ← q̇ + h M(q)^{-1}(u − b(q, q̇));   q ← q + h q̇        =: F(x, u)
    x_{τ+1} = F(x_τ, u_τ) + C w_τ,   C = √Δt [I; 0] (intensity) or [I; 0] (per-step), w_τ ~ N(0, W).

The Jacobians ``A = ∂F/∂x``, ``B = ∂F/∂u`` are the chain rule over the same substeps with Pinocchio's
``computeABADerivatives``, so every linearisation uses the same map as the simulation.
"""

from __future__ import annotations

import abc
from dataclasses import dataclass

import numpy as np

from hccbench.robot import Robot

DIVERGENCE_BOUND = 1e3  # |x| above this (rad, m, rad/s) flags a run as diverged (docs/method.md section 7)


@dataclass(frozen=True)
class Plant:
    """The discrete plant ``F`` with its noise input.

    Attributes:
        robot: The robot model.
        dt: Control interval Δt (s).
        substeps: Semi-implicit Euler substeps per interval.
        W: Noise intensity (n x n), rad²/s (intensity mode) or rad² per step (per-step mode).
        noise_mode: ``"intensity"`` (C = √Δt [I; 0]) or ``"per-step"`` (C = [I; 0], erratum E12).
    """

    robot: Robot
    dt: float
    substeps: int = 4
    W: np.ndarray | None = None
    noise_mode: str = "intensity"

    @property
    def n(self) -> int:
        """Joint count."""
        return self.robot.n

    @property
    def C(self) -> np.ndarray:
        """Noise input matrix ``C`` (2n x n)."""
        n = self.n
        scale = np.sqrt(self.dt) if self.noise_mode == "intensity" else 1.0
        return np.vstack([scale * np.eye(n), np.zeros((n, n))])

    def step(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Noise-free ``F(x, u)`` for one state (2n,)."""
        n, h = self.n, self.dt / self.substeps
        q, v = x[:n].copy(), x[n:].copy()
        fd = self.robot.forward_dynamics
        for _ in range(self.substeps):
            v = v + h * fd(q, v, u)
            q = q + h * v
        return np.concatenate([q, v])

    def step_jacobians(self, x: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``F(x, u)`` and its exact Jacobians ``A = ∂F/∂x`` (2n x 2n), ``B = ∂F/∂u`` (2n x n).

        Per substep ``(q, v) → (q + h v', v')``, ``v' = v + h a(q, v, u)``::

            ∂v'/∂q = h a_q,  ∂v'/∂v = I + h a_v,  ∂q'/∂· = [I, 0] + h ∂v'/∂·,
            ∂v'/∂u = h M^{-1},  ∂q'/∂u = h² M^{-1}

        chained over the substeps.
        """
        n, h = self.n, self.dt / self.substeps
        q, v = x[:n].copy(), x[n:].copy()
        A = np.eye(2 * n)
        B = np.zeros((2 * n, n))
        eye = np.eye(n)
        for _ in range(self.substeps):
            a, a_q, a_v, Minv = self.robot.aba_derivatives(q, v, u)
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
    C = plant.C
    policy.reset(X0.copy())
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
        Xn = np.empty_like(Xk)
        for s in range(S):
            if diverged[s]:
                Xn[s] = Xk[s]
                continue
            with np.errstate(all="ignore"):
                try:
                    Xn[s] = plant.step(Xk[s], Uk[s])
                except (ValueError, RuntimeError, FloatingPointError):
                    Xn[s] = np.nan
        if Wh is not None:
            noise = bank.xi[:, k, : Wh.shape[1]] @ Wh.T  # (S, n)
            Xn = Xn + noise @ C.T
        finite = np.all(np.isfinite(Xn), axis=1)
        bad = ~finite | (np.abs(np.where(finite[:, None], Xn, 0.0)).max(axis=1) > DIVERGENCE_BOUND)
        diverged |= bad
        Xn[diverged] = Xk[diverged]  # freeze diverged runs at their last accepted state
        policy.observe(k, Xk, Uk, Xn)
        X[:, k + 1] = Xn
    return Rollouts(X, U, diverged, clipped)
