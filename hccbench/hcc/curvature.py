"""Second-order (curvature) propagation of a joint-space Gaussian through a task map (issue 9, docs/promise.md).

HCC constrains the *linearised* task covariance ``J Σ_q Jᵀ`` (S-11). For a curved task map ``g`` and a joint
spread ``q ~ N(μ, Σ_q)`` the task position ``ϑ = g(q)`` has, to second order
(``g(μ + δ) ≈ g(μ) + J δ + ½ [δᵀ H_a δ]_a``, ``H_a = ∂²g_a/∂q²``)::

    E ϑ_a      ≈ g_a(μ) + ½ tr(H_a Σ_q)                                                              (C-1)
    Cov(ϑ)_ab  ≈ (J Σ_q Jᵀ)_ab + ½ tr(H_a Σ_q H_b Σ_q)                                              (C-2)

(Gaussian moments: ``E δ = 0``, third moments vanish, so the cross term ``E[J δ · δᵀ H δ]`` is zero, and
``Cov(δᵀ H_a δ, δᵀ H_b δ) = 2 tr(H_a Σ H_b Σ)``). The second term of (C-2) is positive semidefinite (it is the
Gram matrix ``½ ⟨Σ^{1/2} H_a Σ^{1/2}, Σ^{1/2} H_b Σ^{1/2}⟩_F``), so curvature can only *add* task covariance on top
of the linear prediction for a Gaussian joint distribution: this is the "curvature floor" of docs/method.md §5.

The Hessians are central finite differences of the (analytic, Pinocchio) task Jacobians,
``H_a[:, k] ≈ (J_a(q + h e_k) − J_a(q − h e_k)) / 2h`` (symmetrised), error O(h²).

The unscented (sigma-point) transform gives an independent estimate of the same two moments: with
``Σ_q = L Lᵀ`` and the ``2n + 1`` points ``μ``, ``μ ± √(n + κ) L_k`` it integrates every polynomial of degree ≤ 3
exactly, and the degree-4 moment of a quadratic ``g`` exactly for ``κ = 3 − n`` along each axis; it is the
check used by the tests, not the production path.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from hccbench.robot import Robot, TaskMapSpec

FD_STEP = 1e-5  # rad (or m): central-difference step of the Hessians (error O(h²) ≈ 1e-10 relative)


def task_hessians(robot: Robot, q: np.ndarray, spec: TaskMapSpec, step: float = FD_STEP) -> np.ndarray:
    """Hessians ``H_a = ∂²g_a/∂q²`` of a task map at ``q`` by central differences of its Jacobian.

    Args:
        robot: Robot model (``nq == nv``).
        q: Configuration (n,).
        spec: Task map.
        step: Finite-difference step.

    Returns:
        (n_i, n, n) symmetric Hessians, one per task coordinate.
    """
    q = np.asarray(q, dtype=float)
    n = q.shape[0]
    cols = []
    for k in range(n):
        e = np.zeros(n)
        e[k] = step
        cols.append((robot.task_jacobian(q + e, spec) - robot.task_jacobian(q - e, spec)) / (2.0 * step))
    H = np.stack(cols, axis=-1)  # (n_i, n, n): H[a, j, k] = ∂J_aj/∂q_k
    return 0.5 * (H + np.swapaxes(H, 1, 2))


def second_order_mean_shift(H: np.ndarray, Sigma_q: np.ndarray) -> np.ndarray:
    """(C-1) mean shift ``½ tr(H_a Σ_q)`` per task coordinate (n_i,)."""
    return 0.5 * np.einsum("ajk,kj->a", H, Sigma_q)


def second_order_cov_term(H: np.ndarray, Sigma_q: np.ndarray) -> np.ndarray:
    """(C-2) curvature term ``½ tr(H_a Σ_q H_b Σ_q)`` (n_i, n_i), positive semidefinite.

    Computed as the Gram matrix of ``M_a = Lᵀ H_a L`` with ``Σ_q = L Lᵀ``:
    ``tr(H_a Σ H_b Σ) = ⟨M_a, M_b⟩_F``, so the result is PSD by construction (no round-off negatives).
    """
    S = 0.5 * (Sigma_q + Sigma_q.T)
    ev, V = np.linalg.eigh(S)
    L = V * np.sqrt(np.clip(ev, 0.0, None))
    M = np.einsum("jk,ajl,lm->akm", L, H, L)  # (n_i, r, r): M_a = Lᵀ H_a L
    return 0.5 * np.einsum("akm,bkm->ab", M, M)


def second_order_task_moments(
    robot: Robot, spec: TaskMapSpec, mu_q: np.ndarray, Sigma_q: np.ndarray, step: float = FD_STEP
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Second-order mean and covariance of ``g(q)``, ``q ~ N(μ_q, Σ_q)`` ((C-1), (C-2)).

    Returns:
        ``(mean (n_i,), first-order covariance J Σ Jᵀ (n_i, n_i), curvature term (n_i, n_i))``; the
        second-order covariance is the sum of the last two.
    """
    g = robot.task_value(mu_q, spec)
    J = robot.task_jacobian(mu_q, spec)
    H = task_hessians(robot, mu_q, spec, step)
    return g + second_order_mean_shift(H, Sigma_q), J @ Sigma_q @ J.T, second_order_cov_term(H, Sigma_q)


