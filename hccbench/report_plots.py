"""PNG plots of a sweep report (matplotlib, Agg backend), written under ``DIR/plots/``.

Per stack: the terminal task positions of every controller over *all* seeds (the runs that did not diverge;
a 2-D scatter of the task's first two axes with the goal and the ``Σ^d`` ellipse at the chance level ``η``
around the HCC target ``μ^d_{i,N}``, or a strip plot for 1-D tasks), and the Monte-Carlo terminal variance
per axis and controller, pooled over the seeds, with its 95 % chi-square interval as error bars, against the
``Σ^d`` diagonal (one panel per task, log scale, in the task's unit squared). For the SDP back-ends: the
preparation time per problem and the Dolan-Moré performance profile (:mod:`hccbench.backend_stats`).

Colours, markers and short labels come from :mod:`hccbench.style` (the same in every plot, recording and docs
image); a note under each figure gives the full configuration behind a shortened label.
"""

from __future__ import annotations

import math
import re
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.figure import Figure
from scipy.stats import chi2

from hccbench import style
from hccbench.backend_stats import performance_profile, problem_times, sdp_problems
from hccbench.cellgroups import Group, group_name
from hccbench.fmt import squared
from hccbench.metrics import PoolTask
from hccbench.store import Store

DPI = 110
MAX_POINTS = 600  # scatter points drawn per controller (a fixed random subset beyond that)
NOTE_FONTSIZE = 7


def _safe(text: str) -> str:
    return re.sub(r"[^\w\-]+", "_", text)


def _save(fig: Any, path: Path, directory: Path, note: str = "") -> str:
    if note:
        fig.text(0.01, 0.005, note, fontsize=NOTE_FONTSIZE, ha="left", va="bottom", wrap=True, color="0.3")
        fig.tight_layout(rect=(0.0, 0.06, 1.0, 1.0))
    else:
        fig.tight_layout()
    fig.savefig(path, dpi=DPI)
    return str(path.relative_to(directory))


def _log_axis(ax: Any, values: Any) -> None:
    """Log scale when there is something positive to show (matplotlib refuses an all-NaN log axis)."""
    v = np.asarray(values, dtype=float)
    if np.any(np.isfinite(v) & (v > 0)):
        ax.set_yscale("log")


def axis_label(task: str, axis: str, unit: str) -> str:
    """``x (m)`` for Cartesian axes, ``cart q0 (m)`` for joint axes."""
    name = axis if axis in ("x", "y", "z") else f"{task} {axis}"
    return f"{name} ({unit})" if unit else name


def confidence_ellipse(center: np.ndarray, cov: np.ndarray, eta: float, points: int = 100) -> np.ndarray:
    """Outline (2, points) of ``{x : (x − c)ᵀ Σ^{-1} (x − c) ≤ χ²_2(η)}``."""
    r = math.sqrt(chi2.ppf(eta, 2))
    ev, V = np.linalg.eigh(0.5 * (cov + cov.T))
    th = np.linspace(0, 2 * np.pi, points)
    return center[:, None] + V @ (r * np.sqrt(np.maximum(ev, 0))[:, None] * np.vstack([np.cos(th), np.sin(th)]))


def _legend(ax: Any) -> None:
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0), frameon=False)


