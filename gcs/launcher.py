"""``aeroswarm run``: the whole swarm on this machine, one process per part, as docker-compose
would start them, then the report.

Order: Zenoh router, recorder, N companions, N autopilots, then the world (last, so every
companion has introduced itself to its autopilot before the first step). The world ends the run
(goal reached or time up); everything else is then stopped with SIGTERM and waited for.
"""

from __future__ import annotations

import json
import logging
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

from autopilot.errors import ConfigError
from autopilot.scenario import Scenario, load
from gcs.hosts import Host, HostPlan

if TYPE_CHECKING:
    from autopilot.swarm_bus import LaunchBus

log = logging.getLogger("aeroswarm.run")


@dataclass(frozen=True)
class Ports:
    """Every port of a run, derived from one offset (0 = PX4's numbers)."""

    offset: int = 0
    gcs: int = 14550

    @property
    def hil_base(self) -> int:
        return 4560 + self.offset

    def companion_base(self, n: int) -> int:
        # PX4's 14540+i runs into the GCS port 14550 from the 11th aircraft on.
        return 14540 + self.offset if n <= 10 else 24540 + self.offset

    @property
    def router(self) -> int:
        return 7447 + self.offset

    @property
    def recorder(self) -> int:
        return 15550 + self.offset

    @property
    def monitor(self) -> int:
        return 15551 + self.offset


@dataclass
class Proc:
    name: str
    popen: subprocess.Popen[bytes]
    log_path: Path


@dataclass
class RunResult:
    out_dir: Path
    mcap: Path
    summary: dict[str, object] = field(default_factory=dict)
    world_report: dict[str, object] = field(default_factory=dict)
    returncodes: dict[str, int | None] = field(default_factory=dict)
    cpu_s: dict[str, float] = field(default_factory=dict)
    """CPU time (user + system) of each process, last sampled while it ran (where time goes)."""
    cpu_start_s: dict[str, float] = field(default_factory=dict)
    """The same just before the world started: ``cpu_s - cpu_start_s`` is the flight's share
    (start-up imports cost about a CPU second per process)."""
    mem_mb: dict[str, dict[str, float]] = field(default_factory=dict)
    """Each process's memory, sampled every few seconds and at the end: ``rss`` its peak
    resident set (VmHWM, shared library pages counted in every process), ``pss`` its
    proportional share (shared pages split between their users; the sum is what the swarm
    really takes)."""


_CLK_TCK = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100


