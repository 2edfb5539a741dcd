"""The MAVLink server over real UDP on loopback, with pymavlink's mavutil as GCS and companion.

The test loop drives simulated time itself (no JSBSim): each tick steps the commander with a
synthetic estimate, polls the server, moves datagrams both ways. Rates are counted over simulated
time, so the assertions hold on a slow machine.
"""

from __future__ import annotations

import math
import os
import random
import socket
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

os.environ["MAVLINK20"] = "1"  # mavutil picks the MAVLink 2 dialects from this, at connect

from pymavlink import mavutil  # noqa: E402
from pymavlink.dialects.v20 import development as mav  # noqa: E402

from autopilot import commander as cm  # noqa: E402
from autopilot.commander import Commander, Mode  # noqa: E402
from autopilot.geo import GeoOrigin  # noqa: E402
from autopilot.mavlink import server as srv  # noqa: E402
from autopilot.mavlink.server import MavlinkServer  # noqa: E402
from autopilot.mavlink.udp import MAX_PACKED, LinkConfig, UdpLinks, default_links, pack  # noqa: E402
from autopilot.msg.estimate import VehicleEstimate  # noqa: E402
from autopilot.params import ParamStore, ParamTable  # noqa: E402

ORIGIN = GeoOrigin(47.397742, 8.545594, 488.0)
NAN = float("nan")
TICK_US = 10_000


def est(pos=(0.0, 0.0, 0.0), vel=(0.0, 0.0, 0.0), heading=0.0, gps_ok=True) -> VehicleEstimate:
    return VehicleEstimate(
        time_us=0, position_ned_m=pos, velocity_ned_m_s=vel,
        attitude_q=(math.cos(heading / 2), 0.0, 0.0, math.sin(heading / 2)),
        euler_rad=(0.0, 0.0, heading), rates_body_rad_s=(0.01, 0.02, 0.03), airspeed_m_s=24.0,
        wind_ne_m_s=(0.0, 0.0), heading_rad=heading, course_rad=heading,
        ground_speed_m_s=math.hypot(vel[0], vel[1]), gps_ok=gps_ok, attitude_valid=True,
        position_valid=True, airspeed_valid=True)


def free_udp_port() -> int:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = int(s.getsockname()[1])
    s.close()
    return port


class Peer:
    """A pymavlink connection plus an inbox of everything it received."""

    def __init__(self, conn: Any) -> None:
        self.conn = conn
        self.mav = conn.mav
        self.inbox: list[Any] = []

    def drain(self) -> None:
        while True:
            m = self.conn.recv_msg()
            if m is None:
                break
            if m.get_type() != "BAD_DATA":
                self.inbox.append(m)

    def take(self, kind: str, pred: Callable[[Any], bool] | None = None) -> Any:
        for i, m in enumerate(self.inbox):
            if m.get_type() == kind and (pred is None or pred(m)):
                return self.inbox.pop(i)
        return None

    def all(self, kind: str) -> list[Any]:
        got = [m for m in self.inbox if m.get_type() == kind]
        self.inbox = [m for m in self.inbox if m.get_type() != kind]
        return got


class Sim:
    """One autopilot (instance 0) with a GCS and a companion peer over loopback UDP."""

    def __init__(self, tmp_path: Path, param_path: Path | None = None) -> None:
        gcs_port = free_udp_port()
        self.links = UdpLinks([LinkConfig("gcs", ("127.0.0.1", 0), (("127.0.0.1", gcs_port),)),
                               LinkConfig("companion", ("127.0.0.1", 0))])
        self.table = ParamTable("autopilot", cm.PARAMS + srv.PARAMS)
        self.params = ParamStore(self.table)
        self.cmd = Commander(self.params, ORIGIN)
        self.server = MavlinkServer(0, self.params, self.cmd, ORIGIN, param_path=param_path)
        self.gcs = Peer(mavutil.mavlink_connection(
            f"udpin:127.0.0.1:{gcs_port}", dialect="development", source_system=255,
            source_component=190))
        comp_port = self.links.links["companion"].address[1]
        self.comp = Peer(mavutil.mavlink_connection(
            f"udpout:127.0.0.1:{comp_port}", dialect="development", source_system=1,
            source_component=191))
        self.state: VehicleEstimate | None = est()
        self.now = 0
        self.last_out: cm.CommanderOutput | None = None
        # Let the GCS learn our address from the first heartbeat.
        self.until(self.gcs, "HEARTBEAT")

    def close(self) -> None:
        self.links.close()
        self.gcs.conn.close()
        self.comp.conn.close()

    def tick(self) -> None:
        self.now += TICK_US
        out = self.cmd.step(self.now, self.state)
        self.last_out = out
        self.links.send(self.server.poll(self.now, self.state, out, throttle=0.5))
        for _ in range(3):
            got = self.links.wait(0.0005)
            for name, data in got:
                self.links.send(self.server.handle(name, data, self.now))
            if not got:
                break
        self.gcs.drain()
        self.comp.drain()

    def run(self, seconds: float) -> None:
        for _ in range(round(seconds * 1e6 / TICK_US)):
            self.tick()

    def until(self, peer: Peer, kind: str, pred: Callable[[Any], bool] | None = None,
              seconds: float = 3.0) -> Any:
        """Tick until ``peer`` has received a ``kind`` message (simulated-time timeout)."""
        for _ in range(round(seconds * 1e6 / TICK_US)):
            m = peer.take(kind, pred)
            if m is not None:
                return m
            self.tick()
        m = peer.take(kind, pred)
        if m is None:
            raise AssertionError(f"no {kind} within {seconds} s of simulated time")
        return m

    def command(self, cmd: int, *params: float, peer: Peer | None = None) -> Any:
        p = list(params) + [0.0] * (7 - len(params))
        (peer or self.gcs).mav.command_long_send(1, 1, cmd, 0, *p)
        return self.until(peer or self.gcs, "COMMAND_ACK", lambda m: m.command == cmd)


@pytest.fixture
def sim(tmp_path: Path) -> Any:
    s = Sim(tmp_path)
    yield s
    assert s.server.stats.handler_errors == 0, s.server.stats.last_error
    s.close()


# -- identity -----------------------------------------------------------------------------
def test_heartbeat_fields_and_mode_names(sim: Sim) -> None:
    hb = sim.until(sim.gcs, "HEARTBEAT")
    assert hb.get_srcSystem() == 1 and hb.get_srcComponent() == 1
    assert hb.type == mav.MAV_TYPE_FIXED_WING and hb.autopilot == mav.MAV_AUTOPILOT_GENERIC
    assert hb.base_mode == mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    assert hb.custom_mode == 0 and hb.system_status == mav.MAV_STATE_STANDBY
    assert hb.mavlink_version == 3
    assert mavutil.mode_string_v10(hb) == "MANUAL"
    assert sim.command(mav.MAV_CMD_DO_SET_MODE, 1, 15).result == mav.MAV_RESULT_ACCEPTED
    hb = sim.until(sim.gcs, "HEARTBEAT", lambda m: m.custom_mode == 15)
    # pymavlink names modes from the MAV_TYPE's ArduPilot table for any non-PX4 autopilot.
    assert mavutil.mode_string_v10(hb) == "GUIDED"
    assert sim.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == mav.MAV_RESULT_ACCEPTED
    hb = sim.until(sim.gcs, "HEARTBEAT", lambda m: m.base_mode & 128)
    assert hb.base_mode == mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mav.MAV_MODE_FLAG_SAFETY_ARMED
    assert hb.system_status == mav.MAV_STATE_ACTIVE
    sim.gcs.all("HEARTBEAT")
    sim.run(5.0)
    assert len(sim.gcs.all("HEARTBEAT")) in (5, 6)  # 1 Hz (plus one on a mode change)


