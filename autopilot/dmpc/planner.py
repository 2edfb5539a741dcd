"""One aircraft's outer step: the paper's three layers composed (Fig. 1), pure.

Layer 1 (reference trajectory, sec. 3) appends z~(t+N) to the window z~(t..t+N); layer 2
(state/input reference, sec. 4.2) turns the window into x~, u~; layer 3 (tube MPC, sec. 4.3) gives
the applied input (19). The safety distance delta_i of (5) and (8) is the tube's position extent
plus the inner loop's measured tracking error (``DMPC_DELTA_TRK``), computed at construction.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from autopilot.dmpc import geometry as geo
from autopilot.dmpc import mpc as mpc_mod
from autopilot.dmpc import reference as ref_mod
from autopilot.dmpc.mpc import DMPCConfig, MPCResult, TubeMPC
from autopilot.dmpc.reference import WaypointConfig, WaypointGenerator, WaypointResult
from autopilot.dmpc.state_reference import StateReference
from autopilot.msg.dmpc import DmpcStatus, Formation, NeighbourPlan, Obstacle
from autopilot.params import Param

PLANNER_PARAMS = (
    Param("DMPC_NBR_WAIT_S", 10.0, "s", 0.0, 60.0,
          "Wall time a companion waits for its neighbours' plans of the previous step (lockstep)"),
    Param("DMPC_REINIT_M", 0.0, "m", 0.0, 1e5,
          "Re-initialise the reference window from the aircraft's state, turning towards its "
          "target, when the aircraft is further than this from the window's first point (it "
          "was off the plan, e.g. loitering); 0 = never (the default: docs/dmpc.md, "
          "'Re-initialisation', says why)"),
)

PARAMS: tuple[Param, ...] = (*mpc_mod.ALL_PARAMS, *ref_mod.PARAMS, *PLANNER_PARAMS)
"""Every parameter of the companion's DMPC."""


@dataclass(frozen=True)
class PlannerStep:
    """What one outer step produced."""

    accel_ne_m_s2: tuple[float, float]
    plan: NeighbourPlan
    status: DmpcStatus
    waypoint: WaypointResult
    mpc: MPCResult


