"""Conformance suite run against every registered SDP back-end.

The back-ends are ``registry.names("solvers")`` (so a third-party back-end is tested as soon as it is
installed) plus the cvxpy options ``cvxpy:CLARABEL`` and ``cvxpy:SCS``; an unusable one (e.g. ``mosek``
without the package or a licence) is skipped with the registry's reason.

Canned problems, written by hand as :class:`ConicProblem` with closed-form optima:

- ``lp``: two nonneg blocks with a zero cone between them (SCS must regroup rows): optimum −4 at (3, 1, 1);
- ``soc``: min 3x₁ + 4x₂ over the lens ‖x‖ ≤ 1, ‖x − e₁‖ ≤ 1 (two SOCs, a nonneg row between): the second
  disc's minimiser e₁ − c/‖c‖ = (0.4, −0.8) lies in the first disc, so the optimum is c·e₁ − ‖c‖ = −2;
- ``lmax``: min t s.t. tI − C ⪰ 0 → λ_max(C) (dense C: every off-diagonal entry matters);
- ``lmin``: min tr(CX) s.t. tr X = 1, X ⪰ 0 → λ_min(C) at X = vvᵀ (the primal *matrix* is checked, so a
  mis-permuted x fails);
- ``two_blocks``: x = (t, svec X), PSD 3×3 (tI − C₁), zero row (tr X = 1), PSD 5×5 (X): optimum
  λ_max(C₁) + λ_min(C₂) with X = vvᵀ — two PSD sizes interleaved with another cone;
- ``qp``: ½xᵀPx + qᵀx with a singular P = LLᵀ (rank 3 of 4), one equality and inactive bounds: the KKT
  solution of the equality-constrained QP;
- ``infeasible_sdp`` (tr X = −1, X ⪰ 0) and ``infeasible_lp`` (x ≥ 1, x ≤ −1): status ``infeasible``.

Every optimal result is checked independently: objective and primal point against the closed form, the
primal cones with :func:`hccbench.conic.verify`, and — when the back-end returns duals — the KKT
conditions ``Px + c + Aᵀy = 0``, ``y ∈ K*`` and ``sᵀy = 0`` (a wrong dual permutation or sign breaks these).

Tolerances per back-end (:data:`TOL`, absolute, on data of unit scale): interior-point back-ends at
default accuracy (tol 1e-8) reach ~1e-9, so 1e-6 leaves margin; SCS at its default eps 1e-6
reaches ~1e-6 in residuals and objective, so 1e-4. A back-end not in the table gets the SCS tolerances.
Measured errors are printed with ``-s``.

Also per back-end: ``infeasible`` is a status (never an exception); a 1 µs time limit on a 40×40 max-cut
SDP gives ``time_limit``/``iteration_limit``; ``high`` accuracy ends closer to the optimum than ``low``
after at least as many iterations; a warm start from the solution (permuted x, y, s) needs < half the
iterations. Back-end specifics: SCS's row grouping and PSD layout, Clarabel's retry ladder, the MOSEK
licence check and ``hccbench list solvers``.
"""

from __future__ import annotations

import importlib.util
import json
from dataclasses import dataclass

import numpy as np
import pytest
import scipy.sparse as sp
from hccbench_solvers.clarabel_ import ClarabelBackend, retry_ladder
from hccbench_solvers.mosek_ import NO_LICENCE, MosekBackend, find_licence
from hccbench_solvers.scs_ import scs_row_permutation

from hccbench import cli, conic, registry
from hccbench.conic import Cone, ConicProblem, SDPResult, smat, solve_and_verify, svec
from hccbench.errors import UsageError


@dataclass(frozen=True)
class Tol:
    """Absolute tolerances of one back-end at default accuracy.

    Attributes:
        feas: Primal cone residuals (``verify``) and dual cone membership.
        obj: Objective and primal point against the closed form.
        kkt: Stationarity ``‖Px + c + Aᵀy‖∞`` and complementarity ``|sᵀy|``.
    """

    feas: float
    obj: float
    kkt: float


