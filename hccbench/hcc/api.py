"""The public solver API: HCC for a time-varying linear system, without robots or task files (issue 13 item 2).

Given the deviation dynamics and a stack of output levels in priority order,

    x_{t+1} = A_t x_t + B_t u_t + C_t w_t,   w_t ~ N(0, I),   x_0 ~ N(m_0, Σ_0),
    level i:  y_{i,t} = G_{i,t} x_t  (its first ``n_pos`` rows are "positions"),

:func:`solve` finds the hierarchical covariance-steering policy ``u_t = K_t x_t + k_t`` of docs/method.md §11:
level ``i`` minimises ``E Σ_t y_{i,t}ᵀ Q_i y_{i,t} + E Σ_t u_{i,t}ᵀ R_i u_{i,t}`` with its own input in the null
space of the higher levels' (default: the directions that move no higher output at the next stage), subject to
its terminal covariance bound ``Cov(y^pos_{i,N}) ⪯ Σ^d_i``, its chance constraints and its terminal mean target,
while preserving every higher level's bounds. It returns the gains, the predicted means and covariances per stage
(state and outputs), the status and the certificate (the duality gap of every level).

Example::

    import numpy as np
    from hccbench.hcc import api

    N, dt = 20, 0.05
    A = np.tile(np.array([[1, 0, dt, 0], [0, 1, 0, dt], [0, 0, 1, 0], [0, 0, 0, 1.0]]), (N, 1, 1))
    B = np.tile(np.array([[0, 0], [0, 0], [dt, 0], [0, dt]]), (N, 1, 1))
    system = api.LTVSystem(A, B, noise=0.01 * np.eye(4)[:, 2:], x0_cov=1e-2 * np.diag([1, 1, 0, 0]))
    x = api.Level("x", G=np.eye(4)[[0, 2]], sigma_d=[[2e-3]])  # position x and its velocity
    y = api.Level("y", G=np.eye(4)[[1, 3]], sigma_d=[[4e-3]])
    sol = api.solve(system, [x, y])
    sol.status, sol.K.shape, sol.report.levels[0].certificates["dual_gap"]

Bad input (mismatched shapes, a covariance that is not positive semidefinite, a bound below the noise floor)
raises :class:`~hccbench.errors.UsageError` with one line naming the argument. Solver failures are statuses.
The robot pipeline (:mod:`hccbench.hcc.build`) builds the same :class:`~hccbench.hcc.model.Problem` from a
scenario; this module builds it from arrays and runs the per-stage stack (:mod:`hccbench.hcc.perstage`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import scipy.linalg as sla

from hccbench.conic import SDPSolver
from hccbench.errors import UsageError
from hccbench.hcc import chance as chance_mod
from hccbench.hcc import rows as rows_mod
from hccbench.hcc.bounds import level_bounds
from hccbench.hcc.config import CHANCE_FORMS, CHANCE_STATES, chance_stages
from hccbench.hcc.floors import violation
from hccbench.hcc.model import Level as ModelLevel
from hccbench.hcc.model import LinearModel, Problem, TaskPrediction
from hccbench.hcc.perstage.dual_solve import DualOptions
from hccbench.hcc.perstage.options import SDPOptions
from hccbench.hcc.perstage.results import StackResult, stack_report
from hccbench.hcc.perstage.stack import dual_levels, sdp_levels, solve_stack
from hccbench.hcc.report import SolveReport
from hccbench.sim import psd_factor

METHODS = ("dual", "sdp")


@dataclass(frozen=True)
class LTVSystem:
    """The linear time-varying system (deviation coordinates).

    Attributes:
        A: (N, nx, nx) state matrices.
        B: (N, nx, nu) input matrices.
        noise: Noise factor ``C_t`` (``Cov = C_t C_tᵀ`` per stage): (N, nx, nw) or (nx, nw) for every stage.
        x0_mean: (nx,) initial mean (default zero).
        x0_cov: (nx, nx) initial covariance (default zero), positive semidefinite.
    """

    A: np.ndarray
    B: np.ndarray
    noise: np.ndarray
    x0_mean: np.ndarray | None = None
    x0_cov: np.ndarray | None = None


@dataclass(frozen=True)
class Level:
    """One priority level: an output of the state, its weights and bounds.

    Attributes:
        name: Level name.
        G: Output map ``G_t``: (N+1, d, nx) or (d, nx) for every stage.
        sigma_d: (n_pos, n_pos) terminal covariance bound of the position rows, positive definite.
        n_pos: Position rows (the first ``n_pos`` rows of ``y``; default ``d // 2``, or ``d`` for ``d = 1``).
        Q: (d, d) output weight (default identity).
        R: (nu, nu) weight on the level's own input (default identity).
        eta: Chance level ``η`` (used when the chance form is not ``"off"``).
        eps: Chance radius (None: the nested rule of docs/method.md §4).
        target: (n_pos,) terminal mean of the position rows (default zero: stay on the reference).
        Z: N input bases ``Z_t`` (nu, p_t) of the level's own input (None: identity for the first level,
            the null space of the higher levels' next-stage outputs ``G_{k,t+1} B_t`` for the others).
    """

    name: str
    G: np.ndarray
    sigma_d: np.ndarray
    n_pos: int | None = None
    Q: np.ndarray | None = None
    R: np.ndarray | None = None
    eta: float = 0.99
    eps: float | None = None
    target: np.ndarray | None = None
    Z: Sequence[np.ndarray] | None = None


@dataclass(frozen=True)
class Limit:
    """A chance limit on one linear output of the state: ``P(lower ≤ r x_t ≤ upper) ≥ η`` at every stage given.

    Imposed in the conservative two-sided form ``z σ ≤ κ_i · min(upper − μ, μ − lower)`` with the mean fixed by
    the mean part (:mod:`hccbench.hcc.rows`, (R-1)); a joint position limit of a robot is this with ``r = e_j``.

    Attributes:
        row: (nx,) the output ``r``.
        lower: Lower limit (``-inf``: none).
        upper: Upper limit (``inf``: none).
        eta: Level ``η``.
        stages: Stages ``1..N`` to bound (None: every stage 1..N).
        name: Label prefix (default ``limit{j}``).
    """

    row: np.ndarray
    lower: float = -np.inf
    upper: float = np.inf
    eta: float = 0.99
    stages: Sequence[int] | None = None
    name: str | None = None


@dataclass
class Solution:
    """The hierarchical policy and its linear-model predictions.

    Attributes:
        status: ``"ok"`` or the first failing level's status.
        message: One line.
        K: (N, nu, nx) total feedback gain (None on failure).
        k: (N, nu) total feedforward (None on failure).
        mean: (N+1, nx) predicted state mean (None on failure).
        cov: (N+1, nx, nx) predicted state covariance (None on failure).
        outputs: Per level name the predicted output mean (N+1, d) and covariance (N+1, d, d).
        report: The typed solve report (per level: status, objective, times, ``certificates["dual_gap"]``).
        problem: The problem that was solved.
        result: The per-stage stack result (closed loops, systems; for warm starts and diagnostics).
    """

    status: str
    message: str
    K: np.ndarray | None
    k: np.ndarray | None
    mean: np.ndarray | None
    cov: np.ndarray | None
    outputs: dict[str, TaskPrediction] = field(default_factory=dict)
    report: SolveReport | None = None
    problem: Problem | None = None
    result: StackResult | None = None

    @property
    def ok(self) -> bool:
        """Whether every level was solved."""
        return self.status == "ok"


def _arr(x: object, what: str) -> np.ndarray:
    try:
        a = np.asarray(x, dtype=float)
    except (TypeError, ValueError):
        raise UsageError(f"{what}: expected an array of numbers, got {type(x).__name__}") from None
    if not np.all(np.isfinite(a)):
        raise UsageError(f"{what}: contains non-finite values")
    return a


def _stagewise(M: np.ndarray, T: int, shape: tuple[int, ...], what: str) -> np.ndarray:
    """A constant (shape) or per-stage (T, *shape) array as (T, *shape)."""
    if M.shape == shape:
        return np.broadcast_to(M, (T, *shape)).copy()
    if M.shape == (T, *shape):
        return M
    raise UsageError(f"{what}: expected shape {list(shape)} or {[T, *shape]}, got {list(M.shape)}")


def _psd(M: np.ndarray, what: str, strict: bool = False) -> None:
    if M.ndim != 2 or M.shape[0] != M.shape[1]:
        raise UsageError(f"{what}: expected a square matrix, got shape {list(M.shape)}")
    if not np.allclose(M, M.T, atol=1e-12 * max(1.0, float(np.abs(M).max(initial=0.0)))):
        raise UsageError(f"{what}: matrix is not symmetric")
    lo = float(np.linalg.eigvalsh(M)[0]) if M.size else 0.0
    tol = 1e-12 * max(1.0, float(np.abs(M).max(initial=0.0)))
    if (strict and lo <= 0) or lo < -tol:
        kind = "positive definite" if strict else "positive semidefinite"
        raise UsageError(f"{what}: matrix is not {kind} (smallest eigenvalue {lo:.3g})")


def _model(system: LTVSystem) -> LinearModel:
    A, B = _arr(system.A, "system.A"), _arr(system.B, "system.B")
    if A.ndim != 3 or A.shape[1] != A.shape[2]:
        raise UsageError(f"system.A: expected shape [N, nx, nx], got {list(A.shape)}")
    N, nx = A.shape[0], A.shape[1]
    if B.ndim != 3 or B.shape[:2] != (N, nx):
        raise UsageError(f"system.B: expected shape [{N}, {nx}, nu], got {list(B.shape)}")
    Cw = _arr(system.noise, "system.noise")
    if Cw.ndim not in (2, 3) or Cw.shape[-2] != nx or (Cw.ndim == 3 and Cw.shape[0] != N):
        raise UsageError(f"system.noise: expected shape [{nx}, nw] or [{N}, {nx}, nw], got {list(Cw.shape)}")
    mu0 = np.zeros(nx) if system.x0_mean is None else _arr(system.x0_mean, "system.x0_mean")
    if mu0.shape != (nx,):
        raise UsageError(f"system.x0_mean: expected shape [{nx}], got {list(mu0.shape)}")
    S0 = np.zeros((nx, 0))
    if system.x0_cov is not None:
        P0 = _arr(system.x0_cov, "system.x0_cov")
        if P0.shape != (nx, nx):
            raise UsageError(f"system.x0_cov: expected shape [{nx}, {nx}], got {list(P0.shape)}")
        _psd(P0, "system.x0_cov")
        S0 = psd_factor(P0)
    # the API's coordinates are the deviations themselves: a zero reference (so the policies of
    # hccbench.policies run on the system as given)
    return LinearModel(A, B, Cw, S0, mu0, np.zeros((N + 1, nx)), np.zeros((N, B.shape[2])))


def noise_factor(cov: np.ndarray, what: str = "noise_cov") -> np.ndarray:
    """A thin factor of a noise covariance given per stage (N, nx, nx) or once (nx, nx), checked PSD.

    Returns (N, nx, r) or (nx, r) with ``C Cᵀ = cov`` (r = the largest rank over the stages).
    """
    D = _arr(cov, what)
    if D.ndim == 2:
        _psd(D, what)
        return psd_factor(D)
    if D.ndim != 3:
        raise UsageError(f"{what}: expected shape [nx, nx] or [N, nx, nx], got {list(D.shape)}")
    for t, Dt in enumerate(D):
        _psd(Dt, f"{what}[{t}]")
    fs = [psd_factor(Dt) for Dt in D]
    r = max(f.shape[1] for f in fs)
    return np.stack([np.hstack([f, np.zeros((D.shape[1], r - f.shape[1]))]) for f in fs])


def _level(i: int, lv: Level, model: LinearModel, higher: list[np.ndarray], spec: chance_mod.ChanceSpec) -> ModelLevel:
    N, nx, nu = model.N, model.nx, model.n
    where = f"levels[{i}]"
    G = _stagewise(_arr(lv.G, f"{where}.G"), N + 1, (np.shape(lv.G)[-2], nx), f"{where}.G")
    d = G.shape[1]
    n_pos = lv.n_pos if lv.n_pos is not None else max(d // 2, 1)
    if not 1 <= n_pos <= d:
        raise UsageError(f"{where}.n_pos: expected 1..{d}, got {n_pos}")
    sd = _arr(lv.sigma_d, f"{where}.sigma_d")
    if sd.shape != (n_pos, n_pos):
        raise UsageError(f"{where}.sigma_d: expected shape [{n_pos}, {n_pos}], got {list(sd.shape)}")
    _psd(sd, f"{where}.sigma_d", strict=True)
    Q = np.eye(d) if lv.Q is None else _arr(lv.Q, f"{where}.Q")
    if Q.shape != (d, d):
        raise UsageError(f"{where}.Q: expected shape [{d}, {d}], got {list(Q.shape)}")
    _psd(Q, f"{where}.Q")
    R = np.eye(nu) if lv.R is None else _arr(lv.R, f"{where}.R")
    if R.shape != (nu, nu):
        raise UsageError(f"{where}.R: expected shape [{nu}, {nu}], got {list(R.shape)}")
    _psd(R, f"{where}.R", strict=True)
    target = np.zeros(n_pos) if lv.target is None else _arr(lv.target, f"{where}.target")
    if target.shape != (n_pos,):
        raise UsageError(f"{where}.target: expected shape [{n_pos}], got {list(target.shape)}")
    if lv.Z is not None:
        Z = tuple(_arr(z, f"{where}.Z[{t}]") for t, z in enumerate(lv.Z))
        if len(Z) != N or any(z.ndim != 2 or z.shape[0] != nu for z in Z):
            raise UsageError(f"{where}.Z: expected {N} arrays of shape [{nu}, p_t]")
    elif not higher:
        Z = tuple(np.eye(nu) for _ in range(N))
    else:  # the inputs that move no higher output at the next stage
        Z = tuple(sla.null_space(np.vstack([Gk[t + 1] @ model.B[t] for Gk in higher]), rcond=1e-9) for t in range(N))
    return ModelLevel(lv.name, int(n_pos), G, np.zeros((N + 1, d)), Z, Q, R, sd, spec, target)


def _rows(limits: Sequence[Limit], model: LinearModel) -> tuple[rows_mod.RowBound, ...]:
    out: list[rows_mod.RowBound] = []
    N, nx = model.N, model.nx
    for j, lim in enumerate(limits):
        where = f"limits[{j}]"
        r = _arr(lim.row, f"{where}.row")
        if r.shape != (nx,):
            raise UsageError(f"{where}.row: expected shape [{nx}], got {list(r.shape)}")
        lo, hi = float(lim.lower), float(lim.upper)
        if not lo < hi or (np.isinf(lo) and np.isinf(hi)):
            raise UsageError(f"{where}: expected lower < upper with at least one finite, got [{lo}, {hi}]")
        if not 0.0 < float(lim.eta) < 1.0:
            raise UsageError(f"{where}.eta: expected a number in (0, 1), got {lim.eta!r}")
        stages = list(range(1, N + 1)) if lim.stages is None else [int(t) for t in lim.stages]
        if any(not 1 <= t <= N for t in stages):
            raise UsageError(f"{where}.stages: expected stages in 1..{N}, got {stages}")
        name = lim.name or f"limit{j}"
        out += rows_mod.state_rows(r[None, :], [lo], [hi], float(lim.eta), stages, names=[name])
    return tuple(out)


def build_problem(
    system: LTVSystem,
    levels: Sequence[Level],
    *,
    chance: str = "off",
    chance_state: str = "full",
    terminal_chance: bool = False,
    preserve: bool = True,
    margin: float = 0.95,
    chance_margin: float | None = None,
    limits: Sequence[Limit] = (),
) -> Problem:
    """The :class:`~hccbench.hcc.model.Problem` of an LTV system and its levels (validated; see :func:`solve`)."""
    if chance not in CHANCE_FORMS:
        raise UsageError(f"chance: '{chance}' is not one of {', '.join(CHANCE_FORMS)}")
    if chance_state not in CHANCE_STATES:
        raise UsageError(f"chance_state: '{chance_state}' is not one of {', '.join(CHANCE_STATES)}")
    for key, v in (("margin", margin), ("chance_margin", chance_margin)):
        if v is not None and not 0.0 < float(v) <= 1.0:
            raise UsageError(f"{key}: expected a number in (0, 1], got {v!r}")
    if not levels:
        raise UsageError("levels: expected at least one level")
    model = _model(system)
    N = model.N
    ds = [int(np.shape(lv.G)[-2]) for lv in levels]
    n_pos = [lv.n_pos if lv.n_pos is not None else max(d // 2, 1) for lv, d in zip(levels, ds, strict=True)]
    specs = chance_mod.specs(
        [lv.eta for lv in levels], n_pos, [lv.eps for lv in levels], chance, chance_state,
        chance_stages(N, terminal_chance), ds,
    )  # fmt: skip
    out: list[ModelLevel] = []
    for i, (lv, spec) in enumerate(zip(levels, specs, strict=True)):
        out.append(_level(i, lv, model, [x.G for x in out], spec))
    tf = float(margin) if preserve else 1.0
    cf = (float(margin if chance_margin is None else chance_margin)) if preserve else 1.0
    rows = _rows(limits, model)
    problem = Problem(model, tuple(out), preserve, tf, cf, None, False, 1.0, rows)
    for i in range(problem.m):  # a bound below its noise floor is bad input here
        for b in level_bounds(problem, i):
            msg = violation(problem, b, where="")
            if msg:
                raise UsageError(f"levels[{b.level}].{'sigma_d' if b.kind == 'terminal' else 'eps'}: {msg}")
    return problem


def solve(
    system: LTVSystem,
    levels: Sequence[Level],
    *,
    method: str = "dual",
    solver: SDPSolver | None = None,
    chance: str = "off",
    chance_state: str = "full",
    terminal_chance: bool = False,
    preserve: bool = True,
    margin: float = 0.95,
    chance_margin: float | None = None,
    limits: Sequence[Limit] = (),
    time_limit: float | None = None,
    dual: DualOptions | None = None,
    sdp: SDPOptions | None = None,
) -> Solution:
    """Solve hierarchical covariance control for an LTV system (state hierarchy, docs/method.md §11).

    Args:
        system: The dynamics, noise and initial distribution.
        levels: Output levels in priority order.
        method: ``"dual"`` (the Riccati dual method of ``hcc-fast``, default; ``solver`` is its SDP fallback) or
            ``"sdp"`` (the per-stage SDP of ``hcc-sf`` on ``solver``).
        solver: SDP back-end (needed for ``"sdp"``; None: no fallback for ``"dual"``).
        chance: Chance-constraint form of every level: ``"off"`` (default), ``"lmax"`` or ``"trace"``.
        chance_state: ``"full"`` output or ``"position"`` rows.
        terminal_chance: Also constrain stage N.
        preserve: Re-impose the higher levels' bounds (docs/method.md 3.5).
        margin: Own terminal bound factor when preserving.
        chance_margin: Own chance bound factor when preserving (None: ``margin``).
        limits: Chance limits on linear outputs of the state (:class:`Limit`), imposed by every level on the
            total closed loop.
        time_limit: Seconds for the whole stack.
        dual: Dual-method settings.
        sdp: SDP settings (``"sdp"``, and the dual's fallback).

    Returns:
        The :class:`Solution` (failures are statuses).

    Raises:
        UsageError: Bad input, naming the argument (shapes, a covariance that is not PSD, a bound below the
            noise floor, an unknown method or form).
    """
    if method not in METHODS:
        raise UsageError(f"method: '{method}' is not one of {', '.join(METHODS)}")
    if method == "sdp" and solver is None:
        raise UsageError("solver: method 'sdp' needs an SDP back-end (e.g. hccbench.conic.make_solver('clarabel'))")
    problem = build_problem(
        system, levels, chance=chance, chance_state=chance_state, terminal_chance=terminal_chance,
        preserve=preserve, margin=margin, chance_margin=chance_margin, limits=limits,
    )  # fmt: skip
    level_solver = dual_levels(dual, solver, sdp) if method == "dual" else sdp_levels(solver, sdp)  # type: ignore[arg-type]
    res = solve_stack(problem, level_solver, hierarchy="state", time_limit=time_limit)
    backend = "" if solver is None else solver.spec
    report = stack_report(res, "api", backend, {"method": method, "chance": chance, "margin": margin})
    if res.status != "ok" or res.loop is None or res.mean is None or res.Sigma is None:
        return Solution(res.status, res.message, None, None, None, None, {}, report, problem, res)
    outputs = {}
    for lv in problem.levels:
        mean = np.einsum("tdx,tx->td", lv.G, res.mean)
        cov = np.einsum("tdx,txy,tey->tde", lv.G, res.Sigma, lv.G)
        outputs[lv.name] = TaskPrediction(mean, 0.5 * (cov + np.swapaxes(cov, 1, 2)))
    return Solution("ok", "", res.loop.H.copy(), res.loop.v.copy(), res.mean, res.Sigma, outputs, report, problem, res)
