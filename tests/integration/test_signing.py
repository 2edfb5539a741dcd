"""MAVLink 2 signing of the autopilot's MAVLink server, over real UDP on loopback.

The peers are raw UDP sockets with pymavlink encoders (signed with pymavlink's own signing, or
not), so a test can send exactly the bytes it wants (a captured frame again, a frame from an
old clock). What a signed peer receives is parsed by a pymavlink decoder holding the key and no
allow-unsigned callback: it only yields frames whose signature pymavlink itself verified, an
implementation independent of ours. Time is simulated (a tick loop, no JSBSim).
"""

from __future__ import annotations

import os
import socket
import stat
import threading
import time
from pathlib import Path
from typing import Any

import pytest
from pymavlink.dialects.v20 import development as mav

from autopilot import commander as cm
from autopilot.cli import main
from autopilot.commander import Commander
from autopilot.errors import SigningError
from autopilot.geo import GeoOrigin
from autopilot.mavlink import server as srv
from autopilot.mavlink import signing as sgn
from autopilot.mavlink.companion_link import CompanionLink
from autopilot.mavlink.gcs_link import GcsLink
from autopilot.mavlink.server import MavlinkServer
from autopilot.mavlink.signing import Signing, load_key_file, timestamp_from_unix, write_key_file
from autopilot.mavlink.udp import LinkConfig, UdpLinks
from autopilot.msg.estimate import VehicleEstimate
from autopilot.params import ParamStore, ParamTable

ORIGIN = GeoOrigin(47.397742, 8.545594, 488.0)
TICK_US = 10_000
KEY_A = bytes(range(32))
KEY_B = bytes(range(100, 132))
LOCAL_POSITION_NED = mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED


def est() -> VehicleEstimate:
    return VehicleEstimate(
        time_us=0, position_ned_m=(0.0, 0.0, -100.0), velocity_ned_m_s=(20.0, 0.0, 0.0),
        attitude_q=(1.0, 0.0, 0.0, 0.0), euler_rad=(0.0, 0.0, 0.0),
        rates_body_rad_s=(0.0, 0.0, 0.0), airspeed_m_s=20.0, wind_ne_m_s=(0.0, 0.0),
        heading_rad=0.0, course_rad=0.0, ground_speed_m_s=20.0, gps_ok=True,
        attitude_valid=True, position_valid=True, airspeed_valid=True)


class Peer:
    """A UDP socket with a pymavlink encoder (signing with ``key`` when given)."""

    def __init__(self, dest: tuple[str, int], key: bytes | None = None, sysid: int = 255,
                 compid: int = 190, link_id: int = 0, timestamp: int | None = None) -> None:
        self.dest = dest
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.setblocking(False)
        self.mav = mav.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        self.rx = mav.MAVLink(None)
        if key is not None:
            s = self.mav.signing
            s.secret_key, s.sign_outgoing, s.link_id = key, True, link_id
            s.timestamp = timestamp_from_unix(time.time()) if timestamp is None else timestamp
            self.rx.signing.secret_key = key  # only frames pymavlink verifies come through
        self.inbox: list[Any] = []
        self.refused = 0

    def frame(self, msg: Any) -> bytes:
        data = bytes(msg.pack(self.mav))
        self.mav.seq = (self.mav.seq + 1) % 256
        return data

    def send(self, *msgs: Any) -> list[bytes]:
        frames = [self.frame(m) for m in msgs]
        for f in frames:
            self.sock.sendto(f, self.dest)
        return frames

    def send_raw(self, data: bytes) -> None:
        self.sock.sendto(data, self.dest)

    def drain(self) -> None:
        while True:
            try:
                data = self.sock.recv(65536)
            except BlockingIOError:
                break
            for frame in _frames(data):  # the links pack several frames into a datagram
                try:
                    self.inbox.append(self.rx.decode(bytearray(frame)))
                except mav.MAVError:
                    self.refused += 1  # pymavlink refused its signature

    def take(self, kind: str, pred: Any = None) -> Any:
        for i, m in enumerate(self.inbox):
            if m.get_type() == kind and (pred is None or pred(m)):
                return self.inbox.pop(i)
        return None

    def texts(self) -> list[str]:
        return [str(m.text) for m in self.inbox if m.get_type() == "STATUSTEXT"]

    def close(self) -> None:
        self.sock.close()


