"""What aircraft share for the reference layer (Ariola et al. 2016, sec. 3): plans, hazards, shape.

Published over Zenoh every outer step. Planar north-east frame (``_ne``, x north, y east), metres,
seconds of simulated time.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

Vec2 = tuple[float, float]

FormationFrame = Literal["leader_course", "inertial"]


@dataclass(frozen=True, slots=True)
class NeighbourPlan:
    """One aircraft's last reference point, as its neighbours need it for (1a) and (4).

    Each aircraft publishes this after every reference step; the receiver turns it into the
    avoidance circle of eq. (8) (radius ``R_i + R_j + delta_i + delta_j + Delta_j``) and, when the
    sender is the leader, into the formation point (4).
    """

    uav_id: int
    time_s: float
    """Simulated time the message was made (of ``position_ne_m`` and ``velocity_ne_m_s``)."""
    position_ne_m: Vec2
    """Estimated present position."""
    velocity_ne_m_s: Vec2
    """Estimated present ground velocity."""
    planned_point_ne_m: Vec2
    """The newest reference point ``z~(t+N-1)`` seen from the receiver's next step."""
    point_time_s: float
    """The time ``planned_point_ne_m`` stands for (``t + (N-1) tau`` in the receiver's step).

    The receiver compares it with the time of its own new point: a gap longer than one outer
    step means the plan is stale and the avoidance radius grows by the sender's top speed times
    the extra age.
    """
    planned_step_ne_m: Vec2
    """The sender's last reference step ``z~(t+N-1) - z~(t+N-2)``: its reference course (the
    frame of the formation angle) and speed."""
    delta_m: float
    """The sender's tracking uncertainty ``delta_j`` (tube extent plus inner-loop error)."""
    radius_m: float
    """The sender's circumscribing radius ``R_j``."""


@dataclass(frozen=True, slots=True)
class Obstacle:
    """A circular no-fly zone, fixed or moving (a constant velocity or a waypoint track).

    The centre at time ``t`` is ``centre_ne_m`` at ``time_s``, then either moves at
    ``velocity_ne_m_s`` or, when ``track_ne_m`` is given, flies to each track point in turn at
    ``track_speed_m_s`` and stops at the last one (a loop repeats the track from the first).
    """

    obstacle_id: int
    centre_ne_m: Vec2
    radius_m: float
    time_s: float = 0.0
    """Time at which the centre is ``centre_ne_m``."""
    velocity_ne_m_s: Vec2 = (0.0, 0.0)
    track_ne_m: tuple[Vec2, ...] = ()
    track_speed_m_s: float = 0.0
    track_loop: bool = False


@dataclass(frozen=True, slots=True)
class FormationSlot:
    """One follower's place in the l-alpha formation (4): distance and angle from the leader."""

    uav_id: int
    l_m: float
    alpha_deg: float
    """Measured from north towards east (``inertial``) or from the leader's course
    (``leader_course``): 180 is straight behind, +135 behind on the right."""


@dataclass(frozen=True, slots=True)
class Formation:
    """The formation shape: a single leader and each follower's slot (sec. 3.1)."""

    leader_id: int
    slots: tuple[FormationSlot, ...]
    frame: FormationFrame = "leader_course"
    """``leader_course`` (default): alpha turns with the leader's reference course.
    ``inertial``: alpha fixed from north, as in the paper's eq. (4)."""

    def slot(self, uav_id: int) -> FormationSlot | None:
        """The slot of ``uav_id``, or None for the leader and aircraft not in the formation."""
        for s in self.slots:
            if s.uav_id == uav_id:
                return s
        return None


@dataclass(frozen=True, slots=True)
class DmpcStatus:
    """One companion's outer step, for telemetry (Zenoh ``aeroswarm/S/uav/<id>/dmpc``, MCAP).

    Planar NE frame, metres and seconds of simulated time.
    """

    uav_id: int
    time_s: float
    position_ne_m: Vec2
    """The measured position the step started from."""
    velocity_ne_m_s: Vec2
    reference_point_ne_m: Vec2
    """The reference z~(t) the aircraft should be at now."""
    new_point_ne_m: Vec2
    """The new reference point z~(t+N) from layer 1."""
    planned_ne_m: tuple[Vec2, ...]
    """The tube MPC's nominal positions x^(t..t+N)."""
    accel_cmd_ne_m_s2: Vec2
    """The applied input (19) sent to the autopilot."""
    tube_extent_m: float
    delta_m: float
    waypoint_status: str
    mpc_status: str
    waypoint_solve_s: float
    mpc_solve_s: float
    step_s: float
    """Whole outer step on the companion, both QPs and everything around them."""
    fallbacks: int
    """Fallbacks counted so far (both layers)."""
    neighbours: int
    stale_neighbours: int
    formation_error_m: float
    """Eq. (21) against the leader's last plan (NaN for the leader)."""
    keep_out_rows: int = 0
    """Obstacle rows the tube MPC's plan needed this step (0: none, its plan stayed clear;
    -1: its QP with them was infeasible and the plan without them was applied)."""
