"""Foxglove's well-known message schemas as JSON Schema, and builders of their JSON messages.

Foxglove Studio recognises a channel by its schema *name* (``foxglove.LocationFix``...) and, for
the ``json`` message encoding, decodes the message with the fields documented at
https://docs.foxglove.dev/docs/visualization/message-schemas/ (LocationFix, FrameTransform,
SceneUpdate / SceneEntity / CylinderPrimitive, Log). The schemas below are written from those
field tables; times are ``{"sec", "nsec"}`` objects, quaternions ``{x, y, z, w}``.

Frames: Foxglove's 3D panel is right-handed z-up (ENU world, FLU body, as ROS REP 103). Our
vehicles are NED / FRD, so positions map (n, e, d) -> (x=e, y=n, z=-d) and attitudes are
conjugated by the NED->ENU and FRD->FLU rotations (:func:`ned_frd_to_enu_flu`).
"""

from __future__ import annotations

import dataclasses
import json
import math
import types
import typing
from collections.abc import Iterable, Sequence
from typing import Any, get_args, get_origin, get_type_hints

import orjson

Quat = tuple[float, float, float, float]
"""(w, x, y, z)."""

# -- JSON Schema pieces ------------------------------------------------------------------------
_NUM: dict[str, Any] = {"type": "number"}
_TIME: dict[str, Any] = {
    "type": "object", "title": "time",
    "properties": {"sec": {"type": "integer", "minimum": 0},
                   "nsec": {"type": "integer", "minimum": 0, "maximum": 999_999_999}},
}
_DURATION: dict[str, Any] = {
    "type": "object", "title": "duration",
    "properties": {"sec": {"type": "integer"},
                   "nsec": {"type": "integer", "minimum": 0, "maximum": 999_999_999}},
}
_VEC3: dict[str, Any] = {"type": "object", "title": "foxglove.Vector3",
                         "properties": {k: _NUM for k in ("x", "y", "z")}}
_QUAT: dict[str, Any] = {"type": "object", "title": "foxglove.Quaternion",
                         "properties": {k: _NUM for k in ("x", "y", "z", "w")}}
_POSE: dict[str, Any] = {"type": "object", "title": "foxglove.Pose",
                         "properties": {"position": _VEC3, "orientation": _QUAT}}
_COLOR: dict[str, Any] = {"type": "object", "title": "foxglove.Color",
                          "properties": {k: _NUM for k in ("r", "g", "b", "a")}}
_KV: dict[str, Any] = {"type": "object", "title": "foxglove.KeyValuePair",
                       "properties": {"key": {"type": "string"}, "value": {"type": "string"}}}
_POINT3: dict[str, Any] = {"type": "object", "title": "foxglove.Point3",
                           "properties": {k: _NUM for k in ("x", "y", "z")}}


def _arr(item: dict[str, Any]) -> dict[str, Any]:
    return {"type": "array", "items": item}


CYLINDER_PRIMITIVE: dict[str, Any] = {
    "type": "object", "title": "foxglove.CylinderPrimitive",
    "properties": {"pose": _POSE, "size": _VEC3, "bottom_scale": _NUM, "top_scale": _NUM,
                   "color": _COLOR},
}
SPHERE_PRIMITIVE: dict[str, Any] = {
    "type": "object", "title": "foxglove.SpherePrimitive",
    "properties": {"pose": _POSE, "size": _VEC3, "color": _COLOR},
}
LINE_PRIMITIVE: dict[str, Any] = {
    "type": "object", "title": "foxglove.LinePrimitive",
    "properties": {
        "type": {"type": "integer", "description": "0 LINE_STRIP, 1 LINE_LOOP, 2 LINE_LIST"},
        "pose": _POSE, "thickness": _NUM, "scale_invariant": {"type": "boolean"},
        "points": _arr(_POINT3), "color": _COLOR, "colors": _arr(_COLOR),
        "indices": _arr({"type": "integer"}),
    },
}
TEXT_PRIMITIVE: dict[str, Any] = {
    "type": "object", "title": "foxglove.TextPrimitive",
    "properties": {"pose": _POSE, "billboard": {"type": "boolean"}, "font_size": _NUM,
                   "scale_invariant": {"type": "boolean"}, "color": _COLOR,
                   "text": {"type": "string"}},
}
SCENE_ENTITY: dict[str, Any] = {
    "type": "object", "title": "foxglove.SceneEntity",
    "properties": {
        "timestamp": _TIME, "frame_id": {"type": "string"}, "id": {"type": "string"},
        "lifetime": _DURATION, "frame_locked": {"type": "boolean"}, "metadata": _arr(_KV),
        "arrows": _arr({"type": "object"}), "cubes": _arr({"type": "object"}),
        "spheres": _arr(SPHERE_PRIMITIVE), "cylinders": _arr(CYLINDER_PRIMITIVE),
        "lines": _arr(LINE_PRIMITIVE), "triangles": _arr({"type": "object"}),
        "texts": _arr(TEXT_PRIMITIVE), "models": _arr({"type": "object"}),
    },
}

