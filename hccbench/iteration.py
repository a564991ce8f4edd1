"""Iterative HCC: re-linearise about the closed-loop mean and correct the bounds by the measured model error.

HCC's terminal-covariance and chance constraints hold on the linear model (S-2) along the linearisation
trajectory; on the nonlinear plant the task covariance exceeds them (docs/method.md §5, §10). This module closes the
loop between the SDP and the nonlinear plant (docs/promise.md has the derivation and the measurements):

for ``k = 0, 1, …`` (at most ``iterations`` solves)

1. solve the base formulation (``hcc`` history feedback, or the per-stage state-feedback problem by ``hcc-sf``'s
   SDP or ``hcc-fast``'s Riccati dual) on the linear model along the trajectory ``(X̄_k, Ū_k)`` (``k = 0``: the
   scenario's noise-free reference) with terminal bounds ``Σ^d_{i,k}``, chance radii ``ε_{i,k}`` and terminal
   mean targets ``μ^d_{i,k}``; the feedforward 𝐯 of (S-6)/(S-10) steers the mean from the trajectory to the
   targets; optionally with a residual null-space level (:func:`null_level_task`) and a chance constraint at
   ``τ = N`` (``terminal_chance``);
2. run it on the nonlinear plant with the *iteration* noise bank (seed ``seed``, never an evaluation bank):
   the promise-kept ratio ``ρ_{i,k} = λ_max(Σ̂_{i,N}, Σ^d_i)`` (against the ORIGINAL bound), the model error of
   the terminal covariance ``E_{i,k} = Σ̂_{i,N} − Σ^pred_{i,N}`` and of the mean ``d_{i,k} = μ̂_{i,N} − μ^pred_{i,N}``,
   the empirical chance levels;
3. stop when every ``ρ_{i,k} ≤ accept`` (the promise is kept on the iteration bank), when the worst ratio
   ``max_i ρ_{i,k}`` did not improve on the best so far by a relative ``tol``, or after ``iterations`` solves;
4. otherwise build iterate ``k+1``:

   * re-linearisation (``relinearize``): the closed-loop Monte-Carlo mean ``(X̂, Û)`` is tracked noise-free,
     ``x_{τ+1} = F(x_τ, Û_τ + K_τ (x_τ − X̂_τ))`` from ``x̄_0 = [μ_q0; 0]`` with a TV-LQR tracking gain ``K``
     (:func:`tracking_gain`; an open-loop replay of ``Û`` diverges on the unstable DIPC, 72 rad/s off the
     mean at N = 30); the new trajectory satisfies the discrete map exactly, so the affine residual of (S-2)
     stays zero;
   * bound correction (``correction``): ``"empirical"``: ``Σ^d_{i,k+1} = Σ^d_i ⊖ (E_{i,k} + (1 − γ) Σ^d_i)``
     (:func:`hccbench.hcc.curvature.tightened_bound`, i.e. ``γ Σ^d − E`` kept PD); ``"curvature"``: ``E_{i,k}``
     is the second-order term ``½[tr(H_a Σ_q H_b Σ_q)]`` of :mod:`hccbench.hcc.curvature` at the iterate's
     predicted terminal joint covariance (no Monte-Carlo in the correction); ``"none"``: bounds stay. Off by
     default (measured harmful, docs/promise.md): ``mean_correction`` moves the mean targets by ``−d_{i,k}``
     (empirical) or ``−½ tr(H_a Σ_q)`` (curvature); ``chance_correction`` shrinks the chance radius
     ``ε_{i,k+1} = ε_{i,k} · min(1, ε_i / q̂_i)`` (``q̂_i`` the worst empirical η-quantile of
     ``‖x_{i,τ} − μ̂_{i,τ}‖`` over the constrained stages);
   * a corrected solve that fails (e.g. a bound below the last step's noise floor) is retried with the
     correction halved (``backtracks`` times).

The returned iterate is the first one whose ratios are all ``≤ accept``, else the one with the smallest worst
ratio. Every iterate keeps its rollouts on the iteration bank, so that the reported ratios can be recomputed.
"""

from __future__ import annotations

import hashlib
import json
import math
import time
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING, Any

import numpy as np

from hccbench import registry
from hccbench.controller import TaskPrediction
from hccbench.errors import UsageError
from hccbench.hcc import build
from hccbench.hcc.chance import stack_specs
from hccbench.hcc.config import EXECUTIONS
from hccbench.hcc.config import chance_stages as hcc_chance_stages
from hccbench.hcc.curvature import second_order_cov_term, second_order_mean_shift, task_hessians, tightened_bound
from hccbench.hcc.history.lifting import build_model
from hccbench.hcc.history.stack import HistoryOptions, solution_report, solve_stack
from hccbench.hcc.report import SolveReport
from hccbench.hcc.riccati import propagate, tvlqr_gain
from hccbench.metrics import largest_generalized_eig, unbiased_covariance
from hccbench.policies import HistoryPolicy, StateFeedbackPolicy
from hccbench.robot import TaskMapSpec
from hccbench.sim import BatchPolicy, Plant, Rollouts, linearize, rollout
from hccbench.taskfile import TaskSpec

if TYPE_CHECKING:
    from hccbench.conic import SDPSolver
    from hccbench.scenario import Scenario

BASES = ("hcc", "hcc-sf", "hcc-fast")
CORRECTIONS = ("none", "empirical", "curvature")
TERMINAL_CHANCE = ("stack", "on", "off", "auto")
ITERATION_SEED = 7_919_000  # default seed of the iteration noise bank (evaluation banks use small seeds)


