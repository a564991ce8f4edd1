"""The paper reproduction on the harness: the ``paper`` suite into a store, the ``paper`` template out of it.

The default run is a small version of the suite through the real harness (``hccbench run --suite paper``: worker
processes, the sqlite store, the shared SDP preparation): 40 Monte-Carlo runs, seed 0, horizon N = 10
(chance constraints ON; ~10 s of SDP), then ``hccbench report DIR --template paper``. At N = 10 the calibrated
stack's ``hcc`` is infeasible (its chance bound is below the noise floor at τ = 8), so the run also checks that a
failed cell is a recorded status that the report lists. The full-size regeneration (1000 runs, N = 30) is the
``@pytest.mark.slow`` test.

The recomputations are independent of hccbench.metrics and hccbench.robot: the DIPC end-effector is
``(x + sin θ1 + sin(θ1 + θ2), cos θ1 + cos(θ1 + θ2))`` (unit links, docs/method.md 8), the cart x is ``q[0]``;
the closed loops are re-simulated in this process (:func:`hccbench.evaluate.evaluate`) with the noise bank of the
same seed and, for ``hcc``, the very policy the harness solved (its prepare cache).
"""

from __future__ import annotations

import json
import math
import pickle
import re
from pathlib import Path

import numpy as np
import pytest
from scipy import stats

from hccbench import cli, paper, suites
from hccbench.fmt import given, num
from hccbench.paper import PAPER_TABLE_I

SAMPLES, SEED, HORIZON = 40, 0, 10


# ------------------------------------------------------------------------------------------------ helpers
def _generate(runs: Path, out: Path, samples: int, seed: int, horizon: int | None) -> Path:
    args = ["run", "--suite", "paper", "--samples", str(samples), "--seed", str(seed), "--out", str(runs)]
    args += ["--quiet", "--no-report", "--allow-failures", "--jobs", "2"]
    if horizon is not None:
        args += ["--horizon", str(horizon)]
    assert cli.main(args) == 0
    return paper.write_paper_report(runs, out, allow_dirty=True, command="pytest tests/test_paper.py")


def _ee_analytic(X: np.ndarray) -> np.ndarray:
    """DIPC end-effector (x, height) from states (..., 6), unit links, θ1 from the upward vertical."""
    x, t1, t2 = X[..., 0], X[..., 1], X[..., 2]
    return np.stack([x + np.sin(t1) + np.sin(t1 + t2), np.cos(t1) + np.cos(t1 + t2)], axis=-1)


def _terminal(run) -> dict[int, np.ndarray]:
    keep = ~run.rollouts.diverged
    XN = run.rollouts.X[keep, -1]
    return {1: _ee_analytic(XN), 2: XN[:, [0]]}


def _readme_table(text: str) -> dict[tuple[str, str], list[str]]:
    """Rows of the cell-by-cell table of section 1, keyed by (quantity, column)."""
    sec = text.split("## 1. Table I, cell by cell", 1)[1].split("Compact view", 1)[0]
    rows = {}
    for line in sec.splitlines():
        if not line.startswith("| ") or line.startswith("| quantity"):
            continue
        cells = [c.strip() for c in line.strip().strip("|").split(" | ")]
        rows[(cells[0], cells[1])] = cells
    return rows


def _cells(out: Path) -> tuple[dict[str, dict], dict]:
    data = json.loads((out / "table1.json").read_text())
    return {c["key"]: c for c in data["cells"]}, data


