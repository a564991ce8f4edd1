"""Issue 13 item 4: the real-time figures of ``hcc-fast`` (cold solve, warm receding-horizon re-solve, ratio to
cvxpy+Clarabel on the same per-stage problem, JIT compile time), run by ``python -m hccbench.bench``.

* cold: the controller's whole ``prepare`` (linearisation along the reference, every level's dual solve, gain
  recovery, exact checks) on a prebuilt scenario, after one warm-up call (the compiled sweep loaded);
* re-solve: the receding-horizon loop's solve at steps ``k = 1..K``: the problem of the rest of the reference
  from the state ``X_ref[k]`` (built beforehand, its build time reported beside), every level warm-started from
  the previous step's multipliers shifted by one stage (:func:`hccbench.hcc.perstage.dual.shift_multipliers`);
  each solve's CPU time is one sample of the p50/p99 (``RESOLVE_PASSES`` passes over the steps);
* ratio: ``hcc-sf`` through ``cvxpy:CLARABEL`` on the same scenario (the same per-stage problem, docs/method.md
  §11) in the same run;
* JIT: the numba kernel's compile time in a fresh process with an empty cache, and its load time from the cache.

Times are CPU seconds (``time.process_time``), as every benchmark of ``hccbench.bench``.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time

import numpy as np
import pytest
from bench_sdp import split, versions

from hccbench import provenance, registry
from hccbench.conic import make_solver
from hccbench.hcc import build, sweep
from hccbench.hcc.perstage.dual import shift_multipliers
from hccbench.hcc.perstage.stack import dual_levels, solve_stack

COLD = {"dipc_paper": 10, "panda_reach": 10, "ur5_reach": 5, "z1_reach": 5, "talos_upper_reach": 1}
RESOLVE = {"dipc_paper": 20, "panda_reach": 20}  # steps k = 1..K of the receding horizon
RESOLVE_PASSES = 3


def _profile(fn) -> str:
    """cProfile (CPU-time timer: the machine is shared) top entries by own time of one call."""
    import cProfile
    import io
    import pstats

    pr = cProfile.Profile(time.process_time)
    pr.enable()
    fn()
    pr.disable()
    out = io.StringIO()
    pstats.Stats(pr, stream=out).sort_stats("tottime").print_stats(12)
    lines = [ln for ln in out.getvalue().splitlines() if ln.strip()]
    start = next((i for i, ln in enumerate(lines) if ln.lstrip().startswith("ncalls")), 0)
    return provenance.portable_text("\n".join(lines[start : start + 13]))


@pytest.mark.parametrize("case", list(COLD))
def test_rt_cold(benchmark, get_scenario, case):
    sc = get_scenario(case)
    ctrl = registry.load("controllers", "hcc-fast")()
    ctrl.prepare(sc)  # warm-up: compiled sweep loaded, caches filled
    benchmark.group = "rt cold solve"
    res = benchmark.pedantic(lambda: ctrl.prepare(sc), rounds=COLD[case], iterations=1)
    parts = split("hcc-fast", res.info)
    t = time.process_time()
    build.problem(sc)
    model = time.process_time() - t
    benchmark.extra_info.update(
        case=case,
        rt="cold",
        status=res.status,
        horizon=sc.N,
        levels=len(sc.stack.tasks),
        model_time=model,
        cost=parts["cost"] if res.status == "ok" else None,
        evaluations=[t["evaluations"] for t in parts["tasks"]],
        dual_gap=[t["dual_gap"] for t in parts["tasks"]],
        sweep="numba" if sweep.available() else "numpy",
        versions=versions(),
    )
    benchmark.extra_info["profile"] = _profile(lambda: ctrl.prepare(sc))
    assert res.status == "ok", res.message


@pytest.mark.parametrize("case", list(RESOLVE))
def test_rt_resolve(benchmark, get_scenario, case):
    sc = get_scenario(case)
    K = RESOLVE[case]
    problems, builds = [], []
    for k in range(K + 1):
        t = time.process_time()
        problems.append(build.problem(sc, X=sc.X_ref[k:], U=sc.U_ref[k:], x0=sc.X_ref[k]))
        builds.append(time.process_time() - t)
    first = solve_stack(problems[0], dual_levels())
    assert first.status == "ok", first.message
    samples: list[float] = []
    evals: list[int] = []
    statuses: set[str] = set()

    def loop() -> None:
        prev = first
        for k in range(1, K + 1):
            warm = [shift_multipliers(r.multipliers, 1) for r in prev.tasks]
            t = time.process_time()
            res = solve_stack(problems[k], dual_levels(warm=warm))
            samples.append(time.process_time() - t)
            statuses.add(res.status)
            evals.append(sum(r.info.get("dual", {}).get("evaluations", 0) for r in res.tasks))
            prev = res if res.status == "ok" else prev

    benchmark.group = "rt warm re-solve"
    benchmark.pedantic(loop, rounds=RESOLVE_PASSES, iterations=1)
    cold = []
    for k in (1, K // 2, K):
        t = time.process_time()
        solve_stack(problems[k], dual_levels())
        cold.append(time.process_time() - t)
    benchmark.extra_info.update(
        case=case,
        rt="resolve",
        steps=K,
        samples=len(samples),
        p50=float(np.percentile(samples, 50)),
        p99=float(np.percentile(samples, 99)),
        max=float(max(samples)),
        cold_same_steps_median=float(np.median(cold)),
        build_median=float(np.median(builds[1:])),
        evaluations_median=float(np.median(evals)),
        status="ok" if statuses == {"ok"} else ",".join(sorted(statuses)),
        versions=versions(),
    )
    assert statuses == {"ok"}, statuses


@pytest.mark.parametrize("case", ["dipc_paper", "panda_reach"])
def test_rt_cvxpy_clarabel(benchmark, get_scenario, case):
    """hcc-sf on cvxpy:CLARABEL: the same per-stage problem as hcc-fast, the ratio's denominator."""
    sc = get_scenario(case)
    ctrl = registry.load("controllers", "hcc-sf")()
    solver = make_solver("cvxpy:CLARABEL")
    benchmark.group = "rt cvxpy+Clarabel"
    res = benchmark.pedantic(lambda: ctrl.prepare(sc, solver), rounds=1, iterations=1)
    parts = split("hcc-sf", res.info)
    benchmark.extra_info.update(
        case=case,
        rt="cvxpy",
        status=res.status,
        cost=parts["cost"] if res.status == "ok" else None,
        versions=versions(),
    )


