"""The paper reproduction: Table I side by side with the published numbers, Fig. 1 and Fig. 2.

``python -m hccbench.paper --samples 1000 --seed 0 --out reports/paper [--solver clarabel]`` runs one
comparison on the paper scenario ``dipc_paper`` with common random numbers (one noise bank for every
controller, :func:`hccbench.evaluate.evaluate`): OSC without noise (the reference rollout ``scenario.X_ref``),
OSC with noise, ``hcc`` with noise (the paper's history-feedback formulation, always present) and, as an
extra column when it solves, ``hcc-sf`` (the per-stage formulation of docs/method.md section 11). It then writes
``OUT/README.md``, ``OUT/table1.json``, ``OUT/fig1_tasks.png`` and ``OUT/fig2_terminal.png``
(:func:`write_paper_report`).

Every number of the report is computed from the runs, except the paper's published values, which are kept
in :data:`PAPER_TABLE_I` (source: Table I and the text of section IV of the seed paper). Statistics are
those of :func:`hccbench.metrics.compute_metrics` (terminal stage ``τ = N``, runs that did not diverge):

* terminal mean per axis ``μ̂ = (1/S') Σ_s ϑ^{(s)}_N`` with a Student-t interval;
* L2 error ``‖μ̂ − ϑ^goal‖₂`` (Table I) and ``‖μ̂ − μ^d_N‖₂`` (to the HCC target), percentile bootstrap;
* unbiased variance per axis with a chi-square interval;
* ``Ratio = 100 · var(HCC w/) / var(OSC w/)`` %, paired percentile bootstrap (same runs, same indices);
* ``ours/paper`` per cell is the plain quotient of the two point values (no interval: the paper gives none).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from hccbench import provenance
from hccbench.errors import HccbenchError, UsageError
from hccbench.hcc.report import SolveReport

if TYPE_CHECKING:
    from hccbench.results import ControllerRun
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

COLUMNS = ("OSC w/o", "OSC w/", "HCC w/", "HCC-SF w/")  # our columns; HCC-SF w/ is an extra
MAIN_COLUMNS = ("OSC w/o", "OSC w/", "HCC w/")
PAPER_AXES = {1: ("x", "y"), 2: ("x",)}  # the paper's axis names (task 1 "y" is our height axis "z")
_COLORS = {"OSC w/o": "black", "OSC w/": "tab:red", "HCC w/": "tab:blue", "HCC-SF w/": "tab:green"}
ELLIPSE_LEVEL = 0.95  # probability mass of the Σ^d ellipse drawn in Fig. 2 (N(μ^d, Σ^d))


# ============================================================================================ small helpers
def fmt_num(v: Any, digits: int = 4) -> str:
    """Deterministic number format of the report: ``digits`` significant digits, ``–`` for None/NaN."""
    if v is None:
        return "–"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, int | np.integer):
        return str(int(v))
    x = float(v)
    if not math.isfinite(x):
        return "–"
    if x == 0.0:
        return "0"
    if abs(x) >= 1e5 or abs(x) < 1e-4:
        return f"{x:.{digits - 1}e}"
    return f"{x:.{digits}g}"


def fmt_ci(ci: Any, digits: int = 4) -> str:
    """``[lo, hi]`` of a confidence interval, ``–`` when there is none."""
    if ci is None or ci[0] is None or ci[1] is None:
        return "–"
    return f"[{fmt_num(ci[0], digits)}, {fmt_num(ci[1], digits)}]"


def ratio(ours: float | None, paper: float | None) -> float | None:
    """``ours / paper`` (None when either is missing or the paper's value is zero)."""
    if ours is None or paper is None or paper == 0 or not math.isfinite(float(ours)):
        return None
    return float(ours) / float(paper)


def column_of(run: ControllerRun) -> str | None:
    """Report column of a run: ``OSC w/o``, ``OSC w/``, ``HCC w/``, ``HCC-SF w/`` (None: not shown)."""
    if run.controller == "osc":
        return "OSC w/" if run.noise else "OSC w/o"
    if run.controller == "hcc" and run.noise:
        return "HCC w/"
    if run.controller == "hcc-sf" and run.noise:
        return "HCC-SF w/"
    return None


def terminal_positions(scenario: Scenario, run: ControllerRun, task: int) -> np.ndarray:
    """Terminal task positions ``ϑ_{i,N}`` (S', n_i) of the runs that did not diverge (0-based task)."""
    t = scenario.stack.tasks[task]
    xs = run.task_states[task] if run.task_states else scenario.task_states(run.rollouts.X)[task]
    keep = ~np.asarray(run.rollouts.diverged, dtype=bool)
    return np.asarray(xs, dtype=float)[keep, -1, : t.dim]


def _loadavg() -> list[float] | None:
    """1, 5, 15-minute load averages (None where the OS has none)."""
    import os

    try:
        return [float(x) for x in os.getloadavg()]
    except (OSError, AttributeError):
        return None


# ============================================================================================ Table I cells
@dataclass
class Cell:
    """One Table I cell with our value next to the paper's.

    Attributes:
        key: Unique id, e.g. ``"task1.var_x|HCC w/"``.
        row: Human row label, e.g. ``"1st task variance x"``.
        column: ``OSC w/o``, ``OSC w/``, ``HCC w/``, ``HCC-SF w/``, ``Ratio``, ``Ratio (HCC-SF)`` or ``SDP``.
        ours: Our value (None: not available, e.g. a failed run).
        ci: Our 95 % confidence interval ``[lo, hi]`` or None (deterministic or not computed).
        ci_method: How ``ci`` was computed (``"exact"`` for deterministic values).
        paper: The paper's value (None: the paper gives none, our extra).
        ratio: ``ours / paper``.
        metric: Source key in :func:`hccbench.metrics.compute_metrics` or the SDP info.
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


def _ord(i: int) -> str:
    return {1: "1st", 2: "2nd", 3: "3rd"}.get(i, f"{i}th")


def _metric_key(scenario: Scenario, task: int, quantity: str, axis: int | None) -> str:
    """``compute_metrics`` key of a Table I quantity (task 1-based)."""
    from hccbench.metrics import axis_names

    t = scenario.stack.tasks[task - 1]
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


def sdp_task_info(run: ControllerRun | None) -> list[dict[str, Any]]:
    """Per-task SDP diagnostics of an HCC run, priority order, from its typed solve report.

    Reads ``run.info`` as a :class:`hccbench.hcc.report.SolveReport` (one schema for every HCC formulation).

    Returns:
        Dicts with ``name``, ``status``, ``objective``, ``setup_time`` (back-end setup, s), ``solve_time``
        (back-end solve, s), ``wall_time`` (the task's whole solve incl. assembly, s), ``build_time``
        (assembly, s), ``iterations``, ``cg_rounds``, ``n_vars``, ``n_rows``, ``largest_psd``, ``n_psd``.
    """
    rep = SolveReport.from_json(run.info) if run is not None and isinstance(run.info, dict) else None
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


def table_cells(
    scenario: Scenario,
    runs: Mapping[str, ControllerRun],
    metrics: Mapping[str, Mapping[str, Any]],
) -> list[Cell]:
    """Every cell of Table I (and the extra HCC-SF column) with ours, CI, paper and ours/paper."""
    by_col = _by_column(runs)
    mcol = {c: metrics.get(r.label, {}) for c, r in by_col.items()}
    cells: list[Cell] = []
    for (task, q, axis), paper_vals in PAPER_TABLE_I["results"].items():
        key = _metric_key(scenario, task, q, axis)
        row = _row_label(task, q, axis)
        cols = [c for c in (*MAIN_COLUMNS, "HCC-SF w/") if c in paper_vals or c == "HCC-SF w/"]
        for col in cols:
            if col == "HCC-SF w/":
                if col not in by_col or "HCC w/" not in paper_vals:
                    continue
                paper, note = paper_vals["HCC w/"], "extra column; paper value is its HCC w/"
            else:
                paper, note = paper_vals[col], ""
            ours, ci, method = _value(mcol.get(col, {}), key)
            if col == "OSC w/o" and ours is not None:
                ci, method = None, "exact (one noise-free run)"
            cells.append(
                Cell(
                    f"task{task}.{q}{'' if axis is None else '_' + PAPER_AXES[task][axis]}|{col}",
                    row,
                    col,
                    ours,
                    ci,
                    method or "–",
                    paper,
                    ratio(ours, paper),
                    key,
                    note,
                )
            )
        if "Ratio" in paper_vals:
            rkey = key.replace(".var_", ".var_ratio_")
            for rc, src in (("Ratio", "HCC w/"), ("Ratio (HCC-SF)", "HCC-SF w/")):
                if src not in by_col:
                    continue
                ours, ci, method = _value(mcol.get(src, {}), rkey)
                note = "" if rc == "Ratio" else "extra; paper value is its HCC/OSC ratio"
                cells.append(
                    Cell(
                        f"task{task}.ratio_{PAPER_AXES[task][axis or 0]}|{rc}",
                        f"{row} ratio (%)",
                        rc,
                        ours,
                        ci,
                        method or "–",
                        paper_vals["Ratio"],
                        ratio(ours, paper_vals["Ratio"]),
                        rkey,
                        note,
                    )
                )
    # SDP rows (HCC w/ = the paper's formulation)
    hinfo = sdp_task_info(by_col.get("HCC w/"))
    for i in (1, 2):
        p = PAPER_TABLE_I["sdp"][i]
        d = hinfo[i - 1] if len(hinfo) >= i else {}
        name = d.get("name", scenario.stack.tasks[i - 1].name if len(scenario.stack.tasks) >= i else "?")
        wall = d.get("wall_time")
        cost = d.get("objective")
        it = d.get("iterations")
        for q, ours, paper, metric, note in (
            (
                "time (s)",
                wall,
                p["time_s"],
                f"info.tasks.{name}.wall_time",
                "ours: assembly + every constraint-generation solve (back-end setup + solve)",
            ),
            (
                "optimal cost",
                cost,
                p["cost"],
                f"info.tasks.{name}.objective",
                "not comparable: we penalise deviations from the reference, the paper the absolute state (E9)",
            ),
            (
                "iterations",
                it,
                p["iterations"],
                f"info.tasks.{name}.iterations",
                "ours: interior-point iterations summed over constraint-generation rounds; "
                "the paper does not define its count",
            ),
        ):
            v = None if ours is None or not math.isfinite(float(ours)) else float(ours)
            cells.append(
                Cell(
                    f"sdp{i}.{q.split()[0]}|SDP",
                    f"SDP {_ord(i)} task {q}",
                    "SDP",
                    v,
                    None,
                    "exact (one solve)",
                    float(paper),
                    ratio(v, paper),
                    metric,
                    note,
                )
            )
    return cells


def _by_column(runs: Mapping[str, ControllerRun]) -> dict[str, ControllerRun]:
    out: dict[str, ControllerRun] = {}
    for run in runs.values():
        col = column_of(run)
        if col is not None and col not in out and run.status == "ok" and run.rollouts is not None:
            out[col] = run
    return out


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


def linear_vs_mc(scenario: Scenario, run: ControllerRun) -> list[dict[str, Any]]:
    """Per task: linear-model predicted ``Σ_N`` vs ``Σ^d`` vs nonlinear Monte-Carlo ``Σ̂_N`` (positions).

    Ratios are ``λ_max(A, B)`` = the smallest ``c`` with ``A ⪯ c B`` (1 = the bound is met with equality):
    ``pred/Σ^d`` (the linear promise), ``MC/Σ^d`` ("promise kept": ≤ 1 means kept), ``MC/pred``.
    """
    from hccbench.metrics import largest_generalized_eig, unbiased_covariance

    out = []
    for i, t in enumerate(scenario.stack.tasks):
        pos = terminal_positions(scenario, run, i)
        mc = unbiased_covariance(pos) if pos.shape[0] >= 2 else None
        pred = run.predictions.get(t.name)
        pc = None
        if pred is not None:
            pc = np.asarray(pred.cov, dtype=float)[-1, : t.dim, : t.dim]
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


def absolute_state_cost(scenario: Scenario, run: ControllerRun, task: int) -> dict[str, float | None]:
    """The state part of the paper's cost on the ABSOLUTE task state, ``E Σ_{τ=0}^{N} x_τᵀ R_x x_τ`` (E9).

    ``x_τ = [ϑ_τ; J q̇_τ]`` of task ``task`` (0-based). Two estimates: the linear-model prediction
    ``Σ_τ (μ_τᵀ R_x μ_τ + tr(R_x Σ_τ))`` (if the run has predictions) and the nonlinear Monte-Carlo average.
    Our SDP costs penalise deviations from the reference instead; this shows the size of the paper's kind
    of cost for our trajectories (torque terms omitted: the paper's ``R_u`` is ill-sized, E7).
    """
    t = scenario.stack.tasks[task]
    R = np.asarray(t.Rx, dtype=float)
    keep = ~np.asarray(run.rollouts.diverged, dtype=bool)
    xs = np.asarray(run.task_states[task], dtype=float)[keep]
    mc = float(np.einsum("sti,ij,stj->s", xs, R, xs).mean()) if xs.shape[0] else None
    pred = run.predictions.get(t.name)
    lin = None
    if pred is not None:
        m, C = np.asarray(pred.mean, dtype=float), np.asarray(pred.cov, dtype=float)
        lin = float(np.einsum("ti,ij,tj->", m, R, m) + np.einsum("ij,tji->", R, C))
    return {"linear": lin, "monte_carlo": mc}


def per_step_reading(stack: TaskStack, solver: str | None = "clarabel", attempt: bool = True) -> dict[str, Any]:
    """Erratum E12 made concrete: the paper scenario under the per-step noise reading (``C = [I; 0]``).

    Computes, for both readings, the last-step noise floor ``J_i(q^d_N) W J_i(q^d_N)ᵀ · s`` (``s = Δt`` or 1)
    of every task's terminal covariance against ``Σ^d`` (:func:`hccbench.scenario.noise_floors`), the scenario
    check's verdict (:func:`hccbench.scenario.check_noise_floors`) and, if ``attempt``, the status of the
    ``hcc`` solve on the per-step stack (``hccbench.evaluate.prepare``).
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
def _stage_stats(xs: np.ndarray, keep: np.ndarray, dim: int) -> tuple[np.ndarray, np.ndarray]:
    x = np.asarray(xs, dtype=float)[keep][:, :, :dim]
    sd = x.std(axis=0, ddof=1) if x.shape[0] >= 2 else np.zeros(x.shape[1:])
    return x.mean(axis=0), sd


def figure_tasks(path: Path, scenario: Scenario, by_col: Mapping[str, ControllerRun]) -> Path:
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
        for col in COLUMNS:
            run = by_col.get(col)
            if run is None:
                continue
            keep = ~np.asarray(run.rollouts.diverged, dtype=bool)
            mu, sd = _stage_stats(run.task_states[ti], keep, st.tasks[ti].dim)
            c = _COLORS[col]
            ax.plot(t, mu[:, a], "-", color=c, lw=1.8 if col != "OSC w/o" else 1.2, label=f"{col} mean")
            if col == "HCC-SF w/":  # the extra column: tube edges only, so that HCC w/'s tube stays readable
                for sgn in (-2, 2):
                    ax.plot(
                        t, mu[:, a] + sgn * sd[:, a], "--", color=c, lw=0.9, label=f"{col} ±2σ" if sgn < 0 else None
                    )
            elif col != "OSC w/o":
                ax.fill_between(
                    t, mu[:, a] - 2 * sd[:, a], mu[:, a] + 2 * sd[:, a], color=c, alpha=0.18, lw=0, label=f"{col} ±2σ"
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


def figure_terminal(path: Path, scenario: Scenario, by_col: Mapping[str, ControllerRun]) -> Path:
    """Fig. 2: EE terminal scatter (OSC w/, HCC w/) with the Σ^d ellipse; cart-x histograms for both."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    st = scenario.stack
    targets = scenario.terminal_targets()
    fig, axes = plt.subplots(1, 3, figsize=(15, 5.4), gridspec_kw={"width_ratios": [1.25, 1, 1]})
    ax = axes[0]
    shown: list[np.ndarray] = []
    for col in ("OSC w/", "HCC w/"):
        run = by_col.get(col)
        if run is None:
            continue
        p = terminal_positions(scenario, run, 0)
        shown.append(p)
        ax.scatter(p[:, 0], p[:, 1], s=6, alpha=0.45, color=_COLORS[col], label=f"{col} ({p.shape[0]} runs)")
        if col == "HCC w/" and p.shape[0] >= 3:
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
    s2 = math.sqrt(float(np.asarray(st.tasks[1].sigma_d).reshape(-1)[0])) if len(st.tasks) > 1 else None
    for ax, col, title in ((axes[1], "OSC w/", "(b) cart x, OSC w/"), (axes[2], "HCC w/", "(c) cart x, HCC w/")):
        run = by_col.get(col)
        ax.set_title(title)
        ax.set_xlabel("cart x [m]")
        ax.grid(alpha=0.3)
        if run is None or len(st.tasks) < 2:
            ax.text(0.5, 0.5, "no run", transform=ax.transAxes, ha="center")
            continue
        p = terminal_positions(scenario, run, 1)[:, 0]
        ax.hist(p, bins=30, color=_COLORS[col], alpha=0.7, label=f"{col} ({p.size} runs)")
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


# ============================================================================================ the report
def _md_table(header: Sequence[str], rows: Sequence[Sequence[Any]]) -> list[str]:
    def cell(x: Any) -> str:
        return str(x).replace("|", "\\|").replace("\n", " ")

    out = ["| " + " | ".join(cell(h) for h in header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    out += ["| " + " | ".join(cell(x) for x in r) + " |" for r in rows]
    return out


def cell_row(c: Cell) -> list[str]:
    """The Markdown row of one cell in the side-by-side table (the format the tests parse)."""
    return [c.row, c.column, fmt_num(c.ours), fmt_ci(c.ci), c.ci_method, fmt_num(c.paper), fmt_num(c.ratio, 3), c.note]


def _compact_table(cells: list[Cell], has_sf: bool) -> list[str]:
    cols = [*MAIN_COLUMNS, *(["HCC-SF w/"] if has_sf else []), "Ratio", *(["Ratio (HCC-SF)"] if has_sf else [])]
    rows: dict[str, dict[str, Cell]] = {}
    order: list[str] = []
    for c in cells:
        if c.column == "SDP":
            continue
        row = c.row.replace(" ratio (%)", "")
        if row not in rows:
            rows[row] = {}
            order.append(row)
        rows[row][c.column] = c
    body = []
    for r in order:
        line = [r]
        for col in cols:
            c = rows[r].get(col)
            if c is None:
                line.append("")
            elif c.column.startswith("HCC-SF") or c.column == "Ratio (HCC-SF)":
                line.append(fmt_num(c.ours))
            else:
                line.append(f"{fmt_num(c.ours)} ({fmt_num(c.paper)})")
        body.append(line)
    return _md_table(["Table I: ours (paper)", *cols], body)


def _mat(m: Any) -> str:
    if m is None:
        return "–"
    a = np.atleast_2d(np.asarray(m, dtype=float))
    return "[" + "; ".join(", ".join(fmt_num(x, 3) for x in row) for row in a) + "]"


def write_paper_report(
    out_dir: str | Path,
    scenario: Scenario,
    runs: Mapping[str, ControllerRun] | Sequence[ControllerRun],
    metrics: Mapping[str, Mapping[str, Any]] | None = None,
    meta: Mapping[str, Any] | None = None,
) -> Path:
    """Write ``out_dir/README.md``, ``table1.json``, ``fig1_tasks.png`` and ``fig2_terminal.png``.

    Args:
        out_dir: Output directory (created).
        scenario: The comparison's scenario (``dipc_paper`` or an override of it).
        runs: The runs by label (or a sequence): ``osc w/o`` (noise-free), ``osc``, ``hcc[...]``, optionally
            ``hcc-sf[...]``; failed runs are listed, not tabulated.
        metrics: :func:`hccbench.metrics.compute_metrics` output by label (None: computed here with
            ``reference="osc"``).
        meta: Provenance and extras: ``command``, ``samples``, ``seed``, ``solver``, ``git`` (commit label),
            ``git_state`` (:class:`hccbench.provenance.GitState` fields; a dirty one adds a banner), ``wall_time``,
            ``provenance`` (:func:`hccbench.provenance.provenance`), ``per_step`` (:func:`per_step_reading`),
            ``notes`` (list of str). Machine paths in the written files are made portable
            (:func:`hccbench.provenance.portable_text`).

    Returns:
        The path of ``README.md``.
    """
    from hccbench.metrics import compute_metrics

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    runs_d: dict[str, ControllerRun] = dict(runs) if isinstance(runs, Mapping) else {r.label: r for r in runs}
    meta = dict(meta or {})
    if metrics is None:
        ok = {k: r for k, r in runs_d.items() if r.status == "ok" and r.rollouts is not None}
        metrics = compute_metrics(scenario, ok, reference="osc" if "osc" in ok else None)
    by_col = _by_column(runs_d)
    cells = table_cells(scenario, runs_d, metrics)
    st = scenario.stack
    tnames = [t.name for t in st.tasks]
    mcol = {c: metrics.get(r.label, {}) for c, r in by_col.items()}
    hcc = by_col.get("HCC w/")
    samples = meta.get("samples") or (mcol.get("OSC w/", {}).get("samples"))
    seed = meta.get("seed")

    fig1 = figure_tasks(out / "fig1_tasks.png", scenario, by_col)
    fig2 = figure_terminal(out / "fig2_terminal.png", scenario, by_col)

    L: list[str] = []
    title_n = f"N = {st.horizon}"
    L.append(f"# Paper reproduction: Table I, Fig. 1 and Fig. 2 ({st.name}, {title_n})")
    L.append("")
    L.append(
        "Generated by `hccbench.paper` — do not edit by hand; every number below is computed from the runs "
        "except the paper's published values (`PAPER_TABLE_I` in `hccbench/paper.py`, from "
        f"{PAPER_SOURCE})."
    )
    L.append("")
    failed = [r for r in runs_d.values() if r.status != "ok"]
    chance_kind = st.hcc.get("chance", "lmax")
    labelled = []
    if st.horizon != 30:
        labelled.append(f"horizon N = {st.horizon} instead of the paper's 30")
    if chance_kind == "off":
        labelled.append("chance constraints OFF")
    if hcc is None:
        labelled.append("the `hcc` run FAILED (see Failures) — HCC columns are empty")
    if labelled:
        L.append("> **Not the full paper configuration:** " + "; ".join(labelled) + ".")
        L.append("")
    prov = [
        ("command", f"`{meta.get('command', '')}`"),
        ("Monte-Carlo runs per controller", fmt_num(samples)),
        ("noise-bank seed", fmt_num(seed)),
        ("common random numbers", "yes: one noise bank (initial states and process noise) for every controller"),
        (
            "scenario",
            f"`{st.name}`: N = {st.horizon}, Δt = {st.dt} s, {st.substeps} substeps, noise mode "
            f"`{st.noise_mode}`, chance `{chance_kind}` on `{st.hcc.get('chance_state', 'full')}` "
            f"state, hierarchy `{st.hcc.get('hierarchy')}`, execution `{st.hcc.get('execution')}`",
        ),
        ("SDP back-end", f"`{meta.get('solver', '')}`"),
        ("git commit", f"`{meta.get('git') or provenance.git_state().label}`"),
        ("wall time of the whole run", fmt_num(meta.get("wall_time")) + " s"),
        (
            "1-min load average (start / end)",
            " / ".join(
                fmt_num(x[0], 3) if x else "–" for x in ((meta.get("loadavg") or {}).get(k) for k in ("start", "end"))
            ),
        ),
        (
            "confidence intervals",
            "95 %; methods per cell (t: Student-t of the mean; chi-square: of the variance; "
            "bootstrap-percentile(-paired): 1000 resamples over runs, paired = same indices "
            "for HCC and OSC; clopper-pearson: of a fraction)",
        ),
    ]
    mach = (meta.get("provenance") or {}).get("machine") or {}
    if mach:
        blas = mach.get("blas") or {}
        kernel = f", kernel {blas['kernel']}" if blas.get("kernel") else ""
        prov.append(
            (
                "hardware",
                f"{mach.get('cpu', '?')}, {mach.get('logical_cores', '?')} logical cores, "
                f"{mach.get('memory_gib', '?')} GiB; BLAS "
                f"{blas.get('configuration') or blas.get('name', '?')}{kernel}",
            )
        )
    vers = (meta.get("provenance") or {}).get("versions") or {}
    if vers:
        prov.append(("versions", ", ".join(f"{k} {v}" for k, v in vers.items())))
    L += _md_table(["", ""], prov)
    L.append("")
    banner = provenance.dirty_banner(provenance.GitState(**meta["git_state"])) if meta.get("git_state") else ""
    if banner:
        L += [banner, ""]

    # ---- Table I side by side
    L.append("## 1. Table I, cell by cell")
    L.append("")
    L.append(
        "Columns: our value, its 95 % confidence interval and method, the paper's value, ours/paper. "
        "Task 1 = end-effector position (x, y = height), task 2 = cart x. Variances are unbiased "
        f"terminal variances (m²) over the runs that did not diverge; 'Ratio' = 100·var(HCC w/)/var(OSC w/) %. "
        f"The paper does not state its sample size; ours is S = {fmt_num(samples)}, seed {fmt_num(seed)}. "
        "ours/paper of a near-zero quantity (e.g. the y means) is not informative. HCC w/ is the paper's "
        "formulation (`hcc`: history feedback, noise hierarchy, disturbance reconstruction); HCC-SF w/, when "
        "present, is an extra column (`hcc-sf`: per-stage covariance formulation with its own state-feedback "
        "hierarchy, docs/method.md 11), compared with the paper's HCC w/ value."
    )
    L.append("")
    L += _md_table(
        ["quantity", "column", "ours", "95 % CI", "CI method", "paper", "ours/paper", "note"],
        [cell_row(c) for c in cells],
    )
    L.append("")
    L.append("Compact view in the paper's layout, ours (paper):")
    L.append("")
    L += _compact_table(cells, "HCC-SF w/" in by_col)
    L.append("")

    # ---- SDP timings
    L.append("## 2. The SDP solves")
    L.append("")
    sdp_rows = []
    for col in ("HCC w/", "HCC-SF w/"):
        run = by_col.get(col) or next((r for r in runs_d.values() if column_of(r) == col), None)
        if run is None:
            continue
        info = run.info if isinstance(run.info, dict) else {}
        backend = info.get("backend") or info.get("solver") or run.solver
        for d in sdp_task_info(run):
            sdp_rows.append(
                [
                    col,
                    d["name"],
                    f"`{backend}`",
                    d["status"],
                    fmt_num(d["objective"]),
                    fmt_num(d["setup_time"]),
                    fmt_num(d["solve_time"]) + (" †" if d["solve_includes_setup"] else ""),
                    fmt_num(d["wall_time"]),
                    fmt_num(d["iterations"]),
                    fmt_num(d["cg_rounds"]),
                    fmt_num(d["n_vars"]),
                    fmt_num(d["n_rows"]),
                    f"{fmt_num(d['largest_psd'])} / {fmt_num(d['n_psd'])}",
                    d["solver_message"],
                ]
            )
        sdp_rows.append(
            [
                col,
                "(whole prepare)",
                f"`{backend}`",
                run.status,
                "",
                "",
                "",
                fmt_num(run.prepare_time),
                "",
                "",
                "",
                "",
                "",
                "",
            ]
        )
    if sdp_rows:
        L += _md_table(
            [
                "run",
                "task",
                "back-end",
                "status",
                "optimal cost J_i",
                "setup (s)",
                "solve (s)",
                "task wall (s)",
                "IPM iterations",
                "CG rounds",
                "#variables",
                "#rows",
                "largest PSD / #PSD",
                "back-end message (last round)",
            ],
            sdp_rows,
        )
        L.append("")
        L.append(
            "'setup' and 'solve' are the back-end's own times summed over the constraint-generation rounds "
            "(and, for HCC-SF, its accuracy retries); 'task wall' adds the assembly of the conic problem and "
            "the constraint checks; '(whole prepare)' adds linearisation and lifting. Sizes are those of the "
            "last round. The paper reports 809.4 s and 188.4 s (MATLAB + CVX + MOSEK, 3.4 GHz Core i7), "
            "presumably including CVX modelling (not stated); its 'Iterations' column (12, 10) is not "
            "defined. HCC-SF costs are for its own hierarchy definition (state feedback, docs/method.md 11) and "
            "not equal to HCC's task-2 cost by design."
        )
        if any("†" in r[6] for r in sdp_rows):
            L.append("")
            L.append(
                "† setup + solve exceeds the task's wall time: this back-end's reported solve time includes its "
                "setup (Clarabel's own `solve_time` always does; the mark is set where the sum visibly "
                "exceeds the wall time), so the solve phase alone is about solve − setup."
            )
    else:
        L.append("No SDP diagnostics (the HCC run is missing).")
    L.append("")

    # ---- beyond Table I
    L.append("## 3. Numbers the paper does not give")
    L.append("")
    rows = []
    for col in COLUMNS:
        m = mcol.get(col)
        if m is None:
            continue
        for t in tnames:
            cin = constrained_chance(m, t, int(m.get("used") or 0))
            rows.append(
                [
                    col,
                    t,
                    fmt_num(m.get(f"{t}.l2_goal")),
                    fmt_num(m.get(f"{t}.l2_target")),
                    fmt_ci(m.get(f"{t}.l2_target.ci")),
                    fmt_num(m.get(f"{t}.e_mean")),
                    fmt_num(m.get(f"{t}.chance_min")),
                    fmt_ci(m.get(f"{t}.chance_min.ci")),
                    fmt_num(m.get(f"{t}.chance_min_stage")),
                    fmt_num(cin["min"]),
                    fmt_ci(cin["ci"]),
                    fmt_num(cin["stage"]),
                    f"{fmt_num(m.get(f'{t}.chance_eta'))} / {fmt_num(m.get(f'{t}.chance_eps'))}",
                    fmt_num(m.get(f"{t}.promise")),
                    fmt_ci(m.get(f"{t}.promise.ci")),
                ]
            )
    L.append("### 3.1 Errors to the HCC target, chance constraints, promise kept")
    L.append("")
    L.append(
        "L2 to the goal is Table I's; L2 to μ^d_N is the error to what HCC is asked to reach (the "
        "noise-free OSC terminal task position). e_mean = mean normalised terminal error "
        "√((ϑ−μ^d)ᵀ(Σ^d)⁻¹(ϑ−μ^d)/n_i) (docs/method.md 7). Chance = min over τ = 1..N of the fraction of runs "
        "with ‖x_{i,τ} − μ̂_{i,τ}‖ ≤ ε_i on the full task state (positions and velocities), to be compared "
        "with η; the SDP imposes it at τ = 1..N−1 only (the terminal stage has the position bound Σ^d and "
        "no constraint on the velocities, docs/method.md 8.1), hence the second minimum. "
        "Promise = λ_max(Σ̂_N, Σ^d): the smallest c with Σ̂_N ⪯ c·Σ^d (≤ 1: the terminal "
        "bound is kept by the nonlinear Monte-Carlo)."
    )
    L.append("")
    L += _md_table(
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
        rows,
    )
    L.append("")

    L.append("### 3.2 Hierarchy violation")
    L.append("")
    hv_rows = []
    for col in COLUMNS:
        m = mcol.get(col)
        if m is None:
            continue
        for k in range(len(tnames)):
            for i in range(k + 1, len(tnames)):
                key = f"{tnames[k]}>{tnames[i]}"
                l2k, l2i = m.get(f"{tnames[k]}.l2_goal"), m.get(f"{tnames[i]}.l2_goal")
                paper_claim = None if l2k is None or l2i is None else bool(l2k > l2i)
                hv_rows.append(
                    [
                        col,
                        key,
                        fmt_num(m.get(f"hv_frac.{key}")),
                        fmt_ci(m.get(f"hv_frac.{key}.ci")),
                        fmt_num(m.get(f"hv_mean.{key}")),
                        fmt_num(m.get(f"hv_diff.{key}")),
                        fmt_ci(m.get(f"hv_diff.{key}.ci")),
                        fmt_num(paper_claim),
                    ]
                )
    L.append(
        "HV_frac = fraction of runs whose higher-priority normalised error exceeds the lower one's "
        "(e_1 > e_2); HV_mean = 1[E e_1 > E e_2]; the last column is the paper's own test, "
        "'L2 error of task 1 > L2 error of task 2' on the mean-to-goal errors (E15)."
    )
    L.append("")
    L += _md_table(
        ["column", "pair", "HV_frac", "95 % CI", "HV_mean", "E(e_1 − e_2)", "95 % CI", "paper's test: L2_1 > L2_2"],
        hv_rows,
    )
    L.append("")

    L.append("### 3.3 Linear-model promise vs nonlinear Monte-Carlo (terminal position covariance)")
    L.append("")
    lin_rows = []
    for col in ("HCC w/", "HCC-SF w/"):
        run = by_col.get(col)
        if run is None:
            continue
        for e in linear_vs_mc(scenario, run):
            lin_rows.append(
                [
                    col,
                    e["task"],
                    _mat(e["sigma_d"]),
                    _mat(e["pred_cov"]),
                    _mat(e["mc_cov"]),
                    fmt_num(e["pred_over_sigma_d"]),
                    fmt_num(e["mc_over_sigma_d"]),
                    fmt_num(e["mc_over_pred"]),
                ]
            )
    if lin_rows:
        L.append(
            "λ_max(A, B) = smallest c with A ⪯ c·B. The SDP guarantees pred ⪯ Σ^d on the linearised model "
            "(S-2) (own task solved at the margin 0.95·Σ^d when preserving); the Monte-Carlo runs the "
            "nonlinear plant (docs/method.md 5, 10: validation caveat)."
        )
        L.append("")
        L += _md_table(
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
            lin_rows,
        )
    else:
        L.append("No HCC run with linear predictions.")
    L.append("")

    L.append("### 3.4 Diverged runs and torque clipping")
    L.append("")
    drow = []
    for col in COLUMNS:
        m = mcol.get(col)
        if m is None:
            continue
        drow.append(
            [
                col,
                fmt_num(m.get("samples")),
                fmt_num(m.get("diverged")),
                fmt_ci(m.get("diverged_frac.ci")),
                fmt_num(m.get("clip_events")),
                fmt_num(m.get("clip_runs")),
            ]
        )
    L += _md_table(
        [
            "column",
            "runs",
            "diverged (excluded)",
            "95 % CI of the fraction",
            "clipped torque components",
            "runs with clipping",
        ],
        drow,
    )
    tl = scenario.torque_limit
    L.append("")
    L.append(f"Torque limit: {'none' if tl is None else _mat(tl)} N·m.")
    L.append("")

    # ---- figures
    L.append("## 4. Figures")
    L.append("")
    L.append(f"![Fig. 1]({fig1.name})")
    L.append("")
    L.append(
        "**Fig. 1** (cf. the paper's Fig. 1): task trajectories against time — (a) end-effector x, (b) "
        "end-effector y (height), (c) cart x; mean and ±2σ tube (σ = per-stage Monte-Carlo standard "
        "deviation) per controller; dotted: the cubic-spline references; ★ goal, × HCC target μ^d_N."
    )
    L.append("")
    L.append(f"![Fig. 2]({fig2.name})")
    L.append("")
    L.append(
        f"**Fig. 2** (cf. the paper's Fig. 2): (a) terminal end-effector positions of OSC w/ and HCC w/ "
        f"with the {ELLIPSE_LEVEL:.0%} ellipse of N(μ^d_N, Σ^d) (solid) and of the HCC Monte-Carlo "
        "(dashed); (b), (c) histograms of the terminal cart x for OSC w/ and HCC w/, with μ^d_N ± 2√Σ^d."
    )
    L.append("")

    # ---- discussion
    L += _discussion(scenario, by_col, mcol, meta, cells)

    # ---- failures / notes
    if failed or meta.get("notes"):
        L.append("## 6. Failures and notes")
        L.append("")
        for r in failed:
            L.append(
                f"- `{r.label}` ({r.controller}, back-end `{r.solver or '–'}`): status `{r.status}` after "
                f"{fmt_num(r.prepare_time)} s — {r.message or 'no message'}"
            )
        for n in meta.get("notes") or []:
            L.append(f"- {n}")
        L.append("")

    readme = out / "README.md"
    # machine paths (a task file's in a loader message, a command's arguments) become portable on the way out
    readme.write_text(provenance.portable_text("\n".join(L) + "\n"), encoding="utf-8")
    payload = {
        "source": PAPER_SOURCE,
        "samples": samples,
        "seed": seed,
        "horizon": st.horizon,
        "task": st.name,
        "solver": meta.get("solver"),
        "cells": [c.as_dict() for c in cells],
        "linear_vs_mc": {col: linear_vs_mc(scenario, by_col[col]) for col in ("HCC w/", "HCC-SF w/") if col in by_col},
        "per_step": meta.get("per_step"),
        "failed": [{"label": r.label, "status": r.status, "message": r.message} for r in failed],
    }
    (out / "table1.json").write_text(
        json.dumps(provenance.portable(_jsonable(payload)), indent=1) + "\n", encoding="utf-8"
    )
    return readme


def _jsonable(x: Any) -> Any:
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist())
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def _cell(cells: list[Cell], key: str) -> Cell | None:
    return next((c for c in cells if c.key == key), None)


def _discussion(
    scenario: Scenario,
    by_col: Mapping[str, ControllerRun],
    mcol: Mapping[str, Mapping[str, Any]],
    meta: Mapping[str, Any],
    cells: list[Cell],
) -> list[str]:
    """Section 5: every difference from the paper, with the numbers behind it."""
    st = scenario.stack
    n = scenario.robot.n
    L = ["## 5. Differences from the paper, and why", ""]
    tn = [t.name for t in st.tasks]
    targets = scenario.terminal_targets()
    # (a) noise reading
    pv = np.diag(st.W) * st.dt
    L.append(
        "**(a) Noise reading (erratum E12).** The paper's `W = diag(0.03, 0.03, 0.03)` 'adds to the joint "
        "positions'. We read it as an intensity per second: `x_{τ+1} = F(x_τ, u_τ) + √Δt [I; 0] w_τ`, so the "
        f"per-step position variance is W·Δt = {_mat(pv)} (Δt = {st.dt} s)."
    )
    ps = meta.get("per_step")
    if isinstance(ps, dict) and "readings" in ps:
        rows = []
        for mode, e in ps["readings"].items():
            for f in e["floors"]:
                rows.append(
                    [
                        mode,
                        f["task"],
                        _mat(f["floor_diag"]),
                        _mat(f["sigma_d_diag"]),
                        fmt_num(f["min_eig_sigma_d_minus_floor"]),
                    ]
                )
        L.append(
            " The noise of the last interval enters x_N after the last control, so no controller can "
            "push the terminal covariance below `J(q^d_N) W J(q^d_N)ᵀ · s` (s = Δt, or 1 per step):"
        )
        L.append("")
        L += _md_table(["reading", "task", "noise floor (diag)", "Σ^d (diag)", "λ_min(Σ^d − floor)"], rows)
        L.append("")
        pe = ps["readings"].get("per-step", {})
        L.append(f'With `noise.mode = "per-step"` the task loader says: {pe.get("loader", "–")}')
        if "hcc_status" in pe:
            L.append(
                f" and the `hcc` solve on that stack returns status `{pe['hcc_status']}` after "
                f"{fmt_num(pe.get('hcc_seconds'))} s ({pe.get('hcc_message') or 'no message'})."
            )
        L.append(
            " Under the per-step reading the paper's own Σ^d is infeasible for every controller, and its "
            "HCC cart variance 0.019 < 0.03 would be impossible; the intensity reading is the only one "
            "consistent with Table I."
        )
    L.append("")
    # (b) OSC gains and the reference
    ref_rows = []
    for i, t in enumerate(st.tasks):
        p = PAPER_TABLE_I["targets"].get(i + 1)
        ref_rows.append(
            [t.name, _mat(targets[i]), _mat(p), _mat(None if p is None else np.asarray(targets[i]) - np.asarray(p))]
        )
    L.append(
        f"**(b) OSC gains and the reference.** The paper gives no OSC gains ('as in [3]'). Ours: "
        f"K_p = {fmt_num(st.kp)}, K_d = {fmt_num(st.kd)}, damped-inverse λ = "
        f"{tuple(float(x) for x in st.damping)}, null-space damping {fmt_num(st.posture_damping)}. The "
        "noise-free reference (OSC w/o) therefore ends elsewhere than the paper's, and HCC's terminal "
        "targets μ^d_N are ours, not the paper's:"
    )
    L.append("")
    L += _md_table(["task", "our μ^d_N (OSC w/o)", "paper's μ_N", "difference"], ref_rows)
    L.append("")
    L.append(
        "Both goals are mutually unreachable (|EE − pivot| would be 2.5 m > l1 + l2 = 2 m), so the arm is "
        "driven near its stretched singularity, where the reference is sensitive to K_p, K_d and λ "
        "(docs/method.md 8). Every mean and L2 error of Table I inherits this difference; the variances and "
        "ratios depend on it less directly."
    )
    L.append("")
    # (c) cost
    hcc = by_col.get("HCC w/")
    c1, c2 = _cell(cells, "sdp1.optimal|SDP"), _cell(cells, "sdp2.optimal|SDP")
    L.append(
        "**(c) The cost (erratum E9).** We minimise E Σ_τ δx_iᵀ R_x δx_i + δu_iᵀ R_u δu_i of the "
        "*deviations* from the reference (S-9; τ = 0..N; R_u = I_3 because the paper's 2×2 R_u1 is ill-sized, "
        "E7); the paper penalises the *absolute* task state. Our optimal costs "
        f"({fmt_num(c1.ours if c1 else None)}, {fmt_num(c2.ours if c2 else None)}) are therefore not "
        "comparable with 6557.8 and 14099.5."
    )
    if hcc is not None:
        parts = []
        for i, t in enumerate(st.tasks):
            a = absolute_state_cost(scenario, hcc, i)
            parts.append(
                f"task {i + 1} ({t.name}): {fmt_num(a['linear'])} (linear model), "
                f"{fmt_num(a['monte_carlo'])} (Monte-Carlo)"
            )
        L.append(
            " For scale, the state part of a paper-style cost on the absolute task state, "
            "E Σ_{τ=0}^{N} x_iᵀ R_x x_i, of our HCC closed loop is "
            + "; ".join(parts)
            + " — of the size of the paper's numbers, i.e. dominated by the fixed nominal trajectory, not "
            "by anything the controller decides."
        )
    L.append("")
    # (d) hierarchy claim
    mh = mcol.get("HCC w/", {})
    mo = mcol.get("OSC w/", {})
    if len(tn) >= 2:
        k = f"{tn[0]}>{tn[1]}"
        L.append(
            "**(d) The hierarchy claim (erratum E15).** The paper says HCC keeps the 1st-task error below "
            "the 2nd-task error, but its own Table I gives 0.425 > 0.420 for HCC w/. Ours: OSC w/ "
            f"{fmt_num(mo.get(f'{tn[0]}.l2_goal'))} vs {fmt_num(mo.get(f'{tn[1]}.l2_goal'))}, HCC w/ "
            f"{fmt_num(mh.get(f'{tn[0]}.l2_goal'))} vs {fmt_num(mh.get(f'{tn[1]}.l2_goal'))}. These are "
            "errors of the *mean* to the *goal*; HCC is constrained to the OSC w/o terminal mean, so its "
            "mean error equals OSC w/o's up to nonlinear bias by construction and says nothing about the "
            "hierarchy. The per-run normalised test (3.2) does: HV_frac = "
            f"{fmt_num(mo.get(f'hv_frac.{k}'))} for OSC w/ and {fmt_num(mh.get(f'hv_frac.{k}'))} for HCC w/."
        )
        ho, hh = mo.get(f"hv_frac.{k}"), mh.get(f"hv_frac.{k}")
        if ho is not None and hh is not None:
            e1o, e2o = mo.get(f"{tn[0]}.e_mean"), mo.get(f"{tn[1]}.e_mean")
            e1h, e2h = mh.get(f"{tn[0]}.e_mean"), mh.get(f"{tn[1]}.e_mean")
            if hh > ho:
                L.append(
                    " By this per-run measure HCC w/ violates the hierarchy *more* often than OSC w/. The errors "
                    "are normalised by each task's own bound: OSC w/ misses both bounds, the lower task much more "
                    f"(E e = {fmt_num(e1o)} vs {fmt_num(e2o)}), whereas HCC w/ keeps the lower task inside its "
                    f"bound and misses the higher one on the nonlinear plant (E e = {fmt_num(e1h)} vs "
                    f"{fmt_num(e2h)}; promise kept ratios in 3.3). The linear-model solution ranks the tasks "
                    "correctly (both bounds met); the nonlinear execution of task 1 is what loses it."
                )
            else:
                L.append(
                    f" By this per-run measure HCC w/ violates the hierarchy less often than OSC w/ (E e = "
                    f"{fmt_num(e1h)} vs {fmt_num(e2h)} for HCC w/, {fmt_num(e1o)} vs {fmt_num(e2o)} for OSC w/)."
                )
        L.append("")
    # (e) linear vs nonlinear
    L.append(
        "**(e) Linear guarantee vs nonlinear Monte-Carlo (docs/method.md 5, 10).** The terminal-covariance and "
        "chance constraints hold on the linearised model (S-2) about the reference; Table I is a "
        "Monte-Carlo on the nonlinear plant (the paper does not say on which model it measured; its own HCC "
        "EE-x variance 0.021 > Σ^d = 0.02 suggests the nonlinear one)."
    )
    if hcc is not None:
        parts = []
        for e in linear_vs_mc(scenario, hcc):
            parts.append(
                f"{e['task']}: prediction/Σ^d = {fmt_num(e['pred_over_sigma_d'])}, Monte-Carlo/Σ^d = "
                f"{fmt_num(e['mc_over_sigma_d'])}"
            )
        L.append(
            " Here: " + "; ".join(parts) + ". The gap comes from the linearisation error of an aggressive "
            "reference near the singularity (velocity channel, which the disturbance reconstruction of "
            "P-38 does not see) and the curvature of the task map acting on the joint-space spread left "
            f"free in the null directions (initial spread σ_q = {fmt_num(math.sqrt(st.q_cov[0, 0]))} rad; "
            "docs/method.md 5)."
        )
    L.append("")
    # (f) the OSC baseline behind every ratio
    if mo:
        t1, t2 = tn[0], tn[1] if len(tn) > 1 else tn[0]
        axes1 = [
            k.split("var_")[1]
            for k in mo
            if k.startswith(f"{t1}.var_") and "ratio" not in k and not k.endswith((".ci", ".ci_method"))
        ]
        v1 = [mo.get(f"{t1}.var_{a}") for a in axes1]
        v2 = [
            mo.get(k)
            for k in mo
            if k.startswith(f"{t2}.var_") and "ratio" not in k and not k.endswith((".ci", ".ci_method"))
        ]
        div = mo.get("diverged")
        L.append(
            "**(f) The OSC baseline behind every ratio.** 'Ratio' divides by OSC w/'s variance, and our OSC (gains "
            "above) is not the paper's: our OSC w/ terminal variances are "
            f"{_mat(v1)} (task 1) and {_mat(v2)} (task 2) against the paper's [1.236, 0.708] and 0.632, and our "
            f"OSC w/ EE mean x is {fmt_num(mo.get(f'{t1}.mean_' + (axes1[0] if axes1 else 'x')))} against the "
            "paper's 6.261 (its OSC overshoots the goal 4.5 by 1.76 m on average; ours does not). The ratios "
            "therefore compare two different baselines; HCC's own variances (and the promise kept ratios) are "
            "the comparable quantities."
        )
        if div:
            L.append(
                f" {int(div)} of the OSC w/ runs diverged (|x| > 10³ or non-finite) and are excluded from its "
                "statistics (docs/method.md 7) and from the paired ratios; including them would only raise OSC's "
                "variance, so the OSC w/ variances are lower bounds and our ratios upper bounds in that respect."
            )
        L.append("")
    # (g) SDP times
    hi = sdp_task_info(hcc)
    if hi:
        la = meta.get("loadavg")
        load = ""
        if isinstance(la, dict) and la.get("start") is not None:
            load = (
                f" The machine is shared (2 cores; 1-min load average {fmt_num(la['start'][0], 3)} at the start "
                f"and {fmt_num(la.get('end', [None])[0], 3)} at the end of this run), so wall times are upper "
                "bounds for an idle machine."
            )
        tparts = ", ".join(
            f"{d['name']}: {fmt_num(d['wall_time'])} s (back-end setup {fmt_num(d['setup_time'])} s, in the solver "
            f"{fmt_num(d['solve_time'])} s{' incl. setup' if d['solve_includes_setup'] else ''}, "
            f"{fmt_num(d['iterations'])} iterations)"
            for d in hi
        )
        L.append(
            f"**(g) SDP times.** `hcc` on `{meta.get('solver', '')}`: {tparts}; paper: 809.4 s and 188.4 s with "
            "MOSEK. Our task 2 carries the preserved task-1 constraints (docs/method.md 3.5: terminal LMI and chance "
            "LMIs of the higher task re-imposed), which the paper's formulation does not have, so its SDP is "
            "larger than task 1's in rows although it has fewer variables." + load
        )
        L.append("")
    L.append(
        f"**(h) Model details the paper leaves open** (docs/method.md 8): uniform slender rods, semi-implicit "
        f"Euler with {st.substeps} substeps, {n} joints q = [x_cart, θ1, θ2]; Σ^d on positions only (E8); "
        "η_1 = η_2 = 0.99 with the nested ε rule; higher priorities preserved (3.5) with the 0.95 margin; "
        "TV-LQR pre-stabilisation; the paper's sample size is unknown, so our confidence intervals are the "
        "only statement of Monte-Carlo precision on either side."
    )
    L.append("")
    return L


# ============================================================================================ the runner
@dataclass
class PaperRun:
    """What :func:`run_paper` returns.

    Attributes:
        scenario: The scenario.
        runs: Runs by label (``osc w/o``, ``osc``, ``hcc[solver]``, ``hcc-sf[solver]``).
        metrics: :func:`hccbench.metrics.compute_metrics` output by label.
        meta: Provenance (see :func:`write_paper_report`).
    """

    scenario: Scenario
    runs: dict[str, ControllerRun]
    metrics: dict[str, dict[str, Any]]
    meta: dict[str, Any] = field(default_factory=dict)


def paper_stack(task: str = "dipc_paper", horizon: int | None = None, chance: str | None = None) -> TaskStack:
    """The paper's task stack, optionally at another horizon or chance form (tests, quick looks)."""
    from hccbench.taskfile import resolve_task

    stack = resolve_task(task)
    over: dict[str, Any] = {}
    if horizon is not None:
        if horizon < 2:
            raise UsageError(f"horizon must be an integer >= 2, got {horizon}")
        over["horizon"] = int(horizon)
    if chance is not None:
        if chance not in ("lmax", "trace", "off"):
            raise UsageError(f"chance '{chance}' is not one of lmax, trace, off")
        over["hcc"] = {"chance": chance}
    return stack.with_overrides(**over) if over else stack


def check_samples(samples: int) -> None:
    """Raise :class:`UsageError` unless ``samples`` >= 2 (variances need two runs)."""
    if samples < 2:
        raise UsageError(f"--samples must be an integer >= 2 (variances need two runs), got {samples}")


def run_paper(
    samples: int = 1000,
    seed: int = 0,
    solver: str = "clarabel",
    *,
    stack: TaskStack | None = None,
    include_sf: bool = True,
    per_step: bool = True,
    command: str = "",
) -> PaperRun:
    """Run the paper comparison: OSC w/o, OSC w/, ``hcc`` (and ``hcc-sf``) on one noise bank.

    Args:
        samples: Monte-Carlo runs per controller.
        seed: Noise-bank seed.
        solver: SDP back-end spec for ``hcc`` and ``hcc-sf``.
        stack: Task stack (default: ``dipc_paper`` as registered).
        include_sf: Also run ``hcc-sf`` (an extra column; never replaces ``hcc``).
        per_step: Also run the per-step noise check of erratum E12 (:func:`per_step_reading`).
        command: The command line, for the report.

    Returns:
        The runs, metrics and provenance.
    """
    from hccbench.evaluate import evaluate
    from hccbench.scenario import build_scenario

    check_samples(samples)
    t0 = time.perf_counter()
    load0 = _loadavg()
    stack = stack if stack is not None else paper_stack()
    sc = build_scenario(stack)
    requests: list[tuple[str, str | None, dict[str, Any]]] = [("osc", None, {}), ("hcc", solver, {})]
    if include_sf:
        # hcc-sf solves its own hierarchy definition (higher priorities fixed as state-feedback gains,
        # docs/method.md 11); with the paper stack's "noise" hierarchy it would return "unsupported".
        requests.append(("hcc-sf", solver, {"hierarchy": "state"}))
    comp = evaluate(stack, seed, samples, requests, scenario=sc)
    runs = {r.label: r for r in comp.runs}
    state = provenance.git_state()
    meta: dict[str, Any] = {
        "command": command,
        "samples": samples,
        "seed": seed,
        "solver": solver,
        "git": state.label,
        "git_state": {"commit": state.commit, "dirty": state.dirty, "changed": state.changed},
        "notes": [],
    }
    for r in comp.runs:
        if r.controller == "hcc-sf" and r.status != "ok":
            meta["notes"].append(
                f"`hcc-sf` did not produce a run (status `{r.status}`); its extra column is "
                "omitted, the `hcc` columns are unaffected."
            )
    if per_step:
        try:
            meta["per_step"] = per_step_reading(stack, solver)
        except HccbenchError as exc:  # pragma: no cover - reported, never fatal
            meta["notes"].append(f"per-step check failed: {exc}")
    meta["provenance"] = provenance.provenance(state=state)
    meta["wall_time"] = time.perf_counter() - t0
    meta["loadavg"] = {"start": load0, "end": _loadavg()}
    return PaperRun(sc, runs, comp.metrics, meta)


def save_runs(path: str | Path, pr: PaperRun) -> Path:
    """Pickle a :class:`PaperRun` (stack, runs, metrics, meta, reference rollout) to re-render the report later.

    The scenario itself is not pickled (it holds the Pinocchio model); :func:`load_runs` rebuilds it from the
    stack and checks that the rebuilt reference rollout equals the saved one.
    """
    import pickle

    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    blob = {
        "stack": pr.scenario.stack,
        "X_ref": pr.scenario.X_ref,
        "runs": pr.runs,
        "metrics": pr.metrics,
        "meta": pr.meta,
    }
    with p.open("wb") as f:
        pickle.dump(blob, f, protocol=pickle.HIGHEST_PROTOCOL)
    return p


def load_runs(path: str | Path) -> PaperRun:
    """Load a :func:`save_runs` file (only load files you wrote: this is a pickle).

    Raises:
        UsageError: The file does not exist, or the rebuilt reference rollout differs from the saved one
            (the code or the task file changed since the runs were saved).
    """
    import pickle

    from hccbench.scenario import build_scenario

    p = Path(path)
    if not p.is_file():
        raise UsageError(f"--from-runs: no such file '{p}'")
    with p.open("rb") as f:
        blob = pickle.load(f)  # noqa: S301 - our own cache file
    sc = build_scenario(blob["stack"])
    if sc.X_ref.shape != blob["X_ref"].shape or not np.allclose(sc.X_ref, blob["X_ref"], rtol=0, atol=1e-12):
        raise UsageError(f"--from-runs: '{p}' is stale (the reference rollout changed since it was saved)")
    return PaperRun(sc, blob["runs"], blob["metrics"], dict(blob["meta"]))


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m hccbench.paper --samples 1000 --seed 0 --out reports/paper [--solver clarabel]``."""
    p = argparse.ArgumentParser(prog="python -m hccbench.paper", description=__doc__.splitlines()[0])
    p.add_argument("--samples", type=int, default=1000, help="Monte-Carlo runs per controller (default 1000)")
    p.add_argument("--seed", type=int, default=0, help="noise-bank seed (default 0)")
    p.add_argument("--out", default="reports/paper", help="output directory (default reports/paper)")
    p.add_argument("--solver", default="clarabel", help="SDP back-end spec (default clarabel)")
    p.add_argument("--task", default="dipc_paper", help="task stack (default dipc_paper)")
    p.add_argument("--horizon", type=int, default=None, help="override N (labelled in the report)")
    p.add_argument("--chance", default=None, choices=("lmax", "trace", "off"), help="override the chance form")
    p.add_argument("--no-sf", action="store_true", help="do not run the extra hcc-sf column")
    p.add_argument("--no-per-step", action="store_true", help="skip the per-step noise (E12) check")
    p.add_argument("--save-runs", default=None, help="also pickle the runs there (to re-render without re-running)")
    p.add_argument("--from-runs", default=None, help="re-render the report from a --save-runs file (no runs)")
    p.add_argument(
        "--allow-dirty",
        action="store_true",
        help="write the report from a work tree with uncommitted changes (recorded as '+dirty', with a "
        "banner); without it a modified tree is refused",
    )
    args = p.parse_args(argv)
    try:
        from hccbench.conic import make_solver

        # a report names the commit that produced it: a modified tree is refused unless --allow-dirty (then the
        # report says '+dirty' and carries a banner); checked after the arguments, before any work
        state = provenance.git_state()
        if args.from_runs:
            pr = load_runs(args.from_runs)
            provenance.require_clean(state, args.allow_dirty, "python -m hccbench.paper")
            pr.meta.setdefault("notes", []).append(
                f"Rendered from saved runs (`--from-runs`) at commit `{state.label}`; the command above produced "
                f"them at `{pr.meta.get('git', 'unknown')}`."
            )
            if state.dirty:
                pr.meta["git_state"] = {"commit": state.commit, "dirty": True, "changed": state.changed}
        else:
            make_solver(args.solver)  # a bad back-end name fails here with the valid ones
            stack = paper_stack(args.task, args.horizon, args.chance)
            check_samples(args.samples)
            provenance.require_clean(state, args.allow_dirty, "python -m hccbench.paper")
            cmd = "python -m hccbench.paper " + " ".join(sys.argv[1:] if argv is None else list(argv))
            cmd = provenance.portable_text(cmd)
            pr = run_paper(
                args.samples,
                args.seed,
                args.solver,
                stack=stack,
                include_sf=not args.no_sf,
                per_step=not args.no_per_step,
                command=cmd.strip(),
            )
            if args.save_runs:
                save_runs(args.save_runs, pr)
        path = write_paper_report(args.out, pr.scenario, pr.runs, pr.metrics, pr.meta)
    except HccbenchError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(path)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
