"""Reference trajectory generation, layer 1 of Ariola et al. (2016), sec. 3, eqs. (1)-(8).

Every outer step ``tau`` each aircraft computes its next reference waypoint ``z~(t+N)`` from the
previous one ``z~(t+N-1)`` (and the one before, for the direction) by a QP in two unknowns:

- cost (2) for the leader, ``gamma |z - z_prev|^2 + |z - z_goal|_T^2``; cost (3) for a follower
  with the formation point (4) in place of the goal;
- (1a) every neighbour's last planned point as a circle of radius ``R_i + R_j + delta_i + delta_j
  + Delta_j`` (``Delta_j = V_cruise tau``, grown by ``V_cruise`` times the extra age of a stale
  plan);
- (1b) every obstacle as a circle of radius ``R_obs + R_i + delta_i`` (plus its travel in one
  step when it moves), centre predicted to the time of the new point;
- (1c) the performance region B (:func:`autopilot.dmpc.geometry.performance_region`);
- (1d) an optional polytope ``Z`` from the MPC layer;
- (1e) on the leader only: every follower's nominal formation point stays out of every obstacle.

Each circle enters as the edge of its circumscribed polytope selected by (6), a half-plane (7).

Additions beyond the paper (each a parameter, see ``docs/dmpc.md``):

- *turn look-ahead* (``DMPC_TURN_LOOK``): the one-step QP is myopic; flying straight at an
  obstacle it reaches the edge line head-on and can neither stop nor turn in one step. B is
  split into ``DMPC_TURN_SLICE`` direction slices and, in each, every obstacle edge (and, on the
  leader, every formation-point edge of 1e) is pushed out by the room a turn of radius
  ``d_max / psi`` needs from the slice's worst heading, ``R_turn (1 - cos beta)``; the cheapest
  slice wins. For aircraft, whose relative motion makes an own-heading margin meaningless, a
  neighbour that would enter its circle within ``DMPC_LOOK_S`` is passed on the right: the
  relative step is kept right of the right tangent to its circle (a velocity obstacle).
- *right-hand rule* (``DMPC_UAV_RHR``): a neighbour's polytope is turned with the line of sight;
  in an encounter the edge on our right is taken, so head-on aircraft both slide right.
- *formation lead* (``DMPC_FORM_LEAD``): (4) uses the leader's point of one step earlier and the
  gamma term of (3) makes the optimum trail its target; together they leave each follower about
  ``V tau + gamma V tau / T`` behind its slot for ever. With the lead the leader's point is
  advanced to the new point's time and the target led by the gamma lag.
- *leader speed* (``DMPC_V_LEAD``): a formation leader plans below cruise so that followers can
  catch up.

The QP can be infeasible (B conflicts with the avoidance half-planes). The layer never raises and
never returns NaN: it relaxes in order (aircraft and formation look-ahead, then 1e, then the
obstacle look-ahead), then falls back to the maximum turn away from the nearest hazard, then to
the point of B with the most clearance; the result's :class:`WaypointStatus` says which.
"""

from __future__ import annotations

import enum
import functools
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from autopilot.dmpc import geometry as geo
from autopilot.dmpc.qp import (
    SOLVER_NAMES,
    PlanarSolver,
    PlanarState,
    QPProblem,
    QPSolver,
    SolveStatus,
    make_solver,
)
from autopilot.msg.dmpc import Formation, FormationFrame, FormationSlot, NeighbourPlan, Obstacle
from autopilot.params import Param

Array = NDArray[np.float64]

G0 = 9.80665
PLANAR = "exact2d"
SOLVERS = (*(SOLVER_NAMES[k] for k in sorted(SOLVER_NAMES)), PLANAR)
"""Back ends of the waypoint QP: those of the tube MPC (``DMPC_SOLVER``), then the exact planar
solver (:class:`autopilot.dmpc.qp.PlanarSolver`), the default."""

PARAMS = (
    Param("DMPC_GAMMA", 1.0, "1/m^2", 1e-6, 1e6,
          "Waypoint cost (2)-(3): weight gamma of the squared step length (a speed penalty). "
          "T > gamma."),
    Param("DMPC_T_GAIN_N", 5.0, "1/m^2", 1e-6, 1e6,
          "Waypoint cost (2)-(3): north diagonal of T, the weight of the squared distance to "
          "the goal or formation point. Must exceed DMPC_GAMMA."),
    Param("DMPC_T_GAIN_E", 5.0, "1/m^2", 1e-6, 1e6,
          "Waypoint cost (2)-(3): east diagonal of T. Must exceed DMPC_GAMMA."),
    Param("DMPC_R_UAV", 1.6, "m", 0.1, 50.0,
          "Radius R_i of the circle circumscribing the aircraft (half span 1.58 m, Table 1)."),
    Param("DMPC_EDGES_OBS", 16, "", 3, 256,
          "Edges r of the polytope circumscribing an obstacle (vertices at d/cos(pi/r)).", int),
    Param("DMPC_EDGES_UAV", 8, "", 3, 256,
          "Edges r of the polytope circumscribing a neighbour's avoidance circle.", int),
    Param("DMPC_V_MIN", 22.0, "m/s", 1.0, 100.0,
          "Slowest reference speed: d_min = V_MIN tau (stall 18 m/s at MTOW plus 20 % margin)."),
    Param("DMPC_V_CRUISE", 46.0, "m/s", 1.0, 150.0,
          "Fastest reference speed (cruise): d_max = V_CRUISE tau, and Delta_j of a neighbour."),
    Param("DMPC_V_LEAD", 35.0, "m/s", 1.0, 150.0,
          "Formation leader's fastest reference speed, below V_CRUISE so that followers can catch "
          "up and fly the outside of turns (a lone aircraft uses V_CRUISE)."),
    Param("DMPC_PSI_DOT_MAX", 0.123, "rad/s", 0.001, 2.0,
          "Largest reference turn rate: g tan(30 deg) / 46 m/s, a 30 deg bank at cruise."),
    Param("DMPC_CHORDS", 4, "", 2, 64,
          "Chords approximating the outer arc of B from inside (rounded up to even).", int),
    Param("DMPC_CUTOFF_M", 3000.0, "m", 0.0, 1e6,
          "Neighbours whose avoidance circle is farther than this from the previous point are "
          "ignored; never less than 2 d_max. Keep >= 2 V_CRUISE N tau."),
    Param("DMPC_WP_SOLVER", SOLVERS.index(PLANAR), "", 0, len(SOLVERS) - 1,
          "QP solver of the waypoint step: " + ", ".join(
              f"{k} {n}" for k, n in enumerate(SOLVERS)) + " (0-3 as DMPC_SOLVER; "
          f"{SOLVERS.index(PLANAR)} the exact solver of two unknowns, and of the soft "
          "look-ahead QP's three).", int),
    Param("DMPC_FORM_LEAD", 1, "", 0, 1,
          "1: advance the leader's point in (4) to the new point's time and lead it by the "
          "gamma lag (no steady formation error); 0: eq. (4) as printed.", int),
    Param("DMPC_TURN_LOOK", 1, "", 0, 1,
          "1: turn look-ahead (obstacle and formation-point edges pushed out by the turn room "
          "of each heading slice of B; closing aircraft passed on the right); 0: the paper's "
          "one-step constraints only.", int),
    Param("DMPC_TURN_SLICE", 5, "", 1, 16,
          "Direction slices of B for the turn look-ahead (one QP each).", int),
    Param("DMPC_UAV_RHR", 1, "", 0, 1,
          "1: for a neighbour closing faster than V_MIN, (6) takes the polytope edge on our "
          "right (right-hand rule, resolves head-on); 0: always the edge facing us.", int),
    Param("DMPC_LOOK_S", 20.0, "s", 0.0, 600.0,
          "Aircraft look-ahead: a neighbour that would enter its avoidance circle within this "
          "time on the present courses is passed on the right (relaxable, with TURN_LOOK)."),
    Param("DMPC_FORM_BRAKE", 0.5, "m/s^2", 0.0, 20.0,
          "Follower approach: the closing speed towards the formation point is capped at "
          "sqrt(2 a e) (e the gap, a this value) so that the follower can match the leader's "
          "speed on arrival instead of overshooting; 0: off (the QP's 5/6 of the gap per step).",
          float),
    Param("DMPC_NBR_PREDICT", 1, "", 0, 1,
          "1: a neighbour's circle (8) is centred on the middle of its performance region B_j "
          "(from its last point along its last step) with B_j's radius in place of "
          "Delta_j = V_CRUISE tau; 0: the paper's circle about its last point.", int),
    Param("DMPC_DELTA_TRK", 5.0, "m", 0.0, 500.0,
          "Inner-loop tracking error added to the tube's position extent to make delta_i."),
    Param("DMPC_STALE_CAP_S", 20.0, "s", 1.0, 3600.0,
          "A neighbour's plan older than this while another neighbour's plan is current (it "
          "is lost, not us) stops growing: its circle (8) keeps the radius it had at this age "
          "(V_CRUISE x this beyond a fresh one) and is avoided as a fixed region. The default, "
          "N tau, keeps its last known position inside the circle."),
    Param("DMPC_LEAD_WAIT_M", 0.0, "m", 0.0, 1e5,
          "Formation leader waits for a straggler: while a follower's current plan ends more "
          "than this behind its slot, the leader's top reference speed falls linearly from "
          "V_LEAD (at this error) to V_MIN (at twice it), by at most DMPC_WAIT_DEC; "
          "not for a lost (stale) follower, nor near an obstacle (edge within "
          "DMPC_LOOK_S at V_MIN of the leader's or a follower's point). 0: off (the paper's "
          "leader, which never waits).", float),
    Param("DMPC_WAIT_DEC", 0.25, "m/s^2", 0.01, 20.0,
          "Largest deceleration of a waiting leader's reference (DMPC_LEAD_WAIT_M): the "
          "followers in formation must brake as much, and an airframe at idle brakes at only "
          "about g / (L/D), ~0.6 m/s^2 here.", float),
    Param("DMPC_GOAL_TURN", 1.0, "", 0.0, 10.0,
          "Goal approach (leader or lone aircraft): while the goal lies inside the turn circle "
          "on its side (this times the radius B and Z let layer 1 turn on), slow to V_MIN and "
          "fly straight on until a turn reaches it (Dubins-like); 0: off (pull straight at the "
          "goal, which orbits a goal beside the path).", float),
)


class WaypointStatus(enum.Enum):
    """How the reference point was obtained, best first."""

    OPTIMAL = "optimal"
    """The QP with every constraint."""
    RELAXED_TURN_LOOK = "relaxed_turn_look"
    """Every constraint of the paper, part of the look-ahead dropped (aircraft and formation
    points first, then the obstacles')."""
    RELAXED_FORMATION = "relaxed_formation"
    """(1e), the formation-obstacle constraint, dropped (and part or all of the look-ahead)."""
    RELAXED_MPC_SET = "relaxed_mpc_set"
    """(1d), the MPC's set Z, dropped as well (with 1e): no point of B was in Z; the safety
    rows (1a), (1b) and B are kept."""
    FALLBACK_MAX_TURN = "fallback_max_turn"
    """No QP feasible: the maximum turn away from the nearest hazard, inside B, outside every
    hazard circle."""
    FALLBACK_CLEARANCE = "fallback_clearance"
    """No QP feasible and no safe maximum turn: the point of B farthest from the nearest hazard."""
    FALLBACK_INVALID = "fallback_invalid"
    """The previous point itself is not finite: no B can be built; see :func:`waypoint_step`."""

    @property
    def is_fallback(self) -> bool:
        return self in (
            WaypointStatus.FALLBACK_MAX_TURN,
            WaypointStatus.FALLBACK_CLEARANCE,
            WaypointStatus.FALLBACK_INVALID,
        )


