"""The paper reproduction report (hccbench.paper): every Table I cell, numbers equal to a recomputation, figures.

The default run regenerates the report at a small size: 60 Monte-Carlo runs, seed 0, and the paper scenario at
horizon N = 10 (``dipc_paper`` with ``horizon=10``, chance constraints ON; ~6 s of SDP). The full N = 30
chance-constrained ``hcc`` solve alone uses most of the ~60 s budget of this file's default run (measured for
the committed report on the shared 2-core machine: 47 s of prepare, task 1 18 s, task 2 27 s on Clarabel after
its retry ladder; the same solve took 1400 s for task 2 with the earlier ladder that turned chordal
decomposition off first), so the full-size regeneration (1000 runs, N = 30) is the ``@pytest.mark.slow`` test.

The recomputations are independent of hccbench.metrics and hccbench.robot: the DIPC end-effector is
``(x + sin θ1 + sin(θ1 + θ2), cos θ1 + cos(θ1 + θ2))`` (unit links, docs/method.md 8), the cart x is ``q[0]``.
"""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

import numpy as np
import pytest
from scipy import stats

from hccbench import paper
from hccbench.paper import PAPER_TABLE_I, fmt_num

SAMPLES, SEED, HORIZON = 60, 0, 10


# ------------------------------------------------------------------------------------------------ helpers
def _generate(out: Path, samples: int, seed: int, horizon: int | None):
    stack = paper.paper_stack(horizon=horizon)
    pr = paper.run_paper(samples, seed, "clarabel", stack=stack, command="pytest tests/test_paper.py")
    readme = paper.write_paper_report(out, pr.scenario, pr.runs, pr.metrics, pr.meta)
    return pr, readme


def _run(pr, controller: str, noise: bool = True):
    return next(r for r in pr.runs.values() if r.controller == controller and r.noise == noise)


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


def _cells(out: Path) -> dict[str, dict]:
    data = json.loads((out / "table1.json").read_text())
    return {c["key"]: c for c in data["cells"]}, data


def _check_every_cell(pr, out: Path, readme: Path) -> None:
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
            assert row[2] == fmt_num(c["ours"]) and row[5] == fmt_num(pval), (key, row)
            expected += 1
    assert expected == sum(len(v) for v in PAPER_TABLE_I["results"].values()) == 24  # all of Table I
    for i in (1, 2):
        for q, pkey in (("time", "time_s"), ("optimal", "cost"), ("iterations", "iterations")):
            c = cells[f"sdp{i}.{q}|SDP"]
            assert c["paper"] == PAPER_TABLE_I["sdp"][i][pkey]
            assert c["ours"] is not None and c["ours"] > 0
            assert table[(c["row"], "SDP")][2] == fmt_num(c["ours"])
    text = readme.read_text()
    assert f"| Monte-Carlo runs per controller | {pr.meta['samples']} |" in text
    assert f"| noise-bank seed | {pr.meta['seed']} |" in text
    assert data["samples"] == pr.meta["samples"] and data["seed"] == pr.meta["seed"]


def _check_recomputation(pr, out: Path) -> None:
    cells, data = _cells(out)
    sc = pr.scenario
    osc, hcc, ref = _run(pr, "osc"), _run(pr, "hcc"), _run(pr, "osc", noise=False)
    term = {"OSC w/": _terminal(osc), "HCC w/": _terminal(hcc)}
    goals = {1: sc.stack.tasks[0].goal, 2: sc.stack.tasks[1].goal}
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
    assert cells["task2.mean_x|OSC w/o"]["ci"] is None and ref.rollouts.X.shape[0] == 1
    # linear-model promise vs Monte Carlo: the MC covariance is the sample covariance of the terminal positions
    lin = {e["task"]: e for e in data["linear_vs_mc"]["HCC w/"]}
    mc_ee = np.cov(term["HCC w/"][1].T, ddof=1)
    assert np.allclose(lin["ee"]["mc_cov"], mc_ee, rtol=1e-9, atol=1e-14)
    L = np.linalg.cholesky(np.asarray(lin["ee"]["sigma_d"]))
    Li = np.linalg.inv(L)
    assert lin["ee"]["mc_over_sigma_d"] == pytest.approx(np.linalg.eigvalsh(Li @ mc_ee @ Li.T)[-1], rel=1e-9)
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
    out = tmp_path_factory.mktemp("paper")
    pr, readme = _generate(out, SAMPLES, SEED, HORIZON)
    return pr, out, readme


