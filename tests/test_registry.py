"""Plugin registries: names, one-line errors, built-in and third-party entry points, broken plugins, CLI.

The third-party path is exercised for real: the fixture distributions ``tests/fixtures/thirdparty_plugin``
(the robot template of docs/plugins.md, byte for byte) and ``tests/fixtures/broken_plugin`` (a robot and a
solver whose modules raise ImportError) are installed once per module into a temporary directory, and
``hccbench`` runs in subprocesses with ``PYTHONPATH`` pointing there; the venv is never modified.

Install method: ``pip install --no-deps --no-build-isolation --no-index --target TMP`` when the venv can build
wheels (``wheel`` importable or setuptools >= 70.1 with its own ``bdist_wheel``); otherwise the equivalent
with the venv's setuptools reading the same ``pyproject.toml``: ``egg_info --egg-base TMP`` (metadata with
the entry points, which ``importlib.metadata`` reads from ``*.egg-info`` on ``sys.path``) plus
``build_py --build-lib TMP`` (the packages and their package data). Both run on a copy of the fixture so
nothing is written into the repository.
"""

from __future__ import annotations

import importlib.util
import json
import os
import re
import shutil
import subprocess
import sys
import textwrap
import types
from pathlib import Path

import numpy as np
import pytest

from hccbench import __version__, cli, registry
from hccbench.errors import PluginLoadError, UnknownPluginError, UsageError

ROOT = Path(__file__).resolve().parent.parent
FIXTURES = Path(__file__).resolve().parent / "fixtures"
PLUGINS_MD = ROOT / "docs" / "plugins.md"

BUILTIN_DISTS = {
    "robots": "hccbench-robots",
    "solvers": "hccbench-solvers",
    "tasks": "hccbench-tasks",
    "controllers": "hccbench",
    "suites": "hccbench",
}
# a misspelling per kind and the name difflib must suggest
MISSPELT = {
    "robots": ("pand", "panda"),
    "tasks": ("dipc_papr", "dipc_paper"),
    "controllers": ("osx", "osc"),
    "solvers": ("clarabl", "clarabel"),
    "suites": ("defualt", "default"),
}
PLUGIN_MODULES = (
    "hccbench_robots",
    "hccbench_solvers",
    "hccbench_tasks",
    "hccbench.controllers",
    "hccbench_acrobot_tp",
    "hccbench_broken_tp",
    "pinocchio",
)


# ---------------------------------------------------------------------------------------- helpers
def hccbench_cmd() -> list[str]:
    script = Path(sys.executable).with_name("hccbench")
    return [str(script)] if script.exists() else [sys.executable, "-m", "hccbench.cli"]


def run(args: list[str], env: dict[str, str] | None = None) -> subprocess.CompletedProcess[str]:
    return subprocess.run(args, capture_output=True, text=True, env=env, timeout=300, cwd=ROOT)


def run_python(code: str, env: dict[str, str] | None = None) -> subprocess.CompletedProcess[str]:
    return run([sys.executable, "-c", textwrap.dedent(code)], env)


def _can_build_wheels() -> bool:
    if importlib.util.find_spec("wheel") is not None:
        return True
    import setuptools

    major, minor = (int(p) for p in setuptools.__version__.split(".")[:2])
    return (major, minor) >= (70, 1)


def install_fixtures(names: list[str], target: Path, work: Path) -> str:
    """Install fixture distributions into ``target`` (see module docstring); returns the method used."""
    copies = []
    for name in names:
        dst = work / name
        skip = shutil.ignore_patterns("build", "*.egg-info", "__pycache__")
        shutil.copytree(FIXTURES / name, dst, ignore=skip)
        copies.append(dst)
    if _can_build_wheels():
        cmd = [
            sys.executable,
            "-m",
            "pip",
            "install",
            "--no-deps",
            "--no-build-isolation",
            "--no-index",
            "--disable-pip-version-check",
            "-q",
            "--target",
            str(target),
            *map(str, copies),
        ]
        res = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
        assert res.returncode == 0, res.stderr
        return "pip"
    for src in copies:
        cmd = [
            sys.executable,
            "-c",
            "from setuptools import setup; setup()",
            "-q",
            "egg_info",
            "--egg-base",
            str(target),
            "build_py",
            "--build-lib",
            str(target),
        ]
        res = subprocess.run(cmd, capture_output=True, text=True, cwd=src, timeout=300)
        assert res.returncode == 0, res.stderr
    return "setuptools"


