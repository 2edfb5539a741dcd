"""Scenario generator for large swarms (``aeroswarm gen-scenario``): K V-shaped groups of one
formation, M obstacles between the starts and the goal, written as a scenario TOML file
(docs/scenarios.md) that :func:`autopilot.scenario.loads` reads back.

The paper's formation model (sec. 3.1, eq. 4) has one leader and an (l, alpha) slot per follower,
so the K "formations" are K V-shaped groups of that one formation: group 0's apex is the leader,
the other groups' apexes sit abreast of it, left and right in turn, and every aircraft's slot is
its place relative to the leader. Every aircraft starts on its slot (the swarm starts in shape,
heading north) moved by a seeded jitter; obstacles are drawn in the corridor between the starts
and the goal, away from the start box, the goal and each other. Pure: text in, text out.
"""

from __future__ import annotations

import math
import random
from dataclasses import dataclass

from autopilot.errors import ConfigError

Vec2 = tuple[float, float]


@dataclass(frozen=True)
class GenSpec:
    """What to generate; every distance in metres."""

    uavs: int
    formations: int = 1
    obstacles: int = 0
    seed: int = 0
    spacing_m: float = 100.0
    """Distance between neighbours along a V's arm (the paper's l step, 100 m)."""
    group_gap_m: float = 400.0
    """Lateral gap between the outermost aircraft of two groups abreast."""
    min_gap_m: float = 60.0
    """Every start at least this far from every other (checked after the jitter)."""
    jitter_m: float = 10.0
    """Largest seeded displacement of a start from its slot, each axis."""
    goal_distance_m: float = 8000.0
    """Goal this far north of the leader's start."""
    obstacle_radius_m: tuple[float, float] = (150.0, 350.0)
    obstacle_clearance_m: float = 500.0
    """Obstacle edges keep this far from the start box, the goal circle and each other."""
    altitude_m: float = 300.0
    airspeed_m_s: float = 30.0
    name: str = ""


@dataclass(frozen=True)
class Generated:
    """The drawn swarm: starts (NE), slots (uav, l, alpha), obstacles (centre NE, radius)."""

    spec: GenSpec
    starts_ne_m: tuple[Vec2, ...]
    slots: tuple[tuple[int, float, float], ...]
    obstacles: tuple[tuple[Vec2, float], ...]
    goal_ne_m: Vec2
    start_box_ne_m: tuple[Vec2, Vec2]
    """((n_min, n_max), (e_min, e_max)) of the starts."""
    max_time_s: float


def _check(spec: GenSpec) -> None:
    if not 1 <= spec.uavs <= 255:
        raise ConfigError(f"--uavs: want 1..255 aircraft (ids pick ports), got {spec.uavs}")
    if not 1 <= spec.formations <= spec.uavs:
        raise ConfigError(f"--formations: want 1..{spec.uavs} groups, got {spec.formations}")
    if spec.obstacles < 0:
        raise ConfigError(f"--obstacles: want 0 or more, got {spec.obstacles}")
    if spec.seed < 0:
        raise ConfigError(f"--seed: want 0 or more, got {spec.seed}")
    if spec.min_gap_m + 2 * math.sqrt(2) * spec.jitter_m > spec.spacing_m:
        raise ConfigError(f"--spacing {spec.spacing_m:g} m is too small for a start gap of "
                          f"{spec.min_gap_m:g} m with {spec.jitter_m:g} m of jitter")
    lo, hi = spec.obstacle_radius_m
    if not 1.0 <= lo <= hi:
        raise ConfigError(f"obstacle radius range {spec.obstacle_radius_m} is not 1 <= lo <= hi")


def _v_offsets(m: int, d: float) -> list[Vec2]:
    """Places (ahead, right) of a V's m members about its apex: apex first, then right and left
    arm in turn, at 45 deg behind (the paper's alpha = +-135 deg)."""
    s = d / math.sqrt(2)
    out: list[Vec2] = [(0.0, 0.0)]
    for k in range(1, m):
        rank = (k + 1) // 2
        side = 1.0 if k % 2 else -1.0
        out.append((-rank * s, side * rank * s))
    return out


