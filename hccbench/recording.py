"""Rerun recordings of one comparison (one robot, task stack and seed; every controller of it).

A recording is for *looking at* a comparison; the metrics of record live in the results store
(:mod:`hccbench.store`, landscape.md §3.5: ``.rrd`` files are only readable by the same or the next Rerun
minor, so rerun-sdk is pinned and nothing downstream reads them). Everything per stage or per sample is sent
with columnar ``send_columns`` calls, so writing a recording costs a small fraction of the Monte-Carlo
rollouts it draws (see docs/recordings.md for the measured figures).

Contents (docs/recordings.md has the full entity tree), on two timelines, ``step`` (sequence ``k``) and
``sim_time`` (duration ``k Δt`` seconds):

- ``/world``: the robot in 3-D. One robot with its visual meshes follows the noise-free reference
  rollout ``X_ref`` (the "OSC w/o" run, HCC's linearisation trajectory); each controller gets a *ghost*, a
  copy of the robot's collision geometry (its visual geometry when the URDF has none) tinted in the
  controller's colour, that follows the controller's mean joint trajectory ``E[q_k]``. Ghosts rather than
  one full copy per controller keep a Panda comparison at one set of visual meshes (about 10 MB) instead of
  one per controller. Per controller also: the mean end-effector point and path, ``max_samples`` faint
  sample paths of the end effector, and the covariance tube of the first task (Monte-Carlo and, for HCC,
  the linear-model prediction).
- ``/tasks/<task>/<axis>``: mean, mean ± 2σ, HCC's predicted mean ± 2σ, the spline reference and the goal.
- ``/metrics/<task>``: per-stage chance-constraint satisfaction ``P̂(‖x_k − μ̂_k‖ ≤ ε)`` and mean
  distance to the mean ``E‖x_k − μ̂_k‖``.
- ``/terminal/<task>``: the terminal scatter (the paper's Fig. 2) with the ``Σ^d`` ellipse around the HCC
  target.
- ``/summary``: a Markdown table of the controllers (status, runs, times) and of the metrics passed in.

Ellipses and ellipsoids are confidence regions ``{x : (x − μ)ᵀ Σ⁻¹ (x − μ) ≤ χ²_k(η)}`` at the task's
chance level ``η`` with ``k`` the number of drawn axes: if ``x ~ N(μ, Σ)`` a fraction ``η`` of the samples
falls inside.
"""

from __future__ import annotations

import argparse
import contextlib
import hashlib
import os
import re
import shlex
import shutil
import sqlite3
import subprocess
import sys
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from hccbench import style
from hccbench.errors import UsageError
from hccbench.fmt import num, number
from hccbench.hcc.chance import stack_specs
from hccbench.hcc.chi import chi2_quantile
from hccbench.robot import Robot, TaskMapSpec

if TYPE_CHECKING:
    import rerun as rr

    from hccbench.results import ControllerRun
    from hccbench.scenario import Scenario

# Controller colours come from hccbench.style (the report's plots use the same); the noise-free reference is
# grey, the goal white, the HCC target magenta (the viewer's theme is dark).
REFERENCE_RGB = style.REFERENCE
GOAL_RGB = (235, 235, 235)
TARGET_RGB = (200, 0, 200)
GHOST_ALPHA = 110  # of 255
SAMPLE_ALPHA = 70
ELLIPSE_POINTS = 48  # outline vertices per ellipse
# Radii below are negative: Rerun reads them as UI points (screen size), so markers suit any robot's scale.
BAND_SIGMAS = 2.0  # the time-series band is mean ± 2σ
APPLICATION_ID = "hccbench"
FOV_Y_DEG = 45.0  # vertical field of view assumed for the 3-D view's perspective camera
ASPECT = 1.6  # width / height of the 3-D view in the default layout (3/5 of a 16:10 window, top 3/5)
FILL = 1.15  # the robot's bounding box fills 1/FILL of the view


