"""The companion side of the MAVLink latency benchmark: answer every state at once, note when.

A real CompanionLink (the companion's MAVLink adapter) asks its autopilot for LOCAL_POSITION_NED
every ``interval_us`` and answers each state with SET_POSITION_TARGET_LOCAL_NED stamped with the
state's time, as the DMPC companion does in lockstep, minus the planning (so what is measured is
the link and the autopilot, not the solver). It records, per answer, the state's time and the
CLOCK_MONOTONIC time just before the send, and writes them to ``OUT`` (JSON) when it gets SIGTERM.

    python bench/links_companion.py AUTOPILOT_HOST:PORT INTERVAL_US OUT
"""

from __future__ import annotations

import json
import selectors
import signal
import sys
import time
from pathlib import Path
from types import FrameType

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from autopilot.mavlink.companion_link import CompanionLink  # noqa: E402


def main(argv: list[str]) -> int:
    host, _, port = argv[0].rpartition(":")
    interval_us, out = int(argv[1]), argv[2]
    link = CompanionLink(0, (host, int(port)))
    stop = False

    def on_term(signum: int, frame: FrameType | None) -> None:
        nonlocal stop
        stop = True

    signal.signal(signal.SIGTERM, on_term)
    sent: list[tuple[int, float]] = []
    sel = selectors.DefaultSelector()
    sel.register(link.sock, selectors.EVENT_READ)
    last = -1e9
    # As the companion does: introduce itself until answered (the autopilot applies what came
    # before the world's first step), ready as soon as it runs.
    Path(out + ".ready").touch()
    while not stop:
        now = time.monotonic()
        if not link.interval_acked and now - last >= 0.2:
            link.heartbeat()
            link.request_state_interval(interval_us)
            last = now
        sel.select(0.05)
        for st in link.poll():
            t = time.monotonic()
            link.send_accel(st.time_us, (0.0, 0.0), 300.0)
            sent.append((st.time_us, t))
    link.close()
    Path(out).write_text(json.dumps(sent))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