def test_autopilot_version_capabilities(sim: Sim) -> None:
    ack = sim.command(mav.MAV_CMD_REQUEST_MESSAGE, mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
    assert ack.result == mav.MAV_RESULT_ACCEPTED
    assert ack.target_system == 255 and ack.target_component == 190
    av = sim.until(sim.gcs, "AUTOPILOT_VERSION")
    caps = av.capabilities
    for bit in ("MISSION_INT", "COMMAND_INT", "PARAM_FLOAT", "SET_POSITION_TARGET_LOCAL_NED",
                "SET_POSITION_TARGET_GLOBAL_INT", "MAVLINK2", "MISSION_FENCE", "MISSION_RALLY"):
        assert caps & getattr(mav, f"MAV_PROTOCOL_CAPABILITY_{bit}"), bit
    for bit in ("PARAM_ENCODE_BYTEWISE", "PARAM_ENCODE_C_CAST", "MISSION_FLOAT", "FTP",
                "SET_ATTITUDE_TARGET", "TERRAIN", "FLIGHT_TERMINATION"):
        assert not caps & getattr(mav, f"MAV_PROTOCOL_CAPABILITY_{bit}"), bit
    assert av.flight_sw_version == 0 << 24 | 1 << 16 | 0 << 8 and av.uid == 1
    # The deprecated capability request answers too.
    ack = sim.command(mav.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, 1)
    assert ack.result == mav.MAV_RESULT_ACCEPTED
    assert sim.until(sim.gcs, "AUTOPILOT_VERSION").capabilities == caps


# -- parameters ---------------------------------------------------------------------------
def test_param_list(sim: Sim) -> None:
    sim.gcs.mav.param_request_list_send(1, 1)
    sim.run(0.3)
    got = sim.gcs.all("PARAM_VALUE")
    n = len(sim.table)
    assert len(got) == n
    assert sorted(m.param_index for m in got) == list(range(n))
    for m in got:
        assert m.param_count == n
        p = sim.table[m.param_id]
        assert sim.table.index(m.param_id) == m.param_index
        want = mav.MAV_PARAM_TYPE_INT32 if p.type is int else mav.MAV_PARAM_TYPE_REAL32
        assert m.param_type == want
        assert m.param_value == pytest.approx(float(sim.params.get(m.param_id)), rel=1e-6)


def test_param_read_by_id_index_and_unknown(sim: Sim) -> None:
    sim.gcs.mav.param_request_read_send(1, 1, b"FS_OFFB_LOSS_T", -1)
    m = sim.until(sim.gcs, "PARAM_VALUE")
    assert m.param_id == "FS_OFFB_LOSS_T" and m.param_value == pytest.approx(1.0)
    assert m.param_index == sim.table.index("FS_OFFB_LOSS_T")
    sim.gcs.mav.param_request_read_send(1, 1, b"", 3)
    m = sim.until(sim.gcs, "PARAM_VALUE")
    assert m.param_index == 3 and m.param_id == sim.table.names()[3]
    sim.gcs.mav.param_request_read_send(1, 1, b"NO_SUCH_PARAM", -1)
    sim.gcs.mav.param_request_read_send(1, 1, b"", 999)
    sim.run(1.0)
    assert sim.gcs.all("PARAM_VALUE") == []
    assert sim.server.stats.param_unknown == 2


def test_param_set_range_echo_and_file(tmp_path: Path) -> None:
    path = tmp_path / "params.json"
    s = Sim(tmp_path, param_path=path)
    try:
        s.gcs.mav.param_set_send(1, 1, b"LOIT_RADIUS", 150.0, mav.MAV_PARAM_TYPE_REAL32)
        m = s.until(s.gcs, "PARAM_VALUE")
        assert m.param_id == "LOIT_RADIUS" and m.param_value == 150.0
        assert s.params.get("LOIT_RADIUS") == 150.0 and path.exists()
        # Out of range: the unchanged value comes back, and a STATUSTEXT says why.
        s.gcs.mav.param_set_send(1, 1, b"LOIT_RADIUS", 5.0, mav.MAV_PARAM_TYPE_REAL32)
        m = s.until(s.gcs, "PARAM_VALUE")
        assert m.param_value == 150.0 and s.params.get("LOIT_RADIUS") == 150.0
        t = s.until(s.gcs, "STATUSTEXT", lambda m: "LOIT_RADIUS" in m.text)
        assert "outside" in t.text
        # NaN is refused the same way.
        s.gcs.mav.param_set_send(1, 1, b"LOIT_RADIUS", NAN, mav.MAV_PARAM_TYPE_REAL32)
        assert s.until(s.gcs, "PARAM_VALUE").param_value == 150.0
        # INT32 parameter, float-encoded by value.
        s.gcs.mav.param_set_send(1, 1, b"FS_GCS_ACT", 1.0, mav.MAV_PARAM_TYPE_INT32)
        m = s.until(s.gcs, "PARAM_VALUE")
        assert m.param_type == mav.MAV_PARAM_TYPE_INT32 and m.param_value == 1.0
        assert s.params.get("FS_GCS_ACT") == 1
        s.gcs.mav.param_set_send(1, 1, b"FS_GCS_ACT", 0.5, mav.MAV_PARAM_TYPE_INT32)
        assert s.until(s.gcs, "PARAM_VALUE").param_value == 1.0
        # Unknown id: no PARAM_VALUE.
        s.gcs.mav.param_set_send(1, 1, b"NOPE", 1.0, mav.MAV_PARAM_TYPE_REAL32)
        s.run(1.0)
        assert s.gcs.all("PARAM_VALUE") == []
        assert s.server.stats.param_refused == 3
    finally:
        s.close()
    # A new autopilot process with the same file keeps the tuning.
    s2 = Sim(tmp_path, param_path=path)
    try:
        assert s2.params.get("LOIT_RADIUS") == 150.0 and s2.params.get("FS_GCS_ACT") == 1
    finally:
        s2.close()


# -- commands and modes -------------------------------------------------------------------
def test_unknown_command_unsupported(sim: Sim) -> None:
    assert sim.command(31999).result == mav.MAV_RESULT_UNSUPPORTED
    sim.gcs.mav.command_int_send(1, 1, 0, 31998, 0, 0, 0, 0, 0, 0, 0, 0, 0)
    ack = sim.until(sim.gcs, "COMMAND_ACK", lambda m: m.command == 31998)
    assert ack.result == mav.MAV_RESULT_UNSUPPORTED
    assert sim.command(mav.MAV_CMD_REQUEST_MESSAGE, 12345).result == mav.MAV_RESULT_UNSUPPORTED
    assert sim.server.stats.unsupported_commands == 2


def test_modes_by_set_mode_and_standard_mode(sim: Sim) -> None:
    assert sim.command(mav.MAV_CMD_DO_SET_MODE, 1, 12).result == mav.MAV_RESULT_ACCEPTED
    cur = sim.until(sim.gcs, "CURRENT_MODE", lambda m: m.custom_mode == 12)
    assert cur.standard_mode == mav.MAV_STANDARD_MODE_ORBIT and cur.intended_custom_mode == 12
    r = sim.command(mav.MAV_CMD_DO_SET_STANDARD_MODE, mav.MAV_STANDARD_MODE_SAFE_RECOVERY)
    assert r.result == mav.MAV_RESULT_ACCEPTED
    hb = sim.until(sim.gcs, "HEARTBEAT", lambda m: m.custom_mode == 11)
    assert mavutil.mode_string_v10(hb) == "RTL"
    cur = sim.until(sim.gcs, "CURRENT_MODE", lambda m: m.custom_mode == 11)
    assert cur.standard_mode == mav.MAV_STANDARD_MODE_SAFE_RECOVERY
    assert sim.until(sim.gcs, "STATUSTEXT", lambda m: "LOITER -> RTL" in m.text)
    r = sim.command(mav.MAV_CMD_DO_SET_STANDARD_MODE, mav.MAV_STANDARD_MODE_POSITION_HOLD)
    assert r.result == mav.MAV_RESULT_DENIED
    assert sim.command(mav.MAV_CMD_DO_SET_MODE, 1, 99).result == mav.MAV_RESULT_DENIED
    assert sim.command(mav.MAV_CMD_DO_SET_MODE, 0, 0).result == mav.MAV_RESULT_DENIED
    # AUTO without a mission.
    r = sim.command(mav.MAV_CMD_DO_SET_MODE, 1, 10)
    assert r.result == mav.MAV_RESULT_DENIED
    assert sim.until(sim.gcs, "STATUSTEXT", lambda m: "mission" in m.text)
    assert sim.command(mav.MAV_CMD_MISSION_START).result == mav.MAV_RESULT_DENIED
    assert sim.command(mav.MAV_CMD_NAV_RETURN_TO_LAUNCH).result == mav.MAV_RESULT_ACCEPTED
    # The deprecated SET_MODE message (no ACK).
    sim.gcs.mav.set_mode_send(1, 1, 2)
    assert sim.until(sim.gcs, "HEARTBEAT", lambda m: m.custom_mode == 2)


def test_available_modes(sim: Sim) -> None:
    ack = sim.command(mav.MAV_CMD_REQUEST_MESSAGE, mav.MAVLINK_MSG_ID_AVAILABLE_MODES, 0)
    assert ack.result == mav.MAV_RESULT_ACCEPTED
    sim.run(0.1)
    got = sim.gcs.all("AVAILABLE_MODES")
    assert [m.mode_index for m in got] == list(range(1, 8))
    table = {m.custom_mode: (m.standard_mode, m.mode_name, m.number_modes) for m in got}
    assert table == {
        0: (0, "MANUAL", 7), 2: (0, "STABILIZE", 7), 10: (6, "AUTO", 7), 11: (5, "RTL", 7),
        12: (2, "LOITER", 7), 13: (8, "TAKEOFF", 7), 15: (0, "GUIDED", 7)}
    sim.command(mav.MAV_CMD_REQUEST_MESSAGE, mav.MAVLINK_MSG_ID_AVAILABLE_MODES, 3)
    m = sim.until(sim.gcs, "AVAILABLE_MODES")
    assert m.mode_index == 3 and m.custom_mode == 10


def test_arming_refusal_reason_then_arm(sim: Sim) -> None:
    sim.state = est(gps_ok=False)
    sim.run(0.05)
    ack = sim.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    assert ack.result == mav.MAV_RESULT_DENIED
    t = sim.until(sim.gcs, "STATUSTEXT", lambda m: "PreArm" in m.text)
    assert t.text == "PreArm: no GPS fix" and t.severity == mav.MAV_SEVERITY_CRITICAL
    sim.gcs.all("SYS_STATUS")
    st = sim.until(sim.gcs, "SYS_STATUS")
    assert not st.onboard_control_sensors_health & mav.MAV_SYS_STATUS_PREARM_CHECK
    assert not st.onboard_control_sensors_health & mav.MAV_SYS_STATUS_SENSOR_GPS
    sim.state = est()
    sim.run(0.05)
    assert sim.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == mav.MAV_RESULT_ACCEPTED
    assert sim.cmd.armed
    # force-arm magic works even when a check fails
    assert sim.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 0).result == mav.MAV_RESULT_ACCEPTED
    sim.state = est(gps_ok=False)
    sim.run(0.05)
    r = sim.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1, srv.ARM_FORCE_MAGIC)
    assert r.result == mav.MAV_RESULT_ACCEPTED and sim.cmd.armed


