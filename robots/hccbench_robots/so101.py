"""The SO-101 low-cost 6-DoF arm (The Robot Studio / Hugging Face LeRobot), from example-robot-data.

example-robot-data loads it with a free-flyer root; here it is built fixed-base from its URDF (6 revolute
joints: shoulder pan, shoulder lift, elbow flex, wrist flex, wrist roll, and the gripper's moving jaw, which
is kept as the sixth actuated joint: the arm has six STS3215 servos).

Rotor inertia (choice): the URDF has the 3-D-printed links only (0.01-0.15 kg, wrist-roll and jaw inertias
4e-5 and 2e-5 kg·m²), while each joint is driven through a 1:345 servo gearbox whose reflected rotor inertia
dominates the distal joints. Every joint gets the armature ``0.028 kg·m²`` of the STS3215 servo as identified
in MuJoCo Menagerie's ``robotstudio_so101`` model (joint class ``sts3215``); Pinocchio adds it to the diagonal
of ``M`` in CRBA, ABA and their derivatives. Torque limits are the URDF's effort limits (10 N·m; the servo's
stall torque is about 3 N·m).
"""

from __future__ import annotations

import numpy as np

from hccbench.robot import Robot
from hccbench_robots.arms import build_fixed_base

SERVO_ARMATURE = 0.028  # kg·m², reflected rotor inertia of an STS3215 servo (MuJoCo Menagerie, class sts3215)


def make_so101() -> Robot:
    """SO-101, 6 joints (5 arm joints and the jaw), fixed base, servo rotor inertia on every joint."""
    robot = build_fixed_base(
        "so101",
        "so101",
        "SO-101 low-cost 6-DoF arm (5 arm joints + jaw, servo rotor inertia), example-robot-data",
        [],
        # shoulder lifted, elbow and wrist flexed: the gripper 0.26 m in front of the base at 0.14 m height,
        # away from every joint limit and from the stretched arm (the URDF zero, near an EE singularity); the
        # jaw half open (0.5 rad), 0.67 rad from its closed limit
        [0.0, -0.8, 0.6, 0.9, 0.0, 0.5],
        {
            "ee": "gripper_frame_link",
            "wrist": "wrist_link",
            "elbow": "lower_arm_link",
            "jaw": "moving_jaw_so101_v1_link",
        },
    )
    robot.model.armature = np.full(robot.n, SERVO_ARMATURE)
    robot.data = robot.model.createData()
    return robot


make_so101.description = "SO-101 low-cost arm, 6-DoF (5 arm joints + jaw), servo rotor inertia"  # type: ignore[attr-defined]
