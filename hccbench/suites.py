"""Named suites of comparisons, and their expansion (with the CLI filters) into cells.

A *suite* is a list of :class:`SuiteEntry` (a task stack with overrides: samples, seeds, HCC options, and only
where the suite is about horizons, a horizon) that each names its controllers explicitly (:class:`ControllerSpec`:
name, settings, SDP back-ends). Expanding a suite gives *comparisons* (:class:`ComparisonPlan`: one stack, one
seed, one sample size, every controller sharing one noise bank) made of *cells* (:class:`CellPlan`: one
controller, one back-end, one settings dict).

Suites are registered like every other plugin, in the entry-point group ``hccbench.suites`` (``name =
"module:factory"``, the factory returns a :class:`Suite`): the built-in ones below and the studies' suites (e.g.
``scaling`` from :mod:`hccbench.scaling`), so this module never imports a study and a study imports this one.

**One name, one experiment.** A task runs at the horizon in its file whether it is named (``--task
panda_reach``) or given by path (``--task tasks/panda_reach.toml``: a path to a registered task's file, or to a
file of the same name and bytes, is that task and selects its suite entry). Only ``--horizon N`` and suites whose
subject is the horizon (``scaling``) change it, and every such override is printed (a note) and stored (the
stack's configuration and :attr:`ComparisonPlan.file_horizon`).

CLI filters (:class:`Filters`) narrow or override a suite:

- ``--robot``/``--task`` keep the entries of those robots/tasks; a task the suite does not contain (a
  registered name or a TOML path) is added with the suite's default controllers;
- ``--controller`` replaces each entry's controller list (keeping the entry's settings of the controllers
  it already had);
- ``--solver`` replaces the back-end list of the controllers that solve with the back-end
  (:func:`hccbench.registry.backend_use` ``"required"``); it never multiplies a controller that uses it only as
  a fallback (``hcc-fast``: its result does not depend on the back-end unless the fallback runs, so the copies
  would be identical results ranked by time) nor one without a back-end;
- ``--set CONTROLLER.KEY=VALUE`` sets a declared setting of that controller (:mod:`hccbench.overrides`);
- ``--seed``/``--seeds``, ``--samples``, ``--horizon`` replace those of every entry;
- ``--execution`` overrides the stack's HCC execution mode, ``--hqp-solver`` the QP solver of the controllers
  that declare one, ``--sdp-time-limit``/``--accuracy`` the SDP settings of every SDP controller.

An empty result is a :class:`~hccbench.errors.UsageError` naming what matched nothing.

Adding a stack to a suite is one line in :data:`DEFAULT_STACKS` (or the suite's entry list).
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from functools import partial
from typing import Any

from hccbench import registry
from hccbench.errors import UnknownPluginError, UsageError
from hccbench.labels import NOISE_FREE_LABEL, REFERENCE_CONTROLLER, cell_label
from hccbench.mismatch import Mismatch
from hccbench.overrides import check_used, declared_settings, parse_set
from hccbench.taskfile import TaskStack, resolve_task

__all__ = [  # the labels are re-exported: studies build their cells with them
    "NOISE_FREE_LABEL",
    "REFERENCE_CONTROLLER",
    "CellPlan",
    "ComparisonPlan",
    "ControllerSpec",
    "Filters",
    "Suite",
    "SuiteEntry",
    "all_robots_suite",
    "cell_label",
    "default_suite",
    "describe",
    "expand",
    "get_suite",
    "paper_suite",
    "robustness_suite",
    "smoke_suite",
    "suite_names",
    "summary",
]

DEFAULT_SOLVER = "clarabel"  # docs/method.md 8.1

# Settings keys passed to SDP controllers for --sdp-time-limit (only to controllers that declare it in their
# settings, e.g. hcc: a limit for the whole stack's SDPs) and --accuracy, and for --hqp-solver to the controllers
# that declare a QP solver setting.
SDP_TIME_LIMIT_KEY = "time_limit"
ACCURACY_KEY = "accuracy"
QP_SOLVER_KEY = "qp_solver"
SF_STATE = {"hierarchy": "state"}  # hcc-sf solves the state-feedback hierarchy (docs/method.md 11), named explicitly


@dataclass(frozen=True)
class ControllerSpec:
    """A controller of a suite entry.

    Attributes:
        name: Registered controller name.
        settings: Constructor settings (``Controller(**settings)``).
        solvers: SDP back-end specs (controllers with ``uses_sdp``; empty: :data:`DEFAULT_SOLVER`).
        label: The cell label ("": :func:`hccbench.labels.cell_label` of name, back-end and settings); a study
            names its variants with it (the label also seeds the cell's bootstrap streams).
    """

    name: str
    settings: dict[str, Any] = field(default_factory=dict)
    solvers: tuple[str, ...] = ()
    label: str = ""


@dataclass(frozen=True)
class SuiteEntry:
    """One task stack of a suite with its overrides.

    Attributes:
        task: Registered task name or TOML path.
        controllers: Controllers compared on it (same noise bank).
        horizon: Horizon override ``N`` (None: the stack's own, the rule; only suites whose subject is the
            horizon set one, and it is printed and stored).
        samples: Monte-Carlo runs per comparison.
        seeds: Noise-bank seeds (one comparison each).
        hcc: Overrides of the stack's ``[hcc]`` options.
        optional: Skip (with a note) when the task is not registered, instead of failing.
        transform: Derives the compared stack from the loaded one before the overrides (e.g. fewer levels,
            :func:`hccbench.scaling.derive_stack`); None: the stack as loaded.
        pool_seeds: One comparison for all seeds, on the concatenation of the seeds' noise banks (every
            statistic is then computed on the pooled runs, e.g. the promise study), instead of one per seed.
        linear_model: Also run every policy on its linear model (S-2) with the same noise and store the
            linear-model metrics (``<task>.lin_promise``, :func:`hccbench.linear_model.linear_metrics`).
    """

    task: str
    controllers: tuple[ControllerSpec, ...]
    horizon: int | None = None
    samples: int = 100
    seeds: tuple[int, ...] = (0,)
    hcc: dict[str, Any] = field(default_factory=dict)
    optional: bool = False
    transform: Callable[[TaskStack], TaskStack] | None = None
    pool_seeds: bool = False
    linear_model: bool = False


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
        file_horizon: The horizon in the task's file (``stack.horizon`` differs only under an override).
        task: How the task was named: a registered task name, or the path of a file no registered task has.
        pool: Seeds whose banks are concatenated into this comparison's bank (``seed`` is the first; empty: the
            one bank of ``seed``); ``samples`` runs per seed.
        linear_model: Also evaluate every policy on its linear model (:attr:`SuiteEntry.linear_model`).
    """

    stack: TaskStack
    seed: int
    samples: int
    cells: tuple[CellPlan, ...]
    file_horizon: int = 0
    task: str = ""
    pool: tuple[int, ...] = ()
    linear_model: bool = False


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
    settings: dict[str, dict[str, Any]] = field(default_factory=dict)  # --set: controller -> {key: value}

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
            settings=parse_set(getattr(args, "set", None) or []),
        )


