"""Receding-horizon HCC, ``hcc-mpc`` (issue 13 item 3, docs/method.md §12 D14).

1. On an exactly linear plant (tests/fixtures/linear2.urdf, whose F and task maps are linear) with no model error,
   a re-solve from the batch's measured distribution is the tail of the one-shot optimum (principle of
   optimality), so the receding controller's Monte-Carlo moments at every stage match the one-shot plan's exact
   linear-model prediction within χ² bounds computed from the sample size (whitened mean, whitened variances and
   the Wishart likelihood-ratio statistic, Bonferroni over stages: tests/test_sim.py). The bounds have power: the
   same controller re-solving from the batch mean alone (``spread = "none"``, the conditional problem) is rejected.
2. Warm and cold re-solves reach the same optimum (the first re-solve sees the same batch: objectives within the
   certified duality gaps), a failed re-solve keeps the plan (a rollout whose every re-solve hits its time limit
   is bit-identical to the one-shot ``hcc-fast`` rollout), and re-linearised problems get consistent mean
   targets (without them the Panda's posture level is infeasible).
3. Registration: ``hccbench list controllers`` shows ``hcc-mpc``; bad settings are one-line usage errors.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy import stats
from test_sim import check_statistics, linear_robot, mc_statistics

from hccbench.controllers.hcc_fast import HCCFast
from hccbench.controllers.hcc_mpc import (
    HCCMPC,
    RecedingPolicy,
    batch_moments,
    consistent_targets,
    give_way,
    nominal_rollout,
    resolve_steps,
    time_summary,
)
from hccbench.errors import UsageError
from hccbench.fmt import num
from hccbench.hcc import build
from hccbench.hcc.perstage.stack import dual_levels, solve_stack
from hccbench.report_sections import receding_rows
from hccbench.scenario import Scenario, build_scenario
from hccbench.sim import rollout
from hccbench.taskfile import load_task_file, resolve_task

FIXTURES = Path(__file__).parent / "fixtures"
SAMPLES = 2000  # runs of the linear-plant comparison (about 3 s per controller)
LINEAR_RECEDING = {"period": 3, "min_horizon": 2}  # re-solves at 3, 6, 9 of N = 12
ALPHA = 1e-3  # family-wise false-alarm probability of the χ² bounds over all stages


# ---------------------------------------------------------------------------------------- pure helpers
def test_resolve_steps_shrink_to_the_terminal_time() -> None:
    assert resolve_steps(30, 5, 2) == (5, 10, 15, 20, 25)
    assert resolve_steps(30, 5, 5) == (5, 10, 15, 20, 25)
    assert resolve_steps(30, 5, 6) == (5, 10, 15, 20)
    assert resolve_steps(12, 5, 2) == (5, 10)
    assert resolve_steps(4, 5, 1) == ()


def test_batch_moments_are_the_unbiased_sample_moments_of_the_finite_runs() -> None:
    rng = np.random.default_rng(3)
    X = rng.standard_normal((50, 4)) @ np.diag([1.0, 2.0, 0.5, 3.0])
    keep = np.ones(50, dtype=bool)
    keep[7] = False
    Xbad = X.copy()
    Xbad[3] = np.nan  # a non-finite run is left out, as is one marked by ``keep``
    mean, cov, used = batch_moments(Xbad, keep)
    ref = np.delete(X, [3, 7], axis=0)
    assert used == 48
    np.testing.assert_allclose(mean, ref.mean(axis=0), rtol=1e-13, atol=1e-15)
    np.testing.assert_allclose(cov, np.cov(ref, rowvar=False), rtol=1e-12, atol=1e-15)
    with pytest.raises(ValueError, match="no finite run"):
        batch_moments(np.full((3, 2), np.inf))


def test_time_summary_percentiles() -> None:
    s = time_summary([float(v) for v in range(1, 101)])
    assert s["p50"] == pytest.approx(50.5) and s["p99"] == pytest.approx(99.01) and s["max"] == 100.0
    assert time_summary([]) == {"p50": None, "p99": None, "max": None}


# ---------------------------------------------------------------------------------------- linear plant
@pytest.fixture(scope="module")
def linear() -> Scenario:
    robot = linear_robot()
    stack = load_task_file(str(FIXTURES / "stacks" / "linear2_mpc.toml"), robot=robot)
    return build_scenario(stack, robot=robot)


def _moments_of_plan(sc: Scenario) -> tuple[np.ndarray, np.ndarray]:
    """The one-shot plan's exact predicted state mean (N+1, 2n) and covariance (N+1, 2n, 2n) on the linear plant."""
    res = solve_stack(build.problem(sc), dual_levels(), hierarchy="state")
    assert res.status == "ok" and res.mean is not None and res.Sigma is not None, res.message
    return sc.X_ref + res.mean, res.Sigma


