"""MAVLink 2 framing for the HIL link: our message dataclasses <-> bytes, and a robust parser.

The parser never raises on bad input: a frame with a bad CRC, a truncated frame or random bytes is
counted in :class:`LinkStats` and skipped, so one noisy peer cannot stop the world or an autopilot.
"""

from __future__ import annotations

import math
from collections.abc import Container
from dataclasses import dataclass, field
from typing import Any

from pymavlink.dialects.v20 import common as mavlink2

from autopilot.mavlink import hil_wire
from autopilot.mavlink.signing import Signing
from autopilot.msg import ActuatorControls, GpsFix, ImuSample, TruthState
from autopilot.msg.actuators import CH_AILERON, CH_ELEVATOR, CH_RUDDER, CH_THROTTLE

MAV_MODE_FLAG_SAFETY_ARMED = mavlink2.MAV_MODE_FLAG_SAFETY_ARMED
HIL_ACTUATOR_CONTROLS_FLAGS_LOCKSTEP = 1  # PX4 sets this bit when it runs in lockstep

Decoded = ImuSample | GpsFix | TruthState | ActuatorControls


@dataclass
class LinkStats:
    """Counters of one receiving side; every dropped byte or frame is counted, never silent."""

    frames_ok: int = 0
    bad_frames: int = 0
    """Frames with a bad CRC, a bad length or an unknown message id."""
    bad_values: int = 0
    """Well-formed frames whose values were refused (NaN, out of range)."""
    ignored: int = 0
    """Well-formed frames of a type this link does not use."""
    by_type: dict[str, int] = field(default_factory=dict)


def _finite(*values: float) -> bool:
    return all(map(math.isfinite, values))  # map: no generator frame per value (hot path)


