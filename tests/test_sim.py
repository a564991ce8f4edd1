"""The simulator: exact Jacobians of the plant F, Monte-Carlo statistics, divergence, common random numbers.

1. ``Plant.step_jacobians`` (chain rule with ``computeABADerivatives``) against central differences of
   ``Plant.step`` on every built-in robot.
2. Monte Carlo on a *linear* plant (tests/fixtures/linear2.urdf: two horizontal prismatic joints,
   constant ``M``, ``b = 0``, so F is exactly linear) under a fixed affine state feedback
   ``u = K x + u_ff``: the sample mean and covariance at every stage match the exact recursion

       μ⁺ = A_cl μ + B u_ff,   Σ⁺ = A_cl Σ A_clᵀ + C W Cᵀ,   A_cl = A + B K,

   with ``A, B`` derived by hand (below) and ``C`` per noise model and mode (position: ``s [I; 0]``;
   actuator: ``s B``, exact here because F is linear in u), within confidence bounds computed from the
   exact covariance (a χ² bound on the whitened mean; χ² bounds on the whitened sample variances and the
   Wishart likelihood-ratio statistic for the whole covariance), Bonferroni-corrected over stages. The bounds
   have power: the other reading, the other model, and W off by 10 % are rejected.
   The last-step noise floor of a task is checked against the one-step Monte-Carlo covariance on a
   nonlinear arm, and friction and the one-step actuation delay against their definitions.
3. Divergence: a policy that blows one sample up flags it, does not crash, and leaves the others bitwise
   unchanged.
4. ``NoiseBank``: same seed, same draws; two controllers of one comparison see the same ``X0`` and noise.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest
from scipy import stats

from hccbench import registry
from hccbench.robot import Robot, TaskMapSpec
from hccbench.sim import (
    DIVERGENCE_BOUND,
    BatchPolicy,
    NoiseBank,
    Plant,
    initial_states,
    last_step_floor,
    linearize,
    noise_inputs,
    psd_factor,
    rollout,
)

FIXTURES = Path(__file__).parent / "fixtures"


# ---------------------------------------------------------------------------------- 1. exact Jacobians
FD_STEP = 1e-5
JAC_RTOL = 1e-6  # relative to the largest entry of the matrix; measured ≤ 1e-9 (see report)


@pytest.fixture(scope="module", params=registry.names("robots"))
def robot(request: pytest.FixtureRequest) -> Robot:
    return registry.load("robots", request.param)()


def _fd_jacobians(plant: Plant, x: np.ndarray, u: np.ndarray, eps: float) -> tuple[np.ndarray, np.ndarray]:
    A = np.column_stack([(plant.step(x + eps * e, u) - plant.step(x - eps * e, u)) / (2 * eps) for e in np.eye(x.size)])
    B = np.column_stack([(plant.step(x, u + eps * e) - plant.step(x, u - eps * e)) / (2 * eps) for e in np.eye(u.size)])
    return A, B


def _rel_err(actual: np.ndarray, expected: np.ndarray) -> float:
    return float(np.abs(actual - expected).max() / np.abs(expected).max())


def test_step_jacobians_match_finite_differences(robot: Robot) -> None:
    rng = np.random.default_rng(11)
    lo, hi = np.maximum(robot.q_lower, -np.pi), np.minimum(robot.q_upper, np.pi)
    friction = rng.uniform(0.1, 2.0, robot.n)  # N·m·s/rad: the mismatch plant's viscous friction
    for substeps, D in ((1, None), (4, None), (4, friction)):
        plant = Plant(robot, dt=0.033, substeps=substeps, friction=D)
        for _ in range(2):
            q, v = rng.uniform(lo, hi), rng.uniform(-1, 1, robot.n)
            u = robot.bias(q, np.zeros(robot.n)) + rng.uniform(-5, 5, robot.n)  # near gravity compensation
            x = np.concatenate([q, v])
            F, A, B = plant.step_jacobians(x, u)
            np.testing.assert_allclose(F, plant.step(x, u), rtol=0, atol=1e-12)
            A_fd, B_fd = _fd_jacobians(plant, x, u, FD_STEP)
            assert _rel_err(A, A_fd) < JAC_RTOL, (robot.name, substeps, D is None, _rel_err(A, A_fd))
            assert _rel_err(B, B_fd) < JAC_RTOL, (robot.name, substeps, D is None, _rel_err(B, B_fd))


def test_linearize_stacks_step_jacobians(robot: Robot) -> None:
    plant = Plant(robot, dt=0.02)
    rng = np.random.default_rng(12)
    x0 = np.concatenate([robot.q_default, np.zeros(robot.n)])
    X = x0 + 0.01 * rng.standard_normal((4, 2 * robot.n))
    U = rng.uniform(-1, 1, (3, robot.n))
    A, B = linearize(plant, X, U)
    assert A.shape == (3, 2 * robot.n, 2 * robot.n) and B.shape == (3, 2 * robot.n, robot.n)
    for k in range(3):
        _, Ak, Bk = plant.step_jacobians(X[k], U[k])
        assert np.array_equal(A[k], Ak) and np.array_equal(B[k], Bk)


def test_noise_input_matrix() -> None:
    robot = linear_robot()
    n = robot.n
    for mode, scale in (("intensity", np.sqrt(0.04)), ("per-step", 1.0)):
        C = Plant(robot, dt=0.04, W=np.eye(n), noise_mode=mode).C
        assert np.allclose(C, np.vstack([scale * np.eye(n), np.zeros((n, n))]), atol=1e-15)
    # actuator model: C_τ = s B_τ per stage, s = 1/√Δt (intensity) or 1; no constant C
    X = np.zeros((4, 2 * n))
    U = np.ones((3, n))
    for mode, scale in (("intensity", 1.0 / np.sqrt(0.04)), ("per-step", 1.0)):
        plant = Plant(robot, dt=0.04, W=np.eye(n), noise_mode=mode, noise_model="actuator")
        Cs = noise_inputs(plant, X, U)
        _, B = linearize(plant, X, U)
        assert Cs.shape == (3, 2 * n, n) and np.array_equal(Cs, scale * B)
        with pytest.raises(ValueError, match="per-stage"):
            _ = plant.C
    pos = Plant(robot, dt=0.04, W=np.eye(n))
    assert np.array_equal(noise_inputs(pos, X, U), np.broadcast_to(pos.C, (3, 2 * n, n)))
    for bad in ({"noise_model": "torque"}, {"noise_mode": "per-second"}, {"delay": 2}):
        with pytest.raises(ValueError):
            Plant(robot, dt=0.04, **bad)


# ---------------------------------------------------------------------------------- 2. linear Monte Carlo
MASSES = (2.0, 1.0)  # kg, slider 1 and 2 of linear2.urdf
COS45 = np.sqrt(0.5)
DT, SUBSTEPS, HORIZON, SAMPLES = 0.05, 4, 20, 4000
Q_MEAN = np.array([0.5, -0.3])  # m
Q_COV = np.array([[0.05, 0.01], [0.01, 0.02]])  # m²
W = np.array([[0.2, 0.05], [0.05, 0.1]])  # m²/s (intensity) or m² per step (per-step)
W_ACT = np.array([[40.0, 10.0], [10.0, 20.0]])  # actuator model: N²·s (intensity) or N² per step (per-step)
K = np.array([[-30.0, 4.0, -12.0, 1.0], [2.0, -15.0, 0.5, -6.0]])  # N/m, N·s/m: u = K x + u_ff
U_FF = np.array([1.5, -0.5])  # N
ALPHA = 1e-3  # family-wise false-alarm probability of each statistical test over all stages


def linear_robot() -> Robot:
    path = str(FIXTURES / "linear2.urdf")
    model = pin.buildModelFromUrdf(path)
    return Robot(name="linear2", description="linear test plant", model=model, urdf_path=path, frames={"ee": "ee"})


def exact_AB() -> tuple[np.ndarray, np.ndarray]:
    """Hand-derived F(x, u) = A x + B u of ``n_sub`` substeps ``v ← v + h M⁻¹u; q ← q + h v``.

    One substep: ``x' = Φ x + Γ u`` with ``Φ = [[I, hI], [0, I]]``, ``Γ = [h² M⁻¹; h M⁻¹]``; hence
    ``A = Φ^{n_sub}``, ``B = Σ_{j<n_sub} Φ^j Γ``.
    """
    m1, m2 = MASSES
    M = np.array([[m1 + m2, m2 * COS45], [m2 * COS45, m2]])
    Minv = np.linalg.inv(M)
    h = DT / SUBSTEPS
    eye, zero = np.eye(2), np.zeros((2, 2))
    Phi = np.block([[eye, h * eye], [zero, eye]])
    Gam = np.vstack([h * h * Minv, h * Minv])
    A = np.linalg.matrix_power(Phi, SUBSTEPS)
    B = sum(np.linalg.matrix_power(Phi, j) @ Gam for j in range(SUBSTEPS))
    return A, B


def exact_moments(
    mode: str, W_model: np.ndarray | None = None, model: str = "position"
) -> tuple[np.ndarray, np.ndarray]:
    """Exact mean (N+1, 4) and covariance (N+1, 4, 4) of the closed loop.

    Position noise: ``C = s [I; 0]``, ``s = √Δt`` or 1; actuator noise ``x⁺ = A x + B (u + s W^{1/2} ξ)``:
    ``C = s B``, ``s = 1/√Δt`` or 1 (intensity or per-step).
    """
    A, B = exact_AB()
    W_model = (W if model == "position" else W_ACT) if W_model is None else W_model
    if model == "position":
        C = np.vstack([(np.sqrt(DT) if mode == "intensity" else 1.0) * np.eye(2), np.zeros((2, 2))])
    else:
        C = (1.0 / np.sqrt(DT) if mode == "intensity" else 1.0) * B
    Acl = A + B @ K
    mu = [np.concatenate([Q_MEAN, np.zeros(2)])]
    cov = [np.block([[Q_COV, np.zeros((2, 2))], [np.zeros((2, 2)), np.zeros((2, 2))]])]
    for _ in range(HORIZON):
        mu.append(Acl @ mu[-1] + B @ U_FF)
        cov.append(Acl @ cov[-1] @ Acl.T + C @ W_model @ C.T)
    return np.array(mu), np.array(cov)


class AffinePolicy(BatchPolicy):
    """``u = K x + u_ff`` for every sample."""

    def __init__(self, gain: np.ndarray, ff: np.ndarray):
        self.gain, self.ff = gain, ff

    def act(self, k: int, X: np.ndarray) -> np.ndarray:
        return X @ self.gain.T + self.ff


def test_linear_plant_is_exactly_linear() -> None:
    plant = Plant(linear_robot(), DT, SUBSTEPS)
    A, B = exact_AB()
    rng = np.random.default_rng(0)
    for _ in range(5):
        x, u = rng.standard_normal(4) * 3, rng.standard_normal(2) * 10
        F, A_code, B_code = plant.step_jacobians(x, u)
        np.testing.assert_allclose(F, A @ x + B @ u, rtol=0, atol=1e-12)
        np.testing.assert_allclose(A_code, A, rtol=0, atol=1e-12)
        np.testing.assert_allclose(B_code, B, rtol=0, atol=1e-12)


def mc_statistics(X: np.ndarray, mu: np.ndarray, cov: np.ndarray) -> dict[str, np.ndarray]:
    """Per stage τ = 1..N: whitened mean and covariance test statistics.

    With ``Σ = L Lᵀ`` (exact) and ``y = L⁻¹ x``: ``S ‖ȳ − L⁻¹μ‖² ~ χ²_d``; ``(S−1) Σ̂_w,jj ~ χ²_{S−1}``;
    ``(S−1)(tr Σ̂_w − log det Σ̂_w − d)`` is the Wishart likelihood-ratio statistic, ~ χ²_{d(d+1)/2}
    for large S.
    """
    S, _, d = X.shape
    out: dict[str, list] = {"mean": [], "var": [], "lrt": [], "z": []}
    for k in range(1, X.shape[1]):
        L = np.linalg.cholesky(cov[k])
        Y = np.linalg.solve(L, (X[:, k] - mu[k]).T).T  # whitened deviations from the exact mean
        ybar = Y.mean(axis=0)
        Sw = np.cov(Y, rowvar=False)
        out["mean"].append(S * ybar @ ybar)
        out["var"].append((S - 1) * np.diag(Sw))
        out["lrt"].append((S - 1) * (np.trace(Sw) - np.linalg.slogdet(Sw)[1] - d))
        se = np.sqrt(np.diag(cov[k]) / S)
        out["z"].append((X[:, k].mean(axis=0) - mu[k]) / se)
    return {k: np.array(v) for k, v in out.items()}


def check_statistics(st: dict[str, np.ndarray], S: int, d: int, alpha: float = ALPHA) -> list[str]:
    """Failed bounds (empty if every stage passes); α is split over stages and tests (Bonferroni)."""
    stages = st["mean"].shape[0]
    a = alpha / (3 * stages)
    fails = []
    mean_max = stats.chi2.ppf(1 - a, d)
    var_lo, var_hi = stats.chi2.ppf(a / (2 * d), S - 1), stats.chi2.ppf(1 - a / (2 * d), S - 1)
    lrt_max = stats.chi2.ppf(1 - a, d * (d + 1) // 2)
    for k in range(stages):
        if st["mean"][k] > mean_max:
            fails.append(f"stage {k + 1}: mean statistic {st['mean'][k]:.2f} > {mean_max:.2f}")
        if np.any(st["var"][k] < var_lo) or np.any(st["var"][k] > var_hi):
            fails.append(f"stage {k + 1}: whitened variances {st['var'][k] / (S - 1)} outside bounds")
        if st["lrt"][k] > lrt_max:
            fails.append(f"stage {k + 1}: covariance LRT {st['lrt'][k]:.2f} > {lrt_max:.2f}")
    return fails


@pytest.fixture(
    scope="module",
    params=[("position", "intensity"), ("position", "per-step"), ("actuator", "intensity"), ("actuator", "per-step")],
    ids=lambda p: "-".join(p),
)
def linear_mc(request: pytest.FixtureRequest) -> tuple[str, str, np.ndarray]:
    model, mode = request.param
    Wm = W if model == "position" else W_ACT
    plant = Plant(linear_robot(), DT, SUBSTEPS, W=Wm, noise_mode=mode, noise_model=model)
    bank = NoiseBank.draw(seed=2024, samples=SAMPLES, horizon=HORIZON, r0=2, nw=2)
    X0 = initial_states(Q_MEAN, Q_COV, bank)
    ro = rollout(plant, AffinePolicy(K, U_FF), X0, bank, HORIZON)
    assert not ro.diverged.any()
    return model, mode, ro.X


def test_monte_carlo_matches_exact_moments(linear_mc: tuple[str, str, np.ndarray]) -> None:
    model, mode, X = linear_mc
    mu, cov = exact_moments(mode, model=model)
    # τ = 0: q0 ~ N(μ, Σ_q0) and q̇0 = 0 exactly
    assert np.all(X[:, 0, 2:] == 0.0)
    st = mc_statistics(X, mu, cov)
    fails = check_statistics(st, SAMPLES, 4)
    assert not fails, f"{model} {mode}: " + "; ".join(fails)
    # per-component 99 % normal intervals for the mean: report coverage (correlated across stages)
    coverage = float(np.mean(np.abs(st["z"]) < stats.norm.ppf(0.995)))
    assert coverage > 0.9, coverage


def test_monte_carlo_rejects_wrong_model(linear_mc: tuple[str, str, np.ndarray]) -> None:
    """The bounds have power: the other noise reading, the other noise model, or W off by 10 %, is rejected."""
    model, mode, X = linear_mc
    other = "per-step" if mode == "intensity" else "intensity"
    mu, cov = exact_moments(other, model=model)
    assert check_statistics(mc_statistics(X, mu, cov), SAMPLES, 4)
    Wm = W if model == "position" else W_ACT
    mu, cov = exact_moments(mode, W_model=1.10 * Wm, model=model)
    assert check_statistics(mc_statistics(X, mu, cov), SAMPLES, 4), "10 % more W not detected"
    mu, cov = exact_moments(mode, W_model=0.90 * Wm, model=model)
    assert check_statistics(mc_statistics(X, mu, cov), SAMPLES, 4), "10 % less W not detected"
    # the same W read by the other model (position noise of intensity W_ACT, or vice versa)
    other_model = "actuator" if model == "position" else "position"
    mu, cov = exact_moments(mode, W_model=Wm, model=other_model)
    assert check_statistics(mc_statistics(X, mu, cov), SAMPLES, 4)
    # a wrong mean (feedforward ignored) is rejected too
    mu, cov = exact_moments(mode, model=model)
    A, B = exact_AB()
    Acl = A + B @ K
    mu_wrong = [mu[0]]
    for _ in range(HORIZON):
        mu_wrong.append(Acl @ mu_wrong[-1])
    st = mc_statistics(X, np.array(mu_wrong), cov)
    assert st["mean"].max() > stats.chi2.ppf(1 - ALPHA / (3 * HORIZON), 4)


# ---------------------------------------------------------------------------------- 3. divergence
class BlowUpPolicy(AffinePolicy):
    """Affine feedback, except sample ``bad_big`` gets a huge torque from stage 5 and ``bad_nan`` NaN at 8."""

    def __init__(self, gain: np.ndarray, ff: np.ndarray, bad_big: int, bad_nan: int):
        super().__init__(gain, ff)
        self.bad_big, self.bad_nan = bad_big, bad_nan

    def act(self, k: int, X: np.ndarray) -> np.ndarray:
        U = super().act(k, X)
        if k >= 5:
            U[self.bad_big] = 1e12
        if k == 8:
            U[self.bad_nan] = np.nan
        return U


def test_divergence_is_flagged_and_isolated() -> None:
    plant = Plant(linear_robot(), DT, SUBSTEPS, W=W)
    bank = NoiseBank.draw(seed=5, samples=10, horizon=HORIZON, r0=2, nw=2)
    X0 = initial_states(Q_MEAN, Q_COV, bank)
    clean = rollout(plant, AffinePolicy(K, U_FF), X0, bank, HORIZON)
    bad = rollout(plant, BlowUpPolicy(K, U_FF, bad_big=3, bad_nan=7), X0, bank, HORIZON)
    assert not clean.diverged.any()
    assert np.flatnonzero(bad.diverged).tolist() == [3, 7]
    ok = ~bad.diverged
    assert np.array_equal(bad.X[ok], clean.X[ok]) and np.array_equal(bad.U[ok], clean.U[ok])
    assert np.all(np.isfinite(bad.X))
    assert np.abs(bad.X).max() <= DIVERGENCE_BOUND
    # diverged runs are frozen at their last accepted state and get zero torque afterwards
    assert np.array_equal(bad.X[3, 5:], np.broadcast_to(bad.X[3, 5], bad.X[3, 5:].shape))
    assert np.array_equal(bad.X[7, 8:], np.broadcast_to(bad.X[7, 8], bad.X[7, 8:].shape))
    assert np.array_equal(bad.X[3, :6], clean.X[3, :6])  # identical until the blow-up
    assert np.all(bad.U[3, 6:] == 0.0) and np.all(bad.U[7, 9:] == 0.0)


# ---------------------------------------------------------------------------------- 4. common random numbers
def test_noise_bank_reproducible() -> None:
    a = NoiseBank.draw(seed=7, samples=5, horizon=4, r0=3, nw=2)
    b = NoiseBank.draw(seed=7, samples=5, horizon=4, r0=3, nw=2)
    c = NoiseBank.draw(seed=8, samples=5, horizon=4, r0=3, nw=2)
    assert np.array_equal(a.zeta0, b.zeta0) and np.array_equal(a.xi, b.xi)
    assert not np.array_equal(a.zeta0, c.zeta0) and not np.array_equal(a.xi, c.xi)
    assert a.zeta0.shape == (5, 3) and a.xi.shape == (5, 4, 2) and a.samples == 5
    with pytest.raises(ValueError, match="samples"):
        NoiseBank.draw(seed=7, samples=0, horizon=4, r0=3, nw=2)


def test_controllers_share_initial_states_and_noise() -> None:
    """Two different controllers on the nonlinear DIPC with one bank: same X0, same realised noise C w."""
    robot = registry.load("robots", "dipc")()
    Wd = np.diag([0.03, 0.03, 0.03])
    plant = Plant(robot, 0.033, 4, W=Wd)
    q_mean = np.array([0.0, 1.0472, -0.5236])
    bank = NoiseBank.draw(seed=3, samples=6, horizon=8, r0=3, nw=3)
    X0a = initial_states(q_mean, 0.1 * np.eye(3), bank)
    X0b = initial_states(q_mean, 0.1 * np.eye(3), bank)
    assert np.array_equal(X0a, X0b)

    class Hold(BatchPolicy):
        def __init__(self, kp: float, kd: float):
            self.kp, self.kd = kp, kd

        def act(self, k: int, X: np.ndarray) -> np.ndarray:
            tau = np.array([robot.bias(x[:3], x[3:]) for x in X])
            return tau - self.kp * (X[:, :3] - q_mean) - self.kd * X[:, 3:]

    runs = [rollout(plant, pol, X0a, bank, 8) for pol in (Hold(50.0, 10.0), Hold(5.0, 1.0))]
    assert not np.array_equal(runs[0].X, runs[1].X)  # the controllers differ...
    expected = bank.xi @ psd_factor(Wd).T @ plant.C.T  # (S, N, 2n): C W^{1/2} ξ
    for ro in runs:
        assert np.array_equal(ro.X[:, 0], X0a)
        noise = np.empty_like(expected)
        for s in range(bank.samples):
            for k in range(8):
                noise[s, k] = ro.X[s, k + 1] - plant.step(ro.X[s, k], ro.U[s, k])
        np.testing.assert_allclose(noise, expected, rtol=0, atol=1e-12)  # ...but see the same noise


# ---------------------------------------------------------------------------------- 5. noise floors
@pytest.mark.parametrize("model", ["position", "actuator"])
def test_last_step_floor_is_the_one_step_covariance(model: str) -> None:
    """The floor ``J [I 0] C W Cᵀ [I 0]ᵀ Jᵀ`` is the EE covariance one noisy step after a fixed state (Panda).

    From one state ``x`` and torque ``u`` (gravity compensation plus a push), 4000 noisy steps of the
    nonlinear plant give EE positions whose sample covariance must match the floor at ``q_N = F(x, u)_q``
    (Wishart likelihood-ratio bound at level 1e-3; the noise is small enough that the curvature of F and g
    changes the covariance by far less than its Monte-Carlo error). For the position model the floor is
    also ``J W Jᵀ Δt`` exactly.
    """
    robot = registry.load("robots", "panda")()
    n, dt, S = robot.n, 0.033, 4000
    Wm = 0.01 * np.eye(n) if model == "position" else np.diag(np.linspace(0.002, 0.02, n))  # rad²/s, (N·m)²·s
    plant = Plant(robot, dt, 4, W=Wm, noise_model=model)
    q = robot.q_default + 0.1
    x = np.concatenate([q, np.linspace(-0.3, 0.3, n)])
    u = robot.bias(q, np.zeros(n)) + 1.0
    xN, _, B = plant.step_jacobians(x, u)
    spec = TaskMapSpec("frame", "ee")
    JN = robot.task_jacobian(xN[:n], spec)
    floor = last_step_floor(JN, plant.noise_input(B), Wm)
    if model == "position":
        np.testing.assert_allclose(floor, JN @ Wm @ JN.T * dt, rtol=1e-12, atol=0)
    bank = NoiseBank.draw(seed=9, samples=S, horizon=1, r0=0, nw=n)
    ro = rollout(plant, ConstantPolicy(u), np.tile(x, (S, 1)), bank, 1)
    ee = np.array([robot.task_value(xs[:n], spec) for xs in ro.X[:, 1]])
    L = np.linalg.cholesky(floor)
    Y = np.linalg.solve(L, (ee - ee.mean(axis=0)).T).T
    Sw = np.cov(Y, rowvar=False)
    lrt = (S - 1) * (np.trace(Sw) - np.linalg.slogdet(Sw)[1] - 3)
    assert lrt < stats.chi2.ppf(1 - ALPHA, 6), (model, np.diag(np.cov(ee, rowvar=False)), np.diag(floor))
    # and a floor off by 10 % is rejected
    Y = np.linalg.solve(np.sqrt(1.1) * L, (ee - ee.mean(axis=0)).T).T
    Sw = np.cov(Y, rowvar=False)
    assert (S - 1) * (np.trace(Sw) - np.linalg.slogdet(Sw)[1] - 3) > stats.chi2.ppf(1 - ALPHA, 6)


class ConstantPolicy(BatchPolicy):
    """The same torque for every sample and stage."""

    def __init__(self, u: np.ndarray):
        self.u = u

    def act(self, k: int, X: np.ndarray) -> np.ndarray:
        return np.tile(self.u, (X.shape[0], 1))


# ---------------------------------------------------------------------------------- 6. friction and delay
def test_friction_is_a_viscous_torque() -> None:
    """With one substep, friction ``D`` is exactly the torque ``−D q̇`` added to the command."""
    robot = registry.load("robots", "ur5")()
    n = robot.n
    D = np.linspace(0.5, 3.0, n)  # N·m·s/rad
    x = np.concatenate([robot.q_default, np.linspace(-1.0, 1.0, n)])
    u = robot.bias(robot.q_default, np.zeros(n))
    with_friction = Plant(robot, 0.033, 1, friction=D).step(x, u)
    np.testing.assert_allclose(with_friction, Plant(robot, 0.033, 1).step(x, u - D * x[n:]), rtol=0, atol=1e-13)
    # with substeps the friction torque follows the velocity inside the interval: less braking than −D q̇0
    four = Plant(robot, 0.033, 4, friction=D).step(x, u)
    assert not np.allclose(four, Plant(robot, 0.033, 4).step(x, u - D * x[n:]), rtol=0, atol=1e-9)


class StagePolicy(BatchPolicy):
    """A different torque at every stage (stage k: ``u0 + k``), the same for every sample."""

    def __init__(self, u0: np.ndarray):
        self.u0 = u0

    def act(self, k: int, X: np.ndarray) -> np.ndarray:
        return np.tile(self.u0 + k, (X.shape[0], 1))


@pytest.mark.parametrize("model", ["position", "actuator"])
def test_one_step_delay_applies_the_previous_command(model: str) -> None:
    """``delay = 1``: interval k holds command k − 1 (interval 0 holds command 0); same noise draws."""
    robot = linear_robot()
    Wm = W if model == "position" else W_ACT
    bank = NoiseBank.draw(seed=4, samples=3, horizon=6, r0=2, nw=2)
    X0 = initial_states(Q_MEAN, Q_COV, bank)
    delayed = Plant(robot, DT, SUBSTEPS, W=Wm, noise_model=model, delay=1)
    prompt = Plant(robot, DT, SUBSTEPS, W=Wm, noise_model=model)
    pol = StagePolicy(np.array([1.0, -2.0]))
    ro = rollout(delayed, pol, X0, bank, 6)
    ref = rollout(prompt, pol, X0, bank, 6)
    assert np.array_equal(ro.U, ref.U)  # the recorded commands are the policy's
    A, B = exact_AB()
    C = np.vstack([np.sqrt(DT) * np.eye(2), np.zeros((2, 2))]) if model == "position" else B / np.sqrt(DT)
    Wh = psd_factor(Wm)
    x = X0.copy()
    for k in range(6):
        applied = pol.u0 + max(k - 1, 0)
        x = x @ A.T + applied @ B.T + (bank.xi[:, k] @ Wh.T) @ C.T
        np.testing.assert_allclose(ro.X[:, k + 1], x, rtol=0, atol=1e-10)
    assert not np.allclose(ro.X[:, 2], ref.X[:, 2])
