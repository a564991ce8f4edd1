"""Arm scenarios with torque limits (issue 7): HCC on each arm, torque chance constraints, HQP bounds, clip counts.

The stacks are the issue-7 torque-limited fast reaches, frozen as test fixtures
``tests/fixtures/stacks/{panda,ur5,z1}_torque_n10.toml`` (N = 10, 3 levels; the history formulation ``hcc`` is the
faster one there: 1-3 s against 5-60 s for ``hcc-sf``); the built-in ``tasks/*_torque.toml`` are the issue-12
stacks (T = 1.02 s, posture level), on which HQP's exact bounds are checked here. Promises are checked
on the LINEAR model by Monte Carlo (the HCC policy run on ``δx⁺ = A δx + B δu + C w``, where noise
reconstruction is exact) with exact binomial (Clopper-Pearson) and chi-square bounds at a Bonferroni-corrected
level, so that a wrong formulation fails and a right one passes with probability ≥ 1 − 1e-3 per test.
"""

from __future__ import annotations

import dataclasses
import math
import pickle
from pathlib import Path

import numpy as np
import pytest
from scipy import stats

from hccbench.controllers.hcc import HCC
from hccbench.controllers.hcc_sf import HCCStateFeedback
from hccbench.controllers.hqp import HQP
from hccbench.evaluate import RunRequest, evaluate, summarize
from hccbench.hcc import build
from hccbench.hcc.chi import chance_radii
from hccbench.hcc.perstage.stack import sdp_levels, solve_stack
from hccbench.hcc.torque import prob_within, z_two_sided
from hccbench.metrics import clip_counts, clopper_pearson
from hccbench.scenario import build_scenario
from hccbench.sim import linearize, psd_factor, rollout
from hccbench.taskfile import load_task_file

ARMS = ("panda", "ur5", "z1")
STACKS = Path(__file__).parent / "fixtures" / "stacks"


def torque_fixture(arm: str):
    """The frozen issue-7 torque stack of an arm (N = 10)."""
    return load_task_file(str(STACKS / f"{arm}_torque_n10.toml"))


ALPHA = 1e-3  # family-wise error of each Monte-Carlo test (Bonferroni over its comparisons)
S_LIN = 4000  # linear-model Monte-Carlo runs
S_NONLIN = 200  # nonlinear runs (common random numbers with OSC)


@pytest.fixture(scope="module")
def solved() -> dict[str, tuple]:
    """Per arm: the scenario and the prepared hcc policy of its torque stack (solved once per module)."""
    out = {}
    for arm in ARMS:
        sc = build_scenario(torque_fixture(arm))
        out[arm] = (sc, HCC().prepare(sc))
    return out


