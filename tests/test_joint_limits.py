"""Joint position limits as chance constraints of the per-stage HCC (issue 12 item 2, docs/method.md §11).

``[limits] joint_limits`` makes :func:`hccbench.hcc.build.problem` impose ``P(q_lo,j ≤ q_{j,τ} ≤ q_hi,j) ≥ η_q`` at
every stage ``τ = 1..N`` and joint with the robot's URDF limits (:mod:`hccbench.hcc.rows`, (R-1)), for every
per-stage HCC; the metrics report the realised per-stage-and-joint satisfaction of every controller.

The SO-101 reach (hcc-fast about 1 s) with its real limits never comes near one (the rows are inactive); with the
upper limit of joint 3 moved (in the real Pinocchio model) to ``max_τ μ_τ + 0.6 z σ_max`` of the unconstrained
solution, that solution leaves the limit with probability about 0.12 > 1 − η at its worst stage, so the limit
binds. Monte Carlo runs the policies on the linearised plant (where the linear-model probabilities are exact) and
is judged with exact binomial (Clopper-Pearson) bounds at a Bonferroni-corrected level: a right formulation fails
with probability below ``ALPHA`` per test.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

from hccbench.controllers.hcc_fast import HCCFast
from hccbench.evaluate import RunRequest, evaluate
from hccbench.hcc import build
from hccbench.hcc.riccati import propagate
from hccbench.hcc.torque import z_two_sided
from hccbench.metrics import PoolCell, PoolTask, axis_names, clopper_pearson, joint_limit_satisfaction, pooled_metrics
from hccbench.scenario import build_scenario
from hccbench.sim import linearize, psd_factor
from hccbench.taskfile import resolve_task

ALPHA = 1e-3  # family-wise error of each Monte-Carlo test (Bonferroni over its stages and joints)
S_LIN = 4000  # linear-model Monte-Carlo runs
ETA = 0.95
JOINT = 3  # SO-101 wrist flex: its reference rises to about 1.0 rad (URDF upper limit 1.66 rad)


def _scenario():
    return build_scenario(resolve_task("so101_reach").with_overrides(joint_limits=True, joint_eta=ETA))


def _exact(sc, pol) -> tuple[np.ndarray, np.ndarray]:
    """Joint means and standard deviations (N+1, n) of a state-feedback policy, propagated on the linear model."""
    lm = build.linear_model(sc)
    K, v = np.asarray(pol.policy.K), np.asarray(pol.policy.v)
    F = lm.A + np.einsum("tab,tbc->tac", lm.B, K)
    m, S = propagate(F, np.einsum("tab,tb->ta", lm.B, v), lm.mu0, lm.Sigma0, lm.D)
    n = sc.robot.n
    return sc.X_ref[:, :n] + m[:, :n], np.sqrt(np.einsum("tjj->tj", S[:, :n, :n]))


def _inside_prob(mu: np.ndarray, sd: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Exact ``P(lo ≤ q ≤ hi)`` of Gaussian joints (T, n)."""
    return stats.norm.cdf((hi - mu) / sd) - stats.norm.cdf((lo - mu) / sd)


def _linear_joints(sc, pol, S: int, seed: int) -> np.ndarray:
    """Joint positions (S, N+1, n) of the policy on the linearised plant along the reference (position noise)."""
    A, B = linearize(sc.plant, sc.X_ref, sc.U_ref)
    bank = sc.bank(seed, S)
    X = sc.initial_states(bank)
    Wh, C = psd_factor(sc.stack.W), sc.plant.C
    policy = pol.policy
    policy.reset(X.copy())
    Xs = [X]
    for k in range(sc.N):
        U = np.asarray(policy.act(k, X), dtype=float)
        w = bank.xi[:, k, : Wh.shape[1]] @ Wh.T
        Xn = sc.X_ref[k + 1] + (X - sc.X_ref[k]) @ A[k].T + (U - sc.U_ref[k]) @ B[k].T + w @ C.T
        policy.observe(k, X, U, Xn)
        Xs.append(Xn)
        X = Xn
    return np.stack(Xs, axis=1)[..., : sc.robot.n]


