"""The sweep harness behind ``hccbench run``: suites → jobs → isolated workers → the store → the report.

**Jobs.** A suite expands into comparisons (:mod:`hccbench.suites`). Cells already in the store with status
``ok`` are skipped (``--rerun`` redoes them); a cell's key covers its whole configuration, the versions of
hccbench and of its SDP back-end, and the hashes of the code that computes it and of its task file
(:mod:`hccbench.codehash`), so an edit of the code is never answered from the store. ``--dry-run`` lists the
cells and which are done, and stops there (nothing is created or written). Two kinds of job run on the workers:

- *prepare*: one per distinct SDP problem (stack configuration, SDP controller, back-end, settings; the
  seed plays no part): builds and solves the SDPs once and returns the pickled policy, which every comparison
  that needs it receives (and which is cached under ``DIR/cache/``, so a resumed sweep does not solve again);
- *compare*: one comparison (:func:`hccbench.evaluate.evaluate`): one noise bank shared by its controllers.

**Isolation.** The executor (a local ``ProcessPoolExecutor`` with the spawn context, ``--jobs N``, or a Dask
cluster via ``Client.get_executor()``) runs :func:`guarded`, which hands the pickled job to a persistent child
interpreter (:mod:`hccbench.workers`) over a pipe and waits with
the time limit. A job that exceeds ``--time-limit`` is killed (status ``timeout``); a child that dies
(segfault, ``kill -9``, the OOM killer) is reported with its signal (status ``crashed``) and replaced;
exceptions, ``MemoryError`` included, are caught in the child (status ``error``). The sweep goes on either
way. Children pin their BLAS pools to one thread (``OMP_NUM_THREADS`` etc. set in their environment before
numpy is imported), ignore Ctrl-C, write stray output to ``DIR/logs/worker-<pid>.log`` and exit when their
parent goes away. Every job runs the same code in the same kind of child whichever executor ran it, so the
metrics are bitwise identical across executors.

**Writes.** Only the client process writes the store: one transaction per cell, as each comparison returns.
Ctrl-C stops submitting, stops the workers, keeps everything already written and exits with 130; a
``kill -9`` loses at most the comparisons in flight, and the next run marks the killed run ``interrupted`` (each
``runs`` row records its process's pid, host and start token: a row still ``running`` whose process on this
host is gone, or is another process with the same pid, is dead; rows of other hosts are left alone).

**Exit codes** (:mod:`hccbench.errors`): 0 when every cell of the run is ``ok``; 3 when some failed (the count
is printed; ``--allow-failures`` makes it 0: the failures are results, listed in the report); 2 for bad input
(also an unreachable ``--scheduler``); 1 when the report could not be written; 130 on Ctrl-C.
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import pickle
import signal
import socket
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from hccbench import __version__, registry, suites
from hccbench.codehash import HCCBENCH_DIST, CodeHasher
from hccbench.conic import make_solver
from hccbench.errors import EXIT_ERROR, EXIT_FAILED_CELLS, EXIT_OK, UsageError
from hccbench.evaluate import RunRequest
from hccbench.store import CellRecord, Store, canonical_json, config_key
from hccbench.suites import CellPlan, ComparisonPlan
from hccbench.workers import (
    STARTUP_TIMEOUT,
    CompareJob,
    CompareReply,
    JobFailure,
    PrepareJob,
    PrepareReply,
    WorkerPool,
)

DEFAULT_TIME_LIMIT = 1800.0  # s per job (one comparison, or one shared SDP preparation)
RECORD_THRESHOLD = 24  # recordings are on by default for sweeps of at most this many comparisons


# ===================================================================================== planning
@dataclass
class _Comparison:
    """Client-side bookkeeping of one comparison."""

    plan: ComparisonPlan
    key: str
    needed: list[CellPlan]  # cells to store
    cell_keys: dict[str, str]  # label -> cell key
    configs: dict[str, dict[str, Any]]  # label -> full config
    prep_keys: dict[str, str]  # label -> prepare key (SDP cells)
    record_path: str | None = None


def _versions(plans: list[ComparisonPlan]) -> dict[str, str]:
    """Versions of the SDP back-ends used (``spec -> version``), checking that each is usable here."""
    out: dict[str, str] = {}
    for p in plans:
        for c in p.cells:
            if c.solver and c.solver not in out:
                name = c.solver.partition(":")[0]
                cls = registry.load("solvers", name)
                ok, reason = registry.availability(cls)
                if not ok:
                    raise UsageError(f"solver '{c.solver}' is not usable here: {reason}")
                out[c.solver] = str(make_solver(c.solver).version())
    return out


def _check_controllers(plans: list[ComparisonPlan]) -> None:
    """Construct every (controller, settings) once, so that a bad setting is a usage error before any work.

    Raises:
        UsageError: A controller rejects its settings (the message names the setting and the valid ones).
    """
    seen: set[tuple[str, str]] = set()
    for p in plans:
        for c in p.cells:
            key = (c.controller, canonical_json(c.settings))
            if c.reference or key in seen:
                continue
            seen.add(key)
            registry.load("controllers", c.controller)(**c.settings)


def cell_code(hasher: CodeHasher, p: ComparisonPlan, c: CellPlan) -> dict[str, str]:
    """The code and file hashes behind one cell: ``{distribution: source digest, ..., "task_file": digest}``.

    The distributions are hccbench and those of the plugins the cell uses: its robot, its controller, its SDP
    back-end and its task (when the task is a registered plugin; a task given by path is its file alone).
    """
    plugins = [("robots", p.stack.robot), ("controllers", c.controller)]
    if c.solver:
        plugins.append(("solvers", c.solver.partition(":")[0]))
    if p.task and p.task in registry.names("tasks"):
        plugins.append(("tasks", p.task))
    code = {HCCBENCH_DIST: hasher.distribution(HCCBENCH_DIST)}
    for kind, name in plugins:
        dist, top = registry.code_source(kind, name)
        code[dist] = hasher.distribution(dist, (top,))
    code["task_file"] = hasher.file(p.stack.path)
    return dict(sorted(code.items()))


def _cell_config(
    p: ComparisonPlan, c: CellPlan, stack_cfg: dict[str, Any], versions: dict[str, str], code: dict[str, str]
) -> dict[str, Any]:

    return {
        "stack": stack_cfg,
        "controller": c.controller,
        "solver": c.solver,
        "settings": c.settings,
        "seed": p.seed,
        "samples": p.samples,
        "hccbench_version": __version__,
        "solver_version": versions.get(c.solver, ""),
        "code": code,
        **_evaluation_options(p),
    }


def _evaluation_options(p: ComparisonPlan) -> dict[str, Any]:
    """What a comparison evaluates beyond the default (pooled banks, the linear model); {} for the default."""
    out: dict[str, Any] = {}
    if p.pool:
        out["pool"] = list(p.pool)
    if p.linear_model:
        out["linear_model"] = True
    return out


def _prep_config(
    stack_cfg: dict[str, Any], c: CellPlan, versions: dict[str, str], code: dict[str, str]
) -> dict[str, Any]:

    return {
        "kind": "prepare",
        "stack": stack_cfg,
        "controller": c.controller,
        "solver": c.solver,
        "settings": c.settings,
        "hccbench_version": __version__,
        "solver_version": versions.get(c.solver, ""),
        "code": code,
    }


@dataclass
class CellKeys:
    """Every key of one comparison: per cell label its key, configuration and (SDP cells) prepare key."""

    comparison: str
    cells: dict[str, str]
    configs: dict[str, dict[str, Any]]
    prepares: dict[str, str]


def comparison_keys(p: ComparisonPlan, versions: dict[str, str], hasher: CodeHasher) -> CellKeys:
    """The keys of one comparison's cells, their configurations and the prepare keys of its SDP cells."""
    stack_cfg = p.stack.config()
    keys = CellKeys("", {}, {}, {})
    codes: dict[str, str] = {}
    for c in p.cells:
        code = cell_code(hasher, p, c)
        codes.update(code)
        cfg = _cell_config(p, c, stack_cfg, versions, code)
        keys.cells[c.label], keys.configs[c.label] = config_key(cfg), cfg
        if c.uses_sdp:
            keys.prepares[c.label] = config_key(_prep_config(stack_cfg, c, versions, code))
    keys.comparison = config_key(
        {
            "stack": stack_cfg,
            "seed": p.seed,
            "samples": p.samples,
            "version": __version__,
            "code": codes,
            **_evaluation_options(p),
        }
    )
    return keys


