"""The history formulation's stack (``hcc``) and its single-SDP ablation (``cs-weighted``), docs/method.md 3.3-3.6.

Levels are solved in priority order by the one stack loop (:func:`hccbench.hcc.stack.solve_levels`). Hierarchy
definitions: ``"noise"`` (the paper's, §3.3) fixes the higher policies as disturbance feedback (level i's base
loop ``δu = K^pre δx + Σ_{k<i} 𝒵_k(𝐯_k + 𝐋_k ζ)``); ``"state"`` fixes them as their Markov state-feedback gains
(level i's model is built on ``A + B K^f_i``, ``K^f_i`` the Markov gain of the closed loop after level i−1).

Torque charged to level i's cost: level 1 its own torque plus the whole pre-stabiliser torque; i ≥ 2 under
"noise" its own torque plus the pre-stabiliser's reaction to it (docs/method.md §3.4), under "state" its own
torque only (as docs/method.md §11). Bounds and margins: :func:`hccbench.hcc.history.data.level_blocks`.
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, fields
from typing import Any

import numpy as np

from hccbench.conic import SDPSolver
from hccbench.errors import UsageError
from hccbench.hcc import config as hcc_config
from hccbench.hcc.bounds import level_bounds, row_share
from hccbench.hcc.floors import floor_violation
from hccbench.hcc.history.data import SDPBlock, level_blocks, make_block, make_data
from hccbench.hcc.history.lifting import HistoryModel, block_diag_stages
from hccbench.hcc.history.loop import ClosedLoop, markov_gains, markov_loop, stage_rows
from hccbench.hcc.history.solve import chance_values, solve_sdp
from hccbench.hcc.model import Level, TaskPrediction
from hccbench.hcc.report import LevelReport, SolveReport, to_jsonable
from hccbench.hcc.rows import refuse
from hccbench.hcc.stack import solve_levels
from hccbench.hcc.torque import TorqueLimits

OWN_HIERARCHY = "noise"  # docs/method.md 8.1: the history formulation fixes higher levels as noise feedback
ChanceStart = Mapping[str, Mapping[str, Sequence[int]]]


@dataclass(frozen=True)
class HistoryOptions:
    """Settings of the history formulation's solve (the problem itself is a :class:`~hccbench.hcc.model.Problem`).

    Attributes:
        hierarchy: ``"noise"`` or ``"state"`` (``"auto"``: the formulation's own, ``"noise"``).
        cost_scale: Objective divisor (None: ``max(1, J at zero)``).
        cg_tol: Relative tolerance of a violated chance stage in constraint generation.
        max_rounds: Constraint-generation rounds per level (None: N + 1).
        accept_tol: Residual tolerance (x data scale) for accepting an inaccurate point.
        cost_form: ``"hessian"`` (block-diagonal P) or ``"aux"`` (auxiliary variables, diagonal P).
        warm_start: Warm-start each generation round from the previous one on back-ends that support it (SCS).
        chance_start: Initial chance stages, ``{level: {constrained level: [stages]}}`` (e.g. predicted by
            :func:`hccbench.hcc.perstage.stack.predict_active_stages`) for the own level and added to a preserved
            level's (default: none for the own level, the higher level's final stages for a preserved one).
    """

    hierarchy: str = "auto"
    cost_scale: float | None = None
    cg_tol: float = 1e-6
    max_rounds: int | None = None
    accept_tol: float = 1e-5
    cost_form: str = "hessian"
    warm_start: bool = True
    chance_start: ChanceStart | None = None

    def sdp_kwargs(self) -> dict[str, Any]:
        """Keyword arguments of :func:`hccbench.hcc.history.solve.solve_sdp`."""
        out: dict[str, Any] = {"cg_tol": self.cg_tol, "accept_tol": self.accept_tol}
        out.update(cost_form=self.cost_form, warm_start=self.warm_start)
        if self.cost_scale is not None:
            out["cost_scale"] = self.cost_scale
        if self.max_rounds is not None:
            out["max_rounds"] = self.max_rounds
        return out

    @classmethod
    def from_mapping(cls, values: Mapping[str, Any] | None) -> HistoryOptions:
        """Options from a ``{key: value}`` mapping (one-line :class:`UsageError` for an unknown key or bad value)."""
        keys = [f.name for f in fields(cls)]
        for k, v in (values or {}).items():
            if k not in keys:
                raise UsageError(f"unknown HCC option '{k}' (valid: {', '.join(sorted(keys))})")
            if k == "hierarchy" and v not in hcc_config.HIERARCHIES:
                raise UsageError(f"HCC option hierarchy={v!r}: expected one of {', '.join(hcc_config.HIERARCHIES)}")
            if k == "cost_form" and v not in ("hessian", "aux"):
                raise UsageError(f"HCC option cost_form={v!r}: expected one of hessian, aux")
        return cls(**dict(values or {}))

    @property
    def resolved_hierarchy(self) -> str:
        """``"noise"`` or ``"state"``."""
        return hcc_config.resolve_hierarchy(self.hierarchy, OWN_HIERARCHY)


def _json(x: Any) -> Any:
    """JSON-ready copy: arrays to (nested) lists, numpy scalars to Python scalars."""
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, dict):
        return {str(k): _json(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_json(v) for v in x]
    return x


# ============================================================================================ results
@dataclass
class TaskResult:
    """One priority level's solution.

    Attributes:
        index: Priority index (0-based).
        name: Level name.
        status: Status of its SDP (``optimal``/``inaccurate`` when accepted; see :attr:`ok`).
        objective: Unscaled ``J_i`` of (S-9) (including the constant τ = 0 term), NaN on failure.
        info: JSON-ready diagnostics.
        Z: Null-space bases ``Z_{i,τ}`` (n x p_τ), τ = 0..N−1.
        L: (P, r) dense causal ``𝐋_i`` (None on failure).
        v: (P,) feedforward ``𝐯_i`` (None on failure).
        K_fixed: (N, n, 2n) state-feedback part of the model the level was solved on (``K^pre`` or, for
            the "state" hierarchy, ``K^f``).
        message: Failure reason.
        loop: The closed loop after this level (None on failure).
    """

    index: int
    name: str
    status: str
    objective: float
    info: dict[str, Any]
    Z: Sequence[np.ndarray]
    L: np.ndarray | None
    v: np.ndarray | None
    K_fixed: np.ndarray | None = None
    message: str = ""
    loop: ClosedLoop | None = None

    @property
    def ok(self) -> bool:
        """Whether the level was solved (an accepted SDP status)."""
        return self.L is not None

    @property
    def Zbig(self) -> np.ndarray:
        """``𝒵_i`` (nN x P)."""
        return block_diag_stages(list(self.Z))


@dataclass
class HCCSolution:
    """The solved stack and its linear-model predictions.

    Attributes:
        model: The history model.
        hierarchy: ``"noise"``, ``"state"`` or ``"weighted"`` (single SDP, cs-weighted).
        status: ``"ok"`` or the status of the first failed level.
        message: Failure reason.
        tasks: Per-level results (up to and including a failed one).
        loop: The closed loop after the last solved level (what the policy executes).
        info: JSON-ready diagnostics of the whole stack.
    """

    model: HistoryModel
    hierarchy: str
    status: str
    message: str
    tasks: list[TaskResult]
    loop: ClosedLoop
    info: dict[str, Any]

    @property
    def ok(self) -> bool:
        """Whether every level was solved."""
        return self.status == "ok"

    # --------------------------------------------------------------- joint space
    def state_mean(self) -> np.ndarray:
        """Predicted mean deviation ``E δx_τ`` (N+1, 2n)."""
        return self.loop.state_mean().reshape(self.model.N + 1, self.model.nx)

    def state_factor(self, t: int) -> np.ndarray:
        """Joint-space state factor at stage ``t`` (2n x r_t): ``Cov(δx_t) = X_t X_tᵀ``."""
        return stage_rows(self.loop.state_factor(), t, self.model.nx)[:, : self.model.r_t[t]]

    def state_cov(self) -> np.ndarray:
        """``Cov(δx_τ)`` (N+1, 2n, 2n)."""
        X = self.loop.state_factor().reshape(self.model.N + 1, self.model.nx, -1)
        return np.einsum("tik,tjk->tij", X, X)

    def torque_mean(self) -> np.ndarray:
        """Predicted mean torque deviation ``E δu_τ`` (N, n)."""
        return self.loop.torque_mean().reshape(self.model.N, self.model.n)

    def torque_factor(self, t: int) -> np.ndarray:
        """Torque factor at stage ``t`` (n x r_t): ``Cov(δu_t) = U_t U_tᵀ``."""
        return stage_rows(self.loop.torque_factor(), t, self.model.n)[:, : self.model.r_t[t]]

    # --------------------------------------------------------------- task space
    def task_mean(self, i: int) -> np.ndarray:
        """Predicted mean task state (absolute: ``h_i(x^d_τ) + G_{i,τ} E δx_τ``), (N+1, d_i)."""
        lv = self.model.levels[i]
        return lv.h_ref + np.einsum("tij,tj->ti", lv.G, self.state_mean())

    def task_cov(self, i: int) -> np.ndarray:
        """Predicted task-state covariance ``G_{i,τ} Cov(δx_τ) G_{i,τ}ᵀ`` (N+1, d_i, d_i)."""
        lv = self.model.levels[i]
        X = self.loop.state_factor().reshape(self.model.N + 1, self.model.nx, -1)
        F = np.einsum("tij,tjk->tik", lv.G, X)
        return np.einsum("tik,tjk->tij", F, F)

    def predictions(self) -> dict[str, TaskPrediction]:
        """Per level name the predicted mean and covariance of the task state (absolute coordinates)."""
        return {lv.name: TaskPrediction(self.task_mean(i), self.task_cov(i)) for i, lv in enumerate(self.model.levels)}

    def markov_gains(self) -> tuple[np.ndarray, np.ndarray]:
        """Markov realisation ``δu_τ = K_τ δx_τ + k_τ``: ``K`` (N, n, 2n), ``k`` (N, n) (docs/method.md §5)."""
        K, k, _ = markov_gains(self.loop)
        return K, k

    # --------------------------------------------------------------- policy arrays
    def feedback_gain(self) -> np.ndarray:
        """State-feedback part ``K^base_τ`` (N, n, 2n) of the executed policy."""
        return self.loop.lifted.K

    def feedforward(self) -> np.ndarray:
        """Feedforward ``(N, n)`` of the executed policy."""
        return self.loop.ff.reshape(self.model.N, self.model.n)

    def disturbance_feedback(self) -> np.ndarray:
        """Stacked causal disturbance feedback ``𝐋`` (nN x r) of the executed policy."""
        return self.loop.Lz


# ============================================================================================ reports
def _terminal_pos_cov(lv: Level, loop: ClosedLoop, N: int, nx: int) -> np.ndarray:
    F = lv.Spos @ lv.G[N] @ stage_rows(loop.state_factor(), N, nx)
    return F @ F.T


def chance_summary(lv: Level) -> dict[str, Any]:
    """The chance specification of a level as reported (dimension, η, ε, bound, form)."""
    ch = lv.chance
    return {"dim": ch.dim, "eta": ch.eta, "eps": ch.eps, "bound": ch.bound, "kind": ch.form}


def _task_report(model: HistoryModel, i: int, before: ClosedLoop, after: ClosedLoop) -> dict[str, Any]:
    """Terminal covariance, slack eigenvalues and the change of every higher level's terminal covariance."""
    N, nx = model.N, model.nx
    lv = model.levels[i]
    Sig = _terminal_pos_cov(lv, after, N, nx)
    rep: dict[str, Any] = {
        "terminal_cov": Sig,
        "sigma_d": lv.sigma_d,
        "terminal_slack_eig": np.linalg.eigvalsh(lv.sigma_d - Sig),
        "chance": chance_summary(lv),
    }
    mean_N = lv.h_ref[N, : lv.n_pos] + lv.Spos @ lv.G[N] @ stage_rows(after.state_mean(), N, nx)
    rep["terminal_mean"] = mean_N
    changes = {}
    for j in range(i):
        tj = model.levels[j]
        changes[tj.name] = _terminal_pos_cov(tj, after, N, nx) - _terminal_pos_cov(tj, before, N, nx)
    if changes:
        rep["higher_terminal_cov_change"] = changes
    return rep


