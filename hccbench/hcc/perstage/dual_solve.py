"""Maximising the Riccati dual and solving a per-stage level by it (``hcc-fast``, docs/method.md section 11).

:func:`solve_dual` maximises ``g(Λ)`` (:class:`hccbench.hcc.perstage.dual.DualProblem`) by L-BFGS on the factor
coordinates, recovers the LQR gain at the multipliers and backs the bounds off until its exact closed loop meets
every real bound; ``(J − g)/J`` certifies the cost. :func:`solve_task` wraps it into a level of the stack with the
same mean part, exact evaluation, checks and result as the SDP path (:mod:`hccbench.hcc.perstage.sdp`).
"""

from __future__ import annotations

import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from hccbench import conic
from hccbench.hcc.bounds import level_bounds
from hccbench.hcc.floors import floor_violation
from hccbench.hcc.model import Problem
from hccbench.hcc.perstage.assembly import outputs
from hccbench.hcc.perstage.certify import level_dual
from hccbench.hcc.perstage.dual import (
    DUAL,
    INFEASIBLE_RATIO,
    Bound,
    DualProblem,
)
from hccbench.hcc.perstage.lbfgs import lbfgs
from hccbench.hcc.perstage.mean import FixedMeans, fixed_means, row_check, solve_mean
from hccbench.hcc.perstage.options import SDPOptions
from hccbench.hcc.perstage.recovery import check_constraints, check_imposed, evaluate_policy, violation
from hccbench.hcc.perstage.results import TaskResult
from hccbench.hcc.perstage.sdp import solve_task as solve_sdp_level
from hccbench.hcc.perstage.system import TaskSystem


@dataclass(frozen=True)
class DualOptions:
    """Settings of the dual maximisation.

    Attributes:
        max_iter: Dual evaluations per (back-off) round.
        gap_tol: Stop a round once the exact closed loop meets the real bounds (``feas_tol``) and the
            relative duality gap of the round's backed-off problem is below this.
        feas_tol: Relative violation of the (unbacked) bounds accepted as met (the SDP path's exact check
            uses ``accept_tol`` = 1e-4; this is far tighter).
        backoff0: Back-off of the first round (relative): the exact closed loop then meets the real bounds
            as soon as it is within ``backoff0`` of the backed-off ones.
        stall: Iterations a round may spend with its gap below ``gap_tol`` in magnitude but the exact closed
            loop still outside the real bounds (by at most ``stall_violation``) before it ends and the next
            round backs off further (the back-off costs about ``backoff · Σ tr Λ / J`` relative, included in
            the reported gap).
        stall_violation: See ``stall``.
        max_rounds: Back-off rounds (each warm-started from the previous multipliers).
        init: Initial multipliers ``Λ_j = init · J_0 · I`` (``J_0`` the unconstrained LQR value; the factored
            parameterisation needs a nonzero start, and one far below the optimum grows only slowly:
            measured on the DIPC at N = 40, 580 evaluations from ``Λ = 10⁻² I`` in cost units).
        memory: L-BFGS memory.
        warm_floor: Eigenvalue floor of warm-started multipliers, in units of ``J_0``
            (:meth:`~hccbench.hcc.perstage.dual.DualProblem.warm_factor`): small, so a start at the previous optimum
            stays there, nonzero, so an inactive bound can still become active. Measured on receding-horizon
            re-solves (DIPC, Panda, steps 1-7): evaluations per stack 46-52 at ``init`` (1e-2), 20-27 (DIPC) and
            14-16 (Panda) at 1e-8, same costs.
        accept_tol: Relative tolerance of the exact-propagation check of the recovered closed loop (as
            :attr:`hccbench.hcc.perstage.options.SDPOptions.accept_tol`; the dual's own ``feas_tol`` is far tighter).
    """

    max_iter: int = 4000
    gap_tol: float = 1e-6
    feas_tol: float = 1e-9
    backoff0: float = 1e-7
    stall: int = 20
    stall_violation: float = 1e-5
    max_rounds: int = 8
    init: float = 1e-2
    memory: int = 60
    accept_tol: float = 1e-4
    warm_floor: float = 1e-8


