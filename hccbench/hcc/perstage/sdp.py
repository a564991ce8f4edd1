"""A level of the per-stage formulation solved as an SDP (``hcc-sf``, docs/method.md §11).

:func:`solve_task` assembles the level's SDP (:mod:`hccbench.hcc.perstage.assembly`), solves it on an SDP back-end,
reads the gains back (:mod:`hccbench.hcc.perstage.recovery`), adds the closed-form mean part
(:mod:`hccbench.hcc.perstage.mean`), and accepts the level only after the exact propagation of its recovered gains
meets every bound it imposed (within ``accept_tol``: its own bounds at the margins, the preserved ones as they are,
:func:`~hccbench.hcc.perstage.recovery.check_imposed`) and its exact cost is within ``max_gap`` of the Riccati dual's
lower bound of the level's optimum (:func:`hccbench.hcc.perstage.certify.certify`, docs/method.md §11); a violation
of solver-tolerance size triggers a re-solve at high accuracy, then with the bounds backed off
(:func:`_solve_backed_off`), and judges the result (:func:`_judge`).
"""

from __future__ import annotations

import time
from dataclasses import replace
from typing import Any

import numpy as np

from hccbench import conic
from hccbench.conic import ConicProblem, SDPResult, SDPSolver, solve_and_verify
from hccbench.hcc.bounds import level_bounds
from hccbench.hcc.floors import floor_violation
from hccbench.hcc.model import Problem
from hccbench.hcc.perstage.assembly import TaskSDP, assemble_task, outputs
from hccbench.hcc.perstage.certify import SUBOPTIMAL, certify, level_dual
from hccbench.hcc.perstage.mean import FixedMeans, fixed_means, row_check, solve_mean
from hccbench.hcc.perstage.options import SDPOptions
from hccbench.hcc.perstage.recovery import (
    CovSolution,
    chance_violations,
    check_constraints,
    check_imposed,
    cost_gap,
    evaluate_policy,
    read_solution,
    significant_gap,
    violation,
)
from hccbench.hcc.perstage.results import TaskResult
from hccbench.hcc.perstage.system import TaskSystem

LOOSE = 1e-3  # a non-optimal point with cone residuals within this (x data scale) is judged by the exact checks


def _solve(
    solver: SDPSolver, problem: ConicProblem, accuracy: str, deadline: float | None
) -> tuple[SDPResult, list[dict[str, Any]]]:
    """One solve on the back-end's first-attempt settings and retry ladder (:func:`hccbench.conic.solve_and_verify`).

    A verified optimum is accepted; so is a non-optimal point (``AlmostSolved``, or "optimal" but failing the
    strict independent check) whose cone residuals are within :data:`LOOSE`: the exact propagation of its
    recovered gains then decides (measured on the DIPC: retries cost 2-3x the time and did not improve such
    points). ``deadline`` (a ``time.perf_counter()`` value) bounds the ladder; none starts after it.

    Returns the result and its attempts (JSON-ready).
    """
    left = None if deadline is None else deadline - time.perf_counter()
    if left is not None and left <= 0:
        return SDPResult(conic.TIME_LIMIT, None, backend=solver.spec, message="time limit reached"), []
    res = solve_and_verify(solver, problem, accuracy=accuracy, time_limit=left, accept_tol=LOOSE)
    return res, res.attempts


