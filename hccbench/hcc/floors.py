"""Noise floors: the part of a covariance bound no policy can influence (docs/method.md §4, erratum E12).

The noise of the step before stage ``τ`` enters ``δx_τ`` after the last input that could react to it, so for
every causal policy ``Cov δx_τ ⪰ D_{τ−1} = C_{τ−1} C_{τ−1}ᵀ`` (τ ≥ 1). A bound ``rows G_{k,τ} Σ_τ G_{k,τ}ᵀ rowsᵀ ⪯ B``
(:class:`hccbench.hcc.bounds.CovBound`) is therefore infeasible when ``rows G D_{τ−1} Gᵀ rowsᵀ ⋠ B``: for the
terminal bound ``λ_max(B^{-1/2} F B^{-1/2}) > 1`` with ``F`` the floor; for a chance bound ``λ_max(F) > c`` (or
``tr F > c`` in the trace form). This is a necessary condition checked before any solve, by every formulation
(:func:`floor_violation`), and by the scenario for the real bounds (:func:`terminal_floors`): one rule, one message
that names the margin that pushed a bound below its floor (e.g. ``0.95 x Sigma^d``).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from hccbench.hcc.bounds import CovBound
from hccbench.hcc.model import Problem
from hccbench.hcc.riccati import stage


def floor(problem: Problem, b: CovBound) -> np.ndarray:
    """``rows G_{k,τ} D_{τ−1} G_{k,τ}ᵀ rowsᵀ``: the noise floor of a bound's constrained quantity."""
    lv = problem.levels[b.level]
    SG = b.rows @ lv.G[b.stage]
    return SG @ stage(problem.model.D, b.stage - 1) @ SG.T


def terminal_floors(problem: Problem) -> list[np.ndarray]:
    """Last-step noise floor ``S^pos G_{i,N} D_{N−1} G_{i,N}ᵀ S^posᵀ`` of every level's terminal position covariance."""
    D = stage(problem.model.D, problem.N - 1)
    out = []
    for lv in problem.levels:
        SG = lv.G[problem.N][: lv.n_pos]
        out.append(SG @ D @ SG.T)
    return out


def _remedy(b: CovBound, ratio: float, what: str, where: str) -> str:
    """What to change: the margin when only it pushed the bound below the floor, else the bound or the noise."""
    if b.factor < 1.0 and ratio * b.factor <= 1.0:
        key = "margin" if b.kind == "terminal" else "chance_margin"
        return f"the bound itself is above the floor: raise {where}{key} (now {b.factor:g}) or {what}"
    return f"raise {what} or lower the noise"


def violation(problem: Problem, b: CovBound, where: str = "[hcc] ") -> str:
    """One-line reason why bound ``b`` lies below its noise floor, or "" (without the level's name).

    ``where`` prefixes the margin's name in the remedy (``[hcc] margin`` in a task file, ``margin`` in the API).
    """
    lv = problem.levels[b.level]
    D = stage(problem.model.D, b.stage - 1)
    if b.kind == "terminal":  # λ_max(B^{-1/2} F B^{-1/2}) > 1
        SG = lv.G[b.stage][: lv.n_pos]
        B = np.atleast_2d(b.bound)
        Li = np.linalg.inv(np.linalg.cholesky(B))
        r = float(np.linalg.eigvalsh(Li @ SG @ D @ SG.T @ Li.T)[-1])
        if r <= 1.0:
            return ""
        return (
            f"{b.describe()} (terminal covariance, τ = {b.stage}) is below the last-step noise floor: the noise of "
            f"the last step alone gives {r:.3g} x that bound {np.diag(B).round(8).tolist()} "
            f"({_remedy(b, r, 'sigma_d', where)})"
        )
    PG = b.rows @ lv.G[b.stage]
    Sc = PG @ D @ PG.T
    v = float(np.trace(Sc)) if b.form == "trace" else float(np.linalg.eigvalsh(Sc)[-1])
    if v <= float(b.bound):
        return ""
    r = v / float(b.bound)
    return (
        f"chance bound {b.describe()} = {float(b.bound):.3g} at stage τ = {b.stage} is below the noise floor: the "
        f"previous step's noise alone gives {v:.3g} ({_remedy(b, r, 'eps', where)})"
    )


def floor_violation(
    problem: Problem, bounds: list[CovBound], name: Callable[[int], str] | None = None, where: str = "[hcc] "
) -> str:
    """The first bound of ``bounds`` below its noise floor, as a one-line message ("" when none is).

    Args:
        problem: The problem.
        bounds: The bounds to check.
        name: How the message names level ``k`` (default ``task '<name>'``).
        where: Prefix of the margin's name in the remedy (see :func:`violation`).
    """
    clear = _clearly_met(problem, bounds)
    for b, ok in zip(bounds, clear, strict=True):
        if ok:
            continue
        msg = violation(problem, b, where)
        if msg:
            who = name(b.level) if name is not None else f"task '{problem.levels[b.level].name}'"
            return f"{who}: {msg}"
    return ""


def _clearly_met(problem: Problem, bounds: list[CovBound]) -> list[bool]:
    """Per bound: True when a batched evaluation puts the chance floor clearly (1e-9 relative) below its bound.

    One stacked ``eigvalsh`` per group of chance bounds of one level and selector shape instead of one call per
    bound (issue 13: the per-bound calls were a tenth of a warm re-solve); the others (terminal bounds and any
    within round-off of their bound) are judged one by one by :func:`violation`, so the result is unchanged.
    """
    out = [False] * len(bounds)
    D = problem.model.D
    groups: dict[tuple[int, tuple[int, ...], str], list[int]] = {}
    for j, b in enumerate(bounds):
        if b.kind == "chance":
            groups.setdefault((b.level, np.shape(b.rows), b.form), []).append(j)
    for (level, _, form), js in groups.items():
        G = problem.levels[level].G
        PG = np.stack([bounds[j].rows @ G[bounds[j].stage] for j in js])
        Ds = np.stack([stage(D, bounds[j].stage - 1) for j in js])
        Sc = PG @ Ds @ np.swapaxes(PG, 1, 2)
        v = np.einsum("gii->g", Sc) if form == "trace" else np.linalg.eigvalsh(Sc)[:, -1]
        for j, vj in zip(js, v, strict=True):
            out[j] = bool(vj <= float(bounds[j].bound) * (1.0 - 1e-9))
    return out
