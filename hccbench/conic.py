"""The back-end-neutral conic program and the SDP back-end interface.

Every HCC SDP is assembled once into a :class:`ConicProblem`::

    minimise   ½ xᵀ P x + cᵀ x + offset
    subject to s = b − A x ∈ K,   K = K_1 × … × K_p  (rows in cone order)

with cones ``zero`` (s = 0), ``nonneg`` (s ≥ 0), ``soc`` (s_0 ≥ ‖s_{1:}‖) and ``psd`` (an n x n symmetric
matrix ``S ⪰ 0`` stored as ``svec(S)``). **Canonical PSD layout:** the upper triangle in column-major order,
``(0,0), (0,1), (1,1), (0,2), (1,2), (2,2), …``, off-diagonal entries scaled by √2 (Clarabel's layout, so
that ``svec(X)·svec(Y) = tr(XY)``). Each back-end permutes to its own layout (SCS: lower triangle,
column-major), see :func:`svec_order`.

A back-end is a :class:`SDPSolver` subclass registered under ``hccbench.solvers``; hccbench verifies every
returned point independently (:func:`verify`).
"""

from __future__ import annotations

import abc
import time
from dataclasses import dataclass, field
from typing import Any, ClassVar, Literal

import numpy as np
import scipy.sparse as sp

from hccbench import registry
from hccbench.errors import UsageError

ConeKind = Literal["zero", "nonneg", "soc", "psd"]
Layout = Literal["upper_col", "lower_col"]  # svec orders, see svec_order

# Project-wide statuses every back-end maps its native codes to.
OPTIMAL = "optimal"
INACCURATE = "inaccurate"
INFEASIBLE = "infeasible"
UNBOUNDED = "unbounded"
ITERATION_LIMIT = "iteration_limit"
TIME_LIMIT = "time_limit"
NUMERICAL_ERROR = "numerical_error"
STATUSES: tuple[str, ...] = (
    OPTIMAL,
    INACCURATE,
    INFEASIBLE,
    UNBOUNDED,
    ITERATION_LIMIT,
    TIME_LIMIT,
    NUMERICAL_ERROR,
)
ACCURACY_LEVELS: tuple[str, ...] = ("low", "default", "high")
# Problem kinds the HCC formulations label their conic programs with (ConicProblem.kind).
HISTORY = "history"  # a history-formulation level SDP without preserved levels (level 1, cs-weighted)
HISTORY_PRESERVE = "history-preserve"  # a history level SDP that re-imposes higher levels' bounds (docs/method.md 3.5)
PER_STAGE = "per-stage"  # a per-stage covariance SDP (docs/method.md 11): many small dense cones
PROBLEM_KINDS: tuple[str, ...] = ("", HISTORY, HISTORY_PRESERVE, PER_STAGE)
# Statuses after which another attempt of the retry ladder may help (a point that is not acceptable, or none).
RETRYABLE: tuple[str, ...] = ("inaccurate", "iteration_limit", "numerical_error")


@dataclass(frozen=True)
class Cone:
    """One cone of the product ``K``.

    Attributes:
        kind: ``zero``, ``nonneg``, ``soc`` or ``psd``.
        dim: Number of rows for zero/nonneg/soc; the matrix size ``n`` for psd (rows ``n(n+1)/2``).
    """

    kind: ConeKind
    dim: int

    @property
    def rows(self) -> int:
        """Rows of ``A`` this cone occupies."""
        return self.dim * (self.dim + 1) // 2 if self.kind == "psd" else self.dim


