"""The paper reproduction, a study on the harness: Table I next to the published numbers, Fig. 1 and Fig. 2.

The study is the suite ``paper`` (:func:`hccbench.suites.paper_suite`) plus the template
``hccbench/templates/paper.md``::

    hccbench run --suite paper --out runs/paper                              # cells in runs/paper/results.sqlite
    hccbench report runs/paper --template paper --out reports/paper          # README.md, table1.json, figures

(``python -m hccbench.paper`` runs both). The suite compares, on one noise bank per stack (common random numbers,
:func:`hccbench.evaluate.evaluate`), on ``dipc_paper``: OSC without noise (the reference rollout, ``osc w/o``),
OSC with noise, ``hcc`` (the paper's history-feedback formulation) and ``hcc-sf`` (the per-stage formulation of
docs/method.md 11, an extra column); on ``dipc_paper_calibrated`` (OSC gains calibrated to the paper's OSC w/o
means, :mod:`hccbench.calibration`): OSC w/o, OSC w/ and ``hcc`` solved on that calibrated reference.

Every number of the report comes from the store (metrics, solver diagnostics, terminal samples and the per-stage
summaries of :func:`hccbench.evaluate.stage_summaries`), except the paper's published values, kept in
:data:`PAPER_TABLE_I` (source: Table I and the text of section IV of the seed paper), and the noise-floor check
of erratum E12 (:func:`per_step_reading`: a property of the task file, computed when the report is rendered).
Statistics are those of :func:`hccbench.metrics.compute_metrics` (terminal stage ``τ = N``, runs that did not
diverge):

* terminal mean per axis ``μ̂ = (1/S') Σ_s ϑ^{(s)}_N`` with a Student-t interval;
* L2 error ``‖μ̂ − ϑ^goal‖₂`` (Table I) and ``‖μ̂ − μ^d_N‖₂`` (to the HCC target), percentile bootstrap;
* unbiased variance per axis with a chi-square interval;
* ``Ratio = 100 · var(HCC w/) / var(OSC w/)`` %, paired percentile bootstrap (same runs, same indices);
* ``ours/paper`` per cell is the plain quotient of the two point values (no interval: the paper gives none).

Numbers are printed by :mod:`hccbench.fmt`, JSON written by :mod:`hccbench.jsonable`, the provenance block is
:func:`hccbench.report_sections.provenance_blocks` of the run's recorded environment.
"""

from __future__ import annotations

import argparse
import math
import string
import sys
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from hccbench import provenance
from hccbench.calibration import CALIBRATED_TASK, CALIBRATION_TOL, PAPER_OSC_WO
from hccbench.document import Block, from_template, load_template, render_markdown
from hccbench.errors import HccbenchError, UsageError
from hccbench.fmt import MISSING, given, num
from hccbench.hcc.report import SolveReport
from hccbench.jsonable import dumps
from hccbench.labels import NOISE_FREE_LABEL
from hccbench.scenario import Scenario
from hccbench.taskfile import TaskStack

# ---------------------------------------------------------------------------------------------------------
# The paper's published values: the ONLY typed-in numbers of this module.
# Source: "Hierarchical Task-Space Optimal Covariance Control with Chance Constraints", section IV, Table I
# ("Results of the numerical simulations") and the text around it (terminal means of the noise-free OSC run,
# scenario data); the project's seed paper (not shipped in the repository). Task 1 = end-effector position (x, y),
# task 2 = cart x. "Ratio" = |variance of HCC w/| / |variance of OSC w/| x 100 %. Sample size not stated.
# ---------------------------------------------------------------------------------------------------------
PAPER_SOURCE = (
    "Table I and section IV of 'Hierarchical Task-Space Optimal Covariance Control with Chance "
    "Constraints' (the seed paper)"
)
PAPER_TABLE_I: dict[str, Any] = {
    "sdp": {
        1: {"iterations": 12, "time_s": 809.4, "cost": 6557.8},
        2: {"iterations": 10, "time_s": 188.4, "cost": 14099.5},
    },
    "results": {
        # (task, quantity, axis) -> {column: value}; axis 0/1 = x/y of task 1, axis 0 = x of task 2
        (1, "mean", 0): {"OSC w/o": 4.919, "OSC w/": 6.261, "HCC w/": 4.925},
        (1, "mean", 1): {"OSC w/o": -0.003, "OSC w/": -0.033, "HCC w/": -0.011},
        (1, "l2_goal", None): {"OSC w/o": 0.419, "OSC w/": 1.761, "HCC w/": 0.425},
        (1, "var", 0): {"OSC w/": 1.236, "HCC w/": 0.021, "Ratio": 1.70},
        (1, "var", 1): {"OSC w/": 0.708, "HCC w/": 0.008, "Ratio": 1.13},
        (2, "mean", 0): {"OSC w/o": 6.551, "OSC w/": 7.326, "HCC w/": 6.580},
        (2, "l2_goal", None): {"OSC w/o": 0.449, "OSC w/": 0.326, "HCC w/": 0.420},
        (2, "var", 0): {"OSC w/": 0.632, "HCC w/": 0.019, "Ratio": 3.01},
    },
    # terminal means of the paper's noise-free OSC run (HCC's terminal mean constraints), section IV text
    "targets": {1: [4.9193, -0.0034], 2: [6.5506]},
    "platform": "MATLAB + CVX + MOSEK, laptop with a 3.4 GHz Intel Core i7",
}

PAPER_TASK = "dipc_paper"
TEMPLATE = "paper"
PAPER_AXES = {1: ("x", "y"), 2: ("x",)}  # the paper's axis names (task 1 "y" is our height axis "z")
ELLIPSE_LEVEL = 0.95  # probability mass of the Σ^d ellipse drawn in Fig. 2 (N(μ^d, Σ^d))
PAPER_SDP_TIMES = "809.4 s and 188.4 s"


@dataclass(frozen=True)
class ColumnSpec:
    """One column of our Table I: which store cell fills it and which paper column it is compared with.

    Attributes:
        name: Column name in the report and in the cell keys of ``table1.json``.
        task: Stack name of the cell.
        controller: Controller of the cell (``NOISE_FREE_LABEL`` for the noise-free reference).
        paper: The paper's column its values are compared with.
        note: Note on every cell of the column ("" for the paper's own columns).
        color: Plot colour.
    """

    name: str
    task: str
    controller: str
    paper: str
    note: str = ""
    color: str = "black"


COLUMN_SPECS: tuple[ColumnSpec, ...] = (
    ColumnSpec("OSC w/o", PAPER_TASK, NOISE_FREE_LABEL, "OSC w/o", color="black"),
    ColumnSpec("OSC w/", PAPER_TASK, "osc", "OSC w/", color="tab:red"),
    ColumnSpec("HCC w/", PAPER_TASK, "hcc", "HCC w/", color="tab:blue"),
    ColumnSpec("HCC-SF w/", PAPER_TASK, "hcc-sf", "HCC w/", "extra column; paper value is its HCC w/", "tab:green"),
    ColumnSpec("OSC w/o (calibrated)", CALIBRATED_TASK, NOISE_FREE_LABEL, "OSC w/o", "calibrated OSC gains", "0.4"),
    ColumnSpec("OSC w/ (calibrated)", CALIBRATED_TASK, "osc", "OSC w/", "calibrated OSC gains", "tab:orange"),
    ColumnSpec(
        "HCC w/ (calibrated reference)",
        CALIBRATED_TASK,
        "hcc",
        "HCC w/",
        "hcc on the calibrated OSC reference",
        "tab:purple",
    ),
)
# (ratio column, the column whose var_ratio metrics it shows, note): each ratio is against the OSC w/ of its stack
RATIO_SPECS: tuple[tuple[str, str, str], ...] = (
    ("Ratio", "HCC w/", ""),
    ("Ratio (HCC-SF)", "HCC-SF w/", "extra; paper value is its HCC/OSC ratio"),
    ("Ratio (calibrated)", "HCC w/ (calibrated reference)", "HCC (calibrated reference) / OSC w/ (calibrated)"),
)
MAIN_COLUMNS = ("OSC w/o", "OSC w/", "HCC w/")
FIGURE_COLUMNS = ("OSC w/o", "OSC w/", "HCC w/", "HCC-SF w/")  # Fig. 1 and 3: the paper stack's columns
SPEC_BY_NAME = {s.name: s for s in COLUMN_SPECS}