def _rerun_in_process(runs: Path, samples: int, seed: int, horizon: int | None):
    """The paper stack's comparison re-simulated here: osc, and hcc with the policy the harness prepared."""
    from hccbench import harness
    from hccbench.codehash import CodeHasher
    from hccbench.evaluate import RunRequest, evaluate

    f = suites.Filters(tasks=[paper.PAPER_TASK], controllers=["osc", "hcc"], samples=samples, seeds=[seed])
    f.horizon = horizon
    plan = suites.expand(suites.get_suite("paper"), f)[0]
    keys = harness.comparison_keys(plan, harness._versions([plan]), CodeHasher())
    hcc = next(c for c in plan.cells if c.controller == "hcc")
    with open(runs / "cache" / f"prepare-{keys.prepares[hcc.label]}.pkl", "rb") as fh:
        prep = pickle.load(fh)
    req = RunRequest(hcc.label, "hcc", hcc.solver, dict(hcc.settings), policy=prep.policy)
    comp = evaluate(plan.stack, seed, samples, [("osc", None, {}), req])
    return {r.label: r for r in comp.runs}, comp.scenario


def _check_every_cell(out: Path, readme: Path, samples: int, seed: int) -> None:
    cells, data = _cells(out)
    table = _readme_table(readme.read_text())
    expected = 0
    for (task, q, axis), vals in PAPER_TABLE_I["results"].items():
        axname = "" if axis is None else "_" + paper.PAPER_AXES[task][axis]
        for col, pval in vals.items():
            if col == "Ratio":
                key = f"task{task}.ratio_{paper.PAPER_AXES[task][axis or 0]}|Ratio"
            else:
                key = f"task{task}.{q}{axname}|{col}"
            assert key in cells, f"Table I cell {key} missing"
            c = cells[key]
            assert c["paper"] == pval
            assert c["ours"] is not None and math.isfinite(c["ours"]), key
            assert c["ratio"] == pytest.approx(c["ours"] / pval, rel=1e-12)
            row = table[(c["row"], c["column"])]
            assert row[2] == num(c["ours"]) and row[5] == given(pval), (key, row)
            expected += 1
    assert expected == sum(len(v) for v in PAPER_TABLE_I["results"].values()) == 24  # all of Table I
    for i in (1, 2):
        for q, pkey in (("time", "time_s"), ("optimal", "cost"), ("iterations", "iterations")):
            c = cells[f"sdp{i}.{q}|SDP"]
            assert c["paper"] == PAPER_TABLE_I["sdp"][i][pkey]
            assert c["ours"] is not None and c["ours"] > 0
            assert table[(c["row"], "SDP")][2] == num(c["ours"])
    text = readme.read_text()
    assert f"| Monte-Carlo runs per controller | {samples} |" in text
    assert f"| noise-bank seed | {seed} |" in text
    assert data["samples"] == samples and data["seed"] == seed