@dataclass
class ConicProblem:
    """``min ½xᵀPx + cᵀx + offset  s.t.  b − Ax ∈ K`` (see module docstring for the PSD layout).

    Attributes:
        c: (nvar,) linear cost.
        A: (m, nvar) sparse constraint matrix (CSC).
        b: (m,) right-hand side.
        cones: Cones in row order; ``sum(c.rows) == m``.
        P: Optional (nvar, nvar) symmetric PSD sparse quadratic cost (full, not triangular).
        offset: Constant added to the objective.
        var_map: Named slices of ``x`` (e.g. ``{"L": slice(0, 4185)}``).
        name: Label for logs and failure reports.
        kind: What sort of problem it is (:data:`PROBLEM_KINDS`), so that a back-end can choose its first-attempt
            settings and retry ladder for it (``SDPSolver.first_settings``, ``SDPSolver.retry_ladder``).
    """

    c: np.ndarray
    A: sp.csc_matrix
    b: np.ndarray
    cones: list[Cone]
    P: sp.csc_matrix | None = None
    offset: float = 0.0
    var_map: dict[str, slice] = field(default_factory=dict)
    name: str = ""
    kind: str = ""

    def __post_init__(self) -> None:
        self.A = sp.csc_matrix(self.A)
        self.c = np.asarray(self.c, dtype=float).ravel()
        self.b = np.asarray(self.b, dtype=float).ravel()
        m, nvar = self.A.shape
        if self.c.shape[0] != nvar or self.b.shape[0] != m:
            raise ValueError(f"shape mismatch: A {self.A.shape}, c {self.c.shape}, b {self.b.shape}")
        if sum(k.rows for k in self.cones) != m:
            raise ValueError(f"cones cover {sum(k.rows for k in self.cones)} rows, A has {m}")
        if self.P is not None:
            self.P = sp.csc_matrix(self.P)
            if self.P.shape != (nvar, nvar):
                raise ValueError(f"shape mismatch: P {self.P.shape}, expected ({nvar}, {nvar})")

    @property
    def n_vars(self) -> int:
        """Number of variables."""
        return int(self.A.shape[1])

    @property
    def n_rows(self) -> int:
        """Number of constraint rows."""
        return int(self.A.shape[0])

    def sizes(self) -> dict[str, int]:
        """Problem size summary (variables, rows, nnz, largest PSD block, number of PSD cones)."""
        psd = [k.dim for k in self.cones if k.kind == "psd"]
        return {
            "n_vars": self.n_vars,
            "n_rows": self.n_rows,
            "nnz_A": int(self.A.nnz),
            "largest_psd": max(psd, default=0),
            "n_psd": len(psd),
            "n_soc": sum(1 for k in self.cones if k.kind == "soc"),
        }

    def objective(self, x: np.ndarray) -> float:
        """Objective value at ``x``."""
        val = float(self.c @ x) + self.offset
        if self.P is not None:
            val += 0.5 * float(x @ (self.P @ x))
        return val


def svec_order(n: int, layout: Layout = "upper_col") -> tuple[np.ndarray, np.ndarray]:
    """Row/column indices of ``svec`` entries of an n x n symmetric matrix in a given layout.

    Args:
        n: Matrix size.
        layout: ``"upper_col"`` (canonical, Clarabel: (0,0),(0,1),(1,1),(0,2),…) or ``"lower_col"``
            (SCS: (0,0),(1,0),(2,0),…,(1,1),…).

    Returns:
        ``(rows, cols)`` index arrays of length n(n+1)/2.
    """
    if layout == "upper_col":
        rows = [i for j in range(n) for i in range(j + 1)]
        cols = [j for j in range(n) for _ in range(j + 1)]
    elif layout == "lower_col":
        rows = [i for j in range(n) for i in range(j, n)]
        cols = [j for j in range(n) for _ in range(j, n)]
    else:
        raise ValueError(f"unknown svec layout '{layout}' (valid: upper_col, lower_col)")
    return np.asarray(rows), np.asarray(cols)


def svec(S: np.ndarray, layout: Layout = "upper_col") -> np.ndarray:
    """``svec`` of a symmetric matrix (off-diagonals × √2) in the given layout."""
    r, c = svec_order(S.shape[0], layout)
    scale = np.where(r == c, 1.0, np.sqrt(2.0))
    return S[r, c] * scale


def smat(v: np.ndarray, n: int, layout: Layout = "upper_col") -> np.ndarray:
    """Inverse of :func:`svec`."""
    r, c = svec_order(n, layout)
    scale = np.where(r == c, 1.0, 1.0 / np.sqrt(2.0))
    S = np.zeros((n, n))
    S[r, c] = v * scale
    S[c, r] = v * scale
    return S


def psd_permutation(n: int, layout: Layout) -> np.ndarray:
    """Permutation ``p`` with ``svec(S, layout) = svec(S, "upper_col")[p]``."""
    r0, c0 = svec_order(n, "upper_col")
    pos = {(min(i, j), max(i, j)): k for k, (i, j) in enumerate(zip(r0, c0, strict=True))}
    r1, c1 = svec_order(n, layout)
    return np.asarray([pos[(min(i, j), max(i, j))] for i, j in zip(r1, c1, strict=True)])


def cone_row_permutation(cones: list[Cone], layout: Layout) -> np.ndarray:
    """Row permutation of a whole problem that converts every PSD block to ``layout``."""
    perm = []
    off = 0
    for k in cones:
        if k.kind == "psd" and layout != "upper_col":
            perm.extend(off + psd_permutation(k.dim, layout))
        else:
            perm.extend(range(off, off + k.rows))
        off += k.rows
    return np.asarray(perm, dtype=int)


