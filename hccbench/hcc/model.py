"""The HCC problem: the linear deviation model, the priority levels and their costs (docs/method.md sections 1-4).

Every HCC formulation (the history formulation ``hcc``/``cs-weighted`` of :mod:`hccbench.hcc.history`, the per-stage
formulations ``hcc-sf``/``hcc-fast`` of :mod:`hccbench.hcc.perstage`, the public solver API :mod:`hccbench.hcc.api`)
solves the same :class:`Problem`::

    δx_{τ+1} = A_τ δx_τ + B_τ δu_τ + C_τ ζ_{τ+1},   δx_0 = μ_δ0 + S_0 ζ_0,   ζ ~ N(0, I)                (S-2)

(``C_τ`` the stage noise factor, ``C_τ C_τᵀ = C W Cᵀ`` for the paper's position noise; per stage for noise
that enters through ``B_τ``), and a stack of :class:`Level` s in priority order. Level ``i`` owns the torque
``δu_{i,τ} = Z_{i,τ} ũ_{i,τ}`` in the null space ``Z_{i,τ}`` of the higher levels (S-7), observes its task state
``δx_{i,τ} = G_{i,τ} δx_τ`` (S-3), minimises the expected quadratic cost of its :class:`CostTerm` s (S-9) and is
bounded by its terminal covariance ``Σ^d_i``, its chance constraint (:class:`hccbench.hcc.chance.ChanceSpec`) and
its terminal mean target (S-10); the margins and the row bounds (torque limits, later joint limits) are the
problem's (:mod:`hccbench.hcc.bounds`).

A formulation never reads a robot, a task file or a scenario: :mod:`hccbench.hcc.build` turns a scenario into a
:class:`Problem`, and the public API builds one from arrays. Shapes: ``nx`` state, ``nu`` input, ``nw`` noise
columns, ``r0`` initial-factor columns, ``N`` stages.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from hccbench.hcc.chance import ChanceSpec
from hccbench.hcc.riccati import stage
from hccbench.hcc.rows import RowBound


@dataclass(frozen=True)
class LinearModel:
    """The linear stochastic deviation model (S-2) along a reference trajectory.

    Attributes:
        A: (N, nx, nx) state matrices ``A_τ``.
        B: (N, nx, nu) input matrices ``B_τ``.
        Cw: Noise factor ``C_τ``: (N, nx, nw) per stage, or (nx, nw) when it is the same at every stage (the
            paper's position noise ``C W^{1/2}``); ``D_τ = C_τ C_τᵀ`` is the covariance of the noise that enters
            between stages τ and τ + 1.
        S0: (nx, r0) thin initial factor, ``Cov δx_0 = S_0 S_0ᵀ``.
        mu0: (nx,) initial mean deviation ``μ_δ0``.
        x_ref: (N+1, nx) reference states (absolute), or None for a model given in deviations only.
        u_ref: (N, nu) reference inputs (absolute), or None.
    """

    A: np.ndarray
    B: np.ndarray
    Cw: np.ndarray
    S0: np.ndarray
    mu0: np.ndarray
    x_ref: np.ndarray | None = None
    u_ref: np.ndarray | None = None

    @property
    def N(self) -> int:
        """Horizon."""
        return int(self.A.shape[0])

    @property
    def nx(self) -> int:
        """State dimension (2n for a robot)."""
        return int(self.A.shape[1])

    @property
    def n(self) -> int:
        """Input dimension (the joint count for a robot)."""
        return int(self.B.shape[2])

    @property
    def nw(self) -> int:
        """Noise columns per stage."""
        return int(self.Cw.shape[-1])

    @property
    def r0(self) -> int:
        """Columns of ``S_0``."""
        return int(self.S0.shape[1])

    @property
    def per_stage_noise(self) -> bool:
        """Whether the noise factor differs between stages (stored (N, nx, nw))."""
        return self.Cw.ndim == 3

    def noise_factor(self, t: int) -> np.ndarray:
        """``C_t`` (nx, nw): the factor of the noise entering between stages ``t`` and ``t + 1``."""
        return stage(self.Cw, t)

    def noise_factors(self) -> np.ndarray:
        """``C_τ`` for every stage, (N, nx, nw)."""
        return self.Cw if self.per_stage_noise else np.broadcast_to(self.Cw, (self.N, *self.Cw.shape))

    @property
    def D(self) -> np.ndarray:
        """Noise covariance ``C_τ C_τᵀ``: (nx, nx) when constant, else (N, nx, nx)."""
        if self.per_stage_noise:
            return np.einsum("tiw,tjw->tij", self.Cw, self.Cw)
        return self.Cw @ self.Cw.T

    @property
    def Sigma0(self) -> np.ndarray:
        """``Cov δx_0 = S_0 S_0ᵀ``."""
        return self.S0 @ self.S0.T


@dataclass(frozen=True)
class CostTerm:
    """One quadratic term of a level's expected cost (S-9), on a linear output of the state or of the input.

    ``E Σ_τ ‖y_τ‖²_{W_τ}`` with ``y_τ = C_τ δx_τ`` (``on = "state"``, τ = 0..N) or ``y_τ = C_τ δu_{i,τ}``
    (``on = "input"``, the level's own torque, τ = 0..N−1). A joint-velocity weight is
    ``CostTerm("state", R_qd, [0 I])``; the acceleration-metric torque weight ``s M(q^d_τ)^{-1}`` is
    ``CostTerm("input", W)`` with per-stage ``W``.

    Attributes:
        on: ``"state"`` or ``"input"``.
        W: (k, k) PSD weight, or per stage (T, k, k).
        C: Output map: (T, k, dim) per stage, (k, dim) constant, or None for the identity (``k = dim``).
        label: Name in reports.
    """

    on: str
    W: np.ndarray
    C: np.ndarray | None = None
    label: str = ""

    def __post_init__(self) -> None:
        if self.on not in ("state", "input"):
            raise ValueError(f"cost term on '{self.on}' is not one of state, input")

    def output(self, t: int) -> np.ndarray | None:
        """``C_t`` (None: identity)."""
        return None if self.C is None else stage(self.C, t)

    def weight(self, t: int) -> np.ndarray:
        """``C_tᵀ W_t C_t`` (dim x dim)."""
        W = stage(self.W, t)
        C = self.output(t)
        return W if C is None else C.T @ W @ C


@dataclass(frozen=True)
class Level:
    """One priority level of the stack.

    Attributes:
        name: Level (task) name.
        n_pos: Position dimension ``n_i``; the task state has ``d_i = 2 n_i`` components ``[g_i; J_i q̇]``.
        G: (N+1, d_i, nx) task-state output maps ``G_{i,τ}`` (S-3).
        h_ref: (N+1, d_i) reference task states ``h_i(x^d_τ)`` (absolute).
        Z: N null-space bases ``Z_{i,τ}`` (nu x p_τ) of the level's own input (identity for level 1).
        Rx: (d_i, d_i) task-state weight ``R_x``.
        Ru: Own-input weight ``R_u``: (nu, nu), or per stage (N, nu, nu).
        sigma_d: (n_i, n_i) terminal position covariance bound ``Σ^d_i``.
        chance: The chance specification.
        target: (n_i,) terminal mean target ``μ^d_{i,N}`` (absolute task positions).
        extra_costs: Further cost terms beyond ``R_x`` on the task state and ``R_u`` on the own input (e.g. a
            joint-velocity weight): each is one :class:`CostTerm`.
    """

    name: str
    n_pos: int
    G: np.ndarray
    h_ref: np.ndarray
    Z: tuple[np.ndarray, ...]
    Rx: np.ndarray
    Ru: np.ndarray
    sigma_d: np.ndarray
    chance: ChanceSpec
    target: np.ndarray
    extra_costs: tuple[CostTerm, ...] = field(default=())

    @property
    def d(self) -> int:
        """Task-state dimension ``d_i`` (``2 n_i`` for a task ``[g_i; J_i q̇]``)."""
        return int(self.G.shape[1])

    @property
    def Spos(self) -> np.ndarray:
        """Position selector ``S^pos = [I_{n_i}, 0]`` (n_i x d_i): the first ``n_i`` rows of the task state."""
        return np.eye(self.d)[: self.n_pos]

    @property
    def mean_offset(self) -> np.ndarray:
        """``μ^d_{i,N} − g_i(q^d_N)``: the right-hand side of the terminal mean constraint (S-10) in deviations."""
        return np.asarray(self.target) - self.h_ref[-1, : self.n_pos]

    @property
    def p(self) -> np.ndarray:
        """Own input dimensions ``p_τ`` (N,)."""
        return np.asarray([z.shape[1] for z in self.Z], dtype=int)

    @property
    def costs(self) -> tuple[CostTerm, ...]:
        """Every cost term: ``R_x`` on the task state, ``R_u`` on the own input, then :attr:`extra_costs`."""
        return (
            CostTerm("state", self.Rx, self.G, "task"),
            CostTerm("input", self.Ru, None, "torque"),
            *self.extra_costs,
        )

    def state_weights(self) -> np.ndarray:
        """``Q_τ = Σ_state terms C_τᵀ W C_τ`` on ``δx`` (N+1, nx, nx) (``G_τᵀ R_x G_τ`` without extra terms)."""
        Q = np.einsum("tda,de,teb->tab", self.G, self.Rx, self.G)
        for c in self.extra_costs:
            if c.on == "state":
                Q = Q + np.stack([c.weight(t) for t in range(Q.shape[0])])
        return Q

    def input_weight(self, t: int) -> np.ndarray:
        """Weight on the total own torque ``δu_{i,t}`` (nu x nu): ``R_u`` plus the input cost terms."""
        R = stage(self.Ru, t)
        for c in self.extra_costs:
            if c.on == "input":
                R = R + c.weight(t)
        return R


@dataclass(frozen=True)
class Problem:
    """The HCC problem every formulation solves (see the module docstring).

    Attributes:
        model: The linear model.
        levels: Levels in priority order.
        preserve: Re-impose the bounds of every higher level (docs/method.md 3.5).
        terminal_factor: Factor on a level's own terminal bound (``margin`` when preserving, else 1).
        chance_factor: Factor on a level's own chance bound (``chance_margin`` when preserving, else 1).
        torque: Torque chance constraints (:class:`hccbench.hcc.torque.TorqueLimits`), None: none.
        prestabilized: Whether the reference's pre-stabiliser is used (history formulation, docs/method.md §2).
        dt: Control interval (s), for reports.
        rows: Affine chance bounds (R-1) on single state rows with a fixed mean (joint position limits,
            :mod:`hccbench.hcc.rows`), imposed by every level on the total closed loop with the share
            :func:`~hccbench.hcc.bounds.row_share`.
    """

    model: LinearModel
    levels: tuple[Level, ...]
    preserve: bool = True
    terminal_factor: float = 0.95
    chance_factor: float = 0.95
    torque: object | None = None
    prestabilized: bool = True
    dt: float = 1.0
    rows: tuple[RowBound, ...] = ()

    @property
    def N(self) -> int:
        """Horizon."""
        return self.model.N

    @property
    def m(self) -> int:
        """Number of levels."""
        return len(self.levels)

    def constrained(self, i: int) -> list[int]:
        """The levels whose bounds level ``i`` imposes: the higher ones when preserving, then ``i`` itself."""
        return [*range(i), i] if self.preserve else [i]


@dataclass
class TaskPrediction:
    """Linear-model prediction of one task's state (absolute coordinates).

    Attributes:
        mean: (N+1, d_i) predicted mean of ``x_i = [g_i(q); J_i q̇]``.
        cov: (N+1, d_i, d_i) predicted covariance.
    """

    mean: np.ndarray
    cov: np.ndarray
