"""The per-stage formulation's stack: every level by the SDP or the Riccati dual, higher levels fixed (§11).

:func:`solve_stack` runs the one stack loop of :func:`hccbench.hcc.stack.solve_levels` with the per-stage systems
(:mod:`hccbench.hcc.perstage.system`) and a level solver: :func:`sdp_levels` (``hcc-sf``) or :func:`dual_levels`
(``hcc-fast``). A level can also be fixed to a given policy (e.g. gains from another formulation).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping, Sequence

import numpy as np

from hccbench import conic
from hccbench.conic import SDPSolver
from hccbench.hcc.model import Problem
from hccbench.hcc.perstage import dual_solve, sdp
from hccbench.hcc.perstage.dual_solve import DualOptions
from hccbench.hcc.perstage.options import SDPOptions
from hccbench.hcc.perstage.recovery import check_constraints, evaluate_policy
from hccbench.hcc.perstage.results import StackResult, TaskResult
from hccbench.hcc.perstage.system import TaskSystem, first_system, next_system
from hccbench.hcc.stack import solve_levels

LevelSolver = Callable[[Problem, int, TaskSystem, float | None], TaskResult]
Policy = tuple[list[np.ndarray], list[np.ndarray]]


def sdp_levels(solver: SDPSolver, opts: SDPOptions | None = None) -> LevelSolver:
    """Levels solved as per-stage SDPs on ``solver`` (:func:`hccbench.hcc.perstage.sdp.solve_task`)."""
    return lambda problem, i, sys, deadline: sdp.solve_task(problem, i, sys, solver, opts, deadline)


def dual_levels(
    dopts: DualOptions | None = None,
    fallback: SDPSolver | None = None,
    fallback_opts: SDPOptions | None = None,
    warm: Sequence[Mapping[str, np.ndarray] | None] | None = None,
) -> LevelSolver:
    """Levels solved by the Riccati dual, falling back to the SDP on ``fallback`` (None: no fallback).

    ``warm[i]``: multipliers by bound label that warm-start level ``i`` (e.g. an earlier stack's
    ``tasks[i].multipliers``, shifted for a receding horizon by :func:`hccbench.hcc.perstage.dual.shift_multipliers`).
    """

    def solve(problem: Problem, i: int, sys: TaskSystem, deadline: float | None) -> TaskResult:
        w = warm[i] if warm is not None and i < len(warm) else None
        return dual_solve.solve_task(problem, i, sys, dopts, fallback, fallback_opts, deadline, w)

    return solve


def given_level(problem: Problem, i: int, sys: TaskSystem, policy: Policy, accept_tol: float = 1e-4) -> TaskResult:
    """Level ``i`` fixed to a given policy ``ũ = v + K ξ`` on its system, evaluated and checked exactly."""
    K, v = policy
    lp, m, Sig, cc, mc = evaluate_policy(problem, i, sys, list(K), list(v))
    chk = check_constraints(problem, problem.constrained(i), sys.dx_cov(Sig), accept_tol)
    name = problem.levels[i].name
    info = {"name": name, "given": True, "exact_cost": cc + mc, "constraints_exact": chk}
    return TaskResult(name, "ok", "given policy", list(K), list(v), sys, lp, None, Sig, m, info)


def solve_stack(
    problem: Problem,
    solve_level: LevelSolver,
    hierarchy: str = "state",
    Kf0: np.ndarray | None = None,
    given: dict[int, Policy] | None = None,
    ntasks: int | None = None,
    time_limit: float | None = None,
) -> StackResult:
    """Solve the levels in priority order, each with the higher-priority policies fixed.

    Args:
        problem: The problem.
        solve_level: The level solver (:func:`sdp_levels`, :func:`dual_levels`).
        hierarchy: ``"state"`` (higher policies fixed as state-feedback gains, docs/method.md §11) or ``"noise"``
            (fixed as noise feedback, docs/method.md 3.3, through the augmented system).
        Kf0: Optional fixed (N, n, 2n) state-feedback gain acting before level 1 (default none).
        given: Policies ``{i: (K̃ list, v list)}`` to fix instead of solving (on level i's system ``ξ``).
        ntasks: Solve only the first ``ntasks`` levels.
        time_limit: Seconds for the whole stack (None: none); an exceeded limit ends with ``time_limit``.

    Returns:
        The :class:`~hccbench.hcc.perstage.results.StackResult`; a failing level stops the sequence with its status.
    """
    if hierarchy not in ("state", "noise"):
        raise ValueError(f"unknown hierarchy '{hierarchy}' (valid: state, noise)")
    N = problem.N
    t0 = time.perf_counter()
    deadline = None if time_limit is None else t0 + float(time_limit)

    def system(i: int, previous: TaskResult | None) -> TaskSystem:
        if previous is None:
            return first_system(problem, Kf0)
        assert previous.loop is not None
        return next_system(problem, i, previous.loop, hierarchy)

    def solve(i: int, sys: TaskSystem, dl: float | None) -> TaskResult:
        if given is not None and i in given:
            return given_level(problem, i, sys, given[i])
        return solve_level(problem, i, sys, dl)

    def timed_out(i: int, sys: TaskSystem) -> TaskResult:
        return TaskResult(problem.levels[i].name, conic.TIME_LIMIT, "time limit reached", sys=sys, info={})

    count = problem.m if ntasks is None else ntasks
    out, status, message = solve_levels(count, system, solve, timed_out, deadline)
    if status != "ok":
        return StackResult(status, message, hierarchy, out, info={"time": time.perf_counter() - t0})
    final = out[-1]
    assert final.Sigma is not None and final.mean is not None and final.sys is not None
    S_fin = final.sys.dx_cov(final.Sigma)
    drift = {}  # how lower levels changed the higher levels' terminal covariance (docs/method.md 3.5)
    for i, r in enumerate(out):
        lv = problem.levels[i]
        SG = lv.G[N, : lv.n_pos]
        assert r.Sigma is not None and r.sys is not None
        drift[r.name] = (SG @ (S_fin[N] - r.sys.dx_cov(r.Sigma[N])) @ SG.T).tolist()
    info = {"time": time.perf_counter() - t0, "terminal_change_by_lower": drift}
    return StackResult("ok", "", hierarchy, out, final.loop, final.sys.dx_mean(final.mean), S_fin, info)


def predict_active_stages(problem: Problem, hierarchy: str = "noise") -> dict[str, dict[str, list[int]]]:
    """Chance stages with a positive multiplier at the dual optimum, per level and constrained level.

    A cheap prediction (tenths of a second) of which chance LMIs bind, for the history formulation's
    constraint generation (``hcc``'s ``chance_start="predict"``): its round 0 then imposes these stages instead
    of none, and constraint generation still adds every stage found violated, so the prediction changes the
    number of rounds, never the optimum. The per-stage problem is the history problem for level 1 and, with
    ``hierarchy="noise"``, up to the pre-stabiliser's reaction for the lower levels.

    Returns:
        ``{level name: {constrained level name: sorted stages}}`` (own level and preserved higher levels); empty
        entries when the per-stage solve fails.
    """
    res = solve_stack(problem, dual_levels(), hierarchy=hierarchy)
    out: dict[str, dict[str, list[int]]] = {}
    for r in res.tasks:
        per: dict[str, list[int]] = {}
        for k, t in r.active:
            per.setdefault(problem.levels[k].name, []).append(int(t))
        out[r.name] = {k: sorted(v) for k, v in per.items()}
    return out
