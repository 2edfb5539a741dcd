"""Pre-built struct framing of the four HIL messages: the lockstep's hot path.

The world and every autopilot frame and parse HIL_SENSOR, HIL_GPS, HIL_STATE_QUATERNION and
HIL_ACTUATOR_CONTROLS at every exchange. pymavlink's generic path builds a message object, packs
it field by field and, on receipt, builds another object through its generic decoder: most of
the world's and a good part of each autopilot's CPU per simulated second went there. Here each
message is one :class:`struct.Struct` built once from pymavlink's own message definition (field
order, array lengths, CRC_EXTRA), so the bytes are exactly pymavlink's (the tests compare them):
MAVLink 2 framing with the payload's trailing zero bytes trimmed, X.25 CRC with CRC_EXTRA
(``fastcrc``, the C checksum pymavlink itself uses). Unsigned MAVLink 2 frames only; the codec
falls back to pymavlink for anything else (signed links, MAVLink 1, unknown lengths).

:func:`unpack` with :class:`DialectSpecs` parses any message of a dialect the same way: the
recorder's :class:`~autopilot.mavlink.telemetry.FrameDecoder` reads every frame of a run so.

References: MAVLink 2 serialization (https://mavlink.io/en/guide/serialization.html: field
reordering by size, payload truncation of trailing zeros, CRC_EXTRA) and packet format
(https://mavlink.io/en/guide/mavlink_2.html).
"""

from __future__ import annotations

import struct
from typing import Any, Protocol

from fastcrc import crc16
from pymavlink.dialects.v20 import common as mavlink2

_mcrf4xx = crc16.mcrf4xx
_HEADER = struct.Struct("<BBBBBBBHB")  # magic, len, incompat, compat, seq, sys, comp, msgid 24 bit


def frame_crc(body: bytes | memoryview, crc_extra: bytes) -> int:
    """MAVLink's X.25 CRC of a frame's bytes after the start byte, then its message's
    CRC_EXTRA (one byte), as the frame's last two bytes carry it (little-endian)."""
    return int(_mcrf4xx(crc_extra, _mcrf4xx(body)))


class _Spec:
    """One message: its payload struct, CRC_EXTRA and how the flat unpacked tuple maps to
    pymavlink's field names (arrays as lists, as pymavlink gives them)."""

    __slots__ = ("crc_extra", "fields", "msgid", "name", "plan", "size", "st", "zeros")

    def __init__(self, cls: Any) -> None:
        self.msgid: int = cls.id
        self.name: str = cls.msgname
        self.crc_extra = bytes([cls.crc_extra])
        self.st = struct.Struct(cls.unpacker.format)
        self.size = self.st.size
        self.zeros = bytes(self.size)
        lengths = dict(zip(cls.ordered_fieldnames, cls.array_lengths, strict=True))
        # (name, start, array length or 0) in payload (ordered) order.
        fields = []
        k = 0
        for name in cls.ordered_fieldnames:
            n = lengths[name]
            fields.append((name, k, n))
            k += n or 1
        self.fields = tuple(fields)
        # Payload order as (index of the *_encode argument, array length or 0).
        self.plan = tuple((cls.fieldnames.index(name), n) for name, _, n in fields)


SPECS: dict[int, _Spec] = {
    s.msgid: s for s in (_Spec(c) for c in (
        mavlink2.MAVLink_hil_sensor_message, mavlink2.MAVLink_hil_gps_message,
        mavlink2.MAVLink_hil_state_quaternion_message,
        mavlink2.MAVLink_hil_actuator_controls_message))
}
HIL_SENSOR = SPECS[mavlink2.MAVLINK_MSG_ID_HIL_SENSOR]
HIL_GPS = SPECS[mavlink2.MAVLINK_MSG_ID_HIL_GPS]
HIL_STATE_QUATERNION = SPECS[mavlink2.MAVLINK_MSG_ID_HIL_STATE_QUATERNION]
HIL_ACTUATOR_CONTROLS = SPECS[mavlink2.MAVLINK_MSG_ID_HIL_ACTUATOR_CONTROLS]


def frame(spec: _Spec, seq: int, sysid: int, compid: int, args: tuple) -> bytes:
    """One unsigned MAVLink 2 frame of ``spec`` from the arguments of pymavlink's
    ``*_encode`` (call order, arrays as sequences), byte for byte as pymavlink packs it."""
    vals: list = []
    for i, n in spec.plan:
        if n:
            vals.extend(args[i])
        else:
            vals.append(args[i])
    payload = spec.st.pack(*vals).rstrip(b"\x00") or b"\x00"
    head = _HEADER.pack(0xFD, len(payload), 0, 0, seq, sysid, compid, spec.msgid & 0xFFFF,
                        spec.msgid >> 16)
    body = head + payload
    crc = frame_crc(memoryview(body)[1:], spec.crc_extra)
    return body + crc.to_bytes(2, "little")


class HilFrame:
    """A parsed HIL frame with pymavlink's field names as attributes (what the codec reads)."""

    def __init__(self, name: str) -> None:
        self._type = name

    def get_type(self) -> str:
        return self._type


BAD = object()
"""parse(): the frame is one of ours but its CRC is wrong."""


class DialectSpecs:
    """Every message of a pymavlink dialect as a :class:`_Spec`, each built the first time its
    id is asked for (:func:`unpack` over any message, as the recorder reads them)."""

    def __init__(self, dialect: Any) -> None:
        self._classes: dict[int, Any] = dialect.mavlink_map
        self._specs: dict[int, _Spec | None] = {}

    def get(self, msgid: int) -> _Spec | None:
        try:
            return self._specs[msgid]
        except KeyError:
            cls = self._classes.get(msgid)
            spec = self._specs[msgid] = _Spec(cls) if cls is not None else None
            return spec


class _Specs(Protocol):
    def get(self, msgid: int, /) -> _Spec | None: ...


def unpack(buf: bytearray, specs: _Specs = SPECS) -> tuple[_Spec, tuple[Any, ...]] | object | None:
    """The message and its unpacked payload (payload order) of the whole frame at the start of
    ``buf``, if it is an unsigned MAVLink 2 frame of a message in ``specs`` no longer than its
    message; None when pymavlink should handle it, :data:`BAD` when its CRC fails."""
    if buf[0] != 0xFD or buf[2] != 0:
        return None
    spec = specs.get(buf[7] | buf[8] << 8 | buf[9] << 16)
    plen = buf[1]
    if spec is None or plen > spec.size:
        return None
    mv = memoryview(buf)
    try:
        crc = frame_crc(mv[1:10 + plen], spec.crc_extra)
        if crc != buf[10 + plen] | buf[11 + plen] << 8:
            return BAD
        values = spec.st.unpack(bytes(mv[10:10 + plen]) + spec.zeros[plen:])
    finally:
        mv.release()
    return spec, values


def parse(buf: bytearray) -> HilFrame | object | None:
    """Parse the whole frame at the start of ``buf`` if it is an unsigned MAVLink 2 HIL frame
    no longer than its message; None when pymavlink should handle it, :data:`BAD` when its
    CRC fails."""
    got = unpack(buf)
    if not isinstance(got, tuple):
        return got
    spec, values = got
    f = HilFrame(spec.name)
    d = f.__dict__
    for name, k, n in spec.fields:
        d[name] = list(values[k:k + n]) if n else values[k]
    return f
