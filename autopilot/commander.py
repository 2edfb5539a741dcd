"""The commander: flight modes, arming checks, setpoint validation and failsafes.

Pure logic (as PX4's ``commander`` module without its uORB plumbing): no sockets, no clocks. The
caller passes simulated time (``now_us``) into every method, so every timeout holds at any
simulation speed-up. Each :meth:`Commander.step` returns the active mode, the guidance target the
inner loop flies, and the events (mode changes with reasons) that the MAVLink server reports in
STATUSTEXT.

Mode numbers are ArduPlane's, so pymavlink/MAVProxy name them for a FIXED_WING heartbeat; the
MAVLink standard-modes mapping (:data:`STANDARD_MODE`) serves AVAILABLE_MODES / CURRENT_MODE.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from enum import IntEnum
from typing import Protocol

from autopilot.geo import GeoOrigin
from autopilot.msg.commands import (
    ArmRequest,
    ManualInput,
    MissionItem,
    ModeRequest,
    Reposition,
    Setpoint,
    Takeoff,
)
from autopilot.params import Param, ParamStore

Vec3 = tuple[float, float, float]
Request = ModeRequest | ArmRequest | Reposition | Takeoff | Setpoint | ManualInput
"""Everything :meth:`Commander.apply` accepts (autopilot.msg.commands)."""


class Mode(IntEnum):
    """ArduPlane custom_mode numbers (ArduPlane ``mode.h``; pymavlink ``mode_mapping_apm``)."""

    MANUAL = 0
    STABILIZE = 2
    AUTO = 10
    RTL = 11
    LOITER = 12
    TAKEOFF = 13
    GUIDED = 15


# MAV_STANDARD_MODE values (pymavlink dialect ``development``; the enum is not in ``common``).
STD_NON_STANDARD = 0
STD_ORBIT = 2
STD_SAFE_RECOVERY = 5
STD_MISSION = 6
STD_TAKEOFF = 8

STANDARD_MODE: dict[Mode, int] = {
    # The enum has no MANUAL or STABILIZED entry, and GUIDED (offboard) is not standard either:
    # they are reported as NON_STANDARD with their custom_mode, as the standard-modes spec says.
    Mode.MANUAL: STD_NON_STANDARD,
    Mode.STABILIZE: STD_NON_STANDARD,
    Mode.AUTO: STD_MISSION,
    Mode.RTL: STD_SAFE_RECOVERY,
    Mode.LOITER: STD_ORBIT,
    Mode.TAKEOFF: STD_TAKEOFF,
    Mode.GUIDED: STD_NON_STANDARD,
}
"""Our modes' MAV_STANDARD_MODE."""

MODE_FROM_STANDARD: dict[int, Mode] = {
    std: mode for mode, std in STANDARD_MODE.items() if std != STD_NON_STANDARD
}
"""MAV_CMD_DO_SET_STANDARD_MODE param1 -> our mode."""

ARMABLE_MODES = frozenset({Mode.MANUAL, Mode.STABILIZE, Mode.TAKEOFF, Mode.LOITER, Mode.GUIDED,
                           Mode.AUTO})
"""RTL is not armable: arming straight into a return would fly off before the pilot is ready."""

POSITION_MODES = frozenset({Mode.AUTO, Mode.RTL, Mode.LOITER, Mode.TAKEOFF, Mode.GUIDED})
"""Modes that need a position estimate (GPS) to be entered."""

# MAV_CMD values the mission runner understands.
CMD_NAV_WAYPOINT = 16
CMD_NAV_LOITER_UNLIM = 17
CMD_NAV_RETURN_TO_LAUNCH = 20
CMD_NAV_TAKEOFF = 22
MISSION_NAV_COMMANDS = frozenset({CMD_NAV_WAYPOINT, CMD_NAV_LOITER_UNLIM,
                                  CMD_NAV_RETURN_TO_LAUNCH, CMD_NAV_TAKEOFF})

# MAV_FRAME values used by mission items.
FRAME_GLOBAL = 0
FRAME_LOCAL_NED = 1
FRAME_GLOBAL_RELATIVE_ALT = 3
FRAME_GLOBAL_INT = 5
FRAME_GLOBAL_RELATIVE_ALT_INT = 6

# MAV_LANDED_STATE
LANDED_ON_GROUND = 1
LANDED_IN_AIR = 2
LANDED_TAKEOFF = 3

# MISSION_STATE (MISSION_CURRENT.mission_state)
MISSION_STATE_NO_MISSION = 1
MISSION_STATE_NOT_STARTED = 2
MISSION_STATE_ACTIVE = 3
MISSION_STATE_PAUSED = 4
MISSION_STATE_COMPLETE = 5

