"""``hccbench compare RUN_A RUN_B``: the same cells in two stores, their metric differences and what changed.

**Pairing.** A cell of ``A`` and a cell of ``B`` are the same cell when their configurations are equal once the
code hashes and versions are left out (the same experiment, computed by other code); the cells left over are
paired by (robot, task, controller, SDP back-end, seed) when that names one cell on each side (the same cell with
other settings, another stack configuration or another sample size). Cells without a partner are listed.

**What changed** is the difference of the paired cells' stored configurations (:mod:`hccbench.harness` keys:
the stack's whole configuration, settings, seed, samples, hccbench and back-end versions, code and task-file
hashes), one line per changed entry with the cells it concerns.

**Differences with intervals.** For every scalar metric ``K`` with a stored 95 % interval ``K.ci`` in both cells,
the difference ``d = K_B - K_A`` gets the MOVER interval (method of variance estimates recovery, Zou & Donner
2008) formed from the two stored per-cell intervals ``[l_A, u_A]`` and ``[l_B, u_B]``::

    L = d - sqrt((K_B - l_B)^2 + (u_A - K_A)^2),   U = d + sqrt((u_B - K_B)^2 + (K_A - l_A)^2)

It treats the two estimates as independent (unpaired); it keeps the asymmetry of each interval (chi-square,
Clopper-Pearson, bootstrap). Two stores run with the same seed share their noise draws (common random numbers),
which correlates the estimates positively, so the interval is then conservative (wider than a paired one). A
difference whose interval excludes 0 is flagged.
"""

from __future__ import annotations

import math
import os
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any

from hccbench.errors import UsageError
from hccbench.store import Store, canonical_json

VOLATILE = ("code", "hccbench_version", "solver_version")  # config entries that are not the experiment


@dataclass
class MetricDiff:
    """One metric of one pair: values, difference ``b - a`` and its interval (None when a side has no CI)."""

    name: str
    a: float
    b: float
    diff: float
    ci: tuple[float, float] | None

    @property
    def significant(self) -> bool:
        """The interval excludes 0."""
        return self.ci is not None and (self.ci[0] > 0.0 or self.ci[1] < 0.0)


@dataclass
class Pair:
    """Two cells that are the same cell in two stores."""

    where: str  # "robot/task seed=S label" of A
    label_a: str
    label_b: str
    changes: dict[str, tuple[Any, Any]]  # flat config key -> (value in A, value in B)
    metrics: list[MetricDiff] = field(default_factory=list)


@dataclass
class Comparison:
    """The result of :func:`compare_stores`."""

    a: str
    b: str
    pairs: list[Pair]
    only_a: list[str]
    only_b: list[str]
    changes: dict[str, dict[str, Any]]  # flat config key -> {"a": value, "b": value, "cells": [where]}

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready form (``hccbench compare --json``)."""
        return {
            "a": self.a,
            "b": self.b,
            "pairs": len(self.pairs),
            "only_a": self.only_a,
            "only_b": self.only_b,
            "changes": self.changes,
            "ci_method": "MOVER from the stored per-cell 95 % intervals (unpaired)",
            "metrics": [
                {
                    "cell": p.where,
                    "label_a": p.label_a,
                    "label_b": p.label_b,
                    "name": m.name,
                    "a": m.a,
                    "b": m.b,
                    "diff": m.diff,
                    "ci": list(m.ci) if m.ci is not None else None,
                    "significant": m.significant,
                }
                for p in self.pairs
                for m in p.metrics
            ],
        }


def flatten(obj: Any, prefix: str = "") -> dict[str, Any]:
    """Nested dicts as ``{"a.b.c": leaf}`` (lists are leaves)."""
    if isinstance(obj, Mapping):
        out: dict[str, Any] = {}
        for k, v in obj.items():
            out.update(flatten(v, f"{prefix}.{k}" if prefix else str(k)))
        return out
    return {prefix: obj}


def config_changes(a: Mapping[str, Any], b: Mapping[str, Any]) -> dict[str, tuple[Any, Any]]:
    """Entries of two configurations that differ: ``key -> (value in a, value in b)`` (None: absent)."""
    fa, fb = flatten(a), flatten(b)
    return {k: (fa.get(k), fb.get(k)) for k in sorted(fa.keys() | fb.keys()) if fa.get(k) != fb.get(k)}


def mover_interval(a: float, ci_a: tuple[float, float], b: float, ci_b: tuple[float, float]) -> tuple[float, float]:
    """95 % interval of ``b - a`` from the two estimates' own intervals (MOVER; see the module docstring)."""
    d = b - a
    lo = d - math.hypot(b - ci_b[0], ci_a[1] - a)
    hi = d + math.hypot(ci_b[1] - b, a - ci_a[0])
    return lo, hi


