"""Chance specifications of the HCC levels, in one place (docs/method.md section 4).

Requirement per level ``i`` and constrained stage ``τ``: ``P(‖Φ(x_{i,τ} − μ_{i,τ})‖ ≤ ε_i) ≥ η_i`` with ``Φ`` the
identity (full task state ``[g_i; J_i q̇]``, dimension ``d = 2 n_i``) or the position selector ``[I 0]``
(``d = n_i``, ``[hcc] chance_state = "position"``). Sound convex forms on the linear model (Gaussian):

* ``"lmax"`` (S-13): ``λ_max(Φ Σ_{i,τ} Φᵀ) ≤ c_i = ε_i² / χ²_d(η_i)``;
* ``"trace"`` (Markov): ``tr(Φ Σ_{i,τ} Φᵀ) ≤ (1 − η_i) ε_i²``.

Radii follow the paper's nested rule ``ε_i = max(χ_d^{-1}(η_i), ε_{i−1})`` (a task file's explicit ``eps`` wins,
:func:`hccbench.hcc.chi.chance_radii`); the constrained stages are ``1..N−1`` (+ ``N`` with ``terminal_chance``,
:func:`hccbench.hcc.config.chance_stages`). Every formulation, the metrics and the recordings take their radii,
dimensions, stages and bounds from :func:`specs` (or :func:`stack_specs` for a task stack).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from functools import cached_property
from typing import Any

import numpy as np

from hccbench.hcc.chi import chance_radii, lmax_bound, trace_bound
from hccbench.hcc.config import chance_stages


@dataclass(frozen=True)
class ChanceSpec:
    """The chance constraint of one level.

    Attributes:
        form: ``"lmax"``, ``"trace"`` or ``"off"``.
        state: ``"full"`` (task state) or ``"position"``.
        n_pos: Position dimension ``n_i`` of the level (its task state has ``2 n_i`` components).
        dim: Constrained dimension ``d`` (``2 n_i`` or ``n_i``).
        eta: Level ``η_i``.
        eps: Radius ``ε_i``.
        stages: Constrained stages.
        d_state: Task-state dimension (0: ``2 n_i``, a task ``[g_i; J_i q̇]``).
    """

    form: str
    state: str
    n_pos: int
    dim: int
    eta: float
    eps: float
    stages: tuple[int, ...]
    d_state: int = 0

    @property
    def on(self) -> bool:
        """Whether the constraint is imposed."""
        return self.form != "off"

    @cached_property
    def bound(self) -> float:
        """``c_i = ε²/χ²_d(η)`` (lmax; also reported when off) or ``(1 − η) ε²`` (trace)."""
        return trace_bound(self.eps, self.eta) if self.form == "trace" else lmax_bound(self.eps, self.eta, self.dim)

    @cached_property
    def selector(self) -> np.ndarray:
        """``Φ`` (d x d_state): the identity or the position rows ``[I 0]``."""
        d = self.d_state or 2 * self.n_pos
        return np.eye(d)[: self.n_pos] if self.state == "position" else np.eye(d)

    def select(self, z: np.ndarray) -> np.ndarray:
        """The constrained part of task states ``z`` (..., d_state)."""
        return z[..., : self.n_pos] if self.state == "position" else z


def specs(
    etas: Sequence[float],
    n_pos: Sequence[int],
    eps: Sequence[float | None],
    form: str,
    state: str,
    stages: Sequence[int],
    d_state: Sequence[int] | None = None,
) -> list[ChanceSpec]:
    """The chance specifications of every level (nested radii, docs/method.md §4).

    Args:
        etas: Levels ``η_i``.
        n_pos: Position dimensions ``n_i``.
        eps: Explicit radii (None: the nested rule).
        form: ``"lmax"``, ``"trace"`` or ``"off"``.
        state: ``"full"`` or ``"position"``.
        stages: Constrained stages (:func:`hccbench.hcc.config.chance_stages`).
        d_state: Task-state dimensions (default ``2 n_i``: tasks ``[g_i; J_i q̇]``).
    """
    if state not in ("full", "position"):
        raise ValueError(f"chance_state '{state}' is not one of full, position")
    if form not in ("lmax", "trace", "off"):
        raise ValueError(f"chance form '{form}' is not one of lmax, trace, off")
    full = list(d_state) if d_state is not None else [2 * n for n in n_pos]
    dims = [n if state == "position" else f for n, f in zip(n_pos, full, strict=True)]
    radii = chance_radii(list(etas), dims, list(eps))
    return [
        ChanceSpec(form, state, int(n), int(d), float(eta), float(e), tuple(stages), int(f))
        for n, d, eta, e, f in zip(n_pos, dims, etas, radii, full, strict=True)
    ]


def stack_specs(stack: Any, config: Any | None = None, horizon: int | None = None) -> list[ChanceSpec]:
    """The chance specifications of a task stack (``stack.tasks``, ``stack.hcc``, ``stack.horizon``).

    For the metrics and recordings: the radius ``ε_i`` of level ``i`` is ``stack_specs(stack)[i].eps`` and the
    part of the task state it bounds is ``stack_specs(stack)[i].select(z)``.

    Args:
        stack: The task stack.
        config: ``[hcc]`` options to use instead of ``stack.hcc``.
        horizon: Horizon of the constrained stages (default ``stack.horizon``; a shrinking-horizon re-solve
            passes the remaining steps).
    """
    h = stack.hcc if config is None else config
    return specs(
        [t.eta for t in stack.tasks],
        [t.dim for t in stack.tasks],
        [t.eps for t in stack.tasks],
        h.chance,
        h.chance_state,
        chance_stages(stack.horizon if horizon is None else int(horizon), h.terminal_chance),
    )


def value(spec: ChanceSpec, cov: np.ndarray) -> float:
    """``λ_max(Φ Σ Φᵀ)`` (lmax, off) or ``tr(Φ Σ Φᵀ)`` (trace) of a task-state covariance ``Σ`` (2 n_i x 2 n_i)."""
    S = spec.selector @ cov @ spec.selector.T
    if spec.form == "trace":
        return float(np.trace(S))
    return float(np.linalg.eigvalsh(S)[-1]) if S.size else 0.0
