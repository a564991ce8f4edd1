"""Results of the per-stage formulation: one level (:class:`TaskResult`) and the whole stack (:class:`StackResult`)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from hccbench.hcc.perstage.recovery import CovSolution
from hccbench.hcc.perstage.system import ClosedLoop, TaskSystem
from hccbench.hcc.report import LevelReport, SolveReport, to_jsonable


@dataclass
class TaskResult:
    """Outcome of one priority level.

    Attributes:
        name: Level name.
        status: ``"ok"`` or a failure status.
        message: One line on failures or notes.
        K: N gains ``K̃_{i,τ}`` (p x na) on the task's state ``ξ``.
        v: N feedforward vectors ``v_{i,τ}`` (p,).
        sys: The system the level controlled.
        loop: The closed loop of tasks ``1..i`` (None on failure).
        cov: Recovered covariance-part solution (None when the solve failed).
        Sigma: (N+1, na, na) exact closed-loop covariance of ``ξ`` after this task.
        mean: (N+1, na) exact closed-loop mean of ``ξ`` after this task.
        info: JSON-ready diagnostics.
        active: ``(level, stage)`` of the chance bounds whose multiplier is positive at the dual optimum (dual
            method only; a prediction of the active chance stages for the history formulation).
        multipliers: The dual method's multipliers ``Λ_j`` by bound label (the warm start of a later solve,
            :func:`hccbench.hcc.perstage.dual.shift_multipliers`); empty for the SDP path.
    """

    name: str
    status: str
    message: str = ""
    K: list[np.ndarray] = field(default_factory=list)
    v: list[np.ndarray] = field(default_factory=list)
    sys: TaskSystem | None = None
    loop: ClosedLoop | None = None
    cov: CovSolution | None = None
    Sigma: np.ndarray | None = None
    mean: np.ndarray | None = None
    info: dict[str, Any] = field(default_factory=dict)
    active: list[tuple[int, int]] = field(default_factory=list)
    multipliers: dict[str, np.ndarray] = field(default_factory=dict)


@dataclass
class StackResult:
    """Outcome of the whole sequence.

    Attributes:
        status: ``"ok"`` or the first failing task's status.
        message: One line.
        hierarchy: ``"state"`` or ``"noise"``.
        tasks: Per-task results (up to and including the failing one).
        loop: Final closed loop (None on failure); ``u = u^d + H ξ + v``.
        mean: (N+1, 2n) final closed-loop mean of ``δx``.
        Sigma: (N+1, 2n, 2n) final closed-loop covariance of ``δx``.
        info: JSON-ready summary.
    """

    status: str
    message: str
    hierarchy: str
    tasks: list[TaskResult]
    loop: ClosedLoop | None = None
    mean: np.ndarray | None = None
    Sigma: np.ndarray | None = None
    info: dict[str, Any] = field(default_factory=dict)

    @property
    def K(self) -> np.ndarray | None:
        """(N, n, 2n) state-feedback gain ``Σ_i Z_i K̃_i`` (state hierarchy only; None otherwise)."""
        if self.loop is None or self.hierarchy != "state":
            return None
        return self.loop.H

    @property
    def v(self) -> np.ndarray | None:
        """(N, n) total feedforward."""
        return None if self.loop is None else self.loop.v


# keys of a level's info dict, by the part of the typed report they belong to
_CERTIFICATES = (
    "dual_value",
    "dual_gap",
    "dual_bound",
    "gap",
    "max_gap",
    "gap_evaluations",
    "gap_time",
    "gap_stop",
    "objective_sdp",
    "relaxation_gap_max",
    "relaxation_gap_cost",
    "recursion_slack_max",
    "recursion_min_eig",
)
_CHECKS = (
    "exact_cost",
    "exact_cost_cov",
    "mean_cost",
    "mean_status",
    "max_violation",
    "constraints_met",
    "accepted",
    "constraints_exact",
    "constraints_imposed",
    "constraints_sdp",
    "terminal_eig",
    "terminal_eig_sdp",
    "torque",
    "rows",
)
_TIMES = ("build_time", "solver_setup_time", "solve_time", "time", "iterations", "sizes", "objective", "name")


def level_report(r: TaskResult, index: int) -> LevelReport:
    """The typed report of one per-stage level (SDP, dual, fallback or given policy)."""
    i = r.info
    method = "given" if i.get("given") else str(i.get("method", "sdp"))
    cert = {k: i[k] for k in _CERTIFICATES if k in i}
    cert.update(i.get("verification") or {})
    checks = {k: i[k] for k in _CHECKS if k in i}
    skip = {*_CERTIFICATES, *_CHECKS, *_TIMES, "verification", "method", "backend", "hierarchy", "solver_status"}
    return LevelReport(
        name=r.name,
        index=index,
        status=r.status,
        solver_status=str(i.get("solver_status", "given" if method == "given" else "")),
        objective=i.get("objective", i.get("exact_cost") if method == "given" else None),
        message=r.message,
        method=method,
        backend=str(i.get("backend", "")),
        hierarchy=str(i.get("hierarchy", r.sys.hierarchy if r.sys is not None else "")),
        iterations=int(i.get("iterations", 0)),
        build_time=float(i.get("build_time", 0.0)),
        setup_time=float(i.get("solver_setup_time", 0.0)),
        solve_time=float(i.get("solve_time", 0.0)),
        wall_time=float(i.get("time", 0.0)),
        sizes=dict(i.get("sizes") or {}),
        certificates=to_jsonable(cert),
        checks=to_jsonable(checks),
        details=to_jsonable({k: v for k, v in i.items() if k not in skip}),
    )


def stack_report(
    res: StackResult, formulation: str, backend: str = "", options: dict[str, Any] | None = None
) -> SolveReport:
    """The typed report of a per-stage stack (``hcc-sf``, ``hcc-fast``)."""
    details = {k: v for k, v in res.info.items() if k != "time"}
    return SolveReport(
        formulation=formulation,
        status=res.status,
        message=res.message,
        hierarchy=res.hierarchy,
        backend=backend,
        levels=[level_report(r, i) for i, r in enumerate(res.tasks)],
        wall_time=float(res.info.get("time", 0.0)),
        options=to_jsonable(dict(options or {})),
        details=to_jsonable(details),
    )
