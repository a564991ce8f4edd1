"""The bounds a priority level imposes, with their margins, in one place (docs/method.md 3.4-3.5, §4, issue 7).

Level ``i`` of a :class:`~hccbench.hcc.model.Problem` imposes, on its own closed loop and (when preserving) on the
closed loop of every higher level ``k < i``:

* **terminal** (S-11): ``S^pos G_{k,N} Σ_N G_{k,N}ᵀ S^posᵀ ⪯ f · Σ^d_k``;
* **chance** (S-12)/(S-13): ``λ_max(Φ G_{k,τ} Σ_τ G_{k,τ}ᵀ Φᵀ) ≤ f · c_k`` (or the trace form) at every constrained
  stage ``τ`` of level ``k``;
* **rows** (T-1): affine chance constraints on single rows with a fixed mean, ``|μ| + z σ ≤ κ_i · room``: the torque
  limits (input rows of the total torque of levels ``1..i``) and, built the same way, joint position limits
  (state rows, two-sided and possibly asymmetric around the mean: :class:`~hccbench.hcc.rows.RowBound` in
  :attr:`Problem.rows <hccbench.hcc.model.Problem.rows>`, :mod:`hccbench.hcc.rows`).

The factor ``f`` is the margin rule of docs/method.md 3.5: a level's *own* bounds are tightened (``f =
terminal_factor = margin``, ``f = chance_factor = chance_margin`` when preserving) so that the zero policy of every
lower level is strictly inside what it must preserve, and the preserved higher bounds are imposed as they are
(``f = 1``). The row bounds share the stochastic room ``u_max − |μ|`` among the levels: level ``i`` of ``m``
(0-based) may use ``κ_i = chance_factor^{m−1−i}`` of it (:func:`row_share`), the last level all of it.

Every formulation asks :func:`level_bounds` (and :func:`row_share`) and writes the result in its own terms: an LMI
of the history SDP (:mod:`hccbench.hcc.history.assembly`), an LMI of the per-stage SDP
(:mod:`hccbench.hcc.perstage.assembly`) or a multiplier of the Riccati dual (:mod:`hccbench.hcc.perstage.dual`). A
new bound kind is a new dataclass here and one translation per formulation; a joint limit is a :class:`RowBound`
with a state row instead of an input row (imposed by the per-stage SDP; the other formulations refuse rows
until they translate them, :func:`hccbench.hcc.rows.refuse`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hccbench.hcc.model import Problem
from hccbench.hcc.rows import RowBound

__all__ = ["CovBound", "RowBound", "level_bounds", "row_share"]


@dataclass(frozen=True)
class CovBound:
    """An upper bound on the covariance of a selected part of one level's task state at one stage.

    ``rows · Cov(δx_{k,τ}) · rowsᵀ ⪯ bound`` (``form = "psd"``) or ``tr(…) ≤ bound`` (``form = "trace"``), with
    ``δx_{k,τ} = G_{k,τ} δx_τ``.

    Attributes:
        kind: ``"terminal"`` or ``"chance"``.
        level: The level ``k`` the bound belongs to.
        stage: Stage ``τ``.
        form: ``"psd"`` or ``"trace"``.
        rows: (r, d_k) selector of the task state (``S^pos`` or ``Φ``).
        bound: (r, r) matrix (terminal: ``f Σ^d``; chance, psd: scalar ``f c`` times the identity is implied)
            or the scalar ``f c``.
        factor: The margin ``f`` applied (1 for a preserved or real bound).
        name: The level's name.
    """

    kind: str
    level: int
    stage: int
    form: str
    rows: np.ndarray
    bound: np.ndarray | float
    factor: float
    name: str

    @property
    def label(self) -> str:
        """``term:{name}`` or ``chance:{name}:{τ}`` (the labels of solver reports)."""
        return f"term:{self.name}" if self.kind == "terminal" else f"chance:{self.name}:{self.stage}"

    def describe(self) -> str:
        """The bound in words, naming its margin, e.g. ``0.95 x Sigma^d`` or ``c`` (issue 14 item 6)."""
        base = "Sigma^d" if self.kind == "terminal" else "c"
        return base if self.factor == 1.0 else f"{self.factor:g} x {base}"


def level_bounds(problem: Problem, i: int, backoff: float = 0.0, margins: bool = True) -> list[CovBound]:
    """Every covariance bound level ``i`` imposes: terminal bounds first, then chance bounds, level by level.

    Args:
        problem: The problem.
        i: Level (0-based).
        backoff: Relative tightening of every bound, ``bound · (1 − backoff)`` (numerical back-off of the
            per-stage formulations).
        margins: Apply the own-level factors (False: the real bounds, for checks).

    Returns:
        Terminal bounds of the constrained levels (:meth:`~hccbench.hcc.model.Problem.constrained`), then their
        chance bounds at every constrained stage (none when the chance form is ``"off"``).
    """
    N = problem.N
    ks = problem.constrained(i)
    out: list[CovBound] = []
    for k in ks:
        lv = problem.levels[k]
        f = problem.terminal_factor if (k == i and margins) else 1.0
        out.append(CovBound("terminal", k, N, "psd", lv.Spos, lv.sigma_d * f * (1.0 - backoff), f, lv.name))
    for k in ks:
        lv = problem.levels[k]
        ch = lv.chance
        if not ch.on:
            continue
        f = problem.chance_factor if (k == i and margins) else 1.0
        form = "trace" if ch.form == "trace" else "psd"
        c = ch.bound * f * (1.0 - backoff)
        out += [CovBound("chance", k, t, form, ch.selector, c, f, lv.name) for t in ch.stages]
    return out


def row_share(problem: Problem, i: int) -> float:
    """``κ_i = chance_factor^{m−1−i}``: the share of the stochastic room of a row bound level ``i`` may use."""
    return float(problem.chance_factor) ** max(0, problem.m - 1 - i)
