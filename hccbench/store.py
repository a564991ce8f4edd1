"""Crash-safe results store: one SQLite file per output directory, ``DIR/results.sqlite``.

Design (lessons from qpbenchmark's resumable results and benchopt's cache bugs, landscape.md §3.1-3.2):

- one row per finished *cell* (robot, task, controller, solver, seed, samples, settings) in ``cells``, keyed by
  ``cell_key`` = sha256 of the cell's full configuration (the stack's whole :meth:`TaskStack.config`, the
  controller, its settings, the SDP back-end, seed, samples, the hccbench version and the back-end version), so
  a change of any input is a new cell, never a stale hit;
- every cell is written in ONE transaction (row, long ``metrics`` table, terminal samples) as soon as it is
  finished, by the client process only; WAL journal with ``synchronous=FULL``, so a ``kill -9`` at any moment
  leaves the database consistent and loses at most the cells that were not yet committed;
- only ``status = 'ok'`` counts as done: failed cells are stored with their status and error, and run again
  next time (benchopt #584: never cache a crash as a result);
- ``attempts`` counts how often a cell was written (1 after a clean sweep; resume tests check it);
- the configuration in the key includes the hashes of the code that computes the cell and of its task file
  (:mod:`hccbench.codehash`): after an edit of hccbench or of a plugin the cell runs again;
- each ``runs`` row records the pid, host and a start token of the process that runs it (:meth:`Store.begin_run`),
  so that the next run can tell a ``running`` row whose process died (``kill -9``, a power cut) from one that is
  still running, and mark it ``interrupted`` (:meth:`Store.running_runs`, :meth:`Store.mark_interrupted`);
- :meth:`Store.open_readonly` reads a store without writing a byte (``hccbench run --dry-run``).

Tables: ``cells``, ``metrics(cell_key, name, value)``, ``samples(cell_key, task, rows, cols, data)`` (terminal task
positions of every Monte-Carlo run, float64 little-endian, for the report's scatter plots), ``runs`` (one row per
``hccbench run`` invocation: argv, settings, environment) and ``meta`` (schema version).
"""

from __future__ import annotations

import csv
import hashlib
import json
import math
import os
import sqlite3
import time
from collections.abc import Iterable, Mapping
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from hccbench.errors import UsageError

SCHEMA_VERSION = 1
DB_NAME = "results.sqlite"
# Reserved ``samples.task`` name: the (S, N) clipped torque components per run and stage (``Rollouts.clipped``),
# stored next to the terminal positions so that the clip metrics can be recounted from the store (issue 7).
CLIPPED_KEY = "__clipped__"
# Reserved ``samples.task`` names of per-stage summaries (``<prefix><task>``), for study reports that draw
# trajectories (the paper's Fig. 1) without storing every run's trajectory: over the runs that did not diverge,
# the per-stage mean (N+1, 2n_i) and unbiased covariance (N+1, (2n_i)²) of the task state [ϑ; J q̇], and the
# linear-model prediction's mean and covariance of the same shapes (HCC variants). Every reserved name starts
# with :data:`RESERVED_PREFIX`; :meth:`Store.terminal` leaves them out.
RESERVED_PREFIX = "__"
STAGE_MEAN_PREFIX = "__stage_mean__/"
STAGE_COV_PREFIX = "__stage_cov__/"
PRED_MEAN_PREFIX = "__pred_mean__/"
PRED_COV_PREFIX = "__pred_cov__/"

