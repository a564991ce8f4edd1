"""Independent second implementation of the history-feedback HCC task SDPs, written directly in cvxpy.

This module is a *cross-check*: it re-derives docs/method.md sections 1-4 without using the production
lifting/assembly code (``hccbench.hcc.history``, ``hccbench.controllers.hcc``). It only
shares the plant Jacobians (``hccbench.sim.linearize``), the task output Jacobians
(``Robot.task_output_jacobian``), the null-space basis (``hccbench.hcc.nullspace.nullspace_basis``) and the
chi helpers (``hccbench.hcc.chi``).

Mathematics (deviation coordinates around the noise-free reference, pre-stabilised or not)::

    δx_{τ+1} = Ā_τ δx_τ + B_τ δu'_τ + C w_τ,        Ā_τ = A_τ + B_τ K^pre_τ   (K^pre = 0 when off)
    Φ(t, s) = Ā_{t-1} ⋯ Ā_s,   𝒜 = [Φ(t, 0)]_t,   ℬ[t, s] = Φ(t, s+1) B_s,   𝒞[t, s] = Φ(t, s+1) C   (S-4)
    𝒜_ζ = [𝒜 S_0, 𝒞 (I_N ⊗ W^{1/2})]                                                            (S-5)
    δ𝐱 = 𝒜_ζ ζ + ℬ (Σ_k 𝒵_k 𝐋_k) ζ + ℬ Σ_k 𝒵_k 𝐯_k        (𝐋_k causal: stage-τ rows use ζ_0..ζ_τ)
    F_j = 𝒢_j δ𝐱-factor,  m_j = 𝒢_j δ𝐱-mean                                                     (S-8)
    J_i = ‖𝓡_x^{1/2} m_i‖² + ‖𝓡_x^{1/2} F_i‖_F² + ‖𝓡_u^{1/2} U^m_i‖² + ‖𝓡_u^{1/2} U_i‖_F²         (S-9)

with the task-i torque ``U_i = 𝒵_i 𝐋_i + 𝒦^pre (δ𝐱-factor)`` for ``i = 1`` and
``U_i = 𝒵_i 𝐋_i + 𝒦^pre ℬ 𝒵_i 𝐋_i`` for ``i ≥ 2`` (the pre-stabiliser's reaction to task i's own torque is
charged to task i, docs/method.md 3.4), terminal LMI (S-11), chance LMIs (S-12) on *all* stages 1..N-1 (no
constraint generation) and preservation of every higher task's terminal/chance constraints (3.5).

Choices: the LMIs are written normalised, ``[[I, Σ̂^{-1/2} F], [·ᵀ, I]] ⪰ 0`` (the same sets as
``[[Σ̂, F], [·ᵀ, I]] ⪰ 0``; with the unnormalised form Clarabel failed or stalled on the UR5 case, whose
bounds are ~1e-4); the own terminal bound is ``margin Σ^d`` when preserving and higher tasks are preserved
at ``Σ^d``; the own chance bound is ``chance_margin c_i`` (docs/method.md: 1; the production default is the
terminal margin) and higher tasks are preserved at ``c_j``; the terminal mean of a preserved task is kept
(``S^pos m_{j,N} = μ^d_{j,N} − g_j(q^d_N)``). Supported stack options: noise hierarchy, chance on the full
task state at τ = 1..N−1 (λ_max form) or off, ``μ_δ0 = 0`` (the reference starts at μ_q0).

Not collected by pytest (no ``test_`` prefix); used by ``tests/test_hcc_crosscheck.py``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import cvxpy as cp
import numpy as np

from hccbench.hcc.chi import chance_radii, lmax_bound
from hccbench.hcc.nullspace import nullspace_basis
from hccbench.scenario import Scenario, build_scenario
from hccbench.sim import linearize, psd_factor

CHANCE_FORMS = ("lmax", "off")
SOLVERS = ("CLARABEL", "SCS")


# ---------------------------------------------------------------------------------------------- pure math
def tvlqr_gains(A: np.ndarray, B: np.ndarray, q: float = 1.0, r: float = 1e-2) -> np.ndarray:
    """Finite-horizon TV-LQR gains ``K_τ`` (``δu = K_τ δx``) for ``Q = q I``, ``R = r I``, ``P_N = Q``.

    Backward Riccati: ``K_τ = −(R + Bᵀ P_{τ+1} B)^{-1} Bᵀ P_{τ+1} A``, ``P_τ = Q + Aᵀ P_{τ+1} (A + B K_τ)``.

    Args:
        A: (N, 2n, 2n) state Jacobians.
        B: (N, 2n, n) input Jacobians.
        q: State weight (Q = q I).
        r: Input weight (R = r I).

    Returns:
        (N, n, 2n) gains.
    """
    N, nx, nu = B.shape
    Q, R = q * np.eye(nx), r * np.eye(nu)
    P = Q.copy()
    K = np.zeros((N, nu, nx))
    for t in range(N - 1, -1, -1):
        BtP = B[t].T @ P
        K[t] = -np.linalg.solve(R + BtP @ B[t], BtP @ A[t])
        P = Q + A[t].T @ P @ (A[t] + B[t] @ K[t])
        P = 0.5 * (P + P.T)
    return K


def transition_products(Abar: np.ndarray) -> np.ndarray:
    """``Φ[t, s] = Ā_{t−1} ⋯ Ā_s`` for ``t ≥ s`` (``Φ[s, s] = I``), zero for ``t < s``.

    Args:
        Abar: (N, nx, nx) (closed-loop) state matrices.

    Returns:
        (N+1, N+1, nx, nx).
    """
    N, nx, _ = Abar.shape
    Phi = np.zeros((N + 1, N + 1, nx, nx))
    for s in range(N + 1):
        Phi[s, s] = np.eye(nx)
        for t in range(s + 1, N + 1):
            Phi[t, s] = Abar[t - 1] @ Phi[t - 1, s]
    return Phi


def lifted_matrices(Abar: np.ndarray, B: np.ndarray, C: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The lifted matrices 𝒜, ℬ, 𝒞 of (S-4) by explicit products ``Φ(t, s)``.

    Args:
        Abar: (N, nx, nx).
        B: (N, nx, nu).
        C: (nx, nw0) noise input.

    Returns:
        ``𝒜`` (nx(N+1), nx), ``ℬ`` (nx(N+1), nu N), ``𝒞`` (nx(N+1), nw0 N); ℬ, 𝒞 strictly block lower triangular.
    """
    N, nx, nu = B.shape
    nc = C.shape[1]
    Phi = transition_products(Abar)
    calA = np.vstack([Phi[t, 0] for t in range(N + 1)])
    calB = np.zeros((nx * (N + 1), nu * N))
    calC = np.zeros((nx * (N + 1), nc * N))
    for t in range(N + 1):
        for s in range(t):
            calB[t * nx : (t + 1) * nx, s * nu : (s + 1) * nu] = Phi[t, s + 1] @ B[s]
            calC[t * nx : (t + 1) * nx, s * nc : (s + 1) * nc] = Phi[t, s + 1] @ C
    return calA, calB, calC


