"""Finite-horizon LQR: the one Riccati recursion of HCC, its forward covariance and exact propagation.

For ``x_{τ+1} = A_τ x_τ + B_τ u_τ + w_τ`` (``Cov w_τ = D_τ``) and the expected cost
``E[Σ_{τ<N} (x_τᵀ Q_τ x_τ + 2 x_τᵀ N_τ u_τ + u_τᵀ R_τ u_τ) + x_Nᵀ Q_N x_N]`` the optimal policy is ``u_τ = K_τ x_τ``
with, backwards from ``P_N = Q_N``::

    M_τ = B_τᵀ P_{τ+1} A_τ + N_τᵀ,   K_τ = −(R_τ + B_τᵀ P_{τ+1} B_τ)^{-1} M_τ,
    P_τ = Q_τ + A_τᵀ P_{τ+1} A_τ + M_τᵀ K_τ                                                          (R-1)

and the optimal value is ``μ_0ᵀ P_0 μ_0 + tr(P_0 Σ_0) + Σ_{τ<N} tr(P_{τ+1} D_τ)``; the closed loop's covariance is
``Σ_{τ+1} = (A_τ + B_τ K_τ) Σ_τ (·)ᵀ + D_τ`` (forward Lyapunov recursion, :func:`propagate`).

Every user of a Riccati recursion calls this module: the TV-LQR pre-stabiliser of the history formulation
(docs/method.md section 2, :func:`tvlqr_gain`), the per-stage formulation's variable scalings and unconstrained
optimum, the Riccati dual method's evaluations (:func:`lqr_sweep`, its hot loop) and the iteration's tracking gain.

Noise covariances ``D`` are either one (n, n) matrix (the same at every stage) or (N, n, n), one per stage
(e.g. actuator noise entering through ``B_τ``); the constant case keeps its own arithmetic, so results do not
depend on whether a constant covariance is written once or repeated.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from scipy.linalg import lapack

_POSV = lapack.get_lapack_funcs("posv", dtype=np.float64)


def stage(D: np.ndarray, t: int) -> np.ndarray:
    """The stage-``t`` matrix of a constant (n, n) or per-stage (N, n, n) noise covariance or factor."""
    return D if D.ndim == 2 else D[t]


def _spd_solve(H: np.ndarray, M: np.ndarray) -> np.ndarray:
    """``H^{-1} M`` for a symmetric positive definite ``H`` (Cholesky; least squares if it is not PD)."""
    _, x, info = _POSV(H, M)
    if info != 0:
        return np.linalg.lstsq(H, M, rcond=None)[0]
    return x


def _stagewise(M: np.ndarray | Sequence[np.ndarray], count: int, name: str) -> list[np.ndarray]:
    """A constant matrix or a sequence of ``count`` matrices as a list of ``count`` matrices."""
    if isinstance(M, np.ndarray) and M.ndim == 2:
        return [M] * count
    out = [np.asarray(m, dtype=float) for m in M]
    if len(out) != count:
        raise ValueError(f"{name}: expected {count} stage matrices, got {len(out)}")
    return out


def backward(
    A: np.ndarray,
    B: Sequence[np.ndarray],
    Q: np.ndarray | Sequence[np.ndarray],
    R: Sequence[np.ndarray],
    AB: Sequence[np.ndarray] | None = None,
    Nx: Sequence[np.ndarray | None] | None = None,
) -> tuple[np.ndarray, list[np.ndarray], np.ndarray]:
    """The backward recursion (R-1): cost-to-go ``P_τ``, gains ``K_τ`` and closed-loop matrices ``A_τ + B_τ K_τ``.

    Args:
        A: (N, na, na) state matrices.
        B: N input matrices (na, p_τ); ``p_τ = 0`` is allowed (no input at that stage).
        Q: N+1 PSD state weights (na, na) (τ = 0..N).
        R: N input weights (p_τ, p_τ), positive definite.
        AB: Optional precomputed ``[A_τ, B_τ]`` (na x (na + p_τ)) per stage (one product gives ``AᵀPA``,
            ``BᵀPA`` and ``BᵀPB``).
        Nx: Optional cross weights (na x p_τ, or None) of the stage cost ``xᵀQx + 2xᵀN u + uᵀRu``.

    Returns:
        ``(P (N+1, na, na), K (N gains p_τ x na), A_cl (N, na, na))``; every ``P_τ`` symmetrised (keeps the
        dual function of :mod:`hccbench.hcc.perstage.dual` smooth to round-off).
    """
    N, na = A.shape[0], A.shape[1]
    Ps = np.empty((N + 1, na, na))
    P = Q[N]
    Ps[N] = P
    K: list[np.ndarray] = [np.zeros((0, na))] * N
    Acl = np.empty_like(A)
    if AB is None:
        AB = [np.hstack([A[t], B[t]]) for t in range(N)]
    for t in range(N - 1, -1, -1):
        Bt, ABt = B[t], AB[t]
        W = ABt.T @ (P @ ABt)  # [[AᵀPA, AᵀPB], [BᵀPA, BᵀPB]]
        if Bt.shape[1]:
            M = W[na:, :na]  # Bᵀ P A
            if Nx is not None and Nx[t] is not None:
                M = M + Nx[t].T
            Kt = -_spd_solve(R[t] + W[na:, na:], M)
            K[t] = Kt
            P = Q[t] + W[:na, :na] + M.T @ Kt
            Acl[t] = A[t] + Bt @ Kt
        else:
            P = Q[t] + W
            Acl[t] = A[t]
        P = 0.5 * (P + P.T)
        Ps[t] = P
    return Ps, K, Acl


def lqr_sweep(
    A: np.ndarray,
    B: Sequence[np.ndarray],
    Q: np.ndarray,
    R: Sequence[np.ndarray],
    Sigma0: np.ndarray,
    D: np.ndarray,
    AB: Sequence[np.ndarray] | None = None,
    Nx: Sequence[np.ndarray | None] | None = None,
) -> tuple[float, list[np.ndarray], np.ndarray]:
    """Finite-horizon LQG with time-varying data: value, optimal gains and closed-loop covariances.

    Backward (R-1) (:func:`backward`), value ``tr(P_0 Σ_0) + Σ_{τ<N} tr(P_{τ+1} D_τ)``, forward
    ``Σ_{τ+1} = A_cl Σ_τ A_clᵀ + D_τ``.

    Args:
        A: (N, na, na) state matrices.
        B: N input matrices (na, p_τ).
        Q: (N+1, na, na) PSD state weights.
        R: N input weights (p_τ, p_τ), positive definite.
        Sigma0: (na, na) initial covariance.
        D: Noise covariance, (na, na) or per stage (N, na, na).
        AB: See :func:`backward`.
        Nx: See :func:`backward`.

    Returns:
        ``(value, K, Σ)`` with ``K`` a list of N gains (p_τ, na) and ``Σ`` (N+1, na, na).
    """
    N = A.shape[0]
    Ps, K, Acl = backward(A, B, Q, R, AB, Nx)
    if D.ndim == 2:
        value = float(np.vdot(Ps[0], Sigma0)) + float(np.einsum("tij,ij->", Ps[1:], D))
    else:
        value = float(np.vdot(Ps[0], Sigma0)) + float(np.einsum("tij,tij->", Ps[1:], D))
    S = np.empty((N + 1, *Sigma0.shape))
    S[0] = Sigma0
    St = Sigma0
    AclT = np.swapaxes(Acl, 1, 2)
    for t in range(N):
        St = Acl[t] @ St @ AclT[t] + stage(D, t)
        S[t + 1] = St
    S = 0.5 * (S + np.swapaxes(S, 1, 2))
    return value, K, S


def riccati(
    A: np.ndarray,
    B: np.ndarray,
    Q: np.ndarray | Sequence[np.ndarray],
    R: np.ndarray | Sequence[np.ndarray],
    QN: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Finite-horizon discrete Riccati recursion (R-1) without cross terms, for a common input dimension.

    ``K_τ = −(R_τ + B_τᵀ P_{τ+1} B_τ)^{-1} B_τᵀ P_{τ+1} A_τ``, ``P_τ = Q_τ + A_τᵀ P_{τ+1} (A_τ + B_τ K_τ)``.

    Args:
        A: (N, nx, nx) state matrices ``A_τ``.
        B: (N, nx, nu) input matrices ``B_τ``.
        Q: State weight ``Q_τ`` (nx, nx), constant or a sequence of N stage weights (τ = 0..N−1).
        R: Input weight ``R_τ`` (nu, nu), constant or a sequence of N.
        QN: Terminal weight ``Q_N`` (nx, nx).

    Returns:
        ``P`` (N+1, nx, nx) cost-to-go matrices and ``K`` (N, nu, nx) gains, ``u_τ = K_τ x_τ``.
    """
    N, nx, nu = B.shape
    Qs = _stagewise(Q, N, "Q")
    Rs = _stagewise(R, N, "R")
    P = np.empty((N + 1, nx, nx))
    K = np.empty((N, nu, nx))
    P[N] = 0.5 * (QN + QN.T)
    for t in range(N - 1, -1, -1):
        Pn = P[t + 1]
        BtP = B[t].T @ Pn
        H = Rs[t] + BtP @ B[t]
        K[t] = -np.linalg.solve(0.5 * (H + H.T), BtP @ A[t])
        Pt = Qs[t] + A[t].T @ Pn @ (A[t] + B[t] @ K[t])
        P[t] = 0.5 * (Pt + Pt.T)
    return P, K


