"""The command line's study tools: ``run --dry-run``, ``list suites``, ``--set``, ``compare``, default directories.

Real ``hccbench`` subprocesses on small real sweeps (the ``smoke`` suite: OSC and HQP on the DIPC, few runs) and
real sqlite stores; nothing is mocked.
"""

from __future__ import annotations

import hashlib
import json
import math
import sqlite3
import subprocess
import sys
from pathlib import Path

import pytest

from hccbench import cli, suites
from hccbench.compare import config_changes, flatten, metric_diffs, mover_interval

ROOT = Path(__file__).resolve().parents[1]
SMOKE = ["--suite", "smoke", "--seeds", "0", "--plain", "--no-record", "--no-report", "--jobs", "1"]


def hccbench(*args: str, cwd: Path | None = None, check: bool = True) -> subprocess.CompletedProcess[str]:
    proc = subprocess.run(
        [sys.executable, "-m", "hccbench.cli", *args], capture_output=True, text=True, timeout=600, cwd=cwd
    )
    if check and proc.returncode != 0:
        raise AssertionError(f"hccbench {' '.join(args)} -> {proc.returncode}\n{proc.stderr}")
    return proc


def main(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    """``hccbench ARGV`` in this process: ``(exit code, stdout, stderr)``."""
    try:
        rc = cli.main(argv)
    except SystemExit as exc:
        rc = int(exc.code or 0)
    out = capsys.readouterr()
    return rc, out.out, out.err


def tree(d: Path) -> dict[str, str]:
    """``relative path -> sha256`` of every file under ``d``."""
    return {
        str(p.relative_to(d)): hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(d.rglob("*")) if p.is_file()
    }


@pytest.fixture(scope="module")
def smoke_store(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A store with the smoke suite's seed 0 (osc w/o, osc, hqp)."""
    out = tmp_path_factory.mktemp("smoke") / "a"
    hccbench("run", *SMOKE, "--out", str(out))
    return out


# ---------------------------------------------------------------------------------------------- --dry-run
def test_dry_run_lists_cells_and_leaves_the_store_byte_identical(smoke_store, tmp_path):
    before = tree(smoke_store)
    res = hccbench("run", *SMOKE[:2], "--seeds", "0,1", "--dry-run", "--out", str(smoke_store))
    assert tree(smoke_store) == before  # not a byte changed, no -wal/-shm file created
    lines = res.stdout.splitlines()
    assert lines[0].startswith("dry run of suite 'smoke': 2 comparisons, 6 cells: 3 to run, 3 done")
    seed0, seed1 = lines.index("dipc_paper N=30 seed=0 S=8"), lines.index("dipc_paper N=30 seed=1 S=8")
    assert [ln.split()[0] for ln in lines[seed0 + 1 : seed0 + 4]] == ["done"] * 3
    assert [" ".join(ln.split()[:2]) for ln in lines[seed1 + 1 : seed1 + 4]] == ["to run"] * 3
    # --rerun would redo them all
    res = hccbench("run", *SMOKE[:2], "--seeds", "0", "--dry-run", "--rerun", "--out", str(smoke_store))
    assert "3 cells: 3 to run, 0 done" in res.stdout and tree(smoke_store) == before
    # a missing store (and directory) is not created
    missing = tmp_path / "nothing" / "here"
    res = hccbench("run", *SMOKE[:2], "--dry-run", "--out", str(missing))
    assert "9 cells: 9 to run, 0 done (no store at" in res.stdout and not (tmp_path / "nothing").exists()


def test_dry_run_reads_a_store_whose_writer_was_killed(smoke_store, tmp_path):
    """A store with an un-checkpointed -wal file (a writer killed mid-run) is read through it, unchanged."""
    d = tmp_path / "w"
    d.mkdir()
    src = sqlite3.connect(smoke_store / "results.sqlite")
    src.backup(dst := sqlite3.connect(d / "results.sqlite"))
    src.close()
    dst.execute("PRAGMA journal_mode=WAL")
    dst.execute("PRAGMA wal_autocheckpoint=0")
    dst.execute("DELETE FROM cells WHERE label='hqp'")
    dst.commit()  # the delete lives in the -wal file only; the connection stays open (like a killed writer)
    before = tree(d)
    assert "results.sqlite-wal" in before
    res = hccbench("run", *SMOKE[:2], "--seeds", "0", "--dry-run", "--out", str(d))
    after = tree(d)
    dst.close()  # (closing the writer checkpoints the -wal into the database: compare before)
    assert "3 cells: 1 to run, 2 done" in res.stdout
    assert "  to run  hqp" in res.stdout.splitlines()
    assert after["results.sqlite"] == before["results.sqlite"] and set(after) == set(before)


# ---------------------------------------------------------------------------------------------- list suites
def test_list_suites_names_sizes_and_horizons(capsys):
    rc, out, _ = main(["list", "suites", "--json"], capsys)
    assert rc == 0
    rows = {r["name"]: r for r in json.loads(out)}
    assert set(rows) == set(suites.suite_names()) >= {"default", "paper", "smoke", "scaling", "all-robots"}
    for name in ("default", "paper", "smoke"):
        plans = suites.expand(suites.get_suite(name))
        r = rows[name]
        assert r["description"] == suites.get_suite(name).description
        assert (r["comparisons"], r["cells"]) == (len(plans), sum(len(p.cells) for p in plans))
        assert r["horizons"] == sorted({p.stack.horizon for p in plans}) == r["file_horizons"]
    assert rows["scaling"]["horizons"] == [10, 20, 30, 40]
    rc, table, _ = main(["list", "suites"], capsys)
    assert rc == 0 and "comparisons" in table and "horizons" in table and "default" in table


def test_list_controllers_says_which_use_the_sdp_backend(capsys):
    rows = {r["name"]: r for r in json.loads(main(["list", "controllers", "--json"], capsys)[1])}
    assert rows["hcc-fast"]["sdp_backend"] == "fallback"
    assert rows["hcc"]["sdp_backend"] == rows["hcc-sf"]["sdp_backend"] == "required"
    assert rows["osc"]["sdp_backend"] == rows["hqp"]["sdp_backend"] == "none"
    table = main(["list", "controllers"], capsys)[1]
    assert "SDP back-end" in table and "fallback only" in table


# ---------------------------------------------------------------------------------------------- --set, compare
def test_set_reaches_the_cell_and_compare_reports_exactly_that_difference(smoke_store, tmp_path, capsys):
    b = tmp_path / "b"
    assert main(["run", *SMOKE, "--set", "osc.kp=25", "--out", str(b)], capsys)[0] == 0
    con = sqlite3.connect(b / "results.sqlite")
    rows = dict(con.execute("SELECT label, settings_json FROM cells").fetchall())
    con.close()
    assert json.loads(rows["osc{kp=25}"]) == {"kp": 25.0} and json.loads(rows["hqp"]) == {}

    out = json.loads(hccbench("compare", str(smoke_store), str(b), "--json").stdout)  # the real command line
    assert out["pairs"] == 3 and out["only_a"] == [] and out["only_b"] == []
    assert out["changes"] == {"settings.kp": {"a": None, "b": 25.0, "cells": ["dipc/dipc_paper seed=0 osc"]}}
    by = {}
    for m in out["metrics"]:
        by.setdefault(m["label_a"], {})[m["name"]] = m
    # the reference rollout is the same experiment: every compared metric equal, difference 0 inside its CI
    assert by["osc w/o"] and all(m["diff"] == 0.0 for m in by["osc w/o"].values())
    # the gain changed the OSC cell: its cart variance moved, with an interval formed from the two stored ones
    osc = by["osc"]["cart.var_q0"]
    assert osc["label_b"] == "osc{kp=25}" and osc["diff"] == osc["b"] - osc["a"] != 0.0
    assert osc["ci"][0] <= osc["diff"] <= osc["ci"][1]
    rc, text, _ = main(["compare", str(smoke_store), str(b)], capsys)
    assert rc == 0 and "settings.kp: (absent) -> 25.0 (dipc/dipc_paper seed=0 osc)" in text and "cart.var_q0" in text
    # a store against itself: every cell paired with itself, nothing changed, every difference 0
    out = json.loads(main(["compare", str(b), str(b), "--json"], capsys)[1])
    assert out["changes"] == {} and out["pairs"] == 3 and out["metrics"]
    assert all(m["diff"] == 0.0 and not m["significant"] for m in out["metrics"])


def test_compare_bad_input_is_one_line_and_exit_2(smoke_store, tmp_path):
    res = hccbench("compare", str(smoke_store), str(tmp_path / "none"), check=False)
    assert res.returncode == 2 and res.stderr.count("\n") == 1 and "no results store at" in res.stderr


def test_mover_interval_closed_forms():
    # symmetric intervals: d ± sqrt(h_a² + h_b²)
    lo, hi = mover_interval(1.0, (0.7, 1.3), 2.0, (1.6, 2.4))
    assert math.isclose(lo, 1.0 - 0.5, rel_tol=1e-12) and math.isclose(hi, 1.0 + 0.5, rel_tol=1e-12)
    # asymmetric: the lower end uses B's lower and A's upper half-widths
    lo, hi = mover_interval(1.0, (0.9, 1.6), 2.0, (1.0, 2.1))
    assert math.isclose(lo, 1.0 - math.hypot(1.0, 0.6)) and math.isclose(hi, 1.0 + math.hypot(0.1, 0.1))
    d = metric_diffs({"v": 1.0, "v.ci": [0.9, 1.1], "s": "x"}, {"v": 1.0, "v.ci": [0.9, 1.1], "s": "y"})
    assert [(m.name, m.diff, m.significant) for m in d] == [("v", 0.0, False)]


def test_config_changes_and_flatten():
    assert flatten({"a": {"b": 1, "c": [1, 2]}, "d": None}) == {"a.b": 1, "a.c": [1, 2], "d": None}
    a = {"stack": {"horizon": 30, "kp": 16.0}, "settings": {}, "code": {"hccbench": "x"}}
    b = {"stack": {"horizon": 10, "kp": 16.0}, "settings": {"kp": 25.0}, "code": {"hccbench": "y"}}
    assert config_changes(a, b) == {
        "code.hccbench": ("x", "y"),
        "settings.kp": (None, 25.0),
        "stack.horizon": (30, 10),
    }


# ---------------------------------------------------------------------------------------------- defaults
def test_report_and_export_default_to_runs_latest(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    assert main(["run", *SMOKE], capsys)[0] == 0  # --out defaults to runs/latest
    latest = tmp_path / "runs" / "latest"
    assert (latest / "results.sqlite").is_file() and not (latest / "report.md").exists()
    rc, out, _ = main(["report"], capsys)
    assert rc == 0 and (latest / "report.md").is_file() and out.strip().endswith("report.md")
    rc, out, _ = main(["export"], capsys)
    assert rc == 0 and (latest / "results.csv").is_file() and out.strip().endswith("results.csv")
    res = hccbench("export", "--output", "/proc/x.csv", cwd=tmp_path, check=False)  # the real command line
    assert res.returncode == 2 and res.stderr.count("\n") == 1
    assert res.stderr.startswith("hccbench: error: cannot write the export to '/proc/x.csv': ")


def test_set_values_are_toml_and_checked_against_the_declaration():
    from hccbench.errors import UsageError
    from hccbench.overrides import parse_set, parse_value

    assert parse_value("25") == 25 and parse_value("2.5e-3") == 2.5e-3 and parse_value("true") is True
    assert parse_value('"daqp"') == "daqp" == parse_value("daqp") and parse_value("[0.1, 2]") == [0.1, 2]
    assert parse_value("{eps_abs = 1e-9}") == {"eps_abs": 1e-9}
    got = parse_set(["osc.kp=25", "osc.damping=[0.5, 0.5, 0.5]", "hqp.qp_solver=daqp", "hcc.chance=trace"])
    assert got == {
        "osc": {"kp": 25.0, "damping": [0.5, 0.5, 0.5]},
        "hqp": {"qp_solver": "daqp"},
        "hcc": {"chance": "trace"},
    }
    assert isinstance(got["osc"]["kp"], float)  # an integer is a number: 25 and 25.0 are one cell
    for bad in ("osc.kp=[1]", "hqp.qp_options=1", "hqp.qp_solver=3", "osc=1", ".kp=1", "osc.=1"):
        with pytest.raises(UsageError):
            parse_set([bad])


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["--set", "nosuch.kp=1"], "controller 'nosuch' is not registered"),
        (["--set", "osc.nosuch=1"], "controller 'osc': unknown setting 'nosuch' (valid: "),
        (["--set", "osc.kp=[1, 2]"], "--set osc.kp: controller 'osc': kp must be a positive number, got [1, 2]"),
        (["--scheduler", "127.0.0.1:8786"], "needs --executor dask"),
        (["--out", "FILE"], "is a file, not a directory"),
    ],
)
def test_bad_run_input_from_the_real_command_line(args, needle, tmp_path):
    f = tmp_path / "a-file"
    f.write_text("x")
    res = hccbench("run", "--suite", "smoke", *[str(f) if a == "FILE" else a for a in args], cwd=tmp_path, check=False)
    assert res.returncode == 2 and res.stderr.count("\n") == 1 and res.stderr.startswith("hccbench: error: ")
    assert needle in res.stderr and "Traceback" not in res.stderr and res.stdout == ""
    assert not (tmp_path / "runs").exists()  # nothing was created
