"""Coverage-guided fuzz targets (atheris, libFuzzer) for every MAVLink and Zenoh decoder path.

Run by ``make fuzz`` (``FUZZ_TIME`` seconds per target, default 60), or by hand::

    .venv/bin/python tests/fuzz/atheris_mavlink.py TARGET -max_total_time=60 [CORPUS_DIR]

TARGET is one of :data:`TARGETS`. A random byte string almost never passes a CRC, so the
targets that need well-formed frames are structure-aware: the fuzzer's bytes choose the message
type, the sender and the payload, and the frame is built with a correct CRC here; the raw bytes
are fed as well, for the framer itself. An exception escaping a decoder, a counted handler error
in the MAVLink server, or a non-finite actuator answer is a crash: libFuzzer stops and writes
the input to ``crash-*`` (under ``-artifact_prefix``), to be kept as a regression example.
"""

from __future__ import annotations

import math
import socket
import sys
from collections.abc import Callable

import atheris

with atheris.instrument_imports(include=["autopilot", "sim", "gcs"]):
    from pymavlink.dialects.v20 import development as dialect
    from pymavlink.generator.mavcrc import x25crc

    from autopilot import commander as cm
    from autopilot.commander import Commander
    from autopilot.companion import _Goal, _Obstacles
    from autopilot.geo import GeoOrigin
    from autopilot.mavlink import server as srv
    from autopilot.mavlink.codec import MavlinkCodec
    from autopilot.mavlink.server import MavlinkServer
    from autopilot.mavlink.telemetry import FrameDecoder
    from autopilot.mavlink.udp import LinkConfig, UdpLinks
    from autopilot.msg import ActuatorControls, wire
    from autopilot.msg.dmpc import DmpcStatus, Formation, NeighbourPlan
    from autopilot.params import ParamStore, ParamTable
    from autopilot.process import PARAMS, Autopilot, AutopilotProcess

ORIGIN = GeoOrigin(47.397742, 8.545594, 488.0)
SERVER_TABLE = ParamTable("autopilot", cm.PARAMS + srv.PARAMS)
HIL_IN = ["HIL_SENSOR", "HIL_GPS", "HIL_STATE_QUATERNION"]
SERVER_IN = sorted(MavlinkServer._handlers)
GROUND_IN = ["HEARTBEAT", "GLOBAL_POSITION_INT", "LOCAL_POSITION_NED", "VFR_HUD", "SYS_STATUS",
             "STATUSTEXT", "PARAM_VALUE", "COMMAND_ACK", "MISSION_CURRENT", "MISSION_ITEM_INT"]


def _cls(name: str):
    return getattr(dialect, f"MAVLink_{name.lower()}_message")


def frame(fdp: atheris.FuzzedDataProvider, names: list[str]) -> bytes:
    """A MAVLink 2 frame with a correct CRC: the type, header and payload from the fuzzer."""
    cls = _cls(names[fdp.ConsumeIntInRange(0, len(names) - 1)])
    size = cls.unpacker.size
    payload = fdp.ConsumeBytes(fdp.ConsumeIntInRange(1, size))
    payload = payload.rstrip(b"\0") or b"\0"  # MAVLink 2 truncates trailing zeros
    sysid, compid, seq = fdp.ConsumeIntInRange(0, 255), fdp.ConsumeIntInRange(0, 255), 0
    msgid = cls.id
    header = bytes([0xFD, len(payload), 0, 0, seq, sysid, compid,
                    msgid & 0xFF, (msgid >> 8) & 0xFF, msgid >> 16])
    crc = x25crc(header[1:] + payload)
    crc.accumulate(bytes([cls.crc_extra]))
    return header + payload + crc.crc.to_bytes(2, "little")


def stream(data: bytes, names: list[str]) -> bytes:
    """Frames of ``names`` interleaved with raw fuzzer bytes."""
    fdp = atheris.FuzzedDataProvider(data)
    out = b""
    while fdp.remaining_bytes():
        if fdp.ConsumeBool():
            out += frame(fdp, names)
        else:
            out += fdp.ConsumeBytes(fdp.ConsumeIntInRange(0, 40))
    return out


