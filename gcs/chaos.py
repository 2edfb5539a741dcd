"""``aeroswarm chaos SCENARIO``: ``aeroswarm run`` with a fault schedule, and what it did.

The scenario's ``[[faults]]`` (plus those of ``--faults FILE``) are split: the world injects the
sensor and wind faults on its own clock (sim/faults.py); this layer does the rest to the real
processes and sockets of the run, at the simulated times the GCS telemetry shows:

- ``kill_companion`` / ``kill_router``: SIGKILL, and after ``duration_s`` the same command line
  again (0 = no restart); after a companion's restart the operator (this layer, as a GCS would)
  switches its autopilot back to GUIDED;
- ``kill_autopilot``: SIGKILL for good (the world, with SIM_LINK_LOSS = 1, goes on without it);
- ``mavlink_flood``: ``magnitude`` malformed MAVLink frames per second (default 10,000) at the
  aircraft's GCS link for ``duration_s``;
- ``nan_setpoints``: the same rate of well-formed setpoints full of NaN at its companion port.

After the run, :func:`fault_summary` reads the MCAP and adds a ``faults`` section to
summary.json: every fault with its start, the failsafe latency, the aircraft's modes, the minimum
separation during it and the recovery, plus every process exit (docs/reliability.md).
"""

from __future__ import annotations

import json
import logging
import math
import random
import re
import signal
import socket
import subprocess
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from autopilot.errors import ConfigError
from autopilot.scenario import WORLD_FAULT_KINDS, FaultSpec, load
from gcs.launcher import Launcher, Proc, RunResult

log = logging.getLogger("aeroswarm.chaos")

DEFAULT_FLOOD_HZ = 10_000.0
REENGAGE_AFTER_S = 1.0
"""The operator switches back to GUIDED this long (simulated) after a GPS outage ends."""
SETTLE_S = 10.0
"""A fault's window for the separation figures runs this long past its end (its aftermath)."""
CHAOS_AP_PARAMS = {"AP_CMP_WAIT_S": 4.0}
"""A killed companion stalls the lockstep this long (wall) before its autopilot goes on alone.
It must exceed DMPC_NBR_WAIT_S plus a planning step: a companion that waits for a silent
neighbour must still answer its autopilot in time (docs/reliability.md)."""
CHAOS_CMP_PARAMS = {"DMPC_NBR_WAIT_S": 1.5, "CMP_FAULT_KEYS": 1}
"""A silent neighbour is waited for this long (wall) before it is planned around as stale; the
companions obey the fault layer's link cuts (autopilot/swarm_bus.py, ``fault/link_cut``)."""
REENGAGE_KINDS = ("gps_loss", "mavlink_flood", "nan_setpoints", "kill_router")
"""After these end, the operator switches every aircraft still flying but not in GUIDED back."""


def merge_faults(scenario_path: str, faults_path: str | None, out: Path) -> Path:
    """The scenario with the faults file's ``[[faults]]`` appended, written to ``out``.

    Every process of the run reads the merged file, so the world sees the sensor faults.
    """
    text = Path(scenario_path).read_text()
    if faults_path:
        extra = Path(faults_path).read_text()
        other = [ln.strip() for ln in extra.splitlines()
                 if ln.strip().startswith("[") and ln.split("#")[0].strip() != "[[faults]]"]
        if other:
            raise ConfigError(f"{faults_path}: want only [[faults]] tables, got {other[0]}")
        text = text.rstrip("\n") + "\n\n# -- faults from " + faults_path + "\n" + extra
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(text)
    load(out)  # validated now, with errors naming the key, before anything starts
    return out


@dataclass
class ChaosLog:
    """What the fault layer did, in simulated seconds (as the GCS telemetry showed them)."""

    injected: list[dict[str, Any]] = field(default_factory=list)
    exits: list[dict[str, Any]] = field(default_factory=list)
    errors: list[str] = field(default_factory=list)
    operator: list[dict[str, Any]] = field(default_factory=list)
    """GUIDED re-engaged by the operator after a fault's cause cleared."""


