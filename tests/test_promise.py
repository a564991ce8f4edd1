"""Issue 9: HCC's covariance promise on the nonlinear plant (curvature terms, iterative HCC, the report runner).

* small noise: every execution mode agrees with the linear-model prediction within the Monte-Carlo interval;
* the second-order covariance term of a curved task map matches Monte-Carlo where the first-order term does not;
* iterative HCC's mechanics (N = 10): iterations run, every re-linearisation is a trajectory of the discrete
  map, the reported ratios are the ones recomputed from the stored rollouts;
* (slow) on the paper scenario iterative HCC improves its first iterate's promise-kept ratio by more than the
  Monte-Carlo interval.
"""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest
from scipy import stats

from hccbench import iteration as it
from hccbench import promise
from hccbench.conic import make_solver
from hccbench.controllers.hcc_iter import HCCIter
from hccbench.errors import UsageError
from hccbench.evaluate import RunRequest, evaluate
from hccbench.hcc import build
from hccbench.hcc import curvature as cv
from hccbench.hcc.history.lifting import build_model
from hccbench.hcc.history.stack import solve_stack
from hccbench.linear_model import concat_rollouts, linear_rollout, linear_task_states
from hccbench.metrics import largest_generalized_eig, run_metrics, unbiased_covariance
from hccbench.policies import HistoryPolicy
from hccbench.results import ControllerRun
from hccbench.robot import TaskMapSpec
from hccbench.scenario import build_scenario
from hccbench.sim import rollout
from hccbench.store import Store
from hccbench.taskfile import resolve_task

ALPHA = 1e-3  # family-wise error rate of every statistical check (Bonferroni inside)


def scaled_stack(name: str, horizon: int, scale: float):
    """A stack with noise, initial covariance and every ``Σ^d`` multiplied by ``scale``."""
    st = resolve_task(name).with_overrides(horizon=horizon)
    return replace(
        st,
        q_cov=st.q_cov * scale,
        W=st.W * scale,
        tasks=tuple(replace(t, sigma_d=t.sigma_d * scale) for t in st.tasks),
    )


def _whitened_checks(pos: np.ndarray, mean: np.ndarray, cov: np.ndarray, m: int) -> tuple[bool, str]:
    """Samples (S, d) against N(mean, cov): per whitened axis, t-interval of the mean contains 0 and the
    chi-square interval of the variance contains 1 (each at level 1 − ALPHA/(2 d m))."""
    S, d = pos.shape
    L = np.linalg.cholesky(cov)
    w = np.linalg.solve(L, (pos - mean).T).T
    a = ALPHA / (2 * d * m)
    for j in range(d):
        x = w[:, j]
        half = stats.t.ppf(1 - a / 2, S - 1) * x.std(ddof=1) / np.sqrt(S)
        if abs(x.mean()) > half:
            return False, f"axis {j}: whitened mean {x.mean():.4f} outside ±{half:.4f}"
        ss = x.var(ddof=1) * (S - 1)
        lo, hi = ss / stats.chi2.ppf(1 - a / 2, S - 1), ss / stats.chi2.ppf(a / 2, S - 1)
        if not lo <= 1.0 <= hi:
            return False, f"axis {j}: whitened variance interval [{lo:.4f}, {hi:.4f}] excludes 1"
    return True, ""


# ================================================================================================ small noise
@pytest.fixture(scope="module")
def small():
    """The paper stack at N = 10 with noise, Σ_q0 and Σ^d scaled by 1e-3 (chance constraints on)."""
    return build_scenario(scaled_stack("dipc_paper", 10, 1e-3))


def test_small_noise_every_execution_agrees_with_the_linear_prediction(small) -> None:
    # at 1e-3 the nonlinear plant is linear to within the Monte-Carlo interval for every realisation
    # (measured at 1e-2: the history solution's end effector is still 1.27x its prediction, the per-stage one 1.02x)
    sc = small
    solver = make_solver("clarabel")
    model = build_model(build.problem(sc))
    sol = solve_stack(model, solver)
    assert sol.ok, sol.message
    policies = {ex: (HistoryPolicy(model, sol, ex), sol.predictions()) for ex in ("reconstruction", "markov")}
    eps, _, _ = it.base_radii(sc)
    bounds = [t.sigma_d for t in sc.stack.tasks]
    fast = it.solve_base(
        sc, sc.X_ref, sc.U_ref, bounds, eps, sc.terminal_targets(), solver, it.IterSettings(base="hcc-fast")
    )
    assert fast.status == "ok", fast.message
    policies["hcc-fast"] = (fast.policy, fast.predictions)
    bank = sc.bank(11, 4000)
    X0 = sc.initial_states(bank)
    for label, (pol, pred) in policies.items():
        ro = rollout(sc.plant, pol, X0, bank, sc.N)
        assert not ro.diverged.any()
        states = sc.task_states(ro.X)
        for i, tk in enumerate(sc.stack.tasks):
            d = tk.dim
            p = pred[tk.name]
            ok, msg = _whitened_checks(
                states[i][:, -1, :d], p.mean[-1, :d], p.cov[-1, :d, :d], len(policies) * len(sc.stack.tasks)
            )
            assert ok, f"{label}, task {tk.name}: {msg}"