def _frames(data: bytes) -> list[bytes]:
    """Split a datagram into its MAVLink 2 frames by their lengths (no verification: that is
    pymavlink's decode); bytes that do not start a v2 frame are left as one piece."""
    out = []
    while data:
        n = 12 + data[1] + (13 if data[2] & 0x01 else 0) if data[0] == 0xFD and len(data) > 2 \
            else len(data)
        out.append(data[:n])
        data = data[n:]
    return out


class Rig:
    """One autopilot MAVLink server (sysid 1) with signing, its two UDP links, and peers."""

    def __init__(self, tmp_path: Path, base_port: int, key: bytes | None = KEY_A,
                 gcs_peers: tuple[tuple[str, int], ...] = ()) -> None:
        self.key_path = tmp_path / "ap0.key"
        self.params = ParamStore(ParamTable("autopilot", cm.PARAMS + srv.PARAMS + sgn.PARAMS))
        if key is not None:
            write_key_file(self.key_path, key)
            self.signing = Signing.from_file(self.key_path, sgn.allow_read_only(self.params))
        else:
            self.signing = Signing(None, sgn.allow_read_only(self.params), self.key_path)
        self.links = UdpLinks([LinkConfig("gcs", ("127.0.0.1", base_port), gcs_peers),
                               LinkConfig("companion", ("127.0.0.1", base_port + 1))])
        self.cmd = Commander(self.params, ORIGIN)
        self.server = MavlinkServer(0, self.params, self.cmd, ORIGIN, signing=self.signing)
        self.gcs_addr = ("127.0.0.1", base_port)
        self.companion_addr = ("127.0.0.1", base_port + 1)
        self.peers: list[Peer] = []
        self.companions: list[CompanionLink] = []
        self.now = 0

    def peer(self, key: bytes | None, **kw: Any) -> Peer:
        p = Peer(self.gcs_addr, key, **kw)
        self.peers.append(p)
        return p

    def tick(self, n: int = 1) -> None:
        for _ in range(n):
            self.now += TICK_US
            out = self.cmd.step(self.now, est())
            self.links.send(self.server.poll(self.now, est(), out))
            for _ in range(3):
                got = self.links.wait(0.0005)
                for name, data in got:
                    self.links.send(self.server.handle(name, data, self.now))
                if not got:
                    break
            for p in self.peers:
                p.drain()

    def until(self, peer: Peer, kind: str, pred: Any = None, seconds: float = 1.0) -> Any:
        for _ in range(round(seconds * 1e6 / TICK_US)):
            m = peer.take(kind, pred)
            if m is not None:
                return m
            self.tick()
        return peer.take(kind, pred)

    def close(self) -> None:
        for p in self.peers:
            p.close()
        for c in self.companions:
            c.close()
        self.links.close()


@pytest.fixture
def rig(tmp_path: Path, port_block: Any) -> Any:
    r = Rig(tmp_path, port_block(2, socket.SOCK_DGRAM))
    yield r
    r.close()


def interval_cmd(p: Peer, us: int) -> Any:
    return p.mav.command_long_encode(1, 1, mav.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                     mav.MAVLINK_MSG_ID_ATTITUDE, us, 0, 0, 0, 0, 0)


def is_interval_ack(m: Any) -> bool:
    return bool(m.command == mav.MAV_CMD_SET_MESSAGE_INTERVAL)


def state_changing(p: Peer) -> list[Any]:
    """One of each kind that must be signed: commands, mode, parameters, missions, setpoints."""
    e = p.mav
    return [
        interval_cmd(p, 200_000),
        e.command_int_encode(1, 1, 0, mav.MAV_CMD_SET_MESSAGE_INTERVAL, 0, 0,
                             mav.MAVLINK_MSG_ID_ATTITUDE, 300_000, 0, 0, 0, 0, 0),
        e.set_mode_encode(1, mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 12),
        e.param_set_encode(1, 1, b"BATT_CELLS", 6.0, mav.MAV_PARAM_TYPE_INT32),
        e.mission_count_encode(1, 1, 2, mav.MAV_MISSION_TYPE_MISSION),
        e.mission_clear_all_encode(1, 1, mav.MAV_MISSION_TYPE_ALL),
        e.set_position_target_local_ned_encode(4242, 1, 1, mav.MAV_FRAME_LOCAL_NED, 3387,
                                               0, 0, -100, 0, 0, 0, 1.0, 0.0, 0, 0, 0),
    ]


