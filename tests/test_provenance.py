"""hccbench.provenance: the commit and clean-tree state of a real git checkout, portable paths, no host names."""

from __future__ import annotations

import json
import os
import platform
import shutil
import subprocess
import sys
import sysconfig
import tempfile
from pathlib import Path

import pytest

from hccbench import provenance
from hccbench.errors import UsageError

needs_git = pytest.mark.skipif(shutil.which("git") is None, reason="git is not installed")


def git(repo: Path, *args: str) -> None:
    subprocess.run(
        ["git", "-c", "user.name=t", "-c", "user.email=t@example.org", *args], cwd=repo, check=True, capture_output=True
    )


@pytest.fixture
def repo(tmp_path: Path) -> Path:
    r = tmp_path / "checkout"
    (r / "pkg").mkdir(parents=True)
    (r / "pkg" / "a.py").write_text("x = 1\n")
    (r / ".gitignore").write_text("ignored/\n")
    git(r, "init", "-q")
    git(r, "add", "-A")
    git(r, "commit", "-q", "-m", "first")
    return r


@needs_git
def test_clean_checkout_names_its_commit(repo: Path):
    st = provenance.git_state(repo / "pkg")
    head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=repo, capture_output=True, text=True).stdout.strip()
    assert st.commit == head and not st.dirty and st.changed == ()
    assert st.label == head[:7]
    assert st.root is not None and st.root.resolve() == repo.resolve()
    provenance.require_clean(st, allow_dirty=False, what="gen")  # no error
    assert provenance.dirty_banner(st) == ""


@needs_git
@pytest.mark.parametrize("change", ["modify", "untracked"])
def test_a_changed_tree_is_refused_unless_allowed(repo: Path, change: str):
    if change == "modify":
        (repo / "pkg" / "a.py").write_text("x = 2\n")
        name = "pkg/a.py"
    else:
        (repo / "pkg" / "b.py").write_text("y = 1\n")
        name = "pkg/b.py"
    st = provenance.git_state(repo)
    assert st.dirty and name in st.changed and st.label.endswith("+dirty")
    with pytest.raises(UsageError) as err:
        provenance.require_clean(st, allow_dirty=False, what="python -m gen")
    msg = str(err.value)
    assert "\n" not in msg and name in msg and "--allow-dirty" in msg
    provenance.require_clean(st, allow_dirty=True, what="python -m gen")  # explicit: allowed
    banner = provenance.dirty_banner(st)
    assert "+dirty" in banner and name in banner


@needs_git
def test_ignored_files_do_not_make_the_tree_dirty(repo: Path):
    (repo / "ignored").mkdir()
    (repo / "ignored" / "run.sqlite").write_text("data")
    assert not provenance.git_state(repo).dirty


def test_outside_a_checkout_the_commit_is_unknown(tmp_path: Path):
    st = provenance.git_state(tmp_path)
    if st.commit is not None:  # tmp inside some checkout on this machine: nothing to assert
        pytest.skip("the temporary folder is inside a git work tree")
    assert st.label == "unknown" and not st.dirty
    provenance.require_clean(st, allow_dirty=False, what="gen")


def test_machine_summary_has_no_host_or_user_name():
    m = provenance.machine()
    text = json.dumps(m)
    assert m["logical_cores"] and m["cpu"]
    node = platform.node()
    if node and len(node) > 3:  # a short name ("vm") could occur inside other words
        assert node not in text
    assert "run_by" not in m and "node" not in m


def test_portable_text_rewrites_every_machine_prefix(tmp_path: Path):
    root = tmp_path / "repo"
    site = sysconfig.get_paths()["purelib"]
    tmp = tempfile.gettempdir()
    other = "/somewhere/else/lib/python3.11/" + "site-packages"  # split: the repository's own scan would flag it
    text = (
        f"{root}/hccbench/sim.py:64(step) {site}/numpy/linalg/_linalg.py:1264(eigvalsh) "
        f"--save-runs {tmp}/runs.pkl cwd={root} {other}/scs/__init__.py "
        f"{sys.prefix}/bin/python"
    )
    out = provenance.portable_text(text, root)
    assert "hccbench/sim.py:64(step)" in out.split()
    assert "<site-packages>/numpy/linalg/_linalg.py:1264(eigvalsh)" in out
    assert "<tmp>/runs.pkl" in out and "cwd=." in out
    assert "<site-packages>/scs/__init__.py" in out
    for prefix in (str(root), site, tmp + "/", "/somewhere", sys.prefix + "/"):
        assert prefix not in out, (prefix, out)


def test_portable_walks_json_structures(tmp_path: Path):
    root = tmp_path / "r"
    doc = {"a": [f"{root}/x.py", {"k": f"{root}/y.py", "n": 3}], f"{root}/key": 1.5}
    assert provenance.portable(doc, root) == {"a": ["x.py", {"k": "y.py", "n": 3}], "key": 1.5}


@needs_git
def test_the_paper_generator_refuses_a_modified_checkout(tmp_path: Path, capsys):
    """``python -m hccbench.paper`` on this checkout with an untracked file in it: one line, exit 2, no work."""
    from hccbench import paper

    st = provenance.git_state()
    if st.root is None:
        pytest.skip("hccbench is not running from a git checkout")
    probe = st.root / f"untracked-probe-{os.getpid()}.txt"
    probe.write_text("makes the tree dirty\n")
    try:
        rc = paper.main(["--samples", "5", "--horizon", "5", "--out", str(tmp_path / "out")])
    finally:
        probe.unlink()
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "\n" not in err and "uncommitted changes" in err and "--allow-dirty" in err
    if len(provenance.git_state().changed) < provenance.MAX_LISTED:
        assert probe.name in err
    assert not (tmp_path / "out").exists()  # refused before any run


def test_blas_names_the_openblas_kernel_in_use():
    b = provenance.blas()
    if "openblas" not in str(b.get("name", "")).lower():
        pytest.skip(f"numpy's BLAS is {b.get('name')!r}, not OpenBLAS")
    assert isinstance(b.get("kernel"), str) and b["kernel"], b  # picked at run time by a DYNAMIC_ARCH build
