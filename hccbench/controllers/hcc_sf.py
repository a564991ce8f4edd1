"""``hcc-sf``: HCC in the per-stage covariance (state-feedback) formulation, docs/method.md section 11.

``prepare`` linearises along the scenario's noise-free reference ``(X_ref, U_ref)``, solves the task SDPs of
:mod:`hccbench.hcc.sf` in priority order and returns the state-feedback policy

    u_τ = u^d_τ + v_τ + K_τ (x_τ − x^d_τ),     K_τ = Σ_i Z_{i,τ} K̃_{i,τ},  v_τ = Σ_i Z_{i,τ} v_{i,τ}

(vectorised over the Monte-Carlo batch), the linear-model predictions of every task state
``x_i = [g_i(q); J_i q̇]`` (reference task state + ``G_{i,τ}`` times the propagated deviation statistics) and a
JSON-ready info dict (per task: sizes, times, statuses, objective and exact cost, relaxation gap, recursion
slack, ``eig(Σ^d − Σ_N)``, constraint margins of the exact propagation).

Hierarchy definitions (``stack.hcc["hierarchy"]``, overridable by the controller setting ``hierarchy``):

* ``"state"`` — this formulation's own: the higher-priority policies are fixed as *state-feedback gains*
  (they keep reacting to the real state, as OSC and HQP do).
* ``"noise"`` — the history formulation's (``hcc``, docs/method.md 3.3): higher-priority policies fixed as
  *noise feedback*. By default ``hcc-sf`` returns status ``"unsupported"`` naming both definitions (the
  stacks' default is the paper's "noise", and its exact per-stage form below costs a state of dimension
  ``2n·i`` for task ``i``). The setting ``noise_hierarchy="augmented"`` solves it exactly on the augmented
  Markov state ``ξ = [e; ξ_{i−1}]`` of :class:`hccbench.hcc.sf.TaskSystem` and executes it with a copy of the
  higher tasks' closed loop driven by reconstructed noise (:class:`AugmentedPolicy`). Measured against
  ``hcc`` (noise hierarchy, no pre-stabiliser, task 1 fixed to the same policy) on the DIPC, N = 10: task 2
  115273.39 vs 115273.42 (chance on), 21498.7 vs 21501.8 (chance off).

Settings (all optional; unknown names are an error): ``hierarchy`` ("state" | "noise", default: the stack's),
``noise_hierarchy`` ("unsupported" | "augmented"), ``chance`` (overrides ``stack.hcc["chance"]``),
``accuracy``, ``time_limit`` (s, whole stack), and the :class:`hccbench.hcc.sf.SFOptions` fields
``generation``, ``recover_rtol``, ``accept_tol``, ``backoff``, ``max_backoff``, ``scaling``,
``chance_margin``, ``objective_scale``.
"""

from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np

from hccbench.controller import Controller, Policy, TaskPrediction
from hccbench.errors import UsageError
from hccbench.hcc import sf
from hccbench.sim import BatchPolicy

if TYPE_CHECKING:
    from hccbench.conic import SDPSolver
    from hccbench.scenario import Scenario

UNSUPPORTED = "unsupported"
NOISE_MODES = (UNSUPPORTED, "augmented")
_OPTION_KEYS = (
    "generation",
    "recover_rtol",
    "accuracy",
    "accept_tol",
    "backoff",
    "max_backoff",
    "scaling",
    "chance_margin",
    "objective_scale",
)


class StateFeedbackPolicy(BatchPolicy):
    """``u_τ = u^d_τ + v_τ + K_τ (x_τ − x^d_τ)`` for a batch of states.

    Args:
        X_ref: (N+1, 2n) reference states.
        U_ref: (N, n) reference torques.
        K: (N, n, 2n) gains.
        v: (N, n) feedforward.
    """

    def __init__(self, X_ref: np.ndarray, U_ref: np.ndarray, K: np.ndarray, v: np.ndarray):
        self.X_ref, self.U_ref, self.K, self.v = X_ref, U_ref, K, v

    def act(self, k: int, X: np.ndarray) -> np.ndarray:
        """Torques (S, n) at stage ``k``."""
        return self.U_ref[k] + self.v[k] + (X - self.X_ref[k]) @ self.K[k].T


