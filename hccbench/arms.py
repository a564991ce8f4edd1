"""HCC against OSC and HQP on the real manipulators (issue 12): the ``arms`` suite and its targets report.

The ``arms`` suite (entry point in group ``hccbench.suites``) runs every built-in arm and humanoid stack
(:data:`ARM_STACKS`) on the nominal plant and with :data:`MISMATCH` = 10 % link mass and inertia mismatch
(:func:`hccbench.mismatch.mismatched_stack`, the controllers keep the nominal model), each at its own horizon,
with ``osc``, ``hqp`` and the default HCC (:data:`hccbench.suites.DEFAULT_HCC`), :data:`SAMPLES` runs and seeds
:data:`SEEDS` (common random numbers within a comparison). The report regenerates ``reports/arms/README.md``::

    hccbench run --suite arms --out runs/arms
    python -m hccbench.arms runs/arms --out reports/arms

Every number comes from the store's pooled metrics (:func:`hccbench.metrics.pooled_metrics` through
:func:`hccbench.cellgroups.groups`: the seeds' runs pooled, 95 % intervals by the metrics' own methods). The
targets (:func:`targets`, one row per stack and target, each with the measured value, its interval, met or
missed and by how much):

* nominal plant: level-1 terminal variance at most 0.5x OSC's on every axis, with the upper end of the 95 %
  interval below 0.6x (``<t>.var_ratio_<a>``, paired bootstrap); promise-kept ratio ``λ_max(Σ̂_{i,N}, Σ^d_i)`` at
  most 1.1 on every level, interval upper end at most 1.2 (``<t>.promise``); no diverged run; every chance level
  ``min_τ P̂`` at least ``η_i`` minus half its Clopper-Pearson interval's width; the hierarchy-violation
  fraction ``hv_frac.<k>><i>`` no larger than OSC's point estimate on any pair (point estimates; the worst
  difference is shown with the HCC's interval); where the stack sets joint limits, ``min_{τ,j} P̂(q in limits)``
  at least ``η_q`` minus half its interval's width;
* mismatched plant: promise at most 1.3 on every level, level-1 variance at most 0.7x OSC's on every axis;
* speed: the default HCC's preparation of the humanoid stack at most 2 s. The number here is the store's
  ``prepare_time`` of that cell (one run on a shared machine, for orientation); the target is judged by the
  pytest-benchmark case in ``tests/benchmarks`` (``reports/benchmarks``).
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Sequence
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Any

from hccbench.cellgroups import Group, groups
from hccbench.errors import UsageError
from hccbench.provenance import dirty_banner, git_state, require_clean
from hccbench.store import Store
from hccbench.suites import (
    DEFAULT_BASELINES,
    DEFAULT_HCC,
    DEFAULT_HCC_NAME,
    DEFAULT_HCC_SETTINGS,
    Suite,
    SuiteEntry,
    mismatched_stack,
)

ARM_STACKS = ("panda_reach", "ur5_reach", "z1_reach", "so101_reach", "talos_upper_reach")
HUMANOID = "talos_upper_reach"  # >= 14 DoF, 4 levels, N = 30: the speed target's stack
MISMATCH = 0.10  # fraction of every link's mass and rotational inertia
SAMPLES = 1000
SEEDS = (0, 1)
COMMAND = "hccbench run --suite arms --out runs/arms && python -m hccbench.arms runs/arms --out reports/arms"

# targets (issue 12)
VAR_MAX, VAR_CI_MAX = 0.5, 0.6  # level-1 variance / OSC's, per axis: point, upper interval end (nominal)
PROMISE_MAX, PROMISE_CI_MAX = 1.1, 1.2  # promise-kept ratio, every level (nominal)
MM_PROMISE_MAX, MM_VAR_MAX = 1.3, 0.7  # the same on the mismatched plant (points)
PREPARE_MAX = 2.0  # s, default HCC on the humanoid stack


def arms_suite() -> Suite:
    """The ``arms`` suite: every arm/humanoid stack nominal and at 10 % mismatch; osc, hqp, the default HCC."""
    ctrls = (*DEFAULT_BASELINES, DEFAULT_HCC)
    entries: list[SuiteEntry] = []
    for t in ARM_STACKS:
        entries.append(SuiteEntry(t, ctrls, samples=SAMPLES, seeds=SEEDS, optional=True))
        mm = partial(mismatched_stack, fraction=MISMATCH)
        entries.append(SuiteEntry(t, ctrls, samples=SAMPLES, seeds=SEEDS, optional=True, transform=mm))
    return Suite(
        "arms",
        f"issue 12 targets: {len(ARM_STACKS)} arm/humanoid stacks, nominal and {100 * MISMATCH:g} % mass/inertia "
        f"mismatch: osc, hqp, {DEFAULT_HCC_NAME}; {SAMPLES} runs, seeds {','.join(map(str, SEEDS))}",
        tuple(entries),
        ctrls,
    )


# ================================================================================================ targets
@dataclass(frozen=True)
class TargetRow:
    """One target on one stack.

    Attributes:
        stack: Stack name (``<task>`` or ``<task>-mm10``).
        plant: ``nominal`` or ``mismatch 10 %``.
        target: What is asked, in words.
        measured: The measured value, formatted with its interval.
        met: Whether the target is met (None: not measurable, e.g. a failed cell).
        by: How far from the target (``+``: missed by, ``−``: met with margin), formatted.
        note: The worst axis, level or pair.
    """

    stack: str
    plant: str
    target: str
    measured: str
    met: bool | None
    by: str
    note: str = ""


def _fmt(x: float | None, nd: int = 3) -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "—"
    return f"{x:.{nd}g}"


def _ci(ci: Sequence[float | None] | None, nd: int = 3) -> str:
    if not ci or ci[0] is None or ci[1] is None:
        return ""
    return f" [{_fmt(ci[0], nd)}, {_fmt(ci[1], nd)}]"


def default_label(g: Group) -> str | None:
    """The label of the default HCC's cells in a group (controller and settings of :data:`DEFAULT_HCC`)."""
    for lab, cells in g.by_label.items():
        c = cells[0]
        if c["controller"] == DEFAULT_HCC_NAME and dict(c.get("settings") or {}) == DEFAULT_HCC_SETTINGS:
            return lab
    return None


