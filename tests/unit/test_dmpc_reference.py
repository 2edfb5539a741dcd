"""Layer 1 of the DMPC: geometry of (5)-(7) and B, and the reference step (1)-(4), (21)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from autopilot.dmpc import geometry as geo
from autopilot.dmpc.reference import (
    PARAMS,
    WaypointConfig,
    WaypointGenerator,
    WaypointInput,
    WaypointStatus,
    formation_error,
    formation_point,
    neighbour_radius,
    obstacle_centre,
    paper_formation,
    waypoint_step,
)
from autopilot.msg.dmpc import Formation, FormationSlot, NeighbourPlan, Obstacle

TAU = 1.0
DELTA = 10.0
CFG = WaypointConfig(tau_s=TAU, delta_m=DELTA)


def plan(uav_id: int, point, step=(0.0, 0.0), point_time_s: float = 0.0) -> NeighbourPlan:
    return NeighbourPlan(uav_id, point_time_s, tuple(point), (0.0, 0.0), tuple(point),
                         point_time_s, tuple(step), DELTA, CFG.r_uav_m)


# --- geometry -------------------------------------------------------------------------------


@pytest.mark.parametrize("r", [3, 4, 8, 16, 33])
def test_polytope_circumscribes_the_circle(r: int) -> None:
    centre, d = np.array([120.0, -40.0]), 75.0
    normals, offsets = geo.circumscribed_polytope(centre, d, r, phase_rad=0.3)
    assert np.allclose(np.linalg.norm(normals, axis=1), 1.0)
    # Every edge line at distance d from the centre, touching the circle at centre + d n_k.
    assert np.allclose(offsets - normals @ centre, d)
    tangent_pts = centre + d * normals
    assert np.allclose(np.einsum("ij,ij->i", normals, tangent_pts), offsets)
    # Every vertex at d / cos(pi / r), on the lines of its two edges and inside all others.
    V = geo.polytope_vertices(centre, d, r, phase_rad=0.3)
    assert np.allclose(np.linalg.norm(V - centre, axis=1), d / math.cos(math.pi / r))
    for k, v in enumerate(V):
        rho = geo.rho(normals, offsets, v)
        assert abs(rho[k]) < 1e-9 and abs(rho[(k + 1) % r]) < 1e-9
        assert np.all(rho <= 1e-9)


def test_rho_sign_follows_eq_6() -> None:
    centre, d = np.zeros(2), 100.0
    normals, offsets = geo.circumscribed_polytope(centre, d, 8)
    # The centre is on the obstacle's side of every edge: rho = -d < 0.
    assert np.allclose(geo.rho(normals, offsets, centre), -d)
    # A point 30 m beyond edge 0 (normal north): rho_0 = +30 (the distance), positive.
    z = np.array([130.0, 0.0])
    r = geo.rho(normals, offsets, z)
    assert math.isclose(r[0], 30.0) and geo.select_edge(normals, offsets, z) == 0
    # Same side as the centre (between the centre and the line): negative.
    assert geo.rho(normals, offsets, np.array([60.0, 0.0]))[0] < 0


@given(st.floats(-math.pi, math.pi), st.floats(108.3, 2000.0))  # outside the polytope
@settings(max_examples=60, deadline=None)
def test_selected_half_plane_excludes_the_disc(bearing: float, rng: float) -> None:
    centre, d = np.array([5.0, 7.0]), 100.0
    z_prev = centre + rng * geo.unit(bearing)
    n, c = geo.avoidance_halfplane(centre, d, 8, z_prev)
    assert float(n @ z_prev) >= c - 1e-9  # the previous point satisfies its own edge
    rs = np.random.default_rng(0)
    pts = centre + rs.uniform(-3 * d, 3 * d, size=(2000, 2))
    ok = pts @ n >= c
    assert np.all(np.linalg.norm(pts[ok] - centre, axis=1) >= d - 1e-9)


def _b_samples(H, h, p, d_max):
    g = np.linspace(-d_max, d_max, 161)
    pts = p + np.stack(np.meshgrid(g, g), axis=-1).reshape(-1, 2)
    return pts[np.all(pts @ H.T <= h + 1e-9, axis=1)]


@pytest.mark.parametrize("theta", [0.0, 1.0, -2.5, math.pi])
@pytest.mark.parametrize("chords", [2, 3, 4, 8])
def test_region_b_points_are_flyable(theta: float, chords: int) -> None:
    p, d_min, d_max, psi = np.array([300.0, -200.0]), 22.0, 46.0, 0.3
    H, h = geo.performance_region(p, theta, d_min, d_max, psi, chords)
    assert H.shape[0] == len(geo.region_labels(chords))
    inside = _b_samples(H, h, p, d_max)
    assert len(inside) > 50
    s = inside - p
    length = np.linalg.norm(s, axis=1)
    turn = np.abs([geo.wrap_pi(geo.heading_of(v) - theta) for v in s])
    assert np.all(length >= d_min - 1e-6) and np.all(length <= d_max + 1e-6)
    assert np.all(turn <= psi + 1e-9)
    V = geo.region_vertices(H, h)
    assert len(V) >= 4
    vl = np.linalg.norm(V - p, axis=1)
    assert np.all(vl >= d_min - 1e-6) and np.all(vl <= d_max + 1e-6)
    # Straight ahead at full speed is a vertex (even chord count): a straight cruise fits.
    assert geo.in_region(H, h, p + d_max * geo.unit(theta))
    # Both turn limits are reached at full speed.
    for sgn in (-1, 1):
        assert geo.in_region(H, h, p + d_max * geo.unit(theta + sgn * psi))


def test_region_b_wide_turn_keeps_stall_bound() -> None:
    # d_min / cos(psi) > d_max: the tangent line cuts off the direction limits; every point
    # still has |s| >= d_min and the reachable turn is arccos(d_min / d_max).
    p, d_min, d_max, psi = np.zeros(2), 30.0, 46.0, 1.2
    H, h = geo.performance_region(p, 0.0, d_min, d_max, psi, 8)
    V = geo.region_vertices(H, h)
    assert np.all(np.linalg.norm(V, axis=1) >= d_min - 1e-6)
    assert max(abs(geo.heading_of(v)) for v in V) <= math.acos(d_min / d_max) + 1e-6
    assert not geo.in_region(H, h, d_max * geo.unit(psi * 0.99))


# --- the reference step --------------------------------------------------------------------


def test_params_are_valid_and_unique() -> None:
    names = [p.name for p in PARAMS]
    assert len(set(names)) == len(names) and all(len(n) <= 16 for n in names)
    cfg = WaypointConfig.from_params({}, tau_s=2.0, tube_extent_m=3.0)
    # The default waypoint solver is the exact planar one (4); 0-3 are DMPC_SOLVER's back ends.
    assert cfg.d_max == 92.0 and cfg.delta_m == 8.0 and cfg.solver == "exact2d"
    assert WaypointConfig.from_params({"DMPC_WP_SOLVER": 3}, 1.0, 0.0).solver == "qpsolvers:proxqp"
    assert WaypointConfig.from_params({"DMPC_WP_SOLVER": 0}, 1.0, 0.0).solver == "daqp"
    with pytest.raises(ValueError):
        WaypointConfig.from_params({"DMPC_GAMMA": 10.0}, tau_s=1.0, tube_extent_m=0.0)


def test_params_do_not_clash_with_the_mpc_layer() -> None:
    from autopilot.dmpc.mpc import ALL_PARAMS

    assert not {p.name for p in PARAMS} & {p.name for p in ALL_PARAMS}


def test_leader_flies_straight_to_goal_at_full_speed() -> None:
    goal = np.array([3000.0, 1600.0])
    heading = geo.heading_of(goal)
    g = WaypointGenerator(CFG, 1, np.zeros(2), heading)
    pts = [g.z_prev.copy()]
    for k in range(60):
        r = g.step(float(k + 1), goal_ne_m=goal)
        assert r.status is WaypointStatus.OPTIMAL
        pts.append(r.point)
    steps = np.diff(np.array(pts), axis=0)[:70]
    assert np.allclose(np.linalg.norm(steps, axis=1), CFG.d_max, atol=1e-6)
    assert np.allclose([geo.heading_of(s) for s in steps], heading, atol=1e-9)


def test_leader_turns_to_goal_within_the_turn_rate() -> None:
    goal = np.array([-3000.0, 1600.0])  # behind on the right: a long turn first
    g = WaypointGenerator(CFG, 1, np.zeros(2), 0.0)
    pts = [g.z_prev.copy(), *(g.step(float(k + 1), goal_ne_m=goal).point for k in range(90))]
    steps = np.diff(np.array(pts), axis=0)
    turns = [abs(geo.wrap_pi(geo.heading_of(b) - geo.heading_of(a)))
             for a, b in zip(steps[:-1], steps[1:], strict=True)]
    assert max(turns) <= CFG.max_turn_rad + 1e-9
    assert np.all(np.linalg.norm(steps, axis=1) >= CFG.d_min - 1e-6)
    assert min(np.linalg.norm(np.array(pts) - goal, axis=1)) < CFG.d_max


@pytest.mark.parametrize("offset", [0.0, 120.0, -350.0])
def test_leader_goes_round_an_obstacle(offset: float) -> None:
    centre = np.array([2000.0, offset])
    obs = [Obstacle(0, tuple(centre), 500.0)]
    g = WaypointGenerator(CFG, 1, np.zeros(2), 0.0)
    goal = np.array([4500.0, 0.0])
    dmin, dgoal = math.inf, math.inf
    for k in range(140):
        r = g.step(float(k + 1), goal_ne_m=goal, obstacles=obs)
        assert np.all(np.isfinite(r.point))
        dmin = min(dmin, float(np.linalg.norm(r.point - centre)))
        dgoal = min(dgoal, float(np.linalg.norm(r.point - goal)))
    assert dmin >= 500.0 + CFG.r_uav_m
    assert dgoal < CFG.d_max  # got past it to the goal
    assert g.fallback_count == 0


def _head_on(lateral: float) -> float:
    a = WaypointGenerator(CFG, 1, np.array([0.0, 0.0]), 0.0)
    b = WaypointGenerator(CFG, 2, np.array([3000.0, lateral]), math.pi)
    pa, pb = a.plan(0.0, 0.0), b.plan(0.0, 0.0)
    dmin = math.inf
    for k in range(90):
        t = float(k + 1)
        ra = a.step(t, goal_ne_m=np.array([4000.0, 0.0]), neighbours=[pb])
        rb = b.step(t, goal_ne_m=np.array([-1000.0, lateral]), neighbours=[pa])
        pa, pb = a.plan(t, t), b.plan(t, t)
        dmin = min(dmin, float(np.linalg.norm(ra.point - rb.point)))
    assert a.z_prev[0] > 3000.0 and b.z_prev[0] < 0.0  # both got through
    return dmin


@pytest.mark.parametrize("lateral", [0.0, 20.0, -60.0])
def test_two_aircraft_head_on_keep_distance(lateral: float) -> None:
    # Eq. (8): points of the same time at least R_i + R_j + delta_i + delta_j apart.
    assert _head_on(lateral) >= 2 * CFG.r_uav_m + 2 * DELTA


def test_follower_converges_to_its_slot_behind_a_straight_leader() -> None:
    form = Formation(1, (FormationSlot(2, 100.0, 135.0),))
    lead = WaypointGenerator(CFG, 1, np.zeros(2), 0.3)
    fol = WaypointGenerator(CFG, 2, np.array([-400.0, 250.0]), 0.0)
    goal = 1e5 * geo.unit(0.3)
    lp = lead.plan(0.0, 0.0)
    errs = []
    for k in range(150):
        t = float(k + 1)
        lr = lead.step(t, goal_ne_m=goal, formation=form)
        fr = fol.step(t, neighbours=[lp], formation=form)
        lp = lead.plan(t, t)
        assert not fr.is_fallback
        course = geo.heading_of(lead.z_prev - lead.z_prev2)
        errs.append(float(formation_error(fr.point, lr.point, 100.0, 135.0,
                                          "leader_course", course)))
    assert errs[0] > 200.0 and max(errs[-20:]) < 1.0


def test_moving_obstacle_is_avoided() -> None:
    # A 150 m zone crossing the track from the east at 15 m/s.
    obs = Obstacle(7, (1500.0, 900.0), 150.0, time_s=0.0, velocity_ne_m_s=(0.0, -15.0))
    g = WaypointGenerator(CFG, 1, np.zeros(2), 0.0)
    dmin = math.inf
    for k in range(100):
        t = float(k + 1)
        r = g.step(t, goal_ne_m=np.array([4000.0, 0.0]), obstacles=[obs])
        dmin = min(dmin, float(np.linalg.norm(r.point - obstacle_centre(obs, t))))
    assert dmin >= 150.0 + CFG.r_uav_m
    assert g.z_prev[0] > 3000.0


def test_obstacle_track_prediction() -> None:
    obs = Obstacle(1, (0.0, 0.0), 10.0, time_s=10.0, track_ne_m=((100.0, 0.0), (100.0, 100.0)),
                   track_speed_m_s=10.0, track_loop=True)
    assert np.allclose(obstacle_centre(obs, 5.0), (0.0, 0.0))
    assert np.allclose(obstacle_centre(obs, 15.0), (50.0, 0.0))
    assert np.allclose(obstacle_centre(obs, 25.0), (100.0, 50.0))
    assert np.allclose(obstacle_centre(obs, 35.0), (100.0, 50.0))  # loop back along the track


def test_stale_neighbour_radius_grows_with_age() -> None:
    fresh = plan(2, (500.0, 0.0), point_time_s=9.0)
    stale = plan(2, (500.0, 0.0), point_time_s=4.0)
    base = 2 * CFG.r_uav_m + 2 * DELTA
    assert math.isclose(neighbour_radius(CFG, fresh, 10.0), base + CFG.v_max_m_s * TAU)
    assert math.isclose(neighbour_radius(CFG, stale, 10.0), base + CFG.v_max_m_s * 6.0)
    # And it is what the step keeps clear of: pulled straight at the neighbour's point, the new
    # point stops at the grown circle (the polytope edge), not at the fresh one.
    for nb, rad in ((fresh, base + 46.0), (stale, base + 276.0)):
        p = np.array([500.0, 0.0]) - (rad / math.cos(math.pi / 8) + 35.0) * geo.unit(0.0)
        inp = WaypointInput(1, 10.0, p, p - np.array([40.0, 0.0]),
                             goal_ne_m=np.array([500.0, 0.0]), neighbours=[nb])
        r = waypoint_step(WaypointConfig(tau_s=TAU, delta_m=DELTA, turn_look=False), inp)
        assert not r.is_fallback
        dist = float(np.linalg.norm(r.point - np.array([500.0, 0.0])))
        assert rad - 1e-6 <= dist <= rad / math.cos(math.pi / CFG.edges_uav) + 1e-6


def _fly_past_a_lost_neighbour(with_current_neighbour: bool) -> tuple[WaypointGenerator, float,
                                                                      list[float]]:
    """Steps a generator north to a goal 4 km away, past a neighbour whose last plan (600 m
    east of the track at half way) went stale at t = 0; optionally with a second neighbour whose
    plan is current every step. Returns the generator, the distance left to the goal and the
    distance of every new point to the lost neighbour's point."""
    gen = WaypointGenerator(WaypointConfig(tau_s=TAU, delta_m=DELTA), 1, np.zeros(2), 0.0)
    lost = plan(2, (2000.0, 600.0), point_time_s=0.0)
    goal = np.array([4000.0, 0.0])
    dists = []
    for k in range(1, 160):
        t_point = k + 20.0
        nbs = [lost]
        if with_current_neighbour:
            nbs.append(plan(3, (-2500.0, -2500.0), point_time_s=t_point - TAU))
        gen.step(t_point, goal_ne_m=goal, neighbours=nbs)
        dists.append(float(np.linalg.norm(gen.z_prev - np.array(lost.planned_point_ne_m))))
        if np.linalg.norm(gen.z_prev - goal) < 50.0:
            break
    return gen, float(np.linalg.norm(gen.z_prev - goal)), dists