def _c(name: str, solvers: Sequence[str] = (), **settings: Any) -> ControllerSpec:
    return ControllerSpec(name, dict(settings), tuple(solvers))


# -- the built-in suites (entry points of group hccbench.suites) -----------------------------------------------
# default: a cross-section that finishes in minutes on 2 cores, every stack at the horizon of its file.
# The one recommended HCC (issue 12 item 6, docs/method.md 8.1 and 12): every suite but `paper` (and the studies
# that compare formulations) runs DEFAULT_HCC. It is `hcc-iter` without re-linearisation: the docs/method.md 11
# problem solved by the Riccati dual (`hcc-fast`) and re-solved with its terminal bounds tightened by the
# Monte-Carlo model error on its own iteration bank (docs/promise.md), because plain `hcc-fast` keeps its
# covariance promise on the linear model but not on the nonlinear arms: on the UR5 (1000 runs, seed 0, one paired
# comparison) its level-2 promise ratio is 1.105 [1.03, 1.21] and its level-1 variance 0.51x OSC's on two axes,
# against 1.04 [0.97, 1.14] and at most 0.47x for this variant; the targets table of every arm stack is
# reports/arms/README.md (python -m hccbench.arms). Re-linearisation (hcc-iter's default) is off: on every
# arm stack the first re-linearised iterate was infeasible (a lower level's terminal mean targets not reachable
# on the re-linearised model), so hcc-iter returned its base hcc-fast solve unchanged (all five arm stacks).
# The DIPC keeps the paper's history-feedback `hcc` beside it because the cs-weighted ablation is measured
# against it (at N = 30 one solve of about 10 s, shared by the seeds).
DEFAULT_HCC_NAME = "hcc-iter"
DEFAULT_HCC_SETTINGS: dict[str, Any] = {"relinearize": False}
DEFAULT_BASELINES = (_c("osc"), _c("hqp"))
DEFAULT_HCC = _c(DEFAULT_HCC_NAME, **DEFAULT_HCC_SETTINGS)
DEFAULT_STACKS: tuple[SuiteEntry, ...] = (
    SuiteEntry(
        "dipc_paper",
        # cs-weighted: the ablation (one SDP, summed costs, no hierarchy) shows what the hierarchy is worth
        (*DEFAULT_BASELINES, _c("hcc"), DEFAULT_HCC, _c("cs-weighted")),
        samples=1000,
        seeds=(0, 1, 2),
    ),
    SuiteEntry("panda_reach", (*DEFAULT_BASELINES, DEFAULT_HCC), samples=200, seeds=(0, 1), optional=True),
    SuiteEntry("ur5_reach", (*DEFAULT_BASELINES, DEFAULT_HCC), samples=200, seeds=(0, 1), optional=True),
)