def _variance_row(g: Group, pm: dict[str, Any], plant: str, vmax: float, ci_max: float | None) -> TargetRow:
    t1 = g.tasks[0]
    ax = [(a, pm.get(f"{t1.name}.var_ratio_{a}"), pm.get(f"{t1.name}.var_ratio_{a}.ci")) for a in t1.axes]
    ax = [(a, v / 100.0, [c / 100.0 for c in ci] if ci else None) for a, v, ci in ax if v is not None]
    what = f"level-1 variance ≤ {vmax:g}x OSC's on every axis" + (
        f" (CI upper < {ci_max:g}x)" if ci_max is not None else ""
    )
    if not ax:
        return TargetRow(g.key[1], plant, what, "—", None, "—")
    a, v, ci = max(ax, key=lambda r: r[1])
    hi = max((c[1] for _, _, c in ax if c), default=None)
    met = v <= vmax and (ci_max is None or (hi is not None and hi < ci_max))
    by = v - vmax if ci_max is None or v > vmax else max(v - vmax, (hi or 0.0) - ci_max)
    note = f"worst axis {t1.name}.{a}" + (f"; largest CI upper end {_fmt(hi)}" if ci_max is not None else "")
    return TargetRow(g.key[1], plant, what, f"{_fmt(v)}{_ci(ci)}", met, f"{by:+.3f}", note)


