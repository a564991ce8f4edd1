"""Tests of the back-end-neutral conic layer :mod:`hccbench.conic`.

- ``svec``/``smat`` round trips and the isometry ``svec(X)·svec(Y) = tr(XY)`` in both layouts (hypothesis);
- the two layouts against the literal orders of ecosystem.md section 3 and a brute-force search for the
  permutation between them; ``cone_row_permutation`` on interleaved cones;
- :func:`verify` on points whose residuals are known by hand;
- :func:`make_solver` errors (one line, valid names listed);
- dispatch of a custom back-end in the style of cvxpy's ``test_custom_solver``: a tiny :class:`SDPSolver`
  subclass raising a sentinel exception, called directly and through a real entry point registered by a
  temporary ``.dist-info`` on ``sys.path``; ``solve_and_verify`` must turn the exception into
  ``numerical_error`` with the message, and downgrade a wrong "optimal" point to ``inaccurate``.
"""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from hccbench import conic, registry
from hccbench.conic import (
    Cone,
    ConicProblem,
    SDPResult,
    SDPSolver,
    cone_row_permutation,
    psd_permutation,
    smat,
    solve_and_verify,
    svec,
    svec_order,
    verify,
)
from hccbench.errors import UnknownPluginError, UsageError

LAYOUTS = ("upper_col", "lower_col")


@st.composite
def symmetric(draw: st.DrawFn, n: int | None = None) -> np.ndarray:
    n = draw(st.integers(1, 7)) if n is None else n
    M = draw(arrays(np.float64, (n, n), elements=st.floats(-1e3, 1e3, allow_nan=False, width=64)))
    return (M + M.T) / 2


@st.composite
def symmetric_pair(draw: st.DrawFn) -> tuple[np.ndarray, np.ndarray]:
    n = draw(st.integers(1, 7))
    return draw(symmetric(n)), draw(symmetric(n))


