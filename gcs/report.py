"""``aeroswarm report RUN.mcap``: the paper's figures and ``summary.json`` from a recording.

Figures (Ariola et al. 2016): reference trajectories with the obstacles (Fig. 6), actual
trajectories (Fig. 7), distances to each obstacle boundary and between aircraft against their
minimums (Fig. 8), the formation error index (21) per follower (Fig. 9). Every number in
``summary.json`` is defined in docs/telemetry.md; actual positions are the world's truth
(``/uav<i>/truth``), references the companions' ``/uav<i>/dmpc`` ``reference_point_ne_m``.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from autopilot.dmpc.reference import formation_error, obstacle_centre
from autopilot.scenario import Scenario, load
from gcs.recorder import read_messages

log = logging.getLogger("aeroswarm.report")

DEFAULT_R_UAV_M = 1.6
"""DMPC_R_UAV's default, used when no NeighbourPlan recorded an aircraft's radius."""
ASSEMBLY_FRACTION = 0.10
"""A follower is assembled from the first time its formation error is below this times its l."""
CLEAR_M = 300.0
"""An aircraft has left the obstacles behind once it is this far from every no-fly zone's edge."""
ASSEMBLY_FALLBACK_S = 60.0
"""If a follower never assembles, its statistics start this long after the first sample (or at
the last sample of a shorter run)."""

Array = np.ndarray


@dataclass
class Track:
    """One aircraft's truth: times (s), NE positions (m), NE velocities (m/s)."""

    t: Array
    ne: Array
    v_ne: Array


@dataclass
class Recording:
    """What the report needs from an MCAP, as arrays."""

    truth: dict[int, Track] = field(default_factory=dict)
    dmpc: dict[int, list[dict[str, Any]]] = field(default_factory=dict)
    radius_m: dict[int, float] = field(default_factory=dict)
    mavlink_frames: int = 0
    mcap_messages: int = 0
    raw_wall_ns: tuple[int, int] | None = None
    metadata_scenario: str | None = None


def load_recording(mcap_path: str | Path, scenario: Scenario | None) -> Recording:
    """Read the truth, DMPC and plan channels and the counts of an MCAP (finished or killed)."""
    rec = Recording()
    rows: dict[int, list[tuple[float, float, float, float, float]]] = {}
    origin = scenario.origin if scenario else None
    wall_lo = wall_hi = None
    for _, ch, m in read_messages(mcap_path):
        rec.mcap_messages += 1
        topic = ch.topic
        if topic == "/mavlink/raw":
            rec.mavlink_frames += 1
            wall_lo = m.log_time if wall_lo is None else min(wall_lo, m.log_time)
            wall_hi = m.log_time if wall_hi is None else max(wall_hi, m.log_time)
            continue
        if not topic.startswith("/uav"):
            continue
        try:
            uav = int(topic[4:].split("/", 1)[0])
        except ValueError:
            continue
        kind = topic.rsplit("/", 1)[-1]
        if kind not in ("truth", "dmpc", "plan"):
            continue
        body = json.loads(m.data)
        if kind == "truth":
            ned = body.get("position_ned_m")
            if ned is None:
                if origin is None:
                    continue
                ned = origin.to_ned(body["lat_deg"], body["lon_deg"], body["alt_m"])
            t = body.get("time_s")
            t = float(t) if t is not None else m.log_time * 1e-9
            v = body["velocity_ned_m_s"]
            rows.setdefault(uav, []).append((t, ned[0], ned[1], v[0], v[1]))
        elif kind == "dmpc":
            rec.dmpc.setdefault(uav, []).append(body)
        elif kind == "plan" and isinstance(body.get("radius_m"), int | float):
            rec.radius_m[uav] = float(body["radius_m"])
    for uav, r in rows.items():
        a = np.array(sorted(r), dtype=float)
        _, keep = np.unique(a[:, 0], return_index=True)
        a = a[keep]
        rec.truth[uav] = Track(a[:, 0], a[:, 1:3], a[:, 3:5])
    for lst in rec.dmpc.values():
        lst.sort(key=lambda b: b.get("time_s") or 0.0)
    if wall_lo is not None and wall_hi is not None:
        rec.raw_wall_ns = (wall_lo, wall_hi)
    return rec


def _stats(x: Sequence[float] | Array, qs: Sequence[float]) -> dict[str, float | None]:
    a = np.asarray(x, dtype=float)
    a = a[np.isfinite(a)]
    out: dict[str, float | None] = {}
    for q in qs:
        out[f"p{q:g}"] = float(np.percentile(a, q)) if a.size else None
    out["max"] = float(a.max()) if a.size else None
    return out