def test_takeoff_reposition_and_target_echo(sim: Sim) -> None:
    assert sim.command(mav.MAV_CMD_NAV_TAKEOFF).result == mav.MAV_RESULT_DENIED  # disarmed
    sim.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    ack = sim.command(mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, NAN, NAN, NAN, 70.0)
    assert ack.result == mav.MAV_RESULT_ACCEPTED and sim.cmd.mode == Mode.TAKEOFF
    sim.state = est(pos=(0.0, 0.0, -100.0), vel=(25.0, 0.0, 0.0))
    ext = sim.until(sim.gcs, "EXTENDED_SYS_STATE",
                    lambda m: m.landed_state == mav.MAV_LANDED_STATE_IN_AIR)
    assert ext.vtol_state == mav.MAV_VTOL_STATE_UNDEFINED
    # MAVSDK's goto: DO_REPOSITION as COMMAND_INT, global relative-alt frame.
    lat, lon, _ = ORIGIN.to_geodetic(800.0, -300.0, 0.0)
    sim.gcs.mav.command_int_send(1, 1, mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
                                 mav.MAV_CMD_DO_REPOSITION, 0, 0, -1, 1, 120.0, NAN,
                                 round(lat * 1e7), round(lon * 1e7), 90.0)
    ack = sim.until(sim.gcs, "COMMAND_ACK", lambda m: m.command == mav.MAV_CMD_DO_REPOSITION)
    assert ack.result == mav.MAV_RESULT_ACCEPTED and sim.cmd.mode == Mode.GUIDED
    t = sim.until(sim.gcs, "POSITION_TARGET_LOCAL_NED", lambda m: abs(m.x - 800) < 1)
    assert t.y == pytest.approx(-300.0, abs=0.1) and t.z == pytest.approx(-90.0, abs=0.01)
    assert t.coordinate_frame == mav.MAV_FRAME_LOCAL_NED and not t.type_mask & 0b111
    g = sim.until(sim.gcs, "POSITION_TARGET_GLOBAL_INT",
                  lambda m: abs(m.lat_int - lat * 1e7) < 100)
    assert g.lat_int == pytest.approx(lat * 1e7, abs=2) and g.alt == pytest.approx(488.0 + 90.0)
    assert sim.cmd.step(sim.now, sim.state).target.radius_m == 120.0


def test_telemetry_fields(sim: Sim) -> None:
    sim.state = est(pos=(100.0, 200.0, -50.0), vel=(10.0, 5.0, -1.0), heading=math.radians(30))
    sim.run(0.02)
    sim.gcs.inbox.clear()
    g = sim.until(sim.gcs, "GLOBAL_POSITION_INT")
    lat, lon, alt = ORIGIN.to_geodetic(100.0, 200.0, -50.0)
    assert g.lat == round(lat * 1e7) and g.lon == round(lon * 1e7)
    assert g.alt == round(alt * 1000) and g.relative_alt == 50000  # home at the origin
    assert (g.vx, g.vy, g.vz) == (1000, 500, -100) and g.hdg == 3000
    lp = sim.until(sim.gcs, "LOCAL_POSITION_NED", lambda m: m.x > 99)
    assert (lp.x, lp.y, lp.z, lp.vx, lp.vy, lp.vz) == pytest.approx((100, 200, -50, 10, 5, -1))
    a = sim.until(sim.gcs, "ATTITUDE", lambda m: m.yaw > 0.5)
    assert a.yaw == pytest.approx(math.radians(30)) and a.yawspeed == pytest.approx(0.03)
    q = sim.until(sim.gcs, "ATTITUDE_QUATERNION", lambda m: m.q4 > 0.1)
    assert q.q1 == pytest.approx(math.cos(math.radians(15)))
    v = sim.until(sim.gcs, "VFR_HUD", lambda m: m.heading == 30)
    assert v.airspeed == pytest.approx(24.0) and v.groundspeed == pytest.approx(math.hypot(10, 5))
    assert v.alt == pytest.approx(538.0) and v.climb == pytest.approx(1.0) and v.throttle == 50
    gp = sim.until(sim.gcs, "GPS_RAW_INT", lambda m: m.lat != 0)
    assert gp.fix_type == 3 and gp.lat == round(lat * 1e7)
    h = sim.until(sim.gcs, "HOME_POSITION")
    assert (h.latitude, h.longitude, h.altitude) == (round(ORIGIN.lat_deg * 1e7),
                                                     round(ORIGIN.lon_deg * 1e7), 488000)
    st = sim.until(sim.gcs, "SYS_STATUS")
    assert st.onboard_control_sensors_present == srv.SENSORS_PRESENT
    assert st.onboard_control_sensors_enabled == srv.SENSORS_PRESENT
    assert st.onboard_control_sensors_health == srv.SENSORS_PRESENT  # all healthy, armable
    assert 0 < st.battery_remaining <= 100 and st.voltage_battery > 13000
    b = sim.until(sim.gcs, "BATTERY_STATUS")
    assert b.voltages[:4] == [st.voltage_battery // 4] * 4 or abs(b.voltages[0] * 4 -
                                                                  st.voltage_battery) < 8
    assert b.voltages[4] == 65535 and b.battery_remaining == st.battery_remaining
    mc = sim.until(sim.gcs, "MISSION_CURRENT")
    assert mc.seq == 0 and mc.total == 0 and mc.mission_state == cm.MISSION_STATE_NO_MISSION
    e = sim.until(sim.gcs, "EXTENDED_SYS_STATE")
    assert e.landed_state == mav.MAV_LANDED_STATE_ON_GROUND
    sim.command(mav.MAV_CMD_REQUEST_MESSAGE, mav.MAVLINK_MSG_ID_HOME_POSITION)
    assert sim.until(sim.gcs, "HOME_POSITION").altitude == 488000


