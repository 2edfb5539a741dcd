"""Scenario files (TOML): the swarm, its world and its mission, validated with errors that name the
key and the problem. The format is documented in docs/scenarios.md.
"""

from __future__ import annotations

import math
import random
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from autopilot.errors import ConfigError
from autopilot.geo import GeoOrigin
from autopilot.msg.dmpc import Formation, FormationSlot, Obstacle

Vec2 = tuple[float, float]


@dataclass(frozen=True)
class UavStart:
    """Where and how one aircraft starts (planar NE about the origin, height above the origin)."""

    uav_id: int
    position_ne_m: Vec2
    altitude_m: float
    heading_deg: float
    airspeed_m_s: float
    on_ground: bool = False


@dataclass(frozen=True)
class WindSpec:
    steady_ned_m_s: tuple[float, float, float] = (0.0, 0.0, 0.0)
    turbulence: str = "none"
    turbulence_wind_20ft_m_s: float = 0.0
    turbulence_severity: int = 0


@dataclass(frozen=True)
class StopSpec:
    max_time_s: float
    on_goal: bool = True
    """Stop once the leader is within ``goal_radius_m`` of the goal (plus ``after_goal_s``)."""
    goal_radius_m: float = 150.0
    after_goal_s: float = 30.0


FAULT_KINDS = ("gps_loss", "imu_bias", "gust", "kill_companion", "kill_autopilot", "kill_router",
               "link_cut", "mavlink_flood", "nan_setpoints")
"""``[[faults]]`` kinds. The first three are injected by the world (sensor and wind models, in
simulated time); the others by ``aeroswarm chaos`` (gcs/chaos.py) to real processes and sockets."""
WORLD_FAULT_KINDS = ("gps_loss", "imu_bias", "gust")


@dataclass(frozen=True)
class FaultSpec:
    """One scheduled fault (docs/scenarios.md, ``[[faults]]``)."""

    time_s: float
    """Simulated time at which it starts."""
    kind: str
    aircraft: int = 0
    duration_s: float = 0.0
    """How long it lasts (0: for good; for kills, the time until the restart, 0 = none)."""
    magnitude: float = 0.0
    """Kind-specific size: imu_bias deg/s of gyro bias, gust m/s, flood frames per second."""
    peer: int = -1
    """link_cut: the other aircraft of the cut link."""


@dataclass(frozen=True)
class Scenario:
    name: str
    seed: int
    origin: GeoOrigin
    uavs: tuple[UavStart, ...]
    goal_ne_m: Vec2
    formation: Formation
    obstacles: tuple[Obstacle, ...]
    wind: WindSpec
    stop: StopSpec
    params: dict[str, dict[str, float]] = field(default_factory=dict)
    """Per-process parameter overrides: ``{"sim": {...}, "autopilot": {...}, ...}``."""
    source: str = ""
    faults: tuple[FaultSpec, ...] = ()

    @property
    def n(self) -> int:
        return len(self.uavs)


PROCESSES = ("sim", "autopilot", "companion")


class _Reader:
    """Typed access to a TOML table that names the full key path in every error."""

    def __init__(self, data: dict[str, Any], where: str, source: str) -> None:
        self.data = data
        self.where = where
        self.source = source
        self.used: set[str] = set()

    def _key(self, key: str) -> str:
        return f"{self.where}.{key}" if self.where else key

    def fail(self, key: str, problem: str) -> ConfigError:
        return ConfigError(f"{self.source}: {self._key(key)}: {problem}")

    def has(self, key: str) -> bool:
        return key in self.data

    def raw(self, key: str, default: Any = ...) -> Any:
        self.used.add(key)
        if key not in self.data:
            if default is ...:
                raise self.fail(key, "missing")
            return default
        return self.data[key]

    def num(self, key: str, default: Any = ..., lo: float = -math.inf,
            hi: float = math.inf) -> float:
        v = self.raw(key, default)
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
            raise self.fail(key, f"want a finite number, got {v!r}")
        if not lo <= v <= hi:
            raise self.fail(key, f"{v!r} is outside [{lo:g}, {hi:g}]")
        return float(v)

    def integer(self, key: str, default: Any = ..., lo: int = -(2**31), hi: int = 2**31) -> int:
        v = self.raw(key, default)
        if isinstance(v, bool) or not isinstance(v, int):
            raise self.fail(key, f"want an integer, got {v!r}")
        if not lo <= v <= hi:
            raise self.fail(key, f"{v!r} is outside [{lo}, {hi}]")
        return v

    def string(self, key: str, default: Any = ..., choices: tuple[str, ...] = ()) -> str:
        v = self.raw(key, default)
        if not isinstance(v, str):
            raise self.fail(key, f"want a string, got {v!r}")
        if choices and v not in choices:
            raise self.fail(key, f"{v!r} is not one of {', '.join(choices)}")
        return v

    def boolean(self, key: str, default: Any = ...) -> bool:
        v = self.raw(key, default)
        if not isinstance(v, bool):
            raise self.fail(key, f"want true or false, got {v!r}")
        return v

    def vec(self, key: str, n: int, default: Any = ...) -> tuple[float, ...]:
        v = self.raw(key, default)
        if (not isinstance(v, list | tuple) or len(v) != n
                or not all(isinstance(x, int | float) and not isinstance(x, bool)
                           and math.isfinite(x) for x in v)):
            raise self.fail(key, f"want a list of {n} finite numbers, got {v!r}")
        return tuple(float(x) for x in v)

    def table(self, key: str, default: Any = ...) -> _Reader:
        v = self.raw(key, {} if default is not ... else default)
        if not isinstance(v, dict):
            raise self.fail(key, f"want a table, got {v!r}")
        return _Reader(v, self._key(key), self.source)

    def tables(self, key: str) -> list[_Reader]:
        v = self.raw(key, [])
        if not isinstance(v, list) or not all(isinstance(t, dict) for t in v):
            raise self.fail(key, f"want an array of tables ([[{key}]]), got {v!r}")
        return [_Reader(t, f"{self._key(key)}[{i}]", self.source) for i, t in enumerate(v)]

    def done(self) -> None:
        extra = sorted(set(self.data) - self.used)
        if extra:
            raise self.fail(extra[0], "unknown key (a typo?)")


