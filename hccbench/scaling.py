"""The scaling sweep (issue 7): SDP size and solve time against horizon, degrees of freedom and levels.

Grid (:func:`grid`): robots from 3 to 7 DoF (``dipc`` 3, ``ur5`` 6, ``z1`` 6, ``panda`` 7), 1 to all levels of
their stack (derived with :func:`derive_stack`: the first ``m`` levels), horizons ``N ∈ {10, 20, 30, 40}``, and
the HCC formulations ``hcc`` (history/disturbance feedback, docs/method.md 3; Clarabel, and SCS on the DIPC and at
N = 10), ``hcc-sf`` (per-stage covariance SDP, docs/method.md 11; Clarabel) and ``hcc-fast`` (the same problem by the
Riccati dual method). Every cell also runs OSC on the same noise bank, for the Monte-Carlo variance ratio.

Stacks: the DIPC paper scenario; for the arms the reach stacks (``*_reach``) with the torque weight of the
torque stacks (``Ru = 0.01 M(q0)^{-1}``, see ``tasks/*_torque.toml``): with the reach stacks' ``Ru = 0.01 I`` the
arm SDPs failed at level 2-3 in most cells (Clarabel numerical errors, infeasible last levels) and the timings
of failed stacks are not comparable. No torque limits: the sweep measures the core SDPs.

Skip rule (:func:`skip_reason`). Before anything is built, the size of the largest task SDP of the history
formulation (task 1: ``Z = I``) is computed from the stack (:func:`history_size`): free entries of the causal
``𝐋`` ``n N r_0 + n n_w N(N−1)/2`` plus ``n N`` feedforward entries, and the largest PSD block
``max(n_1 + r_0 + (N−1) n_w, d_1 + r_0 + (N−2) n_w)`` (terminal LMI, chance LMI at τ = N−1). A cell is skipped
(status ``skipped``, with the estimate) when that block exceeds :data:`HISTORY_MAX_PSD` or the variables exceed
:data:`HISTORY_MAX_VARS`: measured on this machine, the 7-DoF Panda at N = 20 (PSD 143, 10 430 variables) took
about 30 s and 6-DoF arms at N = 30 (PSD 183, 16 920) about 16 s for the whole 3-level stack, while the
estimated growth puts the Panda at N = 30 (PSD 216) past several minutes and N = 40 (PSD 283) past the suite's
budget. The per-stage formulations are never skipped (blocks of at most ``p + 2n ≤ 21``).

Budget: about 30 minutes on this 2-core machine with the default :data:`SAMPLES` = 50 Monte-Carlo runs per cell
and :data:`CELL_TIME_LIMIT` per SDP stack.

Command (writes ``results.json``, ``README.md`` and the PNG plots)::

    python -m hccbench.scaling --out reports/scaling            # run the sweep (~30 min) and report
    python -m hccbench.scaling --out reports/scaling --report-only   # re-render from results.json

The ``scaling`` suite of :mod:`hccbench.suites` is this grid without the skipped cells, so
``hccbench run --suite scaling`` runs the same cells through the harness (its report has the times; the fits
and the skip table come from this module).
"""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np
from scipy import stats

from hccbench.document import Block, from_template, load_template, render_markdown
from hccbench.fmt import MISSING, interval, number, with_ci
from hccbench.hcc.report import SolveReport
from hccbench.jsonable import dumps
from hccbench.provenance import portable_text
from hccbench.taskfile import TaskStack

PROG = "python -m hccbench.scaling"

# robot -> (base stack, stack whose per-level Ru the arms take, or None)
ROBOTS: tuple[tuple[str, str, str | None], ...] = (
    ("dipc", "dipc_paper", None),
    ("ur5", "ur5_reach", "ur5_torque"),
    ("z1", "z1_reach", "z1_torque"),
    ("panda", "panda_reach", "panda_torque"),
)
HORIZONS: tuple[int, ...] = (10, 20, 30, 40)
SAMPLES = 50  # Monte-Carlo runs per cell (variance ratios only; the times do not depend on them)
SEED = 0
CELL_TIME_LIMIT = 300.0  # s per SDP stack (the controllers' time_limit)
HISTORY_MAX_PSD = 200  # largest PSD block of the history formulation allowed in the sweep
HISTORY_MAX_VARS = 25000  # variables of its largest task SDP allowed in the sweep
SF_STATE = {"hierarchy": "state"}
DOF_LEVELS = 2  # levels at which solve time is compared across robots (every robot has two)