def markov_report(model: HistoryModel, loop: ClosedLoop) -> dict[str, Any]:
    """How the Markov realisation propagates on the linear model.

    Per level: its terminal position covariance, ``λ_max(Σ^d^{-1/2} Σ_N Σ^d^{-1/2})`` and the worst chance
    value / bound over the constrained stages.
    """
    N, nx = model.N, model.nx
    mk = markov_loop(model, loop)
    X = mk.state_factor()
    out: dict[str, Any] = {}
    for i, lv in enumerate(model.levels):
        Sig = _terminal_pos_cov(lv, mk, N, nx)
        ev, V = np.linalg.eigh(lv.sigma_d)
        T = (V / np.sqrt(ev)) @ V.T
        rep: dict[str, Any] = {"terminal_cov": Sig, "terminal_ratio": float(np.linalg.eigvalsh(T @ Sig @ T)[-1])}
        ch = lv.chance
        if ch.on:
            blk = SDPBlock(lv.name, i, "own", lv.G, lv.Spos, None, None, None, ch.form, ch.selector)
            vals = chance_values(blk, X, nx, ch.stages)
            rep["chance_ratio_max"] = max(vals.values()) / ch.bound if vals else 0.0
        out[lv.name] = rep
    return out


def torque_report(lim: TorqueLimits, loop: ClosedLoop, N: int, n: int) -> dict[str, Any]:
    """Predicted torque statistics of a closed loop against (T-1): per stage and joint ``P(|u| ≤ u_max)``."""
    F = loop.torque_factor()
    std = np.sqrt(np.sum(F * F, axis=1)).reshape(N, n)
    return lim.report(loop.torque_mean().reshape(N, n), std)


