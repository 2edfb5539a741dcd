"""The planner's obstacles for the tube MPC's keep-out rows (autopilot/dmpc/planner.py).

The MPC side (the rows, the lazy re-solve, its fallback) is in test_dmpc_mpc.py.
"""

from __future__ import annotations

import math

import numpy as np

from autopilot.dmpc.planner import DmpcPlanner
from autopilot.dmpc.reference import obstacle_centre
from autopilot.msg.dmpc import Obstacle

X0 = np.array([0.0, 35.0, 0.0, 0.0])  # at the origin, north at 35 m/s


def test_the_plan_keeps_out_of_the_obstacles_it_can_reach_grown_as_layer_1_grows_them():
    p = DmpcPlanner(0, {}, X0)
    near = Obstacle(0, (1200.0, 100.0), 300.0)
    far = Obstacle(1, (9000.0, 0.0), 300.0)
    # 3 km away but coming at 60 m/s: 1.2 km nearer by the horizon's end.
    fast = Obstacle(2, (3000.0, 0.0), 300.0, time_s=0.0, velocity_ne_m_s=(-60.0, 0.0))
    bad = Obstacle(3, (math.nan, 0.0), 300.0)
    got = p.keep_out(10.0, X0, [near, far, fast, bad])
    assert [k.radius_m for k in got] == [300.0 + p.wcfg.r_uav_m + p.delta_m] * 2
    assert got[0].centre_ne_m == (1200.0, 100.0) and got[0].velocity_ne_m_s == (0.0, 0.0)
    # The moving one is given where it is at the step's time (10 s after its time_s).
    assert got[1].centre_ne_m == (2400.0, 0.0) and got[1].velocity_ne_m_s == (-60.0, 0.0)
    assert p.keep_out(10.0, np.full(4, math.nan), [near]) == []


def test_a_tracked_obstacle_is_kept_out_of_along_its_track():
    p = DmpcPlanner(0, {}, X0)
    ob = Obstacle(0, (800.0, -400.0), 100.0, track_ne_m=((800.0, 400.0), (0.0, 400.0)),
                  track_speed_m_s=40.0)
    (k,) = p.keep_out(5.0, X0, [ob])
    assert k.track_ne_m is not None and k.track_ne_m.shape == (p.N + 1, 2)
    for j in (0, 7, p.N):
        assert np.allclose(k.track_ne_m[j], obstacle_centre(ob, 5.0 + j * p.tau))
    assert np.allclose(k.centres(p.N, p.tau), k.track_ne_m)
