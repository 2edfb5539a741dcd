"""A network cut between two aircraft, for real: the swarm split over two hosts (network
namespaces joined by a veth pair, tests/sitl/netns.py) and, mid-flight, every TCP segment of the
Zenoh link between the hosts' routers dropped by nftables for several seconds, then let through
again. The aircraft on either side lose each other (their plans and liveliness tokens), plan
around each other as stale neighbours, and take each other's plans again once the link is back;
the MAVLink and truth to the ground (UDP) still flow, so the recorder sees every aircraft
throughout and the separation is checked on the whole flight (docs/reliability.md).
"""

from __future__ import annotations

import json
import os
import re
import signal
import time

import pytest

from gcs.launcher import Ports
from gcs.report import load_recording
from tests.sitl.netns import PLAN, ROOT, cut_tcp_port, host_run, make_hosts, restore

pytestmark = pytest.mark.sitl

OFFSET = 820
CUT_AFTER_S = 2.5
"""Wall seconds after host a's world starts (about 20 s simulated at the stack's speed): every
aircraft has heard the others' plans by then."""
CUT_FOR_S = 4.0
"""Wall seconds of the cut: beyond DMPC_NBR_WAIT_S (1.5 s here), so that each side flies on
without the other for a while (tens of simulated seconds: each host's clock runs at its own
speed then), and short of the goal, so that the lockstep closes again before it."""


@pytest.fixture
def two_hosts():
    yield from make_hosts()


def test_a_cut_link_between_hosts_is_planned_around_and_rejoined(two_hosts, tmp_path):
    scenario = tmp_path / "cut.toml"
    scenario.write_text((ROOT / "scenarios" / "chaos.toml").read_text()
                        + "\n[params.companion]\nDMPC_NBR_WAIT_S = 1.5\n")
    plan = tmp_path / "hosts.toml"
    plan.write_text(PLAN)
    runs = {h: host_run(ns, h, plan, tmp_path / h, str(scenario), OFFSET)
            for h, ns in zip("ab", two_hosts, strict=True)}
    # One world log, or one per world (--worlds auto: world0.log, world1.log, ...).
    logs = tmp_path / "a" / "logs"
    cut_at = restored_at = None
    try:
        deadline = time.monotonic() + 180.0
        while not any("autopilots connected" in f.read_text(errors="replace")
                      for f in logs.glob("world*.log")):
            assert runs["a"].poll() is None and runs["b"].poll() is None, \
                (tmp_path / "a" / "launcher.log").read_text()[-3000:]
            assert time.monotonic() < deadline, "the flight did not start"
            time.sleep(0.05)
        time.sleep(CUT_AFTER_S)
        cut_tcp_port(two_hosts, Ports(offset=OFFSET).router)
        cut_at = time.monotonic()
        time.sleep(CUT_FOR_S)
        restore(two_hosts)
        restored_at = time.monotonic()
        for h, p in runs.items():
            assert p.wait(300) == 0, (tmp_path / h / "launcher.log").read_text()[-3000:]
    finally:
        restore(two_hosts)
        for p in runs.values():
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGTERM)
                p.wait(30)
    assert cut_at is not None and restored_at is not None
    summary = json.loads((tmp_path / "a" / "summary.json").read_text())
    assert summary["goal_reached"] is True, summary
    # Both worlds end (not at the same step: during the cut each host's simulated clock ran at
    # its own speed, host b's one airframe much faster; docs/reliability.md).
    for h in "ab":
        w = json.loads((tmp_path / h / "world.json").read_text())
        assert w["stopped_by"] in ("goal", "duration"), (h, w["stopped_by"])
    assert summary["separation_violations"] == 0, summary["min_separation_m"]
    assert summary["obstacle_violations"] == 0, summary["min_obstacle_clearance_m"]
    # Both sides planned around the other as stale neighbours (waited DMPC_NBR_WAIT_S once,
    # or lost its token), and had its plans current again after the cut.
    rec = load_recording(tmp_path / "a" / "run.mcap", None)
    for uav in (0, 1):
        stale = [s for s in rec.dmpc[uav] if s.get("stale_neighbours", 0) >= 1]
        assert len(stale) >= 5, f"aircraft {uav} counted aircraft 2 as stale {len(stale)} steps"
        # Planned around, not forgotten: its last plan stays in the neighbour list.
        assert all(s.get("neighbours") == 2 for s in stale), stale
        # (Whether it is current again by the end depends on how far host b's clock ran
        # ahead during the cut, which the machine's load sets: docs/reliability.md.)
    logs_a = (tmp_path / "a" / "logs" / "companion0.log").read_text()
    logs_b = (tmp_path / "b" / "logs" / "companion2.log").read_text()
    # Each side waited for the other's aircraft once and then planned around them. Those
    # whose plans stop at different steps are named in different lines (one CI run: [1] at
    # t = 57 s, then [0] at 58 s), so the lines are taken together.
    for text, who in ((logs_a, {2}), (logs_b, {0, 1})):
        named = set()
        for m in re.finditer(r"from \[([\d, ]*)\] within 1\.5 s; planning around them as "
                             r"stale neighbours", text):
            named |= {int(v) for v in m.group(1).split(",") if v.strip()}
        assert who <= named, (who, named, text[-2000:])
    # The link is back: aircraft 2's statuses reach host a's recorder over Zenoh again, stamped
    # later than any of aircraft 2's before the cut.
    st2 = rec.dmpc[2]
    cut_t = stale[0]["time_s"]
    before = [s for s in st2 if s["time_s"] < cut_t]
    after = [s for s in st2 if s["time_s"] > cut_t + 30.0]
    assert before and after, [s["time_s"] for s in st2]
    # The recorder (host a) heard aircraft 2's MAVLink and truth throughout: the cut is of
    # the swarm's link, not of the ground's.
    t2 = rec.truth[2].t
    gaps = t2[1:] - t2[:-1]
    assert gaps.max() < 2.0, gaps.max()