def _input_weight(lv: Level, N: int) -> np.ndarray | list[np.ndarray]:
    """The level's torque weight: ``R_u`` itself, or one weight per stage with per-stage or extra input terms."""
    if lv.Ru.ndim == 2 and not any(c.on == "input" for c in lv.extra_costs):
        return lv.Ru
    return [lv.input_weight(t) for t in range(N)]


# ============================================================================================ the stack
def solve_stack(
    model: HistoryModel,
    solver: SDPSolver,
    *,
    accuracy: str = "default",
    time_limit: float | None = None,
    options: HistoryOptions | None = None,
    fixed_gains: Sequence[np.ndarray | None] | None = None,
) -> HCCSolution:
    """Solve the level SDPs in priority order (docs/method.md section 3.6; module docstring).

    With preservation each level's own terminal bound is ``margin·Σ^d`` and its own chance bound
    ``chance_margin·c_i``, while the higher levels are re-imposed at ``Σ^d``, ``c_k`` on all their chance stages
    imposed so far (constraint generation also checks their other stages). Torque limits (``problem.torque``):
    level ``i`` imposes (T-1) on the total torque of levels ``1..i`` with the share ``κ_i`` of the stochastic room
    (:func:`hccbench.hcc.bounds.row_share`); the pairs a level imposed start the next level.

    The level system, solver and time-out are closures passed to :func:`hccbench.hcc.stack.solve_levels`
    because they share the stages and torque pairs imposed so far between levels (the function is long for that).

    Args:
        model: The history model (:func:`hccbench.hcc.history.lifting.build_model`).
        solver: SDP back-end.
        accuracy: Back-end accuracy level.
        time_limit: Seconds for the whole stack (None: no limit).
        options: Solve settings (default :class:`HistoryOptions`).
        fixed_gains: "state" hierarchy only: entry ``i`` (0-based, i ≥ 1), if not None, replaces the computed
            ``K^f_i`` (N, n, 2n) (total gain of all higher-priority policies, e.g. from another formulation).

    Returns:
        The solution; a failed or infeasible level stops the sequence with its status (never raises for
        solver failures).
    """
    opts = options or HistoryOptions()
    problem = model.problem
    refuse(problem.rows, "the history formulation (hcc)")
    hier = opts.resolved_hierarchy
    if fixed_gains is not None and hier != "state":
        raise UsageError("fixed_gains needs the 'state' hierarchy (hierarchy = \"state\")")
    preserve = problem.preserve
    margin, chance_margin = problem.terminal_factor, problem.chance_factor
    deadline = None if time_limit is None else time.perf_counter() + float(time_limit)
    N, n, nx = model.N, model.n, model.nx
    start = opts.chance_start or {}
    active: dict[int, list[int]] = {}
    t_initial: list[tuple[int, int]] = []
    loop0 = ClosedLoop(model.lifted, np.zeros(n * N), np.zeros((n * N, model.r)), model.model.mu0)
    t0 = time.perf_counter()

    def system(i: int, previous: TaskResult | None) -> tuple[ClosedLoop, str, ClosedLoop]:
        loop = loop0 if previous is None else previous.loop
        assert loop is not None
        if hier == "state" and i > 0:
            given = fixed_gains[i] if fixed_gains is not None and i < len(fixed_gains) else None
            Kf, kf, _ = markov_gains(loop)
            if given is not None:
                Kf = np.asarray(given, dtype=float)
                kf = loop.torque_mean().reshape(N, n) - np.einsum(
                    "tij,tj->ti", Kf, loop.state_mean().reshape(N + 1, nx)[:N]
                )
            base = ClosedLoop(model.lift_with(Kf), kf.ravel(), np.zeros((n * N, model.r)), model.model.mu0)
            return base, "own", loop
        return loop, ("total" if i == 0 else "own+reaction"), loop

    def solve(i: int, sys: tuple[ClosedLoop, str, ClosedLoop], dl: float | None) -> TaskResult:
        nonlocal t_initial
        base, torque_cost, prev_loop = sys
        lv = problem.levels[i]
        floor_msg = floor_violation(
            problem, level_bounds(problem, i), lambda k: f"task {k + 1} '{problem.levels[k].name}'"
        )
        if floor_msg:
            info0 = {"status": "infeasible", "torque_cost": torque_cost, "hierarchy": hier}
            return TaskResult(i, lv.name, "infeasible", math.nan, info0, lv.Z, None, None, base.lifted.K, floor_msg)
        ahead = start.get(lv.name, {})  # predicted initial stages (speed only: generation still checks all)
        initial: dict[int, Sequence[int]] = {i: tuple(ahead.get(lv.name, ()))}
        for j in range(i) if preserve else []:  # the higher level's final stages (a prediction adds to them)
            initial[j] = sorted(set(active.get(j, [])) | set(ahead.get(problem.levels[j].name, ())))
        blocks = level_blocks(problem, i, initial)
        tkw: dict[str, Any] = {}
        if problem.torque is not None:
            tkw = {"torque_limits": problem.torque, "torque_kappa": row_share(problem, i), "torque_initial": t_initial}
        name = f"hcc task {i + 1} '{lv.name}'"
        data = make_data(name, model, base, lv.Z, blocks, _input_weight(lv, N), torque_cost, **tkw)
        out = solve_sdp(data, solver, accuracy=accuracy, deadline=dl, **opts.sdp_kwargs())
        info = dict(out.info)
        info.update(torque_cost=torque_cost, hierarchy=hier, margin=margin, chance_margin=chance_margin)
        tr = TaskResult(i, lv.name, out.status, out.objective, info, lv.Z, out.L, out.v, base.lifted.K)
        if out.L is None:
            tr.message = f"task {i + 1} '{lv.name}': {out.message}"
            tr.info = _json(info)
            return tr
        Zb = tr.Zbig
        tr.loop = ClosedLoop(base.lifted, base.ff + Zb @ out.v, base.Lz + Zb @ out.L, model.model.mu0)
        if hier == "state" and i > 0:
            info["markov_conversion_cov_change"] = {
                problem.levels[j].name: _terminal_pos_cov(problem.levels[j], base, N, nx)
                - _terminal_pos_cov(problem.levels[j], prev_loop, N, nx)
                for j in range(i)
            }
        info.update(_task_report(model, i, base, tr.loop))
        for blk in blocks:
            active[blk.task] = out.active.get(blk.name, [])
        t_initial = [tuple(p) for p in info.get("torque_active", [])]
        tr.info = _json(info)
        return tr

    def timed_out(i: int, sys: tuple[ClosedLoop, str, ClosedLoop]) -> TaskResult:
        lv = problem.levels[i]
        msg = f"task {i + 1} '{lv.name}': time limit reached before the solve"
        return TaskResult(i, lv.name, "time_limit", math.nan, {}, lv.Z, None, None, sys[0].lifted.K, msg)

    out, status, message = solve_levels(problem.m, system, solve, timed_out, deadline, ok=lambda r: r.ok)
    solved = [r for r in out if r.ok]
    loop = solved[-1].loop if solved and solved[-1].loop is not None else loop0
    message = message or ("" if status == "ok" else status)
    _, _, mres = markov_gains(loop)
    final = {}
    if status == "ok":
        for lv in problem.levels:
            Sig = _terminal_pos_cov(lv, loop, N, nx)
            final[lv.name] = {"terminal_cov": Sig, "terminal_slack_eig": np.linalg.eigvalsh(lv.sigma_d - Sig)}
    first = problem.levels[0].chance if problem.levels else None
    sinfo = {
        "final": final,
        "markov_check": markov_report(model, loop) if status == "ok" else {},
        "status": status,
        "message": message,
        "hierarchy": hier,
        "prestabilized": model.prestabilized,
        "preserve": preserve,
        "margin": margin,
        "chance_margin": chance_margin,
        "chance": first.form if first else "off",
        "chance_state": first.state if first else "full",
        "accuracy": accuracy,
        "backend": solver.spec,
        "wall_time": time.perf_counter() - t0,
        "markov_residual_max": float(mres.max(initial=0.0)),
        "tasks": {r.name: r.info | {"objective": r.objective} for r in out},
    }
    if problem.torque is not None and status == "ok":
        sinfo["torque_limits"] = torque_report(problem.torque, loop, N, n)
    return HCCSolution(model, hier, status, message, out, loop, _json(sinfo))


