"""Provenance of a generated report: the commit and whether the tree was clean, versions, a machine summary.

One helper for every report generator (``hccbench.paper``, ``hccbench.bench``; the sweep reports can adopt
it). A committed report must say what produced it, and nothing in it may depend on where it was produced:

* :func:`git_state` reads the commit of the checkout that holds this package and whether its tree is clean
  (``git status --porcelain``: modified tracked files and untracked files that ``.gitignore`` does not
  ignore). A report from a modified tree cannot be traced to a commit: :func:`require_clean` refuses it with
  one line naming the changed files, unless the caller passes ``--allow-dirty``; the report then carries the
  commit as ``<sha>+dirty`` and a banner (:func:`dirty_banner`). Outside a git checkout (an installed wheel)
  the commit is ``unknown`` and there is nothing to check.
* :func:`machine` describes the hardware and BLAS without host or user names.
* :func:`portable_text` / :func:`portable` rewrite machine paths: the repository's own paths become
  repository-relative, an installed package's ``<site-packages>/...``, the temporary folder ``<tmp>/...``
  and the home folder ``~/...``.

No function here prints; failures of ``git`` are reported as an ``unknown`` state, never raised.
"""

from __future__ import annotations

import datetime as _dt
import os
import platform
import re
import subprocess
import sys
import sysconfig
import tempfile
from collections.abc import Iterable
from dataclasses import dataclass, field
from importlib import metadata
from pathlib import Path
from typing import Any

from hccbench.errors import UsageError

PACKAGE_DIR = Path(__file__).resolve().parent
# Distributions whose versions a report states (those absent are left out).
DISTRIBUTIONS: tuple[str, ...] = (
    "hccbench",
    "hccbench-robots",
    "hccbench-solvers",
    "hccbench-tasks",
    "numpy",
    "scipy",
    "pin",
    "clarabel",
    "scs",
    "cvxpy",
    "qpsolvers",
    "daqp",
    "matplotlib",
    "rerun-sdk",
)
GIT_TIMEOUT_S = 10.0  # s, per git call
MAX_LISTED = 5  # changed files named in a refusal


