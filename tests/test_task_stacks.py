"""Every built-in task stack loads, validates and, when declared reachable, its reference reaches level 1.

The arm and humanoid stacks (issue 12) also: end with a level on every joint (a posture level), last at least
T = 1 s, keep every bound at least 1.5 x its last-step noise floor, and ask for less terminal variance than
noisy OSC leaves on every level but the posture level, whose bound is loose on purpose (see the stacks'
comments) (checked by Monte Carlo against a computed bound: a small default run on two stacks, every stack
with ``-m slow``).
"""

from __future__ import annotations

import glob
import os
import re

import numpy as np
import pytest

from hccbench import registry
from hccbench.evaluate import evaluate
from hccbench.scenario import build_scenario, floor_ratios, noise_floors
from hccbench.taskfile import load_task_file, resolve_task

TASK_DIR = os.path.join(os.path.dirname(__file__), os.pardir, "tasks")
FILES = sorted(f for f in glob.glob(os.path.join(TASK_DIR, "*.toml")) if not f.endswith("pyproject.toml"))
ARM_STACKS = sorted(n for n in registry.names("tasks") if not n.startswith("dipc"))
FLOOR_RATIO = 1.5  # issue 12: every bound at least 1.5 x its last-step floor
MIN_DURATION = 1.0  # s, issue 12: horizons of at least T = 1 s


def test_every_task_file_is_registered():
    stems = {os.path.splitext(os.path.basename(f))[0] for f in FILES}
    assert stems == set(registry.names("tasks"))


@pytest.mark.parametrize("path", FILES, ids=lambda p: os.path.basename(p))
def test_task_file_loads_and_respects_noise_floors(path):
    stack = load_task_file(path)
    margin = stack.hcc.terminal_factor
    sc = build_scenario(stack)
    for task, floor in zip(stack.tasks, noise_floors(sc), strict=True):
        # the bound the SDP is asked to meet (with the margin) must lie above the uncontrollable floor
        assert np.linalg.eigvalsh(margin * task.sigma_d - floor).min() > 0, task.name
    for task, ratio in zip(stack.tasks, floor_ratios(sc), strict=True):
        assert ratio >= FLOOR_RATIO, f"{stack.name} {task.name}: Σ^d only {ratio:.3f} x its noise floor"


@pytest.mark.parametrize("name", ARM_STACKS)
def test_arm_stacks_are_fair(name):
    """Issue 12: T >= 1 s, a last level on every joint, Ru in the acceleration metric, reachable level 1."""
    stack = resolve_task(name)
    robot = registry.load("robots", stack.robot)()
    assert stack.horizon * stack.dt >= MIN_DURATION, f"{name}: T = {stack.horizon * stack.dt:.3f} s"
    last = stack.tasks[-1]
    assert last.map.kind == "joint" and sorted(last.map.joints) == list(range(robot.n)), f"{name}: no posture level"
    assert stack.reachable
    q0 = robot.q_default if stack.q_mean is None else stack.q_mean
    metric = np.linalg.inv(robot.mass_matrix(q0))
    for t in stack.tasks:  # Ru = {metric = 0.01} on every level
        np.testing.assert_allclose(t.Ru, 0.01 * metric, rtol=1e-12, atol=0)


@pytest.mark.parametrize("name", registry.names("tasks"))
def test_reachable_stacks_reach_level_one(name):
    stack = resolve_task(name)
    sc = build_scenario(stack)
    n = sc.robot.n
    qN = sc.X_ref[-1][:n]
    first = stack.tasks[0]
    reached = sc.robot.task_value(qN, first.map)
    travel = np.linalg.norm(first.goal - sc.refs[0].start)
    err = np.linalg.norm(reached - first.goal)
    if stack.reachable:
        # noise-free OSC tracks a rest-to-rest cubic with a lag that vanishes as t -> T: within 2% of the travel
        assert err <= 0.02 * travel, f"{name}: level-1 error {err:.4f} for travel {travel:.3f}"
    else:
        # declared unreachable (the paper's DIPC goals): the lower levels cannot all be met
        errs = [np.linalg.norm(sc.robot.task_value(qN, t.map) - t.goal) for t in stack.tasks]
        assert max(errs) > 0.05, f"{name} is declared unreachable but every goal is met"
    assert np.all(np.isfinite(sc.X_ref))
    if stack.torque_limit is not None:  # the reference keeps inside the bounds it was designed with
        assert np.all(np.abs(sc.U_ref) < sc.torque_limit), name


def test_unreachable_bound_below_floor_is_rejected(tmp_path):
    src = open(os.path.join(TASK_DIR, "panda_reach.toml"), encoding="utf-8").read()
    bad = re.sub(r"^sigma_d = .*$", "sigma_d = 1e-5", src, count=1, flags=re.MULTILINE)
    p = tmp_path / "panda_tight.toml"
    p.write_text(bad, encoding="utf-8")
    from hccbench.errors import TaskFileError

    stack = load_task_file(str(p))  # loading runs no rollout: the floors are checked with the scenario's reference
    with pytest.raises(TaskFileError) as exc:
        build_scenario(stack)
    msg = str(exc.value)
    assert "task[0].sigma_d" in msg and "noise floor" in msg and "\n" not in msg


# ------------------------------------------------------------------------------------ bounds tighter than OSC
Z_MARGIN = 3.0  # the Monte-Carlo statistic must clear its bound by 3 standard deviations


def osc_exceeds_bounds(name: str, samples: int) -> None:
    """Noisy OSC's terminal covariance is significantly above every level's ``Σ^d`` but the last (posture).

    For each level, ``t = tr(Σ^d⁻¹ Ĉ) / n_i`` with ``Ĉ`` OSC's sample terminal covariance has mean
    ``tr(Σ^d⁻¹ C) / n_i`` and, for Gaussian samples, variance ``2 tr((Σ^d⁻¹ C)²) / ((S − 1) n_i²)``; the bounds are
    0.5-0.67 x OSC's covariance, so ``t`` is about 1.5-2. The test asks ``t − 3 sd(t) > 1``: OSC does not meet the
    bound on average over the directions. With 500 runs ``sd ≤ 0.11`` for a 1-D level, so a right stack passes
    with probability above 1 − 1e-4 and a bound at OSC's covariance (``t = 1``) passes with probability 0.0013.
    """
    stack = resolve_task(name)
    comp = evaluate(stack, seed=11, samples=samples, requests=[("osc", None, {})])
    run = next(r for r in comp.runs if r.label == "osc" and r.noise)
    keep = ~run.rollouts.diverged
    assert keep.all(), f"{name}: OSC diverged"
    for t, xs in zip(stack.tasks[:-1], run.task_states, strict=False):
        C = np.atleast_2d(np.cov(xs[keep, -1, : t.dim].T))
        B = np.linalg.solve(t.sigma_d, C)
        tr = float(np.trace(B)) / t.dim
        sd = float(np.sqrt(2.0 * np.trace(B @ B) / (samples - 1))) / t.dim
        assert tr - Z_MARGIN * sd > 1.0, f"{name} {t.name}: tr(Σ^d⁻¹ Ĉ)/n = {tr:.3f} ± {sd:.3f}, not above 1"


@pytest.mark.parametrize("name", ["so101_reach", "z1_reach"])
def test_bounds_are_tighter_than_osc(name):
    osc_exceeds_bounds(name, samples=500)


@pytest.mark.slow
@pytest.mark.parametrize("name", ARM_STACKS)
def test_bounds_are_tighter_than_osc_every_stack(name):
    osc_exceeds_bounds(name, samples=1000)
