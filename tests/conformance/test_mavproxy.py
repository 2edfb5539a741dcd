"""MAVProxy (from PyPI, headless: no console or map modules) against the real swarm, driven
through its command line on a pipe and judged by what it prints, as a user would see it."""

from __future__ import annotations

import re
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from autopilot.process import PARAMS as AP_PARAMS
from tests.conformance.conftest import Swarm

NUM = r"(-?\d+(?:\.\d*)?(?:[eE][-+]?\d+)?)"
"""A number as MAVProxy prints it (its prompt may follow on the same line)."""
MAVPROXY = Path(sys.executable).with_name("mavproxy.py")  # installed with the MAVProxy wheel


class MavProxy:
    """A mavproxy.py process: commands in on stdin, every output line collected."""

    def __init__(self, port: int, sysid: int, state_dir: Path, swarm: Swarm) -> None:
        assert MAVPROXY.exists(), f"{MAVPROXY} missing: pip install -e '.[dev]'"
        self.swarm = swarm
        self.lines: list[str] = []
        self._cv = threading.Condition()
        self.proc = subprocess.Popen(
            [sys.executable, str(MAVPROXY), f"--master=udpin:127.0.0.1:{port}",
             f"--target-system={sysid}", f"--state-basedir={state_dir}"],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
            cwd=state_dir, text=True, bufsize=1)
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            with self._cv:
                self.lines.append(line.rstrip("\n"))
                self._cv.notify_all()

    def send(self, command: str) -> int:
        """Send one command line; returns the output position to expect() from."""
        assert self.proc.stdin is not None
        with self._cv:
            mark = len(self.lines)
        self.proc.stdin.write(command + "\n")
        self.proc.stdin.flush()
        return mark

    def expect(self, pattern: str, since: int = 0, timeout_s: float = 15.0) -> re.Match[str]:
        """The first output line from ``since`` on that matches ``pattern`` (waits for it)."""
        rx = re.compile(pattern)
        deadline = time.monotonic() + timeout_s
        with self._cv:
            while True:
                for line in self.lines[since:]:
                    if m := rx.search(line):
                        return m
                left = deadline - time.monotonic()
                if left <= 0 or self.proc.poll() is not None:
                    tail = "\n".join(self.lines[-40:])
                    pytest.fail(f"MAVProxy never printed /{pattern}/; its output:\n{tail}\n"
                                f"the swarm's logs:\n{self.swarm.logs()}")
                self._cv.wait(min(left, 0.2))

    def output(self) -> str:
        with self._cv:
            return "\n".join(self.lines)

    def close(self) -> None:
        assert self.proc.stdin is not None
        self.proc.stdin.close()  # end of input: MAVProxy's console loop ends
        self.proc.terminate()
        try:
            self.proc.wait(3)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()


@pytest.fixture(scope="module")
def mavproxy(swarm: Swarm, tmp_path_factory: pytest.TempPathFactory) -> Iterator[MavProxy]:
    swarm.alive()
    mp = MavProxy(swarm.mavproxy_port, 2, tmp_path_factory.mktemp("mavproxy"), swarm)
    yield mp
    mp.close()


def test_connects_and_detects_every_aircraft(mavproxy: MavProxy) -> None:
    mavproxy.expect(r"Detected vehicle 1:1 on link 0", timeout_s=30.0)  # MAVProxy's start-up
    mavproxy.expect(r"Detected vehicle 2:1 on link 0")
    # Mode names come from pymavlink's ArduPlane table: custom_mode 0 is MANUAL.
    mavproxy.expect(r"Mode MANUAL")


def test_param_fetch_lists_every_parameter(mavproxy: MavProxy) -> None:
    mavproxy.expect(r"Detected vehicle 2:1")
    mark = mavproxy.send("param fetch")
    # MAVProxy asks MAVLink FTP first; the autopilot refuses it and the list comes by
    # PARAM_REQUEST_LIST.
    ftp = mavproxy.expect(r"Requested parameter list( \(ftp\))?", mark).group(1)
    m = mavproxy.expect(r"Received (\d+) parameters", mark, timeout_s=30.0)
    assert int(m.group(1)) == len(AP_PARAMS)
    if ftp:  # MAVProxy tries FTP once its ftp module is up, so not on every run
        # Refused, not ignored: an unanswered FTP request makes MAVProxy print this first.
        assert "FTP: request timed out" not in mavproxy.output()
    mark = mavproxy.send("param show LOIT_RADIUS")
    m = mavproxy.expect(rf"LOIT_RADIUS\s+{NUM}", mark)
    assert float(m.group(1)) == AP_PARAMS["LOIT_RADIUS"].default
    # An INT32 parameter, carried by value in the float (MAVProxy's reading for non-PX4).
    mark = mavproxy.send("param show GF_ENABLE")
    assert float(mavproxy.expect(rf"GF_ENABLE\s+{NUM}", mark).group(1)) == 1.0


def test_param_set_is_echoed_and_read_back(mavproxy: MavProxy) -> None:
    mavproxy.expect(r"Received \d+ parameters", timeout_s=30.0)
    for name, value in (("LOIT_RADIUS", 230.0), ("GF_ALT_MAX", 900.0)):
        mavproxy.send(f"param set {name} {value:g}")
        # MAVProxy updates its table from the autopilot's echoed PARAM_VALUE only.
        deadline = time.monotonic() + 10.0
        while True:
            mark = mavproxy.send(f"param show {name}")
            got = float(mavproxy.expect(rf"{name}\s+{NUM}", mark).group(1))
            if got == value or time.monotonic() > deadline:
                break
            time.sleep(0.3)
        assert got == value, name
    # Out of range: refused, and the autopilot's STATUSTEXT says why.
    mark = mavproxy.send("param set LOIT_RADIUS 5")
    mavproxy.expect(r"AP: .*LOIT_RADIUS", mark)
    mark = mavproxy.send("param show LOIT_RADIUS")
    assert float(mavproxy.expect(rf"LOIT_RADIUS\s+{NUM}", mark).group(1)) == 230.0


def test_mode_change_by_name_is_reported_back(mavproxy: MavProxy) -> None:
    mavproxy.expect(r"Detected vehicle 2:1")
    mark = mavproxy.send("mode LOITER")
    mavproxy.expect(r"DO_SET_MODE: ACCEPTED", mark)
    mavproxy.expect(r"Mode MANUAL -> LOITER: requested by gcs", mark)  # our STATUSTEXT
    # From the HEARTBEAT's custom_mode (not our STATUSTEXT, "AP: Mode A -> B").
    mavproxy.expect(r"^(\S+> )*Mode LOITER(?! ->)", mark)
    mark = mavproxy.send("mode MANUAL")
    mavproxy.expect(r"Mode LOITER -> MANUAL", mark)
    mavproxy.expect(r"^(\S+> )*Mode MANUAL(?! ->)", mark)
    # A mode the aircraft refuses is reported as such, with our reason.
    mark = mavproxy.send("mode AUTO")  # no mission
    mavproxy.expect(r"DO_SET_MODE: DENIED", mark)
    mavproxy.expect(r"AP: .*mission", mark)


def test_no_false_fence_breach(mavproxy: MavProxy) -> None:
    # SYS_STATUS reports the geofence present, enabled and healthy; without those bits
    # MAVProxy's fence module announced "fence breach" at connect.
    mavproxy.expect(r"fence present")
    assert "fence breach" not in mavproxy.output()