def test_linear_rollout_reproduces_the_linear_prediction(small) -> None:
    # the report's "linear" column: the policy on the linear model (S-2) with the linearised outputs (S-3)
    sc = build_scenario(resolve_task("dipc_paper").with_overrides(horizon=10))
    model = build_model(build.problem(sc))
    sol = solve_stack(model, make_solver("clarabel"))
    pol = HistoryPolicy(model, sol, "reconstruction")
    bank = sc.bank(5, 30)
    ro = linear_rollout(sc.plant, pol, model.x_ref, model.u_ref, sc.initial_states(bank), bank)
    zeta = np.concatenate([bank.zeta0, bank.xi.reshape(30, -1)], axis=1)
    exact = model.x_ref.ravel() + sol.loop.state_mean() + zeta @ sol.loop.state_factor().T
    assert np.allclose(ro.X.reshape(30, -1), exact, atol=1e-9)  # sample-wise, reconstruction is exact there
    ts = linear_task_states(sc, model.x_ref, ro.X)
    for i, tm in enumerate(model.levels):
        lin = tm.h_ref[None] + np.einsum("tij,stj->sti", tm.G, ro.X - model.x_ref[None])
        assert np.allclose(ts[i], lin)


# ================================================================================================ curvature
def _dipc_ee_hessians(q: np.ndarray) -> np.ndarray:
    """Closed-form Hessians of the DIPC EE (x, height): x_c + l sinθ1 + l sin(θ1+θ2), l cosθ1 + l cos(θ1+θ2)."""
    _, t1, t2 = q
    s1, c1, s12, c12 = np.sin(t1), np.cos(t1), np.sin(t1 + t2), np.cos(t1 + t2)
    Hx = np.array([[0, 0, 0], [0, -s1 - s12, -s12], [0, -s12, -s12]])
    Hz = np.array([[0, 0, 0], [0, -c1 - c12, -c12], [0, -c12, -c12]])
    return np.stack([Hx, Hz])


@pytest.fixture(scope="module")
def dipc():
    from hccbench import registry

    return registry.load("robots", "dipc")()


EE = TaskMapSpec("frame", "ee", (0, 2))


def test_hessians_by_finite_differences_match_the_closed_form(dipc) -> None:
    for q in (np.array([0.3, 1.0472, -0.5236]), np.array([-1.0, 0.2, 0.05])):
        H = cv.task_hessians(dipc, q, EE)
        assert np.allclose(H, _dipc_ee_hessians(q), atol=1e-7)
        assert np.allclose(H, np.swapaxes(H, 1, 2))


def test_second_order_terms_of_an_exact_quadratic_map() -> None:
    # for g(q) = J δ + ½ δᵀ H δ and Gaussian δ the second-order moments are exact (Isserlis)
    rng = np.random.default_rng(3)
    n = 4
    H = rng.standard_normal((2, n, n))
    H = 0.5 * (H + np.swapaxes(H, 1, 2))
    A = rng.standard_normal((n, n))
    Sig = A @ A.T / n
    d = rng.multivariate_normal(np.zeros(n), Sig, size=400_000)
    quad = 0.5 * np.einsum("si,aij,sj->sa", d, H, d)
    C = cv.second_order_cov_term(H, Sig)
    assert np.all(np.linalg.eigvalsh(C) >= -1e-12)  # PSD by construction
    se = np.sqrt(np.diag(C) * 2 / d.shape[0]) * 3  # rough 3-sigma of a variance estimate (kurtosis ~3)
    assert np.allclose(np.cov(quad.T), C, atol=4 * se.max())
    assert np.allclose(quad.mean(axis=0), cv.second_order_mean_shift(H, Sig), atol=4 * np.sqrt(np.diag(C) / 4e5).max())


