"""The world's HIL link over real TCP, with pymavlink as the autopilot side (as PX4 would be)."""

from __future__ import annotations

import os
import random
import socket
import threading
import time
from dataclasses import replace

import pytest
from pymavlink.dialects.v20 import common as mavlink2

from autopilot.geo import GeoOrigin
from autopilot.params import ParamStore
from sim.airframe import InitialCondition, WindConfig
from sim.errors import LinkTimeout, SimError
from sim.world import PARAMS, Fleet, World, WorldConfig

ORIGIN = GeoOrigin(40.85, 14.27, 0.0)
HIL_HZ = int(PARAMS.defaults()["SIM_HIL_HZ"])
"""The default lockstep rate: exchanges per simulated second."""
SUB = int(PARAMS.defaults()["SIM_RATE_HZ"]) // HIL_HZ
"""Physics steps per exchange at the defaults."""


def initials(n: int) -> list[InitialCondition]:
    """n aircraft abreast, 200 m apart, level at 300 m and 30 m/s."""
    return [InitialCondition((0.0, 200.0 * i, -300.0), 0.0, 30.0) for i in range(n)]


def make_world(n: int, base: int, seed: int = 1, **params: float) -> World:
    ics = initials(n)
    store = ParamStore(PARAMS, {"SIM_CONN_TMO_S": 10.0, "SIM_REPLY_TMO_S": 2.0, **params})
    return World(WorldConfig(ORIGIN, ics, seed=seed, base_port=base, params=store))


class Responder:
    """A pymavlink autopilot stand-in: answers every HIL_SENSOR with HIL_ACTUATOR_CONTROLS."""

    def __init__(self, port: int, sysid: int, *, noise: bool = False, silent_after: int = -1):
        self.sock = socket.create_connection(("127.0.0.1", port), timeout=5)
        self.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.mav = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=1)
        self.rx = mavlink2.MAVLink(None)
        self.rx.robust_parsing = True
        self.noise = noise
        self.silent_after = silent_after
        self.sensor_times: list[int] = []
        self.sensor_frames: list[bytes] = []
        self.gps = 0
        self.truth = 0
        self.rng = random.Random(sysid)

    def reply(self, t_us: int) -> bytes:
        # Level-ish flight: a little throttle, neutral surfaces.
        controls = [0.0, 0.0, 0.0, 0.5] + [0.0] * 12
        return bytes(self.mav.hil_actuator_controls_encode(t_us, controls, 128, 1).pack(self.mav))

    def garbage(self) -> bytes:
        kind = self.rng.randrange(3)
        if kind == 0:  # random bytes
            return os.urandom(self.rng.randrange(1, 80))
        frame = bytearray(self.reply(self.rng.randrange(10**9)))
        if kind == 1:  # truncated frame
            return bytes(frame[: self.rng.randrange(1, len(frame) - 1)])
        frame[-1] ^= 0xFF  # bad CRC
        return bytes(frame)

    def serve(self) -> None:
        self.sock.settimeout(10)
        try:
            while True:
                data = self.sock.recv(65536)
                if not data:
                    return
                for m in self.rx.parse_buffer(data) or []:
                    kind = m.get_type()
                    if kind == "HIL_GPS":
                        self.gps += 1
                    elif kind == "HIL_STATE_QUATERNION":
                        self.truth += 1
                    elif kind == "HIL_SENSOR":
                        self.sensor_times.append(m.time_usec)
                        self.sensor_frames.append(bytes(m.get_msgbuf()))
                        if len(self.sensor_times) == self.silent_after:
                            time.sleep(5)
                            return
                        out = self.reply(m.time_usec)
                        if self.noise:
                            out = self.garbage() + out + self.garbage()
                        self.sock.sendall(out)
        except OSError:
            return
        finally:
            self.sock.close()


def fly(n: int, base: int, duration_s: float, seed: int = 1, params: dict | None = None,
        **kw) -> tuple[World, list[Responder]]:
    return serve(make_world(n, base, seed, **(params or {})), list(range(n)), base, duration_s,
                 **kw)


