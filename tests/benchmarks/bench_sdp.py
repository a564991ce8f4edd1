"""HCC preparation time (model build + SDP assembly + solve) per formulation, back-end, stack and horizon.

Run with ``python -m hccbench.bench`` (never collected by the normal test run), whose timer is the CPU time of
the benchmark process (``time.process_time``: the machine is shared, and wall-clock medians moved by 2-3x
between runs with the other developers' load; the wall-clock median is kept as ``wall_median``, and the
per-task split in ``Policy.info`` is wall-clock). Every timed call is the
controller's whole ``prepare`` (linearisation, assembly, solve, gain recovery, exact checks) on a scenario
built beforehand (the scenario's noise-free OSC reference rollout is shared by every controller and not
counted). ``extra_info`` separates the model build (linearisation, lifting), the set-up (assembly and the
back-end's own set-up, i.e. everything that is not the solve) and the solve, from the controller's
``Policy.info`` of the last round.

Formulations: ``hcc`` (history feedback, docs/method.md 3, its own noise hierarchy), ``hcc-sf`` (docs/method.md 11 as
an SDP, state hierarchy) and ``hcc-fast`` (the same docs/method.md 11 problem by the Riccati dual method, the
default elsewhere than the paper suite). Cases that would take more than a few minutes or are known to fail
are skipped with the measured reason (:data:`SKIPPED`), which the summary lists.
"""

from __future__ import annotations

import cProfile
import io
import json
import os
import platform
import pstats
import statistics
import subprocess
import sys
import time
from importlib import metadata

import pytest

from hccbench import provenance, registry
from hccbench.conic import make_solver
from hccbench.hcc import build
from hccbench.hcc.history.lifting import build_model
from hccbench.hcc.report import SolveReport

DEFAULT_FORMULATION = "hcc-fast"  # hccbench.suites: the fastest at equal cost (this benchmark's measurement)
BACKENDS = ("clarabel", "scs", "cvxpy:CLARABEL", "cvxpy:SCS")
ARMS = ("panda_reach", "ur5_reach", "z1_reach")
TARGETS = {  # issue 8: seconds, build + solve
    ("dipc_paper", 30, "default"): 0.5,
    ("dipc_paper", 30, "hcc"): 10.0,
    ("panda_reach", 30, "default"): 3.0,
}

# (formulation, backend, case, horizon) -> reason; measured on this machine (2 shared cores) before the run.
SKIPPED: dict[tuple[str, str, str, int], str] = {
    ("hcc-sf", "scs", "dipc_paper", 30): "unusable: measured 99 s and status iteration_limit (task 'ee': the "
    "recovered gains violate a constraint); SCS's first-order accuracy is not enough for (S-14)/(S-15) here",
    ("hcc-sf", "cvxpy:SCS", "dipc_paper", 30): "unusable: measured 114 s and status iteration_limit, as the "
    "direct SCS back-end",
    ("hcc", "any", "dipc_paper", 40): "N = 40, 50, 60: the history SDP grows as O(N²) (minutes per solve); its "
    "slope uses N = 10, 30",
}


