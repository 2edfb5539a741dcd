"""Render docs/performance.md from bench/results/*.json (each suite renders its own tables)."""

from __future__ import annotations

import importlib
import json
from pathlib import Path
from typing import Any

HEADER = """# Performance

Written by `make bench` (`bench/run.py`) from `bench/results/*.json`; do not edit by hand.
Numbers are measured on this project's CI-class machine (2 cores, 24 GiB, no GPU). Where a
previous run exists (`bench/results/*.prev.json`), its figure stands beside the new one
("previous -> now"); the date line under each table says when "now" was measured. A difference
between the two is not necessarily a code change: the earlier run may have shared the machine,
or run on another one. So each suite also times three fixed workloads before it starts
(`bench/run.py` `speed`: a pure-Python loop, a small numpy step, a ping-pong between two
processes), shown as "speed" in its date line: where those differ between "previous" and "now",
so may every figure of the suite, whatever the code did. (Runs before 2026-12-21 lack them; they
ran on an Intel Xeon, the later ones on an AMD EPYC.)
"""


def _load(p: Path) -> dict[str, Any] | None:
    try:
        return json.loads(p.read_text())
    except (OSError, ValueError):
        return None


def render(results: Path) -> str:
    out = [HEADER]
    for name in ("world", "dmpc", "stack", "links", "wire"):
        cur = _load(results / f"{name}.json")
        if cur is None:
            continue
        prev = _load(results / f"{name}.prev.json")
        mod = importlib.import_module(f"bench_{name}")
        m = cur["machine"]
        out.append(mod.markdown(cur["result"], prev["result"] if prev else None))
        # Where "previous" ran matters as much as when: a run on another machine is no A/B.
        pm = prev.get("machine", {}) if prev else {}
        before = (f" Previous figures: {pm['date']} on {pm['cpu']} ({pm['cores']} cores), commit "
                  f"{pm['commit']}{_speed(pm)}." if pm else "")
        out.append(f"\n_Measured {m['date']} on {m['cpu']} ({m['cores']} cores), Python "
                   f"{m['python']}, commit {m['commit']}"
                   f"{', eclipse-zenoh ' + m['zenoh'] if 'zenoh' in m else ''}"
                   f"{', quick run' if cur['quick'] else ''}{_speed(m)}."
                   f"{before} Reproduce: `make bench` or "
                   f"`.venv/bin/python bench/run.py {name}`._\n")
    return "\n".join(out)


def _speed(m: dict[str, Any]) -> str:
    """The machine's speed figures of a run (bench/run.py ``speed``), or nothing before they
    were taken."""
    sp = m.get("speed")
    if not sp:
        return ", speed not taken"
    return (f", speed: Python loop {sp['python_ms']:.0f} ms, numpy step {sp['numpy_us']:.1f} us, "
            f"process ping-pong {sp['pingpong_us']:.1f} us")


def pair(prev: float | None, now: float, fmt: str = "{:.1f}") -> str:
    """"previous -> now" when there is a previous figure, else just now."""
    if prev is None:
        return fmt.format(now)
    return f"{fmt.format(prev)} -> {fmt.format(now)}"
