"""A scenario: one task stack made concrete on its robot, with references and the noise-free rollout.

Every controller of a comparison is prepared from the same :class:`Scenario` and simulated on the same
plant with the same noise bank (common random numbers). The controllers use the nominal ``plant``; the
simulator runs ``sim_plant``, which differs from it when the stack states a model mismatch
(:mod:`hccbench.mismatch`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hccbench import registry
from hccbench.mismatch import simulation_plant
from hccbench.robot import Robot
from hccbench.sim import NoiseBank, Plant, Rollouts, initial_states, psd_factor, rollout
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
        if self.stack.hcc.get("target", "reference") == "goal":
            return [t.goal.copy() for t in self.stack.tasks]
        n = self.robot.n
        specs = [t.map for t in self.stack.tasks]
        xN = self.X_ref[-1]
        return [g for g, _, _ in self.robot.task_quantities(xN[:n], xN[n:], specs)]


def build_scenario(stack: TaskStack, robot: Robot | None = None) -> Scenario:
    """Load the robot, build the plant and splines, and roll out the noise-free OSC reference.

    Args:
        stack: Validated task stack.
        robot: Robot instance (default: loaded from the registry by ``stack.robot``).
    """
    from hccbench.controllers.osc import OSC

    robot = robot if robot is not None else registry.load("robots", stack.robot)()
    plant = Plant(robot, stack.dt, stack.substeps, stack.W, stack.noise_mode, stack.noise_model)
    q_mean = robot.q_default.copy() if stack.q_mean is None else stack.q_mean.copy()
    tl = stack.torque_limit
    torque_limit = robot.torque_limit.copy() if isinstance(tl, str) else tl
    T = stack.horizon * stack.dt
    refs = [CubicReference(robot.task_value(q_mean, t.map), t.goal.copy(), T) for t in stack.tasks]
    sim_plant = simulation_plant(plant, stack.mismatch)
    sc = Scenario(stack, robot, plant, q_mean, torque_limit, refs, np.empty(0), np.empty(0), sim_plant)
    osc = OSC().make_policy(sc)
    ro: Rollouts = rollout(plant, osc, sc.x0_mean[None, :], None, stack.horizon, torque_limit)
    sc.X_ref = ro.X[0]
    sc.U_ref = ro.U[0]
    return sc