def exogenous_factor(calA: np.ndarray, calC: np.ndarray, S0: np.ndarray, Wh: np.ndarray, N: int) -> np.ndarray:
    """``𝒜_ζ = [𝒜 S_0, 𝒞 (I_N ⊗ W^{1/2})]`` (S-5), thin: ``r = r_0 + N n_w`` columns."""
    return np.hstack([calA @ S0, calC @ np.kron(np.eye(N), Wh)])


def blkdiag(blocks: list[np.ndarray]) -> np.ndarray:
    """Block-diagonal matrix of possibly rectangular blocks."""
    rows = sum(b.shape[0] for b in blocks)
    cols = sum(b.shape[1] for b in blocks)
    out = np.zeros((rows, cols))
    i = j = 0
    for b in blocks:
        out[i : i + b.shape[0], j : j + b.shape[1]] = b
        i += b.shape[0]
        j += b.shape[1]
    return out


def causal_mask(p: list[int], r0: int, nw: int, r: int) -> np.ndarray:
    """0/1 mask of the causal entries of 𝐋 (rows of stage τ may use columns ``0 .. r_0 + τ n_w − 1``)."""
    rows = []
    for tau, pt in enumerate(p):
        row = np.zeros((pt, r))
        row[:, : r0 + tau * nw] = 1.0
        rows.append(row)
    return np.vstack(rows)


