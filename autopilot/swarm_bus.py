"""The Zenoh adapter: the only module that imports zenoh. Aircraft share their plans here.

Key space (documented in docs/zenoh.md), for a swarm named ``S``:

- ``aeroswarm/S/uav/<id>/plan``: :class:`~autopilot.msg.dmpc.NeighbourPlan`, every outer step;
- ``aeroswarm/S/alive/<id>``: a Zenoh liveliness token held while the companion runs;
- ``aeroswarm/S/cmd/<topic>``: commands from the ground (goal, formation, obstacles), JSON;
- ``aeroswarm/S/fault/link_cut``: the fault-injection layer's link cuts (gcs/chaos.py), JSON
  ``{"a": i, "b": j, "cut": true|false}``; heard only by a bus made with ``fault_keys=True``.

Payloads are the JSON wire form of :mod:`autopilot.msg.wire`; a payload that does not decode is
counted and dropped, never raised into the caller.
"""

from __future__ import annotations

import bisect
import json
import logging
import math
import os
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import zenoh

from autopilot.errors import ConfigError
from autopilot.msg import wire
from autopilot.msg.dmpc import DmpcStatus, NeighbourPlan

log = logging.getLogger("aeroswarm.zenoh")

DEFAULT_ROUTER = "tcp/127.0.0.1:7447"
ZENOH_CONFIG_ENV = "ZENOH_CONFIG"
"""Zenoh's own variable naming a config file (``zenoh.Config.DEFAULT_CONFIG_PATH_ENV``)."""


def plan_key(swarm: str, uav_id: int | str) -> str:
    return f"aeroswarm/{swarm}/uav/{uav_id}/plan"


def alive_key(swarm: str, uav_id: int | str) -> str:
    return f"aeroswarm/{swarm}/alive/{uav_id}"


def status_key(swarm: str, uav_id: int | str) -> str:
    return f"aeroswarm/{swarm}/uav/{uav_id}/dmpc"


def cmd_key(swarm: str, topic: str) -> str:
    return f"aeroswarm/{swarm}/cmd/{topic}"


def fault_key(swarm: str, name: str) -> str:
    return f"aeroswarm/{swarm}/fault/{name}"


def make_config(mode: str, connect: Sequence[str] = (), listen: Sequence[str] = (),
                config_file: str | None = None) -> Any:
    """A Zenoh config: multicast scouting off (the swarm's endpoints are explicit), as zenohd.

    Parameters
    ----------
    config_file
        A Zenoh JSON5 config file (access control, TLS, user/password: docs/zenoh.md,
        "Security"). When None, the file named by Zenoh's own ``ZENOH_CONFIG`` environment
        variable is used if that is set, so tools without a ``--zenoh-config`` option (recorder,
        GCS) join a secured router too. ``mode``, ``connect``, ``listen`` and scouting given
        here override the file's.

    Raises
    ------
    ConfigError
        The file cannot be read or is not a valid Zenoh config; the message names it.
    """
    if config_file is None:
        config_file = os.environ.get(ZENOH_CONFIG_ENV) or None
    try:
        cfg = zenoh.Config.from_file(config_file) if config_file else zenoh.Config()
    except zenoh.ZError as exc:
        raise ConfigError(f"Zenoh config {config_file!r}: {exc}") from exc
    cfg.insert_json5("mode", f'"{mode}"')
    cfg.insert_json5("scouting/multicast/enabled", "false")
    if connect:
        cfg.insert_json5("connect/endpoints", _json_list(connect))
    if listen:
        cfg.insert_json5("listen/endpoints", _json_list(listen))
    return cfg


def _json_list(items: Sequence[str]) -> str:
    return "[" + ",".join(f'"{s}"' for s in items) + "]"


HISTORY = 4
"""Plans kept per neighbour for ``SwarmBus.neighbours(not_after_s=...)``."""


