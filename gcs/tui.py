"""``aeroswarm gcs``: a terminal ground station for the swarm, over MAVLink (and Zenoh).

One row per aircraft (mode, armed, position, speed, altitude, formation error, link quality, DMPC
status) in a rich Live table, and a command prompt below it. MAVLink commands go through
:class:`autopilot.mavlink.gcs_link.GcsLink`; goal and formation changes go to the companions over
Zenoh (``aeroswarm/<swarm>/cmd/goal``, ``cmd/formation``) when ``--zenoh-connect`` is given, and
the companions' DMPC status (``aeroswarm/<swarm>/uav/<id>/dmpc``) fills the DMPC columns.

``--cmd "arm 1; mode 1 GUIDED; ..."`` runs commands, prints their results and exits, like
MAVProxy's ``--cmd``. See docs/gcs.md.

Numbering: MAVLink commands take the **sysid** (aircraft ``i`` of a run is sysid ``i + 1``);
``formation`` takes the scenario's **uav id** (``i``), as the formation tables do.
"""

from __future__ import annotations

import argparse
import io
import json
import math
import queue
import shlex
import sys
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import replace
from typing import Any, TextIO

from autopilot.errors import ConfigError
from autopilot.mavlink.gcs_link import MODES, AircraftState, GcsLink, load_waypoints
from autopilot.msg import wire
from autopilot.msg.dmpc import DmpcStatus, Formation, FormationSlot

HELP = """\
commands (N: a sysid, or 'all'; formation takes the scenario's uav id):
  arm N [force]            arm (refused with the pre-arm reason unless forced)
  disarm N [force]         disarm (refused in flight unless forced)
  mode N NAME              set mode by ArduPlane name: MANUAL STABILIZE AUTO RTL LOITER
                           TAKEOFF GUIDED
  rtl N                    return to launch (rtl all: every aircraft)
  param N NAME [VALUE]     read a parameter, or set it (the aircraft echoes what is in force)
  mission N upload FILE    upload 'lat lon alt' lines or a QGC WPL 110 file
  mission N download       list the aircraft's mission
  goal N E                 new goal (north, east metres about the origin) for the companions
  formation UAV L ALPHA    move one follower's slot (l metres, alpha degrees)
  formation leader UAV     change the leader
  formation                print the formation in force
  status                   print the table once
  wait SECONDS             pause (scripts)
  help                     this text
  quit                     leave"""


def _addr(text: str) -> tuple[str, int]:
    host, sep, port = text.rpartition(":")
    if not sep or not port.isdigit():
        raise argparse.ArgumentTypeError(f"want HOST:PORT, got {text!r}")
    return (host or "0.0.0.0", int(port))


def _num(v: float, fmt: str = "{:.0f}") -> str:
    return "-" if not math.isfinite(v) else fmt.format(v)


