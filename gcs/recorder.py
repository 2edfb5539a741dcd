"""``aeroswarm record``: every MAVLink frame and every DMPC status of a run into one MCAP file.

What is recorded (channels, schemas, time bases: docs/telemetry.md):

- every UDP datagram received on the MAVLink port, split into frames: ``/mavlink/raw`` (one MCAP
  message per frame, ``log_time`` = wall-clock receive time) and a plain ``.tlog`` beside the MCAP;
- decoded channels with Foxglove's well-known schemas (``/uav<i>/location``, ``/uav<i>/pose``,
  ``/scene``, ``/uav<i>/statustext``) and JSON channels (``/uav<i>/truth``, ``/uav<i>/heartbeat``,
  ``/uav<i>/dmpc``, ``/uav<i>/plan``, ``/cmd/<topic>``), ``log_time`` on the simulated clock;
- counters of everything received and written (:meth:`Recorder.stats`), as a final JSON file.

The MCAP is chunked and compressed; a chunk is closed at ``chunk_size`` bytes or after
``chunk_interval_s`` of wall time, whichever comes first, so a SIGKILL loses at most the open
chunk and :func:`read_messages` reads the rest.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import queue
import selectors
import socket
import struct
import sys
import threading
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

from mcap.exceptions import McapError
from mcap.reader import NonSeekingReader, make_reader
from mcap.records import Channel, Message, Schema
from mcap.writer import CompressionType, Writer

from autopilot.geo import GeoOrigin
from autopilot.mavlink.telemetry import DIALECT, Frame, FrameDecoder
from autopilot.msg import wire
from autopilot.msg.dmpc import DmpcStatus, NeighbourPlan, Obstacle
from autopilot.scenario import Scenario
from gcs import foxglove as fx

log = logging.getLogger("aeroswarm.record")

DEFAULT_LISTEN = ("127.0.0.1", 14560)
WORLD_COMPID = 51
"""The world's truth sender (sim/hil.py TruthSender): HIL_STATE_QUATERNION, sysid i+1."""
RAW_TOPIC = "/mavlink/raw"
SCENE_TOPIC = "/scene"
SCENE_HEIGHT_M = 1000.0
"""Height of the obstacle cylinders drawn in the 3D scene."""
RCVBUF_BYTES = 8 << 20
GATHER_S = 0.005
"""After taking in what arrived, the recorder sleeps this long before it looks again, so that
the next wake-up finds a batch: waking once per datagram (some 4,000 a second from a paper swarm
at 18x) cost it most of its CPU on cold caches (docs/telemetry.md). Frames then get their
``/mavlink/raw`` receive time up to this much later; at 4,000 datagrams a second the socket
holds some 20 of them meanwhile, far inside its buffer (``RCVBUF_BYTES``)."""

RAW_SCHEMA_TEXT = (
    "MAVLink v1/v2 frame, raw bytes as received on the wire (header, payload, CRC, optional "
    f"signature). Decode with any MAVLink library, pymavlink dialect '{DIALECT}'. "
    "log_time: wall-clock receive time (ns since the Unix epoch); publish_time: the frame's own "
    "time stamp (time_boot_ms or time_usec, ns of simulated time) or, for frames without one, "
    "the latest such stamp of the same sysid/compid (0 before any)."
).encode()


# -- reading ----------------------------------------------------------------------------------
def read_messages(path: str | Path) -> Iterator[tuple[Schema | None, Channel, Message]]:
    """Every message of an MCAP, finished or cut short by a SIGKILL.

    A finished file (summary and footer present) is read with the indexed
    :func:`mcap.reader.make_reader`; an unfinished one with :class:`mcap.reader.NonSeekingReader`,
    record by record, stopping quietly at the truncated tail (the open chunk is lost).
    """
    with open(path, "rb") as f:
        finished = _has_summary(f)
        f.seek(0)
        if finished:
            yield from make_reader(f).iter_messages(log_time_order=False)
            return
        try:
            yield from NonSeekingReader(f).iter_messages(log_time_order=False)
        except (McapError, EOFError, struct.error, ValueError) as exc:
            log.info("%s: unfinished MCAP, read up to its last complete record (%s)", path,
                     type(exc).__name__)