@dataclass(frozen=True)
class WaypointConfig:
    """Numbers of the reference layer; build with :meth:`from_params`."""

    tau_s: float
    delta_m: float
    """This aircraft's delta_i (tube position extent plus inner-loop tracking error)."""
    gamma: float = 1.0
    t_gain: tuple[float, float] = (5.0, 5.0)
    r_uav_m: float = 1.6
    edges_obs: int = 16
    edges_uav: int = 8
    v_min_m_s: float = 22.0
    v_max_m_s: float = 46.0
    psi_dot_max_rad_s: float = 0.123
    chords: int = 4
    cutoff_m: float = 3000.0
    solver: str = PLANAR
    form_lead: bool = True
    turn_look: bool = True
    turn_slices: int = 5
    uav_right_rule: bool = True
    v_lead_m_s: float = 35.0
    look_s: float = 20.0
    nbr_predict: bool = True
    form_brake_m_s2: float = 0.5
    stale_cap_s: float = 20.0
    goal_turn: float = 1.0
    lead_wait_m: float = 0.0
    lead_wait_dec_m_s2: float = 0.25
    z_accel_m_s2: float = 0.0
    """The acceleration (1d)'s set Z leaves the reference (the MPC's ``DMPC_ZACC_FRAC`` of its
    tightened input bound; the planner sets it): the goal approach's turn radius. 0: unknown,
    estimated from the turn B and Z allow at the present step."""

    def __post_init__(self) -> None:
        if not self.tau_s > 0.0:
            raise ValueError(f"tau must be > 0, got {self.tau_s}")
        if not 0.0 < self.v_min_m_s < self.v_max_m_s:
            raise ValueError("want 0 < v_min < v_max")
        if not (self.gamma > 0.0 and min(self.t_gain) > self.gamma):
            raise ValueError("want T > gamma I > 0 (eq. 2)")
        if self.solver not in SOLVERS:
            raise ValueError(f"solver {self.solver!r} not in {SOLVERS}")
        if not (math.isfinite(self.delta_m) and self.delta_m >= 0.0):
            raise ValueError(f"delta must be finite and >= 0, got {self.delta_m}")

    @classmethod
    def from_params(
        cls, values: Mapping[str, float], tau_s: float, tube_extent_m: float,
        z_accel_m_s2: float = 0.0,
    ) -> WaypointConfig:
        """Build from a parameter mapping (a ParamStore's items or :data:`PARAMS` defaults).

        ``delta_m`` is ``tube_extent_m`` (the position extent of the tube eps, from the MPC layer)
        plus ``DMPC_DELTA_TRK``; ``z_accel_m_s2`` is the field of that name (MPC layer).
        """
        v = {p.name: p.default for p in PARAMS} | dict(values)
        return cls(
            tau_s=float(tau_s),
            delta_m=float(tube_extent_m) + float(v["DMPC_DELTA_TRK"]),
            gamma=float(v["DMPC_GAMMA"]),
            t_gain=(float(v["DMPC_T_GAIN_N"]), float(v["DMPC_T_GAIN_E"])),
            r_uav_m=float(v["DMPC_R_UAV"]),
            edges_obs=int(v["DMPC_EDGES_OBS"]),
            edges_uav=int(v["DMPC_EDGES_UAV"]),
            v_min_m_s=float(v["DMPC_V_MIN"]),
            v_max_m_s=float(v["DMPC_V_CRUISE"]),
            psi_dot_max_rad_s=float(v["DMPC_PSI_DOT_MAX"]),
            chords=int(v["DMPC_CHORDS"]),
            cutoff_m=float(v["DMPC_CUTOFF_M"]),
            solver=SOLVERS[int(v["DMPC_WP_SOLVER"])],
            form_lead=bool(int(v["DMPC_FORM_LEAD"])),
            turn_look=bool(int(v["DMPC_TURN_LOOK"])),
            turn_slices=int(v["DMPC_TURN_SLICE"]),
            uav_right_rule=bool(int(v["DMPC_UAV_RHR"])),
            look_s=float(v["DMPC_LOOK_S"]),
            v_lead_m_s=float(v["DMPC_V_LEAD"]),
            nbr_predict=bool(int(v["DMPC_NBR_PREDICT"])),
            form_brake_m_s2=float(v["DMPC_FORM_BRAKE"]),
            stale_cap_s=float(v["DMPC_STALE_CAP_S"]),
            goal_turn=float(v["DMPC_GOAL_TURN"]),
            lead_wait_m=float(v["DMPC_LEAD_WAIT_M"]),
            lead_wait_dec_m_s2=float(v["DMPC_WAIT_DEC"]),
            z_accel_m_s2=float(z_accel_m_s2),
        )

    @property
    def d_min(self) -> float:
        return self.v_min_m_s * self.tau_s

    @property
    def d_max(self) -> float:
        return self.v_max_m_s * self.tau_s

    @property
    def max_turn_rad(self) -> float:
        return min(self.psi_dot_max_rad_s * self.tau_s, geo.MAX_TURN_LIMIT_RAD)


@dataclass(frozen=True)
class WaypointInput:
    """Everything one reference step needs (arrays in the north-east frame, metres)."""

    uav_id: int
    point_time_s: float
    """The time the new point ``z~(t+N)`` stands for."""
    z_prev: Array
    """``z~(t+N-1)``."""
    z_prev2: Array
    """``z~(t+N-2)``; gives the direction of B. Equal to ``z_prev`` at the start."""
    goal_ne_m: Array | None = None
    """The leader's goal (2); a follower without a leader plan also flies to it when given."""
    neighbours: Sequence[NeighbourPlan] = ()
    obstacles: Sequence[Obstacle] = ()
    formation: Formation | None = None
    region_z: tuple[Array, Array] | None = None
    """(1d): ``(H, h)`` with ``H z <= h``, from the MPC layer; None for no constraint."""
    heading_rad: float | None = None
    """Direction of B when ``z_prev == z_prev2`` (the first step): the aircraft's heading."""


@dataclass(frozen=True)
class WaypointResult:
    """The new reference point and how it was obtained. ``point`` is always finite."""

    status: WaypointStatus
    point: Array
    solve_time_s: float
    """Total QP solve time of the step, as measured by :mod:`autopilot.dmpc.qp` (diagnostic
    only; nothing depends on it)."""
    active: tuple[str, ...]
    """Labels of the constraints active at ``point`` (``1a:uav3``, ``1b:obs0``, ``1c:dmin``...)."""
    n_constraints: int
    """Rows of the first QP tried."""
    target: Array
    """The goal or formation point the cost pulled towards (NaN-free; ``point`` if none)."""
    notes: tuple[str, ...] = ()
    """Inputs ignored or replaced (non-finite neighbours, obstacles, goal, missing leader)."""
    n_near: int = 0
    """Neighbours inside the cut-off ``DMPC_CUTOFF_M`` (those that got a row 1a): what the
    step's cost grows with."""

    @property
    def is_fallback(self) -> bool:
        return self.status.is_fallback


# ---------------------------------------------------------------------------------------------
# Pure helpers


def _finite(*xs: object) -> bool:
    for x in xs:
        # Plain numbers and flat tuples of them (message fields) without numpy: this runs
        # tens of times per step.
        t = type(x)
        if t is float or t is int:
            if not math.isfinite(x):  # type: ignore[arg-type]
                return False
            continue
        if t is tuple:
            # A NaN or infinity in a flat tuple of numbers makes its sum non-finite; anything
            # else (nested, not numbers, or a finite sum overflowing) goes to numpy below.
            try:
                if math.isfinite(sum(x)):  # type: ignore[call-overload]
                    continue
            except TypeError:
                pass
        try:
            if not bool(np.isfinite(np.asarray(x, dtype=float)).all()):
                return False
        except (TypeError, ValueError):
            return False
    return True


def formation_point(
    z_leader: Array,
    l_m: float,
    alpha_deg: float,
    frame: FormationFrame = "leader_course",
    leader_course_rad: float | Array = 0.0,
) -> Array:
    """Formation point (4): ``z_leader + l [cos a; sin a]``.

    ``a = alpha`` in the ``inertial`` frame (the paper) and ``a = alpha + leader course`` in the
    ``leader_course`` frame (the default: the shape turns with the leader). Broadcasts over a
    leading time axis: ``z_leader`` (T, 2) with ``leader_course_rad`` (T,).
    """
    course = np.asarray(leader_course_rad, dtype=float) if frame == "leader_course" else 0.0
    a = math.radians(alpha_deg) + course
    off = l_m * np.stack((np.cos(a), np.sin(a)), axis=-1)
    return np.asarray(np.asarray(z_leader, dtype=float) + off, dtype=float)


def formation_point_xy(zx: float, zy: float, l_m: float, alpha_deg: float,
                     frame: FormationFrame, leader_course_rad: float) -> tuple[float, float]:
    """:func:`formation_point` for one point, in plain floats (the same expressions)."""
    a = math.radians(alpha_deg) + (leader_course_rad if frame == "leader_course" else 0.0)
    return zx + l_m * math.cos(a), zy + l_m * math.sin(a)


def formation_error(
    z_i: Array,
    z_leader: Array,
    l_m: float,
    alpha_deg: float,
    frame: FormationFrame = "leader_course",
    leader_course_rad: float | Array = 0.0,
) -> Array:
    """Formation error index (21): ``E_i = |z_i - z_1 - l_i [cos a; sin a]|``.

    Same frame choice as :func:`formation_point`. Returns a scalar array for (2,) inputs, or (T,)
    for time series.
    """
    d = np.asarray(z_i, dtype=float) - formation_point(
        z_leader, l_m, alpha_deg, frame, leader_course_rad
    )
    return np.asarray(np.linalg.norm(d, axis=-1), dtype=float)


def obstacle_centre_xy(obs: Obstacle, t_s: float) -> tuple[float, float]:
    """:func:`obstacle_centre` as two floats (no array for the constant-velocity case)."""
    if not obs.track_ne_m:
        dt = max(0.0, t_s - obs.time_s)
        (cx, cy), (vx, vy) = obs.centre_ne_m, obs.velocity_ne_m_s
        return float(cx + dt * vx), float(cy + dt * vy)
    c = obstacle_centre(obs, t_s)
    return float(c[0]), float(c[1])


def obstacle_centre(obs: Obstacle, t_s: float) -> Array:
    """Centre of ``obs`` at time ``t_s``: constant velocity, or along its waypoint track."""
    dt = max(0.0, t_s - obs.time_s)
    if not obs.track_ne_m:
        (cx, cy), (vx, vy) = obs.centre_ne_m, obs.velocity_ne_m_s
        return np.array([cx + dt * vx, cy + dt * vy], dtype=float)
    c0 = np.asarray(obs.centre_ne_m, dtype=float)
    pts = [c0, *(np.asarray(p, dtype=float) for p in obs.track_ne_m)]
    s = obs.track_speed_m_s * dt
    # First leg from the given centre to track[0], then the track; a loop closes track[-1] ->
    # track[0] and repeats without the first leg.
    legs = [(pts[k], pts[k + 1]) for k in range(len(pts) - 1)]
    loop = [(pts[k], pts[k + 1]) for k in range(1, len(pts) - 1)]
    if obs.track_loop and len(pts) > 2:
        loop.append((pts[-1], pts[1]))
    for a, b in legs:
        ln = float(np.linalg.norm(b - a))
        if s <= ln:
            return a + (b - a) * (s / ln) if ln > 0 else a.copy()
        s -= ln
    if obs.track_loop and loop:
        period = sum(float(np.linalg.norm(b - a)) for a, b in loop)
        if period > 0:
            s = math.fmod(s, period)
            for a, b in loop:
                ln = float(np.linalg.norm(b - a))
                if s <= ln:
                    return a + (b - a) * (s / ln) if ln > 0 else a.copy()
                s -= ln
    return pts[-1].copy()


