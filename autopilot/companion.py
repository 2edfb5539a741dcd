"""The DMPC companion process (``aeroswarm companion --instance i``): thin glue.

Every outer step tau of simulated time (the autopilot's LOCAL_POSITION_NED stream, asked for at
1/tau), it waits until every live neighbour's plan of the previous step is in (Zenoh), runs the
three DMPC layers (:class:`~autopilot.dmpc.planner.DmpcPlanner`), sends the applied acceleration
(19) to its autopilot stamped with the state's time (the autopilot's lockstep key), and publishes
its plan and status over Zenoh.
"""

from __future__ import annotations

import logging
import math
import selectors
import socket
import time
from collections.abc import Callable
from dataclasses import dataclass, field

from autopilot.commander import Mode
from autopilot.dmpc.planner import PARAMS as DMPC_PARAMS
from autopilot.dmpc.planner import DmpcPlanner
from autopilot.mavlink.companion_link import CompanionLink
from autopilot.msg import wire
from autopilot.msg.dmpc import Formation, NeighbourPlan, Obstacle
from autopilot.msg.state import LocalState
from autopilot.params import Param, ParamStore, ParamTable
from autopilot.swarm_bus import SwarmBus

log = logging.getLogger("aeroswarm.companion")

FLYING_SELECT_S = 5.0
"""Longest wait for a datagram once flying: a safety net only, nothing is due on the wall
clock then (Companion.run)."""

PROCESS_PARAMS = (
    Param("CMP_ALT_M", 300.0, "m", 10.0, 5000.0,
          "Altitude above the origin the companion asks its autopilot to hold (planar guidance)."),
    Param("CMP_FAULT_KEYS", 0, "", 0, 1,
          "1: obey the fault-injection layer's Zenoh keys (link cuts, aeroswarm chaos); "
          "0: ignore them (flight).", int),
)

PARAMS = ParamTable("companion", [*DMPC_PARAMS, *PROCESS_PARAMS])


@dataclass
class Mission:
    """What the companion flies for; the scenario sets it, the GCS may change it in flight."""

    goal_ne_m: tuple[float, float] | None
    formation: Formation | None
    obstacles: tuple[Obstacle, ...] = ()


@dataclass
class CompanionStats:
    steps: int = 0
    neighbour_timeouts: int = 0
    bad_commands: int = 0
    skipped_states: int = 0
    step_ms: list[float] = field(default_factory=list)


