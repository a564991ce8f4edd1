"""The one conversion of Python and numpy values into JSON-ready objects (store, diagnostics, study reports).

:func:`to_jsonable` maps mappings to ``dict`` with ``str`` keys, lists and tuples to lists, sets to sorted
lists, numpy arrays to nested lists and numpy scalars to Python scalars, recursively; anything else is
returned unchanged (``json.dumps(..., default=str)`` then writes its ``str``). Non-finite floats are kept
(``nonfinite="keep"``, JSON's ``NaN``/``Infinity`` extension, which the results store needs so that equal
configurations give equal text) or become ``None`` (``nonfinite="null"``, strict JSON for files other tools
read). :func:`dumps` writes strict JSON for reports.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from typing import Any, Literal

import numpy as np

NonFinite = Literal["keep", "null"]


def to_jsonable(value: Any, nonfinite: NonFinite = "keep") -> Any:
    """JSON-ready copy of ``value`` (see the module docstring for the rules).

    Args:
        value: Any nesting of mappings, sequences, sets, numpy arrays and scalars.
        nonfinite: ``"keep"`` NaN/±inf floats, or ``"null"``: replace them by ``None``.

    Returns:
        Nested ``dict``/``list``/``str``/``int``/``float``/``bool``/``None`` (other objects unchanged).
    """
    if isinstance(value, Mapping):
        return {str(k): to_jsonable(v, nonfinite) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [to_jsonable(v, nonfinite) for v in value]
    if isinstance(value, set | frozenset):
        return sorted(to_jsonable(v, nonfinite) for v in value)
    if isinstance(value, np.ndarray):
        return to_jsonable(value.tolist(), nonfinite)
    if isinstance(value, np.bool_):
        return bool(value)
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, np.floating):
        value = float(value)
    if nonfinite == "null" and isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def dumps(value: Any, indent: int | None = 1, sort_keys: bool = False) -> str:
    """Strict JSON text of ``value`` (non-finite floats as ``null``, unknown objects as their ``str``)."""
    return json.dumps(to_jsonable(value, "null"), indent=indent, sort_keys=sort_keys, allow_nan=False, default=str)