def obstacle_speed(obs: Obstacle) -> float:
    """Speed of ``obs`` (m/s): its velocity's norm or its track speed."""
    if obs.track_ne_m:
        return abs(obs.track_speed_m_s)
    return math.hypot(*obs.velocity_ne_m_s)


def _predicted_circle(cfg: WaypointConfig, nb: NeighbourPlan, c: tuple[float, float],
                      nstep: tuple[float, float], point_time_s: float, psi: float,
                      capped: bool = False) -> tuple[tuple[float, float], float]:
    """(8) with the neighbour's next point predicted: j's new point lies in its own B_j, the
    step from its last point of length ``[d_min, d_max]`` within ``+-psi`` of its last step
    (a swarm of one type: j's B has our numbers). The disc about B_j's middle,
    ``c + (d_min + d_max)/2 u_j``, of radius ``hypot((d_max - d_min)/2, max(d_max sin psi,
    d_min tan psi))`` covers B_j, so it replaces ``Delta_j = V_cruise tau`` (46 m) by about 13 m.
    Why: with the tube identified from SITL (delta ~ 20.6 m) the paper's circle is 90 m, and
    a 100 m V slot, 79 m from the leader's last point, lies inside it: the followers could never
    take their slots. A stale plan still grows by ``V_cruise`` per second of extra age (up to
    ``DMPC_STALE_CAP_S`` when ``capped``, see :func:`neighbour_radius`)."""
    ln = math.hypot(nstep[0], nstep[1])
    a_c = 0.5 * (cfg.d_min + cfg.d_max)
    r_b = math.hypot(0.5 * (cfg.d_max - cfg.d_min),
                     max(cfg.d_max * math.sin(psi), cfg.d_min * math.tan(psi)))
    age = _age(cfg, nb, point_time_s, capped)
    d = (cfg.r_uav_m + nb.radius_m + cfg.delta_m + nb.delta_m + r_b
         + cfg.v_max_m_s * max(0.0, age - cfg.tau_s))
    return (c[0] + a_c * (nstep[0] / ln), c[1] + a_c * (nstep[1] / ln)), float(d)


def _age(cfg: WaypointConfig, nb: NeighbourPlan, point_time_s: float, capped: bool) -> float:
    age = point_time_s - nb.point_time_s
    return min(age, cfg.stale_cap_s) if capped else age


def neighbour_radius(cfg: WaypointConfig, nb: NeighbourPlan, point_time_s: float,
                     capped: bool = False) -> float:
    """Avoidance radius of neighbour ``nb`` for a new point at ``point_time_s``, eq. (8).

    ``R_i + R_j + delta_i + delta_j + V_max * max(tau, age)``, ``age = point_time_s -
    nb.point_time_s``: one step of travel (Delta_j) for a fresh plan, and the top speed times the
    age for a stale one, since j may have flown anywhere in that time. ``capped`` (j is lost
    while others are heard, see :func:`waypoint_step`): the age counts up to
    ``DMPC_STALE_CAP_S`` only, so the circle stops growing and stays a fixed region; never
    smaller than it was.
    """
    age = _age(cfg, nb, point_time_s, capped)
    return (
        cfg.r_uav_m + nb.radius_m + cfg.delta_m + nb.delta_m
        + cfg.v_max_m_s * max(cfg.tau_s, age)
    )


@dataclass
class _Rows:
    """Constraint rows ``G z <= h`` in coordinates relative to the previous point, with labels."""

    G: list[tuple[float, float]] = field(default_factory=list)
    """Rows as plain pairs: most are only ever handed to the planar solver."""
    h: list[float] = field(default_factory=list)
    labels: list[str] = field(default_factory=list)
    _memo: tuple[int, Array, Array] | None = field(default=None, repr=False, compare=False)
    """:meth:`arrays` of the first ``n`` rows (rows are only ever appended)."""

    def add(self, g: Array | tuple[float, float], hv: float, label: str) -> None:
        self.G.append((float(g[0]), float(g[1])))
        self.h.append(float(hv))
        self.labels.append(label)

    def extend(self, other: _Rows) -> None:
        self.G += other.G
        self.h += other.h
        self.labels += other.labels

    def arrays(self) -> tuple[Array, Array]:
        """``(G, h)`` as arrays, kept until a row is added (a step asks for the same rows in
        several stages). Treat them as read-only."""
        if not self.G:
            return np.zeros((0, 2)), np.zeros(0)
        if self._memo is None or self._memo[0] != len(self.G):
            self._memo = (len(self.G), np.array(self.G, dtype=float).reshape(-1, 2),
                          np.asarray(self.h, dtype=float))
        return self._memo[1], self._memo[2]


@dataclass(slots=True)
class _Hazard:
    label: str
    cx: float
    cy: float
    """The centre, relative to the previous point."""
    radius: float
    edges: int
    is_obstacle: bool
    sx: float
    sy: float
    """The hazard's own motion in one outer step (the neighbour's last reference step)."""
    mid: float = math.nan
    """Fallback radius with half the tracking margins: ``R_i + R_j + travel + (delta_i +
    delta_j)/2`` (an obstacle keeps its full radius)."""
    core: float = math.nan
    """The true minimum: ``R_i + R_j + travel`` for an aircraft (travel: the cover of its next
    point, never given up), ``R_obs + R_i`` for an obstacle; a fallback never plans inside it
    while B has a point outside."""
    edge: tuple[float, float, float] | None = field(default=None, compare=False, repr=False)
    """Memo of :func:`_obstacle_edge`."""

    @property
    def centre(self) -> Array:
        return np.array([self.cx, self.cy])

    @property
    def step(self) -> Array:
        return np.array([self.sx, self.sy])


def _hazard_row(hz: _Hazard, right_rule: bool, own_step: tuple[float, float],
                closing_min: float) -> tuple[tuple[float, float], float]:
    """(7) for one hazard as a ``G w <= h`` row (``n . w >= c`` becomes ``-n . w <= -c``).

    Obstacles: the paper's fixed polytope and edge selection (6). Aircraft: the polytope is
    turned with the line of sight (the paper leaves its orientation free). Normally one edge
    faces us, so (6) picks the tangent at our bearing, the least conservative edge. When the
    neighbour closes on us faster than ``closing_min`` per step (an encounter, not formation
    keeping) and the right-hand rule is on, a vertex faces us instead: (6) ties between the two
    edges beside it and the tie goes to the edge on our right. Its line slopes away to the
    right, so a QP pulled straight at the other aircraft slides right instead of braking
    head-on, as the rules of the air have both aircraft do.
    """
    if hz.is_obstacle:
        nx, ny, c = _obstacle_edge(hz)
        return (-nx, -ny), -c
    cx, cy = hz.cx, hz.cy
    rng = math.hypot(cx, cy)
    los = math.atan2(-cy, -cx)  # from the hazard to us
    closing = (cx * (own_step[0] - hz.sx) + cy * (own_step[1] - hz.sy)) / max(rng, 1e-9)
    tilt = math.pi / hz.edges if (right_rule and closing > closing_min) else 0.0
    nx, ny = math.cos(los - tilt), math.sin(los - tilt)
    return (-nx, -ny), -((nx * cx + ny * cy) + hz.radius)


def _obstacle_edge(hz: _Hazard) -> tuple[float, float, float]:
    """(6)-(7) for an obstacle from the previous point (the origin): ``n . w >= c`` as ``(n_x,
    n_y, c)``. Selected once per hazard: the row (1b), the look-ahead and the fallback all use
    it."""
    if hz.edge is None:
        hz.edge = geo.avoidance_edge(hz.cx, hz.cy, hz.radius, hz.edges, 0.0, 0.0)
    return hz.edge


class _StepQP:
    """The waypoint QPs of one step: one cost, rows that vary. A QP is a prefix of rows (shared
    by the slices of a stage) plus its own rows; rows that hold everywhere in B (radius
    ``r_b``, :func:`_binds`) are left out. The planar solver takes them as floats, with no
    array built, and solves a prefix once: :meth:`PlanarSolver.add_rows` resumes from its
    optimum, the same result as solving prefix and rows afresh. Other back ends get arrays.
    ``clock[0]`` accumulates the solve time."""

    def __init__(self, P: Array, q: Array, solver: QPSolver, clock: list[float],
                 r_b: float) -> None:
        self.P, self.q, self.solver, self.clock, self.r_b = P, q, solver, clock, r_b
        self.planar = solver if isinstance(solver, PlanarSolver) else None
        if self.planar is not None:
            (p00, p01), (_, p11) = P.tolist()
            self._start = self.planar.begin((p00, p01, p11), (float(q[0]), float(q[1])))

    def _rows(self, G: Sequence[tuple[float, float]], h: Sequence[float], k0: int
              ) -> list[tuple[float, float, float, int]]:
        r_b = self.r_b
        return [(g[0], g[1], hv, k0 + k) for k, (g, hv) in enumerate(zip(G, h, strict=True))
                if _binds(g, hv, r_b)]

    def prefix(self, G: Sequence[tuple[float, float]], h: Sequence[float]) -> _Prefix:
        """Rows shared by several QPs, for :meth:`solve`."""
        if self.planar is None:
            return _Prefix(list(G), list(h), None)
        t0 = self.planar.clock()
        st = self.planar.add_rows(self._start, self._rows(G, h, 0))
        self.clock[0] += self.planar.clock() - t0
        return _Prefix(list(G), list(h), st)

    def solve(self, pre: _Prefix, G: Sequence[tuple[float, float]] = (),
              h: Sequence[float] = ()) -> tuple[float, float] | None:
        """The optimum over the rows of ``pre`` and ``G w <= h``; None if infeasible or failed.
        Two floats: a stage compares several of them by cost before it keeps one."""
        if self.planar is None or pre.state is None:
            Ga = np.array([*pre.G, *G], dtype=np.float64).reshape(-1, 2)
            ha = np.array([*pre.h, *h], dtype=np.float64)
            w = _solve_qp(self.P, self.q, *_needed(Ga, ha, self.r_b), self.solver, self.clock)
            return None if w is None else (float(w[0]), float(w[1]))
        t0 = self.planar.clock()
        z = self.planar.point(self.planar.add_rows(pre.state, self._rows(G, h, len(pre.G))))
        self.clock[0] += self.planar.clock() - t0
        return z


@dataclass(frozen=True, slots=True)
class _Prefix:
    """Rows shared by a stage's QPs (:meth:`_StepQP.prefix`); ``state``: the planar solver's
    optimum over them (None for other back ends)."""

    G: list[tuple[float, float]]
    h: list[float]
    state: PlanarState | None


def _solve_qp(
    P: Array, q: Array, G: Array, h: Array, solver: QPSolver, clock: list[float]
) -> Array | None:
    """Solve ``min 1/2 w'Pw + q'w  s.t. G w <= h``; None when infeasible or the solver fails.

    ``clock[0]`` accumulates the solve time measured by :mod:`autopilot.dmpc.qp` (the package's
    only clock reader).
    """
    res = solver.solve(QPProblem(P, q, G, np.full(h.shape, -np.inf), h))
    clock[0] += res.solve_time_s
    if res.status is not SolveStatus.OPTIMAL or res.solution is None:
        return None
    return np.asarray(res.solution, dtype=float)


# ---------------------------------------------------------------------------------------------
# The step