# ================================================================================================ settings
@dataclass(frozen=True)
class IterSettings:
    """Settings of the iteration (validated by :meth:`check`); the defaults are the default configuration.

    Attributes:
        base: ``"hcc"`` (history feedback, docs/method.md §3), ``"hcc-sf"`` (per-stage SDP, state feedback, §11) or
            ``"hcc-fast"`` (the same per-stage problem by the Riccati dual method).
        execution: ``hcc`` only: ``"reconstruction"`` or ``"markov"`` (docs/method.md §5).
        iterations: Maximum number of SDP solves (1: the base formulation, nothing iterated).
        relinearize: Re-linearise about the tracked closed-loop mean between iterates.
        correction: ``"empirical"``, ``"curvature"`` or ``"none"`` (module docstring).
        gamma: Aim of the corrected terminal bound (``γ Σ^d − E``), leaves room for Monte-Carlo noise.
        accept: Stop as soon as every promise-kept ratio on the iteration bank is at most this.
        tol: Relative improvement of the worst ratio below which the iteration stops.
        floor: Smallest fraction of ``Σ^d`` a corrected bound may shrink to, per direction.
        mean_correction: Move the terminal mean targets by the measured (or second-order) mean error.
        chance_correction: With ``"empirical"``: also shrink the chance radii by the measured η-quantile (off by
            default: measured to destabilise the DIPC solution, docs/promise.md).
        null_level: Weight ``w`` of a residual null-space level (:func:`null_level_task`): an extra lowest-
            priority joint-space task with ``R_x = diag(0, w I)`` on the joint velocities, solved in the null
            space of every task (0: off; skipped where no null space is left, e.g. the DIPC).
        terminal_chance: Chance constraint at ``τ = N`` too (docs/method.md 8.1 leaves the terminal velocities
            free): ``"stack"`` (the stack's ``[hcc] terminal_chance``), ``"on"``, ``"off"``, or ``"auto"`` (on;
            off again when the first solve fails with it).
        backtracks: Retries of a failed corrected solve with the correction halved (see :func:`iterate`).
        samples: Monte-Carlo runs of the iteration bank.
        seed: Seed of the iteration bank (keep it apart from the evaluation seeds).
        hcc: Overrides of the stack's ``[hcc]`` table (e.g. ``terminal_chance``).
        accuracy: SDP accuracy level.
        time_limit: Seconds per base solve (None: none).
        base_settings: Settings of the ``hcc-sf``/``hcc-fast`` controller (e.g. ``accuracy``).
    """

    base: str = "hcc-fast"
    execution: str = "markov"
    iterations: int = 4
    relinearize: bool = True
    correction: str = "empirical"
    gamma: float = 0.95
    accept: float = 0.95
    tol: float = 0.02
    floor: float = 0.05
    chance_correction: bool = False
    mean_correction: bool = False
    null_level: float = 1.0
    terminal_chance: str = "auto"
    backtracks: int = 2
    samples: int = 1000
    seed: int = ITERATION_SEED
    hcc: dict[str, Any] = field(default_factory=dict)
    accuracy: str = "default"
    time_limit: float | None = None
    base_settings: dict[str, Any] = field(default_factory=dict)

    def check(self) -> IterSettings:
        """Raise :class:`UsageError` naming a bad value and the valid ones; return self."""
        if self.base not in BASES:
            raise UsageError(f"base '{self.base}' is not one of {', '.join(BASES)}")
        if self.execution not in EXECUTIONS:
            raise UsageError(f"execution '{self.execution}' is not one of {', '.join(EXECUTIONS)}")
        if self.correction not in CORRECTIONS:
            raise UsageError(f"correction '{self.correction}' is not one of {', '.join(CORRECTIONS)}")
        if isinstance(self.iterations, bool) or not isinstance(self.iterations, int) or self.iterations < 1:
            raise UsageError(f"iterations must be an integer >= 1, got {self.iterations!r}")
        if isinstance(self.samples, bool) or not isinstance(self.samples, int) or self.samples < 10:
            raise UsageError(f"samples must be an integer >= 10, got {self.samples!r}")
        for key in ("gamma", "accept", "floor"):
            v = getattr(self, key)
            if not isinstance(v, int | float) or isinstance(v, bool) or not 0.0 < float(v) <= 10.0:
                raise UsageError(f"{key} must be a number in (0, 10], got {v!r}")
        if self.terminal_chance not in TERMINAL_CHANCE:
            raise UsageError(f"terminal_chance '{self.terminal_chance}' is not one of {', '.join(TERMINAL_CHANCE)}")
        if isinstance(self.backtracks, bool) or not isinstance(self.backtracks, int) or self.backtracks < 0:
            raise UsageError(f"backtracks must be an integer >= 0, got {self.backtracks!r}")
        if isinstance(self.null_level, bool) or not isinstance(self.null_level, int | float) or self.null_level < 0:
            raise UsageError(f"null_level must be a number >= 0, got {self.null_level!r}")
        if not 0.0 <= float(self.tol) < 1.0:
            raise UsageError(f"tol must be in [0, 1), got {self.tol!r}")
        return self