class MavlinkCodec:
    """Encoder and robust parser for one end of a MAVLink 2 link.

    Parameters
    ----------
    sysid, compid
        This end's identity, written into every frame it sends.
    """

    def __init__(self, sysid: int, compid: int, dialect: Any = mavlink2) -> None:
        # ``dialect``: a pymavlink v20 dialect module. The MAVLink server passes ``development``
        # (a superset of common) because the standard-modes messages live only there.
        self._tx = dialect.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        self._rx = dialect.MAVLink(None)
        self._dialect = dialect
        self._scratch: Any = None  # a decoder for repack, made on first use
        self._buf = bytearray()
        self.stats = LinkStats()
        self.signing: Signing | None = None
        """When set (:meth:`attach_signing`), frames are signed out and checked in."""

    def attach_signing(self, signing: Signing, link_id: int = 0) -> None:
        """Sign outgoing frames with ``link_id`` and drop incoming frames that ``signing``
        rejects (counted in ``signing.stats``, not as bad frames: they are well formed)."""
        self.signing = signing
        self._tx.signing.link_id = link_id

    @property
    def mav(self) -> Any:
        """This end's pymavlink encoder (adapter-internal): build messages with ``*_encode``."""
        return self._tx

    def pack(self, msg: Any) -> bytes:
        """Frame a pymavlink message built with :attr:`mav`, advancing this end's sequence
        number as pymavlink's own ``send`` does (GCSs compute link loss from seq gaps)."""
        if self.signing is not None:
            self.signing.prepare(self._tx)
        data = bytes(msg.pack(self._tx))
        self._tx.seq = (self._tx.seq + 1) % 256
        return data

    def repack(self, frame: bytes) -> bytes:
        """Frame again a frame this end packed earlier: a new sequence number and, with
        signing, a new timestamp, so that frames leave in the order both rise (a signing peer
        rejects an older timestamp on a stream as a replay)."""
        if self._scratch is None:
            self._scratch = self._dialect.MAVLink(None)
        return self.pack(self._scratch.decode(bytearray(frame)))

    # -- encoding -------------------------------------------------------------------------
    def encode(self, msg: Decoded) -> bytes:
        """Frame one message (pre-built struct framing, byte for byte pymavlink's, unless the
        link is signed: see :mod:`autopilot.mavlink.hil_wire`)."""
        args: tuple
        if isinstance(msg, ImuSample):
            a, g, m = msg.accel_body_m_s2, msg.gyro_body_rad_s, msg.mag_body_gauss
            spec, args = hil_wire.HIL_SENSOR, (
                msg.time_us, a[0], a[1], a[2], g[0], g[1], g[2], m[0], m[1], m[2],
                msg.abs_pressure_hpa, msg.diff_pressure_hpa, msg.pressure_alt_m,
                msg.temperature_degc, msg.fields_updated, 0,
            )
        elif isinstance(msg, GpsFix):
            vn, ve, vd = msg.vel_ned_m_s
            gs = math.hypot(vn, ve)
            cog = math.degrees(math.atan2(ve, vn)) % 360.0
            spec, args = hil_wire.HIL_GPS, (
                msg.time_us, msg.fix_type, round(msg.lat_deg * 1e7), round(msg.lon_deg * 1e7),
                round(msg.alt_m * 1000), _u16(msg.eph_m * 100), _u16(msg.epv_m * 100),
                _u16(gs * 100), _i16(vn * 100), _i16(ve * 100), _i16(vd * 100),
                _u16(cog * 100), min(msg.satellites, 255), 0, 0,
            )
        elif isinstance(msg, TruthState):
            v = msg.velocity_ned_m_s
            a = msg.accel_body_m_s2
            r = msg.rates_body_rad_s
            spec, args = hil_wire.HIL_STATE_QUATERNION, (
                msg.time_us, list(msg.attitude_q), r[0], r[1], r[2],
                round(msg.lat_deg * 1e7), round(msg.lon_deg * 1e7), round(msg.alt_m * 1000),
                _i16(v[0] * 100), _i16(v[1] * 100), _i16(v[2] * 100),
                _u16(msg.indicated_airspeed_m_s * 100), _u16(msg.true_airspeed_m_s * 100),
                # Saturated, not raised: an airframe flown into the ground (a dead autopilot's,
                # on its last commands) reads tens of g for a step, beyond int16 mG.
                _i16(a[0] / 9.80665 * 1000), _i16(a[1] / 9.80665 * 1000),
                _i16(a[2] / 9.80665 * 1000),
            )
        elif isinstance(msg, ActuatorControls):
            controls = [0.0] * 16
            controls[CH_AILERON] = msg.aileron
            controls[CH_ELEVATOR] = msg.elevator
            controls[CH_RUDDER] = msg.rudder
            controls[CH_THROTTLE] = msg.throttle
            mode = MAV_MODE_FLAG_SAFETY_ARMED if msg.armed else 0
            spec, args = hil_wire.HIL_ACTUATOR_CONTROLS, (
                msg.time_us, controls, mode, HIL_ACTUATOR_CONTROLS_FLAGS_LOCKSTEP
            )
        else:  # pragma: no cover - the type union is closed
            raise TypeError(f"cannot encode {type(msg).__name__}")
        mav = self._tx
        if self.signing is not None:
            return self.pack(getattr(mav, spec.name.lower() + "_encode")(*args))
        data = hil_wire.frame(spec, mav.seq, mav.srcSystem, mav.srcComponent, args)
        mav.seq = (mav.seq + 1) % 256
        return data

    def heartbeat(self, mav_type: int, autopilot: int) -> bytes:
        """A HEARTBEAT frame (the HIL link sends one per second of simulated time, as PX4 does)."""
        return self.pack(self._tx.heartbeat_encode(mav_type, autopilot, 0, 0, 0))

    # -- decoding -------------------------------------------------------------------------
    def decode(self, data: bytes) -> list[Decoded]:
        """Parse bytes (any split across calls) into messages; count and skip what is bad."""
        out: list[Decoded] = []
        for f in self.frames(data, hil=True):
            kind = f.get_type()
            self.stats.by_type[kind] = self.stats.by_type.get(kind, 0) + 1
            msg = self._convert(kind, f)
            if msg is None:
                continue
            self.stats.frames_ok += 1
            out.append(msg)
        return out

    def frames(self, data: bytes, hil: bool = False,
               only: Container[int] | None = None) -> list[Any]:
        """Split bytes into verified pymavlink messages (adapter-internal).

        ``hil``: parse unsigned HIL frames with :mod:`autopilot.mavlink.hil_wire` (objects with
        the same field attributes and ``get_type``, not pymavlink messages), for :meth:`decode`.

        ``only``: the message ids wanted; a well-formed frame of any other id (its CRC checked,
        ~1 us, where pymavlink's decode costs ~20) is dropped and counted in ``ignored``.

        Unlike pymavlink's own parser, a frame that fails its CRC costs only its first byte: the
        scan restarts one byte later, so a valid frame that follows garbage (whose stray 0xFD
        announced a long length) is still found, as mavlink-router's framer does.
        """
        buf = self._buf
        buf += data
        out: list[Any] = []
        while True:
            start = _find_magic(buf)
            if start < 0:
                if buf:  # no start byte in it: all noise, even a single byte (fuzzing found
                    self.stats.bad_frames += 1  # one-byte reads of noise went uncounted)
                buf.clear()
                break
            if start:
                self.stats.bad_frames += 1
                del buf[:start]
            if len(buf) < 3:
                break
            if buf[0] == 0xFD:
                need = 12 + buf[1] + (13 if buf[2] & 0x01 else 0)
            else:
                need = 8 + buf[1]
            if len(buf) < need:
                break
            if only is not None and self.signing is None and _skippable(buf, need, only):
                self.stats.ignored += 1
                del buf[:need]
                continue
            if hil and self.signing is None:
                f = hil_wire.parse(buf)
                if f is hil_wire.BAD:
                    self.stats.bad_frames += 1
                    del buf[:1]
                    continue
                if f is not None:
                    del buf[:need]
                    out.append(f)
                    continue
            try:
                msg = self._rx.decode(buf[:need])
            except Exception:  # noqa: BLE001 - pymavlink raises assorted errors on garbage
                self.stats.bad_frames += 1
                del buf[:1]
                continue
            if msg.get_type().startswith("UNKNOWN"):
                # No CRC_EXTRA is known for this id, so the frame is unverifiable: treat as noise.
                self.stats.bad_frames += 1
                del buf[:1]
                continue
            del buf[:need]
            if self.signing is not None and not self.signing.accept(msg):
                continue
            out.append(msg)
        return out

    def drop_partial(self) -> list[Decoded]:
        """Drop the first buffered byte and rescan: call when a partial frame has waited too long.

        A stray start byte in noise announces a frame that never completes and would hold the
        valid frames behind it; on a silent link the caller gives it up with this.
        """
        if not self._buf:
            return []
        self.stats.bad_frames += 1
        del self._buf[:1]
        return self.decode(b"")

    def flush_frames(self, only: Container[int] | None = None) -> list[Any]:
        """End of a datagram: give up the partial frame and return the frames behind it.

        For datagram links (UDP), where a frame never spans two datagrams: a stray start byte
        announcing a long frame is dropped (counted bad) and the rest rescanned, so neither
        the valid frames after it nor those of the next datagram are held back.
        """
        out: list[Any] = []
        while self._buf:
            self.stats.bad_frames += 1
            del self._buf[:1]
            out += self.frames(b"", only=only)
        return out

    def _convert(self, kind: str, f: Any) -> Decoded | None:
        if kind == "HIL_ACTUATOR_CONTROLS":
            c = f.controls
            if not _finite(*c[:4]):
                self.stats.bad_values += 1
                return None
            return ActuatorControls(
                time_us=int(f.time_usec),
                aileron=_clip(c[CH_AILERON], -1.0, 1.0),
                elevator=_clip(c[CH_ELEVATOR], -1.0, 1.0),
                rudder=_clip(c[CH_RUDDER], -1.0, 1.0),
                throttle=_clip(c[CH_THROTTLE], 0.0, 1.0),
                armed=bool(f.mode & MAV_MODE_FLAG_SAFETY_ARMED),
            )
        if kind == "HIL_SENSOR":
            vals = (f.xacc, f.yacc, f.zacc, f.xgyro, f.ygyro, f.zgyro, f.xmag, f.ymag, f.zmag,
                    f.abs_pressure, f.diff_pressure, f.pressure_alt, f.temperature)
            if not _finite(*vals):
                self.stats.bad_values += 1
                return None
            return ImuSample(
                time_us=int(f.time_usec),
                accel_body_m_s2=(f.xacc, f.yacc, f.zacc),
                gyro_body_rad_s=(f.xgyro, f.ygyro, f.zgyro),
                mag_body_gauss=(f.xmag, f.ymag, f.zmag),
                abs_pressure_hpa=f.abs_pressure,
                diff_pressure_hpa=f.diff_pressure,
                pressure_alt_m=f.pressure_alt,
                temperature_degc=f.temperature,
                fields_updated=int(f.fields_updated),
            )
        if kind == "HIL_GPS":
            if not (-900_000_000 <= f.lat <= 900_000_000 and -1_800_000_000 <= f.lon
                    <= 1_800_000_000):
                # Off the globe: the estimator would carry it into every position it reports
                # (fuzzing found lat -214 deg overflowing GLOBAL_POSITION_INT).
                self.stats.bad_values += 1
                return None
            return GpsFix(
                time_us=int(f.time_usec),
                lat_deg=f.lat * 1e-7,
                lon_deg=f.lon * 1e-7,
                alt_m=f.alt * 1e-3,
                vel_ned_m_s=(f.vn * 0.01, f.ve * 0.01, f.vd * 0.01),
                eph_m=f.eph * 0.01,
                epv_m=f.epv * 0.01,
                fix_type=int(f.fix_type),
                satellites=int(f.satellites_visible),
            )
        if kind == "HIL_STATE_QUATERNION":
            return _truth_from_hil_state(f)
        self.stats.ignored += 1
        return None