def test_lost_neighbour_circle_stops_growing_at_the_stale_cap() -> None:
    lost = plan(2, (2000.0, 600.0), point_time_s=0.0)
    cap = CFG.stale_cap_s
    r_cap = neighbour_radius(CFG, lost, cap)
    # Never smaller than a fresh one or than it was at the cap: more careful, not careless.
    assert r_cap == pytest.approx(neighbour_radius(CFG, lost, CFG.tau_s) + CFG.v_max_m_s * (
        cap - CFG.tau_s))
    assert neighbour_radius(CFG, lost, 500.0, capped=True) == r_cap
    assert neighbour_radius(CFG, lost, 500.0) > 10 * r_cap
    # The others are heard: the lost one's circle is held at r_cap, avoided all the way, and
    # the goal is reached without a fallback.
    gen, left, dists = _fly_past_a_lost_neighbour(with_current_neighbour=True)
    assert left < 50.0 and gen.fallback_count == 0
    assert gen.stale_caps == len(dists)
    assert min(dists) >= r_cap - 1e-6
    # Nobody heard (our own link down): every circle keeps growing; the circle swallows the
    # track, the step falls back and the goal is not reached.
    gen2, left2, _ = _fly_past_a_lost_neighbour(with_current_neighbour=False)
    assert gen2.stale_caps == 0 and gen2.fallback_count > 0 and left2 > 1000.0