def load(path: str | Path) -> Scenario:
    """Read and validate a scenario file."""
    p = Path(path)
    try:
        text = p.read_text()
    except OSError as exc:
        raise ConfigError(f"{p}: cannot read: {exc.strerror}") from None
    return loads(text, str(p))


def loads(text: str, source: str = "<scenario>") -> Scenario:
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{source}: not valid TOML: {exc}") from None
    r = _Reader(data, "", source)
    name = r.string("name")
    seed = r.integer("seed", 0, 0)
    o = r.table("origin")
    origin = GeoOrigin(o.num("lat_deg", lo=-89, hi=89), o.num("lon_deg", lo=-180, hi=180),
                       o.num("alt_m", 0.0, -500, 9000))
    o.done()

    w = r.table("wind", {})
    wind = WindSpec(
        steady_ned_m_s=w.vec("steady_ned_m_s", 3, [0.0, 0.0, 0.0]),  # type: ignore[arg-type]
        turbulence=w.string("turbulence", "none", ("none", "milspec", "tustin")),
        turbulence_wind_20ft_m_s=w.num("turbulence_wind_20ft_m_s", 0.0, 0, 40),
        turbulence_severity=w.integer("turbulence_severity", 0, 0, 7),
    )
    w.done()

    obstacles = []
    for i, t in enumerate(r.tables("obstacles")):
        obstacles.append(Obstacle(
            obstacle_id=t.integer("id", i, 0),
            centre_ne_m=t.vec("centre_ne_m", 2),  # type: ignore[arg-type]
            radius_m=t.num("radius_m", lo=1.0, hi=1e5),
            velocity_ne_m_s=t.vec("velocity_ne_m_s", 2, [0.0, 0.0]),  # type: ignore[arg-type]
            track_ne_m=tuple(_pt(t, "track_ne_m", j, q)
                             for j, q in enumerate(t.raw("track_ne_m", []))),
            track_speed_m_s=t.num("track_speed_m_s", 0.0, 0, 100),
            track_loop=t.boolean("track_loop", False),
        ))
        t.done()

    g = r.table("goal")
    goal = g.vec("ne_m", 2)
    goal_radius = g.num("radius_m", 150.0, 1.0, 10_000)
    g.done()

    s = r.table("start", {})
    default_alt = s.num("altitude_m", 300.0, 20, 5000)
    default_speed = s.num("airspeed_m_s", 30.0, 0, 60)
    default_heading = s.num("heading_deg", 0.0, -360, 360)
    box = s.raw("random_box_ne_m", None)
    start_seed = s.integer("random_seed", seed, 0)
    min_gap = s.num("random_min_gap_m", 150.0, 0, 5000)
    s.done()
    rng = random.Random(start_seed)

    uavs: list[UavStart] = []
    placed: list[Vec2] = []
    for i, t in enumerate(r.tables("uav")):
        uid = t.integer("id", i, 0, 254)
        if t.has("position_ne_m"):
            pos = t.vec("position_ne_m", 2)
        else:
            if box is None:
                raise t.fail("position_ne_m", "missing (and no start.random_box_ne_m to draw from)")
            pos = _draw(rng, box, placed, min_gap, source, t._key("position_ne_m"))
        placed.append((pos[0], pos[1]))
        uavs.append(UavStart(
            uav_id=uid,
            position_ne_m=(pos[0], pos[1]),
            altitude_m=t.num("altitude_m", default_alt, 0, 5000),
            heading_deg=t.num("heading_deg", default_heading, -360, 360),
            airspeed_m_s=t.num("airspeed_m_s", default_speed, 0, 60),
            on_ground=t.boolean("on_ground", False),
        ))
        t.done()
    if not uavs:
        raise r.fail("uav", "no aircraft: add at least one [[uav]] table")
    ids = [u.uav_id for u in uavs]
    if ids != list(range(len(ids))):
        raise r.fail("uav", f"ids must be 0..{len(ids) - 1} in order (they pick ports), got {ids}")

    f = r.table("formation", {})
    leader = f.integer("leader", 0, 0)
    frame = f.string("frame", "leader_course", ("leader_course", "inertial"))
    slots = []
    for t in f.tables("slot"):
        uid = t.integer("uav", 0)
        if uid not in ids or uid == leader:
            raise t.fail("uav",
                         f"{uid} is not a follower of this swarm (ids {ids}, leader {leader})")
        slots.append(FormationSlot(uid, t.num("l_m", lo=0, hi=10_000),
                                   t.num("alpha_deg", lo=-360, hi=360)))
        t.done()
    if leader not in ids:
        raise f.fail("leader", f"{leader} is not an aircraft id ({ids})")
    f.done()
    formation = Formation(leader, tuple(slots), frame)  # type: ignore[arg-type]

    st = r.table("stop")
    stop = StopSpec(max_time_s=st.num("max_time_s", lo=1, hi=86_400),
                    on_goal=st.boolean("on_goal", True), goal_radius_m=goal_radius,
                    after_goal_s=st.num("after_goal_s", 30.0, 0, 3600))
    st.done()

    params: dict[str, dict[str, float]] = {}
    pt = r.table("params", {})
    for proc in list(pt.data):
        if proc not in PROCESSES:
            raise pt.fail(proc, f"unknown process (want one of {', '.join(PROCESSES)})")
        sub = pt.table(proc)
        params[proc] = {k.upper(): sub.num(k) for k in list(sub.data)}
    faults = _faults(r, len(uavs))
    r.done()
    sc = Scenario(name, seed, origin, tuple(uavs), (goal[0], goal[1]), formation,
                  tuple(obstacles), wind, stop, params, source, faults)
    _check_params(sc)
    return sc


