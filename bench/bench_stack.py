"""Full stack: real-time factor of `aeroswarm run` (world, N autopilots, N companions, router,
recorder, all separate processes) for growing swarms, where the CPU goes, and memory.

1 to 20 aircraft fly the line-abreast scenario below; 50 and 100 fly generated scenarios
(`aeroswarm gen-scenario`, one V per 20 aircraft, one obstacle per 10). Every size splits the
world over ``auto_worlds(n)`` processes, `aeroswarm run`'s default (``--worlds auto``). A
second, shorter run per profiled size runs every process under cProfile (AEROSWARM_PROFILE)
for "where the time goes".

    .venv/bin/python bench/bench_stack.py [--quick] [--sizes 50,100] [--duration 20]
        [--worlds K] [--offset 2000]
"""

from __future__ import annotations

import itertools
import json
import math
import pstats
import subprocess
import tempfile
import time
from pathlib import Path

from autopilot.companion import PARAMS as COMPANION_PARAMS
from autopilot.scenario import loads
from autopilot.scenario_gen import GenSpec, generate, to_toml
from gcs.launcher import Launcher, Ports, auto_worlds

ROOT = Path(__file__).parents[1]


def scenario(n: int, duration_s: float) -> str:
    """A formation of n aircraft on a line abreast behind the leader, one obstacle ahead."""
    rows = [f'[[uav]]\nid = {i}\nposition_ne_m = [{-150.0 * ((i + 1) // 2):.1f}, '
            f'{(1 if i % 2 else -1) * 150.0 * ((i + 1) // 2):.1f}]\n' for i in range(n)]
    slots = [f'[[formation.slot]]\nuav = {i}\nl_m = {150.0 * ((i + 1) // 2) * math.sqrt(2):.1f}'
             f'\nalpha_deg = {135.0 if i % 2 else -135.0}\n' for i in range(1, n)]
    return f"""name = "bench{n}"
seed = 1
[origin]
lat_deg = 41.1
lon_deg = 14.2
alt_m = 50.0
[[obstacles]]
centre_ne_m = [2500.0, 600.0]
radius_m = 300.0
[goal]
ne_m = [20000.0, 0.0]
[start]
altitude_m = 300.0
airspeed_m_s = 30.0
{''.join(rows)}
[formation]
leader = 0
{''.join(slots)}
[stop]
max_time_s = {duration_s}
on_goal = false
"""


GENERATED_FROM = 50
"""Swarms this big fly a generated scenario (several V groups, many obstacles)."""

KINDS = {"world": "world", "autopilots": "autopilot", "companions": "companion",
         "recorder": "recorder", "router": "router"}
"""Row name -> process-name prefix."""