def test_far_neighbours_are_cut_off() -> None:
    near = plan(2, (400.0, 300.0))
    far = plan(3, (20000.0, 0.0))
    inp = WaypointInput(1, 1.0, np.zeros(2), np.array([-40.0, 0.0]),
                         goal_ne_m=np.array([2000.0, 0.0]), neighbours=[near, far])
    r = waypoint_step(CFG, inp)
    b_rows = len(geo.region_labels(CFG.chords))
    assert r.n_constraints == b_rows + 1


def test_boxed_in_returns_a_labelled_finite_fallback() -> None:
    ring = [plan(10 + k, 60.0 * geo.unit(2 * math.pi * k / 8)) for k in range(8)]
    inp = WaypointInput(1, 1.0, np.zeros(2), np.array([-40.0, 0.0]),
                         goal_ne_m=np.array([2000.0, 0.0]), neighbours=ring)
    r = waypoint_step(CFG, inp)
    assert r.is_fallback and r.status in (WaypointStatus.FALLBACK_MAX_TURN,
                                          WaypointStatus.FALLBACK_CLEARANCE)
    assert np.all(np.isfinite(r.point))
    step = r.point - inp.z_prev
    assert CFG.d_min - 1e-6 <= np.linalg.norm(step) <= CFG.d_max + 1e-6  # still flyable
    # (1d) from the MPC conflicting with B, a neighbour ahead on the right: the fallback turns
    # left as hard as it may, ignoring Z, clear of the neighbour.
    inp2 = WaypointInput(1, 1.0, np.zeros(2), np.array([-40.0, 0.0]),
                          goal_ne_m=np.array([2000.0, 0.0]),
                          neighbours=[plan(2, (150.0, 60.0))],
                          region_z=(np.array([[1.0, 0.0]]), np.array([-100.0])))
    r2 = waypoint_step(CFG, inp2)
    # The QP without (1d) (the safety rows kept) comes before the fallbacks.
    assert r2.status is WaypointStatus.RELAXED_MPC_SET
    assert np.linalg.norm(r2.point - np.array([150.0, 60.0])) >= neighbour_radius(
        CFG, inp2.neighbours[0], inp2.point_time_s) - 1e-6
    assert CFG.d_min - 1e-6 <= np.linalg.norm(r2.point) <= CFG.d_max + 1e-6
    # The fallback itself (no target: no QP) still turns left as hard as it may, away from it.
    r3 = waypoint_step(CFG, WaypointInput(1, 1.0, np.zeros(2), np.array([-40.0, 0.0]),
                                          neighbours=[plan(2, (150.0, 60.0))]))
    assert r3.status is WaypointStatus.FALLBACK_MAX_TURN
    assert math.isclose(geo.heading_of(r3.point), -CFG.max_turn_rad, rel_tol=1e-6)


