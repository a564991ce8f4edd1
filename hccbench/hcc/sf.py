"""Per-stage covariance (state-feedback) HCC formulation, docs/method.md section 11 (``hcc-sf``).

Linear model along the reference (S-2): ``δx_{τ+1} = A_τ δx_τ + B_τ δu_τ + C w_τ``, ``w_τ ~ N(0, W)``,
``δx_0 ~ N(μ_δ0, Σ_0)``, ``Σ_0 = blkdiag(Σ_q0, 0)``. Task ``i`` owns the torque
``Z_{i,τ}(ū_{i,τ} + K̃_{i,τ}(δx_τ − m_τ))`` in the null space ``Z_{i,τ}`` of the higher tasks (S-7); the
higher-priority policies are fixed as *state feedback* (``K^f_τ = Σ_{k<i} Z_{k,τ} K̃_{k,τ}``), so they react
to whatever task ``i`` does.

Covariance part (per task, an SDP). Variables ``Σ_τ`` (τ = 1..N, 2n x 2n), ``Ũ_τ = K̃_τ Σ_τ`` and ``Ỹ_τ``
(τ = 0..N−1, p x 2n and p x p), with ``Ā_τ = A_τ + B_τ K^f_τ``, ``B̄_τ = B_τ Z_τ``, ``D = C W Cᵀ``::

    [Ỹ_τ  Ũ_τ; Ũ_τᵀ  Σ_τ] ⪰ 0                                                   (S-14, size p + 2n)
    Σ_{τ+1} − Ā Σ_τ Āᵀ − Ā Ũ_τᵀ B̄ᵀ − B̄ Ũ_τ Āᵀ − B̄ Ỹ_τ B̄ᵀ − D ⪰ 0                 (S-15, size 2n)
    min  Σ_τ tr(G_τᵀ R_x G_τ Σ_τ) + Σ_τ tr(Z_τᵀ R_u Z_τ Ỹ_τ)
    terminal  S G_N Σ_N G_Nᵀ Sᵀ ⪯ Σ^d (own: margin·Σ^d when preserving)       (size n_i)
    chance    Φ G_{k,τ} Σ_τ G_{k,τ}ᵀ Φᵀ ⪯ c_k I  (λ_max form, size d_k) or its trace (one row); own at
              chance_margin·c (default margin) when preserving, higher tasks at c

The singular ``Σ_0`` is handled with a thin factor ``Σ_q0 = S_q S_qᵀ`` (n x r0): ``Ũ_0 = [V_0 S_qᵀ, 0]`` with
``V_0 = K̃_{0,q} S_q`` (p x r0) and the stage-0 relaxation ``[Ỹ_0  V_0; V_0ᵀ  I_{r0}] ⪰ 0``.

Soundness: if ``K̃_τ = Ũ_τ Σ_τ^{-1}`` then ``Ỹ_τ ⪰ K̃ Σ K̃ᵀ`` and, by induction with (S-15), the exact
closed-loop covariance satisfies ``Σ^true_τ ⪯ Σ_τ`` for every τ: every (upper-bound) constraint written on the
SDP's ``Σ_τ`` holds for the recovered gains, and the exact cost is at most the SDP value. The gains are
propagated exactly (:func:`propagate`) and every constraint is re-checked on the result.

Mean part (decoupled, closed form). ``m_{τ+1} = Ā_τ m_τ + B_τ v^f_τ + B̄_τ ū_τ`` with the terminal mean
equalities ``S G_{k,N} m_N = μ^d_{k,N} − g_k(q^d_N)`` (own and preserved tasks) and the quadratic cost
``Σ m_τᵀ G_τᵀ R_x G_τ m_τ + Σ ū_τᵀ Z_τᵀ R_u Z_τ ū_τ`` is an equality-constrained least-squares problem solved
by its KKT system; with the paper's targets (``μ^d = g(q^d_N)``, ``μ_δ0 = 0``) it is ``ū = 0``. The
feedforward of the executed policy is ``v_{i,τ} = ū_{i,τ} − K̃_{i,τ} m_τ``, so that the policy reads
``u_τ = u^d_τ + Σ_i Z_{i,τ}(v_{i,τ} + K̃_{i,τ} δx_τ)``.

Conditioning (docs/method.md §11): the covariance variables are scaled by the task's unconstrained LQR closed loop
(:func:`_scalings`), the objective by the largest entry of its cost vector; Clarabel runs without chordal
decomposition and failures are retried with a stronger static regularisation; every returned point is checked
independently and, decisively, by the exact propagation of its recovered gains (tolerance-size violations
trigger a re-solve at high accuracy, then a back-off); a necessary noise-floor check reports infeasible
bounds before any solve (:func:`noise_floor_violation`); the gain ``K̃ = Ũ Σ^{-1}`` is recovered with an
eigenvalue-truncated inverse (:func:`recover_gain`) where ``Σ_τ`` is ill-conditioned.

Hierarchies (:class:`TaskSystem`): ``"state"`` (above, this formulation's own) and ``"noise"`` (docs/method.md 3.3,
the history formulation's), the latter exactly, as state feedback on an augmented Markov state
``ξ = [e; ξ_{i−1}]`` that carries a copy of the higher tasks' closed loop (dimension ``2n·i`` for task ``i``).

Chance constraints are imposed at every stage 1..N−1 (+ N with ``terminal_chance``) by default: on the DIPC
(N = 30) constraint generation needed 3 rounds and ended with every stage imposed, 2.6x the CPU time.

Torque limits (issue 7): with ``SFOptions.torque`` every level imposes the input chance constraints
``|μ_u| + z σ_u ≤ u_max`` of :mod:`hccbench.hcc.torque` on the total torque of the levels so far, as one
linear row per stage and joint in the relaxation variables (:func:`input_constraint_rows`).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING, Any

import numpy as np
import scipy.sparse as sp

from hccbench import conic
from hccbench.conic import Cone, ConicProblem, SDPResult, SDPSolver, smat, solve_and_verify
from hccbench.hcc.chi import chance_radii, lmax_bound, trace_bound
from hccbench.hcc.nullspace import nullspace_basis
from hccbench.hcc.torque import TorqueLimits, level_factor, reference_violation
from hccbench.sim import linearize, psd_factor

if TYPE_CHECKING:
    from hccbench.scenario import Scenario

_SQRT2 = float(np.sqrt(2.0))

# Native settings per back-end name: the first attempt, then the retries tried in order when a solve is not
# accepted (docs/method.md §10, §11). Clarabel: the cones here are small and dense, so chordal decomposition has
# nothing to gain and was measured to stall at "AlmostSolved" on the DIPC (30 iterations vs 27 to "Solved").
# Settings given explicitly to the back-end instance always win.
FIRST_SETTINGS: dict[str, dict[str, Any]] = {"clarabel": {"chordal_decomposition_enable": False}}
RETRY_SETTINGS: dict[str, list[dict[str, Any]]] = {
    "clarabel": [
        {"chordal_decomposition_enable": False, "static_regularization_constant": 1e-7},
        {"chordal_decomposition_enable": True, "static_regularization_constant": 1e-7},
    ],
}


# ------------------------------------------------------------ model
@dataclass(frozen=True)
class LinearModel:
    """The linear deviation model along the reference and the per-task output maps.

    Attributes:
        A: (N, 2n, 2n) state Jacobians of the discrete map F.
        B: (N, 2n, n) input Jacobians.
        Cw: (2n, n_w) noise factor ``C W^{1/2}`` (per step, ``D = Cw Cwᵀ = C W Cᵀ``).
        Sq: (n, r0) thin factor of ``Σ_q0`` (``Sq Sqᵀ = Σ_q0``).
        mu0: (2n,) mean initial deviation ``μ_δ0``.
        G: Per task, (N+1, d_i, 2n) task-state Jacobians ``G_{i,τ}`` (S-3).
        Z: Per task, N null-space bases ``Z_{i,τ}`` (n x p_{i,τ}) (S-7).
        h_ref: Per task, (N+1, d_i) task states along the reference.
    """

    A: np.ndarray
    B: np.ndarray
    Cw: np.ndarray
    Sq: np.ndarray
    mu0: np.ndarray
    G: list[np.ndarray]
    Z: list[list[np.ndarray]]
    h_ref: list[np.ndarray]

    @property
    def N(self) -> int:
        """Horizon."""
        return int(self.A.shape[0])

    @property
    def nx(self) -> int:
        """State dimension 2n."""
        return int(self.A.shape[1])

    @property
    def n(self) -> int:
        """Joint count (input dimension)."""
        return int(self.B.shape[2])

    @property
    def D(self) -> np.ndarray:
        """Per-step noise covariance ``C W Cᵀ``."""
        return self.Cw @ self.Cw.T

    @property
    def S0(self) -> np.ndarray:
        """Thin factor ``[S_q; 0]`` (2n x r0) of ``Σ_0 = blkdiag(Σ_q0, 0)``."""
        return np.vstack([self.Sq, np.zeros((self.n, self.Sq.shape[1]))])

    @property
    def Sigma0(self) -> np.ndarray:
        """``Σ_0 = blkdiag(Σ_q0, 0)``."""
        return self.S0 @ self.S0.T


def linear_model(scenario: Scenario) -> LinearModel:
    """Linearise along ``scenario.X_ref/U_ref``; build ``G_{i,τ}``, ``Z_{i,τ}`` and the reference task states.

    ``Z_{i,τ}`` is the basis of ``ker(J_{<i}(q^d_τ) M(q^d_τ)^{-1})`` (S-7) with the stacked position Jacobians
    of the higher tasks.
    """
    plant, robot, stack = scenario.plant, scenario.robot, scenario.stack
    X, U = scenario.X_ref, scenario.U_ref
    N, n = U.shape[0], robot.n
    A, B = linearize(plant, X, U)
    Cw = plant.C @ psd_factor(stack.W)
    Sq = psd_factor(stack.q_cov)
    mu0 = scenario.x0_mean - X[0]
    G = [
        np.stack([robot.task_output_jacobian(X[t, :n], X[t, n:], tk.map) for t in range(N + 1)])
        for tk in stack.tasks
    ]
    Z: list[list[np.ndarray]] = [[np.eye(n) for _ in range(N)]]
    for i in range(1, len(stack.tasks)):
        Z.append(
            [
                nullspace_basis(
                    np.vstack([G[k][t, : stack.tasks[k].dim, :n] for k in range(i)]), robot.minv(X[t, :n])
                )
                for t in range(N)
            ]
        )
    h_ref = [np.asarray(h) for h in scenario.task_states(X)]
    return LinearModel(A, B, Cw, Sq, mu0, G, Z, h_ref)


@dataclass
class TaskSystem:
    """The linear system task ``i`` controls, with every higher-priority policy fixed.

    ``ξ_{τ+1} = Ā_τ ξ_τ + B̄_τ ũ_τ + c_τ + C̄ w_τ``, ``ξ_0 ~ N(μ̄_0, S̄_0 S̄_0ᵀ)``; the joint-space deviation is
    ``δx = E ξ`` and the total higher-priority torque is ``H^f_τ ξ_τ + v^f_τ``.

    * ``"state"`` hierarchy: ``ξ = δx``, ``Ā = A + B H^f`` (the higher gains react to the real state).
    * ``"noise"`` hierarchy: ``ξ = [e; ξ_{i−1}]`` where ``ξ_{i−1}`` is the state of the higher tasks' own
      closed loop (a copy driven by the same noise, i.e. a function of the exogenous noise only) and
      ``e = δx − E_{i−1} ξ_{i−1}`` the deviation task ``i`` causes (``e_{τ+1} = A e + B Z ũ``, no noise,
      ``e_0 = 0``), so the higher torques ``H^f ξ_{i−1}`` do not react to task ``i``: this is the
      noise-feedback definition of docs/method.md 3.3 written as a Markov system (block-diagonal ``Ā``). State
      feedback on this ``ξ`` is as expressive as causal history feedback: any causal policy's
      ``(Cov ξ, Cov(ũ, ξ), Cov ũ)`` is feasible for (S-14)/(S-15) with equality, and the SDP's gains achieve
      at most its value, so the SDP value is the history optimum.

    Attributes:
        A: (N, na, na) ``Ā_τ``.
        B: N arrays ``B̄_τ = [B_τ Z_{i,τ}; 0]`` (na x p_τ).
        c: (N, na) affine drift from the fixed higher feedforward.
        Cw: (na, n_w) noise factor ``C̄ W^{1/2}``.
        S0: (na, r0) initial factor.
        mu0: (na,) initial mean.
        Hf: (N, n, na) total higher-priority feedback gain on ``ξ``.
        vf: (N, n) total higher-priority feedforward.
        E: (2n, na) map ``ξ ↦ δx``.
        hierarchy: ``"state"`` or ``"noise"``.
        P: (N+1, nb, nb) known covariance of the trailing ``nb`` coordinates (the higher tasks' own loop,
            which task ``i`` cannot influence), or None. The SDP then keeps ``Cov ξ = [[Σ_ee, Σ_ec],
            [Σ_ce, P]]`` with only ``Σ_ee``, ``Σ_ec`` as variables; (S-15) becomes an LMI on the ``ee`` block and
            an equality on the ``ec`` block (its ``cc`` block is ``P_{τ+1} − F P_τ Fᵀ − D_c = 0``; a PSD slack with
            a zero diagonal block has zero off-diagonal blocks), which is still exact for every causal policy.
    """

    A: np.ndarray
    B: list[np.ndarray]
    c: np.ndarray
    Cw: np.ndarray
    S0: np.ndarray
    mu0: np.ndarray
    Hf: np.ndarray
    vf: np.ndarray
    E: np.ndarray
    hierarchy: str
    P: np.ndarray | None = None

    @property
    def nfix(self) -> int:
        """Number of trailing coordinates with a known covariance."""
        return 0 if self.P is None else int(self.P.shape[1])

    @property
    def na(self) -> int:
        """Dimension of ``ξ``."""
        return int(self.A.shape[1])

    @property
    def D(self) -> np.ndarray:
        """``C̄ W C̄ᵀ``."""
        return self.Cw @ self.Cw.T

    @property
    def Sigma0(self) -> np.ndarray:
        """``Cov ξ_0``."""
        return self.S0 @ self.S0.T

    def lift(self, M: np.ndarray) -> np.ndarray:
        """A map on ``δx`` (..., rows x 2n) as a map on ``ξ``: ``M E``."""
        return M @ self.E

    def dx_mean(self, m: np.ndarray) -> np.ndarray:
        """Means of ``δx`` (..., 2n) from means of ``ξ``."""
        return m @ self.E.T

    def dx_cov(self, S: np.ndarray) -> np.ndarray:
        """Covariances of ``δx`` (..., 2n, 2n) from covariances of ``ξ``."""
        return self.E @ S @ self.E.T


@dataclass
class ClosedLoop:
    """The closed loop after tasks ``1..i`` on the state ``ξ_i`` of task ``i``'s system.

    ``ξ_{τ+1} = F_τ ξ_τ + f_τ + C̄ w_τ``; the total torque deviation is ``H_τ ξ_τ + v_τ``.

    Attributes:
        F: (N, na, na).
        f: (N, na).
        H: (N, n, na).
        v: (N, n).
        Cw: (na, n_w).
        S0: (na, r0).
        mu0: (na,).
        E: (2n, na) map ``ξ ↦ δx``.
    """

    F: np.ndarray
    f: np.ndarray
    H: np.ndarray
    v: np.ndarray
    Cw: np.ndarray
    S0: np.ndarray
    mu0: np.ndarray
    E: np.ndarray


def first_system(model: LinearModel, Kf0: np.ndarray | None = None) -> TaskSystem:
    """Task 1's system: ``ξ = δx``, ``Ā = A + B K^f_0`` with an optional fixed gain (default none)."""
    N, n, nx = model.N, model.n, model.nx
    Hf = np.zeros((N, n, nx)) if Kf0 is None else np.asarray(Kf0, dtype=float)
    A = model.A + np.einsum("tab,tbc->tac", model.B, Hf)
    B = [model.B[t] @ model.Z[0][t] for t in range(N)]
    return TaskSystem(
        A, B, np.zeros((N, nx)), model.Cw, model.S0, model.mu0, Hf, np.zeros((N, n)), np.eye(nx), "state"
    )


