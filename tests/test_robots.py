"""Conformance suite run against every built-in robot (``registry.names("robots")``).

At seeded random configurations within the joint limits it checks, by central finite differences,
every task-map kind (frame position and frame orientation for each of the robot's frame aliases, joint
coordinates, centre of mass):

- the Jacobian ``J = ∂g/∂q``;
- the drift ``J̇ q̇ = d/dt (J(q) q̇)`` at zero acceleration, i.e. the derivative of ``h ↦ J(q + h q̇) q̇``;
- the output Jacobian ``G = ∂h/∂x`` of (S-3), ``h(x) = [g(q); J(q) q̇]``;

plus ``nq == nv``, ``M`` symmetric positive definite, ``M^{-1}`` and ``forward_dynamics`` consistent with
``solve(M, u − b)``, and that ``hccbench list robots`` shows the built-in robots. The orientation map
``log3(R_refᵀ R(q))`` is also checked against a closed form (a single revolute joint rotates the frame about
its axis by exactly the joint angle), and the fixed-base robots built from free-flyer or reduced models
(so101, talos_upper) against their source URDFs.

Tolerances: central differences with step ``ε`` have truncation error ``O(ε²)`` and rounding error
``O(u/ε)`` (u ≈ 1e-16); with the steps below both are ≈ 1e-10 relative to the entry scale (measured max
2e-10 over all robots), so ``1e-7 · max(1, max|entry|)`` leaves three orders of margin while a wrong sign,
frame or factor 2 would be off by O(1).
"""

from __future__ import annotations

import json

import numpy as np
import pinocchio as pin
import pytest

from hccbench import cli, registry
from hccbench.robot import Robot, TaskMapSpec

ROBOTS = registry.names("robots")
N_CONFIGS = 3  # random states per robot
FD_STEP = 1e-6  # for ∂g/∂q (g is O(1) m or rad)
FD_STEP_X = 1e-5  # for the drift and G (second derivatives of g are involved)
RTOL = 1e-7  # relative to max(1, max |entry|)


@pytest.fixture(scope="module", params=ROBOTS)
def robot(request: pytest.FixtureRequest) -> Robot:
    return registry.load("robots", request.param)()


def random_states(robot: Robot, seed: int, count: int = N_CONFIGS) -> list[tuple[np.ndarray, np.ndarray]]:
    """Configurations uniform within the joint limits (clipped to ±π), velocities uniform in ±1."""
    rng = np.random.default_rng(seed)
    lo = np.maximum(robot.q_lower, -np.pi)
    hi = np.minimum(robot.q_upper, np.pi)
    swap = lo >= hi  # a joint range entirely outside ±π: use the raw limits
    lo, hi = np.where(swap, robot.q_lower, lo), np.where(swap, robot.q_upper, hi)
    return [(rng.uniform(lo, hi), rng.uniform(-1.0, 1.0, robot.n)) for _ in range(count)]


def reference_rotation(robot: Robot, q: np.ndarray, alias: str, seed: int) -> tuple[float, ...]:
    """``R_ref = R(q) exp(u)``, ``u`` seeded with ``‖u‖ ≤ 1.2`` rad (9 numbers, row-major).

    The rotation vector at ``q`` is then ``−u``: far from ``‖θ‖ = π``, where log3 is not differentiable and the
    finite differences below would not converge.
    """
    u = np.random.default_rng(seed).uniform(-0.7, 0.7, 3)
    R = robot.frame_rotation(q, alias) @ pin.exp3(u)
    return tuple(float(x) for x in R.ravel())


def task_specs(robot: Robot, q: np.ndarray) -> list[TaskMapSpec]:
    """Every task-map kind: each frame alias (position, orientation about ``q``), all joints, the centre of mass."""
    specs = [TaskMapSpec("frame", target=alias) for alias in sorted(robot.frames)]
    for k, alias in enumerate(sorted(robot.frames)):
        specs.append(TaskMapSpec("orientation", target=alias, reference=reference_rotation(robot, q, alias, k)))
    # a selection (z then x) with the reference at q itself: θ(q) = 0, the centre of the chart
    R = robot.frame_rotation(q, "ee")
    specs.append(TaskMapSpec("orientation", target="ee", axes=(2, 0), reference=tuple(R.ravel())))
    specs.append(TaskMapSpec("joint", joints=tuple(range(robot.n))))
    specs.append(TaskMapSpec("joint", joints=(robot.n - 1, 0)))  # a selection, out of order
    specs.append(TaskMapSpec("com"))
    specs.append(TaskMapSpec("com", axes=(2, 0)))
    return specs


