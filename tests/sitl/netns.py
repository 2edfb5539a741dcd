"""Network namespaces as hosts (ip netns + a veth pair), for the tests of a swarm over several
hosts (tests/sitl/test_multihost.py) and of a cut network link between them
(tests/faults/test_network_cut.py). Needs root and iproute2 (nftables for a cut); without them
a test is skipped with the reason, and fails on CI (``CI`` set), which must run it."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from collections.abc import Iterator, Sequence
from pathlib import Path

import pytest

ROOT = Path(__file__).parents[2]
ADDRESSES = ("10.231.0.1", "10.231.0.2")

PLAN = """\
[[host]]
name = "a"
address = "10.231.0.1"
aircraft = [0, 1]
recorder = true

[[host]]
name = "b"
address = "10.231.0.2"
aircraft = [2]
"""
"""Host ``a`` flies aircraft 0 and 1 and records; host ``b`` flies aircraft 2."""


def ip(*args: str) -> None:
    subprocess.run(["ip", *args], check=True, capture_output=True, timeout=10)


def cannot(reason: str) -> None:
    """Skip here; on CI (``CI`` set) fail instead: these tests must run there."""
    if os.environ.get("CI"):
        pytest.fail(f"{reason}; CI must run the multi-host tests (root, iproute2, nftables)")
    pytest.skip(reason)


def make_hosts() -> Iterator[tuple[str, str]]:
    """Namespaces ``<tag>a`` and ``<tag>b``, one veth pair between them (10.231.0.1/24 and .2),
    loopback up in each; removed afterwards (the veth pair goes with them)."""
    if shutil.which("ip") is None:
        cannot("no `ip` command (Debian package iproute2; .ci/run installs it)")
    if os.geteuid() != 0:
        cannot("network namespaces need root (ip netns add)")
    tag = f"asw{os.getpid() % 100000}"
    ns = (f"{tag}a", f"{tag}b")
    try:
        ip("netns", "add", ns[0])
    except subprocess.CalledProcessError as exc:
        cannot(f"ip netns add failed here: {exc.stderr.decode().strip()}")
    try:
        ip("netns", "add", ns[1])
        ip("link", "add", f"{tag}va", "type", "veth", "peer", "name", f"{tag}vb")
        for k, name in enumerate(ns):
            dev = f"{tag}v{'ab'[k]}"
            ip("link", "set", dev, "netns", name)
            ip("-n", name, "addr", "add", f"{ADDRESSES[k]}/24", "dev", dev)
            ip("-n", name, "link", "set", dev, "up")
            ip("-n", name, "link", "set", "lo", "up")
        yield ns
    finally:
        for name in ns:
            subprocess.run(["ip", "netns", "del", name], capture_output=True, timeout=10)


def host_run(ns: str, host: str, plan: Path, out: Path, scenario: str,
             port_offset: int) -> subprocess.Popen[bytes]:
    """``aeroswarm run SCENARIO --hosts PLAN --host HOST`` inside namespace ``ns``, as on a
    machine of its own; output to ``out/launcher.log``."""
    out.mkdir(parents=True)
    log = open(out / "launcher.log", "wb")  # noqa: SIM115 - closed with the test's tmp dir
    return subprocess.Popen(
        ["ip", "netns", "exec", ns, sys.executable, "-m", "autopilot.cli", "run", scenario,
         "--hosts", str(plan), "--host", host, "--out", str(out),
         "--port-offset", str(port_offset)],
        stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, start_new_session=True,
        env={**os.environ, "PYTHONUNBUFFERED": "1"})


def nft(ns: str, script: str) -> None:
    """Run an nftables script inside namespace ``ns``."""
    subprocess.run(["ip", "netns", "exec", ns, "nft", "-f", "-"], input=script.encode(),
                   check=True, capture_output=True, timeout=10)


def cut_tcp_port(ns_pair: Sequence[str], port: int) -> None:
    """Drop every TCP segment between the two hosts to or from ``port`` on host ``a`` (the
    first host's Zenoh router, which the other host's router is connected to): the swarm's
    link between the hosts is cut, their MAVLink and truth to the ground (UDP) still flow."""
    if shutil.which("nft") is None:
        cannot("no `nft` command (Debian package nftables; .ci/run installs it)")
    a, b = ADDRESSES
    for ns, rule in ((ns_pair[0], f"ip saddr {b} tcp dport {port} drop"),
                     (ns_pair[1], f"ip saddr {a} tcp sport {port} drop")):
        nft(ns, "table inet aeroswarm_cut {\n chain in {\n"
                "  type filter hook input priority 0;\n"
                f"  {rule}\n }}\n}}\n")


def restore(ns_pair: Sequence[str]) -> None:
    """Undo :func:`cut_tcp_port`."""
    for ns in ns_pair:
        subprocess.run(["ip", "netns", "exec", ns, "nft", "delete", "table", "inet",
                        "aeroswarm_cut"], capture_output=True, timeout=10)
