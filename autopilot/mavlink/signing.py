"""MAVLink 2 message signing: the key file, the acceptance policy, and SETUP_SIGNING.

One :class:`Signing` per process holds the secret key (32 bytes) and the replay state; every
:class:`~autopilot.mavlink.codec.MavlinkCodec` of the process is attached to it with its own
link id. Outgoing frames are signed by pymavlink's own framing (``MAVLink.signing``: link id,
48-bit timestamp, SHA-256 signature appended, ``MAVLINK_IFLAG_SIGNED`` set); incoming frames
are checked here, in this order [MAVLink guide "Message Signing"; pymavlink
``MAVLink.check_signature``]:

1. unsigned: accepted only when the policy callback allows that message (read-only requests,
   see :func:`read_only`), else rejected as ``unsigned``;
2. signature = the first 48 bits of SHA-256(key + frame without its signature) must match,
   else ``bad_signature`` (a wrong key, a tampered frame);
3. the timestamp (10 us units since 2015-01-01 UTC) must be newer than the last one accepted
   on that (sysid, compid, link id) stream, else ``replay``; the first frame of a new stream
   may be at most one minute behind our clock, else ``stale`` (an old recording replayed).

The check is done here rather than by pymavlink's ``check_signature`` because that one records
a stream's timestamp *before* it verifies the signature (a forged frame with a future timestamp
would lock the real GCS out), logs every frame at INFO, and compares non-constant-time.

Keys live in a file with mode 0600 holding 64 hex digits (:func:`write_key_file`); a file that
group or others can read is refused (:func:`load_key_file`). ``aeroswarm keygen`` creates one.
"""

from __future__ import annotations

import hashlib
import hmac
import logging
import os
import secrets
import stat
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pymavlink.dialects.v20 import common as mavlink2

from autopilot.errors import SigningError
from autopilot.params import Param

log = logging.getLogger("aeroswarm.signing")

KEY_LEN = 32
EPOCH_2015_S = 1420070400
"""Unix time of 2015-01-01T00:00:00Z, the signing timestamp's epoch."""
NEW_STREAM_MAX_AGE = 60 * 100_000
"""A new stream's first timestamp may lag our clock by at most this (one minute, 10 us units),
as pymavlink and the C library."""
SIGNATURE_BLOCK = 13  # link id (1) + timestamp (6) + signature (6)
IFLAG_SIGNED = 0x01

REASONS = ("unsigned", "bad_signature", "replay", "stale")
"""Why a frame was rejected; :attr:`SigningStats.rejected` counts each."""

PARAMS = (
    Param("SIGN_ALLOW_RO", 1, "", 0, 1,
          "With signing on: 1 accepts unsigned read-only requests (heartbeat, timesync, "
          "parameter and mission reads, REQUEST_MESSAGE) so a GCS without the key can watch "
          "the telemetry; 0 drops every unsigned frame. Commands, PARAM_SET, setpoints and "
          "mission uploads always need a valid signature.", int),
)

_READ_ONLY_MSGS = frozenset({
    "HEARTBEAT", "TIMESYNC", "PARAM_REQUEST_LIST", "PARAM_REQUEST_READ",
    "MISSION_REQUEST_LIST", "MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_ACK",
})
_READ_ONLY_COMMANDS = frozenset({
    mavlink2.MAV_CMD_REQUEST_MESSAGE, mavlink2.MAV_CMD_GET_MESSAGE_INTERVAL,
    mavlink2.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, mavlink2.MAV_CMD_GET_HOME_POSITION,
})


def read_only(msg: Any) -> bool:
    """Whether a message only asks to be told something (never changes the aircraft).

    Stream-rate requests (SET_MESSAGE_INTERVAL, REQUEST_DATA_STREAM) are not read-only: rates
    are per link, so an unsigned peer could silence the telemetry of a signed GCS on that link.
    """
    kind = msg.get_type()
    if kind in _READ_ONLY_MSGS:
        return True
    if kind in ("COMMAND_LONG", "COMMAND_INT"):
        return int(msg.command) in _READ_ONLY_COMMANDS
    return False


def allow_read_only(params: Any) -> Callable[[Any], bool]:
    """The autopilot's policy for unsigned frames: read-only ones while ``SIGN_ALLOW_RO`` is 1
    (read live, so a signed PARAM_SET takes effect at once)."""
    return lambda msg: bool(params.get("SIGN_ALLOW_RO")) and read_only(msg)


def timestamp_from_unix(unix_s: float) -> int:
    """A signing timestamp (10 us units since 2015-01-01 UTC) from Unix time."""
    return max(0, int((unix_s - EPOCH_2015_S) * 100_000))


