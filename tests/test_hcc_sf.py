"""hcc-sf, the per-stage covariance (state-feedback) HCC formulation (docs/method.md section 11).

What is checked, each against something that would break if the code were wrong:
* the assembled cones are the intended matrices (recursion slack, relaxation, terminal, chance) at a random
  point, recomputed from the unpacked variables;
* a single task without chance constraints and with a loose terminal bound costs exactly the finite-horizon
  LQR value of a Riccati recursion written here (also with a singular Σ_q0);
* an independent cvxpy transcription of (S-14)/(S-15) reaches the same optimum (tasks 1 and 2);
* the recovered gains, propagated exactly on the linear model, meet every constraint (terminal ⪯ Σ^d, chance
  λ_max ≤ c) and the relaxation gap is small at the optimum (DIPC paper scenario and a UR5 stack);
* a Monte-Carlo simulation of the LINEAR closed loop with the returned batch policy reproduces the
  predicted task covariances within chi-square confidence bounds;
* constraint generation reaches the all-stages optimum; gain recovery is exact on a known gain.
"""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
from scipy import stats

from hccbench import registry
from hccbench.conic import make_solver, smat
from hccbench.controllers.hcc_sf import HCCStateFeedback
from hccbench.errors import UsageError
from hccbench.hcc import build
from hccbench.hcc.perstage import assembly, recovery
from hccbench.hcc.perstage.options import SDPOptions
from hccbench.hcc.perstage.stack import sdp_levels, solve_stack
from hccbench.policies import AugmentedPolicy, StateFeedbackPolicy
from hccbench.robot import TaskMapSpec
from hccbench.scenario import build_scenario
from hccbench.taskfile import parse_task_stack, resolve_task

TOL = 1e-4  # relative constraint tolerance of the exact propagation (SDPOptions.accept_tol)


# ---------------------------------------------------------------------------------------------- fixtures
@pytest.fixture(scope="module")
def dipc10():
    """DIPC paper scenario, N = 10, chance constraints on (λ_max form, full task state)."""
    return build_scenario(resolve_task("dipc_paper").with_overrides(horizon=10, hcc={"hierarchy": "state"}))


@pytest.fixture(scope="module")
def dipc10_solved(dipc10):
    problem = build.problem(dipc10)
    res = solve_stack(problem, sdp_levels(make_solver("clarabel")))
    return problem, res


def ur5_stack(horizon=8, dt=0.05, chance="lmax", W=1e-3, sigma_d=(4e-4, 4e-4), eps=(0.18, 0.06)):
    """UR5: EE position (3-D) over the elbow height (1-D), reachable goals, short horizon."""
    robot = registry.load("robots", "ur5")()
    q0 = robot.q_default
    ee0 = robot.task_value(q0, TaskMapSpec("frame", "ee"))
    el0 = robot.task_value(q0, TaskMapSpec("frame", "elbow", axes=(2,)))
    doc = {
        "stack": {"robot": "ur5", "horizon": horizon, "dt": dt},
        "initial": {"q_cov": 1e-3},
        "noise": {"W": W},
        "hcc": {"hierarchy": "state", "chance": chance},
        "task": [
            {
                "name": "ee",
                "map": "frame",
                "frame": "ee",
                "goal": list(ee0 + [0.05, -0.04, 0.03]),
                "sigma_d": sigma_d[0],
                "eps": eps[0],
            },
            {
                "name": "elbow",
                "map": "frame",
                "frame": "elbow",
                "axes": ["z"],
                "goal": list(el0 + [0.05]),
                "sigma_d": sigma_d[1],
                "eps": eps[1],
            },
        ],
    }
    return parse_task_stack(doc, "<test>", "ur5_sf", robot=robot), robot


@pytest.fixture(scope="module")
def ur5_solved():
    stack, robot = ur5_stack()
    sc = build_scenario(stack, robot)
    problem = build.problem(sc)
    return sc, problem, solve_stack(problem, sdp_levels(make_solver("clarabel")))