SCHEMAS: dict[str, dict[str, Any]] = {
    "foxglove.LocationFix": {
        "title": "foxglove.LocationFix",
        "description": "A navigation satellite fix for any Global Navigation Satellite System",
        "type": "object",
        "properties": {
            "timestamp": _TIME, "frame_id": {"type": "string"},
            "latitude": _NUM, "longitude": _NUM, "altitude": _NUM,
            "position_covariance": {"type": "array", "items": _NUM, "minItems": 9,
                                    "maxItems": 9},
            "position_covariance_type": {
                "type": "integer",
                "description": "0 UNKNOWN, 1 APPROXIMATED, 2 DIAGONAL_KNOWN, 3 KNOWN"},
            "color": _COLOR, "metadata": _arr(_KV),
        },
    },
    "foxglove.FrameTransform": {
        "title": "foxglove.FrameTransform",
        "description": "A transform between two reference frames in 3D space",
        "type": "object",
        "properties": {"timestamp": _TIME, "parent_frame_id": {"type": "string"},
                       "child_frame_id": {"type": "string"}, "translation": _VEC3,
                       "rotation": _QUAT},
    },
    "foxglove.SceneUpdate": {
        "title": "foxglove.SceneUpdate",
        "description": "An update to the entities displayed in a 3D scene",
        "type": "object",
        "properties": {
            "deletions": _arr({
                "type": "object", "title": "foxglove.SceneEntityDeletion",
                "properties": {"timestamp": _TIME,
                               "type": {"type": "integer", "description": "0 MATCHING_ID, 1 ALL"},
                               "id": {"type": "string"}}}),
            "entities": _arr(SCENE_ENTITY),
        },
    },
    "foxglove.Log": {
        "title": "foxglove.Log",
        "description": "A log message",
        "type": "object",
        "properties": {
            "timestamp": _TIME,
            "level": {"type": "integer",
                      "description": "0 UNKNOWN, 1 DEBUG, 2 INFO, 3 WARNING, 4 ERROR, 5 FATAL"},
            "message": {"type": "string"}, "name": {"type": "string"},
            "file": {"type": "string"}, "line": {"type": "integer", "minimum": 0},
        },
    },
}


def schema_bytes(schema: dict[str, Any]) -> bytes:
    """A schema as the bytes of an MCAP Schema record (``encoding = "jsonschema"``)."""
    return json.dumps(schema, separators=(",", ":")).encode()


def object_schema(title: str, properties: dict[str, Any], description: str = "") -> dict[str, Any]:
    """A plain JSON object schema (for our own, non-Foxglove channels)."""
    return {"title": title, "description": description, "type": "object",
            "properties": properties}


def dataclass_schema(cls: type, title: str | None = None) -> dict[str, Any]:
    """A JSON Schema for the wire form of a message dataclass (:mod:`autopilot.msg.wire`)."""
    hints = get_type_hints(cls)
    props = {f.name: _type_schema(hints[f.name]) for f in dataclasses.fields(cls)}
    return object_schema(title or f"aeroswarm.{cls.__name__}", props, (cls.__doc__ or "").strip())


