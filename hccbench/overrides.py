"""Controller settings from the command line: ``--set CONTROLLER.KEY=VALUE``, parsed and validated.

``VALUE`` is read as a TOML value (``25``, ``2.5e-3``, ``true``, ``"daqp"``, ``[0.1, 0.2]``, ``{eps = 1e-9}``);
anything that is not valid TOML is taken as a bare string (``--set hcc.chance=trace``). Every setting is checked
against what the controller declares (:func:`declared_settings`) before any work: an unknown controller, an
unknown key or a value of the wrong type is a :class:`~hccbench.errors.UsageError` (one line, exit 2) naming the
bad value and the valid ones. Values that pass the type check are then checked by the controller's own
constructor (allowed choices, ranges), which the harness runs once per (controller, settings) before any job.

Everything a controller declares is read by ONE function, :func:`validate_setting` (through
:func:`declared_settings`): today the per-controller ``SETTINGS`` name tuples (types unknown: the constructor
checks the values), and for the controllers that declare no tuple yet (``osc``, ``hqp``) the names and types of the
settings they read (:data:`INTERIM_TYPES`). When the controllers declare typed settings (a settings dataclass per
controller and its validating function), :func:`validate_setting` calls that instead and the table goes.
"""

from __future__ import annotations

import tomllib
from collections.abc import Iterable, Mapping
from typing import Any

from hccbench import registry
from hccbench.errors import UsageError

# Interim: settings of the built-in controllers that have no ``SETTINGS`` tuple, with the Python type each is
# read as (``float(s.get("kp", stack.kp))`` etc. in hccbench/controllers/osc.py and hqp.py). ``None``: any value.
INTERIM_TYPES: dict[str, dict[str, type | None]] = {
    "osc": {"kp": float, "kd": float, "damping": list, "posture_damping": float},
    "hqp": {
        "qp_solver": str,
        "rho": float,
        "kp": float,
        "kd": float,
        "qp_options": dict,
        "rank_tol": float,
        "damping": list,
        "formulation": str,
        "null_damping": float,
    },
}
_TYPE_NAMES = {float: "a number", int: "an integer", bool: "true or false", str: "a string", list: "a list"}
_TYPE_NAMES[dict] = "a table"


def declared_settings(name: str, cls: Any) -> dict[str, type | None]:
    """The settings a controller declares: ``key -> Python type`` (``None``: checked by its constructor only).

    Args:
        name: Registered controller name.
        cls: The loaded controller class.

    Returns:
        The declared keys and their types; empty when the controller declares none.
    """
    declared = getattr(cls, "SETTINGS", None)
    if declared:
        return {str(k): INTERIM_TYPES.get(name, {}).get(str(k)) for k in declared}
    return dict(INTERIM_TYPES.get(name, {}))


def parse_value(text: str) -> Any:
    """A ``--set`` value: the TOML value ``text`` (``25``, ``true``, ``[1, 2]``, ``"x"``), else the bare string."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def _checked(where: str, value: Any, want: type | None) -> Any:
    """``value`` converted to ``want`` (ints are numbers; bools are not), or a one-line UsageError."""
    if want is None:
        return value
    if want is float and isinstance(value, int | float) and not isinstance(value, bool):
        return float(value)
    if want is int and isinstance(value, int) and not isinstance(value, bool):
        return value
    if want not in (float, int) and isinstance(value, want):
        return value
    raise UsageError(f"--set {where}: expected {_TYPE_NAMES.get(want, want.__name__)}, got {value!r}")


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
    """One setting of one controller, checked against its declaration; returns the value to use.

    Args:
        name: Registered controller name.
        cls: The loaded controller class.
        key: Setting name.
        value: Parsed value (:func:`parse_value`).

    Raises:
        UsageError: An undeclared key (the message lists the declared ones) or a value of the wrong type.
    """
    declared = declared_settings(name, cls)
    if key not in declared:
        valid = ", ".join(sorted(declared)) or "none"
        raise UsageError(f"--set {name}.{key}: controller '{name}' has no setting '{key}' (valid: {valid})")
    return _checked(f"{name}.{key}", value, declared[key])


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