# Sentences whose wording depends on the data (the rest of the prose is in templates/paper.md).
HV_MORE = string.Template(
    "By this per-run measure HCC w/ violates the hierarchy *more* often than OSC w/. The errors are normalised by "
    "each task's own bound: OSC w/ misses both bounds, the lower task much more (E e = ${e1o} vs ${e2o}), whereas "
    "HCC w/ keeps the lower task inside its bound and misses the higher one on the nonlinear plant (E e = ${e1h} vs "
    "${e2h}; promise kept ratios in 3.3). The linear-model solution ranks the tasks correctly (both bounds met); the "
    "nonlinear execution of task 1 is what loses it."
)
HV_LESS = string.Template(
    "By this per-run measure HCC w/ violates the hierarchy less often than OSC w/ (E e = ${e1h} vs ${e2h} for HCC "
    "w/, ${e1o} vs ${e2o} for OSC w/)."
)
OSC_DIVERGED = string.Template(
    "${n} of the OSC w/ runs diverged (|x| > 10³ or non-finite) and are excluded from its statistics (docs/method.md "
    "7) and from the paired ratios; including them would only raise OSC's variance, so the OSC w/ variances are "
    "lower bounds and our ratios upper bounds in that respect."
)
PER_STEP_HCC = string.Template(
    "The `hcc` solve on that stack (loader check skipped) returns status `${status}` after ${seconds} s (${message})."
)
LOAD = string.Template(
    "The machine is shared (2 cores; 1-min load average ${load} when the run started), so wall times are upper "
    "bounds for an idle machine."
)
NOT_FULL = string.Template("**Not the full paper configuration:** ${what}.")
SDP_DAGGER = (
    "† setup + solve exceeds the task's wall time: this back-end's reported solve time includes its setup "
    "(Clarabel's own `solve_time` always does; the mark is set where the sum visibly exceeds the wall time), so the "
    "solve phase alone is about solve − setup."
)


# ============================================================================================ store data
@dataclass
class Column:
    """The store cell behind one report column.

    Attributes:
        spec: The column.
        cell: The store row (:meth:`hccbench.store.Store.cells`: label, status, error, metrics, info, times).
        terminal: Terminal task positions (S', n_i) per task, runs that did not diverge.
        stages: Per-stage summaries (:meth:`hccbench.store.Store.stage_summaries`).
    """

    spec: ColumnSpec
    cell: dict[str, Any]
    terminal: dict[str, np.ndarray] = field(default_factory=dict)
    stages: dict[str, dict[str, np.ndarray]] = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        """Status ``ok``."""
        return self.cell.get("status") == "ok"

    @property
    def metrics(self) -> dict[str, Any]:
        """:func:`hccbench.metrics.compute_metrics` of the cell."""
        return self.cell.get("metrics") or {}

    @property
    def info(self) -> dict[str, Any]:
        """The cell's diagnostics (the controller's solve report)."""
        return self.cell.get("info") or {}


@dataclass
class PaperData:
    """Everything the paper report shows, read from one store.

    Attributes:
        scenarios: Scenario per stack name (rebuilt from the task files; checked against the cells' configuration).
        columns: Columns with a successful cell, by column name.
        failed: Columns whose cell failed.
        run: The ``runs`` row of the run that planned these cells (argv, settings, environment, times).
        samples: Monte-Carlo runs per controller.
        seed: Noise-bank seed.
        solver: SDP back-end of the HCC cells.
    """

    scenarios: dict[str, Scenario]
    columns: dict[str, Column]
    failed: list[Column]
    run: dict[str, Any]
    samples: int
    seed: int
    solver: str

    @property
    def scenario(self) -> Scenario:
        """The paper stack's scenario."""
        return self.scenarios[PAPER_TASK]


def _stack_for(task: str, cfg: Mapping[str, Any]) -> TaskStack:
    """The registered stack ``task`` with the overrides that make its configuration equal ``cfg`` (or an error)."""
    from hccbench.store import canonical_json
    from hccbench.taskfile import resolve_task

    stack = resolve_task(task)
    over: dict[str, Any] = {}
    if cfg.get("horizon") is not None and int(cfg["horizon"]) != stack.horizon:
        over["horizon"] = int(cfg["horizon"])
    if isinstance(cfg.get("hcc"), Mapping) and dict(cfg["hcc"]) != dict(stack.hcc):
        over["hcc"] = dict(cfg["hcc"])
    stack = stack.with_overrides(**over) if over else stack
    mine = stack.config()
    if canonical_json(mine) != canonical_json(dict(cfg)):
        diff = sorted(k for k in set(mine) | set(cfg) if canonical_json(mine.get(k)) != canonical_json(cfg.get(k)))
        raise UsageError(
            f"the store's cells of task '{task}' were computed for another configuration (differs in: "
            f"{', '.join(diff)}); run the suite again (`hccbench run --suite paper --out DIR`)"
        )
    return stack


def load_paper_data(directory: str | Path) -> PaperData:
    """Read the cells of the last ``paper`` run of a store and rebuild their scenarios.

    Raises:
        UsageError: No store, no run of the paper stack in it, or cells computed for another configuration of a
            task file than the one installed (a stale store).
    """
    from hccbench.scenario import build_scenario
    from hccbench.store import Store

    d = Path(directory)
    store = Store.open_readonly(d)
    if store is None:
        raise UsageError(f"no results store in '{d}' (run `hccbench run --suite paper --out {d}` first)")
    try:
        runs = store.runs()

        def has_paper(r: Mapping[str, Any]) -> bool:
            return PAPER_TASK in (((r.get("settings") or {}).get("plan") or {}).get("stacks") or {})

        # the last run of the paper suite (else the last run that had the paper stack, e.g. a --task run)
        mine = [r for r in runs if has_paper(r)]
        plan = next((r for r in reversed(mine) if (r.get("settings") or {}).get("suite") == "paper"), None)
        plan = plan or (mine[-1] if mine else None)
        if plan is None:
            raise UsageError(
                f"the store in '{d}' has no run of task '{PAPER_TASK}' (run `hccbench run --suite paper --out {d}`)"
            )
        stacks = plan["settings"]["plan"]["stacks"]
        want = {
            t: (int(s["horizon"]), int(min(s["seeds"])), int(s["samples"][0]))
            for t, s in stacks.items()
            if t in (PAPER_TASK, CALIBRATED_TASK)
        }
        cells = [
            c for c in store.cells() if c["task"] in want and (c["horizon"], c["seed"], c["samples"]) == want[c["task"]]
        ]
        scenarios: dict[str, Scenario] = {}
        robot = None
        for t in want:
            mine = [c for c in cells if c["task"] == t]
            if not mine:
                continue
            stack = _stack_for(t, mine[0]["config"]["stack"])
            scenarios[t] = build_scenario(stack, robot=robot)
            robot = scenarios[t].robot
        columns: dict[str, Column] = {}
        failed: list[Column] = []
        for spec in COLUMN_SPECS:
            # the newest cell of a column: a store may also hold cells of older code (other keys, same plan)
            cell = max((c for c in cells if _fills(spec, c)), key=lambda c: c["finished_at"] or 0.0, default=None)
            if cell is None:
                continue
            col = Column(spec, cell)
            if col.ok:
                col.terminal = store.terminal(cell["cell_key"])
                col.stages = store.stage_summaries(cell["cell_key"])
                columns[spec.name] = col
            else:
                failed.append(col)
    finally:
        store.close()
    if PAPER_TASK not in scenarios:
        raise UsageError(f"the store in '{d}' has no cell of task '{PAPER_TASK}'")
    h = columns.get("HCC w/") or next((c for c in failed if c.spec.name == "HCC w/"), None)
    samples, seed = want[PAPER_TASK][2], want[PAPER_TASK][1]
    return PaperData(scenarios, columns, failed, plan, samples, seed, str(h.cell["solver"]) if h else "")


def _fills(spec: ColumnSpec, cell: Mapping[str, Any]) -> bool:
    if cell["task"] != spec.task:
        return False
    if spec.controller == NOISE_FREE_LABEL:
        return cell["label"] == NOISE_FREE_LABEL
    return cell["controller"] == spec.controller and cell["label"] != NOISE_FREE_LABEL


# ============================================================================================ small helpers
def ratio(ours: float | None, paper: float | None) -> float | None:
    """``ours / paper`` (None when either is missing or the paper's value is zero)."""
    if ours is None or paper is None or paper == 0 or not math.isfinite(float(ours)):
        return None
    return float(ours) / float(paper)


def _mat(m: Any) -> str:
    if m is None:
        return MISSING
    a = np.atleast_2d(np.asarray(m, dtype=float))
    return "[" + "; ".join(", ".join(num(x) for x in row) for row in a) + "]"


