"""Task-file schema: docs/tasks.md and ``SCHEMA`` agree, malformed files fail on one line, dipc_paper loads.

- Every key documented in docs/tasks.md is a key of :data:`hccbench.taskfile.SCHEMA` and vice versa, with
  the same *required* flag and *type* text; the example of docs/tasks.md uses every key and loads.
- Malformed files (missing key, wrong type, wrong shape, a covariance that is not positive definite, an
  unknown robot, frame, key or section, a TOML syntax error) each raise a one-line
  :class:`~hccbench.errors.TaskFileError` that names the file and the key.
- ``dipc_paper`` loads through the registry and carries the paper's numbers (docs/method.md section 8).
"""

from __future__ import annotations

import re
import tomllib
from pathlib import Path

import numpy as np
import pytest

from hccbench.errors import TaskFileError, UsageError
from hccbench.scenario import build_scenario
from hccbench.taskfile import SCHEMA, TaskStack, load_task_file, resolve_task

ROOT = Path(__file__).resolve().parent.parent
TASKS_MD = ROOT / "docs" / "tasks.md"
PAPER = ROOT / "tasks" / "dipc_paper.toml"


# ---------------------------------------------------------------------------------------- docs/tasks.md
def documented_tables() -> dict[str, dict[str, tuple[bool, str, str]]]:
    """``{section: {key: (required, type, meaning)}}`` from the section tables of docs/tasks.md."""
    text = TASKS_MD.read_text(encoding="utf-8")
    out: dict[str, dict[str, tuple[bool, str, str]]] = {}
    for m in re.finditer(r"^## `\[\[?(\w+)\]\]?`\n(.*?)(?=^## |\Z)", text, re.MULTILINE | re.DOTALL):
        section, body = m.group(1), m.group(2)
        rows = {}
        for line in body.splitlines():
            if not line.startswith("| `"):
                continue
            cells = [c.strip().replace("\\|", "|") for c in re.split(r"(?<!\\)\|", line)[1:-1]]
            assert len(cells) == 4, line
            key, required, kind, meaning = cells
            assert required in ("yes", "no"), line
            rows[key.strip("`")] = (required == "yes", kind, meaning)
        out[section] = rows
    return out


def doc_example() -> str:
    text = TASKS_MD.read_text(encoding="utf-8")
    example = text.split("## Example", 1)[1]
    return re.search(r"```toml\n(.*?)```", example, re.DOTALL).group(1)


def test_docs_document_exactly_the_schema() -> None:
    doc = documented_tables()
    assert list(doc) == list(SCHEMA), "one table per schema section, in schema order"
    for section, keys in SCHEMA.items():
        assert set(doc[section]) == set(keys), (section, set(doc[section]) ^ set(keys))
        for key, (required, kind, _meaning) in keys.items():
            d_required, d_kind, d_meaning = doc[section][key]
            assert d_required == required, f"[{section}] {key}: required column"
            assert d_kind == kind, f"[{section}] {key}: type column {d_kind!r} != {kind!r}"
            assert d_meaning, f"[{section}] {key}: empty meaning"


def test_doc_example_uses_every_key_and_loads(tmp_path: Path) -> None:
    src = doc_example()
    doc = tomllib.loads(src)
    used: dict[str, set[str]] = {}
    for section, table in doc.items():
        tables = table if isinstance(table, list) else [table]
        used[section] = set().union(*(t.keys() for t in tables))
    assert {s: set(k) for s, k in SCHEMA.items()} == used
    path = tmp_path / "every_key.toml"
    path.write_text(src, encoding="utf-8")
    stack = load_task_file(str(path))
    assert isinstance(stack, TaskStack) and [t.name for t in stack.tasks] == ["ee", "cart"]
    assert stack.tasks[0].eps == 3.644 and stack.torque_limit == "robot"


# ---------------------------------------------------------------------------------------- malformed files
def _edit(src: str, old: str, new: str) -> str:
    """Replace the first occurrence of ``old`` at the start of a line."""
    pattern = re.compile("^" + re.escape(old), re.MULTILINE)
    assert pattern.search(src), old
    return pattern.sub(lambda _m: new, src, count=1)