def _check_recomputation(runs: Path, out: Path, samples: int, seed: int, horizon: int | None) -> None:
    cells, data = _cells(out)
    mine, sc = _rerun_in_process(runs, samples, seed, horizon)
    osc, hcc = mine["osc"], next(r for r in mine.values() if r.controller == "hcc")
    assert osc.status == hcc.status == "ok", (osc.message, hcc.message)
    term = {"OSC w/": _terminal(osc), "HCC w/": _terminal(hcc)}
    goals = {1: sc.stack.tasks[0].goal, 2: sc.stack.tasks[1].goal}
    # the report's numbers (from the harness's workers and store) equal statistics of the re-simulated runs: the
    # same seed gives the same noise bank, the same policy the same closed loop, so only float rounding differs
    for col, tv in term.items():
        for task, pos in tv.items():
            var = pos.var(axis=0, ddof=1)
            mean = pos.mean(axis=0)
            for a, ax in enumerate(paper.PAPER_AXES[task]):
                assert cells[f"task{task}.var_{ax}|{col}"]["ours"] == pytest.approx(var[a], rel=1e-9, abs=1e-14)
                assert cells[f"task{task}.mean_{ax}|{col}"]["ours"] == pytest.approx(mean[a], rel=1e-9, abs=1e-12)
            l2 = float(np.linalg.norm(mean - goals[task]))
            assert cells[f"task{task}.l2_goal|{col}"]["ours"] == pytest.approx(l2, rel=1e-9)
    # the ratio: same runs (common random numbers), 100 var(HCC)/var(OSC)
    both = ~(osc.rollouts.diverged | hcc.rollouts.diverged)
    for task in (1, 2):
        fo = _ee_analytic if task == 1 else (lambda X: X[..., [0]])
        vo = fo(osc.rollouts.X[both, -1]).var(axis=0, ddof=1)
        vh = fo(hcc.rollouts.X[both, -1]).var(axis=0, ddof=1)
        for a, ax in enumerate(paper.PAPER_AXES[task]):
            c = cells[f"task{task}.ratio_{ax}|Ratio"]
            assert c["ours"] == pytest.approx(100 * vh[a] / vo[a], rel=1e-9)
            lo, hi = c["ci"]
            assert lo <= c["ours"] <= hi
    # OSC w/o is the reference rollout: its "mean" is the terminal task position of X_ref, exactly
    ee_ref = _ee_analytic(sc.X_ref[-1])
    assert cells["task1.mean_x|OSC w/o"]["ours"] == pytest.approx(ee_ref[0], abs=1e-12)
    assert cells["task1.mean_y|OSC w/o"]["ours"] == pytest.approx(ee_ref[1], abs=1e-12)
    assert cells["task2.mean_x|OSC w/o"]["ours"] == pytest.approx(sc.X_ref[-1, 0], abs=1e-12)
    assert cells["task2.mean_x|OSC w/o"]["ci"] is None
    # linear-model promise vs Monte Carlo: the MC covariance is the sample covariance of the terminal positions
    lin = {e["task"]: e for e in data["linear_vs_mc"]["HCC w/"]}
    mc_ee = np.cov(term["HCC w/"][1].T, ddof=1)
    assert np.allclose(lin["ee"]["mc_cov"], mc_ee, rtol=1e-9, atol=1e-14)
    L = np.linalg.cholesky(np.asarray(lin["ee"]["sigma_d"]))
    Li = np.linalg.inv(L)
    assert lin["ee"]["mc_over_sigma_d"] == pytest.approx(np.linalg.eigvalsh(Li @ mc_ee @ Li.T)[-1], rel=1e-9)
    # the linear prediction stored per stage is the policy's own
    pred = hcc.predictions["ee"]
    assert np.allclose(lin["ee"]["pred_cov"], np.asarray(pred.cov)[-1, :2, :2], rtol=1e-12, atol=1e-15)
    # the SDP's own guarantee on the linear model: predicted Σ_N ⪯ Σ^d (up to solver tolerance)
    for e in lin.values():
        assert e["pred_over_sigma_d"] <= 1.0 + 1e-4


def _check_png(path: Path) -> None:
    import matplotlib.image as mpimg

    assert path.is_file() and path.stat().st_size > 20_000
    img = mpimg.imread(path)
    assert img.ndim == 3 and img.shape[0] >= 300 and img.shape[1] >= 800
    rgb = (img[..., :3] * 255).astype(np.uint8).reshape(-1, 3)
    assert len(np.unique(rgb, axis=0)) > 100  # lines, tubes, markers: not a blank canvas
    assert (rgb.min(axis=1) < 200).mean() > 0.01  # a visible amount of ink


# ------------------------------------------------------------------------------------------------ the small run
@pytest.fixture(scope="module")
def small(tmp_path_factory):
    runs = tmp_path_factory.mktemp("paper-runs")
    out = tmp_path_factory.mktemp("paper")
    readme = _generate(runs, out, SAMPLES, SEED, HORIZON)
    return runs, out, readme


def test_every_table_cell_present_with_ours_and_paper(small) -> None:
    _, out, readme = small
    _check_every_cell(out, readme, SAMPLES, SEED)


def test_report_numbers_equal_independent_recomputation(small) -> None:
    runs, out, _ = small
    _check_recomputation(runs, out, SAMPLES, SEED, HORIZON)