IPM = Tol(feas=1e-6, obj=1e-6, kkt=1e-6)
FIRST_ORDER = Tol(feas=1e-4, obj=1e-4, kkt=1e-4)
TOL: dict[str, Tol] = {
    "clarabel": IPM,
    "cvxpy": IPM,  # = cvxpy:CLARABEL
    "cvxpy:CLARABEL": IPM,
    "mosek": IPM,
    "scs": FIRST_ORDER,
    "cvxpy:SCS": FIRST_ORDER,
}
SPECS = sorted(set(registry.names("solvers")) | {"cvxpy:CLARABEL", "cvxpy:SCS"})


def tol_of(spec: str) -> Tol:
    return TOL.get(spec, FIRST_ORDER)


@pytest.fixture(scope="module", params=SPECS)
def backend(request: pytest.FixtureRequest) -> conic.SDPSolver:
    spec = request.param
    usable, reason = registry.availability(registry.load("solvers", spec.partition(":")[0]))
    if not usable:
        pytest.skip(f"{spec}: {reason}")
    try:
        return conic.make_solver(spec)
    except UsageError as exc:  # e.g. cvxpy:SCS where scs is missing
        pytest.skip(f"{spec}: {exc}")


# --- problems
@dataclass
class Canned:
    """A problem with its closed-form optimum (and optionally the optimal point)."""

    problem: ConicProblem
    optimum: float
    x: np.ndarray | None = None


def stack(blocks: list[tuple[Cone, np.ndarray, np.ndarray]], c: np.ndarray, **kw: object) -> ConicProblem:
    """``ConicProblem`` from ``[(cone, A_block, b_block), …]`` in row order."""
    A = sp.vstack([sp.csc_matrix(np.atleast_2d(a)) for _, a, _ in blocks]).tocsc()
    b = np.concatenate([np.atleast_1d(np.asarray(bb, dtype=float)) for _, _, bb in blocks])
    return ConicProblem(c=c, A=A, b=b, cones=[k for k, _, _ in blocks], **kw)  # type: ignore[arg-type]


def sym(n: int, seed: int) -> np.ndarray:
    """Dense symmetric matrix with well-separated extreme eigenvalues."""
    rng = np.random.default_rng(seed)
    Q, _ = np.linalg.qr(rng.standard_normal((n, n)))
    lam = np.linspace(-1.0, 2.0, n)
    return (Q * lam) @ Q.T


def lp() -> Canned:
    # min -x1 - 2x2 + x3  s.t. x1 + x2 <= 4, x1 + 3x2 <= 6, x3 = 1, x >= 0
    blocks = [
        (Cone("nonneg", 2), np.array([[1.0, 1.0, 0.0], [1.0, 3.0, 0.0]]), np.array([4.0, 6.0])),
        (Cone("zero", 1), np.array([[0.0, 0.0, 1.0]]), np.array([1.0])),
        (Cone("nonneg", 2), np.array([[-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]]), np.zeros(2)),
    ]
    return Canned(stack(blocks, np.array([-1.0, -2.0, 1.0]), name="lp"), -4.0, np.array([3.0, 1.0, 1.0]))


def soc() -> Canned:
    A = np.array([[0.0, 0.0], [-1.0, 0.0], [0.0, -1.0]])
    blocks = [
        (Cone("soc", 3), A, np.array([1.0, 0.0, 0.0])),  # ‖x‖ ≤ 1
        (Cone("nonneg", 1), np.array([[-1.0, 0.0]]), np.array([10.0])),  # x1 ≥ −10 (inactive)
        (Cone("soc", 3), A, np.array([1.0, -1.0, 0.0])),  # ‖x − e1‖ ≤ 1
    ]
    return Canned(stack(blocks, np.array([3.0, 4.0]), name="soc"), -2.0, np.array([0.4, -0.8]))


