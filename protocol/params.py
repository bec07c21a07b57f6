"""The MAVLink parameter protocol: value encoding and a server for one component.

PARAM_VALUE / PARAM_SET carry every value in a float field. Integers travel either bytewise (the
int's four bytes reinterpreted as a float: PX4, capability MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE)
or C-cast (the int converted to float: ArduPilot, MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST).
Both sides must agree; the server states its encoding in AUTOPILOT_VERSION capabilities.
"""
from __future__ import annotations

import math
import struct
from dataclasses import dataclass
from typing import Callable

from .codec import mavlink

REAL32 = mavlink.MAV_PARAM_TYPE_REAL32
INT32 = mavlink.MAV_PARAM_TYPE_INT32
BYTEWISE = "bytewise"
C_CAST = "c_cast"


def encode_value(value: float, param_type: int, encoding: str) -> float:
    if param_type == REAL32 or encoding == C_CAST:
        return float(value)
    return struct.unpack("<f", struct.pack("<i", int(value)))[0]


def decode_value(wire: float, param_type: int, encoding: str) -> float:
    if param_type == REAL32:
        return float(wire)
    if encoding == C_CAST:
        return float(int(wire)) if math.isfinite(wire) else wire
    return float(struct.unpack("<i", struct.pack("<f", wire))[0])


def param_id_text(raw: str | bytes) -> str:
    if isinstance(raw, bytes):
        raw = raw.decode("ascii", "replace")
    return raw.split("\x00", 1)[0]


@dataclass(frozen=True)
class ParamSpec:
    name: str  # at most 16 characters, as the protocol allows
    param_type: int  # REAL32 or INT32
    default: float
    min_value: float = -math.inf
    max_value: float = math.inf
    doc: str = ""

    def __post_init__(self) -> None:
        if len(self.name) > 16:
            raise ValueError(f"parameter name {self.name!r} is longer than 16 characters")


class ParamServer:
    """Answers PARAM_REQUEST_LIST / PARAM_REQUEST_READ / PARAM_SET for one component.

    `send(msg, target_system)` is the endpoint's send; `on_change(name, value)` lets the owner
    apply a new value (controller gains, failsafe timeouts). Refused sets are answered with the
    unchanged value and a reason in `refusals` (the owner may send it as STATUSTEXT)."""

    def __init__(self, specs: list[ParamSpec], encoding: str, send: Callable,
                 on_change: Callable[[str, float], None] | None = None) -> None:
        self.specs = {s.name: s for s in specs}
        self.order = [s.name for s in specs]
        self.values = {s.name: float(s.default) for s in specs}
        self.encoding = encoding
        self.send = send
        self.on_change = on_change
        self.refusals: list[str] = []

    # `values` is updated in place (never rebound), so an owner may keep it and read it per tick.
    def __getitem__(self, name: str) -> float:
        return self.values[name]

    def set_local(self, name: str, value: float) -> None:
        self.values[name] = float(value)
        if self.on_change is not None:
            self.on_change(name, float(value))

    def _value_msg(self, name: str) -> mavlink.MAVLink_message:
        spec = self.specs[name]
        wire = encode_value(self.values[name], spec.param_type, self.encoding)
        return mavlink.MAVLink_param_value_message(name.encode("ascii"), wire, spec.param_type, len(self.order),
                                                   self.order.index(name))

    def handle(self, msg: mavlink.MAVLink_message) -> bool:
        """Serve `msg` if it is a parameter request; False if it is something else."""
        kind = msg.get_type()
        src = msg.get_srcSystem()
        if kind == "PARAM_REQUEST_LIST":
            for name in self.order:
                self.send(self._value_msg(name), src)
            return True
        if kind == "PARAM_REQUEST_READ":
            name = param_id_text(msg.param_id)
            if msg.param_index >= 0:
                name = self.order[msg.param_index] if msg.param_index < len(self.order) else ""
            if name in self.specs:
                self.send(self._value_msg(name), src)
            return True
        if kind == "PARAM_SET":
            name = param_id_text(msg.param_id)
            spec = self.specs.get(name)
            if spec is None:
                self.refusals.append(f"param {name!r} does not exist")
                return True
            problem = self._check(spec, msg.param_value, msg.param_type)
            if problem:
                self.refusals.append(f"param {name}: {problem}")
            else:
                self.set_local(name, decode_value(msg.param_value, spec.param_type, self.encoding))
            self.send(self._value_msg(name), src)
            return True
        return False

    def _check(self, spec: ParamSpec, wire: float, param_type: int) -> str | None:
        if param_type != spec.param_type:
            return f"type {param_type} given, parameter is type {spec.param_type}"
        value = decode_value(wire, spec.param_type, self.encoding)
        if not math.isfinite(value):
            return "value is not finite"
        if not spec.min_value <= value <= spec.max_value:
            return f"{value:g} is outside [{spec.min_value:g}, {spec.max_value:g}]"
        return None
