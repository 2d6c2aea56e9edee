"""The RTDE variable tables of a UR e-Series controller (names and wire types) and their packing.

Names and types follow the Universal Robots "Real-Time Data Exchange (RTDE) Guide" (PolyScope 5).
The client decodes every data package with its own type table, so each variable must be packed
with exactly the type listed here. All values travel big-endian.
"""
from __future__ import annotations

import struct

# RTDE wire type -> struct format (big-endian, without the leading '>')
TYPE_FORMATS: dict[str, str] = {
    "BOOL": "?",
    "UINT8": "B",
    "UINT32": "I",
    "UINT64": "Q",
    "INT32": "i",
    "DOUBLE": "d",
    "VECTOR3D": "3d",
    "VECTOR6D": "6d",
    "VECTOR6INT32": "6i",
    "VECTOR6UINT32": "6I",
}
TYPE_WIDTH: dict[str, int] = {"VECTOR3D": 3, "VECTOR6D": 6, "VECTOR6INT32": 6, "VECTOR6UINT32": 6}

N_INT_REGISTERS = 48
N_DOUBLE_REGISTERS = 48
BIT_REGISTER_RANGE = range(64, 128)   # individually addressable bit registers

_V6 = "VECTOR6D"
_OUTPUT_FIXED: dict[str, str] = {
    "timestamp": "DOUBLE",
    "target_q": _V6, "target_qd": _V6, "target_qdd": _V6, "target_current": _V6, "target_moment": _V6,
    "actual_q": _V6, "actual_qd": _V6, "actual_qdd": _V6, "actual_current": _V6, "actual_moment": _V6,
    "actual_current_window": _V6, "actual_current_as_torque": _V6,
    "joint_control_output": _V6,
    "actual_TCP_pose": _V6, "actual_TCP_speed": _V6, "actual_TCP_force": _V6,
    "target_TCP_pose": _V6, "target_TCP_speed": _V6,
    "actual_digital_input_bits": "UINT64",
    "joint_temperatures": _V6,
    "actual_execution_time": "DOUBLE",
    "robot_mode": "INT32",
    "joint_mode": "VECTOR6INT32",
    "safety_mode": "INT32",
    "safety_status": "INT32",
    "actual_tool_accelerometer": "VECTOR3D",
    "speed_scaling": "DOUBLE",
    "target_speed_fraction": "DOUBLE",
    "actual_momentum": "DOUBLE",
    "actual_main_voltage": "DOUBLE",
    "actual_robot_voltage": "DOUBLE",
    "actual_robot_current": "DOUBLE",
    "actual_joint_voltage": _V6,
    "actual_digital_output_bits": "UINT64",
    "runtime_state": "UINT32",
    "elbow_position": "VECTOR3D",
    "elbow_velocity": "VECTOR3D",
    "robot_status_bits": "UINT32",
    "safety_status_bits": "UINT32",
    "analog_io_types": "UINT32",
    "standard_analog_input0": "DOUBLE",
    "standard_analog_input1": "DOUBLE",
    "standard_analog_output0": "DOUBLE",
    "standard_analog_output1": "DOUBLE",
    "io_current": "DOUBLE",
    "euromap67_input_bits": "UINT32",
    "euromap67_output_bits": "UINT32",
    "euromap67_24V_voltage": "DOUBLE",
    "euromap67_24V_current": "DOUBLE",
    "tool_mode": "UINT32",
    "tool_analog_input_types": "UINT32",
    "tool_analog_input0": "DOUBLE",
    "tool_analog_input1": "DOUBLE",
    "tool_output_voltage": "INT32",
    "tool_output_current": "DOUBLE",
    "tool_temperature": "DOUBLE",
    "tcp_force_scalar": "DOUBLE",
    "output_bit_registers0_to_31": "UINT32",
    "output_bit_registers32_to_63": "UINT32",
    "input_bit_registers0_to_31": "UINT32",
    "input_bit_registers32_to_63": "UINT32",
    "tool_output_mode": "UINT8",
    "tool_digital_output0_mode": "UINT8",
    "tool_digital_output1_mode": "UINT8",
    "payload": "DOUBLE",
    "payload_cog": "VECTOR3D",
    "payload_inertia": _V6,
    "script_control_line": "UINT32",
    "ft_raw_wrench": _V6,
    "joint_position_deviation_ratio": _V6,
    "collision_detection_ratio": "DOUBLE",
    "time_scale_source": "UINT32",
    "speed_slider_mask": "UINT32",
    "speed_slider_fraction": "DOUBLE",
}

_INPUT_FIXED: dict[str, str] = {
    "speed_slider_mask": "UINT32",
    "speed_slider_fraction": "DOUBLE",
    "standard_digital_output_mask": "UINT8",
    "standard_digital_output": "UINT8",
    "configurable_digital_output_mask": "UINT8",
    "configurable_digital_output": "UINT8",
    "tool_digital_output_mask": "UINT8",
    "tool_digital_output": "UINT8",
    "standard_analog_output_mask": "UINT8",
    "standard_analog_output_type": "UINT8",
    "standard_analog_output_0": "DOUBLE",
    "standard_analog_output_1": "DOUBLE",
    "input_bit_registers0_to_31": "UINT32",
    "input_bit_registers32_to_63": "UINT32",
    "external_force_torque": _V6,
    "payload_mass": "DOUBLE",
    "payload_cog": "VECTOR3D",
    "payload_inertia": _V6,
    "script_command_interface_enabled": "UINT8",
}


def _registers(prefix: str) -> dict[str, str]:
    table = {f"{prefix}_int_register_{i}": "INT32" for i in range(N_INT_REGISTERS)}
    table.update({f"{prefix}_double_register_{i}": "DOUBLE" for i in range(N_DOUBLE_REGISTERS)})
    table.update({f"{prefix}_bit_register_{i}": "BOOL" for i in BIT_REGISTER_RANGE})
    return table


# Every output may also read back the input registers (the guide lists them under both).
OUTPUT_TYPES: dict[str, str] = {**_OUTPUT_FIXED, **_registers("output"), **_registers("input")}
INPUT_TYPES: dict[str, str] = {**_INPUT_FIXED, **_registers("input")}


def recipe_struct(types: list[str]) -> struct.Struct:
    """The big-endian struct of a recipe of wire types, after its uint8 recipe id."""
    return struct.Struct(">B" + "".join(TYPE_FORMATS[t] for t in types))


def output_types(names: list[str]) -> list[str]:
    """The wire type of each output name, 'NOT_FOUND' for a name the controller does not know."""
    return [OUTPUT_TYPES.get(n, "NOT_FOUND") for n in names]


def input_types(names: list[str]) -> list[str]:
    """The wire type of each input name, 'NOT_FOUND' for a name the controller does not know."""
    return [INPUT_TYPES.get(n, "NOT_FOUND") for n in names]
