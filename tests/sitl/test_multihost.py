"""One swarm over two hosts: network namespaces joined by a veth pair, reaching each other only
through Zenoh routers (docs/deploy.md), flies exactly as the same swarm on one host.

Host ``a`` (10.231.0.1) flies aircraft 0 and 1 (world, autopilots, companions), runs the first
router and the recorder; host ``b`` (10.231.0.2) flies aircraft 2 and its router connects to
``a``'s. Each host is a separate ``aeroswarm run --hosts PLAN --host NAME`` inside its namespace,
as on two machines. Both runs end at the goal: ``b``'s world learns the stop step from ``a``'s
over Zenoh. Needs root (``ip netns``); skipped with the reason otherwise.
"""

from __future__ import annotations

import json
import os
import signal

import pytest

from gcs.launcher import Launcher, Ports
from tests.sitl.netns import PLAN, ROOT, host_run, make_hosts

SHORT = str(ROOT / "scenarios" / "short.toml")
WALL_CLOCK_KEYS = {"wall_time_s", "real_time_factor", "dmpc_step_ms"}
"""As in test_swarm_run: summary keys measured on the wall clock, not on the flight."""

pytestmark = pytest.mark.sitl


@pytest.fixture
def two_hosts():
    yield from make_hosts()


def test_a_swarm_split_over_two_hosts_flies_as_on_one(two_hosts, tmp_path):
    plan = tmp_path / "hosts.toml"
    plan.write_text(PLAN)
    runs = {h: host_run(ns, h, plan, tmp_path / h, SHORT, 800)
            for h, ns in zip("ab", two_hosts, strict=True)}
    try:
        for h, p in runs.items():
            assert p.wait(300) == 0, (tmp_path / h / "launcher.log").read_text()[-3000:]
    finally:
        for p in runs.values():
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGTERM)
                p.wait(30)
    # Each host flew its own aircraft only, and its world stopped at the goal on the same step.
    wa = json.loads((tmp_path / "a" / "world.json").read_text())
    wb = json.loads((tmp_path / "b" / "world.json").read_text())
    assert wa["aircraft"] == [0, 1] and wb["aircraft"] == [2]
    assert wa["stopped_by"] == wb["stopped_by"] == "goal"
    assert wa["steps"] == wb["steps"]
    assert not (tmp_path / "b" / "run.mcap").exists()  # a records the whole swarm
    for i, h in ((0, "a"), (1, "a"), (2, "b")):
        ap = json.loads((tmp_path / h / f"autopilot{i}.json").read_text())
        assert ap["companion_timeouts"] == 0 and ap["hil_bad_frames"] == 0, (i, ap)
    split = json.loads((tmp_path / "a" / "summary.json").read_text())
    assert split["uavs"] == 3 and split["goal_reached"] is True

    one = Launcher(SHORT, tmp_path / "one", ports=Ports(offset=900, gcs=26900),
                   progress=False).run().summary
    assert one["goal_reached"] is True and one["uavs"] == 3
    a = {k: v for k, v in one.items() if k not in WALL_CLOCK_KEYS}
    b = {k: v for k, v in split.items() if k not in WALL_CLOCK_KEYS}
    assert a == b