class _Stages:
    """The waypoint QP (1) of one step under each relaxation stage of :func:`waypoint_step`:
    the turn look-ahead's slices (cached by stage kind), the velocity-obstacle rows, the soft
    look-ahead. A class rather than closures of waypoint_step: compiled (autopilot/_native.py),
    a closure and its environment refer to each other, and every step left such a cycle for the
    garbage collector to find (~5 % of the step)."""

    def __init__(self, cfg: WaypointConfig, sq: _StepQP, soft_weight: float, has_obs: bool,
                 look_edges: list[tuple[tuple[float, float], float, str, float]],
                 e_edges: list[tuple[Array | tuple[float, float], float, str]], full: _Rows,
                 rows_look: _Rows, theta: float, psi_look: float, r_turn: float) -> None:
        # The cost, the back end, the solve-time sum and d_hi (B's radius) are the step QP's.
        self.cfg, self.sq, self.d_hi = cfg, sq, sq.r_b
        (p00, p01), (_, p11) = sq.P.tolist()
        q0, q1 = sq.q.tolist()
        self.c = (p00, p01, p11, q0, q1)
        self.soft_weight, self.has_obs = soft_weight, has_obs
        self.look_edges, self.e_edges, self.full, self.rows_look = (look_edges, e_edges, full,
                                                                    rows_look)
        self.theta, self.psi_look, self.r_turn = theta, psi_look, r_turn
        # Slices by (look_obs, look_e), with whether none of their look-ahead rows can bind.
        self.slice_cache: dict[tuple[bool, bool], tuple[list[_Rows], bool]] = {}

    def cost(self, w: tuple[float, float]) -> float:
        """The cost of (2)/(3) at ``w`` (``c = (p00, p01, p11, q0, q1)``)."""
        p00, p01, p11, q0, q1 = self.c
        w0, w1 = w
        return 0.5 * (p00 * w0 * w0 + 2.0 * p01 * w0 * w1 + p11 * w1 * w1) + q0 * w0 + q1 * w1

    def solve(
        self, rows: _Rows, look_obs: bool, look_e: bool, look_vo: bool, soft: bool = False
    ) -> tuple[tuple[float, float], _Rows] | None:
        """The stage's QP over ``rows``, with the look-ahead rows it asks for: ``(w, the rows
        that count)``, or None when infeasible."""
        rows_ = rows
        if look_vo:
            rr0 = _Rows()
            rr0.extend(rows)
            rr0.extend(self.rows_look)
            rows = rr0
        # (1e)'s look-ahead goes with (1e)'s rows: only the stages with every row have them.
        look_e = look_e and bool(self.e_edges) and rows_ is self.full
        pre = self.sq.prefix(rows.G, rows.h)
        if not ((look_obs and self.has_obs) or look_e):
            w = self.sq.solve(pre)
            return None if w is None else (w, rows)
        # Turn look-ahead: one QP per direction slice of B, obstacle edges pushed out by the
        # turn room from the slice's worst heading; keep the cheapest.
        key = (look_obs, look_e)
        if key not in self.slice_cache:
            sl_ = _slice_rows(self.theta, self.psi_look, max(1, self.cfg.turn_slices),
                              self.r_turn, self.look_edges if look_obs else [],
                              self.e_edges if look_e else [], self.d_hi)
            self.slice_cache[key] = (sl_, not any(
                _binds(g, hv, self.d_hi) for ex in sl_
                for g, hv in zip(ex.G[2:], ex.h[2:], strict=True)))
        slices, idle = self.slice_cache[key]
        if idle:
            # No look-ahead row can bind anywhere in B (every hazard is far): the slices only
            # split B's directions, and the cheapest of k QPs over the pieces is the one QP
            # over their union, the sector between the outer direction rows. (A soft slice
            # would find zero slack: the same point.)
            both = _Rows()
            both.extend(rows)
            last, first = slices[-1], slices[0]
            both.add(last.G[0], 0.0, last.labels[0])
            both.add(first.G[1], 0.0, first.labels[1])
            w = self.sq.solve(pre, both.G[-2:], both.h[-2:])
            return None if w is None else (w, both)
        # The cheapest slice: (cost, w, its rows, how many of them count: a soft slice keeps
        # only its two direction rows hard). Its rows are joined once, at the end.
        best: tuple[float, tuple[float, float], _Rows, int] | None = None
        for extra in slices:
            if soft and len(extra.labels) > 2:
                # The look-ahead rows (not the slice's two direction rows) with one slack,
                # heavily penalised: the turn that comes closest to having the room. Three
                # unknowns: exact2d's own method, else the step's back end through arrays.
                got_s = (_solve_soft_planar(self.sq.planar, self.c, rows, extra, self.sq.clock,
                                            self.soft_weight, self.d_hi)
                         if self.sq.planar is not None else
                         _solve_soft(self.sq.P, self.sq.q, rows, extra, self.sq.solver,
                                     self.sq.clock, self.soft_weight, self.d_hi))
                if got_s is not None:
                    w, sl = got_s
                    c_ = self.cost(w) + 0.5 * self.soft_weight * sl * sl
                    if best is None or c_ < best[0] - 1e-9:
                        best = (c_, w, extra, 2)
                continue
            w = self.sq.solve(pre, extra.G, extra.h)
            if w is not None:
                c_ = self.cost(w)
                if best is None or c_ < best[0] - 1e-9:
                    best = (c_, w, extra, len(extra.labels))
        if best is None:
            return None
        _, w, extra, k = best
        rr = _Rows()
        rr.extend(rows)
        rr.G += extra.G[:k]
        rr.h += extra.h[:k]
        rr.labels += extra.labels[:k]
        return w, rr