# ---------------------------------------------------------------------------------------------- helpers
def exact_checks(problem, Sigma, upto):
    """Worst relative violation of every terminal and chance bound of levels 0..upto on Σ (N+1, 2n, 2n)."""
    N = problem.N
    worst = -np.inf
    for k in range(upto + 1):
        tk = problem.levels[k]
        SG = tk.G[N, : tk.n_pos]
        ev = np.linalg.eigvalsh(tk.sigma_d - SG @ Sigma[N] @ SG.T)
        worst = max(worst, -ev.min() / np.abs(tk.sigma_d).max())
        if tk.chance.on:
            for t in tk.chance.stages:
                PG = tk.chance.selector @ tk.G[t]
                lmax = np.linalg.eigvalsh(PG @ Sigma[t] @ PG.T)[-1]
                worst = max(worst, lmax / tk.chance.bound - 1.0)
    return worst


def riccati_cost(A, B, Q, R, Sigma0, D):
    """Finite-horizon stochastic LQR value, written independently of hccbench.hcc.riccati."""
    N = A.shape[0]
    P = Q[N]
    J = 0.0
    for t in reversed(range(N)):
        J += np.trace(P @ D)
        S = R[t] + B[t].T @ P @ B[t]
        P = Q[t] + A[t].T @ P @ A[t] - A[t].T @ P @ B[t] @ np.linalg.solve(S, B[t].T @ P @ A[t])
    return J + np.trace(P @ Sigma0)


# ---------------------------------------------------------------------------------------------- unit pieces
def test_recover_gain_exact_and_on_range():
    rng = np.random.default_rng(0)
    M = rng.standard_normal((6, 6))
    S = M @ M.T + 0.1 * np.eye(6)
    K = rng.standard_normal((2, 6))
    Kr, nt, cond = recovery.recover_gain(K @ S, S)
    assert nt == 0 and np.isfinite(cond)
    np.testing.assert_allclose(Kr, K, rtol=1e-9, atol=1e-9)
    L = rng.standard_normal((6, 4))
    Ss = L @ L.T  # rank 4
    Kr, nt, _ = recovery.recover_gain(K @ Ss, Ss, rtol=1e-9)
    assert nt == 2
    np.testing.assert_allclose(Kr @ Ss, K @ Ss, atol=1e-9)  # the same closed loop on the support
    P = Ss @ np.linalg.pinv(Ss)
    np.testing.assert_allclose(Kr, K @ P, atol=1e-9)  # minimum norm: zero off the support


def test_assembled_cones_are_the_intended_matrices(dipc10, dipc10_solved):
    """At a random point, every cone slack equals the matrix of docs/method.md §11 built from the variables."""
    problem, res = dipc10_solved
    model, tasks, margin = problem.model, problem.levels, problem.terminal_factor
    sys2 = res.tasks[1].sys
    sdp = assembly.assemble_task(problem, 1, sys2, SDPOptions())
    rng = np.random.default_rng(1)
    x = rng.standard_normal(sdp.problem.n_vars)
    s = sdp.problem.b - sdp.problem.A @ x
    sol = recovery.read_solution(sdp, x, 0.0)  # unscaled Σ, Ũ, Ỹ
    N, na = model.N, sys2.na
    off = 0
    seen = set()
    for lab, cone in zip(sdp.labels, sdp.problem.cones, strict=True):
        blk = s[off : off + cone.rows]
        off += cone.rows
        M = smat(blk, cone.dim) if cone.kind == "psd" else np.array([[blk[0]]])
        kind = lab.split(":")[0].rstrip("0123456789")
        seen.add(kind)
        if kind == "rec":
            t = int(lab[3:])
            A, B = sys2.A[t], sys2.B[t]
            rhs = A @ sol.Sigma[t] @ A.T + A @ sol.U[t].T @ B.T + B @ sol.U[t] @ A.T + B @ sol.Y[t] @ B.T
            want = sol.Sigma[t + 1] - rhs - sys2.D
            T = sdp.T[t + 1]
            np.testing.assert_allclose(M * np.outer(T, T), want, atol=1e-9 * max(1, np.abs(want).max()))
        elif kind == "relax" and lab != "relax0":
            t = int(lab[5:])
            T = np.concatenate([np.ones(sol.Y[t].shape[0]), sdp.T[t]])
            want = np.block([[sol.Y[t], sol.U[t]], [sol.U[t].T, sol.Sigma[t]]])
            np.testing.assert_allclose(M * np.outer(T, T), want, atol=1e-9 * max(1, np.abs(want).max()))
        elif kind == "term":
            k = [tk.name for tk in tasks].index(lab.split(":")[1])
            SG = tasks[k].G[N, : tasks[k].n_pos]
            bound = tasks[k].sigma_d * (margin if k == 1 else 1.0)
            np.testing.assert_allclose(M, bound - SG @ sol.Sigma[N][:na, :na] @ SG.T, atol=1e-9)
        elif kind == "chance":
            _, name, t = lab.split(":")
            k, t = [tk.name for tk in tasks].index(name), int(t)
            PG = tasks[k].chance.selector @ tasks[k].G[t]
            c = tasks[k].chance.bound * (margin if k == 1 else 1.0)  # own at the margin (docs/method.md 3.5)
            want = c * np.eye(PG.shape[0]) - PG @ sol.Sigma[t] @ PG.T
            np.testing.assert_allclose(M, want, atol=1e-9 * max(1, np.abs(want).max()))
    assert seen == {"rec", "relax", "term", "chance"}
    assert off == sdp.problem.n_rows


