"""The executable HCC policies: solved stacks run on any plant, vectorised over a Monte-Carlo batch (docs/method.md §5).

* :class:`StateFeedbackPolicy`: ``u_τ = u^d_τ + v_τ + K_τ (x_τ − x^d_τ)`` (per-stage formulation, state hierarchy;
  the Markov realisation of any solution).
* :class:`AugmentedPolicy`: the per-stage formulation's exact noise hierarchy, with a simulated copy of the
  higher levels' closed loop driven by reconstructed noise.
* :class:`HistoryPolicy`: the history formulation's disturbance feedback with noise reconstruction (the paper's
  P-38) or its Markov realisation.

Disturbance reconstruction: ``e_τ = δx_{τ+1} − A_τ δx_τ − B_τ δu_τ`` equals ``C_τ ζ_{τ+1}`` on the linear model, so
``ζ̂_{τ+1} = C_τ^+ e_τ`` with the stage's noise factor (per stage when the noise enters through ``B_τ``).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from hccbench.errors import UsageError
from hccbench.hcc.config import EXECUTIONS
from hccbench.sim import BatchPolicy

__all__ = ["EXECUTIONS", "AugmentedPolicy", "HistoryPolicy", "StateFeedbackPolicy", "check_execution"]

if TYPE_CHECKING:
    from hccbench.hcc.history.lifting import HistoryModel
    from hccbench.hcc.history.stack import HCCSolution
    from hccbench.hcc.model import LinearModel
    from hccbench.hcc.perstage.system import ClosedLoop


def _stage_maps(M: np.ndarray, N: int) -> list[np.ndarray]:
    return [M] * N if M.ndim == 2 else list(M)


class StateFeedbackPolicy(BatchPolicy):
    """``u_τ = u^d_τ + v_τ + K_τ (x_τ − x^d_τ)`` for a batch of states.

    Args:
        X_ref: (N+1, 2n) reference states.
        U_ref: (N, n) reference torques.
        K: (N, n, 2n) gains.
        v: (N, n) feedforward.
    """

    def __init__(self, X_ref: np.ndarray, U_ref: np.ndarray, K: np.ndarray, v: np.ndarray):
        self.X_ref, self.U_ref, self.K, self.v = X_ref, U_ref, K, v

    def act(self, k: int, X: np.ndarray) -> np.ndarray:
        """Torques (S, n) at stage ``k``."""
        return self.U_ref[k] + self.v[k] + (X - self.X_ref[k]) @ self.K[k].T


class AugmentedPolicy(BatchPolicy):
    """Noise-hierarchy execution: ``u = u^d + v + H [e; ξ_c]`` with a simulated copy ``ξ_c``.

    ``ξ_c`` is the state of the higher levels' own closed loop (``copy``), started at ``ξ_{c,0} = μ̄_0 +
    S̄_0 ζ_0`` with ``ζ_0 = S_0^+ (δx_0 − μ_δ0)`` and driven by the reconstructed noise
    ``ζ̂_{τ+1} = C_τ^+ (δx_{τ+1} − A_τ δx_τ − B_τ δu_τ)`` (exact on the linear model, docs/method.md §5);
    ``e = δx − E_c ξ_c`` is the deviation caused by the last level.

    Args:
        X_ref: (N+1, 2n) reference states.
        U_ref: (N, n) reference torques.
        loop: Final closed loop (on ``ξ = [e; ξ_c]``).
        copy: Closed loop of the higher levels (on ``ξ_c``).
        model: Linear model (A, B, noise factor).
    """

    def __init__(
        self,
        X_ref: np.ndarray,
        U_ref: np.ndarray,
        loop: ClosedLoop,
        copy: ClosedLoop,
        model: LinearModel,
    ):
        self.X_ref, self.U_ref, self.loop, self.copy, self.model = X_ref, U_ref, loop, copy, model
        self.Ec = copy.E
        if copy.Cw.ndim == 2 and model.Cw.ndim == 2:  # residual -> copy noise input
            self.Wmap = [copy.Cw @ np.linalg.pinv(model.Cw)] * model.N
        else:
            N = model.N
            self.Wmap = [c @ np.linalg.pinv(m) for c, m in zip(_stage_maps(copy.Cw, N), _stage_maps(model.Cw, N))]
        self.S0pinv = np.linalg.pinv(model.S0)
        self.xc: np.ndarray | None = None

    def reset(self, X0: np.ndarray) -> None:
        """Start the copies at the initial deviation."""
        z = (X0 - self.X_ref[0] - self.model.mu0) @ self.S0pinv.T
        self.xc = self.copy.mu0 + z @ self.copy.S0.T

    def act(self, k: int, X: np.ndarray) -> np.ndarray:
        """Torques (S, n)."""
        assert self.xc is not None
        e = (X - self.X_ref[k]) - self.xc @ self.Ec.T
        xi = np.concatenate([e, self.xc], axis=1)
        return self.U_ref[k] + self.loop.v[k] + xi @ self.loop.H[k].T

    def observe(self, k: int, X: np.ndarray, U: np.ndarray, Xnext: np.ndarray) -> None:
        """Advance the copy with the reconstructed noise."""
        assert self.xc is not None
        m = self.model
        r = (Xnext - self.X_ref[k + 1]) - (X - self.X_ref[k]) @ m.A[k].T - (U - self.U_ref[k]) @ m.B[k].T
        self.xc = self.xc @ self.copy.F[k].T + self.copy.f[k] + r @ self.Wmap[k].T


class HistoryPolicy(BatchPolicy):
    """Batch execution of a solved history-formulation stack on any plant (nonlinear or linear).

    * ``"reconstruction"`` (docs/method.md §5 steps 1-4, the paper's P-38): ``ζ̂_0 = S_0^+(δx_0 − μ_δ0)``,
      ``δu_τ = K_τ δx_τ + k_τ + Σ_{s≤τ} 𝐋(τ,s) ζ̂_s`` (``K = K^pre`` and ``𝐋 = Σ_i 𝒵_i 𝐋_i`` for the noise
      hierarchy), ``e_τ = δx_{τ+1} − A_τ δx_τ − B_τ δu_τ``, ``ζ̂_{τ+1} = C_τ^+ e_τ``;
    * ``"markov"``: ``δu_τ = K^M_τ δx_τ + k^M_τ`` with ``K^M_τ = Cov(δu_τ, δx_τ) Cov(δx_τ)^+``.

    Args:
        model: The history model (reference, ``A_τ``, ``B_τ``, noise factor, ``S_0``).
        solution: The solved stack (its closed loop is executed).
        execution: ``"reconstruction"`` or ``"markov"``.
    """

    def __init__(self, model: HistoryModel, solution: HCCSolution, execution: str = "reconstruction"):
        check_execution(execution)
        self.model, self.execution = model, execution
        N, n = model.N, model.n
        self.r_t = model.r_t
        if execution == "markov":
            self.K, self.k = solution.markov_gains()
            self.L = None
        else:
            self.K = solution.feedback_gain().copy()
            self.k = solution.feedforward().copy()
            Lz = solution.disturbance_feedback()
            self.L = [Lz[t * n : (t + 1) * n, : self.r_t[t]].copy() for t in range(N)]
        lm = model.model
        self.S0_pinv = np.linalg.pinv(lm.S0)
        if lm.per_stage_noise:  # ζ̂_{τ+1} = C_τ^+ e_τ
            self.recon = [np.linalg.pinv(C) for C in lm.Cw]
        else:
            self.recon = [np.linalg.pinv(lm.Cw)] * N
        self.zeta: np.ndarray | None = None

    def reset(self, X0: np.ndarray) -> None:
        """Start a batch: clear the reconstructed noise ``ζ̂`` (S, r)."""
        self.zeta = np.zeros((X0.shape[0], self.model.r))

    def act(self, k: int, X: np.ndarray) -> np.ndarray:
        """Torques ``u^d_k + δu_k`` (S, n) for the states ``X`` (S, 2n) at stage ``k``."""
        m = self.model
        if not 0 <= k < m.N:
            raise UsageError(f"stage {k} is outside the HCC horizon 0..{m.N - 1}")
        dx = X - m.x_ref[k]
        du = dx @ self.K[k].T + self.k[k]
        if self.L is not None:
            if self.zeta is None or self.zeta.shape[0] != X.shape[0]:
                self.reset(X)
            assert self.zeta is not None
            if k == 0:
                self.zeta[:, : m.r0] = (dx - m.model.mu0) @ self.S0_pinv.T
            du = du + self.zeta[:, : self.r_t[k]] @ self.L[k].T
        return m.u_ref[k] + du

    def observe(self, k: int, X: np.ndarray, U: np.ndarray, Xnext: np.ndarray) -> None:
        """Disturbance reconstruction ``e_k = δx_{k+1} − A_k δx_k − B_k δu_k`` (with the applied torques)."""
        if self.L is None or self.zeta is None:
            return
        m = self.model
        lm = m.model
        e = (Xnext - m.x_ref[k + 1]) - (X - m.x_ref[k]) @ lm.A[k].T - (U - m.u_ref[k]) @ lm.B[k].T
        self.zeta[:, self.r_t[k] : self.r_t[k + 1]] = e @ self.recon[k].T


def check_execution(execution: str) -> str:
    """Validate an execution mode of the history formulation (``reconstruction`` or ``markov``)."""
    if execution not in EXECUTIONS:
        raise UsageError(f"execution '{execution}' is not one of {', '.join(EXECUTIONS)}")
    return execution