def plan_comparisons(
    plans: list[ComparisonPlan], done: set[str], versions: dict[str, str], hasher: CodeHasher | None = None
) -> tuple[list[_Comparison], int]:
    """Keys of every cell, and the comparisons that still have cells to run.

    Args:
        plans: The expanded comparisons.
        done: Keys of the cells already in the store with status ``ok``.
        versions: SDP back-end versions (:func:`_versions`).
        hasher: Code hasher of this run (None: a new one).

    Returns:
        ``(comparisons with work, number of cells skipped because they are done)``.
    """
    hasher = hasher or CodeHasher()
    out: list[_Comparison] = []
    skipped = 0
    for p in plans:
        k = comparison_keys(p, versions, hasher)
        needed = [c for c in p.cells if k.cells[c.label] not in done]
        skipped += len(p.cells) - len(needed)
        if needed:
            preps = {c.label: k.prepares[c.label] for c in needed if c.uses_sdp}
            out.append(_Comparison(p, k.comparison, needed, k.cells, k.configs, preps))
    return out, skipped


def _assign_recordings(comps: list[_Comparison], out_dir: Path) -> None:
    names: dict[str, list[_Comparison]] = {}
    for c in comps:
        p = c.plan
        names.setdefault(f"{p.stack.robot}_{p.stack.name}_seed{p.seed}", []).append(c)
    for base, group in names.items():
        for c in group:
            name = base if len(group) == 1 else f"{base}_{c.key[:8]}"
            c.record_path = str(out_dir / "recordings" / f"{name}.rrd")