def test_unsigned_commands_params_missions_setpoints_rejected_and_counted(rig: Rig) -> None:
    gcs = rig.peer(None)
    gcs.send(gcs.mav.heartbeat_encode(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0))
    gcs.send(*state_changing(gcs))
    rig.tick(30)
    assert gcs.take("COMMAND_ACK") is None
    assert gcs.take("MISSION_REQUEST_INT") is None and gcs.take("MISSION_ACK") is None
    assert gcs.take("PARAM_VALUE") is None
    assert rig.params.get("BATT_CELLS") == 4
    assert rig.server.intervals_us["gcs"][mav.MAVLINK_MSG_ID_ATTITUDE] == 100_000
    assert rig.cmd.mode != cm.Mode.LOITER
    assert "gcs" not in rig.server.setpoint_boot_ms
    st = rig.signing.stats
    assert st.rejected["unsigned"] == 7
    for kind in ("COMMAND_LONG", "COMMAND_INT", "SET_MODE", "PARAM_SET", "MISSION_COUNT",
                 "MISSION_CLEAR_ALL", "SET_POSITION_TARGET_LOCAL_NED"):
        assert st.rejected_by_type[kind] == 1, kind
    # The heartbeat is read-only: accepted, but not trusted for the GCS-loss failsafe.
    assert st.unsigned_allowed == 1
    assert rig.cmd._gcs_seen_us is None or rig.cmd._gcs_seen_us < 0
    # Reported to the link, and the aircraft's own frames are signed.
    assert any(t.startswith("signing: rejected unsigned") for t in gcs.texts())
    att = gcs.take("ATTITUDE")
    assert att is not None and sgn.frame_signed(att.get_msgbuf())


def test_signed_frames_accepted_and_replies_verified_by_pymavlink(rig: Rig) -> None:
    gcs = rig.peer(KEY_A)
    gcs.send(gcs.mav.heartbeat_encode(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0))
    gcs.send(*state_changing(gcs))
    rig.tick(30)
    # gcs.rx holds the key and no unsigned callback: pymavlink verified every reply.
    acks = [m for m in gcs.inbox if m.get_type() == "COMMAND_ACK"]
    assert [a.result for a in acks] == [mav.MAV_RESULT_ACCEPTED] * 2
    assert all(m.get_signed() for m in gcs.inbox)
    assert gcs.refused == 0  # none dropped by pymavlink (an ACK's follow-up framed before it was)
    assert gcs.rx.signing.goodsig_count == len(gcs.inbox) > 0
    assert gcs.take("MESSAGE_INTERVAL") is not None
    assert rig.params.get("BATT_CELLS") == 6
    assert rig.cmd._gcs_seen_us is not None and rig.cmd._gcs_seen_us > 0
    assert rig.server.setpoint_boot_ms["gcs"] == 4242
    assert rig.server.intervals_us["gcs"][mav.MAVLINK_MSG_ID_ATTITUDE] == 300_000
    st = rig.signing.stats
    assert st.rejected_total == 0 and st.signed_ok == 8


def test_wrong_key_rejected(rig: Rig) -> None:
    bad = rig.peer(KEY_B)
    bad.send(interval_cmd(bad, 200_000),
             bad.mav.param_set_encode(1, 1, b"BATT_CELLS", 6.0, mav.MAV_PARAM_TYPE_INT32))
    rig.tick(30)
    assert rig.signing.stats.rejected["bad_signature"] == 2
    assert rig.params.get("BATT_CELLS") == 4
    assert rig.server.intervals_us["gcs"][mav.MAVLINK_MSG_ID_ATTITUDE] == 100_000
    # Its decoder (key B) refuses the aircraft's frames (key A): nothing comes through.
    assert bad.take("COMMAND_ACK") is None and bad.rx.signing.badsig_count > 0


def test_replayed_and_stale_frames_rejected(rig: Rig) -> None:
    gcs = rig.peer(KEY_A)
    (captured,) = gcs.send(interval_cmd(gcs, 200_000))
    assert rig.until(gcs, "COMMAND_ACK", is_interval_ack) is not None
    rig.server.set_interval("gcs", mav.MAVLINK_MSG_ID_ATTITUDE, 0)
    gcs.send_raw(captured)  # the same bytes again: a replay
    rig.tick(30)
    assert gcs.take("COMMAND_ACK") is None
    assert rig.signing.stats.rejected["replay"] == 1
    assert rig.server.intervals_us["gcs"][mav.MAVLINK_MSG_ID_ATTITUDE] == 100_000
    # An older timestamp on the same stream is a replay too, even freshly signed.
    gcs.mav.signing.timestamp -= 1000
    gcs.send(interval_cmd(gcs, 200_000))
    rig.tick(5)
    assert rig.signing.stats.rejected["replay"] == 2
    # A new stream two minutes behind our clock: an old recording, rejected as stale.
    old = rig.peer(KEY_A, sysid=250, timestamp=timestamp_from_unix(time.time() - 120))
    old.send(interval_cmd(old, 200_000))
    rig.tick(5)
    assert rig.signing.stats.rejected["stale"] == 1
    assert old.take("COMMAND_ACK") is None
    # The genuine stream goes on.
    gcs.mav.signing.timestamp += 10_000
    gcs.send(interval_cmd(gcs, 200_000))
    assert rig.until(gcs, "COMMAND_ACK", is_interval_ack) is not None