def test_second_order_covariance_matches_monte_carlo_on_the_dipc_end_effector(dipc) -> None:
    # near the stretched arm with a large elbow spread the first-order term misses the task covariance
    # (the EE height barely moves to first order), the second-order term matches the Monte-Carlo estimate
    mu = np.array([0.0, 0.05, 0.02])
    Sig = np.diag([1e-4, 0.01, 0.09])  # σ = 0.01 m, 0.1 rad, 0.3 rad
    m2, C1, C2 = cv.second_order_task_moments(dipc, EE, mu, Sig)
    rng = np.random.default_rng(0)
    q = rng.multivariate_normal(mu, Sig, size=40_000)
    g = np.stack([dipc.task_value(x, EE) for x in q])
    C_mc = unbiased_covariance(g)
    first = largest_generalized_eig(C_mc, C1)  # how much the first order under-predicts
    second = largest_generalized_eig(C_mc, C1 + C2), 1.0 / largest_generalized_eig(C1 + C2, C_mc)
    assert first > 1.5, first
    # the residual (third/fourth-order terms and Monte-Carlo noise) is a few per cent, far below the miss
    assert 0.9 < second[1] <= second[0] < 1.1, second
    assert np.allclose(g.mean(axis=0), m2, atol=0.01)
    m_u, C_u = cv.unscented_task_moments(dipc, EE, mu, Sig)
    assert largest_generalized_eig(C_mc, C_u) < first  # the sigma points see the curvature too
    assert np.allclose(m_u, m2, atol=0.01)


def test_tightened_bound_is_pd_and_subtracts_the_excess() -> None:
    Sd = np.diag([0.02, 0.01])
    E = np.array([[0.004, 0.001], [0.001, 0.003]])
    B = cv.tightened_bound(Sd, E)
    assert np.allclose(B, Sd - E)  # excess below the bound: exact subtraction
    B2 = cv.tightened_bound(Sd, 2 * Sd, floor=0.1)
    assert np.allclose(B2, 0.1 * Sd)  # excess beyond the bound: clipped at the floor, still PD
    B3 = cv.tightened_bound(Sd, -E)
    assert np.allclose(B3, Sd)  # a negative excess never loosens


# ================================================================================================ iteration
@pytest.fixture(scope="module")
def iterated():
    """Iterative HCC on the paper stack at N = 10 (history base, markov execution), forced to iterate."""
    sc = build_scenario(resolve_task("dipc_paper").with_overrides(horizon=10))
    s = it.IterSettings(
        base="hcc", execution="markov", iterations=3, accept=0.05, tol=0.0, samples=200, terminal_chance="stack"
    )
    return sc, it.iterate(sc, make_solver("clarabel"), s)


def test_iterations_run_and_relinearisations_satisfy_the_discrete_map(iterated) -> None:
    sc, res = iterated
    assert res.status == "ok", res.message
    assert len(res.iterates) >= 2
    assert np.array_equal(res.iterates[0].X, sc.X_ref)
    for k, itr in enumerate(res.iterates):
        assert itr.index == k
        assert it.map_residual(sc.plant, itr.X, itr.U) <= 1e-12
        assert np.allclose(itr.X[0], sc.x0_mean)
        for b, t in zip(itr.bounds, sc.stack.tasks, strict=True):
            assert np.all(np.linalg.eigvalsh(b) > 0)
            assert np.all(np.linalg.eigvalsh(t.sigma_d - b) >= -1e-12)  # corrections only tighten
    X1 = res.iterates[1].X
    assert np.abs(X1 - sc.X_ref).max() > 1e-3  # re-linearised about the closed-loop mean
    # the tracked trajectory stays inside the Monte-Carlo spread around the mean it was built from, where
    # the open-loop replay of the mean torques leaves it (the upright DIPC is unstable)
    ro0 = res.iterates[0].rollouts
    Xm, Um = it.closed_loop_mean(ro0)
    sd = ro0.X.std(axis=0)
    assert np.all(np.abs(X1 - Xm) <= sd + 1e-9)
    Xo, _ = it.tracking_rollout(sc.plant, sc.x0_mean, Xm, Um, None)
    assert np.abs(Xo - Xm).max() > np.abs(X1 - Xm).max()