def serve(world: World, ids: list[int], base: int, duration_s: float,
          **kw) -> tuple[World, list[Responder]]:
    """Run ``world`` (owning aircraft ``ids``) with one responder per aircraft."""
    result: dict[str, object] = {}

    def run() -> None:
        try:
            result["report"] = world.run(duration_s)
        except Exception as exc:  # noqa: BLE001 - surfaced by the test
            result["error"] = exc

    th = threading.Thread(target=run)
    th.start()
    responders = [Responder(base + i, i + 1, **kw) for i in ids]
    threads = [threading.Thread(target=r.serve) for r in responders]
    for t in threads:
        t.start()
    th.join(60)
    world.close()
    for t in threads:
        t.join(15)
    if "error" in result:
        raise result["error"]  # type: ignore[misc]
    return world, responders


@pytest.mark.parametrize("hil_hz", [60, 120])
def test_lockstep_loses_no_step(port_block, hil_hz):
    base = port_block(3)
    world, rs = fly(3, base, 2.0, params={"SIM_HIL_HZ": hil_hz})
    rep = world.last_report
    assert rep.steps == 240 and rep.stopped_by == "duration"  # physics steps at 120 Hz
    n = 2 * hil_hz
    for r in rs:
        # Every exchange's sensor sample arrived exactly once, in order, one exchange apart.
        assert len(r.sensor_times) == n
        steps = [round(t * hil_hz / 1e6) for t in r.sensor_times]
        assert steps == list(range(n))
        assert 10 <= r.gps <= 20  # GPS at 5-10 Hz over 2 s
        assert r.truth == 20  # ground truth at SIM_TRUTH_HZ = 10
    assert rep.bad_frames == [0, 0, 0] and rep.stale_replies == [0, 0, 0]


def test_same_seed_gives_identical_sensor_streams(port_block):
    base = port_block(2)
    _, a = fly(2, base, 1.0, seed=7)
    _, b = fly(2, base, 1.0, seed=7)
    _, c = fly(2, base, 1.0, seed=8)
    assert [r.sensor_frames for r in a] == [r.sensor_frames for r in b]
    assert [r.sensor_frames for r in a] != [r.sensor_frames for r in c]


def test_missing_autopilot_is_named_after_the_timeout(port_block):
    base = port_block(2)
    world = make_world(2, base, SIM_CONN_TMO_S=0.5)
    r0 = socket.create_connection(("127.0.0.1", base))
    try:
        with pytest.raises(LinkTimeout,
                           match=rf"autopilot 1 \(sysid 2, tcp 127.0.0.1:{base + 1}\)"):
            world.run(1.0)
    finally:
        r0.close()
        world.close()


def test_silent_autopilot_is_named_and_the_world_stops(port_block):
    base = port_block(2)
    # The 11th exchange is physics step 10 SUB (2 s of physics at 120 Hz, SUB steps each).
    with pytest.raises(LinkTimeout, match=rf"autopilot 0 .* did not answer step {10 * SUB} "):
        fly(1, base, 5.0, silent_after=11)


def test_fuzzed_stream_leaves_the_world_running_and_counted(port_block):
    base = port_block(2)
    world, rs = fly(2, base, 2.0, noise=True)
    rep = world.last_report
    assert rep.steps == 240 and rep.stopped_by == "duration"
    assert all(len(r.sensor_times) == 2 * HIL_HZ for r in rs)
    assert all(b > 100 for b in rep.bad_frames), rep.bad_frames


def test_port_in_use_is_a_clear_error(port_block):
    base = port_block(1)
    with socket.socket() as s:
        s.bind(("127.0.0.1", base))
        s.listen(1)
        with pytest.raises(Exception, match=rf"HIL port {base} for aircraft 0 is in use"):
            make_world(1, base)


def test_a_world_owning_a_share_of_the_swarm_is_that_share_of_the_whole_world(port_block):
    # Aircraft 1 and 2 of three in a world of their own (a swarm split over several worlds):
    # same ports, same seeds, so byte for byte the same sensor streams as in one world.
    base = port_block(3)
    _, whole = fly(3, base, 1.0)
    ics = initials(3)
    store = ParamStore(PARAMS, {"SIM_CONN_TMO_S": 10.0, "SIM_REPLY_TMO_S": 2.0})
    truth = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    truth.bind(("127.0.0.1", 0))
    truth.settimeout(0.5)
    share = World(WorldConfig(ORIGIN, ics[1:], seed=1, base_port=base, params=store, ids=[1, 2],
                              truth_udp=truth.getsockname()))
    world, part = serve(share, [1, 2], base, 1.0)
    assert [r.sensor_frames for r in part] == [r.sensor_frames for r in whole[1:]]
    assert world.last_report.steps == 120
    rx = mavlink2.MAVLink(None)
    sysids = set()
    with truth:
        try:
            while True:
                sysids |= {m.get_srcSystem() for m in rx.parse_buffer(truth.recv(4096)) or []}
        except TimeoutError:
            pass
    assert sysids == {2, 3}  # aircraft 1 and 2 keep their sysids


