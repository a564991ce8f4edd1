"""Typed controller settings: one frozen dataclass per controller, validated once, declared for the CLI.

A controller plugin declares ``settings_type`` (a frozen dataclass whose fields are its settings, each made with
:func:`option`: default, kind, allowed values, a check and a one-line meaning). :func:`validate` turns a
``{key: value}`` mapping (from a suite, a Python call or the command line's ``--set CONTROLLER.KEY=VALUE``) into
that dataclass, or raises a one-line :class:`~hccbench.errors.UsageError` naming the controller, the key, the
bad value and the valid keys or values. Values given as strings (the command line) are converted by the field's
kind first (:func:`parse`). :func:`describe` lists the settings for help texts and docs.

A setting whose default is ``None`` means "the task stack's value" (e.g. OSC's ``kp`` defaults to the stack's
``[osc] kp``; ``chance`` to its ``[hcc] chance``).
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Callable, Mapping
from dataclasses import field, fields
from typing import Any, TypeVar

from hccbench.errors import UsageError

T = TypeVar("T")
KINDS = ("bool", "int", "float", "str", "floats", "table", "any")


def option(
    default: Any,
    meaning: str,
    *,
    kind: str = "any",
    choices: tuple[Any, ...] = (),
    check: Callable[[Any], bool] | None = None,
    what: str = "",
    declared: bool = True,
) -> Any:
    """A settings field.

    Args:
        default: Default value (None: the stack's value where the controller says so).
        meaning: One line for help texts.
        kind: ``bool``, ``int``, ``float``, ``str``, ``floats`` (a list of numbers), ``table`` (a mapping) or
            ``any``: how a command-line string is converted (:func:`parse`) and which types are accepted.
        choices: Allowed values (strings), empty for free values.
        check: Predicate on a non-None value; ``what`` says what it wants (e.g. "a positive number").
        what: Description of a valid value for the error message.
        declared: Whether the key is listed in the controller's ``SETTINGS`` (a key that is accepted but not
            declared to the harness).
    """
    if kind not in KINDS:
        raise ValueError(f"kind '{kind}' is not one of {', '.join(KINDS)}")
    meta = {"meaning": meaning, "kind": kind, "choices": choices, "check": check, "what": what, "declared": declared}
    if isinstance(default, list | dict):
        return field(default_factory=lambda: type(default)(default), metadata=meta)
    return field(default=default, metadata=meta)


def positive(v: Any) -> bool:
    """A finite number > 0 (not a boolean)."""
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(float(v)) and float(v) > 0


def positive_int(v: Any) -> bool:
    """An integer >= 1 (not a boolean)."""
    return isinstance(v, int) and not isinstance(v, bool) and v >= 1


def nonnegative(v: Any) -> bool:
    """A finite number >= 0 (not a boolean)."""
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(float(v)) and float(v) >= 0


def fraction(v: Any) -> bool:
    """A number in (0, 1]."""
    return positive(v) and float(v) <= 1.0


def parse(kind: str, text: str) -> Any:
    """A command-line string as a value of ``kind`` (``none`` is None for every kind).

    ``bool``: true/false/yes/no/1/0; ``int``, ``float``; ``floats``: comma-separated numbers; ``table``: JSON;
    ``str`` and ``any``: the text (``any`` also tries JSON, e.g. numbers).
    """
    t = text.strip()
    if t.lower() in ("none", "null"):
        return None
    if kind == "bool":
        if t.lower() in ("true", "yes", "1", "on"):
            return True
        if t.lower() in ("false", "no", "0", "off"):
            return False
        raise ValueError(f"expected true or false, got {text!r}")
    if kind == "int":
        return int(t)
    if kind == "float":
        return float(t)
    if kind == "floats":
        return [float(x) for x in t.strip("[]").split(",") if x.strip()]
    if kind == "table":
        out = json.loads(t)
        if not isinstance(out, dict):
            raise ValueError(f"expected a JSON table, got {text!r}")
        return out
    if kind == "any":
        try:
            return json.loads(t)
        except json.JSONDecodeError:
            return t
    return t


def _kind_ok(kind: str, v: Any) -> bool:
    if kind == "bool":
        return isinstance(v, bool)
    if kind == "int":
        return isinstance(v, int) and not isinstance(v, bool)
    if kind == "float":
        return isinstance(v, int | float) and not isinstance(v, bool)
    if kind == "str":
        return isinstance(v, str)
    if kind == "floats":
        return isinstance(v, list | tuple) and all(isinstance(x, int | float) and not isinstance(x, bool) for x in v)
    if kind == "table":
        return isinstance(v, Mapping)
    return True


_KIND_WORDS = {
    "bool": "true or false",
    "int": "an integer",
    "float": "a number",
    "str": "a string",
    "floats": "a list of numbers",
    "table": "a table",
}


def validate(cls: type[T], values: Mapping[str, Any], owner: str) -> T:
    """``values`` as an instance of the settings dataclass ``cls`` (defaults for the keys not given).

    Raises:
        UsageError: One line, ``controller '<owner>': …``, naming an unknown key (with the valid keys), a value of
            the wrong type or outside its choices (with the valid values), or one that fails its check.
    """
    spec = {f.name: f for f in fields(cls)}  # type: ignore[arg-type]
    out: dict[str, Any] = {}
    for key, raw in values.items():
        if key not in spec:
            raise UsageError(f"controller '{owner}': unknown setting '{key}' (valid: {', '.join(spec)})")
        meta = spec[key].metadata
        kind = meta.get("kind", "any")
        value = raw
        if isinstance(raw, str) and kind not in ("str", "any") and not meta.get("choices"):
            try:
                value = parse(kind, raw)
            except ValueError:
                raise UsageError(
                    f"controller '{owner}': {key} must be {meta.get('what') or _KIND_WORDS[kind]}, got {raw!r}"
                ) from None
        if value is not None:
            choices = meta.get("choices") or ()
            if choices and value not in choices:
                raise UsageError(f"controller '{owner}': {key} '{value}' is not one of {', '.join(map(str, choices))}")
            check = meta.get("check")
            if not _kind_ok(kind, value) or (check is not None and not check(value)):
                what = meta.get("what") or _KIND_WORDS.get(kind, "valid")
                raise UsageError(f"controller '{owner}': {key} must be {what}, got {value!r}")
            if kind == "float":
                value = float(value)
            elif kind == "floats":
                value = tuple(float(x) for x in value)
            elif kind == "table":
                value = dict(value)
        out[key] = value
    return cls(**out)


def declared(cls: type) -> tuple[str, ...]:
    """The keys a controller declares to the harness (``Controller.SETTINGS``)."""
    return tuple(f.name for f in fields(cls) if f.metadata.get("declared", True))


def describe(cls: type) -> list[dict[str, Any]]:
    """Every setting: name, kind, default, allowed values and meaning (for help texts and docs)."""
    out = []
    for f in fields(cls):
        default = f.default if f.default is not dataclasses.MISSING else f.default_factory()  # type: ignore[misc]
        out.append(
            {
                "name": f.name,
                "kind": f.metadata.get("kind", "any"),
                "default": default,
                "choices": list(f.metadata.get("choices") or ()),
                "meaning": f.metadata.get("meaning", ""),
            }
        )
    return out


def given(settings: Any) -> dict[str, Any]:
    """The settings that differ from their defaults (JSON-ready), e.g. for labels and reports."""
    out = {}
    for f in fields(settings):
        v = getattr(settings, f.name)
        default = f.default if f.default is not dataclasses.MISSING else f.default_factory()  # type: ignore[misc]
        if v != default:
            out[f.name] = list(v) if isinstance(v, tuple) else v
    return out
