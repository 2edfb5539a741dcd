"""The aeroswarm UAV airframe: JSBSim's flight dynamics behind aeroswarm's messages.

This is the only module in aeroswarm that imports :mod:`jsbsim` or names JSBSim property paths.
The aircraft model is ``sim/aircraft/aeroswarm_uav/aeroswarm_uav.xml`` (derivation in
``docs/airframe.md``).

Sign conventions
----------------
:class:`autopilot.msg.ActuatorControls` uses the pilot's convention (PX4's): aileron +1 rolls
right, elevator +1 is stick back (trailing edge up, nose up), rudder +1 is right pedal (nose right).
JSBSim's stock convention, which the model follows, is positive elevator trailing edge down (nose
down) and positive rudder trailing edge left (nose left). This module negates elevator and rudder
on the way in (:meth:`Airframe.set_controls`) and on the way out (:class:`TrimResult`); aileron and
throttle pass through unchanged.

Frames: positions are NED metres about the swarm's :class:`~autopilot.geo.GeoOrigin`; JSBSim
integrates on the WGS-84 ellipsoid and positions convert through
:meth:`GeoOrigin.to_ned` / :meth:`GeoOrigin.to_geodetic` (PX4's local projection). The ground is a
plane at the origin's altitude, or at the initial position's altitude for an on-ground start.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from pathlib import Path

import jsbsim
import numpy as np

from autopilot.geo import EARTH_RADIUS_M, GeoOrigin
from autopilot.msg.actuators import ActuatorControls
from autopilot.msg.state import TruthState
from sim.sensors import _fast_constructor

ROOT_DIR = Path(__file__).resolve().parent
"""JSBSim root: aircraft in ``aircraft/``, the engine and propeller beside the aircraft."""
AIRCRAFT = "aeroswarm_uav"
ENGINE_DIR = f"aircraft/{AIRCRAFT}/engine"

FT = 0.3048  # m per ft
PSF_TO_HPA = 47.880_258_98 / 100.0

_log = logging.getLogger(__name__)


class _JSBSimLog(jsbsim.FGLogger):
    """Routes JSBSim's messages (trim reports, warnings) to :mod:`logging`, never to stdout."""

    def __init__(self) -> None:
        super().__init__()
        self._parts: list[str] = []
        self._level = logging.DEBUG

    def set_level(self, level: jsbsim.LogLevel) -> None:
        # trim failures come back in TrimResult; only JSBSim's fatal errors are worth a warning
        self._level = logging.ERROR if level >= jsbsim.LogLevel.FATAL else logging.DEBUG

    def file_location(self, filename: str, line: int) -> None:
        pass

    def message(self, message: str) -> None:
        self._parts.append(message)

    def format(self, format: jsbsim.LogFormat) -> None:
        pass

    def flush(self) -> None:
        text = "".join(self._parts).strip()
        self._parts.clear()
        if text:
            _log.log(self._level, "JSBSim: %s", text)


_LOGGER: _JSBSimLog | None = None  # module reference keeps the Python object alive for JSBSim


def _install_logger() -> None:
    """Install the JSBSim-to-logging bridge once per process (JSBSim's logger is global)."""
    global _LOGGER
    if _LOGGER is None:
        _LOGGER = _JSBSimLog()
        jsbsim.set_logger(_LOGGER)
        jsbsim.FGJSBBase().debug_lvl = 0


TURBULENCE_TYPES = {"none": 0, "milspec": 3, "tustin": 4}  # JSBSim FGWinds::tType
TRIM_MODES = {"level": 1, "turn": 5, "ground": 2}  # JSBSim TrimMode: tFull, tTurn, tGround

MAX_ALT_M = 1.0e5
"""Beyond this altitude (above or below sea level) an airframe's physics has diverged."""
MAX_SPEED_M_S = 1.0e3
"""Beyond this true airspeed an airframe's physics has diverged."""