class GroundStation:
    """The command interpreter and state behind the table, without any terminal.

    Parameters
    ----------
    link
        A started :class:`GcsLink`.
    swarm
        The Zenoh swarm name (``aeroswarm/<swarm>/...``).
    zenoh_connect
        Router endpoints; empty: no Zenoh (goal and formation commands are refused).
    formation
        The formation in force at start (e.g. the scenario's), edited by ``formation``.
    wait_s
        How long a command waits for its aircraft to be heard before giving up.
    """

    def __init__(self, link: GcsLink, swarm: str = "aeroswarm",
                 zenoh_connect: Sequence[str] = (), formation: Formation | None = None,
                 wait_s: float = 5.0) -> None:
        self.link = link
        self.swarm = swarm
        self.formation = formation
        self.wait_s = wait_s
        self.log: deque[str] = deque(maxlen=200)
        self.dmpc: dict[int, DmpcStatus] = {}
        self.dmpc_wall: dict[int, float] = {}
        self.dmpc_bad = 0
        self._lock = threading.Lock()
        self._pub: Any = None
        self._sub: Any = None
        self.quit = False
        if zenoh_connect:
            from autopilot.swarm_bus import KeyPublisher, KeySubscriber, status_key

            self._pub = KeyPublisher(connect=tuple(zenoh_connect))
            self._sub = KeySubscriber([status_key(swarm, "*"), f"aeroswarm/{swarm}/cmd/formation"],
                                      self._on_sample, connect=tuple(zenoh_connect))

    def close(self) -> None:
        for s in (self._sub, self._pub):
            if s is not None:
                s.close()
        self._sub = self._pub = None

    # -- Zenoh -------------------------------------------------------------------------------
    def _on_sample(self, key: str, payload: bytes) -> None:
        try:
            if key.endswith("/cmd/formation"):
                f = wire.decode(Formation, payload)
                with self._lock:
                    self.formation = f  # another ground station changed it: follow
                return
            st = wire.decode(DmpcStatus, payload)
        except wire.WireError:
            with self._lock:
                self.dmpc_bad += 1
            return
        with self._lock:
            self.dmpc[st.uav_id] = st
            self.dmpc_wall[st.uav_id] = time.monotonic()

    def dmpc_snapshot(self) -> dict[int, tuple[DmpcStatus, float]]:
        """uav id -> (newest DMPC status, monotonic time it arrived)."""
        with self._lock:
            return {k: (v, self.dmpc_wall[k]) for k, v in self.dmpc.items()}

    def _publish(self, topic: str, payload: bytes) -> None:
        from autopilot.swarm_bus import cmd_key

        self._pub.put(cmd_key(self.swarm, topic), payload)

    # -- commands ------------------------------------------------------------------------------
    def run_script(self, script: str, out: Callable[[str], None]) -> int:
        """Run ``;``-separated commands in order; returns the number that failed."""
        failed = 0
        for line in script.split(";"):
            if not line.strip():
                continue
            out(f"> {line.strip()}")
            ok = True
            for text, good in self.execute(line):
                out(text)
                ok = ok and good
            failed += 0 if ok else 1
            if self.quit:
                break
        return failed

    def execute(self, line: str) -> list[tuple[str, bool]]:
        """One command line -> output lines, each with whether it reports success."""
        try:
            words = shlex.split(line)
        except ValueError as exc:
            return [(f"error: {exc}", False)]
        if not words:
            return []
        cmd, args = words[0].lower(), words[1:]
        handler = getattr(self, f"_cmd_{cmd}", None)
        if handler is None:
            return [(f"error: unknown command {cmd!r} (try 'help')", False)]
        try:
            res: list[tuple[str, bool]] = handler(args)
        except _Usage as exc:
            res = [(f"usage: {exc}", False)]
        for text, _ in res:
            self.log.extend(text.splitlines())
        return res

    def _targets(self, word: str) -> list[int]:
        if word.lower() == "all":
            # Every aircraft sends a heartbeat per second: give them one period to be heard.
            if not self.link.wait_for(count=1, timeout_s=self.wait_s):
                return []
            time.sleep(max(0.0, 1.2 - self._since_start()))
            return self.link.sysids()
        try:
            n = int(word)
        except ValueError:
            raise _Usage(f"{word!r} is not a sysid or 'all'") from None
        self.link.wait_for([n], timeout_s=self.wait_s)
        return [n]

    def _since_start(self) -> float:
        firsts = [a.first_heard_wall for a in self.link.aircraft().values()]
        return time.monotonic() - min(firsts) if firsts else 0.0

    def _each(self, word: str, fn: Callable[[int], Any]) -> list[tuple[str, bool]]:
        targets = self._targets(word)
        if not targets:
            return [(f"no aircraft heard within {self.wait_s:g} s", False)]
        out = []
        for s in targets:
            r = fn(s)
            out.append((str(r), bool(r.ok)))
        return out

    def _cmd_help(self, args: list[str]) -> list[tuple[str, bool]]:
        return [(HELP, True)]

    def _cmd_quit(self, args: list[str]) -> list[tuple[str, bool]]:
        self.quit = True
        return [("bye", True)]

    _cmd_exit = _cmd_quit

    def _cmd_wait(self, args: list[str]) -> list[tuple[str, bool]]:
        if len(args) != 1:
            raise _Usage("wait SECONDS")
        time.sleep(max(0.0, min(float(args[0]), 3600.0)))
        return []

    def _cmd_status(self, args: list[str]) -> list[tuple[str, bool]]:
        from rich.console import Console

        console = Console(width=160, record=True, file=io.StringIO(), color_system=None)
        console.print(render_table(self))
        return [(console.export_text().rstrip(), True)]

    def _cmd_arm(self, args: list[str]) -> list[tuple[str, bool]]:
        if len(args) not in (1, 2) or (len(args) == 2 and args[1] != "force"):
            raise _Usage("arm N|all [force]")
        force = len(args) == 2
        return self._each(args[0], lambda s: self.link.arm(s, force))

    def _cmd_disarm(self, args: list[str]) -> list[tuple[str, bool]]:
        if len(args) not in (1, 2) or (len(args) == 2 and args[1] != "force"):
            raise _Usage("disarm N|all [force]")
        force = len(args) == 2
        return self._each(args[0], lambda s: self.link.disarm(s, force))

    def _cmd_mode(self, args: list[str]) -> list[tuple[str, bool]]:
        if len(args) != 2:
            raise _Usage("mode N|all NAME")
        if args[1].upper() not in MODES:
            return [(f"error: unknown mode {args[1]!r}", False)]
        return self._each(args[0], lambda s: _ModeText(self.link.set_mode(s, args[1])))

    def _cmd_rtl(self, args: list[str]) -> list[tuple[str, bool]]:
        if len(args) != 1:
            raise _Usage("rtl N|all")
        return self._each(args[0], self.link.rtl)

    def _cmd_param(self, args: list[str]) -> list[tuple[str, bool]]:
        if len(args) not in (2, 3):
            raise _Usage("param N|all NAME [VALUE]")
        if len(args) == 2:
            return self._each(args[0], lambda s: self.link.param_get(s, args[1]))
        try:
            value = float(args[2])
        except ValueError:
            raise _Usage(f"param N NAME VALUE: {args[2]!r} is not a number") from None
        return self._each(args[0], lambda s: self.link.param_set(s, args[1], value))

    def _cmd_mission(self, args: list[str]) -> list[tuple[str, bool]]:
        if len(args) == 3 and args[1] == "upload":
            try:
                items = load_waypoints(args[2])
            except (OSError, ValueError) as exc:
                return [(f"error: {args[2]}: {exc}", False)]
            return self._each(args[0], lambda s: self.link.mission_upload(s, items))
        if len(args) == 2 and args[1] == "download":
            out: list[tuple[str, bool]] = []
            for s in self._targets(args[0]):
                r = self.link.mission_download(s)
                out.append((str(r), r.ok))
                out += [(f"  {i}: cmd {w.command} frame {w.frame} {w.lat_deg:.7f} "
                         f"{w.lon_deg:.7f} {w.alt_m:g}", True) for i, w in enumerate(r.items)]
            return out or [(f"no aircraft heard within {self.wait_s:g} s", False)]
        raise _Usage("mission N upload FILE | mission N download")

    def _cmd_goal(self, args: list[str]) -> list[tuple[str, bool]]:
        if len(args) != 2:
            raise _Usage("goal NORTH EAST")
        try:
            n, e = float(args[0]), float(args[1])
        except ValueError:
            raise _Usage("goal NORTH EAST (metres)") from None
        if not (math.isfinite(n) and math.isfinite(e)):
            return [("error: the goal must be finite", False)]
        if self._pub is None:
            return [("error: goal needs --zenoh-connect (the companions plan the route)", False)]
        self._publish("goal", json.dumps({"ne_m": [n, e]}).encode())
        return [(f"goal -> N {n:g} E {e:g} (published to aeroswarm/{self.swarm}/cmd/goal)",
                 True)]

    def _cmd_formation(self, args: list[str]) -> list[tuple[str, bool]]:
        with self._lock:
            f = self.formation
        if not args:
            if f is None:
                return [("no formation known (pass --scenario, or set 'formation leader N')",
                         False)]
            return [(_formation_text(f), True)]
        try:
            if len(args) == 2 and args[0] == "leader":
                leader = int(args[1])
                slots = tuple(s for s in (f.slots if f else ()) if s.uav_id != leader)
                new = Formation(leader, slots, f.frame if f else "leader_course")
            elif len(args) == 3:
                uav, l_m, alpha = int(args[0]), float(args[1]), float(args[2])
                if f is None:
                    return [("error: no formation known: pass --scenario or give "
                             "'formation leader N' first", False)]
                if uav == f.leader_id:
                    return [(f"error: uav {uav} is the leader", False)]
                if not (0 <= l_m <= 10_000 and -360 <= alpha <= 360):
                    return [("error: want 0 <= L <= 10000 m and -360 <= ALPHA <= 360 deg",
                             False)]
                slots = tuple(s for s in f.slots if s.uav_id != uav)
                slots = tuple(sorted((*slots, FormationSlot(uav, l_m, alpha)),
                                     key=lambda s: s.uav_id))
                new = replace(f, slots=slots)
            else:
                raise _Usage("formation UAV L ALPHA | formation leader UAV")
        except ValueError:
            raise _Usage("formation UAV L ALPHA | formation leader UAV") from None
        if self._pub is None:
            return [("error: formation needs --zenoh-connect (the companions fly it)", False)]
        self._publish("formation", wire.encode(new))
        with self._lock:
            self.formation = new
        return [(f"formation -> {_formation_text(new)}", True)]