def test_absolute_state_cost_from_stage_summaries_equals_the_mean_over_runs(small) -> None:
    """E Σ_τ xᵀ R x from the stored per-stage mean and covariance equals the plain mean over the re-simulated runs."""
    runs, _, _ = small
    data = paper.load_paper_data(runs)
    mine, sc = _rerun_in_process(runs, SAMPLES, SEED, HORIZON)
    hcc = next(r for r in mine.values() if r.controller == "hcc")
    keep = ~hcc.rollouts.diverged
    for i, t in enumerate(sc.stack.tasks):
        xs = np.asarray(hcc.task_states[i])[keep]
        direct = float(np.einsum("sti,ij,stj->s", xs, np.asarray(t.Rx), xs).mean())
        got = paper.absolute_state_cost(sc.stack, data.columns["HCC w/"], i)
        assert got["monte_carlo"] == pytest.approx(direct, rel=1e-9)
        m, C = np.asarray(hcc.predictions[t.name].mean), np.asarray(hcc.predictions[t.name].cov)
        lin = float(np.einsum("ti,ij,tj->", m, np.asarray(t.Rx), m) + np.einsum("ij,tji->", np.asarray(t.Rx), C))
        assert got["linear"] == pytest.approx(lin, rel=1e-12)


def test_common_random_numbers(small) -> None:
    """Every controller of a stack runs on one noise bank: the initial states of all its runs are equal."""
    runs, _, _ = small
    mine, _ = _rerun_in_process(runs, SAMPLES, SEED, HORIZON)
    osc, hcc = mine["osc"], next(r for r in mine.values() if r.controller == "hcc")
    assert osc.rollouts.X.shape[0] == hcc.rollouts.X.shape[0] == SAMPLES
    assert np.array_equal(osc.rollouts.X[:, 0], hcc.rollouts.X[:, 0])


def test_figures_are_nontrivial_pngs(small) -> None:
    _, out, readme = small
    for name in ("fig1_tasks.png", "fig2_terminal.png"):
        _check_png(out / name)
        assert f"]({name})" in readme.read_text()


def test_per_step_reading_is_infeasible(small) -> None:
    """E12: per step, the last noise sample alone gives the cart Var ≥ W_00 = 0.03 > Σ^d = 0.02."""
    _, out, readme = small
    from hccbench.taskfile import resolve_task

    st = resolve_task(paper.PAPER_TASK)
    ps = json.loads((out / "table1.json").read_text())["per_step"]["readings"]
    cart_ps = next(f for f in ps["per-step"]["floors"] if f["task"] == "cart")
    cart_in = next(f for f in ps["intensity"]["floors"] if f["task"] == "cart")
    # cart x = q[0]: J = [1, 0, 0], so the floor is W_00 (per step) and W_00 Δt (intensity), exactly
    assert cart_ps["floor_diag"][0] == pytest.approx(st.W[0, 0], rel=1e-12)
    assert cart_in["floor_diag"][0] == pytest.approx(st.W[0, 0] * st.dt, rel=1e-12)
    assert cart_ps["min_eig_sigma_d_minus_floor"] == pytest.approx(float(st.tasks[1].sigma_d[0, 0] - st.W[0, 0]))
    assert all(f["min_eig_sigma_d_minus_floor"] > 0 for f in ps["intensity"]["floors"])
    assert ps["intensity"]["loader"] == "accepted"
    assert "noise floor" in ps["per-step"]["loader"]
    assert ps["per-step"]["hcc_status"] == "infeasible"
    assert "infeasible" in readme.read_text()


