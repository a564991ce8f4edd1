"""No stale results: the keys of cells and of the SDP cache cover the code that computes them.

Everything here edits *copies*: a copy of the hccbench package run from a temporary folder (``PYTHONPATH``), a
fixture plugin distribution (``*.dist-info`` with ``top_level.txt``) written into a temporary site folder, and a
copy of a task file. The working tree is never touched.
"""

from __future__ import annotations

import importlib
import os
import shutil
import sqlite3
import subprocess
import sys
from pathlib import Path

import pytest

from hccbench import codehash, harness, suites
from hccbench.codehash import CodeHasher, module_digest, tree_digest

ROOT = Path(__file__).resolve().parents[1]
PAPER_TOML = ROOT / "tasks" / "dipc_paper.toml"


def _write(path: Path, text: str) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text, encoding="utf-8")
    return path


# ---------------------------------------------------------------------------------------------- digests
def test_tree_digest_sees_every_edit_and_ignores_caches(tmp_path):
    a = tmp_path / "a" / "pkg"
    _write(a / "__init__.py", "X = 1\n")
    _write(a / "sub" / "m.py", "def f():\n    return 2\n")
    _write(a / "data" / "robot.urdf", "<robot/>\n")
    base = tree_digest(a)
    # the same files elsewhere: the same digest (relative paths only)
    b = tmp_path / "elsewhere" / "pkg"
    shutil.copytree(a, b)
    assert tree_digest(b) == base
    # caches and hidden files do not count
    _write(b / "__pycache__" / "m.cpython-311.pyc", "junk")
    _write(b / "sub" / "m.pyc", "junk")
    _write(b / ".hidden", "junk")
    assert tree_digest(b) == base
    # a one-byte edit, a package-data edit, a rename and a new file each change it
    edits = [
        lambda p: _write(p / "sub" / "m.py", "def f():\n    return 3\n"),
        lambda p: _write(p / "data" / "robot.urdf", "<robot name='x'/>\n"),
        lambda p: (p / "sub" / "m.py").rename(p / "sub" / "n.py"),
        lambda p: _write(p / "new.py", ""),
    ]
    seen = {base}
    for i, edit in enumerate(edits):
        c = tmp_path / f"c{i}" / "pkg"
        shutil.copytree(a, c)
        edit(c)
        seen.add(tree_digest(c))
    assert len(seen) == 1 + len(edits)


def test_distribution_hash_of_a_plugin_installed_in_a_temp_site(tmp_path, monkeypatch):
    """A fixture distribution (metadata with top_level.txt) whose sources are edited between two hashers."""
    site = tmp_path / "site"
    _write(
        site / "hccbench_fixture_tp-0.1.dist-info" / "METADATA",
        "Metadata-Version: 2.1\nName: hccbench-fixture-tp\nVersion: 0.1\n",
    )
    _write(site / "hccbench_fixture_tp-0.1.dist-info" / "top_level.txt", "hccbench_fixture_tp\n")
    src = _write(site / "hccbench_fixture_tp" / "__init__.py", "GAIN = 1.0\n")
    monkeypatch.syspath_prepend(str(site))
    importlib.invalidate_caches()
    first = CodeHasher()
    h1 = first.distribution("hccbench-fixture-tp")
    assert h1 and h1 == CodeHasher().distribution("hccbench-fixture-tp")
    src.write_text("GAIN = 2.0\n", encoding="utf-8")
    assert first.distribution("hccbench-fixture-tp") == h1  # once per run: a hasher reads each distribution once
    h2 = CodeHasher().distribution("hccbench-fixture-tp")
    assert h2 and h2 != h1  # the next run sees the edit
    # a module named by a plugin's entry point when the distribution is unknown; a single-file module
    single = _write(site / "hccbench_fixture_single.py", "Y = 1\n")
    importlib.invalidate_caches()
    assert CodeHasher().distribution("no-such-dist", ("hccbench_fixture_single",)) == CodeHasher().distribution(
        "other-name", ("hccbench_fixture_single",)
    )
    d1 = module_digest("hccbench_fixture_single")
    single.write_text("Y = 2\n", encoding="utf-8")
    assert d1 and module_digest("hccbench_fixture_single") != d1
    assert CodeHasher().distribution("no-such-dist") == "" and module_digest("hccbench_no_such_module") == ""


