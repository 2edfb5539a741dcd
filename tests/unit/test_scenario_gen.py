"""The large-swarm scenario generator: what it writes loads, is reproducible, and keeps its
promises about starts, obstacles and formation slots."""

from __future__ import annotations

import math

import pytest

from autopilot.cli import main
from autopilot.errors import ConfigError
from autopilot.scenario import load, loads
from autopilot.scenario_gen import GenSpec, generate, to_toml

CASES = [(5, 1, 2), (17, 3, 6), (50, 2, 10), (100, 5, 20), (100, 1, 8)]


@pytest.mark.parametrize(("n", "k", "m"), CASES)
def test_generated_scenarios_load_with_every_aircraft_slot_and_obstacle(n, k, m):
    sc = loads(to_toml(generate(GenSpec(n, k, m, seed=7))))
    assert sc.n == n and len(sc.obstacles) == m
    assert sc.formation.leader_id == 0
    # Every follower has exactly one slot, the leader none.
    assert sorted(s.uav_id for s in sc.formation.slots) == list(range(1, n))


@pytest.mark.parametrize(("n", "k", "m"), CASES)
def test_starts_are_clear_of_each_other_and_of_obstacles(n, k, m):
    spec = GenSpec(n, k, m, seed=11)
    sc = loads(to_toml(generate(spec)))
    pos = [u.position_ne_m for u in sc.uavs]
    gaps = [math.dist(a, b) for i, a in enumerate(pos) for b in pos[:i]]
    assert min(gaps, default=math.inf) >= spec.min_gap_m
    box_n = (min(p[0] for p in pos), max(p[0] for p in pos))
    for ob in sc.obstacles:
        edge = [math.dist(p, ob.centre_ne_m) - ob.radius_m for p in pos]
        assert min(edge) >= spec.obstacle_clearance_m
        # Between the starts and the goal, clear of the start box and of the goal circle.
        assert box_n[1] < ob.centre_ne_m[0] - ob.radius_m < sc.goal_ne_m[0]
        assert math.dist(ob.centre_ne_m, sc.goal_ne_m) - ob.radius_m > sc.stop.goal_radius_m
    for i, a in enumerate(sc.obstacles):
        for b in sc.obstacles[:i]:
            gap = math.dist(a.centre_ne_m, b.centre_ne_m) - a.radius_m - b.radius_m
            assert gap >= spec.obstacle_clearance_m


@pytest.mark.parametrize(("n", "k"), [(5, 1), (30, 3), (100, 5)])
def test_slots_put_every_follower_where_it_starts_relative_to_the_leader(n, k):
    # Heading north, so "ahead" is north and "right" east: (l, alpha) from the leader's course
    # must land on the start, up to the start jitter.
    spec = GenSpec(n, k, seed=2)
    sc = loads(to_toml(generate(spec)))
    lead = sc.uavs[0].position_ne_m
    assert all(u.heading_deg == 0.0 for u in sc.uavs)
    for s in sc.formation.slots:
        a = math.radians(s.alpha_deg)
        want = (lead[0] + s.l_m * math.cos(a), lead[1] + s.l_m * math.sin(a))
        got = sc.uavs[s.uav_id].position_ne_m
        assert abs(got[0] - want[0]) <= spec.jitter_m + 0.01
        assert abs(got[1] - want[1]) <= spec.jitter_m + 0.01
    if k == 1:
        # One V: every follower behind the leader at +-135 deg, right and left arm in turn.
        assert {round(abs(s.alpha_deg), 3) for s in sc.formation.slots} == {135.0}


def test_groups_are_abreast_and_apart():
    spec = GenSpec(60, 3, seed=0)
    g = generate(spec)
    # Group apexes are ids 0, 20 and 40 (20 aircraft each): abreast, on both sides.
    apex = [g.starts_ne_m[i] for i in (0, 20, 40)]
    assert apex[1][1] > 1000.0 and apex[2][1] < -1000.0
    assert all(abs(p[0]) <= spec.jitter_m for p in apex)


def test_same_seed_same_file_other_seed_other_file():
    a = to_toml(generate(GenSpec(40, 2, 8, seed=5)))
    assert a == to_toml(generate(GenSpec(40, 2, 8, seed=5)))
    assert a != to_toml(generate(GenSpec(40, 2, 8, seed=6)))


def test_impossible_requests_are_refused_with_the_value():
    with pytest.raises(ConfigError, match="--uavs.*0"):
        generate(GenSpec(0))
    with pytest.raises(ConfigError, match="--formations.*6"):
        generate(GenSpec(5, 6))
    with pytest.raises(ConfigError, match="only .* fit"):
        generate(GenSpec(5, 1, 500, goal_distance_m=3000.0))
    with pytest.raises(ConfigError, match="--spacing 50"):
        generate(GenSpec(5, spacing_m=50.0))


def test_cli_writes_a_file_the_loader_reads(tmp_path):
    out = tmp_path / "g.toml"
    assert main(["gen-scenario", "--uavs", "12", "--formations", "2", "--obstacles", "4",
                 "--seed", "9", "--out", str(out)]) == 0
    sc = load(out)
    assert sc.n == 12 and len(sc.obstacles) == 4 and sc.seed == 9
    assert main(["gen-scenario", "--uavs", "3", "--formations", "4", "--out",
                 str(tmp_path / "bad.toml")]) == 2