def _solve_cov(
    problem: Problem,
    i: int,
    sys: TaskSystem,
    solver: SDPSolver,
    opts: SDPOptions,
    backoff: float,
    scale: float | None,
    deadline: float | None = None,
    torque_mean: np.ndarray | None = None,
    torque_kappa: float = 1.0,
    state_mean: np.ndarray | None = None,
) -> tuple[TaskSDP, SDPResult, CovSolution | None, dict[str, Any]]:
    """Assemble and solve the covariance SDP of level ``i`` (with constraint generation if enabled)."""
    ks = problem.constrained(i)
    imposed: dict[int, list[int]] | None = None if not opts.generation else {}
    st: dict[str, Any] = {
        "build_time": 0.0,
        "solver_setup_time": 0.0,
        "solve_time": 0.0,
        "iterations": 0,
        "chance_rounds": [],
        "attempts": [],
    }
    while True:
        tb = time.perf_counter()
        sdp = assemble_task(
            problem, i, sys, opts, chance=imposed, scale=scale, backoff=backoff,
            torque_mean=torque_mean, torque_kappa=torque_kappa, state_mean=state_mean,
        )  # fmt: skip
        scale = sdp.scale
        st["build_time"] += time.perf_counter() - tb
        res, att = _solve(solver, sdp.problem, opts.accuracy, deadline)
        st["attempts"] += att
        st["solve_time"] += res.solve_time
        st["solver_setup_time"] += res.setup_time
        st["iterations"] += res.iterations
        n_ch = sum(len(v) for v in sdp.chance.values())
        st["chance_rounds"].append({"chance_cones": n_ch, "status": res.status})
        if res.x is None:
            return sdp, res, None, st
        sol = read_solution(sdp, res.x, opts.recover_rtol)
        if not opts.generation or not any(lv.chance.on for lv in problem.levels):
            return sdp, res, sol, st
        new = chance_violations(problem, ks, sys.dx_cov(sol.Sigma), sdp.chance)
        if not new:
            return sdp, res, sol, st
        imposed = {k: sorted(set(sdp.chance.get(k, [])) | set(new.get(k, []))) for k in set(sdp.chance) | set(new)}


def solve_task(
    problem: Problem,
    i: int,
    sys: TaskSystem,
    solver: SDPSolver,
    opts: SDPOptions | None = None,
    deadline: float | None = None,
) -> TaskResult:
    """Solve priority level ``i`` by its per-stage SDP (higher-priority policies fixed inside ``sys``).

    After each solve the recovered gains are propagated exactly (:func:`propagate`) and every constraint of
    the task and of the preserved higher tasks is re-checked on the exact covariance. A violation that is a
    solver-tolerance effect (``accept_tol`` < violation ≤ 1e-2, relative) triggers up to ``max_backoff``
    re-solves: first at ``accuracy="high"``, then with every upper bound backed off by ``2·violation``
    (reported in ``tries``, :func:`_solve_backed_off`). Tiny residuals of (S-15) are amplified by the closed loop
    (measured on the DIPC, task 2: 5e-5 relative on a preserved chance bound at default accuracy, 7e-6 at high
    accuracy). The accepted point is judged by :func:`_judge`.

    Never raises for solver failures: the returned status says what happened.
    """
    opts = opts or SDPOptions()
    task = problem.levels[i]
    t0 = time.perf_counter()
    msg = floor_violation(problem, level_bounds(problem, i))
    means = FixedMeans() if msg else fixed_means(problem, i, sys)  # row bounds: the mean part fixes their room
    msg = msg or means.message
    if msg:
        info0 = {"name": task.name, "hierarchy": sys.hierarchy, "time": time.perf_counter() - t0}
        return TaskResult(task.name, conic.INFEASIBLE, msg, sys=sys, info=info0)
    sdp, res, sol, info = _solve_backed_off(problem, i, sys, solver, opts, means, deadline)
    if sol is None:
        info["time"] = time.perf_counter() - t0
        msg = f"task '{task.name}': SDP {res.status} ({res.native_status}) {res.message}".strip()
        return TaskResult(task.name, res.status, msg, sys=sys, info=info)
    return _judge(problem, i, sys, opts, means, sdp, res, sol, info, t0)