# -- streams ------------------------------------------------------------------------------
def count_over(sim: Sim, kind: str, seconds: float) -> int:
    sim.run(0.05)
    sim.gcs.all(kind)
    sim.run(seconds)
    return len(sim.gcs.all(kind))


def test_message_interval_sets_rate(sim: Sim) -> None:
    assert 95 <= count_over(sim, "ATTITUDE", 10.0) <= 101  # 10 Hz default
    ack = sim.command(mav.MAV_CMD_SET_MESSAGE_INTERVAL, mav.MAVLINK_MSG_ID_ATTITUDE, 500_000)
    assert ack.result == mav.MAV_RESULT_ACCEPTED
    mi = sim.until(sim.gcs, "MESSAGE_INTERVAL")
    assert mi.message_id == mav.MAVLINK_MSG_ID_ATTITUDE and mi.interval_us == 500_000
    assert 19 <= count_over(sim, "ATTITUDE", 10.0) <= 21
    sim.command(mav.MAV_CMD_SET_MESSAGE_INTERVAL, mav.MAVLINK_MSG_ID_ATTITUDE, -1)
    assert count_over(sim, "ATTITUDE", 3.0) == 0
    sim.command(mav.MAV_CMD_SET_MESSAGE_INTERVAL, mav.MAVLINK_MSG_ID_ATTITUDE, 0)  # default
    assert 29 <= count_over(sim, "ATTITUDE", 3.0) <= 31
    sim.gcs.all("MESSAGE_INTERVAL")
    sim.command(mav.MAV_CMD_GET_MESSAGE_INTERVAL, mav.MAVLINK_MSG_ID_ATTITUDE)
    assert sim.until(sim.gcs, "MESSAGE_INTERVAL").interval_us == 100_000
    r = sim.command(mav.MAV_CMD_SET_MESSAGE_INTERVAL, mav.MAVLINK_MSG_ID_RAW_IMU, 100_000)
    assert r.result == mav.MAV_RESULT_DENIED
    # Rates are per link: the companion link kept its default.
    sim.comp.mav.heartbeat_send(mav.MAV_TYPE_ONBOARD_CONTROLLER, mav.MAV_AUTOPILOT_INVALID,
                                0, 0, 0)
    sim.run(0.1)
    sim.comp.all("ATTITUDE")
    sim.run(2.0)
    assert 19 <= len(sim.comp.all("ATTITUDE")) <= 21


def test_request_data_stream(sim: Sim) -> None:
    sim.gcs.mav.request_data_stream_send(1, 1, mav.MAV_DATA_STREAM_EXTRA2, 2, 1)
    assert 19 <= count_over(sim, "VFR_HUD", 10.0) <= 21
    sim.gcs.mav.request_data_stream_send(1, 1, mav.MAV_DATA_STREAM_ALL, 4, 1)  # MAVProxy
    sim.run(0.1)
    assert 39 <= count_over(sim, "VFR_HUD", 10.0) <= 41
    sim.gcs.mav.request_data_stream_send(1, 1, mav.MAV_DATA_STREAM_POSITION, 0, 0)
    assert count_over(sim, "GLOBAL_POSITION_INT", 2.0) == 0
    assert 7 <= count_over(sim, "ATTITUDE", 2.0) <= 9  # EXTRA1 still at 4 Hz


def test_timesync(sim: Sim) -> None:
    sim.gcs.mav.timesync_send(0, 123456789)
    m = sim.until(sim.gcs, "TIMESYNC")
    assert m.ts1 == 123456789 and m.tc1 > 0
    assert abs(m.tc1 - sim.now * 1000) <= 2 * TICK_US * 1000
    sim.gcs.mav.timesync_send(5, 6)  # a reply, not a request: no answer
    sim.run(0.3)
    assert sim.gcs.all("TIMESYNC") == []


# -- missions -----------------------------------------------------------------------------
def items_for(mtype: int) -> list[tuple[int, int, float, float, float]]:
    """(frame, command, x deg, y deg, z) per type."""
    lat, lon = ORIGIN.lat_deg, ORIGIN.lon_deg
    if mtype == 0:
        return [(6, 16, lat + 0.01, lon, 100.0), (6, 16, lat + 0.01, lon + 0.01, 110.0),
                (2, 20, 0.0, 0.0, 0.0)]
    if mtype == 1:
        return [(5, 5001, lat + 0.02, lon - 0.02, 0.0), (5, 5001, lat + 0.02, lon + 0.02, 0.0),
                (5, 5001, lat - 0.02, lon + 0.02, 0.0)]
    return [(6, 5100, lat - 0.005, lon, 80.0)]


def upload(sim: Sim, mtype: int, use_deprecated_request: bool = False) -> int:
    items = items_for(mtype)
    sim.gcs.mav.mission_count_send(1, 1, len(items), mtype)
    while True:
        m = sim.until(sim.gcs, "MISSION_REQUEST_INT", lambda m: m.mission_type == mtype) \
            if True else None
        if m is None:
            break
        f, c, x, y, z = items[m.seq]
        sim.gcs.mav.mission_item_int_send(1, 1, m.seq, f, c, 0, 1, 0, 0, 0, 0,
                                          round(x * 1e7), round(y * 1e7), z, mtype)
        if m.seq == len(items) - 1:
            break
    ack = sim.until(sim.gcs, "MISSION_ACK")
    assert ack.mission_type == mtype and ack.target_system == 255
    return int(ack.type)


@pytest.mark.parametrize("mtype", [0, 1, 2])
def test_mission_upload_download(sim: Sim, mtype: int) -> None:
    sim.gcs.mav.mission_request_list_send(1, 1, mtype)
    c = sim.until(sim.gcs, "MISSION_COUNT")
    assert c.count == 0 and c.mission_type == mtype  # an empty list is a fine answer
    assert upload(sim, mtype) == mav.MAV_MISSION_ACCEPTED
    items = items_for(mtype)
    sim.gcs.mav.mission_request_list_send(1, 1, mtype)
    c = sim.until(sim.gcs, "MISSION_COUNT")
    assert c.count == len(items) and c.mission_type == mtype
    for seq, (f, cmd, x, y, z) in enumerate(items):
        if seq % 2:
            sim.gcs.mav.mission_request_send(1, 1, seq, mtype)  # deprecated: still ITEM_INT
        else:
            sim.gcs.mav.mission_request_int_send(1, 1, seq, mtype)
        it = sim.until(sim.gcs, "MISSION_ITEM_INT")
        assert (it.seq, it.frame, it.command, it.mission_type) == (seq, f, cmd, mtype)
        assert (it.x, it.y, it.z) == (round(x * 1e7), round(y * 1e7), z)
    sim.gcs.mav.mission_ack_send(1, 1, 0, mtype)
    sim.gcs.mav.mission_request_int_send(1, 1, len(items), mtype)
    ack = sim.until(sim.gcs, "MISSION_ACK")
    assert ack.type == mav.MAV_MISSION_INVALID_SEQUENCE
    lists = {0: sim.cmd.mission, 1: sim.cmd.fence, 2: sim.cmd.rally}
    assert len(lists[mtype]) == len(items)
    sim.gcs.mav.mission_clear_all_send(1, 1, mtype)
    assert sim.until(sim.gcs, "MISSION_ACK").type == mav.MAV_MISSION_ACCEPTED
    sim.gcs.mav.mission_request_list_send(1, 1, mtype)
    assert sim.until(sim.gcs, "MISSION_COUNT").count == 0


def test_mission_set_current_start_and_bad_upload(sim: Sim) -> None:
    assert upload(sim, 0) == mav.MAV_MISSION_ACCEPTED
    mc = sim.until(sim.gcs, "MISSION_CURRENT", lambda m: m.total == 3)
    assert mc.mission_state == cm.MISSION_STATE_NOT_STARTED
    sim.gcs.mav.mission_set_current_send(1, 1, 1)
    assert sim.until(sim.gcs, "MISSION_CURRENT", lambda m: m.seq == 1)
    sim.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    sim.state = est(pos=(0.0, 0.0, -100.0), vel=(25.0, 0.0, 0.0))
    assert sim.command(mav.MAV_CMD_MISSION_START).result == mav.MAV_RESULT_ACCEPTED
    hb = sim.until(sim.gcs, "HEARTBEAT", lambda m: m.custom_mode == 10)
    assert mavutil.mode_string_v10(hb) == "AUTO"
    mc = sim.until(sim.gcs, "MISSION_CURRENT", lambda m: m.mission_mode == 1)
    assert mc.mission_state == cm.MISSION_STATE_ACTIVE and mc.seq == 1
    # A fence with a mission command is refused and leaves the fence as it was.
    sim.gcs.mav.mission_count_send(1, 1, 1, 1)
    sim.until(sim.gcs, "MISSION_REQUEST_INT")
    sim.gcs.mav.mission_item_int_send(1, 1, 0, 6, 16, 0, 1, 0, 0, 0, 0, 0, 0, 0.0, 1)
    assert sim.until(sim.gcs, "MISSION_ACK").type == mav.MAV_MISSION_UNSUPPORTED
    assert sim.cmd.fence == []


