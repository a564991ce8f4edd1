"""HQP baseline (docs/method.md 6.3): agreement with OSC, strict hierarchy, bounds, back-end agreement."""

from __future__ import annotations

import numpy as np
import pytest

from hccbench import registry
from hccbench.controllers.hqp import (
    HQP,
    hqp_step,
    integrator_coefficient,
    joint_limit_accel_bounds,
)
from hccbench.controllers.osc import OSC, osc_torque
from hccbench.errors import UsageError
from hccbench.robot import TaskMapSpec
from hccbench.scenario import build_scenario
from hccbench.sim import rollout
from hccbench.taskfile import parse_task_stack, resolve_task

EE = TaskMapSpec("frame", "ee")
WRIST = TaskMapSpec("joint", joints=(3, 4, 5))
ALL_JOINTS = TaskMapSpec("joint", joints=(0, 1, 2, 3, 4, 5))


@pytest.fixture(scope="module")
def ur5():
    return registry.load("robots", "ur5")()


def problem(robot, rng, specs):
    """A random state with random desired task accelerations: (q, v, M, b, Js, drifts, accels)."""
    q = robot.q_default + 0.3 * rng.standard_normal(robot.n)
    v = 0.5 * rng.standard_normal(robot.n)
    quant = robot.task_quantities(q, v, specs)
    Js = [J for _, J, _ in quant]
    drifts = [d for _, _, d in quant]
    accels = [3.0 * rng.standard_normal(s.dim) for s in specs]
    return q, v, robot.mass_matrix(q), robot.bias(q, v), Js, drifts, accels


def residual(J, dJv, a, qdd):
    return J @ qdd + dJv - a


@pytest.mark.parametrize("rho", [1e-6, 1e-10])
def test_hqp_matches_osc_without_inequalities(ur5, rho):
    """Full-rank 6 x 6 stack, no bounds: HQP = undamped OSC up to the O(ρ) regulariser bias."""
    rng = np.random.default_rng(0)
    errs = []
    for _ in range(8):
        q, v, M, b, Js, drifts, accels = problem(ur5, rng, [EE, WRIST])
        res = hqp_step(M, b, Js, drifts, accels, rho=rho)
        assert res.failed_level == 0
        tau_osc = osc_torque(M, b, v, Js, drifts, accels, [0.0, 0.0])
        qdd_osc = ur5.forward_dynamics(q, v, tau_osc)
        for J, d, a in zip(Js, drifts, accels):
            np.testing.assert_allclose(J @ qdd_osc + d, a, atol=1e-7)  # OSC itself is exact here
        errs.append(max(np.abs(J @ (res.qdd - qdd_osc)).max() for J in Js))
        # the HQP torque is consistent with its accelerations (dynamics equality)
        np.testing.assert_allclose(M @ res.qdd + b, res.tau, atol=1e-8 * (1 + np.abs(res.tau).max()))
    # the discrepancy is the regulariser's bias: O(ρ) with a modest constant (about 200 here)
    assert max(errs) < 1e3 * rho + 1e-9, (rho, max(errs))


def test_strict_hierarchy_conflicting_tasks(ur5):
    """Task 2 = all joints conflicts with the EE task: level 1's residual is untouched by level 2, and level
    2 reaches the constrained optimum (closed form via the null space of J_1)."""
    rng = np.random.default_rng(1)
    for _ in range(6):
        q, v, M, b, Js, drifts, accels = problem(ur5, rng, [EE, ALL_JOINTS])
        r1 = hqp_step(M, b, Js[:1], drifts[:1], accels[:1], rho=1e-10)
        r12 = hqp_step(M, b, Js, drifts, accels, rho=1e-10)
        e1_alone = residual(Js[0], drifts[0], accels[0], r1.qdd)
        e1_both = residual(Js[0], drifts[0], accels[0], r12.qdd)
        np.testing.assert_allclose(e1_both, e1_alone, atol=1e-7)
        assert np.abs(e1_both).max() < 1e-6  # level 1 is feasible, so exactly met
        # level 2: min ‖q̈ + 0 − a_2‖ s.t. J_1 q̈ = a_1 − J̇_1 q̇  ⇒  q̈* = J_1⁺ r_1 + (I − J_1⁺ J_1) a_2
        J1 = Js[0]
        J1p = np.linalg.pinv(J1)
        qdd_star = J1p @ (accels[0] - drifts[0]) + (np.eye(6) - J1p @ J1) @ (accels[1] - drifts[1])
        np.testing.assert_allclose(r12.qdd, qdd_star, atol=1e-6)
        # a weighted (non-strict) compromise would move task 1: the conflict is real
        e2 = residual(Js[1], drifts[1], accels[1], r12.qdd)
        assert np.linalg.norm(e2) > 1e-2


