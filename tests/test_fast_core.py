"""The faster hcc-fast core (issue 13 item 1): compiled sweep, analytic linearisation, warm starts, same optimum.

Each check compares two independent computations:
* the numba-compiled LQR sweep (hccbench/hcc/sweep.py) equals the plain numpy reference
  (:func:`hccbench.hcc.riccati.lqr_sweep`) to 1e-12 relative on random systems that exercise every branch
  (stage-varying and vanishing inputs, cross terms, constant and per-stage noise) and on a real dual evaluation;
* a warm-started solve (multipliers of an earlier solve, shifted for a receding horizon) reaches the cold solve's
  optimum within the two solves' certified duality gaps;
* the costs of today's hcc-fast on the four built-in reach stacks equal those measured before the faster core
  (tests/fixtures/hcc_fast_costs.json, main 2e0bd33) within the dual method's stated accuracy (``gap_tol`` = 1e-6)
  plus both certified gaps.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from hccbench import registry
from hccbench.hcc import build, sweep
from hccbench.hcc.perstage import dual as rd
from hccbench.hcc.perstage import dual_solve as ds
from hccbench.hcc.perstage.assembly import cost_mats
from hccbench.hcc.perstage.dual_solve import DualOptions
from hccbench.hcc.perstage.stack import dual_levels, solve_stack
from hccbench.hcc.perstage.system import first_system, next_system
from hccbench.hcc.report import SolveReport
from hccbench.hcc.riccati import lqr_sweep
from hccbench.scenario import build_scenario
from hccbench.taskfile import resolve_task

REFERENCE = json.loads((Path(__file__).parent / "fixtures" / "hcc_fast_costs.json").read_text())
SWEEP_RTOL = 1e-12  # the issue's: same arithmetic, another order of operations (round-off ~1e-15 per stage)
needs_numba = pytest.mark.skipif(not sweep.available(), reason="numba not importable or HCCBENCH_SWEEP=numpy")


def rel(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.abs(np.asarray(a) - np.asarray(b)).max() / max(np.abs(np.asarray(b)).max(), 1e-300))


def random_case(rng: np.random.Generator, widths: list[int], na: int, cross: bool, per_stage_D: bool):
    N = len(widths)
    A = np.stack([np.eye(na) + 0.3 * rng.standard_normal((na, na)) for _ in range(N)])
    B = [rng.standard_normal((na, p)) for p in widths]
    Gq = rng.standard_normal((N + 1, 3, na))
    Q = np.einsum("tka,tkb->tab", Gq, Gq) + 0.1 * np.eye(na)
    R = [np.eye(p) * (0.5 + t) for t, p in enumerate(widths)]
    Nx = [0.05 * rng.standard_normal((na, p)) if cross and p else None for p in widths] if cross else None
    S0 = rng.standard_normal((na, 2))
    C = 0.3 * rng.standard_normal((N, na, 2)) if per_stage_D else 0.3 * rng.standard_normal((na, 2))
    D = np.einsum("tiw,tjw->tij", C, C) if per_stage_D else C @ C.T
    return A, B, Q, R, Nx, S0 @ S0.T, D


@needs_numba
@pytest.mark.parametrize(
    "widths,cross,per_stage_D",
    [([2] * 8, False, False), ([3, 1, 0, 2, 3, 3], True, False), ([1] * 5, True, True), ([4, 4, 0, 4], False, True)],
    ids=["constant-p", "varying-p-cross", "cross-per-stage-noise", "vanishing-input"],
)
def test_compiled_sweep_equals_numpy_reference(widths, cross, per_stage_D):
    rng = np.random.default_rng(sum(widths) + 7 * cross + 3 * per_stage_D)
    A, B, Q, R, Nx, S0, D = random_case(rng, widths, 5, cross, per_stage_D)
    V, K, S = lqr_sweep(A, B, Q, R, S0, D, None, Nx)
    Bs, Rs, Ns, w = sweep.pack(B, R, Nx, 5)
    out = sweep.lqr_sweep_packed(A, Bs, Q, Rs, Ns, S0, D, w)
    assert out is not None
    Vc, Kc, Sc = out
    assert abs(Vc - V) <= SWEEP_RTOL * abs(V)
    for t in range(len(widths)):
        assert Kc[t].shape == K[t].shape
        if K[t].size:
            assert rel(Kc[t], K[t]) <= SWEEP_RTOL, t
    assert rel(Sc, S) <= SWEEP_RTOL


@needs_numba
def test_compiled_sweep_reports_a_singular_input_weight():
    """``R + BᵀPB`` not positive definite: the kernel says so (the caller then uses the numpy reference)."""
    rng = np.random.default_rng(0)
    A, B, Q, R, _, S0, D = random_case(rng, [2, 2], 3, False, False)
    R = [-10.0 * np.eye(2)] * 2
    Bs, Rs, Ns, w = sweep.pack(B, R, None, 3)
    assert sweep.lqr_sweep_packed(A, Bs, Q, Rs, Ns, S0, D, w) is None


@pytest.fixture(scope="module")
def dipc10():
    sc = build_scenario(resolve_task("dipc_paper").with_overrides(horizon=10, hcc={"hierarchy": "state"}))
    return sc, build.problem(sc)


@needs_numba
def test_compiled_dual_evaluation_equals_numpy(dipc10):
    """One dual evaluation of level 1 of the DIPC (its Q̃ at nonzero multipliers) by both sweeps."""
    _, problem = dipc10
    sys = first_system(problem)
    Q, R = cost_mats(problem, sys, 0)
    prob = rd.DualProblem(sys, Q, R, rd.task_bounds(problem, 0, sys))
    assert prob.compiled
    x = prob.initial(0.3)
    V, tr, K, S, _ = prob.evaluate_x(x)
    prob.compiled = False
    V2, tr2, K2, S2, _ = prob.evaluate_x(x)
    assert abs(V - V2) <= SWEEP_RTOL * abs(V2) and tr == tr2
    assert max(rel(a, b) for a, b in zip(K, K2, strict=True)) <= SWEEP_RTOL
    assert rel(S, S2) <= SWEEP_RTOL


@needs_numba
def test_compiled_dual_function_equals_numpy(dipc10):
    """The fully compiled ``f`` and gradient (bound groups and sweep) against the numpy path, on level 2 of the
    DIPC (three groups: the preserved level-1 bounds and its own) at random factors."""
    _, problem = dipc10
    res = solve_stack(problem, dual_levels(), ntasks=1)
    sys = next_system(problem, 1, res.tasks[0].loop, "state")
    Q, R = cost_mats(problem, sys, 1)
    prob = rd.DualProblem(sys, Q, R, rd.task_bounds(problem, 1, sys))
    assert prob.compiled and prob.all_psd and len(prob.groups) >= 2
    rng = np.random.default_rng(3)
    prob.backoff = 1e-3
    for _ in range(3):
        x = prob.initial(0.1) + 0.05 * rng.standard_normal(prob.nx)
        f, g = prob.fun(x)
        J, tr, vals = prob.last_J, prob.last_tr, prob.last_vals
        prob.compiled = False
        f2, g2 = prob.fun(x)
        prob.compiled = True
        assert abs(f - f2) <= SWEEP_RTOL * abs(f2)
        assert rel(g, g2) <= SWEEP_RTOL
        assert abs(J - prob.last_J) <= SWEEP_RTOL * abs(J) and abs(tr - prob.last_tr) <= SWEEP_RTOL * abs(tr)
        assert max(rel(a, b) for a, b in zip(vals, prob.last_vals, strict=False)) <= SWEEP_RTOL


def test_warm_start_reaches_the_cold_optimum(dipc10):
    """Each level on the system of the cold stack's solve (the same higher-level gains), warm-started from the
    cold multipliers, and each level of the problem one stage later (receding horizon) warm-started from the
    multipliers of the first solve shifted by :func:`shift_multipliers`, against its cold solve: the same cost
    within the two certified duality gaps. (Across a whole stack a lower level's problem moves with the higher
    levels' gains, which the certificate bounds only in cost: the comparison is per level.)"""
    sc, problem = dipc10
    cold = solve_stack(problem, dual_levels())
    k = 1
    shifted = build.problem(sc, X=sc.X_ref[k:], U=sc.U_ref[k:], x0=sc.X_ref[k])
    cold1 = solve_stack(shifted, dual_levels())
    assert cold.status == cold1.status == "ok"
    ev_cold = ev_warm = 0
    for prob, ref, warm_of in (
        (problem, cold, lambda i: cold.tasks[i].multipliers),
        (shifted, cold1, lambda i: rd.shift_multipliers(cold.tasks[i].multipliers, k)),
    ):
        for i, r in enumerate(ref.tasks):
            w = ds.solve_task(prob, i, r.sys, warm=warm_of(i))
            assert w.status == "ok", w.message
            ca, ga, cb, gb = w.info["exact_cost"], w.info["dual_gap"], r.info["exact_cost"], r.info["dual_gap"]
            assert abs(ca - cb) <= (ga + gb + 1e-12) * abs(cb), (i, ca, cb, ga, gb)
            if prob is problem:
                ev_cold += r.info["dual"]["evaluations"]
                ev_warm += w.info["dual"]["evaluations"]
    assert ev_warm < ev_cold  # starting at the optimum certifies it in fewer evaluations


@pytest.mark.parametrize("case", sorted(REFERENCE["cases"]))
def test_costs_unchanged_by_the_faster_core(case):
    sc = build_scenario(resolve_task(case))
    pol = registry.load("controllers", "hcc-fast")().prepare(sc)
    assert pol.status == "ok", pol.message
    rep = SolveReport.from_json(pol.info)
    assert rep is not None
    tol = DualOptions().gap_tol
    for lv, ref in zip(rep.levels, REFERENCE["cases"][case], strict=True):
        assert lv.name == ref["name"]
        c, gap = lv.checks["exact_cost"], lv.certificates["dual_gap"]
        assert abs(c - ref["exact_cost"]) <= (tol + gap + ref["dual_gap"]) * abs(ref["exact_cost"]), (lv.name, c, ref)


def test_max_eigenvalue_skips_only_what_cannot_be_the_maximum():
    """The pruned maximum equals the plain maximum of every matrix's λ_max, on random stacks with one large entry."""
    rng = np.random.default_rng(11)
    for trial in range(20):
        mats = []
        for d in (1, 2, 4, 6):
            X = rng.standard_normal((7, d, d)) * rng.uniform(0.01, 1.0, (7, 1, 1))
            mats.append(np.einsum("gij,gkj->gik", X, X))
        mats[trial % 4][trial % 7] *= 5.0  # the maximum somewhere else each time
        plain = max(float(np.linalg.eigvalsh(C)[:, -1].max()) for C in mats)
        assert rd.max_eigenvalue(mats) == plain


def test_compiled_two_loop_equals_the_matrix_form():
    """The compiled textbook two-loop recursion and the matrix form give the same L-BFGS direction (ring buffers
    in a rotated order, curvature pairs with sᵀy > 0)."""
    from hccbench.hcc.perstage import lbfgs as lb

    rng = np.random.default_rng(5)
    n, memory, k = 40, 8, 8
    M = rng.standard_normal((n, n))
    Hs = M @ M.T / n + np.eye(n)  # SPD model Hessian
    S = rng.standard_normal((k, n))
    Y = S @ Hs
    order = np.roll(np.arange(k), 3)  # row order[i] holds the i-th oldest pair
    Sb, Yb = np.empty((memory, n)), np.empty((memory, n))
    Sb[order], Yb[order] = S, Y
    SY = S @ Y.T
    g = rng.standard_normal(n)
    ref = lb._two_loop(g, Sb, Yb, k, order, SY)
    if lb._two_loop_jit is None:
        pytest.skip("numba not importable")
    assert rel(lb._two_loop_jit(g, Sb, Yb, k, order, SY), ref) <= 1e-10


def test_batched_output_maps_are_the_finite_differences_bit_for_bit(dipc10):
    """The problem's G (all task maps per kinematics pass) is exactly the per-task finite-difference G of main, and
    the analytic option agrees with it to the finite differences' accuracy (~1e-9 relative)."""
    sc, _ = dipc10
    r, n = sc.robot, sc.robot.n
    specs = [t.map for t in sc.stack.tasks]
    fd = build.output_maps(r, sc.X_ref, specs)
    an = build.output_maps(r, sc.X_ref, specs, derivative="analytic")
    for (G, h, J), (Ga, ha, Ja), spec in zip(fd, an, specs, strict=True):
        ref = np.stack([r.task_output_jacobian(x[:n], x[n:], spec) for x in sc.X_ref])
        assert np.array_equal(G, ref)
        assert np.array_equal(h, ha) and np.array_equal(J, Ja)
        assert np.abs(Ga - ref).max() <= 1e-7 * max(1.0, np.abs(ref).max())
    with pytest.raises(ValueError, match="valid: fd, analytic"):
        build.output_maps(r, sc.X_ref, specs, derivative="exact")
