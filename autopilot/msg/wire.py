"""JSON wire form of the message dataclasses, for Zenoh payloads and MCAP JSON channels.

JSON, not a binary layout, because a human with ``z_sub`` or Foxglove can read it. Decoding is
strict: a payload that is not a well-formed message of the expected type, or that holds a
non-finite number, raises :class:`WireError` naming the field, and the caller counts and drops
it. What is valid, and the error's text, is defined once, by :func:`decode_reference` (the
stdlib's parser and the type-walking :func:`_build`).

The cost does matter: every companion decodes each neighbour's plan every outer step, N - 1 of
them, and the recorder all of them. So :func:`encode`, :func:`decode` and :func:`as_dict` run
functions generated once per message type (as :mod:`dataclasses` generates ``__init__``) with
orjson as parser and writer; the generic path cost 120 us per plan decoded, the compiled one
4 us (``bench/bench_wire.py``, docs/zenoh.md "Wire codec").
"""

from __future__ import annotations

import dataclasses
import json
import math
import sys
import types
import typing
from collections.abc import Callable
from typing import Any, TypeVar, get_args, get_origin, get_type_hints

from autopilot.errors import AeroswarmError

T = TypeVar("T")


class WireError(AeroswarmError):
    """A payload is not a valid message; the text names the type, the field and the value."""


try:  # a C JSON library ~5x faster than the stdlib's both ways; the stdlib is the reference
    import orjson
except ImportError:  # pragma: no cover - a declared dependency; the stdlib still works
    orjson = None  # type: ignore[assignment]

_dumps = json.JSONEncoder(separators=(",", ":"), allow_nan=False, check_circular=False).encode
"""``json.dumps(..., separators=(",", ":"), allow_nan=False)`` without building an encoder per
call; the messages are trees of tuples, so the circular-reference check has nothing to find."""


def encode(msg: Any) -> bytes:
    """A message dataclass as compact UTF-8 JSON with a ``_type`` tag.

    The JSON of ``dataclasses.asdict(msg) | {"_type": name}`` (fields in declaration order), made
    by a function compiled once per type (:func:`_encoder`). A non-finite float raises
    ``ValueError``, as ``json.dumps(..., allow_nan=False)`` does.
    """
    enc = _ENCODERS.get(type(msg))
    if enc is None:
        enc = _ENCODERS[type(msg)] = _encoder(type(msg))
    return enc(msg)


def as_dict(msg: Any) -> dict[str, Any]:
    """``dataclasses.asdict(msg)`` for a message, compiled once per type like :func:`encode`.

    Equal to asdict's, but the field values (tuples of numbers, strings: immutable) are shared
    with ``msg`` rather than deep-copied, and it costs a dict display instead of asdict's
    recursion (the recorder turns every plan and status it decodes into one).
    """
    fn = _AS_DICT.get(type(msg))
    if fn is None:
        fn = _AS_DICT[type(msg)] = _as_dict(type(msg))
    return fn(msg)


def decode(cls: type[T], data: bytes) -> T:
    """Rebuild a ``cls`` from :func:`encode`'s bytes, checking every field's type and finiteness.

    The answer, or the :class:`WireError`, is :func:`decode_reference`'s; a decoder compiled
    once per type (:func:`_decoder`) finds it faster for payloads it can vouch for and hands
    everything else (every bad payload among them) to :func:`decode_reference`.
    """
    if cls in _DECODERS:
        fast = _DECODERS[cls]
    else:
        fast = _DECODERS[cls] = _decoder(cls)
    if fast is not None:
        try:
            body = _loads(data)
        except (ValueError, RecursionError):
            pass  # decode_reference parses it again and names the error
        else:
            if type(body) is dict and body.get("_type", cls.__name__) == cls.__name__:
                try:
                    return typing.cast(T, fast(body))
                except _Fallback:
                    pass  # decode_reference says what is wrong, or takes what fast() does not
    return decode_reference(cls, data)


def decode_reference(cls: type[T], data: bytes) -> T:
    """:func:`decode` as the generic, slow code says it: the stdlib's parse, then :func:`_build`."""
    try:
        body = json.loads(data)
    except (ValueError, UnicodeDecodeError, RecursionError) as exc:
        # RecursionError: nesting deeper than the parser recurses (found by fuzzing)
        raise WireError(f"{cls.__name__}: payload is not JSON ({type(exc).__name__}: "
                        f"{str(exc)[:80]})") from None
    if not isinstance(body, dict):
        raise WireError(f"{cls.__name__}: payload is {type(body).__name__}, not an object")
    tag = body.pop("_type", cls.__name__)
    if tag != cls.__name__:
        raise WireError(f"{cls.__name__}: payload is a {tag!r}")
    return typing.cast(T, _build(cls, body, cls.__name__))