def test_unsigned_read_only_parameter(rig: Rig) -> None:
    watcher = rig.peer(None, sysid=200)
    watcher.send(watcher.mav.param_request_list_encode(1, 1),
                 watcher.mav.mission_request_list_encode(1, 1, 0),
                 watcher.mav.command_long_encode(1, 1, mav.MAV_CMD_REQUEST_MESSAGE, 0,
                                                 mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION,
                                                 0, 0, 0, 0, 0, 0))
    rig.tick(20)
    assert watcher.take("AUTOPILOT_VERSION") is not None
    assert len([m for m in watcher.inbox if m.get_type() == "PARAM_VALUE"]) == len(
        rig.params.table)
    assert watcher.take("MISSION_COUNT") is not None
    assert watcher.take("ATTITUDE") is not None  # telemetry flows to the unsigned GCS
    # The owner turns it off, with a signed PARAM_SET.
    owner = rig.peer(KEY_A)
    owner.send(owner.mav.param_set_encode(1, 1, b"SIGN_ALLOW_RO", 0.0, mav.MAV_PARAM_TYPE_INT32))
    assert rig.until(owner, "PARAM_VALUE", lambda m: m.param_id == "SIGN_ALLOW_RO") is not None
    watcher.inbox.clear()
    watcher.send(watcher.mav.param_request_list_encode(1, 1))
    rig.tick(20)
    assert watcher.take("PARAM_VALUE") is None
    assert rig.signing.stats.rejected_by_type["PARAM_REQUEST_LIST"] == 1


def test_setup_signing_over_signed_link_installs_and_saves_key(rig: Rig) -> None:
    gcs = rig.peer(KEY_A)
    intruder = rig.peer(None, sysid=66)
    intruder.send(intruder.mav.setup_signing_encode(1, 1, list(KEY_B), 0))
    rig.tick(5)
    assert rig.signing.key == KEY_A and rig.signing.stats.rejected_by_type["SETUP_SIGNING"] == 1
    gcs.send(gcs.mav.setup_signing_encode(1, 1, list(KEY_B), timestamp_from_unix(time.time())))
    rig.tick(5)
    assert rig.signing.key == KEY_B
    assert load_key_file(rig.key_path) == KEY_B
    assert stat.S_IMODE(os.stat(rig.key_path).st_mode) == 0o600
    # The old key no longer commands; the new one does (and verifies the replies).
    gcs.send(interval_cmd(gcs, 200_000))
    rig.tick(10)
    assert rig.signing.stats.rejected["bad_signature"] == 1
    new = rig.peer(KEY_B, sysid=254)
    new.send(interval_cmd(new, 200_000))
    assert rig.until(new, "COMMAND_ACK", is_interval_ack) is not None
    # All-zero key and timestamp: signing off, key file removed, unsigned commands accepted.
    new.send(new.mav.setup_signing_encode(1, 1, [0] * 32, 0))
    rig.tick(5)
    assert not rig.signing.enabled and not rig.key_path.exists()
    plain = rig.peer(None, sysid=253)
    plain.send(interval_cmd(plain, 250_000))
    assert rig.until(plain, "COMMAND_ACK", is_interval_ack) is not None


def test_setup_signing_refused_while_signing_is_off(tmp_path: Path, port_block: Any) -> None:
    r = Rig(tmp_path, port_block(2, socket.SOCK_DGRAM), key=None)
    try:
        p = r.peer(None)
        p.send(p.mav.setup_signing_encode(1, 1, list(KEY_B), 0))
        r.tick(5)
        assert not r.signing.enabled and not r.key_path.exists()
        assert any("SETUP_SIGNING refused" in t for t in p.texts())
    finally:
        r.close()


