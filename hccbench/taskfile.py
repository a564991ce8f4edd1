"""Declarative task stacks (TOML) and their validation.

A task stack fixes everything a comparison needs: the robot, horizon ``N`` and step ``Δt``, the initial
distribution, the noise model, an optional model mismatch of the simulated plant, the ordered tasks (map,
goal, terminal covariance ``Σ^d``, chance level ``η``, weights), the baseline gains and the HCC options.
Every key is declared once in :data:`SCHEMA`; the loader rejects unknown keys, and docs/tasks.md documents
exactly the keys of :data:`SCHEMA` (a test keeps the two equal). Errors name the file, the key and what was
expected, on one line.
"""

from __future__ import annotations

import math
import re
import tomllib
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from hccbench.errors import TaskFileError
from hccbench.hcc import config as hcc_config
from hccbench.hcc.config import HCCConfig
from hccbench.mismatch import Mismatch
from hccbench.robot import TaskMapSpec

# section -> key -> (required, kind, one-line meaning). ``kind`` is used in messages and in docs/tasks.md.
SCHEMA: dict[str, dict[str, tuple[bool, str, str]]] = {
    "stack": {
        "robot": (True, "string", "registered robot name"),
        "description": (False, "string", "one line shown by `hccbench list tasks`"),
        "horizon": (True, "integer >= 2", "number of control intervals N"),
        "dt": (True, "number > 0", "control interval Δt in seconds"),
        "substeps": (False, "integer >= 1", "semi-implicit Euler substeps per interval (default 4)"),
        "reachable": (False, "boolean", "whether all goals are mutually reachable (default true)"),
    },
    "initial": {
        "q_mean": (False, 'list of n numbers or "default"', "mean initial configuration μ_q0 (rad/m)"),
        "q_cov": (True, "number, list of n, or n x n matrix", "initial configuration covariance Σ_q0"),
    },
    "noise": {
        "W": (
            True,
            "number, list of n, or n x n matrix",
            "noise intensity: rad²/s (position model) or (N·m)²·s (actuator); per-step mode: rad², (N·m)²",
        ),
        "mode": (
            False,
            '"intensity" or "per-step"',
            "intensity: W per second of simulated time; per-step: per control interval (E12)",
        ),
        "model": (
            False,
            '"position" or "actuator"',
            "position: x⁺ = F(x, u) + s[I;0]w (S-1, default); actuator: x⁺ = F(x, u + s w)",
        ),
    },
    "limits": {
        "torque": (False, 'number, list of n, or "robot"', "symmetric torque bound |u_j| <= u_max (N·m)"),
        "joint_limits": (
            False,
            "boolean",
            "the robot's joint position limits: hard in HQP, chance-constrained in HCC (default false)",
        ),
        "torque_eta": (False, "number in (0, 1)", "HCC input chance level for torque limits (default 0.95)"),
        "joint_eta": (
            False,
            "number in (0, 1)",
            "HCC chance level per stage and joint of the joint limits (default 0.95)",
        ),
    },
    "mismatch": {
        "mass": (False, "number in [0, 1)", "fraction every link mass is off in the simulated plant (default 0)"),
        "inertia": (False, "number in [0, 1)", "fraction every link rotational inertia is off (default 0)"),
        "friction": (False, "number >= 0 or list of n", "joint viscous friction D of the simulated plant (N·m·s/rad)"),
        "delay": (False, "0 or 1", "actuation delay of the simulated plant in control intervals (default 0)"),
        "seed": (False, "integer >= 0", "seed of the per-link signs of the mass and inertia errors (default 0)"),
    },
    "osc": {
        "kp": (False, "number > 0", "task proportional gain K_p (1/s², default 16)"),
        "kd": (False, "number > 0", "task derivative gain K_d (1/s, default 8)"),
        "damping": (False, "list of m numbers >= 0", "damped-inverse λ per task (default 1e-4, then 0.2)"),
        "posture_damping": (False, "number >= 0", "null-space joint damping K_q (N·m·s/rad, default 0)"),
    },
    "hqp": {
        "damping": (False, "list of m numbers >= 0", "HQP level damping λ_k on ‖q̈ − q̈*_{k−1}‖ (default 0: strict)"),
        "null_damping": (False, "number >= 0", "K_v of the final null-space level q̈ = −K_v q̇ (1/s, default 0)"),
    },
    "hcc": hcc_config.schema(),
    "task": {
        "name": (True, "string", "task name (unique in the stack)"),
        "map": (True, '"frame", "joint", "com" or "orientation"', "kind of task map g_i"),
        "frame": (False, "string", "frame name or alias (map = frame or orientation)"),
        "axes": (
            False,
            'list of "x"/"y"/"z"',
            "selected axes (frame, com) or rotation-vector components (orientation)",
        ),
        "joints": (False, "list of joint indices", "selected joints (map = joint)"),
        "goal": (True, "list of n_i numbers", "goal ϑ^goal_i of the spline reference"),
        "sigma_d": (True, "number, list of n_i, or n_i x n_i matrix", "terminal position covariance bound Σ^d"),
        "eta": (False, "number in (0, 1)", "chance level η_i (default 0.99)"),
        "eps": (False, "number > 0", "chance radius ε_i (default max(χ_{d_i}^{-1}(η_i), ε_{i-1}))"),
        "Rx": (False, "number, list of 2 n_i, or matrix", "task-state weight R_x (default identity)"),
        "Ru": (
            False,
            "number, list of n, matrix, or {metric = s}",
            "joint-torque weight R_u (default identity; metric: s M(μ_q0)⁻¹)",
        ),
        "Rqd": (
            False,
            "number, list of n, matrix, or {metric = s}",
            "joint-velocity weight R_q̇ on q̇ in the level's cost (default 0; metric: s M(μ_q0))",
        ),
    },
}