# ---------------------------------------------------------------------------------------------- math
def stage_moments(Z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-stage sample mean and unbiased covariance of a batch of trajectories.

    ``μ̂_k = (1/S) Σ_s z_{s,k}``, ``Σ̂_k = 1/(S−1) Σ_s (z_{s,k} − μ̂_k)(z_{s,k} − μ̂_k)ᵀ`` (zero when S = 1).

    Args:
        Z: (S, K, d) samples.

    Returns:
        ``(mean (K, d), cov (K, d, d))``.
    """
    S = Z.shape[0]
    mu = Z.mean(axis=0)
    D = Z - mu
    cov = np.einsum("ski,skj->kij", D, D) / max(S - 1, 1)
    return mu, cov


def chance_satisfaction(Z: np.ndarray, eps: float) -> np.ndarray:
    """Empirical chance-constraint satisfaction per stage, ``(1/S) Σ_s 1[‖z_{s,k} − μ̂_k‖ ≤ ε]`` (§7).

    Args:
        Z: (S, K, d) samples of the constrained state.
        eps: Radius ε (same units as Z).

    Returns:
        (K,) fractions in [0, 1].
    """
    dist = np.linalg.norm(Z - Z.mean(axis=0), axis=-1)
    return (dist <= eps).mean(axis=0)


def mean_distance(Z: np.ndarray) -> np.ndarray:
    """Mean distance to the mean per stage, ``(1/S) Σ_s ‖z_{s,k} − μ̂_k‖``; (S, K, d) -> (K,)."""
    return np.linalg.norm(Z - Z.mean(axis=0), axis=-1).mean(axis=0)


def confidence_radius(eta: float, dim: int) -> float:
    """Mahalanobis radius ``r = √χ²_dim(η)`` of the η confidence region of a ``dim``-variate normal."""
    return float(np.sqrt(chi2_quantile(eta, dim)))


def ellipse_outlines(means: np.ndarray, covs: np.ndarray, r: float, points: int = ELLIPSE_POINTS) -> np.ndarray:
    """Closed outlines of the ellipses ``{μ + r L u : ‖u‖ = 1}``, ``L Lᵀ = Σ`` (``L = V Λ^{1/2}``, eigh).

    Args:
        means: (K, 2) centres.
        covs: (K, 2, 2) covariances (negative eigenvalues from round-off are clipped to 0).
        r: Radius in standard deviations.
        points: Vertices per outline (the outline has ``points + 1`` rows, the last equal to the first).

    Returns:
        (K, points + 1, 2) outlines.
    """
    ev, V = np.linalg.eigh(0.5 * (covs + np.swapaxes(covs, -1, -2)))
    L = V * np.sqrt(np.clip(ev, 0.0, None))[..., None, :]
    t = np.linspace(0.0, 2.0 * np.pi, points + 1)
    t[-1] = 0.0  # close exactly
    circle = np.stack([np.cos(t), np.sin(t)])  # (2, P)
    return means[:, None, :] + r * np.einsum("kij,jp->kpi", L, circle)


def ellipsoid_axes(covs: np.ndarray, r: float) -> tuple[np.ndarray, np.ndarray]:
    """Half-sizes and orientation of the ellipsoids ``{x : xᵀ Σ⁻¹ x ≤ r²}``.

    ``Σ = V Λ Vᵀ`` with ``det V = +1`` (a proper rotation); half-sizes ``r √λ_j`` along the columns of ``V``.

    Args:
        covs: (K, 3, 3) covariances.
        r: Radius in standard deviations.

    Returns:
        ``(half_sizes (K, 3), quaternions (K, 4) as x, y, z, w)``.
    """
    from scipy.spatial.transform import Rotation

    ev, V = np.linalg.eigh(0.5 * (covs + np.swapaxes(covs, -1, -2)))
    V = V.copy()
    V[..., :, 2] *= np.sign(np.linalg.det(V))[..., None]
    half = r * np.sqrt(np.clip(ev, 0.0, None))
    return half, Rotation.from_matrix(V).as_quat()


def slug(text: str) -> str:
    """Entity-path-safe form of a label, e.g. ``"hcc[clarabel]"`` -> ``"hcc_clarabel"``."""
    s = re.sub(r"[^A-Za-z0-9_.-]+", "_", text).strip("_")
    return s or "run"


def unique_slugs(labels: Sequence[str]) -> list[str]:
    """:func:`slug` of every label, with ``_2``, ``_3``… appended where two labels map to the same slug."""
    out: list[str] = []
    for lab in labels:
        base = s = slug(lab)
        i = 2
        while s in out:
            s = f"{base}_{i}"
            i += 1
        out.append(s)
    return out


# ---------------------------------------------------------------------------------------------- data
@dataclass
class _Stats:
    """Statistics of one controller's valid (non-diverged) runs."""

    label: str
    slug: str
    rgb: tuple[int, int, int]
    valid: np.ndarray  # (S,) bool
    q_mean: np.ndarray  # (K, n) mean joint positions
    task_mean: list[np.ndarray]  # per task (K, d_i)
    task_cov: list[np.ndarray]  # per task (K, d_i, d_i)
    samples: np.ndarray  # indices of the drawn sample runs
    task_states: list[np.ndarray]  # per task (S, K, 2 n_i), every run (diverged ones included)

    @property
    def spread(self) -> bool:
        """Whether there are two or more valid runs (else no covariance, band or satisfaction is drawn)."""
        return int(self.valid.sum()) >= 2


def _axis_names(spec: TaskMapSpec) -> list[str]:
    """Names of a task's position components: ``x``/``y``/``z`` or ``q<j>``."""
    if spec.kind == "joint":
        return [f"q{j}" for j in spec.joints]
    return ["xyz"[a] for a in spec.axes]


def _ee_spec(scenario: Scenario) -> tuple[TaskMapSpec | None, tuple[int, ...] | None]:
    """The point drawn as end effector in 3-D and the axes the first task controls there.

    Returns:
        ``(spec3, axes)``: a 3-axis frame/com map (the first task's frame, else the robot's ``ee`` alias, else
        None) and the first task's Cartesian axes (None when the first task is a joint task).
    """
    first = scenario.stack.tasks[0].map
    if first.kind == "frame":
        return TaskMapSpec("frame", first.target, (0, 1, 2)), first.axes
    if first.kind == "com":
        return TaskMapSpec("com", "", (0, 1, 2)), first.axes
    robot = scenario.robot
    if "ee" in robot.frames or robot.model.existFrame("ee"):
        return TaskMapSpec("frame", "ee", (0, 1, 2)), None
    return None, None


def _positions3(robot: Robot, spec3: TaskMapSpec, Q: np.ndarray) -> np.ndarray:
    """World positions (K, 3) of a frame or of the centre of mass at configurations ``Q`` (K, n), in m."""
    import pinocchio as pin

    model = robot.model
    data = model.createData()
    out = np.empty((Q.shape[0], 3))
    if spec3.kind == "com":
        for k, q in enumerate(Q):
            out[k] = pin.centerOfMass(model, data, q)
        return out
    fid = robot.frame_id(spec3.target)
    for k, q in enumerate(Q):
        pin.framesForwardKinematics(model, data, q)
        out[k] = data.oMf[fid].translation
    return out


def _embed(base3: np.ndarray, axes: tuple[int, ...], values: np.ndarray) -> np.ndarray:
    """``base3`` (..., 3) with the components ``axes`` replaced by ``values`` (..., len(axes))."""
    out = np.array(base3, dtype=float, copy=True)
    out[..., list(axes)] = values
    return out


def _controller_stats(scenario: Scenario, runs: Mapping[str, ControllerRun], max_samples: int) -> list[_Stats]:
    """Moments of every controller that ran (status ok, at least one non-diverged run)."""
    n = scenario.robot.n
    labels = list(runs)
    slugs = unique_slugs(labels)
    out = []
    for label, sl in zip(labels, slugs):
        run = runs[label]
        if run.status != "ok" or run.rollouts is None:
            continue
        valid = ~np.asarray(run.rollouts.diverged, dtype=bool)
        if not valid.any():
            continue
        X = run.rollouts.X[valid]
        ts = run.task_states if run.task_states else scenario.task_states(run.rollouts.X)
        moments = [stage_moments(z[valid]) for z in ts]
        out.append(
            _Stats(
                label=label,
                slug=sl,
                rgb=style.rgb(label),
                valid=valid,
                q_mean=X[..., :n].mean(axis=0),
                task_mean=[m for m, _ in moments],
                task_cov=[c for _, c in moments],
                samples=np.flatnonzero(valid)[: max(max_samples, 0)],
                task_states=[np.asarray(z, dtype=float) for z in ts],
            )
        )
    return out


# ---------------------------------------------------------------------------------------------- robot
@contextlib.contextmanager
def _ros_package_path(robot: Robot) -> Iterator[None]:
    """Temporarily prepend the robot's ``package://`` roots to ``ROS_PACKAGE_PATH``.

    Rerun's URDF importer resolves mesh URIs through it; without it the meshes are silently left out
    (ecosystem.md §2).
    """
    old = os.environ.get("ROS_PACKAGE_PATH")
    extra = robot.ros_package_path()
    if extra:
        os.environ["ROS_PACKAGE_PATH"] = extra + (os.pathsep + old if old else "")
    try:
        yield
    finally:
        if old is None:
            os.environ.pop("ROS_PACKAGE_PATH", None)
        else:
            os.environ["ROS_PACKAGE_PATH"] = old


def _joint_index(robot: Robot) -> list[tuple[str, int]]:
    """``(joint name, q index)`` of every one-DoF joint of the Pinocchio model (locked joints are absent)."""
    m = robot.model
    return [(str(m.names[j]), int(m.joints[j].idx_q)) for j in range(1, m.njoints) if m.joints[j].nq == 1]


def _log_robot(
    rec: rr.RecordingStream,
    robot: Robot,
    base: str,
    frame_prefix: str,
    Q: np.ndarray,
    times: list[Any],
    tint: tuple[int, int, int, int] | None = None,
) -> None:
    """Log one copy of the URDF under entity ``base`` (frames ``frame_prefix + link``), animated along ``Q``.

    The URDF root link is attached to ``tf#/world`` (the 3-D view's frame). The copy uses the visual geometry,
    or, with ``tint`` (a ghost), the collision geometry when the URDF has any, recoloured to ``tint``.
    Joint transforms are one ``send_columns`` per joint at ``base/joints/<joint>``.

    Args:
        rec: Recording stream.
        robot: Robot (URDF path, ``package://`` roots, joint order of ``q``).
        base: Entity path of the copy, e.g. ``/world/robot``.
        frame_prefix: Prefix of the copy's transform frames (unique per copy).
        Q: (K, n) joint positions per step (rad / m).
        times: The ``step`` and ``sim_time`` time columns (K rows).
        tint: RGBA of a ghost, or None for the full visual robot.
    """
    import rerun as rr

    with _ros_package_path(robot):
        tree = rr.urdf.UrdfTree.from_file_path(robot.urdf_path, frame_prefix=frame_prefix)
        chunks = tree.stream().to_chunks()
    geometry = "/visual_geometries/"
    if tint is not None and any("/collision_geometries/" in c.entity_path for c in chunks):
        geometry = "/collision_geometries/"
    keep = [c for c in chunks if "_geometries/" not in c.entity_path or geometry in c.entity_path]
    rec.send_chunks([c.with_entity_path(base + c.entity_path) for c in keep])
    rec.log(
        f"{base}/root",
        rr.Transform3D(parent_frame="tf#/world", child_frame=frame_prefix + tree.root_link().name),
        static=True,
    )
    if tint is not None:
        for c in keep:
            if geometry not in c.entity_path:
                continue
            fields = {f.split(":")[0] for f in c.to_record_batch().schema.names if ":" in f}
            path = base + c.entity_path
            if "Asset3D" in fields:
                rec.log(path, rr.Asset3D.from_fields(albedo_factor=tint), static=True)
            for arch in ("Boxes3D", "Cylinders3D", "Ellipsoids3D", "Capsules3D"):
                if arch in fields:
                    rec.log(path, getattr(rr, arch).from_fields(colors=[tint]), static=True)
            if "Mesh3D" in fields:
                rec.log(path, rr.Mesh3D.from_fields(albedo_factor=tint), static=True)
    for name, iq in _joint_index(robot):
        joint = tree.get_joint_by_name(name)
        if joint is None or joint.joint_type == "fixed":
            continue
        cols = joint.compute_transform_columns(Q[:, iq].tolist(), clamp=False)
        rec.send_columns(f"{base}/joints/{slug(name)}", indexes=times, columns=cols)


# ---------------------------------------------------------------------------------------------- sections
def _series(
    rec: rr.RecordingStream,
    path: str,
    values: np.ndarray,
    times: list[Any],
    rgb: Any,
    name: str,
    width: float,
) -> None:
    """One time series: static style, then the values as one column."""
    import rerun as rr

    rec.log(path, rr.SeriesLines(colors=[rgb], names=[name], widths=[width]), static=True)
    rec.send_columns(path, indexes=times, columns=rr.Scalars.columns(scalars=np.asarray(values, dtype=float)))


def _log_task_series(
    rec: rr.RecordingStream,
    scenario: Scenario,
    stats: list[_Stats],
    runs: Mapping[str, ControllerRun],
    times: list,
) -> None:
    """``/tasks/<task>/<axis>/…``: mean ± 2σ per controller, HCC's prediction, reference and goal."""
    K = scenario.N + 1
    t = np.arange(K) * scenario.stack.dt
    for i, task in enumerate(scenario.stack.tasks):
        ref = np.array([scenario.refs[i](tk)[0] for tk in t])  # (K, n_i)
        for a, ax in enumerate(_axis_names(task.map)):
            root = f"/tasks/{slug(task.name)}/{ax}"
            _series(rec, f"{root}/reference", ref[:, a], times, REFERENCE_RGB, "reference", 1.5)
            _series(rec, f"{root}/goal", np.full(K, task.goal[a]), times, GOAL_RGB, "goal", 1.0)
            for st in stats:
                mu = st.task_mean[i][:, a]
                sd = np.sqrt(np.clip(st.task_cov[i][:, a, a], 0.0, None))
                p = f"{root}/{st.slug}"
                faint = (*st.rgb, 120)
                _series(rec, f"{p}/mean", mu, times, st.rgb, f"{st.label} mean", 2.0)
                if st.spread:
                    _series(rec, f"{p}/upper", mu + BAND_SIGMAS * sd, times, faint, f"{st.label} +2σ", 1.0)
                    _series(rec, f"{p}/lower", mu - BAND_SIGMAS * sd, times, faint, f"{st.label} −2σ", 1.0)
                pred = runs[st.label].predictions.get(task.name)
                if pred is None or pred.mean.shape[0] != K:
                    continue
                pm = pred.mean[:, a]
                ps = np.sqrt(np.clip(pred.cov[:, a, a], 0.0, None))
                dim = (*st.rgb, 200)
                _series(rec, f"{p}/pred_mean", pm, times, dim, f"{st.label} predicted mean", 1.0)
                _series(
                    rec,
                    f"{p}/pred_upper",
                    pm + BAND_SIGMAS * ps,
                    times,
                    dim,
                    f"{st.label} predicted +2σ",
                    0.5,
                )
                _series(
                    rec,
                    f"{p}/pred_lower",
                    pm - BAND_SIGMAS * ps,
                    times,
                    dim,
                    f"{st.label} predicted −2σ",
                    0.5,
                )


def _log_stage_metrics(
    rec: rr.RecordingStream,
    scenario: Scenario,
    stats: list[_Stats],
    runs: Mapping[str, ControllerRun],
    times: list,
) -> None:
    """``/metrics/<task>/{satisfaction,distance}/<controller>`` per stage, and the level η."""
    tasks = scenario.stack.tasks
    specs = stack_specs(scenario.stack)  # radii and constrained part of the task state (docs/method.md §4)
    eps = [s.eps for s in specs]
    K = scenario.N + 1
    for i, task in enumerate(tasks):
        root = f"/metrics/{slug(task.name)}"
        _series(rec, f"{root}/satisfaction/eta", np.full(K, task.eta), times, GOAL_RGB, f"η = {task.eta:g}", 1.0)
        for st in (s for s in stats if s.spread):
            z = specs[i].select(st.task_states[i][st.valid])
            _series(
                rec,
                f"{root}/satisfaction/{st.slug}",
                chance_satisfaction(z, eps[i]),
                times,
                st.rgb,
                f"{st.label} P(‖x−μ‖≤ε={eps[i]:.3g})",
                2.0,
            )
            _series(rec, f"{root}/distance/{st.slug}", mean_distance(z), times, st.rgb, f"{st.label} E‖x−μ‖", 2.0)


def _log_world(
    rec: rr.RecordingStream,
    scenario: Scenario,
    stats: list[_Stats],
    runs: Mapping[str, ControllerRun],
    times: list,
) -> None:
    """``/world``: reference robot, ghosts, EE points and paths, sample paths, tubes, reference path."""
    import rerun as rr

    robot = scenario.robot
    n = robot.n
    K = scenario.N + 1
    rec.log("/world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    X_ref = scenario.X_ref if scenario.X_ref.shape[0] == K else np.repeat(scenario.x0_mean[None], K, axis=0)
    _log_robot(rec, robot, "/world/robot", "reference/", X_ref[:, :n], times)
    for st in stats:
        if np.allclose(st.q_mean, X_ref[:, :n], rtol=0.0, atol=1e-12):
            continue  # e.g. the noise-free "osc w/o" run: the reference robot already shows it
        _log_robot(
            rec,
            robot,
            f"/world/ghosts/{st.slug}",
            f"ghost_{st.slug}/",
            st.q_mean,
            times,
            tint=(*st.rgb, GHOST_ALPHA),
        )
    spec3, axes = _ee_spec(scenario)
    if spec3 is None:
        return
    task0 = scenario.stack.tasks[0]
    n0 = task0.dim
    ref_base = _positions3(robot, spec3, X_ref[:, :n])
    rec.send_columns("/world/reference/ee", indexes=times, columns=rr.Points3D.columns(positions=ref_base))
    rec.log("/world/reference/ee", rr.Points3D.from_fields(colors=[REFERENCE_RGB], radii=[-4.0]), static=True)
    if axes is not None:
        t = np.arange(K) * scenario.stack.dt
        ref_path = _embed(ref_base, axes, np.array([scenario.refs[0](tk)[0] for tk in t]))
        rec.log(
            "/world/reference/path",
            rr.LineStrips3D([ref_path], colors=[REFERENCE_RGB], radii=[-1.5]),
            static=True,
        )
        goal3 = _embed(ref_base[-1], axes, task0.goal)
        target3 = _embed(ref_base[-1], axes, scenario.terminal_targets()[0])
        rec.log("/world/reference/goal", rr.Points3D([goal3], colors=[GOAL_RGB], radii=[-6.0]), static=True)
        rec.log("/world/reference/target", rr.Points3D([target3], colors=[TARGET_RGB], radii=[-5.0]), static=True)
    r_tube = confidence_radius(task0.eta, n0) if axes is not None and n0 in (2, 3) else None
    for st in stats:
        root = f"/world/controllers/{st.slug}"
        run = runs[st.label]
        base = _positions3(robot, spec3, st.q_mean)
        mean3 = base if axes is None else _embed(base, axes, st.task_mean[0][:, :n0])
        rec.send_columns(f"{root}/ee", indexes=times, columns=rr.Points3D.columns(positions=mean3))
        rec.log(f"{root}/ee", rr.Points3D.from_fields(colors=[st.rgb], radii=[-5.0]), static=True)
        rec.log(f"{root}/mean_path", rr.LineStrips3D([mean3], colors=[st.rgb], radii=[-2.0]), static=True)
        if st.samples.size:
            Xs = run.rollouts.X[st.samples][..., :n]  # (m, K, n)
            strips = _positions3(robot, spec3, Xs.reshape(-1, n)).reshape(st.samples.size, K, 3)
            rec.log(
                f"{root}/samples",
                rr.LineStrips3D(list(strips), colors=[(*st.rgb, SAMPLE_ALPHA)], radii=[-0.75]),
                static=True,
            )
        if r_tube is None:
            continue
        tubes = [("tube_mc", mean3, st.task_cov[0][:, :n0, :n0])] if st.spread else []
        pred = run.predictions.get(task0.name)
        if pred is not None and pred.mean.shape[0] == K:
            tubes.append(("tube_pred", _embed(base, axes, pred.mean[:, :n0]), pred.cov[:, :n0, :n0]))
        for name, centres, covs in tubes:
            rgba = (*st.rgb, 255 if name == "tube_mc" else 150)
            path = f"{root}/{name}"
            if n0 == 2:
                outl = ellipse_outlines(centres[:, list(axes)], covs, r_tube)  # (K, P, 2)
                outl3 = _embed(np.repeat(centres[:, None, :], outl.shape[1], axis=1), axes, outl)
                rec.send_columns(path, indexes=times, columns=rr.LineStrips3D.columns(strips=list(outl3)))
                rec.log(path, rr.LineStrips3D.from_fields(colors=[rgba], radii=[-1.5]), static=True)
            else:
                perm = np.argsort(axes)  # task axes -> x, y, z order
                C = covs[:, perm][:, :, perm]
                half, quat = ellipsoid_axes(C, r_tube)
                rec.send_columns(
                    path,
                    indexes=times,
                    columns=rr.Ellipsoids3D.columns(centers=centres, half_sizes=half, quaternions=quat),
                )
                rec.log(
                    path,
                    rr.Ellipsoids3D.from_fields(colors=[rgba], fill_mode="MajorWireframe", line_radii=[-0.75]),
                    static=True,
                )


def _flip(p: np.ndarray) -> np.ndarray:
    """2-D view coordinates of task-plane points: Rerun's 2-D views draw +y downwards, so y is negated."""
    out = np.array(p, dtype=float, copy=True)
    out[..., 1] *= -1.0
    return out


def _log_terminal(
    rec: rr.RecordingStream, scenario: Scenario, stats: list[_Stats], runs: Mapping[str, ControllerRun]
) -> None:
    """``/terminal/<task>``: terminal positions (Fig. 2), Σ^d ellipse around the HCC target, MC ellipses.

    Tasks with two or more axes are drawn on their first two axes (the second one negated, see :func:`_flip`);
    one-axis tasks as a strip plot, one row per controller at height ``−row·h``.
    """
    import rerun as rr

    targets = scenario.terminal_targets()
    for i, task in enumerate(scenario.stack.tasks):
        root = f"/terminal/{slug(task.name)}"
        ni = task.dim
        r2 = confidence_radius(task.eta, min(ni, 2))
        if ni >= 2:
            sel = [0, 1]
            tgt = targets[i][sel]
            sig = task.sigma_d[np.ix_(sel, sel)]
            outline = ellipse_outlines(tgt[None], sig[None], r2)[0]
            rec.log(
                f"{root}/sigma_d",
                rr.LineStrips2D([_flip(outline)], colors=[TARGET_RGB], radii=[-1.5], labels=[f"Σ^d, η = {task.eta:g}"]),
                static=True,
            )
            rec.log(f"{root}/target", rr.Points2D([_flip(tgt)], colors=[TARGET_RGB], radii=[-5.0]), static=True)
            rec.log(
                f"{root}/goal",
                rr.Points2D([_flip(task.goal[sel])], colors=[GOAL_RGB], radii=[-5.0]),
                static=True,
            )
            for st in stats:
                P = st.task_states[i][st.valid, -1, :2]
                p = f"{root}/{st.slug}"
                rec.log(f"{p}/points", rr.Points2D(_flip(P), colors=[(*st.rgb, 160)], radii=[-2.0]), static=True)
                mu, cov = st.task_mean[i][-1, :2], st.task_cov[i][-1, :2, :2]
                rec.log(f"{p}/mean", rr.Points2D([_flip(mu)], colors=[st.rgb], radii=[-5.0]), static=True)
                if st.spread:
                    outl = ellipse_outlines(mu[None], cov[None], r2)[0]
                    rec.log(
                        f"{p}/cov_mc",
                        rr.LineStrips2D([_flip(outl)], colors=[st.rgb], radii=[-1.25]),
                        static=True,
                    )
                pred = runs[st.label].predictions.get(task.name)
                if pred is not None and pred.mean.shape[0] == scenario.N + 1:
                    o = ellipse_outlines(pred.mean[-1:, :2], pred.cov[-1:, :2, :2], r2)[0]
                    rec.log(
                        f"{p}/cov_pred",
                        rr.LineStrips2D([_flip(o)], colors=[(*st.rgb, 150)], radii=[-0.75]),
                        static=True,
                    )
            continue
        vals = [st.task_states[i][st.valid, -1, 0] for st in stats]
        span = float(np.ptp(np.concatenate(vals + [targets[i], task.goal]))) if vals else 1.0
        h = 0.15 * max(span, 1e-3)
        lo = targets[i][0] - r2 * np.sqrt(task.sigma_d[0, 0])
        hi = targets[i][0] + r2 * np.sqrt(task.sigma_d[0, 0])
        ybot = h * max(len(stats), 1)
        bounds = [np.array([[lo, h], [lo, -ybot]]), np.array([[hi, h], [hi, -ybot]])]
        rec.log(
            f"{root}/sigma_d",
            rr.LineStrips2D([_flip(b) for b in bounds], colors=[TARGET_RGB], radii=[-1.5]),
            static=True,
        )
        rec.log(
            f"{root}/target",
            rr.Points2D([_flip([targets[i][0], 0.0])], colors=[TARGET_RGB], radii=[-5.0]),
            static=True,
        )
        rec.log(
            f"{root}/goal",
            rr.Points2D([_flip([task.goal[0], 0.0])], colors=[GOAL_RGB], radii=[-5.0]),
            static=True,
        )
        for row, (st, v) in enumerate(zip(stats, vals), start=1):
            P = np.column_stack([v, np.full(v.shape, -row * h)])
            rec.log(
                f"{root}/{st.slug}/points",
                rr.Points2D(
                    _flip(P),
                    colors=[(*st.rgb, 160)],
                    radii=[-2.0],
                ),
                static=True,
            )
            rec.log(
                f"{root}/{st.slug}/mean",
                rr.Points2D([_flip([v.mean(), -row * h])], colors=[st.rgb], radii=[-5.0]),
                static=True,
            )


def _fmt(v: Any) -> str:
    if isinstance(v, bool | np.bool_ | int | np.integer | float | np.floating):
        return number(v)
    if isinstance(v, list | tuple | np.ndarray):
        items = list(np.asarray(v).ravel()) if isinstance(v, np.ndarray) else list(v)
        return "[" + ", ".join(_fmt(x) for x in items[:8]) + (", …" if len(items) > 8 else "") + "]"
    return str(v).replace("|", "\\|").replace("\n", " ")


def _summary_key(key: str, value: Any) -> bool:
    """Whether a metric goes into the summary table: scalars and short lists, no intervals' bookkeeping."""
    if key.endswith((".ci", ".ci_method")):
        return False
    return not (isinstance(value, list | tuple | np.ndarray) and len(value) > 6)


def _flatten(d: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, Mapping):
            out.update(_flatten(v, key + "."))
        else:
            out[key] = v
    return out


def summary_markdown(
    scenario: Scenario, runs: Mapping[str, ControllerRun], metrics: Mapping[str, Mapping[str, Any]] | None
) -> str:
    """The ``/summary`` Markdown: scenario, one row per controller, the metrics passed in (a row per key)."""
    st = scenario.stack
    lines = [
        f"# {st.name} on {scenario.robot.name}",
        "",
        f"N = {st.horizon}, Δt = {st.dt:g} s, tasks: "
        + ", ".join(f"{t.name} ({t.map.label()}, η = {t.eta:g})" for t in st.tasks),
        "",
        "| controller | colour | status | runs | diverged | prepare (s) | simulate (s) | message |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for label, run in runs.items():
        S = dv = "–"
        if run.rollouts is not None:
            S, dv = str(run.rollouts.X.shape[0]), str(int(np.sum(run.rollouts.diverged)))
        msg = run.message
        if run.status == "ok" and run.rollouts is not None and bool(np.all(run.rollouts.diverged)):
            msg = (msg + "; " if msg else "") + "every run diverged: nothing drawn"
        lines.append(
            f"| {label} | {style.colour_name(label)} {style.hex_colour(label)} | {run.status} | {S} | {dv} |"
            f" {num(run.prepare_time)} | {num(run.sim_time)} | {_fmt(msg)} |"
        )
    if metrics:
        flat = {lab: _flatten(m) for lab, m in metrics.items()}
        every = {k for m in flat.values() for k in m}
        keys = sorted(k for k in every if all(_summary_key(k, m[k]) for m in flat.values() if k in m))
        labs = list(flat)
        lines += [
            "",
            "## Metrics",
            "",
            "| metric | " + " | ".join(labs) + " |",
            "|---" * (len(labs) + 1) + "|",
        ]
        for k in keys:
            lines.append(f"| {k} | " + " | ".join(_fmt(flat[lab].get(k, "")) for lab in labs) + " |")
    lines += [
        "",
        "Reference robot (full meshes): the noise-free OSC rollout; tinted ghosts: each controller's mean q.",
        "Diverged runs are left out of every statistic and drawing.",
        "Time series: thick = Monte-Carlo mean, thin = mean ± 2σ, faint = HCC's predicted mean ± 2σ;",
        "grey = noise-free reference, white = goal; hover a line for its name.",
    ]
    return "\n".join(lines) + "\n"


def _bounding_box(scenario: Scenario) -> tuple[np.ndarray, np.ndarray]:
    """Lower and upper corners (m) of the joints' and the end effector's positions along the reference."""
    import pinocchio as pin

    spec3, _ = _ee_spec(scenario)
    robot = scenario.robot
    Q = scenario.X_ref[:, : robot.n] if scenario.X_ref.size else scenario.q_mean[None]
    data = robot.model.createData()
    pts = [np.zeros((1, 3))]
    for q in Q[:: max(1, len(Q) // 6)]:  # a few configurations suffice for a bounding box
        pin.forwardKinematics(robot.model, data, q)
        pts.append(np.array([M.translation for M in data.oMi]))
    if spec3 is not None:
        pts.append(_positions3(robot, spec3, Q))
    P = np.vstack(pts)
    return P.min(axis=0), P.max(axis=0)


def eye_pose(scenario: Scenario) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    """Camera position and look target (m) so that the robot and its reference motion fill the 3-D view.

    The eye looks at the centre ``c`` of the bounding box ``[lo, hi]`` of the joints and the end-effector path
    along the reference rollout (:func:`_bounding_box`). For a planar robot it looks straight along the plane's
    normal (``+y`` for the x-z DIPC) from the distance at which the box's in-plane extent ``(w, h)`` fills the
    view: ``d = FILL · max(h, w / ASPECT) / (2 tan(FOV_Y / 2))`` in front of the box. Other robots are seen
    from ``c + d u``, ``u = (1.2, −1, 0.8)/‖·‖``, with ``d`` the same rule applied to the box diagonal.
    """
    lo, hi = _bounding_box(scenario)
    c = 0.5 * (lo + hi)
    planar = scenario.robot.planar
    scale = FILL / (2.0 * np.tan(np.deg2rad(FOV_Y_DEG) / 2.0))
    if planar is not None and len(planar) == 2:
        normal = ({0, 1, 2} - set(planar)).pop()
        w, h = (max(float(hi[a] - lo[a]), 0.3) for a in sorted(planar, key=lambda a: a == 2))  # (horizontal, z)
        u = np.zeros(3)
        u[normal] = -1.0
        dist = scale * max(h, w / ASPECT) + 0.5 * float(hi[normal] - lo[normal])
    else:
        u = np.array([1.2, -1.0, 0.8])
        u /= np.linalg.norm(u)
        dist = scale * max(float(np.linalg.norm(hi - lo)), 0.6)
    eye = c + dist * u
    return (float(eye[0]), float(eye[1]), float(eye[2])), (float(c[0]), float(c[1]), float(c[2]))


def colour_key(runs: Mapping[str, ControllerRun]) -> str:
    """One Markdown line naming each controller's colour (the time-series views hide their crowded legends)."""
    return "Colours as in the report: " + " · ".join(f"**{lab}** {style.colour_name(lab)}" for lab in runs)


def default_blueprint(scenario: Scenario) -> Any:
    """The default layout: 3-D and terminal 2-D views on the left, task series and metrics on the right.

    Time-series views hide their legends (with several controllers they covered most of the plot); the colour
    key is a small text view above them (``/colours``, :func:`colour_key`), and hovering names a series.

    Returns:
        A ``rerun.blueprint.Blueprint``.
    """
    import rerun.blueprint as rrb

    hidden = rrb.PlotLegend(visible=False)
    tasks = scenario.stack.tasks
    task_tabs = [
        rrb.Vertical(
            *[
                rrb.TimeSeriesView(origin=f"/tasks/{slug(t.name)}/{ax}", name=f"{t.name} {ax}", plot_legend=hidden)
                for ax in _axis_names(t.map)
            ],
            name=t.name,
        )
        for t in tasks
    ]
    metric_tabs = []
    for t in tasks:
        metric_tabs.append(
            rrb.TimeSeriesView(
                origin=f"/metrics/{slug(t.name)}/satisfaction", name=f"{t.name} chance satisfaction", plot_legend=hidden
            )
        )
        metric_tabs.append(
            rrb.TimeSeriesView(origin=f"/metrics/{slug(t.name)}/distance", name=f"{t.name} E‖x−μ‖", plot_legend=hidden)
        )
    terminal_tabs = [rrb.Spatial2DView(origin=f"/terminal/{slug(t.name)}", name=f"terminal {t.name}") for t in tasks]
    terminal_tabs.append(rrb.TextDocumentView(origin="/summary", name="summary"))
    position, target = eye_pose(scenario)
    eye = rrb.EyeControls3D(position=position, look_target=target, eye_up=(0.0, 0.0, 1.0))
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(
                rrb.Spatial3DView(origin="/world", name="robot, samples and tubes", eye_controls=eye),
                rrb.Tabs(*terminal_tabs),
                row_shares=[3, 2],
            ),
            rrb.Vertical(
                rrb.TextDocumentView(origin="/colours", name="colours"),
                rrb.Tabs(*task_tabs),
                rrb.Tabs(*metric_tabs),
                row_shares=[2, 7, 5],
            ),
            column_shares=[3, 2],
        ),
        collapse_panels=True,
    )


# ---------------------------------------------------------------------------------------------- public
def write_recording(
    path: str,
    scenario: Scenario,
    runs: dict[str, ControllerRun],
    metrics: dict[str, dict] | None = None,
    max_samples: int = 8,
) -> str:
    """Write one ``.rrd`` recording of a comparison (one robot, task stack and seed; several controllers).

    Args:
        path: Output file (parent folders are created). The recording id is its stem plus 8 hex digits of
            the SHA-1 of its absolute path, so recordings of the same cell from two run directories stay
            apart when opened together.
        scenario: The comparison's scenario (robot, stack, references, noise-free reference rollout).
        runs: Controller runs by label, in display order; runs without rollouts (failed status) appear only
            in the summary. Diverged runs are left out of every statistic (docs/method.md §7).
        metrics: Optional per-label metrics (JSON-ready, possibly nested dicts) shown in the summary table.
        max_samples: Sample rollouts drawn as faint end-effector paths per controller.

    Returns:
        ``path``.
    """
    import rerun as rr

    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    digest = hashlib.sha1(str(out.resolve()).encode()).hexdigest()[:8]
    rec = rr.RecordingStream(APPLICATION_ID, recording_id=f"{out.stem}-{digest}")
    rec.save(str(out), default_blueprint=default_blueprint(scenario))
    try:
        rec.send_recording_name(f"{scenario.stack.name} / {scenario.robot.name} / {out.stem}")
        K = scenario.N + 1
        steps = np.arange(K)
        times = [
            rr.TimeColumn("step", sequence=steps),
            rr.TimeColumn("sim_time", duration=steps * scenario.stack.dt),
        ]
        stats = _controller_stats(scenario, runs, max_samples)
        rec.log(
            "/summary",
            rr.TextDocument(summary_markdown(scenario, runs, metrics), media_type="text/markdown"),
            static=True,
        )
        rec.log("/colours", rr.TextDocument(colour_key(runs), media_type="text/markdown"), static=True)
        _log_world(rec, scenario, stats, runs, times)
        _log_task_series(rec, scenario, stats, runs, times)
        _log_stage_metrics(rec, scenario, stats, runs, times)
        _log_terminal(rec, scenario, stats, runs)
    finally:
        rec.flush()
        rec.disconnect()
    return str(out)


# ---------------------------------------------------------------------------------------------- view
@dataclass(frozen=True)
class RecordingEntry:
    """One recording of a run directory and the names it answers to (``hccbench view DIR CELL``)."""

    path: Path
    names: frozenset[str]

    @property
    def name(self) -> str:
        """Short name shown in listings: the file stem."""
        return self.path.stem


def _store_rows(db: Path) -> list[dict[str, Any]] | None:
    """``cells`` rows with a recording (read-only); None if the store or the column is missing."""
    if not db.is_file():
        return None
    try:
        conn = sqlite3.connect(f"file:{db}?mode=ro", uri=True)
    except sqlite3.Error:
        return None
    try:
        conn.row_factory = sqlite3.Row
        cols = {r[1] for r in conn.execute("PRAGMA table_info(cells)")}
        if "recording_path" not in cols:
            return None
        wanted = [
            c for c in ("cell_key", "comparison_key", "robot", "task", "seed", "label", "recording_path") if c in cols
        ]
        q = f"SELECT {', '.join(wanted)} FROM cells WHERE recording_path IS NOT NULL AND recording_path != ''"
        return [dict(r) for r in conn.execute(q)]
    except sqlite3.Error:
        return None
    finally:
        conn.close()


def find_recordings(directory: str | os.PathLike[str]) -> list[RecordingEntry]:
    """The recordings of a run directory.

    Reads ``DIR/results.sqlite`` (table ``cells``, column ``recording_path``, relative paths taken relative to
    DIR); without a store, globs ``DIR/recordings/*.rrd``. A recording answers to its file stem and file name,
    to the ``cell_key``/``comparison_key`` of its cells, and to ``robot/task/seed``.

    Raises:
        UsageError: DIR does not exist.
    """
    d = Path(directory)
    if not d.is_dir():
        raise UsageError(f"run directory '{directory}' does not exist")
    rows = _store_rows(d / "results.sqlite")
    entries: dict[Path, set[str]] = {}
    if rows is None:
        for p in sorted((d / "recordings").glob("*.rrd")):
            entries[p.resolve()] = {p.stem, p.name}
    else:
        for r in rows:
            p = Path(r["recording_path"])
            p = (p if p.is_absolute() else d / p).resolve()
            if not p.is_file():
                continue
            names = entries.setdefault(p, {p.stem, p.name})
            for k in ("cell_key", "comparison_key"):
                if r.get(k):
                    names.add(str(r[k]))
            if all(r.get(k) is not None for k in ("robot", "task", "seed")):
                names.add(f"{r['robot']}/{r['task']}/{r['seed']}")
    return [RecordingEntry(p, frozenset(n)) for p, n in sorted(entries.items(), key=lambda e: e[0].name)]


def select_recording(entries: Sequence[RecordingEntry], cell: str) -> RecordingEntry:
    """The recording named ``cell`` (exact name, else a unique prefix of at least 6 characters of a key).

    Raises:
        UsageError: No or several matches (the message lists the available recordings).
    """
    exact = [e for e in entries if cell in e.names]
    if len(exact) == 1:
        return exact[0]
    pref = [e for e in entries if len(cell) >= 6 and any(n.startswith(cell) for n in e.names)] if not exact else exact
    if len(pref) == 1:
        return pref[0]
    avail = ", ".join(e.name for e in entries) or "none"
    what = "matches several recordings" if pref else "is not a recording of this run"
    raise UsageError(f"cell '{cell}' {what} (available: {avail})")


def rerun_executable() -> str:
    """``rerun`` if it is on PATH, else the one next to this interpreter (the venv's bin/)."""
    if shutil.which("rerun"):
        return "rerun"
    local = Path(sys.executable).parent / "rerun"
    return str(local) if local.exists() else "rerun"


def display_available() -> bool:
    """Whether a viewer window can open (``DISPLAY`` or ``WAYLAND_DISPLAY`` set)."""
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def view_command(args: argparse.Namespace) -> int:
    """``hccbench view DIR [CELL]``: print the ``rerun`` command of a recording; run it if a display exists.

    Without CELL: the single recording of DIR, or one command per recording when there are several.

    Raises:
        UsageError: DIR missing, no recordings, or an unknown CELL (the message lists the available ones).
    """
    entries = find_recordings(args.dir)
    if not entries:
        raise UsageError(f"no recordings in '{args.dir}' (run `hccbench run --record --out {args.dir}`)")
    cell = getattr(args, "cell", None)
    if cell is None and len(entries) > 1:
        for e in entries:
            print(f"{e.name}: {shlex.join([rerun_executable(), str(e.path)])}")
        print(f"{len(entries)} recordings; pass one of the names above as CELL to open it")
        return 0
    entry = entries[0] if cell is None else select_recording(entries, cell)
    cmd = [rerun_executable(), str(entry.path)]
    print(shlex.join(cmd))
    if not display_available():
        print("no display (DISPLAY / WAYLAND_DISPLAY unset): run the command above where there is one")
        return 0
    return subprocess.run(cmd, check=False).returncode