def _given(v: Sequence[float]) -> str:
    """``[a, b, ...]`` of typed-in values (task-file gains, the paper's numbers), as typed."""
    return "[" + ", ".join(given(x) for x in v) + "]"


def _ord(i: int) -> str:
    return {1: "1st", 2: "2nd", 3: "3rd"}.get(i, f"{i}th")


def _metric_key(stack: TaskStack, task: int, quantity: str, axis: int | None) -> str:
    """``compute_metrics`` key of a Table I quantity (task 1-based)."""
    from hccbench.metrics import axis_names

    t = stack.tasks[task - 1]
    if quantity == "l2_goal":
        return f"{t.name}.l2_goal"
    ax = axis_names(t.map)[axis or 0]
    return f"{t.name}.{quantity}_{ax}"


def _row_label(task: int, quantity: str, axis: int | None) -> str:
    names = {"mean": "mean", "l2_goal": "L2 error", "var": "variance"}
    ax = "" if axis is None else " " + PAPER_AXES[task][axis]
    return f"{_ord(task)} task {names[quantity]}{ax}"


def _value(metrics: Mapping[str, Any], key: str) -> tuple[float | None, list[float | None] | None, str]:
    v = metrics.get(key)
    ci = metrics.get(key + ".ci")
    method = metrics.get(key + ".ci_method") or ""
    return (None if v is None else float(v)), ci, str(method)