@dataclass(frozen=True)
class GridCell:
    """One (stack, formulation, back-end) cell of the sweep.

    Attributes:
        robot: Robot name.
        dof: Joints ``n``.
        levels: Priority levels kept.
        N: Horizon.
        controller: ``hcc``, ``hcc-sf`` or ``hcc-fast``.
        solver: SDP back-end spec.
        settings: Controller settings.
        estimate: Estimated size of the largest task SDP (history formulation) or {}.
        skip: Reason the cell is not run, or None.
    """

    robot: str
    dof: int
    levels: int
    N: int
    controller: str
    solver: str
    settings: dict[str, Any] = field(default_factory=dict)
    estimate: dict[str, int] = field(default_factory=dict)
    skip: str | None = None

    @property
    def formulation(self) -> str:
        """``controller[solver]``."""
        return f"{self.controller}[{self.solver}]"


# ============================================================================================ stacks and sizes
def derive_stack(stack: TaskStack, levels: int, ru_from: str | None = None) -> TaskStack:
    """The first ``levels`` levels of ``stack`` (baseline damping lists cut to match), renamed ``<name>-<m>lvl``.

    Args:
        stack: The loaded stack.
        levels: Levels to keep (1..m).
        ru_from: Registered stack whose per-level ``Ru`` replaces this stack's (same robot and level count).

    Raises:
        ValueError: ``levels`` outside 1..m, or an ``ru_from`` stack of another robot or size.
    """
    from hccbench.taskfile import resolve_task

    m = len(stack.tasks)
    if not 1 <= levels <= m:
        raise ValueError(f"levels must be in 1..{m} for stack '{stack.name}', got {levels}")
    tasks = list(stack.tasks)
    name = f"{stack.name}-{levels}lvl"
    if ru_from is not None:
        src = resolve_task(ru_from)
        if src.robot != stack.robot or len(src.tasks) < m:
            raise ValueError(f"stack '{ru_from}' does not match '{stack.name}' (robot or levels)")
        tasks = [replace(t, Ru=src.tasks[i].Ru) for i, t in enumerate(tasks)]
        name = f"{stack.name}-Ru-{levels}lvl"
    hd = None if stack.hqp_damping is None else tuple(stack.hqp_damping[:levels])
    return replace(stack, name=name, tasks=tuple(tasks[:levels]), damping=tuple(stack.damping[:levels]), hqp_damping=hd)


def _rank(M: np.ndarray) -> int:
    from hccbench.sim import psd_factor

    return int(psd_factor(np.asarray(M, dtype=float)).shape[1])


def history_size(n: int, N: int, r0: int, nw: int, n1: int, d1: int | None) -> dict[str, int]:
    """Size of the history formulation's task-1 SDP (``Z = I``: its largest), before it is built.

    Args:
        n: Joints.
        N: Horizon.
        r0: ``rank Σ_q0`` (initial columns of ζ).
        nw: ``rank W`` (noise columns per stage).
        n1: Task-1 position dimension (terminal LMI rows).
        d1: Task-1 chance dimension (None: chance constraints off).

    Returns:
        ``n_vars`` (free ``𝐋`` entries + ``𝐯``) and ``largest_psd``: the terminal LMI
        ``[Σ̂ − DDᵀ, F; Fᵀ, I]`` has ``n_1`` + the columns a variable reaches at τ = N (``r_0 + (N−1) n_w``:
        the latest noise enters after the last input), a chance LMI at stage τ ``d_1 + r_0 + (τ−1) n_w``.
    """
    n_free = n * N * r0 + n * nw * N * (N - 1) // 2
    psd = n1 + r0 + (N - 1) * nw
    if d1 is not None and N >= 2:
        psd = max(psd, d1 + r0 + (N - 2) * nw)
    return {"n_vars": int(n_free + n * N), "largest_psd": int(psd)}


def stack_history_size(stack: TaskStack, N: int) -> dict[str, int]:
    """:func:`history_size` of a stack at horizon ``N``."""
    n = int(stack.q_cov.shape[0])
    t1 = stack.tasks[0]
    chance = stack.hcc.get("chance", "lmax")
    d1 = None if chance == "off" else (2 * t1.dim if stack.hcc.get("chance_state", "full") == "full" else t1.dim)
    return history_size(n, N, _rank(stack.q_cov), _rank(stack.W), t1.dim, d1)


#: Formulations whose SDP size is estimated before anything is built (and so may be skipped): the history
#: formulation's grows as O(N²) (:func:`stack_history_size`); the per-stage ones are never skipped.
SIZE_ESTIMATES: dict[str, Callable[[TaskStack, int], dict[str, int]]] = {"hcc": stack_history_size}


