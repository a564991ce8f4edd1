"""One colour and one short label per controller, for every plot, recording and docs image.

Colours are keyed by the *controller name* (the registry name), so every cell label of one controller,
``hcc-fast``, ``hcc-fast[clarabel]`` and ``hcc-fast[clarabel]{hierarchy=state}``, gets the same colour; cells
of one controller that differ in back-end or settings are told apart by marker or line style
(:func:`variant_index`). The noise-free reference ``osc w/o`` is grey. Built-in controllers use the
Okabe-Ito palette (readable with the common colour-vision deficiencies, on white plots and on Rerun's dark
viewer); a plugin's controller gets a fixed colour from :data:`EXTRA` chosen by a CRC-32 of its name, so it
is the same in every report.

Short labels (:func:`short_labels`) drop the back-end and settings where that leaves the labels of one figure
distinct; :func:`legend_note` spells out the full configuration behind each shortened label.
"""

from __future__ import annotations

import re
import zlib
from collections.abc import Iterable, Sequence

RGB = tuple[int, int, int]

REFERENCE_LABEL = "osc w/o"  # the noise-free OSC reference rollout
REFERENCE: RGB = (120, 120, 120)
COLOURS: dict[str, RGB] = {
    "osc": (0, 114, 178),  # blue
    "hqp": (230, 159, 0),  # orange
    "hcc": (0, 158, 115),  # bluish green
    "hcc-sf": (204, 121, 167),  # reddish purple
    "hcc-fast": (213, 94, 0),  # vermillion
    "hcc-iter": (86, 180, 233),  # sky blue
    "cs-weighted": (140, 109, 49),  # brown (Okabe-Ito's yellow is unreadable on white)
}
NAMES: dict[RGB, str] = {
    REFERENCE: "grey",
    COLOURS["osc"]: "blue",
    COLOURS["hqp"]: "orange",
    COLOURS["hcc"]: "green",
    COLOURS["hcc-sf"]: "pink",
    COLOURS["hcc-fast"]: "red-orange",
    COLOURS["hcc-iter"]: "sky blue",
    COLOURS["cs-weighted"]: "brown",
}
EXTRA: tuple[RGB, ...] = ((153, 153, 51), (136, 34, 85), (68, 170, 153), (17, 119, 51), (51, 34, 136), (170, 68, 153))
MARKERS: tuple[str, ...] = ("o", "s", "^", "D", "v", "P", "X")  # matplotlib markers of the variants
LINESTYLES: tuple[str, ...] = ("-", "--", ":", "-.")

_LABEL = re.compile(r"^(?P<name>[^\[{]+?)(?P<solver>\[[^\]]*\])?(?P<settings>\{.*\})?$")


def controller_of(label: str) -> str:
    """The controller name of a cell label: ``hcc-fast[clarabel]{hierarchy=state}`` -> ``hcc-fast``."""
    if label == REFERENCE_LABEL:
        return REFERENCE_LABEL
    m = _LABEL.match(label.strip())
    return m.group("name").strip() if m else label


def rgb(label: str) -> RGB:
    """The colour (0-255 RGB) of a cell label or controller name."""
    name = controller_of(label)
    if name == REFERENCE_LABEL:
        return REFERENCE
    if name in COLOURS:
        return COLOURS[name]
    return EXTRA[zlib.crc32(name.encode()) % len(EXTRA)]


def hex_colour(label: str) -> str:
    """:func:`rgb` as ``#rrggbb`` (matplotlib, HTML)."""
    r, g, b = rgb(label)
    return f"#{r:02x}{g:02x}{b:02x}"


def colour_name(label: str) -> str:
    """A word for the colour of a label (recordings name their colours in text), ``""`` for plugin colours."""
    return NAMES.get(rgb(label), "")


def variant_index(label: str, labels: Sequence[str]) -> int:
    """Position of ``label`` among the labels of ``labels`` with the same controller (0 for the first)."""
    name = controller_of(label)
    same = [lab for lab in dict.fromkeys(labels) if controller_of(lab) == name]
    return same.index(label) if label in same else 0


def marker(label: str, labels: Sequence[str]) -> str:
    """Scatter marker of a label: the controller's variants get different markers."""
    return MARKERS[variant_index(label, labels) % len(MARKERS)]


def linestyle(label: str, labels: Sequence[str]) -> str:
    """Line style of a label: the controller's variants get different dashes."""
    return LINESTYLES[variant_index(label, labels) % len(LINESTYLES)]


def _without_settings(label: str) -> str:
    m = _LABEL.match(label.strip())
    return label if m is None else m.group("name").strip() + (m.group("solver") or "")


def _without_solver(label: str) -> str:
    m = _LABEL.match(label.strip())
    return label if m is None else m.group("name").strip() + (m.group("settings") or "")


def short_labels(labels: Iterable[str]) -> dict[str, str]:
    """Short, distinct labels: the controller name, else ``name[back-end]``, else ``name{settings}``.

    Args:
        labels: The full cell labels shown together (one figure or table).

    Returns:
        ``{full label: short label}``; two different full labels never get the same short one (the full label
        is the last resort).
    """
    labs = list(dict.fromkeys(labels))
    out: dict[str, str] = {}
    for shorten in (controller_of, _without_settings, _without_solver, str):
        cand = {lab: shorten(lab) for lab in labs if lab not in out}
        taken = list(cand.values()) + list(out.values())
        for lab, s in cand.items():
            if taken.count(s) == 1:
                out[lab] = s
    return {lab: out.get(lab, lab) for lab in labs}


def legend_note(labels: Iterable[str]) -> str:
    """``short = full configuration`` for every label that :func:`short_labels` shortened ("" if none)."""
    pairs = [(s, lab) for lab, s in short_labels(labels).items() if s != lab]
    return "; ".join(f"{s} = {lab}" for s, lab in pairs)