def weight_root(R: np.ndarray) -> np.ndarray:
    """``L`` with ``Lᵀ L = R`` for a PSD ``R`` (symmetric square root)."""
    ev, V = np.linalg.eigh(0.5 * (R + R.T))
    return (V * np.sqrt(np.clip(ev, 0.0, None))) @ V.T


def riccati_cost(
    A: np.ndarray, B: np.ndarray, Q: list[np.ndarray], R: np.ndarray, Sigma0: np.ndarray, CWC: np.ndarray
) -> float:
    """Optimal stochastic LQR cost ``E Σ_{τ=0}^{N} δxᵀ Q_τ δx + Σ_{τ<N} δuᵀ R δu`` (full state information).

    ``P_N = Q_N``, ``P_τ = Q_τ + Aᵀ P A − Aᵀ P B (R + Bᵀ P B)^{-1} Bᵀ P A``; cost
    ``tr(P_0 Σ_0) + Σ_{τ=0}^{N−1} tr(P_{τ+1} C W Cᵀ)`` (zero-mean initial deviation).

    Args:
        A: (N, nx, nx).
        B: (N, nx, nu).
        Q: N+1 state weights (nx x nx).
        R: Input weight (nu x nu), positive definite.
        Sigma0: Initial state covariance.
        CWC: Per-step process noise covariance ``C W Cᵀ``.
    """
    N = A.shape[0]
    P = Q[N]
    noise = 0.0
    for t in range(N - 1, -1, -1):
        noise += float(np.trace(P @ CWC))
        BtP = B[t].T @ P
        P = Q[t] + A[t].T @ P @ A[t] - A[t].T @ BtP.T @ np.linalg.solve(R + BtP @ B[t], BtP @ A[t])
        P = 0.5 * (P + P.T)
    return float(np.trace(P @ Sigma0)) + noise


# ------------------------------------------------------------------------------------------ the model data
@dataclass
class CrossModel:
    """Everything the task SDPs need, built from a scenario (numpy only).

    Attributes:
        N: Horizon.
        n: Joints.
        r0: Rank of Σ_q0 (columns of S_0).
        nw: Rank of W (columns of W^{1/2}).
        r: ``r_0 + N n_w``.
        K: (N, n, 2n) pre-stabiliser gains (zeros when off).
        calA: 𝒜 (2n(N+1), 2n) of the (pre-stabilised) model.
        calB: ℬ (2n(N+1), nN).
        Azeta: 𝒜_ζ (2n(N+1), r).
        calK: blkdiag(K_0..K_{N−1}) padded to act on δ𝐱: (nN, 2n(N+1)).
        G: Per task, 𝒢_i = blkdiag(G_{i,0..N}) (d_i(N+1), 2n(N+1)).
        Z: Per task, per stage null-space bases Z_{i,τ} (n, p_{i,τ}), τ = 0..N−1.
        target_offset: Per task ``μ^d_{i,N} − g_i(q^d_N)`` (n_i,).
        c: Per task chance bound ``ε_i²/χ²_{d_i}(η_i)``.
    """

    N: int
    n: int
    r0: int
    nw: int
    r: int
    K: np.ndarray
    calA: np.ndarray
    calB: np.ndarray
    Azeta: np.ndarray
    calK: np.ndarray
    G: list[np.ndarray]
    Z: list[list[np.ndarray]]
    target_offset: list[np.ndarray]
    c: list[float]