def unscented_task_moments(
    robot: Robot, spec: TaskMapSpec, mu_q: np.ndarray, Sigma_q: np.ndarray, kappa: float | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Mean and covariance of ``g(q)``, ``q ~ N(μ_q, Σ_q)``, by the unscented transform (Julier-Uhlmann).

    Sigma points ``μ`` (weight ``κ/(n+κ)``) and ``μ ± √(n+κ) L_k`` (weights ``1/(2(n+κ))``), ``Σ = L Lᵀ``;
    default ``κ = max(3 − n, 0)`` (``3 − n`` matches the Gaussian fourth moment, kept non-negative so that the
    covariance estimate stays PSD).
    """
    n = mu_q.shape[0]
    k = float(max(3 - n, 0) if kappa is None else kappa)
    S = 0.5 * (Sigma_q + Sigma_q.T)
    ev, V = np.linalg.eigh(S)
    L = V * np.sqrt(np.clip(ev, 0.0, None))
    c = np.sqrt(n + k)
    pts = [mu_q] + [mu_q + c * L[:, j] for j in range(n)] + [mu_q - c * L[:, j] for j in range(n)]
    w = np.full(2 * n + 1, 1.0 / (2.0 * (n + k)))
    w[0] = k / (n + k)
    Y = np.stack([robot.task_value(p, spec) for p in pts])
    m = w @ Y
    D = Y - m
    return m, (w[:, None] * D).T @ D


def tightened_bound(sigma_d: np.ndarray, excess: np.ndarray, floor: float = 0.1) -> np.ndarray:
    """``Σ^d_eff = Σ^d − E`` for a PSD excess ``E``, kept positive definite.

    In the metric of ``Σ^d`` (``T = Σ^d^{-1/2}``): ``T Σ^d_eff T = V diag(max(1 − e_k, floor)) Vᵀ`` with
    ``T E T = V diag(e_k) Vᵀ``, i.e. every direction is tightened by its own excess but never below
    ``floor`` times the bound (a bound the excess alone already fills cannot be met by tightening; the clip
    keeps the next SDP feasible and the report shows the miss).

    Args:
        sigma_d: Bound ``Σ^d`` (n_i, n_i), positive definite.
        excess: Symmetric excess ``E`` (n_i, n_i) (negative parts are ignored: no loosening).
        floor: Smallest allowed fraction of the bound per direction.
    """
    ev, V = np.linalg.eigh(0.5 * (sigma_d + sigma_d.T))
    R = (V * np.sqrt(ev)) @ V.T  # Σ^d^{1/2}
    Ri = (V / np.sqrt(ev)) @ V.T
    e, U = np.linalg.eigh(Ri @ (0.5 * (excess + excess.T)) @ Ri)
    f = np.clip(1.0 - np.clip(e, 0.0, None), floor, 1.0)
    out = R @ (U * f) @ U.T @ R
    return 0.5 * (out + out.T)