# ===================================================================================== progress
class _Progress:
    """Live rich display (TTY), plain log lines, or nothing."""

    def __init__(self, mode: str, total: int, skipped: int, out_dir: Path):
        self.mode, self.total, self.skipped, self.out_dir = mode, total, skipped, out_dir
        self.ok = self.failed = 0
        self.t0 = time.monotonic()
        self.running: dict[int, tuple[str, float]] = {}
        self.live: Any = None
        self.console: Any = None
        if mode == "live":
            from rich.console import Console
            from rich.live import Live

            self.console = Console(stderr=True)
            self.live = Live(self._render(), console=self.console, refresh_per_second=4, transient=False)
            self.live.start()
        elif mode == "plain":
            self.log(f"{total} cells to run ({skipped} already in the store) -> {out_dir}")

    def log(self, line: str) -> None:
        """One line (plain mode) or above the live display."""
        if self.mode == "plain":
            print(f"hccbench: {line}", file=sys.stderr, flush=True)
        elif self.mode == "live" and self.console is not None:
            self.console.print(line, highlight=False, markup=False)

    def started(self, jid: int, desc: str) -> None:
        """A job was submitted."""
        self.running[jid] = (desc, time.monotonic())
        self.refresh()

    def finished(self, jid: int, desc: str, n_ok: int, n_failed: int, reasons: list[str], seconds: float) -> None:
        """A job came back (a comparison with its cells, or a shared SDP preparation with none)."""
        self.running.pop(jid, None)
        self.ok += n_ok
        self.failed += n_failed
        done = self.ok + self.failed
        tag = "ok" if not n_failed and not reasons else "FAILED"
        extra = "" if not reasons else ": " + "; ".join(reasons)
        where = f"[{done}/{self.total}]" if n_ok + n_failed else "[prepared]"
        self.log(f"{where} {tag} {desc} ({seconds:.1f} s){extra}")
        self.refresh()

    def eta(self) -> str:
        """Remaining time from the mean time per finished cell."""
        done = self.ok + self.failed
        if not done:
            return "?"
        rem = (time.monotonic() - self.t0) / done * (self.total - done)
        return _hms(rem)

    def _render(self) -> Any:
        from rich.console import Group
        from rich.text import Text

        done = self.ok + self.failed
        lines = [
            Text.from_markup(f"[bold]hccbench run[/] → {self.out_dir}"),
            Text.from_markup(
                f"[green]{self.ok} done[/] · [red]{self.failed} failed[/] · {self.total - done} remaining"
                f" ({self.skipped} already in the store) · elapsed {_hms(time.monotonic() - self.t0)}"
                f" · ETA {self.eta()}"
            ),
        ]
        for desc, t0 in list(self.running.values()):
            lines.append(Text(f"  running {_hms(time.monotonic() - t0):>6}  {desc}", overflow="ellipsis", no_wrap=True))
        return Group(*lines)

    def refresh(self) -> None:
        """Redraw the live display."""
        if self.live is not None:
            self.live.update(self._render())

    def stop(self) -> None:
        """Remove the live display."""
        if self.live is not None:
            self.live.update(self._render())
            self.live.stop()
            self.live = None


