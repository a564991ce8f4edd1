"""Chi-distribution helpers for the chance constraints (docs/method.md section 4).

``H(ε) = P(‖z‖ ≤ ε)`` for ``z ~ N(0, I_d)`` is the CDF of the χ distribution with ``d`` degrees of freedom,
``H(ε) = P(d/2, ε²/2)`` (regularised lower incomplete gamma) = ``chi2.cdf(ε², d)``. The paper's (P-32) with
``m = d/2`` written through the Whittaker M function is cross-checked in the tests
(:func:`H_whittaker`, mpmath).
"""

from __future__ import annotations

import functools
import math

from scipy import stats


def H(eps: float, d: int) -> float:
    """``P(‖z‖ ≤ ε)``, ``z ~ N(0, I_d)`` (χ CDF)."""
    return float(stats.chi.cdf(eps, d))


def H_inv(eta: float, d: int) -> float:
    """``ε`` with ``H(ε) = η`` (χ quantile)."""
    if not 0.0 < eta < 1.0:
        raise ValueError(f"eta must be in (0, 1), got {eta}")
    return float(stats.chi.ppf(eta, d))


@functools.lru_cache(maxsize=256)
def chi2_quantile(eta: float, d: int) -> float:
    """``χ²_d(η)`` (cached: scipy's ppf costs ~0.3 ms and every level of every re-solve asks for the same few)."""
    return float(stats.chi2.ppf(eta, d))


def chance_radii(etas: list[float], dims: list[int], eps: list[float | None] | None = None) -> list[float]:
    """Nested radii ``ε_i = max(H^{-1}(η_i), ε_{i−1})`` (the paper's rule); explicit ``eps`` entries win.

    Args:
        etas: Chance levels per task.
        dims: Chance-constraint dimensions ``d_i`` per task.
        eps: Optional explicit radii (None entries use the rule).
    """
    out: list[float] = []
    prev = 0.0
    for i, (eta, d) in enumerate(zip(etas, dims, strict=True)):
        e = eps[i] if eps is not None and eps[i] is not None else max(H_inv(eta, d), prev)
        out.append(float(e))
        prev = float(e)
    return out


def lmax_bound(eps: float, eta: float, d: int) -> float:
    """``c = ε² / χ²_d(η)``: ``λ_max(Σ) ≤ c`` implies ``P(‖x − μ‖ ≤ ε) ≥ η`` (S-13)."""
    return eps**2 / chi2_quantile(eta, d)


def trace_bound(eps: float, eta: float) -> float:
    """Markov form: ``tr Σ ≤ (1 − η) ε²`` implies the chance constraint (cheaper, more conservative)."""
    return (1.0 - eta) * eps**2


def H_whittaker(eps: float, m: int) -> float:
    """The paper's closed form (P-32) for a task of dimension ``d = 2m``... with ``m`` the half-dimension.

    Uses the standard Whittaker function ``M_{κ,μ}(z) = e^{−z/2} z^{μ+1/2} M(μ−κ+½, 1+2μ, z)`` (mpmath
    ``whitm``) at ``z = −ε²/2`` with principal branches, as (P-32) prints it:
    ``H = ε^{2m} e^{−ε²/4} M_{(1−m)/2, m/2}(−ε²/2) / (2^{m−1}(m−1)! · 2m · (−ε²/2)^{(m+1)/2})``.
    It equals the χ CDF with ``2m`` degrees of freedom.
    """
    import mpmath

    z = mpmath.mpf(-(eps**2) / 2)
    num = mpmath.mpf(eps) ** (2 * m) * mpmath.e ** (-(eps**2) / 4) * mpmath.whitm((1 - m) / 2, m / 2, z)
    den = 2 ** (m - 1) * math.factorial(m - 1) * (2 * m) * mpmath.power(z, (m + 1) / mpmath.mpf(2))
    val = num / den
    return float(mpmath.re(val))