def _truth_from_hil_state(f: Any) -> TruthState:
    """HIL_STATE_QUATERNION back to a TruthState; what the message does not carry is NaN
    (the local position: the receiver converts lat/lon with its own origin)."""
    w, x, y, z = (float(v) for v in f.attitude_quaternion)
    roll = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = math.asin(max(-1.0, min(1.0, 2 * (w * y - z * x))))
    yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    nan = math.nan
    g = 9.80665 / 1000.0
    return TruthState(
        time_us=int(f.time_usec), lat_deg=f.lat * 1e-7, lon_deg=f.lon * 1e-7, alt_m=f.alt * 1e-3,
        position_ned_m=(nan, nan, nan),
        velocity_ned_m_s=(f.vx * 0.01, f.vy * 0.01, f.vz * 0.01),
        attitude_q=(w, x, y, z), euler_rad=(roll, pitch, yaw),
        rates_body_rad_s=(f.rollspeed, f.pitchspeed, f.yawspeed),
        accel_body_m_s2=(f.xacc * g, f.yacc * g, f.zacc * g),
        true_airspeed_m_s=f.true_airspeed * 0.01, indicated_airspeed_m_s=f.ind_airspeed * 0.01,
        alpha_rad=nan, beta_rad=nan, on_ground=False, static_pressure_hpa=nan,
        air_temperature_degc=nan, qbar_hpa=nan, wind_ned_m_s=(nan, nan, nan),
    )


