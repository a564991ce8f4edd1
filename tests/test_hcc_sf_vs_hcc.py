"""hcc-sf (per-stage covariance, state feedback, docs/method.md §11) against hcc (history feedback, §3).

On the linear model the optimal causal history policy of a single task is Markov, so task 1 of both
formulations must have the same optimal cost and the same predicted covariances. Task 2 depends on *which*
optimal task-1 gains are fixed (they are not unique in directions task 1 does not see), so the task-2
comparison fixes task 1 to the same state-feedback gains in both formulations ("state" hierarchy, the
history SDP given ``fixed_gains``).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hccbench_solvers.clarabel_ import ACCURACY
from test_hcc_sf import ur5_stack
from test_riccati_dual import bound_price, sf_cost_rtol

from hccbench.conic import make_solver
from hccbench.hcc import build
from hccbench.hcc.history.lifting import build_model
from hccbench.hcc.history.stack import HistoryOptions
from hccbench.hcc.history.stack import solve_stack as history_stack
from hccbench.hcc.perstage.options import SDPOptions
from hccbench.hcc.perstage.stack import dual_levels, sdp_levels, solve_stack
from hccbench.scenario import build_scenario
from hccbench.taskfile import resolve_task

# Agreement of a covariance predicted by the two formulations, relative to its bound. hcc-sf accepts a point
# whose exactly propagated covariance meets every bound to its accept_tol (SDPOptions: 1e-4 relative; the
# recovered gains amplify the SDP's residuals); hcc's accepted LMIs hold to ≈ 2 x verify_tol = 2e-6 (see
# tests/test_hcc_crosscheck.py). In a direction that no active bound pins, the covariance is set by optimality
# alone: a point at relative duality gap δ (Clarabel's default tol_gap_rel = 1e-8) is within √δ of the optimum
# (quadratic growth of the cost, J − J* ≥ ‖Δ‖²) and the covariance, quadratic in the factor, within 2√δ = 2e-4.
# Sum: 3e-4 of Σ^d; a 1 % change of a 2.8e-4 entry (ur5, Σ^d = 4e-4 I) is 9x outside.
COV_RTOL = (
    SDPOptions().accept_tol
    + 2.0 * make_solver("clarabel").verify_tol["default"]
    + 2.0 * ACCURACY["default"]["tol_gap_rel"] ** 0.5
)


def _scenarios():
    yield "dipc", build_scenario(resolve_task("dipc_paper").with_overrides(horizon=10, hcc={"hierarchy": "state"}))
    stack, robot = ur5_stack(horizon=6)
    yield "ur5", build_scenario(stack.with_overrides(hcc={**stack.hcc, "hierarchy": "state"}), robot)


@pytest.fixture(scope="module", params=["dipc", "ur5"])
def both(request):
    sc = dict(_scenarios())[request.param]
    problem = build.problem(sc)
    res = solve_stack(problem, sdp_levels(make_solver("clarabel")))
    assert res.status == "ok", res.message
    # the history formulation on the task-1 stack alone (its closed loop after task 1)
    st1 = sc.stack.with_overrides(tasks=sc.stack.tasks[:1], damping=sc.stack.damping[:1])
    sc1 = dataclasses.replace(sc, stack=st1)
    state = HistoryOptions(hierarchy="state")
    h1 = history_stack(build_model(build.problem(sc1)), make_solver("clarabel"), options=state)
    assert h1.status == "ok", h1.message
    # task 2 of the history formulation with task 1 fixed to hcc-sf's state-feedback gains
    K1 = res.tasks[0].loop.H
    h2 = history_stack(build_model(problem), make_solver("clarabel"), options=state, fixed_gains=[None, K1])
    assert h2.status == "ok", h2.message
    return request.param, sc, problem, res, h1, h2


def test_task1_same_optimal_cost(both):
    _, _, problem, res, h1, h2 = both
    J_sf = res.tasks[0].info["exact_cost"]
    # hcc-sf's cost to its accept_tol x the bounds' price (tests/test_riccati_dual.py sf_cost_rtol, from the dual
    # of the same task-1 problem); hcc's accepted point meets its bounds to 2 verify_tol, worth 2 verify_tol x price
    fast = solve_stack(problem, dual_levels())
    price = bound_price(fast.tasks[0].info) / abs(fast.tasks[0].info["exact_cost"])
    rtol = sf_cost_rtol(fast.tasks[0].info) + 2.0 * make_solver("clarabel").verify_tol["default"] * price
    assert J_sf == pytest.approx(h1.tasks[0].objective, rel=rtol)
    assert J_sf == pytest.approx(h2.tasks[0].objective, rel=rtol)  # task 1 does not depend on task 2


def test_task1_same_predicted_covariances(both):
    _, sc, problem, res, h1, _ = both
    N, tasks = problem.N, problem.levels
    r1 = res.tasks[0]
    S_sf = np.einsum("tdx,txy,tey->tde", tasks[0].G, r1.sys.dx_cov(r1.Sigma), tasks[0].G)
    S_h = h1.task_cov(0)
    n1 = tasks[0].n_pos
    # the constrained terminal position block, relative to Σ^d (COV_RTOL; measured on ur5, AMD EPYC, Haswell
    # kernel: 2.9e-5, in the direction the bound leaves free)
    np.testing.assert_allclose(S_sf[N, :n1, :n1], S_h[N, :n1, :n1], atol=COV_RTOL * np.abs(tasks[0].sigma_d).max())
    # the whole task-state covariance at every stage, relative to its size (COV_RTOL rounded up)
    for t in range(1, N + 1):
        np.testing.assert_allclose(S_sf[t], S_h[t], atol=5e-4 * np.abs(S_sf[t]).max())
    del sc


def test_task2_same_optimum_with_the_same_task1_gains(both):
    name, _, problem, res, _, h2 = both
    J_sf = res.tasks[1].info["exact_cost"]
    assert J_sf == pytest.approx(h2.tasks[1].objective, rel=1e-4), name
    N, tasks = problem.N, problem.levels
    n2 = tasks[1].n_pos
    S_sf = tasks[1].G[N, :n2] @ res.Sigma[N] @ tasks[1].G[N, :n2].T
    S_h = h2.task_cov(1)[N][:n2, :n2]
    np.testing.assert_allclose(S_sf, S_h, atol=COV_RTOL * np.abs(tasks[1].sigma_d).max())


@pytest.mark.parametrize("chance", ["lmax", "off"])
def test_noise_hierarchy_task2_matches_the_history_formulation(chance):
    """The augmented per-stage SDP of the noise hierarchy equals hcc's noise-hierarchy task 2.

    hcc without pre-stabilisation (its pre-stabiliser would keep reacting to the real state, a third
    definition); task 1 fixed in hcc-sf to hcc's task-1 policy in Markov form (exact at a single-task optimum).
    """
    stack = resolve_task("dipc_paper").with_overrides(horizon=10, hcc={"chance": chance, "prestabilize": False})
    sc = build_scenario(stack)
    noise = HistoryOptions(hierarchy="noise")
    h = history_stack(build_model(build.problem(sc), prestabilize=False), make_solver("clarabel"), options=noise)
    assert h.status == "ok", h.message
    st1 = stack.with_overrides(tasks=stack.tasks[:1], damping=stack.damping[:1])
    sc1 = dataclasses.replace(sc, stack=st1)
    h1 = history_stack(build_model(build.problem(sc1), prestabilize=False), make_solver("clarabel"), options=noise)
    K, k = h1.markov_gains()
    problem = build.problem(sc)
    given = {0: (list(K), list(k))}
    res = solve_stack(problem, sdp_levels(make_solver("clarabel")), hierarchy="noise", given=given)
    assert res.status == "ok", res.message
    assert res.tasks[0].info["exact_cost"] == pytest.approx(h.tasks[0].objective, rel=1e-6)
    assert res.tasks[1].info["exact_cost"] == pytest.approx(h.tasks[1].objective, rel=5e-4)
    N = problem.N
    for i, tk in enumerate(problem.levels):
        S_sf = tk.G[N, : tk.n_pos] @ res.Sigma[N] @ tk.G[N, : tk.n_pos].T
        S_h = h.task_cov(i)[N][: tk.n_pos, : tk.n_pos]
        np.testing.assert_allclose(S_sf, S_h, atol=2e-3 * np.abs(tk.sigma_d).max())
