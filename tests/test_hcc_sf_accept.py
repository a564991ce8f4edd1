"""What ``hcc-sf`` accepts (issue 14 item 6): only points that meet every bound the level imposed, its own margined
bounds included, and whose exact cost is within ``max_gap`` of a Riccati-dual lower bound (docs/method.md §11).

Each test builds the point it judges from a real solve: the optimum of the same level with other margins (so it
meets the real bounds but breaks ``0.95 · bound``, or is feasible but needlessly costly), and compares the stated
gap with the optimum that ``hcc-fast`` certifies independently on the same level.
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np
import pytest

from hccbench.conic import make_solver
from hccbench.controllers.hcc_sf import HCCStateFeedback
from hccbench.errors import UsageError
from hccbench.hcc import build
from hccbench.hcc.perstage import dual_solve, sdp
from hccbench.hcc.perstage.certify import AIM, SUBOPTIMAL, certify, level_dual
from hccbench.hcc.perstage.mean import fixed_means
from hccbench.hcc.perstage.options import SDPOptions
from hccbench.hcc.perstage.results import level_report
from hccbench.hcc.perstage.stack import sdp_levels, solve_stack
from hccbench.hcc.perstage.system import first_system
from hccbench.hcc.report import SolveReport
from hccbench.scenario import build_scenario
from hccbench.sdp_diagnostics import level_diagnostics
from hccbench.taskfile import resolve_task

OPTS = SDPOptions()
# hcc-fast's point meets the bounds to feas_tol = 1e-9 (DualOptions, relative in bound units): weak duality puts
# every lower bound below its cost up to about 1e-9 x Σ tr Λ / J (Σ tr Λ / J ≤ 19.3 measured on the DIPC variant
# below): 1e-6 leaves more than a decade of room
FEAS_SLACK = 1e-6
# certify's "converged" stop takes the LQR loop at Λ as feasible at 1e-6: L is then within AIM·max_gap of J* up to
# 1e-6 x Σ tr Λ / J ≈ 2e-5 (same measurement)
CONVERGED_SLACK = 5e-5


@pytest.fixture(scope="module")
def dipc10():
    sc = build_scenario(resolve_task("dipc_paper").with_overrides(horizon=10, hcc={"hierarchy": "state"}))
    return build.problem(sc)


def judge_foreign(problem, solved_with, i=0):
    """Level ``i`` of ``problem`` judged at the SDP optimum of the same level of ``solved_with`` (other margins)."""
    sys = first_system(problem)
    means = fixed_means(solved_with, i, sys)
    solver = make_solver("clarabel")
    t0 = time.perf_counter()
    sdp_, res, sol, info = sdp._solve_backed_off(solved_with, i, sys, solver, OPTS, means, None)
    assert sol is not None
    own = sdp._judge(solved_with, i, sys, OPTS, means, sdp_, res, sol, dict(info), t0)
    other = sdp._judge(problem, i, sys, OPTS, fixed_means(problem, i, sys), sdp_, res, sol, dict(info), t0)
    return own, other


def test_a_point_breaking_its_own_margined_bound_is_not_accepted(dipc10):
    """The optimum at margins 1 meets the real bounds, so the old check (real bounds only) accepted it as a
    solution of the 0.95-margined level; it breaks ``0.95 c`` by about 1/0.95 − 1 = 5 %."""
    loose = dataclasses.replace(dipc10, terminal_factor=1.0, chance_factor=1.0)
    own, other = judge_foreign(dipc10, loose)
    assert own.status == "ok", own.message
    real = other.info["constraints_exact"]["ee"]
    assert real["ok"] and max(real["terminal_ratio"], real["chance_ratio"]) <= 1.0 + OPTS.accept_tol
    imposed = other.info["constraints_imposed"]["ee"]
    assert imposed["chance_factor"] == dipc10.chance_factor
    assert not imposed["ok"]
    assert imposed["chance_ratio"] == pytest.approx(1.0 / dipc10.chance_factor, rel=1e-3)  # active at c
    assert other.status == "inaccurate" and not other.info["accepted"]
    rep = level_report(other, 0)
    assert rep.objective is None and "violate" in rep.message


def test_a_feasible_point_far_from_the_optimum_is_suboptimal(dipc10):
    """The optimum at margins 0.85 meets every 0.95-margined bound but costs more than the 0.95 optimum: reported
    ``suboptimal`` with no cost, its stated gap at least the gap to hcc-fast's certified optimum."""
    tight = dataclasses.replace(dipc10, terminal_factor=0.85, chance_factor=0.85)
    _, other = judge_foreign(dipc10, tight)
    assert other.info["constraints_met"]
    sys = first_system(dipc10)
    fast = dual_solve.solve_task(dipc10, 0, sys)
    assert fast.status == "ok", fast.message
    J, Jfast = other.info["exact_cost"], fast.info["exact_cost"]
    assert (J - Jfast) / J > OPTS.max_gap  # the construction is far from the optimum
    assert other.status == SUBOPTIMAL and not other.info["accepted"]
    assert other.info["gap"] >= (J - Jfast) / J - FEAS_SLACK  # the stated gap bounds the distance to an optimum
    assert other.info["dual_bound"] <= Jfast * (1 + FEAS_SLACK)  # a lower bound of the optimum
    rep = level_report(other, 0)
    assert rep.objective is None and rep.certificates["gap"] == other.info["gap"]
    (diag,) = level_diagnostics(SolveReport("hcc-sf", rep.status, rep.message, "state", levels=[rep]).to_json())
    assert diag.objective is None and diag.dual_gap == pytest.approx(other.info["gap"])


