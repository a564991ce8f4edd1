"""The one number format of every report: three significant digits, a unit, one form for intervals.

Rules (:func:`num`): ``None`` and NaN print as ``–``; booleans as ``yes``/``no``; integers exactly (they are
counts); a float is rounded to :data:`SIG` significant digits and printed in fixed notation when its rounded
magnitude is in ``[10⁻³, 10⁴)`` (``0.00123``, ``1.23``, ``1230``), else as ``1.23e-5``. A unit follows after
a space (``4.52 m``, ``12.3 %``). A value with an interval is ``value [lo, hi] unit`` (:func:`with_ci`), every
number in the same format. Markdown, HTML, plots and recordings use these functions, never a format spec of
their own.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

SIG = 3  # significant digits of every printed measurement
MISSING = "–"


def _finite(v: Any) -> float | None:
    if v is None or isinstance(v, str):
        return None
    try:
        f = float(v)
    except (TypeError, ValueError):
        return None
    return None if math.isnan(f) else f


def number(v: Any, sig: int = SIG) -> str:
    """The bare number (no unit) in the report format (see the module docstring)."""
    if v is None:
        return MISSING
    if isinstance(v, bool | np.bool_):
        return "yes" if v else "no"
    if isinstance(v, int | np.integer):
        return str(int(v))
    f = _finite(v)
    if f is None:
        return MISSING if not isinstance(v, str) else v
    if math.isinf(f):
        return "∞" if f > 0 else "−∞"
    if f == 0.0:
        return "0"
    r = float(f"{f:.{sig - 1}e}")  # rounded to sig digits; its exponent may have moved (999.6 -> 1.00e3)
    e = math.floor(math.log10(abs(r)))
    if -3 <= e < 4:
        return f"{r:.{max(sig - 1 - e, 0)}f}"
    mant = r / 10.0**e
    return f"{mant:.{sig - 1}f}e{e}"


def num(v: Any, unit: str = "", sig: int = SIG) -> str:
    """A number with its unit, e.g. ``num(0.012345, "m") == "0.0123 m"`` (no unit after a missing value)."""
    s = number(v, sig)
    return s if not unit or s == MISSING else f"{s} {unit}"


def with_ci(v: Any, ci: Any, unit: str = "", sig: int = SIG) -> str:
    """``value [lo, hi] unit``; the value alone when the interval is missing or not finite.

    Args:
        v: The estimate.
        ci: ``(lo, hi)`` or None.
        unit: Unit of all three numbers.
        sig: Significant digits.
    """
    s = number(v, sig)
    if s == MISSING:
        return s
    lo, hi = (None, None) if ci is None or len(ci) != 2 else (_finite(ci[0]), _finite(ci[1]))
    if lo is not None and hi is not None:
        s = f"{s} [{number(lo, sig)}, {number(hi, sig)}]"
    return s if not unit else f"{s} {unit}"


def interval(ci: Any, sig: int = SIG) -> str:
    """An interval alone, ``[lo, hi]`` (:data:`MISSING` when it is missing or not finite)."""
    lo, hi = (None, None) if ci is None or len(ci) != 2 else (_finite(ci[0]), _finite(ci[1]))
    if lo is None or hi is None:
        return MISSING
    return f"[{number(lo, sig)}, {number(hi, sig)}]"


def squared(unit: str) -> str:
    """The unit of a variance: ``m`` -> ``m²``, ``rad`` -> ``rad²``, mixed ``m, rad`` -> ``m², rad²``."""
    if not unit:
        return ""
    return ", ".join(f"{u.strip()}²" for u in unit.split(","))


def fraction(k: int, n: int) -> str:
    """``k/n``, e.g. diverged runs ``0/16``."""
    return f"{int(k)}/{int(n)}"


def given(v: Any) -> str:
    """A quoted value as it was typed (e.g. a paper's published number, ``6557.8``), not rounded to :data:`SIG`.

    For numbers that are data of the report rather than measurements: integers exactly, floats in their shortest
    round-trip form (``repr``), ``–`` for None/NaN.
    """
    if isinstance(v, bool | np.bool_) or v is None or isinstance(v, int | np.integer):
        return number(v)
    f = _finite(v)
    return MISSING if f is None else repr(float(f))