def waypoint_step(cfg: WaypointConfig, inp: WaypointInput) -> WaypointResult:
    """Compute ``z~(t+N)`` by the QP (1) with the relaxations and fallbacks above. Never raises.

    Parameters
    ----------
    cfg : WaypointConfig
    inp : WaypointInput

    Returns
    -------
    WaypointResult
        ``point`` always finite. When ``z_prev`` itself is not finite (B cannot be built) the
        status is ``FALLBACK_INVALID`` and the point is ``z_prev2``, else the target, else the
        origin: the caller must then re-initialise the reference from the aircraft's state.
    """
    qp_time = [0.0]
    notes: list[str] = []
    p = np.asarray(inp.z_prev, dtype=float).reshape(-1)
    if p.shape != (2,) or not (math.isfinite(p[0]) and math.isfinite(p[1])):
        alt = np.asarray(inp.z_prev2, dtype=float).reshape(-1)
        if alt.shape == (2,) and _finite(alt):
            pt = alt
        elif inp.goal_ne_m is not None and _finite(inp.goal_ne_m):
            pt = np.asarray(inp.goal_ne_m, dtype=float).reshape(2)
        else:
            pt = np.zeros(2)
        return WaypointResult(WaypointStatus.FALLBACK_INVALID, pt.copy(),
                               0.0, (), 0, pt.copy(), ("z_prev:nonfinite",))

    px, py = float(p[0]), float(p[1])
    if not _finite(inp.point_time_s):
        # Without a time, plans cannot be aged nor obstacles predicted: take every plan as
        # fresh and every obstacle where it was given (said in notes; the caller's bug).
        notes.append("point_time:nonfinite")
    formation = inp.formation
    leader_id = formation.leader_id if formation is not None else inp.uav_id
    is_leader = leader_id == inp.uav_id
    neighbours = []
    for nb in inp.neighbours:
        if nb.uav_id == inp.uav_id:
            continue
        if not (_finite(nb.planned_point_ne_m, nb.point_time_s, nb.radius_m, nb.delta_m)
                and nb.radius_m >= 0 and nb.delta_m >= 0):
            notes.append(f"1a:uav{nb.uav_id}:nonfinite")
            continue
        neighbours.append(nb)
    obstacles = []
    for ob in inp.obstacles:
        if not (_finite(ob.centre_ne_m, ob.radius_m, ob.time_s, ob.velocity_ne_m_s,
                        ob.track_speed_m_s) and (not ob.track_ne_m or _finite(ob.track_ne_m))):
            notes.append(f"1b:obs{ob.obstacle_id}:nonfinite")
            continue
        obstacles.append(ob)

    # --- target: the goal (2) or the formation point (4)
    target: Array | None = None
    leader_plan = next((nb for nb in neighbours if nb.uav_id == leader_id), None)
    slot = formation.slot(inp.uav_id) if formation is not None else None
    if not is_leader and slot is not None:
        if leader_plan is not None and _finite(leader_plan.planned_step_ne_m):
            # Plain floats: two-vectors in numpy cost more in calls than in arithmetic.
            lsx, lsy = (float(v) for v in leader_plan.planned_step_ne_m)
            lvx, lvy = leader_plan.velocity_ne_m_s
            lcourse = math.atan2(lsy, lsx) if math.hypot(lsx, lsy) > 1e-6 else (
                math.atan2(float(lvy), float(lvx)) if _finite(leader_plan.velocity_ne_m_s)
                else 0.0)
            zlx, zly = (float(v) for v in leader_plan.planned_point_ne_m)
            if cfg.form_lead:
                age = max(0.0, inp.point_time_s - leader_plan.point_time_s)
                zlx, zly = zlx + lsx * (age / cfg.tau_s), zly + lsy * (age / cfg.tau_s)
            assert formation is not None
            tx, ty = formation_point_xy(zlx, zly, slot.l_m, slot.alpha_deg, formation.frame,
                                      lcourse)
            if cfg.form_lead:
                # The gamma term of (3) penalises speed: matching the leader's step v, the
                # optimum of (3) trails the target by gamma T^-1 v. Lead the target by as much.
                tg0, tg1 = (float(v) for v in cfg.t_gain)
                tx, ty = tx + cfg.gamma * lsx / tg0, ty + cfg.gamma * lsy / tg1
                if cfg.form_brake_m_s2 > 0.0 and math.isfinite(tx) and math.isfinite(ty):
                    # Unconstrained, the QP's step is w = s_L + T/(T + gamma) e, e the gap left
                    # after matching the leader's step s_L: 5/6 of it per step, at whatever
                    # closing speed, and (1d)'s acceleration bound cannot brake that in time:
                    # the followers overshot and swung about their slots for minutes. Cap the
                    # closing step at sqrt(2 a tau^2 |e|) and move the target to match.
                    k0, k1 = tg0 / (tg0 + cfg.gamma), tg1 / (tg1 + cfg.gamma)
                    mx, my = lsx * (1.0 + cfg.gamma / tg0), lsy * (1.0 + cfg.gamma / tg1)
                    ex, ey = tx - px - mx, ty - py - my  # = slot - p - s_L
                    en = math.hypot(ex, ey)
                    if en > 1e-9:
                        close = min(max(k0, k1) * en, math.sqrt(
                            2.0 * cfg.form_brake_m_s2 * cfg.tau_s ** 2 * en))
                        tx = px + mx + ex / en * close / k0
                        ty = py + my + ey / en * close / k1
            target = np.array([tx, ty])
        else:
            notes.append("formation:no_leader_plan")
    to_goal = target is None and inp.goal_ne_m is not None and _finite(inp.goal_ne_m)
    if target is None and inp.goal_ne_m is not None:
        if _finite(inp.goal_ne_m):
            target = np.asarray(inp.goal_ne_m, dtype=float).reshape(2)
        else:
            notes.append("goal:nonfinite")

    # --- direction of B
    z2 = np.asarray(inp.z_prev2, dtype=float).reshape(-1)
    spx, spy = (px - float(z2[0]), py - float(z2[1])) if z2.shape == (2,) else (math.nan,) * 2
    step_ok = math.isfinite(spx) and math.isfinite(spy)
    step_len = math.hypot(spx, spy) if step_ok else math.nan
    step_prev = np.array([spx, spy])
    if step_ok and step_len > 1e-6:
        theta = math.atan2(spy, spx)
    elif inp.heading_rad is not None and _finite(inp.heading_rad):
        theta = float(inp.heading_rad)
    elif target is not None and float(np.hypot(*(target - p))) > 1e-6:
        theta = geo.heading_of(target - p)
        notes.append("heading:towards_target")
    else:
        theta = 0.0
        notes.append("heading:north")

    psi = cfg.max_turn_rad
    # The leader of a formation cruises below the top speed so that followers can catch up
    # and fly the outside of its turns.
    d_hi = cfg.d_max
    if is_leader and formation is not None:
        d_hi = max(min(cfg.v_lead_m_s, cfg.v_max_m_s) * cfg.tau_s, cfg.d_min * 1.001)
        d_hi = leader_wait_step(cfg, p, theta, inp.point_time_s, formation, neighbours, d_hi,
                                step_prev, obstacles)
    rows_b = _Rows(*geo.performance_region_rows(0.0, 0.0, theta, cfg.d_min, d_hi, psi,
                                                cfg.chords), geo.region_labels(cfg.chords))

    # --- hazards (relative to p), (1a) and (1b)
    hazards: list[_Hazard] = []
    cut = max(cfg.cutoff_m, 2.0 * cfg.d_max)
    # A plan older than DMPC_STALE_CAP_S stops growing only while another neighbour's plan is
    # current: then that neighbour is lost (dead, cut off), not we. A circle growing by V_max
    # per second outruns every aircraft (V_lead < V_max), so it would hold the others in
    # fallback for good. With nobody current (our own link or the router is down) every
    # neighbour may be anywhere and keeps growing (more careful, never careless).
    fresh_s = 1.5 * cfg.tau_s
    any_current = any(inp.point_time_s - nb.point_time_s <= fresh_s for nb in neighbours)
    for nb in neighbours:
        qx, qy = nb.planned_point_ne_m
        c = (float(qx) - px, float(qy) - py)
        capped = any_current and inp.point_time_s - nb.point_time_s > cfg.stale_cap_s
        if capped:
            notes.append(f"1a:uav{nb.uav_id}:stale_cap")
        d = neighbour_radius(cfg, nb, inp.point_time_s, capped)
        if math.hypot(c[0], c[1]) - d > cut:
            continue  # cannot reach the circle within the horizon the cut-off stands for
        nstep = (float(nb.planned_step_ne_m[0]), float(nb.planned_step_ne_m[1]))
        nstep_ok = math.isfinite(nstep[0]) and math.isfinite(nstep[1])
        core = cfg.r_uav_m + nb.radius_m
        if cfg.nbr_predict and nstep_ok and math.hypot(nstep[0], nstep[1]) > 1e-6:
            c, d = _predicted_circle(cfg, nb, c, nstep, inp.point_time_s, psi, capped)
        # Fallback tiers: the tracking margins delta are given up, never the neighbour's
        # possible travel (the disc over B_j, or Delta_j for the paper's circle): a reference
        # R_i + R_j from its last point alone lets two boxed aircraft plan into each other
        # (measured: a 10-aircraft V collided that way).
        travel = max(0.0, d - (core + cfg.delta_m + nb.delta_m))
        # A capped circle is a fixed region: avoided like an obstacle (static, with the
        # obstacles' turn look-ahead), since a circle that big is not passed like an aircraft.
        sx, sy = (0.0, 0.0) if capped or not nstep_ok else nstep
        hazards.append(_Hazard(f"1a:uav{nb.uav_id}", c[0], c[1], d,
                               cfg.edges_obs if capped else cfg.edges_uav, capped, sx, sy,
                               core + travel + 0.5 * (cfg.delta_m + nb.delta_m),
                               core + travel))
    for ob in obstacles:
        ox_, oy_ = obstacle_centre_xy(ob, inp.point_time_s)
        bx_, by_ = obstacle_centre_xy(ob, inp.point_time_s - cfg.tau_s)
        c = (ox_ - px, oy_ - py)
        d = ob.radius_m + cfg.r_uav_m + cfg.delta_m + obstacle_speed(ob) * cfg.tau_s
        hazards.append(_Hazard(f"1b:obs{ob.obstacle_id}", c[0], c[1], d, cfg.edges_obs, True,
                               ox_ - bx_, oy_ - by_, d, ob.radius_m + cfg.r_uav_m))
    n_near = sum(not hz.is_obstacle for hz in hazards)
    # Our own last step (the relative motion decides; at full speed when unknown).
    own = (spx, spy) if step_ok and step_len > 1e-6 else (d_hi * math.cos(theta),
                                                          d_hi * math.sin(theta))
    rows_h = _Rows()
    for hz in hazards:
        g, hv = _hazard_row(hz, cfg.uav_right_rule, own, cfg.d_min)
        rows_h.add(g, hv, hz.label)

    # --- (1d)
    rows_z = _Rows()
    if inp.region_z is not None:
        Hz = np.asarray(inp.region_z[0], dtype=float)
        hz_ = np.asarray(inp.region_z[1], dtype=float)
        if Hz.ndim == 2 and Hz.shape[1] == 2 and hz_.shape == (Hz.shape[0],):
            # Moved to p in plain floats: two dozen rows cost less than four array calls.
            g_z: list[tuple[float, float]] = [(a, b) for a, b in Hz.tolist()]
            h_z = [hv - (a * px + b * py) for (a, b), hv in zip(g_z, hz_.tolist(), strict=True)]
            tot = 0.0  # one sum: finite unless a NaN or inf is somewhere (or it overflows)
            for (a, b), hv in zip(g_z, h_z, strict=True):
                tot += a + b + hv
            if math.isfinite(tot) or _finite(Hz, hz_):
                rows_z = _Rows(g_z, h_z, list(_z_labels(Hz.shape[0])))
            else:
                notes.append("1d:invalid")
        else:
            notes.append("1d:invalid")

    # The turn the look-ahead may count on. B allows +-psi per step, but (1d) may allow less:
    # the MPC's Z bounds the second difference (the reference acceleration), so at speed v the
    # reference can only turn by about a_Z tau / v per step (1.33 m/s^2 by default: 0.038 rad at
    # 35 m/s, a turn radius of 920 m where B alone says 285 m). A look-ahead that counts on
    # B's turn flies into a corner that Z does not let it leave (measured on the point-mass
    # swarm: the leader of scenarios/short.toml fell back 20 m from the obstacle's edge and
    # entered it). So the slices span the turn B and Z allow together, and the turn radius is
    # the present step length over that turn.
    psi_look, r_turn = psi, d_hi / max(psi, 1e-6)
    if rows_z.labels:
        psi_look = _max_turn_in(rows_b.G + rows_z.G, rows_b.h + rows_z.h, theta, psi)
        d_ref = min(max(step_len if step_ok else d_hi, cfg.d_min), d_hi)
        r_turn = max(r_turn, d_ref / max(psi_look, 1e-3))

    aim = goal_approach_aim(p, theta, target, step_len, psi,
                            _lateral_room(cfg, step_prev, psi_look), cfg.d_min, cfg.goal_turn,
                            (min(cfg.t_gain) + cfg.gamma) / min(cfg.t_gain)) if to_goal else None
    # --- (1e), leader only: z_form_f = z + off_f, off_f frozen at the previous direction (the
    # course of the new step differs by at most psi, so its error 2 l sin(psi/2) joins the radius).
    rows_e = _Rows()
    # (n, c, label): n . w >= c, for the look-ahead
    e_edges: list[tuple[Array | tuple[float, float], float, str]] = []
    if is_leader and formation is not None:
        # The obstacles' centres relative to p, as their hazards (1b) have them (in order).
        obs_rel = [(ob, hz.cx, hz.cy, obstacle_speed(ob)) for ob, hz in
                   zip(obstacles, (hz for hz in hazards if hz.label.startswith("1b:")),
                       strict=True)]
        for sl in formation.slots:
            if sl.uav_id == inp.uav_id or not _finite(sl.l_m, sl.alpha_deg):
                continue
            turning = formation.frame == "leader_course"
            a = math.radians(sl.alpha_deg) + (theta if turning else 0.0)
            ox, oy = sl.l_m * math.cos(a), sl.l_m * math.sin(a)
            lin = 2.0 * abs(sl.l_m) * math.sin(0.5 * psi) if turning else 0.0
            fp = next((nb for nb in neighbours if nb.uav_id == sl.uav_id), None)
            r_f, d_f = (fp.radius_m, fp.delta_m) if fp is not None else (cfg.r_uav_m, cfg.delta_m)
            for ob, rcx, rcy, v_ob in obs_rel:
                d = ob.radius_m + r_f + d_f + v_ob * cfg.tau_s + lin
                nx, ny, cc = geo.avoidance_edge(rcx, rcy, d, cfg.edges_obs, ox, oy)
                lab = f"1e:uav{sl.uav_id}:obs{ob.obstacle_id}"
                ce = cc - (nx * ox + ny * oy)
                rows_e.add((-nx, -ny), -ce, lab)
                e_edges.append(((nx, ny), ce, lab))

    # --- cost: gamma |w|^2 + (w - g)' T (w - g), w = z - p
    t0_, t1_ = (float(v) for v in cfg.t_gain)
    p00, p01, p11 = 2.0 * (cfg.gamma + t0_), 0.0, 2.0 * (cfg.gamma + t1_)
    P = np.array([[p00, p01], [p01, p11]])
    have_target = target is not None
    gx, gy = ((float(target[0]) - px, float(target[1]) - py) if target is not None
              else (0.0, 0.0))
    if aim is not None:  # the goal is inside our turn circle: on straight first
        gx, gy = float(aim[0]) - px, float(aim[1]) - py
        notes.append("goal:beyond_turn")
    q0, q1 = (-2.0 * t0_ * gx, -2.0 * t1_ * gy) if have_target else (0.0, 0.0)
    q = np.array([q0, q1])

    soft_weight = 1e5 * (cfg.gamma + max(cfg.t_gain))

    base = _Rows()
    base.extend(rows_b)
    base.extend(rows_h)
    base.extend(rows_z)
    full = _Rows()
    full.extend(base)
    full.extend(rows_e)
    n_constraints = len(full.labels)
    # Without (1d): the MPC's set Z may conflict with B on its own (e.g. after a fallback step
    # faster than Z's tightened speed, no step is both in B and within Z's acceleration of the
    # last one). The safety rows are kept; the MPC then tracks what it can.
    base_noz = _Rows()
    base_noz.extend(rows_b)
    base_noz.extend(rows_h)

    # Look-ahead for aircraft: an encounter closes at up to 2 V and the one-step circle (8)
    # binds only when it is too late to get round it. For a neighbour that would come inside
    # its circle within DMPC_LOOK_S, keep the relative step (ours minus its last one) right of
    # the right tangent to the circle (a velocity obstacle passed on the right). Linear in z.
    rows_look = _Rows()
    for hz in hazards:
        cx, cy = hz.cx, hz.cy
        rng = math.hypot(cx, cy)
        if hz.is_obstacle or rng <= hz.radius:
            continue
        rx, ry = own[0] - hz.sx, own[1] - hz.sy
        closing = (cx * rx + cy * ry) / rng  # range decrease, m per step
        if closing <= 0.0 or (rng - hz.radius) / closing > cfg.look_s / cfg.tau_s:
            continue
        side = cx * ry - cy * rx  # > 0: we pass right
        if side < -hz.radius * max(math.hypot(rx, ry), 1e-9):
            continue  # already passing clear on its left: forcing the right would cross it
        tang = math.atan2(cy, cx) + math.asin(hz.radius / rng)
        mx, my = -math.sin(tang), math.cos(tang)  # m . r = cross(tangent, r) >= 0: right of it
        rows_look.add((-mx, -my), -(mx * hz.sx + my * hz.sy), f"look:{hz.label}")

    # A fresh back end per step, keeping nothing between solves: the rows change every solve.
    solver = make_solver(cfg.solver, persistent=False)
    sq = _StepQP(P, q, solver, qp_time, d_hi)

    has_obs = any(hz.is_obstacle for hz in hazards)
    # The look-ahead's obstacle edges do not depend on the slice: select them (6) once. A
    # moving obstacle's edge comes towards us while we turn: its room is scaled up to 2x by
    # its closing speed.
    look_edges = [
        ((nx, ny), c, f"look:{hz.label}",
         1.0 + min(max((nx * hz.sx + ny * hz.sy) / cfg.d_max, 0.0), 1.0))
        for hz in hazards if hz.is_obstacle
        for nx, ny, c in (_obstacle_edge(hz),)
    ]

    by_stage = _Stages(cfg, sq, soft_weight, has_obs, look_edges, e_edges, full, rows_look,
                       theta, psi_look, r_turn)

    # Relaxation order, by priority: own obstacle look-ahead (safety) > (1e) > the look-ahead
    # for aircraft and formation points; the paper's problem without any look-ahead last.
    R, F = WaypointStatus.RELAXED_TURN_LOOK, WaypointStatus.RELAXED_FORMATION
    Z = WaypointStatus.RELAXED_MPC_SET
    look = cfg.turn_look
    # When the obstacle look-ahead cannot be met (a hazard already nearer than the room a turn
    # needs), it is kept as a soft constraint before it is dropped: dropping it at once had the
    # aircraft fly straight on until the one-step constraint (7) bit, too late to turn.
    plan_: list[tuple[WaypointStatus, _Rows, bool, bool, bool, bool]] = [
        (WaypointStatus.OPTIMAL, full, look, look, look, False),
        (R, full, look, False, False, False),
        (F, base, look, False, look, False),
        (F, base, look, False, False, False),
        (R, full, look, False, False, True),
        (F, base, look, False, False, True),
        (R, full, False, False, False, False),
        (F, base, False, False, False, False),
        (Z, base_noz, look, False, False, True),
        (Z, base_noz, False, False, False, False),
    ]
    stages: list[tuple[WaypointStatus, _Rows, bool, bool, bool, bool]] = []
    seen: set[tuple[int, bool, bool, bool, bool]] = set()
    for st_, rows_, lo_, le_, lv_, so_ in plan_:
        # Skip stages that add nothing new (no obstacles, no 1e rows, no VO rows).
        key = (len(rows_.labels), lo_ and has_obs, le_ and bool(rows_e.labels),
               lv_ and bool(rows_look.labels), so_ and lo_ and has_obs)
        if key not in seen:
            seen.add(key)
            stages.append((st_, rows_, lo_, le_, lv_, so_))

    if have_target:
        for status, rows, lo_, le_, lv_, so_ in stages:
            got = by_stage.solve(rows, lo_, le_, lv_, so_)
            if got is not None:
                (w0, w1), used = got
                thr = -1e-5 * (1.0 + max(map(abs, used.h), default=0.0))
                act = tuple(lab for lab, (g0, g1), hv in zip(used.labels, used.G, used.h,
                                                             strict=True)
                            if g0 * w0 + g1 * w1 - hv > thr)
                pt = np.array([px + w0, py + w1])  # p + w
                return WaypointResult(status, pt, qp_time[0], act, n_constraints,
                                      target.copy() if target is not None else pt.copy(),
                                      tuple(notes), n_near)
    else:
        notes.append("cost:no_target")

    status, w = _fallback(d_hi, theta, psi, hazards, rows_b, rows_z, r_turn, cfg.d_max)
    Gb, hb = rows_b.arrays()
    act = tuple(lab for lab, r in zip(rows_b.labels, Gb @ w - hb, strict=True) if r > -1e-5)
    return WaypointResult(status, p + w, qp_time[0], act, n_constraints,
                           target.copy() if target is not None else p + w, tuple(notes), n_near)