class ChaosLauncher(Launcher):
    """:class:`~gcs.launcher.Launcher` plus a fault schedule; the run itself is unchanged."""

    def __init__(self, scenario_path: str, out_dir: Path, *, faults_path: str | None = None,
                 **kwargs: Any) -> None:
        merged = merge_faults(scenario_path, faults_path, out_dir / "scenario.toml")
        kwargs["extra_ap_params"] = {**CHAOS_AP_PARAMS, **(kwargs.get("extra_ap_params") or {})}
        super().__init__(str(merged), out_dir, **kwargs)
        self.chaos = ChaosLog()
        self._halt = threading.Event()

    def _start(self, name: str, argv: list[str]) -> Proc:
        if name.startswith("world"):
            argv = [*argv, "-p", "SIM_LINK_LOSS=1"]
        elif name.startswith("companion"):
            for k, v in CHAOS_CMP_PARAMS.items():
                argv = [*argv, "-p", f"{k}={v}"]
        return super()._start(name, argv)

    def _watch(self, worlds: list[subprocess.Popen[bytes]]) -> None:
        th = threading.Thread(target=self._schedule, name="chaos", daemon=True)
        th.start()
        try:
            super()._watch(worlds)
        finally:
            self._halt.set()
            th.join(10)

    def run(self) -> RunResult:
        res = super().run()
        res.summary["faults"] = fault_summary(res, self.sc.faults, self.chaos)
        (self.out / "summary.json").write_text(json.dumps(res.summary, indent=1, default=str))
        return res

    # -- the schedule, on its own thread -------------------------------------------------------
    def _schedule(self) -> None:
        from autopilot.mavlink.gcs_link import GcsLink

        try:
            gcs = GcsLink(("127.0.0.1", self.ports.gcs), timeout_s=0.5, retries=4).start()
        except OSError as exc:
            self.chaos.errors.append(str(exc))
            log.error("chaos: %s", exc)
            return
        todo = [f for f in self.sc.faults if f.kind not in WORLD_FAULT_KINDS]
        later: list[tuple[float, str, FaultSpec]] = [
            (f.time_s + f.duration_s + REENGAGE_AFTER_S, "reengage", f) for f in self.sc.faults
            if f.kind in REENGAGE_KINDS]
        threads: list[threading.Thread] = []
        try:
            while not self._halt.is_set():
                t = _sim_time(gcs)
                for f in [f for f in todo if t >= f.time_s]:
                    todo.remove(f)
                    threads += self._inject(f, t, gcs, later)
                for item in [x for x in later if t >= x[0]]:
                    later.remove(item)
                    self._after(item[1], item[2], t, gcs)
                self._note_exits(t)
                time.sleep(0.02)
        except Exception as exc:  # noqa: BLE001 - a fault-layer bug must not hang the run
            self.chaos.errors.append(repr(exc))
            log.exception("chaos: schedule failed")
        finally:
            self._halt.set()
            for th in threads:
                th.join(5)
            gcs.close()

    def _proc(self, name: str) -> Proc | None:
        live = [p for p in self.procs if p.name == name and p.popen.poll() is None]
        return live[-1] if live else None

    def _kill(self, name: str, t: float) -> bool:
        p = self._proc(name)
        if p is None:
            self.chaos.errors.append(f"{name}: not running at t = {t:.1f} s")
            return False
        p.popen.send_signal(signal.SIGKILL)
        p.popen.wait(10)
        log.warning("chaos: t = %.1f s: %s killed (SIGKILL)", t, name)
        return True

    def _inject(self, f: FaultSpec, t: float, gcs: Any,
                later: list[tuple[float, str, FaultSpec]]) -> list[threading.Thread]:
        i = f.aircraft
        ev: dict[str, Any] = {"kind": f.kind, "aircraft": i, "time_s": t,
                              "scheduled_s": f.time_s, "duration_s": f.duration_s}
        self.chaos.injected.append(ev)
        if f.kind in ("kill_companion", "kill_router", "kill_autopilot"):
            name = {"kill_companion": f"companion{i}", "kill_router": "router",
                    "kill_autopilot": f"autopilot{i}"}[f.kind]
            ev["process"] = name
            if self._kill(name, t) and f.duration_s > 0 and f.kind != "kill_autopilot":
                later.append((f.time_s + f.duration_s, "restart", f))
            return []
        if f.kind in ("mavlink_flood", "nan_setpoints"):
            rate = f.magnitude if f.magnitude > 0 else DEFAULT_FLOOD_HZ
            ev["rate_hz"] = rate
            th = threading.Thread(target=self._flood, args=(f, rate, gcs, ev), daemon=True)
            th.start()
            return [th]
        if f.kind == "link_cut":
            self._link_cut(f, True, t)
            ev["peer"] = f.peer
            later.append((f.time_s + f.duration_s, "restore", f))
            return []
        self.chaos.errors.append(f"{f.kind}: not implemented by the chaos layer")
        return []

    def _after(self, what: str, f: FaultSpec, t: float, gcs: Any) -> None:
        if what == "reengage":
            dead = {e["aircraft"] for e in self.chaos.injected if e["kind"] == "kill_autopilot"}
            for sysid, a in gcs.aircraft().items():
                if sysid - 1 in dead or a.mode == "GUIDED" or not a.armed:
                    continue
                r = gcs.set_mode(sysid, "GUIDED")
                self.chaos.operator.append({"aircraft": sysid - 1, "after": f.kind,
                                            "time_s": t, "was": a.mode, "result": r.result})
                log.warning("chaos: t = %.1f s: aircraft %d back to GUIDED after %s: %s", t,
                            sysid - 1, f.kind, r.result)
            return
        if what == "restore":
            self._link_cut(f, False, t)
            ev = next(e for e in self.chaos.injected if e["kind"] == "link_cut"
                      and e["aircraft"] == f.aircraft and "restored_s" not in e)
            ev["restored_s"] = t
            return
        name = {"kill_companion": f"companion{f.aircraft}", "kill_router": "router"}[f.kind]
        old = [p for p in self.procs if p.name == name][-1]
        ready = self.out / "ready" / name
        if ready.exists():
            ready.unlink()
        # The same command line (it already holds the chaos parameters).
        Launcher._start(self, name, [str(a) for a in old.popen.args])  # type: ignore[union-attr]
        log.warning("chaos: t = %.1f s: %s restarted", t, name)
        ev = next(e for e in self.chaos.injected if e.get("process") == name
                  and "restarted_s" not in e)
        ev["restarted_s"] = t
        if f.kind == "kill_companion":
            # On its own thread, so that the schedule goes on meanwhile.
            threading.Thread(target=self._guided_after_restart, args=(f, ready, gcs, ev),
                             daemon=True).start()

    def _link_cut(self, f: FaultSpec, cut: bool, t: float) -> None:
        """Both ends drop each other's plans and token (a Zenoh-level partition of the pair)."""
        from autopilot.swarm_bus import publish_link_cut

        publish_link_cut([f"tcp/127.0.0.1:{self.ports.router}"], self.swarm, f.aircraft, f.peer,
                         cut)
        log.warning("chaos: t = %.1f s: link %d-%d %s", t, f.aircraft, f.peer,
                    "cut" if cut else "restored")

    def _guided_after_restart(self, f: FaultSpec, ready: Path, gcs: Any,
                              ev: dict[str, Any]) -> None:
        """The operator re-engages GUIDED once the new companion is up, as after any
        setpoint-loss failsafe (PX4 and ArduPilot never leave a failsafe mode by themselves)."""
        deadline = time.monotonic() + 30.0
        while not ready.exists() and time.monotonic() < deadline and not self._halt.is_set():
            time.sleep(0.05)
        r = gcs.set_mode(f.aircraft + 1, "GUIDED")
        ev["guided_request_s"] = _sim_time(gcs)
        ev["guided_request"] = r.result
        log.warning("chaos: GUIDED for aircraft %d after the restart: %s", f.aircraft, r.result)

    def _flood(self, f: FaultSpec, rate_hz: float, gcs: Any, ev: dict[str, Any]) -> None:
        from autopilot.mavlink.faults import NanSetpoints, malformed_frames

        rng = random.Random(f.aircraft * 7919 + int(f.time_s))
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sent = 0
        errors = 0
        if f.kind == "mavlink_flood":
            a = gcs.aircraft().get(f.aircraft + 1)
            target = a.addr if a is not None else None
        else:
            target = ("127.0.0.1", self.ports.companion_base(self.sc.n) + f.aircraft)
        nan = NanSetpoints(f.aircraft)
        ev["target"] = f"{target[0]}:{target[1]}" if target else None
        batch_s = 0.01
        n = max(1, round(rate_hz * batch_s))
        # Made once: the sender must keep up with the rate on a busy machine.
        pool = malformed_frames(rng, 20 * n) if f.kind == "mavlink_flood" else []
        k = 0
        t0 = time.monotonic()
        try:
            while target is not None and not self._halt.is_set():
                t_sim = _sim_time(gcs)
                if t_sim >= f.time_s + f.duration_s:
                    break
                if f.kind == "mavlink_flood":
                    frames = pool[k:k + n]
                    k = (k + n) % len(pool)
                else:
                    frames = [nan.frame(int(t_sim * 1000))] * n
                for b in frames:
                    try:
                        sock.sendto(b, target)
                        sent += 1
                    except OSError:
                        errors += 1
                # Paced on the wall clock: the rate is per wall second, as an attacker's is.
                ahead = t0 + sent / rate_hz - time.monotonic()
                if ahead > 0:
                    time.sleep(ahead)
        finally:
            sock.close()
            wall = time.monotonic() - t0
            ev.update(frames_sent=sent, send_errors=errors, wall_s=wall,
                      rate_achieved_hz=sent / wall if wall > 0 else 0.0, ended_s=_sim_time(gcs))

    def _note_exits(self, t: float) -> None:
        seen = {(e["process"], e["pid"]) for e in self.chaos.exits}
        for p in self.procs:
            rc = p.popen.poll()
            if (rc is not None and (p.name, p.popen.pid) not in seen
                    and not p.name.startswith("world")):
                self.chaos.exits.append({"process": p.name, "pid": p.popen.pid,
                                         "returncode": rc, "time_s": t})


