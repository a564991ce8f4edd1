"""Model mismatch: the simulated plant differs from the nominal model by exactly the stated amounts.

- Every link's mass and rotational inertia (about its centre of mass) is scaled by exactly ``1 ± fraction``
  with the documented per-link signs, centres of mass and rotor inertia unchanged, the nominal model untouched.
- Friction is the torque ``−D q̇`` and the delay holds the previous command (the plant-level identities are in
  tests/test_sim.py; here the wiring from a task stack to the scenario's simulation plant).
- The controllers keep the nominal model (same reference, same linearisation), and one seed gives every
  controller the same initial states and the same noise on the mismatched plant (common random numbers).
"""

from __future__ import annotations

import numpy as np
import pytest

from hccbench import registry
from hccbench.evaluate import evaluate
from hccbench.mismatch import Mismatch, link_signs, mismatched_model, simulation_plant
from hccbench.scenario import build_scenario
from hccbench.sim import psd_factor
from hccbench.taskfile import resolve_task


@pytest.mark.parametrize("name", ["panda", "talos_upper"])
def test_masses_and_inertias_are_off_by_the_stated_fraction(name: str) -> None:
    robot = registry.load("robots", name)()
    mm = Mismatch(mass=0.1, inertia=0.2, seed=3)
    model = mismatched_model(robot.model, mm)
    signs = link_signs(len(robot.model.inertias) - 1, 3)
    assert set(np.unique(signs)) <= {-1.0, 1.0} and len(set(signs)) == 2  # both signs occur on these robots
    for j, s in enumerate(signs, start=1):
        nom, new = robot.model.inertias[j], model.inertias[j]
        assert new.mass == pytest.approx((1 + 0.1 * s) * nom.mass, rel=1e-15)
        np.testing.assert_allclose(new.inertia, (1 + 0.2 * s) * nom.inertia, rtol=1e-15, atol=0)
        np.testing.assert_array_equal(new.lever, nom.lever)
    np.testing.assert_array_equal(model.armature, robot.model.armature)
    # the nominal model is a separate object, unchanged
    fresh = registry.load("robots", name)()
    assert [i.mass for i in robot.model.inertias] == [i.mass for i in fresh.model.inertias]
    # the total mass moves by exactly Σ s_j f m_j
    masses = np.array([i.mass for i in robot.model.inertias[1:]])
    assert sum(i.mass for i in model.inertias[1:]) == pytest.approx(masses.sum() + 0.1 * signs @ masses, rel=1e-14)


def test_signs_are_deterministic_from_the_seed() -> None:
    assert np.array_equal(link_signs(20, 0), link_signs(20, 0))
    assert not np.array_equal(link_signs(20, 0), link_signs(20, 1))


def test_nominal_mismatch_is_the_nominal_plant() -> None:
    sc = build_scenario(resolve_task("ur5_reach"))
    assert sc.sim_plant is sc.plant
    assert simulation_plant(sc.plant, Mismatch()) is sc.plant
    assert Mismatch().nominal and Mismatch().label() == "nominal"
    assert Mismatch(mass=0.1, inertia=0.1, friction=(0.5,), delay=1).label() == (
        "mass 10%, inertia 10%, friction 0.5, delay 1"
    )
    for bad in ({"mass": 1.0}, {"inertia": -0.1}, {"friction": (-1.0,)}, {"delay": 2}):
        with pytest.raises(ValueError):
            Mismatch(**bad)


@pytest.mark.parametrize("model", ["position", "actuator"])
def test_controllers_share_noise_on_the_mismatched_plant(model: str) -> None:
    """OSC and HQP on a mismatched UR5 (10 % masses and inertias, friction, delay): same X0, same noise.

    The realised noise of every step is recovered from the mismatched plant's own map and compared with the
    bank's draws: position model ``x⁺ − F̃(x, ũ) = √Δt [I; 0] W^{1/2} ξ``; actuator model
    ``x⁺ = F̃(x, ũ + W^{1/2} ξ / √Δt)``, with ``ũ`` the delayed command. The controllers' reference is the
    nominal one.
    """
    nominal = resolve_task("ur5_reach").with_overrides(horizon=6)
    if model == "actuator":
        nominal = nominal.with_overrides(noise_model="actuator", W=0.05 * np.eye(6))
    mm = Mismatch(mass=0.1, inertia=0.1, friction=(0.8,), delay=1, seed=0)
    stack = nominal.with_overrides(mismatch=mm)
    # check_floor=False: the actuator reading at this W puts the wrist's posture floor above the stack's bound,
    # which is irrelevant to what is tested here (the noise samples every controller sees)
    sc = build_scenario(stack, check_floor=False)
    ref = build_scenario(nominal, check_floor=False)
    np.testing.assert_array_equal(sc.X_ref, ref.X_ref)  # the controllers' reference ignores the mismatch
    assert sc.sim_plant is not sc.plant and sc.plant.robot is sc.robot
    assert sc.sim_plant.delay == 1 and np.array_equal(sc.sim_plant.friction, np.full(6, 0.8))
    assert sc.sim_plant.robot.model.inertias[2].mass != sc.robot.model.inertias[2].mass

    comp = evaluate(stack, seed=5, samples=4, requests=[("osc", None, {}), ("hqp", None, {})], scenario=sc)
    runs = {r.label: r for r in comp.runs if r.rollouts is not None and r.noise}
    assert set(runs) == {"osc", "hqp"}
    bank = sc.bank(5, 4)
    Wh = psd_factor(stack.W)
    w = bank.xi[:, :, : Wh.shape[1]] @ Wh.T  # (S, N, n)
    plant = sc.sim_plant
    for run in runs.values():
        X, U = run.rollouts.X, run.rollouts.U
        np.testing.assert_array_equal(X[:, 0], sc.initial_states(bank))
        assert not np.allclose(X[:, -1], runs["osc"].rollouts.X[:, -1]) or run.label == "osc"
        for s in range(4):
            for k in range(6):
                held = U[s, max(k - 1, 0)]
                if model == "position":
                    noise = X[s, k + 1] - plant.step(X[s, k], held)
                    np.testing.assert_allclose(noise, plant.C @ w[s, k], rtol=0, atol=1e-12)
                else:
                    expected = plant.step(X[s, k], held + w[s, k] / np.sqrt(stack.dt))
                    np.testing.assert_allclose(X[s, k + 1], expected, rtol=0, atol=1e-12)


def test_robustness_suite_sweeps_every_robot() -> None:
    """The ``robustness`` suite: one stack per built-in robot at 0/5/10/20 % mass and inertia mismatch."""
    from hccbench.suites import expand, get_suite

    plans = expand(get_suite("robustness"))
    by_robot: dict[str, set[float]] = {}
    for p in plans:
        mm = p.stack.mismatch
        assert mm is not None and mm.mass == mm.inertia and not any(mm.friction) and mm.delay == 0
        assert p.stack.name.endswith(f"-mm{100 * mm.mass:g}")
        by_robot.setdefault(p.stack.robot, set()).add(mm.mass)
        assert {c.controller for c in p.cells} >= {"osc", "hqp"}
    assert set(by_robot) == set(registry.names("robots")) - {"linear2"}
    assert all(levels == {0.0, 0.05, 0.10, 0.20} for levels in by_robot.values())
    assert len({p.stack.name for p in plans}) == len(plans)  # every level is its own stack row
