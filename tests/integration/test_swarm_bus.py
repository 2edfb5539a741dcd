"""Real Zenoh sessions over loopback: a router in router mode and companions as clients."""

from __future__ import annotations

import dataclasses
import time

import zenoh

from autopilot.msg import wire
from autopilot.msg.dmpc import NeighbourPlan
from autopilot.swarm_bus import (
    KeySubscriber,
    PlanPublisher,
    SwarmBus,
    make_config,
    plan_key,
    publish_link_cut,
)


def plan(uav: int, t: float) -> NeighbourPlan:
    return NeighbourPlan(uav, t, (uav * 100.0, 0.0), (30.0, 0.0), (uav * 100.0 + 600.0, 0.0),
                         t + 19.0, (30.0, 0.0), 12.0, 1.6)




def test_plans_reach_every_neighbour_and_dead_ones_drop_out(router):
    buses = [SwarmBus("t1", i, connect=[router]) for i in range(3)]
    try:
        assert buses[0].wait_for_plans(0.0, 5.0, ready=lambda p, live: len(live) == 2)
        for b in buses:
            b.publish(plan(b.uav_id, 1.0))
        assert all(b.wait_for_plans(1.0, 5.0) for b in buses)
        got = buses[0].neighbours()
        assert set(got) == {1, 2} and got[2] == plan(2, 1.0)
        # A companion that dies takes its liveliness token with it: nobody waits for it.
        buses[2].close()
        assert buses[0].wait_for_plans(0.0, 5.0, ready=lambda p, live: live == {1})
        buses[1].publish(plan(1, 2.0))
        assert buses[0].wait_for_plans(2.0, 5.0)
    finally:
        for b in buses[:2]:
            b.close()


def test_a_bad_payload_is_counted_not_raised(router):
    bus = SwarmBus("t2", 0, connect=[router])
    other = zenoh.open(make_config("client", connect=[router]))
    try:
        time.sleep(0.3)
        other.put(plan_key("t2", 5), b'{"uav_id": 5, "time_s": NaN}')
        other.put(plan_key("t2", 6), b"\xff\xfe not json")
        deadline = time.monotonic() + 5
        while bus.stats.bad_payloads < 2 and time.monotonic() < deadline:
            time.sleep(0.05)
            bus.poll()  # plans (good or bad) are taken in by the asking thread
        assert bus.stats.bad_payloads == 2
        assert bus.neighbours() == {}
    finally:
        other.close()
        bus.close()


def test_swarms_do_not_hear_each_other(router):
    a = SwarmBus("alpha", 0, connect=[router])
    b = SwarmBus("beta", 1, connect=[router])
    try:
        time.sleep(0.3)
        b.publish(plan(1, 1.0))
        time.sleep(0.5)
        assert a.neighbours() == {} and a.alive() == {0}
    finally:
        a.close()
        b.close()


def test_a_step_plans_with_the_previous_steps_plans_even_if_newer_ones_arrived(router):
    a = SwarmBus("t4", 0, connect=[router])
    b = SwarmBus("t4", 1, connect=[router])
    try:
        assert a.wait_for_plans(0.0, 5.0, ready=lambda p, live: live == {1})
        time.sleep(0.3)  # b's subscriptions reach the router too
        b.publish(plan(1, 1.0))
        b.publish(plan(1, 2.0))  # b is faster and already planned step 2
        assert a.wait_for_plans(2.0, 5.0)
        assert a.neighbours(not_after_s=2.0 - 1e-6)[1].time_s == 1.0
        assert a.neighbours()[1].time_s == 2.0
        assert a.neighbours(not_after_s=0.5) == {}
    finally:
        a.close()
        b.close()