def _type_schema(t: Any) -> dict[str, Any]:
    origin = get_origin(t)
    if dataclasses.is_dataclass(t):
        return dataclass_schema(t)  # type: ignore[arg-type]
    if origin is tuple:
        args = get_args(t)
        if len(args) == 2 and args[1] is Ellipsis:
            return _arr(_type_schema(args[0]))
        return {"type": "array", "items": [_type_schema(a) for a in args]}
    if origin in (typing.Union, types.UnionType):
        return {"anyOf": [_type_schema(a) for a in get_args(t)]}
    if origin is typing.Literal:
        return {"enum": list(get_args(t))}
    if t is type(None):
        return {"type": "null"}
    if t is bool:
        return {"type": "boolean"}
    if t is int:
        return {"type": "integer"}
    if t is float:
        return {"type": ["number", "null"]}
    if t is str:
        return {"type": "string"}
    return {}


# -- builders -----------------------------------------------------------------------------------
def stamp(t_ns: int) -> dict[str, int]:
    """A Foxglove time from nanoseconds."""
    t_ns = max(0, int(t_ns))
    return {"sec": t_ns // 1_000_000_000, "nsec": t_ns % 1_000_000_000}


def dumps(obj: Any) -> bytes:
    """Compact JSON bytes of a message (non-finite numbers become null: JSON has no NaN, and
    Foxglove rejects it).

    orjson writes NaN and infinities as null itself, 3-5x faster than the stdlib's encoder and a
    walk for NaN: the recorder writes ~300 of these a simulated second per 5 aircraft.
    """
    return orjson.dumps(obj, option=orjson.OPT_NON_STR_KEYS | orjson.OPT_SERIALIZE_NUMPY)


def location_fix(t_ns: int, frame_id: str, lat_deg: float, lon_deg: float, alt_m: float,
                 horizontal_var_m2: float | None = None) -> dict[str, Any]:
    """foxglove.LocationFix; covariance ENU row-major (diagonal when a variance is given)."""
    cov = [0.0] * 9
    ctype = 0
    if horizontal_var_m2 is not None:
        cov[0] = cov[4] = cov[8] = horizontal_var_m2
        ctype = 1
    return {"timestamp": stamp(t_ns), "frame_id": frame_id, "latitude": lat_deg,
            "longitude": lon_deg, "altitude": alt_m, "position_covariance": cov,
            "position_covariance_type": ctype}


def qmul(a: Quat, b: Quat) -> Quat:
    """Hamilton product of (w, x, y, z) quaternions."""
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw)


_H = math.sqrt(0.5)
Q_ENU_FROM_NED: Quat = (0.0, _H, _H, 0.0)
"""Rotation taking NED vectors to ENU (swap x and y, flip z)."""
Q_FRD_FROM_FLU: Quat = (0.0, 1.0, 0.0, 0.0)
"""180 degrees about x: FLU vectors to FRD."""


def ned_to_enu(n: float, e: float, d: float) -> tuple[float, float, float]:
    return (e, n, -d)


def ned_frd_to_enu_flu(q_ned_frd: Quat) -> Quat:
    """Attitude body-FRD->NED as (w, x, y, z) to body-FLU->ENU, normalised."""
    q = qmul(qmul(Q_ENU_FROM_NED, q_ned_frd), Q_FRD_FROM_FLU)
    n = math.sqrt(sum(c * c for c in q)) or 1.0
    return (q[0] / n, q[1] / n, q[2] / n, q[3] / n)