# ---------------------------------------------------------------------------------------------- exact answers
@pytest.mark.parametrize("q_cov", [0.1, [0.1, 0.1, 0.0]], ids=["regular", "singular-q-cov"])
def test_single_task_loose_terminal_equals_riccati(q_cov):
    """Chance off, Σ^d huge: the SDP optimum and the exact cost of its gains equal the LQR value."""
    stack = resolve_task("dipc_paper")
    doc_q = np.diag(np.broadcast_to(np.asarray(q_cov, dtype=float), (3,)))
    t1 = dataclasses.replace(stack.tasks[0], sigma_d=1e3 * np.eye(2))
    stack = stack.with_overrides(
        horizon=12, tasks=(t1,), damping=(1e-4,), q_cov=doc_q, hcc={"chance": "off", "hierarchy": "state"}
    )
    sc = build_scenario(stack)
    problem = build.problem(sc)
    model, tasks = problem.model, problem.levels
    res = solve_stack(problem, sdp_levels(make_solver("clarabel")))
    assert res.status == "ok", res.message
    G = tasks[0].G
    Q = np.einsum("tda,de,teb->tab", G, tasks[0].Rx, G)
    R = [tasks[0].Ru] * model.N
    J = riccati_cost(model.A, model.B, Q, R, model.Sigma0, model.D)
    info = res.tasks[0].info
    assert info["exact_cost"] == pytest.approx(J, rel=1e-6)
    assert info["objective"] == pytest.approx(J, rel=1e-6)
    assert info["relaxation_gap_max"] < 1e-4


def cvxpy_optimum(problem, sys_, i, scale):
    """Task i's SDP of docs/method.md §11 written directly in cvxpy (no variable scaling, Ũ_0 = [Ũ_q, 0])."""
    cp = pytest.importorskip("cvxpy")
    model, tasks, margin = problem.model, problem.levels, problem.terminal_factor
    N, nx, n = model.N, model.nx, model.n
    Sig = [cp.Constant(model.Sigma0)] + [cp.Variable((nx, nx), symmetric=True) for _ in range(N)]
    U = [cp.Variable((B.shape[1], nx)) for B in sys_.B]
    Y = [cp.Variable((B.shape[1], B.shape[1]), symmetric=True) for B in sys_.B]
    cons = []
    for t in range(N):
        A, B = sys_.A[t], sys_.B[t]
        if t == 0:
            cons += [U[0][:, n:] == 0, cp.bmat([[Y[0], U[0][:, :n]], [U[0][:, :n].T, model.Sigma0[:n, :n]]]) >> 0]
        else:
            cons.append(cp.bmat([[Y[t], U[t]], [U[t].T, Sig[t]]]) >> 0)
        rhs = A @ Sig[t] @ A.T + A @ U[t].T @ B.T + B @ U[t] @ A.T + B @ Y[t] @ B.T + sys_.D
        cons.append(Sig[t + 1] - rhs >> 0)
    for k in range(i + 1):
        SG = tasks[k].G[N, : tasks[k].n_pos]
        bound = tasks[k].sigma_d * (margin if k == i else 1.0)
        cons.append(bound - SG @ Sig[N] @ SG.T >> 0)
        if tasks[k].chance.on:
            for t in tasks[k].chance.stages:
                PG = tasks[k].chance.selector @ tasks[k].G[t]
                c = tasks[k].chance.bound * (margin if k == i else 1.0)
                cons.append(c * np.eye(PG.shape[0]) - PG @ Sig[t] @ PG.T >> 0)
    G = tasks[i].G
    Q = np.einsum("tda,de,teb->tab", G, tasks[i].Rx, G)
    cost = sum(cp.trace(Q[t] @ Sig[t]) for t in range(1, N + 1))
    cost += sum(cp.trace(tasks[i].Z[t].T @ tasks[i].Ru @ tasks[i].Z[t] @ Y[t]) for t in range(N))
    prob = cp.Problem(cp.Minimize(cost / scale), cons)  # cvxpy + CLARABEL: measured reliable at O(1..1e3)
    prob.solve(solver=cp.CLARABEL)
    assert prob.status == "optimal"
    return prob.value * scale + float(np.trace(Q[0] @ model.Sigma0))