def key_from_passphrase(passphrase: str) -> bytes:
    """SHA-256 of the passphrase: how MAVProxy (``signing setup``) and QGroundControl turn a
    passphrase into a key, so the same words configure them."""
    return hashlib.sha256(passphrase.encode()).digest()


def new_key() -> bytes:
    """32 random bytes from the OS's CSPRNG."""
    return secrets.token_bytes(KEY_LEN)


def write_key_file(path: Path, key: bytes, overwrite: bool = False) -> None:
    """Write ``key`` as 64 hex digits to ``path``, created with mode 0600 (atomically).

    Raises
    ------
    SigningError
        The key is not 32 bytes, or ``path`` exists and ``overwrite`` is false.
    """
    if len(key) != KEY_LEN:
        raise SigningError(f"signing key: want {KEY_LEN} bytes, got {len(key)}")
    if path.exists() and not overwrite:
        raise SigningError(f"key file {path} exists (not overwritten)")
    tmp = path.with_name(path.name + ".tmp")
    tmp.unlink(missing_ok=True)
    # Created 0600 from the start: the key is never readable by others, not even briefly.
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    try:
        os.write(fd, (key.hex() + "\n").encode())
        os.fsync(fd)
    finally:
        os.close(fd)
    os.chmod(tmp, 0o600)  # whatever the umask
    os.replace(tmp, path)


def load_key_file(path: Path) -> bytes:
    """Read a key written by :func:`write_key_file`.

    Raises
    ------
    SigningError
        Missing, not a regular file, readable or writable by group or others, or not 64 hex
        digits; the message names the file and the problem.
    """
    try:
        st = os.stat(path)
    except OSError as exc:
        raise SigningError(f"key file {path}: {exc.strerror}") from None
    if not stat.S_ISREG(st.st_mode):
        raise SigningError(f"key file {path}: not a regular file")
    mode = stat.S_IMODE(st.st_mode)
    if mode & 0o077:
        raise SigningError(f"key file {path}: mode {mode:04o} lets group/others access the "
                           f"secret; refused (chmod 600 {path})")
    text = path.read_text().strip()
    try:
        key = bytes.fromhex(text)
    except ValueError:
        raise SigningError(f"key file {path}: not hex ({len(text)} characters)") from None
    if len(key) != KEY_LEN:
        raise SigningError(f"key file {path}: want {KEY_LEN} bytes, got {len(key)}")
    return key


@dataclass
class SigningStats:
    """Counters of the incoming frames' fate while signing is on."""

    signed_ok: int = 0
    unsigned_allowed: int = 0
    """Unsigned frames accepted by the policy (read-only requests)."""
    rejected: dict[str, int] = field(default_factory=lambda: dict.fromkeys(REASONS, 0))
    """Reason (:data:`REASONS`) -> frames rejected."""
    rejected_by_type: dict[str, int] = field(default_factory=dict)
    last_rejection: str = ""
    """``reason MESSAGE_TYPE from sysid/compid`` of the last rejected frame."""

    @property
    def rejected_total(self) -> int:
        return sum(self.rejected.values())


def frame_signed(buf: bytes | bytearray) -> bool:
    """Whether a whole frame carries a MAVLink 2 signature block."""
    return len(buf) > 12 + SIGNATURE_BLOCK and buf[0] == 0xFD and bool(buf[2] & IFLAG_SIGNED)