@dataclass
class Verification:
    """Independent check of a returned point.

    Attributes:
        eq_residual: ``max |b − Ax|`` over the zero cone rows.
        nonneg_min: Smallest slack over nonneg rows (≥ 0 when feasible).
        soc_min: Smallest ``s_0 − ‖s_{1:}‖`` over SOC cones.
        psd_min_eig: Smallest eigenvalue over all PSD cones (per cone in ``psd_min_eigs``).
        psd_min_eigs: Smallest eigenvalue of each PSD cone, in order.
        objective: Objective ``cᵀx + offset`` recomputed from the data, in the problem's units (the HCC formulations
            divide their costs by ``objective_scale`` / ``cost_scale``: multiply by it for cost units).
    """

    eq_residual: float
    nonneg_min: float
    soc_min: float
    psd_min_eig: float
    psd_min_eigs: list[float]
    objective: float

    def feasible(self, tol: float = 1e-6) -> bool:
        """Whether all residuals are within ``tol`` (absolute, cone-scaled)."""
        return self.eq_residual <= tol and self.nonneg_min >= -tol and self.soc_min >= -tol and self.psd_min_eig >= -tol

    def as_dict(self) -> dict[str, float]:
        """JSON-ready summary."""
        return {
            "eq_residual": self.eq_residual,
            "nonneg_min": self.nonneg_min,
            "soc_min": self.soc_min,
            "psd_min_eig": self.psd_min_eig,
            # c'x + offset recomputed at x, in the problem's own (scaled) units: a primal value, not a bound. Not
            # "objective_check": the history formulation's checks use that name for the exact cost J (cost units)
            "objective_scaled": self.objective,
        }


def verify(problem: ConicProblem, x: np.ndarray) -> Verification:
    """Recompute the slack ``s = b − Ax`` and check every cone at ``x`` (canonical layout)."""
    s = problem.b - problem.A @ x
    eq, nn, soc, eigs = 0.0, np.inf, np.inf, []
    off = 0
    for k in problem.cones:
        blk = s[off : off + k.rows]
        if k.kind == "zero":
            eq = max(eq, float(np.abs(blk).max(initial=0.0)))
        elif k.kind == "nonneg":
            nn = min(nn, float(blk.min(initial=np.inf)))
        elif k.kind == "soc":
            soc = min(soc, float(blk[0] - np.linalg.norm(blk[1:])))
        else:
            eigs.append(float(np.linalg.eigvalsh(smat(blk, k.dim))[0]))
        off += k.rows
    return Verification(
        eq_residual=eq,
        nonneg_min=float(nn) if np.isfinite(nn) else 0.0,
        soc_min=float(soc) if np.isfinite(soc) else 0.0,
        psd_min_eig=min(eigs, default=0.0),
        psd_min_eigs=eigs,
        objective=problem.objective(x),
    )


@dataclass
class SDPResult:
    """What a back-end returns.

    Attributes:
        status: One of :data:`STATUSES`.
        x: Primal point (None when none was produced).
        y: Dual point for the cone rows, canonical layout (None if unavailable).
        objective: Objective reported by the solver (including the offset), NaN if none.
        iterations: Solver iterations.
        setup_time: Seconds spent building the solver's own data (incl. cvxpy compilation).
        solve_time: Seconds inside the solver.
        native_status: The solver's own status string.
        backend: Back-end spec (e.g. ``"cvxpy:SCS"``).
        message: Extra information (error text).
        verification: Filled by :func:`solve_and_verify`.
        attempts: Every attempt of the retry ladder (settings, status, iterations, times), JSON-ready.
    """

    status: str
    x: np.ndarray | None
    y: np.ndarray | None = None
    objective: float = float("nan")
    iterations: int = 0
    setup_time: float = 0.0
    solve_time: float = 0.0
    native_status: str = ""
    backend: str = ""
    message: str = ""
    verification: Verification | None = None
    attempts: list[dict[str, Any]] = field(default_factory=list)

    def info(self) -> dict[str, Any]:
        """JSON-ready summary (no arrays)."""
        d: dict[str, Any] = {
            "status": self.status,
            "native_status": self.native_status,
            "objective": self.objective,
            "iterations": self.iterations,
            "setup_time": self.setup_time,
            "solve_time": self.solve_time,
            "backend": self.backend,
        }
        if self.message:
            d["message"] = self.message
        if self.verification is not None:
            d.update(self.verification.as_dict())
        return d