def test_strict_hierarchy_with_active_torque_bound(ur5):
    """With a tight torque bound level 1 cannot be met; its (nonzero) residual is still kept by level 2."""
    rng = np.random.default_rng(2)
    active = 0
    for _ in range(6):
        q, v, M, b, Js, drifts, accels = problem(ur5, rng, [EE, ALL_JOINTS])
        free = hqp_step(M, b, Js[:1], drifts[:1], accels[:1])
        lim = np.abs(b) + 0.3 * np.abs(free.tau - b)  # below what task 1 alone wants on some joints
        r1 = hqp_step(M, b, Js[:1], drifts[:1], accels[:1], tau_limit=lim)
        r12 = hqp_step(M, b, Js, drifts, accels, tau_limit=lim)
        assert r1.failed_level == 0 and r12.failed_level == 0
        e1_alone = residual(Js[0], drifts[0], accels[0], r1.qdd)
        e1_both = residual(Js[0], drifts[0], accels[0], r12.qdd)
        if np.linalg.norm(e1_alone) > 1e-3:
            active += 1
        np.testing.assert_allclose(e1_both, e1_alone, atol=1e-6 * (1 + np.linalg.norm(e1_alone)))
        assert np.all(np.abs(r12.tau) <= lim + 1e-8)
    assert active >= 3  # the bound really was active in most draws


def test_torque_bound_respected_in_rollout(ur5):
    """HQP with a scenario torque bound never exceeds it: the simulator counts no clipping."""
    st = arm_stack(ur5, horizon=20, dt=0.02, torque=[5.0, 5.0, 5.0, 1.0, 1.0, 1.0], kp=400.0, kd=40.0)
    sc = build_scenario(st, ur5)
    pol = HQP().prepare(sc)
    bank = sc.bank(0, 3)
    X0 = sc.initial_states(bank)
    ro = rollout(sc.plant, pol.policy, X0, bank, st.horizon, sc.torque_limit)
    assert ro.clipped.sum() == 0
    assert np.all(np.abs(ro.U) <= sc.torque_limit + 1e-12)
    assert pol.info["qp_failures"] == 0 and pol.info["qp_bound_violations"] == 0
    # the bound was binding (otherwise the test proves nothing): OSC with the same gains exceeds it
    osc_ro = rollout(
        sc.plant,
        registry.load("controllers", "osc")().prepare(sc).policy,
        X0,
        bank,
        st.horizon,
        sc.torque_limit,
    )
    assert osc_ro.clipped.sum() > 0
    assert np.isclose(np.abs(ro.U).max(axis=(0, 1)), sc.torque_limit).any()


@pytest.mark.parametrize("bounded", [False, True], ids=["unbounded", "torque-bounded"])
def test_daqp_and_proxqp_agree(ur5, bounded):
    """Two exact back-ends (each with its default formulation: null-space for the active-set DAQP, the literal
    equality form for the proximal ProxQP) give the same HQP solution.

    ProxQP's infeasibility test sometimes flags level 2 with active torque bounds although the warm start is
    feasible (about 1.5 % of random problems; the level then falls back, counted): at most 1 of 12 allowed.
    """
    rng = np.random.default_rng(3)
    fallbacks = active = 0
    for _ in range(12):
        q, v, M, b, Js, drifts, accels = problem(ur5, rng, [EE, ALL_JOINTS])
        lim = None
        if bounded:
            free = hqp_step(M, b, Js, drifts, accels)
            lim = np.abs(b) + 0.5 * np.abs(free.tau - b)
        rd = hqp_step(M, b, Js, drifts, accels, solver="daqp", tau_limit=lim)
        rp = hqp_step(M, b, Js, drifts, accels, solver="proxqp", tau_limit=lim)
        assert rd.failed_level == 0 and rp.failed_level in (0, 2)
        if rp.failed_level:
            fallbacks += 1
            continue
        np.testing.assert_allclose(rp.tau, rd.tau, atol=1e-6 * (1 + np.abs(rd.tau).max()))
        np.testing.assert_allclose(rp.qdd, rd.qdd, atol=1e-6 * (1 + np.abs(rd.qdd).max()))
        if bounded:
            active += bool(np.isclose(np.abs(rd.tau), lim, rtol=1e-9).any())
    assert fallbacks <= (1 if bounded else 0)
    assert active >= (8 if bounded else 0)  # bounds were really active