@pytest.mark.parametrize("where", ["goal", "z_prev2", "z_prev", "neighbour", "obstacle", "time"])
def test_nan_input_never_gives_nan(where: str) -> None:
    nan = float("nan")
    z_prev, z_prev2 = np.array([0.0, 0.0]), np.array([-40.0, 0.0])
    goal = np.array([2000.0, 0.0])
    nbs = [plan(2, (300.0, 300.0))]
    obs = [Obstacle(0, (900.0, 0.0), 100.0)]
    t = nan if where == "time" else 1.0
    if where == "goal":
        goal = np.array([nan, 0.0])
    elif where == "z_prev2":
        z_prev2 = np.array([nan, nan])
    elif where == "z_prev":
        z_prev = np.array([nan, 1.0])
    elif where == "time":
        pass
    elif where == "neighbour":
        nbs = [plan(2, (nan, 300.0))]
    else:
        obs = [Obstacle(0, (900.0, nan), 100.0)]
    r = waypoint_step(CFG, WaypointInput(1, t, z_prev, z_prev2, goal, nbs, obs))
    assert np.all(np.isfinite(r.point)) and np.all(np.isfinite(r.target))
    if where in ("goal", "z_prev"):
        assert r.is_fallback
    if where in ("neighbour", "obstacle", "time"):
        assert r.notes


