"""A scenario: one task stack made concrete on its robot, with references and the noise-free rollout.

Every controller of a comparison is prepared from the same :class:`Scenario` and simulated on the same
plant with the same noise bank (common random numbers). The controllers use the nominal ``plant``; the
simulator runs ``sim_plant``, which differs from it when the stack states a model mismatch
(:mod:`hccbench.mismatch`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from hccbench import registry
from hccbench.errors import TaskFileError
from hccbench.hcc import build
from hccbench.mismatch import simulation_plant
from hccbench.reference import OSCPolicy, reference_rollout
from hccbench.robot import Robot
from hccbench.sim import NoiseBank, Plant, initial_states, psd_factor
from hccbench.splines import CubicReference
from hccbench.taskfile import TaskStack


@dataclass
class Scenario:
    """Concrete scenario.

    Attributes:
        stack: The task stack.
        robot: Robot model.
        plant: Discrete plant F with the stack's noise.
        q_mean: Mean initial configuration μ_q0 (n,).
        torque_limit: Symmetric torque bound (n,) or None.
        refs: Spline reference per task (from ``g_i(μ_q0)`` to the goal over T = N Δt).
        X_ref: Noise-free OSC rollout ("OSC w/o") states (N+1, 2n) on the nominal plant: HCC's linearisation
            trajectory.
        U_ref: Its torques (N, n).
        sim_plant: The plant the Monte-Carlo runs are simulated on (``plant`` unless the stack states a
            mismatch).
    """

    stack: TaskStack
    robot: Robot
    plant: Plant
    q_mean: np.ndarray
    torque_limit: np.ndarray | None
    refs: list[CubicReference]
    X_ref: np.ndarray
    U_ref: np.ndarray
    sim_plant: Plant | None = None

    def __post_init__(self) -> None:
        if self.sim_plant is None:
            self.sim_plant = self.plant

    @property
    def N(self) -> int:
        """Horizon."""
        return self.stack.horizon

    @property
    def x0_mean(self) -> np.ndarray:
        """Mean initial state ``[μ_q0; 0]``."""
        return np.concatenate([self.q_mean, np.zeros(self.robot.n)])

    def bank(self, seed: int, samples: int) -> NoiseBank:
        """The noise bank shared by all controllers of this scenario for one seed."""
        r0 = psd_factor(self.stack.q_cov).shape[1]
        nw = psd_factor(self.stack.W).shape[1]
        return NoiseBank.draw(seed, samples, self.N, r0, nw)

    def initial_states(self, bank: NoiseBank) -> np.ndarray:
        """Initial states of every run of a bank."""
        return initial_states(self.q_mean, self.stack.q_cov, bank)

    def task_states(self, X: np.ndarray) -> list[np.ndarray]:
        """Task states ``[g_i(q); J_i q̇]`` of states ``X`` (..., 2n), one array (..., d_i) per task."""
        n = self.robot.n
        flat = X.reshape(-1, 2 * n)
        specs = [t.map for t in self.stack.tasks]
        out = [np.empty((flat.shape[0], 2 * t.dim)) for t in self.stack.tasks]
        for j, x in enumerate(flat):
            for i, (g, J, _) in enumerate(self.robot.task_quantities(x[:n], x[n:], specs)):
                out[i][j] = np.concatenate([g, J @ x[n:]])
        return [o.reshape(*X.shape[:-1], o.shape[-1]) for o in out]

    def terminal_targets(self) -> list[np.ndarray]:
        """HCC terminal mean targets μ^d_{i,N}: the reference's terminal task positions or the goals."""
        return build.terminal_targets(self)


def noise_floors(sc: Scenario) -> list[np.ndarray]:
    """Last-step noise floor of every task's terminal position covariance at the terminal reference.

    The noise of the last interval enters ``x_N`` after the last control, so no policy can remove it
    (:func:`hccbench.hcc.build.terminal_noise_floors`; with position noise ``J_i W J_iᵀ · Δt`` or ``· 1``).

    Returns:
        One (n_i x n_i) floor per task.
    """
    return build.terminal_noise_floors(sc)


