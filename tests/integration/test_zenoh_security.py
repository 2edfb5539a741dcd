"""Two swarms on one secured Zenoh router: neither can publish into, or read, the other's keys.

Everything is real: an ``aeroswarm router`` process with Zenoh's own access control (and mutual
TLS, or user/password authentication), SwarmBus and raw client sessions, and X.509 certificates
made here with ``cryptography`` for this test only. Zenoh identifies a session by its client
certificate's common name (``cert_common_names``) or by its username (``usernames``); the ACL then
allows each swarm's subject only ``aeroswarm/<swarm>/**`` (docs/zenoh.md, "Security").
"""

from __future__ import annotations

import datetime
import ipaddress
import json
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest
import zenoh
from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import NameOID

from autopilot.errors import ConfigError
from autopilot.msg import wire
from autopilot.msg.dmpc import NeighbourPlan
from autopilot.swarm_bus import (
    KeyPublisher,
    KeySubscriber,
    SwarmBus,
    cmd_key,
    make_config,
    plan_key,
)

ROOT = Path(__file__).resolve().parents[2]
SWARMS = ("A", "B")
# Everything a companion's SwarmBus declares or sends (liveliness with history does a query).
BUS_MESSAGES = ["put", "delete", "declare_subscriber", "query", "reply", "declare_queryable",
                "liveliness_token", "declare_liveliness_subscriber", "liveliness_query"]


# -- a throw-away PKI ----------------------------------------------------------------------------
def _name(cn: str) -> x509.Name:
    return x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, cn)])


def _write_pem(path: Path, key: ec.EllipticCurvePrivateKey, cert: x509.Certificate) -> None:
    path.with_suffix(".key").write_bytes(key.private_bytes(
        serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
        serialization.NoEncryption()))
    path.with_suffix(".key").chmod(0o600)
    path.with_suffix(".pem").write_bytes(cert.public_bytes(serialization.Encoding.PEM))


def make_ca(path: Path, cn: str) -> tuple[ec.EllipticCurvePrivateKey, x509.Certificate]:
    key = ec.generate_private_key(ec.SECP256R1())
    now = datetime.datetime.now(datetime.UTC)
    cert = (x509.CertificateBuilder().subject_name(_name(cn)).issuer_name(_name(cn))
            .public_key(key.public_key()).serial_number(x509.random_serial_number())
            .not_valid_before(now - datetime.timedelta(hours=1))
            .not_valid_after(now + datetime.timedelta(days=1))
            .add_extension(x509.BasicConstraints(ca=True, path_length=None), critical=True)
            .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True,
                                         crl_sign=True, content_commitment=False,
                                         key_encipherment=False, data_encipherment=False,
                                         key_agreement=False, encipher_only=False,
                                         decipher_only=False), critical=True)
            .sign(key, hashes.SHA256()))
    _write_pem(path, key, cert)
    return key, cert


def make_leaf(path: Path, cn: str, ca: tuple[ec.EllipticCurvePrivateKey, x509.Certificate]
              ) -> None:
    """A certificate with common name ``cn``, valid for loopback (the router checks it too)."""
    key = ec.generate_private_key(ec.SECP256R1())
    now = datetime.datetime.now(datetime.UTC)
    san = x509.SubjectAlternativeName([x509.DNSName("localhost"),
                                       x509.IPAddress(ipaddress.ip_address("127.0.0.1"))])
    cert = (x509.CertificateBuilder().subject_name(_name(cn)).issuer_name(ca[1].subject)
            .public_key(key.public_key()).serial_number(x509.random_serial_number())
            .not_valid_before(now - datetime.timedelta(hours=1))
            .not_valid_after(now + datetime.timedelta(days=1))
            .add_extension(san, critical=False)
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .sign(ca[0], hashes.SHA256()))
    _write_pem(path, key, cert)


# -- configs: what docs/zenoh.md shows -------------------------------------------------------
def acl(subjects: list[dict[str, object]], enabled: bool = True) -> dict[str, object]:
    """Deny by default; each swarm's subject may use only its own ``aeroswarm/<swarm>/**``."""
    return {
        "enabled": enabled,
        "default_permission": "deny",
        "rules": [{"id": f"own-{s}", "permission": "allow", "flows": ["ingress", "egress"],
                   "messages": BUS_MESSAGES, "key_exprs": [f"aeroswarm/{s}/**"]}
                  for s in SWARMS],
        "subjects": subjects,
        "policies": [{"rules": [f"own-{s}"], "subjects": [f"swarm-{s}"]} for s in SWARMS],
    }


@dataclass
class SecureSetup:
    endpoint: str
    client_config: Callable[[str], str]
    """Swarm name -> path of that swarm's client config file."""
    tmp: Path