def default_suite() -> Suite:
    """The ``default`` suite (``hccbench run``): a cross-section, every stack at its own horizon."""
    return Suite(
        "default",
        f"cross-section at each stack's own horizon: DIPC (osc, hqp, hcc, {DEFAULT_HCC_NAME}, cs-weighted), Panda "
        f"and UR5 (osc, hqp, {DEFAULT_HCC_NAME}); clarabel",
        DEFAULT_STACKS,
        (*DEFAULT_BASELINES, DEFAULT_HCC),
    )


def paper_suite() -> Suite:
    """The ``paper`` suite: the paper's DIPC scenario (Table I) at the file's N = 30, and its calibrated reference.

    ``dipc_paper``: osc w/o, osc, hcc (the paper's formulation) and hcc-sf beside it; ``dipc_paper_calibrated``
    (OSC gains calibrated to the paper's OSC w/o terminal means, :mod:`hccbench.calibration`): osc w/o, osc and
    hcc solved on that calibrated reference. 1000 runs, seed 0; rendered by ``hccbench report DIR --template
    paper`` (:mod:`hccbench.paper`).
    """
    return Suite(
        "paper",
        "the paper's DIPC scenario (Table I): osc w/o, osc, hcc (and hcc-sf beside it), and osc, hcc on the "
        "calibrated OSC reference; 1000 runs",
        (
            SuiteEntry("dipc_paper", (_c("osc"), _c("hcc"), _c("hcc-sf", **SF_STATE)), samples=1000, seeds=(0,)),
            SuiteEntry("dipc_paper_calibrated", (_c("osc"), _c("hcc")), samples=1000, seeds=(0,)),
        ),
        (_c("osc"), _c("hcc")),
    )


