"""What ``hcc-sf`` and ``hcc-fast`` share: the per-stage problem, its hierarchy, the policy and the predictions.

Both solve the per-stage covariance formulation of docs/method.md section 11 (:mod:`hccbench.hcc.perstage`), by
the SDP and by the Riccati dual; they build the same problem, resolve the same hierarchy (``"auto"`` is this
formulation's own, ``"state"``), and return the same policy and predictions from the solved stack.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

from hccbench.conic import ACCURACY_LEVELS, SDPSolver, make_solver
from hccbench.controller import Controller, Policy, TaskPrediction
from hccbench.hcc.config import CHANCE_FORMS, HCCConfig
from hccbench.hcc.model import Problem
from hccbench.hcc.perstage.results import StackResult
from hccbench.hcc.perstage.system import resolve_hierarchy
from hccbench.hcc.report import SolveReport
from hccbench.policies import AugmentedPolicy, StateFeedbackPolicy
from hccbench.settings import fraction, option, positive, positive_int
from hccbench.sim import BatchPolicy

if TYPE_CHECKING:
    from hccbench.scenario import Scenario

HIERARCHY_CHOICES = ("auto", "state", "noise")
FALLBACKS = ("sdp", "none")


def hierarchy_option() -> Any:
    """The ``hierarchy`` setting of a per-stage controller (None: the stack's)."""
    return option(
        None,
        "higher levels fixed as state feedback (auto, this formulation's) or noise feedback",
        kind="str",
        choices=HIERARCHY_CHOICES,
    )


def chance_option() -> Any:
    """The ``chance`` setting (None: the stack's ``[hcc] chance``)."""
    return option(None, "chance-constraint form", kind="str", choices=CHANCE_FORMS)


def chance_margin_option() -> Any:
    """The ``chance_margin`` setting (None: the stack's ``[hcc] chance_margin``)."""
    return option(None, "own chance bound factor when preserving", kind="float", check=fraction,
                  what="a number in (0, 1]")  # fmt: skip


def fallback_option() -> Any:
    """The ``fallback`` setting of the dual-method controllers (``hcc-fast``, ``hcc-mpc``)."""
    return option("sdp", "solve a level the dual cannot certify by the SDP", kind="str", choices=FALLBACKS)


def fallback_accuracy_option() -> Any:
    """The ``accuracy`` setting of the SDP fallback."""
    return option("default", "the SDP fallback's accuracy level", kind="str", choices=ACCURACY_LEVELS)


def gap_tol_option() -> Any:
    """The ``gap_tol`` setting: the relative duality gap that certifies a level of the dual method."""
    return option(1e-6, "relative duality gap that certifies a level", kind="float", check=positive,
                  what="a positive number")  # fmt: skip


def max_iter_option() -> Any:
    """The ``max_iter`` setting: dual evaluations per back-off round."""
    return option(4000, "dual evaluations per back-off round", kind="int", check=positive_int,
                  what="a positive integer")  # fmt: skip


def fallback_solver(fallback: str, solver: SDPSolver | None) -> SDPSolver | None:
    """The SDP back-end a dual-method level falls back to (``"sdp"``: the given one, else Clarabel; or None)."""
    if fallback != "sdp":
        return None
    return solver if solver is not None else make_solver("clarabel")


class PerStageController(Controller):
    """Base of the per-stage controllers: problem options, hierarchy, policy and predictions.

    Its ``settings_type`` has ``hierarchy``, ``chance`` and ``chance_margin`` (:func:`hierarchy_option`, ...).
    """

    formulation = ""

    def hierarchy(self, scenario: Scenario) -> str:
        """The hierarchy this controller solves for the scenario (``"state"`` or ``"noise"``)."""
        return resolve_hierarchy(self.config.hierarchy, scenario.stack.hcc.hierarchy, self.name)

    def hcc_config(self, scenario: Scenario) -> HCCConfig:
        """The stack's ``[hcc]`` options with this controller's overrides (``chance``, ``chance_margin``)."""
        cfg = scenario.stack.hcc
        if self.config.chance is not None:
            cfg = cfg.replace(chance=self.config.chance)
        if self.config.chance_margin is not None:
            cfg = cfg.replace(chance_margin=self.config.chance_margin)
        return cfg

    def policy(self, scenario: Scenario, problem: Problem, res: StackResult, report: Any) -> Policy:
        """The executable policy and linear-model predictions of a solved stack (or its failure status)."""
        if res.status != "ok" or res.loop is None:
            return Policy(None, status=res.status, message=res.message, report=report)
        predictions = {}
        for lv in problem.levels:
            mean = lv.h_ref + np.einsum("tdx,tx->td", lv.G, res.mean)
            cov = np.einsum("tdx,txy,tey->tde", lv.G, res.Sigma, lv.G)
            predictions[lv.name] = TaskPrediction(mean, 0.5 * (cov + np.swapaxes(cov, 1, 2)))
        prev = res.tasks[-2].loop if len(res.tasks) > 1 else None
        if res.hierarchy == "state" or prev is None:  # a single level: the noise hierarchy is the state one
            policy: BatchPolicy = StateFeedbackPolicy(scenario.X_ref, scenario.U_ref, res.loop.H, res.loop.v)
        else:
            policy = AugmentedPolicy(scenario.X_ref, scenario.U_ref, res.loop, prev, problem.model)
        msgs = "; ".join(f"{r.name}: {r.message}" for r in res.tasks if r.message)
        return Policy(policy, status="ok", predictions=predictions, message=msgs, report=report)

    def failure(self, status: str, message: str, hierarchy: str) -> Policy:
        """A policy-less result with a one-line message (and a report saying so)."""
        report = SolveReport(self.formulation, status, message, hierarchy)
        return Policy(None, status=status, message=message, report=report)
