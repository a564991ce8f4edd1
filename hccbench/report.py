"""The sweep report: ``DIR/report.md`` and ``DIR/report.html`` with PNG plots, from ``DIR/results.sqlite``.

The document is the template ``hccbench/templates/sweep.md`` filled with blocks built here (the template
holds the prose). Order: the headline (one block of rows per stack, the controllers side by side on the
numbers a reader wants first: level-1 terminal variance against OSC, promise kept, hierarchy violation,
chance level against η, diverged runs, preparation time), one sentence per stack saying who is ahead and
whether HCC kept its promise, then per stack every metric grouped by task with units and the plots, the
per-level SDP diagnostics, the back-end comparison (shifted geometric mean and performance profile,
:mod:`hccbench.backend_stats`), failures, recordings, settings, provenance and a compact list of every cell.

Every statistic pools the runs of all seeds (:func:`hccbench.cellgroups.pooled_group`); numbers use the one
format of :mod:`hccbench.fmt`. :func:`headline` returns the headline's numbers as data (the tests recompute
them from the store).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import string
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from hccbench.backend_stats import SHIFT_S, problem_times, sdp_problems, shifted_geometric_mean
from hccbench.cellgroups import RATIO_REFERENCE, Group, group_name, group_title, groups
from hccbench.document import Block, from_template, load_template, render_html, render_markdown
from hccbench.errors import UsageError
from hccbench.fmt import MISSING, fraction, num, squared, with_ci
from hccbench.report_plots import write_plots
from hccbench.report_sections import diagnostics_blocks, environment, provenance_blocks, receding_blocks
from hccbench.store import Store
from hccbench.style import REFERENCE_LABEL, legend_note, short_labels

__all__ = ["build_report", "environment", "headline", "report_command", "write_report"]

TEMPLATE = "sweep"
FORMATS = ("md", "html")
HEADLINE_ID = "headline"
HEADLINE_HEADER = [
    "stack",
    "controller",
    "level-1 variance vs OSC",
    "promise (λ_max ≤ 1)",
    "hierarchy violation",
    "chance min vs η",
    "diverged runs",
    "prepare (s)",
]
VERDICT = string.Template("**${stack}**: ${best}${promises}.")
BEST = string.Template("${who} has the lowest level-1 variance, ${ratio} of OSC's${unclear}")
UNCLEAR = " (its interval reaches 100 %: not clearly below OSC)"
NOBODY = string.Template("no controller has a lower level-1 variance than OSC (closest: ${who}, ${ratio})")
PROMISE = string.Template("${who}'s promise ${word} (λ_max ${value})")
# Row order inside a task group of the full table (regular expressions on the key after "<task>.").
TASK_KEY_ORDER: tuple[str, ...] = (
    r"^mean_",
    r"^var_(?!ratio)",
    r"^var_ratio_(?!trace)",
    r"^var_ratio_trace$",
    r"^l2_goal$",
    r"^l2_target$",
    r"^e_mean$",
    r"^chance_min$",
    r"^chance_ok$",
    r"^cov_eig_max$",
    r"^cov_ok$",
    r"^promise$",
    r"^promise_pred$",
    r"^pred_promise$",
    r"^pred_mean_",
    r"^pred_var_",
)
RUN_KEYS: tuple[str, ...] = (
    "samples",
    "used",
    "diverged",
    "diverged_frac",
    "clip_events",
    "clip_runs",
    "clip_mean",
    "clip_max",
    "qp_failures",
    "qlim.within_min",
    "qlim.within_min_joint",
    "qlim.within_min_stage",
    "qlim.ok",
)
HIDDEN_SUFFIXES = (".ci", ".ci_method", ".chance_eps", ".chance_eta", ".chance_min_stage")


# ============================================================================================ headline
@dataclass(frozen=True)
class HeadlineRow:
    """The headline numbers of one controller on one stack (None where undefined).

    Attributes:
        group: Stack group key.
        label: Full cell label.
        status: ``ok`` or the failure status of its cells.
        level1_ratio: ``100 · tr Σ̂_N / tr Σ̂_N(osc)`` of the first task (%), with ``level1_ci``.
        level1_trace: ``tr Σ̂_N`` of the first task (unit²).
        promise: ``max_i λ_max(Σ̂_{i,N}, Σ^d_i)`` with ``promise_ci``; ``promises``: whether the controller
            predicts its covariances (HCC variants) and so promises the bound.
        hv: The worst pair's hierarchy-violation fraction with ``hv_ci`` and ``hv_pair``.
        chance: The worst task's lowest chance satisfaction with ``chance_ci``, ``chance_eta``, ``chance_task``.
        diverged: Diverged runs of ``samples``.
        prepare: Preparation time (s): the largest over the seeds (they share one preparation).
    """

    group: tuple[str, str, int, int, str]
    label: str
    status: str
    level1_ratio: float | None = None
    level1_ci: list[float | None] | None = None
    level1_trace: float | None = None
    promise: float | None = None
    promise_ci: list[float | None] | None = None
    promises: bool = False
    hv: float | None = None
    hv_ci: list[float | None] | None = None
    hv_pair: str = ""
    chance: float | None = None
    chance_ci: list[float | None] | None = None
    chance_eta: float | None = None
    chance_task: str = ""
    diverged: int | None = None
    samples: int | None = None
    prepare: float | None = None

    @property
    def promise_word(self) -> str:
        """``kept`` (λ ≤ 1), ``broken`` (interval above 1), ``unclear``; ``met``/``exceeded`` without a promise."""
        if self.promise is None:
            return MISSING
        lo = None if not self.promise_ci else self.promise_ci[0]
        if self.promise <= 1.0:
            return "kept" if self.promises else "met"
        if lo is not None and lo > 1.0:
            return "broken" if self.promises else "exceeded"
        return "unclear"


def _headline_row(g: Group, lab: str) -> HeadlineRow:
    ok = g.ok(lab)
    if not ok:
        statuses = sorted({c["status"] for c in g.by_label[lab]})
        return HeadlineRow(g.key, lab, "/".join(statuses))
    pm = g.pooled[lab]
    t1 = g.tasks[0]
    trace = sum(pm.get(f"{t1.name}.var_{a}") or math.nan for a in t1.axes)
    pairs = [(k, v) for k, v in pm.items() if k.startswith("hv_frac.") and not k.endswith(HIDDEN_SUFFIXES)]
    pairs = [(k, v) for k, v in pairs if v is not None]
    worst_hv = max(pairs, key=lambda kv: kv[1], default=(None, None))
    chance = [(t, pm.get(f"{t.name}.chance_min")) for t in g.tasks]
    chance = [(t, v) for t, v in chance if v is not None]
    worst_ch = min(chance, key=lambda tv: tv[1] - tv[0].eta, default=(None, None))
    return HeadlineRow(
        g.key,
        lab,
        "ok",
        level1_ratio=pm.get(f"{t1.name}.var_ratio_trace"),
        level1_ci=pm.get(f"{t1.name}.var_ratio_trace.ci"),
        level1_trace=None if math.isnan(trace) else trace,
        promise=pm.get("promise_max"),
        promise_ci=pm.get("promise_max.ci"),
        promises=any(k.endswith(".pred_promise") for k in pm),
        hv=worst_hv[1],
        hv_ci=pm.get(f"{worst_hv[0]}.ci") if worst_hv[0] else None,
        hv_pair=worst_hv[0].removeprefix("hv_frac.") if worst_hv[0] else "",
        chance=worst_ch[1],
        chance_ci=pm.get(f"{worst_ch[0].name}.chance_min.ci") if worst_ch[0] else None,
        chance_eta=worst_ch[0].eta if worst_ch[0] else None,
        chance_task=worst_ch[0].name if worst_ch[0] else "",
        diverged=pm.get("diverged"),
        samples=pm.get("samples"),
        prepare=max(float(c["prepare_time"] or 0.0) for c in ok),
    )


def headline(gs: Sequence[Group]) -> list[HeadlineRow]:
    """The headline numbers of every controller (the noise-free reference excepted) on every stack."""
    return [_headline_row(g, lab) for g in gs for lab in g.labels if lab != REFERENCE_LABEL]


def _headline_cells(r: HeadlineRow, g: Group, short: str, best: bool) -> list[str]:
    if r.status != "ok":
        return [short, f"failed: {r.status}", *([MISSING] * 5)]
    unit = squared(g.units.get(g.tasks[0].name, ""))
    if r.label == RATIO_REFERENCE:
        level1 = f"tr Σ̂_N = {num(r.level1_trace, unit)}"
    else:
        level1 = with_ci(r.level1_ratio, r.level1_ci, "%")
        level1 = f"**{level1}**" if best else level1
    promise = f"{r.promise_word}: {with_ci(r.promise, r.promise_ci)}" if r.promise is not None else MISSING
    hv = with_ci(r.hv, r.hv_ci) + (f" ({r.hv_pair})" if r.hv is not None and len(g.tasks) > 2 else "")
    chance = MISSING
    if r.chance is not None:
        rel = "≥" if r.chance >= (r.chance_eta or 0.0) else "<"
        chance = f"{with_ci(r.chance, r.chance_ci)} {rel} η {num(r.chance_eta)}"
        chance += f" ({r.chance_task})" if len(g.tasks) > 1 else ""
    div = fraction(r.diverged, r.samples) if r.diverged is not None and r.samples else MISSING
    return [short, level1, promise, hv, chance, div, num(r.prepare)]


def _best(rows: list[HeadlineRow]) -> HeadlineRow | None:
    cand = [r for r in rows if r.label != RATIO_REFERENCE and r.level1_ratio is not None]
    return min(cand, key=lambda r: r.level1_ratio or math.inf, default=None)


def headline_blocks(gs: Sequence[Group], rows: list[HeadlineRow]) -> tuple[list[Block], list[Block], str]:
    """The headline table, one verdict sentence per stack, and the legend note of shortened labels."""
    table: list[list[str]] = []
    verdicts: list[str] = []
    labels: list[str] = []
    for g in gs:
        mine = [r for r in rows if r.group == g.key]
        shorts = short_labels(g.labels)
        labels += g.labels
        best = _best(mine)
        for i, r in enumerate(mine):
            name = group_name(g.key) if i == 0 else ""
            table.append([name, *_headline_cells(r, g, shorts[r.label], r is best and (r.level1_ratio or 0) < 100)])
        verdicts.append(_verdict(g, mine, best, shorts))
    if not table:
        return [Block("p", "No cell of this store succeeded: nothing to compare (see Failures).")], [], ""
    return [Block("table", HEADLINE_HEADER, table, id=HEADLINE_ID)], [Block("ul", verdicts)], legend_note(labels)


def _verdict(g: Group, rows: list[HeadlineRow], best: HeadlineRow | None, shorts: dict[str, str]) -> str:
    if best is None:
        lead = "no level-1 variance to compare"
    else:
        hi = (best.level1_ci or [None, None])[1]
        fields = {
            "who": shorts[best.label],
            "ratio": with_ci(best.level1_ratio, best.level1_ci, "%"),
            "unclear": UNCLEAR if hi is not None and hi >= 100.0 else "",
        }
        lead = (BEST if (best.level1_ratio or 0.0) < 100.0 else NOBODY).substitute(fields)
    promised = [r for r in rows if r.promises and r.promise is not None]
    promises = "".join(
        "; " + PROMISE.substitute(who=shorts[r.label], word=r.promise_word, value=with_ci(r.promise, r.promise_ci))
        for r in promised
    )
    return VERDICT.substitute(stack=group_name(g.key), best=lead, promises=promises)


# ============================================================================================ full tables
def metric_unit(key: str, g: Group) -> str:
    """Unit of a metric key on a stack (``""`` for dimensionless ones)."""
    if key in ("prepare_time", "sim_time"):
        return "s"
    task, _, rest = key.partition(".")
    if task not in g.units or not rest:
        return ""
    axes = dict(zip(next(t.axes for t in g.tasks if t.name == task), g.axis_units.get(task, [])))
    m = re.match(r"^(pred_)?(mean|var)_(\w+)$", rest)
    if m and m.group(3) in axes:
        return axes[m.group(3)] if m.group(2) == "mean" else squared(axes[m.group(3)])
    if rest.startswith("var_ratio_"):
        return "%"
    if rest in ("l2_goal", "l2_target"):
        return g.units[task]
    if rest == "cov_eig_max":
        return squared(g.units[task])
    return ""


def _task_rank(rest: str) -> tuple[int, str]:
    for i, pat in enumerate(TASK_KEY_ORDER):
        if re.search(pat, rest):
            return i, rest
    return len(TASK_KEY_ORDER), rest


def _shown(key: str, value: Any) -> bool:
    if key.endswith(HIDDEN_SUFFIXES) or key in ("status", "message", "ci_level", "n_boot", "boot_seed", "seeds"):
        return False
    return value is None or isinstance(value, bool | int | float)


def _entry(pm: dict[str, Any] | None, key: str) -> str:
    if pm is None or key not in pm:
        return MISSING
    v = pm[key]
    if isinstance(v, bool):
        return num(v)
    return with_ci(v, pm.get(f"{key}.ci"))


def stack_table(g: Group) -> Block:
    """Every metric of one stack: a column per controller, rows grouped by task, a unit column."""
    labels = g.labels
    pooled = [g.pooled.get(lab) for lab in labels]
    keys = {k for pm in pooled if pm for k, v in pm.items() if _shown(k, v)}
    blank = [""] * len(labels)
    rows: list[list[str]] = [
        ["**runs**", "", *blank],
        ["cells ok / total", ""] + [f"{len(g.ok(lab))} / {len(g.by_label[lab])}" for lab in labels],
        ["seeds", ""] + [",".join(str(c["seed"]) for c in g.by_label[lab]) for lab in labels],
    ]
    rows += [[k, "", *[_entry(pm, k) for pm in pooled]] for k in RUN_KEYS if k in keys]
    for col, name in (("prepare_time", "prepare_time"), ("sim_time", "sim_time (mean per seed)")):
        vals = [[float(c[col] or 0.0) for c in g.ok(lab)] for lab in labels]
        agg = [MISSING if not v else num(max(v) if col == "prepare_time" else sum(v) / len(v)) for v in vals]
        rows.append([name, "s", *agg])
    for level, t in enumerate(g.tasks, start=1):
        rows.append([f"**task {t.name}** (level {level}, η = {num(t.eta)})", "", *blank])
        mine = sorted((k for k in keys if k.startswith(f"{t.name}.")), key=lambda k: _task_rank(k.split(".", 1)[1]))
        rows += [[k, metric_unit(k, g), *[_entry(pm, k) for pm in pooled]] for k in mine]
    rest = sorted(k for k in keys if k.startswith(("hv_", "promise_max")))
    if rest:
        rows.append(["**hierarchy and all tasks**", "", *blank])
        rows += [[k, "", *[_entry(pm, k) for pm in pooled]] for k in rest]
    return Block("table", ["metric", "unit", *labels], rows)


def results_blocks(gs: Sequence[Group], plots: dict[str, Any]) -> list[Block]:
    """Per stack: its heading, the full table and its plots."""
    out: list[Block] = []
    for g in gs:
        out.append(Block("h", 3, group_title(g.key)))
        out.append(stack_table(g))
        for p in plots.get("terminal", {}).get(g.key, []):
            out.append(Block("img", p, f"terminal scatter {g.key[1]}"))
        if g.key in plots.get("variance", {}):
            out.append(Block("img", plots["variance"][g.key], f"terminal variance {g.key[1]}"))
    return out


# ============================================================================================ other sections
def backends_blocks(cells: list[dict[str, Any]], limit: float, plots: dict[str, Any]) -> list[Block]:
    """Success rate, shifted geometric mean and performance profile of the SDP back-ends."""
    probs = sdp_problems(cells)
    if not probs:
        return [Block("p", "No cell of this store used an SDP back-end.")]
    out = [
        Block(
            "p",
            "One problem = one shared SDP preparation (stack, horizon, [stack config hash], controller, settings;"
            " every seed uses the same solve). Time = wall time of the controller's `prepare`. Shifted geometric"
            f" mean with shift {num(SHIFT_S, 's')}; failures are charged the job time limit ({num(limit, 's')}, the"
            " largest `--time-limit` used on this store). Relative = divided by the best back-end's (1 = best).",
        )
    ]
    times = problem_times(probs)
    raw = []
    for s, pc in sorted(probs.items()):
        ts = times[s]
        ok = sum(math.isfinite(t) for t in ts.values())
        version = next((c["solver_version"] for c in pc.values() if c["solver_version"]), "")
        raw.append(
            (s, version, len(ts), ok, shifted_geometric_mean([t if math.isfinite(t) else limit for t in ts.values()]))
        )
    best = min((r[4] for r in raw if math.isfinite(r[4])), default=math.nan)
    rows = [
        [s, v or "?", str(n), f"{num(100.0 * ok / n)} % ({ok}/{n})", num(g), num(g / best if best > 0 else math.nan)]
        for s, v, n, ok, g in raw
    ]
    out.append(
        Block("table", ["back-end", "version", "problems", "success rate", "shifted geo. mean (s)", "relative"], rows)
    )
    solvers = sorted(probs)
    detail = []
    for p in sorted({p for pc in probs.values() for p in pc}):
        row = [p]
        for s in solvers:
            c = probs[s].get(p)
            row.append(MISSING if c is None else (num(c["prepare_time"]) if c["status"] == "ok" else c["status"]))
        detail.append(row)
    out.append(Block("p", "Preparation time per problem (s), or the failure status:"))
    out.append(Block("table", ["problem", *solvers], detail))
    for key, alt in (("solve_times", "SDP preparation time per problem"), ("profile", "performance profile")):
        if key in plots:
            out.append(Block("img", plots[key], alt))
    return out


def failures_blocks(cells: list[dict[str, Any]]) -> list[Block]:
    """The cells that did not succeed, with their reason."""
    failed = [c for c in cells if c["status"] != "ok"]
    if not failed:
        return [Block("p", "None: every cell succeeded.")]
    rows = [
        [
            f"{c['robot']}/{c['task']} N={c['horizon']}",
            c["label"],
            str(c["seed"]),
            c["status"],
            (c["error"] or "")[:300],
        ]
        for c in failed
    ]
    return [
        Block(
            "p",
            f"{len(failed)} cell(s) did not succeed. They are kept in the store with their reason and run again by"
            " the next `hccbench run` on this directory.",
        ),
        Block("table", ["stack", "controller", "seed", "status", "reason"], rows),
    ]


def recordings_blocks(cells: list[dict[str, Any]], directory: Path) -> list[Block]:
    """Links to the recordings with the command that opens each."""
    recs = sorted({c["recording_path"] for c in cells if c["recording_path"]})
    if not recs:
        return [Block("p", "No recordings (`hccbench run --record` writes them; on by default for small sweeps).")]
    items = []
    for r in recs:
        exists = (directory / r).is_file() or Path(r).is_file()
        items.append(
            f"[{r}]({r})" + ("" if exists else " (missing)") + f" — `hccbench view {directory} {Path(r).stem}`"
        )
    return [Block("ul", items)]


def settings_blocks(settings: dict[str, Any], cells: list[dict[str, Any]]) -> list[Block]:
    """The run settings of the latest invocation and the stacks of its plan."""
    limit = float(settings.get("time_limit") or 1800.0)
    sdp_limit = settings.get("sdp_time_limit")
    workers = {
        json.dumps(c["info"].get("worker", {}).get("blas_env", {}), sort_keys=True)
        for c in cells
        if c["info"].get("worker")
    }
    srows = [
        [
            "executor",
            f"{settings.get('executor', '?')} ({settings.get('jobs', '?')} workers)"
            + (f", scheduler {settings['scheduler']}" if settings.get("scheduler") else ""),
        ],
        [
            "time limit",
            f"{num(limit, 's')} per job (one comparison, or one shared SDP preparation); a job over it is"
            " killed and its cells recorded as `timeout`",
        ],
        ["SDP time limit", f"{num(sdp_limit, 's')} per solve (back-end)" if sdp_limit else "none beyond the job's"],
        ["SDP accuracy", str(settings.get("accuracy", "default"))],
        ["recordings", "on" if settings.get("record") else "off"],
        ["SDP cache", "solved policies are kept in `DIR/cache/` and reused by later runs (`--rerun` solves again)"],
    ]
    if workers:
        srows.append(["BLAS threads (workers)", "; ".join(sorted(workers))])
    out = [Block("table", ["setting", "value"], srows)]
    stacks = (settings.get("plan") or {}).get("stacks") or {}
    if stacks:
        rows = [
            [
                name,
                d.get("robot", ""),
                str(d.get("horizon", "")),
                num(d.get("dt")),
                ",".join(map(str, d.get("seeds", []))),
                ",".join(map(str, d.get("samples", []))),
                ", ".join(d.get("cells", [])),
                ", ".join(f"{k}={v}" for k, v in sorted((d.get("hcc") or {}).items())),
            ]
            for name, d in sorted(stacks.items())
        ]
        out.append(
            Block("table", ["stack", "robot", "N", "Δt (s)", "seeds", "runs", "controllers", "HCC options"], rows)
        )
    return out


def appendix_blocks(cells: list[dict[str, Any]]) -> list[Block]:
    """One row per cell of the store (its metrics: ``hccbench export``)."""
    rows = [
        [
            c["cell_key"][:16],
            f"{c['robot']}/{c['task']}",
            str(c["horizon"]),
            c["label"],
            str(c["seed"]),
            str(c["samples"]),
            c["status"],
            num(c["prepare_time"]),
            num(c["sim_time"]),
        ]
        for c in cells
    ]
    header = ["cell", "stack", "N", "controller", "seed", "runs", "status", "prepare (s)", "simulate (s)"]
    return [Block("table", header, rows)]


# ============================================================================================ assembling
def build_report(directory: str | os.PathLike[str], plots: bool = True) -> list[Block]:
    """The report of a results directory as a list of blocks (see :mod:`hccbench.document`).

    Raises:
        UsageError: No store in the directory.
    """
    d = Path(directory)
    with Store(d, create=False) as store:
        cells = store.cells()
        runs = store.runs()
        gs = groups(store, cells)
        pl = write_plots(store, gs, cells, d) if plots and cells else {}
    last = runs[-1] if runs else {}
    env = last.get("environment") or environment()
    settings = last.get("settings") or {}
    # failures are charged the largest job time limit any invocation of this store used (qpbenchmark charges the
    # time limit); an --sdp-time-limit can be tiny, so it is not the charge
    limit = max(
        [float((r.get("settings") or {}).get("time_limit") or 0.0) for r in runs]
        + [float(settings.get("time_limit") or 1800.0)]
    )
    rows = headline(gs)
    head, verdicts, legend = headline_blocks(gs, rows)
    n_ok = sum(c["status"] == "ok" for c in cells)
    cell_versions = sorted({(c["solver"], c["solver_version"]) for c in cells if c["solver"]})
    fields = {
        "name": d.resolve().name,
        "suite": settings.get("suite", "?"),
        "n_cells": len(cells),
        "n_ok": n_ok,
        "n_failed": len(cells) - n_ok,
        "n_groups": len(gs),
        "date": env.get("date", "?"),
        "legend": f"Short labels: {legend}." if legend else "",
    }
    blocks = {
        "headline": head,
        "verdicts": verdicts,
        "results": results_blocks(gs, pl),
        "diagnostics": diagnostics_blocks(gs),
        "receding": receding_blocks(cells),
        "backends": backends_blocks(cells, limit, pl),
        "failures": failures_blocks(cells),
        "recordings": recordings_blocks(cells, d),
        "settings": settings_blocks(settings, cells),
        "provenance": provenance_blocks(env, [(f"SDP back-end {s} (cells)", v or "?") for s, v in cell_versions]),
        "appendix": appendix_blocks(cells),
    }
    return from_template(load_template(TEMPLATE), fields, blocks)


def _write(path: Path, text: str) -> None:
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(text, encoding="utf-8")
    os.replace(tmp, path)


def write_report(directory: str | os.PathLike[str], formats: str | Sequence[str] = FORMATS) -> Path:
    """Write ``DIR/report.md`` and ``DIR/report.html`` (by default both) with their plots under ``DIR/plots/``.

    The HTML page embeds its plots, so it shows them wherever it is opened.

    Args:
        directory: Output directory of a sweep (must hold ``results.sqlite``).
        formats: ``"md"``, ``"html"``, or several of them.

    Returns:
        The HTML report's path when it was written, else the Markdown's.

    Raises:
        UsageError: No store in the directory.
        ValueError: An unknown format.
    """
    fs = [formats] if isinstance(formats, str) else list(formats)
    bad = [f for f in fs if f not in FORMATS]
    if bad or not fs:
        raise ValueError(f"unknown report format {bad} (valid: {', '.join(FORMATS)})")
    d = Path(directory)
    blocks = build_report(d)
    out: dict[str, Path] = {}
    if "md" in fs:
        out["md"] = d / "report.md"
        _write(out["md"], render_markdown(blocks))
    if "html" in fs:
        out["html"] = d / "report.html"
        _write(out["html"], render_html(blocks, f"hccbench report: {d.resolve().name}", d))
    return out.get("html", out.get("md", d / "report.md"))


# Study templates of ``hccbench report DIR --template NAME --out OUT``: NAME -> "module:function" taking the
# parsed arguments (the study renders its own template, hccbench/templates/NAME.md, from the store).
STUDY_TEMPLATES: dict[str, str] = {"paper": "hccbench.paper:report_command"}


def report_command(args: argparse.Namespace) -> int:
    """``hccbench report DIR [--format md|html] [--template NAME --out OUT]``: write the report(s), print the paths.

    Without ``--format`` (or with ``both``) both files are written. ``--template`` other than ``sweep`` renders a
    study's report (:data:`STUDY_TEMPLATES`) into ``--out``.

    Raises:
        UsageError: An unknown template (the message lists the valid ones).
    """
    template = getattr(args, "template", None) or TEMPLATE
    if template != TEMPLATE:
        if template not in STUDY_TEMPLATES:
            valid = ", ".join([TEMPLATE, *sorted(STUDY_TEMPLATES)])
            raise UsageError(f"unknown report template '{template}' (valid: {valid})")
        import importlib

        module, _, func = STUDY_TEMPLATES[template].partition(":")
        return int(getattr(importlib.import_module(module), func)(args) or 0)
    f = getattr(args, "format", None)
    formats = FORMATS if f in (None, "both") else (f,)
    write_report(args.dir, formats)
    for ext in formats:
        print(Path(args.dir) / f"report.{ext}")
    return 0
