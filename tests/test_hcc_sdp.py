"""The per-task HCC SDPs (docs/method.md sections 3-4): exact answers, constraints met, statuses, paper scenario."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest

from hccbench import conic
from hccbench.conic import make_solver
from hccbench.errors import UsageError
from hccbench.hcc import build
from hccbench.hcc.history.lifting import build_model
from hccbench.hcc.history.loop import ClosedLoop, markov_gains
from hccbench.hcc.history.stack import HCCSolution, HistoryOptions, solve_stack
from hccbench.hcc.riccati import lqr_expected_cost, riccati
from hccbench.scenario import build_scenario
from hccbench.taskfile import TaskStack, resolve_task

TOL = 1e-6  # relative slack allowed on a constraint returned by an interior-point solve


def paper(horizon: int, **hcc) -> TaskStack:
    return resolve_task("dipc_paper").with_overrides(horizon=horizon, hcc=hcc)


def single(horizon: int, hcc: dict, **task) -> TaskStack:
    """Task 1 of the paper stack alone (solved along the two-task reference, see :func:`scenario_of`)."""
    base = resolve_task("dipc_paper")
    t1 = replace(base.tasks[0], **task)
    return base.with_overrides(horizon=horizon, tasks=(t1,), damping=base.damping[:1], hcc=hcc)


_REFS: dict[int, object] = {}


def scenario_of(stack):
    """The scenario of a stack; a one-task stack keeps the paper's two-task OSC reference (same X_ref).

    Without the scenario's noise-floor check: the HCC layer's own check is under test here.
    """
    if len(stack.tasks) == 2:
        return build_scenario(stack, check_floor=False)
    if stack.horizon not in _REFS:
        _REFS[stack.horizon] = build_scenario(paper(stack.horizon))
    return replace(_REFS[stack.horizon], stack=stack)


def model_of(stack, prestabilize=None):
    """The history model of a stack (its scenario via :func:`scenario_of`)."""
    return build_model(build.problem(scenario_of(stack)), prestabilize=prestabilize)


def run(m, stack, solver="clarabel", options=None, **kw) -> HCCSolution:
    """solve_stack with the stack's hierarchy and the given option overrides."""
    opts = HistoryOptions.from_mapping({"hierarchy": stack.hcc.hierarchy, **(options or {})})
    backend = make_solver(solver) if isinstance(solver, str) else solver
    return solve_stack(m, backend, options=opts, **kw)


def solve(stack, solver: str = "clarabel", prestabilize=None, **kw):
    sc = scenario_of(stack)
    m = model_of(stack, prestabilize)
    return sc, m, run(m, stack, solver, **kw)


def terminal_pos_cov(sol: HCCSolution, i: int) -> np.ndarray:
    d = sol.model.levels[i].n_pos
    return sol.task_cov(i)[-1][:d, :d]


def psd_le(S: np.ndarray, B: np.ndarray, rel: float = TOL) -> bool:
    """S ⪯ B up to a relative tolerance."""
    return float(np.linalg.eigvalsh(B - S)[0]) >= -rel * float(np.abs(B).max())


# ------------------------------------------------------------------------------------------ exact answer
@pytest.mark.parametrize("prestabilize", [True, False])
@pytest.mark.parametrize("form", ["hessian", "aux"])
def test_single_task_without_active_constraints_is_finite_horizon_lqr(prestabilize: bool, form: str) -> None:
    # Σ^d huge, chance off: J* = tr(P_0 Σ_0) + Σ tr(P_{τ+1} C W Cᵀ) of the Riccati recursion with
    # Q_τ = G_τᵀ R_x G_τ, R = R_u on the same (open-loop) linear model; pre-stabilisation must not change it
    stack = single(15, {"chance": "off"}, sigma_d=1e6 * np.eye(2))
    sc, m, sol = solve(stack, prestabilize=prestabilize, accuracy="high", options={"cost_form": form})
    assert sol.ok and sol.tasks[0].status == conic.OPTIMAL
    spec, tm, lm = stack.tasks[0], m.levels[0], m.model
    Q = [G.T @ spec.Rx @ G for G in tm.G]
    P, K = riccati(lm.A, lm.B, Q[:-1], spec.Ru, Q[-1])
    J_lqr = lqr_expected_cost(P, lm.S0 @ lm.S0.T, lm.Cw @ lm.Cw.T)
    assert sol.tasks[0].objective == pytest.approx(J_lqr, rel=1e-6)
    assert sol.tasks[0].info["objective_solver"] == pytest.approx(J_lqr, rel=1e-6)
    # the optimal disturbance feedback is the LQR state feedback: Markov gains = Riccati gains
    Km, km = sol.markov_gains()
    assert np.abs(Km[1:] - K[1:]).max() <= 1e-6 * np.abs(K).max()
    assert np.abs(Km[0][:, : m.n] - K[0][:, : m.n]).max() <= 1e-6 * np.abs(K).max()  # q̇_0 = 0: no velocity part
    assert np.abs(km).max() < 1e-8
    assert sol.info["markov_residual_max"] < 1e-6