# ================================================================================================ pieces
def tracking_rollout(
    plant: Plant, x0: np.ndarray, X_track: np.ndarray, U_ff: np.ndarray, K: np.ndarray | None
) -> tuple[np.ndarray, np.ndarray]:
    """Noise-free rollout of ``x_{τ+1} = F(x_τ, u_τ)``, ``u_τ = Û_τ + K_τ (x_τ − X̂_τ)`` (K None: open loop).

    Args:
        plant: Discrete plant ``F``.
        x0: Initial state (2n,).
        X_track: (N+1, 2n) states to track (the closed-loop Monte-Carlo mean).
        U_ff: (N, n) feedforward torques (the closed-loop mean torques).
        K: (N, n, 2n) tracking gain or None.

    Returns:
        ``(X (N+1, 2n), U (N, n))`` with ``X[τ+1] = F(X[τ], U[τ])`` exactly (up to round-off).
    """
    N = U_ff.shape[0]
    X = np.empty((N + 1, x0.shape[0]))
    U = np.empty_like(U_ff)
    X[0] = x0
    for t in range(N):
        U[t] = U_ff[t] + (K[t] @ (X[t] - X_track[t]) if K is not None else 0.0)
        X[t + 1] = plant.step(X[t], U[t])
    return X, U


TRACK_Q, TRACK_R = 1e2, 1e-2  # TV-LQR weights of the tracking gain (state, torque), see tracking_gain


def tracking_gain(plant: Plant, X: np.ndarray, U: np.ndarray) -> np.ndarray:
    """TV-LQR tracking gain of the re-linearisation (``Q = 10² I``, ``R = 10⁻² I``, current linearisation).

    Not the policy's own gain: the Monte-Carlo mean torque of an affine policy ``u = ū + K(x − x̄)`` is
    ``Û = ū + K(X̂ − x̄)`` exactly, so tracking ``(X̂, Û)`` with that same ``K`` reproduces the policy's
    noise-free closed loop, i.e. the old linearisation, to round-off. A different stabilising gain projects
    the (dynamically inconsistent) Monte-Carlo mean onto a trajectory of ``F`` near it instead.
    """
    A, B = linearize(plant, X, U)
    return tvlqr_gain(A, B, TRACK_Q, TRACK_R)


def map_residual(plant: Plant, X: np.ndarray, U: np.ndarray) -> float:
    """``max_τ ‖X[τ+1] − F(X[τ], U[τ])‖_∞``: zero for a trajectory of the discrete map."""
    return float(max(np.abs(X[t + 1] - plant.step(X[t], U[t])).max() for t in range(U.shape[0])))


def closed_loop_mean(ro: Rollouts) -> tuple[np.ndarray, np.ndarray]:
    """Monte-Carlo mean states (N+1, 2n) and torques (N, n) over the runs that did not diverge."""
    keep = ~np.asarray(ro.diverged, dtype=bool)
    if not keep.any():
        raise ValueError("every run of the iteration bank diverged")
    return ro.X[keep].mean(axis=0), ro.U[keep].mean(axis=0)


def base_radii(scenario: Scenario) -> tuple[list[float], list[int], bool]:
    """The scenario's chance radii ``ε_i`` (nested rule), constrained dimensions and whether positions only."""
    specs = stack_specs(scenario.stack)
    return [c.eps for c in specs], [c.dim for c in specs], scenario.stack.hcc.chance_state == "position"


@dataclass
class Measurement:
    """Nonlinear Monte-Carlo statistics of one iterate on the iteration bank.

    Attributes:
        promise: Per task ``λ_max(Σ̂_{i,N}, Σ^d_i)`` (original bounds).
        pred_promise: Per task ``λ_max(Σ^pred_{i,N}, Σ^d_i)`` (the iterate's linear prediction).
        cov: Per task the Monte-Carlo terminal position covariance ``Σ̂_{i,N}``.
        mean: Per task the Monte-Carlo terminal mean position.
        chance: Per task the minimum empirical chance level over the constrained stages.
        quantile: Per task the largest empirical η-quantile of ``‖x_{i,τ} − μ̂_{i,τ}‖`` over those stages.
        diverged: Diverged runs.
    """

    promise: list[float]
    pred_promise: list[float]
    cov: list[np.ndarray]
    mean: list[np.ndarray]
    chance: list[float]
    quantile: list[float]
    diverged: int

    @property
    def worst(self) -> float:
        """``max_i ρ_i`` (inf when undefined)."""
        vals = [v for v in self.promise if math.isfinite(v)]
        return max(vals) if len(vals) == len(self.promise) else math.inf


def chance_stages(scenario: Scenario, hcc: Mapping[str, Any] | None = None) -> list[int]:
    """Stages the chance constraints are imposed on: ``1..N−1`` (and ``N`` with ``terminal_chance``)."""
    h = scenario.stack.hcc if hcc is None else hcc
    return list(hcc_chance_stages(scenario.N, bool(h.get("terminal_chance", False))))