def test_tracking_with_the_policys_own_affine_gain_returns_its_linearisation(iterated) -> None:
    # why the tracking gain is a separate TV-LQR: the Monte-Carlo mean torque of an affine policy is the policy
    # at the mean state, so tracking with that policy's gain replays its noise-free loop = the old trajectory
    sc, res = iterated
    i0 = res.iterates[0]
    Xm, Um = it.closed_loop_mean(i0.rollouts)
    K, k = i0.solution.raw[1].markov_gains()
    assert np.abs(k).max() < 1e-9  # zero feedforward (terminal targets of the reference)
    X, _ = it.tracking_rollout(sc.plant, sc.x0_mean, Xm, Um, K)
    assert np.allclose(X, sc.X_ref, atol=1e-8)


def test_reported_ratios_are_recomputed_from_the_stored_rollouts(iterated) -> None:
    sc, res = iterated
    info = res.info()
    assert info["iterations"] == len(res.iterates) and len(info["solve_times"]) == len(res.iterates)
    for itr, reported in zip(res.iterates, info["promise_per_iteration"], strict=True):
        keep = ~itr.rollouts.diverged
        states = sc.task_states(itr.rollouts.X[keep])
        for i, tk in enumerate(sc.stack.tasks):
            C = unbiased_covariance(states[i][:, -1, : tk.dim])
            assert reported[i] == pytest.approx(float(largest_generalized_eig(C, tk.sigma_d)), rel=1e-12)
    worst = [itr.measurement.worst for itr in res.iterates]
    assert res.best == int(np.argmin(worst)) or res.stop == "accepted"


def test_tracking_rollout_open_and_closed_loop() -> None:
    sc = build_scenario(resolve_task("dipc_paper").with_overrides(horizon=10))
    X, U = it.tracking_rollout(sc.plant, sc.x0_mean, sc.X_ref, sc.U_ref, None)
    assert np.allclose(X, sc.X_ref, atol=1e-10) and np.allclose(U, sc.U_ref)  # replaying the reference
    K = np.zeros((10, 3, 6))
    X2, U2 = it.tracking_rollout(sc.plant, sc.x0_mean, sc.X_ref + 0.1, sc.U_ref, K)
    assert np.allclose(X2, X)
    assert it.map_residual(sc.plant, X2, U2) <= 1e-12


def test_hcc_iter_plugin_settings_and_policy() -> None:
    with pytest.raises(UsageError, match="base 'nope' is not one of hcc, hcc-sf, hcc-fast"):
        HCCIter(base="nope")
    with pytest.raises(UsageError, match="unknown setting 'foo'"):
        HCCIter(foo=1)
    with pytest.raises(UsageError, match="contradicts"):
        HCCIter(curvature=True, correction="empirical")
    with pytest.raises(UsageError, match="iterations must be an integer >= 1"):
        HCCIter(iterations=0)
    assert HCCIter(curvature=True).iter_settings.correction == "curvature"
    sc = build_scenario(resolve_task("dipc_paper").with_overrides(horizon=10))
    pol = HCCIter(samples=100, iterations=2).prepare(sc, make_solver("clarabel"))
    assert pol.status == "ok", pol.message
    assert set(pol.predictions) == {t.name for t in sc.stack.tasks}
    info = pol.report.details["iteration"]
    assert info["iterations"] in (1, 2) and 0 <= info["chosen"] < info["iterations"]
    assert len(info["promise_per_iteration"]) == info["iterations"]
    assert info["base"] == "hcc-fast" and pol.report.formulation == "hcc-iter" and pol.report.levels


def test_pooled_comparison_is_the_metrics_of_the_concatenated_banks() -> None:
    """evaluate(pool=(0, 1)) equals run_metrics of the two banks' rollouts concatenated, computed here."""
    st = resolve_task("dipc_paper").with_overrides(horizon=10)
    sc = build_scenario(st)
    lab, s = "hcc-fast", {"hierarchy": "state"}
    comp = evaluate(st, 0, 20, [RunRequest(lab, lab, "clarabel", s)], pool=(0, 1), linear_model=True, scenario=sc)
    m = comp.metrics[lab]
    from hccbench.evaluate import prepare

    pol, _ = prepare(sc, lab, "clarabel", s)
    banks = [sc.bank(k, 20) for k in (0, 1)]
    ros = [rollout(sc.sim_plant, pol.policy, sc.initial_states(b), b, sc.N, sc.torque_limit) for b in banks]
    run = ControllerRun(lab, lab, "clarabel", "ok", rollouts=concat_rollouts(ros))
    ref = run_metrics(sc, run)
    assert m["samples"] == 40
    for t in ("ee", "cart"):
        assert m[f"{t}.promise"] == ref[f"{t}.promise"] and m[f"{t}.promise.ci"] == ref[f"{t}.promise.ci"]
        assert m[f"{t}.chance"] == ref[f"{t}.chance"]
        seeds = [
            float(largest_generalized_eig(unbiased_covariance(sc.task_states(r.X)[i][:, -1, : tk.dim]), tk.sigma_d))
            for r in ros
            for i, tk in enumerate(sc.stack.tasks)
            if tk.name == t
        ]
        assert m[f"{t}.promise_seeds"] == seeds
    # the linear-model ratio is the one of the linearised outputs of the linear rollouts, recomputed here
    X_lin, U_lin = pol.policy.X_ref, pol.policy.U_ref
    lin = concat_rollouts([linear_rollout(sc.plant, pol.policy, X_lin, U_lin, sc.initial_states(b), b) for b in banks])
    ts = linear_task_states(sc, X_lin, lin.X)
    for i, tk in enumerate(sc.stack.tasks):
        lam = float(largest_generalized_eig(unbiased_covariance(ts[i][:, -1, : tk.dim]), tk.sigma_d))
        assert m[f"{tk.name}.lin_promise"] == pytest.approx(lam, rel=1e-12)
        lo, hi = m[f"{tk.name}.lin_promise.ci"]
        assert lo <= lam <= hi