def all_robots_suite() -> Suite:
    """Every registered stack of every built-in robot, with osc, hqp and the default HCC at the stack's own horizon.

    Stacks with torque limits (issue 7) also run the history formulation ``hcc``, which imposes them as input
    chance constraints (hcc-fast, the default HCC's base, falls back to the hcc-sf SDP there).
    """
    ctrls = (_c("osc"), _c("hqp"), DEFAULT_HCC)
    entries = []
    for t in registry.names("tasks"):
        limited = resolve_task(t).torque_limit is not None
        entries.append(SuiteEntry(t, (*ctrls, _c("hcc")) if limited else ctrls, samples=200, seeds=(0,)))
    return Suite(
        "all-robots",
        f"every built-in robot with its registered stacks: osc, hqp, {DEFAULT_HCC_NAME} (and hcc where torque limits "
        "are set)",
        tuple(entries),
        ctrls,
    )


def mismatched_stack(stack: TaskStack, fraction: float, seed: int = 0) -> TaskStack:
    """``stack`` simulated with every link mass and inertia off by ``fraction`` (the ``robustness`` suite).

    The stack keeps its other settings (its own friction and delay, if it states a mismatch) and is renamed
    ``<name>-mm<percent>`` (e.g. ``panda_reach-mm10``) so that every level is its own row in a report.
    """
    base = stack.mismatch or Mismatch()
    mm = dataclasses.replace(base, mass=float(fraction), inertia=float(fraction), seed=int(seed))
    return stack.with_overrides(mismatch=mm, name=f"{stack.name}-mm{100 * fraction:g}")


def robustness_suite() -> Suite:
    """One stack per built-in robot at 0, 5, 10 and 20 % link mass and inertia mismatch (docs/tasks.md).

    The controllers keep the nominal model; only the simulated plant changes (:mod:`hccbench.mismatch`), the same
    for every controller of a comparison, with the same noise. Stacks at their own horizon, 200 runs, seed 0.
    """
    ctrls = (*DEFAULT_BASELINES, DEFAULT_HCC)
    stacks = ("dipc_paper", "panda_reach", "ur5_reach", "z1_reach", "so101_reach", "talos_upper_reach")
    levels = (0.0, 0.05, 0.10, 0.20)  # fraction of every link's mass and rotational inertia
    entries = tuple(
        SuiteEntry(t, ctrls, samples=200, seeds=(0,), optional=True, transform=partial(mismatched_stack, fraction=f))
        for t in stacks
        for f in levels
    )
    return Suite(
        "robustness",
        "model mismatch: one stack per robot, link masses and inertias off by 0/5/10/20 %: osc, hqp, "
        + DEFAULT_HCC_NAME,
        entries,
        ctrls,
    )


def smoke_suite() -> Suite:
    """Seconds: OSC and HQP on the DIPC, three seeds, few runs (tests and quick checks)."""
    ctrls = (_c("osc"), _c("hqp"))
    return Suite(
        "smoke",
        "seconds: osc and hqp on the DIPC, 3 seeds, 8 runs",
        (SuiteEntry("dipc_paper", ctrls, samples=8, seeds=(0, 1, 2)),),
        ctrls,
    )


def suite_names() -> list[str]:
    """Registered suite names, sorted (metadata only)."""
    return registry.names("suites")


def get_suite(name: str) -> Suite:
    """The suite called ``name`` (entry-point group ``hccbench.suites``).

    Raises:
        UsageError: Unknown suite (message lists the valid ones), or a suite plugin that returns no Suite.
    """
    try:
        factory = registry.load("suites", name)
    except UnknownPluginError as exc:
        close = f" Did you mean '{exc.close}'?" if exc.close else ""
        raise UsageError(f"unknown suite '{name}' (valid: {', '.join(exc.available)});{close}") from None
    suite = factory()
    if not isinstance(suite, Suite):
        raise UsageError(f"suite plugin '{name}' returned {type(suite).__name__}, not a Suite")
    return suite


