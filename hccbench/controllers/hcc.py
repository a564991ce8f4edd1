"""``hcc``: hierarchical covariance control in the paper's history formulation (docs/method.md sections 3-5).

``prepare`` builds the scenario's HCC problem (:func:`hccbench.hcc.build.problem`), solves its level SDPs with
:func:`hccbench.hcc.history.stack.solve_stack` and returns the batch policy
:class:`hccbench.policies.HistoryPolicy` in one of two realisations: ``"reconstruction"`` (docs/method.md §5
steps 1-4, the paper's P-38: disturbance feedback on the reconstructed noise) or ``"markov"`` (the closed loop's
Markov state-feedback gains). Its report is a :class:`hccbench.hcc.report.SolveReport`.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from hccbench.conic import ACCURACY_LEVELS, SDPSolver, make_solver
from hccbench.controller import Controller, Policy
from hccbench.hcc import build
from hccbench.hcc.config import CHANCE_FORMS, HCCConfig
from hccbench.hcc.history.lifting import HistoryModel, build_model
from hccbench.hcc.history.stack import HCCSolution, HistoryOptions, solution_report, solve_stack
from hccbench.hcc.model import Problem
from hccbench.hcc.perstage.stack import predict_active_stages
from hccbench.hcc.report import SolveReport
from hccbench.policies import EXECUTIONS, HistoryPolicy
from hccbench.settings import fraction, option, positive

if TYPE_CHECKING:
    from hccbench.scenario import Scenario

CHANCE_STARTS = ("none", "predict")
DEFAULT_CHANCE_START = "predict"  # measured: DIPC N = 30 Clarabel 24.7 s -> 10.0 s (3+2 -> 1+1 rounds)


@dataclass(frozen=True)
class HCCSettings:
    """Settings of ``hcc`` and ``cs-weighted`` (None: the stack's ``[hcc]`` value)."""

    execution: str | None = option(None, "how the policy runs on the plant", kind="str", choices=EXECUTIONS)
    accuracy: str = option("default", "SDP back-end accuracy level", kind="str", choices=ACCURACY_LEVELS)
    time_limit: float | None = option(
        None, "seconds for the whole stack's SDPs", kind="float", check=positive, what="a positive number of seconds"
    )
    chance: str | None = option(None, "chance-constraint form", kind="str", choices=CHANCE_FORMS)
    chance_start: str = option(
        DEFAULT_CHANCE_START,
        "constraint generation starts from no chance stage, or from those the per-stage dual predicts (speed only)",
        kind="str",
        choices=CHANCE_STARTS,
    )
    warm_start: bool = option(True, "warm-start generation rounds on back-ends that support it (SCS)", kind="bool")
    chance_margin: float | None = option(
        None, "own chance bound factor when preserving", kind="float", check=fraction, what="a number in (0, 1]"
    )


class HCC(Controller):
    """Hierarchical covariance control: per-level covariance-steering SDPs in null spaces (the paper's HCC)."""

    name = "hcc"
    description = "Hierarchical covariance control (history feedback SDP per task, null-space projection)"
    uses_sdp = True
    settings_type = HCCSettings

    def _config(self, scenario: Scenario) -> HCCConfig:
        """The stack's ``[hcc]`` options with this controller's overrides (``chance``, ``chance_margin``)."""
        cfg, s = scenario.stack.hcc, self.config
        if s.chance is not None:
            cfg = cfg.replace(chance=s.chance)
        if s.chance_margin is not None:
            cfg = cfg.replace(chance_margin=s.chance_margin)
        return cfg

    def _chance_start(self, scenario: Scenario, problem: Problem | None) -> dict[str, Any]:
        """Predicted initial chance stages (``chance_start="predict"``), with its time; {} otherwise.

        The prediction solves the stack's own per-stage problem (``problem`` when it is the stack's).
        """
        chance = self.config.chance or scenario.stack.hcc.chance
        if self.config.chance_start != "predict" or chance == "off":
            return {}
        h = scenario.stack.hcc.hierarchy
        t0 = time.perf_counter()
        try:
            hier = "noise" if h in ("auto", "noise") else "state"
            stages = predict_active_stages(problem or build.problem(scenario), hierarchy=hier)
        except Exception:  # noqa: BLE001 - a failed prediction only costs generation rounds, never the solve
            return {}
        return {"stages": stages, "time": time.perf_counter() - t0}

    def _solve(self, model: HistoryModel, scenario: Scenario, solver: SDPSolver) -> HCCSolution:
        own = model.problem if self._config(scenario) is scenario.stack.hcc else None
        pred = self._chance_start(scenario, own)
        options = HistoryOptions(
            hierarchy=scenario.stack.hcc.hierarchy, warm_start=self.config.warm_start, chance_start=pred.get("stages")
        )
        s = self.config
        sol = solve_stack(model, solver, accuracy=s.accuracy, time_limit=s.time_limit, options=options)
        if pred:
            sol.info["chance_start"] = {"mode": "predict", "time": pred["time"], "stages": pred["stages"]}
        return sol

    def prepare(self, scenario: Scenario, solver: SDPSolver | None = None) -> Policy:
        """Build the problem, solve the stack, and return the executable policy (or a failure status)."""
        solver = solver if solver is not None else make_solver("clarabel")
        execution = self.config.execution or scenario.stack.hcc.execution
        problem = build.problem(scenario, self._config(scenario))
        if problem.rows:  # joint limits: the history formulation does not impose state rows (hcc.rows.refuse)
            msg = (f"hcc: the history formulation does not impose the stack's {len(problem.rows)} joint-limit "
                   "chance bounds; use a per-stage HCC (hcc-fast, hcc-sf, hcc-iter)")  # fmt: skip
            return Policy(None, status="unsupported", message=msg, report=SolveReport(self.name, "unsupported", msg))
        model = build_model(problem)
        sol = self._solve(model, scenario, solver)
        report = solution_report(sol, self.name, {"execution": execution})
        if not sol.ok:
            return Policy(None, status=sol.status, message=sol.message, report=report)
        return Policy(HistoryPolicy(model, sol, execution), "ok", predictions=sol.predictions(), report=report)