# State read in truth(), in this order: one cached property node each (faster than fdm[path]).
_TRUTH_PROPS = (
    "position/lat-geod-deg",
    "position/long-gc-deg",
    "position/h-sl-meters",
    "velocities/v-north-fps",
    "velocities/v-east-fps",
    "velocities/v-down-fps",
    "attitude/phi-rad",
    "attitude/theta-rad",
    "attitude/psi-rad",
    "velocities/p-rad_sec",
    "velocities/q-rad_sec",
    "velocities/r-rad_sec",
    "forces/fbx-total-lbs",
    "forces/fby-total-lbs",
    "forces/fbz-total-lbs",
    "inertia/mass-slugs",
    "velocities/vtrue-fps",
    "velocities/vc-fps",
    "aero/alpha-rad",
    "aero/beta-rad",
    "gear/wow",
    "atmosphere/P-psf",
    "atmosphere/T-R",
    "aero/qbar-psf",
    "atmosphere/total-wind-north-fps",
    "atmosphere/total-wind-east-fps",
    "atmosphere/total-wind-down-fps",
)


@dataclass(frozen=True, slots=True)
class InitialCondition:
    """Where and how an airframe starts."""

    position_ned_m: tuple[float, float, float]
    """About the swarm origin; d = -height above the origin's altitude."""
    heading_deg: float
    airspeed_m_s: float
    """True airspeed; 0 for on ground."""
    on_ground: bool = False


@dataclass(frozen=True, slots=True)
class WindConfig:
    """Steady wind and MIL-F-8785C turbulence."""

    steady_ned_m_s: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Velocity of the air mass (the direction the wind blows TO)."""
    turbulence: str = "none"
    """``"none"``, ``"milspec"`` (Dryden form) or ``"tustin"`` (Dryden, Tustin-discretised)."""
    turbulence_wind_20ft_m_s: float = 0.0
    """MIL-F-8785C wind speed at 20 ft, which sets the low-altitude intensity."""
    turbulence_severity: int = 0
    """MIL-F-8785C probability-of-exceedance index 0..7 (0 off, 3 moderate, 4 severe-ish)."""


@dataclass(frozen=True, slots=True)
class TrimResult:
    """Outcome of :meth:`Airframe.trim`; controls normalised, in aeroswarm's sign convention."""

    ok: bool
    elevator: float
    aileron: float
    rudder: float
    throttle: float
    alpha_deg: float
    message: str


@dataclass(frozen=True, slots=True)
class Mode:
    """One eigenmode of the linearised rigid-body dynamics."""

    name: str
    eigenvalue: complex
    """Per second; a pair is given by its upper (positive imaginary) member."""

    @property
    def natural_frequency_rad_s(self) -> float:
        return abs(self.eigenvalue)

    @property
    def damping(self) -> float:
        """Damping ratio; 1 for a stable real mode, negative if divergent."""
        wn = abs(self.eigenvalue)
        return -self.eigenvalue.real / wn if wn > 0 else 1.0

    @property
    def period_s(self) -> float:
        """Damped period; inf for a real mode."""
        return 2 * math.pi / self.eigenvalue.imag if self.eigenvalue.imag > 0 else math.inf

    @property
    def time_constant_s(self) -> float:
        """-1/Re(lambda); negative for a divergent mode (then -time to e-fold)."""
        return -1.0 / self.eigenvalue.real if self.eigenvalue.real else math.inf


_get_double = jsbsim.FGPropertyNode.get_double_value  # unbound: map() calls it per node in C
# truth() builds its TruthState positionally, in this order.
_new_truth_state = _fast_constructor(TruthState, (
    "time_us", "lat_deg", "lon_deg", "alt_m", "position_ned_m", "velocity_ned_m_s", "attitude_q",
    "euler_rad", "rates_body_rad_s", "accel_body_m_s2", "true_airspeed_m_s",
    "indicated_airspeed_m_s", "alpha_rad", "beta_rad", "on_ground", "static_pressure_hpa",
    "air_temperature_degc", "qbar_hpa", "wind_ned_m_s"))