PAPER_SRC = PAPER.read_text(encoding="utf-8")
# (id, line prefix to replace, replacement, key the message must name, text it must contain)
EDITS = [
    ("missing-stack-key", "horizon = 30 ", "# horizon = 30 ", "stack.horizon", "missing required key"),
    ("missing-task-key", "goal = [4.5, 0.0]", "# no goal", "task[0].goal", "missing required key"),
    ("missing-section", "[noise]\nW = [0.03, 0.03, 0.03]", "[limits]\n", "noise", "missing required section"),
    ("wrong-type-int", "horizon = 30", 'horizon = "thirty"', "stack.horizon", "expected an integer >= 2"),
    ("wrong-type-number", "dt = 0.033", 'dt = "fast"', "stack.dt", "expected a number"),
    (
        "wrong-type-bool",
        "prestabilize = true",
        "prestabilize = 1",
        "hcc.prestabilize",
        "expected true or false",
    ),
    (
        "wrong-choice",
        'mode = "intensity"',
        'mode = "variance"',
        "noise.mode",
        "expected one of intensity, per-step",
    ),
    ("wrong-range", "eta = 0.99", "eta = 1.5", "task[0].eta", "a number in (0, 1)"),
    ("wrong-shape-goal", "goal = [4.5, 0.0]", "goal = [4.5]", "task[0].goal", "expected 2 numbers, got 1"),
    (
        "wrong-shape-matrix",
        "q_cov = 0.1",
        "q_cov = [[0.1, 0.0], [0.0, 0.1]]",
        "initial.q_cov",
        "expected an 3 x 3 matrix, got shape [2, 2]",
    ),
    ("wrong-shape-damping", "damping = [1e-4, 0.2]", "damping = [1e-4]", "osc.damping", "one per task"),
    (
        "not-pd",
        "sigma_d = [0.02, 0.01]",
        "sigma_d = [[0.02, 0.05], [0.05, 0.01]]",
        "task[0].sigma_d",
        "not positive definite",
    ),
    ("not-psd", "W = [0.03, 0.03, 0.03]", "W = [0.03, -0.03, 0.03]", "noise.W", "not positive semidefinite"),
    (
        "not-symmetric",
        "sigma_d = [0.02, 0.01]",
        "sigma_d = [[0.02, 0.001], [0.0, 0.01]]",
        "task[0].sigma_d",
        "not symmetric",
    ),
    ("unknown-robot", 'robot = "dipc"', 'robot = "dipcc"', "stack.robot", "robot 'dipcc' is not registered"),
    (
        "unknown-frame",
        'frame = "ee"',
        'frame = "hand"',
        "task[0].frame",
        "has no frame 'hand' (valid: cart, ee",
    ),
    (
        "unknown-key",
        "horizon = 30",
        "horizn = 30",
        "stack.horizn",
        "unknown key (valid in [stack]: robot, description, horizon",
    ),
    ("unknown-task-key", "eta = 0.99", "eta = 0.99\nweight = 2.0", "task[0].weight", "unknown key"),
    ("unknown-section", "[osc]", "[ocs]", "ocs", "unknown section"),
    (
        "bad-joint",
        "joints = [0]",
        "joints = [3]",
        "task[1].joints",
        "expected a list of joint indices in 0..2",
    ),
    ("bad-axis", 'axes = ["x", "z"]', 'axes = ["x", "w"]', "task[0].axes", "axis 'w' is not one of x, y, z"),
    ("duplicate-task", 'name = "cart"', 'name = "ee"', "task[1].name", "unique"),
    ("wrong-noise-model", 'mode = "intensity"', 'model = "torque"', "noise.model", "one of position, actuator"),
    ("wrong-joint-eta", "[osc]", "[limits]\njoint_eta = 1.0\n[osc]", "limits.joint_eta", "a number in (0, 1)"),
    ("mismatch-mass", "[osc]", "[mismatch]\nmass = 1.2\n[osc]", "mismatch.mass", "a number in [0, 1)"),
    ("mismatch-key", "[osc]", "[mismatch]\nmas = 0.1\n[osc]", "mismatch.mas", "unknown key (valid in [mismatch]"),
    ("mismatch-friction", "[osc]", "[mismatch]\nfriction = [1.0, 2.0]\n[osc]", "mismatch.friction", "expected 3"),
    ("mismatch-negative", "[osc]", "[mismatch]\nfriction = -1.0\n[osc]", "mismatch.friction", "a number >= 0"),
    ("mismatch-delay", "[osc]", "[mismatch]\ndelay = 2\n[osc]", "mismatch.delay", "expected 0 or 1"),
    ("mismatch-seed", "[osc]", "[mismatch]\nseed = -3\n[osc]", "mismatch.seed", "an integer >= 0"),
    ("metric-key", "Ru = 1.0", "Ru = {metrik = 0.01}", "task[0].Ru", "only the key 'metric'"),
    ("metric-value", "Ru = 1.0", "Ru = {metric = -1}", "task[0].Ru.metric", "a positive number"),
    ("rqd-shape", "Ru = 1.0", "Rqd = [1.0, 2.0]", "task[0].Rqd", "expected 3 numbers, got 2"),
    ("axes-on-joint", "joints = [0]", 'joints = [0]\naxes = ["x"]', "task[1].axes", "not used by map = joint"),
    ("frame-on-joint", "joints = [0]", 'joints = [0]\nframe = "ee"', "task[1].frame", "not used by map = joint"),
    (
        "orientation-frame",
        'map = "frame"\nframe = "ee"',
        'map = "orientation"\nframe = "hand"',
        "task[0].frame",
        "has no frame 'hand'",
    ),
    ("toml-syntax", "horizon = 30", "horizon = = 30", "stack.horizon", "TOML syntax error"),
    ("toml-syntax-task", "goal = [7.0]", "goal = [7.0", "task[1].goal", "TOML syntax error"),
]
MALFORMED = [(name, _edit(PAPER_SRC, old, new), key, needle) for name, old, new, key, needle in EDITS]


