"""A real companion process against a stand-in autopilot over loopback UDP and a real Zenoh router.

The stand-in answers what a companion asks of its autopilot (the state interval) and feeds it
LOCAL_POSITION_NED states one outer step apart, each after the previous step's setpoint came
back: the lockstep exchange of autopilot/process.py, without the rest of an autopilot.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

from pymavlink.dialects.v20 import common as mavlink2

from autopilot.mavlink.codec import MavlinkCodec

ROOT = Path(__file__).resolve().parents[2]


def _frames(sock: socket.socket, codec: MavlinkCodec, until: float) -> list:
    out = []
    while time.monotonic() < until and not out:
        try:
            data, addr = sock.recvfrom(65536)
        except TimeoutError:
            continue
        out = [(m, addr) for m in codec.frames(data)]
    return out


def test_a_flying_companion_stops_at_once_on_sigterm(router, tmp_path):
    # Flying, the companion's loop waits for datagrams with a long safety-net timeout
    # (companion.FLYING_SELECT_S, 5 s): SIGTERM must end it through its wake socket at once.
    ap = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    ap.bind(("127.0.0.1", 0))
    ap.settimeout(0.2)
    codec = MavlinkCodec(1, 1)
    mav = codec.mav
    log = tmp_path / "companion.log"
    with log.open("wb") as err:
        proc = subprocess.Popen(
            [sys.executable, "-m", "autopilot.cli", "companion", "--instance", "0",
             "--scenario", str(ROOT / "scenarios" / "paper.toml"),
             "--autopilot", f"127.0.0.1:{ap.getsockname()[1]}", "--zenoh-connect", router,
             "--swarm", "loopstop"], cwd=tmp_path, stdout=subprocess.DEVNULL, stderr=err,
            env=dict(os.environ, PYTHONPATH=str(ROOT)))
    try:
        peer = None
        acked = False
        deadline = time.monotonic() + 60.0  # the process imports numpy and opens Zenoh first
        while not acked and time.monotonic() < deadline:
            for m, addr in _frames(ap, codec, deadline):
                peer = addr
                if m.get_type() == "COMMAND_LONG" and \
                        m.command == mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL and not acked:
                    ap.sendto(codec.pack(mav.command_ack_encode(
                        m.command, mavlink2.MAV_RESULT_ACCEPTED)), addr)
                    acked = True
        assert acked and peer is not None, log.read_text()
        # Three outer steps: a state, then wait for its setpoint (the lockstep answer).
        for k in range(1, 4):
            t_ms = 1000 * k
            ap.sendto(codec.pack(mav.local_position_ned_encode(
                t_ms, 30.0 * k, 0.0, -100.0, 30.0, 0.0, 0.0)), peer)
            got = False
            step_deadline = time.monotonic() + 30.0
            while not got and time.monotonic() < step_deadline:
                got = any(m.get_type() == "SET_POSITION_TARGET_LOCAL_NED"
                          and m.time_boot_ms == t_ms
                          for m, _ in _frames(ap, codec, step_deadline))
            assert got, f"no setpoint for the state at {t_ms} ms\n{log.read_text()}"
        time.sleep(0.3)  # the loop is back in its select
        t0 = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        rc = proc.wait(15)
        stopped_in = time.monotonic() - t0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        ap.close()
    text = log.read_text()
    assert rc == 0, text
    assert "companion 0: 3 steps" in text, text
    assert stopped_in < 2.0, f"stopped {stopped_in:.2f} s after SIGTERM\n{text}"
