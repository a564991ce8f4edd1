"""Rerun recordings: real comparisons written to .rrd, read back without a viewer, values checked.

Each recording is read with ``rerun.chunk.RrdReader`` and compared with the arrays it was written from
(to float32 precision: Rerun stores positions and sizes as float32), ``rerun rrd verify`` must accept every
file, and the Panda recording must carry its meshes (Asset3D blobs with media types).
"""

from __future__ import annotations

import argparse
import os
import sqlite3
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy import stats

from hccbench import registry, style
from hccbench.conic import make_solver
from hccbench.controller import TaskPrediction
from hccbench.controllers.osc import OSC
from hccbench.errors import UsageError
from hccbench.hcc.chi import chance_radii
from hccbench.recording import (
    chance_satisfaction,
    confidence_radius,
    ellipse_outlines,
    ellipsoid_axes,
    eye_pose,
    find_recordings,
    mean_distance,
    slug,
    stage_moments,
    unique_slugs,
    view_command,
    write_recording,
)
from hccbench.results import ControllerRun
from hccbench.robot import TaskMapSpec
from hccbench.scenario import Scenario, build_scenario
from hccbench.sim import Rollouts, rollout
from hccbench.taskfile import load_task_file, resolve_task

RerunReader = pytest.importorskip("rerun.chunk").RrdReader
F32 = dict(rtol=2e-6, atol=2e-6)  # float32 storage of positions, sizes and quaternions

PANDA_TOML = """
[stack]
robot = "panda"
horizon = 6
dt = 0.033

[initial]
q_mean = "default"
q_cov = 1e-3

[noise]
W = 0.01

[osc]
kp = 100.0
kd = 20.0

[[task]]
name = "ee"
map = "frame"
frame = "ee"
axes = ["x", "y", "z"]
goal = [0.40, 0.05, 0.45]
sigma_d = 1e-2
"""


# ---------------------------------------------------------------------------------------------- helpers
def _noisy_and_free(sc: Scenario, seed: int, samples: int) -> dict[str, ControllerRun]:
    """The noise-free OSC run (as the harness's "osc w/o") and a noisy OSC Monte-Carlo run."""
    bank = sc.bank(seed, samples)
    X0 = sc.initial_states(bank)
    pol = OSC().prepare(sc).policy
    ro = rollout(sc.plant, pol, X0, bank, sc.N, sc.torque_limit)
    free = rollout(sc.plant, OSC().prepare(sc).policy, sc.x0_mean[None], None, sc.N, sc.torque_limit)
    return {
        "osc w/o": ControllerRun(
            "osc w/o", "osc", "", "ok", rollouts=free, task_states=sc.task_states(free.X), noise=False
        ),
        "osc": ControllerRun("osc", "osc", "", "ok", rollouts=ro, task_states=sc.task_states(ro.X)),
    }


def _hcc_run(sc: Scenario, seed: int, samples: int) -> ControllerRun:
    """The real HCC controller with Clarabel (a failure to prepare fails the tests that draw it)."""
    pol = registry.load("controllers", "hcc")().prepare(sc, make_solver("clarabel"))
    assert pol.status == "ok" and pol.policy is not None, pol.message
    bank = sc.bank(seed, samples)
    ro = rollout(sc.plant, pol.policy, sc.initial_states(bank), bank, sc.N, sc.torque_limit)
    return ControllerRun(
        "hcc[clarabel]",
        "hcc",
        "clarabel",
        "ok",
        rollouts=ro,
        task_states=sc.task_states(ro.X),
        predictions=pol.predictions,
    )


def _with_prediction(run: ControllerRun, label: str, scale: float) -> ControllerRun:
    """A copy of a run carrying a linear-model prediction (its own moments, covariance scaled)."""
    preds = {}
    for ts, name in zip(run.task_states, ("ee", "cart", "elbow", "posture")):
        mu, cov = stage_moments(ts)
        preds[name] = TaskPrediction(mean=mu + 0.01, cov=scale * cov)
    return ControllerRun(label, "osc", "", "ok", rollouts=run.rollouts, task_states=run.task_states, predictions=preds)


def _read(path: str) -> list:
    return RerunReader(path).stream().to_chunks()