def lqr_value(A, B, Q, R, Sigma0, D):
    """Finite-horizon stochastic LQR value (backward Riccati), written here independently of hccbench."""
    N = A.shape[0]
    P, J = Q[N], 0.0
    for t in reversed(range(N)):
        J += np.trace(P @ D)
        S = R[t] + B[t].T @ P @ B[t]
        P = Q[t] + A[t].T @ P @ A[t] - A[t].T @ P @ B[t] @ np.linalg.solve(S, B[t].T @ P @ A[t])
    return J + np.trace(P @ Sigma0)


def test_certificate_closed_form_on_an_unconstrained_level():
    """Chance off and Σ^d huge: the level's optimum is the LQR value J*, so L ≤ J* and the gap of a point of cost
    J*(1 + δ) lies in [δ/(1+δ), δ/(1+δ) + aim · max_gap]; at J* itself it is certified."""
    stack = resolve_task("dipc_paper")
    t1 = dataclasses.replace(stack.tasks[0], sigma_d=1e3 * np.eye(2))
    stack = stack.with_overrides(horizon=10, tasks=(t1,), damping=(1e-4,), hcc={"chance": "off", "hierarchy": "state"})
    problem = build.problem(build_scenario(stack))
    model, lv = problem.model, problem.levels[0]
    Q = np.einsum("tda,de,teb->tab", lv.G, lv.Rx, lv.G)
    Jstar = lqr_value(model.A, model.B, Q, [lv.Ru] * model.N, model.Sigma0, model.D)
    sys = first_system(problem)
    means = fixed_means(problem, 0, sys)
    max_gap, aim = 1e-3, 0.1
    at = certify(level_dual(problem, 0, sys, means), Jstar, 0.0, max_gap, aim=aim)
    assert at.stop == "certified" and at.gap <= aim * max_gap
    assert at.dual_bound <= Jstar * (1 + 1e-9)
    delta = 0.02
    off = certify(level_dual(problem, 0, sys, means), Jstar * (1 + delta), 0.0, max_gap, aim=aim)
    assert off.dual_bound <= Jstar * (1 + 1e-9)
    assert delta / (1 + delta) - 1e-9 <= off.gap <= delta / (1 + delta) + aim * max_gap
    assert off.stop == "converged"  # the LQR loop at Λ → 0 is feasible and closes the bracket [L, J_Λ]


