"""SCS (operator splitting, direct API) back-end.

SCS solves ``min ½xᵀPx + cᵀx  s.t.  Ax + s = b, s ∈ K`` (``P``: upper triangle) with dual ``y`` satisfying
``Px + c + Aᵀy = 0``, ``y ∈ K*``: the sign conventions of :class:`~hccbench.conic.ConicProblem`.
Two differences need a row permutation :func:`scs_row_permutation`:

- SCS wants the rows grouped by cone kind in the fixed order zero (``z``), nonneg (``l``), SOC (``q``),
  PSD (``s``); a ``ConicProblem`` may interleave cones;
- SCS's PSD layout is the **lower** triangle, column-major ``(0,0),(1,0),(2,0),…,(1,1),…``
  (off-diagonals × √2, as the canonical one): :func:`hccbench.conic.cone_row_permutation` with
  ``"lower_col"``.

With ``perm`` the SCS row ``i`` is the canonical row ``perm[i]``: ``A_scs = A[perm]``, ``b_scs = b[perm]``,
and the duals/slacks go back as ``y[perm] = y_scs``. Warm starts ``{"x", "y", "s"}`` are given in the
canonical layout and permuted forward.

Accuracy levels (:data:`ACCURACY`) set ``eps_abs = eps_rel`` and ``eps_infeas``:

=========  ===============  ==========
level      eps_abs/eps_rel  eps_infeas
=========  ===============  ==========
low        1e-4             1e-6        (SCS's own default eps)
default    1e-6             1e-7
high       1e-8             1e-9
=========  ===============  ==========

The default is two orders tighter than SCS's own because SCS at 1e-5 returned "solved" points that violate
the HCC LMIs (docs/method.md section 11); hccbench verifies every point anyway, with :attr:`SCSBackend.verify_tol`
(10 × eps, at least 1e-6: SCS's residuals are relative, so at eps 1e-6 the LMIs of a 40×40 max-cut
SDP come back with min eigenvalue −1.3e-6). ``time_limit`` maps to
``time_limit_secs`` (SCS's clock covers the solve phase only, not the factorisation).
"""

from __future__ import annotations

import time
from typing import Any, ClassVar

import numpy as np
import scipy.sparse as sp

from hccbench import conic
from hccbench.conic import Cone, ConicProblem, SDPResult, SDPSolver, cone_row_permutation
from hccbench.errors import UsageError
from hccbench_solvers.clarabel_ import reject_option

ACCURACY: dict[str, dict[str, float]] = {
    "low": {"eps_abs": 1e-4, "eps_rel": 1e-4, "eps_infeas": 1e-6},
    "default": {"eps_abs": 1e-6, "eps_rel": 1e-6, "eps_infeas": 1e-7},
    "high": {"eps_abs": 1e-8, "eps_rel": 1e-8, "eps_infeas": 1e-9},
}
MAX_ITERS = 100_000

_KIND_ORDER = {"zero": 0, "nonneg": 1, "soc": 2, "psd": 3}


def accuracy_settings(accuracy: str) -> dict[str, float]:
    """SCS tolerance settings of one accuracy level.

    Raises:
        UsageError: Unknown level (the message lists the valid ones).
    """
    if accuracy not in ACCURACY:
        raise UsageError(f"accuracy '{accuracy}' is not one of {', '.join(ACCURACY)}")
    return dict(ACCURACY[accuracy])


def scs_row_permutation(cones: list[Cone]) -> tuple[np.ndarray, dict[str, Any]]:
    """Row permutation from the canonical layout to SCS's, and SCS's cone dictionary.

    Cones are stably sorted by kind (zero, nonneg, soc, psd); inside each PSD block the rows follow
    :func:`hccbench.conic.cone_row_permutation` with ``"lower_col"``.

    Args:
        cones: The problem's cones in row order.

    Returns:
        ``(perm, cone)`` with ``A_scs = A[perm]``, ``cone = {"z": int, "l": int, "q": [..], "s": [..]}``.
    """
    within = cone_row_permutation(cones, "lower_col")
    starts = np.cumsum([0] + [k.rows for k in cones])
    order = sorted(range(len(cones)), key=lambda i: _KIND_ORDER[cones[i].kind])
    perm = np.concatenate([within[starts[i] : starts[i + 1]] for i in order] + [np.zeros(0, dtype=int)])
    cone: dict[str, Any] = {
        "z": sum(k.dim for k in cones if k.kind == "zero"),
        "l": sum(k.dim for k in cones if k.kind == "nonneg"),
        "q": [k.dim for k in cones if k.kind == "soc"],
        "s": [k.dim for k in cones if k.kind == "psd"],
    }
    return perm.astype(int), cone


def map_status(native: str, status_val: int) -> str:
    """Project status of an SCS result (``info["status"]``, ``info["status_val"]``).

    A run stopped by ``max_iters`` or ``time_limit_secs`` reports e.g. ``"solved (inaccurate - reached
    time_limit_secs)"`` or ``"unbounded (inaccurate - reached max_iters)"``: those are limits, whatever
    the state of the iterate.
    """
    if "reached time_limit_secs" in native:
        return conic.TIME_LIMIT
    if "reached max_iters" in native:
        return conic.ITERATION_LIMIT
    return SCSBackend.status_map.get(str(status_val), conic.NUMERICAL_ERROR)