def assert_close(actual: np.ndarray, expected: np.ndarray, what: str, rtol: float = RTOL) -> float:
    scale = max(1.0, float(np.abs(expected).max(initial=0.0)))
    err = float(np.abs(actual - expected).max(initial=0.0))
    assert err <= rtol * scale, f"{what}: max error {err:.3e} > {rtol:.0e} x scale {scale:.3g}"
    return err


def h_of_x(robot: Robot, x: np.ndarray, spec: TaskMapSpec) -> np.ndarray:
    """Task state ``[g(q); J(q) v]``."""
    n = robot.n
    return np.concatenate([robot.task_value(x[:n], spec), robot.task_jacobian(x[:n], spec) @ x[n:]])


def central_jacobian(f, x: np.ndarray, eps: float) -> np.ndarray:
    cols = []
    for e in np.eye(x.size):
        cols.append((f(x + eps * e) - f(x - eps * e)) / (2.0 * eps))
    return np.column_stack(cols)


def test_sizes_and_aliases(robot: Robot) -> None:
    assert robot.model.nq == robot.model.nv == robot.n
    assert robot.q_default.shape == (robot.n,)
    assert np.all(robot.q_default >= robot.q_lower - 1e-9) and np.all(robot.q_default <= robot.q_upper + 1e-9)
    assert "ee" in robot.frames
    for alias in robot.frames:
        robot.frame_id(alias)  # every alias resolves


def test_unknown_frame_names_valid_ones(robot: Robot) -> None:
    with pytest.raises(Exception, match="no frame 'no_such_frame'.*valid: .*ee") as exc:
        robot.frame_id("no_such_frame")
    assert "\n" not in str(exc.value)


def test_task_jacobians_fd(robot: Robot) -> None:
    for q, v in random_states(robot, seed=1):
        for spec in task_specs(robot, q):
            g, J, drift = robot.task_quantities(q, v, [spec])[0]
            assert g.shape == (spec.dim,) and J.shape == (spec.dim, robot.n) and drift.shape == (spec.dim,)
            J_fd = central_jacobian(lambda qq, s=spec: robot.task_value(qq, s), q, FD_STEP)
            assert_close(J, J_fd, f"{robot.name} {spec.label()} J")
            # the single-spec helpers agree with the batched pass
            assert_close(robot.task_jacobian(q, spec), J, "task_jacobian", rtol=1e-14)
            assert_close(robot.task_value(q, spec), g, "task_value", rtol=1e-14)
        # the Jacobian-only pass of the linearisation's finite differences: the same numbers, bit for bit
        specs = task_specs(robot, q)
        for spec, J in zip(specs, robot.task_jacobians(q, specs), strict=True):
            assert np.array_equal(J, robot.task_quantities(q, v, [spec])[0][1]), spec.label()


def test_task_drift_fd(robot: Robot) -> None:
    """``J̇ q̇`` = d/dh [J(q + h q̇) q̇] at h = 0 (zero joint acceleration)."""
    eps = FD_STEP_X
    for q, v in random_states(robot, seed=2):
        for spec in task_specs(robot, q):
            _, _, drift = robot.task_quantities(q, v, [spec])[0]
            plus = robot.task_jacobian(q + eps * v, spec) @ v
            minus = robot.task_jacobian(q - eps * v, spec) @ v
            fd = (plus - minus) / (2 * eps)
            assert_close(drift, fd, f"{robot.name} {spec.label()} drift")


def test_output_jacobian_fd(robot: Robot) -> None:
    """G of (S-3) against central differences of h(x) = [g(q); J(q) q̇] in x."""
    for q, v in random_states(robot, seed=3):
        x = np.concatenate([q, v])
        for spec in task_specs(robot, q):
            G = robot.task_output_jacobian(q, v, spec)
            assert G.shape == (2 * spec.dim, 2 * robot.n)
            G_fd = central_jacobian(lambda xx, s=spec: h_of_x(robot, xx, s), x, FD_STEP_X)
            assert_close(G, G_fd, f"{robot.name} {spec.label()} G")


def test_output_jacobians_analytic_equal_fd(robot: Robot) -> None:
    """The analytic G of every task-map kind (one kinematics-derivatives pass, used by the HCC linearisation)
    against central differences of h(x) and against the finite-difference ``task_output_jacobian``."""
    for q, v in random_states(robot, seed=6):
        x = np.concatenate([q, v])
        specs = task_specs(robot, q)
        for spec, G in zip(specs, robot.task_output_jacobians(q, v, specs), strict=True):
            assert G.shape == (2 * spec.dim, 2 * robot.n)
            G_fd = central_jacobian(lambda xx, s=spec: h_of_x(robot, xx, s), x, FD_STEP_X)
            assert_close(G, G_fd, f"{robot.name} {spec.label()} analytic G")
            assert_close(G, robot.task_output_jacobian(q, v, spec), f"{robot.name} {spec.label()} G vs FD block")


