"""One controller cycle's published state, and the RTDE output getters that read it."""
from __future__ import annotations

import re
from dataclasses import dataclass, field
from typing import Callable

from sim.ur_controller.rtde_types import OUTPUT_TYPES

_ZERO6 = (0.0,) * 6
_ZERO3 = (0.0,) * 3
NOMINAL_JOINT_TEMPERATURE_C = 35.0     # not simulated: a warm, idle joint
NOMINAL_MAIN_VOLTAGE_V = 48.0          # not simulated: the e-Series 48 V bus
JOINT_TORQUE_PER_AMP = 12.6            # N m / A at the joint (approximate UR5e size-3 drive)


@dataclass
class Snapshot:
    """Everything an RTDE output recipe may read, for one cycle. Vectors are tuples (6,) (or (3,)),
    SI units, poses as UR pose vectors in the base frame."""

    timestamp: float = 0.0
    q: tuple = _ZERO6
    qd: tuple = _ZERO6
    qdd: tuple = _ZERO6
    target_q: tuple = _ZERO6
    target_qd: tuple = _ZERO6
    target_qdd: tuple = _ZERO6
    torque: tuple = _ZERO6
    target_torque: tuple = _ZERO6
    tcp_pose: tuple = _ZERO6
    tcp_speed: tuple = _ZERO6
    target_tcp_pose: tuple = _ZERO6
    target_tcp_speed: tuple = _ZERO6
    tool_accelerometer: tuple = _ZERO3
    elbow_position: tuple = _ZERO3
    elbow_velocity: tuple = _ZERO3
    robot_mode: int = 7
    joint_mode: tuple = (253,) * 6
    safety_mode: int = 1
    safety_status_bits: int = 1
    runtime_state: int = 1
    robot_status_bits: int = 1
    speed_scaling: float = 1.0
    target_speed_fraction: float = 1.0
    speed_slider_mask: int = 0
    execution_time_ms: float = 0.0
    deviation_ratio: tuple = _ZERO6
    payload_kg: float = 0.0
    payload_cog: tuple = _ZERO3
    digital_out_bits: int = 0
    digital_in_bits: int = 0
    out_int: list = field(default_factory=lambda: [0] * 48)
    out_double: list = field(default_factory=lambda: [0.0] * 48)
    in_int: list = field(default_factory=lambda: [0] * 48)
    in_double: list = field(default_factory=lambda: [0.0] * 48)
    out_bits: int = 0
    in_bits: int = 0


def _current(torques: tuple) -> tuple:
    return tuple(t / JOINT_TORQUE_PER_AMP for t in torques)


_FIXED: dict[str, Callable[[Snapshot], object]] = {
    "timestamp": lambda s: s.timestamp,
    "target_q": lambda s: s.target_q,
    "target_qd": lambda s: s.target_qd,
    "target_qdd": lambda s: s.target_qdd,
    "target_current": lambda s: _current(s.target_torque),
    "target_moment": lambda s: s.target_torque,
    "actual_q": lambda s: s.q,
    "actual_qd": lambda s: s.qd,
    "actual_qdd": lambda s: s.qdd,
    "actual_current": lambda s: _current(s.torque),
    "actual_current_window": lambda s: _ZERO6,
    "actual_current_as_torque": lambda s: s.torque,
    "actual_moment": lambda s: s.torque,
    "joint_control_output": lambda s: _current(s.torque),
    "actual_TCP_pose": lambda s: s.tcp_pose,
    "actual_TCP_speed": lambda s: s.tcp_speed,
    "actual_TCP_force": lambda s: _ZERO6,
    "target_TCP_pose": lambda s: s.target_tcp_pose,
    "target_TCP_speed": lambda s: s.target_tcp_speed,
    "actual_digital_input_bits": lambda s: s.digital_in_bits,
    "joint_temperatures": lambda s: (NOMINAL_JOINT_TEMPERATURE_C,) * 6,
    "actual_execution_time": lambda s: s.execution_time_ms,
    "robot_mode": lambda s: s.robot_mode,
    "joint_mode": lambda s: s.joint_mode,
    "safety_mode": lambda s: s.safety_mode,
    "safety_status": lambda s: s.safety_mode,
    "actual_tool_accelerometer": lambda s: s.tool_accelerometer,
    "speed_scaling": lambda s: s.speed_scaling,
    "target_speed_fraction": lambda s: s.target_speed_fraction,
    "actual_momentum": lambda s: 0.0,
    "actual_main_voltage": lambda s: NOMINAL_MAIN_VOLTAGE_V,
    "actual_robot_voltage": lambda s: NOMINAL_MAIN_VOLTAGE_V if s.robot_status_bits & 1 else 0.0,
    "actual_robot_current": lambda s: sum(abs(c) for c in _current(s.torque)) / 6.0,
    "actual_joint_voltage": lambda s: (NOMINAL_MAIN_VOLTAGE_V if s.robot_status_bits & 1 else 0.0,) * 6,
    "actual_digital_output_bits": lambda s: s.digital_out_bits,
    "runtime_state": lambda s: s.runtime_state,
    "elbow_position": lambda s: s.elbow_position,
    "elbow_velocity": lambda s: s.elbow_velocity,
    "robot_status_bits": lambda s: s.robot_status_bits,
    "safety_status_bits": lambda s: s.safety_status_bits,
    "speed_slider_mask": lambda s: s.speed_slider_mask,
    "speed_slider_fraction": lambda s: s.target_speed_fraction,
    "payload": lambda s: s.payload_kg,
    "payload_cog": lambda s: s.payload_cog,
    "payload_inertia": lambda s: _ZERO6,
    "joint_position_deviation_ratio": lambda s: s.deviation_ratio,
    "output_bit_registers0_to_31": lambda s: s.out_bits & 0xFFFFFFFF,
    "output_bit_registers32_to_63": lambda s: (s.out_bits >> 32) & 0xFFFFFFFF,
    "input_bit_registers0_to_31": lambda s: s.in_bits & 0xFFFFFFFF,
    "input_bit_registers32_to_63": lambda s: (s.in_bits >> 32) & 0xFFFFFFFF,
}
_REGISTER = re.compile(r"^(input|output)_(int|double|bit)_register_(\d+)$")
_ZERO_BY_TYPE = {"VECTOR3D": _ZERO3, "VECTOR6D": _ZERO6, "VECTOR6INT32": (0,) * 6, "DOUBLE": 0.0}


def output_getter(name: str) -> Callable[[Snapshot], object]:
    """A function reading output `name` from a Snapshot, in the shape its RTDE type packs."""
    if name in _FIXED:
        return _FIXED[name]
    m = _REGISTER.match(name)
    if m:
        side, kind, i = m.group(1), m.group(2), int(m.group(3))
        if kind == "bit":
            attr = "out_bits" if side == "output" else "in_bits"
            return lambda s: bool((getattr(s, attr) >> i) & 1)
        attr = ("out_" if side == "output" else "in_") + kind
        return lambda s: getattr(s, attr)[i]
    if name not in OUTPUT_TYPES:
        raise KeyError(f"unknown RTDE output {name!r}")
    # Documented outputs this simulation does not model (tool I/O, euromap67, analog I/O...):
    # their idle value.
    zero = _ZERO_BY_TYPE.get(OUTPUT_TYPES[name], 0)
    return lambda s: zero
