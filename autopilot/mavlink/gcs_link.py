"""A commanding GCS endpoint: listens for each aircraft's telemetry and sends it commands.

Used by ``aeroswarm gcs`` (:mod:`gcs.tui`). Every aircraft's GCS link sends to one UDP port
(14550 by default, as PX4 SITL); :class:`GcsLink` binds that port, keeps each aircraft's status as
plain data (:class:`AircraftState`) and learns each aircraft's address from its packets, so that
commands go back to exactly that socket (the autopilot answers whoever talks to it).

Requests (arm, disarm, mode by ArduPlane name, RTL, parameter get/set, mission upload and
download) are blocking calls that return plain results (:class:`CommandResult`,
:class:`ParamResult`, :class:`MissionResult`); each waits in **wall time** (``timeout_s`` per
attempt) and resends up to ``retries`` times, as the MAVLink command, parameter and mission
protocols expect of a client. Calls may come from several threads at once. No pymavlink type
leaves this module.
"""

from __future__ import annotations

import math
import select
import socket
import struct
import threading
import time
from collections import deque
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from pymavlink import mavutil
from pymavlink.dialects.v20 import development as mav

from autopilot.mavlink.codec import MavlinkCodec
from autopilot.mavlink.signing import Signing

Addr = tuple[str, int]

GCS_SYSID = 255
GCS_COMPID = 190
AUTOPILOT_COMPID = 1
ARM_FORCE_MAGIC = 21196

MODES: dict[str, int] = {
    name: num for num, name in mavutil.mode_mapping_bynumber(mav.MAV_TYPE_FIXED_WING).items()
}
"""ArduPlane's mode table, name -> custom_mode (pymavlink ``mode_mapping_bynumber``). The
autopilot flies a subset (docs/mavlink.md); a mode it does not fly is refused with a reason."""

_TEXT_SEVERITY_MAX = mav.MAV_SEVERITY_WARNING
"""STATUSTEXTs at this severity or worse are attached to a refused request as its reason."""
_REASON_WAIT_S = 0.3
"""After a refusal, how long to wait for the STATUSTEXT that explains it (it follows the ACK)."""
_RATE_WINDOW_S = 5.0
_MAX_TEXTS = 50


# -- plain results -------------------------------------------------------------------------
@dataclass
class AircraftState:
    """One aircraft's latest status, from the frames of its autopilot (compid 1).

    Times ending in ``_wall`` are ``time.monotonic()`` seconds of this process; ``time_boot_s``
    is the aircraft's own (simulated) clock. Unknown values are NaN.
    """

    sysid: int
    addr: Addr | None = None
    mode: str = "?"
    custom_mode: int = -1
    armed: bool = False
    system_status: str = "?"
    time_boot_s: float = math.nan
    lat_deg: float = math.nan
    lon_deg: float = math.nan
    alt_rel_m: float = math.nan
    """Above home (GLOBAL_POSITION_INT relative_alt)."""
    alt_amsl_m: float = math.nan
    north_m: float = math.nan
    east_m: float = math.nan
    """LOCAL_POSITION_NED: north-east about the swarm origin."""
    groundspeed_m_s: float = math.nan
    airspeed_m_s: float = math.nan
    heading_deg: float = math.nan
    climb_m_s: float = math.nan
    throttle_pct: float = math.nan
    battery_pct: float = math.nan
    mission_seq: int = -1
    mission_total: int = 0
    heartbeats: int = 0
    frames: int = 0
    frames_lost: int = 0
    """Gaps in the autopilot's sequence numbers (frames lost on the way); counted only once
    the sequence has been seen to advance (a sender that never numbers its frames, all seq 0,
    shows no loss rather than 100 %)."""
    first_heard_wall: float = math.nan
    last_heard_wall: float = math.nan
    last_heartbeat_wall: float = math.nan
    statustext: list[str] = field(default_factory=list)
    """The newest STATUSTEXTs (at most 50), oldest first, as ``"SEVERITY: text"``."""
    _hb_times: deque[float] = field(default_factory=deque, repr=False)
    _next_seq: int = field(default=-1, repr=False)
    _seq_counts: bool = field(default=False, repr=False)

    def heartbeat_rate_hz(self, now_wall: float | None = None) -> float:
        """Heartbeats per second over the last five seconds (1.0 for a healthy link)."""
        now = time.monotonic() if now_wall is None else now_wall
        recent = [t for t in self._hb_times if now - t <= _RATE_WINDOW_S]
        if not recent or math.isnan(self.first_heard_wall):
            return 0.0
        span = min(_RATE_WINDOW_S, max(now - self.first_heard_wall, 1.0))
        return len(recent) / span

    def age_s(self, now_wall: float | None = None) -> float:
        """Seconds since anything was heard from this aircraft."""
        now = time.monotonic() if now_wall is None else now_wall
        return now - self.last_heard_wall

    def loss_pct(self) -> float:
        """Frames lost as a percentage of frames sent (from sequence-number gaps)."""
        total = self.frames + self.frames_lost
        return 100.0 * self.frames_lost / total if total else 0.0


