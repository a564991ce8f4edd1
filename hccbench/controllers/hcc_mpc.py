"""``hcc-mpc``: receding-horizon HCC (issue 13 item 3, docs/method.md §12 "Receding horizon").

The docs/method.md §11 problem solved by the Riccati dual (as ``hcc-fast``) once at :meth:`HCCMPC.prepare`, from the
stack's initial distribution; then, during the rollout, every ``period`` control steps (at ``j = period,
2·period, …`` while at least ``min_horizon`` steps remain), re-solved over the **shrinking** horizon ``j..N`` (the
same terminal time, the same terminal bounds ``Σ^d_i`` and mean targets, the chance stages still ahead):

1. *measure* the state distribution of the batch: the sample mean ``x̄_j`` and the unbiased sample covariance
   ``Σ̂_j`` of the states at step ``j`` (runs that diverged are left out);
2. *re-linearise* (``relinearize = true``) about the noise-free rollout of the current plan on the model plant
   from ``x̄_j``, ``x̄_{τ+1} = F(x̄_τ, ū_τ + v_τ + K_τ (x̄_τ − x̄^lin_τ))``: a trajectory of the discrete map, so the
   affine residual of (S-2) is zero; ``false`` linearises along the rest of the current plan's trajectory;
3. *re-solve* the stack from ``δx_j ~ N(x̄_j − x_lin,0, Σ̂_j)`` (:func:`hccbench.hcc.build.problem` with ``X``,
   ``U``, ``x0``, ``x0_cov``), every level warm-started from the previous solve's multipliers shifted by the steps
   taken (:func:`hccbench.hcc.perstage.dual.shift_multipliers`; ``warm = false``: cold);
4. run the new gains ``u = u_lin + v + K (x − x_lin)`` on every sample until the next re-solve. A re-solve that
   fails (infeasible from the measured spread, time limit, numerical error) keeps the current plan; its status is
   recorded, the rollout goes on.

**Choices** (issue 13 was silent; docs/method.md §12 D16):

* *One re-solve per step for the whole batch, about the batch's measured distribution*, not one per sample. The
  covariance problem of a distribution is what HCC solves; the bound ``Σ^d`` is a statement about the spread
  over runs, so a re-solve needs the spread's current value, which one run cannot measure. Re-solving each run
  from its own state with ``Σ_0 = 0`` would solve a different problem (the conditional one): its gains ignore
  the spread already present, and it costs ``S`` times more (200-1000 dual solves per re-solve step). The price:
  the runs of a batch are coupled through ``(x̄_j, Σ̂_j)`` (weakly, ``O(1/√S)``), and the controller is an
  *ensemble* controller: on one robot it needs a state estimate with its covariance in place of the batch
  moments.
* *The promise is the first solve's*: the predictions (``pred_*``, ``promise_pred``) are the one-shot plan's
  linear-model predictions from the initial distribution; re-solves keep the original terminal bounds, and the
  report's promise-kept ratio compares the realised terminal covariance with ``Σ^d``. On a linear plant without
  model error a re-solve from the plan's own ``(μ_j, Σ_j)`` is the tail of the one-shot optimum (principle of
  optimality: the moment dynamics are deterministic and the cost is additive over stages), so the receding
  controller reproduces the one-shot statistics (``tests/test_hcc_mpc.py``).
* Only the state hierarchy (``hierarchy = "auto"`` is it): the noise hierarchy's simulated copy of the higher
  levels would have to be re-initialised from the measured distribution at every re-solve.

**Report.** ``info["details"]["receding"]`` holds, per re-solve, the step, the remaining horizon, the status,
wall and CPU seconds (measurement, re-linearisation, problem build and solve together; ``solve_wall`` the solve
alone), the dual evaluations and whether it was warm; and their summary (count, failures, p50/p99 of wall and CPU
time, the control period ``Δt`` and the fraction of re-solves that fit in it). It is filled during the rollout
(the solve report of :meth:`prepare` is the first solve's; ``info`` differs from ``report.to_json()`` only there).
"""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Any