@pytest.mark.parametrize(("src", "key", "needle"), [m[1:] for m in MALFORMED], ids=[m[0] for m in MALFORMED])
def test_malformed_file_gives_one_line(tmp_path: Path, src: str, key: str, needle: str) -> None:
    path = tmp_path / "bad_stack.toml"
    path.write_text(src, encoding="utf-8")
    with pytest.raises(TaskFileError) as exc:
        load_task_file(str(path))
    err = exc.value
    msg = str(err)
    assert "\n" not in msg, msg
    assert msg.startswith(f"{path}: key '{key}': "), msg
    assert needle in msg, msg
    assert (err.path, err.key) == (str(path), key)
    assert isinstance(err, UsageError)  # the CLI turns it into exit code 2


def test_missing_file(tmp_path: Path) -> None:
    with pytest.raises(TaskFileError, match="file not found"):
        load_task_file(str(tmp_path / "nope.toml"))


# ---------------------------------------------------------------------------------------- dipc_paper
def test_dipc_paper_matches_the_paper() -> None:
    stack = resolve_task("dipc_paper")
    assert stack.name == "dipc_paper" and stack.robot == "dipc"
    assert stack.horizon == 30 and stack.dt == pytest.approx(0.033) and stack.substeps == 4
    assert stack.reachable is False
    assert np.allclose(stack.q_mean, [0.0, 1.0472, -0.5236])
    assert np.allclose(stack.q_cov, 0.1 * np.eye(3))
    assert np.allclose(stack.W, np.diag([0.03, 0.03, 0.03])) and stack.noise_mode == "intensity"
    ee, cart = stack.tasks
    assert ee.name == "ee" and ee.map.kind == "frame" and ee.map.target == "ee" and ee.map.axes == (0, 2)
    assert np.allclose(ee.goal, [4.5, 0.0])
    assert np.allclose(ee.sigma_d, np.diag([0.02, 0.01]))
    assert np.allclose(ee.Rx, np.diag([20.0, 20.0, 1.0, 1.0])) and np.allclose(ee.Ru, np.eye(3))
    assert cart.name == "cart" and cart.map.kind == "joint" and cart.map.joints == (0,)
    assert np.allclose(cart.goal, [7.0]) and np.allclose(cart.sigma_d, [[0.02]])
    assert np.allclose(cart.Rx, np.diag([20.0, 1.0])) and np.allclose(cart.Ru, np.eye(3))
    assert ee.eta == cart.eta == 0.99 and ee.eps is None and cart.eps is None
    assert (stack.kp, stack.kd, stack.damping) == (16.0, 8.0, (1e-4, 0.2))
    assert stack.hcc == {
        "prestabilize": True,
        "margin": 0.95,
        "chance_margin": None,
        "preserve": True,
        "hierarchy": "auto",
        "chance": "lmax",
        "chance_state": "full",
        "terminal_chance": False,
        "execution": "reconstruction",
        "target": "reference",
    }
    # the same file by path gives the same stack
    by_path = load_task_file(str(PAPER))
    assert by_path.config() == stack.config()


# ---------------------------------------------------------------------------------------- the issue-12 keys
def _write(tmp_path: Path, src: str) -> str:
    path = tmp_path / "stack.toml"
    path.write_text(src, encoding="utf-8")
    return str(path)


