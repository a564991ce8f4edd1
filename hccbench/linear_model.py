"""A policy on its own linear model (S-2), and the metrics that compare it with the nonlinear plant.

Every HCC variant's SDP constrains the *linearised* terminal task covariance ``G Σ_N Gᵀ ⪯ Σ^d`` along the
linearisation it was built on (docs/method.md §3, §11); the nonlinear Monte-Carlo shows what the robot does.
The metrics here make that distinction measurable per cell of a comparison (the harness stores them with the
cell, :func:`hccbench.evaluate.evaluate` with ``linear_model=True``):

* ``<task>.lin_promise`` (with ``.ci`` and ``.ci_method``): the promise-kept ratio ``λ_max(Σ̂^lin_{i,N}, Σ^d_i)``
  of the Monte-Carlo on the linear model with the same noise, through the linearised task outputs (S-3),
  with the interval of :func:`hccbench.metrics.run_metrics` (percentile bootstrap);
* ``<task>.promise_seeds``: the nonlinear ratio of every seed's runs on their own, when a comparison pools
  several seeds' banks (:attr:`hccbench.suites.SuiteEntry.pool_seeds`).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from hccbench.metrics import largest_generalized_eig, run_metrics, unbiased_covariance
from hccbench.results import ControllerRun
from hccbench.scenario import Scenario
from hccbench.sim import BatchPolicy, NoiseBank, Plant, Rollouts, linearize, psd_factor

LINEAR_SUFFIX = " (linear)"  # label of the linear-model run (seeds its bootstrap streams)
LINEAR_KEYS = ("promise", "promise.ci", "promise.ci_method")  # per-task keys kept of the linear-model metrics


def linear_rollout(
    plant: Plant, policy: BatchPolicy, X_lin: np.ndarray, U_lin: np.ndarray, X0: np.ndarray, bank: NoiseBank
) -> Rollouts:
    """Run a batch policy on the linear model (S-2) along ``(X_lin, U_lin)`` with the bank's noise.

    ``x_{k+1} = x̄_{k+1} + A_k (x_k − x̄_k) + B_k (u_k − ū_k) + C w_k`` with the exact Jacobians of the
    discrete map (:func:`hccbench.sim.linearize`), ``w_k = W^{1/2} ξ_k``; the policy's ``observe`` sees the
    linear states. No run diverges and no torque is clipped on the linear model.

    Args:
        plant: The nominal plant (the model the policy was designed on).
        policy: The batch policy (reset to ``X0`` here).
        X_lin: (N+1, 2n) linearisation states.
        U_lin: (N, n) linearisation torques (N·m).
        X0: (S, 2n) initial states.
        bank: The noise bank of ``X0``.

    Returns:
        The rollouts on the linear model.
    """
    A, B = linearize(plant, X_lin, U_lin)
    S, n2 = X0.shape
    N = U_lin.shape[0]
    X = np.empty((S, N + 1, n2))
    U = np.zeros((S, N, n2 // 2))
    X[:, 0] = X0
    Wh = psd_factor(plant.W)
    C = plant.C
    policy.reset(X0.copy())
    for k in range(N):
        Uk = np.asarray(policy.act(k, X[:, k]), dtype=float)
        U[:, k] = Uk
        w = bank.xi[:, k, : Wh.shape[1]] @ Wh.T
        Xn = X_lin[k + 1] + (X[:, k] - X_lin[k]) @ A[k].T + (Uk - U_lin[k]) @ B[k].T + w @ C.T
        policy.observe(k, X[:, k], Uk, Xn)
        X[:, k + 1] = Xn
    return Rollouts(X, U, np.zeros(S, dtype=bool), np.zeros((S, N), dtype=int))


def linear_task_states(sc: Scenario, X_lin: np.ndarray, X: np.ndarray) -> list[np.ndarray]:
    """Linearised task states ``h_i(x̄_τ) + G_{i,τ} (x_τ − x̄_τ)`` (S-3) of states ``X`` (S, N+1, 2n).

    The task outputs of the linear model: with the true ``g_i`` instead, the curvature of the task maps would
    enter the linear-model column (measured: 3.5x the bound on the Panda's end effector, whose joint spread the
    linear optimum leaves large in directions the linearised output does not see).
    """
    from hccbench.hcc.build import task_output_maps

    out = []
    for tk in sc.stack.tasks:
        G, h, _ = task_output_maps(sc.robot, X_lin, tk.map)
        out.append(h[None] + np.einsum("tij,stj->sti", G, X - X_lin[None]))
    return out


def policy_linearisation(policy: BatchPolicy) -> tuple[np.ndarray, np.ndarray] | None:
    """The linearisation trajectory ``(X̄, Ū)`` a policy was built on, None for a policy without one.

    History policies keep it on their model (``model.x_ref``/``u_ref``), per-stage ones as ``X_ref``/``U_ref``.
    """
    model = getattr(policy, "model", None)
    if model is not None and hasattr(model, "x_ref"):
        return np.asarray(model.x_ref), np.asarray(model.u_ref)
    if hasattr(policy, "X_ref") and hasattr(policy, "U_ref"):
        return np.asarray(policy.X_ref), np.asarray(policy.U_ref)
    return None


def concat_rollouts(ros: Sequence[Rollouts]) -> Rollouts:
    """The rollouts of several banks as one batch (runs in bank order)."""
    return Rollouts(
        np.concatenate([r.X for r in ros]),
        np.concatenate([r.U for r in ros]),
        np.concatenate([r.diverged for r in ros]),
        np.concatenate([r.clipped for r in ros]),
    )


def seed_promises(sc: Scenario, ros: Sequence[Rollouts]) -> dict[str, list[float | None]]:
    """``<task>.promise_seeds``: ``λ_max(Σ̂_{i,N}, Σ^d_i)`` of each bank's runs that did not diverge.

    ``Σ̂`` is the unbiased sample covariance of the terminal task positions; None for a bank with fewer than
    two runs left.
    """
    out: dict[str, list[float | None]] = {f"{tk.name}.promise_seeds": [] for tk in sc.stack.tasks}
    for ro in ros:
        keep = ~np.asarray(ro.diverged, dtype=bool)
        ts = sc.task_states(ro.X[keep])
        for i, tk in enumerate(sc.stack.tasks):
            val = None
            if keep.sum() >= 2:
                val = float(largest_generalized_eig(unbiased_covariance(ts[i][:, -1, : tk.dim]), tk.sigma_d))
            out[f"{tk.name}.promise_seeds"].append(val)
    return out


def linear_metrics(
    sc: Scenario, label: str, controller: str, solver: str, lin: Rollouts, X_lin: np.ndarray
) -> dict[str, Any]:
    """``<task>.lin_promise`` and its interval from the linear-model rollouts of one cell.

    The metrics are :func:`hccbench.metrics.run_metrics` of a run labelled ``label + " (linear)"`` (its own
    bootstrap streams) whose task states are the linearised outputs (:func:`linear_task_states`).
    """
    run = ControllerRun(label + LINEAR_SUFFIX, controller, solver, "ok", rollouts=lin)
    run.task_states = linear_task_states(sc, X_lin, lin.X)
    m = run_metrics(sc, run)
    out: dict[str, Any] = {}
    for tk in sc.stack.tasks:
        for key in LINEAR_KEYS:
            src = f"{tk.name}.{key}"
            if src in m:
                out[f"{tk.name}.lin_{key}"] = m[src]
    return out
