"""Affine chance bounds on single rows of the state with a fixed mean: joint position limits (issue 12 item 1).

Requirement, per bounded row ``y_τ = y_ref,τ + r δx_τ`` (a joint position, or any linear output of the state) at
stage ``τ``::

    P(lower ≤ y_τ ≤ upper) ≥ η

On the linear model ``y_τ`` is Gaussian with mean ``μ = y_ref + r E δx_τ`` and standard deviation ``σ``. As for the
torque limits (:mod:`hccbench.hcc.torque`, (T-1)), the constraint used is the conservative two-sided form

    z σ ≤ κ_i · min(upper − μ, μ − lower),      z = Φ^{-1}(1 − (1 − η)/2)                         (R-1)

which implies the requirement (each tail lies at least ``z σ`` from the mean; union bound), is possibly
asymmetric around the mean, and is convex once the mean is fixed: the per-stage formulations solve the mean
part first in closed form. ``κ_i`` is the share of the stochastic room level ``i`` may use
(:func:`hccbench.hcc.bounds.row_share`, the torque rule): every level imposes (R-1) on the total closed loop of
the levels solved so far, so a lower level preserves what a higher one met.

Formulations. The per-stage SDP (``hcc-sf``, :func:`hccbench.hcc.perstage.assembly.state_constraint_rows`) writes
(R-1) as one linear row in its covariance variable, ``r E Σ_τ Eᵀ rᵀ ≤ b²`` (``Σ^true ⪯ Σ`` makes it conservative);
the Riccati dual (``hcc-fast``, :func:`hccbench.hcc.perstage.dual.row_bounds`) as one 1 x 1 bound whose multiplier
adds ``λ hᵀh`` to the stage's state weight. Both check the exact closed loop with :func:`row_violation`. The
history formulation would add one second-order cone per row (as its torque rows): until then it refuses a
problem with rows (:func:`refuse`) rather than ignore them.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from hccbench.errors import UsageError
from hccbench.hcc.torque import z_two_sided

FORM = "two-sided conservative: z sigma <= kappa min(upper - mu, mu - lower), z = Phi^-1(1 - (1 - eta)/2)"


@dataclass(frozen=True)
class RowBound:
    """An affine chance bound (R-1) on one row of the state at one stage, with a fixed mean.

    ``P(lower ≤ y ≤ upper) ≥ η`` for ``y = ref + row · δx_τ``. A joint position limit is ``row = e_j`` (on ``q``),
    ``ref = q^d_{τ,j}`` and the URDF limits; torque limits are the same bound on input rows
    (:class:`hccbench.hcc.torque.TorqueLimits`, kept separate for bitwise reproduction of their reports).

    Attributes:
        on: ``"state"`` (the only kind a formulation imposes so far).
        stage: Stage ``τ`` (1..N: ``δx_0`` is data; a stage-0 row is only checked).
        row: (nx,) row map on ``δx``.
        ref: Reference value ``y_ref``.
        lower: Lower limit (−inf: none).
        upper: Upper limit (+inf: none).
        z: Quantile of the two-sided level.
        label: ``"joint:{j}:{τ}"`` (or any unique name; solver reports use it).
    """

    on: str
    stage: int
    row: np.ndarray
    ref: float
    lower: float
    upper: float
    z: float
    label: str

    def room(self, mean_dev: float) -> float:
        """``min(upper − μ, μ − lower)`` at the mean ``μ = ref + mean_dev`` (≤ 0: infeasible)."""
        mu = self.ref + mean_dev
        return float(min(self.upper - mu, mu - self.lower))

    def std_bound(self, mean_dev: float, kappa: float) -> float:
        """The largest standard deviation (R-1) allows at this mean: ``κ · room / z``."""
        return kappa * self.room(mean_dev) / self.z


def state_rows(
    rows: np.ndarray, lower: np.ndarray, upper: np.ndarray, eta: float, stages: Sequence[int],
    ref: np.ndarray | None = None, names: Sequence[str] | None = None,
) -> tuple[RowBound, ...]:  # fmt: skip
    """Bounds (R-1) on rows of the state at the given stages.

    Args:
        rows: (r, nx) row maps.
        lower: (r,) lower limits (−inf: none).
        upper: (r,) upper limits (+inf: none).
        eta: Level ``η`` of every row.
        stages: Stages to bound.
        ref: (N+1, r) reference values of the rows (default zero: the rows of a deviation model).
        names: Row names for the labels ``"{name}:{τ}"`` (default ``row{j}``).
    """
    R = np.atleast_2d(np.asarray(rows, dtype=float))
    lo, hi = np.asarray(lower, dtype=float).ravel(), np.asarray(upper, dtype=float).ravel()
    if lo.shape != (R.shape[0],) or hi.shape != (R.shape[0],):
        raise ValueError(f"lower/upper: expected {R.shape[0]} limits, got {lo.size} and {hi.size}")
    z = z_two_sided(eta)
    out = []
    for t in stages:
        for j in range(R.shape[0]):
            if not (np.isfinite(lo[j]) or np.isfinite(hi[j])):
                continue
            y0 = 0.0 if ref is None else float(ref[t, j])
            name = names[j] if names is not None else f"row{j}"
            out.append(RowBound("state", int(t), R[j].copy(), y0, float(lo[j]), float(hi[j]), z, f"{name}:{t}"))
    return tuple(out)


def joint_limit_rows(
    q_lower: np.ndarray, q_upper: np.ndarray, x_ref: np.ndarray, eta: float, stages: Sequence[int]
) -> tuple[RowBound, ...]:
    """Joint position limits ``q_lo ≤ q_j ≤ q_hi`` as state :class:`RowBound` s (labels ``joint:{j}:{τ}``).

    Args:
        q_lower: (n,) lower limits (−inf: none).
        q_upper: (n,) upper limits (+inf: none).
        x_ref: (N+1, 2n) reference states ``[q^d; q̇^d]``.
        eta: Level ``η``.
        stages: Stages to bound.
    """
    n = q_lower.shape[0]
    rows = np.eye(2 * n)[:n]
    return state_rows(rows, q_lower, q_upper, eta, stages, x_ref[:, :n], [f"joint:{j}" for j in range(n)])


def reference_violation(rows: Sequence[RowBound], mean_dx: np.ndarray, what: str = "") -> str:
    """One-line reason if a fixed mean ``ref + row·E δx_τ`` leaves no room (then (R-1) is infeasible), else "".

    Args:
        rows: The bounds.
        mean_dx: (N+1, nx) fixed mean deviation of the state.
        what: Prefix naming the level.
    """
    bad = [b for b in rows if b.room(float(b.row @ mean_dx[b.stage])) <= 0.0]
    if not bad:
        return ""
    b = bad[0]
    mu = b.ref + float(b.row @ mean_dx[b.stage])
    pre = f"{what}: " if what else ""
    return (
        f"{pre}row bound '{b.label}' infeasible: the mean {mu:.4g} is not inside [{b.lower:.4g}, {b.upper:.4g}] "
        f"({len(bad)} bound(s) in all)"
    )


def row_std(rows: Sequence[RowBound], cov_dx: np.ndarray) -> np.ndarray:
    """Standard deviations ``√(r Cov(δx_τ) rᵀ)`` of every bound's row (len(rows),)."""
    return np.sqrt(np.maximum([b.row @ cov_dx[b.stage] @ b.row for b in rows], 0.0))