def _promise_row(g: Group, pm: dict[str, Any], plant: str, pmax: float, ci_max: float | None) -> TargetRow:
    vals = [(t.name, pm.get(f"{t.name}.promise"), pm.get(f"{t.name}.promise.ci")) for t in g.tasks]
    vals = [(n, v, ci) for n, v, ci in vals if v is not None]
    what = f"promise ≤ {pmax:g} on every level" + (f" (CI upper ≤ {ci_max:g})" if ci_max is not None else "")
    if not vals:
        return TargetRow(g.key[1], plant, what, "—", None, "—")
    n, v, ci = max(vals, key=lambda r: r[1])
    hi_n, _, hi_ci = max(vals, key=lambda r: (r[2] or [0, -math.inf])[1])
    hi = (hi_ci or [None, None])[1]
    met = v <= pmax and (ci_max is None or (hi is not None and hi <= ci_max))
    by = v - pmax if ci_max is None or v > pmax else max(v - pmax, (hi or 0.0) - ci_max)
    note = f"worst level {n}" + (f"; largest CI upper end {_fmt(hi)} ({hi_n})" if ci_max is not None else "")
    return TargetRow(g.key[1], plant, what, f"{_fmt(v)}{_ci(ci)}", met, f"{by:+.3f}", note)


def _chance_row(g: Group, pm: dict[str, Any], plant: str) -> TargetRow:
    worst: tuple[float, str, float, Any] | None = None
    for t in g.tasks:
        v, ci = pm.get(f"{t.name}.chance_min"), pm.get(f"{t.name}.chance_min.ci")
        if v is None:
            continue
        half = (ci[1] - ci[0]) / 2 if ci and ci[0] is not None else 0.0
        margin = v - (t.eta - half)
        if worst is None or margin < worst[0]:
            worst = (margin, t.name, v, ci)
    what = "chance level ≥ η − half the CI width, every level"
    if worst is None:
        return TargetRow(g.key[1], plant, what, "—", None, "—")
    margin, name, v, ci = worst
    eta = next(t.eta for t in g.tasks if t.name == name)
    return TargetRow(g.key[1], plant, what, f"{_fmt(v, 4)}{_ci(ci, 4)}", margin >= 0, f"{-margin:+.4f}",
                     f"worst level {name} (η = {eta:g})")  # fmt: skip


def _hv_row(g: Group, pm: dict[str, Any], osc: dict[str, Any] | None, plant: str) -> TargetRow:
    what = "hierarchy-violation fraction ≤ OSC's on every pair"
    if osc is None:
        return TargetRow(g.key[1], plant, what, "—", None, "—", "no OSC cell")
    pairs = [k for k, v in pm.items() if k.startswith("hv_frac.") and k.count(".") == 1 and v is not None]
    diffs = [(pm[k] - osc[k], k) for k in pairs if osc.get(k) is not None]
    if not diffs:
        return TargetRow(g.key[1], plant, what, "—", None, "—")
    d, k = max(diffs)
    pair = k.removeprefix("hv_frac.")
    measured = f"{_fmt(pm[k])}{_ci(pm.get(k + '.ci'))} vs OSC {_fmt(osc[k])}"
    return TargetRow(g.key[1], plant, what, measured, d <= 0, f"{d:+.3f}", f"worst pair {pair}")


def _qlim_row(g: Group, pm: dict[str, Any], others: dict[str, dict[str, Any]], plant: str) -> TargetRow | None:
    if "qlim.eta" not in pm:
        return None
    eta, v, ci = pm["qlim.eta"], pm.get("qlim.within_min"), pm.get("qlim.within_min.ci")
    what = "joint limits: min over stages and joints P̂(q in limits) ≥ η_q − half the CI width"
    if v is None:
        return TargetRow(g.key[1], plant, what, "—", None, "—")
    half = (ci[1] - ci[0]) / 2 if ci and ci[0] is not None else 0.0
    margin = v - (eta - half)
    rest = "; ".join(f"{lab.split('[')[0]} {_fmt(o.get('qlim.within_min'), 4)}" for lab, o in others.items())
    where = f"joint {pm.get('qlim.within_min_joint')}, stage {pm.get('qlim.within_min_stage')}"
    return TargetRow(g.key[1], plant, what, f"{_fmt(v, 4)}{_ci(ci, 4)}", margin >= 0, f"{-margin:+.4f}",
                     f"η_q = {eta:g}, at {where}; {rest}")  # fmt: skip


