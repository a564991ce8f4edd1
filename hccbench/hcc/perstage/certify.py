"""An independent optimality certificate for a per-stage level: a Lagrange-dual lower bound (docs/method.md §11).

Level ``i``'s per-stage problem (every bound it imposes, its own at the margins, the higher levels fixed inside
its system ``sys``) splits into a mean part, solved in closed form (:func:`hccbench.hcc.perstage.mean.solve_mean`,
cost ``J_mean`` whatever the gain), and a covariance part over the gains ``K``. For the covariance part every
``Λ ⪰ 0`` gives, by weak duality, ``g(Λ) = V(Λ) − Σ_j tr Λ_j ≤ J*_cov`` (:mod:`hccbench.hcc.perstage.dual`: one
Riccati sweep per evaluation, exact up to round-off). Hence, for any gain whose exact closed loop meets the bounds,
with exact cost ``J = J_cov + J_mean``,

    L = max_Λ g(Λ) + J_mean  ≤  J*  ≤  J,      gap = (J − L) / |J|  ≥  (J − J*) / |J|,

a certified bound on how far the point is from the level's optimum, computed by a method that shares nothing with
the SDP back-end but the problem data. :func:`certify` maximises ``g`` by L-BFGS from the cold start of
``hcc-fast`` and stops as soon as ``gap ≤ aim · max_gap`` or the dual has converged (``L`` is the best ``g``
seen: every evaluation is a valid bound, converged or not). A point that meets the bounds only to ``accept_tol``
may cost slightly less than ``J*``; its gap can then be slightly negative (about ``accept_tol · Σ tr Λ / J``).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from hccbench.hcc.model import Problem
from hccbench.hcc.perstage.assembly import cost_mats
from hccbench.hcc.perstage.dual import DualProblem, row_bounds, task_bounds, torque_bounds
from hccbench.hcc.perstage.lbfgs import lbfgs
from hccbench.hcc.perstage.mean import FixedMeans
from hccbench.hcc.perstage.system import TaskSystem

SUBOPTIMAL = "suboptimal"  # status of a point that meets every bound but is not certified within max_gap
AIM = 0.1  # certify stops once the gap is below AIM x max_gap (or the dual has converged to that accuracy)


def level_dual(problem: Problem, i: int, sys: TaskSystem, means: FixedMeans) -> DualProblem:
    """The dual of level ``i``'s per-stage problem: every bound it imposes, the same as the SDP's (§11).

    Terminal and chance bounds of :func:`~hccbench.hcc.perstage.dual.task_bounds` (own at the margins), state row
    bounds and torque rows with the mean part ``means`` fixed (:func:`~hccbench.hcc.perstage.mean.fixed_means`).
    """
    lim, inputs = problem.torque, None
    if lim is not None and means.torque is not None:
        inputs = torque_bounds(problem, i, sys, lim, means.torque, means.kappa)
    Q, R = cost_mats(problem, sys, i, matmul=True)  # the dual is insensitive to its round-off (fast path)
    bounds = task_bounds(problem, i, sys)
    if problem.rows and means.state is not None:
        bounds += row_bounds(problem.rows, i, sys, means.state, means.kappa)
    return DualProblem(sys, Q, R, bounds, inputs)


@dataclass(frozen=True)
class Certificate:
    """A dual lower bound of a level's optimum and the certified gap of a point.

    Attributes:
        dual_bound: ``L = max g(Λ) + J_mean`` over the evaluated multipliers (cost units): ``L ≤ J*``.
        gap: ``(J − L)/|J|`` for the point's exact cost ``J`` (relative; ``≥`` its true suboptimality).
        evaluations: Dual evaluations (Riccati sweeps) spent.
        time: Seconds.
        stop: ``"certified"`` (gap reached ``aim · max_gap``), ``"converged"`` (the dual is within ``aim · max_gap``
            of the optimum, so the gap is the point's own), ``"stalled"`` (the line search made no progress) or
            ``"max_evals"``.
    """

    dual_bound: float
    gap: float
    evaluations: int
    time: float
    stop: str

    def as_dict(self) -> dict[str, float | int | str]:
        """JSON-ready fields (the level report's certificates)."""
        return {
            "dual_bound": self.dual_bound,
            "gap": self.gap,
            "gap_evaluations": self.evaluations,
            "gap_time": self.time,
            "gap_stop": self.stop,
        }


class _Done(Exception):
    """Raised inside the objective once the point is certified."""


def certify(
    prob: DualProblem,
    cost: float,
    mean_cost: float,
    max_gap: float,
    aim: float = AIM,
    max_evals: int = 4000,
    feas_tol: float = 1e-6,
    init: float = 1e-2,
    memory: int = 60,
) -> Certificate:
    """A lower bound ``L`` of the level's optimum and the gap ``(J − L)/|J|`` of a point of exact cost ``J``.

    Args:
        prob: The level's dual (:func:`level_dual`), unbacked (``prob.backoff`` is set to 0).
        cost: ``J``, the point's exact total cost (covariance and mean parts).
        mean_cost: ``J_mean``, the closed-form mean part's cost (the same for every gain).
        max_gap: The acceptance threshold on the gap (relative).
        aim: Stop once ``gap ≤ aim · max_gap`` (a bound a little tighter than needed, so that the stated gap says
            more than "just below the threshold"; 0.1 costs a few more evaluations than 1).
        max_evals: Dual evaluations at most.
        feas_tol: Relative bound violation of the LQR loop at ``Λ`` below which its cost ``J_Λ`` is taken as an
            upper end of the bracket ``[L, J_Λ] ∋ J*``: the maximisation stops (``"converged"``) once the bracket
            is within ``aim · max_gap`` (a stopping rule only; ``L`` is a lower bound whatever the rule).
        init: Cold start ``Λ_j = init · J_0 · I`` (as :class:`~hccbench.hcc.perstage.dual_solve.DualOptions`).
        memory: L-BFGS memory.

    Returns:
        The :class:`Certificate`; ``gap`` is ``inf`` when no evaluation succeeded.
    """
    t0 = time.perf_counter()
    prob.backoff = 0.0
    scale = max(abs(cost), 1e-300)
    stop_at = aim * max_gap * scale
    best = [-np.inf]

    def fun(x: np.ndarray) -> tuple[float, np.ndarray]:
        f, grad = prob.fun(x)  # f = −g(Λ)/J_0 with g the unbacked dual value (prob.last[1])
        assert prob.last is not None
        _, g, K, S = prob.last
        best[0] = max(best[0], float(g))
        if cost - (best[0] + mean_cost) <= stop_at:
            raise _Done("certified")
        # the dual has converged when the LQR loop at Λ (cost J_Λ ≥ J* once feasible) closes the bracket
        if prob.last_J - best[0] <= stop_at and prob.violation(S, K) <= feas_tol:
            raise _Done("converged")
        return f, grad

    x, stop, nev0 = prob.initial(init), "stalled", prob.nevals
    try:
        # a line search that round-off defeats ends a run: restart (fresh memory) while it still makes progress
        while prob.nevals - nev0 < max_evals:
            x, _, its = lbfgs(fun, x, lambda _x: None, max_evals - (prob.nevals - nev0), memory)
            if its < 3:
                break
        else:
            stop = "max_evals"
    except _Done as done:
        stop = str(done)
    L = best[0] + mean_cost
    gap = (cost - L) / scale if np.isfinite(L) else float("inf")
    return Certificate(float(L), float(gap), prob.nevals - nev0, time.perf_counter() - t0, stop)