def test_cell_code_names_the_plugins_of_the_cell_and_the_task_file(tmp_path):
    suite = suites.get_suite("default")
    p = suites.expand(suite, suites.Filters(tasks=["dipc_paper"], controllers=["osc", "hcc"]))[0]
    by = {c.label: c for c in p.cells}
    hasher = CodeHasher()
    osc = harness.cell_code(hasher, p, by["osc"])
    hcc = harness.cell_code(hasher, p, by["hcc[clarabel]"])
    assert set(osc) == {"hccbench", "hccbench-robots", "hccbench-tasks", "task_file"}
    assert set(hcc) == set(osc) | {"hccbench-solvers"}
    assert osc["hccbench"] == hcc["hccbench"] == hasher.distribution(codehash.HCCBENCH_DIST)
    assert osc["task_file"] == hasher.file(str(PAPER_TOML))
    # a task given by a path of its own: no task distribution, the file's bytes; a comment changes the key only
    copy = tmp_path / "mine.toml"
    copy.write_text(PAPER_TOML.read_text())
    q = suites.expand(suite, suites.Filters(tasks=[str(copy)], controllers=["osc"]))[0]
    k1 = harness.comparison_keys(q, {}, CodeHasher())
    assert "hccbench-tasks" not in k1.configs["osc"]["code"]
    copy.write_text(PAPER_TOML.read_text() + "# a comment\n")
    q2 = suites.expand(suite, suites.Filters(tasks=[str(copy)], controllers=["osc"]))[0]
    assert q2.stack.config() == q.stack.config()
    k2 = harness.comparison_keys(q2, {}, CodeHasher())
    assert k2.cells["osc"] != k1.cells["osc"] and k2.comparison != k1.comparison


# ---------------------------------------------------------------------------------------------- end to end
def _copy_of_hccbench(dst: Path) -> Path:
    shutil.copytree(ROOT / "hccbench", dst / "hccbench", ignore=shutil.ignore_patterns("__pycache__"))
    return dst / "hccbench"


def test_an_edit_of_hccbench_recomputes_cells_and_sdp_preparations(tmp_path):
    """Run from a copy of hccbench: unchanged code reuses the cells and the SDP cache, an edit recomputes both."""
    src = tmp_path / "src"
    pkg = _copy_of_hccbench(src)
    quick = tmp_path / "quick.toml"
    quick.write_text(PAPER_TOML.read_text().replace("horizon = 30", "horizon = 6"))
    out = tmp_path / "out"
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(src), os.environ.get("PYTHONPATH", "")]))
    argv = [sys.executable, "-m", "hccbench.cli", "run", "--task", str(quick), "--controller", "osc,hcc-fast"]
    argv += ["--samples", "6", "--seed", "0", "--jobs", "1", "--plain", "--no-record", "--no-report", "--out", str(out)]

    def run() -> str:
        res = subprocess.run(argv, capture_output=True, text=True, env=env, timeout=600, cwd=tmp_path)
        assert res.returncode == 0, res.stderr
        return res.stderr

    def store() -> list[tuple[str, int, int]]:
        con = sqlite3.connect(out / "results.sqlite")
        rows = con.execute("SELECT label, run_id, attempts FROM cells ORDER BY run_id, label").fetchall()
        con.close()
        return rows

    def prepared(err: str) -> int:
        return err.count("[prepared]")

    err = run()
    assert "3 cells ok, 0 failed, 0 already done" in err and prepared(err) == 1
    assert [r[1] for r in store()] == [1, 1, 1]
    err = run()  # unchanged code: nothing runs again
    assert "0 cells ok, 0 failed, 3 already done" in err and prepared(err) == 0
    assert len(store()) == 3
    with open(pkg / "metrics.py", "a", encoding="utf-8") as fh:  # an edit of the copy (a comment suffices)
        fh.write("\n# an edit\n")
    err = run()
    assert "3 cells ok, 0 failed, 0 already done" in err
    assert prepared(err) == 1  # the SDP preparation was not taken from the cache
    rows = store()
    assert len(rows) == 6 and sorted(r[1] for r in rows) == [1, 1, 1, 3, 3, 3] and {r[2] for r in rows} == {1}
    assert len(list((out / "cache").glob("prepare-*.pkl"))) == 2


@pytest.mark.parametrize("kind", ["robots", "solvers", "tasks", "controllers"])
def test_every_builtin_plugin_has_a_code_hash(kind):
    from hccbench import registry

    hasher = CodeHasher()
    for name in registry.names(kind):
        dist, top = registry.code_source(kind, name)
        assert hasher.distribution(dist, (top,)), (kind, name, dist)
