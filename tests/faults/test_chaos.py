"""The fault-injection suite on real processes: three ``aeroswarm chaos`` runs of
scenarios/chaos.toml (short.toml with the goal 4.5 km away, so that a follower a failsafe took
out of the formation has time to come back), one with process and link faults, one with
sensor and wind faults, each fault at its own time, and one with the companion restart alone
(scenarios/chaos_rejoin.toml: the same with a leader that waits for a straggler), where the
restarted follower's rejoin is judged without the process run's later faults on its way; every
assertion reads the run's summary.json (its ``faults`` section, from the MCAP) or the MCAP
itself. The process run flies side by side with the other two, which fly one after the other.

The recorder's own SIGKILL / SIGTERM cases are tests/integration/test_recorder.py
(test_sigkill_leaves_a_file_readable_up_to_its_last_chunk,
test_sigterm_finishes_a_file_whose_counts_match_what_was_sent); here every run's recorder is
stopped with SIGTERM and its counts are checked against what it received.
"""

from __future__ import annotations

import json
import os
import threading
from pathlib import Path
from typing import Any

import pytest

from gcs.chaos import ChaosLauncher
from gcs.launcher import Ports, RunResult
from gcs.recorder import read_messages

ROOT = Path(__file__).parents[2]
SHORT = str(ROOT / "scenarios" / "chaos.toml")
REJOIN_SCENARIO = str(ROOT / "scenarios" / "chaos_rejoin.toml")
HERE = Path(__file__).parent

pytestmark = pytest.mark.sitl

FS_OFFB_LOSS_T = 1.0
FS_GPS_T = 10.0


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> dict[str, RunResult]:
    """The process run (ports offset 500) side by side with the sensor run then the companion
    run (offsets 600, 700): the suite's wall time is the slower thread."""
    out: dict[str, Any] = {}
    # Made here, not in the threads: pytest's numbered temporary directories are not thread-safe.
    dirs = {name: tmp_path_factory.mktemp(name) for name in ("process", "sensor", "companion")}

    def fly(*flights: tuple[str, str, str, int, int]) -> None:
        for name, scenario, faults, offset, gcs in flights:
            try:
                out[name] = ChaosLauncher(scenario, dirs[name],
                                          faults_path=str(HERE / faults),
                                          ports=Ports(offset=offset, gcs=gcs),
                                          progress=False).run()
            except Exception as exc:  # noqa: BLE001 - re-raised in the test thread
                out[name] = exc

    # AEROSWARM_FAULTS_PORTS moves every port (default 500: offsets 500-700, GCS 25050-25070).
    base = int(os.environ.get("AEROSWARM_FAULTS_PORTS", "500"))
    gcs = 25050 + (base - 500) // 10
    threads = [threading.Thread(target=fly, args=(
                   ("process", SHORT, "process_faults.toml", base, gcs),)),
               threading.Thread(target=fly, args=(
                   ("sensor", SHORT, "sensor_faults.toml", base + 100, gcs + 10),
                   ("companion", REJOIN_SCENARIO, "companion_faults.toml", base + 200, gcs + 20)))]
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    for v in out.values():
        if isinstance(v, Exception):
            raise v
    return out


def _fault(res: RunResult, kind: str) -> dict[str, Any]:
    return next(f for f in res.summary["faults"]["faults"] if f["kind"] == kind)


def _topic_times(res: RunResult, topic: str) -> list[float]:
    return [m.log_time / 1e9 for _, ch, m in read_messages(res.mcap) if ch.topic == topic]


@pytest.mark.parametrize("name", ["process", "sensor", "companion"])
def test_no_crash_no_lost_message_no_violation(runs, name):
    res = runs[name]
    s, fs = res.summary, res.summary["faults"]
    assert fs["chaos_errors"] == [], fs["chaos_errors"]
    assert all(f["injected"] for f in fs["faults"]), fs["faults"]
    assert fs["crashes"] == 0, fs["crashed"]
    assert fs["mcap_lost_messages"] == 0 and fs["recorder_kernel_drops"] == 0, fs
    stats = json.loads((res.out_dir / "run.mcap.stats.json").read_text())
    assert stats["frames"] == stats["messages"]["/mavlink/raw"] == stats["tlog_frames"]
    assert s["separation_violations"] == 0, s["min_separation_m"]
    # Every aircraft under control keeps out of every obstacle. An aircraft whose autopilot was
    # killed is flown on by the world on its last commands: where it drifts is nobody's
    # guidance, so its samples after the kill are counted apart (and reported).
    after_kill = sum(f.get("obstacle_violations_after_kill", 0) for f in fs["faults"])
    assert fs["obstacle_violations_controlled"] == 0, s["min_obstacle_clearance_m"]
    assert s["obstacle_violations"] == after_kill, (s["obstacle_violations"], after_kill)
    for f in fs["faults"]:
        assert not f["during"]["violation"], f