def build_model(sc: Scenario, prestabilize: bool = True, K_pre: np.ndarray | None = None) -> CrossModel:
    """Linearise along the scenario reference and lift (S-2)-(S-5); task outputs (S-3), bases (S-7).

    Args:
        sc: The scenario (its X_ref/U_ref are the linearisation trajectory).
        prestabilize: Use the TV-LQR pre-stabiliser (Q = I, R = 1e-2 I).
        K_pre: Explicit pre-stabiliser gains (N, n, 2n) overriding the built-in TV-LQR (when prestabilize).
    """
    n, N = sc.robot.n, sc.N
    X, U = sc.X_ref, sc.U_ref
    if not np.allclose(X[0], sc.x0_mean, atol=1e-12):
        raise ValueError("the cross-check assumes μ_δ0 = 0: the reference must start at [μ_q0; 0]")
    A, B = linearize(sc.plant, X, U)
    if prestabilize:
        K = tvlqr_gains(A, B) if K_pre is None else np.asarray(K_pre, dtype=float)
    else:
        K = np.zeros((N, n, 2 * n))
    Abar = A + B @ K
    S0q = psd_factor(sc.stack.q_cov)
    S0 = np.vstack([S0q, np.zeros((n, S0q.shape[1]))])
    Wh = psd_factor(sc.stack.W)
    calA, calB, calC = lifted_matrices(Abar, B, sc.plant.C)
    Azeta = exogenous_factor(calA, calC, S0, Wh, N)
    calK = np.zeros((n * N, 2 * n * (N + 1)))
    for t in range(N):
        calK[t * n : (t + 1) * n, t * 2 * n : (t + 1) * 2 * n] = K[t]
    specs = [t.map for t in sc.stack.tasks]
    G: list[np.ndarray] = []
    Z: list[list[np.ndarray]] = []
    for i, spec in enumerate(specs):
        G.append(blkdiag([sc.robot.task_output_jacobian(X[t, :n], X[t, n:], spec) for t in range(N + 1)]))
        Zi = []
        for t in range(N):
            Jh = np.vstack([sc.robot.task_jacobian(X[t, :n], s) for s in specs[:i]]) if i else None
            Zi.append(nullspace_basis(Jh, sc.robot.minv(X[t, :n])))
        Z.append(Zi)
    xN = X[-1]
    gN = [g for g, _, _ in sc.robot.task_quantities(xN[:n], xN[n:], specs)]
    offsets = [mu - g for mu, g in zip(sc.terminal_targets(), gN, strict=True)]
    tasks = sc.stack.tasks
    dims = [2 * t.dim for t in tasks]
    eps = chance_radii([t.eta for t in tasks], dims, [t.eps for t in tasks])
    c = [lmax_bound(e, t.eta, d) for e, t, d in zip(eps, tasks, dims, strict=True)]
    r0, nw = S0.shape[1], Wh.shape[1]
    return CrossModel(N, n, r0, nw, r0 + N * nw, K, calA, calB, Azeta, calK, G, Z, offsets, c)


# ------------------------------------------------------------------------------------------------ solving
def _stage_rows(d: int, t: int) -> slice:
    return slice(t * d, (t + 1) * d)


def charged_torque(m: CrossModel, i: int, X: np.ndarray, T: np.ndarray) -> np.ndarray:
    """Torque charged to task ``i`` (docs/method.md 3.4), factor or mean (column) form.

    ``i = 0``: ``T_1 + 𝒦^pre X`` (the task's own torque plus the whole pre-stabiliser torque on the joint state
    ``X``); ``i ≥ 1``: ``T_i + 𝒦^pre ℬ T_i`` (own torque plus the pre-stabiliser's reaction to it).
    """
    if i == 0:
        return T + m.calK @ X
    return T + m.calK @ (m.calB @ T)


def cost_terms(
    m: CrossModel, i: int, X: np.ndarray, xm: np.ndarray, U: np.ndarray, Um: np.ndarray, Rx: np.ndarray, Ru: np.ndarray
) -> dict[str, float]:
    """Exact (S-9) terms from the joint-space factor ``X``/mean ``xm`` and the charged torque ``U``/``Um``.

    ``Σ_{τ=0}^{N} tr(R_x F_τ F_τᵀ) + m_τᵀ R_x m_τ`` with ``F = 𝒢_i X``, ``m = 𝒢_i xm``, plus
    ``Σ_{τ=0}^{N−1} tr(R_u U_τ U_τᵀ) + Um_τᵀ R_u Um_τ``.
    """
    N, n = m.N, m.n
    F = m.G[i] @ X
    mi = m.G[i] @ xm
    d = m.G[i].shape[0] // (N + 1)
    st = [float(np.trace(Rx @ F[_stage_rows(d, t)] @ F[_stage_rows(d, t)].T)) for t in range(N + 1)]
    smean = sum(float(mi[_stage_rows(d, t)] @ Rx @ mi[_stage_rows(d, t)]) for t in range(N + 1))
    inp = sum(float(np.trace(Ru @ U[_stage_rows(n, t)] @ U[_stage_rows(n, t)].T)) for t in range(N))
    imean = sum(float(Um[_stage_rows(n, t)] @ Ru @ Um[_stage_rows(n, t)]) for t in range(N))
    return {
        "state_cov": sum(st),
        "state_cov_tau0": st[0],
        "state_mean": smean,
        "input_cov": inp,
        "input_mean": imean,
        "total": sum(st) + smean + inp + imean,
    }


