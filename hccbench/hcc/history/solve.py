"""One history SDP solved with constraint generation for the chance stages (docs/method.md section 4).

Round 0 imposes each block's initial chance stages (a prediction,
:func:`hccbench.hcc.perstage.stack.predict_active_stages`, or the higher level's final ones); after every solve
the chance value of every candidate stage is evaluated on the exact factor and the violated stages are added,
until none is violated; torque rows (T-1) the same way. Every returned point is verified independently
(:func:`hccbench.conic.solve_and_verify`). :func:`solve_sdp` runs the rounds; the fixed part of the program
(:func:`_fixed_part`), the generation state (:class:`_Generation`) and the report (:func:`_report`) are apart.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import scipy.sparse as sp

from hccbench import conic
from hccbench.conic import ConicProblem, SDPSolver
from hccbench.hcc.history.assembly import (
    Layout,
    Piece,
    chance_piece,
    cost_hessian,
    cost_piece,
    empty_piece,
    mean_piece,
    piece_rows,
    stack_pieces,
    terminal_piece,
    torque_pieces,
    torque_statistics,
    torque_violations,
    warm_point,
)
from hccbench.hcc.history.data import SDPBlock, SDPData, explicit_cost
from hccbench.hcc.history.loop import stage_rows
from hccbench.hcc.torque import reference_violation

# Statuses a task solve may end with and still be used by the lower tasks.
ACCEPTED = (conic.OPTIMAL, conic.INACCURATE)


@dataclass
class SDPOutcome:
    """Result of one task SDP (after constraint generation).

    Attributes:
        status: Project status (``optimal``, ``inaccurate``, ``infeasible``, …).
        message: Reason for a failure.
        objective: ``J`` of (S-9) at the returned policy (dense formula, including the constant terms).
        L: (P, r) dense causal ``𝐋`` (None on failure).
        v: (P,) ``𝐯`` (None on failure).
        active: Stages with an imposed chance constraint, per block name.
        info: JSON-ready diagnostics.
    """

    status: str
    message: str
    objective: float
    L: np.ndarray | None
    v: np.ndarray | None
    active: dict[str, list[int]]
    info: dict[str, Any] = field(default_factory=dict)


def chance_values(blk: SDPBlock, X: np.ndarray, nx: int, stages: Sequence[int]) -> dict[int, float]:
    """``λ_max(F_τ F_τᵀ)`` (lmax) or ``tr(F_τ F_τᵀ)`` (trace) of the chance-selected task state per stage."""
    out = {}
    for t in stages:
        F = blk.chance_sel @ blk.G[t] @ stage_rows(X, t, nx)
        if blk.chance_kind == "trace":
            out[t] = float(np.sum(F * F))
        else:
            out[t] = float(np.linalg.norm(F, 2) ** 2) if F.size else 0.0
    return out


@dataclass
class _Fixed:
    """The part of a history SDP that every generation round shares: the cost and the mean/terminal pieces."""

    P: sp.csc_matrix
    q: np.ndarray
    offset: float
    pieces: list[Piece]
    nvar: int
    n_aux: int


def _fixed_part(data: SDPData, lay: Layout, s: float, cost_form: str) -> tuple[_Fixed | None, str]:
    """The cost and every block's mean and terminal pieces (or None and why a block is infeasible).

    ``cost_form="hessian"``: block-diagonal ``P`` in the free entries; ``"aux"``: auxiliary variables.
    """
    if cost_form == "hessian":
        Pmat, qvec, offset = cost_hessian(data, lay, s)
        cost, nt = empty_piece(), 0
        nvar = lay.t0
    else:
        cost, nt, offset = cost_piece(data, lay, s)
        nvar = lay.t0 + nt
        Pmat = sp.diags(np.concatenate([np.zeros(lay.t0), 2.0 * np.ones(nt)]), format="csc")
        qvec = np.zeros(nvar)
    fixed: list[Piece] = [cost]
    for blk in data.blocks:
        for piece, msg in (mean_piece(blk, data), terminal_piece(blk, data, lay)):
            if msg:
                return None, msg
            fixed.append(piece)
    return _Fixed(Pmat, qvec, offset, fixed, nvar, nt), ""


@dataclass
class _Generation:
    """The constraint-generation state: the imposed chance stages per block and torque pairs, and their pieces.

    Attributes:
        data: The SDP data.
        lay: Its variable layout.
        active: Imposed chance stages per block index.
        cache: The chance piece of every candidate ``(block, stage)`` (built once).
        t_active: Imposed torque ``(stage, joint)`` pairs.
        t_cache: Their pieces (built when first imposed).
    """

    data: SDPData
    lay: Layout
    active: dict[int, set[int]]
    cache: dict[tuple[int, int], Piece]
    t_active: set[tuple[int, int]] = field(default_factory=set)
    t_cache: dict[tuple[int, int], list[Piece]] = field(default_factory=dict)

    @classmethod
    def start(cls, data: SDPData, lay: Layout) -> tuple[_Generation | None, str]:
        """Round 0: each block's initial chance stages and the torque pairs violated at zero.

        Returns None and why instead when a candidate stage (its uncontrollable part) or a reference torque is
        infeasible.
        """
        gen = cls(data, lay, {b: set(blk.chance_initial) for b, blk in enumerate(data.blocks)}, {})
        for b, blk in enumerate(data.blocks):
            if blk.chance_kind == "off":
                continue
            for t in blk.chance_candidates:
                piece, msg = chance_piece(blk, t, data, lay)
                if msg:
                    return None, msg + " (raise eps)"
                gen.cache[(b, t)] = piece
        td = data.torque
        if td is not None:  # torque chance constraints (T-1), by constraint generation like the chance stages
            md = td.t0.reshape(data.N, data.n)
            msg = reference_violation(td.lim, md if np.abs(md).max(initial=0.0) > 1e-12 else None, data.name)
            if msg:
                return None, msg
            stats = torque_statistics(td, None, None, data.N, data.n)
            gen.t_active = set(td.initial) | torque_violations(td, *stats, 0.0)
        return gen, ""

    def pieces(self, fixed: list[Piece]) -> list[Piece]:
        """The pieces of this round: the fixed part, the imposed chance stages, the imposed torque pairs."""
        out = fixed + [self.cache[(b, t)] for b in sorted(self.active) for t in sorted(self.active[b])]
        td = self.data.torque
        if td is not None:
            for key in sorted(self.t_active):
                if key not in self.t_cache:
                    self.t_cache[key] = torque_pieces(td, key[0], key[1], self.data.n, self.lay)
                out += self.t_cache[key]
        return out

    def add_violated(
        self, L: np.ndarray, v: np.ndarray, cg_tol: float, rnd_info: dict[str, Any]
    ) -> tuple[int, dict[int, dict[int, float]]]:
        """Impose the candidate stages and torque pairs the point ``(𝐋, 𝐯)`` violates (value > bound·(1 + cg_tol)).

        Returns the number added and the chance values of every candidate stage per block.
        """
        data = self.data
        X = data.X0 + data.BZ @ L
        added = 0
        values: dict[int, dict[int, float]] = {}
        for b, blk in enumerate(data.blocks):
            if blk.chance_kind == "off":
                continue
            values[b] = chance_values(blk, X, data.nx, blk.chance_candidates)
            bound = blk.chance_bound * (1.0 + cg_tol)
            viol = {t for t, val in values[b].items() if val > bound and t not in self.active[b]}
            if viol:
                self.active[b] |= viol
                added += len(viol)
        td = data.torque
        if td is not None:
            tviol = torque_violations(td, *torque_statistics(td, L, v, data.N, data.n), cg_tol) - self.t_active
            self.t_active |= tviol
            added += len(tviol)
            rnd_info["torque_pairs"] = len(self.t_active)
        return added, values


def solve_sdp(
    data: SDPData,
    solver: SDPSolver,
    *,
    accuracy: str = "default",
    deadline: float | None = None,
    cost_scale: float | None = None,
    cg_tol: float = 1e-6,
    max_rounds: int | None = None,
    accept_tol: float = 1e-5,
    cost_form: str = "hessian",
    warm_start: bool = True,
) -> SDPOutcome:
    """Solve one task SDP with constraint generation for the chance stages (docs/method.md section 4).

    Round 0 imposes each block's ``chance_initial`` stages; after every solve the chance value of every
    candidate stage is evaluated on the exact factor and the violated stages (value > bound·(1 + cg_tol))
    are added, until none is violated.

    Args:
        data: The SDP data.
        solver: Back-end.
        accuracy: Back-end accuracy level.
        deadline: ``time.perf_counter()`` value after which no new solve starts (None: none).
        cost_scale: Objective divisor (default ``max(1, J(0))``).
        cg_tol: Relative violation tolerance of constraint generation.
        max_rounds: Maximum solves (default N + 1).
        accept_tol: An ``inaccurate`` point is accepted if its cone residuals are below this (× data scale).
        cost_form: ``"hessian"`` (block-diagonal ``P`` in the free entries, default) or ``"aux"`` (auxiliary
            variables with diagonal ``P``); same problem, the first has 3x fewer variables.
        warm_start: Start each round after the first from the previous round's point and duals (zero duals
            on the added rows) on a back-end with ``supports_warm_start`` (SCS).

    Returns:
        The outcome; failures are statuses, never exceptions.
    """
    t_start = time.perf_counter()
    # the problem's kind tells the back-end which first-attempt settings and retry ladder it needs
    kind = conic.HISTORY_PRESERVE if any(blk.role == "preserve" for blk in data.blocks) else conic.HISTORY
    lay = Layout(data)
    J0 = explicit_cost(data, None, None)
    scale = float(cost_scale) if cost_scale is not None else max(1.0, J0)
    fix, msg = _fixed_part(data, lay, 1.0 / math.sqrt(scale), cost_form)
    gen, msg = (None, msg) if fix is None else _Generation.start(data, lay)
    if fix is None or gen is None:
        return SDPOutcome(conic.INFEASIBLE, msg, math.nan, None, None, {}, {"J_zero": J0})
    rounds: list[dict[str, Any]] = []
    max_rounds = max_rounds if max_rounds is not None else data.N + 1
    res = prob = L = v = None
    values: dict[int, dict[int, float]] = {}
    status, message = conic.NUMERICAL_ERROR, "no solve"
    prev: tuple[np.ndarray, np.ndarray, dict[int, tuple[int, int]]] | None = None
    for rnd in range(max_rounds):
        pieces = gen.pieces(fix.pieces)
        A, bvec, cones = stack_pieces(pieces, fix.nvar)
        prob = ConicProblem(fix.q, A, bvec, cones, P=fix.P, offset=fix.offset, name=data.name, kind=kind)
        remaining = None if deadline is None else deadline - time.perf_counter()
        if remaining is not None and remaining <= 0:
            status, message = conic.TIME_LIMIT, "time limit reached before the solve"
            L = v = None
            break
        warm = warm_point(pieces, prev) if warm_start and getattr(solver, "supports_warm_start", False) else None
        res = conic.solve_and_verify(
            solver, prob, accuracy=accuracy, time_limit=remaining, warm_start=warm, accept_tol=accept_tol
        )
        if res.x is not None and res.y is not None:
            prev = (res.x, res.y, piece_rows(pieces))
        rnd_info: dict[str, Any] = {
            "round": rnd,
            "status": res.status,
            "iterations": res.iterations,
            "setup_time": res.setup_time,
            "solve_time": res.solve_time,
            "warm_start": warm is not None,
            "chance_stages": {data.blocks[b].name: sorted(gen.active[b]) for b in gen.active if gen.active[b]},
        }
        rounds.append(rnd_info)
        status, message = res.status, res.message
        if (
            res.status == conic.INACCURATE
            and res.verification is not None
            and not conic.acceptable(res, prob, accept_tol)
        ):
            status = conic.NUMERICAL_ERROR
            message = (message + "; " if message else "") + "inaccurate point fails the residual check"
        if status not in ACCEPTED or res.x is None:
            L = v = None
            break
        v = res.x[: lay.P].copy()
        L = data.unpack(res.x[lay.P : lay.t0])
        added, values = gen.add_violated(L, v, cg_tol, rnd_info)
        rnd_info["violated_added"] = added
        if not added:
            break
    else:
        status, message = conic.ITERATION_LIMIT, f"constraint generation did not converge in {max_rounds} rounds"
        L = v = None
    info = _report(data, lay, gen, fix, rounds, prob, res, values, L, v)
    info.update(status=status, cost_scale=scale, J_zero=J0, wall_time=time.perf_counter() - t_start)
    act = info["active_chance_stages"]
    if L is None or v is None:
        message = message or status
        imposed = {k: val for k, val in act.items() if val}
        if status == conic.INFEASIBLE and imposed:
            message += f" (with the chance constraints of stages {imposed} imposed)"
        return SDPOutcome(status, message, math.nan, None, None, act, info)
    # J of (S-9) at the returned policy, from the dense 𝐋, 𝐯 (exact for what is executed); the solver's
    # own (scaled back) objective is kept for comparison
    J = explicit_cost(data, L, v)
    info["objective_solver"] = (res.objective if res is not None else math.nan) * scale
    info["objective_check"] = J
    return SDPOutcome(status, message, J, L, v, act, info)


def _report(
    data: SDPData,
    lay: Layout,
    gen: _Generation,
    fix: _Fixed,
    rounds: list[dict[str, Any]],
    prob: ConicProblem | None,
    res: conic.SDPResult | None,
    values: dict[int, dict[int, float]],
    L: np.ndarray | None,
    v: np.ndarray | None,
) -> dict[str, Any]:
    """The JSON-ready diagnostics of a solve: sizes, rounds, the last result, the imposed stages and torque pairs."""
    info: dict[str, Any] = {
        "status": "",
        "cost_scale": 1.0,
        "J_zero": 0.0,
        "iterations": sum(int(r["iterations"]) for r in rounds),
        "setup_time": sum(float(r["setup_time"]) for r in rounds),
        "solve_time": sum(float(r["solve_time"]) for r in rounds),
        "wall_time": 0.0,
        "cg_rounds": len(rounds),
        "rounds": rounds,
        "n_free_L": lay.n_l,
        "n_v": lay.P,
        "n_cost_aux": fix.n_aux,
    }
    if prob is not None:
        info["sizes"] = prob.sizes()
    if res is not None:
        info["solver"] = res.info()
        if res.verification is not None:
            info["verification"] = res.verification.as_dict()
    info["active_chance_stages"] = {data.blocks[b].name: sorted(gen.active[b]) for b in gen.active}
    td = data.torque
    if td is not None:
        info["torque_active"] = [[int(t), int(j)] for t, j in sorted(gen.t_active)]
        info["torque_kappa"] = td.kappa
        if L is not None:
            info["torque"] = td.lim.report(*torque_statistics(td, L, v, data.N, data.n))
    if values:
        info["chance_values"] = {data.blocks[b].name: [values[b][t] for t in sorted(values[b])] for b in values}
        info["chance_stages_checked"] = {data.blocks[b].name: sorted(values[b]) for b in values}
    return info
