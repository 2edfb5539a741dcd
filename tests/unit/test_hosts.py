"""Host plans (gcs/hosts.py) and the per-host compose files made from them."""

from __future__ import annotations

import shutil
import subprocess
import tomllib

import pytest

from autopilot.cli import build_parser
from autopilot.errors import ConfigError
from gcs import hosts
from gcs.compose import render
from tests.unit.test_compose import commands

PLAN = """\
[[host]]
name = "a"
address = "10.0.0.1"
aircraft = [0, 1, 2]
recorder = true

[[host]]
name = "b"
address = "10.0.0.2"
aircraft = [4, 3]
"""


def plan(text: str = PLAN, n: int = 5) -> hosts.HostPlan:
    return hosts.parse(tomllib.loads(text), n, "hosts.toml")


def test_a_plan_names_each_aircrafts_host_and_the_first_router():
    p = plan()
    assert p.host("b").aircraft == (3, 4)
    assert p.owner(3).name == "b" and p.owner(0).name == "a"
    assert p.first.name == "a" and p.recorder.name == "a"
    assert p.router_endpoint(p.first, 7447) == "tcp/10.0.0.1:7447"
    with pytest.raises(ConfigError, match="no host 'c'"):
        p.host("c")


@pytest.mark.parametrize("text, match", [
    (PLAN.replace("[4, 3]", "[3]"), r"fly aircraft \[0, 1, 2, 3\]; the scenario has 0..4"),
    (PLAN.replace("[4, 3]", "[2, 3, 4]"), "each on exactly one host"),
    (PLAN.replace('name = "b"', 'name = "a"'), "host names repeat"),
    (PLAN.replace("recorder = true", ""), "exactly one host with recorder = true, got none"),
    (PLAN.replace('address = "10.0.0.2"\n', ""), r"\(b\): address must be"),
    (PLAN.replace("[4, 3]", '["3", 4]'), r"aircraft must be a list of ids, got \['3', 4\]"),
    (PLAN + 'port = 1\n', r"unknown keys \['port'\]"),
    ("", "want one \\[\\[host\\]\\] table per host"),
])
def test_a_bad_plan_is_refused_naming_what_is_wrong(text, match):
    with pytest.raises(ConfigError, match=match):
        plan(text)


def test_each_hosts_compose_file_runs_its_own_aircraft_and_reaches_the_others(tmp_path):
    f = tmp_path / "hosts.toml"
    f.write_text(PLAN)
    p = hosts.load(f, 5)
    a = commands(render("scenarios/paper.toml", plan=p, host="a"))
    b = commands(render("scenarios/paper.toml", plan=p, host="b"))
    assert {k for k in a if k.startswith("autopilot")} == {"autopilot0", "autopilot1",
                                                           "autopilot2"}
    assert {k for k in b if k.startswith(("autopilot", "companion"))} == {
        "autopilot3", "autopilot4", "companion3", "companion4"}
    assert "recorder" in a and "recorder" not in b
    assert "--connect" not in a["router"]
    assert b["router"][b["router"].index("--connect") + 1] == "tcp/10.0.0.1:7447"
    assert b["world"][b["world"].index("--aircraft") + 1] == "3,4"
    assert b["world"][b["world"].index("--truth-udp") + 1] == "10.0.0.1:15550"
    assert b["autopilot3"][b["autopilot3"].index("--gcs-also") + 1] == "10.0.0.1:15550"
    parser = build_parser()
    for argv in [*a.values(), *b.values()]:
        assert callable(parser.parse_args(argv[1:]).func)


@pytest.mark.skipif(shutil.which("docker-compose") is None, reason="docker-compose not installed")
def test_docker_compose_validates_a_hosts_file(tmp_path):
    f = tmp_path / "hosts.toml"
    f.write_text(PLAN)
    out = tmp_path / "b.yaml"
    out.write_text(render("scenarios/paper.toml", plan=hosts.load(f, 5), host="b"))
    r = subprocess.run(["docker-compose", "-f", str(out), "config", "-q"], capture_output=True,
                       text=True)
    assert r.returncode == 0, r.stderr


def test_auto_worlds_is_one_per_core_and_at_most_one_per_aircraft():
    from gcs.launcher import auto_worlds

    assert auto_worlds(5, cores=2) == 2  # the paper's swarm on this project's 2-core CI machine
    assert auto_worlds(1, cores=2) == 1
    assert auto_worlds(5, cores=16) == 5
    assert auto_worlds(100, cores=2) == 2
    assert auto_worlds(3, cores=0) == 1  # os.cpu_count() may not know


def test_run_takes_a_number_of_worlds_or_auto(capsys):
    p = build_parser()
    assert p.parse_args(["run"]).worlds == "auto"
    assert p.parse_args(["run", "--worlds", "3"]).worlds == 3
    with pytest.raises(SystemExit):
        p.parse_args(["run", "--worlds", "many"])
    assert "want a number of worlds or auto, got 'many'" in capsys.readouterr().err


def test_a_launcher_given_no_world_count_flies_auto_worlds_for_its_own_aircraft(tmp_path):
    from pathlib import Path

    from gcs.launcher import Launcher, auto_worlds

    paper = str(Path(__file__).parents[2] / "scenarios" / "paper.toml")
    assert Launcher(paper, tmp_path, worlds=None).worlds == auto_worlds(5)
    p = tmp_path / "hosts.toml"
    p.write_text(PLAN)
    one = Launcher(paper, tmp_path, worlds=None, host_plan=hosts.load(str(p), 5), host="b")
    assert one.worlds == auto_worlds(2)  # host b's share: aircraft 3 and 4
