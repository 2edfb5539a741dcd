"""The autopilot process (``aeroswarm autopilot --instance i``): thin glue around the library.

It connects to the world's HIL port like PX4 SITL, and on every HIL_SENSOR runs the estimator;
every inner-loop tick (tau_in) it runs the commander, the guidance for the active mode and the
PID cascade, polls the MAVLink server, and answers the world with HIL_ACTUATOR_CONTROLS stamped
with the sensor time. The companion's outer step is part of the lockstep: when the state stream to
the companion fires at time T, the autopilot waits for the companion's setpoint stamped T before it
answers the world (a silent companion is left behind after AP_CMP_WAIT_S and the setpoint-loss
failsafe takes over, in simulated time).
"""

from __future__ import annotations

import json
import logging
import math
import selectors
import socket
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

from autopilot import commander as commander_mod
from autopilot import control
from autopilot.commander import Commander, CommanderOutput, GuidanceTarget, TargetKind
from autopilot.control.estimator import Estimator
from autopilot.control.feedback_linearization import FeedbackLinearization, wrap_pi
from autopilot.control.guidance import Guidance
from autopilot.control.inner_loop import InnerLoop, InnerRef, Surfaces
from autopilot.errors import AeroswarmError
from autopilot.geo import GeoOrigin
from autopilot.mavlink import server as server_mod
from autopilot.mavlink import signing as signing_mod
from autopilot.mavlink.codec import MavlinkCodec, frame_msgid
from autopilot.mavlink.companion_link import COMPANION_COMPID
from autopilot.mavlink.server import MavlinkServer
from autopilot.mavlink.signing import Signing
from autopilot.mavlink.udp import UdpLinks
from autopilot.msg import ActuatorControls, GpsFix, ImuSample, TruthState, VehicleEstimate
from autopilot.params import Param, ParamStore, ParamTable

log = logging.getLogger("aeroswarm.autopilot")

PROCESS_PARAMS = (
    Param("AP_CONN_TMO_S", 30.0, "s", 0.1, 600,
          "Wall time to keep retrying the connection to the world's HIL port."),
    Param("AP_CMP_LOCKSTEP", 1, "", 0, 1,
          "1: the companion's outer step is part of the lockstep (wait for its setpoint).", int),
    # Longer than the companion's own wait for a silent neighbour (DMPC_NBR_WAIT_S, 10 s) plus a
    # step, or a healthy companion that waits one out is left behind at the same moment.
    Param("AP_CMP_WAIT_S", 20.0, "s", 0.01, 600,
          "Wall time to wait for the companion's setpoint before leaving it behind."),
    Param("AP_SITL_GUIDED_S", -1.0, "s", -1.0, 3600,
          "SITL start script: from this simulated time on, arm (once the pre-arm checks pass) "
          "and enter GUIDED, deterministically; -1 = off (arm and switch from a GCS)."),
)

PARAMS = ParamTable("autopilot", [*control.PARAMS, *commander_mod.PARAMS, *server_mod.PARAMS,
                                  *signing_mod.PARAMS, *PROCESS_PARAMS])

LOCAL_POSITION_NED_ID = 32
HEARTBEAT_ID = 0


class AutopilotError(AeroswarmError):
    """The autopilot cannot start or lost its world."""


@dataclass
class EstimatorErrors:
    """Estimator error against the world's truth (HIL_STATE_QUATERNION), for logs only."""

    samples: int = 0
    sum_pos_sq_m2: float = 0.0
    sum_att_sq_deg2: float = 0.0
    max_pos_m: float = 0.0
    max_att_deg: float = 0.0

    def add(self, est: VehicleEstimate, truth: TruthState) -> None:
        dp = [a - b for a, b in zip(est.position_ned_m, truth.position_ned_m, strict=True)]
        pos = math.sqrt(sum(d * d for d in dp))
        att = max(abs(math.degrees(wrap_pi(a - b)))
                  for a, b in zip(est.euler_rad, truth.euler_rad, strict=True))
        self.samples += 1
        self.sum_pos_sq_m2 += pos * pos
        self.sum_att_sq_deg2 += att * att
        self.max_pos_m = max(self.max_pos_m, pos)
        self.max_att_deg = max(self.max_att_deg, att)

    def rms(self) -> tuple[float, float]:
        if not self.samples:
            return (math.nan, math.nan)
        return (math.sqrt(self.sum_pos_sq_m2 / self.samples),
                math.sqrt(self.sum_att_sq_deg2 / self.samples))