def frame_msgid(frame: bytes | bytearray) -> int:
    """The message id of one whole MAVLink 1 or 2 frame (-1 if it is not one)."""
    if len(frame) >= 10 and frame[0] == 0xFD:
        return frame[7] | frame[8] << 8 | frame[9] << 16
    if len(frame) >= 6 and frame[0] == 0xFE:
        return frame[5]
    return -1


def _skippable(buf: bytearray, need: int, only: Container[int]) -> bool:
    """Whether the whole frame at the start of ``buf`` (``need`` bytes) is of a known id not in
    ``only`` and its CRC holds (a frame failing it goes on to the normal path: counted bad)."""
    mid = frame_msgid(buf)
    if mid < 0 or mid in only:
        return False
    cls = mavlink2.mavlink_map.get(mid)
    if cls is None:
        return False
    if buf[0] == 0xFD:
        end = 10 + buf[1]
    else:
        end = 6 + buf[1]
    if end + 2 > need:
        return False
    mv = memoryview(buf)
    try:
        crc = hil_wire.frame_crc(mv[1:end], bytes([cls.crc_extra]))
    finally:
        mv.release()
    return bool(crc == buf[end] | buf[end + 1] << 8)


def _find_magic(buf: bytearray) -> int:
    """Index of the first MAVLink 1 or 2 start byte, or -1."""
    i2 = buf.find(0xFD)
    i1 = buf.find(0xFE)
    if i1 < 0:
        return i2
    if i2 < 0:
        return i1
    return min(i1, i2)


def _u16(v: float) -> int:
    return max(0, min(65535, round(v)))


def _i16(v: float) -> int:
    return max(-32768, min(32767, round(v)))


def _clip(v: float, lo: float, hi: float) -> float:
    return lo if v < lo else hi if v > hi else float(v)
