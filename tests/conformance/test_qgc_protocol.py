"""QGroundControl by protocol: a raw pymavlink peer on the swarm's GCS port plays QGC's connect
sequence [QGC InitialConnectStateMachine.cc, MultiVehicleManager.cc; /work/shared/mavlink/NOTES.md]
against each aircraft, and checks every reply field by field. (QGC itself is a GUI with no
headless test mode, so its protocol is what we test.)"""

from __future__ import annotations

import os
import socket
import struct
import time
from collections.abc import Callable, Iterator
from typing import Any

import pytest

os.environ["MAVLINK20"] = "1"

from pymavlink.dialects.v20 import development as mav  # noqa: E402

from autopilot.process import PARAMS as AP_PARAMS  # noqa: E402
from tests.conformance.conftest import Swarm  # noqa: E402

GCS_SYSID, GCS_COMPID = 255, 190  # QGC's own ids


class Peer:
    """A UDP socket on the GCS port that answers each aircraft at the address it sends from."""

    def __init__(self, port: int) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", port))
        self.sock.settimeout(0.1)
        self.mav = mav.MAVLink(None, srcSystem=GCS_SYSID, srcComponent=GCS_COMPID)
        self.rx = mav.MAVLink(None)
        self.addr: dict[int, tuple[str, int]] = {}
        self.inbox: list[Any] = []

    def pump(self) -> None:
        try:
            while True:
                data, addr = self.sock.recvfrom(4096)
                for m in self.rx.parse_buffer(data) or []:
                    self.addr[m.get_srcSystem()] = addr
                    self.inbox.append(m)
                self.sock.settimeout(0.0)
        except (BlockingIOError, TimeoutError):
            pass
        finally:
            self.sock.settimeout(0.1)

    def send(self, sysid: int, msg: Any) -> None:
        self.sock.sendto(bytes(msg.pack(self.mav)), self.addr[sysid])

    def wait(self, sysid: int, kind: str, pred: Callable[[Any], bool] | None = None,
             timeout_s: float = 5.0) -> Any:
        deadline = time.monotonic() + timeout_s
        while True:
            for i, m in enumerate(self.inbox):
                if (m.get_type() == kind and m.get_srcSystem() == sysid
                        and (pred is None or pred(m))):
                    return self.inbox.pop(i)
            if time.monotonic() > deadline:
                pytest.fail(f"no {kind} from sysid {sysid} within {timeout_s} s")
            self.pump()

    def collect(self, sysid: int, kind: str, n: int, timeout_s: float = 5.0) -> list[Any]:
        return [self.wait(sysid, kind, timeout_s=timeout_s) for _ in range(n)]

    def command(self, sysid: int, command: int, *p: float) -> Any:
        args = list(p) + [0.0] * (7 - len(p))
        self.send(sysid, self.mav.command_long_encode(sysid, 1, command, 0, *args))
        return self.wait(sysid, "COMMAND_ACK", lambda m: m.command == command)

    def close(self) -> None:
        self.sock.close()


@pytest.fixture(scope="module")
def peer(swarm: Swarm) -> Iterator[Peer]:
    p = Peer(swarm.peer_port)
    yield p
    p.close()


SYSIDS = (1, 2)


@pytest.mark.parametrize("sysid", SYSIDS)
def test_heartbeat_makes_a_qgc_vehicle(peer: Peer, sysid: int) -> None:
    hb = peer.wait(sysid, "HEARTBEAT", timeout_s=20.0)
    # QGC: a vehicle for compid 1, sysid != 0, and a type that is not GCS/ONBOARD/GIMBAL/ADSB.
    assert hb.get_srcComponent() == 1 and hb.get_srcSystem() == sysid
    assert hb.type == mav.MAV_TYPE_FIXED_WING and hb.autopilot == mav.MAV_AUTOPILOT_GENERIC
    assert hb.base_mode & mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    assert hb.mavlink_version == 3
    armed = bool(hb.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED)
    # Aircraft 1 flies armed in GUIDED; aircraft 2 stands disarmed in MANUAL (or what another
    # client left it in, if it changed the mode: it is never armed for long).
    if sysid == 1:
        # CRITICAL once no GCS heartbeat came for FS_GCS_T (FS_GCS_ACT 0: it flies on).
        assert armed and hb.custom_mode == 15
        assert hb.system_status in (mav.MAV_STATE_ACTIVE, mav.MAV_STATE_CRITICAL)
    else:
        assert hb.system_status in (mav.MAV_STATE_STANDBY, mav.MAV_STATE_ACTIVE)