def _scalar(v: Any) -> float | None:
    if isinstance(v, bool) or not isinstance(v, int | float):
        return None
    f = float(v)
    return f if math.isfinite(f) else None


def _interval(v: Any) -> tuple[float, float] | None:
    if isinstance(v, list | tuple) and len(v) == 2:
        lo, hi = _scalar(v[0]), _scalar(v[1])
        if lo is not None and hi is not None:
            return lo, hi
    return None


def metric_diffs(ma: Mapping[str, Any], mb: Mapping[str, Any], names: Iterable[str] = ()) -> list[MetricDiff]:
    """Differences of the scalar metrics with a stored interval (``K`` and ``K.ci``) present in both cells.

    Args:
        ma: Metrics of the cell in A.
        mb: Metrics of the cell in B.
        names: Substrings a metric name must contain (empty: all).
    """
    want = tuple(names)
    out = []
    for k in sorted(ma.keys() & mb.keys()):
        if k.endswith((".ci", ".ci_method")) or f"{k}.ci" not in ma or (want and not any(w in k for w in want)):
            continue
        a, b = _scalar(ma[k]), _scalar(mb[k])
        if a is None or b is None:
            continue
        ia, ib = _interval(ma.get(f"{k}.ci")), _interval(mb.get(f"{k}.ci"))
        ci = mover_interval(a, ia, b, ib) if ia is not None and ib is not None else None
        out.append(MetricDiff(k, a, b, b - a, ci))
    return out


def _experiment(cell: Mapping[str, Any]) -> str:
    return canonical_json({k: v for k, v in cell["config"].items() if k not in VOLATILE})


def _identity(cell: Mapping[str, Any]) -> tuple[Any, ...]:
    return (cell["robot"], cell["task"], cell["controller"], cell["solver"], cell["seed"])


def _where(cell: Mapping[str, Any]) -> str:
    return f"{cell['robot']}/{cell['task']} seed={cell['seed']} {cell['label']}"


def pair_cells(
    cells_a: list[dict[str, Any]], cells_b: list[dict[str, Any]]
) -> tuple[list[tuple[dict[str, Any], dict[str, Any]]], list[dict[str, Any]], list[dict[str, Any]]]:
    """Pair the cells of two stores (see the module docstring); returns ``(pairs, only in A, only in B)``."""
    by_exp: dict[str, list[dict[str, Any]]] = {}
    for c in cells_b:
        by_exp.setdefault(_experiment(c), []).append(c)
    pairs, rest_a = [], []
    for c in cells_a:
        hits = by_exp.get(_experiment(c))
        if hits:
            pairs.append((c, hits.pop(0)))
        else:
            rest_a.append(c)
    rest_b = [c for group in by_exp.values() for c in group]
    ids_a: dict[tuple[Any, ...], list[dict[str, Any]]] = {}
    ids_b: dict[tuple[Any, ...], list[dict[str, Any]]] = {}
    for c in rest_a:
        ids_a.setdefault(_identity(c), []).append(c)
    for c in rest_b:
        ids_b.setdefault(_identity(c), []).append(c)
    only_a, only_b = [], []
    for ident, group in ids_a.items():
        other = ids_b.pop(ident, [])
        if len(group) == 1 and len(other) == 1:
            pairs.append((group[0], other[0]))
        else:
            only_a += group
            only_b += other
    only_b += [c for group in ids_b.values() for c in group]
    return pairs, only_a, only_b


