"""The report on a synthetic recording whose answers are known in closed form.

Two aircraft fly straight north at 30 m/s, sampled at 1 Hz for 100 s of sim time, recorded through
the real :class:`gcs.recorder.Recorder` (MAVLink truth frames, Zenoh-shaped DMPC statuses and plans
fed in-process), then reported. The tracks were built so that every summary number has a value
worked out by hand below; lat/lon quantisation (1e-7 deg, about 1 cm) sets the tolerance.
"""

from __future__ import annotations

import json
import math
import warnings
from pathlib import Path

import pytest

from autopilot.mavlink.telemetry import FrameEncoder
from autopilot.msg import wire
from autopilot.msg.dmpc import DmpcStatus, NeighbourPlan
from autopilot.scenario import loads
from gcs.recorder import Recorder
from gcs.report import report

TOML = """
name = "synthetic"
seed = 7
[origin]
lat_deg = 41.10
lon_deg = 14.20
alt_m = 50.0
[[obstacles]]
id = 0
centre_ne_m = [1500.0, 10.0]
radius_m = 20.0
[goal]
ne_m = [3010.0, 0.0]
radius_m = 150.0
[[uav]]
id = 0
position_ne_m = [0.0, 0.0]
[[uav]]
id = 1
position_ne_m = [-100.0, 40.0]
[formation]
leader = 0
frame = "leader_course"
[[formation.slot]]
uav = 1
l_m = 100.0
alpha_deg = 180.0
[stop]
max_time_s = 200.0
"""
R = 2.0  # both aircraft publish radius_m = 2 in their NeighbourPlan
T = range(0, 101)


def leader(t: int) -> tuple[float, float]:
    return (30.0 * t, 0.0)


def follower(t: int) -> tuple[float, float]:
    if t == 70:
        return (30.0 * t - 3.0, 0.0)  # 3 m behind the leader: a separation violation
    return (30.0 * t - 100.0, 40.0 if t < 50 else 5.0)  # 40 m off its slot, then 5 m


def truth_frame(enc: FrameEncoder, sc, pos: tuple[float, float], t: int) -> bytes:
    """The world's HIL_STATE_QUATERNION of an aircraft at ``pos`` (north, east), 300 m up,
    level and flying north at 30 m/s, at ``t`` s."""
    lat, lon, alt = sc.origin.to_geodetic(pos[0], pos[1], -300.0)
    return enc.build(
        "HIL_STATE_QUATERNION", time_usec=t * 1_000_000,
        attitude_quaternion=[1.0, 0.0, 0.0, 0.0], rollspeed=0.0, pitchspeed=0.0,
        yawspeed=0.0, lat=round(lat * 1e7), lon=round(lon * 1e7), alt=round(alt * 1000),
        vx=3000, vy=0, vz=0, ind_airspeed=3000, true_airspeed=3000, xacc=0, yacc=0,
        zacc=-1000)