def measure(
    scenario: Scenario,
    ro: Rollouts,
    predictions: dict[str, TaskPrediction],
    stages: list[int] | None = None,
) -> Measurement:
    """Promise-kept ratios, model errors and chance levels of rollouts on the nonlinear plant.

    Args:
        scenario: The ORIGINAL scenario (its bounds, radii and levels are what is measured against).
        ro: Rollouts.
        predictions: Linear-model predictions of the iterate.
        stages: Chance stages (default :func:`chance_stages`).
    """
    st = scenario.stack
    keep = ~np.asarray(ro.diverged, dtype=bool)
    states = scenario.task_states(ro.X[keep])
    radii, _, pos_only = base_radii(scenario)
    stages = chance_stages(scenario) if stages is None else stages
    out = Measurement([], [], [], [], [], [], int((~keep).sum()))
    for i, tk in enumerate(st.tasks):
        d = tk.dim
        xs = states[i]
        if xs.shape[0] < 2:
            out.promise.append(math.inf)
            out.pred_promise.append(math.nan)
            out.cov.append(np.full((d, d), np.nan))
            out.mean.append(np.full(d, np.nan))
            out.chance.append(math.nan)
            out.quantile.append(math.inf)
            continue
        C = unbiased_covariance(xs[:, -1, :d])
        out.cov.append(C)
        out.mean.append(xs[:, -1, :d].mean(axis=0))
        out.promise.append(float(largest_generalized_eig(C, tk.sigma_d)))
        pred = predictions.get(tk.name)
        pc = np.asarray(pred.cov)[-1, :d, :d] if pred is not None else np.full((d, d), np.nan)
        out.pred_promise.append(float(largest_generalized_eig(0.5 * (pc + pc.T), tk.sigma_d)))
        sel = xs[..., :d] if pos_only else xs
        dev = sel - sel.mean(axis=0, keepdims=True)
        r = np.sqrt((dev * dev).sum(axis=-1))[:, stages]  # (S', stages)
        out.chance.append(float((r <= radii[i]).mean(axis=0).min()) if stages else 1.0)
        out.quantile.append(float(np.quantile(r, tk.eta, axis=0).max()) if stages else 0.0)
    return out


# ================================================================================================ base solves
@dataclass
class BaseSolution:
    """One solve of the base formulation on one linearisation.

    Attributes:
        status: ``"ok"`` or the failure status.
        message: Failure reason.
        policy: Batch policy (None on failure).
        predictions: Linear-model task predictions (absolute), per task name.
        joint_mean: (N+1, 2n) predicted mean state (absolute).
        joint_cov: (N+1, 2n, 2n) predicted state covariance.
        gain: (N, n, 2n) Markov state-feedback gain of the closed loop (diagnostics).
        info: JSON-ready diagnostics of the base solve.
        solve_time: Wall seconds of linearisation + SDPs (of the original solve when ``cached``).
        raw: ``hcc`` only: ``(model, HCCSolution)`` (lets a memo re-use the solve for the other execution).
        cached: Whether the solve was taken from a memo (:func:`iterate`'s ``memo``).
        report: The base formulation's typed report (``info`` is its JSON form).
    """

    status: str
    message: str
    policy: BatchPolicy | None
    predictions: dict[str, TaskPrediction]
    joint_mean: np.ndarray | None
    joint_cov: np.ndarray | None
    gain: np.ndarray | None
    info: dict[str, Any]
    solve_time: float
    raw: Any = None
    cached: bool = False
    report: SolveReport | None = None


NULL_LEVEL = "null-space"  # name of the residual null-space level


def residual_null_dim(scenario: Scenario) -> int:
    """``n − Σ_i n_i``: the generic dimension of the null space left by every task (≤ 0: none)."""
    return scenario.robot.n - sum(t.dim for t in scenario.stack.tasks)


def null_level_task(scenario: Scenario, q_goal: np.ndarray, weight: float) -> TaskSpec:
    """The residual null-space level: a joint task on every joint, costed on the joint velocities only.

    ``R_x = diag(0_n, w I_n)`` on ``[q; q̇]``, the lowest priority, so that its torque lies in the dynamically
    consistent null space of every real task (S-7) and its SDP preserves all their bounds (§3.5): it damps the
    joint motion that no task sees (e.g. a light wrist joint the optimum would otherwise spin, docs/promise.md).
    Its terminal bound and chance radius are inactive (``10⁴ I``, ``ε = 10³``); its terminal mean target
    ``q_goal`` must be the terminal joint mean the real tasks produce (:func:`solve_base` computes it), so
    that its mean equality (S-10) holds with zero feedforward.
    """
    n = scenario.robot.n
    Ru = scenario.stack.tasks[-1].Ru
    Rx = np.diag(np.concatenate([np.zeros(n), np.full(n, float(weight))]))
    return TaskSpec(
        NULL_LEVEL,
        TaskMapSpec("joint", joints=tuple(range(n))),
        np.asarray(q_goal, dtype=float).copy(),
        1e4 * np.eye(n),
        0.99,
        1e3,
        Rx,
        Ru,
    )


def linearised_scenario(
    scenario: Scenario,
    X: np.ndarray,
    U: np.ndarray,
    bounds: list[np.ndarray],
    radii: list[float],
    targets: list[np.ndarray],
    hcc: dict[str, Any] | None = None,
    extra: tuple[TaskSpec, ...] = (),
) -> Scenario:
    """The scenario seen by one base solve: linearisation ``(X, U)``, bounds, radii and mean targets.

    The targets are passed as explicit goals (``[hcc] target = "goal"``) so that both formulations constrain
    ``S^pos m_N = μ^d − g(x̄_N)`` (S-10) instead of re-targeting the new trajectory's end point; the goals,
    bounds and radii of this copy are NOT the scenario's (metrics always use the original scenario).
    ``extra`` tasks (the null-space level) are appended at the lowest priority.
    """
    st = scenario.stack
    tasks = tuple(
        replace(t, sigma_d=np.asarray(b, dtype=float), eps=float(e), goal=np.asarray(g, dtype=float))
        for t, b, e, g in zip(st.tasks, bounds, radii, targets, strict=True)
    ) + tuple(extra)
    damping = tuple(st.damping) + (st.damping[-1],) * len(extra) if st.damping else st.damping
    opts = dict(hcc or {})
    opts["target"] = "goal"
    stack = st.with_overrides(tasks=tasks, hcc=opts, damping=damping)
    return replace(scenario, stack=stack, X_ref=X.copy(), U_ref=U.copy())