@dataclass(frozen=True)
class CommandResult:
    """The answer to one COMMAND_LONG.

    Attributes
    ----------
    ok
        ACCEPTED (and, for a mode change, the heartbeat shows the new mode).
    result
        ``ACCEPTED``, ``DENIED``, ``UNSUPPORTED``, ``FAILED``, ``TEMPORARILY_REJECTED``, ...
        (MAV_RESULT without the prefix), ``TIMEOUT`` (no ACK after every retry), ``NO_LINK``
        (the aircraft was never heard, so its address is unknown) or ``BAD_REQUEST``.
    text
        The reason the aircraft gave (its STATUSTEXTs following a refusal), or ours.
    attempts
        Frames sent (1 + retries used).
    confirmed
        For mode changes: the heartbeat reported the requested mode.
    """

    sysid: int
    command: int
    ok: bool
    result: str
    text: str = ""
    attempts: int = 0
    confirmed: bool = False

    def __str__(self) -> str:
        s = f"{self.sysid}: {self.result}"
        return s + (f" ({self.text})" if self.text else "")


@dataclass(frozen=True)
class ParamResult:
    """The answer to a parameter read or write.

    ``result``: ``OK``, ``REFUSED`` (PARAM_SET answered with the unchanged value; ``text`` gives
    the reason), ``UNKNOWN`` (the aircraft said it has no such parameter), ``TIMEOUT`` (no
    PARAM_VALUE: for a read, an unknown name too), ``NO_LINK``. ``value`` is the value in force
    on the aircraft as last echoed (None when nothing was echoed).
    """

    sysid: int
    name: str
    ok: bool
    result: str
    value: float | None = None
    param_type: str = ""
    index: int = -1
    count: int = 0
    text: str = ""
    attempts: int = 0

    def __str__(self) -> str:
        v = "" if self.value is None else f" = {_fmt(self.value, self.param_type)}"
        s = f"{self.sysid}: {self.name}{v} {self.result}"
        return s + (f" ({self.text})" if self.text else "")


@dataclass(frozen=True)
class Waypoint:
    """One mission item in the wire's int form (MISSION_ITEM_INT) with plain units.

    ``frame`` is a MAV_FRAME number (default 6, GLOBAL_RELATIVE_ALT_INT: altitude above home);
    ``command`` a MAV_CMD number (default 16, NAV_WAYPOINT).
    """

    lat_deg: float
    lon_deg: float
    alt_m: float
    command: int = 16
    frame: int = 6
    params: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
    autocontinue: bool = True


@dataclass(frozen=True)
class MissionResult:
    """The end of a mission transfer.

    ``result``: MAV_MISSION_RESULT without its prefix (``ACCEPTED``, ``UNSUPPORTED_FRAME``,
    ``NO_SPACE``, ``OPERATION_CANCELLED``, ...), or ``TIMEOUT`` / ``NO_LINK``. ``items`` holds
    the downloaded items (download only).
    """

    sysid: int
    ok: bool
    result: str
    count: int = 0
    items: tuple[Waypoint, ...] = ()
    text: str = ""
    attempts: int = 0

    def __str__(self) -> str:
        s = f"{self.sysid}: mission {self.result} ({self.count} items)"
        return s + (f" {self.text}" if self.text else "")


def _fmt(v: float, ptype: str) -> str:
    return str(int(v)) if ptype == "INT32" and float(v).is_integer() else f"{v:g}"


def _f32(v: float) -> float:
    return float(struct.unpack("<f", struct.pack("<f", v))[0])


def _enum_name(enum: str, value: int, prefix: str) -> str:
    e = mav.enums.get(enum, {}).get(int(value))
    name = e.name if e is not None else str(value)
    return name[len(prefix):] if name.startswith(prefix) else name


def _text(v: Any) -> str:
    if isinstance(v, bytes | bytearray):
        v = bytes(v).decode("utf-8", "replace")
    return str(v).split("\x00", 1)[0]