def _at(track: Track, t: Array) -> Array:
    """Positions of ``track`` at times ``t`` (linear interpolation, held at the ends)."""
    return np.stack([np.interp(t, track.t, track.ne[:, k]) for k in (0, 1)], axis=-1)


def _common_times(tracks: dict[int, Track]) -> Array:
    """Every truth time inside the span all aircraft were recorded."""
    if not tracks:
        return np.zeros(0)
    lo = max(float(tr.t[0]) for tr in tracks.values())
    hi = min(float(tr.t[-1]) for tr in tracks.values())
    t = np.unique(np.concatenate([tr.t for tr in tracks.values()]))
    return t[(t >= lo) & (t <= hi)]


def compute(rec: Recording, scenario: Scenario, wall_time_s: float | None = None
            ) -> tuple[dict[str, Any], dict[str, Any]]:
    """``summary.json``'s contents and the series the figures draw."""
    uavs = sorted(rec.truth)
    radius = {u: rec.radius_m.get(u, DEFAULT_R_UAV_M) for u in uavs}
    series: dict[str, Any] = {"obstacle": {}, "pair": {}, "formation": {}, "assembly": {}}

    # Obstacle clearance: |z_i - z_obs_h(t)| - R_obs_h - R_i, at every truth sample of i.
    min_clear = math.inf
    obs_viol = 0
    for u in uavs:
        tr = rec.truth[u]
        for ob in scenario.obstacles:
            c = np.array([obstacle_centre(ob, float(t)) for t in tr.t]).reshape(-1, 2)
            dist = np.linalg.norm(tr.ne - c, axis=1) - ob.radius_m
            clear = dist - radius[u]
            series["obstacle"][(u, ob.obstacle_id)] = (tr.t, dist, radius[u])
            if clear.size:
                min_clear = min(min_clear, float(clear.min()))
                obs_viol += int((clear < 0).sum())

    # Separation: |z_i - z_j| - R_i - R_j on the common time grid.
    tc = _common_times(rec.truth)
    pos = {u: _at(rec.truth[u], tc) for u in uavs}
    min_sep = math.inf
    sep_viol = 0
    for a_i, a in enumerate(uavs):
        for b in uavs[a_i + 1:]:
            d = np.linalg.norm(pos[a] - pos[b], axis=1)
            sep = d - radius[a] - radius[b]
            series["pair"][(a, b)] = (tc, d, radius[a] + radius[b])
            if sep.size:
                min_sep = min(min_sep, float(sep.min()))
                sep_viol += int((sep < 0).sum())

    # Goal: the leader within the goal radius.
    f = scenario.formation
    leader = f.leader_id
    goal_reached = False
    time_to_goal: float | None = None
    if leader in rec.truth:
        tr = rec.truth[leader]
        dg = np.linalg.norm(tr.ne - np.asarray(scenario.goal_ne_m), axis=1)
        hit = np.nonzero(dg <= scenario.stop.goal_radius_m)[0]
        if hit.size:
            goal_reached = True
            time_to_goal = float(tr.t[hit[0]])

    # Formation error (21) from truth, on the common grid; leader course = its ground track.
    formation: dict[str, Any] = {}
    if leader in rec.truth:
        lt = rec.truth[leader]
        vl = np.stack([np.interp(tc, lt.t, lt.v_ne[:, k]) for k in (0, 1)], axis=-1)
        course = np.arctan2(vl[:, 1], vl[:, 0])
        for slot in f.slots:
            if slot.uav_id not in rec.truth or not tc.size:
                continue
            e = formation_error(pos[slot.uav_id], pos[leader], slot.l_m, slot.alpha_deg,
                                f.frame, course)
            ok = np.nonzero(e < ASSEMBLY_FRACTION * slot.l_m)[0]
            assembled = bool(ok.size)
            t_asm = (float(tc[ok[0]]) if assembled
                     else min(float(tc[0]) + ASSEMBLY_FALLBACK_S, float(tc[-1])))
            after = e[tc >= t_asm]
            series["formation"][slot.uav_id] = (tc, e, slot.l_m)
            # The paper's Fig. 9: the V breaks round the obstacles and re-forms after them.
            # "After the obstacles" starts when the leader or this follower was last within
            # CLEAR_M of a no-fly zone's edge; re-assembled from the first time after that
            # below 10 % of l.
            t_clear = float(tc[0]) if tc.size else 0.0
            for ob in scenario.obstacles:
                c = np.array([obstacle_centre(ob, float(t)) for t in tc]).reshape(-1, 2)
                for u in (leader, slot.uav_id):
                    near = np.nonzero(np.linalg.norm(pos[u] - c, axis=1) - ob.radius_m
                                      < CLEAR_M)[0]
                    if near.size:
                        t_clear = max(t_clear, float(tc[near[-1]]))
            ok2 = np.nonzero((tc >= t_clear) & (e < ASSEMBLY_FRACTION * slot.l_m))[0]
            t_re = float(tc[ok2[0]]) if ok2.size else None
            # ... and ends when the leader reaches the goal: there the mission is over and the
            # leader turns about the goal, which no formation is meant to follow.
            t_end = time_to_goal if time_to_goal is not None else math.inf
            post = (e[(tc >= t_re) & (tc <= t_end)] if t_re is not None and t_re <= t_end
                    else np.array([]))
            formation[str(slot.uav_id)] = {
                "l_m": slot.l_m, "alpha_deg": slot.alpha_deg, "assembled": assembled,
                "assembly_time_s": t_asm,
                "final": float(e[-1]),
                "mean": float(after.mean()) if after.size else None,
                "max": float(after.max()) if after.size else None,
                "max_over_l": float(after.max() / slot.l_m) if after.size and slot.l_m else None,
                "obstacles_cleared_s": t_clear,
                "reassembled_s": t_re,
                "after_obstacles": {
                    "mean": float(post.mean()) if post.size else None,
                    "max": float(post.max()) if post.size else None,
                    "max_over_l": float(post.max() / slot.l_m) if post.size else None,
                },
            }
        # The V as a whole: assembled after the obstacles once its last follower has re-formed;
        # from then to the goal every follower must hold its slot (a follower that re-formed
        # early is otherwise charged for the room it makes for the others still joining).
        t_res = [v["reassembled_s"] for v in formation.values()]
        t_formed = (max(t_res) if t_res and all(t is not None for t in t_res) else None)
        t_end = time_to_goal if time_to_goal is not None else math.inf
        for slot in f.slots:
            key = str(slot.uav_id)
            if key not in formation:
                continue
            _, e, _ = series["formation"][slot.uav_id]
            win = (e[(tc >= t_formed) & (tc <= t_end)] if t_formed is not None
                   and t_formed <= t_end else np.array([]))
            formation[key]["after_formation"] = {
                "from_s": t_formed,
                "mean": float(win.mean()) if win.size else None,
                "max": float(win.max()) if win.size else None,
                "max_over_l": float(win.max() / slot.l_m) if win.size and slot.l_m else None,
            }

    # Tracking: each DMPC step's reference point against the truth at that step's time.
    track_err: list[float] = []
    track_by: dict[str, dict[str, float | None]] = {}
    steps_ms: list[float] = []
    fallbacks: dict[str, int] = {}
    for u, lst in sorted(rec.dmpc.items()):
        errs = []
        for st in lst:
            if st.get("step_s") is not None:
                steps_ms.append(1000.0 * float(st["step_s"]))
            ref, t = st.get("reference_point_ne_m"), st.get("time_s")
            if u in rec.truth and ref is not None and t is not None and None not in ref:
                tr = rec.truth[u]
                if tr.t[0] <= t <= tr.t[-1]:
                    z = _at(tr, np.array([float(t)]))[0]
                    errs.append(float(np.hypot(*(z - np.asarray(ref, dtype=float)))))
        if lst:
            fallbacks[str(u)] = int(max(int(st.get("fallbacks") or 0) for st in lst))
        track_err += errs
        track_by[str(u)] = _stats(errs, (50, 95))

    sim_end = max((float(tr.t[-1]) for tr in rec.truth.values()), default=0.0)
    sim_time = sim_end  # the simulated clock starts at 0 with the world
    if wall_time_s is None and rec.raw_wall_ns is not None:
        wall_time_s = (rec.raw_wall_ns[1] - rec.raw_wall_ns[0]) * 1e-9
    rtf = sim_time / wall_time_s if wall_time_s else None

    summary: dict[str, Any] = {
        "scenario": scenario.name,
        "seed": scenario.seed,
        "uavs": len(uavs),
        "sim_time_s": sim_time,
        "wall_time_s": wall_time_s,
        "real_time_factor": rtf,
        "min_obstacle_clearance_m": min_clear if math.isfinite(min_clear) else None,
        "min_separation_m": min_sep if math.isfinite(min_sep) else None,
        "obstacle_violations": obs_viol,
        "separation_violations": sep_viol,
        "goal_reached": goal_reached,
        "time_to_goal_s": time_to_goal,
        "formation_error_m": formation,
        "tracking_error_m": _stats(track_err, (50, 95)),
        "tracking_error_by_uav_m": track_by,
        "dmpc_step_ms": _stats(steps_ms, (50, 99)),
        "dmpc_fallbacks": int(sum(fallbacks.values())),
        "dmpc_fallbacks_by_uav": fallbacks,
        "mavlink_frames": rec.mavlink_frames,
        "mcap_messages": rec.mcap_messages,
        "uav_radius_m": {str(u): r for u, r in radius.items()},
    }
    return summary, series


