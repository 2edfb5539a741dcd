"""Fuzz the receiving side of the ground tools and of the companion, over real UDP.

- ``FrameDecoder`` (recorder, report): every verified frame in a garbage datagram comes out, in
  order, as plain data (JSON-serialisable fields), and the garbage is counted;
- ``GcsLink`` (``aeroswarm gcs``, conformance tests): its receiving thread survives any telemetry,
  STATUSTEXT chunking and sequence numbers, and goes on hearing the aircraft after it;
- ``SwarmMonitor`` (``aeroswarm run``'s progress) and ``CompanionLink`` (the companion's link to
  its autopilot): ``poll`` never raises, and every LOCAL_POSITION_NED buried in garbage reaches
  the companion (which itself skips non-finite states, counted in ``skipped_states``).
"""

from __future__ import annotations

import json
import socket
import time
from collections.abc import Callable

from hypothesis import given
from hypothesis import strategies as st

from autopilot.mavlink.companion_link import CompanionLink
from autopilot.mavlink.gcs_link import GcsLink
from autopilot.mavlink.monitor import SwarmMonitor
from autopilot.mavlink.telemetry import FrameDecoder
from tests.fuzz import frames as F

TELEMETRY = ["HEARTBEAT", "GLOBAL_POSITION_INT", "LOCAL_POSITION_NED", "VFR_HUD", "SYS_STATUS",
             "MISSION_CURRENT", "PARAM_VALUE", "STATUSTEXT", "COMMAND_ACK", "ATTITUDE",
             "BATTERY_STATUS", "MISSION_ITEM_INT", "MISSION_COUNT", "MISSION_REQUEST_INT",
             "MISSION_ACK", "AUTOPILOT_VERSION", "HOME_POSITION", "EXTENDED_SYS_STATE"]
ids = {"target_system": st.sampled_from([0, 255, 1]),
       "target_component": st.sampled_from([0, 190, 1]),
       "command": st.one_of(st.sampled_from([511, 400, 176, 512]), st.integers(0, 65535))}
# STATUSTEXT: a few chunk ids, so that chunks of one text meet.
chunk_ids = {**ids, "id": st.one_of(st.integers(0, 3), st.integers(0, 65535))}
telemetry = st.one_of(*[F.message(n, chunk_ids if n == "STATUSTEXT" else ids)
                        for n in TELEMETRY])
# Frames mostly from autopilots (compid 1) of a few aircraft, so the tools' state is exercised.
aircraft = st.builds(F.Sender, st.sampled_from([1, 2, 3, 0, 255]),
                     st.sampled_from([1, 1, 1, 191, 0]), st.integers(0, 255), st.booleans(),
                     st.booleans())
datagram = st.tuples(F.garbage, st.lists(st.tuples(telemetry, aircraft), max_size=4), F.garbage)


def _assemble(parts) -> tuple[bytes, list[bytes]]:
    head, msgs, tail = parts
    frames = [F.pack(m, s) for m, s in msgs]
    return head + b"".join(frames) + tail, frames


def _sender() -> socket.socket:
    return socket.socket(socket.AF_INET, socket.SOCK_DGRAM)


def _until(cond: Callable[[], bool], poll: Callable[[], object] = lambda: None,
           timeout_s: float = 5.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not cond():
        assert time.monotonic() < deadline, "the datagrams never arrived"
        poll()
        time.sleep(0.0005)


SENTINEL_SYSID = 77


def _heartbeat_from(sysid: int) -> bytes:
    hb = F.message_class("HEARTBEAT")(1, 12, 0, 0, 4, 3)
    return F.pack(hb, F.Sender(sysid, 1, 0, False, False))


@given(st.lists(datagram, min_size=1, max_size=4))
@F.FUZZ
def test_frame_decoder(dgrams):
    dec = FrameDecoder()
    for parts in dgrams:
        data, want = _assemble(parts)
        got = dec.datagram(data)
        assert F.is_subsequence(want, [f.raw for f in got])
        for f in got:
            json.dumps(f.fields)  # plain data only: the recorder writes it as JSON
            assert 0 <= f.sysid <= 255 and f.name
        if parts[0] or parts[2]:
            assert dec.bad_frames >= 1 or len(got) > len(want)


def test_gcs_link_thread_survives_anything():
    link = GcsLink(("127.0.0.1", 0)).start()
    tx = _sender()

    @given(st.lists(datagram, min_size=1, max_size=4))
    @F.FUZZ
    def case(dgrams):
        before = link.frames_in
        valid = 0
        for parts in dgrams:
            data, frames = _assemble(parts)
            tx.sendto(data, link.address)
            valid += len(frames)
        tx.sendto(_heartbeat_from(SENTINEL_SYSID), link.address)
        _until(lambda: link.frames_in >= before + valid + 1)
        assert link._thread is not None and link._thread.is_alive()
        assert SENTINEL_SYSID in link.aircraft()

    try:
        case()
    finally:
        tx.close()
        link.close()


def test_swarm_monitor_poll_never_raises():
    mon = SwarmMonitor(("127.0.0.1", 0))
    addr = mon.sock.getsockname()
    tx = _sender()

    @given(st.lists(datagram, min_size=1, max_size=4))
    @F.FUZZ
    def case(dgrams):
        hb0 = mon.aircraft[SENTINEL_SYSID].heartbeats if SENTINEL_SYSID in mon.aircraft else 0
        for parts in dgrams:
            tx.sendto(_assemble(parts)[0], addr)
        tx.sendto(_heartbeat_from(SENTINEL_SYSID), addr)
        _until(lambda: SENTINEL_SYSID in mon.aircraft
               and mon.aircraft[SENTINEL_SYSID].heartbeats > hb0, mon.poll)

    try:
        case()
    finally:
        tx.close()
        mon.close()


def test_companion_link_gets_every_state_through_garbage():
    link = CompanionLink(0, ("127.0.0.1", 9))  # sends go nowhere; we only receive here
    addr = ("127.0.0.1", link.sock.getsockname()[1])
    tx = _sender()
    states = F.message("LOCAL_POSITION_NED")
    to_companion = st.tuples(F.garbage, st.lists(st.tuples(st.one_of(states, telemetry),
                                                           aircraft), max_size=4), F.garbage)

    @given(st.lists(to_companion, min_size=1, max_size=4))
    @F.FUZZ
    def case(dgrams):
        want = 0
        for parts in dgrams:
            data, _ = _assemble(parts)
            want += sum(m.get_type() == "LOCAL_POSITION_NED" for m, _ in parts[1])
            tx.sendto(data, addr)
        sentinel = F.message_class("LOCAL_POSITION_NED")(4_000_000_000, 1.0, 2.0, 3.0, 0.0,
                                                         0.0, 0.0)
        tx.sendto(F.pack(sentinel, F.Sender(1, 1, 0, False, False)), addr)
        got: list = []
        _until(lambda: any(s.time_us == 4_000_000_000_000 for s in got),
               lambda: got.extend(link.poll()))
        assert len(got) >= want + 1

    try:
        case()
    finally:
        tx.close()
        link.close()