def _has_summary(f: IO[bytes]) -> bool:
    try:
        return make_reader(f).get_summary() is not None
    except Exception:  # noqa: BLE001 - any failure to read the footer means "unfinished"
        return False


def count_messages(path: str | Path) -> dict[str, int]:
    """Messages per topic (reads the whole file)."""
    out: dict[str, int] = {}
    for _, ch, _ in read_messages(path):
        out[ch.topic] = out.get(ch.topic, 0) + 1
    return out


def read_tlog(path: str | Path) -> list[tuple[int, bytes]]:
    """A .tlog as (timestamp_us, frame) pairs: 8-byte big-endian microseconds, then one frame."""
    data = Path(path).read_bytes()
    out: list[tuple[int, bytes]] = []
    i = 0
    while i + 8 < len(data):
        (t,) = struct.unpack_from(">Q", data, i)
        j = i + 8
        if data[j] == 0xFD and j + 3 <= len(data):
            n = 12 + data[j + 1] + (13 if data[j + 2] & 1 else 0)
        elif data[j] == 0xFE and j + 2 <= len(data):
            n = 8 + data[j + 1]
        else:
            break
        if j + n > len(data):
            break
        out.append((t, data[j:j + n]))
        i = j + n
    return out


# -- recording --------------------------------------------------------------------------------
DECODED = frozenset({"HIL_STATE_QUATERNION", "GLOBAL_POSITION_INT", "ATTITUDE_QUATERNION",
                     "LOCAL_POSITION_NED", "HEARTBEAT", "STATUSTEXT"})
"""The MAVLink messages whose fields become decoded channels (every frame is recorded raw)."""


@dataclass
class RecorderStats:
    """Everything received and written; nothing received is dropped without a count here."""

    datagrams: int = 0
    bytes: int = 0
    frames: int = 0
    bad_frames: int = 0
    """Runs of bytes that were not a verifiable MAVLink frame (kept only in no channel)."""
    bad_datagrams: int = 0
    """Datagrams holding any bytes that were not a verifiable frame."""
    zenoh_samples: int = 0
    zenoh_bad: int = 0
    """Samples that were not valid JSON; written raw to ``/zenoh/invalid``."""
    zenoh_lenient: int = 0
    """Samples that were JSON but not a valid message (e.g. NaN); written as received."""
    tlog_frames: int = 0
    chunks_flushed: int = 0
    kernel_drops: int = -1
    """Datagrams the kernel dropped on our socket (/proc/net/udp ``drops``; -1 unknown)."""
    messages: dict[str, int] = field(default_factory=dict)
    """MCAP messages written, per topic."""

    @property
    def mcap_messages(self) -> int:
        return sum(self.messages.values())