# -- figures ----------------------------------------------------------------------------------
def _figures(rec: Recording, scenario: Scenario, series: dict[str, Any], out: Path) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Circle

    paths: list[Path] = []
    t_end = max((float(tr.t[-1]) for tr in rec.truth.values()), default=0.0)

    def scene(ax: Any, title: str) -> None:
        for ob in scenario.obstacles:
            c0 = obstacle_centre(ob, 0.0)
            ax.add_patch(Circle((c0[1], c0[0]), ob.radius_m, color="tab:red", alpha=0.3))
            c1 = obstacle_centre(ob, t_end)
            if np.hypot(*(c1 - c0)) > 1e-6:
                ax.add_patch(Circle((c1[1], c1[0]), ob.radius_m, fill=False, ls="--",
                                    color="tab:red"))
        g = scenario.goal_ne_m
        ax.add_patch(Circle((g[1], g[0]), scenario.stop.goal_radius_m, fill=False,
                            color="tab:green"))
        ax.plot(g[1], g[0], "g*", ms=12, label="goal")
        ax.set_aspect("equal")
        ax.set_xlabel("east [m]")
        ax.set_ylabel("north [m]")
        ax.set_title(title)
        ax.grid(True, alpha=0.3)

    # Fig. 6: reference trajectories (z~(t) and the new points z~(t+N)).
    fig, ax = plt.subplots(figsize=(7, 9))
    scene(ax, "Fig. 6: reference trajectories")
    for u, lst in sorted(rec.dmpc.items()):
        ref = np.array([b["reference_point_ne_m"] for b in lst
                        if b.get("reference_point_ne_m") and None not in b["reference_point_ne_m"]])
        if ref.size:
            ax.plot(ref[:, 1], ref[:, 0], "-", lw=1.2, label=f"uav{u} reference")
    _legend(ax, fontsize=7)
    paths.append(out / "fig6_reference_trajectories.png")
    fig.savefig(paths[-1], dpi=120, bbox_inches="tight")
    plt.close(fig)

    # Fig. 7: actual trajectories (truth), with the references dashed.
    fig, ax = plt.subplots(figsize=(7, 9))
    scene(ax, "Fig. 7: actual trajectories")
    for u, tr in sorted(rec.truth.items()):
        ax.plot(tr.ne[:, 1], tr.ne[:, 0], "-", lw=1.2, label=f"uav{u}")
        ax.plot(tr.ne[0, 1], tr.ne[0, 0], "ko", ms=3)
    _legend(ax, fontsize=7)
    paths.append(out / "fig7_actual_trajectories.png")
    fig.savefig(paths[-1], dpi=120, bbox_inches="tight")
    plt.close(fig)

    # Fig. 8: distances against the minimums.
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(9, 7), sharex=True)
    for (u, h), (t, d, _) in sorted(series["obstacle"].items()):
        a1.plot(t, d, lw=1, label=f"uav{u} - obstacle {h}")
    if series["obstacle"]:
        r_min = max(v[2] for v in series["obstacle"].values())
        a1.axhline(r_min, color="k", ls="--", lw=1, label=f"minimum R_i = {r_min:g} m")
    a1.set_ylabel("distance to obstacle boundary [m]")
    a1.set_yscale("symlog", linthresh=10.0)
    _legend(a1, fontsize=6, ncol=2)
    a1.grid(True, alpha=0.3)
    for (a, b), (t, d, _) in sorted(series["pair"].items()):
        a2.plot(t, d, lw=1, label=f"uav{a} - uav{b}")
    if series["pair"]:
        r_min = max(v[2] for v in series["pair"].values())
        a2.axhline(r_min, color="k", ls="--", lw=1, label=f"minimum R_i + R_j = {r_min:g} m")
    a2.set_ylabel("distance between aircraft [m]")
    a2.set_yscale("symlog", linthresh=10.0)
    a2.set_xlabel("time [s]")
    _legend(a2, fontsize=6, ncol=2)
    a2.grid(True, alpha=0.3)
    fig.suptitle("Fig. 8: distances to obstacles and between aircraft")
    paths.append(out / "fig8_distances.png")
    fig.savefig(paths[-1], dpi=120, bbox_inches="tight")
    plt.close(fig)

    # Fig. 9: formation error index (21).
    fig, ax = plt.subplots(figsize=(9, 4.5))
    for u, (t, e, l_m) in sorted(series["formation"].items()):
        line = ax.plot(t, e, lw=1.2, label=f"uav{u} (l = {l_m:g} m)")[0]
        ax.axhline(ASSEMBLY_FRACTION * l_m, color=line.get_color(), ls=":", lw=0.8)
    ax.set_xlabel("time [s]")
    ax.set_ylabel("formation error E_i [m]")
    ax.set_yscale("symlog", linthresh=10.0)
    ax.set_title("Fig. 9: formation error index (21); dotted: 10% of l_i")
    _legend(ax, fontsize=7)
    ax.grid(True, alpha=0.3)
    paths.append(out / "fig9_formation_error.png")
    fig.savefig(paths[-1], dpi=120, bbox_inches="tight")
    plt.close(fig)
    return paths


