"""Names of the cells of a comparison: the reference controller, the noise-free reference and cell labels.

One concept, no dependencies: the suites (:mod:`hccbench.suites`), the comparison runner
(:mod:`hccbench.evaluate`) and the studies all name cells the same way through this module.
"""

from __future__ import annotations

from typing import Any

REFERENCE_CONTROLLER = "osc"  # variance ratios are relative to OSC w/ noise (docs/method.md 7)
NOISE_FREE_LABEL = "osc w/o"  # the noise-free OSC reference rollout (scenario.X_ref)


def _fmt(v: Any) -> str:
    return f"{v:g}" if isinstance(v, float) else str(v)


def cell_label(controller: str, solver: str, settings: dict[str, Any]) -> str:
    """Human label of a cell: ``name[solver]{k=v,...}`` (solver and settings only when present)."""
    lab = controller + (f"[{solver}]" if solver else "")
    if settings:
        lab += "{" + ",".join(f"{k}={_fmt(v)}" for k, v in sorted(settings.items())) + "}"
    return lab