def _sim_time(gcs: Any) -> float:
    """The newest simulated time any aircraft's telemetry shows (its own clock)."""
    ts = [a.time_boot_s for a in gcs.aircraft().values() if math.isfinite(a.time_boot_s)]
    return max(ts, default=0.0)


# -- the faults section of summary.json ------------------------------------------------------------
def _modes(mcap: Path) -> dict[int, list[tuple[float, str]]]:
    """Each autopilot's mode changes, (simulated s, name), from its recorded heartbeats."""
    from gcs.recorder import read_messages

    out: dict[int, list[tuple[float, str]]] = {}
    for _, ch, m in read_messages(mcap):
        if not ch.topic.endswith("/heartbeat"):
            continue
        body = json.loads(m.data)
        if body.get("compid") != 1:
            continue
        lst = out.setdefault(int(body["uav_id"]), [])
        if not lst or lst[-1][1] != body["mode"]:
            lst.append((m.log_time / 1e9, str(body["mode"])))
    return out


def _texts(mcap: Path) -> dict[int, list[tuple[float, str]]]:
    """Each aircraft's STATUSTEXTs (simulated s, text), chunks of one message joined."""
    from gcs.recorder import read_messages

    out: dict[int, list[tuple[float, str]]] = {}
    for _, ch, m in read_messages(mcap):
        if not (ch.topic.startswith("/uav") and ch.topic.endswith("/statustext")):
            continue
        uav = int(ch.topic[4:].split("/", 1)[0])
        text = str(json.loads(m.data).get("message", ""))
        lst = out.setdefault(uav, [])
        # A text longer than one STATUSTEXT arrives in chunks at the same time: join them.
        if lst and lst[-1][0] == m.log_time / 1e9 and len(lst[-1][1]) >= 49:
            lst[-1] = (lst[-1][0], lst[-1][1] + text)
        else:
            lst.append((m.log_time / 1e9, text))
    return out