IN_AIR_ALT_M = 3.0
"""Above home by more than this (or faster than IN_AIR_SPEED_M_S) counts as flying."""
IN_AIR_SPEED_M_S = 8.0

PARAMS = (
    Param("FS_OFFB_LOSS_T", 1.0, "s", 0.1, 60.0,
          "GUIDED setpoint stream lost for longer than this -> LOITER about the current position "
          "(as PX4's COM_OF_LOSS_T)"),
    Param("FS_GCS_T", 5.0, "s", 1.0, 300.0,
          "GCS heartbeat lost for longer than this triggers the GCS failsafe (armed, after a GCS "
          "was seen)"),
    Param("FS_GCS_ACT", 0, "", 0, 1, "GCS failsafe action: 0 continue, 1 RTL", int),
    Param("FS_GPS_T", 10.0, "s", 0.0, 300.0,
          "GPS lost: hold heading (dead-reckoning) for this long, then LOITER"),
    Param("GF_ENABLE", 1, "", 0, 1, "Geofence: 0 off, 1 on (breach -> RTL)", int),
    Param("GF_MAX_DIST", 12000.0, "m", 0.0, 1.0e6,
          "Geofence: maximum horizontal distance from home; 0 disables"),
    Param("GF_ALT_MIN", 20.0, "m", 0.0, 10000.0,
          "Geofence: altitude floor above home; enforced once the aircraft has climbed 10 m "
          "above it; 0 disables"),
    Param("GF_ALT_MAX", 1000.0, "m", 0.0, 20000.0,
          "Geofence: altitude ceiling above home; 0 disables"),
    Param("TKOFF_ALT", 50.0, "m", 5.0, 1000.0, "Default takeoff altitude above home"),
    Param("LOIT_RADIUS", 200.0, "m", 20.0, 2000.0,
          "Loiter circle radius (LOITER, RTL, GUIDED); 200 m needs a 25 deg bank at 30 m/s"),
    Param("RTL_ALT", 100.0, "m", 10.0, 2000.0, "RTL altitude above home"),
    Param("WP_RADIUS", 50.0, "m", 5.0, 2000.0, "Waypoint acceptance radius (AUTO)"),
    Param("SP_MAX_DIST", 50000.0, "m", 100.0, 1.0e6,
          "Setpoints: largest accepted |position| component about the swarm origin"),
    Param("SP_MAX_VEL", 80.0, "m/s", 1.0, 500.0, "Setpoints: largest accepted |velocity|"),
    Param("SP_MAX_ACC", 40.0, "m/s^2", 1.0, 200.0, "Setpoints: largest accepted |acceleration|"),
)


class VehicleState(Protocol):
    """What the commander reads of the estimate: a subset of
    :class:`autopilot.msg.estimate.VehicleEstimate`, which fits without an adapter."""

    @property
    def position_ned_m(self) -> Vec3: ...
    @property
    def velocity_ned_m_s(self) -> Vec3: ...
    @property
    def heading_rad(self) -> float: ...
    @property
    def airspeed_m_s(self) -> float: ...
    @property
    def gps_ok(self) -> bool: ...
    @property
    def valid(self) -> bool:
        """Attitude and position usable (VehicleEstimate.valid)."""
        ...


class TargetKind(IntEnum):
    """What the inner loop is asked to fly."""

    MANUAL = 0
    """Surfaces straight from the sticks (``manual``)."""
    STABILIZE = 1
    """Sticks as roll / pitch references, throttle direct (``manual``)."""
    HEADING_HOLD = 2
    """Hold ``heading_rad`` at ``altitude_m`` (``speed_m_s`` when finite)."""
    POSITION = 3
    """Fly to ``position_ned_m`` (and on over it: the caller switches when it is reached)."""
    LOITER_CIRCLE = 4
    """Orbit ``position_ned_m`` at ``radius_m``, clockwise when ``radius_m`` > 0."""
    ACCELERATION = 5
    """Follow ``accel_ned_m_s2`` (the paper's a_x, a_y; z held by ``altitude_m``)."""


NAN = float("nan")
NAN3: Vec3 = (NAN, NAN, NAN)


@dataclass(frozen=True, slots=True)
class GuidanceTarget:
    """The inner loop's reference; unused fields are NaN."""

    kind: TargetKind
    position_ned_m: Vec3 = NAN3
    velocity_ned_m_s: Vec3 = NAN3
    accel_ned_m_s2: Vec3 = NAN3
    heading_rad: float = NAN
    altitude_m: float = NAN
    """Altitude above the swarm origin (-down), when held."""
    radius_m: float = NAN
    speed_m_s: float = NAN
    manual: ManualInput | None = None