def lqr_value(
    A: np.ndarray,
    B: Sequence[np.ndarray],
    Q: np.ndarray,
    R: Sequence[np.ndarray],
    Sigma0: np.ndarray,
    D: np.ndarray,
) -> tuple[float, list[np.ndarray]]:
    """(R-1) in Joseph form with least-squares gains: the exact unconstrained optimum of a covariance problem.

    ``P_τ = Q_τ + A_clᵀ P_{τ+1} A_cl + K_τᵀ R_τ K_τ`` with ``K_τ = −(R_τ + BᵀPB)^+ BᵀPA`` (inputs may vary in
    dimension and vanish); value ``tr(P_0 Σ_0) + Σ_τ tr(P_{τ+1} D_τ)``. The same recursion as :func:`backward`
    with a different round-off (they agree to 1e-12, tested); this form sets the per-stage SDP's variable
    scalings (:func:`hccbench.hcc.perstage.assembly.lqr_covariance`), whose last digits the SDP back-ends are
    sensitive to.

    Returns:
        ``(value, K)`` with ``K`` a list of N gains (p_τ, nx).
    """
    N = A.shape[0]
    P = Q[N].copy()
    cost = 0.0
    K: list[np.ndarray] = [np.zeros((0, A.shape[1]))] * N
    for t in range(N - 1, -1, -1):
        cost += float(np.trace(P @ stage(D, t)))
        Bt = B[t]
        H = R[t] + Bt.T @ P @ Bt
        K[t] = -np.linalg.lstsq(H, Bt.T @ P @ A[t], rcond=None)[0] if Bt.shape[1] else np.zeros((0, A.shape[1]))
        Acl = A[t] + Bt @ K[t]
        P = Q[t] + Acl.T @ P @ Acl + K[t].T @ R[t] @ K[t]
        P = 0.5 * (P + P.T)
    cost += float(np.trace(P @ Sigma0))
    return cost, K