# -- expansion -----------------------------------------------------------------------------------------------
def _is_path(task: str) -> bool:
    return task.endswith(".toml") or os.sep in task or "/" in task


def _task_file(task: str) -> str | None:
    """The real path of a task's file (a path, or a registered task whose loader names its file), else None."""
    if _is_path(task):
        return os.path.realpath(task)
    try:
        path = getattr(registry.load("tasks", task), "path", None)
    except UsageError:
        return None
    return os.path.realpath(path) if isinstance(path, str) and path else None


def _same_bytes(a: str, b: str) -> bool:
    try:
        with open(a, "rb") as fa, open(b, "rb") as fb:
            return fa.read() == fb.read()
    except OSError:
        return False


def _registered_name(task: str) -> str:
    """The registered name of a task given by the path of its file (the task itself otherwise).

    A path names a registered task when it is that task's file, or a file of the same name with the same bytes
    (e.g. ``tasks/panda_reach.toml`` of another checkout).
    """
    if not _is_path(task):
        return task
    path = os.path.realpath(task)
    for name in registry.names("tasks"):
        own = _task_file(name)
        if own is not None and (
            own == path or (os.path.basename(own) == os.path.basename(path) and _same_bytes(own, path))
        ):
            return name
    return task


def _select_entries(suite: Suite, f: Filters, notes: list[str]) -> list[SuiteEntry]:
    entries = list(suite.entries)
    if f.tasks:
        files = {e.task: _task_file(e.task) for e in entries}
        kept: list[SuiteEntry] = []
        for t in map(_registered_name, f.tasks):
            path = _task_file(t)
            hits = [e for e in entries if e.task == t or (path is not None and files[e.task] == path)]
            kept += [e for e in hits if e not in kept] if hits else [SuiteEntry(t, suite.default_controllers)]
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
    declared = declared_settings(c.name, registry.load("controllers", c.name))
    if uses_sdp:
        if f.sdp_time_limit is not None:
            if SDP_TIME_LIMIT_KEY in declared:
                s[SDP_TIME_LIMIT_KEY] = float(f.sdp_time_limit)
            elif (msg := f"controller '{c.name}' has no SDP time-limit setting; --sdp-time-limit ignored") not in notes:
                notes.append(msg)
        if f.accuracy is not None:
            s[ACCURACY_KEY] = f.accuracy
    if f.hqp_solver and QP_SOLVER_KEY in declared:
        s[QP_SOLVER_KEY] = f.hqp_solver
    s.update(f.settings.get(c.name, {}))
    return s


def _solvers_for(c: ControllerSpec, use: str, f: Filters) -> tuple[str, ...]:
    """Back-ends of one controller.

    ``--solver`` for those that solve with one, their own (or the default) for those that use one as a fallback
    only, ``("",)`` for those without.
    """
    if use == registry.BACKEND_NONE:
        return ("",)
    if use == registry.BACKEND_REQUIRED and f.solvers:
        return tuple(f.solvers)
    return c.solvers or (DEFAULT_SOLVER,)


def _horizon_notes(suite: Suite, plans: Sequence[ComparisonPlan], f: Filters, notes: list[str]) -> None:
    """One note per task whose horizon differs from its file's (``--horizon`` or the suite's own)."""
    moved: dict[tuple[str, int], list[int]] = {}
    for p in plans:
        if p.stack.horizon != p.file_horizon:
            hs = moved.setdefault((p.stack.name, p.file_horizon), [])
            if p.stack.horizon not in hs:
                hs.append(p.stack.horizon)
    who = f"--horizon {f.horizon}" if f.horizon is not None else f"suite '{suite.name}'"
    for (task, file_n), hs in moved.items():
        notes.append(f"{who}: {task} runs at N = {', '.join(map(str, sorted(hs)))} (its file: N = {file_n})")