def test_objective_is_the_expected_cost_of_the_predictions() -> None:
    # (S-9) recomputed from the solution's predicted task covariances, means and torque factors
    stack = single(10, {"chance": "lmax"})
    _, m, sol = solve(stack)
    assert sol.ok
    spec = stack.tasks[0]
    cov, mean = sol.task_cov(0), sol.task_mean(0)
    dev = mean - m.levels[0].h_ref
    J = sum(np.trace(spec.Rx @ c) + d @ spec.Rx @ d for c, d in zip(cov, dev, strict=True))
    for t in range(m.N):
        U = sol.torque_factor(t)
        J += np.trace(spec.Ru @ U @ U.T) + sol.torque_mean()[t] @ spec.Ru @ sol.torque_mean()[t]
    assert sol.tasks[0].objective == pytest.approx(J, rel=1e-7)
    # active chance constraints: every stage 1..N-1 was added by constraint generation (docs/method.md §8 (iii))
    assert sol.tasks[0].info["active_chance_stages"]["ee"] == list(range(1, m.N))
    assert sol.tasks[0].info["cg_rounds"] >= 2


def test_cost_forms_and_backends_agree() -> None:
    stack = single(10, {"chance": "lmax"})
    m = model_of(stack)
    vals = {}
    for name, spec, opts in [
        ("hessian", "clarabel", {}),
        ("aux", "clarabel", {"cost_form": "aux"}),
        ("scs", "scs", {}),
    ]:
        sol = run(m, stack, spec, options=opts)
        assert sol.ok, (name, sol.message)
        vals[name] = sol.tasks[0].objective
    assert vals["aux"] == pytest.approx(vals["hessian"], rel=1e-7)
    assert vals["scs"] == pytest.approx(vals["hessian"], rel=1e-4)


# ------------------------------------------------------------------------------------------ paper scenario
@pytest.fixture(scope="module")
def paper_off_30():
    return solve(paper(30, chance="off"))


@pytest.fixture(scope="module")
def paper_on_10():
    return solve(paper(10, chance="lmax"))


def check_stack(sc, m, sol) -> None:
    """Terminal means at target, own task at 0.95 Σ^d after its solve, all tasks ⪯ Σ^d at the end."""
    stack = sc.stack
    assert sol.ok, sol.message
    targets = sc.terminal_targets()
    for i, (tr, spec) in enumerate(zip(sol.tasks, stack.tasks, strict=True)):
        d = spec.dim
        assert tr.status in (conic.OPTIMAL, conic.INACCURATE)
        assert tr.info["objective_solver"] == pytest.approx(tr.objective, rel=1e-6)
        # terminal mean equals its target (S-10)
        assert np.allclose(sol.task_mean(i)[-1][:d], targets[i], atol=1e-6)
        # right after task i: Σ_N ⪯ 0.95 Σ^d, touching the bound in at least one direction
        own = np.asarray(tr.info["terminal_cov"])
        assert psd_le(own, 0.95 * spec.sigma_d)
        assert float(np.linalg.eigvalsh(0.95 * spec.sigma_d - own)[0]) < 1e-6
        # at the end (after all lower tasks): still ⪯ Σ^d (preservation, §3.5)
        assert psd_le(terminal_pos_cov(sol, i), spec.sigma_d)
        assert np.allclose(np.asarray(tr.info["terminal_slack_eig"]), np.linalg.eigvalsh(spec.sigma_d - own))
    # the reported change of task 1 caused by task 2 is the difference of the two predictions
    chg = np.asarray(sol.tasks[1].info["higher_terminal_cov_change"]["ee"])
    assert np.allclose(np.asarray(sol.tasks[0].info["terminal_cov"]) + chg, terminal_pos_cov(sol, 0), atol=1e-9)
    json.dumps(sol.info)  # JSON-ready


