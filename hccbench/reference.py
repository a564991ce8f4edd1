"""The noise-free reference of every comparison: prioritised, dynamically consistent OSC (docs/method.md 6.1-6.2).

The reference trajectory ``(x^d, u^d)`` along which HCC linearises is the noise-free closed-loop rollout of this
OSC tracking the cubic task references (:func:`reference_rollout`); the ``osc`` controller plugin
(:mod:`hccbench.controllers.osc`) runs the same policy with noise.

Desired task accelerations ``a_k = ϑ̈ref + K_d(ϑ̇ref − J_k q̇) + K_p(ϑref − g_k(q))``; with ``N_{<1} = I``,
``τ = 0``::

    J_{k|} = J_k N_{<k};  Λ_{k|} = (J_{k|} M^{-1} J_{k|}ᵀ)^{-1}_{λ_k}
    F_k = Λ_{k|}(a_k − J̇_k q̇ − J_k M^{-1}(τ − b));  τ ← τ + J_{k|}ᵀ F_k
    N_{<k+1} = N_{<k} − J̄_{k|} J_{k|},  J̄_{k|} = M^{-1} J_{k|}ᵀ Λ_{k|}

then ``τ ← τ + N_{<m+1}ᵀ(b − K_q q̇)`` (the ``b`` term only when the stacked task dimension is below n):
bias compensation and optional damping in the remaining null space
(an addition to docs/method.md 6.2, which leaves a redundant arm's null space in free fall; see ``osc_torque``).
``(A)^{-1}_λ = (A² + λ²I)^{-1} A`` is the damped inverse.
Without damping and with a full-rank stacked Jacobian this gives ``ϑ̈_k = a_k`` for every task.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from hccbench.robot import Robot, TaskMapSpec
from hccbench.sim import BatchPolicy, Plant, rollout
from hccbench.splines import CubicReference


def damped_inverse(A: np.ndarray, lam: float) -> np.ndarray:
    """``(A² + λ² I)^{-1} A`` for a symmetric PSD ``A`` (the exact inverse when λ = 0 and A is PD)."""
    if lam == 0.0:
        return np.linalg.pinv(A, hermitian=True)
    return np.linalg.solve(A @ A + lam**2 * np.eye(A.shape[0]), A)


def osc_torque(
    M: np.ndarray,
    b: np.ndarray,
    v: np.ndarray,
    Js: list[np.ndarray],
    drifts: list[np.ndarray],
    accels: list[np.ndarray],
    damping: tuple[float, ...] | list[float],
    posture_damping: float = 0.0,
    Minv: np.ndarray | None = None,
) -> np.ndarray:
    """Prioritised OSC torque (docs/method.md 6.2) for one state.

    Args:
        M: Inertia (n, n).
        b: Bias torques (n,).
        v: Joint velocity (n,).
        Js: Task Jacobians, priority order.
        drifts: ``J̇_k q̇`` per task.
        accels: Desired task accelerations ``a_k``.
        damping: ``λ_k`` per task.
        posture_damping: ``K_q`` of the null-space joint damping.
        Minv: ``M^{-1}`` if already known.

    Returns:
        Torque (n,), N·m.
    """
    n = M.shape[0]
    Mi = np.linalg.inv(M) if Minv is None else Minv
    Nc = np.eye(n)
    tau = np.zeros(n)
    for J, dJv, a, lam in zip(Js, drifts, accels, damping, strict=True):
        Jk = J @ Nc
        Lam = damped_inverse(Jk @ Mi @ Jk.T, lam)
        F = Lam @ (a - dJv - J @ Mi @ (tau - b))
        tau = tau + Jk.T @ F
        Jbar = Mi @ Jk.T @ Lam
        Nc = Nc - Jbar @ Jk
    # Bias compensation (and optional damping) in the remaining null space. docs/method.md 6.2 starts from τ = 0
    # and compensates b only through the task-space terms, which leaves the null space of a redundant arm in
    # free fall under gravity; adding N_{<m+1}ᵀ b is what OSC users do and changes no task acceleration
    # (J_k M^{-1} N_{<m+1}ᵀ = 0). It is applied only when the stacked task dimension is below n, so a
    # square stack such as the DIPC's keeps docs/method.md's torque exactly.
    if sum(J.shape[0] for J in Js) < n:  # a residual null space exists (redundant robot)
        tau = tau + Nc.T @ b
    if posture_damping > 0.0:
        tau = tau + Nc.T @ (-posture_damping * v)
    return tau


class OSCPolicy(BatchPolicy):
    """OSC run sample by sample (Pinocchio kinematics per sample).

    Args:
        robot: The robot model.
        specs: Task maps in priority order.
        refs: Spline reference per task.
        dt: Control interval (s): stage ``k`` tracks the references at ``t = k Δt``.
        kp: Task proportional gain (1/s²).
        kd: Task derivative gain (1/s).
        damping: Damped-inverse ``λ`` per task.
        kq: Null-space joint damping (N·m·s/rad).
    """

    def __init__(
        self,
        robot: Robot,
        specs: Sequence[TaskMapSpec],
        refs: Sequence[CubicReference],
        dt: float,
        kp: float,
        kd: float,
        damping: tuple[float, ...],
        kq: float,
    ):
        self.robot, self.specs, self.refs, self.dt = robot, list(specs), list(refs), float(dt)
        self.kp, self.kd, self.damping, self.kq = kp, kd, damping, kq

    def torque(self, k: int, x: np.ndarray) -> np.ndarray:
        """OSC torque for one state at stage ``k``."""
        robot, n = self.robot, self.robot.n
        q, v = x[:n], x[n:]
        quant = robot.task_quantities(q, v, self.specs)
        t = k * self.dt
        Js, drifts, accs = [], [], []
        for (g, J, dJv), ref in zip(quant, self.refs, strict=True):
            pr, vr, ar = ref(t)
            accs.append(ar + self.kd * (vr - J @ v) + self.kp * (pr - g))
            Js.append(J)
            drifts.append(dJv)
        M = robot.mass_matrix(q)
        b = robot.bias(q, v)
        return osc_torque(M, b, v, Js, drifts, accs, self.damping, self.kq)

    def act(self, k: int, X: np.ndarray) -> np.ndarray:
        """Torques for a batch of states."""
        return np.stack([self.torque(k, x) for x in X])


def reference_rollout(
    plant: Plant,
    policy: OSCPolicy,
    x0: np.ndarray,
    horizon: int,
    torque_limit: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """The noise-free closed-loop rollout ``(X (N+1, 2n), U (N, n))`` of a reference policy from ``x0``."""
    ro = rollout(plant, policy, x0[None, :], None, horizon, torque_limit)
    return ro.X[0], ro.U[0]
