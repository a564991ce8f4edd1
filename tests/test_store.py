"""The SQLite results store: round trips, keys, one transaction per cell under kill -9, exports."""

from __future__ import annotations

import csv
import json
import math
import os
import signal
import sqlite3
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest

from hccbench.errors import UsageError
from hccbench.store import CellRecord, Store, canonical_json, config_key, export


def _record(key: str, status: str = "ok", **kw) -> CellRecord:
    metrics = {
        "ee.var_x": 0.1 + 1e-17,
        "ee.var_x.ci": [0.05, 0.2],
        "ee.var_x.ci_method": "chi-square",
        "ee.chance": [1.0, 0.5, 0.25],
        "ee.cov_eig.ci": [[-0.1, 0.0], [0.3, 0.4]],
        "ee.chance_ok": True,
        "diverged": 2,
        "undefined": None,
        "nan_value": float("nan"),
    }
    base = dict(
        cell_key=key,
        comparison_key="c" + key,
        robot="dipc",
        task="dipc_paper",
        controller="osc",
        solver="",
        label="osc",
        seed=3,
        samples=5,
        horizon=10,
        settings={"b": 1, "a": [1, 2]},
        status=status,
        error="" if status == "ok" else "boom",
        metrics=metrics,
        info={"array": np.arange(3), "nested": {"x": np.float64(1.5)}},
        terminal={"ee": np.arange(10.0).reshape(5, 2), "cart": np.linspace(0, 1, 5)},
        started_at=1.0,
        finished_at=2.0,
    )
    base.update(kw)
    return CellRecord(**base)


def test_round_trip_and_long_table(tmp_path):
    with Store(tmp_path) as st:
        st.write_cell(_record("k1"), run_id=7)
        (c,) = st.cells()
        assert c["metrics"]["ee.var_x"] == 0.1 + 1e-17  # bitwise (JSON floats by repr)
        assert c["metrics"]["ee.chance"] == [1.0, 0.5, 0.25]
        assert c["metrics"]["undefined"] is None and math.isnan(c["metrics"]["nan_value"])
        assert c["settings"] == {"a": [1, 2], "b": 1}
        assert c["info"]["array"] == [0, 1, 2] and c["info"]["nested"] == {"x": 1.5}
        assert c["run_id"] == 7 and c["attempts"] == 1
        long = {name: v for k, name, v in st.metrics_long() if k == "k1"}
        # numeric leaves only, lists flattened by index, bools as 0/1, NaN as NULL, strings/None left out
        assert long == {
            "ee.var_x": 0.1 + 1e-17,
            "ee.var_x.ci[0]": 0.05,
            "ee.var_x.ci[1]": 0.2,
            "ee.chance[0]": 1.0,
            "ee.chance[1]": 0.5,
            "ee.chance[2]": 0.25,
            "ee.cov_eig.ci[0][0]": -0.1,
            "ee.cov_eig.ci[0][1]": 0.0,
            "ee.cov_eig.ci[1][0]": 0.3,
            "ee.cov_eig.ci[1][1]": 0.4,
            "ee.chance_ok": 1.0,
            "diverged": 2.0,
            "nan_value": None,
        }
        t = st.terminal("k1")
        np.testing.assert_array_equal(t["ee"], np.arange(10.0).reshape(5, 2))
        np.testing.assert_array_equal(t["cart"], np.linspace(0, 1, 5)[:, None])


def test_failed_cells_are_not_done_and_rewrites_replace(tmp_path):
    with Store(tmp_path) as st:
        st.write_cell(_record("ok1"))
        st.write_cell(_record("bad", status="timeout", metrics={}))
        assert st.done_keys() == {"ok1"}
        # the failed cell runs again and succeeds: one row, attempts counted, old metrics replaced
        st.write_cell(_record("bad", metrics={"only": 1.0}))
        rows = {c["cell_key"]: c for c in st.cells()}
        assert len(rows) == 2 and rows["bad"]["status"] == "ok" and rows["bad"]["attempts"] == 2
        assert [n for k, n, _ in st.metrics_long() if k == "bad"] == ["only"]
        assert st.done_keys() == {"ok1", "bad"}