@pytest.mark.parametrize("bounded", [False, True], ids=["unbounded", "torque-bounded"])
def test_nullspace_and_equality_formulations_agree(ur5, bounded):
    rng = np.random.default_rng(4)
    for _ in range(5):
        q, v, M, b, Js, drifts, accels = problem(ur5, rng, [EE, ALL_JOINTS])
        lim = None
        if bounded:
            free = hqp_step(M, b, Js, drifts, accels)
            lim = np.abs(b) + 0.5 * np.abs(free.tau - b)
        rn = hqp_step(M, b, Js, drifts, accels, tau_limit=lim, formulation="nullspace")
        re = hqp_step(M, b, Js, drifts, accels, tau_limit=lim, formulation="equality")
        assert rn.failed_level == 0 and re.failed_level == 0
        np.testing.assert_allclose(rn.tau, re.tau, atol=1e-8 * (1 + np.abs(re.tau).max()))


def test_integrator_coefficient_matches_plant_substeps():
    """Constant acceleration through n semi-implicit Euler substeps moves q by Δt q̇ + c Δt² q̈."""
    dt, q, v, a = 0.03, 0.2, -0.7, 3.3
    for n in (1, 2, 4, 7):
        h = dt / n
        qq, vv = q, v
        for _ in range(n):
            vv += h * a
            qq += h * vv
        assert qq == pytest.approx(q + dt * v + integrator_coefficient(n) * dt**2 * a, abs=1e-14)


def test_joint_limit_bounds_keep_next_position_inside(ur5):
    """A limit placed just inside where the unconstrained HQP would go next step becomes active; the next
    position predicted with the plant's integrator coefficient sits on the limit; the plant agrees."""
    from hccbench.sim import Plant

    rng = np.random.default_rng(5)
    dt, substeps = 0.02, 4
    plant = Plant(ur5, dt, substeps)
    coef = integrator_coefficient(substeps)
    n = ur5.n
    for _ in range(4):
        q, v, M, b, Js, drifts, accels = problem(ur5, rng, [EE, WRIST])
        free = hqp_step(M, b, Js, drifts, accels)
        j = int(rng.integers(n))
        upper = np.full(n, np.inf)
        lower = np.full(n, -np.inf)
        upper[j] = q[j] + dt * v[j] + coef * dt**2 * (free.qdd[j] - 5.0)  # 5 rad/s² short of the free motion
        lo, hi = joint_limit_accel_bounds(q, v, lower, upper, dt, coef)
        assert hi[j] == pytest.approx(free.qdd[j] - 5.0)
        assert np.all(np.isinf(np.delete(hi, j))) and np.all(np.isinf(lo))
        res = hqp_step(M, b, Js, drifts, accels, qdd_bounds=(lo, hi))
        assert res.failed_level == 0
        assert res.qdd[j] == pytest.approx(hi[j], abs=1e-7)  # active
        assert plant.step(np.concatenate([q, v]), free.tau)[j] > upper[j] + 1e-3  # free motion overshoots
        # the plant re-evaluates M, b at every substep, so q̈ is not exactly constant: tiny overshoot only
        assert plant.step(np.concatenate([q, v]), res.tau)[j] <= upper[j] + 2e-5


def test_infeasible_level_falls_back_and_counts(ur5):
    """Joint limit violated beyond what the torque bound can correct: no crash, counted failure, bounded τ."""
    st = arm_stack(ur5, horizon=4, dt=0.02, joint_limits=True, torque=1.0)
    sc = build_scenario(st, ur5)
    pol = HQP().prepare(sc).policy
    n = ur5.n
    x = sc.x0_mean.copy()
    x[2] = ur5.q_upper[2] + 0.5  # outside the range, moving further out
    x[n + 2] = 5.0
    U = pol.act(0, np.stack([x, sc.x0_mean]))
    assert np.all(np.isfinite(U)) and np.all(np.abs(U) <= 1.0)
    assert pol.info["qp_failures"] == 1 and pol.info["qp_failures_by_level"][0] == 1
    assert pol.info["qp_steps"] == 2