def _plant(g: Group) -> str:
    return f"mismatch {100 * MISMATCH:g} %" if g.key[1].endswith(f"-mm{100 * MISMATCH:g}") else "nominal"


def targets(gs: Sequence[Group]) -> list[TargetRow]:
    """Every target on every stack of the store (see the module docstring for the rules)."""
    rows: list[TargetRow] = []
    for g in gs:
        plant = _plant(g)
        lab = default_label(g)
        if lab is None:
            continue
        pm = g.pooled.get(lab)
        if pm is None:
            statuses = "/".join(sorted({c["status"] for c in g.by_label[lab]}))
            rows.append(TargetRow(g.key[1], plant, "default HCC prepared", f"failed: {statuses}", False, "—"))
            continue
        osc = g.pooled.get("osc")
        if plant == "nominal":
            rows.append(_variance_row(g, pm, plant, VAR_MAX, VAR_CI_MAX))
            rows.append(_promise_row(g, pm, plant, PROMISE_MAX, PROMISE_CI_MAX))
            div, S = pm.get("diverged"), pm.get("samples")
            rows.append(TargetRow(g.key[1], plant, "no diverged run", f"{div} of {S}", div == 0, f"{div:+d}"))
            rows.append(_chance_row(g, pm, plant))
            rows.append(_hv_row(g, pm, osc, plant))
            others = {k: v for k, v in g.pooled.items() if k in ("osc", "hqp")}
            q = _qlim_row(g, pm, others, plant)
            if q is not None:
                rows.append(q)
        else:
            rows.append(_promise_row(g, pm, plant, MM_PROMISE_MAX, None))
            rows.append(_variance_row(g, pm, plant, MM_VAR_MAX, None))
        if g.key[1] == HUMANOID:
            t = max(float(c["prepare_time"] or 0.0) for c in g.ok(lab))
            what = f"prepare ≤ {PREPARE_MAX:g} s (judged by the benchmark)"
            measured = f"{t:.1f} s (store, one run)"
            rows.append(TargetRow(g.key[1], plant, what, measured, t <= PREPARE_MAX, f"{t - PREPARE_MAX:+.1f} s"))
    return rows


def comparison_rows(gs: Sequence[Group]) -> list[list[str]]:
    """Per stack and controller: level-1 trace ratio to OSC (%), the largest promise ratio, joint limits."""
    out = []
    for g in gs:
        for lab in g.labels:
            pm = g.pooled.get(lab)
            if lab == "osc w/o" or pm is None:
                continue
            t1 = g.tasks[0].name
            tr = _fmt(pm.get(f"{t1}.var_ratio_trace")) + _ci(pm.get(f"{t1}.var_ratio_trace.ci"))
            pr = _fmt(pm.get("promise_max")) + _ci(pm.get("promise_max.ci")) + f" ({pm.get('promise_max_task')})"
            ql = _fmt(pm.get("qlim.within_min"), 4) if "qlim.eta" in pm else "—"
            out.append([g.key[1], lab, tr, pr, ql, str(pm.get("diverged"))])
    return out


def _table(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join(":---" for _ in header) + "|"]
    lines += ["| " + " | ".join(c.replace("|", "\\|") for c in r) + " |" for r in rows]
    return "\n".join(lines)