_CHOICES: dict[tuple[str, str], tuple[str, ...]] = {
    ("noise", "mode"): ("intensity", "per-step"),
    ("noise", "model"): ("position", "actuator"),
    ("task", "map"): ("frame", "joint", "com", "orientation"),
}
SECTIONS = tuple(SCHEMA)


@dataclass(frozen=True)
class TaskSpec:
    """One priority level.

    Attributes:
        name: Task name.
        map: Task map ``g_i``.
        goal: Goal ``ϑ^goal_i`` (n_i,), m or rad.
        sigma_d: Terminal position covariance bound ``Σ^d_i`` (n_i x n_i), m².
        eta: Chance level ``η_i``.
        eps: Chance radius ``ε_i`` (None: the chi rule of docs/method.md section 4).
        Rx: Task-state weight (2 n_i x 2 n_i).
        Ru: Joint-torque weight (n x n).
        Rqd: Joint-velocity weight (n x n) on ``q̇`` in this level's cost (None: 0).
    """

    name: str
    map: TaskMapSpec
    goal: np.ndarray
    sigma_d: np.ndarray
    eta: float = 0.99
    eps: float | None = None
    Rx: np.ndarray | None = None
    Ru: np.ndarray | None = None
    Rqd: np.ndarray | None = None

    @property
    def dim(self) -> int:
        """Task position dimension ``n_i``."""
        return self.map.dim


@dataclass(frozen=True)
class TaskStack:
    """A validated task stack (see :data:`SCHEMA` for the meaning of every field)."""

    name: str
    path: str
    robot: str
    horizon: int
    dt: float
    substeps: int
    reachable: bool
    description: str
    q_mean: np.ndarray | None  # None: the robot's default configuration
    q_cov: np.ndarray
    W: np.ndarray
    noise_mode: str
    tasks: tuple[TaskSpec, ...]
    torque_limit: np.ndarray | str | None = None  # array, "robot", or None (no limits)
    joint_limits: bool = False
    torque_eta: float = 0.95
    kp: float = 16.0
    kd: float = 8.0
    damping: tuple[float, ...] = ()
    posture_damping: float = 0.0
    hqp_damping: tuple[float, ...] | None = None  # None: the strict HQP (no damping)
    hqp_null_damping: float = 0.0
    hcc: HCCConfig = field(default_factory=HCCConfig)
    noise_model: str = "position"  # "position" (S-1) or "actuator" (hccbench.sim)
    joint_eta: float = 0.95  # HCC chance level of the joint position limits (when joint_limits)
    mismatch: Mismatch | None = None  # the simulated plant's mismatch (None: the nominal plant)

    def with_overrides(self, **kw: Any) -> TaskStack:
        """Copy with fields replaced (e.g. ``horizon`` for a shorter suite cell).

        ``hcc`` may be a mapping of ``[hcc]`` options to change (validated against :class:`HCCConfig`).
        """
        over = kw.pop("hcc", None)
        hcc = self.hcc if over is None else hcc_config.from_mapping(over, base=self.hcc)
        return replace(self, hcc=hcc, **kw)

    def config(self) -> dict[str, Any]:
        """JSON-ready full configuration (used for content hashes of cells)."""

        def conv(v: Any) -> Any:
            if isinstance(v, np.ndarray):
                return v.tolist()
            if isinstance(v, TaskMapSpec):
                out = {"kind": v.kind, "target": v.target, "axes": list(v.axes), "joints": list(v.joints)}
                if v.reference:
                    out["reference"] = list(v.reference)
                return out
            if isinstance(v, Mismatch):
                return {k: conv(getattr(v, k)) for k in v.__dataclass_fields__}
            if isinstance(v, tuple | list):
                return [conv(x) for x in v]
            if isinstance(v, Mapping):
                return {k: conv(x) for k, x in sorted(v.items())}
            if isinstance(v, TaskSpec):
                return {k: conv(getattr(v, k)) for k in v.__dataclass_fields__}
            return v

        return {k: conv(getattr(self, k)) for k in self.__dataclass_fields__ if k != "path"}