def test_mission_upload_retries_then_cancels(sim: Sim) -> None:
    sim.gcs.mav.mission_count_send(1, 1, 2, 0)
    first = sim.until(sim.gcs, "MISSION_REQUEST_INT")
    t0 = sim.now
    again = sim.until(sim.gcs, "MISSION_REQUEST_INT")
    assert first.seq == again.seq == 0
    assert 0.45e6 <= sim.now - t0 <= 0.6e6  # resent after 0.5 s of simulated time
    # Answer late: the transfer carries on.
    lat = round(ORIGIN.lat_deg * 1e7)
    sim.gcs.mav.mission_item_int_send(1, 1, 0, 6, 16, 0, 1, 0, 0, 0, 0, lat, 0, 50.0, 0)
    assert sim.until(sim.gcs, "MISSION_REQUEST_INT").seq == 1
    # Then never answer: 5 retries, then OPERATION_CANCELLED.
    ack = sim.until(sim.gcs, "MISSION_ACK", seconds=5.0)
    assert ack.type == mav.MAV_MISSION_OPERATION_CANCELLED
    assert len(sim.gcs.all("MISSION_REQUEST_INT")) == 5
    assert sim.cmd.mission == [] and sim.server.missions.stats.timeouts == 1


# -- setpoints and sticks -----------------------------------------------------------------
IGNORE_ALL = 0xFFF & ~512


def test_setpoints_nan_rejected_previous_kept(sim: Sim) -> None:
    sim.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    sim.state = est(pos=(0.0, 0.0, -100.0), vel=(25.0, 0.0, 0.0))
    accel_only = IGNORE_ALL & ~(64 | 128)
    sim.gcs.mav.set_position_target_local_ned_send(0, 1, 1, mav.MAV_FRAME_LOCAL_NED,
                                                   accel_only, NAN, NAN, NAN, NAN, NAN, NAN,
                                                   1.5, -2.0, NAN, NAN, NAN)
    sim.run(0.05)
    assert sim.command(mav.MAV_CMD_DO_SET_MODE, 1, 15).result == mav.MAV_RESULT_ACCEPTED
    t = sim.until(sim.gcs, "POSITION_TARGET_LOCAL_NED", lambda m: m.afx == 1.5)
    # x, y unused; z carries the held altitude.
    assert t.afy == -2.0 and not t.type_mask & (64 | 128) and t.type_mask & 0b111 == 0b011
    assert t.z == pytest.approx(-100.0)
    good = sim.cmd.setpoint
    for vals in ((NAN, 1.0), (1.0, math.inf), (1000.0, 0.0)):
        sim.gcs.mav.set_position_target_local_ned_send(0, 1, 1, mav.MAV_FRAME_LOCAL_NED,
                                                       accel_only, 0, 0, 0, 0, 0, 0,
                                                       vals[0], vals[1], 0, 0, 0)
        sim.run(0.05)
    assert sim.cmd.setpoint is good
    assert sim.cmd.counters.setpoints_rejected == 3
    assert sim.server.stats.setpoints_rejected == 3
    txt = sim.until(sim.gcs, "STATUSTEXT", lambda m: "setpoint rejected" in m.text)
    assert "non-finite acceleration" in txt.text
    # Unsupported frame: counted too.
    sim.gcs.mav.set_position_target_local_ned_send(0, 1, 1, mav.MAV_FRAME_BODY_NED,
                                                   accel_only, 0, 0, 0, 0, 0, 0, 1, 1, 0, 0, 0)
    sim.run(0.05)
    assert sim.server.stats.setpoints_rejected == 4
    sim.gcs.inbox.clear()
    t = sim.until(sim.gcs, "POSITION_TARGET_LOCAL_NED")
    assert (t.afx, t.afy) == (1.5, -2.0)
    # Global setpoint (relative altitude) becomes a local position target.
    lat, lon, _ = ORIGIN.to_geodetic(400.0, 100.0, 0.0)
    sim.gcs.mav.set_position_target_global_int_send(
        0, 1, 1, mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, IGNORE_ALL & ~7, round(lat * 1e7),
        round(lon * 1e7), 120.0, 0, 0, 0, 0, 0, 0, 0, 0)
    t = sim.until(sim.gcs, "POSITION_TARGET_LOCAL_NED", lambda m: m.x > 399)
    assert t.y == pytest.approx(100.0, abs=0.05) and t.z == pytest.approx(-120.0)
    # The stream stops: LOITER within 1.5 s of simulated time.
    t_last = sim.now
    hb = sim.until(sim.gcs, "HEARTBEAT", lambda m: m.custom_mode == 12, seconds=2.0)
    assert hb is not None and sim.now - t_last <= 1.5e6
    assert sim.until(sim.gcs, "STATUSTEXT", lambda m: "setpoint stream lost" in m.text)


def test_only_accepted_setpoints_advance_the_companion_lockstep_key(sim: Sim) -> None:
    # The autopilot process waits until setpoint_boot_ms["companion"] reaches the state it sent;
    # a rejected frame with the companion's identity (a NaN storm) must not release that wait.
    accel_only = IGNORE_ALL & ~(64 | 128)

    def send(boot_ms: int, afx: float, frame: int = mav.MAV_FRAME_LOCAL_NED) -> None:
        sim.comp.mav.set_position_target_local_ned_send(boot_ms, 1, 1, frame, accel_only,
                                                        0, 0, 0, 0, 0, 0, afx, 0.0, 0, 0, 0)
        sim.run(0.05)

    send(4000, NAN)
    assert sim.server.stats.setpoints_rejected == 1
    assert "companion" not in sim.server.setpoint_boot_ms
    send(5000, 1.0)
    assert sim.server.setpoint_boot_ms["companion"] == 5000
    send(9000, NAN)
    send(9500, math.inf)
    send(9800, 1.0, frame=mav.MAV_FRAME_BODY_NED)
    assert sim.server.stats.setpoints_rejected == 4
    assert sim.server.setpoint_boot_ms["companion"] == 5000
    send(6000, -1.0)
    assert sim.server.setpoint_boot_ms["companion"] == 6000
    assert sim.cmd.setpoint is not None and sim.cmd.setpoint.accel_ned_m_s2[0] == -1.0


def test_manual_control_and_rc_override(sim: Sim) -> None:
    sim.gcs.mav.manual_control_send(1, 200, -500, 800, 100, 0)
    sim.run(0.05)
    t = sim.last_out.target if sim.last_out else None
    assert t is not None and t.manual is not None
    assert (t.manual.roll, t.manual.pitch, t.manual.yaw, t.manual.throttle) == pytest.approx(
        (-0.5, -0.2, 0.1, 0.8))
    sim.gcs.mav.rc_channels_override_send(1, 1, 2000, 1250, 1100, 0, 0, 0, 0, 0)
    sim.run(0.05)
    m = sim.last_out.target.manual if sim.last_out else None
    assert m is not None
    assert (m.roll, m.pitch, m.throttle, m.yaw) == pytest.approx((1.0, -0.5, 0.1, 0.1))
    sim.gcs.mav.rc_channels_override_send(1, 1, 2600, 0, 0, 0, 0, 0, 0, 0)  # out of range
    sim.run(0.05)
    assert sim.cmd.counters.manual_rejected == 1