def linear_rollout(sc, policy, S: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Run a batch policy on the linearised plant along the scenario's reference (states (S,N+1,2n), torques)."""
    A, B = linearize(sc.plant, sc.X_ref, sc.U_ref)
    bank = sc.bank(seed, S)
    X = sc.initial_states(bank)
    Wh, C = psd_factor(sc.stack.W), sc.plant.C
    policy.reset(X.copy())
    Xs, Us = [X], []
    for k in range(sc.N):
        U = np.asarray(policy.act(k, X), dtype=float)
        w = bank.xi[:, k, : Wh.shape[1]] @ Wh.T
        Xn = sc.X_ref[k + 1] + (X - sc.X_ref[k]) @ A[k].T + (U - sc.U_ref[k]) @ B[k].T + w @ C.T
        policy.observe(k, X, U, Xn)
        Xs.append(Xn)
        Us.append(U)
        X = Xn
    return np.stack(Xs, axis=1), np.stack(Us, axis=1)


def linear_task_states(sc, X: np.ndarray) -> list[np.ndarray]:
    """Linearised task states ``h_i(x^d_τ) + G_{i,τ} δx_τ`` (what the HCC predictions describe)."""
    n = sc.robot.n
    h_ref = sc.task_states(sc.X_ref)
    out = []
    for i, t in enumerate(sc.stack.tasks):
        G = np.stack([sc.robot.task_output_jacobian(x[:n], x[n:], t.map) for x in sc.X_ref])
        out.append(h_ref[i][None] + np.einsum("tdx,stx->std", G, X - sc.X_ref[None]))
    return out


def check_terminal_promise(pos: np.ndarray, pred: np.ndarray, sigma_d: np.ndarray, alpha: float) -> None:
    """Monte-Carlo terminal covariance against the prediction and the bound, direction by direction.

    In the eigen-directions ``u`` of the predicted covariance in units of ``Σ^d`` (fixed before looking at the
    samples), ``(S−1) s²/σ²_pred ~ χ²_{S−1}`` on the linear model: the sample variance must lie in the
    two-sided chi-square interval of the prediction, and the lower confidence bound of the true variance must
    be at most 1 (the promise ``Σ_N ⪯ Σ^d``).
    """
    ev, V = np.linalg.eigh(sigma_d)
    T = (V / np.sqrt(ev)) @ V.T  # Σ^d^{-1/2}
    lam, U = np.linalg.eigh(T @ pred @ T)
    assert lam.max() <= 1.0 + 1e-6, f"predicted terminal covariance exceeds the bound: {lam.max()}"
    y = (pos - pos.mean(axis=0)) @ T.T @ U
    S = y.shape[0]
    s2 = y.var(axis=0, ddof=1)
    a = alpha / (2 * len(lam))
    lo_q, hi_q = stats.chi2.ppf(a, S - 1), stats.chi2.ppf(1 - a, S - 1)
    for k in range(len(lam)):
        assert lo_q <= (S - 1) * s2[k] / lam[k] <= hi_q, f"direction {k}: var {s2[k]:.4g} vs predicted {lam[k]:.4g}"
        assert (S - 1) * s2[k] / hi_q <= 1.0, f"direction {k}: variance {s2[k]:.4g} x Σ^d significantly above 1"


def check_probabilities(inside: np.ndarray, predicted: np.ndarray | None, level: float, alpha: float) -> None:
    """Per column: empirical ``P̂ = mean(inside)`` not significantly below ``level`` (Clopper-Pearson).

    With ``predicted`` (exact linear-model probabilities), every column's interval at the Bonferroni level
    must also contain its prediction.
    """
    S, m = inside.shape
    a = alpha / m
    for c in range(m):
        k = int(inside[:, c].sum())
        lo, hi = clopper_pearson(k, S, 1.0 - a)
        assert hi >= level, f"column {c}: P̂ = {k / S:.4f}, upper bound {hi:.4f} < {level}"
        if predicted is not None:
            assert lo - 1e-12 <= predicted[c] <= hi + 1e-12, f"column {c}: P̂ {k / S:.4f} vs {predicted[c]:.4f}"


@pytest.mark.parametrize("arm", ARMS)
def test_hcc_on_arm(arm, solved):
    """hcc solves the arm's stack (Clarabel), keeps its promises on the linear model and beats OSC on level 1.

    Linear model (4000 runs): every level's terminal covariance (prediction and bound), every level's chance
    constraint at every stage 1..N−1 (empirical ``P(‖x_{i,τ} − μ_{i,τ}‖ ≤ ε_i) ≥ η_i``, with the predicted mean),
    every torque chance constraint (``P(|u_{τ,j}| ≤ u_max,j) ≥ η`` and equal to its predicted value).
    Nonlinear plant (200 runs, the same noise as OSC): the total terminal level-1 variance ``tr Σ̂_{1,N}``
    is below OSC's.
    """
    sc, pol = solved[arm]
    assert pol.status == "ok", pol.message
    st = sc.stack
    X, U = linear_rollout(sc, pol.policy, S_LIN, seed=7)
    xs = linear_task_states(sc, X)
    full = st.hcc["chance_state"] == "full"
    dims = [2 * t.dim if full else t.dim for t in st.tasks]
    eps = chance_radii([t.eta for t in st.tasks], dims, [t.eps for t in st.tasks])
    n_checks = len(st.tasks) * 2
    for i, t in enumerate(st.tasks):
        pred = pol.predictions[t.name]
        check_terminal_promise(xs[i][:, -1, : t.dim], pred.cov[-1][: t.dim, : t.dim], t.sigma_d, ALPHA / n_checks)
        sel = xs[i] if full else xs[i][..., : t.dim]
        mu = pred.mean if full else pred.mean[:, : t.dim]
        inside = np.linalg.norm(sel - mu[None], axis=-1)[:, 1 : sc.N] <= eps[i]
        check_probabilities(inside, None, t.eta, ALPHA / n_checks)
    tl = pol.report.details["torque_limits"]
    assert tl["kept"] and tl["prob_min"] >= st.torque_eta - 1e-9
    lim = sc.torque_limit
    J = np.flatnonzero(np.isfinite(lim))
    inside = (np.abs(U[:, :, J]) <= lim[J]).reshape(S_LIN, -1)
    pred_p = np.asarray(tl["prob"])[:, J].reshape(-1)
    check_probabilities(inside, pred_p, st.torque_eta, ALPHA)
    assert np.any(np.asarray(tl["ratio"]) > 0.999), "no torque chance constraint is active: the limits test nothing"

    comp = evaluate(st, 0, S_NONLIN, [RunRequest("hcc", "hcc", "clarabel", {}, policy=pickle.dumps(pol))], scenario=sc)
    runs = {r.label: r for r in comp.runs}
    h, o = runs["hcc"], runs["osc"]
    keep = ~(h.rollouts.diverged | o.rollouts.diverged)
    assert keep.all(), "a nonlinear run diverged"
    d1 = st.tasks[0].dim
    tr_h = np.trace(np.cov(h.task_states[0][:, -1, :d1].T))
    tr_o = np.trace(np.cov(o.task_states[0][:, -1, :d1].T))
    assert tr_h < tr_o, f"{arm}: hcc terminal level-1 variance {tr_h:.4g} not below osc's {tr_o:.4g}"


@pytest.mark.parametrize("arm", ARMS)
def test_hqp_respects_torque_limits_exactly(arm):
    """On the nonlinear plant HQP's torques never exceed the bounds (nothing to clip), and the bounds bind.

    On the issue-7 fast stacks, where the bounds bind for HQP in most runs (the issue-12 stacks' bounds sit at
    1.75 x the reference's peak, which HQP reaches rarely).
    """
    sc = build_scenario(torque_fixture(arm))
    pol = HQP().prepare(sc)
    bank = sc.bank(3, 30)
    ro = rollout(sc.plant, pol.policy, sc.initial_states(bank), bank, sc.N, sc.torque_limit)
    assert not ro.diverged.any()
    assert int(ro.clipped.sum()) == 0
    assert pol.info["qp_bound_violations"] == 0
    assert np.all(np.abs(ro.U) <= sc.torque_limit + 1e-12)
    at_bound = np.isclose(np.abs(ro.U), sc.torque_limit, rtol=0.0, atol=1e-6)
    assert at_bound.any(), "no torque bound is active: HQP's inequality handling is not exercised"


def test_clip_counts_in_store_and_report_equal_a_recount(tmp_path, solved):
    """The clip metrics of the store and of the report equal a recount from the stored per-run clip counts.

    The per-run counts themselves equal an independent recount from the applied torques (a clipped component
    sits exactly at ``±u_max``; OSC and HCC reach the bound exactly only by clipping), and HQP has none.
    """
    from hccbench.report import build_report
    from hccbench.store import CellRecord, Store

    sc, pol = solved["z1"]
    st = sc.stack
    reqs = [
        RunRequest("hcc[clarabel]", "hcc", "clarabel", {}, policy=pickle.dumps(pol)),
        RunRequest("hqp", "hqp"),
    ]
    comp = evaluate(st, 0, 60, reqs, scenario=sc)
    lim = sc.torque_limit
    for r in comp.runs:
        if r.label in ("osc", "hcc[clarabel]"):
            recount = np.isclose(np.abs(r.rollouts.U), lim, rtol=0.0, atol=0.0).sum(axis=-1)
            np.testing.assert_array_equal(recount, r.rollouts.clipped)
        if r.label == "hqp":
            assert int(r.rollouts.clipped.sum()) == 0
    assert comp.metrics["osc"]["clip_events"] > 0 and comp.metrics["hcc[clarabel]"]["clip_events"] > 0
    out = summarize(comp)
    with Store(tmp_path) as store:
        for lab, o in out.items():
            store.write_cell(
                CellRecord(
                    cell_key=f"k-{lab}",
                    comparison_key="c",
                    robot=st.robot,
                    task=st.name,
                    controller=lab.split("[")[0],
                    solver="clarabel" if lab.startswith("hcc") else "",
                    label=lab,
                    seed=0,
                    samples=60,
                    horizon=st.horizon,
                    settings={},
                    status=o.status,
                    error=o.error,
                    metrics=o.metrics,
                    info={},
                    config={"stack": st.config()},
                    terminal=o.terminal,
                )  # fmt: skip
            )
        cells = {c["label"]: c for c in store.cells()}
        for lab in ("osc", "hcc[clarabel]", "hqp"):
            clipped = store.clipped(f"k-{lab}")
            assert clipped is not None and clipped.shape == (60, sc.N)
            per_run = clip_counts(clipped)
            m = cells[lab]["metrics"]
            assert m["clip_events"] == int(per_run.sum())
            assert m["clip_runs"] == int((per_run > 0).sum())
            assert m["clip_max"] == int(per_run.max())
            assert math.isclose(m["clip_mean"], float(per_run.mean()))
            assert set(store.terminal(f"k-{lab}")) == {t.name for t in st.tasks}  # the reserved entry stays out
    blocks = build_report(tmp_path, plots=False)
    table = next(b for b in blocks if b.kind == "table" and b.a and b.a[0] == "metric")
    header = table.a
    row = next(r for r in table.b if r[0] == "clip_events")
    for lab in ("osc", "hcc[clarabel]", "hqp"):
        assert row[header.index(lab)] == str(cells[lab]["metrics"]["clip_events"])


@pytest.mark.parametrize("controller", ["hcc", "hcc-sf"])
def test_reference_torque_at_the_limit_is_infeasible(controller):
    """A stage whose reference torque reaches the bound is infeasible, with a message naming joint and stage."""
    st = torque_fixture("z1")
    lim = np.array(st.torque_limit, dtype=float)
    lim[1] = 15.0  # the reference's joint-1 torque reaches 17.0 N·m at the last stages (clipped to 15)
    sc = build_scenario(dataclasses.replace(st, torque_limit=lim))
    ctrl = HCC() if controller == "hcc" else HCCStateFeedback(hierarchy="state")
    pol = ctrl.prepare(sc)
    assert pol.status == "infeasible"
    assert "joint 1" in pol.message and "stage" in pol.message and "u_max = 15" in pol.message, pol.message


def test_hcc_sf_torque_rows_hold_on_the_linear_model():
    """hcc-sf's torque rows (T-1) on UR5 level 1: the exact and Monte-Carlo torque statistics meet the limits.

    The row ``e_jᵀ(H^f Σ H^fᵀ + 2 sym(H^f Ũᵀ Zᵀ) + Z Ỹ Zᵀ)e_j ≤ b²`` upper-bounds the torque variance of the
    recovered gains; the exact propagation must satisfy (T-1) at κ = margin² (level 1 of 3) and the linear
    Monte Carlo must agree with the predicted per-stage probabilities.
    """
    sc = build_scenario(torque_fixture("ur5"))
    problem = build.problem(sc)
    assert problem.torque is not None
    from hccbench.conic import make_solver

    res = solve_stack(problem, sdp_levels(make_solver("clarabel")), ntasks=1)
    assert res.status == "ok", res.message
    ti = res.tasks[0].info["torque"]
    assert ti["violation"] <= 1e-4 and ti["kappa"] == pytest.approx(0.95**2)  # 1e-4: SDPOptions.accept_tol
    from hccbench.policies import StateFeedbackPolicy

    policy = StateFeedbackPolicy(sc.X_ref, sc.U_ref, res.loop.H, res.loop.v)
    _, U = linear_rollout(sc, policy, S_LIN, seed=11)
    lim = sc.torque_limit
    J = np.flatnonzero(np.isfinite(lim))
    inside = (np.abs(U[:, :, J]) <= lim[J]).reshape(S_LIN, -1)
    check_probabilities(inside, np.asarray(ti["prob"])[:, J].reshape(-1), sc.stack.torque_eta, ALPHA)
    assert np.asarray(ti["ratio"]).max() > 0.9 * 0.95**2, "the level-1 torque rows are not active"


def test_two_sided_quantile_and_probability():
    """``z = Φ^{-1}(1 − (1 − η)/2)`` makes a centred Gaussian exactly meet ``P(|u| ≤ zσ) = η``; off-centre the
    conservative form (T-1) keeps ``P ≥ η`` (and ≤ 1 − (1 − η)/2 at the boundary)."""
    for eta in (0.9, 0.95, 0.99):
        z = z_two_sided(eta)
        assert prob_within(0.0, 1.0, z) == pytest.approx(eta, abs=1e-12)
        for mu in (0.5, 2.0, 5.0):
            p = float(prob_within(mu, 1.0, mu + z))  # |μ| + zσ = u_max: on the boundary of (T-1)
            assert eta <= p <= 1 - (1 - eta) / 2 + 1e-12
    assert z_two_sided(0.95) == pytest.approx(1.959964, abs=1e-6)
    assert float(prob_within(3.0, 0.0, 2.0)) == 0.0 and float(prob_within(1.0, 0.0, 2.0)) == 1.0


def test_all_robots_suite_covers_every_robot_and_stack():
    """`all-robots` has every registered stack (hence every built-in robot), hcc on the torque-limited ones."""
    from hccbench import registry
    from hccbench.suites import DEFAULT_HCC_NAME, expand, get_suite

    plans = expand(get_suite("all-robots"))
    assert {p.stack.name for p in plans} == set(registry.names("tasks"))
    assert {p.stack.robot for p in plans} == set(registry.names("robots"))
    for p in plans:
        ctrls = {c.controller for c in p.cells}
        assert {"osc", "hqp", DEFAULT_HCC_NAME} <= ctrls  # the recommended HCC (hccbench.suites.DEFAULT_HCC)
        assert ("hcc" in ctrls) == (p.stack.torque_limit is not None), p.stack.name
    assert {p.stack.name for p in plans if p.stack.torque_limit is not None} >= {f"{a}_torque" for a in ARMS}
