"""UR controller state codes (robot mode, safety mode, runtime state) and status bit layouts, as
the RTDE guide and the dashboard server define them."""
from __future__ import annotations

from enum import IntEnum


class RobotMode(IntEnum):
    NO_CONTROLLER = -1
    DISCONNECTED = 0
    CONFIRM_SAFETY = 1
    BOOTING = 2
    POWER_OFF = 3
    POWER_ON = 4
    IDLE = 5
    BACKDRIVE = 6
    RUNNING = 7
    UPDATING_FIRMWARE = 8


class SafetyMode(IntEnum):
    NORMAL = 1
    REDUCED = 2
    PROTECTIVE_STOP = 3
    RECOVERY = 4
    SAFEGUARD_STOP = 5
    SYSTEM_EMERGENCY_STOP = 6
    ROBOT_EMERGENCY_STOP = 7
    VIOLATION = 8
    FAULT = 9
    VALIDATE_JOINT_ID = 10
    UNDEFINED_SAFETY_MODE = 11
    AUTOMATIC_MODE_SAFEGUARD_STOP = 12
    SYSTEM_THREE_POSITION_ENABLING_STOP = 13


class RuntimeState(IntEnum):
    STOPPING = 0
    STOPPED = 1
    PLAYING = 2
    PAUSING = 3
    PAUSED = 4
    RESUMING = 5


# robot_status_bits
ROBOT_STATUS_POWER_ON = 1 << 0
ROBOT_STATUS_PROGRAM_RUNNING = 1 << 1
ROBOT_STATUS_TEACH_BUTTON = 1 << 2
ROBOT_STATUS_POWER_BUTTON = 1 << 3

# safety_status_bits
SAFETY_BIT = {
    SafetyMode.NORMAL: 0,
    SafetyMode.REDUCED: 1,
    SafetyMode.PROTECTIVE_STOP: 2,
    SafetyMode.RECOVERY: 3,
    SafetyMode.SAFEGUARD_STOP: 4,
    SafetyMode.SYSTEM_EMERGENCY_STOP: 5,
    SafetyMode.ROBOT_EMERGENCY_STOP: 6,
    SafetyMode.VIOLATION: 8,
    SafetyMode.FAULT: 9,
}
SAFETY_STATUS_EMERGENCY_STOPPED = 1 << 7
SAFETY_STATUS_STOPPED_DUE_TO_SAFETY = 1 << 10

# joint_mode: 253 = JOINT_RUNNING_MODE, 236 = JOINT_POWER_OFF_MODE, 245 = JOINT_IDLE_MODE
JOINT_MODE_FOR_ROBOT_MODE = {RobotMode.POWER_OFF: 236, RobotMode.IDLE: 245, RobotMode.POWER_ON: 245,
                             RobotMode.RUNNING: 253}

ROBOT_MODE_NAMES = {m.value: m.name for m in RobotMode}
SAFETY_MODE_NAMES = {m.value: m.name for m in SafetyMode}
RUNTIME_STATE_NAMES = {m.value: m.name for m in RuntimeState}


def safety_status_bits(mode: SafetyMode) -> int:
    """The safety_status_bits word of a safety mode."""
    bits = 1 << SAFETY_BIT[mode] if mode in SAFETY_BIT else 0
    if mode in (SafetyMode.SYSTEM_EMERGENCY_STOP, SafetyMode.ROBOT_EMERGENCY_STOP):
        bits |= SAFETY_STATUS_EMERGENCY_STOPPED
    if mode not in (SafetyMode.NORMAL, SafetyMode.REDUCED):
        bits |= SAFETY_STATUS_STOPPED_DUE_TO_SAFETY
    return bits
