"""One process of the Zenoh latency benchmark: ``count`` aircraft, each a real SwarmBus session.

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
from autopilot.swarm_bus import KeySubscriber, plan_key  # noqa: E402

STAMP = b'"time_s":'


def main(argv: list[str]) -> int:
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
        b = buses[i - first]
        now = clock()
        b.put(plan_key(swarm, i), wire.encode(NeighbourPlan(
            i, now, (i * 100.0, 0.0), (30.0, 0.0), (i * 100.0 + 600.0, 0.0), now + 19.0,
            (30.0, 0.0), 12.0, 1.6)))
        published += 1
        counted += now >= first_counted
    time.sleep(1.0)  # the last period's plans still in flight
    for b in buses:
        b.close()
    np.save(out, np.asarray(lat, dtype=np.float64))
    Path(out + ".json").write_text(json.dumps({"published": published, "counted": counted,
                                                "received": len(lat),
                                                "all_seen": all_seen}))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