# ============================================================================================ Table I cells
@dataclass
class Cell:
    """One Table I cell with our value next to the paper's.

    Attributes:
        key: Unique id, e.g. ``"task1.var_x|HCC w/"``.
        row: Human row label, e.g. ``"1st task variance x"``.
        column: A :data:`COLUMN_SPECS` name, a :data:`RATIO_SPECS` name, or ``SDP``.
        ours: Our value (None: not available, e.g. a failed run).
        ci: Our 95 % confidence interval ``[lo, hi]`` or None (deterministic or not computed).
        ci_method: How ``ci`` was computed (``"exact"`` for deterministic values).
        paper: The paper's value (None: the paper gives none).
        ratio: ``ours / paper``.
        metric: Source key in :func:`hccbench.metrics.compute_metrics` or the solve report.
        note: Free text (e.g. "not comparable").
    """

    key: str
    row: str
    column: str
    ours: float | None
    ci: list[float | None] | None
    ci_method: str
    paper: float | None
    ratio: float | None
    metric: str
    note: str = ""

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready."""
        return {
            "key": self.key,
            "row": self.row,
            "column": self.column,
            "ours": self.ours,
            "ci": self.ci,
            "ci_method": self.ci_method,
            "paper": self.paper,
            "ratio": self.ratio,
            "metric": self.metric,
            "note": self.note,
        }


def sdp_task_info(info: Mapping[str, Any] | None) -> list[dict[str, Any]]:
    """Per-task SDP diagnostics of an HCC cell, priority order, from its typed solve report.

    Reads the cell's ``info`` as a :class:`hccbench.hcc.report.SolveReport` (one schema for every HCC formulation).

    Returns:
        Dicts with ``name``, ``status``, ``objective``, ``setup_time`` (back-end setup, s), ``solve_time``
        (back-end solve, s), ``wall_time`` (the task's whole solve incl. assembly, s), ``build_time``
        (assembly, s), ``iterations``, ``cg_rounds``, ``n_vars``, ``n_rows``, ``largest_psd``, ``n_psd``.
    """
    rep = SolveReport.from_json(dict(info)) if isinstance(info, Mapping) and info else None
    if rep is None:
        return []
    out = []
    for lv in rep.levels:
        d = lv.details
        rounds = d.get("cg_rounds")
        if rounds is None and isinstance(d.get("chance_rounds"), list):
            rounds = len(d["chance_rounds"]) or None
        setup, solve, wall = lv.setup_time, lv.solve_time, lv.wall_time
        # Clarabel's own solve_time includes its setup; detected from the data: setup + solve > task wall time
        incl = wall > 0 and setup + solve > 1.001 * wall + 1e-3
        sol = d.get("solver") if isinstance(d.get("solver"), dict) else {}
        note = sol.get("message") or lv.message or ""
        out.append(
            {
                "solver_message": str(note),
                "solve_includes_setup": bool(incl),
                "name": lv.name,
                "status": lv.solver_status or lv.status,
                "objective": lv.objective,
                "setup_time": setup,
                "solve_time": solve,
                "wall_time": wall,
                "build_time": lv.build_time,
                "iterations": lv.iterations,
                "cg_rounds": rounds,
                "n_vars": lv.sizes.get("n_vars"),
                "n_rows": lv.sizes.get("n_rows"),
                "largest_psd": lv.sizes.get("largest_psd"),
                "n_psd": lv.sizes.get("n_psd"),
            }
        )
    return out


def table_cells(stack: TaskStack, columns: Mapping[str, Column]) -> list[Cell]:
    """Every cell of Table I (our columns of :data:`COLUMN_SPECS` that have a cell) with ours, CI, paper, ratio."""
    cells: list[Cell] = []
    for (task, q, axis), paper_vals in PAPER_TABLE_I["results"].items():
        key = _metric_key(stack, task, q, axis)
        row = _row_label(task, q, axis)
        suffix = "" if axis is None else "_" + PAPER_AXES[task][axis]
        for spec in COLUMN_SPECS:
            if spec.name not in columns or spec.paper not in paper_vals:
                continue
            col = columns[spec.name]
            ours, ci, method = _value(col.metrics, key)
            if spec.controller == NOISE_FREE_LABEL and ours is not None:
                ci, method = None, "exact (one noise-free run)"
            paper = paper_vals[spec.paper]
            cells.append(
                Cell(
                    f"task{task}.{q}{suffix}|{spec.name}",
                    row,
                    spec.name,
                    ours,
                    ci,
                    method or MISSING,
                    paper,
                    ratio(ours, paper),
                    key,
                    spec.note,
                )
            )
        if "Ratio" in paper_vals:
            rkey = key.replace(".var_", ".var_ratio_")
            for rc, src, note in RATIO_SPECS:
                if src not in columns:
                    continue
                ours, ci, method = _value(columns[src].metrics, rkey)
                cells.append(
                    Cell(
                        f"task{task}.ratio_{PAPER_AXES[task][axis or 0]}|{rc}",
                        f"{row} ratio (%)",
                        rc,
                        ours,
                        ci,
                        method or MISSING,
                        paper_vals["Ratio"],
                        ratio(ours, paper_vals["Ratio"]),
                        rkey,
                        note,
                    )
                )
    hcc = columns.get("HCC w/")
    hinfo = sdp_task_info(hcc.info if hcc else None)
    for i in (1, 2):
        p = PAPER_TABLE_I["sdp"][i]
        d = hinfo[i - 1] if len(hinfo) >= i else {}
        name = d.get("name", stack.tasks[i - 1].name if len(stack.tasks) >= i else "?")
        for q, ours, paper, metric, note in (
            ("time (s)", d.get("wall_time"), p["time_s"], f"info.levels.{name}.wall_time",
             "ours: assembly + every constraint-generation solve (back-end setup + solve)"),
            ("optimal cost", d.get("objective"), p["cost"], f"info.levels.{name}.objective",
             "not comparable: we penalise deviations from the reference, the paper the absolute state (E9)"),
            ("iterations", d.get("iterations"), p["iterations"], f"info.levels.{name}.iterations",
             "ours: interior-point iterations summed over constraint-generation rounds; the paper does not define "
             "its count"),
        ):  # fmt: skip
            v: float | None = None if ours is None or not math.isfinite(float(ours)) else float(ours)
            if v is not None and q == "iterations":
                v = int(round(v))  # a count
            cells.append(
                Cell(f"sdp{i}.{q.split()[0]}|SDP", f"SDP {_ord(i)} task {q}", "SDP", v, None, "exact (one solve)",
                     paper, ratio(v, paper), metric, note)
            )  # fmt: skip
    return cells


# ============================================================================================ beyond Table I
def constrained_chance(m: Mapping[str, Any], task: str, used: int, level: float = 0.95) -> dict[str, Any]:
    """Chance-constraint satisfaction over the stages the SDP constrains, ``τ = 1..N−1``.

    ``m[f"{task}.chance"]`` lists ``P̂(‖x_{i,τ} − μ̂_{i,τ}‖ ≤ ε_i)`` for ``τ = 1..N``; returns its minimum over
    ``τ ≤ N−1``, the stage, and the Clopper-Pearson interval of that fraction over ``used`` runs.
    """
    from hccbench.metrics import clopper_pearson

    frac = m.get(f"{task}.chance")
    if not frac or len(frac) < 2 or used < 1:
        return {"min": None, "stage": None, "ci": None}
    inner = np.asarray(frac[:-1], dtype=float)
    k = int(np.argmin(inner))
    ci = clopper_pearson(int(round(inner[k] * used)), used, level)
    return {"min": float(inner[k]), "stage": k + 1, "ci": None if ci is None else [float(ci[0]), float(ci[1])]}


def linear_vs_mc(stack: TaskStack, col: Column) -> list[dict[str, Any]]:
    """Per task: linear-model predicted ``Σ_N`` vs ``Σ^d`` vs nonlinear Monte-Carlo ``Σ̂_N`` (positions).

    Ratios are ``λ_max(A, B)`` = the smallest ``c`` with ``A ⪯ c B`` (1 = the bound is met with equality):
    ``pred/Σ^d`` (the linear promise), ``MC/Σ^d`` ("promise kept": ≤ 1 means kept), ``MC/pred``.
    """
    from hccbench.metrics import largest_generalized_eig, unbiased_covariance

    out = []
    pred_cov = col.stages.get("pred_cov", {})
    for t in stack.tasks:
        pos = col.terminal.get(t.name)
        mc = unbiased_covariance(pos) if pos is not None and pos.shape[0] >= 2 else None
        pc = None
        if t.name in pred_cov:
            pc = np.asarray(pred_cov[t.name], dtype=float)[-1, : t.dim, : t.dim]
            pc = 0.5 * (pc + pc.T)
        e: dict[str, Any] = {
            "task": t.name,
            "sigma_d": np.asarray(t.sigma_d).tolist(),
            "pred_cov": None if pc is None else pc.tolist(),
            "mc_cov": None if mc is None else mc.tolist(),
            "pred_over_sigma_d": None if pc is None else float(largest_generalized_eig(pc, t.sigma_d)),
            "mc_over_sigma_d": None if mc is None else float(largest_generalized_eig(mc, t.sigma_d)),
        }
        try:
            e["mc_over_pred"] = None if (pc is None or mc is None) else float(largest_generalized_eig(mc, pc))
        except np.linalg.LinAlgError:
            e["mc_over_pred"] = None
        out.append(e)
    return out


def absolute_state_cost(stack: TaskStack, col: Column, task: int) -> dict[str, float | None]:
    """The state part of the paper's cost on the ABSOLUTE task state, ``E Σ_{τ=0}^{N} x_τᵀ R_x x_τ`` (E9).

    ``x_τ = [ϑ_τ; J q̇_τ]`` of task ``task`` (0-based). Two estimates from the per-stage summaries: the
    linear-model prediction ``Σ_τ (μ_τᵀ R_x μ_τ + tr(R_x Σ_τ))`` and the Monte-Carlo average, the same formula
    with the sample mean and the population covariance ``(S'−1)/S' · Σ̂_τ`` (equal to the mean over the runs of
    ``Σ_τ x_τᵀ R_x x_τ``). Our SDP costs penalise deviations from the reference instead; this shows the size of the
    paper's kind of cost for our trajectories (torque terms omitted: the paper's ``R_u`` is ill-sized, E7).
    """
    t = stack.tasks[task]
    R = np.asarray(t.Rx, dtype=float)

    def cost(m: np.ndarray, C: np.ndarray) -> float:
        return float(np.einsum("ti,ij,tj->", m, R, m) + np.einsum("ij,tji->", R, C))

    mc = None
    m, C = col.stages.get("stage_mean", {}).get(t.name), col.stages.get("stage_cov", {}).get(t.name)
    used = int(col.metrics.get("used") or 0)
    if m is not None and C is not None and used >= 1:
        mc = cost(m, C * ((used - 1) / used))
    lin = None
    pm, pC = col.stages.get("pred_mean", {}).get(t.name), col.stages.get("pred_cov", {}).get(t.name)
    if pm is not None and pC is not None:
        lin = cost(pm, pC)
    return {"linear": lin, "monte_carlo": mc}


def per_step_reading(stack: TaskStack, solver: str | None = "clarabel", attempt: bool = True) -> dict[str, Any]:
    """Erratum E12 made concrete: the paper scenario under the per-step noise reading (``C = [I; 0]``).

    Computes, for both readings, the last-step noise floor ``J_i(q^d_N) W J_i(q^d_N)ᵀ · s`` (``s = Δt`` or 1)
    of every task's terminal covariance against ``Σ^d`` (:func:`hccbench.scenario.noise_floors`), the scenario
    check's verdict (:func:`hccbench.scenario.check_noise_floors`) and, if ``attempt``, the status of the
    ``hcc`` solve on the per-step stack (``hccbench.evaluate.prepare``). A property of the task file, not of a run.
    """
    from hccbench.scenario import build_scenario, check_noise_floors, noise_floors

    out: dict[str, Any] = {"per_step_variance": (np.diag(stack.W) * stack.dt).tolist(), "readings": {}}
    robot = None
    for mode in ("intensity", "per-step"):
        st = stack.with_overrides(noise_mode=mode)
        sc = build_scenario(st, robot=robot, check_floor=False)
        robot = sc.robot
        floors = noise_floors(sc)
        rows = []
        for t, f in zip(st.tasks, floors, strict=True):
            gap = float(np.linalg.eigvalsh(np.asarray(t.sigma_d) - f).min())
            rows.append(
                {
                    "task": t.name,
                    "floor_diag": np.diag(f).tolist(),
                    "sigma_d_diag": np.diag(t.sigma_d).tolist(),
                    "min_eig_sigma_d_minus_floor": gap,
                }
            )
        try:
            check_noise_floors(sc)
            verdict = "accepted"
        except HccbenchError as exc:
            verdict = str(exc).splitlines()[0]
        entry: dict[str, Any] = {"floors": rows, "loader": verdict}
        if attempt and mode == "per-step":
            from hccbench.evaluate import prepare

            pol, secs = prepare(sc, "hcc", solver or "clarabel", {})
            entry["hcc_status"] = pol.status
            entry["hcc_message"] = pol.message
            entry["hcc_seconds"] = secs
        out["readings"][mode] = entry
    return out


# ============================================================================================ figures
def _stage_mean_sd(col: Column, task: str, dim: int) -> tuple[np.ndarray, np.ndarray]:
    """Per-stage Monte-Carlo mean and standard deviation (ddof = 1) of a task's positions, (N+1, dim) each."""
    m = np.asarray(col.stages["stage_mean"][task], dtype=float)[:, :dim]
    C = np.asarray(col.stages["stage_cov"][task], dtype=float)
    sd = np.sqrt(np.maximum(np.diagonal(C, axis1=1, axis2=2)[:, :dim], 0.0))
    return m, sd


def figure_tasks(path: Path, scenario: Scenario, columns: Mapping[str, Column]) -> Path:
    """Fig. 1: EE x, EE y (height) and cart x against time, mean and ±2σ tube per controller, splines dotted."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    st = scenario.stack
    N, dt = st.horizon, st.dt
    t = np.arange(N + 1) * dt
    tf = np.linspace(0.0, N * dt, 200)
    panels = [(0, 0, "(a) end-effector x [m]"), (0, 1, "(b) end-effector y (height) [m]"), (1, 0, "(c) cart x [m]")]
    targets = scenario.terminal_targets()
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.4))
    for ax, (ti, a, title) in zip(axes, panels, strict=True):
        ref = scenario.refs[ti]
        ax.plot(tf, [ref(s)[0][a] for s in tf], ":", color="0.35", lw=1.6, label="spline reference")
        for name in FIGURE_COLUMNS:
            col = columns.get(name)
            if col is None or "stage_mean" not in col.stages:
                continue
            mu, sd = _stage_mean_sd(col, st.tasks[ti].name, st.tasks[ti].dim)
            c = col.spec.color
            ax.plot(t, mu[:, a], "-", color=c, lw=1.8 if name != "OSC w/o" else 1.2, label=f"{name} mean")
            if name == "HCC-SF w/":  # the extra column: tube edges only, so that HCC w/'s tube stays readable
                for sgn in (-2, 2):
                    ax.plot(
                        t, mu[:, a] + sgn * sd[:, a], "--", color=c, lw=0.9, label=f"{name} ±2σ" if sgn < 0 else None
                    )
            elif name != "OSC w/o":
                ax.fill_between(
                    t, mu[:, a] - 2 * sd[:, a], mu[:, a] + 2 * sd[:, a], color=c, alpha=0.18, lw=0, label=f"{name} ±2σ"
                )
        ax.plot([N * dt], [st.tasks[ti].goal[a]], "*", color="0.2", ms=11, label="goal")
        ax.plot([N * dt], [targets[ti][a]], "x", color="tab:blue", ms=9, mew=2, label="HCC target μ^d_N")
        ax.set_title(title)
        ax.set_xlabel("t [s]")
        ax.grid(alpha=0.3)
    h, lab = axes[0].get_legend_handles_labels()
    fig.legend(h, lab, loc="lower center", ncol=min(len(lab), 6), fontsize=8, frameon=False)
    fig.tight_layout(rect=(0, 0.1, 1, 1))
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _ellipse_xy(center: np.ndarray, cov: np.ndarray, level: float) -> np.ndarray:
    """Boundary (200, 2) of ``{x : (x−c)ᵀ Σ^{-1} (x−c) ≤ χ²_2(level)}``."""
    from scipy import stats

    r = math.sqrt(float(stats.chi2.ppf(level, 2)))
    ev, V = np.linalg.eigh(0.5 * (cov + cov.T))
    th = np.linspace(0, 2 * np.pi, 200)
    circ = np.stack([np.cos(th), np.sin(th)])
    return (center[:, None] + r * V @ (np.sqrt(np.maximum(ev, 0))[:, None] * circ)).T


def figure_terminal(path: Path, scenario: Scenario, columns: Mapping[str, Column]) -> Path:
    """Fig. 2: EE terminal scatter (OSC w/, HCC w/) with the Σ^d ellipse; cart-x histograms for both."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    st = scenario.stack
    t1, t2 = st.tasks[0].name, st.tasks[1].name if len(st.tasks) > 1 else None
    targets = scenario.terminal_targets()
    fig, axes = plt.subplots(1, 3, figsize=(15, 5.4), gridspec_kw={"width_ratios": [1.25, 1, 1]})
    ax = axes[0]
    shown: list[np.ndarray] = []
    for name in ("OSC w/", "HCC w/"):
        col = columns.get(name)
        if col is None or t1 not in col.terminal:
            continue
        p = col.terminal[t1]
        shown.append(p)
        ax.scatter(p[:, 0], p[:, 1], s=6, alpha=0.45, color=col.spec.color, label=f"{name} ({p.shape[0]} runs)")
        if name == "HCC w/" and p.shape[0] >= 3:
            e = _ellipse_xy(p.mean(axis=0), np.cov(p.T), ELLIPSE_LEVEL)
            ax.plot(
                e[:, 0], e[:, 1], "--", color="navy", lw=1.2, label=f"HCC w/ Monte-Carlo {ELLIPSE_LEVEL:.0%} ellipse"
            )
    keep_in_view = [np.asarray(targets[0], dtype=float)[None], np.asarray(st.tasks[0].goal, dtype=float)[None]]
    sig = np.asarray(st.tasks[0].sigma_d, dtype=float)
    if sig.shape == (2, 2):
        e = _ellipse_xy(np.asarray(targets[0], dtype=float), sig, ELLIPSE_LEVEL)
        keep_in_view.append(e)
        ax.plot(e[:, 0], e[:, 1], "-", color="k", lw=1.6, label=f"Σ^d {ELLIPSE_LEVEL:.0%} ellipse at μ^d_N")
    ax.plot(*st.tasks[0].goal, "*", color="0.2", ms=12, label="goal")
    ax.plot(*targets[0], "x", color="k", ms=9, mew=2, label="HCC target μ^d_N")
    title = "(a) end-effector terminal positions"
    if shown:  # view: the central 98 % of the runs per axis (outliers would shrink the HCC cloud to a dot)
        pts = np.vstack(shown)
        lo = np.minimum(np.quantile(pts, 0.01, axis=0), np.vstack(keep_in_view).min(axis=0))
        hi = np.maximum(np.quantile(pts, 0.99, axis=0), np.vstack(keep_in_view).max(axis=0))
        pad = 0.08 * (hi - lo)
        lo, hi = lo - pad, hi + pad
        ax.set_xlim(lo[0], hi[0])
        ax.set_ylim(lo[1], hi[1])
        ax.set_aspect("equal", adjustable="box")  # keeps these limits (the box takes the aspect)
        outside = int((np.any(pts < lo, axis=1) | np.any(pts > hi, axis=1)).sum())
        if outside:
            title += f"\n({outside} OSC/HCC runs outside this view)"
    else:
        ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("end-effector x [m]")
    ax.set_ylabel("end-effector y (height) [m]")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.13), ncol=2, frameon=False)
    s2 = math.sqrt(float(np.asarray(st.tasks[1].sigma_d).reshape(-1)[0])) if t2 else None
    for ax, name, title in ((axes[1], "OSC w/", "(b) cart x, OSC w/"), (axes[2], "HCC w/", "(c) cart x, HCC w/")):
        col = columns.get(name)
        ax.set_title(title)
        ax.set_xlabel("cart x [m]")
        ax.grid(alpha=0.3)
        if col is None or t2 is None or t2 not in col.terminal:
            ax.text(0.5, 0.5, "no run", transform=ax.transAxes, ha="center")
            continue
        p = col.terminal[t2][:, 0]
        ax.hist(p, bins=30, color=col.spec.color, alpha=0.7, label=f"{name} ({p.size} runs)")
        ax.axvline(float(targets[1][0]), color="k", lw=1.5, label="HCC target μ^d_N")
        ax.axvline(float(st.tasks[1].goal[0]), color="0.3", ls=":", lw=1.5, label="goal")
        if s2 is not None:
            for sgn in (-2, 2):
                ax.axvline(
                    float(targets[1][0]) + sgn * s2,
                    color="k",
                    ls="--",
                    lw=0.9,
                    label="μ^d_N ± 2√Σ^d" if sgn < 0 else None,
                )
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


