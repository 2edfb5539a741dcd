"""``aeroswarm``: one console script, a subcommand per process.

Each subcommand imports its process module lazily, so ``aeroswarm params`` does not load JSBSim
and a broken optional part cannot stop the others from starting.
"""

from __future__ import annotations

import argparse
import logging
import os
import signal
import sys
from collections.abc import Callable, Sequence
from types import FrameType
from typing import Any

from autopilot.errors import AeroswarmError, ConfigError


def _kv(text: str) -> tuple[str, float]:
    name, sep, value = text.partition("=")
    if not sep:
        raise argparse.ArgumentTypeError(f"want NAME=VALUE, got {text!r}")
    try:
        return name.strip().upper(), float(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{name}: value {value!r} is not a number") from None


def _floats(n: int) -> Callable[[str], tuple[float, ...]]:
    def parse(text: str) -> tuple[float, ...]:
        try:
            vals = tuple(float(v) for v in text.split(","))
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"want {n} comma-separated numbers, got {text!r}") from None
        if len(vals) != n:
            raise argparse.ArgumentTypeError(f"want {n} comma-separated numbers, got {text!r}")
        return vals

    return parse


def on_stop_signals(stop: Callable[[], None]) -> None:
    """Route SIGINT and SIGTERM to ``stop`` so a process finishes its step and exits cleanly."""

    def handler(signum: int, frame: FrameType | None) -> None:
        logging.getLogger("aeroswarm").info("signal %d: stopping", signum)
        stop()

    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)


# -- sim ---------------------------------------------------------------------------------------
def _add_sim(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("sim", help="the world: N JSBSim airframes in MAVLink HIL lockstep")
    p.add_argument("--instances", "-n", type=int, default=1, help="number of airframes")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--speed", type=float, default=0.0,
                   help="pace against the wall clock (1 = real time; 0 = as fast as possible)")
    p.add_argument("--duration", type=float, default=None,
                   help="simulated seconds to run (default: the scenario's stop.max_time_s, "
                        "else 600)")
    p.add_argument("--host", default="127.0.0.1", help="address the HIL ports listen on")
    p.add_argument("--base-port", type=int, default=4560, help="aircraft i listens on this + i")
    p.add_argument("--origin", type=_floats(3), default=(40.85, 14.27, 0.0),
                   metavar="LAT,LON,ALT", help="swarm origin (deg, deg, m AMSL)")
    p.add_argument("--altitude", type=float, default=300.0, help="air-start height (m)")
    p.add_argument("--airspeed", type=float, default=30.0, help="air-start airspeed (m/s)")
    p.add_argument("--spacing", type=float, default=200.0, help="east spacing of air starts (m)")
    p.add_argument("--heading", type=float, default=0.0, help="air-start heading (deg)")
    p.add_argument("--on-ground", action="store_true", help="start at rest on the ground")
    p.add_argument("--wind", type=_floats(3), default=(0.0, 0.0, 0.0), metavar="N,E,D",
                   help="steady wind, velocity of the air mass (m/s)")
    p.add_argument("--turbulence", choices=("none", "milspec", "tustin"), default="none")
    p.add_argument("--turbulence-wind", type=float, default=0.0,
                   help="MIL-F-8785C wind speed at 20 ft (m/s)")
    p.add_argument("--turbulence-severity", type=int, default=0)
    p.add_argument("--param", "-p", type=_kv, action="append", default=[],
                   metavar="NAME=VALUE", help="override a sim parameter (see docs/params.md)")
    p.add_argument("--truth-udp", metavar="HOST:PORT",
                   help="also send ground truth (HIL_STATE_QUATERNION) here, for the recorder")
    p.add_argument("--scenario", help="take origin, starts, wind, seed and [params.sim] from "
                   "this file (the flags above then only add to it)")
    p.add_argument("--report-json", help="write the run report as JSON here")
    p.add_argument("--aircraft", type=_id_ranges, metavar="IDS",
                   help="with --scenario: own only these aircraft, e.g. 0-49 or 0,3,5-9 (the "
                        "swarm split over several worlds; docs/architecture.md)")
    p.add_argument("--stop-file", metavar="PATH",
                   help="several worlds: where the goal's world writes the stop step for the "
                        "others (the launcher removes it before a run)")
    p.set_defaults(func=_run_sim)


