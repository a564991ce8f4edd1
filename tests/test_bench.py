"""hccbench.bench's report: no cost for a failed status, portable JSON, a clean tree or an explicit --allow-dirty."""

from __future__ import annotations

import json
import os
import sysconfig
from pathlib import Path

import pytest

from hccbench import bench, provenance

SITE = sysconfig.get_paths()["purelib"]


def row(name: str, status: str, cost: list[float] | None, median: float, **extra) -> dict:
    """One pytest-benchmark entry of bench_sdp.py's shape."""
    ei = {
        "case": "dipc_paper",
        "robot": "dipc",
        "formulation": "hcc-sf",
        "backend": "clarabel",
        "horizon": 10,
        "role": "alternative",
        "settings": {},
        "status": status,
        "cost": cost,
        **extra,
    }
    stats = {"median": median, "iqr": 0.0, "min": median, "max": median, "rounds": 1}
    return {"group": "prepare dipc_paper", "name": name, "fullname": name, "extra_info": ei, "stats": stats}


def document(profile: str = "") -> dict:
    return {
        "machine_info": {"node": "build-host-17", "cpu": {"brand_raw": "Some CPU", "count": 2}, "system": "Linux"},
        "commit_info": {"id": "0123456789abcdef", "dirty": False},
        "benchmarks": [
            row("test_ok", "ok", [123.456, 7.5], 1.0, profile=profile),
            row("test_inaccurate", "inaccurate", [27.0356, 1.51346], 2.0),
            row("test_failed", "numerical_error", None, 3.0),
        ],
        "datetime": "2026-01-01T00:00:00",
        "version": "5.1.0",
    }


def test_a_cost_is_shown_only_for_status_ok():
    text = bench.summarize(document())
    assert "123.456, 7.5" in text
    assert "27.0356" not in text and "1.51346" not in text  # an inaccurate row's numbers are not costs
    assert "— (inaccurate)" in text and "— (numerical_error)" in text
    assert bench.cost_cell({"status": "ok", "cost": [1.0, None]}) == "1, —"
    assert bench.cost_cell({"status": "infeasible", "cost": [1.0]}) == "— (infeasible)"


def test_portable_document_drops_the_host_and_machine_paths():
    root = bench.ROOT
    prof = f"  254  0.1  {root}/hccbench/hcc/riccati_dual.py:76(lqr_sweep)\n  866  0.0  {SITE}/numpy/linalg/a.py:1(x)"
    state = provenance.GitState("f" * 40, False, (), root)
    doc = bench.portable_document(document(prof), state)
    text = json.dumps(doc)
    assert "build-host-17" not in text and "node" not in doc["machine_info"]
    assert str(root) not in text and SITE not in text
    assert "hccbench/hcc/riccati_dual.py:76(lqr_sweep)" in text and "<site-packages>/numpy/linalg/a.py" in text
    assert doc["provenance"]["git"]["commit"] == "f" * 40 and doc["provenance"]["git"]["dirty"] is False
    assert "| git commit | `fffffff` |" in bench.summarize(doc)


def test_summary_refuses_a_modified_checkout_unless_allowed(tmp_path: Path, capsys):
    (tmp_path / "benchmarks.json").write_text(json.dumps(document()))
    st = provenance.git_state()
    if st.root is None:
        pytest.skip("hccbench is not running from a git checkout")
    probe = st.root / f"untracked-bench-probe-{os.getpid()}.txt"
    probe.write_text("makes the tree dirty\n")
    try:
        rc = bench.main(["--summary", "--out", str(tmp_path)])
        err = capsys.readouterr().err.strip()
        assert rc == 2 and "\n" not in err and "uncommitted changes" in err and "--allow-dirty" in err
        assert not (tmp_path / "README.md").exists()
        assert bench.main(["--summary", "--out", str(tmp_path), "--allow-dirty"]) == 0
    finally:
        probe.unlink()
    readme = (tmp_path / "README.md").read_text()
    assert "— (inaccurate)" in readme and "27.0356" not in readme


def rt_row(kind: str, case: str, median: float, **extra) -> dict:
    """One bench_rt.py entry."""
    stats = {"median": median, "iqr": 0.0, "min": median, "max": median, "rounds": 3}
    ei = {"rt": kind, "case": case, "status": "ok", **extra}
    return {"group": f"rt {kind}", "name": f"test_rt_{kind}[{case}]", "fullname": "x", "extra_info": ei, "stats": stats}


def test_rt_targets_say_met_missed_and_by_how_much():
    """Issue 13's table: a cold median of 0.1 s against 50 ms is missed by 2x, 20 ms against 25 ms is met, the
    ratio is cvxpy's median over the cold one, and the receding-horizon Monte-Carlo row says it is not measured."""
    data = {
        "benchmarks": [
            rt_row("cold", "dipc_paper", 0.1, evaluations=[50, 200], dual_gap=[1e-7, 1e-6], profile="PROFILE-TEXT"),
            rt_row("cold", "panda_reach", 0.02, evaluations=[10], dual_gap=[1e-8]),
            rt_row("cvxpy", "dipc_paper", 1.0),
            rt_row(
                "resolve",
                "dipc_paper",
                0.1,
                p50=0.002,
                p99=0.004,
                max=0.005,
                samples=60,
                steps=20,
                cold_same_steps_median=0.05,
                build_median=0.01,
                evaluations_median=12,
            ),  # fmt: skip
        ]
    }
    text = "\n".join(bench.rt_section(data))
    assert "| dipc_paper: cold solve (hcc-fast prepare) <= 50 ms | 100.00 ms CPU" in text
    assert "**missed** | 2.00 x the limit (needs x2.0 more)" in text
    assert "| panda_reach: cold solve (hcc-fast prepare) <= 25 ms | 20.00 ms CPU (IQR 0.0 µs) | met | 0.80 x" in text
    assert "x10.0 (1.00 s / 100.00 ms) | **missed** | x0.40 of the target" in text
    assert "re-solve p99 <= 5 ms | p99 4.00 ms, p50 2.00 ms (60 solves) | met" in text
    assert "not measured: hcc-mpc not on this branch" in text
    assert "### Missed: dipc_paper: cold solve" in text and "PROFILE-TEXT" in text
    assert "talos_upper_reach: cold solve (hcc-fast prepare) <= 500 ms | not measured in this run" in text
    data["benchmarks"].append(rt_row("mpc_mc", "dipc_paper", 2.0, steps=3000, samples=100, resolves=4))
    text = "\n".join(bench.rt_section(data))
    assert "dipc_paper: Monte-Carlo throughput with receding-horizon execution (hcc-mpc) | 1,500 steps/s" in text
    assert "not measured: hcc-mpc" not in text