def _solve_backed_off(
    problem: Problem,
    i: int,
    sys: TaskSystem,
    solver: SDPSolver,
    opts: SDPOptions,
    means: FixedMeans,
    deadline: float | None,
) -> tuple[TaskSDP, SDPResult, CovSolution | None, dict[str, Any]]:
    """Solve, check the recovered gains' covariance exactly, re-solve at high accuracy / backed off if needed.

    Returns the last SDP, its result and solution (None when the back-end returned no point) and the info dict.
    """
    ks = problem.constrained(i)
    backoff, accuracy = opts.backoff, opts.accuracy
    scale: float | None = None
    totals: dict[str, Any] = {
        "build_time": 0.0,
        "solver_setup_time": 0.0,
        "solve_time": 0.0,
        "iterations": 0,
        "chance_rounds": [],
        "attempts": [],
    }
    tries: list[dict[str, Any]] = []
    zeros = [np.zeros(Bt.shape[1]) for Bt in sys.B]
    while True:
        sdp, res, sol, st = _solve_cov(
            problem, i, sys, solver, replace(opts, accuracy=accuracy), backoff, scale, deadline,
            torque_mean=means.torque, torque_kappa=means.kappa, state_mean=means.state,
        )  # fmt: skip
        scale = sdp.scale
        for key in ("build_time", "solver_setup_time", "solve_time", "iterations"):
            totals[key] += st[key]
        totals["chance_rounds"] += st["chance_rounds"]
        totals["attempts"] += st["attempts"]
        if sol is None:
            tries.append({"accuracy": accuracy, "backoff": backoff, "status": res.status})
            break
        loop0, _, Sig0, _, _ = evaluate_policy(problem, i, sys, sol.K, zeros)
        S0dx = sys.dx_cov(Sig0)
        chk = check_constraints(problem, ks, S0dx, opts.accept_tol)
        imp = check_imposed(problem, i, S0dx, opts.accept_tol)
        rv, _ = row_check(problem, sys, means, loop0.H, Sig0, report=False)
        viol = max(violation(chk), violation(imp), rv)
        tries.append({"accuracy": accuracy, "backoff": backoff, "status": res.status, "violation": viol})
        if viol <= opts.accept_tol or viol > 1e-2 or len(tries) > opts.max_backoff:
            break
        if accuracy != "high":  # first remedy: tighter solver tolerances
            accuracy = "high"
        else:  # then: back every upper bound off by twice the violation
            backoff = backoff + 2.0 * viol
    info: dict[str, Any] = {
        "name": problem.levels[i].name,
        "hierarchy": sys.hierarchy,
        "solver_status": res.status,
        "native_status": res.native_status,
        "backend": res.backend,
        **totals,
        "sizes": sdp.problem.sizes(),
        "objective_scale": scale,
        "tries": tries,
    }
    return sdp, res, sol, info


