"""Fuzz both ends of the HIL link over real sockets.

- The world (sim/hil.py): an "autopilot" sends HIL_ACTUATOR_CONTROLS with any values and any
  time stamps, buried in garbage, over a real TCP connection. The world never raises, counts
  non-finite answers as bad values and old ones as stale, and still gets the answer after them.
- The autopilot (autopilot/process.py's HIL side): a "world" sends HIL_SENSOR, HIL_GPS and
  HIL_STATE_QUATERNION with any values (a flight's worth of plausible ones, then hostile ones)
  through a real socket pair into ``AutopilotProcess._on_hil``. No exception escapes, and every
  answer is a well-formed HIL_ACTUATOR_CONTROLS with finite controls in range: a non-finite one
  would be refused by the world, which would then wait for the answer until it times out.
"""

from __future__ import annotations

import contextlib
import fcntl
import math
import socket
import struct
import termios
import time
from collections.abc import Iterator

from hypothesis import example, given
from hypothesis import strategies as st

from autopilot.geo import GeoOrigin
from autopilot.mavlink.codec import MavlinkCodec
from autopilot.mavlink.udp import LinkConfig, UdpLinks
from autopilot.msg import ActuatorControls
from autopilot.params import ParamStore
from autopilot.process import PARAMS, Autopilot, AutopilotProcess
from sim.hil import HilEndpoint, HilLink
from tests.conftest import free_port_block
from tests.fuzz import frames as F

SENTINEL_US = 2**64 - 1
SENTINEL = ActuatorControls(SENTINEL_US, 0.125, -0.25, 0.375, 0.5, True)  # exact in f32
ORIGIN = GeoOrigin(47.397742, 8.545594, 488.0)


# -- the world's side ----------------------------------------------------------------------------
@contextlib.contextmanager
def world_link() -> Iterator[tuple[HilLink, socket.socket]]:
    """A fresh HIL link per example (a few ms), so no example sees another's leftovers."""
    port = free_port_block(1)
    link = HilLink(HilEndpoint(0, "127.0.0.1", port))
    client = socket.create_connection(("127.0.0.1", port))
    deadline = time.monotonic() + 5
    while not link.try_accept():
        assert time.monotonic() < deadline, "the autopilot end never connected"
        time.sleep(0.01)
    try:
        yield link, client
    finally:
        client.close()
        link.close()


def _pending(sock: socket.socket | None) -> int:
    """Bytes waiting in ``sock``'s receive queue (Linux FIONREAD)."""
    assert sock is not None
    return struct.unpack("i", fcntl.ioctl(sock.fileno(), termios.FIONREAD, b"\0\0\0\0"))[0]


def _controls_finite(m) -> bool:
    return all(math.isfinite(v) for v in m.controls[:4])


actuator_msgs = F.message("HIL_ACTUATOR_CONTROLS", {"time_usec": st.integers(0, SENTINEL_US - 1)})
other_msgs = st.one_of(F.message("HEARTBEAT"), F.message("HIL_SENSOR"))


@given(st.lists(st.tuples(st.one_of(actuator_msgs, other_msgs), F.senders), max_size=6),
       st.lists(F.garbage, min_size=7, max_size=7), st.integers(0, 2**64 - 2))
@F.FUZZ
def test_world_survives_any_actuator_answer(msgs, junk: list[bytes], awaited_us: int):
    with world_link() as (link, client):
        _world_case(link, client, msgs, junk, awaited_us)


def _world_case(link: HilLink, client: socket.socket, msgs, junk: list[bytes],
                awaited_us: int) -> None:
    ap = MavlinkCodec(1, 1)
    stale0, bad0 = link.stale_replies, link.stats.bad_values
    stream = b"".join(junk[i] + F.pack(m, s) for i, (m, s) in enumerate(msgs)) + junk[-1]
    stream += ap.encode(SENTINEL)
    client.sendall(stream)
    # Wait until every byte is in the world's receive queue, so that giving up a partial frame
    # below (what world.py does when the link goes quiet) never cuts a frame still in flight.
    deadline = time.monotonic() + 10
    while _pending(link.peer) < len(stream):
        assert time.monotonic() < deadline, "the bytes never arrived"
        time.sleep(0.001)
    while _pending(link.peer):
        link.receive(awaited_us)
    for _ in range(len(stream) + 1):
        if link.latest is not None and link.latest.time_us == SENTINEL_US:
            break
        link.unstick(awaited_us)
    acts = [m for m, _ in msgs if m.get_type() == "HIL_ACTUATOR_CONTROLS"]
    sensors = [m for m, _ in msgs if m.get_type() == "HIL_SENSOR"]
    nonfinite = sum(not _controls_finite(m) for m in acts) + sum(
        not all(math.isfinite(v) for v in (m.xacc, m.yacc, m.zacc, m.xgyro, m.ygyro, m.zgyro,
                                           m.xmag, m.ymag, m.zmag, m.abs_pressure,
                                           m.diff_pressure, m.pressure_alt, m.temperature))
        for m in sensors)
    assert link.stats.bad_values - bad0 == nonfinite
    assert link.stale_replies - stale0 == sum(
        _controls_finite(m) and m.time_usec < awaited_us for m in acts)
    assert link.latest == SENTINEL  # the answer behind all of it still arrives