def compare_stores(
    dir_a: str | os.PathLike[str], dir_b: str | os.PathLike[str], names: Iterable[str] = ()
) -> Comparison:
    """Compare the stores of two output directories (read-only).

    Args:
        dir_a: Output directory of run A.
        dir_b: Output directory of run B.
        names: Substrings a metric name must contain to be compared (empty: every metric with an interval).

    Raises:
        UsageError: A directory without a store (or a file).
    """
    cells = []
    for d in (dir_a, dir_b):
        store = Store.open_readonly(d)
        if store is None:
            raise UsageError(f"no results store at '{os.path.join(d, 'results.sqlite')}'")
        try:
            cells.append(store.cells())
        finally:
            store.close()
    pairs, only_a, only_b = pair_cells(cells[0], cells[1])
    out = Comparison(str(dir_a), str(dir_b), [], [_where(c) for c in only_a], [_where(c) for c in only_b], {})
    for ca, cb in sorted(pairs, key=lambda p: _where(p[0])):
        changes = config_changes(ca["config"], cb["config"])
        pair = Pair(_where(ca), ca["label"], cb["label"], changes)
        if ca["status"] == "ok" and cb["status"] == "ok":
            pair.metrics = metric_diffs(ca["metrics"], cb["metrics"], names)
        elif ca["status"] != cb["status"]:
            changes["status"] = (ca["status"], cb["status"])
        out.pairs.append(pair)
        for k, (va, vb) in changes.items():
            entry = out.changes.setdefault(k, {"a": va, "b": vb, "cells": []})
            if (entry["a"], entry["b"]) != (va, vb):
                entry["a"], entry["b"] = "(several)", "(several)"
            entry["cells"].append(pair.where)
    return out


def _short(v: Any) -> str:
    if v is None:
        return "(absent)"
    text = v if isinstance(v, str) else repr(v)
    return text if len(text) <= 40 else text[:12] + "…"


def _num(x: float) -> str:
    return f"{x:.4g}"


def render(cmp: Comparison, show_all: bool = False) -> list[str]:
    """The lines ``hccbench compare`` prints: pairing, what changed, then the metric differences.

    Args:
        cmp: The comparison.
        show_all: Also list metrics whose value did not change.
    """
    lines = [
        f"A = {cmp.a}, B = {cmp.b}: {len(cmp.pairs)} cells in both, {len(cmp.only_a)} only in A, "
        f"{len(cmp.only_b)} only in B"
    ]
    lines += [f"  only in A: {w}" for w in cmp.only_a] + [f"  only in B: {w}" for w in cmp.only_b]
    if cmp.changes:
        lines.append("what changed (A -> B):")
        for k, e in cmp.changes.items():
            n = len(e["cells"])
            cells = ", ".join(e["cells"][:3]) + (f", … ({n} cells)" if n > 3 else "")
            lines.append(f"  {k}: {_short(e['a'])} -> {_short(e['b'])} ({cells})")
    else:
        lines.append("what changed: nothing in the cells' configurations (same experiment, same code)")
    lines.append("metric differences B - A with 95 % intervals (MOVER from the stored per-cell intervals, unpaired):")
    for p in cmp.pairs:
        shown = [m for m in p.metrics if show_all or m.diff != 0.0]
        if not shown:
            continue
        lines.append(f"  {p.where}" + (f" -> {p.label_b}" if p.label_b != p.label_a else ""))
        for m in shown:
            ci = f"[{_num(m.ci[0])}, {_num(m.ci[1])}]" if m.ci is not None else "(no interval)"
            flag = "  *" if m.significant else ""
            lines.append(f"    {m.name}: {_num(m.a)} -> {_num(m.b)}: {m.diff:+.4g} {ci}{flag}")
    if not any(m.diff != 0.0 for p in cmp.pairs for m in p.metrics):
        lines.append("  (every compared metric is equal)")
    return lines
