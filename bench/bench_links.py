"""Links: Zenoh position latency through a router, and MAVLink setpoint-to-actuator latency.

Zenoh: N aircraft (one Zenoh client session each, in ``WORKERS`` processes so N processes do not
swamp two cores) each publish a NeighbourPlan (its wire form, through the adapter's PlanPublisher:
SwarmBus's own publisher declaration) once per outer step (1/tau; tau = DMPC_TAU = 1 s, so real
time) through one ``aeroswarm router`` process on loopback, and each receives every other's;
latency is from just before ``put`` to the receiver's callback (bench/links_zenoh_worker.py). Also
at ten times the outer-loop rate (a swarm run at 10x real time) up to 50 aircraft: at 100, the
99,000 Python callbacks a second in two harness processes are the limit, not Zenoh. The cost of
decoding one plan (``wire.decode``), which every companion pays N - 1 times per outer step, is
measured beside.

MAVLink: one world (sim.world, one airframe) in this process, one ``aeroswarm autopilot`` process
in GUIDED, and a companion process (bench/links_companion.py, a real CompanionLink) that answers
each LOCAL_POSITION_NED with SET_POSITION_TARGET_LOCAL_NED at once. The latency is from just
before the companion's send to the world's receiving the autopilot's HIL_ACTUATOR_CONTROLS for
that step (the autopilot holds that step's answer until the setpoint is in: lockstep), over real
UDP and TCP.
"""

from __future__ import annotations

import json
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import autopilot  # noqa: F401 - before numpy: one BLAS thread (autopilot/__init__.py)

# isort: split
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
HERE = Path(__file__).parent
sys.path.insert(0, str(ROOT))

from gcs.launcher import _cpu_s  # noqa: E402

WORKERS = 2
PORT_OFFSET = 800
"""Ports of this suite: 7447+800.. (routers), 4560+950 (HIL), 14540+950 (companion link)."""


def _cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "autopilot.cli", *args]


def _pct(a: np.ndarray) -> dict[str, float]:
    if a.size == 0:
        return {"samples": 0, "p50_ms": float("nan"), "p99_ms": float("nan"),
                "max_ms": float("nan")}
    p50, p99 = np.percentile(a, [50, 99])
    return {"samples": int(a.size), "p50_ms": float(p50) * 1e3, "p99_ms": float(p99) * 1e3,
            "max_ms": float(a.max()) * 1e3}


def _wait_listening(port: int, proc: subprocess.Popen[bytes], timeout_s: float = 30.0) -> None:
    """Until something accepts TCP on loopback ``port`` (the router is up)."""
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            socket.create_connection(("127.0.0.1", port), timeout=0.5).close()
            return
        except OSError:
            if proc.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(f"the router on port {port} did not come up") from None
            time.sleep(0.05)


