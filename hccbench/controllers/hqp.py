"""Hierarchical QP baseline (Escande/Mansard style, one HQP per control step; docs/method.md 6.3).

Decision ``z = (q̈, τ) ∈ R^{2n}``. With the hard constraints

    M q̈ − τ = −b                                   (dynamics, always)
    −τ_max ≤ τ ≤ τ_max                             (when the scenario sets ``torque_limit``)
    q_lo ≤ q + Δt q̇ + c Δt² q̈ ≤ q_hi                (when ``stack.joint_limits``; see below)

level ``k = 1..m`` solves

    min_z  ‖J_k q̈ + J̇_k q̇ − a_k‖² + ρ‖z‖²
    s.t.   hard constraints,   J_j q̈ + J̇_j q̇ − a_j = e_j^*   for all j < k,

where ``e_j^* = J_j q̈_j^* + J̇_j q̇ − a_j`` is the optimal residual of level ``j``. Since every later optimum
keeps the earlier residuals, the accumulated equalities are the same set as
``J_{<k} q̈ = J_{<k} q̈_{k−1}^*`` (``J_{<k}`` the stacked higher Jacobians, ``q̈_{k−1}^*`` the previous level's
optimum), i.e. ``q̈ − q̈_{k−1}^* ∈ null(J_{<k})``. With active-set back-ends (default) they are eliminated
exactly with an orthonormal null-space basis ``N`` of ``J_{<k}`` (SVD, relative rank tolerance
``rank_tol``; robust for conflicting, linearly dependent tasks): ``z = z_{k−1}^* + [N; M N] y`` satisfies
the dynamics and all higher residuals by construction, and each level is a small QP in ``y`` with the
bounds as its only constraints.
The literal equality-constrained form gives the same solutions and is used for proximal/interior back-ends
(see :func:`hqp_step`, setting ``formulation``). All inequalities of this stack are hard constraints
(level 0), never task levels, so there are no inequality slacks to freeze. Once ``J_{<k}`` has rank ``n``
the accelerations are fully determined and the remaining levels are skipped.

**Damping (addition).** Near a singularity of the stacked Jacobian a strict hierarchy asks for unbounded
accelerations (the DIPC paper scenario, whose goals are mutually unreachable, drives the arm there: with the
plain HQP the joint velocities reach about 850 rad/s by τ = N and 21 of 50 noisy runs diverge). The optional
setting ``damping = [λ_1, …]`` adds ``λ_k² ‖q̈ − q̈_{k−1}^*‖²`` to level k (damped least squares on the change
made by that level); the default 0 is the plain docs/method.md 6.3 HQP.

Desired task accelerations are those of the OSC (docs/method.md 6.2, same gains and spline references):
``a_k = ϑ̈^ref_k + K_d(ϑ̇^ref_k − J_k q̇) + K_p(ϑ^ref_k − g_k(q))``. The torque ``τ`` of the last solved level
is applied.

**Joint position limits (choice).** One-step look-ahead with the plant's own integrator: with constant
``q̈`` over one interval and ``n_sub`` semi-implicit Euler substeps, ``q(t+Δt) = q + Δt q̇ + c Δt² q̈`` with
``c = (n_sub + 1)/(2 n_sub)`` exactly (``c → ½`` for ``n_sub → ∞``, the textbook ``½Δt²``). The bound is a box
on ``q̈``, skipped for infinite limits. It does not look further ahead (no braking-distance term), so a joint
moving fast towards its limit may need more torque than allowed; that QP is infeasible and handled as below.

**Failures.** A level whose QP fails (``solve_qp`` returns None or a non-finite point) ends the step with the
previous level's solution; for level 1 the fallback is the bias compensation ``τ = clip(b, ±τ_max)``,
``q̈ = M^{-1}(τ − b)``. Failures are counted per level in the policy's ``info`` (shared with
:attr:`Policy.info`, so it holds the counts after the rollout), never raised.

The applied torque is clipped to ``±τ_max`` (a no-op up to the solver tolerance; it prevents the simulator
from counting round-off as clipping); violations larger than ``1e-6`` are counted in ``info``.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
import qpsolvers
import scipy.sparse as sp

from hccbench.controller import Controller, Policy
from hccbench.errors import UsageError
from hccbench.settings import nonnegative, option, positive
from hccbench.sim import BatchPolicy

if TYPE_CHECKING:
    from hccbench.conic import SDPSolver
    from hccbench.scenario import Scenario

DEFAULT_RHO = 1e-6  # regulariser weight ρ on ‖z‖² (docs/method.md 6.3)
DEFAULT_RANK_TOL = 1e-9  # relative singular-value threshold of the accumulated equality rows
FORMULATIONS = ("auto", "nullspace", "equality")
ACTIVE_SET_SOLVERS = ("daqp", "quadprog", "qpoases")  # "auto": null-space form for these, equality otherwise
BOUND_VIOLATION_TOL = 1e-6  # N·m; larger excess of |τ| over τ_max is counted as a solver violation

# Tolerances for the iterative back-ends (ecosystem.md 4: osqp/scs/proxqp defaults are far too loose for an
# HQP, whose levels are chained through exact equalities). User options (`qp_options`) override these.
_SOLVER_DEFAULTS: dict[str, dict[str, Any]] = {
    # proxqp: with its default proximal step (1e-6, the size of our ρ) it declares the ρ-regularised QP dual
    # infeasible after one iteration; a tiny proximal step fixes that (checked on the DIPC and the UR5).
    "proxqp": {"eps_abs": 1e-9, "eps_rel": 0.0, "rho": 1e-12},
    "osqp": {
        "eps_abs": 1e-9,
        "eps_rel": 1e-9,
        "eps_prim_inf": 1e-14,
        "eps_dual_inf": 1e-14,
        "polish": True,
        "max_iter": 100_000,
    },
    "scs": {"eps_abs": 1e-9, "eps_rel": 1e-9, "max_iters": 100_000},
    "clarabel": {"tol_gap_abs": 1e-10, "tol_gap_rel": 1e-10, "tol_feas": 1e-10},
}


def available_qp_solvers() -> list[str]:
    """QP back-ends that qpsolvers can use in this environment."""
    return list(qpsolvers.available_solvers)


def check_qp_solver(name: str) -> str:
    """Validate a qpsolvers back-end name.

    Raises:
        UsageError: Unknown or not installed back-end (the message lists the available ones).
    """
    valid = available_qp_solvers()
    if name not in valid:
        raise UsageError(f"qp_solver '{name}' is not available (valid: {', '.join(sorted(valid))})")
    return name


def integrator_coefficient(substeps: int) -> float:
    """``c`` with ``q(t+Δt) = q + Δt q̇ + c Δt² q̈`` for ``n_sub`` semi-implicit Euler substeps.

    ``q_{j+1} = q_j + h q̇_{j+1}``, ``q̇_j = q̇ + j h q̈`` ⇒ ``q_n = q + n h q̇ + h² q̈ n(n+1)/2``, and with
    ``h = Δt/n``: ``c = (n + 1)/(2n)``.
    """
    return (substeps + 1) / (2.0 * substeps)


def joint_limit_accel_bounds(
    q: np.ndarray,
    v: np.ndarray,
    q_lower: np.ndarray,
    q_upper: np.ndarray,
    dt: float,
    coef: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Box on ``q̈`` keeping the next-step position ``q + Δt q̇ + coef Δt² q̈`` inside ``[q_lo, q_hi]``.

    Args:
        q: Joint positions (n,), rad or m.
        v: Joint velocities (n,).
        q_lower: Lower limits (n,) (−inf allowed).
        q_upper: Upper limits (n,) (+inf allowed).
        dt: Control interval Δt (s).
        coef: Integrator coefficient ``c`` (:func:`integrator_coefficient`).

    Returns:
        ``(lo, hi)`` acceleration bounds (n,), rad/s²; infinite where the limit is infinite.
    """
    pred = q + dt * v
    scale = coef * dt * dt
    with np.errstate(invalid="ignore"):
        lo = np.where(np.isfinite(q_lower), (q_lower - pred) / scale, -np.inf)
        hi = np.where(np.isfinite(q_upper), (q_upper - pred) / scale, np.inf)
    return lo, hi