def _legend(ax: Any, **kw: Any) -> None:
    """A legend when the axes have labelled lines: a run without obstacles, neighbours or a
    formation has none for that figure (and matplotlib would warn of an empty legend)."""
    if ax.get_legend_handles_labels()[0]:
        ax.legend(**kw)


def report(mcap_path: str | Path, out_dir: str | Path,
           scenario: Scenario | str | Path | None = None, *,
           wall_time_s: float | None = None, figures: bool = True) -> dict[str, Any]:
    """Write the figures and ``summary.json`` of a recording into ``out_dir``; return the summary.

    Parameters
    ----------
    mcap_path
        A recording of :mod:`gcs.recorder` (finished, or cut by a SIGKILL).
    out_dir
        Created if missing.
    scenario
        The run's scenario (or its file). None: the file named in the MCAP's ``scenario``
        metadata.
    wall_time_s
        The run's wall time if the caller measured it; else the span of ``/mavlink/raw``
        receive times.
    figures
        False: ``summary.json`` only.
    """
    sc = _scenario(mcap_path, scenario)
    rec = load_recording(mcap_path, sc)
    summary, series = compute(rec, sc, wall_time_s)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if figures:
        summary["figures"] = [p.name for p in _figures(rec, sc, series, out)]
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    return summary


