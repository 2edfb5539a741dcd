"""The fault schedule itself: ``[[faults]]`` validation, and the world's hook acting on a real
JSBSim fleet and its sensor models (no processes; the process faults are in test_chaos.py)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from autopilot.errors import ConfigError
from autopilot.geo import GeoOrigin
from autopilot.params import ParamStore
from autopilot.scenario import FaultSpec, loads
from sim.airframe import InitialCondition, WindConfig
from sim.faults import WorldFaults
from sim.world import PARAMS, Fleet
from tests.unit.test_scenario import MIN as ONE

# The minimal scenario of test_scenario.py with a second aircraft.
MIN = ONE.replace("[stop]", "[[uav]]\nposition_ne_m = [0.0, 200.0]\n[stop]")


def test_faults_are_read_sorted_by_time_with_defaults():
    sc = loads(MIN + """
[[faults]]
time_s = 20.0
kind = "kill_router"
duration_s = 3.0
[[faults]]
time_s = 5.0
kind = "gust"
aircraft = 1
duration_s = 2.0
magnitude = 9.0
""")
    assert sc.faults == (FaultSpec(5.0, "gust", 1, 2.0, 9.0),
                         FaultSpec(20.0, "kill_router", 0, 3.0))


@pytest.mark.parametrize("table, message", [
    ('time_s = 1.0\nkind = "gps"', r"faults\[0\].kind: 'gps' is not one of gps_loss"),
    ('kind = "gps_loss"\nduration_s = 3.0', r"faults\[0\].time_s: missing"),
    ('time_s = 1.0\nkind = "gps_loss"', r"faults\[0\].duration_s: gps_loss needs a duration > 0"),
    ('time_s = 1.0\nkind = "gust"\naircraft = 2\nduration_s = 1.0',
     r"faults\[0\].aircraft: 2 is outside \[0, 1\]"),
    ('time_s = 1.0\nkind = "link_cut"\nduration_s = 1.0',
     r"faults\[0\].peer: link_cut needs another aircraft than 0, got -1"),
    ('time_s = 1.0\nkind = "imu_bias"\nmagnitud = 1.0', r"faults\[0\].magnitud: unknown key"),
    ('time_s = -1.0\nkind = "imu_bias"', r"faults\[0\].time_s: -1.0 is outside"),
])
def test_bad_faults_name_the_key_and_the_value(table, message):
    with pytest.raises(ConfigError, match=message):
        loads(MIN + "[[faults]]\n" + table + "\n")


@pytest.fixture
def fleet():
    f = Fleet(GeoOrigin(41.0, 14.0, 50.0), [InitialCondition((0.0, 0.0, -300.0), 0.0, 30.0),
                                             InitialCondition((0.0, 300.0, -300.0), 0.0, 30.0)],
              WindConfig(), seed=1, params=ParamStore(PARAMS))
    yield f
    f.close()


def _fly(fleet: Fleet, faults: WorldFaults, seconds: float):
    """Step the fleet with the fault hook; per step: time, [(imu, gps, truth)] of each airframe."""
    out = []
    for _ in range(round(seconds * fleet.rate_hz)):
        t = fleet.time_us / 1e6
        faults.apply(t, fleet.airframes, fleet.sensors)
        sensed = fleet.sense()
        out.append((t, sensed, list(fleet.truths)))
        fleet.advance([None] * len(fleet.airframes))
    return out


def test_gps_loss_stops_fixes_for_its_window_only_on_its_aircraft(fleet):
    wf = WorldFaults([FaultSpec(0.5, "gps_loss", 1, 1.0)])
    run = _fly(fleet, wf, 2.5)
    fixes = {i: [t for t, s, _ in run if s[i][1] is not None] for i in (0, 1)}
    assert not [t for t in fixes[1] if 0.5 <= t < 1.5]
    assert [t for t in fixes[1] if t >= 1.7], "GPS came back after the window"
    assert [t for t in fixes[0] if 0.5 <= t < 1.5], "the other aircraft kept its GPS"
    assert [(e["event"], e["time_s"]) for e in wf.log] == [("start", 0.5), ("end", 1.5)]


def test_imu_bias_jump_shifts_the_gyro_by_the_magnitude(fleet):
    deg_s = 2.0
    wf = WorldFaults([FaultSpec(1.0, "imu_bias", 0, 0.0, deg_s)])
    run = _fly(fleet, wf, 2.0)
    gyro = np.array([s[0][0].gyro_body_rad_s for _, s, _ in run])
    true_rate = np.array([tr[0].rates_body_rad_s for _, _, tr in run])
    t = np.array([t for t, _, _ in run])
    err = gyro - true_rate
    jump = err[t >= 1.0].mean(axis=0) - err[t < 1.0].mean(axis=0)
    assert np.allclose(jump, math.radians(deg_s), atol=math.radians(0.2)), np.degrees(jump)


def test_gust_adds_to_the_wind_of_its_aircraft_for_its_window(fleet):
    wf = WorldFaults([FaultSpec(0.5, "gust", 0, 1.0, 12.0)])
    run = _fly(fleet, wf, 2.0)
    east = {i: [(t, tr[i].wind_ned_m_s[1]) for t, _, tr in run] for i in (0, 1)}
    during = [w for t, w in east[0] if 0.6 <= t < 1.5]
    after = [w for t, w in east[0] if t >= 1.6]
    assert min(during) == pytest.approx(12.0, abs=0.01) and max(during) == pytest.approx(12.0)
    assert max(abs(w) for w in after) < 0.01
    assert max(abs(w) for _, w in east[1]) < 0.01


def test_chaos_appends_a_faults_file_and_refuses_other_tables(tmp_path):
    from gcs.chaos import merge_faults

    root = Path(__file__).parents[2]
    good = merge_faults(str(root / "scenarios" / "short.toml"),
                        str(Path(__file__).parent / "sensor_faults.toml"), tmp_path / "a.toml")
    assert [f.kind for f in loads(good.read_text()).faults] == ["gps_loss", "imu_bias", "gust"]
    bad = tmp_path / "bad.toml"
    bad.write_text('[[faults]]\ntime_s = 1.0\nkind = "gust"\nduration_s = 1.0\n[stop]\n')
    want = r"bad.toml: want only \[\[faults\]\] tables, got \[stop\]"
    with pytest.raises(ConfigError, match=want):
        merge_faults(str(root / "scenarios" / "short.toml"), str(bad), tmp_path / "b.toml")
