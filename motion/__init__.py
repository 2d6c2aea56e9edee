"""Arm kinematics, trajectories, limit and collision checks, and the Arm protocol."""
from motion.arm_spec import ArmSpec, available_arms, load_arm_spec

__all__ = ["ArmSpec", "available_arms", "load_arm_spec"]
