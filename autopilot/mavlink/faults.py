"""Bytes for the fault-injection suite (``aeroswarm chaos``): malformed and hostile MAVLink.

No pymavlink type leaves this module: callers get ``bytes`` to put on a UDP socket.
"""

from __future__ import annotations

import random

from pymavlink.dialects.v20 import common as mavlink2

from autopilot.mavlink.codec import MavlinkCodec
from autopilot.mavlink.companion_link import ACCEL_XY_ALT_MASK, AUTOPILOT_COMPID, COMPANION_COMPID

MAGIC_V2 = 0xFD


def malformed_frames(rng: random.Random, n: int) -> list[bytes]:
    """``n`` MAVLink 2 frames that parse as far as their header and fail their CRC.

    Each has the v2 start byte, a plausible length and message id (HEARTBEAT, COMMAND_LONG,
    PARAM_SET, SET_POSITION_TARGET_LOCAL_NED) and random payload and checksum bytes: the worst
    case for a framer, which must read the whole frame before it can reject it.
    """
    out = []
    for _ in range(n):
        msgid = rng.choice((0, 76, 23, 84))
        plen = rng.randrange(1, 60)
        header = bytes((MAGIC_V2, plen, 0, 0, rng.randrange(256), rng.randrange(1, 256),
                        rng.randrange(256), msgid & 0xFF, (msgid >> 8) & 0xFF, msgid >> 16))
        out.append(header + rng.randbytes(plen + 2))
    return out


class NanSetpoints:
    """Well-formed SET_POSITION_TARGET_LOCAL_NED frames whose accelerations are NaN, sent as
    aircraft ``instance``'s companion (sysid i+1, compid 191) would send them."""

    def __init__(self, instance: int) -> None:
        self.sysid = instance + 1
        self.codec = MavlinkCodec(self.sysid, COMPANION_COMPID)

    def frame(self, time_boot_ms: int) -> bytes:
        nan = float("nan")
        return bytes(self.codec.pack(self.codec.mav.set_position_target_local_ned_encode(
            max(0, time_boot_ms), self.sysid, AUTOPILOT_COMPID, mavlink2.MAV_FRAME_LOCAL_NED,
            ACCEL_XY_ALT_MASK, 0.0, 0.0, nan, 0.0, 0.0, 0.0, nan, nan, 0.0, 0.0, 0.0)))
