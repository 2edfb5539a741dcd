"""DMPC: time per aircraft outer step (both QPs and everything around them), by solver, horizon
and swarm size, and the tube QP's solution error against a high-accuracy reference."""

from __future__ import annotations

import json
import math
import os
import statistics
import subprocess
import sys
import time
from typing import Any

import autopilot  # noqa: F401 - before numpy: one BLAS thread (autopilot/__init__.py)

# isort: split
import numpy as np

from autopilot import _native
from autopilot.dmpc.mpc import DMPCConfig, TubeMPC
from autopilot.dmpc.planner import DmpcPlanner
from autopilot.dmpc.qp import SOLVER_NAMES, make_solver
from autopilot.dmpc.reference import PLANAR, paper_formation
from autopilot.dmpc.reference import SOLVERS as WP_SOLVERS
from autopilot.dmpc.state_reference import StateReference
from autopilot.msg.dmpc import Formation, FormationSlot, NeighbourPlan, Obstacle

TUBE_SOLVERS = ("daqp", "proxsuite", "qpsolvers:daqp", "qpsolvers:proxqp", "qpsolvers:osqp",
                "qpsolvers:clarabel", "qpsolvers:piqp")
"""Back ends of the tube QP (layer 3): the two direct interfaces of autopilot/dmpc/qp.py, then
qpsolvers. The first four are DMPC_SOLVER values; the rest are set on the planner's TubeMPC."""


def _pct(xs: list[float], q: float) -> float:
    return float(np.percentile(xs, q))