def test_a_neighbour_far_ahead_in_time_is_kept_but_one_step_ahead_is_not(router):
    # After a partition between hosts, one side's simulated clock is far ahead: its plans are
    # all newer than our step, and it must still be avoided (its oldest plan); a lockstep
    # neighbour one step ahead must not be used (determinism).
    a = SwarmBus("t5", 0, connect=[router])
    b = SwarmBus("t5", 1, connect=[router])
    try:
        assert a.wait_for_plans(0.0, 5.0, ready=lambda p, live: live == {1})
        time.sleep(0.3)
        b.publish(plan(1, 11.0))
        b.publish(plan(1, 12.0))
        assert a.wait_for_plans(12.0, 5.0)
        assert a.neighbours(not_after_s=10.5, ahead_s=1.5) == {}  # 0.5 s ahead: lockstep
        assert a.neighbours(not_after_s=5.0, ahead_s=1.5)[1].time_s == 11.0  # far ahead
        assert a.neighbours(not_after_s=5.0) == {}  # without ahead_s: as before
    finally:
        a.close()
        b.close()


def test_a_signal_ends_a_wait_for_a_silent_neighbour_at_once(router):
    # A companion stopping on SIGTERM while it waits out a live but silent neighbour: the
    # handler only calls interrupt(); the 30 s wait must end then, not when it times out.
    import signal

    a, b = SwarmBus("t5", 0, connect=[router]), SwarmBus("t5", 1, connect=[router])
    old = signal.signal(signal.SIGALRM, lambda *_: a.interrupt())
    try:
        assert a.wait_for_plans(0.0, 5.0, ready=lambda p, live: live == {1})
        signal.setitimer(signal.ITIMER_REAL, 0.3)
        t0 = time.monotonic()
        assert a.wait_for_plans(1.0, 30.0) is False  # b is alive and never publishes
        assert time.monotonic() - t0 < 5.0
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0.0)
        signal.signal(signal.SIGALRM, old)
        a.close()
        b.close()


def test_a_link_cut_hides_the_pair_from_each_other_until_restored(router):
    # The fault layer's Zenoh-level link cut (aeroswarm chaos, link_cut): obeyed only by buses
    # made with fault_keys=True; the cut pair drop each other's plans and token, others don't.
    buses = [SwarmBus("t6", i, connect=[router], fault_keys=i < 2) for i in range(3)]
    plain = SwarmBus("t6", 3, connect=[router])
    try:
        assert buses[0].wait_for_plans(0.0, 5.0, ready=lambda p, live: len(live) == 3)
        publish_link_cut([router], "t6", 1, 0, True)
        assert buses[0].wait_for_plans(0.0, 5.0, ready=lambda p, live: 1 not in live)
        assert buses[1].wait_for_plans(0.0, 5.0, ready=lambda p, live: 0 not in live)
        for b in (*buses, plain):
            b.publish(plan(b.uav_id, 1.0))
        # Every live, uncut neighbour's plan arrives; the cut one's is dropped and counted.
        assert buses[0].wait_for_plans(1.0, 5.0)
        assert buses[2].wait_for_plans(1.0, 5.0)
        time.sleep(0.3)
        assert set(buses[0].neighbours()) == {2, 3} and set(buses[1].neighbours()) == {2, 3}
        assert buses[0].stats.cut_dropped == 1 and buses[1].stats.cut_dropped == 1
        assert set(buses[2].neighbours()) == {0, 1, 3}
        assert buses[0].alive() == {0, 2, 3} and buses[2].alive() == {0, 1, 2, 3}
        # A bus without fault keys ignores the cut.
        publish_link_cut([router], "t6", 3, 2, True)
        time.sleep(0.3)
        assert set(plain.neighbours()) == {0, 1, 2}
        publish_link_cut([router], "t6", 0, 1, False)
        assert buses[0].wait_for_plans(0.0, 5.0, ready=lambda p, live: 1 in live)
        buses[1].publish(plan(1, 2.0))
        assert buses[0].wait_for_plans(0.0, 5.0, ready=lambda p, live: 1 in p
                                       and p[1].time_s == 2.0)
    finally:
        for b in (*buses, plain):
            b.close()


