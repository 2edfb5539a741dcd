"""The world: N JSBSim airframes on one simulated clock, each talking MAVLink HIL in lockstep.

Every step the world samples each airframe's sensors, sends them to its autopilot, waits until every
autopilot has answered that step with HIL_ACTUATOR_CONTROLS, applies the answers and advances all
airframes by one ``dt``. The run is therefore deterministic for a seed and goes as fast as the
slowest autopilot allows; ``speed`` paces it against the wall clock for a human at a GCS.
"""

from __future__ import annotations

import json
import logging
import math
import os
import selectors
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace

from autopilot.geo import GeoOrigin
from autopilot.msg import ActuatorControls, GpsFix, ImuSample, TruthState
from autopilot.params import Param, ParamStore, ParamTable
from autopilot.scenario import FaultSpec
from sim import sensors
from sim.airframe import Airframe, InitialCondition, WindConfig
from sim.errors import LinkTimeout, SimError
from sim.faults import WorldFaults
from sim.hil import HIL_BASE_PORT, HilEndpoint, HilLink, TruthSender
from sim.sensors import SensorParams, SensorSuite

log = logging.getLogger("aeroswarm.sim")

WORLD_PARAMS = (
    Param("SIM_RATE_HZ", 120, "Hz", 20, 1000,
          "Physics rate: JSBSim steps every airframe at this rate.", int),
    Param("SIM_HIL_HZ", 40, "Hz", 20, 1000,
          "HIL lockstep rate: one HIL_SENSOR per airframe and one answer awaited per exchange; "
          "physics runs SIM_RATE_HZ / SIM_HIL_HZ steps per exchange (must divide SIM_RATE_HZ).",
          int),
    Param("SIM_TRUTH_HZ", 10, "Hz", 0, 120,
          "Rate of HIL_STATE_QUATERNION ground truth on the HIL link (for logs only; 0 = off).",
          int),
    Param("SIM_CONN_TMO_S", 30.0, "s", 0.1, 600,
          "Wall time to wait for every autopilot to connect before reporting the missing ones."),
    Param("SIM_REPLY_TMO_S", 5.0, "s", 0.05, 600,
          "Wall time to wait for an autopilot's answer to one step before reporting it silent."),
    Param("SIM_UNSTICK_S", 0.2, "s", 0.01, 10,
          "Wall time after which a partial frame holding a silent link's parser is given up."),
    Param("SIM_LINK_LOSS", 0, "", 0, 1,
          "An autopilot that closes its HIL link or stays silent for SIM_REPLY_TMO_S: 0 stops the "
          "world, 1 names it, counts it and goes on without it (its airframe keeps its last "
          "actuator commands).", int),
)

PARAMS = ParamTable("sim", [*WORLD_PARAMS, *sensors.PARAMS])


@dataclass(frozen=True)
class WorldConfig:
    """Everything the world needs to start; the scenario file will fill this (issue 5)."""

    origin: GeoOrigin
    initial: Sequence[InitialCondition]
    wind: WindConfig = field(default_factory=WindConfig)
    seed: int = 0
    speed: float = 0.0
    """Pace against the wall clock: 1 = real time, 0 = as fast as the autopilots allow."""
    host: str = "127.0.0.1"
    base_port: int = HIL_BASE_PORT
    params: ParamStore = field(default_factory=lambda: ParamStore(PARAMS))
    stop_at_goal: tuple[int, float, float, float, float] | None = None
    """(aircraft, goal north m, goal east m, radius m, seconds after): end the run that long
    after that aircraft's true position first comes within the radius (deterministic)."""
    truth_udp: tuple[str, int] | None = None
    """Also send every aircraft's HIL_STATE_QUATERNION here (sysid i+1), for the recorder."""
    faults: tuple[FaultSpec, ...] = ()
    """The scenario's [[faults]]; the world injects the sensor and wind ones (sim/faults.py)."""
    ids: Sequence[int] | None = None
    """Aircraft ids of ``initial`` when this world owns a share of a swarm split over several
    worlds (default 0..n-1): id i listens on ``base_port + i``, sends truth as sysid i+1 and
    seeds its airframe and sensors with i, exactly as in a world that owns them all."""
    stop_file: str | None = None
    """Several worlds: the one owning the goal's aircraft writes the stop step here when that
    aircraft reaches the goal; the others read it and stop on that same step."""