class _Usage(Exception):
    pass


class _ModeText:
    """A mode result printed with the mode the heartbeat confirmed."""

    def __init__(self, r: Any) -> None:
        self.r = r
        self.ok = r.ok

    def __str__(self) -> str:
        return str(self.r) + (" (heartbeat confirms)" if self.r.confirmed else "")


def _formation_text(f: Formation) -> str:
    slots = ", ".join(f"{s.uav_id}: l {s.l_m:g} m alpha {s.alpha_deg:g} deg" for s in f.slots)
    return f"leader {f.leader_id} ({f.frame}); {slots or 'no followers'}"


# -- the table -------------------------------------------------------------------------------
def render_table(gs: GroundStation, now: float | None = None) -> Any:
    """The swarm table (a rich ``Table``), one row per aircraft heard."""
    from rich.table import Table

    now = time.monotonic() if now is None else now
    t = Table(title=f"aeroswarm gcs - {gs.swarm} - listening on "
                    f"{gs.link.address[0]}:{gs.link.address[1]}", expand=False)
    for col, just in (("sys", "right"), ("uav", "right"), ("mode", "left"), ("armed", "left"),
                      ("lat, lon", "right"), ("N, E m", "right"), ("alt m rel/msl", "right"),
                      ("gs m/s", "right"), ("form err m", "right"), ("link", "left"),
                      ("DMPC", "left")):
        t.add_column(col, justify=just, no_wrap=True)  # type: ignore[arg-type]
    dmpc = gs.dmpc_snapshot()
    for sysid, a in gs.link.aircraft().items():
        t.add_row(*_row(a, dmpc.get(sysid - 1), now))
    if not gs.link.sysids():
        t.caption = "no aircraft heard yet"
    return t


