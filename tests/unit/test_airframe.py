"""Checks of the aeroswarm UAV's JSBSim model against Table 1 and flying-qualities sanity."""

from __future__ import annotations

import dataclasses
import math
import time

import numpy as np
import pytest

from autopilot.geo import GeoOrigin
from autopilot.msg.actuators import ActuatorControls
from autopilot.msg.state import TruthState
from sim.airframe import Airframe, InitialCondition, TrimResult, WindConfig

ORIGIN = GeoOrigin(40.85, 14.27, 100.0)
ALT_M = 300.0  # above the origin: 400 m AMSL
MASS_KG = 29.0
S_M2 = 1.0
CL_MAX = 1.4
G = 9.80665


def airborne(v: float, heading: float = 0.0, **kw: object) -> Airframe:
    return Airframe(ORIGIN, InitialCondition((0.0, 0.0, -ALT_M), heading, v), **kw)  # type: ignore[arg-type]


def hold(a: Airframe, trim: TrimResult, armed: bool = True) -> ActuatorControls:
    return ActuatorControls(
        time_us=0,
        aileron=trim.aileron,
        elevator=trim.elevator,
        rudder=trim.rudder,
        throttle=trim.throttle,
        armed=armed,
    )


def rho_at(a: Airframe) -> float:
    t = a.truth()
    return t.static_pressure_hpa * 100.0 / (287.053 * (t.air_temperature_degc + 273.15))


# ---------------------------------------------------------------------------------------------
def test_truth_fills_every_field_consistently():
    a = airborne(30.0, heading=90.0)
    t = a.truth()
    assert isinstance(t, TruthState)
    for f in dataclasses.fields(TruthState):
        value = getattr(t, f.name)
        flat = value if isinstance(value, tuple) else (value,)
        assert all(math.isfinite(float(x)) for x in flat), f.name
    assert t.time_us == 0 and not t.on_ground
    assert t.position_ned_m == pytest.approx((0.0, 0.0, -ALT_M), abs=1e-3)
    assert t.alt_m == pytest.approx(ORIGIN.alt_m + ALT_M, abs=1e-3)
    assert t.true_airspeed_m_s == pytest.approx(30.0, abs=1e-6)
    assert t.velocity_ned_m_s[1] == pytest.approx(30.0, abs=0.05)  # flying east
    assert t.euler_rad[2] == pytest.approx(math.pi / 2, abs=1e-6)
    w, x, y, z = t.attitude_q
    assert w * w + x * x + y * y + z * z == pytest.approx(1.0)
    # trimmed level flight: the accelerometer reads about -g on body z, and pitch = alpha
    assert t.accel_body_m_s2[2] == pytest.approx(-G * math.cos(t.euler_rad[1]), abs=0.05)
    assert t.euler_rad[1] == pytest.approx(t.alpha_rad, abs=1e-4)
    rho = rho_at(a)
    assert t.qbar_hpa == pytest.approx(0.5 * rho * 30.0**2 / 100.0, rel=1e-3)
    assert 900 < t.static_pressure_hpa < 1013.25 and 10 < t.air_temperature_degc < 15
    a.step(120)
    assert a.truth().time_us == 1_000_000 and a.time_s == pytest.approx(1.0)
    a.close()


def test_steady_wind_is_air_mass_velocity():
    a = airborne(30.0, heading=0.0, wind=WindConfig(steady_ned_m_s=(5.0, -3.0, 0.0)))
    t = a.truth()
    assert a.initial_trim is not None and a.initial_trim.ok
    assert t.wind_ned_m_s == pytest.approx((5.0, -3.0, 0.0), abs=1e-6)
    assert t.true_airspeed_m_s == pytest.approx(30.0, abs=1e-3)
    assert abs(t.beta_rad) < 1e-3
    ground = np.array(t.velocity_ned_m_s)
    air = ground - np.array(t.wind_ned_m_s)
    assert np.linalg.norm(air) == pytest.approx(30.0, abs=0.01)
    assert ground[0] == pytest.approx(35.0, abs=0.1) and ground[1] == pytest.approx(-3.0, abs=0.1)


# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("v", [25.0, 35.0, 46.0])
def test_level_trim_inside_control_ranges(v: float):
    a = airborne(v)
    tr = a.trim("level", v)
    assert tr.ok, tr.message
    assert abs(tr.elevator) < 1 and 0 < tr.throttle < 1
    assert abs(tr.aileron) < 0.2 and abs(tr.rudder) < 0.2
    assert -3.0 < tr.alpha_deg < 12.0
    # trimmed means trimmed: 10 s hands-off keeps speed and height
    a.set_controls(hold(a, tr))
    a.step(1200)
    t = a.truth()
    assert t.true_airspeed_m_s == pytest.approx(v, abs=1.0)
    assert t.position_ned_m[2] == pytest.approx(-ALT_M, abs=5.0)


def test_max_cruise_46_m_s_with_throttle_margin():
    tr = airborne(46.0).trim("level", 46.0)
    assert tr.ok and tr.throttle < 0.9


def test_stall_speed_at_mtow_near_18_m_s():
    """Lowest speed with a level trim (alpha held below the stall) vs sqrt(2W/(rho S CLmax))."""
    a = airborne(30.0)
    rho = rho_at(a)
    v_formula = math.sqrt(2 * MASS_KG * G / (rho * S_M2 * CL_MAX))
    lo, hi = 12.0, 30.0  # fails at lo, trims at hi
    while hi - lo > 0.1:
        mid = 0.5 * (lo + hi)
        if a.trim("level", mid).ok:
            hi = mid
        else:
            lo = mid
    assert hi == pytest.approx(v_formula, rel=0.10)
    assert 16.5 < hi < 20.0


# ---------------------------------------------------------------------------------------------
def test_coordinated_30_deg_turn_trims_and_holds_altitude_for_a_circle():
    v = 30.0
    a = airborne(v)
    tr = a.trim("turn", v, bank_deg=30.0)
    assert tr.ok, tr.message
    assert abs(tr.elevator) < 1 and 0 < tr.throttle < 1 and abs(tr.aileron) < 1
    assert abs(tr.rudder) < 1
    t0 = a.truth()
    assert t0.euler_rad[0] == pytest.approx(math.radians(30.0), abs=math.radians(1.0))
    h0 = -t0.position_ned_m[2]
    period = 2 * math.pi * v / (G * math.tan(math.radians(30.0)))
    turned, last_psi, worst = 0.0, t0.euler_rad[2], 0.0
    n = 0
    while turned < 2 * math.pi:
        a.set_controls(hold(a, tr))  # open loop: the trimmed controls, nothing else
        a.step(12)
        t = a.truth()
        d = (t.euler_rad[2] - last_psi + math.pi) % (2 * math.pi) - math.pi
        turned += d
        last_psi = t.euler_rad[2]
        worst = max(worst, abs(-t.position_ned_m[2] - h0))
        n += 12
        assert n * a.dt_s < 2 * period, "the turn does not close"
    assert n * a.dt_s == pytest.approx(period, rel=0.05)
    assert worst < 10.0


# ---------------------------------------------------------------------------------------------
def _doublet(channel: str, amplitude: float = 0.2, v: float = 35.0) -> list[TruthState]:
    a = airborne(v)
    tr = a.initial_trim
    assert tr is not None and tr.ok
    base = hold(a, tr)
    out = []
    for k in range(int(6.0 / a.dt_s)):
        t = k * a.dt_s
        u = amplitude if 0.5 <= t < 1.0 else (-amplitude if 1.0 <= t < 1.5 else 0.0)
        a.set_controls(dataclasses.replace(base, **{channel: getattr(base, channel) + u}))
        a.step()
        out.append(a.truth())
    return out


def test_elevator_up_pitches_nose_up_and_short_period_is_damped():
    log = _doublet("elevator")
    q = np.array([s.rates_body_rad_s[1] for s in log])
    i = int(0.75 / (1 / 120))
    assert q[i] > 0.05  # +elevator (pilot pulls) -> nose up
    assert np.max(np.abs(q[int(4.0 * 120) :])) < 0.2 * np.max(np.abs(q))