def lmax(n: int = 6, seed: int = 1) -> Canned:
    C = sym(n, seed)
    blocks = [(Cone("psd", n), -svec(np.eye(n))[:, None], -svec(C))]  # s = t·svec(I) − svec(C)
    lam = np.linalg.eigvalsh(C)[-1]
    return Canned(stack(blocks, np.array([1.0]), name="lmax"), float(lam), np.array([lam]))


def lmin(n: int = 8, seed: int = 2) -> Canned:
    C = sym(n, seed)
    t = n * (n + 1) // 2
    blocks = [
        (Cone("zero", 1), svec(np.eye(n))[None, :], np.array([1.0])),  # tr X = svec(I)·svec(X) = 1
        (Cone("psd", n), -np.eye(t), np.zeros(t)),  # s = svec(X)
    ]
    w, V = np.linalg.eigh(C)
    return Canned(stack(blocks, svec(C), name="lmin"), float(w[0]), svec(np.outer(V[:, 0], V[:, 0])))


def two_blocks() -> Canned:
    C1, C2 = sym(3, 3), sym(5, 4)
    t = 15
    nv = 1 + t
    A1 = np.zeros((6, nv))
    A1[:, 0] = -svec(np.eye(3))
    A2 = np.zeros((1, nv))
    A2[0, 1:] = svec(np.eye(5))
    A3 = np.zeros((t, nv))
    A3[:, 1:] = -np.eye(t)
    blocks = [
        (Cone("psd", 3), A1, -svec(C1)),
        (Cone("zero", 1), A2, np.array([1.0])),
        (Cone("psd", 5), A3, np.zeros(t)),
    ]
    c = np.concatenate([[1.0], svec(C2)])
    l1 = np.linalg.eigvalsh(C1)[-1]
    w, V = np.linalg.eigh(C2)
    x = np.concatenate([[l1], svec(np.outer(V[:, 0], V[:, 0]))])
    return Canned(stack(blocks, c, name="two_blocks"), float(l1 + w[0]), x)


def qp() -> Canned:
    rng = np.random.default_rng(5)
    L = rng.standard_normal((4, 3))
    P = L @ L.T  # singular, PSD
    q = rng.standard_normal(4)
    E = rng.standard_normal((1, 4))
    d = np.array([0.5])
    K = np.block([[P, E.T], [E, np.zeros((1, 1))]])
    x = np.linalg.solve(K, np.concatenate([-q, d]))[:4]
    assert np.abs(x).max() < 100.0  # the bounds below are inactive
    blocks = [
        (Cone("nonneg", 4), -np.eye(4), 100.0 * np.ones(4)),  # x ≥ −100
        (Cone("zero", 1), E, d),
    ]
    prob = stack(blocks, q, P=sp.csc_matrix(P), offset=0.25, name="qp")
    return Canned(prob, float(0.5 * x @ P @ x + q @ x + 0.25), x)


def infeasible_sdp() -> ConicProblem:
    t = 6
    blocks = [
        (Cone("zero", 1), svec(np.eye(3))[None, :], np.array([-1.0])),  # tr X = −1
        (Cone("psd", 3), -np.eye(t), np.zeros(t)),
    ]
    return stack(blocks, svec(np.eye(3)), name="infeasible_sdp")


def infeasible_lp() -> ConicProblem:
    blocks = [(Cone("nonneg", 2), np.array([[-1.0], [1.0]]), np.array([-1.0, -1.0]))]  # x ≥ 1, x ≤ −1
    return stack(blocks, np.array([1.0]), name="infeasible_lp")


def maxcut(n: int = 40, seed: int = 7) -> ConicProblem:
    """min tr(CX) s.t. diag X = 1, X ⪰ 0 (the 'larger SDP' of the time-limit test)."""
    C = sym(n, seed)
    t = n * (n + 1) // 2
    diag = np.zeros((n, t))
    pos = np.cumsum(np.arange(1, n + 1)) - 1  # canonical index of (j, j)
    diag[np.arange(n), pos] = 1.0
    blocks = [(Cone("zero", n), diag, np.ones(n)), (Cone("psd", n), -np.eye(t), np.zeros(t))]
    return stack(blocks, svec(C), name="maxcut")


