"""What a receding-horizon controller (issue 13 item 3) needs of the problem layer: a problem built from the rest of a
trajectory and a measured state (:func:`hccbench.hcc.build.problem` with ``X``, ``U``, ``x0``), solvable by every
formulation."""

from __future__ import annotations

import numpy as np
import pytest

from hccbench.conic import make_solver
from hccbench.hcc import build
from hccbench.hcc.history.lifting import build_model
from hccbench.hcc.history.stack import solve_stack as history_stack
from hccbench.hcc.perstage import dual_solve
from hccbench.hcc.perstage.dual import shift_multipliers
from hccbench.hcc.perstage.stack import dual_levels, sdp_levels, solve_stack
from hccbench.scenario import build_scenario
from hccbench.taskfile import resolve_task

N, K = 10, 3


@pytest.fixture(scope="module")
def scenario():  # type: ignore[no-untyped-def]
    stack = resolve_task("dipc_paper").with_overrides(horizon=N, hcc={"chance": "lmax", "hierarchy": "state"})
    return build_scenario(stack)


def test_the_default_problem_is_the_full_reference(scenario) -> None:  # type: ignore[no-untyped-def]
    a = build.problem(scenario)
    b = build.problem(scenario, X=scenario.X_ref, U=scenario.U_ref)
    for la, lb in zip(a.levels, b.levels, strict=True):
        assert np.array_equal(la.target, lb.target)
        assert np.array_equal(la.G, lb.G)
    assert np.array_equal(a.model.mu0, b.model.mu0) and np.array_equal(a.model.S0, b.model.S0)


def test_a_shrinking_horizon_problem_from_a_measured_state(scenario) -> None:  # type: ignore[no-untyped-def]
    full = build.problem(scenario)
    dev = np.zeros(scenario.X_ref.shape[1])
    dev[0] = 0.01
    x0 = scenario.X_ref[K] + dev
    p = build.problem(scenario, X=scenario.X_ref[K:], U=scenario.U_ref[K:], x0=x0)
    assert p.N == N - K
    assert np.allclose(p.model.mu0, dev, rtol=0, atol=1e-15) and p.model.S0.shape[1] == 0
    for lv, lf in zip(p.levels, full.levels, strict=True):
        assert lv.chance.stages == tuple(range(1, N - K))  # the remaining stages 1..N−k−1
        assert lv.chance.eps == lf.chance.eps  # the same radii
        assert np.array_equal(lv.target, lf.target)  # the same terminal targets
        assert np.array_equal(lv.G, lf.G[K:])  # the same output maps along the same trajectory
    solver = make_solver("clarabel")
    for levels in (dual_levels(), sdp_levels(solver)):
        res = solve_stack(p, levels, hierarchy="state")
        assert res.status == "ok", res.message
        assert res.mean is not None and res.Sigma is not None
        assert np.allclose(res.Sigma[0], 0.0) and res.mean.shape == (N - K + 1, p.model.nx)
    hist = history_stack(build_model(p), solver)
    assert hist.ok, hist.message


def _warm_levels(problem, cold, warm):  # type: ignore[no-untyped-def]
    """Every level re-solved warm on the cold run's own system (the same problem: a lower level's problem depends
    on the higher level's gains, which are not unique)."""
    return [
        dual_solve.solve_task(problem, i, t.sys, warm=w) for i, (t, w) in enumerate(zip(cold.tasks, warm, strict=True))
    ]


def _same_optimum(cold, warm) -> None:  # type: ignore[no-untyped-def]
    for c, w in zip(cold, warm, strict=True):
        assert w.status == "ok", w.message
        # both within their certified duality gaps of the level's optimum
        tol = (c.info["dual"]["dual_gap"] + w.info["dual"]["dual_gap"]) * abs(c.info["objective"])
        assert abs(w.info["objective"] - c.info["objective"]) <= tol + 1e-9 * abs(c.info["objective"])


def test_a_warm_started_dual_reaches_the_cold_optimum(scenario) -> None:  # type: ignore[no-untyped-def]
    p = build.problem(scenario)
    cold = solve_stack(p, dual_levels(), hierarchy="state")
    assert cold.status == "ok", cold.message
    assert all(t.multipliers for t in cold.tasks)
    warm = _warm_levels(p, cold, [t.multipliers for t in cold.tasks])
    _same_optimum(cold.tasks, warm)
    evals = [
        (int(c.info["dual"]["evaluations"]), int(w.info["dual"]["evaluations"]))
        for c, w in zip(cold.tasks, warm, strict=True)
    ]
    assert all(w < c for c, w in evals), evals
    # a re-solve K steps later from the planned mean, warm-started from the shifted multipliers
    assert cold.mean is not None
    pk = build.problem(scenario, X=scenario.X_ref[K:], U=scenario.U_ref[K:], x0=scenario.X_ref[K] + cold.mean[K])
    shifted = [shift_multipliers(t.multipliers, K) for t in cold.tasks]
    assert shifted[0] and all(int(lab.split(":")[-1]) >= 1 for m in shifted for lab in m if lab.startswith("chance"))
    cold_k = solve_stack(pk, dual_levels(), hierarchy="state")
    assert cold_k.status == "ok", cold_k.message
    _same_optimum(cold_k.tasks, _warm_levels(pk, cold_k, shifted))
