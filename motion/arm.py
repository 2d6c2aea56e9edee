"""The `Arm` protocol every arm driver implements (the ur-rtde driver and the simulated arm).

Units: rad, rad/s, s; poses are 4x4 T_base_* in UR's `base` frame. A driver validates every
setpoint against the joint position and speed limits before it leaves the computer, and
raises the typed exceptions below; the cell's state machine is the only place that decides
what to do about them.
"""
from __future__ import annotations

import enum
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

from motion.executed import MeasuredMotion
from motion.trajectory import Plan


class ArmState(enum.Enum):
    OK = "ok"
    MOVING = "moving"
    PROTECTIVE_STOP = "protective_stop"
    EMERGENCY_STOP = "emergency_stop"
    DISCONNECTED = "disconnected"
    FAULT = "fault"


@dataclass(frozen=True)
class ArmStatus:
    """State plus a human-readable fault text ('' when none) and the speed scaling in force."""

    state: ArmState
    fault: str = ""
    speed_scaling: float = 1.0  # the controller's speed slider x safety scaling, 0..1

    @property
    def ok(self) -> bool:
        return self.state is ArmState.OK


@dataclass(frozen=True)
class ExecutionReport:
    """How a streamed plan went: its duration (s), number of setpoints, the largest joint
    tracking error during the move and the error at the end (rad), and the joints the arm
    measured while it moved (None where the driver does not record them), which the cell counts
    against the limits (motion.executed)."""

    duration_s: float
    samples: int
    max_tracking_error_rad: float
    final_error_rad: float
    measured: MeasuredMotion | None = None


class ArmError(RuntimeError):
    """Base of the arm's typed failures. `measured`: the joints measured during the motion up to
    the moment the driver saw the failure, where `execute` recorded them (not the braking after it)."""

    measured: MeasuredMotion | None = None


class ProtectiveStop(ArmError):
    """The controller stopped the arm (collision, limit, operator); it needs an explicit unlock."""


class EmergencyStop(ArmError):
    """The emergency stop is engaged; release it on the teach pendant, then unlock."""


class ArmDisconnected(ArmError):
    """The connection to the controller is gone (cable, controller off, script stopped)."""


class ArmFault(ArmError):
    """Any other refusal or failure (a setpoint outside limits, a following error, bad state)."""


class ExecutionTimeout(ArmError):
    """A blocking call did not return within our own deadline."""


@runtime_checkable
class Arm(Protocol):
    """A 6-DoF arm the cell can drive."""

    def connect(self) -> None:
        """Open the connection (bounded retries); raises ArmDisconnected with likely causes."""
        ...

    def close(self) -> None:
        """Stop streaming and disconnect; idempotent and safe in `finally`."""
        ...

    def status(self) -> ArmStatus:
        ...

    def q(self) -> np.ndarray:
        """Measured joint angles (6,) rad."""
        ...

    def tcp_pose(self) -> np.ndarray:
        """T_base_tcp from the controller's own (calibrated) kinematics."""
        ...

    def flange_pose(self) -> np.ndarray:
        """T_base_flange from the controller's own kinematics (TCP pose with zero TCP offset)."""
        ...

    def forward_kinematics(self, q: np.ndarray) -> np.ndarray:
        """T_base_tcp at joint vector q (6,) rad from the controller's own calibrated kinematics
        (ur_rtde getForwardKinematics): where the TCP will really be when the arm reaches q."""
        ...

    def execute(self, plan: Plan) -> ExecutionReport:
        """Stream the plan's setpoints at the control rate; returns when the arm is at rest."""
        ...

    def move_to(self, q_goal: np.ndarray, speed_fraction: float = 0.1) -> ExecutionReport:
        """A slow joint move (recovery, homing)."""
        ...

    def stop(self) -> None:
        """Controlled deceleration to rest."""
        ...

    def unlock_protective_stop(self) -> None:
        """Clear a protective stop once the cause is removed (operator action on hardware)."""
        ...


@runtime_checkable
class PausableArm(Arm, Protocol):
    """An arm an operator can pause from another thread (the browser console): both drivers.
    These three only set flags the streaming loop reads; none touches the controller or physics."""

    def pause(self) -> None:
        """A streaming plan slows to rest along its path (within the joint limits) and holds."""
        ...

    def resume(self) -> None:
        """The held plan's clock ramps back up from where it stopped; the motion completes."""
        ...

    def request_stop(self) -> None:
        """A streaming plan slows to rest and `execute` raises ArmFault; no effect otherwise."""
        ...