def _declare_plan_publisher(session: Any, key: str) -> Any:
    """The one way a plan is published (SwarmBus and the latency benchmark both use it).

    Zenoh's defaults, batching included, on purpose: ``express=True`` (each message sent alone,
    never batched) was measured worse for plans (docs/zenoh.md "Plan publication"). In lockstep
    every companion publishes at once; batched, the router delivers that burst to each
    companion in a few reads, express in one read and one callback per plan: 2-3x the CPU
    per plan received, a slower gather of the step's plans, and plans dropped when an express
    message per batch slot fills Zenoh's queue (congestion control ``drop``).
    """
    return session.declare_publisher(key)


class PlanPublisher:
    """Put plan payloads on one aircraft's plan key exactly as :class:`SwarmBus` does, on a
    session of one's own (the latency benchmark's simulated aircraft)."""

    def __init__(self, session_owner: KeySubscriber, swarm: str, uav_id: int | str) -> None:
        self._pub = _declare_plan_publisher(session_owner.session, plan_key(swarm, uav_id))

    def put(self, payload: bytes) -> None:
        self._pub.put(payload)

    def close(self) -> None:
        self._pub.undeclare()


@dataclass
class BusStats:
    received: int = 0
    bad_payloads: int = 0
    published: int = 0
    last_error: str = ""
    by_uav: dict[int, int] = field(default_factory=dict)
    cut_dropped: int = 0
    """Plans dropped because the fault layer cut the link to their sender."""
    blocked: int = 0
    """Times :meth:`SwarmBus.wait_for_plans` found a plan missing after taking in all that had
    arrived, and blocked for the next sample."""


PLAN_QUEUE = 1 << 14
"""Plans a bus holds between two drains (a ring: the oldest go first when it is full, so that
Zenoh's receiving thread never blocks on a bus nobody drains). A companion drains at every
wake-up of its loop (every datagram from its autopilot, at least every
``companion.FLYING_SELECT_S``) and every step; the ring holds 165 steps of a 100-aircraft
swarm."""

WAKE_S = 0.1
"""Longest a :meth:`SwarmBus.wait_for_plans` stays blocked in Zenoh without looking at its
deadline and at :meth:`SwarmBus.interrupt` (a signal handler runs only between two)."""


class _Waker:
    """Ends a blocked wait for plans at least every ``WAKE_S``: a thread that puts an empty
    sample on the bus's own session-local key at every tick while a wait is blocked.

    Zenoh's blocking ``recv`` has no timeout, and the thread blocked in it (the companion's
    main thread) runs no signal handler until it returns. The thread ticks every ``WAKE_S``
    while waits block, and parks after a tick that saw none: arming a parked waker wakes it,
    arming a ticking one costs nothing, and an idle companion's waker sleeps (docs/zenoh.md
    "Taking plans in")."""

    def __init__(self, wake: Callable[[], None]) -> None:
        self._wake = wake
        self._mx = threading.Lock()
        self._unpark = threading.Event()
        self._parked = True
        self._armed = False
        self._blocked_since_tick = False
        self._closed = False
        self._thread: threading.Thread | None = None

    def arm(self) -> None:
        with self._mx:
            self._armed = self._blocked_since_tick = True
            if not self._parked:
                return
            self._parked = False
            if self._thread is None:
                self._thread = threading.Thread(target=self._run, name="plan-waker",
                                                daemon=True)
                self._thread.start()
            self._unpark.set()

    def disarm(self) -> None:
        self._armed = False

    def _run(self) -> None:
        while True:
            self._unpark.wait()
            self._unpark.clear()
            while not self._closed:
                time.sleep(WAKE_S)
                with self._mx:
                    if self._armed:
                        self._blocked_since_tick = True
                    elif not self._blocked_since_tick:
                        self._parked = True  # no wait blocked over a whole tick
                        break
                    else:
                        self._blocked_since_tick = False
                        continue
                self._wake()
            if self._closed:
                return

    def close(self) -> None:
        self._closed = True
        self._unpark.set()
        if self._thread is not None:
            self._thread.join(2 * WAKE_S + 1.0)