def _hms(s: float) -> str:
    s = int(max(0.0, s))
    return f"{s // 3600}:{s % 3600 // 60:02d}:{s % 60:02d}" if s >= 3600 else f"{s // 60}:{s % 60:02d}"


# ===================================================================================== the sweep
@dataclass
class _Inflight:
    jid: int
    kind: str  # "prepare" | "compare"
    key: str  # prepare key or comparison key
    payload: bytes
    desc: str
    submitted: float
    attempt: int = 1


class Sweep:
    """The client side of one ``hccbench run``: scheduling, failure handling, writing the store."""

    def __init__(
        self,
        store: Store,
        comps: list[_Comparison],
        versions: dict[str, str],
        out_dir: Path,
        *,
        time_limit: float,
        rerun: bool,
        run_id: int,
        progress: _Progress,
    ):
        self.store, self.comps, self.versions, self.out_dir = store, comps, versions, out_dir
        self.time_limit, self.rerun, self.run_id, self.progress = time_limit, rerun, run_id, progress
        self.log_dir = str(out_dir.resolve() / "logs")  # absolute: workers may run elsewhere (Dask)
        self.cache_dir = out_dir / "cache"
        self.prep: dict[str, PrepareReply] = {}  # resolved prepares
        self.prep_jobs: dict[str, PrepareJob] = {}  # key -> job still to run
        self.written_ok = self.written_failed = 0
        self._next_id = 0
        for comp in comps:
            for c in comp.needed:
                if c.uses_sdp:
                    k = comp.prep_keys[c.label]
                    if k in self.prep or k in self.prep_jobs:
                        continue
                    cached = None if rerun else self._load_cached(k)
                    if cached is not None:
                        self.prep[k] = cached
                    else:
                        self.prep_jobs[k] = PrepareJob(k, comp.plan.stack, c.controller, c.solver, c.settings, c.label)

    # -- prepare cache -------------------------------------------------------------------------------
    def _load_cached(self, key: str) -> PrepareReply | None:
        path = self.cache_dir / f"prepare-{key}.pkl"
        if not path.is_file():
            return None
        try:
            with open(path, "rb") as fh:
                reply = pickle.load(fh)
        except Exception:  # noqa: BLE001 - a torn or stale cache file is ignored and rewritten
            return None
        return reply if isinstance(reply, PrepareReply) and reply.status == "ok" else None

    def _save_cached(self, key: str, reply: PrepareReply) -> None:
        if reply.status != "ok" or reply.policy is None:
            return  # never cache failures (benchopt #584)
        self.cache_dir.mkdir(parents=True, exist_ok=True)
        tmp = self.cache_dir / f".prepare-{key}.{os.getpid()}.tmp"
        with open(tmp, "wb") as fh:
            pickle.dump(reply, fh, protocol=pickle.HIGHEST_PROTOCOL)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, self.cache_dir / f"prepare-{key}.pkl")

    # -- building jobs -------------------------------------------------------------------------------
    def _ready(self, comp: _Comparison) -> bool:
        return all(k in self.prep for k in comp.prep_keys.values())

    def _compare_job(self, comp: _Comparison) -> CompareJob:
        reqs = []
        for c in comp.needed:
            if c.reference:
                continue
            r = RunRequest(c.label, c.controller, c.solver, dict(c.settings))
            if c.uses_sdp:
                pr = self.prep[comp.prep_keys[c.label]]
                r.prepare_time = pr.prepare_time
                if pr.status != "ok":
                    r.failure, r.info = (pr.status, pr.message), dict(pr.info)
                elif pr.policy is not None:
                    r.policy = pr.policy
            reqs.append(r)
        p = comp.plan
        return CompareJob(comp.key, p.stack, p.seed, p.samples, reqs, comp.record_path, p.pool, p.linear_model)

    @staticmethod
    def _desc(comp: _Comparison) -> str:
        p = comp.plan
        labels = ", ".join(c.label for c in comp.needed if not c.reference) or "reference"
        seeds = f"seeds={','.join(map(str, p.pool))}" if p.pool else f"seed={p.seed}"
        return f"{p.stack.name} N={p.stack.horizon} {seeds} S={p.samples}: {labels}"

    # -- results ---------------------------------------------------------------------------------------
    def _on_prepare(self, key: str, reply: Any) -> tuple[int, int, list[str]]:
        if isinstance(reply, JobFailure):
            reply = PrepareReply(reply.status, f"SDP preparation {reply.message}")
        self.prep[key] = reply
        self._save_cached(key, reply)
        reasons = [] if reply.status == "ok" else [f"{reply.status}: {reply.message}"]
        return 0, 0, reasons

    def _on_compare(self, comp: _Comparison, reply: Any) -> tuple[int, int, list[str]]:
        p = comp.plan
        n_ok = n_fail = 0
        reasons: list[str] = []
        failed: dict[str, list[str]] = {}
        rec_path = ""
        if isinstance(reply, CompareReply) and reply.recording_path:
            try:
                rec_path = os.path.relpath(reply.recording_path, self.out_dir)
            except ValueError:
                rec_path = reply.recording_path
        if isinstance(reply, CompareReply) and reply.recording_error:
            reasons.append(reply.recording_error)
        for c in comp.needed:
            base = {
                "cell_key": comp.cell_keys[c.label],
                "comparison_key": comp.key,
                "robot": p.stack.robot,
                "task": p.stack.name,
                "controller": c.controller,
                "solver": c.solver,
                "label": c.label,
                "seed": p.seed,
                "samples": p.samples,
                "horizon": p.stack.horizon,
                "settings": dict(c.settings),
                "hccbench_version": __version__,
                "solver_version": self.versions.get(c.solver, ""),
                "config": comp.configs[c.label],
            }
            if isinstance(reply, CompareReply):
                o = reply.outcomes.get(c.label)
                if o is None:
                    rec = CellRecord(**base, status="error", error="no outcome for this cell")
                else:
                    info = dict(o.info)
                    info["worker"] = reply.worker
                    rec = CellRecord(
                        **base,
                        status=o.status,
                        error=o.error,
                        metrics=o.metrics,
                        info=info,
                        recording_path=rec_path,
                        prepare_time=o.prepare_time,
                        sim_time=o.sim_time,
                        terminal=o.terminal,
                    )
                rec.started_at, rec.finished_at, rec.wall_time = (
                    reply.started_at,
                    reply.finished_at,
                    reply.wall_time,
                )
            else:
                fail = reply if isinstance(reply, JobFailure) else JobFailure("error", repr(reply))
                pr = self.prep.get(comp.prep_keys.get(c.label, ""))
                if pr is not None and pr.status != "ok":  # its SDP had failed already: that is its result
                    fail = JobFailure(pr.status, pr.message, fail.started_at, fail.finished_at)
                rec = CellRecord(**base, status=fail.status, error=fail.message)
                if pr is not None:
                    rec.info, rec.prepare_time = dict(pr.info), pr.prepare_time
                rec.started_at, rec.finished_at = fail.started_at, fail.finished_at
                rec.wall_time = max(0.0, fail.finished_at - fail.started_at)
            self.store.write_cell(rec, self.run_id)
            if rec.status == "ok":
                n_ok += 1
            else:
                n_fail += 1
                failed.setdefault(f"{rec.status}: {rec.error}", []).append(c.label)
        reasons += [f"{', '.join(labels)}: {why}" for why, labels in failed.items()]
        return n_ok, n_fail, reasons

    # -- the loop ----------------------------------------------------------------------------------------
    def run(self, executor: WorkerPool) -> None:
        """Run every job; returns when all comparisons are written (raises KeyboardInterrupt on Ctrl-C)."""
        from concurrent.futures import FIRST_COMPLETED, wait
        from concurrent.futures.process import BrokenProcessPool

        pending_prep = list(self.prep_jobs.values())
        pending_cmp = list(self.comps)
        inflight: dict[Any, _Inflight] = {}
        by_key = {c.key: c for c in self.comps}
        # a backstop in case a babysitter itself hangs: the child's own limit plus its startup
        hard_limit = self.time_limit + STARTUP_TIMEOUT + 60.0

        def submit(item: _Inflight) -> None:
            fut = executor.submit(item.payload, self.time_limit, self.log_dir)
            item.submitted = time.monotonic()
            inflight[fut] = item
            self.progress.started(item.jid, item.desc)

        def new_item(kind: str, key: str, job: Any, desc: str) -> _Inflight:
            self._next_id += 1
            return _Inflight(self._next_id, kind, key, pickle.dumps(job, protocol=pickle.HIGHEST_PROTOCOL), desc, 0.0)

        def handle(item: _Inflight, reply: Any) -> None:
            secs = time.monotonic() - item.submitted
            if item.kind == "prepare":
                res = self._on_prepare(item.key, reply)
            else:
                res = self._on_compare(by_key[item.key], reply)
            self.written_ok += res[0]
            self.written_failed += res[1]
            self.progress.finished(item.jid, item.desc, *res, secs)

        while pending_prep or pending_cmp or inflight:
            while len(inflight) < executor.capacity and (pending_prep or pending_cmp):
                if pending_prep:
                    j = pending_prep.pop(0)
                    submit(new_item("prepare", j.key, j, f"SDP {j.label} on {j.stack.name} N={j.stack.horizon}"))
                    continue
                ready = next((c for c in pending_cmp if self._ready(c)), None)
                if ready is None:
                    break
                pending_cmp.remove(ready)
                submit(new_item("compare", ready.key, self._compare_job(ready), self._desc(ready)))
            finished, _ = wait(list(inflight), timeout=0.25, return_when=FIRST_COMPLETED)
            broken: list[_Inflight] = []
            for fut in finished:
                item = inflight.pop(fut)
                try:
                    reply = pickle.loads(fut.result())
                except BrokenProcessPool:
                    broken.append(item)
                    continue
                except Exception as exc:  # noqa: BLE001 - e.g. Dask KilledWorker: the job failed
                    reply = JobFailure("crashed", f"{type(exc).__name__}: {exc}".splitlines()[0], 0.0, time.time())
                handle(item, reply)
            now = time.monotonic()
            for fut, item in list(inflight.items()):
                if now - item.submitted > hard_limit:
                    inflight.pop(fut)
                    fut.cancel()
                    handle(
                        item,
                        JobFailure("timeout", f"worker unresponsive after {hard_limit:g} s", 0.0, time.time()),
                    )
                    if executor.kind == "local":
                        broken.extend(inflight.values())
                        inflight.clear()
            if broken:
                # the local pool broke (a babysitter died): restart it and retry what was in flight once
                for fut, item in list(inflight.items()):
                    broken.append(item)
                    inflight.pop(fut)
                executor.restart()
                for item in broken:
                    if item.attempt >= 2:
                        handle(item, JobFailure("crashed", "the worker pool broke twice while running this job"))
                    else:
                        item.attempt += 1
                        submit(item)
            self.progress.refresh()


