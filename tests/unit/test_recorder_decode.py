"""The recorder's cheap paths: fields decoded only for the messages it writes, JSON channels
encoded by orjson (non-finite numbers as null). Same frames as the full paths."""

from __future__ import annotations

import json
import math

from autopilot.mavlink.telemetry import FrameDecoder, FrameEncoder
from gcs import foxglove as fx
from gcs.recorder import DECODED


def _frames() -> list[bytes]:
    enc = FrameEncoder(3, 1)
    return [
        enc.build("ATTITUDE", time_boot_ms=1500, roll=0.1, pitch=0.2, yaw=0.3, rollspeed=0.0,
                  pitchspeed=0.0, yawspeed=0.0),
        enc.build("GLOBAL_POSITION_INT", time_boot_ms=1500, lat=411000000, lon=142000000,
                  alt=300000, relative_alt=250000, vx=100, vy=0, vz=0, hdg=9000),
        enc.build("STATUSTEXT", severity=6, text="hello"),
        enc.build("HIL_STATE_QUATERNION", time_usec=1_500_000,
                  attitude_quaternion=[1.0, 0.0, 0.0, 0.0], rollspeed=0.0, pitchspeed=0.0,
                  yawspeed=0.0, lat=1, lon=2, alt=3, vx=0, vy=0, vz=0, ind_airspeed=0,
                  true_airspeed=0, xacc=0, yacc=0, zacc=0),
    ]


def test_only_the_written_messages_get_fields_the_rest_is_intact():
    full, lean = FrameDecoder(), FrameDecoder(fields_of=DECODED)
    for data in _frames():
        (a,), (b,) = full.datagram(data), lean.datagram(data)
        assert (a.raw, a.sysid, a.compid, a.msgid, a.seq, a.name, a.time_us) == (
            b.raw, b.sysid, b.compid, b.msgid, b.seq, b.name, b.time_us)
        assert a.time_us in (1_500_000, None)
        if a.name in DECODED:
            assert b.fields == a.fields and a.fields
        else:
            assert b.fields == {} and a.fields["roll"] > 0.0  # ATTITUDE: not written decoded


def _finite_or_none(obj: object) -> object:
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _finite_or_none(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_finite_or_none(v) for v in obj]
    return obj


def test_dumps_writes_compact_json_with_null_for_non_finite_numbers():
    cases = [
        fx.frame_transform(123, "world", "uav0", (1.0, 2.0, 3.0), (1.0, 0.0, 0.0, 0.0)),
        {"a": [1.0, math.nan, (2, math.inf)], "b": "x", "c": {"d": -math.inf}},
        {"text": "NaN in a string is not a number", "v": 1.5, "small": 2.5e-7},
    ]
    for c in cases:
        out = fx.dumps(c)
        assert json.loads(out) == _finite_or_none(c)
        assert b" " not in out.replace(b"NaN in a string is not a number", b"")
        assert b"NaN" not in out.replace(b"NaN in a string", b"") and b"Infinity" not in out


_RANGES = {"uint8_t": (0, 255), "int8_t": (-128, 127), "uint16_t": (0, 65535),
           "int16_t": (-32768, 32767), "uint32_t": (0, 2**32 - 1), "int32_t": (-2**31, 2**31 - 1),
           "uint64_t": (0, 2**64 - 1), "int64_t": (-2**63, 2**63 - 1)}


def _every_message(seed: int) -> list[bytes]:
    """One frame of every message of the recorder's dialect, its fields drawn at random (floats
    on a grid that float32 holds exactly, so both decoders must give the same numbers)."""
    import random

    from pymavlink.dialects.v20 import development as dialect

    rng = random.Random(seed)
    enc = FrameEncoder(7, 1)
    out = []
    for cls in sorted(dialect.mavlink_map.values(), key=lambda c: c.id):
        args: dict[str, object] = {}
        lengths = dict(zip(cls.ordered_fieldnames, cls.array_lengths, strict=True))  # wire order
        for name, typ in zip(cls.fieldnames, cls.fieldtypes, strict=True):
            n = lengths[name]
            def draw(typ: str = typ) -> object:
                if typ in ("float", "double"):
                    return rng.randint(-4000, 4000) * 0.25
                lo, hi = _RANGES[typ]
                # Zeros often: MAVLink 2 trims a payload's trailing zero bytes.
                return 0 if rng.random() < 0.3 else rng.randint(lo, hi)

            if typ == "char":
                args[name] = "".join(rng.choice("abc xyz") for _ in range(rng.randint(0, n or 1)))
            elif n:
                args[name] = [draw() for _ in range(n)]
            else:
                args[name] = draw()
        out.append(enc.build(cls.msgname, **args))
    return out


def test_the_struct_path_reads_every_message_as_pymavlink_does():
    frames = _every_message(1)
    assert len(frames) > 200
    fast, ref = FrameDecoder(), FrameDecoder(structs=False)
    used = 0
    for data in frames:
        got = fast.datagram(data)
        assert got == ref.datagram(data), got
        used += fast._by_structs(data) is not None  # white-box: the struct path itself ran
    # Every message without a string field went the struct way (strings go to pymavlink).
    from pymavlink.dialects.v20 import development as dialect
    assert used == sum("char" not in c.fieldtypes for c in dialect.mavlink_map.values())
    # Several frames to a datagram, as an autopilot sends its telemetry.
    lean, lean_ref = FrameDecoder(fields_of=DECODED), FrameDecoder(DECODED, structs=False)
    for k in range(0, len(frames), 5):
        data = b"".join(frames[k:k + 5])
        assert lean.datagram(data) == lean_ref.datagram(data)


def test_a_datagram_with_a_bad_frame_is_read_and_counted_as_before():
    frames = _every_message(2)[:6]
    bad = bytearray(frames[2])
    bad[-1] ^= 0xFF  # its CRC
    data = frames[0] + frames[1] + bytes(bad) + frames[3]
    fast, ref = FrameDecoder(), FrameDecoder(structs=False)
    got = fast.datagram(data)
    assert got == ref.datagram(data)
    assert [f.raw for f in got] == [frames[0], frames[1], frames[3]]
    assert fast.bad_frames == ref.bad_frames > 0
    # And noise, a truncated frame, an empty datagram.
    for data in (b"\x00\x01\x02", frames[0][:-3], b"", frames[0] + b"\xfd\x09"):
        assert fast.datagram(data) == ref.datagram(data)
    assert fast.bad_frames == ref.bad_frames
