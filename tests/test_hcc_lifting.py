"""Identities of the lifted linear model (docs/method.md sections 1-3): S-2, S-4, S-5, S-7 and causality."""

from __future__ import annotations

import numpy as np
import pytest

from hccbench.hcc import build
from hccbench.hcc.history import lifting
from hccbench.hcc.history.data import SDPData, make_data
from hccbench.hcc.history.loop import ClosedLoop
from hccbench.hcc.riccati import riccati, tvlqr_gain
from hccbench.scenario import build_scenario
from hccbench.sim import linearize, psd_factor
from hccbench.taskfile import resolve_task


def random_system(seed: int, N: int = 7, nx: int = 4, nu: int = 2, r0: int = 2, nw: int = 2):
    rng = np.random.default_rng(seed)
    A = rng.normal(size=(N, nx, nx)) / np.sqrt(nx) + 0.3 * np.eye(nx)
    B = rng.normal(size=(N, nx, nu))
    C = rng.normal(size=(nx, nw + 1))
    Wh = rng.normal(size=(nw + 1, nw))
    S0 = rng.normal(size=(nx, r0))
    K = 0.2 * rng.normal(size=(N, nu, nx))
    return A, B, C, Wh, S0, K, rng


def random_causal(rng: np.random.Generator, N: int, nu: int, r0: int, nw: int) -> np.ndarray:
    """A random causal stacked feedback (nu N x r): row block τ uses columns < r_τ only."""
    r_t = lifting.stage_columns(N, r0, nw)
    L = np.zeros((nu * N, r_t[-1]))
    for t in range(N):
        L[t * nu : (t + 1) * nu, : r_t[t]] = rng.normal(size=(nu, r_t[t]))
    return L


@pytest.fixture(scope="module")
def dipc():
    sc = build_scenario(resolve_task("dipc_paper").with_overrides(horizon=12))
    return sc, lifting.build_model(build.problem(sc))


def test_causal_column_bookkeeping() -> None:
    N, r0, nw = 5, 3, 2
    r_t = lifting.stage_columns(N, r0, nw)
    cs = lifting.column_stages(N, r0, nw)
    assert r_t.tolist() == [3, 5, 7, 9, 11, 13]
    # column c is usable at stage τ iff c < r_τ iff column_stages[c] <= τ
    for t in range(N + 1):
        assert np.array_equal(np.flatnonzero(cs <= t), np.arange(r_t[t]))


def test_lifted_matrices_equal_explicit_transition_products() -> None:
    A, B, C, Wh, S0, K, _ = random_system(0)
    N, nx, nu = B.shape
    lm = lifting.lift(A, B, C @ Wh, S0, K)
    Abar = A + B @ K

    def phi(t: int, s: int) -> np.ndarray:
        out = np.eye(nx)
        for k in range(s, t):
            out = Abar[k] @ out
        return out

    for t in range(N + 1):
        assert np.allclose(lm.calA[t * nx : (t + 1) * nx], phi(t, 0), atol=1e-12)
        for s in range(N):
            blk = lm.calB[t * nx : (t + 1) * nx, s * nu : (s + 1) * nu]
            expect = phi(t, s + 1) @ B[s] if t >= s + 1 else np.zeros((nx, nu))
            assert np.allclose(blk, expect, atol=1e-12)  # strictly block lower triangular


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_lifted_closed_loop_equals_step_by_step_simulation(seed: int) -> None:
    # S-2 simulated directly with u = K δx + ff + L ζ versus δ𝐱 = 𝒜_ζ ζ + 𝒜 μ0 + ℬ(ff + 𝐋 ζ)
    A, B, C, Wh, S0, K, rng = random_system(seed)
    N, nx, nu = B.shape
    r0, nw = S0.shape[1], Wh.shape[1]
    r_t = lifting.stage_columns(N, r0, nw)
    lm = lifting.lift(A, B, C @ Wh, S0, K)
    L = random_causal(rng, N, nu, r0, nw)
    ff = rng.normal(size=nu * N)
    mu0 = rng.normal(size=nx)
    loop = ClosedLoop(lm, ff, L, mu0)
    X, xb, U, ub = loop.state_factor(), loop.state_mean(), loop.torque_factor(), loop.torque_mean()
    for _ in range(3):
        zeta = rng.normal(size=r_t[-1])
        x = mu0 + S0 @ zeta[:r0]
        for t in range(N):
            u = K[t] @ x + ff[t * nu : (t + 1) * nu] + L[t * nu : (t + 1) * nu, : r_t[t]] @ zeta[: r_t[t]]
            assert np.allclose(x, X[t * nx : (t + 1) * nx] @ zeta + xb[t * nx : (t + 1) * nx], atol=1e-10)
            assert np.allclose(u, U[t * nu : (t + 1) * nu] @ zeta + ub[t * nu : (t + 1) * nu], atol=1e-10)
            w = Wh @ zeta[r_t[t] : r_t[t + 1]]
            x = A[t] @ x + B[t] @ u + C @ w
        assert np.allclose(x, X[N * nx :] @ zeta + xb[N * nx :], atol=1e-10)
    # causality of the closed loop: δx_t uses only the first r_t columns of ζ
    for t in range(N + 1):
        assert np.all(X[t * nx : (t + 1) * nx, r_t[t] :] == 0.0)


