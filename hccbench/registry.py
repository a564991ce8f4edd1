"""Entry-point registries of robots, tasks, controllers, SDP back-ends and suites.

Five groups: ``hccbench.robots``, ``hccbench.tasks``, ``hccbench.controllers``, ``hccbench.solvers`` and
``hccbench.suites`` (zero-argument factories of :class:`hccbench.suites.Suite`).
Names are read from distribution metadata without importing anything; only the plugin that is chosen is
imported (:func:`load`). Built-in plugins are found through exactly the same mechanism as third-party
ones, so every test run exercises discovery.

A plugin object may declare:

- ``description: str`` (one line shown by ``hccbench list``);
- ``required_modules: tuple[str, ...]`` (checked with :func:`importlib.util.find_spec`, no import);
- ``availability() -> tuple[bool, str]`` (extra checks, e.g. a licence file).

Controllers say whether they use the SDP back-end they are given (:func:`backend_use`): ``uses_sdp = True``
means they solve with it (``--solver`` multiplies them), unless they also declare ``sdp_backend = "fallback"``
(they solve without it and call it only when their own method fails, e.g. ``hcc-fast``).
"""

from __future__ import annotations

import importlib.util
import sys
from dataclasses import dataclass
from importlib.metadata import EntryPoint, entry_points
from typing import Any

from hccbench.errors import PluginLoadError, UnknownPluginError, UsageError

KINDS: tuple[str, ...] = ("robots", "tasks", "controllers", "solvers", "suites")
BACKEND_REQUIRED = "required"  # the controller solves with the SDP back-end (--solver multiplies it)
BACKEND_FALLBACK = "fallback"  # it calls the back-end only when its own method fails (--solver leaves it alone)
BACKEND_NONE = "none"  # it uses no SDP back-end


def _group(kind: str) -> str:
    if kind not in KINDS:
        raise UsageError(f"unknown registry kind '{kind}' (valid: {', '.join(KINDS)})")
    return f"hccbench.{kind}"


_EP_CACHE: dict[tuple[str, tuple[str, ...]], dict[str, EntryPoint]] = {}


def _entry_points(kind: str) -> dict[str, EntryPoint]:
    """Name -> entry point of one group; read from the metadata once per ``sys.path`` (a scan takes ~0.1 s)."""
    key = (_group(kind), tuple(sys.path))
    if key not in _EP_CACHE:
        eps: dict[str, EntryPoint] = {}
        for ep in entry_points(group=key[0]):
            eps.setdefault(ep.name, ep)  # first registration in sys.path order wins; `info` names the shadowed ones
        _EP_CACHE[key] = eps
    return dict(_EP_CACHE[key])


def shadowed(kind: str) -> dict[str, list[str]]:
    """Names registered by more than one distribution: name -> the distributions whose entry is ignored."""
    seen: dict[str, list[str]] = {}
    for ep in entry_points(group=_group(kind)):
        seen.setdefault(ep.name, []).append(ep.dist.name if ep.dist is not None else "?")
    return {k: v[1:] for k, v in seen.items() if len(v) > 1}


def names(kind: str) -> list[str]:
    """Registered plugin names of one kind, sorted, from metadata only (nothing is imported).

    Args:
        kind: One of :data:`KINDS`.

    Returns:
        Sorted list of names.
    """
    return sorted(_entry_points(kind))


def distribution(kind: str, name: str) -> str:
    """Name of the distribution that registers a plugin."""
    ep = _entry_point(kind, name)
    return ep.dist.name if ep.dist is not None else "?"


def code_source(kind: str, name: str) -> tuple[str, str]:
    """Where a plugin's code comes from, without importing it: ``(distribution name, top-level module)``.

    The top-level module is that of the entry point's ``module:attr`` (e.g. ``hccbench_robots``); the
    distribution's own list of top-level names, when it has one, is read by :mod:`hccbench.codehash`.
    """
    key = (kind, name, tuple(sys.path))
    if key not in _SOURCE_CACHE:
        ep = _entry_point(kind, name)
        _SOURCE_CACHE[key] = (ep.dist.name if ep.dist is not None else "?"), ep.module.partition(".")[0]
    return _SOURCE_CACHE[key]


_SOURCE_CACHE: dict[tuple[str, str, tuple[str, ...]], tuple[str, str]] = {}


def _entry_point(kind: str, name: str) -> EntryPoint:
    eps = _entry_points(kind)
    if name not in eps:
        raise UnknownPluginError(kind, name, list(eps))
    return eps[name]


def check_name(kind: str, name: str) -> None:
    """Raise :class:`UnknownPluginError` unless ``name`` is registered (no import)."""
    _entry_point(kind, name)


_CACHE: dict[tuple[str, str], Any] = {}


