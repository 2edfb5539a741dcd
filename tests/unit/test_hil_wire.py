"""The pre-built HIL framing (autopilot/mavlink/hil_wire.py) against pymavlink itself: the same
bytes out, the same messages in, bad CRCs counted."""

from __future__ import annotations

import dataclasses
import math
import random

import pytest
from pymavlink.dialects.v20 import common as mavlink2

from autopilot.mavlink import hil_wire
from autopilot.mavlink.codec import MavlinkCodec
from autopilot.msg import ActuatorControls, GpsFix, ImuSample, TruthState


def _v3(rng: random.Random, s: float) -> tuple[float, float, float]:
    return (rng.uniform(-s, s), rng.uniform(-s, s), rng.uniform(-s, s))


def samples(rng: random.Random) -> list:
    """One of each HIL message with random values (some zero, to exercise payload trimming)."""
    t = rng.randrange(0, 10**10)
    q = [rng.uniform(-1, 1) for _ in range(4)]
    n = math.sqrt(sum(x * x for x in q))
    nan = math.nan
    return [
        ImuSample(t, _v3(rng, 20), _v3(rng, 3), _v3(rng, 0.6), rng.uniform(900, 1100),
                  rng.choice([0.0, rng.uniform(0, 10)]), rng.uniform(-100, 3000),
                  rng.uniform(-20, 40), rng.choice([0, rng.randrange(1 << 13)])),
        GpsFix(t, rng.uniform(-89, 89), rng.uniform(-179, 179), rng.uniform(-100, 5000),
               _v3(rng, 40), rng.uniform(0, 50), rng.uniform(0, 50), rng.choice([0, 3]),
               rng.randrange(0, 30)),
        TruthState(
            time_us=t, lat_deg=rng.uniform(-89, 89), lon_deg=rng.uniform(-179, 179),
            alt_m=rng.uniform(0, 3000), position_ned_m=(nan, nan, nan),
            velocity_ned_m_s=_v3(rng, 40), attitude_q=tuple(x / n for x in q),  # type: ignore
            euler_rad=(0.0, 0.0, 0.0), rates_body_rad_s=_v3(rng, 2),
            accel_body_m_s2=_v3(rng, 30), true_airspeed_m_s=rng.uniform(0, 60),
            indicated_airspeed_m_s=rng.uniform(0, 60), alpha_rad=nan, beta_rad=nan,
            on_ground=False, static_pressure_hpa=nan, air_temperature_degc=nan, qbar_hpa=nan,
            wind_ned_m_s=(nan, nan, nan)),
        ActuatorControls(t, rng.uniform(-1, 1), rng.uniform(-1, 1),
                         rng.choice([0.0, rng.uniform(-1, 1)]),
                         rng.choice([0.0, rng.uniform(0, 1)]), rng.random() < 0.5),
    ]


def test_frames_are_byte_for_byte_pymavlinks():
    rng = random.Random(5)
    fast = MavlinkCodec(7, 51)
    for _ in range(300):
        for msg in samples(rng):
            seq = fast.mav.seq
            data = fast.encode(msg)
            # The same message through pymavlink's generic packer, same identity and seq.
            ref = mavlink2.MAVLink(None, srcSystem=7, srcComponent=51)
            ref.seq = seq
            m = ref.decode(bytearray(data))  # pymavlink accepts it: CRC and length are right
            assert bytes(m.pack(ref)) == data
            assert fast.mav.seq == (seq + 1) % 256


def test_pymavlinks_frames_decode_to_the_same_messages():
    rng = random.Random(6)
    tx = MavlinkCodec(3, 1)
    fast, slow = MavlinkCodec(1, 1), MavlinkCodec(1, 1)
    for _ in range(300):
        data = b"".join(tx.encode(m) for m in samples(rng))
        got = fast.decode(data)
        want = [slow._convert(f.get_type(), f) for f in slow.frames(data)]  # pymavlink's objects
        assert len(got) == 4 and repr(got) == repr(want)  # repr: NaN fields compare equal
        assert all(isinstance(f, hil_wire.HilFrame) for f in MavlinkCodec(1, 1).frames(
            data, hil=True))  # decode took the struct path, not pymavlink's
    assert fast.stats.bad_frames == 0 and fast.stats.frames_ok == 1200