def _cpu_s(pid: int) -> float | None:
    """User + system CPU seconds of a live process, from /proc (None where unavailable)."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except (OSError, IndexError):
        return None
    return (int(fields[11]) + int(fields[12])) / _CLK_TCK


def _mem_mb(pid: int) -> dict[str, float] | None:
    """Peak RSS and present PSS of a live process in MB, from /proc (None where unavailable)."""
    out: dict[str, float] = {}
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                out["rss"] = int(line.split()[1]) / 1024
        for line in Path(f"/proc/{pid}/smaps_rollup").read_text().splitlines():
            if line.startswith("Pss:"):
                out["pss"] = int(line.split()[1]) / 1024
    except (OSError, ValueError, IndexError):
        return None
    return out or None


def _cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "autopilot.cli", *args]


def auto_worlds(n_aircraft: int, cores: int | None = None) -> int:
    """``--worlds auto``: one world process per core, at most one per aircraft.

    A world is a lockstep barrier: every exchange it waits for the slowest of its autopilots
    before it steps any airframe. Two worlds on two cores are two barriers whose waits overlap
    (the other world steps while one waits), which keeps the cores busier: the paper's five
    aircraft on this project's 2-core machine, 13.9x with one world and 17.9x with two (medians,
    docs/architecture.md, "Several worlds"). The run itself is the same (the companions keep the
    worlds in step).
    """
    cores = os.cpu_count() if cores is None else cores
    return max(1, min(n_aircraft, cores or 1))


def batch_policy(pid: int) -> bool:
    """Put process ``pid`` (and the threads it starts from now on) under Linux's SCHED_BATCH;
    False where the platform or the kernel refuses (then nothing changes).

    A swarm flying as fast as it can is one batch job of many processes in lockstep: each
    exchange wakes the next process, and the kernel's wake-up preemption then switches to it
    mid-send, only to switch back. A SCHED_BATCH task gets the same share of the CPU but does
    not preempt on waking (sched(7)). Measured on the paper run (docs/architecture.md): the
    autopilots' involuntary switches 16,000 -> 1,100, the real-time factor up 0.5-9 % in five
    paired runs, the flight identical. Not the default: it moves where faults that land at
    wall-clock moments fall (the chaos suite's process run failed more often under it)."""
    try:
        os.sched_setscheduler(pid, os.SCHED_BATCH, os.sched_param(0))
    except (AttributeError, OSError):  # not Linux, or the process is already gone
        return False
    return True


class Launcher:
    def __init__(self, scenario_path: str, out_dir: Path, *, speed: float = 0.0,
                 ports: Ports | None = None, swarm: str = "aeroswarm", progress: bool = True,
                 duration_s: float | None = None, extra_ap_params: dict[str, float] | None = None,
                 guided_at_s: float = 2.0, worlds: int | None = 1,
                 profile_dir: Path | None = None, host_plan: HostPlan | None = None,
                 host: str | None = None, signing_keys: Path | None = None,
                 batch: bool = False) -> None:
        self.scenario_path = scenario_path
        self.batch = batch
        """Start every process under SCHED_BATCH (:func:`batch_policy`; ``aeroswarm run
        --batch``)."""
        self.signing_keys = signing_keys
        """MAVLink 2 signing: a directory of key files, ``ap<i>.key`` per aircraft (created
        0600 when missing), given to aircraft i's autopilot and companion."""
        self.sc: Scenario = load(scenario_path)
        self.plan = host_plan
        """A swarm across hosts (docs/deploy.md): this launcher runs ``host``'s share."""
        self.host: Host | None = host_plan.host(host or "") if host_plan else None
        self.aircraft = list(self.host.aircraft) if self.host else list(range(self.sc.n))
        self.records = self.host is None or self.host.recorder
        self._hosts_bus: LaunchBus | None = None
        if worlds is None:  # --worlds auto, for the aircraft this launcher flies
            worlds = auto_worlds(len(self.aircraft))
        if not 1 <= worlds <= len(self.aircraft):
            raise ConfigError(f"--worlds: want 1..{len(self.aircraft)} (one aircraft each at "
                              f"most), got {worlds}")
        self.worlds = worlds
        self.profile_dir = profile_dir
        """Profile every process with cProfile into ``profile_dir/<name>.prof`` (slower)."""
        self.out = out_dir
        self.speed = speed
        self.ports = ports or Ports()
        self.swarm = swarm
        self.progress = progress
        self.duration_s = duration_s
        self.extra_ap_params = extra_ap_params or {}
        self.guided_at_s = guided_at_s
        self.procs: list[Proc] = []
        self._stopping = False
        self.cpu_s: dict[str, float] = {}
        self.mem_mb: dict[str, dict[str, float]] = {}
        self.cpu_mid: tuple[float, dict[str, float]] | None = None
        """(simulated s, CPU per process) sampled half-way through ``duration_s``: the second
        half's CPU is free of start-up and warm-up (first solves, caches)."""
        self._mem_next = 0.0
        self._cpu_next = 0.0

    def _start(self, name: str, argv: list[str]) -> Proc:
        logs = self.out / "logs"
        logs.mkdir(parents=True, exist_ok=True)
        path = logs / f"{name}.log"
        f = open(path, "wb")  # noqa: SIM115 - owned by the child's lifetime
        env = {**os.environ, "PYTHONUNBUFFERED": "1"}
        if self.profile_dir is not None:
            self.profile_dir.mkdir(parents=True, exist_ok=True)
            env["AEROSWARM_PROFILE"] = str(self.profile_dir / f"{name}.prof")
        p = subprocess.Popen(argv, stdout=f, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                             env=env)
        f.close()
        if self.batch:
            batch_policy(p.pid)
        proc = Proc(name, p, path)
        self.procs.append(proc)
        return proc

    def stop(self) -> None:
        self._stopping = True

    def _key_args(self, i: int) -> list[str]:
        """``--signing-key`` for aircraft i (its key file made on first use), or nothing."""
        if self.signing_keys is None:
            return []
        from autopilot.mavlink.signing import new_key, write_key_file

        path = self.signing_keys / f"ap{i}.key"
        if not path.exists():
            self.signing_keys.mkdir(parents=True, exist_ok=True)
            write_key_file(path, new_key())
        return ["--signing-key", str(path)]

    def run(self) -> RunResult:
        sc, P = self.sc, self.ports
        n = sc.n
        self.out.mkdir(parents=True, exist_ok=True)
        mcap = self.out / "run.mcap"
        router_ep = f"tcp/127.0.0.1:{P.router}"
        cbase = P.companion_base(n)
        t_wall0 = time.monotonic()
        result = RunResult(self.out, mcap)
        try:
            self._start("router", self._router_argv(router_ep))
            time.sleep(0.5)
            if self.records:
                self._start("recorder", _cli("record", "--out", str(mcap), "--listen",
                                             f"{'0.0.0.0' if self.plan else '127.0.0.1'}:"
                                             f"{P.recorder}", "--scenario",
                                             self.scenario_path, "--zenoh-connect", router_ep,
                                             "--swarm", self.swarm))
            ready = self.out / "ready"
            ready.mkdir(exist_ok=True)
            for f in ready.iterdir():
                f.unlink()
            for i in self.aircraft:
                self._start(f"companion{i}", _cli(
                    "companion", "--instance", str(i), "--scenario", self.scenario_path,
                    "--autopilot", f"127.0.0.1:{cbase + i}", "--zenoh-connect", router_ep,
                    "--swarm", self.swarm, "--ready-file", str(ready / f"companion{i}"),
                    *self._key_args(i)))
            # 200 processes importing numpy and opening Zenoh sessions on two cores take
            # minutes (more on a shared machine): allow 8 s per aircraft. An autopilot that is
            # up early waits for the world meanwhile, so its connection timeout covers that
            # (unless the scenario sets one).
            ready_s = min(max(120.0, 8.0 * n), 540.0)
            ap_params: dict[str, float] = {"AP_SITL_GUIDED_S": self.guided_at_s}
            if "AP_CONN_TMO_S" not in self.sc.params.get("autopilot", {}):
                ap_params["AP_CONN_TMO_S"] = ready_s + 60.0
            ap_params.update(self.extra_ap_params)
            for i in self.aircraft:
                argv = _cli("autopilot", "--instance", str(i), "--scenario", self.scenario_path,
                            "--sim-base-port", str(P.hil_base),
                            "--gcs", f"127.0.0.1:{P.gcs}",
                            "--gcs-also", self._recorder_addr,
                            "--gcs-also", f"127.0.0.1:{P.monitor}",
                            "--companion-bind", f"127.0.0.1:{cbase + i}",
                            "--report-json", str(self.out / f"autopilot{i}.json"),
                            "--ready-file", str(ready / f"autopilot{i}"),
                            *self._key_args(i))
                for k, v in ap_params.items():
                    argv += ["-p", f"{k}={v}"]
                self._start(f"autopilot{i}", argv)
            # Every companion has introduced itself to its (bound, waiting) autopilot before the
            # world's first step: companions repeat heartbeat and stream request every 0.5 s
            # until answered, so after both are up one second is enough (determinism).
            self._wait_ready(ready, 2 * len(self.aircraft), timeout_s=ready_s)
            time.sleep(1.0)
            self._sample_cpu(memory=True)
            result.cpu_start_s = dict(self.cpu_s)
            self._join_hosts()
            worlds = self._start_worlds()
            t_wall0 = time.monotonic()
            self._watch(worlds)
            self._leave_hosts()
        finally:
            wall = time.monotonic() - t_wall0
            self._shutdown(result)
            if self._hosts_bus is not None:
                self._hosts_bus.close()
        result.world_report = self._world_report()
        if self.worlds > 1 and result.world_report:
            # One file for every world count, as one world writes it (tools and tests read it).
            (self.out / "world.json").write_text(json.dumps(result.world_report, indent=1))
        for name, rc in result.returncodes.items():
            if name.startswith("world") and rc != 0:
                raise ConfigError(f"{name} failed (exit {rc}); see "
                                  f"{self.out / 'logs' / f'{name}.log'}")
        if not self.records:
            return result  # the recorder's host writes the report of the whole swarm
        from gcs.report import report

        result.summary = report(str(mcap), str(self.out), self.sc, wall_time_s=wall)
        return result

    def _world_names(self) -> list[str]:
        return ["world"] if self.worlds == 1 else [f"world{k}" for k in range(self.worlds)]

    def _start_worlds(self) -> list[subprocess.Popen[bytes]]:
        """One world, or ``worlds`` worlds each owning a contiguous share of the aircraft.

        Several worlds keep in step through the companions (each waits every outer step for
        every live neighbour's previous plan) and stop together on the goal's world's stop file.
        """
        P, ids = self.ports, self.aircraft
        n = len(ids)
        stop_file = self.out / "stop_at.json"
        stop_file.unlink(missing_ok=True)  # a previous run's must not stop this one
        popens = []
        for k, name in enumerate(self._world_names()):
            argv = _cli("sim", "--scenario", self.scenario_path, "--base-port", str(P.hil_base),
                        "--speed", str(self.speed), "--truth-udp", self._recorder_addr,
                        "--report-json", str(self.out / f"{name}.json"))
            if self.worlds > 1 or self.plan is not None:
                share = ids[k * n // self.worlds:(k + 1) * n // self.worlds]
                argv += ["--aircraft", ",".join(map(str, share)), "--stop-file", str(stop_file)]
            if self.duration_s is not None:
                argv += ["--duration", str(self.duration_s)]
            popens.append(self._start(name, argv).popen)
        return popens

    def _world_report(self) -> dict[str, object]:
        """world.json, or the worlds' reports merged: per-aircraft lists in id order, the
        slowest world's wall time, and each world's own report under ``worlds``."""
        reps = []
        for name in self._world_names():
            try:
                reps.append(json.loads((self.out / f"{name}.json").read_text()))
            except (OSError, ValueError):
                return {}
        if len(reps) == 1:
            return dict(reps[0])
        merged: dict[str, object] = {"worlds": reps}
        index = {u: k for k, u in enumerate(self.aircraft)}  # this launcher's aircraft, in order
        for key in ("bad_frames", "stale_replies", "frames_ok"):
            per = [0] * len(self.aircraft)
            for r in reps:
                for i, v in zip(r["aircraft"], r[key], strict=True):
                    per[index[i]] = v
            merged[key] = per
        sim = min(float(r["sim_time_s"]) for r in reps)
        wall = max(float(r["wall_time_s"]) for r in reps)
        stopped = sorted({str(r["stopped_by"]) for r in reps})
        goals = [r["goal_time_s"] for r in reps if r.get("goal_time_s") is not None]
        merged.update(steps=min(int(r["steps"]) for r in reps), sim_time_s=sim,
                      wall_time_s=wall, real_time_factor=sim / wall if wall > 0 else None,
                      stopped_by=stopped[0] if len(stopped) == 1 else ", ".join(stopped),
                      goal_time_s=goals[0] if goals else None,
                      aircraft=list(self.aircraft))
        return merged

    # -- a swarm across hosts (docs/deploy.md) ----------------------------------------------
    def _router_argv(self, local_ep: str) -> list[str]:
        """This host's router: loopback only, or listening on every interface and, on every host
        but the first, connected to the first host's router."""
        if self.plan is None or self.host is None:
            return _cli("router", "--listen", local_ep)
        port = self.ports.router
        argv = _cli("router", "--listen", f"tcp/0.0.0.0:{port}")
        if self.host != self.plan.first:
            argv += ["--connect", self.plan.router_endpoint(self.plan.first, port)]
        return argv

    @property
    def _recorder_addr(self) -> str:
        """Where autopilots and worlds send telemetry and truth for the recorder."""
        host = "127.0.0.1" if self.plan is None or self.records else self.plan.recorder.address
        return f"{host}:{self.ports.recorder}"

    def _join_hosts(self, timeout_s: float = 180.0) -> None:
        """Before the worlds start: wait until every companion of the swarm, on every host, is
        alive and every host is ready (so every companion waits for every other from the first
        outer step, as on one host), and set up the relay of the goal's stop step."""
        if self.plan is None or self.host is None:
            return
        from autopilot.swarm_bus import LaunchBus

        bus = LaunchBus(self.swarm, self.host.name,
                        connect=[f"tcp/127.0.0.1:{self.ports.router}"])
        self._hosts_bus = bus
        bus.flying(True)
        stop_file = self.out / "stop_at.json"
        stop_file.unlink(missing_ok=True)  # a previous run's must not be relayed
        leader_here = self.sc.formation.leader_id in self.aircraft
        if not leader_here:
            def on_stop(payload: bytes) -> None:
                if not stop_file.exists():
                    tmp = stop_file.with_suffix(".tmp")
                    tmp.write_bytes(payload)
                    os.replace(tmp, stop_file)  # the world never reads half a file

            bus.subscribe("stop", on_stop)
        names = {h.name for h in self.plan.hosts}
        n = self.sc.n
        deadline = time.monotonic() + timeout_s
        while not bus.wait(lambda b: len(b.companions()) >= n and b.hosts() >= names, 0.5):
            if self._stopping or time.monotonic() > deadline:
                raise ConfigError(
                    f"host {self.host.name}: the swarm did not assemble within {timeout_s:g} s: "
                    f"companions alive {sorted(bus.companions())} of 0..{n - 1}, hosts ready "
                    f"{sorted(bus.hosts())} of {sorted(names)}; check the router endpoints "
                    f"in {self.plan.source}")
        log.info("host %s: all %d companions on %d hosts are up", self.host.name, n, len(names))
        if leader_here:
            threading.Thread(target=self._relay_stop, args=(bus, stop_file), daemon=True).start()

    def _relay_stop(self, bus: LaunchBus, stop_file: Path) -> None:
        """The goal's world's stop step, from its file to the other hosts' launchers (repeated,
        so a slow subscriber still gets it well within the 10-odd simulated seconds it has)."""
        while self._hosts_bus is not None:
            if stop_file.exists():
                try:
                    bus.put("stop", stop_file.read_bytes())
                except Exception as exc:  # noqa: BLE001 - the bus closing under us at the end
                    log.debug("stop relay: %s", exc)
                    return
                time.sleep(0.5)
            else:
                time.sleep(0.02)

    def _leave_hosts(self, timeout_s: float = 120.0) -> None:
        """After this host's worlds ended: wait for the other hosts' worlds, so this host's
        companions and router serve theirs to the last step and the recorder hears it all."""
        bus = self._hosts_bus
        if bus is None:
            return
        bus.flying(False)
        if not bus.wait(lambda b: not b.hosts(), timeout_s):
            log.warning("hosts %s still flying %g s after this one finished",
                        ", ".join(sorted(bus.hosts())), timeout_s)
        if self.records:
            time.sleep(0.5)  # their last telemetry still in flight
        self._hosts_bus = None  # ends the stop relay
        bus.close()

    def _wait_ready(self, ready: Path, count: int, timeout_s: float = 120.0) -> None:
        deadline = time.monotonic() + timeout_s
        while sum(1 for _ in ready.iterdir()) < count:
            dead = [p.name for p in self.procs if p.popen.poll() is not None]
            if dead:
                raise ConfigError(f"{', '.join(dead)} exited before the start; see "
                                  f"{self.out / 'logs'}")
            if time.monotonic() > deadline or self._stopping:
                have = sorted(f.name for f in ready.iterdir())
                raise ConfigError(f"not every process was ready after {timeout_s:g} s "
                                  f"(ready: {', '.join(have) or 'none'})")
            time.sleep(0.1)

    def _watch(self, worlds: list[subprocess.Popen[bytes]]) -> None:
        from autopilot.mavlink.monitor import SwarmMonitor

        mon = SwarmMonitor(("127.0.0.1", self.ports.monitor))
        progress = None
        task = None
        if self.progress and sys.stderr.isatty():
            from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

            progress = Progress(TextColumn("[bold]{task.description}"), BarColumn(),
                                TextColumn("{task.fields[info]}"), TimeElapsedColumn())
            progress.start()
            task = progress.add_task(self.sc.name, total=self.sc.stop.max_time_s, info="")
        t0 = time.monotonic()
        last_print = 0.0
        flying = False
        try:
            while any(w.poll() is None for w in worlds) and not self._stopping:
                if any(w.poll() for w in worlds):
                    break  # a world failed: the others would wait for its aircraft
                time.sleep(0.2)
                # Every second: reading /proc for 200 processes five times a second cost this
                # process more CPU than the recorder (and the swarm shares the cores with it).
                if time.monotonic() >= self._cpu_next:
                    self._cpu_next = time.monotonic() + 1.0
                    self._sample_cpu()
                mon.poll()
                t_sim = max((a.time_s for a in mon.aircraft.values()), default=0.0)
                if not flying and t_sim > 0.0:
                    # Memory once the world flies (it ends the run and is gone by _shutdown's
                    # sample), then every 30 s, at half time and at the end.
                    flying = True
                    self._sample_cpu(memory=True)
                if (self.cpu_mid is None and self.duration_s
                        and t_sim >= self.duration_s / 2):
                    self._sample_cpu(memory=True)  # fresh: the figure pairs it with this t_sim
                    self.cpu_mid = (t_sim, dict(self.cpu_s))
                wall = time.monotonic() - t0
                modes = " ".join(f"{k - 1}:{a.mode}{'*' if a.armed else ''}"
                                 for k, a in sorted(mon.aircraft.items()))
                info = f"t={t_sim:6.1f}s x{t_sim / wall if wall > 0 else 0:4.1f} {modes}"
                if progress is not None and task is not None:
                    progress.update(task, completed=t_sim, info=info)
                elif time.monotonic() - last_print > 10.0:
                    log.info("%s", info)
                    last_print = time.monotonic()
            for p in self.procs:
                if (not p.name.startswith("world") and p.popen.poll() is not None
                        and p.popen.returncode):
                    log.warning("%s exited early with %s; see %s", p.name, p.popen.returncode,
                                p.log_path)
        finally:
            if progress is not None:
                progress.stop()
            mon.close()
            for world in worlds:
                if world.poll() is None:
                    world.send_signal(signal.SIGINT)
            for world in worlds:
                try:
                    world.wait(30)
                except subprocess.TimeoutExpired:
                    world.kill()

    def _sample_cpu(self, memory: bool = False) -> None:
        # Memory only every 30 s (and at the end, _shutdown): smaps_rollup walks the page tables
        # of 200 processes (~5 ms each), and VmHWM is a peak whenever it is read.
        memory = memory or time.monotonic() >= self._mem_next
        if memory:
            self._mem_next = time.monotonic() + 30.0
        for p in self.procs:
            if p.popen.poll() is None:
                c = _cpu_s(p.popen.pid)
                if c is not None:
                    self.cpu_s[p.name] = c
                m = _mem_mb(p.popen.pid) if memory else None
                if m is not None:
                    self.mem_mb[p.name] = m

    def _shutdown(self, result: RunResult) -> None:
        # Autopilots leave by themselves when the world closes their HIL link; the rest are
        # told to finish (the recorder writes its MCAP summary on SIGTERM).
        order = ([p for p in self.procs if p.name.startswith("world")]
                 + [p for p in self.procs if p.name.startswith("autopilot")]
                 + [p for p in self.procs if p.name.startswith("companion")]
                 + [p for p in self.procs if p.name == "recorder"]
                 + [p for p in self.procs if p.name == "router"])
        self._sample_cpu(memory=True)
        result.cpu_s = dict(self.cpu_s)
        result.mem_mb = dict(self.mem_mb)
        # A few seconds' grace for the autopilots leaving on their own: SIGTERM during their
        # interpreter's exit would kill them with the default handler (exit -15).
        grace_end = time.monotonic() + 5.0
        for p in order:
            if p.name.startswith("autopilot"):
                try:
                    p.popen.wait(max(0.0, grace_end - time.monotonic()))
                except subprocess.TimeoutExpired:
                    pass
            if p.popen.poll() is None:
                p.popen.send_signal(signal.SIGTERM)
            try:
                p.popen.wait(20)
            except subprocess.TimeoutExpired:
                log.error("%s did not stop on SIGTERM within 20 s: killed", p.name)
                p.popen.kill()
                p.popen.wait(5)
            result.returncodes[p.name] = p.popen.returncode
