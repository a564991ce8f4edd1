"""Finite-horizon discrete Riccati recursion and the TV-LQR pre-stabiliser (docs/method.md section 2).

For ``δx_{τ+1} = A_τ δx_τ + B_τ δu_τ + C w_τ`` and the cost
``E[Σ_{τ=0}^{N−1} (δx_τᵀ Q_τ δx_τ + δu_τᵀ R_τ δu_τ) + δx_Nᵀ Q_N δx_N]`` the optimal policy is
``δu_τ = K_τ δx_τ`` with (backwards from ``P_N = Q_N``)::

    K_τ = −(R_τ + B_τᵀ P_{τ+1} B_τ)^{-1} B_τᵀ P_{τ+1} A_τ
    P_τ = Q_τ + A_τᵀ P_{τ+1} (A_τ + B_τ K_τ)

and the optimal expected cost is ``μ_0ᵀ P_0 μ_0 + tr(P_0 Σ_0) + Σ_{τ=0}^{N−1} tr(P_{τ+1} C W Cᵀ)``.

The pre-stabiliser ``K^pre`` is the TV-LQR gain with ``Q = I``, ``R = 10⁻² I`` (``P_N = I``); it only
re-parameterises the causal linear policy class (docs/method.md section 2) and conditions the lifted model.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np


def _stagewise(M: np.ndarray | Sequence[np.ndarray], count: int, name: str) -> list[np.ndarray]:
    """A constant matrix or a sequence of ``count`` matrices as a list of ``count`` matrices."""
    if isinstance(M, np.ndarray) and M.ndim == 2:
        return [M] * count
    out = [np.asarray(m, dtype=float) for m in M]
    if len(out) != count:
        raise ValueError(f"{name}: expected {count} stage matrices, got {len(out)}")
    return out


def riccati(
    A: np.ndarray,
    B: np.ndarray,
    Q: np.ndarray | Sequence[np.ndarray],
    R: np.ndarray | Sequence[np.ndarray],
    QN: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Finite-horizon discrete Riccati recursion (time-varying).

    Args:
        A: (N, nx, nx) state matrices ``A_τ``.
        B: (N, nx, nu) input matrices ``B_τ``.
        Q: State weight ``Q_τ`` (nx, nx), constant or a sequence of N stage weights (τ = 0..N−1).
        R: Input weight ``R_τ`` (nu, nu), constant or a sequence of N.
        QN: Terminal weight ``Q_N`` (nx, nx).

    Returns:
        ``P`` (N+1, nx, nx) cost-to-go matrices and ``K`` (N, nu, nx) gains, ``δu_τ = K_τ δx_τ``.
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


def lqr_expected_cost(P: np.ndarray, Sigma0: np.ndarray, CWC: np.ndarray, mu0: np.ndarray | None = None) -> float:
    """Optimal expected LQR cost ``μ_0ᵀP_0μ_0 + tr(P_0 Σ_0) + Σ_{τ=0}^{N−1} tr(P_{τ+1} C W Cᵀ)``.

    Args:
        P: (N+1, nx, nx) from :func:`riccati`.
        Sigma0: Initial covariance (nx, nx).
        CWC: Per-step noise covariance ``C W Cᵀ`` (nx, nx).
        mu0: Initial mean (default zero).
    """
    val = float(np.trace(P[0] @ Sigma0)) + float(sum(np.trace(P[t] @ CWC) for t in range(1, P.shape[0])))
    if mu0 is not None:
        val += float(mu0 @ P[0] @ mu0)
    return val


def tvlqr_gain(A: np.ndarray, B: np.ndarray, q: float = 1.0, r: float = 1e-2) -> np.ndarray:
    """TV-LQR pre-stabilising gain ``K^pre_τ`` (N, nu, nx) for ``Q = qI``, ``R = rI``, ``Q_N = qI``."""
    N, nx, nu = B.shape
    _, K = riccati(A, B, q * np.eye(nx), r * np.eye(nu), q * np.eye(nx))
    return K