def _write(path: Path, cfg: dict[str, object]) -> str:
    path.write_text(json.dumps(cfg, indent=2))  # JSON is JSON5
    return str(path)


def tls_setup(tmp: Path, port: int, acl_enabled: bool) -> tuple[str, str, Callable[[str], str]]:
    ca = make_ca(tmp / "ca", "aeroswarm test CA")
    make_leaf(tmp / "router", "router", ca)
    for s in SWARMS:
        make_leaf(tmp / f"swarm-{s}", f"swarm-{s}", ca)
    tls = {"root_ca_certificate": str(tmp / "ca.pem"), "enable_mtls": True}
    router = _write(tmp / "router.json5", {
        "transport": {"link": {"tls": {**tls, "listen_private_key": str(tmp / "router.key"),
                                       "listen_certificate": str(tmp / "router.pem")}}},
        "access_control": acl([{"id": f"swarm-{s}", "cert_common_names": [f"swarm-{s}"]}
                               for s in SWARMS], acl_enabled)})

    def client(s: str) -> str:
        return _write(tmp / f"client-{s}.json5", {"transport": {"link": {"tls": {
            **tls, "connect_private_key": str(tmp / f"swarm-{s}.key"),
            "connect_certificate": str(tmp / f"swarm-{s}.pem")}}}})

    return f"tls/127.0.0.1:{port}", router, client


def usrpwd_setup(tmp: Path, port: int, acl_enabled: bool
                 ) -> tuple[str, str, Callable[[str], str]]:
    users = tmp / "users.txt"
    users.write_text("".join(f"swarm-{s}:secret-{s}\n" for s in SWARMS))
    users.chmod(0o600)
    router = _write(tmp / "router.json5", {
        "transport": {"auth": {"usrpwd": {"dictionary_file": str(users)}}},
        "access_control": acl([{"id": f"swarm-{s}", "usernames": [f"swarm-{s}"]}
                               for s in SWARMS], acl_enabled)})

    def client(s: str, password: str | None = None) -> str:
        return _write(tmp / f"client-{s}.json5", {"transport": {"auth": {"usrpwd": {
            "user": f"swarm-{s}", "password": password or f"secret-{s}"}}}})

    return f"tcp/127.0.0.1:{port}", router, client