def test_plans_out_of_order_keep_the_newest_few_by_time_later_arrival_winning_ties(router):
    # A neighbour's plans arrive in its publishing order, which a restarted or lagging sender
    # may not keep in time; the history stays sorted by time_s (ties: the later arrival after)
    # and keeps the newest HISTORY, whatever the order.
    a = SwarmBus("t7", 0, connect=[router])
    b = SwarmBus("t7", 1, connect=[router])
    try:
        assert a.wait_for_plans(0.0, 5.0, ready=lambda p, live: live == {1})
        time.sleep(0.3)  # b's subscriptions reach the router too
        tie = dataclasses.replace(plan(1, 6.0), radius_m=2.5)
        sent = [plan(1, t) for t in (3.0, 1.0, 2.0, 5.0, 4.0, 0.5, 6.0)] + [tie]
        for p in sent:
            b.publish(p)
        deadline = time.monotonic() + 5
        while a.stats.by_uav.get(1, 0) < len(sent) and time.monotonic() < deadline:
            time.sleep(0.02)
            a.poll()
        assert a.stats.by_uav[1] == len(sent)
        assert a.neighbours()[1] == tie
        assert a.neighbours(not_after_s=6.0)[1] == tie
        assert a.neighbours(not_after_s=5.5)[1] == plan(1, 5.0)
        assert a.neighbours(not_after_s=4.5)[1] == plan(1, 4.0)
        # the newest four are 4, 5, 6, 6: 3 and older are gone
        assert a.neighbours(not_after_s=3.9) == {}
    finally:
        a.close()
        b.close()


def test_a_plan_publisher_publishes_as_a_swarm_bus_does(router):
    # The latency benchmark's aircraft (KeySubscriber + PlanPublisher) reach a real SwarmBus.
    a = SwarmBus("t8", 0, connect=[router])
    got: list[str] = []
    sub = KeySubscriber([plan_key("t8", "*")], lambda k, p: got.append(k), connect=[router])
    pub = PlanPublisher(sub, "t8", 3)
    try:
        time.sleep(0.5)
        pub.put(wire.encode(plan(3, 1.0)))
        deadline = time.monotonic() + 5
        while 3 not in a.neighbours() and time.monotonic() < deadline:
            time.sleep(0.02)
        assert a.neighbours() == {3: plan(3, 1.0)} and got == [plan_key("t8", 3)]
    finally:
        pub.close()
        sub.close()
        a.close()


def test_plans_already_in_are_taken_without_blocking_and_a_missing_one_times_out(router):
    a, b = SwarmBus("t9", 0, connect=[router]), SwarmBus("t9", 1, connect=[router])
    try:
        assert a.wait_for_plans(0.0, 5.0, ready=lambda p, live: live == {1})
        b.publish(plan(1, 1.0))
        deadline = time.monotonic() + 5
        while 1 not in a.neighbours() and time.monotonic() < deadline:
            time.sleep(0.02)
        blocked = a.stats.blocked
        assert a.wait_for_plans(1.0, 5.0)
        assert a.stats.blocked == blocked  # found in the queue: no blocking recv
        # b alive, its plan for 2.0 never comes: the blocked wait ends at its deadline (the
        # waker ends each block within WAKE_S), not later.
        t0 = time.monotonic()
        assert a.wait_for_plans(2.0, 0.5) is False
        assert 0.5 <= time.monotonic() - t0 < 2.0
        assert a.stats.blocked > blocked
    finally:
        a.close()
        b.close()


def test_a_bus_wakes_its_own_wait_without_telling_anyone(router):
    # The wake-ups are empty samples on the bus's own plan-space key, session-local: another
    # session subscribed to every plan hears the plans, never them.
    heard: list[tuple[str, bytes]] = []
    spy = KeySubscriber([plan_key("t10", "*")], lambda k, p: heard.append((k, p)),
                        connect=[router])
    a, b = SwarmBus("t10", 0, connect=[router]), SwarmBus("t10", 1, connect=[router])
    try:
        time.sleep(0.3)
        assert a.wait_for_plans(0.0, 5.0, ready=lambda p, live: live == {1})
        assert a.wait_for_plans(1.0, 0.35) is False  # blocked, woken by the waker
        b.publish(plan(1, 1.0))
        assert a.wait_for_plans(1.0, 5.0)
        time.sleep(0.5)
        assert [k for k, _ in heard] == [plan_key("t10", 1)]
        assert all(p for _, p in heard)
        assert a.stats.bad_payloads == 0
    finally:
        for c in (a, b, spy):
            c.close()