def _column(chunks: list, entity: str, component: str, static: bool | None = None) -> tuple[list, list]:
    """``(steps, values)`` of one component of one entity, rows sorted by step (static rows: step None)."""
    rows = []
    for c in chunks:
        if c.entity_path != entity or (static is not None and c.is_static != static):
            continue
        b = c.to_record_batch()
        if component not in b.schema.names:
            continue
        steps = b.column("step").to_pylist() if "step" in b.schema.names else [None] * b.num_rows
        rows += list(zip(steps, b.column(component).to_pylist()))
    rows.sort(key=lambda r: -1 if r[0] is None else r[0])
    return [r[0] for r in rows], [r[1] for r in rows]


def _scalars(chunks: list, entity: str) -> np.ndarray:
    steps, vals = _column(chunks, entity, "Scalars:scalars")
    assert steps == list(range(len(steps))), entity
    return np.array([v[0] for v in vals])


def _flip(p: np.ndarray) -> np.ndarray:
    q = np.array(p, dtype=float)
    q[..., 1] *= -1
    return q


# ---------------------------------------------------------------------------------------------- fixtures
@pytest.fixture(scope="module")
def dipc(tmp_path_factory: pytest.TempPathFactory) -> dict:
    sc = build_scenario(resolve_task("dipc_paper").with_overrides(horizon=10))
    runs = _noisy_and_free(sc, seed=7, samples=16)
    runs["osc+pred"] = _with_prediction(runs["osc"], "osc+pred", 1.5)
    hcc = _hcc_run(sc, seed=7, samples=16)
    runs[hcc.label] = hcc
    runs["broken"] = ControllerRun("broken", "hcc", "scs", "infeasible", message="SDP infeasible at stage 3")
    ro = runs["osc"].rollouts
    gone = Rollouts(ro.X, ro.U, np.ones_like(ro.diverged), ro.clipped)
    runs["gone"] = ControllerRun("gone", "hqp", "", "ok", rollouts=gone, task_states=runs["osc"].task_states)
    path = str(tmp_path_factory.mktemp("rec") / "recordings" / "dipc_paper_s7.rrd")
    metrics = {"osc": {"ee.l2_goal": 0.25, "ee.mean_x": 4.7, "ee.chance": [1.0] * 10, "ee.l2_goal.ci": [0, 1]}}
    out = write_recording(path, sc, runs, metrics, max_samples=3)
    return {"sc": sc, "runs": runs, "path": out, "chunks": _read(out)}


@pytest.fixture(scope="module")
def panda(tmp_path_factory: pytest.TempPathFactory) -> dict:
    d = tmp_path_factory.mktemp("panda")
    (d / "panda_small.toml").write_text(PANDA_TOML)
    sc = build_scenario(load_task_file(str(d / "panda_small.toml")))
    runs = _noisy_and_free(sc, seed=1, samples=5)
    runs["osc+pred"] = _with_prediction(runs["osc"], "osc+pred", 2.0)
    runs["osc w/o"].task_states = []  # the recording computes missing task states itself
    env = os.environ.get("ROS_PACKAGE_PATH")
    out = write_recording(str(d / "recordings" / "panda_small_s1.rrd"), sc, runs, max_samples=2)
    return {"sc": sc, "runs": runs, "path": out, "chunks": _read(out), "env": (env, os.environ.get("ROS_PACKAGE_PATH"))}


# ---------------------------------------------------------------------------------------------- pure math
def test_stage_moments_match_numpy() -> None:
    Z = np.random.default_rng(0).normal(size=(9, 4, 3))
    mu, cov = stage_moments(Z)
    for k in range(4):
        np.testing.assert_allclose(mu[k], Z[:, k].mean(axis=0))
        np.testing.assert_allclose(cov[k], np.cov(Z[:, k].T, ddof=1))


def test_chance_satisfaction_and_distance_by_loop() -> None:
    Z = np.random.default_rng(1).normal(size=(50, 3, 4))
    sat, dist = chance_satisfaction(Z, 2.0), mean_distance(Z)
    for k in range(3):
        mu = Z[:, k].mean(axis=0)
        d = [np.sqrt(sum((z - m) ** 2 for z, m in zip(row, mu))) for row in Z[:, k]]
        assert sat[k] == sum(x <= 2.0 for x in d) / 50
        assert dist[k] == pytest.approx(sum(d) / 50, rel=1e-12)


