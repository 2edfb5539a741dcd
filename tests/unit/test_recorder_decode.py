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