@dataclass
class HQPResult:
    """Solution of one HQP step.

    Attributes:
        qdd: Joint accelerations q̈ of the last solved level (n,).
        tau: Torques τ of the last solved level (n,).
        levels_solved: Number of levels whose QP succeeded (or were skipped because q̈ was already fixed).
        failed_level: 1-based level whose QP failed, or 0.
        solves: Number of QPs actually solved.
    """

    qdd: np.ndarray
    tau: np.ndarray
    levels_solved: int
    failed_level: int
    solves: int


def _split_space(Jst: np.ndarray, n: int, rank_tol: float) -> tuple[np.ndarray, np.ndarray]:
    """Orthonormal row-space rows ``V_rᵀ`` (r x n) and null-space columns ``N`` (n x (n−r)) of ``Jst``.

    Singular values ``≤ rank_tol · s_max`` count as zero.
    """
    if Jst.shape[0] == 0:
        return np.zeros((0, n)), np.eye(n)
    _, s, Vt = np.linalg.svd(Jst, full_matrices=True)
    r = int(np.count_nonzero(s > rank_tol * s[0])) if s.size and s[0] > 0.0 else 0
    return Vt[:r], Vt[r:].T


def _solve(
    P: np.ndarray,
    q: np.ndarray,
    G: np.ndarray | None,
    h: np.ndarray | None,
    A: np.ndarray | None,
    b: np.ndarray | None,
    solver: str,
    options: dict[str, Any],
    sparse: bool,
    initvals: np.ndarray | None = None,
) -> np.ndarray | None:
    """One QP ``min ½xᵀPx + qᵀx s.t. Gx ≤ h, Ax = b`` through ``qpsolvers.solve_qp``; None on any failure."""
    solve_qp = qpsolvers.solve_qp
    if sparse:
        P, G, A = (None if X is None else sp.csc_matrix(X) for X in (P, G, A))  # type: ignore[assignment]
    try:
        if sparse:
            with warnings.catch_warnings():  # back-end chatter (e.g. "dual infeasible") is a returned None
                warnings.simplefilter("ignore")
                x = solve_qp(P, q, G=G, h=h, A=A, b=b, solver=solver, initvals=initvals, **options)
        else:
            x = solve_qp(P, q, G=G, h=h, A=A, b=b, solver=solver, initvals=initvals, **options)
    except Exception:  # noqa: BLE001 - a back-end error is a failed level, never a crash
        return None
    if x is None or not np.all(np.isfinite(x)):
        return None
    return np.asarray(x, dtype=float)