def test_the_goal_world_sets_the_stop_step_of_the_others(port_block, tmp_path):
    base = port_block(2)
    stop_file = str(tmp_path / "stop_at.json")
    ics = initials(2)
    # An exchange every physics step, so that the steps counted below are exchanges too.
    store = ParamStore(PARAMS, {"SIM_CONN_TMO_S": 10.0, "SIM_REPLY_TMO_S": 2.0,
                                "SIM_HIL_HZ": 120})
    # The leader (0) starts inside the goal circle: goal at step 1, stop 0.5 s later.
    goal = (0, 0.0, 0.0, 50.0, 0.5)
    lead = World(WorldConfig(ORIGIN, ics[:1], seed=1, base_port=base, params=store, ids=[0],
                             stop_at_goal=goal, stop_file=stop_file))
    serve(lead, [0], base, 5.0)
    rep = lead.last_report
    assert rep.stopped_by == "goal" and rep.goal_time_s is not None
    assert rep.goal_time_s <= 2 / 120  # on the first exchange
    assert 0.5 - 1e-9 <= rep.steps / 120 - rep.goal_time_s <= 0.5 + 2 / 120  # 0.5 s on
    # The other world, which cannot see the leader, stops on that same step.
    other = World(WorldConfig(ORIGIN, ics[1:], seed=1, base_port=base, params=store, ids=[1],
                              stop_at_goal=goal, stop_file=stop_file))
    serve(other, [1], base, 5.0)
    assert other.last_report.stopped_by == "goal"
    assert other.last_report.steps == rep.steps
    assert other.last_report.goal_time_s == rep.goal_time_s


def test_hil_rate_must_divide_the_physics_rate(port_block):
    base = port_block(1)
    with pytest.raises(SimError, match="SIM_HIL_HZ = 50 must divide SIM_RATE_HZ = 120"):
        make_world(1, base, SIM_HIL_HZ=50)


def test_physics_substeps_fly_as_far_as_an_exchange_every_step(port_block):
    # 60 Hz HIL with two 120 Hz physics steps per exchange flies the same trajectory (the
    # responder's constant answer) as 120 Hz HIL: time is not lost or doubled by sub-stepping.
    base = port_block(1)
    w60, _ = fly(1, base, 2.0, params={"SIM_HIL_HZ": 60})
    w120, _ = fly(1, base, 2.0, params={"SIM_HIL_HZ": 120})
    # The truths of the last exchange: t = 238/120 s and 239/120 s (one step, ~0.25 m apart).
    p60, p120 = w60.truths[0].position_ned_m, w120.truths[0].position_ned_m
    assert p120[0] > 40.0  # it flew ~2 s at ~30 m/s
    assert abs(p60[0] - p120[0]) < 0.5 and abs(p60[2] - p120[2]) < 0.5


def test_the_world_over_hil_flies_as_the_fleet_stepped_in_process(port_block):
    # The world over TCP HIL and the in-process Fleet (sense, then advance, as tests/sitl and
    # the benchmarks drive it), given the same answers (the responders' constant one), fly the
    # same, bit for bit: sensor times, sub-steps and truths.
    base = port_block(3)
    world, rs = fly(3, base, 2.0)
    answer = world.links[0].latest
    assert answer is not None and all(lk.latest is not None for lk in world.links)
    fleet = Fleet(ORIGIN, initials(3), WindConfig(), 1, ParamStore(PARAMS), list(range(3)))
    try:
        sensed = []
        while fleet.step_count < world.step_count:
            sensed.append([imu for imu, _, _ in fleet.sense()])
            fleet.advance([replace(answer, time_us=fleet.time_us)] * 3)
            for _ in range(SUB - 1):  # SIM_RATE_HZ / SIM_HIL_HZ physics steps an exchange
                fleet.advance([None] * 3)
        assert fleet.step_count == world.step_count == 240
        assert world.truths == fleet.truths  # the last exchange's (t = (240 - SUB)/120 s)
        for i, r in enumerate(rs):
            assert r.sensor_times == [s[i].time_us for s in sensed]
    finally:
        fleet.close()