class SwarmBus:
    """One companion's view of the swarm: publish its plan, keep every neighbour's latest.

    Plans are taken in by the thread that asks for them (:meth:`wait_for_plans`,
    :meth:`neighbours`, :meth:`poll`), from a queue Zenoh fills without any Python thread:
    a plan that arrives costs no thread wake-up (docs/zenoh.md "Taking plans in"). Liveliness,
    commands and link cuts still come by callback, on Zenoh's threads.
    """

    def __init__(self, swarm: str, uav_id: int, *, mode: str = "client",
                 connect: Sequence[str] = (DEFAULT_ROUTER,), listen: Sequence[str] = (),
                 config_file: str | None = None, fault_keys: bool = False) -> None:
        self.swarm = swarm
        self.uav_id = uav_id
        self.stats = BusStats()
        self._lock = threading.Lock()
        self._interrupted = False
        self._plans: dict[int, NeighbourPlan] = {}
        self._history: dict[int, list[NeighbourPlan]] = {}
        """Each neighbour's last few plans: a step plans with the previous step's, even when a
        faster neighbour has already published the current one (determinism)."""
        self._alive: set[int] = set()
        self._cut: set[int] = set()
        """Peers whose link the fault layer cut: their plans and token are not seen."""
        self._commands: list[tuple[str, bytes]] = []
        self.session = zenoh.open(make_config(mode, connect, listen, config_file))
        self._pub = _declare_plan_publisher(self.session, plan_key(swarm, uav_id))
        self._status_pub = self.session.declare_publisher(status_key(swarm, uav_id))
        self._sub = self.session.declare_subscriber(plan_key(swarm, "*"),
                                                    zenoh.handlers.RingChannel(PLAN_QUEUE))
        # An empty sample on a key the plan subscriber matches, delivered in this session only:
        # what ends a wait blocked in the queue (a token, a link cut, the waker, interrupt()).
        self._wake_pub = self.session.declare_publisher(
            plan_key(swarm, f"wake{uav_id}"), allowed_destination=zenoh.Locality.SESSION_LOCAL)
        self._waker = _Waker(self._wake)
        self._cmd_sub = self.session.declare_subscriber(cmd_key(swarm, "**"), self._on_cmd)
        self._token = self.session.liveliness().declare_token(alive_key(swarm, uav_id))
        self._live_sub = self.session.liveliness().declare_subscriber(
            alive_key(swarm, "*"), self._on_alive, history=True
        )
        # Only for fault injection (aeroswarm chaos): a link cut is a filter at the receiver,
        # as a partition between two aircraft would look to each of them.
        self._fault_sub = (self.session.declare_subscriber(fault_key(swarm, "link_cut"),
                                                           self._on_link_cut)
                           if fault_keys else None)

    # -- plans in, on the asking thread -----------------------------------------------------
    def _wake(self) -> None:
        try:
            self._wake_pub.put(b"")
        except Exception:  # noqa: BLE001 - a closed session: nobody is waiting any more
            pass

    def _take(self, sample: Any) -> bool:
        """Store one sample's plan (the caller holds the lock). False for a wake-up."""
        payload = sample.payload.to_bytes()
        if not payload:
            return False  # _wake's: no plan
        try:
            plan = wire.decode(NeighbourPlan, payload)
        except wire.WireError as exc:
            self.stats.bad_payloads += 1
            self.stats.last_error = str(exc)
            log.warning("dropped a plan on %s: %s", sample.key_expr, exc)
            return False
        uav, t = plan.uav_id, plan.time_s
        if uav in self._cut:
            self.stats.cut_dropped += 1
            return False
        stats = self.stats
        stats.received += 1
        stats.by_uav[uav] = stats.by_uav.get(uav, 0) + 1
        if uav == self.uav_id:
            return True
        old = self._plans.get(uav)
        if old is None or t >= old.time_s:
            self._plans[uav] = plan
        hist = self._history.get(uav)
        if hist is None:
            self._history[uav] = [plan]
        else:
            if t >= hist[-1].time_s:  # in order, as a neighbour publishes them
                hist.append(plan)
            else:  # after every plan of the same time, as a stable sort puts it
                bisect.insort_right(hist, plan, key=_time_of)
            if len(hist) > HISTORY:
                del hist[0]
        return True

    def _drain(self) -> int:
        """Take in every sample waiting in the queue (the caller holds the lock)."""
        recv = self._sub.try_recv
        n = 0
        while (sample := recv()) is not None:
            self._take(sample)
            n += 1
        return n

    def poll(self) -> int:
        """Take in every plan that has arrived (no wait); how many samples were read."""
        with self._lock:
            return self._drain()

    # -- callbacks, on Zenoh's threads ------------------------------------------------------
    def _on_cmd(self, sample: Any) -> None:
        topic = str(sample.key_expr).rsplit("/cmd/", 1)[-1]
        with self._lock:
            self._commands.append((topic, bytes(sample.payload.to_bytes())))

    def _on_link_cut(self, sample: Any) -> None:
        try:
            d = json.loads(bytes(sample.payload.to_bytes()))
            a, b, cut = int(d["a"]), int(d["b"]), bool(d["cut"])
        except (ValueError, KeyError, TypeError) as exc:
            with self._lock:
                self.stats.bad_payloads += 1
                self.stats.last_error = f"link_cut: {exc!r}"
            log.warning("dropped a link_cut command: %r", exc)
            return
        if self.uav_id not in (a, b) or a == b:
            return
        peer = b if a == self.uav_id else a
        with self._lock:
            if cut:
                self._cut.add(peer)
                # What we had from it stays (its last plan, planned around as stale).
            else:
                self._cut.discard(peer)
        self._wake()
        log.warning("uav %d: link to uav %d %s by the fault layer", self.uav_id, peer,
                    "cut" if cut else "restored")

    def _on_alive(self, sample: Any) -> None:
        try:
            uav = int(str(sample.key_expr).rsplit("/", 1)[-1])
        except ValueError:
            return
        with self._lock:
            if sample.kind == zenoh.SampleKind.PUT:
                self._alive.add(uav)
            else:
                self._alive.discard(uav)
        self._wake()

    # -- the companion's side ---------------------------------------------------------------
    def publish(self, plan: NeighbourPlan) -> None:
        self._pub.put(wire.encode(plan))
        self.stats.published += 1

    def publish_status(self, status: DmpcStatus) -> None:
        """The outer step's internals, for the recorder and the GCS."""
        self._status_pub.put(wire.encode(status))

    def neighbours(self, not_after_s: float | None = None,
                   ahead_s: float = math.inf) -> dict[int, NeighbourPlan]:
        """Snapshot of every other aircraft's newest plan, or its newest stamped no later than
        ``not_after_s`` (the previous step's, in lockstep).

        A neighbour with only newer plans gets none (the first step: a faster neighbour's plan
        for this step would make the run depend on scheduling), unless even its oldest is more
        than ``ahead_s`` newer: no lockstep neighbour is that far ahead, only one whose host
        flew on alone through a partition; then its oldest plan, so that it is still avoided
        while the clocks close up again."""
        with self._lock:
            self._drain()
            if not_after_s is None:
                return dict(self._plans)
            out = {}
            for uav, hist in self._history.items():
                older = [p for p in hist if p.time_s <= not_after_s]
                if older:
                    out[uav] = older[-1]
                elif hist and hist[0].time_s > not_after_s + ahead_s:
                    out[uav] = hist[0]
            return out

    def alive(self) -> set[int]:
        """Aircraft whose liveliness token is present (this one included), less the cut ones."""
        with self._lock:
            return self._alive - self._cut

    def take_commands(self) -> list[tuple[str, bytes]]:
        with self._lock:
            out, self._commands = self._commands, []
        return out

    def wait_for_plans(self, min_time_s: float, timeout_s: float,
                       ready: Callable[[dict[int, NeighbourPlan], set[int]], bool | int] | None
                       = None) -> bool:
        """Block until every live neighbour's plan is at least ``min_time_s`` old-stamped.

        This is what makes a swarm run deterministic in lockstep: each companion plans with the
        same neighbour data whatever the scheduling. A neighbour that died drops its token and is
        not waited for; one that is alive but late makes this return False after ``timeout_s``
        (wall time) and the caller plans with the stale data, more carefully.

        ``ready(plans, live)`` replaces the check: True when done, else False or the id of
        the aircraft whose plan it waits on (either way checked again once more has arrived).
        The plans are taken in here, on the calling thread: it drains what has arrived, checks,
        and blocks in Zenoh's queue for the next sample; a token coming or going, a link cut,
        :meth:`interrupt` and, every ``WAKE_S``, the waker end the block, so the deadline and an
        interrupt are looked at at least that often.
        """

        def done() -> bool | int:
            live = self._alive - self._cut - {self.uav_id}
            if ready is not None:
                return ready(self._plans, live)
            for u in sorted(live):
                p = self._plans.get(u)
                if p is None or p.time_s < min_time_s:
                    return u
            return True

        deadline = time.monotonic() + timeout_s
        recv = self._sub.recv
        sample = None
        try:
            while True:
                with self._lock:
                    if sample is not None:
                        self._take(sample)
                    self._drain()
                    if done() is True:
                        return True
                if self._interrupted or time.monotonic() >= deadline:
                    return False
                self.stats.blocked += 1
                self._waker.arm()
                sample = recv()  # blocks, GIL released, until a plan or a wake-up comes
                self._waker.disarm()
        finally:
            self._waker.disarm()

    def interrupt(self) -> None:
        """End any wait_for_plans now and from now on (the process is stopping).

        Safe from a signal handler: it sets a flag, which the waiter looks at, and wakes it
        (a waiter on another thread at once; one on the signal's own thread, blocked in
        Zenoh, at the waker's next tick).
        """
        self._interrupted = True
        self._wake()

    def close(self) -> None:
        self._waker.close()
        for obj in (self._live_sub, self._token, self._cmd_sub, self._sub, self._pub,
                    self._status_pub, self._wake_pub, self._fault_sub):
            if obj is None:
                continue
            try:
                obj.undeclare()
            except Exception:  # noqa: BLE001 - closing best-effort; the session close follows
                pass
        self.session.close()