def solve_hcc(sc: Scenario, solver: SDPSolver, execution: str, accuracy: str, time_limit: float | None) -> BaseSolution:
    """The history-feedback formulation (:func:`hccbench.hcc.history.stack.solve_stack`) on ``sc``'s linearisation."""
    t0 = time.perf_counter()
    try:
        model = build_model(build.problem(sc))
        opts = HistoryOptions(hierarchy=sc.stack.hcc.hierarchy)
        sol = solve_stack(model, solver, accuracy=accuracy, time_limit=time_limit, options=opts)
    except (np.linalg.LinAlgError, FloatingPointError, ValueError) as exc:
        msg = f"hcc: {type(exc).__name__}: {exc}".splitlines()[0]
        return BaseSolution("numerical_error", msg, None, {}, None, None, None, {}, time.perf_counter() - t0)
    dt = time.perf_counter() - t0
    rep = solution_report(sol, "hcc", {"execution": execution})
    if not sol.ok:
        return BaseSolution(sol.status, sol.message, None, {}, None, None, None, rep.to_json(), dt, report=rep)
    K, _ = sol.markov_gains()
    return BaseSolution(
        "ok",
        "",
        HistoryPolicy(model, sol, execution),
        sol.predictions(),
        model.x_ref + sol.state_mean(),
        sol.state_cov(),
        K,
        rep.to_json(),
        dt,
        raw=(model, sol),
        report=rep,
    )


def solve_state_feedback(sc: Scenario, solver: SDPSolver, base: str, settings: dict[str, Any]) -> BaseSolution:
    """A per-stage formulation (``hcc-sf`` SDP or ``hcc-fast`` dual, state hierarchy) on ``sc``'s linearisation.

    Runs the registered controller's own ``prepare`` on the linearised scenario (so every status, check and
    back-off of that formulation applies); it reads the mean targets as ``terminal_targets() − g(X_ref[N])``,
    which with the explicit goals of :func:`linearised_scenario` is ``μ^d − g(x̄_N)``. The joint-space
    prediction is the exact propagation of the returned policy ``δu = v + K δx`` on the same linear model:
    ``m_{τ+1} = (A + BK) m + B v``, ``Σ_{τ+1} = (A + BK) Σ (A + BK)ᵀ + C W Cᵀ``.
    """
    t0 = time.perf_counter()
    try:
        pol = registry.load("controllers", base)(hierarchy="state", **settings).prepare(sc, solver)
    except (np.linalg.LinAlgError, FloatingPointError, ValueError) as exc:
        msg = f"{base}: {type(exc).__name__}: {exc}".splitlines()[0]
        return BaseSolution("numerical_error", msg, None, {}, None, None, None, {}, time.perf_counter() - t0)
    dt = time.perf_counter() - t0
    rep = pol.report
    if pol.status != "ok" or pol.policy is None:
        return BaseSolution(pol.status, pol.message, None, {}, None, None, None, dict(pol.info), dt, report=rep)
    if not isinstance(pol.policy, StateFeedbackPolicy):
        msg = f"{base} returned a {type(pol.policy).__name__}, not a state-feedback policy"
        return BaseSolution("unsupported", msg, None, {}, None, None, None, dict(pol.info), dt, report=rep)
    K, v = np.asarray(pol.policy.K), np.asarray(pol.policy.v)
    lm = build.linear_model(sc)
    F = lm.A + np.einsum("tab,tbc->tac", lm.B, K)
    f = np.einsum("tab,tb->ta", lm.B, v)
    m, Sig = propagate(F, f, lm.mu0, lm.Sigma0, lm.D)
    preds = dict(pol.predictions)
    return BaseSolution("ok", "", pol.policy, preds, sc.X_ref + m, Sig, K, dict(pol.info), dt, report=rep)


def _memo_key(sc: Scenario, s: IterSettings) -> str:
    """Everything a base solve depends on (not the execution: one ``hcc`` SDP serves both realisations)."""
    h = hashlib.sha256()
    h.update(json.dumps([s.base, s.accuracy, s.time_limit, sorted(s.base_settings.items())], default=str).encode())
    h.update(json.dumps(sorted(sc.stack.config().items()), default=str).encode())
    h.update(np.ascontiguousarray(sc.X_ref).tobytes())
    h.update(np.ascontiguousarray(sc.U_ref).tobytes())
    return h.hexdigest()


def _solve_once(
    sc: Scenario, solver: SDPSolver, s: IterSettings, memo: dict[str, BaseSolution] | None = None
) -> BaseSolution:
    key = _memo_key(sc, s) if memo is not None else ""
    if memo is not None and key in memo:
        hit = memo[key]
        out = replace(hit, predictions=dict(hit.predictions), info=dict(hit.info), cached=True)
        if s.base == "hcc" and hit.raw is not None:
            out.policy = HistoryPolicy(hit.raw[0], hit.raw[1], s.execution)
        return out
    if s.base == "hcc":
        out = solve_hcc(sc, solver, s.execution, s.accuracy, s.time_limit)
    else:
        out = solve_state_feedback(sc, solver, s.base, dict(s.base_settings))
    if memo is not None:
        memo[key] = out
    return out


