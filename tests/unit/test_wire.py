"""The compiled wire codec (autopilot/msg/wire.py) against the generic reference it speeds up.

``wire.decode`` must give what ``wire.decode_reference`` (the stdlib's parse and the generic
``_build``) gives, the same message or a WireError with the same text, for every payload; and
``wire.encode`` must write the JSON value the old ``json.dumps(dataclasses.asdict(...))`` wrote,
so that recordings and other processes read it as before. The fuzz tests (tests/fuzz) check
decode's own properties; these check the equivalence and the paths the compiled code takes.
"""

from __future__ import annotations

import dataclasses
import json
import math
import subprocess
import sys

import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from autopilot.msg import wire
from autopilot.msg.dmpc import DmpcStatus, NeighbourPlan
from tests.fuzz.test_fuzz_wire import PLAN, SAMPLES, TYPES, json_values, mutated

STATUS = SAMPLES[DmpcStatus]
EQUIV = settings(max_examples=150, deadline=None)


def old_encode(msg: object) -> bytes:
    """What wire.encode wrote before it was compiled (and what older MCAP files hold)."""
    body = dataclasses.asdict(msg)  # type: ignore[call-overload]
    body["_type"] = type(msg).__name__
    return json.dumps(body, separators=(",", ":"), allow_nan=False).encode()


def outcome(fn, cls: type, data: bytes) -> tuple[str, object]:
    try:
        return "ok", fn(cls, data)
    except wire.WireError as exc:
        return "error", str(exc)


def same_as_reference(cls: type, data: bytes) -> None:
    got = outcome(wire.decode, cls, data)
    want = outcome(wire.decode_reference, cls, data)
    assert got == want
    if got[0] == "ok":  # equal and of the same types (an int field stays an int, a float a float)
        assert [type(getattr(got[1], f.name)) for f in dataclasses.fields(cls)] == \
               [type(getattr(want[1], f.name)) for f in dataclasses.fields(cls)]


@pytest.mark.parametrize("cls", TYPES, ids=lambda c: c.__name__)
def test_every_message_type_has_a_compiled_decoder_that_round_trips(cls):
    msg = SAMPLES[cls]
    assert wire.decode(cls, wire.encode(msg)) == msg
    assert wire._DECODERS[cls] is not None, "fell back to the generic decoder for every payload"
    assert wire.decode(cls, old_encode(msg)) == msg  # bytes written by the old encoder


@pytest.mark.parametrize("cls", TYPES, ids=lambda c: c.__name__)
def test_encode_writes_the_json_value_the_old_encoder_wrote(cls):
    msg = SAMPLES[cls]
    assert json.loads(wire.encode(msg)) == json.loads(old_encode(msg))
    assert list(json.loads(wire.encode(msg))) == list(json.loads(old_encode(msg)))  # key order


@pytest.mark.parametrize("cls", TYPES, ids=lambda c: c.__name__)
def test_as_dict_is_asdict(cls):
    msg = SAMPLES[cls]
    assert wire.as_dict(msg) == dataclasses.asdict(msg)
    assert list(wire.as_dict(msg)) == list(dataclasses.asdict(msg))
    assert wire.as_dict(msg) is not wire.as_dict(msg)  # a fresh dict each call: callers mutate


finite = st.floats(allow_nan=False, allow_infinity=False)


@given(st.integers(-(2**70), 2**70), finite, finite, finite, st.text(max_size=6))
@example(2**64, 1e-7, 5e-324, 1.7976931348623157e308, "é\u2028\"\\")
@EQUIV
def test_encode_matches_the_old_encoder_on_any_values(uav, x, y, t, text):
    plan = dataclasses.replace(PLAN, uav_id=uav, time_s=t, position_ne_m=(x, y))
    assert json.loads(wire.encode(plan)) == json.loads(old_encode(plan))
    assert wire.decode(NeighbourPlan, wire.encode(plan)) == plan
    status = dataclasses.replace(STATUS, mpc_status=text, waypoint_solve_s=x)
    assert json.loads(wire.encode(status)) == json.loads(old_encode(status))


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_encode_still_refuses_a_non_finite_number(bad):
    with pytest.raises(ValueError, match="JSON compliant"):
        wire.encode(dataclasses.replace(PLAN, delta_m=bad))
    with pytest.raises(ValueError, match="JSON compliant"):
        wire.encode(dataclasses.replace(STATUS, planned_ne_m=((0.0, 0.0), (bad, 1.0))))


def test_a_null_inside_a_string_is_written_as_before():
    status = dataclasses.replace(STATUS, mpc_status="null")
    assert wire.encode(status) == old_encode(status)  # the stdlib wrote this one
    assert wire.decode(DmpcStatus, wire.encode(status)) == status