def tvlqr_gain(A: np.ndarray, B: np.ndarray, q: float = 1.0, r: float = 1e-2) -> np.ndarray:
    """TV-LQR gain ``K_τ`` (N, nu, nx) for ``Q = qI``, ``R = rI``, ``Q_N = qI`` (pre-stabiliser: q = 1, r = 1e-2)."""
    N, nx, nu = B.shape
    _, K = riccati(A, B, q * np.eye(nx), r * np.eye(nu), q * np.eye(nx))
    return K


def lqr_expected_cost(P: np.ndarray, Sigma0: np.ndarray, D: np.ndarray, mu0: np.ndarray | None = None) -> float:
    """Optimal expected LQR cost ``μ_0ᵀP_0μ_0 + tr(P_0 Σ_0) + Σ_{τ=0}^{N−1} tr(P_{τ+1} D_τ)``.

    Args:
        P: (N+1, nx, nx) from :func:`riccati`.
        Sigma0: Initial covariance (nx, nx).
        D: Noise covariance ``C W Cᵀ``, (nx, nx) or per stage (N, nx, nx).
        mu0: Initial mean (default zero).
    """
    val = float(np.trace(P[0] @ Sigma0)) + float(sum(np.trace(P[t] @ stage(D, t - 1)) for t in range(1, P.shape[0])))
    if mu0 is not None:
        val += float(mu0 @ P[0] @ mu0)
    return val


def propagate(
    F: np.ndarray, f: np.ndarray, mu0: np.ndarray, Sigma0: np.ndarray, D: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Exact mean and covariance of the linear closed loop ``ξ_{τ+1} = F_τ ξ_τ + f_τ + w_τ``, ``Cov w_τ = D_τ``.

    ``m_{τ+1} = F m + f``, ``Σ_{τ+1} = F Σ Fᵀ + D_τ``.

    Returns:
        ``(m (N+1, na), Σ (N+1, na, na))``.
    """
    N, na = F.shape[0], F.shape[1]
    m = np.zeros((N + 1, na))
    S = np.zeros((N + 1, na, na))
    m[0], S[0] = mu0, Sigma0
    for t in range(N):
        m[t + 1] = F[t] @ m[t] + f[t]
        St = F[t] @ S[t] @ F[t].T + stage(D, t)
        S[t + 1] = 0.5 * (St + St.T)
    return m, S