def render(store_dir: Path, allow_dirty: bool = False) -> str:
    """The README of ``reports/arms`` from a store written by ``hccbench run --suite arms``."""
    state = git_state()
    require_clean(state, allow_dirty, "python -m hccbench.arms")
    with Store(store_dir, create=False, readonly=True) as store:
        cells = store.cells()
        gs = groups(store, cells)
    if not cells:
        raise UsageError(f"store {store_dir}: no cells (run `hccbench run --suite arms --out {store_dir}` first)")
    rows = targets(gs)
    samples = sorted({int(c["samples"] or 0) for c in cells})
    seeds = sorted({int(c["seed"]) for c in cells})
    versions = sorted({str(c.get("hccbench_version") or "") for c in cells})
    met = sum(r.met is True for r in rows)
    controllers = sorted({str(c["controller"]) for c in cells})
    stacks = sorted({str(c["task"]) for c in cells})
    want = sorted({*ARM_STACKS, *(f"{t}-mm{100 * MISMATCH:g}" for t in ARM_STACKS)})
    gaps = []
    if samples != [SAMPLES] or seeds != list(SEEDS):
        gaps.append(f"{', '.join(map(str, samples))} runs x seeds {', '.join(map(str, seeds))} instead of "
                    f"{SAMPLES} x {', '.join(map(str, SEEDS))}")  # fmt: skip
    if missing := sorted({"osc", "hqp", DEFAULT_HCC_NAME} - set(controllers)):
        gaps.append(f"without {', '.join(missing)}")
    if absent := [t for t in want if t not in stacks]:
        gaps.append(f"without {', '.join(absent)}")
    deviation = (
        f"> **This store is not the full suite** ({'; '.join(gaps)}): intervals are wider than the targets assume; "
        f"regenerate with `{COMMAND}`."
        if gaps
        else ""
    )
    parts = [
        "# HCC against OSC and HQP on the real manipulators (issue 12)",
        "",
        dirty_banner(state),
        "",
        deviation,
        "",
        f"Regenerate with `{COMMAND}` (the module `hccbench/arms.py` states the suite and every target's rule). "
        f"Report commit `{state.label}`; store cells by hccbench {', '.join(versions)}; "
        f"{', '.join(map(str, samples))} runs per seed, seeds {', '.join(map(str, seeds))} (pooled); default HCC "
        f"`{DEFAULT_HCC_NAME}` with {DEFAULT_HCC_SETTINGS} (`hccbench.suites.DEFAULT_HCC`).",
        "",
        f"**Targets met: {met} of {len(rows)}.** Intervals are 95 % (paired bootstrap for variance ratios, "
        "percentile bootstrap for promise ratios, Clopper-Pearson for fractions). `by`: measured minus target "
        "(positive: missed by that much; for two-part targets the larger excess of the point and the interval end).",
        "",
        "## Targets",
        "",
        _table(
            ["stack", "plant", "target", "measured (95 % CI)", "met", "by", "note"],
            [
                [
                    r.stack,
                    r.plant,
                    r.target,
                    r.measured,
                    {True: "met", False: "**missed**", None: "—"}[r.met],
                    r.by,
                    r.note,
                ]
                for r in rows
            ],  # fmt: skip
        ),
        "",
        "## Every controller",
        "",
        "Level-1 trace ratio = 100 · tr Σ̂_N / tr Σ̂_N(OSC) (%, same noise); promise = max over levels of "
        "λ_max(Σ̂_{i,N}, Σ^d_i) (OSC and HQP promise nothing; the number says how far they are from the bounds); "
        "joint limits = min over stages and joints of P̂(q in limits), where the stack sets them.",
        "",
        _table(
            ["stack", "controller", "level-1 trace ratio (%)", "promise (worst level)", "joint limits", "diverged"],
            comparison_rows(gs),
        ),  # fmt: skip
        "",
    ]
    return "\n".join(p for p in parts if p is not None)


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m hccbench.arms STORE_DIR --out reports/arms [--allow-dirty]``."""
    ap = argparse.ArgumentParser(prog="python -m hccbench.arms", description=__doc__.splitlines()[0])
    ap.add_argument("store", help="directory of the results store of `hccbench run --suite arms`")
    ap.add_argument("--out", default="reports/arms", help="output directory (README.md)")
    ap.add_argument("--allow-dirty", action="store_true", help="write from a modified work tree (marked +dirty)")
    a = ap.parse_args(argv)
    try:
        text = render(Path(a.store), a.allow_dirty)
    except UsageError as exc:
        print(f"python -m hccbench.arms: {exc}")
        return 2
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "README.md").write_text(text, encoding="utf-8")
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
