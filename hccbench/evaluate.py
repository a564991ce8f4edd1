"""One comparison: one scenario, one noise bank, several controllers (common random numbers).

:func:`evaluate` builds the scenario of a task stack, draws ONE noise bank ``scenario.bank(seed, samples)``
shared by every controller, prepares each controller (or takes a policy already prepared elsewhere: the SDP
solve does not depend on the seed, so the harness solves it once per problem, :func:`prepare`, and ships the
pickled :class:`~hccbench.controller.Policy`), runs :func:`hccbench.sim.rollout` on the nonlinear simulation
plant ``scenario.sim_plant`` (the nominal plant, or the mismatched one the stack states) with
the scenario's torque limit (clipping counted), computes the task states, adds the noise-free reference
("osc w/o", from ``scenario.X_ref``) and the metrics of :func:`hccbench.metrics.compute_metrics`.

:func:`summarize` turns the result into the compact, picklable :class:`CellOutcome` per label that the
harness sends back to its client (metrics, diagnostics, terminal task positions; no trajectories).
"""

from __future__ import annotations

import pickle
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from hccbench import registry
from hccbench.conic import make_solver
from hccbench.controller import Policy
from hccbench.labels import NOISE_FREE_LABEL, REFERENCE_CONTROLLER, cell_label
from hccbench.linear_model import concat_rollouts, linear_metrics, linear_rollout, policy_linearisation, seed_promises
from hccbench.metrics import compute_metrics
from hccbench.results import ControllerRun
from hccbench.scenario import Scenario, build_scenario
from hccbench.sim import Rollouts, rollout
from hccbench.store import CLIPPED_KEY, PRED_COV_PREFIX, PRED_MEAN_PREFIX, STAGE_COV_PREFIX, STAGE_MEAN_PREFIX
from hccbench.taskfile import TaskStack


@dataclass
class RunRequest:
    """One controller of a comparison.

    Attributes:
        label: Unique label (e.g. ``hcc[clarabel]``).
        controller: Registered controller name.
        solver: SDP back-end spec, "" when the controller has none.
        settings: Constructor settings.
        policy: Pickled :class:`Policy` prepared beforehand (shared SDP solve), or None to prepare here.
        prepare_time: Seconds the shared preparation took (when ``policy`` is given or it failed).
        failure: ``(status, message)`` when the shared preparation failed (the run is not simulated).
        info: Diagnostics of the failed shared preparation.
        reference: The noise-free OSC reference (``osc w/o``).
    """

    label: str
    controller: str
    solver: str = ""
    settings: dict[str, Any] = field(default_factory=dict)
    policy: bytes | None = None
    prepare_time: float = 0.0
    failure: tuple[str, str] | None = None
    info: dict[str, Any] = field(default_factory=dict)
    reference: bool = False


@dataclass
class Comparison:
    """The result of :func:`evaluate` (in memory, with trajectories)."""

    scenario: Scenario
    runs: list[ControllerRun]
    metrics: dict[str, dict[str, Any]]
    recording_path: str = ""
    recording_error: str = ""


@dataclass
class CellOutcome:
    """Compact, picklable outcome of one run (what crosses process boundaries).

    Attributes:
        status: ``ok`` or a failure status.
        error: Failure message.
        metrics: Flat JSON-ready metrics.
        info: JSON-ready diagnostics (prepare info, linear-model terminal predictions).
        prepare_time: Seconds in ``prepare``.
        sim_time: Seconds of rollouts.
        terminal: Per task, the (S', n_i) terminal task positions of every run that did not diverge, and under
            :data:`hccbench.store.CLIPPED_KEY` the (S, N) clipped torque components of every run, and the
            per-stage summaries of :func:`stage_summaries` under their reserved names.
    """

    status: str
    error: str = ""
    metrics: dict[str, Any] = field(default_factory=dict)
    info: dict[str, Any] = field(default_factory=dict)
    prepare_time: float = 0.0
    sim_time: float = 0.0
    terminal: dict[str, np.ndarray] = field(default_factory=dict)


