"""Clarabel (interior point, direct API) back-end.

Clarabel solves ``min ½xᵀPx + cᵀx  s.t.  Ax + s = b, s ∈ K`` with ``P`` passed as its upper triangle; its
PSD layout (``PSDTriangleConeT``: upper triangle, column-major, off-diagonals × √2) is hccbench's canonical
one, so rows and duals pass through unpermuted. The dual ``z`` satisfies ``Px + c + Aᵀz = 0``, ``z ∈ K*``.

Accuracy levels (:data:`ACCURACY`) set ``tol_gap_abs = tol_gap_rel`` and ``tol_feas``:

=========  ============  ========
level      gap abs/rel   feas
=========  ============  ========
low        1e-5          1e-5
default    1e-8          1e-8      (Clarabel's own defaults)
high       1e-10         1e-10
=========  ============  ========

**What Clarabel needs on the HCC problems** lives here, in one place (``ConicProblem.kind``):

* first attempt (:attr:`ClarabelBackend.first_settings`): on a preserve-constrained history SDP (levels i ≥ 2)
  ``equilibrate_enable = False`` (docs/method-notes.md item 5: its failures are in the equilibration; measured on
  the DIPC paper scenario, N = 30, chance on: about 2.5 s CPU less for level 2, objectives equal to 1e-6); on a
  per-stage SDP ``chordal_decomposition_enable = False`` (its cones are small and dense: chordal decomposition
  has nothing to gain and was measured to stall at "AlmostSolved" on the DIPC, 30 iterations vs 27 to "Solved").
* **retry ladder** (:meth:`ClarabelBackend.retry_ladder`, docs/method.md sections 10-11, measured on the HCC
  SDPs), tried in order after an attempt that is not acceptable (each step on its own, skipping settings the
  caller or the first attempt chose):

  1. ``equilibrate_enable = False``: Clarabel's equilibration failed on the preserve-constrained task-2 HCC SDP
     of the paper scenario with chance constraints (NumericalError / InsufficientProgress); without it every
     captured instance solved in 0.1-10 s;
  2. ``equilibrate_enable = False`` with ``static_regularization_constant = 1e-7`` (default 1e-8;
     docs/method.md §11);
  3. ``chordal_decomposition_enable = False`` (only with a PSD cone): docs/method.md §10's remedy, which works
     but needed more than 7 GB on the N = 30 chance-constrained task 2, hence last;
  4. per-stage SDPs only: ``static_regularization_constant = 1e-7`` with the first attempt's chordal setting,
     then with chordal decomposition on (the per-stage formulation's retries, docs/method.md §11).

:func:`hccbench.conic.solve_and_verify` walks the ladder (one ladder: the formulations add none) and returns
the best attempt; iterations and solve times are summed and the message records the ladder, e.g.
``"retry ladder: NumericalError [defaults] -> Solved [chordal_decomposition_enable=False]"``. A time limit
bounds the whole ladder (each retry gets the time that is left).
"""

from __future__ import annotations

import time
from typing import Any, ClassVar

import numpy as np
import scipy.sparse as sp

from hccbench import conic
from hccbench.conic import ConicProblem, SDPResult, SDPSolver
from hccbench.errors import UsageError

# accuracy level -> Clarabel settings
ACCURACY: dict[str, dict[str, float]] = {
    "low": {"tol_gap_abs": 1e-5, "tol_gap_rel": 1e-5, "tol_feas": 1e-5},
    "default": {"tol_gap_abs": 1e-8, "tol_gap_rel": 1e-8, "tol_feas": 1e-8},
    "high": {"tol_gap_abs": 1e-10, "tol_gap_rel": 1e-10, "tol_feas": 1e-10},
}
MAX_ITER = 500
STRONG_STATIC_REG = 1e-7


def accuracy_settings(accuracy: str) -> dict[str, float]:
    """Clarabel tolerance settings of one accuracy level.

    Raises:
        UsageError: Unknown level (the message lists the valid ones).
    """
    if accuracy not in ACCURACY:
        raise UsageError(f"accuracy '{accuracy}' is not one of {', '.join(ACCURACY)}")
    return dict(ACCURACY[accuracy])


def reject_option(backend: str, option: str | None) -> None:
    """Raise a one-line :class:`UsageError` when a back-end that takes no option is given one."""
    if option:
        raise UsageError(f"solver back-end '{backend}' takes no option (got '{backend}:{option}')")


def retry_ladder(problem: ConicProblem, settings: dict[str, Any]) -> list[tuple[str, dict[str, Any]]]:
    """The setting changes tried, in order, after a failed attempt (see module docstring).

    Args:
        problem: The problem (the chordal retry only makes sense with a PSD cone).
        settings: The caller's native overrides (a setting the caller chose is never overridden).

    Returns:
        ``[(label, extra settings), …]``, possibly empty.
    """
    ladder: list[tuple[str, dict[str, Any]]] = []
    has_psd = any(k.kind == "psd" for k in problem.cones)
    if settings.get("equilibrate_enable", True):
        ladder.append(("equilibrate_enable=False", {"equilibrate_enable": False}))
        if "static_regularization_constant" not in settings:
            extra = {"equilibrate_enable": False, "static_regularization_constant": STRONG_STATIC_REG}
            ladder.append((", ".join(f"{k}={v}" for k, v in extra.items()), extra))
    if has_psd and settings.get("chordal_decomposition_enable", True):
        ladder.append(("chordal_decomposition_enable=False", {"chordal_decomposition_enable": False}))
    if not ladder and "static_regularization_constant" not in settings:
        ladder.append(("static_regularization_constant=1e-07", {"static_regularization_constant": STRONG_STATIC_REG}))
    return ladder