def floor_ratios(sc: Scenario) -> list[float]:
    """Per task, how far the bound lies above its last-step floor: the largest ``r`` with ``Σ^d ⪰ r · floor``.

    ``r = 1 / λ_max(L⁻¹ F L⁻ᵀ)`` with ``Σ^d = L Lᵀ`` and ``F`` the floor (:func:`noise_floors`); ``inf`` when the
    floor is zero. The built-in stacks keep ``r ≥ 1.5`` (issue 12): a bound at the floor leaves a controller
    nothing to do but cancel the last interval's noise, which none can.
    """
    out = []
    for t, floor in zip(sc.stack.tasks, noise_floors(sc), strict=True):
        Li = np.linalg.inv(np.linalg.cholesky(t.sigma_d))
        top = float(np.linalg.eigvalsh(Li @ floor @ Li.T).max())
        out.append(math.inf if top <= 0.0 else 1.0 / top)
    return out


def check_noise_floors(sc: Scenario) -> None:
    """Raise a one-line :class:`TaskFileError` if a terminal bound ``Σ^d`` lies below its noise floor."""
    stack = sc.stack
    for i, (t, floor) in enumerate(zip(stack.tasks, noise_floors(sc), strict=True)):
        gap = np.linalg.eigvalsh(t.sigma_d - floor).min()
        if gap < 0:
            dt_factor = " Δt" if stack.noise_mode == "intensity" else ""
            form = f"J W Jᵀ{dt_factor}" if stack.noise_model == "position" else "J B W Bᵀ Jᵀ / Δt, actuator noise"
            raise TaskFileError(
                stack.path,
                f"task[{i}].sigma_d",
                f"bound {np.diag(t.sigma_d).round(6).tolist()} lies below the last-step noise floor "
                f"{np.diag(floor).round(6).tolist()} ({form} at the terminal reference; smallest eigenvalue of "
                f"Σ^d − floor {gap:.3g}): infeasible for every controller; raise sigma_d or lower noise.W",
            )


def build_scenario(stack: TaskStack, robot: Robot | None = None, check_floor: bool = True) -> Scenario:
    """Load the robot, build the plant and splines, and roll out the noise-free OSC reference.

    Args:
        stack: Validated task stack.
        robot: Robot instance (default: loaded from the registry by ``stack.robot``).
        check_floor: Check every terminal bound against its last-step noise floor at the reference
            (:func:`check_noise_floors`; the one place it is checked, with the one reference rollout).

    Raises:
        TaskFileError: A terminal bound below its noise floor (with ``check_floor``).
    """
    robot = robot if robot is not None else registry.load("robots", stack.robot)()
    plant = Plant(robot, stack.dt, stack.substeps, stack.W, stack.noise_mode, stack.noise_model)
    q_mean = robot.q_default.copy() if stack.q_mean is None else stack.q_mean.copy()
    tl = stack.torque_limit
    torque_limit = robot.torque_limit.copy() if isinstance(tl, str) else tl
    T = stack.horizon * stack.dt
    refs = [CubicReference(robot.task_value(q_mean, t.map), t.goal.copy(), T) for t in stack.tasks]
    sim_plant = simulation_plant(plant, stack.mismatch)
    sc = Scenario(stack, robot, plant, q_mean, torque_limit, refs, np.empty(0), np.empty(0), sim_plant)
    osc = OSCPolicy(robot, [t.map for t in stack.tasks], refs, stack.dt, stack.kp, stack.kd, stack.damping,
                    stack.posture_damping)  # fmt: skip
    sc.X_ref, sc.U_ref = reference_rollout(plant, osc, sc.x0_mean, stack.horizon, torque_limit)
    if check_floor:
        check_noise_floors(sc)
    return sc
