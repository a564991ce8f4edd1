"""Does HCC keep its covariance promise on the nonlinear robot? (issue 9; ``reports/promise``).

A study of the harness: the suite :func:`promise_suite` (entry point ``promise`` of ``hccbench.suites``) names
every HCC variant (:data:`VARIANTS`, controller specs with typed settings and the variant's label) on every
built-in scenario and horizon (:data:`SCENARIOS`); ``hccbench run --suite promise`` (or this module's wrapper)
runs it into a results store, and :func:`build_report` renders ``templates/promise.md`` from the store.

``python -m hccbench.promise --samples 1000 --seeds 0,1 --out reports/promise`` runs the suite into
``--store`` (default ``runs/promise``, resumable: cells already stored are skipped) and writes
``promise.json`` (every number of the report), ``README.md`` and ``promise.png`` into ``--out``.

Each (scenario, horizon) is ONE comparison of the harness whose noise bank is the concatenation of the seeds'
banks (:attr:`hccbench.suites.SuiteEntry.pool_seeds`: common random numbers, every variant sees the same runs),
evaluated with the linear model too (:attr:`~hccbench.suites.SuiteEntry.linear_model`). Per cell and task the
store then holds (:mod:`hccbench.metrics`, :mod:`hccbench.linear_model`):

* the promise-kept ratio ``λ_max(Σ̂_{i,N}, Σ^d_i)`` of the nonlinear Monte-Carlo (all seeds pooled) with its 95 %
  percentile-bootstrap interval, and per seed (``<task>.promise_seeds``);
* the same ratio for the *linear* model: exact (``pred_promise``, from the policy's predictions) and by
  Monte-Carlo on the linear model (S-2) with the linearised task outputs (S-3) along the variant's own
  linearisation and the same noise (``<task>.lin_promise``);
* the per-stage chance levels ``P̂(‖x_{i,τ} − μ̂_{i,τ}‖ ≤ ε_i)``, the hierarchy-violation fractions ``HV_frac``
  (docs/method.md §7) and the preparation time.

The report derives from them the chance level over the stages the variant constrains (``1..N−1``, or ``1..N``
with a terminal chance constraint) with its Clopper-Pearson interval, ``HV_frac`` against plain ``hcc``'s and
the extra time over the variant's base formulation.

The iteration of ``hcc-iter`` uses its own noise bank (:data:`hccbench.iteration.ITERATION_SEED`), never an
evaluation bank. The history formulation runs at ``N = 10`` on the arm stacks (its O(N²) SDP at the stacks'
``N = 30`` takes minutes per solve and is infeasible or diverges there); every other variant runs at the
stack's own horizon too. Plain ``hcc`` is solved through the same code as iteration 0 of ``hcc-iter``
(``hcc-iter`` with ``iterations = 1``: nothing iterated), so its numbers are the base of every corrected variant.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from hccbench.document import Block, from_template, load_template, render_markdown, text_blocks
from hccbench.errors import EXIT_USAGE, UsageError
from hccbench.fmt import MISSING, interval, number
from hccbench.iteration import ITERATION_SEED
from hccbench.jsonable import dumps
from hccbench.metrics import CI_LEVEL, clopper_pearson
from hccbench.provenance import dirty_banner, git_state, require_clean
from hccbench.suites import ControllerSpec, Suite, SuiteEntry
from hccbench.taskfile import resolve_task

PROG = "python -m hccbench.promise"
TEMPLATE = "promise"
SOLVER = "clarabel"
DEFAULT_STORE = "runs/promise"
DEFAULT_OUT = "reports/promise"
DEFAULT_SEEDS = (0, 1)
DEFAULT_SAMPLES = 1000
MIN_SAMPLES = 10


# ================================================================================================ variants
@dataclass(frozen=True)
class Variant:
    """One HCC variant of the report.

    Attributes:
        key: Short identifier (``--variants``, JSON).
        label: Table label, and the cell label in the store (it seeds the cell's bootstrap streams).
        controller: Registered controller (``hcc-sf``, ``hcc-fast`` or ``hcc-iter``).
        settings: Controller settings.
        family: ``"history"`` (solves the history-feedback SDP) or ``"state"`` (per-stage formulation).
        base: Key of the variant whose solve this one extends (extra time is measured against it).
        note: One line for the table of variants.
    """

    key: str
    label: str
    controller: str
    settings: dict[str, Any]
    family: str
    base: str
    note: str

    @property
    def spec(self) -> ControllerSpec:
        """The suite's controller spec of this variant (labelled, on :data:`SOLVER`)."""
        return ControllerSpec(self.controller, dict(self.settings), (SOLVER,), self.label)

    @property
    def iterated(self) -> bool:
        """Whether the variant iterates (``hcc-iter`` with more than one solve)."""
        return self.controller == "hcc-iter" and self.settings.get("iterations", 4) != 1


# history bases: no null level, the stack's chance stages
_H: dict[str, Any] = {"null_level": 0.0, "terminal_chance": "stack"}
# plain hcc: the history SDP of iteration 0 of hcc-iter, nothing iterated
_PLAIN: dict[str, Any] = {"base": "hcc", "iterations": 1, **_H}
VARIANTS: tuple[Variant, ...] = (
    Variant(
        "hcc",
        "hcc (reconstruction)",
        "hcc-iter",
        {**_PLAIN, "execution": "reconstruction"},
        "history",
        "hcc",
        "the paper's HCC: history feedback, noise hierarchy, disturbance reconstruction (P-38)",
    ),
    Variant(
        "hcc-markov",
        "hcc (markov)",
        "hcc-iter",
        {**_PLAIN, "execution": "markov"},
        "history",
        "hcc",
        "the same SDP solution executed as Markov state feedback (docs/method.md §5)",
    ),
    Variant(
        "hcc-sf",
        "hcc-sf",
        "hcc-sf",
        {"hierarchy": "state"},
        "state",
        "hcc-sf",
        "per-stage covariance SDP, state-feedback hierarchy (docs/method.md §11)",
    ),
    Variant(
        "hcc-fast",
        "hcc-fast",
        "hcc-fast",
        {"hierarchy": "state"},
        "state",
        "hcc-fast",
        "the hcc-sf problem by the Riccati dual method (SDP fallback)",
    ),
    Variant(
        "iter-hcc-relin",
        "hcc-iter[hcc recon, re-linearise only]",
        "hcc-iter",
        {"base": "hcc", "execution": "reconstruction", "correction": "none", "tol": 0.0, "iterations": 3, **_H},
        "history",
        "hcc",
        "docs/method.md §5's iterative covariance steering: re-linearise about the closed-loop mean",
    ),
    Variant(
        "iter-hcc",
        "hcc-iter[hcc recon, empirical]",
        "hcc-iter",
        {"base": "hcc", "execution": "reconstruction", **_H},
        "history",
        "hcc",
        "the paper's hcc with the bounds corrected by the measured model error",
    ),
    Variant(
        "iter-hcc-curv",
        "hcc-iter[hcc recon, curvature]",
        "hcc-iter",
        {"base": "hcc", "execution": "reconstruction", "curvature": True, **_H},
        "history",
        "hcc",
        "the paper's hcc with the bounds corrected by the second-order curvature term",
    ),
    Variant(
        "iter-hcc-markov",
        "hcc-iter[hcc markov, empirical]",
        "hcc-iter",
        {"base": "hcc", "execution": "markov", **_H},
        "history",
        "hcc-markov",
        "history feedback executed as Markov state feedback, bounds corrected",
    ),
    Variant(
        "iter-sf",
        "hcc-iter[hcc-sf, empirical]",
        "hcc-iter",
        {"base": "hcc-sf"},
        "state",
        "hcc-sf",
        "the default configuration on the hcc-sf SDP",
    ),
    Variant(
        "iter-fast-nonull",
        "hcc-iter[hcc-fast, no null level]",
        "hcc-iter",
        {"base": "hcc-fast", "null_level": 0.0},
        "state",
        "hcc-fast",
        "ablation: the default without the residual null-space level",
    ),
    Variant(
        "iter-fast-curv",
        "hcc-iter[hcc-fast, curvature]",
        "hcc-iter",
        {"base": "hcc-fast", "curvature": True},
        "state",
        "hcc-fast",
        "the default with the curvature correction instead of the empirical one",
    ),
    Variant(
        "hcc-iter",
        "hcc-iter (default)",
        "hcc-iter",
        {},
        "state",
        "hcc-fast",
        "the default: hcc-fast, empirical correction, null-space level, terminal chance where solvable",
    ),
)
VARIANT_BY_KEY = {v.key: v for v in VARIANTS}
VARIANT_BY_LABEL = {v.label: v for v in VARIANTS}
DEFAULT_VARIANT = "hcc-iter"
PLAIN_HCC = "hcc"

#: Scenario -> horizons per family (the history formulation at N = 10 on the arm stacks).
SCENARIOS: dict[str, dict[str, tuple[int, ...]]] = {
    "dipc_paper": {"history": (30,), "state": (30,)},
    "dipc_gentle": {"history": (30,), "state": (30,)},
    "dipc_paper_long": {"history": (60,), "state": (60,)},
    "panda_reach": {"history": (10,), "state": (10, 30)},
    "ur5_reach": {"history": (10,), "state": (10, 30)},
    "z1_reach": {"history": (10,), "state": (10, 30)},
}


# ================================================================================================ the suite
def _check_names(kind: str, names: Sequence[str], valid: Sequence[str]) -> None:
    for n in names:
        if n not in valid:
            raise UsageError(f"unknown {kind} '{n}' (valid: {', '.join(valid)})")


def promise_suite(
    scenarios: Sequence[str] | None = None,
    variants: Sequence[str] | None = None,
    seeds: Sequence[int] = DEFAULT_SEEDS,
    samples: int = DEFAULT_SAMPLES,
) -> Suite:
    """The ``promise`` suite: one pooled-seed comparison per (scenario, horizon) with its variants.

    Args:
        scenarios: Scenario names (keys of :data:`SCENARIOS`; None: all).
        variants: Variant keys (None: all), in :data:`VARIANTS` order whatever the order given.
        seeds: Evaluation seeds, pooled into one bank per comparison.
        samples: Monte-Carlo runs per seed.

    Raises:
        UsageError: An unknown scenario or variant, no seed, or fewer than :data:`MIN_SAMPLES` runs.
    """
    scen = list(SCENARIOS) if scenarios is None else list(scenarios)
    keys = list(VARIANT_BY_KEY) if variants is None else list(variants)
    _check_names("scenario", scen, list(SCENARIOS))
    _check_names("variant", keys, list(VARIANT_BY_KEY))
    if not seeds:
        raise UsageError("the promise suite needs at least one seed")
    if samples < MIN_SAMPLES:
        raise UsageError(f"samples must be >= {MIN_SAMPLES}, got {samples}")
    chosen = [v for v in VARIANTS if v.key in keys]
    entries = []
    for name in scen:
        fam = SCENARIOS[name]
        own = int(resolve_task(name).horizon)
        for N in sorted({n for hs in fam.values() for n in hs}):
            specs = tuple(v.spec for v in chosen if N in fam[v.family])
            if not specs:
                continue
            entries.append(
                SuiteEntry(
                    name,
                    specs,
                    horizon=None if N == own else N,
                    samples=int(samples),
                    seeds=tuple(int(s) for s in seeds),
                    pool_seeds=True,
                    linear_model=True,
                )
            )
    if not entries:
        raise UsageError(f"no cells: no variant among {', '.join(keys)} runs on {', '.join(scen)}")
    return Suite(
        "promise",
        "every HCC variant's linear-model promise against the nonlinear Monte-Carlo, seeds pooled (reports/promise)",
        tuple(entries),
        tuple(v.spec for v in chosen if v.family == "state"),
    )


# ================================================================================================ store -> data
def _chance_row(metr: dict[str, Any], t: str, stages: list[int]) -> tuple[Any, Any, Any]:
    """Min chance level over the constrained stages, its Clopper-Pearson interval and the stage."""
    ch = metr.get(f"{t}.chance") or []
    used = int(metr.get("used") or 0)
    con = [ch[s - 1] for s in stages if s - 1 < len(ch) and ch[s - 1] is not None]
    if not con:
        return None, None, None
    cmin = min(con)
    cp = clopper_pearson(int(round(cmin * used)), used, CI_LEVEL) if used else None
    return cmin, None if cp is None else [float(cp[0]), float(cp[1])], stages[int(np.argmin(con))]


def _task_rows(cell: dict[str, Any], stages: list[int]) -> dict[str, Any]:
    metr = cell["metrics"]
    rows = {}
    for tk in cell["config"]["stack"]["tasks"]:
        t = tk["name"]
        cmin, cci, cst = _chance_row(metr, t, stages)
        rows[t] = {
            "promise": metr.get(f"{t}.promise"),
            "promise_ci": metr.get(f"{t}.promise.ci"),
            "promise_seeds": metr.get(f"{t}.promise_seeds") or [metr.get(f"{t}.promise")],
            "pred_promise": metr.get(f"{t}.pred_promise"),
            "lin_promise": metr.get(f"{t}.lin_promise"),
            "lin_promise_ci": metr.get(f"{t}.lin_promise.ci"),
            "chance_constrained": cmin,
            "chance_constrained_ci": cci,
            "chance_constrained_stage": cst,
            "chance_all": metr.get(f"{t}.chance_min"),
            "chance_all_stage": metr.get(f"{t}.chance_min_stage"),
            "eta": float(tk["eta"]),
            "l2_target": metr.get(f"{t}.l2_target"),
            "e_mean": metr.get(f"{t}.e_mean"),
        }
    return rows


def cell_data(cell: dict[str, Any]) -> dict[str, Any]:
    """One stored cell of the promise suite in the report's form (the schema of ``promise.json``)."""
    v = VARIANT_BY_LABEL[cell["label"]]
    N = int(cell["horizon"])
    info = cell.get("info") or {}
    out: dict[str, Any] = {
        "scenario": cell["task"],
        "N": N,
        "variant": v.key,
        "status": cell["status"],
        "message": cell.get("error") or "",
        "prepare_time": float(cell.get("prepare_time") or 0.0),
    }
    if v.controller == "hcc-iter":  # the iteration's diagnostics (hccbench.controllers.hcc_iter)
        it = (info.get("details") or {}).get("iteration") or {}
        out["iterations"] = it.get("iterations")
        out["chosen"] = it.get("chosen")
        out["stop"] = it.get("stop")
        out["promise_per_iteration"] = it.get("promise_per_iteration")
        out["solve_times"] = it.get("solve_times")
        out["cached"] = [any(a.get("cached") for a in x.get("attempts", [])) for x in it.get("iterates", [])]
        out["terminal_chance"] = it.get("terminal_chance")
        out["iter_time"] = it.get("time")
        out["bounds"] = [x.get("bounds") for x in it.get("iterates", [])]
        out["iterates"] = it.get("iterates")
    else:
        hcc = (cell.get("config") or {}).get("stack", {}).get("hcc") or {}
        out["solve_times"] = [out["prepare_time"]]
        out["cached"] = [bool(info.get("cached", False))]
        out["terminal_chance"] = bool(hcc.get("terminal_chance", False))
    out["time"] = float(cell.get("wall_time") or 0.0)
    if cell["status"] != "ok":
        return out
    metr = cell["metrics"]
    stages = list(range(1, N)) + ([N] if out["terminal_chance"] else [])
    out["samples"] = int(metr["samples"])
    out["diverged"] = int(metr["diverged"])
    out["tasks"] = _task_rows(cell, stages)
    out["hv"] = {
        k[len("hv_frac.") :]: {"frac": metr[k], "ci": metr.get(k + ".ci")}
        for k in metr
        if k.startswith("hv_frac.") and not k.endswith((".ci", ".ci_method"))
    }
    return out


def _pool_of(cell: dict[str, Any]) -> tuple[int, ...]:
    return tuple((cell.get("config") or {}).get("pool") or [cell["seed"]])


def collect(cells: Sequence[dict[str, Any]], suite: Suite) -> dict[str, Any]:
    """The report's data from the store's cells: for every cell of the suite the latest stored one.

    A cell matches a suite entry by task, horizon, label, pooled seeds and runs per seed; cells of the store
    that belong to no entry (other seeds, sample sizes, variants) are left out.
    """
    latest: dict[tuple[str, int, str, tuple[int, ...], int], dict[str, Any]] = {}
    for c in cells:
        k = (c["task"], int(c["horizon"]), c["label"], _pool_of(c), int(c["samples"]))
        if k not in latest or float(c.get("finished_at") or 0.0) >= float(latest[k].get("finished_at") or 0.0):
            latest[k] = c
    out, seeds, samples = [], [], 0
    for e in suite.entries:
        N = e.horizon or int(resolve_task(e.task).horizon)
        seeds, samples = list(e.seeds), e.samples
        for spec in e.controllers:
            c = latest.get((e.task, N, spec.label, tuple(e.seeds), e.samples))
            if c is not None:
                out.append(cell_data(c))
    return {"cells": out, "seeds": seeds, "samples": samples}


# ================================================================================================ report
def _cell(data: dict[str, Any], name: str, N: int, key: str) -> dict[str, Any] | None:
    for c in data["cells"]:
        if c["scenario"] == name and c["N"] == N and c["variant"] == key:
            return c
    return None


def _median(x: list[float]) -> float | None:
    x = [float(v) for v in x if v is not None]
    return float(np.median(x)) if x else None


def standalone_time(c: dict[str, Any]) -> float:
    """Preparation time of a cell as if run alone: wall time plus the solves it took from the shared memo."""
    cached = sum(
        float(a.get("time", 0.0)) for it in (c.get("iterates") or []) for a in it.get("attempts", []) if a.get("cached")
    )
    return float(c.get("prepare_time") or 0.0) + cached


def base_time(data: dict[str, Any], c: dict[str, Any]) -> float | None:
    """Time of the base formulation solved once.

    hcc-iter's own first solve (same run, same machine load), else the base variant's preparation.
    """
    its = c.get("iterates") or []
    if its and its[0].get("attempts"):
        return float(its[0]["attempts"][0].get("time", 0.0))
    b = _cell(data, c["scenario"], c["N"], VARIANT_BY_KEY[c["variant"]].base)
    return None if b is None or b.get("status") != "ok" else standalone_time(b)


def extra_time(data: dict[str, Any], c: dict[str, Any]) -> float | None:
    """Stand-alone preparation time of a cell minus the time of its base formulation solved once."""
    v = VARIANT_BY_KEY[c["variant"]]
    if v.key == v.base or not v.iterated:  # plain hcc (markov) executes the same solve as plain hcc
        return 0.0
    b = base_time(data, c)
    return None if b is None else standalone_time(c) - b


def own_horizon(name: str) -> int:
    """The horizon of a built-in stack's task file."""
    return int(resolve_task(name).horizon)


def targets(data: dict[str, Any]) -> list[dict[str, Any]]:
    """The target checks of issue 9, per task.

    * the default variant on every scenario at the stack's own horizon: ratio ≤ 1.1 and the constrained chance
      level ≥ η − ½ (its 95 % interval width);
    * the paper's history-feedback ``hcc`` (reconstruction execution) with the promise correction on the DIPC
      paper scenario: ratio ≤ 1.5.
    """
    out = []
    for c in data["cells"]:
        if c.get("status") != "ok" or "tasks" not in c:
            continue
        if c["variant"] == DEFAULT_VARIANT and c["N"] == own_horizon(c["scenario"]):
            lim = 1.1
        elif c["variant"] == "iter-hcc" and c["scenario"] == "dipc_paper" and c["N"] == own_horizon("dipc_paper"):
            lim = 1.5
        else:
            continue
        plain = _cell(data, c["scenario"], c["N"], PLAIN_HCC)
        for t, r in c["tasks"].items():
            ch, ci = r["chance_constrained"], r["chance_constrained_ci"]
            half = (ci[1] - ci[0]) / 2 if ci else 0.0
            out.append(
                {
                    "scenario": c["scenario"],
                    "N": c["N"],
                    "variant": c["variant"],
                    "task": t,
                    "promise": r["promise"],
                    "promise_ci": r["promise_ci"],
                    "limit": lim,
                    "promise_ok": r["promise"] is not None and r["promise"] <= lim,
                    "chance": ch,
                    "chance_ok": ch is not None and ch >= r["eta"] - half,
                    "eta_minus_half": r["eta"] - half,
                    "plain": None if plain is None or plain.get("status") != "ok" else plain["tasks"][t]["promise"],
                    "diverged": f"{c.get('diverged', 0)}/{c.get('samples', 0)}",
                }
            )
    for c in data["cells"]:  # variants that failed outright at the own horizon count as misses
        if c["variant"] == DEFAULT_VARIANT and c["N"] == own_horizon(c["scenario"]) and c.get("status") != "ok":
            out.append(
                {
                    "scenario": c["scenario"],
                    "N": c["N"],
                    "variant": c["variant"],
                    "task": "(all)",
                    "promise": None,
                    "promise_ci": None,
                    "limit": 1.1,
                    "promise_ok": False,
                    "chance": None,
                    "chance_ok": False,
                    "eta_minus_half": None,
                    "plain": None,
                }
            )
    return out


def _hv_mark(hv: dict[str, Any], ref: float | None) -> str:
    """✓ not worse than plain hcc's, ≈ worse but plain hcc's value inside this interval, ✗ worse."""
    if ref is None or hv.get("frac") is None:
        return ""
    if hv["frac"] <= ref:
        return " ✓"
    ci = hv.get("ci")
    return " ≈" if ci and ci[0] <= ref else " ✗"


def _hv_line(data: dict[str, Any], c: dict[str, Any]) -> str:
    plain = _cell(data, c["scenario"], c["N"], PLAIN_HCC)
    parts = []
    for pair, hv in (c.get("hv") or {}).items():
        ref = None
        if plain is not None and plain.get("status") == "ok":
            ref = plain["hv"].get(pair, {}).get("frac")
        mark = _hv_mark(hv, ref)
        parts.append(f"{pair}: {number(hv['frac'])} {interval(hv['ci'])} (hcc {number(ref)}){mark}")
    return "<br>".join(parts) if parts else "–"


def _mark(ok: bool) -> str:
    return "✓" if ok else "✗"


def targets_rows(data: dict[str, Any]) -> list[list[str]]:
    """The rows of the targets table (:func:`targets`)."""
    rows = []
    for r in targets(data):
        rows.append(
            [
                r["scenario"],
                str(r["N"]),
                VARIANT_BY_KEY[r["variant"]].label,
                r["task"],
                number(r["promise"]),
                interval(r["promise_ci"]),
                number(r["limit"]),
                _mark(r["promise_ok"]),
                number(r["plain"]),
                number(r["chance"], 4),
                number(r["eta_minus_half"], 4),
                _mark(r["chance_ok"]),
                r.get("diverged", MISSING),
            ]
        )
    return rows


def hv_rows(data: dict[str, Any]) -> list[list[str]]:
    """HV_frac of the default variant against plain hcc's and its base's, per scenario and pair."""
    rows = []
    for c in data["cells"]:
        if c["variant"] != DEFAULT_VARIANT or c.get("status") != "ok":
            continue
        plain = _cell(data, c["scenario"], c["N"], PLAIN_HCC)
        basec = _cell(data, c["scenario"], c["N"], VARIANT_BY_KEY[DEFAULT_VARIANT].base)
        for pair, hv in (c.get("hv") or {}).items():
            ph = plain["hv"].get(pair) if plain is not None and plain.get("status") == "ok" else None
            bh = basec["hv"].get(pair) if basec is not None and basec.get("status") == "ok" else None
            ref = None if ph is None else ph["frac"]
            bref = None if bh is None else bh["frac"]
            rows.append(
                [
                    c["scenario"],
                    str(c["N"]),
                    pair,
                    number(hv["frac"]),
                    interval(hv["ci"]),
                    number(ref),
                    interval(None if ph is None else ph["ci"]),
                    _hv_mark(hv, ref).strip(),
                    (number(bref) + _hv_mark(hv, bref)).strip(),
                ]
            )
    return rows


def _solves(c: dict[str, Any]) -> int:
    return sum(len(it.get("attempts", [])) for it in (c.get("iterates") or [])) or len(c.get("solve_times") or [])


def time_rows(data: dict[str, Any]) -> list[list[str]]:
    """Preparation and extra time of the default and the corrected history variant."""
    rows = []
    for c in data["cells"]:
        if c["variant"] not in (DEFAULT_VARIANT, "iter-hcc") or c.get("status") != "ok":
            continue
        v = VARIANT_BY_KEY[c["variant"]]
        rows.append(
            [
                c["scenario"],
                str(c["N"]),
                v.label,
                v.base,
                number(standalone_time(c)),
                number(base_time(data, c)),
                number(extra_time(data, c)),
                str(_solves(c)),
                number(_median(c.get("solve_times") or [])),
            ]
        )
    return rows


def _scenarios(data: dict[str, Any]) -> list[tuple[str, int]]:
    scen: list[tuple[str, int]] = []
    for c in data["cells"]:
        if (c["scenario"], c["N"]) not in scen:
            scen.append((c["scenario"], c["N"]))
    return scen


SCENARIO_HEADER = [
    "variant",
    "task",
    "ratio nonlinear",
    "95 % CI",
    "per seed",
    "pred",
    "linear MC",
    "95 % CI",
    "chance stages",
    "chance (constrained)",
    "95 % CI",
    "chance 1..N",
    "HV",
    "iterations",
    "time (s)",
    "extra (s)",
]


def scenario_rows(data: dict[str, Any], name: str, N: int) -> list[list[str]]:
    """Every variant and task of one scenario and horizon."""
    order = [k.key for k in VARIANTS]
    cs = sorted(
        [c for c in data["cells"] if c["scenario"] == name and c["N"] == N], key=lambda c: order.index(c["variant"])
    )
    rows = []
    for c in cs:
        v = VARIANT_BY_KEY[c["variant"]]
        if c["status"] != "ok" or "tasks" not in c:
            msg = (c.get("message") or "").replace("|", "/")[:160]
            rows.append([v.label, MISSING, f"**{c['status']}**", msg] + [""] * 10 + [number(c.get("prepare_time")), ""])
            continue
        its = c.get("iterations")
        it_s = "1" if its is None or not v.iterated else f"{its} (chose {c.get('chosen')}, {c.get('stop')})"
        stages = "1..N" if c.get("terminal_chance") else "1..N−1"
        first = True
        for t, r in c["tasks"].items():
            div = f" ({c['diverged']} diverged)" if first and c.get("diverged") else ""
            rows.append(
                [
                    (v.label if first else "") + div,
                    t,
                    number(r["promise"]),
                    interval(r["promise_ci"]),
                    " / ".join(number(p) for p in r["promise_seeds"]),
                    number(r["pred_promise"]),
                    number(r["lin_promise"]),
                    interval(r["lin_promise_ci"]),
                    stages if first else "",
                    number(r["chance_constrained"], 4),
                    interval(r["chance_constrained_ci"], 4),
                    number(r["chance_all"]),
                    _hv_line(data, c) if first else "",
                    it_s if first else "",
                    number(standalone_time(c)) if first else "",
                    number(extra_time(data, c)) if first else "",
                ]
            )
            first = False
    return rows


def iteration_rows(data: dict[str, Any]) -> list[list[str]]:
    """Promise-kept ratios on hcc-iter's own bank after each solve, and the solve times."""
    rows = []
    for c in data["cells"]:
        v = VARIANT_BY_KEY[c["variant"]]
        if not v.iterated or not c.get("promise_per_iteration"):
            continue
        rat = " → ".join(
            "(" + ", ".join(number(x) for x in p) + ")" if p else "failed" for p in c["promise_per_iteration"]
        )
        st = ", ".join(
            number(t) + ("*" if cached else "")
            for t, cached in zip(c.get("solve_times") or [], c.get("cached") or [], strict=False)
        )
        rows.append([c["scenario"], str(c["N"]), v.label, rat, st, number(_median(c.get("solve_times") or []))])
    return rows


def variant_rows() -> list[list[str]]:
    """The variants: key, label, controller with settings, note."""
    return [[f"`{v.key}`", v.label, f"`{v.controller}` `{dumps(v.settings, indent=None)}`", v.note] for v in VARIANTS]


def _table(header: list[str], rows: list[list[str]]) -> list[Block]:
    return [Block("table", header, rows)] if rows else [Block("p", "(no cells)")]


def build_report(data: dict[str, Any], notes: str = "", env: dict[str, Any] | None = None) -> list[Block]:
    """The document of ``reports/promise`` (``templates/promise.md`` filled from ``data``).

    Args:
        data: :func:`collect` output with ``command``, ``commit``, ``dirty``, ``wall_time``.
        notes: Hand-written Markdown appended at the end (``notes.md`` of the output directory).
        env: The harness run's provenance (:func:`hccbench.report_sections.environment`), None: left out.
    """
    from hccbench.report_sections import provenance_blocks

    seeds, samples = data.get("seeds", []), int(data.get("samples") or 0)
    fields = {
        "command": data.get("command", PROG),
        "samples": samples,
        "seeds": ", ".join(map(str, seeds)),
        "pooled": samples * len(seeds),
        "iteration_seed": ITERATION_SEED,
        "solver": SOLVER,
        "commit": data.get("commit", "unknown"),
        "machine": data.get("machine", "?"),
        "wall_time": number(data.get("wall_time"), 4),
        "n_boot": 1000,
    }
    per: list[Block] = []
    for name, N in _scenarios(data):
        per.append(Block("h", 3, f"{name}, N = {N}"))
        per.append(Block("table", SCENARIO_HEADER, scenario_rows(data, name, N)))
    banner = data.get("dirty_banner") or ""
    blocks = {
        "dirty": [Block("note", banner.removeprefix("> "))] if banner else [],
        "targets": _table(
            [
                "scenario",
                "N",
                "variant",
                "task",
                "nonlinear ratio",
                "95 % CI",
                "limit",
                "met",
                "plain hcc",
                "chance (constrained)",
                "η − ½CI",
                "met",
                "diverged runs",
            ],
            targets_rows(data),
        ),
        "hierarchy": _table(
            [
                "scenario",
                "N",
                "pair",
                "default",
                "95 % CI",
                "plain hcc",
                "95 % CI",
                "",
                "plain hcc-fast (the default's base)",
            ],
            hv_rows(data),
        ),
        "times": _table(
            [
                "scenario",
                "N",
                "variant",
                "base",
                "prepare (s)",
                "base prepare (s)",
                "extra (s)",
                "solves",
                "median solve (s)",
            ],
            time_rows(data),
        ),
        "per_scenario": per or [Block("p", "(no cells)")],
        "iterations": _table(
            ["scenario", "N", "variant", "ratios per iteration", "solve times (s)", "median solve (s)"],
            iteration_rows(data),
        ),
        "variants": [Block("table", ["key", "label", "controller settings", "note"], variant_rows())],
        "plot": [Block("img", "promise.png", "promise-kept ratio per variant and scenario")],
        "notes": text_blocks(notes) if notes.strip() else [],
        "provenance": provenance_blocks(env) if env else [],
    }
    return from_template(load_template(TEMPLATE), fields, blocks)


def plot(data: dict[str, Any], out: Path) -> Path:
    """Ratio per variant and scenario (one panel per scenario and horizon, one marker per task, 95 % CI)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    scen = []
    for c in data["cells"]:
        if (c["scenario"], c["N"]) not in scen:
            scen.append((c["scenario"], c["N"]))
    order = [v.key for v in VARIANTS]
    ncol = 3
    nrow = max(1, math.ceil(len(scen) / ncol))
    fig, axes = plt.subplots(nrow, ncol, figsize=(6.0 * ncol, 3.6 * nrow), squeeze=False)
    markers = "osD^v"
    for ax, (name, N) in zip(axes.ravel(), scen, strict=False):
        cs = sorted(
            [c for c in data["cells"] if c["scenario"] == name and c["N"] == N and c.get("tasks")],
            key=lambda c: order.index(c["variant"]),
        )
        labels = [c["variant"] for c in cs]
        tasks = list(cs[0]["tasks"]) if cs else []
        for j, t in enumerate(tasks):
            xs, ys, lo, hi = [], [], [], []
            for x, c in enumerate(cs):
                r = c["tasks"][t]
                if r["promise"] is None:
                    continue
                ci = r["promise_ci"] or [r["promise"], r["promise"]]
                xs.append(x + (j - (len(tasks) - 1) / 2) * 0.18)
                ys.append(r["promise"])
                lo.append(max(r["promise"] - ci[0], 0.0))
                hi.append(max(ci[1] - r["promise"], 0.0))
            ax.errorbar(xs, ys, yerr=[lo, hi], fmt=markers[j % len(markers)], ms=4, capsize=2, label=t)
        ax.axhline(1.0, color="k", lw=0.8)
        ax.axhline(1.1, color="g", lw=0.8, ls="--")
        ax.axhline(1.5, color="r", lw=0.6, ls=":")
        ax.set_yscale("log")
        ax.set_xticks(range(len(labels)))
        ax.set_xticklabels(labels, rotation=60, ha="right", fontsize=7)
        ax.set_title(f"{name}, N = {N}", fontsize=9)
        ax.set_ylabel("λ_max(Σ̂_N, Σ^d)", fontsize=8)
        ax.legend(fontsize=7)
    for ax in axes.ravel()[len(scen) :]:
        ax.set_visible(False)
    fig.tight_layout()
    path = out / "promise.png"
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def _wall_time(runs: Sequence[dict[str, Any]]) -> float:
    """Seconds of every harness invocation that wrote the store (the campaign, resumed or not)."""
    return float(sum(max(0.0, float(r.get("finished_at") or 0.0) - float(r.get("started_at") or 0.0)) for r in runs))


def _harness_args(a: argparse.Namespace) -> argparse.Namespace:
    """The ``hccbench run`` arguments of the wrapper (the suite object itself is passed beside them)."""
    from hccbench.cli import build_parser

    argv = ["run", "--suite", "promise", "--out", a.store, "--no-report", "--no-record", "--allow-failures"]
    if a.jobs is not None:
        argv += ["--jobs", str(a.jobs)]
    if a.time_limit is not None:
        argv += ["--time-limit", str(a.time_limit)]
    if a.rerun:
        argv.append("--rerun")
    if a.quiet:
        argv.append("--quiet")
    return build_parser().parse_args(argv)


def _csv_ints(text: str, what: str) -> list[int]:
    try:
        return [int(s) for s in text.split(",") if s.strip()]
    except ValueError:
        raise UsageError(f"{what} must be comma-separated integers, got {text!r}") from None


def write_outputs(data: dict[str, Any], out: Path, env: dict[str, Any] | None) -> Path:
    """Write ``promise.json``, ``README.md`` (from :func:`build_report`) and ``promise.png`` into ``out``."""
    out.mkdir(parents=True, exist_ok=True)
    notes_path = out / "notes.md"
    notes = notes_path.read_text(encoding="utf-8") if notes_path.exists() else ""
    (out / "promise.json").write_text(dumps(data) + "\n", encoding="utf-8")
    readme = out / "README.md"
    readme.write_text(render_markdown(build_report(data, notes, env)), encoding="utf-8")
    plot(data, out)
    return readme


def main(argv: list[str] | None = None) -> int:
    """Command line: run the suite through the harness (resumable) and render the report from the store."""
    p = argparse.ArgumentParser(prog=PROG, description=(__doc__ or "").splitlines()[0])
    p.add_argument("--samples", type=int, default=DEFAULT_SAMPLES, help="Monte-Carlo runs per seed (default 1000)")
    p.add_argument("--seeds", default=",".join(map(str, DEFAULT_SEEDS)), help="evaluation seeds (default 0,1)")
    p.add_argument("--out", default=DEFAULT_OUT, help=f"report directory (default {DEFAULT_OUT})")
    p.add_argument("--store", default=DEFAULT_STORE, help=f"results store of the harness (default {DEFAULT_STORE})")
    p.add_argument("--scenarios", default=",".join(SCENARIOS), help="comma-separated scenarios")
    p.add_argument("--variants", default=",".join(VARIANT_BY_KEY), help="comma-separated variant keys")
    p.add_argument("--jobs", type=int, default=None, help="harness worker processes (default: all cores)")
    p.add_argument("--time-limit", type=float, default=None, help="seconds per harness job")
    p.add_argument("--rerun", action="store_true", help="redo the cells already in the store")
    p.add_argument("--render-only", action="store_true", help="only render the report from the store")
    p.add_argument("--allow-dirty", action="store_true", help="write the report from a modified work tree")
    p.add_argument("--quiet", action="store_true", help="no progress output")
    a = p.parse_args(argv)
    from hccbench import harness
    from hccbench.store import Store

    try:
        state = git_state()
        require_clean(state, a.allow_dirty, PROG)
        suite = promise_suite(
            [s for s in a.scenarios.split(",") if s],
            [v for v in a.variants.split(",") if v],
            _csv_ints(a.seeds, "--seeds"),
            a.samples,
        )
        t0 = time.perf_counter()
        if not a.render_only:
            code = harness.run_command(_harness_args(a), suite)
            if code not in (0, 3):
                return code
        store = Store.open_readonly(Path(a.store))
        if store is None:
            raise UsageError(f"no results store at '{a.store}' (run without --render-only first)")
        try:
            cells, runs = store.cells(), store.runs()
        finally:
            store.close()
    except UsageError as exc:
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    data = collect(cells, suite)
    command = PROG + " " + " ".join(argv if argv is not None else sys.argv[1:])
    env = (runs[-1].get("environment") or None) if runs else None
    data.update(
        command=command.strip(),
        commit=state.label,
        dirty=state.dirty,
        dirty_banner=dirty_banner(state),
        machine=(env or {}).get("cpu") or "?",
        wall_time=_wall_time(runs),
    )
    readme = write_outputs(data, Path(a.out), env)
    if not a.quiet:
        print(f"{PROG}: {len(data['cells'])} cells -> {readme} ({time.perf_counter() - t0:.0f} s)", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