def _is_number(x: Any) -> bool:
    return isinstance(x, int | float) and not isinstance(x, bool)


class _Ctx:
    """Validation helpers that know the file name for messages."""

    def __init__(self, path: str):
        self.path = path

    def fail(self, key: str, problem: str) -> TaskFileError:
        return TaskFileError(self.path, key, problem)

    def number(self, key: str, v: Any, check: Callable[[float], bool] | None = None, what: str = "") -> float:
        if isinstance(v, bool) or not isinstance(v, int | float):
            raise self.fail(key, f"expected a number, got {type(v).__name__} {v!r}")
        if not math.isfinite(float(v)) or (check is not None and not check(float(v))):
            raise self.fail(key, f"expected {what}, got {v!r}")
        return float(v)

    def vector(self, key: str, v: Any, n: int) -> np.ndarray:
        if not isinstance(v, list) or not all(_is_number(x) for x in v):
            raise self.fail(key, f"expected a list of {n} numbers, got {v!r}")
        if len(v) != n:
            raise self.fail(key, f"expected {n} numbers, got {len(v)}")
        return np.asarray(v, dtype=float)

    def matrix(self, key: str, v: Any, n: int, psd: str = "pd") -> np.ndarray:
        """Scalar -> s I, list -> diag, list of lists -> full; checked symmetric and PD (or PSD)."""
        if isinstance(v, int | float) and not isinstance(v, bool):
            M = float(v) * np.eye(n)
        elif isinstance(v, list) and v and all(isinstance(r, list) for r in v):
            try:
                M = np.asarray(v, dtype=float)
            except (TypeError, ValueError) as exc:
                raise self.fail(key, f"expected an {n} x {n} matrix of numbers") from exc
            if M.shape != (n, n):
                raise self.fail(key, f"expected an {n} x {n} matrix, got shape {list(M.shape)}")
        elif isinstance(v, list):
            M = np.diag(self.vector(key, v, n))
        else:
            expected = f"a number, a list of {n} numbers or an {n} x {n} matrix"
            raise self.fail(key, f"expected {expected}, got {v!r}")
        if not np.all(np.isfinite(M)):
            raise self.fail(key, "contains non-finite values")
        if not np.allclose(M, M.T, atol=1e-12):
            raise self.fail(key, "matrix is not symmetric")
        ev = np.linalg.eigvalsh(M)
        if psd == "pd" and ev.min() <= 0:
            raise self.fail(key, f"matrix is not positive definite (smallest eigenvalue {ev.min():.3g})")
        if psd == "psd" and ev.min() < -1e-12:
            raise self.fail(key, f"matrix is not positive semidefinite (smallest eigenvalue {ev.min():.3g})")
        return M

    def choice(self, section: str, key: str, v: Any) -> str:
        opts = _CHOICES[(section, key)]
        if v not in opts:
            raise self.fail(f"{section}.{key}", f"expected one of {', '.join(opts)}, got {v!r}")
        return str(v)

    def boolean(self, key: str, v: Any) -> bool:
        if not isinstance(v, bool):
            raise self.fail(key, f"expected true or false, got {v!r}")
        return v