def expand(suite: Suite, f: Filters | None = None, notes: list[str] | None = None) -> list[ComparisonPlan]:
    """Expand a suite with filters into comparisons.

    Args:
        suite: The suite.
        f: CLI filters (None: the suite as defined).
        notes: Receives one-line notes (skipped optional entries, horizon overrides, a ``--solver`` that no
            selected controller uses).

    Returns:
        The comparisons, in suite order (entry, then seed).

    Raises:
        UsageError: The cross product is empty (the message says which filter removed everything), a
            negative/zero sample size or horizon, or a ``--set`` for a controller the run does not compare.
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
        file_horizon = stack.horizon
        over: dict[str, Any] = {}
        horizon = f.horizon or e.horizon
        if horizon is not None and horizon != stack.horizon:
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
            cls = registry.load("controllers", c.name)
            sdp = bool(getattr(cls, "uses_sdp", False))
            settings = _settings_for(c, sdp, f, notes)
            backends = _solvers_for(c, registry.backend_use(cls), f)
            for s in backends:
                own = c.label if len(backends) == 1 else f"{c.label}[{s}]"
                lab = own if c.label else cell_label(c.name, s, settings)
                if any(x.label == lab for x in cells):
                    continue
                cells.append(CellPlan(c.name, s, settings, lab, uses_sdp=sdp))
        samples = int(f.samples or e.samples)
        seeds = [int(s) for s in (f.seeds if f.seeds is not None else e.seeds)]
        if e.pool_seeds:
            pool = tuple(seeds)
            plans.append(
                ComparisonPlan(stack, pool[0], samples, tuple(cells), file_horizon, e.task, pool, e.linear_model)
            )
        else:
            for seed in seeds:
                plans.append(
                    ComparisonPlan(stack, seed, samples, tuple(cells), file_horizon, e.task, (), e.linear_model)
                )
    if not plans:
        raise UsageError(
            f"no cells to run: no task of suite '{suite.name}' is for robot(s) {', '.join(f.robots or [])} "
            f"(robots of the selected tasks: {', '.join(sorted(set(robots_seen)))})"
        )
    check_used(f.settings, {c.controller for p in plans for c in p.cells if not c.reference})
    _horizon_notes(suite, plans, f, notes)
    if f.solvers:
        used = {
            c.controller
            for p in plans
            for c in p.cells
            if c.solver
            and registry.backend_use(registry.load("controllers", c.controller)) == registry.BACKEND_REQUIRED
        }
        if not used:
            notes.append(
                f"--solver {','.join(f.solvers)}: no selected controller solves with an SDP back-end, so it changes "
                "nothing (`hccbench list controllers` shows which do; hcc-fast uses one only as a fallback)"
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
                "file_horizon": p.file_horizon,
                "dt": p.stack.dt,
                "seeds": [],
                "samples": [],
            },
        )
        for seed in p.pool or (p.seed,):
            if seed not in d["seeds"]:
                d["seeds"].append(seed)
        if p.samples not in d["samples"]:
            d["samples"].append(p.samples)
        d["cells"] = [c.label for c in p.cells]
        d["hcc"] = dict(p.stack.hcc)
    return {"comparisons": len(plans), "cells": sum(len(p.cells) for p in plans), "stacks": stacks}


def summary(suite: Suite) -> dict[str, Any]:
    """``hccbench list suites`` row: name, description, comparisons, cells and horizons (per task and overall)."""
    plans = expand(suite)
    horizons: dict[str, list[int]] = {}
    for p in plans:
        hs = horizons.setdefault(p.stack.name, [])
        if p.stack.horizon not in hs:
            hs.append(p.stack.horizon)
    return {
        "name": suite.name,
        "description": suite.description,
        "comparisons": len(plans),
        "cells": sum(len(p.cells) for p in plans),
        "horizons": sorted({h for hs in horizons.values() for h in hs}),
        "task_horizons": {t: sorted(hs) for t, hs in horizons.items()},
        "file_horizons": sorted({p.file_horizon for p in plans}),
    }
