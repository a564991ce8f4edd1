"""The one stack loop of HCC: levels in priority order, each solved with the higher ones fixed (docs/method.md 3.6).

Every formulation solves its levels with this loop and differs only in the two functions it passes:

* ``system(i, previous)``: what level ``i`` controls, given the previous level's result (``None`` for level 1):
  the per-stage formulation's :class:`~hccbench.hcc.perstage.system.TaskSystem` under the state or noise
  hierarchy, or the history formulation's base closed loop;
* ``solve(i, system, deadline)``: the level solver (a per-stage SDP, the Riccati dual, the history SDP, a given
  policy), returning a result with ``status`` and ``message``; ``ok(result)`` says whether it was solved
  (default: ``status == "ok"``).

The loop stops at the first level that is not ok (the lower levels would be solved against a policy that does
not exist) and before any level that would start after ``deadline``.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any, Protocol, TypeVar


class LevelOutcome(Protocol):
    """What a level solver returns (the formulations' own result types have these two attributes)."""

    status: str
    message: str


R = TypeVar("R", bound=LevelOutcome)


def solve_levels(
    count: int,
    system: Callable[[int, R | None], Any],
    solve: Callable[[int, Any, float | None], R],
    timed_out: Callable[[int, Any], R],
    deadline: float | None = None,
    ok: Callable[[R], bool] | None = None,
) -> tuple[list[R], str, str]:
    """Solve ``count`` levels in priority order.

    Args:
        count: Number of levels.
        system: ``(i, previous result or None) -> system`` of level ``i``.
        solve: ``(i, system, deadline) -> result`` of level ``i``.
        timed_out: ``(i, system) -> result`` with status ``time_limit`` for a level that would start after the
            deadline.
        deadline: ``time.perf_counter()`` value after which no level starts (None: none).
        ok: Whether a result counts as solved (default: ``result.status == "ok"``).

    Returns:
        ``(results up to and including the first failed one, status, message)``; status ``"ok"`` when every level
        was solved, else the failed level's.
    """
    out: list[R] = []
    previous: R | None = None
    for i in range(count):
        sys = system(i, previous)
        if deadline is not None and time.perf_counter() > deadline:
            r = timed_out(i, sys)
        else:
            r = solve(i, sys, deadline)
        out.append(r)
        if not (r.status == "ok" if ok is None else ok(r)):
            return out, r.status, r.message
        previous = r
    return out, "ok", ""
