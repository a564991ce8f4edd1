"""Per-level solver diagnostics of a cell, read from its stored ``info`` through ONE adapter.

HCC formulations solve one problem per priority level and write what happened into ``Policy.info``: one typed
solve report (:class:`hccbench.hcc.report.SolveReport`, ``info["schema"]``), read by :func:`_typed_levels`.
Stores written before it hold the older per-formulation schemas, still read here: ``hcc`` and
``cs-weighted`` keep ``info["tasks"]`` as a dict by task name with ``status``, ``setup_time`` and a ``solver``
dict of residual checks; ``hcc-sf`` and ``hcc-fast`` keep a list with ``name``, ``solver_status``,
``solver_setup_time``, ``verification`` and, for the Riccati dual method, ``dual_gap``; ``hcc-iter`` keeps
the chosen iterate's base-formulation info in ``info["base_info"]``. :func:`level_diagnostics` is the only
reader of those schemas (switching to the typed report changes this function only); everything else reads
:class:`LevelDiagnostics`.

Fields (units): times in s; ``eq_residual`` = ``max |A x − b|`` of the equality rows; ``psd_min_eig`` = the
smallest eigenvalue over the LMI blocks of the returned point (≥ 0 up to the back-end's feasibility
tolerance); ``soc_min`` / ``nonneg_min`` = the smallest second-order-cone / non-negativity margin;
``dual_gap`` = the relative duality gap that certifies the cost (Riccati dual method; for ``hcc-sf`` its ``gap``,
the accepted point's exact cost against the Riccati dual's lower bound, docs/method.md §11). ``objective`` is None
unless the level's status is ok: a cost is never shown for a failed or inaccurate solve.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass
from typing import Any

from hccbench.hcc.report import LevelReport, SolveReport

OK_STATUSES = frozenset({"ok", "optimal", "solved"})
FLAT_PREFIX = "sdp"


@dataclass(frozen=True)
class LevelDiagnostics:
    """What one priority level's solve reports (see the module docstring for the fields' meaning)."""

    task: str
    status: str
    method: str = ""
    iterations: int | None = None
    setup_time: float | None = None
    solve_time: float | None = None
    objective: float | None = None
    eq_residual: float | None = None
    psd_min_eig: float | None = None
    soc_min: float | None = None
    nonneg_min: float | None = None
    dual_gap: float | None = None
    accepted: bool | None = None
    constraints_met: bool | None = None
    message: str = ""

    @property
    def ok(self) -> bool:
        """Whether the status is a successful one (``ok``, ``optimal``, ``solved``)."""
        return self.status.lower() in OK_STATUSES


def _num(v: Any) -> float | None:
    if isinstance(v, bool) or v is None:
        return None
    try:
        f = float(v)
    except (TypeError, ValueError):
        return None
    return f if math.isfinite(f) else None


def _int(v: Any) -> int | None:
    f = _num(v)
    return None if f is None else int(f)


def _bool(v: Any) -> bool | None:
    return v if isinstance(v, bool) else None


def _level(name: str, d: Mapping[str, Any]) -> LevelDiagnostics:
    solver = d.get("solver") if isinstance(d.get("solver"), Mapping) else {}
    check = d.get("verification") if isinstance(d.get("verification"), Mapping) else solver

    def pick(key: str) -> Any:
        return check.get(key, solver.get(key, d.get(key)))

    status = str(d.get("status") or d.get("solver_status") or solver.get("status") or "")
    lev = LevelDiagnostics(
        task=str(d.get("name", name)),
        status=status,
        method=str(d.get("method") or d.get("backend") or solver.get("backend") or ""),
        iterations=_int(d.get("iterations")),
        setup_time=_num(d.get("setup_time", d.get("solver_setup_time"))),
        solve_time=_num(d.get("solve_time")),
        objective=_num(d.get("objective")),
        eq_residual=_num(pick("eq_residual")),
        psd_min_eig=_num(pick("psd_min_eig")),
        soc_min=_num(pick("soc_min")),
        nonneg_min=_num(pick("nonneg_min")),
        dual_gap=_num(d.get("dual_gap")),
        accepted=_bool(d.get("accepted")),
        constraints_met=_bool(d.get("constraints_met")),
        message=str(d.get("message") or solver.get("message") or ""),
    )
    return lev if lev.ok else LevelDiagnostics(**{**asdict(lev), "objective": None})


def _typed_level(lv: LevelReport) -> LevelDiagnostics:
    c, k = lv.certificates, lv.checks
    return LevelDiagnostics(
        task=lv.name,
        status=lv.status,
        method=lv.method if lv.method not in ("", "sdp") else (lv.backend or lv.method),
        iterations=lv.iterations,
        setup_time=lv.setup_time,
        solve_time=lv.solve_time,
        objective=_num(lv.objective) if lv.status == "ok" else None,
        eq_residual=_num(c.get("eq_residual")),
        psd_min_eig=_num(c.get("psd_min_eig")),
        soc_min=_num(c.get("soc_min")),
        nonneg_min=_num(c.get("nonneg_min")),
        dual_gap=_num(c.get("dual_gap", c.get("gap"))),
        accepted=_bool(k.get("accepted")),
        constraints_met=_bool(k.get("constraints_met")),
        message=lv.message,
    )


def level_diagnostics(info: Mapping[str, Any] | None, order: Sequence[str] = ()) -> list[LevelDiagnostics]:
    """Per-level diagnostics of a cell's stored ``info`` ([] for controllers without levels).

    Args:
        info: The cell's ``info`` (``Policy.info`` as stored by the harness).
        order: Task names in priority order (the store sorts a dict's keys): levels are returned in this
            order, unknown names after them in their stored order.
    """
    if not isinstance(info, Mapping):
        return []
    rep = SolveReport.from_json(dict(info)) if "schema" in info else None
    if rep is not None:  # the typed solve report (levels already in priority order)
        return [_typed_level(lv) for lv in rep.levels]
    if isinstance(info.get("base_info"), Mapping):  # hcc-iter: the chosen iterate's base formulation
        return level_diagnostics(info["base_info"], order)
    tasks = info.get("tasks")
    if isinstance(tasks, Mapping):
        levels = [_level(str(k), d) for k, d in tasks.items() if isinstance(d, Mapping)]
    elif isinstance(tasks, list):
        levels = [_level(str(i), d) for i, d in enumerate(tasks) if isinstance(d, Mapping)]
    else:
        return []
    rank = {name: i for i, name in enumerate(order)}
    return sorted(levels, key=lambda lev: rank.get(lev.task, len(rank)))


def flatten_diagnostics(info: Mapping[str, Any] | None, order: Sequence[str] = ()) -> dict[str, Any]:
    """Flat ``sdp.<task>.<field>`` -> value of every level (for ``hccbench export``; None values left out)."""
    out: dict[str, Any] = {}
    for lev in level_diagnostics(info, order):
        for k, v in asdict(lev).items():
            if k != "task" and v is not None and v != "":
                out[f"{FLAT_PREFIX}.{lev.task}.{k}"] = v
    return out


def cell_diagnostics(cell: Mapping[str, Any]) -> dict[str, Any]:
    """:func:`flatten_diagnostics` of a stored cell row (``Store.cells()``), levels in the stack's priority order."""
    tasks = ((cell.get("config") or {}).get("stack") or {}).get("tasks") or []
    return flatten_diagnostics(cell.get("info"), [t.get("name", "") for t in tasks if isinstance(t, Mapping)])
