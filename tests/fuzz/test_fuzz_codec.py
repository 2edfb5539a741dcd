"""Fuzz the MAVLink framer and the HIL decode (autopilot/mavlink/codec.py).

Properties: nothing raises whatever the bytes and however they are split; every verified frame
buried in garbage is found, in order; what is decoded is finite and in range (non-finite HIL
values are counted in ``bad_values``, not passed on); a cut-off frame is counted bad.
"""

from __future__ import annotations

import math

from hypothesis import example, given
from hypothesis import strategies as st

from autopilot.mavlink.codec import MavlinkCodec
from autopilot.msg import ActuatorControls, GpsFix, ImuSample, TruthState
from tests.fuzz import frames as F

HIL_NAMES = ["HIL_SENSOR", "HIL_GPS", "HIL_STATE_QUATERNION", "HIL_ACTUATOR_CONTROLS"]
hil_msgs = st.one_of(*[F.message(n) for n in HIL_NAMES])
# Any message of the dialect the HIL codec reads (common), HIL ones more often.
any_msgs = st.one_of(hil_msgs, F.message("HEARTBEAT"), F.message("STATUSTEXT"),
                     F.message("COMMAND_LONG"), F.message("PARAM_VALUE"))


def _raw(msgs: list) -> list[bytes]:
    return [bytes(m.get_msgbuf()) for m in msgs]


@given(st.binary(max_size=2000), st.lists(st.integers(0, 2000), max_size=8))
@example(b"\xfd\xff" + b"\x00" * 40, [])  # a start byte announcing a 255-byte frame, never sent
@example(b"\xfe", [])
@example(b"\x00\x00", [1])  # found by fuzzing: one-byte reads of noise went uncounted
@F.FUZZ
def test_random_bytes_never_raise_and_are_counted(data: bytes, cuts: list[int]):
    codec = MavlinkCodec(1, 1)
    out = []
    for part in F.chunks(data, cuts):
        out += codec.decode(part)
    out += codec.drop_partial()
    out += codec.flush_frames()
    assert all(isinstance(m, ImuSample | GpsFix | TruthState | ActuatorControls) for m in out)
    s = codec.stats
    assert s.frames_ok == len(out)
    if len(data) > 1 and not out:
        assert s.bad_frames > 0 or s.ignored > 0 or s.bad_values > 0


@given(F.buried(F.frames_of(any_msgs)))
@F.FUZZ
def test_valid_frames_buried_in_garbage_are_found_in_order_datagram(case):
    data, want = case
    codec = MavlinkCodec(1, 1)
    got = codec.frames(data) + codec.flush_frames()
    assert F.is_subsequence(want, _raw(got))


@given(F.buried(F.frames_of(any_msgs)), st.lists(st.integers(0, 4000), max_size=10))
@F.FUZZ
def test_a_stream_split_anywhere_gives_the_same_frames(case, cuts: list[int]):
    """The TCP HIL link: bytes arrive in arbitrary pieces; the frames must not depend on it."""
    data, want = case
    whole = MavlinkCodec(1, 1)
    ref = _raw(whole.frames(data) + whole.flush_frames())
    split = MavlinkCodec(1, 1)
    got: list = []
    for part in F.chunks(data, cuts):
        got += split.frames(part)
    got += split.flush_frames()
    assert _raw(got) == ref
    assert F.is_subsequence(want, ref)


@given(st.lists(st.tuples(hil_msgs, F.senders), min_size=1, max_size=6), F.garbage)
@F.FUZZ
def test_hil_values_are_finite_in_range_or_counted(msgs, junk: bytes):
    frames = [F.pack(m, s) for m, s in msgs]
    codec = MavlinkCodec(1, 1)
    out = codec.decode(junk + b"".join(frames))
    for _ in range(len(junk) + 1):  # a stray start byte in the junk: give it up, as hil.py does
        out += codec.drop_partial()
    refused = 0  # non-finite values, or a fix off the globe
    for m, _ in msgs:
        kind = m.get_type()
        if kind == "HIL_ACTUATOR_CONTROLS" and not all(math.isfinite(v) for v in m.controls[:4]):
            refused += 1
        elif kind == "HIL_SENSOR" and not all(math.isfinite(v) for v in (
                m.xacc, m.yacc, m.zacc, m.xgyro, m.ygyro, m.zgyro, m.xmag, m.ymag, m.zmag,
                m.abs_pressure, m.diff_pressure, m.pressure_alt, m.temperature)):
            refused += 1
        elif kind == "HIL_GPS" and not (abs(m.lat) <= 900_000_000 and abs(m.lon) <= 1_800_000_000):
            refused += 1
    assert codec.stats.bad_values == refused
    assert codec.stats.frames_ok == len(out) >= len(msgs) - refused
    for d in out:
        if isinstance(d, ActuatorControls):
            assert -1.0 <= d.aileron <= 1.0 and -1.0 <= d.elevator <= 1.0
            assert -1.0 <= d.rudder <= 1.0 and 0.0 <= d.throttle <= 1.0
        elif isinstance(d, ImuSample):
            assert all(math.isfinite(v) for v in (*d.accel_body_m_s2, *d.gyro_body_rad_s,
                                                  *d.mag_body_gauss, d.abs_pressure_hpa))
        elif isinstance(d, GpsFix):
            assert all(math.isfinite(v) for v in (d.lat_deg, d.lon_deg, d.alt_m, *d.vel_ned_m_s))
            assert abs(d.lat_deg) <= 90 and abs(d.lon_deg) <= 180


@given(F.frames_of(any_msgs, max_size=4).filter(bool), st.data())
@F.FUZZ
def test_a_cut_off_frame_is_counted_and_holds_nothing_back(frames: list[bytes], data):
    victim = data.draw(st.integers(0, len(frames) - 1))
    cut = data.draw(F.truncated(frames[victim]))
    stream = b"".join(frames[:victim]) + cut + b"".join(frames[victim:])
    codec = MavlinkCodec(1, 1)
    got = _raw(codec.frames(stream) + codec.flush_frames())
    assert F.is_subsequence(frames, got)
    assert codec.stats.bad_frames >= 1
