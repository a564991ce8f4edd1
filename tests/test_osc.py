"""Prioritised OSC (docs/method.md 6.2): tracking on a fully actuated arm and strict priority of task 1."""

from __future__ import annotations

import numpy as np
import pytest

from hccbench import registry
from hccbench.controllers.osc import OSC, osc_torque
from hccbench.robot import TaskMapSpec
from hccbench.scenario import build_scenario
from hccbench.sim import rollout
from hccbench.taskfile import parse_task_stack

EE = TaskMapSpec("frame", "ee")
WRIST = TaskMapSpec("joint", joints=(3, 4, 5))
ALL_JOINTS = TaskMapSpec("joint", joints=(0, 1, 2, 3, 4, 5))


@pytest.fixture(scope="module")
def ur5():
    return registry.load("robots", "ur5")()


def arm_stack(robot, horizon=100, dt=0.01, damping=(0.0, 0.0)):
    """UR5: EE position (3) over three wrist joints (3): a full-rank 6 x 6 stack, reachable goals."""
    q0 = robot.q_default
    ee0 = robot.task_value(q0, EE)
    doc = {
        "stack": {"robot": "ur5", "horizon": horizon, "dt": dt},
        "initial": {"q_cov": 1e-4},
        "noise": {"W": 1e-4},
        "osc": {"damping": list(damping)},
        "task": [
            {
                "name": "ee",
                "map": "frame",
                "frame": "ee",
                "goal": list(ee0 + [0.05, -0.04, 0.03]),
                "sigma_d": 1e-3,
            },
            {
                "name": "wrist",
                "map": "joint",
                "joints": [3, 4, 5],
                "goal": list(q0[3:] + [0.1, -0.1, 0.1]),
                "sigma_d": 1e-3,
            },
        ],
    }
    return parse_task_stack(doc, "<test>", "ur5_two_tasks", robot=robot)


def random_state(robot, rng):
    q = robot.q_default + 0.3 * rng.standard_normal(robot.n)
    v = 0.5 * rng.standard_normal(robot.n)
    return q, v


def task_accel(robot, q, v, tau, spec):
    """ϑ̈ = J q̈ + J̇ q̇ with q̈ = M^{-1}(τ − b) (forward dynamics, independent of the OSC algebra)."""
    qdd = robot.forward_dynamics(q, v, tau)
    _, J, dJv = robot.task_quantities(q, v, [spec])[0]
    return J @ qdd + dJv


def test_noise_free_osc_tracks_reachable_reference(ur5):
    st = arm_stack(ur5)
    sc = build_scenario(st, ur5)
    ts = sc.task_states(sc.X_ref)
    for i, task in enumerate(st.tasks):
        ref = np.array([sc.refs[i](k * st.dt)[0] for k in range(st.horizon + 1)])
        pos = ts[i][:, : task.dim]
        assert np.abs(pos[-1] - task.goal).max() < 1e-3, task.name
        assert np.abs(pos - ref).max() < 1e-3, task.name  # along the whole path, not only at the end
    # the reference actually moved: the test is not satisfied by standing still
    assert np.linalg.norm(ts[0][-1, :3] - ts[0][0, :3]) > 0.05


def test_osc_tracking_error_shrinks_with_dt(ur5):
    """Zero-order-hold tracking error is first order in Δt: halving Δt roughly halves the lag."""
    errs = []
    for N, dt in ((25, 0.04), (50, 0.02)):
        sc = build_scenario(arm_stack(ur5, N, dt), ur5)
        pos = sc.task_states(sc.X_ref[-1:])[0][0, :3]
        errs.append(np.abs(pos - sc.stack.tasks[0].goal).max())
    assert 1.5 < errs[0] / errs[1] < 3.0, errs


@pytest.mark.parametrize("task2", [WRIST, ALL_JOINTS], ids=["full-rank", "redundant-conflicting"])
def test_lower_priority_does_not_disturb_task1(ur5, task2):
    rng = np.random.default_rng(1)
    for _ in range(10):
        q, v = random_state(ur5, rng)
        quant = ur5.task_quantities(q, v, [EE, task2])
        Js = [J for _, J, _ in quant]
        drifts = [d for _, _, d in quant]
        a1 = rng.standard_normal(3)
        a2 = rng.standard_normal(task2.dim)
        M, b = ur5.mass_matrix(q), ur5.bias(q, v)
        tau1 = osc_torque(M, b, v, Js[:1], drifts[:1], [a1], [0.0])
        tau12 = osc_torque(M, b, v, Js, drifts, [a1, a2], [0.0, 0.0])
        acc1 = task_accel(ur5, q, v, tau12, EE)
        np.testing.assert_allclose(acc1, a1, atol=1e-8 * (1 + np.abs(a1).max()))
        np.testing.assert_allclose(task_accel(ur5, q, v, tau1, EE), a1, atol=1e-8)
        # adding task 2 changed the motion (otherwise the check above is empty)
        assert np.abs(tau12 - tau1).max() > 1e-3
        if task2 is WRIST:  # full-rank stack: task 2 is met exactly as well
            np.testing.assert_allclose(task_accel(ur5, q, v, tau12, WRIST), a2, atol=1e-7)


def test_damped_lower_task_still_preserves_task1(ur5):
    """Damping of task 2 (λ_2 > 0) changes task 2's accuracy, never task 1's."""
    rng = np.random.default_rng(2)
    q, v = random_state(ur5, rng)
    quant = ur5.task_quantities(q, v, [EE, WRIST])
    Js, drifts = [J for _, J, _ in quant], [d for _, _, d in quant]
    a = [rng.standard_normal(3), rng.standard_normal(3)]
    M, b = ur5.mass_matrix(q), ur5.bias(q, v)
    tau = osc_torque(M, b, v, Js, drifts, a, [0.0, 0.5])
    np.testing.assert_allclose(task_accel(ur5, q, v, tau, EE), a[0], atol=1e-8)
    assert np.abs(task_accel(ur5, q, v, tau, WRIST) - a[1]).max() > 1e-3


def test_osc_policy_batch_matches_single(ur5):
    sc = build_scenario(arm_stack(ur5, horizon=5, dt=0.02), ur5)
    pol = OSC().prepare(sc).policy
    bank = sc.bank(3, 4)
    X0 = sc.initial_states(bank)
    U = pol.act(0, X0)
    for s in range(4):
        np.testing.assert_array_equal(U[s], pol.torque(0, X0[s]))
    ro = rollout(sc.plant, pol, X0, bank, 5)
    assert not ro.diverged.any()
