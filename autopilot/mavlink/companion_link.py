"""The companion's MAVLink link to its autopilot (UDP 14540+i), as MAVSDK's offboard plugin uses.

The companion is MAV_TYPE_ONBOARD_CONTROLLER, compid 191 (QGroundControl ignores it as a vehicle).
It asks for LOCAL_POSITION_NED at its outer rate, and answers each with an acceleration setpoint
(SET_POSITION_TARGET_LOCAL_NED) stamped with the state's time_boot_ms: the autopilot's lockstep key.
It turns off the other default streams on its link (MAV_CMD_SET_MESSAGE_INTERVAL, -1), as a
MAVSDK companion sets the rates it needs: it reads only states, heartbeats, acks and
STATUSTEXT, and decoding about 40 unread messages per outer step cost it about a quarter of
its CPU (docs/mavlink.md).
"""

from __future__ import annotations

import socket
from dataclasses import dataclass

from pymavlink.dialects.v20 import common as mavlink2

from autopilot.mavlink.codec import MavlinkCodec
from autopilot.mavlink.server import DEFAULT_RATES_HZ
from autopilot.msg.state import LocalState

COMPANION_COMPID = 191
AUTOPILOT_COMPID = 1
# Use x, y ignored; z position used (altitude hold); velocities ignored; afx, afy used; afz, yaw
# and yaw rate ignored.
ACCEL_XY_ALT_MASK = 1 | 2 | 8 | 16 | 32 | 256 | 1024 | 2048  # = 3387
READ_STREAMS = (mavlink2.MAVLINK_MSG_ID_HEARTBEAT, mavlink2.MAVLINK_MSG_ID_LOCAL_POSITION_NED)
"""The default streams the companion reads; it turns the others off on its link."""


@dataclass
class CompanionLinkStats:
    datagrams: int = 0
    states: int = 0
    setpoints_sent: int = 0
    acks: int = 0
    statustext: list[str] | None = None


class CompanionLink:
    """UDP to ``autopilot_addr``; non-blocking receive through :meth:`poll`."""

    def __init__(self, instance: int, autopilot_addr: tuple[str, int]) -> None:
        self.instance = instance
        self.sysid = instance + 1
        self.addr = autopilot_addr
        self.codec = MavlinkCodec(self.sysid, COMPANION_COMPID)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("0.0.0.0", 0))
        self.sock.setblocking(False)
        self.stats = CompanionLinkStats(statustext=[])
        self.interval_acked = False
        self.mode: int | None = None
        """The autopilot's custom_mode (ArduPlane numbering) from its last HEARTBEAT."""
        self.armed = False
        """MAV_MODE_FLAG_SAFETY_ARMED of its last HEARTBEAT."""

    def fileno(self) -> int:
        return self.sock.fileno()

    def _send(self, msg: object) -> None:
        try:
            self.sock.sendto(self.codec.pack(msg), self.addr)
        except OSError:
            pass  # the autopilot is not up yet; heartbeats repeat

    def heartbeat(self) -> None:
        mav = self.codec.mav
        self._send(mav.heartbeat_encode(mavlink2.MAV_TYPE_ONBOARD_CONTROLLER,
                                        mavlink2.MAV_AUTOPILOT_INVALID, 0, 0,
                                        mavlink2.MAV_STATE_ACTIVE))

    def request_state_interval(self, interval_us: int) -> None:
        """LOCAL_POSITION_NED every ``interval_us``, and every other default stream off."""
        mav = self.codec.mav
        self._send(mav.command_long_encode(
            self.sysid, AUTOPILOT_COMPID, mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
            mavlink2.MAVLINK_MSG_ID_LOCAL_POSITION_NED, interval_us, 0, 0, 0, 0, 0))
        for mid in DEFAULT_RATES_HZ:
            if mid not in READ_STREAMS:
                self._send(mav.command_long_encode(
                    self.sysid, AUTOPILOT_COMPID, mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                    mid, -1, 0, 0, 0, 0, 0))

    def send_accel(self, time_us: int, accel_ne_m_s2: tuple[float, float],
                   altitude_m: float) -> None:
        """An acceleration setpoint (local NED) with the altitude held; the lockstep answer."""
        mav = self.codec.mav
        self._send(mav.set_position_target_local_ned_encode(
            time_us // 1000, self.sysid, AUTOPILOT_COMPID, mavlink2.MAV_FRAME_LOCAL_NED,
            ACCEL_XY_ALT_MASK, 0.0, 0.0, -altitude_m, 0.0, 0.0, 0.0,
            accel_ne_m_s2[0], accel_ne_m_s2[1], 0.0, 0.0, 0.0))
        self.stats.setpoints_sent += 1

    def poll(self) -> list[LocalState]:
        """Read every waiting datagram; return the states received, in order."""
        out: list[LocalState] = []
        while True:
            try:
                data, _ = self.sock.recvfrom(65536)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:
                break
            self.stats.datagrams += 1
            for m in self.codec.frames(data) + self.codec.flush_frames():
                kind = m.get_type()
                if kind == "LOCAL_POSITION_NED":
                    self.stats.states += 1
                    out.append(LocalState(int(m.time_boot_ms) * 1000, (m.x, m.y, m.z),
                                          (m.vx, m.vy, m.vz)))
                elif kind == "COMMAND_ACK" and m.command == mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL:
                    # The first ack answers the state interval (sent first); a later refusal
                    # of a stream to turn off must not make it ask again.
                    self.interval_acked |= m.result == mavlink2.MAV_RESULT_ACCEPTED
                    self.stats.acks += 1
                elif kind == "HEARTBEAT" and m.get_srcComponent() == AUTOPILOT_COMPID:
                    # The mode tells the companion when its aircraft was taken off the plan
                    # (a failsafe's LOITER) and handed back (GUIDED): autopilot/companion.py.
                    self.mode = int(m.custom_mode)
                    self.armed = bool(m.base_mode & mavlink2.MAV_MODE_FLAG_SAFETY_ARMED)
                elif kind == "STATUSTEXT" and self.stats.statustext is not None:
                    self.stats.statustext.append(str(m.text))
        return out

    def close(self) -> None:
        self.sock.close()