class Recorder:
    """One MCAP (plus .tlog) of a run, from MAVLink over UDP and the swarm's Zenoh keys.

    Parameters
    ----------
    out_path
        The MCAP file; the tlog is ``out_path`` with suffix ``.tlog``, the final counters
        ``<out_path>.stats.json``.
    scenario
        Origin (for truth in NED), obstacles and goal (for ``/scene``); None records without.
    mavlink_listen
        UDP address to bind; autopilots' GCS links and the world's truth sender send there.
    zenoh_connect
        Zenoh router endpoints; empty means no Zenoh subscription.
    swarm
        The swarm's key prefix (``aeroswarm/<swarm>/...``).
    chunk_size, chunk_interval_s
        A chunk is closed at this many bytes or after this much wall time.
    compression
        ``"zstd"``, ``"lz4"`` or ``"none"``.
    sim_epoch_ns
        Added to simulated times to make the decoded channels' ``log_time`` (0: pure sim time).
    gather_s
        Pause after each batch taken in (:data:`GATHER_S`; 0: wake for every datagram).
    """

    def __init__(self, out_path: str | Path, scenario: Scenario | None = None,
                 mavlink_listen: tuple[str, int] = DEFAULT_LISTEN,
                 zenoh_connect: Sequence[str] = (), swarm: str = "aeroswarm", *,
                 chunk_size: int = 1 << 20, chunk_interval_s: float = 1.0,
                 compression: str = "zstd", sim_epoch_ns: int = 0,
                 gather_s: float = GATHER_S) -> None:
        self.out_path = Path(out_path)
        self.gather_s = gather_s
        self.tlog_path = self.out_path.with_suffix(".tlog")
        self.stats_path = Path(str(self.out_path) + ".stats.json")
        self.scenario = scenario
        self.origin: GeoOrigin | None = scenario.origin if scenario else None
        self.swarm = swarm
        self.chunk_interval_s = chunk_interval_s
        self.sim_epoch_ns = sim_epoch_ns
        self.counts = RecorderStats()
        self._stop = threading.Event()
        self._zq: queue.SimpleQueue[tuple[int, str, bytes]] = queue.SimpleQueue()
        self._decoder = FrameDecoder(fields_of=DECODED)
        self._last_t_ns: dict[tuple[int, int], int] = {}
        self._att: dict[int, tuple[float, float, float, float]] = {}
        self._sim_ns = 0
        self._next_scene_ns = 0
        self._channels: dict[str, int] = {}
        self._schemas: dict[str, int] = {}

        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, RCVBUF_BYTES)
        try:
            self.sock.bind(mavlink_listen)
        except OSError as exc:
            self.sock.close()
            from autopilot.errors import ConfigError
            raise ConfigError(f"record: cannot listen on udp {mavlink_listen[0]}:"
                              f"{mavlink_listen[1]}: {exc.strerror}") from None
        self.sock.setblocking(False)
        self.listen = self.sock.getsockname()

        self.out_path.parent.mkdir(parents=True, exist_ok=True)
        self._mcap_file = open(self.out_path, "wb")  # noqa: SIM115 - closed in finish()
        self._tlog = open(self.tlog_path, "wb")  # noqa: SIM115 - closed in finish()
        comp = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4,
                "none": CompressionType.NONE}[compression]
        self.writer = Writer(self._mcap_file, chunk_size=chunk_size, compression=comp)
        self.writer.start(profile="", library="aeroswarm-recorder")
        self._last_flush = time.monotonic()
        self._pending = 0
        self._finished = False
        self._raw_ch = self._channel(RAW_TOPIC, "mavlink.RawFrame", "mavlink2",
                                     schema_encoding="text", schema_data=RAW_SCHEMA_TEXT)
        if scenario is not None:
            self.writer.add_metadata("scenario", {
                "name": scenario.name, "seed": str(scenario.seed), "uavs": str(scenario.n),
                "source": scenario.source})
        self.writer.add_metadata("recorder", {
            "listen": f"{self.listen[0]}:{self.listen[1]}", "swarm": swarm,
            "sim_epoch_ns": str(sim_epoch_ns), "mavlink_dialect": DIALECT})
        self._write_scene(0)

        self._zsub: Any = None
        if zenoh_connect:
            from autopilot.swarm_bus import KeySubscriber
            base = f"aeroswarm/{swarm}"
            self._zsub = KeySubscriber(
                [f"{base}/uav/*/dmpc", f"{base}/uav/*/plan", f"{base}/cmd/**"],
                self._on_zenoh, connect=zenoh_connect)

    # -- channels -------------------------------------------------------------------------
    def _schema(self, name: str, encoding: str, data: bytes) -> int:
        sid = self._schemas.get(name)
        if sid is None:
            sid = self.writer.register_schema(name=name, encoding=encoding, data=data)
            self._schemas[name] = sid
        return sid

    def _channel(self, topic: str, schema_name: str, message_encoding: str = "json", *,
                 schema_encoding: str = "jsonschema", schema_data: bytes | None = None) -> int:
        cid = self._channels.get(topic)
        if cid is None:
            if schema_data is None:
                schema_data = fx.schema_bytes(_SCHEMAS[schema_name])
            sid = self._schema(schema_name, schema_encoding, schema_data)
            cid = self.writer.register_channel(topic=topic, message_encoding=message_encoding,
                                               schema_id=sid)
            self._channels[topic] = cid
        return cid

    def _ts(self, t_ns: int) -> int:
        """Sim time to the decoded channels' time base (log_time and header stamps)."""
        return self.sim_epoch_ns + max(0, t_ns)

    def _write(self, topic: str, schema_name: str, t_ns: int, obj: Any) -> None:
        cid = self._channel(topic, schema_name)
        t = self._ts(t_ns)
        self._add(topic, cid, t, t, fx.dumps(obj))

    def _add(self, topic: str, cid: int, log_time: int, publish_time: int, data: bytes) -> None:
        n = self.counts.messages.get(topic, 0)
        self.writer.add_message(channel_id=cid, log_time=log_time, data=data,
                                publish_time=publish_time, sequence=n & 0xFFFFFFFF)
        self.counts.messages[topic] = n + 1
        self._pending += 1

    # -- the loop -------------------------------------------------------------------------
    def run(self) -> None:
        """Record until :meth:`stop`; then drain the socket and the Zenoh queue and finish."""
        sel = selectors.DefaultSelector()
        sel.register(self.sock, selectors.EVENT_READ)
        try:
            while not self._stop.is_set():
                if sel.select(timeout=0.05):
                    self._drain_socket()
                self._drain_zenoh()
                self._maybe_flush()
                if self.gather_s > 0.0:
                    self._stop.wait(self.gather_s)  # let the next batch gather (GATHER_S)
            self._drain_socket()
            if self._zsub is not None:  # samples still in flight: wait for 0.2 s of quiet
                deadline = time.monotonic() + 2.0
                quiet_since = time.monotonic()
                while time.monotonic() < deadline and time.monotonic() - quiet_since < 0.2:
                    if self._zq.empty():
                        time.sleep(0.02)
                    else:
                        self._drain_zenoh()
                        quiet_since = time.monotonic()
            self._drain_zenoh()
            self._drain_socket()
        finally:
            sel.close()
            self.finish()

    def stop(self) -> None:
        """Ask :meth:`run` to finish (safe from a signal handler or another thread)."""
        self._stop.set()

    def _drain_socket(self) -> None:
        while True:
            try:
                data = self.sock.recv(65535)
            except (BlockingIOError, InterruptedError):
                return
            except OSError as exc:  # e.g. ICMP errors surfacing on a UDP socket
                log.debug("udp recv: %s", exc)
                return
            self.on_datagram(data, time.time_ns())

    def _drain_zenoh(self) -> None:
        while True:
            try:
                wall, key, payload = self._zq.get_nowait()
            except queue.Empty:
                return
            self.on_zenoh(key, payload, wall)

    def _on_zenoh(self, key: str, payload: bytes) -> None:
        self._zq.put((time.time_ns(), key, payload))  # on Zenoh's thread: queue only

    def _maybe_flush(self) -> None:
        if self._pending and time.monotonic() - self._last_flush >= self.chunk_interval_s:
            self.flush()

    def flush(self) -> None:
        """Close the open chunk and push both files to the OS (what a SIGKILL cannot lose)."""
        self.writer.flush()
        self._tlog.flush()
        self.counts.chunks_flushed += 1
        self._pending = 0
        self._last_flush = time.monotonic()

    # -- MAVLink ----------------------------------------------------------------------------
    def on_datagram(self, data: bytes, wall_ns: int) -> None:
        """Record one datagram: raw frames, tlog, decoded channels."""
        c = self.counts
        c.datagrams += 1
        c.bytes += len(data)
        frames = self._decoder.datagram(data)
        if self._decoder.bad_frames != c.bad_frames:
            c.bad_datagrams += 1
            c.bad_frames = self._decoder.bad_frames
        tlog_stamp = struct.pack(">Q", wall_ns // 1000)
        for f in frames:
            c.frames += 1
            key = (f.sysid, f.compid)
            if f.time_us is not None:
                t_ns = f.time_us * 1000
                self._last_t_ns[key] = t_ns
            else:
                t_ns = self._last_t_ns.get(key, 0)
            self._add(RAW_TOPIC, self._raw_ch, wall_ns, t_ns, f.raw)
            self._tlog.write(tlog_stamp + f.raw)
            c.tlog_frames += 1
            try:
                self._decode(f, t_ns)
            except (KeyError, TypeError, ValueError) as exc:  # a frame we cannot interpret
                log.debug("frame %s from %d/%d not decoded: %s", f.name, f.sysid, f.compid, exc)

    def _decode(self, f: Frame, t_ns: int) -> None:
        # Reads the fields of DECODED only (the decoder fills no others).
        i = f.sysid - 1
        p = f"/uav{i}"
        d = f.fields
        if t_ns > self._sim_ns:
            self._sim_ns = t_ns
            if t_ns >= self._next_scene_ns:
                self._write_scene(t_ns)
        if f.name == "HIL_STATE_QUATERNION" and f.compid == WORLD_COMPID:
            self._write(f"{p}/truth", "aeroswarm.Truth", t_ns, self._truth(i, f))
            return
        if f.name == "GLOBAL_POSITION_INT":
            self._write(f"{p}/location", "foxglove.LocationFix", t_ns, fx.location_fix(
                self._ts(t_ns), f"uav{i}", d["lat"] * 1e-7, d["lon"] * 1e-7, d["alt"] * 1e-3))
        elif f.name == "ATTITUDE_QUATERNION":
            self._att[i] = (d["q1"], d["q2"], d["q3"], d["q4"])
        elif f.name == "LOCAL_POSITION_NED":
            self._write(f"{p}/pose", "foxglove.FrameTransform", t_ns, fx.frame_transform(
                self._ts(t_ns), "world", f"uav{i}", (d["x"], d["y"], d["z"]), self._att.get(i)))
        elif f.name == "HEARTBEAT":
            self._write(f"{p}/heartbeat", "aeroswarm.Heartbeat", t_ns, _heartbeat(i, f))
        elif f.name == "STATUSTEXT":
            msg = fx.log(self._ts(t_ns), int(d["severity"]), str(d["text"]).rstrip("\x00"),
                         f"uav{i}/comp{f.compid}")
            msg["severity"] = int(d["severity"])
            self._write(f"{p}/statustext", "foxglove.Log", t_ns, msg)

    def _truth(self, i: int, f: Frame) -> dict[str, Any]:
        d = f.fields
        lat, lon, alt = d["lat"] * 1e-7, d["lon"] * 1e-7, d["alt"] * 1e-3
        ned = list(self.origin.to_ned(lat, lon, alt)) if self.origin else None
        return {
            "uav_id": i, "time_s": f.time_us * 1e-6 if f.time_us is not None else None,
            "lat_deg": lat, "lon_deg": lon, "alt_m": alt, "position_ned_m": ned,
            "velocity_ned_m_s": [d["vx"] * 0.01, d["vy"] * 0.01, d["vz"] * 0.01],
            "attitude_q": list(d["attitude_quaternion"]),
            "rates_body_rad_s": [d["rollspeed"], d["pitchspeed"], d["yawspeed"]],
            "true_airspeed_m_s": d["true_airspeed"] * 0.01,
            "indicated_airspeed_m_s": d["ind_airspeed"] * 0.01,
            "accel_body_m_s2": [d[k] * 9.80665e-3 for k in ("xacc", "yacc", "zacc")],
        }

    # -- scene ----------------------------------------------------------------------------
    def _write_scene(self, t_ns: int) -> None:
        """Obstacles (cylinders) and goal at ``t_ns``; re-sent every sim second if any moves."""
        sc = self.scenario
        if sc is None:
            self._next_scene_ns = 1 << 62
            return
        from autopilot.dmpc.reference import obstacle_centre, obstacle_speed

        t_s = t_ns * 1e-9
        ents = []
        for ob in sc.obstacles:
            c = obstacle_centre(ob, t_s)
            ents.append(fx.entity(
                self._ts(t_ns), "world", f"obstacle{ob.obstacle_id}",
                cylinders=[fx.cylinder((float(c[0]), float(c[1])), ob.radius_m, SCENE_HEIGHT_M,
                                       fx.color(0.9, 0.2, 0.2, 0.35))],
                texts=[fx.text((float(c[0]), float(c[1]), -SCENE_HEIGHT_M),
                               f"obstacle {ob.obstacle_id} R={ob.radius_m:g} m",
                               fx.color(1, 1, 1))],
                metadata={"radius_m": f"{ob.radius_m:g}"}))
        g = sc.goal_ne_m
        ents.append(fx.entity(
            self._ts(t_ns), "world", "goal",
            cylinders=[fx.cylinder(g, sc.stop.goal_radius_m, 5.0, fx.color(0.2, 0.9, 0.2, 0.5))],
            texts=[fx.text((g[0], g[1], -50.0), "goal", fx.color(1, 1, 1))]))
        self._write(SCENE_TOPIC, "foxglove.SceneUpdate", t_ns,
                    fx.scene_update(ents, replace_before_ns=self._ts(t_ns)))
        moving = any(obstacle_speed(o) > 0 for o in sc.obstacles)
        self._next_scene_ns = t_ns + 1_000_000_000 if moving else 1 << 62

    def _dmpc_scene(self, uav: str, t_ns: int, body: dict[str, Any]) -> None:
        """``/uav<i>/dmpc_scene``: the planned trajectory and the reference point, in 3D."""
        d = -300.0
        sc = self.scenario
        try:
            if sc is not None and 0 <= int(uav) < sc.n:
                d = -sc.uavs[int(uav)].altitude_m
            plan = [(float(p[0]), float(p[1]), d) for p in body.get("planned_ne_m") or ()]
            ref = body.get("reference_point_ne_m")
            pos = body.get("position_ne_m")
            lines = [fx.line_strip(plan, fx.color(0.2, 0.6, 1.0))] if plan else []
            if ref and pos:
                lines.append(fx.line_strip([(pos[0], pos[1], d), (ref[0], ref[1], d)],
                                           fx.color(1.0, 0.8, 0.1), 1.0))
        except (TypeError, ValueError, IndexError):
            return  # a lenient (not validated) status we cannot draw: the JSON is recorded
        ent = fx.entity(self._ts(t_ns), "world", f"uav{uav}_plan", lines=lines,
                        metadata={"mpc_status": str(body.get("mpc_status", "")),
                                  "waypoint_status": str(body.get("waypoint_status", ""))})
        self._write(f"/uav{uav}/dmpc_scene", "foxglove.SceneUpdate", t_ns, fx.scene_update([ent]))

    def set_obstacles(self, obstacles: Sequence[Obstacle]) -> None:
        """Obstacles changed (a ground command): redraw the scene now."""
        if self.scenario is not None:
            self.scenario = dataclasses.replace(self.scenario, obstacles=tuple(obstacles))
            self._write_scene(self._sim_ns)

    # -- Zenoh ------------------------------------------------------------------------------
    def on_zenoh(self, key: str, payload: bytes, wall_ns: int) -> None:
        """Record one Zenoh sample (called on the recording thread)."""
        c = self.counts
        c.zenoh_samples += 1
        parts = key.split("/")
        kind = parts[-1]
        if len(parts) >= 5 and parts[2] == "uav" and kind in ("dmpc", "plan"):
            cls: type = DmpcStatus if kind == "dmpc" else NeighbourPlan
            try:
                msg: Any = wire.decode(cls, payload)
                body: Any = wire.as_dict(msg)  # asdict compiled: 0.6 us, not 16-78
                t_ns = round(msg.time_s * 1e9)
            except wire.WireError:
                try:
                    body = json.loads(payload)
                except (ValueError, UnicodeDecodeError):
                    self._invalid(key, payload)
                    return
                c.zenoh_lenient += 1
                t = body.get("time_s") if isinstance(body, dict) else None
                t_ns = round(t * 1e9) if isinstance(t, int | float) and t == t else self._sim_ns
            schema = "aeroswarm.DmpcStatus" if kind == "dmpc" else "aeroswarm.NeighbourPlan"
            self._write(f"/uav{parts[3]}/{kind}", schema, t_ns, body)
            if kind == "dmpc" and isinstance(body, dict):
                self._dmpc_scene(parts[3], t_ns, body)
            return
        if "/cmd/" in key:
            topic = key.split("/cmd/", 1)[1]
            try:
                body = json.loads(payload)
            except (ValueError, UnicodeDecodeError):
                body = {"raw": payload.decode("latin-1")}
            self._write(f"/cmd/{topic}", "aeroswarm.Command", self._sim_ns,
                        {"key": key, "payload": body})
            if topic == "obstacles":
                self._on_obstacle_cmd(body)
            return
        self._invalid(key, payload)

    def _on_obstacle_cmd(self, body: Any) -> None:
        items = body.get("obstacles", body) if isinstance(body, dict) else body
        if not isinstance(items, list):
            return
        try:
            obs = [wire.decode(Obstacle, json.dumps(o).encode()) for o in items]
        except wire.WireError:
            return
        self.set_obstacles(obs)

    def _invalid(self, key: str, payload: bytes) -> None:
        self.counts.zenoh_bad += 1
        self._write("/zenoh/invalid", "aeroswarm.Invalid", self._sim_ns,
                    {"key": key, "payload": payload.decode("latin-1")})

    # -- end --------------------------------------------------------------------------------
    def stats(self) -> dict[str, Any]:
        """The counters as a plain dict (``mcap_messages`` = total written)."""
        d = dataclasses.asdict(self.counts)
        d["mcap_messages"] = self.counts.mcap_messages
        if not self._finished:
            d["kernel_drops"] = _kernel_drops(self.listen[1])
        return d

    def finish(self) -> dict[str, Any]:
        """Write the summary and footer, close both files, write ``<out>.stats.json``."""
        if self._finished:
            return self.stats()
        self._finished = True
        if self._zsub is not None:
            try:
                self._zsub.close()
            except Exception as exc:  # noqa: BLE001 - Zenoh teardown must not lose the file
                log.warning("zenoh close: %s", exc)
        self.counts.kernel_drops = _kernel_drops(self.listen[1])
        self.writer.finish()
        self._mcap_file.close()
        self._tlog.close()
        self.sock.close()
        st = self.stats()
        st["mcap"] = str(self.out_path)
        st["tlog"] = str(self.tlog_path)
        self.stats_path.write_text(json.dumps(st, indent=2) + "\n")
        return st


def _heartbeat(i: int, f: Frame) -> dict[str, Any]:
    d = f.fields
    mode = ""
    if f.compid == 1:
        from autopilot.commander import Mode
        try:
            mode = Mode(int(d["custom_mode"])).name
        except ValueError:
            mode = f"CUSTOM_{d['custom_mode']}"
    return {"uav_id": i, "compid": f.compid, "type": d["type"], "autopilot": d["autopilot"],
            "base_mode": d["base_mode"], "custom_mode": d["custom_mode"], "mode": mode,
            "armed": bool(int(d["base_mode"]) & 128), "system_status": d["system_status"]}


def _kernel_drops(port: int) -> int:
    """Datagrams the kernel dropped for the UDP socket on ``port`` (Linux), -1 if unknown."""
    try:
        lines = Path("/proc/net/udp").read_text().splitlines()[1:]
    except OSError:
        return -1
    for ln in lines:
        cols = ln.split()
        if len(cols) >= 13 and int(cols[1].split(":")[1], 16) == port:
            return int(cols[-1])
    return -1


_N = {"type": "number"}
_S = {"type": "string"}
_I = {"type": "integer"}
_V3 = {"type": "array", "items": _N}
_SCHEMAS: dict[str, dict[str, Any]] = {
    **fx.SCHEMAS,
    "aeroswarm.Truth": fx.object_schema("aeroswarm.Truth", {
        "uav_id": _I, "time_s": _N, "lat_deg": _N, "lon_deg": _N, "alt_m": _N,
        "position_ned_m": {"type": ["array", "null"], "items": _N},
        "velocity_ned_m_s": _V3, "attitude_q": _V3, "rates_body_rad_s": _V3,
        "true_airspeed_m_s": _N, "indicated_airspeed_m_s": _N, "accel_body_m_s2": _V3,
    }, "The world's ground truth of one airframe (HIL_STATE_QUATERNION from the world, "
       "position_ned_m about the scenario origin); NED, SI units."),
    "aeroswarm.Heartbeat": fx.object_schema("aeroswarm.Heartbeat", {
        "uav_id": _I, "compid": _I, "type": _I, "autopilot": _I, "base_mode": _I,
        "custom_mode": _I, "mode": _S, "armed": {"type": "boolean"}, "system_status": _I,
    }, "MAVLink HEARTBEAT with the mode named (ArduPlane numbers) and armed decoded"),
    "aeroswarm.DmpcStatus": fx.dataclass_schema(DmpcStatus),
    "aeroswarm.NeighbourPlan": fx.dataclass_schema(NeighbourPlan),
    "aeroswarm.Command": fx.object_schema("aeroswarm.Command", {"key": _S, "payload": {}},
                                          "A ground command seen on the swarm's Zenoh keys"),
    "aeroswarm.Invalid": fx.object_schema("aeroswarm.Invalid", {"key": _S, "payload": _S},
                                          "A Zenoh sample that did not decode (latin-1 text)"),
}


# -- CLI --------------------------------------------------------------------------------------
def _hostport(text: str) -> tuple[str, int]:
    host, _, port = text.rpartition(":")
    try:
        return (host or "127.0.0.1", int(port))
    except ValueError:
        raise argparse.ArgumentTypeError(f"want HOST:PORT, got {text!r}") from None


def add_parser(sub: argparse._SubParsersAction) -> None:
    """Register ``aeroswarm record``."""
    p = sub.add_parser("record", help="record MAVLink and DMPC telemetry into MCAP (+ .tlog)")
    p.add_argument("--out", required=True, metavar="FILE.mcap")
    p.add_argument("--listen", type=_hostport, default=DEFAULT_LISTEN, metavar="HOST:PORT",
                   help="UDP port the autopilots and the world send telemetry to "
                        "(default 127.0.0.1:14560)")
    p.add_argument("--scenario", default=None, help="scenario TOML (origin, obstacles, goal)")
    p.add_argument("--zenoh-connect", action="append", default=[], metavar="ENDPOINT",
                   help="Zenoh router endpoint (repeatable; none: MAVLink only)")
    p.add_argument("--swarm", default="aeroswarm", help="the swarm's Zenoh key prefix")
    p.add_argument("--compression", choices=("zstd", "lz4", "none"), default="zstd")
    p.add_argument("--chunk-interval", type=float, default=1.0, metavar="S",
                   help="close a chunk at least this often (wall seconds): what SIGKILL can lose")
    p.add_argument("--sim-epoch", choices=("zero", "wall"), default="zero",
                   help="log_time of decoded channels: sim time from 0, or offset by the "
                        "recorder's start wall time (one timeline with /mavlink/raw)")
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    from autopilot.cli import on_stop_signals
    from autopilot.scenario import load

    sc = load(args.scenario) if args.scenario else None
    rec = Recorder(args.out, sc, args.listen, args.zenoh_connect, args.swarm,
                   chunk_interval_s=args.chunk_interval, compression=args.compression,
                   sim_epoch_ns=time.time_ns() if args.sim_epoch == "wall" else 0)
    on_stop_signals(rec.stop)
    log.info("recording udp %s:%d%s to %s", *rec.listen,
             f" and zenoh {','.join(args.zenoh_connect)}" if args.zenoh_connect else "", args.out)
    rec.run()
    st = rec.stats_path.read_text()
    print(json.dumps(json.loads(st), separators=(",", ":")), flush=True)
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m gcs.recorder ...``: the ``record`` subcommand without the project CLI."""
    parser = argparse.ArgumentParser(prog="aeroswarm")
    sub = parser.add_subparsers(dest="command", required=True)
    add_parser(sub)
    args = parser.parse_args(["record", *(sys.argv[1:] if argv is None else argv)])
    logging.basicConfig(level=logging.INFO, stream=sys.stderr,
                        format="%(asctime)s %(name)s %(levelname)s %(message)s")
    return int(args.func(args))


if __name__ == "__main__":
    raise SystemExit(main())
