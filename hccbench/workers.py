"""Workers of the sweep harness: job types, the isolated worker child, the babysitter and the executors.

The executor (a local ``ProcessPoolExecutor`` with the spawn context, or a Dask cluster through
``Client.get_executor()``/``Client.submit``) runs :func:`guarded` in its worker processes. :func:`guarded` hands
the pickled job, as opaque bytes, to a persistent child interpreter (``python -c "from hccbench.workers import
child_main; child_main()"``) over a pipe and waits for the reply with the time limit:

- a job over the limit: the child is killed (SIGKILL), the reply is ``JobFailure("timeout", ...)``;
- a child that dies (segfault, ``kill -9``, the OOM killer): ``JobFailure("crashed", "... killed by SIGSEGV")``,
  and a fresh child serves the next job;
- an exception in the child, ``MemoryError`` included: ``JobFailure("error", ...)`` (the child survives).

Children get ``OMP_NUM_THREADS = OPENBLAS_NUM_THREADS = MKL_NUM_THREADS = 1`` (and friends) in their
environment before they import numpy, ignore Ctrl-C (the client stops them), send stray output (solver
prints, C or Python) to ``DIR/logs/worker-*.log`` instead of the protocol pipe, and exit when their parent
disappears. The babysitter never unpickles a job, so it never imports numpy or the robots. Every job runs the
same code in the same kind of child whichever executor ran it: results are bitwise identical across
executors.
"""

from __future__ import annotations

import os
import pickle
import select
import signal
import struct
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from hccbench.errors import UsageError

if TYPE_CHECKING:
    from hccbench.evaluate import CellOutcome, RunRequest
    from hccbench.taskfile import TaskStack

STARTUP_TIMEOUT = 300.0  # s for a fresh worker child to import hccbench and report ready
CONNECT_TIMEOUT = 5.0  # s to reach a Dask scheduler given by --scheduler (distributed's default is 30 s)
WORKERS_TIMEOUT = 120.0  # s for the first Dask worker to join
BLAS_ENV = {
    "OMP_NUM_THREADS": "1",
    "OPENBLAS_NUM_THREADS": "1",
    "MKL_NUM_THREADS": "1",
    "BLIS_NUM_THREADS": "1",
    "VECLIB_MAXIMUM_THREADS": "1",
    "NUMEXPR_NUM_THREADS": "1",
    "RAYON_NUM_THREADS": "1",
    "MPLBACKEND": "Agg",
}
_HEADER = struct.Struct("<Q")


# ===================================================================================== jobs and replies
@dataclass
class PrepareJob:
    """Solve the SDPs of one (stack, SDP controller, back-end, settings) once."""

    key: str
    stack: TaskStack
    controller: str
    solver: str
    settings: dict[str, Any]
    label: str


@dataclass
class CompareJob:
    """Run one comparison (see :func:`hccbench.evaluate.evaluate`)."""

    key: str
    stack: TaskStack
    seed: int
    samples: int
    requests: list[RunRequest]
    record_path: str | None = None
    pool: tuple[int, ...] = ()  # seeds whose banks are concatenated (empty: the bank of ``seed``)
    linear_model: bool = False  # also evaluate every policy on its linear model


@dataclass
class PrepareReply:
    """A prepared policy (pickled) or why there is none."""

    status: str
    message: str = ""
    policy: bytes | None = None
    info: dict[str, Any] = field(default_factory=dict)
    prepare_time: float = 0.0
    picklable: bool = True


@dataclass
class CompareReply:
    """The compact outcome of a comparison."""

    outcomes: dict[str, CellOutcome]
    started_at: float
    finished_at: float
    wall_time: float
    recording_path: str = ""
    recording_error: str = ""
    worker: dict[str, Any] = field(default_factory=dict)


@dataclass
class JobFailure:
    """A job that did not return: ``timeout``, ``crashed`` or ``error`` (exception in the child)."""

    status: str
    message: str
    started_at: float = 0.0
    finished_at: float = 0.0


# ===================================================================================== the worker child
def _send(fh: Any, obj: Any) -> None:
    data = pickle.dumps(obj, protocol=pickle.HIGHEST_PROTOCOL)
    fh.write(_HEADER.pack(len(data)) + data)
    fh.flush()