# ============================================================================================ blocks
def cell_row(c: Cell) -> list[str]:
    """The Markdown row of one cell in the side-by-side table (the format the tests parse)."""
    ci = MISSING if not c.ci or c.ci[0] is None or c.ci[1] is None else f"[{num(c.ci[0])}, {num(c.ci[1])}]"
    return [c.row, c.column, num(c.ours), ci, c.ci_method, given(c.paper), num(c.ratio), c.note]


def compact_table(cells: Sequence[Cell]) -> Block:
    """Table I in the paper's layout: one row per quantity, ``ours (paper)`` for the paper's own columns."""
    present = {c.column for c in cells}
    cols = [s.name for s in COLUMN_SPECS if s.name in present] + [r for r, _, _ in RATIO_SPECS if r in present]
    rows: dict[str, dict[str, Cell]] = {}
    for c in cells:
        if c.column != "SDP":
            rows.setdefault(c.row.replace(" ratio (%)", ""), {})[c.column] = c
    body = []
    for r, by in rows.items():
        line = [r]
        for col in cols:
            c = by.get(col)
            if c is None:
                line.append("")
            elif col in MAIN_COLUMNS or col == "Ratio":
                line.append(f"{num(c.ours)} ({given(c.paper)})")
            else:
                line.append(num(c.ours))
        body.append(line)
    return Block("table", ["Table I: ours (paper)", *cols], body)


def _ci(ci: Any) -> str:
    return MISSING if not ci or ci[0] is None or ci[1] is None else f"[{num(ci[0])}, {num(ci[1])}]"


def sdp_blocks(data: PaperData) -> tuple[list[Block], bool]:
    """The per-task SDP table of the HCC columns and whether a back-end's solve time includes its setup."""
    rows = []
    cols = [*data.columns.values(), *data.failed]
    for name in ("HCC w/", "HCC-SF w/", "HCC w/ (calibrated reference)"):
        col = next((c for c in cols if c.spec.name == name), None)
        if col is None:
            continue
        backend = col.info.get("backend") or col.info.get("solver") or col.cell.get("solver")
        for d in sdp_task_info(col.info):
            rows.append(
                [name, d["name"], f"`{backend}`", d["status"], num(d["objective"]), num(d["setup_time"]),
                 num(d["solve_time"]) + (" †" if d["solve_includes_setup"] else ""), num(d["wall_time"]),
                 num(d["iterations"]), num(d["cg_rounds"]), num(d["n_vars"]), num(d["n_rows"]),
                 f"{num(d['largest_psd'])} / {num(d['n_psd'])}", d["solver_message"]]
            )  # fmt: skip
        rows.append([name, "(whole prepare)", f"`{backend}`", col.cell["status"], *[""] * 3,
                     num(col.cell.get("prepare_time")), *[""] * 6])  # fmt: skip
    if not rows:
        return [Block("p", "No SDP diagnostics (the HCC run is missing).")], False
    header = ["run", "task", "back-end", "status", "optimal cost J_i", "setup (s)", "solve (s)", "task wall (s)",
              "IPM iterations", "CG rounds", "#variables", "#rows", "largest PSD / #PSD",
              "back-end message (last round)"]  # fmt: skip
    return [Block("table", header, rows)], any("†" in r[6] for r in rows)