def skip_reason(controller: str, estimate: dict[str, int]) -> str | None:
    """Why a cell is not run (None: it is): an estimated formulation beyond the sweep's size budget."""
    if controller not in SIZE_ESTIMATES or not estimate:
        return None
    psd, nv = estimate["largest_psd"], estimate["n_vars"]
    if psd > HISTORY_MAX_PSD or nv > HISTORY_MAX_VARS:
        return (
            f"skipped: estimated largest PSD block {psd} x {psd} (limit {HISTORY_MAX_PSD}) and {nv} variables "
            f"(limit {HISTORY_MAX_VARS}) in the task-1 SDP exceed the sweep's time budget"
        )
    return None


def _formulations(robot: str, levels: int, max_levels: int, N: int) -> list[tuple[str, str, dict[str, Any]]]:
    out: list[tuple[str, str, dict[str, Any]]] = [("hcc", "clarabel", {"time_limit": CELL_TIME_LIMIT})]
    if robot == "dipc" or (N == 10 and levels == max_levels):
        out.append(("hcc", "scs", {"time_limit": CELL_TIME_LIMIT}))
    out.append(("hcc-sf", "clarabel", {**SF_STATE, "time_limit": CELL_TIME_LIMIT}))
    out.append(("hcc-fast", "clarabel", {**SF_STATE, "time_limit": CELL_TIME_LIMIT}))
    return out


def grid(robots: Sequence[str] | None = None, horizons: Sequence[int] = HORIZONS) -> list[GridCell]:
    """Every cell of the sweep, skipped ones included (with their reason and estimate)."""
    from hccbench.taskfile import resolve_task

    cells = []
    for robot, base, ru_from in ROBOTS:
        if robots is not None and robot not in robots:
            continue
        stack = resolve_task(base)
        m, n = len(stack.tasks), int(stack.q_cov.shape[0])
        for levels in range(1, m + 1):
            derived = derive_stack(stack, levels, ru_from)
            for N in horizons:
                for ctrl, solver, settings in _formulations(robot, levels, m, N):
                    size = SIZE_ESTIMATES.get(ctrl)
                    e = size(derived, N) if size is not None else {}
                    cells.append(GridCell(robot, n, levels, N, ctrl, solver, settings, e, skip_reason(ctrl, e)))
    return cells


def _transform(stack: TaskStack, levels: int, ru_from: str | None) -> TaskStack:
    return derive_stack(stack, levels, ru_from)


def scaling_suite(
    robots: Sequence[str] | None = None, horizons: Sequence[int] = HORIZONS, samples: int = SAMPLES
) -> Any:
    """The ``scaling`` suite: one entry per (robot, levels, N) with OSC and the cells of :func:`grid` not skipped."""
    from hccbench.suites import ControllerSpec, Suite, SuiteEntry

    base_of = {r: (b, ru) for r, b, ru in ROBOTS}
    groups: dict[tuple[str, int, int], list[GridCell]] = {}
    for c in grid(robots, horizons):
        groups.setdefault((c.robot, c.levels, c.N), []).append(c)
    entries = []
    for (robot, levels, N), cs in groups.items():
        base, ru = base_of[robot]
        specs: dict[tuple[str, tuple], ControllerSpec] = {}
        for c in cs:
            if c.skip is not None:
                continue
            key = (c.controller, tuple(sorted(c.settings.items())))
            prev = specs.get(key)
            solvers = (*prev.solvers, c.solver) if prev else (c.solver,)
            specs[key] = ControllerSpec(c.controller, dict(c.settings), solvers)
        ctrls = (ControllerSpec("osc"), *specs.values())
        entries.append(
            SuiteEntry(
                base,
                ctrls,
                horizon=N,
                samples=samples,
                seeds=(SEED,),
                transform=partial(_transform, levels=levels, ru_from=ru),
            )  # fmt: skip
        )
    return Suite(
        "scaling",
        "SDP size and time vs N (10-40), DoF (3-7) and levels (1-3): hcc (clarabel, scs), hcc-sf, hcc-fast; "
        "history cells over the size budget left out (python -m hccbench.scaling lists them)",
        tuple(entries),
        (ControllerSpec("osc"),),
    )