def _recv(fh: Any) -> Any:
    head = fh.read(_HEADER.size)
    if len(head) < _HEADER.size:
        return None
    (n,) = _HEADER.unpack(head)
    data = fh.read(n)
    if len(data) < n:
        return None
    return pickle.loads(data)


def _watch_parent(on_orphan: Callable[[], None], interval: float = 0.5) -> None:
    """Call ``on_orphan`` (from a daemon thread) as soon as this process's parent has gone."""
    ppid = os.getppid()

    def loop() -> None:
        while True:
            time.sleep(interval)
            if os.getppid() != ppid:
                on_orphan()
                os._exit(1)

    threading.Thread(target=loop, name="hccbench-parent-watch", daemon=True).start()


def _worker_info() -> dict[str, Any]:
    info: dict[str, Any] = {"pid": os.getpid(), "blas_env": {k: os.environ.get(k, "") for k in BLAS_ENV}}
    try:
        from threadpoolctl import threadpool_info

        info["threadpools"] = [
            {k: d.get(k) for k in ("internal_api", "num_threads", "version")} for d in threadpool_info()
        ]
    except ImportError:
        pass
    return info


def _execute(job: Any) -> Any:
    """Run one job in the child (exceptions become :class:`JobFailure`)."""
    import traceback

    from hccbench.evaluate import evaluate, prepare, summarize
    from hccbench.scenario import build_scenario

    t0, w0 = time.time(), time.perf_counter()
    try:
        if isinstance(job, PrepareJob):
            sc = build_scenario(job.stack)
            pol, dt = prepare(sc, job.controller, job.solver, job.settings)
            reply = PrepareReply(pol.status, pol.message, None, dict(pol.info), dt)
            if pol.status == "ok" and pol.policy is not None:
                try:
                    reply.policy = pickle.dumps(pol, protocol=pickle.HIGHEST_PROTOCOL)
                except Exception as exc:  # noqa: BLE001 - unpicklable policies are prepared per comparison
                    reply.picklable = False
                    reply.message = f"policy not picklable ({type(exc).__name__}); prepared per comparison"
            elif pol.status == "ok":
                reply.status, reply.message = "error", pol.message or "prepare returned no policy"
            return reply
        if isinstance(job, CompareJob):
            comp = evaluate(
                job.stack,
                job.seed,
                job.samples,
                job.requests,
                record_path=job.record_path,
                pool=job.pool,
                linear_model=job.linear_model,
            )
            return CompareReply(
                summarize(comp),
                t0,
                time.time(),
                time.perf_counter() - w0,
                comp.recording_path,
                comp.recording_error,
                _worker_info(),
            )
        return JobFailure("error", f"unknown job type {type(job).__name__}", t0, time.time())
    except BaseException as exc:  # noqa: BLE001 - MemoryError and friends fail the job, not the worker
        traceback.print_exc(file=sys.stderr)
        msg = f"{type(exc).__name__}: {exc}".splitlines()[0][:500]
        return JobFailure("error", msg, t0, time.time())


def _warm_up() -> None:
    """Import what jobs need before reporting ready, so that no job's time limit pays for imports."""
    import hccbench.evaluate  # noqa: F401
    import hccbench.metrics  # noqa: F401
    from hccbench import registry

    for kind in ("controllers", "solvers"):
        for name in registry.names(kind):
            try:
                registry.load(kind, name)
            except Exception:  # noqa: BLE001, S110 - a broken plugin fails its own cells, with its message
                pass


def child_main() -> None:
    """Entry point of a worker child: read pickled jobs on stdin, write pickled replies on the saved stdout."""
    import faulthandler

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the client handles Ctrl-C and stops us
    faulthandler.enable(file=sys.stderr)
    out = os.fdopen(os.dup(1), "wb")
    os.dup2(2, 1)  # stray prints of solvers (C or Python) go to the log, never into the protocol
    sys.stdout = sys.stderr
    inp = sys.stdin.buffer
    _watch_parent(lambda: None)
    _warm_up()

    _send(out, ("ready", _worker_info()))
    while True:
        job = _recv(inp)
        if job is None:
            return
        _send(out, _execute(job))
        sys.stderr.flush()


# ===================================================================================== the babysitter side
def _signal_name(code: int) -> str:
    try:
        return signal.Signals(-code).name
    except ValueError:
        return f"signal {-code}"


