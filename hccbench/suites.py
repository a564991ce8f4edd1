"""Named suites of comparisons, and their expansion (with the CLI filters) into cells.

A *suite* is a list of :class:`SuiteEntry` (a task stack with overrides: horizon, samples, seeds, HCC options)
that each names its controllers explicitly (:class:`ControllerSpec`: name, settings, SDP back-ends). Expanding
a suite gives *comparisons* (:class:`ComparisonPlan`: one stack, one seed, one sample size, every controller
sharing one noise bank) made of *cells* (:class:`CellPlan`: one controller, one back-end, one settings dict).

CLI filters (:class:`Filters`) narrow or override a suite:

- ``--robot``/``--task`` keep the entries of those robots/tasks; a task the suite does not contain (a
  registered name or a TOML path) is added with the suite's default controllers;
- ``--controller`` replaces each entry's controller list (keeping the entry's settings of the controllers
  it already had);
- ``--solver`` replaces the back-end list of the controllers with ``uses_sdp`` only;
- ``--seed``/``--seeds``, ``--samples``, ``--horizon`` replace those of every entry;
- ``--execution`` overrides the stack's HCC execution mode, ``--hqp-solver`` the HQP QP solver,
  ``--sdp-time-limit``/``--accuracy`` the SDP settings of every SDP controller.

An empty result is a :class:`~hccbench.errors.UsageError` naming what matched nothing.

Adding a stack to a suite is one line in :data:`_DEFAULT_STACKS` (or the suite's entry list).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from functools import partial
from typing import Any

from hccbench import registry
from hccbench.errors import UsageError
from hccbench.mismatch import mismatched_stack
from hccbench.taskfile import TaskStack, resolve_task

DEFAULT_SOLVER = "clarabel"  # docs/method.md 8.1
REFERENCE_CONTROLLER = "osc"  # variance ratios are relative to OSC w/ noise (docs/method.md 7)
NOISE_FREE_LABEL = "osc w/o"  # the noise-free OSC reference rollout (scenario.X_ref)

# Settings keys passed to SDP controllers for --sdp-time-limit (only to controllers that declare it in their
# ``SETTINGS``, e.g. hcc: a limit for the whole stack's SDPs) and --accuracy, and to HQP for --hqp-solver.
SDP_TIME_LIMIT_KEY = "time_limit"
ACCURACY_KEY = "accuracy"
HQP_SOLVER_KEY = "qp_solver"
SF_STATE = {"hierarchy": "state"}  # hcc-sf solves the state-feedback hierarchy (docs/method.md 11), named explicitly


@dataclass(frozen=True)
class ControllerSpec:
    """A controller of a suite entry.

    Attributes:
        name: Registered controller name.
        settings: Constructor settings (``Controller(**settings)``).
        solvers: SDP back-end specs (controllers with ``uses_sdp``; empty: :data:`DEFAULT_SOLVER`).
    """

    name: str
    settings: dict[str, Any] = field(default_factory=dict)
    solvers: tuple[str, ...] = ()


@dataclass(frozen=True)
class SuiteEntry:
    """One task stack of a suite with its overrides.

    Attributes:
        task: Registered task name or TOML path.
        controllers: Controllers compared on it (same noise bank).
        horizon: Horizon override ``N`` (None: the stack's).
        samples: Monte-Carlo runs per comparison.
        seeds: Noise-bank seeds (one comparison each).
        hcc: Overrides of the stack's ``[hcc]`` options.
        optional: Skip (with a note) when the task is not registered, instead of failing.
        transform: Derives the compared stack from the loaded one before the overrides (e.g. fewer levels,
            :func:`hccbench.scaling.derive_stack`); None: the stack as loaded.
    """

    task: str
    controllers: tuple[ControllerSpec, ...]
    horizon: int | None = None
    samples: int = 100
    seeds: tuple[int, ...] = (0,)
    hcc: dict[str, Any] = field(default_factory=dict)
    optional: bool = False
    transform: Callable[[TaskStack], TaskStack] | None = None


@dataclass(frozen=True)
class Suite:
    """A named suite.

    Attributes:
        name: Suite name (``--suite``).
        description: One line.
        entries: The stacks and their controllers.
        default_controllers: Controllers used for tasks added by ``--task`` that the suite does not contain.
    """

    name: str
    description: str
    entries: tuple[SuiteEntry, ...]
    default_controllers: tuple[ControllerSpec, ...]


@dataclass(frozen=True)
class CellPlan:
    """One cell: one controller (with back-end and settings) on one stack, seed and sample size.

    Attributes:
        controller: Controller name.
        solver: SDP back-end spec, "" for controllers without SDP.
        settings: Constructor settings.
        label: Unique label within the comparison (e.g. ``hcc[clarabel]``, ``osc w/o``).
        uses_sdp: Whether the controller needs an SDP back-end.
        reference: True for the noise-free OSC reference (``osc w/o``).
    """

    controller: str
    solver: str
    settings: dict[str, Any]
    label: str
    uses_sdp: bool = False
    reference: bool = False


@dataclass(frozen=True)
class ComparisonPlan:
    """One comparison: a stack, a seed, a sample size and its cells (one shared noise bank).

    Attributes:
        stack: The task stack with the suite's overrides applied.
        seed: Noise-bank seed.
        samples: Monte-Carlo runs.
        cells: Its cells, the noise-free reference first.
    """

    stack: TaskStack
    seed: int
    samples: int
    cells: tuple[CellPlan, ...]


@dataclass
class Filters:
    """What the CLI narrows or overrides (None: keep the suite's)."""

    robots: list[str] | None = None
    tasks: list[str] | None = None
    controllers: list[str] | None = None
    solvers: list[str] | None = None
    seeds: list[int] | None = None
    samples: int | None = None
    horizon: int | None = None
    execution: str | None = None
    hqp_solver: str | None = None
    sdp_time_limit: float | None = None
    accuracy: str | None = None

    @classmethod
    def from_args(cls, args: Any) -> Filters:
        """Filters from an ``argparse`` namespace of ``hccbench run``."""
        seeds = getattr(args, "seeds", None)
        if seeds is None and getattr(args, "seed", None) is not None:
            seeds = [args.seed]
        acc = getattr(args, "accuracy", None)
        return cls(
            robots=getattr(args, "robot", None),
            tasks=getattr(args, "task", None),
            controllers=getattr(args, "controller", None),
            solvers=getattr(args, "solver", None),
            seeds=seeds,
            samples=getattr(args, "samples", None),
            horizon=getattr(args, "horizon", None),
            execution=getattr(args, "execution", None),
            hqp_solver=getattr(args, "hqp_solver", None),
            sdp_time_limit=getattr(args, "sdp_time_limit", None),
            accuracy=None if acc in (None, "default") else acc,
        )


def _c(name: str, solvers: Sequence[str] = (), **settings: Any) -> ControllerSpec:
    return ControllerSpec(name, dict(settings), tuple(solvers))


# -- the suites ----------------------------------------------------------------------------------------------
# default: a cross-section that finishes in minutes on 2 cores. The HCC formulation of every suite but `paper` is
# `hcc-fast` (docs/method.md 8.1 "the fastest at equal cost", named explicitly): the docs/method.md 11 problem solved
# by the Riccati dual method, the same optimum as the `hcc-sf` SDP and 5-300x faster (reports/benchmarks/README.md:
# DIPC N = 30 about 0.4 s vs 0.5-1 s, Panda N = 30 about 0.2 s vs 45-100 s, where the SDP's last level also failed).
# The DIPC keeps the paper's history-feedback `hcc` (N = 10: it grows as O(N²) variables, docs/method.md 10) because
# the cs-weighted ablation is measured against it.
_DEFAULT_BASELINES = (_c("osc"), _c("hqp"))
_DEFAULT_STACKS: tuple[SuiteEntry, ...] = (
    SuiteEntry(
        "dipc_paper",
        # cs-weighted: the ablation (one SDP, summed costs, no hierarchy) shows what the hierarchy is worth
        (*_DEFAULT_BASELINES, _c("hcc"), _c("hcc-fast", **SF_STATE), _c("cs-weighted")),
        horizon=10,
        samples=1000,
        seeds=(0, 1, 2),
    ),
    SuiteEntry(
        "panda_reach",
        (*_DEFAULT_BASELINES, _c("hcc-fast", **SF_STATE)),
        horizon=10,
        samples=200,
        seeds=(0, 1),
        optional=True,
    ),
    SuiteEntry(
        "ur5_reach",
        (*_DEFAULT_BASELINES, _c("hcc-fast", **SF_STATE)),
        horizon=10,
        samples=200,
        seeds=(0, 1),
        optional=True,
    ),
)


def _default() -> Suite:
    return Suite(
        "default",
        "cross-section: DIPC (N = 10; osc, hqp, hcc, hcc-fast, cs-weighted), Panda and UR5 (N = 10; osc, hqp, "
        "hcc-fast); clarabel",
        _DEFAULT_STACKS,
        (*_DEFAULT_BASELINES, _c("hcc-fast", **SF_STATE)),
    )


def _paper() -> Suite:
    return Suite(
        "paper",
        "the paper's DIPC scenario (Table I): osc w/o, osc, hcc (and hcc-sf beside it); N = 30; 1000 runs",
        (
            SuiteEntry(
                "dipc_paper", (_c("osc"), _c("hcc"), _c("hcc-sf", **SF_STATE)), horizon=30, samples=1000, seeds=(0,)
            ),
        ),
        (_c("osc"), _c("hcc")),
    )


def _all_robots() -> Suite:
    """Every registered stack of every built-in robot, with osc, hqp and hcc-fast at the stack's own horizon.

    Stacks with torque limits (issue 7) also run the history formulation ``hcc``, which imposes them as input
    chance constraints (hcc-fast falls back to the hcc-sf SDP there; at their N = 10 the history SDP is the
    faster, 1-3 s per arm).
    """
    ctrls = (_c("osc"), _c("hqp"), _c("hcc-fast", **SF_STATE))
    entries = []
    for t in registry.names("tasks"):
        limited = resolve_task(t).torque_limit is not None
        entries.append(SuiteEntry(t, (*ctrls, _c("hcc")) if limited else ctrls, samples=200, seeds=(0,)))
    return Suite(
        "all-robots",
        "every built-in robot with its registered stacks: osc, hqp, hcc-fast (and hcc where torque limits are set)",
        tuple(entries),
        ctrls,
    )


def _scaling() -> Suite:
    """Solve time and SDP size against horizon, DoF and levels: the grid of :mod:`hccbench.scaling`."""
    from hccbench.scaling import scaling_suite

    return scaling_suite()


def robustness_suite() -> Suite:
    """One stack per built-in robot at 0, 5, 10 and 20 % link mass and inertia mismatch (docs/tasks.md).

    The controllers keep the nominal model; only the simulated plant changes (:mod:`hccbench.mismatch`), the same
    for every controller of a comparison, with the same noise. Stacks at their own horizon, 200 runs, seed 0.
    """
    ctrls = (*_DEFAULT_BASELINES, _c("hcc-fast", **SF_STATE))
    stacks = ("dipc_paper", "panda_reach", "ur5_reach", "z1_reach", "so101_reach", "talos_upper_reach")
    levels = (0.0, 0.05, 0.10, 0.20)  # fraction of every link's mass and rotational inertia
    entries = tuple(
        SuiteEntry(t, ctrls, samples=200, seeds=(0,), optional=True, transform=partial(mismatched_stack, fraction=f))
        for t in stacks
        for f in levels
    )
    return Suite(
        "robustness",
        "model mismatch: one stack per robot, link masses and inertias off by 0/5/10/20 %: osc, hqp, hcc-fast",
        entries,
        ctrls,
    )


def _smoke() -> Suite:
    """Seconds: OSC and HQP on the DIPC at N = 10, three seeds, few runs (tests and quick checks)."""
    ctrls = (_c("osc"), _c("hqp"))
    return Suite(
        "smoke",
        "seconds: osc and hqp on the DIPC at N = 10, 3 seeds, 8 runs",
        (SuiteEntry("dipc_paper", ctrls, horizon=10, samples=8, seeds=(0, 1, 2)),),
        ctrls,
    )


SUITES: dict[str, Callable[[], Suite]] = {
    "default": _default,
    "paper": _paper,
    "all-robots": _all_robots,
    "scaling": _scaling,
    "robustness": robustness_suite,
    "smoke": _smoke,
}


def get_suite(name: str) -> Suite:
    """The suite called ``name``.

    Raises:
        UsageError: Unknown suite (message lists the valid ones).
    """
    if name not in SUITES:
        raise UsageError(f"unknown suite '{name}' (valid: {', '.join(SUITES)})")
    return SUITES[name]()


# -- expansion -----------------------------------------------------------------------------------------------
def _uses_sdp(name: str) -> bool:
    return bool(getattr(registry.load("controllers", name), "uses_sdp", False))


def _fmt(v: Any) -> str:
    return f"{v:g}" if isinstance(v, float) else str(v)


def cell_label(controller: str, solver: str, settings: dict[str, Any]) -> str:
    """Human label of a cell: ``name[solver]{k=v,...}`` (solver and settings only when present)."""
    lab = controller + (f"[{solver}]" if solver else "")
    if settings:
        lab += "{" + ",".join(f"{k}={_fmt(v)}" for k, v in sorted(settings.items())) + "}"
    return lab


def _is_path(task: str) -> bool:
    return task.endswith(".toml") or "/" in task


def _select_entries(suite: Suite, f: Filters, notes: list[str]) -> list[SuiteEntry]:
    entries = list(suite.entries)
    if f.tasks:
        known = {e.task for e in entries}
        kept = [e for e in entries if e.task in f.tasks]
        for t in f.tasks:
            if t not in known:
                kept.append(SuiteEntry(t, suite.default_controllers))
        entries = kept
    out = []
    registered = set(registry.names("tasks"))
    for e in entries:
        if e.optional and not _is_path(e.task) and e.task not in registered:
            notes.append(f"suite '{suite.name}': task '{e.task}' is not registered, skipped")
            continue
        out.append(e)
    return out


def _controllers_of(e: SuiteEntry, f: Filters) -> list[ControllerSpec]:
    ctrls = list(e.controllers)
    if f.controllers:
        have = {c.name: c for c in ctrls}
        ctrls = [have.get(name, ControllerSpec(name)) for name in f.controllers]
    return ctrls


def _settings_for(c: ControllerSpec, uses_sdp: bool, f: Filters, notes: list[str]) -> dict[str, Any]:
    s = dict(c.settings)
    if uses_sdp:
        if f.sdp_time_limit is not None:
            declared = getattr(registry.load("controllers", c.name), "SETTINGS", ())
            if SDP_TIME_LIMIT_KEY in declared:
                s[SDP_TIME_LIMIT_KEY] = float(f.sdp_time_limit)
            elif (msg := f"controller '{c.name}' has no SDP time-limit setting; --sdp-time-limit ignored") not in notes:
                notes.append(msg)
        if f.accuracy is not None:
            s[ACCURACY_KEY] = f.accuracy
    if c.name == "hqp" and f.hqp_solver:
        s[HQP_SOLVER_KEY] = f.hqp_solver
    return s


def expand(suite: Suite, f: Filters | None = None, notes: list[str] | None = None) -> list[ComparisonPlan]:
    """Expand a suite with filters into comparisons.

    Args:
        suite: The suite.
        f: CLI filters (None: the suite as defined).
        notes: Receives one-line notes (skipped optional entries).

    Returns:
        The comparisons, in suite order (entry, then seed).

    Raises:
        UsageError: The cross product is empty (the message says which filter removed everything), or a
            negative/zero sample size or horizon.
    """
    f = f or Filters()
    notes = notes if notes is not None else []
    if f.samples is not None and f.samples < 1:
        raise UsageError(f"--samples must be a positive integer, got {f.samples}")
    if f.horizon is not None and f.horizon < 2:
        raise UsageError(f"--horizon must be an integer >= 2, got {f.horizon}")
    entries = _select_entries(suite, f, notes)
    if not entries:
        raise UsageError(
            f"no cells to run: suite '{suite.name}' has no task among {', '.join(f.tasks or [])} "
            f"(suite tasks: {', '.join(e.task for e in suite.entries)})"
        )
    plans: list[ComparisonPlan] = []
    robots_seen: list[str] = []
    for e in entries:
        stack = resolve_task(e.task)
        if e.transform is not None:
            stack = e.transform(stack)
        robots_seen.append(stack.robot)
        if f.robots and stack.robot not in f.robots:
            continue
        over: dict[str, Any] = {}
        horizon = f.horizon or e.horizon
        if horizon is not None:
            over["horizon"] = int(horizon)
        hcc = dict(e.hcc)
        if f.execution:
            hcc["execution"] = f.execution
        if hcc:
            over["hcc"] = hcc
        if over:
            stack = stack.with_overrides(**over)
        cells = [CellPlan(REFERENCE_CONTROLLER, "", {"noise": False}, NOISE_FREE_LABEL, reference=True)]
        for c in _controllers_of(e, f):
            sdp = _uses_sdp(c.name)
            settings = _settings_for(c, sdp, f, notes)
            solvers = (tuple(f.solvers) if f.solvers else (c.solvers or (DEFAULT_SOLVER,))) if sdp else ("",)
            for s in solvers:
                lab = cell_label(c.name, s, settings)
                if any(x.label == lab for x in cells):
                    continue
                cells.append(CellPlan(c.name, s, settings, lab, uses_sdp=sdp))
        samples = int(f.samples or e.samples)
        for seed in f.seeds if f.seeds is not None else e.seeds:
            plans.append(ComparisonPlan(stack, int(seed), samples, tuple(cells)))
    if not plans:
        raise UsageError(
            f"no cells to run: no task of suite '{suite.name}' is for robot(s) {', '.join(f.robots or [])} "
            f"(robots of the selected tasks: {', '.join(sorted(set(robots_seen)))})"
        )
    return plans


def describe(plans: Sequence[ComparisonPlan]) -> dict[str, Any]:
    """JSON-ready summary of an expansion (for the store's ``runs`` table and the report)."""
    stacks: dict[str, dict[str, Any]] = {}
    for p in plans:
        d = stacks.setdefault(
            p.stack.name,
            {
                "robot": p.stack.robot,
                "horizon": p.stack.horizon,
                "dt": p.stack.dt,
                "seeds": [],
                "samples": [],
            },
        )
        if p.seed not in d["seeds"]:
            d["seeds"].append(p.seed)
        if p.samples not in d["samples"]:
            d["samples"].append(p.samples)
        d["cells"] = [c.label for c in p.cells]
        d["hcc"] = dict(p.stack.hcc)
    return {"comparisons": len(plans), "cells": sum(len(p.cells) for p in plans), "stacks": stacks}


def with_seeds(entry: SuiteEntry, seeds: Sequence[int]) -> SuiteEntry:
    """Copy of an entry with other seeds (helper for custom suites)."""
    return replace(entry, seeds=tuple(seeds))