@pytest.mark.parametrize("chance", ["lmax", "off"])
def test_cvxpy_transcription_agrees(dipc10, chance):
    """An independent cvxpy transcription of (S-14)/(S-15) reaches the same task optima.

    Task 2 is compared with task 1's gains fixed to ours (task 1's gains are not unique in directions that do
    not affect task 1, and task 2 depends on them). With chance constraints task 2 is nearly infeasible
    (the preserved c_1 = 1 is active at most stages) and its optimum is solver-sensitive: only task 1 there.
    """
    sc = build_scenario(dipc10.stack.with_overrides(hcc={"chance": chance}))
    problem = build.problem(sc)
    res = solve_stack(problem, sdp_levels(make_solver("clarabel")))
    assert res.status == "ok", res.message
    for i in (0,) if chance == "lmax" else (0, 1):
        info = res.tasks[i].info
        ref = cvxpy_optimum(problem, res.tasks[i].sys, i, scale=info["exact_cost"] / 100)
        assert info["objective"] == pytest.approx(ref, rel=1e-4)
        assert info["exact_cost"] == pytest.approx(ref, rel=1e-4)


# ---------------------------------------------------------------------------------------------- properties
def test_dipc_gains_meet_every_constraint_exactly(dipc10_solved):
    problem, res = dipc10_solved
    assert res.status == "ok", res.message
    for i, r in enumerate(res.tasks):
        assert r.info["hierarchy"] == "state"
        assert exact_checks(problem, r.sys.dx_cov(r.Sigma), i) <= TOL
        assert r.info["relaxation_gap_max"] < 1e-3
        assert abs(r.info["relaxation_gap_cost"]) < 1e-4
        assert r.info["recursion_min_eig"] > -1e-5 * max(1.0, float(np.abs(r.cov.Sigma).max()))
        assert r.info["exact_cost"] <= r.info["objective"] * (1 + 1e-4)  # the SDP value bounds the exact cost
        assert r.info["exact_cost"] == pytest.approx(r.info["objective"], rel=1e-3)
    assert exact_checks(problem, res.Sigma, 1) <= TOL
    # the chance constraint of task 1 is active at its own bound margin·c_1 (docs/method.md §8 pitfall iii)
    assert res.tasks[0].info["constraints_exact"]["ee"]["chance_ratio"] == pytest.approx(
        problem.chance_factor, abs=1e-3
    )


def test_ur5_two_levels_meet_every_constraint_exactly(ur5_solved):
    sc, problem, res = ur5_solved
    assert res.status == "ok", res.message
    assert [r.info["hierarchy"] for r in res.tasks] == ["state", "state"]
    assert exact_checks(problem, res.Sigma, 1) <= TOL
    for r in res.tasks:
        assert r.info["relaxation_gap_max"] < 1e-2
        assert abs(r.info["relaxation_gap_cost"]) < 1e-3
        assert r.info["exact_cost"] == pytest.approx(r.info["objective"], rel=1e-3)
    assert problem.levels[1].Z[0].shape[1] == 3  # 6 joints minus the 3-D EE task


def test_constraint_generation_reaches_the_all_stage_optimum(dipc10, dipc10_solved):
    problem, res = dipc10_solved
    gen = solve_stack(problem, sdp_levels(make_solver("clarabel"), SDPOptions(generation=True)), ntasks=1)
    assert gen.status == "ok", gen.message
    info = gen.tasks[0].info
    assert len(info["chance_rounds"]) >= 2  # at least one violated stage was found and added
    assert info["exact_cost"] == pytest.approx(res.tasks[0].info["exact_cost"], rel=1e-4)
    assert exact_checks(problem, gen.Sigma, 0) <= TOL