@dataclass
class DualSolution:
    """Outcome of :func:`solve_dual`.

    Attributes:
        status: ``"optimal"`` (feasible, certified gap), ``"inaccurate"`` (feasible, gap above tolerance),
            ``"infeasible"`` (the dual grew past :data:`INFEASIBLE_RATIO` J_0) or ``"numerical_error"`` (no
            feasible closed loop found).
        K: N gains (p_τ x na) of the recovered policy.
        Sigma: (N+1, na, na) its exact closed-loop covariance.
        lams: The multipliers.
        cost: Its exact cost ``J``.
        dual_value: ``g(Λ) = V(Λ) − Σ tr Λ_j`` of the real (unbacked) bounds: a lower bound of the optimum.
        info: JSON-ready diagnostics.
        active: The bounds whose multiplier is positive at the returned point.
    """

    status: str
    K: list[np.ndarray]
    Sigma: np.ndarray
    lams: list[np.ndarray]
    cost: float
    dual_value: float
    info: dict[str, Any] = field(default_factory=dict)
    active: list[Bound] = field(default_factory=list)


class _Stop(Exception):
    """Raised by the L-BFGS callback to end a round."""


def primal_cost(prob: DualProblem, K: list[np.ndarray], S: np.ndarray) -> float:
    """``Σ tr(Q Σ) + Σ tr(R K Σ Kᵀ)`` of a closed loop (exact, unscaled)."""
    N = len(K)
    J = float(sum(np.vdot(prob.Q[t], S[t]) for t in range(N + 1)))
    J += float(sum(np.vdot(prob.R[t], K[t] @ S[t] @ K[t].T) for t in range(N) if K[t].shape[0]))
    return J


def solve_dual(prob: DualProblem, opts: DualOptions | None = None, x0: np.ndarray | None = None) -> DualSolution:
    """Maximise the dual of one task by L-BFGS, recover the LQR gain and back off until it is feasible.

    Args:
        prob: The dual problem.
        opts: Settings.
        x0: Warm start (factor vector), else ``Λ_j = init · I``.

    Returns:
        The :class:`DualSolution`; never raises for non-convergence (the status says it).
    """
    opts = opts or DualOptions()
    t0 = time.perf_counter()
    if x0 is None:
        x0 = prob.initial(opts.init)
    x = x0.copy()
    rounds: list[dict[str, Any]] = []
    best: DualSolution | None = None
    backoff = opts.backoff0
    for _rnd in range(opts.max_rounds):
        prob.backoff = backoff
        state: dict[str, Any] = {"it": 0}

        def cb(xk: np.ndarray, state: dict[str, Any] = state, backoff: float = backoff) -> None:
            state["it"] += 1
            last = prob.last
            if last is None or not np.array_equal(last[0], xk):
                prob.fun(xk)
                last = prob.last
            assert last is not None
            _, g, K, S = last
            viol = prob.violation(S, K)
            J = prob.last_J
            state["x"] = xk.copy()
            if g > INFEASIBLE_RATIO * prob.J0:  # the dual grows without bound: the bounds are infeasible
                state["unbounded"] = True
                raise _Stop
            # gap of the backed-off problem: g_δ = g_0 + δ Σ tr Λ
            gap = (J - g - backoff * prob.last_tr) / abs(J) if J else 0.0
            if viol <= opts.feas_tol and gap <= opts.gap_tol:
                raise _Stop
            if abs(gap) <= opts.gap_tol and viol <= opts.stall_violation:
                # converged in cost, a hair outside the real bounds: the last digits of the multipliers come
                # slowly (measured: DIPC N = 40, gap after 36 evaluations, feasible after 580), so after
                # `stall` such iterations the round ends and the next backs off further
                state["stall"] = state.get("stall", 0) + 1
                if state["stall"] > opts.stall:
                    raise _Stop

        nev0 = prob.nevals
        msgs: list[str] = []
        # a line search that round-off defeats ends a run: restart (fresh memory) while it still makes progress
        while prob.nevals - nev0 < opts.max_iter:
            it0 = state["it"]
            try:
                x, msg, _ = lbfgs(prob.fun, x, cb, opts.max_iter - (prob.nevals - nev0), opts.memory)
                msgs.append(msg)
                if state["it"] - it0 < 3:
                    break
            except _Stop:
                x = state["x"]
                msgs.append(
                    "unbounded"
                    if state.get("unbounded")
                    else "stalled"
                    if state.get("stall", 0) > opts.stall
                    else "certified"
                )
                break
        prob.fun(x)
        assert prob.last is not None
        _, g, K, S = prob.last
        viol = prob.violation(S, K)
        J = prob.last_J
        lams = prob.lambdas(x)
        gap_backed = (J - g - backoff * prob.last_tr) / abs(J) if J else 0.0
        rounds.append(
            {
                "backoff": backoff,
                "iterations": state["it"],
                "evaluations": prob.nevals - nev0,
                "violation": viol,
                "cost": J,
                "dual_value": g,
                "gap_rel": (J - g) / abs(J) if J else 0.0,
                "gap_backed_rel": gap_backed,
                "messages": msgs,
            }
        )
        if state.get("unbounded"):
            best = DualSolution(conic.INFEASIBLE, K, S, lams, J, g, {})
            break
        if viol <= opts.feas_tol:
            status = conic.OPTIMAL if gap_backed <= 10.0 * opts.gap_tol else conic.INACCURATE
            best = DualSolution(status, K, S, lams, J, g, {})
            break
        # back off every bound by a little more than the violation (at least doubling it: a round that stalls
        # at the accuracy its evaluations allow needs the backed-off optimum further inside), warm start
        backoff = max(backoff + 2.0 * viol, 4.0 * backoff)
    if best is None:
        best = DualSolution(conic.NUMERICAL_ERROR, K, S, lams, J, g, {})
    active = [b for b, lam in zip(prob.bounds, best.lams, strict=True) if np.trace(lam) > 1e-8 * prob.J0]
    best.active = active
    best.info = {
        "method": DUAL,
        "rounds": rounds,
        "backoff": backoff,
        "evaluations": prob.nevals,
        "n_multipliers": prob.nx,
        "n_bounds": len(prob.bounds),
        "active_bounds": [b.label for b in active],
        "dual_gap": (best.cost - best.dual_value) / abs(best.cost) if best.cost else 0.0,
        "violation": rounds[-1]["violation"],
        "J0": prob.J0,
        "time": time.perf_counter() - t0,
    }
    return best