def _check_keys(ctx: _Ctx, section: str, table: Any, where: str) -> None:
    if not isinstance(table, dict):
        raise ctx.fail(where, f"expected a table, got {type(table).__name__}")
    valid = SCHEMA[section]
    for k in table:
        if k not in valid:
            raise ctx.fail(f"{where}.{k}", f"unknown key (valid in [{section}]: {', '.join(valid)})")
    for k, (required, kind, _) in valid.items():
        if required and k not in table:
            raise ctx.fail(f"{where}.{k}", f"missing required key ({kind})")


def parse_task_stack(doc: dict[str, Any], path: str, name: str, robot: Any | None = None) -> TaskStack:
    """Validate a parsed TOML document into a :class:`TaskStack`.

    Args:
        doc: Parsed TOML.
        path: File name for messages.
        name: Stack name.
        robot: The robot (for dimension and frame checks); loaded from the registry when None.

    Returns:
        The validated stack.

    Raises:
        TaskFileError: Any malformed or impossible entry (one line naming file and key).
    """
    ctx = _Ctx(path)
    for sec in doc:
        if sec not in SECTIONS:
            valid = ", ".join(x if x != "task" else "[[task]]" for x in SECTIONS)
            raise ctx.fail(sec, f"unknown section (valid: {valid})")
    for sec in ("stack", "initial", "noise"):
        if sec not in doc:
            raise ctx.fail(sec, "missing required section")
    st = doc["stack"]
    _check_keys(ctx, "stack", st, "stack")
    if not isinstance(st["robot"], str):
        raise ctx.fail("stack.robot", f"expected a string, got {st['robot']!r}")
    if robot is None:
        from hccbench import registry
        from hccbench.errors import UnknownPluginError

        try:
            robot = registry.load("robots", st["robot"])()
        except UnknownPluginError as exc:
            raise ctx.fail("stack.robot", str(exc)) from exc
    n = robot.n
    N = st["horizon"]
    if isinstance(N, bool) or not isinstance(N, int) or N < 2:
        raise ctx.fail("stack.horizon", f"expected an integer >= 2, got {N!r}")
    dt = ctx.number("stack.dt", st["dt"], lambda x: x > 0, "a positive number")
    sub = st.get("substeps", 4)
    if isinstance(sub, bool) or not isinstance(sub, int) or sub < 1:
        raise ctx.fail("stack.substeps", f"expected an integer >= 1, got {sub!r}")
    reachable = ctx.boolean("stack.reachable", st.get("reachable", True))

    ini = doc["initial"]
    _check_keys(ctx, "initial", ini, "initial")
    qm = ini.get("q_mean", "default")
    q_mean = None if qm == "default" else ctx.vector("initial.q_mean", qm, n)
    q_cov = ctx.matrix("initial.q_cov", ini["q_cov"], n, psd="psd")

    nz = doc["noise"]
    _check_keys(ctx, "noise", nz, "noise")
    W = ctx.matrix("noise.W", nz["W"], n, psd="psd")
    mode = ctx.choice("noise", "mode", nz.get("mode", "intensity"))
    noise_model = ctx.choice("noise", "model", nz.get("model", "position"))

    lim = doc.get("limits", {})
    _check_keys(ctx, "limits", lim, "limits")
    tl: np.ndarray | str | None = None
    if "torque" in lim:
        t = lim["torque"]
        if t == "robot":
            tl = "robot"
        elif isinstance(t, int | float) and not isinstance(t, bool):
            tl = np.full(n, ctx.number("limits.torque", t, lambda x: x > 0, "a positive number"))
        else:
            tl = ctx.vector("limits.torque", t, n)
            if np.any(tl <= 0):
                raise ctx.fail("limits.torque", f"expected positive bounds, got {t!r}")
    joint_limits = ctx.boolean("limits.joint_limits", lim.get("joint_limits", False))
    teta = ctx.number("limits.torque_eta", lim.get("torque_eta", 0.95), lambda x: 0 < x < 1, "a number in (0, 1)")
    jeta = ctx.number("limits.joint_eta", lim.get("joint_eta", 0.95), lambda x: 0 < x < 1, "a number in (0, 1)")
    mismatch = _parse_mismatch(ctx, doc.get("mismatch"), n)
    q0 = robot.q_default if q_mean is None else q_mean  # where the metric weights and orientation references live

    tasks_doc = doc.get("task")
    if not isinstance(tasks_doc, list) or not tasks_doc:
        raise ctx.fail("task", "expected at least one [[task]] table")
    tasks: list[TaskSpec] = []
    seen: set[str] = set()
    for i, td in enumerate(tasks_doc):
        where = f"task[{i}]"
        _check_keys(ctx, "task", td, where)
        tname = td["name"]
        if not isinstance(tname, str) or tname in seen:
            raise ctx.fail(f"{where}.name", f"expected a unique string, got {tname!r}")
        seen.add(tname)
        kind = ctx.choice("task", "map", td["map"])
        if kind == "joint" and "axes" in td:
            raise ctx.fail(f"{where}.axes", "not used by map = joint (select with joints)")
        if kind != "joint" and "joints" in td:
            raise ctx.fail(f"{where}.joints", f"not used by map = {kind} (select with axes)")
        if kind in ("joint", "com") and "frame" in td:
            raise ctx.fail(f"{where}.frame", f"not used by map = {kind}")
        if kind == "joint":
            js = td.get("joints")
            if not isinstance(js, list) or not js or not all(isinstance(j, int) and 0 <= j < n for j in js):
                expected = f"a list of joint indices in 0..{n - 1}"
                raise ctx.fail(f"{where}.joints", f"expected {expected}, got {js!r}")
            spec = TaskMapSpec("joint", joints=tuple(js))
        else:
            try:
                from hccbench.robot import parse_axes

                axes = parse_axes(td.get("axes", ["x", "y", "z"]))
            except Exception as exc:
                raise ctx.fail(f"{where}.axes", str(exc)) from exc
            if not axes:
                raise ctx.fail(f"{where}.axes", "expected at least one axis")
            target = td.get("frame", "")
            reference: tuple[float, ...] = ()
            if kind in ("frame", "orientation"):
                if not isinstance(target, str) or not target:
                    raise ctx.fail(f"{where}.frame", f"expected a frame name (map = {kind})")
                try:
                    robot.frame_id(target)
                except Exception as exc:
                    raise ctx.fail(f"{where}.frame", str(exc)) from exc
                if kind == "orientation":  # R_ref: the frame's orientation at μ_q0, so that g_i(μ_q0) = 0
                    reference = tuple(float(x) for x in robot.frame_rotation(q0, target).ravel())
            spec = TaskMapSpec(kind, target=target, axes=axes, reference=reference)  # type: ignore[arg-type]
        ni = spec.dim
        goal = ctx.vector(f"{where}.goal", td["goal"], ni)
        sigma_d = ctx.matrix(f"{where}.sigma_d", td["sigma_d"], ni)
        eta = ctx.number(f"{where}.eta", td.get("eta", 0.99), lambda x: 0 < x < 1, "a number in (0, 1)")
        eps = td.get("eps")
        if eps is not None:
            eps = ctx.number(f"{where}.eps", eps, lambda x: x > 0, "a positive number")
        Rx = ctx.matrix(f"{where}.Rx", td.get("Rx", 1.0), 2 * ni, psd="psd")
        Ru = _joint_weight(ctx, f"{where}.Ru", td.get("Ru", 1.0), robot, q0, inverse=True)
        Rqd = None if "Rqd" not in td else _joint_weight(ctx, f"{where}.Rqd", td["Rqd"], robot, q0, inverse=False)
        tasks.append(TaskSpec(tname, spec, goal, sigma_d, eta, eps, Rx, Ru, Rqd))

    osc = doc.get("osc", {})
    _check_keys(ctx, "osc", osc, "osc")
    kp = ctx.number("osc.kp", osc.get("kp", 16.0), lambda x: x > 0, "a positive number")
    kd = ctx.number("osc.kd", osc.get("kd", 8.0), lambda x: x > 0, "a positive number")
    damp = osc.get("damping", [1e-4] + [0.2] * (len(tasks) - 1))
    if not isinstance(damp, list) or len(damp) != len(tasks):
        raise ctx.fail("osc.damping", f"expected a list of {len(tasks)} numbers (one per task), got {damp!r}")
    damping = tuple(ctx.number("osc.damping", d, lambda x: x >= 0, "a number >= 0") for d in damp)
    kq = ctx.number("osc.posture_damping", osc.get("posture_damping", 0.0), lambda x: x >= 0, "a number >= 0")

    hqp = doc.get("hqp", {})
    _check_keys(ctx, "hqp", hqp, "hqp")
    hdamp = hqp.get("damping")
    if hdamp is not None:
        if not isinstance(hdamp, list) or len(hdamp) != len(tasks):
            raise ctx.fail("hqp.damping", f"expected a list of {len(tasks)} numbers (one per task), got {hdamp!r}")
        hdamp = tuple(ctx.number("hqp.damping", d, lambda x: x >= 0, "a number >= 0") for d in hdamp)
    hnull = ctx.number("hqp.null_damping", hqp.get("null_damping", 0.0), lambda x: x >= 0, "a number >= 0")

    hcc_doc = doc.get("hcc", {})
    _check_keys(ctx, "hcc", hcc_doc, "hcc")
    hcc_values: dict[str, Any] = {}
    for k, v in hcc_doc.items():
        if k in ("margin", "chance_margin"):
            hcc_values[k] = ctx.number(f"hcc.{k}", v, lambda x: 0 < x <= 1, "a number in (0, 1]")
        elif problem := hcc_config.check_value(k, v):
            raise ctx.fail(f"hcc.{k}", problem)
        else:
            hcc_values[k] = v
    hcc = hcc_config.from_mapping(hcc_values)

    return TaskStack(
        name=name,
        path=path,
        robot=st["robot"],
        horizon=N,
        dt=dt,
        substeps=sub,
        reachable=reachable,
        description=str(st.get("description", "")),
        q_mean=q_mean,
        q_cov=q_cov,
        W=W,
        noise_mode=mode,
        tasks=tuple(tasks),
        torque_limit=tl,
        joint_limits=joint_limits,
        torque_eta=teta,
        kp=kp,
        kd=kd,
        damping=damping,
        posture_damping=kq,
        hqp_damping=hdamp,
        hqp_null_damping=hnull,
        hcc=hcc,
        noise_model=noise_model,
        joint_eta=jeta,
        mismatch=mismatch,
    )