class SDPSolver(abc.ABC):
    """Base class of SDP back-end plugins (capabilities as class attributes, as cvxpy's solver layer).

    Class attributes:
        name: Registry name.
        description: One line.
        required_modules: Modules checked with ``find_spec`` (no import) to tell whether it is usable.
        psd_layout: The solver's own svec layout (``upper_col`` or ``lower_col``).
        supports_quadratic: Whether ``P`` is passed natively (else the back-end must reformulate).
        supports_warm_start: Whether :meth:`solve` uses ``warm_start``.
        status_map: Native status string -> project status.
        verify_tol: Accuracy level -> tolerance of the independent check in :func:`solve_and_verify`
            (× data scale): 10 × the feasibility tolerance the level asks of the solver, never below
            1e-6; a first-order back-end overrides it (SCS: 1e-3 / 1e-5 / 1e-6).
        first_settings: Problem kind (:data:`PROBLEM_KINDS`) -> native settings of the first attempt (the
            back-end's knowledge of what the HCC problems need; explicit settings of the instance win).

    Back-end knowledge lives in the back-end: its first-attempt settings per problem kind, its retry ladder
    (:meth:`retry_ladder`), and its status map. :func:`solve_and_verify` walks the ladder with one acceptance
    rule (:func:`acceptable`).
    """

    name: ClassVar[str] = ""
    description: ClassVar[str] = ""
    required_modules: ClassVar[tuple[str, ...]] = ()
    psd_layout: ClassVar[str] = "upper_col"
    supports_quadratic: ClassVar[bool] = True
    supports_warm_start: ClassVar[bool] = False
    status_map: ClassVar[dict[str, str]] = {}
    verify_tol: ClassVar[dict[str, float]] = {"low": 1e-4, "default": 1e-6, "high": 1e-6}
    first_settings: ClassVar[dict[str, dict[str, Any]]] = {}

    def __init__(self, option: str | None = None, **settings: Any):
        """Args: option: the part after ``:`` in a spec such as ``cvxpy:SCS``; settings: native overrides."""
        self.option = option
        self.settings = settings

    @property
    def spec(self) -> str:
        """The spec string of this instance (``name`` or ``name:option``)."""
        return f"{self.name}:{self.option}" if self.option else self.name

    def with_settings(self, **extra: Any) -> SDPSolver:
        """The same back-end with ``extra`` native settings added (the instance's explicit settings win)."""
        if not extra or all(k in self.settings for k in extra):
            return self
        return type(self)(self.option, **{**extra, **self.settings})

    def for_problem(self, problem: ConicProblem) -> SDPSolver:
        """The back-end with its first-attempt settings for the problem's kind (:attr:`first_settings`)."""
        return self.with_settings(**self.first_settings.get(problem.kind, {}))

    def retry_ladder(self, problem: ConicProblem) -> list[tuple[str, dict[str, Any]]]:
        """Setting changes tried, in order, after an attempt that is not acceptable: ``[(label, settings), …]``.

        Each entry's settings are added to this instance's (a setting the caller chose is never overridden).
        Default: none.
        """
        del problem
        return []

    @classmethod
    def availability(cls) -> tuple[bool, str]:
        """Extra usability checks beyond ``required_modules`` (e.g. a licence); default: usable."""
        return True, ""

    def version(self) -> str:
        """Version string of the underlying solver."""
        return ""

    @abc.abstractmethod
    def solve(
        self,
        problem: ConicProblem,
        accuracy: str = "default",
        time_limit: float | None = None,
        warm_start: dict[str, np.ndarray] | None = None,
    ) -> SDPResult:
        """Solve a conic problem; never raises for solver failures (returns a status instead).

        Args:
            problem: The conic program (canonical layout).
            accuracy: One of :data:`ACCURACY_LEVELS`.
            time_limit: Seconds (None: no limit).
            warm_start: Optional ``{"x": ..., "y": ..., "s": ...}`` (canonical layout).
        """


def make_solver(spec: str, **settings: Any) -> SDPSolver:
    """Instantiate a back-end from a spec such as ``clarabel`` or ``cvxpy:SCS``.

    Raises:
        UnknownPluginError: Unknown back-end name.
    """
    name, _, option = spec.partition(":")
    cls = registry.load("solvers", name)
    return cls(option or None, **settings)


def acceptable(res: SDPResult, problem: ConicProblem, tol: float | None) -> bool:
    """The one acceptance rule of a back-end result.

    A verified optimum, or (``tol`` given) a point whose cone residuals are within ``tol`` times the data scale
    (an ``inaccurate`` point the caller's own exact checks may still accept).
    """
    if res.status == OPTIMAL:
        return True
    if tol is None or res.x is None or res.verification is None:
        return False
    return res.verification.feasible(tol * max(1.0, float(np.abs(problem.b).max(initial=0.0))))