class Signing:
    """The signing state of one process: key, acceptance policy, replay windows.

    Parameters
    ----------
    key
        The 32-byte secret, or None (signing off: everything accepted, nothing signed).
    unsigned_ok
        Policy for unsigned frames while signing is on: called with the pymavlink message,
        True accepts it. None: reject every unsigned frame.
    key_path
        Where SETUP_SIGNING saves a new key (mode 0600); None: kept in memory only.
    clock
        Wall clock, Unix seconds (injected; the timestamps are real time, not simulated, so
        they stay valid for peers across runs at any speed-up).
    """

    def __init__(self, key: bytes | None, unsigned_ok: Callable[[Any], bool] | None = None,
                 key_path: Path | None = None, clock: Callable[[], float] = time.time) -> None:
        if key is not None and len(key) != KEY_LEN:
            raise SigningError(f"signing key: want {KEY_LEN} bytes, got {len(key)}")
        self.key = key
        self.unsigned_ok = unsigned_ok
        self.key_path = key_path
        self.clock = clock
        self.stats = SigningStats()
        self.streams: dict[tuple[int, int, int], int] = {}
        """(sysid, compid, link id) -> last accepted timestamp."""
        self._rx_max = 0

    @classmethod
    def from_file(cls, path: Path, unsigned_ok: Callable[[Any], bool] | None = None,
                  clock: Callable[[], float] = time.time) -> Signing:
        """Signing with the key in ``path`` (refused if its mode is looser than 0600)."""
        return cls(load_key_file(path), unsigned_ok, path, clock)

    @property
    def enabled(self) -> bool:
        return self.key is not None

    def now(self) -> int:
        """Our timestamp: the wall clock, or the newest accepted one if that is ahead."""
        return max(timestamp_from_unix(self.clock()), self._rx_max)

    # -- outgoing ---------------------------------------------------------------------------
    def prepare(self, mav: Any) -> None:
        """Set up a pymavlink encoder to sign its next frame (or not, when signing is off).

        pymavlink adds one to the timestamp per frame; here it is also kept up with the clock,
        so it never lags real time by more than a frame.
        """
        s = mav.signing
        if self.key is None:
            s.sign_outgoing = False
            s.secret_key = None
            return
        s.secret_key = self.key
        s.sign_outgoing = True
        now = self.now()
        if s.timestamp < now:
            s.timestamp = now

    # -- incoming ---------------------------------------------------------------------------
    def accept(self, msg: Any) -> bool:
        """Decide on one decoded frame; count and log what is rejected."""
        if self.key is None:
            return True
        buf = msg.get_msgbuf()
        if not frame_signed(buf):
            if self.unsigned_ok is not None and self.unsigned_ok(msg):
                self.stats.unsigned_allowed += 1
                return True
            return self._reject("unsigned", msg)
        body = bytes(buf[:-6])
        sig = hashlib.sha256(self.key + body).digest()[:6]
        if not hmac.compare_digest(sig, bytes(buf[-6:])):
            return self._reject("bad_signature", msg)
        link_id = buf[-SIGNATURE_BLOCK]
        ts = int.from_bytes(buf[-12:-6], "little")
        stream = (msg.get_srcSystem(), msg.get_srcComponent(), int(link_id))
        last = self.streams.get(stream)
        if last is not None:
            if ts <= last:
                return self._reject("replay", msg)
        elif ts + NEW_STREAM_MAX_AGE < self.now():
            return self._reject("stale", msg)
        self.streams[stream] = ts
        self._rx_max = max(self._rx_max, ts)
        self.stats.signed_ok += 1
        return True

    def trusted(self, msg: Any) -> bool:
        """Whether an accepted frame is authenticated (signing off, or it was signed): an
        unsigned read-only frame is answered but must not, e.g., feed the GCS-loss failsafe."""
        return self.key is None or frame_signed(msg.get_msgbuf())

    def _reject(self, reason: str, msg: Any) -> bool:
        st = self.stats
        n = st.rejected[reason] = st.rejected[reason] + 1
        kind = msg.get_type()
        st.rejected_by_type[kind] = st.rejected_by_type.get(kind, 0) + 1
        st.last_rejection = f"{reason} {kind} from {msg.get_srcSystem()}/{msg.get_srcComponent()}"
        if n & (n - 1) == 0:  # the 1st, 2nd, 4th, 8th ... of each reason: loud, never a flood
            log.warning("signing: rejected %s (%d %s so far)", st.last_rejection, n, reason)
        return False

    # -- SETUP_SIGNING ----------------------------------------------------------------------
    def install(self, key: bytes, initial_timestamp: int) -> str:
        """Install a key from SETUP_SIGNING (all-zero key and timestamp: signing off).

        The new key is saved to :attr:`key_path` (0600) when one is set; with signing turned
        off the key file is removed, so a restart does not silently turn it back on.
        Returns a one-line description for the STATUSTEXT.

        Raises
        ------
        SigningError
            The key is not 32 bytes, or it could not be saved (the old key stays in force).
        """
        key = bytes(key)
        if len(key) != KEY_LEN:
            raise SigningError(f"SETUP_SIGNING: want a {KEY_LEN}-byte key, got {len(key)}")
        if not any(key) and initial_timestamp == 0:
            if self.key_path is not None:
                self.key_path.unlink(missing_ok=True)
            self.key = None
            log.warning("signing: turned off by SETUP_SIGNING")
            return "signing off"
        if self.key_path is not None:
            try:
                write_key_file(self.key_path, key, overwrite=True)
            except OSError as exc:
                raise SigningError(f"SETUP_SIGNING: key not saved to {self.key_path}: "
                                   f"{exc.strerror}") from None
        self.key = key
        self._rx_max = max(self._rx_max, int(initial_timestamp))
        log.warning("signing: new key installed by SETUP_SIGNING%s",
                    f", saved to {self.key_path}" if self.key_path else "")
        return "signing key installed" + (" and saved" if self.key_path else "")


__all__ = ["NEW_STREAM_MAX_AGE", "PARAMS", "REASONS", "Signing", "SigningStats",
           "allow_read_only", "frame_signed", "key_from_passphrase", "load_key_file", "new_key",
           "read_only", "timestamp_from_unix", "write_key_file"]