def _progress_mode(args: argparse.Namespace) -> str:
    if getattr(args, "quiet", False):
        return "quiet"
    if getattr(args, "plain", False) or not sys.stderr.isatty():
        return "plain"
    return "live"


def _check_not_file(out: Path) -> None:
    if out.exists() and not out.is_dir():
        raise UsageError(f"--out '{out}' is a file, not a directory")


def _check_out_dir(out: Path) -> None:
    _check_not_file(out)
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe = out / f".write-test-{os.getpid()}"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as exc:
        raise UsageError(f"output directory '{out}' is not writable: {exc.strerror or exc}") from exc


# ===================================================================================== runs that died
def _boot_id() -> str:
    try:
        return Path("/proc/sys/kernel/random/boot_id").read_text().strip()
    except OSError:
        return ""


def process_token(pid: int) -> str:
    """An identity of a running process beyond its pid: boot id and start time (Linux ``/proc``), "" elsewhere.

    Two processes with the same pid (a reused pid, or one after a reboot) have different tokens.
    """
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return ""
    fields = stat.rsplit(")", 1)[-1].split()
    start = fields[19] if len(fields) > 19 else ""  # field 22 of proc(5): start time in clock ticks after boot
    return f"{_boot_id()}:{start}" if start else ""


def process_alive(pid: int, host: str, token: str) -> bool:
    """Whether the process that owns a ``runs`` row may still be running.

    True for another host (it cannot be checked from here) and for rows without an owner (stores written before
    owners were recorded); False when no process has that pid on this host, or the process with that pid has
    another start token (the pid was reused).
    """
    if pid <= 0 or host != socket.gethostname():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        pass  # a process of another user: it exists
    return not token or process_token(pid) in ("", token)