def beyond_blocks(data: PaperData) -> dict[str, list[Block]]:
    """Section 3: errors to the target and chance, hierarchy violation, linear vs Monte-Carlo, diverged runs."""
    st = data.scenario.stack
    tnames = [t.name for t in st.tasks]
    chance, hv, div = [], [], []
    for name, col in data.columns.items():
        m = col.metrics
        for t in tnames:
            cin = constrained_chance(m, t, int(m.get("used") or 0))
            chance.append(
                [name, t, num(m.get(f"{t}.l2_goal")), num(m.get(f"{t}.l2_target")), _ci(m.get(f"{t}.l2_target.ci")),
                 num(m.get(f"{t}.e_mean")), num(m.get(f"{t}.chance_min")), _ci(m.get(f"{t}.chance_min.ci")),
                 num(m.get(f"{t}.chance_min_stage")), num(cin["min"]), _ci(cin["ci"]), num(cin["stage"]),
                 f"{num(m.get(f'{t}.chance_eta'))} / {num(m.get(f'{t}.chance_eps'))}", num(m.get(f"{t}.promise")),
                 _ci(m.get(f"{t}.promise.ci"))]
            )  # fmt: skip
        for k in range(len(tnames)):
            for i in range(k + 1, len(tnames)):
                key = f"{tnames[k]}>{tnames[i]}"
                l2k, l2i = m.get(f"{tnames[k]}.l2_goal"), m.get(f"{tnames[i]}.l2_goal")
                claim = None if l2k is None or l2i is None else bool(l2k > l2i)
                hv.append(
                    [name, key, num(m.get(f"hv_frac.{key}")), _ci(m.get(f"hv_frac.{key}.ci")),
                     num(m.get(f"hv_mean.{key}")), num(m.get(f"hv_diff.{key}")), _ci(m.get(f"hv_diff.{key}.ci")),
                     num(claim)]
                )  # fmt: skip
        div.append(
            [name, num(m.get("samples")), num(m.get("diverged")), _ci(m.get("diverged_frac.ci")),
             num(m.get("clip_events")), num(m.get("clip_runs"))]
        )  # fmt: skip
    lin = []
    for name in ("HCC w/", "HCC-SF w/", "HCC w/ (calibrated reference)"):
        col = data.columns.get(name)
        if col is None:
            continue
        stack = data.scenarios[col.spec.task].stack
        for e in linear_vs_mc(stack, col):
            lin.append(
                [name, e["task"], _mat(e["sigma_d"]), _mat(e["pred_cov"]), _mat(e["mc_cov"]),
                 num(e["pred_over_sigma_d"]), num(e["mc_over_sigma_d"]), num(e["mc_over_pred"])]
            )  # fmt: skip
    return {
        "chance_table": [
            Block(
                "table",
                [
                    "column",
                    "task",
                    "L2 to goal",
                    "L2 to μ^d_N",
                    "95 % CI",
                    "e_mean",
                    "chance min τ ≤ N",
                    "95 % CI",
                    "at stage",
                    "chance min τ ≤ N−1",
                    "95 % CI",
                    "at stage",
                    "η / ε",
                    "promise",
                    "95 % CI",
                ],
                chance,
            )
        ],  # fmt: skip
        "hv_table": [
            Block(
                "table",
                [
                    "column",
                    "pair",
                    "HV_frac",
                    "95 % CI",
                    "HV_mean",
                    "E(e_1 − e_2)",
                    "95 % CI",
                    "paper's test: L2_1 > L2_2",
                ],
                hv,
            )
        ],  # fmt: skip
        "linear_table": [
            Block(
                "table",
                [
                    "column",
                    "task",
                    "Σ^d",
                    "linear prediction Σ_N",
                    "Monte-Carlo Σ̂_N",
                    "pred/Σ^d",
                    "MC/Σ^d (promise kept ≤ 1)",
                    "MC/pred",
                ],
                lin,
            )
        ]
        if lin
        else [Block("p", "No HCC run with linear predictions.")],  # fmt: skip
        "diverged_table": [
            Block(
                "table",
                [
                    "column",
                    "runs",
                    "diverged (excluded)",
                    "95 % CI of the fraction",
                    "clipped torque components",
                    "runs with clipping",
                ],
                div,
            )
        ],  # fmt: skip
    }


def calibration_blocks(data: PaperData, cells: Sequence[Cell]) -> tuple[list[Block], dict[str, str]]:
    """Section 6: documented vs calibrated gains, the noise-free ends, and Table I with the calibrated columns."""
    cal = data.scenarios.get(CALIBRATED_TASK)
    fields = {"cal_task": CALIBRATED_TASK, "cal_tol": num(CALIBRATION_TOL, "m"), "cal_max_error": MISSING,
              "cal_within": "not run"}  # fmt: skip
    if cal is None:
        return [
            Block("p", f"The store has no cell of `{CALIBRATED_TASK}`: the calibrated columns are missing.")
        ], fields
    st, cs = data.scenario.stack, cal.stack
    ends = {}
    for key, sc in (("documented", data.scenario), ("calibrated", cal)):
        t = sc.terminal_targets()
        ends[key] = np.array([t[0][0], t[0][1], t[1][0]], dtype=float)
    paper = np.asarray(PAPER_OSC_WO, dtype=float)
    err = float(np.max(np.abs(ends["calibrated"] - paper)))
    fields.update(cal_max_error=num(err, "m"), cal_within="within" if err <= CALIBRATION_TOL else "NOT within")
    gains = [
        ["documented (`dipc_paper`)", given(st.kp), given(st.kd), _given(st.damping), _mat(ends["documented"]),
         _mat(ends["documented"] - paper)],
        [f"calibrated (`{CALIBRATED_TASK}`)", given(cs.kp), given(cs.kd), _given(cs.damping), _mat(ends["calibrated"]),
         _mat(ends["calibrated"] - paper)],
        ["paper (Table I, OSC w/o)", MISSING, MISSING, MISSING, _given(PAPER_OSC_WO),
         _mat(np.zeros(3))],
    ]  # fmt: skip
    side = []
    by = {(c.row, c.column): c for c in cells}
    for row in dict.fromkeys(c.row for c in cells if c.column != "SDP"):
        pairs = [("OSC w/o", "OSC w/o (calibrated)"), ("OSC w/", "OSC w/ (calibrated)"),
                 ("HCC w/", "HCC w/ (calibrated reference)"), ("Ratio", "Ratio (calibrated)")]  # fmt: skip
        line, any_cell = [row.replace(" ratio (%)", " (ratio %)")], False
        for a, b in pairs:
            ca, cb = by.get((row, a)), by.get((row, b))
            if ca is None and cb is None:
                line += ["", ""]
                continue
            any_cell = True
            paper_v = (ca or cb).paper  # type: ignore[union-attr]
            line += [f"{num(ca.ours if ca else None)} → {num(cb.ours if cb else None)}", given(paper_v)]
        if any_cell:
            side.append(line)
    header = ["quantity", "OSC w/o: doc → cal", "paper", "OSC w/: doc → cal", "paper", "HCC w/: doc → cal ref",
              "paper", "Ratio: doc → cal", "paper"]  # fmt: skip
    return [
        Block("table", ["OSC gains", "K_p (1/s²)", "K_d (1/s)", "damped-inverse λ",
                        "noise-free end (EE x, EE y, cart x) m", "minus the paper's"], gains),
        Block("p", "Table I with the documented gains (first number) and the calibrated ones (second number):"),
        Block("table", header, side),
    ], fields  # fmt: skip


# ============================================================================================ the report
def _stack_text(st: TaskStack) -> str:
    return (
        f"`{st.name}`: N = {st.horizon}, Δt = {st.dt} s, {st.substeps} substeps, noise mode `{st.noise_mode}`, chance "
        f"`{st.hcc.get('chance', 'lmax')}` on `{st.hcc.get('chance_state', 'full')}` state, hierarchy "
        f"`{st.hcc.get('hierarchy')}`, execution `{st.hcc.get('execution')}`"
    )


def _command(argv: Any) -> str:
    if not isinstance(argv, list | tuple) or not argv:
        return ""
    head = Path(str(argv[0])).name
    return provenance.portable_text(" ".join([head, *map(str, argv[1:])]))