def test_ellipse_vertices_lie_on_the_confidence_boundary() -> None:
    rng = np.random.default_rng(2)
    A = rng.normal(size=(5, 2, 2))
    covs = A @ np.swapaxes(A, 1, 2) + 0.1 * np.eye(2)
    means = rng.normal(size=(5, 2))
    r = confidence_radius(0.99, 2)
    assert r**2 == pytest.approx(stats.chi2.ppf(0.99, 2))
    out = ellipse_outlines(means, covs, r, points=32)
    assert out.shape == (5, 33, 2)
    np.testing.assert_array_equal(out[:, 0], out[:, -1])  # closed
    for k in range(5):
        d = out[k] - means[k]
        m2 = np.einsum("pi,ij,pj->p", d, np.linalg.inv(covs[k]), d)
        np.testing.assert_allclose(m2, r**2, rtol=1e-10)


def test_ellipsoid_axes_reconstruct_the_covariance() -> None:
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(3)
    A = rng.normal(size=(6, 3, 3))
    covs = A @ np.swapaxes(A, 1, 2) + 0.05 * np.eye(3)
    half, quat = ellipsoid_axes(covs, 2.5)
    np.testing.assert_allclose(np.linalg.norm(quat, axis=1), 1.0, rtol=1e-12)
    R = Rotation.from_quat(quat).as_matrix()
    np.testing.assert_allclose(np.linalg.det(R), 1.0, rtol=1e-12)
    rebuilt = R @ (half[:, :, None] ** 2 * np.swapaxes(R, 1, 2))  # R diag(h²) Rᵀ = r² Σ
    np.testing.assert_allclose(rebuilt, 2.5**2 * covs, rtol=1e-9, atol=1e-12)


def test_slugs_are_path_safe_and_unique() -> None:
    assert slug("hcc[clarabel]") == "hcc_clarabel"
    assert slug("osc w/o") == "osc_w_o"
    assert unique_slugs(["a b", "a/b", "a_b"]) == ["a_b", "a_b_2", "a_b_3"]


# ---------------------------------------------------------------------------------------------- DIPC
def test_dipc_entity_tree(dipc: dict) -> None:
    paths = {c.entity_path for c in dipc["chunks"]}
    expected = {
        "/summary",
        "/world",
        "/world/robot/dipc/visual_geometries/cart/visual_0",
        "/world/robot/joints/cart_joint",
        "/world/robot/joints/theta1",
        "/world/robot/joints/theta2",
        "/world/robot/root",
        "/world/robot/tf_static",
        "/world/ghosts/osc/joints/theta2",
        "/world/ghosts/osc/dipc/visual_geometries/link1/visual_0",
        "/world/reference/path",
        "/world/reference/goal",
        "/world/reference/target",
        "/world/controllers/osc/ee",
        "/world/controllers/osc/mean_path",
        "/world/controllers/osc/samples",
        "/world/controllers/osc/tube_mc",
        "/world/controllers/osc_pred/tube_pred",
        "/tasks/ee/x/osc/mean",
        "/tasks/ee/z/osc/upper",
        "/tasks/ee/z/osc/lower",
        "/tasks/ee/x/osc_pred/pred_mean",
        "/tasks/cart/q0/reference",
        "/tasks/cart/q0/goal",
        "/metrics/ee/satisfaction/osc",
        "/metrics/ee/satisfaction/eta",
        "/metrics/cart/distance/osc",
        "/terminal/ee/osc/points",
        "/terminal/ee/osc/cov_mc",
        "/terminal/ee/osc_pred/cov_pred",
        "/terminal/ee/sigma_d",
        "/terminal/ee/target",
        "/terminal/cart/osc/points",
    }
    assert expected <= paths, sorted(expected - paths)
    # the noise-free run equals the reference rollout: no ghost; single run: no band, no satisfaction
    assert not any(p.startswith("/world/ghosts/osc_w_o") for p in paths)
    assert "/tasks/ee/x/osc_w_o/mean" in paths and "/tasks/ee/x/osc_w_o/upper" not in paths
    assert "/metrics/ee/satisfaction/osc_w_o" not in paths
    # the failed run and the run whose samples all diverged are in the summary only
    assert not any("broken" in p or "gone" in p for p in paths)
    _, text = _column(dipc["chunks"], "/summary", "TextDocument:text")
    text = text[0]
    assert "| gone |" in text[0] and "every run diverged: nothing drawn" in text[0]
    assert "| broken |" in text[0] and "infeasible" in text[0] and "SDP infeasible at stage 3" in text[0]
    assert "ee.l2_goal" in text[0] and "0.25" in text[0] and ".ci" not in text[0] and "ee.chance " not in text[0]
    hcc = dipc["runs"]["hcc[clarabel]"]  # the real HCC controller: its prediction is drawn
    assert {"/world/controllers/hcc_clarabel/tube_pred", "/tasks/ee/x/hcc_clarabel/pred_mean"} <= paths
    np.testing.assert_allclose(
        _scalars(dipc["chunks"], "/tasks/ee/x/hcc_clarabel/pred_mean"), hcc.predictions["ee"].mean[:, 0]
    )
    rd = RerunReader(dipc["path"])
    (entry,) = rd.recordings()
    assert entry.application_id == "hccbench" and entry.recording_id.startswith("dipc_paper_s7-")
    assert len(rd.blueprints()) == 1