def _time_of(plan: NeighbourPlan) -> float:
    return plan.time_s


def publish_command(session_cfg: Any, swarm: str, topic: str, payload: bytes) -> None:
    """Open a short session and publish one ground command (used by ``aeroswarm gcs``)."""
    s = zenoh.open(session_cfg)
    try:
        s.put(cmd_key(swarm, topic), payload)
    finally:
        s.close()


def publish_link_cut(connect: Sequence[str], swarm: str, a: int, b: int, cut: bool) -> None:
    """Cut (or restore) the link between aircraft ``a`` and ``b`` for buses made with
    ``fault_keys=True`` (the fault-injection layer, gcs/chaos.py)."""
    s = zenoh.open(make_config("client", connect))
    try:
        s.put(fault_key(swarm, "link_cut"), json.dumps({"a": a, "b": b, "cut": cut}).encode())
    finally:
        s.close()


def run_router(listen: Sequence[str], stop: threading.Event, config_file: str | None = None,
               connect: Sequence[str] = ()) -> None:
    """Zenoh's own router mode in this process (what ``zenohd`` runs), until ``stop`` is set."""
    s = zenoh.open(make_config("router", connect=connect, listen=listen,
                               config_file=config_file))
    try:
        log.info("zenoh router listening on %s", ", ".join(listen))
        stop.wait()
    finally:
        s.close()