def test_trace_form_is_met_and_active(dipc10):
    """Markov/trace form, tr Σ ≤ (1 − η)ε²: with the paper's ε = 3.64 it is infeasible on the DIPC (the noise
    floor alone is 0.10 of 0.13 at N = 10), so ε_1 = 20 (bound 4.0, still active: 60 without it)."""
    t1 = dataclasses.replace(dipc10.stack.tasks[0], eps=20.0)
    sc = build_scenario(dipc10.stack.with_overrides(tasks=(t1, dipc10.stack.tasks[1]), hcc={"chance": "trace"}))
    problem = build.problem(sc)
    res = solve_stack(problem, sdp_levels(make_solver("clarabel")), ntasks=1)
    assert res.status == "ok", res.message
    tk = problem.levels[0]
    c, Phi = tk.chance.bound, tk.chance.selector
    assert c == pytest.approx(0.01 * 20.0**2)
    traces = [np.trace(Phi @ tk.G[t] @ res.Sigma[t] @ tk.G[t].T @ Phi.T) for t in tk.chance.stages]
    assert max(traces) <= c * (1 + TOL)
    assert max(traces) >= problem.chance_factor * c * (1 - 1e-3)  # active at the own bound margin·c


# ---------------------------------------------------------------------------------------------- controller
def linear_monte_carlo(sc, policy, S=4000, seed=7):
    """Run a batch policy (reset/act/observe) on the LINEAR model (S-2); returns the δx trajectory."""
    problem = build.problem(sc)
    model = problem.model
    rng = np.random.default_rng(seed)
    X = sc.initial_states(sc.bank(3, S))
    policy.reset(X.copy())
    traj = [X - sc.X_ref[0]]
    for t in range(model.N):
        dx = X - sc.X_ref[t]
        U = policy.act(t, X)
        w = rng.standard_normal((S, model.Cw.shape[1])) @ model.Cw.T
        Xn = sc.X_ref[t + 1] + dx @ model.A[t].T + (U - sc.U_ref[t]) @ model.B[t].T + w
        policy.observe(t, X, U, Xn)
        X = Xn
        traj.append(X - sc.X_ref[t + 1])
    return problem, traj


def assert_predicted_variances(sc, pol, problem, traj, stages):
    """Sample variances of every task-state component vs the predictions: chi-square bounds, Bonferroni."""
    S = traj[0].shape[0]
    checks = []
    N = problem.N
    for i, tk in enumerate(sc.stack.tasks):
        lv = problem.levels[i]
        pred = pol.predictions[tk.name]
        assert pred.mean.shape == (N + 1, 2 * tk.dim) and pred.cov.shape == (N + 1, 2 * tk.dim, 2 * tk.dim)
        np.testing.assert_allclose(pred.mean, lv.h_ref, atol=1e-9)  # zero-mean deviations
        for t in stages:
            Xi = traj[t] @ lv.G[t].T
            checks += [(Xi[:, j].var(ddof=1), pred.cov[t, j, j]) for j in range(2 * tk.dim)]
    alpha = 1e-3 / len(checks)
    lo, hi = stats.chi2.ppf(alpha / 2, S - 1) / (S - 1), stats.chi2.ppf(1 - alpha / 2, S - 1) / (S - 1)
    for s2, var in checks:
        assert lo * var <= s2 <= hi * var, (s2, var)


def test_controller_policy_and_linear_monte_carlo(dipc10):
    """The batch policy on the LINEAR model reproduces the predicted task covariances (chi-square bounds)."""
    pol = HCCStateFeedback().prepare(dipc10)
    assert pol.status == "ok", pol.message
    json.dumps(pol.info)
    assert pol.report.hierarchy == "state" and pol.report.formulation == "hcc-sf"
    assert isinstance(pol.policy, StateFeedbackPolicy)
    problem, traj = linear_monte_carlo(dipc10, pol.policy)
    assert_predicted_variances(dipc10, pol, problem, traj, (3, 7, problem.N))