# -- routing ------------------------------------------------------------------------------
def test_routing_between_links(sim: Sim) -> None:
    sim.comp.mav.heartbeat_send(mav.MAV_TYPE_ONBOARD_CONTROLLER, mav.MAV_AUTOPILOT_INVALID,
                                0, 0, 0)
    hb = sim.until(sim.gcs, "HEARTBEAT", lambda m: m.get_srcComponent() == 191)
    assert hb.type == mav.MAV_TYPE_ONBOARD_CONTROLLER  # the broadcast reached the GCS
    sim.gcs.mav.heartbeat_send(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0)
    assert sim.until(sim.comp, "HEARTBEAT", lambda m: m.get_srcSystem() == 255)
    # GCS -> companion (1, 191): forwarded, not answered by the autopilot.
    sim.gcs.mav.command_long_send(1, 191, 31010, 0, 1, 2, 3, 4, 5, 6, 7)
    c = sim.until(sim.comp, "COMMAND_LONG", lambda m: m.command == 31010)
    assert c.get_srcSystem() == 255 and c.param7 == 7
    sim.run(0.2)
    assert sim.gcs.take("COMMAND_ACK", lambda m: m.command == 31010) is None
    # companion -> GCS (255, 190)
    sim.comp.mav.command_ack_send(31010, 0, 0, 0, 255, 190)
    ack = sim.until(sim.gcs, "COMMAND_ACK", lambda m: m.command == 31010)
    assert ack.get_srcComponent() == 191
    # To nobody we know: dropped and counted.
    sim.gcs.mav.command_long_send(42, 1, 31011, 0, 0, 0, 0, 0, 0, 0, 0)
    sim.run(0.1)
    assert sim.server.stats.unroutable == 1 and sim.server.stats.routed >= 3
    # The companion also commands the autopilot directly on its own link.
    assert sim.command(mav.MAV_CMD_DO_SET_MODE, 1, 2, peer=sim.comp).result == 0