def solve_task(
    problem: Problem,
    i: int,
    sys: TaskSystem,
    dopts: DualOptions | None = None,
    fallback: conic.SDPSolver | None = None,
    fallback_opts: SDPOptions | None = None,
    deadline: float | None = None,
    warm: Mapping[str, np.ndarray] | None = None,
) -> TaskResult:
    """Priority level ``i`` by the dual method (same problem, checks and result as the SDP path's ``solve_task``).

    The recovered gains are evaluated exactly (:func:`hccbench.hcc.perstage.recovery.evaluate_policy`) and every
    bound of the level and of the preserved higher levels re-checked
    (:func:`~hccbench.hcc.perstage.recovery.check_constraints`) by :func:`_judge`. When the dual method finds no
    feasible closed loop and ``fallback`` is given, the level is solved by the SDP path with that back-end and
    ``fallback_opts`` (``info["method"] = "sdp-fallback"``). ``warm`` (multipliers by bound label, e.g. an earlier
    result's :attr:`~hccbench.hcc.perstage.results.TaskResult.multipliers`) warm-starts the dual
    (:meth:`~hccbench.hcc.perstage.dual.DualProblem.warm_factor`).
    """
    dopts = dopts or DualOptions()
    N = problem.N
    task = problem.levels[i]
    t0 = time.perf_counter()
    msg = floor_violation(problem, level_bounds(problem, i))
    means = FixedMeans() if msg else fixed_means(problem, i, sys)  # row bounds: the mean part fixes their room
    msg = msg or means.message
    if msg:
        info0 = {"name": task.name, "hierarchy": sys.hierarchy, "method": DUAL, "time": time.perf_counter() - t0}
        return TaskResult(task.name, conic.INFEASIBLE, msg, sys=sys, info=info0)
    prob = level_dual(problem, i, sys, means)
    bounds, inputs = prob.bounds, prob.inputs
    build_time = time.perf_counter() - t0
    ts = time.perf_counter()
    dsol = solve_dual(prob, dopts, None if warm is None else prob.warm_factor(warm, dopts.init, dopts.warm_floor))
    solve_time = time.perf_counter() - ts
    active = [(b.level, b.stage) for b in dsol.active if b.label.startswith("chance")]
    info: dict[str, Any] = {
        "name": task.name,
        "hierarchy": sys.hierarchy,
        "method": DUAL,
        "backend": DUAL,
        "solver_status": dsol.status,
        "build_time": build_time,
        "solver_setup_time": 0.0,
        "solve_time": solve_time,
        "iterations": sum(max(int(r["iterations"]), 0) for r in dsol.info["rounds"]),
        "dual": dsol.info,
        "sizes": {
            "n_multipliers": prob.nx,
            "n_bounds": len(bounds),
            "n_input_rows": 0 if inputs is None else inputs.rows,
            "state_dim": sys.na,
            "horizon": N,
        },
    }
    if dsol.status not in (conic.OPTIMAL, conic.INACCURATE):
        if fallback is not None and dsol.status != conic.INFEASIBLE:
            r = solve_sdp_level(problem, i, sys, fallback, fallback_opts, deadline)
            r.info["method"] = "sdp-fallback"
            r.info["dual"] = dsol.info
            r.info["build_time"] = r.info.get("build_time", 0.0) + build_time
            r.info["solve_time"] = r.info.get("solve_time", 0.0) + solve_time
            r.active = active
            return r
        info["time"] = time.perf_counter() - t0
        msg = (
            f"task '{task.name}': the bounds are infeasible (the dual is unbounded)"
            if dsol.status == conic.INFEASIBLE
            else f"task '{task.name}': the dual method found no feasible closed loop (violation "
            f"{dsol.info['violation']:.3g})"
        )
        return TaskResult(task.name, dsol.status, msg, sys=sys, info=info, active=active)
    result = _judge(problem, i, sys, dopts, means, bounds, dsol, info, t0)
    result.active = active
    result.multipliers = {b.label: lam for b, lam in zip(bounds, dsol.lams, strict=True)}
    return result


