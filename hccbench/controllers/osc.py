"""``osc``: prioritised, dynamically consistent Operational Space Control (docs/method.md 6.2).

The OSC law itself (:func:`hccbench.reference.osc_torque`) is the core's: its noise-free rollout is every
comparison's reference (:mod:`hccbench.reference`). This plugin runs it with noise, with the stack's ``[osc]``
gains unless the settings override them.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

from hccbench.controller import Controller, Policy
from hccbench.reference import OSCPolicy, damped_inverse, osc_torque
from hccbench.settings import nonnegative, option, positive

if TYPE_CHECKING:
    from hccbench.conic import SDPSolver
    from hccbench.scenario import Scenario

__all__ = ["OSC", "OSCPolicy", "OSCSettings", "damped_inverse", "osc_torque"]


@dataclass(frozen=True)
class OSCSettings:
    """Settings of ``osc`` (None: the stack's ``[osc]`` value)."""

    kp: float | None = option(None, "task proportional gain K_p (1/s²)", kind="float", check=positive,
                              what="a positive number")  # fmt: skip
    kd: float | None = option(None, "task derivative gain K_d (1/s)", kind="float", check=positive,
                              what="a positive number")  # fmt: skip
    damping: tuple[float, ...] | None = option(
        None, "damped-inverse λ per task", kind="floats", check=lambda v: all(x >= 0 for x in v),
        what="a list of numbers >= 0",
    )  # fmt: skip
    posture_damping: float | None = option(
        None, "null-space joint damping K_q (N·m·s/rad)", kind="float", check=nonnegative, what="a number >= 0"
    )


class OSC(Controller):
    """Prioritised dynamically consistent OSC tracking cubic-spline task references."""

    name = "osc"
    description = "Prioritised dynamically consistent operational space control (Khatib/Sentis)"
    uses_sdp = False
    settings_type = OSCSettings

    def make_policy(self, scenario: Scenario) -> OSCPolicy:
        """The OSC policy with the stack's gains (settings may override ``kp``, ``kd``, ``damping``, ...)."""
        st, s = scenario.stack, self.config
        return OSCPolicy(
            scenario.robot,
            [t.map for t in st.tasks],
            scenario.refs,
            st.dt,
            float(st.kp if s.kp is None else s.kp),
            float(st.kd if s.kd is None else s.kd),
            tuple(st.damping if s.damping is None else s.damping),
            float(st.posture_damping if s.posture_damping is None else s.posture_damping),
        )

    def prepare(self, scenario: Scenario, solver: SDPSolver | None = None) -> Policy:
        """OSC needs no offline work."""
        return Policy(self.make_policy(scenario))