def hqp_step(
    M: np.ndarray,
    b: np.ndarray,
    Js: list[np.ndarray],
    drifts: list[np.ndarray],
    accels: list[np.ndarray],
    solver: str = "daqp",
    rho: float = DEFAULT_RHO,
    tau_limit: np.ndarray | None = None,
    qdd_bounds: tuple[np.ndarray, np.ndarray] | None = None,
    options: dict[str, Any] | None = None,
    rank_tol: float = DEFAULT_RANK_TOL,
    damping: tuple[float, ...] | list[float] | None = None,
    formulation: str = "auto",
) -> HQPResult:
    """Strict-priority HQP (docs/method.md 6.3) for one state.

    Level k's objective on ``z = (q̈, τ)`` is ``½‖[J_k 0] z + (J̇_k q̇ − a_k)‖² + ½ρ‖z‖²`` (the factor ½ on both
    terms leaves the minimiser unchanged). Two exactly equivalent ways to impose the equalities
    ``M q̈ − τ = −b`` and ``V_rᵀ q̈ = V_rᵀ q̈_{k−1}^*`` (higher levels):

    - ``"nullspace"``: ``z = z_{k−1}^* + Z y`` with ``Z = [N; M N]``, ``N`` an orthonormal basis of
      ``null(J_{<k})``, so every equality holds by construction and the QP in ``y`` (n − r variables) has only
      the bound rows ``lb ≤ z_{k−1}^* + Z y ≤ ub``. For k ≥ 2 the right-hand sides are clamped at 0 so that
      ``y = 0`` (the previous optimum) is always feasible despite solver round-off. This is the classic HQP
      implementation; it avoids degenerate equality-plus-active-bound systems, which DAQP (as called by
      qpsolvers) can declare infeasible when the bounds leave a single feasible point.
    - ``"equality"``: the literal form, equality rows ``[M −I; V_rᵀ 0] z = [−b; V_rᵀ q̈_{k−1}^*]`` and the
      bounds as ``G z ≤ h`` (for k ≥ 2 relaxed to contain ``z_{k−1}^*``, and warm-started there).
      Proximal/interior back-ends are more reliable on this form: on the reduced form (curvature ρ in null
      directions, bound rows with zero right-hand side) proxqp reported false infeasibility in 14-54 of 270
      random UR5/DIPC problems, on this form in 4 of 270 (level 2 with active torque bounds; the previous
      optimum, given as warm start, is feasible); clarabel 0, osqp 3, scs 42 (then the level falls back).
    - ``"auto"`` (default): ``"nullspace"`` for active-set back-ends (:data:`ACTIVE_SET_SOLVERS`),
      ``"equality"`` for the others.

    Args:
        M: Inertia (n, n).
        b: Bias torques (n,), N·m.
        Js: Task Jacobians (n_k, n), priority order.
        drifts: ``J̇_k q̇`` per task (n_k,).
        accels: Desired task accelerations ``a_k`` (n_k,).
        solver: qpsolvers back-end name.
        rho: Regulariser weight ρ on ‖z‖².
        tau_limit: Symmetric torque bound (n,) (inf entries: unbounded) or None.
        qdd_bounds: ``(lo, hi)`` box on q̈ (joint limits) or None.
        options: Extra keyword arguments for the back-end (default: tight tolerances for iterative ones).
        rank_tol: Relative rank tolerance of the accumulated task equalities.
        damping: Optional ``λ_k`` per level: adds ``λ_k² ‖q̈ − q̈_{k−1}^*‖²`` to level k's objective
            (damped least squares on the change this level makes; 0 = the plain docs/method.md 6.3 HQP).
        formulation: ``"auto"``, ``"nullspace"`` or ``"equality"`` (see above).

    Returns:
        The last solved level's ``(q̈, τ)`` with counters.
    """
    n = M.shape[0]
    nz = 2 * n
    if formulation == "auto":
        formulation = "nullspace" if solver in ACTIVE_SET_SOLVERS else "equality"
    opts = dict(_SOLVER_DEFAULTS.get(solver, {}))
    if options:
        opts.update(options)
    sparse = solver not in qpsolvers.dense_solvers

    # box on z = (q̈, τ); only finite entries become rows
    lb = np.full(nz, -np.inf)
    ub = np.full(nz, np.inf)
    if qdd_bounds is not None:
        lb[:n], ub[:n] = qdd_bounds
    if tau_limit is not None:
        lim = np.broadcast_to(np.asarray(tau_limit, dtype=float), (n,))
        lb[n:], ub[n:] = -lim, lim
    up = np.flatnonzero(np.isfinite(ub))
    lo = np.flatnonzero(np.isfinite(lb))

    # level-0 fallback: bias compensation within the torque bound (satisfies M q̈ − τ = −b)
    tau0 = b.copy() if tau_limit is None else np.clip(b, lb[n:], ub[n:])
    z = np.concatenate([np.linalg.solve(M, tau0 - b), tau0])

    P = np.empty((nz, nz))
    q = np.zeros(nz)
    Jst = np.zeros((0, n))
    solved = 0
    solves = 0
    for k, (J, dJv, a) in enumerate(zip(Js, drifts, accels, strict=True)):
        Vr, Nr = _split_space(Jst, n, rank_tol)
        if Nr.shape[1] == 0:  # q̈ fully determined by higher levels
            solved = len(Js)
            break
        # ½‖[J 0] z + (J̇q̇ − a)‖² + ½ρ‖z‖² (+ ½λ²‖q̈ − q̈_{k−1}^*‖²)
        lam2 = 0.0 if damping is None else float(damping[k]) ** 2
        if formulation == "equality":
            P.fill(0.0)
            P[:n, :n] = J.T @ J
            P[np.diag_indices(nz)] += rho
            P[np.diag_indices(n)] += lam2
            q[:n] = J.T @ (dJv - a) - lam2 * z[:n]
            q[n:] = 0.0
            r = Vr.shape[0]
            A = np.zeros((n + r, nz))
            A[:n, :n] = M
            A[:n, n:] = -np.eye(n)
            A[n:, :n] = Vr
            beq = np.concatenate([-b, Vr @ z[:n]])
            G = np.vstack([np.eye(nz)[up], -np.eye(nz)[lo]]) if up.size + lo.size else None
            h = None
            if G is not None:
                h = np.concatenate([ub[up], -lb[lo]])
                if k > 0:  # keep the previous optimum feasible despite its round-off (as in "nullspace")
                    h = np.maximum(h, np.concatenate([z[up], -z[lo]]))
            x = _solve(P, q, G, h, A, beq, solver, opts, sparse, z if k > 0 else None)
        else:
            # z = z0 + Z y, Z = [N; M N] (keeps M q̈ − τ and J_{<k} q̈ fixed), N orthonormal, z0 = z_{k−1}^*:
            # Hessian JNᵀJN + ρ(I + (MN)ᵀMN) + λ²I, gradient JNᵀ(J q̈0 + J̇q̇ − a) + ρ(Nᵀq̈0 + (MN)ᵀτ0)
            MN = M @ Nr
            JN = J @ Nr
            Py = JN.T @ JN + rho * (MN.T @ MN)
            Py[np.diag_indices(Nr.shape[1])] += rho + lam2
            qy = JN.T @ (J @ z[:n] + dJv - a) + rho * (Nr.T @ z[:n] + MN.T @ z[n:])
            Z = np.vstack([Nr, MN])
            if up.size + lo.size:
                G = np.vstack([Z[up], -Z[lo]])
                h = np.concatenate([ub[up] - z[up], z[lo] - lb[lo]])
                if k > 0:
                    np.maximum(h, 0.0, out=h)
            else:
                G = h = None
            y = _solve(Py, qy, G, h, None, None, solver, opts, sparse)
            x = None if y is None else z + Z @ y
        solves += 1
        if x is None:
            return HQPResult(z[:n].copy(), z[n:].copy(), solved, k + 1, solves)
        z = x
        solved = k + 1
        Jst = np.vstack([Jst, J])
    return HQPResult(z[:n].copy(), z[n:].copy(), solved, 0, solves)


