"""Arm kinematics, trajectories, limit and collision checks, and the Arm protocol."""
from motion.arm_spec import ArmSpec, available_arms, load_arm_spec
from motion.kinematics import ArmModel, IKSolution, Unreachable

__all__ = ["ArmModel", "ArmSpec", "IKSolution", "Unreachable", "available_arms", "load_arm_spec"]
