"""HCC controller plugin (docs/method.md sections 3-5): solve the task SDPs offline, execute step by step.

``prepare`` linearises the plant along the scenario's reference (``X_ref``/``U_ref``), solves the stack with
:func:`hccbench.hcc.sdp.solve_stack`, and returns a batch policy in one of two realisations:

* ``"reconstruction"`` (docs/method.md §5 steps 1-4, the paper's P-38): ``ζ̂_0 = S_0^+(δx_0 − μ_δ0)``,
  ``δu_τ = K_τ δx_τ + k_τ + Σ_{s≤τ} 𝐋(τ,s) ζ̂_s`` (``K = K^pre`` and ``𝐋 = Σ_i 𝒵_i 𝐋_i`` for the noise
  hierarchy), ``e_τ = δx_{τ+1} − A_τ δx_τ − B_τ δu_τ``, ``ζ̂_{τ+1} = W^{1/2,+} C^+ e_τ``;
* ``"markov"``: ``δu_τ = K^M_τ δx_τ + k^M_τ`` with ``K^M_τ = Cov(δu_τ, δx_τ) Cov(δx_τ)^+``.

Both are linear algebra on the whole batch ``X`` (S, 2n).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np

from hccbench.controller import Controller, Policy
from hccbench.errors import UsageError
from hccbench.sim import BatchPolicy

if TYPE_CHECKING:
    from hccbench.conic import SDPSolver
    from hccbench.hcc.lifting import HCCModel
    from hccbench.hcc.sdp import HCCSolution
    from hccbench.scenario import Scenario

EXECUTIONS = ("reconstruction", "markov")
CHANCE_STARTS = ("none", "predict")
DEFAULT_CHANCE_START = "predict"  # measured: DIPC N = 30 Clarabel 24.7 s -> 10.0 s (3+2 -> 1+1 rounds)


class HCCPolicy(BatchPolicy):
    """Batch execution of a solved HCC stack on any plant (nonlinear or linear).

    Args:
        model: The linear model (reference, ``A_τ``, ``B_τ``, ``C``, ``W^{1/2}``, ``S_0``).
        solution: The solved stack (its closed loop is executed).
        execution: ``"reconstruction"`` or ``"markov"``.
    """

    def __init__(self, model: HCCModel, solution: HCCSolution, execution: str = "reconstruction"):
        if execution not in EXECUTIONS:
            raise UsageError(f"execution '{execution}' is not one of {', '.join(EXECUTIONS)}")
        self.model, self.execution = model, execution
        N, n = model.N, model.n
        self.r_t = model.r_t
        if execution == "markov":
            self.K, self.k = solution.markov_gains()
            self.L = None
        else:
            self.K = solution.feedback_gain().copy()
            self.k = solution.feedforward().copy()
            Lz = solution.disturbance_feedback()
            self.L = [Lz[t * n : (t + 1) * n, : self.r_t[t]].copy() for t in range(N)]
        self.S0_pinv = np.linalg.pinv(model.S0)
        # ζ̂_{τ+1} = W^{1/2,+} C^+ e_τ
        self.recon = np.linalg.pinv(model.Wh) @ np.linalg.pinv(model.C)
        self.zeta: np.ndarray | None = None
        self.dx: np.ndarray | None = None

    def reset(self, X0: np.ndarray) -> None:
        """Start a batch: clear the reconstructed noise ``ζ̂`` (S, r)."""
        self.zeta = np.zeros((X0.shape[0], self.model.r))

    def act(self, k: int, X: np.ndarray) -> np.ndarray:
        """Torques ``u^d_k + δu_k`` (S, n) for the states ``X`` (S, 2n) at stage ``k``."""
        m = self.model
        if not 0 <= k < m.N:
            raise UsageError(f"stage {k} is outside the HCC horizon 0..{m.N - 1}")
        dx = X - m.x_ref[k]
        du = dx @ self.K[k].T + self.k[k]
        if self.L is not None:
            if self.zeta is None or self.zeta.shape[0] != X.shape[0]:
                self.reset(X)
            assert self.zeta is not None
            if k == 0:
                self.zeta[:, : m.r0] = (dx - m.mu0) @ self.S0_pinv.T
            du = du + self.zeta[:, : self.r_t[k]] @ self.L[k].T
        return m.u_ref[k] + du

    def observe(self, k: int, X: np.ndarray, U: np.ndarray, Xnext: np.ndarray) -> None:
        """Disturbance reconstruction ``e_k = δx_{k+1} − A_k δx_k − B_k δu_k`` (with the applied torques)."""
        if self.L is None or self.zeta is None:
            return
        m = self.model
        e = (Xnext - m.x_ref[k + 1]) - (X - m.x_ref[k]) @ m.A[k].T - (U - m.u_ref[k]) @ m.B[k].T
        self.zeta[:, self.r_t[k] : self.r_t[k + 1]] = e @ self.recon.T


def _check_settings(name: str, settings: dict[str, Any], valid: tuple[str, ...]) -> None:
    from hccbench.conic import ACCURACY_LEVELS

    for key in settings:
        if key not in valid:
            raise UsageError(f"controller '{name}' has no setting '{key}' (valid: {', '.join(valid)})")
    ex = settings.get("execution")
    if ex is not None and ex not in EXECUTIONS:
        raise UsageError(f"controller '{name}': execution '{ex}' is not one of {', '.join(EXECUTIONS)}")
    acc = settings.get("accuracy")
    if acc is not None and acc not in ACCURACY_LEVELS:
        raise UsageError(f"controller '{name}': accuracy '{acc}' is not one of {', '.join(ACCURACY_LEVELS)}")
    ch = settings.get("chance")
    if ch is not None and ch not in ("lmax", "trace", "off"):
        raise UsageError(f"controller '{name}': chance '{ch}' is not one of lmax, trace, off")
    tl = settings.get("time_limit")
    if tl is not None and (isinstance(tl, bool) or not isinstance(tl, int | float) or tl <= 0):
        raise UsageError(f"controller '{name}': time_limit must be a positive number of seconds, got {tl!r}")


def _default_solver(solver: SDPSolver | None) -> SDPSolver:
    if solver is not None:
        return solver
    from hccbench.conic import make_solver

    return make_solver("clarabel")


class HCC(Controller):
    """Hierarchical covariance control: per-task covariance-steering SDPs in null spaces (the paper's HCC).

    Settings: ``execution`` (``reconstruction``/``markov``, default ``stack.hcc["execution"]``),
    ``accuracy`` (``low``/``default``/``high``), ``time_limit`` (s, whole stack), ``chance``
    (``lmax``/``trace``/``off``, overrides ``stack.hcc["chance"]``), ``chance_start`` (``none``/``predict``:
    constraint generation starts from no chance stage, or from the stages whose multipliers are positive in the
    per-stage dual solve of :func:`hccbench.hcc.riccati_dual.predict_active_stages`; speed only, the
    generation still checks every stage), ``warm_start`` (bool, default true: warm-start the generation rounds
    on back-ends that support it, SCS). The horizon is the stack's.
    """

    name = "hcc"
    description = "Hierarchical covariance control (history feedback SDP per task, null-space projection)"
    uses_sdp = True
    SETTINGS: ClassVar[tuple[str, ...]] = (
        "execution",
        "accuracy",
        "time_limit",
        "chance",
        "chance_start",
        "warm_start",
    )

    def __init__(self, **settings: Any):
        _check_settings(self.name, settings, self.SETTINGS)
        cs = settings.get("chance_start")
        if cs is not None and cs not in CHANCE_STARTS:
            raise UsageError(f"controller '{self.name}': chance_start '{cs}' is not one of {', '.join(CHANCE_STARTS)}")
        ws = settings.get("warm_start")
        if ws is not None and not isinstance(ws, bool):
            raise UsageError(f"controller '{self.name}': warm_start must be true or false, got {ws!r}")
        super().__init__(**settings)

    def _options(self) -> dict[str, Any]:
        ch = self.settings.get("chance")
        out: dict[str, Any] = {"chance": ch} if ch is not None else {}
        if "warm_start" in self.settings:
            out["warm_start"] = bool(self.settings["warm_start"])
        return out

    def _chance_start(self, scenario: Scenario) -> dict[str, Any]:
        """Predicted initial chance stages (``chance_start="predict"``), with its time; {} otherwise."""
        import time

        mode = self.settings.get("chance_start", DEFAULT_CHANCE_START)
        chance = self.settings.get("chance") or scenario.stack.hcc.get("chance", "lmax")
        if mode != "predict" or chance == "off":
            return {}
        from hccbench.hcc.riccati_dual import predict_active_stages

        h = scenario.stack.hcc.get("hierarchy", "auto")
        t0 = time.perf_counter()
        try:
            stages = predict_active_stages(scenario, hierarchy="noise" if h in ("auto", "noise") else "state")
        except Exception:  # noqa: BLE001 - a failed prediction only costs generation rounds, never the solve
            return {}
        return {"stages": stages, "time": time.perf_counter() - t0}

    def _execution(self, scenario: Scenario) -> str:
        return str(self.settings.get("execution") or scenario.stack.hcc.get("execution", "reconstruction"))

    def _solve(self, model: HCCModel, scenario: Scenario, solver: SDPSolver) -> HCCSolution:
        from hccbench.hcc import torque
        from hccbench.hcc.sdp import solve_stack

        options = self._options()
        pred = self._chance_start(scenario)
        if pred:
            options["chance_start"] = pred["stages"]
        sol = solve_stack(
            model,
            scenario.stack,
            solver,
            accuracy=str(self.settings.get("accuracy", "default")),
            time_limit=self.settings.get("time_limit"),
            options=options,
            torque_limits=torque.from_scenario(scenario, model.u_ref),  # input chance constraints (issue 7)
        )
        if pred:
            sol.info["chance_start"] = {"mode": "predict", "time": pred["time"], "stages": pred["stages"]}
        return sol

    def prepare(self, scenario: Scenario, solver: SDPSolver | None = None) -> Policy:
        """Linearise, solve the stack, and return the executable policy (or a failure status)."""
        from hccbench.hcc.lifting import build_model

        solver = _default_solver(solver)
        execution = self._execution(scenario)
        model = build_model(scenario)
        sol = self._solve(model, scenario, solver)
        info = dict(sol.info)
        info["execution"] = execution
        info["controller"] = self.name
        if not sol.ok:
            return Policy(None, status=sol.status, info=info, message=sol.message)
        return Policy(HCCPolicy(model, sol, execution), "ok", predictions=sol.predictions(), info=info)
