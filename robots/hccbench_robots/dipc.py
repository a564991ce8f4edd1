"""The paper's double inverted pendulum on a cart (DIPC), built from a URDF and loaded with Pinocchio.

Conventions (docs/method.md section 8): ``q = [x_cart, θ1, θ2]``, θ1 from the upward vertical (positive toward
+x, a rotation about +y), θ2 relative to link 1. End effector
``(x + l1 sin θ1 + l2 sin(θ1+θ2), l1 cos θ1 + l2 cos(θ1+θ2))`` in the x-z plane, height from the pivot.
"""

from __future__ import annotations

from importlib.resources import files

import numpy as np
import pinocchio as pin

from hccbench.robot import Robot

CART_MASS = 5.0  # kg
LINK_MASS = 1.0  # kg
LINK_LENGTH = 1.0  # m
GRAVITY = 9.81  # m/s^2


def urdf_path() -> str:
    """Path of the DIPC URDF shipped with this package."""
    return str(files("hccbench_robots") / "urdf" / "dipc.urdf")


def make_dipc() -> Robot:
    """Build the DIPC robot (nq = nv = 3; joints PX, RY, RY)."""
    path = urdf_path()
    model = pin.buildModelFromUrdf(path)
    model.gravity.linear = np.array([0.0, 0.0, -GRAVITY])
    return Robot(
        name="dipc",
        description="Double inverted pendulum on a cart (paper scenario): cart 5 kg, two 1 kg / 1 m rods",
        model=model,
        urdf_path=path,
        package_dirs=[],
        q_default=np.array([0.0, 1.0472, -0.5236]),
        torque_limit=np.full(3, np.inf),
        frames={"ee": "ee", "cart": "cart"},
        planar=(0, 2),
    )


make_dipc.description = "Double inverted pendulum on a cart (the paper's 3-DoF scenario)"  # type: ignore[attr-defined]