class _Child:
    """One persistent worker child and its pipes (owned by one executor task at a time)."""

    def __init__(self, log_dir: str):
        try:
            Path(log_dir).mkdir(parents=True, exist_ok=True)
        except OSError:  # e.g. a remote Dask worker without the client's file system
            import tempfile

            log_dir = os.path.join(tempfile.gettempdir(), "hccbench-logs")
            Path(log_dir).mkdir(parents=True, exist_ok=True)
        env = dict(os.environ)
        env.update(BLAS_ENV)
        env["PYTHONUNBUFFERED"] = "1"
        self._log_dir = log_dir
        self._log = open(os.path.join(log_dir, f"worker-{os.getpid()}-{time.time_ns()}.log"), "ab")  # noqa: SIM115
        self.proc = subprocess.Popen(
            [sys.executable, "-c", "from hccbench.workers import child_main; child_main()"],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=self._log,
            env=env,
        )
        self.log_path = self._log.name
        self._buf = b""
        reply = self._read(time.monotonic() + STARTUP_TIMEOUT)
        if not (isinstance(reply, tuple) and reply and reply[0] == "ready"):
            self.kill()
            raise RuntimeError(f"worker child did not start: {reply!r} (log {self.log_path})")
        self.info = reply[1]

    def _read(self, deadline: float) -> Any:
        """Read one reply frame before ``deadline`` (monotonic); a :class:`JobFailure` on timeout or death."""
        assert self.proc.stdout is not None
        fd = self.proc.stdout.fileno()
        need: int | None = None
        while True:
            if need is None and len(self._buf) >= _HEADER.size:
                (need,) = _HEADER.unpack(self._buf[: _HEADER.size])
            if need is not None and len(self._buf) >= _HEADER.size + need:
                data = self._buf[_HEADER.size : _HEADER.size + need]
                self._buf = self._buf[_HEADER.size + need :]
                return pickle.loads(data)
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                return None
            ready, _, _ = select.select([fd], [], [], min(remaining, 1.0))
            if ready:
                chunk = os.read(fd, 1 << 20)
                if not chunk:
                    return self._death()
                self._buf += chunk

    def _death(self) -> JobFailure:
        code = self.proc.wait()
        how = f"killed by {_signal_name(code)}" if code < 0 else f"exited with code {code}"
        hint = " (by someone, or by the out-of-memory killer)" if code == -signal.SIGKILL else ""
        return JobFailure("crashed", f"worker process {how}{hint}; log: {self.log_path}")

    def run(self, payload: bytes, time_limit: float) -> Any:
        """Send one pickled job; the reply, or a :class:`JobFailure` (``timeout``/``crashed``)."""
        assert self.proc.stdin is not None
        t0 = time.time()
        try:
            self.proc.stdin.write(_HEADER.pack(len(payload)) + payload)
            self.proc.stdin.flush()
        except (BrokenPipeError, OSError):
            fail = self._death()
            fail.started_at, fail.finished_at = t0, time.time()
            return fail
        reply = self._read(time.monotonic() + time_limit)
        if reply is None:
            self.kill()
            return JobFailure("timeout", f"exceeded the time limit of {time_limit:g} s (killed)", t0, time.time())
        if isinstance(reply, JobFailure) and not reply.started_at:
            reply.started_at, reply.finished_at = t0, time.time()
        return reply

    def alive(self) -> bool:
        """Whether the child is still running."""
        return self.proc.poll() is None

    def kill(self) -> None:
        """Kill the child (SIGKILL) and reap it."""
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait()
        for fh in (self.proc.stdin, self.proc.stdout):
            try:
                if fh is not None:
                    fh.close()
            except OSError:
                pass
        self._log.close()


_IDLE: list[_Child] = []
_ALL: list[_Child] = []
_LOCK = threading.Lock()


def _kill_children() -> None:
    """SIGKILL every child of this process (async-signal-safe enough: no locks, no waiting)."""
    for c in list(_ALL):
        try:
            os.kill(c.proc.pid, signal.SIGKILL)
        except OSError:
            pass


