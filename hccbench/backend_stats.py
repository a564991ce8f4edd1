"""Comparing SDP back-ends over the problems of a store: shifted geometric means and performance profiles.

One *problem* is one shared SDP preparation: (stack, horizon, stack configuration, controller, settings);
every seed of it reuses the same solve, so it is counted once (:func:`sdp_problems`, lowest seed).

**Shifted geometric mean** (qpbenchmark's ``shgeom``): ``sgm(t; s) = exp(mean(log(t_p + s))) − s`` with the
shift ``s`` = :data:`SHIFT_S` = 1 s: SDP preparation times here range from 0.1 s to minutes, and a 1 s shift
keeps sub-second differences from dominating without flattening them as qpbenchmark's 10 s would. A failed
preparation is charged the time limit (as qpbenchmark does).

**Performance profile** (Dolan & Moré 2002): for problems ``p`` attempted by every back-end ``s``,
``r_{p,s} = t_{p,s} / min_s t_{p,s}`` (∞ when ``s`` failed) and ``ρ_s(τ) = |{p : r_{p,s} ≤ τ}| / |P|``.
"""

from __future__ import annotations

import math
from collections import defaultdict
from collections.abc import Sequence
from typing import Any

import numpy as np

from hccbench.cellgroups import stack_hash

SHIFT_S = 1.0  # s, shift of the shifted geometric mean of SDP preparation times


def shifted_geometric_mean(values: Sequence[float], shift: float = SHIFT_S) -> float:
    """``exp(mean(log(v + shift))) − shift`` (qpbenchmark's ``shgeom``).

    Raises:
        ValueError: A negative value or a shift < 0.
    """
    v = np.asarray(values, dtype=float)
    if v.size == 0:
        return float("nan")
    if np.any(v < 0) or shift < 0:
        raise ValueError("shifted geometric mean of negative values or with a negative shift")
    return float(np.exp(np.mean(np.log(v + shift))) - shift)


def performance_profile(times: dict[str, dict[str, float]]) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """Dolan-Moré profile of back-ends over the problems every back-end attempted.

    Args:
        times: ``solver -> problem -> seconds`` (``inf`` for a failure).

    Returns:
        ``(taus, {solver: ρ_s(τ)})`` on a log grid from 1 to the largest finite ratio (× 1.1).
    """
    solvers = sorted(times)
    problems = sorted(set.intersection(*(set(times[s]) for s in solvers))) if solvers else []
    if not problems:
        return np.ones(1), {s: np.zeros(1) for s in solvers}
    T = np.array([[times[s][p] for s in solvers] for p in problems], dtype=float)
    best = np.min(T, axis=1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        R = np.where(np.isfinite(T) & np.isfinite(best), T / best, np.inf)
    finite = R[np.isfinite(R)]
    top = float(finite.max()) * 1.1 if finite.size else 2.0
    taus = np.geomspace(1.0, max(top, 1.01), 200)
    return taus, {s: (R[:, j][None, :] <= taus[:, None]).mean(axis=1) for j, s in enumerate(solvers)}


def problem_name(c: dict[str, Any]) -> str:
    """``task N=… [stack hash] controller{settings}`` of a cell's shared SDP."""
    settings = c.get("settings") or {}
    return f"{c['task']} N={c['horizon']} [{stack_hash(c)}] {c['controller']}" + (
        "{" + ",".join(f"{k}={v}" for k, v in sorted(settings.items())) + "}" if settings else ""
    )


def sdp_problems(cells: list[dict[str, Any]]) -> dict[str, dict[str, dict[str, Any]]]:
    """``solver -> problem -> representative cell`` for SDP cells (one per shared SDP: the lowest seed)."""
    out: dict[str, dict[str, dict[str, Any]]] = defaultdict(dict)
    for c in sorted((c for c in cells if c["solver"]), key=lambda c: c["seed"]):
        out[c["solver"]].setdefault(problem_name(c), c)
    return out


def problem_times(probs: dict[str, dict[str, dict[str, Any]]]) -> dict[str, dict[str, float]]:
    """``solver -> problem -> prepare time`` (s; ``inf`` for a failed preparation)."""
    return {
        s: {p: (float(c["prepare_time"] or 0.0) if c["status"] == "ok" else math.inf) for p, c in pc.items()}
        for s, pc in probs.items()
    }
