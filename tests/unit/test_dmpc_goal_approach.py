"""The goal approach of layer 1 (reference.goal_approach_aim, ``DMPC_GOAL_TURN``): a goal inside
the turn circle on its side is flown past straight, then turned to (Dubins-like), instead of
orbited. Hand-made geometry on the pure function, then the point-mass model
(autopilot/dmpc/pointmass.py) with and without it."""

from __future__ import annotations

import math

import numpy as np
import pytest

from autopilot.dmpc.pointmass import SwarmScenario, simulate
from autopilot.dmpc.reference import goal_approach_aim

D_MIN = 22.0
PSI_B = 0.123
# At 35 m/s per step: B and Z together turn 0.038 rad per step (a 920 m radius; the lateral
# second difference 1.33 m, so 364 m at d_min).
STEP, LAT = 35.0, 1.33
P0 = np.zeros(2)
NORTH = 0.0


def _aim(goal: tuple[float, float], theta: float = NORTH, margin: float = 1.0):
    return goal_approach_aim(P0, theta, np.array(goal), STEP, PSI_B, LAT, D_MIN, margin)


def test_a_goal_ahead_or_outside_the_turn_circle_is_aimed_at() -> None:
    assert _aim((3000.0, 0.0)) is None
    assert _aim((2000.0, 1500.0)) is None  # outside the 920 m circle on the right
    assert _aim((300.0, 300.0), margin=0.0) is None  # off


def test_a_goal_beside_inside_the_slow_turn_circle_is_passed_straight_and_slowly() -> None:
    for goal in ((0.0, 300.0), (0.0, -300.0), (100.0, 200.0)):
        aim = _aim(goal)
        assert aim is not None
        assert abs(aim[1]) < 1e-9 and aim[0] > 0.0, (goal, aim)  # straight ahead
        assert aim[0] == pytest.approx(1.2 * D_MIN, rel=0.01)  # the optimum at about d_min


def test_a_goal_inside_the_fast_circle_only_is_turned_to_slowly() -> None:
    # The 920 m circle at 35 m/s contains it, the 364 m one at d_min does not.
    goal = (600.0, 600.0)
    aim = _aim(goal)
    assert aim is not None
    assert math.atan2(aim[1], aim[0]) == pytest.approx(math.pi / 4)
    assert float(np.hypot(*aim)) == pytest.approx(1.2 * D_MIN, rel=0.01)


def test_a_goal_straight_behind_is_turned_to_on_the_right() -> None:
    aim = _aim((-400.0, 0.0))
    assert aim is not None and aim[1] > 0.0 and abs(aim[0]) < 1e-6


def _fly(goal: tuple[float, float], turn: float, steps: int) -> tuple[int, float]:
    scn = SwarmScenario(starts=((0.0, 35.0, 0.0, 0.0),), goal_ne_m=goal, steps=steps,
                        disturbance="uniform", seed=1, stop_radius_m=150.0,
                        params={"DMPC_GOAL_TURN": turn})
    tr = simulate(scn)
    d = np.hypot(*(tr.positions_ne_m[:, 0, :] - np.asarray(goal)).T)
    assert tr.fallbacks == 0 and tr.finite()
    return len(tr.times_s) - 1, float(d.min())


@pytest.mark.parametrize("goal", [(0.0, 300.0), (-100.0, -300.0), (600.0, 600.0),
                                  (-400.0, 0.0)])
def test_a_goal_beside_the_aircraft_is_reached_within_a_bounded_number_of_steps(goal) -> None:
    # Heading north at 35 m/s; the goal radius 150 m as in the scenarios.
    steps, d_min = _fly(goal, 1.0, 250)
    assert d_min < 150.0 and steps <= 200, (goal, steps, d_min)


def test_without_the_approach_a_goal_beside_the_aircraft_is_orbited() -> None:
    steps, d_min = _fly((0.0, 300.0), 0.0, 300)
    assert d_min > 150.0 and steps == 300, (steps, d_min)

