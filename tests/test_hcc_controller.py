"""The hcc / cs-weighted controllers: promises kept on the linear model (Monte Carlo), execution, statuses."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest
from scipy import stats

from hccbench import registry
from hccbench.conic import make_solver
from hccbench.controllers.cs_weighted import CSWeighted
from hccbench.controllers.hcc import HCC
from hccbench.errors import UsageError
from hccbench.hcc import build
from hccbench.hcc.history.lifting import HistoryModel, build_model
from hccbench.hcc.history.loop import markov_loop
from hccbench.hcc.history.stack import HCCSolution, HistoryOptions, solve_stack, solve_weighted
from hccbench.hcc.report import SolveReport
from hccbench.policies import HistoryPolicy
from hccbench.scenario import build_scenario
from hccbench.sim import rollout
from hccbench.taskfile import resolve_task

SAMPLES = 4000
ALPHA = 1e-3  # family-wise error rate of each statistical check (Bonferroni inside)


def linear_rollout(model: HistoryModel, policy, zeta0: np.ndarray, xi: np.ndarray) -> np.ndarray:
    """Run a batch policy on the LINEAR stochastic system (S-2) (absolute states, (S, N+1, 2n))."""
    S = zeta0.shape[0]
    lm = model.model
    X = np.empty((S, model.N + 1, 2 * model.n))
    X[:, 0] = model.x_ref[0] + lm.mu0 + zeta0 @ lm.S0.T
    policy.reset(X[:, 0].copy())
    for k in range(model.N):
        U = policy.act(k, X[:, k])
        dx, du = X[:, k] - model.x_ref[k], U - model.u_ref[k]
        Xn = model.x_ref[k + 1] + dx @ lm.A[k].T + du @ lm.B[k].T + xi[:, k] @ lm.noise_factor(k).T
        policy.observe(k, X[:, k], U, Xn)
        X[:, k + 1] = Xn
    return X


def _solved(sc):
    m = build_model(build.problem(sc))
    sol = solve_stack(m, make_solver("clarabel"))
    assert sol.ok, sol.message
    rng = np.random.default_rng(2024)
    zeta0 = rng.standard_normal((SAMPLES, m.r0))
    xi = rng.standard_normal((SAMPLES, m.N, m.nw))
    return sc, m, sol, zeta0, xi


@pytest.fixture(scope="module")
def paper10():
    """The paper stack at N = 10 with chance constraints on (lmax, full task state)."""
    return _solved(build_scenario(resolve_task("dipc_paper").with_overrides(horizon=10)))


@pytest.fixture(scope="module")
def single10(paper10):
    """Task 1 alone (chance on), along the same reference: its optimum is Markov (docs/method.md §8.1)."""
    sc = paper10[0]
    stack = sc.stack.with_overrides(tasks=sc.stack.tasks[:1], damping=sc.stack.damping[:1])
    return _solved(replace(sc, stack=stack))


def task_states(m: HistoryModel, X: np.ndarray, i: int) -> np.ndarray:
    """Linearised task state ``h_i(x^d) + G_i (x − x^d)`` of every sample and stage (S, N+1, d_i)."""
    tm = m.levels[i]
    return tm.h_ref[None] + np.einsum("tij,stj->sti", tm.G, X - m.x_ref[None])


def test_reconstruction_reproduces_the_lifted_model_samplewise(paper10) -> None:
    # on the linear model the reconstructed ζ̂ is the true ζ, so every run equals x^d + x̄ + X ζ exactly
    _, m, sol, zeta0, xi = paper10
    X = linear_rollout(m, HistoryPolicy(m, sol, "reconstruction"), zeta0[:50], xi[:50])
    zeta = np.concatenate([zeta0[:50], xi[:50].reshape(50, -1)], axis=1)
    pred = m.x_ref.ravel() + sol.loop.state_mean() + zeta @ sol.loop.state_factor().T
    assert np.allclose(X.reshape(50, -1), pred, atol=1e-9)
    # Markov realisation: the same runs follow its own exact lifted model (A + B K^M)
    Xm = linear_rollout(m, HistoryPolicy(m, sol, "markov"), zeta0[:50], xi[:50])
    mk = markov_loop(m, sol.loop)
    pred_m = m.x_ref.ravel() + mk.state_mean() + zeta @ mk.state_factor().T
    assert np.allclose(Xm.reshape(50, -1), pred_m, atol=1e-8)


@pytest.mark.parametrize(
    ("case", "execution"), [("paper10", "reconstruction"), ("single10", "reconstruction"), ("single10", "markov")]
)
def test_monte_carlo_on_the_linear_model_keeps_the_promises(case: str, execution: str, request) -> None:
    sc, m, sol, zeta0, xi = request.getfixturevalue(case)
    if execution == "markov":
        # Markov reproduces the history policy iff Cov(δu | δx) = 0: true at a single-task optimum
        assert sol.info["markov_residual_max"] < 1e-5
    X = linear_rollout(m, HistoryPolicy(m, sol, execution), zeta0, xi)
    S, N = SAMPLES, m.N
    preds = sol.predictions()
    targets = sc.terminal_targets()
    n_tests = sum(2 * tm.n_pos for tm in m.levels) * (N + 1)
    z = stats.norm.ppf(1 - ALPHA / (2 * n_tests))
    lo, hi = stats.chi2.ppf([ALPHA / (2 * n_tests), 1 - ALPHA / (2 * n_tests)], S)
    for i, (tm, spec) in enumerate(zip(m.levels, sc.stack.tasks, strict=True)):
        x = task_states(m, X, i)
        mean, cov = preds[tm.name].mean, preds[tm.name].cov
        assert mean.shape == (N + 1, tm.d) and cov.shape == (N + 1, tm.d, tm.d)
        for t in range(1, N + 1):
            # means: z-test per component with the predicted standard deviation
            sd = np.sqrt(np.diag(cov[t]))
            assert np.all(np.abs(x[:, t].mean(axis=0) - mean[t]) <= z * sd / np.sqrt(S))
            # covariances: the variance along every eigenvector u of the prediction, S·uᵀΣ̂u/uᵀΣu ~ χ²_S
            ev, V = np.linalg.eigh(cov[t])
            proj = (x[:, t] - mean[t]) @ V
            stat = (proj**2).sum(axis=0) / ev
            assert np.all((stat >= lo) & (stat <= hi)), (tm.name, t, stat / S)
        # terminal mean = target (exact prediction; the MC mean is covered by the z-test above)
        assert np.allclose(mean[N, : tm.n_pos], targets[i], atol=1e-6)
        # terminal covariance ⪯ Σ^d: λ_max(Σ^d^{-1/2} Σ̂ Σ^d^{-1/2}) <= (1 + √(d/S) + t/√S)², P >= 1 − e^{-t²/2}
        d = tm.n_pos
        ev, V = np.linalg.eigh(spec.sigma_d)
        T = (V / np.sqrt(ev)) @ V.T
        e = (x[:, N, :d] - mean[N, :d]) @ T
        lam = np.linalg.eigvalsh(e.T @ e / S)[-1]
        tt = np.sqrt(2 * np.log(1 / ALPHA))
        assert lam <= (1 + np.sqrt(d / S) + tt / np.sqrt(S)) ** 2
        # chance constraints: P(‖x_τ − μ_τ‖ <= ε) >= η at every stage; Clopper-Pearson upper bound >= η
        eps, eta = tm.chance.eps, spec.eta
        for t in range(1, N):
            k = int((np.linalg.norm(x[:, t] - mean[t], axis=1) <= eps).sum())
            upper = 1.0 if k == S else stats.beta.ppf(1 - ALPHA / (2 * N), k + 1, S - k)
            assert upper >= eta, (tm.name, t, k / S)


def test_noise_free_rollout_on_the_plant_is_the_reference(paper10) -> None:
    sc, m, sol, _, _ = paper10
    for execution in ("reconstruction", "markov"):
        ro = rollout(sc.plant, HistoryPolicy(m, sol, execution), sc.x0_mean[None], None, m.N)
        assert np.allclose(ro.X[0], sc.X_ref, atol=1e-8)
        assert np.allclose(ro.U[0], sc.U_ref, atol=1e-6)


def test_controller_prepare_and_run_on_the_nonlinear_plant() -> None:
    stack = resolve_task("dipc_paper").with_overrides(horizon=10, hcc={"chance": "off"})
    sc = build_scenario(stack)
    assert registry.load("controllers", "hcc") is HCC
    for execution in ("reconstruction", "markov"):
        pol = HCC(execution=execution).prepare(sc, make_solver("clarabel"))
        assert pol.status == "ok", pol.message
        assert set(pol.predictions) == {"ee", "cart"}
        rep = pol.report
        assert rep.options["execution"] == execution and rep.hierarchy == "noise"
        assert [lv.name for lv in rep.levels] == ["ee", "cart"]
        for lv in rep.levels:
            assert lv.ok and lv.objective is not None and lv.iterations > 0 and lv.sizes["n_vars"] > 0
            assert lv.solve_time > 0 and lv.wall_time >= lv.setup_time + lv.solve_time
            assert lv.details["cg_rounds"] >= 1
        assert "higher_terminal_cov_change" in rep.level("cart").checks
        json.dumps(pol.info)
        assert SolveReport.from_json(json.loads(json.dumps(pol.info))) == rep  # one schema, stored and read back
        bank = sc.bank(seed=3, samples=16)
        ro = rollout(sc.plant, pol.policy, sc.initial_states(bank), bank, sc.N)
        assert np.all(np.isfinite(ro.X)) and ro.X.shape == (16, 11, 6)
    # the stack's execution key is the default
    st2 = stack.with_overrides(hcc={"execution": "markov"})
    sc2 = build_scenario(st2)
    assert HCC().prepare(sc2, make_solver("clarabel")).report.options["execution"] == "markov"


def test_failures_are_statuses() -> None:
    stack = resolve_task("dipc_paper").with_overrides(horizon=10, noise_mode="per-step")
    sc = build_scenario(stack, check_floor=False)  # the HCC layer's own floor check, not the scenario's
    pol = HCC(chance="off").prepare(sc, make_solver("clarabel"))
    assert pol.policy is None and pol.status == "infeasible"
    assert "terminal covariance" in pol.message and "task 1 'ee'" in pol.message
    assert pol.report.options["chance"] == "off" and pol.report.levels[0].objective is None
    json.dumps(pol.info)


def test_settings_are_validated() -> None:
    with pytest.raises(UsageError, match="valid: execution, accuracy, time_limit, chance"):
        HCC(horizon=10)
    with pytest.raises(UsageError, match="reconstruction, markov"):
        HCC(execution="feedback")
    with pytest.raises(UsageError, match="low, default, high"):
        HCC(accuracy="extreme")
    with pytest.raises(UsageError, match="lmax, trace, off"):
        CSWeighted(chance="on")
    with pytest.raises(UsageError, match="time_limit"):
        HCC(time_limit=-1)


def weighted_cost(sol: HCCSolution, stack) -> float:
    """Σ_i [Σ_τ E δx_iᵀ R_{x_i} δx_i] + Σ_τ E δuᵀ (Σ_i R_{u_i}) δu of a solution's closed loop."""
    m = sol.model
    Ru = sum(t.Ru for t in stack.tasks)
    J = 0.0
    for i, spec in enumerate(stack.tasks):
        dev = sol.task_mean(i) - m.levels[i].h_ref
        J += sum(np.trace(spec.Rx @ c) + d @ spec.Rx @ d for c, d in zip(sol.task_cov(i), dev, strict=True))
    for t in range(m.N):
        U, ub = sol.torque_factor(t), sol.torque_mean()[t]
        J += np.trace(Ru @ U @ U.T) + ub @ Ru @ ub
    return float(J)