class KeySubscriber:
    """Raw payloads of every sample on some key expressions (the recorder's view of the bus).

    ``on_sample(key, payload)`` runs on Zenoh's threads; it must be quick and thread-safe.
    """

    def __init__(self, key_exprs: Sequence[str], on_sample: Callable[[str, bytes], None], *,
                 mode: str = "client", connect: Sequence[str] = (DEFAULT_ROUTER,),
                 config_file: str | None = None) -> None:
        self.session = zenoh.open(make_config(mode, connect, (), config_file))

        def cb(sample: Any) -> None:
            on_sample(str(sample.key_expr), bytes(sample.payload.to_bytes()))

        self._subs = [self.session.declare_subscriber(k, cb) for k in key_exprs]

    def close(self) -> None:
        for s in self._subs:
            try:
                s.undeclare()
            except Exception:  # noqa: BLE001 - closing best-effort; the session close follows
                pass
        self.session.close()


class KeyPublisher:
    """Put raw payloads on any key (tools and tests that publish without a companion)."""

    def __init__(self, *, mode: str = "client", connect: Sequence[str] = (DEFAULT_ROUTER,),
                 config_file: str | None = None) -> None:
        self.session = zenoh.open(make_config(mode, connect, (), config_file))

    def put(self, key: str, payload: bytes) -> None:
        self.session.put(key, payload)

    def close(self) -> None:
        self.session.close()



