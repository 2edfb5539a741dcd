"""MAVSDK (the `mavsdk` wheel from PyPI, which carries the C++ library) against the real swarm:
discovery of every aircraft, telemetry, parameters, raw missions, fences and rally points,
arming and disarming. See docs/compatibility.md for what MAVSDK can and cannot do with us."""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterator
from typing import Any, TypeVar

import mavsdk
import pytest
from mavsdk.plugins.action.action import Action, ActionError, ActionResult
from mavsdk.plugins.mission_raw.mission_raw import MissionItem, MissionRaw
from mavsdk.plugins.param.param import Param
from mavsdk.plugins.telemetry.telemetry import LandedState, Telemetry

from autopilot.process import PARAMS as AP_PARAMS
from tests.conformance.conftest import Swarm

T = TypeVar("T")
MAV_FRAME_GLOBAL_RELATIVE_ALT_INT = 6
NAV_WAYPOINT, NAV_LOITER_UNLIM = 16, 17
FENCE_CIRCLE_INCLUSION, RALLY_POINT = 5003, 5100
MISSION, FENCE, RALLY = 0, 1, 2


def wait_for(get: Callable[[], T], ok: Callable[[T], bool], timeout_s: float = 10.0,
             what: str = "") -> T:
    """Poll ``get`` until ``ok`` holds; fail with the last value after ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while True:
        v = get()
        if ok(v):
            return v
        if time.monotonic() > deadline:
            pytest.fail(f"{what or get}: still {v!r} after {timeout_s} s")
        time.sleep(0.1)


class Client:
    """One MAVSDK instance (a ground station) and its plugins per discovered system."""

    def __init__(self, port: int) -> None:
        self.mavsdk = mavsdk.Mavsdk(
            mavsdk.Configuration.create_with_component_type(mavsdk.ComponentType.GROUND_STATION))
        self.result = self.mavsdk.add_any_connection(f"udpin://127.0.0.1:{port}")
        self.systems: dict[int, Any] = {}
        self._plugins: dict[tuple[int, type], Any] = {}

    def discover(self, n: int, timeout_s: float) -> dict[int, Any]:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            found = {s.get_system_id(): s for s in self.mavsdk.get_systems()
                     if s.has_autopilot() and s.is_connected()}
            if len(found) >= n:
                self.systems = found
                break
            time.sleep(0.1)
        return self.systems

    def plugin(self, cls: type[T], sysid: int) -> T:
        key = (sysid, cls)
        if key not in self._plugins:
            self._plugins[key] = cls(self.systems[sysid])
        return self._plugins[key]

    def close(self) -> None:
        self.mavsdk.destroy()


@pytest.fixture(scope="module")
def client(swarm: Swarm) -> Iterator[Client]:
    c = Client(swarm.mavsdk_port)
    c.discover(swarm.scenario.n, 30.0)
    yield c
    c.close()


def test_discovers_every_aircraft_with_its_own_sysid(client: Client, swarm: Swarm) -> None:
    swarm.alive()
    assert client.result == mavsdk.ConnectionResult.SUCCESS
    assert sorted(client.systems) == [1, 2], swarm.logs()
    for sysid, s in client.systems.items():
        assert s.component_ids() == [1], sysid  # the autopilot only: no companion running
        # HEARTBEAT autopilot MAV_AUTOPILOT_GENERIC: neither PX4 nor ArduPilot rules apply.
        assert s.autopilot_type() == mavsdk.Autopilot.GENERIC


def test_telemetry_of_the_flying_aircraft(client: Client, swarm: Swarm) -> None:
    tel = client.plugin(Telemetry, 1)
    pos = wait_for(tel.position, lambda p: math.isfinite(p.relative_altitude_m), what="position")
    start = swarm.scenario.uavs[0]
    # Air-started 300 m above the origin; it orbits (LOIT_RADIUS 200 m) where it entered GUIDED.
    n, e, d = swarm.scenario.origin.to_ned(pos.latitude_deg, pos.longitude_deg,
                                           pos.absolute_altitude_m)
    assert math.hypot(n - start.position_ne_m[0], e - start.position_ne_m[1]) < 1500.0
    assert 200.0 < -d < 400.0, pos
    assert abs(pos.relative_altitude_m) < 100.0  # home is where it armed, in the air
    assert wait_for(tel.in_air, bool, what="in_air")
    assert wait_for(tel.armed, bool, what="armed")
    assert tel.landed_state() == LandedState.IN_AIR
    att = wait_for(tel.attitude_euler, lambda a: math.isfinite(a.roll_deg), what="attitude")
    assert abs(att.roll_deg) < 60.0 and abs(att.pitch_deg) < 30.0
    assert -180.0 <= att.yaw_deg <= 180.0
    q = tel.attitude_quaternion()
    assert abs(q.w * q.w + q.x * q.x + q.y * q.y + q.z * q.z - 1.0) < 1e-3
    v = wait_for(tel.velocity_ned, lambda v: math.hypot(v.north_m_s, v.east_m_s) > 1.0,
                 what="velocity")
    assert 15.0 < math.hypot(v.north_m_s, v.east_m_s) < 45.0
    bat = wait_for(tel.battery, lambda b: math.isfinite(b.voltage_v + b.current_battery_a),
                   what="battery")
    cells = int(AP_PARAMS["BATT_CELLS"].default)
    assert 3.3 * cells < bat.voltage_v < 4.25 * cells
    assert 0.0 < bat.remaining_percent <= 100.0
    assert bat.current_battery_a > 0.0  # armed, throttle up
    gps = tel.gps_info()
    assert gps.fix_type >= 3 and gps.num_satellites > 0
    h = wait_for(tel.health, lambda h: h.is_global_position_ok, what="health")
    assert h.is_local_position_ok and h.is_home_position_ok and h.is_armable
    assert h.is_gyrometer_calibration_ok and h.is_accelerometer_calibration_ok
    home = wait_for(tel.home, lambda p: math.isfinite(p.latitude_deg), what="home")
    assert abs(home.absolute_altitude_m - pos.absolute_altitude_m) < 100.0


def test_telemetry_of_the_aircraft_on_the_ground(client: Client, swarm: Swarm) -> None:
    tel = client.plugin(Telemetry, 2)
    pos = wait_for(tel.position, lambda p: math.isfinite(p.latitude_deg), what="position")
    start = swarm.scenario.uavs[1]
    n, e, d = swarm.scenario.origin.to_ned(pos.latitude_deg, pos.longitude_deg,
                                           pos.absolute_altitude_m)
    # At rest where the scenario put it (GPS noise: metres).
    assert math.hypot(n - start.position_ne_m[0], e - start.position_ne_m[1]) < 20.0, (n, e)
    assert abs(d) < 10.0
    assert tel.in_air() is False
    assert wait_for(tel.landed_state, lambda s: s == LandedState.ON_GROUND, what="landed")
    v = tel.velocity_ned()
    assert math.hypot(v.north_m_s, v.east_m_s) < 1.0
    bat = wait_for(tel.battery, lambda b: math.isfinite(b.voltage_v), what="battery")
    assert bat.remaining_percent == pytest.approx(100.0, abs=1.0)  # disarmed: no draw
    assert wait_for(tel.health, lambda h: h.is_armable, what="armable")


def test_get_all_and_set_parameters(client: Client) -> None:
    p = client.plugin(Param, 2)
    allp = p.get_all_params()
    names = {x.name for x in allp.float_params} | {x.name for x in allp.int_params}
    assert names == set(AP_PARAMS.names())
    floats = {x.name: x.value for x in allp.float_params}
    ints = {x.name for x in allp.int_params}
    assert ints == {q.name for q in AP_PARAMS if q.type is int}
    assert floats["WP_RADIUS"] == pytest.approx(AP_PARAMS["WP_RADIUS"].default)
    assert p.get_param_float("WP_RADIUS") == pytest.approx(AP_PARAMS["WP_RADIUS"].default)
    p.set_param_float("WP_RADIUS", 75.0)
    assert p.get_param_float("WP_RADIUS") == pytest.approx(75.0)
    # Read back by a fresh plugin instance, so not from the set's own cache.
    assert Param(client.systems[2]).get_param_float("WP_RADIUS") == pytest.approx(75.0)
    # An out-of-range value is refused by the autopilot, which echoes the unchanged value.
    with pytest.raises(mavsdk.MavsdkError):
        p.set_param_float("WP_RADIUS", 1e7)
    assert Param(client.systems[2]).get_param_float("WP_RADIUS") == pytest.approx(75.0)
    # The other aircraft is a separate parameter set.
    assert client.plugin(Param, 1).get_param_float("WP_RADIUS") == pytest.approx(
        AP_PARAMS["WP_RADIUS"].default)


def _item(seq: int, command: int, lat: float, lon: float, alt: float, mission_type: int,
          p1: float = 0.0, p2: float = 0.0, p3: float = 0.0) -> MissionItem:
    return MissionItem(seq, MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, command, 1 if seq == 0 else 0, 1,
                       p1, p2, p3, 0.0, round(lat * 1e7), round(lon * 1e7), alt, mission_type)


def _fields(it: MissionItem) -> tuple[Any, ...]:
    return (it.seq, it.frame, it.command, it.autocontinue, it.param1, it.param2, it.param3,
            it.x, it.y, it.z, it.mission_type)


def test_mission_fence_and_rally_round_trip_with_mission_raw(client: Client,
                                                            swarm: Swarm) -> None:
    o = swarm.scenario.origin
    mr = client.plugin(MissionRaw, 2)
    mission = [_item(k, NAV_WAYPOINT, o.lat_deg + 0.002 * k, o.lon_deg + 0.001, 120.0, MISSION,
                     p2=40.0) for k in range(4)]
    mission.append(_item(4, NAV_LOITER_UNLIM, o.lat_deg, o.lon_deg, 150.0, MISSION, p3=250.0))
    mr.upload_mission(mission)
    got = mr.download_mission()
    assert [_fields(x) for x in got] == [_fields(x) for x in mission]
    fence = [_item(0, FENCE_CIRCLE_INCLUSION, o.lat_deg, o.lon_deg, 0.0, FENCE, p1=3000.0)]
    mr.upload_geofence(fence)
    assert [_fields(x) for x in mr.download_geofence()] == [_fields(x) for x in fence]
    rally = [_item(0, RALLY_POINT, o.lat_deg + 0.01, o.lon_deg, 100.0, RALLY)]
    mr.upload_rally_points(rally)
    assert [_fields(x) for x in mr.download_rallypoints()] == [_fields(x) for x in rally]
    # The other aircraft's lists are untouched.
    assert client.plugin(MissionRaw, 1).download_mission() == []
    mr.clear_mission()
    assert mr.download_mission() == []


def test_arm_and_disarm_with_the_action_plugin(client: Client) -> None:
    tel, act = client.plugin(Telemetry, 2), client.plugin(Action, 2)
    wait_for(tel.armed, lambda a: a is False, what="armed before")
    act.arm()
    assert wait_for(tel.armed, bool, what="armed after arm()")
    act.disarm()  # on the ground: allowed
    wait_for(tel.armed, lambda a: a is False, what="armed after disarm()")


def test_disarm_in_flight_is_denied(client: Client) -> None:
    tel, act = client.plugin(Telemetry, 1), client.plugin(Action, 1)
    with pytest.raises(ActionError) as err:
        act.disarm()
    assert err.value.result == ActionResult.COMMAND_DENIED
    time.sleep(1.2)  # a heartbeat later, still armed and flying
    assert tel.armed() and tel.in_air()


def test_hold_and_return_to_launch_with_the_action_plugin(client: Client) -> None:
    """MAVSDK sends these as DO_SET_MODE in PX4's layout (AUTO + sub mode), which the autopilot
    maps to LOITER and RTL. (Runs after the arming test: RTL is not an armable mode.)"""
    act = client.plugin(Action, 2)
    act.hold()
    act.return_to_launch()
    # Telemetry.flight_mode() cannot show the mode (it decodes custom_mode as PX4's; see
    # docs/compatibility.md), but the refused arm does.
    with pytest.raises(ActionError) as err:
        act.arm()  # "PreArm: mode RTL is not armable": proof that the mode changed
    assert err.value.result == ActionResult.COMMAND_DENIED