def terminal_scatter(
    samples: dict[str, np.ndarray],
    task: PoolTask,
    units: list[str],
    target: np.ndarray | None,
    title: str,
    path: Path,
    directory: Path,
) -> str:
    """Terminal positions of one task for every controller (``samples``: label -> (S', n_i), all seeds)."""
    labels = list(samples)
    short = style.short_labels(labels)
    two = len(task.axes) >= 2
    fig = Figure(figsize=(8.0, 4.8) if two else (8.0, 1.6 + 0.45 * len(labels)))
    ax = fig.subplots()
    rng = np.random.default_rng(0)  # which points are drawn when there are more than MAX_POINTS
    # widest spread first, so that the tighter controllers stay visible on top
    order = sorted(labels, key=lambda lab: -float(np.trace(np.atleast_2d(np.cov(samples[lab][:, :2].T))))
                   if samples[lab].shape[0] > 1 else 0.0)  # fmt: skip
    for z, lab in enumerate(order):
        a = samples[lab]
        j = labels.index(lab)
        single = a.shape[0] == 1
        shown = a if a.shape[0] <= MAX_POINTS else a[rng.choice(a.shape[0], MAX_POINTS, replace=False)]
        count = f"{a.shape[0]}" if shown.shape[0] == a.shape[0] else f"{MAX_POINTS} of {a.shape[0]}"
        kw = {
            "color": style.hex_colour(lab),
            "label": f"{short[lab]} ({count})",
            "zorder": 10 if single else 2 + z,
            "s": 70 if single else 9,
            "alpha": 1.0 if single else 0.45,
            "marker": "x" if single else style.marker(lab, labels),
            "linewidths": 1.5 if single else 0,
        }
        ax.scatter(shown[:, 0], shown[:, 1] if two else np.full(shown.shape[0], j), **kw)
        if two and a.shape[0] > 2:  # the Monte-Carlo η region of the controller, in its colour
            e = confidence_ellipse(a[:, :2].mean(axis=0), np.cov(a[:, :2].T), task.eta)
            ax.plot(e[0], e[1], color=style.hex_colour(lab), lw=1.6, zorder=20 + z)
    if two:
        ax.plot(task.goal[0], task.goal[1], "k*", ms=12, label="goal")
        if target is not None:
            e = confidence_ellipse(target[:2], task.sigma_d[:2, :2], task.eta)
            ax.plot(e[0], e[1], "k--", lw=1.2, zorder=40, label=f"Σᵈ at η = {task.eta:g} around μᵈ")
        ax.set_xlabel(axis_label(task.name, task.axes[0], units[0]))
        ax.set_ylabel(axis_label(task.name, task.axes[1], units[1]))
    else:
        ax.axvline(task.goal[0], color="k", ls="--", label="goal")
        if target is not None:
            half = math.sqrt(chi2.ppf(task.eta, 1) * task.sigma_d[0, 0])
            ax.axvspan(
                target[0] - half,
                target[0] + half,
                color="0.85",
                zorder=0,
                label=f"Σᵈ at η = {task.eta:g} around μᵈ",
            )
        ax.set_yticks(range(len(labels)), [short[lab] for lab in labels])
        ax.set_xlabel(axis_label(task.name, task.axes[0], units[0]))
    ax.set_title(title, fontsize=10)
    handles, names = ax.get_legend_handles_labels()
    rank = {f"{short[lab]} (": i for i, lab in enumerate(labels)}
    pairs = sorted(zip(handles, names), key=lambda hn: next((i for k, i in rank.items() if hn[1].startswith(k)), 99))
    ax.legend(*zip(*pairs), fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0), frameon=False)
    return _save(fig, path, directory, style.legend_note(labels))


def variance_panels(g: Group, labels: list[str], title: str, path: Path, directory: Path) -> str | None:
    """Pooled terminal variance per axis (bars), 95 % chi-square intervals (error bars), ``Σ^d`` diagonal (ticks)."""
    tasks = [t for t in g.tasks if t.axes]
    if not (labels and tasks):
        return None
    short = style.short_labels(labels)
    widths = [max(1, len(t.axes)) for t in tasks]
    fig = Figure(figsize=(3.0 + 1.6 * sum(widths), 4.0))
    axs = fig.subplots(1, len(tasks), width_ratios=widths, squeeze=False)
    w = 0.8 / len(labels)
    for ax, t in zip(axs[0], tasks):
        x = np.arange(len(t.axes))
        shown = []
        for li, lab in enumerate(labels):
            pm = g.pooled.get(lab, {})
            v = np.array([pm.get(f"{t.name}.var_{a}") or np.nan for a in t.axes], dtype=float)
            ci = [pm.get(f"{t.name}.var_{a}.ci") or [np.nan, np.nan] for a in t.axes]
            lo = np.array([np.nan if c[0] is None else c[0] for c in ci], dtype=float)
            hi = np.array([np.nan if c[1] is None else c[1] for c in ci], dtype=float)
            err = np.vstack([np.clip(v - lo, 0, None), np.clip(hi - v, 0, None)])
            ax.bar(
                x + li * w,
                v,
                w,
                color=style.hex_colour(lab),
                label=short[lab],
                hatch=["", "//", "..", "xx"][style.variant_index(lab, labels) % 4],
                edgecolor="white",
                lw=0,
            )
            ax.errorbar(
                x + li * w, v, yerr=np.where(np.isfinite(err), err, 0.0), fmt="none", ecolor="k", lw=0.8, capsize=2
            )
            shown += [*v, *lo, *hi]
        bounds = np.diag(t.sigma_d)
        ax.scatter(x + 0.4 - w / 2, bounds, marker="_", s=700, color="k", label="Σᵈ bound", zorder=3)
        ax.set_xticks(x + 0.4 - w / 2, [axis_label(t.name, a, "") for a in t.axes])
        _log_axis(ax, [*shown, *bounds])
        unit = squared(g.units.get(t.name, ""))
        ax.set_ylabel(f"terminal variance ({unit})" if unit else "terminal variance")
        ax.set_title(f"task {t.name}", fontsize=9)
    _legend(axs[0][-1])
    fig.suptitle(title, fontsize=10)
    return _save(fig, path, directory, style.legend_note(labels))