def _terminal_rows(G: np.ndarray, N: int, ni: int) -> np.ndarray:
    """Rows of 𝒢 selecting the terminal task *positions* ``S^pos G_{i,N}`` (E8)."""
    d = 2 * ni
    return G[N * d : N * d + ni]


def _terminal_cov(G: np.ndarray, X: np.ndarray, N: int, ni: int) -> np.ndarray:
    FN = _terminal_rows(G, N, ni) @ X
    return FN @ FN.T


def _stage_lmax(G: np.ndarray, X: np.ndarray, N: int, d: int) -> np.ndarray:
    F = G @ X
    return np.array([np.linalg.eigvalsh(F[t * d : (t + 1) * d] @ F[t * d : (t + 1) * d].T)[-1] for t in range(N + 1)])


def evaluate_torques(m: CrossModel, sc: Scenario, torques: list[tuple[np.ndarray, np.ndarray]]) -> list[dict[str, Any]]:
    """Evaluate given per-task torque contributions ``T_i = 𝒵_i 𝐋_i`` (nN x r), ``t_i = 𝒵_i 𝐯_i`` (nN,).

    Independent of any solver: for task ``i`` the joint state is ``X = 𝒜_ζ + ℬ Σ_{k≤i} T_k``,
    ``x̄ = ℬ Σ_{k≤i} t_k`` (μ_δ0 = 0), the cost is (S-9) with the torque charged by :func:`charged_torque`.

    Returns:
        Per task: ``objective``, ``terms``, ``cov_N`` (own terminal position covariance), ``cov_N_all``
        (every task ``j ≤ i``, after task ``i``), ``lmax_all`` (every ``j ≤ i``: λ_max of the task-state
        covariance per stage 0..N), ``mean_N_all`` (terminal position mean deviation per ``j ≤ i``),
        ``causality`` (largest ``|T|`` entry outside the causal pattern).
    """
    N, n, r = m.N, m.n, m.r
    tasks = sc.stack.tasks
    Tsum = np.zeros((n * N, r))
    tsum = np.zeros(n * N)
    allowed = causal_mask([n] * N, m.r0, m.nw, r)
    out = []
    for i, (T, t) in enumerate(torques):
        Tsum = Tsum + T
        tsum = tsum + t
        X = m.Azeta + m.calB @ Tsum
        xm = m.calB @ tsum
        U = charged_torque(m, i, X, T)
        Um = charged_torque(m, i, xm, t)
        terms = cost_terms(m, i, X, xm, U, Um, tasks[i].Rx, tasks[i].Ru)
        out.append(
            {
                "objective": terms["total"],
                "terms": terms,
                "cov_N": _terminal_cov(m.G[i], X, N, tasks[i].dim),
                "cov_N_all": {tasks[j].name: _terminal_cov(m.G[j], X, N, tasks[j].dim) for j in range(i + 1)},
                "lmax_all": {tasks[j].name: _stage_lmax(m.G[j], X, N, 2 * tasks[j].dim) for j in range(i + 1)},
                "mean_N_all": {tasks[j].name: _terminal_rows(m.G[j], N, tasks[j].dim) @ xm for j in range(i + 1)},
                "causality": float(np.abs(T * (1.0 - allowed)).max(initial=0.0)),
            }
        )
    return out