def _joint_weight(ctx: _Ctx, key: str, v: Any, robot: Any, q0: np.ndarray, inverse: bool) -> np.ndarray:
    """A joint-space weight (n x n, PSD): a matrix entry, or ``{metric = s}``.

    The metric form is ``s M(μ_q0)^{-1}`` for torques (``inverse``; a torque then costs what the joint
    accelerations it causes cost, ``δuᵀ M^{-1} δu``, per N·m² of unit inertia) and ``s M(μ_q0)`` for joint
    velocities (twice the kinetic energy), with ``M`` the robot's inertia (rotor inertia included).
    """
    if isinstance(v, dict):
        if set(v) != {"metric"}:
            raise ctx.fail(key, f"expected a table {{metric = s}} with only the key 'metric', got keys {sorted(v)}")
        scale = ctx.number(f"{key}.metric", v["metric"], lambda x: x > 0, "a positive number")
        M = robot.mass_matrix(q0)
        W = np.linalg.inv(M) if inverse else M
        return scale * 0.5 * (W + W.T)
    return ctx.matrix(key, v, robot.n, psd="psd")


def _parse_mismatch(ctx: _Ctx, doc: Any, n: int) -> Mismatch | None:
    """The ``[mismatch]`` section (None when absent)."""
    if doc is None:
        return None
    _check_keys(ctx, "mismatch", doc, "mismatch")
    frac = lambda x: 0 <= x < 1  # noqa: E731
    mass = ctx.number("mismatch.mass", doc.get("mass", 0.0), frac, "a number in [0, 1)")
    inertia = ctx.number("mismatch.inertia", doc.get("inertia", 0.0), frac, "a number in [0, 1)")
    f = doc.get("friction", 0.0)
    if _is_number(f):
        friction = (ctx.number("mismatch.friction", f, lambda x: x >= 0, "a number >= 0"),)
    else:
        vec = ctx.vector("mismatch.friction", f, n)
        if np.any(vec < 0):
            raise ctx.fail("mismatch.friction", f"expected coefficients >= 0 N·m·s/rad, got {f!r}")
        friction = tuple(float(x) for x in vec)
    delay = doc.get("delay", 0)
    if isinstance(delay, bool) or delay not in (0, 1):
        raise ctx.fail("mismatch.delay", f"expected 0 or 1 control intervals, got {delay!r}")
    seed = doc.get("seed", 0)
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ctx.fail("mismatch.seed", f"expected an integer >= 0, got {seed!r}")
    return Mismatch(mass, inertia, friction if any(friction) else (), int(delay), seed)