def test_dipc_time_axes(dipc: dict) -> None:
    chunks, sc = dipc["chunks"], dipc["sc"]
    for c in chunks:
        if c.entity_path == "/tasks/ee/x/osc/mean" and not c.is_static:
            b = c.to_record_batch()
            steps = np.array(b.column("step").to_pylist())
            t = np.array([x.total_seconds() for x in b.column("sim_time").to_pylist()])
            np.testing.assert_array_equal(np.sort(steps), np.arange(sc.N + 1))
            np.testing.assert_allclose(t[np.argsort(steps)], np.arange(sc.N + 1) * sc.stack.dt, atol=1e-9)
            return
    pytest.fail("no temporal chunk for /tasks/ee/x/osc/mean")


def test_dipc_colours_are_the_reports(dipc: dict) -> None:
    chunks = dipc["chunks"]
    for lab, sl in (("osc", "osc"), ("hcc[clarabel]", "hcc_clarabel")):
        _, colours = _column(chunks, f"/tasks/ee/x/{sl}/mean", "SeriesLines:colors", static=True)
        r, g, b = style.rgb(lab)
        assert colours[0][0] >> 8 == (r << 16 | g << 8 | b), lab
    _, text = _column(chunks, "/colours", "TextDocument:text")
    assert "**osc** blue" in text[0][0] and "**hcc[clarabel]** green" in text[0][0]


def _blueprint(path: str) -> dict[str, dict]:
    rd = RerunReader(path)
    (bp,) = rd.blueprints()
    out: dict[str, dict] = {}
    for c in rd.stream(store=bp).to_chunks():
        b = c.to_record_batch()
        names = [n for n in b.schema.names if n.startswith(("PlotLegend:", "EyeControls3D:"))]
        out.setdefault(c.entity_path, {}).update({n: b.column(n).to_pylist()[-1] for n in names})
    return out


def test_dipc_legends_hidden_and_camera_along_plus_y(dipc: dict) -> None:
    bp = _blueprint(dipc["path"])
    legends = [v["PlotLegend:visible"] for p, v in bp.items() if p.endswith("/PlotLegend")]
    n_series_views = 2 * len(dipc["sc"].stack.tasks) + sum(t.dim for t in dipc["sc"].stack.tasks)
    assert legends == [[False]] * n_series_views  # no legend covers a series
    (eye,) = [v for p, v in bp.items() if p.endswith("/EyeControls3D")]
    pos, target = np.array(eye["EyeControls3D:position"][0]), np.array(eye["EyeControls3D:look_target"][0])
    view = target - pos
    assert view[1] > 0 and np.allclose(view[[0, 2]], 0.0, atol=1e-5)  # straight along +y, as documented
    # the reference motion fills the view: its x-z box spans 1/FILL of the frustum at the box's front face
    sc = dipc["sc"]
    n = sc.robot.n
    pts = np.vstack([np.array(d.translation) for q in sc.X_ref[:, :n] for d in _joint_positions(sc, q)])
    w, h = np.ptp(pts[:, 0]), np.ptp(pts[:, 2])
    half_h = (view[1] - 0.5 * np.ptp(pts[:, 1])) * np.tan(np.deg2rad(45.0) / 2)  # vertical half-size there
    fill = max(h / (2 * half_h), w / (2 * half_h * 1.6))
    assert 0.6 < fill <= 1.0