# Columns of ``cells`` in order; (name, SQL type).
CELL_COLUMNS: tuple[tuple[str, str], ...] = (
    ("cell_key", "TEXT PRIMARY KEY"),
    ("comparison_key", "TEXT"),
    ("robot", "TEXT"),
    ("task", "TEXT"),
    ("controller", "TEXT"),
    ("solver", "TEXT"),
    ("label", "TEXT"),
    ("seed", "INTEGER"),
    ("samples", "INTEGER"),
    ("horizon", "INTEGER"),
    ("settings_json", "TEXT"),
    ("status", "TEXT"),
    ("error", "TEXT"),
    ("metrics_json", "TEXT"),
    ("info_json", "TEXT"),
    ("recording_path", "TEXT"),
    ("started_at", "REAL"),  # Unix time, s
    ("finished_at", "REAL"),  # Unix time, s
    ("wall_time", "REAL"),  # s, whole comparison job as seen by its worker
    ("prepare_time", "REAL"),  # s, Controller.prepare (SDP build + solve)
    ("sim_time", "REAL"),  # s, Monte-Carlo rollouts
    ("hccbench_version", "TEXT"),
    ("solver_version", "TEXT"),
    ("config_json", "TEXT"),
    ("attempts", "INTEGER"),
    ("run_id", "INTEGER"),
)
CELL_FIELDS: tuple[str, ...] = tuple(c for c, _ in CELL_COLUMNS)
# Columns of ``runs`` that identify the process running it (added to older stores on open).
RUN_OWNER_COLUMNS: tuple[tuple[str, str], ...] = (("pid", "INTEGER"), ("host", "TEXT"), ("proc_token", "TEXT"))

_DDL = [
    "CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT)",
    "CREATE TABLE IF NOT EXISTS cells (" + ", ".join(f"{c} {t}" for c, t in CELL_COLUMNS) + ")",
    "CREATE TABLE IF NOT EXISTS metrics (cell_key TEXT NOT NULL, name TEXT NOT NULL, value REAL,"
    " PRIMARY KEY (cell_key, name))",
    "CREATE TABLE IF NOT EXISTS samples (cell_key TEXT NOT NULL, task TEXT NOT NULL, rows INTEGER,"
    " cols INTEGER, data BLOB, PRIMARY KEY (cell_key, task))",
    "CREATE TABLE IF NOT EXISTS runs (run_id INTEGER PRIMARY KEY AUTOINCREMENT, started_at REAL,"
    " finished_at REAL, status TEXT, argv_json TEXT, settings_json TEXT, environment_json TEXT,"
    " pid INTEGER, host TEXT, proc_token TEXT)",
    "CREATE INDEX IF NOT EXISTS cells_status ON cells (status)",
    "CREATE INDEX IF NOT EXISTS metrics_name ON metrics (name)",
]


def canonical_json(obj: Any) -> str:
    """Deterministic JSON (sorted keys, no spaces; floats by ``repr``, so equal text ⇔ bitwise-equal floats)."""
    return json.dumps(_jsonable(obj), sort_keys=True, separators=(",", ":"), allow_nan=True, default=str)


