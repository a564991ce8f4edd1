"""``hcc-fast``: the per-stage covariance problem of docs/method.md section 11, solved by the Riccati dual method.

Same problem, hierarchy, constraints, policy and predictions as ``hcc-sf`` (:mod:`hccbench.controllers.hcc_sf`);
only the solution method differs: instead of the (S-14)/(S-15) SDP, the dual over the terminal and chance
multipliers is maximised with a backward Riccati recursion per evaluation (:mod:`hccbench.hcc.perstage.dual`),
the policy is the LQR gain at the optimal multipliers, and the exact linear-model propagation of that gain
meets every bound (the bounds are backed off by what the solve's accuracy needs, ~1e-7 relative). The duality
gap certifies the cost (``report.levels[i].certificates["dual_gap"]``).

The SDP back-end handed to :meth:`HCCFast.prepare` is used only for a level the dual method cannot certify
(``fallback="sdp"``, the default; ``report.levels[i].method`` says which method solved each level). Torque
limits (issue 7) are imposed as hcc-sf imposes them (:class:`hccbench.hcc.perstage.dual.InputBounds`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from hccbench.conic import SDPSolver
from hccbench.controller import Policy
from hccbench.controllers.perstage import (
    PerStageController,
    chance_margin_option,
    chance_option,
    fallback_accuracy_option,
    fallback_option,
    fallback_solver,
    gap_tol_option,
    hierarchy_option,
    max_iter_option,
)
from hccbench.hcc import build
from hccbench.hcc.model import Problem
from hccbench.hcc.perstage.dual import DUAL
from hccbench.hcc.perstage.dual_solve import DualOptions
from hccbench.hcc.perstage.options import SDPOptions
from hccbench.hcc.perstage.results import StackResult, stack_report
from hccbench.hcc.perstage.stack import dual_levels, solve_stack
from hccbench.hcc.report import SolveReport
from hccbench.settings import option, positive

if TYPE_CHECKING:
    from hccbench.scenario import Scenario


@dataclass(frozen=True)
class HCCFastSettings:
    """Settings of ``hcc-fast`` (None: the stack's value)."""

    hierarchy: str | None = hierarchy_option()
    chance: str | None = chance_option()
    fallback: str = fallback_option()
    accuracy: str = fallback_accuracy_option()
    time_limit: float | None = option(None, "seconds for the whole stack", kind="float", check=positive,
                                      what="a positive number")  # fmt: skip
    gap_tol: float = gap_tol_option()
    max_iter: int = max_iter_option()
    chance_margin: float | None = chance_margin_option()


class HCCFast(PerStageController):
    """HCC, per-stage covariance formulation (docs/method.md 11) solved by the Riccati dual method."""

    name = "hcc-fast"
    description = "HCC, docs/method.md 11 problem by a Riccati dual method (same optimum as hcc-sf; SDP fallback)"
    uses_sdp = True  # the back-end is the fallback; the harness shares and caches the preparation
    sdp_backend = "fallback"  # --solver does not multiply it (hccbench.registry.backend_use)
    settings_type = HCCFastSettings
    formulation = "hcc-fast"

    def prepare(self, scenario: Scenario, solver: SDPSolver | None = None) -> Policy:
        """Solve the stack by the dual method and build the policy; failures are a status, never raised."""
        out = solve_dual_stack(self, scenario, solver)
        if isinstance(out, Policy):
            return out
        problem, res, report = out
        return self.policy(scenario, problem, res, report)


def solve_dual_stack(
    ctrl: PerStageController, scenario: Scenario, solver: SDPSolver | None, options: dict[str, Any] | None = None
) -> Policy | tuple[Problem, StackResult, SolveReport]:
    """The one-shot dual solve of ``hcc-fast`` and ``hcc-mpc``: problem, stack result and report, or a failure.

    ``ctrl.config`` carries the dual-method settings (``fallback``, ``accuracy``, ``max_iter``, ``gap_tol``,
    ``time_limit``); ``options`` are added to the report's options.
    """
    s = ctrl.config
    hierarchy = ctrl.hierarchy(scenario)
    fallback = fallback_solver(s.fallback, solver)
    cfg = ctrl.hcc_config(scenario)
    try:
        problem = build.problem(scenario, cfg)
        levels = dual_levels(DualOptions(max_iter=s.max_iter, gap_tol=s.gap_tol), fallback,
                             SDPOptions(accuracy=s.accuracy))  # fmt: skip
        res = solve_stack(problem, levels, hierarchy=hierarchy, time_limit=s.time_limit)
    except (np.linalg.LinAlgError, FloatingPointError, ValueError) as exc:
        return ctrl.failure("numerical_error", f"{ctrl.name}: {type(exc).__name__}: {exc}".splitlines()[0], hierarchy)
    opts = {"chance": cfg.chance, "preserve": cfg.preserve, "margin": cfg.margin,
            "chance_margin": cfg.chance_margin, "method": DUAL, "gap_tol": s.gap_tol, **(options or {})}  # fmt: skip
    report = stack_report(res, ctrl.formulation, "" if fallback is None else fallback.spec, opts)
    return problem, res, report