class DmpcPlanner:
    """The DMPC of aircraft ``uav_id``, with the state its layers keep between outer steps.

    Parameters
    ----------
    uav_id
        This aircraft.
    values
        Parameter values by name (a ParamStore's items); missing names take their defaults.
    x0
        Measured state [x, vx, y, vy] (north, east) at the first step.
    clock
        Time source for the step time in the status (the process passes perf_counter; tests
        may pass a fake). Nothing in the control depends on it.
    """

    def __init__(self, uav_id: int, values: Mapping[str, float], x0: Sequence[float],
                 clock: Callable[[], float] | None = None) -> None:
        v = {p.name: p.default for p in PARAMS} | dict(values)
        self.uav_id = uav_id
        self.cfg = DMPCConfig.from_params(v)
        self.tau = self.cfg.tau
        self.N = self.cfg.n
        self.mpc = TubeMPC(self.cfg)
        self.tube_extent_m = float(self.mpc.tube.eps.position_extent_m())
        self.wcfg = WaypointConfig.from_params(v, self.tau, self.tube_extent_m,
                                               self.cfg.zacc_frac * self.mpc.a_max_tight)
        x = np.asarray(x0, dtype=float).reshape(4)
        z0 = np.array([x[0], x[2]])
        vel = np.array([x[1], x[3]])
        speed = float(np.hypot(*vel))
        heading = math.atan2(vel[1], vel[0]) if speed > 1.0 else 0.0
        # Start the window z~(t..t+N-1) on the present track at the present speed, clamped to
        # what B admits, so the first reference steps are flyable.
        step_len = min(max(speed, self.wcfg.v_min_m_s), self.wcfg.v_max_m_s) * self.tau
        u = np.array([math.cos(heading), math.sin(heading)])
        # z~(t..t+N-1), (N, 2): one array, so a step makes the window of N + 1 points with one
        # call (a deque of N arrays took a call per point to become one).
        self.window: np.ndarray = z0 + (step_len * np.arange(self.N))[:, None] * u
        self.gen = WaypointGenerator(self.wcfg, uav_id, self.window[-1], heading)
        self.gen.z_prev2 = self.window[-2].copy() if self.N > 1 else z0 - step_len * u
        x_ref0 = np.array([z0[0], step_len / self.tau * u[0], z0[1], step_len / self.tau * u[1]])
        self.sref = StateReference(self.mpc.model, self.cfg.reference, x_ref0, n=self.N)
        # The MPC's QP data straight from the reference layer's input (one smaller product).
        self.mpc.bind_reference(self.sref.window_map(self.N))
        self._clock = clock
        self.steps = 0
        self.reinit_m = float(v["DMPC_REINIT_M"])
        self.reinits = 0
        """Times the window was re-initialised (:meth:`reinitialise`)."""

    @property
    def delta_m(self) -> float:
        """delta_i of (5) and (8): tube extent plus measured inner-loop tracking error."""
        return self.wcfg.delta_m

    @property
    def fallbacks(self) -> int:
        return self.gen.fallback_count + self.mpc.fallback_count

    def turn_per_step_rad(self, speed_m_s: float) -> float:
        """The heading change per outer step of a re-initialised window at ``speed_m_s``.

        The smaller of B's (``DMPC_PSI_DOT_MAX`` tau, (1c)) and the aircraft's input bound: an
        arc's second difference ``2 v tau sin(d/2)`` (the reference's acceleration times
        tau^2) within ``DMPC_A_MAX``; 10 % margin on both. At cruise speed B's is the smaller
        (6.3 deg per step, a 300 m radius at 35 m/s). It is faster than layer 1 may turn on
        its own (Z of (1d): ``DMPC_ZACC_FRAC`` of the tightened input bound, a ~920 m radius):
        a turn at Z's rate takes an aircraft that faces away from its slot a kilometre out.
        The MPC's nominal input (tightened bound) cannot follow it exactly, so it may fall
        back for a step or two while the turn starts (docs/dmpc.md, "Re-initialisation").
        """
        s = min(1.0, self.cfg.a_max * self.tau / (2.0 * max(speed_m_s, 1e-3)))
        return 0.9 * min(self.wcfg.max_turn_rad, 2.0 * math.asin(s))

    def keep_out(self, t_s: float, x: np.ndarray, obstacles: Sequence[Obstacle]
                 ) -> list[mpc_mod.KeepOut]:
        """The obstacles the MPC's plan keeps out of (:class:`~autopilot.dmpc.mpc.KeepOut`),
        each grown by the aircraft's radius and delta_i as layer 1 keeps its points out of it;
        only those the plan can reach within the horizon (none for a non-finite state).

        Layer 1 keeps each new reference point out, but the reference layer's x~ follows the
        points with an LQ lag and cuts the corners between them: measured 4.8 m inside an
        obstacle where the points were 20.6 m out (docs/reliability.md). The MPC tracks x~."""
        px, py = float(x[0]), float(x[2])
        out: list[mpc_mod.KeepOut] = []
        if not (math.isfinite(px) and math.isfinite(py)):
            return out
        horizon_s = self.N * self.tau
        reach = horizon_s * self.cfg.v_max + math.sqrt(2.0) * self.cfg.dz
        grow = self.wcfg.r_uav_m + self.wcfg.delta_m
        for ob in obstacles:
            if not ob.radius_m >= 0.0:
                continue  # layer 1 reports a bad obstacle (its notes); nothing to keep out of
            r = ob.radius_m + grow
            if ob.track_ne_m and not ref_mod._finite(ob.centre_ne_m, ob.time_s,
                                                     ob.track_speed_m_s, ob.track_ne_m):
                continue
            cx, cy = ref_mod.obstacle_centre_xy(ob, t_s)
            # False for a NaN anywhere (centre, velocity, radius): such an obstacle is left out
            # here as layer 1 leaves it out. Its own travel over the horizon counts.
            if not math.hypot(cx - px, cy - py) <= r + reach + ref_mod.obstacle_speed(ob) \
                    * horizon_s:
                continue
            if ob.track_ne_m:
                track = np.array([ref_mod.obstacle_centre(ob, t_s + j * self.tau)
                                  for j in range(self.N + 1)])
                out.append(mpc_mod.KeepOut((cx, cy), (0.0, 0.0), r, track))
            else:
                vx, vy = ob.velocity_ne_m_s
                out.append(mpc_mod.KeepOut((cx, cy), (float(vx), float(vy)), r))
        return out

    def target(self, goal_ne_m: Sequence[float] | None, neighbours: Sequence[NeighbourPlan],
               formation: Formation | None) -> tuple[np.ndarray, np.ndarray] | None:
        """Where this aircraft should head: its slot behind the leader's plan (position and
        velocity), else the goal (at rest), else None."""
        slot = formation.slot(self.uav_id) if formation is not None else None
        leader = next((n for n in neighbours if formation is not None
                       and n.uav_id == formation.leader_id), None)
        if slot is not None and leader is not None and formation is not None \
                and ref_mod._finite(leader.position_ne_m, leader.velocity_ne_m_s,
                                    leader.planned_step_ne_m):
            sn, se = leader.planned_step_ne_m
            course = math.atan2(se, sn) if math.hypot(sn, se) > 1e-6 else 0.0
            p = ref_mod.formation_point(np.array(leader.position_ne_m), slot.l_m,
                                        slot.alpha_deg, formation.frame, course)
            return np.asarray(p, float), np.array(leader.velocity_ne_m_s, dtype=float)
        if goal_ne_m is not None and ref_mod._finite(tuple(float(g) for g in goal_ne_m)):
            return np.asarray(goal_ne_m, dtype=float).reshape(2), np.zeros(2)
        return None

    def reinitialise(self, x_measured: Sequence[float] | np.ndarray,
                     target: tuple[np.ndarray, np.ndarray] | None) -> bool:
        """Restart the window z~(t..t+N-1) from the aircraft's measured state.

        The window starts at the aircraft, along its present velocity, and turns towards the
        target (position and velocity: a moving slot is aimed at where it will be) at
        :meth:`turn_per_step_rad`, then runs straight at it: every point is in B of the two
        before it and in Z, so the window is flyable, unlike the straight-ahead start of a
        first step, which for an aircraft that was loitering may point anywhere. The reference
        and MPC layers restart from the state too. Returns False (nothing changed) for a
        non-finite state.
        """
        x = np.asarray(x_measured, dtype=float).reshape(4)
        if not bool(np.isfinite(x).all()):
            return False
        z0 = np.array([x[0], x[2]])
        vel = np.array([x[1], x[3]])
        speed = float(np.hypot(*vel))
        v = min(max(speed, self.wcfg.v_min_m_s), self.wcfg.v_max_m_s, self.mpc.v_max_tight)
        if speed > 1.0:
            h = math.atan2(vel[1], vel[0])
        elif target is not None:
            h = math.atan2(target[0][1] - z0[1], target[0][0] - z0[0])
        else:
            h = 0.0
        d_turn = self.turn_per_step_rad(v)
        pts = [z0]
        for k in range(1, self.N):
            if target is not None:
                aim = target[0] + target[1] * (k * self.tau) - pts[-1]
                if float(np.hypot(*aim)) > v * self.tau:
                    want = math.atan2(aim[1], aim[0])
                    h += max(-d_turn, min(d_turn, geo.wrap_pi(want - h)))
            pts.append(pts[-1] + v * self.tau * geo.unit(h))
        self.window = np.array(pts)
        self.gen.z_prev = self.window[-1].copy()
        self.gen.z_prev2 = self.window[-2].copy() if self.N > 1 else z0 - v * self.tau * geo.unit(h)
        h0 = math.atan2(*(self.window[1] - z0)[::-1]) if self.N > 1 else h
        self.sref.reset(np.array([z0[0], v * math.cos(h0), z0[1], v * math.sin(h0)]))
        self.mpc.reset()
        self.reinits += 1
        return True

    def step(self, t_s: float, x_measured: Sequence[float], *, goal_ne_m: Sequence[float] | None,
             neighbours: Sequence[NeighbourPlan], obstacles: Sequence[Obstacle],
             formation: Formation | None, stale: int = 0) -> PlannerStep:
        """One outer step at time ``t_s``; never raises on bad numbers (fallbacks instead).

        An aircraft further than ``DMPC_REINIT_M`` from the window's first point (off the plan)
        gets its window re-initialised first (:meth:`reinitialise`).
        """
        t0 = self._clock() if self._clock else 0.0
        x = np.asarray(x_measured, dtype=float).reshape(4)
        x0, x1, x2, x3 = x.tolist()  # plain floats for the few numbers read one by one
        # One sum settles it unless a NaN or inf is there (or finite values overflow it).
        x_ok = math.isfinite(x0 + x1 + x2 + x3) or bool(np.isfinite(x).all())
        if self.reinit_m > 0.0 and x_ok:
            w0, w1 = self.window[0].tolist()
            if math.hypot(x0 - w0, x2 - w1) > self.reinit_m:
                self.reinitialise(x, self.target(goal_ne_m, neighbours, formation))
        region = self.mpc.reference_point_set(self.gen.z_prev, self.gen.z_prev2)
        wp = self.gen.step(t_s + self.N * self.tau,
                           goal_ne_m=None if goal_ne_m is None else np.asarray(goal_ne_m, float),
                           neighbours=neighbours, obstacles=obstacles, formation=formation,
                           region_z=region)
        z = np.vstack((self.window, self.gen.z_prev))  # z~(t..t+N)
        ref = self.sref.step(z)
        res = self.mpc.step(x, ref.x, ref.u, ref.source,
                            keep_out=self.keep_out(t_s, x, obstacles) if obstacles else ())
        self.window = z[1:]
        self.steps += 1
        u0, u1 = res.applied_u.tolist()
        pos = (x0, x2) if x_ok else (math.nan, math.nan)
        vel = (x1, x3) if x_ok else (math.nan, math.nan)
        plan = self.gen.plan(t_s, t_s + self.N * self.tau,
                             position_ne_m=pos if math.isfinite(pos[0]) else None,
                             velocity_ne_m_s=vel if math.isfinite(vel[0]) else None)
        form_err = math.nan
        if formation is not None and formation.slot(self.uav_id) is not None:
            leader = next((n for n in neighbours if n.uav_id == formation.leader_id), None)
            slot = formation.slot(self.uav_id)
            if leader is not None and slot is not None and math.isfinite(pos[0]):
                sn, se = leader.planned_step_ne_m
                course = math.atan2(se, sn) if math.hypot(sn, se) > 1e-6 else 0.0
                fx, fy = ref_mod.formation_point_xy(
                    float(leader.position_ne_m[0]), float(leader.position_ne_m[1]), slot.l_m,
                    slot.alpha_deg, formation.frame, course)
                form_err = math.hypot(pos[0] - fx, pos[1] - fy)  # (21), as formation_error
        elapsed = (self._clock() - t0) if self._clock else 0.0
        status = DmpcStatus(
            uav_id=self.uav_id, time_s=t_s,
            position_ne_m=_finite2(pos), velocity_ne_m_s=_finite2(vel),
            reference_point_ne_m=_pair(z[0].tolist()),
            new_point_ne_m=_pair(wp.point.tolist()),
            planned_ne_m=tuple(map(tuple, res.x_hat[:, ::2].tolist())),  # (x, y) of [x vx y vy]
            accel_cmd_ne_m_s2=(u0, u1),
            tube_extent_m=self.tube_extent_m, delta_m=self.delta_m,
            waypoint_status=wp.status.name, mpc_status=res.status.name,
            waypoint_solve_s=float(wp.solve_time_s), mpc_solve_s=float(res.solve_time_s),
            step_s=float(elapsed), fallbacks=self.fallbacks, neighbours=len(neighbours),
            stale_neighbours=stale, formation_error_m=_finite(form_err),
            keep_out_rows=res.keep_out_rows,
        )
        return PlannerStep((u0, u1), plan, status, wp, res)


def _pair(v: list[float]) -> tuple[float, float]:
    return (v[0], v[1])


def _finite(v: float) -> float:
    return v if math.isfinite(v) else -1.0


def _finite2(p: tuple[float, float]) -> tuple[float, float]:
    return (_finite(p[0]), _finite(p[1]))