@pytest.fixture(scope="module")
def plugin_env(tmp_path_factory: pytest.TempPathFactory) -> dict[str, str]:
    """Environment whose PYTHONPATH holds the installed third-party and broken plugins."""
    target = tmp_path_factory.mktemp("site")
    work = tmp_path_factory.mktemp("src")
    install_fixtures(["thirdparty_plugin", "broken_plugin"], target, work)
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(target), env.get("PYTHONPATH", "")) if p)
    return env


def one_line(text: str) -> str:
    lines = [ln for ln in text.splitlines() if ln.strip()]
    assert len(lines) == 1, f"expected one line, got {lines!r}"
    return lines[0]


# ---------------------------------------------------------------------------------------- unknown names
@pytest.mark.parametrize("kind", registry.KINDS)
def test_unknown_name_message(kind: str) -> None:
    bad, closest = MISSPELT[kind]
    valid = registry.names(kind)
    assert closest in valid
    for call in (registry.load, registry.check_name, registry.distribution):
        with pytest.raises(UnknownPluginError) as exc:
            call(kind, bad)
        err = exc.value
        msg = str(err)
        assert "\n" not in msg
        assert f"'{bad}' is not registered" in msg
        assert f"Did you mean '{closest}'?" in msg
        assert f"(available: {', '.join(valid)})" in msg
        assert f"hccbench.{kind}" in msg
        assert (err.kind, err.name, err.available) == (kind, bad, valid)
        assert isinstance(err, UsageError) and isinstance(err, KeyError)


def test_unknown_name_without_close_match() -> None:
    with pytest.raises(UnknownPluginError) as exc:
        registry.load("robots", "zzzzzzzz")
    assert "Did you mean" not in str(exc.value) and "available: dipc" in str(exc.value)


def test_unknown_kind() -> None:
    with pytest.raises(UsageError) as exc:
        registry.names("robot")
    assert str(exc.value) == "unknown registry kind 'robot' (valid: robots, tasks, controllers, solvers, suites)"


def test_cli_unknown_robot_subprocess() -> None:
    res = run([*hccbench_cmd(), "run", "--robot", "pand"])
    assert res.returncode == 2, (res.stdout, res.stderr)
    line = one_line(res.stderr)
    assert "Traceback" not in res.stderr and res.stdout == ""
    assert "'pand'" in line and "Did you mean 'panda'?" in line
    for name in ("dipc", "panda", "ur5", "z1"):
        assert name in line


@pytest.mark.parametrize(
    "args",
    [
        ["--task", "dipc_papr"],
        ["--controller", "osc,osx"],
        ["--solver", "clarabl"],
        ["--solver", "cvxpy:SCS,clarabl:x"],
        ["--robot", "dipc,pand"],
    ],
)
def test_cli_unknown_names_in_process(args: list[str], capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["run", *args]) == 2
    out = capsys.readouterr()
    line = one_line(out.err)
    assert line.startswith("hccbench: error: ") and "is not registered" in line and "Did you mean" in line
    assert out.out == ""


def test_cli_version_and_help() -> None:
    res = run([*hccbench_cmd(), "--version"])
    assert res.returncode == 0 and __version__ in res.stdout
    res = run([*hccbench_cmd(), "--help"])
    assert res.returncode == 0
    for command in ("list", "run", "report", "export", "view"):
        assert command in res.stdout


