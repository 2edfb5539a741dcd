"""A listening GCS endpoint that keeps each aircraft's latest status as plain data.

Used by ``aeroswarm run`` (progress bar, readiness) and ``aeroswarm gcs``; no pymavlink type
leaves this module.
"""

from __future__ import annotations

import socket
from dataclasses import dataclass, field

from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink2

from autopilot.mavlink.codec import MavlinkCodec

GCS_SYSID = 255
GCS_COMPID = 190
WANTED = frozenset((mavlink2.MAVLINK_MSG_ID_HEARTBEAT, mavlink2.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
                    mavlink2.MAVLINK_MSG_ID_VFR_HUD, mavlink2.MAVLINK_MSG_ID_STATUSTEXT))
"""What :meth:`SwarmMonitor._on` reads; the rest of the telemetry (the autopilots send it all,
~46 frames a second each) is CRC-checked and counted, not decoded: decoding it cost
``aeroswarm run`` more CPU than some of the swarm's processes."""


@dataclass
class AircraftStatus:
    sysid: int
    addr: tuple[str, int] | None = None
    mode: str = "?"
    armed: bool = False
    time_s: float = 0.0
    lat_deg: float = float("nan")
    lon_deg: float = float("nan")
    alt_m: float = float("nan")
    groundspeed_m_s: float = float("nan")
    airspeed_m_s: float = float("nan")
    heartbeats: int = 0
    frames: int = 0
    """Frames of the :data:`WANTED` kinds received."""
    statustext: list[str] = field(default_factory=list)


class SwarmMonitor:
    """Bind a UDP port that autopilots send their GCS telemetry to; answer nothing unasked."""

    def __init__(self, bind: tuple[str, int]) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(bind)
        self.sock.setblocking(False)
        self.codec = MavlinkCodec(GCS_SYSID, GCS_COMPID)
        self.aircraft: dict[int, AircraftStatus] = {}
        self.bad_frames = 0

    def fileno(self) -> int:
        return self.sock.fileno()

    def poll(self) -> None:
        while True:
            try:
                data, addr = self.sock.recvfrom(65536)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                return
            for m in self.codec.frames(data, only=WANTED) + self.codec.flush_frames(WANTED):
                self._on(m, addr)
            self.bad_frames = self.codec.stats.bad_frames

    def _on(self, m: object, addr: tuple[str, int]) -> None:
        src = m.get_srcSystem()  # type: ignore[attr-defined]
        if m.get_srcComponent() != 1:  # type: ignore[attr-defined]
            return
        a = self.aircraft.setdefault(src, AircraftStatus(src))
        a.addr = addr
        a.frames += 1
        kind = m.get_type()  # type: ignore[attr-defined]
        if kind == "HEARTBEAT":
            a.heartbeats += 1
            a.mode = mavutil.mode_string_v10(m)
            a.armed = bool(m.base_mode & mavlink2.MAV_MODE_FLAG_SAFETY_ARMED)  # type: ignore[attr-defined]
        elif kind == "GLOBAL_POSITION_INT":
            a.time_s = m.time_boot_ms / 1000.0  # type: ignore[attr-defined]
            a.lat_deg = m.lat * 1e-7  # type: ignore[attr-defined]
            a.lon_deg = m.lon * 1e-7  # type: ignore[attr-defined]
            a.alt_m = m.relative_alt / 1000.0  # type: ignore[attr-defined]
        elif kind == "VFR_HUD":
            a.groundspeed_m_s = float(m.groundspeed)  # type: ignore[attr-defined]
            a.airspeed_m_s = float(m.airspeed)  # type: ignore[attr-defined]
        elif kind == "STATUSTEXT":
            a.statustext.append(str(m.text))  # type: ignore[attr-defined]

    def close(self) -> None:
        self.sock.close()