def random_mixed(seed: int, quadratic: bool) -> ConicProblem:
    """Dense random problem over psd3 × zero2 × soc4 × nonneg3 × psd4 × psd2, strictly feasible both ways.

    ``b = Ax₀ + s₀`` with ``s₀ ∈ int K`` and ``c = −Aᵀy₀`` with ``y₀ ∈ int K*``: primal and dual are strictly
    feasible, so the optimum is attained and unique in value (no closed form: the back-ends must agree).
    """
    rng = np.random.default_rng(seed)
    cones = [
        Cone("psd", 3),
        Cone("zero", 2),
        Cone("soc", 4),
        Cone("nonneg", 3),
        Cone("psd", 4),
        Cone("psd", 2),
    ]

    def interior(k: Cone) -> np.ndarray:
        if k.kind == "zero":
            return np.zeros(k.dim)
        if k.kind == "nonneg":
            return rng.uniform(0.5, 1.5, k.dim)
        if k.kind == "soc":
            v = rng.standard_normal(k.dim - 1)
            return np.concatenate([[np.linalg.norm(v) + 0.5], v])
        M = rng.standard_normal((k.dim, k.dim))
        return svec(M @ M.T / k.dim + 0.5 * np.eye(k.dim))

    m = sum(k.rows for k in cones)
    nv = 8
    A = rng.standard_normal((m, nv))
    x0 = rng.standard_normal(nv)
    s0 = np.concatenate([interior(k) for k in cones])
    y0 = np.concatenate([interior(k) if k.kind != "zero" else rng.standard_normal(k.dim) for k in cones])
    L = rng.standard_normal((nv, 3))
    P = sp.csc_matrix(L @ L.T) if quadratic else None
    return ConicProblem(c=-A.T @ y0, A=sp.csc_matrix(A), b=A @ x0 + s0, cones=cones, P=P, name="random")


CANNED = {"lp": lp, "soc": soc, "lmax": lmax, "lmin": lmin, "two_blocks": two_blocks, "qp": qp}


# --- checks
def kkt_errors(problem: ConicProblem, x: np.ndarray, y: np.ndarray) -> tuple[float, float, float]:
    """``(‖Px + c + Aᵀy‖∞, dual cone violation, |sᵀy|)`` with ``s = b − Ax``."""
    grad = problem.c + problem.A.T @ y
    if problem.P is not None:
        grad = grad + problem.P @ x
    s = problem.b - problem.A @ x
    viol = 0.0
    off = 0
    for k in problem.cones:
        yk = y[off : off + k.rows]
        if k.kind == "nonneg":
            viol = max(viol, float(-yk.min()))
        elif k.kind == "soc":
            viol = max(viol, float(np.linalg.norm(yk[1:]) - yk[0]))
        elif k.kind == "psd":
            viol = max(viol, float(-np.linalg.eigvalsh(smat(yk, k.dim))[0]))
        off += k.rows
    return float(np.abs(grad).max()), viol, abs(float(s @ y))


def check_optimal(res: SDPResult, canned: Canned, tol: Tol) -> None:
    prob = canned.problem
    assert res.status == conic.OPTIMAL, (res.status, res.native_status, res.message)
    assert res.x is not None and res.x.shape == (prob.n_vars,)
    assert res.verification is not None and res.verification.feasible(tol.feas), res.verification.as_dict()
    assert res.verification.objective == pytest.approx(canned.optimum, abs=tol.obj)
    assert res.objective == pytest.approx(canned.optimum, abs=tol.obj)
    if canned.x is not None:
        np.testing.assert_allclose(res.x, canned.x, atol=20 * tol.obj)
    if res.y is not None:
        assert res.y.shape == (prob.n_rows,)
        stat, dual_viol, compl = kkt_errors(prob, res.x, res.y)
        assert stat <= tol.kkt and dual_viol <= tol.feas and compl <= tol.kkt, (stat, dual_viol, compl)
    assert res.setup_time >= 0.0 and res.solve_time >= 0.0


