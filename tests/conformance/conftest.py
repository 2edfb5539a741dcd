"""One real swarm for every conformance test: `aeroswarm sim` and two `aeroswarm autopilot`
processes, as a user would start them, flying in real time (``--speed 1``) so that clients
with wall-clock timeouts (MAVSDK, MAVProxy) see a live vehicle.

Aircraft 0 (sysid 1) is air-started, armed and in GUIDED (``AP_SITL_GUIDED_S``), orbiting where
it entered; aircraft 1 (sysid 2) stands on the ground, disarmed, in MANUAL. Each autopilot's GCS
link sends to three UDP ports, one per client (MAVSDK, MAVProxy, the raw pymavlink peer), so
every client discovers the swarm as it would at 14550, and no client holds another's port.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import pytest

from autopilot.scenario import Scenario, load
from tests.conftest import free_port_block

SCENARIO = Path(__file__).with_name("swarm.toml")
N = 2
START_TIMEOUT_S = 60.0  # to a flying swarm, on a loaded 2-core CI machine


@dataclass
class Swarm:
    """The running swarm and where its GCS links send."""

    scenario: Scenario
    mavsdk_port: int
    mavproxy_port: int
    peer_port: int
    log_dir: Path
    procs: dict[str, subprocess.Popen[bytes]] = field(default_factory=dict)

    def logs(self) -> str:
        """The tail of every process log (for assertion messages)."""
        out = []
        for p in sorted(self.log_dir.glob("*.log")):
            out.append(f"--- {p.name}\n" + "\n".join(p.read_text().splitlines()[-15:]))
        return "\n".join(out)

    def alive(self) -> None:
        """Fail the test at once, with the logs, if a process of the swarm has died."""
        dead = {n: p.returncode for n, p in self.procs.items() if p.poll() is not None}
        assert not dead, f"swarm processes died: {dead}\n{self.logs()}"


def _cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "autopilot.cli", *args]


def _start(swarm: Swarm, name: str, argv: list[str]) -> None:
    with open(swarm.log_dir / f"{name}.log", "wb") as f:
        swarm.procs[name] = subprocess.Popen(
            argv, stdout=f, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
            env={**os.environ, "PYTHONUNBUFFERED": "1"})


@pytest.fixture(scope="package")
def swarm(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Swarm]:
    log_dir = tmp_path_factory.mktemp("conformance")
    hil = free_port_block(N)
    companion = free_port_block(N, socket.SOCK_DGRAM)
    gcs = free_port_block(3, socket.SOCK_DGRAM)
    sw = Swarm(load(str(SCENARIO)), gcs, gcs + 1, gcs + 2, log_dir)
    try:
        for i in range(N):
            extra = ["--param", "AP_SITL_GUIDED_S=1"] if i == 0 else []
            _start(sw, f"autopilot{i}", _cli(
                "autopilot", "--instance", str(i), "--scenario", str(SCENARIO),
                "--sim-base-port", str(hil), "--gcs", f"127.0.0.1:{sw.mavsdk_port}",
                "--gcs-also", f"127.0.0.1:{sw.mavproxy_port}",
                "--gcs-also", f"127.0.0.1:{sw.peer_port}",
                "--gcs-bind", "127.0.0.1:0", "--companion-bind", f"127.0.0.1:{companion + i}",
                "--ready-file", str(log_dir / f"ready{i}"), *extra))
        deadline = time.monotonic() + START_TIMEOUT_S
        while not all((log_dir / f"ready{i}").exists() for i in range(N)):
            sw.alive()
            assert time.monotonic() < deadline, f"autopilots not ready\n{sw.logs()}"
            time.sleep(0.05)
        # Long enough for every test; the fixture ends the world when the tests are done.
        _start(sw, "world", _cli("sim", "--scenario", str(SCENARIO), "--base-port", str(hil),
                                 "--speed", "1", "--duration", "900"))
        # Flying once the world has every autopilot (its log says so, sim/world.py).
        world_log = log_dir / "world.log"
        while "autopilots connected" not in world_log.read_text():
            sw.alive()
            assert time.monotonic() < deadline, f"the world did not start\n{sw.logs()}"
            time.sleep(0.05)
        yield sw
    finally:
        for p in sw.procs.values():
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        for p in sw.procs.values():
            try:
                p.wait(10)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