@dataclass(frozen=True)
class GitState:
    """The checkout a report is generated from.

    Attributes:
        commit: Full commit id (None: not a git checkout, or git failed).
        dirty: Whether the tree differs from the commit (tracked changes or untracked, non-ignored files).
        changed: ``git status --porcelain`` paths, repository-relative.
        root: Top level of the work tree (None outside a checkout).
    """

    commit: str | None
    dirty: bool = False
    changed: tuple[str, ...] = field(default_factory=tuple)
    root: Path | None = None

    @property
    def label(self) -> str:
        """``<short sha>``, ``<short sha>+dirty`` or ``unknown``."""
        if not self.commit:
            return "unknown"
        return self.commit[:7] + ("+dirty" if self.dirty else "")

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready summary (no absolute paths)."""
        return {"commit": self.commit, "label": self.label, "dirty": self.dirty, "changed": list(self.changed)}


def _git(args: list[str], cwd: Path) -> str | None:
    """Stdout of one git command in ``cwd`` (None if git is missing, fails or times out)."""
    try:
        p = subprocess.run(["git", *args], cwd=cwd, capture_output=True, text=True, timeout=GIT_TIMEOUT_S)
    except (OSError, subprocess.SubprocessError):
        return None
    return p.stdout if p.returncode == 0 else None


def git_state(where: Path | None = None) -> GitState:
    """Commit and cleanliness of the git work tree holding ``where`` (default: this package).

    Returns:
        The state; ``commit=None`` when ``where`` is not inside a git checkout.
    """
    cwd = Path(where) if where is not None else PACKAGE_DIR
    top = _git(["rev-parse", "--show-toplevel"], cwd)
    sha = _git(["rev-parse", "HEAD"], cwd)
    if not top or not sha:
        return GitState(None)
    status = _git(["status", "--porcelain"], cwd)
    if status is None:
        return GitState(sha.strip(), root=Path(top.strip()))
    changed = tuple(line[3:] for line in status.splitlines() if line.strip())
    return GitState(sha.strip(), bool(changed), changed, Path(top.strip()))


def require_clean(state: GitState, allow_dirty: bool, what: str) -> None:
    """Refuse to write a report from a modified tree unless ``allow_dirty``.

    Args:
        state: :func:`git_state` of the checkout.
        allow_dirty: The caller's explicit ``--allow-dirty``.
        what: The generator, for the message (e.g. ``"python -m hccbench.paper"``).

    Raises:
        UsageError: The tree is dirty and ``allow_dirty`` is false (one line naming the changed files).
    """
    if not state.dirty or allow_dirty:
        return
    names = ", ".join(state.changed[:MAX_LISTED]) + (
        f" and {len(state.changed) - MAX_LISTED} more" if len(state.changed) > MAX_LISTED else ""
    )
    raise UsageError(
        f"{what}: the work tree has uncommitted changes ({names}); commit them first so the report names the "
        "commit that produced it, or pass --allow-dirty to record it as '+dirty'"
    )


def dirty_banner(state: GitState) -> str:
    """A Markdown banner for a report written from a modified tree ('' when clean or unknown)."""
    if not state.dirty:
        return ""
    return (
        f"> **Generated from a modified work tree** (`{state.label}`, `--allow-dirty`): the numbers below are not "
        f"reproducible from commit `{(state.commit or '')[:7]}` alone; changed: "
        + ", ".join(f"`{c}`" for c in state.changed[:MAX_LISTED])
        + (f" and {len(state.changed) - MAX_LISTED} more" if len(state.changed) > MAX_LISTED else "")
        + "."
    )


def versions(dists: Iterable[str] = DISTRIBUTIONS) -> dict[str, str]:
    """Installed versions of ``dists`` (missing ones left out) and of Python."""
    out = {"python": platform.python_version()}
    for d in dists:
        try:
            out[d] = metadata.version(d)
        except metadata.PackageNotFoundError:
            continue
    return out


def _first_line_value(path: str, key: str) -> str | None:
    """Value of the first ``key ... : value`` line of a ``/proc`` file (None if absent)."""
    try:
        with open(path, encoding="utf-8") as fh:
            for line in fh:
                if line.startswith(key):
                    return line.split(":", 1)[1].strip()
    except OSError:
        return None
    return None


# get_corename of the OpenBLAS builds numpy ships (scipy-openblas, 64-bit interface) or a system one.
_CORENAME_SYMBOLS = ("scipy_openblas_get_corename64_", "scipy_openblas_get_corename", "openblas_get_corename")


def openblas_core() -> str | None:
    """The OpenBLAS kernel in use (e.g. ``Haswell``, ``SkylakeX``), None when numpy's BLAS is not OpenBLAS.

    A DYNAMIC_ARCH build picks its kernel at run time (``OPENBLAS_CORETYPE`` overrides it), so the build
    configuration alone does not say which kernel produced a report's numbers.
    """
    import ctypes
    import glob

    try:
        import numpy as np
    except ImportError:
        return None
    base = Path(np.__file__).resolve().parent
    for lib in sorted(glob.glob(str(base.parent / "numpy.libs" / "*openblas*"))):
        try:
            handle = ctypes.CDLL(lib)
        except OSError:
            continue
        for name in _CORENAME_SYMBOLS:
            fn = getattr(handle, name, None)
            if fn is not None:
                fn.restype = ctypes.c_char_p
                core = fn()
                return core.decode() if core else None
    return None


def blas() -> dict[str, Any]:
    """The BLAS numpy uses: name, version, build configuration and the kernel override in force (if any)."""
    out: dict[str, Any] = {}
    try:
        import numpy as np

        cfg = np.show_config(mode="dicts")  # type: ignore[call-arg]
        b = cfg.get("Build Dependencies", {}).get("blas", {})
        out = {k: b[k] for k in ("name", "version") if b.get(k)}
        if b.get("openblas configuration"):
            out["configuration"] = " ".join(str(b["openblas configuration"]).split())
    except Exception:  # noqa: BLE001 - older numpy without mode="dicts": leave it out
        pass
    core = openblas_core()
    if core:
        out["kernel"] = core
    for var in ("OPENBLAS_CORETYPE", "OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        if os.environ.get(var):
            out[var] = os.environ[var]
    return out


def machine() -> dict[str, Any]:
    """Hardware and platform without host or user names: CPU model, logical cores, memory, OS, BLAS."""
    mem_kib = _first_line_value("/proc/meminfo", "MemTotal")
    return {
        "cpu": _first_line_value("/proc/cpuinfo", "model name") or platform.processor() or platform.machine(),
        "logical_cores": os.cpu_count(),
        "memory_gib": round(int(mem_kib.split()[0]) / 1024**2, 1) if mem_kib else None,
        "system": f"{platform.system()} {platform.release()} {platform.machine()}",
        "python": f"{platform.python_implementation()} {platform.python_version()}",
        "blas": blas(),
    }


def provenance(dists: Iterable[str] = DISTRIBUTIONS, state: GitState | None = None) -> dict[str, Any]:
    """The provenance block of a report: git state, versions, machine, UTC date (JSON-ready, portable)."""
    st = state if state is not None else git_state()
    return {
        "git": st.as_dict(),
        "versions": versions(dists),
        "machine": machine(),
        "date": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
    }


def _prefixes(root: Path | None) -> tuple[list[tuple[str, str]], list[str]]:
    """(absolute prefix, replacement) pairs, longest first, and the repository roots, for :func:`portable_text`."""
    top = root if root is not None else git_state().root
    if top is None:
        top = PACKAGE_DIR.parent
    roots = sorted({str(Path(top)).rstrip("/"), str(Path(top).resolve()).rstrip("/")}, key=len, reverse=True)
    pairs: list[tuple[str, str]] = [(r + "/", "") for r in roots]
    paths = sysconfig.get_paths()
    for key, repl in (("purelib", "<site-packages>/"), ("platlib", "<site-packages>/"), ("stdlib", "<stdlib>/")):
        if paths.get(key):
            pairs.append((paths[key].rstrip("/") + "/", repl))
    for base in {tempfile.gettempdir(), os.path.realpath(tempfile.gettempdir())}:
        pairs.append((base.rstrip("/") + "/", "<tmp>/"))
    for base in {sys.prefix, sys.base_prefix}:
        pairs.append((base.rstrip("/") + "/", "<python>/"))
    home = os.path.expanduser("~")
    if home and home != "/":
        pairs.append((home.rstrip("/") + "/", "~/"))
    return sorted(set(pairs), key=lambda p: -len(p[0])), roots


# Any other installed package's directory: ".../site-packages/" or ".../dist-packages/" after an absolute path.
_SITE_RE = re.compile(r"(?:/[^\s/'\"`()\[\]]+)+/(?:site|dist)-packages/")


def _rewrite(text: str, pairs: list[tuple[str, str]], roots: list[str]) -> str:
    for r in roots:  # the bare repository root (e.g. a working directory) is "." (first: it may lie in <tmp>)
        text = re.sub(re.escape(r) + r"(?=$|[\s'\"`),:;\]])", ".", text)
    for prefix, repl in pairs:
        text = text.replace(prefix, repl)
    return _SITE_RE.sub("<site-packages>/", text)


def portable_text(text: str, root: Path | None = None) -> str:
    """``text`` with this machine's absolute paths rewritten (see the module docstring).

    Args:
        text: Any text (a command line, a profile, an error message).
        root: The repository's top level (default: the checkout holding this package, else its parent).
    """
    return _rewrite(text, *_prefixes(root))


def portable(obj: Any, root: Path | None = None) -> Any:
    """:func:`portable_text` applied to every string of a JSON-like structure (dict keys too)."""
    pairs, roots = _prefixes(root)

    def walk(o: Any) -> Any:
        if isinstance(o, str):
            return _rewrite(o, pairs, roots)
        if isinstance(o, dict):
            return {walk(k): walk(v) for k, v in o.items()}
        if isinstance(o, list | tuple):
            return [walk(v) for v in o]
        return o

    return walk(obj)
