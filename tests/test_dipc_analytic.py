"""An independent Lagrangian model of the DIPC (docs/method.md section 8) against the Pinocchio model.

Model (derived by hand below; sympy is not installed): cart of mass ``m0 = 5`` kg on x; two uniform slender
rods of mass ``m1 = m2 = 1`` kg and length ``l1 = l2 = 1`` m, centre of mass at ``a_i = l_i/2``, inertia
``I_i = m_i l_i²/12`` about their centre; ``q = [x, θ1, θ2]`` with θ1 from the upward vertical, positive
toward +x (a rotation about +y), θ2 relative to link 1; gravity ``g = 9.81`` m/s² along −z.

Centres of mass (x, z), with ``s1 = sin θ1``, ``c12 = cos(θ1 + θ2)`` etc.::

    p1 = (x + a1 s1,            a1 c1)
    p2 = (x + l1 s1 + a2 s12,   l1 c1 + a2 c12)

Kinetic energy ``T = ½ m0 ẋ² + Σ_i (½ m_i |ṗ_i|² + ½ I_i ω_i²)`` with ``ω1 = θ̇1``, ``ω2 = θ̇1 + θ̇2`` gives
``T = ½ q̇ᵀ M(q) q̇``::

    M11 = m0 + m1 + m2
    M12 = (m1 a1 + m2 l1) c1 + m2 a2 c12          M13 = m2 a2 c12
    M22 = m1 a1² + I1 + m2 (l1² + a2² + 2 l1 a2 c2) + I2
    M23 = m2 (a2² + l1 a2 c2) + I2                 M33 = m2 a2² + I2

Potential ``V = g ((m1 a1 + m2 l1) c1 + m2 a2 c12)``. Lagrange's equations ``M q̈ + b = u`` with
``b = c(q, q̇) + ∂V/∂q`` (Coriolis/centrifugal terms from the Christoffel symbols of M; the cart-velocity
terms cancel)::

    c_x  = −(m1 a1 + m2 l1) s1 θ̇1² − m2 a2 s12 (θ̇1 + θ̇2)²
    c_θ1 = −m2 l1 a2 s2 (2 θ̇1 θ̇2 + θ̇2²)
    c_θ2 =  m2 l1 a2 s2 θ̇1²
    ∂V/∂q = [0, −g ((m1 a1 + m2 l1) s1 + m2 a2 s12), −g m2 a2 s12]

End effector (docs/method.md section 8): ``(x + l1 s1 + l2 s12, l1 c1 + l2 c12)``.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from hccbench import registry
from hccbench.robot import Robot, TaskMapSpec
from hccbench.sim import Plant

M0, M1, M2 = 5.0, 1.0, 1.0  # kg
L1, L2 = 1.0, 1.0  # m
A1, A2 = L1 / 2, L2 / 2  # m, centre of mass along each rod
I1, I2 = M1 * L1**2 / 12, M2 * L2**2 / 12  # kg m², about the centre of mass
G = 9.81  # m/s²
TOL = 1e-9


@pytest.fixture(scope="module")
def dipc() -> Robot:
    return registry.load("robots", "dipc")()


def mass_matrix(q: np.ndarray) -> np.ndarray:
    """Analytic ``M(q)`` (module docstring)."""
    _, t1, t2 = q
    c1, c2, c12 = np.cos(t1), np.cos(t2), np.cos(t1 + t2)
    m11 = M0 + M1 + M2
    m12 = (M1 * A1 + M2 * L1) * c1 + M2 * A2 * c12
    m13 = M2 * A2 * c12
    m22 = M1 * A1**2 + I1 + M2 * (L1**2 + A2**2 + 2 * L1 * A2 * c2) + I2
    m23 = M2 * (A2**2 + L1 * A2 * c2) + I2
    m33 = M2 * A2**2 + I2
    return np.array([[m11, m12, m13], [m12, m22, m23], [m13, m23, m33]])


def mass_matrix_derivatives(q: np.ndarray) -> np.ndarray:
    """``∂M/∂q_k`` for k = x, θ1, θ2 (3, 3, 3), by hand."""
    _, t1, t2 = q
    s1, s2, s12 = np.sin(t1), np.sin(t2), np.sin(t1 + t2)
    d = np.zeros((3, 3, 3))
    # ∂/∂θ1: only the cart couplings depend on θ1
    d[1, 0, 1] = d[1, 1, 0] = -(M1 * A1 + M2 * L1) * s1 - M2 * A2 * s12
    d[1, 0, 2] = d[1, 2, 0] = -M2 * A2 * s12
    # ∂/∂θ2
    d[2, 0, 1] = d[2, 1, 0] = -M2 * A2 * s12
    d[2, 0, 2] = d[2, 2, 0] = -M2 * A2 * s12
    d[2, 1, 1] = -2 * M2 * L1 * A2 * s2
    d[2, 1, 2] = d[2, 2, 1] = -M2 * L1 * A2 * s2
    return d


def gravity(q: np.ndarray) -> np.ndarray:
    """``∂V/∂q``."""
    _, t1, t2 = q
    s1, s12 = np.sin(t1), np.sin(t1 + t2)
    return np.array([0.0, -G * ((M1 * A1 + M2 * L1) * s1 + M2 * A2 * s12), -G * M2 * A2 * s12])


def coriolis(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Closed-form Coriolis/centrifugal torques ``c(q, q̇)`` (module docstring)."""
    _, t1, t2 = q
    _, w1, w2 = v
    s1, s2, s12 = np.sin(t1), np.sin(t2), np.sin(t1 + t2)
    cx = -(M1 * A1 + M2 * L1) * s1 * w1**2 - M2 * A2 * s12 * (w1 + w2) ** 2
    c1 = -M2 * L1 * A2 * s2 * (2 * w1 * w2 + w2**2)
    c2 = M2 * L1 * A2 * s2 * w1**2
    return np.array([cx, c1, c2])