class Companion:
    """Sockets and Zenoh around the planner."""

    def __init__(self, instance: int, params: ParamStore, mission: Mission, link: CompanionLink,
                 bus: SwarmBus, wall: Callable[[], float] = time.monotonic) -> None:
        self.instance = instance
        self.params = params
        self.mission = mission
        self.link = link
        self.bus = bus
        self._wall = wall
        self.tau_us = round(float(params["DMPC_TAU"]) * 1e6)
        self.planner: DmpcPlanner | None = None
        self.stats = CompanionStats()
        self._stop = False
        self._next_us: int | None = None
        self._first_step_us: int | None = None
        self._last_cmd: tuple[float, float] | None = None
        self._last_hb_us = -1_000_000_000
        self._left_behind: dict[int, float] = {}
        """Live neighbours not waited for, since their plans stopped, with the time of their
        newest plan then (see _await_neighbours)."""
        self._capped: tuple[str, ...] = ()
        """Lost neighbours whose circle is held at DMPC_STALE_CAP_S (logged when it changes)."""
        self._off_plan = False
        """Started mid-flight: re-initialise the window once GUIDED (see _check_reengaged)."""
        self.reengagements = 0
        self._heard_disarmed = False
        """A disarmed HEARTBEAT was heard: this companion was there before the flight."""
        self._wake_r, self._wake_w = socket.socketpair()
        self._wake_r.setblocking(False)
        self._wake_w.setblocking(False)

    def stop(self) -> None:
        self._stop = True
        self.bus.interrupt()  # a step waiting for neighbours' plans must not hold up SIGTERM
        try:
            self._wake_w.send(b"x")  # ends the loop's select at once (a signal only retries it)
        except OSError:
            pass

    def run(self) -> None:
        sel = selectors.DefaultSelector()
        sel.register(self.link.sock, selectors.EVENT_READ)
        sel.register(self._wake_r, selectors.EVENT_READ)
        last_hb = -1e9
        last_req = -1e9
        try:
            while not self._stop:
                now = self._wall()
                # Heartbeat often until the autopilot streams to us, so it knows us before the
                # world's first step; from then on at 1 Hz of simulated time (on_state), so a
                # run's recording does not depend on the wall clock.
                if not self.stats.steps and now - last_hb >= 0.1:
                    self.link.heartbeat()
                    last_hb = now
                if not self.link.interval_acked and now - last_req >= 0.5:
                    self.link.request_state_interval(self.tau_us)
                    last_req = now
                # Flying, nothing here runs on the wall clock: the autopilot's states drive
                # every step, ground commands and plans are taken in at the next state, and
                # stop() wakes the select. So it wakes only for datagrams: each wake-up of a
                # process among hundreds costs ~0.2 ms of CPU on cold caches, and a 0.5 s
                # timer made 11 of them per step at 100 aircraft (docs/zenoh.md).
                sel.select(FLYING_SELECT_S if self.stats.steps and self.link.interval_acked
                           else 0.1)
                self.bus.poll()  # plans queue in Zenoh until taken in (SwarmBus.PLAN_QUEUE)
                self._apply_commands()
                states = self.link.poll()
                self._observe_mode()
                for st in states:
                    self.on_state(st)
        finally:
            sel.close()

    def _apply_commands(self) -> None:
        for topic, payload in self.bus.take_commands():
            try:
                if topic == "goal":
                    g = wire.decode(_Goal, payload)
                    self.mission.goal_ne_m = g.ne_m
                elif topic == "formation":
                    self.mission.formation = wire.decode(Formation, payload)
                elif topic == "obstacles":
                    self.mission.obstacles = wire.decode(_Obstacles, payload).obstacles
                else:
                    raise wire.WireError(f"unknown command topic {topic!r}")
                log.info("companion %d: %s changed by the ground", self.instance, topic)
            except wire.WireError as exc:
                self.stats.bad_commands += 1
                log.warning("companion %d: refused %s command: %s", self.instance, topic, exc)

    def on_state(self, st: LocalState) -> None:
        """One state from the autopilot; runs an outer step when one is due."""
        if st.time_us - self._last_hb_us >= 1_000_000:
            self.link.heartbeat()
            self._last_hb_us = st.time_us
        if self._next_us is not None and st.time_us < self._next_us:
            # Not an outer step: still answer, so an autopilot waiting in lockstep for this state
            # goes on (the same command, stamped with this state's time).
            self.stats.skipped_states += 1
            if self._last_cmd is not None:
                self.link.send_accel(st.time_us, self._last_cmd,
                                     float(self.params["CMP_ALT_M"]))
            return
        x = (st.position_ned_m[0], st.velocity_ned_m_s[0], st.position_ned_m[1],
             st.velocity_ned_m_s[1])
        if not all(math.isfinite(v) for v in x):
            self.stats.skipped_states += 1
            return
        t_s = st.time_us / 1e6
        if self.planner is None:
            self.planner = DmpcPlanner(self.instance, dict(self.params.items()), x,
                                       clock=time.perf_counter)
            self._first_step_us = st.time_us
            # No disarmed heartbeat heard before the first state: maybe started mid-flight;
            # re-initialise at the first step its autopilot reports armed in GUIDED.
            self._off_plan = self._off_plan or not self._heard_disarmed
        else:
            # Lockstep with the neighbours: their plans of the previous step were all sent
            # before anyone reached this step; wait until they are here (determinism).
            min_t = t_s - self.tau_us / 1e6 - 1e-6
            self._await_neighbours(min_t)
            if self._stop:
                # SIGTERM ended the wait: drop the step rather than plan it on whatever had
                # arrived (what a stopping run records must not depend on when the signal came).
                return
        neighbours, stale = self._neighbours(t_s)
        self._check_reengaged(t_s, x, neighbours)
        step = self.planner.step(t_s, x, goal_ne_m=self.mission.goal_ne_m,
                                 neighbours=neighbours, obstacles=self.mission.obstacles,
                                 formation=self.mission.formation, stale=stale)
        capped = tuple(n.split(":")[1] for n in step.waypoint.notes if n.endswith(":stale_cap"))
        if capped != self._capped:
            log.info("companion %d: t = %.1f s: lost neighbours held at DMPC_STALE_CAP_S = %g s "
                     "(avoided as fixed regions): %s", self.instance, t_s,
                     self.params["DMPC_STALE_CAP_S"], list(capped) or "none")
            self._capped = capped
        self.bus.publish(step.plan)
        self.bus.publish_status(step.status)
        self.link.send_accel(st.time_us, step.accel_ne_m_s2, float(self.params["CMP_ALT_M"]))
        self._last_cmd = step.accel_ne_m_s2
        self.stats.steps += 1
        self.stats.step_ms.append(step.status.step_s * 1e3)
        self._next_us = st.time_us + self.tau_us - 1000

    def _check_reengaged(self, t_s: float, x: tuple[float, float, float, float],
                         neighbours: list[NeighbourPlan]) -> None:
        """After a start mid-flight (a restarted companion), re-initialise the planner's window
        (DmpcPlanner.reinitialise) at the first outer step its autopilot reports armed in
        GUIDED and a target (the slot behind the leader's plan, or the goal) is known: the
        first window runs straight ahead, wherever the loitering aircraft happened to point.

        A normal start never triggers it: the companion hears its autopilot disarmed before it
        is armed into GUIDED (AP_SITL_GUIDED_S or a GCS), so such a run plans exactly as
        before. A failsafe's re-engagement does not either: its window ran on along the plan,
        which brings the aircraft back sooner than one started from the loitering aircraft
        (measured, docs/dmpc.md "Re-initialisation"); ``DMPC_REINIT_M`` covers it if wanted.
        """
        self._observe_mode()
        if not (self._off_plan and self.link.armed and self.link.mode == int(Mode.GUIDED)
                and self.planner is not None):
            return
        target = self.planner.target(self.mission.goal_ne_m, neighbours, self.mission.formation)
        if target is None or not self.planner.reinitialise(x, target):
            return  # no leader plan yet: try again at the next step
        self._off_plan = False
        self.reengagements += 1
        log.info("companion %d: t = %.1f s: started mid-flight, now GUIDED; reference window "
                 "re-initialised from the aircraft's state towards (%.0f, %.0f) m",
                 self.instance, t_s, target[0][0], target[0][1])

    def _observe_mode(self) -> None:
        # After every read, not only at outer steps: a restarted companion may get its first
        # state only once its aircraft is GUIDED again.
        if self.link.mode is not None and not self.link.armed:
            self._off_plan = False  # on the ground: the first engagement is a normal start
            self._heard_disarmed = True

    def _await_neighbours(self, min_t: float) -> None:
        """Wait for every live neighbour's previous plan, except those left behind.

        A neighbour that is alive but silent (its autopilot died, its link is cut) is waited for
        once, DMPC_NBR_WAIT_S; then it is left behind, planned around as a stale neighbour, and
        waited for again once its plans are current again, or as soon as they advance (it is
        publishing again, only behind in time: after a network partition between hosts, each
        side flew on alone and their simulated clocks drifted apart; waiting for it lets its
        side catch up and the lockstep close again, tests/faults/test_network_cut.py). One
        silent aircraft must not stall the swarm at every step.
        """
        behind = self._left_behind
        # The neighbours still to hear from, checked from the one that held the last check up:
        # ready() runs at every plan's arrival, and scanning every neighbour each time cost
        # O(n^2) per step (100 aircraft: ~5,000 checks). A current plan stays current, so a
        # neighbour once done is not looked at again in this wait, unless the live set changes
        # (a token came or went: then all are checked again).
        pending: list[int] = []
        last_live: list[frozenset[int]] = []

        def ready(plans: dict[int, NeighbourPlan], live: set[int]) -> bool | int:
            if not last_live or last_live[0] != live:
                last_live[:] = [frozenset(live)]
                pending[:] = sorted(live, reverse=True)
            while pending:
                u = pending[-1]
                p = plans.get(u)
                if p is not None and p.time_s >= min_t:
                    behind.pop(u, None)
                elif u not in behind or (p is not None and p.time_s > behind[u]):
                    return u  # checked again when u's plan comes (SwarmBus.wait_for_plans)
                pending.pop()
            return True

        if not self.bus.wait_for_plans(min_t, float(self.params["DMPC_NBR_WAIT_S"]), ready):
            if self._stop:
                return
            self.stats.neighbour_timeouts += 1
            late = {u for u, p in self.bus.neighbours().items() if p.time_s < min_t}
            late |= self.bus.alive() - {self.instance} - set(self.bus.neighbours())
            log.warning("companion %d: no plan for t = %.2f s from %s within %g s; planning "
                        "around them as stale neighbours", self.instance, min_t,
                        sorted(late - behind.keys()), self.params["DMPC_NBR_WAIT_S"])
            plans = self.bus.neighbours()
            behind.update({u: plans[u].time_s if u in plans else -math.inf for u in late})

    def _neighbours(self, t_s: float) -> tuple[list[NeighbourPlan], int]:
        # The previous step's plans, never a faster neighbour's plan for this step.
        plans = self.bus.neighbours(not_after_s=t_s - 1e-6, ahead_s=1.5 * self.tau_us / 1e6)
        alive = self.bus.alive()
        stale = sum(1 for u, p in plans.items()
                    if u not in alive or t_s - p.time_s > 1.5 * self.tau_us / 1e6)
        return list(plans.values()), stale

    def close(self) -> None:
        self.link.close()
        self.bus.close()
        self._wake_r.close()
        self._wake_w.close()


@dataclass(frozen=True)
class _Goal:
    ne_m: tuple[float, float]


@dataclass(frozen=True)
class _Obstacles:
    obstacles: tuple[Obstacle, ...]