def test_report_states_its_configuration_and_failures(small) -> None:
    _, out, readme = small
    text = readme.read_text()
    assert f"horizon N = {HORIZON} instead of the paper's 30" in text  # a reduced run is labelled as such
    assert "chance `lmax`" in text
    for needle in ("E12", "E9", "E15", "K_p = 16", "K_d = 8", "(0.0001, 0.2)", "validation caveat"):
        assert needle in text, needle
    # the calibrated stack's hcc is infeasible at N = 10: a recorded status, listed, its column absent
    failed = json.loads((out / "table1.json").read_text())["failed"]
    assert [(f["task"], f["status"]) for f in failed] == [("dipc_paper_calibrated", "infeasible")]
    sec = text.split("## 7. Failures and notes", 1)[1]
    assert "`dipc_paper_calibrated`" in sec and "`infeasible`" in sec
    cells, _ = _cells(out)
    assert "task1.mean_x|OSC w/ (calibrated)" in cells and "task1.mean_x|HCC w/ (calibrated reference)" not in cells
    assert "Software" in text and "Hardware" in text  # the one provenance block


def test_rendering_is_a_function_of_the_store(small, tmp_path) -> None:
    """Rendering again from the same store (through the CLI) gives the same table1.json cells."""
    runs, out, _ = small
    again = tmp_path / "again"
    assert cli.main(["report", str(runs), "--template", "paper", "--out", str(again), "--allow-dirty"]) == 0
    a = json.loads((out / "table1.json").read_text())
    b = json.loads((again / "table1.json").read_text())
    assert a["cells"] == b["cells"] and a["linear_vs_mc"] == b["linear_vs_mc"]


def test_ellipse_is_the_chi2_level_set() -> None:
    c = np.array([1.0, -2.0])
    S = np.array([[0.02, 0.004], [0.004, 0.01]])
    pts = paper._ellipse_xy(c, S, 0.95)
    d = pts - c
    q = np.einsum("ni,ij,nj->n", d, np.linalg.inv(S), d)
    assert np.allclose(q, stats.chi2.ppf(0.95, 2), rtol=1e-10)


def test_format_and_ratio() -> None:
    assert given(None) == "–" and given(float("nan")) == "–"
    assert given(6557.8) == "6557.8" and given(-0.003) == "-0.003" and given(12) == "12"
    assert paper.ratio(1.0, 0.0) is None and paper.ratio(None, 2.0) is None
    assert paper.ratio(3.0, 1.5) == 2.0


def test_report_usage_errors(capsys, tmp_path) -> None:
    assert cli.main(["report", str(tmp_path), "--template", "nope", "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip()
    assert "'nope'" in err and "paper" in err and "sweep" in err and "\n" not in err
    none = ["report", str(tmp_path / "none"), "--template", "paper", "--out", str(tmp_path / "o"), "--allow-dirty"]
    assert cli.main(none) == 2
    err = capsys.readouterr().err.strip()
    assert "no results store" in err and "\n" not in err
    assert not (tmp_path / "o").exists()


def test_cli_bad_solver_is_a_one_line_error(capsys, tmp_path) -> None:
    args = ["--solver", "nope", "--samples", "5", "--runs", str(tmp_path / "r"), "--out", str(tmp_path / "x")]
    assert paper.main([*args, "--allow-dirty"]) == 2
    err = capsys.readouterr().err.strip()
    assert "'nope'" in err and "clarabel" in err and "\n" not in err
    assert not (tmp_path / "x").exists() and not (tmp_path / "r").exists()


# ------------------------------------------------------------------------------------------------ full size
@pytest.mark.slow
def test_full_size_regeneration(tmp_path) -> None:
    """The committed report's commands: 1000 runs, seed 0, N = 30, chance constraints on (minutes)."""
    runs, out = tmp_path / "runs", tmp_path / "out"
    readme = _generate(runs, out, 1000, 0, None)
    _check_every_cell(out, readme, 1000, 0)
    _check_recomputation(runs, out, 1000, 0, None)
    for name in ("fig1_tasks.png", "fig2_terminal.png"):
        _check_png(out / name)
    assert not re.search(r"Not the full paper configuration", readme.read_text())
    cells, _ = _cells(out)
    assert "task1.mean_x|HCC w/ (calibrated reference)" in cells