def _stack_plots(store: Store, g: Group, pdir: Path, directory: Path) -> tuple[list[str], str | None]:
    stem = _safe(f"{g.key[0]}_{g.key[1]}_N{g.key[2]}_S{g.key[3]}_{g.key[4]}")
    labels = [lab for lab in g.labels if g.ok(lab)]
    terms = {lab: [store.terminal(c["cell_key"]) for c in g.ok(lab)] for lab in labels}
    seeds = sorted({c["seed"] for lab in labels for c in g.ok(lab)})
    ref = terms.get(style.REFERENCE_LABEL, [{}])[0]
    hcc = ((g.ok(labels[0])[0].get("config") or {}).get("stack") or {}).get("hcc") or {} if labels else {}
    paths = []
    for i, t in enumerate(g.tasks):
        samples = {
            lab: np.concatenate([d[t.name] for d in terms[lab] if t.name in d], axis=0)
            for lab in labels
            if any(t.name in d for d in terms[lab])
        }
        if style.REFERENCE_LABEL in samples:  # the noise-free run is the same in every seed: draw it once
            samples[style.REFERENCE_LABEL] = samples[style.REFERENCE_LABEL][:1]
        target = t.goal if hcc.get("target") == "goal" else (ref[t.name][0] if t.name in ref else None)
        title = f"{group_name(g.key)}: terminal {t.name}, all runs of {len(seeds)} seed(s)"
        path = pdir / f"{stem}_terminal_{i}_{_safe(t.name)}.png"
        paths.append(
            terminal_scatter(samples, t, g.axis_units.get(t.name, [""] * len(t.axes)), target, title, path, directory)
        )
    noisy = [lab for lab in labels if lab != style.REFERENCE_LABEL]
    title = f"{group_name(g.key)}: Monte-Carlo terminal variance, pooled over {len(seeds)} seed(s), 95 % intervals"
    return paths, variance_panels(g, noisy, title, pdir / f"{stem}_variance.png", directory)


def _sdp_plots(cells: list[dict[str, Any]], pdir: Path, directory: Path) -> dict[str, str]:
    probs = sdp_problems(cells)
    if not probs:
        return {}
    solvers = sorted(probs)
    names = sorted({p for pc in probs.values() for p in pc})
    times = problem_times(probs)
    fig = Figure(figsize=(max(5.0, 0.5 * len(names) * len(solvers) + 2), 4))
    ax = fig.subplots()
    w = 0.8 / len(solvers)
    x = np.arange(len(names))
    all_vals = []
    for j, s in enumerate(solvers):
        vals = [times[s].get(p, math.nan) for p in names]
        vals = [v if math.isfinite(v) else math.nan for v in vals]  # failures: no bar (listed in the tables)
        all_vals += vals
        ax.bar(x + j * w, vals, w, label=s)
    ax.set_xticks(x + 0.4 - w / 2, names, rotation=30, ha="right", fontsize=7)
    _log_axis(ax, all_vals)
    ax.set_ylabel("prepare time (s)")
    ax.set_title("SDP preparation time per problem (failures: no bar)")
    ax.legend(fontsize=7)
    out = {"solve_times": _save(fig, pdir / "sdp_solve_times.png", directory)}
    taus, rho = performance_profile(times)
    fig = Figure(figsize=(5.5, 4))
    ax = fig.subplots()
    for s in solvers:
        ax.step(taus, rho[s], where="post", label=s)
    ax.set_xscale("log")
    ax.set_ylim(-0.02, 1.02)
    ax.set_xlabel("τ (time ratio to the best back-end)")
    ax.set_ylabel("fraction of problems with r ≤ τ")
    ax.set_title("Dolan-Moré performance profile of the SDP back-ends")
    ax.legend(fontsize=7)
    out["profile"] = _save(fig, pdir / "sdp_performance_profile.png", directory)
    return out


def write_plots(store: Store, gs: list[Group], cells: list[dict[str, Any]], directory: Path) -> dict[str, Any]:
    """Write every plot of a report.

    Returns:
        ``{"terminal": {group: [paths]}, "variance": {group: path}, "solve_times": path, "profile": path}``
        with paths relative to ``directory`` (the SDP entries only when SDP cells exist).
    """
    pdir = directory / "plots"
    pdir.mkdir(parents=True, exist_ok=True)
    out: dict[str, Any] = {"terminal": {}, "variance": {}}
    for g in gs:
        if any(g.ok(lab) for lab in g.labels) and g.tasks:
            out["terminal"][g.key], v = _stack_plots(store, g, pdir, directory)
            if v is not None:
                out["variance"][g.key] = v
    out.update(_sdp_plots(cells, pdir, directory))
    return out