@pytest.fixture(scope="module")
def solved() -> dict[str, object]:
    """The unconstrained and the joint-limited hcc-fast solutions on the SO-101 with a binding limit."""
    sc = _scenario()
    free = HCCFast(hierarchy="state").prepare(sc)  # real limits: rows present, inactive
    assert free.status == "ok", free.message
    mu, sd = _exact(sc, free)
    hi = sc.robot.model.upperPositionLimit.copy()
    hi[JOINT] = mu[1:, JOINT].max() + 0.6 * z_two_sided(ETA) * sd[1:, JOINT].max()
    sc.robot.model.upperPositionLimit = hi  # the real Pinocchio model, a tighter URDF limit
    bound = HCCFast(hierarchy="state").prepare(sc)
    return {"sc": sc, "free": free, "bound": bound, "free_exact": (mu, sd)}


def test_build_adds_a_chance_row_per_stage_and_limited_joint_only_when_the_stack_asks() -> None:
    sc = _scenario()
    rows = build.problem(sc).rows
    n, N = sc.robot.n, sc.N
    assert len(rows) == N * n  # every SO-101 joint has finite URDF limits; stages 1..N
    assert {b.stage for b in rows} == set(range(1, N + 1))
    b = next(r for r in rows if r.label == f"joint:{JOINT}:7")
    assert b.ref == sc.X_ref[7, JOINT] and b.upper == sc.robot.q_upper[JOINT] and b.lower == sc.robot.q_lower[JOINT]
    np.testing.assert_array_equal(b.row, np.eye(2 * n)[JOINT])
    assert b.z == pytest.approx(stats.norm.ppf(1 - (1 - ETA) / 2))
    # re-linearised (hcc-iter, receding horizon): the rows follow the linearisation, the limits stay
    X = sc.X_ref.copy()
    X[:, :n] += 0.01
    moved = build.problem(sc, X=X, U=sc.U_ref).rows
    assert moved[0].ref == pytest.approx(rows[0].ref + 0.01) and moved[0].upper == rows[0].upper
    off = build_scenario(resolve_task("so101_reach"))  # joint_limits = false in the file
    assert build.problem(off).rows == ()


def test_a_binding_joint_limit_changes_the_hcc_solution_and_holds_exactly(solved: dict) -> None:
    sc, free, bound = solved["sc"], solved["free"], solved["bound"]
    assert bound.status == "ok", bound.message
    lo, hi = sc.robot.q_lower, sc.robot.q_upper
    # without the constraint the policy breaks it: exact probability below η at some stage
    mu0, sd0 = solved["free_exact"]
    assert _inside_prob(mu0[1:], sd0[1:], lo, hi)[:, JOINT].min() < ETA - 0.05
    # with it: every stage and joint meets η exactly on the linear model (the last level uses all the room, κ = 1)
    mu, sd = _exact(sc, bound)
    p = _inside_prob(mu[1:], sd[1:], lo, hi)
    assert p.min() >= ETA * (1 - 1e-6)
    z = z_two_sided(ETA)
    # active: some level's rows are tight at its share κ_i (back-off 1e-7 relative), and the final loop uses
    # at least level 1's share κ_1 = chance_margin² of the room at the worst stage
    ratios = [lv.checks["rows"]["ratio_max"] for lv in bound.report.levels]
    assert max(ratios) == pytest.approx(1.0, abs=1e-5)
    used = np.max(z * sd[1:, JOINT] / (hi[JOINT] - mu[1:, JOINT]))
    assert 0.95**2 * (1 - 1e-5) <= used <= 1 + 1e-6
    last = bound.report.levels[-1].checks["rows"]
    assert last["kept"] and last["count"] == sc.N * sc.robot.n and last["ratio_max_at"].startswith(f"joint:{JOINT}:")
    # the limit costs: level 1 gives up optimality to keep it (its closed loop must already meet it, κ_1 < 1)
    assert bound.report.levels[0].objective > free.report.levels[0].objective * 1.05
    assert free.report.levels[-1].checks["rows"]["ratio_max"] < 0.5  # the real limits were inactive