def coriolis_christoffel(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """``c_i = Σ_jk Γ_ijk q̇_j q̇_k``, ``Γ_ijk = ½(∂_k M_ij + ∂_j M_ik − ∂_i M_jk)`` (second derivation)."""
    d = mass_matrix_derivatives(q)  # d[k, i, j] = ∂M_ij/∂q_k
    gamma = 0.5 * (np.einsum("kij->ijk", d) + np.einsum("jik->ijk", d) - d)
    return np.einsum("ijk,j,k->i", gamma, v, v)


def bias(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    return coriolis(q, v) + gravity(q)


def forward_dynamics(q: np.ndarray, v: np.ndarray, u: np.ndarray) -> np.ndarray:
    return np.linalg.solve(mass_matrix(q), u - bias(q, v))


def energy(x: np.ndarray) -> float:
    """``T + V`` (J), the cart at height 0."""
    q, v = x[:3], x[3:]
    _, t1, t2 = q
    V = G * ((M1 * A1 + M2 * L1) * np.cos(t1) + M2 * A2 * np.cos(t1 + t2))
    return float(0.5 * v @ mass_matrix(q) @ v + V)


def ee_position(q: np.ndarray) -> np.ndarray:
    x, t1, t2 = q
    return np.array([x + L1 * np.sin(t1) + L2 * np.sin(t1 + t2), L1 * np.cos(t1) + L2 * np.cos(t1 + t2)])


def random_states(seed: int, count: int = 20) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(count):
        q = np.array([rng.uniform(-3, 3), rng.uniform(-np.pi, np.pi), rng.uniform(-np.pi, np.pi)])
        out.append((q, rng.uniform(-3, 3, 3), rng.uniform(-50, 50, 3)))
    return out


# ------------------------------------------------------------------------------------ the test's own model
def test_hand_derivation_is_self_consistent() -> None:
    """The hand-derived ∂M/∂q matches central differences of M, and the two Coriolis forms agree."""
    for q, v, _ in random_states(0, 5):
        eps = 1e-6
        fd = np.stack([(mass_matrix(q + eps * e) - mass_matrix(q - eps * e)) / (2 * eps) for e in np.eye(3)])
        assert np.abs(fd - mass_matrix_derivatives(q)).max() < 1e-8
        assert np.abs(coriolis(q, v) - coriolis_christoffel(q, v)).max() < 1e-12
        # ∂V/∂q by central differences of V
        rest = np.zeros(3)
        gfd = np.array(
            [(energy(np.r_[q + eps * e, rest]) - energy(np.r_[q - eps * e, rest])) / (2 * eps) for e in np.eye(3)]
        )
        assert np.abs(gfd - gravity(q)).max() < 1e-7


# ------------------------------------------------------------------------------------ against Pinocchio
def test_mass_matrix_matches(dipc: Robot) -> None:
    for q, _, _ in random_states(1):
        assert np.abs(dipc.mass_matrix(q) - mass_matrix(q)).max() < TOL


def test_bias_matches(dipc: Robot) -> None:
    for q, v, _ in random_states(2):
        assert np.abs(dipc.bias(q, v) - bias(q, v)).max() < TOL
        assert np.abs(dipc.bias(q, np.zeros(3)) - gravity(q)).max() < TOL


def test_forward_dynamics_matches(dipc: Robot) -> None:
    for q, v, u in random_states(3):
        assert np.abs(dipc.forward_dynamics(q, v, u) - forward_dynamics(q, v, u)).max() < TOL


def test_ee_position_matches(dipc: Robot) -> None:
    spec = TaskMapSpec("frame", target="ee", axes=(0, 2))
    for q, _, _ in random_states(4):
        assert np.abs(dipc.task_value(q, spec) - ee_position(q)).max() < TOL
    # the paper's initial configuration puts the EE at (1.366, 1.366) m
    q0 = np.array([0.0, 1.0472, -0.5236])
    assert np.allclose(ee_position(q0), [1.366, 1.366], atol=1e-3)
    assert np.allclose(dipc.task_value(q0, spec), ee_position(q0), atol=TOL)
    # the EE never leaves the x-z plane
    assert abs(dipc.task_value(q0, TaskMapSpec("frame", target="ee", axes=(1,)))[0]) < TOL


# ------------------------------------------------------------------------------------ the discrete plant
DT = 1.0 / 30.0  # s: 30 intervals = 1 s
X0 = np.array([0.0, 1.0472, -0.5236, 0.0, 0.0, 0.0])  # the paper's q0, at rest: both links fall
SUBSTEPS = (4, 16, 64)
# Stated bound: the max |E(t) − E(0)| over 1 s is at most 500 J/s times the substep h. Semi-implicit
# Euler is symplectic and first order, so the energy error stays bounded and scales with h; measured
# 3.33 J (h = 1/120 s, 400 J/s · h), 0.78 J, 0.19 J, against E(0) = 11.6 J.
DRIFT_PER_SUBSTEP = 500.0  # J/s


def simulate(dipc: Robot, substeps: int) -> np.ndarray:
    plant = Plant(dipc, DT, substeps)
    X = [X0.copy()]
    for _ in range(30):
        X.append(plant.step(X[-1], np.zeros(3)))
    return np.array(X)


def test_energy_drift_shrinks_with_substep(dipc: Robot) -> None:
    drifts = []
    e0 = energy(X0)
    for sub in SUBSTEPS:
        X = simulate(dipc, sub)
        drift = max(abs(energy(x) - e0) for x in X)
        h = DT / sub
        bound = DRIFT_PER_SUBSTEP * h
        assert drift <= bound, f"substeps {sub}: drift {drift:.3g} J > {bound:.3g} J"
        drifts.append(drift)
    # strictly decreasing, and at first order (a 4x smaller substep cuts the drift about 4x)
    assert drifts[0] > drifts[1] > drifts[2]
    assert drifts[0] / drifts[1] > 3.0 and drifts[1] / drifts[2] > 3.0
    assert drifts[2] < 0.02 * e0


def test_plant_converges_to_analytic_ode(dipc: Robot) -> None:
    """The discrete plant approaches the exact solution of the hand-derived ODE at first order in h.

    Measured max state error at t = 1 s: 0.97, 0.24, 0.061 for 4, 16, 64 substeps (≈ 116 h); stated
    bound 150 h.
    """

    def rhs(_t: float, x: np.ndarray) -> np.ndarray:
        return np.concatenate([x[3:], forward_dynamics(x[:3], x[3:], np.zeros(3))])

    ref = solve_ivp(rhs, (0.0, 30 * DT), X0, method="DOP853", rtol=1e-11, atol=1e-11).y[:, -1]
    errs = [np.abs(simulate(dipc, sub)[-1] - ref).max() for sub in SUBSTEPS]
    assert errs[0] > errs[1] > errs[2]
    assert errs[0] / errs[2] > 10.0  # 16x smaller h
    for sub, err in zip(SUBSTEPS, errs):
        assert err <= 150.0 * DT / sub, f"substeps {sub}: error {err:.3g} > {150.0 * DT / sub:.3g}"
