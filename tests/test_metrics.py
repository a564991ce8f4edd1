"""Monte-Carlo metrics (docs/method.md 7): known answers on synthetic samples, and interval coverage."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy import stats

from hccbench.controller import TaskPrediction
from hccbench.hcc.chi import chance_radii
from hccbench.metrics import (
    axis_names,
    chance_satisfaction,
    chi2_interval,
    clopper_pearson,
    compute_metrics,
    largest_generalized_eig,
    normalised_errors,
    t_interval,
)
from hccbench.results import ControllerRun
from hccbench.robot import TaskMapSpec
from hccbench.scenario import build_scenario
from hccbench.sim import Rollouts
from hccbench.taskfile import resolve_task

N = 3


@pytest.fixture(scope="module")
def sc():
    """DIPC paper stack, N = 3: tasks ee (x, z; Σ^d = diag(0.02, 0.01)) and cart (q0; Σ^d = 0.02)."""
    return build_scenario(resolve_task("dipc_paper").with_overrides(horizon=N))


def make_run(label, states, diverged=None, clipped=None, predictions=None, info=None):
    S = states[0].shape[0]
    ro = Rollouts(
        np.zeros((S, N + 1, 6)),
        np.zeros((S, N, 3)),
        np.zeros(S, bool) if diverged is None else diverged,
        np.zeros((S, N), int) if clipped is None else clipped,
    )
    return ControllerRun(
        label,
        "synthetic",
        "",
        "ok",
        rollouts=ro,
        task_states=states,
        predictions=predictions or {},
        info=info or {},
    )


def gaussian_states(rng, S, mu, L, d):
    """(S, N+1, d) task states whose positions (first len(mu) entries) are N(mu, L Lᵀ) at every stage."""
    x = rng.standard_normal((S, N + 1, d))
    ni = len(mu)
    x[..., :ni] = mu + x[..., :ni] @ L.T
    return x


def exact_cov_samples(rng, S, mu, cov):
    """Samples whose sample mean is exactly mu and unbiased covariance exactly cov."""
    z = rng.standard_normal((S, len(mu)))
    z -= z.mean(axis=0)
    c = z.T @ z / (S - 1)
    T = np.linalg.cholesky(cov) @ np.linalg.inv(np.linalg.cholesky(c))
    return mu + z @ T.T


def states_with_terminal(rng, S, terminal, d):
    x = rng.standard_normal((S, N + 1, d))
    x[:, -1, : terminal.shape[1]] = terminal
    return x


# ----------------------------------------------------------------------------------------- pure functions
def test_axis_names():
    assert axis_names(TaskMapSpec("frame", "ee", axes=(0, 2))) == ["x", "z"]
    assert axis_names(TaskMapSpec("com", axes=(1,))) == ["y"]
    assert axis_names(TaskMapSpec("joint", joints=(0, 3))) == ["q0", "q3"]


def test_normalised_errors_full_covariance():
    rng = np.random.default_rng(0)
    A = rng.standard_normal((3, 3))
    sig = A @ A.T + 0.1 * np.eye(3)
    target = rng.standard_normal(3)
    pos = rng.standard_normal((7, 3))
    e = normalised_errors(pos, target, sig)
    d = pos - target
    direct = np.sqrt(np.einsum("si,ij,sj->s", d, np.linalg.inv(sig), d) / 3)
    np.testing.assert_allclose(e, direct, rtol=1e-12)


def test_largest_generalized_eig_is_smallest_dominating_scale():
    rng = np.random.default_rng(1)
    A = rng.standard_normal((3, 3))
    A = A @ A.T
    B = rng.standard_normal((3, 3))
    B = B @ B.T + np.eye(3)
    c = largest_generalized_eig(A, B)
    assert np.linalg.eigvalsh(c * B - A).min() > -1e-10  # A ⪯ c B
    assert np.linalg.eigvalsh(0.999 * c * B - A).min() < 0  # and c is the smallest such
    assert largest_generalized_eig(2.5 * B, B) == pytest.approx(2.5)


def test_exact_intervals_cover_at_nominal_rate():
    """t (mean), chi-square (variance), Clopper-Pearson (fraction): 200 repetitions each; an exact 95 %
    interval covers Bin(200, 0.95) times, which is >= 180 with probability 0.9996, and <= 198 w.p. 0.998."""
    rng = np.random.default_rng(2)
    hits = {"t": 0, "chi2": 0, "cp": 0}
    for _ in range(200):
        x = 1.5 + 0.7 * rng.standard_normal(20)
        lo, hi = t_interval(x)
        hits["t"] += lo <= 1.5 <= hi
        lo, hi = chi2_interval(x)
        hits["chi2"] += lo <= 0.49 <= hi
        k = int(rng.binomial(40, 0.3))
        lo, hi = clopper_pearson(k, 40)
        hits["cp"] += lo <= 0.3 <= hi
    for name, h in hits.items():
        assert h >= 180, (name, h)
    assert hits["t"] <= 198 and hits["chi2"] <= 198  # exact, not vacuously wide


def test_interval_closed_forms():
    x = np.array([1.0, 2.0, 4.0])
    lo, hi = t_interval(x)
    half = stats.t.ppf(0.975, 2) * np.std(x, ddof=1) / np.sqrt(3)
    assert (lo, hi) == pytest.approx((7 / 3 - half, 7 / 3 + half))
    assert clopper_pearson(0, 10)[0] == 0.0 and clopper_pearson(10, 10)[1] == 1.0
    assert clopper_pearson(0, 10)[1] == pytest.approx(1 - 0.025 ** (1 / 10))  # closed form for k = 0
    assert t_interval(np.ones(1)) is None and chi2_interval(np.ones(1)) is None


def test_chance_satisfaction_known_distances():
    """Symmetric pairs ±r u (sample mean exactly 0): the fraction inside ε is the fraction of r ≤ ε."""
    rng = np.random.default_rng(3)
    S, d, eps = 40, 4, 1.0
    x = np.zeros((S, N + 1, d))
    inside = [20, 40, 30, 36]  # runs inside the ball per stage
    for tau, k in enumerate(inside):
        r = np.where(np.arange(S // 2) < k // 2, 0.9 * eps, 1.1 * eps)
        u = rng.standard_normal((S // 2, d))
        u /= np.linalg.norm(u, axis=1, keepdims=True)
        x[: S // 2, tau] = r[:, None] * u
        x[S // 2 :, tau] = -r[:, None] * u
    np.testing.assert_allclose(chance_satisfaction(x, eps), np.array(inside) / S)


def test_chance_satisfaction_gaussian_full_state():
    """Isotropic N(0, σ² I_d): P(‖x − x̄‖ ≤ ε) = F_{χ²_d}(ε² / (σ²(1 − 1/S)))."""
    rng = np.random.default_rng(4)
    S, d, sigma, eps = 4000, 4, 0.8, 2.0
    x = 3.0 + sigma * rng.standard_normal((S, N + 1, d))
    p = stats.chi2.cdf(eps**2 / (sigma**2 * (1 - 1 / S)), d)
    frac = chance_satisfaction(x, eps)
    assert np.all(np.abs(frac - p) < 4 * np.sqrt(p * (1 - p) / S))


# ----------------------------------------------------------------------------------------- compute_metrics
def test_variance_ratio_known_and_paired(sc):
    """Run a = μ + ½ (ref − μ): every variance ratio is exactly 25 %, and so is every PAIRED bootstrap
    replicate, so the interval collapses to [25, 25]. Resampling the two runs independently (no common
    random numbers: different sample sizes) gives a wide interval."""
    rng = np.random.default_rng(5)
    S = 60
    ref = [rng.standard_normal((S, N + 1, 4)) + 1.0, rng.standard_normal((S, N + 1, 2)) + 6.0]
    a = [1.0 + 0.5 * (ref[0] - 1.0), 6.0 + 0.5 * (ref[1] - 6.0)]
    m = compute_metrics(sc, {"osc": make_run("osc", ref), "a": make_run("a", a)}, n_boot=200)
    for key in ("ee.var_ratio_x", "ee.var_ratio_z", "cart.var_ratio_q0"):
        assert m["a"][key] == pytest.approx(25.0, rel=1e-12)
        assert m["a"][key + ".ci"] == pytest.approx([25.0, 25.0], rel=1e-12)
        assert m["a"][key + ".ci_method"] == "bootstrap-percentile-paired"
        assert m["osc"][key] == pytest.approx(100.0)  # the reference against itself
    assert m["a"]["ee.var_x"] == pytest.approx(0.25 * m["osc"]["ee.var_x"], rel=1e-12)
    # independent resampling (no common random numbers) is much wider
    short = [x[:50] for x in a]
    mi = compute_metrics(sc, {"osc": make_run("osc", ref), "a": make_run("a", short)}, n_boot=200)["a"]
    assert mi["ee.var_ratio_x.ci_method"] == "bootstrap-percentile-independent"
    lo, hi = mi["ee.var_ratio_x.ci"]
    assert hi - lo > 10.0 and lo < mi["ee.var_ratio_x"] < hi


def test_hierarchy_violation_known(sc):
    """Task 1 (ee) errors alternate 1 and 4, task 2 (cart) errors are always 2 (in units of Σ^d):
    HV_frac = 1/2, E e_1 = 2.5 > E e_2 = 2 ⇒ HV_mean = 1, hv_diff = 0.5."""
    S = 40
    rng = np.random.default_rng(6)
    tgt = sc.terminal_targets()
    s_ee = np.sqrt(np.diag(sc.stack.tasks[0].sigma_d))
    s_cart = np.sqrt(sc.stack.tasks[1].sigma_d[0, 0])
    e1 = np.where(np.arange(S) % 2 == 0, 1.0, 4.0)
    ang = rng.uniform(0, 2 * np.pi, S)
    # e² = (d_x²/σ_x + d_z²/σ_z)/2: a point on the ellipse of "radius" √2 e
    ee_pos = tgt[0] + np.sqrt(2) * e1[:, None] * np.stack([np.cos(ang), np.sin(ang)], 1) * s_ee
    cart_pos = tgt[1] + 2.0 * s_cart * np.where(rng.random(S) < 0.5, -1.0, 1.0)[:, None]
    states = [states_with_terminal(rng, S, ee_pos, 4), states_with_terminal(rng, S, cart_pos, 2)]
    m = compute_metrics(sc, {"x": make_run("x", states)}, reference=None)["x"]
    assert m["ee.e_mean"] == pytest.approx(2.5)
    assert m["cart.e_mean"] == pytest.approx(2.0)
    assert m["hv_frac.ee>cart"] == 0.5
    assert m["hv_frac.ee>cart.ci"] == pytest.approx(list(clopper_pearson(20, 40)))
    assert m["hv_mean.ee>cart"] == 1
    assert m["hv_diff.ee>cart"] == pytest.approx(0.5)
    lo, hi = m["hv_diff.ee>cart.ci"]
    half = stats.t.ppf(0.975, S - 1) * np.std(e1 - 2.0, ddof=1) / np.sqrt(S)
    assert (lo, hi) == pytest.approx((0.5 - half, 0.5 + half))
    assert "ee.var_ratio_x" not in m  # reference=None: no ratio keys


def test_promise_cov_eig_and_predictions_known(sc):
    """Samples with an exactly prescribed sample covariance Σ̂: promise = λ_max(Σ̂, Σ^d), cov_eig =
    eig(Σ̂ − Σ^d); with the prediction Σ_pred = Σ̂ the MC/prediction ratio is exactly 1."""
    rng = np.random.default_rng(7)
    S = 30
    task = sc.stack.tasks[0]
    cov = np.array([[0.03, 0.01], [0.01, 0.008]])
    mu = np.array([4.6, -0.1])
    pos = exact_cov_samples(rng, S, mu, cov)
    cart = exact_cov_samples(rng, S, np.array([6.0]), np.array([[0.01]]))
    pred_cov = np.zeros((N + 1, 4, 4))
    pred_cov[-1, :2, :2] = cov
    pred_cov[-1, 2:, 2:] = np.eye(2)
    pred_mean = np.zeros((N + 1, 4))
    pred_mean[-1, :2] = [4.5, 0.0]
    preds = {"ee": TaskPrediction(pred_mean, pred_cov)}
    states = [states_with_terminal(rng, S, pos, 4), states_with_terminal(rng, S, cart, 2)]
    m = compute_metrics(sc, {"h": make_run("h", states, predictions=preds)}, reference=None)["h"]
    assert m["ee.mean_x"] == pytest.approx(4.6) and m["ee.mean_z"] == pytest.approx(-0.1)
    assert m["ee.l2_goal"] == pytest.approx(np.hypot(4.6 - 4.5, -0.1 - 0.0))
    assert m["ee.l2_target"] == pytest.approx(np.linalg.norm(mu - sc.terminal_targets()[0]))
    assert m["ee.var_x"] == pytest.approx(0.03) and m["ee.var_z"] == pytest.approx(0.008)
    sig = task.sigma_d
    L = np.linalg.cholesky(sig)
    Li = np.linalg.inv(L)
    assert m["ee.promise"] == pytest.approx(np.linalg.eigvalsh(Li @ cov @ Li.T)[-1])
    assert m["ee.cov_eig"] == pytest.approx(list(np.linalg.eigvalsh(cov - sig)))
    assert m["ee.cov_eig_max"] == pytest.approx(np.linalg.eigvalsh(cov - sig)[-1])
    assert m["ee.cov_ok"] is False  # 0.03 > 0.02 on x
    assert len(m["ee.cov_eig.ci"]) == 2 and all(lo <= hi for lo, hi in m["ee.cov_eig.ci"])
    assert m["cart.promise"] == pytest.approx(0.5) and m["cart.cov_ok"] is True
    assert m["ee.promise_pred"] == pytest.approx(1.0)
    assert m["ee.pred_promise"] == pytest.approx(m["ee.promise"])
    assert m["ee.pred_mean_x"] == 4.5 and m["ee.pred_var_z"] == pytest.approx(0.008)
    assert "cart.promise_pred" not in m  # no prediction for that task
    lo, hi = m["ee.promise.ci"]
    assert lo < m["ee.promise"] < hi


def test_chance_keys_use_stack_radii(sc):
    rng = np.random.default_rng(8)
    S = 50
    states = [rng.standard_normal((S, N + 1, 4)), rng.standard_normal((S, N + 1, 2))]
    m = compute_metrics(sc, {"x": make_run("x", states)}, reference=None)["x"]
    radii = chance_radii([0.99, 0.99], [4, 2])
    assert m["ee.chance_eps"] == pytest.approx(radii[0]) and m["cart.chance_eps"] == pytest.approx(radii[1])
    assert radii[1] == radii[0]  # nested: ε_2 = max(χ_2^{-1}(0.99), ε_1)
    for t, x in (("ee", states[0]), ("cart", states[1])):
        frac = chance_satisfaction(x, m[f"{t}.chance_eps"])[1:]
        assert m[f"{t}.chance"] == pytest.approx(list(frac))
        assert m[f"{t}.chance_min"] == frac.min()
        assert m[f"{t}.chance_min_stage"] == int(np.argmin(frac)) + 1
        k = int(round(frac.min() * S))
        assert m[f"{t}.chance_min.ci"] == pytest.approx(list(clopper_pearson(k, S)))
        assert m[f"{t}.chance_ok"] == (frac.min() >= 0.99)


def test_diverged_runs_are_excluded_and_clipping_counted(sc):
    rng = np.random.default_rng(9)
    S = 30
    states = [rng.standard_normal((S, N + 1, 4)) + 4.0, rng.standard_normal((S, N + 1, 2)) + 6.0]
    clipped = np.zeros((S, N), int)
    clean = compute_metrics(sc, {"r": make_run("r", states, clipped=clipped)}, reference=None)["r"]
    bad = [np.concatenate([x, np.full((3,) + x.shape[1:], 1e6)]) for x in states]
    div = np.r_[np.zeros(S, bool), np.ones(3, bool)]
    clip2 = np.zeros((S + 3, N), int)
    clip2[0, 1] = 2
    clip2[5] = 1
    clip2[S + 1, 0] = 3  # a diverged run that clipped: counted (clipping is over all runs)
    dirty = compute_metrics(sc, {"r": make_run("r", bad, div, clip2)}, reference=None)["r"]
    assert dirty["samples"] == S + 3 and dirty["used"] == S and dirty["diverged"] == 3
    assert dirty["diverged_frac"] == pytest.approx(3 / (S + 3))
    assert dirty["diverged_frac.ci"] == pytest.approx(list(clopper_pearson(3, S + 3)))
    assert dirty["clip_events"] == 2 + N + 3 and dirty["clip_runs"] == 3 and dirty["clip_max"] == N
    assert dirty["clip_mean"] == pytest.approx((2 + N + 3) / (S + 3))
    skip = {"samples", "diverged", "diverged_frac", "diverged_frac.ci"} | {k for k in clean if k.startswith("clip_")}
    for k, v in clean.items():
        if k not in skip:
            assert dirty[k] == v, k  # bitwise: same runs, same resampling indices


def test_failed_runs_noise_free_runs_and_json(sc):
    rng = np.random.default_rng(10)
    one = [rng.standard_normal((1, N + 1, 4)), rng.standard_normal((1, N + 1, 2))]
    many = [rng.standard_normal((20, N + 1, 4)), rng.standard_normal((20, N + 1, 2))]
    failed = ControllerRun("hcc[x]", "hcc", "x", "infeasible", message="task 1 SDP infeasible")
    runs = [make_run("osc w/o", one), make_run("osc", many), failed]
    m = compute_metrics(sc, runs)  # a list is keyed by label
    assert list(m) == ["osc w/o", "osc", "hcc[x]"]
    assert m["hcc[x]"] == {"status": "infeasible", "message": "task 1 SDP infeasible"}
    assert m["osc w/o"]["ee.var_x"] is None and m["osc w/o"]["ee.var_ratio_x"] is None
    assert m["osc w/o"]["ee.mean_x.ci"] is None
    json.dumps(m, allow_nan=False)  # no NaN anywhere

    def plain(v):
        if isinstance(v, list):
            return all(plain(x) for x in v)
        return v is None or type(v) in (bool, int, float, str)

    for label, d in m.items():
        for k, v in d.items():
            assert plain(v), (label, k, type(v))  # JSON-ready Python types, no numpy scalars
    # reference missing: ratio keys present but None
    m2 = compute_metrics(sc, runs[1:2], reference="nope")
    assert m2["osc"]["ee.var_ratio_x"] is None


def test_bootstrap_intervals_cover(sc):
    """Percentile-bootstrap intervals (paired variance ratio, L2 error, promise-kept ratio, largest excess
    eigenvalue) against the true values of Gaussian samples, S = 100 runs, 150 repetitions.

    The percentile bootstrap is approximate: at S = 100 these statistics cover 0.91-0.95 instead of 0.95
    (measured over 1000 repetitions: promise 0.91-0.92, paired variance ratio 0.94, L2 0.94-0.95), so the
    bound is 128/150 = 0.853 (Bin(150, 0.91) >= 128 with probability 0.99)."""
    rng = np.random.default_rng(11)
    S, reps = 100, 150
    mu = {"ee": np.array([4.7, 0.1]), "cart": np.array([6.5])}
    cov = {"ee": np.array([[0.03, 0.01], [0.01, 0.015]]), "cart": np.array([[0.05]])}
    cov_ref = {"ee": np.diag([0.06, 0.04]), "cart": np.array([[0.08]])}
    truth = {}
    for t in sc.stack.tasks:
        c, sig = cov[t.name], t.sigma_d
        truth[f"{t.name}.l2_goal"] = np.linalg.norm(mu[t.name] - t.goal)
        truth[f"{t.name}.promise"] = largest_generalized_eig(c, sig)
        truth[f"{t.name}.cov_eig_max"] = np.linalg.eigvalsh(c - sig)[-1]
        for a, ax in enumerate(axis_names(t.map)):
            truth[f"{t.name}.var_ratio_{ax}"] = 100 * c[a, a] / cov_ref[t.name][a, a]
    hits = dict.fromkeys(truth, 0)
    for r in range(reps):
        a_states, r_states = [], []
        for t in sc.stack.tasks:
            d, ni = 2 * t.dim, t.dim
            z = rng.standard_normal((S, N + 1, d))
            w = rng.standard_normal((S, N + 1, d))
            xa, xr = z.copy(), 0.6 * z + 0.8 * w  # correlated runs (as with common random numbers)
            xa[..., :ni] = mu[t.name] + z[..., :ni] @ np.linalg.cholesky(cov[t.name]).T
            xr[..., :ni] = mu[t.name] + xr[..., :ni] @ np.linalg.cholesky(cov_ref[t.name]).T
            a_states.append(xa)
            r_states.append(xr)
        m = compute_metrics(sc, {"osc": make_run("osc", r_states), "a": make_run("a", a_states)}, n_boot=300, seed=r)[
            "a"
        ]
        for k, v in truth.items():
            lo, hi = m[k + ".ci"]
            hits[k] += lo <= v <= hi
    for k, h in hits.items():
        assert h >= 128, (k, h / reps)