def run_blocks(data: PaperData, state: provenance.GitState, command: str) -> dict[str, list[Block]]:
    """The banner of a reduced configuration, the run's provenance table and the modified-tree banners."""
    st = data.scenario.stack
    env = data.run.get("environment") or {}
    run_git = env.get("git") if isinstance(env.get("git"), Mapping) else {}
    labelled = []
    if st.horizon != 30:
        labelled.append(f"horizon N = {st.horizon} instead of the paper's 30")
    if st.hcc.get("chance", "lmax") == "off":
        labelled.append("chance constraints OFF")
    if "HCC w/" not in data.columns:
        labelled.append("the `hcc` run FAILED (see Failures) — HCC columns are empty")
    started, finished = data.run.get("started_at"), data.run.get("finished_at")
    wall = None if started is None or finished is None else float(finished) - float(started)
    rows = [
        ["run command", f"`{_command(data.run.get('argv'))}`"],
        ["render command", f"`{provenance.portable_text(command)}`" if command else MISSING],
        ["Monte-Carlo runs per controller", num(data.samples)],
        ["noise-bank seed", num(data.seed)],
        ["common random numbers", "yes: one noise bank (initial states and process noise) per stack, shared by its "
         "controllers"],
        ["scenario", _stack_text(st)],
        ["SDP back-end", f"`{data.solver}`"],
        ["git commit of the run", f"`{run_git.get('label') or 'unknown'}`"],
        ["git commit of the rendering", f"`{state.label}`"],
        ["wall time of the run", num(wall, "s")],
        ["1-min load average at the start", num(_load(data))],
        ["confidence intervals", "95 %; methods per cell (t: Student-t of the mean; chi-square: of the variance; "
         "bootstrap-percentile(-paired): 1000 resamples over runs, paired = same indices for HCC and OSC; "
         "clopper-pearson: of a fraction)"],
    ]  # fmt: skip
    banners = []
    if state.dirty:
        banners.append(Block("note", provenance.dirty_banner(state).removeprefix("> ")))
    if run_git.get("dirty"):
        banners.append(Block("note", f"**The cells were computed from a modified work tree** (`{run_git['label']}`)."))
    return {
        "labelled": [Block("note", NOT_FULL.substitute(what="; ".join(labelled)))] if labelled else [],
        "run_table": [Block("table", ["", ""], rows)],
        "banners": banners,
    }


def _load(data: PaperData) -> float | None:
    la = (data.run.get("environment") or {}).get("loadavg")
    return float(la[0]) if isinstance(la, list) and la else None


def discussion(
    data: PaperData, cells: Sequence[Cell], ps: Mapping[str, Any] | None
) -> tuple[dict[str, Any], dict[str, list[Block]]]:
    """The numbers of section 5 (the template's prose) and its two tables (noise floors, reference ends)."""
    from hccbench.metrics import axis_names

    sc = data.scenario
    st = sc.stack
    cols = data.columns
    mh, mo = (cols[c].metrics if c in cols else {} for c in ("HCC w/", "OSC w/"))
    hcc = cols.get("HCC w/")
    tn = [t.name for t in st.tasks]
    # (a) E12
    pe = (ps or {}).get("readings", {}).get("per-step", {})
    floor_rows = [
        [mode, f["task"], _mat(f["floor_diag"]), _mat(f["sigma_d_diag"]), num(f["min_eig_sigma_d_minus_floor"])]
        for mode, e in (ps or {}).get("readings", {}).items()
        for f in e["floors"]
    ]
    per_step_hcc = ""
    if "hcc_status" in pe:
        msg = pe.get("hcc_message") or "no message"
        per_step_hcc = PER_STEP_HCC.substitute(status=pe["hcc_status"], seconds=num(pe.get("hcc_seconds")), message=msg)
    # (b) the reference's end against the paper's
    targets = sc.terminal_targets()
    ref_rows = []
    for i, t in enumerate(st.tasks):
        p = PAPER_TABLE_I["targets"].get(i + 1)
        diff = None if p is None else np.asarray(targets[i]) - np.asarray(p)
        ref_rows.append([t.name, _mat(targets[i]), _given(p) if p else MISSING, _mat(diff)])
    # (c) cost
    c1, c2 = (next((c for c in cells if c.key == f"sdp{i}.optimal|SDP"), None) for i in (1, 2))
    abs_cost = MISSING
    if hcc is not None:
        parts = []
        for i, t in enumerate(st.tasks):
            a = absolute_state_cost(st, hcc, i)
            parts.append(
                f"task {i + 1} ({t.name}): {num(a['linear'])} (linear model), {num(a['monte_carlo'])} (Monte-Carlo)"
            )
        abs_cost = "; ".join(parts)
    # (d) hierarchy
    k = f"{tn[0]}>{tn[-1]}"
    e = {
        "e1o": num(mo.get(f"{tn[0]}.e_mean")), "e2o": num(mo.get(f"{tn[-1]}.e_mean")),
        "e1h": num(mh.get(f"{tn[0]}.e_mean")), "e2h": num(mh.get(f"{tn[-1]}.e_mean")),
    }  # fmt: skip
    ho, hh = mo.get(f"hv_frac.{k}"), mh.get(f"hv_frac.{k}")
    hv_sentence = "" if ho is None or hh is None else (HV_MORE if hh > ho else HV_LESS).substitute(e)
    # (e) linear vs Monte-Carlo
    lin = MISSING
    if hcc is not None:
        lin = "; ".join(
            f"{x['task']}: prediction/Σ^d = {num(x['pred_over_sigma_d'])}, "
            f"Monte-Carlo/Σ^d = {num(x['mc_over_sigma_d'])}"
            for x in linear_vs_mc(st, hcc)
        )
    # (f) the OSC baseline, (g) SDP times
    ax1, ax2 = axis_names(st.tasks[0].map), axis_names(st.tasks[-1].map)
    div = mo.get("diverged")
    sdp_times = ", ".join(
        f"{d['name']}: {num(d['wall_time'])} s (back-end setup {num(d['setup_time'])} s, in the solver "
        f"{num(d['solve_time'])} s{' incl. setup' if d['solve_includes_setup'] else ''}, {num(d['iterations'])} "
        "iterations)"
        for d in (sdp_task_info(hcc.info) if hcc else [])
    )
    load = _load(data)
    fields = {
        "dt": st.dt, "per_step_var": _mat(np.diag(st.W) * st.dt), "per_step_loader": pe.get("loader", MISSING),
        "per_step_hcc": per_step_hcc,
        "kp": given(st.kp), "kd": given(st.kd), "damping": str(tuple(float(x) for x in st.damping)),
        "posture_damping": given(st.posture_damping),
        "cost1": num(c1.ours if c1 else None), "cost2": num(c2.ours if c2 else None), "abs_cost": abs_cost,
        "l2o1": num(mo.get(f"{tn[0]}.l2_goal")), "l2o2": num(mo.get(f"{tn[-1]}.l2_goal")),
        "l2h1": num(mh.get(f"{tn[0]}.l2_goal")), "l2h2": num(mh.get(f"{tn[-1]}.l2_goal")),
        "hvo": num(ho), "hvh": num(hh), "hv_sentence": hv_sentence,
        "linear_vs_mc": lin, "sigma_q": num(math.sqrt(st.q_cov[0, 0])),
        "osc_var1": _mat([mo.get(f"{tn[0]}.var_{a}") for a in ax1]),
        "osc_var2": _mat([mo.get(f"{tn[-1]}.var_{a}") for a in ax2]),
        "osc_mean_x": num(mo.get(f"{tn[0]}.mean_{ax1[0]}")),
        "osc_diverged": OSC_DIVERGED.substitute(n=int(div)) if div else "",
        "solver": data.solver, "sdp_times": sdp_times or MISSING, "paper_sdp_times": PAPER_SDP_TIMES,
        "load": LOAD.substitute(load=num(load)) if load is not None else "",
        "substeps": st.substeps, "n_joints": sc.robot.n,
    }  # fmt: skip
    floor_header = ["reading", "task", "noise floor (diag)", "Σ^d (diag)", "λ_min(Σ^d − floor)"]
    return fields, {
        "floor_table": [Block("table", floor_header, floor_rows)] if floor_rows else [],
        "reference_table": [Block("table", ["task", "our μ^d_N (OSC w/o)", "paper's μ_N", "difference"], ref_rows)],
    }