def _one_line(exc: BaseException) -> str:
    return f"{type(exc).__name__}: {exc}".splitlines()[0][:500]


def prepare(scenario: Scenario, controller: str, solver: str, settings: dict[str, Any]) -> tuple[Policy, float]:
    """Construct a controller and prepare its policy (for SDP controllers: build and solve the SDPs).

    Args:
        scenario: The scenario.
        controller: Registered controller name.
        solver: SDP back-end spec ("" for none).
        settings: Constructor settings.

    Returns:
        ``(policy, seconds)``; failures are returned as the policy's status, exceptions of the controller
        become status ``error``.
    """
    t0 = time.perf_counter()
    try:
        cls = registry.load("controllers", controller)
        backend = make_solver(solver) if solver else None
        pol = cls(**settings).prepare(scenario, backend)
    except MemoryError:
        raise
    except Exception as exc:  # noqa: BLE001 - a controller bug is a recorded failure of its cell
        pol = Policy(None, status="error", message=_one_line(exc))
    return pol, time.perf_counter() - t0


def _noise_free_run(sc: Scenario) -> ControllerRun:
    """The ``osc w/o`` reference from ``scenario.X_ref``/``U_ref`` (one noise-free run)."""
    X = sc.X_ref[None]
    U = sc.U_ref[None]
    if sc.torque_limit is not None:
        lim = np.broadcast_to(sc.torque_limit, U.shape[-1:])
        clipped = np.isclose(np.abs(U), lim, rtol=0.0, atol=1e-12).sum(axis=-1).astype(int)
    else:
        clipped = np.zeros(U.shape[:2], dtype=int)
    ro = Rollouts(X, U, np.zeros(1, dtype=bool), clipped)
    return ControllerRun(
        NOISE_FREE_LABEL,
        REFERENCE_CONTROLLER,
        "",
        "ok",
        rollouts=ro,
        task_states=sc.task_states(X),
        noise=False,
    )


def _simulate(
    sc: Scenario, req: RunRequest, banks: Sequence[Any], X0s: Sequence[np.ndarray], linear_model: bool = False
) -> tuple[ControllerRun, dict[str, Any]]:
    """Prepare (or unpickle) one run's policy and simulate it on every bank (runs concatenated in bank order).

    Returns the run and its extra metrics: with several banks ``<task>.promise_seeds``, with ``linear_model``
    the linear-model metrics of :mod:`hccbench.linear_model` (each bank's linear run right after its nonlinear
    one, on the nominal plant the policy was designed on).
    """
    run = ControllerRun(req.label, req.controller, req.solver, "ok", prepare_time=req.prepare_time)
    extra: dict[str, Any] = {}
    if req.failure is not None:
        run.status, run.message = req.failure
        run.info = dict(req.info)
        return run, extra
    if req.policy is not None:
        pol: Policy = pickle.loads(req.policy)  # a fresh copy per comparison: no state leaks between seeds
    else:
        pol, run.prepare_time = prepare(sc, req.controller, req.solver, req.settings)
    run.predictions = dict(pol.predictions)
    if pol.status != "ok" or pol.policy is None:
        run.status, run.message, run.info = (
            pol.status if pol.status != "ok" else "error",
            pol.message,
            pol.info,
        )
        if pol.policy is None and not run.message:
            run.message = "prepare returned no policy"
        return run, extra
    t0 = time.perf_counter()
    lin = policy_linearisation(pol.policy) if linear_model else None
    try:
        ros, lros = [], []
        for bank, X0 in zip(banks, X0s, strict=True):
            ros.append(rollout(sc.sim_plant, pol.policy, X0, bank, sc.N, sc.torque_limit))  # mismatched if stated
            if lin is not None:
                lros.append(linear_rollout(sc.plant, pol.policy, lin[0], lin[1], X0, bank))
        run.rollouts = ros[0] if len(ros) == 1 else concat_rollouts(ros)
        run.task_states = sc.task_states(run.rollouts.X)
        if len(ros) > 1:
            extra.update(seed_promises(sc, ros))
        if lin is not None:
            lro = lros[0] if len(lros) == 1 else concat_rollouts(lros)
            extra.update(linear_metrics(sc, req.label, req.controller, req.solver, lro, lin[0]))
    except MemoryError:
        raise
    except Exception as exc:  # noqa: BLE001 - a policy that raises during simulation fails its cell only
        run.status, run.message, run.rollouts = "error", f"simulation: {_one_line(exc)}", None
        extra = {}
    run.sim_time = time.perf_counter() - t0
    run.info = pol.info  # after the rollout: policies may count events in it (e.g. HQP failures)
    return run, extra