def _joint_positions(sc: Scenario, q: np.ndarray) -> list:
    import pinocchio as pin

    data = sc.robot.model.createData()
    pin.forwardKinematics(sc.robot.model, data, q)
    return list(data.oMi)


def test_panda_camera_frames_the_arm(panda: dict) -> None:
    pos, target = (np.array(v) for v in eye_pose(panda["sc"]))
    assert 0.5 < np.linalg.norm(pos - target) < 5.0  # metres: an arm of about 1 m, not a speck


def test_dipc_series_equal_the_monte_carlo_moments(dipc: dict) -> None:
    chunks, sc, run = dipc["chunks"], dipc["sc"], dipc["runs"]["osc"]
    valid = ~run.rollouts.diverged
    for i, (task, axes) in enumerate([("ee", ["x", "z"]), ("cart", ["q0"])]):
        Z = run.task_states[i][valid]
        for a, ax in enumerate(axes):
            mean = Z[:, :, a].mean(axis=0)
            var = Z[:, :, a].var(axis=0, ddof=1)
            np.testing.assert_allclose(_scalars(chunks, f"/tasks/{task}/{ax}/osc/mean"), mean, rtol=1e-12)
            up, lo = (
                _scalars(chunks, f"/tasks/{task}/{ax}/osc/upper"),
                _scalars(chunks, f"/tasks/{task}/{ax}/osc/lower"),
            )
            np.testing.assert_allclose(((up - lo) / 4.0) ** 2, var, rtol=1e-9, atol=1e-15)
            t = np.arange(sc.N + 1) * sc.stack.dt
            ref = np.array([sc.refs[i](tk)[0][a] for tk in t])
            np.testing.assert_allclose(_scalars(chunks, f"/tasks/{task}/{ax}/reference"), ref, rtol=1e-12)
            np.testing.assert_allclose(_scalars(chunks, f"/tasks/{task}/{ax}/goal"), sc.stack.tasks[i].goal[a])
    pred = dipc["runs"]["osc+pred"].predictions["ee"]
    np.testing.assert_allclose(_scalars(chunks, "/tasks/ee/z/osc_pred/pred_mean"), pred.mean[:, 1], rtol=1e-12)


def test_dipc_stage_metrics_independent_of_the_module(dipc: dict) -> None:
    chunks, sc, run = dipc["chunks"], dipc["sc"], dipc["runs"]["osc"]
    valid = ~run.rollouts.diverged
    tasks = sc.stack.tasks
    eps = chance_radii([t.eta for t in tasks], [2 * t.dim for t in tasks], [t.eps for t in tasks])
    for i, name in enumerate(["ee", "cart"]):
        Z = run.task_states[i][valid]  # full task state [g; J q̇] (chance_state = "full")
        dev = np.linalg.norm(Z - Z.mean(axis=0), axis=-1)
        np.testing.assert_allclose(_scalars(chunks, f"/metrics/{name}/satisfaction/osc"), (dev <= eps[i]).mean(0))
        np.testing.assert_allclose(_scalars(chunks, f"/metrics/{name}/distance/osc"), dev.mean(0), rtol=1e-12)
        np.testing.assert_allclose(_scalars(chunks, f"/metrics/{name}/satisfaction/eta"), tasks[i].eta)