def test_output_jacobian_analytic_frames(robot: Robot) -> None:
    """The ∂(J q̇)/∂q block of G against Pinocchio's analytic velocity derivatives.

    In ``LOCAL_WORLD_ALIGNED`` Pinocchio's ``∂v/∂q`` is the derivative of the *spatial* velocity; the
    derivative of the frame origin's velocity ``J_p(q) q̇`` adds ``ω × J_p`` (ω the frame's angular
    velocity). This is an FD-free check of the finite-difference block used by ``task_output_jacobian``.
    """
    model, data = robot.model, robot.data
    for q, v in random_states(robot, seed=4, count=2):
        for alias in sorted(robot.frames):
            spec = TaskMapSpec("frame", target=alias)
            G = robot.task_output_jacobian(q, v, spec)
            fid = robot.frame_id(alias)
            pin.computeForwardKinematicsDerivatives(model, data, q, v, np.zeros(robot.n))
            pin.updateFramePlacements(model, data)
            dv_dq, _ = pin.getFrameVelocityDerivatives(model, data, fid, pin.LOCAL_WORLD_ALIGNED)
            J6 = pin.getFrameJacobian(model, data, fid, pin.LOCAL_WORLD_ALIGNED)
            omega = J6[3:] @ v
            dJv_dq = np.array(dv_dq)[:3] + np.cross(omega, J6[:3].T).T
            assert_close(G[3:, : robot.n], dJv_dq, f"{robot.name} {alias} d(Jv)/dq")


def test_mass_matrix_spd_and_dynamics(robot: Robot) -> None:
    rng = np.random.default_rng(5)
    for q, v in random_states(robot, seed=5):
        M = robot.mass_matrix(q)
        assert M.shape == (robot.n, robot.n)
        assert np.array_equal(M, M.T)
        assert np.linalg.eigvalsh(M).min() > 0
        assert_close(robot.minv(q), np.linalg.inv(M), f"{robot.name} Minv", rtol=1e-9)
        u = rng.uniform(-10, 10, robot.n)
        b = robot.bias(q, v)
        expected = np.linalg.solve(M, u - b)
        assert_close(robot.forward_dynamics(q, v, u), expected, f"{robot.name} forward dynamics", rtol=1e-9)
        a, _, _, Minv = robot.aba_derivatives(q, v, u)
        assert_close(a, expected, f"{robot.name} aba_derivatives a", rtol=1e-9)
        assert np.array_equal(Minv, Minv.T)
        assert_close(Minv, np.linalg.inv(M), f"{robot.name} aba_derivatives Minv", rtol=1e-9)
        # b(q, 0) is gravity only: the torque that holds the robot still
        zero = np.zeros(robot.n)
        hold = robot.forward_dynamics(q, zero, robot.bias(q, zero))
        assert_close(hold, zero, f"{robot.name} static hold", rtol=1e-9)


def test_aba_derivatives_fd(robot: Robot) -> None:
    """``∂q̈/∂q``, ``∂q̈/∂v`` of ``aba_derivatives`` against central differences of forward dynamics."""
    rng = np.random.default_rng(6)
    q, v = random_states(robot, seed=6, count=1)[0]
    u = rng.uniform(-10, 10, robot.n)
    _, a_q, a_v, _ = robot.aba_derivatives(q, v, u)
    fq = central_jacobian(lambda qq: robot.forward_dynamics(qq, v, u), q, FD_STEP)
    fv = central_jacobian(lambda vv: robot.forward_dynamics(q, vv, u), v, FD_STEP)
    assert_close(a_q, fq, f"{robot.name} da/dq", rtol=1e-6)
    assert_close(a_v, fv, f"{robot.name} da/dv", rtol=1e-6)


BUILTINS = ("dipc", "panda", "ur5", "z1", "so101", "talos_upper")