def load(kind: str, name: str) -> Any:
    """Import and return the object a plugin's entry point names.

    Args:
        kind: One of :data:`KINDS`.
        name: Registered name.

    Returns:
        The loaded object (a class or factory).

    Raises:
        UnknownPluginError: The name is not registered (message lists valid names, suggests the closest).
        PluginLoadError: The plugin is registered but importing it failed.
    """
    key = (kind, name)
    if key in _CACHE:
        return _CACHE[key]
    ep = _entry_point(kind, name)
    try:
        obj = ep.load()
    except Exception as exc:  # noqa: BLE001 - any import failure is reported, never fatal for others
        dist = ep.dist.name if ep.dist is not None else "?"
        reason = f"{type(exc).__name__}: {exc}".splitlines()[0]
        raise PluginLoadError(kind, name, dist, reason) from exc
    _CACHE[key] = obj
    return obj


def _missing_modules(mods: tuple[str, ...]) -> list[str]:
    missing = []
    for mod in mods:
        try:
            if importlib.util.find_spec(mod) is None:
                missing.append(mod)
        except (ImportError, ValueError):
            missing.append(mod)
    return missing


def availability(obj: Any) -> tuple[bool, str]:
    """Whether a loaded plugin can run here, and why not.

    Args:
        obj: The loaded plugin object.

    Returns:
        ``(usable, reason)``; ``reason`` is empty when usable.
    """
    missing = _missing_modules(tuple(getattr(obj, "required_modules", ()) or ()))
    if missing:
        return False, f"missing module(s): {', '.join(missing)} (pip install {' '.join(missing)})"
    check = getattr(obj, "availability", None)
    if callable(check):
        try:
            ok, reason = check()
        except Exception as exc:  # noqa: BLE001
            return False, f"availability check failed: {type(exc).__name__}: {exc}"
        return bool(ok), str(reason)
    return True, ""


def backend_use(obj: Any) -> str:
    """How a loaded controller uses the SDP back-end: :data:`BACKEND_REQUIRED`, ``_FALLBACK`` or ``_NONE``.

    ``uses_sdp`` (the harness shares and caches the preparation of these) and, for controllers that call the
    back-end only when their own method fails, ``sdp_backend = "fallback"``.
    """
    if not getattr(obj, "uses_sdp", False):
        return BACKEND_NONE
    return BACKEND_FALLBACK if getattr(obj, "sdp_backend", None) == BACKEND_FALLBACK else BACKEND_REQUIRED


@dataclass(frozen=True)
class PluginInfo:
    """One row of ``hccbench list``.

    Attributes:
        name: Registered name.
        kind: Registry kind.
        distribution: Distribution that registers it.
        value: The entry point's ``module:attr`` string.
        description: One-line description (empty if the plugin failed to load).
        usable: Whether it can run here.
        reason: Why not, when unusable.
        sdp_backend: Controllers only: :func:`backend_use` (empty for other kinds and unloadable plugins).
    """

    name: str
    kind: str
    distribution: str
    value: str
    description: str
    usable: bool
    reason: str
    sdp_backend: str = ""

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready dict (``reason`` only when unusable)."""
        d: dict[str, Any] = {
            "name": self.name,
            "kind": self.kind,
            "description": self.description,
            "usable": self.usable,
            "distribution": self.distribution,
            "entry_point": self.value,
        }
        if self.sdp_backend:
            d["sdp_backend"] = self.sdp_backend
        if not self.usable:
            d["reason"] = self.reason
        return d


def _describe(obj: Any) -> str:
    desc = getattr(obj, "description", None)
    if isinstance(desc, str) and desc:
        return desc.strip().splitlines()[0]
    doc = getattr(obj, "__doc__", None) or ""
    return doc.strip().splitlines()[0] if doc.strip() else ""


def info(kind: str) -> list[PluginInfo]:
    """Describe every plugin of one kind; a plugin that fails to import is reported, not raised.

    Args:
        kind: One of :data:`KINDS`.

    Returns:
        One :class:`PluginInfo` per registered name, sorted by name.
    """
    rows = []
    dup = shadowed(kind)
    for name, ep in sorted(_entry_points(kind).items()):
        dist = ep.dist.name if ep.dist is not None else "?"
        if name in dup:
            dist += f" (shadows {', '.join(dup[name])})"
        try:
            obj = load(kind, name)
        except PluginLoadError as exc:
            rows.append(PluginInfo(name, kind, dist, ep.value, "", False, f"import failed: {exc.reason}"))
            continue
        usable, reason = availability(obj)
        use = backend_use(obj) if kind == "controllers" else ""
        rows.append(PluginInfo(name, kind, dist, ep.value, _describe(obj), usable, reason, use))
    return rows