def mark_dead_runs(store: Store) -> list[str]:
    """Mark every ``running`` run whose process is gone as ``interrupted``; one note per marked run."""
    notes = []
    for run_id, pid, host, token in store.running_runs():
        if not process_alive(pid, host, token):
            store.mark_interrupted(run_id)
            notes.append(f"run {run_id} (pid {pid}) was marked running but its process is gone: now 'interrupted'")
    return notes


# ===================================================================================== the command
def _plan(
    args: argparse.Namespace, suite: suites.Suite | None = None
) -> tuple[str, list[ComparisonPlan], list[str], dict[str, str]]:
    """The suite's name, its comparisons, the notes and the back-end versions (nothing is written).

    ``suite``: run this suite instead of the registered ``args.suite`` (a study's wrapper that narrows its own
    suite, e.g. ``python -m hccbench.promise --variants``).
    """
    suite = suite if suite is not None else suites.get_suite(args.suite or "default")
    notes: list[str] = []
    plans = suites.expand(suite, suites.Filters.from_args(args), notes)
    _check_controllers(plans)
    return suite.name, plans, notes, _versions(plans)


def dry_run(args: argparse.Namespace) -> list[str]:
    """``hccbench run --dry-run``: the lines listing the cells a run would compute and those already done.

    Nothing runs and nothing is created or written: the store is opened read-only (:meth:`Store.open_readonly`),
    a missing output directory or store stays missing, and the SDP cache is only looked at.
    """
    out = Path(args.out)
    _check_not_file(out)
    name, plans, notes, versions = _plan(args)
    store = Store.open_readonly(out)
    try:
        done = set() if store is None or args.rerun else store.done_keys()
    finally:
        if store is not None:
            store.close()
    hasher = CodeHasher()
    lines: list[str] = []
    todo = n_done = 0
    preps: dict[str, bool] = {}
    for p in plans:
        k = comparison_keys(p, versions, hasher)
        seeds = f"seeds={','.join(map(str, p.pool))}" if p.pool else f"seed={p.seed}"
        lines.append(f"{p.stack.name} N={p.stack.horizon} {seeds} S={p.samples}")
        for c in p.cells:
            is_done = k.cells[c.label] in done
            n_done += is_done
            todo += not is_done
            lines.append(f"  {'done' if is_done else 'to run':<6}  {c.label}")
            if c.uses_sdp and not is_done:
                key = k.prepares[c.label]
                preps[key] = not args.rerun and (out / "cache" / f"prepare-{key}.pkl").is_file()
    where = f"store {out / 'results.sqlite'}" if store is not None else f"no store at {out} yet"
    head = [f"note: {n}" for n in notes]
    head.append(
        f"dry run of suite '{name}': {len(plans)} comparisons, {todo + n_done} cells: {todo} to run, {n_done} done"
        f" ({where}); {len(preps)} SDP preparations to solve ({sum(preps.values())} of them cached); nothing runs"
    )
    return head + lines