def swarm_steps(n_uav: int, horizon: int, solver: str, steps: int,
                wp_solver: str = PLANAR, spacing_m: float = 250.0,
                keep_times: bool = False) -> dict[str, Any]:
    """Fly n_uav planners on the nominal model past the paper's obstacles; time every step.

    The time of a step is the process's CPU time (``time.process_time_ns``) across
    ``DmpcPlanner.step``: the machine is shared, and CPU time is what other jobs disturb least.
    ``solver`` is the tube QP's back end, ``wp_solver`` the waypoint QP's (layer 1). Up to 5
    aircraft fly the paper's V behind aircraft 0; a larger swarm starts on a grid ``spacing_m``
    apart, each aircraft to its own goal 8 km ahead (no formation), so that the number of
    neighbours inside the cut-off, not the swarm's size, sets the cost. ``keep_times``: the
    step times themselves too (``times``, seconds)."""
    params = {"DMPC_N": horizon, "DMPC_WP_SOLVER": WP_SOLVERS.index(wp_solver)}
    tube_ids = {n: k for k, n in SOLVER_NAMES.items()}
    if solver in tube_ids:
        params["DMPC_SOLVER"] = tube_ids[solver]
    cols = max(1, int(math.sqrt(n_uav)))
    starts = [np.array([-spacing_m * (k // cols), 30.0,
                        spacing_m * (k % cols) - 0.5 * spacing_m * cols, 0.0])
              for k in range(n_uav)]
    goals = [(8000.0, 0.0) if k == 0 else (8000.0 + s[0], s[2]) if n_uav > 5 else None
             for k, s in enumerate(starts)]
    slots = tuple(FormationSlot(k, 100.0 * ((k + 1) // 2), 135.0 if k % 2 else -135.0)
                  for k in range(1, n_uav))
    formation = Formation(0, slots) if n_uav <= 5 else Formation(0, ())
    if n_uav == 5:
        formation = paper_formation()
    obstacles = [Obstacle(0, (2600.0, 250.0), 500.0), Obstacle(1, (5200.0, -350.0), 500.0)]
    planners = [DmpcPlanner(k, params, s, clock=time.perf_counter) for k, s in enumerate(starts)]
    if solver not in tube_ids:
        for p in planners:
            p.mpc.solver = make_solver(solver)
    A, B = planners[0].mpc.model.A, planners[0].mpc.model.B
    xs = [s.copy() for s in starts]
    plans: dict[int, NeighbourPlan] = {}
    times: list[float] = []
    near = 0
    for t in range(steps):
        new = {}
        for k, p in enumerate(planners):
            nbrs = [pl for j, pl in plans.items() if j != k]
            t0 = time.process_time_ns()
            out = p.step(float(t), xs[k], goal_ne_m=goals[k],
                         neighbours=nbrs, obstacles=obstacles, formation=formation)
            times.append((time.process_time_ns() - t0) * 1e-9)
            new[k] = out.plan
            near += out.waypoint.n_near
            xs[k] = A @ xs[k] + B @ np.asarray(out.accel_ne_m_s2)
        plans = new
    fb = sum(p.fallbacks for p in planners)
    return {"uavs": n_uav, "N": horizon, "solver": solver, "wp_solver": wp_solver,
            "steps": steps * n_uav, "median_us": statistics.median(times) * 1e6,
            "p99_us": _pct(times, 99) * 1e6, "max_us": max(times) * 1e6, "fallbacks": fb,
            "near_mean": near / max(1, len(times)), "spacing_m": spacing_m,
            "build": _native.mode(), **({"times": times} if keep_times else {})}


def headline(steps: int, rounds: int) -> dict[str, Any]:
    """The target case (5 aircraft, N = 20, default solvers) flown ``rounds`` times, after a
    short untimed flight: the process's first calls (imports inside functions, caches, numpy's
    first dispatches) are no step's cost. Median and p99 over all the rounds' steps together,
    and each round's median (the spread the machine adds)."""
    swarm_steps(5, 20, "daqp", 10)
    rs = [swarm_steps(5, 20, "daqp", steps, keep_times=True) for _ in range(rounds)]
    pooled = [t for r in rs for t in r.pop("times")]
    out = dict(rs[0])
    out.update(steps=len(pooled), median_us=statistics.median(pooled) * 1e6,
               p99_us=_pct(pooled, 99) * 1e6, max_us=max(pooled) * 1e6,
               fallbacks=sum(int(r["fallbacks"]) for r in rs), rounds=rounds,
               round_medians_us=[float(r["median_us"]) for r in rs])
    return out


def interpreted_headline(steps: int, rounds: int) -> dict[str, Any]:
    """:func:`headline` with the DMPC modules interpreted (``AEROSWARM_PURE=1``,
    autopilot/_native.py), in a process of its own: the build is chosen at import."""
    env = dict(os.environ, **{_native.PURE_ENV: "1"})
    here = os.path.dirname(os.path.abspath(__file__))
    code = (f"import sys, json; sys.path.insert(0, {here!r}); import autopilot, bench_dmpc; "
            f"print(json.dumps(bench_dmpc.headline({steps}, {rounds})))")
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                         check=True, timeout=600)
    return dict(json.loads(out.stdout.strip().splitlines()[-1]))


def solution_error(horizon: int = 20, trials: int = 30) -> list[dict[str, float]]:
    """Each back end's tube-QP solution against proxsuite at eps 1e-10 (the reference)."""
    cfg = DMPCConfig(n=horizon)
    mpc = TubeMPC(cfg)
    sr = StateReference(mpc.model, cfg.reference, [0.0, 30.0, 0.0, 0.0])
    rng = np.random.default_rng(1)
    probs = []
    for t in range(trials):
        k = np.arange(t, t + horizon + 1)
        z = np.column_stack([30.0 * k, 0.08 * np.maximum(k - 10, 0) ** 2])
        w = sr.step(z)
        x = w.x[0] + rng.normal(scale=[3.0, 1.5, 3.0, 1.5])
        probs.append(mpc.qp_problem(x, w.x, w.u))
    ref = make_solver("proxsuite")
    if hasattr(ref, "eps_abs"):
        ref.eps_abs = 1e-10  # type: ignore[attr-defined]
    out = []
    for name in TUBE_SOLVERS:
        try:
            s = make_solver(name)
        except Exception as exc:  # noqa: BLE001 - a back end not installed is reported
            out.append({"solver": name, "error": str(exc)[:80]})
            continue
        errs, ts = [], []
        for p in probs:
            r0 = ref.solve(p)
            r = s.solve(p)
            ts.append(r.solve_time_s)
            if r.solution is None or r0.solution is None:
                errs.append(math.inf)
            else:
                errs.append(float(np.max(np.abs(r.solution - r0.solution))))
        out.append({"solver": name, "median_us": statistics.median(ts) * 1e6,
                    "p99_us": _pct(ts, 99) * 1e6, "max_error": max(errs)})
    return out


def run(quick: bool = False) -> dict[str, object]:
    steps = 40 if quick else 150
    rounds = 1 if quick else 5
    # The target case first, in rounds, for the default build and for the interpreted one.
    by_build = [headline(steps, rounds), interpreted_headline(steps, rounds)]
    by_solver = [swarm_steps(5, 20, s, steps) for s in TUBE_SOLVERS]
    # The waypoint QP through DAQP, as before the exact planar solver became the default.
    by_solver.append(swarm_steps(5, 20, "daqp", steps, wp_solver="daqp"))
    by_n = [swarm_steps(5, n, "daqp", steps) for n in (10, 20, 30)]
    by_size = [swarm_steps(n, 20, "daqp", max(10, steps // (n // 5))) for n in (5, 20, 100)]
    # The same 100 aircraft four times as far apart: fewer inside the cut-off, cheaper steps.
    by_size.append(swarm_steps(100, 20, "daqp", max(10, steps // 20), spacing_m=1000.0))
    return {"by_solver": by_solver, "by_horizon": by_n, "by_swarm": by_size,
            "by_build": by_build, "solution_error": solution_error()}


def markdown(res: dict, prev: dict | None) -> str:
    from report import pair

    def prev_of(section: str, key: tuple) -> dict | None:
        for r in (prev or {}).get(section, []):
            if tuple(r.get(k, 250.0) for k in ("uavs", "N", "solver", "spacing_m")) == key:
                return r
        return None

    lines = ["## DMPC: time per aircraft outer step (issue 4)", "",
             "Both QPs (layer 1 waypoint, layer 3 tube MPC) and everything around them "
             "(`DmpcPlanner.step`), per aircraft and step, the swarm flying the paper's obstacles "
             "on the nominal model; CPU time of the process (`time.process_time_ns`), one core. "
             "Target: median <= 300 us and p99 <= 2 ms for N = 20, 5 aircraft, default solvers "
             "(tube: daqp, waypoint: exact2d). `near` is the mean number of aircraft inside the "
             "neighbour cut-off `DMPC_CUTOFF_M` per step: the cost grows with it, not with the "
             "swarm's size. Runs before the waypoint solver column existed used daqp for it "
             "with the tube's daqp and proxsuite otherwise, timed wall-clock (perf_counter), "
             "and gave the aircraft of the 20 and 100 swarms other than 0 no goal (fallbacks "
             "every step). `build`: `mypyc` when the DMPC modules ran compiled "
             "(autopilot/_native.py, the default wherever a C compiler is found), `pure` when "
             "interpreted (`AEROSWARM_PURE=1`); the runs before session 5 were all interpreted.",
             "", "| section | aircraft | spacing m | N | tube solver | waypoint solver | near | "
             "build | median us | p99 us | fallbacks |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    def prev_target(build: str) -> dict | None:
        # The same build's target row; before there were target rows (session 4 and older,
        # all interpreted), the by_solver row of the default solvers.
        got = next((q for q in (prev or {}).get("by_build", []) if q.get("build") == build),
                   None)
        return got or next((q for q in (prev or {}).get("by_solver", [])
                            if q["solver"] == "daqp" and q.get("wp_solver") == PLANAR), None)

    for section in ("by_build", "by_solver", "by_horizon", "by_swarm"):
        for r in res.get(section, []):
            if section == "by_build":
                p = prev_target(str(r.get("build")))
            else:
                p = prev_of(section, (r["uavs"], r["N"], r["solver"], r.get("spacing_m", 250.0)))
            near = f"{r['near_mean']:.1f}" if "near_mean" in r else "-"
            name = "target" if section == "by_build" else section
            lines.append(f"| {name} | {r['uavs']} | {r.get('spacing_m', 250.0):.0f} | "
                         f"{r['N']} | {r['solver']} | "
                         f"{r.get('wp_solver', '-')} | "
                         f"{near} | {r.get('build', 'pure')} | "
                         f"{pair(p and p['median_us'], r['median_us'], '{:.0f}')} | "
                         f"{pair(p and p['p99_us'], r['p99_us'], '{:.0f}')} | {r['fallbacks']} |")
    for r in res.get("by_build", []):
        if "round_medians_us" in r:
            lines.append("")
            lines.append(f"`target`, {r.get('build')}: {r['rounds']} rounds of "
                         f"{r['steps'] // max(1, r['rounds'])} aircraft-steps after an untimed "
                         "warm-up flight, median and p99 over all of them; the rounds' medians "
                         + ", ".join(f"{m:.0f}" for m in r["round_medians_us"]) + " us.")
    lines += ["", "Tube QP alone (N = 20, 30 problems), error against proxsuite at 1e-10:", "",
              "| solver | median us | p99 us | max abs error |", "| --- | --- | --- | --- |"]
    for r in res["solution_error"]:
        if "error" in r:
            lines.append(f"| {r['solver']} | - | - | unavailable: {r['error']} |")
        else:
            lines.append(f"| {r['solver']} | {r['median_us']:.0f} | {r['p99_us']:.0f} | "
                         f"{r['max_error']:.1e} |")
    return "\n".join(lines)


if __name__ == "__main__":
    import json
    import sys

    print(json.dumps(run("--quick" in sys.argv), indent=1))