def versions() -> dict[str, str]:
    """Versions of what the timings depend on."""
    out = {"python": platform.python_version()}
    for pkg in ("hccbench", "numpy", "scipy", "clarabel", "scs", "cvxpy", "pin"):
        try:
            out[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:  # pragma: no cover
            out[pkg] = "absent"
    out["threads"] = os.environ.get("OPENBLAS_NUM_THREADS", "unset")
    return out


def _model_time(formulation: str, sc) -> float:
    """Seconds of the formulation's model build alone (linearisation; lifting for hcc)."""
    t = time.perf_counter()
    problem = build.problem(sc)
    if formulation == "hcc":
        build_model(problem)
    return time.perf_counter() - t


def split(formulation: str, info: dict) -> dict:
    """Per-task set-up and solve seconds, iterations and statuses from a Policy.info (a solve report)."""
    rep = SolveReport.from_json(info)
    tasks = []
    for lv in rep.levels if rep is not None else []:
        tasks.append(
            {
                "task": lv.name,
                "setup_time": lv.build_time + lv.setup_time,
                "solve_time": lv.solve_time,
                "iterations": lv.iterations,
                "status": lv.solver_status,
                "method": lv.method,
                "cg_rounds": lv.details.get("cg_rounds"),
                "evaluations": (lv.details.get("dual") or {}).get("evaluations"),
                "objective": lv.objective if formulation == "hcc" else lv.checks.get("exact_cost"),
                "dual_gap": lv.certificates.get("dual_gap"),
            }
        )
    return {
        "tasks": tasks,
        "solve_time": sum(t["solve_time"] for t in tasks),
        "sdp_setup_time": sum(t["setup_time"] for t in tasks),
        "cost": [t["objective"] for t in tasks],
    }


def _profile(fn) -> str:
    """cProfile top entries (cumulative and own time) of one call."""
    pr = cProfile.Profile()
    pr.enable()
    fn()
    pr.disable()
    out = io.StringIO()
    st = pstats.Stats(pr, stream=out)
    st.sort_stats("tottime").print_stats(12)
    text = out.getvalue()
    lines = [ln for ln in text.splitlines() if ln.strip()]
    start = next((i for i, ln in enumerate(lines) if ln.lstrip().startswith("ncalls")), 0)
    return provenance.portable_text("\n".join(lines[start : start + 13]))


def _run(benchmark, scenario, formulation, backend, case, horizon, rounds, role, warmup=0, settings=None, native=None):
    key = (formulation, backend, case, horizon)
    if key in SKIPPED and not settings:
        pytest.skip(SKIPPED[key])
    sc = scenario(case, horizon)
    ctrl = registry.load("controllers", formulation)(**(settings or {}))
    solver = make_solver(backend, **(native or {})) if backend != "riccati-dual" else None
    benchmark.group = f"prepare {case}"
    walls: list[float] = []

    def call():
        t = time.perf_counter()
        out = ctrl.prepare(sc, solver)
        walls.append(time.perf_counter() - t)
        return out

    res = benchmark.pedantic(call, rounds=rounds, iterations=1, warmup_rounds=warmup)
    parts = split(formulation, res.info)
    if res.status != "ok":  # a failed or unchecked solve has no cost: null with its status, never a number
        parts["cost"] = None
        for t in parts["tasks"]:
            t["objective"] = None
    total = benchmark.stats.stats.median  # the runner's timer: CPU seconds of this process (hccbench.bench)
    wall = float(statistics.median(walls[warmup:] or walls))
    benchmark.extra_info.update(
        case=case,
        robot=sc.robot.name,
        formulation=formulation,
        backend=backend,
        horizon=horizon,
        levels=len(sc.stack.tasks),
        chance="on",
        hierarchy=res.info.get("hierarchy"),
        role=role,
        settings={**(settings or {}), **({"native": native} if native else {})},
        status=res.status,
        message=res.message[:200],
        model_time=_model_time(formulation, sc),
        wall_median=wall,
        solve_time=parts["solve_time"],
        setup_time=max(wall - parts["solve_time"], 0.0),
        cost=parts["cost"],
        per_task=parts["tasks"],
        versions=versions(),
    )
    if formulation == "hcc":
        benchmark.extra_info["chance_start_time"] = (res.info.get("chance_start") or {}).get("time", 0.0)
        benchmark.extra_info["cg_rounds"] = [t.get("cg_rounds") for t in parts["tasks"]]
    limit = TARGETS.get((case, horizon, role)) or (
        TARGETS.get((case, horizon, formulation)) if backend == "clarabel" and not settings else None
    )
    # a missed time target carries its profile; so does the largest horizon of the default's series (for the
    # slope target: a fraction of a second)
    if (limit is not None and total > limit) or (role == "default" and horizon >= 30):
        benchmark.extra_info["profile"] = _profile(lambda: ctrl.prepare(sc, solver))
    # every recorded status of a prepare (hcc-sf reports "suboptimal" when its certified gap exceeds max_gap)
    assert res.status in ("ok", "inaccurate", "numerical_error", "infeasible", "suboptimal"), res.status
    return res


# ---------------------------------------------------------------------------------------------- DIPC paper
@pytest.mark.parametrize("backend", BACKENDS)
def test_dipc_paper_hcc(benchmark, get_scenario, backend):
    """History feedback, N = 30, both tasks, chance on (its own noise hierarchy); one round (tens of s)."""
    _run(benchmark, get_scenario, "hcc", backend, "dipc_paper", 30, rounds=1, role="reference")


@pytest.mark.parametrize("backend", BACKENDS)
def test_dipc_paper_hcc_sf(benchmark, get_scenario, backend):
    _run(benchmark, get_scenario, "hcc-sf", backend, "dipc_paper", 30, rounds=3, role="alternative")


def test_dipc_paper_hcc_fast(benchmark, get_scenario):
    _run(benchmark, get_scenario, "hcc-fast", "riccati-dual", "dipc_paper", 30, rounds=15, role="default", warmup=1)


DEFAULT_PAIRS = [("hcc", "clarabel"), ("hcc-sf", "clarabel"), ("hcc-fast", "riccati-dual")]


@pytest.mark.parametrize("horizon", [10, 40, 50, 60])
@pytest.mark.parametrize("formulation,backend", DEFAULT_PAIRS)
def test_dipc_paper_horizons(benchmark, get_scenario, formulation, backend, horizon):
    """Other horizons of the paper scenario for the log-log slopes (N = 30 is above). The scenario's reference
    changes with N (the goals are reached over T = N dt): at N = 15, 20 and 25 its bounds are infeasible
    (both methods agree), so the series uses N = 10, 30, 40, 50, 60."""
    if formulation == "hcc" and horizon >= 40:
        pytest.skip("hcc at N = 40: the history SDP grows as O(N²) (minutes per solve); its slope uses N = 10, 30")
    role = "default" if formulation == DEFAULT_FORMULATION else "alternative"
    rounds = {"hcc": 1, "hcc-sf": 3, "hcc-fast": 10}[formulation]
    _run(benchmark, get_scenario, formulation, backend, "dipc_paper", horizon, rounds=rounds, role=role)


@pytest.mark.parametrize(
    "backend,settings",
    [
        ("clarabel", {"chance_start": "none"}),
        ("clarabel", {"native": {"equilibrate_enable": True}}),
        ("scs", {"chance_start": "none", "warm_start": False}),
        ("scs", {"chance_start": "none", "warm_start": True}),
    ],
    ids=["clarabel-no-prediction", "clarabel-equilibration-on", "scs-no-prediction-no-warm", "scs-no-prediction-warm"],
)
def test_dipc_paper_hcc_speedups(benchmark, get_scenario, backend, settings):
    """The history formulation's speed-ups one at a time, against the default (predicted chance stages;
    Clarabel's first attempt on task 2 without equilibration; SCS warm start between constraint-generation
    rounds): the same N = 30 solve without each."""
    settings = dict(settings)
    native = settings.pop("native", None)
    _run(
        benchmark,
        get_scenario,
        "hcc",
        backend,
        "dipc_paper",
        30,
        rounds=1,
        role="variant",
        settings=settings,
        native=native,
    )


# ---------------------------------------------------------------------------------------------- arms
@pytest.mark.parametrize("horizon", [10, 15, 20, 25, 30])
@pytest.mark.parametrize("case", ARMS)
def test_arm_hcc_fast(benchmark, get_scenario, case, horizon):
    _run(benchmark, get_scenario, "hcc-fast", "riccati-dual", case, horizon, rounds=10, role="default", warmup=1)


@pytest.mark.parametrize("horizon", [10, 20, 30])
@pytest.mark.parametrize("case", ARMS)
def test_arm_hcc_sf(benchmark, get_scenario, case, horizon):
    """The SDP path with its default back-end; one round (up to about a minute at N = 30)."""
    _run(benchmark, get_scenario, "hcc-sf", "clarabel", case, horizon, rounds=1, role="alternative")


@pytest.mark.parametrize("case", ARMS)
def test_arm_hcc(benchmark, get_scenario, case):
    """History feedback on the arms only at N = 10 (its variables grow as N²)."""
    _run(benchmark, get_scenario, "hcc", "clarabel", case, 10, rounds=1, role="reference")


# ---------------------------------------------------------------------------------------------- memory
_MEM_SCRIPT = r"""
import json, sys, time
from hccbench import provenance, registry
from hccbench.conic import make_solver
from hccbench.scenario import build_scenario
from hccbench.taskfile import resolve_task
case, horizon, ctrl, backend = sys.argv[1], int(sys.argv[2]), sys.argv[3], sys.argv[4]
sc = build_scenario(resolve_task(case).with_overrides(horizon=horizon))
def hwm_kib():
    # VmHWM belongs to this process's address space, which exec made new; ru_maxrss is not reset by exec on
    # Linux and reported the (8 GiB) pytest parent's peak in the run of 829562a
    with open("/proc/self/status") as f:
        return next(int(line.split()[1]) for line in f if line.startswith("VmHWM:"))
before = hwm_kib()
t = time.perf_counter()
pol = registry.load("controllers", ctrl)().prepare(sc, make_solver(backend))
print(json.dumps({"status": pol.status, "wall": time.perf_counter() - t, "rss_before_kib": before,
                  "peak_kib": hwm_kib()}))
"""


@pytest.mark.parametrize(
    "formulation,backend,case,horizon",
    [("hcc-sf", "clarabel", "panda_reach", 30), ("hcc", "clarabel", "dipc_paper", 30)],
)
def test_peak_memory(benchmark, get_scenario, formulation, backend, case, horizon):
    """Peak resident memory of the largest cases (SDP size: hcc-sf Panda N = 30 has the most non-zeros, hcc
    on the DIPC at N = 30 the largest cones), in a fresh subprocess (its ``VmHWM``; ``ru_maxrss`` survives exec)."""
    out: dict = {}

    def run() -> None:
        p = subprocess.run(
            [sys.executable, "-c", _MEM_SCRIPT, case, str(horizon), formulation, backend],
            capture_output=True,
            text=True,
            check=True,
            env=dict(os.environ),
        )
        out.update(json.loads(p.stdout.strip().splitlines()[-1]))

    benchmark.group = "peak memory"
    benchmark.pedantic(run, rounds=1, iterations=1)
    benchmark.extra_info.update(
        case=case,
        formulation=formulation,
        backend=backend,
        horizon=horizon,
        memory_case=True,
        status=out["status"],
        peak_rss_mib=out["peak_kib"] / 1024.0,
        import_rss_mib=out["rss_before_kib"] / 1024.0,
        versions=versions(),
    )