def _times(mcap: Path, suffixes: tuple[str, ...]) -> dict[int, np.ndarray]:
    """Simulated times of the recorded messages of some per-aircraft channels, per aircraft
    (``/pose``, ``/location``: the autopilot's output rate; ``/dmpc``: what came over Zenoh)."""
    from gcs.recorder import read_messages

    ts: dict[int, list[float]] = {}
    for _, ch, m in read_messages(mcap):
        if ch.topic.startswith("/uav") and ch.topic.endswith(suffixes):
            ts.setdefault(int(ch.topic[4:].split("/", 1)[0]), []).append(m.log_time / 1e9)
    return {u: np.sort(np.array(v)) for u, v in ts.items()}


def _rate_ratio(times: np.ndarray | None, t0: float, t1: float) -> float | None:
    """Frames per simulated second in [t0, t1) over the same in the as long window before."""
    if times is None or t1 <= t0:
        return None
    n_in = int(((times >= t0) & (times < t1)).sum())
    n_before = int(((times >= 2 * t0 - t1) & (times < t0)).sum())
    return n_in / n_before if n_before else None


def _first(modes: list[tuple[float, str]], name: str, after_s: float) -> float | None:
    return next((t for t, m in modes if m == name and t >= after_s), None)


def fault_summary(res: RunResult, faults: tuple[FaultSpec, ...], chaos: ChaosLog
                  ) -> dict[str, Any]:
    """Per fault: when, failsafe latency, separation during it, recovery; and every exit."""
    from gcs.report import _at, compute, load_recording

    sc = load(res.out_dir / "scenario.toml")
    rec = load_recording(res.mcap, sc)
    _, series = compute(rec, sc)
    modes = _modes(res.mcap)
    texts = _texts(res.mcap)
    rates = _times(res.mcap, ("/pose", "/location"))
    bus = _times(res.mcap, ("/dmpc",))
    summary: dict[str, Any] = dict(res.summary)
    radius = {int(k): float(v) for k, v in summary.get("uav_radius_m", {}).items()}
    world: dict[str, Any] = dict(res.world_report)
    fs_offb = float(sc.params.get("autopilot", {}).get("FS_OFFB_LOSS_T", 1.0))
    tau = float(sc.params.get("companion", {}).get("DMPC_TAU", _default("DMPC_TAU")))

    def min_sep(t0: float, t1: float, uav: int | None) -> dict[str, Any]:
        best: float | None = None
        pair = None
        uavs = sorted(rec.truth)
        for a_i, a in enumerate(uavs):
            for b in uavs[a_i + 1:]:
                if uav is not None and uav not in (a, b):
                    continue
                lo = max(t0, float(rec.truth[a].t[0]), float(rec.truth[b].t[0]))
                hi = min(t1, float(rec.truth[a].t[-1]), float(rec.truth[b].t[-1]))
                if hi <= lo:
                    continue
                tt = np.linspace(lo, hi, max(2, int((hi - lo) * 10)))
                d = np.linalg.norm(_at(rec.truth[a], tt) - _at(rec.truth[b], tt), axis=1)
                sep = float((d - radius.get(a, 0.0) - radius.get(b, 0.0)).min())
                if best is None or sep < best:
                    best, pair = sep, [a, b]
        return {"min_separation_m": best, "pair": pair,
                "violation": best is not None and best < 0}

    end = float(summary.get("sim_time_s") or 0.0)
    out: list[dict[str, Any]] = []
    injected = {(e["kind"], e["aircraft"], e["scheduled_s"]): e for e in chaos.injected}
    world_log = world.get("faults", []) if isinstance(world, dict) else []
    for f in faults:
        item: dict[str, Any] = {"kind": f.kind, "aircraft": f.aircraft,
                                "scheduled_s": f.time_s, "duration_s": f.duration_s}
        ev = injected.get((f.kind, f.aircraft, f.time_s))
        if f.kind in WORLD_FAULT_KINDS:
            starts = [e for e in world_log if e["kind"] == f.kind and e["aircraft"] == f.aircraft
                      and e["event"] == "start" and abs(e["time_s"] - f.time_s) < 1.0]
            item["injected"] = bool(starts)
            t0 = float(starts[0]["time_s"]) if starts else f.time_s
        else:
            item["injected"] = ev is not None
            t0 = float(ev["time_s"]) if ev is not None else f.time_s
            if ev is not None:
                item.update({k: v for k, v in ev.items() if k not in item})
        item["start_s"] = t0
        t_end = t0 + f.duration_s if f.duration_s > 0 else end
        m = modes.get(f.aircraft, [])
        item["modes"] = [[round(t, 2), name] for t, name in m if t0 - 1.0 <= t <= t_end + SETTLE_S]
        if f.kind in ("mavlink_flood", "nan_setpoints"):
            item["output_rate_ratio"] = {
                str(u): _rate_ratio(rates.get(u), t0, t_end) for u in sorted(rates)}
            item["failsafes"] = [[round(t, 2), x] for t, x in texts.get(f.aircraft, [])
                                 if t0 <= t <= t_end + 2.0 and "->" in x]
        if f.kind == "kill_companion":
            why = next(((t, x) for t, x in texts.get(f.aircraft, [])
                        if t >= t0 - 0.5 and "-> LOITER" in x), None)
            item["failsafe_s"] = None if why is None else why[0] - t0
            item["failsafe_limit_s"] = fs_offb + tau
            item["failsafe_text"] = why[1] if why else None
            lost = re.search(r"lost for ([0-9.]+) s", why[1]) if why else None
            item["setpoint_lost_s"] = float(lost.group(1)) if lost else None
            item["setpoint_lost_limit_s"] = fs_offb
            restarted = item.get("restarted_s")
            t_g = _first(m, "GUIDED", float(restarted)) if restarted is not None else None
            item["guided_again_s"] = t_g
            item["rejoined_s"] = _rejoin(series, sc, f.aircraft, t_g)
        if f.kind in ("mavlink_flood", "nan_setpoints") and ev is not None and ev.get("wall_s"):
            # The wall-clock pace during the flood against the whole run's (lockstep: how much
            # the flood slowed every control loop in real time).
            span = float(ev.get("ended_s", t0)) - t0
            rtf = summary.get("real_time_factor")
            item["pace_ratio"] = (span / float(ev["wall_s"]) / float(rtf)
                                  if rtf and span > 0 else None)
        if f.kind == "kill_router" and item.get("restarted_s") is not None:
            gaps = {}
            for u, tt in sorted(bus.items()):
                before = tt[tt < t0]
                after = tt[tt > float(item["restarted_s"])]
                gaps[str(u)] = (float(after[0] - before[-1]) if before.size and after.size
                                else None)
            # Simulated time between the last DMPC status the recorder got over Zenoh before the
            # kill and the first after the restart (the recorder is a Zenoh client too).
            item["bus_gap_s"] = gaps
        if f.kind == "gps_loss":
            why = next(((t, x) for t, x in texts.get(f.aircraft, [])
                        if t >= t0 and "-> LOITER" in x), None)
            item["failsafe_s"] = None if why is None else why[0] - t0
            item["failsafe_text"] = why[1] if why else None
            item["failsafe_limit_s"] = float(sc.params.get("autopilot", {}).get("FS_GPS_T", 10.0))
            t_g = _first(m, "GUIDED", t_end)
            item["guided_again_s"] = t_g
            item["rejoined_s"] = _rejoin(series, sc, f.aircraft, t_g)
        if f.kind == "kill_autopilot":
            lost = world.get("lost_links", {}) if isinstance(world, dict) else {}
            rep = lost.get(str(f.aircraft)) or lost.get(f.aircraft)
            item["world_lost_link"] = rep
            item["world_report_latency_s"] = (None if rep is None
                                              else float(rep["time_s"]) - t0)
        item["during"] = min_sep(t0, min(end, t_end + SETTLE_S), None)
        item["to_faulted_aircraft"] = (min_sep(t0, end, f.aircraft)
                                       if f.kind.startswith("kill_") and f.kind != "kill_router"
                                       else None)
        out.append(item)
    # Obstacle clearance of the aircraft under control: an aircraft whose autopilot was killed
    # is flown on by the world on its last actuator commands, and where it drifts after that is
    # nobody's guidance (its violations are given apart, in its kill_autopilot item).
    dead = {int(i["aircraft"]): float(i["start_s"]) for i in out
            if i["kind"] == "kill_autopilot" and i["injected"]}
    controlled = 0
    uncontrolled: dict[int, int] = {}
    for (u, _ob), (tt, dist, r_u) in series["obstacle"].items():
        bad = np.asarray(dist, float) - float(r_u) < 0
        late = np.asarray(tt, float) >= dead.get(int(u), math.inf)
        controlled += int((bad & ~late).sum())
        uncontrolled[int(u)] = uncontrolled.get(int(u), 0) + int((bad & late).sum())
    for i in out:
        if i["kind"] == "kill_autopilot":
            i["obstacle_violations_after_kill"] = uncontrolled.get(int(i["aircraft"]), 0)
    injected_kills = {e["process"] for e in chaos.injected if "process" in e}
    # A crash: any exit but the injected SIGKILLs and the clean exits at the end of the run.
    crashes = [e for e in chaos.exits if e["returncode"] != 0
               and not (e["process"] in injected_kills and e["returncode"] == -signal.SIGKILL)]
    final_rc = {k: v for k, v in res.returncodes.items()}
    unexpected_rc = {k: v for k, v in final_rc.items() if v not in (0, None)
                     and not (k in injected_kills and v == -signal.SIGKILL)
                     and k not in {e["process"] for e in crashes}}
    stats_path = res.out_dir / "run.mcap.stats.json"
    stats = json.loads(stats_path.read_text()) if stats_path.exists() else {}
    raw = stats.get("messages", {}).get("/mavlink/raw")
    return {
        "faults": out,
        "obstacle_violations_controlled": controlled,
        "process_exits": chaos.exits,
        "crashes": len(crashes) + len(unexpected_rc),
        "crashed": crashes + [{"process": k, "returncode": v} for k, v in unexpected_rc.items()],
        "returncodes": final_rc,
        "chaos_errors": chaos.errors,
        "operator": chaos.operator,
        "mcap_frames_received": stats.get("frames"),
        "mcap_frames_written": raw,
        "mcap_lost_messages": (None if raw is None or stats.get("frames") is None
                               else int(stats["frames"]) - int(raw)),
        "recorder_kernel_drops": stats.get("kernel_drops"),
        "world_lost_links": world.get("lost_links", {}) if isinstance(world, dict) else {},
        "world_faults": world_log,
        "autopilots": _autopilot_reports(res.out_dir, len(rec.truth)),
    }