@functools.lru_cache(maxsize=8)
def _z_labels(m: int) -> tuple[str, ...]:
    return tuple(f"1d:{k}" for k in range(m))


def leader_wait_step(cfg: WaypointConfig, p: Array, theta: float, point_time_s: float,
                     formation: Formation, neighbours: Sequence[NeighbourPlan], d_hi: float,
                     step_prev: Array | None = None, obstacles: Sequence[Obstacle] = ()
                     ) -> float:
    """The formation leader's top step length, lowered while a follower is behind its slot.

    The leader plans at ``V_LEAD`` so that followers can catch up at ``V_CRUISE - V_LEAD``
    (11 m/s by default): a follower a failsafe or a restart took a kilometre out needs minutes,
    more than a mission may have left. With ``DMPC_LEAD_WAIT_M`` = W > 0, the largest error
    ``e`` of a follower's current plan (its newest point against its slot about our previous
    point ``p``, both for the same time) lowers the top step linearly from ``d_hi`` at
    ``e = W`` to ``d_min`` at ``e = 2 W``. Not counted: a follower whose plan is older than
    1.5 tau (lost: the leader never waits for an aircraft it cannot hear) and one ahead of its
    slot along our course (waiting would leave it further out). No wait while an obstacle's
    edge is within ``DMPC_LOOK_S`` at ``V_MIN`` (440 m) of ``p`` or of a current follower's
    newest point: near an obstacle a slow leader put itself 44 m and a follower 47 m into it
    in SITL (the airframe at ``V_MIN`` brakes and turns less than the MPC's model assumes).
    The top step falls by at most ``DMPC_WAIT_DEC`` tau^2 per step below ``|step_prev|``:
    the followers in formation must brake as much, and the airframe at idle brakes at only
    about g / (L/D) (measured in SITL at 0.5 m/s^2: a follower in its slot overran its
    reference and came within 2.7 m of the slowing leader).

    Parameters
    ----------
    cfg : WaypointConfig
    p : Array
        The leader's previous point ``z~(t+N-1)``, m.
    theta : float
        Its course (direction of B), rad: the frame of the slots.
    point_time_s : float
        Time of the new point ``z~(t+N)``, s.
    formation : Formation
    neighbours : Sequence[NeighbourPlan]
    d_hi : float
        Top step without waiting, m.
    step_prev : Array, optional
        The leader's previous step ``z~(t+N-1) - z~(t+N-2)``, m (None: no rate limit).
    obstacles : Sequence[Obstacle]
        The (finite) obstacles, predicted to ``point_time_s``.

    Returns
    -------
    float
        Top step, in ``[min(d_hi, 1.001 d_min), d_hi]``, m.
    """
    w = cfg.lead_wait_m
    if not (w > 0.0 and _finite(p, theta, point_time_s)):
        return d_hi
    p = np.asarray(p, dtype=float).reshape(2)
    ahead = geo.unit(theta)
    worst = 0.0
    points = [p]
    for nb in neighbours:
        sl = formation.slot(nb.uav_id)
        if sl is None or nb.uav_id == formation.leader_id or not _finite(
                nb.planned_point_ne_m, nb.point_time_s, sl.l_m, sl.alpha_deg):
            continue
        if point_time_s - cfg.tau_s - nb.point_time_s > 0.5 * cfg.tau_s:
            continue  # stale: lost, not waited for
        z = np.asarray(nb.planned_point_ne_m, dtype=float)
        points.append(z)
        gap = formation_point(p, sl.l_m, sl.alpha_deg, formation.frame, theta) - z
        if float(gap @ ahead) <= 0.0:
            continue  # ahead of its slot
        worst = max(worst, float(np.hypot(*gap)))
    near = cfg.look_s * cfg.v_min_m_s
    for ob in obstacles:
        c = obstacle_centre(ob, point_time_s)
        if _finite(c, ob.radius_m) and any(
                float(np.hypot(*(c - z))) - ob.radius_m < near for z in points):
            return d_hi
    frac = min(max(worst / w - 1.0, 0.0), 1.0)
    lo = min(d_hi, 1.001 * cfg.d_min)
    top = d_hi - frac * (d_hi - lo)
    if step_prev is not None and _finite(step_prev):
        slowest = float(np.hypot(*step_prev)) - cfg.lead_wait_dec_m_s2 * cfg.tau_s ** 2
        top = max(top, min(d_hi, slowest))
    return top


def _lateral_room(cfg: WaypointConfig, step_prev: Array, psi_bz: float) -> float:
    """The reference's second difference sideways, m: Z's acceleration times tau^2 when the
    planner gave it, else the turn B and Z allow at the present step times its length."""
    est = float(np.hypot(*step_prev)) * psi_bz if _finite(step_prev) else 0.0
    if cfg.z_accel_m_s2 > 0.0:
        return min(cfg.z_accel_m_s2 * cfg.tau_s ** 2, est) if est > 0.0 else \
            cfg.z_accel_m_s2 * cfg.tau_s ** 2
    return est


def goal_approach_aim(p: Array, theta: float, goal: Array | None, step_m: float,
                      psi_b: float, lat_m: float, d_min: float, margin: float,
                      lag: float = 1.2) -> Array | None:
    """Where to aim instead of the goal while a turn towards it cannot reach it, or None.

    Pulled straight at the goal with a bounded turn per step, a goal beside the path, inside
    the turn circle on its side, is never reached: the path orbits it (measured: the chaos
    leader after its detour round a dead aircraft's region). The turn radius at step length
    ``d`` is ``R(d) = max(d / psi_b, d^2 / a)``: B's turn ``psi_b`` per step, or the lateral
    second difference ``a`` = ``lat_m`` that Z allows (its acceleration times tau^2).
    Dubins-like, with the circle's centre ``margin R`` to the goal's side of ``p``:

    - goal outside the circle at the present speed: None (aim at the goal, as (2));
    - else outside the circle at ``d_min``: aim at the goal (abeam on its side if it is
      behind), but ``d_min`` away (the cost's optimum ``T / (T + gamma)`` of it is about
      ``d_min``): slow down, which tightens the turn;
    - else straight ahead, ``d_min`` away: on, slowly, until the goal is outside that circle;
    - a goal straight behind: abeam on the right (the pull straight back is symmetric and,
      projected on B, leaves the course as it is).

    Parameters
    ----------
    p : Array
        Present point ``z~(t+N-1)`` (north, east), m.
    theta : float
        Present course (direction of B), rad from north.
    goal : Array or None
        The goal, m; None gives None.
    step_m : float
        Present step length ``|z~(t+N-1) - z~(t+N-2)|``, m.
    psi_b : float
        Turn per step B allows, rad.
    lat_m : float
        Second difference (1d)'s Z allows the reference, m (its acceleration times tau^2).
    d_min : float
        Shortest step of B, m.
    margin : float
        Factor on the turn radius; <= 0 gives None (off).
    lag : float
        ``(T + gamma) / T`` of the cost (2): its optimum lands ``1 / lag`` of the way to the
        aim, so an aim ``lag d_min`` away gives a step of about ``d_min`` (1.2 at the defaults).

    Returns
    -------
    Array or None
        The point to aim at, or None to aim at the goal itself.
    """
    if goal is None or not margin > 0.0 or not _finite(p, goal, theta, step_m, psi_b, lat_m):
        return None
    p = np.asarray(p, dtype=float).reshape(2)
    rel = np.asarray(goal, dtype=float).reshape(2) - p
    dist = float(np.hypot(*rel))
    if dist <= d_min:
        return None
    ahead = geo.unit(theta)
    cross = float(ahead[0] * rel[1] - ahead[1] * rel[0])  # > 0: the goal is on our right
    side = math.copysign(0.5 * math.pi, cross)
    if float(ahead @ rel) < 0.0 and abs(cross) < 1e-3 * dist:
        return p + dist * geo.unit(theta + side)  # straight behind: the pull back is symmetric
    lat = max(lat_m, 1e-6)

    def inside(d: float) -> bool:
        r = margin * max(d / max(psi_b, 1e-6), d * d / lat)
        return float(np.hypot(*(rel - r * geo.unit(theta + side)))) < r

    if not inside(max(step_m, d_min)):
        return None
    k = 1.0 + 1e-3  # a hair over d_min, so that B's d_min row does not bind on the optimum
    if not inside(d_min):
        # Slowly towards it; a goal behind us is turned to on its side (straight behind,
        # the right), since the pull straight back is symmetric and leaves the course as it is.
        to = rel / dist if float(ahead @ rel) > 0.0 else geo.unit(theta + side)
        return p + lag * k * d_min * to
    return p + lag * k * d_min * ahead


