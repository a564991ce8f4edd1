"""A scenario made into an HCC :class:`~hccbench.hcc.model.Problem` (docs/method.md sections 1-4).

Linearises the plant along the scenario's noise-free reference ``(X_ref, U_ref)`` (exact Jacobians of the
discrete map, :func:`hccbench.sim.linearize`), takes the task output maps ``G_{i,τ}`` (S-3) and reference task
states along it, the null-space bases ``Z_{i,τ}`` of ``J_{<i} M^{-1}`` (S-7), the noise factor ``C_τ``, the
initial factor, the chance specifications (:func:`hccbench.hcc.chance.stack_specs`), the terminal mean targets
(``[hcc] target``) and the margins of the stack's ``[hcc]`` table. This is the only place where the HCC layer
reads a robot, a plant or a task stack; the public solver API (:mod:`hccbench.hcc.api`) builds the same problem
from arrays, and a receding-horizon controller builds it from a slice of a trajectory and a measured state
(:func:`problem` with ``X``, ``U``, ``x0``).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

from hccbench.hcc.chance import stack_specs
from hccbench.hcc.config import HCCConfig
from hccbench.hcc.model import Level, LinearModel, Problem
from hccbench.hcc.nullspace import nullspace_basis
from hccbench.hcc.rows import RowBound, joint_limit_rows
from hccbench.hcc.torque import TorqueLimits
from hccbench.sim import linearize, psd_factor

if TYPE_CHECKING:
    from hccbench.robot import Robot, TaskMapSpec
    from hccbench.sim import Plant


UNLIMITED = 1e10  # rad: a URDF joint limit at least this large is "none" (Pinocchio's ±DBL_MAX)


class Scenario(Protocol):
    """What the HCC layer reads of a scenario (:class:`hccbench.scenario.Scenario` is one)."""

    stack: Any
    robot: Robot
    plant: Plant
    q_mean: np.ndarray
    torque_limit: np.ndarray | None
    X_ref: np.ndarray
    U_ref: np.ndarray


def task_output_maps(robot: Robot, X: np.ndarray, spec: TaskMapSpec) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Task output Jacobians along a trajectory (S-3) of one task map (:func:`output_maps` for one spec)."""
    return output_maps(robot, X, [spec])[0]


