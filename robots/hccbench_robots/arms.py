"""Fixed-base arms from example-robot-data (Panda, UR5, Unitree Z1).

Models for dynamics are built from the URDF path (about 1 ms), never by parsing meshes; gripper joints are
locked at their reference value with :func:`pinocchio.buildReducedModel` so that ``nq = nv`` equals the
arm's joint count.
"""

from __future__ import annotations

import os
from collections.abc import Sequence

import numpy as np
import pinocchio as pin

from hccbench.robot import Robot


def erd_urdf(name: str) -> tuple[str, str]:
    """URDF path of an example-robot-data robot and the ``package://`` root that resolves its meshes."""
    import example_robot_data as erd

    loader = erd.ROBOTS[name]
    rel = os.path.join(loader.path, loader.urdf_subpath, loader.urdf_filename)
    robots_dir = erd.getModelPath(rel)
    urdf = os.path.normpath(os.path.join(robots_dir, rel))
    share = os.path.normpath(os.path.join(robots_dir, os.pardir, os.pardir))
    return urdf, share


def build_fixed_base(
    name: str,
    erd_name: str,
    description: str,
    locked: Sequence[str],
    q_default: Sequence[float],
    frames: dict[str, str],
) -> Robot:
    """A fixed-base :class:`Robot` from an example-robot-data URDF (no root joint, no meshes parsed).

    Args:
        name: Registry name.
        erd_name: example-robot-data robot name.
        description: One line.
        locked: Joints locked at their neutral value (0) with :func:`pinocchio.buildReducedModel`.
        q_default: Default configuration of the remaining joints (rad / m).
        frames: Aliases of frame names.
    """
    urdf, share = erd_urdf(erd_name)
    full = pin.buildModelFromUrdf(urdf)
    if locked:
        ids = [full.getJointId(j) for j in locked]
        model = pin.buildReducedModel(full, ids, pin.neutral(full))
    else:
        model = full
    return Robot(
        name=name,
        description=description,
        model=model,
        urdf_path=urdf,
        package_dirs=[share],
        q_default=np.asarray(q_default, dtype=float),
        torque_limit=np.asarray(model.effortLimit, dtype=float).copy(),
        frames=frames,
    )


def make_panda() -> Robot:
    """Franka Emika Panda, 7 arm joints (fingers locked)."""
    return build_fixed_base(
        "panda",
        "panda",
        "Franka Emika Panda, 7-DoF arm (fingers locked), example-robot-data",
        ["panda_finger_joint1", "panda_finger_joint2"],
        [0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785],
        {"ee": "panda_hand_tcp", "wrist": "panda_link6", "elbow": "panda_link4"},
    )


def make_ur5() -> Robot:
    """Universal Robots UR5, 6 joints."""
    return build_fixed_base(
        "ur5",
        "ur5",
        "Universal Robots UR5, 6-DoF arm, example-robot-data",
        [],
        [0.0, -1.2, 1.6, -1.9, -1.57, 0.0],
        {"ee": "tool0", "wrist": "wrist_1_link", "elbow": "forearm_link"},
    )


def make_z1() -> Robot:
    """Unitree Z1, 6 arm joints (gripper locked)."""
    return build_fixed_base(
        "z1",
        "z1",
        "Unitree Z1, 6-DoF arm (gripper locked), example-robot-data",
        ["jointGripper"],
        [0.0, 1.2, -1.2, 0.0, 0.0, 0.0],
        {"ee": "gripperStator", "wrist": "link04", "elbow": "link03"},
    )


make_panda.description = "Franka Emika Panda, 7-DoF (fingers locked)"  # type: ignore[attr-defined]
make_ur5.description = "Universal Robots UR5, 6-DoF"  # type: ignore[attr-defined]
make_z1.description = "Unitree Z1, 6-DoF (gripper locked)"  # type: ignore[attr-defined]