def _build(cls: Any, value: Any, where: str) -> Any:
    if dataclasses.is_dataclass(cls):
        if not isinstance(value, dict):
            raise WireError(f"{where}: want an object, got {value!r}")
        hints = get_type_hints(cls)
        kwargs = {}
        for f in dataclasses.fields(cls):
            if f.name in value:
                kwargs[f.name] = _build(hints[f.name], value[f.name], f"{where}.{f.name}")
            elif f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
                raise WireError(f"{where}: missing field {f.name!r}")
        return cls(**kwargs)  # type: ignore[operator]
    origin = get_origin(cls)
    if origin is typing.Literal:
        if value not in get_args(cls):
            raise WireError(f"{where}: {value!r} is not one of {get_args(cls)}")
        return value
    if origin in (typing.Union, types.UnionType):
        errors = []
        for arg in get_args(cls):
            try:
                return _build(arg, value, where)
            except WireError as exc:
                errors.append(str(exc))
        raise WireError(f"{where}: {value!r} fits none of {get_args(cls)}")
    if origin is tuple:
        args = get_args(cls)
        if not isinstance(value, list):
            raise WireError(f"{where}: want a list, got {value!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_build(args[0], v, f"{where}[{i}]") for i, v in enumerate(value))
        if len(args) != len(value):
            raise WireError(f"{where}: want {len(args)} items, got {len(value)}")
        return tuple(_build(a, v, f"{where}[{i}]")
                     for i, (a, v) in enumerate(zip(args, value, strict=True)))
    if cls is type(None):
        if value is not None:
            raise WireError(f"{where}: want null, got {value!r}")
        return None
    if cls is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise WireError(f"{where}: want a number, got {value!r}")
        try:
            value = float(value)
        except OverflowError:  # an integer beyond any float (found by fuzzing)
            raise WireError(f"{where}: {value!r} is out of range") from None
        if not math.isfinite(value):
            raise WireError(f"{where}: {value!r} is not finite")
        return value
    if cls is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise WireError(f"{where}: want an integer, got {value!r}")
        return value
    if cls is bool:
        if not isinstance(value, bool):
            raise WireError(f"{where}: want true/false, got {value!r}")
        return value
    if cls is str:
        if not isinstance(value, str):
            raise WireError(f"{where}: want a string, got {value!r}")
        return value
    raise WireError(f"{where}: cannot decode type {cls!r}")


# -- compiled per-type codecs ------------------------------------------------------------------
# decode() and encode() above stay the reference: _build is the one place that says what a valid
# payload is and what the error names. The functions below are generated once per message type
# (as dataclasses generates __init__) and only speed up the common case: a compiled decoder
# either returns exactly what _build would return or raises _Fallback, and decode() then runs
# _build on the same body, which accepts it or raises the WireError naming the field. So the
# compiled code never has to produce an error message, and it cannot make decoding less strict
# than _build as long as whatever it accepts, _build accepts with the same result
# (tests/unit/test_wire.py checks that on every mutation of every message type).

_ENCODERS: dict[type, Callable[[Any], bytes]] = {}
_AS_DICT: dict[type, Callable[[Any], dict[str, Any]]] = {}
_DECODERS: dict[type, Callable[[dict[str, Any]], Any] | None] = {}
_SOURCES: dict[type, str] = {}
"""The generated source of each compiled decoder, for reading and debugging."""

_MISSING = object()
_INT_TO_FLOAT = 2**1023
"""Below this magnitude ``float(int)`` cannot overflow (larger ones go to _build)."""
_MAX_DEPTH = 16

_loads: Callable[[bytes], Any] = json.loads if orjson is None else orjson.loads
"""The fast path's parser. orjson reads what the stdlib reads, except that it refuses NaN and
Infinity literals, lone surrogates, a BOM and non-UTF-8 text, and turns integers beyond 64 bits
into floats; each of those either fails here or fails the compiled decoder's type checks, so
decode_reference reparses it with the stdlib and gives the stdlib's answer."""


class _Fallback(Exception):  # noqa: N818 - a signal inside this module, not an error
    """A compiled decoder met something it does not vouch for: let :func:`_build` decide."""


class _Unsupported(Exception):  # noqa: N818
    """A type the compiler does not handle: that message type always decodes with _build."""


def _encoder(cls: type) -> Callable[[Any], bytes]:
    """``lambda m: dumps({"f1": m.f1, ..., "_type": name})`` for ``cls``.

    The dict is built straight from the attributes instead of by :func:`dataclasses.asdict`'s
    recursive deep copy; types with a dataclass inside a field (Formation, the obstacle list:
    rare ground commands) keep asdict. orjson writes it when it can: it writes NaN as null, so
    output holding a null goes through the stdlib encoder, which raises on a NaN (and writes a
    real None or a "null" inside a string as it always did); what orjson refuses (integers
    beyond 64 bits, numpy scalars) goes there too. orjson's bytes differ from the stdlib's only
    in spelling, never in the JSON value: non-ASCII characters unescaped (UTF-8) and exponents
    written ``1e-7``/``0.00005`` rather than ``1e-07``/``5e-05``.
    """
    name = cls.__name__

    def generic(msg: Any) -> bytes:
        body = dataclasses.asdict(msg)
        body["_type"] = name
        return _dumps(body).encode()

    names = _flat_fields(cls)
    if names is None:
        return generic
    items = [f"{n!r}: m.{n}" for n in names] + [f"'_type': {name!r}"]
    src = f"def encode(m):\n    d = {{{', '.join(items)}}}\n"
    if orjson is not None:
        src += ("    try:\n        out = _odumps(d)\n    except TypeError:\n"
                "        return _dumps(d).encode()\n"
                "    return _dumps(d).encode() if b'null' in out else out\n")
    else:
        src += "    return _dumps(d).encode()\n"
    ns: dict[str, Any] = {"_dumps": _dumps, "_odumps": orjson and orjson.dumps}
    exec(compile(src, f"<wire encoder {cls.__qualname__}>", "exec"), ns)
    return typing.cast(Callable[[Any], bytes], ns["encode"])


def _as_dict(cls: type) -> Callable[[Any], dict[str, Any]]:
    """``lambda m: {"f1": m.f1, ...}`` for ``cls``, or asdict for nested ones (see _encoder)."""
    names = _flat_fields(cls)
    if names is None:
        return dataclasses.asdict
    src = f"def as_dict(m):\n    return {{{', '.join(f'{n!r}: m.{n}' for n in names)}}}\n"
    ns: dict[str, Any] = {}
    exec(compile(src, f"<wire as_dict {cls.__qualname__}>", "exec"), ns)
    return typing.cast(Callable[[Any], dict[str, Any]], ns["as_dict"])


def _flat_fields(cls: type) -> list[str] | None:
    """The field names of a dataclass none of whose fields can hold a dataclass, else None."""
    try:
        hints = get_type_hints(cls)
        fields = dataclasses.fields(cls)
    except (TypeError, NameError):
        return None  # not a dataclass (asdict raises the TypeError) or unresolvable hints
    if any(_holds_dataclass(hints.get(f.name, Any)) for f in fields):
        return None
    return [f.name for f in fields]


def _holds_dataclass(tp: Any) -> bool:
    if dataclasses.is_dataclass(tp) or tp is Any:
        return True
    return any(_holds_dataclass(a) for a in get_args(tp) if a is not Ellipsis)


def _decoder(cls: type) -> Callable[[dict[str, Any]], Any] | None:
    """Compile ``cls``'s decoder, or None when some field's type is not one the compiler knows."""
    gen = _DecoderSource()
    try:
        out = gen.value(cls, "body", 1, 0)
    except (_Unsupported, TypeError, NameError):
        return None
    src = "def decode(body):\n" + "\n".join(gen.lines) + f"\n    return {out}\n"
    exec(compile(src, f"<wire decoder {cls.__qualname__}>", "exec"), gen.ns)
    _SOURCES[cls] = src
    return typing.cast(Callable[[dict[str, Any]], Any], gen.ns["decode"])


class _DecoderSource:
    """Writes the statements that check one JSON value against a type and convert it.

    ``value`` emits lines that either leave the converted value in a returned expression or
    ``raise _Fallback``; the value's variable is owned by the generated code, so it may be
    rebound (an int turned into a float).
    """

    def __init__(self) -> None:
        self.lines: list[str] = []
        self.ns: dict[str, Any] = {"_Fallback": _Fallback, "_MISSING": _MISSING}
        self._n = 0

    def _new(self, prefix: str) -> str:
        self._n += 1
        return f"{prefix}{self._n}"

    def _bind(self, prefix: str, obj: Any) -> str:
        name = self._new(f"_{prefix}")
        self.ns[name] = obj
        return name

    def _emit(self, indent: int, line: str) -> None:
        self.lines.append("    " * indent + line)

    def value(self, tp: Any, v: str, ind: int, depth: int) -> str:
        if depth > _MAX_DEPTH:
            raise _Unsupported(tp)
        e = self._emit
        if dataclasses.is_dataclass(tp) and isinstance(tp, type):
            return self._dataclass(tp, v, ind, depth)
        origin, args = get_origin(tp), get_args(tp)
        if tp is float:
            # finite: NaN fails both comparisons, +-inf one; an int becomes a float as in _build
            self.ns.update(_FMAX=sys.float_info.max, _IMAX=_INT_TO_FLOAT)
            e(ind, f"if type({v}) is float:")
            e(ind + 1, f"if not -_FMAX <= {v} <= _FMAX: raise _Fallback")
            e(ind, f"elif type({v}) is int and -_IMAX < {v} < _IMAX: {v} = float({v})")
            e(ind, "else: raise _Fallback")
            return v
        if tp in (int, bool, str):  # exact types: JSON makes no subclasses, and bool is no int
            e(ind, f"if type({v}) is not {tp.__name__}: raise _Fallback")
            return v
        if tp is type(None):
            e(ind, f"if {v} is not None: raise _Fallback")
            return "None"
        if origin is typing.Literal and args and all(type(a) is str for a in args):
            lit = self._bind("lit", frozenset(args))
            e(ind, f"if type({v}) is not str or {v} not in {lit}: raise _Fallback")
            return v
        if origin in (typing.Union, types.UnionType) and len(args) == 2 and type(None) in args:
            # X | None: the two never both accept a value, so _build's try-in-order is moot
            (inner,) = [a for a in args if a is not type(None)]
            r = self._new("r")
            e(ind, f"if {v} is None: {r} = None")
            e(ind, "else:")
            e(ind + 1, f"{r} = {self.value(inner, v, ind + 1, depth + 1)}")
            return r
        if origin is tuple and len(args) == 2 and args[1] is Ellipsis:
            r, item = self._new("t"), self._new("i")
            e(ind, f"if type({v}) is not list: raise _Fallback")
            e(ind, f"{r} = []")
            e(ind, f"for {item} in {v}:")
            e(ind + 1, f"{r}.append({self.value(args[0], item, ind + 1, depth + 1)})")
            return f"tuple({r})"
        if origin is tuple and args and Ellipsis not in args:
            items = [self._new("a") for _ in args]
            e(ind, f"if type({v}) is not list or len({v}) != {len(args)}: raise _Fallback")
            e(ind, f"{', '.join(items)}, = {v}")
            outs = [self.value(a, i, ind, depth + 1) for a, i in zip(args, items, strict=True)]
            return f"({', '.join(outs)},)"
        raise _Unsupported(tp)

    def _dataclass(self, cls: type, v: str, ind: int, depth: int) -> str:
        e = self._emit
        hints = get_type_hints(cls)
        e(ind, f"if type({v}) is not dict: raise _Fallback")
        kwargs = []
        for f in dataclasses.fields(cls):
            if not f.init or f.name == "_type":  # decode_reference pops "_type" before _build
                raise _Unsupported(cls)
            fv = self._new("v")
            e(ind, f"{fv} = {v}.get({f.name!r}, _MISSING)")
            if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
                e(ind, f"if {fv} is _MISSING: raise _Fallback")
                kwargs.append(f"{f.name}={self.value(hints[f.name], fv, ind, depth + 1)}")
                continue
            # a field left out gets its default, as _build leaves it to __init__
            r = self._new("r")
            if f.default is not dataclasses.MISSING:
                e(ind, f"if {fv} is _MISSING: {r} = {self._bind('default', f.default)}")
            else:
                e(ind, f"if {fv} is _MISSING: {r} = {self._bind('factory', f.default_factory)}()")
            e(ind, "else:")
            e(ind + 1, f"{r} = {self.value(hints[f.name], fv, ind + 1, depth + 1)}")
            kwargs.append(f"{f.name}={r}")
        o = self._new("o")
        # the class's own __init__ (and __post_init__, if any) runs, as in _build
        e(ind, f"{o} = {self._bind('cls', cls)}({', '.join(kwargs)})")
        return o