@given(mutated())
@example((NeighbourPlan, json.dumps({**json.loads(wire.encode(PLAN)), "uav_id": 10**30}).encode()))
@example((NeighbourPlan, json.dumps({**json.loads(wire.encode(PLAN)), "time_s": 12}).encode()))
@example((NeighbourPlan, json.dumps({**json.loads(wire.encode(PLAN)), "time_s": 10**30}).encode()))
@example((NeighbourPlan, json.dumps({**json.loads(wire.encode(PLAN)), "time_s": 2**1023}).encode()))
@example((NeighbourPlan, json.dumps({**json.loads(wire.encode(PLAN)), "time_s": 10**400}).encode()))
@example((NeighbourPlan, json.dumps({**json.loads(wire.encode(PLAN)), "delta_m": True}).encode()))
@example((NeighbourPlan, wire.encode(PLAN).replace(b"NeighbourPlan", b"Obstacle")))
@example((NeighbourPlan, wire.encode(PLAN).replace(b"12.0", b"NaN")))
@example((NeighbourPlan, wire.encode(PLAN).replace(b"12.0", b"1e400")))
@example((DmpcStatus, wire.encode(STATUS).replace(b'"ok"', b'"\\ud800"', 1)))
@EQUIV
def test_decode_agrees_with_the_reference_on_any_one_field_change(case):
    same_as_reference(*case)


@given(st.sampled_from(TYPES), json_values)
@EQUIV
def test_decode_agrees_with_the_reference_on_any_json(cls, value):
    same_as_reference(cls, json.dumps(value).encode())


@pytest.mark.parametrize("data", [
    b"\xef\xbb\xbf" + wire.encode(PLAN),  # a UTF-8 BOM: orjson refuses it, the stdlib reads it
    wire.encode(PLAN).decode().encode("utf-16"),
    b" \n" + wire.encode(PLAN) + b"\t",
    b"", b"[]", b"null", b"{", b"\xff",
], ids=["bom", "utf16", "whitespace", "empty", "list", "null", "truncated", "not-utf8"])
def test_decode_agrees_with_the_reference_on_odd_bytes(data):
    same_as_reference(NeighbourPlan, data)


def test_integers_where_floats_are_due_decode_as_floats():
    body = {**json.loads(wire.encode(PLAN)), "time_s": 12, "position_ne_m": [100, -20]}
    plan = wire.decode(NeighbourPlan, json.dumps(body).encode())
    assert plan == dataclasses.replace(PLAN, time_s=12.0, position_ne_m=(100.0, -20.0))
    assert type(plan.time_s) is float and type(plan.position_ne_m[0]) is float


def test_errors_still_name_the_field_and_value():
    body = json.loads(wire.encode(STATUS))
    body["planned_ne_m"][1][1] = "east"
    with pytest.raises(wire.WireError, match=r"DmpcStatus\.planned_ne_m\[1\]\[1\]: want a "
                                             r"number, got 'east'"):
        wire.decode(DmpcStatus, json.dumps(body).encode())
    body = {k: v for k, v in json.loads(wire.encode(PLAN)).items() if k != "radius_m"}
    with pytest.raises(wire.WireError, match="missing field 'radius_m'"):
        wire.decode(NeighbourPlan, json.dumps(body).encode())


def test_a_left_out_field_with_a_default_gets_it():
    obstacles = SAMPLES[TYPES[-1]]
    body = json.loads(wire.encode(obstacles))
    for o in body["obstacles"]:
        del o["track_loop"], o["velocity_ne_m_s"]
    got = wire.decode(type(obstacles), json.dumps(body).encode())
    assert got == wire.decode_reference(type(obstacles), json.dumps(body).encode())
    assert got.obstacles[1].track_loop is False and got.obstacles[1].velocity_ne_m_s == (0.0, 0.0)


def test_without_orjson_the_stdlib_does_both_ways():
    # A fresh interpreter where `import orjson` fails, as on a machine without the wheel.
    code = (
        "import sys; sys.modules['orjson'] = None\n"
        "import json\n"
        "from autopilot.msg import wire\n"
        "from autopilot.msg.dmpc import NeighbourPlan\n"
        "assert wire.orjson is None\n"
        "for line in sys.stdin:\n"
        "    data = line.strip().encode()\n"
        "    try:\n"
        "        print(wire.encode(wire.decode(NeighbourPlan, data)).decode())\n"
        "    except wire.WireError as e:\n"
        "        print(e)\n")
    payloads = [old_encode(PLAN), old_encode(PLAN).replace(b"12.0", b"NaN"),
                old_encode(PLAN).replace(b"12.0", b"12")]
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         input=b"\n".join(payloads).decode(), check=True, timeout=60)
    assert out.stdout.splitlines() == [
        old_encode(PLAN).decode(), "NeighbourPlan.delta_m: nan is not finite",
        old_encode(PLAN).decode()]  # the int 12 read as the float 12.0
