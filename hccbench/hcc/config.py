"""The typed ``[hcc]`` table of a task stack: every HCC option, its default, its allowed values, declared once.

A stack's ``[hcc]`` table (docs/tasks.md) holds the options that define the HCC *problem* and are shared by
every formulation (``hcc``, ``hcc-sf``, ``hcc-fast``, ``hcc-iter``, ``cs-weighted``): the preservation rule and its
margins (docs/method.md 3.5), the chance-constraint form, state and stages (§4), the hierarchy definition
(§3.3, §11), how the history formulation is executed (§5), the terminal mean targets and the pre-stabiliser
(§2). :class:`HCCConfig` is a frozen dataclass whose field metadata is the schema: the task-file loader
(:mod:`hccbench.taskfile`) and the controllers validate against it, docs/tasks.md documents it.

It also reads as a read-only mapping of its fields (``dict(cfg)``, ``cfg["margin"]``, ``cfg.get("chance")``)
for code that treats the table as data (content hashes of cells, reports).

The margin rules (docs/method.md 3.5, issue 14 item 6): when preserving, a level solves its *own* terminal bound
at ``margin · Σ^d`` and its own chance bound at ``chance_margin · c`` (``chance_margin`` defaults to ``margin``)
while lower levels re-impose them at ``Σ^d`` and ``c``; without preservation both factors are 1
(:attr:`HCCConfig.terminal_factor`, :attr:`HCCConfig.chance_factor`; the margins themselves are applied in
:mod:`hccbench.hcc.bounds`).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field, fields
from typing import Any

HIERARCHIES = ("auto", "noise", "state")
CHANCE_FORMS = ("lmax", "trace", "off")
CHANCE_STATES = ("full", "position")
EXECUTIONS = ("reconstruction", "markov")
TARGETS = ("reference", "goal")


def _opt(default: Any, kind: str, meaning: str, choices: tuple[str, ...] = ()) -> Any:
    """A config field with its task-file type text, one-line meaning and allowed values."""
    return field(default=default, metadata={"kind": kind, "meaning": meaning, "choices": choices})


def _margin_ok(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(float(v)) and 0 < float(v) <= 1


@dataclass(frozen=True, eq=False)
class HCCConfig(Mapping[str, Any]):
    """The ``[hcc]`` options (defaults: docs/method.md 8.1).

    Attributes:
        prestabilize: TV-LQR pre-stabilisation of the history formulation (docs/method.md §2).
        margin: Own terminal bound factor when preserving (``margin · Σ^d``; higher levels keep ``Σ^d``).
        chance_margin: Own chance bound factor when preserving (``chance_margin · c``); None: ``margin``.
        preserve: Re-impose the terminal and chance bounds of every higher level (docs/method.md 3.5).
        hierarchy: ``"noise"`` (higher policies fixed as noise feedback, §3.3), ``"state"`` (as state-feedback
            gains, §11) or ``"auto"``: each formulation's own (:func:`resolve_hierarchy`).
        chance: ``"lmax"`` (S-13), ``"trace"`` (Markov bound) or ``"off"``.
        chance_state: Chance constraint on the ``"full"`` task state or the ``"position"`` part.
        terminal_chance: Also impose the chance constraint at ``τ = N``.
        execution: How ``hcc`` runs on the plant: ``"reconstruction"`` (§5 steps 1-4) or ``"markov"``.
        target: Terminal mean targets: the noise-free ``"reference"``'s terminal task positions or the ``"goal"``.
    """

    prestabilize: bool = _opt(True, "boolean", "TV-LQR pre-stabilisation (default true)")
    margin: float = _opt(0.95, "number in (0, 1]", "own terminal bound factor when preserving (default 0.95)")
    chance_margin: float | None = _opt(
        None, "number in (0, 1]", "own chance bound factor when preserving (default: margin)"
    )
    preserve: bool = _opt(True, "boolean", "re-impose higher-priority constraints (default true)")
    hierarchy: str = _opt(
        "auto",
        '"auto", "noise" or "state"',
        "higher-priority policies fixed as noise or state feedback (auto: hcc noise, hcc-sf state)",
        HIERARCHIES,
    )
    chance: str = _opt("lmax", '"lmax", "trace" or "off"', "chance-constraint form (default lmax, S-13)", CHANCE_FORMS)
    chance_state: str = _opt(
        "full", '"full" or "position"', "chance constraint on full task state or positions", CHANCE_STATES
    )
    terminal_chance: bool = _opt(False, "boolean", "also impose the chance constraint at τ = N (default false)")
    execution: str = _opt(
        "reconstruction", '"reconstruction" or "markov"', "how `hcc` runs on the plant (section 5)", EXECUTIONS
    )
    target: str = _opt(
        "reference", '"reference" or "goal"', "terminal mean target: noise-free OSC or the goal", TARGETS
    )

    def __post_init__(self) -> None:
        for f in fields(self):
            problem = check_value(f.name, getattr(self, f.name))
            if problem:
                raise ValueError(f"[hcc] {f.name}: {problem}")

    # ------------------------------------------------------------------ mapping view
    def __getitem__(self, key: str) -> Any:
        if key not in KEYS:
            raise KeyError(key)
        return getattr(self, key)

    def __iter__(self) -> Iterator[str]:
        return iter(KEYS)

    def __len__(self) -> int:
        return len(KEYS)

    def __repr__(self) -> str:
        return "HCCConfig(" + ", ".join(f"{k}={getattr(self, k)!r}" for k in KEYS) + ")"

    # ------------------------------------------------------------------ derived
    @property
    def terminal_factor(self) -> float:
        """Factor on a level's own terminal bound: ``margin`` when preserving, else 1."""
        return float(self.margin) if self.preserve else 1.0

    @property
    def chance_factor(self) -> float:
        """Factor on a level's own chance bound: ``chance_margin`` (default ``margin``) when preserving, else 1."""
        if not self.preserve:
            return 1.0
        return float(self.margin if self.chance_margin is None else self.chance_margin)

    def chance_stages(self, N: int) -> tuple[int, ...]:
        """Constrained stages: ``1..N−1``, plus ``N`` with ``terminal_chance`` (docs/method.md 8.1)."""
        return chance_stages(N, self.terminal_chance)

    def replace(self, **changes: Any) -> HCCConfig:
        """A copy with some options changed (validated)."""
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict of every option."""
        return {k: getattr(self, k) for k in KEYS}


KEYS: tuple[str, ...] = tuple(f.name for f in fields(HCCConfig))


def chance_stages(N: int, terminal_chance: bool = False) -> tuple[int, ...]:
    """The stages a chance constraint is imposed on: ``1..N−1`` (+ ``N`` with ``terminal_chance``).

    τ = 0 is left out: ``δx_0`` depends on no decision variable (docs/method.md §4).
    """
    return tuple(range(1, N)) + ((N,) if terminal_chance else ())


def schema() -> dict[str, tuple[bool, str, str]]:
    """``{key: (required, type text, meaning)}`` of the ``[hcc]`` table, as :data:`hccbench.taskfile.SCHEMA`."""
    return {f.name: (False, f.metadata["kind"], f.metadata["meaning"]) for f in fields(HCCConfig)}


def choices(key: str) -> tuple[str, ...]:
    """Allowed values of a string option (empty for booleans and numbers)."""
    return next(f.metadata["choices"] for f in fields(HCCConfig) if f.name == key)


def check_value(key: str, value: Any) -> str:
    """Why ``value`` is not valid for option ``key`` ("" when it is), in the words of a one-line error."""
    if key not in KEYS:
        return f"unknown key (valid in [hcc]: {', '.join(KEYS)})"
    opts = choices(key)
    if opts:
        return "" if value in opts else f"expected one of {', '.join(opts)}, got {value!r}"
    if key in ("margin", "chance_margin"):
        if key == "chance_margin" and value is None:
            return ""
        return "" if _margin_ok(value) else f"expected a number in (0, 1], got {value!r}"
    return "" if isinstance(value, bool) else f"expected true or false, got {value!r}"


def from_mapping(values: Mapping[str, Any], base: HCCConfig | None = None) -> HCCConfig:
    """An :class:`HCCConfig` from ``base`` (default: the defaults) with ``values`` applied.

    Raises:
        KeyError: An unknown key (the message lists the valid ones).
        ValueError: A bad value (the message names the key, the value and the valid ones).
    """
    out = {k: getattr(base or DEFAULTS, k) for k in KEYS}
    for k, v in values.items():
        problem = check_value(k, v)
        if problem:
            raise (KeyError if k not in KEYS else ValueError)(f"{k}: {problem}")
        out[k] = float(v) if k in ("margin", "chance_margin") and v is not None else v
    return HCCConfig(**out)


def resolve_hierarchy(value: str, own: str) -> str:
    """The hierarchy definition a formulation solves: ``"auto"`` means the formulation's ``own`` one.

    docs/method.md 8.1: the history formulation (``hcc``) fixes higher levels as noise feedback (``own = "noise"``,
    the paper's), the per-stage formulations (``hcc-sf``, ``hcc-fast``) as state-feedback gains
    (``own = "state"``). This is the only place ``"auto"`` is resolved.

    Raises:
        ValueError: ``value`` is none of auto, noise, state.
    """
    if value not in HIERARCHIES:
        raise ValueError(f"hierarchy '{value}' is not one of {', '.join(HIERARCHIES)}")
    return own if value == "auto" else value


DEFAULTS = HCCConfig()