# --- svec
@settings(deadline=None, max_examples=60)
@given(S=symmetric(), layout=st.sampled_from(LAYOUTS))
def test_svec_smat_round_trip(S: np.ndarray, layout: str) -> None:
    n = S.shape[0]
    v = svec(S, layout)  # type: ignore[arg-type]
    assert v.shape == (n * (n + 1) // 2,)
    np.testing.assert_allclose(smat(v, n, layout), S, rtol=1e-14, atol=1e-12)  # type: ignore[arg-type]
    np.testing.assert_allclose(svec(smat(v, n, layout), layout), v, rtol=1e-14, atol=1e-12)  # type: ignore[arg-type]
    # the √2 scaling makes svec an isometry from the Frobenius norm
    assert np.linalg.norm(v) == pytest.approx(np.linalg.norm(S), rel=1e-12, abs=1e-12)


@settings(deadline=None, max_examples=60)
@given(XY=symmetric_pair(), layout=st.sampled_from(LAYOUTS))
def test_svec_inner_product_is_trace(XY: tuple[np.ndarray, np.ndarray], layout: str) -> None:
    X, Y = XY
    lhs = svec(X, layout) @ svec(Y, layout)  # type: ignore[arg-type]
    assert lhs == pytest.approx(np.trace(X @ Y), rel=1e-10, abs=1e-9 * (1 + np.abs(X).max() * np.abs(Y).max()))


def test_layouts_are_the_documented_orders() -> None:
    # ecosystem.md 3: Clarabel (canonical) (0,0),(0,1),(1,1),(0,2),…; SCS (0,0),(1,0),(2,0),…,(1,1),…
    up = list(zip(*svec_order(3, "upper_col"), strict=True))
    lo = list(zip(*svec_order(3, "lower_col"), strict=True))
    assert up == [(0, 0), (0, 1), (1, 1), (0, 2), (1, 2), (2, 2)]
    assert lo == [(0, 0), (1, 0), (2, 0), (1, 1), (2, 1), (2, 2)]
    with pytest.raises(ValueError, match="unknown svec layout 'rowwise'"):
        svec_order(3, "rowwise")  # type: ignore[arg-type]


@pytest.mark.parametrize("n", range(1, 8))
@pytest.mark.parametrize("layout", LAYOUTS)
def test_psd_permutation_brute_force(n: int, layout: str) -> None:
    # label every unordered pair, list the labels in each layout by explicit loops, search positions
    label = {(min(i, j), max(i, j)): 10 * i + j for i in range(n) for j in range(n) if i <= j}
    canonical = [label[(i, j)] for j in range(n) for i in range(j + 1)]
    if layout == "upper_col":
        target = canonical
    else:
        target = [label[(j, i)] for j in range(n) for i in range(j, n)]
    brute = [canonical.index(t) for t in target]
    p = psd_permutation(n, layout)  # type: ignore[arg-type]
    assert list(p) == brute
    S = smat(np.arange(1.0, n * (n + 1) // 2 + 1), n)
    np.testing.assert_array_equal(svec(S, layout)[...], svec(S)[p])  # type: ignore[arg-type]


def test_cone_row_permutation_interleaved() -> None:
    cones = [Cone("zero", 2), Cone("psd", 3), Cone("nonneg", 1), Cone("soc", 3), Cone("psd", 2)]
    p = cone_row_permutation(cones, "lower_col")
    assert sorted(p) == list(range(15))
    assert list(p[:2]) == [0, 1] and list(p[8:12]) == [8, 9, 10, 11]  # non-PSD rows stay put
    assert list(p[2:8]) == list(2 + psd_permutation(3, "lower_col"))
    assert list(p[12:]) == list(12 + psd_permutation(2, "lower_col"))
    assert list(cone_row_permutation(cones, "upper_col")) == list(range(15))


# --- verify
def _identity_problem() -> ConicProblem:
    """s = b − Ax = x (A = −I, b = 0) over zero(2) × nonneg(2) × soc(3) × psd(2); P = I, offset 1."""
    cones = [Cone("zero", 2), Cone("nonneg", 2), Cone("soc", 3), Cone("psd", 2)]
    m = sum(k.rows for k in cones)
    c = np.arange(m, dtype=float)
    return ConicProblem(c=c, A=-sp.identity(m), b=np.zeros(m), cones=cones, P=sp.identity(m), offset=1.0)


def test_verify_known_points() -> None:
    prob = _identity_problem()
    good = np.concatenate([[0, 0], [0.5, 0], [5, 3, 4], svec(np.array([[2.0, 1], [1, 2]]))])
    v = verify(prob, good)
    assert v.eq_residual == 0 and v.nonneg_min == 0 and v.soc_min == pytest.approx(0, abs=1e-15)
    assert v.psd_min_eig == pytest.approx(1.0) and v.psd_min_eigs == pytest.approx([1.0])
    assert v.objective == pytest.approx(prob.c @ good + 0.5 * good @ good + 1.0)
    assert v.feasible(1e-12)

    bad = np.concatenate([[1e-3, -2e-3], [0.5, -0.25], [5, 4, 4], svec(np.array([[1.0, 2], [2, 1]]))])
    v = verify(prob, bad)
    assert v.eq_residual == pytest.approx(2e-3)
    assert v.nonneg_min == pytest.approx(-0.25)
    assert v.soc_min == pytest.approx(5 - np.sqrt(32))
    assert v.psd_min_eig == pytest.approx(-1.0)
    assert not v.feasible(0.1) and v.feasible(1.1)


def test_problem_shape_errors() -> None:
    with pytest.raises(ValueError, match="cones cover 3 rows, A has 2"):
        ConicProblem(c=np.zeros(1), A=sp.csc_matrix((2, 1)), b=np.zeros(2), cones=[Cone("psd", 2)])
    with pytest.raises(ValueError, match=r"P \(2, 2\), expected \(1, 1\)"):
        ConicProblem(c=np.zeros(1), A=sp.csc_matrix((1, 1)), b=np.zeros(1), cones=[Cone("zero", 1)], P=np.eye(2))


# --- make_solver
def test_make_solver_unknown_name() -> None:
    with pytest.raises(UnknownPluginError) as exc:
        conic.make_solver("clarbel")
    msg = str(exc.value)
    assert "\n" not in msg
    assert "solver 'clarbel' is not registered" in msg and "Did you mean 'clarabel'?" in msg
    for name in registry.names("solvers"):
        assert name in msg


def test_make_solver_unknown_cvxpy_option() -> None:
    from hccbench_solvers.cvxpy_ import sdp_solvers

    valid = sdp_solvers()
    assert {"CLARABEL", "SCS"} <= set(valid)
    for bad in ("NOSUCH", "SCIPY"):  # unknown, and installed but without PSD support
        with pytest.raises(UsageError) as exc:
            conic.make_solver(f"cvxpy:{bad}")
        msg = str(exc.value)
        assert "\n" not in msg and f"'{bad}'" in msg and ", ".join(valid) in msg
    assert conic.make_solver("cvxpy:scs").spec == "cvxpy:SCS"  # case-insensitive
    assert conic.make_solver("cvxpy").spec == "cvxpy:CLARABEL"  # the default option


def test_solve_and_verify_rejects_unknown_accuracy() -> None:
    with pytest.raises(UsageError, match="accuracy 'max' is not one of low, default, high"):
        solve_and_verify(SentinelBackend(), _identity_problem(), accuracy="max")


# --- custom back-end
class SentinelError(RuntimeError):
    pass


class SentinelBackend(SDPSolver):
    """Raises a sentinel in ``solve`` (a crashing third-party back-end)."""

    name = "sentinel"
    description = "test back-end that always raises"

    def solve(self, problem, accuracy="default", time_limit=None, warm_start=None):  # type: ignore[no-untyped-def]
        raise SentinelError(f"sentinel 8675309 on {problem.n_vars} variables\nsecond line")


class LiarBackend(SDPSolver):
    """Claims "optimal" for the infeasible point x = −1 (s = −1 in a nonneg cone)."""

    name = "liar"

    def solve(self, problem, accuracy="default", time_limit=None, warm_start=None):  # type: ignore[no-untyped-def]
        return SDPResult(conic.OPTIMAL, -np.ones(problem.n_vars), objective=0.0)


def _check_sentinel(res: SDPResult, spec: str) -> None:
    assert res.status == conic.NUMERICAL_ERROR
    assert res.x is None and res.verification is None
    assert res.message == "SentinelError: sentinel 8675309 on 10 variables"  # first line only
    assert res.backend == spec


def test_custom_backend_exception_is_a_status() -> None:
    _check_sentinel(solve_and_verify(SentinelBackend(), _identity_problem()), "sentinel")


def test_custom_backend_through_an_entry_point(tmp_path, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    dist = tmp_path / "hccbench_sentinel-0.1.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: hccbench-sentinel\nVersion: 0.1\n")
    (dist / "entry_points.txt").write_text(
        f"[hccbench.solvers]\nsentinel = {SentinelBackend.__module__}:SentinelBackend\n"
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setattr(registry, "_CACHE", {})  # nothing loaded here outlives the test
    assert "sentinel" in registry.names("solvers")
    row = {r.name: r for r in registry.info("solvers")}["sentinel"]
    assert row.usable and row.distribution == "hccbench-sentinel"
    solver = conic.make_solver("sentinel")
    assert isinstance(solver, SentinelBackend)
    _check_sentinel(solve_and_verify(solver, _identity_problem()), "sentinel")


class SlightlyOffBackend(SDPSolver):
    """Claims "optimal" for a point 1e-5 outside the nonneg cone."""

    name = "slightly_off"

    def solve(self, problem, accuracy="default", time_limit=None, warm_start=None):  # type: ignore[no-untyped-def]
        return SDPResult(conic.OPTIMAL, -1e-5 * np.ones(problem.n_vars))


def test_verify_tolerance_follows_the_accuracy_level() -> None:
    prob = ConicProblem(c=np.ones(1), A=-sp.identity(1), b=np.zeros(1), cones=[Cone("nonneg", 1)])
    assert SDPSolver.verify_tol == {"low": 1e-4, "default": 1e-6, "high": 1e-6}
    assert solve_and_verify(SlightlyOffBackend(), prob).status == conic.INACCURATE  # 1e-5 > 1e-6
    assert solve_and_verify(SlightlyOffBackend(), prob, accuracy="low").status == conic.OPTIMAL  # < 1e-4
    assert solve_and_verify(SlightlyOffBackend(), prob, tol=2e-5).status == conic.OPTIMAL  # explicit wins
    scaled = ConicProblem(
        c=np.ones(2),
        A=-sp.identity(2),
        b=np.array([0.0, 100.0]),
        cones=[Cone("nonneg", 1), Cone("nonneg", 1)],
    )
    # the tolerance is relative to max(1, |b|∞) = 100: a 1e-5 violation is within 1e-6·100
    assert solve_and_verify(SlightlyOffBackend(), scaled).status == conic.OPTIMAL


def test_wrong_optimal_point_is_downgraded() -> None:
    prob = ConicProblem(c=np.ones(1), A=-sp.identity(1), b=np.zeros(1), cones=[Cone("nonneg", 1)])
    res = solve_and_verify(LiarBackend(), prob)
    assert res.status == conic.INACCURATE and "independent check failed" in res.message
    assert res.verification is not None and res.verification.nonneg_min == -1.0