def _wait_listening(port: int, proc: subprocess.Popen[str], timeout_s: float = 15.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise AssertionError(f"router exited {proc.returncode}: {proc.communicate()[1]}")
        try:
            socket.create_connection(("127.0.0.1", port), timeout=0.2).close()
            return
        except OSError:
            time.sleep(0.05)
    raise AssertionError(f"router not listening on {port} after {timeout_s} s")


@pytest.fixture
def secure_router(request: pytest.FixtureRequest, tmp_path: Path, port_block
                  ) -> Iterator[SecureSetup]:
    """``aeroswarm router`` as its own process with the ACL; params: (auth, acl_enabled)."""
    auth, acl_enabled = request.param
    port = port_block(1)
    endpoint, router_cfg, client = (tls_setup if auth == "tls" else usrpwd_setup)(
        tmp_path, port, acl_enabled)
    proc = subprocess.Popen([sys.executable, "-m", "autopilot.cli", "router", "--listen",
                             endpoint, "--zenoh-config", router_cfg], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        _wait_listening(port, proc)
        yield SecureSetup(endpoint, client, tmp_path)
    finally:
        proc.terminate()
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def plan(uav: int, t: float) -> NeighbourPlan:
    return NeighbourPlan(uav, t, (uav * 100.0, 0.0), (30.0, 0.0), (uav * 100.0 + 600.0, 0.0),
                         t + 19.0, (30.0, 0.0), 12.0, 1.6)


def _until(cond: Callable[[], bool], timeout_s: float = 5.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while not cond() and time.monotonic() < deadline:
        time.sleep(0.02)
    return cond()


def _cross_swarm_traffic(setup: SecureSetup) -> dict[str, object]:
    """Swarm B flies two companions; swarm A's sessions try to write into, and read, B's keys.

    Returns what B's companion and A's eavesdropper saw, after the legitimate A->A and B->B
    traffic (sent after the forged puts) has been delivered.
    """
    ep = [setup.endpoint]
    b1 = SwarmBus("B", 1, connect=ep, config_file=setup.client_config("B"))
    b2 = SwarmBus("B", 2, connect=ep, config_file=setup.client_config("B"))
    a1 = SwarmBus("A", 1, connect=ep, config_file=setup.client_config("A"))
    spy: list[str] = []
    eavesdropper = KeySubscriber(["aeroswarm/B/**", "aeroswarm/**"], lambda k, p: spy.append(k),
                                 connect=ep, config_file=setup.client_config("A"))
    forger = KeyPublisher(connect=ep, config_file=setup.client_config("A"))
    try:
        assert _until(lambda: b1.alive() == {1, 2} and a1.alive() == {1}), \
            f"B sees {b1.alive()}, A sees {a1.alive()}"
        # Forged: A's credentials, B's keys (a plan from a phantom aircraft 7, a goal command).
        forger.put(plan_key("B", 7), wire.encode(plan(7, 1.0)))
        forger.put(cmd_key("B", "goal"), b'{"goal_ne_m": [0.0, 0.0]}')
        # Legitimate: each swarm in its own keys.
        forger.put(plan_key("A", 5), wire.encode(plan(5, 1.0)))
        b2.publish(plan(2, 1.0))
        assert _until(lambda: 2 in b1.neighbours() and 5 in a1.neighbours()), \
            f"B1 has {sorted(b1.neighbours())}, A1 has {sorted(a1.neighbours())}"
        time.sleep(0.5)  # any forged sample would have arrived by now: same router, sent first
        return {"b_neighbours": sorted(b1.neighbours()), "b_commands": b1.take_commands(),
                "b_received": dict(b1.stats.by_uav), "spy": sorted(set(spy))}
    finally:
        for c in (forger, eavesdropper, a1, b2, b1):
            c.close()


@pytest.mark.parametrize("secure_router", [("tls", True), ("usrpwd", True)], indirect=True,
                         ids=["mtls-cert-cn", "usrpwd"])
def test_one_swarm_cannot_publish_into_or_read_the_others_keys(secure_router: SecureSetup):
    seen = _cross_swarm_traffic(secure_router)
    assert seen["b_neighbours"] == [2]
    assert seen["b_commands"] == []
    assert seen["b_received"] == {2: 1}
    # A's subscriptions on B's keys and on the whole tree were refused by the router (a key
    # expression is allowed only if it lies inside aeroswarm/A/**): nothing reached them, while
    # A's own companion got A's plan (checked in _cross_swarm_traffic).
    assert seen["spy"] == []


@pytest.mark.parametrize("secure_router", [("tls", False)], indirect=True, ids=["acl-off"])
def test_without_the_acl_the_same_traffic_crosses(secure_router: SecureSetup):
    """The control: same router, certificates and traffic, access control disabled. This is
    what shows that the test above sees the ACL at work, not a slow or broken link."""
    seen = _cross_swarm_traffic(secure_router)
    assert seen["b_neighbours"] == [2, 7]
    assert [t for t, _ in seen["b_commands"]] == ["goal"]  # type: ignore[attr-defined]
    assert "aeroswarm/B/uav/2/plan" in seen["spy"]  # type: ignore[operator]


@pytest.mark.parametrize("secure_router", [("tls", True)], indirect=True, ids=["mtls"])
def test_a_session_without_a_trusted_certificate_is_refused(secure_router: SecureSetup,
                                                            monkeypatch: pytest.MonkeyPatch):
    tmp = secure_router.tmp
    rogue_ca = make_ca(tmp / "rogue-ca", "rogue CA")
    make_leaf(tmp / "rogue", "swarm-B", rogue_ca)  # claims B's name, signed by the wrong CA
    configs: dict[str, dict[str, object]] = {
        "no client certificate": {"transport": {"link": {"tls": {
            "root_ca_certificate": str(tmp / "ca.pem")}}}},
        "certificate from another CA": {"transport": {"link": {"tls": {
            "root_ca_certificate": str(tmp / "ca.pem"), "enable_mtls": True,
            "connect_private_key": str(tmp / "rogue.key"),
            "connect_certificate": str(tmp / "rogue.pem")}}}},
    }
    for what, cfg in configs.items():
        path = _write(tmp / "rogue.json5", cfg)
        with pytest.raises(zenoh.ZError):
            KeyPublisher(connect=[secure_router.endpoint], config_file=path).close()
            pytest.fail(f"a session with {what} was accepted")
    # Plain TCP is not offered at all on the TLS port.
    with pytest.raises(zenoh.ZError):
        KeyPublisher(connect=[secure_router.endpoint.replace("tls/", "tcp/")]).close()
    # Zenoh's own ZENOH_CONFIG stands in for a missing config file (recorder, GCS).
    monkeypatch.setenv("ZENOH_CONFIG", secure_router.client_config("A"))
    KeyPublisher(connect=[secure_router.endpoint]).close()


def test_a_bad_zenoh_config_is_one_error_naming_the_file(tmp_path: Path):
    bad = tmp_path / "bad.json5"
    bad.write_text('{ transport: { link: { tls: { listen_key: "x" } } } }')
    with pytest.raises(ConfigError, match=r"bad\.json5.*listen_key"):
        make_config("client", config_file=str(bad))
    with pytest.raises(ConfigError, match="missing.json5"):
        make_config("client", config_file=str(tmp_path / "missing.json5"))