# -- waypoint files --------------------------------------------------------------------------
def parse_waypoints(text: str) -> list[Waypoint]:
    """Mission items from a plain ``lat lon alt`` list or a QGC WPL 110 file.

    Plain lists: one ``lat lon alt`` per line (degrees, degrees, metres above home), commas or
    whitespace between, ``#`` comments and blank lines ignored; each becomes a NAV_WAYPOINT.
    QGC WPL 110: ``seq current frame command p1 p2 p3 p4 lat lon alt autocontinue`` per line.
    Files saved from ArduPilot put home at seq 0 (frame 0, current 1); this autopilot has no home
    slot (docs/mavlink.md), so such a first item is dropped.

    Raises
    ------
    ValueError
        A line that does not parse, naming its number.
    """
    lines = text.splitlines()
    out: list[Waypoint] = []
    if lines and lines[0].strip().startswith("QGC WPL"):
        if lines[0].split()[-1] != "110":
            raise ValueError(f"line 1: unsupported format {lines[0].strip()!r} (want QGC WPL 110)")
        for n, line in enumerate(lines[1:], start=2):
            if not line.strip():
                continue
            cols = line.split()
            if len(cols) != 12:
                raise ValueError(f"line {n}: want 12 columns, got {len(cols)}")
            try:
                seq, cur, frame, cmd = (int(c) for c in cols[:4])
                p = tuple(float(c) for c in cols[4:8])
                lat, lon, alt = (float(c) for c in cols[8:11])
                auto = bool(int(cols[11]))
            except ValueError:
                raise ValueError(f"line {n}: not a QGC WPL item: {line.strip()!r}") from None
            if seq == 0 and cur == 1 and frame == 0 and not out:
                continue  # ArduPilot's home slot
            out.append(Waypoint(lat, lon, alt, cmd, frame, (p[0], p[1], p[2], p[3]), auto))
        return out
    for n, line in enumerate(lines, start=1):
        body = line.split("#", 1)[0].replace(",", " ").split()
        if not body:
            continue
        if len(body) != 3:
            raise ValueError(f"line {n}: want 'lat lon alt', got {line.strip()!r}")
        try:
            lat, lon, alt = (float(c) for c in body)
        except ValueError:
            raise ValueError(f"line {n}: not numbers: {line.strip()!r}") from None
        if not (-90 <= lat <= 90 and -180 <= lon <= 180) or not math.isfinite(alt):
            raise ValueError(f"line {n}: {lat}, {lon}, {alt} is not a position")
        out.append(Waypoint(lat, lon, alt))
    return out


def load_waypoints(path: str | Path) -> list[Waypoint]:
    """:func:`parse_waypoints` of a file."""
    return parse_waypoints(Path(path).read_text())


# -- the endpoint ------------------------------------------------------------------------------
class _Tap:
    """Frames from one aircraft, collected for a request in progress."""

    def __init__(self, sysid: int, cond: threading.Condition) -> None:
        self.sysid = sysid
        self.cond = cond
        self.frames: deque[Any] = deque()
        self.texts: list[str] = []

    def wait(self, match: Callable[[Any], bool], deadline: float) -> Any | None:
        """The first collected frame that matches, waiting until ``deadline`` (monotonic)."""
        with self.cond:
            while True:
                while self.frames:
                    m = self.frames.popleft()
                    if match(m):
                        return m
                left = deadline - time.monotonic()
                if left <= 0:
                    return None
                self.cond.wait(left)


