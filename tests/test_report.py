"""Reports: the headline and the per-stack tables recomputed independently from the store, pooling over seeds,
SDP diagnostics, plots, HTML, the statistics helpers against closed forms."""

from __future__ import annotations

import ast
import math
import re
import sqlite3
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import scipy.linalg
from scipy import stats

from hccbench import cli, fmt
from hccbench.backend_stats import performance_profile, shifted_geometric_mean
from hccbench.cellgroups import groups
from hccbench.document import Block, from_template, render_html, render_markdown
from hccbench.report import HEADLINE_HEADER, build_report, headline, write_report
from hccbench.sdp_diagnostics import cell_diagnostics, flatten_diagnostics, level_diagnostics
from hccbench.store import Store

LEVEL = 0.95


def _run(*args: str) -> None:
    proc = subprocess.run([sys.executable, "-m", "hccbench.cli", *args], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr


@pytest.fixture(scope="module")
def sweep(tmp_path_factory) -> Path:
    """Two seeds of osc/hqp/hcc on the DIPC at N = 6, plus an HCC cell whose SDP fails (1 µs limit)."""
    out = tmp_path_factory.mktemp("report")
    common = ["--task", "dipc_paper", "--horizon", "6", "--samples", "8", "--seeds", "0,1", "--out", str(out)]
    common += ["--plain", "--no-report", "--jobs", "2"]
    _run("run", *common, "--controller", "osc,hqp,hcc", "--record")
    _run("run", *common, "--controller", "hcc", "--sdp-time-limit", "1e-6", "--no-record", "--allow-failures")
    return out


@pytest.fixture(scope="module")
def report(sweep) -> str:
    """The Markdown report of the sweep (written once, with the HTML beside it)."""
    assert write_report(sweep) == sweep / "report.html"
    return (sweep / "report.md").read_text()


def _cells(out: Path) -> list[dict]:
    with Store(out, create=False) as st:
        return st.cells()


def _section(text: str, title: str) -> str:
    start = text.index(f"\n## {title}")
    end = text.find("\n## ", start + 5)
    return text[start : end if end > 0 else None]


def _table_rows(section: str) -> list[list[str]]:
    rows = []
    for line in section.splitlines():
        if line.startswith("| ") and not line.startswith("|:"):
            rows.append([c.strip() for c in re.split(r"(?<!\\)\|", line.strip())[1:-1]])
    return rows


def _pooled_samples(out: Path, label: str, task: str) -> np.ndarray:
    """The terminal samples of every seed of a label, read with plain sqlite (not through hccbench)."""
    con = sqlite3.connect(out / "results.sqlite")
    rows = con.execute(
        "SELECT s.rows, s.cols, s.data FROM samples s JOIN cells c ON c.cell_key = s.cell_key"
        " WHERE c.label = ? AND s.task = ? AND c.status = 'ok' ORDER BY c.seed",
        (label, task),
    ).fetchall()
    con.close()
    return np.concatenate([np.frombuffer(d, dtype="<f8").reshape(r, k) for r, k, d in rows], axis=0)


def _config_tasks(cells: list[dict]) -> list[dict]:
    return next(c for c in cells if c["status"] == "ok")["config"]["stack"]["tasks"]


# ------------------------------------------------------------------------------------------- headline
def test_headline_numbers_equal_the_store(sweep, report):
    cells = _cells(sweep)
    tasks = _config_tasks(cells)
    with Store(sweep, create=False) as st:
        rows = {r.label: r for r in headline(groups(st, cells))}
    assert set(rows) == {"osc", "hqp", "hcc[clarabel]", "hcc[clarabel]{time_limit=1e-06}"}
    assert rows["hcc[clarabel]{time_limit=1e-06}"].status == "time_limit"
    osc = _pooled_samples(sweep, "osc", "ee")
    assert osc.shape == (16, 2)  # 2 seeds x 8 runs, nothing diverged
    for lab in ("osc", "hqp", "hcc[clarabel]"):
        r = rows[lab]
        ok = [c for c in cells if c["label"] == lab and c["status"] == "ok"]
        x = _pooled_samples(sweep, lab, "ee")
        # level-1 variance: trace of the pooled unbiased covariance against OSC's
        assert r.level1_trace == pytest.approx(np.trace(np.cov(x.T)), rel=1e-12)
        assert r.level1_ratio == pytest.approx(100 * np.trace(np.cov(x.T)) / np.trace(np.cov(osc.T)), rel=1e-12)
        assert r.level1_ci[0] <= r.level1_ci[1]
        # promise: the largest generalized eigenvalue over the tasks, by LAPACK's generalized solver
        lam = []
        for t in tasks:
            s = _pooled_samples(sweep, lab, t["name"])
            lam.append(scipy.linalg.eigh(np.atleast_2d(np.cov(s.T)), np.asarray(t["sigma_d"]), eigvals_only=True)[-1])
        assert r.promise == pytest.approx(max(lam), rel=1e-9)
        assert r.promises == (lab == "hcc[clarabel]")
        # hierarchy violation: the stored per-seed fractions pooled by their run counts
        used = [c["metrics"]["used"] for c in ok]
        hv = sum(round(c["metrics"]["hv_frac.ee>cart"] * n) for c, n in zip(ok, used)) / sum(used)
        assert r.hv == pytest.approx(hv, abs=1e-12) and r.hv_pair == "ee>cart"
        lo, hi = stats.beta.ppf([0.025, 0.975], [hv * 16, hv * 16 + 1], [16 - hv * 16 + 1, 16 - hv * 16])
        assert r.hv_ci == pytest.approx([0.0 if hv == 0 else lo, 1.0 if hv == 1 else hi], rel=1e-9)
        # chance: per-stage satisfactions averaged with the runs as weights, worst task against its eta
        worst = None
        for t in tasks:
            frac = sum(np.asarray(c["metrics"][f"{t['name']}.chance"]) * n for c, n in zip(ok, used)) / sum(used)
            if worst is None or frac.min() - t["eta"] < worst[0]:
                worst = (frac.min() - t["eta"], frac.min(), t["name"])
        assert r.chance == pytest.approx(worst[1], abs=1e-12) and r.chance_task == worst[2]
        assert r.diverged == sum(c["metrics"]["diverged"] for c in ok) and r.samples == 16
        assert r.prepare == max(c["prepare_time"] for c in ok)
    # the printed table says the same, in the one number format
    table = _table_rows(_section(report, "Headline"))
    assert table[0] == HEADLINE_HEADER
    body = {row[1]: row for row in table[1:]}
    assert set(body) == {"osc", "hqp", "hcc", "hcc{time_limit=1e-06}"}  # short labels
    assert body["hcc{time_limit=1e-06}"][2] == "failed: time_limit"
    h = rows["hcc[clarabel]"]
    assert fmt.with_ci(h.level1_ratio, h.level1_ci, "%") in body["hcc"][2]
    assert body["hcc"][3].endswith(fmt.with_ci(h.promise, h.promise_ci))
    assert body["hcc"][6] == "0/16" and body["hcc"][7] == fmt.num(h.prepare)
    assert body["osc"][2] == f"tr Σ̂_N = {fmt.num(rows['osc'].level1_trace, 'm²')}"
    assert table[1][0] == "dipc_paper N=6" and all(row[0] == "" for row in table[2:])


def test_one_seed_pooled_is_the_stored_metrics(sweep):
    cells = [c for c in _cells(sweep) if c["seed"] == 0]
    with Store(sweep, create=False) as st:
        (g,) = groups(st, cells)
    for lab, pm in g.pooled.items():
        stored = g.ok(lab)[0]["metrics"]
        skip = (".var_ratio_",) if lab == "osc w/o" else ()  # the reference has no ratio to itself
        diff = {k for k, v in stored.items() if not any(s in k for s in skip) and pm.get(k, "missing") != v}
        assert diff == set(), lab


def test_headline_comes_first_with_a_verdict(report):
    assert report.index("## Headline") < report.index("## Contents") < report.index("## Results by robot and task")
    verdict = next(line for line in _section(report, "Headline").splitlines() if line.startswith("- **dipc_paper"))
    assert "lowest level-1 variance" in verdict or "no controller has a lower" in verdict
    assert "hcc's promise" in verdict
    assert "Student-t interval over seeds" not in report and "±" not in report


# ------------------------------------------------------------------------------------------- full tables
def test_stack_table_pools_the_seeds_with_units(sweep, report):
    table = _table_rows(_section(report, "Results by robot and task"))
    header = table[0]
    assert header[:4] == ["metric", "unit", "osc w/o", "osc"]
    rows = {r[0]: r for r in table[1:]}
    assert rows["ee.var_x"][1] == "m²" and rows["ee.mean_z"][1] == "m" and rows["cart.mean_q0"][1] == "m"
    assert rows["ee.var_ratio_x"][1] == "%" and rows["prepare_time"][1] == "s"
    assert "**task ee** (level 1, η = 0.990)" in rows and "**task cart** (level 2, η = 0.990)" in rows
    for lab in ("osc", "hqp", "hcc[clarabel]"):
        x = _pooled_samples(sweep, lab, "ee")[:, 0]
        n = x.size
        var = x.var(ddof=1)
        ci = ((n - 1) * var / stats.chi2.ppf(0.975, n - 1), (n - 1) * var / stats.chi2.ppf(0.025, n - 1))
        assert rows["ee.var_x"][header.index(lab)] == fmt.with_ci(var, ci)
        m = x.mean()
        half = stats.t.ppf(0.975, n - 1) * x.std(ddof=1) / math.sqrt(n)
        assert rows["ee.mean_x"][header.index(lab)] == fmt.with_ci(m, (m - half, m + half))
    ok = [c for c in _cells(sweep) if c["status"] == "ok"]
    for lab in header[2:]:
        mine = [c for c in _cells(sweep) if c["label"] == lab]
        assert rows["cells ok / total"][header.index(lab)] == f"{sum(c['status'] == 'ok' for c in mine)} / {len(mine)}"
    assert rows["clip_events"][header.index("osc")] == str(
        sum(c["metrics"]["clip_events"] for c in ok if c["label"] == "osc")
    )


def test_sdp_diagnostics_backends_and_failures(sweep, report):
    cells = _cells(sweep)
    diag = _table_rows(_section(report, "SDP diagnostics"))
    hcc = next(c for c in cells if c["label"] == "hcc[clarabel]" and c["seed"] == 0)
    levels = level_diagnostics(hcc["info"], ["ee", "cart"])
    assert [lev.task for lev in levels] == ["ee", "cart"]
    mine = [r for r in diag[1:] if r[1] == "hcc[clarabel]" or r[1] == "hcc"]
    for r, lev in zip(mine, levels):
        assert r[2] == lev.task and r[5] == fmt.num(lev.iterations) and r[10] == fmt.num(lev.psd_min_eig)
        assert r[8] == (fmt.num(lev.objective) if lev.ok else "–")  # no cost for a status other than ok
    sdp = _table_rows(_section(report, "SDP back-ends"))
    row = next(r for r in sdp[1:] if r[0] == "clarabel")
    probs = {}
    for c in sorted((c for c in cells if c["solver"] == "clarabel"), key=lambda c: c["seed"]):
        probs.setdefault(c["label"], c)
    assert len(probs) == 2
    ok = [c for c in probs.values() if c["status"] == "ok"]
    assert row[2] == "2" and row[3] == f"{fmt.num(100 * len(ok) / 2)} % ({len(ok)}/2)"
    charged = [c["prepare_time"] if c["status"] == "ok" else 1800.0 for c in probs.values()]
    sgm = math.exp(np.mean(np.log(np.asarray(charged) + 1.0))) - 1.0  # shift 1 s, failures at the limit
    assert row[4] == fmt.num(sgm) and row[5] == "1.00"
    fails = _table_rows(_section(report, "Failures"))[1:]
    assert len(fails) == sum(c["status"] != "ok" for c in cells) == 2
    assert all(f[1] == "hcc[clarabel]{time_limit=1e-06}" and f[3] == "time_limit" and f[4] for f in fails)


def test_level_diagnostics_adapter_schemas():
    hcc_info = {"tasks": {"b": {"status": "inaccurate", "objective": 3.0, "iterations": 7,
                                "solver": {"backend": "clarabel", "psd_min_eig": -1e-9, "eq_residual": 0.0}},
                          "a": {"status": "optimal", "objective": 2.0, "setup_time": 0.1}}}  # fmt: skip
    levels = level_diagnostics(hcc_info, ["a", "b"])
    assert [lev.task for lev in levels] == ["a", "b"]
    assert levels[0].objective == 2.0 and levels[0].setup_time == 0.1
    assert levels[1].objective is None and levels[1].psd_min_eig == -1e-9 and levels[1].method == "clarabel"
    fast_info = {"tasks": [{"name": "ee", "solver_status": "optimal", "method": "riccati-dual", "dual_gap": 7e-8,
                            "objective": float("nan"), "solver_setup_time": 0.0, "accepted": True}]}  # fmt: skip
    (lev,) = level_diagnostics({"base_info": fast_info})  # hcc-iter wraps its base formulation
    assert lev.dual_gap == 7e-8 and lev.objective is None and lev.accepted is True
    flat = flatten_diagnostics(fast_info)
    assert flat["sdp.ee.dual_gap"] == 7e-8 and flat["sdp.ee.status"] == "optimal" and "sdp.ee.objective" not in flat
    assert level_diagnostics({"qp_failures": 0}) == [] and level_diagnostics(None) == []


def test_cell_diagnostics_for_export(sweep):
    hcc = next(c for c in _cells(sweep) if c["label"] == "hcc[clarabel]")
    flat = cell_diagnostics(hcc)
    assert list(flat)[0].startswith("sdp.ee.")  # priority order, not the store's sorted keys
    levels = {lv["name"]: lv for lv in hcc["info"]["levels"]}  # the typed solve report
    assert flat["sdp.cart.iterations"] == levels["cart"]["iterations"]
    assert all(isinstance(v, str | int | float | bool) for v in flat.values())


# ------------------------------------------------------------------------------------------- files
def test_plots_and_html(sweep, report):
    images = re.findall(r"!\[[^\]]*\]\(([^)]+)\)", report)
    assert sum("terminal" in p for p in images) == 2 and sum("variance" in p for p in images) == 1
    assert "plots/sdp_solve_times.png" in images and "plots/sdp_performance_profile.png" in images
    for p in images:
        assert (sweep / p).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    html = (sweep / "report.html").read_text()
    assert html.startswith("<!DOCTYPE html>") and html.rstrip().endswith("</html>")
    assert html.count("<img src='data:image/png;base64,") == len(images)  # self-contained
    assert "<table id='headline'>" in html
    for c in _cells(sweep):
        assert c["cell_key"][:16] in html and c["cell_key"][:16] in report
    for heading in ("Software", "Hardware", "Settings", "Failures", "Recordings", "SDP diagnostics"):
        assert f"## {heading}" in report
    for needle in ("numpy", "scipy", "pin", "clarabel", "BLAS", "BLAS threads (workers)", "CPU", "time limit"):
        assert needle in report
    assert "@" not in _section(report, "Hardware")  # no user@host


def test_recordings_are_linked(sweep, report):
    cells = _cells(sweep)
    recs = {c["recording_path"] for c in cells if c["recording_path"]}
    # one recording per comparison of the first invocation, named <robot>_<task>_seed<seed>.rrd
    assert recs == {"recordings/dipc_dipc_paper_seed0.rrd", "recordings/dipc_dipc_paper_seed1.rrd"}
    assert all(c["recording_path"] for c in cells if c["status"] == "ok")
    section = _section(report, "Recordings")
    for r in recs:
        assert (sweep / r).stat().st_size > 0 and f"[{r}]({r})" in section


def test_report_command(sweep, report, tmp_path, capsys):
    assert cli.main(["report", str(sweep), "--format", "html"]) == 0
    assert capsys.readouterr().out.strip() == str(sweep / "report.html")
    assert cli.main(["report", str(tmp_path / "empty")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "no results store" in err


def test_export_matches_store(sweep):
    assert cli.main(["export", str(sweep), "--format", "csv"]) == 0
    con = sqlite3.connect(sweep / "results.sqlite")
    n = con.execute("SELECT count(*) FROM cells").fetchone()[0]
    con.close()
    lines = (sweep / "results.csv").read_text().splitlines()
    assert len(lines) == n + 1


def test_report_without_plots_is_blocks(sweep):
    blocks = build_report(sweep, plots=False)
    assert not any(b.kind == "img" for b in blocks)
    assert next(b for b in blocks if b.kind == "table").id == "headline"


# ------------------------------------------------------------------------------------------- templates
def test_template_blocks_and_missing_values():
    text = "# T ${x}\n\n## A\n\n${contents}\n\n- one\n- two ${x}\n\n${tab}\n\n> small ${x}\n\n## B\n\nend"
    blocks = from_template(text, {"x": 3}, {"tab": [Block("table", ["a"], [["1"]])]})
    kinds = [b.kind for b in blocks]
    assert kinds == ["h", "h", "ul", "ul", "table", "note", "h", "p"]
    assert blocks[0].b == "T 3" and blocks[2].a == ["[B](#b)"] and blocks[3].a == ["one", "two 3"]
    md = render_markdown(blocks)
    assert "| a |" in md and "> small 3" in md
    html = render_html(blocks, "t")
    assert '<li><a href="#b">B</a></li>' in html and "<p class='note'>small 3</p>" in html
    with pytest.raises(KeyError):
        from_template("${missing}", {}, {})
    with pytest.raises(KeyError):
        from_template("text ${missing}", {}, {})


def test_no_import_cycle_in_the_report_layer():
    # the report layer imports downwards only: plots and sections never import the report that uses them
    root = Path(__file__).resolve().parents[1] / "hccbench"
    layer = ["report", "report_plots", "report_sections", "cellgroups", "backend_stats", "document", "fmt", "style",
             "jsonable", "sdp_diagnostics", "metrics"]  # fmt: skip
    imports = {}
    for mod in layer:
        tree = ast.parse((root / f"{mod}.py").read_text())
        names = {a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
        names |= {n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and n.module}
        names |= {f"hccbench.{a.name}" for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)
                  and n.module == "hccbench" for a in n.names}  # fmt: skip
        imports[mod] = {x.removeprefix("hccbench.") for x in names if x.startswith("hccbench.")}

    def reach(m: str, seen: set[str]) -> set[str]:
        for d in imports.get(m, ()):
            if d not in seen:
                seen.add(d)
                reach(d, seen)
        return seen

    for mod in layer:
        assert mod not in reach(mod, set()), f"import cycle through hccbench.{mod}"
    assert "report" not in imports["report_plots"]


# ------------------------------------------------------------------------------------------- statistics
def test_shifted_geometric_mean_closed_forms():
    assert shifted_geometric_mean([3.0, 3.0, 3.0], 1.0) == pytest.approx(3.0)
    a, b, s = 0.2, 7.0, 1.0
    assert shifted_geometric_mean([a, b], s) == pytest.approx(math.sqrt((a + s) * (b + s)) - s)
    assert shifted_geometric_mean([a, b], 0.0) == pytest.approx(math.sqrt(a * b))
    with pytest.raises(ValueError):
        shifted_geometric_mean([-1.0, 2.0])


def test_performance_profile_by_hand():
    times = {
        "a": {"p1": 1.0, "p2": 4.0, "p3": math.inf},
        "b": {"p1": 2.0, "p2": 2.0, "p3": 3.0},
    }
    taus, rho = performance_profile(times)
    at = {t: i for i, t in enumerate(taus)}
    i1 = at[1.0]
    # τ = 1: a is best on p1, b on p2 and p3
    assert rho["a"][i1] == pytest.approx(1 / 3) and rho["b"][i1] == pytest.approx(2 / 3)
    # from τ = 2 on, b has every problem (ratio 2 on p1); a never reaches p3 (failed)
    j = int(np.searchsorted(taus, 2.0))
    assert rho["b"][j] == 1.0 and rho["a"][-1] == pytest.approx(2 / 3)
    assert np.all(np.diff(rho["a"]) >= 0) and np.all(np.diff(rho["b"]) >= 0)


def test_environment_is_the_provenance_block_without_host_names():
    import getpass
    import json
    import platform

    from hccbench.report import environment

    env = environment(["clarabel"])
    assert {"git", "versions", "machine", "date", "solvers"} <= set(env)
    assert env["solvers"]["clarabel"] and env["cores"] == env["machine"]["logical_cores"]
    text = json.dumps(env)
    assert platform.node() not in text and f"{getpass.getuser()}@" not in text