@dataclass
class WorldReport:
    """What a run did, for the log line and for tests/benchmarks."""

    steps: int = 0
    sim_time_s: float = 0.0
    wall_time_s: float = 0.0
    stopped_by: str = ""
    goal_time_s: float | None = None
    bad_frames: list[int] = field(default_factory=list)
    stale_replies: list[int] = field(default_factory=list)
    frames_ok: list[int] = field(default_factory=list)
    lost_links: dict[int, dict[str, object]] = field(default_factory=dict)
    """SIM_LINK_LOSS = 1: each autopilot left behind, with the step, time and reason."""
    wrecked: dict[int, dict[str, float]] = field(default_factory=dict)
    """Airframes whose physics diverged, with the step and time (:attr:`Fleet.wrecked`)."""
    faults: list[dict[str, object]] = field(default_factory=list)
    wall_at_s: list[float] = field(default_factory=list)
    """Item k: the wall time (monotonic, system-wide on Linux) at which simulated second k + 1
    was reached; shows how the worlds of one swarm kept in step (docs/architecture.md)."""

    @property
    def real_time_factor(self) -> float:
        return self.sim_time_s / self.wall_time_s if self.wall_time_s > 0 else math.inf


class Fleet:
    """The socket-free part of the world: airframes, their sensor suites, one clock.

    The world drives it over the HIL links; tests may drive it in-process with the same
    message dataclasses (``sense`` then ``advance``), which is the same code path minus TCP.
    """

    def __init__(self, origin: GeoOrigin, initial: Sequence[InitialCondition],
                 wind: WindConfig, seed: int, params: ParamStore,
                 ids: Sequence[int] | None = None) -> None:
        ids = list(range(len(initial))) if ids is None else list(ids)
        self.rate_hz = int(params["SIM_RATE_HZ"])
        self.dt_s = 1.0 / self.rate_hz
        truth_hz = int(params["SIM_TRUTH_HZ"])
        self._truth_every = max(1, round(self.rate_hz / truth_hz)) if truth_hz else 0
        sens = SensorParams.from_store(params)
        self.airframes: list[Airframe] = []
        self.sensors: list[SensorSuite] = []
        try:
            for i, ic in zip(ids, initial, strict=True):
                # Airframe trims an air start itself, so the autopilot takes over a flying
                # aircraft in equilibrium.
                af = Airframe(origin, ic, dt_s=self.dt_s, wind=wind, seed=seed * 1000 + i)
                if af.initial_trim is not None and not af.initial_trim.ok:
                    log.warning("aircraft %d: start trim failed: %s", i, af.initial_trim.message)
                self.airframes.append(af)
                self.sensors.append(SensorSuite(sens, seed=seed, instance=i))
        except Exception:
            self.close()
            raise
        self.step_count = 0
        self.truths: list[TruthState] = [af.truth() for af in self.airframes]
        self.wrecked: dict[int, dict[str, float]] = {}
        """Airframes whose physics diverged (a JSBSim state non-finite or beyond anything that
        flies: ``Airframe.diverged``), by index, with the
        step and time: from then on held at their last finite state, the clock going on, and
        no longer stepped, so that the world and the other aircraft fly on (a CI run's world
        died encoding a NaN latitude after a dead autopilot's airframe hit the ground)."""

    @property
    def time_us(self) -> int:
        return self.step_count * 1_000_000 // self.rate_hz

    def sense(self) -> list[tuple[ImuSample, GpsFix | None, TruthState | None]]:
        """Every airframe's sensor frames for this step (truth only on SIM_TRUTH_HZ steps)."""
        send_truth = bool(self._truth_every) and self.step_count % self._truth_every == 0
        out = []
        for i, (af, suite) in enumerate(zip(self.airframes, self.sensors, strict=True)):
            truth = af.truth() if i not in self.wrecked else None
            if truth is None or af.diverged:
                if i not in self.wrecked:
                    t_s = self.step_count * self.dt_s
                    self.wrecked[i] = {"step": self.step_count, "time_s": t_s}
                    log.error("airframe %d: physics diverged (JSBSim state non-finite or out of "
                              "bounds) at t = %.2f s: held at its last sane state from now on",
                              i, t_s)
                truth = replace(self.truths[i], time_us=round(self.step_count * self.dt_s * 1e6))
            self.truths[i] = truth
            imu, gps = suite.sample(truth)
            out.append((imu, gps, truth if send_truth else None))
        return out

    def advance(self, controls: Sequence[ActuatorControls | None]) -> None:
        """Apply each airframe's answer (None keeps the last) and step physics by dt."""
        for i, (af, c) in enumerate(zip(self.airframes, controls, strict=True)):
            if i in self.wrecked:
                continue
            if c is not None:
                af.set_controls(c)
            af.step()
        self.step_count += 1

    def close(self) -> None:
        for af in self.airframes:
            af.close()