@dataclass(frozen=True, slots=True)
class Event:
    """Something to tell the operator (the server sends it as STATUSTEXT)."""

    time_us: int
    text: str
    severity: int = 6
    """MAV_SEVERITY: 2 critical, 4 warning, 5 notice, 6 info."""


@dataclass(frozen=True, slots=True)
class Result:
    """The answer to a request: accepted, or refused with a reason a pilot can act on."""

    ok: bool
    reason: str = ""


@dataclass(frozen=True, slots=True)
class CommanderOutput:
    """One step's outcome."""

    time_us: int
    mode: Mode
    armed: bool
    target: GuidanceTarget
    events: tuple[Event, ...]
    landed_state: int
    """MAV_LANDED_STATE (EXTENDED_SYS_STATE; MAVSDK's ``in_air``)."""


@dataclass
class Counters:
    """Refused inputs by reason (never silent)."""

    setpoints_rejected: int = 0
    setpoint_reasons: dict[str, int] = field(default_factory=dict)
    manual_rejected: int = 0


def _finite(v: Sequence[float], use: Sequence[bool]) -> bool:
    return all(math.isfinite(x) for x, u in zip(v, use, strict=True) if u)


def _wrap_pi(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


class Commander:
    """Mode logic of one aircraft.

    Parameters
    ----------
    params
        The live parameter store; read on every step so a PARAM_SET takes effect at once.
        It must hold :data:`PARAMS`.
    origin
        The swarm origin, for converting global mission items into local NED.

    Notes
    -----
    Call order per inner-loop tick: requests as they arrive (``request_mode``, ``submit_setpoint``,
    ...), then ``step(now_us, state)``. Events produced by requests are returned by the next step.
    """

    def __init__(self, params: ParamStore, origin: GeoOrigin) -> None:
        self.params = params
        self.origin = origin
        self.mode = Mode.MANUAL
        self.armed = False
        self.home_ned_m: Vec3 | None = None
        self.counters = Counters()
        self.mission: list[MissionItem] = []
        self.fence: list[MissionItem] = []
        self.rally: list[MissionItem] = []
        self.mission_seq = 0
        self.mission_complete = False
        self._events: list[Event] = []
        self._state: VehicleState | None = None
        self._now_us = 0
        self._setpoint: Setpoint | None = None
        self._last_setpoint_us: int | None = None
        self._setpoint_since_guided = False
        self._guided_target: GuidanceTarget | None = None
        self._loiter_center: Vec3 | None = None
        self._loiter_alt: float = NAN
        self._loiter_radius: float = NAN
        self._takeoff_alt_m: float = NAN
        self._takeoff_heading: float = NAN
        self._manual = ManualInput(0, 0.0, 0.0, 0.0, 0.0)
        self._gcs_seen_us: int | None = None
        self._gcs_lost = False
        self._gps_lost_us: int | None = None
        self._gps_ever_ok = False
        self._gps_heading: float = NAN
        self._gps_alt: float = NAN
        self._fence_breached = False
        self._floor_armed = False
        self._rtl_loitering = False
        self._target = GuidanceTarget(TargetKind.MANUAL, manual=self._manual)

    # -- helpers ----------------------------------------------------------------------------
    def _p(self, name: str) -> float:
        return float(self.params.get(name))

    def _event(self, text: str, severity: int = 6) -> None:
        self._events.append(Event(self._now_us, text, severity))

    def _pos_ok(self) -> bool:
        s = self._state
        return s is not None and s.gps_ok and _finite(s.position_ned_m, (True, True, True))

    def altitude_above_home(self) -> float:
        """Height above home (NaN without state or home)."""
        if self._state is None or self.home_ned_m is None:
            return NAN
        return self.home_ned_m[2] - self._state.position_ned_m[2]

    def _set_mode(self, mode: Mode, reason: str, severity: int = 6) -> None:
        if mode == self.mode:
            return
        old = self.mode
        self.mode = mode
        self._enter(mode)
        self._event(f"Mode {old.name} -> {mode.name}: {reason}", severity)

    def _enter(self, mode: Mode) -> None:
        """Latch what a mode needs at entry (loiter centre, takeoff heading, ...)."""
        s = self._state
        if mode == Mode.LOITER:
            self._latch_loiter()
        elif mode == Mode.GUIDED:
            # A stream already running (PX4 demands one before the switch) is flown at once.
            last = self._last_setpoint_us
            self._setpoint_since_guided = last is not None and (
                self._now_us - last) * 1e-6 <= self._p("FS_OFFB_LOSS_T")
            # Until a setpoint or a reposition arrives, GUIDED orbits where it is (as ArduPlane).
            self._guided_target = None
            self._latch_loiter()
        elif mode == Mode.TAKEOFF:
            if not math.isfinite(self._takeoff_alt_m):
                self._takeoff_alt_m = self._p("TKOFF_ALT")
            self._takeoff_heading = s.heading_rad if s is not None else 0.0
        elif mode == Mode.RTL:
            self._rtl_loitering = False
        elif mode == Mode.AUTO:
            self.mission_complete = False
            if self.mission_seq >= len(self.mission):
                self.mission_seq = 0

    def _latch_loiter(self, center: Vec3 | None = None, radius: float = NAN) -> None:
        s = self._state
        if center is None:
            center = s.position_ned_m if s is not None else (0.0, 0.0, 0.0)
        self._loiter_center = center
        self._loiter_alt = -center[2]
        self._loiter_radius = radius if math.isfinite(radius) and radius != 0.0 else NAN

    # -- requests ---------------------------------------------------------------------------
    def apply(self, req: Request, now_us: int) -> Result:
        """Apply one request dataclass (for callers that queue requests, e.g. across threads)."""
        if isinstance(req, ModeRequest):
            return self.request_mode(req.mode, now_us, req.source)
        if isinstance(req, ArmRequest):
            return self.request_arm(req.arm, now_us, req.force)
        if isinstance(req, Reposition):
            return self.reposition(req, now_us)
        if isinstance(req, Takeoff):
            return self.takeoff(req, now_us)
        if isinstance(req, Setpoint):
            return self.submit_setpoint(req, now_us)
        return self.manual_input(req, now_us)

    def request_mode(self, mode: int, now_us: int, source: str = "gcs") -> Result:
        """Switch mode on request; refused with a reason when the mode cannot be flown now."""
        self._now_us = now_us
        try:
            m = Mode(mode)
        except ValueError:
            return Result(False, f"unknown mode {mode}")
        if m in POSITION_MODES and not self._pos_ok():
            return Result(False, f"{m.name} needs a position estimate (no GPS fix)")
        if m == Mode.AUTO and not any(i.command in MISSION_NAV_COMMANDS for i in self.mission):
            return Result(False, "AUTO needs a mission with navigation items")
        if m == self.mode:
            return Result(True)
        self._set_mode(m, f"requested by {source}")
        return Result(True)

    def request_arm(self, arm: bool, now_us: int, force: bool = False) -> Result:
        """Arm after the pre-arm checks, or disarm (refused in flight unless forced)."""
        self._now_us = now_us
        if not arm:
            if not self.armed:
                return Result(True)
            if self.in_air() and not force:
                return Result(False, "Disarm refused: in flight (force to override)")
            self.armed = False
            self._event("Disarmed", 5)
            return Result(True)
        if self.armed:
            return Result(True)
        if not force:
            reason = self.prearm_failure()
            if reason:
                return Result(False, f"PreArm: {reason}")
        s = self._state
        if s is not None and self._pos_ok():
            # Home is where we arm, as ArduPilot and PX4 set it.
            self.home_ned_m = s.position_ned_m
        self.armed = True
        self._floor_armed = False
        self._fence_breached = False
        self._event("Armed" + (" (forced)" if force else ""), 5)
        return Result(True)

    def prearm_failure(self) -> str:
        """The first failing pre-arm check, or "" when all pass."""
        s = self._state
        if s is None or not s.valid:
            return "estimator not valid"
        if not _finite((*s.position_ned_m, *s.velocity_ned_m_s, s.heading_rad), (True,) * 7):
            return "estimator not valid (non-finite state)"
        if not s.gps_ok:
            return "no GPS fix"
        if self.mode not in ARMABLE_MODES:
            return f"mode {self.mode.name} is not armable"
        if self.mode == Mode.AUTO and not self.mission:
            return "AUTO without a mission"
        breach = self.geofence_breach(check_floor=False, home=self.home_ned_m or s.position_ned_m)
        if breach:
            return f"geofence: {breach}"
        return ""

    def submit_setpoint(self, sp: Setpoint, now_us: int) -> Result:
        """Validate a setpoint; a refused one is counted and the previous one stays in force."""
        self._now_us = now_us
        reason = self._setpoint_problem(sp)
        if reason:
            c = self.counters
            c.setpoints_rejected += 1
            c.setpoint_reasons[reason] = c.setpoint_reasons.get(reason, 0) + 1
            return Result(False, f"setpoint rejected: {reason}")
        self._setpoint = sp
        self._last_setpoint_us = now_us
        if self.mode == Mode.GUIDED:
            self._setpoint_since_guided = True
            self._guided_target = None
        return Result(True)

    def _setpoint_problem(self, sp: Setpoint) -> str:
        if sp.frame != "local_ned":
            return f"frame {sp.frame} unsupported"
        if sp.type_mask & 512:
            return "force setpoints unsupported"
        if not (any(sp.use_position) or any(sp.use_velocity) or any(sp.use_accel)):
            return "no position, velocity or acceleration field used"
        if not _finite(sp.position_ned_m, sp.use_position):
            return "non-finite position"
        if not _finite(sp.velocity_ned_m_s, sp.use_velocity):
            return "non-finite velocity"
        if not _finite(sp.accel_ned_m_s2, sp.use_accel):
            return "non-finite acceleration"
        if (sp.use_yaw and not math.isfinite(sp.yaw_rad)) or (
                sp.use_yaw_rate and not math.isfinite(sp.yaw_rate_rad_s)):
            return "non-finite yaw"
        lim = self._p("SP_MAX_DIST")
        if any(abs(x) > lim for x, u in zip(sp.position_ned_m, sp.use_position, strict=True) if u):
            return "position out of range"
        if math.hypot(*(v for v, u in zip(sp.velocity_ned_m_s, sp.use_velocity, strict=True)
                        if u)) > self._p("SP_MAX_VEL"):
            return "velocity out of range"
        if math.hypot(*(a for a, u in zip(sp.accel_ned_m_s2, sp.use_accel, strict=True)
                        if u)) > self._p("SP_MAX_ACC"):
            return "acceleration out of range"
        return ""

    def reposition(self, r: Reposition, now_us: int) -> Result:
        """Fly to and orbit a point in GUIDED (MAV_CMD_DO_REPOSITION)."""
        self._now_us = now_us
        if not self._pos_ok():
            return Result(False, "reposition needs a position estimate (no GPS fix)")
        s = self._state
        assert s is not None
        p = tuple(t if math.isfinite(t) else c
                  for t, c in zip(r.position_ned_m, s.position_ned_m, strict=True))
        lim = self._p("SP_MAX_DIST")
        if any(abs(x) > lim for x in p):
            return Result(False, "reposition target out of range")
        self._set_mode(Mode.GUIDED, "reposition")
        radius = r.radius_m if math.isfinite(r.radius_m) and r.radius_m != 0 else NAN
        self._guided_target = GuidanceTarget(
            TargetKind.LOITER_CIRCLE, position_ned_m=(p[0], p[1], p[2]), altitude_m=-p[2],
            radius_m=radius if math.isfinite(radius) else self._p("LOIT_RADIUS"),
            speed_m_s=r.ground_speed_m_s if r.ground_speed_m_s > 0 else NAN,
        )
        return Result(True)

    def takeoff(self, t: Takeoff, now_us: int) -> Result:
        """Climb straight ahead to the takeoff altitude, then LOITER (MAV_CMD_NAV_TAKEOFF)."""
        self._now_us = now_us
        if not self.armed:
            return Result(False, "takeoff refused: not armed")
        if not self._pos_ok():
            return Result(False, "takeoff needs a position estimate (no GPS fix)")
        alt = t.altitude_m if math.isfinite(t.altitude_m) and t.altitude_m > 0 else NAN
        self._takeoff_alt_m = alt if math.isfinite(alt) else self._p("TKOFF_ALT")
        if self.mode == Mode.TAKEOFF:
            return Result(True)
        self._set_mode(Mode.TAKEOFF, "takeoff command")
        return Result(True)

    def manual_input(self, m: ManualInput, now_us: int) -> Result:
        """Pilot sticks for MANUAL / STABILIZE; non-finite or out-of-range input is refused."""
        self._now_us = now_us
        vals = (m.roll, m.pitch, m.yaw, m.throttle)
        if not all(math.isfinite(v) for v in vals) or not (
                all(-1.0 <= v <= 1.0 for v in vals[:3]) and 0.0 <= m.throttle <= 1.0):
            self.counters.manual_rejected += 1
            return Result(False, "manual input out of range")
        self._manual = m
        return Result(True)

    def gcs_heartbeat(self, now_us: int) -> None:
        """A ground station's HEARTBEAT arrived (resets the GCS failsafe)."""
        self._now_us = now_us
        if self._gcs_lost:
            self._event("GCS link regained", 5)
        self._gcs_lost = False
        self._gcs_seen_us = now_us

    def set_mission(self, items: Sequence[MissionItem]) -> None:
        """Replace the mission (an upload finished); the current item restarts at 0."""
        self.mission = list(items)
        self.mission_seq = 0
        self.mission_complete = False

    def set_fence(self, items: Sequence[MissionItem]) -> None:
        """Store uploaded fence items (the enforced fence is GF_MAX_DIST / GF_ALT_*)."""
        self.fence = list(items)

    def set_rally(self, items: Sequence[MissionItem]) -> None:
        """Store uploaded rally points (RTL returns home, not to a rally point)."""
        self.rally = list(items)

    def set_mission_current(self, seq: int, now_us: int) -> Result:
        """MISSION_SET_CURRENT / MAV_CMD_DO_SET_MISSION_CURRENT."""
        self._now_us = now_us
        if not 0 <= seq < len(self.mission):
            return Result(False, f"mission item {seq} does not exist ({len(self.mission)} items)")
        self.mission_seq = seq
        self.mission_complete = False
        return Result(True)

    # -- queries ----------------------------------------------------------------------------
    def in_air(self) -> bool:
        """Armed and above home or moving at flying speed."""
        s = self._state
        if not self.armed or s is None:
            return False
        alt = self.altitude_above_home()
        spd = math.hypot(s.velocity_ned_m_s[0], s.velocity_ned_m_s[1])
        return (math.isfinite(alt) and alt > IN_AIR_ALT_M) or spd > IN_AIR_SPEED_M_S

    def landed_state(self) -> int:
        """MAV_LANDED_STATE."""
        if not self.in_air():
            return LANDED_ON_GROUND
        if self.mode == Mode.TAKEOFF:
            return LANDED_TAKEOFF
        return LANDED_IN_AIR

    def mission_state(self) -> int:
        """MISSION_STATE for MISSION_CURRENT."""
        if not self.mission:
            return MISSION_STATE_NO_MISSION
        if self.mission_complete:
            return MISSION_STATE_COMPLETE
        if self.mode == Mode.AUTO:
            return MISSION_STATE_ACTIVE
        return MISSION_STATE_PAUSED if self.mission_seq > 0 else MISSION_STATE_NOT_STARTED

    def geofence_breach(self, check_floor: bool = True, home: Vec3 | None = None) -> str:
        """Why the current position breaches the fence, or ""."""
        s = self._state
        home = home if home is not None else self.home_ned_m
        if not self._p("GF_ENABLE") or s is None or home is None or not self._pos_ok():
            return ""
        n, e, d = s.position_ned_m
        dist = math.hypot(n - home[0], e - home[1])
        alt = home[2] - d
        max_dist = self._p("GF_MAX_DIST")
        if max_dist > 0 and dist > max_dist:
            return f"{dist:.0f} m from home > GF_MAX_DIST {max_dist:.0f} m"
        ceil = self._p("GF_ALT_MAX")
        if ceil > 0 and alt > ceil:
            return f"altitude {alt:.0f} m > GF_ALT_MAX {ceil:.0f} m"
        floor = self._p("GF_ALT_MIN")
        if check_floor and floor > 0 and self._floor_armed and alt < floor:
            return f"altitude {alt:.0f} m < GF_ALT_MIN {floor:.0f} m"
        return ""

    @property
    def failsafe_active(self) -> bool:
        """A failsafe condition holds now (GCS lost, GPS lost, geofence breached)."""
        return self._gcs_lost or self._gps_lost_us is not None or self._fence_breached

    @property
    def fence_breached(self) -> bool:
        """The geofence is breached now (SYS_STATUS reports the GEOFENCE bit unhealthy)."""
        return self._fence_breached

    @property
    def setpoint(self) -> Setpoint | None:
        """The setpoint in force (the last accepted one)."""
        return self._setpoint

    # -- the step ---------------------------------------------------------------------------
    def step(self, now_us: int, state: VehicleState | None) -> CommanderOutput:
        """Advance to ``now_us`` with the latest estimate (None while the estimator is not valid).

        Runs the failsafes, then the active mode, and returns the target and the events.
        """
        self._now_us = now_us
        if state is not None and not _finite(state.position_ned_m, (True, True, True)):
            state = None  # a non-finite estimate is no estimate
        self._state = state
        if self.home_ned_m is None and state is not None and self._pos_ok():
            self.home_ned_m = state.position_ned_m
        self._failsafes(now_us, state)
        self._target = self._guidance(state)
        events, self._events = tuple(self._events), []
        return CommanderOutput(now_us, self.mode, self.armed, self._target, events,
                               self.landed_state())

    def _failsafes(self, now_us: int, s: VehicleState | None) -> None:
        # GPS loss first: the others need a position. Before the first fix nothing is "lost".
        if s is not None and s.gps_ok:
            self._gps_ever_ok = True
        if s is not None and not s.gps_ok and self._gps_ever_ok:
            if self._gps_lost_us is None:
                self._gps_lost_us = now_us
                self._gps_heading = s.heading_rad
                self._gps_alt = -s.position_ned_m[2]
                self._event("GPS lost: dead-reckoning, holding heading", 4)
            elif (self.mode in POSITION_MODES and self.mode != Mode.LOITER
                  and (now_us - self._gps_lost_us) * 1e-6 > self._p("FS_GPS_T")):
                self._set_mode(Mode.LOITER, f"GPS lost for more than {self._p('FS_GPS_T'):g} s",
                               4)
        elif s is not None and self._gps_lost_us is not None:
            self._gps_lost_us = None
            self._event("GPS recovered", 5)

        if self.mode == Mode.GUIDED and self._setpoint_since_guided:
            assert self._last_setpoint_us is not None
            lost_s = (now_us - self._last_setpoint_us) * 1e-6
            if lost_s > self._p("FS_OFFB_LOSS_T"):
                self._set_mode(Mode.LOITER, f"setpoint stream lost for {lost_s:.2f} s", 4)

        if self.armed and self._gcs_seen_us is not None and not self._gcs_lost:
            lost_s = (now_us - self._gcs_seen_us) * 1e-6
            if lost_s > self._p("FS_GCS_T"):
                self._gcs_lost = True
                if int(self._p("FS_GCS_ACT")) == 1 and self.mode != Mode.RTL:
                    self._set_mode(Mode.RTL, f"GCS heartbeat lost for {lost_s:.1f} s", 2)
                else:
                    self._event(f"GCS heartbeat lost for {lost_s:.1f} s: continuing", 4)

        if self.armed and s is not None:
            floor = self._p("GF_ALT_MIN")
            if not self._floor_armed and floor > 0 and self.altitude_above_home() > floor + 10.0:
                self._floor_armed = True
            breach = self.geofence_breach()
            if breach and not self._fence_breached:
                self._fence_breached = True
                if self.mode != Mode.RTL:
                    self._set_mode(Mode.RTL, f"geofence breach: {breach}", 2)
                else:
                    self._event(f"geofence breach: {breach}", 2)
            elif not breach:
                self._fence_breached = False

    def _loiter_target(self) -> GuidanceTarget:
        c = self._loiter_center or (0.0, 0.0, 0.0)
        r = self._loiter_radius if math.isfinite(self._loiter_radius) else self._p("LOIT_RADIUS")
        return GuidanceTarget(TargetKind.LOITER_CIRCLE, position_ned_m=c,
                              altitude_m=self._loiter_alt, radius_m=r)

    def _guidance(self, s: VehicleState | None) -> GuidanceTarget:
        mode = self.mode
        if mode == Mode.MANUAL:
            return GuidanceTarget(TargetKind.MANUAL, manual=self._manual)
        if mode == Mode.STABILIZE:
            return GuidanceTarget(TargetKind.STABILIZE, manual=self._manual)
        if s is None:
            # No estimate at all: wings level, keep the last altitude reference.
            return GuidanceTarget(TargetKind.STABILIZE, manual=ManualInput(
                self._now_us, 0.0, 0.0, 0.0, self._manual.throttle))
        if self._gps_lost_us is not None and mode != Mode.LOITER:
            return GuidanceTarget(TargetKind.HEADING_HOLD, heading_rad=self._gps_heading,
                                  altitude_m=self._gps_alt)
        if mode == Mode.LOITER:
            return self._loiter_target()
        if mode == Mode.TAKEOFF:
            return self._takeoff(s)
        if mode == Mode.RTL:
            return self._rtl(s)
        if mode == Mode.AUTO:
            return self._auto(s)
        return self._guided()

    def _takeoff(self, s: VehicleState) -> GuidanceTarget:
        home = self.home_ned_m or s.position_ned_m
        target_alt = -home[2] + self._takeoff_alt_m
        if self.altitude_above_home() >= self._takeoff_alt_m - 2.0:
            self._set_mode(Mode.LOITER, f"takeoff complete at {self._takeoff_alt_m:g} m")
            self._takeoff_alt_m = NAN
            return self._loiter_target()
        return GuidanceTarget(TargetKind.HEADING_HOLD, heading_rad=self._takeoff_heading,
                              altitude_m=target_alt)

    def _rtl(self, s: VehicleState) -> GuidanceTarget:
        home = self.home_ned_m or (0.0, 0.0, 0.0)
        alt = -home[2] + self._p("RTL_ALT")
        r = self._p("LOIT_RADIUS")
        dist = math.hypot(s.position_ned_m[0] - home[0], s.position_ned_m[1] - home[1])
        if not self._rtl_loitering and dist < r:
            self._rtl_loitering = True
            self._event("RTL: home reached, loitering")
        pos = (home[0], home[1], -alt)
        if self._rtl_loitering:
            return GuidanceTarget(TargetKind.LOITER_CIRCLE, position_ned_m=pos, altitude_m=alt,
                                  radius_m=r)
        return GuidanceTarget(TargetKind.POSITION, position_ned_m=pos, altitude_m=alt)

    def item_ned(self, item: MissionItem) -> Vec3:
        """A mission item's position in local NED (relative altitudes about home)."""
        home = self.home_ned_m or (0.0, 0.0, 0.0)
        if item.frame == FRAME_LOCAL_NED:
            return (item.x, item.y, item.z)
        n, e, d = self.origin.to_ned(item.x, item.y, item.z)
        if item.frame in (FRAME_GLOBAL_RELATIVE_ALT, FRAME_GLOBAL_RELATIVE_ALT_INT):
            d = home[2] - item.z
        return (n, e, d)

    def _auto(self, s: VehicleState) -> GuidanceTarget:
        # Skip the items we do not fly (DO_* commands), each reported once.
        while self.mission_seq < len(self.mission):
            item = self.mission[self.mission_seq]
            if item.command in MISSION_NAV_COMMANDS:
                break
            self._event(f"Mission item {self.mission_seq}: command {item.command} skipped", 4)
            self.mission_seq += 1
        if self.mission_seq >= len(self.mission):
            self.mission_complete = True
            self._set_mode(Mode.RTL, "mission complete")
            return self._rtl(s)
        item = self.mission[self.mission_seq]
        if item.command == CMD_NAV_RETURN_TO_LAUNCH:
            self.mission_complete = True
            self._set_mode(Mode.RTL, f"mission item {self.mission_seq}: return to launch")
            return self._rtl(s)
        if item.command == CMD_NAV_TAKEOFF:
            home = self.home_ned_m or s.position_ned_m
            alt = item.z if item.frame in (FRAME_GLOBAL_RELATIVE_ALT,
                                           FRAME_GLOBAL_RELATIVE_ALT_INT) else -self.item_ned(
                item)[2] + home[2]
            alt = alt if math.isfinite(alt) and alt > 0 else self._p("TKOFF_ALT")
            if self.altitude_above_home() >= alt - 2.0:
                self._advance()
                return self._auto(s)
            if not math.isfinite(self._takeoff_heading):
                self._takeoff_heading = s.heading_rad
            return GuidanceTarget(TargetKind.HEADING_HOLD, heading_rad=self._takeoff_heading,
                                  altitude_m=-home[2] + alt)
        p = self.item_ned(item)
        if item.command == CMD_NAV_LOITER_UNLIM:
            radius = item.param3 if math.isfinite(item.param3) and item.param3 != 0 else \
                self._p("LOIT_RADIUS")
            return GuidanceTarget(TargetKind.LOITER_CIRCLE, position_ned_m=p, altitude_m=-p[2],
                                  radius_m=radius)
        accept = item.param2 if math.isfinite(item.param2) and item.param2 > 0 else \
            self._p("WP_RADIUS")
        if math.hypot(s.position_ned_m[0] - p[0], s.position_ned_m[1] - p[1]) < accept:
            self._advance()
            return self._auto(s)
        return GuidanceTarget(TargetKind.POSITION, position_ned_m=p, altitude_m=-p[2])

    def _advance(self) -> None:
        self._event(f"Reached mission item {self.mission_seq}")
        self.mission_seq += 1
        self._takeoff_heading = NAN

    def _guided(self) -> GuidanceTarget:
        if self._guided_target is not None:
            return self._guided_target
        sp = self._setpoint
        if sp is None or not self._setpoint_since_guided:
            return self._loiter_target()
        alt = -sp.position_ned_m[2] if sp.use_position[2] else self._loiter_alt
        if any(sp.use_accel):
            return GuidanceTarget(
                TargetKind.ACCELERATION,
                position_ned_m=_masked(sp.position_ned_m, sp.use_position),
                velocity_ned_m_s=_masked(sp.velocity_ned_m_s, sp.use_velocity),
                accel_ned_m_s2=_masked(sp.accel_ned_m_s2, sp.use_accel),
                altitude_m=alt,
                heading_rad=sp.yaw_rad if sp.use_yaw else NAN,
            )
        if sp.use_position[0] and sp.use_position[1]:
            return GuidanceTarget(
                TargetKind.POSITION, position_ned_m=_masked(sp.position_ned_m, sp.use_position),
                velocity_ned_m_s=_masked(sp.velocity_ned_m_s, sp.use_velocity), altitude_m=alt)
        v = sp.velocity_ned_m_s
        if sp.use_velocity[0] and sp.use_velocity[1] and math.hypot(v[0], v[1]) > 0.1:
            return GuidanceTarget(
                TargetKind.HEADING_HOLD, heading_rad=_wrap_pi(math.atan2(v[1], v[0])),
                velocity_ned_m_s=_masked(v, sp.use_velocity), altitude_m=alt,
                speed_m_s=math.hypot(v[0], v[1]))
        return self._loiter_target()


def _masked(v: Vec3, use: tuple[bool, bool, bool]) -> Vec3:
    return (v[0] if use[0] else NAN, v[1] if use[1] else NAN, v[2] if use[2] else NAN)