def test_list_robots_shows_builtins(capsys: pytest.CaptureFixture[str]) -> None:
    assert set(BUILTINS) <= set(ROBOTS)
    assert cli.main(["list", "robots", "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)
    listed = {r["name"]: r for r in rows}
    for name in BUILTINS:
        assert listed[name]["usable"] is True, listed[name]
        assert listed[name]["distribution"] == "hccbench-robots"
    assert cli.main(["list", "robots"]) == 0
    table = capsys.readouterr().out
    for name in BUILTINS:
        assert name in table


def test_arm_dofs() -> None:
    dofs = {name: registry.load("robots", name)().n for name in BUILTINS}
    assert dofs == {"dipc": 3, "panda": 7, "ur5": 6, "z1": 6, "so101": 6, "talos_upper": 18}


# ------------------------------------------------------------------------------ orientation: closed form
def test_orientation_of_a_single_joint_is_its_angle() -> None:
    """Rotating only joint 0 (about its axis a, fixed in the world) turns every frame by ``q_0`` about a.

    With ``R_ref = R(q)`` at the start, ``log3(R_refᵀ R(q + s e_0)) = s R_refᵀ a`` exactly (rotation about a
    world axis a, expressed in the reference frame's axes), and its Jacobian column 0 is ``R_refᵀ a``.
    """
    robot = registry.load("robots", "panda")()
    q = robot.q_default.copy()
    R0 = robot.frame_rotation(q, "ee")
    spec = TaskMapSpec("orientation", target="ee", reference=tuple(R0.ravel()))
    pin.computeJointJacobians(robot.model, robot.data, q)
    axis = pin.getJointJacobian(robot.model, robot.data, 1, pin.WORLD)[3:, 0]  # world axis of joint 0
    for s in (0.3, -0.7):
        dq = np.zeros(robot.n)
        dq[0] = s
        assert_close(robot.task_value(q + dq, spec), s * R0.T @ axis, "orientation closed form", rtol=1e-12)
    assert_close(robot.task_jacobian(q, spec)[:, 0], R0.T @ axis, "orientation Jacobian column", rtol=1e-12)
    assert np.abs(robot.task_value(q, spec)).max() < 1e-12


# ------------------------------------------------------------------------------ the new robots' models
def test_so101_is_the_urdf_with_servo_inertia() -> None:
    """so101: the URDF's 6 revolute joints (no free flyer), and ``M`` = URDF links + 0.028 kg·m² per joint."""
    from hccbench_robots.so101 import SERVO_ARMATURE

    robot = registry.load("robots", "so101")()
    bare = pin.buildModelFromUrdf(robot.urdf_path)
    assert robot.n == bare.nv == 6 and robot.model.nq == 6
    assert [robot.model.names[j] for j in range(1, 7)] == [bare.names[j] for j in range(1, 7)]
    q = robot.q_default
    M_bare = pin.crba(bare, bare.createData(), q)
    M_bare = np.triu(M_bare) + np.triu(M_bare, 1).T
    assert_close(robot.mass_matrix(q), M_bare + SERVO_ARMATURE * np.eye(6), "so101 M", rtol=1e-12)
    assert np.array_equal(robot.torque_limit, np.asarray(bare.effortLimit))


def test_talos_upper_locks_legs_and_grippers() -> None:
    """talos_upper: 18 joints (torso, arms, head), and the same gravity torques as the full model there.

    The full TALOS model (fixed base, legs and grippers at 0) and the reduced one agree on the kinematics of
    every remaining frame and on the gravity torques of the remaining joints (the locked bodies' inertias are
    merged, not dropped).
    """
    from hccbench_robots.talos_upper import locked_joints

    robot = registry.load("robots", "talos_upper")()
    names = list(robot.model.names[1:])
    assert robot.n == 18 and not any(n.startswith(("leg_", "gripper_")) for n in names)
    assert names[:2] == ["torso_1_joint", "torso_2_joint"] and names[-2:] == ["head_1_joint", "head_2_joint"]
    full = pin.buildModelFromUrdf(robot.urdf_path)
    assert len(locked_joints(full)) == 14
    q_full = pin.neutral(full)
    for j, name in enumerate(names):
        q_full[full.idx_qs[full.getJointId(name)]] = robot.q_default[j]
    fdata = full.createData()
    g_full = pin.computeGeneralizedGravity(full, fdata, q_full)
    idx = [full.idx_vs[full.getJointId(name)] for name in names]
    assert_close(robot.bias(robot.q_default, np.zeros(18)), g_full[idx], "talos gravity", rtol=1e-10)
    pin.framesForwardKinematics(full, fdata, q_full)
    for alias in ("left_hand", "right_hand", "head", "torso"):
        p_full = fdata.oMf[full.getFrameId(robot.frames[alias])].translation
        assert_close(robot.task_value(robot.q_default, TaskMapSpec("frame", alias)), p_full, alias, rtol=1e-12)
    # the arms mirror each other in the default posture (left hand at +y, right hand at -y)
    left = robot.task_value(robot.q_default, TaskMapSpec("frame", "left_hand"))
    right = robot.task_value(robot.q_default, TaskMapSpec("frame", "right_hand"))
    assert_close(left * np.array([1.0, -1.0, 1.0]), right, "mirror", rtol=1e-6)