def test_gcs_heartbeat_loss_failsafe(sim: Sim) -> None:
    sim.params.set("FS_GCS_ACT", 1)
    sim.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    sim.state = est(pos=(0.0, 0.0, -100.0), vel=(25.0, 0.0, 0.0))
    sim.command(mav.MAV_CMD_DO_SET_MODE, 1, 12)
    for _ in range(3):
        sim.gcs.mav.heartbeat_send(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        sim.run(1.0)
    assert sim.cmd.mode == Mode.LOITER
    hb = sim.until(sim.gcs, "HEARTBEAT", lambda m: m.custom_mode == 11, seconds=6.0)
    assert hb.system_status == mav.MAV_STATE_CRITICAL
    assert sim.until(sim.gcs, "STATUSTEXT", lambda m: "GCS heartbeat lost" in m.text)


# -- bad input ----------------------------------------------------------------------------
def test_fuzzed_bytes_do_not_crash(sim: Sim) -> None:
    rng = random.Random(1234)
    gcs_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        targets = [sim.links.links[n].address for n in ("gcs", "companion")]
        good = sim.gcs.mav.param_request_read_encode(1, 1, b"TKOFF_ALT", -1).pack(sim.gcs.mav)
        for k in range(300):
            kind = k % 3
            if kind == 0:
                data = bytes(rng.randrange(256) for _ in range(rng.randrange(1, 300)))
            elif kind == 1:  # a valid frame with flipped bytes
                b = bytearray(good)
                for _ in range(rng.randrange(1, 4)):
                    b[rng.randrange(len(b))] ^= 1 << rng.randrange(8)
                data = bytes(b)
            else:  # magic bytes with lying lengths, truncated frames
                data = bytes([0xFD, rng.randrange(256)]) + good[2:rng.randrange(3, len(good))]
            gcs_sock.sendto(data, targets[k % 2])
            if k % 20 == 0:
                sim.tick()
        sim.run(0.2)
    finally:
        gcs_sock.close()
    bad = sum(c.stats.bad_frames for c in sim.server.codecs.values())
    assert bad > 100
    # Still serving afterwards.
    sim.gcs.all("PARAM_VALUE")
    sim.gcs.mav.param_request_read_send(1, 1, b"TKOFF_ALT", -1)
    assert sim.until(sim.gcs, "PARAM_VALUE", lambda m: m.param_id == "TKOFF_ALT")
    assert sim.server.stats.handler_errors == 0


def test_fuzzed_well_formed_messages_do_not_crash(tmp_path: Path) -> None:
    """Every message type we handle, with random field values, straight into handle()."""
    table = ParamTable("autopilot", cm.PARAMS + srv.PARAMS)
    params = ParamStore(table)
    c = Commander(params, ORIGIN)
    s = MavlinkServer(0, params, c, ORIGIN)
    enc = mav.MAVLink(None, srcSystem=255, srcComponent=190)
    rng = random.Random(7)
    specials = [0.0, -1.0, NAN, math.inf, -math.inf, 1e38, -1e38, 3.0, 21196.0]
    kinds = list(MavlinkServer._handlers)
    n = 0
    for k in range(3000):
        kind = kinds[k % len(kinds)]
        cls = mav.mavlink_map[getattr(mav, f"MAVLINK_MSG_ID_{kind}")]
        args: list[Any] = []
        for name, fmt in zip(cls.fieldnames, cls.fieldtypes, strict=True):
            alen = cls.array_lengths[cls.ordered_fieldnames.index(name)]
            if fmt == "char":
                args.append(bytes(rng.randrange(32, 127) for _ in range(rng.randrange(alen + 1))))
                continue
            if fmt in ("float", "double"):
                val: Any = rng.choice(specials + [rng.uniform(-1e4, 1e4)])
            else:
                bits = int("".join(ch for ch in fmt if ch.isdigit()) or 8)
                lo, hi = (0, 2**bits - 1) if fmt.startswith("uint") else (-2**(bits - 1),
                                                                         2**(bits - 1) - 1)
                val = rng.choice([lo, hi, 0, 1, rng.randint(lo, hi)])
            args.append([val] * alen if alen else val)
        msg = cls(*args)
        if hasattr(msg, "target_system") and rng.random() < 0.7:
            msg.target_system, msg.target_component = 1, rng.choice([0, 1])
        if kind == "COMMAND_LONG" or kind == "COMMAND_INT":
            msg.command = rng.choice(list(MavlinkServer._commands))
        try:
            data = msg.pack(enc)
        except Exception:  # noqa: BLE001 - pymavlink cannot pack some random values: skip
            continue
        n += 1
        s.handle(rng.choice(["gcs", "companion"]), data, k * 1000)
        if k % 50 == 0:
            c.step(k * 1000, est() if rng.random() < 0.8 else None)
            s.poll(k * 1000, est(), None)
    assert n > 1000
    assert s.stats.handler_errors == 0, s.stats.last_error


def test_default_links_ports() -> None:
    links = default_links(3)
    assert links[0].name == "gcs" and links[0].default_peers == (("127.0.0.1", 14550),)
    assert links[0].bind[1] == 0
    assert links[1].name == "companion" and links[1].bind == ("0.0.0.0", 14543)
    assert links[1].default_peers == ()


def test_port_clash_names_the_port() -> None:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    try:
        with pytest.raises(OSError, match=f"link companion: cannot bind UDP 127.0.0.1:{port}"):
            UdpLinks([LinkConfig("companion", ("127.0.0.1", port))])
    finally:
        s.close()


def _raw_receiver() -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    s.settimeout(2.0)
    return s


def _datagrams(sock: socket.socket, total_bytes: int) -> list[bytes]:
    """Datagrams from ``sock`` until ``total_bytes`` have come (or 2 s without one)."""
    out: list[bytes] = []
    while sum(map(len, out)) < total_bytes:
        out.append(sock.recv(65536))
    return out


def test_frames_of_one_send_are_packed_per_link_in_order() -> None:
    """UdpLinks.send packs each link's frames into datagrams of at most MAX_PACKED bytes, in
    order (an oversize piece alone); pymavlink, raw and through mavutil, reads every frame."""
    enc = mav.MAVLink(None, srcSystem=1, srcComponent=1)

    def frame(k: int) -> bytes:
        m = [enc.heartbeat_encode(1, 3, 0, 0, 3),
             enc.attitude_encode(k, 0.1, 0.2, 0.3 + k, 0.01, 0.02, 0.03),
             enc.global_position_int_encode(k, 473977420 + k, 85455940, 500000, 12000, 1, 2, 3, 9),
             enc.statustext_encode(6, f"status text number {k} of this test".encode()),
             enc.local_position_ned_encode(k, 1.0 + k, 2.0, -100.0, 20.0, 1.0, 0.0)][k % 5]
        return bytes(m.pack(enc))

    # One piece larger than the limit: six FILE_TRANSFER_PROTOCOL frames in one bytes object.
    big_parts = [bytes(enc.file_transfer_protocol_encode(0, 255, 190, bytes(range(1, 252)))
                       .pack(enc)) for _ in range(6)]
    big = b"".join(big_parts)
    assert len(big) > MAX_PACKED
    gcs_frames = [frame(k) for k in range(40)] + [big] + [frame(k) for k in range(40, 50)]
    comp_frames = [frame(k) for k in range(100, 160)]
    # What a parser should find on each link: every MAVLink frame, in order.
    want = {"gcs": gcs_frames[:40] + big_parts + gcs_frames[41:], "companion": comp_frames}
    gcs_raw, comp_raw = _raw_receiver(), _raw_receiver()
    gcs_port = free_udp_port()
    client = mavutil.mavlink_connection(f"udpin:127.0.0.1:{gcs_port}", dialect="development")
    links = UdpLinks([
        LinkConfig("gcs", ("127.0.0.1", 0), (gcs_raw.getsockname(), ("127.0.0.1", gcs_port))),
        LinkConfig("companion", ("127.0.0.1", 0), (comp_raw.getsockname(),))])
    try:
        # The links' frames interleaved, as the server returns them; one for no link at all.
        mixed: list[tuple[str, bytes]] = [("nowhere", frame(0))]
        for k in range(max(len(gcs_frames), len(comp_frames))):
            mixed += [("gcs", f) for f in gcs_frames[k:k + 1]]
            mixed += [("companion", f) for f in comp_frames[k:k + 1]]
        links.send(mixed)
        for sock, frames, name in ((gcs_raw, gcs_frames, "gcs"),
                                   (comp_raw, comp_frames, "companion")):
            got = _datagrams(sock, sum(map(len, frames)))
            assert b"".join(got) == b"".join(frames)  # every frame, in order, none split
            assert 1 < len(got) < len(frames) / 4  # packed
            assert all(len(d) <= MAX_PACKED for d in got if d != big)
            assert (big in got) == (name == "gcs")  # the oversize piece alone, unsplit
            # No frame split across datagrams, and packed greedily: no datagram could also have
            # taken the frame that starts the next one.
            first, i = [], 0
            for d in got:
                first.append(i)
                size = 0
                while size < len(d):
                    size += len(frames[i])
                    i += 1
                assert size == len(d)
            assert all(len(got[j]) + len(frames[first[j + 1]]) > MAX_PACKED
                       for j in range(len(got) - 1))
            st = links.links[name].stats
            n_dest = len(links.links[name].destinations())
            assert st.tx_datagrams == len(got) * n_dest and st.tx_frames == len(frames) * n_dest
            assert st.tx_errors == 0
            # pymavlink's own parser finds every frame of each packed datagram.
            rx = mav.MAVLink(None)
            msgs = [m for d in got for m in rx.parse_buffer(d) or []]
            assert [bytes(m.get_msgbuf()) for m in msgs] == want[name]
            assert rx.total_receive_errors == 0
        # A MAVLink client as MAVProxy and pymavlink scripts use it (mavutil) reads them all.
        seen: list[bytes] = []
        quiet = 0
        while len(seen) < len(want["gcs"]) and quiet < 20:
            m = client.recv_match(blocking=True, timeout=0.1)
            if m is None:
                quiet += 1
                continue
            seen.append(bytes(m.get_msgbuf()))
        assert seen == want["gcs"]
    finally:
        links.close()
        gcs_raw.close()
        comp_raw.close()
        client.close()


def test_pack_limits_and_order() -> None:
    frames = [bytes([0xFD, n]) + bytes(n + 10) for n in (100, 250, 250, 250, 250, 250, 40, 3)]
    out = pack(frames, limit=600)
    assert b"".join(d for d, _ in out) == b"".join(frames)
    assert [n for _, n in out] == [2, 2, 4]
    assert all(len(d) <= 600 for d, _ in out)
    huge = bytes(2000)
    assert pack([b"ab", huge, b"cd"], limit=600) == [(b"ab", 1), (huge, 1), (b"cd", 1)]
    assert pack([huge]) == [(huge, 1)]
    assert pack([]) == []


def test_mavutil_set_mode_by_name_as_mavproxy(sim: Sim) -> None:
    """MAVProxy's ``mode LOITER`` is mavutil's set_mode: the ArduPlane name table of our type."""
    sim.until(sim.gcs, "HEARTBEAT")
    assert "GUIDED" in sim.gcs.conn.mode_mapping()
    sim.gcs.conn.set_mode("LOITER")
    hb = sim.until(sim.gcs, "HEARTBEAT", lambda m: m.custom_mode == 12)
    assert mavutil.mode_string_v10(hb) == "LOITER"
    assert sim.until(sim.gcs, "COMMAND_ACK", lambda m: m.command == 176).result == 0


def test_gcs_link_answers_any_peer(sim: Sim) -> None:
    """A second GCS that talks to the GCS link from its own port is answered and then streamed."""
    gcs_addr = sim.links.links["gcs"].address
    other = Peer(mavutil.mavlink_connection(
        f"udpout:127.0.0.1:{gcs_addr[1]}", dialect="development", source_system=254,
        source_component=190))
    try:
        other.mav.param_request_read_send(1, 1, b"RTL_ALT", -1)
        sim.run(0.05)
        other.drain()
        m = other.take("PARAM_VALUE")
        assert m is not None and m.param_id == "RTL_ALT"
        sim.run(1.1)
        other.drain()
        assert other.take("HEARTBEAT") is not None
        assert len(sim.links.links["gcs"].destinations()) == 2  # the default peer and this one
    finally:
        other.conn.close()


def test_valid_frame_behind_a_stray_start_byte_in_one_datagram(tmp_path: Path) -> None:
    table = ParamTable("autopilot", cm.PARAMS + srv.PARAMS)
    params = ParamStore(table)
    s = MavlinkServer(0, params, Commander(params, ORIGIN), ORIGIN)
    enc = mav.MAVLink(None, srcSystem=255, srcComponent=190)
    good = bytes(enc.param_request_read_encode(1, 1, b"RTL_ALT", -1).pack(enc))
    out = s.handle("gcs", b"\xfd\xff\x00" + good, 0)  # the stray 0xFD announces 255 bytes
    assert len(out) == 1 and s.stats.by_type == {"PARAM_REQUEST_READ": 1}
    assert s.codecs["gcs"].stats.bad_frames >= 1


# -- what the conformance clients needed (tests/conformance, docs/compatibility.md) --------
def _ftp_payload(seq: int, opcode: int, session: int = 0, data: bytes = b"") -> list[int]:
    import struct

    head = struct.pack("<HBBBBBBI", seq, session, opcode, len(data), 0, 0, 0, 0)
    return list((head + data).ljust(251, b"\0"))


def test_ftp_is_refused_at_once_so_clients_fall_back(sim: Sim) -> None:
    """MAVProxy's ``param fetch`` opens @PARAM/param.pck by FTP first; without an answer it
    waits out its FTP timeout before PARAM_REQUEST_LIST."""
    path = b"@PARAM/param.pck?withdefaults=1"
    sim.gcs.mav.file_transfer_protocol_send(0, 1, 1, _ftp_payload(41, 4, 3, path))  # OpenFileRO
    r = sim.until(sim.gcs, "FILE_TRANSFER_PROTOCOL")
    assert (r.target_network, r.target_system, r.target_component) == (0, 255, 190)
    p = bytes(r.payload)
    seq, session, opcode, size, req_opcode = p[0] | p[1] << 8, p[2], p[3], p[4], p[5]
    assert (seq, session, opcode, size, req_opcode) == (42, 3, 129, 1, 4)  # NAK, 1 data byte
    assert p[12] == 10  # ERR_FileNotFound
    # ResetSessions is acknowledged (there is nothing to reset); a read without a session is
    # refused with InvalidSession; an opcode that does not exist with UnknownCommand.
    for opcode_in, want in ((2, (128, 0, None)), (5, (129, 1, 4)), (77, (129, 1, 7))):
        sim.gcs.mav.file_transfer_protocol_send(0, 1, 1, _ftp_payload(65535, opcode_in))
        p = bytes(sim.until(sim.gcs, "FILE_TRANSFER_PROTOCOL").payload)
        assert p[0] | p[1] << 8 == 0  # seq wraps
        assert (p[3], p[4]) == want[:2] and p[5] == opcode_in
        if want[2] is not None:
            assert p[12] == want[2]
    # Replies (ACK/NAK) and FTP for another system get no answer.
    sim.gcs.mav.file_transfer_protocol_send(0, 1, 1, _ftp_payload(1, 129))
    sim.gcs.mav.file_transfer_protocol_send(0, 7, 1, _ftp_payload(1, 4))
    sim.run(0.3)
    assert sim.gcs.all("FILE_TRANSFER_PROTOCOL") == []


def test_sys_status_reports_the_geofence(sim: Sim) -> None:
    """MAVProxy's fence module announces "fence breach" when the GEOFENCE bit is not healthy."""
    bit = mav.MAV_SYS_STATUS_GEOFENCE
    sim.gcs.all("SYS_STATUS")
    st = sim.until(sim.gcs, "SYS_STATUS")
    assert st.onboard_control_sensors_present & bit
    assert st.onboard_control_sensors_enabled & bit and st.onboard_control_sensors_health & bit
    # Armed and 300 m above a 100 m ceiling: breached, so RTL and the bit goes unhealthy.
    sim.params.set("GF_ALT_MAX", 100.0)
    sim.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    sim.state = est(pos=(0.0, 0.0, -300.0), vel=(25.0, 0.0, 0.0))
    st = sim.until(sim.gcs, "SYS_STATUS", lambda m: not m.onboard_control_sensors_health & bit)
    assert st.onboard_control_sensors_present & bit and st.onboard_control_sensors_enabled & bit
    assert sim.cmd.mode == Mode.RTL
    sim.params.set("GF_ENABLE", 0)
    st = sim.until(sim.gcs, "SYS_STATUS", lambda m: not m.onboard_control_sensors_enabled & bit)
    assert st.onboard_control_sensors_present & bit


def test_request_message_variants_field_by_field(sim: Sim) -> None:
    """REQUEST_MESSAGE (512) and its deprecated forms: ACK first, then the message."""
    ack = sim.command(mav.MAV_CMD_REQUEST_MESSAGE, mav.MAVLINK_MSG_ID_CURRENT_MODE)
    assert (ack.result, ack.target_system, ack.target_component) == (0, 255, 190)
    cur = sim.until(sim.gcs, "CURRENT_MODE")
    assert (cur.standard_mode, cur.custom_mode, cur.intended_custom_mode) == (0, 0, 0)
    ack = sim.command(mav.MAV_CMD_REQUEST_MESSAGE, mav.MAVLINK_MSG_ID_MESSAGE_INTERVAL,
                      mav.MAVLINK_MSG_ID_VFR_HUD)
    assert ack.result == mav.MAV_RESULT_ACCEPTED
    mi = sim.until(sim.gcs, "MESSAGE_INTERVAL")
    assert (mi.message_id, mi.interval_us) == (mav.MAVLINK_MSG_ID_VFR_HUD, 250_000)
    sim.gcs.all("VFR_HUD")
    ack = sim.command(mav.MAV_CMD_REQUEST_MESSAGE, mav.MAVLINK_MSG_ID_VFR_HUD)
    assert ack.result == mav.MAV_RESULT_ACCEPTED
    v = sim.until(sim.gcs, "VFR_HUD")
    assert v.airspeed == pytest.approx(24.0) and v.alt == pytest.approx(ORIGIN.alt_m)
    ack = sim.command(mav.MAV_CMD_GET_HOME_POSITION)
    assert ack.result == mav.MAV_RESULT_ACCEPTED
    h = sim.until(sim.gcs, "HOME_POSITION")
    assert (h.latitude, h.longitude, h.altitude) == (round(ORIGIN.lat_deg * 1e7),
                                                     round(ORIGIN.lon_deg * 1e7), 488000)
    assert (h.x, h.y, h.z) == (0.0, 0.0, 0.0) and list(h.q) == [1.0, 0.0, 0.0, 0.0]
    # What QGC asks for and we do not have: refused, so it falls back at once.
    for mid in (395, 300):  # COMPONENT_INFORMATION, PROTOCOL_VERSION (not in this dialect)
        assert sim.command(mav.MAV_CMD_REQUEST_MESSAGE, mid).result == \
            mav.MAV_RESULT_UNSUPPORTED, mid


def test_do_set_mission_current_and_upload_refusals(sim: Sim) -> None:
    assert upload(sim, 0) == mav.MAV_MISSION_ACCEPTED
    ack = sim.command(mav.MAV_CMD_DO_SET_MISSION_CURRENT, 2)
    assert ack.result == mav.MAV_RESULT_ACCEPTED
    mc = sim.until(sim.gcs, "MISSION_CURRENT", lambda m: m.seq == 2)
    assert mc.total == 3 and mc.mission_state == cm.MISSION_STATE_PAUSED
    assert sim.command(mav.MAV_CMD_DO_SET_MISSION_CURRENT, 3).result == mav.MAV_RESULT_DENIED
    # A body frame is not a mission frame; more than 1000 items do not fit.
    sim.gcs.mav.mission_count_send(1, 1, 1, 0)
    sim.until(sim.gcs, "MISSION_REQUEST_INT")
    sim.gcs.mav.mission_item_int_send(1, 1, 0, mav.MAV_FRAME_BODY_NED, 16, 0, 1, 0, 0, 0, 0,
                                      0, 0, 50.0, 0)
    ack = sim.until(sim.gcs, "MISSION_ACK")
    assert (ack.type, ack.mission_type, ack.target_system) == (
        mav.MAV_MISSION_UNSUPPORTED_FRAME, 0, 255)
    sim.gcs.mav.mission_count_send(1, 1, 1001, 0)
    assert sim.until(sim.gcs, "MISSION_ACK").type == mav.MAV_MISSION_NO_SPACE
    assert len(sim.cmd.mission) == 3  # the mission in force is untouched
    # The deprecated float MISSION_ITEM is accepted and served back as MISSION_ITEM_INT.
    lat, lon = ORIGIN.lat_deg + 0.01, ORIGIN.lon_deg
    sim.gcs.mav.mission_count_send(1, 1, 1, 0)
    sim.until(sim.gcs, "MISSION_REQUEST_INT")
    sim.gcs.mav.mission_item_send(1, 1, 0, 6, 16, 0, 1, 0, 30.0, 0, 0, lat, lon, 80.0, 0)
    assert sim.until(sim.gcs, "MISSION_ACK").type == mav.MAV_MISSION_ACCEPTED
    sim.gcs.mav.mission_request_int_send(1, 1, 0, 0)
    it = sim.until(sim.gcs, "MISSION_ITEM_INT")
    assert (it.frame, it.command, it.param2, it.z) == (6, 16, 30.0, 80.0)
    assert abs(it.x - lat * 1e7) <= 10 and abs(it.y - lon * 1e7) <= 10  # float32 degrees


def test_do_set_mode_in_px4_layout_as_mavsdk_sends_it(sim: Sim) -> None:
    """MAVSDK's Action.hold()/return_to_launch() for a non-ArduPilot autopilot: DO_SET_MODE
    with param2 = PX4 main mode AUTO (4), param3 = sub mode."""
    base = mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    for sub, mode in ((3, Mode.LOITER), (5, Mode.RTL)):
        assert sim.command(mav.MAV_CMD_DO_SET_MODE, base, 4, sub).result == 0, sub
        assert sim.cmd.mode == mode
        hb = sim.until(sim.gcs, "HEARTBEAT", lambda m, c=int(mode): m.custom_mode == c)
        assert mavutil.mode_string_v10(hb) == mode.name  # still reported in ArduPlane numbers
    assert sim.command(mav.MAV_CMD_DO_SET_MODE, base, 4, 4).result == mav.MAV_RESULT_DENIED
    # ArduPlane numbers with param3 = 0 keep their meaning: 1 is CIRCLE (refused), not PX4's
    # MANUAL; 4 alone is TRAINING (refused), not an AUTO mode.
    for custom in (1, 4, 6, 7):
        assert sim.command(mav.MAV_CMD_DO_SET_MODE, base, custom, 0).result == \
            mav.MAV_RESULT_DENIED, custom
    assert sim.cmd.mode == Mode.RTL
