"""The full process stack: `aeroswarm run` on a short scenario (3 aircraft, one obstacle), with
assertions on its summary and its MCAP recording."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from gcs.launcher import Launcher, Ports
from gcs.recorder import read_messages

ROOT = Path(__file__).parents[2]
SHORT = str(ROOT / "scenarios" / "short.toml")

pytestmark = pytest.mark.sitl


@pytest.fixture(scope="module")
def short_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("short")
    res = Launcher(SHORT, out, ports=Ports(offset=700, gcs=26550), progress=False).run()
    return res


def test_short_scenario_reaches_the_goal_without_violations(short_run):
    s = short_run.summary
    assert s["scenario"] == "short" and s["uavs"] == 3
    assert s["goal_reached"] is True
    assert s["obstacle_violations"] == 0, s["min_obstacle_clearance_m"]
    assert s["separation_violations"] == 0, s["min_separation_m"]
    assert s["tracking_error_m"]["p95"] < 30.0
    assert all(rc == 0 for rc in short_run.returncodes.values()), short_run.returncodes


def test_every_process_exited_cleanly_and_nothing_was_dropped(short_run):
    out = short_run.out_dir
    stats = json.loads((out / "run.mcap.stats.json").read_text())
    assert stats["bad_frames"] == 0 and stats["kernel_drops"] == 0
    # Every frame received is in the MCAP and in the tlog.
    assert stats["frames"] == stats["messages"]["/mavlink/raw"] == stats["tlog_frames"]
    world = short_run.world_report
    assert world["stopped_by"] in ("goal", "duration")
    for i in range(3):
        ap = json.loads((out / f"autopilot{i}.json").read_text())
        assert ap["companion_timeouts"] == 0 and ap["hil_bad_frames"] == 0
        assert ap["mode"] == "GUIDED"


def test_mcap_channels_all_have_schemas_and_counts_match(short_run):
    topics: dict[str, int] = {}
    schemas: dict[str, str] = {}
    for schema, channel, _msg in read_messages(short_run.mcap):
        topics[channel.topic] = topics.get(channel.topic, 0) + 1
        assert schema is not None and schema.name, channel.topic
        schemas[channel.topic] = schema.name
    assert schemas["/uav0/location"] == "foxglove.LocationFix"
    assert schemas["/scene"] == "foxglove.SceneUpdate"
    assert {f"/uav{i}/dmpc" for i in range(3)} <= set(topics)
    assert sum(topics.values()) == short_run.summary["mcap_messages"]
    assert topics["/mavlink/raw"] == short_run.summary["mavlink_frames"]


WALL_CLOCK_KEYS = {"wall_time_s", "real_time_factor", "dmpc_step_ms"}
"""Summary keys measured on the wall clock (how long things took), not on the flight."""


def test_same_scenario_and_seed_give_the_same_summary(short_run, tmp_path):
    again = Launcher(SHORT, tmp_path, ports=Ports(offset=760, gcs=26551), progress=False).run()
    a = {k: v for k, v in short_run.summary.items() if k not in WALL_CLOCK_KEYS}
    b = {k: v for k, v in again.summary.items() if k not in WALL_CLOCK_KEYS}
    assert a == b


def test_two_worlds_fly_the_same_run_as_one(short_run, tmp_path):
    # The leader alone in world0, the followers in world1: world1 must keep in step through the
    # companions and stop on the step the goal's world publishes.
    two = Launcher(SHORT, tmp_path, ports=Ports(offset=1000, gcs=26552), progress=False,
                   worlds=2).run()
    a = {k: v for k, v in short_run.summary.items() if k not in WALL_CLOCK_KEYS}
    b = {k: v for k, v in two.summary.items() if k not in WALL_CLOCK_KEYS}
    assert a == b
    assert all(rc == 0 for rc in two.returncodes.values()), two.returncodes
    one, worlds = short_run.world_report, two.world_report["worlds"]
    assert [w["aircraft"] for w in worlds] == [[0], [1, 2]]
    assert all(w["stopped_by"] == "goal" for w in worlds)
    assert [w["steps"] for w in worlds] == [one["steps"]] * 2
    assert worlds[1]["goal_time_s"] == one["goal_time_s"]
    # The clocks stayed together all along: neither world reached simulated second k before
    # the other had reached k - 2 (two outer steps, DMPC_TAU = 1 s).
    w0, w1 = worlds[0]["wall_at_s"], worlds[1]["wall_at_s"]
    assert len(w0) == len(w1) > 100
    for k in range(2, len(w0)):
        assert w0[k] >= w1[k - 2] and w1[k] >= w0[k - 2], k