def _default(name: str) -> float:
    from autopilot.params import process_tables

    for table in process_tables():
        for prm in table:
            if prm.name == name:
                return float(prm.default)
    raise KeyError(name)


def _rejoin(series: dict[str, Any], sc: Any, uav: int, after_s: float | None) -> float | None:
    """First time after ``after_s`` that follower ``uav`` is within 10 % of l of its slot."""
    if after_s is None:
        return None
    slot = sc.formation.slot(uav)
    f = series.get("formation", {}).get(uav)
    if slot is None or f is None:
        return None
    t, e = np.asarray(f[0], float), np.asarray(f[1], float)
    ok = (t >= after_s) & (e <= 0.10 * slot.l_m)
    return float(t[ok][0]) if ok.any() else None


def _autopilot_reports(out: Path, n: int) -> dict[str, Any]:
    rep: dict[str, Any] = {}
    for i in range(n):
        p = out / f"autopilot{i}.json"
        try:
            d = json.loads(p.read_text())
        except (OSError, ValueError):
            rep[str(i)] = None
            continue
        rep[str(i)] = {k: d.get(k) for k in ("sensor_steps", "inner_ticks", "companion_timeouts",
                                            "mavlink_frames_in", "mavlink_bad_frames",
                                            "setpoints_rejected", "mode")}
    return rep
