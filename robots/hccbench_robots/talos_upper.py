"""TALOS (PAL Robotics) upper body, fixed base, from example-robot-data.

example-robot-data loads TALOS with a free-flyer root (nq 39). Here the model is built from its URDF without a
root joint (the base link, the pelvis, is fixed in the world at the origin) and the 12 leg joints and the 2
gripper joints are locked at 0 with :func:`pinocchio.buildReducedModel`, which merges their bodies' inertias
into the pelvis and the wrists. What remains has 18 joints: torso yaw and pitch (2), both 7-DoF arms (14) and
the head's pitch and yaw (2), in that order::

    q = [torso_1, torso_2, arm_left_1..7, arm_right_1..7, head_1, head_2]

Rotor inertia: as example-robot-data's own TALOS loader, the SRDF's rotor parameters are loaded and every
joint gets the armature ``rotorInertia · rotorGearRatio²`` (0.1 kg·m² on every remaining joint). Torque
limits are the URDF's effort limits.
"""

from __future__ import annotations

import os

import numpy as np
import pinocchio as pin

from hccbench.robot import Robot
from hccbench_robots.arms import erd_urdf

# Arm joints 1-7 of the default posture: elbows bent 92 degrees, hands 0.38 m in front of the pelvis at
# 0.08 m height and 0.36 m to each side, every joint inside its limits. The right arm mirrors the left one
# (joints about z and x change sign, joints about y keep it), as in the SRDF's half_sitting posture.
LEFT_ARM_DEFAULT = (0.0, 0.25, 0.0, -1.6, 0.0, 0.0, 0.0)  # rad
MIRROR = (-1.0, -1.0, -1.0, 1.0, -1.0, -1.0, 1.0)  # sign of the right arm's joint j against the left arm's


def locked_joints(model: pin.Model) -> list[str]:
    """The joints locked for the fixed-base upper body: every leg joint and both grippers."""
    return [name for name in model.names[1:] if name.startswith(("leg_", "gripper_"))]


def make_talos_upper() -> Robot:
    """TALOS upper body: torso (2), both arms (2 x 7), head (2); 18 joints, legs and grippers locked."""
    urdf, share = erd_urdf("talos")
    full = pin.buildModelFromUrdf(urdf)
    srdf = os.path.join(os.path.dirname(os.path.dirname(urdf)), "srdf", "talos.srdf")
    pin.loadRotorParameters(full, srdf, False)
    full.armature = np.multiply(full.rotorInertia.flat, np.square(full.rotorGearRatio.flat))
    ids = [full.getJointId(j) for j in locked_joints(full)]
    model = pin.buildReducedModel(full, ids, pin.neutral(full))
    left = np.asarray(LEFT_ARM_DEFAULT)
    q_default = np.concatenate([[0.0, 0.0], left, np.asarray(MIRROR) * left, [0.0, 0.0]])
    return Robot(
        name="talos_upper",
        description="TALOS upper body, fixed base: torso 2, arms 2 x 7, head 2 (18 joints; legs, grippers locked)",
        model=model,
        urdf_path=urdf,
        package_dirs=[share],
        q_default=q_default,
        torque_limit=np.asarray(model.effortLimit, dtype=float).copy(),
        frames={
            "ee": "gripper_right_base_link",
            "right_hand": "gripper_right_base_link",
            "left_hand": "gripper_left_base_link",
            "torso": "torso_2_link",
            "head": "head_2_link",
            "gaze": "rgbd_optical_frame",
            "right_elbow": "arm_right_4_link",
            "left_elbow": "arm_left_4_link",
        },
    )


make_talos_upper.description = "TALOS humanoid upper body, 18-DoF fixed base (torso, 2 arms, head)"  # type: ignore[attr-defined]
