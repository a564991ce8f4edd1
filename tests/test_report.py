"""Reports: every cell of the store appears with its numbers, aggregates recomputed independently, plots,
HTML, the statistics helpers against closed forms."""

from __future__ import annotations

import math
import re
import sqlite3
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy import stats

from hccbench import cli
from hccbench.report import fmt, mean_interval, performance_profile, shifted_geometric_mean, write_report
from hccbench.store import Store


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
    """The Markdown report of the sweep (written once)."""
    return write_report(sweep).read_text()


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


def test_every_cell_and_its_numbers(sweep, report):
    text = report
    cells = _cells(sweep)
    assert len(cells) == 10  # 2 seeds × (osc w/o, osc, hqp, hcc, failing hcc)
    rows = _table_rows(_section(text, "Appendix: every cell"))
    header, body = rows[0], rows[1:]
    assert header == ["cell", "stack", "N", "controller", "seed", "runs", "status", "metrics"]
    by_key = {r[0]: r for r in body}
    assert len(by_key) == len(cells) == len(body)
    for c in cells:
        r = by_key[c["cell_key"][:16]]
        assert r[1:7] == [f"{c['robot']}/{c['task']}", str(c["horizon"]), c["label"], str(c["seed"]),
                          str(c["samples"]), c["status"]]  # fmt: skip
        if c["status"] != "ok":
            continue
        printed = dict(kv.split("=", 1) for kv in r[7].split("; "))
        expected = {
            k: fmt(v)
            for k, v in c["metrics"].items()
            if isinstance(v, bool | int | float) and not (isinstance(v, float) and math.isnan(v))
        }
        assert printed == expected  # every scalar metric, and nothing else, at 6 significant digits


def test_stack_tables_recomputed_from_the_store(sweep, report):
    text = report
    cells = _cells(sweep)
    table = _table_rows(_section(text, "Results by robot and task"))
    header = table[0]
    assert header[0] == "metric" and header[1:3] == ["osc w/o", "osc"]
    rows = {r[0]: r[1:] for r in table[1:]}
    for j, lab in enumerate(header[1:]):
        mine = [c for c in cells if c["label"] == lab]
        ok = [c for c in mine if c["status"] == "ok"]
        assert rows["cells ok / total"][j] == f"{len(ok)} / {len(mine)}"
        for name in ("ee.var_x", "cart.l2_goal", "ee.var_ratio_x", "hv_frac.ee>cart"):
            vals = [c["metrics"].get(name) for c in ok]
            vals = [v for v in vals if isinstance(v, int | float)]
            entry = rows[name][j]
            if not vals:
                assert entry == "–"
                continue
            # two seeds: the mean over seeds ± the Student-t half-width over seeds
            mean = float(np.mean(vals))
            assert entry.startswith(fmt(mean)), (lab, name, entry)
            if len(vals) == 2 and vals[0] != vals[1]:
                lo, hi = stats.t.interval(0.95, 1, loc=mean, scale=np.std(vals, ddof=1) / math.sqrt(2))
                assert f"± {(hi - lo) / 2:.2g}" in entry


def test_sdp_table_and_failures(sweep, report):
    text = report
    cells = _cells(sweep)
    sdp = _table_rows(_section(text, "SDP back-ends"))
    summary = {r[0]: r for r in sdp[1:] if r[0] == "clarabel"}
    row = summary["clarabel"]
    # two problems (hcc, and hcc with the 1 µs limit), one per shared SDP whatever the seed
    probs = {}
    for c in sorted((c for c in cells if c["solver"] == "clarabel"), key=lambda c: c["seed"]):
        probs.setdefault(c["label"], c)
    assert len(probs) == 2
    ok = [c for c in probs.values() if c["status"] == "ok"]
    assert row[2] == "2" and row[3] == f"{100 * len(ok) / 2:.0f} % ({len(ok)}/2)"
    charged = [c["prepare_time"] if c["status"] == "ok" else 1800.0 for c in probs.values()]
    sgm = math.exp(np.mean(np.log(np.asarray(charged) + 1.0))) - 1.0  # shift 1 s, failures at the limit
    assert row[4] == fmt(sgm) and row[5] == "1"
    fails = _table_rows(_section(text, "Failures"))[1:]
    failed = [c for c in cells if c["status"] != "ok"]
    assert len(fails) == len(failed) == 2
    assert all(f[1] == "hcc[clarabel]{time_limit=1e-06}" and f[3] == "time_limit" and f[4] for f in fails)


def test_plots_and_html(sweep, report):
    text = report
    images = re.findall(r"!\[[^\]]*\]\(([^)]+)\)", text)
    assert any("terminal" in p for p in images) and any("variance" in p for p in images)
    assert "plots/sdp_solve_times.png" in images and "plots/sdp_performance_profile.png" in images
    for p in images:
        assert (sweep / p).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    html = write_report(sweep, "html").read_text()
    assert html.startswith("<!DOCTYPE html>") and html.rstrip().endswith("</html>")
    for c in _cells(sweep):
        assert c["cell_key"][:16] in html
    for heading in ("Software", "Hardware", "Settings", "Failures", "Recordings"):
        assert f"## {heading}" in text
    for needle in ("numpy", "scipy", "pin", "clarabel", "BLAS", "BLAS threads (workers)", "CPU", "time limit"):
        assert needle in text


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
    assert cli.main(["report", str(sweep)]) == 0
    assert capsys.readouterr().out.strip() == str(sweep / "report.md")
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


def test_mean_interval_is_students_t():
    x = [1.0, 2.0, 4.0, 8.0]
    m, hw = mean_interval(x)
    lo, hi = stats.t.interval(0.95, len(x) - 1, loc=np.mean(x), scale=stats.sem(x))
    assert m == pytest.approx(np.mean(x)) and hw == pytest.approx((hi - lo) / 2)
    assert math.isnan(mean_interval([3.0])[1]) and mean_interval([3.0])[0] == 3.0
