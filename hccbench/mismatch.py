"""Model mismatch: a simulation plant whose parameters differ from the model every controller uses.

The controllers keep the nominal robot (their linearisation, references, OSC/HQP dynamics); only the
simulator runs the mismatched plant, the same for every controller of a comparison, with the same noise bank
(common random numbers stay exact: the noise draws do not depend on the plant). A :class:`Mismatch` states

- ``mass``: every link's mass is off by this fraction, ``m̃_j = (1 + s_j·mass) m_j``;
- ``inertia``: every link's rotational inertia about its centre of mass is off by this fraction,
  ``Ĩ_j = (1 + s_j·inertia) I_j`` (the centre of mass stays where it is);
- ``friction``: joint viscous friction ``τ_f = −D q̇`` in the simulator, ``D`` in N·m·s/rad (the
  controllers model none);
- ``delay``: 0 or 1 control interval of actuation delay (:func:`hccbench.sim.rollout`).

The signs ``s_j = ±1`` of the links ``j = 1..nbodies`` (Pinocchio's ``model.inertias[1:]``; bodies merged by
locking joints count as one) are drawn by ``numpy.random.default_rng(seed).choice([-1, 1])``, one per link:
deterministic from ``seed`` (default 0), and every link is off by exactly the stated fraction. The same sign
scales a link's mass and its inertia (a denser or lighter link), so the mismatched inertia stays physically
consistent. Rotor inertia (``model.armature``) is not changed.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from hccbench.robot import Robot
from hccbench.sim import Plant


@dataclass(frozen=True)
class Mismatch:
    """How the simulated plant differs from the controllers' model (module docstring).

    Attributes:
        mass: Fraction by which every link mass is off, in [0, 1).
        inertia: Fraction by which every link's rotational inertia is off, in [0, 1).
        friction: Joint viscous friction D (n,), N·m·s/rad (empty: none).
        delay: Actuation delay in control intervals (0 or 1).
        seed: Seed of the per-link signs.
    """

    mass: float = 0.0
    inertia: float = 0.0
    friction: tuple[float, ...] = ()
    delay: int = 0
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("mass", "inertia"):
            v = getattr(self, name)
            if not 0.0 <= v < 1.0:
                raise ValueError(f"mismatch {name} fraction must be in [0, 1), got {v!r}")
        if any(d < 0.0 for d in self.friction):
            raise ValueError(f"mismatch friction must be >= 0 N·m·s/rad, got {list(self.friction)}")
        if self.delay not in (0, 1):
            raise ValueError(f"mismatch delay must be 0 or 1 control intervals, got {self.delay!r}")

    @property
    def nominal(self) -> bool:
        """True when the simulated plant is the controllers' model."""
        return self.mass == 0.0 and self.inertia == 0.0 and not any(self.friction) and self.delay == 0

    def label(self) -> str:
        """Short label, e.g. ``mass 10%, inertia 10%, friction 0.5, delay 1`` (``nominal`` when none)."""
        if self.nominal:
            return "nominal"
        parts = []
        if self.mass:
            parts.append(f"mass {100 * self.mass:g}%")
        if self.inertia:
            parts.append(f"inertia {100 * self.inertia:g}%")
        if any(self.friction):
            d = sorted(set(self.friction))
            parts.append("friction " + (f"{d[0]:g}" if len(d) == 1 else f"{d[0]:g}-{d[-1]:g}"))
        if self.delay:
            parts.append(f"delay {self.delay}")
        return ", ".join(parts)


def link_signs(nbodies: int, seed: int) -> np.ndarray:
    """The signs ``s_j = ±1`` (nbodies,) of the per-link errors, from ``default_rng(seed)``."""
    return np.random.default_rng(seed).choice(np.array([-1.0, 1.0]), size=nbodies)


def mismatched_model(model: pin.Model, mismatch: Mismatch) -> pin.Model:
    """A copy of ``model`` with every link's mass and rotational inertia scaled as ``mismatch`` states."""
    out = pin.Model(model)
    signs = link_signs(len(model.inertias) - 1, mismatch.seed)
    for j, s in enumerate(signs, start=1):
        nominal = model.inertias[j]
        out.inertias[j] = pin.Inertia(
            (1.0 + s * mismatch.mass) * nominal.mass,
            nominal.lever.copy(),
            (1.0 + s * mismatch.inertia) * nominal.inertia.copy(),
        )
    return out


def mismatched_robot(robot: Robot, mismatch: Mismatch) -> Robot:
    """The robot with a mismatched model (same name, frames, limits and default configuration)."""
    return dataclasses.replace(robot, model=mismatched_model(robot.model, mismatch))


def friction_vector(mismatch: Mismatch, n: int) -> np.ndarray | None:
    """``D`` (n,) in N·m·s/rad, or None without friction.

    Raises:
        ValueError: A friction list whose length is neither 1 nor ``n``.
    """
    if not any(mismatch.friction):
        return None
    d = np.asarray(mismatch.friction, dtype=float)
    if d.size == 1:
        return np.full(n, float(d[0]))
    if d.size != n:
        raise ValueError(f"mismatch friction has {d.size} entries; the robot has {n} joints")
    return d


def simulation_plant(plant: Plant, mismatch: Mismatch | None) -> Plant:
    """The plant the simulator runs: ``plant`` itself when there is no mismatch, else the mismatched copy.

    Noise (W, reading, model), Δt and substeps are the nominal plant's.
    """
    if mismatch is None or mismatch.nominal:
        return plant
    robot = plant.robot
    if mismatch.mass or mismatch.inertia:
        robot = mismatched_robot(robot, mismatch)
    return dataclasses.replace(
        plant, robot=robot, friction=friction_vector(mismatch, plant.n), delay=int(mismatch.delay)
    )