import numpy as np

from hccbench.conic import SDPSolver
from hccbench.controller import Policy
from hccbench.controllers.hcc_fast import solve_dual_stack
from hccbench.controllers.perstage import (
    PerStageController,
    chance_margin_option,
    chance_option,
    fallback_accuracy_option,
    fallback_option,
    fallback_solver,
    gap_tol_option,
    max_iter_option,
)
from hccbench.hcc import build
from hccbench.hcc.config import HCCConfig
from hccbench.hcc.model import Problem
from hccbench.hcc.perstage.dual import DUAL, shift_multipliers
from hccbench.hcc.perstage.dual_solve import DualOptions
from hccbench.hcc.perstage.options import SDPOptions
from hccbench.hcc.perstage.results import StackResult
from hccbench.hcc.perstage.stack import dual_levels, solve_stack
from hccbench.policies import StateFeedbackPolicy
from hccbench.settings import option, positive, positive_int
from hccbench.sim import DIVERGENCE_BOUND, BatchPolicy, Plant

if TYPE_CHECKING:
    from hccbench.scenario import Scenario

__all__ = [
    "HCCMPC",
    "HCCMPCSettings",
    "RecedingPolicy",
    "batch_moments",
    "consistent_targets",
    "give_way",
    "predicted_promises",
    "nominal_rollout",
    "resolve_steps",
    "time_summary",
]

MPC_HIERARCHIES = ("auto", "state")
SPREADS = ("measured", "none")
Multipliers = Mapping[str, np.ndarray]


@dataclass(frozen=True)
class HCCMPCSettings:
    """Settings of ``hcc-mpc`` (None: the stack's value); the solver settings are ``hcc-fast``'s."""

    period: int = option(5, "control steps between re-solves", kind="int", check=positive_int,
                         what="a positive integer")  # fmt: skip
    min_horizon: int = option(5, "re-solve only while at least this many steps remain", kind="int",
                              check=positive_int, what="a positive integer")  # fmt: skip
    warm: bool = option(True, "warm-start each re-solve from the previous multipliers", kind="bool")
    spread: str = option("measured", "initial covariance of a re-solve: the batch's, or none (from the mean alone)",
                         kind="str", choices=SPREADS)  # fmt: skip
    relinearize: bool = option(True, "re-linearise about the plan's rollout from the measured mean", kind="bool")
    resolve_time_limit: float | None = option(None, "seconds per re-solve (exceeded: keep the plan)", kind="float",
                                              check=positive, what="a positive number")  # fmt: skip
    hierarchy: str | None = option(None, "higher levels fixed as state feedback (auto is state)", kind="str",
                                   choices=MPC_HIERARCHIES)  # fmt: skip
    chance: str | None = chance_option()
    fallback: str = fallback_option()
    accuracy: str = fallback_accuracy_option()
    time_limit: float | None = option(None, "seconds for the first solve", kind="float", check=positive,
                                      what="a positive number")  # fmt: skip
    gap_tol: float = gap_tol_option()
    max_iter: int = max_iter_option()
    chance_margin: float | None = chance_margin_option()


# ------------------------------------------------------------------------------------------------ pure helpers
def resolve_steps(N: int, period: int, min_horizon: int) -> tuple[int, ...]:
    """Re-solve steps ``j = period, 2·period, …`` that leave ``N − j ≥ min_horizon`` of the ``N`` steps."""
    return tuple(range(period, N - min_horizon + 1, period))