def row_violation(rows: Sequence[RowBound], kappa: float, mean_dx: np.ndarray, cov_dx: np.ndarray) -> float:
    """Largest relative excess of ``z σ`` over ``κ · room`` (≤ 0 when (R-1) holds everywhere; −inf: no rows)."""
    if not rows:
        return -np.inf
    std = row_std(rows, cov_dx)
    room = np.array([kappa * b.room(float(b.row @ mean_dx[b.stage])) for b in rows])
    z = np.array([b.z for b in rows])
    return float(np.max(z * std / room - 1.0))


def report(rows: Sequence[RowBound], kappa: float, mean_dx: np.ndarray, cov_dx: np.ndarray) -> dict[str, Any]:
    """JSON-ready predictions of every bound: ``ratio`` = ``z σ / (κ room)`` (≤ 1 ⇔ (R-1) holds), the worst."""
    std = row_std(rows, cov_dx)
    ratio = [float(b.z * s / (kappa * b.room(float(b.row @ mean_dx[b.stage])))) for b, s in zip(rows, std, strict=True)]
    worst = int(np.argmax(ratio)) if ratio else 0
    return {
        "form": FORM,
        "kappa": kappa,
        "count": len(rows),
        "ratio_max": max(ratio, default=0.0),
        "ratio_max_at": rows[worst].label if rows else "",
        "kept": bool(max(ratio, default=0.0) <= 1.0 + 1e-6),
    }


def refuse(rows: Sequence[RowBound], formulation: str) -> None:
    """Raise if a formulation that does not impose row bounds gets a problem with some (never ignore a bound)."""
    if rows:
        raise UsageError(
            f"{formulation} does not impose state row bounds (joint limits, {len(rows)} given) yet: use a "
            "per-stage formulation (hcc-sf, hcc-fast; hccbench.hcc.api.solve)"
        )