def test_leader_keeps_formation_points_out_of_obstacles() -> None:
    # Follower slot 300 m to the right: flying past an obstacle 400 m right of the track would
    # put the follower's slot inside it; (1e) keeps the leader far enough left.
    form = Formation(1, (FormationSlot(2, 300.0, 90.0),), "inertial")
    centre = np.array([1500.0, 400.0])
    obs = [Obstacle(0, tuple(centre), 150.0)]
    g = WaypointGenerator(CFG, 1, np.zeros(2), 0.0)
    dmin = math.inf
    for k in range(70):
        r = g.step(float(k + 1), goal_ne_m=np.array([4000.0, 0.0]), obstacles=obs,
                   formation=form)
        assert r.status in (WaypointStatus.OPTIMAL, WaypointStatus.RELAXED_TURN_LOOK)
        fp = formation_point(r.point, 300.0, 90.0, "inertial")
        dmin = min(dmin, float(np.linalg.norm(fp - centre)))
    assert dmin >= 150.0 + CFG.r_uav_m


def test_region_z_is_respected() -> None:
    # (1d): a corridor y <= 5 m passed by the caller.
    Hz, hz = np.array([[0.0, 1.0]]), np.array([5.0])
    inp = WaypointInput(1, 1.0, np.zeros(2), np.array([-40.0, 0.0]),
                         goal_ne_m=np.array([1000.0, 1000.0]), region_z=(Hz, hz))
    r = waypoint_step(CFG, inp)
    assert r.point[1] <= 5.0 + 1e-6 and "1d:0" in r.active