@pytest.fixture(scope="module")
def summary(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("report")
    sc = loads(TOML, "synthetic.toml")
    rec = Recorder(tmp / "syn.mcap", sc, ("127.0.0.1", 0))
    enc = [FrameEncoder(1, 51), FrameEncoder(2, 51)]
    wall = 1_700_000_000_000_000_000
    for t in T:
        for u, pos in enumerate((leader(t), follower(t))):
            rec.on_datagram(truth_frame(enc[u], sc, pos, t), wall + t * 500_000_000)
        if t % 2 == 0:  # DMPC steps every 2 s: reference 5 m (leader) and 1 m (follower) off
            for u, pos, off, step, fb in ((0, leader(t), (3.0, 4.0), 0.010, t // 50),
                                          (1, follower(t), (0.0, 1.0), 0.020, min(1, t // 90))):
                ref = (pos[0] + off[0], pos[1] + off[1])
                st = DmpcStatus(u, float(t), pos, (30.0, 0.0), ref, ref, (ref,), (0.0, 0.0), 1.0,
                                2.0, "optimal", "optimal", 0.001, 0.002, step, fb, 1, 0, 0.0)
                rec.on_zenoh(f"aeroswarm/s/uav/{u}/dmpc", wire.encode(st), wall)
    for u in (0, 1):
        plan = NeighbourPlan(u, 0.0, (0.0, 0.0), (30.0, 0.0), (0.0, 0.0), 0.0, (30.0, 0.0),
                             1.0, R)
        rec.on_zenoh(f"aeroswarm/s/uav/{u}/plan", wire.encode(plan), wall)
    stats = rec.finish()
    s = report(rec.out_path, tmp / "out", sc, wall_time_s=50.0)
    s["_stats"] = stats
    s["_dir"] = tmp / "out"
    return s


def test_keys_and_counts(summary):
    for k in ("scenario", "seed", "uavs", "sim_time_s", "wall_time_s", "real_time_factor",
              "min_obstacle_clearance_m", "min_separation_m", "obstacle_violations",
              "separation_violations", "goal_reached", "time_to_goal_s", "formation_error_m",
              "tracking_error_m", "dmpc_step_ms", "dmpc_fallbacks", "mavlink_frames",
              "mcap_messages"):
        assert k in summary, k
    assert summary["scenario"] == "synthetic" and summary["seed"] == 7 and summary["uavs"] == 2
    assert summary["sim_time_s"] == 100.0 and summary["real_time_factor"] == pytest.approx(2.0)
    assert summary["mavlink_frames"] == 2 * len(T)
    assert summary["mcap_messages"] == summary["_stats"]["mcap_messages"]
    assert summary["uav_radius_m"] == {"0": R, "1": R}
    saved = json.loads((summary["_dir"] / "summary.json").read_text())
    assert saved["min_separation_m"] == summary["min_separation_m"]
    for name in summary["figures"]:
        assert (summary["_dir"] / name).stat().st_size > 10_000


def test_obstacle_clearance_and_violations(summary):
    # Leader at t=50 passes (1500, 0): 10 m from the centre -> 10 - 20 - 2 = -12 (the minimum).
    # Follower (t, 5 m east): t=53 at (1490, 5), t=54 at (1520, 5) inside; t=52, 55 outside.
    assert summary["min_obstacle_clearance_m"] == pytest.approx(10.0 - 20.0 - R, abs=0.03)
    assert summary["obstacle_violations"] == 3
    inside = [math.hypot(10.0, 5.0) - 22.0, math.hypot(20.0, 5.0) - 22.0]
    assert all(v < 0 for v in inside)


def test_separation(summary):
    # Only t=70 closes to 3 m: 3 - 2 - 2 = -1; otherwise >= |(100, 5)| - 4.
    assert summary["min_separation_m"] == pytest.approx(3.0 - 2 * R, abs=0.03)
    assert summary["separation_violations"] == 1


def test_goal(summary):
    # 3010 - 30 t <= 150 first at t = 96.
    assert summary["goal_reached"] is True and summary["time_to_goal_s"] == 96.0


def test_formation_error(summary):
    fe = summary["formation_error_m"]["1"]
    # Slot point: 100 m behind the leader (alpha 180 in its course frame, course north).
    # E = 40 before t=50, 5 after, 97 at t=70; assembled at t=50 (first E < 10 = 10% of l).
    assert fe["assembled"] is True and fe["assembly_time_s"] == 50.0
    assert fe["final"] == pytest.approx(5.0, abs=0.03)
    assert fe["max"] == pytest.approx(97.0, abs=0.03)
    assert fe["mean"] == pytest.approx((50 * 5.0 + 97.0) / 51, abs=0.03)


def test_tracking_and_dmpc_numbers(summary):
    te = summary["tracking_error_m"]
    # 51 leader steps 5 m off, 51 follower steps 1 m off: median (1+5)/2, p95 5, max 5.
    assert te["p50"] == pytest.approx(3.0, abs=0.03)
    assert te["p95"] == pytest.approx(5.0, abs=0.03)
    assert te["max"] == pytest.approx(5.0, abs=0.03)
    assert summary["tracking_error_by_uav_m"]["1"]["max"] == pytest.approx(1.0, abs=0.03)
    ms = summary["dmpc_step_ms"]
    assert ms["p50"] == pytest.approx(15.0) and ms["max"] == pytest.approx(20.0)
    assert ms["p99"] == pytest.approx(20.0)
    assert summary["dmpc_fallbacks"] == 2 + 1


def test_formation_error_after_the_whole_formation_assembled(summary):
    fe = summary["formation_error_m"]["1"]
    # One follower: the V is formed when it re-forms after the obstacle. It is last within
    # CLEAR_M = 300 m of the zone's edge (centre 1500 N 10 E, radius 20) to t = 63, and
    # re-forms there at once (E = 5). The window runs to the goal at t = 96 (34 samples) and
    # takes in the 97 m of t = 70.
    win = fe["after_formation"]
    assert win["from_s"] == fe["reassembled_s"] == 63.0
    assert win["max"] == pytest.approx(97.0, abs=0.03)
    assert win["max_over_l"] == pytest.approx(0.97, abs=0.001)
    assert win["mean"] == pytest.approx((33 * 5.0 + 97.0) / 34, abs=0.03)


SOLO = """
name = "solo"
[origin]
lat_deg = 41.10
lon_deg = 14.20
alt_m = 50.0
[goal]
ne_m = [3010.0, 0.0]
[[uav]]
id = 0
position_ne_m = [0.0, 0.0]
[stop]
max_time_s = 200.0
"""


def test_figures_of_a_run_without_obstacles_neighbours_or_formation(tmp_path):
    # Fig. 8's two panels and Fig. 9 have nothing to plot: no legend, no warning, still drawn.
    sc = loads(SOLO, "solo.toml")
    rec = Recorder(tmp_path / "solo.mcap", sc, ("127.0.0.1", 0))
    enc = FrameEncoder(1, 51)
    for t in T:
        rec.on_datagram(truth_frame(enc, sc, leader(t), t),
                        1_700_000_000_000_000_000 + t * 500_000_000)
    rec.finish()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        s = report(rec.out_path, tmp_path / "out", sc, wall_time_s=10.0)
    assert s["min_separation_m"] is None
    assert sorted(Path(f).name for f in s["figures"]) == [
        "fig6_reference_trajectories.png", "fig7_actual_trajectories.png",
        "fig8_distances.png", "fig9_formation_error.png"]