class GcsLink:
    """A GCS on one UDP socket: telemetry in, commands out to each aircraft's learned address.

    Parameters
    ----------
    bind
        Local address to listen on (aircraft send here; 14550 is the default GCS port).
    sysid, compid
        Our identity (255/190, as MAVProxy and QGroundControl).
    timeout_s
        Wall time to wait for each answer before resending.
    retries
        Resends after the first attempt.
    heartbeat_hz
        Send a GCS HEARTBEAT to every known aircraft at this rate (0: never). Note the
        autopilot's GCS-loss failsafe (FS_GCS_T, FS_GCS_ACT) arms once it has heard one.
    peers
        Aircraft addresses to talk to before they are heard (rarely needed).
    signing
        MAVLink 2 signing (autopilot/mavlink/signing.py) with the aircraft's key: our frames
        are signed, theirs must verify. None: unsigned (a signing aircraft then answers only
        read-only requests, see docs/mavlink.md).

    Call :meth:`start` (or use as a context manager) to run the receiving thread.
    """

    def __init__(self, bind: Addr = ("0.0.0.0", 14550), *, sysid: int = GCS_SYSID,
                 compid: int = GCS_COMPID, timeout_s: float = 1.0, retries: int = 3,
                 heartbeat_hz: float = 0.0, signing: Signing | None = None) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self.sock.bind(bind)
        except OSError as exc:
            self.sock.close()
            raise OSError(exc.errno, f"gcs: cannot bind UDP {bind[0]}:{bind[1]} "
                                     f"({exc.strerror}); is another GCS listening there?"
                          ) from exc
        self.sock.setblocking(False)
        self.sysid, self.compid = sysid, compid
        self.timeout_s = timeout_s
        self.retries = retries
        self.heartbeat_hz = heartbeat_hz
        self._codec = MavlinkCodec(sysid, compid, mav)
        if signing is not None:
            # One key for every aircraft this GCS commands; frames it cannot verify are dropped.
            self._codec.attach_signing(signing)
        self._tx_lock = threading.Lock()
        self._cond = threading.Condition()
        self._aircraft: dict[int, AircraftState] = {}
        self._param_types: dict[tuple[int, str], int] = {}
        self._taps: list[_Tap] = []
        self._texts_partial: dict[tuple[int, int], list[str]] = {}
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.bad_frames = 0
        self.frames_in = 0
        self.frames_out = 0
        self.send_errors = 0
        self.on_text: Callable[[int, str], None] | None = None
        """Called (on the receiving thread) with (sysid, text) for every STATUSTEXT."""

    # -- life cycle ----------------------------------------------------------------------------
    @property
    def address(self) -> Addr:
        """The bound local address."""
        host, port = self.sock.getsockname()[:2]
        return (str(host), int(port))

    def start(self) -> GcsLink:
        """Start the receiving (and heartbeat) thread."""
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name="gcs-link", daemon=True)
            self._thread.start()
        return self

    def close(self) -> None:
        """Stop the thread and close the socket."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2.0)
            self._thread = None
        self.sock.close()

    def __enter__(self) -> GcsLink:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- status ----------------------------------------------------------------------------------
    def aircraft(self) -> dict[int, AircraftState]:
        """A snapshot of every aircraft heard, by sysid (copies: safe to read at leisure)."""
        with self._cond:
            return {k: replace(a, statustext=list(a.statustext), _hb_times=deque(a._hb_times))
                    for k, a in sorted(self._aircraft.items())}

    def sysids(self) -> list[int]:
        """Every aircraft heard so far, sorted."""
        with self._cond:
            return sorted(self._aircraft)

    def wait_for(self, sysids: Sequence[int] = (), count: int = 1, timeout_s: float = 5.0
                 ) -> bool:
        """Wait until every one of ``sysids`` (or, when empty, ``count`` aircraft) was heard."""
        deadline = time.monotonic() + timeout_s

        def ready() -> bool:
            have = self._aircraft.keys()
            return all(s in have for s in sysids) if sysids else len(have) >= count

        with self._cond:
            while not ready():
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._cond.wait(left)
            return True

    # -- commands ------------------------------------------------------------------------------
    def command(self, sysid: int, command: int, *params: float) -> CommandResult:
        """COMMAND_LONG ``command`` with up to seven params; waits for its COMMAND_ACK."""
        p = [float(v) for v in params] + [0.0] * (7 - len(params))
        attempts = 0
        with self._tap(sysid) as tap:
            for attempt in range(self.retries + 1):
                attempts += 1

                def build(m: Any, a: int = attempt) -> Any:
                    return m.command_long_encode(sysid, AUTOPILOT_COMPID, command,
                                                 min(a, 255), *p)

                if not self._send(sysid, build):
                    return CommandResult(sysid, command, False, "NO_LINK",
                                         f"aircraft {sysid} not heard yet", 0)
                ack = tap.wait(lambda m: m.get_type() == "COMMAND_ACK"
                               and int(m.command) == command
                               and int(getattr(m, "target_system", 0)) in (0, self.sysid),
                               time.monotonic() + self.timeout_s)
                if ack is None:
                    continue
                if int(ack.result) == mav.MAV_RESULT_IN_PROGRESS:
                    continue
                result = _enum_name("MAV_RESULT", ack.result, "MAV_RESULT_")
                ok = int(ack.result) == mav.MAV_RESULT_ACCEPTED
                if not ok and not tap.texts:
                    tap.wait(lambda m: m.get_type() == "STATUSTEXT",
                             time.monotonic() + _REASON_WAIT_S)
                return CommandResult(sysid, command, ok, result,
                                     "" if ok else "; ".join(tap.texts), attempts)
        return CommandResult(sysid, command, False, "TIMEOUT",
                             f"no COMMAND_ACK after {attempts} attempts", attempts)

    def arm(self, sysid: int, force: bool = False) -> CommandResult:
        """MAV_CMD_COMPONENT_ARM_DISARM 1 (param2 21196 forces past the pre-arm checks)."""
        return self.command(sysid, mav.MAV_CMD_COMPONENT_ARM_DISARM, 1,
                            ARM_FORCE_MAGIC if force else 0)

    def disarm(self, sysid: int, force: bool = False) -> CommandResult:
        """MAV_CMD_COMPONENT_ARM_DISARM 0 (refused in flight unless forced)."""
        return self.command(sysid, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0,
                            ARM_FORCE_MAGIC if force else 0)

    def rtl(self, sysid: int) -> CommandResult:
        """MAV_CMD_NAV_RETURN_TO_LAUNCH."""
        return self.command(sysid, mav.MAV_CMD_NAV_RETURN_TO_LAUNCH)

    def set_mode(self, sysid: int, name: str, confirm_s: float | None = None) -> CommandResult:
        """MAV_CMD_DO_SET_MODE by ArduPlane mode name; ok once the heartbeat shows the mode.

        ``confirm_s``: wall time to wait for that heartbeat after the ACK (default: the
        per-attempt timeout plus one heartbeat period).
        """
        key = name.strip().upper()
        if key not in MODES:
            return CommandResult(sysid, mav.MAV_CMD_DO_SET_MODE, False, "BAD_REQUEST",
                                 f"unknown mode {name!r} (ArduPlane modes: "
                                 f"{', '.join(MODES)})")
        num = MODES[key]
        r = self.command(sysid, mav.MAV_CMD_DO_SET_MODE,
                         mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, num)
        if not r.ok:
            return r
        deadline = time.monotonic() + (self.timeout_s + 1.2 if confirm_s is None else confirm_s)
        with self._cond:
            while True:
                a = self._aircraft.get(sysid)
                if a is not None and a.custom_mode == num:
                    return replace(r, confirmed=True)
                left = deadline - time.monotonic()
                if left <= 0:
                    break
                self._cond.wait(left)
        return replace(r, ok=False, result="UNCONFIRMED",
                       text=f"ACCEPTED, but the heartbeat still shows "
                            f"{a.mode if a else '?'}")

    # -- parameters ------------------------------------------------------------------------------
    def param_get(self, sysid: int, name: str) -> ParamResult:
        """PARAM_REQUEST_READ by id; PARAM_VALUE answers (no answer: TIMEOUT)."""
        pid = name.strip().upper()
        if not 0 < len(pid) <= 16:
            return ParamResult(sysid, pid, False, "BAD_REQUEST", text="ids are 1..16 characters")
        attempts = 0
        with self._tap(sysid) as tap:
            for _ in range(self.retries + 1):
                attempts += 1
                if not self._send(sysid, lambda m: m.param_request_read_encode(
                        sysid, AUTOPILOT_COMPID, pid.encode(), -1)):
                    return ParamResult(sysid, pid, False, "NO_LINK",
                                       text=f"aircraft {sysid} not heard yet")
                pv = tap.wait(lambda m: _is_param(m, pid), time.monotonic() + self.timeout_s)
                if pv is not None:
                    return self._param_result(sysid, pid, pv, True, "OK", "", attempts)
        return ParamResult(sysid, pid, False, "TIMEOUT",
                           text=f"no PARAM_VALUE after {attempts} attempts (unknown name?)",
                           attempts=attempts)

    def param_set(self, sysid: int, name: str, value: float) -> ParamResult:
        """PARAM_SET; ok when the echoed PARAM_VALUE holds the new value.

        A refusal (out of range, not an integer for an INT32) is echoed with the unchanged
        value; the aircraft's STATUSTEXT reason is in ``text``.
        """
        pid = name.strip().upper()
        if not 0 < len(pid) <= 16:
            return ParamResult(sysid, pid, False, "BAD_REQUEST", text="ids are 1..16 characters")
        ptype = self._param_types.get((sysid, pid), mav.MAV_PARAM_TYPE_REAL32)
        want = _f32(float(value))
        attempts = 0
        unknown = f"unknown parameter {pid}".lower()
        with self._tap(sysid) as tap:
            for _ in range(self.retries + 1):
                attempts += 1
                if not self._send(sysid, lambda m: m.param_set_encode(
                        sysid, AUTOPILOT_COMPID, pid.encode(), float(value), ptype)):
                    return ParamResult(sysid, pid, False, "NO_LINK",
                                       text=f"aircraft {sysid} not heard yet")
                pv = tap.wait(lambda m: _is_param(m, pid) or (
                    m.get_type() == "STATUSTEXT" and unknown in _text(m.text).lower()),
                    time.monotonic() + self.timeout_s)
                if pv is None:
                    continue
                if pv.get_type() == "STATUSTEXT":
                    return ParamResult(sysid, pid, False, "UNKNOWN", text=_text(pv.text),
                                       attempts=attempts)
                got = float(pv.param_value)
                if got == want or (math.isnan(got) and math.isnan(want)):
                    return self._param_result(sysid, pid, pv, True, "OK", "", attempts)
                # The reason may come in MAVLink 2 chunks: wait for the last (short) one.
                tap.wait(lambda m: m.get_type() == "STATUSTEXT" and len(_text(m.text)) < 50,
                         time.monotonic() + _REASON_WAIT_S)
                why = [t for t in tap.texts if pid.lower() in t.lower()] or tap.texts
                return self._param_result(sysid, pid, pv, False, "REFUSED",
                                          "; ".join(why) or "value not taken", attempts)
        return ParamResult(sysid, pid, False, "TIMEOUT",
                           text=f"no PARAM_VALUE after {attempts} attempts", attempts=attempts)

    def _param_result(self, sysid: int, pid: str, pv: Any, ok: bool, result: str, text: str,
                      attempts: int) -> ParamResult:
        ptype = int(pv.param_type)
        return ParamResult(sysid, pid, ok, result, float(pv.param_value),
                           _enum_name("MAV_PARAM_TYPE", ptype, "MAV_PARAM_TYPE_"),
                           int(pv.param_index), int(pv.param_count), text, attempts)

    # -- missions --------------------------------------------------------------------------------
    def mission_upload(self, sysid: int, items: Sequence[Waypoint], mission_type: int = 0
                       ) -> MissionResult:
        """Upload ``items`` (replacing the list): MISSION_COUNT, then each MISSION_ITEM_INT the
        aircraft requests, until its MISSION_ACK. An empty list clears the mission."""
        n = len(items)
        attempts = 0
        silent = 0
        last: Callable[[Any], Any] = lambda m: m.mission_count_encode(  # noqa: E731
            sysid, AUTOPILOT_COMPID, n, mission_type)
        sent = 0

        def relevant(m: Any) -> bool:
            k = m.get_type()
            if k not in ("MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_ACK"):
                return False
            return (int(getattr(m, "target_system", 0)) in (0, self.sysid)
                    and int(getattr(m, "mission_type", 0)) == mission_type)

        with self._tap(sysid) as tap:
            send_now = True
            while True:
                if send_now:
                    attempts += 1
                    if not self._send(sysid, last):
                        return MissionResult(sysid, False, "NO_LINK", n,
                                             text=f"aircraft {sysid} not heard yet")
                m = tap.wait(relevant, time.monotonic() + self.timeout_s)
                if m is None:
                    silent += 1
                    if silent > self.retries:
                        return MissionResult(sysid, False, "TIMEOUT", n,
                                             text=f"no answer after item {sent}/{n}",
                                             attempts=attempts)
                    send_now = True
                    continue
                silent = 0
                if m.get_type() == "MISSION_ACK":
                    res = int(m.type)
                    return MissionResult(sysid, res == mav.MAV_MISSION_ACCEPTED,
                                         _enum_name("MAV_MISSION_RESULT", res, "MAV_MISSION_"),
                                         n, text="; ".join(tap.texts) if res else "",
                                         attempts=attempts)
                seq = int(m.seq)
                if not 0 <= seq < n:
                    send_now = False  # a stray request: wait for the ACK or a valid one
                    continue
                last = _item_encoder(sysid, seq, items[seq], mission_type)
                sent = max(sent, seq + 1)
                send_now = True

    def mission_download(self, sysid: int, mission_type: int = 0) -> MissionResult:
        """MISSION_REQUEST_LIST, then MISSION_REQUEST_INT for every item; ends with our ACK."""
        attempts = 0
        with self._tap(sysid) as tap:
            count_msg = None
            for _ in range(self.retries + 1):
                attempts += 1
                if not self._send(sysid, lambda m: m.mission_request_list_encode(
                        sysid, AUTOPILOT_COMPID, mission_type)):
                    return MissionResult(sysid, False, "NO_LINK",
                                         text=f"aircraft {sysid} not heard yet")
                count_msg = tap.wait(lambda m: m.get_type() == "MISSION_COUNT"
                                     and int(getattr(m, "mission_type", 0)) == mission_type,
                                     time.monotonic() + self.timeout_s)
                if count_msg is not None:
                    break
            if count_msg is None:
                return MissionResult(sysid, False, "TIMEOUT", text="no MISSION_COUNT",
                                     attempts=attempts)
            n = int(count_msg.count)
            items: list[Waypoint] = []
            for seq in range(n):
                got = None
                for _ in range(self.retries + 1):
                    attempts += 1

                    def request(m: Any, s: int = seq) -> Any:
                        return m.mission_request_int_encode(sysid, AUTOPILOT_COMPID, s,
                                                            mission_type)

                    def item(m: Any, s: int = seq) -> bool:
                        k = m.get_type()
                        return (k in ("MISSION_ITEM_INT", "MISSION_ITEM") and int(m.seq) == s
                                ) or k == "MISSION_ACK"

                    self._send(sysid, request)
                    got = tap.wait(item, time.monotonic() + self.timeout_s)
                    if got is not None:
                        break
                if got is None:
                    return MissionResult(sysid, False, "TIMEOUT", n, tuple(items),
                                         f"no item {seq}", attempts)
                if got.get_type() == "MISSION_ACK":
                    return MissionResult(sysid, False, _enum_name(
                        "MAV_MISSION_RESULT", int(got.type), "MAV_MISSION_"), n, tuple(items),
                        f"at item {seq}", attempts)
                items.append(_waypoint(got))
            self._send(sysid, lambda m: m.mission_ack_encode(
                sysid, AUTOPILOT_COMPID, mav.MAV_MISSION_ACCEPTED, mission_type))
        return MissionResult(sysid, True, "ACCEPTED", n, tuple(items), attempts=attempts)

    # -- internals -------------------------------------------------------------------------------
    @contextmanager
    def _tap(self, sysid: int) -> Iterator[_Tap]:
        tap = _Tap(sysid, self._cond)
        with self._cond:
            self._taps.append(tap)
        try:
            yield tap
        finally:
            with self._cond:
                self._taps.remove(tap)

    def _send(self, sysid: int, build: Callable[[Any], Any]) -> bool:
        """Encode with ``build(mav)`` and send to the aircraft's address; False if unknown."""
        with self._cond:
            a = self._aircraft.get(sysid)
            addr = a.addr if a is not None else None
        if addr is None:
            return False
        with self._tx_lock:
            m = self._codec.mav
            data = self._codec.pack(build(m))
            m.seq = (m.seq + 1) % 256  # pack() alone does not number frames; send() would
        try:
            self.sock.sendto(data, addr)
            self.frames_out += 1
        except OSError:
            self.send_errors += 1
        return True

    def _send_heartbeats(self) -> None:
        for sysid in self.sysids():
            self._send(sysid, lambda m: m.heartbeat_encode(
                mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, mav.MAV_STATE_ACTIVE))

    def _run(self) -> None:
        next_hb = time.monotonic()
        while not self._stop.is_set():
            try:
                r, _, _ = select.select([self.sock], [], [], 0.05)
            except (OSError, ValueError):
                return
            if r:
                self._drain()
            if self.heartbeat_hz > 0 and time.monotonic() >= next_hb:
                next_hb = time.monotonic() + 1.0 / self.heartbeat_hz
                self._send_heartbeats()

    def _drain(self) -> None:
        while True:
            try:
                data, addr = self.sock.recvfrom(65536)
            except (BlockingIOError, InterruptedError, ConnectionRefusedError):
                return
            except OSError:
                return
            frames = self._codec.frames(data) + self._codec.flush_frames()
            now = time.monotonic()
            texts: list[tuple[int, str]] = []
            with self._cond:
                self.bad_frames = self._codec.stats.bad_frames
                for m in frames:
                    self.frames_in += 1
                    t = self._on(m, (str(addr[0]), int(addr[1])), now)
                    if t is not None:
                        texts.append(t)
                self._cond.notify_all()
            if self.on_text is not None:
                for sysid, text in texts:
                    self.on_text(sysid, text)

    def _on(self, m: Any, addr: Addr, now: float) -> tuple[int, str] | None:
        """One frame, under the lock: update the aircraft's state and feed waiting requests."""
        src, comp = int(m.get_srcSystem()), int(m.get_srcComponent())
        if comp != AUTOPILOT_COMPID or src in (0, self.sysid):
            return None  # companions' heartbeats routed through, other GCSs, echoes
        kind = m.get_type()
        a = self._aircraft.get(src)
        if a is None:
            if kind != "HEARTBEAT":
                return None  # a vehicle is created by its heartbeat, as QGroundControl does
            a = self._aircraft[src] = AircraftState(src, first_heard_wall=now)
        a.addr = addr
        a.frames += 1
        a.last_heard_wall = now
        seq = int(m.get_seq())
        if a._next_seq >= 0:
            if seq == a._next_seq:
                a._seq_counts = True
            elif a._seq_counts:
                a.frames_lost += (seq - a._next_seq) % 256
        a._next_seq = (seq + 1) % 256
        text: tuple[int, str] | None = None
        if kind == "HEARTBEAT":
            a.heartbeats += 1
            a.last_heartbeat_wall = now
            a._hb_times.append(now)
            while a._hb_times and now - a._hb_times[0] > _RATE_WINDOW_S:
                a._hb_times.popleft()
            a.custom_mode = int(m.custom_mode)
            a.mode = mavutil.mode_string_v10(m)
            a.armed = bool(m.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED)
            a.system_status = _enum_name("MAV_STATE", m.system_status, "MAV_STATE_")
        elif kind == "GLOBAL_POSITION_INT":
            a.time_boot_s = m.time_boot_ms / 1000.0
            a.lat_deg, a.lon_deg = m.lat * 1e-7, m.lon * 1e-7
            a.alt_rel_m, a.alt_amsl_m = m.relative_alt / 1000.0, m.alt / 1000.0
            a.heading_deg = m.hdg / 100.0 if m.hdg != 65535 else math.nan
        elif kind == "LOCAL_POSITION_NED":
            a.north_m, a.east_m = float(m.x), float(m.y)
        elif kind == "VFR_HUD":
            a.groundspeed_m_s, a.airspeed_m_s = float(m.groundspeed), float(m.airspeed)
            a.climb_m_s, a.throttle_pct = float(m.climb), float(m.throttle)
        elif kind == "SYS_STATUS":
            a.battery_pct = float(m.battery_remaining) if m.battery_remaining >= 0 else math.nan
        elif kind == "MISSION_CURRENT":
            a.mission_seq, a.mission_total = int(m.seq), int(getattr(m, "total", 0) or 0)
        elif kind == "PARAM_VALUE":
            self._param_types[(src, _text(m.param_id))] = int(m.param_type)
        elif kind == "STATUSTEXT":
            full = self._statustext(src, m)
            if full is not None:
                sev = _enum_name("MAV_SEVERITY", m.severity, "MAV_SEVERITY_")
                a.statustext.append(f"{sev}: {full}")
                del a.statustext[:-_MAX_TEXTS]
                text = (src, full)
                for tap in self._taps:
                    if tap.sysid == src and int(m.severity) <= _TEXT_SEVERITY_MAX:
                        tap.texts.append(full)
        for tap in self._taps:
            if tap.sysid == src:
                tap.frames.append(m)
        return text

    def _statustext(self, src: int, m: Any) -> str | None:
        """The whole text once complete (MAVLink 2 chunks share an id; the last is short)."""
        chunk = _text(m.text)
        sid = int(getattr(m, "id", 0) or 0)
        if sid == 0:
            return chunk
        parts = self._texts_partial.setdefault((src, sid), [])
        parts.append(chunk)
        if len(chunk) < 50 or len(parts) > 20:
            return "".join(self._texts_partial.pop((src, sid)))
        return None


