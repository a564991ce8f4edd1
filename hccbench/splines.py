"""Task-space cubic spline references (docs/method.md 6.1).

``s = t / T``, ``ϑ(t) = ϑ0 + (ϑ^goal − ϑ0)(3s² − 2s³)`` with zero boundary velocities, derivatives
analytic, held constant for ``t > T``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class CubicReference:
    """A rest-to-rest cubic from ``start`` to ``goal`` over ``T`` seconds.

    Attributes:
        start: ϑ0 (n_i,).
        goal: ϑ^goal (n_i,).
        T: Duration (s).
    """

    start: np.ndarray
    goal: np.ndarray
    T: float

    def __call__(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Position, velocity and acceleration at time ``t`` (s)."""
        d = self.goal - self.start
        if t >= self.T:
            z = np.zeros_like(d)
            return self.goal.copy(), z, z.copy()
        s = max(t, 0.0) / self.T
        pos = self.start + d * (3 * s**2 - 2 * s**3)
        vel = d * (6 * s - 6 * s**2) / self.T
        acc = d * (6 - 12 * s) / self.T**2
        return pos, vel, acc