def _scenario(mcap_path: str | Path, scenario: Scenario | str | Path | None) -> Scenario:
    if isinstance(scenario, Scenario):
        return scenario
    if scenario is not None:
        return load(scenario)
    from mcap.reader import make_reader

    from autopilot.errors import ConfigError

    try:
        with open(mcap_path, "rb") as f:
            for md in make_reader(f).iter_metadata():
                if md.name == "scenario" and md.metadata.get("source"):
                    return load(md.metadata["source"])
    except Exception as exc:  # noqa: BLE001 - an unfinished file has no metadata index
        log.debug("no scenario metadata: %s", exc)
    raise ConfigError(f"{mcap_path}: no scenario recorded; pass --scenario FILE")


# -- CLI --------------------------------------------------------------------------------------
def add_parser(sub: argparse._SubParsersAction) -> None:
    """Register ``aeroswarm report``."""
    p = sub.add_parser("report", help="figures (Figs. 6-9) and summary.json from a recording")
    p.add_argument("mcap", metavar="RUN.mcap")
    p.add_argument("--out", default=None, metavar="DIR",
                   help="output directory (default: beside the MCAP)")
    p.add_argument("--scenario", default=None, metavar="FILE",
                   help="the run's scenario (default: the one named in the recording)")
    p.add_argument("--wall-time", type=float, default=None, metavar="S",
                   help="the run's wall time (default: span of the raw MAVLink receive times)")
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    out = args.out or str(Path(args.mcap).parent)
    s = report(args.mcap, out, args.scenario, wall_time_s=args.wall_time)
    print(json.dumps({k: s[k] for k in ("goal_reached", "min_obstacle_clearance_m",
                                        "min_separation_m", "obstacle_violations",
                                        "separation_violations")}))
    print(f"summary: {Path(out) / 'summary.json'}")
    return 0
