"""The world's side of the MAVLink HIL link to one autopilot, as PX4 SITL's simulator bridge.

The world listens on TCP 4560+i; autopilot i connects (PX4: "Waiting for simulator to accept
connection on TCP port 4560"). Each lockstep step the world sends HIL_SENSOR (and HIL_GPS when a
fix is due) stamped with the simulated time, and waits for HIL_ACTUATOR_CONTROLS carrying that
same time back. No library type leaves this module: it speaks bytes to the socket and message
dataclasses to the world.
"""

from __future__ import annotations

import errno
import socket
from collections.abc import Sequence
from dataclasses import dataclass

from autopilot.mavlink.codec import LinkStats, MavlinkCodec
from autopilot.msg import ActuatorControls, GpsFix, ImuSample, TruthState
from sim.errors import SimError

HIL_BASE_PORT = 4560
WORLD_SYSID = 0  # the simulator is not a vehicle: PX4's gazebo bridge uses sysid 0 too
WORLD_COMPID = 51


@dataclass(frozen=True, slots=True)
class HilEndpoint:
    """Where aircraft ``instance``'s autopilot connects."""

    instance: int
    host: str
    port: int

    @property
    def name(self) -> str:
        return f"autopilot {self.instance} (sysid {self.instance + 1}, tcp {self.host}:{self.port})"


class HilLink:
    """One aircraft's HIL connection: a listening socket, then one accepted peer."""

    def __init__(self, endpoint: HilEndpoint) -> None:
        self.endpoint = endpoint
        self.codec = MavlinkCodec(WORLD_SYSID, WORLD_COMPID)
        self.stale_replies = 0
        """Actuator replies for an older step than the one awaited (counted, ignored)."""
        self.peer: socket.socket | None = None
        self.listener = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self.listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            self.listener.bind((endpoint.host, endpoint.port))
        except OSError as exc:
            self.listener.close()
            why = ("is in use (is another world running?)" if exc.errno == errno.EADDRINUSE
                   else str(exc))
            raise SimError(
                f"HIL port {endpoint.port} for aircraft {endpoint.instance} {why}") from exc
        self.listener.listen(1)
        self.listener.setblocking(False)
        self.latest: ActuatorControls | None = None

    @property
    def stats(self) -> LinkStats:
        return self.codec.stats

    def try_accept(self) -> bool:
        """Accept the autopilot if it has connected; return whether a peer is attached."""
        if self.peer is not None:
            return True
        try:
            conn, _ = self.listener.accept()
        except BlockingIOError:
            return False
        conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        # Blocking for sendall; reads use MSG_DONTWAIT, so no setblocking calls per step.
        conn.setblocking(True)
        self.peer = conn
        return True

    def send(self, imu: ImuSample, gps: GpsFix | None, truth: TruthState | None) -> None:
        """Send one step's sensor frames in a single write (one syscall, one TCP segment).

        HIL_SENSOR goes last: it is the autopilot's trigger to step, so the fix and the truth of
        the same step are always in before it, however TCP splits the bytes (determinism).
        """
        data = b""
        if gps is not None:
            data += self.codec.encode(gps)
        if truth is not None:
            data += self.codec.encode(truth)
        self._write(data + self.codec.encode(imu))

    def send_raw(self, data: bytes) -> None:
        self._write(data)

    def _write(self, data: bytes) -> None:
        assert self.peer is not None
        try:
            self.peer.sendall(data)
        except OSError as exc:
            raise SimError(f"{self.endpoint.name} closed the link: {exc}") from exc

    def receive(self, awaited_us: int) -> bool:
        """Read what has arrived; return True once the reply for ``awaited_us`` is in."""
        assert self.peer is not None
        try:
            data = self.peer.recv(65536, socket.MSG_DONTWAIT)
        except BlockingIOError:
            return False
        except OSError as exc:
            raise SimError(f"{self.endpoint.name} closed the link: {exc}") from exc
        if not data:
            raise SimError(f"{self.endpoint.name} closed the link")
        return self._absorb(self.codec.decode(data), awaited_us)

    def _absorb(self, msgs: list, awaited_us: int) -> bool:
        answered = False
        for msg in msgs:
            if not isinstance(msg, ActuatorControls):
                continue
            if msg.time_us < awaited_us:
                self.stale_replies += 1
                continue
            self.latest = msg
            answered = True
        return answered

    def unstick(self, awaited_us: int) -> bool:
        """Give up on a partial frame that is holding the parser (a stray start byte)."""
        return self._absorb(self.codec.drop_partial(), awaited_us)

    def close(self) -> None:
        for s in (self.peer, self.listener):
            if s is not None:
                try:
                    s.close()
                except OSError:
                    pass
        self.peer = None


class TruthSender:
    """Ground truth to a recorder: HIL_STATE_QUATERNION over UDP, one sysid per aircraft."""

    def __init__(self, addr: tuple[str, int], ids: Sequence[int]) -> None:
        self.addr = addr
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        # Index k of send() is the world's k-th airframe, aircraft ids[k] (sysid ids[k] + 1).
        self.codecs = [MavlinkCodec(i + 1, WORLD_COMPID) for i in ids]
        self.sent = 0
        self.errors = 0

    def send(self, i: int, truth: TruthState) -> None:
        try:
            self.sock.sendto(self.codecs[i].encode(truth), self.addr)
            self.sent += 1
        except OSError:
            self.errors += 1  # nobody listening yet: truth is for logs, the world goes on

    def close(self) -> None:
        self.sock.close()
