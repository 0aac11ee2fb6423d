"""The RTDE wire format (protocol version 2) as the controller side speaks it.

A message is `>HB` (total size including the 3 header bytes, message type) and a payload.
Setup messages name the fields of a recipe; data packages (`U`) carry a recipe id byte and
the fields packed big-endian without padding, each in its RTDE type. ur_rtde decides a
field's type from its name, so this module does too (`output_type`, `input_type`).
"""

from __future__ import annotations

import re
import struct
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any

RTDE_PORT = 30004
DASHBOARD_PORT = 29999
SCRIPT_PORT = 30003

# Message types (ASCII letters).
REQUEST_PROTOCOL_VERSION = 86  # V
GET_URCONTROL_VERSION = 118  # v
TEXT_MESSAGE = 77  # M
DATA_PACKAGE = 85  # U
CONTROL_PACKAGE_SETUP_OUTPUTS = 79  # O
CONTROL_PACKAGE_SETUP_INPUTS = 73  # I
CONTROL_PACKAGE_START = 83  # S
CONTROL_PACKAGE_PAUSE = 80  # P

# RTDE type name -> struct format (big-endian, no padding).
TYPE_FORMATS = {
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
_VECTOR3D_OUTPUTS = {"actual_tool_accelerometer", "payload_cog", "elbow_position", "elbow_velocity"}
_DOUBLE_OUTPUTS = {
    "timestamp",
    "actual_execution_time",
    "speed_scaling",
    "target_speed_fraction",
    "actual_momentum",
    "actual_main_voltage",
    "actual_robot_voltage",
    "actual_robot_current",
    "standard_analog_input0",
    "standard_analog_input1",
    "standard_analog_output0",
    "standard_analog_output1",
    "payload",
    "tool_analog_input0",
    "tool_analog_input1",
    "tool_output_current",
    "tool_temperature",
    "io_current",
    "actual_robot_energy_consumed",
    "actual_robot_braking_energy_dissipated",
}
_INT32_OUTPUTS = {"robot_mode", "safety_mode", "safety_status", "tool_mode", "tool_output_voltage"}
_UINT32_OUTPUTS = {
    "runtime_state",
    "robot_status_bits",
    "safety_status_bits",
    "analog_io_types",
    "output_bit_registers0_to_31",
    "output_bit_registers32_to_63",
    "tool_analog_input_types",
    "euromap67_input_bits",
    "euromap67_output_bits",
}
_UINT64_OUTPUTS = {"actual_digital_input_bits", "actual_digital_output_bits"}
_UINT8_INPUTS = {
    "standard_digital_output_mask",
    "standard_digital_output",
    "configurable_digital_output_mask",
    "configurable_digital_output",
    "tool_digital_output_mask",
    "tool_digital_output",
    "standard_analog_output_mask",
    "standard_analog_output_type",
}
# VECTOR6D outputs a real controller knows; any other unknown name also decodes as VECTOR6D
# (ur_rtde's fallback), and the simulator notes it in `unknown_outputs`.
KNOWN_VECTOR6D_OUTPUTS = {
    "target_q",
    "target_qd",
    "target_qdd",
    "target_current",
    "target_moment",
    "actual_q",
    "actual_qd",
    "actual_qdd",
    "actual_current",
    "actual_moment",
    "joint_control_output",
    "actual_TCP_pose",
    "actual_TCP_speed",
    "actual_TCP_force",
    "target_TCP_pose",
    "target_TCP_speed",
    "joint_temperatures",
    "actual_joint_voltage",
    "ft_raw_wrench",
    "payload_inertia",
    "tcp_offset",
    "actual_current_window",
    "actual_current_as_torque",
}


def output_type(name: str) -> str:
    """RTDE type of an output field, as ur_rtde decodes it (unknown names: VECTOR6D)."""
    if re.fullmatch(r"output_int_register_\d+", name):
        return "INT32"
    if re.fullmatch(r"output_double_register_\d+", name):
        return "DOUBLE"
    if re.fullmatch(r"output_bit_register_\d+", name):
        return "BOOL"
    if name == "joint_mode":
        return "VECTOR6INT32"
    for names, kind in (
        (_VECTOR3D_OUTPUTS, "VECTOR3D"),
        (_DOUBLE_OUTPUTS, "DOUBLE"),
        (_INT32_OUTPUTS, "INT32"),
        (_UINT32_OUTPUTS, "UINT32"),
        (_UINT64_OUTPUTS, "UINT64"),
    ):
        if name in names:
            return kind
    return "VECTOR6D"  # target_q, actual_TCP_pose, joint_temperatures, payload_inertia, ...


def input_type(name: str) -> str:
    """RTDE type of an input field."""
    if re.fullmatch(r"input_int_register_\d+", name):
        return "INT32"
    if re.fullmatch(r"input_double_register_\d+", name) or name in (
        "standard_analog_output_0",
        "standard_analog_output_1",
        "speed_slider_fraction",
    ):
        return "DOUBLE"
    if re.fullmatch(r"input_bit_register_\d+", name):
        return "BOOL"
    if name in _UINT8_INPUTS:
        return "UINT8"
    if name in ("speed_slider_mask", "input_bit_registers0_to_31", "input_bit_registers32_to_63"):
        return "UINT32"
    if name == "external_force_torque":
        return "VECTOR6D"
    return "DOUBLE"


def zero_value(kind: str) -> Any:
    """The all-zero value of an RTDE type (a list for vector types)."""
    fmt = TYPE_FORMATS[kind]
    return [0] * int(fmt[0]) if fmt[0].isdigit() else 0


def pack_message(msg_type: int, payload: bytes = b"") -> bytes:
    return struct.pack(">HB", len(payload) + 3, msg_type) + payload


def split_messages(buf: bytearray) -> Iterator[tuple[int, bytes]]:
    """Pop every complete message (type, payload) off the front of `buf`, in order.

    Raises ValueError on a header whose size is below 3 (garbage on the wire)."""
    while len(buf) >= 3:
        size, mtype = struct.unpack_from(">HB", buf)
        if size < 3:
            raise ValueError(f"RTDE message of size {size} < 3")
        if len(buf) < size:
            return
        payload = bytes(buf[3:size])
        del buf[:size]
        yield mtype, payload


@dataclass
class OutputRecipe:
    """The fields a client asked to receive, their packing, and the rate."""

    names: list[str]
    fmt: struct.Struct
    frequency: float

    @classmethod
    def from_setup(cls, payload: bytes, max_frequency: float) -> OutputRecipe:
        """From a SETUP_OUTPUTS payload: `>d` frequency, then comma-separated names."""
        (freq,) = struct.unpack_from(">d", payload)
        names = [n for n in payload[8:].decode("utf-8", "replace").split(",") if n]
        fmt = struct.Struct(">B" + "".join(TYPE_FORMATS[output_type(n)] for n in names))
        rate = min(freq, max_frequency) if freq > 0 else max_frequency
        return cls(names, fmt, rate)

    @property
    def types(self) -> list[str]:
        return [output_type(n) for n in self.names]

    def pack(self, values: list[Any]) -> bytes:
        """A DATA_PACKAGE of recipe 1 with one value per name (vectors as sequences)."""
        flat: list[Any] = [1]
        for v in values:
            if isinstance(v, list | tuple):
                flat.extend(v)
            else:
                flat.append(v)
        return pack_message(DATA_PACKAGE, self.fmt.pack(*flat))


@dataclass
class RTDESession:
    """One client connection: its output recipe, its input recipes, whether it streams."""

    outputs: OutputRecipe | None = None
    inputs: dict[int, tuple[list[str], list[str]]] = field(default_factory=dict)
    started: bool = False

    def add_inputs(self, payload: bytes) -> tuple[int, list[str]]:
        """Register a SETUP_INPUTS recipe; returns its id and its field types."""
        names = [n for n in payload.decode("utf-8", "replace").split(",") if n]
        types = [input_type(n) for n in names]
        recipe_id = len(self.inputs) + 1
        self.inputs[recipe_id] = (names, types)
        return recipe_id, types

    def decode_inputs(self, payload: bytes) -> list[tuple[str, Any]]:
        """(name, value) of a DATA_PACKAGE for one of this session's input recipes."""
        recipe = self.inputs.get(payload[0]) if payload else None
        if recipe is None:
            return []
        names, types = recipe
        offset = 1
        out: list[tuple[str, Any]] = []
        for name, kind in zip(names, types, strict=True):
            fmt = ">" + TYPE_FORMATS[kind]
            size = struct.calcsize(fmt)
            if offset + size > len(payload):
                break  # ur_rtde sends fewer fields than some recipes declare
            value = struct.unpack_from(fmt, payload, offset)
            offset += size
            out.append((name, value[0] if len(value) == 1 else value))
        return out