def _turn_margins(n: Array, lo: Array, hi: Array, r_turn: float) -> Array:
    """Room a turn of radius ``r_turn`` needs to stay outside a line of outward normal ``n``,
    for each heading interval ``[lo_j, hi_j]``.

    From heading ``beta`` at angle asin(a) to the line (``a = -n . u(beta)``, the approach), a
    turn away penetrates ``r_turn (1 - cos)`` towards it; take the worst heading in the interval.
    """
    toward = geo.heading_of(-n)
    mid, half = 0.5 * (lo + hi), 0.5 * (hi - lo)
    wr = np.fmod(toward - mid + math.pi, 2.0 * math.pi)  # geo.wrap_pi, in arrays
    off = np.abs(np.where(wr <= 0.0, wr + 2.0 * math.pi, wr) - math.pi)
    a = np.where(off <= half, 1.0, np.cos(np.minimum(off - half, math.pi)))
    room = r_turn * (1.0 - np.sqrt(np.maximum(0.0, 1.0 - a * a)))
    return np.asarray(np.where(a <= 0.0, 0.0, room), dtype=float)


def _turn_margin(nx: float, ny: float, lo: float, hi: float, r_turn: float) -> float:
    """:func:`_turn_margins` for one interval, in plain floats (the slices' hot path; the same
    expressions)."""
    toward = math.atan2(-ny, -nx)
    mid, half = 0.5 * (lo + hi), 0.5 * (hi - lo)
    wr = math.fmod(toward - mid + math.pi, 2.0 * math.pi)
    off = abs((wr + 2.0 * math.pi if wr <= 0.0 else wr) - math.pi)
    a = 1.0 if off <= half else math.cos(min(off - half, math.pi))
    if a <= 0.0:
        return 0.0
    return r_turn * (1.0 - math.sqrt(max(0.0, 1.0 - a * a)))


def _slice_rows(theta: float, psi: float, k: int, r_turn: float,
                obs_edges: Sequence[tuple[Array | tuple[float, float], float, str, float]],
                e_edges: Sequence[tuple[Array | tuple[float, float], float, str]],
                r_b: float = math.inf
                ) -> list[_Rows]:
    """The look-ahead rows of each of the ``k`` direction slices of ``[theta - psi, theta +
    psi]``: the slice's two direction rows, then every edge ``n . w >= c`` pushed out by the
    turn room from the slice's worst heading (``scale`` times it for an obstacle edge, whose
    ``scale`` counts its closing speed), when that room is positive.

    An edge so far that even the largest room (``scale r_turn``) leaves its row holding
    everywhere in B (radius ``r_b``: ``c + scale r_turn <= -r_b``) gets no rows: every QP
    would drop them (:func:`_binds`), and far hazards cost nothing."""
    edges = [(float(n[0]), float(n[1]), c, lab, scale) for n, c, lab, scale in obs_edges
             if c + scale * r_turn > -r_b]
    edges += [(float(n[0]), float(n[1]), c, f"look:{lab}", 1.0) for n, c, lab in e_edges
              if c + r_turn > -r_b]
    out = []
    labels = _slice_labels(k)
    for i in range(k):
        lo = theta - psi + 2.0 * psi * i / k
        hi = theta - psi + 2.0 * psi * (i + 1) / k
        extra = _Rows([(-math.sin(hi), math.cos(hi)), (math.sin(lo), -math.cos(lo))], [0.0, 0.0],
                      list(labels[i]))
        for nx, ny, c, lab, scale in edges:
            m = scale * _turn_margin(nx, ny, lo, hi, r_turn)
            if m > 0.0:
                extra.add((-nx, -ny), -(c + m), lab)
        out.append(extra)
    return out


@functools.lru_cache(maxsize=8)
def _slice_labels(k: int) -> tuple[tuple[str, str], ...]:
    return tuple((f"look:slice{i}+", f"look:slice{i}-") for i in range(k))


def _binds(g: tuple[float, float], hv: float, r_b: float) -> bool:
    """Whether the row ``g w <= hv`` can bind somewhere in B (:func:`_needed_mask` for one
    row)."""
    return not (hv >= 0.0 and math.hypot(g[0], g[1]) * r_b <= hv)


def _needed_mask(G: Array, h: Array, r_b: float) -> NDArray[np.bool_]:
    """Rows of ``G w <= h`` that can bind somewhere in B (``|w| <= r_b``, B's outer radius).

    A row with ``|g| r_b <= h`` holds at every point of B (``g . w <= |g| |w|``), and B's rows
    are in every QP of the step, so dropping it changes no solution: far hazards and their
    look-ahead rows cost nothing.
    """
    return np.asarray(~((h >= 0.0) & (np.hypot(G[:, 0], G[:, 1]) * r_b <= h)))


def _needed(G: Array, h: Array, r_b: float) -> tuple[Array, Array]:
    """``(G, h)`` without the rows that hold everywhere in B (:func:`_needed_mask`)."""
    keep = _needed_mask(G, h, r_b)
    return (G, h) if bool(keep.all()) else (G[keep], h[keep])


def _solve_soft(P: Array, q: Array, rows: _Rows, soft: _Rows, solver: QPSolver,
                clock: list[float], weight: float, r_b: float
                ) -> tuple[tuple[float, float], float] | None:
    """``min 1/2 w'Pw + q'w + 1/2 weight s^2`` with ``rows`` hard, the first two rows of ``soft``
    hard (a slice's direction limits) and the rest ``<= h + s``, ``s >= 0``. Returns (w, s).

    Three unknowns: ``solver`` must be a general back end (not ``exact2d``). Rows that hold
    everywhere in B (radius ``r_b``) are left out (:func:`_needed_mask`): with ``s >= 0`` a soft
    one holds too."""
    G, h = _needed(*rows.arrays(), r_b)
    Gs, hs = soft.arrays()
    Gl, hl = _needed(Gs[2:], hs[2:], r_b)
    G3 = np.vstack([
        np.column_stack((G, np.zeros(G.shape[0]))),
        np.column_stack((Gs[:2], np.zeros(2))),
        np.column_stack((Gl, -np.ones(Gl.shape[0]))),
        np.array([[0.0, 0.0, -1.0]]),
    ])
    h3 = np.concatenate((h, hs[:2], hl, [0.0]))
    P3 = np.zeros((3, 3))
    P3[:2, :2] = P
    P3[2, 2] = weight
    q3 = np.concatenate((q, [0.0]))
    x = _solve_qp(P3, q3, G3, h3, solver, clock)
    if x is None:
        return None
    return (float(x[0]), float(x[1])), max(0.0, float(x[2]))


def _solve_soft_planar(planar: PlanarSolver, c: tuple[float, float, float, float, float],
                       rows: _Rows, soft: _Rows, clock: list[float], weight: float, r_b: float
                       ) -> tuple[tuple[float, float], float] | None:
    """:func:`_solve_soft` by the exact planar method (:meth:`PlanarSolver.solve_soft`), in
    plain floats: ``c = (p00, p01, p11, q0, q1)`` the step's cost, rows that hold everywhere
    in B (radius ``r_b``) left out as there."""
    t0 = planar.clock()
    hard = [(g[0], g[1], hv) for g, hv in zip(rows.G, rows.h, strict=True)
            if _binds(g, hv, r_b)]
    hard += [(g[0], g[1], hv) for g, hv in zip(soft.G[:2], soft.h[:2], strict=True)]
    loose = [(g[0], g[1], hv) for g, hv in zip(soft.G[2:], soft.h[2:], strict=True)
             if _binds(g, hv, r_b)]
    got = planar.solve_soft((c[0], c[1], c[2]), (c[3], c[4]), hard, loose, weight)
    clock[0] += planar.clock() - t0
    if got is None:
        return None
    return (got[0], got[1]), got[2]


def _max_turn_in(G: Sequence[tuple[float, float]], h: Sequence[float], theta: float,
                 psi: float, n: int = 16) -> float:
    """Largest turn ``phi <= psi`` (both sides: the smaller) for which the ray at
    ``theta +- phi`` from the previous point meets ``B`` and ``Z`` together (0 if only straight
    ahead does, ``psi`` if ``Z`` does not limit the turn).

    ``(G, h)``: the rows of B then Z, as plain pairs and floats. Per side, the first of the
    ``n + 1`` turns from ``psi`` down to 0 whose ray passes :func:`_ray_interval`'s tests. The
    rays that meet a bounded convex set from a point form one arc of directions (B is bounded),
    so when straight ahead passes, the turns that pass on a side run from 0 up to some grid
    turn: found by bisection, ~5 rays a side where a scan took ~13 (Z limits the turn in most
    steps). When straight ahead does not pass, the side is scanned from the top."""
    grid = _turn_grid(psi, n)
    rows = list(zip(G, h, strict=True))

    straight = _meets(rows, theta + grid[n])
    best = psi
    for sign in (1.0, -1.0):
        if straight:
            lo_i, hi_i = -1, n  # grid[hi_i] passes, grid[lo_i] fails (-1: above psi)
            while hi_i - lo_i > 1:
                mid = (lo_i + hi_i) // 2
                if _meets(rows, theta + sign * grid[mid]):
                    hi_i = mid
                else:
                    lo_i = mid
            found = grid[hi_i]
        else:
            found = next((phi for phi in grid[:n] if _meets(rows, theta + sign * phi)), 0.0)
        best = min(best, found)
    return best


def _meets(rows: list[tuple[tuple[float, float], float]], a: float) -> bool:
    """Whether the ray at heading ``a`` passes :func:`_ray_interval`'s tests."""
    return _ray_interval(rows, math.cos(a), math.sin(a)) is not None


@functools.lru_cache(maxsize=8)
def _turn_grid(psi: float, n: int) -> tuple[float, ...]:
    """The turns :func:`_max_turn_in` tries, ``psi`` down to 0."""
    return tuple(np.linspace(psi, 0.0, n + 1).tolist())


def _clearance(points: Array, hazards: Sequence[_Hazard], tier: int = 0) -> Array:
    """Smallest ``|z - c| - d`` over the hazards for each row of ``points`` (inf if none).

    ``tier`` picks the radii (see :data:`_TIERS`): 0 the full radii of (5) and (8)."""
    if not hazards:
        return np.full(points.shape[0], np.inf)
    # One array from the floats (``hz.centre`` makes an array per hazard: the fallback calls
    # this some eight times a step).
    C = np.array([(hz.cx, hz.cy) for hz in hazards])
    D = np.array([_tier_radius(hz, tier) for hz in hazards])
    dist = np.linalg.norm(points[:, None, :] - C[None, :, :], axis=2) - D[None, :]
    return np.asarray(dist.min(axis=1), dtype=float)


def _ray_interval(rows: list[tuple[tuple[float, float], float]], u0: float, u1: float
                  ) -> tuple[float, float] | None:
    """``[t_lo, t_hi]`` of ``t u`` (from the previous point) inside the rows ``g . w <= h``
    (``(g, h)`` pairs), or None when the ray misses them. Plain floats: :func:`_max_turn_in`
    tests ~10 rays a step. A list of pairs of floats, typed so: compiled, each row is read
    as two C doubles, where a generic sequence was unpacked object by object."""
    lo, hi = 0.0, math.inf
    for (g0, g1), hv in rows:
        gu = g0 * u0 + g1 * u1
        if gu > 1e-12:
            if hv / gu < hi:
                hi = hv / gu
        elif gu < -1e-12:
            if hv / gu > lo:
                lo = hv / gu
        elif hv < -1e-9:  # parallel to the row, which excludes the origin
            return None
    if not math.isfinite(hi) or lo > hi + 1e-9:
        return None
    return lo, hi