class SCSBackend(SDPSolver):
    """SCS operator-splitting conic solver through its direct Python API."""

    name = "scs"
    description = "SCS operator-splitting conic solver (direct API, warm start)"
    required_modules = ("scs",)
    psd_layout = "lower_col"
    supports_quadratic = True
    supports_warm_start = True
    # independent-check tolerance (× data scale): 10 × eps, floored at 1e-6
    verify_tol: ClassVar[dict[str, float]] = {"low": 1e-3, "default": 1e-5, "high": 1e-6}
    # keyed by str(info["status_val"])
    status_map: ClassVar[dict[str, str]] = {
        "1": conic.OPTIMAL,
        "2": conic.INACCURATE,
        "-1": conic.UNBOUNDED,
        "-6": conic.UNBOUNDED,
        "-2": conic.INFEASIBLE,
        "-7": conic.INFEASIBLE,
        "-3": conic.NUMERICAL_ERROR,  # indeterminate
        "-4": conic.NUMERICAL_ERROR,  # failed
        "-5": conic.NUMERICAL_ERROR,  # interrupted
        "0": conic.NUMERICAL_ERROR,  # unfinished
    }

    def __init__(self, option: str | None = None, **settings: Any):
        """Args: option: must be None; settings: SCS settings (override the accuracy level)."""
        reject_option(self.name, option)
        super().__init__(option, **settings)

    def version(self) -> str:
        """SCS version."""
        import scs

        return str(getattr(scs, "__version__", ""))

    def settings_for(self, accuracy: str, time_limit: float | None) -> dict[str, Any]:
        """SCS keyword settings of one call."""
        st: dict[str, Any] = {"verbose": False, "max_iters": MAX_ITERS, **accuracy_settings(accuracy)}
        if time_limit is not None:
            st["time_limit_secs"] = float(time_limit)
        st.update(self.settings)
        return st

    def solve(
        self,
        problem: ConicProblem,
        accuracy: str = "default",
        time_limit: float | None = None,
        warm_start: dict[str, np.ndarray] | None = None,
    ) -> SDPResult:
        """Solve with SCS (rows permuted to SCS's order and layout, duals permuted back).

        Args:
            problem: Conic program (canonical layout).
            accuracy: ``low`` | ``default`` | ``high`` (see :data:`ACCURACY`).
            time_limit: Seconds of the solve phase (None: none).
            warm_start: Optional ``{"x": (n,), "y": (m,), "s": (m,)}`` in the canonical layout; a missing
                ``s`` defaults to ``b − Ax``, other missing entries to zero.
        """
        import scs

        settings = self.settings_for(accuracy, time_limit)
        t0 = time.perf_counter()
        perm, cone = scs_row_permutation(problem.cones)
        data: dict[str, Any] = {"A": sp.csc_matrix(problem.A[perm]), "b": problem.b[perm], "c": problem.c}
        if problem.P is not None:
            data["P"] = sp.triu(problem.P, format="csc")
        solver = scs.SCS(data, cone, **settings)
        setup = time.perf_counter() - t0
        ws = self._warm(problem, perm, warm_start)
        sol = solver.solve(warm_start=ws is not None, **(ws or {}))
        info = sol["info"]
        native = str(info["status"])
        status = map_status(native, int(info["status_val"]))
        x = np.asarray(sol["x"], dtype=float)
        # Infeasibility/unboundedness states (also when a limit stopped them: status_val -6/-7) hold
        # certificates, not primal points.
        has_point = int(info["status_val"]) in (1, 2) and np.all(np.isfinite(x))
        y = None
        if has_point:
            y = np.empty(problem.n_rows)
            y[perm] = np.asarray(sol["y"], dtype=float)
        return SDPResult(
            status=status,
            x=x if has_point else None,
            y=y,
            objective=float(info["pobj"]) + problem.offset if has_point else float("nan"),
            iterations=int(info["iter"]),
            setup_time=setup,
            solve_time=float(info["solve_time"]) / 1e3,  # ms -> s
            native_status=native,
            backend=self.spec,
        )

    @staticmethod
    def _warm(
        problem: ConicProblem, perm: np.ndarray, warm_start: dict[str, np.ndarray] | None
    ) -> dict[str, np.ndarray] | None:
        """Warm-start vectors in SCS's row order (None: cold start)."""
        if not warm_start:
            return None
        unknown = set(warm_start) - {"x", "y", "s"}
        if unknown:
            raise UsageError(f"warm_start keys {sorted(unknown)} are not valid (valid: x, y, s)")
        n, m = problem.n_vars, problem.n_rows
        x = np.asarray(warm_start.get("x", np.zeros(n)), dtype=float).ravel()
        y = np.asarray(warm_start.get("y", np.zeros(m)), dtype=float).ravel()
        s_default = problem.b - problem.A @ x if "x" in warm_start else np.zeros(m)
        s = np.asarray(warm_start.get("s", s_default), dtype=float).ravel()
        if x.shape != (n,) or y.shape != (m,) or s.shape != (m,):
            raise UsageError(
                f"warm_start shapes x {x.shape}, y {y.shape}, s {s.shape}; expected ({n},), ({m},), ({m},)"
            )
        return {"x": x, "y": y[perm], "s": s[perm]}
