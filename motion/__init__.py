"""Arm kinematics, trajectories, limit and collision checks, and the Arm protocol.

The ur-rtde driver (`motion.ur_rtde_arm.UrRtdeArm`) is not imported here, so nothing pulls in the
hardware SDK unless asked for.
"""
from motion.arm import (Arm, ArmDisconnected, ArmError, ArmFault, ArmState, ArmStatus,
                        EmergencyStop, ExecutionReport, ExecutionTimeout, ProtectiveStop)
from motion.arm_spec import ArmSpec, available_arms, load_arm_spec
from motion.checks import Box, CameraBody, CellGeometry, CheckReport, PlanChecker, check_limits
from motion.errors import PlanRejected
from motion.kinematics import ArmModel, IKSolution, Unreachable
from motion.trajectory import (CONTROL_PERIOD_S, CartesianLimits, JointGoal, JointLimits, LinearGoal,
                               Plan, PoseGoal, Segment, TrajectoryPlanner, cycle_goals,
                               validate_speed_fraction)

__all__ = [
    "Arm", "ArmDisconnected", "ArmError", "ArmFault", "ArmModel", "ArmSpec", "ArmState", "ArmStatus",
    "Box", "CONTROL_PERIOD_S", "CameraBody", "CartesianLimits", "CellGeometry", "CheckReport",
    "EmergencyStop", "ExecutionReport", "ExecutionTimeout", "IKSolution", "JointGoal", "JointLimits",
    "LinearGoal", "Plan", "PlanChecker", "PlanRejected", "PoseGoal", "ProtectiveStop", "Segment",
    "TrajectoryPlanner", "Unreachable", "available_arms", "check_limits", "cycle_goals",
    "load_arm_spec", "validate_speed_fraction",
]