def test_dipc_terminal_scatter_and_ellipses(dipc: dict) -> None:
    chunks, sc, run = dipc["chunks"], dipc["sc"], dipc["runs"]["osc"]
    valid = ~run.rollouts.diverged
    P = run.task_states[0][valid, -1, :2]
    _, pts = _column(chunks, "/terminal/ee/osc/points", "Points2D:positions")
    np.testing.assert_allclose(np.array(pts[0]), _flip(P), **F32)
    _, mean = _column(chunks, "/terminal/ee/osc/mean", "Points2D:positions")
    np.testing.assert_allclose(np.array(mean[0][0]), _flip(P.mean(axis=0)), **F32)
    r2 = stats.chi2.ppf(sc.stack.tasks[0].eta, 2)
    # the MC ellipse: every vertex at Mahalanobis distance² χ²_2(η) under the sample covariance
    _, strips = _column(chunks, "/terminal/ee/osc/cov_mc", "LineStrips2D:strips")
    d = _flip(np.array(strips[0][0])) - P.mean(axis=0)
    m2 = np.einsum("pi,ij,pj->p", d, np.linalg.inv(np.cov(P.T, ddof=1)), d)
    np.testing.assert_allclose(m2, r2, rtol=1e-4)
    # Σ^d ellipse around the HCC target
    target = sc.terminal_targets()[0]
    _, strips = _column(chunks, "/terminal/ee/sigma_d", "LineStrips2D:strips")
    d = _flip(np.array(strips[0][0])) - target
    m2 = np.einsum("pi,ij,pj->p", d, np.linalg.inv(sc.stack.tasks[0].sigma_d), d)
    np.testing.assert_allclose(m2, r2, rtol=1e-4)
    # one-axis task: strip plot x values are the terminal cart positions
    _, pts = _column(chunks, "/terminal/cart/osc/points", "Points2D:positions")
    np.testing.assert_allclose(np.array(pts[0])[:, 0], run.task_states[1][valid, -1, 0], **F32)


