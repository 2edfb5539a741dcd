"""Hypothesis strategies for fuzzing the MAVLink decoders: valid frames of any message with any
field values (NaN, infinities, extremes), raw garbage, and valid frames buried in garbage.

The fuzz tests build frames with pymavlink here, the way a peer on the wire would, and feed the
bytes to our decoders; no mock stands between them.
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from hypothesis import HealthCheck, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import development as dialect

EXAMPLES = int(os.environ.get("FUZZ_EXAMPLES", "100"))
"""Examples per fuzz test: small in CI (tests/fuzz stays under 40 s); raise it for a long run."""

FUZZ = settings(max_examples=EXAMPLES, deadline=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])

SPECIAL_F32 = [math.nan, math.inf, -math.inf, 0.0, -0.0, 1e-45, 3.4028235e38, -3.4028235e38,
               1e9, -1e9, 2.0**31, -(2.0**31), 65535.0, 1.0, -1.0]
_INT_RANGE = {
    "int8_t": (-(2**7), 2**7 - 1), "uint8_t": (0, 2**8 - 1),
    "int16_t": (-(2**15), 2**15 - 1), "uint16_t": (0, 2**16 - 1),
    "int32_t": (-(2**31), 2**31 - 1), "uint32_t": (0, 2**32 - 1),
    "int64_t": (-(2**63), 2**63 - 1), "uint64_t": (0, 2**64 - 1),
    "uint8_t_mavlink_version": (0, 2**8 - 1),
}

f32 = st.one_of(st.sampled_from(SPECIAL_F32), st.floats(width=32))
f64 = st.one_of(st.sampled_from(SPECIAL_F32), st.floats())


def scalar(ftype: str) -> st.SearchStrategy[Any]:
    if ftype == "float":
        return f32
    if ftype == "double":
        return f64
    lo, hi = _INT_RANGE[ftype]
    return st.one_of(st.sampled_from(sorted({lo, hi, 0, 1, lo + 1, hi - 1})),
                     st.integers(lo, hi))


def message_class(name: str) -> Any:
    return getattr(dialect, f"MAVLink_{name.lower()}_message")


def message(name: str, overrides: Mapping[str, st.SearchStrategy[Any]] | None = None
            ) -> st.SearchStrategy[Any]:
    """A pymavlink message ``name`` with every field drawn from its type's whole range."""
    cls = message_class(name)
    overrides = overrides or {}
    fields = []
    for fname, ftype in zip(cls.fieldnames, cls.fieldtypes, strict=True):
        n = cls.array_lengths[cls.ordered_fieldnames.index(fname)]
        if fname in overrides:
            s = overrides[fname]
        elif ftype == "char":
            s = st.binary(max_size=n or 1)
        elif n:
            s = st.lists(scalar(ftype), min_size=n, max_size=n)
        else:
            s = scalar(ftype)
        fields.append(s)
    return st.tuples(*fields).map(lambda vals: cls(*vals))


@dataclass(frozen=True)
class Sender:
    """Who a frame claims to come from, and how it is framed."""

    sysid: int
    compid: int
    seq: int
    mavlink1: bool
    signed: bool


senders = st.builds(Sender, st.integers(0, 255), st.integers(0, 255), st.integers(0, 255),
                    st.booleans(), st.booleans())


def pack(msg: Any, sender: Sender) -> bytes:
    """Frame ``msg`` as ``sender`` (MAVLink 1 where the id fits, signed MAVLink 2 else if asked)."""
    mav = dialect.MAVLink(None, srcSystem=sender.sysid, srcComponent=sender.compid)
    mav.seq = sender.seq
    v1 = sender.mavlink1 and type(msg).id < 256  # the class's id: some messages have an "id" field
    if sender.signed and not v1:
        mav.signing.secret_key = bytes(range(32))
        mav.signing.sign_outgoing = True
        mav.signing.timestamp = 1
    return bytes(msg.pack(mav, force_mavlink1=v1))


def frames_of(msgs: st.SearchStrategy[Any], max_size: int = 6) -> st.SearchStrategy[list[bytes]]:
    return st.lists(st.tuples(msgs, senders).map(lambda ms: pack(*ms)), max_size=max_size)


# Garbage that is hard on a framer: start bytes announcing long frames, truncated real frames.
_magic_heavy = st.lists(st.sampled_from([0xFD, 0xFE, 0x00, 0xFF, 0x01, 0x09]), max_size=40
                        ).map(bytes)
garbage = st.one_of(st.binary(max_size=300), _magic_heavy,
                    st.binary(max_size=40).map(lambda b: b"\xfd" + b))


def truncated(frame: bytes) -> st.SearchStrategy[bytes]:
    """A prefix of ``frame`` that fails its CRC.

    A signed frame cut inside its 13-byte signature still passes the CRC (which does not cover
    the signature) and, on a link without a signing key, swallows the next frame's first bytes
    as its signature: found by this fuzzing, unavoidable without the key, and documented in
    docs/reliability.md. Such cuts are left out here.
    """
    end = len(frame) - 13 if frame[0] == 0xFD and frame[2] & 0x01 else len(frame)
    return st.integers(1, max(1, end - 1)).map(lambda n: frame[:n])


@st.composite
def buried(draw: st.DrawFn, valid: st.SearchStrategy[list[bytes]]
           ) -> tuple[bytes, list[bytes]]:
    """(stream, the valid frames in it, in order): garbage before, between and after."""
    frames = draw(valid)
    parts: list[bytes] = [draw(garbage)]
    for f in frames:
        if draw(st.booleans()):
            parts.append(draw(truncated(f)))  # a cut-off copy before the real one
        parts.append(f)
        parts.append(draw(garbage))
    return b"".join(parts), frames


def is_subsequence(want: Sequence[bytes], got: Sequence[bytes]) -> bool:
    """Every frame of ``want`` appears in ``got`` in order (garbage may hold extra valid-looking
    frames by chance: those are allowed)."""
    it = iter(got)
    return all(any(g == w for g in it) for w in want)


def chunks(data: bytes, cuts: Sequence[int]) -> list[bytes]:
    """``data`` split at the (sorted, deduplicated) positions ``cuts``."""
    pos = sorted({c % (len(data) + 1) for c in cuts})
    out, last = [], 0
    for p in pos:
        out.append(data[last:p])
        last = p
    out.append(data[last:])
    return out
