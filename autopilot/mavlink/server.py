"""The autopilot's MAVLink server: identity, telemetry, parameters, commands, missions, setpoints.

Library code driven by simulated time and free of sockets: the process hands received bytes to
:meth:`MavlinkServer.handle` and calls :meth:`MavlinkServer.poll` every tick; both return the frames
to send as ``(link name, bytes)``. One :class:`~autopilot.mavlink.codec.MavlinkCodec` per link
(MAVLink sequence numbers are per link), all with sysid = instance + 1, compid 1.

Frames not addressed to us are routed to the other links as mavlink-router does, so a GCS reaches
the companion computer (compid 191) through the autopilot. See docs/mavlink.md for the full list of
messages, commands, rates and the reasons behind them.

The process loop, once per inner-loop tick (simulated time ``now_us``)::

    out = commander.step(now_us, estimate)            # modes, failsafes -> target, events
    controls = inner_loop(out.target, estimate)       # (the control package)
    links.send(server.poll(now_us, estimate, out, gps=last_fix, throttle=controls.throttle))
    for link, data in links.wait(0.0):                # UdpLinks, non-blocking
        links.send(server.handle(link, data, now_us))
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

from pymavlink.dialects.v20 import development as mavlink

import autopilot
from autopilot.commander import (
    MODE_FROM_STANDARD,
    STANDARD_MODE,
    Commander,
    CommanderOutput,
    GuidanceTarget,
    Mode,
    Result,
)
from autopilot.errors import ParamError, SigningError
from autopilot.geo import GeoOrigin
from autopilot.mavlink import ftp
from autopilot.mavlink.codec import MavlinkCodec
from autopilot.mavlink.missions import FENCE, MISSION, RALLY, MissionProtocol
from autopilot.mavlink.signing import Signing
from autopilot.msg.commands import ManualInput, MissionItem, Reposition, Setpoint, Takeoff
from autopilot.msg.sensors import GpsFix
from autopilot.params import Param, ParamStore

Vec3 = tuple[float, float, float]
Out = tuple[str, bytes]
"""(link name, frame bytes) to send."""

COMPID_AUTOPILOT = 1
COMPID_ONBOARD = 191
ARM_FORCE_MAGIC = 21196  # MAV_CMD_COMPONENT_ARM_DISARM param2 that skips the checks

CAPABILITIES = (
    mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_INT
    | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
    # Parameters travel as plain float values (INT32 ones converted by value); neither
    # PARAM_ENCODE_BYTEWISE nor PARAM_ENCODE_C_CAST is claimed.
    | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
    | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
    | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_GLOBAL_INT
    | mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_FENCE
    | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_RALLY
)
"""AUTOPILOT_VERSION.capabilities: only what is implemented and tested."""

SENSORS_PRESENT = (
    mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO | mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL
    | mavlink.MAV_SYS_STATUS_SENSOR_3D_MAG | mavlink.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
    | mavlink.MAV_SYS_STATUS_SENSOR_DIFFERENTIAL_PRESSURE | mavlink.MAV_SYS_STATUS_SENSOR_GPS
    | mavlink.MAV_SYS_STATUS_AHRS | mavlink.MAV_SYS_STATUS_SENSOR_BATTERY
    | mavlink.MAV_SYS_STATUS_PREARM_CHECK | mavlink.MAV_SYS_STATUS_GEOFENCE
)
_ESTIMATE_BITS = (
    mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO | mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL
    | mavlink.MAV_SYS_STATUS_SENSOR_3D_MAG | mavlink.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
    | mavlink.MAV_SYS_STATUS_SENSOR_DIFFERENTIAL_PRESSURE | mavlink.MAV_SYS_STATUS_AHRS
)

M = mavlink  # short alias for message ids below
DEFAULT_RATES_HZ: dict[int, float] = {
    M.MAVLINK_MSG_ID_HEARTBEAT: 1.0,
    M.MAVLINK_MSG_ID_SYS_STATUS: 1.0,
    M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 5.0,
    M.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 5.0,
    M.MAVLINK_MSG_ID_ATTITUDE: 10.0,
    M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: 10.0,
    M.MAVLINK_MSG_ID_VFR_HUD: 4.0,
    M.MAVLINK_MSG_ID_GPS_RAW_INT: 2.0,
    M.MAVLINK_MSG_ID_HOME_POSITION: 0.5,
    M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 1.0,
    M.MAVLINK_MSG_ID_BATTERY_STATUS: 0.5,
    M.MAVLINK_MSG_ID_MISSION_CURRENT: 1.0,
    M.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED: 2.0,
    M.MAVLINK_MSG_ID_POSITION_TARGET_GLOBAL_INT: 2.0,
    M.MAVLINK_MSG_ID_CURRENT_MODE: 1.0,
}
"""Default stream rates per link (any of them changes with MAV_CMD_SET_MESSAGE_INTERVAL)."""

_MODE_STREAMS = (M.MAVLINK_MSG_ID_HEARTBEAT, M.MAVLINK_MSG_ID_CURRENT_MODE)
"""Streams sent at once on a mode change, whatever their phase."""

DATA_STREAMS: dict[int, tuple[int, ...]] = {
    # As ArduPilot's GCS_MAVLINK streams group them (libraries/GCS_MAVLink, ArduPlane
    # GCS_Mavlink.cpp), limited to the messages we produce; marked (+) are our additions to a
    # group so that REQUEST_DATA_STREAM(ALL) covers every stream.
    M.MAV_DATA_STREAM_EXTENDED_STATUS: (
        M.MAVLINK_MSG_ID_SYS_STATUS, M.MAVLINK_MSG_ID_MISSION_CURRENT,
        M.MAVLINK_MSG_ID_GPS_RAW_INT, M.MAVLINK_MSG_ID_POSITION_TARGET_GLOBAL_INT,
        M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE,  # (+)
        M.MAVLINK_MSG_ID_CURRENT_MODE,  # (+)
    ),
    M.MAV_DATA_STREAM_POSITION: (
        M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, M.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
        M.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED,  # (+)
    ),
    M.MAV_DATA_STREAM_EXTRA1: (
        M.MAVLINK_MSG_ID_ATTITUDE,
        M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION,  # (+)
    ),
    M.MAV_DATA_STREAM_EXTRA2: (M.MAVLINK_MSG_ID_VFR_HUD,),
    M.MAV_DATA_STREAM_EXTRA3: (
        M.MAVLINK_MSG_ID_BATTERY_STATUS,
        M.MAVLINK_MSG_ID_HOME_POSITION,  # (+)
    ),
    # RAW_SENSORS, RC_CHANNELS, RAW_CONTROLLER: ArduPilot's members of these (RAW_IMU,
    # SCALED_PRESSURE, RC_CHANNELS, SERVO_OUTPUT_RAW, ...) are not produced.
    M.MAV_DATA_STREAM_RAW_SENSORS: (),
    M.MAV_DATA_STREAM_RC_CHANNELS: (),
    M.MAV_DATA_STREAM_RAW_CONTROLLER: (),
}
DATA_STREAMS[M.MAV_DATA_STREAM_ALL] = tuple(
    i for ids in DATA_STREAMS.values() for i in ids)

PARAMS = (
    Param("BATT_CAPACITY", 5000.0, "mAh", 100.0, 100000.0, "Simulated battery capacity"),
    Param("BATT_CELLS", 4, "", 1, 14, "Simulated battery: LiPo cells in series", int),
    Param("BATT_I_MAX", 40.0, "A", 1.0, 500.0,
          "Simulated battery: current at full throttle (1 A idle avionics on top)"),
)

STATUSTEXT_LEN = 50
SETPOINT_WARN_US = 1_000_000
"""At most one STATUSTEXT per this much simulated time about rejected setpoints (a 20 Hz stream
of bad setpoints must not flood the GCS); every rejection is still counted."""


class TelemetryState(Protocol):
    """What telemetry reads of the estimate (the estimator's VehicleEstimate fits).

    ``rates_body_rad_s`` is read when the object has it (ATTITUDE rates), else zero.
    """

    @property
    def position_ned_m(self) -> Vec3: ...
    @property
    def velocity_ned_m_s(self) -> Vec3: ...
    @property
    def attitude_q(self) -> tuple[float, float, float, float]: ...
    @property
    def euler_rad(self) -> Vec3: ...
    @property
    def airspeed_m_s(self) -> float: ...
    @property
    def heading_rad(self) -> float: ...
    @property
    def gps_ok(self) -> bool: ...


@dataclass
class ServerStats:
    """Counters of everything refused or odd; never silent."""

    frames_in: int = 0
    bad_values: int = 0
    """Well-formed frames with refused values (NaN, out of range, wrong frame)."""
    setpoints_rejected: int = 0
    commands: int = 0
    unsupported_commands: int = 0
    param_unknown: int = 0
    param_refused: int = 0
    routed: int = 0
    unroutable: int = 0
    handler_errors: int = 0
    """Exceptions caught while handling a frame (a bug: the tests require 0)."""
    last_error: str = ""
    by_type: dict[str, int] = field(default_factory=dict)


class SimBattery:
    """A simple LiPo: current from throttle, charge integrated in simulated time."""

    def __init__(self, params: ParamStore) -> None:
        self.params = params
        self.consumed_mah = 0.0
        self.current_a = 0.0
        self._last_us: int | None = None

    def update(self, now_us: int, armed: bool, throttle: float) -> None:
        """Integrate the draw since the last call."""
        dt = 0.0 if self._last_us is None else max(0.0, (now_us - self._last_us) * 1e-6)
        self._last_us = now_us
        thr = min(1.0, max(0.0, throttle)) if math.isfinite(throttle) else 0.0
        self.current_a = 1.0 + (thr * float(self.params.get("BATT_I_MAX")) if armed else 0.0)
        self.consumed_mah += self.current_a * dt / 3.6

    @property
    def remaining(self) -> float:
        """Fraction of capacity left, in [0, 1]."""
        cap = float(self.params.get("BATT_CAPACITY"))
        return max(0.0, 1.0 - self.consumed_mah / cap)

    def cell_voltages(self) -> list[float]:
        """Per-cell voltage: 4.2 V full to 3.5 V empty, with a small sag under load."""
        cells = int(self.params.get("BATT_CELLS"))
        v = 3.5 + 0.7 * self.remaining - 0.002 * self.current_a / max(1, cells)
        return [v] * cells


def _f(v: float, default: float = float("nan")) -> float:
    v = float(v)
    return v if math.isfinite(v) else default


PX4_AUTO_SUB_MODES: dict[int, dict[int, Mode]] = {
    4: {2: Mode.TAKEOFF, 3: Mode.LOITER, 4: Mode.AUTO, 5: Mode.RTL},
}
"""DO_SET_MODE param2 = PX4 main mode AUTO (4), param3 = its sub mode -> our mode.

MAVSDK sets modes this way for every autopilot that is not ArduPilot (``make_command_px4_mode``
in MAVSDK ``system_impl.cpp``): Action.hold() and return_to_launch() (tested in
tests/conformance), the mission and takeoff modes likewise.
Only AUTO with a non-zero sub mode is taken, since ArduPilot-style clients (MAVProxy) send our
ArduPlane number in param2 with param3 = 0, and PX4's main-only modes (MANUAL 1, OFFBOARD 6,
STABILIZED 7) are ArduPlane's CIRCLE, FBWB and CRUISE numbers, which we refuse.
"""


def _i(v: float, default: int = 0) -> int:
    v = float(v)
    return int(round(v)) if math.isfinite(v) and abs(v) < 2**31 else default


def _text(v: Any) -> str:
    if isinstance(v, bytes):
        v = v.decode("ascii", "replace")
    return str(v).split("\x00", 1)[0]


@dataclass(frozen=True, slots=True)
class _Cmd:
    """COMMAND_LONG and COMMAND_INT in one form."""

    command: int
    params: tuple[float, float, float, float, float, float, float]
    frame: int | None
    """COMMAND_INT's frame; None for COMMAND_LONG."""
    x_int: int = 0
    y_int: int = 0


