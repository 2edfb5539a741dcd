"""The world's fault-injection hook: a scenario's ``[[faults]]`` that act on sensors and wind.

``gps_loss``, ``imu_bias`` and ``gust`` (docs/scenarios.md) start and end at exact simulated
times, on the step whose time first reaches them, so a fault run is as deterministic as any other.
The process faults of the same table (kills, floods) are the chaos layer's (gcs/chaos.py).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass

from autopilot.scenario import WORLD_FAULT_KINDS, FaultSpec
from sim.airframe import Airframe
from sim.sensors import SensorSuite

log = logging.getLogger("aeroswarm.sim.faults")


@dataclass
class _Active:
    spec: FaultSpec
    started: bool = False
    ended: bool = False


class WorldFaults:
    """Applies the world's share of a fault schedule to the airframes and sensor suites.

    Parameters
    ----------
    faults
        The scenario's faults; kinds the world does not own are ignored here.
    """

    def __init__(self, faults: Sequence[FaultSpec]) -> None:
        self._faults = [_Active(f) for f in faults if f.kind in WORLD_FAULT_KINDS]
        self.log: list[dict[str, object]] = []
        """What was injected and when (simulated s), for the world's report."""

    def apply(self, t_s: float, airframes: Sequence[Airframe],
              suites: Sequence[SensorSuite], ids: Sequence[int] | None = None) -> None:
        """Start and end the faults due at ``t_s`` (called before the step's sensors).

        ``ids``: the aircraft id of each airframe, when this world owns only a share of the swarm
        (default 0..n-1); faults on aircraft of other worlds are theirs.
        """
        index = {u: k for k, u in enumerate(range(len(airframes)) if ids is None else ids)}
        for a in self._faults:
            f = a.spec
            k = index.get(f.aircraft)
            if k is None:
                continue
            if not a.started and t_s >= f.time_s - 1e-9:
                a.started = True
                self._set(f, airframes[k], suites[k], on=True)
                self.log.append({"kind": f.kind, "aircraft": f.aircraft, "event": "start",
                                 "time_s": t_s, "magnitude": f.magnitude})
                log.warning("fault: %s on aircraft %d at t = %.2f s (magnitude %g)", f.kind,
                            f.aircraft, t_s, f.magnitude)
            if (a.started and not a.ended and f.duration_s > 0
                    and t_s >= f.time_s + f.duration_s - 1e-9):
                a.ended = True
                self._set(f, airframes[k], suites[k], on=False)
                self.log.append({"kind": f.kind, "aircraft": f.aircraft, "event": "end",
                                 "time_s": t_s})
                log.warning("fault: %s on aircraft %d ended at t = %.2f s", f.kind,
                            f.aircraft, t_s)

    @staticmethod
    def _set(f: FaultSpec, af: Airframe, suite: SensorSuite, on: bool) -> None:
        if f.kind == "gps_loss":
            suite.set_gps_enabled(not on)
        elif f.kind == "imu_bias":
            # A step on every gyro axis; undone by the opposite step when the fault ends.
            b = math.radians(f.magnitude) * (1.0 if on else -1.0)
            suite.add_imu_bias_jump((b, b, b), (0.0, 0.0, 0.0))
        elif f.kind == "gust":
            # Blowing east: across the scenarios' northbound tracks, the worst case for spacing.
            af.set_gust((0.0, f.magnitude, 0.0) if on else (0.0, 0.0, 0.0))