@pytest.mark.parametrize("where", [3, 12, -2])
def test_a_corrupt_frame_is_counted_and_the_next_one_found(where):
    tx = MavlinkCodec(3, 1)
    bad = bytearray(tx.encode(ActuatorControls(1000, 0.1, 0.2, 0.0, 0.5, True)))
    bad[where] ^= 0x55
    good = tx.encode(ActuatorControls(2000, -0.1, 0.0, 0.3, 0.6, True))
    rx = MavlinkCodec(1, 1)
    out = rx.decode(bytes(bad) + good)
    out += rx.drop_partial() if not out else []
    assert [m.time_us for m in out] == [2000]
    assert rx.stats.bad_frames >= 1


def test_truth_beyond_int16_is_saturated_not_raised():
    # A dead autopilot's airframe flown into the ground reads tens of g for a step: the world
    # crashed packing its truth (struct.error, chaos run); now saturated like the other fields.
    rng = random.Random(7)
    truth = samples(rng)[2]
    hard = dataclasses.replace(truth, accel_body_m_s2=(400.0, -400.0, 1e6),
                               velocity_ned_m_s=(400.0, -400.0, 0.0))
    codec = MavlinkCodec(1, 1)
    m = mavlink2.MAVLink(None).decode(bytearray(codec.encode(hard)))
    assert (m.xacc, m.yacc, m.zacc) == (32767, -32768, 32767)
    assert (m.vx, m.vy, m.vz) == (32767, -32768, 0)


def test_frames_only_decodes_the_wanted_ids_and_counts_the_rest() -> None:
    """``MavlinkCodec.frames(only=...)`` (the run's SwarmMonitor): unwanted frames are checked
    and counted as ignored, not decoded; one failing its CRC is still counted bad; the wanted
    ones come out in order, as without the filter."""
    mav = mavlink2.MAVLink(None, 3, 1)
    hb = mav.heartbeat_encode(1, 3, 0, 0, 0).pack(mav)
    att = mav.attitude_encode(1, 0.1, 0.2, 0.3, 0.0, 0.0, 0.0).pack(mav)
    gpi = mav.global_position_int_encode(5, 1, 2, 3, 4, 0, 0, 0, 0).pack(mav)
    bad = bytearray(mav.attitude_encode(2, 0.1, 0.2, 0.3, 0.0, 0.0, 0.0).pack(mav))
    bad[12] ^= 0xFF  # a payload byte: the CRC no longer holds
    data = hb + att + bytes(bad) + gpi + att
    want = frozenset((mavlink2.MAVLINK_MSG_ID_HEARTBEAT,
                      mavlink2.MAVLINK_MSG_ID_GLOBAL_POSITION_INT))

    c = MavlinkCodec(255, 190)
    out = c.frames(data, only=want) + c.flush_frames(want)
    assert [m.get_type() for m in out] == ["HEARTBEAT", "GLOBAL_POSITION_INT"]
    assert out[1].lat == 1 and out[1].relative_alt == 4
    assert c.stats.ignored == 2  # the two good ATTITUDE frames
    assert c.stats.bad_frames >= 1  # the damaged one, as without the filter

    plain = MavlinkCodec(255, 190)
    everything = plain.frames(data) + plain.flush_frames()
    assert [m.get_type() for m in everything] == ["HEARTBEAT", "ATTITUDE", "GLOBAL_POSITION_INT",
                                                   "ATTITUDE"]
    assert plain.stats.bad_frames == c.stats.bad_frames
