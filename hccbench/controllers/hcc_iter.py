"""``hcc-iter``: HCC that keeps its covariance promise on the nonlinear plant (issue 9, docs/promise.md).

Wraps :func:`hccbench.iteration.iterate`: solve a base HCC formulation, run it on the nonlinear plant with a
private iteration noise bank, re-linearise about the tracked closed-loop mean and tighten the terminal bounds by
the measured model error (or by the second-order curvature term), until every promise-kept ratio
``λ_max(Σ̂_{i,N}, Σ^d_i)`` on the iteration bank is at most ``accept`` or stops improving. The returned policy is
the chosen iterate's; its predictions are that iterate's linear-model predictions (for the *tightened* bounds, so
``pred_promise`` is below 1 where the bound was tightened); the report's levels are the chosen iterate's base
solve, ``report.details["iteration"]`` holds the ratios, bounds and solve times of every iterate.

The settings (:class:`HCCIterSettings`) default to the configuration chosen by the measurements of
reports/promise (docs/promise.md): base ``hcc-fast``, Markov execution for base ``hcc``, 4 iterations, the
empirical correction, re-linearisation, a residual null-space level of weight 1, terminal chance "auto".
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import TYPE_CHECKING, Any

from hccbench.conic import ACCURACY_LEVELS, SDPSolver, make_solver
from hccbench.controller import Controller, Policy
from hccbench.errors import UsageError
from hccbench.hcc.report import SolveReport
from hccbench.iteration import BASES, CORRECTIONS, EXECUTIONS, ITERATION_SEED, TERMINAL_CHANCE, IterSettings, iterate
from hccbench.settings import fraction, nonnegative, option, positive

if TYPE_CHECKING:
    from hccbench.scenario import Scenario


def _ratio(v: Any) -> bool:
    return positive(v) and float(v) <= 10.0


@dataclass(frozen=True)
class HCCIterSettings:
    """Settings of ``hcc-iter`` (see :class:`hccbench.iteration.IterSettings` for each meaning)."""

    base: str = option("hcc-fast", "base formulation", kind="str", choices=BASES)
    execution: str = option("markov", "execution of base hcc", kind="str", choices=EXECUTIONS)
    iterations: int = option(4, "most base solves", kind="int", check=lambda v: v >= 1, what="an integer >= 1")
    correction: str = option("empirical", "bound correction", kind="str", choices=CORRECTIONS)
    relinearize: bool = option(True, "re-linearise about the closed-loop mean", kind="bool")
    null_level: float = option(1.0, "weight of the residual null-space level (0: off)", kind="float",
                               check=nonnegative, what="a number >= 0")  # fmt: skip
    terminal_chance: str = option("auto", "chance constraint at τ = N", kind="str", choices=TERMINAL_CHANCE)
    samples: int = option(1000, "runs of the iteration bank", kind="int", check=lambda v: v >= 10,
                          what="an integer >= 10")  # fmt: skip
    seed: int = option(ITERATION_SEED, "seed of the iteration bank", kind="int")
    accept: float = option(0.95, "accept once every ratio is at most this", kind="float", check=_ratio,
                           what="a number in (0, 10]")  # fmt: skip
    gamma: float = option(0.95, "aim of the corrected bound", kind="float", check=_ratio, what="a number in (0, 10]")
    tol: float = option(0.02, "relative improvement below which the iteration stops", kind="float",
                        check=lambda v: 0.0 <= v < 1.0, what="a number in [0, 1)")  # fmt: skip
    mean_correction: bool = option(False, "move the mean targets by the measured error", kind="bool")
    curvature: bool | None = option(None, "shorthand for correction = curvature", kind="bool")
    accuracy: str | None = option(None, "SDP accuracy level of the base solves", kind="str", choices=ACCURACY_LEVELS)
    time_limit: float | None = option(None, "seconds per base solve", kind="float", check=positive,
                                      what="a positive number of seconds")  # fmt: skip
    chance_margin: float | None = option(None, "own chance bound factor when preserving", kind="float",
                                         check=fraction, what="a number in (0, 1]")  # fmt: skip

    def iter_settings(self) -> IterSettings:
        """The iteration's settings (:class:`hccbench.iteration.IterSettings`)."""
        kw = {f.name: getattr(self, f.name) for f in fields(self)}
        curvature, accuracy, time_limit, cm = (
            kw.pop(k) for k in ("curvature", "accuracy", "time_limit", "chance_margin")
        )
        if curvature:
            kw["correction"] = "curvature"
        if cm is not None:
            kw["hcc"] = {"chance_margin": cm}
        if self.base == "hcc":
            kw["accuracy"] = accuracy or "default"
            kw["time_limit"] = time_limit
        else:  # the per-stage controllers take accuracy and time limit as their own settings
            kw["base_settings"] = {
                k: v for k, v in (("accuracy", accuracy), ("time_limit", time_limit)) if v is not None
            }
        return IterSettings(**kw).check()


class HCCIter(Controller):
    """Iterative HCC: re-linearise about the closed-loop mean, tighten by the measured model error."""

    name = "hcc-iter"
    description = "Iterative HCC: re-linearised, bounds corrected by the nonlinear model error (keeps the promise)"
    uses_sdp = True
    settings_type = HCCIterSettings

    def __init__(self, **settings: Any):
        super().__init__(**settings)
        if self.config.curvature and "correction" in settings and settings["correction"] != "curvature":
            raise UsageError(
                f"controller 'hcc-iter': curvature = true contradicts correction = '{settings['correction']}'"
            )
        self.iter_settings = self.config.iter_settings()
        self.memo: dict[str, Any] | None = None  # optional memo of base solves shared by several controllers

    def prepare(self, scenario: Scenario, solver: SDPSolver | None = None) -> Policy:
        """Iterate and return the chosen iterate's policy; failures are a status, never raised."""
        solver = solver if solver is not None else make_solver("clarabel")
        res = iterate(scenario, solver, self.iter_settings, self.memo)
        ch = res.chosen
        base = ch.solution.report if ch is not None else (res.iterates[0].solution.report if res.iterates else None)
        details = {"iteration": res.info(), "base": self.iter_settings.base}
        report = SolveReport(
            self.name,
            res.status,
            res.message,
            hierarchy=base.hierarchy if base is not None else "",
            backend=base.backend if base is not None else solver.spec,
            levels=list(base.levels) if base is not None else [],
            wall_time=res.time,
            options={"base": self.iter_settings.base, "correction": self.iter_settings.correction},
            details=details,
        )
        if res.status != "ok" or ch is None or ch.solution.policy is None:
            return Policy(None, status=res.status, message=res.message, report=report)
        msg = f"iterate {ch.index} of {len(res.iterates)} ({res.stop})"
        return Policy(ch.solution.policy, "ok", predictions=dict(ch.solution.predictions), message=msg, report=report)