def _id_ranges(text: str) -> list[int]:
    """``0-3,7`` -> [0, 1, 2, 3, 7]."""
    out: list[int] = []
    try:
        for part in text.split(","):
            lo, sep, hi = part.partition("-")
            out += list(range(int(lo), int(hi) + 1)) if sep else [int(lo)]
    except ValueError:
        raise argparse.ArgumentTypeError(f"want ids like 0-49 or 0,3,5-9, got {text!r}") from None
    if not out or len(set(out)) != len(out) or min(out) < 0:
        raise argparse.ArgumentTypeError(f"want distinct ids >= 0, got {text!r}")
    return sorted(out)


def _run_sim(args: argparse.Namespace) -> int:
    from autopilot.geo import GeoOrigin
    from autopilot.params import ParamStore
    from sim.airframe import InitialCondition, WindConfig
    from sim.world import PARAMS, WorldConfig

    if args.scenario:
        return _run_sim_scenario(args)
    if args.instances < 1:
        raise ConfigError(f"--instances: want at least 1, got {args.instances}")
    if args.duration is None:
        args.duration = 600.0
    ics = [
        InitialCondition(
            position_ned_m=(0.0, i * args.spacing, 0.0 if args.on_ground else -args.altitude),
            heading_deg=args.heading,
            airspeed_m_s=0.0 if args.on_ground else args.airspeed,
            on_ground=args.on_ground,
        )
        for i in range(args.instances)
    ]
    cfg = WorldConfig(
        origin=GeoOrigin(*args.origin),
        initial=ics,
        wind=WindConfig(steady_ned_m_s=tuple(args.wind), turbulence=args.turbulence,
                        turbulence_wind_20ft_m_s=args.turbulence_wind,
                        turbulence_severity=args.turbulence_severity),
        seed=args.seed,
        speed=args.speed,
        host=args.host,
        base_port=args.base_port,
        params=ParamStore(PARAMS, dict(args.param)),
        truth_udp=_addr(args.truth_udp, "--truth-udp") if args.truth_udp else None,
    )
    return _fly_world(cfg, args)


def _run_sim_scenario(args: argparse.Namespace) -> int:
    from dataclasses import replace

    from autopilot.params import ParamStore
    from autopilot.scenario import load
    from sim.airframe import InitialCondition, WindConfig
    from sim.world import PARAMS, WorldConfig

    sc = load(args.scenario)
    ids = args.aircraft if args.aircraft is not None else list(range(sc.n))
    if ids[-1] >= sc.n:
        raise ConfigError(f"--aircraft: id {ids[-1]} is not in {args.scenario} (ids 0..{sc.n - 1})")
    ics = [InitialCondition((u.position_ne_m[0], u.position_ne_m[1], -u.altitude_m),
                            u.heading_deg, 0.0 if u.on_ground else u.airspeed_m_s, u.on_ground)
           for u in (sc.uavs[i] for i in ids)]
    # The world indexes its own airframes 0..len(ids)-1: faults follow their aircraft.
    faults = tuple(replace(f, aircraft=ids.index(f.aircraft)) for f in sc.faults
                   if f.aircraft in ids)
    w = sc.wind
    cfg = WorldConfig(
        origin=sc.origin, initial=ics,
        wind=WindConfig(w.steady_ned_m_s, w.turbulence, w.turbulence_wind_20ft_m_s,
                        w.turbulence_severity),
        seed=sc.seed, speed=args.speed, host=args.host, base_port=args.base_port,
        params=ParamStore(PARAMS, {**sc.params.get("sim", {}), **dict(args.param)}),
        truth_udp=_addr(args.truth_udp, "--truth-udp") if args.truth_udp else None,
        stop_at_goal=(sc.formation.leader_id, sc.goal_ne_m[0], sc.goal_ne_m[1],
                      sc.stop.goal_radius_m, sc.stop.after_goal_s) if sc.stop.on_goal else None,
        faults=faults, ids=ids, stop_file=args.stop_file,
    )
    if args.duration is None:
        args.duration = sc.stop.max_time_s
    return _fly_world(cfg, args)