def test_aileron_right_rolls_right():
    log = _doublet("aileron")
    p = np.array([s.rates_body_rad_s[0] for s in log])
    assert p[int(0.75 * 120)] > 0.1
    assert p[int(1.25 * 120)] < -0.1


def test_rudder_right_yaws_right_and_dutch_roll_is_damped():
    log = _doublet("rudder")
    r = np.array([s.rates_body_rad_s[2] for s in log])
    beta = np.array([s.beta_rad for s in log])
    assert r[int(0.75 * 120)] > 0.02  # nose right
    assert beta[int(0.75 * 120)] < 0  # nose right of the wind: wind from the left
    late = np.max(np.abs(r[int(4.5 * 120) :]))
    assert late < 0.3 * np.max(np.abs(r))


def test_modes_from_jsbsim_linearisation_are_damped():
    a = airborne(35.0)
    m = a.modes()
    assert 0.3 < m["short_period"].damping < 1.0 and 0.5 < m["short_period"].period_s < 3.0
    assert 0.08 < m["dutch_roll"].damping < 0.6 and 0.5 < m["dutch_roll"].period_s < 3.0
    assert m["phugoid"].damping > 0.0
    assert m["roll"].time_constant_s < 0.5
    # no dihedral: the spiral may diverge, but slowly (time to double > 12 s, MIL-F-8785C level 2)
    assert m["spiral"].eigenvalue.real < math.log(2) / 12.0


# ---------------------------------------------------------------------------------------------
def test_sits_at_rest_then_takes_off():
    a = Airframe(ORIGIN, InitialCondition((0.0, 0.0, 0.0), 0.0, 0.0, on_ground=True))
    assert a.initial_trim is not None and a.initial_trim.ok
    idle = ActuatorControls(0, 0.0, 0.0, 0.0, 0.0, armed=True)
    a.set_controls(idle)
    a.step(600)
    t = a.truth()
    assert t.on_ground
    assert np.linalg.norm(t.velocity_ned_m_s) < 0.05
    assert np.linalg.norm(t.position_ned_m[:2]) < 0.05
    a.set_controls(dataclasses.replace(idle, throttle=1.0, elevator=0.3))
    # not armed: throttle forced to 0
    b = Airframe(ORIGIN, InitialCondition((0.0, 0.0, 0.0), 0.0, 0.0, on_ground=True))
    b.set_controls(dataclasses.replace(idle, throttle=1.0, armed=False))
    b.step(600)
    assert np.linalg.norm(b.truth().velocity_ned_m_s) < 0.05
    lifted_at = None
    for k in range(int(30.0 * 120)):
        a.step()
        if not a.truth().on_ground and lifted_at is None:
            lifted_at = k / 120
        if lifted_at is not None and -a.truth().position_ned_m[2] > 20.0:
            break
    t = a.truth()
    assert lifted_at is not None and lifted_at < 15.0
    assert -t.position_ned_m[2] > 20.0
    assert abs(t.position_ned_m[1]) < 20.0  # roughly straight down the runway


def test_parked_in_a_headwind_stays_put():
    a = Airframe(
        ORIGIN,
        InitialCondition((0.0, 0.0, 0.0), 0.0, 0.0, on_ground=True),
        wind=WindConfig((-5.0, 0.0, 0.0)),
    )
    assert a.truth().true_airspeed_m_s == pytest.approx(5.0, abs=1e-6)
    a.step(1200)
    t = a.truth()
    assert t.on_ground and np.linalg.norm(t.position_ned_m[:2]) < 0.05


# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("kind", ["milspec", "tustin"])
def test_turbulence_is_deterministic_per_seed(kind: str):
    wind = WindConfig((3.0, 1.0, 0.0), kind, turbulence_wind_20ft_m_s=8.0, turbulence_severity=4)

    def run(seed: int) -> list[TruthState]:
        a = airborne(30.0, wind=wind, seed=seed)
        assert a.initial_trim is not None and a.initial_trim.ok
        out = []
        for _ in range(20):
            a.step(12)
            out.append(a.truth())
        return out

    first, again, other = run(7), run(7), run(8)
    assert first == again
    assert first != other
    # two airframes stepped in turn in one process (as the world runs a swarm) do not share
    # a random stream: each matches its solo run
    a = airborne(30.0, wind=wind, seed=7)
    b = airborne(30.0, wind=wind, seed=8)
    la, lb = [], []
    for _ in range(20):
        a.step(12)
        b.step(12)
        la.append(a.truth())
        lb.append(b.truth())
    assert la == first and lb == other
    w = np.array([s.wind_ned_m_s for s in first])
    assert np.all(np.isfinite(w))
    assert np.std(w[:, 0]) > 0.05  # turbulence is really on
    assert np.mean(w[:, 0]) == pytest.approx(3.0, abs=2.0)  # about the steady wind


def test_step_speed():
    a = airborne(30.0)
    n = 12_000
    t0 = time.perf_counter()
    a.step(n)
    rate = n / (time.perf_counter() - t0)
    assert rate > 20_000, f"{rate:.0f} steps/s"


def test_truth_matches_the_geo_projection_and_constructor_exactly():
    # truth() inlines GeoOrigin.to_ned and builds TruthState through a fast constructor: both
    # must agree with the ordinary paths to the bit.
    a = airborne(30.0, heading=45.0)
    for _ in range(5):
        a.step(60)
        t = a.truth()
        assert t.position_ned_m == ORIGIN.to_ned(t.lat_deg, t.lon_deg, t.alt_m)
        again = TruthState(**{f.name: getattr(t, f.name) for f in dataclasses.fields(t)})
        assert type(t) is TruthState and again == t and hash(again) == hash(t)
        assert repr(again) == repr(t)
    a.origin = GeoOrigin(40.0, 14.0, 0.0)  # a new origin is picked up
    t = a.truth()
    assert t.position_ned_m == a.origin.to_ned(t.lat_deg, t.lon_deg, t.alt_m)
    a.close()


@pytest.mark.parametrize("fault", ["nan_elevator", "altitude_overflow"])
def test_a_diverged_airframe_is_held_and_the_fleet_flies_on(fault):
    """A JSBSim state gone NaN (seen once: a dead autopilot's airframe flown into the ground on
    its last commands; not reproducible on demand, so forced here with a NaN elevator command
    written into JSBSim itself), or finite but beyond anything that flies (seen once too: an
    altitude whose millimetres overflow MAVLink's int32, the world died encoding it; forced by
    writing JSBSim's altitude), is held at its last sane state, logged and counted, and its
    frames still encode; the other airframe flies on unchanged."""
    from autopilot.mavlink.codec import MavlinkCodec
    from autopilot.params import ParamStore
    from sim.world import PARAMS, Fleet

    def fleet() -> Fleet:
        return Fleet(GeoOrigin(41.1, 14.2, 50.0),
                     [InitialCondition((0.0, 0.0, -300.0), 0.0, 30.0)] * 2, WindConfig(), 1,
                     ParamStore(PARAMS, {}))

    ref, f = fleet(), fleet()
    codec = MavlinkCodec(0, 51)
    try:
        for k in range(240):
            if k == 60 and fault == "nan_elevator":
                f.airframes[1]._fdm["fcs/elevator-cmd-norm"] = math.nan  # the forced fault
            elif k == 60:
                f.airframes[1]._fdm["position/h-sl-ft"] = 1.0e10  # 3,048 km up
            ref.sense()
            for imu, gps, truth in f.sense():
                for m in (imu, gps, truth):
                    if m is not None:
                        assert codec.encode(m)
            ref.advance([None, None])
            f.advance([None, None])
        assert list(f.wrecked) == [1] and 60 / 120 <= f.wrecked[1]["time_s"] <= 70 / 120
        held = f.truths[1]
        assert math.isfinite(held.lat_deg + held.alt_m) and held.time_us == round(239 * 1e6 / 120)
        assert f.truths[0] == ref.truths[0]
    finally:
        ref.close()
        f.close()