class HQPPolicy(BatchPolicy):
    """HQP run sample by sample; ``info`` accumulates QP counters over every call of :meth:`act`."""

    def __init__(
        self,
        scenario: Scenario,
        kp: float,
        kd: float,
        solver: str,
        rho: float,
        options: dict[str, Any] | None = None,
        rank_tol: float = DEFAULT_RANK_TOL,
        damping: tuple[float, ...] | None = None,
        formulation: str = "auto",
        null_damping: float = 0.0,
    ):
        self.sc, self.kp, self.kd = scenario, kp, kd
        self.damping, self.formulation = damping, formulation
        self.solver, self.rho, self.options, self.rank_tol = solver, rho, options, rank_tol
        st = scenario.stack
        self.specs = [t.map for t in st.tasks]
        tl = scenario.torque_limit
        self.tau_limit = None if tl is None or not np.isfinite(tl).any() else np.asarray(tl, dtype=float)
        self.joint_limits = bool(st.joint_limits)
        self.coef = integrator_coefficient(st.substeps)
        m = len(st.tasks)
        self.null_damping = float(null_damping)
        self.null_level = sum(t.dim for t in st.tasks) < scenario.robot.n  # a residual null space exists
        self.info: dict[str, Any] = {
            "qp_solver": solver,
            "rho": rho,
            "formulation": formulation,
            "damping": [0.0] * m if damping is None else [float(x) for x in damping],
            "torque_bounds": self.tau_limit is not None,
            "joint_limits": self.joint_limits,
            "qp_steps": 0,
            "qp_solves": 0,
            "qp_failures": 0,
            "qp_failures_by_level": [0] * m,
            "qp_bound_violations": 0,
            "null_level": self.null_level,
        }
        if self.null_level:
            self.info["qp_failures_by_level"].append(0)

    def step(self, k: int, x: np.ndarray) -> HQPResult:
        """The HQP solution for one state at stage ``k``."""
        sc = self.sc
        robot, n = sc.robot, sc.robot.n
        q, v = x[:n], x[n:]
        quant = robot.task_quantities(q, v, self.specs)
        t = k * sc.stack.dt
        Js, drifts, accs = [], [], []
        for (g, J, dJv), ref in zip(quant, sc.refs, strict=True):
            pr, vr, ar = ref(t)
            accs.append(ar + self.kd * (vr - J @ v) + self.kp * (pr - g))  # a_k as in OSC (6.2)
            Js.append(J)
            drifts.append(dJv)
        damping = self.damping
        if self.null_level:
            # final level: hold the residual null space still (q̈ = −K_v q̇), the acceleration-level
            # counterpart of the OSC's null-space bias compensation (without it, ρ‖z‖² trades q̈ against τ
            # there and a redundant arm sags under gravity and drifts)
            Js.append(np.eye(n))
            drifts.append(np.zeros(n))
            accs.append(-self.null_damping * v)
            damping = None if damping is None else (*damping, 0.0)
        M = robot.mass_matrix(q)
        b = robot.bias(q, v)
        bounds = None
        if self.joint_limits:
            bounds = joint_limit_accel_bounds(q, v, robot.q_lower, robot.q_upper, sc.stack.dt, self.coef)
        return hqp_step(
            M,
            b,
            Js,
            drifts,
            accs,
            self.solver,
            self.rho,
            self.tau_limit,
            bounds,
            self.options,
            self.rank_tol,
            damping,
            self.formulation,
        )

    def torque(self, k: int, x: np.ndarray) -> np.ndarray:
        """Applied torque for one state (counters updated)."""
        info = self.info
        res = self.step(k, x)
        info["qp_steps"] += 1
        info["qp_solves"] += res.solves
        if res.failed_level:
            info["qp_failures"] += 1
            info["qp_failures_by_level"][res.failed_level - 1] += 1
        tau = res.tau
        if self.tau_limit is not None:
            if np.any(np.abs(tau) > self.tau_limit + BOUND_VIOLATION_TOL):
                info["qp_bound_violations"] += 1
            tau = np.clip(tau, -self.tau_limit, self.tau_limit)
        return tau

    def act(self, k: int, X: np.ndarray) -> np.ndarray:
        """Torques (S, n) for a batch of states; non-finite states get zero torque (the run has diverged)."""
        n = self.sc.robot.n
        U = np.zeros((X.shape[0], n))
        for s, x in enumerate(X):
            if np.all(np.isfinite(x)):
                U[s] = self.torque(k, x)
        return U