def _metrics(sc: Scenario, runs: list[ControllerRun]) -> dict[str, dict[str, Any]]:
    """:func:`hccbench.metrics.compute_metrics` of every run, relative to ``osc`` when it succeeded."""
    ok = any(r.label == REFERENCE_CONTROLLER and r.status == "ok" for r in runs)
    return compute_metrics(sc, runs, reference=REFERENCE_CONTROLLER if ok else None)


def evaluate(
    stack: TaskStack,
    seed: int,
    samples: int,
    requests: Sequence[RunRequest | tuple[str, str | None, dict[str, Any]]],
    *,
    record_path: str | None = None,
    scenario: Scenario | None = None,
    pool: Sequence[int] = (),
    linear_model: bool = False,
) -> Comparison:
    """Run one comparison.

    Args:
        stack: Task stack (with overrides applied).
        seed: Noise-bank seed.
        samples: Monte-Carlo runs.
        requests: Controllers, as :class:`RunRequest` or ``(name, solver spec | None, settings)``; an ``osc``
            run (the reference of the variance ratios) and the noise-free ``osc w/o`` are added if absent.
        record_path: Write a Rerun recording there (None: no recording).
        scenario: The scenario of ``stack`` if already built.
        pool: Seeds whose banks ``scenario.bank(seed, samples)`` are concatenated into the comparison's runs, in
            this order (empty: the one bank of ``seed``); every statistic is then computed on the pooled runs,
            and ``<task>.promise_seeds`` holds each bank's own promise ratio.
        linear_model: Also run every policy on its linear model (``<task>.lin_promise``,
            :mod:`hccbench.linear_model`).

    Returns:
        The runs (noise-free reference first) and their metrics per label.
    """
    sc = scenario if scenario is not None else build_scenario(stack)
    reqs: list[RunRequest] = []
    for r in requests:
        if isinstance(r, RunRequest):
            reqs.append(r)
        else:
            name, solver, settings = r
            reqs.append(RunRequest(cell_label(name, solver or "", settings), name, solver or "", dict(settings)))
    reqs = [r for r in reqs if not r.reference]
    if not any(r.label == REFERENCE_CONTROLLER for r in reqs):
        reqs.insert(0, RunRequest(REFERENCE_CONTROLLER, REFERENCE_CONTROLLER))
    banks = [sc.bank(s, samples) for s in (pool or (seed,))]
    X0s = [sc.initial_states(b) for b in banks]
    runs, extras = [_noise_free_run(sc)], {}
    for r in reqs:
        run, extras[r.label] = _simulate(sc, r, banks, X0s, linear_model)
        runs.append(run)
    metrics = _metrics(sc, runs)
    for lab, extra in extras.items():
        if metrics.get(lab, {}).get("status") == "ok":
            metrics[lab].update(extra)
    comp = Comparison(sc, runs, metrics)
    if record_path:
        try:
            from hccbench.recording import write_recording
        except ImportError as exc:
            comp.recording_error = f"recording skipped: hccbench.recording is not available ({exc})"
        else:
            try:
                comp.recording_path = str(write_recording(record_path, sc, {r.label: r for r in runs}, metrics))
            except MemoryError:
                raise
            except Exception as exc:  # noqa: BLE001 - a broken recording never loses the metrics
                comp.recording_error = f"recording failed: {_one_line(exc)}"
    return comp


