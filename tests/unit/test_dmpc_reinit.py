"""Re-initialising a planner's window mid-flight (DmpcPlanner.reinitialise), on the pure planner
and the point-mass swarm (autopilot/dmpc/pointmass.py): a follower whose companion restarted
while its aircraft loitered, facing away from its slot."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from autopilot.dmpc.planner import DmpcPlanner
from autopilot.dmpc.pointmass import SwarmScenario, make_planners, simulate
from autopilot.dmpc.reference import WaypointConfig, leader_wait_step
from autopilot.msg.dmpc import Formation, FormationSlot, NeighbourPlan, Obstacle

FORM = Formation(0, (FormationSlot(1, 100.0, 135.0),), "leader_course")
LEADER = (0.0, 35.0, 0.0, 0.0)
# 570 m from its slot (behind-right of the leader), flying south-south-east: away from it.
AWAY = (-400.0, -30.0, 400.0, 10.0)


def _scenario(follower: tuple[float, float, float, float]) -> SwarmScenario:
    return SwarmScenario(starts=(LEADER, follower), goal_ne_m=(9000.0, 0.0), formation=FORM,
                         steps=150, disturbance="uniform", seed=4)


def _restart(pl: list[DmpcPlanner], follower: tuple[float, float, float, float]) -> None:
    """What the companion does at its first GUIDED step after a start mid-flight."""
    lead = pl[0].gen.plan(-1.0, 19.0, np.array([LEADER[0], LEADER[2]]),
                          np.array([LEADER[1], LEADER[3]]))
    target = pl[1].target(None, [lead], FORM)
    assert target is not None
    assert pl[1].reinitialise(follower, target)


def _heading(d: np.ndarray) -> float:
    return math.atan2(float(d[1]), float(d[0]))


def test_reinitialised_window_turns_towards_the_slot_within_b() -> None:
    pl = make_planners(_scenario(AWAY))
    p = pl[1]
    _restart(pl, AWAY)
    w = np.array(p.window)
    assert w.shape == (p.N, 2)
    assert np.allclose(w[0], [AWAY[0], AWAY[2]])  # starts at the aircraft
    steps = np.diff(w, axis=0)
    lengths = np.hypot(steps[:, 0], steps[:, 1])
    cfg = p.wcfg
    # B (1c): step length within [d_min, d_max], heading change within the turn limit.
    assert np.all(lengths >= cfg.d_min - 1e-9) and np.all(lengths <= cfg.d_max + 1e-9), lengths
    turns = [abs(math.remainder(_heading(b) - _heading(a), math.tau))
             for a, b in zip(steps[:-1], steps[1:], strict=True)]
    assert max(turns) <= cfg.max_turn_rad + 1e-9, max(turns)
    # ... and the second difference (the reference's acceleration) within the input bound.
    acc = np.hypot(*np.diff(w, 2, axis=0).T) / p.tau ** 2
    assert np.all(acc <= p.cfg.a_max + 1e-9), acc.max()
    # The first step is along the aircraft's own velocity, the window then turns at the rate.
    assert abs(math.remainder(_heading(steps[0]) - math.atan2(AWAY[3], AWAY[1]), math.tau)) \
        <= p.turn_per_step_rad(float(lengths[0]) / p.tau) + 1e-9
    assert min(turns[:5]) > 0.5 * p.turn_per_step_rad(35.0)
    # It ends pointing far closer to where the slot will be than it started (~147 deg off).
    slot = np.array([-70.7, 70.7])
    off0 = abs(math.remainder(_heading(slot - w[0]) - _heading(steps[0]), math.tau))
    off1 = abs(math.remainder(_heading(slot + 35.0 * p.N * np.array([1.0, 0.0]) - w[-1])
                              - _heading(steps[-1]), math.tau))
    assert off0 > math.radians(120.0) and off1 < off0 - math.radians(60.0), (off0, off1)


def test_restarted_follower_facing_away_closes_on_its_slot() -> None:
    scn = _scenario(AWAY)
    straight = simulate(scn)  # the window a first step makes: straight ahead, away
    pl = make_planners(scn)
    _restart(pl, AWAY)
    turned = simulate(scn, pl)
    e_s, e_t = straight.formation_error_m[:, 1], turned.formation_error_m[:, 1]
    # Straight ahead the error still grows after 150 s (~4 km); turned, it peaks far lower and
    # falls steadily from then on. (The turn is the MPC's: its tightened nominal input bound,
    # ~2.1 m/s^2, is a ~580 m radius at 35 m/s, and the follower closes on its slot at only
    # V_max_tight - V_LEAD, ~3.6 m/s, so the point-mass does not rejoin within 150 s.)
    assert e_t.max() < 0.6 * e_s.max(), (e_t.max(), e_s.max())
    assert e_t[-1] < 0.8 * e_t.max() and e_t[-1] < 0.5 * e_s[-1], (e_t[-1], e_s[-1])
    peak = int(np.argmax(e_t))
    falls = np.diff(e_t[peak::10])  # over 10 s windows (the disturbance jitters single steps)
    assert peak < 60 and np.all(falls < 0.0), (peak, falls)
    # The turn is flyable: at most a couple of MPC fallbacks while it starts, none in layer 1.
    assert turned.waypoint_fallbacks[1] == 0 and turned.mpc_fallbacks[1] <= 3, turned.mpc_fallbacks


def test_far_off_window_is_reinitialised_only_past_the_threshold() -> None:
    # DMPC_REINIT_M off (the default): never; on: once the aircraft is that far from its window.
    scn = _scenario((-150.0, 35.0, 100.0, 0.0))
    pl = make_planners(scn)
    simulate(scn, pl)
    assert [p.reinits for p in pl] == [0, 0]
    p = DmpcPlanner(1, {"DMPC_REINIT_M": 200.0}, (0.0, 35.0, 0.0, 0.0))
    kw = dict(goal_ne_m=(5000.0, 0.0), neighbours=(), obstacles=(), formation=None)
    p.step(0.0, (30.0, 35.0, 0.0, 0.0), **kw)  # 30 m off its window: kept
    assert p.reinits == 0
    far = (40.0, 0.0, -300.0, -30.0)  # 300 m to the west, flying south
    p.step(1.0, far, **kw)
    assert p.reinits == 1
    # The window it stepped on started at the aircraft and turns towards the goal (north).
    assert np.hypot(p.window[0][0] - far[0] - far[1], p.window[0][1] - far[2] - far[3]) < 15.0
    d = p.window[-1] - p.window[-2]
    assert math.cos(_heading(d)) > math.cos(math.pi - 0.5), d


def test_leader_waits_for_a_far_follower_and_not_for_a_lost_one() -> None:
    # Hand-made geometry: the leader's previous point at the origin, course north; follower 1's
    # slot is 100 m behind on the right, (-70.7, 70.7).
    cfg = WaypointConfig(tau_s=1.0, delta_m=10.0, lead_wait_m=100.0)
    d_hi = 35.0
    t_new = 20.0  # the new point's time; the follower's newest point is for t_new - tau

    def plan(point: tuple[float, float], point_time_s: float = t_new - 1.0) -> NeighbourPlan:
        return NeighbourPlan(1, point_time_s - 19.0, point, (35.0, 0.0), point, point_time_s,
                             (35.0, 0.0), 10.0, 1.6)

    def top(*nbs: NeighbourPlan) -> float:
        return leader_wait_step(cfg, np.zeros(2), 0.0, t_new, FORM, nbs, d_hi)

    assert top(plan((-70.7, 70.7))) == pytest.approx(d_hi)  # in its slot
    assert top(plan((-170.7, 70.7))) == pytest.approx(d_hi)  # 100 m behind: not yet
    half = 0.5 * (d_hi + 1.001 * cfg.d_min)
    assert top(plan((-220.7, 70.7))) == pytest.approx(half, rel=1e-3)  # 150 m behind
    assert top(plan((-570.7, 70.7))) == pytest.approx(1.001 * cfg.d_min)  # 500 m: V_MIN
    assert top(plan((-570.7, 70.7), t_new - 5.0)) == pytest.approx(d_hi)  # lost: not waited for
    assert top(plan((429.3, 70.7))) == pytest.approx(d_hi)  # 500 m ahead: waiting won't help
    assert top(plan((-70.7, 70.7)), plan((-570.7, 70.7))) == pytest.approx(1.001 * cfg.d_min)
    # Not while an obstacle's edge is within DMPC_LOOK_S at V_MIN (440 m) of our point or a
    # follower's...
    far_behind = [plan((-570.7, 70.7))]
    for centre in ((700.0, 0.0), (-570.7, -650.0)):
        obs = Obstacle(0, centre, 300.0)
        assert leader_wait_step(cfg, np.zeros(2), 0.0, t_new, FORM, far_behind, d_hi,
                                obstacles=[obs]) == d_hi, centre
    obs_far = Obstacle(0, (800.0, 0.0), 300.0)
    assert leader_wait_step(cfg, np.zeros(2), 0.0, t_new, FORM, far_behind, d_hi,
                            obstacles=[obs_far]) == pytest.approx(1.001 * cfg.d_min)
    # ... and slowing by at most DMPC_WAIT_DEC (0.25 m/s^2) a step.
    assert leader_wait_step(cfg, np.zeros(2), 0.0, t_new, FORM, far_behind, d_hi,
                            np.array([35.0, 0.0])) == pytest.approx(34.75)
    off = WaypointConfig(tau_s=1.0, delta_m=10.0)
    assert leader_wait_step(off, np.zeros(2), 0.0, t_new, FORM, far_behind, d_hi) == d_hi


def test_restarted_follower_rejoins_sooner_when_the_leader_waits() -> None:
    def rejoin(wait_m: float) -> tuple[int | None, float]:
        scn = replace(_scenario(AWAY), steps=200, params={"DMPC_LEAD_WAIT_M": wait_m})
        pl = make_planners(scn)
        _restart(pl, AWAY)
        tr = simulate(scn, pl)
        e = tr.formation_error_m[:, 1]
        ok = np.flatnonzero(e <= 10.0)
        assert tr.waypoint_fallbacks[1] == 0 and tr.mpc_fallbacks[1] <= 3, tr.mpc_fallbacks
        return (int(ok[0]) if ok.size else None), float(tr.positions_ne_m[-1, 0, 0])

    alone, far_alone = rejoin(0.0)
    waited, far_waited = rejoin(100.0)
    # Without waiting it does not rejoin within 200 s (it closes at V_max_tight - V_LEAD);
    # with the leader down to V_MIN it does, and the leader has flown less far.
    assert alone is None and waited is not None and waited < 180, (alone, waited)
    assert far_waited < far_alone - 500.0, (far_waited, far_alone)