def _row(a: AircraftState, d: tuple[DmpcStatus, float] | None, now: float) -> list[str]:
    age = a.age_s(now)
    stale = age > 3.0
    link = f"{a.heartbeat_rate_hz(now):.1f} Hz {a.frames} fr {max(age, 0.0):.1f} s"
    if a.frames_lost:
        link += f" {a.loss_pct():.0f}% lost"
    if stale:
        link = f"[red]{link}[/red]"
    pos = (f"{a.lat_deg:.6f}, {a.lon_deg:.6f}" if math.isfinite(a.lat_deg) else "-")
    ne = (f"{a.north_m:.0f}, {a.east_m:.0f}" if math.isfinite(a.north_m) else "-")
    if d is None:
        ferr, dm = "-", "-"
    else:
        st, wall = d
        # The leader has none: NaN in memory, -1 on the wire (JSON carries no NaN).
        ferr = (_num(st.formation_error_m, "{:.1f}") if st.formation_error_m >= 0
                else "leader")
        dm = f"{st.waypoint_status}/{st.mpc_status} {st.step_s * 1000:.0f} ms"
        if st.fallbacks:
            dm += f" fb {st.fallbacks}"
        if now - wall > 5.0:
            dm = f"[red]{dm} ({now - wall:.0f} s old)[/red]"
    armed = "[bold red]ARMED[/bold red]" if a.armed else "disarmed"
    alt = f"{_num(a.alt_rel_m)}/{_num(a.alt_amsl_m)}" if math.isfinite(a.alt_rel_m) else "-"
    return [str(a.sysid), str(a.sysid - 1), a.mode, armed, pos, ne, alt,
            _num(a.groundspeed_m_s, "{:.1f}"), ferr, link, dm]


