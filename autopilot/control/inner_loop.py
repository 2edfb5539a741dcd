"""The inner loop (paper sec. 5, Fig. 5): PID cascades from speed, heading and altitude references
to the four actuator commands, run every tau_in (FW_LOOP_HZ, 50 Hz by default).

::

    V_ref ---> [PI + trim + accel ff] ------------------------------------------> throttle
    psi_ref -> [coordinated turn: atan(V (psi_dot_ff + K e_psi) / g), +-35 deg]
                  --> phi_ref --> [PI on roll, D on gyro p] --------------------> aileron
    r - r_coord (gyro) -> [washout] -> [-K_yd] --+
    r_coord = g sin(phi) cos(theta) / V -> [K_turn] --+
    aileron -> [K_ari] (adverse yaw) ---------------+
    f_y (accel) -> [PI to 0] -----------------------+----------------------------> rudder
    h_ref ---> [K_alt e_h, climb-rate limit] = h'_cmd -> asin(./V) + theta_trim
                  + alpha_1g ((V_trim/V)^2 / cos phi - 1) + I(h'_cmd - h') --> theta_ref
                  --> [PI on pitch, D on gyro q minus the turn's q] -------------> elevator

Every gain is a parameter (``PARAMS``). The surface gains are scheduled with airspeed by
V_trim / V: the steady roll (pitch) rate per unit of aileron (elevator) grows linearly with V
(control moment ~ V^2, damping moment ~ V), so this keeps the attitude loops' bandwidth constant.

Mode changes are bumpless: the bank, pitch and airspeed references are slew-rate limited from the
ones in force (so a switch from stick to heading or altitude hold cannot step a surface), and the
speed loop taking over from a manual throttle is initialised (Pid.bumpless) to continue it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from autopilot.control import ParamSource, param_values
from autopilot.control.feedback_linearization import wrap_pi
from autopilot.control.pid import Pid
from autopilot.msg.actuators import ActuatorControls
from autopilot.msg.estimate import VehicleEstimate
from autopilot.params import Param

G_M_S2 = 9.80665

PARAMS: tuple[Param, ...] = (
    Param("FW_LOOP_HZ", 40.0, "Hz", 10.0, 400.0, "Inner-loop rate 1/tau_in"),
    Param("FW_AIRSPD_TRIM", 30.0, "m/s", 18.0, 46.0,
          "Trim airspeed: surface gains are scheduled by FW_AIRSPD_TRIM / V"),
    Param("FW_AIRSPD_MIN", 23.0, "m/s", 10.0, 40.0,
          "Airspeed floor used in the gain schedule and the turn kinematics"),
    Param("FW_SCALE_MAX", 2.0, "", 1.0, 4.0, "Largest airspeed gain scale (and 1/x the smallest)"),
    # Speed -> throttle.
    Param("FW_THR_P", 0.12, "1/(m/s)", 0.0, 2.0, "Throttle per m/s of airspeed error"),
    Param("FW_THR_I", 0.03, "1/m", 0.0, 1.0, "Throttle integral gain, per m/s per s"),
    Param("FW_THR_IMAX", 0.4, "", 0.0, 1.0, "Throttle integrator limit"),
    Param("FW_THR_TRIM", 0.55, "", 0.0, 1.0, "Throttle for level flight at trim airspeed"),
    Param("FW_THR_ACC_FF", 0.3, "1/(m/s2)", 0.0, 2.0,
          "Throttle per m/s2 of commanded along-track acceleration (m / max thrust)"),
    Param("FW_THR_CLB_FF", 1.5, "", 0.0, 5.0,
          "Throttle per unit sin(commanded flight-path angle) (m g / max thrust, partial)"),
    Param("FW_SPD_SLEW", 1.5, "m/s2", 0.1, 10.0,
          "Slew-rate limit of the airspeed reference (what the propeller can give, bumpless)"),
    Param("FW_THR_MIN", 0.0, "", 0.0, 1.0, "Lowest throttle command"),
    Param("FW_THR_MAX", 1.0, "", 0.0, 1.0, "Highest throttle command"),
    # Heading -> bank -> aileron.
    Param("FW_HDG_P", 0.25, "1/s", 0.0, 2.0,
          "Turn rate per rad of heading error (heading time constant 1/FW_HDG_P)"),
    Param("FW_R_LIM", 35.0, "deg", 5.0, 60.0, "Bank reference limit in the automatic modes"),
    Param("FW_R_SLEW", 90.0, "deg/s", 10.0, 720.0,
          "Slew-rate limit of the bank reference (bumpless mode switches)"),
    Param("FW_R_P", 1.2, "1/rad", 0.0, 5.0, "Aileron per rad of roll error (tau ~ 0.4 s)"),
    Param("FW_R_I", 0.05, "1/(rad s)", 0.0, 5.0, "Aileron integral gain on roll error"),
    Param("FW_R_D", 0.08, "s/rad", 0.0, 1.0, "Aileron per rad/s of roll rate (damping)"),
    Param("FW_R_IMAX", 0.2, "", 0.0, 1.0, "Aileron integrator limit"),
    # Yaw damper and sideslip -> rudder.
    Param("FW_YAW_DAMP", 0.3, "s/rad", 0.0, 2.0, "Rudder per rad/s of washed-out yaw rate"),
    Param("FW_YAW_WO_TC", 1.0, "s", 0.1, 10.0,
          "Yaw-damper washout time constant (passes the Dutch roll, blocks steady turns)"),
    Param("FW_SLIP_P", 0.05, "s2/m", 0.0, 1.0, "Rudder per m/s2 of lateral specific force"),
    Param("FW_SLIP_I", 0.05, "s/m", 0.0, 1.0, "Rudder integral gain on lateral specific force"),
    Param("FW_RUD_IMAX", 0.3, "", 0.0, 1.0, "Rudder integrator limit"),
    Param("FW_RUD_TURN_FF", 0.4, "s/rad", 0.0, 2.0,
          "Rudder per rad/s of the coordinated-turn yaw rate g sin(phi) cos(theta) / V "
          "(the steady-turn rudder, fed forward)"),
    Param("FW_RUD_AIL_FF", 0.6, "", -1.0, 1.0,
          "Aileron-rudder interconnect: rudder per unit aileron (adverse-yaw cancellation)"),
    # Altitude -> pitch -> elevator.
    Param("FW_ALT_P", 0.2, "1/s", 0.0, 2.0,
          "Climb rate per m of altitude error (altitude time constant 1/FW_ALT_P)"),
    Param("FW_ALT_I", 0.005, "rad/m", 0.0, 0.1,
          "Pitch integral gain on climb-rate error (learns the trim angle of attack)"),
    Param("FW_HDOT_P", 0.03, "rad/(m/s)", 0.0, 0.5,
          "Pitch per m/s of climb-rate error (damps the climb; ~1/V)"),
    Param("FW_ALT_IMAX", 0.15, "rad", 0.0, 0.5, "Altitude-loop integrator limit"),
    Param("FW_CLMB_MAX", 5.0, "m/s", 0.5, 15.0, "Climb-rate limit of the altitude loop"),
    Param("FW_SINK_MAX", 5.0, "m/s", 0.5, 15.0, "Sink-rate limit of the altitude loop"),
    Param("FW_P_TRIM", 2.5, "deg", -10.0, 15.0, "Pitch attitude in level flight at trim speed"),
    Param("FW_P_RLL_FF", 6.0, "deg", 0.0, 20.0,
          "Angle of attack per g at trim speed: pitch ff alpha_1g (1/cos(phi) - 1) in turns"),
    Param("FW_P_LIM_MAX", 20.0, "deg", 0.0, 45.0, "Highest pitch reference"),
    Param("FW_P_LIM_MIN", -15.0, "deg", -45.0, 0.0, "Lowest pitch reference"),
    Param("FW_P_SLEW", 15.0, "deg/s", 1.0, 360.0,
          "Slew-rate limit of the pitch reference (bumpless mode switches)"),
    Param("FW_P_P", 4.0, "1/rad", 0.0, 5.0, "Elevator per rad of pitch error"),
    Param("FW_P_I", 0.8, "1/(rad s)", 0.0, 5.0, "Elevator integral gain on pitch error"),
    Param("FW_P_D", 0.4, "s/rad", 0.0, 1.0, "Elevator per rad/s of pitch rate (damping)"),
    Param("FW_P_IMAX", 0.3, "", 0.0, 1.0, "Elevator integrator limit"),
    Param("FW_ELEV_TRIM", 0.05, "", -0.5, 0.5, "Elevator feed-forward (trim)"),
    # STABILIZE: stick to attitude.
    Param("FW_MAN_R_MAX", 45.0, "deg", 5.0, 60.0, "Bank reference at full roll stick"),
    Param("FW_MAN_P_MAX", 25.0, "deg", 5.0, 45.0, "Pitch reference at full pitch stick"),
)


def _clamp(x: float, lo: float, hi: float) -> float:
    return lo if x < lo else hi if x > hi else x


@dataclass(frozen=True, slots=True)
class InnerRef:
    """References for one inner step.

    ``roll_rad`` / ``pitch_rad`` / ``throttle`` override the heading / altitude / speed loops
    (STABILIZE and manual throttle); the overridden loop tracks the override so switching back is
    bumpless.
    """

    airspeed_m_s: float
    heading_rad: float
    """Heading, or course when ``track_course``."""
    altitude_m: float
    """Above the swarm origin (-down)."""
    heading_rate_rad_s: float = 0.0
    """Feed-forward turn rate (the feedback linearization's psi_dot, guidance's V/R)."""
    accel_m_s2: float = 0.0
    """Feed-forward along-track acceleration (the feedback linearization's a_t)."""
    track_course: bool = False
    """Hold the course over ground instead of the heading (guidance modes, in wind)."""
    roll_rad: float | None = None
    pitch_rad: float | None = None
    throttle: float | None = None


@dataclass(frozen=True, slots=True)
class Surfaces:
    """Normalised commands, signs as :class:`~autopilot.msg.actuators.ActuatorControls`."""

    aileron: float
    elevator: float
    rudder: float
    throttle: float

    def to_actuator_controls(self, time_us: int, armed: bool = True) -> ActuatorControls:
        return ActuatorControls(time_us, self.aileron, self.elevator, self.rudder, self.throttle,
                                armed)


@dataclass(frozen=True, slots=True)
class InnerLoopDebug:
    """The intermediate signals of one step (for logs and tuning)."""

    roll_ref_rad: float
    pitch_ref_rad: float
    heading_error_rad: float
    climb_rate_cmd_m_s: float
    airspeed_scale: float
    yaw_rate_washout_rad_s: float
    pitch_bank_ff_rad: float
    climb_limited: bool
    roll_override: bool
    pitch_override: bool
    valid: bool
    """False when the estimate was unusable: the output is the trim command."""


class InnerLoop:
    """The inner-loop cascade; one :meth:`step` per tau_in.

    Parameters
    ----------
    params
        A parameter source (ParamStore, dict); names missing from it take their defaults.
    """

    def __init__(self, params: ParamSource | None = None) -> None:
        self.p = param_values(PARAMS, params)
        p = self.p
        self.tau_in_s = 1.0 / p["FW_LOOP_HZ"]
        rad = math.radians
        self.roll_lim = rad(p["FW_R_LIM"])
        self.pitch_min = rad(p["FW_P_LIM_MIN"])
        self.pitch_max = rad(p["FW_P_LIM_MAX"])
        self.speed_pid = Pid(p["FW_THR_P"], p["FW_THR_I"], out_min=p["FW_THR_MIN"],
                             out_max=p["FW_THR_MAX"], i_min=-p["FW_THR_IMAX"],
                             i_max=p["FW_THR_IMAX"])
        self.roll_pid = Pid(p["FW_R_P"], p["FW_R_I"], p["FW_R_D"], out_min=-1.0, out_max=1.0,
                            i_min=-p["FW_R_IMAX"], i_max=p["FW_R_IMAX"])
        self.pitch_pid = Pid(p["FW_P_P"], p["FW_P_I"], p["FW_P_D"], out_min=-1.0, out_max=1.0,
                             i_min=-p["FW_P_IMAX"], i_max=p["FW_P_IMAX"])
        # The altitude loop's proportional part is the climb-rate command (outside the Pid, so
        # it can be rate-limited); the Pid integrates the climb-rate error within the pitch
        # limits.
        self.alt_pid = Pid(p["FW_HDOT_P"], p["FW_ALT_I"], out_min=self.pitch_min,
                           out_max=self.pitch_max, i_min=-p["FW_ALT_IMAX"], i_max=p["FW_ALT_IMAX"])
        self.slip_pid = Pid(p["FW_SLIP_P"], p["FW_SLIP_I"], out_min=-1.0, out_max=1.0,
                            i_min=-p["FW_RUD_IMAX"], i_max=p["FW_RUD_IMAX"])
        self._engaged = False
        self._roll_ref = 0.0
        self._pitch_ref = 0.0
        self._throttle = p["FW_THR_TRIM"]
        self._v_ref = 0.0
        self._yaw_lp = 0.0
        self._throttle_override = False

    # -- helpers ---------------------------------------------------------------------------

    def stick_to_attitude(self, roll_stick: float, pitch_stick: float) -> tuple[float, float]:
        """STABILIZE: sticks in [-1, 1] to (roll, pitch) references in rad.

        Roll stick right (+) banks right; pitch stick back (+) pitches up. A non-finite stick
        reads as centred.
        """
        rs = roll_stick if math.isfinite(roll_stick) else 0.0
        ps = pitch_stick if math.isfinite(pitch_stick) else 0.0
        return (_clamp(rs, -1.0, 1.0) * math.radians(self.p["FW_MAN_R_MAX"]),
                _clamp(ps, -1.0, 1.0) * math.radians(self.p["FW_MAN_P_MAX"]))

    def trim(self) -> Surfaces:
        """The neutral command: wings level, trim elevator and throttle."""
        return Surfaces(0.0, self.p["FW_ELEV_TRIM"], 0.0, self.p["FW_THR_TRIM"])

    def reset(self) -> None:
        """Forget every integrator and filter; the next step re-engages from the estimate."""
        for pid in (self.speed_pid, self.roll_pid, self.pitch_pid, self.alt_pid, self.slip_pid):
            pid.reset()
        self._engaged = False

    def _engage(self, est: VehicleEstimate) -> None:
        """First step: start the references from the aircraft's present attitude."""
        roll, pitch, _ = est.euler_rad
        self._roll_ref = _clamp(roll, -self.roll_lim, self.roll_lim)
        self._pitch_ref = _clamp(pitch, self.pitch_min, self.pitch_max)
        self._yaw_lp = 0.0
        self._v_ref = est.airspeed_m_s
        self._engaged = True

    # -- the loop ---------------------------------------------------------------------------

    def step(
        self, est: VehicleEstimate, ref: InnerRef, dt_s: float
    ) -> tuple[Surfaces, InnerLoopDebug]:
        """One inner step: actuator commands for estimate ``est`` and references ``ref``.

        Parameters
        ----------
        est
            The current estimate. Without a valid attitude the step returns :meth:`trim`
            (flagged in the debug record) and resets the loops.
        ref
            References; non-finite automatic references hold the previous bank/pitch references.
        dt_s
            Time since the previous step (nominally tau_in).
        """
        p = self.p
        roll, pitch, yaw = est.euler_rad
        rp, rq, rr = est.rates_body_rad_s
        usable = est.attitude_valid and all(
            math.isfinite(x) for x in (roll, pitch, yaw, rp, rq, rr, est.airspeed_m_s,
                                       est.position_ned_m[2], dt_s)
        ) and dt_s > 0.0
        if not usable:
            self.reset()
            return self.trim(), InnerLoopDebug(0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, False,
                                               False, False, False)
        if not self._engaged:
            self._engage(est)

        v = max(est.airspeed_m_s, p["FW_AIRSPD_MIN"])
        scale = _clamp(p["FW_AIRSPD_TRIM"] / v, 1.0 / p["FW_SCALE_MAX"], p["FW_SCALE_MAX"])
        # The kinematic turn rate of a coordinated turn at the present bank, and the body rates
        # it implies: a steady turn is not a disturbance for the rate dampers.
        phi_c = _clamp(roll, -1.2, 1.2)
        turn_rate = G_M_S2 * math.tan(phi_c) / v
        q_turn = turn_rate * math.sin(roll) * math.cos(pitch)

        # ---- lateral: heading -> bank -> aileron --------------------------------------------
        roll_override = ref.roll_rad is not None and math.isfinite(ref.roll_rad)
        hdg_err = 0.0
        if roll_override:
            assert ref.roll_rad is not None
            man = math.radians(p["FW_MAN_R_MAX"])
            target = _clamp(ref.roll_rad, -man, man)
        elif math.isfinite(ref.heading_rad) and math.isfinite(ref.heading_rate_rad_s):
            use_course = ref.track_course and est.ground_speed_m_s > 5.0
            psi = est.course_rad if use_course else yaw
            hdg_err = wrap_pi(ref.heading_rad - psi)
            psi_dot_cmd = ref.heading_rate_rad_s + p["FW_HDG_P"] * hdg_err
            target = _clamp(math.atan(v * psi_dot_cmd / G_M_S2), -self.roll_lim, self.roll_lim)
        else:
            target = self._roll_ref
        slew = math.radians(p["FW_R_SLEW"]) * dt_s
        self._roll_ref += _clamp(target - self._roll_ref, -slew, slew)

        self.roll_pid.kp = p["FW_R_P"] * scale
        self.roll_pid.ki = p["FW_R_I"] * scale
        self.roll_pid.kd = p["FW_R_D"] * scale
        aileron = self.roll_pid.update(self._roll_ref, roll, dt_s, measurement_rate=rp)

        # ---- directional: yaw damper + sideslip -> rudder ----------------------------------
        # The yaw rate of a coordinated turn at the present bank is not a disturbance: the damper
        # acts on the rest (washed out against estimator offsets), and the turn's own rate gets
        # its steady rudder fed forward.
        r_coord = G_M_S2 * math.sin(phi_c) * math.cos(pitch) / v
        a = dt_s / (p["FW_YAW_WO_TC"] + dt_s)
        self._yaw_lp += a * (rr - r_coord - self._yaw_lp)
        r_hp = rr - r_coord - self._yaw_lp
        fy = est.accel_body_m_s2[1] if math.isfinite(est.accel_body_m_s2[1]) else 0.0
        # Positive sideslip (wind from the right) gives a negative side force; it needs
        # right (positive) rudder, so the loop drives f_y to zero with output -K f_y.
        self.slip_pid.kp = p["FW_SLIP_P"] * scale
        self.slip_pid.ki = p["FW_SLIP_I"] * scale
        rud_ff = (-p["FW_YAW_DAMP"] * r_hp + p["FW_RUD_TURN_FF"] * r_coord) * scale \
            + p["FW_RUD_AIL_FF"] * aileron
        rudder = self.slip_pid.update(0.0, fy, dt_s, feedforward=rud_ff)

        # ---- longitudinal: altitude -> pitch -> elevator ------------------------------------
        pitch_override = ref.pitch_rad is not None and math.isfinite(ref.pitch_rad)
        h = -est.position_ned_m[2]
        climb_cmd = 0.0
        climb_limited = False
        bank_ff = 0.0
        if pitch_override:
            assert ref.pitch_rad is not None
            man = math.radians(p["FW_MAN_P_MAX"])
            pitch_target = _clamp(ref.pitch_rad, -man, man)
        elif math.isfinite(ref.altitude_m):
            e_h = ref.altitude_m - h
            raw = p["FW_ALT_P"] * e_h
            climb_cmd = _clamp(raw, -p["FW_SINK_MAX"], p["FW_CLMB_MAX"])
            climb_limited = climb_cmd != raw
            gamma_cmd = math.asin(_clamp(climb_cmd / v, -0.9, 0.9))
            # Lift ~ alpha V^2 must carry m g / cos(phi): the angle of attack needed is
            # alpha_1g (V_trim / V)^2 / cos(phi). Its change from trim is fed forward, so neither
            # a bank nor a speed change has to be learned by the slow altitude integrator.
            cos_phi = math.cos(_clamp(roll, -1.05, 1.05))
            bank_ff = math.radians(p["FW_P_RLL_FF"]) * (scale * scale / cos_phi - 1.0)
            ff = gamma_cmd + math.radians(p["FW_P_TRIM"]) + bank_ff
            # The integral acts on the climb-rate error, not on the altitude error: it learns
            # the trim (alpha, weight, thrust line) without storing the climb command of a
            # large altitude step, and the P term still zeroes the altitude error (at rest
            # h' = 0, so the climb command K e_h must be 0).
            h_dot = -est.velocity_ned_m_s[2] if math.isfinite(est.velocity_ned_m_s[2]) else 0.0
            pitch_target = self.alt_pid.update(climb_cmd, h_dot, dt_s, feedforward=ff)
        else:
            pitch_target = self._pitch_ref
        # The pitch reference is continuous across mode switches and engage: it slews from the
        # one in force. (Seeding the altitude integrator instead would store the climb command
        # of a large altitude error in it.)
        slew = math.radians(p["FW_P_SLEW"]) * dt_s
        self._pitch_ref += _clamp(pitch_target - self._pitch_ref, -slew, slew)

        self.pitch_pid.kp = p["FW_P_P"] * scale
        self.pitch_pid.ki = p["FW_P_I"] * scale
        self.pitch_pid.kd = p["FW_P_D"] * scale
        elevator = self.pitch_pid.update(self._pitch_ref, pitch, dt_s,
                                         feedforward=p["FW_ELEV_TRIM"],
                                         measurement_rate=rq - q_turn)

        # ---- speed -> throttle --------------------------------------------------------------
        thr_override = ref.throttle is not None and math.isfinite(ref.throttle)
        if thr_override:
            assert ref.throttle is not None
            throttle = _clamp(ref.throttle, p["FW_THR_MIN"], p["FW_THR_MAX"])
            self._v_ref = est.airspeed_m_s  # the speed loop takes over from the present speed
        else:
            target = ref.airspeed_m_s if math.isfinite(ref.airspeed_m_s) else self._v_ref
            step = p["FW_SPD_SLEW"] * dt_s
            dv = _clamp(target - self._v_ref, -step, step)
            self._v_ref += dv
            v_ref = self._v_ref
            acc = ref.accel_m_s2 if math.isfinite(ref.accel_m_s2) else 0.0
            ff = (p["FW_THR_TRIM"] + p["FW_THR_ACC_FF"] * acc
                  + p["FW_THR_CLB_FF"] * _clamp(climb_cmd / v, -0.9, 0.9))
            if self._throttle_override:
                self.speed_pid.bumpless(self._throttle, v_ref, est.airspeed_m_s, feedforward=ff)
            throttle = self.speed_pid.update(v_ref, est.airspeed_m_s, dt_s, feedforward=ff)
        self._throttle = throttle
        self._throttle_override = thr_override

        return (
            Surfaces(aileron, elevator, rudder, throttle),
            InnerLoopDebug(self._roll_ref, self._pitch_ref, hdg_err, climb_cmd, scale, r_hp,
                           bank_ff, climb_limited, roll_override, pitch_override, True),
        )