def run_command(args: argparse.Namespace, suite: suites.Suite | None = None) -> int:
    """``hccbench run``: expand the suite, skip done cells, run the rest, write the store and the report.

    ``suite``: run this suite instead of the registered ``args.suite`` (see :func:`_plan`).

    Returns:
        The exit code: 0 when every cell of the run is ok (or with ``--allow-failures``), 3 when some failed,
        1 if the report could not be written.

    Raises:
        UsageError: Unknown suite, empty cross product, unwritable output directory, unusable solver, an
            unreachable Dask scheduler.
        KeyboardInterrupt: Ctrl-C (after stopping the workers; completed cells are kept).
    """
    from hccbench.report import environment

    out = Path(args.out)
    suite_name, plans, notes, versions = _plan(args, suite)
    mode = _progress_mode(args)
    jobs = int(args.jobs or _cores())
    time_limit = float(args.time_limit or DEFAULT_TIME_LIMIT)
    # a given scheduler is reached first: unreachable, it is bad input and nothing is created or written
    executor = WorkerPool(args.executor, jobs, args.scheduler) if args.scheduler else None
    try:
        _check_out_dir(out)
        store = Store(out)
    except BaseException:
        if executor is not None:
            executor.stop()
        raise
    try:
        notes += mark_dead_runs(store)
        done = set() if args.rerun else store.done_keys()
        comps, skipped = plan_comparisons(plans, done, versions, CodeHasher())
        record = args.record if args.record is not None else len(plans) <= RECORD_THRESHOLD
        if record:
            have = importlib.util.find_spec("hccbench.recording") is not None
            if not have:
                if args.record:
                    notes.append("recordings skipped: hccbench.recording is not available")
                record = False
        if record:
            _assign_recordings(comps, out.resolve())
        settings = {
            "suite": suite_name,
            "time_limit": time_limit,
            "sdp_time_limit": args.sdp_time_limit,
            "accuracy": args.accuracy,
            "executor": args.executor,
            "scheduler": args.scheduler,
            "jobs": jobs,
            "record": bool(record),
            "rerun": bool(args.rerun),
            "set": list(getattr(args, "set", None) or []),
            "plan": suites.describe(plans),
        }
        if comps and executor is None:
            executor = WorkerPool(args.executor, jobs, args.scheduler)
        run_id = store.begin_run(
            sys.argv, settings, environment(sorted(versions)), (os.getpid(), socket.gethostname(), _own_token())
        )
        total = sum(len(c.needed) for c in comps)
        progress = _Progress(mode, total, skipped, out)
        for n in notes:
            progress.log(n)
        sweep = Sweep(
            store,
            comps,
            versions,
            out,
            time_limit=time_limit,
            rerun=args.rerun,
            run_id=run_id,
            progress=progress,
        )
        status = "error"
        old_term = signal.getsignal(signal.SIGTERM)
        try:
            signal.signal(signal.SIGTERM, _raise_interrupt)
            if executor is not None and comps:
                sweep.run(executor)
            status = "completed"
        except KeyboardInterrupt:
            status = "interrupted"
            raise
        finally:
            progress.stop()
            if executor is not None:
                executor.stop()
                executor = None
            signal.signal(signal.SIGTERM, old_term)
            store.end_run(run_id, status)
        wall = time.monotonic() - progress.t0
        if mode != "quiet":
            print(
                f"hccbench: {sweep.written_ok} cells ok, {sweep.written_failed} failed, {skipped} already done"
                f" in {wall:.1f} s; store {store.path}",
                file=sys.stderr,
            )
    finally:
        if executor is not None:
            executor.stop()
        store.close()
    code = _failed_cells_code(sweep.written_failed, bool(getattr(args, "allow_failures", False)))
    if not getattr(args, "report", True):
        return code
    try:
        from hccbench.report import write_report

        path = write_report(out)
    except Exception as exc:  # noqa: BLE001 - the results are safe in the store; say why the report is missing
        print(f"hccbench: error: report not written: {type(exc).__name__}: {exc}", file=sys.stderr)
        return EXIT_ERROR
    if mode != "quiet":
        print(f"hccbench: report {path}", file=sys.stderr)
    return code


def _failed_cells_code(failed: int, allowed: bool) -> int:
    """Exit code for a finished run with ``failed`` failed cells (the count is printed when it is not 0)."""
    if not failed or allowed:
        return EXIT_OK
    print(
        f"hccbench: error: {failed} cell{'s' if failed != 1 else ''} failed (statuses and reasons in the store and"
        f" the report; --allow-failures exits 0)",
        file=sys.stderr,
    )
    return EXIT_FAILED_CELLS


def _own_token() -> str:
    return process_token(os.getpid())


def _cores() -> int:
    """Cores this process may use (affinity mask where available)."""
    if hasattr(os, "sched_getaffinity"):
        return max(1, len(os.sched_getaffinity(0)))
    return max(1, os.cpu_count() or 1)


def _raise_interrupt(*_: Any) -> None:
    raise KeyboardInterrupt
