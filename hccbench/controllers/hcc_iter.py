"""``hcc-iter``: HCC that keeps its covariance promise on the nonlinear plant (issue 9, docs/promise.md).

Wraps :func:`hccbench.hcc.iterative.iterate`: solve a base HCC formulation, run it on the nonlinear plant with
a private iteration noise bank, re-linearise about the tracked closed-loop mean and tighten the terminal bounds
by the measured model error (or by the second-order curvature term), until every promise-kept ratio
``λ_max(Σ̂_{i,N}, Σ^d_i)`` on the iteration bank is at most ``accept`` or stops improving. The returned policy is
the chosen iterate's; its predictions are that iterate's linear-model predictions (for the *tightened* bounds,
so ``pred_promise`` is below 1 where the bound was tightened); ``info`` holds the ratios, bounds and solve
times of every iterate and the number of iterations.

Settings (all optional; unknown names and bad values are a one-line :class:`~hccbench.errors.UsageError`):

* ``base``: ``"hcc-fast"`` (default; docs/method.md §11 problem by the Riccati dual, SDP fallback), ``"hcc-sf"``
  (the same problem as an SDP) or ``"hcc"`` (the paper's history feedback, §3);
* ``execution``: ``hcc`` only, ``"markov"`` (default) or ``"reconstruction"`` (the paper's P-38);
* ``iterations`` (default 4): most solves; ``1`` runs the base formulation once (plus the measurement);
* ``correction``: ``"empirical"`` (default: Monte-Carlo model error), ``"curvature"`` (second-order term of
  the task maps at the predicted joint covariance) or ``"none"`` (re-linearisation only); ``curvature = true``
  is shorthand for ``correction = "curvature"``;
* ``relinearize`` (default true), ``null_level`` (default 1.0: joint-velocity weight of the residual
  null-space level; 0 turns it off), ``terminal_chance`` (``"auto"`` default, ``"stack"``, ``"on"``, ``"off"``),
  ``samples`` (1000), ``seed`` (iteration bank, default :data:`~hccbench.hcc.iterative.ITERATION_SEED`),
  ``accept`` (0.95), ``gamma`` (0.95), ``tol`` (0.02), ``mean_correction`` (false), ``accuracy``, ``time_limit``.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, ClassVar

from hccbench.controller import Controller, Policy
from hccbench.errors import UsageError
from hccbench.hcc.iterative import ITERATION_SEED, IterSettings

if TYPE_CHECKING:
    from hccbench.conic import SDPSolver
    from hccbench.scenario import Scenario

#: The default configuration (chosen by the measurements of reports/promise; docs/promise.md).
DEFAULTS: dict[str, Any] = {
    "base": "hcc-fast",
    "execution": "markov",
    "iterations": 4,
    "correction": "empirical",
    "relinearize": True,
    "null_level": 1.0,
    "terminal_chance": "auto",
    "samples": 1000,
    "seed": ITERATION_SEED,
    "accept": 0.95,
    "gamma": 0.95,
    "tol": 0.02,
    "mean_correction": False,
}


def settings_from(settings: dict[str, Any]) -> IterSettings:
    """Validated :class:`IterSettings` from controller settings (defaults: :data:`DEFAULTS`)."""
    kw = dict(DEFAULTS)
    curv = settings.get("curvature")
    if curv is not None and not isinstance(curv, bool):
        raise UsageError(f"controller 'hcc-iter': curvature must be true or false, got {curv!r}")
    if curv and settings.get("correction", "curvature") != "curvature":
        raise UsageError(f"controller 'hcc-iter': curvature = true contradicts correction = '{settings['correction']}'")
    for k, v in settings.items():
        if k == "curvature":
            if v:
                kw["correction"] = "curvature"
            continue
        kw[k] = v
    bool_keys = ("relinearize", "mean_correction")
    for k in bool_keys:
        if not isinstance(kw[k], bool):
            raise UsageError(f"controller 'hcc-iter': {k} must be true or false, got {kw[k]!r}")
    tl = kw.get("time_limit")
    if tl is not None and (isinstance(tl, bool) or not isinstance(tl, int | float) or tl <= 0):
        raise UsageError(f"controller 'hcc-iter': time_limit must be a positive number of seconds, got {tl!r}")
    if kw.get("base") != "hcc":  # the per-stage controllers take accuracy/time limit as their own settings
        kw["base_settings"] = {k: kw.pop(k) for k in ("accuracy", "time_limit") if kw.get(k) is not None}
        kw.pop("accuracy", None)
        kw.pop("time_limit", None)
    try:
        return IterSettings(**kw).check()
    except UsageError as exc:
        raise UsageError(f"controller 'hcc-iter': {exc}") from None


class HCCIter(Controller):
    """Iterative HCC: re-linearise about the closed-loop mean, tighten by the measured model error."""

    name = "hcc-iter"
    description = "Iterative HCC: re-linearised, bounds corrected by the nonlinear model error (keeps the promise)"
    uses_sdp = True
    SETTINGS: ClassVar[tuple[str, ...]] = (
        *DEFAULTS,
        "curvature",
        "accuracy",
        "time_limit",
    )

    def __init__(self, **settings: Any):
        bad = [k for k in settings if k not in self.SETTINGS]
        if bad:
            raise UsageError(f"controller 'hcc-iter' has no setting '{bad[0]}' (valid: {', '.join(self.SETTINGS)})")
        self.iter_settings = settings_from(settings)
        self.memo: dict[str, Any] | None = None  # optional memo of base solves shared by several controllers
        super().__init__(**settings)

    def prepare(self, scenario: Scenario, solver: SDPSolver | None = None) -> Policy:
        """Iterate and return the chosen iterate's policy; failures are a status, never raised."""
        from hccbench.conic import make_solver
        from hccbench.hcc.iterative import iterate

        solver = solver if solver is not None else make_solver("clarabel")
        res = iterate(scenario, solver, self.iter_settings, self.memo)
        info: dict[str, Any] = {"controller": self.name, **res.info()}
        ch = res.chosen
        if res.status != "ok" or ch is None or ch.solution.policy is None:
            return Policy(None, status=res.status, info=info, message=res.message)
        info["base_info"] = ch.solution.info
        msg = f"iterate {ch.index} of {len(res.iterates)} ({res.stop})"
        return Policy(ch.solution.policy, "ok", predictions=dict(ch.solution.predictions), info=info, message=msg)