def _judge(
    problem: Problem,
    i: int,
    sys: TaskSystem,
    opts: SDPOptions,
    means: FixedMeans,
    sdp: TaskSDP,
    res: SDPResult,
    sol: CovSolution,
    info: dict[str, Any],
    t0: float,
) -> TaskResult:
    """The level's result: the recovered gains with the mean part, evaluated exactly and judged.

    ``ok`` when every bound the level imposed holds on the exact closed loop (within ``accept_tol``; the real
    bounds ``Σ^d``, ``c`` in ``constraints_exact``, the imposed ones, own at ``terminal_factor · Σ^d`` and
    ``chance_factor · c``, in ``constraints_imposed``) and the exact cost ``J`` is certified within ``max_gap`` of
    the optimum: ``(J − L)/|J| ≤ max_gap`` with ``L ≤ J*`` the Riccati dual's lower bound (``dual_bound``, ``gap``;
    :func:`hccbench.hcc.perstage.certify.certify`), also for a non-optimal solver status (then noted);
    ``inaccurate`` (or the solver's status) when a bound is broken; ``suboptimal`` when the bounds hold but the
    gap is above ``max_gap``; ``infeasible`` when the terminal mean targets are not reachable.
    """
    N, task = problem.N, problem.levels[i]
    ubar, m_i, mean_cost, mstat = solve_mean(problem, i, sys)
    v_own = [ubar[t] - sol.K[t] @ m_i[t] for t in range(N)]
    loop, m, Sig, cov_cost, exact_mean = evaluate_policy(problem, i, sys, sol.K, v_own)
    chk = check_constraints(problem, problem.constrained(i), sys.dx_cov(Sig), opts.accept_tol)
    imp = check_imposed(problem, i, sys.dx_cov(Sig), opts.accept_tol)  # own bounds at the margins (§3.5)
    t_mu = None if problem.torque is None else np.einsum("tja,ta->tj", loop.H, m[:N]) + loop.v
    rv, row_info = row_check(problem, sys, means, loop.H, Sig, t_mu, sys.dx_mean(m))  # levels 1..i, exact
    viol = max(violation(chk), violation(imp), rv)
    assert res.x is not None
    sdp_obj = float(sdp.problem.objective(res.x)) * sdp.scale
    SG = outputs(problem, sys, i)[N, : task.n_pos]
    info.update(
        {
            "objective": sdp_obj + mean_cost,
            "objective_sdp": sdp_obj,
            "exact_cost": cov_cost + exact_mean,
            "exact_cost_cov": cov_cost,
            "mean_cost": exact_mean,
            "mean_status": mstat,
            "relaxation_gap_max": significant_gap(sol),
            "relaxation_gap_cost": cost_gap(sol, sdp, problem, i),
            "relaxation_gap": sol.relax_gap.tolist(),
            "recursion_slack_max": float(sol.rec_slack.max()),
            "recursion_min_eig": float(sol.rec_min_eig.min()),
            "gain_recovery": {
                "rtol": opts.recover_rtol,
                "truncated_directions": int(sol.truncated[1:].sum()),
                "max_cond": float(sol.cond[1:].max(initial=0.0)),
            },
            "terminal_eig": np.linalg.eigvalsh(task.sigma_d - SG @ Sig[N] @ SG.T).tolist(),
            "terminal_eig_sdp": np.linalg.eigvalsh(task.sigma_d - SG @ sol.Sigma[N] @ SG.T).tolist(),
            "constraints_exact": chk,
            "constraints_imposed": imp,
            "constraints_sdp": check_constraints(problem, [i], sys.dx_cov(sol.Sigma), opts.accept_tol),
            "max_violation": viol,
            "chance_stages": {problem.levels[k].name: list(v) for k, v in sdp.chance.items()},
            "time": time.perf_counter() - t0,
        }
    )
    if res.verification is not None:
        info["verification"] = res.verification.as_dict()
    info.update(row_info)
    exact_ok = viol <= opts.accept_tol
    info["constraints_met"] = bool(exact_ok)
    cert = None
    if exact_ok and mstat == "ok":  # a feasible point: certify its cost by the Riccati dual's lower bound
        cert = certify(level_dual(problem, i, sys, means), cov_cost + exact_mean, mean_cost, opts.max_gap)
        info.update(cert.as_dict())
        info["max_gap"] = opts.max_gap
        info["time"] = time.perf_counter() - t0
    result = TaskResult(task.name, "ok", "", list(sol.K), v_own, sys, loop, sol, Sig, m, info)
    if mstat != "ok":
        result.status, result.message = (
            "infeasible",
            (f"task '{task.name}': terminal mean targets are not reachable on the linear model"),
        )
    elif res.status != conic.OPTIMAL:
        if exact_ok:
            result.message = f"solver status {res.status}; accepted after the exact-propagation check"
        else:
            result.status = res.status
            result.message = f"task '{task.name}': SDP {res.status} and the recovered gains violate a constraint"
    elif not exact_ok:
        result.status = conic.INACCURATE
        result.message = (
            f"task '{task.name}': the recovered gains violate a constraint by {viol:.2g} (relative) on the "
            "linear model (see constraints_exact, constraints_imposed)"
        )
    if result.status == "ok" and cert is not None and not cert.gap <= opts.max_gap:
        result.status = SUBOPTIMAL
        result.message = (
            f"task '{task.name}': the exact cost is {cert.gap:.3g} (relative) above the Riccati dual's lower bound "
            f"of the optimum (max_gap {opts.max_gap:g})"
        )
    info["accepted"] = result.status == "ok"
    return result
