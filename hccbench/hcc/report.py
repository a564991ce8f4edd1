"""Typed results of an HCC solve: one :class:`LevelReport` per priority level, one :class:`SolveReport` per stack.

Every formulation (``hcc``, ``hcc-sf``, ``hcc-fast``, ``cs-weighted``, ``hcc-iter``, the public solver API) reports
in this one schema, carried by the prepared :class:`~hccbench.controller.Policy` (``policy.report``). Its
``to_json()`` is what the harness stores (``policy.info``); :meth:`SolveReport.from_json` reads it back, so
readers of stored results (paper, scaling, benchmark and report code) see the same typed fields whatever
formulation produced them.

Times, one name each (seconds): ``build_time`` (assembling the level's problem in hccbench), ``setup_time`` (the
back-end's own set-up), ``solve_time`` (inside the back-end, or the dual iterations), ``wall_time`` (the whole
level, checks included). ``objective`` is ``None`` unless the level's status is ``"ok"``.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, fields
from typing import Any

import numpy as np

SCHEMA = "hccbench.solve-report/1"


def to_jsonable(x: Any) -> Any:
    """JSON-ready copy: arrays to (nested) lists, numpy scalars to Python, non-finite floats to None."""
    if isinstance(x, dict):
        return {str(k): to_jsonable(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [to_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return to_jsonable(x.tolist())
    if isinstance(x, np.generic):
        return to_jsonable(x.item())
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


@dataclass
class LevelReport:
    """What one priority level's solve produced.

    Attributes:
        name: Level (task) name.
        index: Priority index (0-based).
        status: ``"ok"`` (solved and accepted) or a failure status (``infeasible``, ``inaccurate``,
            ``suboptimal`` (feasible, outside the certified gap), ``numerical_error``, ``time_limit``, ...).
        solver_status: The back-end's (or the dual method's) own verdict, e.g. ``optimal`` or ``inaccurate``.
        objective: The level's optimal cost ``J_i`` (S-9) at the returned policy; None unless ``status == "ok"``.
        message: One line on a failure or a note.
        method: ``"sdp"``, ``"riccati-dual"``, ``"sdp-fallback"`` or ``"given"``.
        backend: The SDP back-end spec (or ``riccati-dual``).
        hierarchy: ``"noise"``, ``"state"`` or ``"weighted"``.
        iterations: Solver iterations (summed over retries and generation rounds).
        build_time: Seconds assembling the problem in hccbench.
        setup_time: Seconds of the back-end's own set-up.
        solve_time: Seconds inside the back-end (or the dual iterations).
        wall_time: Seconds of the whole level.
        sizes: Problem sizes (variables, rows, cones; multipliers for the dual).
        certificates: Numbers that certify the optimum: ``dual_value``, ``dual_gap`` (dual method),
            ``relaxation_gap_max`` (per-stage SDP), ``dual_bound`` and ``gap`` (per-stage SDP: the Riccati dual's lower
            bound ``L`` of the level's optimum and ``(J − L)/|J|`` of the accepted point, with its ``max_gap``), the
            independent cone check (``eq_residual``, ``psd_min_eig``, ...).
        checks: The exact linear-model evaluation of the returned policy: ``exact_cost``, ``max_violation``,
            ``constraints_met``, per-level margins (``constraints_exact``), torque statistics, ...
        details: Formulation-specific diagnostics (generation rounds, back-end attempts, back-off tries, imposed
            chance stages); not a reading interface.
    """

    name: str
    index: int
    status: str
    solver_status: str = ""
    objective: float | None = None
    message: str = ""
    method: str = ""
    backend: str = ""
    hierarchy: str = ""
    iterations: int = 0
    build_time: float = 0.0
    setup_time: float = 0.0
    solve_time: float = 0.0
    wall_time: float = 0.0
    sizes: dict[str, int] = field(default_factory=dict)
    certificates: dict[str, Any] = field(default_factory=dict)
    checks: dict[str, Any] = field(default_factory=dict)
    details: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.status != "ok":
            self.objective = None
        elif self.objective is not None:
            self.objective = float(self.objective)

    @property
    def ok(self) -> bool:
        """Whether the level was solved and accepted."""
        return self.status == "ok"

    def to_json(self) -> dict[str, Any]:
        """JSON-ready dict (the stored form)."""
        return to_jsonable(asdict(self))

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> LevelReport:
        """Read back :meth:`to_json` (unknown keys are ignored)."""
        keys = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in d.items() if k in keys})


@dataclass
class SolveReport:
    """What preparing an HCC policy produced: the stack's status and every level's report.

    Attributes:
        formulation: ``"hcc"``, ``"hcc-sf"``, ``"hcc-fast"``, ``"cs-weighted"``, ``"hcc-iter"`` or ``"api"``.
        status: ``"ok"`` or the first failing level's status (or the preparation's own failure).
        message: One line.
        hierarchy: ``"noise"``, ``"state"`` or ``"weighted"``.
        backend: The SDP back-end spec (the fallback's for the dual method; "" when none).
        levels: Per-level reports, up to and including a failed one.
        wall_time: Seconds of the whole solve (linearisation excluded).
        options: The problem and method options the solve used (margins, chance form, preservation, ...).
        details: Stack-level diagnostics (final terminal covariances, the Markov check, torque predictions, the
            predicted chance stages, the iteration of ``hcc-iter``, ...).
    """

    formulation: str
    status: str
    message: str = ""
    hierarchy: str = ""
    backend: str = ""
    levels: list[LevelReport] = field(default_factory=list)
    wall_time: float = 0.0
    options: dict[str, Any] = field(default_factory=dict)
    details: dict[str, Any] = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        """Whether every level was solved."""
        return self.status == "ok"

    @property
    def setup_time(self) -> float:
        """Seconds of problem assembly and back-end set-up, summed over the levels."""
        return float(sum(lv.build_time + lv.setup_time for lv in self.levels))

    @property
    def solve_time(self) -> float:
        """Seconds inside the back-ends, summed over the levels."""
        return float(sum(lv.solve_time for lv in self.levels))

    def level(self, name: str) -> LevelReport:
        """The report of the level called ``name``."""
        for lv in self.levels:
            if lv.name == name:
                return lv
        raise KeyError(f"no level '{name}' (levels: {', '.join(lv.name for lv in self.levels)})")

    def to_json(self) -> dict[str, Any]:
        """JSON-ready dict (what :attr:`hccbench.controller.Policy.info` holds for HCC controllers)."""
        d = to_jsonable({k: v for k, v in asdict(self).items() if k != "levels"})
        d["schema"] = SCHEMA
        d["levels"] = [lv.to_json() for lv in self.levels]
        d["setup_time"], d["solve_time"] = self.setup_time, self.solve_time
        return d

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> SolveReport | None:
        """Read back :meth:`to_json`; None for a dict that is not a solve report (e.g. a baseline's counters)."""
        if not isinstance(d, dict) or d.get("schema") != SCHEMA:
            return None
        keys = {f.name for f in fields(cls)} - {"levels"}
        out = cls(**{k: v for k, v in d.items() if k in keys})
        out.levels = [LevelReport.from_json(x) for x in d.get("levels", [])]
        return out
