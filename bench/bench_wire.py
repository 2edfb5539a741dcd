"""The Zenoh wire codec (autopilot/msg/wire.py): encode and decode, microseconds of CPU a message.

Every companion decodes each neighbour's ``NeighbourPlan`` once per outer step (N - 1 of them)
and encodes its own plan and ``DmpcStatus``; the recorder decodes all of them. "generic" is the
codec as it was before the compiled one: ``dataclasses.asdict`` and ``json.dumps`` to encode,
``wire.decode_reference`` (the stdlib's parse and the type-walking ``_build``, still the
reference every compiled answer must equal) to decode. CPU time (``time.process_time_ns``), the
best of several batches, so that other load on the machine disturbs it little.
"""

from __future__ import annotations

import dataclasses
import json
import time
from collections.abc import Callable
from typing import Any

from autopilot.msg import wire
from autopilot.msg.dmpc import DmpcStatus, NeighbourPlan

PLAN = NeighbourPlan(3, 12.5, (100.0, -20.0), (25.0, 1.0), (700.0, -10.0), 31.5, (30.0, 0.0),
                     12.0, 1.6)
STATUS = DmpcStatus(1, 2.0, (0.0, 0.0), (1.0, 0.0), (5.0, 0.0), (6.0, 0.0),
                    tuple((30.0 * k + 0.25, -1.5 * k) for k in range(21)),  # DMPC_N = 20
                    (0.1, 0.0), 1.0, 2.5, "optimal", "optimal", 0.0042, 0.0031, 0.0123, 0, 4, 0,
                    3.5)


def generic_encode(msg: Any) -> bytes:
    """The encoder before it was compiled (the JSON value wire.encode still writes)."""
    body = dataclasses.asdict(msg)
    body["_type"] = type(msg).__name__
    return json.dumps(body, separators=(",", ":"), allow_nan=False).encode()


def cpu_us(fn: Callable[[], Any], n: int, batches: int = 7) -> float:
    best = float("inf")
    for _ in range(batches):
        t = time.process_time_ns()
        for _ in range(n):
            fn()
        best = min(best, (time.process_time_ns() - t) / n / 1e3)
    return best


def run(quick: bool = False) -> dict[str, Any]:
    n = 300 if quick else 3000
    out: dict[str, Any] = {"orjson": wire.orjson is not None, "messages": []}
    for msg in (PLAN, STATUS):
        cls = type(msg)
        data = wire.encode(msg)
        assert wire.decode(cls, data) == wire.decode_reference(cls, data) == msg
        out["messages"].append({
            "type": cls.__name__, "bytes": len(data),
            "encode_generic_us": cpu_us(lambda m=msg: generic_encode(m), n),
            "encode_us": cpu_us(lambda m=msg: wire.encode(m), n),
            "decode_generic_us": cpu_us(lambda c=cls, d=data: wire.decode_reference(c, d), n),
            "decode_us": cpu_us(lambda c=cls, d=data: wire.decode(c, d), n),
        })
    return out


def markdown(res: dict[str, Any], prev: dict[str, Any] | None) -> str:
    from report import pair

    def prev_of(t: str) -> dict[str, Any]:
        return next((m for m in (prev or {}).get("messages", []) if m["type"] == t), {})

    lines = ["## Wire codec", "",
             "`autopilot/msg/wire.py`: one message to and from its JSON payload, microseconds "
             "of CPU (best of 7 batches). Generic: `dataclasses.asdict` + `json.dumps` and the "
             "type-walking `wire.decode_reference`, as every message went before the per-type "
             "compiled codec; now: `wire.encode`/`wire.decode` "
             f"({'orjson' if res['orjson'] else 'stdlib json'} parser and writer). The "
             "`DmpcStatus` carries the 21 planned points of DMPC_N = 20.", "",
             "| message | bytes | encode generic | encode | decode generic | decode "
             "| decode speed-up |",
             "| --- | ---: | ---: | ---: | ---: | ---: | ---: |"]
    for m in res["messages"]:
        p = prev_of(m["type"])
        lines.append(
            f"| {m['type']} | {m['bytes']} | {m['encode_generic_us']:.1f} "
            f"| {pair(p.get('encode_us'), m['encode_us'])} | {m['decode_generic_us']:.1f} "
            f"| {pair(p.get('decode_us'), m['decode_us'])} "
            f"| {m['decode_generic_us'] / m['decode_us']:.0f}x |")
    plan = next(m for m in res["messages"] if m["type"] == "NeighbourPlan")
    lines += ["", f"A companion of a 100-aircraft swarm decodes 99 plans per outer step: "
              f"{99 * plan['decode_us'] / 1e3:.2f} ms of CPU (generic: "
              f"{99 * plan['decode_generic_us'] / 1e3:.1f} ms)."]
    return "\n".join(lines)