class MavlinkServer:
    """The MAVLink side of one autopilot.

    Parameters
    ----------
    instance
        Aircraft number i; sysid = i + 1.
    params
        The process's live parameter store (served by the parameter protocol).
    commander
        The mode logic the requests go to.
    origin
        The swarm origin (local NED <-> WGS-84).
    links
        Names of the links frames come from and go to (routing is between these).
    param_path
        When set, parameters are loaded from it at start (if it exists) and saved after each
        accepted PARAM_SET.
    signing
        MAVLink 2 signing (autopilot/mavlink/signing.py), shared by every link; each link
        signs with its index as link id. None: no signing, and SETUP_SIGNING is refused.
    """

    def __init__(
        self,
        instance: int,
        params: ParamStore,
        commander: Commander,
        origin: GeoOrigin,
        links: Sequence[str] = ("gcs", "companion"),
        param_path: Path | None = None,
        signing: Signing | None = None,
    ) -> None:
        self.sysid = instance + 1
        self.compid = COMPID_AUTOPILOT
        self.params = params
        self.commander = commander
        self.origin = origin
        self.links = tuple(links)
        self.codecs = {ln: MavlinkCodec(self.sysid, self.compid, mavlink) for ln in self.links}
        self.signing = signing
        if signing is not None:
            for link_id, ln in enumerate(self.links):
                self.codecs[ln].attach_signing(signing, link_id)
        self._sign_rejected_seen = 0
        self._last_sign_warn_us = -SETPOINT_WARN_US
        self.stats = ServerStats()
        self.param_path = param_path
        self.missions = MissionProtocol({ln: c.mav for ln, c in self.codecs.items()},
                                        self._mission_commit)
        self.battery = SimBattery(params)
        self.intervals_us: dict[str, dict[int, int]] = {
            ln: {mid: round(1e6 / hz) for mid, hz in DEFAULT_RATES_HZ.items()}
            for ln in self.links
        }
        """Per link, message id -> interval (us); -1 disabled."""
        self._due: dict[str, dict[int, int]] = {ln: {} for ln in self.links}
        # Per link, the earliest due time of its streams (None: unknown, scan them all).
        self._next_due: dict[str, int | None] = {ln: None for ln in self.links}
        # (n, e, d, heading) of the last state built -> its lat, lon, alt, heading in degrees
        self._geo: tuple[tuple[float, ...], float, float, float, float] | None = None
        self.seen: dict[tuple[int, int], str] = {}
        """(sysid, compid) of every peer -> the link it was last heard on."""
        self._state: TelemetryState | None = None
        self._out: CommanderOutput | None = None
        self._gps: GpsFix | None = None
        self._throttle = 0.0
        self._manual = ManualInput(0, 0.0, 0.0, 0.0, 0.0)
        self._last_setpoint_warn_us = -SETPOINT_WARN_US
        self._last_mode: Mode | None = None
        self._statustext_id = 0
        self._pending_text: list[tuple[int, str]] = []
        self.load_problems: list[str] = []
        self.setpoint_boot_ms: dict[str, int] = {}
        """Per link, time_boot_ms of the newest SET_POSITION_TARGET_LOCAL_NED received."""
        if param_path is not None and param_path.exists():
            self.load_problems = params.load(param_path)
            for p in self.load_problems:
                self._pending_text.append((mavlink.MAV_SEVERITY_WARNING, f"params: {p}"))

    # -- public driving API -----------------------------------------------------------------
    def handle(self, link: str, data: bytes, now_us: int, datagram: bool = True) -> list[Out]:
        """Parse bytes received on ``link``; return the replies and routed frames to send.

        ``datagram``: ``data`` is one whole UDP datagram, so a partial frame at its end is
        garbage (dropped and counted) rather than the start of the next read (a stream link).
        """
        out: list[Out] = []
        codec = self.codecs[link]
        frames = codec.frames(data)
        if datagram:
            frames += codec.flush_frames()
        if self.signing is not None:
            out += _signing_notice(self, link, now_us)
        for m in frames:
            self.stats.frames_in += 1
            kind = m.get_type()
            self.stats.by_type[kind] = self.stats.by_type.get(kind, 0) + 1
            try:
                out += self._dispatch(link, m, now_us)
            except Exception as exc:  # noqa: BLE001 - one bad frame must never stop the autopilot
                self.stats.handler_errors += 1
                self.stats.last_error = f"{kind}: {type(exc).__name__}: {exc}"
        return out

    def poll(
        self,
        now_us: int,
        state: TelemetryState | None,
        output: CommanderOutput | None = None,
        gps: GpsFix | None = None,
        throttle: float = 0.0,
    ) -> list[Out]:
        """Advance to ``now_us``: streams due, event STATUSTEXTs, mission retries.

        Parameters
        ----------
        state
            The latest estimate (None while not valid).
        output
            This tick's commander output (its events become STATUSTEXT).
        gps
            The latest GPS fix, for GPS_RAW_INT (derived from ``state`` when None).
        throttle
            The throttle command in [0, 1] (VFR_HUD, simulated battery).
        """
        self._state, self._gps, self._throttle = state, gps, throttle
        if output is not None:
            self._out = output
        armed = self.commander.armed
        self.battery.update(now_us, armed, throttle)
        out: list[Out] = []
        for sev, text in self._pending_text:
            out += self._statustext_all(sev, text)
        self._pending_text = []
        if output is not None:
            for ev in output.events:
                out += self._statustext_all(ev.severity, ev.text)
        mode = self.commander.mode
        mode_changed = self._last_mode is not None and mode != self._last_mode
        self._last_mode = mode
        # A message due on several links in this poll is built once (the encoders are pure:
        # the link's codec only frames it, with its own sequence number).
        built: dict[int, Any] = {}
        for ln in self.links:
            nxt = self._next_due.get(ln)
            if nxt is not None and now_us < nxt and not mode_changed:
                continue  # nothing due on this link (the usual tick: streams run <= 10 Hz)
            codec = self.codecs[ln]
            due = self._due[ln]
            nxt = None
            for mid, iv in self.intervals_us[ln].items():
                if iv <= 0:
                    continue
                t = due.get(mid)
                if t is not None and now_us < t and not (
                        mode_changed and mid in _MODE_STREAMS):
                    if nxt is None or t < nxt:
                        nxt = t
                    continue
                # Keep the phase, but never burst to catch up after a stall.
                t = t + iv if t is not None and now_us - t < iv else now_us + iv
                due[mid] = t
                if nxt is None or t < nxt:
                    nxt = t
                try:
                    if mid in built:
                        msg = built[mid]
                    else:
                        msg = built[mid] = self._build(mid, codec.mav, now_us)
                    if msg is not None:
                        out.append((ln, codec.pack(msg)))
                except Exception as exc:  # noqa: BLE001 - a value out of a field's range
                    # must not stop the autopilot (a bug: the tests require 0; fuzzing found one)
                    self.stats.handler_errors += 1
                    self.stats.last_error = f"stream {mid}: {type(exc).__name__}: {exc}"
                    built[mid] = None
            self._next_due[ln] = nxt
        for ln, msg in self.missions.poll(now_us):
            out.append((ln, self.codecs[ln].pack(msg)))
        return out

    def set_interval(self, link: str, msg_id: int, interval_us: int) -> bool:
        """Set a stream's interval on one link (-1 off, 0 default); False if not a stream."""
        if msg_id not in DEFAULT_RATES_HZ:
            return False
        if interval_us == 0:
            interval_us = round(1e6 / DEFAULT_RATES_HZ[msg_id])
        interval_us = interval_us if interval_us > 0 else -1
        if self.intervals_us[link].get(msg_id) == interval_us:
            return True  # a repeated request keeps the stream's phase (lockstep determinism)
        self.intervals_us[link][msg_id] = interval_us
        self._due[link].pop(msg_id, None)
        self._next_due[link] = None
        return True

    def statustext(self, severity: int, text: str) -> list[Out]:
        """STATUSTEXT to every link (chunked past 50 characters, MAVLink 2 style)."""
        return self._statustext_all(severity, text)

    # -- dispatch ---------------------------------------------------------------------------
    def _dispatch(self, link: str, m: Any, now_us: int) -> list[Out]:
        src = (m.get_srcSystem(), m.get_srcComponent())
        if src == (self.sysid, self.compid):
            return []  # our own frame echoed back (a loop in the network): ignore it
        self.seen[src] = link
        tsys = int(getattr(m, "target_system", getattr(m, "target", 0)) or 0)
        tcomp = int(getattr(m, "target_component", 0) or 0)
        out = self._route(link, m, tsys, tcomp)
        if tsys not in (0, self.sysid) or tcomp not in (0, self.compid):
            return out
        kind = m.get_type()
        handler = self._handlers.get(kind)
        if handler is not None:
            out += handler(self, link, m, now_us)
        return out

    def _route(self, link: str, m: Any, tsys: int, tcomp: int) -> list[Out]:
        """mavlink-router's rule: broadcasts go everywhere else, targeted frames to the links
        where the target was heard."""
        if tsys == self.sysid and tcomp == self.compid:
            return []
        if m.get_msgId() == mavlink.MAVLINK_MSG_ID_SETUP_SIGNING:
            return []  # it carries a secret key: never forwarded to another link
        if tsys == 0:
            dest = [ln for ln in self.links if ln != link]
        elif tcomp == 0:
            dest = sorted({ln for (s, _), ln in self.seen.items() if s == tsys and ln != link})
        else:
            ln = self.seen.get((tsys, tcomp))
            dest = [ln] if ln is not None and ln != link else []
        if not dest:
            if tsys not in (0, self.sysid) or tcomp not in (0, self.compid):
                self.stats.unroutable += 1
            return []
        raw = bytes(m.get_msgbuf())
        self.stats.routed += len(dest)
        return [(ln, raw) for ln in dest]

    def _send(self, link: str, msg: Any) -> Out:
        return (link, self.codecs[link].pack(msg))

    def _statustext_all(self, severity: int, text: str) -> list[Out]:
        out: list[Out] = []
        chunks = [text[i:i + STATUSTEXT_LEN] for i in range(0, max(1, len(text)),
                                                             STATUSTEXT_LEN)] or [""]
        if len(chunks) > 1:
            self._statustext_id = self._statustext_id % 65535 + 1
        sid = self._statustext_id if len(chunks) > 1 else 0
        for ln in self.links:
            mav = self.codecs[ln].mav
            for n, c in enumerate(chunks):
                out.append(self._send(ln, mav.statustext_encode(severity, c.encode(), sid, n)))
        return out

    def _text_to(self, link: str, severity: int, text: str) -> list[Out]:
        """STATUSTEXT, split into 50-byte chunks with one id (MAVLink 2 chunking) if longer."""
        mav = self.codecs[link].mav
        raw = text.encode()
        if len(raw) <= STATUSTEXT_LEN:
            return [self._send(link, mav.statustext_encode(severity, raw))]
        self._statustext_id = self._statustext_id % 65535 + 1
        chunks = [raw[k:k + STATUSTEXT_LEN] for k in range(0, len(raw), STATUSTEXT_LEN)]
        return [self._send(link, mav.statustext_encode(severity, c, self._statustext_id, n))
                for n, c in enumerate(chunks[:255])]

    # -- heartbeat / time -------------------------------------------------------------------
    def _on_heartbeat(self, link: str, m: Any, now_us: int) -> list[Out]:
        # With signing on, an unsigned (read-only) GCS's heartbeat must not hold off the
        # GCS-loss failsafe: anyone could send one.
        if m.type == mavlink.MAV_TYPE_GCS and (self.signing is None or self.signing.trusted(m)):
            self.commander.gcs_heartbeat(now_us)
        return []

    def _on_timesync(self, link: str, m: Any, now_us: int) -> list[Out]:
        if m.tc1 != 0:
            return []  # a reply to someone else's request
        mav = self.codecs[link].mav
        return [self._send(link, mav.timesync_encode(now_us * 1000, m.ts1))]

    # -- parameters -------------------------------------------------------------------------
    def _param_value(self, mav: Any, name: str) -> Any:
        p = self.params.table[name]
        ptype = mavlink.MAV_PARAM_TYPE_INT32 if p.type is int else mavlink.MAV_PARAM_TYPE_REAL32
        return mav.param_value_encode(name.encode(), float(self.params.get(name)), ptype,
                                      len(self.params.table), self.params.table.index(name))

    def _on_param_request_list(self, link: str, m: Any, now_us: int) -> list[Out]:
        mav = self.codecs[link].mav
        return [self._send(link, self._param_value(mav, n)) for n in self.params.table.names()]

    def _on_param_request_read(self, link: str, m: Any, now_us: int) -> list[Out]:
        names = self.params.table.names()
        idx = int(m.param_index)
        name = names[idx] if 0 <= idx < len(names) else None
        if idx < 0:
            pid = _text(m.param_id)
            name = pid if pid in self.params.table else None
        if name is None:
            self.stats.param_unknown += 1
            return []  # unknown: no PARAM_VALUE, as PX4 and ArduPilot (the client times out)
        return [self._send(link, self._param_value(self.codecs[link].mav, name))]

    def _on_param_set(self, link: str, m: Any, now_us: int) -> list[Out]:
        name = _text(m.param_id)
        if name not in self.params.table:
            self.stats.param_unknown += 1
            return self._text_to(link, mavlink.MAV_SEVERITY_WARNING,
                                 f"PARAM_SET: unknown parameter {name}")
        try:
            self.params.set(name, m.param_value)
        except ParamError as exc:
            self.stats.param_refused += 1
            # The unchanged value is echoed, so the GCS shows what is really in force.
            return [self._send(link, self._param_value(self.codecs[link].mav, name)),
                    *self._text_to(link, mavlink.MAV_SEVERITY_WARNING, str(exc))]
        if self.param_path is not None:
            try:
                self.params.save(self.param_path)
            except OSError as exc:
                self._pending_text.append((mavlink.MAV_SEVERITY_ERROR,
                                           f"params not saved: {exc}"))
        # Echo to every link so every connected GCS stays in sync (as PX4 does).
        return [self._send(ln, self._param_value(self.codecs[ln].mav, name))
                for ln in self.links]

    # -- commands ---------------------------------------------------------------------------
    def _on_command_long(self, link: str, m: Any, now_us: int) -> list[Out]:
        c = _Cmd(int(m.command), (m.param1, m.param2, m.param3, m.param4, m.param5, m.param6,
                                  m.param7), None)
        return self._command(link, m, c, now_us)

    def _on_command_int(self, link: str, m: Any, now_us: int) -> list[Out]:
        c = _Cmd(int(m.command), (m.param1, m.param2, m.param3, m.param4,
                                  float(m.x), float(m.y), m.z), int(m.frame), int(m.x), int(m.y))
        return self._command(link, m, c, now_us)

    def _command(self, link: str, m: Any, c: _Cmd, now_us: int) -> list[Out]:
        self.stats.commands += 1
        handler = self._commands.get(c.command)
        extra: list[Out] = []
        if handler is None:
            self.stats.unsupported_commands += 1
            result = mavlink.MAV_RESULT_UNSUPPORTED
        else:
            try:
                result, extra = handler(self, link, c, now_us)
            except Exception as exc:  # noqa: BLE001 - answer FAILED rather than stay silent
                self.stats.handler_errors += 1
                self.stats.last_error = f"command {c.command}: {type(exc).__name__}: {exc}"
                result, extra = mavlink.MAV_RESULT_FAILED, []
        mav = self.codecs[link].mav
        ack = mav.command_ack_encode(c.command, result, 0, 0, m.get_srcSystem(),
                                     m.get_srcComponent())
        # The ACK first, then what the command produced (REQUEST_MESSAGE's message), as PX4.
        # The handler framed those before the ACK: frame them again after it, so sequence
        # numbers and signing timestamps rise in sending order (or a signing peer drops them
        # as replays).
        first = self._send(link, ack)
        return [first, *((ln, self.codecs[ln].repack(b)) for ln, b in extra)]

    def _result(self, link: str, r: Result, denied: int = mavlink.MAV_RESULT_DENIED
                ) -> tuple[int, list[Out]]:
        if r.ok:
            return mavlink.MAV_RESULT_ACCEPTED, []
        return denied, self._text_to(link, mavlink.MAV_SEVERITY_CRITICAL, r.reason)

    def _cmd_arm(self, link: str, c: _Cmd, now_us: int) -> tuple[int, list[Out]]:
        p1 = _f(c.params[0])
        if p1 not in (0.0, 1.0):
            return mavlink.MAV_RESULT_DENIED, self._text_to(
                link, mavlink.MAV_SEVERITY_WARNING, f"ARM_DISARM: param1 {p1} is not 0 or 1")
        force = _i(c.params[1]) == ARM_FORCE_MAGIC
        return self._result(link, self.commander.request_arm(p1 == 1.0, now_us, force))

    def _cmd_set_mode(self, link: str, c: _Cmd, now_us: int) -> tuple[int, list[Out]]:
        base = _i(c.params[0])
        if not base & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return mavlink.MAV_RESULT_DENIED, self._text_to(
                link, mavlink.MAV_SEVERITY_WARNING,
                "DO_SET_MODE: only custom modes (base_mode flag 1) are supported")
        custom = _i(c.params[1], -1)
        px4 = PX4_AUTO_SUB_MODES.get(custom, {}).get(_i(c.params[2]))
        return self._result(link, self.commander.request_mode(
            custom if px4 is None else px4, now_us, link))

    def _cmd_set_standard_mode(self, link: str, c: _Cmd, now_us: int) -> tuple[int, list[Out]]:
        std = _i(c.params[0], -1)
        mode = MODE_FROM_STANDARD.get(std)
        if mode is None:
            return mavlink.MAV_RESULT_DENIED, self._text_to(
                link, mavlink.MAV_SEVERITY_WARNING, f"standard mode {std} not supported")
        return self._result(link, self.commander.request_mode(mode, now_us, "standard mode"))

    def _cmd_takeoff(self, link: str, c: _Cmd, now_us: int) -> tuple[int, list[Out]]:
        alt = _f(c.params[6])
        if math.isfinite(alt) and c.frame in (mavlink.MAV_FRAME_GLOBAL,
                                              mavlink.MAV_FRAME_GLOBAL_INT):
            alt = alt - self._home_amsl()  # AMSL given: make it relative to home
        return self._result(link, self.commander.takeoff(Takeoff(alt), now_us))

    def _cmd_reposition(self, link: str, c: _Cmd, now_us: int) -> tuple[int, list[Out]]:
        p = c.params
        if c.frame is None:
            lat, lon, frame = _f(p[4]), _f(p[5]), mavlink.MAV_FRAME_GLOBAL
        else:
            # COMMAND_INT: x = y = 0 means "keep the current position" (no NaN in an int).
            keep = c.x_int == 0 and c.y_int == 0
            lat = float("nan") if keep else c.x_int * 1e-7
            lon = float("nan") if keep else c.y_int * 1e-7
            frame = c.frame
        alt = _f(p[6])
        if frame not in (mavlink.MAV_FRAME_GLOBAL, mavlink.MAV_FRAME_GLOBAL_INT,
                         mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT,
                         mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT):
            return mavlink.MAV_RESULT_DENIED, self._text_to(
                link, mavlink.MAV_SEVERITY_WARNING, f"DO_REPOSITION: frame {frame} unsupported")
        if not (-90 <= _f(lat, 0) <= 90 and -180 <= _f(lon, 0) <= 180):
            return mavlink.MAV_RESULT_DENIED, []
        if math.isfinite(lat) and math.isfinite(lon):
            n, e, _ = self.origin.to_ned(lat, lon, self.origin.alt_m)
        else:
            n = e = float("nan")
        d = float("nan")
        if math.isfinite(alt):
            relative = frame in (mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT,
                                 mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT)
            d = self._home_d() - alt if relative else self.origin.alt_m - alt
        r = Reposition((n, e, d), radius_m=_f(p[2]), ground_speed_m_s=_f(p[0]))
        return self._result(link, self.commander.reposition(r, now_us))

    def _cmd_rtl(self, link: str, c: _Cmd, now_us: int) -> tuple[int, list[Out]]:
        return self._result(link, self.commander.request_mode(Mode.RTL, now_us, "RTL command"))

    def _cmd_mission_start(self, link: str, c: _Cmd, now_us: int) -> tuple[int, list[Out]]:
        first = _i(c.params[0])
        if first > 0:
            r = self.commander.set_mission_current(first, now_us)
            if not r.ok:
                return self._result(link, r)
        return self._result(link, self.commander.request_mode(Mode.AUTO, now_us,
                                                              "MISSION_START"))

    def _cmd_set_mission_current(self, link: str, c: _Cmd, now_us: int
                                 ) -> tuple[int, list[Out]]:
        r = self.commander.set_mission_current(_i(c.params[0], -1), now_us)
        res, extra = self._result(link, r)
        if r.ok:
            msg = self._build(M.MAVLINK_MSG_ID_MISSION_CURRENT, self.codecs[link].mav, now_us)
            extra.append(self._send(link, msg))
        return res, extra

    def _cmd_set_message_interval(self, link: str, c: _Cmd, now_us: int
                                  ) -> tuple[int, list[Out]]:
        mid, iv = _i(c.params[0], -1), _i(c.params[1], -2)
        if iv < -1 or not self.set_interval(link, mid, iv):
            return mavlink.MAV_RESULT_DENIED, []
        return self._interval_reply(link, mid)

    def _cmd_get_message_interval(self, link: str, c: _Cmd, now_us: int
                                  ) -> tuple[int, list[Out]]:
        return self._interval_reply(link, _i(c.params[0], -1))

    def _interval_reply(self, link: str, mid: int) -> tuple[int, list[Out]]:
        msg = self._interval_msg(link, mid)
        if msg is None:
            return mavlink.MAV_RESULT_DENIED, []
        return mavlink.MAV_RESULT_ACCEPTED, [msg]

    def _interval_msg(self, link: str, mid: int) -> Out | None:
        # interval 0 = "not available" (we do not stream it), -1 = disabled.
        if not 0 <= mid <= 0xFFFF:
            return None
        iv = self.intervals_us[link].get(mid, 0)
        return self._send(link, self.codecs[link].mav.message_interval_encode(mid, iv))

    def _cmd_request_message(self, link: str, c: _Cmd, now_us: int) -> tuple[int, list[Out]]:
        mid = _i(c.params[0], -1)
        mav = self.codecs[link].mav
        if mid == M.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            return mavlink.MAV_RESULT_ACCEPTED, [self._send(link, self._autopilot_version(mav))]
        if mid == M.MAVLINK_MSG_ID_AVAILABLE_MODES:
            return self._available_modes(link, _i(c.params[1]))
        if mid == M.MAVLINK_MSG_ID_MESSAGE_INTERVAL:
            return self._interval_reply(link, _i(c.params[1], -1))
        if mid in DEFAULT_RATES_HZ:
            msg = self._build(mid, mav, now_us)
            if msg is None:
                # HOME_POSITION before home is known: ask again later (MAVSDK does, every 2 s).
                return mavlink.MAV_RESULT_TEMPORARILY_REJECTED, []
            return mavlink.MAV_RESULT_ACCEPTED, [self._send(link, msg)]
        return mavlink.MAV_RESULT_UNSUPPORTED, []

    def _cmd_request_capabilities(self, link: str, c: _Cmd, now_us: int
                                  ) -> tuple[int, list[Out]]:
        mav = self.codecs[link].mav
        return mavlink.MAV_RESULT_ACCEPTED, [self._send(link, self._autopilot_version(mav))]

    def _cmd_get_home(self, link: str, c: _Cmd, now_us: int) -> tuple[int, list[Out]]:
        msg = self._build(M.MAVLINK_MSG_ID_HOME_POSITION, self.codecs[link].mav, now_us)
        if msg is None:
            return mavlink.MAV_RESULT_TEMPORARILY_REJECTED, []
        return mavlink.MAV_RESULT_ACCEPTED, [self._send(link, msg)]

    def _autopilot_version(self, mav: Any) -> Any:
        major, minor, patch = (int(x) for x in autopilot.__version__.split(".")[:3])
        # PX4/ArduPilot layout: major.minor.patch.type, type 0 = FIRMWARE_VERSION_TYPE_DEV.
        sw = major << 24 | minor << 16 | patch << 8
        return mav.autopilot_version_encode(
            CAPABILITIES, sw, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, self.sysid)

    def _available_modes(self, link: str, index: int) -> tuple[int, list[Out]]:
        modes = list(Mode)
        mav = self.codecs[link].mav
        if index == 0:
            picks = list(range(1, len(modes) + 1))
        elif 1 <= index <= len(modes):
            picks = [index]
        else:
            return mavlink.MAV_RESULT_DENIED, []
        out = []
        for i in picks:
            mode = modes[i - 1]
            out.append(self._send(link, mav.available_modes_encode(
                len(modes), i, STANDARD_MODE[mode], int(mode), 0, mode.name.encode())))
        return mavlink.MAV_RESULT_ACCEPTED, out

    def _on_set_mode(self, link: str, m: Any, now_us: int) -> list[Out]:
        # SET_MODE (deprecated, no ACK): older tools still send it.
        if not m.base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return []
        r = self.commander.request_mode(int(m.custom_mode), now_us, link)
        return [] if r.ok else self._text_to(link, mavlink.MAV_SEVERITY_CRITICAL, r.reason)

    # -- missions ---------------------------------------------------------------------------
    def _on_mission(self, link: str, m: Any, now_us: int) -> list[Out]:
        return [(ln, self.codecs[ln].pack(msg)) for ln, msg in
                self.missions.handle(link, m, now_us)]

    def _on_mission_set_current(self, link: str, m: Any, now_us: int) -> list[Out]:
        r = self.commander.set_mission_current(int(m.seq), now_us)
        if not r.ok:
            return self._text_to(link, mavlink.MAV_SEVERITY_WARNING, r.reason)
        msg = self._build(M.MAVLINK_MSG_ID_MISSION_CURRENT, self.codecs[link].mav, now_us)
        return [self._send(link, msg)]

    def _mission_commit(self, mission_type: int, items: list[MissionItem]) -> None:
        if mission_type == MISSION:
            self.commander.set_mission(items)
        elif mission_type == FENCE:
            self.commander.set_fence(items)
        elif mission_type == RALLY:
            self.commander.set_rally(items)

    # -- setpoints and sticks ---------------------------------------------------------------
    def _reject(self, link: str, now_us: int, reason: str) -> list[Out]:
        self.stats.bad_values += 1
        self.stats.setpoints_rejected += 1
        if now_us - self._last_setpoint_warn_us < SETPOINT_WARN_US:
            return []
        self._last_setpoint_warn_us = now_us
        return self._text_to(link, mavlink.MAV_SEVERITY_WARNING, reason)

    def _on_sp_local(self, link: str, m: Any, now_us: int) -> list[Out]:
        if m.coordinate_frame != mavlink.MAV_FRAME_LOCAL_NED:
            return self._reject(link, now_us, f"setpoint rejected: frame {m.coordinate_frame} "
                                              "unsupported (use LOCAL_NED)")
        sp = Setpoint.from_type_mask(now_us, int(m.type_mask), (m.x, m.y, m.z),
                                     (m.vx, m.vy, m.vz), (m.afx, m.afy, m.afz), m.yaw,
                                     m.yaw_rate)
        r = self.commander.submit_setpoint(sp, now_us)
        if not r.ok:
            return self._reject(link, now_us, r.reason)
        # The sender's time_boot_ms keys the companion lockstep (the process waits for the
        # setpoint that answers the state it sent). Only an accepted setpoint answers: a
        # rejected one (a NaN storm stamped with the companion's identity) must not release
        # the autopilot before the real companion has answered.
        self.setpoint_boot_ms[link] = int(m.time_boot_ms)
        return []

    def _on_sp_global(self, link: str, m: Any, now_us: int) -> list[Out]:
        frame = m.coordinate_frame
        if frame not in (mavlink.MAV_FRAME_GLOBAL_INT, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
                         mavlink.MAV_FRAME_GLOBAL, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT):
            return self._reject(link, now_us, f"setpoint rejected: frame {frame} unsupported")
        lat, lon, alt = m.lat_int * 1e-7, m.lon_int * 1e-7, float(m.alt)
        if not (-90 <= lat <= 90 and -180 <= lon <= 180):
            n = e = float("nan")
        else:
            n, e, _ = self.origin.to_ned(lat, lon, self.origin.alt_m)
        relative = frame in (mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
                             mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT)
        d = self._home_d() - alt if relative else self.origin.alt_m - alt
        sp = Setpoint.from_type_mask(now_us, int(m.type_mask), (n, e, d), (m.vx, m.vy, m.vz),
                                     (m.afx, m.afy, m.afz), m.yaw, m.yaw_rate)
        return self._submit(link, sp, now_us)

    def _submit(self, link: str, sp: Setpoint, now_us: int) -> list[Out]:
        r = self.commander.submit_setpoint(sp, now_us)
        return [] if r.ok else self._reject(link, now_us, r.reason)

    def _on_manual_control(self, link: str, m: Any, now_us: int) -> list[Out]:
        if m.target != self.sysid:
            return []
        prev = self._manual
        invalid = 32767  # INT16_MAX: this axis is not sent

        def axis(v: int, old: float, scale: float) -> float:
            return old if v == invalid else v * scale

        # x is stick forward (+) = nose down, so pitch (nose up +) is -x.
        mi = ManualInput(now_us, axis(m.y, prev.roll, 1e-3), axis(m.x, prev.pitch, -1e-3),
                         axis(m.r, prev.yaw, 1e-3), axis(m.z, prev.throttle, 1e-3))
        return self._manual_submit(link, mi, now_us)

    def _on_rc_override(self, link: str, m: Any, now_us: int) -> list[Out]:
        prev = self._manual

        def ch(v: int, old: float, lo: float) -> float:
            # 0 = release, UINT16_MAX = ignore: both keep the last value (no RC behind us).
            if v in (0, 65535):
                return old
            return (v - 1500) / 500.0 if lo < 0 else (v - 1000) / 1000.0

        # ArduPilot's default RCMAP: 1 roll, 2 pitch, 3 throttle, 4 yaw.
        mi = ManualInput(now_us, ch(m.chan1_raw, prev.roll, -1), ch(m.chan2_raw, prev.pitch, -1),
                         ch(m.chan4_raw, prev.yaw, -1), ch(m.chan3_raw, prev.throttle, 0))
        return self._manual_submit(link, mi, now_us)

    def _manual_submit(self, link: str, mi: ManualInput, now_us: int) -> list[Out]:
        r = self.commander.manual_input(mi, now_us)
        if not r.ok:
            self.stats.bad_values += 1
            return []
        self._manual = mi
        return []

    # -- telemetry --------------------------------------------------------------------------
    def _home_d(self) -> float:
        h = self.commander.home_ned_m
        return h[2] if h is not None else 0.0

    def _home_amsl(self) -> float:
        return self.origin.alt_m - self._home_d()

    def _build(self, mid: int, mav: Any, now_us: int) -> Any:
        """One telemetry message, or None when its data is not available."""
        s = self._state
        ms = (now_us // 1000) & 0xFFFFFFFF
        cmd = self.commander
        if mid == M.MAVLINK_MSG_ID_HEARTBEAT:
            base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
            if cmd.armed:
                base |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
            if s is None:
                status = mavlink.MAV_STATE_UNINIT
            elif cmd.armed and cmd.failsafe_active:
                status = mavlink.MAV_STATE_CRITICAL  # as ArduPlane in a failsafe
            elif cmd.armed:
                status = mavlink.MAV_STATE_ACTIVE
            else:
                status = mavlink.MAV_STATE_STANDBY
            return mav.heartbeat_encode(mavlink.MAV_TYPE_FIXED_WING,
                                        mavlink.MAV_AUTOPILOT_GENERIC, base, int(cmd.mode),
                                        status)
        if mid == M.MAVLINK_MSG_ID_CURRENT_MODE:
            return mav.current_mode_encode(STANDARD_MODE[cmd.mode], int(cmd.mode),
                                           int(cmd.mode))
        if mid == M.MAVLINK_MSG_ID_SYS_STATUS:
            health = mavlink.MAV_SYS_STATUS_SENSOR_BATTERY
            if s is not None:
                health |= _ESTIMATE_BITS
                if s.gps_ok:
                    health |= mavlink.MAV_SYS_STATUS_SENSOR_GPS
            if not cmd.prearm_failure():
                health |= mavlink.MAV_SYS_STATUS_PREARM_CHECK
            # The geofence as ArduPilot reports it: present, enabled by GF_ENABLE, unhealthy
            # while breached (MAVProxy's fence module reads these bits).
            enabled = SENSORS_PRESENT
            if not self.params.get("GF_ENABLE"):
                enabled &= ~mavlink.MAV_SYS_STATUS_GEOFENCE
            if not cmd.fence_breached:
                health |= mavlink.MAV_SYS_STATUS_GEOFENCE
            b = self.battery
            mv = round(sum(b.cell_voltages()) * 1000)
            return mav.sys_status_encode(
                SENSORS_PRESENT, enabled, health, 0, min(mv, 65535),
                round(b.current_a * 100), round(b.remaining * 100), 0,
                sum(c.stats.bad_frames for c in self.codecs.values()) & 0xFFFF, 0, 0, 0, 0)
        if mid == M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE:
            return mav.extended_sys_state_encode(mavlink.MAV_VTOL_STATE_UNDEFINED,
                                                 cmd.landed_state())
        if mid == M.MAVLINK_MSG_ID_BATTERY_STATUS:
            b = self.battery
            cells = [min(65534, round(v * 1000)) for v in b.cell_voltages()]
            volts = (cells + [65535] * 10)[:10]
            ext = (cells[10:] + [0] * 4)[:4]
            return mav.battery_status_encode(
                0, mavlink.MAV_BATTERY_FUNCTION_ALL, mavlink.MAV_BATTERY_TYPE_LIPO, 32767,
                volts, round(b.current_a * 100), min(round(b.consumed_mah), 2**31 - 1), -1,
                round(b.remaining * 100), 0, 0, ext)
        if mid == M.MAVLINK_MSG_ID_MISSION_CURRENT:
            return mav.mission_current_encode(
                cmd.mission_seq, len(cmd.mission), cmd.mission_state(),
                1 if cmd.mode == Mode.AUTO else 2)
        if mid == M.MAVLINK_MSG_ID_HOME_POSITION:
            h = cmd.home_ned_m
            if h is None:
                return None
            lat, lon, alt = self.origin.to_geodetic(*h)
            return mav.home_position_encode(_i32(lat * 1e7), _i32(lon * 1e7),
                                            _i32(alt * 1000), h[0], h[1], h[2],
                                            [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, now_us)
        if mid == M.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED:
            t = self._out.target if self._out is not None else None
            if t is None:
                return None
            mask, p, v, a, yaw = _target_fields(t)
            return mav.position_target_local_ned_encode(
                ms, mavlink.MAV_FRAME_LOCAL_NED, mask, *p, *v, *a, yaw, 0.0)
        if mid == M.MAVLINK_MSG_ID_POSITION_TARGET_GLOBAL_INT:
            t = self._out.target if self._out is not None else None
            if t is None:
                return None
            mask, p, v, a, yaw = _target_fields(t)
            lat = lon = 0
            alt = 0.0
            if not mask & 0b111:
                la, lo, al = self.origin.to_geodetic(*p)
                lat, lon, alt = round(la * 1e7), round(lo * 1e7), al
            return mav.position_target_global_int_encode(
                ms, mavlink.MAV_FRAME_GLOBAL_INT, mask, lat, lon, alt, *v, *a, yaw, 0.0)
        if s is None:
            return None
        n, e, d = s.position_ned_m
        vn, ve, vd = s.velocity_ned_m_s
        # The geodetic position and heading of one state serve all its messages and links.
        key = (n, e, d, s.heading_rad)
        geo = self._geo
        if geo is None or geo[0] != key:
            geo = self._geo = (key, *self.origin.to_geodetic(n, e, d),
                               math.degrees(s.heading_rad) % 360.0)
        _, lat, lon, alt, hdg_deg = geo
        if mid == M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT:
            return mav.global_position_int_encode(
                ms, _i32(lat * 1e7), _i32(lon * 1e7), _i32(alt * 1000),
                _i32((self._home_d() - d) * 1000), _i16(vn * 100), _i16(ve * 100),
                _i16(vd * 100), round(hdg_deg * 100) % 36000)
        if mid == M.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
            return mav.local_position_ned_encode(ms, n, e, d, vn, ve, vd)
        if mid == M.MAVLINK_MSG_ID_ATTITUDE:
            r = getattr(s, "rates_body_rad_s", (0.0, 0.0, 0.0))
            return mav.attitude_encode(ms, *s.euler_rad, *r)
        if mid == M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION:
            r = getattr(s, "rates_body_rad_s", (0.0, 0.0, 0.0))
            return mav.attitude_quaternion_encode(ms, *s.attitude_q, *r)
        if mid == M.MAVLINK_MSG_ID_VFR_HUD:
            thr = round(100 * min(1.0, max(0.0, _f(self._throttle, 0.0))))
            return mav.vfr_hud_encode(_f(s.airspeed_m_s, 0.0), math.hypot(vn, ve),
                                      round(hdg_deg) % 360, thr, alt, -vd)
        if mid == M.MAVLINK_MSG_ID_GPS_RAW_INT:
            g = self._gps
            if g is not None:
                gn, ge, _ = g.vel_ned_m_s
                return mav.gps_raw_int_encode(
                    g.time_us, g.fix_type, round(g.lat_deg * 1e7), round(g.lon_deg * 1e7),
                    round(g.alt_m * 1000), _u16(g.eph_m * 100), _u16(g.epv_m * 100),
                    _u16(math.hypot(gn, ge) * 100),
                    _u16((math.degrees(math.atan2(ge, gn)) % 360) * 100), min(g.satellites, 255))
            fix = 3 if s.gps_ok else 1
            return mav.gps_raw_int_encode(
                now_us, fix, _i32(lat * 1e7), _i32(lon * 1e7), _i32(alt * 1000), 65535,
                65535, _u16(math.hypot(vn, ve) * 100),
                _u16((math.degrees(math.atan2(ve, vn)) % 360) * 100), 255)
        return None

    _handlers: dict[str, Callable[[MavlinkServer, str, Any, int], list[Out]]] = {
        "HEARTBEAT": _on_heartbeat,
        "TIMESYNC": _on_timesync,
        "PARAM_REQUEST_LIST": _on_param_request_list,
        "PARAM_REQUEST_READ": _on_param_request_read,
        "PARAM_SET": _on_param_set,
        "COMMAND_LONG": _on_command_long,
        "COMMAND_INT": _on_command_int,
        "SET_MODE": _on_set_mode,
        "MISSION_COUNT": _on_mission,
        "MISSION_ITEM_INT": _on_mission,
        "MISSION_ITEM": _on_mission,
        "MISSION_REQUEST_LIST": _on_mission,
        "MISSION_REQUEST_INT": _on_mission,
        "MISSION_REQUEST": _on_mission,
        "MISSION_CLEAR_ALL": _on_mission,
        "MISSION_ACK": _on_mission,
        "MISSION_SET_CURRENT": _on_mission_set_current,
        "SET_POSITION_TARGET_LOCAL_NED": _on_sp_local,
        "SET_POSITION_TARGET_GLOBAL_INT": _on_sp_global,
        "MANUAL_CONTROL": _on_manual_control,
        "RC_CHANNELS_OVERRIDE": _on_rc_override,
    }

    _commands: dict[int, Callable[[MavlinkServer, str, _Cmd, int], tuple[int, list[Out]]]] = {
        mavlink.MAV_CMD_COMPONENT_ARM_DISARM: _cmd_arm,
        mavlink.MAV_CMD_DO_SET_MODE: _cmd_set_mode,
        mavlink.MAV_CMD_DO_SET_STANDARD_MODE: _cmd_set_standard_mode,
        mavlink.MAV_CMD_NAV_TAKEOFF: _cmd_takeoff,
        mavlink.MAV_CMD_DO_REPOSITION: _cmd_reposition,
        mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH: _cmd_rtl,
        mavlink.MAV_CMD_MISSION_START: _cmd_mission_start,
        mavlink.MAV_CMD_DO_SET_MISSION_CURRENT: _cmd_set_mission_current,
        mavlink.MAV_CMD_SET_MESSAGE_INTERVAL: _cmd_set_message_interval,
        mavlink.MAV_CMD_GET_MESSAGE_INTERVAL: _cmd_get_message_interval,
        mavlink.MAV_CMD_REQUEST_MESSAGE: _cmd_request_message,
        mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: _cmd_request_capabilities,
        mavlink.MAV_CMD_GET_HOME_POSITION: _cmd_get_home,
    }


def _on_request_data_stream(self: MavlinkServer, link: str, m: Any, now_us: int) -> list[Out]:
    """Legacy REQUEST_DATA_STREAM (MAVProxy): a stream id sets a group of messages' rate."""
    ids = DATA_STREAMS.get(int(m.req_stream_id))
    if ids is None:
        self.stats.bad_values += 1
        return []
    rate = int(m.req_message_rate)
    for mid in ids:
        if not m.start_stop or rate <= 0:
            self.set_interval(link, mid, -1)
        else:
            self.set_interval(link, mid, round(1e6 / rate))
    return []


MavlinkServer._handlers["REQUEST_DATA_STREAM"] = _on_request_data_stream


def _on_file_transfer(self: MavlinkServer, link: str, m: Any, now_us: int) -> list[Out]:
    """MAVLink FTP: no file system here; refuse at once so clients fall back (ftp.py)."""
    payload = ftp.reply(m.payload)
    if payload is None:
        return []
    return [self._send(link, self.codecs[link].mav.file_transfer_protocol_encode(
        0, m.get_srcSystem(), m.get_srcComponent(), list(payload)))]


MavlinkServer._handlers["FILE_TRANSFER_PROTOCOL"] = _on_file_transfer


def _on_setup_signing(self: MavlinkServer, link: str, m: Any, now_us: int) -> list[Out]:
    """SETUP_SIGNING: install (or, all zero, remove) the key, only when signing is on.

    Signing on means the frame passed the signature check with the key in force, so only a
    key holder can change the key. With signing off it is refused: anyone on the network could
    otherwise lock the owner out for good; the first key comes from the key file.
    """
    if m.target_system != self.sysid:
        return []  # a key per aircraft: never taken from a broadcast
    sg = self.signing
    if sg is None or not sg.enabled:
        self.stats.bad_values += 1
        return self._text_to(link, mavlink.MAV_SEVERITY_WARNING,
                             "SETUP_SIGNING refused: signing is off; start with "
                             "--signing-key FILE (aeroswarm keygen)")
    try:
        what = sg.install(bytes(m.secret_key), int(m.initial_timestamp))
    except SigningError as exc:
        self.stats.bad_values += 1
        return self._text_to(link, mavlink.MAV_SEVERITY_ERROR, str(exc))
    # This confirmation is signed with the new key (or not at all): the sender can check it.
    return self._statustext_all(mavlink.MAV_SEVERITY_NOTICE, f"SETUP_SIGNING: {what}")


def _signing_notice(self: MavlinkServer, link: str, now_us: int) -> list[Out]:
    """A STATUSTEXT when frames were rejected by signing, at most one per second of simulated
    time (a flood of forged frames must not flood the GCS); every one is counted."""
    st = self.signing.stats if self.signing is not None else None
    if st is None or st.rejected_total == self._sign_rejected_seen:
        return []
    if now_us - self._last_sign_warn_us < SETPOINT_WARN_US:
        return []
    self._sign_rejected_seen = st.rejected_total
    self._last_sign_warn_us = now_us
    counts = ", ".join(f"{r} {n}" for r, n in st.rejected.items() if n)
    return self._text_to(link, mavlink.MAV_SEVERITY_WARNING,
                         f"signing: rejected {st.last_rejection} ({counts})")


MavlinkServer._handlers["SETUP_SIGNING"] = _on_setup_signing


def _target_fields(t: GuidanceTarget) -> tuple[int, Vec3, Vec3, Vec3, float]:
    """POSITION_TARGET_* fields and type_mask (set bit = not used) of a guidance target."""
    mask = 0

    def part(v: Vec3, bits: tuple[int, int, int]) -> Vec3:
        nonlocal mask
        out = []
        for x, b in zip(v, bits, strict=True):
            if math.isfinite(x):
                out.append(x)
            else:
                mask |= b
                out.append(0.0)
        return (out[0], out[1], out[2])

    pos = t.position_ned_m
    if not math.isfinite(pos[2]) and math.isfinite(t.altitude_m):
        pos = (pos[0], pos[1], -t.altitude_m)  # a held altitude is a z target
    p = part(pos, (1, 2, 4))
    v = part(t.velocity_ned_m_s, (8, 16, 32))
    a = part(t.accel_ned_m_s2, (64, 128, 256))
    yaw = t.heading_rad
    if not math.isfinite(yaw):
        mask |= 1024
        yaw = 0.0
    mask |= 2048  # yaw rate never commanded
    return mask, p, v, a, yaw


def _i16(v: float) -> int:
    return max(-32768, min(32767, round(v))) if math.isfinite(v) else 0


def _i32(v: float) -> int:
    """Saturated to int32: an estimate diverged by absurd sensor data (fuzzing found one at
    1e14 m) must not make the telemetry raise."""
    return max(-(2**31), min(2**31 - 1, round(v))) if math.isfinite(v) else 0


def _u16(v: float) -> int:
    return max(0, min(65535, round(v))) if math.isfinite(v) else 65535


__all__ = ["CAPABILITIES", "DATA_STREAMS", "DEFAULT_RATES_HZ", "PARAMS", "MavlinkServer",
           "ServerStats", "SimBattery", "TelemetryState"]
