"""Ablation ``cs-weighted``: one covariance-steering SDP over all tasks, no hierarchy.

A single causal disturbance-feedback policy (``Z = I``, no null-space projection) minimises the sum of all
task costs (each task's ``R_x`` on its task state, ``Σ_i R_{u_i}`` on the joint torque) subject to every
task's terminal mean, terminal covariance and chance constraints (:func:`hccbench.hcc.history.stack.solve_weighted`,
the same assembly as ``hcc``). Executed like ``hcc`` (reconstruction or Markov).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from hccbench.controllers.hcc import HCC
from hccbench.hcc.history.stack import HistoryOptions, solve_weighted

if TYPE_CHECKING:
    from hccbench.conic import SDPSolver
    from hccbench.hcc.history.lifting import HistoryModel
    from hccbench.hcc.history.stack import HCCSolution
    from hccbench.scenario import Scenario


class CSWeighted(HCC):
    """Weighted single-SDP covariance steering over all tasks (ablation of the hierarchy)."""

    name = "cs-weighted"
    description = "Ablation: one covariance-steering SDP with the summed task costs and all constraints"
    uses_sdp = True

    def _solve(self, model: HistoryModel, scenario: Scenario, solver: SDPSolver) -> HCCSolution:
        return solve_weighted(
            model,
            solver,
            accuracy=self.config.accuracy,
            time_limit=self.config.time_limit,
            options=HistoryOptions(warm_start=self.config.warm_start),
        )