_TOML_LINE = re.compile(r"at line (\d+)")
_TOML_HEADER = re.compile(r"^\s*(\[\[?)\s*([A-Za-z0-9_.\-]+)\s*\]")
_TOML_KEY = re.compile(r"^\s*([A-Za-z0-9_\-]+)\s*=")
_TOML_BLANK = re.compile(r"^\s*(#.*)?$")


def _syntax_error_key(text: str, message: str) -> str:
    """The key whose statement holds a TOML syntax error, for the one-line message.

    ``tomllib`` reports only ``(at line L, column C)`` (or "at end of document"), and an unclosed array is
    reported on the line *after* the statement. The faulty statement starts right after the longest prefix
    of whole lines before L that parses; this returns its key, qualified by its table (``stack.horizon``,
    ``task[1].goal``), or ``line K`` when that line assigns no key (e.g. a broken table header).
    """
    lines = text.splitlines()
    m = _TOML_LINE.search(message)
    err_line = int(m.group(1)) if m else len(lines) + 1
    first_bad = 0
    for k in range(min(err_line, len(lines) + 1) - 1, -1, -1):
        try:
            tomllib.loads("\n".join(lines[:k]))
        except tomllib.TOMLDecodeError:
            continue
        first_bad = k
        break
    while first_bad < len(lines) and _TOML_BLANK.match(lines[first_bad]):  # skip blank and comment lines
        first_bad += 1
    if first_bad >= len(lines):
        return "-"
    key = _TOML_KEY.match(lines[first_bad])
    if key is None:
        return f"line {first_bad + 1}"
    table = ""
    arrays: dict[str, int] = {}  # array-of-tables name -> index of the last one seen
    for line in lines[:first_bad]:
        h = _TOML_HEADER.match(line)
        if h is None:
            continue
        name = h.group(2)
        if h.group(1) == "[[":
            arrays[name] = arrays.get(name, -1) + 1
            table = f"{name}[{arrays[name]}]"
        else:
            table = name
    return f"{table}.{key.group(1)}" if table else key.group(1)