def resolve_hierarchy(setting: str | None, stack_value: str | None, controller: str) -> str:
    """Hierarchy definition of a per-stage controller: ``"auto"`` is this formulation's own, ``"state"``.

    Args:
        setting: The controller setting (None: not given).
        stack_value: ``stack.hcc["hierarchy"]``.
        controller: Controller name for the error message.

    Raises:
        UsageError: Neither state, noise nor auto.
    """
    from hccbench.errors import UsageError

    h = setting if setting is not None else (stack_value or "auto")
    if h == "auto":  # docs/method.md 8.1: the per-stage formulation fixes higher levels as state feedback
        h = "state"
    if h not in ("state", "noise"):
        raise UsageError(f"{controller}: hierarchy '{h}' is not one of auto, state, noise")
    return str(h)


def next_system(model: LinearModel, i: int, loop: ClosedLoop, hierarchy: str) -> TaskSystem:
    """The system of task ``i`` (0-based, ``i ≥ 1``) given the closed loop of tasks ``1..i−1``.

    ``"state"``: ``ξ = δx``, ``Ā = A + B H``, ``c = B v``. ``"noise"``: ``ξ = [e; ξ_{i−1}]``,
    ``Ā = blkdiag(A, F)``, ``B̄ = [B Z; 0]``, ``c = [0; f]``, ``C̄ = [0; C̄_{i−1}]``, ``S̄_0 = [0; S̄_{0,i−1}]``,
    ``E = [I, E_{i−1}]``, ``H^f = [0, H]`` (see :class:`TaskSystem`).
    """
    N, n, nx = model.N, model.n, model.nx
    Z = model.Z[i]
    if hierarchy == "state":
        A = model.A + np.einsum("tab,tbc->tac", model.B, loop.H)
        B = [model.B[t] @ Z[t] for t in range(N)]
        c = np.einsum("tab,tb->ta", model.B, loop.v)
        H, v = loop.H.copy(), loop.v.copy()
        return TaskSystem(A, B, c, model.Cw, model.S0, model.mu0, H, v, np.eye(nx), "state")
    if hierarchy != "noise":
        raise ValueError(f"unknown hierarchy '{hierarchy}' (valid: state, noise)")
    nb = loop.F.shape[1]
    na = nx + nb
    A = np.zeros((N, na, na))
    A[:, :nx, :nx] = model.A
    A[:, nx:, nx:] = loop.F
    B = [np.vstack([model.B[t] @ Z[t], np.zeros((nb, Z[t].shape[1]))]) for t in range(N)]
    c = np.concatenate([np.zeros((N, nx)), loop.f], axis=1)
    Cw = np.vstack([np.zeros((nx, loop.Cw.shape[1])), loop.Cw])
    S0 = np.vstack([np.zeros((nx, loop.S0.shape[1])), loop.S0])
    mu0 = np.concatenate([np.zeros(nx), loop.mu0])
    Hf = np.concatenate([np.zeros((N, n, nx)), loop.H], axis=2)
    E = np.hstack([np.eye(nx), loop.E])
    _, P = propagate(loop.F, loop.f, loop.mu0, loop.S0 @ loop.S0.T, loop.Cw @ loop.Cw.T)
    return TaskSystem(A, B, c, Cw, S0, mu0, Hf, loop.v.copy(), E, "noise", P)


def close_loop(
    model: LinearModel, i: int, sys: TaskSystem, K: list[np.ndarray], v: list[np.ndarray]
) -> ClosedLoop:
    """The closed loop of tasks ``1..i`` after fixing task ``i``'s policy ``ũ = v + K ξ``."""
    N = model.N
    Z = model.Z[i]
    F = np.stack([sys.A[t] + sys.B[t] @ K[t] for t in range(N)])
    f = np.stack([sys.c[t] + sys.B[t] @ v[t] for t in range(N)])
    H = np.stack([sys.Hf[t] + Z[t] @ K[t] for t in range(N)])
    vv = np.stack([sys.vf[t] + Z[t] @ v[t] for t in range(N)])
    return ClosedLoop(F, f, H, vv, sys.Cw, sys.S0, sys.mu0, sys.E)


# ------------------------------------------------------------ tasks
@dataclass(frozen=True)
class SFTask:
    """What the SDPs need of one task.

    Attributes:
        name: Task name.
        n_pos: Position dimension ``n_i`` (the first ``n_i`` rows of ``G_{i,τ}``).
        Rx: (d_i, d_i) task-state weight.
        Ru: (n, n) joint-torque weight.
        sigma_d: (n_i, n_i) terminal position covariance bound ``Σ^d``.
        chance_sel: (d_c, d_i) selector ``Φ`` of the chance-constrained components (identity or ``[I 0]``).
        chance_bound: ``c_i`` (λ_max form) or ``(1 − η)ε²`` (trace form); None when chance constraints are
            off.
        mean_offset: (n_i,) terminal mean target minus the reference's terminal task position.
    """

    name: str
    n_pos: int
    Rx: np.ndarray
    Ru: np.ndarray
    sigma_d: np.ndarray
    chance_sel: np.ndarray
    chance_bound: float | None
    mean_offset: np.ndarray


