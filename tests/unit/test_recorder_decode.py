"""The recorder's cheap paths: fields decoded only for the messages it writes, JSON channels
encoded without the NaN walk unless needed. Same frames and bytes as the full paths."""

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


def test_dumps_is_the_nan_walking_encoding():
    def reference(o: object) -> bytes:
        return json.dumps(fx.finite_or_none(o), separators=(",", ":"), allow_nan=False).encode()

    cases = [
        fx.frame_transform(123, "world", "uav0", (1.0, 2.0, 3.0), (1.0, 0.0, 0.0, 0.0)),
        {"a": [1.0, math.nan, (2, math.inf)], "b": "x", "c": {"d": -math.inf}},
        {"text": "NaN in a string is not a number", "v": 1.5},
    ]
    for c in cases:
        assert fx.dumps(c) == reference(c)