def test_the_joint_limit_holds_in_linear_monte_carlo_within_a_binomial_bound(solved: dict) -> None:
    sc, free, bound = solved["sc"], solved["free"], solved["bound"]
    lo, hi = sc.robot.q_lower, sc.robot.q_upper
    q = _linear_joints(sc, bound, S_LIN, seed=5)[:, 1:]
    frac = joint_limit_satisfaction(q, lo, hi)  # (N, n)
    mu, sd = _exact(sc, bound)
    pred = _inside_prob(mu[1:], sd[1:], lo, hi)
    a = ALPHA / frac.size
    for (t, j), f in np.ndenumerate(frac):
        k = int(round(f * S_LIN))
        lo_cp, hi_cp = clopper_pearson(k, S_LIN, 1 - a)
        assert hi_cp >= ETA, f"stage {t + 1} joint {j}: P̂ = {f:.4f}, upper bound {hi_cp:.4f} < η"
        assert lo_cp - 1e-12 <= pred[t, j] <= hi_cp + 1e-12, f"stage {t + 1} joint {j}: {f:.4f} vs {pred[t, j]:.4f}"
    # the same test detects the unconstrained policy's violation (power: true P about 0.88 at its worst stage)
    qf = _linear_joints(sc, free, S_LIN, seed=5)[:, 1:]
    ff = joint_limit_satisfaction(qf, lo, hi)[:, JOINT]
    worst = int(round(ff.min() * S_LIN))
    assert clopper_pearson(worst, S_LIN, 1 - a)[1] < ETA


def test_metrics_report_joint_limit_satisfaction_for_every_controller_and_pool_it(solved: dict) -> None:
    import pickle

    sc, bound = solved["sc"], solved["bound"]
    reqs = [RunRequest("hcc-fast", "hcc-fast", "clarabel", {}, policy=pickle.dumps(bound)), RunRequest("hqp", "hqp")]
    cells = []
    for seed in (0, 1):
        comp = evaluate(sc.stack, seed, 24, reqs, scenario=sc)
        runs = {r.label: r for r in comp.runs}
        for lab in ("osc", "hqp", "hcc-fast"):
            m = comp.metrics[lab]
            ro = runs[lab].rollouts
            q = ro.X[~ro.diverged][:, 1:, : sc.robot.n]
            recount = ((q >= sc.robot.q_lower) & (q <= sc.robot.q_upper)).mean(axis=0)
            np.testing.assert_allclose(np.asarray(m["qlim.within"]), recount, rtol=0, atol=1e-15)
            assert m["qlim.within_min"] == recount.min() and m["qlim.eta"] == ETA
            assert m["qlim.ok"] == bool(recount.min() >= ETA)
        cells.append(comp.metrics["hcc-fast"])
    tasks = [PoolTask(t.name, tuple(axis_names(t.map)), t.goal, t.sigma_d, t.eta) for t in sc.stack.tasks]
    pm = pooled_metrics("hcc-fast", tasks, [PoolCell(m, {}) for m in cells], None)
    w = np.array([c["used"] for c in cells], dtype=float)
    want = (w[0] * np.asarray(cells[0]["qlim.within"]) + w[1] * np.asarray(cells[1]["qlim.within"])) / w.sum()
    np.testing.assert_allclose(np.asarray(pm["qlim.within"]), want, rtol=1e-12)
    assert pm["qlim.within_min.ci"][0] <= pm["qlim.within_min"] <= pm["qlim.within_min.ci"][1]


def test_the_history_formulation_reports_joint_limits_as_unsupported_not_a_crash() -> None:
    from hccbench.controllers.hcc import HCC

    pol = HCC().prepare(_scenario())
    assert pol.status == "unsupported" and "joint-limit" in pol.message and "\n" not in pol.message