# --- tests
@pytest.mark.parametrize("name", list(CANNED))
def test_canned_optimum(backend: conic.SDPSolver, name: str) -> None:
    canned = CANNED[name]()
    tol = tol_of(backend.spec)
    # the back-end's own verify_tol must accept its default-accuracy optimum (no downgrade) ...
    res = solve_and_verify(backend, canned.problem)
    # ... and the point must meet this suite's tolerance
    check_optimal(res, canned, tol)
    assert res.backend == backend.spec and res.iterations >= 1
    print(
        f"\n{backend.spec:16s} {name:11s} obj err {abs(res.objective - canned.optimum):.1e} "
        f"iters {res.iterations:4d} setup {1e3 * res.setup_time:7.2f} ms solve {1e3 * res.solve_time:7.2f} ms"
    )


@pytest.mark.parametrize(("seed", "quadratic"), [(0, False), (1, False), (2, True)])
def test_random_mixed_cones_agree_with_reference(backend: conic.SDPSolver, seed: int, quadratic: bool) -> None:
    # reference: Clarabel at high accuracy; every back-end must also satisfy the KKT conditions itself
    prob = random_mixed(seed, quadratic)
    ref = solve_and_verify(ClarabelBackend(), prob, accuracy="high", tol=1e-8)
    assert ref.status == conic.OPTIMAL and ref.y is not None
    assert max(kkt_errors(prob, ref.x, ref.y)) <= 1e-7  # type: ignore[arg-type]
    tol = tol_of(backend.spec)
    res = solve_and_verify(backend, prob)
    check_optimal(res, Canned(prob, ref.objective), tol)


@pytest.mark.parametrize("make", [infeasible_sdp, infeasible_lp])
def test_infeasible_is_a_status(backend: conic.SDPSolver, make: object) -> None:
    prob = make()  # type: ignore[operator]
    res = backend.solve(prob)  # the raw back-end must not raise either
    assert res.status == conic.INFEASIBLE, (res.status, res.native_status, res.message)
    assert res.x is None
    assert solve_and_verify(backend, prob).status == conic.INFEASIBLE


def test_time_limit_is_a_status(backend: conic.SDPSolver) -> None:
    prob = maxcut()
    res = solve_and_verify(backend, prob, time_limit=1e-6)
    why = (res.status, res.native_status, res.message)
    assert res.status in (conic.TIME_LIMIT, conic.ITERATION_LIMIT), why
    # without the limit the same problem solves (so the status above really came from the limit)
    full = solve_and_verify(backend, prob)
    assert full.status == conic.OPTIMAL, (full.status, full.native_status, full.message)
    assert res.iterations < full.iterations


def _error(res: SDPResult, canned: Canned) -> float:
    """Objective error plus primal infeasibility of a result."""
    assert res.verification is not None
    v = res.verification
    infeas = max(v.eq_residual, -v.nonneg_min, -v.soc_min, -v.psd_min_eig, 0.0)
    return abs(v.objective - canned.optimum) + infeas


