"""The linear system a level of the per-stage formulation controls, and the closed loops between levels (§11).

Level ``i`` owns the torque ``Z_{i,τ} ũ_{i,τ}`` with the state-feedback policy ``ũ = v + K ξ`` on the state ``ξ`` of
its :class:`TaskSystem`, in which every higher-priority policy is fixed:

* ``"state"`` hierarchy (this formulation's own, docs/method.md §11): ``ξ = δx``, ``Ā = A + B H^f`` with the
  higher levels' total gain ``H^f`` (they keep reacting to the real state, as OSC and HQP do);
* ``"noise"`` hierarchy (the history formulation's, §3.3), exactly: ``ξ = [e; ξ_{i−1}]`` where ``ξ_{i−1}`` is a copy
  of the higher levels' closed loop driven by the same noise and ``e = δx − E_{i−1} ξ_{i−1}`` the deviation level
  ``i`` causes; the higher torques ``H^f ξ_{i−1}`` do not react to level ``i``. State feedback on this ``ξ`` is as
  expressive as causal history feedback (any causal policy's moments are feasible for (S-14)/(S-15) with
  equality), so its optimum is the history optimum.

Noise factors are (na, n_w) when constant over the stages or (N, na, n_w) per stage (:func:`noise_cov`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hccbench.errors import UsageError
from hccbench.hcc import config as hcc_config
from hccbench.hcc.model import Problem
from hccbench.hcc.riccati import propagate

OWN_HIERARCHY = "state"  # docs/method.md 8.1: the per-stage formulation fixes higher levels as state feedback


def resolve_hierarchy(setting: str | None, stack_value: str | None, controller: str) -> str:
    """Hierarchy definition of a per-stage controller (``"auto"``: this formulation's own, ``"state"``).

    Args:
        setting: The controller setting (None: not given).
        stack_value: ``stack.hcc.hierarchy``.
        controller: Controller name for the error message.

    Raises:
        UsageError: Neither state, noise nor auto.
    """
    h = setting if setting is not None else (stack_value or "auto")
    try:
        return hcc_config.resolve_hierarchy(str(h), OWN_HIERARCHY)
    except ValueError:
        raise UsageError(f"{controller}: hierarchy '{h}' is not one of auto, state, noise") from None


def noise_cov(Cw: np.ndarray) -> np.ndarray:
    """``C_τ C_τᵀ`` of a constant (na, n_w) or per-stage (N, na, n_w) noise factor."""
    return Cw @ Cw.T if Cw.ndim == 2 else np.einsum("tiw,tjw->tij", Cw, Cw)


@dataclass
class TaskSystem:
    """The linear system level ``i`` controls, with every higher-priority policy fixed.

    ``ξ_{τ+1} = Ā_τ ξ_τ + B̄_τ ũ_τ + c_τ + C̄_τ ζ_{τ+1}``, ``ξ_0 ~ N(μ̄_0, S̄_0 S̄_0ᵀ)``; the joint-space deviation is
    ``δx = E ξ`` and the total higher-priority torque is ``H^f_τ ξ_τ + v^f_τ``.

    Attributes:
        A: (N, na, na) ``Ā_τ``.
        B: N arrays ``B̄_τ = [B_τ Z_{i,τ}; 0]`` (na x p_τ).
        c: (N, na) affine drift from the fixed higher feedforward.
        Cw: Noise factor ``C̄_τ``, (na, n_w) or per stage (N, na, n_w).
        S0: (na, r0) initial factor.
        mu0: (na,) initial mean.
        Hf: (N, n, na) total higher-priority feedback gain on ``ξ``.
        vf: (N, n) total higher-priority feedforward.
        E: (2n, na) map ``ξ ↦ δx``.
        hierarchy: ``"state"`` or ``"noise"``.
        P: (N+1, nb, nb) known covariance of the trailing ``nb`` coordinates (the higher levels' own loop,
            which level ``i`` cannot influence), or None. The SDP then keeps ``Cov ξ = [[Σ_ee, Σ_ec],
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
        """``C̄ W C̄ᵀ``: (na, na), or per stage (N, na, na)."""
        return noise_cov(self.Cw)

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
    """The closed loop after levels ``1..i`` on the state ``ξ_i`` of level ``i``'s system.

    ``ξ_{τ+1} = F_τ ξ_τ + f_τ + C̄_τ ζ_{τ+1}``; the total torque deviation is ``H_τ ξ_τ + v_τ``.

    Attributes:
        F: (N, na, na).
        f: (N, na).
        H: (N, n, na).
        v: (N, n).
        Cw: (na, n_w) or (N, na, n_w).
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

    def moments(self) -> tuple[np.ndarray, np.ndarray]:
        """Exact mean (N+1, na) and covariance (N+1, na, na) of ``ξ`` (:func:`hccbench.hcc.riccati.propagate`)."""
        return propagate(self.F, self.f, self.mu0, self.S0 @ self.S0.T, noise_cov(self.Cw))


def first_system(problem: Problem, Kf0: np.ndarray | None = None) -> TaskSystem:
    """Level 1's system: ``ξ = δx``, ``Ā = A + B K^f_0`` with an optional fixed gain (default none)."""
    model = problem.model
    N, n, nx = model.N, model.n, model.nx
    Z = problem.levels[0].Z
    Hf = np.zeros((N, n, nx)) if Kf0 is None else np.asarray(Kf0, dtype=float)
    A = model.A + np.einsum("tab,tbc->tac", model.B, Hf)
    B = [model.B[t] @ Z[t] for t in range(N)]
    return TaskSystem(A, B, np.zeros((N, nx)), model.Cw, model.S0, model.mu0, Hf, np.zeros((N, n)), np.eye(nx), "state")


def next_system(problem: Problem, i: int, loop: ClosedLoop, hierarchy: str) -> TaskSystem:
    """The system of level ``i`` (0-based, ``i ≥ 1``) given the closed loop of levels ``1..i−1``.

    ``"state"``: ``ξ = δx``, ``Ā = A + B H``, ``c = B v``. ``"noise"``: ``ξ = [e; ξ_{i−1}]``,
    ``Ā = blkdiag(A, F)``, ``B̄ = [B Z; 0]``, ``c = [0; f]``, ``C̄ = [0; C̄_{i−1}]``, ``S̄_0 = [0; S̄_{0,i−1}]``,
    ``E = [I, E_{i−1}]``, ``H^f = [0, H]`` (see :class:`TaskSystem`).
    """
    model = problem.model
    N, n, nx = model.N, model.n, model.nx
    Z = problem.levels[i].Z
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
    if loop.Cw.ndim == 2:
        Cw = np.vstack([np.zeros((nx, loop.Cw.shape[1])), loop.Cw])
    else:
        Cw = np.concatenate([np.zeros((N, nx, loop.Cw.shape[2])), loop.Cw], axis=1)
    S0 = np.vstack([np.zeros((nx, loop.S0.shape[1])), loop.S0])
    mu0 = np.concatenate([np.zeros(nx), loop.mu0])
    Hf = np.concatenate([np.zeros((N, n, nx)), loop.H], axis=2)
    E = np.hstack([np.eye(nx), loop.E])
    _, P = loop.moments()
    return TaskSystem(A, B, c, Cw, S0, mu0, Hf, loop.v.copy(), E, "noise", P)


def close_loop(problem: Problem, i: int, sys: TaskSystem, K: list[np.ndarray], v: list[np.ndarray]) -> ClosedLoop:
    """The closed loop of levels ``1..i`` after fixing level ``i``'s policy ``ũ = v + K ξ``."""
    N = problem.N
    Z = problem.levels[i].Z
    F = np.stack([sys.A[t] + sys.B[t] @ K[t] for t in range(N)])
    f = np.stack([sys.c[t] + sys.B[t] @ v[t] for t in range(N)])
    H = np.stack([sys.Hf[t] + Z[t] @ K[t] for t in range(N)])
    vv = np.stack([sys.vf[t] + Z[t] @ v[t] for t in range(N)])
    return ClosedLoop(F, f, H, vv, sys.Cw, sys.S0, sys.mu0, sys.E)