def test_companion_link_signed_with_the_same_key_file(rig: Rig) -> None:
    good = CompanionLink(0, rig.companion_addr)
    good.codec.attach_signing(Signing.from_file(rig.key_path))
    rig.companions.append(good)
    good.heartbeat()
    good.request_state_interval(100_000)
    states: list[Any] = []
    for _ in range(50):
        rig.tick()
        states += good.poll()
        if states:
            break
    assert good.interval_acked and states  # it verified the autopilot's signed replies
    assert good.codec.signing is not None and good.codec.signing.stats.rejected_total == 0
    good.send_accel(states[-1].time_us, (0.5, 0.0), 100.0)
    rig.tick(3)
    assert rig.server.setpoint_boot_ms["companion"] == states[-1].time_us // 1000
    # A companion without the key is not obeyed.
    bare = CompanionLink(0, rig.companion_addr)
    rig.companions.append(bare)
    bare.send_accel(99_000_000, (0.5, 0.0), 100.0)
    rig.tick(3)
    assert rig.server.setpoint_boot_ms["companion"] != 99_000
    assert rig.signing.stats.rejected_by_type["SET_POSITION_TARGET_LOCAL_NED"] == 1


def test_our_gcs_link_commands_with_the_key_and_only_watches_without(
        tmp_path: Path, port_block: Any) -> None:
    base = port_block(4, socket.SOCK_DGRAM)
    r = Rig(tmp_path, base, gcs_peers=(("127.0.0.1", base + 2), ("127.0.0.1", base + 3)))
    signed = GcsLink(("127.0.0.1", base + 2), timeout_s=0.3, retries=2,
                     signing=Signing.from_file(r.key_path)).start()
    plain = GcsLink(("127.0.0.1", base + 3), timeout_s=0.3, retries=1).start()
    stop = threading.Event()

    def fly() -> None:  # the aircraft in simulated time, while the GCS threads wait on it
        while not stop.is_set():
            r.tick()
            time.sleep(0.001)

    th = threading.Thread(target=fly)
    th.start()
    try:
        assert signed.wait_for([1], timeout_s=5.0) and plain.wait_for([1], timeout_s=5.0)
        assert signed.param_set(1, "BATT_CELLS", 5).result == "OK"
        time.sleep(0.3)  # let the echo of that set reach the other GCS before it asks
        # Not obeyed, and no PARAM_VALUE for it (a rejected frame gets no answer).
        assert plain.param_set(1, "BATT_CELLS", 6).result == "TIMEOUT"
        got = plain.param_get(1, "BATT_CELLS")  # a read-only request: answered unsigned
        assert got.result == "OK" and got.value == 5
        assert r.params.get("BATT_CELLS") == 5
        assert r.signing.stats.rejected_by_type["PARAM_SET"] >= 1
    finally:
        stop.set()
        th.join()
        signed.close()
        plain.close()
        r.close()


def test_key_file_created_0600_and_loose_modes_refused(tmp_path: Path) -> None:
    key_file = tmp_path / "k"
    old = os.umask(0o000)  # even with a permissive umask the file is 0600
    try:
        assert main(["keygen", "--out", str(key_file)]) == 0
    finally:
        os.umask(old)
    assert stat.S_IMODE(os.stat(key_file).st_mode) == 0o600
    key = load_key_file(key_file)
    assert len(key) == 32
    assert main(["keygen", "--out", str(key_file)]) == 2  # never overwritten silently
    assert load_key_file(key_file) == key
    assert main(["keygen", "--out", str(key_file), "--force", "--passphrase", "pw"]) == 0
    assert load_key_file(key_file) == sgn.key_from_passphrase("pw")
    os.chmod(key_file, 0o644)
    with pytest.raises(SigningError, match="mode 0644"):
        load_key_file(key_file)
    # The autopilot refuses to start on it (exit 2, before binding anything).
    assert main(["autopilot", "--signing-key", str(key_file), "--gcs-bind", "127.0.0.1:0",
                 "--companion-bind", "127.0.0.1:0"]) == 2
    (tmp_path / "short").write_text("abcd\n")
    os.chmod(tmp_path / "short", 0o600)
    with pytest.raises(SigningError, match="want 32 bytes"):
        load_key_file(tmp_path / "short")


def test_timestamp_epoch() -> None:
    # 2015-01-01T00:00:01Z is 100000 units of 10 us; before the epoch clamps to 0.
    assert timestamp_from_unix(1420070401.0) == 100_000
    assert timestamp_from_unix(0.0) == 0