def _attempt(
    solver: SDPSolver,
    problem: ConicProblem,
    accuracy: str,
    time_limit: float | None,
    warm_start: dict[str, np.ndarray] | None,
    tol: float,
) -> SDPResult:
    """One solve, any back-end exception caught as ``numerical_error``, the returned point verified."""
    t0 = time.perf_counter()
    try:
        res = solver.solve(problem, accuracy=accuracy, time_limit=time_limit, warm_start=warm_start)
    except Exception as exc:  # noqa: BLE001 - a back-end crash is a recorded status
        res = SDPResult(
            NUMERICAL_ERROR,
            None,
            backend=solver.spec,
            message=f"{type(exc).__name__}: {exc}".splitlines()[0],
            solve_time=time.perf_counter() - t0,
        )
    res.backend = res.backend or solver.spec
    if res.x is not None and np.all(np.isfinite(res.x)):
        res.verification = verify(problem, res.x)
        scale = max(1.0, float(np.abs(problem.b).max(initial=0.0)))
        if res.status == OPTIMAL and not res.verification.feasible(tol * scale):
            res.status = INACCURATE
            res.message = (res.message + " " if res.message else "") + "independent check failed"
    return res


_RANK = {OPTIMAL: 0, INFEASIBLE: 0, UNBOUNDED: 0, INACCURATE: 1, TIME_LIMIT: 2, ITERATION_LIMIT: 2, NUMERICAL_ERROR: 3}


def solve_and_verify(
    solver: SDPSolver,
    problem: ConicProblem,
    accuracy: str = "default",
    time_limit: float | None = None,
    warm_start: dict[str, np.ndarray] | None = None,
    tol: float | None = None,
    accept_tol: float | None = None,
) -> SDPResult:
    """Solve with the back-end's first-attempt settings, walk its retry ladder until the result is acceptable.

    The first attempt uses :meth:`SDPSolver.for_problem`; while the result is not :func:`acceptable` (with
    ``accept_tol``) and its status is one of :data:`RETRYABLE`, the next step of :meth:`SDPSolver.retry_ladder`
    is tried (each gets the time that is left; the best result by status is returned, with iterations and
    times summed over the attempts and the message recording the ladder). Any back-end exception becomes
    ``numerical_error``. Every returned point is verified: an "optimal" status whose point fails the
    independent check (``tol``, scaled by the data) is downgraded to ``inaccurate``; ``tol=None`` takes the
    back-end's ``verify_tol[accuracy]`` (1e-6 at the default level for interior-point back-ends).

    Raises:
        UsageError: ``accuracy`` is not one of :data:`ACCURACY_LEVELS` (a user error, not a solver status).
    """
    if accuracy not in ACCURACY_LEVELS:
        raise UsageError(f"accuracy '{accuracy}' is not one of {', '.join(ACCURACY_LEVELS)}")
    if tol is None:
        tol = float(solver.verify_tol.get(accuracy, 1e-6))
    t_start = time.perf_counter()
    first_extra = solver.first_settings.get(problem.kind, {})
    first = solver.with_settings(**first_extra)
    steps: list[tuple[str, SDPSolver]] = [("defaults", first)]  # a ladder step may override the first attempt's
    steps += [(lab, solver.with_settings(**{**first_extra, **ex})) for lab, ex in first.retry_ladder(problem)]
    best: SDPResult | None = None
    log: list[str] = []
    attempts: list[dict[str, Any]] = []
    iters, setup, solve = 0, 0.0, 0.0
    for k, (label, s) in enumerate(steps):
        left = time_limit if time_limit is None or k == 0 else time_limit - (time.perf_counter() - t_start)
        if left is not None and left <= 0:
            log.append("time limit reached, ladder stopped")
            break
        res = _attempt(s, problem, accuracy, left, warm_start if k == 0 else None, tol)
        attempts.append({"settings": {k2: v for k2, v in s.settings.items()}, **res.info()})
        log.append(f"{res.native_status or res.status} [{label}]")
        iters, setup, solve = iters + res.iterations, setup + res.setup_time, solve + res.solve_time
        if best is None or _RANK[res.status] < _RANK[best.status]:
            best = res
        if acceptable(res, problem, accept_tol) or res.status not in RETRYABLE:
            best = res if acceptable(res, problem, accept_tol) else best
            break
    assert best is not None
    if len(attempts) > 1:
        best.iterations, best.setup_time, best.solve_time = iters, setup, solve
        best.message = "retry ladder: " + " -> ".join(log)
    best.attempts = attempts
    return best