def _jsonable(v: Any) -> Any:
    """Convert numpy scalars/arrays, tuples and sets to JSON-ready Python objects."""
    if isinstance(v, Mapping):
        return {str(k): _jsonable(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_jsonable(x) for x in v]
    if isinstance(v, set | frozenset):
        return sorted(_jsonable(x) for x in v)
    if isinstance(v, np.ndarray):
        return _jsonable(v.tolist())
    if isinstance(v, np.bool_):
        return bool(v)
    if isinstance(v, np.integer):
        return int(v)
    if isinstance(v, np.floating):
        return float(v)
    return v


def config_key(config: Mapping[str, Any]) -> str:
    """``sha256`` (hex) of the canonical JSON of a configuration."""
    return hashlib.sha256(canonical_json(config).encode("utf-8")).hexdigest()


@dataclass
class CellRecord:
    """One row of ``cells`` (see the module docstring for the meaning of the key).

    Attributes mirror :data:`CELL_COLUMNS`; ``metrics``/``info``/``settings``/``config`` are dicts that are
    stored as JSON, ``samples`` maps a task name to its (S, n_i) terminal positions.
    """

    cell_key: str
    comparison_key: str
    robot: str
    task: str
    controller: str
    solver: str
    label: str
    seed: int
    samples: int
    horizon: int
    settings: dict[str, Any]
    status: str
    error: str = ""
    metrics: dict[str, Any] = field(default_factory=dict)
    info: dict[str, Any] = field(default_factory=dict)
    recording_path: str = ""
    started_at: float = 0.0
    finished_at: float = 0.0
    wall_time: float = 0.0
    prepare_time: float = 0.0
    sim_time: float = 0.0
    hccbench_version: str = ""
    solver_version: str = ""
    config: dict[str, Any] = field(default_factory=dict)
    terminal: dict[str, np.ndarray] = field(default_factory=dict)

    def row(self, run_id: int | None) -> dict[str, Any]:
        """The SQL row (JSON columns serialised; ``attempts`` is set by the store)."""
        d = asdict(self)
        d.pop("terminal")
        out = {k: d[k] for k in CELL_FIELDS if k in d}
        out["settings_json"] = canonical_json(self.settings)
        out["metrics_json"] = canonical_json(self.metrics)
        out["info_json"] = canonical_json(self.info)
        out["config_json"] = canonical_json(self.config)
        out["run_id"] = run_id
        return out


def _metric_value(v: Any) -> tuple[bool, float | None]:
    """``(numeric, value)`` for the long ``metrics`` table: bools as 0/1, NaN as NULL, strings skipped."""
    if isinstance(v, bool | np.bool_ | int | float | np.integer | np.floating):
        f = float(v)
        return True, (None if math.isnan(f) else f)
    return False, None


def flatten_metrics(metrics: Mapping[str, Any]) -> list[tuple[str, float | None]]:
    """Numeric leaves of a flat metrics dict, for the long ``metrics`` table.

    Scalars keep their name, list entries become ``name[i]`` (nested: ``name[i][j]``, e.g. ``ee.var_x.ci[0]``
    for the interval's lower bound), bools 0/1; strings and None are left out, NaN becomes NULL.
    """
    out: list[tuple[str, float | None]] = []

    def walk(name: str, v: Any) -> None:
        if isinstance(v, list | tuple | np.ndarray):
            for i, x in enumerate(v):
                walk(f"{name}[{i}]", x)
            return
        numeric, val = _metric_value(v)
        if numeric:
            out.append((name, val))

    for k, v in metrics.items():
        walk(str(k), v)
    return out


class Store:
    """The SQLite results store of one output directory (client process only writes).

    Args:
        directory: Output directory (created if missing).
        create: Create the database if it does not exist (else :class:`UsageError`).
        readonly: Read without writing a byte (see :meth:`open_readonly`); the write methods then fail.

    Raises:
        UsageError: ``directory`` is an existing file, there is no store and ``create`` is false, or the store has
            another schema version.
    """

    def __init__(self, directory: str | os.PathLike[str], create: bool = True, *, readonly: bool = False):
        self.directory = Path(directory)
        self.path = self.directory / DB_NAME
        if self.directory.exists() and not self.directory.is_dir():
            raise UsageError(f"'{directory}' is a file, not a directory")
        if not self.path.exists() and not create:
            raise UsageError(f"no results store at '{self.path}' (run `hccbench run --out {directory}` first)")
        self.readonly = readonly
        if readonly:
            # immutable=1 (no lock, no -wal/-shm files) unless a -wal file holds commits not yet checkpointed
            # (a run in progress or killed): then mode=ro reads them, through the -wal/-shm files that exist.
            wal = self.path.with_name(self.path.name + "-wal").exists()
            uri = self.path.resolve().as_uri() + ("?mode=ro" if wal else "?immutable=1")
            self.conn = sqlite3.connect(uri, uri=True, isolation_level=None, timeout=60.0)
            self.conn.row_factory = sqlite3.Row
            self._check_schema()
            return
        if create:
            self.directory.mkdir(parents=True, exist_ok=True)
        # Autocommit mode: transactions are explicit (BEGIN IMMEDIATE ... COMMIT), one per cell.
        self.conn = sqlite3.connect(str(self.path), isolation_level=None, timeout=60.0)
        self.conn.row_factory = sqlite3.Row
        self.conn.execute("PRAGMA journal_mode=WAL")
        self.conn.execute("PRAGMA synchronous=FULL")
        self.conn.execute("PRAGMA foreign_keys=ON")
        self._init_schema()

    @classmethod
    def open_readonly(cls, directory: str | os.PathLike[str]) -> Store | None:
        """The store of ``directory`` opened read-only (nothing is created or written), None if there is none.

        Raises:
            UsageError: ``directory`` is a file, or the store has another schema version.
        """
        d = Path(directory)
        if d.exists() and not d.is_dir():
            raise UsageError(f"'{directory}' is a file, not a directory")
        if not (d / DB_NAME).is_file():
            return None
        return cls(d, create=False, readonly=True)

    def _check_schema(self) -> None:
        row = self.conn.execute("SELECT value FROM meta WHERE key='schema_version'").fetchone()
        if row is not None and int(row[0]) != SCHEMA_VERSION:
            raise UsageError(
                f"'{self.path}' has store schema {row[0]}, this hccbench writes schema {SCHEMA_VERSION}; "
                "use a new --out directory"
            )

    def _init_schema(self) -> None:
        self.conn.execute("BEGIN IMMEDIATE")
        try:
            for stmt in _DDL:
                self.conn.execute(stmt)
            have = {r[1] for r in self.conn.execute("PRAGMA table_info(runs)")}
            for col, typ in RUN_OWNER_COLUMNS:  # stores written before these columns existed
                if col not in have:
                    self.conn.execute(f"ALTER TABLE runs ADD COLUMN {col} {typ}")
            cur = self.conn.execute("SELECT value FROM meta WHERE key='schema_version'")
            if cur.fetchone() is None:
                self.conn.execute("INSERT INTO meta VALUES ('schema_version', ?)", (str(SCHEMA_VERSION),))
            self._check_schema()
            self.conn.execute("COMMIT")
        except BaseException:
            self.conn.execute("ROLLBACK")
            raise

    # -- writing ---------------------------------------------------------------------------------------
    def begin_run(
        self,
        argv: list[str],
        settings: Mapping[str, Any],
        environment: Mapping[str, Any],
        owner: tuple[int, str, str] = (0, "", ""),
    ) -> int:
        """Record one ``hccbench run`` invocation; returns its ``run_id``.

        Args:
            argv: The command line.
            settings: The run's settings (JSON-ready).
            environment: Versions and machine (JSON-ready).
            owner: ``(pid, host, start token)`` of the process running it (see :meth:`running_runs`).
        """
        cur = self.conn.execute(
            "INSERT INTO runs (started_at, status, argv_json, settings_json, environment_json, pid, host, proc_token)"
            " VALUES (?, 'running', ?, ?, ?, ?, ?, ?)",
            (time.time(), canonical_json(argv), canonical_json(settings), canonical_json(environment), *owner),
        )
        return int(cur.lastrowid or 0)

    def end_run(self, run_id: int, status: str) -> None:
        """Mark an invocation finished (``completed``, ``interrupted``, ``error``)."""
        self.conn.execute("UPDATE runs SET finished_at=?, status=? WHERE run_id=?", (time.time(), status, run_id))

    def running_runs(self) -> list[tuple[int, int, str, str]]:
        """``(run_id, pid, host, start token)`` of every run still marked ``running``."""
        q = "SELECT run_id, pid, host, proc_token FROM runs WHERE status='running' ORDER BY run_id"
        return [(int(r[0]), int(r[1] or 0), str(r[2] or ""), str(r[3] or "")) for r in self.conn.execute(q)]

    def mark_interrupted(self, run_id: int) -> None:
        """Mark a ``running`` run whose process is gone as ``interrupted`` (its ``finished_at`` stays unknown)."""
        self.conn.execute("UPDATE runs SET status='interrupted' WHERE run_id=? AND status='running'", (run_id,))

    def write_cell(self, rec: CellRecord, run_id: int | None = None) -> None:
        """Insert or replace one cell, its metrics and its terminal samples in ONE transaction.

        Re-writing a cell (a failed cell that ran again, or ``--rerun``) replaces it and increments
        ``attempts``.
        """
        row = rec.row(run_id)
        cols = [c for c in CELL_FIELDS if c != "attempts"]
        placeholders = ", ".join(f":{c}" for c in cols)
        updates = ", ".join(f"{c}=excluded.{c}" for c in cols if c != "cell_key")
        sql = (
            f"INSERT INTO cells ({', '.join(cols)}, attempts) VALUES ({placeholders}, 1)"
            f" ON CONFLICT(cell_key) DO UPDATE SET {updates}, attempts=cells.attempts+1"
        )
        metric_rows = [(rec.cell_key, name, val) for name, val in flatten_metrics(rec.metrics)]
        sample_rows = []
        for task, arr in rec.terminal.items():
            a = np.ascontiguousarray(np.asarray(arr, dtype="<f8"))
            if a.ndim == 1:
                a = a[:, None]
            sample_rows.append((rec.cell_key, task, int(a.shape[0]), int(a.shape[1]), a.tobytes()))
        c = self.conn
        c.execute("BEGIN IMMEDIATE")
        try:
            c.execute(sql, {k: row[k] for k in cols})
            c.execute("DELETE FROM metrics WHERE cell_key=?", (rec.cell_key,))
            c.execute("DELETE FROM samples WHERE cell_key=?", (rec.cell_key,))
            c.executemany("INSERT INTO metrics VALUES (?, ?, ?)", metric_rows)
            c.executemany("INSERT INTO samples VALUES (?, ?, ?, ?, ?)", sample_rows)
            c.execute("COMMIT")
        except BaseException:
            c.execute("ROLLBACK")
            raise

    # -- reading ---------------------------------------------------------------------------------------
    def done_keys(self) -> set[str]:
        """Keys of the cells that finished successfully (``status = 'ok'``)."""
        return {r[0] for r in self.conn.execute("SELECT cell_key FROM cells WHERE status='ok'")}

    def cells(self, status: str | None = None) -> list[dict[str, Any]]:
        """All cells (optionally of one status) as dicts, JSON columns decoded (``settings``, ``metrics``, …)."""
        q = "SELECT * FROM cells" + (" WHERE status=?" if status else "") + " ORDER BY robot, task, seed, label"
        out = []
        for r in self.conn.execute(q, (status,) if status else ()):
            d = dict(r)
            for col in ("settings", "metrics", "info", "config"):
                d[col] = json.loads(d.pop(f"{col}_json") or "{}")
            out.append(d)
        return out

    def metrics_long(self) -> list[tuple[str, str, float | None]]:
        """The long table ``(cell_key, name, value)``."""
        return [tuple(r) for r in self.conn.execute("SELECT cell_key, name, value FROM metrics ORDER BY 1, 2")]

    def terminal(self, cell_key: str) -> dict[str, np.ndarray]:
        """Terminal task positions per task, (S, n_i) arrays, of one cell."""
        out = {}
        for task, rows, cols, data in self.conn.execute(
            "SELECT task, rows, cols, data FROM samples WHERE cell_key=?", (cell_key,)
        ):
            if task.startswith(RESERVED_PREFIX):
                continue
            out[task] = np.frombuffer(data, dtype="<f8").reshape(rows, cols).copy()
        return out

    def stage_summaries(self, cell_key: str) -> dict[str, dict[str, np.ndarray]]:
        """Per-stage summaries of one cell by kind and task (the reserved names above; empty if not stored).

        Returns:
            ``{"stage_mean": {task: (N+1, d)}, "stage_cov": {task: (N+1, d, d)}, "pred_mean": ...,
            "pred_cov": ...}`` with ``d = 2 n_i``, only the kinds stored.
        """
        kinds = {
            STAGE_MEAN_PREFIX: "stage_mean",
            STAGE_COV_PREFIX: "stage_cov",
            PRED_MEAN_PREFIX: "pred_mean",
            PRED_COV_PREFIX: "pred_cov",
        }
        out: dict[str, dict[str, np.ndarray]] = {}
        for name, rows, cols, data in self.conn.execute(
            "SELECT task, rows, cols, data FROM samples WHERE cell_key=?", (cell_key,)
        ):
            for prefix, kind in kinds.items():
                if name.startswith(prefix):
                    a = np.frombuffer(data, dtype="<f8").reshape(rows, cols).copy()
                    if kind.endswith("cov"):
                        d = int(round(math.sqrt(cols)))
                        a = a.reshape(rows, d, d)
                    out.setdefault(kind, {})[name.removeprefix(prefix)] = a
        return out

    def clipped(self, cell_key: str) -> np.ndarray | None:
        """Clipped torque components per run and stage, (S, N) ints, of one cell (None if not stored)."""
        row = self.conn.execute(
            "SELECT rows, cols, data FROM samples WHERE cell_key=? AND task=?", (cell_key, CLIPPED_KEY)
        ).fetchone()
        if row is None:
            return None
        rows, cols, data = row
        return np.frombuffer(data, dtype="<f8").reshape(rows, cols).astype(int)

    def runs(self) -> list[dict[str, Any]]:
        """The recorded invocations, oldest first, JSON columns decoded."""
        out = []
        for r in self.conn.execute("SELECT * FROM runs ORDER BY run_id"):
            d = dict(r)
            for col in ("argv", "settings", "environment"):
                d[col] = json.loads(d.pop(f"{col}_json") or "null")
            out.append(d)
        return out

    def close(self) -> None:
        """Close the connection."""
        self.conn.close()

    def __enter__(self) -> Store:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# -- export --------------------------------------------------------------------------------------------
EXPORT_COLUMNS: tuple[str, ...] = (
    "cell_key",
    "robot",
    "task",
    "controller",
    "solver",
    "label",
    "seed",
    "samples",
    "horizon",
    "settings_json",
    "status",
    "error",
    "recording_path",
    "started_at",
    "finished_at",
    "wall_time",
    "prepare_time",
    "sim_time",
    "hccbench_version",
    "solver_version",
)


def wide_table(store: Store) -> tuple[list[str], list[dict[str, Any]]]:
    """One row per cell: the cell columns of :data:`EXPORT_COLUMNS` plus one column per metric name.

    Returns:
        ``(columns, rows)``; metric columns are sorted and prefixed ``m.``.
    """
    rows: dict[str, dict[str, Any]] = {}
    for r in store.conn.execute(f"SELECT {', '.join(EXPORT_COLUMNS)} FROM cells ORDER BY robot, task, seed, label"):
        rows[r["cell_key"]] = dict(r)
    names: set[str] = set()
    for key, name, value in store.metrics_long():
        if key in rows:
            rows[key][f"m.{name}"] = value
            names.add(f"m.{name}")
    cols = list(EXPORT_COLUMNS) + sorted(names)
    return cols, [{c: row.get(c) for c in cols} for row in rows.values()]


def export(directory: str | os.PathLike[str], fmt: str = "csv", output: str | None = None) -> Path:
    """Write the wide table of ``DIR/results.sqlite`` to CSV or Parquet.

    Args:
        directory: Output directory of a sweep.
        fmt: ``csv`` or ``parquet``.
        output: Output path (default ``DIR/results.<fmt>``).

    Returns:
        The written path.

    Raises:
        UsageError: No store in the directory, an unknown format, or an output path that cannot be written.
    """
    if fmt not in ("csv", "parquet"):
        raise UsageError(f"unknown export format '{fmt}' (valid: csv, parquet)")
    with Store(directory, create=False) as store:
        cols, rows = wide_table(store)
    out = Path(output) if output else Path(directory) / f"results.{fmt}"
    try:
        if fmt == "csv":
            with open(out, "w", newline="", encoding="utf-8") as fh:
                w = csv.DictWriter(fh, fieldnames=cols)
                w.writeheader()
                w.writerows(rows)
        else:
            import pyarrow as pa
            import pyarrow.parquet as pq

            pq.write_table(pa.Table.from_pylist(rows, schema=_arrow_schema(cols)), out)
    except OSError as exc:
        raise UsageError(f"cannot write the export to '{out}': {exc.strerror or exc}") from exc
    return out


def _arrow_schema(cols: Iterable[str]) -> Any:
    import pyarrow as pa

    ints = {"seed", "samples", "horizon"}
    floats = {"started_at", "finished_at", "wall_time", "prepare_time", "sim_time"}
    fields = []
    for c in cols:
        if c in ints:
            fields.append(pa.field(c, pa.int64()))
        elif c in floats or c.startswith("m."):
            fields.append(pa.field(c, pa.float64()))
        else:
            fields.append(pa.field(c, pa.string()))
    return pa.schema(fields)