def _solve(prob: cp.Problem, solver: str, scs_eps: float, tol: float | None = None) -> tuple[str, list[dict]]:
    """Solve; returns the cvxpy status (or ``solver_error: ...``) and the attempts made.

    Clarabel: default settings first, then a stronger static regularisation (docs/method.md 11), then without
    chordal decomposition (docs/method.md 10 (6): it stalls or fails with NumericalError on the preserving
    task-2 SDPs; without it the same problems solve in ~20 iterations, slowly: the dense 95 x 95 cone).
    """
    attempts: list[dict] = []
    if solver == "CLARABEL":
        tols = {} if tol is None else {"tol_gap_abs": tol, "tol_gap_rel": tol, "tol_feas": tol}
        variants: tuple[dict[str, Any], ...] = (
            {},
            {"static_regularization_constant": 1e-7},
            {"chordal_decomposition_enable": False},
        )
    else:
        variants = ({},)
    status = "not_solved"
    for opts in variants:
        t0 = time.perf_counter()
        try:
            if solver == "CLARABEL":
                prob.solve(solver=cp.CLARABEL, max_iter=400, **tols, **opts)
            else:
                prob.solve(solver=cp.SCS, eps_abs=scs_eps, eps_rel=scs_eps, max_iters=500_000)
            status = str(prob.status)
        except cp.error.SolverError as exc:
            status = f"solver_error: {exc}"
        iters = prob.solver_stats.num_iters if prob.solver_stats is not None else None
        attempts.append({"options": opts, "status": status, "time": time.perf_counter() - t0, "iterations": iters})
        if status == "optimal":
            break
    return status, attempts


def _affine_rows(rows: np.ndarray, aff: tuple[np.ndarray, np.ndarray, Any], cols: int | None = None) -> Any:
    """``rows @ (X0 + M @ L)`` as ``(rows X0) + (rows M) @ L`` (optionally only the first ``cols`` columns)."""
    X0, M, L = aff
    if cols is None:
        return rows @ X0 + (rows @ M) @ L
    return rows @ X0[:, :cols] + (rows @ M) @ L[:, :cols]


def _inv_sqrt(S: np.ndarray) -> np.ndarray:
    """``S^{-1/2}`` of a symmetric positive definite matrix."""
    ev, V = np.linalg.eigh(0.5 * (S + S.T))
    return (V / np.sqrt(ev)) @ V.T


def _terminal_constraints(
    G: np.ndarray, Xf: tuple, xm: tuple, N: int, ni: int, bound: np.ndarray, offset: np.ndarray
) -> list[cp.Constraint]:
    """(S-10) mean and (S-11) ``S F_N (S F_N)ᵀ ⪯ Σ̂``.

    Written normalised, ``[[I, Σ̂^{-1/2} S F_N], [·ᵀ, I_r]] ⪰ 0`` (the same set as
    ``[[Σ̂, S F_N], [·ᵀ, I_r]] ⪰ 0``, better scaled when Σ̂ is small), and as the SOC
    ``‖S F_N‖_2 ≤ √Σ̂`` for a 1-D task.
    """
    GN = _terminal_rows(G, N, ni)
    cons: list[cp.Constraint] = [_affine_rows(GN, xm) == offset]
    if ni == 1:
        FN = _affine_rows(GN / float(np.sqrt(bound[0, 0])), Xf)
        cons.append(cp.norm(cp.reshape(FN, (FN.shape[1],), order="F"), 2) <= 1.0)
    else:
        FN = _affine_rows(_inv_sqrt(bound) @ GN, Xf)
        r = FN.shape[1]
        cons.append(cp.bmat([[np.eye(ni), FN], [FN.T, np.eye(r)]]) >> 0)
    return cons


def _chance_constraints(m: CrossModel, G: np.ndarray, Xf: tuple, d: int, c: float) -> list[cp.Constraint]:
    """(S-12) ``F_τ F_τᵀ ⪯ c I`` for every stage τ = 1..N−1.

    As ``[[I_d, F_τ[:, :r_τ]/√c], [·ᵀ, I_{r_τ}]] ⪰ 0`` (normalised form of ``[[c I_d, F_τ], [·ᵀ, I]] ⪰ 0``).
    """
    cons: list[cp.Constraint] = []
    for t in range(1, m.N):
        rt = m.r0 + t * m.nw
        Ft = _affine_rows(G[t * d : (t + 1) * d] / float(np.sqrt(c)), Xf, rt)
        cons.append(cp.bmat([[np.eye(d), Ft], [Ft.T, np.eye(rt)]]) >> 0)
    return cons