# ---------------------------------------------------------------------------------------- built-ins
def test_builtins_come_through_entry_points() -> None:
    for kind, dist in BUILTIN_DISTS.items():
        names = registry.names(kind)
        assert names, kind
        for name in names:
            assert registry.distribution(kind, name) == dist, (kind, name)
    assert {"dipc", "panda", "ur5", "z1"} <= set(registry.names("robots"))
    assert {"hcc", "osc", "hqp"} <= set(registry.names("controllers"))
    assert "clarabel" in registry.names("solvers") and "dipc_paper" in registry.names("tasks")


def test_listing_names_imports_no_plugin(plugin_env: dict[str, str]) -> None:
    """``names`` / ``check_name`` / ``distribution`` read metadata only (checked in a fresh interpreter)."""
    res = run_python(
        f"""
        import json, sys
        from hccbench import registry
        names = {{k: registry.names(k) for k in registry.KINDS}}
        registry.check_name("robots", "panda")
        registry.check_name("robots", "broken_tp")
        dist = registry.distribution("robots", "acrobot_tp")
        loaded = sorted(m for m in sys.modules if m.startswith({PLUGIN_MODULES!r}))
        print(json.dumps({{"names": names, "loaded": loaded, "dist": dist}}))
        """,
        plugin_env,
    )
    assert res.returncode == 0, res.stderr
    out = json.loads(res.stdout)
    assert out["loaded"] == []
    assert {"acrobot_tp", "broken_tp", "dipc", "panda"} <= set(out["names"]["robots"])
    assert "broken_sdp" in out["names"]["solvers"]
    assert out["dist"] == "hccbench-acrobot-tp"


# ---------------------------------------------------------------------------------------- third-party plugins
def test_list_robots_with_plugins(plugin_env: dict[str, str]) -> None:
    res = run([*hccbench_cmd(), "list", "robots", "--json"], plugin_env)
    assert res.returncode == 0, res.stderr
    rows = {r["name"]: r for r in json.loads(res.stdout)}
    tp = rows["acrobot_tp"]
    assert tp["usable"] is True and tp["distribution"] == "hccbench-acrobot-tp" and "reason" not in tp
    assert tp["description"] == "Two-link acrobot from an outside package (plugin template)"
    bad = rows["broken_tp"]
    assert bad["usable"] is False and bad["distribution"] == "hccbench-broken-tp"
    assert "\n" not in bad["reason"] and "hccbench_missing_dependency_xyz" in bad["reason"]
    assert bad["reason"].startswith("import failed: ModuleNotFoundError")
    for name in ("dipc", "panda", "ur5", "z1"):  # the others still list and load
        assert rows[name]["usable"] is True and rows[name]["distribution"] == "hccbench-robots"
    # the human-readable table too
    res = run([*hccbench_cmd(), "list", "robots"], plugin_env)
    assert res.returncode == 0 and "acrobot_tp" in res.stdout and "broken_tp" in res.stdout


def test_list_solvers_json_schema(plugin_env: dict[str, str]) -> None:
    res = run([*hccbench_cmd(), "list", "solvers", "--json"], plugin_env)
    assert res.returncode == 0, res.stderr
    rows = json.loads(res.stdout)
    assert [r["name"] for r in rows] == sorted(r["name"] for r in rows)
    for r in rows:
        assert isinstance(r["name"], str) and isinstance(r["description"], str)
        assert isinstance(r["usable"], bool)
        if r["usable"]:
            assert "reason" not in r
        else:
            assert isinstance(r["reason"], str) and r["reason"] and "\n" not in r["reason"]
    by_name = {r["name"]: r for r in rows}
    assert by_name["clarabel"]["usable"] is True and by_name["clarabel"]["description"]
    broken = by_name["broken_sdp"]
    assert broken["usable"] is False and broken["distribution"] == "hccbench-broken-tp"
    assert broken["reason"] == "import failed: ImportError: broken_sdp needs libunobtainium >= 2.0"


