"""Host plans: one swarm's processes spread over several machines (docs/deploy.md).

A host plan is a TOML file naming each host, the address the other hosts reach it at, and the
aircraft it flies. Each host runs, for its own aircraft, the world (``aeroswarm sim --aircraft``),
the autopilots and the companions, so every MAVLink link (HIL, companion) stays on the host; the
hosts reach each other only through Zenoh routers, one per host: the first host's router listens
on its address, every other host's router connects to it, and each companion is a client of its
own host's router. One host also runs the recorder (and writes the report); the other hosts'
autopilots and worlds send it their ground telemetry and truth over UDP, as aircraft send
telemetry to a ground station.

.. code-block:: toml

    [[host]]
    name = "a"
    address = "10.0.0.1"
    aircraft = [0, 1]
    recorder = true

    [[host]]
    name = "b"
    address = "10.0.0.2"
    aircraft = [2]
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from autopilot.errors import ConfigError


@dataclass(frozen=True)
class Host:
    name: str
    address: str
    """Where the other hosts reach this one (its router, and its recorder if it has one)."""
    aircraft: tuple[int, ...]
    recorder: bool = False


@dataclass(frozen=True)
class HostPlan:
    hosts: tuple[Host, ...]
    source: str = "<host plan>"

    def host(self, name: str) -> Host:
        for h in self.hosts:
            if h.name == name:
                return h
        raise ConfigError(f"{self.source}: no host {name!r} (hosts: "
                          f"{', '.join(h.name for h in self.hosts)})")

    @property
    def first(self) -> Host:
        """The host whose router every other host's router connects to."""
        return self.hosts[0]

    @property
    def recorder(self) -> Host:
        return next(h for h in self.hosts if h.recorder)

    def owner(self, aircraft: int) -> Host:
        return next(h for h in self.hosts if aircraft in h.aircraft)

    def router_endpoint(self, host: Host, port: int) -> str:
        return f"tcp/{host.address}:{port}"


def load(path: str | Path, n_aircraft: int) -> HostPlan:
    """Read a host plan and check it against a scenario of ``n_aircraft`` aircraft.

    Raises
    ------
    ConfigError
        The file is unreadable or invalid; every aircraft must be on exactly one host, the host
        names distinct, exactly one host the recorder.
    """
    p = Path(path)
    try:
        data = tomllib.loads(p.read_text())
    except OSError as exc:
        raise ConfigError(f"{p}: cannot read: {exc.strerror}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{p}: not valid TOML: {exc}") from None
    return parse(data, n_aircraft, str(p))


def parse(data: dict[str, Any], n_aircraft: int, source: str = "<host plan>") -> HostPlan:
    rows = data.get("host")
    if not isinstance(rows, list) or not rows:
        raise ConfigError(f"{source}: want one [[host]] table per host, got {rows!r}")
    hosts = []
    for k, row in enumerate(rows):
        where = f"{source}: host {k}"
        if not isinstance(row, dict):
            raise ConfigError(f"{where}: want a table, got {row!r}")
        unknown = set(row) - {"name", "address", "aircraft", "recorder"}
        if unknown:
            raise ConfigError(f"{where}: unknown keys {sorted(unknown)}")
        name, addr, ids = row.get("name"), row.get("address"), row.get("aircraft")
        if not isinstance(name, str) or not name.isidentifier():
            raise ConfigError(f"{where}: name must be a word (letters, digits, _), got {name!r}")
        if not isinstance(addr, str) or not addr:
            raise ConfigError(f"{where} ({name}): address must be a host name or IP, "
                              f"got {addr!r}")
        if (not isinstance(ids, list) or not ids
                or not all(isinstance(i, int) and not isinstance(i, bool) for i in ids)):
            raise ConfigError(f"{where} ({name}): aircraft must be a list of ids, got {ids!r}")
        rec = row.get("recorder", False)
        if not isinstance(rec, bool):
            raise ConfigError(f"{where} ({name}): recorder must be true or false, got {rec!r}")
        hosts.append(Host(name, addr, tuple(sorted(ids)), rec))
    names = [h.name for h in hosts]
    if len(set(names)) != len(names):
        raise ConfigError(f"{source}: host names repeat: {names}")
    flown = sorted(i for h in hosts for i in h.aircraft)
    if flown != list(range(n_aircraft)):
        raise ConfigError(f"{source}: the hosts fly aircraft {flown}; the scenario has "
                          f"0..{n_aircraft - 1}, each on exactly one host")
    recorders = [h.name for h in hosts if h.recorder]
    if len(recorders) != 1:
        raise ConfigError(f"{source}: want exactly one host with recorder = true, got "
                          f"{recorders or 'none'}")
    return HostPlan(tuple(hosts), source)
