"""Torque limits as input chance constraints (issue 7), shared by every HCC formulation.

Requirement, per stage ``τ`` and joint ``j`` with a finite bound ``u_max,j``::

    P(|u_{τ,j}| ≤ u_max,j) ≥ η          (η = stack.torque_eta, default 0.95)

On the linear model the total torque ``u_{τ,j} = u^d_{τ,j} + δu_{τ,j}`` is Gaussian with mean
``μ = u^d + E δu`` and standard deviation ``σ``. The constraint used is the **conservative two-sided** form

    |μ_{τ,j}| + z σ_{τ,j} ≤ u_max,j,      z = Φ^{-1}(1 − (1 − η)/2)   (1.96 for η = 0.95)          (T-1)

which implies the requirement: each tail beyond ``±u_max`` lies at least ``z σ`` from the mean, so each has
probability at most ``(1 − η)/2`` (union bound over the two tails). It is convex: ``σ`` is a norm of an affine
factor (history formulation: a second-order cone on the row ``e_jᵀ U_τ`` of the torque factor) or its square
is bounded by an affine upper bound of the torque variance with a fixed mean (per-stage formulation). The
exact two-sided probability ``Φ((u_max − μ)/σ) − Φ((−u_max − μ)/σ)`` is not concave in ``(μ, σ)`` and is
only *reported* (:func:`prob_within`); where ``|μ| ≫ σ`` (the limit active on one side) it is
``≈ 1 − (1 − η)/2``, i.e. (T-1) is conservative by about a factor 2 in the violation probability.

Levels. The constraint is charged to every level on the *total* torque of the levels solved so far (the higher
ones fixed), so that level ``i`` keeps (preserves) what the levels above it met. To keep the zero policy of a
lower level strictly inside what the level above left (docs/method.md 3.5, the same reason as the 0.95 margin of
the terminal and chance bounds), level ``i`` of ``m`` (0-based) imposes only the fraction
``κ_i = margin^{m−1−i}`` of the stochastic room (:func:`hccbench.hcc.bounds.row_share`): ``z σ ≤ κ_i (u_max − |μ|)``;
the last level uses ``κ = 1``, i.e. (T-1) exactly, and so does every level without preservation.

A stage whose mean torque (the reference torque plus the fixed higher-level means) already reaches the
bound, ``|μ| ≥ u_max``, is infeasible for every policy with ``σ > 0``: :func:`reference_violation` names the
joint and the stage.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy import stats

FORM = "two-sided conservative: |mu| + z sigma <= u_max, z = Phi^-1(1 - (1 - eta)/2)"


def z_two_sided(eta: float) -> float:
    """``z = Φ^{-1}(1 − (1 − η)/2)`` of (T-1) (1.95996 for ``η = 0.95``)."""
    if not 0.0 < eta < 1.0:
        raise ValueError(f"torque_eta must be in (0, 1), got {eta}")
    return float(stats.norm.ppf(1.0 - (1.0 - eta) / 2.0))


def prob_within(mu: np.ndarray, sigma: np.ndarray, u_max: np.ndarray) -> np.ndarray:
    """Exact Gaussian ``P(|u| ≤ u_max)`` for ``u ~ N(μ, σ²)`` (elementwise; ``σ = 0``: 1 or 0).

    ``Φ((u_max − μ)/σ) − Φ((−u_max − μ)/σ)``, computed with survival functions for accuracy near 1.
    """
    mu, sigma, u = np.broadcast_arrays(np.asarray(mu, float), np.asarray(sigma, float), np.asarray(u_max, float))
    out = np.where(np.abs(mu) <= u, 1.0, 0.0)
    pos = sigma > 0
    with np.errstate(divide="ignore", invalid="ignore"):
        hi = (u - mu) / np.where(pos, sigma, 1.0)
        lo = (-u - mu) / np.where(pos, sigma, 1.0)
        p = 1.0 - stats.norm.sf(hi) - stats.norm.cdf(lo)
    return np.where(pos, np.clip(p, 0.0, 1.0), out)


@dataclass(frozen=True)
class TorqueLimits:
    """The torque chance constraints of a scenario.

    Attributes:
        u_max: (n,) symmetric bounds (N·m); ``inf`` = no bound on that joint.
        u_ref: (N, n) reference torques ``u^d_τ`` of the linearisation.
        eta: Level ``η``.
    """

    u_max: np.ndarray
    u_ref: np.ndarray
    eta: float = 0.95

    @property
    def z(self) -> float:
        """The quantile of (T-1)."""
        return z_two_sided(self.eta)

    @property
    def joints(self) -> np.ndarray:
        """Indices of the bounded joints."""
        return np.flatnonzero(np.isfinite(self.u_max))

    def candidates(self) -> list[tuple[int, int]]:
        """Every constrained ``(τ, j)``."""
        return [(t, int(j)) for t in range(self.u_ref.shape[0]) for j in self.joints]

    def report(self, mean_dev: np.ndarray, std: np.ndarray) -> dict[str, Any]:
        """JSON-ready per-stage, per-joint predictions for torque deviations with mean ``mean_dev`` (N, n).

        Returns ``prob`` (N x n, exact ``P(|u| ≤ u_max)``; 1 on unbounded joints), ``ratio`` (N x n,
        ``(|μ| + zσ)/u_max``, ≤ 1 ⇔ (T-1) holds; 0 on unbounded joints), their extremes and where they sit.
        """
        mu = self.u_ref + mean_dev
        u = np.where(np.isfinite(self.u_max), self.u_max, np.inf)
        prob = prob_within(mu, std, np.broadcast_to(u, mu.shape))
        fin = np.isfinite(u)
        ratio = np.where(fin, (np.abs(mu) + self.z * std) / np.where(fin, u, 1.0), 0.0)
        t, j = np.unravel_index(int(np.argmin(prob)), prob.shape)
        tr, jr = np.unravel_index(int(np.argmax(ratio)), ratio.shape)
        return {
            "form": FORM,
            "eta": self.eta,
            "z": self.z,
            "u_max": [None if not np.isfinite(x) else float(x) for x in self.u_max],
            "prob": prob.tolist(),
            "prob_min": float(prob[t, j]),
            "prob_min_at": {"stage": int(t), "joint": int(j)},
            "ratio": ratio.tolist(),
            "ratio_max": float(ratio[tr, jr]),
            "ratio_max_at": {"stage": int(tr), "joint": int(jr)},
            "kept": bool(ratio.max(initial=0.0) <= 1.0 + 1e-6),
        }


def reference_violation(lim: TorqueLimits, mean_dev: np.ndarray | None = None, what: str = "") -> str:
    """One-line reason if a mean torque ``u^d + mean_dev`` reaches a bound (then (T-1) is infeasible), else "".

    Args:
        lim: The limits.
        mean_dev: (N, n) fixed mean torque deviation (the higher levels'), default zero.
        what: Prefix naming the task.
    """
    mu = lim.u_ref + (0.0 if mean_dev is None else mean_dev)
    over = np.abs(mu) >= lim.u_max[None, :]
    if not np.any(over):
        return ""
    t, j = (int(x) for x in np.argwhere(over)[0])
    src = "reference torque" if mean_dev is None else "mean torque (reference + higher levels)"
    pre = f"{what}: " if what else ""
    return (
        f"{pre}torque limit infeasible at joint {j}, stage {t}: the {src} |u| = {abs(mu[t, j]):.4g} N·m "
        f"reaches u_max = {lim.u_max[j]:.4g} N·m ({int(over.sum())} stage/joint pair(s) in all)"
    )