@dataclass(frozen=True)
class SFOptions:
    """Formulation options (defaults: docs/method.md 8.1).

    Attributes:
        chance: ``"lmax"`` (S-13, PSD cone of size d), ``"trace"`` (Markov, one row) or ``"off"``.
        chance_stages: Stages at which chance constraints are imposed (default 1..N−1).
        generation: Constraint generation for the chance stages instead of imposing all at once.
        preserve: Re-impose the terminal and chance constraints of all higher tasks (docs/method.md 3.5).
        margin: Own terminal bound factor when preserving (``margin·Σ^d``); higher tasks at ``Σ^d``.
        chance_margin: Own chance bound factor when preserving (``chance_margin·c``; None: ``margin``);
            higher tasks at ``c``. The reason of docs/method.md 3.5 holds for chance bounds too: without it the
            preserved bound is active at the lower task's zero policy (measured on the DIPC, task 2: a
            solver-sensitive, nearly infeasible SDP). Same rule as the history formulation ``hcc``.
        recover_rtol: Relative eigenvalue cut of ``Σ_τ`` in the gain recovery (:func:`recover_gain`).
        objective_scale: Divide the objective by this (None: the largest entry of the cost vector of the
            scaled variables, so that ``max |c| = 1``).
        accuracy: Back-end accuracy level.
        accept_tol: Relative tolerance of the exact-propagation check (constraints met, inaccurate solves
            accepted, back-off re-solves triggered above it).
        backoff: Initial relative back-off of every upper bound (terminal and chance) ``bound·(1 − backoff)``.
        scaling: Diagonal scaling of the SDP covariance variables: ``"lqr"`` or ``"none"``
            (:func:`_scalings`).
        max_backoff: Re-solves allowed when the exact check fails (first at ``accuracy="high"``, then with the
            back-off increased by twice the violation).
        torque: Torque chance constraints (:func:`hccbench.hcc.torque.from_scenario`), None: no limits.
    """

    chance: str = "lmax"
    chance_stages: tuple[int, ...] | None = None
    generation: bool = False
    preserve: bool = True
    margin: float = 0.95
    chance_margin: float | None = None
    recover_rtol: float = 1e-9
    objective_scale: float | None = None
    accuracy: str = "default"
    accept_tol: float = 1e-4
    backoff: float = 0.0
    max_backoff: int = 2
    scaling: str = "lqr"
    torque: TorqueLimits | None = None


def _chance_margin(opts: SFOptions) -> float:
    """Factor on the own chance bound: ``chance_margin`` (default ``margin``) when preserving, else 1."""
    if not opts.preserve:
        return 1.0
    return float(opts.margin if opts.chance_margin is None else opts.chance_margin)


def tasks_from_scenario(scenario: Scenario) -> list[SFTask]:
    """The per-task data of a scenario: weights, ``Σ^d``, chance selector and bound, terminal mean offsets.

    Chance radii follow the paper's nested rule ``ε_i = max(χ_{d}^{-1}(η_i), ε_{i−1})`` with ``d`` the number
    of constrained components (``d_i`` for the full task state, ``n_i`` for positions only); the bound is
    ``c_i = ε_i²/χ²_d(η_i)`` (λ_max form) or ``(1 − η_i)ε_i²`` (trace form).
    """
    stack = scenario.stack
    form = stack.hcc.get("chance", "lmax")
    pos_only = stack.hcc.get("chance_state", "full") == "position"
    dims = [t.dim if pos_only else 2 * t.dim for t in stack.tasks]
    radii = chance_radii([t.eta for t in stack.tasks], dims, [t.eps for t in stack.tasks])
    targets = scenario.terminal_targets()
    out = []
    for t, d, eps, target, h in zip(stack.tasks, dims, radii, targets, [None] * len(dims), strict=True):
        del h
        ni = t.dim
        sel = np.eye(2 * ni)[:ni] if pos_only else np.eye(2 * ni)
        if form == "off":
            cb = None
        elif form == "trace":
            cb = trace_bound(eps, t.eta)
        else:
            cb = lmax_bound(eps, t.eta, d)
        g_ref = scenario.robot.task_value(scenario.X_ref[-1, : scenario.robot.n], t.map)
        Rx = t.Rx if t.Rx is not None else np.eye(2 * ni)
        Ru = t.Ru if t.Ru is not None else np.eye(scenario.robot.n)
        out.append(SFTask(t.name, ni, Rx, Ru, t.sigma_d, sel, cb, np.asarray(target) - g_ref))
    return out


def options_from_stack(scenario: Scenario, **overrides: Any) -> SFOptions:
    """Options from the stack's ``[hcc]`` table (chance form, terminal chance, preserve, margin)."""
    h = scenario.stack.hcc
    N = scenario.N
    stages = tuple(range(1, N)) + ((N,) if h.get("terminal_chance", False) else ())
    kw: dict[str, Any] = {
        "chance": h.get("chance", "lmax"),
        "chance_stages": stages,
        "preserve": bool(h.get("preserve", True)),
        "margin": float(h.get("margin", 0.95)),
    }
    from hccbench.hcc.torque import from_scenario

    kw["torque"] = from_scenario(scenario)  # input chance constraints when the stack sets torque limits
    kw.update(overrides)
    return SFOptions(**kw)


# ------------------------------------------------------------ small math
def riccati(
    A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray, Sigma0: np.ndarray, D: np.ndarray
) -> tuple[float, np.ndarray]:
    """Finite-horizon LQR with time-varying data: the exact unconstrained optimum of the covariance SDP.

    ``P_N = Q_N``, ``P_τ = Q_τ + Aᵀ P A − Aᵀ P B (R + Bᵀ P B)^{-1} Bᵀ P A``; optimal expected cost
    ``tr(P_0 Σ_0) + Σ_τ tr(P_{τ+1} D)`` with gains ``K_τ = −(R + Bᵀ P B)^{-1} Bᵀ P A``.

    Args:
        A: (N, nx, nx).
        B: List or array of N input matrices (nx, p_τ).
        Q: (N+1, nx, nx) state weights.
        R: List of N input weights (p_τ, p_τ).
        Sigma0: Initial covariance.
        D: Per-step noise covariance.

    Returns:
        ``(cost, K)`` with ``K`` a list of N gains (p_τ, nx).
    """
    N = A.shape[0]
    P = Q[N].copy()
    cost = 0.0
    K: list[np.ndarray] = [np.zeros((0, A.shape[1]))] * N
    for t in range(N - 1, -1, -1):
        cost += float(np.trace(P @ D))
        Bt = B[t]
        H = R[t] + Bt.T @ P @ Bt
        K[t] = (
            -np.linalg.lstsq(H, Bt.T @ P @ A[t], rcond=None)[0] if Bt.shape[1] else np.zeros((0, A.shape[1]))
        )
        Acl = A[t] + Bt @ K[t]
        P = Q[t] + Acl.T @ P @ Acl + K[t].T @ R[t] @ K[t]
        P = 0.5 * (P + P.T)
    cost += float(np.trace(P @ Sigma0))
    return cost, K


def recover_gain(U: np.ndarray, Sigma: np.ndarray, rtol: float = 1e-9) -> tuple[np.ndarray, int, float]:
    """``K̃ = Ũ Σ^+`` with an eigenvalue-truncated inverse.

    ``Σ = V diag(λ) Vᵀ``; eigenvalues below ``rtol·λ_max`` are treated as zero, so the gain is the
    minimum-norm one consistent with ``Ũ`` on the well-determined subspace and zero along directions that
    carry (numerically) no variance. By the stage relaxation ``‖Ũ v_j‖² ≤ λ_j ‖Ỹ‖`` for an eigenvector
    ``v_j``, so dropping a direction changes the injected covariance by ``O(√(λ_j ‖Ỹ‖))``.

    Measured on the DIPC (N = 30, scaled solves, cond Σ_τ ≤ 1.2e6): ``rtol`` ≤ 1e-5 leaves task 1's closed
    loop unchanged, but from 1e-6 on it changes task 2's optimum (520.85 → 521.3 → 522.7, chance off)
    because task 2 is solved against the recovered gains, and 1e-4 breaks task 1's own bounds by 27-32 %.
    Hence the default 1e-9 (only numerically exact null directions are dropped). The optimal task-1 gains
    are not unique off the excited subspace, and the lower tasks depend on which are fixed.

    Returns:
        ``(K̃, number of truncated directions, condition number of Σ)``.
    """
    S = 0.5 * (Sigma + Sigma.T)
    lam, V = np.linalg.eigh(S)
    lmax = float(max(lam.max(initial=0.0), 0.0))
    keep = lam > rtol * lmax if lmax > 0 else np.zeros_like(lam, dtype=bool)
    inv = np.where(keep, 1.0 / np.where(keep, lam, 1.0), 0.0)
    K = (U @ V) * inv @ V.T
    pos = lam[lam > 0]
    cond = float(lmax / pos.min()) if pos.size else float("inf")
    return K, int((~keep).sum()), cond