def test_proxsuite_agrees_with_daqp() -> None:
    cfg = WaypointConfig(tau_s=TAU, delta_m=DELTA, solver="proxsuite")
    inp = WaypointInput(1, 1.0, np.zeros(2), np.array([-40.0, 5.0]),
                         goal_ne_m=np.array([500.0, 900.0]), neighbours=[plan(2, (150.0, 90.0))])
    a, b = waypoint_step(CFG, inp), waypoint_step(cfg, inp)
    assert a.status is b.status and np.allclose(a.point, b.point, atol=1e-3)


def test_formation_error_index() -> None:
    zl = np.array([[0.0, 0.0], [100.0, 0.0]])
    course = np.array([0.0, math.pi / 2])
    slot_pts = formation_point(zl, 100.0, 180.0, "leader_course", course)
    assert np.allclose(slot_pts, [[-100.0, 0.0], [100.0, -100.0]])
    assert np.allclose(formation_error(slot_pts, zl, 100.0, 180.0, "leader_course", course), 0.0)
    # Inertial (the paper): the angle ignores the course.
    assert np.isclose(formation_error(np.array([-100.0, 0.0]), np.zeros(2), 100.0, 180.0,
                                      "inertial", 1.0), 0.0)
    f = paper_formation()
    assert [(s.l_m, s.alpha_deg) for s in f.slots] == [
        (100.0, 135.0), (200.0, 135.0), (100.0, -135.0), (200.0, -135.0)]