@dataclass(frozen=True)
class HQPSettings:
    """Settings of ``hqp`` (None: the stack's ``[osc]`` gains and ``[hqp]`` values)."""

    qp_solver: str = option("daqp", "qpsolvers back-end", kind="str")
    rho: float = option(DEFAULT_RHO, "regulariser weight on ‖z‖²", kind="float", check=positive, what="a number > 0")
    kp: float | None = option(None, "task proportional gain (1/s²)", kind="float", check=positive,
                              what="a positive number")  # fmt: skip
    kd: float | None = option(None, "task derivative gain (1/s)", kind="float", check=positive,
                              what="a positive number")  # fmt: skip
    qp_options: dict[str, Any] = option({}, "back-end keyword arguments", kind="table",
                                        what="a table of solver options")  # fmt: skip
    rank_tol: float = option(DEFAULT_RANK_TOL, "relative rank tolerance of the accumulated equalities",
                             kind="float", check=positive, what="a positive number")  # fmt: skip
    damping: tuple[float, ...] | None = option(
        None, "damping λ_k per level (one per task)", kind="floats", check=lambda v: all(x >= 0 for x in v),
        what="a list of numbers >= 0 (one per task)",
    )  # fmt: skip
    formulation: str = option("auto", "null-space or equality form of the levels", kind="str", choices=FORMULATIONS)
    null_damping: float | None = option(None, "K_v of the final null-space level (1/s)", kind="float",
                                        check=nonnegative, what="a number >= 0")  # fmt: skip