def _statistics_fail(sc: Scenario, settings: dict[str, object]) -> tuple[list[str], dict[str, object]]:
    """Failed χ² bounds of the receding controller's moments against the one-shot plan's exact prediction.

    Tested: the whitened variances and the Wishart statistic at every stage 1..N; the whitened mean up to the first
    re-solve and, after it, at the terminal joint positions only. A re-solve steers the *measured* batch mean,
    sampling error included (``O(Σ/S)``, which the one-shot plan cannot see), back to the terminal targets, so
    between a re-solve and ``N`` the batch mean (velocities above all) legitimately leaves the one-shot prediction
    by more than the sampling error, and ends on the targets.
    """
    mu, cov = _moments_of_plan(sc)
    pol = HCCMPC(**{**LINEAR_RECEDING, **settings}).prepare(sc)
    assert pol.status == "ok" and pol.policy is not None, pol.message
    bank = sc.bank(11, SAMPLES)
    ro = rollout(sc.sim_plant, pol.policy, sc.initial_states(bank), bank, sc.N)
    assert not ro.diverged.any()
    log = pol.info["details"]["receding"]
    st = mc_statistics(ro.X, mu, cov)  # stages 1..N (stage 0's velocity covariance is singular)
    first = min(r["step"] for r in log["resolves"])
    st["mean"][first:] = 0.0  # stages first+1..N: tested at the end only, below
    nstages = st["mean"].shape[0]
    fails = check_statistics(st, SAMPLES, ro.X.shape[2], ALPHA)
    n = sc.robot.n
    L = np.linalg.cholesky(cov[-1][:n, :n])
    z = np.linalg.solve(L, ro.X[:, -1, :n].mean(axis=0) - mu[-1, :n])
    bound = stats.chi2.ppf(1 - ALPHA / (3 * nstages), n)
    if SAMPLES * z @ z > bound:
        fails.append(f"terminal position mean statistic {SAMPLES * z @ z:.2f} > {bound:.2f}")
    return fails, log


@pytest.mark.parametrize(("period", "steps"), [(3, [3, 6, 9]), (5, [5, 10])])
def test_on_a_linear_plant_receding_hcc_reproduces_the_one_shot_statistics(
    linear: Scenario, period: int, steps: list[int]
) -> None:
    fails, log = _statistics_fail(linear, {"period": period})
    assert [r["step"] for r in log["resolves"]] == steps
    assert all(r["status"] == "ok" for r in log["resolves"]), log["resolves"]
    assert not fails, fails


def test_the_bounds_reject_a_re_solve_that_ignores_the_measured_spread(linear: Scenario) -> None:
    # re-solving from the batch mean alone (Σ_0 = 0) solves the conditional problem: from step 10 with two steps
    # left it loosens the gains and the terminal EE variance grows (measured: promise 1.29 against 0.97)
    fails, log = _statistics_fail(linear, {"period": 5, "spread": "none"})
    assert all(r["status"] == "ok" for r in log["resolves"]), log["resolves"]
    assert fails


def test_the_re_solve_record_has_times_and_the_linear_promise(linear: Scenario) -> None:
    pol = HCCMPC(**LINEAR_RECEDING).prepare(linear)
    assert pol.policy is not None
    bank = linear.bank(0, 50)
    rollout(linear.sim_plant, pol.policy, linear.initial_states(bank), bank, linear.N)
    log = pol.info["details"]["receding"]
    summ = log["summary"]
    assert summ["count"] == 3 and summ["failures"] == 0 and summ["control_period"] == linear.stack.dt
    assert 0 < summ["wall"]["p50"] <= summ["wall"]["p99"] <= summ["wall"]["max"]
    for r in log["resolves"]:
        assert r["horizon"] == linear.N - r["step"] and r["runs"] == 50 and r["cpu"] >= 0
        # each re-solve meets its own (margin-scaled) terminal bounds on the linear model
        assert all(v <= 1.0 + 1e-6 for v in r["pred_promise"].values()), r["pred_promise"]
    info = json.loads(json.dumps(pol.info))  # the record is stored as JSON
    cell = {"robot": "linear2", "task": "linear2_mpc", "horizon": linear.N, "label": "hcc-mpc", "seed": 0, "info": info}
    (row,) = receding_rows([cell, {**cell, "info": {"details": {}}}])  # the report's row; other cells have none
    assert row[3:5] == ["3", "0"] and row[5] == num(summ["wall"]["p50"]) and row[8] == num(summ["cpu"]["p99"])