# -- interactive -----------------------------------------------------------------------------
class _Prompt:
    """Reads command lines from stdin on a thread; in a terminal, keeps the typed line for the
    screen (the display owns the terminal, so echo is done by us)."""

    def __init__(self, stream: TextIO) -> None:
        self.stream = stream
        self.lines: queue.Queue[str | None] = queue.Queue()
        self.buffer = ""
        self._tty = stream.isatty()
        self._old: Any = None

    def start(self) -> None:
        if self._tty:
            import termios
            import tty

            fd = self.stream.fileno()
            self._old = termios.tcgetattr(fd)
            tty.setcbreak(fd)
        threading.Thread(target=self._read, name="gcs-prompt", daemon=True).start()

    def restore(self) -> None:
        if self._old is not None:
            import termios

            termios.tcsetattr(self.stream.fileno(), termios.TCSADRAIN, self._old)
            self._old = None

    def _read(self) -> None:
        if not self._tty:
            for line in self.stream:
                self.lines.put(line.rstrip("\n"))
            self.lines.put(None)
            return
        while True:
            ch = self.stream.read(1)
            if ch == "":
                self.lines.put(None)
                return
            if ch in ("\n", "\r"):
                self.lines.put(self.buffer)
                self.buffer = ""
            elif ch in ("\x7f", "\b"):
                self.buffer = self.buffer[:-1]
            elif ch == "\x04":
                self.lines.put(None)
                return
            elif ch.isprintable():
                self.buffer += ch


def interactive(gs: GroundStation, stream: TextIO = sys.stdin, refresh_hz: float = 4.0) -> int:
    """The Live table with the log and the prompt below; returns when ``quit`` is typed."""
    from rich.console import Group
    from rich.live import Live
    from rich.panel import Panel
    from rich.text import Text

    prompt = _Prompt(stream)
    busy: list[str] = []
    live: Live | None = None

    def view() -> Any:
        height = live.console.size.height if live is not None else 40
        keep = max(4, height - len(gs.link.sysids()) - 12)
        log = "\n".join(list(gs.log)[-keep:]) or "type 'help' for the commands"
        state = f" [running: {busy[0]}]" if busy else ""
        return Group(render_table(gs), Panel(Text(log), title="log", expand=True),
                     Text(f"gcs{state}> {prompt.buffer}"))

    def worker() -> None:
        while not gs.quit:
            line = prompt.lines.get()
            if line is None:
                gs.quit = True
                return
            if not line.strip():
                continue
            gs.log.append(f"> {line}")
            busy[:] = [line]
            try:
                gs.execute(line)
            finally:
                busy.clear()

    def on_text(sysid: int, text: str) -> None:
        gs.log.append(f"[{sysid}] {text}")

    gs.link.on_text = on_text
    prompt.start()
    threading.Thread(target=worker, name="gcs-commands", daemon=True).start()
    try:
        with Live(view(), refresh_per_second=refresh_hz, screen=False,
                  redirect_stdout=False) as live:
            while not gs.quit:
                time.sleep(1.0 / refresh_hz)
                live.update(view())
            live.update(view())
    except KeyboardInterrupt:
        pass
    finally:
        prompt.restore()
    return 0


