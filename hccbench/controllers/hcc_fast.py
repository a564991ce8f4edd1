"""``hcc-fast``: the per-stage covariance problem of docs/method.md section 11, solved by the Riccati dual method.

Same problem, hierarchy, constraints, policy and predictions as ``hcc-sf`` (:mod:`hccbench.controllers.hcc_sf`);
only the solution method differs: instead of the (S-14)/(S-15) SDP, the dual over the terminal and chance
multipliers is maximised with a backward Riccati recursion per evaluation (:mod:`hccbench.hcc.riccati_dual`),
the policy is the LQR gain at the optimal multipliers, and the exact linear-model propagation of that gain
meets every bound (the bounds are backed off by what the solve's accuracy needs, ~1e-7 relative). The duality
gap certifies the cost (``info["tasks"][i]["dual_gap"]``).

The SDP back-end handed to :meth:`HCCFast.prepare` is used only for a level the dual method cannot certify
(``fallback="sdp"``, the default; ``info["tasks"][i]["method"]`` says which method solved each level).
Torque limits (issue 7) are imposed as hcc-sf imposes them: with the mean fixed by the mean part, each
``(τ, joint)`` bound is an upper bound on the torque variance, whose multiplier adds an LQR stage cost with a
cross term (:class:`hccbench.hcc.riccati_dual.InputBounds`).

Settings (all optional; unknown names are an error): ``hierarchy`` ("state" | "noise", default: the stack's;
"auto" is this formulation's own, "state"; "noise" is solved exactly on the augmented state),
``chance`` ("lmax" | "trace" | "off", overrides the stack's), ``fallback`` ("sdp" | "none"), ``time_limit``
(s, whole stack), ``accuracy`` (the fallback's), and the dual settings ``gap_tol``, ``max_iter``.
"""

from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np

from hccbench.controller import Controller, Policy, TaskPrediction
from hccbench.controllers.hcc_sf import AugmentedPolicy, StateFeedbackPolicy, _json
from hccbench.errors import UsageError
from hccbench.hcc import riccati_dual as rd
from hccbench.hcc import sf
from hccbench.sim import BatchPolicy

if TYPE_CHECKING:
    from hccbench.conic import SDPSolver
    from hccbench.scenario import Scenario

FALLBACKS = ("sdp", "none")


