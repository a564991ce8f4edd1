"""The sweep harness end to end: bad input, kill -9 and resume, failures and time limits, worker crashes,
local pool vs Dask (bitwise-identical metrics), suite expansion.

Sweeps run as real ``hccbench run`` subprocesses on small real cells (DIPC ``dipc_paper`` at short horizons,
few runs), so every test exercises the executor, the worker children and the store.
"""

from __future__ import annotations

import json
import os
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import pytest

from hccbench import cli, harness, suites, workers

ROOT = Path(__file__).resolve().parents[1]
PAPER_TOML = ROOT / "tasks" / "dipc_paper.toml"


def hccbench(*args: str, check: bool = True, timeout: float = 300) -> subprocess.CompletedProcess[str]:
    """``hccbench ARGS`` in a subprocess (plain progress, no recordings unless asked)."""
    proc = subprocess.run(
        [sys.executable, "-m", "hccbench.cli", *args], capture_output=True, text=True, timeout=timeout
    )
    if check and proc.returncode != 0:
        raise AssertionError(f"hccbench {' '.join(args)} -> {proc.returncode}\n{proc.stderr}")
    return proc


def cells(out: Path) -> dict[tuple[str, int], dict]:
    """``(label, seed) -> row`` of a store (task-agnostic callers use one task)."""
    con = sqlite3.connect(out / "results.sqlite")
    con.row_factory = sqlite3.Row
    rows = {(r["task"], r["label"], r["seed"]): dict(r) for r in con.execute("SELECT * FROM cells")}
    con.close()
    return rows


def stack_file(tmp_path: Path, name: str, horizon: int, substeps: int = 4) -> str:
    """A copy of the paper's task file with another horizon (and number of integrator substeps)."""
    text = PAPER_TOML.read_text().replace("horizon = 30", f"horizon = {horizon}")
    text = text.replace("substeps = 4 ", f"substeps = {substeps} ")
    p = tmp_path / f"{name}.toml"
    p.write_text(text)
    return str(p)


# ---------------------------------------------------------------------------------------------- bad input
def _main(argv: list[str], capsys) -> tuple[int, str]:
    try:
        rc = cli.main(argv)
    except SystemExit as exc:  # argparse errors
        rc = int(exc.code or 0)
    return rc, capsys.readouterr().err


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["run", "--robot", "nosuchbot"], "robot 'nosuchbot' is not registered"),
        (["run", "--task", "dipc_papr"], "Did you mean 'dipc_paper'?"),
        (["run", "--controller", "osc,hcx"], "controller 'hcx' is not registered"),
        (["run", "--solver", "clarabell"], "solver 'clarabell' is not registered"),
        (
            ["run", "--suite", "nosuch"],
            "unknown suite 'nosuch' (valid: all-robots, arms, default, paper, promise, robustness, scaling, smoke)",
        ),
        (["run", "--suite", "smok"], "Did you mean 'smoke'?"),
        (["run", "--suite", "smoke", "--robot", "panda"], "no cells to run"),
        (["run", "--samples", "-3"], "expected a positive integer, got -3"),
        (["run", "--samples", "0"], "expected a positive integer, got 0"),
        (["run", "--horizon", "1"], "expected a horizon >= 2, got 1"),
        (["run", "--task", "/no/such/stack.toml"], "task file '/no/such/stack.toml' does not exist"),
        (["run", "--suite", "smoke", "--time-limit", "-1"], "expected a positive number of seconds"),
        (["run", "--tasks-dir", "/no/such/dir", "--task", "x"], "--tasks-dir '/no/such/dir' is not a directory"),
        (["run", "--suite", "smoke", "--scheduler", "127.0.0.1:8786"], "--scheduler 127.0.0.1:8786 needs --executor"),
        # --set: unknown controller, unknown key, wrong type, malformed, a controller the run does not compare,
        # and a value the controller's own check rejects
        (["run", "--suite", "smoke", "--set", "osx.kp=25"], "controller 'osx' is not registered"),
        (
            ["run", "--suite", "smoke", "--set", "osc.kq=25"],
            "--set osc.kq: controller 'osc': unknown setting 'kq' (valid: kp, kd, damping, posture_damping)",
        ),
        (
            ["run", "--suite", "smoke", "--set", "osc.kp=fast"],
            "--set osc.kp: controller 'osc': kp must be a positive number, got 'fast'",
        ),
        (
            ["run", "--suite", "smoke", "--set", "osc.kp=true"],
            "--set osc.kp: controller 'osc': kp must be a positive number, got True",
        ),
        (
            ["run", "--suite", "smoke", "--set", "hqp.damping=1"],
            "--set hqp.damping: controller 'hqp': damping must be a list of numbers",
        ),
        (["run", "--suite", "smoke", "--set", "osc.kp"], "--set 'osc.kp': expected CONTROLLER.KEY=VALUE"),
        (["run", "--suite", "smoke", "--set", "hcc.chance=trace"], "controller 'hcc' is not in this run"),
        (
            ["run", "--suite", "smoke", "--controller", "hcc-fast", "--set", "hcc-fast.max_iter=abc"],
            "controller 'hcc-fast': max_iter must be a positive integer, got 'abc'",
        ),
    ],
)
def test_bad_input_is_one_line_and_exit_2(argv, needle, capsys, tmp_path):
    rc, err = _main([*argv, "--out", str(tmp_path / "o")], capsys)
    assert rc == 2
    assert err.count("\n") == 1 and err.startswith("hccbench: error: "), err
    assert needle in err
    assert not (tmp_path / "o" / "results.sqlite").exists()