def dipc_variant(N):
    """The issue's DIPC variant: EE goal [4.0, 0.5], cart goal 5.0 (both reachable), state hierarchy."""
    ts = resolve_task("dipc_paper")
    tasks = (
        dataclasses.replace(ts.tasks[0], goal=np.array([4.0, 0.5])),
        dataclasses.replace(ts.tasks[1], goal=np.array([5.0])),
    )
    return build.problem(build_scenario(ts.with_overrides(horizon=N, tasks=tasks, hcc={"hierarchy": "state"})))


@pytest.mark.parametrize("N", [20])
def test_dipc_variant_task2_is_within_its_gap_of_the_dual_optimum_or_not_ok(N):
    """hcc-sf on the variant (at N = 20 Clarabel's task-2 point, accepted before, was 6.4 % above the optimum):
    every level is ok within max_gap of hcc-fast's certified optimum of the same level (same fixed higher
    levels), or not ok; the stated gap and lower bound agree with that independent optimum."""
    problem = dipc_variant(N)
    res = solve_stack(problem, sdp_levels(make_solver("clarabel"), OPTS))
    for i, r in enumerate(res.tasks):
        if "gap" not in r.info:  # no feasible point: nothing was certified, and it is not ok
            assert r.status != "ok"
            continue
        fast = dual_solve.solve_task(problem, i, r.sys)  # the same level, same fixed higher levels
        assert fast.status == "ok", fast.message
        J, Jfast, gfast = r.info["exact_cost"], fast.info["exact_cost"], fast.info["dual_value"]
        # g_fast ≤ J* ≤ J_fast (hcc-fast's bracket) and L ≤ J* ≤ J: the stated gap bounds J's distance to J_fast,
        # and, once certified or converged, is within AIM·max_gap of J's distance to the optimum
        assert r.info["dual_bound"] <= Jfast + FEAS_SLACK * abs(Jfast)
        assert r.info["gap"] >= (J - Jfast) / abs(J) - FEAS_SLACK
        if r.info["gap_stop"] in ("certified", "converged"):
            assert r.info["gap"] <= (J - gfast) / abs(J) + AIM * OPTS.max_gap + CONVERGED_SLACK
        if r.status == "ok":
            assert (J - Jfast) / abs(J) <= OPTS.max_gap
        else:
            assert r.status in (SUBOPTIMAL, "inaccurate")
            assert level_report(r, i).objective is None


def test_ur5_reach_n10_no_level_ok_with_broken_bounds():
    """ur5_reach at N = 10 (level-3 gains once broke a bound 9x and were reported with a cost): every level
    reported ok meets every imposed bound and its gap; a level that is not ok shows no cost."""
    sc = build_scenario(resolve_task("ur5_reach").with_overrides(horizon=10))
    pol = HCCStateFeedback().prepare(sc)
    rep = pol.report
    assert rep.levels
    for lv in rep.levels:
        if lv.status == "ok":
            assert lv.checks["max_violation"] <= OPTS.accept_tol
            assert all(d["ok"] for d in lv.checks["constraints_imposed"].values())
            assert all(d["ok"] for d in lv.checks["constraints_exact"].values())
            assert lv.certificates["gap"] <= lv.certificates["max_gap"]
            assert lv.objective is not None
        else:
            assert lv.objective is None
    for diag in level_diagnostics(rep.to_json()):
        assert (diag.objective is not None) == (diag.status == "ok")


def test_max_gap_setting_is_validated_and_reaches_the_level_solver():
    """A bad max_gap is a one-line UsageError naming it; a given one is what the levels are judged with."""
    with pytest.raises(UsageError, match="max_gap.*-1"):
        HCCStateFeedback(max_gap=-1)
    ctrl = HCCStateFeedback(max_gap=0.5)
    assert ctrl.config.sdp_options().max_gap == 0.5
    assert SDPOptions().max_gap == HCCStateFeedback().config.max_gap == 1e-3