class ClarabelBackend(SDPSolver):
    """Clarabel interior-point solver through its direct Python API (default back-end)."""

    name = "clarabel"
    description = "Clarabel interior-point conic solver (direct API)"
    required_modules = ("clarabel",)
    psd_layout = "upper_col"
    supports_quadratic = True
    supports_warm_start = False
    status_map: ClassVar[dict[str, str]] = {
        "Solved": conic.OPTIMAL,
        "AlmostSolved": conic.INACCURATE,
        "PrimalInfeasible": conic.INFEASIBLE,
        "AlmostPrimalInfeasible": conic.INFEASIBLE,
        "DualInfeasible": conic.UNBOUNDED,
        "AlmostDualInfeasible": conic.UNBOUNDED,
        "MaxIterations": conic.ITERATION_LIMIT,
        "MaxTime": conic.TIME_LIMIT,
        "NumericalError": conic.NUMERICAL_ERROR,
        "InsufficientProgress": conic.INACCURATE,
    }

    first_settings: ClassVar[dict[str, dict[str, Any]]] = {
        conic.HISTORY_PRESERVE: {"equilibrate_enable": False},
        conic.PER_STAGE: {"chordal_decomposition_enable": False},
    }

    def __init__(self, option: str | None = None, **settings: Any):
        """Args: option: must be None; settings: Clarabel settings (win over the level)."""
        reject_option(self.name, option)
        super().__init__(option, **settings)

    def retry_ladder(self, problem: ConicProblem) -> list[tuple[str, dict[str, Any]]]:
        """The setting changes tried after an attempt that is not acceptable (module docstring)."""
        ladder = retry_ladder(problem, self.settings)
        if problem.kind == conic.PER_STAGE:
            reg = {"static_regularization_constant": STRONG_STATIC_REG}
            for extra in (reg, {"chordal_decomposition_enable": True, **reg}):
                if not any(e == extra for _, e in ladder):
                    ladder.append((", ".join(f"{k}={v}" for k, v in extra.items()), extra))
        return ladder

    def version(self) -> str:
        """Clarabel version."""
        import clarabel

        return str(getattr(clarabel, "__version__", ""))

    def _settings(self, accuracy: str, time_limit: float | None, extra: dict[str, Any]) -> Any:
        import clarabel

        st = clarabel.DefaultSettings()
        st.verbose = False
        st.max_iter = MAX_ITER
        for k, v in accuracy_settings(accuracy).items():
            setattr(st, k, v)
        if time_limit is not None:
            st.time_limit = float(time_limit)
        for k, v in {**self.settings, **extra}.items():
            setattr(st, k, v)
        return st

    @staticmethod
    def cones(problem: ConicProblem) -> list[Any]:
        """Clarabel cone objects of the problem, in row order."""
        import clarabel

        make = {
            "zero": clarabel.ZeroConeT,
            "nonneg": clarabel.NonnegativeConeT,
            "soc": clarabel.SecondOrderConeT,
            "psd": clarabel.PSDTriangleConeT,
        }
        return [make[k.kind](k.dim) for k in problem.cones]

    def _attempt(
        self, problem: ConicProblem, accuracy: str, time_limit: float | None, extra: dict[str, Any]
    ) -> tuple[SDPResult, str]:
        import clarabel

        t0 = time.perf_counter()
        n = problem.n_vars
        P = sp.triu(problem.P, format="csc") if problem.P is not None else sp.csc_matrix((n, n))
        settings = self._settings(accuracy, time_limit, extra)
        solver = clarabel.DefaultSolver(P, problem.c, problem.A, problem.b, self.cones(problem), settings)
        setup = time.perf_counter() - t0
        t1 = time.perf_counter()
        sol = solver.solve()
        solve_wall = time.perf_counter() - t1  # Clarabel's own sol.solve_time also counts the constructor's setup
        native = str(sol.status)
        status = self.status_map.get(native, conic.NUMERICAL_ERROR)
        with_point = (conic.OPTIMAL, conic.INACCURATE, conic.ITERATION_LIMIT, conic.TIME_LIMIT)
        x = np.asarray(sol.x, dtype=float) if status in with_point else None
        y = np.asarray(sol.z, dtype=float) if x is not None else None
        res = SDPResult(
            status=status,
            x=x,
            y=y,
            objective=float(sol.obj_val) + problem.offset if x is not None else float("nan"),
            iterations=int(sol.iterations),
            setup_time=setup,
            solve_time=solve_wall,
            native_status=native,
            backend=self.spec,
        )
        return res, native

    def solve(
        self,
        problem: ConicProblem,
        accuracy: str = "default",
        time_limit: float | None = None,
        warm_start: dict[str, np.ndarray] | None = None,
    ) -> SDPResult:
        """One Clarabel solve (the retry ladder is walked by :func:`hccbench.conic.solve_and_verify`).

        Args:
            problem: Conic program (canonical layout = Clarabel's).
            accuracy: ``low`` | ``default`` | ``high`` (see :data:`ACCURACY`).
            time_limit: Seconds (None: none).
            warm_start: Ignored (Clarabel has no warm start).
        """
        accuracy_settings(accuracy)  # validate before any work
        return self._attempt(problem, accuracy, time_limit, {})[0]