def test_third_party_robot_loads_and_steps(plugin_env: dict[str, str]) -> None:
    res = run_python(
        """
        import json
        import numpy as np
        from hccbench import registry
        from hccbench.errors import PluginLoadError
        from hccbench.robot import TaskMapSpec
        from hccbench.sim import Plant

        out = {}
        try:
            registry.load("robots", "broken_tp")
        except PluginLoadError as exc:
            out["broken"] = [exc.distribution, exc.reason, str(exc)]
        r = registry.load("robots", "acrobot_tp")()
        q, v = r.q_default, np.zeros(r.n)
        M, b = r.mass_matrix(q), r.bias(q, v)
        x1 = Plant(r, 0.01, 4).step(np.concatenate([q, v]), np.zeros(r.n))
        out.update(n=r.n, name=r.name, ee=r.task_value(q, TaskMapSpec("frame", "ee", axes=(0, 2))).tolist(),
                   eig=np.linalg.eigvalsh(M).tolist(), b=b.tolist(), x1=x1.tolist(),
                   fd=(r.forward_dynamics(q, v, np.zeros(r.n)) - np.linalg.solve(M, -b)).tolist(),
                   urdf=r.urdf_path, dipc=registry.load("robots", "dipc")().n)
        print(json.dumps(out))
        """,
        plugin_env,
    )
    assert res.returncode == 0, res.stderr
    out = json.loads(res.stdout)
    assert out["broken"][0] == "hccbench-broken-tp" and "hccbench_missing_dependency_xyz" in out["broken"][1]
    assert "robot 'broken_tp' (from hccbench-broken-tp) failed to load" in out["broken"][2]
    assert out["n"] == 2 and out["name"] == "acrobot_tp" and out["dipc"] == 3  # others still load
    assert out["urdf"].endswith("acrobot.urdf") and os.path.isfile(out["urdf"])  # package data shipped
    # tip of two 1 m links hanging at q = (0.3, -0.2) (rotation about +y swings toward -x)
    t1, t12 = 0.3, 0.1
    assert np.allclose(out["ee"], [-np.sin(t1) - np.sin(t12), -np.cos(t1) - np.cos(t12)], atol=1e-12)
    assert min(out["eig"]) > 0 and np.abs(out["fd"]).max() < 1e-10
    x1 = np.array(out["x1"])
    assert np.all(np.isfinite(x1))
    assert x1[2] < 0  # released at rest at θ1 = 0.3 > 0, gravity swings link 1 back toward θ1 = 0


def test_third_party_task_template_loads(plugin_env: dict[str, str], tmp_path: Path) -> None:
    """The task-file template of docs/plugins.md validates against the installed acrobot robot."""
    path = tmp_path / "acrobot_reach.toml"
    path.write_text(doc_blocks()["template: task-toml"], encoding="utf-8")
    res = run_python(
        f"""
        import json
        from hccbench.taskfile import load_task_file
        s = load_task_file({str(path)!r})
        print(json.dumps({{"robot": s.robot, "tasks": [t.name for t in s.tasks], "N": s.horizon}}))
        """,
        plugin_env,
    )
    assert res.returncode == 0, res.stderr
    assert json.loads(res.stdout) == {"robot": "acrobot_tp", "tasks": ["tip_x", "elbow"], "N": 20}


# ---------------------------------------------------------------------------------------- docs/plugins.md
FENCE = re.compile(r"<!-- (file: [^ ]+|template: [\w-]+) -->\n```\w*\n(.*?)```", re.DOTALL)


def doc_blocks() -> dict[str, str]:
    """Marked code blocks of docs/plugins.md: ``{"file: <path>" | "template: <name>": text}``."""
    return {m.group(1): m.group(2) for m in FENCE.finditer(PLUGINS_MD.read_text(encoding="utf-8"))}


def test_robot_template_is_the_fixture() -> None:
    blocks = doc_blocks()
    files = {k[len("file: ") :]: v for k, v in blocks.items() if k.startswith("file: ")}
    assert set(files) == {
        "tests/fixtures/thirdparty_plugin/pyproject.toml",
        "tests/fixtures/thirdparty_plugin/hccbench_acrobot_tp/__init__.py",
    }
    for rel, text in files.items():
        assert text == (ROOT / rel).read_text(encoding="utf-8"), f"docs/plugins.md block differs from {rel}"
    templates = {"template: task-module", "template: task-toml", "template: controller", "template: solver"}
    assert templates <= set(blocks)