def propagate(
    F: np.ndarray, f: np.ndarray, mu0: np.ndarray, Sigma0: np.ndarray, D: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Exact mean and covariance of the linear closed loop ``ξ_{τ+1} = F_τ ξ_τ + f_τ + C̄ w_τ``.

    ``m_{τ+1} = F m + f``, ``Σ_{τ+1} = F Σ Fᵀ + D`` (``D = C̄ W C̄ᵀ``).

    Returns:
        ``(m (N+1, na), Σ (N+1, na, na))``.
    """
    N, na = F.shape[0], F.shape[1]
    m = np.zeros((N + 1, na))
    S = np.zeros((N + 1, na, na))
    m[0], S[0] = mu0, Sigma0
    for t in range(N):
        m[t + 1] = F[t] @ m[t] + f[t]
        St = F[t] @ S[t] @ F[t].T + D
        S[t + 1] = 0.5 * (St + St.T)
    return m, S


def input_constraint_rows(
    asm: _Assembler,
    sys: TaskSystem,
    Z: list[np.ndarray],
    lim: TorqueLimits,
    mean_dev: np.ndarray,
    kappa: float,
    Ts: list[np.ndarray],
    Ss: list[np.ndarray],
    sig: Any,
    backoff: float = 0.0,
) -> int:
    """Torque chance constraints (T-1) of :mod:`hccbench.hcc.torque`: one linear row per stage and joint.

    With ``δu_τ = H^f ξ + Z K̃ ξ`` (higher levels fixed) the torque covariance has the affine upper bound
    (the relaxation (S-14), ``Ỹ ⪰ Ũ Σ^{-1} Ũᵀ``, and ``Σ^true ⪯ Σ``)

        Cov(δu_τ) ⪯ H^f Σ_τ H^fᵀ + H^f Ũ_τᵀ Zᵀ + Z Ũ_τ H^fᵀ + Z Ỹ_τ Zᵀ,

    so with the mean ``μ = u^d + mean_dev`` fixed (the mean part is solved first, in closed form) the
    constraint ``z σ ≤ κ (u_max − |μ|)`` becomes, for joint ``j``, the row ``e_jᵀ(…)e_j ≤ b²``,
    ``b = κ (u_max,j − |μ_j|)/z · √(1 − backoff)``: linear in ``Σ, Ũ, Ỹ`` and conservative. At τ = 0 ``Σ_0`` is
    data and ``Ũ_0 = V_0 S̄_0ᵀ``. Rows are written in units of ``b²`` (scaled coordinates of :func:`_scalings`).

    Returns:
        The number of rows added.
    """
    N = len(Z)
    r0 = sys.S0.shape[1]
    mu = np.abs(lim.u_ref + mean_dev)
    count = 0
    for t in range(N):
        p = Z[t].shape[1]
        for j in lim.joints:
            b = kappa * (lim.u_max[j] - mu[t, j]) / lim.z * np.sqrt(max(1.0 - backoff, 0.0))
            h = sys.Hf[t][j][None, :] * Ts[t][None, :] / b  # e_jᵀ H^f T, in units of b
            a = Z[t][j][None, :] * Ss[t][None, :] / b  # e_jᵀ Z S
            if t == 0:
                h0 = sys.Hf[0][j][None, :] / b
                const = np.ones((1, 1)) - h0 @ sys.Sigma0 @ h0.T
                terms = []
                if p and r0:
                    terms = [(-a, "V0", h0 @ sys.S0, True), (-a, "Y0", a, False)]
            else:
                st, sc_ = sig(-h, t, h)
                const = np.ones((1, 1)) + sc_
                terms = list(st)
                if p:
                    terms += [(-a, f"U{t}", h, True), (-a, f"Y{t}", a, False)]
            asm.lmi(f"torque:{int(j)}:{t}", 1, const, terms)
            count += 1
    return count


def torque_mean_deviation(
    model: LinearModel, i: int, sys: TaskSystem, ubar: list[np.ndarray], m: np.ndarray
) -> np.ndarray:
    """Mean total torque deviation ``H^f_τ m_τ + v^f_τ + Z_τ ū_τ`` (N, n) of levels ``1..i`` (ξ mean ``m``)."""
    Z = model.Z[i]
    return np.stack([sys.Hf[t] @ m[t] + sys.vf[t] + Z[t] @ ubar[t] for t in range(model.N)])


def torque_std(H: np.ndarray, Sigma: np.ndarray) -> np.ndarray:
    """Standard deviation (N, n) of the torque deviation ``H_τ ξ_τ`` for ``Cov ξ_τ = Σ_τ``."""
    N = H.shape[0]
    var = np.einsum("tja,tab,tjb->tj", H, Sigma[:N], H)
    return np.sqrt(np.maximum(var, 0.0))


def _torque_violation(lim: TorqueLimits, kappa: float, mean_dev: np.ndarray, std: np.ndarray) -> float:
    """Largest relative excess of ``z σ`` over ``κ (u_max − |μ|)`` on the bounded joints (≤ 0 when met)."""
    mu = np.abs(lim.u_ref + mean_dev)
    J = lim.joints
    room = kappa * (lim.u_max[J][None, :] - mu[:, J])
    return float(np.max(lim.z * std[:, J] / room - 1.0, initial=-np.inf))


# ------------------------------------------------------------ assembly
@dataclass
class _Var:
    offset: int
    kind: str  # "sym" (svec of k x k) or "gen" (column-major vec of p x q)
    shape: tuple[int, int]

    @property
    def size(self) -> int:
        p, q = self.shape
        return p * (p + 1) // 2 if self.kind == "sym" else p * q


def _svec_idx(k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Upper column-major indices of a k x k symmetric matrix and the svec weights (1 or √2)."""
    rows = np.array([i for j in range(k) for i in range(j + 1)], dtype=int)
    cols = np.array([j for j in range(k) for _ in range(j + 1)], dtype=int)
    w = np.where(rows == cols, 1.0, _SQRT2)
    return rows, cols, w


class _Assembler:
    """Collects variables and cone rows of ``b − A x ∈ K`` (canonical svec layout)."""

    def __init__(self) -> None:
        self.vars: dict[str, _Var] = {}
        self.nvar = 0
        self.cones: list[Cone] = []
        self.labels: list[str] = []
        self._I: list[np.ndarray] = []
        self._J: list[np.ndarray] = []
        self._V: list[np.ndarray] = []
        self._b: list[np.ndarray] = []
        self.nrows = 0

    def var(self, name: str, kind: str, shape: tuple[int, int]) -> _Var:
        v = _Var(self.nvar, kind, shape)
        self.vars[name] = v
        self.nvar += v.size
        return v

    @staticmethod
    def _coef(a: np.ndarray, b: np.ndarray, L: np.ndarray, v: _Var, R: np.ndarray, both: bool) -> np.ndarray:
        """Coefficients of entries ``(a, b)`` of ``L X Rᵀ`` (+ ``R Xᵀ Lᵀ`` if ``both``) w.r.t. X's entries."""
        if v.kind == "gen":
            p, q = v.shape
            # [row, c, r] = L[a, r] R[b, c]  -> column index r + c p (column-major vec)
            coef = (L[a][:, None, :] * R[b][:, :, None]).reshape(len(a), q * p)
            if both:
                coef = coef + (R[a][:, :, None] * L[b][:, None, :]).reshape(len(a), q * p)
            return coef
        k = v.shape[0]
        r, c, w = _svec_idx(k)
        wt = np.where(r == c, 0.5, 1.0 / _SQRT2)
        coef = (L[np.ix_(a, r)] * R[np.ix_(b, c)] + L[np.ix_(a, c)] * R[np.ix_(b, r)]) * wt
        if both:
            coef = coef + (R[np.ix_(a, r)] * L[np.ix_(b, c)] + R[np.ix_(a, c)] * L[np.ix_(b, r)]) * wt
        del w
        return coef

    def lmi(
        self,
        label: str,
        size: int,
        const: np.ndarray,
        terms: list[tuple[np.ndarray, str, np.ndarray, bool]],
        form: str = "psd",
        sub: np.ndarray | None = None,
    ) -> None:
        """Add ``M = const + Σ L X Rᵀ (+ transposes) ⪰ 0`` (``form="psd"``) or ``tr M ≥ 0`` (``"trace"``).

        ``sub`` restricts the cone to the principal sub-block ``M[sub, sub]`` (``size = len(sub)``). A 1 x 1
        ``psd`` block is written as a nonnegative row.
        """
        if form == "trace":
            a = b = np.arange(size)
            scale = np.ones(size)
        else:
            a, b, scale = _svec_idx(size)
        if sub is not None:
            a, b = sub[a], sub[b]
        rows_b = const[a, b] * scale
        blocks = []
        for L, name, R, both in terms:
            v = self.vars[name]
            coef = self._coef(a, b, L, v, R, both) * scale[:, None]
            blocks.append((v, coef))
        if form == "trace":
            rows_b = np.array([rows_b.sum()])
            blocks = [(v, coef.sum(axis=0, keepdims=True)) for v, coef in blocks]
        self._rows(rows_b, blocks)
        if form == "trace" or size == 1:
            self.cones.append(Cone("nonneg", 1))
        else:
            self.cones.append(Cone("psd", size))
        self.labels.append(label)

    def equal(
        self,
        label: str,
        const: np.ndarray,
        terms: list[tuple[np.ndarray, str, np.ndarray, bool]],
        rows: np.ndarray,
        cols: np.ndarray,
    ) -> None:
        """Add the zero-cone rows ``M[r, c] = 0`` for all ``r ∈ rows``, ``c ∈ cols`` (an off-diagonal block)."""
        a = np.repeat(rows, len(cols))
        b = np.tile(cols, len(rows))
        blocks = [(self.vars[n], self._coef(a, b, L, self.vars[n], R, both)) for L, n, R, both in terms]
        self._rows(const[a, b], blocks)
        self.cones.append(Cone("zero", len(a)))
        self.labels.append(label)

    def _rows(self, rows_b: np.ndarray, blocks: list[tuple[_Var, np.ndarray]]) -> None:
        for v, coef in blocks:
            ii, jj = np.nonzero(coef)
            self._I.append(ii + self.nrows)
            self._J.append(jj + v.offset)
            self._V.append(-coef[ii, jj])
        self._b.append(rows_b)
        self.nrows += rows_b.shape[0]

    def problem(self, c: np.ndarray, offset: float, name: str) -> ConicProblem:
        rows = np.concatenate(self._I) if self._I else np.zeros(0, dtype=int)
        J = np.concatenate(self._J) if self._J else np.zeros(0, dtype=int)
        V = np.concatenate(self._V) if self._V else np.zeros(0)
        A = sp.csc_matrix((V, (rows, J)), shape=(self.nrows, self.nvar))
        var_map = {k: slice(v.offset, v.offset + v.size) for k, v in self.vars.items()}
        return ConicProblem(c, A, np.concatenate(self._b), list(self.cones), None, offset, var_map, name)


@dataclass
class TaskSDP:
    """An assembled task SDP with what is needed to read its solution.

    Attributes:
        problem: The conic program (objective divided by ``scale``).
        scale: Objective scale.
        vars: Variable blocks by name (``S{τ}``, ``U{τ}``, ``Y{τ}``, ``V0``).
        labels: One label per cone (``relax{τ}``, ``rec{τ}``, ``term:{task}``, ``chance:{task}:{τ}``).
        chance: Imposed chance stages per task index.
        sys: The task's system.
        T: N+1 diagonal state scalings (as vectors) of the variables.
        S: N diagonal input scalings.
    """

    problem: ConicProblem
    scale: float
    vars: dict[str, _Var]
    labels: list[str]
    chance: dict[int, list[int]]
    sys: TaskSystem
    T: list[np.ndarray]
    S: list[np.ndarray]


def lqr_covariance(sys: TaskSystem, Q: np.ndarray, R: list[np.ndarray]) -> tuple[float, np.ndarray]:
    """Value and closed-loop covariance of the unconstrained finite-horizon LQR of a task's system."""
    N = len(sys.B)
    J, K = riccati(sys.A, sys.B, Q, R, sys.Sigma0, sys.D)
    F = np.stack([sys.A[t] + sys.B[t] @ K[t] for t in range(N)])
    _, Sig = propagate(F, np.zeros((N, sys.na)), np.zeros(sys.na), sys.Sigma0, sys.D)
    return J, Sig


def _scalings(sys: TaskSystem, Sig: np.ndarray, mode: str) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Diagonal state scalings ``T_τ`` of the SDP variables (and unit input scalings ``S_τ``).

    ``mode="lqr"``: ``T_τ = diag(√Σ^lqr_τ,jj)`` from the task's unconstrained LQR closed loop
    (:func:`lqr_covariance`), floored at 1e-3 of its largest entry (1e-6 in variance), so that the covariance
    variables are O(1) entrywise; ``"none"``: no scaling. Measured with the task-1 gains fixed, task 2 of the
    DIPC (N = 10 / 30, chance on) and of a UR5 stack, against cvxpy + CLARABEL: without scaling 12978 /
    21373.8 / 1.16886 (2-3 re-solves), with it 11377.7 / 21374.1 / 1.16886 (reference 11371.2 / 21373.9 /
    1.16862-1.16887); the DIPC covariances span 6e-6..4e2 (positions vs terminal velocities). A scaling
    from an LQR with constraint penalties was measured worse (UR5: 1.263), and so was scaling the inputs.
    """
    N = len(sys.B)
    if mode == "none":
        return [np.ones(sys.na)] * (N + 1), [np.ones(Bt.shape[1]) for Bt in sys.B]
    if mode != "lqr":
        raise ValueError(f"unknown scaling '{mode}' (valid: lqr, none)")

    def floor(d: np.ndarray) -> np.ndarray:
        d = np.maximum(d, 0.0)
        return np.sqrt(np.maximum(d, max(1e-6 * float(d.max(initial=0.0)), 1e-12)))

    T = [floor(np.diag(Sig[t])) for t in range(N + 1)]
    T[0] = np.ones(sys.na)  # Σ_0 is data, not a variable
    S = [np.ones(Bt.shape[1]) for Bt in sys.B]
    return T, S


def _outputs(model: LinearModel, sys: TaskSystem, k: int) -> np.ndarray:
    """(N+1, d_k, na) task-state Jacobians of task ``k`` on ``ξ``."""
    return sys.lift(model.G[k])


def _cost_mats(
    model: LinearModel, sys: TaskSystem, i: int, task: SFTask
) -> tuple[np.ndarray, list[np.ndarray]]:
    """``Q_τ = Gᵀ R_x G`` on ``ξ`` (τ = 0..N) and ``R_τ = Zᵀ R_u Z`` (τ = 0..N−1)."""
    G = _outputs(model, sys, i)
    Q = np.einsum("tda,de,teb->tab", G, task.Rx, G)
    R = [Z.T @ task.Ru @ Z for Z in model.Z[i]]
    return Q, R


def assemble_task(
    model: LinearModel,
    tasks: list[SFTask],
    i: int,
    sys: TaskSystem,
    opts: SFOptions,
    chance: dict[int, list[int]] | None = None,
    scale: float | None = None,
    backoff: float = 0.0,
    torque_mean: np.ndarray | None = None,
    torque_kappa: float = 1.0,
) -> TaskSDP:
    """Assemble the covariance SDP of task ``i`` (0-based) on its system ``sys`` (docs/method.md §11).

    Args:
        model: Linear model.
        tasks: All tasks (priority order).
        i: Task index.
        sys: The system with the higher-priority policies fixed (:func:`first_system`, :func:`next_system`).
        opts: Options.
        chance: Chance stages per task index ``k ≤ i`` (default: ``opts.chance_stages`` for the own task
            and, when preserving, every higher task; none with constraint generation).
        scale: Objective scale (default: ``opts.objective_scale`` or the task's LQR value).
        backoff: Relative tightening of every upper bound (terminal, chance and torque).
        torque_mean: (N, n) mean total torque deviation of levels ``1..i``; with ``opts.torque`` the torque
            chance constraints are added (:func:`input_constraint_rows`).
        torque_kappa: Share ``κ`` of the stochastic room ``u_max − |μ|`` this level may use.

    Returns:
        The assembled :class:`TaskSDP`.
    """
    N, na = model.N, sys.na
    nfix = sys.nfix
    nf = na - nfix
    S0 = sys.S0
    r0 = S0.shape[1]
    task = tasks[i]
    ps = [Bt.shape[1] for Bt in sys.B]
    Q, R = _cost_mats(model, sys, i, task)
    _, Sig_lqr = lqr_covariance(sys, Q, R)
    if scale is None:
        scale = opts.objective_scale
    Ts, Ss = _scalings(sys, Sig_lqr, opts.scaling)
    higher = list(range(i)) if opts.preserve else []
    if chance is None:
        chance = {}
        if opts.chance != "off" and not opts.generation:
            stages = list(opts.chance_stages if opts.chance_stages is not None else range(1, N))
            for k in [*higher, i]:
                if tasks[k].chance_bound is not None:
                    chance[k] = stages
    asm = _Assembler()
    for t in range(N):  # variables, stage by stage (banded KKT)
        if t == 0:
            if ps[0] and r0:
                asm.var("V0", "gen", (ps[0], r0))
                asm.var("Y0", "sym", (ps[0], ps[0]))
        elif ps[t]:
            asm.var(f"U{t}", "gen", (ps[t], na))
            asm.var(f"Y{t}", "sym", (ps[t], ps[t]))
        asm.var(f"S{t + 1}", "sym", (nf, nf))
        if nfix:
            asm.var(f"C{t + 1}", "gen", (nf, nfix))
    eye = np.eye(na)
    D = sys.D
    Ef, Ec = eye[:, :nf], eye[:, nf:]
    Pfix = (
        [None] * (N + 1)
        if sys.P is None
        else [sys.P[t] / np.outer(Ts[t][nf:], Ts[t][nf:]) for t in range(N + 1)]
    )

    def sig(L: np.ndarray, t: int, R: np.ndarray | None = None) -> tuple[list, np.ndarray]:
        """Terms and constant of ``L Σ'_t Rᵀ`` (``R = L`` unless given; ``Σ'_t`` a variable, t ≥ 1)."""
        R = L if R is None else R
        terms = [(L @ Ef, f"S{t}", R @ Ef, False)]
        const = np.zeros((L.shape[0], R.shape[0]))
        if nfix:
            terms.append((L @ Ef, f"C{t}", R @ Ec, True))
            const = L @ Ec @ Pfix[t] @ Ec.T @ R.T
        return terms, const

    # All blocks below are in scaled coordinates Σ' = T⁻¹ΣT⁻¹, Ũ' = S⁻¹ŨT⁻¹, Ỹ' = S⁻¹ỸS⁻¹, V_0' = S⁻¹V_0
    # (congruences of every LMI): Ā' = T_{τ+1}⁻¹ Ā T_τ, B̄' = T_{τ+1}⁻¹ B̄ S_τ, outputs G' = G T_τ.
    for t in range(N):  # stage relaxations (S-14) and covariance recursions (S-15)
        p = ps[t]
        has_u = p > 0 and (t > 0 or r0 > 0)
        if has_u:
            if t == 0:
                sz = p + r0
                Et, Eb = np.eye(sz)[:, :p], np.eye(sz)[:, p:]
                const = np.zeros((sz, sz))
                const[p:, p:] = np.eye(r0)
                asm.lmi("relax0", sz, const, [(Et, "Y0", Et, False), (Et, "V0", Eb, True)])
            else:
                sz = p + na
                Et, Eb = np.eye(sz)[:, :p], np.eye(sz)[:, p:]
                st, sc_ = sig(Eb, t)
                terms = [(Et, f"Y{t}", Et, False), (Et, f"U{t}", Eb, True), *st]
                asm.lmi(f"relax{t}", sz, sc_, terms)
        Ab = sys.A[t] * Ts[t][None, :] / Ts[t + 1][:, None]
        Bb = sys.B[t] * Ss[t][None, :] / Ts[t + 1][:, None]
        terms, const = sig(eye, t + 1)
        const = const - D / np.outer(Ts[t + 1], Ts[t + 1])
        if t == 0:
            AS = (sys.A[t] @ S0) / Ts[t + 1][:, None]
            const -= AS @ AS.T
            if has_u:
                terms += [(-Bb, "V0", AS, True), (-Bb, "Y0", Bb, False)]
        else:
            st, sc_ = sig(-Ab, t, Ab)
            terms += st
            const = const + sc_
            if has_u:
                terms += [(-Bb, f"U{t}", Ab, True), (-Bb, f"Y{t}", Bb, False)]
        asm.lmi(f"rec{t}", nf, const, terms, sub=np.arange(nf))
        if nfix:  # the ec block of the slack is zero (its cc block is identically zero)
            asm.equal(f"rec{t}x", const, terms, np.arange(nf), np.arange(nf, na))
    # terminal constraints: own (margin when preserving) and preserved higher tasks at Σ^d
    for k in [*higher, i]:
        tk = tasks[k]
        SG = _outputs(model, sys, k)[N, : tk.n_pos] * Ts[N][None, :]
        bound = tk.sigma_d * (opts.margin if (k == i and opts.preserve) else 1.0) * (1.0 - backoff)
        st, sc_ = sig(-SG, N, SG)
        asm.lmi(f"term:{tk.name}", tk.n_pos, bound + sc_, st)
    # chance constraints (λ_max form: PSD cone of size d_c; trace form: one row)
    form = "trace" if opts.chance == "trace" else "psd"
    for k, stages in sorted(chance.items()):
        tk = tasks[k]
        if tk.chance_bound is None:
            continue
        dc = tk.chance_sel.shape[0]
        Gk = _outputs(model, sys, k)
        for t in stages:
            PG = (tk.chance_sel @ Gk[t]) * Ts[t][None, :]
            # λ_max form: c I − Φ G Σ Gᵀ Φᵀ ⪰ 0; trace form: tr(c/d_c I − Φ G Σ Gᵀ Φᵀ) = c − tr(…) ≥ 0
            cb = tk.chance_bound * (_chance_margin(opts) if k == i else 1.0) * (1.0 - backoff)
            bnd = cb * np.eye(dc) / (dc if form == "trace" else 1.0)
            st, sc_ = sig(-PG, t, PG)
            asm.lmi(f"chance:{tk.name}:{t}", dc, bnd + sc_, st, form=form)
    # input constraints (torque limits, issue 7): one row per stage and joint
    if opts.torque is not None:
        tm = np.zeros((N, model.n)) if torque_mean is None else torque_mean
        input_constraint_rows(asm, sys, model.Z[i], opts.torque, tm, torque_kappa, Ts, Ss, sig, backoff)
    c = np.zeros(asm.nvar)
    r, cc, w = _svec_idx(nf)
    offset = float(np.trace(Q[0] @ sys.Sigma0))
    for t in range(1, N + 1):
        Qs = Q[t] * np.outer(Ts[t], Ts[t])
        v = asm.vars[f"S{t}"]
        c[v.offset : v.offset + v.size] += Qs[:nf, :nf][r, cc] * w
        if nfix:  # tr(QΣ) = tr(Q_ee S_ee) + 2 tr(Q_ce S_ec) + tr(Q_cc P)
            v = asm.vars[f"C{t}"]
            c[v.offset : v.offset + v.size] += 2.0 * Qs[:nf, nf:].ravel(order="F")
            offset += float(np.trace(Qs[nf:, nf:] @ Pfix[t]))
    for t in range(N):
        name = "Y0" if t == 0 else f"Y{t}"
        if name in asm.vars:
            v = asm.vars[name]
            rp, cp, wp = _svec_idx(ps[t])
            c[v.offset : v.offset + v.size] += (R[t] * np.outer(Ss[t], Ss[t]))[rp, cp] * wp
    if scale is None:  # normalise the cost vector of the (state-scaled) variables: max |c| = 1
        cmax = float(np.abs(c).max(initial=0.0))
        scale = cmax if np.isfinite(cmax) and cmax > 0 else 1.0
    prob = asm.problem(c / scale, offset / scale, name=f"hcc-sf task {task.name}")
    return TaskSDP(prob, float(scale), asm.vars, asm.labels, chance, sys, Ts, Ss)


# ------------------------------------------------------------ reading
@dataclass
class CovSolution:
    """Covariance-part solution of one task SDP, read back and recovered.

    Attributes:
        Sigma: (N+1, na, na) SDP covariances (``Σ_0`` fixed).
        U: N arrays ``Ũ_τ`` (p x na) (``V_0 S̄_0ᵀ`` at τ = 0).
        Y: N arrays ``Ỹ_τ``.
        K: N recovered gains ``K̃_τ`` (p x na).
        relax_gap: (N,) ``‖Ỹ − K̃ Σ K̃ᵀ‖_F / ‖Ỹ‖_F`` (0 where ``Ỹ = 0``).
        rec_slack: (N,) ``‖Σ_{τ+1} − RHS‖_F / ‖Σ_{τ+1}‖_F`` of (S-15).
        rec_min_eig: (N,) smallest eigenvalue of the (S-15) slack (≥ 0 up to solver tolerance).
        truncated: (N,) directions dropped in the gain recovery.
        cond: (N,) condition numbers of ``Σ_τ`` (of ``Σ_q0`` at τ = 0).
    """

    Sigma: np.ndarray
    U: list[np.ndarray]
    Y: list[np.ndarray]
    K: list[np.ndarray]
    relax_gap: np.ndarray
    rec_slack: np.ndarray
    rec_min_eig: np.ndarray
    truncated: np.ndarray
    cond: np.ndarray


def read_solution(model: LinearModel, sdp: TaskSDP, x: np.ndarray, rtol: float) -> CovSolution:
    """Unpack ``x``, recover ``K̃_τ = Ũ_τ Σ_τ^+`` and evaluate the relaxation gap and recursion slack."""
    N = model.N
    sys = sdp.sys
    na, S0 = sys.na, sys.S0
    r0 = S0.shape[1]

    def get(name: str) -> np.ndarray | None:
        v = sdp.vars.get(name)
        if v is None:
            return None
        seg = x[v.offset : v.offset + v.size]
        return smat(seg, v.shape[0]) if v.kind == "sym" else seg.reshape(v.shape, order="F")

    Ts, Ss = sdp.T, sdp.S
    nf = na - sys.nfix
    Sig = np.zeros((N + 1, na, na))
    Sig[0] = sys.Sigma0
    for t in range(1, N + 1):
        Sig[t, :nf, :nf] = get(f"S{t}")
        if sys.nfix:
            assert sys.P is not None
            Sig[t, :nf, nf:] = get(f"C{t}")
            Sig[t, nf:, :nf] = Sig[t, :nf, nf:].T
            Sig[t, nf:, nf:] = sys.P[t] / np.outer(Ts[t][nf:], Ts[t][nf:])
        Sig[t] *= np.outer(Ts[t], Ts[t])
    Us, Ys, Ks = [], [], []
    gaps, slack, mine, trunc, cond = (np.zeros(N) for _ in range(5))
    for t in range(N):
        p = sys.B[t].shape[1]
        if t == 0:
            V0, Y0 = get("V0"), get("Y0")
            Y = np.zeros((p, p)) if Y0 is None else Y0 * np.outer(Ss[0], Ss[0])
            V = np.zeros((p, r0)) if V0 is None else V0 * Ss[0][:, None]
            U = V @ S0.T
            K = V @ np.linalg.pinv(S0)  # minimum-norm gain: zero on directions without initial spread
            trunc[t] = na - r0
            sv = np.linalg.svd(S0, compute_uv=False)
            cond[t] = float((sv[0] / sv[-1]) ** 2) if r0 else float("inf")
        else:
            Ut, Yt = get(f"U{t}"), get(f"Y{t}")
            U = np.zeros((p, na)) if Ut is None else Ut * np.outer(Ss[t], Ts[t])
            Y = np.zeros((p, p)) if Yt is None else Yt * np.outer(Ss[t], Ss[t])
            K, trunc[t], cond[t] = recover_gain(U, Sig[t], rtol)
        KSK = K @ Sig[t] @ K.T
        ny = np.linalg.norm(Y)
        gaps[t] = np.linalg.norm(Y - KSK) / ny if ny > 0 else 0.0
        Ab, Bb = sys.A[t], sys.B[t]
        rhs = Ab @ Sig[t] @ Ab.T + Ab @ U.T @ Bb.T + Bb @ U @ Ab.T + Bb @ Y @ Bb.T + sys.D
        res = Sig[t + 1] - rhs
        slack[t] = np.linalg.norm(res) / max(float(np.linalg.norm(Sig[t + 1])), 1e-300)
        mine[t] = float(np.linalg.eigvalsh(0.5 * (res + res.T))[0])
        Us.append(U)
        Ys.append(Y)
        Ks.append(K)
    return CovSolution(Sig, Us, Ys, Ks, gaps, slack, mine, trunc, cond)


# ------------------------------------------------------------ mean part
def solve_mean(
    model: LinearModel, tasks: list[SFTask], i: int, sys: TaskSystem, preserve: bool
) -> tuple[list[np.ndarray], np.ndarray, float, str]:
    """Own mean inputs ``ū_τ`` of task ``i`` (closed-form equality-constrained least squares).

    ``m_{τ+1} = Ā m_τ + c_τ + B̄ ū_τ``; minimise ``Σ m_τᵀ Q_τ m_τ + Σ ū_τᵀ R_τ ū_τ`` subject to the
    terminal mean equalities of the own and (when preserving) higher tasks, via the KKT system.

    Returns:
        ``(ū per stage, m (N+1, na), mean cost, status)``; status ``"ok"`` or ``"infeasible"``.
    """
    N, na = model.N, sys.na
    Q, R = _cost_mats(model, sys, i, tasks[i])
    ps = [Bt.shape[1] for Bt in sys.B]
    mf = np.zeros((N + 1, na))  # free response: m = mf + Γ ū
    mf[0] = sys.mu0
    for t in range(N):
        mf[t + 1] = sys.A[t] @ mf[t] + sys.c[t]
    offs = np.concatenate([[0], np.cumsum(ps)]).astype(int)
    keep = [k for k in range(i + 1) if k == i or preserve]
    SGs = [_outputs(model, sys, k)[N, : tasks[k].n_pos] for k in keep]
    e = np.concatenate([tasks[k].mean_offset - SG @ mf[N] for k, SG in zip(keep, SGs, strict=True)])
    if np.all(np.abs(e) <= 1e-12) and np.all(np.abs(mf) <= 1e-14):
        return [np.zeros(p) for p in ps], mf, 0.0, "ok"
    P = int(offs[-1])
    Gam = np.zeros((N + 1, na, P))
    for t in range(N):
        Gam[t + 1] = sys.A[t] @ Gam[t]
        Gam[t + 1][:, offs[t] : offs[t + 1]] += sys.B[t]
    H = sum(Gam[t].T @ Q[t] @ Gam[t] for t in range(N + 1))
    g = sum(Gam[t].T @ Q[t] @ mf[t] for t in range(N + 1))
    for t in range(N):
        H[offs[t] : offs[t + 1], offs[t] : offs[t + 1]] += R[t]
    E = np.vstack([SG @ Gam[N] for SG in SGs])
    ne = E.shape[0]
    KKT = np.block([[2 * H, E.T], [E, np.zeros((ne, ne))]])
    sol = np.linalg.lstsq(KKT, np.concatenate([-2 * g, e]), rcond=None)[0]
    u = sol[:P]
    status = "ok" if np.linalg.norm(E @ u - e) <= 1e-8 * (1.0 + np.linalg.norm(e)) else "infeasible"
    m = mf + np.einsum("tap,p->ta", Gam, u)
    ub = [u[offs[t] : offs[t + 1]] for t in range(N)]
    cost = float(sum(m[t] @ Q[t] @ m[t] for t in range(N + 1)) + sum(ub[t] @ R[t] @ ub[t] for t in range(N)))
    return ub, m, cost, status


# ------------------------------------------------------------ solving
@dataclass
class TaskResult:
    """Outcome of one priority level.

    Attributes:
        name: Task name.
        status: ``"ok"`` or a failure status.
        message: One line on failures or notes.
        K: N gains ``K̃_{i,τ}`` (p x na) on the task's state ``ξ``.
        v: N feedforward vectors ``v_{i,τ}`` (p,).
        sys: The system the task controlled.
        loop: The closed loop of tasks ``1..i`` (None on failure).
        cov: Recovered covariance-part solution (None when the solve failed).
        Sigma: (N+1, na, na) exact closed-loop covariance of ``ξ`` after this task.
        mean: (N+1, na) exact closed-loop mean of ``ξ`` after this task.
        info: JSON-ready diagnostics.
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


def _variant(solver: SDPSolver, extra: dict[str, Any]) -> SDPSolver:
    """The same back-end with ``extra`` native settings (explicit settings of ``solver`` win)."""
    return type(solver)(solver.option, **{**extra, **solver.settings})


def _usable(res: SDPResult, problem: ConicProblem, loose: float) -> bool:
    """Whether a non-optimal result still carries a point worth judging by the exact propagation."""
    if res.x is None or res.verification is None:
        return False
    v = res.verification
    tol = loose * max(1.0, float(np.abs(problem.b).max(initial=0.0)))
    return v.eq_residual <= tol and min(v.nonneg_min, v.soc_min, v.psd_min_eig) >= -tol


def _solve_accepting(
    solver: SDPSolver,
    problem: ConicProblem,
    accuracy: str,
    loose: float = 1e-3,
    deadline: float | None = None,
) -> tuple[SDPResult, list[dict[str, Any]]]:
    """Solve with :data:`FIRST_SETTINGS`, then :data:`RETRY_SETTINGS`, until a usable point comes back.

    A verified optimum is returned at once; so is a non-optimal one (``AlmostSolved``, or "optimal" but
    failing the strict independent check) whose cone residuals are within ``loose`` (x data scale): the
    exact propagation of its recovered gains then decides (measured on the DIPC: the retries cost 2-3x
    the time and did not improve such points). Otherwise the next settings are tried.

    ``deadline`` (a ``time.perf_counter()`` value) bounds all attempts: each gets the time that is left, and
    none starts after it (status ``time_limit``).

    Returns the accepted (or best) result and the list of attempts (JSON-ready).
    """
    attempts: list[dict[str, Any]] = []
    variants = [FIRST_SETTINGS.get(solver.name, {})] + RETRY_SETTINGS.get(solver.name, [])
    best: SDPResult | None = None
    for extra in variants:
        left = None if deadline is None else deadline - time.perf_counter()
        if left is not None and left <= 0:
            if best is None:
                best = SDPResult(conic.TIME_LIMIT, None, backend=solver.spec, message="time limit reached")
            break
        s = _variant(solver, extra) if extra else solver
        res = solve_and_verify(s, problem, accuracy=accuracy, time_limit=left)
        attempts.append({"settings": extra, **res.info()})
        if res.status == conic.OPTIMAL or _usable(res, problem, loose):
            return res, attempts
        if best is None or (best.x is None and res.x is not None):
            best = res
    assert best is not None
    return best, attempts


def _stage_value(tk: SFTask, G: np.ndarray, S: np.ndarray, form: str) -> float:
    """``λ_max(Φ G S Gᵀ Φᵀ)`` (or its trace) for one stage."""
    PG = tk.chance_sel @ G
    Sc = PG @ S @ PG.T
    return float(np.trace(Sc)) if form == "trace" else float(np.linalg.eigvalsh(Sc)[-1])


def check_constraints(
    model: LinearModel,
    tasks: list[SFTask],
    ks: list[int],
    Sigma: np.ndarray,
    opts: SFOptions,
) -> dict[str, Any]:
    """Terminal and chance constraint margins of tasks ``ks`` for a covariance sequence ``Sigma`` of ``δx``.

    Returns, per task name: ``terminal_eig`` = ``eig(Σ^d − S G Σ_N Gᵀ Sᵀ)`` (ascending),
    ``terminal_ratio`` = ``λ_max(Σ^{d,-1/2} S G Σ_N Gᵀ Sᵀ Σ^{d,-1/2})`` (≤ 1 when met), ``chance_ratio`` =
    ``max_τ λ_max(Φ G Σ_τ Gᵀ Φᵀ)/c`` (or the trace ratio) with its worst stage, and ``ok``
    (within ``opts.accept_tol``).
    """
    N = model.N
    stages = list(opts.chance_stages if opts.chance_stages is not None else range(1, N))
    S = Sigma
    out: dict[str, Any] = {}
    for k in ks:
        tk = tasks[k]
        SG = model.G[k][N, : tk.n_pos]
        SN = SG @ S[N] @ SG.T
        Li = np.linalg.inv(np.linalg.cholesky(tk.sigma_d))
        ratio = float(np.linalg.eigvalsh(Li @ SN @ Li.T)[-1])
        d: dict[str, Any] = {
            "terminal_eig": np.linalg.eigvalsh(tk.sigma_d - SN).tolist(),
            "terminal_ratio": ratio,
        }
        ok = ratio <= 1.0 + opts.accept_tol
        if tk.chance_bound is not None and opts.chance != "off" and stages:
            vals = (
                np.array([_stage_value(tk, model.G[k][t], S[t], opts.chance) for t in stages])
                / tk.chance_bound
            )
            worst = int(np.argmax(vals))
            d["chance_ratio"] = float(vals[worst])
            d["chance_worst_stage"] = int(stages[worst])
            ok = ok and d["chance_ratio"] <= 1.0 + opts.accept_tol
        d["ok"] = bool(ok)
        out[tk.name] = d
    return out


def _chance_violations(
    model: LinearModel,
    tasks: list[SFTask],
    ks: list[int],
    Sigma: np.ndarray,
    opts: SFOptions,
    imposed: dict[int, list[int]],
) -> dict[int, list[int]]:
    """Stages whose (SDP) ``δx`` covariance violates a chance constraint not yet imposed (generation)."""
    stages = list(opts.chance_stages if opts.chance_stages is not None else range(1, model.N))
    S = Sigma
    new: dict[int, list[int]] = {}
    for k in ks:
        tk = tasks[k]
        if tk.chance_bound is None:
            continue
        have = set(imposed.get(k, []))
        for t in stages:
            if t not in have and _stage_value(tk, model.G[k][t], S[t], opts.chance) > tk.chance_bound * (
                1 + 1e-7
            ):
                new.setdefault(k, []).append(t)
    return new


def noise_floor_violation(
    model: LinearModel, tasks: list[SFTask], i: int, sys: TaskSystem, opts: SFOptions
) -> str:
    """A necessary-condition check: the noise of the step just before a stage is beyond any control.

    ``Cov δx_τ ⪰ D`` for τ ≥ 1 whatever the policy (the last noise sample enters after the last input), so a
    terminal bound with ``S G_N D G_Nᵀ Sᵀ ⋠ bound`` or a chance bound with ``λ_max(Φ G_τ D G_τᵀ Φᵀ) > c`` makes
    the SDP infeasible (docs/method.md §4, E12). Returns a one-line message naming the task and stage, or "".
    """
    N = model.N
    D = model.D
    ks = [*range(i), i] if opts.preserve else [i]
    stages = list(opts.chance_stages if opts.chance_stages is not None else range(1, N))
    for k in ks:
        tk = tasks[k]
        SG = model.G[k][N, : tk.n_pos]
        bound = tk.sigma_d * (opts.margin if (k == i and opts.preserve) else 1.0)
        Li = np.linalg.inv(np.linalg.cholesky(bound))
        r = float(np.linalg.eigvalsh(Li @ SG @ D @ SG.T @ Li.T)[-1])
        if r > 1.0:
            return (
                f"task '{tk.name}': infeasible terminal bound: the last step's noise alone gives {r:.3g} x the bound "
                f"{np.diag(bound).round(8).tolist()} (raise sigma_d or lower the noise)"
            )
        if tk.chance_bound is not None and opts.chance != "off":
            for t in stages:
                v = _stage_value(tk, model.G[k][t], D, opts.chance)
                if v > tk.chance_bound * (_chance_margin(opts) if k == i else 1.0):
                    return (
                        f"task '{tk.name}': infeasible chance bound at stage {t}: the previous step's noise alone "
                        f"gives {v:.3g} > c = {tk.chance_bound:.3g} (raise eps)"
                    )
    return ""


def _solve_cov(
    model: LinearModel,
    tasks: list[SFTask],
    i: int,
    sys: TaskSystem,
    solver: SDPSolver,
    opts: SFOptions,
    backoff: float,
    scale: float | None,
    deadline: float | None = None,
    torque_mean: np.ndarray | None = None,
    torque_kappa: float = 1.0,
) -> tuple[TaskSDP, SDPResult, CovSolution | None, dict[str, Any]]:
    """Assemble and solve the covariance SDP of task ``i`` (with constraint generation if enabled)."""
    ks = [*range(i), i] if opts.preserve else [i]
    imposed: dict[int, list[int]] | None = None if not opts.generation else {}
    st: dict[str, Any] = {
        "build_time": 0.0,
        "solver_setup_time": 0.0,
        "solve_time": 0.0,
        "iterations": 0,
        "chance_rounds": [],
        "attempts": [],
    }
    while True:
        tb = time.perf_counter()
        sdp = assemble_task(
            model, tasks, i, sys, opts, chance=imposed, scale=scale, backoff=backoff,
            torque_mean=torque_mean, torque_kappa=torque_kappa,
        )  # fmt: skip
        scale = sdp.scale
        st["build_time"] += time.perf_counter() - tb
        res, att = _solve_accepting(solver, sdp.problem, opts.accuracy, deadline=deadline)
        st["attempts"] += att
        st["solve_time"] += sum(a["solve_time"] for a in att)
        st["solver_setup_time"] += sum(a["setup_time"] for a in att)
        st["iterations"] += sum(int(a["iterations"]) for a in att)
        n_ch = sum(len(v) for v in sdp.chance.values())
        st["chance_rounds"].append({"chance_cones": n_ch, "status": res.status})
        if res.x is None:
            return sdp, res, None, st
        sol = read_solution(model, sdp, res.x, opts.recover_rtol)
        if not opts.generation or opts.chance == "off":
            return sdp, res, sol, st
        new = _chance_violations(model, tasks, ks, sys.dx_cov(sol.Sigma), opts, sdp.chance)
        if not new:
            return sdp, res, sol, st
        imposed = {
            k: sorted(set(sdp.chance.get(k, [])) | set(new.get(k, []))) for k in set(sdp.chance) | set(new)
        }


def _significant_gap(sol: CovSolution, rel: float = 1e-3) -> float:
    """Largest stage gap ``‖Ỹ − K̃ΣK̃ᵀ‖/‖Ỹ‖`` over stages with ``‖Ỹ_τ‖ ≥ rel·max_τ ‖Ỹ_τ‖``.

    Where ``Ỹ_τ`` is (numerically) zero the relative gap is a ratio of round-off and says nothing.
    """
    norms = np.array([np.linalg.norm(Y) for Y in sol.Y])
    if norms.size == 0 or norms.max() <= 0:
        return 0.0
    keep = norms >= rel * norms.max()
    return float(sol.relax_gap[keep].max())


def _cost_gap(sol: CovSolution, sdp: TaskSDP, model: LinearModel, i: int, tasks: list[SFTask]) -> float:
    """Share of the SDP's input cost that the relaxation adds: ``Σ tr R(Ỹ − K̃ΣK̃ᵀ) / Σ tr R Ỹ``."""
    _, R = _cost_mats(model, sdp.sys, i, tasks[i])
    num = sum(
        float(np.trace(R[t] @ (sol.Y[t] - sol.K[t] @ sol.Sigma[t] @ sol.K[t].T))) for t in range(model.N)
    )
    den = sum(float(np.trace(R[t] @ sol.Y[t])) for t in range(model.N))
    return num / den if den > 0 else 0.0


def _violation(chk: dict[str, Any]) -> float:
    """Largest relative constraint violation in a :func:`check_constraints` result (≤ 0 when all are met)."""
    v = -np.inf
    for d in chk.values():
        v = max(v, d["terminal_ratio"] - 1.0, d.get("chance_ratio", 0.0) - 1.0)
    return float(v)


def evaluate_policy(
    model: LinearModel, tasks: list[SFTask], i: int, sys: TaskSystem, K: list[np.ndarray], v: list[np.ndarray]
) -> tuple[ClosedLoop, np.ndarray, np.ndarray, float, float]:
    """Exact linear-model evaluation of task ``i``'s policy ``ũ = v + K ξ`` on its system.

    Returns:
        ``(closed loop, mean (N+1, na), Σ (N+1, na, na), covariance cost, mean cost)``, costs being task i's
        ``Σ tr(Q Σ) + Σ tr(R K Σ Kᵀ)`` and ``Σ mᵀ Q m + Σ ūᵀ R ū`` with the own mean input ``ū = v + K m``.
    """
    N = model.N
    loop = close_loop(model, i, sys, K, v)
    m, Sig = propagate(loop.F, loop.f, loop.mu0, loop.S0 @ loop.S0.T, loop.Cw @ loop.Cw.T)
    Q, R = _cost_mats(model, sys, i, tasks[i])
    cov_cost = float(sum(np.trace(Q[t] @ Sig[t]) for t in range(N + 1)))
    cov_cost += float(sum(np.trace(R[t] @ K[t] @ Sig[t] @ K[t].T) for t in range(N)))
    ub = [v[t] + K[t] @ m[t] for t in range(N)]
    mean_cost = float(
        sum(m[t] @ Q[t] @ m[t] for t in range(N + 1)) + sum(ub[t] @ R[t] @ ub[t] for t in range(N))
    )
    return loop, m, Sig, cov_cost, mean_cost


def solve_task(
    model: LinearModel,
    tasks: list[SFTask],
    i: int,
    sys: TaskSystem,
    solver: SDPSolver,
    opts: SFOptions,
    deadline: float | None = None,
) -> TaskResult:
    """Solve priority level ``i`` on its system (higher-priority policies fixed inside ``sys``).

    After each solve the recovered gains are propagated exactly (:func:`propagate`) and every constraint of
    the task and of the preserved higher tasks is re-checked on the exact covariance. A violation that is a
    solver-tolerance effect (``accept_tol`` < violation ≤ 1e-2, relative) triggers up to ``max_backoff``
    re-solves: first at ``accuracy="high"``, then with every upper bound backed off by ``2·violation``
    (reported in ``tries``). Tiny residuals of (S-15) are amplified by the closed loop (measured on the DIPC,
    task 2: 5e-5 relative on a preserved chance bound at default accuracy, 7e-6 at high accuracy).

    Never raises for solver failures: the returned status says what happened.
    """
    N = model.N
    task = tasks[i]
    t0 = time.perf_counter()
    ks = [*range(i), i] if opts.preserve else [i]
    floor_msg = noise_floor_violation(model, tasks, i, sys, opts)
    if floor_msg:
        info0 = {"name": task.name, "hierarchy": sys.hierarchy, "time": time.perf_counter() - t0}
        return TaskResult(task.name, conic.INFEASIBLE, floor_msg, sys=sys, info=info0)
    lim, t_mean, t_kappa = opts.torque, None, 1.0
    if lim is not None:  # torque chance constraints: the mean part first (it fixes μ_u), then the room
        ub0, m0, _, _ = solve_mean(model, tasks, i, sys, opts.preserve)
        t_mean = torque_mean_deviation(model, i, sys, ub0, m0)
        fixed = t_mean if np.abs(t_mean).max(initial=0.0) > 1e-12 else None
        tmsg = reference_violation(lim, fixed, f"task '{task.name}'")
        if tmsg:
            info0 = {"name": task.name, "hierarchy": sys.hierarchy, "time": time.perf_counter() - t0}
            return TaskResult(task.name, conic.INFEASIBLE, tmsg, sys=sys, info=info0)
        t_kappa = level_factor(i, len(tasks), _chance_margin(opts))
    backoff, accuracy = opts.backoff, opts.accuracy
    scale: float | None = None
    totals: dict[str, Any] = {
        "build_time": 0.0,
        "solver_setup_time": 0.0,
        "solve_time": 0.0,
        "iterations": 0,
        "chance_rounds": [],
        "attempts": [],
    }
    tries: list[dict[str, Any]] = []
    zeros = [np.zeros(Bt.shape[1]) for Bt in sys.B]
    while True:
        sdp, res, sol, st = _solve_cov(
            model, tasks, i, sys, solver, replace(opts, accuracy=accuracy), backoff, scale, deadline,
            torque_mean=t_mean, torque_kappa=t_kappa,
        )  # fmt: skip
        scale = sdp.scale
        for key in ("build_time", "solver_setup_time", "solve_time", "iterations"):
            totals[key] += st[key]
        totals["chance_rounds"] += st["chance_rounds"]
        totals["attempts"] += st["attempts"]
        if sol is None:
            tries.append({"accuracy": accuracy, "backoff": backoff, "status": res.status})
            break
        loop0, _, Sig0, _, _ = evaluate_policy(model, tasks, i, sys, sol.K, zeros)
        chk = check_constraints(model, tasks, ks, sys.dx_cov(Sig0), opts)
        viol = _violation(chk)
        if lim is not None and t_mean is not None:
            viol = max(viol, _torque_violation(lim, t_kappa, t_mean, torque_std(loop0.H, Sig0)))
        tries.append({"accuracy": accuracy, "backoff": backoff, "status": res.status, "violation": viol})
        if viol <= opts.accept_tol or viol > 1e-2 or len(tries) > opts.max_backoff:
            break
        if accuracy != "high":  # first remedy: tighter solver tolerances
            accuracy = "high"
        else:  # then: back every upper bound off by twice the violation
            backoff = backoff + 2.0 * viol
    info: dict[str, Any] = {
        "name": task.name,
        "hierarchy": sys.hierarchy,
        "solver_status": res.status,
        "native_status": res.native_status,
        "backend": res.backend,
        **totals,
        "sizes": sdp.problem.sizes(),
        "objective_scale": scale,
        "tries": tries,
    }
    if sol is None:
        info["time"] = time.perf_counter() - t0
        msg = f"task '{task.name}': SDP {res.status} ({res.native_status}) {res.message}".strip()
        return TaskResult(task.name, res.status, msg, sys=sys, info=info)
    ubar, m_i, mean_cost, mstat = solve_mean(model, tasks, i, sys, opts.preserve)
    v_own = [ubar[t] - sol.K[t] @ m_i[t] for t in range(N)]
    loop, m, Sig, cov_cost, exact_mean = evaluate_policy(model, tasks, i, sys, sol.K, v_own)
    chk = check_constraints(model, tasks, ks, sys.dx_cov(Sig), opts)
    viol = _violation(chk)
    t_info: dict[str, Any] | None = None
    if lim is not None:  # torque chance constraints on the exact closed loop (levels 1..i)
        t_std = torque_std(loop.H, Sig)
        t_mu = np.einsum("tja,ta->tj", loop.H, m[:N]) + loop.v
        t_viol = _torque_violation(lim, t_kappa, t_mu, t_std)
        viol = max(viol, t_viol)
        t_info = {**lim.report(t_mu, t_std), "kappa": t_kappa, "violation": t_viol}
    assert res.x is not None
    sdp_obj = float(sdp.problem.objective(res.x)) * scale
    SG = _outputs(model, sys, i)[N, : task.n_pos]
    info.update(
        {
            "objective": sdp_obj + mean_cost,
            "objective_sdp": sdp_obj,
            "exact_cost": cov_cost + exact_mean,
            "exact_cost_cov": cov_cost,
            "mean_cost": exact_mean,
            "mean_status": mstat,
            "relaxation_gap_max": _significant_gap(sol),
            "relaxation_gap_cost": _cost_gap(sol, sdp, model, i, tasks),
            "relaxation_gap": sol.relax_gap.tolist(),
            "recursion_slack_max": float(sol.rec_slack.max()),
            "recursion_min_eig": float(sol.rec_min_eig.min()),
            "gain_recovery": {
                "rtol": opts.recover_rtol,
                "truncated_directions": int(sol.truncated[1:].sum()),
                "max_cond": float(sol.cond[1:].max(initial=0.0)),
            },
            "terminal_eig": np.linalg.eigvalsh(task.sigma_d - SG @ Sig[N] @ SG.T).tolist(),
            "terminal_eig_sdp": np.linalg.eigvalsh(task.sigma_d - SG @ sol.Sigma[N] @ SG.T).tolist(),
            "constraints_exact": chk,
            "constraints_sdp": check_constraints(model, tasks, [i], sys.dx_cov(sol.Sigma), opts),
            "max_violation": viol,
            "chance_stages": {tasks[k].name: list(v) for k, v in sdp.chance.items()},
            "time": time.perf_counter() - t0,
        }
    )
    if res.verification is not None:
        info["verification"] = res.verification.as_dict()
    if t_info is not None:
        info["torque"] = t_info
    exact_ok = viol <= opts.accept_tol
    info["constraints_met"] = bool(exact_ok)
    result = TaskResult(task.name, "ok", "", list(sol.K), v_own, sys, loop, sol, Sig, m, info)
    if mstat != "ok":
        result.status, result.message = (
            "infeasible",
            (f"task '{task.name}': terminal mean targets are not reachable on the linear model"),
        )
    elif res.status != conic.OPTIMAL:
        if exact_ok:
            result.message = f"solver status {res.status}; accepted after the exact-propagation check"
        else:
            result.status = res.status
            result.message = (
                f"task '{task.name}': SDP {res.status} and the recovered gains violate a constraint"
            )
    elif not exact_ok:
        result.status = conic.INACCURATE
        result.message = (
            f"task '{task.name}': the recovered gains violate a constraint by {viol:.2g} (relative) on the "
            "linear model (see constraints_exact)"
        )
    info["accepted"] = result.status == "ok"
    return result


def solve_stack(
    model: LinearModel,
    tasks: list[SFTask],
    solver: SDPSolver,
    opts: SFOptions | None = None,
    hierarchy: str = "state",
    Kf0: np.ndarray | None = None,
    given: dict[int, tuple[list[np.ndarray], list[np.ndarray]]] | None = None,
    ntasks: int | None = None,
    time_limit: float | None = None,
) -> StackResult:
    """Solve the priorities in order, each with the higher-priority policies fixed.

    Args:
        model: Linear model.
        tasks: Tasks in priority order.
        solver: SDP back-end.
        opts: Options (default :class:`SFOptions`).
        hierarchy: ``"state"`` (higher policies fixed as state-feedback gains, docs/method.md §11) or ``"noise"``
            (fixed as noise feedback, docs/method.md 3.3, through the augmented system of :class:`TaskSystem`).
        Kf0: Optional fixed (N, n, 2n) state-feedback gain acting before task 1 (default none).
        given: Policies ``{i: (K̃ list, v list)}`` to fix instead of solving (on task i's system ``ξ``), e.g.
            gains from another formulation.
        ntasks: Solve only the first ``ntasks`` tasks.
        time_limit: Seconds for the whole stack (None: none); an exceeded limit ends with ``time_limit``.

    Returns:
        The :class:`StackResult`; a failing level stops the sequence with its status.
    """
    if hierarchy not in ("state", "noise"):
        raise ValueError(f"unknown hierarchy '{hierarchy}' (valid: state, noise)")
    opts = opts or SFOptions()
    N = model.N
    out: list[TaskResult] = []
    t0 = time.perf_counter()
    deadline = None if time_limit is None else t0 + float(time_limit)
    sys = first_system(model, Kf0)
    loop: ClosedLoop | None = None
    for i in range(len(tasks) if ntasks is None else ntasks):
        if i > 0:
            assert loop is not None
            sys = next_system(model, i, loop, hierarchy)
        if given is not None and i in given:
            K, v = given[i]
            lp, m, Sig, cc, mc = evaluate_policy(model, tasks, i, sys, list(K), list(v))
            ks = [*range(i), i] if opts.preserve else [i]
            chk = check_constraints(model, tasks, ks, sys.dx_cov(Sig), opts)
            info = {"name": tasks[i].name, "given": True, "exact_cost": cc + mc, "constraints_exact": chk}
            r = TaskResult(tasks[i].name, "ok", "given policy", list(K), list(v), sys, lp, None, Sig, m, info)
        else:
            r = solve_task(model, tasks, i, sys, solver, opts, deadline)
        out.append(r)
        if r.status != "ok":
            return StackResult(r.status, r.message, hierarchy, out, info={"time": time.perf_counter() - t0})
        loop = r.loop
    final = out[-1]
    assert final.Sigma is not None and final.mean is not None and final.sys is not None
    S_fin = final.sys.dx_cov(final.Sigma)
    drift = {}  # how lower tasks changed the higher tasks' terminal covariance (docs/method.md 3.5)
    for i, r in enumerate(out):
        SG = model.G[i][N, : tasks[i].n_pos]
        assert r.Sigma is not None and r.sys is not None
        drift[r.name] = (SG @ (S_fin[N] - r.sys.dx_cov(r.Sigma[N])) @ SG.T).tolist()
    info = {"time": time.perf_counter() - t0, "terminal_change_by_lower": drift}
    return StackResult("ok", "", hierarchy, out, loop, final.sys.dx_mean(final.mean), S_fin, info)