def output_maps(
    robot: Robot, X: np.ndarray, specs: list[TaskMapSpec], derivative: str = "fd"
) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Task output Jacobians of several task maps along a trajectory (S-3), every task map per kinematics pass.

    ``G_τ = ∂h/∂x (x^d_τ) = [[J, 0], [∂(J q̇)/∂q, J]]``, ``h(x) = [g(q); J(q) q̇]``. ``derivative="fd"`` (default):
    ``∂(J q̇)/∂q`` by the central differences of :meth:`hccbench.robot.Robot.task_output_jacobian` (step 1e-6),
    bit for bit, with the ``2n`` perturbed kinematics passes of a stage shared by all task maps (they were one set
    per task map: most of the Panda's preparation, issue 13). ``"analytic"``: Pinocchio's derivatives
    (:meth:`~hccbench.robot.Robot.task_output_jacobians`, one pass per stage, agreeing with ``"fd"`` to ~5e-10,
    tested) - not the default because the history SDP on Clarabel is sensitive to those last digits (measured:
    tests/test_hcc_sdp.py's LQR case turns from optimal to inaccurate).

    Args:
        robot: Robot model.
        X: States (N+1, 2n).
        specs: Task maps.
        derivative: ``"fd"`` or ``"analytic"``.

    Returns:
        Per spec: ``G`` (N+1, 2n_i, 2n), the reference task state ``h(x^d_τ)`` (N+1, 2n_i) and ``J`` (N+1, n_i, n).
    """
    if derivative not in ("fd", "analytic"):
        raise ValueError(f"unknown derivative '{derivative}' (valid: fd, analytic)")
    n = robot.n
    eps = 1e-6  # as Robot.task_output_jacobian
    Gs: list[list[np.ndarray]] = [[] for _ in specs]
    hs: list[list[np.ndarray]] = [[] for _ in specs]
    Js: list[list[np.ndarray]] = [[] for _ in specs]
    for x in X:
        q, v = x[:n], x[n:]
        quant = robot.task_quantities(q, v, specs)
        if derivative == "analytic":
            G_all = robot.task_output_jacobians(q, v, specs, quant)
        else:
            dJv = [np.zeros((s.dim, n)) for s in specs]
            for j in range(n):
                e = np.zeros(n)
                e[j] = eps
                plus = robot.task_jacobians(q + e, specs)
                minus = robot.task_jacobians(q - e, specs)
                for k in range(len(specs)):
                    dJv[k][:, j] = (plus[k] @ v - minus[k] @ v) / (2 * eps)
            G_all = []
            for (_, J, _), d in zip(quant, dJv, strict=True):
                ni = J.shape[0]
                G = np.zeros((2 * ni, 2 * n))
                G[:ni, :n] = J
                G[ni:, :n] = d
                G[ni:, n:] = J
                G_all.append(G)
        for k, (G, (g, J, _)) in enumerate(zip(G_all, quant, strict=True)):
            Gs[k].append(G)
            hs[k].append(np.concatenate([g, J @ v]))
            Js[k].append(J)
    return [(np.asarray(G), np.asarray(h), np.asarray(J)) for G, h, J in zip(Gs, hs, Js, strict=True)]


def nullspace_bases(robot: Robot, X: np.ndarray, J_higher: list[np.ndarray]) -> tuple[np.ndarray, ...]:
    """Null-space bases ``Z_τ`` (n x p_τ) of ``ker(J_{<i}(q^d_τ) M(q^d_τ)^{-1})`` for ``τ = 0..N−1`` (S-7).

    Args:
        robot: Robot model.
        X: Reference states (N+1, 2n) (only the first N are used).
        J_higher: Jacobians of the higher-priority tasks, each (N+1, n_k, n); empty for task 1 (``Z = I``).
    """
    n = robot.n
    N = X.shape[0] - 1
    out = []
    for t in range(N):
        if not J_higher:
            out.append(np.eye(n))
            continue
        Jh = np.vstack([J[t] for J in J_higher])
        out.append(nullspace_basis(Jh, robot.minv(X[t, :n])))
    return tuple(out)


def noise_factors(scenario: Scenario, A: np.ndarray | None, B: np.ndarray | None) -> np.ndarray:
    """The noise factor ``C_τ W^{1/2}`` of the scenario's plant along a linearisation.

    Position noise (docs/method.md §1, ``C = √Δt [I; 0]`` or ``[I; 0]``): the same at every stage, (2n, n_w).
    Actuator noise (torques perturbed over each interval, :meth:`hccbench.sim.Plant.noise_input`): the per-stage
    factor ``s B_τ W_u^{1/2}`` (N, 2n, n_w) from the linearisation's ``B`` (``s = 1/√Δt`` for an intensity).

    Args:
        scenario: The scenario (plant, noise covariance).
        A: The linearisation's state Jacobians (unused; kept so every noise model gets the same arguments).
        B: Its input Jacobians (N, 2n, n); needed by the actuator model.
    """
    del A
    Wh = psd_factor(scenario.stack.W)
    plant = scenario.plant
    if plant.noise_model == "position":
        return plant.C @ Wh
    if B is None:
        raise ValueError("the actuator noise model needs the input Jacobians B of the linearisation")
    return np.einsum("tij,jk->tik", np.stack([plant.noise_input(Bt) for Bt in B]), Wh)


def terminal_noise_floors(scenario: Scenario) -> list[np.ndarray]:
    """Last-step noise floor ``S^pos G_{i,N} D_{N−1} G_{i,N}ᵀ S^posᵀ`` of every task at the terminal reference.

    The noise of the last interval enters ``x_N`` after the last input, so no policy removes it (docs/method.md
    §4): with position noise this is ``J_i(q^d_N) W J_i(q^d_N)ᵀ · Δt`` (intensity) or ``· 1`` (per step); with
    actuator noise ``J [I 0] B_{N−1} W Bᵀ_{N−1} [I 0]ᵀ Jᵀ · s²``. Only the last stage is linearised (when the
    noise model needs it), not the whole reference.
    """
    X, U = scenario.X_ref, scenario.U_ref
    n, N = scenario.robot.n, U.shape[0]
    B_last = None
    if scenario.plant.noise_model != "position":
        B_last = scenario.plant.step_jacobians(X[N - 1], U[N - 1])[2][None]
    Cw = noise_factors(scenario, None, B_last)
    C = Cw if Cw.ndim == 2 else Cw[-1]
    D = C @ C.T
    out = []
    for t in scenario.stack.tasks:
        G = scenario.robot.task_output_jacobian(X[N, :n], X[N, n:], t.map)[: t.dim]
        out.append(G @ D @ G.T)
    return out


def linear_model(
    scenario: Scenario,
    X: np.ndarray | None = None,
    U: np.ndarray | None = None,
    x0: np.ndarray | None = None,
    x0_cov: np.ndarray | None = None,
) -> LinearModel:
    """The linear model (S-2) along ``(X, U)`` (default: the scenario's reference).

    The initial distribution is the stack's, ``μ_δ0 = [μ_q0 − q^d_0; 0]`` and ``S_0 = [S_q; 0]``, unless a state is
    given: ``x0`` (2n,) is then the measured (or estimated) state, ``μ_δ0 = x0 − X_0``, with covariance ``x0_cov``
    (default zero: ``S_0`` has no columns), the start of a receding-horizon re-solve.
    """
    X = scenario.X_ref if X is None else X
    U = scenario.U_ref if U is None else U
    n = scenario.robot.n
    A, B = linearize(scenario.plant, X, U)
    if x0 is None:
        Sq = psd_factor(scenario.stack.q_cov)
        S0 = np.vstack([Sq, np.zeros_like(Sq)])
        mu0 = np.concatenate([scenario.q_mean - X[0, :n], np.zeros(n)])
    else:
        mu0 = np.asarray(x0, dtype=float) - X[0]
        S0 = np.zeros((2 * n, 0)) if x0_cov is None else psd_factor(np.asarray(x0_cov, dtype=float))
    return LinearModel(A, B, noise_factors(scenario, A, B), S0, mu0, X.copy(), U.copy())


def terminal_targets(
    scenario: Scenario, config: HCCConfig | None = None, h_ref: list[np.ndarray] | None = None
) -> list[np.ndarray]:
    """Terminal mean targets ``μ^d_{i,N}``: the reference's terminal task positions or the goals (``[hcc] target``).

    Args:
        scenario: The scenario.
        config: ``[hcc]`` options (default the stack's).
        h_ref: Reference task states (N+1, d_i) per task, if already computed (else taken at ``X_ref[N]``).
    """
    cfg = scenario.stack.hcc if config is None else config
    if cfg.target == "goal":
        return [t.goal.copy() for t in scenario.stack.tasks]
    if h_ref is not None:
        return [h[-1, : t.dim].copy() for h, t in zip(h_ref, scenario.stack.tasks, strict=True)]
    n, xN = scenario.robot.n, scenario.X_ref[-1]
    quant = scenario.robot.task_quantities(xN[:n], xN[n:], [t.map for t in scenario.stack.tasks])
    return [g for g, _, _ in quant]


def torque_limits(scenario: Scenario, u_ref: np.ndarray | None = None) -> TorqueLimits | None:
    """The scenario's torque chance constraints, or None without limits (or with none finite)."""
    tl = scenario.torque_limit
    if tl is None:
        return None
    u = np.broadcast_to(np.asarray(tl, dtype=float), (scenario.robot.n,)).copy()
    if not np.any(np.isfinite(u)):
        return None
    ref = scenario.U_ref if u_ref is None else u_ref
    return TorqueLimits(u, np.asarray(ref, dtype=float).copy(), float(scenario.stack.torque_eta))


def joint_limits(scenario: Scenario, X: np.ndarray, N: int) -> tuple[RowBound, ...]:
    """The stack's joint position limits as chance bounds (R-1), or ``()`` without ``[limits] joint_limits``.

    ``P(q_lo,j ≤ q_{j,τ} ≤ q_hi,j) ≥ η_q`` for every joint with a finite URDF limit (``robot.q_lower``,
    ``robot.q_upper``) at every stage ``τ = 1..N`` (``δx_0`` is data), ``η_q = [limits] joint_eta``; the rows are
    ``e_j`` on ``δx`` about the linearisation ``X`` (docs/method.md §11, :mod:`hccbench.hcc.rows`). The same
    limits HQP enforces as hard bounds, so that both compete on equal terms (issue 12).

    Args:
        scenario: The scenario (its stack's ``joint_limits``/``joint_eta`` and its robot's limits).
        X: (N+1, 2n) linearisation trajectory (the rows' reference values ``q^d_τ``).
        N: Horizon of the problem.
    """
    stack, robot = scenario.stack, scenario.robot
    if not getattr(stack, "joint_limits", False):
        return ()
    lo, hi = robot.q_lower, robot.q_upper
    # Pinocchio writes "no limit" (continuous joints) as ±DBL_MAX: no bound
    lo = np.where(np.abs(lo) < UNLIMITED, lo, -np.inf)
    hi = np.where(np.abs(hi) < UNLIMITED, hi, np.inf)
    return joint_limit_rows(lo, hi, X, float(stack.joint_eta), range(1, N + 1))


def problem(
    scenario: Scenario,
    config: HCCConfig | None = None,
    X: np.ndarray | None = None,
    U: np.ndarray | None = None,
    x0: np.ndarray | None = None,
    x0_cov: np.ndarray | None = None,
) -> Problem:
    """The HCC problem of a scenario along ``(X, U)`` (default its reference), with the ``[hcc]`` options ``config``.

    A receding-horizon re-solve at step ``k`` passes the rest of the trajectory, ``X = X_ref[k:]``, ``U =
    U_ref[k:]`` (or a re-linearisation about the measured state), and the measured state ``x0``: the horizon is
    then ``len(U)``, the chance stages ``1..len(U)−1`` (``+N`` with ``terminal_chance``), and the terminal targets
    those of the full reference (its end is the same).

    Args:
        scenario: The scenario (robot, plant, stack).
        config: The ``[hcc]`` options (default: the stack's).
        X: (N+1, 2n) linearisation trajectory (default ``scenario.X_ref``).
        U: (N, n) its torques (default ``scenario.U_ref``).
        x0: (2n,) initial state (default: the stack's initial distribution, see :func:`linear_model`).
        x0_cov: (2n, 2n) its covariance (default zero).
    """
    stack, robot = scenario.stack, scenario.robot
    cfg = stack.hcc if config is None else config
    X_given = X
    model = linear_model(scenario, X, U, x0, x0_cov)
    X = model.x_ref
    assert X is not None
    outs = output_maps(robot, X, [t.map for t in stack.tasks])
    chances = stack_specs(stack, cfg, horizon=model.N)
    # the reference's terminal task positions (also when re-linearised about another trajectory)
    targets = terminal_targets(scenario, cfg, [h for _, h, _ in outs] if X_given is None else None)
    levels, Js = [], []
    for t, (G, h, J), ch, target in zip(stack.tasks, outs, chances, targets, strict=True):
        Z = nullspace_bases(robot, X, Js)
        Js.append(J)
        Rx = t.Rx if t.Rx is not None else np.eye(2 * t.dim)
        Ru = t.Ru if t.Ru is not None else np.eye(robot.n)
        levels.append(Level(t.name, t.dim, G, h, Z, Rx, Ru, t.sigma_d, ch, np.asarray(target, dtype=float)))
    return Problem(
        model,
        tuple(levels),
        preserve=bool(cfg.preserve),
        terminal_factor=cfg.terminal_factor,
        chance_factor=cfg.chance_factor,
        torque=torque_limits(scenario, model.u_ref),
        prestabilized=bool(cfg.prestabilize),
        dt=float(stack.dt),
        rows=joint_limits(scenario, X, model.N),
    )