def big_scenario(n: int) -> str:
    """A generated swarm: one V per 20 aircraft abreast, one obstacle per 10 (the run's length
    is the launcher's ``duration_s``)."""
    text = to_toml(generate(GenSpec(n, max(1, n // 20), n // 10, seed=1, name=f"bench{n}")))
    text = text.replace("on_goal = true", "on_goal = false")
    # 200 processes on two cores: a step can take seconds of wall time when every companion
    # plans at once, so the wall-clock timeouts are raised (simulated time is unaffected).
    return text + ("\n[params.sim]\nSIM_REPLY_TMO_S = 120.0\nSIM_CONN_TMO_S = 300.0\n"
                   "[params.autopilot]\nAP_CMP_WAIT_S = 120.0\n"
                   "[params.companion]\nDMPC_NBR_WAIT_S = 60.0\n")


def flown_scenario(n: int, duration_s: float) -> str:
    """The scenario text a stack run of n aircraft flies."""
    return big_scenario(n) if n >= GENERATED_FROM else scenario(n, duration_s)


def _starts(n: int) -> list[tuple[float, float]]:
    """Where the n-aircraft run's aircraft start (north, east m)."""
    return [u.position_ne_m for u in loads(flown_scenario(n, 20.0)).uavs]


def neighbours_in_cutoff(n: int) -> float:
    """Mean number of other aircraft within DMPC_CUTOFF_M (its default) of each one at the
    start of the n-aircraft run: the neighbours a companion plans around, as against the
    n - 1 whose plans it takes in."""
    cut = float(COMPANION_PARAMS.defaults()["DMPC_CUTOFF_M"])
    starts = _starts(n)
    near = sum(1 for a, b in itertools.permutations(starts, 2)
               if math.dist(a, b) <= cut)
    return near / len(starts)


def stack(n: int, duration_s: float, offset: int, worlds: int | None = None,
          profile: bool = False) -> dict[str, object]:
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / f"bench{n}.toml"
        path.write_text(flown_scenario(n, duration_s))
        k = auto_worlds(n) if worlds is None else worlds  # aeroswarm run's default
        prof_dir = Path(d) / "prof" if profile else None
        t0 = time.monotonic()
        la = Launcher(str(path), Path(d) / "out", ports=Ports(offset=offset, gcs=27550 + offset),
                      progress=False, duration_s=duration_s, worlds=k, profile_dir=prof_dir)
        res = la.run()
        wall = time.monotonic() - t0
        if prof_dir is not None:
            return {"uavs": n, "worlds": k, "sim_s": duration_s, "profile": _profiles(prof_dir)}
        w = res.world_report
        cpu = {k: v - res.cpu_start_s.get(k, 0.0) for k, v in res.cpu_s.items()}

        def kind(prefix: str) -> float:
            return sum(v for k, v in cpu.items() if k.startswith(prefix))

        def mem(prefix: str, what: str) -> list[float]:
            return [m[what] for k, m in res.mem_mb.items() if k.startswith(prefix) and what in m]

        sim_s = float(w.get("sim_time_s", 0.0))
        tau_s = 1.0  # DMPC_TAU: one companion step per aircraft per simulated second
        comp_steps = n * sim_s / tau_s
        # The second half of the flight, free of warm-up (first solves), when sampled.
        per_step_2nd = math.nan
        if la.cpu_mid is not None and sim_s > la.cpu_mid[0]:
            t_mid, mid = la.cpu_mid
            c2 = sum(v - mid.get(k, v) for k, v in res.cpu_s.items() if k.startswith("companion"))
            per_step_2nd = 1000 * c2 / (n * (sim_s - t_mid) / tau_s)
        return {"cpu_s": {name: kind(prefix) for name, prefix in KINDS.items()},
                "cpu_flight_only": True,
                "rss_mb": {name: _mean(mem(prefix, "rss")) for name, prefix in KINDS.items()},
                "pss_total_mb": sum(sum(mem(prefix, "pss")) for prefix in KINDS.values()),
                "uavs": n, "worlds": k, "sim_s": sim_s,
                "world_wall_s": float(w.get("wall_time_s", math.nan)),
                "rtf": _num(w.get("real_time_factor")), "total_wall_s": wall,
                "dmpc_step_p50_ms": _num((res.summary.get("dmpc_step_ms") or {}).get("p50")),
                "companion_cpu_ms_per_step_all": (1000 * kind("companion") / comp_steps
                                                  if comp_steps else math.nan),
                "companion_cpu_ms_per_step": per_step_2nd,
                "min_separation_m": _num(res.summary.get("min_separation_m"))}


def zenoh_idle_ms_per_wall_s(port: int, seconds: float = 8.0) -> float:
    """CPU of one idle companion bus (a :class:`SwarmBus`: its Zenoh client session, its
    subscriptions and liveliness token) per wall second, through a router of its own: the part
    of every companion's cost that follows the wall clock rather than its steps (Zenoh's
    runtime threads wake on timers whether or not anything is published)."""
    from bench_links import _cli, _wait_listening

    from autopilot.swarm_bus import SwarmBus

    ep = f"tcp/127.0.0.1:{port}"
    router = subprocess.Popen(_cli("--log-level", "WARNING", "router", "--listen", ep))
    try:
        _wait_listening(port, router)
        bus = SwarmBus("idlebench", 0, connect=[ep])
        try:
            time.sleep(1.0)  # connected, declarations settled
            c0, w0 = time.process_time(), time.monotonic()
            time.sleep(seconds)
            return 1000 * (time.process_time() - c0) / (time.monotonic() - w0)
        finally:
            bus.close()
    finally:
        router.terminate()
        router.wait(10)


def _mean(v: list[float]) -> float:
    return sum(v) / len(v) if v else math.nan


WAITS = ("poll' of 'select", "select' of 'select", "time.sleep", "acquire' of '_thread",
         "recv_into", "recvfrom", "accept' of")
"""Builtins in which a process waits for others (blocking calls), not works."""
STARTUP = ("builtins.compile", "builtins.exec", "_imp.create_dynamic", "<frozen importlib")
"""Entries that belong to start-up (imports), shown as one figure."""


def _profiles(prof_dir: Path, top: int = 6) -> dict[str, dict[str, object]]:
    """Per process kind, over all its processes (main threads; Zenoh's callbacks run on its own
    threads and are not seen): seconds per process spent waiting, in start-up (imports) and
    working, and the working functions with the most own time."""
    out: dict[str, dict[str, object]] = {}
    for name, prefix in KINDS.items():
        files = sorted(str(p) for p in prof_dir.glob(f"{prefix}*.prof"))
        if not files:
            continue
        st = pstats.Stats(*files)
        n = len(files)
        rows = [(_fn(key), v[2], v[3]) for key, v in st.stats.items()]  # type: ignore[attr-defined]
        wait = sum(tt for fn, tt, _ in rows if any(w in fn for w in WAITS))
        imports = max((ct for fn, _, ct in rows if fn.endswith("_find_and_load")), default=0.0)
        busy = [(fn, tt) for fn, tt, _ in rows
                if not any(w in fn for w in WAITS + STARTUP)]
        work = sum(tt for _, tt in busy)
        busy.sort(key=lambda r: -r[1])
        out[name] = {"wait_s": round(wait / n, 3), "startup_s": round(imports / n, 3),
                     "work_s": round(work / n, 3),
                     "top": [[fn, round(tt / n, 3), round(100 * tt / work, 1) if work else 0.0]
                             for fn, tt in busy[:top]]}
    return out


def _fn(key: tuple[str, int, str]) -> str:
    file, line, func = key
    if file == "~":
        return func  # a builtin, e.g. <method 'poll' of 'select.epoll' objects>
    parts = Path(file).parts
    short = "/".join(parts[parts.index("site-packages") + 1:] if "site-packages" in parts
                     else parts[-2:])
    return f"{short}:{line} {func}"


def _num(v: object) -> float:
    return float(v) if isinstance(v, int | float) else math.nan


REPEATED = (5, 50)
"""Sizes with a target (the paper's 5 aircraft at 20x, 50 at 1x): run three times."""


def run(quick: bool = False, sizes: list[int] | None = None, duration_s: float | None = None,
        worlds: int | None = None, offset: int = 2000,
        profile_sizes: tuple[int, ...] = (5,)) -> dict[str, object]:
    sizes = sizes or ([1, 5, 10] if quick else [1, 5, 10, 20, 50, 100])
    dur = duration_s or (30.0 if quick else 60.0)
    # 50 and 100 aircraft take minutes to start and fly below real time: 20 s of flight keeps
    # `make bench` near 20 minutes (the companions' per-step figure uses the second half).
    rows = []
    for k, n in enumerate(sizes):
        d = dur if (duration_s or n < 50) else min(dur, 20.0)
        # The targets' sizes three times: one run of a swarm on two shared cores spreads by
        # 10-30 % (three runs of session 8: 5 aircraft 17.8, 12.1, 16.8x). The median run stands
        # for the size; the others' real-time factors go beside it.
        runs = [stack(n, d, offset + 200 * k + 1100 * rep, worlds)
                for rep in range(1 if quick or n not in REPEATED else 3)]
        runs.sort(key=lambda r: _num(r["rtf"]))
        row = runs[len(runs) // 2]
        row["rtf_runs"] = [r["rtf"] for r in runs]
        rows.append(row)
    # Profiling slows every process (cProfile), so it is a separate, shorter run.
    prof = [stack(n, min(dur, 20.0), offset + 200 * (len(sizes) + k), worlds, profile=True)
            for k, n in enumerate(s for s in sizes if s in profile_sizes)]
    return {"stack": rows, "profiles": prof,
            "zenoh_idle_ms_per_wall_s": zenoh_idle_ms_per_wall_s(7447 + offset + 90)}


def markdown(res: dict, prev: dict | None) -> str:
    from report import pair

    def spread(r: dict) -> str:
        runs = r.get("rtf_runs") or []
        if len(runs) < 2:
            return "1 run"
        return f"median of {len(runs)} ({min(runs):.2f}..{max(runs):.2f})"

    p_by = {r["uavs"]: r for r in (prev or {}).get("stack", [])}
    rows = res["stack"]
    lines = ["## Full stack: real-time factor (issue 5, issue 7)", "",
             "`aeroswarm run` with every part a separate process on this 2-core machine, in "
             "lockstep (companions included). 1-20 aircraft fly a line-abreast formation; 50 and "
             "100 a generated scenario (`aeroswarm gen-scenario`, one V per 20 aircraft, one "
             "obstacle per 10). The world is split over the given number of processes, "
             "`aeroswarm run`'s default `--worlds auto` (one per core, at most one per aircraft: "
             "2 here from 2 aircraft on; the runs before session 8 used one world up to 20 "
             "aircraft). Two worlds are two lockstep barriers whose waits overlap; the total CPU "
             "per simulated second in the next table still bounds the real-time factor. The "
             "targets' sizes (5 and 50 aircraft) fly three times: the median run's figures "
             "stand in every table, the three real-time factors beside them. Targets: the "
             "paper scenario (5 aircraft) at 20x real time or better; 50 "
             "aircraft at 1x or better.", "",
             "| aircraft | worlds | simulated s | world wall s | real-time factor | "
             "runs (min..max) | DMPC step p50 ms |", "| --- | --- | --- | --- | --- | --- | --- |"]
    for r in rows:
        p = p_by.get(r["uavs"])
        w = str(r.get("worlds", 1))
        if p and p.get("worlds", 1) != r.get("worlds", 1):
            w = f"{p.get('worlds', 1)} -> {w}"
        lines.append(f"| {r['uavs']} | {w} | {r['sim_s']:.0f} | "
                     f"{r['world_wall_s']:.1f} | {pair(p and p['rtf'], r['rtf'], '{:.2f}')} | "
                     f"{spread(r)} | {r['dmpc_step_p50_ms']:.2f} |")
    flight = all(r.get("cpu_flight_only") for r in rows)
    lines += ["", "Where the time goes: CPU seconds per process kind over the "
              + ("flight (user + system, from /proc, start-up imports excluded)" if flight else
                 "run (user + system, from /proc, start-up imports included)")
              + ", per simulated second, and per aircraft. The machine has two cores, so a "
              "real-time factor above 2 / (CPU s per simulated s) is impossible whatever the "
              "scheduling.", "",
              "| aircraft | world | autopilots | companions | recorder | total CPU s per sim s |"
              " CPU ms per aircraft per sim s |", "| --- | --- | --- | --- | --- | --- | --- |"]
    for r in rows:
        c = r.get("cpu_s")
        if not c or not r["sim_s"]:
            continue
        tot = sum(c.values())
        lines.append(f"| {r['uavs']} | {c['world']:.1f} | {c['autopilots']:.1f} | "
                     f"{c['companions']:.1f} | {c['recorder']:.1f} | {tot / r['sim_s']:.2f} | "
                     f"{1000 * tot / r['sim_s'] / r['uavs']:.0f} |")
    base = next((r for r in rows if r["uavs"] == 5), None)
    if not any("companion_cpu_ms_per_step" in r for r in rows):
        return "\n".join(lines)  # results from before issue 7: no more tables
    cut_km = float(COMPANION_PARAMS.defaults()["DMPC_CUTOFF_M"]) / 1000.0
    starts100 = _starts(100)
    width_km = max(math.dist(a, b) for a in starts100 for b in starts100) / 1000.0
    # Each size's scenario generated once (the 100-aircraft one is the slowest to make).
    near = {n: neighbours_in_cutoff(n) for n in {5, 100, *(int(r["uavs"]) for r in rows)}}
    near5, near100 = near[5], near[100]
    lines += ["", "Companions' cost per outer step (issue 7: at 100 aircraft within 2x of 5): "
              "companion CPU over the second half of the flight (after warm-up; the whole "
              "flight beside it) divided by the steps taken (one per aircraft per DMPC_TAU), "
              "which includes taking in every neighbour's plan over Zenoh; the DMPC "
              "itself only considers neighbours within DMPC_CUTOFF_M. The DMPC step p50 above "
              "is wall time and grows with the load on the two cores. `neighbours in cut-off`: "
              "the mean number of other aircraft within DMPC_CUTOFF_M "
              f"({cut_km:.0f} km) of each at the start (`bench_stack.neighbours_in_cutoff`). "
              f"The generated 100-aircraft swarm is {width_km:.1f} km wide, so each aircraft "
              f"has some {near100:.0f} neighbours in range against {near5:.0f} at 5 aircraft: "
              "a companion that took in only the plans of those in range would still take in "
              f"{near100 / near5:.0f} times as many."]
    idle = res.get("zenoh_idle_ms_per_wall_s")
    if idle is None:
        lines += ["", "| aircraft | neighbours in cut-off | companion CPU ms per step, 2nd half "
                  "| vs 5 aircraft | whole flight |", "| --- | --- | --- | --- | --- |"]
    else:
        lines += ["", f"Part of that cost follows the wall clock, not the steps: an idle "
                  f"companion bus (its Zenoh session, nothing published) costs {idle:.2f} ms of "
                  "CPU per wall second here (`zenoh_idle_ms_per_wall_s`: Zenoh's runtime threads "
                  "wake on timers), so a swarm flying below real time pays it many times per "
                  "step. `idle share` is that rate times the wall seconds per step of the run "
                  "(world wall s / steps); `less idle` the per-step cost without it. An estimate "
                  "only: the idle rate is measured once, after the flights, on a quiet machine, "
                  "not under the flight's load. Up to session 8 (commit 2a6b985) the stack ran "
                  "eclipse-zenoh 1.10.2, whose idle session cost 1.9-3.1 ms/s (four bench runs); "
                  "from session 9 it requires 1.9 (0.3-0.4 ms/s; docs/zenoh.md).",
                  "",
                  "| aircraft | neighbours in cut-off | companion CPU ms per step, 2nd half | "
                  "vs 5 aircraft | whole flight | idle share ms | less idle, vs 5 aircraft |",
                  "| --- | --- | --- | --- | --- | --- | --- |"]

    def less_idle(r: dict) -> float:
        wall_per_step = r["world_wall_s"] / max(r["sim_s"], 1e-9)  # DMPC_TAU = 1 s
        return float(r["companion_cpu_ms_per_step"]) - (idle or 0.0) * wall_per_step

    base_li = less_idle(base) if base and idle is not None else None
    for r in rows:
        v = r.get("companion_cpu_ms_per_step")
        if v is None:
            continue
        ratio = (f"{v / base['companion_cpu_ms_per_step']:.2f}x"
                 if base and base.get("companion_cpu_ms_per_step") else "")
        line = (f"| {r['uavs']} | {near[int(r['uavs'])]:.1f} | {v:.1f} | {ratio} | "
                f"{r.get('companion_cpu_ms_per_step_all', math.nan):.1f} |")
        if idle is not None:
            li = less_idle(r)
            rel = f" ({li / base_li:.2f}x)" if base_li else ""
            line += f" {v - li:.2f} | {li:.1f}{rel} |"
        lines.append(line)
    lines += ["", "Memory: peak resident set per process (VmHWM; shared library pages count in "
              "every process) and the swarm's total proportional set size (PSS: shared pages "
              "split between their users, so the sum is what the machine really gives; 24 GiB "
              "here).", "",
              "| aircraft | world MB | autopilot MB | companion MB | recorder MB | "
              "total PSS MB | PSS MB per aircraft |", "| --- | --- | --- | --- | --- | --- | --- |"]
    for r in rows:
        m = r.get("rss_mb")
        if not m:
            continue
        lines.append(f"| {r['uavs']} | {m['world']:.0f} | {m['autopilots']:.0f} | "
                     f"{m['companions']:.0f} | {m['recorder']:.0f} | {r['pss_total_mb']:.0f} | "
                     f"{r['pss_total_mb'] / r['uavs']:.0f} |")
    for pr in res.get("profiles", []):
        lines += ["", f"Profile, {pr['uavs']} aircraft ({pr['sim_s']:.0f} simulated s under "
                  "cProfile, `AEROSWARM_PROFILE`; main threads only): per process kind, the "
                  "seconds per process spent waiting (blocking calls), in start-up (imports) "
                  "and working, then the working functions with the most own time and their "
                  "share of the working time.", "",
                  "| process | function | own s per process | share of work |",
                  "| --- | --- | --- | --- |"]
        for kind, k in pr["profile"].items():
            lines.append(f"| {kind} | _waiting {k['wait_s']:.2f} s, start-up "
                         f"{k['startup_s']:.2f} s, working {k['work_s']:.2f} s_ | | |")
            for fn, sec, pct in k["top"]:
                if sec < 0.005:
                    continue
                lines.append(f"| {kind} | `{fn}` | {sec:.2f} | {pct:.0f} % |")
    return "\n".join(lines)


if __name__ == "__main__":
    import argparse

    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--sizes", type=lambda t: [int(x) for x in t.split(",")], default=None)
    ap.add_argument("--duration", type=float, default=None)
    ap.add_argument("--worlds", type=int, default=None)
    ap.add_argument("--offset", type=int, default=2000)
    ap.add_argument("--profile", type=lambda t: tuple(int(x) for x in t.split(",") if x),
                    default=(5, 100), help="sizes to profile (comma list; empty for none)")
    a = ap.parse_args()
    print(json.dumps(run(a.quick, a.sizes, a.duration, a.worlds, a.offset, a.profile), indent=1))