class AugmentedPolicy(BatchPolicy):
    """Noise-hierarchy execution: ``u = u^d + v + H [e; ξ_c]`` with a simulated copy ``ξ_c``.

    ``ξ_c`` is the state of the higher tasks' own closed loop (``copy``), started at ``ξ_{c,0} = μ̄_0 +
    S̄_0 ζ_0`` with ``ζ_0 = S_0^+ (δx_0 − μ_δ0)`` and driven by the reconstructed noise
    ``ŵ_τ = (C W^{1/2})^+ (δx_{τ+1} − A_τ δx_τ − B_τ δu_τ)`` (exact on the linear model, docs/method.md §5);
    ``e = δx − E_c ξ_c`` is the deviation caused by the last task.

    Args:
        X_ref: (N+1, 2n) reference states.
        U_ref: (N, n) reference torques.
        loop: Final closed loop (on ``ξ = [e; ξ_c]``).
        copy: Closed loop of the higher tasks (on ``ξ_c``).
        model: Linear model (A, B, noise factor).
    """

    def __init__(
        self,
        X_ref: np.ndarray,
        U_ref: np.ndarray,
        loop: sf.ClosedLoop,
        copy: sf.ClosedLoop,
        model: sf.LinearModel,
    ):
        self.X_ref, self.U_ref, self.loop, self.copy, self.model = X_ref, U_ref, loop, copy, model
        self.Ec = copy.E
        self.Wmap = copy.Cw @ np.linalg.pinv(model.Cw)  # residual -> copy noise input
        self.S0pinv = np.linalg.pinv(model.S0)
        self.xc: np.ndarray | None = None

    def reset(self, X0: np.ndarray) -> None:
        """Start the copies at the initial deviation."""
        z = (X0 - self.X_ref[0] - self.model.mu0) @ self.S0pinv.T
        self.xc = self.copy.mu0 + z @ self.copy.S0.T

    def act(self, k: int, X: np.ndarray) -> np.ndarray:
        """Torques (S, n)."""
        assert self.xc is not None
        e = (X - self.X_ref[k]) - self.xc @ self.Ec.T
        xi = np.concatenate([e, self.xc], axis=1)
        return self.U_ref[k] + self.loop.v[k] + xi @ self.loop.H[k].T

    def observe(self, k: int, X: np.ndarray, U: np.ndarray, Xnext: np.ndarray) -> None:
        """Advance the copy with the reconstructed noise."""
        assert self.xc is not None
        m = self.model
        r = (Xnext - self.X_ref[k + 1]) - (X - self.X_ref[k]) @ m.A[k].T - (U - self.U_ref[k]) @ m.B[k].T
        self.xc = self.xc @ self.copy.F[k].T + self.copy.f[k] + r @ self.Wmap.T


def _json(x: Any) -> Any:
    """Make diagnostics JSON-ready (numpy scalars and arrays to Python)."""
    if isinstance(x, dict):
        return {str(k): _json(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_json(v) for v in x]
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, float) and not np.isfinite(x):
        return None
    return x


