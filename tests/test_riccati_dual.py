"""hcc-fast: the docs/method.md section 11 problem solved by the Riccati dual method (hccbench/hcc/perstage/dual*.py).

What is checked, each against something that would break if the code were wrong:
* the LQR sweep equals a textbook Riccati recursion (value and gains), its covariances the exact
  propagation, and its value the cost of its own closed loop (three independent computations);
* the dual gradient is the constraint value: finite differences of g(Λ) along random PSD directions;
* weak duality: g(Λ) at any Λ ⪰ 0 is below the SDP's optimum, and the Lagrangian of the SDP's gains is above
  g(Λ) (an identity of the LQR minimisation);
* the fast path reaches the SDP path's optimum (hcc-sf on Clarabel) on the DIPC paper scenario (N = 30,
  chance on, both tasks: costs and predicted terminal covariances) and on a UR5 stack (the lower level with
  the same higher-level gains fixed), and on the exact noise hierarchy (hcc-sf "augmented");
* every promise holds on the linear model: the exactly propagated gains meet every terminal and chance bound
  of every level (DIPC, Panda) with no tolerance beyond round-off;
* a Monte-Carlo simulation of the LINEAR closed loop with the returned batch policy reproduces the predicted
  task covariances within chi-square confidence bounds, and its terminal covariances stay inside Σ^d;
* bad inputs: unknown settings and values are one-line UsageErrors; infeasible bounds, an exhausted dual and
  the SDP fallback are statuses, never exceptions.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
from scipy import stats

from hccbench import registry
from hccbench.conic import make_solver
from hccbench.controllers.hcc_fast import HCCFast
from hccbench.errors import UsageError
from hccbench.hcc import build
from hccbench.hcc.perstage import dual as rd
from hccbench.hcc.perstage import dual_solve as ds
from hccbench.hcc.perstage.assembly import cost_mats
from hccbench.hcc.perstage.options import SDPOptions
from hccbench.hcc.perstage.recovery import check_constraints
from hccbench.hcc.perstage.stack import dual_levels, sdp_levels, solve_stack
from hccbench.hcc.perstage.system import TaskSystem
from hccbench.hcc.riccati import lqr_sweep, lqr_value, propagate
from hccbench.scenario import build_scenario
from hccbench.taskfile import resolve_task

FIXTURE_STACKS = Path(__file__).parent / "fixtures" / "stacks"  # pre-issue-12 arm stacks, frozen
ROUNDOFF = 1e-9  # relative: what "meets the bound" allows on the exact propagation


def scenario(task: str, horizon: int, **hcc):
    return build_scenario(resolve_task(task).with_overrides(horizon=horizon, hcc={"hierarchy": "state", **hcc}))


@pytest.fixture(scope="module")
def dipc30():
    """The paper scenario at N = 30 with the chance constraints on: both methods."""
    sc = scenario("dipc_paper", 30)
    problem = build.problem(sc)
    fast = solve_stack(problem, dual_levels())
    sdp = solve_stack(problem, sdp_levels(make_solver("clarabel")))
    return sc, problem, fast, sdp


def bound_price(info: dict) -> float:
    """``Σ_j tr Λ_j`` of a level's dual solve: its last round's back-off ``b`` costs ``b Σ tr Λ``
    (``gap_rel − gap_backed_rel = b Σ tr Λ / J``, hccbench/hcc/perstage/dual_solve.py)."""
    last = info["dual"]["rounds"][-1]
    assert last["backoff"] > 0, last
    return (last["gap_rel"] - last["gap_backed_rel"]) * abs(last["cost"]) / last["backoff"]


def sf_cost_rtol(fast_info: dict, sf_info: dict | None = None) -> float:
    """Relative agreement of the dual's exact cost with hcc-sf's on one level.

    The dual's cost is above the optimum by at most its certified ``dual_gap``. hcc-sf accepts a point whose exact
    closed loop meets every bound to ``accept_tol`` (1e-4 relative, SDPOptions): a bound met only to ``δ`` moves
    the optimum by ``δ Σ tr Λ`` (the price of the bounds, :func:`bound_price`), and no less than ``δ J`` is claimed
    for the cost. Measured prices: DIPC N = 30 7 J and 14 J (task 1, 2), UR5 reach N = 10 0.5 J and 2.8 J.

    A point hcc-sf accepted after a back-off re-solve (its own margined bounds tightened, docs/method.md §11) can be
    costlier than that; hcc-sf then states its own certified gap ``g`` against a dual lower bound ``L``
    (``L ≤ J* ≤ J_sf = L/(1 − g)``), so ``|J_sf − J_fast| ≤ g·J_sf + dual_gap·J_fast`` bounds the difference as
    well. The larger of the two bounds is the one both methods guarantee.
    """
    price = bound_price(fast_info) / abs(fast_info["exact_cost"])
    rtol = fast_info["dual_gap"] + SDPOptions().accept_tol * max(1.0, price)
    if sf_info is not None and sf_info.get("gap") is not None:
        rtol = max(rtol, fast_info["dual_gap"] + float(sf_info["gap"]))
    return rtol


@pytest.fixture(scope="module")
def dipc10():
    return scenario("dipc_paper", 10)


def random_system(rng, N=6, na=4, p=2, r0=2):
    A = np.stack([np.eye(na) + 0.3 * rng.standard_normal((na, na)) for _ in range(N)])
    B = [rng.standard_normal((na, p)) for _ in range(N)]
    Gq = rng.standard_normal((N + 1, 3, na))
    Q = np.einsum("tka,tkb->tab", Gq, Gq)
    R = [np.eye(p) * (0.5 + t) for t in range(N)]
    S0 = rng.standard_normal((na, r0))  # singular initial covariance
    Cw = rng.standard_normal((na, 2)) * 0.3
    return A, B, Q, R, S0 @ S0.T, Cw @ Cw.T


# ---------------------------------------------------------------------------------------------- building blocks
def textbook_riccati(A, B, Q, R, Sigma0, D):
    """Joseph-form Riccati with least-squares gains, written independently of hccbench.hcc.riccati."""
    N = A.shape[0]
    P = Q[N].copy()
    cost = 0.0
    K = [None] * N
    for t in range(N - 1, -1, -1):
        cost += float(np.trace(P @ D))
        H = R[t] + B[t].T @ P @ B[t]
        K[t] = -np.linalg.lstsq(H, B[t].T @ P @ A[t], rcond=None)[0]
        Acl = A[t] + B[t] @ K[t]
        P = Q[t] + Acl.T @ P @ Acl + K[t].T @ R[t] @ K[t]
        P = 0.5 * (P + P.T)
    return cost + float(np.trace(P @ Sigma0)), K


def test_lqr_sweep_equals_riccati_propagation_and_own_cost():
    rng = np.random.default_rng(0)
    A, B, Q, R, S0, D = random_system(rng)
    V, K, S = lqr_sweep(A, B, Q, R, S0, D)
    V2, K2 = textbook_riccati(A, B, Q, R, S0, D)
    V3, K3 = lqr_value(A, B, Q, R, S0, D)  # the module's Joseph form: same recursion, other round-off
    assert V == pytest.approx(V2, rel=1e-12) and V3 == pytest.approx(V2, rel=1e-12)
    for a, b, c in zip(K, K2, K3):
        np.testing.assert_allclose(a, b, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(c, b, rtol=1e-10, atol=1e-12)
    F = np.stack([A[t] + B[t] @ K[t] for t in range(len(B))])
    _, S2 = propagate(F, np.zeros((len(B), 4)), np.zeros(4), S0, D)
    np.testing.assert_allclose(S, S2, rtol=1e-10, atol=1e-12)
    J = sum(np.trace(Q[t] @ S[t]) for t in range(len(B) + 1)) + sum(
        np.trace(R[t] @ K[t] @ S[t] @ K[t].T) for t in range(len(B))
    )
    assert J == pytest.approx(V, rel=1e-10)  # the Riccati value is the cost of its own closed loop


def _synthetic_problem(rng, trace=False):
    A, B, Q, R, S0, D = random_system(rng)
    N, na = A.shape[0], A.shape[1]
    sysm = TaskSystem(
        A,
        B,
        np.zeros((N, na)),
        np.linalg.cholesky(D + 1e-12 * np.eye(na)),
        np.linalg.cholesky(S0 + 1e-9 * np.eye(na)),
        np.zeros(na),
        np.zeros((N, 2, na)),
        np.zeros((N, 2)),
        np.eye(na),
        "state",
    )
    bounds = [
        rd.Bound(f"b{t}", 0, t, 0.5 * rng.standard_normal((2, na)), "trace" if trace and t % 2 else "psd")
        for t in (2, 4, 4, N)
    ]
    Q = np.einsum("tab->tab", Q)
    return rd.DualProblem(sysm, Q, R, bounds)


@pytest.mark.parametrize("trace", [False, True])
def test_dual_gradient_is_the_constraint_value(trace):
    """d/dh g(Λ + h E) = Σ_j ⟨H_j Σ_j(Λ) H_jᵀ − I, E_j⟩ (central differences; g is concave: the second
    difference is ≤ 0)."""
    rng = np.random.default_rng(1)
    prob = _synthetic_problem(rng, trace)
    lam = [(lambda M: M @ M.T)(rng.standard_normal((b.d, b.d))) for b in prob.bounds]
    E = [(lambda M: M @ M.T)(rng.standard_normal((b.d, b.d))) for b in prob.bounds]

    def g(h):
        x = prob.factor_of([lj + h * ej for lj, ej in zip(lam, E)])
        V, tr, _, _, _ = prob.evaluate_x(x)
        return V - tr

    _, _, _, S, _ = prob.evaluate_x(prob.factor_of(lam))
    pred = 0.0
    for b, e in zip(prob.bounds, E):
        C = b.H @ S[b.stage] @ b.H.T
        pred += float(np.trace(C) * e[0, 0] - e[0, 0]) if b.kind == "trace" else float(np.vdot(C - np.eye(b.d), e))
    h = 1e-5
    fd = (g(h) - g(-h)) / (2 * h)
    assert fd == pytest.approx(pred, rel=1e-5, abs=1e-8)
    assert g(1e-2) + g(-1e-2) - 2 * g(0.0) <= 1e-9 * abs(g(0.0))


def test_weak_duality_against_the_sdp(dipc30):
    """g(Λ) ≤ J* for any Λ ⪰ 0, and the Lagrangian of the SDP's gains at the dual's Λ is ≥ g(Λ)."""
    sc, problem, fast, sdp = dipc30
    N = problem.N
    rng = np.random.default_rng(2)
    for i in range(2):
        sysm = fast.tasks[i].sys
        Q, R = cost_mats(problem, sysm, i)
        bounds = rd.task_bounds(problem, i, sysm)
        prob = rd.DualProblem(sysm, Q, R, bounds)
        for _ in range(3):
            lam = [(lambda M: 0.1 * M @ M.T)(rng.standard_normal((b.d, b.d))) for b in bounds]
            V, tr, _, _, _ = prob.evaluate_x(prob.factor_of(lam))
            assert V - tr <= fast.tasks[i].info["exact_cost_cov"] * (1 + 1e-9)
        # identity: L(K, Λ) = J(K) + Σ ⟨Λ, HΣ(K)Hᵀ − I⟩ ≥ g(Λ) for every gain K, here the SDP's (task 1: same system)
        if i == 0:
            sol = ds.solve_dual(prob)
            Ks = sdp.tasks[0].K
            F = np.stack([sysm.A[t] + sysm.B[t] @ Ks[t] for t in range(N)])
            _, S = propagate(F, np.zeros((N, sysm.na)), np.zeros(sysm.na), sysm.Sigma0, sysm.D)
            lag = ds.primal_cost(prob, Ks, S) + sum(
                float(np.vdot(lj, b.H @ S[b.stage] @ b.H.T - np.eye(b.d))) for lj, b in zip(sol.lams, bounds)
            )
            assert lag >= sol.dual_value - 1e-9 * abs(sol.dual_value)


# ---------------------------------------------------------------------------------------------- same optimum
def test_dipc_paper_same_optimum_as_the_sdp(dipc30):
    """N = 30, chance on, both tasks: cost to 1e-4 relative, same predicted terminal covariances, and the
    duality gap brackets the optimum (dual value ≤ SDP objective up to the SDP's own tolerance)."""
    sc, problem, fast, sdp = dipc30
    assert fast.status == "ok" and sdp.status == "ok", (fast.message, sdp.message)
    N = problem.N
    tasks = problem.levels
    for i, (a, b) in enumerate(zip(fast.tasks, sdp.tasks)):
        assert a.info["method"] == rd.DUAL
        assert a.info["exact_cost"] == pytest.approx(b.info["exact_cost"], rel=sf_cost_rtol(a.info))
        assert a.info["dual_value"] <= a.info["exact_cost"] * (1 + 1e-12)
        assert a.info["dual_gap"] < 1e-4
        assert a.info["dual_value"] <= b.info["objective"] * (1 + 1e-4)  # the SDP meets bounds to 1e-4 only
        SG = tasks[i].G[N, : tasks[i].n_pos]
        tol = 1e-3 * tasks[i].sigma_d.max()
        np.testing.assert_allclose(SG @ fast.Sigma[N] @ SG.T, SG @ sdp.Sigma[N] @ SG.T, atol=tol)
    # task 1's chance constraint is active at its margin·c (as the SDP's)
    assert fast.tasks[0].info["constraints_exact"]["ee"]["chance_ratio"] == pytest.approx(
        problem.chance_factor, abs=1e-5
    )


def test_arm_same_optimum_as_the_sdp_with_the_same_higher_gains():
    """UR5 reach (N = 10), levels EE and elbow: level 1 to 1e-4; level 2 solved by the SDP on the closed loop
    of the dual's level-1 gains reaches the dual's level-2 cost (the lower levels depend on which of the
    non-unique optimal higher gains are fixed, docs/method.md 11)."""
    sc = scenario(str(FIXTURE_STACKS / "ur5_reach_n30.toml"), 10)  # the pre-issue-12 stack (EE, elbow, posture)
    full = build.problem(sc)
    problem = dataclasses.replace(full, levels=full.levels[:2])
    fast = solve_stack(problem, dual_levels())
    assert fast.status == "ok", fast.message
    clar = sdp_levels(make_solver("clarabel"))
    one = solve_stack(problem, clar, ntasks=1)
    assert fast.tasks[0].info["exact_cost"] == pytest.approx(
        one.tasks[0].info["exact_cost"], rel=sf_cost_rtol(fast.tasks[0].info, one.tasks[0].info)
    )
    two = solve_stack(problem, clar, given={0: (fast.tasks[0].K, fast.tasks[0].v)})
    assert two.status == "ok", two.message
    assert fast.tasks[1].info["exact_cost"] == pytest.approx(
        two.tasks[1].info["exact_cost"], rel=sf_cost_rtol(fast.tasks[1].info, two.tasks[1].info)
    )
    assert fast.tasks[1].info["dual_value"] <= two.tasks[1].info["objective"] * (1 + 1e-4)


def test_noise_hierarchy_same_optimum_as_the_augmented_sdp(dipc10):
    """The exact noise hierarchy (augmented state with the known higher-loop block), level 2 on the closed loop
    of the same level-1 policy: the dual and the SDP of hcc-sf agree (measured 1e-6; the two methods' level-1
    optima differ by 1e-7 in cost and move level 2 by 1e-4, so level 1 is fixed)."""
    problem = build.problem(dipc10)
    fast = solve_stack(problem, dual_levels(), hierarchy="noise")
    assert fast.status == "ok", fast.message
    assert [r.info["hierarchy"] for r in fast.tasks] == ["state", "noise"]  # level 1 has no higher level
    assert fast.tasks[1].sys.nfix == fast.tasks[0].sys.na  # the copy of level 1's loop is carried
    ref = solve_stack(
        problem, sdp_levels(make_solver("clarabel")), hierarchy="noise", given={0: (fast.tasks[0].K, fast.tasks[0].v)}
    )
    assert ref.status == "ok", ref.message
    assert fast.tasks[1].info["exact_cost"] == pytest.approx(ref.tasks[1].info["exact_cost"], rel=1e-5)
    # Weak duality, g ≤ J*, against the SDP's value: an accepted SDP point meets each bound to 2 verify_tol
    # (relative, Schur complement of its normalised LMI), and a point that far outside the bounds may cost up to
    # 2 verify_tol · Σ tr Λ less than J* (the optimal value as a function of the bounds has subgradient −Λ), plus
    # its relative gap tol_gap_rel. Σ tr Λ is the price of the bounds, 12 J here (bound_price): 2.4e-5 relative
    # (measured: the SDP value below the dual by 1.5e-6 on one BLAS kernel, above by 1.2e-6 on another).
    verify_tol = make_solver("clarabel").verify_tol["default"]
    slack = 2.0 * verify_tol * bound_price(fast.tasks[1].info) + 1e-8 * abs(ref.tasks[1].info["objective"])
    assert fast.tasks[1].info["dual_value"] <= ref.tasks[1].info["objective"] + slack
    pol = HCCFast(hierarchy="noise").prepare(dipc10)
    assert pol.status == "ok" and type(pol.policy).__name__ == "AugmentedPolicy"


# ---------------------------------------------------------------------------------------------- promises
def _all_bounds_met(problem, Sigma, upto):
    """Largest ratio of a terminal or chance value to its bound, every level k ≤ upto, exact covariances."""
    chk = check_constraints(problem, list(range(upto + 1)), Sigma, 0.0)
    return max(max(d["terminal_ratio"], d.get("chance_ratio", 0.0)) for d in chk.values())


@pytest.mark.parametrize("task,horizon", [("dipc_paper", 30), ("panda_reach", 10)])
def test_every_promise_holds_on_the_linear_model(task, horizon, dipc30):
    if task == "dipc_paper":
        _, problem, res, _ = dipc30
    else:
        problem = build.problem(scenario(task, horizon))
        res = solve_stack(problem, dual_levels())
    assert res.status == "ok", res.message
    m = problem.m
    for i, r in enumerate(res.tasks):
        # after level i, the levels 0..i meet their bounds (own at margin, preserved at Σ^d and c)
        assert _all_bounds_met(problem, r.sys.dx_cov(r.Sigma), i) <= 1.0 + ROUNDOFF
        assert r.info["max_violation"] <= ROUNDOFF
        own = r.info["constraints_exact"][problem.levels[i].name]
        assert own["terminal_ratio"] <= problem.terminal_factor * (1 + ROUNDOFF) or i == m - 1 or not problem.preserve
    assert _all_bounds_met(problem, res.Sigma, m - 1) <= 1.0 + ROUNDOFF


def linear_monte_carlo(sc, policy, S=4000, seed=11):
    problem = build.problem(sc)
    model = problem.model
    rng = np.random.default_rng(seed)
    X = sc.initial_states(sc.bank(5, S))
    policy.reset(X.copy())
    traj = [X - sc.X_ref[0]]
    for t in range(model.N):
        U = policy.act(t, X)
        w = rng.standard_normal((S, model.Cw.shape[1])) @ model.Cw.T
        Xn = sc.X_ref[t + 1] + (X - sc.X_ref[t]) @ model.A[t].T + (U - sc.U_ref[t]) @ model.B[t].T + w
        policy.observe(t, X, U, Xn)
        X = Xn
        traj.append(X - sc.X_ref[t + 1])
    return problem, traj


def test_linear_monte_carlo_reproduces_the_predictions(dipc10):
    pol = HCCFast().prepare(dipc10)
    assert pol.status == "ok", pol.message
    problem, traj = linear_monte_carlo(dipc10, pol.policy)
    N = problem.N
    S = traj[0].shape[0]
    checks = []
    for i, tk in enumerate(dipc10.stack.tasks):
        pred = pol.predictions[tk.name]
        G = problem.levels[i].G
        for t in (3, 7, N):
            Xi = traj[t] @ G[t].T
            checks += [(Xi[:, j].var(ddof=1), pred.cov[t, j, j]) for j in range(2 * tk.dim)]
        # terminal positions: the sample covariance is inside Σ^d up to the sampling error (one-sided chi-square)
        Xp = traj[N] @ G[N, : tk.dim].T
        L = np.linalg.inv(np.linalg.cholesky(tk.sigma_d))
        lam = np.linalg.eigvalsh(L @ np.cov(Xp.T).reshape(tk.dim, tk.dim) @ L.T)[-1]
        assert lam <= stats.chi2.ppf(1 - 1e-4, S - 1) / (S - 1)
    alpha = 1e-3 / len(checks)
    lo, hi = stats.chi2.ppf(alpha / 2, S - 1) / (S - 1), stats.chi2.ppf(1 - alpha / 2, S - 1) / (S - 1)
    for var, p in checks:
        assert lo * p <= var <= hi * p, (var, p)


# ---------------------------------------------------------------------------------------------- bad inputs
def test_registry_entry_point():
    assert registry.load("controllers", "hcc-fast") is HCCFast


@pytest.mark.parametrize(
    "settings,needle",
    [
        ({"bogus": 1}, "unknown setting 'bogus'"),
        ({"fallback": "cvx"}, "fallback 'cvx' is not one of sdp, none"),
        ({"hierarchy": "nois"}, "hierarchy 'nois' is not one of auto, state, noise"),
        ({"chance": "max"}, "chance 'max' is not one of lmax, trace, off"),
        ({"gap_tol": -1.0}, "gap_tol must be a positive number"),
        ({"max_iter": 0}, "max_iter must be a positive integer"),
    ],
)
def test_bad_settings_are_one_line_usage_errors(settings, needle):
    with pytest.raises(UsageError) as ei:
        HCCFast(**settings)
    assert needle in str(ei.value) and "\n" not in str(ei.value)


def test_infeasible_bounds_are_a_status(dipc10):
    """Σ^d below the last step's noise floor: status infeasible with a message naming the task."""
    t1 = dataclasses.replace(dipc10.stack.tasks[0], sigma_d=np.diag([1e-6, 1e-6]))
    sc = build_scenario(dipc10.stack.with_overrides(tasks=(t1, dipc10.stack.tasks[1])), check_floor=False)
    pol = HCCFast().prepare(sc)
    assert pol.status == "infeasible" and pol.policy is None
    assert "ee" in pol.message


def test_unbounded_dual_is_reported_infeasible():
    """A bound at stage 2 with no input before it (p = 0 at stages 0, 1) that the open loop already violates:
    the dual grows without bound; the status says so and the violation is reported."""
    rng = np.random.default_rng(3)
    prob = _synthetic_problem(rng)
    sysm = dataclasses.replace(prob.sys, B=[np.zeros((4, 0))] * 2 + list(prob.sys.B[2:]))
    R = [np.eye(0)] * 2 + list(prob.R[2:])
    S2 = prob.A[1] @ (prob.A[0] @ prob.Sigma0 @ prob.A[0].T + prob.D) @ prob.A[1].T + prob.D
    H0 = prob.bounds[0].H
    H = 3.0 * H0 / np.sqrt(np.linalg.eigvalsh(H0 @ S2 @ H0.T)[-1])  # λ_max(H Σ_2 Hᵀ) = 9 > 1 whatever K does
    sol = ds.solve_dual(rd.DualProblem(sysm, prob.Q, R, [rd.Bound("x", 0, 2, H)]), ds.DualOptions(max_iter=500))
    assert sol.status in ("infeasible", "numerical_error")
    assert sol.info["violation"] == pytest.approx(8.0, rel=1e-9)


def test_exhausted_dual_falls_back_to_the_sdp_or_reports(dipc10):
    """max_iter = 2 cannot certify: with the fallback the SDP path solves the level, without it the status
    says so (numerical_error), never an exception."""
    pol = HCCFast(max_iter=2).prepare(dipc10, make_solver("clarabel"))
    assert pol.status == "ok", pol.message
    assert "sdp-fallback" in [lv.method for lv in pol.report.levels]
    pol2 = HCCFast(max_iter=2, fallback="none").prepare(dipc10)
    assert pol2.status == "numerical_error" and pol2.policy is None
    assert "no feasible closed loop" in pol2.message


def test_torque_limits_same_optimum_as_the_sdp_and_met_exactly():
    """Torque chance constraints (T-1) on a UR5 stack (N = 10, 3 levels): every level reaches the SDP path's
    cost on the closed loop of the same higher-level gains, the torque bound is active (ratio ~1) and met
    by the exact propagation, and the dual's solution certifies its cost."""
    sc = build_scenario(resolve_task(str(FIXTURE_STACKS / "ur5_torque_n10.toml")))  # the issue-7 fast stack
    problem = build.problem(sc)
    assert problem.torque is not None
    fast = solve_stack(problem, dual_levels())
    assert fast.status == "ok", fast.message
    clar = sdp_levels(make_solver("clarabel"))
    for j, r in enumerate(fast.tasks):
        assert r.info["sizes"]["n_input_rows"] > 0
        assert r.info["torque"]["violation"] <= ROUNDOFF and r.info["max_violation"] <= ROUNDOFF
        given = {i: (fast.tasks[i].K, fast.tasks[i].v) for i in range(j)}
        ref = solve_stack(problem, clar, given=given, ntasks=j + 1)
        assert ref.status == "ok", ref.message
        # the SDP meets its bounds to ~1e-6 only; its objective (the relaxation's value) is the comparison
        assert r.info["exact_cost"] == pytest.approx(ref.tasks[j].info["objective"], rel=1e-4)
        assert r.info["dual_value"] <= ref.tasks[j].info["objective"] * (1 + 1e-5)
    assert max(r.info["torque"]["ratio_max"] for r in fast.tasks) == pytest.approx(1.0, abs=0.03)  # active
    pol = HCCFast().prepare(sc)
    assert pol.status == "ok" and all(lv.method == rd.DUAL for lv in pol.report.levels)


# ---------------------------------------------------------------------------------------------- hcc speed-ups
def test_hcc_predicted_chance_start_and_warm_start_keep_the_optimum(dipc10):
    """The history formulation's speed-ups change rounds, not the optimum: constraint generation started from
    the dual's predicted stages (default) vs from none, on Clarabel; SCS warm-started rounds vs cold ones."""
    from hccbench.controllers.hcc import HCC

    def costs(pol):
        assert pol.status == "ok", pol.message
        ts = pol.report.levels
        return [t.objective for t in ts], [t.details["cg_rounds"] for t in ts]

    clar = make_solver("clarabel")
    c_pred, r_pred = costs(HCC().prepare(dipc10, clar))
    c_none, r_none = costs(HCC(chance_start="none").prepare(dipc10, clar))
    np.testing.assert_allclose(c_pred, c_none, rtol=1e-5)
    assert sum(r_pred) < sum(r_none)  # the prediction saves rounds
    scs = make_solver("scs")
    c_warm, _ = costs(HCC(chance_start="none").prepare(dipc10, scs))
    c_cold, _ = costs(HCC(chance_start="none", warm_start=False).prepare(dipc10, scs))
    np.testing.assert_allclose(c_warm, c_cold, rtol=1e-4)
    np.testing.assert_allclose(c_warm, c_none, rtol=1e-3)  # SCS vs Clarabel: first-order accuracy
    with pytest.raises(UsageError, match="chance_start 'guess' is not one of none, predict"):
        HCC(chance_start="guess")