# --- fallbacks between an obstacle and a neighbour (point-mass swarm findings) ------------------


def test_boxed_fallback_gives_up_neighbour_margin_before_obstacle_margin() -> None:
    """B lies inside a neighbour's circle (8) and partly inside an obstacle's (5): the fallback
    keeps out of the obstacle's full circle and gives up the neighbour's travel margin instead
    (never below R_i + R_j). The old max-min split the difference and planned into the zone."""
    ob = Obstacle(0, (30.0, 320.0), 305.0)
    nb = plan(2, (30.0, -60.0))
    inp = WaypointInput(1, 1.0, np.zeros(2), np.array([-30.0, 0.0]),
                        goal_ne_m=np.array([3000.0, 0.0]), neighbours=[nb], obstacles=[ob])
    r = waypoint_step(CFG, inp)
    assert r.is_fallback
    full = ob.radius_m + CFG.r_uav_m + CFG.delta_m
    assert np.linalg.norm(r.point - np.array(ob.centre_ne_m)) >= full - 1e-6
    assert np.linalg.norm(r.point - np.array(nb.planned_point_ne_m)) >= 2 * CFG.r_uav_m
    step = r.point - inp.z_prev
    assert CFG.d_min - 1e-6 <= np.linalg.norm(step) <= CFG.d_max + 1e-6


@given(st.floats(-400.0, 400.0), st.floats(100.0, 500.0), st.floats(-200.0, 200.0),
       st.floats(-200.0, 200.0))
@settings(max_examples=200, deadline=None, derandomize=True)
def test_fallback_never_inside_an_obstacle_when_b_has_a_point_outside(
        cross: float, r_obs: float, nx: float, ny: float) -> None:
    """Whatever the neighbours, a step's point is outside every R_obs + R_i when some point of B
    is (checked on a fine sample of B)."""
    ob = Obstacle(0, (r_obs + 40.0, cross), r_obs)
    nbs = [plan(2, (nx, ny)), plan(3, (40.0, 0.0))]
    inp = WaypointInput(1, 1.0, np.zeros(2), np.array([-30.0, 0.0]),
                        goal_ne_m=np.array([3000.0, cross]), neighbours=nbs, obstacles=[ob])
    r = waypoint_step(CFG, inp)
    core = ob.radius_m + CFG.r_uav_m
    H, h = geo.performance_region(np.zeros(2), 0.0, CFG.d_min, CFG.d_max, CFG.max_turn_rad,
                                  CFG.chords)
    S = _b_samples(H, h, np.zeros(2), CFG.d_max)
    some_outside = bool(np.any(np.linalg.norm(S - np.array(ob.centre_ne_m), axis=1) >= core))
    if some_outside:
        assert np.linalg.norm(r.point - np.array(ob.centre_ne_m)) >= core - 1e-6, r.status