def test_hqp_on_dipc_paper_via_registry():
    """Registry plugin on the paper scenario (N = 10: an aggressive reference through the stretched-arm
    singularity). The plain strict HQP diverges in some runs there; with damping on the cart level it runs."""
    st = resolve_task("dipc_paper").with_overrides(horizon=10)
    sc = build_scenario(st)
    bank = sc.bank(0, 5)
    X0 = sc.initial_states(bank)
    plain = registry.load("controllers", "hqp")(qp_solver="daqp", damping=[0.0, 0.0])  # strict, overriding [hqp]
    assert plain.uses_sdp is False
    pol = plain.prepare(sc)
    assert pol.status == "ok"
    ro = rollout(sc.plant, pol.policy, X0, bank, st.horizon, sc.torque_limit)
    assert pol.info["qp_steps"] == 5 * 10  # diverged runs are frozen (finite), so every step is counted
    assert np.all(np.isfinite(ro.U))
    damped = registry.load("controllers", "hqp")(damping=[0.1, 1.0])
    pol_d = damped.prepare(sc)
    ro_d = rollout(sc.plant, pol_d.policy, X0, bank, st.horizon, sc.torque_limit)
    assert not ro_d.diverged.any()
    assert pol_d.info["qp_steps"] == 5 * 10 and pol_d.info["qp_failures"] == 0
    assert pol_d.info["damping"] == [0.1, 1.0]
    # damping bounds the effort near the singularity (noise-free reference run)
    u_plain = rollout(sc.plant, plain.prepare(sc).policy, sc.x0_mean[None], None, st.horizon).U
    u_damped = rollout(sc.plant, damped.prepare(sc).policy, sc.x0_mean[None], None, st.horizon).U
    assert np.abs(u_damped).max() < 0.1 * np.abs(u_plain).max()
    # noise-free, first steps (far from the singularity, full-rank 3 x 3 stack): the plain HQP follows the
    # undamped OSC (the scenario's OSC damps the cart task, λ_2 = 0.2, so it is not the comparison here)
    r_h = rollout(sc.plant, HQP(rho=1e-10, damping=[0.0, 0.0]).prepare(sc).policy, sc.x0_mean[None], None, 3)
    r_o = rollout(sc.plant, OSC(damping=[0.0, 0.0]).prepare(sc).policy, sc.x0_mean[None], None, 3)
    np.testing.assert_allclose(r_h.X[0], r_o.X[0], atol=1e-5)
    assert np.abs(r_o.X[0] - sc.X_ref[:4]).max() > 1e-2  # ... which differs from the damped reference


def test_bad_settings_are_usage_errors():
    with pytest.raises(UsageError, match="qp_solver 'nope' is not available.*daqp"):
        HQP(qp_solver="nope")
    with pytest.raises(UsageError, match="rho"):
        HQP(rho=-1.0)
    with pytest.raises(UsageError, match="damping"):
        HQP(damping=["x"])
    sc = build_scenario(resolve_task("dipc_paper").with_overrides(horizon=3))
    with pytest.raises(UsageError, match="damping has 1 entries"):
        HQP(damping=[0.1]).prepare(sc)


def arm_stack(robot, horizon, dt, torque=None, joint_limits=False, kp=16.0, kd=8.0, q_mean=None):
    q0 = robot.q_default if q_mean is None else q_mean
    ee0 = robot.task_value(q0, EE)
    doc = {
        "stack": {"robot": "ur5", "horizon": horizon, "dt": dt},
        "initial": {"q_cov": 1e-4, "q_mean": [float(x) for x in q0]},
        "noise": {"W": 1e-4},
        "osc": {"damping": [0.0, 0.0], "kp": kp, "kd": kd},
        "limits": {"joint_limits": joint_limits},
        "task": [
            {
                "name": "ee",
                "map": "frame",
                "frame": "ee",
                "goal": list(ee0 + [0.1, -0.1, 0.1]),
                "sigma_d": 1e-3,
            },
            {
                "name": "wrist",
                "map": "joint",
                "joints": [3, 4, 5],
                "goal": list(q0[3:] + 0.3),
                "sigma_d": 1e-3,
            },
        ],
    }
    if torque is not None:
        doc["limits"]["torque"] = torque
    return parse_task_stack(doc, "<test>", "ur5_hqp", robot=robot)