# ============================================================================================ fits
def fit_loglog(
    x: Sequence[float], y: Sequence[float], groups: Sequence[Any] | None = None, level: float = 0.95
) -> dict:
    """Least-squares slope of ``log y`` against ``log x``, with one intercept per group (default: one).

    Model ``log y = b log x + a_g + e``, ``e`` i.i.d.; the interval is ``b ± t_{(1+level)/2, ν} se(b)`` with
    ``ν = n − 1 − #groups`` (exact for normal errors).

    Returns:
        ``slope``, ``ci`` ([lo, hi] or None when ``ν < 1``), ``n``, ``dof``, ``residual_std``.
    """
    lx, ly = np.log(np.asarray(x, dtype=float)), np.log(np.asarray(y, dtype=float))
    g = ["all"] * len(lx) if groups is None else list(groups)
    if not (len(lx) == len(ly) == len(g)):
        raise ValueError("x, y and groups must have the same length")
    labels = sorted(set(g), key=str)
    Xd = np.column_stack([lx] + [np.array([gi == lab for gi in g], dtype=float) for lab in labels])
    n, p = Xd.shape
    if n < p or np.linalg.matrix_rank(Xd) < p:
        return {"slope": None, "ci": None, "n": n, "dof": n - p, "residual_std": None}
    coef, *_ = np.linalg.lstsq(Xd, ly, rcond=None)
    res = ly - Xd @ coef
    dof = n - p
    out: dict[str, Any] = {"slope": float(coef[0]), "ci": None, "n": n, "dof": dof, "residual_std": None}
    if dof >= 1:
        s2 = float(res @ res) / dof
        cov = s2 * np.linalg.inv(Xd.T @ Xd)
        half = float(stats.t.ppf(0.5 + level / 2, dof)) * math.sqrt(max(cov[0, 0], 0.0))
        out["ci"] = [out["slope"] - half, out["slope"] + half]
        out["residual_std"] = math.sqrt(s2)
    return out


# ============================================================================================ running
def _sizes_and_times(controller: str, info: dict[str, Any]) -> dict[str, Any]:
    """Sizes (each the largest over the levels' SDPs) and the summed setup/solve times from a controller's info."""
    rep = SolveReport.from_json(info)
    levels = rep.levels if rep is not None else []
    out: dict[str, Any] = {"levels_solved": len(levels)}
    for k in ("n_vars", "n_rows", "largest_psd", "n_psd", "n_soc"):  # the largest over the levels
        vals = [int(lv.sizes[k]) for lv in levels if lv.sizes.get(k) is not None]
        if vals:
            out[k] = max(vals)
    out["setup_time"] = rep.setup_time if rep is not None else 0.0  # assembly + back-end set-up
    out["solve_time"] = rep.solve_time if rep is not None else 0.0
    del controller  # one schema for every formulation
    return out


def trace_ratio(a: np.ndarray, b: np.ndarray, n_boot: int = 500, seed: int = 0) -> dict[str, Any]:
    """``tr Cov(a) / tr Cov(b)`` of paired samples (S, d), with a paired percentile-bootstrap 95 % interval."""
    if a.shape[0] < 3:
        return {"ratio": None, "ci": None}

    def tr(x: np.ndarray) -> float:
        return float(np.trace(np.atleast_2d(np.cov(x.T))))

    rng = np.random.default_rng(seed)
    idx = rng.integers(0, a.shape[0], size=(n_boot, a.shape[0]))
    reps = np.array([tr(a[i]) / tr(b[i]) for i in idx])
    return {"ratio": tr(a) / tr(b), "ci": np.quantile(reps, [0.025, 0.975]).tolist()}


def _row(c: GridCell, stack_name: str) -> dict[str, Any]:
    return {
        "robot": c.robot,
        "dof": c.dof,
        "levels": c.levels,
        "N": c.N,
        "controller": c.controller,
        "solver": c.solver,
        "formulation": c.formulation,
        "stack": stack_name,
        "estimate": dict(c.estimate),
    }


CellIndex = tuple[str, int, int, str]


def _index(cells: Sequence[dict[str, Any]]) -> dict[CellIndex, dict[str, Any]]:
    """The latest stored cell per (robot, N, levels, label)."""
    out: dict[CellIndex, dict[str, Any]] = {}
    for c in cells:
        levels = len(((c.get("config") or {}).get("stack") or {}).get("tasks") or [])
        k = (c["robot"], int(c["horizon"]), levels, c["label"])
        if k not in out or float(c.get("finished_at") or 0.0) >= float(out[k].get("finished_at") or 0.0):
            out[k] = c
    return out


