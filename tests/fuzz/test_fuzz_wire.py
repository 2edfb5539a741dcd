"""Fuzz the JSON wire decode of Zenoh payloads (autopilot/msg/wire.py).

Every type that arrives over Zenoh (plans and DMPC status between aircraft, the ground's goal,
formation and obstacle commands) is decoded from random bytes, from arbitrary JSON, and from a
valid message with one field replaced by anything JSON can say. Properties: decode either
returns a message of the right type or raises ``WireError`` (which every caller counts and
drops), nothing else; and what it returns is finite, so it encodes again (``allow_nan=False``)
and decodes to the same message.
"""

from __future__ import annotations

import json
import math

import pytest
from hypothesis import example, given
from hypothesis import strategies as st

from autopilot.companion import _Goal, _Obstacles
from autopilot.msg import wire
from autopilot.msg.dmpc import DmpcStatus, Formation, FormationSlot, NeighbourPlan, Obstacle
from tests.fuzz import frames as F

PLAN = NeighbourPlan(3, 12.5, (100.0, -20.0), (25.0, 1.0), (700.0, -10.0), 31.5, (30.0, 0.0),
                     12.0, 1.6)
SAMPLES = {
    NeighbourPlan: PLAN,
    DmpcStatus: DmpcStatus(1, 2.0, (0.0, 0.0), (1.0, 0.0), (5.0, 0.0), (6.0, 0.0),
                           ((1.0, 0.0), (2.0, 0.0)), (0.1, 0.0), 1.0, 2.5, "ok", "ok", 0.01,
                           0.02, 0.05, 0, 2, 0, 3.5),
    _Goal: _Goal((1500.0, 200.0)),
    Formation: Formation(0, (FormationSlot(1, 60.0, 135.0), FormationSlot(2, 60.0, -135.0))),
    _Obstacles: _Obstacles((Obstacle(1, (500.0, 0.0), 40.0),
                            Obstacle(2, (900.0, 50.0), 30.0, 0.0, (1.0, 0.0),
                                     ((900.0, 50.0), (950.0, 50.0)), 5.0, True))),
}
TYPES = list(SAMPLES)

json_scalars = st.one_of(
    st.none(), st.booleans(), st.floats(), st.integers(),
    st.sampled_from([10**400, -(10**400), 2**63, 1e308, -1e308, 5e-324]), st.text(max_size=8))
json_values = st.recursive(json_scalars, lambda c: st.one_of(
    st.lists(c, max_size=4), st.dictionaries(st.text(max_size=6), c, max_size=4)),
    max_leaves=12)


def _sample(cls: type) -> object:
    return SAMPLES[cls]


def check(cls: type, data: bytes) -> None:
    try:
        msg: object = wire.decode(cls, data)
    except wire.WireError:
        return
    assert isinstance(msg, cls)
    again = wire.encode(msg)  # raises on a non-finite number
    assert wire.decode(cls, again) == msg


@pytest.mark.parametrize("cls", TYPES, ids=lambda c: c.__name__)
def test_the_samples_round_trip(cls):
    msg = _sample(cls)
    assert wire.decode(cls, wire.encode(msg)) == msg


@given(st.sampled_from(TYPES), st.binary(max_size=400))
@example(NeighbourPlan, b"[" * 100_000)  # nesting deeper than the JSON parser recurses
@example(NeighbourPlan, b'{"uav_id": 1, "time_s": 1' + b"0" * 5000 + b"}")  # a 5000-digit int
@example(NeighbourPlan, b"\xff\xfe\x00")
@F.FUZZ
def test_random_bytes(cls, data: bytes):
    check(cls, data)


@given(st.sampled_from(TYPES), json_values)
@F.FUZZ
def test_any_json(cls, value):
    check(cls, json.dumps(value).encode())


@st.composite
def mutated(draw: st.DrawFn) -> tuple[type, bytes]:
    """A valid message of a random type with one field (at any depth) replaced or removed."""
    cls = draw(st.sampled_from(TYPES))
    body = json.loads(wire.encode(_sample(cls)))
    node = body
    while True:  # walk down a random path
        keys = list(node) if isinstance(node, dict) else list(range(len(node)))
        if not keys:
            break
        k = draw(st.sampled_from(keys))
        child = node[k]
        if isinstance(child, dict | list) and child and draw(st.booleans()):
            node = child
            continue
        action = draw(st.sampled_from(["replace", "replace", "delete"]))
        if action == "delete" and isinstance(node, dict):
            del node[k]
        else:
            node[k] = draw(json_values)
        break
    return cls, json.dumps(body).encode()


@given(mutated())
@example((NeighbourPlan, json.dumps({**json.loads(wire.encode(PLAN)),
                                     "time_s": 10**400}).encode()))
@example((NeighbourPlan, json.dumps({**json.loads(wire.encode(PLAN)),
                                     "uav_id": 10**400}).encode()))
@F.FUZZ
def test_one_field_replaced(case):
    check(*case)


def test_non_finite_numbers_are_refused_not_passed_on():
    body = json.loads(wire.encode(PLAN))
    for bad in (math.nan, math.inf, -math.inf):
        data = json.dumps({**body, "delta_m": bad}).encode()
        with pytest.raises(wire.WireError, match="delta_m"):
            wire.decode(NeighbourPlan, data)