def _exec_template(name: str, module: str) -> types.ModuleType:
    mod = types.ModuleType(module)
    sys.modules[module] = mod  # so that pickle finds the classes
    exec(compile(doc_blocks()[f"template: {name}"], f"docs/plugins.md:{name}", "exec"), mod.__dict__)
    return mod


def test_controller_template_runs() -> None:
    import pickle

    from hccbench.controller import Controller
    from hccbench.scenario import build_scenario
    from hccbench.sim import rollout
    from hccbench.taskfile import resolve_task

    mod = _exec_template("controller", "hccbench_doc_controller_template")
    try:
        assert issubclass(mod.HoldController, Controller) and mod.HoldController.name == "hold-tp"
        sc = build_scenario(resolve_task("dipc_paper"))
        pol = mod.HoldController(kp=25.0).prepare(sc, None)
        assert pol.status == "ok"
        pol = pickle.loads(pickle.dumps(pol))  # policies cross process boundaries
        bank = sc.bank(seed=1, samples=4)
        ro = rollout(sc.plant, pol.policy, sc.initial_states(bank), bank, sc.N)
        assert not ro.diverged.any()
        # the computed-torque PD holds the mean start: the spread stays near the initial one (0.1 rad²)
        q_err = ro.X[:, -1, :3] - sc.q_mean
        assert np.abs(q_err).max() < 2.0
        noise_free = rollout(sc.plant, pol.policy, sc.x0_mean[None], None, sc.N)
        assert np.abs(noise_free.X[0, :, :3] - sc.q_mean).max() < 1e-9  # the equilibrium is held exactly
    finally:
        sys.modules.pop("hccbench_doc_controller_template", None)


def test_solver_template_solves() -> None:
    import scipy.sparse as sp

    from hccbench import conic
    from hccbench.conic import Cone, ConicProblem, SDPSolver, smat, solve_and_verify, svec

    mod = _exec_template("solver", "hccbench_doc_solver_template")
    try:
        assert issubclass(mod.LooseClarabel, SDPSolver)
        assert registry.availability(mod.LooseClarabel) == (True, "")
        # min tr(C X) s.t. tr X = 1, X ⪰ 0  ->  λ_min(C)
        rng = np.random.default_rng(0)
        R = rng.standard_normal((3, 3))
        C = R + R.T
        k = 6
        A = sp.vstack([sp.csc_matrix(svec(np.eye(3))[None, :]), -sp.identity(k)]).tocsc()
        cones = [Cone("zero", 1), Cone("psd", 3)]
        prob = ConicProblem(c=svec(C), A=A, b=np.r_[1.0, np.zeros(k)], cones=cones)
        res = solve_and_verify(mod.LooseClarabel(), prob)
        assert res.status == conic.OPTIMAL
        assert res.verification is not None and res.verification.feasible(1e-6)
        assert abs(res.objective - np.linalg.eigvalsh(C)[0]) < 1e-5
        assert abs(np.trace(smat(res.x, 3)) - 1.0) < 1e-6
        infeasible = ConicProblem(c=svec(C), A=A, b=np.r_[-1.0, np.zeros(k)], cones=prob.cones)
        assert solve_and_verify(mod.LooseClarabel(), infeasible).status == conic.INFEASIBLE
    finally:
        sys.modules.pop("hccbench_doc_solver_template", None)


def test_task_module_template_compiles() -> None:
    src = doc_blocks()["template: task-module"]
    compile(src, "docs/plugins.md:task-module", "exec")
    assert 'load_task_file(str(files("hccbench_acrobot_tasks") / "acrobot_reach.toml")' in src


def test_plugin_load_error_is_not_unknown() -> None:
    """A registered-but-broken plugin is a PluginLoadError (not an UnknownPluginError)."""
    assert not issubclass(PluginLoadError, UnknownPluginError)
    err = PluginLoadError("solvers", "x", "dist-x", "ImportError: nope")
    assert str(err) == "solver 'x' (from dist-x) failed to load: ImportError: nope"
