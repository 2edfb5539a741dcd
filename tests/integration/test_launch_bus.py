"""The launchers' Zenoh session of a swarm across hosts (LaunchBus), over two real routers: the
second connected to the first, as the hosts of docs/deploy.md."""

from __future__ import annotations

import threading
import time

from autopilot.swarm_bus import LaunchBus, SwarmBus, run_router
from tests.conftest import free_port_block


def test_launchers_on_two_routers_see_companions_hosts_and_the_stop_step(router):
    port = free_port_block(1)
    stop = threading.Event()
    second = threading.Thread(target=run_router,
                              args=([f"tcp/127.0.0.1:{port}"], stop), kwargs={"connect": [router]})
    second.start()
    time.sleep(0.3)
    a = LaunchBus("lb", "a", connect=[router])
    b = LaunchBus("lb", "b", connect=[f"tcp/127.0.0.1:{port}"])
    comps = [SwarmBus("lb", 0, connect=[router]),
             SwarmBus("lb", 1, connect=[f"tcp/127.0.0.1:{port}"])]
    got: list[bytes] = []
    try:
        b.subscribe("stop", got.append)
        a.flying(True)
        b.flying(True)
        for bus in (a, b):
            assert bus.wait(lambda x: x.companions() == {0, 1} and x.hosts() == {"a", "b"}, 10)
        a.put("stop", b'{"stop_step": 1200}')
        deadline = time.monotonic() + 5
        while not got and time.monotonic() < deadline:
            time.sleep(0.02)
        assert got == [b'{"stop_step": 1200}']
        # A host's worlds done: its token goes, its companions stay.
        a.flying(False)
        assert b.wait(lambda x: x.hosts() == {"b"}, 10)
        assert b.companions() == {0, 1}
        comps.pop().close()
        assert a.wait(lambda x: x.companions() == {0}, 10)
    finally:
        for c in comps:
            c.close()
        a.close()
        b.close()
        stop.set()
        second.join(5)