def solve_stack_cvxpy(
    scenario: Scenario,
    *,
    chance: str = "lmax",
    prestabilize: bool = True,
    preserve: bool = True,
    margin: float = 0.95,
    solver: str = "CLARABEL",
    horizon: int | None = None,
    chance_margin: float = 1.0,
    terminal_scale: float = 1.0,
    K_pre: np.ndarray | None = None,
    n_tasks: int | None = None,
    fixed: list[tuple[np.ndarray, np.ndarray] | None] | None = None,
    scs_eps: float = 1e-6,
    clarabel_tol: float | None = None,
) -> list[dict[str, Any]]:
    """Solve the task SDPs (S-9)-(S-12) in priority order, directly in cvxpy.

    Args:
        scenario: Scenario (robot, stack, reference).
        chance: ``"lmax"`` (S-12 on every stage 1..N−1, full task state) or ``"off"``.
        prestabilize: TV-LQR pre-stabilisation (its torque charged as docs/method.md 3.4 says).
        preserve: Re-impose every higher task's terminal (at Σ^d) and chance constraints (3.5).
        margin: Own-task terminal bound factor when preserving (own bound ``margin Σ^d``; 1 without preserve).
        solver: ``"CLARABEL"`` or ``"SCS"``.
        horizon: Rebuild the scenario with this horizon (its reference is recomputed) when it differs.
        chance_margin: Own-task chance bound factor when preserving (docs/method.md: 1, only the terminal bound
            has a margin; higher tasks are always preserved at ``c_j``).
        terminal_scale: Multiplies every Σ^d (huge values make the terminal constraints inactive; tests).
        K_pre: Explicit pre-stabiliser gains (N, n, 2n) instead of the built-in TV-LQR.
        n_tasks: Solve only the first ``n_tasks`` priority levels (default: all).
        fixed: Per task, ``None`` (solve it) or a torque contribution ``(𝒵_i 𝐋_i (nN x r), 𝒵_i 𝐯_i (nN,))``
            to use instead of solving (e.g. another implementation's higher-priority policy).
        scs_eps: SCS ``eps_abs = eps_rel``.
        clarabel_tol: Clarabel ``tol_gap_abs = tol_gap_rel = tol_feas`` (default: Clarabel's 1e-8).

    Returns:
        Per task (priority order) a dict: ``name``, ``status`` (cvxpy status, or ``"fixed"``), ``objective``
        (exact (S-9) value recomputed in numpy at the solution, τ = 0..N, including the constant τ = 0
        term), ``solver_value`` (cvxpy's optimal value), ``terms`` (the (S-9) parts), ``cov_N`` (predicted
        terminal task-position covariance), ``cov_N_all``/``lmax_all``/``mean_N_all`` (every task ``j ≤ i``
        after task i, see :func:`evaluate_torques`), ``T``/``t`` (torque contribution ``𝒵_i 𝐋_i``,
        ``𝒵_i 𝐯_i``), ``time`` (s, compile + solve), ``sizes``. The sequence stops at a failed task.

    Raises:
        ValueError: Unknown ``chance`` or ``solver`` (names the valid ones).
    """
    if chance not in CHANCE_FORMS:
        raise ValueError(f"unknown chance form {chance!r} (valid: {', '.join(CHANCE_FORMS)})")
    if solver not in SOLVERS:
        raise ValueError(f"unknown solver {solver!r} (valid: {', '.join(SOLVERS)})")
    sc = scenario
    opts = sc.stack.hcc
    supported = {"hierarchy": ("noise", "auto"), "chance_state": ("full",)}  # auto: hcc's own = noise
    unsupported = {k: opts[k] for k, ok in supported.items() if k in opts and opts[k] not in ok}
    if opts.get("terminal_chance", False):
        unsupported["terminal_chance"] = True
    if unsupported:
        raise ValueError(
            f"unsupported stack options for the cross-check: {unsupported} (supported: hierarchy "
            "noise/auto, chance_state full, terminal_chance false)"
        )
    if horizon is not None and horizon != sc.N:
        sc = build_scenario(sc.stack.with_overrides(horizon=horizon), robot=sc.robot)
    m = build_model(sc, prestabilize, K_pre)
    N, n, r = m.N, m.n, m.r
    tasks = sc.stack.tasks[: n_tasks if n_tasks is not None else len(sc.stack.tasks)]
    own_factor = margin if preserve else 1.0
    own_chance = chance_margin if preserve else 1.0
    Lbar = np.zeros((n * N, r))  # Σ_{k<i} 𝒵_k 𝐋_k
    vbar = np.zeros(n * N)  # Σ_{k<i} 𝒵_k 𝐯_k
    torques: list[tuple[np.ndarray, np.ndarray]] = []
    out: list[dict[str, Any]] = []
    for i, task in enumerate(tasks):
        t0 = time.perf_counter()
        rec: dict[str, Any] = {"name": task.name}
        if fixed is not None and i < len(fixed) and fixed[i] is not None:
            T, tv = (np.asarray(a, dtype=float) for a in fixed[i])
            rec.update(status="fixed", solver_value=float("nan"), sizes={})
        else:
            p = [Zt.shape[1] for Zt in m.Z[i]]
            calZ = blkdiag(m.Z[i])  # (nN, Σp)
            mask = causal_mask(p, m.r0, m.nw, r)
            Lfree = cp.Variable(mask.shape)
            L = cp.multiply(mask, Lfree)  # only causal entries are free; the rest are structural zeros
            v = cp.Variable(calZ.shape[1])
            BZ = m.calB @ calZ
            Xfix = m.Azeta + m.calB @ Lbar  # joint-space factor without task i
            xfix = m.calB @ vbar  # joint-space mean without task i (μ_δ0 = 0)
            Xf = (Xfix, BZ, L)  # (S-8): X = Xfix + ℬ 𝒵_i 𝐋_i
            xm = (xfix, BZ, v)
            if i == 0:  # U_1 = 𝒵_1 𝐋_1 + 𝒦 X
                U0, Uc = m.calK @ Xfix, calZ + m.calK @ BZ
                Um0 = m.calK @ xfix
            else:  # U_i = 𝒵_i 𝐋_i + 𝒦 ℬ 𝒵_i 𝐋_i
                U0, Uc = np.zeros((n * N, r)), calZ + m.calK @ BZ
                Um0 = np.zeros(n * N)
            Rx_root = np.kron(np.eye(N + 1), weight_root(task.Rx))
            Ru_root = np.kron(np.eye(N), weight_root(task.Ru))
            cost = (
                cp.sum_squares(Rx_root @ _affine_rows(m.G[i], Xf))
                + cp.sum_squares(Rx_root @ _affine_rows(m.G[i], xm))
                + cp.sum_squares(Ru_root @ (U0 + Uc @ L))
                + cp.sum_squares(Ru_root @ (Um0 + Uc @ v))
            )
            # objective scale: the task's cost at 𝐋_i = 0, 𝐯_i = 0
            base = cost_terms(m, i, Xfix, xfix, U0, Um0, task.Rx, task.Ru)["total"]
            s = 1.0 / max(base, 1.0)
            cons: list[cp.Constraint] = []
            cons += _terminal_constraints(
                m.G[i], Xf, xm, N, task.dim, own_factor * terminal_scale * task.sigma_d, m.target_offset[i]
            )
            if chance == "lmax":
                cons += _chance_constraints(m, m.G[i], Xf, 2 * task.dim, own_chance * m.c[i])
            if preserve:
                for j in range(i):
                    tj = tasks[j]
                    cons += _terminal_constraints(
                        m.G[j], Xf, xm, N, tj.dim, terminal_scale * tj.sigma_d, m.target_offset[j]
                    )
                    if chance == "lmax":
                        cons += _chance_constraints(m, m.G[j], Xf, 2 * tj.dim, m.c[j])
            prob = cp.Problem(cp.Minimize(s * cost), cons)
            status, attempts = _solve(prob, solver, scs_eps, clarabel_tol)
            sizes = {"variables": int(mask.sum()) + calZ.shape[1], "r": r, "p": p}
            rec.update(status=status, attempts=attempts, sizes=sizes)
            if Lfree.value is None or status not in ("optimal", "optimal_inaccurate"):
                rec.update(objective=float("nan"), time=time.perf_counter() - t0)
                out.append(rec)
                break
            T = calZ @ (mask * Lfree.value)
            tv = calZ @ v.value
            rec["solver_value"] = float(prob.value) / s
        torques.append((T, tv))
        ev = evaluate_torques(m, sc, torques)[-1]
        rec.update(ev, T=T, t=tv, time=time.perf_counter() - t0)
        out.append(rec)
        Lbar = Lbar + T
        vbar = vbar + tv
    return out