@dataclass
class ProcessStats:
    sensor_steps: int = 0
    inner_ticks: int = 0
    companion_waits: int = 0
    companion_timeouts: int = 0
    hil_bad_frames: int = 0
    est: EstimatorErrors = field(default_factory=EstimatorErrors)


class Autopilot:
    """One aircraft's autopilot: the library pieces and the per-sample logic, no sockets."""

    def __init__(self, instance: int, params: ParamStore, origin: GeoOrigin,
                 param_path: Path | None = None, signing: Signing | None = None) -> None:
        self.instance = instance
        self.params = params
        self.origin = origin
        self.estimator = Estimator(origin, params)
        self.inner = InnerLoop(params)
        self.fl = FeedbackLinearization(params)
        self.guidance = Guidance(params)
        self.commander = Commander(params, origin)
        self.server = MavlinkServer(instance, params, self.commander, origin,
                                    param_path=param_path, signing=signing)
        self.stats = ProcessStats()
        self.surfaces: Surfaces = self.inner.trim()
        self._last_tick_us: int | None = None
        self._gps: GpsFix | None = None
        self._est: VehicleEstimate | None = None
        self._output: CommanderOutput | None = None
        self._aligned = False
        self.truth: TruthState | None = None
        self.tau_in_us = round(1e6 / float(params["FW_LOOP_HZ"]))
        guided_s = float(params["AP_SITL_GUIDED_S"])
        self._auto_guided_us: int | None = round(guided_s * 1e6) if guided_s >= 0 else None

    # -- the HIL side ------------------------------------------------------------------------
    def on_gps(self, fix: GpsFix) -> None:
        self._gps = fix
        self.estimator.update_gps(fix)

    def on_truth(self, truth: TruthState) -> None:
        """Ground truth: used only to log the estimator's error, never by the controller."""
        if not math.isfinite(truth.position_ned_m[0]):
            # Off the wire (HIL_STATE_QUATERNION) the local position comes from lat/lon.
            truth = replace(truth, position_ned_m=self.origin.to_ned(
                truth.lat_deg, truth.lon_deg, truth.alt_m))
        self.truth = truth
        if self._est is not None and self._est.valid:
            self.stats.est.add(self._est, truth)

    def on_sensor(self, imu: ImuSample) -> tuple[ActuatorControls, list[tuple[str, bytes]]]:
        """One HIL_SENSOR: estimator, and on inner ticks the whole cascade. Returns the answer
        for the world and the MAVLink frames to send."""
        self.stats.sensor_steps += 1
        self.estimator.update_imu(imu)
        now = imu.time_us
        frames: list[tuple[str, bytes]] = []
        if self._last_tick_us is None or now - self._last_tick_us >= self.tau_in_us - 500:
            dt = (now - self._last_tick_us) / 1e6 if self._last_tick_us is not None else 0.0
            self._last_tick_us = now
            frames = self._tick(now, dt)
        armed = self.commander.armed
        s = self.surfaces
        return (ActuatorControls(now, s.aileron, s.elevator, s.rudder,
                                 s.throttle if armed else 0.0, armed), frames)

    def _tick(self, now_us: int, dt_s: float) -> list[tuple[str, bytes]]:
        self.stats.inner_ticks += 1
        est = self.estimator.estimate()
        self._est = est
        if self._auto_guided_us is not None and now_us >= self._auto_guided_us:
            self._sitl_start(now_us)
        out = self.commander.step(now_us, est if est.valid else None)
        self._output = out
        if dt_s > 0:
            self.surfaces = self._fly(out.target, est, dt_s)
        return self.server.poll(now_us, est if est.valid else None, out, self._gps,
                                self.surfaces.throttle if out.armed else 0.0)

    def _sitl_start(self, now_us: int) -> None:
        """AP_SITL_GUIDED_S: arm and enter GUIDED as a GCS would, but at a fixed sim time."""
        c = self.commander
        if not c.armed and not c.request_arm(True, now_us).ok:
            return  # pre-arm checks not passed yet (estimator converging): try next tick
        r = c.request_mode(int(commander_mod.Mode.GUIDED), now_us, source="sitl start")
        if r.ok:
            log.info("autopilot %d: SITL start: armed, GUIDED at t = %.2f s", self.instance,
                     now_us / 1e6)
            self._auto_guided_us = None

    def handle(self, link: str, data: bytes, now_us: int) -> list[tuple[str, bytes]]:
        return self.server.handle(link, data, now_us)

    # -- the active mode's references for the inner loop -------------------------------------
    def _fly(self, t: GuidanceTarget, est: VehicleEstimate, dt_s: float) -> Surfaces:
        p = self.params
        if t.kind == TargetKind.MANUAL:
            m = t.manual
            if m is None:
                return self.inner.trim()
            self.inner.reset()
            return Surfaces(m.roll, m.pitch, m.yaw, m.throttle)
        pos_ne = (est.position_ned_m[0], est.position_ned_m[1])
        alt = t.altitude_m if math.isfinite(t.altitude_m) else est.altitude_m
        cruise = t.speed_m_s if math.isfinite(t.speed_m_s) else float(p["FW_AIRSPD_TRIM"])
        if t.kind == TargetKind.STABILIZE:
            m = t.manual
            roll, pitch = self.inner.stick_to_attitude(m.roll if m else 0.0, m.pitch if m else 0.0)
            ref = InnerRef(cruise, est.heading_rad, alt, roll_rad=roll, pitch_rad=pitch,
                           throttle=m.throttle if m else None)
        elif t.kind == TargetKind.HEADING_HOLD:
            ref = InnerRef(cruise, t.heading_rad, alt)
        elif t.kind == TargetKind.POSITION:
            tgt = (t.position_ned_m[0], t.position_ned_m[1])
            course = math.atan2(tgt[1] - pos_ne[1], tgt[0] - pos_ne[0])
            ref = InnerRef(cruise, course, alt, track_course=True)
        elif t.kind == TargetKind.LOITER_CIRCLE:
            r = abs(t.radius_m) if math.isfinite(t.radius_m) and t.radius_m != 0 else None
            if r is not None:
                # A circle tighter than the bank limit allows cannot be flown: orbit the
                # tightest one that leaves 15 % of the bank limit for the guidance to correct.
                v = max(est.ground_speed_m_s, est.airspeed_m_s, 1.0)
                tan_lim = math.tan(0.85 * math.radians(float(p["FW_R_LIM"])))
                r = max(r, v * v / (9.80665 * tan_lim))
            g = self.guidance.loiter(pos_ne, (t.position_ned_m[0], t.position_ned_m[1]),
                                     radius_m=r, clockwise=not (t.radius_m < 0),
                                     ground_speed_m_s=est.ground_speed_m_s)
            ref = InnerRef(cruise, g.course_rad, alt, heading_rate_rad_s=g.course_rate_rad_s,
                           track_course=True)
        else:  # ACCELERATION: the paper's eq. (20) in the ground frame the MPC plans in
            a = (t.accel_ned_m_s2[0], t.accel_ned_m_s2[1])
            vg = max(est.ground_speed_m_s, 1.0)
            fl = self.fl.step(a, vg, est.course_rad, dt_s)
            # The MPC plans ground velocity; fly the airspeed that gives the wanted ground speed.
            v_air = est.airspeed_m_s + (fl.airspeed_ref_m_s - vg)
            ref = InnerRef(v_air, fl.heading_ref_rad, alt,
                           heading_rate_rad_s=fl.heading_rate_ref_rad_s,
                           accel_m_s2=fl.accel_tangential_m_s2, track_course=True)
        surfaces, _ = self.inner.step(est, ref, dt_s)
        return surfaces