def stored_rows(
    cells: Sequence[dict[str, Any]],
    terminal: Callable[[str], dict[str, np.ndarray]],
    robots: Sequence[str] | None = None,
    horizons: Sequence[int] = HORIZONS,
) -> list[dict[str, Any]]:
    """One result row per cell of :func:`grid`, from the harness's store (skipped cells with their estimate).

    Sizes and times come from the cell's stored solve report (:func:`_sizes_and_times`); the variance ratio is
    :func:`trace_ratio` of the level-1 terminal positions against OSC's of the same comparison (same noise,
    paired), from the store's terminal samples, when neither lost a run to divergence (the store keeps the
    positions of the runs that did not diverge, so the pairing is known only then; None otherwise). A grid
    cell not in the store is a row with status ``missing``.

    Args:
        cells: :meth:`hccbench.store.Store.cells`.
        terminal: :meth:`hccbench.store.Store.terminal` (cell key -> terminal positions per task).
        robots: Robots of the grid (None: all).
        horizons: Horizons of the grid.
    """
    from hccbench.labels import cell_label

    idx = _index(cells)
    rows: list[dict[str, Any]] = []
    for g in grid(robots, horizons):
        row = _row(g, "")
        if g.skip is not None:
            rows.append({**row, "status": "skipped", "message": g.skip})
            continue
        c = idx.get((g.robot, g.N, g.levels, cell_label(g.controller, g.solver, g.settings)))
        if c is None:
            rows.append({**row, "status": "missing", "message": "not in the store (run the suite)"})
            continue
        row.update(
            {
                "stack": c["task"],
                "status": c["status"],
                "message": portable_text(c.get("error") or "")[:300],  # no machine paths in a committed report
                "prepare_time": float(c.get("prepare_time") or 0.0),
            }
        )
        row.update(_sizes_and_times(g.controller, c.get("info") or {}))
        osc = idx.get((g.robot, g.N, g.levels, "osc"))
        m = c.get("metrics") or {}
        if c["status"] == "ok" and osc is not None and osc["status"] == "ok":
            t1 = ((c.get("config") or {}).get("stack") or {}).get("tasks", [{}])[0].get("name")
            a, b = terminal(c["cell_key"]).get(t1), terminal(osc["cell_key"]).get(t1)
            full = int(m.get("diverged") or 0) == 0 and int((osc.get("metrics") or {}).get("diverged") or 0) == 0
            tr = trace_ratio(a, b) if full and a is not None and b is not None else {"ratio": None, "ci": None}
            row["var_ratio"], row["var_ratio_ci"] = tr["ratio"], tr["ci"]
            row["diverged"] = int(m.get("diverged") or 0)
            row["samples"] = int(m.get("samples") or 0)
        rows.append(row)
    return rows