def _euler_to_quat(phi: float, theta: float, psi: float) -> tuple[float, float, float, float]:
    """ZYX Euler angles to the body-to-NED quaternion (w, x, y, z)."""
    cr, sr = math.cos(phi / 2), math.sin(phi / 2)
    cp, sp = math.cos(theta / 2), math.sin(theta / 2)
    cy, sy = math.cos(psi / 2), math.sin(psi / 2)
    q = (
        cr * cp * cy + sr * sp * sy,
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
    )
    # q and -q are one rotation; keep w >= 0 so equal attitudes give equal messages
    return q if q[0] >= 0 else (-q[0], -q[1], -q[2], -q[3])


class Airframe:
    """One aeroswarm UAV flown by JSBSim.

    Parameters
    ----------
    origin
        The swarm origin; positions are NED metres about it.
    ic
        Initial position, heading, airspeed and whether on the ground.
    dt_s
        Integration step.
    wind
        Steady wind and turbulence; ``None`` for calm air.
    seed
        Seed of JSBSim's random generator (turbulence); equal seeds give identical runs.
    trim_on_init
        Airborne: trim level flight at the initial airspeed and hold the trimmed controls until
        the first :meth:`set_controls`. On ground: settle on the gear (JSBSim ground trim).
        A failed initial trim leaves the untrimmed initial condition (see :attr:`initial_trim`).
    """

    def __init__(
        self,
        origin: GeoOrigin,
        ic: InitialCondition,
        dt_s: float = 1 / 120,
        wind: WindConfig | None = None,
        seed: int = 0,
        trim_on_init: bool = True,
    ) -> None:
        if dt_s <= 0:
            raise ValueError(f"dt_s must be positive, got {dt_s}")
        wind = wind or WindConfig()
        if wind.turbulence not in TURBULENCE_TYPES:
            raise ValueError(
                f"turbulence {wind.turbulence!r}: want one of {list(TURBULENCE_TYPES)}"
            )
        if not 0 <= wind.turbulence_severity <= 7:
            raise ValueError(f"turbulence_severity {wind.turbulence_severity}: want 0..7")
        self.origin = origin
        self.ic = ic
        self.wind = wind
        self.dt_s = float(dt_s)
        self._steps = 0
        self.diverged = False
        """JSBSim's state was not all finite at the last :meth:`truth`."""
        _install_logger()  # JSBSim writes to stdout otherwise
        fdm = jsbsim.FGFDMExec(str(ROOT_DIR), None)
        fdm.set_debug_level(0)
        fdm.set_engine_path(ENGINE_DIR)
        if not fdm.load_model(AIRCRAFT):
            raise RuntimeError(f"JSBSim could not load {AIRCRAFT} from {ROOT_DIR}")
        fdm.set_dt(self.dt_s)
        self._fdm = fdm
        pm = fdm.get_property_manager()
        nodes = [pm.get_node(p) for p in _TRUTH_PROPS]
        missing = [p for p, n in zip(_TRUTH_PROPS, nodes, strict=True) if n is None]
        if missing:
            raise RuntimeError(f"JSBSim model lacks properties {missing}")
        self._nodes: list[jsbsim.FGPropertyNode] = [n for n in nodes if n is not None]
        self._ned_origin: GeoOrigin | None = None  # origin whose trigonometry _ned_trig holds
        self._ned_trig = (0.0, 0.0, 1.0)
        fdm["simulation/randomseed"] = int(seed)

        # Turbulence is switched on only for real steps (see _turbulence); the steady wind goes
        # in after each run_ic (which resets it to the IC's).
        self._turb_type = TURBULENCE_TYPES[wind.turbulence]
        fdm["atmosphere/turb-type"] = 0
        if wind.turbulence != "none":
            fdm["atmosphere/turbulence/milspec/windspeed_at_20ft_AGL-fps"] = (
                wind.turbulence_wind_20ft_m_s / FT
            )
            fdm["atmosphere/turbulence/milspec/severity"] = wind.turbulence_severity

        lat, lon, alt = origin.to_geodetic(*ic.position_ned_m)
        ground_alt = alt if ic.on_ground else origin.alt_m
        fdm["ic/terrain-elevation-ft"] = ground_alt / FT
        fdm["ic/lat-geod-deg"] = lat
        fdm["ic/long-gc-deg"] = lon
        fdm["ic/psi-true-deg"] = ic.heading_deg
        if ic.on_ground:
            fdm["ic/h-agl-ft"] = 0.45 / FT  # gear legs just touching; ground trim settles it
            fdm["ic/vt-fps"] = 0.0
        else:
            fdm["ic/h-sl-ft"] = alt / FT
            fdm["ic/vw-mag-fps"] = 0.0
            fdm["ic/u-fps"] = ic.airspeed_m_s / FT  # along the body x axis: alpha = beta = 0
            fdm["ic/v-fps"] = 0.0
            fdm["ic/w-fps"] = 0.0
        if not fdm.run_ic():
            raise RuntimeError("JSBSim rejected the initial condition")
        # No propulsion/set-running: the brushless motor needs no start, and JSBSim's InitRunning
        # would spin the propeller up at full throttle, leaving it turning on the ground.
        self._rebase_in_wind()
        self.initial_trim: TrimResult | None = None
        if trim_on_init:
            if ic.on_ground:
                self.initial_trim = self.trim("ground")
            elif ic.airspeed_m_s > 0:
                self.initial_trim = self.trim("level", ic.airspeed_m_s)
        self._turbulence(True)

    # ------------------------------------------------------------------------------------------
    @property
    def time_s(self) -> float:
        """Simulated time since construction (trims do not advance it)."""
        return self._steps * self.dt_s

    def set_controls(self, c: ActuatorControls) -> None:
        """Command the surfaces and throttle; throttle is 0 when not armed."""
        thr = min(max(c.throttle, 0.0), 1.0) if c.armed else 0.0
        self._apply(
            min(max(c.aileron, -1.0), 1.0),
            -min(max(c.elevator, -1.0), 1.0),  # pilot nose-up +1 -> JSBSim trailing edge up -1
            -min(max(c.rudder, -1.0), 1.0),  # pilot nose-right +1 -> JSBSim trailing edge right -1
            thr,
        )

    def set_gust(self, gust_ned_m_s: tuple[float, float, float]) -> None:
        """Add a uniform gust to the steady wind (fault injection); (0, 0, 0) ends it.

        It changes the air mass at once (a sharp-edged gust), not the aircraft's ground motion.
        """
        for axis, steady, gust in zip(("north", "east", "down"), self.wind.steady_ned_m_s,
                                      gust_ned_m_s, strict=True):
            self._fdm[f"atmosphere/wind-{axis}-fps"] = (steady + gust) / FT

    def step(self, n: int = 1) -> None:
        """Advance ``n`` steps of :attr:`dt_s`."""
        run = self._fdm.run
        for _ in range(n):
            run()
        self._steps += n

    def truth(self) -> TruthState:
        """The true state now, every field of :class:`TruthState` filled."""
        # Called for every airframe at every step: the properties come through their cached nodes
        # in one C-level pass, and the origin projection is GeoOrigin.to_ned inlined with the
        # origin's trigonometry precomputed (same expressions, so the same floats).
        (
            lat,
            lon,
            alt,
            vn,
            ve,
            vd,
            phi,
            theta,
            psi,
            p,
            q,
            r,
            fx,
            fy,
            fz,
            mass_slug,
            vt,
            vc,
            alpha,
            beta,
            wow,
            p_psf,
            t_r,
            qbar,
            wn,
            we,
            wd,
        ) = raw = tuple(map(_get_double, self._nodes))
        # Every field below derives from these: one sum tells whether JSBSim's state is still
        # numbers (it went NaN once, a dead autopilot's airframe in the ground: see Fleet).
        # Finite is not enough: once a dead autopilot's airframe went so far that its altitude
        # in millimetres overflowed MAVLink's int32 (the world died encoding it). Nothing that
        # flies is 100 km up or down, nor past Mach 3.
        self.diverged = not (math.isfinite(sum(raw)) and abs(alt) < MAX_ALT_M
                             and abs(vt) * FT < MAX_SPEED_M_S)
        g = FT / mass_slug  # lbf / slug = ft/s^2 -> m/s^2
        # positional, in the field order _fast_constructor checked (see _new_truth_state)
        return _new_truth_state(
            round(self._steps * self.dt_s * 1e6),  # time_us
            lat,
            lon,
            alt,
            self._to_ned(lat, lon, alt),  # position_ned_m
            (vn * FT, ve * FT, vd * FT),  # velocity_ned_m_s
            _euler_to_quat(phi, theta, psi),  # attitude_q
            (phi, theta, psi),  # euler_rad
            (p, q, r),  # rates_body_rad_s
            # total force without gravity over mass: the specific force an accelerometer reads
            (fx * g, fy * g, fz * g),  # accel_body_m_s2
            vt * FT,  # true_airspeed_m_s
            vc * FT,  # indicated_airspeed_m_s
            alpha,
            beta,
            wow > 0.5,  # on_ground
            p_psf * PSF_TO_HPA,  # static_pressure_hpa
            t_r * 5.0 / 9.0 - 273.15,  # air_temperature_degc
            qbar * PSF_TO_HPA,  # qbar_hpa
            (wn * FT, we * FT, wd * FT),  # wind_ned_m_s
        )

    def _to_ned(self, lat_deg: float, lon_deg: float, alt_m: float) -> tuple[float, float, float]:
        """``self.origin.to_ned(lat_deg, lon_deg, alt_m)``, bit for bit, at about half the cost."""
        o = self.origin
        if o is not self._ned_origin:  # the origin's trigonometry, once per origin
            lat0 = math.radians(o.lat_deg)
            self._ned_origin = o
            self._ned_trig = (math.radians(o.lon_deg), math.sin(lat0), math.cos(lat0))
        lon0, sin_lat0, cos_lat0 = self._ned_trig
        lat = math.radians(lat_deg)
        dlon = math.radians(lon_deg) - lon0
        sin_lat, cos_lat = math.sin(lat), math.cos(lat)
        cos_dlon = math.cos(dlon)
        arg = sin_lat0 * sin_lat + cos_lat0 * cos_lat * cos_dlon
        # max(-1.0, min(1.0, arg)), NaN included (it becomes 1.0 there too)
        arg = arg if arg < 1.0 else 1.0
        arg = arg if arg > -1.0 else -1.0
        c = math.acos(arg)
        k = c / math.sin(c) if abs(c) > 1e-12 else 1.0
        north = k * (cos_lat0 * sin_lat - sin_lat0 * cos_lat * cos_dlon)
        east = k * cos_lat * math.sin(dlon)
        return (north * EARTH_RADIUS_M, east * EARTH_RADIUS_M, o.alt_m - alt_m)

    def trim(
        self, kind: str = "level", airspeed_m_s: float | None = None, bank_deg: float = 0.0
    ) -> TrimResult:
        """Trim with JSBSim's own trim routine from the current position and heading.

        Parameters
        ----------
        kind
            ``"level"`` (JSBSim full trim, wings level), ``"turn"`` (steady coordinated turn at
            ``bank_deg``, positive right) or ``"ground"`` (at rest on the gear).
        airspeed_m_s
            True airspeed; the current one if ``None``. Ignored for ``"ground"``.
        bank_deg
            Bank angle of the ``"turn"`` trim.

        Returns
        -------
        TrimResult
            On success the airframe is left in the trimmed state, holding the trimmed controls.
            On failure ``ok`` is False, ``message`` says why, and the state is JSBSim's last try.
        """
        if kind not in TRIM_MODES:
            raise ValueError(f"trim kind {kind!r}: want one of {list(TRIM_MODES)}")
        fdm = self._fdm
        self._turbulence(False)
        fdm["ic/lat-geod-deg"] = fdm["position/lat-geod-deg"]
        fdm["ic/long-gc-deg"] = fdm["position/long-gc-deg"]
        fdm["ic/psi-true-deg"] = math.degrees(fdm["attitude/psi-rad"])
        fdm["ic/vw-mag-fps"] = 0.0  # trims are in calm air; _rebase_in_wind adds the wind
        fdm["ic/theta-deg"] = 0.0
        fdm["ic/p-rad_sec"] = 0.0
        fdm["ic/q-rad_sec"] = 0.0
        fdm["ic/r-rad_sec"] = 0.0
        v = 0.0
        if kind != "ground":
            v = fdm["velocities/vtrue-fps"] * FT if airspeed_m_s is None else airspeed_m_s
            fdm["ic/h-sl-ft"] = fdm["position/h-sl-ft"]
        fdm["ic/phi-deg"] = bank_deg if kind == "turn" else 0.0
        # velocity along the body x axis (alpha = beta = 0 to start the search from)
        fdm["ic/u-fps"] = v / FT
        fdm["ic/v-fps"] = 0.0
        fdm["ic/w-fps"] = 0.0
        # Trim from zero trim-tab offsets; the routine drives pitch trim, aileron, rudder, throttle.
        for prop in ("fcs/pitch-trim-cmd-norm", "fcs/roll-trim-cmd-norm", "fcs/yaw-trim-cmd-norm"):
            fdm[prop] = 0.0
        ok, message = True, "trimmed"
        try:
            fdm["simulation/do_simple_trim"] = TRIM_MODES[kind]
        except jsbsim.TrimFailureError as exc:
            ok, message = False, f"JSBSim trim failed: {exc}"
        # Fold the trim offsets into the commands, so set_controls sees the whole deflection.
        ail = fdm["fcs/aileron-cmd-norm"] + fdm["fcs/roll-trim-cmd-norm"]
        elev = fdm["fcs/elevator-cmd-norm"] + fdm["fcs/pitch-trim-cmd-norm"]
        rud = fdm["fcs/rudder-cmd-norm"] + fdm["fcs/yaw-trim-cmd-norm"]
        thr = fdm["fcs/throttle-cmd-norm"]
        if kind == "ground":
            ail = elev = rud = thr = 0.0
        for prop in ("fcs/pitch-trim-cmd-norm", "fcs/roll-trim-cmd-norm", "fcs/yaw-trim-cmd-norm"):
            fdm[prop] = 0.0
        self._apply(ail, elev, rud, thr)
        self._rebase_in_wind()
        self._turbulence(True)
        return TrimResult(
            ok=ok,
            elevator=-elev,
            aileron=ail,
            rudder=-rud,
            throttle=thr,
            alpha_deg=math.degrees(fdm["aero/alpha-rad"]),
            message=message,
        )

    def modes(self) -> dict[str, Mode]:
        """Eigenmodes of JSBSim's linearisation about the current (trimmed) state.

        The longitudinal block (airspeed, alpha, pitch, pitch rate, propeller speed) gives the
        short period (faster complex pair) and the phugoid; the lateral block (sideslip, roll,
        roll rate, yaw rate) gives the Dutch roll (complex pair), the roll subsidence (fastest real
        root) and the spiral (slowest real root).
        """
        self._turbulence(False)  # calm-air modes; also keeps dt = 0 passes out of the filters
        lin = jsbsim.FGLinearization(self._fdm)
        self._turbulence(True)
        a_mat = np.asarray(lin.system_matrix)
        names = list(lin.x_names)

        def eig(states: tuple[str, ...]) -> np.ndarray:
            idx = [names.index(s) for s in states]
            return np.linalg.eigvals(a_mat[np.ix_(idx, idx)])

        lon = eig(("Vt", "Alpha", "Theta", "Q", "Rpm0"))
        lat = eig(("Beta", "Phi", "P", "R"))
        lon_pairs = sorted((e for e in lon if e.imag > 1e-9), key=abs)
        lat_pairs = [e for e in lat if e.imag > 1e-9]
        lat_real = sorted((e for e in lat if abs(e.imag) <= 1e-9), key=lambda e: e.real)
        out: dict[str, Mode] = {}
        if len(lon_pairs) == 2:
            out["phugoid"] = Mode("phugoid", complex(lon_pairs[0]))
            out["short_period"] = Mode("short_period", complex(lon_pairs[1]))
        if lat_pairs:
            out["dutch_roll"] = Mode("dutch_roll", complex(lat_pairs[0]))
        if len(lat_real) == 2:
            out["roll"] = Mode("roll", complex(lat_real[0]))
            out["spiral"] = Mode("spiral", complex(lat_real[1]))
        return out

    def close(self) -> None:
        """Release the JSBSim instance; the airframe is unusable afterwards."""
        self._fdm = None  # type: ignore[assignment]
        self._nodes = []

    # ------------------------------------------------------------------------------------------
    def _apply(self, ail: float, elev: float, rud: float, thr: float) -> None:
        """Write JSBSim-signed commands."""
        fdm = self._fdm
        fdm["fcs/aileron-cmd-norm"] = ail
        fdm["fcs/elevator-cmd-norm"] = elev
        fdm["fcs/rudder-cmd-norm"] = rud
        fdm["fcs/throttle-cmd-norm"] = thr

    def _turbulence(self, on: bool) -> None:
        """Switch the configured turbulence on or off.

        Off during run_ic, trims and zero-time passes: JSBSim's Tustin filter divides by the time
        step, so one pass with dt = 0 leaves NaN in its state for good.
        """
        self._fdm["atmosphere/turb-type"] = self._turb_type if on else 0

    def _rebase_in_wind(self) -> None:
        """Put the steady wind into the air mass, keeping the current air-relative motion.

        JSBSim's initial condition handles wind inconsistently (``ic/vw-dir-deg`` and ``ic/vt``
        disagree on its sign, and ``run_ic`` overwrites the atmosphere's wind with the IC's), so
        initial conditions and trims are set up in calm air; this then re-initialises the state
        with ground velocity = air velocity + wind, attitude and rates unchanged, and sets the wind.
        A steady uniform wind does not change the aerodynamic trim.
        """
        fdm = self._fdm
        wn, we, wd = (w / FT for w in self.wind.steady_ned_m_s)
        if wn or we or wd:
            if not fdm["gear/wow"] and fdm["velocities/vtrue-fps"] > 1.0:  # airborne, moving
                vn = fdm["velocities/v-north-fps"] - fdm["atmosphere/total-wind-north-fps"]
                ve = fdm["velocities/v-east-fps"] - fdm["atmosphere/total-wind-east-fps"]
                vd = fdm["velocities/v-down-fps"] - fdm["atmosphere/total-wind-down-fps"]
                state = {
                    "ic/lat-geod-deg": fdm["position/lat-geod-deg"],
                    "ic/long-gc-deg": fdm["position/long-gc-deg"],
                    "ic/h-sl-ft": fdm["position/h-sl-ft"],
                    "ic/phi-rad": fdm["attitude/phi-rad"],
                    "ic/theta-rad": fdm["attitude/theta-rad"],
                    "ic/psi-true-rad": fdm["attitude/psi-rad"],
                    "ic/p-rad_sec": fdm["velocities/p-rad_sec"],
                    "ic/q-rad_sec": fdm["velocities/q-rad_sec"],
                    "ic/r-rad_sec": fdm["velocities/r-rad_sec"],
                }
                fdm["ic/vw-mag-fps"] = 0.0
                # velocities first: JSBSim's IC re-derives the attitude when they change after it
                fdm["ic/vn-fps"] = vn + wn
                fdm["ic/ve-fps"] = ve + we
                fdm["ic/vd-fps"] = vd + wd
                for prop, value in state.items():
                    fdm[prop] = value
                fdm.run_ic()
        fdm["atmosphere/wind-north-fps"] = wn
        fdm["atmosphere/wind-east-fps"] = we
        fdm["atmosphere/wind-down-fps"] = wd
        # one pass without integrating, so the derived values (airspeed, alpha, wind) are current
        fdm.suspend_integration()
        fdm.run()
        fdm.resume_integration()