def failure_blocks(data: PaperData) -> list[Block]:
    """Section 7: every failed cell with its status and message, and columns without a cell."""
    items = [
        f"`{c.cell['label']}` on `{c.spec.task}` ({c.spec.name}, back-end `{c.cell.get('solver') or MISSING}`): status "
        f"`{c.cell['status']}` after {num(c.cell.get('prepare_time'))} s — {c.cell.get('error') or 'no message'}"
        for c in data.failed
    ]
    failed = {c.spec.name for c in data.failed}
    missing = [s.name for s in COLUMN_SPECS if s.name not in data.columns and s.name not in failed]
    if missing:
        items.append("columns without a cell in the store: " + ", ".join(missing))
    return [Block("ul", items)] if items else [Block("p", "None: every cell of the suite is ok.")]


def table1_payload(data: PaperData, cells: Sequence[Cell], ps: Mapping[str, Any] | None) -> dict[str, Any]:
    """The content of ``table1.json``: every cell, linear vs Monte-Carlo, the calibration, E12, the failures."""
    st, cols = data.scenario.stack, data.columns
    cal = data.scenarios.get(CALIBRATED_TASK)
    return {
        "source": PAPER_SOURCE,
        "samples": data.samples,
        "seed": data.seed,
        "horizon": st.horizon,
        "task": st.name,
        "solver": data.solver,
        "cells": [c.as_dict() for c in cells],
        "linear_vs_mc": {
            name: linear_vs_mc(data.scenarios[cols[name].spec.task].stack, cols[name])
            for name in ("HCC w/", "HCC-SF w/", "HCC w/ (calibrated reference)")
            if name in cols
        },
        "calibration": {
            "task": CALIBRATED_TASK,
            "tolerance_m": CALIBRATION_TOL,
            "paper_osc_wo": list(PAPER_OSC_WO),
            "gains": None if cal is None else {"kp": cal.stack.kp, "kd": cal.stack.kd, "damping": cal.stack.damping},
        },
        "per_step": ps,
        "failed": [
            {"label": c.cell["label"], "task": c.spec.task, "status": c.cell["status"], "message": c.cell.get("error")}
            for c in data.failed
        ],
    }


def build_paper_report(
    data: PaperData, out: Path, *, command: str = "", state: provenance.GitState | None = None, per_step: bool = True
) -> tuple[list[Block], dict[str, Any]]:
    """The report's blocks (template ``paper``) and the ``table1.json`` payload; writes the two figures into ``out``.

    Args:
        data: :func:`load_paper_data` of the store.
        out: Output directory (figures are written here).
        command: The render command line, for the provenance table.
        state: Git state of the rendering checkout (None: read here).
        per_step: Compute the E12 per-step check (one ``hcc`` attempt on the per-step stack, about a second).
    """
    from hccbench.report_sections import provenance_blocks

    sc, cols = data.scenario, data.columns
    state = state if state is not None else provenance.git_state()
    cells = table_cells(sc.stack, cols)
    ps = per_step_reading(sc.stack, data.solver or "clarabel") if per_step else None
    sdp, dagger = sdp_blocks(data)
    cal_blocks, cal_fields = calibration_blocks(data, cells)
    disc_fields, disc_blocks = discussion(data, cells, ps)
    fields: dict[str, Any] = {
        "task": sc.stack.name,
        "horizon": sc.stack.horizon,
        "paper_source": PAPER_SOURCE,
        "samples": num(data.samples),
        "seed": num(data.seed),
        "ellipse": f"{ELLIPSE_LEVEL:.0%}",
        "torque_limit": "none" if sc.torque_limit is None else _mat(sc.torque_limit),
        **disc_fields,
        **cal_fields,
    }
    cell_header = ["quantity", "column", "ours", "95 % CI", "CI method", "paper", "ours/paper", "note"]
    blocks: dict[str, list[Block]] = {
        **run_blocks(data, state, command),
        "cells_table": [Block("table", cell_header, [cell_row(c) for c in cells])],
        "compact_table": [compact_table(cells)],
        "sdp_table": sdp,
        "sdp_dagger": [Block("p", SDP_DAGGER)] if dagger else [],
        **beyond_blocks(data),
        "fig1": [Block("img", figure_tasks(out / "fig1_tasks.png", sc, cols).name, "Fig. 1")],
        "fig2": [Block("img", figure_terminal(out / "fig2_terminal.png", sc, cols).name, "Fig. 2")],
        **disc_blocks,
        "calibration": cal_blocks,
        "failures": failure_blocks(data),
        "provenance": provenance_blocks(data.run.get("environment") or {}),
    }
    return from_template(load_template(TEMPLATE), fields, blocks), table1_payload(data, cells, ps)


def write_paper_report(
    directory: str | Path,
    out_dir: str | Path,
    *,
    allow_dirty: bool = False,
    command: str = "",
    per_step: bool = True,
) -> Path:
    """Render ``out_dir/README.md``, ``table1.json``, ``fig1_tasks.png`` and ``fig2_terminal.png`` from a store.

    Args:
        directory: Output directory of ``hccbench run --suite paper`` (holds ``results.sqlite``).
        out_dir: Report directory (created).
        allow_dirty: Render from a modified tree, or from cells a modified tree computed (recorded, with a banner).
        command: The render command line, for the provenance table.
        per_step: Compute the E12 per-step check (:func:`per_step_reading`).

    Returns:
        The path of ``README.md``.

    Raises:
        UsageError: No usable store (see :func:`load_paper_data`), or a modified tree without ``allow_dirty``.
    """
    state = provenance.git_state()
    provenance.require_clean(state, allow_dirty, "hccbench report --template paper")
    data = load_paper_data(directory)
    run_git = (data.run.get("environment") or {}).get("git") or {}
    if run_git.get("dirty") and not allow_dirty:
        raise UsageError(
            f"the cells in '{directory}' were computed from a modified work tree ('{run_git.get('label')}'); run the "
            "suite again from a clean checkout, or pass --allow-dirty"
        )
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    blocks, payload = build_paper_report(data, out, command=command, state=state, per_step=per_step)
    readme = out / "README.md"
    readme.write_text(provenance.portable_text(render_markdown(blocks)), encoding="utf-8")
    (out / "table1.json").write_text(dumps(provenance.portable(payload)) + "\n", encoding="utf-8")
    return readme


def report_command(args: argparse.Namespace) -> int:
    """``hccbench report DIR --template paper --out OUT [--allow-dirty]``."""
    out = getattr(args, "out", None)
    if not out:
        raise UsageError("--template paper needs --out (the report directory, e.g. reports/paper)")
    cmd = "hccbench " + " ".join(sys.argv[1:]) if sys.argv and sys.argv[0].endswith("hccbench") else ""
    path = write_paper_report(args.dir, out, allow_dirty=bool(getattr(args, "allow_dirty", False)), command=cmd)
    print(path)
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m hccbench.paper [--samples S] [--seed K] [--runs DIR] [--out OUT]``: run the suite, then render.

    Equivalent to ``hccbench run --suite paper --out DIR [--samples S --seed K --horizon N --solver B]`` followed by
    ``hccbench report DIR --template paper --out OUT``.
    """
    from hccbench import cli

    p = argparse.ArgumentParser(prog="python -m hccbench.paper", description=__doc__.splitlines()[0])
    p.add_argument("--samples", type=int, default=None, help="Monte-Carlo runs per controller (suite: 1000)")
    p.add_argument("--seed", type=int, default=None, help="noise-bank seed (suite: 0)")
    p.add_argument("--horizon", type=int, default=None, help="override N (labelled in the report)")
    p.add_argument("--solver", default=None, help="SDP back-end spec (suite: clarabel)")
    p.add_argument("--runs", default="runs/paper", help="store directory of the run (default runs/paper)")
    p.add_argument("--out", default="reports/paper", help="report directory (default reports/paper)")
    p.add_argument("--jobs", type=int, default=None, help="worker processes (default: the cores)")
    p.add_argument("--allow-dirty", action="store_true", help="render from a modified work tree ('+dirty', banner)")
    args = p.parse_args(argv)
    try:
        # a report names the commit that produced it: refused before any work unless --allow-dirty
        provenance.require_clean(provenance.git_state(), args.allow_dirty, "python -m hccbench.paper")
    except HccbenchError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    run = ["run", "--suite", "paper", "--out", args.runs, "--plain", "--no-report", "--allow-failures"]
    for flag, v in (("--samples", args.samples), ("--seed", args.seed), ("--horizon", args.horizon),
                    ("--solver", args.solver), ("--jobs", args.jobs)):  # fmt: skip
        if v is not None:
            run += [flag, str(v)]
    rc = cli.main(run)
    if rc not in (0, 3):
        return rc
    rep = [
        "report",
        args.runs,
        "--template",
        "paper",
        "--out",
        args.out,
        *(["--allow-dirty"] if args.allow_dirty else []),
    ]
    return cli.main(rep)


if __name__ == "__main__":
    raise SystemExit(main())
