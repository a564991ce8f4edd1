"""Hashes of the code and files that compute a cell, for the store's skip keys and the SDP cache (no stale results).

A cell's key (:mod:`hccbench.store`) covers its whole configuration; this module adds what the configuration does
not show: the code that computes it. :class:`CodeHasher` hashes

- a **distribution's sources**: every file of its top-level import packages (the names in the distribution's
  ``top_level.txt``, else the top-level module of the plugin's entry point), found with
  :func:`importlib.util.find_spec`, so an editable install hashes the working tree and a regular one its
  installed files. A package is hashed as the sorted list of (path relative to the package, SHA-256 of the bytes)
  of all its files, package data included (URDFs), ``__pycache__``, ``*.pyc`` and hidden files excluded; a
  top-level module that is a single file is hashed as that file. Paths are relative, so the same code gives the
  same hash on every machine;
- a **file's bytes** (the task file).

The harness asks for ``hccbench`` and the distributions of the plugins a cell uses (robot, task, controller,
SDP back-end; :func:`hccbench.registry.entry_point_distribution`); the solver *versions* are in the key
separately. One :class:`CodeHasher` lives for one run, so each distribution and file is read once per run, and an
edit between two runs is always seen.
"""

from __future__ import annotations

import hashlib
import importlib.util
import os
from importlib.metadata import Distribution, PackageNotFoundError, distribution
from pathlib import Path

HCCBENCH_DIST = "hccbench"
_SKIP_DIRS = {"__pycache__"}
_SKIP_SUFFIXES = (".pyc", ".pyo")


def _file_digest(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def tree_digest(root: Path) -> str:
    """SHA-256 over ``relative path NUL file digest LF`` of every file under ``root``, sorted by path.

    ``__pycache__`` folders, compiled files, hidden files and hidden folders (and ``*.egg-info``) are left out.
    """
    entries: list[str] = []
    for dirpath, dirnames, filenames in os.walk(root):
        dirnames[:] = sorted(
            d for d in dirnames if d not in _SKIP_DIRS and not d.startswith(".") and not d.endswith(".egg-info")
        )
        for name in filenames:
            if name.startswith(".") or name.endswith(_SKIP_SUFFIXES):
                continue
            p = Path(dirpath) / name
            entries.append(f"{p.relative_to(root).as_posix()}\0{_file_digest(p)}\n")
    return hashlib.sha256("".join(sorted(entries)).encode("utf-8")).hexdigest()


def module_digest(top_level: str) -> str:
    """Digest of one top-level import name: its package tree, or its single module file ("" if not importable)."""
    try:
        spec = importlib.util.find_spec(top_level)
    except (ImportError, ValueError):
        return ""
    if spec is None:
        return ""
    if spec.submodule_search_locations:
        parts = [tree_digest(Path(loc)) for loc in spec.submodule_search_locations]
        return hashlib.sha256("\n".join(parts).encode("utf-8")).hexdigest()
    if spec.origin and os.path.isfile(spec.origin):
        return _file_digest(Path(spec.origin))
    return ""


def top_level_names(dist: Distribution) -> list[str]:
    """The top-level import names a distribution installs (from ``top_level.txt``; [] if it has none)."""
    text = dist.read_text("top_level.txt") or ""
    return sorted({line.strip() for line in text.splitlines() if line.strip()})


class CodeHasher:
    """Hashes of distributions and files, each computed once (one instance per run)."""

    def __init__(self) -> None:
        self._dists: dict[str, str] = {}
        self._files: dict[str, str] = {}

    def distribution(self, name: str, modules: tuple[str, ...] = ()) -> str:
        """SHA-256 of a distribution's sources (see the module docstring).

        Args:
            name: Distribution name (e.g. ``hccbench-robots``).
            modules: Top-level import names to hash when the distribution lists none (e.g. the top-level module
                of a plugin's entry point).

        Returns:
            The hex digest; ``""`` when neither the distribution's metadata nor ``modules`` name importable code.
        """
        if name in self._dists:
            return self._dists[name]
        try:
            tops = top_level_names(distribution(name)) or sorted(set(modules))
        except PackageNotFoundError:
            tops = sorted(set(modules))
        parts = [f"{t}\0{module_digest(t)}" for t in tops]
        digest = hashlib.sha256("\n".join(parts).encode("utf-8")).hexdigest() if parts else ""
        self._dists[name] = digest
        return digest

    def file(self, path: str) -> str:
        """SHA-256 of a file's bytes (``""`` for an empty path or a file that is gone)."""
        if not path:
            return ""
        key = os.path.realpath(path)
        if key not in self._files:
            self._files[key] = _file_digest(Path(key)) if os.path.isfile(key) else ""
        return self._files[key]