def test_paper_chance_off_n30(paper_off_30) -> None:
    sc, m, sol = paper_off_30
    check_stack(sc, m, sol)
    t1, t2 = sol.tasks
    # sizes (docs/method.md §10): 4185 / 1395 free entries; terminal LMI 2 + 90 (the 3 last-noise columns are
    # constant and folded into the bound); task 2's own 1-D terminal bound is a SOC
    assert t1.info["n_free_L"] == 4185 and t2.info["n_free_L"] == 1395
    assert t1.info["sizes"]["largest_psd"] == 92 and t1.info["sizes"]["n_psd"] == 1
    assert t2.info["sizes"]["n_soc"] == 1 and t2.info["sizes"]["n_psd"] == 1  # own SOC + preserved task-1 LMI
    assert t1.objective == pytest.approx(2121.08, rel=2e-2)  # docs/method.md §8.1 reference figure (loose)
    assert sol.info["hierarchy"] == "noise" and t2.info["torque_cost"] == "own+reaction"


def test_paper_chance_on_n10(paper_on_10) -> None:
    sc, m, sol = paper_on_10
    check_stack(sc, m, sol)
    ch = [lv.chance.bound for lv in m.levels]
    # every stage 1..N-1 meets λ_max(Cov(x_i,τ)) <= c_i on the final closed loop (preserved for task 1,
    # own bound 0.95 c_2 for task 2), although only the violated stages were imposed
    for i in range(2):
        cov = sol.task_cov(i)
        lam = np.array([np.linalg.eigvalsh(cov[t])[-1] for t in range(1, m.N)])
        assert np.all(lam <= ch[i] * (1 + TOL))
    assert max(np.linalg.eigvalsh(sol.task_cov(0)[t])[-1] for t in range(1, m.N)) == pytest.approx(1.0, rel=1e-5)
    assert sol.tasks[0].info["active_chance_stages"]["ee"] == list(range(1, m.N))


def test_without_preservation_drift_coupling_breaks_task_one(paper_off_30) -> None:
    # docs/method.md §3.5 [checked]: the null-space projection alone does not keep task 1's terminal covariance
    sc, _, _ = paper_off_30
    stack = sc.stack.with_overrides(hcc={"preserve": False})
    m = build_model(build.problem(replace(sc, stack=stack)))
    sol = run(m, stack)
    assert sol.ok
    assert sol.info["margin"] == 1.0
    assert not psd_le(terminal_pos_cov(sol, 0), stack.tasks[0].sigma_d, rel=0.1)
    assert np.asarray(sol.tasks[0].info["terminal_cov"]) == pytest.approx(stack.tasks[0].sigma_d, abs=1e-7)