def _is_param(m: Any, pid: str) -> bool:
    return m.get_type() == "PARAM_VALUE" and _text(m.param_id) == pid


def _item_encoder(sysid: int, seq: int, w: Waypoint, mission_type: int
                  ) -> Callable[[Any], Any]:
    local = w.frame in (mav.MAV_FRAME_LOCAL_NED, mav.MAV_FRAME_MISSION)
    x = round(w.lat_deg * 1e4) if local else round(w.lat_deg * 1e7)
    y = round(w.lon_deg * 1e4) if local else round(w.lon_deg * 1e7)
    p1, p2, p3, p4 = w.params

    def build(m: Any) -> Any:
        return m.mission_item_int_encode(sysid, AUTOPILOT_COMPID, seq, w.frame, w.command, 0,
                                         int(w.autocontinue), p1, p2, p3, p4, x, y, w.alt_m,
                                         mission_type)

    return build


def _waypoint(m: Any) -> Waypoint:
    frame = int(m.frame)
    if m.get_type() == "MISSION_ITEM":
        lat, lon = float(m.x), float(m.y)
    elif frame in (mav.MAV_FRAME_LOCAL_NED, mav.MAV_FRAME_MISSION):
        lat, lon = m.x / 1e4, m.y / 1e4
    else:
        lat, lon = m.x * 1e-7, m.y * 1e-7
    return Waypoint(lat, lon, float(m.z), int(m.command), frame,
                    (float(m.param1), float(m.param2), float(m.param3), float(m.param4)),
                    bool(m.autocontinue))