def _shape(spec: GenSpec) -> list[Vec2]:
    """Every aircraft's place (ahead, right) relative to the leader, id order."""
    n, k = spec.uavs, spec.formations
    sizes = [n // k + (1 if j < n % k else 0) for j in range(k)]
    half_width = [((m - 1 + 1) // 2) * spec.spacing_m / math.sqrt(2) for m in sizes]
    # Apexes abreast: group 0 in the middle, then right, left, right, ... each clear of the
    # outermost aircraft of the group beside it by group_gap_m.
    apex_e = [0.0] * k
    right_edge, left_edge = half_width[0], -half_width[0]
    for j in range(1, k):
        if j % 2:
            apex_e[j] = right_edge + spec.group_gap_m + half_width[j]
            right_edge = apex_e[j] + half_width[j]
        else:
            apex_e[j] = left_edge - spec.group_gap_m - half_width[j]
            left_edge = apex_e[j] - half_width[j]
    places: list[Vec2] = []
    for j, m in enumerate(sizes):
        places += [(a, apex_e[j] + r) for a, r in _v_offsets(m, spec.spacing_m)]
    return places


def generate(spec: GenSpec) -> Generated:
    """Draw one swarm for ``spec`` (same spec, same result)."""
    _check(spec)
    rng = random.Random(spec.seed)
    places = _shape(spec)
    # Heading north: ahead = north, right = east, so the slots are the start shape itself.
    starts = [(a + rng.uniform(-spec.jitter_m, spec.jitter_m),
               r + rng.uniform(-spec.jitter_m, spec.jitter_m)) if i else (0.0, 0.0)
              for i, (a, r) in enumerate(places)]
    slots = tuple((i, round(math.hypot(a, r), 3), round(math.degrees(math.atan2(r, a)), 3))
                  for i, (a, r) in enumerate(places) if i)
    for i, p in enumerate(starts):
        for j in range(i):
            if math.dist(p, starts[j]) < spec.min_gap_m:
                raise ConfigError(f"aircraft {i} and {j} start {math.dist(p, starts[j]):.1f} m "
                                  f"apart, under --min-gap {spec.min_gap_m:g} m: raise "
                                  f"--spacing or --group-gap")
    ns = [p[0] for p in starts]
    es = [p[1] for p in starts]
    box = ((min(ns), max(ns)), (min(es), max(es)))
    goal = (spec.goal_distance_m, 0.0)
    obstacles = _obstacles(spec, rng, box, goal)
    cruise = 25.0  # the leader's ground speed is 22..35 m/s: time enough with detours
    max_time = math.ceil((spec.goal_distance_m - box[0][0]) / cruise * 1.5 + 60.0)
    return Generated(spec, tuple(starts), slots, tuple(obstacles), goal, box, float(max_time))


def _obstacles(spec: GenSpec, rng: random.Random, box: tuple[Vec2, Vec2],
               goal: Vec2) -> list[tuple[Vec2, float]]:
    lo_r, hi_r = spec.obstacle_radius_m
    c = spec.obstacle_clearance_m
    goal_r = 150.0
    # The corridor between the front of the start box and the goal, as wide as the swarm.
    n0 = box[0][1] + c + hi_r
    n1 = goal[0] - goal_r - c - hi_r
    e0, e1 = box[1][0] - 500.0, box[1][1] + 500.0
    if spec.obstacles and n1 <= n0:
        raise ConfigError(f"goal distance {spec.goal_distance_m:g} m leaves no room for "
                          f"obstacles between the starts and the goal")
    out: list[tuple[Vec2, float]] = []
    for k in range(spec.obstacles):
        for _ in range(2000):
            r = round(rng.uniform(lo_r, hi_r), 1)
            p = (round(rng.uniform(n0, n1), 1), round(rng.uniform(e0, e1), 1))
            if all(math.dist(p, q) >= r + rq + c for q, rq in out):
                out.append((p, r))
                break
        else:
            raise ConfigError(f"--obstacles {spec.obstacles}: only {k} fit between the starts "
                              f"and the goal {c:g} m apart; lower it or raise --goal-distance")
    return out


def to_toml(g: Generated) -> str:
    """The scenario file for ``g`` (docs/scenarios.md)."""
    s = g.spec
    name = s.name or f"gen{s.uavs}"
    lines = [
        f"# Generated by `aeroswarm gen-scenario --uavs {s.uavs} --formations {s.formations} "
        f"--obstacles {s.obstacles} --seed {s.seed}`",
        "# (autopilot/scenario_gen.py). Format: docs/scenarios.md.",
        f'name = "{name}"', f"seed = {s.seed}", "",
        "[origin]", "lat_deg = 41.10", "lon_deg = 14.20", "alt_m = 50.0", "",
    ]
    for k, ((n, e), r) in enumerate(g.obstacles):
        lines += ["[[obstacles]]", f"id = {k}", f"centre_ne_m = [{n:.1f}, {e:.1f}]",
                  f"radius_m = {r:.1f}", ""]
    lines += ["[goal]", f"ne_m = [{g.goal_ne_m[0]:.1f}, {g.goal_ne_m[1]:.1f}]",
              "radius_m = 150.0", "",
              "[start]", f"altitude_m = {s.altitude_m:.1f}", f"airspeed_m_s = {s.airspeed_m_s:.1f}",
              "heading_deg = 0.0", ""]
    for i, (n, e) in enumerate(g.starts_ne_m):
        lines += ["[[uav]]", f"id = {i}", f"position_ne_m = [{n:.2f}, {e:.2f}]"]
    lines += ["", "[formation]", "leader = 0", 'frame = "leader_course"']
    for uid, l_m, alpha in g.slots:
        lines += ["[[formation.slot]]", f"uav = {uid}", f"l_m = {l_m:.3f}",
                  f"alpha_deg = {alpha:.3f}"]
    lines += ["", "[stop]", f"max_time_s = {g.max_time_s:.1f}", "on_goal = true",
              "after_goal_s = 10.0", ""]
    return "\n".join(lines)