class HCCFast(Controller):
    """HCC, per-stage covariance formulation (docs/method.md 11) solved by the Riccati dual method."""

    name = "hcc-fast"
    description = "HCC, docs/method.md 11 problem by a Riccati dual method (same optimum as hcc-sf; SDP fallback)"
    uses_sdp = True  # the back-end is the fallback; the harness shares and caches the preparation
    sdp_backend = "fallback"  # --solver does not multiply it (hccbench.registry.backend_use)
    SETTINGS: ClassVar[tuple[str, ...]] = (
        "hierarchy",
        "chance",
        "fallback",
        "accuracy",
        "time_limit",
        "gap_tol",
        "max_iter",
    )

    def __init__(self, **settings: Any):
        bad = [k for k in settings if k not in self.SETTINGS]
        if bad:
            raise UsageError(f"controller 'hcc-fast': unknown setting '{bad[0]}' (valid: {', '.join(self.SETTINGS)})")
        ch = settings.get("chance")
        if ch is not None and ch not in ("lmax", "trace", "off"):
            raise UsageError(f"controller 'hcc-fast': chance '{ch}' is not one of lmax, trace, off")
        fb = settings.get("fallback", "sdp")
        if fb not in FALLBACKS:
            raise UsageError(f"controller 'hcc-fast': fallback '{fb}' is not one of {', '.join(FALLBACKS)}")
        h = settings.get("hierarchy")
        if h is not None and h not in ("auto", "state", "noise"):
            raise UsageError(f"controller 'hcc-fast': hierarchy '{h}' is not one of auto, state, noise")
        for key in ("time_limit", "gap_tol"):
            v = settings.get(key)
            if v is not None and (isinstance(v, bool) or not isinstance(v, int | float) or v <= 0):
                raise UsageError(f"controller 'hcc-fast': {key} must be a positive number, got {v!r}")
        mi = settings.get("max_iter")
        if mi is not None and (isinstance(mi, bool) or not isinstance(mi, int) or mi < 1):
            raise UsageError(f"controller 'hcc-fast': max_iter must be a positive integer, got {mi!r}")
        super().__init__(**settings)

    def _hierarchy(self, scenario: Scenario) -> str:
        from hccbench.hcc.sf import resolve_hierarchy

        return resolve_hierarchy(self.settings.get("hierarchy"), scenario.stack.hcc.get("hierarchy"), "hcc-fast")

    def prepare(self, scenario: Scenario, solver: SDPSolver | None = None) -> Policy:
        """Solve the stack by the dual method and build the policy; failures are a status, never raised."""
        from hccbench.conic import make_solver

        hierarchy = self._hierarchy(scenario)
        base: dict[str, Any] = {"formulation": "hcc-sf", "method": rd.DUAL, "hierarchy": hierarchy}
        fallback = None
        if self.settings.get("fallback", "sdp") == "sdp":
            fallback = solver if solver is not None else make_solver("clarabel")
        if self.settings.get("chance") is not None:
            scenario = dataclasses.replace(
                scenario, stack=scenario.stack.with_overrides(hcc={"chance": self.settings["chance"]})
            )
        dkw = {k: self.settings[k] for k in ("gap_tol", "max_iter") if k in self.settings}
        overrides = {"accuracy": self.settings["accuracy"]} if "accuracy" in self.settings else {}
        try:
            model = sf.linear_model(scenario)
            tasks = sf.tasks_from_scenario(scenario)
            opts = sf.options_from_stack(scenario, **overrides)
            tl = self.settings.get("time_limit")
            dopts = rd.DualOptions(**dkw)
            res = rd.solve_stack(model, tasks, opts, hierarchy, dopts, fallback=fallback, time_limit=tl)
        except (np.linalg.LinAlgError, FloatingPointError, ValueError) as exc:
            msg = f"hcc-fast: {type(exc).__name__}: {exc}".splitlines()[0]
            return Policy(None, status="numerical_error", info={**base, "message": msg}, message=msg)
        info = {
            **base,
            "fallback": None if fallback is None else fallback.spec,
            "options": {k: getattr(opts, k) for k in ("chance", "preserve", "margin")},
            "tasks": [r.info for r in res.tasks],
            **res.info,
        }
        info["total_setup_time"] = sum(r.info.get("build_time", 0.0) for r in res.tasks)
        info["total_solve_time"] = sum(r.info.get("solve_time", 0.0) for r in res.tasks)
        if res.status != "ok" or res.loop is None:
            return Policy(None, status=res.status, info=_json(info), message=res.message)
        predictions = {}
        for i, tk in enumerate(scenario.stack.tasks):
            G = model.G[i]
            mean = model.h_ref[i] + np.einsum("tdx,tx->td", G, res.mean)
            cov = np.einsum("tdx,txy,tey->tde", G, res.Sigma, G)
            predictions[tk.name] = TaskPrediction(mean, 0.5 * (cov + np.swapaxes(cov, 1, 2)))
        prev = res.tasks[-2].loop if len(res.tasks) > 1 else None
        if hierarchy == "state" or prev is None:
            policy: BatchPolicy = StateFeedbackPolicy(scenario.X_ref, scenario.U_ref, res.loop.H, res.loop.v)
        else:
            policy = AugmentedPolicy(scenario.X_ref, scenario.U_ref, res.loop, prev, model)
        msgs = "; ".join(f"{r.name}: {r.message}" for r in res.tasks if r.message)
        return Policy(policy, status="ok", predictions=predictions, info=_json(info), message=msgs)