def test_every_table_cell_present_with_ours_and_paper(small) -> None:
    pr, out, readme = small
    _check_every_cell(pr, out, readme)


def test_report_numbers_equal_independent_recomputation(small) -> None:
    pr, out, _ = small
    _check_recomputation(pr, out)


def test_common_random_numbers(small) -> None:
    pr, _, _ = small
    osc, hcc = _run(pr, "osc"), _run(pr, "hcc")
    assert osc.rollouts.X.shape[0] == hcc.rollouts.X.shape[0] == SAMPLES
    assert np.array_equal(osc.rollouts.X[:, 0], hcc.rollouts.X[:, 0])


def test_figures_are_nontrivial_pngs(small) -> None:
    _, out, readme = small
    for name in ("fig1_tasks.png", "fig2_terminal.png"):
        _check_png(out / name)
        assert f"]({name})" in readme.read_text()


def test_per_step_reading_is_infeasible(small) -> None:
    """E12: per step, the last noise sample alone gives the cart Var ≥ W_00 = 0.03 > Σ^d = 0.02."""
    pr, out, readme = small
    st = pr.scenario.stack
    ps = pr.meta["per_step"]["readings"]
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


def test_report_states_its_configuration(small) -> None:
    pr, _, readme = small
    text = readme.read_text()
    assert f"horizon N = {HORIZON} instead of the paper's 30" in text  # a reduced run is labelled as such
    assert "chance `lmax`" in text
    # every difference the report must discuss
    for needle in ("E12", "E9", "E15", "K_p = 16", "K_d = 8", "(0.0001, 0.2)", "validation caveat"):
        assert needle in text, needle


def test_rerender_from_saved_runs_gives_the_same_table(small, tmp_path) -> None:
    pr, out, _ = small
    pkl = paper.save_runs(tmp_path / "runs.pkl", pr)
    again = tmp_path / "again"
    assert paper.main(["--from-runs", str(pkl), "--out", str(again), "--allow-dirty"]) == 0
    a = json.loads((out / "table1.json").read_text())["cells"]
    b = json.loads((again / "table1.json").read_text())["cells"]
    assert a == b
    assert "Rendered from saved runs" in (again / "README.md").read_text()


def test_ellipse_is_the_chi2_level_set() -> None:
    c = np.array([1.0, -2.0])
    S = np.array([[0.02, 0.004], [0.004, 0.01]])
    pts = paper._ellipse_xy(c, S, 0.95)
    d = pts - c
    q = np.einsum("ni,ij,nj->n", d, np.linalg.inv(S), d)
    assert np.allclose(q, stats.chi2.ppf(0.95, 2), rtol=1e-10)


def test_format_and_ratio() -> None:
    assert fmt_num(None) == "–" and fmt_num(float("nan")) == "–"
    assert fmt_num(0.0123456) == "0.01235" and fmt_num(809.4) == "809.4" and fmt_num(12) == "12"
    assert paper.ratio(1.0, 0.0) is None and paper.ratio(None, 2.0) is None
    assert paper.ratio(3.0, 1.5) == 2.0


def test_cli_bad_solver_is_a_one_line_error(capsys, tmp_path) -> None:
    assert paper.main(["--solver", "nope", "--samples", "5", "--out", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err.strip()
    assert "'nope'" in err and "clarabel" in err and "\n" not in err
    assert not (tmp_path / "x").exists()


def test_cli_bad_samples(capsys, tmp_path) -> None:
    assert paper.main(["--samples", "1", "--horizon", "5", "--out", str(tmp_path / "y")]) == 2
    assert "--samples" in capsys.readouterr().err


# ------------------------------------------------------------------------------------------------ full size
@pytest.mark.slow
def test_full_size_regeneration(tmp_path) -> None:
    """The committed report's command: 1000 runs, seed 0, N = 30, chance constraints on (minutes)."""
    pr, readme = _generate(tmp_path, 1000, 0, None)
    assert pr.scenario.stack.horizon == 30
    assert _run(pr, "hcc").status == "ok", _run(pr, "hcc").message
    _check_every_cell(pr, tmp_path, readme)
    _check_recomputation(pr, tmp_path)
    for name in ("fig1_tasks.png", "fig2_terminal.png"):
        _check_png(tmp_path / name)
    assert not re.search(r"Not the full paper configuration", readme.read_text())