def batch_moments(X: np.ndarray, keep: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, int]:
    """Sample mean ``x̄ = Σ_s x_s / S'`` and unbiased covariance ``Σ̂ = Σ_s (x_s − x̄)(x_s − x̄)ᵀ / (S' − 1)``.

    Args:
        X: (S, 2n) states of a batch.
        keep: (S,) rows to use (default: all finite rows below the divergence bound).

    Returns:
        ``(x̄, Σ̂, S')``; ``Σ̂ = 0`` when fewer than two rows are used.

    Raises:
        ValueError: No row is usable.
    """
    ok = np.all(np.isfinite(X), axis=1) & (np.abs(np.nan_to_num(X)).max(axis=1) <= DIVERGENCE_BOUND)
    if keep is not None:
        ok &= keep
    Y = X[ok]
    if Y.shape[0] == 0:
        raise ValueError("no finite run left to measure the state distribution")
    mean = Y.mean(axis=0)
    if Y.shape[0] < 2:
        return mean, np.zeros((X.shape[1], X.shape[1])), int(Y.shape[0])
    D = Y - mean
    cov = D.T @ D / (Y.shape[0] - 1)
    return mean, 0.5 * (cov + cov.T), int(Y.shape[0])


def nominal_rollout(
    plant: Plant, x0: np.ndarray, X_lin: np.ndarray, U_lin: np.ndarray, K: np.ndarray, v: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Noise-free rollout of ``u_τ = u^lin_τ + v_τ + K_τ (x_τ − x^lin_τ)`` on the plant from ``x0``.

    Args:
        plant: The model plant ``F``.
        x0: (2n,) start.
        X_lin: (M+1, 2n) the plan's linearisation states.
        U_lin: (M, n) its torques (N·m).
        K: (M, n, 2n) gains.
        v: (M, n) feedforward (N·m).

    Returns:
        ``(X, U)`` (M+1, 2n), (M, n): a trajectory of the discrete map, ``X_{τ+1} = F(X_τ, U_τ)``.

    Raises:
        FloatingPointError: The rollout left the finite numbers or the divergence bound.
    """
    M = U_lin.shape[0]
    X = np.empty((M + 1, x0.shape[0]))
    U = np.empty((M, U_lin.shape[1]))
    X[0] = x0
    for t in range(M):
        U[t] = U_lin[t] + v[t] + K[t] @ (X[t] - X_lin[t])
        with np.errstate(all="ignore"):
            X[t + 1] = plant.step(X[t], U[t])
        if not np.all(np.isfinite(X[t + 1])) or np.abs(X[t + 1]).max() > DIVERGENCE_BOUND:
            raise FloatingPointError(f"the nominal rollout diverged at step {t + 1} of {M}")
    return X, U


def consistent_targets(problem: Problem, rcond: float = 1e-8) -> Problem:
    """The problem with terminal mean targets that the linearisation can meet together (lower levels give way).

    Along a re-linearised trajectory the targets ``μ^d_{i,N}`` (the reference's terminal task positions) are
    consistent only to first order: with more target rows than joints (e.g. a posture level over the EE), the
    linearised equalities (S-10) ``S^pos G_{i,N} m_N = μ^d_{i,N} − g_i(x^lin_N)`` of the own and preserved levels
    contradict each other by second-order terms and the mean part is infeasible. The targets are replaced by
    ``g_i(x^lin_N) + S^pos G_{i,N} δ*``, with ``δ*`` the prioritised least-squares terminal deviation:
    ``δ ← δ + Z (A_i Z)^+ (r_i − A_i δ)``, ``Z ← Z · ker(A_i Z)``, ``A_i = S^pos G_{i,N}``, ``r_i`` the offsets, level
    by level. A level whose row is consistent with the higher ones keeps its target (to round-off); a conflicting
    lower one gets the closest target in its priority's sense. Singular values below ``rcond`` times the largest
    are treated as zero.
    """
    levels = problem.levels
    nx = problem.model.nx
    delta, Z = np.zeros(nx), np.eye(nx)
    new = []
    for lv in levels:
        A = lv.G[-1, : lv.n_pos]
        r = lv.mean_offset - A @ delta
        if Z.shape[1] > 0:
            AZ = A @ Z
            delta = delta + Z @ (np.linalg.pinv(AZ, rcond=rcond) @ r)
            U, sv, Vt = np.linalg.svd(AZ)
            rank = int(np.sum(sv > rcond * max(float(sv.max(initial=0.0)), 1e-300)))
            Z = Z @ Vt[rank:].T
        new.append(replace(lv, target=lv.h_ref[-1, : lv.n_pos] + A @ delta))
    return replace(problem, levels=tuple(new))


def _unreachable_mean_level(res: StackResult) -> int | None:
    """The failed level of a stack whose mean part was infeasible (its terminal mean target unreachable), if any.

    Level 1 never gives way (its target is the stack's purpose); None when the stack did not fail that way.
    """
    if res.status == "ok" or len(res.tasks) < 2:
        return None
    last = res.tasks[-1]
    return len(res.tasks) - 1 if last.info.get("mean_status") == "infeasible" else None


def give_way(problem: Problem, i: int, res: StackResult) -> Problem:
    """Level ``i``'s terminal mean target moved to where the higher levels' plan takes its task.

    ``μ^d_{i,N} := h_i(x^lin_N) + S^pos G_{i,N} m_N`` with ``m_N`` the terminal mean deviation of the closed loop of
    levels ``1..i−1`` (``res.tasks[i−1]``): its own zero mean input then meets every equality (S-10) it imposes
    (the preserved ones already hold), so the level keeps its covariance bounds and costs and gives up only its
    mean target for this re-solve. Used when the target is unreachable with the level's null-space input over the
    remaining horizon (the 6-joint arms' posture level: 6 target rows, one null-space direction, 5-10 steps).
    """
    prev = res.tasks[i - 1]
    assert prev.sys is not None and prev.mean is not None
    m_N = prev.sys.dx_mean(prev.mean)[-1]
    lv = problem.levels[i]
    target = lv.h_ref[-1, : lv.n_pos] + lv.G[-1, : lv.n_pos] @ m_N
    levels = list(problem.levels)
    levels[i] = replace(lv, target=target)
    return replace(problem, levels=tuple(levels))


def predicted_promises(problem: Problem, cov_N: np.ndarray) -> dict[str, float]:
    """``λ_max(S^pos G_{i,N} Σ_N G_{i,N}ᵀ S^posᵀ, Σ^d_i)`` per level: the linear model's own promise ratio."""
    out = {}
    for lv in problem.levels:
        A = lv.G[-1, : lv.n_pos]
        L = np.linalg.cholesky(lv.sigma_d)
        W = np.linalg.solve(L, A @ cov_N @ A.T)
        out[lv.name] = float(np.linalg.eigvalsh(np.linalg.solve(L, W.T).T).max())
    return out


def time_summary(values: Sequence[float]) -> dict[str, float | None]:
    """``p50``, ``p99`` (linear interpolation between order statistics) and ``max`` of a list of seconds."""
    if not values:
        return {"p50": None, "p99": None, "max": None}
    a = np.asarray(values, dtype=float)
    return {"p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)), "max": float(a.max())}


def _evaluations(res: StackResult) -> int:
    return int(sum(int(t.info.get("dual", {}).get("evaluations", 0) or 0) for t in res.tasks))


# ------------------------------------------------------------------------------------------------ the policy
@dataclass
class _Plan:
    """The plan in force: its gains along its linearisation, from stage ``start`` of the rollout."""

    start: int
    policy: StateFeedbackPolicy
    multipliers: list[dict[str, np.ndarray]]


class RecedingPolicy(BatchPolicy):
    """Batch execution with re-solves every ``period`` steps about the batch's measured distribution.

    Args:
        scenario: The scenario (its model plant is linearised; the simulated plant may differ).
        config: The ``[hcc]`` options of the solves.
        hierarchy: ``"state"``.
        first: The first solve's plan (start 0).
        steps: Re-solve steps (:func:`resolve_steps`).
        solve_options: ``(DualOptions, fallback back-end or None, SDPOptions)`` of the re-solves.
        warm: Warm-start the re-solves.
        spread: ``"measured"`` (re-solve from the batch covariance) or ``"none"`` (from the mean alone, ``Σ_0 = 0``).
        relinearize: Re-linearise about the plan's rollout from the measured mean.
        time_limit: Seconds per re-solve (None: none).
        log: The JSON-ready record (``info["details"]["receding"]``), filled in place.
    """

    def __init__(
        self,
        scenario: Scenario,
        config: HCCConfig,
        hierarchy: str,
        first: _Plan,
        steps: tuple[int, ...],
        solve_options: tuple[DualOptions, SDPSolver | None, SDPOptions],
        warm: bool,
        spread: str,
        relinearize: bool,
        time_limit: float | None,
        log: dict[str, Any],
    ):
        self.scenario, self.config, self.hierarchy = scenario, config, hierarchy
        self.first, self.steps, self.solve_options = first, frozenset(steps), solve_options
        self.warm, self.spread, self.relinearize, self.time_limit = warm, spread, relinearize, time_limit
        self.log = log
        self.plan = first
        self.live: np.ndarray | None = None

    def reset(self, X0: np.ndarray) -> None:
        """Start a batch from the first plan; clear the record of re-solves."""
        self.plan = self.first
        self.live = np.ones(X0.shape[0], dtype=bool)
        self.log["resolves"] = []
        self._summarise()

    def act(self, k: int, X: np.ndarray) -> np.ndarray:
        """Torques (S, n) at stage ``k``; re-solves first when ``k`` is a re-solve step."""
        if k in self.steps:
            self._resolve(k, X)
        p = self.plan
        return p.policy.act(k - p.start, X)

    def observe(self, k: int, X: np.ndarray, U: np.ndarray, Xnext: np.ndarray) -> None:
        """Leave the runs the simulator froze (diverged: zero torque, a state that did not move) out of the moments."""
        if self.live is not None and self.live.shape[0] == X.shape[0]:
            self.live &= ~(np.all(Xnext == X, axis=1) & np.all(U == 0.0, axis=1))

    def _resolve(self, step: int, X: np.ndarray) -> None:
        t0, c0 = time.perf_counter(), time.process_time()
        entry: dict[str, Any] = {"step": int(step), "horizon": int(self.scenario.N - step), "warm": bool(self.warm)}
        try:
            x_bar, cov, used = batch_moments(X, self.live if self.live is not None else None)
            entry["runs"] = used
            plan = self.plan
            pol, off = plan.policy, step - plan.start
            if self.relinearize:
                Xl, Ul = nominal_rollout(self.scenario.plant, x_bar, pol.X_ref[off:], pol.U_ref[off:],
                                         pol.K[off:], pol.v[off:])  # fmt: skip
            else:
                Xl, Ul = pol.X_ref[off:], pol.U_ref[off:]
            S0 = cov if self.spread == "measured" else None
            problem = consistent_targets(build.problem(self.scenario, self.config, X=Xl, U=Ul, x0=x_bar, x0_cov=S0))
            dopts, fallback, sopts = self.solve_options
            warm = [shift_multipliers(m, off) for m in plan.multipliers] if self.warm else None
            s0 = time.perf_counter()
            res = solve_stack(problem, dual_levels(dopts, fallback, sopts, warm), self.hierarchy,
                              time_limit=self.time_limit)  # fmt: skip
            gave_way: list[str] = []
            while (i := _unreachable_mean_level(res)) is not None:  # that level gives way in mean (module doc)
                gave_way.append(problem.levels[i].name)
                problem = give_way(problem, i, res)
                given = {h: (res.tasks[h].K, res.tasks[h].v) for h in range(i)}
                kept = [dict(t.multipliers) for t in res.tasks[:i]]
                res = solve_stack(problem, dual_levels(dopts, fallback, sopts, warm), self.hierarchy, given=given,
                                  time_limit=self.time_limit)  # fmt: skip
                for t, mult in zip(res.tasks, kept, strict=False):  # the given levels' multipliers, for warm starts
                    t.multipliers = mult
            entry["gave_way"] = gave_way
            entry["solve_wall"] = time.perf_counter() - s0
            entry["status"], entry["message"] = res.status, res.message
            entry["evaluations"] = _evaluations(res)
            entry["methods"] = [str(t.info.get("method", DUAL)) for t in res.tasks]
            entry["objectives"] = [t.info.get("objective") for t in res.tasks]
            entry["dual_gaps"] = [t.info.get("dual_gap") for t in res.tasks]
            if res.status == "ok" and res.Sigma is not None:
                entry["pred_promise"] = predicted_promises(problem, res.Sigma[-1])
            if res.status == "ok" and res.loop is not None:
                new = StateFeedbackPolicy(problem.model.x_ref, problem.model.u_ref, res.loop.H, res.loop.v)
                self.plan = _Plan(step, new, [dict(t.multipliers) for t in res.tasks])
        except (np.linalg.LinAlgError, FloatingPointError, ValueError) as exc:
            entry["status"] = "numerical_error"
            entry["message"] = f"{type(exc).__name__}: {exc}".splitlines()[0]
        entry["wall"] = time.perf_counter() - t0
        entry["cpu"] = time.process_time() - c0
        self.log["resolves"].append(entry)
        self._summarise()

    def _summarise(self) -> None:
        rs = self.log["resolves"]
        walls, cpus = [r["wall"] for r in rs], [r["cpu"] for r in rs]
        dt = float(self.scenario.stack.dt)
        self.log["summary"] = {
            "count": len(rs),
            "failures": sum(r.get("status") != "ok" for r in rs),
            "wall": time_summary(walls),
            "cpu": time_summary(cpus),
            "control_period": dt,
            "within_period": (sum(w <= dt for w in walls) / len(walls)) if walls else None,
        }


# ------------------------------------------------------------------------------------------------ the plugin
class HCCMPC(PerStageController):
    """Receding-horizon HCC: the §11 problem by the Riccati dual, re-solved every ``period`` steps (module doc)."""

    name = "hcc-mpc"
    description = "Receding-horizon HCC: hcc-fast re-solved every k steps from the measured batch distribution"
    uses_sdp = True  # the back-end is the fallback, as for hcc-fast
    sdp_backend = "fallback"
    settings_type = HCCMPCSettings
    formulation = "hcc-mpc"

    def prepare(self, scenario: Scenario, solver: SDPSolver | None = None) -> Policy:
        """Solve the stack once from the initial distribution and return the receding policy (failures: status)."""
        s = self.config
        options = {"period": s.period, "min_horizon": s.min_horizon, "warm": s.warm, "spread": s.spread,
                   "relinearize": s.relinearize}  # fmt: skip
        out = solve_dual_stack(self, scenario, solver, options)  # the one-shot solve, as hcc-fast's
        if isinstance(out, Policy):
            return out
        problem, res, report = out
        steps = resolve_steps(scenario.N, s.period, s.min_horizon)
        report.details["receding"] = {"steps": list(steps), "moments": "batch"}
        one_shot = self.policy(scenario, problem, res, report)
        if one_shot.status != "ok" or one_shot.policy is None:
            return one_shot
        assert isinstance(one_shot.policy, StateFeedbackPolicy)
        info = report.to_json()
        log: dict[str, Any] = info["details"]["receding"]
        first = _Plan(0, one_shot.policy, [dict(t.multipliers) for t in res.tasks])
        cfg, hierarchy = self.hcc_config(scenario), self.hierarchy(scenario)
        fallback = fallback_solver(s.fallback, solver)
        dopts, sopts = DualOptions(max_iter=s.max_iter, gap_tol=s.gap_tol), SDPOptions(accuracy=s.accuracy)
        policy = RecedingPolicy(scenario, cfg, hierarchy, first, steps, (dopts, fallback, sopts), s.warm, s.spread,
                                s.relinearize, s.resolve_time_limit, log)  # fmt: skip
        log["resolves"] = []
        policy._summarise()
        return Policy(policy, "ok", one_shot.predictions, info=info, message=one_shot.message, report=report)

    def hierarchy(self, scenario: Scenario) -> str:
        """``"state"`` (the only hierarchy this controller re-solves; a stack's ``noise`` is a usage error)."""
        h = super().hierarchy(scenario)
        if h != "state":
            from hccbench.errors import UsageError

            raise UsageError(f"hcc-mpc: hierarchy '{h}' is not supported (valid: auto, state)")
        return h
