"""Robot models (Pinocchio) and task maps.

A :class:`Robot` wraps a Pinocchio model with ``nq == nv`` (revolute/prismatic joints only) and exposes
the quantities every controller and the simulator need: ``M(q)``, ``b(q, v)``, ``M(q)^{-1}``, forward
dynamics, torque and joint limits, a default configuration, and named task maps ``g_i(q)`` with their
Jacobian ``J_i(q)``, drift ``J̇_i(q, v) v`` and the derivative ``∂(J_i v)/∂q`` used in (S-3).

Task map kinds: a frame's position, joint coordinates, the centre of mass, and a frame's orientation as the
rotation vector ``θ(q) = log3(R_refᵀ R(q))`` relative to a reference orientation ``R_ref`` (see
:func:`orientation_quantities`).

Units: joint positions rad (revolute) or m (prismatic), torques N·m or N, task positions m (orientation:
rad).
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
import pinocchio as pin

from hccbench.errors import UsageError

_AXES = {"x": 0, "y": 1, "z": 2}
_LWA = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
_LOCAL = pin.ReferenceFrame.LOCAL
MAP_KINDS = ("frame", "joint", "com", "orientation")


@dataclass(frozen=True)
class TaskMapSpec:
    """Declarative description of a task map ``g: q -> R^{n_i}``.

    Attributes:
        kind: ``"frame"`` (position of a frame), ``"joint"`` (joint coordinates), ``"com"`` (centre of
            mass position) or ``"orientation"`` (a frame's rotation vector ``log3(R_refᵀ R(q))``, rad).
        target: Frame name or alias for ``"frame"``/``"orientation"``; ignored otherwise.
        axes: Selected Cartesian axes (0=x, 1=y, 2=z) for ``"frame"``/``"com"``, or selected components of
            the rotation vector (in the reference frame's axes) for ``"orientation"``.
        joints: Selected joint (velocity) indices for ``"joint"``.
        reference: ``R_ref`` of ``"orientation"`` as 9 numbers, row-major (empty: identity, the world axes).
    """

    kind: Literal["frame", "joint", "com", "orientation"]
    target: str = ""
    axes: tuple[int, ...] = (0, 1, 2)
    joints: tuple[int, ...] = ()
    reference: tuple[float, ...] = ()

    @property
    def dim(self) -> int:
        """Task position dimension ``n_i``."""
        return len(self.joints) if self.kind == "joint" else len(self.axes)

    def label(self) -> str:
        """Short human label, e.g. ``frame:ee[x,z]``."""
        if self.kind == "joint":
            return f"joint{list(self.joints)}"
        ax = ",".join("xyz"[a] for a in self.axes)
        return f"com[{ax}]" if self.kind == "com" else f"{self.kind}:{self.target}[{ax}]"

    def reference_rotation(self) -> np.ndarray:
        """``R_ref`` (3 x 3) of an orientation map (identity when not given)."""
        if not self.reference:
            return np.eye(3)
        return np.asarray(self.reference, dtype=float).reshape(3, 3)


_SERIES_BELOW = 1e-2  # rad: below this angle β(t) and β'(t)/t of log3's Jacobian come from their Taylor series


def log3_beta(t: float) -> tuple[float, float]:
    """``β(t)`` and ``β'(t)/t`` of ``Jlog3(θ) = I + ½[θ]× + β(t)[θ]×²``, ``t = ‖θ‖`` (rad).

    ``β(t) = 1/t² − cot(t/2)/(2t)``, ``β'(t) = −2/t³ + csc²(t/2)/(4t) + cot(t/2)/(2t²)``; below
    :data:`_SERIES_BELOW` (where the closed forms cancel) ``β = 1/12 + t²/720 + t⁴/30240 + t⁶/1209600`` and
    ``β'/t = 1/360 + t²/7560 + t⁴/201600``, whose next terms are below 1e-16 there.
    """
    if t < _SERIES_BELOW:
        t2 = t * t
        return 1 / 12 + t2 / 720 + t2 * t2 / 30240 + t2**3 / 1209600, 1 / 360 + t2 / 7560 + t2 * t2 / 201600
    cot = 1.0 / np.tan(0.5 * t)
    beta = 1.0 / t**2 - cot / (2.0 * t)
    dbeta = -2.0 / t**3 + (1.0 + cot * cot) / (4.0 * t) + cot / (2.0 * t * t)
    return float(beta), float(dbeta / t)


def orientation_quantities(
    R_ref: np.ndarray, R: np.ndarray, J_local: np.ndarray, omega: np.ndarray, alpha: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Rotation vector of a frame relative to a reference orientation, its Jacobian and drift.

    With ``E = R_refᵀ R(q)`` and ``θ = log3(E)`` (rad), ``Ė = E [ω]×`` for the frame's angular velocity ``ω``
    in its own (LOCAL) axes, so ``θ̇ = Jlog3(θ) ω`` with Pinocchio's ``Jlog3`` (the inverse right Jacobian
    ``I + ½[θ]× + β(t)[θ]×²``, :func:`log3_beta`). At zero joint acceleration

        θ̈ = Jlog3 α + ½ θ̇ × ω + β (θ̇ × (θ × ω) + θ × (θ̇ × ω)) + (β'(t)/t)(θᵀθ̇) θ × (θ × ω)

    with ``α`` the LOCAL angular acceleration at ``q̈ = 0`` (the time derivative of ``Jlog3(θ(t))`` written
    out; Pinocchio's ``Hlog3`` is not used: it is NaN at ``θ = 0``, the start of every orientation task, and
    loses accuracy below about 1e-3 rad). The map is C¹ away from ``‖θ‖ = π``.

    Args:
        R_ref: Reference orientation (3, 3).
        R: Frame orientation in the world (3, 3).
        J_local: Angular rows of the frame Jacobian in LOCAL axes (3, n), ``ω = J_local q̇``.
        omega: Angular velocity ω (3,), LOCAL axes, rad/s.
        alpha: Angular acceleration at zero joint acceleration (3,), LOCAL axes, rad/s².

    Returns:
        ``(θ (3,), ∂θ/∂q (3, n), θ̈|_{q̈=0} (3,))``.
    """
    E = R_ref.T @ R
    theta = np.asarray(pin.log3(E))
    Jl = pin.Jlog3(E)
    thd = Jl @ omega
    drift = Jl @ alpha + jlog3_derivative(theta, thd, omega[:, None])[:, 0]
    return theta, Jl @ J_local, drift


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``a × b`` of a 3-vector ``a`` with the columns of ``b`` (3, k), as ``[a]× b`` (np.cross: ~50 µs a call)."""
    return np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]]) @ b


def _cross_cols(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Column-wise ``a_j × b_j`` of two (3, k) arrays."""
    out = np.empty(b.shape)
    out[0] = a[1] * b[2] - a[2] * b[1]
    out[1] = a[2] * b[0] - a[0] * b[2]
    out[2] = a[0] * b[1] - a[1] * b[0]
    return out


def jlog3_derivative(theta: np.ndarray, delta: np.ndarray, omega: np.ndarray) -> np.ndarray:
    """Directional derivative ``(d/dε) Jlog3(θ + ε δ) ω`` at ``ε = 0`` (rad/s), for columns ``ω`` (3, k).

    With ``Jlog3(θ) = I + ½[θ]× + β(t)[θ]×²``, ``t = ‖θ‖`` (:func:`log3_beta`)::

        d/dε Jlog3 ω = ½ δ × ω + β (δ × (θ × ω) + θ × (δ × ω)) + (β'(t)/t)(θᵀδ) θ × (θ × ω).

    ``δ = θ̇`` gives the drift term of :func:`orientation_quantities`; ``δ = ∂θ/∂q_j`` the ``q_j``-derivative
    of ``θ̇ = Jlog3(θ) ω`` at fixed ``ω`` (:meth:`Robot.task_output_jacobians`). ``δ`` is (3,) or (3, k)
    (one direction per column of ``ω``).
    """
    beta, dbeta_t = log3_beta(float(np.linalg.norm(theta)))
    d = np.broadcast_to(delta.reshape(3, -1), omega.shape)
    tw = _cross(theta, omega)
    dw = _cross_cols(d, omega)
    return 0.5 * dw + beta * (_cross_cols(d, tw) + _cross(theta, dw)) + dbeta_t * (theta @ d) * _cross(theta, tw)


def parse_axes(axes: str | list[str]) -> tuple[int, ...]:
    """Parse ``"xz"`` or ``["x", "z"]`` into axis indices.

    Raises:
        UsageError: An axis that is not x, y or z.
    """
    items = list(axes) if isinstance(axes, str) else list(axes)
    out = []
    for a in items:
        if a not in _AXES:
            raise UsageError(f"axis '{a}' is not one of x, y, z")
        out.append(_AXES[a])
    return tuple(out)


@dataclass
class Robot:
    """A fixed-base robot with ``nq == nv``.

    Attributes:
        name: Registry name.
        description: One line.
        model: Pinocchio model (dynamics only, no meshes parsed).
        urdf_path: URDF with meshes for visualisation.
        package_dirs: Directories that resolve ``package://`` URIs (ROS_PACKAGE_PATH for Rerun).
        q_default: Default configuration (rad / m).
        torque_limit: Symmetric torque bound per joint (N·m / N); ``inf`` when unbounded.
        frames: Aliases of frame names (e.g. ``{"ee": "panda_hand_tcp"}``).
        planar: For planar robots, the indices of the plane's axes (e.g. ``(0, 2)`` for x-z).
    """

    name: str
    description: str
    model: pin.Model
    urdf_path: str
    package_dirs: list[str] = field(default_factory=list)
    q_default: np.ndarray | None = None
    torque_limit: np.ndarray | None = None
    frames: dict[str, str] = field(default_factory=dict)
    planar: tuple[int, ...] | None = None

    def __post_init__(self) -> None:
        if self.model.nq != self.model.nv:
            nq, nv = self.model.nq, self.model.nv
            raise UsageError(f"robot '{self.name}': nq={nq} != nv={nv} is not supported")
        self.data = self.model.createData()
        self._frame_ids: dict[str, int] = {}
        if self.q_default is None:
            self.q_default = pin.neutral(self.model)
        if self.torque_limit is None:
            lim = np.asarray(self.model.effortLimit, dtype=float)
            self.torque_limit = np.where(lim > 0, lim, np.inf)

    # ------------------------------------------------------------------ sizes and limits
    @property
    def n(self) -> int:
        """Number of joints ``n = nq = nv``."""
        return int(self.model.nv)

    @property
    def q_lower(self) -> np.ndarray:
        """Lower joint position limits."""
        return np.asarray(self.model.lowerPositionLimit, dtype=float)

    @property
    def q_upper(self) -> np.ndarray:
        """Upper joint position limits."""
        return np.asarray(self.model.upperPositionLimit, dtype=float)

    def frame_id(self, name: str) -> int:
        """Frame index of a frame name or alias.

        Raises:
            UsageError: Unknown frame (message lists aliases and a few frame names).
        """
        cached = self._frame_ids.get(name)
        if cached is not None:
            return cached
        fid = self._lookup_frame(name)
        self._frame_ids[name] = fid
        return fid

    def _lookup_frame(self, name: str) -> int:
        real = self.frames.get(name, name)
        if not self.model.existFrame(real):
            valid = sorted(self.frames) + [f.name for f in self.model.frames][1:]
            raise UsageError(f"robot '{self.name}' has no frame '{name}' (valid: {', '.join(valid)})")
        matches = [i for i, f in enumerate(self.model.frames) if f.name == real]
        if len(matches) > 1:  # e.g. a joint frame and a body frame of the same name: prefer the body
            bodies = [i for i in matches if self.model.frames[i].type == pin.FrameType.BODY]
            return bodies[0] if bodies else matches[-1]
        return matches[0]

    # ------------------------------------------------------------------ dynamics
    def mass_matrix(self, q: np.ndarray) -> np.ndarray:
        """Joint-space inertia ``M(q)`` (symmetric, n x n) from CRBA."""
        M = pin.crba(self.model, self.data, q).copy()
        return 0.5 * (M + M.T)

    def bias(self, q: np.ndarray, v: np.ndarray) -> np.ndarray:
        """Coriolis, centrifugal and gravity torques ``b(q, v)`` (n,)."""
        return pin.nonLinearEffects(self.model, self.data, q, v).copy()

    def minv(self, q: np.ndarray) -> np.ndarray:
        """Inverse inertia ``M(q)^{-1}`` (symmetric)."""
        Mi = pin.computeMinverse(self.model, self.data, q).copy()
        return np.triu(Mi) + np.triu(Mi, 1).T

    def forward_dynamics(self, q: np.ndarray, v: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Joint accelerations ``q̈ = M^{-1}(u - b)`` via ABA."""
        return pin.aba(self.model, self.data, q, v, u).copy()

    def aba_derivatives(
        self, q: np.ndarray, v: np.ndarray, u: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """ABA and its partial derivatives.

        Returns:
            ``(a, da/dq, da/dv, da/du = M^{-1})``.
        """
        a = pin.aba(self.model, self.data, q, v, u).copy()
        dq, dv, Minv = pin.computeABADerivatives(self.model, self.data, q, v, u)
        Minv = np.array(Minv)
        Minv = np.triu(Minv) + np.triu(Minv, 1).T
        return a, np.array(dq), np.array(dv), Minv

    # ------------------------------------------------------------------ task maps
    def task_quantities(
        self, q: np.ndarray, v: np.ndarray, specs: list[TaskMapSpec]
    ) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
        """Value, Jacobian and drift of several task maps at one state (one kinematics pass).

        Args:
            q: Configuration (n,).
            v: Joint velocity (n,).
            specs: Task maps.

        Returns:
            For each spec ``(g(q), J(q), J̇(q, v) v)`` with shapes ``(n_i,), (n_i, n), (n_i,)``.
        """
        model, data = self.model, self.data
        need_frames = any(s.kind in ("frame", "orientation") for s in specs)
        if need_frames:
            pin.forwardKinematics(model, data, q, v, np.zeros(self.n))
            pin.computeJointJacobians(model, data, q)
            pin.updateFramePlacements(model, data)
        out = []
        for s in specs:
            if s.kind == "joint":
                idx = list(s.joints)
                J = np.zeros((len(idx), self.n))
                J[np.arange(len(idx)), idx] = 1.0
                out.append((np.asarray(q)[idx].copy(), J, np.zeros(len(idx))))
            elif s.kind == "frame":
                fid = self.frame_id(s.target)
                ax = list(s.axes)
                pos = data.oMf[fid].translation[ax].copy()
                J = pin.getFrameJacobian(model, data, fid, _LWA)[:3][ax].copy()
                acc = pin.getFrameClassicalAcceleration(model, data, fid, _LWA).linear[ax].copy()
                out.append((pos, J, acc))
            elif s.kind == "orientation":
                fid = self.frame_id(s.target)
                ax = list(s.axes)
                J_ang = pin.getFrameJacobian(model, data, fid, _LOCAL)[3:]
                omega = J_ang @ v
                alpha = pin.getFrameAcceleration(model, data, fid, _LOCAL).angular
                theta, J, drift = orientation_quantities(
                    s.reference_rotation(), data.oMf[fid].rotation, J_ang, omega, alpha
                )
                out.append((theta[ax].copy(), J[ax].copy(), drift[ax].copy()))
            elif s.kind == "com":
                ax = list(s.axes)
                pin.centerOfMass(model, data, q, v, np.zeros(self.n))
                com = data.com[0][ax].copy()
                acom = data.acom[0][ax].copy()
                J = pin.jacobianCenterOfMass(model, data, q)[ax].copy()
                out.append((com, J, acom))
            else:  # pragma: no cover - guarded by the task loader
                raise UsageError(f"unknown task map kind '{s.kind}' (valid: {', '.join(MAP_KINDS)})")
        return out

    def task_output_jacobians(
        self,
        q: np.ndarray,
        v: np.ndarray,
        specs: list[TaskMapSpec],
        quant: list[tuple[np.ndarray, np.ndarray, np.ndarray]] | None = None,
    ) -> list[np.ndarray]:
        """Analytic ``G = ∂h/∂x`` (S-3) of several task maps at one state, from one kinematics-derivatives pass.

        ``h(x) = [g(q); J(q) v]``, ``G = [[J, 0], [∂(J v)/∂q, J]]`` with ``∂(J v)/∂q`` from Pinocchio's
        ``computeForwardKinematicsDerivatives`` (no finite differences; :meth:`task_output_jacobian` is the
        finite-difference reference, they agree to about 1e-8, tested):

        * frame: ``∂ṗ/∂q = ∂v/∂q + ω × J_p`` (Pinocchio's ``LOCAL_WORLD_ALIGNED`` velocity derivative is that of the
          spatial velocity; the frame origin's velocity adds ``ω × J_p``);
        * orientation: ``θ̇ = Jlog3(θ) ω`` (LOCAL ``ω``), ``∂θ̇/∂q_j = (d Jlog3[∂θ/∂q_j]) ω + Jlog3 ∂ω/∂q_j``
          (:func:`jlog3_derivative`);
        * centre of mass: ``∂v_com/∂q`` (``getCenterOfMassVelocityDerivatives``);
        * joint coordinates: zero.

        Args:
            q: Configuration (n,).
            v: Joint velocity (n,).
            specs: Task maps.
            quant: :meth:`task_quantities` at ``(q, v)`` for ``specs`` if already computed.

        Returns:
            One ``(2 n_i, 2 n)`` matrix per spec.
        """
        model, data, n = self.model, self.data, self.n
        zero = np.zeros(n)
        if quant is None:
            quant = self.task_quantities(q, v, specs)
        if any(s.kind in ("frame", "orientation") for s in specs):
            pin.computeForwardKinematicsDerivatives(model, data, q, v, zero)
            pin.updateFramePlacements(model, data)
        out = []
        for s, (_, J, _) in zip(specs, quant, strict=True):
            ax = list(s.axes)
            if s.kind == "joint":
                dJv = np.zeros((len(s.joints), n))
            elif s.kind == "frame":
                fid = self.frame_id(s.target)
                dv_dq, _ = pin.getFrameVelocityDerivatives(model, data, fid, _LWA)
                J6 = pin.getFrameJacobian(model, data, fid, _LWA)
                omega = J6[3:] @ v
                dJv = (np.asarray(dv_dq)[:3] + _cross(omega, J6[:3]))[ax]
            elif s.kind == "orientation":
                fid = self.frame_id(s.target)
                dv_dq, _ = pin.getFrameVelocityDerivatives(model, data, fid, _LOCAL)
                J_ang = pin.getFrameJacobian(model, data, fid, _LOCAL)[3:]
                E = s.reference_rotation().T @ data.oMf[fid].rotation
                theta = np.asarray(pin.log3(E))
                Jl = pin.Jlog3(E)
                omega = J_ang @ v
                dtheta = Jl @ J_ang  # ∂θ/∂q (3, n)
                dJv = (jlog3_derivative(theta, dtheta, np.repeat(omega[:, None], n, 1)) + Jl @ np.asarray(dv_dq)[3:])[
                    ax
                ]
            elif s.kind == "com":
                pin.centerOfMass(model, data, q, v, zero)
                pin.computeForwardKinematicsDerivatives(model, data, q, v, zero)
                dJv = np.asarray(pin.getCenterOfMassVelocityDerivatives(model, data))[ax]
            else:  # pragma: no cover - guarded by the task loader
                raise UsageError(f"unknown task map kind '{s.kind}' (valid: {', '.join(MAP_KINDS)})")
            ni = J.shape[0]
            G = np.zeros((2 * ni, 2 * n))
            G[:ni, :n] = J
            G[ni:, :n] = dJv
            G[ni:, n:] = J
            out.append(G)
        return out

    def task_jacobians(self, q: np.ndarray, specs: list[TaskMapSpec]) -> list[np.ndarray]:
        """``J(q)`` of several task maps from one ``computeJointJacobians`` pass (no velocities, no drifts).

        The same Pinocchio calls on the same data as :meth:`task_quantities` gives its Jacobians (tested equal bit
        for bit); the finite differences of the linearisation call it ``2n`` times per stage.
        """
        model, data = self.model, self.data
        if any(s.kind in ("frame", "orientation") for s in specs):
            pin.computeJointJacobians(model, data, q)
            pin.updateFramePlacements(model, data)
        out = []
        for s in specs:
            ax = list(s.axes)
            if s.kind == "joint":
                idx = list(s.joints)
                J = np.zeros((len(idx), self.n))
                J[np.arange(len(idx)), idx] = 1.0
            elif s.kind == "frame":
                J = pin.getFrameJacobian(model, data, self.frame_id(s.target), _LWA)[:3][ax].copy()
            elif s.kind == "orientation":
                fid = self.frame_id(s.target)
                J_ang = pin.getFrameJacobian(model, data, fid, _LOCAL)[3:]
                J = (pin.Jlog3(s.reference_rotation().T @ data.oMf[fid].rotation) @ J_ang)[ax].copy()
            elif s.kind == "com":
                J = pin.jacobianCenterOfMass(model, data, q)[ax].copy()
            else:  # pragma: no cover - guarded by the task loader
                raise UsageError(f"unknown task map kind '{s.kind}' (valid: {', '.join(MAP_KINDS)})")
            out.append(J)
        return out

    def frame_rotation(self, q: np.ndarray, name: str) -> np.ndarray:
        """World orientation ``R`` (3, 3) of a frame (name or alias) at configuration ``q``."""
        fid = self.frame_id(name)
        pin.framesForwardKinematics(self.model, self.data, q)
        return self.data.oMf[fid].rotation.copy()

    def task_value(self, q: np.ndarray, spec: TaskMapSpec) -> np.ndarray:
        """``g(q)`` of one task map."""
        return self.task_quantities(q, np.zeros(self.n), [spec])[0][0]

    def task_jacobian(self, q: np.ndarray, spec: TaskMapSpec) -> np.ndarray:
        """``J(q)`` of one task map."""
        return self.task_quantities(q, np.zeros(self.n), [spec])[0][1]

    def task_output_jacobian(self, q: np.ndarray, v: np.ndarray, spec: TaskMapSpec) -> np.ndarray:
        """Jacobian ``G = ∂h/∂x`` of the task state ``h(x) = [g(q); J(q) v]`` (S-3).

        ``∂(J v)/∂q`` is taken by central differences of ``J(q) v`` along each joint (step 1e-6,
        agreement with the analytic derivative about 1e-8).

        Returns:
            ``(2 n_i, 2 n)`` matrix ``[[J, 0], [∂(Jv)/∂q, J]]``.
        """
        J = self.task_jacobian(q, spec)
        ni, n = J.shape
        dJv = np.zeros((ni, n))
        eps = 1e-6
        for j in range(n):
            e = np.zeros(n)
            e[j] = eps
            plus, minus = self.task_jacobian(q + e, spec) @ v, self.task_jacobian(q - e, spec) @ v
            dJv[:, j] = (plus - minus) / (2 * eps)
        G = np.zeros((2 * ni, 2 * n))
        G[:ni, :n] = J
        G[ni:, :n] = dJv
        G[ni:, n:] = J
        return G

    def ros_package_path(self) -> str:
        """Value for ``ROS_PACKAGE_PATH`` so that URDF ``package://`` URIs resolve."""
        return os.pathsep.join(self.package_dirs)