def test_runs_the_simulator_froze_are_left_out_of_the_moments(linear: Scenario) -> None:
    pol = HCCMPC(**LINEAR_RECEDING).prepare(linear)
    policy = pol.policy
    assert isinstance(policy, RecedingPolicy)
    X = linear.initial_states(linear.bank(0, 4))
    policy.reset(X)
    U = policy.act(0, X)
    Xn, Un = X + 0.01, U.copy()
    Xn[2], Un[2] = X[2], 0.0  # what sim.rollout does to a diverged run: frozen state, zero torque
    Un[1] = 0.0  # zero torque alone (a run that moved) stays
    policy.observe(0, X, Un, Xn)
    assert policy.live is not None and policy.live.tolist() == [True, True, False, True]


# ---------------------------------------------------------------------------------------- DIPC (nonlinear)
@pytest.fixture(scope="module")
def dipc() -> Scenario:
    return build_scenario(resolve_task("dipc_paper").with_overrides(horizon=10))


def _run(sc: Scenario, settings: dict[str, object], samples: int = 100) -> tuple[np.ndarray, dict[str, object]]:
    if settings.get("controller") == "hcc-fast":
        pol = HCCFast().prepare(sc)
    else:
        pol = HCCMPC(period=4, **settings).prepare(sc)
    assert pol.status == "ok" and pol.policy is not None, pol.message
    bank = sc.bank(5, samples)
    ro = rollout(sc.sim_plant, pol.policy, sc.initial_states(bank), bank, sc.N)
    return ro.X, pol.info["details"].get("receding", {})


def test_warm_and_cold_re_solves_reach_the_same_optimum(dipc: Scenario) -> None:
    Xw, warm = _run(dipc, {"warm": True})
    Xc, cold = _run(dipc, {"warm": False})
    rw, rc = warm["resolves"], cold["resolves"]
    assert [r["step"] for r in rw] == [r["step"] for r in rc] == [4]  # min_horizon 5 of N = 10
    assert all(r["status"] == "ok" for r in rw + rc), (rw, rc)
    # the first re-solve sees the same batch (the same plan ran before it): the same problem, so the objectives
    # agree within the sum of the two certified relative duality gaps
    for ow, oc, gw, gc in zip(rw[0]["objectives"], rc[0]["objectives"], rw[0]["dual_gaps"], rc[0]["dual_gaps"],
                              strict=True):  # fmt: skip
        assert abs(ow - oc) <= (gw + gc) * abs(oc) + 1e-9 * abs(oc), (ow, oc, gw, gc)
    assert sum(r["evaluations"] for r in rw) < sum(r["evaluations"] for r in rc)


def test_a_failed_re_solve_keeps_the_plan(dipc: Scenario) -> None:
    X_fast, _ = _run(dipc, {"controller": "hcc-fast"})
    X_mpc, log = _run(dipc, {"resolve_time_limit": 1e-9})
    assert [r["status"] for r in log["resolves"]] == ["time_limit"]
    assert log["summary"]["failures"] == 1
    np.testing.assert_array_equal(X_mpc, X_fast)  # nothing but the one-shot plan ran


def test_re_linearised_targets_are_made_consistent_lower_levels_give_way() -> None:
    sc = build_scenario(resolve_task("panda_reach").with_overrides(horizon=10))
    first = solve_stack(build.problem(sc), dual_levels(), hierarchy="state")
    assert first.status == "ok" and first.loop is not None
    j = 5
    x0 = sc.X_ref[j] + np.concatenate([np.full(sc.robot.n, 0.02), np.zeros(sc.robot.n)])  # a measured mean
    K, v = first.loop.H, first.loop.v
    X, U = nominal_rollout(sc.plant, x0, sc.X_ref[j:], sc.U_ref[j:], K[j:], v[j:])
    for t in range(U.shape[0]):  # a trajectory of the discrete map
        np.testing.assert_allclose(X[t + 1], sc.plant.step(X[t], U[t]), rtol=0, atol=1e-12)
    raw = build.problem(sc, X=X, U=U, x0=x0, x0_cov=1e-4 * np.eye(2 * sc.robot.n))
    res_raw = solve_stack(raw, dual_levels(), hierarchy="state")
    assert res_raw.status == "infeasible" and "posture" in res_raw.message  # 3 + 2 + 7 target rows, 7 joints
    fixed = consistent_targets(raw)
    res = solve_stack(fixed, dual_levels(), hierarchy="state")
    assert res.status == "ok", res.message
    for a, b in zip(raw.levels[:2], fixed.levels[:2], strict=True):  # EE and tool: consistent, kept
        np.testing.assert_allclose(b.target, a.target, rtol=0, atol=1e-9 * (1 + np.abs(a.target).max()))
    assert np.abs(fixed.levels[2].target - raw.levels[2].target).max() > 1e-6  # the posture level gives way