_JIT = r"""
import json, time
t = time.perf_counter()
from hccbench.hcc import sweep
imp = time.perf_counter() - t
print(json.dumps({"import": imp, "warm_up": sweep.warm_up(), "numba": sweep.available()}))
"""


def test_rt_jit_compile(benchmark):
    """numba's compile time (fresh cache) and its load time (cache filled), each in a fresh process."""
    out: dict = {}

    def run() -> None:
        with tempfile.TemporaryDirectory() as d:
            env = dict(os.environ, NUMBA_CACHE_DIR=d)
            for key in ("compile", "cached"):
                p = subprocess.run([sys.executable, "-c", _JIT], capture_output=True, text=True, check=True, env=env)
                out[key] = json.loads(p.stdout.strip().splitlines()[-1])

    benchmark.group = "rt jit"
    benchmark.pedantic(run, rounds=1, iterations=1)
    benchmark.extra_info.update(
        rt="jit",
        compile_s=out["compile"]["warm_up"],
        cached_load_s=out["cached"]["warm_up"],
        numba=out["compile"]["numba"],
        versions=versions(),
    )


MPC_SAMPLES = 50


@pytest.mark.parametrize("case", ["dipc_paper", "panda_reach"])
def test_rt_mpc_throughput(benchmark, get_scenario, case):
    """Monte-Carlo throughput with receding-horizon execution: ``hcc-mpc`` (defaults: its re-solve schedule, warm
    starts) rolled out over a batch of runs on the simulation plant, re-solves included; steps/s = runs x N / CPU s.
    """
    from hccbench.controllers.hcc_mpc import HCCMPC, RecedingPolicy
    from hccbench.sim import rollout

    sc = get_scenario(case)
    pol = HCCMPC().prepare(sc)
    policy = pol.policy
    assert isinstance(policy, RecedingPolicy), pol.message
    bank = sc.bank(0, MPC_SAMPLES)
    X0 = sc.initial_states(bank)
    benchmark.group = "rt receding-horizon Monte-Carlo"
    benchmark.pedantic(rollout, args=(sc.sim_plant, policy, X0, bank, sc.N), rounds=2, iterations=1)
    resolves = policy.log.get("resolves", [])
    benchmark.extra_info.update(
        case=case,
        rt="mpc_mc",
        samples=MPC_SAMPLES,
        steps=MPC_SAMPLES * sc.N,
        resolves=len(resolves),
        status="ok" if all(r.get("status") == "ok" for r in resolves) else "resolve failed",
        versions=versions(),
    )