def test_promise_study_through_the_harness(tmp_path) -> None:
    """The wrapper runs the suite into a store and renders the report; the numbers are the store's."""
    out, store_dir = tmp_path / "out", tmp_path / "store"
    argv = ["--scenarios", "dipc_paper", "--variants", "hcc-fast", "--samples", "20", "--jobs", "1"]
    argv += ["--store", str(store_dir), "--out", str(out), "--allow-dirty", "--quiet"]
    assert promise.main(argv) == 0
    data = json.loads((out / "promise.json").read_text())
    (cell,) = data["cells"]
    assert cell["status"] == "ok" and cell["samples"] == 40 and cell["variant"] == "hcc-fast"
    with Store(store_dir) as st:
        (stored,) = [c for c in st.cells() if c["label"] == "hcc-fast"]
        term = st.terminal(stored["cell_key"])
    sc = build_scenario(resolve_task("dipc_paper"))
    for tk in sc.stack.tasks:
        r = cell["tasks"][tk.name]
        lam = float(largest_generalized_eig(unbiased_covariance(term[tk.name]), tk.sigma_d))
        assert r["promise"] == pytest.approx(lam, rel=1e-12)  # pooled runs = both seeds' terminal samples
        assert len(r["promise_seeds"]) == 2 and r["promise_ci"][0] <= r["promise"] <= r["promise_ci"][1]
        assert r["chance_constrained_stage"] in range(1, sc.N)  # hcc-fast: no terminal chance on the DIPC stack
    text = (out / "README.md").read_text()
    assert "dipc_paper, N = 30" in text and "hcc-fast" in text and "promise.png" in text
    assert promise.main(["--variants", "nope", "--allow-dirty", "--render-only"]) == 2


# ================================================================================================ slow
@pytest.mark.slow
def test_iterative_hcc_improves_the_paper_scenario_beyond_the_monte_carlo_interval() -> None:
    # the paper's hcc (history feedback, disturbance reconstruction) at N = 30, evaluated on a bank that the
    # iteration never saw: the final iterate's end-effector ratio is below the first's by more than both CIs
    sc = build_scenario(resolve_task("dipc_paper"))
    s = it.IterSettings(base="hcc", execution="reconstruction", null_level=0.0, terminal_chance="stack")
    res = it.iterate(sc, make_solver("clarabel"), s)
    assert res.status == "ok" and res.best > 0, res.info()
    bank = sc.bank(0, 1000)
    X0 = sc.initial_states(bank)
    rng = np.random.default_rng(0)
    idx = rng.integers(0, 1000, size=(1000, 1000))
    out = []
    for itr in (res.iterates[0], res.chosen):
        ro = rollout(sc.plant, itr.solution.policy, X0, bank, sc.N)
        pos = sc.task_states(ro.X)[0][:, -1, :2]
        sd = sc.stack.tasks[0].sigma_d
        boot = []
        for b in idx:
            boot.append(largest_generalized_eig(unbiased_covariance(pos[b]), sd))
        out.append((largest_generalized_eig(unbiased_covariance(pos), sd), np.quantile(boot, [0.025, 0.975])))
    (r0, ci0), (r1, ci1) = out
    assert r0 - r1 > (ci0[1] - ci0[0]) / 2 + (ci1[1] - ci1[0]) / 2, out