def zenoh_latency(n: int, period_s: float, duration_s: float, port: int,
                  keep_samples: bool = False) -> dict[str, Any]:
    """p50/p99 of n aircraft publishing every ``period_s`` through a router for ``duration_s``
    (``keep_samples``: the latencies themselves too, ``lat_s``)."""
    router_ep = f"tcp/127.0.0.1:{port}"
    with tempfile.TemporaryDirectory() as tmp:
        router = subprocess.Popen(_cli("--log-level", "WARNING", "router", "--listen", router_ep))
        workers: list[subprocess.Popen[bytes]] = []
        try:
            _wait_listening(port, router)
            start = time.monotonic() + 4.0 + 0.05 * n
            per = -(-n // WORKERS)
            shares = [(w * per, min(per, n - w * per)) for w in range(WORKERS)
                      if n - w * per > 0]
            outs = [str(Path(tmp) / f"w{w}") for w in range(len(shares))]
            for (first, count), out in zip(shares, outs, strict=True):
                workers.append(subprocess.Popen(
                    [sys.executable, str(HERE / "links_zenoh_worker.py"), router_ep, f"bench{n}",
                     str(first), str(count), str(n), str(period_s), str(start),
                     str(duration_s), out, *(o + ".ready" for o in outs)]))
            cpu0 = None
            while time.monotonic() < start:
                time.sleep(0.05)
            cpu0 = _cpu_s(router.pid)
            for p in workers:
                p.wait(duration_s + 60)
            cpu1 = _cpu_s(router.pid)
        finally:
            for p in workers:
                if p.poll() is None:
                    p.kill()
                    p.wait()
            router.terminate()
            router.wait(10)
        lat = np.concatenate([np.load(o + ".npy") for o in outs])
        counts = [json.loads(Path(o + ".json").read_text()) for o in outs]
    # Every neighbour's plan sent after the first period, to each of the n - 1 others.
    expected = (n - 1) * sum(int(c["counted"]) for c in counts)
    res: dict[str, Any] = {"aircraft": n, "rate_hz": 1.0 / period_s, "duration_s": duration_s,
           "expected": expected, "lost": expected - int(lat.size),
           "all_connected": all(c["all_seen"] for c in counts), **_pct(lat)}
    if cpu0 is not None and cpu1 is not None:
        res["router_cpu_pct"] = 100.0 * (cpu1 - cpu0) / duration_s
    if keep_samples:
        res["lat_s"] = lat
    return res


def zenoh_rounds(n: int, period_s: float, duration_s: float, port: int,
                 rounds: int) -> dict[str, Any]:
    """:func:`zenoh_latency` ``rounds`` times, each with a router and workers of its own: the
    percentiles over every round's samples together, and each round's p99 (the spread the
    machine adds: one 30 s round at 100 aircraft gave 3.7 to 5.3 ms, session 7)."""
    rs = [zenoh_latency(n, period_s, duration_s, port + 10 * k, keep_samples=True)
          for k in range(rounds)]
    pooled = np.concatenate([r.pop("lat_s") for r in rs])
    out = dict(rs[0])
    out.update(_pct(pooled), expected=sum(int(r["expected"]) for r in rs),
               lost=sum(int(r["lost"]) for r in rs), rounds=rounds,
               all_connected=all(bool(r["all_connected"]) for r in rs),
               round_p99_ms=[float(r["p99_ms"]) for r in rs],
               duration_s=duration_s * rounds)
    cpus = [float(r["router_cpu_pct"]) for r in rs if "router_cpu_pct" in r]
    if cpus:
        out["router_cpu_pct"] = float(np.mean(cpus))
    return out


def mavlink_latency(sim_s: float, interval_us: int = 100_000) -> dict[str, Any]:
    """Setpoint-to-actuator latency of one autopilot process in lockstep, ``sim_s`` flown."""
    from autopilot.geo import GeoOrigin
    from autopilot.params import ParamStore
    from sim.airframe import InitialCondition
    from sim.world import PARAMS, World, WorldConfig

    hil, cmp_port = 4560 + PORT_OFFSET + 150, 14540 + PORT_OFFSET + 150
    with tempfile.TemporaryDirectory() as tmp:
        ready = Path(tmp) / "ap.ready"
        ap = subprocess.Popen(_cli("--log-level", "WARNING", "autopilot", "--instance", "0",
                                   "--sim-base-port", str(hil),
                                   "--companion-bind", f"127.0.0.1:{cmp_port}",
                                   "--gcs", f"127.0.0.1:{14550 + PORT_OFFSET + 150}",
                                   "--ready-file", str(ready), "-p", "AP_SITL_GUIDED_S=2"))
        cmp_out = str(Path(tmp) / "companion.json")
        comp = subprocess.Popen([sys.executable, str(HERE / "links_companion.py"),
                                 f"127.0.0.1:{cmp_port}", str(interval_us), cmp_out])
        replied: dict[int, float] = {}
        try:
            deadline = time.monotonic() + 60
            while not (ready.exists() and Path(cmp_out + ".ready").exists()):
                if time.monotonic() > deadline or ap.poll() is not None:
                    raise RuntimeError("autopilot or companion did not come up")
                time.sleep(0.05)
            time.sleep(1.0)  # the companion's stream request applied before step 0
            world = World(WorldConfig(GeoOrigin(41.1, 14.2, 50.0),
                                      [InitialCondition((0.0, 0.0, -300.0), 0.0, 30.0)],
                                      base_port=hil, params=ParamStore(PARAMS)))
            inner = world._await_replies

            def timed(now_us: int) -> None:
                inner(now_us)
                replied[now_us // 1000] = time.monotonic()  # the step's answer is in

            world._await_replies = timed  # type: ignore[method-assign]
            try:
                world.run(sim_s)
            finally:
                world.close()
            ap.wait(20)
        finally:
            comp.terminate()
            comp.wait(10)
            if ap.poll() is None:
                ap.kill()
                ap.wait()
        sent = json.loads(Path(cmp_out).read_text())
    # Only states after GUIDED (2 s) and a settled start: the setpoint is what flies.
    lat = np.asarray([replied[t_us // 1000] - t0 for t_us, t0 in sent
                      if t_us >= 3_000_000 and t_us // 1000 in replied])
    return {"sim_s": sim_s, "setpoint_interval_ms": interval_us / 1000,
            "setpoints": len(sent), **_pct(lat)}


def decode_us(repeats: int = 2000) -> float:
    """Median microseconds of one ``wire.decode`` of a NeighbourPlan (batches of 100)."""
    from autopilot.msg import wire
    from autopilot.msg.dmpc import NeighbourPlan

    b = wire.encode(NeighbourPlan(1, 1.0, (100.0, 0.0), (30.0, 0.0), (600.0, 0.0), 19.0,
                                  (30.0, 0.0), 12.0, 1.6))
    per = []
    for _ in range(repeats // 100):
        t = time.process_time()
        for _ in range(100):
            wire.decode(NeighbourPlan, b)
        per.append((time.process_time() - t) / 100 * 1e6)
    return float(np.median(per))


class _Payload:
    __slots__ = ("data",)

    def __init__(self, data: bytes) -> None:
        self.data = data

    def to_bytes(self) -> bytes:
        return self.data


class _Sample:
    """What SwarmBus._take reads of a Zenoh sample (its payload and key)."""

    __slots__ = ("key_expr", "payload")

    def __init__(self, key: str, data: bytes) -> None:
        self.key_expr = key
        self.payload = _Payload(data)


def on_plan_us(n: int = 100, steps: int = 300, port: int = 7447 + PORT_OFFSET + 20) -> float:
    """CPU microseconds of one ``SwarmBus._take`` (decode, history), called directly, as
    ``SwarmBus.poll`` does (one lock for all the samples it finds).

    ``steps`` outer steps of n - 1 neighbours' plans, each step's in the same order; the bus
    (aircraft 0) is a peer session listening on loopback ``port``, connected to nothing.
    """
    from autopilot.msg import wire
    from autopilot.msg.dmpc import NeighbourPlan
    from autopilot.swarm_bus import SwarmBus, plan_key

    bus = SwarmBus("onplan", 0, mode="peer", connect=(), listen=(f"tcp/127.0.0.1:{port}",))
    try:
        samples = [_Sample(plan_key("onplan", i), wire.encode(NeighbourPlan(
            i, float(k), (i * 100.0, 0.0), (30.0, 0.0), (i * 100.0 + 600.0, 0.0), k + 19.0,
            (30.0, 0.0), 12.0, 1.6))) for k in range(1, steps + 1) for i in range(1, n)]
        take = bus._take
        t = time.process_time()
        with bus._lock:
            for s in samples:
                take(s)
        cpu = time.process_time() - t
    finally:
        bus.close()
    return cpu / len(samples) * 1e6


def receive_cpu(n: int, rate_hz: float, duration_s: float, port: int) -> dict[str, Any]:
    """CPU per plan a SwarmBus (aircraft 0, in this process) spends receiving n - 1 neighbours'.

    The neighbours (one process, bench/links_zenoh_worker.py ``--burst``) publish each step's
    plans together through a router, as in lockstep, ``rate_hz`` steps a second; a thread here
    waits for each step's plans (all n - 1 of them) and takes the neighbours as the companion does
    (``wait_for_plans``, ``neighbours(not_after_s)``). The process CPU time (every thread, Zenoh's
    included) over the steps after the first second, per plan received; and the lockstep's
    gather time: from the step's publication to the last of its n - 1 plans in (p50/p99 ms).
    """
    import threading

    from autopilot.swarm_bus import SwarmBus

    router_ep = f"tcp/127.0.0.1:{port}"
    steps = int(duration_s * rate_hz)
    router = subprocess.Popen(_cli("--log-level", "WARNING", "router", "--listen", router_ep))
    pubs = None
    try:
        _wait_listening(port, router)
        bus = SwarmBus("recv", 0, connect=[router_ep])
        start = time.monotonic() + 3.0 + 0.03 * n
        pubs = subprocess.Popen([sys.executable, str(HERE / "links_zenoh_worker.py"), "--burst",
                                 router_ep, "recv", str(n), str(rate_hz), str(start),
                                 str(steps)])
        skip = max(1, int(rate_hz))  # the first second's steps: routes settling
        marks: dict[int, tuple[float, int]] = {}
        others = range(1, n)
        gather: list[float] = []
        timeouts = 0

        def companion() -> None:
            nonlocal timeouts
            for k in range(1, steps + 1):
                if k == skip + 1:  # every step from here is counted (its plans arrive later)
                    marks[0] = (time.process_time(), bus.stats.received)
                # The companion's kind of predicate (the publishers hold no liveliness
                # token); the first step waits out the publishers' start.
                # The first neighbour not heard yet, from where the last check stopped, as the
                # companion's pending stack does.
                idx = [0]

                def ready(p: dict[int, Any], live: set[int], k: int = k,
                          idx: list[int] = idx) -> bool | int:
                    while idx[0] < len(others):
                        u = others[idx[0]]
                        if u not in p or p[u].time_s < k:
                            return u
                        idx[0] += 1
                    return True

                if not bus.wait_for_plans(float(k), 5.0 if k > 1 else 60.0, ready):
                    timeouts += 1
                elif k > skip:
                    gather.append(time.monotonic() - (start + k / rate_hz))
                bus.neighbours(not_after_s=k + 1 - 1e-6)
            marks[1] = (time.process_time(), bus.stats.received)

        th = threading.Thread(target=companion)
        try:
            th.start()
            th.join(duration_s + 120)
        finally:
            bus.close()
        pubs.wait(30)
    finally:
        if pubs is not None and pubs.poll() is None:
            pubs.kill()
            pubs.wait()
        router.terminate()
        router.wait(10)
    (c0, r0), (c1, r1) = marks[0], marks[1]
    return {"aircraft": n, "rate_hz": rate_hz, "plans": r1 - r0, "timeouts": timeouts,
            "cpu_us_per_plan": (c1 - c0) / max(1, r1 - r0) * 1e6,
            "cpu_ms_per_step": (c1 - c0) / max(1, steps - skip) * 1e3,
            "gather": _pct(np.asarray(gather))}


def run(quick: bool = False) -> dict[str, Any]:
    dur = 10.0 if quick else 30.0
    zen = []
    for k, n in enumerate((10, 50)):
        for period in (1.0, 0.1):
            zen.append(zenoh_latency(n, period, dur, 7447 + PORT_OFFSET + 2 * k
                                     + (period < 1.0)))
    # The target case in rounds: its p99 moves by a third from one run to the next here.
    zen.append(zenoh_rounds(100, 1.0, dur, 7447 + PORT_OFFSET + 4, 1 if quick else 3))
    return {"zenoh": zen, "mavlink": mavlink_latency(20.0 if quick else 60.0),
            "workers": WORKERS, "decode_us": decode_us()}


def markdown(res: dict[str, Any], prev: dict[str, Any] | None) -> str:
    from report import pair

    def prev_row(n: int, rate: float) -> dict[str, Any] | None:
        for r in (prev or {}).get("zenoh", []):
            if r["aircraft"] == n and abs(r["rate_hz"] - rate) < 1e-9:
                return r
        return None

    lines = ["## Links", "",
             "Zenoh: N aircraft, each its own Zenoh client session, publish a `NeighbourPlan` "
             f"once per outer step through one `aeroswarm router` on loopback ({res['workers']} "
             "worker processes hold the sessions), and every aircraft receives every other's "
             "(N(N-1) deliveries per step), as the companions do. Latency: from just before "
             "`put` to the receiver's callback. 1 Hz is the outer-loop rate in real time "
             "(DMPC_TAU = 1 s); 10 Hz is a swarm run at 10x real time (up to 50 aircraft: at "
             "100 the harness's Python callbacks, 99,000 a second in two processes, are the "
             "limit). Lost: plans sent and never received. Target: p99 under 5 ms at 100 "
             "aircraft.", "",
             "| aircraft | rate (Hz) | samples | lost | p50 (ms) | p99 (ms) | max (ms) "
             "| router CPU (%) |",
             "| ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |"]
    for r in res["zenoh"]:
        p = prev_row(r["aircraft"], r["rate_hz"])
        lines.append(
            f"| {r['aircraft']} | {r['rate_hz']:g} | {r['samples']} | {r['lost']} "
            f"| {pair(p['p50_ms'] if p else None, r['p50_ms'], '{:.2f}')} "
            f"| {pair(p['p99_ms'] if p else None, r['p99_ms'], '{:.2f}')} | {r['max_ms']:.1f} "
            f"| {r.get('router_cpu_pct', float('nan')):.1f} |")
    for r in res["zenoh"]:
        if "round_p99_ms" in r:
            lines += ["", f"{r['aircraft']} aircraft: {r['rounds']} rounds of "
                      f"{r['duration_s'] / r['rounds']:.0f} s, each with its own router and "
                      "workers; the row pools their samples, the rounds' p99 were "
                      + ", ".join(f"{v:.2f}" for v in r["round_p99_ms"]) + " ms."]
    if "decode_us" in res:
        d = res["decode_us"]
        lines += ["", f"Decoding one plan (`wire.decode`, JSON to the frozen dataclass) costs "
                  f"{d:.0f} us of CPU: a companion of a 100-aircraft swarm spends "
                  f"{99 * d / 1e3:.2f} ms per outer step on its neighbours' plans, on top of "
                  "the transport above."]
    m = res["mavlink"]
    pm = (prev or {}).get("mavlink")
    lines += ["", "MAVLink setpoint to actuator: one `aeroswarm autopilot` process in GUIDED, "
              "in lockstep with the world (this process) over TCP and with a companion "
              "(`bench/links_companion.py`, a real `CompanionLink`) over UDP that answers each "
              f"LOCAL_POSITION_NED (every {m['setpoint_interval_ms']:g} ms of simulated time) "
              "at once. Latency: from just before the companion sends "
              "SET_POSITION_TARGET_LOCAL_NED to the world holding the autopilot's "
              "HIL_ACTUATOR_CONTROLS of that step (computed with that setpoint).", "",
              "| samples | p50 (ms) | p99 (ms) | max (ms) |", "| ---: | ---: | ---: | ---: |",
              f"| {m['samples']} | {pair(pm['p50_ms'] if pm else None, m['p50_ms'], '{:.3f}')} "
              f"| {pair(pm['p99_ms'] if pm else None, m['p99_ms'], '{:.3f}')} "
              f"| {m['max_ms']:.2f} |"]
    return "\n".join(lines)


def main(argv: list[str]) -> int:
    """``bench_links.py [--quick]``: the whole suite, as bench/run.py runs it; ``--zenoh-only``
    runs just the Zenoh latency at chosen sizes (A/B runs of the Zenoh adapter)."""
    import argparse

    ap = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    ap.add_argument("--quick", action="store_true", help="shorter runs (a smoke test)")
    ap.add_argument("--zenoh-only", action="store_true", help="only the Zenoh latency")
    ap.add_argument("--receive", action="store_true",
                    help="only the CPU a SwarmBus spends per plan received (--sizes, --rate-hz, "
                    "--duration, --port), and SwarmBus._take's alone")
    ap.add_argument("--sizes", default="10,50,100", help="aircraft counts (--zenoh-only)")
    ap.add_argument("--rate-hz", type=float, default=1.0, help="publish rate (--zenoh-only)")
    ap.add_argument("--duration", type=float, default=30.0, help="seconds per size")
    ap.add_argument("--port", type=int, default=7447 + PORT_OFFSET,
                    help="first router port; one per size (--zenoh-only)")
    args = ap.parse_args(argv)
    if args.receive:
        res: dict[str, Any] = {"on_plan_us": on_plan_us(port=args.port + 50), "receive": [
            receive_cpu(int(s), args.rate_hz, args.duration, args.port + k)
            for k, s in enumerate(args.sizes.split(","))]}
        print(json.dumps(res, indent=1))
        return 0
    if not args.zenoh_only:
        print(json.dumps(run(args.quick), indent=1))
        return 0
    out = [zenoh_latency(n, 1.0 / args.rate_hz, args.duration, args.port + k)
           for k, n in enumerate(int(s) for s in args.sizes.split(","))]
    print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