_TIERS = (("radius", "radius"), ("radius", "mid"), ("radius", "core"), ("core", "core"))
"""Fallback radii (obstacle, aircraft), most careful first: the aircraft tracking margins are
given up (down to R_i + R_j beyond the neighbour's possible travel) before an obstacle's delta_i,
and an obstacle's true circle R_obs + R_i last. Obstacles are no-fly zones."""


def _tier_radius(hz: _Hazard, tier: int) -> float:
    name = _TIERS[tier][0 if hz.is_obstacle else 1]
    r = float(getattr(hz, name))
    return hz.radius if not math.isfinite(r) else r


def _fallback(
    d_hi: float,
    theta: float,
    psi: float,
    hazards: Sequence[_Hazard],
    rows_b: _Rows,
    rows_z: _Rows | None = None,
    r_turn: float = 0.0,
    d_ref: float = 1.0,
) -> tuple[WaypointStatus, Array]:
    """Maximum turn away from the nearest hazard, else the point of B with most clearance.

    Only B and the true hazard circles count here: (1d) belongs to the MPC's feasibility and
    is what may have made the QP infeasible; the aircraft's physics and separation come first.
    """
    Gb, hb = rows_b.arrays()
    b_rows = list(zip(rows_b.G, rows_b.h, strict=True))  # for _ray_interval
    straight = d_hi * geo.unit(theta)  # a vertex of B (even chord count)
    if not hazards:
        return WaypointStatus.FALLBACK_CLEARANCE, straight
    obs = [hz for hz in hazards if hz.is_obstacle]
    nbr = [hz for hz in hazards if not hz.is_obstacle]

    def future(points: Array) -> Array:
        """Obstacle look-ahead of each point: the selected edge's distance less the room a
        turn from the point's heading needs (as the QP's look-ahead); inf without obstacles.
        A one-step fallback that ignores it turns away from a neighbour straight into an
        obstacle it can no longer get round (measured on the point-mass swarm)."""
        out = np.full(points.shape[0], np.inf)
        hd = np.arctan2(points[:, 1], points[:, 0])
        for hz in obs:
            nx, ny, c = _obstacle_edge(hz)
            n = np.array([nx, ny])
            scale = 1.0 + min(max(float(n @ hz.step) / max(d_ref, 1e-9), 0.0), 1.0)
            m = scale * _turn_margins(n, hd, hd, r_turn)
            out = np.minimum(out, points @ n - c - m)
        return out
    nearest = min(hazards, key=lambda hz: float(np.hypot(hz.cx, hz.cy)) - hz.radius)
    ut = geo.unit(theta)
    cross = float(ut[0] * nearest.centre[1] - ut[1] * nearest.centre[0])
    # Hazard to the right (cross > 0, angles grow from north to east) -> turn left; dead ahead
    # -> turn right, as the rules of the air have both aircraft do head-on.
    tol = 1e-6 * max(1.0, float(np.hypot(*nearest.centre)))
    sigma = -1.0 if cross > tol else 1.0
    u = geo.unit(theta + sigma * psi * (1.0 - 1e-9))
    iv = _ray_interval(b_rows, float(u[0]), float(u[1]))
    if iv is not None:
        ts = np.linspace(iv[1], iv[0], 7)
        cand = ts[:, None] * u[None, :]
        ok = (_clearance(cand, hazards) >= 0.0) & (future(cand) >= 0.0)
        if rows_z is not None and rows_z.labels and np.any(ok):
            Gz0, hz0 = rows_z.arrays()
            ok_z = ok & np.all(cand @ Gz0.T <= hz0[None, :] + 1e-6, axis=1)
            ok = ok_z if np.any(ok_z) else ok
        if np.any(ok):
            good = cand[ok]
            cl = np.linalg.norm(good - nearest.centre[None, :], axis=1)
            return WaypointStatus.FALLBACK_MAX_TURN, np.asarray(good[int(np.argmax(cl))])
    # Sample B: its vertices and a polar grid. Radii by tier (_TIERS): the first tier with a
    # sample outside every hazard wins; within it, samples that also satisfy (1d) (the MPC can
    # track them) first; of those the largest clearance from the nearest hazard. With no sample
    # outside even the true circles, the largest clearance from them (a max-min).
    # The rays' samples in one array expression (linspace with arrays of ends gives each
    # ray's points exactly as one linspace per ray did, at a 25th of the calls).
    dirs: list[tuple[float, float]] = []
    ends: list[tuple[float, float]] = []
    for ang in np.linspace(theta - psi, theta + psi, 25).tolist():
        u0, u1 = math.cos(ang), math.sin(ang)  # geo.unit, as floats
        iv = _ray_interval(b_rows, u0, u1)
        if iv is not None:
            dirs.append((u0, u1))
            ends.append(iv)
    samples = [geo.region_vertices(Gb, hb)]
    if dirs:
        E = np.array(ends)
        T = np.linspace(E[:, 0], E[:, 1], 9, axis=1)  # (rays, 9)
        samples.append((T[:, :, None] * np.array(dirs)[:, None, :]).reshape(-1, 2))
    S = np.vstack([s for s in samples if s.size] + [straight[None, :]])
    in_z = np.ones(S.shape[0], dtype=bool)
    if rows_z is not None and rows_z.labels:
        Gz, hz_ = rows_z.arrays()
        in_z = np.all(S @ Gz.T <= hz_[None, :] + 1e-6, axis=1)
    # First the tiers that keep the obstacles' look-ahead (no-fly zones first), giving up the
    # aircraft margins down to R_i + R_j; then the one-step tiers.
    fut = future(S)
    one_obs = _clearance(S, obs, 0) if obs else np.full(S.shape[0], np.inf)
    for tier in (0, 1, 2):
        cl_n = _clearance(S, nbr, tier) if nbr else np.full(S.shape[0], np.inf)
        ok = (fut >= 0.0) & (one_obs >= 0.0) & (cl_n >= 0.0)
        if not np.any(ok):
            continue
        pick = ok & in_z if np.any(ok & in_z) else ok
        idx = np.flatnonzero(pick)
        score = np.minimum(np.minimum(fut[idx], one_obs[idx]), cl_n[idx])
        return WaypointStatus.FALLBACK_CLEARANCE, np.asarray(S[idx[int(np.argmax(score))]])
    for tier in range(len(_TIERS)):
        cl = _clearance(S, hazards, tier)
        ok = cl >= 0.0
        if not np.any(ok):
            continue
        pick = ok & in_z if np.any(ok & in_z) else ok
        idx = np.flatnonzero(pick)
        return WaypointStatus.FALLBACK_CLEARANCE, np.asarray(S[idx[int(np.argmax(cl[idx]))]])
    # Nothing outside every true circle: outside the obstacles' (no-fly zones) if possible,
    # the farthest from the aircraft; else the largest clearance from everything.
    last = len(_TIERS) - 1
    ok = _clearance(S, obs, last) >= 0.0 if obs else np.ones(S.shape[0], dtype=bool)
    if np.any(ok) and nbr:
        idx = np.flatnonzero(ok)
        return WaypointStatus.FALLBACK_CLEARANCE, np.asarray(
            S[idx[int(np.argmax(_clearance(S[idx], nbr, last)))]], dtype=float)
    cl = _clearance(S, hazards, last)
    return WaypointStatus.FALLBACK_CLEARANCE, np.asarray(S[int(np.argmax(cl))], dtype=float)


# ---------------------------------------------------------------------------------------------
# Stateful convenience wrapper (history and fallback counts; still no clock, no I/O)


class WaypointGenerator:
    """Runs :func:`waypoint_step` for one aircraft, keeping its last two points and counts.

    Parameters
    ----------
    cfg : WaypointConfig
    uav_id : int
    z0 : (2,) array
        Initial reference point (the aircraft's position).
    heading0_rad : float
        Initial direction of B (the aircraft's heading); the second point is placed one
        ``d_min`` behind ``z0`` along it so that B is defined from the first step.
    """

    def __init__(self, cfg: WaypointConfig, uav_id: int, z0: Array, heading0_rad: float) -> None:
        self.cfg = cfg
        self.uav_id = uav_id
        self.z_prev = np.asarray(z0, dtype=float).reshape(2).copy()
        self.z_prev2 = self.z_prev - cfg.d_min * geo.unit(heading0_rad)
        self.counts: dict[WaypointStatus, int] = {s: 0 for s in WaypointStatus}
        self._fallbacks = 0  # the FALLBACK_* part of counts, kept as it grows (read every step)
        self.stale_caps = 0
        """Steps in which a lost neighbour's circle was held at DMPC_STALE_CAP_S."""
        self.last: WaypointResult | None = None

    def step(
        self,
        point_time_s: float,
        *,
        goal_ne_m: Array | None = None,
        neighbours: Sequence[NeighbourPlan] = (),
        obstacles: Sequence[Obstacle] = (),
        formation: Formation | None = None,
        region_z: tuple[Array, Array] | None = None,
    ) -> WaypointResult:
        """One reference step; the new point becomes the previous point."""
        res = waypoint_step(self.cfg, WaypointInput(
            self.uav_id, point_time_s, self.z_prev, self.z_prev2, goal_ne_m, neighbours,
            obstacles, formation, region_z))
        self.counts[res.status] += 1
        self._fallbacks += res.status.is_fallback
        self.stale_caps += any(n.endswith(":stale_cap") for n in res.notes)
        if res.status is not WaypointStatus.FALLBACK_INVALID:
            self.z_prev2, self.z_prev = self.z_prev, res.point.copy()
        self.last = res
        return res

    def plan(self, time_s: float, point_time_s: float,
             position_ne_m: Array | Sequence[float] | None = None,
             velocity_ne_m_s: Array | Sequence[float] | None = None) -> NeighbourPlan:
        """The :class:`NeighbourPlan` to publish after :meth:`step` (``point_time_s`` of the
        newest point). Plain floats: the message holds floats, and a two-vector in numpy
        costs more in calls than in arithmetic."""
        z0, z1 = self.z_prev.tolist()
        q0, q1 = self.z_prev2.tolist()
        s0, s1 = z0 - q0, z1 - q1
        pos = (z0, z1) if position_ne_m is None else (float(position_ne_m[0]),
                                                      float(position_ne_m[1]))
        vel = (s0 / self.cfg.tau_s, s1 / self.cfg.tau_s) if velocity_ne_m_s is None else (
            float(velocity_ne_m_s[0]), float(velocity_ne_m_s[1]))
        return NeighbourPlan(
            uav_id=self.uav_id, time_s=time_s, position_ne_m=pos, velocity_ne_m_s=vel,
            planned_point_ne_m=(z0, z1), point_time_s=point_time_s,
            planned_step_ne_m=(s0, s1), delta_m=self.cfg.delta_m, radius_m=self.cfg.r_uav_m,
        )

    @property
    def fallback_count(self) -> int:
        """Steps that ended in a fallback (any ``FALLBACK_*`` status)."""
        return self._fallbacks


def paper_formation(leader_id: int = 0, frame: FormationFrame = "leader_course") -> Formation:
    """The sec. 6 formation as corrected in NOTES.md: a symmetric V of four followers."""
    return Formation(leader_id, (
        FormationSlot(leader_id + 1, 100.0, 135.0),
        FormationSlot(leader_id + 2, 200.0, 135.0),
        FormationSlot(leader_id + 3, 100.0, -135.0),
        FormationSlot(leader_id + 4, 200.0, -135.0),
    ), frame)