def test_accuracy_levels_order(backend: conic.SDPSolver) -> None:
    # lmin (n = 8): SCS needs 50 / 75 iterations at low / high (error 3e-4 / 1e-9), Clarabel 4 / 6
    # (6e-7 / 7e-11); on smaller problems SCS reaches 1e-9 at every level and nothing would be tested
    canned = lmin()
    runs = {lvl: solve_and_verify(backend, canned.problem, accuracy=lvl, tol=1.0) for lvl in ("low", "high")}
    for lvl, r in runs.items():
        assert r.status in (conic.OPTIMAL, conic.INACCURATE), (lvl, r.status, r.message)
    err = {lvl: _error(r, canned) for lvl, r in runs.items()}
    print(
        f"\n{backend.spec}: error low {err['low']:.1e} ({runs['low'].iterations} it), "
        f"high {err['high']:.1e} ({runs['high'].iterations} it)"
    )
    # the same deterministic iteration with a tighter stopping rule cannot stop earlier ...
    assert runs["high"].iterations >= runs["low"].iterations
    # ... and ends closer to the optimum (unless both are at rounding level)
    assert err["high"] < err["low"] or err["low"] < 1e-9, err
    assert err["high"] <= tol_of(backend.spec).obj


def test_unknown_accuracy_is_a_usage_error(backend: conic.SDPSolver) -> None:
    with pytest.raises(UsageError, match="accuracy 'ultra'.*low, default, high"):
        backend.solve(lp().problem, accuracy="ultra")


def test_warm_start_from_the_solution_is_faster(backend: conic.SDPSolver) -> None:
    if not backend.supports_warm_start:
        pytest.skip(f"{backend.spec} declares no warm start")
    canned = two_blocks()
    cold = solve_and_verify(backend, canned.problem)
    assert cold.status == conic.OPTIMAL and cold.x is not None and cold.y is not None
    warm = solve_and_verify(backend, canned.problem, warm_start={"x": cold.x, "y": cold.y})
    check_optimal(warm, canned, tol_of(backend.spec))
    # a correctly permuted (x, y, s = b − Ax) starts at the optimum; a mis-permuted y or s would not
    assert warm.iterations < cold.iterations / 2, (warm.iterations, cold.iterations)


def test_rejects_an_option() -> None:
    for name in ("clarabel", "scs"):
        with pytest.raises(UsageError, match=f"'{name}' takes no option"):
            conic.make_solver(f"{name}:FAST")


# --- back-end specifics
def test_scs_row_permutation_groups_cones_and_converts_psd() -> None:
    cones = [
        Cone("psd", 3),
        Cone("zero", 1),
        Cone("soc", 3),
        Cone("nonneg", 2),
        Cone("psd", 2),
        Cone("zero", 2),
    ]
    perm, cone = scs_row_permutation(cones)
    assert cone == {"z": 3, "l": 2, "q": [3], "s": [3, 2]}
    assert sorted(perm) == list(range(17))
    # canonical row offsets: psd3 0-5, zero 6, soc 7-9, nonneg 10-11, psd2 12-14, zero 15-16
    assert list(perm[:3]) == [6, 15, 16] and list(perm[3:5]) == [10, 11] and list(perm[5:8]) == [7, 8, 9]
    # SCS row k of a PSD block holds the canonical entry of the k-th lower-column-major pair
    S3, S2 = sym(3, 0), sym(2, 1)
    canon = np.concatenate([svec(S3), [0.0], np.zeros(3), np.zeros(2), svec(S2), np.zeros(2)])
    np.testing.assert_array_equal(canon[perm][8:14], svec(S3, "lower_col"))
    np.testing.assert_array_equal(canon[perm][14:], svec(S2, "lower_col"))


def test_clarabel_retry_ladder_steps() -> None:
    sdp, lp_ = lmin().problem, lp().problem
    no_eq = ("equilibrate_enable=False", {"equilibrate_enable": False})
    no_eq_reg = (
        "equilibrate_enable=False, static_regularization_constant=1e-07",
        {"equilibrate_enable": False, "static_regularization_constant": 1e-7},
    )
    no_chordal = ("chordal_decomposition_enable=False", {"chordal_decomposition_enable": False})
    assert retry_ladder(sdp, {}) == [no_eq, no_eq_reg, no_chordal]
    # no PSD cone: no chordal step; a setting the caller chose is never overridden
    assert retry_ladder(lp_, {}) == [no_eq, no_eq_reg]
    assert retry_ladder(sdp, {"chordal_decomposition_enable": False}) == [no_eq, no_eq_reg]
    assert retry_ladder(sdp, {"static_regularization_constant": 1e-6}) == [no_eq, no_chordal]
    assert retry_ladder(sdp, {"equilibrate_enable": False}) == [no_chordal]
    only_reg = [("static_regularization_constant=1e-07", {"static_regularization_constant": 1e-7})]
    assert retry_ladder(lp_, {"equilibrate_enable": False}) == only_reg