def solve_weighted(
    model: HistoryModel,
    solver: SDPSolver,
    *,
    accuracy: str = "default",
    time_limit: float | None = None,
    options: HistoryOptions | None = None,
) -> HCCSolution:
    """One covariance-steering SDP over all levels (the cs-weighted ablation).

    The cost is the sum of every level's cost (``R_{x_i}`` on its task state, ``Σ_i R_{u_i}`` on the total
    torque), with all terminal, mean and chance constraints at their real bounds and a single policy with
    ``Z = I`` (no null-space projection, no preservation, no margin).
    """
    opts = options or HistoryOptions()
    problem = model.problem
    refuse(problem.rows, "the history formulation (cs-weighted)")
    N, n = model.N, model.n
    base = ClosedLoop(model.lifted, np.zeros(n * N), np.zeros((n * N, model.r)), model.model.mu0)
    blocks = []
    for i in range(problem.m):
        own = {b.kind: b.bound for b in level_bounds(problem, i, margins=False) if b.level == i}
        blocks.append(make_block(problem, i, "own", np.asarray(own["terminal"]), float(own.get("chance", math.inf))))
    Ru = sum((lv.Ru for lv in problem.levels), np.zeros((n, n)))
    Z = [np.eye(n) for _ in range(N)]
    data = make_data("cs-weighted", model, base, Z, blocks, Ru, "total")
    deadline = None if time_limit is None else time.perf_counter() + float(time_limit)
    out = solve_sdp(data, solver, accuracy=accuracy, deadline=deadline, **opts.sdp_kwargs())
    info = dict(out.info)
    info["torque_cost"] = "total"
    tr = TaskResult(0, "weighted", out.status, out.objective, info, Z, out.L, out.v, base.lifted.K)
    status, message, loop = "ok", "", base
    if out.L is None:
        status, message = out.status, f"cs-weighted SDP: {out.message}"
    else:
        Zb = tr.Zbig
        loop = ClosedLoop(base.lifted, base.ff + Zb @ out.v, base.Lz + Zb @ out.L, model.model.mu0)
        for i in range(problem.m):
            info[f"task_{problem.levels[i].name}"] = _task_report(model, i, base, loop)
    tr.info = _json(info)
    first = problem.levels[0].chance
    sinfo = {
        "status": status,
        "message": message,
        "hierarchy": "weighted",
        "prestabilized": model.prestabilized,
        "chance": first.form,
        "chance_state": first.state,
        "accuracy": accuracy,
        "backend": solver.spec,
        "tasks": {"weighted": tr.info | {"objective": tr.objective}},
    }
    return HCCSolution(model, "weighted", status, message, [tr], loop, _json(sinfo))


