"""Fuzz the autopilot's MAVLink server (autopilot/mavlink/server.py) with hostile frames.

Every message the server handles (parameters, commands, missions, setpoints, manual input,
stream requests) is sent addressed to it with every field drawn from its whole range: NaN,
infinities, huge values, unknown ids, wrong frames. Properties: no exception escapes ``handle``
or the telemetry ``poll`` after it; no handler raised (``handler_errors``, which the server
counts instead of crashing, stays 0); everything the server sends is a well-formed frame; the
frames buried in garbage are all handled; a cut-off frame is counted bad.
"""

from __future__ import annotations

import math

from hypothesis import given
from hypothesis import strategies as st
from pymavlink.dialects.v20 import development as mav

from autopilot import commander as cm
from autopilot.commander import Commander
from autopilot.geo import GeoOrigin
from autopilot.mavlink import server as srv
from autopilot.mavlink.server import MavlinkServer
from autopilot.mavlink.telemetry import FrameDecoder
from autopilot.msg.estimate import VehicleEstimate
from autopilot.params import ParamStore, ParamTable
from tests.fuzz import frames as F

ORIGIN = GeoOrigin(47.397742, 8.545594, 488.0)
TABLE = ParamTable("autopilot", cm.PARAMS + srv.PARAMS)
SYSID = 1

COMMANDS = sorted(MavlinkServer._commands) + [mav.MAV_CMD_DO_SET_HOME, 0, 65535]
PARAM_IDS = [n.encode() for n in TABLE.names()] + [b"", b"\xff" * 16, b"X" * 16]
targets = {"target_system": st.sampled_from([0, SYSID, SYSID, 2, 255]),
           "target_component": st.sampled_from([0, 1, 1, 191, 255]),
           "target": st.sampled_from([0, SYSID, 255])}
overrides = {
    **targets,
    "command": st.one_of(st.sampled_from(COMMANDS), st.integers(0, 65535)),
    "param_id": st.one_of(st.sampled_from(PARAM_IDS), st.binary(max_size=16)),
    "param_index": st.one_of(st.sampled_from([-1, 0, 1, len(TABLE.names()), 32767, -32768]),
                             st.integers(-32768, 32767)),
    "mission_type": st.sampled_from([0, 1, 2, 255]),
    "count": st.one_of(st.integers(0, 5), st.integers(0, 65535)),
    "seq": st.one_of(st.integers(0, 5), st.integers(0, 65535)),
    "coordinate_frame": st.sampled_from([1, 0, 5, 6, 3, 7, 255]),
    "frame": st.sampled_from([0, 3, 5, 6, 1, 10, 255]),
    # Setpoint masks: the ones a companion uses, and any.
    "type_mask": st.one_of(st.sampled_from([3387, 0, 0xFFFF, 3576, 3527, 2503]),
                           st.integers(0, 65535)),
    "stream_id": st.integers(0, 255),
}
HANDLED = sorted(MavlinkServer._handlers)
handled_msgs = st.one_of(*[F.message(n, overrides) for n in HANDLED])


def est() -> VehicleEstimate:
    return VehicleEstimate(
        time_us=0, position_ned_m=(10.0, -5.0, -100.0), velocity_ned_m_s=(20.0, 1.0, 0.0),
        attitude_q=(1.0, 0.0, 0.0, 0.0), euler_rad=(0.0, 0.0, 0.0),
        rates_body_rad_s=(0.0, 0.0, 0.0), airspeed_m_s=22.0, wind_ne_m_s=(0.0, 0.0),
        heading_rad=0.0, course_rad=0.0, ground_speed_m_s=20.0, gps_ok=True,
        attitude_valid=True, position_valid=True, airspeed_valid=True)


def new_server() -> MavlinkServer:
    params = ParamStore(TABLE)
    return MavlinkServer(0, params, Commander(params, ORIGIN), ORIGIN)


def run(server: MavlinkServer, datagrams: list[tuple[str, bytes]], ticks: int = 3
        ) -> list[bytes]:
    """Feed datagrams as the process would, interleaved with commander steps and telemetry
    polls in simulated time; return every frame the server sent."""
    sent: list[bytes] = []
    now = 1_000_000
    for link, data in datagrams:
        sent += [b for _, b in server.handle(link, data, now)]
        for _ in range(ticks):
            now += 10_000
            state = est()
            out = server.commander.step(now, state)
            sent += [b for _, b in server.poll(now, state, out, throttle=0.5)]
    return sent


def assert_healthy(server: MavlinkServer, sent: list[bytes]) -> None:
    assert server.stats.handler_errors == 0, server.stats.last_error
    dec = FrameDecoder()
    for b in sent:
        got = dec.datagram(b)
        assert len(got) == 1, b.hex()
    assert dec.bad_frames == 0
    # Nothing we send carries a non-finite position or attitude (what a GCS would draw).
    for f in (f for b in sent for f in FrameDecoder().datagram(b)):
        if f.name in ("GLOBAL_POSITION_INT", "LOCAL_POSITION_NED", "ATTITUDE"):
            vals = [v for v in f.fields.values() if isinstance(v, float)]
            assert all(math.isfinite(v) for v in vals), (f.name, f.fields)


@given(st.lists(st.tuples(st.sampled_from(["gcs", "companion"]), handled_msgs, F.senders),
                min_size=1, max_size=8))
@F.FUZZ
def test_hostile_frames_for_every_handler(msgs):
    server = new_server()
    datagrams = [(link, F.pack(m, s)) for link, m, s in msgs]
    sent = run(server, datagrams)
    assert_healthy(server, sent)
    # Every frame was parsed and counted, including those claiming to be our own (echoes).
    assert server.stats.frames_in == len(msgs)
    assert sum(server.stats.by_type.values()) == len(msgs)


# A mission upload is a conversation: drive MISSION_COUNT then items with hostile values.
mission_items = F.message("MISSION_ITEM_INT", {**overrides, "seq": st.integers(0, 3),
                                               "mission_type": st.just(0),
                                               "command": st.sampled_from([16, 22, 21, 20, 17,
                                                                           189, 0, 65535])})


@given(st.integers(0, 4), st.lists(mission_items, max_size=5))
@F.FUZZ
def test_hostile_mission_upload(count: int, items):
    server = new_server()
    gcs = F.Sender(255, 190, 0, False, False)
    first = F.pack(mav.MAVLink_mission_count_message(SYSID, 1, count, 0), gcs)
    datagrams = [("gcs", first)] + [("gcs", F.pack(i, gcs)) for i in items]
    datagrams.append(("gcs", F.pack(mav.MAVLink_mission_request_list_message(SYSID, 1, 0),
                                    gcs)))
    sent = run(server, datagrams, ticks=1)
    assert_healthy(server, sent)


@given(F.buried(F.frames_of(handled_msgs, max_size=5)))
@F.FUZZ
def test_frames_buried_in_a_garbage_datagram_are_all_handled(case):
    data, want = case
    server = new_server()
    sent = run(server, [("gcs", data)], ticks=1)
    assert_healthy(server, sent)
    assert server.stats.frames_in >= len(want)


@given(st.binary(max_size=600))
@F.FUZZ
def test_random_datagrams(data: bytes):
    server = new_server()
    sent = run(server, [("gcs", data), ("companion", data)], ticks=1)
    assert_healthy(server, sent)
    if data and server.stats.frames_in == 0:
        assert server.codecs["gcs"].stats.bad_frames >= 1