def test_an_unreachable_lower_mean_target_gives_way() -> None:
    # Z1: EE (3) + tool (2) leave one null-space direction of 6 joints; with 5 steps left the posture level's input
    # reaches at most 5 terminal directions, so its 6 mean rows cannot all be met: it keeps its bounds, moves its
    # target to where the higher levels' plan takes it, and the higher levels are kept as solved
    sc = build_scenario(resolve_task("z1_reach").with_overrides(horizon=10))
    j, n = 5, sc.robot.n
    x0 = sc.X_ref[j] + np.concatenate([np.full(n, 0.01), np.zeros(n)])
    problem = consistent_targets(build.problem(sc, X=sc.X_ref[j:], U=sc.U_ref[j:], x0=x0, x0_cov=1e-4 * np.eye(2 * n)))
    res = solve_stack(problem, dual_levels(), hierarchy="state")
    assert res.status == "infeasible" and len(res.tasks) == 3 and res.tasks[2].info["mean_status"] == "infeasible"
    moved = give_way(problem, 2, res)
    given = {k: (res.tasks[k].K, res.tasks[k].v) for k in range(2)}
    again = solve_stack(moved, dual_levels(), hierarchy="state", given=given)
    assert again.status == "ok", again.message
    for a, b in zip(problem.levels[:2], moved.levels[:2], strict=True):
        assert np.array_equal(a.target, b.target)
    # the posture level's own mean input is zero: its terminal mean is the higher levels' (to the KKT round-off)
    assert again.mean is not None and res.tasks[1].mean is not None and res.tasks[1].sys is not None
    m_hi = res.tasks[1].sys.dx_mean(res.tasks[1].mean)[-1]
    assert np.abs(again.mean[-1] - m_hi).max() <= 1e-9 * max(1.0, float(np.abs(m_hi).max()))


def test_a_re_solve_that_gives_way_runs_on_to_the_end() -> None:
    # Z1 at N = 10, one re-solve at step 5: with 5 steps left the posture level gives way in mean (above)
    sc = build_scenario(resolve_task("z1_reach").with_overrides(horizon=10))
    pol = HCCMPC(period=5).prepare(sc)
    policy = pol.policy
    assert isinstance(policy, RecedingPolicy)
    bank = sc.bank(0, 40)
    ro = rollout(sc.sim_plant, policy, sc.initial_states(bank), bank, sc.N)
    (r,) = pol.info["details"]["receding"]["resolves"]
    assert r["status"] == "ok" and r["gave_way"] == ["posture"], r
    assert policy.plan.start == 5 and policy.plan.policy.K.shape[0] == 5  # the new plan covers steps 5..9
    assert np.all(np.isfinite(ro.X)) and not ro.diverged.any()


# ---------------------------------------------------------------------------------------- registration
def test_hcc_mpc_is_listed() -> None:
    res = subprocess.run(
        [sys.executable, "-m", "hccbench.cli", "list", "controllers", "--json"], capture_output=True, text=True
    )
    assert res.returncode == 0, res.stderr
    rows = {r["name"]: r for r in json.loads(res.stdout)}
    assert rows["hcc-mpc"]["usable"] is True


@pytest.mark.parametrize(
    ("settings", "match"),
    [({"period": 0}, "period"), ({"spread": "sample"}, "spread"), ({"hierarchy": "noise"}, "hierarchy")],
)
def test_bad_settings_are_one_line_usage_errors(settings: dict[str, object], match: str) -> None:
    with pytest.raises(UsageError, match=match) as exc:
        HCCMPC(**settings)
    assert "\n" not in str(exc.value)