# -- CLI -------------------------------------------------------------------------------------
def add_parser(sub: argparse._SubParsersAction) -> None:
    """Register ``aeroswarm gcs``."""
    p = sub.add_parser("gcs", help="terminal ground station: swarm table and commands (MAVLink)")
    p.add_argument("--listen", type=_addr, default=("0.0.0.0", 14550), metavar="HOST:PORT",
                   help="UDP address the autopilots send to (default 0.0.0.0:14550)")
    p.add_argument("--zenoh-connect", action="append", default=[], metavar="ENDPOINT",
                   help="Zenoh router (e.g. tcp/127.0.0.1:7447): DMPC status, goal and "
                        "formation commands")
    p.add_argument("--swarm", default="aeroswarm", help="swarm name of the Zenoh key space")
    p.add_argument("--scenario", help="scenario TOML: the formation in force at start")
    p.add_argument("--cmd", help="';'-separated commands to run, print and exit "
                                 "(e.g. \"arm 1; mode 1 GUIDED\")")
    p.add_argument("--wait", type=float, default=5.0,
                   help="seconds a command waits for its aircraft to be heard (default 5)")
    p.add_argument("--timeout", type=float, default=1.0,
                   help="seconds to wait for each answer before resending (default 1)")
    p.add_argument("--retries", type=int, default=3, help="resends per request (default 3)")
    p.add_argument("--signing-key", metavar="FILE",
                   help="sign with this MAVLink 2 key file (mode 0600) and accept only frames "
                        "that verify (docs/mavlink.md, message signing)")
    p.add_argument("--heartbeat", choices=("auto", "on", "off"), default="auto",
                   help="send a GCS heartbeat at 1 Hz (auto: interactive only; a heartbeat "
                        "arms the aircraft's GCS-loss failsafe)")
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    formation = None
    if args.scenario:
        from autopilot.scenario import load

        formation = load(args.scenario).formation
    hb = args.heartbeat == "on" or (args.heartbeat == "auto" and args.cmd is None)
    signing = None
    if args.signing_key:
        from pathlib import Path

        from autopilot.mavlink.signing import Signing

        signing = Signing.from_file(Path(args.signing_key))
    try:
        link = GcsLink(args.listen, timeout_s=args.timeout, retries=args.retries,
                       heartbeat_hz=1.0 if hb else 0.0, signing=signing)
    except OSError as exc:
        raise ConfigError(str(exc)) from None
    link.start()
    gs = GroundStation(link, args.swarm, args.zenoh_connect, formation, args.wait)
    try:
        if args.cmd is not None:
            failed = gs.run_script(args.cmd, lambda s: print(s, flush=True))
            return 1 if failed else 0
        return interactive(gs)
    finally:
        gs.close()
        link.close()


def main(argv: Sequence[str] | None = None) -> int:
    """Stand-alone entry (``python -m gcs.tui``), as ``aeroswarm gcs``."""
    parser = argparse.ArgumentParser(prog="aeroswarm")
    sub = parser.add_subparsers(dest="command", required=True)
    add_parser(sub)
    args = parser.parse_args(["gcs", *(sys.argv[1:] if argv is None else argv)])
    try:
        return int(args.func(args))
    except ConfigError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