class HQP(Controller):
    """Strict hierarchical QP per control step on ``z = (q̈, τ)`` tracking the OSC's spline references.

    Settings: :class:`HQPSettings` (``qp_solver``, ``rho``, ``kp``/``kd`` (default: the stack's OSC gains),
    ``qp_options``, ``rank_tol``, ``damping`` (default: the stack's ``[hqp] damping``, else the strict HQP; see
    :func:`hqp_step`), ``formulation`` (see :func:`hqp_step`), ``null_damping`` (K_v in 1/s of the final
    null-space level ``q̈ = −K_v q̇``, added when the stacked task dimension is below n; default: the stack's)).
    """

    name = "hqp"
    description = "Hierarchical QP per control step (Escande/Mansard), torque and joint-limit bounds"
    uses_sdp = False
    settings_type = HQPSettings

    def __init__(self, **settings: Any):
        super().__init__(**settings)
        check_qp_solver(self.config.qp_solver)

    def make_policy(self, scenario: Scenario) -> HQPPolicy:
        """The HQP policy with the stack's gains (settings may override them).

        Raises:
            UsageError: A ``damping`` list whose length is not the number of tasks.
        """
        st, s = scenario.stack, self.config
        damp = st.hqp_damping if s.damping is None else s.damping
        if damp is not None and len(damp) != len(st.tasks):
            raise UsageError(
                f"hqp setting damping has {len(damp)} entries; stack '{st.name}' has {len(st.tasks)} tasks"
            )
        return HQPPolicy(
            scenario,
            float(st.kp if s.kp is None else s.kp),
            float(st.kd if s.kd is None else s.kd),
            s.qp_solver,
            float(s.rho),
            dict(s.qp_options) or None,
            float(s.rank_tol),
            None if damp is None else tuple(float(x) for x in damp),
            s.formulation,
            float(st.hqp_null_damping if s.null_damping is None else s.null_damping),
        )

    def prepare(self, scenario: Scenario, solver: SDPSolver | None = None) -> Policy:
        """HQP needs no offline work; ``info`` is the policy's live counter dict."""
        pol = self.make_policy(scenario)
        return Policy(pol, info=pol.info)