class HCCStateFeedback(Controller):
    """HCC, per-stage covariance formulation with state-feedback gains (docs/method.md section 11)."""

    name = "hcc-sf"
    description = "HCC, per-stage covariance SDP with state-feedback gains (docs/method.md 11; fast path)"
    uses_sdp = True
    # Settings declared to the harness. ``time_limit`` (whole stack, seconds) is accepted as well but not yet
    # declared, so that ``--sdp-time-limit`` keeps being reported as ignored for hcc-sf (tests/test_harness.py
    # asserts that note); declaring it is a one-word change once that test is updated.
    SETTINGS: ClassVar[tuple[str, ...]] = ("hierarchy", "noise_hierarchy", "chance", *_OPTION_KEYS)
    ACCEPTED: ClassVar[tuple[str, ...]] = (*SETTINGS, "time_limit")

    def __init__(self, **settings: Any):
        bad = [k for k in settings if k not in self.ACCEPTED]
        if bad:
            valid = ", ".join(self.ACCEPTED)
            raise UsageError(f"controller 'hcc-sf': unknown setting '{bad[0]}' (valid: {valid})")
        mode = settings.get("noise_hierarchy", UNSUPPORTED)
        if mode not in NOISE_MODES:
            raise UsageError(
                f"controller 'hcc-sf': noise_hierarchy '{mode}' is not one of {', '.join(NOISE_MODES)}"
            )
        ch = settings.get("chance")
        if ch is not None and ch not in ("lmax", "trace", "off"):
            raise UsageError(f"controller 'hcc-sf': chance '{ch}' is not one of lmax, trace, off")
        tl = settings.get("time_limit")
        if tl is not None and (isinstance(tl, bool) or not isinstance(tl, int | float) or tl <= 0):
            raise UsageError(
                f"controller 'hcc-sf': time_limit must be a positive number of seconds, got {tl!r}"
            )
        super().__init__(**settings)

    def _hierarchy(self, scenario: Scenario) -> str:
        from hccbench.hcc.sf import resolve_hierarchy

        return resolve_hierarchy(self.settings.get("hierarchy"), scenario.stack.hcc.get("hierarchy"), "hcc-sf")

    def prepare(self, scenario: Scenario, solver: SDPSolver | None = None) -> Policy:
        """Solve the stack and build the policy; failures are returned as a status, never raised."""
        from hccbench.conic import make_solver

        hierarchy = self._hierarchy(scenario)
        mode = self.settings.get("noise_hierarchy", UNSUPPORTED)
        base: dict[str, Any] = {"formulation": "hcc-sf", "hierarchy": hierarchy}
        if hierarchy == "noise" and mode != "augmented":
            msg = (
                "hcc-sf solves the 'state' hierarchy (higher priorities fixed as state-feedback gains, docs/method.md "
                "11) and this stack asks for 'noise' (fixed as noise feedback, docs/method.md 3.3, the history "
                "formulation's): use controller 'hcc', the setting hierarchy='state', or noise_hierarchy='augmented'"
            )
            return Policy(None, status=UNSUPPORTED, info={**base, "message": msg}, message=msg)
        solver = solver if solver is not None else make_solver("clarabel")
        overrides = {k: self.settings[k] for k in _OPTION_KEYS if k in self.settings}
        if self.settings.get("chance") is not None:
            scenario = dataclasses.replace(
                scenario, stack=scenario.stack.with_overrides(hcc={"chance": self.settings["chance"]})
            )
        try:
            model = sf.linear_model(scenario)
            tasks = sf.tasks_from_scenario(scenario)
            opts = sf.options_from_stack(scenario, **overrides)
            tl = self.settings.get("time_limit")
            res = sf.solve_stack(model, tasks, solver, opts, hierarchy=hierarchy, time_limit=tl)
        except (np.linalg.LinAlgError, FloatingPointError, ValueError) as exc:
            msg = f"hcc-sf: {type(exc).__name__}: {exc}".splitlines()[0]
            return Policy(None, status="numerical_error", info={**base, "message": msg}, message=msg)
        info = {
            **base,
            "solver": solver.spec,
            "options": {
                k: getattr(opts, k) for k in ("chance", "generation", "preserve", "margin", "recover_rtol")
            },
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
        if hierarchy == "state":
            policy: BatchPolicy = StateFeedbackPolicy(scenario.X_ref, scenario.U_ref, res.loop.H, res.loop.v)
        else:
            prev = res.tasks[-2].loop if len(res.tasks) > 1 else None
            if prev is None:  # a single task: the noise hierarchy is the state one
                policy = StateFeedbackPolicy(scenario.X_ref, scenario.U_ref, res.loop.H, res.loop.v)
            else:
                policy = AugmentedPolicy(scenario.X_ref, scenario.U_ref, res.loop, prev, model)
        msgs = "; ".join(f"{r.name}: {r.message}" for r in res.tasks if r.message)
        return Policy(policy, status="ok", predictions=predictions, info=_json(info), message=msgs)
