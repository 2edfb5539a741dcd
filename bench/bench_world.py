"""World steps per second with the HIL link in lockstep against a trivial responder process."""

from __future__ import annotations

import statistics
import subprocess
import sys
import time
from pathlib import Path

from autopilot.geo import GeoOrigin
from autopilot.params import ParamStore
from sim.airframe import Airframe, InitialCondition
from sim.world import PARAMS, World, WorldConfig

HERE = Path(__file__).parent


def jsbsim_alone(seconds: float = 20.0) -> float:
    """Airframe steps per second of JSBSim alone, no sensors, no link."""
    af = Airframe(GeoOrigin(41.1, 14.2, 50.0), InitialCondition((0, 0, -300), 0, 30), 1 / 120)
    n = round(seconds * 120)
    t = time.perf_counter()
    af.step(n)
    dt = time.perf_counter() - t
    af.close()
    return n / dt


def lockstep(n: int, sim_s: float, base_port: int, repeats: int = 3) -> dict[str, float]:
    """Run the world with ``n`` airframes for ``sim_s`` simulated seconds, ``repeats`` times."""
    rtf = []
    for r in range(repeats):
        port = base_port + 100 * r
        ics = [InitialCondition((0.0, 200.0 * i, -300.0), 0.0, 30.0) for i in range(n)]
        world = World(WorldConfig(GeoOrigin(41.1, 14.2, 50.0), ics, base_port=port,
                                  params=ParamStore(PARAMS)))
        resp = subprocess.Popen([sys.executable, str(HERE / "hil_responder.py"), "127.0.0.1",
                                 str(port), str(n)])
        try:
            rep = world.run(sim_s)
        finally:
            world.close()
            resp.wait(10)
        rtf.append(rep.real_time_factor)
    rate = 120
    return {
        "airframes": n,
        "sim_s": sim_s,
        "rtf_median": statistics.median(rtf),
        "rtf_min": min(rtf),
        "rtf_max": max(rtf),
        "world_steps_per_s": statistics.median(rtf) * rate,
        "airframe_steps_per_s": statistics.median(rtf) * rate * n,
    }


def run(quick: bool = False) -> dict[str, object]:
    sizes = [1, 5, 20, 50, 100]
    out: dict[str, object] = {"jsbsim_alone_steps_per_s": jsbsim_alone(5 if quick else 20),
                              "hil_hz": int(PARAMS.defaults()["SIM_HIL_HZ"])}
    out["lockstep"] = [
        lockstep(n, (5.0 if quick else 20.0) if n <= 5 else (2.0 if quick else 5.0), 31000 + 10 * i)
        for i, n in enumerate(sizes)
    ]
    return out


if __name__ == "__main__":
    import json

    print(json.dumps(run("--quick" in sys.argv), indent=1))


def markdown(res: dict, prev: dict | None) -> str:
    from report import pair

    p_by_n = {r["airframes"]: r for r in (prev or {}).get("lockstep", [])}
    lines = [
        "## World: airframe steps per second (issue 2)",
        "",
        "The world with N JSBSim airframes at 120 Hz, each on its own TCP HIL link in lockstep "
        f"(`SIM_HIL_HZ` = {res.get('hil_hz', 60)}: one exchange per "
        f"{120 // int(res.get('hil_hz', 60))} physics steps) against a trivial "
        "responder process (`bench/hil_responder.py`) that answers every HIL_SENSOR at once. "
        "Target: 5 airframes at 120 Hz at least 50x real time on one core. Steps per second "
        "count physics steps.",
        "",
        "JSBSim alone (one airframe, no sensors, no link): "
        + pair((prev or {}).get("jsbsim_alone_steps_per_s"), res["jsbsim_alone_steps_per_s"],
               "{:,.0f}") +
        " steps/s.",
        "",
        "| airframes | real-time factor (median, min..max) | world steps/s | airframe steps/s |",
        "| --- | --- | --- | --- |",
    ]
    for r in res["lockstep"]:
        p = p_by_n.get(r["airframes"])
        lines.append(
            f"| {r['airframes']} | {pair(p and p['rtf_median'], r['rtf_median'])} "
            f"({r['rtf_min']:.1f}..{r['rtf_max']:.1f}) | "
            f"{pair(p and p['world_steps_per_s'], r['world_steps_per_s'], '{:,.0f}')} | "
            f"{pair(p and p['airframe_steps_per_s'], r['airframe_steps_per_s'], '{:,.0f}')} |"
        )
    return "\n".join(lines)
