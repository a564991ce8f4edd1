"""Chi-distribution helpers of the chance constraints (docs/method.md section 4, erratum E14)."""

from __future__ import annotations

import math

import mpmath
import numpy as np
import pytest
from scipy import special, stats

from hccbench.hcc import chi
from hccbench.hcc.chance import stack_specs
from hccbench.taskfile import resolve_task

EPS = [0.5, 1.0, 1.7, 2.5, 3.0, 3.644]


def whittaker_real(eps: float, m: int) -> float:
    """Real closed form of docs/method.md §4, x = ε²/2.

    ``H = x^{(m−1)/2} e^{−x/2} M_{(m−1)/2, m/2}(x) / (m (m−1)!)``.
    """
    x = mpmath.mpf(eps) ** 2 / 2
    val = (
        x ** ((m - 1) / mpmath.mpf(2))
        * mpmath.e ** (-x / 2)
        * mpmath.whitm((m - 1) / mpmath.mpf(2), m / mpmath.mpf(2), x)
    )
    return float(val / (m * math.factorial(m - 1)))


@pytest.mark.parametrize("m", [1, 2, 3])
@pytest.mark.parametrize("eps", EPS)
def test_paper_whittaker_form_equals_chi_cdf(m: int, eps: float) -> None:
    # (P-32) with the standard Whittaker M and principal branches = chi CDF with 2m degrees of freedom
    assert chi.H_whittaker(eps, m) == pytest.approx(chi.H(eps, 2 * m), abs=1e-12)
    assert whittaker_real(eps, m) == pytest.approx(chi.H(eps, 2 * m), abs=1e-12)
    # the defining integral of (P-32)
    integral = mpmath.quad(lambda y: y ** (2 * m - 1) * mpmath.e ** (-(y**2) / 2), [0, eps])
    assert float(integral / (2 ** (m - 1) * math.factorial(m - 1))) == pytest.approx(chi.H(eps, 2 * m), abs=1e-12)


@pytest.mark.parametrize("d", [1, 2, 3, 4, 6, 7])
def test_H_is_chi2_cdf_of_eps_squared(d: int) -> None:
    for eps in EPS:
        assert chi.H(eps, d) == pytest.approx(stats.chi2.cdf(eps**2, d), abs=1e-13)
        assert chi.H(eps, d) == pytest.approx(special.gammainc(d / 2, eps**2 / 2), abs=1e-13)


@pytest.mark.parametrize("d", [1, 2, 4, 6])
@pytest.mark.parametrize("eta", [0.5, 0.9, 0.99, 0.999])
def test_H_inv_inverts_H(d: int, eta: float) -> None:
    eps = chi.H_inv(eta, d)
    assert chi.H(eps, d) == pytest.approx(eta, abs=1e-12)
    assert eps**2 == pytest.approx(chi.chi2_quantile(eta, d), rel=1e-12)


def test_H_inv_rejects_bad_eta() -> None:
    for bad in (0.0, 1.0, -0.1, 1.5):
        with pytest.raises(ValueError, match="eta"):
            chi.H_inv(bad, 2)


def test_nested_eps_rule() -> None:
    # ε_i = max(H^{-1}(η_i), ε_{i-1}): dimension 4 then 2 at the same η keeps the larger radius
    e = chi.chance_radii([0.99, 0.99], [4, 2])
    assert e[0] == pytest.approx(stats.chi.ppf(0.99, 4), rel=1e-12)
    assert e[1] == e[0]
    # a higher level on a lower task raises the radius
    e = chi.chance_radii([0.9, 0.999], [2, 2])
    assert e[1] == pytest.approx(stats.chi.ppf(0.999, 2)) and e[1] > e[0]
    # explicit radii win, and the rule continues from them
    e = chi.chance_radii([0.99, 0.99, 0.99], [2, 2, 2], [10.0, None, None])
    assert e == [10.0, 10.0, 10.0]
    assert np.all(np.diff(chi.chance_radii([0.95, 0.5, 0.99, 0.9], [6, 4, 2, 2])) >= 0)


def test_bounds_imply_the_chance_constraint() -> None:
    # λ_max(Σ) <= c => P(‖x − μ‖ <= ε) >= η, with equality for isotropic Σ
    for d in (2, 4):
        eps, eta = 1.3, 0.95
        c = chi.lmax_bound(eps, eta, d)
        assert stats.chi2.cdf(eps**2 / c, d) == pytest.approx(eta, abs=1e-12)
        # Markov form: P(‖x−μ‖ > ε) <= tr Σ / ε²
        assert chi.trace_bound(eps, eta) / eps**2 == pytest.approx(1 - eta)


def test_paper_scenario_bounds() -> None:
    # docs/method.md §8: ε = 3.644, 3.644 and c = 1.0 (task 1, d = 4), 1.44 (task 2, d = 2)
    stack = resolve_task("dipc_paper")
    ch = stack_specs(stack)
    assert [c.dim for c in ch] == [4, 2]
    assert ch[0].eps == pytest.approx(3.644, abs=1e-3) and ch[1].eps == ch[0].eps
    assert ch[0].bound == pytest.approx(1.0, abs=1e-12)  # c_1 = 1 exactly: ε_1² = χ²_4(η)
    assert ch[1].bound == pytest.approx(ch[0].eps ** 2 / stats.chi2.ppf(0.99, 2), rel=1e-12)
    assert ch[1].bound == pytest.approx(1.44, abs=5e-3)
    assert ch[0].stages == tuple(range(1, stack.horizon))  # 1..N−1 (docs/method.md 8.1)
    # positions only: d = 2, 1
    pos = stack_specs(stack, stack.hcc.replace(chance_state="position"))
    assert [c.dim for c in pos] == [2, 1]
    assert pos[0].bound == pytest.approx(1.0, abs=1e-12)
    assert pos[0].select(np.arange(4.0)).tolist() == [0.0, 1.0]  # the position part of the task state
    # Markov/trace: (1 − η) ε²
    tr = stack_specs(stack, stack.hcc.replace(chance="trace"))
    assert tr[0].bound == pytest.approx(0.01 * stats.chi2.ppf(0.99, 4), rel=1e-12)
    # with terminal_chance the stage N is constrained too
    assert stack_specs(stack, stack.hcc.replace(terminal_chance=True))[0].stages[-1] == stack.horizon