def test_unwritable_output_directory(capsys, tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("not a directory")
    rc, err = _main(["run", "--suite", "smoke", "--out", str(blocker / "sub")], capsys)
    assert rc == 2 and err.count("\n") == 1 and "is not writable" in err and str(blocker / "sub") in err
    # an existing file as --out, for run, dry run, report and export alike
    for argv in (["run", "--suite", "smoke", "--out"], ["run", "--suite", "smoke", "--dry-run", "--out"]):
        rc, err = _main([*argv, str(blocker)], capsys)
        assert rc == 2 and err == f"hccbench: error: --out '{blocker}' is a file, not a directory\n", err
    for argv in (["report"], ["export"]):
        rc, err = _main([*argv, str(blocker)], capsys)
        assert rc == 2 and err == f"hccbench: error: '{blocker}' is a file, not a directory\n", err
    assert blocker.read_text() == "not a directory"


def test_bad_input_from_the_real_command_line(tmp_path):
    proc = hccbench("run", "--suite", "smoke", "--robot", "ur5", "--out", str(tmp_path), check=False)
    assert proc.returncode == 2 and proc.stderr.count("\n") == 1
    assert "no task of suite 'smoke' is for robot(s) ur5 (robots of the selected tasks: dipc)" in proc.stderr


def test_defaults_documented_in_cli_match_the_harness():
    assert cli.DEFAULT_TIME_LIMIT == harness.DEFAULT_TIME_LIMIT
    assert cli.RECORD_THRESHOLD == harness.RECORD_THRESHOLD
    helptext = cli.build_parser()._subparsers._group_actions[0].choices["run"].format_help()
    flat = " ".join(helptext.split())
    assert f"at most {harness.RECORD_THRESHOLD} comparisons" in flat
    assert f"(default {harness.DEFAULT_TIME_LIMIT:g})" in flat


# ---------------------------------------------------------------------------------------------- expansion
def test_expansion_filters_and_solver_multiplication():
    suite = suites.get_suite("default")
    base = suites.expand(suite)
    f = suites.Filters(tasks=["dipc_paper"], controllers=["osc", "hcc", "hqp"], solvers=["clarabel", "scs"])
    plans = suites.expand(suite, f)
    assert {p.stack.name for p in plans} == {"dipc_paper"}
    labels = [c.label for c in plans[0].cells]
    # --solver multiplies only the SDP controllers; the noise-free reference comes first
    assert labels == ["osc w/o", "osc", "hcc[clarabel]", "hcc[scs]", "hqp"]
    assert len(plans) == len([p for p in base if p.stack.name == "dipc_paper"])
    seeds = suites.expand(suite, suites.Filters(tasks=["dipc_paper"], seeds=[5, 6, 7], samples=3, horizon=4))
    assert [(p.seed, p.samples, p.stack.horizon) for p in seeds] == [(5, 3, 4), (6, 3, 4), (7, 3, 4)]
    # --sdp-time-limit reaches the controllers that declare a time_limit setting (every built-in SDP user)
    notes: list[str] = []
    p = suites.expand(suite, suites.Filters(tasks=["dipc_paper"], sdp_time_limit=2.0), notes)[0]
    by = {c.label: c for c in p.cells}
    assert by["hcc[clarabel]{time_limit=2}"].settings == {"time_limit": 2.0}
    p = suites.expand(suite, suites.Filters(tasks=["dipc_paper"], controllers=["hcc-sf"], sdp_time_limit=2.0), notes)
    assert [c.settings for c in p[0].cells if c.controller == "hcc-sf"] == [{"time_limit": 2.0}] and not notes


def test_solver_multiplies_only_controllers_that_solve_with_it():
    suite = suites.get_suite("default")
    f = suites.Filters(tasks=["dipc_paper"], controllers=["hcc-fast", "hcc-sf", "osc"], solvers=["clarabel", "scs"])
    p = suites.expand(suite, f)[0]
    labels = [c.label for c in p.cells]
    # hcc-sf solves with the back-end: one cell per back-end; hcc-fast uses it only as a fallback: one cell
    assert labels == ["osc w/o", "hcc-fast[clarabel]", "hcc-sf[clarabel]", "hcc-sf[scs]", "osc"]
    from hccbench import registry

    uses = {n: registry.backend_use(registry.load("controllers", n)) for n in registry.names("controllers")}
    assert uses["hcc-fast"] == registry.BACKEND_FALLBACK and uses["osc"] == uses["hqp"] == registry.BACKEND_NONE
    assert all(uses[n] == registry.BACKEND_REQUIRED for n in ("hcc", "hcc-sf", "hcc-iter", "cs-weighted"))
    # a --solver that no selected controller solves with changes nothing, and says so
    for ctrls in (["osc", "hqp"], ["osc", "hcc-fast"]):
        notes: list[str] = []
        q = suites.expand(suite, suites.Filters(tasks=["dipc_paper"], controllers=ctrls, solvers=["scs"]), notes)[0]
        assert [c.solver for c in q.cells if c.controller == "hcc-fast"] in ([], ["clarabel"])
        assert any(n.startswith("--solver scs: no selected controller solves with an SDP back-end") for n in notes)
    notes = []
    suites.expand(suite, f, notes)
    assert not any(n.startswith("--solver") for n in notes)


def test_a_task_by_name_and_by_path_is_one_experiment(tmp_path):
    """``--task dipc_paper`` and ``--task tasks/dipc_paper.toml``: the suite's entry, the file's horizon, one key."""
    suite = suites.get_suite("default")
    by_name = suites.expand(suite, suites.Filters(tasks=["dipc_paper"]))
    by_path = suites.expand(suite, suites.Filters(tasks=[str(PAPER_TOML)]))
    rel = suites.expand(suite, suites.Filters(tasks=[os.path.relpath(PAPER_TOML)]))
    (tmp_path / "checkout").mkdir()
    same = tmp_path / "checkout" / "dipc_paper.toml"  # the same file in another checkout
    same.write_bytes(PAPER_TOML.read_bytes())
    by_copy = suites.expand(suite, suites.Filters(tasks=[str(same)]))
    file_n = int(PAPER_TOML.read_text().split("horizon = ", 1)[1].split()[0])
    for plans in (by_name, by_path, rel, by_copy):
        assert [(p.seed, p.samples, p.stack.horizon, p.file_horizon) for p in plans] == [
            (s, 1000, file_n, file_n) for s in (0, 1, 2)
        ]
    hasher = harness.CodeHasher()
    for a, b, c, d in zip(by_name, by_path, rel, by_copy, strict=True):
        assert a.stack.config() == b.stack.config() == c.stack.config() == d.stack.config()
        assert a.cells == b.cells == c.cells == d.cells
        ka, kb, kc, kd = (harness.comparison_keys(x, {}, hasher) for x in (a, b, c, d))
        assert ka.cells == kb.cells == kc.cells == kd.cells and ka.prepares == kb.prepares == kd.prepares
    # another file (another name, or other bytes) is a task of its own: the suite's default controllers
    other = tmp_path / "mine.toml"
    other.write_bytes(PAPER_TOML.read_bytes())
    edited = tmp_path / "checkout2" / "dipc_paper.toml"
    edited.parent.mkdir()
    edited.write_text(PAPER_TOML.read_text() + "# mine\n")
    for path in (other, edited):
        (p,) = suites.expand(suite, suites.Filters(tasks=[str(path)]))
        assert p.task == str(path) and p.samples == 100
        assert {c.controller for c in p.cells} == {"osc", "hqp", suites.DEFAULT_HCC_NAME}
    # the default suite overrides no horizon; --horizon does, and says so
    notes: list[str] = []
    assert all(p.stack.horizon == p.file_horizon for p in suites.expand(suite, None, notes))
    assert not any("runs at N" in n for n in notes)
    suites.expand(suite, suites.Filters(tasks=["dipc_paper"], horizon=10), notes)
    assert notes == [f"--horizon 10: dipc_paper runs at N = 10 (its file: N = {file_n})"]


# ---------------------------------------------------------------------------------------------- resume
SWEEP = ["--task", "dipc_paper", "--controller", "osc,hqp", "--horizon", "10", "--samples", "20", "--jobs", "1"]
SWEEP += ["--no-record", "--no-report", "--plain"]


def test_kill_9_and_resume_runs_only_the_missing_cells(tmp_path):
    out = tmp_path / "sweep"
    seeds = ",".join(str(s) for s in range(10))
    argv = [sys.executable, "-m", "hccbench.cli", "run", *SWEEP, "--seeds", seeds, "--out", str(out)]
    proc = subprocess.Popen(argv, start_new_session=True, stderr=subprocess.DEVNULL)
    db = out / "results.sqlite"
    deadline = time.time() + 240
    n = 0
    while time.time() < deadline and n < 3:  # one comparison = 3 cells (osc w/o, osc, hqp)
        time.sleep(0.05)
        if db.exists():
            try:
                con = sqlite3.connect(db, timeout=1)
                n = con.execute("SELECT count(*) FROM cells").fetchone()[0]
                con.close()
            except sqlite3.OperationalError:
                n = 0
    os.killpg(proc.pid, signal.SIGKILL)  # the whole process group: client, pool, worker children
    proc.wait()
    assert proc.returncode == -signal.SIGKILL
    before = cells(out)
    assert 3 <= len(before) < 30, "the kill must land inside the sweep"
    assert len(before) % 3 == 0, "cells of one comparison are written together"
    con = sqlite3.connect(db)
    assert con.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
    con.close()

    t_resume = time.time()
    res = hccbench("run", *SWEEP, "--seeds", seeds, "--out", str(out))
    after = cells(out)
    assert len(after) == 30  # nothing lost
    con = sqlite3.connect(db)
    assert con.execute("SELECT count(DISTINCT cell_key) FROM cells").fetchone()[0] == 30  # nothing twice
    runs = con.execute("SELECT run_id, status, finished_at FROM runs ORDER BY run_id").fetchall()
    con.close()
    # the killed invocation never finished: the next start saw its process gone and marked it interrupted
    assert [(r[0], r[1]) for r in runs] == [(1, "interrupted"), (2, "completed")]
    assert runs[0][2] is None  # when it died is unknown
    assert "run 1 (pid " in res.stderr and "now 'interrupted'" in res.stderr
    for key, row in after.items():
        assert row["status"] == "ok" and row["attempts"] == 1  # no cell ran twice
        if key in before:  # untouched by the resume
            assert row == before[key]
            assert row["run_id"] == 1 and row["finished_at"] < t_resume
        else:  # only the missing cells ran, in the second invocation
            assert row["run_id"] == 2 and row["started_at"] >= t_resume - 1.0
    assert f"{len(before)} already done" in res.stderr

    # --rerun redoes done cells (here one seed): they are rewritten, not duplicated
    hccbench("run", *SWEEP, "--seeds", "0", "--out", str(out), "--rerun")
    again = cells(out)
    assert len(again) == 30
    assert {k for k, r in again.items() if r["attempts"] == 2} == {k for k in again if k[2] == 0}
    for k in again:  # common random numbers and pinned BLAS: the redone cells are bitwise identical
        assert again[k]["metrics_json"] == after[k]["metrics_json"]


def test_ctrl_c_keeps_completed_cells_stops_workers_and_exits_130(tmp_path):
    out = tmp_path / "c"
    # 40 seeds x 3 cells: far more than the 3 cells the test waits for, so that a starved test process on a loaded
    # machine still interrupts the sweep before it ends (with 8 seeds a sweep finished first under load 16)
    seeds = ",".join(str(s) for s in range(40))
    argv = [sys.executable, "-m", "hccbench.cli", "run", *SWEEP, "--seeds", seeds, "--out", str(out)]
    proc = subprocess.Popen(argv, start_new_session=True, stderr=subprocess.PIPE, text=True)
    db = out / "results.sqlite"
    seen: set[int] = set()
    deadline = time.time() + 240
    n = 0
    while time.time() < deadline and n < 3:
        time.sleep(0.05)
        seen |= {p for p, _ in _descendants(proc.pid)}
        if db.exists():
            try:
                con = sqlite3.connect(db, timeout=1)
                n = con.execute("SELECT count(*) FROM cells").fetchone()[0]
                con.close()
            except sqlite3.OperationalError:
                n = 0
    os.killpg(proc.pid, signal.SIGINT)  # what the terminal sends on Ctrl-C
    err = proc.communicate(timeout=60)[1]
    assert proc.returncode == 130, err
    assert err.strip().splitlines()[-1] == "hccbench: interrupted; completed cells are kept in the store"
    con = sqlite3.connect(db)
    assert con.execute("SELECT status FROM runs").fetchall() == [("interrupted",)]
    statuses = [r[0] for r in con.execute("SELECT status FROM cells")]
    con.close()
    assert 3 <= len(statuses) < 120 and set(statuses) == {"ok"}  # nothing half-written, nothing marked failed
    assert not _alive(seen)  # pool processes and worker children are gone


# ---------------------------------------------------------------------------------------------- failures
def test_failures_are_recorded_and_the_sweep_completes(tmp_path):
    """A real back-end failure (HCC's SDPs with a 1 µs time limit) and a comparison over the job time limit
    (a stack with 20000 substeps per interval: about a minute of simulation against a 4 s limit, so it
    cannot finish in time even on a quiet machine) are recorded as
    failures with their reasons; the other cells complete; failed cells run again next time, done ones not."""
    out = tmp_path / "f"
    quick = stack_file(tmp_path, "quick", 6)
    common = ["--samples", "60", "--out", str(out), "--plain", "--no-record", "--jobs", "2"]
    sdp = ["run", "--task", quick, "--controller", "osc,hcc", "--sdp-time-limit", "1e-6", "--seeds", "0,1", *common]
    res = hccbench(*sdp, "--no-report", check=False)
    # failed cells: exit 3 and their count, in one line at the end
    assert res.returncode == 3, res.stderr
    assert res.stderr.strip().splitlines()[-1].startswith("hccbench: error: 2 cells failed")
    rows = cells(out)
    hcc = "hcc[clarabel]{time_limit=1e-06}"
    assert {k: r["status"] for k, r in rows.items()} == {
        **{("quick", lab, s): "ok" for lab in ("osc w/o", "osc") for s in (0, 1)},
        **{("quick", hcc, s): "time_limit" for s in (0, 1)},  # the back-end's status, shared by both seeds
    }
    assert all("time limit" in rows[("quick", hcc, s)]["error"] for s in (0, 1))
    # failed cells are not done: the same command runs them again, and only them (--allow-failures: exit 0)
    res = hccbench(*sdp, "--no-report", "--allow-failures")
    assert "cells failed" not in res.stderr and "2 failed" in res.stderr
    again = cells(out)
    assert {k: r["attempts"] for k, r in again.items()} == {k: 1 if r["status"] == "ok" else 2 for k, r in rows.items()}
    # a comparison over the job time limit is killed and recorded, the sweep goes on
    slow = stack_file(tmp_path, "slow", 6, substeps=20000)
    res = hccbench(
        "run",
        "--task",
        f"{slow},{quick}",
        "--controller",
        "osc",
        "--seeds",
        "2",
        "--time-limit",
        "4",
        *common,
        check=False,
    )
    assert res.returncode == 3 and "hccbench: error: 2 cells failed" in res.stderr
    rows = cells(out)
    assert {k: r["status"] for k, r in rows.items() if k[2] == 2} == {
        ("slow", "osc w/o", 2): "timeout",
        ("slow", "osc", 2): "timeout",
        ("quick", "osc w/o", 2): "ok",
        ("quick", "osc", 2): "ok",
    }
    assert rows[("slow", "osc", 2)]["error"] == "exceeded the time limit of 4 s (killed)"
    assert 4.0 <= rows[("slow", "osc", 2)]["wall_time"] < 30.0
    assert "timeout" in res.stderr and "report" in res.stderr
    report = (out / "report.md").read_text()
    assert "## Failures" in report and "exceeded the time limit of 4 s (killed)" in report and hcc in report


def _alive(pids: set[int], wait: float = 5.0) -> list[str]:
    """Command lines of the processes among ``pids`` still running (not zombies) after up to ``wait`` s."""
    alive: list[str] = []
    for _ in range(int(wait / 0.1)):
        alive = []
        for p in pids:
            try:
                state = Path(f"/proc/{p}/stat").read_text().rsplit(")", 1)[1].split()[0]
                if state != "Z":
                    alive.append(Path(f"/proc/{p}/cmdline").read_text().replace("\0", " "))
            except (OSError, IndexError):
                continue
        if not alive:
            break
        time.sleep(0.1)
    return alive


def _descendants(pid: int) -> list[tuple[int, str]]:
    kids: dict[int, list[int]] = {}
    cmd: dict[int, str] = {}
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            stat = (d / "stat").read_text()
            ppid = int(stat.rsplit(")", 1)[1].split()[1])
            cmd[int(d.name)] = (d / "cmdline").read_bytes().replace(b"\0", b" ").decode()
        except (OSError, IndexError, ValueError):
            continue
        kids.setdefault(ppid, []).append(int(d.name))
    out, todo = [], [pid]
    while todo:
        for c in kids.get(todo.pop(), []):
            out.append((c, cmd.get(c, "")))
            todo.append(c)
    return out


def test_a_killed_worker_fails_its_comparison_only(tmp_path):
    out = tmp_path / "k"
    slow = stack_file(tmp_path, "slow", 6, substeps=4000)
    quick = stack_file(tmp_path, "quick", 6)
    argv = [sys.executable, "-m", "hccbench.cli", "run", "--task", f"{slow},{quick}", "--controller", "osc"]
    argv += ["--samples", "60", "--seeds", "1", "--jobs", "1", "--out", str(out), "--plain", "--no-record"]
    argv += ["--no-report"]
    proc = subprocess.Popen(argv, stderr=subprocess.PIPE, text=True)
    victim = None
    seen: set[int] = set()
    deadline = time.time() + 120
    while proc.poll() is None and time.time() < deadline:
        time.sleep(0.1)
        desc = _descendants(proc.pid)
        seen |= {p for p, _ in desc}
        kids = [p for p, c in desc if "hccbench.workers import child_main" in c]
        if kids and victim is None:
            time.sleep(1.0)  # let it start the slow comparison
            victim = kids[0]
            os.kill(victim, signal.SIGKILL)
    err = proc.communicate(timeout=240)[1]
    assert victim is not None and proc.returncode == 3, err  # the crashed cells fail the run (exit 3)
    assert err.strip().splitlines()[-1].startswith("hccbench: error: 2 cells failed"), err
    rows = cells(out)
    slow_rows = [r for (t, lab, s), r in rows.items() if t == "slow"]
    assert {r["status"] for r in slow_rows} == {"crashed"}
    assert all("SIGKILL" in r["error"] or "could not start" in r["error"] for r in slow_rows)
    assert {r["status"] for (t, lab, s), r in rows.items() if t == "quick"} == {"ok"}
    assert not _alive(seen)  # pool processes and worker children all ended with the sweep


# ---------------------------------------------------------------------------------------------- executors
def test_unreachable_scheduler_is_one_line_and_exit_2_within_seconds(tmp_path):
    pytest.importorskip("distributed")
    import socket

    with socket.socket() as s:  # a port nothing listens on: bound, never listening
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
        out = tmp_path / "o"
        t0 = time.monotonic()
        proc = hccbench(
            "run",
            "--suite",
            "smoke",
            "--executor",
            "dask",
            "--scheduler",
            f"127.0.0.1:{port}",
            "--out",
            str(out),
            check=False,
            timeout=120,
        )
        elapsed = time.monotonic() - t0
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr.count("\n") == 1 and proc.stderr.startswith("hccbench: error: cannot reach the Dask scheduler")
    assert f"'127.0.0.1:{port}' within {workers.CONNECT_TIMEOUT:g} s" in proc.stderr
    assert elapsed < workers.CONNECT_TIMEOUT + 20  # a connect timeout of seconds, not distributed's 30 s
    assert not out.exists()  # nothing was created


def test_local_pool_and_dask_give_bitwise_identical_results(tmp_path):
    pytest.importorskip("distributed")
    args = ["--suite", "smoke", "--controller", "osc,hqp,hcc", "--horizon", "6", "--samples", "6", "--seeds", "0,1"]
    args += ["--plain", "--no-record", "--no-report"]
    hccbench("run", *args, "--jobs", "2", "--out", str(tmp_path / "local"))
    hccbench("run", *args, "--jobs", "1", "--executor", "dask", "--out", str(tmp_path / "dask"))
    a, b = cells(tmp_path / "local"), cells(tmp_path / "dask")
    assert a.keys() == b.keys() and len(a) == 8
    assert all(r["status"] == "ok" for r in a.values())
    for k in a:
        assert a[k]["cell_key"] == b[k]["cell_key"]
        ma, mb = json.loads(a[k]["metrics_json"]), json.loads(b[k]["metrics_json"])
        differ = sorted(n for n in ma.keys() | mb.keys() if ma.get(n) != mb.get(n))
        assert a[k]["metrics_json"] == b[k]["metrics_json"], (k, differ[:8])  # floats by repr: equal bits
    con_a = sqlite3.connect(tmp_path / "local" / "results.sqlite")
    con_b = sqlite3.connect(tmp_path / "dask" / "results.sqlite")
    q = "SELECT cell_key, task, data FROM samples ORDER BY 1, 2"
    assert con_a.execute(q).fetchall() == con_b.execute(q).fetchall()
    # the shared SDP solve went through the policy cache: one file per distinct problem
    assert len(list((tmp_path / "local" / "cache").glob("prepare-*.pkl"))) == 1
    settings = json.loads(con_b.execute("SELECT settings_json FROM runs").fetchone()[0])
    assert settings["executor"] == "dask"