def guarded(payload: bytes, time_limit: float, log_dir: str) -> bytes:
    """Run one pickled job in a persistent worker child with a time limit (executed by the executor).

    Args:
        payload: The pickled :class:`PrepareJob` or :class:`CompareJob` (opaque here: this process never
            imports numpy or the robots).
        time_limit: Seconds; the child is killed when it is exceeded.
        log_dir: Where the children's stderr goes.

    Returns:
        The pickled reply (:class:`PrepareReply`, :class:`CompareReply` or :class:`JobFailure`).
    """
    with _LOCK:
        child = _IDLE.pop() if _IDLE else None
    if child is None or not child.alive():
        if child is not None:
            child.kill()
        try:
            child = _Child(log_dir)
        except Exception as exc:  # noqa: BLE001
            return pickle.dumps(JobFailure("crashed", f"could not start a worker child: {exc}", time.time()))
        with _LOCK:
            _ALL.append(child)
    reply = child.run(payload, time_limit)
    with _LOCK:
        if child.alive():
            _IDLE.append(child)
        elif child in _ALL:
            _ALL.remove(child)
    return pickle.dumps(reply, protocol=pickle.HIGHEST_PROTOCOL)


def _init_babysitter() -> None:
    """Initializer of the local pool's processes: no Ctrl-C, SIGTERM and orphaning kill the children."""
    os.environ.update(BLAS_ENV)
    signal.signal(signal.SIGINT, signal.SIG_IGN)

    def term(*_: Any) -> None:
        _kill_children()
        os._exit(0)

    signal.signal(signal.SIGTERM, term)
    _watch_parent(_kill_children)


# ===================================================================================== executors
class WorkerPool:
    """A concurrent.futures executor (local process pool or Dask) running :func:`guarded`; restartable."""

    def __init__(self, kind: str, jobs: int, scheduler: str | None):
        self.kind, self.jobs, self.scheduler = kind, jobs, scheduler
        self.client: Any = None
        self.cluster: Any = None
        self.pool: Any = None
        self._start()

    def _start(self) -> None:
        if self.kind == "local":
            import multiprocessing as mp
            from concurrent.futures import ProcessPoolExecutor

            self.pool = ProcessPoolExecutor(self.jobs, mp_context=mp.get_context("spawn"), initializer=_init_babysitter)
            self.capacity = self.jobs
            return
        try:
            import logging

            from distributed import Client, LocalCluster
        except ImportError as exc:
            raise UsageError("--executor dask needs distributed (pip install 'hccbench[dask]')") from exc
        if self.scheduler:
            try:
                self.client = Client(self.scheduler, timeout=CONNECT_TIMEOUT)
            except Exception as exc:  # noqa: BLE001 - OSError (timeout, refused), ValueError (bad address), ...
                why = f"{exc}".splitlines()[0] if str(exc) else type(exc).__name__
                raise UsageError(
                    f"cannot reach the Dask scheduler '{self.scheduler}' within {CONNECT_TIMEOUT:g} s: {why}"
                ) from None
        else:
            self.cluster = LocalCluster(
                n_workers=self.jobs,
                processes=True,
                threads_per_worker=1,
                dashboard_address=None,
                silence_logs=logging.ERROR,
            )
            self.client = Client(self.cluster)
        try:
            self.client.wait_for_workers(1, timeout=WORKERS_TIMEOUT)
        except TimeoutError:
            self.stop()
            raise UsageError(f"no Dask worker joined the scheduler within {WORKERS_TIMEOUT:g} s") from None
        self.capacity = max(1, sum(self.client.nthreads().values()))
        self.pool = self.client.get_executor(pure=False)

    def submit(self, payload: bytes, time_limit: float, log_dir: str) -> Any:
        """Submit one guarded job."""
        return self.pool.submit(guarded, payload, time_limit, log_dir)

    def restart(self) -> None:
        """Replace a broken local pool."""
        self.stop()
        self._start()

    def stop(self) -> None:
        """Stop every worker (children die with their babysitters)."""
        if self.kind == "local" and self.pool is not None:
            import multiprocessing as mp

            procs = mp.active_children()
            for p in procs:
                p.terminate()  # the babysitters' SIGTERM handler kills their children
            for p in procs:
                p.join(10.0)
                if p.is_alive():
                    p.kill()
            self.pool.shutdown(wait=True, cancel_futures=True)
            self.pool = None
        elif self.kind == "dask":
            for obj in (self.client, self.cluster):
                if obj is not None:
                    try:
                        obj.close()
                    except Exception:  # noqa: BLE001, S110 - best effort at shutdown
                        pass
            self.client = self.cluster = None
