"""Controller settings from the command line: ``--set CONTROLLER.KEY=VALUE``, parsed and validated.

``VALUE`` is read as a TOML value (``25``, ``2.5e-3``, ``true``, ``"daqp"``, ``[0.1, 0.2]``, ``{eps = 1e-9}``);
anything that is not valid TOML is taken as a bare string (``--set hcc.chance=trace``). Every setting is checked
before any work by the controller's typed settings (its ``settings_type``, :func:`hccbench.settings.validate`:
kind, allowed values, range): an unknown controller, an unknown key or a bad value is a
:class:`~hccbench.errors.UsageError` (one line, exit 2) naming the bad value and the valid ones. There is one
declaration per setting (the controller's settings dataclass) and one validating function; this module only
parses the command line and prefixes the message with the ``--set`` item it came from.
"""

from __future__ import annotations

import tomllib
from collections.abc import Iterable, Mapping
from dataclasses import fields
from typing import Any

from hccbench import registry
from hccbench.errors import UsageError
from hccbench.settings import validate


def declared_settings(name: str, cls: Any) -> tuple[str, ...]:
    """The setting names a controller declares (the fields of its ``settings_type``; empty without one).

    Args:
        name: Registered controller name (unused; kept for the message of callers).
        cls: The loaded controller class.
    """
    st = getattr(cls, "settings_type", None)
    return tuple(f.name for f in fields(st)) if st is not None else tuple(getattr(cls, "SETTINGS", ()))


def parse_value(text: str) -> Any:
    """A ``--set`` value: the TOML value ``text`` (``25``, ``true``, ``[1, 2]``, ``"x"``), else the bare string."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def parse_set(items: Iterable[str]) -> dict[str, dict[str, Any]]:
    """``["osc.kp=25", ...]`` -> ``{"osc": {"kp": 25.0}}``, validated against the declared settings.

    Raises:
        UsageError: A malformed item, an unknown controller (:class:`~hccbench.errors.UnknownPluginError`), an
            unknown key (the message lists the declared ones) or a value of the wrong type.
    """
    out: dict[str, dict[str, Any]] = {}
    for item in items:
        target, eq, text = item.partition("=")
        controller, dot, key = target.strip().rpartition(".")
        if not eq or not dot or not controller or not key.strip():
            raise UsageError(f"--set '{item}': expected CONTROLLER.KEY=VALUE, e.g. osc.kp=25")
        key = key.strip()
        cls = registry.load("controllers", controller)
        out.setdefault(controller, {})[key] = validate_setting(controller, cls, key, parse_value(text.strip()))
    return out


def validate_setting(name: str, cls: Any, key: str, value: Any) -> Any:
    """One setting of one controller, validated by the controller's typed settings; returns the value to use.

    Args:
        name: Registered controller name.
        cls: The loaded controller class.
        key: Setting name.
        value: Parsed value (:func:`parse_value`).

    Raises:
        UsageError: ``--set NAME.KEY: …`` with the settings' own one-line message (an unknown key with the valid
            ones, a value of the wrong kind, outside its choices or failing its check).
    """
    st = getattr(cls, "settings_type", None)
    if st is None:
        raise UsageError(f"--set {name}.{key}: controller '{name}' declares no settings")
    try:
        checked = getattr(validate(st, {key: value}, name), key)
    except UsageError as e:
        raise UsageError(f"--set {name}.{key}: {e}") from None
    return list(checked) if isinstance(checked, tuple) else checked  # settings stay JSON-shaped (cell keys)


def check_used(settings: Mapping[str, Mapping[str, Any]], selected: Iterable[str]) -> None:
    """Every controller given a ``--set`` is one the run compares.

    Raises:
        UsageError: ``--set`` for a controller that no comparison of the run contains.
    """
    chosen = set(selected)
    for name in settings:
        if name not in chosen:
            raise UsageError(
                f"--set {name}.*: controller '{name}' is not in this run (controllers: {', '.join(sorted(chosen))})"
            )