def host_key(swarm: str, host: str) -> str:
    """A launcher's liveliness token while its host's worlds fly (a swarm across hosts)."""
    return f"aeroswarm/{swarm}/host/{host}"


def run_key(swarm: str, topic: str) -> str:
    """Run control between the launchers of a swarm across hosts (the goal's stop step)."""
    return f"aeroswarm/{swarm}/run/{topic}"


class LaunchBus:
    """A launcher's Zenoh session, for a swarm spread over several hosts (docs/deploy.md).

    It sees which companions (``alive_key``) and which hosts (``host_key``) are present, holds
    this host's token, and passes run control (``run_key``) between the hosts' launchers, who
    reach each other only through the routers, as the companions do.
    """

    def __init__(self, swarm: str, host: str, *, connect: Sequence[str] = (DEFAULT_ROUTER,),
                 config_file: str | None = None) -> None:
        self.swarm = swarm
        self.host = host
        self._cond = threading.Condition()
        self._present: dict[str, set[str]] = {"alive": set(), "host": set()}
        self.session = zenoh.open(make_config("client", connect, (), config_file))
        self._token: Any = None
        self._subs: list[Any] = [
            self.session.liveliness().declare_subscriber(
                alive_key(swarm, "*"), lambda s: self._on_token("alive", s), history=True),
            self.session.liveliness().declare_subscriber(
                host_key(swarm, "*"), lambda s: self._on_token("host", s), history=True),
        ]

    def _on_token(self, kind: str, sample: Any) -> None:
        name = str(sample.key_expr).rsplit("/", 1)[-1]
        with self._cond:
            if sample.kind == zenoh.SampleKind.PUT:
                self._present[kind].add(name)
            else:
                self._present[kind].discard(name)
            self._cond.notify_all()

    def companions(self) -> set[int]:
        """Aircraft whose companion is alive, on any host."""
        with self._cond:
            return {int(u) for u in self._present["alive"] if u.isdigit()}

    def hosts(self) -> set[str]:
        """Hosts whose worlds are flying (or about to)."""
        with self._cond:
            return set(self._present["host"])

    def wait(self, done: Callable[[LaunchBus], bool], timeout_s: float) -> bool:
        """Block until ``done(self)`` holds or ``timeout_s`` (wall time) passes."""
        with self._cond:
            return self._cond.wait_for(lambda: done(self), timeout=timeout_s)

    def flying(self, on: bool) -> None:
        """Hold (True) or drop (False) this host's token."""
        if on and self._token is None:
            self._token = self.session.liveliness().declare_token(host_key(self.swarm, self.host))
        elif not on and self._token is not None:
            self._token.undeclare()
            self._token = None

    def put(self, topic: str, payload: bytes) -> None:
        self.session.put(run_key(self.swarm, topic), payload)

    def subscribe(self, topic: str, on_payload: Callable[[bytes], None]) -> None:
        """``on_payload`` runs on Zenoh's threads for every sample on ``run_key(topic)``."""
        self._subs.append(self.session.declare_subscriber(
            run_key(self.swarm, topic), lambda s: on_payload(bytes(s.payload.to_bytes()))))

    def close(self) -> None:
        for obj in [*self._subs, self._token]:
            try:
                if obj is not None:
                    obj.undeclare()
            except Exception:  # noqa: BLE001 - closing best-effort; the session close follows
                pass
        self.session.close()