def _judge(
    problem: Problem,
    i: int,
    sys: TaskSystem,
    dopts: DualOptions,
    means: FixedMeans,
    bounds: list[Bound],
    dsol: DualSolution,
    info: dict[str, Any],
    t0: float,
) -> TaskResult:
    """The level's result: the dual's gains with the mean part, evaluated exactly and judged (as the SDP path)."""
    N, task, ks = problem.N, problem.levels[i], problem.constrained(i)
    K = dsol.K
    ubar, m_i, mean_cost, mstat = solve_mean(problem, i, sys)
    v_own = [ubar[t] - K[t] @ m_i[t] for t in range(N)]
    loop, m, Sig, cov_cost, exact_mean = evaluate_policy(problem, i, sys, K, v_own)
    chk = check_constraints(problem, ks, sys.dx_cov(Sig), dopts.accept_tol)
    imp = check_imposed(problem, i, sys.dx_cov(Sig), dopts.accept_tol)  # own bounds at the margins (§3.5)
    t_mu = None if problem.torque is None else np.einsum("tja,ta->tj", loop.H, m[:N]) + loop.v
    rv, row_info = row_check(problem, sys, means, loop.H, Sig, t_mu, sys.dx_mean(m))  # levels 1..i, exact
    viol = max(violation(chk), violation(imp), rv)
    info.update(row_info)
    SG = outputs(problem, sys, i)[N, : task.n_pos]
    info.update(
        {
            "objective": dsol.cost + mean_cost,
            "objective_sdp": dsol.cost,
            "dual_value": dsol.dual_value + mean_cost,
            "dual_gap": dsol.info["dual_gap"],
            "exact_cost": cov_cost + exact_mean,
            "exact_cost_cov": cov_cost,
            "mean_cost": exact_mean,
            "mean_status": mstat,
            "terminal_eig": np.linalg.eigvalsh(task.sigma_d - SG @ Sig[N] @ SG.T).tolist(),
            "constraints_exact": chk,
            "constraints_imposed": imp,
            "max_violation": viol,
            "chance_stages": {
                problem.levels[k].name: sorted(
                    {b.stage for b in bounds if b.level == k and b.label.startswith("chance")}
                )
                for k in ks
            },
            "time": time.perf_counter() - t0,
        }
    )
    exact_ok = viol <= dopts.accept_tol
    info["constraints_met"] = bool(exact_ok)
    result = TaskResult(task.name, "ok", "", list(K), v_own, sys, loop, None, Sig, m, info)
    if mstat != "ok":
        result.status, result.message = (
            conic.INFEASIBLE,
            f"task '{task.name}': terminal mean targets are not reachable on the linear model",
        )
    elif not exact_ok:
        result.status = conic.INACCURATE
        result.message = f"task '{task.name}': the recovered gains violate a constraint by {viol:.2g} (relative)"
    elif dsol.status != conic.OPTIMAL:
        result.message = f"duality gap {dsol.info['dual_gap']:.2g} (relative) above the tolerance"
    info["accepted"] = result.status == "ok"
    return result
