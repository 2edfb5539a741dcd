"""The world losing one autopilot over real TCP (SIM_LINK_LOSS): a closed link and a silent one
are named, counted and left behind, and the other aircraft are stepped on without them."""

from __future__ import annotations

import threading

import pytest

from sim.errors import SimError
from tests.integration.test_hil_link import HIL_HZ, Responder, make_world


def _run(base: int, duration_s: float, silent_after: dict[int, int], close: bool,
         **params: float):
    """The world in this thread, one responder thread per aircraft (the world listens from its
    construction on, so the responders connect before it runs)."""
    world = make_world(3, base, **params)
    rs = [Responder(base + i, i + 1, silent_after=silent_after.get(i, -1)) for i in range(3)]
    threads = [threading.Thread(target=_closing(r) if close and i in silent_after else r.serve)
               for i, r in enumerate(rs)]
    for t in threads:
        t.start()
    result: dict[str, object] = {}
    try:
        result["report"] = world.run(duration_s)
    except SimError as exc:
        result["error"] = exc
    finally:
        world.close()
        for t in threads:
            t.join(15)
    return world, rs, result


def _closing(r: Responder):
    """Answer ``silent_after`` steps, then close the socket at once, as a kill -9 does."""

    def serve() -> None:
        r.sock.settimeout(10)
        try:
            while len(r.sensor_times) < r.silent_after:
                data = r.sock.recv(65536)
                for m in r.rx.parse_buffer(data) or []:
                    if m.get_type() == "HIL_SENSOR":
                        r.sensor_times.append(m.time_usec)
                        r.sock.sendall(r.reply(m.time_usec))
        finally:
            r.sock.close()
    return serve


@pytest.mark.parametrize("close", [True, False], ids=["closed", "silent"])
def test_a_lost_autopilot_is_named_and_left_behind(port_block, close):
    base = port_block(3)
    world, rs, result = _run(base, 1.0, {2: 20}, close, SIM_LINK_LOSS=1, SIM_REPLY_TMO_S=0.3)
    assert "error" not in result, result
    rep = world.last_report
    assert rep.stopped_by == "duration" and rep.steps == 120
    assert list(rep.lost_links) == [2], rep.lost_links
    lost = rep.lost_links[2]
    assert "autopilot 2" in str(lost["reason"])
    assert ("closed the link" in str(lost["reason"])) == close, lost
    # Lost right after its last answer; the others answered every exchange to the end.
    n = len(rs[0].sensor_times)
    assert len(rs[1].sensor_times) == n and n >= HIL_HZ  # 1 s of exchanges
    assert len(rs[2].sensor_times) in (20, 21) and lost["time_s"] <= 21 / HIL_HZ


def test_without_sim_link_loss_the_world_stops_and_names_it(port_block):
    base = port_block(3)
    _, _, result = _run(base, 1.0, {2: 20}, True, SIM_LINK_LOSS=0, SIM_REPLY_TMO_S=0.3)
    assert isinstance(result.get("error"), SimError), result
    assert "autopilot 2" in str(result["error"])