def _fly_world(cfg, args: argparse.Namespace) -> int:  # type: ignore[no-untyped-def]
    import json

    from sim.world import World

    world = World(cfg)
    on_stop_signals(world.stop)
    log = logging.getLogger("aeroswarm.sim")
    n = len(cfg.initial)
    log.info("world: %d airframes (aircraft %d-%d), HIL on tcp %s:%d-%d, %d Hz", n,
             world.ids[0], world.ids[-1], cfg.host, cfg.base_port + world.ids[0],
             cfg.base_port + world.ids[-1], world.rate_hz)
    try:
        world.run(args.duration)
    finally:
        rep = world.last_report if hasattr(world, "last_report") else None
        world.close()
        if rep is not None:
            log.info("world: %d steps, %.1f s simulated in %.1f s (x%.1f), stopped by %s, "
                     "bad frames %s", rep.steps, rep.sim_time_s, rep.wall_time_s,
                     rep.real_time_factor, rep.stopped_by, rep.bad_frames)
            if args.report_json:
                with open(args.report_json, "w") as f:
                    json.dump({**rep.__dict__, "real_time_factor": rep.real_time_factor,
                               "aircraft": world.ids}, f,
                              indent=1)
    return 0


# -- autopilot ----------------------------------------------------------------------------------
def _add_autopilot(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("autopilot", help="one aircraft's autopilot (HIL client, MAVLink server)")
    p.add_argument("--instance", "-i", type=int, default=0,
                   help="aircraft number i: sysid i+1, HIL tcp 4560+i, companion udp 14540+i")
    p.add_argument("--sim-host", default="127.0.0.1", help="the world's host")
    p.add_argument("--sim-base-port", type=int, default=4560)
    p.add_argument("--gcs", default="127.0.0.1:14550", metavar="HOST:PORT",
                   help="where the GCS link sends (it also answers whoever talks to it)")
    p.add_argument("--gcs-also", action="append", default=[], metavar="HOST:PORT",
                   help="also send the GCS link's telemetry here (a recorder, a second GCS)")
    p.add_argument("--gcs-bind", default="0.0.0.0:0", metavar="HOST:PORT",
                   help="local address of the GCS link (port 0 = any)")
    p.add_argument("--companion-bind", default=None, metavar="HOST:PORT",
                   help="local address of the companion link (default 0.0.0.0:14540+i)")
    p.add_argument("--origin", type=_floats(3), default=(40.85, 14.27, 0.0),
                   metavar="LAT,LON,ALT", help="swarm origin (deg, deg, m AMSL)")
    p.add_argument("--scenario", help="take the origin and [params.autopilot] from this file")
    p.add_argument("--param", "-p", type=_kv, action="append", default=[], metavar="NAME=VALUE")
    p.add_argument("--param-file", help="load parameters from / save sets to this JSON file")
    p.add_argument("--report-json", help="write the run's counters and estimator errors here")
    p.add_argument("--ready-file", help="touch this file once its links are bound (launchers)")
    p.add_argument("--signing-key", metavar="FILE",
                   help="MAVLink 2 signing on with this aircraft's key file (mode 0600; "
                        "`aeroswarm keygen`); SETUP_SIGNING saves a new key here")
    p.set_defaults(func=_run_autopilot)


def _addr(text: str, what: str) -> tuple[str, int]:
    host, sep, port = text.rpartition(":")
    if not sep or not port.isdigit() or not 0 <= int(port) <= 65535:
        raise ConfigError(f"{what}: want HOST:PORT, got {text!r}")
    return (host or "0.0.0.0", int(port))


def _run_autopilot(args: argparse.Namespace) -> int:
    from dataclasses import replace
    from pathlib import Path

    from autopilot.geo import GeoOrigin
    from autopilot.mavlink.udp import UdpLinks, default_links
    from autopilot.params import ParamStore
    from autopilot.process import PARAMS, Autopilot, AutopilotProcess

    origin = GeoOrigin(*args.origin)
    overrides: dict[str, float] = {}
    if args.scenario:
        from autopilot.scenario import load

        sc = load(args.scenario)
        origin = sc.origin
        overrides.update(sc.params.get("autopilot", {}))
    overrides.update(dict(args.param))
    params = ParamStore(PARAMS, overrides)
    i = args.instance
    cfgs = default_links(
        i, gcs_peer=_addr(args.gcs, "--gcs"), gcs_bind=_addr(args.gcs_bind, "--gcs-bind"),
        companion_bind=_addr(args.companion_bind, "--companion-bind")
        if args.companion_bind else None)
    extra = tuple(_addr(a, "--gcs-also") for a in args.gcs_also)
    cfgs = [replace(c, default_peers=c.default_peers + extra) if c.name == "gcs" else c
            for c in cfgs]
    signing = None
    if args.signing_key:
        from autopilot.mavlink.signing import Signing, allow_read_only

        signing = Signing.from_file(Path(args.signing_key), allow_read_only(params))
    links = UdpLinks(cfgs)
    ap = Autopilot(i, params, origin, Path(args.param_file) if args.param_file else None,
                   signing=signing)
    proc = AutopilotProcess(ap, (args.sim_host, args.sim_base_port + i), links)
    on_stop_signals(proc.stop)
    if args.ready_file:
        Path(args.ready_file).touch()
    try:
        proc.run()
    finally:
        proc.close()
        rep = proc.report()
        logging.getLogger("aeroswarm.autopilot").info("autopilot %d: %s", i, rep)
        if args.report_json:
            proc.write_report(args.report_json)
    return 0


# -- companion ----------------------------------------------------------------------------------
def _add_companion(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("companion", help="one aircraft's DMPC companion (MAVLink + Zenoh)")
    p.add_argument("--instance", "-i", type=int, default=0)
    p.add_argument("--scenario", required=True,
                   help="goal, formation, obstacles, altitude and [params.companion]")
    p.add_argument("--autopilot", default=None, metavar="HOST:PORT",
                   help="the autopilot's companion link (default 127.0.0.1:14540+i)")
    p.add_argument("--zenoh-connect", action="append", default=[], metavar="ENDPOINT",
                   help="Zenoh router endpoint (default tcp/127.0.0.1:7447)")
    p.add_argument("--zenoh-config", help="a Zenoh JSON5 config file (ACL, TLS)")
    p.add_argument("--swarm", default="aeroswarm", help="the swarm's Zenoh key prefix")
    p.add_argument("--param", "-p", type=_kv, action="append", default=[], metavar="NAME=VALUE")
    p.add_argument("--ready-file", help="touch this file once connected (for launchers)")
    p.add_argument("--signing-key", metavar="FILE",
                   help="sign the link to the autopilot with its key file (the autopilot's "
                        "--signing-key); unsigned frames from it are then dropped")
    p.set_defaults(func=_run_companion)


def _run_companion(args: argparse.Namespace) -> int:
    from pathlib import Path

    from autopilot.companion import PARAMS, Companion, Mission
    from autopilot.mavlink.companion_link import CompanionLink
    from autopilot.params import ParamStore
    from autopilot.scenario import load
    from autopilot.swarm_bus import DEFAULT_ROUTER, SwarmBus

    sc = load(args.scenario)
    i = args.instance
    if not 0 <= i < sc.n:
        raise ConfigError(f"--instance {i}: the scenario has aircraft 0..{sc.n - 1}")
    overrides = {"CMP_ALT_M": sc.uavs[i].altitude_m, **sc.params.get("companion", {}),
                 **dict(args.param)}
    params = ParamStore(PARAMS, overrides)
    is_leader = i == sc.formation.leader_id
    mission = Mission(goal_ne_m=sc.goal_ne_m if is_leader else None,
                      formation=sc.formation, obstacles=sc.obstacles)
    link = CompanionLink(i, _addr(args.autopilot, "--autopilot") if args.autopilot
                         else ("127.0.0.1", 14540 + i))
    if args.signing_key:
        from autopilot.mavlink.signing import Signing

        link.codec.attach_signing(Signing.from_file(Path(args.signing_key)))
    bus = SwarmBus(args.swarm, i, connect=args.zenoh_connect or [DEFAULT_ROUTER],
                   config_file=args.zenoh_config,
                   fault_keys=bool(int(params["CMP_FAULT_KEYS"])))
    comp = Companion(i, params, mission, link, bus)
    on_stop_signals(comp.stop)
    if args.ready_file:
        Path(args.ready_file).touch()
    log = logging.getLogger("aeroswarm.companion")
    from autopilot._native import mode

    log.info("companion %d: %s, autopilot udp %s:%d, DMPC modules %s", i,
             "leader" if is_leader else "follower", *link.addr,
             "compiled (mypyc)" if mode() == "mypyc" else "interpreted")
    try:
        comp.run()
    finally:
        comp.close()
        st = comp.stats
        fb = comp.planner.fallbacks if comp.planner else 0
        bs = bus.stats
        log.info("companion %d: %d steps, %d fallbacks, %d neighbour timeouts, %d bad commands; "
                 "%d plans received, %d bad, %d waits blocked", i, st.steps, fb,
                 st.neighbour_timeouts, st.bad_commands, bs.received, bs.bad_payloads,
                 bs.blocked)
    return 0


# -- router -------------------------------------------------------------------------------------
def _add_router(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("router", help="a Zenoh router (Zenoh's own router mode)")
    p.add_argument("--listen", action="append", default=[], metavar="ENDPOINT",
                   help="endpoint to listen on (default tcp/127.0.0.1:7447)")
    p.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                   help="another host's router to connect to (a swarm across hosts)")
    p.add_argument("--zenoh-config", help="a Zenoh JSON5 config file (ACL, TLS)")
    p.set_defaults(func=_run_router)


def _run_router(args: argparse.Namespace) -> int:
    import threading

    from autopilot.swarm_bus import DEFAULT_ROUTER, run_router

    stop = threading.Event()
    on_stop_signals(stop.set)
    run_router(args.listen or [DEFAULT_ROUTER], stop, config_file=args.zenoh_config,
               connect=args.connect)
    return 0


# -- run ----------------------------------------------------------------------------------------
def _add_swarm_options(p: argparse.ArgumentParser, gcs_help: str) -> None:
    """The options ``run`` and ``chaos`` share: they start the same swarm (gcs/launcher.py)."""
    p.add_argument("--port-offset", type=int, default=0,
                   help="add this to every port except the GCS port (run two swarms at once)")
    p.add_argument("--gcs-port", type=int, default=14550, help=gcs_help)
    p.add_argument("--duration", type=float, default=None, help="cap the simulated time (s)")
    p.add_argument("--swarm", default="aeroswarm", help="the swarm's Zenoh key prefix")


def _add_run(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("run", help="fly a scenario: world, autopilots, companions, router, "
                                   "recorder, then the report")
    p.add_argument("scenario", nargs="?", default=None,
                   help="scenario file (default scenarios/paper.toml)")
    p.add_argument("--out", default="runs/latest", help="directory for the MCAP, PNGs, summary")
    p.add_argument("--speed", type=float, default=0.0,
                   help="pace against the wall clock (1 = real time for a human at a GCS)")
    _add_swarm_options(p, "where every autopilot sends GCS telemetry (QGroundControl's port)")
    p.add_argument("--batch", action="store_true",
                   help="run every process under Linux's SCHED_BATCH: no wake-up preemption "
                        "between the lockstep's processes, a few percent faster flown as fast "
                        "as it can (docs/architecture.md)")
    p.add_argument("--worlds", type=_worlds, default="auto", metavar="K|auto",
                   help="split the airframes over this many world processes (one core each); "
                        "auto (default): one per core, at most one per aircraft")
    p.add_argument("--hosts", metavar="FILE",
                   help="a host plan (docs/deploy.md): fly only --host's share of a swarm "
                        "spread over several machines joined by Zenoh routers")
    p.add_argument("--host", metavar="NAME", help="with --hosts: which host this one is")
    p.add_argument("--signing-keys", metavar="DIR",
                   help="MAVLink 2 signing: aircraft i's autopilot and companion use DIR/ap<i>.key "
                        "(made, mode 0600, when missing; docs/mavlink.md)")
    p.set_defaults(func=_run_run)


def _worlds(text: str) -> int | str:
    if text == "auto":
        return text
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"want a number of worlds or auto, got {text!r}") from None


def _default_scenario() -> str:
    from pathlib import Path

    for base in (Path.cwd(), Path(__file__).resolve().parents[1]):
        cand = base / "scenarios" / "paper.toml"
        if cand.exists():
            return str(cand)
    raise ConfigError("no scenario given and scenarios/paper.toml not found")


def _run_run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from gcs import hosts
    from gcs.launcher import Launcher, Ports

    scenario = args.scenario or _default_scenario()
    plan = None
    if args.hosts:
        from autopilot.scenario import load

        if not args.host:
            raise ConfigError("--hosts: name this host with --host NAME")
        plan = hosts.load(args.hosts, load(scenario).n)
    launcher = Launcher(scenario, Path(args.out), speed=args.speed, batch=args.batch,
                        ports=Ports(args.port_offset, args.gcs_port), swarm=args.swarm,
                        duration_s=args.duration,
                        worlds=None if args.worlds == "auto" else args.worlds, host_plan=plan,
                        host=args.host,
                        signing_keys=Path(args.signing_keys) if args.signing_keys else None)
    on_stop_signals(launcher.stop)
    res = launcher.run()
    s = res.summary
    if not launcher.records:
        print(f"run: host {args.host}: aircraft {launcher.aircraft} flown; the report is on "
              f"the recorder's host")
        return 0
    print(f"run: {s.get('scenario')} seed {s.get('seed')}: {s.get('sim_time_s')} s simulated "
          f"in {s.get('wall_time_s'):.1f} s (x{s.get('real_time_factor'):.1f}); goal reached: "
          f"{s.get('goal_reached')}; obstacle violations {s.get('obstacle_violations')}, "
          f"separation violations {s.get('separation_violations')}")
    print(f"run: MCAP     {res.mcap}")
    print(f"run: summary  {res.out_dir / 'summary.json'}")
    for png in sorted(res.out_dir.glob("*.png")):
        print(f"run: figure   {png}")
    return 0


def _add_chaos(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("chaos", help="fly a scenario with a fault schedule (gcs/chaos.py): "
                                     "kills, restarts, floods, sensor faults; summary + faults")
    p.add_argument("scenario", help="scenario file (its [[faults]] are injected too)")
    p.add_argument("--faults", default=None, metavar="FILE",
                   help="a TOML file of [[faults]] tables to add (docs/scenarios.md)")
    p.add_argument("--out", default="runs/chaos", help="directory for the MCAP and summary")
    _add_swarm_options(p, "the GCS port; the fault layer listens there (it is the operator)")
    p.set_defaults(func=_run_chaos)


def _run_chaos(args: argparse.Namespace) -> int:
    import json
    from pathlib import Path

    from gcs.chaos import ChaosLauncher
    from gcs.launcher import Ports

    launcher = ChaosLauncher(args.scenario, Path(args.out), faults_path=args.faults,
                             ports=Ports(args.port_offset, args.gcs_port), swarm=args.swarm,
                             duration_s=args.duration)
    on_stop_signals(launcher.stop)
    res = launcher.run()
    s: dict[str, Any] = dict(res.summary)
    fs: dict[str, Any] = s["faults"]
    for f in fs["faults"]:
        d = f["during"]
        print(f"chaos: {f['kind']:15s} aircraft {f['aircraft']} at t = {f['start_s']:6.1f} s: "
              f"min separation {d['min_separation_m']} m"
              + (f", failsafe {f['failsafe_s']:.2f} s" if f.get("failsafe_s") is not None
                 else ""))
    print(f"chaos: crashes {fs['crashes']}, lost MCAP messages {fs['mcap_lost_messages']}, "
          f"separation violations {s.get('separation_violations')}, obstacle violations "
          f"{s.get('obstacle_violations')}")
    print(f"chaos: summary {res.out_dir / 'summary.json'}")
    ok = (fs["crashes"] == 0 and not fs["chaos_errors"] and s.get("separation_violations") == 0
          and s.get("obstacle_violations") == 0)
    if not ok:
        print(json.dumps({k: fs[k] for k in ("crashed", "chaos_errors")}))
    return 0 if ok else 1


def _gcs_adders(sub: argparse._SubParsersAction) -> None:
    """``record`` and ``report`` live in the gcs package; each registers its own subcommand."""
    import importlib

    for name in ("gcs.recorder", "gcs.report", "gcs.compose", "gcs.tui"):
        try:
            mod = importlib.import_module(name)
        except ImportError as exc:  # a broken optional part must not stop the others
            logging.getLogger("aeroswarm").debug("%s unavailable: %s", name, exc)
            continue
        mod.add_parser(sub)


# -- gen-scenario ------------------------------------------------------------------------------
def _add_gen_scenario(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("gen-scenario", help="write a scenario for a large swarm: K V-shaped "
                                            "groups, M obstacles (docs/scenarios.md)")
    p.add_argument("--uavs", type=int, required=True, help="number of aircraft (1..255)")
    p.add_argument("--formations", type=int, default=1, help="V-shaped groups abreast")
    p.add_argument("--obstacles", type=int, default=0, help="obstacles between start and goal")
    p.add_argument("--seed", type=int, default=0, help="seeds jitter, obstacles and the run")
    p.add_argument("--spacing", type=float, default=100.0, help="spacing along a V's arm (m)")
    p.add_argument("--group-gap", type=float, default=400.0, help="gap between groups (m)")
    p.add_argument("--min-gap", type=float, default=60.0, help="least start separation (m)")
    p.add_argument("--goal-distance", type=float, default=8000.0, help="goal north of start (m)")
    p.add_argument("--name", default="", help="scenario name (default genN)")
    p.add_argument("--out", default="-", help="file to write (default stdout)")
    p.set_defaults(func=_run_gen_scenario)


def _run_gen_scenario(args: argparse.Namespace) -> int:
    from pathlib import Path

    from autopilot.scenario import loads
    from autopilot.scenario_gen import GenSpec, generate, to_toml

    text = to_toml(generate(GenSpec(
        uavs=args.uavs, formations=args.formations, obstacles=args.obstacles, seed=args.seed,
        spacing_m=args.spacing, group_gap_m=args.group_gap, min_gap_m=args.min_gap,
        goal_distance_m=args.goal_distance, name=args.name)))
    loads(text, args.out)  # what we write must load
    if args.out == "-":
        sys.stdout.write(text)
    else:
        Path(args.out).write_text(text)
    return 0


# -- params ------------------------------------------------------------------------------------
def _add_params(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("params", help="print every process's parameter table")
    p.add_argument("--markdown", action="store_true", help="as docs/params.md")
    p.set_defaults(func=_run_params)


def _run_params(args: argparse.Namespace) -> int:
    from autopilot.params import process_tables, render_markdown

    tables = process_tables()
    if args.markdown:
        sys.stdout.write(render_markdown(tables))
    else:
        for t in tables:
            for prm in t:
                print(f"{t.process:10s} {prm.name:16s} {prm.default:g} {prm.unit}")
    return 0


# -- keygen ------------------------------------------------------------------------------------
def _add_keygen(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("keygen", help="write a MAVLink 2 signing key file (mode 0600)")
    p.add_argument("--out", required=True, metavar="FILE", help="the key file to create")
    p.add_argument("--passphrase", help="derive the key as SHA-256 of this (as MAVProxy's "
                   "`signing setup` and QGroundControl do); default: 32 random bytes")
    p.add_argument("--force", action="store_true", help="overwrite an existing key file")
    p.set_defaults(func=_run_keygen)


def _run_keygen(args: argparse.Namespace) -> int:
    from pathlib import Path

    from autopilot.mavlink.signing import key_from_passphrase, new_key, write_key_file

    key = key_from_passphrase(args.passphrase) if args.passphrase else new_key()
    write_key_file(Path(args.out), key, overwrite=args.force)
    print(f"keygen: wrote {args.out} (mode 0600)")
    return 0


ADDERS = [_add_sim, _add_autopilot, _add_companion, _add_router, _add_run, _add_chaos,
          _gcs_adders,
          _add_gen_scenario, _add_params, _add_keygen]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="aeroswarm", description="SITL autopilot stack for swarms of fixed-wing UAVs"
    )
    parser.add_argument("--log-level", default="INFO",
                        choices=("DEBUG", "INFO", "WARNING", "ERROR"))
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for add in ADDERS:
        add(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=args.log_level, stream=sys.stderr,
                        format="%(asctime)s %(name)s %(levelname)s %(message)s")
    # AEROSWARM_PROFILE=FILE: profile the process's main thread with cProfile into FILE at exit
    # (the stack benchmark's "where the time goes"; docs/performance.md).
    prof_path = os.environ.get("AEROSWARM_PROFILE")
    prof = None
    if prof_path:
        import cProfile

        prof = cProfile.Profile()
        prof.enable()
    try:
        return int(args.func(args))
    except AeroswarmError as exc:
        logging.getLogger("aeroswarm").error("%s", exc)
        return 2
    finally:
        if prof is not None and prof_path:
            prof.disable()
            prof.dump_stats(prof_path)


if __name__ == "__main__":
    sys.exit(main())