# ------------------------------------------------------------------------------------------ hierarchies
def test_state_hierarchy_and_external_gains() -> None:
    stack = paper(10, chance="off", hierarchy="state")
    m = model_of(stack)
    sol = run(m, stack)
    assert sol.ok and sol.info["hierarchy"] == "state"
    t1, t2 = sol.tasks
    assert t2.info["torque_cost"] == "own" and t2.info["hierarchy"] == "state"
    # task 2's model is built on A + B K^f, K^f = Markov gain of the closed loop after task 1
    loop1 = ClosedLoop(m.lifted, t1.Zbig @ t1.v, t1.Zbig @ t1.L, m.model.mu0)
    Kf, _, res1 = markov_gains(loop1)
    assert np.allclose(t2.K_fixed, Kf) and res1.max() < 1e-5
    assert psd_le(terminal_pos_cov(sol, 0), stack.tasks[0].sigma_d)
    # the noise definition is a different, harder problem for task 2 (docs/method.md §11: 504 vs 9.1e4 at N = 30)
    noise = run(m, paper(10, chance="off"))
    assert noise.ok and noise.tasks[0].objective == pytest.approx(t1.objective, rel=1e-9)
    assert t2.objective < noise.tasks[1].objective
    # externally given higher-priority gains (e.g. from hcc-sf) are used as given
    ext = run(m, stack, fixed_gains=[None, Kf])
    assert ext.tasks[1].objective == pytest.approx(t2.objective, rel=1e-6)
    zero = run(m, stack, fixed_gains=[None, m.K_pre])
    assert np.allclose(zero.tasks[1].K_fixed, m.K_pre)
    assert zero.tasks[1].objective != pytest.approx(t2.objective, rel=1e-3)
    with pytest.raises(UsageError, match="state"):
        run(m, paper(10, chance="off"), fixed_gains=[None, Kf])


# ------------------------------------------------------------------------------------------ options, statuses
def test_positions_only_and_trace_forms() -> None:
    stack = single(10, {"chance": "lmax", "chance_state": "position"})
    _, m, sol = solve(stack)
    assert sol.ok
    c = m.levels[0].chance.bound
    lam = [np.linalg.eigvalsh(sol.task_cov(0)[t][:2, :2])[-1] for t in range(1, m.N)]
    assert max(lam) <= c * (1 + TOL)
    # Markov/trace form tr Σ <= (1 − η) ε² (ε = 10: bound 1.0), own bound at the 0.95 margin
    stack = single(10, {"chance": "trace"}, eps=10.0)
    _, m, sol = solve(stack)
    assert sol.ok and sol.info["chance_margin"] == 0.95
    tr = [np.trace(sol.task_cov(0)[t]) for t in range(1, m.N)]
    assert max(tr) <= 0.95 * (1 + TOL) and max(tr) == pytest.approx(0.95, rel=1e-5)
    assert sol.tasks[0].info["sizes"]["n_psd"] == 1  # only the terminal LMI: trace stages are SOCs


def test_uncontrollable_chance_stage_is_reported_infeasible() -> None:
    stack = single(10, {"chance": "lmax"}, eps=0.01)
    _, _, sol = solve(stack)
    assert sol.status == conic.INFEASIBLE and not sol.ok
    assert "'ee'" in sol.message and "τ = 1" in sol.message and "raise eps" in sol.message
    assert sol.tasks[0].L is None and np.isnan(sol.tasks[0].objective)


def test_per_step_noise_reading_is_infeasible() -> None:
    # erratum E12: with W as per-step variance the last noise alone gives Var(cart_N) >= 0.03 > 0.02
    stack = resolve_task("dipc_paper").with_overrides(horizon=10, noise_mode="per-step", hcc={"chance": "off"})
    _, _, sol = solve(stack)
    assert sol.status == conic.INFEASIBLE
    assert "terminal covariance" in sol.message


def test_time_limit_and_bad_options_are_statuses_or_usage_errors() -> None:
    stack = single(10, {"chance": "off"})
    m = model_of(stack)
    sol = run(m, stack, time_limit=1e-9)
    assert sol.status == conic.TIME_LIMIT and "time limit" in sol.message
    with pytest.raises(UsageError, match="unknown HCC option 'margins'"):
        run(m, stack, options={"margins": 0.9})
    with pytest.raises(ValueError, match="lmax, trace, off"):  # a problem option: the [hcc] table checks it
        stack.with_overrides(hcc={"chance": "max"})


# ------------------------------------------------------------------------------------------ slow
@pytest.mark.slow
def test_paper_chance_on_n30() -> None:
    # Clarabel's equilibration fails on the preserve-constrained task 2; with it off both tasks solve
    stack = paper(30, chance="lmax")
    sc = build_scenario(stack)
    m = build_model(build.problem(sc))
    sol = run(m, stack, make_solver("clarabel", equilibrate_enable=False))
    check_stack(sc, m, sol)
    assert sol.tasks[0].info["active_chance_stages"]["ee"] == list(range(1, 30))
