"""MAVLink frames as plain data for the recorder and the ground tools (no pymavlink type leaves).

:class:`FrameDecoder` splits UDP datagrams into :class:`Frame` records: the raw bytes of each
verified frame (for the tlog and the MCAP raw channel), its header, and its fields as a plain
``dict``. :class:`FrameEncoder` builds frames by message name, for tests and tools that must
speak MAVLink without importing pymavlink.
"""

from __future__ import annotations

from collections.abc import Container
from dataclasses import dataclass, field
from typing import Any

from pymavlink.dialects.v20 import development as dialect

from autopilot.mavlink import hil_wire
from autopilot.mavlink.codec import MavlinkCodec

DIALECT = "development"
"""The pymavlink dialect used to decode (a superset of ``common``, as the MAVLink server uses)."""


@dataclass(frozen=True, slots=True)
class Frame:
    """One verified MAVLink frame.

    Attributes
    ----------
    raw
        The frame's bytes exactly as received (header, payload, CRC, signature if any).
    sysid, compid, msgid, seq
        Header fields.
    name
        Message name, e.g. ``"GLOBAL_POSITION_INT"``.
    fields
        Payload fields by name, as plain Python values (numbers, strings, lists).
    time_us
        The sender's own time stamp in microseconds when the message carries one
        (``time_boot_ms`` x 1000 or ``time_usec``), else None.
    """

    raw: bytes
    sysid: int
    compid: int
    msgid: int
    seq: int
    name: str
    fields: dict[str, Any] = field(default_factory=dict)
    time_us: int | None = None


def _plain(v: Any) -> Any:
    if isinstance(v, bytes | bytearray):
        return bytes(v).decode("latin-1")
    if isinstance(v, list | tuple):
        return [_plain(x) for x in v]
    return v


class FrameDecoder:
    """Datagrams in, :class:`Frame` lists out; bad bytes are counted, never raised.

    Each datagram is parsed on its own (a MAVLink frame never spans two UDP datagrams), so a
    truncated frame at the end of one datagram is counted bad and cannot hold the next back.
    Plain datagrams (unsigned MAVLink 2, known messages, good CRCs) are read by pre-built
    structs, the rest by pymavlink: the same frames either way.
    """

    def __init__(self, fields_of: frozenset[str] | None = None, *, structs: bool = True) -> None:
        self._codec = MavlinkCodec(0, 0, dialect=dialect)
        self.fields_of = fields_of
        """Fill :attr:`Frame.fields` only for these message names (None: all). Turning every
        frame into a dict of plain values was most of a recorder's CPU; it reads a few."""
        self._structs = structs
        """Parse datagrams with the pre-built structs (:meth:`_by_structs`) where they can;
        False: pymavlink for every frame (the reference the tests compare with)."""
        self._specs = hil_wire.DialectSpecs(dialect)
        self._layouts: dict[int, _Layout] = {}

    @property
    def bad_frames(self) -> int:
        """Runs of bytes that were not a verifiable frame (bad CRC, truncated, unknown id)."""
        return self._codec.stats.bad_frames

    def datagram(self, data: bytes) -> list[Frame]:
        """All verified frames of one datagram, in order."""
        if self._structs:
            frames = self._by_structs(data)
            if frames is not None:
                return frames
        msgs = self._codec.frames(data) + self._codec.flush_frames()
        only = self.fields_of
        return [_frame(m, only is None or m.get_type() in only) for m in msgs]

    def _by_structs(self, data: bytes) -> list[Frame] | None:
        """The datagram's frames when every byte of it is an unsigned MAVLink 2 frame of a
        known message whose CRC holds, parsed by the messages' pre-built structs
        (:func:`hil_wire.unpack`: the same values as pymavlink's decode, ~5x cheaper); None
        otherwise, and pymavlink parses the whole datagram (bad bytes are counted there).

        A frame whose fields are wanted and that has a char array (STATUSTEXT) goes to
        pymavlink too, for its strings."""
        buf = bytearray(data)
        out: list[Frame] = []
        only = self.fields_of
        while buf:
            if len(buf) < 12 or buf[0] != 0xFD:
                return None
            need = 12 + buf[1]
            if len(buf) < need:
                return None
            got = hil_wire.unpack(buf, self._specs)
            if not isinstance(got, tuple):
                return None
            spec, values = got
            lay = self._layouts.get(spec.msgid)
            if lay is None:
                lay = self._layouts[spec.msgid] = _Layout(spec, dialect.mavlink_map[spec.msgid])
            fields: dict[str, Any] = {}
            if only is None or spec.name in only:
                if lay.fields is None:
                    return None
                fields = {name: list(values[k:k + n]) if n else values[k]
                          for name, k, n in lay.fields}
            out.append(Frame(
                raw=bytes(buf[:need]), sysid=buf[5], compid=buf[6], msgid=spec.msgid,
                seq=buf[4], name=spec.name, fields=fields,
                time_us=None if lay.time is None else int(values[lay.time]) * lay.scale))
            del buf[:need]
        return out


class _Layout:
    """How :meth:`FrameDecoder._by_structs` reads one message's unpacked payload: its fields
    in pymavlink's order (``to_dict``'s), None when one is a char (a string); where its time
    stamp is and its scale to microseconds (as :func:`_frame` takes it)."""

    __slots__ = ("fields", "scale", "time")

    def __init__(self, spec: hil_wire._Spec, cls: Any) -> None:
        chars = "char" in cls.fieldtypes
        declared = sorted(spec.fields, key=lambda f: cls.fieldnames.index(f[0]))
        self.fields: tuple[tuple[str, int, int], ...] | None = (
            None if chars else tuple(declared))
        at = {name: k for name, k, _ in spec.fields}
        stamp = _time_field(at)
        self.time: int | None = None if stamp is None else at[stamp[0]]
        self.scale = 1 if stamp is None else stamp[1]


def _time_field(names: Container[str]) -> tuple[str, int] | None:
    """A message's own time stamp: the field among ``names`` and its scale to microseconds."""
    if "time_boot_ms" in names:
        return "time_boot_ms", 1000
    if "time_usec" in names:
        return "time_usec", 1
    return None


def _frame(m: Any, with_fields: bool = True) -> Frame:
    fields: dict[str, Any] = {}
    if with_fields:
        d = m.to_dict()
        d.pop("mavpackettype", None)
        fields = {k: _plain(v) for k, v in d.items()}
    stamp = _time_field(m.get_fieldnames())
    t = None if stamp is None else int(getattr(m, stamp[0])) * stamp[1]
    return Frame(
        raw=bytes(m.get_msgbuf()),
        sysid=int(m.get_srcSystem()),
        compid=int(m.get_srcComponent()),
        msgid=int(m.get_msgId()),
        seq=int(m.get_seq()),
        name=str(m.get_type()),
        fields=fields,
        time_us=t,
    )


class FrameEncoder:
    """Build frames by message name: ``FrameEncoder(1, 1).build("HEARTBEAT", type=1, ...)``.

    Field names are the MAVLink XML's; ``str`` values of char arrays are encoded as bytes.
    """

    def __init__(self, sysid: int, compid: int) -> None:
        self._mav = dialect.MAVLink(None, srcSystem=sysid, srcComponent=compid)

    def build(self, name: str, /, **fields: Any) -> bytes:
        """One frame of message ``name`` (this encoder's sequence numbers)."""
        enc = getattr(self._mav, f"{name.lower()}_encode")
        args = {k: (v.encode() if isinstance(v, str) else v) for k, v in fields.items()}
        return bytes(enc(**args).pack(self._mav))