def _prediction_summary(run: ControllerRun) -> dict[str, Any]:
    return {
        task: {"mean": np.asarray(p.mean)[-1].tolist(), "cov": np.asarray(p.cov)[-1].tolist()}
        for task, p in run.predictions.items()
    }


def stage_summaries(run: ControllerRun, tasks: Sequence[Any]) -> dict[str, np.ndarray]:
    """Per-stage mean and covariance of every task state, Monte-Carlo and linear prediction (2-D arrays).

    Over the runs that did not diverge (docs/method.md 7), for each task ``i`` with state ``x_{i,τ} = [ϑ; J q̇]``
    (``d = 2 n_i``): ``μ̂_τ = (1/S') Σ_s x^{(s)}_{i,τ}`` as (N+1, d) and the unbiased ``Σ̂_τ`` flattened to
    (N+1, d²) (zeros when S' < 2), and the linear model's predicted ``μ_τ``, ``Σ_τ`` where the controller has
    them. Keys: the reserved names of :mod:`hccbench.store` (``STAGE_MEAN_PREFIX + task`` etc.).
    """
    out: dict[str, np.ndarray] = {}
    keep = ~np.asarray(run.rollouts.diverged, dtype=bool) if run.rollouts is not None else None
    for t, xs in zip(tasks, run.task_states or [], strict=False):
        x = np.asarray(xs, dtype=float)[keep]
        n_st, d = x.shape[1], x.shape[2]
        mean = x.mean(axis=0) if x.shape[0] else np.full((n_st, d), np.nan)
        dev = x - mean
        cov = np.einsum("sti,stj->tij", dev, dev) / (x.shape[0] - 1) if x.shape[0] >= 2 else np.zeros((n_st, d, d))
        out[STAGE_MEAN_PREFIX + t.name] = np.ascontiguousarray(mean)
        out[STAGE_COV_PREFIX + t.name] = np.ascontiguousarray(cov.reshape(n_st, d * d))
    for name, p in run.predictions.items():
        m, c = np.asarray(p.mean, dtype=float), np.asarray(p.cov, dtype=float)
        out[PRED_MEAN_PREFIX + name] = np.ascontiguousarray(m)
        out[PRED_COV_PREFIX + name] = np.ascontiguousarray(c.reshape(c.shape[0], -1))
    return out


def summarize(comp: Comparison) -> dict[str, CellOutcome]:
    """Compact outcome per run label (metrics, diagnostics, terminal positions)."""
    out: dict[str, CellOutcome] = {}
    tasks = comp.scenario.stack.tasks
    for run in comp.runs:
        info = dict(run.info)
        if run.predictions:
            info["prediction_terminal"] = _prediction_summary(run)
        terminal: dict[str, np.ndarray] = {}
        if run.status == "ok" and run.task_states and run.rollouts is not None:
            keep = ~np.asarray(run.rollouts.diverged, dtype=bool)  # diverged runs are left out (docs/method.md 7)
            for t, xs in zip(tasks, run.task_states, strict=True):
                terminal[t.name] = np.ascontiguousarray(xs[keep, -1, : t.dim], dtype=float)
        if run.status == "ok" and run.rollouts is not None:  # every run (the clip metrics count all S)
            terminal[CLIPPED_KEY] = np.asarray(run.rollouts.clipped, dtype=float)
            terminal.update(stage_summaries(run, tasks))
        out[run.label] = CellOutcome(
            run.status,
            run.message,
            dict(comp.metrics.get(run.label, {})),
            info,
            run.prepare_time,
            run.sim_time,
            terminal,
        )
    return out