@pytest.mark.parametrize("name", ["process", "companion"])
def test_killed_companion_loiters_within_the_failsafe_time_and_is_guided_again(runs, name):
    f = _fault(runs[name], "kill_companion")
    # The autopilot's own measure: the time since the last setpoint when it switched.
    assert f["setpoint_lost_s"] is not None and f["setpoint_lost_s"] <= FS_OFFB_LOSS_T + 0.05, f
    # From the kill as the GCS saw it: at most one outer step tau more.
    assert f["failsafe_s"] is not None and f["failsafe_s"] <= f["failsafe_limit_s"] + 0.5, f
    assert not f["to_faulted_aircraft"]["violation"], f["to_faulted_aircraft"]
    assert f["guided_again_s"] is not None and f["guided_again_s"] >= f["restarted_s"], f


@pytest.mark.parametrize("name", ["process", "companion"])
def test_restarted_companion_reinitialises_its_window_towards_the_slot(runs, name):
    # Started mid-flight (no disarmed heartbeat heard), it re-initialises its window from the
    # aircraft's state once GUIDED and a leader plan is in (autopilot/companion.py); the
    # companions of a normal start never do.
    out = runs[name].out_dir / "logs"
    assert "started mid-flight, now GUIDED; reference window re-initialised" in \
        (out / "companion1.log").read_text()
    assert "re-initialised" not in (out / "companion0.log").read_text()


def test_restarted_companion_rejoins_the_formation(runs):
    # Judged on the companion run: in the process run the router restart, dead aircraft 2's
    # held region and the 0-1 link cut hit the rejoining follower on its way back
    # (docs/reliability.md). Within 10 % of l of its slot after GUIDED, before the run ends
    # (the leader at the goal), the leader slowing for it (DMPC_LEAD_WAIT_M).
    res = runs["companion"]
    f = _fault(res, "kill_companion")
    assert f["rejoined_s"] is not None, f
    assert f["guided_again_s"] < f["rejoined_s"] < res.summary["sim_time_s"], f
    assert res.summary["goal_reached"], res.summary["time_to_goal_s"]


def test_killed_autopilot_is_named_by_the_world_and_others_treat_it_as_stale(runs):
    res = runs["process"]
    f = _fault(res, "kill_autopilot")
    lost = f["world_lost_link"]
    assert lost is not None and "autopilot 2" in lost["reason"], f
    assert 0.0 <= f["world_report_latency_s"] <= 0.5, f
    assert not f["to_faulted_aircraft"]["violation"], f["to_faulted_aircraft"]
    # The others plan around its last plan as a stale neighbour from then on.
    after = [json.loads(m.data)["stale_neighbours"] for _, ch, m in read_messages(res.mcap)
             if ch.topic == "/uav0/dmpc" and m.log_time / 1e9 > f["start_s"] + 3.0]
    assert after and min(after) >= 1, after[:5]


def test_dead_aircraft_circle_stops_growing_and_the_others_plan_normally(runs):
    # DMPC_STALE_CAP_S (20 s) after its last plan, the dead aircraft's circle is held (a fixed
    # region, autopilot/dmpc/reference.py): the others' layer 1 no longer falls back at every
    # step as it did while the circle grew by V_max per second (122 / 125 fallbacks before).
    res = runs["process"]
    f = _fault(res, "kill_autopilot")
    # Not while the 0-1 link is cut (and 10 s after): then neither hears a current neighbour
    # and every circle, the dead aircraft's too, grows again by design (more careful).
    cut = _fault(res, "link_cut")
    c0, c1 = cut["start_s"], cut["start_s"] + cut["duration_s"] + 10.0
    for u in (0, 1):
        log = (res.out_dir / "logs" / f"companion{u}.log").read_text()
        assert "held at DMPC_STALE_CAP_S" in log and "'uav2'" in log, u
        # From when the circle is held: an aircraft the grown circle had already reached is
        # then inside a fixed region and falls back (clearance) until it is out, which took
        # 3 and 15 s for the two aircraft of the CI run looked at (it depends on where the
        # swarm is at the kill; from a fixed 30 s after the kill, that run still had 4 of one
        # aircraft's 30 steps in fallback). From its first planned step on, it plans
        # normally. Growing without end, the circle would keep it in fallback: this fails.
        wp = [(m.log_time / 1e9, json.loads(m.data)["waypoint_status"])
              for _, ch, m in read_messages(res.mcap)
              if ch.topic == f"/uav{u}/dmpc" and m.log_time / 1e9 > f["start_s"] + 20.0
              and not c0 <= m.log_time / 1e9 <= c1]
        clear = next((k for k, (_, s) in enumerate(wp) if not s.startswith("FALLBACK")), None)
        assert clear is not None and wp[clear][0] <= f["start_s"] + 60.0, (u, wp[:40])
        after = [s for _, s in wp[clear:]]
        assert len(after) >= 10, (u, len(after))
        assert sum(s.startswith("FALLBACK") for s in after) <= 0.1 * len(after), (u, after)


