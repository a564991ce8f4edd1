"""The public solver API (hccbench.hcc.api): HCC on a time-varying linear system, without robots or task files.

Every formulation is checked on the same :class:`~hccbench.hcc.model.Problem` with a time-varying noise factor
``C_τ`` (the arms issue's actuator noise makes it stage dependent): the Riccati dual (``hcc-fast``), the per-stage
SDP (``hcc-sf``) and the history formulation (``hcc``, state hierarchy) agree, the predictions equal an
independent exact propagation with the per-stage noise, and the history policy's disturbance reconstruction
reproduces its lifted prediction sample by sample.
"""

from __future__ import annotations

import re
import textwrap
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from scipy import stats

from hccbench.conic import make_solver
from hccbench.errors import UsageError
from hccbench.hcc import api
from hccbench.hcc.history.lifting import build_model
from hccbench.hcc.history.stack import HistoryOptions
from hccbench.hcc.history.stack import solve_stack as history_stack
from hccbench.hcc.model import CostTerm
from hccbench.hcc.perstage.stack import dual_levels, sdp_levels, solve_stack
from hccbench.policies import HistoryPolicy

N, DT = 15, 0.05
SIGMA_X, SIGMA_Y = 2e-3, 4e-3
MARGIN = 0.95


def _double_integrator(noise: np.ndarray | None = None, seed: int = 0) -> api.LTVSystem:
    """Two decoupled double integrators with a perturbed, time-varying A and a time-varying noise factor."""
    rng = np.random.default_rng(seed)
    A0 = np.array([[1, 0, DT, 0], [0, 1, 0, DT], [0, 0, 1, 0], [0, 0, 0, 1.0]])
    A = A0 + 0.01 * rng.standard_normal((N, 4, 4))
    B = np.tile(np.array([[0, 0], [0, 0], [DT, 0], [0, DT]]), (N, 1, 1))
    if noise is None:  # velocity noise growing 5x over the horizon, with a small position part
        noise = np.stack(
            [(0.5 + 2.0 * t / N) * 0.01 * np.eye(4)[:, 2:] + 0.001 * rng.standard_normal((4, 2)) for t in range(N)]
        )
    return api.LTVSystem(A, B, noise=noise, x0_mean=[0.1, -0.05, 0, 0], x0_cov=1e-2 * np.diag([1, 1, 0.1, 0.1]))


def _levels() -> list[api.Level]:
    return [
        api.Level("x", G=np.eye(4)[[0, 2]], sigma_d=[[SIGMA_X]], target=[0.02]),
        api.Level("y", G=np.eye(4)[[1, 3]], sigma_d=[[SIGMA_Y]]),
    ]