def _faults(r: _Reader, n: int) -> tuple[FaultSpec, ...]:
    out = []
    for t in r.tables("faults"):
        kind = t.string("kind", choices=FAULT_KINDS)
        f = FaultSpec(time_s=t.num("time_s", lo=0.0, hi=86_400),
                      kind=kind,
                      aircraft=t.integer("aircraft", 0, 0, max(n - 1, 0)),
                      duration_s=t.num("duration_s", 0.0, 0.0, 86_400),
                      magnitude=t.num("magnitude", 0.0, -1e6, 1e6),
                      peer=t.integer("peer", -1, -1, max(n - 1, 0)))
        if kind == "link_cut" and (f.peer < 0 or f.peer == f.aircraft):
            raise t.fail("peer", f"link_cut needs another aircraft than {f.aircraft}, "
                                 f"got {f.peer}")
        if kind in ("gps_loss", "gust", "link_cut", "mavlink_flood", "nan_setpoints") \
                and f.duration_s <= 0:
            raise t.fail("duration_s", f"{kind} needs a duration > 0, got {f.duration_s:g}")
        t.done()
        out.append(f)
    return tuple(sorted(out, key=lambda f: f.time_s))


def _pt(t: _Reader, key: str, j: int, q: Any) -> tuple[float, float]:
    if (not isinstance(q, list) or len(q) != 2
            or not all(isinstance(x, int | float) and math.isfinite(x) for x in q)):
        raise t.fail(f"{key}[{j}]", f"want [north, east], got {q!r}")
    return (float(q[0]), float(q[1]))


def _draw(rng: random.Random, box: Any, placed: list[Vec2], gap: float, source: str,
          where: str) -> tuple[float, float]:
    if (not isinstance(box, list) or len(box) != 2
            or not all(isinstance(b, list) and len(b) == 2 for b in box)):
        raise ConfigError(f"{source}: start.random_box_ne_m: want [[n_min, n_max], [e_min, e_max]],"
                          f" got {box!r}")
    (n0, n1), (e0, e1) = box
    for _ in range(1000):
        p = (rng.uniform(n0, n1), rng.uniform(e0, e1))
        if all(math.dist(p, q) >= gap for q in placed):
            return p
    raise ConfigError(f"{source}: {where}: no start {gap:g} m from the others fits in the box")


def _check_params(sc: Scenario) -> None:
    """Every override must name a declared parameter and hold a value in its range."""
    from autopilot.params import ParamStore, process_tables

    tables = {t.process: t for t in process_tables()}
    for proc, values in sc.params.items():
        table = tables.get(proc)
        if table is None:
            continue  # that process declares no parameters yet
        try:
            ParamStore(table, values)
        except Exception as exc:  # noqa: BLE001 - re-raised with the key path
            raise ConfigError(f"{sc.source}: params.{proc}: {exc}") from None