# ============================================================================================ report
def _ok(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    return [r for r in rows if r.get("status") == "ok" and (r.get("solve_time") or 0) > 0]


def _total(r: dict[str, Any]) -> float:
    return float(r.get("setup_time") or 0.0) + float(r.get("solve_time") or 0.0)


def growth_rates(rows: list[dict[str, Any]], metric: str = "solve_time") -> list[dict[str, Any]]:
    """Fitted log-log slopes of a time against N and against DoF, per formulation (successful cells only).

    ``metric``: ``"solve_time"`` (inside the back-end) or ``"total"`` (setup + solve).

    * vs N: every robot at all its levels, one intercept per robot (pooled slope), and per robot;
    * vs DoF: two levels (every robot has them: the DIPC's own stack, the arms' EE and elbow), one intercept
      per N.
    """
    ok = _ok(rows)
    val = _total if metric == "total" else (lambda r: float(r["solve_time"]))
    out = []
    maxlv = {}
    for r in rows:
        maxlv[r["robot"]] = max(maxlv.get(r["robot"], 0), r["levels"])
    for f in sorted({r["formulation"] for r in ok}):
        fr = [r for r in ok if r["formulation"] == f]
        top = [r for r in fr if r["levels"] == maxlv[r["robot"]]]
        if top:
            fit = fit_loglog([r["N"] for r in top], [val(r) for r in top], [r["robot"] for r in top])
            out.append({"formulation": f, "against": "N", "subset": "all robots, all levels (robot intercepts)", **fit})
        for robot in sorted({r["robot"] for r in top}):
            rr = [r for r in top if r["robot"] == robot]
            if len(rr) >= 2:
                fit = fit_loglog([r["N"] for r in rr], [val(r) for r in rr])
                out.append({"formulation": f, "against": "N", "subset": f"{robot}, {maxlv[robot]} levels", **fit})
        two = [r for r in fr if r["levels"] == DOF_LEVELS]
        if len({r["dof"] for r in two}) >= 2:
            fit = fit_loglog([r["dof"] for r in two], [val(r) for r in two], [r["N"] for r in two])
            sub = f"{DOF_LEVELS} levels, all N (N intercepts)"
            out.append({"formulation": f, "against": "DoF", "subset": sub, **fit})
    return out


def _legend(axes: Any, **kw: Any) -> None:
    """One legend on the last axis that has labelled lines (none when no axis has)."""
    for ax in reversed(list(axes)):
        if ax.get_legend_handles_labels()[0]:
            ax.legend(**kw)
            return


def plots(rows: list[dict[str, Any]], out: Path) -> dict[str, str]:
    """PNG plots: solve time vs N (log-log, per formulation and robot), vs DoF, vs levels."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ok = _ok(rows)
    forms = sorted({r["formulation"] for r in ok})
    robots = [r for r, _, _ in ROBOTS if any(x["robot"] == r for x in ok)]
    maxlv = {r: max(x["levels"] for x in rows if x["robot"] == r) for r in robots}
    paths = {}
    fig, axes = plt.subplots(1, len(forms), figsize=(4.2 * len(forms), 3.8), squeeze=False, sharey=True)
    for ax, f in zip(axes[0], forms, strict=True):
        for robot in robots:
            sel = (x for x in ok if x["formulation"] == f and x["robot"] == robot and x["levels"] == maxlv[robot])
            rr = sorted(sel, key=lambda x: x["N"])
            if rr:
                ax.loglog(
                    [x["N"] for x in rr], [x["solve_time"] for x in rr], "o-", label=f"{robot} ({rr[0]['dof']} DoF)"
                )
        sk = [
            x for x in rows if x["formulation"] == f and x["status"] == "skipped" and x["levels"] == maxlv[x["robot"]]
        ]
        for x in sk:
            ax.axvline(x["N"], color="0.85", lw=0.8, zorder=0)
        ax.set_title(f"{f}, all levels")
        ax.set_xlabel("horizon N")
        ax.set_xticks(list(HORIZONS), [str(h) for h in HORIZONS])
        ax.grid(True, which="both", alpha=0.3)
    axes[0][0].set_ylabel("SDP solve time (s), all levels")
    _legend(axes[0], fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "solve_vs_N.png", dpi=110)
    plt.close(fig)
    paths["N"] = "solve_vs_N.png"

    fig, axes = plt.subplots(1, len(forms), figsize=(4.2 * len(forms), 3.8), squeeze=False, sharey=True)
    for ax, f in zip(axes[0], forms, strict=True):
        for N in HORIZONS:
            rr = sorted(
                (x for x in ok if x["formulation"] == f and x["levels"] == DOF_LEVELS and x["N"] == N),
                key=lambda x: x["dof"],
            )
            if rr:
                ax.loglog([x["dof"] for x in rr], [x["solve_time"] for x in rr], "o", label=f"N = {N}")
        ax.set_title(f"{f}, {DOF_LEVELS} levels")
        ax.set_xlabel("degrees of freedom n")
        ax.set_xticks([3, 6, 7], ["3", "6", "7"])
        ax.grid(True, which="both", alpha=0.3)
    axes[0][0].set_ylabel("SDP solve time (s)")
    _legend(axes[0], fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "solve_vs_dof.png", dpi=110)
    plt.close(fig)
    paths["DoF"] = "solve_vs_dof.png"

    fig, axes = plt.subplots(1, len(forms), figsize=(4.2 * len(forms), 3.8), squeeze=False, sharey=True)
    for ax, f in zip(axes[0], forms, strict=True):
        for robot in robots:
            for N in (10, 20):
                rr = sorted((x for x in ok if x["formulation"] == f and x["robot"] == robot and x["N"] == N),
                            key=lambda x: x["levels"])  # fmt: skip
                if len(rr) >= 2:
                    ax.semilogy([x["levels"] for x in rr], [x["solve_time"] for x in rr], "o-", label=f"{robot} N={N}")
        ax.set_title(f)
        ax.set_xlabel("priority levels")
        ax.set_xticks([1, 2, 3])
        ax.grid(True, which="both", alpha=0.3)
    axes[0][0].set_ylabel("SDP solve time (s), all levels")
    _legend(axes[0], fontsize=6, ncol=2)
    fig.tight_layout()
    fig.savefig(out / "solve_vs_levels.png", dpi=110)
    plt.close(fig)
    paths["levels"] = "solve_vs_levels.png"
    return paths


def _ci2(f: dict[str, Any] | None) -> str:
    return MISSING if f is None else interval(f.get("ci"))


def fit_rows(rows: list[dict[str, Any]]) -> list[list[str]]:
    """The table of fitted growth rates: solve time and setup + solve time, per formulation and subset."""
    fits_total = {(f["formulation"], f["against"], f["subset"]): f for f in growth_rates(rows, "total")}
    out = []
    for f in growth_rates(rows):
        t = fits_total.get((f["formulation"], f["against"], f["subset"]))
        out.append(
            [
                f["formulation"],
                f["against"],
                f"{f['subset']} (n = {f['n']})",
                number(f["slope"]),
                _ci2(f),
                number(None if t is None else t["slope"]),
                _ci2(t),
            ]
        )
    return out


def reading(rows: list[dict[str, Any]]) -> list[str]:
    """Data-driven notes on the fits: each formulation's pooled slope and largest N, where the skip rule stops."""
    fits = growth_rates(rows)
    pooled = {f["formulation"]: f for f in fits if f["against"] == "N" and f["subset"].startswith("all robots")}
    ok = _ok(rows)
    lines = []
    for form, f in sorted(pooled.items()):
        n_max = max((r["N"] for r in ok if r["formulation"] == form), default=0)
        if f["slope"] is not None:
            lines.append(
                f"`{form}`: solve time grows as N^{number(f['slope'])} (pooled over robots); solved up to N = {n_max}."
            )
    stops: dict[str, int] = {}
    for r in rows:
        if r["status"] == "skipped":
            stops[r["robot"]] = min(stops.get(r["robot"], r["N"]), r["N"])
    if stops:
        where = ", ".join(f"N = {N} on {robot}" for robot, N in sorted(stops.items(), key=lambda x: x[1]))
        lines.append(
            f"The history formulation stops (skip rule) at {where}; the per-stage formulations run every cell."
        )
    return lines


CELL_HEADER = [
    "robot",
    "DoF",
    "levels",
    "N",
    "formulation",
    "status",
    "vars",
    "rows",
    "max PSD",
    "#PSD",
    "setup (s)",
    "solve (s)",
    "var ratio [95 %]",
    "note",
]


def cell_rows(rows: list[dict[str, Any]]) -> list[list[str]]:
    """Every cell of the grid (skipped ones with the estimated sizes, ``~``)."""
    order = {r: i for i, (r, _, _) in enumerate(ROBOTS)}
    out = []
    for r in sorted(rows, key=lambda r: (order.get(r["robot"], 9), r["levels"], r["N"], r["formulation"])):
        est = r.get("estimate") or {}
        if r["status"] == "skipped":
            sizes = [f"~{est.get('n_vars')}", MISSING, f"~{est.get('largest_psd')}", MISSING]
        else:
            sizes = [number(r.get(k)) for k in ("n_vars", "n_rows", "largest_psd", "n_psd")]
        note = (r.get("message") or "").replace("|", "/") if r["status"] != "ok" else ""
        out.append(
            [r["robot"], str(r["dof"]), str(r["levels"]), str(r["N"]), r["formulation"], r["status"], *sizes]
            + [
                number(r.get("setup_time")),
                number(r.get("solve_time")),
                with_ci(r.get("var_ratio"), r.get("var_ratio_ci")),
            ]
            + [note[:160]]
        )
    return out


def build_report(doc: dict[str, Any], figs: dict[str, str], env: dict[str, Any] | None = None) -> list[Block]:
    """The document of ``reports/scaling`` (``templates/scaling.md`` filled from the results document)."""
    from hccbench.report_sections import provenance_blocks

    rows, meta = doc["rows"], doc["meta"]
    n_ok = sum(r["status"] == "ok" for r in rows)
    n_skip = sum(r["status"] == "skipped" for r in rows)
    wall = meta.get("wall_time")
    fields = {
        "command": meta.get("command", PROG),
        "commit": meta.get("commit", "unknown"),
        "cpu": meta.get("cpu", "?"),
        "cores": meta.get("cores", "?"),
        "wall_min": number(None if wall is None else float(wall) / 60.0),
        "samples": meta.get("samples"),
        "cell_time_limit": number(meta.get("cell_time_limit")),
        "n_cells": len(rows),
        "n_ok": n_ok,
        "n_failed": len(rows) - n_ok - n_skip,
        "n_skipped": n_skip,
        "history_max_psd": meta.get("history_max_psd"),
        "history_max_vars": meta.get("history_max_vars"),
    }
    banner = meta.get("dirty_banner") or ""
    blocks = {
        "dirty": [Block("note", banner.removeprefix("> "))] if banner else [],
        "fits": [
            Block(
                "table",
                [
                    "formulation",
                    "against",
                    "cells",
                    "slope (solve)",
                    "95 % interval",
                    "slope (setup + solve)",
                    "95 % interval",
                ],
                fit_rows(rows),
            )
        ],
        "reading": [Block("ul", reading(rows))] if reading(rows) else [],
        "plots": [Block("img", figs[k], alt) for k, alt in FIGURES if k in figs],
        "cells": [Block("table", CELL_HEADER, cell_rows(rows))],
        "provenance": provenance_blocks(env) if env else [],
    }
    return from_template(load_template("scaling"), fields, blocks)


FIGURES = (("N", "solve time vs N"), ("DoF", "solve time vs DoF"), ("levels", "solve time vs levels"))


def write_outputs(doc: dict[str, Any], out: Path, env: dict[str, Any] | None = None) -> Path:
    """``results.json``, the plots and ``README.md`` of the results document in ``out``."""
    out.mkdir(parents=True, exist_ok=True)
    (out / "results.json").write_text(dumps(doc) + "\n", encoding="utf-8")
    figs = plots(doc["rows"], out)
    path = out / "README.md"
    path.write_text(render_markdown(build_report(doc, figs, env)), encoding="utf-8")
    return path


def _harness_args(a: argparse.Namespace) -> argparse.Namespace:
    from hccbench.cli import build_parser

    argv = ["run", "--suite", "scaling", "--out", a.store, "--no-report", "--no-record", "--allow-failures"]
    if a.jobs is not None:
        argv += ["--jobs", str(a.jobs)]
    if a.quiet:
        argv.append("--quiet")
    return build_parser().parse_args(argv)


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m hccbench.scaling``: run the suite through the harness (resumable) and render from the store."""
    from hccbench import harness
    from hccbench.errors import EXIT_USAGE, UsageError
    from hccbench.provenance import dirty_banner, git_state, require_clean
    from hccbench.store import Store

    ap = argparse.ArgumentParser(prog=PROG, description=(__doc__ or "").splitlines()[0])
    ap.add_argument("--out", default="reports/scaling", help="report directory (results.json, README.md, PNGs)")
    ap.add_argument("--store", default="runs/scaling", help="results store of the harness (default runs/scaling)")
    ap.add_argument("--samples", type=int, default=SAMPLES, help=f"Monte-Carlo runs per cell (default {SAMPLES})")
    ap.add_argument("--robots", nargs="*", default=None, help="subset of robots (default all)")
    ap.add_argument("--horizons", nargs="*", type=int, default=list(HORIZONS), help="horizons (default 10 20 30 40)")
    ap.add_argument("--jobs", type=int, default=None, help="harness worker processes (default: all cores)")
    ap.add_argument("--report-only", action="store_true", help="only render the report from the store")
    ap.add_argument("--allow-dirty", action="store_true", help="write the report from a modified work tree")
    ap.add_argument("--quiet", action="store_true", help="no progress output")
    a = ap.parse_args(argv)
    try:
        robots = [r for r, _, _ in ROBOTS]
        for r in a.robots or []:
            if r not in robots:
                raise UsageError(f"unknown robot '{r}' (valid: {', '.join(robots)})")
        if a.samples < 2:
            raise UsageError(f"--samples must be >= 2, got {a.samples}")
        state = git_state()
        require_clean(state, a.allow_dirty, PROG)
        if not a.report_only:
            code = harness.run_command(_harness_args(a), scaling_suite(a.robots, a.horizons, a.samples))
            if code not in (0, 3):
                return code
        store = Store.open_readonly(Path(a.store))
        if store is None:
            raise UsageError(f"no results store at '{a.store}' (run without --report-only first)")
        try:
            rows = stored_rows(store.cells(), store.terminal, a.robots, a.horizons)
            runs = store.runs()
        finally:
            store.close()
    except UsageError as exc:
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    env = (runs[-1].get("environment") or None) if runs else None
    meta = {
        "command": " ".join([PROG, *(argv if argv is not None else sys.argv[1:])]),
        "commit": state.label,
        "dirty_banner": dirty_banner(state),
        "samples": a.samples,
        "seed": SEED,
        "cell_time_limit": CELL_TIME_LIMIT,
        "history_max_psd": HISTORY_MAX_PSD,
        "history_max_vars": HISTORY_MAX_VARS,
        "horizons": list(a.horizons),
        "cpu": (env or {}).get("cpu"),
        "cores": (env or {}).get("cores"),
        "wall_time": sum(
            max(0.0, float(r.get("finished_at") or 0.0) - float(r.get("started_at") or 0.0)) for r in runs
        ),
    }
    path = write_outputs({"meta": meta, "rows": rows}, Path(a.out), env)
    if not a.quiet:
        print(f"{PROG}: {len(rows)} cells -> {path}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
