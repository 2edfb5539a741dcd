"""The autopilot's two UDP links, non-blocking, for a ``selectors`` loop.

- GCS link: binds an ephemeral (or configured) local port and sends to 127.0.0.1:14550 by default,
  as PX4 SITL does (every instance to the same GCS port); whoever talks to it is remembered and
  answered too, so a GCS on another port or host works without configuration.
- Companion link: binds UDP 14540 + i (PX4's offboard API port) and replies to the senders.

This module moves bytes only; parsing and routing between the links are the server's
(:meth:`autopilot.mavlink.server.MavlinkServer.handle` returns frames for either link).
:meth:`UdpLinks.send` packs the frames of one call for a link into as few datagrams as fit in
:data:`MAX_PACKED` bytes (in order); MAVLink-over-UDP receivers parse every frame of a datagram.
"""

from __future__ import annotations

import errno
import selectors
import socket
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field

Addr = tuple[str, int]

GCS_PORT = 14550
COMPANION_BASE_PORT = 14540
MAX_PEERS = 8
"""Remembered peers per link; the least recently heard is forgotten first."""
MAX_DATAGRAM = 65535
MAX_PACKED = 1400  # under a typical 1,500-byte MTU (less IP/UDP headers): never IP-fragmented
"""Payload bytes of one packed datagram of frames; a single larger frame still goes alone."""


@dataclass(frozen=True, slots=True)
class LinkConfig:
    """One UDP link.

    Attributes
    ----------
    name
        The link's name (as the server knows it).
    bind
        Local address; port 0 = ephemeral.
    default_peers
        Where to send before (and besides) anyone has talked to us.
    """

    name: str
    bind: Addr
    default_peers: tuple[Addr, ...] = ()


def default_links(
    instance: int,
    gcs_peer: Addr = ("127.0.0.1", GCS_PORT),
    gcs_bind: Addr = ("0.0.0.0", 0),
    companion_bind: Addr | None = None,
) -> list[LinkConfig]:
    """The GCS and companion links of aircraft ``instance`` (ports derived from it)."""
    comp = companion_bind or ("0.0.0.0", COMPANION_BASE_PORT + instance)
    return [LinkConfig("gcs", gcs_bind, (gcs_peer,)), LinkConfig("companion", comp)]


@dataclass
class UdpStats:
    """Per-link counters."""

    rx_datagrams: int = 0
    tx_datagrams: int = 0
    tx_frames: int = 0
    """Frames in the datagrams sent (per destination, as tx_datagrams)."""
    tx_errors: int = 0
    """Sends refused by the OS (buffer full, nobody listening: ICMP port unreachable)."""


class UdpLink:
    """A bound, non-blocking UDP socket that remembers its peers."""

    def __init__(self, cfg: LinkConfig) -> None:
        self.cfg = cfg
        self.name = cfg.name
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setblocking(False)
        try:
            self.sock.bind(cfg.bind)
        except OSError as exc:
            self.sock.close()
            raise OSError(exc.errno, f"link {cfg.name}: cannot bind UDP {cfg.bind[0]}:"
                                     f"{cfg.bind[1]} ({exc.strerror}); is another instance "
                                     "using this port?") from exc
        self.peers: dict[Addr, None] = {}
        """Peers heard from, least recent first (a dict as an ordered set)."""
        self.stats = UdpStats()

    @property
    def address(self) -> Addr:
        """The bound local address (the real port when it was ephemeral)."""
        host, port = self.sock.getsockname()[:2]
        return (str(host), int(port))

    def recv(self) -> list[bytes]:
        """Every datagram waiting (never blocks)."""
        out: list[bytes] = []
        while True:
            try:
                data, addr = self.sock.recvfrom(MAX_DATAGRAM)
            except (BlockingIOError, InterruptedError):
                break
            except ConnectionRefusedError:
                # Linux reports an earlier send's ICMP port-unreachable here: nobody listens on
                # the default GCS port yet. Not an error of this datagram.
                continue
            except OSError:
                break
            a = (str(addr[0]), int(addr[1]))
            self.peers.pop(a, None)
            self.peers[a] = None
            while len(self.peers) > MAX_PEERS:
                self.peers.pop(next(iter(self.peers)))
            self.stats.rx_datagrams += 1
            out.append(data)
        return out

    def destinations(self) -> list[Addr]:
        """Default peers plus everyone who talked to us."""
        dest = list(self.cfg.default_peers)
        dest += [p for p in self.peers if p not in dest]
        return dest

    def send(self, data: bytes, frames: int = 1) -> None:
        """Send one datagram (of ``frames`` frames) to every destination; OS refusals are
        counted, not raised."""
        for addr in self.destinations():
            try:
                self.sock.sendto(data, addr)
                self.stats.tx_datagrams += 1
                self.stats.tx_frames += frames
            except OSError as exc:
                if exc.errno not in (errno.ECONNREFUSED, errno.EAGAIN, errno.ENOBUFS,
                                     errno.EWOULDBLOCK, errno.EHOSTUNREACH, errno.ENETUNREACH):
                    raise
                self.stats.tx_errors += 1

    def close(self) -> None:
        self.sock.close()


def pack(frames: Sequence[bytes], limit: int = MAX_PACKED) -> list[tuple[bytes, int]]:
    """Concatenate frames, in order, into datagrams of at most ``limit`` bytes.

    Returns (datagram, number of frames in it); a frame longer than ``limit`` is a datagram of
    its own. Frames are never split.
    """
    if len(frames) == 1:
        return [(frames[0], 1)]
    out: list[tuple[bytes, int]] = []
    run: list[bytes] = []
    size = 0
    for f in frames:
        if run and size + len(f) > limit:
            out.append((b"".join(run), len(run)))
            run, size = [], 0
        run.append(f)
        size += len(f)
    if run:
        out.append((b"".join(run), len(run)))
    return out


@dataclass
class UdpLinks:
    """All links of one autopilot, multiplexed with a selector."""

    configs: Sequence[LinkConfig]
    links: dict[str, UdpLink] = field(init=False)

    def __post_init__(self) -> None:
        self.links = {}
        self._sel = selectors.DefaultSelector()
        try:
            for cfg in self.configs:
                link = UdpLink(cfg)
                self.links[cfg.name] = link
                self._sel.register(link.sock, selectors.EVENT_READ, cfg.name)
        except OSError:
            self.close()
            raise

    def wait(self, timeout_s: float) -> list[tuple[str, bytes]]:
        """Wait up to ``timeout_s`` (0 = poll) and return (link name, datagram) received."""
        out: list[tuple[str, bytes]] = []
        for key, _ in self._sel.select(timeout_s):
            name = str(key.data)
            out += [(name, d) for d in self.links[name].recv()]
        return out

    def send(self, frames: Iterable[tuple[str, bytes]]) -> None:
        """Send frames as the server returns them: (link name, bytes).

        A link's frames go out in their order, packed into datagrams of up to
        :data:`MAX_PACKED` bytes (:func:`pack`): one ``sendto`` per datagram and destination.
        Frames for a link that does not exist are dropped.
        """
        by_link: dict[str, list[bytes]] = {}
        for name, data in frames:
            if name in self.links:
                by_link.setdefault(name, []).append(data)
        for name, datas in by_link.items():
            link = self.links[name]
            for datagram, n in pack(datas):
                link.send(datagram, n)

    def close(self) -> None:
        for link in self.links.values():
            try:
                self._sel.unregister(link.sock)
            except (KeyError, ValueError):
                pass
            link.close()
        self._sel.close()