def test_cut_link_is_planned_around_as_stale_without_a_separation_violation(runs):
    res = runs["process"]
    f = _fault(res, "link_cut")
    assert f["injected"] and not f["during"]["violation"], f
    for u, peer in ((0, 1), (1, 0)):
        log = (res.out_dir / "logs" / f"companion{u}.log").read_text()
        assert f"link to uav {peer} cut by the fault layer" in log, u
        assert f"link to uav {peer} restored by the fault layer" in log, u
    # The leader plans around follower 1 as a stale neighbour (with dead aircraft 2) while the
    # link is cut, and hears it again afterwards.
    st = [(m.log_time / 1e9, json.loads(m.data)["stale_neighbours"])
          for _, ch, m in read_messages(res.mcap) if ch.topic == "/uav0/dmpc"]
    t0, t1 = f["start_s"], f["start_s"] + f["duration_s"]
    during = [n for t, n in st if t0 + 3.0 < t < t1]
    after = [n for t, n in st if t1 + 5.0 < t < t1 + 15.0]
    assert during and min(during) == 2, during
    assert after and max(after) == 1, after


def test_router_restart_reconnects_the_swarm(runs):
    res = runs["process"]
    f = _fault(res, "kill_router")
    assert f["restarted_s"] is not None
    for u in (0, 1):  # the live companions' statuses reach the recorder over Zenoh again
        assert f["bus_gap_s"][str(u)] is not None, f["bus_gap_s"]
        t = _topic_times(res, f"/uav{u}/dmpc")
        assert any(x > f["restarted_s"] for x in t), (u, t[-3:])


@pytest.mark.parametrize("kind, aircraft", [("mavlink_flood", 0), ("nan_setpoints", 1)])
def test_floods_kill_nothing_and_the_output_rate_holds(runs, kind, aircraft):
    res = runs["process"]
    f = _fault(res, kind)
    # How fast the sender managed is the load generator's figure (docs/reliability.md), not the
    # system's: asserted only to have flooded at all.
    assert f["frames_sent"] > 1000, f
    for u, r in f["output_rate_ratio"].items():
        if r is not None:
            assert 0.9 <= r <= 1.1, (u, r)
    ap = res.summary["faults"]["autopilots"][str(aircraft)]
    if kind == "mavlink_flood":
        assert ap["mavlink_bad_frames"] > 0, ap
    else:
        assert ap["setpoints_rejected"] > 0, ap


def test_gps_loss_loiters_after_fs_gps_t_and_is_guided_again(runs):
    f = _fault(runs["sensor"], "gps_loss")
    assert f["failsafe_s"] is not None and FS_GPS_T <= f["failsafe_s"] <= FS_GPS_T + 1.0, f
    assert "GPS lost" in f["failsafe_text"], f
    assert f["guided_again_s"] is not None and f["guided_again_s"] >= f["start_s"] + 30.0, f


def test_follower_rejoins_after_the_gps_outage(runs):
    res = runs["sensor"]
    f = _fault(res, "gps_loss")
    # Within 10 % of l of its slot again after GUIDED, before the run's end.
    assert f["rejoined_s"] is not None, f
    assert f["guided_again_s"] < f["rejoined_s"] < res.summary["sim_time_s"], f


@pytest.mark.parametrize("kind", ["imu_bias", "gust"])
def test_imu_bias_and_gust_are_flown_through(runs, kind):
    res = runs["sensor"]
    f = _fault(res, kind)
    assert f["injected"] and not f["during"]["violation"], f
    # Still under its companion's control: no failsafe mode during the fault.
    assert all(m == "GUIDED" for _, m in f["modes"]), f["modes"]


@pytest.mark.slow
@pytest.mark.skipif(not os.environ.get("AEROSWARM_SLOW"), reason="minutes long: AEROSWARM_SLOW=1")
def test_paper_scenario_full_fault_set(tmp_path):
    res = ChaosLauncher(str(ROOT / "scenarios" / "paper.toml"), tmp_path,
                        faults_path=str(HERE / "paper_faults.toml"),
                        ports=Ports(offset=500, gcs=25050), progress=False).run()
    s, fs = res.summary, res.summary["faults"]
    assert fs["chaos_errors"] == [] and all(f["injected"] for f in fs["faults"]), fs
    assert fs["crashes"] == 0, fs["crashed"]
    assert fs["mcap_lost_messages"] == 0, fs
    assert s["separation_violations"] == 0, s["min_separation_m"]
    assert s["obstacle_violations"] == 0, s["min_obstacle_clearance_m"]