def test_per_stage_noise_factor_lifts_to_its_lyapunov_recursion() -> None:
    # a stage-dependent factor C_τ (e.g. actuator noise entering through B_τ): 𝒜_ζ𝒜_ζᵀ stage blocks follow
    # Σ_{t+1} = Ā Σ_t Āᵀ + C_t C_tᵀ, and a per-stage factor equal at every stage lifts exactly like the constant one
    A, B, C, Wh, S0, K, rng = random_system(6)
    N, nx, _ = B.shape
    Cw = np.stack([C @ Wh * (1.0 + 0.5 * t) + 0.1 * rng.normal(size=(nx, Wh.shape[1])) for t in range(N)])
    lm = lifting.lift(A, B, Cw, S0, K)
    Abar = A + B @ K
    Sig = S0 @ S0.T
    for t in range(N + 1):
        F = lm.calAz[t * nx : (t + 1) * nx]
        assert np.allclose(F @ F.T, Sig, rtol=1e-10, atol=1e-10)
        if t < N:
            Sig = Abar[t] @ Sig @ Abar[t].T + Cw[t] @ Cw[t].T
    same = lifting.lift(A, B, np.broadcast_to(C @ Wh, (N, *(C @ Wh).shape)).copy(), S0, K)
    np.testing.assert_array_equal(same.calAz, lifting.lift(A, B, C @ Wh, S0, K).calAz)


def test_noise_factor_matches_lyapunov_recursion() -> None:
    # 𝒜_ζ𝒜_ζᵀ stage blocks = Σ_{t+1} = Ā Σ_t Āᵀ + C W Cᵀ, Σ_0 = S0 S0ᵀ (independent recursion)
    A, B, C, Wh, S0, K, _ = random_system(4)
    N, nx, _ = B.shape
    lm = lifting.lift(A, B, C @ Wh, S0, K)
    Abar = A + B @ K
    W = Wh @ Wh.T
    Sig = S0 @ S0.T
    for t in range(N + 1):
        F = lm.calAz[t * nx : (t + 1) * nx]
        assert np.allclose(F @ F.T, Sig, rtol=1e-10, atol=1e-10)
        if t < N:
            Sig = Abar[t] @ Sig @ Abar[t].T + C @ W @ C.T
    # cross-covariances too: Cov(δx_t, δx_s) = Φ(t, s) Σ_s for t >= s
    F3, F1 = lm.calAz[3 * nx : 4 * nx], lm.calAz[1 * nx : 2 * nx]
    S1 = lm.calAz[nx : 2 * nx] @ lm.calAz[nx : 2 * nx].T
    assert np.allclose(F3 @ F1.T, Abar[2] @ Abar[1] @ S1, atol=1e-10)


def test_thin_factors_have_no_zero_columns() -> None:
    q_cov = np.diag([0.1, 0.0, 0.2])
    S0 = lifting.initial_factor(q_cov)
    assert S0.shape == (6, 2) and np.all(np.linalg.norm(S0, axis=0) > 0)
    assert np.allclose(S0 @ S0.T, np.block([[q_cov, np.zeros((3, 3))], [np.zeros((3, 3)), np.zeros((3, 3))]]))
    W = np.array([[2.0, 1.0, 0.0], [1.0, 0.5, 0.0], [0.0, 0.0, 0.0]])  # rank 1
    Wh = psd_factor(W)
    assert Wh.shape == (3, 1) and np.allclose(Wh @ Wh.T, W)


def test_dipc_model_matches_plant_jacobians_and_task_outputs(dipc) -> None:
    sc, m = dipc
    A, B = linearize(sc.plant, sc.X_ref, sc.U_ref)
    assert np.array_equal(m.model.A, A) and np.array_equal(m.model.B, B)
    assert m.r0 == 3 and m.nw == 3 and m.r == 3 + 3 * m.N
    assert np.allclose(m.model.mu0, 0.0)  # the reference starts at μ_q0
    # G (S-3) against finite differences of the task state h(x) = [g(q); J(q) q̇]
    t = 5
    tm = m.levels[0]
    spec = sc.stack.tasks[0].map
    x = sc.X_ref[t]
    n = sc.robot.n

    def h(xx):
        g, J, _ = sc.robot.task_quantities(xx[:n], xx[n:], [spec])[0]
        return np.concatenate([g, J @ xx[n:]])

    fd = np.column_stack([(h(x + 1e-6 * e) - h(x - 1e-6 * e)) / 2e-6 for e in np.eye(2 * n)])
    assert np.allclose(tm.G[t], fd, atol=1e-6)
    assert np.allclose(tm.h_ref[t], h(x), atol=1e-12)


