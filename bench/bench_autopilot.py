"""Per-call cost of one aircraft's autopilot: Autopilot.on_sensor, and inside it
Estimator.update_imu and MavlinkServer.poll.

One aircraft of the in-process SITL (tests/sitl/inproc.py: the world's Fleet and the Autopilot
joined by real MAVLink HIL bytes), armed and in LOITER from 300 m at 30 m/s, flown for
``--seconds`` of simulated time (default 60). Every on_sensor call (120 Hz) is timed on its own,
and so are the update_imu (every sample) and poll (every inner tick, 60 Hz) calls it makes; the
timer overhead is subtracted. The figures are the mean and the median (robust to a loaded
machine), in microseconds per call. A compiled Estimator (autopilot/_native.py; the default
where a C compiler is found) cannot be wrapped: update_imu then shows no calls, and
``AEROSWARM_PURE=1`` times the interpreted one.

    .venv/bin/python bench/bench_autopilot.py [--seconds S] [--estimator FILE] [--server FILE]
                                              [--json]

``--estimator FILE`` flies with the Estimator class of another copy of
autopilot/control/estimator.py, ``--server FILE`` with the MavlinkServer of another copy of
autopilot/mavlink/server.py (an A/B against a saved original, say).
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from sim.airframe import InitialCondition  # noqa: E402
from tests.sitl.inproc import LOITER, InProcSitl  # noqa: E402


def _load(path: str, name: str) -> Any:
    """The module of a copy of one of the autopilot's source files."""
    spec = importlib.util.spec_from_file_location(name, path)
    if spec is None or spec.loader is None:
        raise SystemExit(f"cannot load {path}")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod  # dataclasses look their module up
    spec.loader.exec_module(mod)
    return mod


def _timed(fn: Callable[..., Any], out: list[int], overhead: int) -> Callable[..., Any]:
    clock = time.perf_counter_ns

    def wrapper(*args: Any, **kwargs: Any) -> Any:
        t0 = clock()
        r = fn(*args, **kwargs)
        out.append(clock() - t0 - overhead)
        return r

    return wrapper


def _stats(ns: list[int]) -> dict[str, float]:
    if not ns:
        return {"calls": 0, "mean_us": float("nan"), "median_us": float("nan")}
    return {"calls": len(ns), "mean_us": statistics.fmean(ns) / 1e3,
            "median_us": statistics.median(ns) / 1e3}


def run(seconds: float = 60.0, estimator_file: str | None = None,
        server_file: str | None = None) -> dict[str, dict[str, float]]:
    s = InProcSitl([InitialCondition((0.0, 0.0, -300.0), 0.0, 30.0)])
    ap = s.aps[0]
    if estimator_file is not None:
        ap.estimator = _load(estimator_file, "_bench_estimator").Estimator(ap.origin, ap.params)
    if server_file is not None:
        ap.server = _load(server_file, "_bench_server").MavlinkServer(
            ap.instance, ap.params, ap.commander, ap.origin)
    s.arm(0)
    s.set_mode(0, LOITER)
    clock = time.perf_counter_ns
    overhead = min(-clock() + clock() for _ in range(10_000))
    # The inner timers run inside the outer one: the outer figure includes their overhead
    # (two timer pairs per call at most, well under a microsecond).
    on_sensor_ns: list[int] = []
    imu_ns: list[int] = []
    poll_ns: list[int] = []
    try:
        ap.estimator.update_imu = _timed(  # type: ignore[method-assign]
            ap.estimator.update_imu, imu_ns, overhead)
    except AttributeError:
        pass  # a compiled Estimator (autopilot/_native.py) takes no wrapper: not timed alone
    ap.server.poll = _timed(ap.server.poll, poll_ns, overhead)  # type: ignore[method-assign]
    ap.on_sensor = _timed(ap.on_sensor, on_sensor_ns, overhead)  # type: ignore[method-assign]
    try:
        s.run(seconds)
    finally:
        s.close()
    return {"on_sensor": _stats(on_sensor_ns), "update_imu": _stats(imu_ns),
            "server_poll": _stats(poll_ns)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=60.0, help="simulated flight time")
    ap.add_argument("--estimator", default=None,
                    help="fly with the Estimator of this estimator.py copy (A/B)")
    ap.add_argument("--server", default=None,
                    help="fly with the MavlinkServer of this server.py copy (A/B)")
    ap.add_argument("--json", action="store_true", help="print JSON instead of a table")
    args = ap.parse_args()
    res = run(args.seconds, args.estimator, args.server)
    if args.json:
        print(json.dumps(res, indent=2))
        return
    print(f"{'call':<12} {'calls':>7} {'mean us':>9} {'median us':>10}")
    for name, st in res.items():
        print(f"{name:<12} {int(st['calls']):>7} {st['mean_us']:>9.1f} {st['median_us']:>10.1f}")


if __name__ == "__main__":
    main()