def test_dipc_samples_and_tubes_in_3d(dipc: dict) -> None:
    chunks, sc, run = dipc["chunks"], dipc["sc"], dipc["runs"]["osc"]
    valid = np.flatnonzero(~run.rollouts.diverged)
    _, strips = _column(chunks, "/world/controllers/osc/samples", "LineStrips3D:strips")
    strips = np.array(strips[0])
    assert strips.shape == (3, sc.N + 1, 3)  # max_samples = 3 runs, N + 1 points, xyz
    for j, s in enumerate(valid[:3]):
        np.testing.assert_allclose(strips[j][:, [0, 2]], run.task_states[0][s, :, :2], **F32)  # x-z plane
        np.testing.assert_allclose(strips[j][:, 1], 0.0, atol=1e-6)
    # tube at stage k: a planar ellipse (y = 0) of the MC covariance at radius √χ²_2(η)
    mu, cov = stage_moments(run.task_states[0][valid][:, :, :2])
    steps, tubes = _column(chunks, "/world/controllers/osc/tube_mc", "LineStrips3D:strips", static=False)
    assert steps == list(range(sc.N + 1))
    r2 = stats.chi2.ppf(sc.stack.tasks[0].eta, 2)
    for k in (1, sc.N // 2, sc.N):
        pts = np.array(tubes[k][0])
        d = pts[:, [0, 2]] - mu[k]
        np.testing.assert_allclose(np.einsum("pi,ij,pj->p", d, np.linalg.inv(cov[k]), d), r2, rtol=1e-3)
    # predicted tube uses the prediction's covariance
    pred = dipc["runs"]["osc+pred"].predictions["ee"]
    _, tubes = _column(chunks, "/world/controllers/osc_pred/tube_pred", "LineStrips3D:strips", static=False)
    pts = np.array(tubes[sc.N][0])
    d = pts[:, [0, 2]] - pred.mean[sc.N, :2]
    m2 = np.einsum("pi,ij,pj->p", d, np.linalg.inv(pred.cov[sc.N, :2, :2]), d)
    np.testing.assert_allclose(m2, r2, rtol=1e-3)


def test_dipc_robot_joints_follow_reference_and_mean(dipc: dict) -> None:
    chunks, sc, run = dipc["chunks"], dipc["sc"], dipc["runs"]["osc"]
    valid = ~run.rollouts.diverged
    q_mean = run.rollouts.X[valid][:, :, :3].mean(axis=0)
    # prismatic cart joint: translation along x equals the joint value
    _, tr = _column(chunks, "/world/robot/joints/cart_joint", "Transform3D:translation", static=False)
    np.testing.assert_allclose(np.array(tr)[:, 0, 0], sc.X_ref[:, 0], **F32)
    _, tr = _column(chunks, "/world/ghosts/osc/joints/cart_joint", "Transform3D:translation", static=False)
    np.testing.assert_allclose(np.array(tr)[:, 0, 0], q_mean[:, 0], **F32)
    # revolute θ1 about +y: quaternion (0, sin θ/2, 0, cos θ/2)
    _, quat = _column(chunks, "/world/ghosts/osc/joints/theta1", "Transform3D:quaternion", static=False)
    quat = np.array(quat)[:, 0]
    np.testing.assert_allclose(2 * np.arctan2(quat[:, 1], quat[:, 3]), q_mean[:, 1], **F32)
    _, child = _column(chunks, "/world/ghosts/osc/joints/theta1", "Transform3D:child_frame", static=False)
    assert {c[0] for c in child} == {"ghost_osc/link1"}
    _, root = _column(chunks, "/world/ghosts/osc/root", "Transform3D:parent_frame")
    assert root == [["tf#/world"]]


def test_rerun_cli_verifies_the_files(dipc: dict, panda: dict) -> None:
    rerun = Path(sys.executable).parent / "rerun"
    exe = str(rerun) if rerun.exists() else "rerun"
    for p in (dipc["path"], panda["path"]):
        res = subprocess.run([exe, "rrd", "verify", p], capture_output=True, text=True, timeout=120)
        assert res.returncode == 0, res.stderr
        assert "verified without error" in res.stdout + res.stderr


# ---------------------------------------------------------------------------------------------- Panda
def test_panda_meshes_are_inside_the_recording(panda: dict) -> None:
    chunks = panda["chunks"]
    visual = {}
    ghost = {}
    for c in chunks:
        b = c.to_record_batch()
        if "Asset3D:blob" not in b.schema.names:
            continue
        media = b.column("Asset3D:media_type").to_pylist()[0][0]
        size = len(b.column("Asset3D:blob").to_pylist()[0][0])
        if c.entity_path.startswith("/world/robot/panda/visual_geometries/"):
            visual[c.entity_path] = (media, size)
        elif c.entity_path.startswith("/world/ghosts/osc/panda/collision_geometries/"):
            ghost[c.entity_path] = (media, size)
    assert len(visual) >= 10, sorted(visual)  # links 0-7, hand, fingers
    assert all(size > 10_000 for _, size in visual.values())
    assert {m for m, _ in visual.values()} >= {"model/vnd.collada+xml"}
    assert len(ghost) >= 8 and all(m for m, _ in ghost.values())
    assert not any("/collision_geometries/" in p for p in visual)
    assert os.path.getsize(panda["path"]) > 3_000_000
    assert panda["env"][0] == panda["env"][1]  # ROS_PACKAGE_PATH is restored after the import
    # the ghost is tinted in the controller's colour, the one of the report's plots
    _, albedo = _column(chunks, next(iter(ghost)), "Asset3D:albedo_factor")
    r, g, b = style.rgb("osc")
    assert albedo and albedo[0][0] >> 8 == (r << 16 | g << 8 | b)


def test_panda_ellipsoid_tube_and_sample_paths(panda: dict) -> None:
    chunks, sc, run = panda["chunks"], panda["sc"], panda["runs"]["osc"]
    valid = ~run.rollouts.diverged
    mu, cov = stage_moments(run.task_states[0][valid][:, :, :3])
    _, centres = _column(chunks, "/world/controllers/osc/tube_mc", "Ellipsoids3D:centers", static=False)
    _, half = _column(chunks, "/world/controllers/osc/tube_mc", "Ellipsoids3D:half_sizes", static=False)
    r = np.sqrt(stats.chi2.ppf(sc.stack.tasks[0].eta, 3))
    for k in (1, sc.N):
        np.testing.assert_allclose(centres[k][0], mu[k], **F32)
        np.testing.assert_allclose(np.sort(half[k][0]), r * np.sqrt(np.linalg.eigvalsh(cov[k])), rtol=1e-5)
    _, strips = _column(chunks, "/world/controllers/osc/samples", "LineStrips3D:strips")
    s0 = np.flatnonzero(valid)[0]
    np.testing.assert_allclose(np.array(strips[0][0]), run.task_states[0][s0, :, :3], **F32)
    # task states the run did not carry were computed by the recording (noise-free run: x = g(q) at X)
    free = panda["runs"]["osc w/o"]
    assert free.task_states == []  # and the caller's run was not modified
    np.testing.assert_allclose(
        _scalars(chunks, "/tasks/ee/y/osc_w_o/mean"), sc.task_states(free.rollouts.X)[0][0, :, 1], rtol=1e-12
    )
    # the EE alias point of the reference equals forward kinematics of X_ref
    _, ref = _column(chunks, "/world/reference/ee", "Points3D:positions", static=False)
    fk = np.array([sc.robot.task_value(x[: sc.robot.n], TaskMapSpec("frame", "ee")) for x in sc.X_ref])
    np.testing.assert_allclose(np.array(ref)[:, 0], fk, **F32)


# ---------------------------------------------------------------------------------------------- view
def _args(d: Path, cell: str | None = None) -> argparse.Namespace:
    return argparse.Namespace(dir=str(d), cell=cell)


def test_view_command_from_glob(dipc: dict, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture) -> None:
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    run_dir = Path(dipc["path"]).parent.parent  # DIR/recordings/dipc_paper_s7.rrd, no results.sqlite
    assert view_command(_args(run_dir)) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[0].split()[0].endswith("rerun") and out[0].split()[1] == str(Path(dipc["path"]).resolve())
    assert "no display" in out[1]
    with pytest.raises(UsageError, match=r"cell 'nope' is not a recording of this run \(available: dipc_paper_s7\)"):
        view_command(_args(run_dir, "nope"))


def test_view_command_from_store(
    tmp_path: Path, dipc: dict, panda: dict, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture
) -> None:
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    rec_dir = tmp_path / "recordings"
    rec_dir.mkdir()
    for p in (dipc["path"], panda["path"]):
        (rec_dir / Path(p).name).symlink_to(p)
    con = sqlite3.connect(tmp_path / "results.sqlite")
    con.execute(
        "CREATE TABLE cells (cell_key TEXT, comparison_key TEXT, robot TEXT, task TEXT, seed INTEGER,"
        " label TEXT, recording_path TEXT)"
    )
    rows = [
        ("abcdef11bbbb", "cmp-dipc-0001", "dipc", "dipc_paper", 7, "osc", "recordings/dipc_paper_s7.rrd"),
        ("abcdef22cccc", "cmp-dipc-0001", "dipc", "dipc_paper", 7, "hcc", "recordings/dipc_paper_s7.rrd"),
        (
            "abcdef33eeee",
            "cmp-panda-0002",
            "panda",
            "panda_small",
            1,
            "osc",
            str(rec_dir / "panda_small_s1.rrd"),
        ),
        ("ffff4444", "cmp-x", "ur5", "ur5_reach", 0, "osc", ""),  # no recording
    ]
    con.executemany("INSERT INTO cells VALUES (?, ?, ?, ?, ?, ?, ?)", rows)
    con.commit()
    con.close()
    entries = find_recordings(tmp_path)
    assert [e.name for e in entries] == ["dipc_paper_s7", "panda_small_s1"]
    assert view_command(_args(tmp_path)) == 0  # two recordings, no CELL: one command each
    out = capsys.readouterr().out
    assert "dipc_paper_s7: " in out and "panda_small_s1: " in out
    for cell, name in [
        ("abcdef22cccc", "dipc_paper_s7"),
        ("cmp-panda-0002", "panda_small_s1"),
        ("dipc/dipc_paper/7", "dipc_paper_s7"),
        ("abcdef33", "panda_small_s1"),
    ]:
        assert view_command(_args(tmp_path, cell)) == 0
        assert capsys.readouterr().out.splitlines()[0].endswith(f"{name}.rrd"), cell
    with pytest.raises(UsageError, match="matches several recordings"):
        view_command(_args(tmp_path, "abcdef"))  # a key prefix shared by both recordings
    with pytest.raises(UsageError, match="available: dipc_paper_s7, panda_small_s1"):
        view_command(_args(tmp_path, "ur5/ur5_reach/0"))


def test_view_cli_errors(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    from hccbench.cli import main

    assert main(["view", str(tmp_path / "missing")]) == 2
    assert "does not exist" in capsys.readouterr().err
    assert main(["view", str(tmp_path)]) == 2
    assert "no recordings" in capsys.readouterr().err