def load_task_file(path: str, name: str | None = None, robot: Any | None = None) -> TaskStack:
    """Read and validate a TOML task file.

    The noise floors of the terminal bounds depend on the reference rollout: they are checked once, when the
    scenario is built (:func:`hccbench.scenario.build_scenario`), not here.

    Args:
        path: File path.
        name: Stack name (default: the file stem).
        robot: Robot instance to validate against (default: loaded from the registry).

    Raises:
        TaskFileError: Unreadable file, TOML syntax error, or a bad entry.
    """
    p = Path(path)
    if not p.is_file():
        raise TaskFileError(str(path), "-", "file not found")
    try:
        doc = tomllib.loads(p.read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as exc:
        key = _syntax_error_key(p.read_text(encoding="utf-8"), str(exc))
        raise TaskFileError(str(path), key, f"TOML syntax error: {exc}") from exc
    if robot is None:
        from hccbench import registry
        from hccbench.errors import UnknownPluginError

        rname = doc.get("stack", {}).get("robot") if isinstance(doc.get("stack"), dict) else None
        if isinstance(rname, str):
            try:
                robot = registry.load("robots", rname)()
            except UnknownPluginError as exc:
                raise TaskFileError(str(path), "stack.robot", str(exc)) from exc
    return parse_task_stack(doc, str(path), name or p.stem, robot=robot)


def resolve_task(name_or_path: str) -> TaskStack:
    """A registered task name or a path to a TOML file, loaded and validated.

    Raises:
        UnknownPluginError: Neither a registered name nor an existing ``.toml`` file.
    """
    from hccbench import registry

    if name_or_path.endswith(".toml") or "/" in name_or_path:
        return load_task_file(name_or_path)
    factory = registry.load("tasks", name_or_path)
    stack = factory()
    if not isinstance(stack, TaskStack):
        got = type(stack).__name__
        raise TaskFileError(name_or_path, "-", f"task plugin returned {got}, not a TaskStack")
    return stack