def _propagate(system: api.LTVSystem, K: np.ndarray, k: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mean and covariance of ``x_{t+1} = (A_t + B_t K_t) x_t + B_t k_t + C_t w_t`` (independent of the package)."""
    A, B, C = (np.asarray(a, dtype=float) for a in (system.A, system.B, system.noise))
    m = [np.asarray(system.x0_mean, dtype=float)]
    P = [np.asarray(system.x0_cov, dtype=float)]
    for t in range(A.shape[0]):
        F = A[t] + B[t] @ K[t]
        Ct = C[t] if C.ndim == 3 else C
        m.append(F @ m[-1] + B[t] @ k[t])
        P.append(F @ P[-1] @ F.T + Ct @ Ct.T)
    return np.stack(m), np.stack(P)


def test_docstring_example_runs() -> None:
    doc = api.__doc__ or ""
    lines = []
    for line in doc.split("Example::", 1)[1].splitlines()[1:]:
        if line and not line.startswith(" "):
            break
        lines.append(line)
    code = textwrap.dedent("\n".join(lines))
    scope: dict[str, object] = {}
    exec(compile(code, "api-example", "exec"), scope)  # noqa: S102 - the documented example
    sol = scope["sol"]
    assert isinstance(sol, api.Solution) and sol.ok
    assert sol.K is not None and sol.K.shape == (20, 2, 4)
    assert sol.report is not None and sol.report.levels[0].certificates["dual_gap"] >= 0


def test_readme_example_runs_verbatim(capsys: pytest.CaptureFixture[str]) -> None:
    """The README's "Use the solver directly" snippet, extracted and run as written."""
    readme = (Path(__file__).resolve().parent.parent / "README.md").read_text(encoding="utf-8")
    section = readme.split("\n## Use the solver directly", 1)
    assert len(section) == 2, "README.md has no 'Use the solver directly' section"
    m = re.search(r"^```python\n(.*?)^```", section[1].split("\n## ", 1)[0], re.MULTILINE | re.DOTALL)
    assert m is not None, "no ```python block in the section"
    scope: dict[str, object] = {}
    exec(compile(m.group(1), "README-example", "exec"), scope)  # noqa: S102 - the documented example
    sol, system, levels = scope["sol"], scope["system"], scope["levels"]
    assert isinstance(sol, api.Solution) and sol.ok, sol.message
    assert capsys.readouterr().out.splitlines()[0] == "ok (20, 2, 4)"  # what the snippet's comment says
    assert isinstance(system, api.LTVSystem) and sol.K is not None and sol.k is not None and sol.cov is not None
    # the printed predictions are the exact propagation of the returned policy, and they meet the bounds
    _, P = _propagate(replace(system, x0_mean=np.zeros(4)), sol.K, sol.k)
    assert np.abs(sol.cov - P).max() <= 1e-9 * float(np.abs(P).max())
    for lv in levels:
        G = np.asarray(lv.G)
        bound = np.asarray(lv.sigma_d, dtype=float)[0, 0]
        assert (G @ P[-1] @ G.T)[0, 0] <= bound * (1 + 1e-6), lv.name  # the dual's exact check (~1e-7 relative)
    assert sol.report is not None and all(lv.certificates["dual_gap"] >= 0 for lv in sol.report.levels)


@pytest.fixture(scope="module")
def solutions() -> dict[str, api.Solution]:
    system = _double_integrator()
    return {
        "dual": api.solve(system, _levels(), margin=MARGIN),
        "sdp": api.solve(system, _levels(), method="sdp", solver=make_solver("clarabel"), margin=MARGIN),
    }


@pytest.mark.parametrize("method", ["dual", "sdp"])
def test_prediction_is_the_exact_propagation_with_per_stage_noise(
    solutions: dict[str, api.Solution], method: str
) -> None:
    sol = solutions[method]
    assert sol.ok, sol.message
    assert sol.K is not None and sol.k is not None and sol.mean is not None and sol.cov is not None
    m, P = _propagate(_double_integrator(), sol.K, sol.k)
    scale = float(np.abs(P).max())
    assert np.abs(sol.mean - m).max() <= 1e-9 * max(1.0, float(np.abs(m).max()))
    assert np.abs(sol.cov - P).max() <= 1e-9 * scale
    for lv in _levels():
        G = np.asarray(lv.G)
        out = sol.outputs[lv.name]
        assert np.allclose(out.cov, np.einsum("dx,txy,ey->tde", G, P, G), rtol=0, atol=1e-9 * scale)
    # the bounds hold under the true (time-varying) noise; the last level's own bound is active at margin·Σ^d
    Px, Py = P[-1][0, 0], P[-1][1, 1]
    assert Px <= SIGMA_X * (1 + 1e-6)
    assert Py == pytest.approx(MARGIN * SIGMA_Y, rel=1e-5)
    assert sol.outputs["x"].mean[-1][0] == pytest.approx(0.02, abs=1e-9)  # the terminal mean target


def test_dual_and_sdp_agree_and_the_dual_is_certified(solutions: dict[str, api.Solution]) -> None:
    d, s = solutions["dual"], solutions["sdp"]
    assert d.report is not None and s.report is not None
    # level 1's optimal value is unique: both methods reach it (the dual certifies its own to its gap)
    j_dual, j_sdp = d.report.levels[0].objective, s.report.levels[0].objective
    assert j_dual is not None and j_sdp is not None
    gap = d.report.levels[0].certificates["dual_gap"]
    assert 0 <= gap <= 1e-6 * abs(j_dual)
    assert j_sdp == pytest.approx(j_dual, rel=1e-6)
    # level 2 depends on level 1's gains, which are not unique (only level 1's closed-loop covariance is):
    # its optimum agrees to the accuracy the level-1 solutions share
    j2_dual, j2_sdp = d.report.levels[1].objective, s.report.levels[1].objective
    assert j2_dual is not None and j2_sdp is not None
    assert j2_sdp == pytest.approx(j2_dual, rel=1e-4)
    assert d.cov is not None and s.cov is not None
    assert np.abs(d.cov[-1] - s.cov[-1]).max() <= 1e-4 * float(np.abs(d.cov[-1]).max())


def test_history_formulation_agrees_and_reconstructs_per_stage_noise(solutions: dict[str, api.Solution]) -> None:
    system = _double_integrator()
    problem = api.build_problem(system, _levels(), margin=MARGIN)
    model = build_model(problem, prestabilize=False)
    sol = history_stack(model, make_solver("clarabel"), options=HistoryOptions(hierarchy="state"))
    assert sol.ok, sol.message
    ref = solutions["dual"].report
    assert ref is not None
    assert sol.tasks[0].objective == pytest.approx(ref.levels[0].objective, rel=1e-6)
    assert sol.tasks[1].objective == pytest.approx(ref.levels[1].objective, rel=1e-4)
    assert sol.task_cov(1)[-1][0, 0] == pytest.approx(MARGIN * SIGMA_Y, rel=1e-5)
    # execution with disturbance reconstruction ζ̂_{τ+1} = C_τ^+ e_τ reproduces the lifted prediction exactly
    rng = np.random.default_rng(1)
    S, m = 5, model.model
    zeta = rng.standard_normal((S, model.r))
    r_t = model.r_t
    X = m.mu0 + zeta[:, : r_t[0]] @ m.S0.T
    pol = HistoryPolicy(model, sol, "reconstruction")
    pol.reset(X)
    mean = sol.state_mean()
    for t in range(N):
        pred = mean[t] + zeta[:, : r_t[t]] @ sol.state_factor(t).T
        assert np.abs(X - pred).max() <= 1e-9
        U = pol.act(t, X)
        Xn = X @ m.A[t].T + U @ m.B[t].T + zeta[:, r_t[t] : r_t[t + 1]] @ m.noise_factor(t).T
        pol.observe(t, X, U, Xn)
        X = Xn
    assert np.abs(X - (mean[N] + zeta[:, : r_t[N]] @ sol.state_factor(N).T)).max() <= 1e-9


def test_noise_factor_of_a_per_stage_covariance() -> None:
    rng = np.random.default_rng(2)
    L = rng.standard_normal((N, 4, 2))
    D = np.einsum("tij,tkj->tik", L, L)
    C = api.noise_factor(D)
    assert C.shape == (N, 4, 2)
    assert np.allclose(np.einsum("tij,tkj->tik", C, C), D, atol=1e-12)
    with pytest.raises(UsageError, match=r"^noise_cov\[3\]: matrix is not positive semidefinite"):
        api.noise_factor(np.concatenate([D[:3], -D[3:4], D[4:]]))


def _bad(**changes: object) -> tuple[api.LTVSystem, list[api.Level]]:
    system = _double_integrator()
    levels = _levels()
    for key, value in changes.items():
        if key.startswith("system."):
            system = api.LTVSystem(**{**system.__dict__, key[7:]: value})
        else:
            i, attr = re.fullmatch(r"levels\[(\d)\]\.(\w+)", key).groups()  # type: ignore[union-attr]
            levels[int(i)] = api.Level(**{**levels[int(i)].__dict__, attr: value})
    return system, levels


BAD_INPUT = [
    ({"system.B": np.zeros((N, 3, 2))}, r"system\.B: expected shape \[15, 4, nu\], got \[15, 3, 2\]"),
    ({"system.A": np.full((N, 4, 4), np.nan)}, r"system\.A: contains non-finite values"),
    ({"system.noise": np.zeros((N + 1, 4, 2))}, r"system\.noise: expected shape"),
    ({"system.x0_cov": -np.eye(4)}, r"system\.x0_cov: matrix is not positive semidefinite"),
    ({"system.x0_cov": np.eye(3)}, r"system\.x0_cov: expected shape \[4, 4\]"),
    ({"levels[0].G": np.eye(3)[:2]}, r"levels\[0\]\.G: expected shape"),
    ({"levels[1].sigma_d": np.eye(2)}, r"levels\[1\]\.sigma_d: expected shape \[1, 1\]"),
    ({"levels[1].sigma_d": [[-1.0]]}, r"levels\[1\]\.sigma_d: matrix is not positive definite"),
    ({"levels[0].target": [0.0, 1.0]}, r"levels\[0\]\.target: expected shape \[1\]"),
    # position noise 1e-2 per step: the last step alone gives Cov(x_N) ⪰ 1e-4
    ({"system.noise": 0.01 * np.eye(4), "levels[0].sigma_d": [[5e-5]]}, r"levels\[0\]\.sigma_d: .*noise floor"),
]


@pytest.mark.parametrize(("changes", "match"), BAD_INPUT, ids=[next(iter(c)) for c, _ in BAD_INPUT])
def test_bad_input_is_one_line_naming_the_argument(changes: dict[str, object], match: str) -> None:
    system, levels = _bad(**changes)
    with pytest.raises(UsageError, match="^" + match) as err:
        api.solve(system, levels)
    assert "\n" not in str(err.value)


def test_a_bound_the_margin_pushes_below_the_floor_names_the_margin() -> None:
    system, levels = _bad(**{"system.noise": 0.01 * np.eye(4), "levels[0].sigma_d": [[1.03e-4]]})
    with pytest.raises(UsageError, match=r"^levels\[0\]\.sigma_d: 0\.95 x Sigma\^d .* raise margin \(now 0\.95\)"):
        api.solve(system, levels)
    # without the margin the bound passes the (last-step) floor check; that it is still infeasible (the noise
    # of the step before cannot be compensated either) is a solver status, not a usage error
    sol = api.solve(system, levels, preserve=False)
    assert sol.status == "infeasible" and sol.K is None


def test_bad_options_are_usage_errors() -> None:
    system, levels = _double_integrator(), _levels()
    with pytest.raises(UsageError, match=r"^method: 'newton' is not one of dual, sdp"):
        api.solve(system, levels, method="newton")
    with pytest.raises(UsageError, match=r"^solver: method 'sdp' needs an SDP back-end"):
        api.solve(system, levels, method="sdp")
    with pytest.raises(UsageError, match=r"^chance: 'max' is not one of"):
        api.solve(system, levels, chance="max")
    with pytest.raises(UsageError, match=r"^margin: expected a number in \(0, 1\]"):
        api.solve(system, levels, margin=1.5)
    with pytest.raises(UsageError, match=r"^levels: expected at least one level"):
        api.solve(system, [])


# ------------------------------------------------------------------- state row bounds (joint limits, R-1)
VY = api.Limit(row=np.array([0, 0, 0, 1.0]), upper=0.25, eta=0.99, name="vy")  # y velocity: 0.31 unconstrained


@pytest.fixture(scope="module")
def limited() -> dict[str, api.Solution]:
    system = _double_integrator()
    return {
        "dual": api.solve(system, _levels(), limits=[VY]),
        "sdp": api.solve(system, _levels(), method="sdp", solver=make_solver("clarabel"), limits=[VY]),
    }


@pytest.mark.parametrize("method", ["dual", "sdp"])
def test_a_state_row_limit_holds_on_the_exact_closed_loop(
    limited: dict[str, api.Solution], solutions: dict[str, api.Solution], method: str
) -> None:
    sol = limited[method]
    assert sol.ok, sol.message
    assert sol.K is not None and sol.k is not None
    m, P = _propagate(_double_integrator(), sol.K, sol.k)
    r = np.asarray(VY.row)
    mu, sd = m[1:] @ r, np.sqrt(np.einsum("x,txy,y->t", r, P[1:], r))
    z = stats.norm.ppf(1 - (1 - VY.eta) / 2)
    assert np.all(mu + z * sd <= VY.upper * (1 + 1e-6))  # at every stage 1..N (last level: κ = 1)
    assert (mu + z * sd).max() == pytest.approx(VY.upper, rel=1e-6)  # and active
    assert stats.norm.sf((VY.upper - mu) / sd).max() <= (1 - VY.eta) / 2 * (1 + 1e-4)
    assert sol.report is not None
    rows = sol.report.levels[-1].checks["rows"]
    assert rows["kept"] and rows["count"] == N
    # the limit costs the level it binds (level 2), not level 1
    free = solutions["dual"].report
    assert free is not None
    assert sol.report.levels[0].objective == pytest.approx(free.levels[0].objective, rel=1e-6)
    assert sol.report.levels[1].objective > free.levels[1].objective * 1.1


def test_a_state_row_limit_agrees_between_dual_and_sdp_and_holds_in_monte_carlo(
    limited: dict[str, api.Solution],
) -> None:
    d, s = limited["dual"], limited["sdp"]
    assert d.report is not None and s.report is not None
    assert s.report.levels[1].objective == pytest.approx(d.report.levels[1].objective, rel=1e-4)
    # Monte Carlo on the linear system: the upper tail stays within its (1 − η)/2 share at every stage
    system = _double_integrator()
    assert d.K is not None and d.k is not None
    rng = np.random.default_rng(3)
    S = 20000
    X = np.asarray(system.x0_mean) + rng.standard_normal((S, 4)) @ np.linalg.cholesky(np.asarray(system.x0_cov)).T
    C = np.asarray(system.noise)
    worst = 0.0
    for t in range(N):
        X = X @ (system.A[t] + system.B[t] @ d.K[t]).T + system.B[t] @ d.k[t] + rng.standard_normal((S, 2)) @ C[t].T
        worst = max(worst, float(np.mean(X @ np.asarray(VY.row) > VY.upper)))
    p = (1 - VY.eta) / 2
    assert worst <= p + 4 * np.sqrt(p * (1 - p) / S)


def test_the_history_formulation_refuses_rows_rather_than_ignore_them() -> None:
    problem = api.build_problem(_double_integrator(), _levels(), limits=[VY])
    with pytest.raises(UsageError, match=r"history formulation \(hcc\) does not impose state row bounds"):
        history_stack(build_model(problem, prestabilize=False), make_solver("clarabel"))


def test_bad_limits_name_the_argument() -> None:
    system, levels = _double_integrator(), _levels()
    with pytest.raises(UsageError, match=r"^limits\[0\]\.row: expected shape \[4\]"):
        api.solve(system, levels, limits=[api.Limit(row=np.ones(3), upper=1.0)])
    with pytest.raises(UsageError, match=r"^limits\[0\]: expected lower < upper"):
        api.solve(system, levels, limits=[api.Limit(row=np.ones(4))])
    with pytest.raises(UsageError, match=r"^limits\[0\]\.stages: expected stages in 1\.\.15"):
        api.solve(system, levels, limits=[api.Limit(row=np.ones(4), upper=1.0, stages=[0])])
    # a mean outside the limit leaves no room: a status, naming the bound
    sol = api.solve(system, levels, limits=[api.Limit(row=np.eye(4)[1], upper=-0.06, stages=[1], name="y")])
    assert sol.status == "infeasible" and "row bound 'y:1' infeasible" in sol.message


def test_extra_cost_terms_reach_every_formulation() -> None:
    """A joint-velocity-like state term and a per-stage input term (issue 12 item 2) are one CostTerm each."""
    problem = api.build_problem(_double_integrator(), _levels())
    velocity = CostTerm("state", 0.5 * np.eye(2), np.eye(4)[2:], "velocity")
    metric = CostTerm("input", np.stack([np.eye(2) * (1 + t / 10) for t in range(N)]), None, "metric")
    costly = replace(problem, levels=tuple(replace(lv, extra_costs=(velocity, metric)) for lv in problem.levels))
    solver = make_solver("clarabel")
    level1 = {}
    for name, levels in (("dual", dual_levels()), ("sdp", sdp_levels(solver))):
        base, res = (solve_stack(p, levels, hierarchy="state") for p in (problem, costly))
        assert res.status == "ok", res.message
        level1[name] = res.tasks[0].info["objective"]
        assert level1[name] > 1.5 * base.tasks[0].info["objective"]
    hist = history_stack(build_model(costly, prestabilize=False), solver, options=HistoryOptions(hierarchy="state"))
    assert hist.ok, hist.message
    # level 1's optimum is unique: the three formulations see the same extra terms
    assert level1["sdp"] == pytest.approx(level1["dual"], rel=1e-6)
    assert hist.tasks[0].objective == pytest.approx(level1["dual"], rel=1e-6)
