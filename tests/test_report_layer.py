"""The shared report layer: number format, JSON conversion, controller colours and labels, documents."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from hccbench import fmt, style
from hccbench.jsonable import dumps, to_jsonable
from hccbench.store import canonical_json


# ------------------------------------------------------------------------------------------------ numbers
@pytest.mark.parametrize(
    ("value", "text"),
    [
        (0.012345, "0.0123"),
        (1.23456, "1.23"),
        (12.3456, "12.3"),
        (123.456, "123"),
        (1234.56, "1230"),
        (9999.6, "1.00e4"),  # rounding moves the exponent
        (0.00099996, "0.00100"),
        (0.000123456, "1.23e-4"),
        (-4.5678e-7, "-4.57e-7"),
        (123456.0, "1.23e5"),
        (0.0, "0"),
        (7, "7"),
        (np.int64(12345), "12345"),  # integers are counts: exact
        (True, "yes"),
        (None, "–"),
        (math.nan, "–"),
        (math.inf, "∞"),
    ],
)
def test_number_format(value, text):
    assert fmt.number(value) == text


@given(st.floats(min_value=-1e12, max_value=1e12, allow_nan=False).filter(lambda x: abs(x) > 1e-12))
def test_number_keeps_three_significant_digits(x):
    # the printed number parses back to x within half a unit of the third significant digit
    back = float(fmt.number(x))
    assert abs(back - x) <= 0.5 * 10 ** (math.floor(math.log10(abs(x))) - 2) * (1 + 1e-9) + 1e-300


def test_units_and_intervals():
    assert fmt.num(0.012345, "m") == "0.0123 m"
    assert fmt.num(None, "m") == "–"
    assert fmt.with_ci(45.234, (40.11, 51.0), "%") == "45.2 [40.1, 51.0] %"
    assert fmt.with_ci(45.234, None, "%") == "45.2 %"
    assert fmt.with_ci(45.234, (None, 3.0)) == "45.2"
    assert fmt.squared("m") == "m²" and fmt.squared("") == "" and fmt.squared("m, rad") == "m², rad²"


# ------------------------------------------------------------------------------------------------ JSON
_leaf = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(-(10**12), 10**12),
    st.floats(allow_nan=True, allow_infinity=True),
    st.text(max_size=5),
)
_tree = st.recursive(
    _leaf,
    lambda ch: st.one_of(st.lists(ch, max_size=4), st.dictionaries(st.text(max_size=4), ch, max_size=4)),
    max_leaves=20,
)


@given(_tree)
def test_to_jsonable_is_what_the_store_hashes(tree):
    # the store's cell keys hash canonical_json: the one conversion must give the same text
    assert json.dumps(to_jsonable(tree), sort_keys=True, separators=(",", ":"), allow_nan=True) == canonical_json(tree)


def test_to_jsonable_numpy_and_nonfinite():
    x = {"a": np.arange(3.0), "b": (np.float32(0.5), np.int16(3), np.bool_(True)), 4: {2, 1}, "c": math.inf}
    assert to_jsonable(x) == {"a": [0.0, 1.0, 2.0], "b": [0.5, 3, True], "4": [1, 2], "c": math.inf}
    assert to_jsonable(x, "null")["c"] is None
    assert to_jsonable(np.array([np.nan, 1.0]), "null") == [None, 1.0]
    assert json.loads(dumps({"x": np.float64("nan"), "p": object}))["x"] is None


# ------------------------------------------------------------------------------------------------ style
def test_one_colour_per_controller_whatever_the_label():
    assert style.rgb("hcc-fast[clarabel]{hierarchy=state}") == style.rgb("hcc-fast") == style.COLOURS["hcc-fast"]
    assert style.rgb("osc") != style.rgb("hqp") != style.rgb("hcc")
    assert style.rgb("osc w/o") == style.REFERENCE
    assert style.rgb("my-plugin[scs]") == style.rgb("my-plugin") in style.EXTRA
    assert style.hex_colour("osc") == "#0072b2"
    assert len(set(style.COLOURS.values()) | {style.REFERENCE}) == len(style.COLOURS) + 1


def test_short_labels_are_distinct_and_explained():
    labels = ["osc w/o", "osc", "hcc-fast[clarabel]{hierarchy=state}", "hcc[clarabel]", "hcc[scs]",
              "hcc-sf[clarabel]", "hcc-sf[clarabel]{margin=1}"]  # fmt: skip
    short = style.short_labels(labels)
    assert short["osc"] == "osc" and short["osc w/o"] == "osc w/o"
    assert short["hcc-fast[clarabel]{hierarchy=state}"] == "hcc-fast"
    assert short["hcc[clarabel]"] == "hcc[clarabel]" and short["hcc[scs]"] == "hcc[scs]"
    assert short["hcc-sf[clarabel]"] == "hcc-sf" and short["hcc-sf[clarabel]{margin=1}"] == "hcc-sf{margin=1}"
    assert len(set(short.values())) == len(labels)
    note = style.legend_note(labels)
    assert "hcc-fast = hcc-fast[clarabel]{hierarchy=state}" in note and "osc =" not in note
    assert style.marker("hcc[scs]", labels) != style.marker("hcc[clarabel]", labels)


def test_html_cells_wrap_between_words_not_inside_intervals():
    from hccbench.document import keep_intervals

    assert keep_intervals("<b>8.08 [7.48, 8.72] %</b>") == "<b>8.08&nbsp;[7.48,&nbsp;8.72]&nbsp;%</b>"
    assert keep_intervals("kept: 0.97 [0.9, 1.0] &lt; η 0.990 (ee)") == (
        "kept: 0.97&nbsp;[0.9,&nbsp;1.0] &lt;&nbsp;η&nbsp;0.990 (ee)"
    )
    assert keep_intervals("plain words stay") == "plain words stay"


def test_text_blocks_lists_with_continuations_and_literal_dollars():
    from hccbench.document import text_blocks

    text = "## Notes\n\n* first item\n  continues\n* second $x$\n\nA paragraph\nover two lines."
    b = text_blocks(text)
    assert [x.kind for x in b] == ["h", "ul", "p"]
    assert b[1].a == ["first item continues", "second $x$"] and b[2].a == "A paragraph over two lines."


def test_interval_alone():
    from hccbench.fmt import MISSING, interval

    assert interval([0.12345, 1234.5]) == "[0.123, 1230]" and interval([0.98765, 1.0], 4) == "[0.9877, 1.000]"
    assert interval(None) == MISSING and interval([float("nan"), 1.0]) == MISSING