def test_region_z_limits_the_look_ahead_turn() -> None:
    """(1d) bounding the reference acceleration makes the turn the look-ahead counts on smaller
    than B's: the obstacle is then avoided earlier, and without any fallback."""
    from autopilot.dmpc.mpc import ALL_PARAMS as MPCP
    from autopilot.dmpc.mpc import DMPCConfig, TubeMPC

    mpc = TubeMPC(DMPCConfig.from_params({p.name: p.default for p in MPCP}))
    cfg = WaypointConfig(tau_s=TAU, delta_m=DELTA)
    gen = WaypointGenerator(cfg, 0, np.zeros(2), 0.0)
    gen.z_prev2 = np.array([-30.0, 0.0])
    ob = Obstacle(0, (900.0, 150.0), 300.0)
    worst = math.inf
    for k in range(60):
        region = mpc.reference_point_set(gen.z_prev, gen.z_prev2)
        r = gen.step(float(k), goal_ne_m=np.array([3000.0, 0.0]), obstacles=[ob],
                     region_z=region)
        assert not r.is_fallback, (k, r.status)
        worst = min(worst, float(np.linalg.norm(r.point - np.array(ob.centre_ne_m))))
    assert worst >= ob.radius_m + cfg.r_uav_m + cfg.delta_m - 1e-6


def test_edge_selection_is_the_argmax_of_rho_6_on_random_geometry() -> None:
    # geometry.avoidance_edge checks only the normal nearest the direction from the centre and
    # its two neighbours (rho is a cosine in the edge index): it must agree with the full
    # argmax of (6) over every edge.
    rng = np.random.default_rng(5)
    for _ in range(5000):
        edges = int(rng.integers(3, 40))
        phase = float(rng.uniform(-3.0, 3.0)) if rng.random() < 0.3 else 0.0
        c = rng.normal(0.0, 500.0, 2)
        z = rng.normal(0.0, 500.0, 2) if rng.random() < 0.95 else c.copy()
        d = float(rng.uniform(1.0, 600.0))
        n, cc = geo.avoidance_halfplane(c, d, edges, z, phase)
        normals, offsets = geo.circumscribed_polytope(c, d, edges, phase)
        rho = geo.rho(normals, offsets, z)
        k = [i for i in range(edges) if np.allclose(normals[i], n)][0]
        assert rho[k] >= rho.max() - 1e-9 * (1.0 + abs(rho.max()))
        assert cc == pytest.approx(offsets[k], rel=1e-12, abs=1e-9)


def test_plain_float_twins_equal_their_array_forms() -> None:
    # The hot path's scalar forms must stay the same formulas as the array forms they copy.
    from autopilot.dmpc.reference import _turn_margin, _turn_margins, formation_point_xy

    rng = np.random.default_rng(9)
    for _ in range(500):
        a = float(rng.uniform(-math.pi, math.pi))
        n = np.array([math.cos(a), math.sin(a)])
        lo = float(rng.uniform(-4.0, 4.0))
        hi = lo + float(rng.uniform(0.0, 0.5))
        r = float(rng.uniform(0.0, 900.0))
        want = float(_turn_margins(n, np.array([lo]), np.array([hi]), r)[0])
        assert _turn_margin(float(n[0]), float(n[1]), lo, hi, r) == pytest.approx(
            want, rel=1e-12, abs=1e-9)
        z = rng.normal(0.0, 1000.0, 2)
        l_m, alpha, course = float(rng.uniform(50, 300)), float(rng.uniform(-180, 180)), a
        for frame in ("leader_course", "inertial"):
            fx, fy = formation_point_xy(float(z[0]), float(z[1]), l_m, alpha, frame, course)
            assert np.allclose([fx, fy], formation_point(z, l_m, alpha, frame, course),
                               rtol=1e-12, atol=1e-9)