# ============================================================================================ typed reports
_H_CERT = ("objective_solver",)
_H_CHECKS = (
    "objective_check",
    "terminal_cov",
    "terminal_slack_eig",
    "terminal_mean",
    "higher_terminal_cov_change",
    "markov_conversion_cov_change",
    "torque",
    "chance_values",
)
_H_SIZES = ("n_free_L", "n_v", "n_cost_aux")
_H_SKIP = (*_H_CERT, *_H_CHECKS, *_H_SIZES, "sizes", "verification", "status", "iterations", "setup_time")
_H_SKIP += ("solve_time", "wall_time", "hierarchy", "objective")


def level_report(r: TaskResult, hierarchy: str, backend: str) -> LevelReport:
    """The typed report of one history level (``status`` "ok" when its SDP status was accepted)."""
    i = r.info
    cert = {k: i[k] for k in _H_CERT if k in i}
    cert.update(i.get("verification") or {})
    sizes = {**(i.get("sizes") or {}), **{k: i[k] for k in _H_SIZES if k in i}}
    setup, solve = float(i.get("setup_time", 0.0)), float(i.get("solve_time", 0.0))
    wall = float(i.get("wall_time", 0.0))
    return LevelReport(
        name=r.name,
        index=r.index,
        status="ok" if r.ok else r.status,
        solver_status=r.status,
        objective=r.objective if r.ok else None,
        message=r.message,
        method="sdp",
        backend=backend,
        hierarchy=hierarchy,
        iterations=int(i.get("iterations", 0)),
        build_time=max(wall - setup - solve, 0.0),  # assembly and the exact checks of the generation rounds
        setup_time=setup,
        solve_time=solve,
        wall_time=wall,
        sizes=sizes,
        certificates=to_jsonable(cert),
        checks=to_jsonable({k: i[k] for k in _H_CHECKS if k in i}),
        details=to_jsonable({k: v for k, v in i.items() if k not in _H_SKIP}),
    )


def solution_report(sol: HCCSolution, formulation: str, options: Mapping[str, Any] | None = None) -> SolveReport:
    """The typed report of a history stack (``hcc``) or of the single SDP of ``cs-weighted``."""
    info = sol.info
    backend = str(info.get("backend", ""))
    opt_keys = ("prestabilized", "preserve", "margin", "chance_margin", "chance", "chance_state", "accuracy")
    opts = {k: info[k] for k in opt_keys if k in info}
    opts.update(options or {})
    skip = {*opt_keys, "tasks", "status", "message", "hierarchy", "backend", "wall_time"}
    return SolveReport(
        formulation=formulation,
        status=sol.status,
        message=sol.message,
        hierarchy=sol.hierarchy,
        backend=backend,
        levels=[level_report(r, sol.hierarchy, backend) for r in sol.tasks],
        wall_time=float(info.get("wall_time", 0.0)),
        options=to_jsonable(opts),
        details=to_jsonable({k: v for k, v in info.items() if k not in skip}),
    )
