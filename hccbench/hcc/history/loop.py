"""Closed loops of the history formulation: affine causal policies on the lifted model and their Markov form (§3, §5).

A policy ``δu = K δx + ff + 𝐋 ζ`` on ``A + B K`` (``K`` the pre-stabiliser, or under the "state" hierarchy the
higher levels' Markov gains) has the stacked state factor ``X = 𝒜_ζ + ℬ 𝐋`` and mean ``x̄ = 𝒜 μ_δ0 + ℬ ff``
(:class:`ClosedLoop`); its Markov realisation ``δu_τ = K^M_τ δx_τ + k^M_τ`` (docs/method.md §5) is
:func:`markov_gains`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hccbench.hcc.history.lifting import HistoryModel, LiftedModel


@dataclass
class ClosedLoop:
    """An affine causal policy on the linear model: ``δu = K δx + ff + 𝐋 ζ`` (lifted on ``A + B K``).

    Attributes:
        lifted: Lifted model on ``A + B K`` (``K = lifted.K``).
        ff: (nN,) stacked feedforward torque.
        Lz: (nN, r) stacked causal disturbance feedback (torque per unit ``ζ``).
        mu0: (2n,) initial mean deviation.
    """

    lifted: LiftedModel
    ff: np.ndarray
    Lz: np.ndarray
    mu0: np.ndarray

    def state_factor(self) -> np.ndarray:
        """``X = 𝒜_ζ + ℬ 𝐋`` (2n(N+1) x r): ``Cov(δx_τ) = X_τ X_τᵀ``."""
        return self.lifted.calAz + self.lifted.calB @ self.Lz

    def state_mean(self) -> np.ndarray:
        """``x̄ = 𝒜 μ_{δ0} + ℬ ff`` (2n(N+1),)."""
        return self.lifted.calA @ self.mu0 + self.lifted.calB @ self.ff

    def torque_factor(self) -> np.ndarray:
        """``U = 𝒦 X + 𝐋`` (nN x r): the total torque deviation factor."""
        return self.lifted.calK @ self.state_factor() + self.Lz

    def torque_mean(self) -> np.ndarray:
        """``ū = 𝒦 x̄ + ff`` (nN,)."""
        return self.lifted.calK @ self.state_mean() + self.ff


def stage_rows(X: np.ndarray, t: int, size: int) -> np.ndarray:
    """Rows of stage ``t`` of a stacked array whose stages have ``size`` rows."""
    return X[t * size : (t + 1) * size]


def markov_gains(loop: ClosedLoop, rcond: float = 1e-10) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Markov state-feedback realisation ``δu_τ = K_τ δx_τ + k_τ`` of a closed loop (docs/method.md section 5).

    ``K_τ = Cov(δu_τ, δx_τ) Cov(δx_τ)^+ = U_τ X_τ^+`` and ``k_τ = ū_τ − K_τ x̄_τ`` (exact means).

    Returns:
        ``K`` (N, n, 2n), ``k`` (N, n) and the relative residual ``‖U_τ − K_τ X_τ‖_F / ‖U_τ‖_F`` per stage
        (N,): zero iff ``Cov(δu_τ | δx_τ) = 0``, i.e. iff the Markov realisation reproduces the loop.
    """
    N, n, nx = loop.lifted.K.shape
    X, U = loop.state_factor(), loop.torque_factor()
    xb, ub = loop.state_mean(), loop.torque_mean()
    K = np.empty((N, n, nx))
    k = np.empty((N, n))
    res = np.empty(N)
    for t in range(N):
        Xt, Ut = stage_rows(X, t, nx), stage_rows(U, t, n)
        K[t] = Ut @ np.linalg.pinv(Xt, rcond=rcond)
        k[t] = stage_rows(ub, t, n) - K[t] @ stage_rows(xb, t, nx)
        nu = np.linalg.norm(Ut)
        res[t] = np.linalg.norm(Ut - K[t] @ Xt) / nu if nu > 0 else 0.0
    return K, k, res


def markov_loop(model: HistoryModel, loop: ClosedLoop) -> ClosedLoop:
    """The Markov realisation ``δu = K^M δx + k^M`` of a closed loop, as a closed loop of its own.

    Exact on the linear model: lifted on ``A + B K^M`` with no disturbance feedback.
    """
    K, k, _ = markov_gains(loop)
    return ClosedLoop(model.lift_with(K), k.ravel(), np.zeros_like(loop.Lz), loop.mu0)
