"""One process of the Zenoh latency benchmark: ``count`` aircraft, each its own Zenoh session.

Each aircraft publishes through :class:`~autopilot.swarm_bus.PlanPublisher`, the same publisher
declaration (and options) as ``SwarmBus.publish``, and receives through a KeySubscriber.

Every aircraft publishes a real NeighbourPlan (its JSON wire form, ~220 bytes) once per
``period_s`` (the outer-loop rate 1/tau), phase-shifted so the swarm's N publications spread evenly
over the period, as companions in lockstep do; its ``time_s`` carries the CLOCK_MONOTONIC send time
(shared by every process of the machine). Every aircraft subscribes to every plan, as a companion
does, and takes the latency on arrival (the send time is read straight from the payload's bytes:
a full ``wire.decode`` costs ~0.3-0.8 ms, and tens of aircraft decoding in one process would
measure the GIL, not Zenoh; one companion per process decodes its own N-1 plans).

    python bench/links_zenoh_worker.py ROUTER SWARM FIRST COUNT N PERIOD_S START DURATION OUT \
        [READY...]

``START`` is the monotonic time of the first period (so every worker starts together); the
latencies (seconds) go to ``OUT`` as a .npy file, the counts to ``OUT.json``.

    python bench/links_zenoh_worker.py --burst ROUTER SWARM N RATE_HZ START STEPS

The publishers of the receive-cost benchmark (bench_links.receive_cpu): aircraft 1..N-1 publish
their plans for step k (``time_s`` = k) together at ``START + k / RATE_HZ``, as companions in
lockstep do, for k = 1..STEPS.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from autopilot.msg import wire  # noqa: E402
from autopilot.msg.dmpc import NeighbourPlan  # noqa: E402
from autopilot.swarm_bus import KeySubscriber, PlanPublisher, plan_key  # noqa: E402

STAMP = b'"time_s":'


def burst(argv: list[str]) -> int:
    router, swarm, n = argv[0], argv[1], int(argv[2])
    rate, start, steps = float(argv[3]), float(argv[4]), int(argv[5])
    sessions = [KeySubscriber([], lambda k, p: None, connect=[router]) for _ in range(1, n)]
    pubs = [PlanPublisher(s, swarm, i) for i, s in enumerate(sessions, start=1)]
    for k in range(1, steps + 1):
        delay = start + k / rate - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        for i, pub in enumerate(pubs, start=1):
            t = float(k)
            pub.put(wire.encode(NeighbourPlan(
                i, t, (i * 100.0, 0.0), (30.0, 0.0), (i * 100.0 + 600.0, 0.0), t + 19.0,
                (30.0, 0.0), 12.0, 1.6)))
    time.sleep(1.0)
    for pub in pubs:
        pub.close()
    for s in sessions:
        s.close()
    return 0


def main(argv: list[str]) -> int:
    if argv and argv[0] == "--burst":
        return burst(argv[1:])
    router, swarm = argv[0], argv[1]
    first, count, n = int(argv[2]), int(argv[3]), int(argv[4])
    period, start, duration, out = float(argv[5]), float(argv[6]), float(argv[7]), argv[8]
    lat: list[float] = []
    clock = time.monotonic
    first_counted = start + period  # the first period's plans set the routes up

    def receiver(own: str):  # type: ignore[no-untyped-def]
        def on_sample(key: str, payload: bytes) -> None:
            if key == own:
                return
            i = payload.find(STAMP) + len(STAMP)
            t_sent = float(payload[i:payload.find(b",", i)])
            if t_sent >= first_counted:
                lat.append(clock() - t_sent)  # atomic under the GIL, on Zenoh's thread

        return on_sample

    ids = range(first, first + count)
    buses = [KeySubscriber([plan_key(swarm, "*")], receiver(plan_key(swarm, i)),
                           connect=[router]) for i in ids]
    pubs = [PlanPublisher(b, swarm, i) for b, i in zip(buses, ids, strict=True)]
    # Every worker's sessions are open before the first period (whose plans are not counted
    # while the routes settle).
    Path(out + ".ready").touch()
    while clock() < start - 0.5 and not all(Path(f).exists() for f in argv[9:]):
        time.sleep(0.05)
    all_seen = all(Path(f).exists() for f in argv[9:])
    # Every (send time, aircraft), in order: aircraft i at phase i/N of each period.
    periods = int(duration / period)
    events = sorted((start + k * period + (i / n) * period, i) for k in range(periods) for i in ids)
    published = counted = 0
    for t, i in events:
        delay = t - clock()
        if delay > 0:
            time.sleep(delay)
        pub = pubs[i - first]
        now = clock()
        pub.put(wire.encode(NeighbourPlan(
            i, now, (i * 100.0, 0.0), (30.0, 0.0), (i * 100.0 + 600.0, 0.0), now + 19.0,
            (30.0, 0.0), 12.0, 1.6)))
        published += 1
        counted += now >= first_counted
    time.sleep(1.0)  # the last period's plans still in flight
    for pub in pubs:
        pub.close()
    for b in buses:
        b.close()
    np.save(out, np.asarray(lat, dtype=np.float64))
    Path(out + ".json").write_text(json.dumps({"published": published, "counted": counted,
                                                "received": len(lat),
                                                "all_seen": all_seen}))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