class World:
    """The lockstep loop: a :class:`Fleet` and one HIL link per airframe."""

    def __init__(self, config: WorldConfig, wall: Callable[[], float] = time.monotonic) -> None:
        self.config = config
        self._wall = wall
        p = config.params
        self.links: list[HilLink] = []
        self.fleet: Fleet | None = None
        rate, hil = int(p["SIM_RATE_HZ"]), int(p["SIM_HIL_HZ"])
        if hil > rate or rate % hil:
            raise SimError(f"SIM_HIL_HZ = {hil} must divide SIM_RATE_HZ = {rate}")
        self.substeps = rate // hil
        """Physics steps per HIL exchange: the autopilot's answer holds over all of them, as a
        PX4 lockstep simulator steps its physics at 250 Hz but talks HIL at a lower rate. Halving
        the exchanges halves every process's wake-ups, frames and estimator updates."""
        self.ids = list(range(len(config.initial))) if config.ids is None else list(config.ids)
        if len(self.ids) != len(config.initial) or len(set(self.ids)) != len(self.ids):
            raise SimError(f"aircraft ids {self.ids} do not name {len(config.initial)} "
                           "distinct airframes")
        try:
            for i in self.ids:
                self.links.append(HilLink(HilEndpoint(i, config.host, config.base_port + i)))
            self.fleet = Fleet(config.origin, config.initial, config.wind, config.seed, p,
                               self.ids)
        except Exception:
            self.close()
            raise
        self.rate_hz = self.fleet.rate_hz
        self.dt_s = self.fleet.dt_s
        # Truth goes out on exchange steps only: keep its period a whole number of exchanges.
        te = self.fleet._truth_every
        if te:
            self.fleet._truth_every = -(-te // self.substeps) * self.substeps
        self._hold: list[ActuatorControls | None] = [None] * len(self.links)
        self.airframes = self.fleet.airframes
        self.sensors = self.fleet.sensors
        self._selector = selectors.DefaultSelector()
        self._stop = False
        self._stop_step: int | None = None
        self._truth_out: TruthSender | None = (
            TruthSender(config.truth_udp, self.ids) if config.truth_udp else None)
        self._faults = WorldFaults(config.faults)
        self.lost: dict[int, dict[str, object]] = {}
        """Links left behind (SIM_LINK_LOSS = 1): no more sensors sent, no answer awaited."""

    @property
    def step_count(self) -> int:
        assert self.fleet is not None
        return self.fleet.step_count

    @property
    def truths(self) -> list[TruthState]:
        assert self.fleet is not None
        return self.fleet.truths

    def stop(self) -> None:
        """Ask the loop to finish the current step and return (signal handlers call this)."""
        self._stop = True

    def connect(self) -> None:
        """Wait for every autopilot to connect; name the missing ones after the timeout."""
        deadline = self._wall() + float(self.config.params["SIM_CONN_TMO_S"])
        while not self._stop:
            pending = [lk for lk in self.links if not lk.try_accept()]
            if not pending:
                break
            if self._wall() > deadline:
                names = ", ".join(lk.endpoint.name for lk in pending)
                raise LinkTimeout(f"no connection from {names} within "
                                  f"{self.config.params['SIM_CONN_TMO_S']} s")
            time.sleep(0.01)
        for i, lk in enumerate(self.links):
            if lk.peer is not None:
                self._selector.register(lk.peer, selectors.EVENT_READ, i)
        log.info("all %d autopilots connected", len(self.links))

    def step(self) -> None:
        """One lockstep exchange: sensors out, every answer in, physics forward by
        ``substeps`` dt (``step_count`` counts physics steps)."""
        assert self.fleet is not None
        now_us = self.fleet.time_us
        self._faults.apply(now_us / 1e6, self.fleet.airframes, self.fleet.sensors, self.ids)
        sensed = self.fleet.sense()
        for i, (lk, (imu, gps, truth)) in enumerate(zip(self.links, sensed, strict=True)):
            if i not in self.lost:
                try:
                    lk.send(imu, gps, truth)
                except SimError as exc:
                    self._lose(i, str(exc))
            if truth is not None and self._truth_out is not None:
                self._truth_out.send(i, truth)
        self._await_replies(now_us)
        self.fleet.advance([lk.latest for lk in self.links])
        for _ in range(self.substeps - 1):
            self.fleet.advance(self._hold)  # None: the answer holds until the next exchange

    def _lose(self, i: int, reason: str) -> None:
        """Leave link i behind (SIM_LINK_LOSS = 1), or stop the world with the reason."""
        if not int(self.config.params["SIM_LINK_LOSS"]) or len(self.lost) + 1 >= len(self.links):
            raise SimError(reason)
        assert self.fleet is not None
        self.lost[i] = {"step": self.step_count, "time_s": self.fleet.time_us / 1e6,
                        "reason": reason}
        lk = self.links[i]
        if lk.peer is not None:
            try:
                self._selector.unregister(lk.peer)
            except (KeyError, ValueError):
                pass
        log.error("%s; going on without it (its airframe keeps its last actuator commands)",
                  reason)

    def _receive(self, i: int, now_us: int) -> bool:
        try:
            return self.links[i].receive(now_us)
        except SimError as exc:
            self._lose(i, str(exc))
            return True

    def _await_replies(self, now_us: int) -> None:
        waiting = set(range(len(self.links))) - set(self.lost)
        p = self.config.params
        start = self._wall()
        deadline = start + float(p["SIM_REPLY_TMO_S"])
        unstick_after = float(p["SIM_UNSTICK_S"])
        last_progress = start
        while waiting:
            timeout = max(0.0, min(deadline, last_progress + unstick_after) - self._wall())
            for key, _ in self._selector.select(timeout):
                i = key.data
                if i in self.lost:
                    continue
                if i in waiting and self._receive(i, now_us):
                    waiting.discard(i)
                    last_progress = self._wall()
                elif i not in waiting:
                    self._receive(i, now_us)  # drain early frames of a finished link
            if not waiting:
                return
            t = self._wall()
            if t - last_progress >= unstick_after:
                for i in list(waiting):
                    if self.links[i].unstick(now_us):
                        waiting.discard(i)
                last_progress = t
            if t > deadline:
                names = ", ".join(self.links[i].endpoint.name for i in sorted(waiting))
                if int(p["SIM_LINK_LOSS"]) and len(self.lost) + len(waiting) < len(self.links):
                    for i in sorted(waiting):
                        self._lose(i, f"{self.links[i].endpoint.name} did not answer step "
                                      f"{self.step_count} within {p['SIM_REPLY_TMO_S']} s")
                    return
                raise LinkTimeout(
                    f"{names} did not answer step {self.step_count} (t = {now_us / 1e6:.3f} s) "
                    f"within {p['SIM_REPLY_TMO_S']} s"
                )

    def run(self, duration_s: float, on_step: Callable[[World], None] | None = None) -> WorldReport:
        """Connect, then step until ``duration_s`` of simulated time or :meth:`stop`."""
        report = WorldReport()
        t0 = self._wall()
        try:
            self.connect()
            t0 = self._wall()
            n_steps = round(duration_s * self.rate_hz)
            speed = self.config.speed
            goal = self.config.stop_at_goal
            while self.step_count < n_steps and not self._stop:
                self.step()
                if self.step_count % self.rate_hz == 0:
                    report.wall_at_s.append(self._wall())
                if goal is not None and self._goal_stop(report, goal):
                    break
                if on_step is not None:
                    on_step(self)
                if speed > 0:
                    ahead = self.step_count * self.dt_s / speed - (self._wall() - t0)
                    if ahead > 0:
                        time.sleep(ahead)
            if not report.stopped_by:
                report.stopped_by = "signal" if self._stop else "duration"
        except SimError as exc:
            report.stopped_by = str(exc)
            raise
        finally:
            report.steps = self.step_count
            report.sim_time_s = self.step_count * self.dt_s
            report.wall_time_s = self._wall() - t0
            report.bad_frames = [lk.stats.bad_frames for lk in self.links]
            report.stale_replies = [lk.stale_replies for lk in self.links]
            report.frames_ok = [lk.stats.frames_ok for lk in self.links]
            report.lost_links = {self.ids[i]: v for i, v in self.lost.items()}
            if self.fleet is not None:
                report.wrecked = {self.ids[i]: v for i, v in self.fleet.wrecked.items()}
            report.faults = list(self._faults.log)
            self.last_report = report
        return report

    def _goal_stop(self, report: WorldReport, goal: tuple[int, float, float, float, float]
                   ) -> bool:
        """After a step: True when the run ends at the goal, on the same step in every world.

        The world owning the goal's aircraft decides from its truth; with ``stop_file`` it
        publishes the stop step there and the other worlds stop on it. They cannot be past it
        when it appears: their companions wait every outer step for the plans of the owner's
        companions, so no world runs more than about one outer step ahead of another, far less
        than ``after_goal_s``.
        """
        if self._stop_step is None:
            if goal[0] in self.ids:
                t_s = self.step_count * self.dt_s
                p = self.truths[self.ids.index(goal[0])].position_ned_m
                if math.hypot(p[0] - goal[1], p[1] - goal[2]) <= goal[3]:
                    report.goal_time_s = t_s
                    log.info("aircraft %d reached the goal at t = %.1f s", goal[0], t_s)
                    k = self.step_count + 1
                    while k * self.dt_s < t_s + goal[4]:  # the first step goal[4] s later
                        k += 1
                    self._stop_step = k
                    if self.config.stop_file:
                        tmp = f"{self.config.stop_file}.tmp"
                        with open(tmp, "w") as f:
                            json.dump({"stop_step": k, "goal_time_s": t_s}, f)
                        os.replace(tmp, self.config.stop_file)  # readers never see half
            elif self.config.stop_file and os.path.exists(self.config.stop_file):
                with open(self.config.stop_file) as f:
                    d = json.load(f)
                self._stop_step = int(d["stop_step"])
                report.goal_time_s = float(d["goal_time_s"])
                if self._stop_step < self.step_count:
                    log.error("stop step %d read at step %d: this world ran ahead of the goal's "
                              "world", self._stop_step, self.step_count)
        if self._stop_step is not None and self.step_count >= self._stop_step:
            report.stopped_by = "goal"
            return True
        return False

    def close(self) -> None:
        for lk in self.links:
            lk.close()
        if getattr(self, "_truth_out", None) is not None:
            self._truth_out.close()  # type: ignore[union-attr]
        if self.fleet is not None:
            self.fleet.close()
        try:
            self._selector.close()
        except AttributeError:
            pass