# -- targets --------------------------------------------------------------------------------
def t_codec(data: bytes) -> None:
    """The framer and the HIL decode, bytes split at a fuzzer-chosen point."""
    codec = MavlinkCodec(1, 1)
    s = stream(data, HIL_IN + ["HIL_ACTUATOR_CONTROLS", "HEARTBEAT"])
    cut = data[0] % (len(s) + 1) if data else 0
    out = codec.decode(s[:cut]) + codec.decode(s[cut:])
    for _ in range(len(s) + 1):
        out += codec.drop_partial()
    for m in out:
        if isinstance(m, ActuatorControls):
            assert all(math.isfinite(v) for v in (m.aileron, m.elevator, m.rudder, m.throttle))


def t_server(data: bytes) -> None:
    """The autopilot's MAVLink server: hostile frames, then commander steps and telemetry."""
    params = ParamStore(SERVER_TABLE)
    server = MavlinkServer(0, params, Commander(params, ORIGIN), ORIGIN)
    now = 1_000_000
    half = len(data) // 2
    for link, part in (("gcs", data[:half]), ("companion", data[half:])):
        server.handle(link, stream(part, SERVER_IN), now)
        for _ in range(3):
            now += 10_000
            out = server.commander.step(now, None)
            server.poll(now, None, out)
    assert server.stats.handler_errors == 0, server.stats.last_error


def t_ground(data: bytes) -> None:
    """FrameDecoder (recorder, report) on one datagram."""
    FrameDecoder().datagram(stream(data, GROUND_IN + SERVER_IN))


_proc: list[tuple[AutopilotProcess, socket.socket]] = []


def t_autopilot_hil(data: bytes) -> None:
    """The autopilot's HIL side through a real socket pair: any sensor data, sane answers."""
    params = ParamStore(PARAMS, {"AP_SITL_GUIDED_S": 0.0})
    ap = Autopilot(0, params, ORIGIN)
    links = UdpLinks([LinkConfig("gcs", ("127.0.0.1", 0)),
                      LinkConfig("companion", ("127.0.0.1", 0))])
    proc = AutopilotProcess(ap, ("127.0.0.1", 1), links)
    mine, world = socket.socketpair()
    proc._sock = mine
    dec = MavlinkCodec(0, 51)
    try:
        fdp = atheris.FuzzedDataProvider(data)
        while fdp.remaining_bytes():
            world.sendall(frame(fdp, HIL_IN))
            proc._on_hil()
            world.setblocking(False)
            try:
                while True:
                    for m in dec.decode(world.recv(65536)):
                        assert isinstance(m, ActuatorControls)
            except BlockingIOError:
                pass
            world.setblocking(True)
    finally:
        proc.close()
        world.close()
    assert dec.stats.bad_values == 0 and dec.stats.bad_frames == 0, dec.stats
    assert ap.server.stats.handler_errors == 0, ap.server.stats.last_error


def t_wire(data: bytes) -> None:
    """Zenoh payloads: a message of the right type or WireError, and nothing non-finite."""
    for cls in (NeighbourPlan, DmpcStatus, _Goal, Formation, _Obstacles):
        try:
            msg = wire.decode(cls, data)
        except wire.WireError:
            continue
        wire.encode(msg)


TARGETS: dict[str, Callable[[bytes], None]] = {
    "codec": t_codec, "server": t_server, "ground": t_ground, "autopilot_hil": t_autopilot_hil,
    "wire": t_wire,
}


def main() -> None:
    if len(sys.argv) < 2 or sys.argv[1] not in TARGETS:
        sys.exit(f"usage: {sys.argv[0]} {{{','.join(TARGETS)}}} [libFuzzer options]")
    target = TARGETS[sys.argv.pop(1)]
    atheris.Setup(sys.argv, target)
    atheris.Fuzz()


if __name__ == "__main__":
    main()