def solve_base(
    scenario: Scenario,
    X: np.ndarray,
    U: np.ndarray,
    bounds: list[np.ndarray],
    radii: list[float],
    targets: list[np.ndarray],
    solver: SDPSolver,
    s: IterSettings,
    hcc: dict[str, Any] | None = None,
    memo: dict[str, BaseSolution] | None = None,
) -> BaseSolution:
    """One solve of the base formulation (:func:`solve_hcc` or :func:`solve_state_feedback`) on a linearisation.

    With a null-space level (``s.null_level > 0`` and a residual null space left): its mean target is the
    terminal joint mean of the real tasks' closed loop, ``x̄_N`` itself when every target is the trajectory's
    own end point (the feedforward is then zero), else the prediction of a first solve without the level
    (the real tasks' solution does not depend on a lower level, so the second solve keeps it). The level's
    prediction is dropped from the returned task predictions. If the solve with the level fails, the real tasks
    are solved without it (``info["null_level"]["status"]`` says so). ``hcc``: the ``[hcc]`` options of the solve
    (default: the stack's updated by ``s.hcc``); ``memo``: see :func:`iterate`.
    """
    hcc = {**scenario.stack.hcc, **s.hcc} if hcc is None else hcc
    sc = linearised_scenario(scenario, X, U, bounds, radii, targets, hcc)
    if s.null_level <= 0 or residual_null_dim(scenario) <= 0:
        return _solve_once(sc, solver, s, memo)
    n = scenario.robot.n
    own = [scenario.robot.task_value(X[-1, :n], t.map) for t in scenario.stack.tasks]
    t_first = 0.0
    if all(np.allclose(a, b, rtol=0.0, atol=1e-12) for a, b in zip(own, targets, strict=True)):
        q_goal = X[-1, :n]
    else:
        first = _solve_once(sc, solver, s, memo)
        if first.status != "ok" or first.joint_mean is None:
            return first
        q_goal, t_first = first.joint_mean[-1, :n], first.solve_time
    sc2 = linearised_scenario(
        scenario, X, U, bounds, radii, targets, hcc, (null_level_task(scenario, q_goal, s.null_level),)
    )
    lvl = _solve_once(sc2, solver, s, memo)
    level = {"weight": s.null_level, "q_goal": np.asarray(q_goal).tolist(), "status": lvl.status}
    if lvl.status != "ok":  # the level is an add-on: solve the real tasks alone rather than fail
        plain = _solve_once(sc, solver, s, memo)
        level["message"] = lvl.message
        return _with_null_level(plain, level, solve_time=plain.solve_time + lvl.solve_time + t_first)
    preds = {k: v for k, v in lvl.predictions.items() if k != NULL_LEVEL}
    return _with_null_level(lvl, level, solve_time=lvl.solve_time + t_first, predictions=preds)


def _with_null_level(sol: BaseSolution, level: dict[str, Any], **changes: Any) -> BaseSolution:
    """A copy of a base solution whose report notes the residual null-space level (``details["null_level"]``)."""
    if sol.report is None:
        return replace(sol, info={**sol.info, "null_level": level}, **changes)
    rep = replace(sol.report, details={**sol.report.details, "null_level": level})
    return replace(sol, info=rep.to_json(), report=rep, **changes)