def test_pathwise_nullspace_property(dipc) -> None:
    # J_k(q^d_τ) M(q^d_τ)^{-1} Z_{i,τ} = 0 for every k < i and τ, with orthonormal Z (S-7)
    sc, m = dipc
    n = sc.robot.n
    J = [lv.G[:, : lv.n_pos, :n] for lv in m.levels]  # J_i(q^d_τ): the position block of G (S-3)
    for i, tm in enumerate(m.levels):
        for t in range(m.N):
            Z = tm.Z[t]
            assert np.allclose(Z.T @ Z, np.eye(Z.shape[1]), atol=1e-12)
            Minv = np.linalg.inv(sc.robot.mass_matrix(sc.X_ref[t, :n]))
            for k in range(i):
                assert np.abs(J[k][t] @ Minv @ Z).max() < 1e-10
            # p_i = n − rank J_{<i}
            rank = np.linalg.matrix_rank(np.vstack([J[k][t] for k in range(i)])) if i else 0
            assert Z.shape[1] == n - rank
    assert [tm.Z[0].shape[1] for tm in m.levels] == [3, 1]


def test_only_causal_entries_are_variables(dipc) -> None:
    # free entries of 𝐋_i: Σ_τ p_τ r_τ (docs/method.md §10: 4185 / 1395 at N = 30), pack/unpack round trip
    sc, m = dipc
    for i, tm in enumerate(m.levels):
        loop = ClosedLoop(m.lifted, np.zeros(m.n * m.N), np.zeros((m.n * m.N, m.r)), m.model.mu0)
        data: SDPData = make_data("t", m, loop, tm.Z, [], np.eye(m.n), "total" if i == 0 else "own+reaction")
        p = tm.p
        expected = int(sum(p[t] * m.r_t[t] for t in range(m.N)))
        assert int(data.l_offsets[-1]) == expected
        rng = np.random.default_rng(i)
        lvec = rng.normal(size=expected)
        L = data.unpack(lvec)
        assert np.array_equal(data.pack(L), lvec)
        # every entry above the causal boundary is structurally zero
        for t in range(m.N):
            rows = slice(data.pofs[t], data.pofs[t + 1])
            assert np.all(L[rows, m.r_t[t] :] == 0.0)
            assert np.count_nonzero(L[rows, : m.r_t[t]]) == p[t] * m.r_t[t]
    N, p1, p2, r0, nw = 30, 3, 1, 3, 3
    assert p1 * sum(r0 + t * nw for t in range(N)) == 4185
    assert p2 * sum(r0 + t * nw for t in range(N)) == 1395


def test_prestabilised_lift_is_a_reparameterisation(dipc) -> None:
    # δu = K^pre δx + ũ: lifting on A + B K^pre with ũ = (I − 𝒦ℬ̄)... gives the same closed loop as lifting
    # on A with the torque u = 𝒦 X + 𝐋 written as disturbance feedback (Youla equivalence)
    sc, m = dipc
    rng = np.random.default_rng(7)
    L = random_causal(rng, m.N, m.n, m.r0, m.nw)
    pre = ClosedLoop(m.lifted, np.zeros(m.n * m.N), L, m.model.mu0)
    U = pre.torque_factor()  # total torque, causal in ζ
    open_loop = ClosedLoop(m.lift_with(None), np.zeros(m.n * m.N), U, m.model.mu0)
    assert np.allclose(open_loop.state_factor(), pre.state_factor(), rtol=1e-9, atol=1e-9)
    # the pre-stabiliser is the TV-LQR gain of Q = I, R = 1e-2 I and it shrinks the open-loop spread
    assert np.allclose(m.K_pre, tvlqr_gain(m.model.A, m.model.B, 1.0, 1e-2))
    X_ol = m.lift_with(None).calAz[-6:]
    X_cl = m.lifted.calAz[-6:]
    assert np.trace(X_cl @ X_cl.T) < np.trace(X_ol @ X_ol.T)


def test_riccati_matches_brute_force_quadratic_program() -> None:
    # deterministic finite-horizon LQR: cost-to-go x0ᵀ P_0 x0 equals the minimum of the stacked QP
    A, B, _, _, _, _, rng = random_system(5, N=4)
    N, nx, nu = B.shape
    Q = np.diag(rng.uniform(0.5, 2.0, nx))
    R = np.diag(rng.uniform(0.5, 2.0, nu))
    P, _ = riccati(A, B, Q, R, 3 * Q)
    lm = lifting.lift(A, B, np.zeros((nx, 1)), np.zeros((nx, 1)), None)
    x0 = rng.normal(size=nx)
    Qb = np.kron(np.eye(N + 1), Q)
    Qb[-nx:, -nx:] = 3 * Q
    H = lm.calB.T @ Qb @ lm.calB + np.kron(np.eye(N), R)
    g = lm.calB.T @ Qb @ lm.calA @ x0
    u = -np.linalg.solve(H, g)
    xs = lm.calA @ x0 + lm.calB @ u
    assert xs @ Qb @ xs + u @ np.kron(np.eye(N), R) @ u == pytest.approx(x0 @ P[0] @ x0, rel=1e-10)