def test_config_key_is_canonical_and_sensitive():
    from hccbench.taskfile import resolve_task

    st = resolve_task("dipc_paper")
    cfg = {"stack": st.config(), "controller": "osc", "solver": "", "settings": {"a": 1, "b": 2}, "seed": 0}
    same = dict(reversed(list(cfg.items())))
    same["settings"] = {"b": 2, "a": 1}
    assert config_key(cfg) == config_key(same)
    # every input matters, down to one ulp of a covariance entry
    q = st.q_cov.copy()
    q[0, 0] = np.nextafter(q[0, 0], 1.0)
    changed = [
        {**cfg, "seed": 1},
        {**cfg, "settings": {"a": 1, "b": 3}},
        {**cfg, "stack": st.with_overrides(q_cov=q).config()},
        {**cfg, "stack": st.with_overrides(horizon=10).config()},
        {**cfg, "hccbench_version": "x"},
    ]
    keys = {config_key(c) for c in changed} | {config_key(cfg)}
    assert len(keys) == len(changed) + 1
    assert canonical_json({"x": 0.1}) == '{"x":0.1}'


def test_schema_mismatch_and_missing_store(tmp_path):
    with pytest.raises(UsageError, match="no results store"):
        Store(tmp_path / "nothing", create=False)
    Store(tmp_path).close()
    con = sqlite3.connect(tmp_path / "results.sqlite")
    con.execute("UPDATE meta SET value='999' WHERE key='schema_version'")
    con.commit()
    con.close()
    with pytest.raises(UsageError, match="schema 999"):
        Store(tmp_path)


_WRITER = textwrap.dedent(
    """
    import sys, numpy as np
    from hccbench.store import CellRecord, Store
    st = Store(sys.argv[1])
    i = 0
    while True:
        m = {f"m{j}": float(i * 1000 + j) for j in range(200)}
        st.write_cell(CellRecord(f"k{i}", "c", "r", "t", "osc", "", "osc", i, 4, 10, {}, "ok", metrics=m,
                                 terminal={"a": np.full((50, 3), float(i))}))
        i += 1
        if i == 3:
            print("go", flush=True)
    """
)