def test_clarabel_retry_ladder_is_recorded() -> None:
    # max_step_fraction = 1e-6 makes every attempt end in InsufficientProgress, so the whole ladder runs
    res = solve_and_verify(ClarabelBackend(max_step_fraction=1e-6), lmin().problem)
    assert res.native_status == "InsufficientProgress" and res.status == conic.INACCURATE
    assert res.message == (
        "retry ladder: InsufficientProgress [defaults] -> InsufficientProgress "
        "[equilibrate_enable=False] -> InsufficientProgress "
        "[equilibrate_enable=False, static_regularization_constant=1e-07] -> InsufficientProgress "
        "[chordal_decomposition_enable=False]"
    )
    single = ClarabelBackend(max_step_fraction=1e-6, chordal_decomposition_enable=False)._attempt(
        lmin().problem, "default", None, {}
    )[0]
    assert res.iterations == 4 * single.iterations  # summed over the four attempts
    assert res.x is not None and res.verification is not None


def test_mosek_availability_needs_a_licence_file(tmp_path, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    home = tmp_path / "home"
    home.mkdir()
    monkeypatch.setenv("HOME", str(home))
    monkeypatch.delenv("MOSEKLM_LICENSE_FILE", raising=False)
    assert NO_LICENCE == "no MOSEK licence file found (set MOSEKLM_LICENSE_FILE or put mosek.lic in ~/mosek)"
    assert MosekBackend.availability() == (False, NO_LICENCE)
    monkeypatch.setenv("MOSEKLM_LICENSE_FILE", str(tmp_path / "missing.lic"))
    assert MosekBackend.availability() == (False, NO_LICENCE)
    lic = tmp_path / "lic"
    lic.mkdir()
    (lic / "mosek.lic").write_text("placeholder\n")
    for value in (str(lic / "mosek.lic"), str(lic), f"{tmp_path / 'missing.lic'}:{lic}"):
        monkeypatch.setenv("MOSEKLM_LICENSE_FILE", value)
        assert MosekBackend.availability() == (True, ""), value
    monkeypatch.delenv("MOSEKLM_LICENSE_FILE")
    (home / "mosek").mkdir()
    (home / "mosek" / "mosek.lic").write_text("placeholder\n")
    assert MosekBackend.availability() == (True, "")


def test_list_solvers_shows_usability(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["list", "solvers", "--json"]) == 0
    rows = {r["name"]: r for r in json.loads(capsys.readouterr().out)}
    assert {"clarabel", "scs", "cvxpy", "mosek"} <= set(rows)
    for name in ("clarabel", "scs", "cvxpy"):
        assert rows[name]["usable"], rows[name]
    if importlib.util.find_spec("mosek") is None:
        assert not rows["mosek"]["usable"] and rows["mosek"]["reason"].startswith("missing module(s): mosek")
    elif find_licence() is None:
        assert not rows["mosek"]["usable"] and rows["mosek"]["reason"] == NO_LICENCE


def test_cvxpy_solver_error_is_numerical_error() -> None:
    # Clarabel's InsufficientProgress is cvxpy's solver_error, which cvxpy raises as SolverError
    res = conic.make_solver("cvxpy:CLARABEL", max_step_fraction=1e-6).solve(lmin().problem)
    assert res.status == conic.NUMERICAL_ERROR and res.x is None
    assert res.native_status == "SolverError" and res.message.startswith("SolverError: ")
    assert "\n" not in res.message