# -- the autopilot's side ------------------------------------------------------------------------
def plausible_sensor(k: int) -> st.SearchStrategy:
    """HIL_SENSOR of level flight at step ``k`` (120 Hz), values jittered."""
    j = st.floats(-0.5, 0.5)
    return st.builds(
        lambda a, b, c: F.message_class("HIL_SENSOR")(
            k * 8333, a, b, -9.81 + c, 0.0, 0.0, 0.0, 0.21, 0.0, 0.42, 955.0, 3.0, 490.0, 15.0,
            0x1FFF, 0),
        j, j, j)


def plausible_gps(k: int) -> st.SearchStrategy:
    return st.just(F.message_class("HIL_GPS")(
        k * 8333, 3, 473977420, 85455940, 588000, 100, 150, 2200, 2200, 0, 0, 0, 10, 0, 0))


hostile_hil = st.one_of(F.message("HIL_SENSOR"), F.message("HIL_GPS"),
                        F.message("HIL_STATE_QUATERNION"))


@st.composite
def hil_flight(draw: st.DrawFn) -> list[bytes]:
    world = MavlinkCodec(0, 51)
    n = draw(st.integers(0, 30))
    out = []
    for k in range(1, n + 1):
        if k % 24 == 1:
            out.append(world.pack(draw(plausible_gps(k))))
        out.append(world.pack(draw(plausible_sensor(k))))
    for m in draw(st.lists(hostile_hil, min_size=1, max_size=12)):
        out.append(world.pack(m))
    return out


def _autopilot(guided: bool) -> tuple[AutopilotProcess, socket.socket]:
    params = ParamStore(PARAMS, {"AP_SITL_GUIDED_S": 0.05 if guided else -1.0})
    ap = Autopilot(0, params, ORIGIN)
    links = UdpLinks([LinkConfig("gcs", ("127.0.0.1", 0)),
                      LinkConfig("companion", ("127.0.0.1", 0))])
    proc = AutopilotProcess(ap, ("127.0.0.1", 1), links)
    mine, world = socket.socketpair()
    proc._sock = mine  # what connect() would have set: the HIL socket
    return proc, world


def _world_frames(*msgs) -> list[bytes]:
    world = MavlinkCodec(0, 51)
    return [world.pack(m) for m in msgs]


_SENSOR = F.message_class("HIL_SENSOR")
_GPS = F.message_class("HIL_GPS")
_LEVEL = (0.0, 0.0, -9.81, 0.0, 0.0, 0.0, 0.21, 0.0, 0.42, 955.0, 3.0, 490.0, 15.0, 0x1FFF, 0)


@given(hil_flight(), st.booleans())
# Found by fuzzing: a sensor time jump to the end of uint64 made the simulated battery's
# consumed charge overflow BATTERY_STATUS's int32 and the exception stopped the autopilot.
@example(_world_frames(_SENSOR(8333, *_LEVEL), _SENSOR(2**64 - 2, *_LEVEL)), False)
# Found by fuzzing: a HIL_GPS at latitude -214 deg went into the estimate and overflowed
# GLOBAL_POSITION_INT's int32; such a fix is now refused as a bad value.
@example(_world_frames(_GPS(0, 0, -(2**31), -(2**31), -(2**31), 0, 0, 0, 0, 0, 0, 0, 0, 0, 0),
                       _SENSOR(2**64 - 2, *_LEVEL)), False)
# Found by fuzzing: one HIL_SENSOR with a 6e16 m/s^2 (finite) acceleration sent the estimate
# to 1e13 m, which overflowed GLOBAL_POSITION_INT's int32 (now saturated, as a GCS would show).
@example(_world_frames(
    _GPS(8333, 3, 473977420, 85455940, 588000, 100, 150, 2200, 2200, 0, 0, 0, 10, 0, 0),
    *[_SENSOR(k * 8333, *_LEVEL) for k in range(1, 25)],
    _SENSOR(25 * 8333, 0.0, 0.0, 6.15e16, 3.4e38, -(2.0**31), 0.0, 1e9, 65535.0, 0.0, 65535.0,
            0.0, 1e9, -1.0, 0, 0),
    *[_SENSOR(k * 8333, *_LEVEL) for k in range(26, 30)]), False)
@F.FUZZ
def test_autopilot_answers_any_sensor_data_with_sane_controls(frames: list[bytes], guided: bool):
    proc, world = _autopilot(guided)
    dec = MavlinkCodec(0, 51)
    answers: list[ActuatorControls] = []
    try:
        for f in frames:  # one step at a time, as the world sends them
            world.sendall(f)
            assert proc._on_hil()
            world.setblocking(False)
            try:
                while True:
                    answers += [m for m in dec.decode(world.recv(65536))
                                if isinstance(m, ActuatorControls)]
            except BlockingIOError:
                pass
            world.setblocking(True)
    finally:
        proc.close()
        world.close()
    assert dec.stats.bad_frames == 0 and dec.stats.bad_values == 0, dec.stats
    assert len(answers) == proc.ap.stats.sensor_steps
    for a in answers:
        assert -1.0 <= a.aileron <= 1.0 and -1.0 <= a.elevator <= 1.0
        assert -1.0 <= a.rudder <= 1.0 and 0.0 <= a.throttle <= 1.0
    assert proc.ap.server.stats.handler_errors == 0