class AutopilotProcess:
    """Sockets around :class:`Autopilot`: the HIL TCP client and the UDP MAVLink links."""

    def __init__(self, ap: Autopilot, hil_addr: tuple[str, int], links: UdpLinks,
                 wall: Callable[[], float] = time.monotonic) -> None:
        self.ap = ap
        self.hil_addr = hil_addr
        self.links = links
        self.hil = MavlinkCodec(ap.instance + 1, 1)
        self._wall = wall
        self._stop = False
        self._sock: socket.socket | None = None
        self.now_us = 0
        self._cmp_in_lockstep = True
        self._hb_fwd_s = -1

    def stop(self) -> None:
        self._stop = True

    def connect(self) -> None:
        timeout = float(self.ap.params["AP_CONN_TMO_S"])
        deadline = self._wall() + timeout
        host, port = self.hil_addr
        while not self._stop:
            try:
                s = socket.create_connection((host, port), timeout=1.0)
                break
            except OSError as exc:
                if self._wall() > deadline:
                    raise AutopilotError(
                        f"autopilot {self.ap.instance}: no world on tcp {host}:{port} after "
                        f"{timeout:g} s ({exc.strerror or exc})") from None
                time.sleep(0.05)
        else:
            return
        s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        s.setblocking(True)
        self._sock = s
        log.info("autopilot %d: connected to the world on tcp %s:%d", self.ap.instance, host, port)

    def run(self) -> None:
        self.connect()
        if self._sock is None:
            return
        sel = selectors.DefaultSelector()
        sel.register(self._sock, selectors.EVENT_READ, "hil")
        for name, link in self.links.links.items():
            sel.register(link.sock, selectors.EVENT_READ, name)
        # What the companion asked before the world's first step (its stream rate, its
        # heartbeat) is in force from step 0, whatever the scheduling: determinism.
        # Frames queued before step 0 are answered but not routed on to the GCS: how many
        # heartbeats a companion sent while waiting for the world is wall-clock chance, and the
        # recording of a run must not depend on it.
        for name in self.links.links:
            for data in self.links.links[name].recv():
                self.links.send([(ln, b) for ln, b in self.ap.handle(name, data, 0)
                                 if ln == name])
        try:
            while not self._stop:
                for key, _ in sel.select(0.5):
                    if key.data == "hil":
                        if not self._on_hil():
                            return
                    else:
                        self._on_udp(str(key.data))
        finally:
            sel.close()

    def _on_udp(self, name: str) -> None:
        for data in self.links.links[name].recv():
            self.links.send(self._routed(name, self.ap.handle(name, data, self.now_us)))

    def _routed(self, src: str, frames: list[tuple[str, bytes]]) -> list[tuple[str, bytes]]:
        """Forward the companion's heartbeats to the GCS at most once per simulated second.

        A companion heartbeats in wall time until the first step and in simulated time after;
        forwarding on the simulated clock keeps a run's recording independent of the wall clock.
        """
        if src != "companion":
            return frames
        out = []
        for ln, b in frames:
            if ln == "gcs" and frame_msgid(b) == HEARTBEAT_ID:
                second = self.now_us // 1_000_000  # one per whole simulated second
                if second <= self._hb_fwd_s:
                    continue
                if self.ap.server.setpoint_boot_ms.get("companion", -1) < 0:
                    # Until the companion's first answer it heartbeats on the wall clock, and
                    # whether one lands before the first outer step is scheduling chance.
                    continue
                self._hb_fwd_s = second
            out.append((ln, b))
        return out

    def _on_hil(self) -> bool:
        assert self._sock is not None
        try:
            data = self._sock.recv(65536)
        except OSError as exc:
            log.error("autopilot %d: HIL link lost: %s", self.ap.instance, exc)
            return False
        if not data:
            log.info("autopilot %d: the world closed the HIL link", self.ap.instance)
            return False
        for msg in self.hil.decode(data):
            if isinstance(msg, GpsFix):
                self.ap.on_gps(msg)
            elif isinstance(msg, TruthState):
                self.ap.on_truth(msg)
            elif isinstance(msg, ImuSample):
                self.now_us = msg.time_us
                controls, frames = self.ap.on_sensor(msg)
                if self._companion_due(frames):
                    self.links.send(frames)  # the state must reach the companion first
                    self._await_companion(msg.time_us)
                    frames = []
                # Otherwise the answer first: the world (and the whole swarm's lockstep) waits
                # for it, the telemetry's receivers do not.
                self._sock.sendall(self.hil.encode(controls))
                self.links.send(frames)
        self.ap.stats.hil_bad_frames = self.hil.stats.bad_frames
        return True

    def _companion_due(self, frames: list[tuple[str, bytes]]) -> bool:
        if not int(self.ap.params["AP_CMP_LOCKSTEP"]):
            return False
        if (self.ap.instance + 1, COMPANION_COMPID) not in self.ap.server.seen:
            return False  # no companion has spoken yet: nothing to wait for
        return any(ln == "companion" and frame_msgid(b) == LOCAL_POSITION_NED_ID
                   for ln, b in frames)

    def _await_companion(self, now_us: int) -> None:
        """Block (processing UDP only) until the companion answers the state sent at now_us."""
        want_ms = now_us // 1000
        srv = self.ap.server
        if not self._cmp_in_lockstep and srv.setpoint_boot_ms.get("companion", -1) < want_ms - 5000:
            return  # left behind earlier and still silent: don't stall the swarm every step
        self.ap.stats.companion_waits += 1
        deadline = self._wall() + float(self.ap.params["AP_CMP_WAIT_S"])
        link = self.links.links["companion"]
        while srv.setpoint_boot_ms.get("companion", -1) < want_ms:
            remaining = deadline - self._wall()
            if remaining <= 0 or self._stop:
                self.ap.stats.companion_timeouts += 1
                if self._cmp_in_lockstep:
                    log.warning("autopilot %d: companion did not answer t = %.2f s within %g s; "
                                "going on without it", self.ap.instance, now_us / 1e6,
                                self.ap.params["AP_CMP_WAIT_S"])
                self._cmp_in_lockstep = False
                return
            for name, data in self.links.wait(min(remaining, 0.5)):
                self.links.send(self._routed(name, self.ap.handle(name, data, now_us)))
            del link
            link = self.links.links["companion"]
        self._cmp_in_lockstep = True

    def close(self) -> None:
        if self._sock is not None:
            try:
                self._sock.close()
            except OSError:
                pass
        self.links.close()

    def report(self) -> dict[str, object]:
        st = self.ap.stats
        pos_rms, att_rms = st.est.rms()
        srv = self.ap.server.stats
        return {
            "instance": self.ap.instance,
            "sensor_steps": st.sensor_steps,
            "inner_ticks": st.inner_ticks,
            "companion_waits": st.companion_waits,
            "companion_timeouts": st.companion_timeouts,
            "hil_bad_frames": self.hil.stats.bad_frames,
            "mavlink_frames_in": srv.frames_in,
            "mavlink_bad_frames": sum(c.stats.bad_frames for c in self.ap.server.codecs.values()),
            "setpoints_rejected": self.ap.commander.counters.setpoints_rejected,
            "est_pos_rms_m": pos_rms,
            "est_att_rms_deg": att_rms,
            "est_pos_max_m": st.est.max_pos_m,
            "est_att_max_deg": st.est.max_att_deg,
            "est_samples": st.est.samples,
            "mode": self.ap.commander.mode.name,
            # Per UDP link: datagrams and frames sent (per destination), received, refused.
            "udp_links": {n: asdict(lk.stats) for n, lk in self.links.links.items()},
            **_signing_report(self.ap.server.signing),
        }

    def write_report(self, path: str) -> None:
        with open(path, "w") as f:
            json.dump(self.report(), f, indent=1)


def _signing_report(sg: Signing | None) -> dict[str, object]:
    """The signing counters for the process report (empty without signing)."""
    if sg is None:
        return {}
    st = sg.stats
    return {"signing_on": sg.enabled, "signing_ok": st.signed_ok,
            "signing_unsigned_allowed": st.unsigned_allowed,
            "signing_rejected": dict(st.rejected),
            "signing_rejected_by_type": dict(st.rejected_by_type)}