def test_cs_weighted_is_optimal_for_the_summed_cost() -> None:
    stack = resolve_task("dipc_paper").with_overrides(horizon=10, hcc={"chance": "off"})
    sc = build_scenario(stack)
    assert registry.load("controllers", "cs-weighted") is CSWeighted
    pol = CSWeighted().prepare(sc, make_solver("clarabel"))
    assert pol.status == "ok", pol.message
    assert pol.report.hierarchy == "weighted" and set(pol.predictions) == {"ee", "cart"}
    m = build_model(build.problem(sc))
    w = solve_weighted(m, make_solver("clarabel"))
    assert w.ok and w.tasks[0].Z[0].shape == (3, 3)
    for i, spec in enumerate(stack.tasks):
        d = spec.dim
        S = w.task_cov(i)[-1][:d, :d]
        assert np.linalg.eigvalsh(spec.sigma_d - S)[0] >= -1e-8
    assert w.tasks[0].objective == pytest.approx(weighted_cost(w, stack), rel=1e-7)
    # the hierarchical policy is feasible for the weighted problem (all its constraints hold), so it cannot
    # be cheaper in the summed cost
    h = solve_stack(m, make_solver("clarabel"), options=HistoryOptions(hierarchy=stack.hcc.hierarchy))
    assert h.ok
    assert w.tasks[0].objective <= weighted_cost(h, stack) * (1 + 1e-7)