# ================================================================================================ corrections
def curvature_terms(
    scenario: Scenario, joint_mean: np.ndarray, joint_cov: np.ndarray
) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Second-order terminal mean shifts ``½tr(H_a Σ_q)`` and covariance terms ``½[tr(H_a Σ_q H_b Σ_q)]`` per task.

    Evaluated at a predicted terminal joint mean and covariance (``Σ_q`` = position block of ``joint_cov[N]``).
    """
    n = scenario.robot.n
    q = joint_mean[-1, :n]
    Sq = joint_cov[-1, :n, :n]
    shifts, terms = [], []
    for tk in scenario.stack.tasks:
        H = task_hessians(scenario.robot, q, tk.map)
        shifts.append(second_order_mean_shift(H, Sq))
        terms.append(second_order_cov_term(H, Sq))
    return shifts, terms


# ================================================================================================ iteration
@dataclass
class Iterate:
    """One solve of the iteration and its measurement on the iteration bank.

    Attributes:
        index: Iteration index (0 = the base formulation on the scenario's reference).
        X: (N+1, 2n) linearisation trajectory.
        U: (N, n) its torques.
        map_residual: ``max ‖X[τ+1] − F(X[τ], U[τ])‖_∞`` of the trajectory.
        bounds: Terminal bounds ``Σ^d_{i,k}`` given to the solve.
        radii: Chance radii ``ε_{i,k}``.
        targets: Terminal mean targets ``μ^d_{i,k}``.
        solution: The base solve.
        rollouts: Its rollouts on the iteration bank (None on failure).
        measurement: Their statistics (None on failure).
        curvature: Per task the curvature covariance term at the predicted terminal joint covariance.
        attempts: The solves tried for this iterate (backtracking), with status and time.
    """

    index: int
    X: np.ndarray
    U: np.ndarray
    map_residual: float
    bounds: list[np.ndarray]
    radii: list[float]
    targets: list[np.ndarray]
    solution: BaseSolution
    rollouts: Rollouts | None = None
    measurement: Measurement | None = None
    curvature: list[np.ndarray] | None = None
    attempts: list[dict[str, Any]] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        """Whether the solve succeeded and was measured."""
        return self.solution.status == "ok" and self.measurement is not None

    def summary(self) -> dict[str, Any]:
        """JSON-ready summary (ratios, bounds, times, status)."""
        m = self.measurement
        return {
            "index": self.index,
            "status": self.solution.status,
            "message": self.solution.message,
            "solve_time": self.solution.solve_time,
            "attempts": self.attempts,
            "map_residual": self.map_residual,
            "bounds": [b.tolist() for b in self.bounds],
            "radii": list(self.radii),
            "targets": [t.tolist() for t in self.targets],
            "promise": None if m is None else [_finite(v) for v in m.promise],
            "pred_promise": None if m is None else [_finite(v) for v in m.pred_promise],
            "chance_min": None if m is None else [_finite(v) for v in m.chance],
            "diverged": None if m is None else m.diverged,
            "curvature_ratio": None
            if self.curvature is None
            else [float(largest_generalized_eig(c, b)) for c, b in zip(self.curvature, self.bounds, strict=True)],
        }


def _finite(v: float) -> float | None:
    return float(v) if math.isfinite(v) else None


@dataclass
class IterResult:
    """The iteration: every iterate, the chosen one and why it stopped.

    Attributes:
        status: ``"ok"`` when the chosen iterate solved, else the first solve's failure status.
        message: Failure reason or stop reason.
        iterates: Every iterate in order.
        best: Index of the chosen iterate (-1 when none solved).
        stop: Why the iteration stopped (``"accepted"``, ``"no_improvement"``, ``"max_iterations"``,
            ``"solve_failed"``, ``"diverged"``).
        settings: The settings.
        time: Wall seconds of the whole iteration (solves + Monte-Carlo).
        hcc: The ``[hcc]`` options the solves used (``terminal_chance`` as finally used).
    """

    status: str
    message: str
    iterates: list[Iterate]
    best: int
    stop: str
    settings: IterSettings
    time: float
    hcc: dict[str, Any] = field(default_factory=dict)

    @property
    def chosen(self) -> Iterate | None:
        """The chosen iterate."""
        return self.iterates[self.best] if self.best >= 0 else None

    def info(self) -> dict[str, Any]:
        """JSON-ready diagnostics: per-iteration ratios, solve times, number of iterations, choice."""
        s = self.settings
        return {
            "base": s.base,
            "execution": s.execution if s.base == "hcc" else "state-feedback",
            "correction": s.correction,
            "relinearize": s.relinearize,
            "iterations": len(self.iterates),
            "max_iterations": s.iterations,
            "chosen": self.best,
            "stop": self.stop,
            "terminal_chance": bool(self.hcc.get("terminal_chance", False)),
            "chance_stages": "1..N" if self.hcc.get("terminal_chance", False) else "1..N-1",
            "iteration_seed": s.seed,
            "iteration_samples": s.samples,
            "promise_per_iteration": [it.summary()["promise"] for it in self.iterates],
            "solve_times": [sum(a["time"] for a in it.attempts) for it in self.iterates],
            "total_solve_time": sum(sum(a["time"] for a in it.attempts) for it in self.iterates),
            "time": self.time,
            "iterates": [it.summary() for it in self.iterates],
        }


def _next_inputs(
    scenario: Scenario, it: Iterate, s: IterSettings, base_targets: list[np.ndarray], base_eps: list[float]
) -> tuple[np.ndarray, np.ndarray, list[np.ndarray], list[float], list[np.ndarray]]:
    """Linearisation, bounds, radii and targets of the next iterate (module docstring, step 4)."""
    st = scenario.stack
    sol, m = it.solution, it.measurement
    assert m is not None and it.rollouts is not None
    X, U = it.X, it.U
    if s.relinearize:
        Xm, Um = closed_loop_mean(it.rollouts)
        X, U = tracking_rollout(scenario.plant, scenario.x0_mean, Xm, Um, tracking_gain(scenario.plant, X, U))
    bounds, radii, targets = list(it.bounds), list(it.radii), list(it.targets)
    if s.correction == "none":
        return X, U, bounds, radii, targets
    bounds, targets = [], []
    for i, tk in enumerate(st.tasks):
        d = tk.dim
        pred = sol.predictions[tk.name]
        if s.correction == "empirical":
            E = m.cov[i] - np.asarray(pred.cov)[-1, :d, :d]
            shift = m.mean[i] - np.asarray(pred.mean)[-1, :d]
        else:
            assert it.curvature is not None and sol.joint_mean is not None and sol.joint_cov is not None
            E = it.curvature[i]
            shift = curvature_terms(scenario, sol.joint_mean, sol.joint_cov)[0][i]
        bounds.append(tightened_bound(tk.sigma_d, E + (1.0 - s.gamma) * tk.sigma_d, s.floor))
        ok = s.mean_correction and bool(np.all(np.isfinite(shift)))
        targets.append(base_targets[i] - shift if ok else base_targets[i])
    if s.correction == "empirical" and s.chance_correction:
        radii = [
            float(e * min(1.0, e0 / q)) if math.isfinite(q) and q > 0 else float(e)
            for e, e0, q in zip(it.radii, base_eps, m.quantile, strict=True)
        ]
    return X, U, bounds, radii, targets


def _blend(a: list[Any], b: list[Any], t: float) -> list[Any]:
    """``a + t (b − a)`` entry by entry (convex combinations keep bounds positive definite)."""
    return [
        np.asarray(x, dtype=float) + t * (np.asarray(y, dtype=float) - np.asarray(x, dtype=float))
        for x, y in zip(a, b, strict=True)
    ]


def iterate(
    scenario: Scenario,
    solver: SDPSolver,
    settings: IterSettings | None = None,
    memo: dict[str, BaseSolution] | None = None,
) -> IterResult:
    """Run iterative HCC on a scenario (module docstring).

    A corrected iterate whose SDP fails (typically: a tightened bound below the noise floor of the last step)
    is retried with the corrections backtracked towards the previous iterate, ``t = 1/2, 1/4`` of the step
    (``backtracks`` retries); the failed attempts are reported in the iterate's ``attempts``.

    Args:
        scenario: The scenario (its reference is the first linearisation; its bounds are the promise).
        solver: SDP back-end.
        settings: Iteration settings (default :class:`IterSettings`).
        memo: Optional dict shared by several calls: identical base solves (same formulation, linearisation,
            bounds, radii, targets, options) are done once (e.g. iteration 0 of variants that differ only in
            their corrections or in the ``hcc`` execution); a hit is marked ``cached`` in the attempts.

    Returns:
        Every iterate and the chosen one; solver failures are statuses, never exceptions.
    """
    s = (settings or IterSettings()).check()
    t0 = time.perf_counter()
    st = scenario.stack
    bank = scenario.bank(s.seed, s.samples)
    X0 = scenario.initial_states(bank)
    base_targets = [np.asarray(t, dtype=float) for t in scenario.terminal_targets()]
    base_eps, _, _ = base_radii(scenario)
    X, U = scenario.X_ref.copy(), scenario.U_ref.copy()
    bounds = [np.asarray(t.sigma_d, dtype=float) for t in st.tasks]
    radii, targets = list(base_eps), list(base_targets)
    iterates: list[Iterate] = []
    best, best_worst, stop = -1, math.inf, "max_iterations"
    prev: Iterate | None = None
    hcc = effective_hcc(st.hcc, s)
    for k in range(s.iterations):
        attempts: list[dict[str, Any]] = []
        for j in range(s.backtracks + 1 if prev is not None else 1):
            if j > 0 and prev is not None:  # backtrack the corrections (not the linearisation)
                tb = 0.5**j
                bounds_j = [0.5 * (b + b.T) for b in _blend(prev.bounds, bounds, tb)]
                radii_j = [float(r) for r in _blend(prev.radii, radii, tb)]
                targets_j = _blend(prev.targets, targets, tb)
            else:
                bounds_j, radii_j, targets_j = bounds, radii, targets
            sol = solve_base(scenario, X, U, bounds_j, radii_j, targets_j, solver, s, hcc, memo)
            attempts.append(
                {
                    "step": 0.5**j,
                    "status": sol.status,
                    "message": sol.message,
                    "time": sol.solve_time,
                    "cached": sol.cached,
                }
            )
            if sol.status != "ok" and k == 0 and s.terminal_chance == "auto" and hcc.get("terminal_chance"):
                hcc = {**hcc, "terminal_chance": False}  # auto: the stack cannot take it, solve without
                sol = solve_base(scenario, X, U, bounds_j, radii_j, targets_j, solver, s, hcc, memo)
                attempts.append(
                    {
                        "step": 1.0,
                        "status": sol.status,
                        "message": sol.message,
                        "time": sol.solve_time,
                        "terminal_chance": False,
                    }
                )
            if sol.status == "ok" and sol.policy is not None:
                break
        it = Iterate(k, X, U, map_residual(scenario.plant, X, U), bounds_j, radii_j, targets_j, sol, attempts=attempts)
        iterates.append(it)
        if sol.status != "ok" or sol.policy is None:
            stop = "solve_failed"
            break
        it.rollouts = rollout(scenario.plant, sol.policy, X0, bank, scenario.N, scenario.torque_limit)
        it.measurement = measure(scenario, it.rollouts, sol.predictions, chance_stages(scenario, hcc))
        if sol.joint_mean is not None and sol.joint_cov is not None:
            it.curvature = curvature_terms(scenario, sol.joint_mean, sol.joint_cov)[1]
        worst = it.measurement.worst
        if worst <= s.accept:
            best, stop = k, "accepted"
            break
        if not math.isfinite(worst):  # every run diverged or a statistic is undefined: nothing to correct by
            best = k if best < 0 else best
            stop = "diverged"
            break
        improved = worst < best_worst * (1.0 - s.tol)
        if worst < best_worst:
            best, best_worst = k, worst
        if k > 0 and not improved:
            stop = "no_improvement"
            break
        if k + 1 < s.iterations:
            X, U, bounds, radii, targets = _next_inputs(scenario, it, s, base_targets, base_eps)
            prev = it
    if best < 0:
        first = iterates[0].solution
        return IterResult(first.status, first.message, iterates, -1, stop, s, time.perf_counter() - t0, hcc)
    return IterResult("ok", stop, iterates, best, stop, s, time.perf_counter() - t0, hcc)


def effective_hcc(stack_hcc: dict[str, Any], s: IterSettings) -> dict[str, Any]:
    """The ``[hcc]`` options of the solves: the stack's, ``s.hcc``, then ``s.terminal_chance``."""
    out = {**stack_hcc, **s.hcc}
    if s.terminal_chance in ("on", "auto"):
        out["terminal_chance"] = True
    elif s.terminal_chance == "off":
        out["terminal_chance"] = False
    return out