def test_metric_weights_are_the_inertia_at_the_mean(tmp_path: Path) -> None:
    """``Ru = {metric = s}`` is ``s M(μ_q0)⁻¹`` and ``Rqd = {metric = s}`` is ``s M(μ_q0)`` (DIPC, M by CRBA)."""
    from hccbench import registry

    src = _edit(PAPER_SRC, "Ru = 1.0", "Ru = {metric = 0.01}\nRqd = {metric = 0.5}")
    stack = load_task_file(_write(tmp_path, src))
    robot = registry.load("robots", "dipc")()
    M = robot.mass_matrix(stack.q_mean)
    ee, cart = stack.tasks
    np.testing.assert_allclose(ee.Ru @ M, 0.01 * np.eye(3), rtol=0, atol=1e-12)
    np.testing.assert_allclose(ee.Rqd, 0.5 * M, rtol=1e-15, atol=0)
    assert np.allclose(cart.Ru, np.eye(3)) and cart.Rqd is None  # the defaults: identity and no velocity cost
    stack.config()  # JSON-ready


def test_noise_model_limits_and_mismatch_keys(tmp_path: Path) -> None:
    src = _edit(PAPER_SRC, 'mode = "intensity"', 'mode = "intensity"\nmodel = "actuator"')
    src = _edit(
        src,
        "[osc]",
        "[limits]\njoint_limits = true\njoint_eta = 0.9\n\n[mismatch]\nmass = 0.1\n"
        "inertia = 0.2\nfriction = [0.5, 1.0, 1.5]\ndelay = 1\nseed = 7\n\n[osc]",
    )
    stack = load_task_file(_write(tmp_path, src))
    assert stack.noise_model == "actuator" and stack.joint_limits and stack.joint_eta == 0.9
    mm = stack.mismatch
    assert (mm.mass, mm.inertia, mm.friction, mm.delay, mm.seed) == (0.1, 0.2, (0.5, 1.0, 1.5), 1, 7)
    assert stack.config()["mismatch"]["friction"] == [0.5, 1.0, 1.5]
    nominal = resolve_task("dipc_paper")
    assert nominal.noise_model == "position" and nominal.mismatch is None and nominal.joint_eta == 0.95


def test_orientation_task_starts_at_zero(tmp_path: Path) -> None:
    """``map = "orientation"``: ``R_ref`` is the frame's orientation at μ_q0, so ``g(μ_q0) = 0``.

    On panda_reach's tool level, and on a copy whose mean initial configuration differs (the reference moves
    with it).
    """
    from hccbench import registry
    from hccbench.robot import TaskMapSpec

    robot = registry.load("robots", "panda")()
    src = (ROOT / "tasks" / "panda_reach.toml").read_text(encoding="utf-8")
    q1 = robot.q_default + 0.2
    moved = re.sub(r"^q_mean = .*$", f"q_mean = {q1.tolist()}", src, count=1, flags=re.MULTILINE)
    for text, q0 in ((src, robot.q_default), (moved, q1)):
        stack = load_task_file(_write(tmp_path, text))  # loading checks no floor (build_scenario does)
        tool = next(t for t in stack.tasks if t.map.kind == "orientation")
        assert tool.map.axes == (0, 1) and tool.dim == 2
        R0 = robot.frame_rotation(q0, "ee")
        np.testing.assert_allclose(tool.map.reference_rotation(), R0, rtol=0, atol=1e-15)
        assert np.abs(robot.task_value(q0, tool.map)).max() < 1e-12
    assert robot.task_value(robot.q_default, TaskMapSpec("orientation", "ee")).shape == (3,)


def test_actuator_floor_is_checked_on_one_line(tmp_path: Path) -> None:
    """An actuator-noise stack whose bound lies below ``J B W Bᵀ Jᵀ / Δt`` is rejected on one line."""
    src = _edit(PAPER_SRC, 'mode = "intensity"', 'mode = "intensity"\nmodel = "actuator"')
    ok = load_task_file(_write(tmp_path, src))  # (N·m)²·s: the paper's W as a torque noise is far above its floor
    assert ok.noise_model == "actuator"
    build_scenario(ok)  # the one floor check, with the scenario's reference: passes
    bad = _edit(src, "W = [0.03, 0.03, 0.03]", "W = [1e6, 1e6, 1e6]")
    with pytest.raises(TaskFileError) as exc:
        build_scenario(load_task_file(_write(tmp_path, bad)))
    msg = str(exc.value)
    assert "\n" not in msg and "noise floor" in msg and "actuator noise" in msg and "task[" in msg, msg