def frame_transform(t_ns: int, parent: str, child: str, position_ned_m: Sequence[float],
                    q_ned_frd: Quat | None) -> dict[str, Any]:
    """foxglove.FrameTransform of a vehicle in the ENU ``parent`` frame from NED/FRD state."""
    x, y, z = ned_to_enu(*position_ned_m)
    w, qx, qy, qz = ned_frd_to_enu_flu(q_ned_frd or (1.0, 0.0, 0.0, 0.0))
    return {"timestamp": stamp(t_ns), "parent_frame_id": parent, "child_frame_id": child,
            "translation": {"x": x, "y": y, "z": z},
            "rotation": {"x": qx, "y": qy, "z": qz, "w": w}}


def _pose(x: float, y: float, z: float) -> dict[str, Any]:
    return {"position": {"x": x, "y": y, "z": z},
            "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}}


def color(r: float, g: float, b: float, a: float = 1.0) -> dict[str, float]:
    return {"r": r, "g": g, "b": b, "a": a}


def cylinder(centre_ne_m: Sequence[float], radius_m: float, height_m: float,
             rgba: dict[str, float]) -> dict[str, Any]:
    """foxglove.CylinderPrimitive standing on z = 0 (ENU), axis vertical."""
    n, e = centre_ne_m
    return {"pose": _pose(e, n, height_m / 2.0),
            "size": {"x": 2 * radius_m, "y": 2 * radius_m, "z": height_m},
            "bottom_scale": 1.0, "top_scale": 1.0, "color": rgba}


def line_strip(points_ned_m: Iterable[Sequence[float]], rgba: dict[str, float],
               thickness: float = 2.0) -> dict[str, Any]:
    """foxglove.LinePrimitive (LINE_STRIP) through NED points, drawn in ENU."""
    pts = [dict(zip("xyz", ned_to_enu(*p), strict=True)) for p in points_ned_m]
    return {"type": 0, "pose": _pose(0.0, 0.0, 0.0), "thickness": thickness,
            "scale_invariant": True, "points": pts, "color": rgba, "colors": [], "indices": []}


def text(position_ned_m: Sequence[float], label: str, rgba: dict[str, float]) -> dict[str, Any]:
    x, y, z = ned_to_enu(*position_ned_m)
    return {"pose": _pose(x, y, z), "billboard": True, "font_size": 14.0,
            "scale_invariant": True, "color": rgba, "text": label}


def entity(t_ns: int, frame_id: str, entity_id: str, *, cylinders: Sequence[Any] = (),
           lines: Sequence[Any] = (), texts: Sequence[Any] = (),
           metadata: dict[str, str] | None = None) -> dict[str, Any]:
    """foxglove.SceneEntity that stays until replaced (lifetime 0)."""
    return {"timestamp": stamp(t_ns), "frame_id": frame_id, "id": entity_id,
            "lifetime": {"sec": 0, "nsec": 0}, "frame_locked": False,
            "metadata": [{"key": k, "value": v} for k, v in (metadata or {}).items()],
            "arrows": [], "cubes": [], "spheres": [], "cylinders": list(cylinders),
            "lines": list(lines), "triangles": [], "texts": list(texts), "models": []}


def scene_update(entities: Sequence[dict[str, Any]], replace_before_ns: int | None = None
                 ) -> dict[str, Any]:
    """foxglove.SceneUpdate; ``replace_before_ns`` first deletes every older entity (ALL)."""
    dels = []
    if replace_before_ns is not None:
        dels.append({"timestamp": stamp(replace_before_ns), "type": 1, "id": ""})
    return {"deletions": dels, "entities": list(entities)}


MAV_SEVERITY_TO_LOG_LEVEL = {0: 5, 1: 5, 2: 5, 3: 4, 4: 3, 5: 2, 6: 2, 7: 1}
"""MAV_SEVERITY (0 EMERGENCY .. 7 DEBUG) to foxglove.Log level (1 DEBUG .. 5 FATAL)."""


def log(t_ns: int, severity: int, message: str, name: str) -> dict[str, Any]:
    """foxglove.Log from a STATUSTEXT."""
    return {"timestamp": stamp(t_ns), "level": MAV_SEVERITY_TO_LOG_LEVEL.get(severity, 0),
            "message": message, "name": name, "file": "", "line": 0}
