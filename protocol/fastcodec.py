"""MAVLink 2 packing and unpacking for the hot messages, byte-identical to pymavlink, ~3x cheaper.

pymavlink stays the codec: its generated classes give each message's wire layout (struct format,
field order, crc_extra) and its message objects are what the rest of the project handles. What
this module replaces is pymavlink's generic per-call work (a header object per pack, a
bytearray copy, a second header object and zero-padding bookkeeping per decode), which dominated
the profile of large fleets and fast batch runs. Only messages whose fields are all scalars take
this path (no arrays, no strings: the telemetry, setpoint, command and heartbeat traffic); every
other message goes through pymavlink unchanged. `tests/protocol/test_fastcodec.py` checks both directions
against pymavlink byte for byte and field for field.

Packing here never signs: a signer works on the packed bytes (protocol/signing.py).

The choice is per endpoint (`EndpointConfig.codec`): "fast" uses this module, "pymavlink" sends every
message through pymavlink, the baseline `tools/bench/batch.py` measures this module against and a
way to rule it out. Both put the same bytes on the wire.
"""
from __future__ import annotations

from operator import attrgetter
from types import MappingProxyType
from typing import Callable, Mapping

from fastcrc.crc16 import mcrf4xx
from pymavlink.dialects.v20 import ardupilotmega as mavlink

_HEADER = mavlink.MAVLink_header


class _Layout:
    """What packing and decoding one message type needs, computed once."""

    __slots__ = ("cls", "msg_id", "crc_extra_byte", "id_bytes", "struct", "get_wire_values", "wire_to_fields",
                 "fieldnames", "template", "full_len", "padding")

    def __init__(self, cls) -> None:
        self.cls = cls
        self.msg_id = cls.id
        self.crc_extra_byte = bytes((cls.crc_extra,))
        self.id_bytes = cls.id.to_bytes(3, "little")
        self.struct = cls.unpacker
        names = list(cls.ordered_fieldnames)
        getter = attrgetter(*names)
        self.get_wire_values: Callable = getter if len(names) > 1 else (lambda m, g=getter: (g(m),))
        self.fieldnames = list(cls.fieldnames)
        # pymavlink's decode: field k (declaration order) is wire value orders[k]
        order = tuple(cls.orders)
        self.wire_to_fields = None if order == tuple(range(len(order))) else order
        self.full_len = cls.unpacker.size
        self.padding = bytes(self.full_len)
        # The non-field attributes a genuine instance carries (its type name, field list, instance
        # bookkeeping), copied into each decoded object instead of running __init__.
        sample = cls(*([0] * len(self.fieldnames)))
        self.template = {k: v for k, v in vars(sample).items()
                         if k not in self.fieldnames and k not in ("_header", "_msgbuf", "_payload", "_crc")}


def _scalar_only(cls) -> bool:
    return (all(n == 1 for n in cls.lengths) and "s" not in cls.unpacker.format and "c" not in cls.unpacker.format
            and all(not isinstance(v, (list, dict, bytearray)) or k == "_fieldnames"
                    for k, v in vars(cls(*([0] * len(cls.fieldnames)))).items()
                    if k not in ("_header", "_msgbuf", "_payload", "_crc")))


LAYOUTS: dict[int, _Layout] = {cls.id: _Layout(cls) for cls in mavlink.mavlink_map.values() if _scalar_only(cls)}
"""Message ids this module handles, by id."""

CODECS = ("fast", "pymavlink")
_NO_LAYOUTS: Mapping[int, _Layout] = MappingProxyType({})


def layouts_for(codec: str) -> Mapping[int, _Layout]:
    """The layouts an endpoint with this codec choice packs and decodes here (none: pymavlink does all).
    One object per choice, so that endpoints sharing a link can be checked to agree."""
    if codec not in CODECS:
        raise ValueError(f"codec must be one of {', '.join(CODECS)}, got {codec!r}")
    return LAYOUTS if codec == "fast" else _NO_LAYOUTS


def pack(msg: mavlink.MAVLink_message, mav: mavlink.MAVLink, layouts: Mapping[int, _Layout] = LAYOUTS) -> bytes:
    """The unsigned MAVLink 2 frame of `msg` with `mav`'s ids and current sequence number: the
    bytes `msg.pack(mav)` produces (pymavlink itself packs the types not in `layouts`)."""
    layout = layouts.get(msg._header.msgId)
    if layout is None:
        return msg.pack(mav)
    payload = layout.struct.pack(*layout.get_wire_values(msg))
    payload = payload.rstrip(b"\0") or payload[:1]  # MAVLink 2 drops trailing zeros, keeps one byte
    frame = bytes((0xFD, len(payload), 0, 0, mav.seq, mav.srcSystem, mav.srcComponent)) + layout.id_bytes + payload
    crc = mcrf4xx(frame[1:] + layout.crc_extra_byte, 0xFFFF)
    return frame + crc.to_bytes(2, "little")


def decode(frame: bytes, layout: _Layout) -> mavlink.MAVLink_message | None:
    """A whole MAVLink 2 frame (header .. CRC, optional signature) of `layout`'s type, as the
    message object pymavlink's `decode` returns; None if the CRC does not match. The signature,
    if any, is not checked here (as pymavlink without a key): that is the signing layer's job."""
    signed = frame[2] & 1
    end = len(frame) - (mavlink.MAVLINK_SIGNATURE_BLOCK_LEN if signed else 0)
    crc = frame[end - 2] | (frame[end - 1] << 8)
    if mcrf4xx(frame[1:end - 2] + layout.crc_extra_byte, 0xFFFF) != crc:
        return None
    payload = frame[10:end - 2]
    if len(payload) < layout.full_len:
        payload += layout.padding[len(payload):]
    elif len(payload) > layout.full_len:
        payload = payload[:layout.full_len]  # pymavlink ignores bytes beyond the known fields
    values = layout.struct.unpack(payload)
    cls = layout.cls
    m = cls.__new__(cls)
    d = m.__dict__
    d.update(layout.template)
    order = layout.wire_to_fields
    if order is None:
        d.update(zip(layout.fieldnames, values))
    else:
        for name, k in zip(layout.fieldnames, order):
            d[name] = values[k]
    m._msgbuf = frame
    m._payload = frame[6:end - 2]  # as pymavlink sets it
    m._crc = crc
    m._header = _HEADER(layout.msg_id, frame[2], frame[3], frame[1], frame[4], frame[5], frame[6])
    return m