@pytest.mark.parametrize("sysid", SYSIDS)
def test_qgc_connect_sequence(peer: Peer, sysid: int) -> None:
    peer.wait(sysid, "HEARTBEAT", timeout_s=20.0)
    peer.send(sysid, peer.mav.heartbeat_encode(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID,
                                               0, 0, mav.MAV_STATE_ACTIVE))
    # 1. AUTOPILOT_VERSION by REQUEST_MESSAGE: the ACK to us, then the message.
    ack = peer.command(sysid, mav.MAV_CMD_REQUEST_MESSAGE, mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
    assert (ack.result, ack.target_system, ack.target_component) == (
        mav.MAV_RESULT_ACCEPTED, GCS_SYSID, GCS_COMPID)
    av = peer.wait(sysid, "AUTOPILOT_VERSION")
    assert av.uid == sysid
    assert av.capabilities & mav.MAV_PROTOCOL_CAPABILITY_MISSION_INT
    assert av.capabilities & mav.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    assert not av.capabilities & mav.MAV_PROTOCOL_CAPABILITY_FTP
    # 2. Component information: not supported, so QGC uses its defaults at once.
    ack = peer.command(sysid, mav.MAV_CMD_REQUEST_MESSAGE, 395)  # COMPONENT_INFORMATION
    assert ack.result == mav.MAV_RESULT_UNSUPPORTED
    # 3. Standard modes.
    ack = peer.command(sysid, mav.MAV_CMD_REQUEST_MESSAGE, mav.MAVLINK_MSG_ID_AVAILABLE_MODES, 0)
    assert ack.result == mav.MAV_RESULT_ACCEPTED
    modes = peer.collect(sysid, "AVAILABLE_MODES", 7)
    assert sorted(m.mode_index for m in modes) == list(range(1, 8))
    assert {m.mode_name: m.custom_mode for m in modes} == {
        "MANUAL": 0, "STABILIZE": 2, "AUTO": 10, "RTL": 11, "LOITER": 12, "TAKEOFF": 13,
        "GUIDED": 15}
    assert all(m.number_modes == 7 for m in modes)
    cur = peer.wait(sysid, "CURRENT_MODE")
    assert cur.custom_mode in {m.custom_mode for m in modes}
    # 4. The full parameter list.
    peer.inbox = [m for m in peer.inbox if m.get_type() != "PARAM_VALUE"]
    peer.send(sysid, peer.mav.param_request_list_encode(sysid, 1))
    got = peer.collect(sysid, "PARAM_VALUE", len(AP_PARAMS))
    assert sorted(m.param_index for m in got) == list(range(len(AP_PARAMS)))
    assert all(m.param_count == len(AP_PARAMS) for m in got)
    by_id = {m.param_id: m for m in got}
    assert set(by_id) == set(AP_PARAMS.names())
    for p in AP_PARAMS:
        want = mav.MAV_PARAM_TYPE_INT32 if p.type is int else mav.MAV_PARAM_TYPE_REAL32
        assert by_id[p.name].param_type == want, p.name
        assert by_id[p.name].param_index == AP_PARAMS.index(p.name)
    # 5. Mission, fence and rally lists: each answered with its own type, to us.
    for mtype in (mav.MAV_MISSION_TYPE_MISSION, mav.MAV_MISSION_TYPE_FENCE,
                  mav.MAV_MISSION_TYPE_RALLY):
        peer.send(sysid, peer.mav.mission_request_list_encode(sysid, 1, mtype))
        c = peer.wait(sysid, "MISSION_COUNT", lambda m, t=mtype: m.mission_type == t)
        assert (c.target_system, c.target_component) == (GCS_SYSID, GCS_COMPID)
        assert c.count >= 0
        if c.count == 0:
            continue
        peer.send(sysid, peer.mav.mission_request_int_encode(sysid, 1, 0, mtype))
        it = peer.wait(sysid, "MISSION_ITEM_INT", lambda m, t=mtype: m.mission_type == t)
        assert it.seq == 0
        peer.send(sysid, peer.mav.mission_ack_encode(sysid, 1, 0, mtype))


@pytest.mark.parametrize("sysid", SYSIDS)
def test_telemetry_streams_and_ftp_refusal(peer: Peer, sysid: int) -> None:
    peer.wait(sysid, "HEARTBEAT", timeout_s=20.0)
    st = peer.wait(sysid, "SYS_STATUS")
    fence = mav.MAV_SYS_STATUS_GEOFENCE
    assert st.onboard_control_sensors_present & fence
    assert st.onboard_control_sensors_health & fence  # no breach
    assert st.onboard_control_sensors_health & mav.MAV_SYS_STATUS_SENSOR_GPS
    ext = peer.wait(sysid, "EXTENDED_SYS_STATE")
    want = mav.MAV_LANDED_STATE_IN_AIR if sysid == 1 else mav.MAV_LANDED_STATE_ON_GROUND
    assert ext.landed_state == want
    g = peer.wait(sysid, "GLOBAL_POSITION_INT")
    assert abs(g.lat - 41.10e7) < 0.02e7 and abs(g.lon - 14.20e7) < 0.03e7
    # MAVLink FTP: a NAK at once, addressed to us.
    head = struct.pack("<HBBBBBBI", 7, 0, 4, 5, 0, 0, 0, 0) + b"@PARA"
    peer.send(sysid, peer.mav.file_transfer_protocol_encode(0, sysid, 1,
                                                            list(head.ljust(251, b"\0"))))
    r = peer.wait(sysid, "FILE_TRANSFER_PROTOCOL")
    p = bytes(r.payload)
    assert (r.target_system, r.target_component) == (GCS_SYSID, GCS_COMPID)
    assert (p[0] | p[1] << 8, p[3], p[5], p[12]) == (8, 129, 4, 10)  # NAK FileNotFound
    # TIMESYNC v2: a request (tc1 = 0) is answered with ts1 echoed.
    peer.send(sysid, peer.mav.timesync_encode(0, 987654321))
    ts = peer.wait(sysid, "TIMESYNC", lambda m: m.ts1 == 987654321)
    assert ts.tc1 > 0