def test_kill_9_while_writing_leaves_whole_cells(tmp_path):
    """SIGKILL during a stream of writes: integrity holds and every stored cell is complete (its row, its 200
    metrics and its samples), i.e. each cell was one transaction."""
    proc = subprocess.Popen([sys.executable, "-c", _WRITER, str(tmp_path)], stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "go"
    time.sleep(0.3)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    con = sqlite3.connect(tmp_path / "results.sqlite")
    assert con.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
    assert con.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    keys = [r[0] for r in con.execute("SELECT cell_key FROM cells")]
    assert len(keys) >= 3
    per_cell = dict(con.execute("SELECT cell_key, count(*) FROM metrics GROUP BY cell_key").fetchall())
    samples = dict(con.execute("SELECT cell_key, count(*) FROM samples GROUP BY cell_key").fetchall())
    assert set(per_cell) == set(keys) == set(samples)
    assert all(n == 200 for n in per_cell.values())
    for k in keys:  # values belong to their cell
        i = int(k[1:])
        (v,) = con.execute("SELECT value FROM metrics WHERE cell_key=? AND name='m7'", (k,)).fetchone()
        assert v == i * 1000 + 7
    con.close()


def test_export_csv_and_parquet(tmp_path):
    with Store(tmp_path) as st:
        st.write_cell(_record("k1"))
        st.write_cell(_record("k2", seed=4, metrics={"ee.var_x": 2.5}))
    out = export(tmp_path, "csv")
    with open(out, newline="") as fh:
        rows = {r["cell_key"]: r for r in csv.DictReader(fh)}
    assert set(rows) == {"k1", "k2"}
    assert float(rows["k1"]["m.ee.var_x"]) == 0.1 + 1e-17 and float(rows["k2"]["m.ee.var_x"]) == 2.5
    assert rows["k2"]["m.diverged"] == ""  # metric absent from that cell
    assert json.loads(rows["k1"]["settings_json"]) == {"a": [1, 2], "b": 1}
    import pyarrow.parquet as pq

    tab = pq.read_table(export(tmp_path, "parquet")).to_pylist()
    by = {r["cell_key"]: r for r in tab}
    assert by["k1"]["m.ee.var_x.ci[1]"] == 0.2 and by["k2"]["seed"] == 4 and by["k2"]["m.diverged"] is None
    with pytest.raises(UsageError, match="unknown export format"):
        export(tmp_path, "xlsx")


def test_read_only_open_writes_nothing_and_refuses_writes(tmp_path):
    with Store(tmp_path) as st:
        st.write_cell(_record("k1"))
        st.begin_run(["hccbench", "run"], {}, {})
    db = tmp_path / "results.sqlite"
    before = {p.name: p.read_bytes() for p in tmp_path.iterdir()}
    ro = Store.open_readonly(tmp_path)
    assert ro is not None and ro.done_keys() == {"k1"} and len(ro.runs()) == 1
    with pytest.raises(sqlite3.OperationalError):  # a read-only connection: writes fail
        ro.write_cell(_record("k2"))
    ro.close()
    assert {p.name: p.read_bytes() for p in tmp_path.iterdir()} == before and db.is_file()
    assert Store.open_readonly(tmp_path / "missing") is None and not (tmp_path / "missing").exists()
    f = tmp_path / "afile"
    f.write_text("x")
    for call in (lambda: Store(f), lambda: Store.open_readonly(f)):
        with pytest.raises(UsageError, match="is a file, not a directory"):
            call()


def test_runs_record_their_owner_and_older_stores_gain_the_columns(tmp_path):
    with Store(tmp_path) as st:
        rid = st.begin_run(["x"], {}, {}, (4242, "host-a", "boot:123"))
        assert st.running_runs() == [(rid, 4242, "host-a", "boot:123")]
        st.mark_interrupted(rid)
        assert st.running_runs() == [] and st.runs()[0]["status"] == "interrupted"
        st.end_run(rid, "completed")  # an explicit end still wins over nothing; mark_interrupted only touches running
        st.mark_interrupted(rid)
        assert st.runs()[0]["status"] == "completed"
    # a store written before the owner columns existed: they are added on open, old rows have no owner
    old = tmp_path / "old"
    old.mkdir()
    con = sqlite3.connect(old / "results.sqlite")
    con.execute("CREATE TABLE meta (key TEXT PRIMARY KEY, value TEXT)")
    con.execute("INSERT INTO meta VALUES ('schema_version', '1')")
    con.execute(
        "CREATE TABLE runs (run_id INTEGER PRIMARY KEY AUTOINCREMENT, started_at REAL, finished_at REAL, status TEXT,"
        " argv_json TEXT, settings_json TEXT, environment_json TEXT)"
    )
    con.execute("INSERT INTO runs (started_at, status) VALUES (1.0, 'running')")
    con.commit()
    con.close()
    with Store(old) as st:
        assert st.running_runs() == [(1, 0, "", "")]
        st.begin_run(["y"], {}, {}, (1, "h", "t"))
        assert [r["pid"] for r in st.runs()] == [None, 1]


def test_process_alive_tells_dead_and_reused_pids(tmp_path):
    import socket

    from hccbench.harness import mark_dead_runs, process_alive, process_token

    host = socket.gethostname()
    me = os.getpid()
    assert process_alive(me, host, process_token(me))
    child = subprocess.Popen([sys.executable, "-c", "pass"])
    token = process_token(child.pid)
    child.wait()  # reaped: no process has that pid any more
    assert not process_alive(child.pid, host, token)
    if process_token(me):  # Linux: a live pid with another start token is another process (a reused pid)
        assert not process_alive(me, host, process_token(me) + "0")
    assert process_alive(child.pid, "another-host", token)  # cannot be checked from here: left alone
    assert process_alive(0, host, "")  # an old row without an owner: left alone
    with Store(tmp_path) as st:
        dead = st.begin_run(["dead"], {}, {}, (child.pid, host, token))
        alive = st.begin_run(["alive"], {}, {}, (me, host, process_token(me)))
        notes = mark_dead_runs(st)
        assert [r["status"] for r in st.runs()] == ["interrupted", "running"]
        assert notes == [f"run {dead} (pid {child.pid}) was marked running but its process is gone: now 'interrupted'"]
        assert [r for r, *_ in st.running_runs()] == [alive]