def test_noise_hierarchy_policy_and_linear_monte_carlo(dipc10):
    """Noise hierarchy on the augmented state: the copy-driven policy (noise reconstruction) reproduces its
    predictions on the linear model, and every terminal bound holds for the final closed loop."""
    sc = build_scenario(dipc10.stack.with_overrides(hcc={"hierarchy": "noise", "chance": "off"}))
    pol = HCCStateFeedback(noise_hierarchy="augmented").prepare(sc)
    assert pol.status == "ok", pol.message
    assert pol.report.hierarchy == "noise"
    assert isinstance(pol.policy, AugmentedPolicy)
    problem, traj = linear_monte_carlo(sc, pol.policy)
    assert_predicted_variances(sc, pol, problem, traj, (3, 7, problem.N))
    N = problem.N
    for tk in sc.stack.tasks:
        SN = pol.predictions[tk.name].cov[N][: tk.dim, : tk.dim]
        assert np.linalg.eigvalsh(tk.sigma_d - SN).min() >= -TOL * np.abs(tk.sigma_d).max()


def test_controller_noise_hierarchy_is_reported_unsupported(dipc10):
    sc = build_scenario(dipc10.stack.with_overrides(hcc={"hierarchy": "noise"}))
    pol = HCCStateFeedback().prepare(sc)
    assert pol.policy is None and pol.status == "unsupported"
    assert "state" in pol.message and "noise" in pol.message and "hcc" in pol.message
    assert pol.report.hierarchy == "noise"
    with pytest.raises(UsageError, match="hierarchy 'both'"):
        HCCStateFeedback(hierarchy="both").prepare(sc)


def test_controller_reports_infeasible_without_raising(dipc10):
    t1 = dataclasses.replace(dipc10.stack.tasks[0], sigma_d=1e-9 * np.eye(2))
    sc = build_scenario(dipc10.stack.with_overrides(tasks=(t1, dipc10.stack.tasks[1])), check_floor=False)
    pol = HCCStateFeedback().prepare(sc)
    assert pol.policy is None
    assert pol.status in ("infeasible", "inaccurate", "numerical_error")
    assert "ee" in pol.message
    json.dumps(pol.info)


def test_registry_entry_point():
    cls = registry.load("controllers", "hcc-sf")
    assert cls is HCCStateFeedback and cls.uses_sdp


def test_controller_settings_are_validated_and_time_limit_is_a_status(dipc10):
    with pytest.raises(UsageError, match="unknown setting 'hierachy'"):
        HCCStateFeedback(hierachy="state")
    with pytest.raises(UsageError, match="noise_hierarchy 'exact'"):
        HCCStateFeedback(noise_hierarchy="exact")
    with pytest.raises(UsageError, match="time_limit"):
        HCCStateFeedback(time_limit=-1)
    assert "time_limit" in HCCStateFeedback.ACCEPTED
    pol = HCCStateFeedback(time_limit=1e-6).prepare(dipc10)
    assert pol.policy is None and pol.status == "time_limit"
    pol = HCCStateFeedback(chance="off").prepare(dipc10)
    assert pol.status == "ok" and pol.report.options["chance"] == "off"


def test_goal_targets_feedforward_reaches_the_terminal_means(dipc10):
    """target = "goal": the closed-form mean part steers the linear-model terminal means onto the targets
    (own and preserved tasks), and the batch policy's feedforward reproduces them on the linear model."""
    sc = build_scenario(dipc10.stack.with_overrides(hcc={"target": "goal", "chance": "off"}))
    pol = HCCStateFeedback().prepare(sc)
    assert pol.status == "ok", pol.message
    N = sc.N
    for tk in sc.stack.tasks:
        np.testing.assert_allclose(pol.predictions[tk.name].mean[N, : tk.dim], tk.goal, atol=1e-8)
    problem, traj = linear_monte_carlo(sc, pol.policy, S=2000)
    for i, tk in enumerate(sc.stack.tasks):
        x = problem.levels[i].h_ref[N] + traj[N] @ problem.levels[i].G[N].T
        sd = np.sqrt(np.diag(pol.predictions[tk.name].cov[N]) / x.shape[0])
        z = np.abs(x.mean(axis=0) - pol.predictions[tk.name].mean[N]) / sd
        assert np.all(z < 4.5), z  # |mean error| within 4.5 standard errors (all components)
    assert [lv.checks["mean_status"] for lv in pol.report.levels] == ["ok", "ok"]
    assert all(lv.checks["mean_cost"] > 0 for lv in pol.report.levels)
