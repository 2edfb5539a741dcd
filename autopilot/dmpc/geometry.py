"""Planar geometry of the reference layer (Ariola et al. 2016, sec. 3.2-3.3): linear pieces only.

Everything here is a pure function of numpy arrays in the planar north-east frame (x north,
y east, angles from north towards east, as heading in eq. 9). Two half-plane conventions are used:

- an *edge* of a circumscribed polytope is ``n . z >= c`` ("outside edge k"), ``n`` the outward
  unit normal. The paper's form ``a x + b y + 1 = 0`` cannot describe a line through the origin
  (NOTES.md), so it is not used.
- a *region* is ``H z <= h`` (the form QP solvers take).

The obstacle construction (5)-(7): the circle of radius ``d`` around a hazard is circumscribed by
a regular polytope of ``r`` edges; the edge that separates the previous point most from the
hazard (6) is selected and the new point must lie on its outer side (7).

The performance region B (1c): the step ``s = z - p`` from the previous point ``p`` has length in
``[d_min, d_max]`` and direction within ``+-max_turn`` of the previous step's direction ``theta``.
Its convex inner approximation is the intersection of

- the two direction limits (half-planes through ``p``),
- the line tangent to the inner circle ``|s| = d_min`` at the middle direction, ``s . u_theta >=
  d_min``: every point beyond it has ``|s| >= s . u_theta >= d_min``, so no point of B is slower
  than stall. For a wide turn angle this line also cuts off flyable points near the direction
  limits (there ``|s| >= d_min / cos(max_turn)`` is needed); when ``d_min / cos(max_turn) >
  d_max`` the direction limits are not reachable at all and the effective turn angle is
  ``arccos(d_min / d_max)``. With the defaults (``max_turn`` ~ 0.12 rad per second of tau) the
  loss is under 1 %.
- ``m`` chords of the outer arc ``|s| = d_max`` (an inscribed polygon), so every point of B is
  no farther than ``d_max``. ``m`` is rounded up to an even number so that straight ahead at
  ``d_max`` is a vertex: a straight cruise at full speed stays inside B.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Iterable

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]

# Direction limits are two half-planes through p only while the sector is convex (< 180 deg).
MAX_TURN_LIMIT_RAD = 0.5 * math.pi - 1e-3


def unit(angle_rad: float) -> Array:
    """Unit vector at ``angle_rad`` from north towards east: ``[cos a, sin a]`` (north, east)."""
    return np.array([math.cos(angle_rad), math.sin(angle_rad)])


def heading_of(step: Array) -> float:
    """Direction of a planar step in the north-east frame, ``atan2(east, north)`` (rad)."""
    return math.atan2(float(step[1]), float(step[0]))


def wrap_pi(angle_rad: float) -> float:
    """Wrap an angle to ``(-pi, pi]``."""
    a = math.fmod(angle_rad + math.pi, 2.0 * math.pi)
    if a <= 0.0:
        a += 2.0 * math.pi
    return a - math.pi


def circumscribed_polytope(
    centre: Array, radius: float, edges: int, phase_rad: float = 0.0
) -> tuple[Array, Array]:
    """Regular polytope of ``edges`` edges circumscribing a circle, as outward edges.

    Parameters
    ----------
    centre : (2,) array
        Centre of the circle (north, east), m.
    radius : float
        Radius ``d`` of the circle, m. Every edge is tangent to it (at distance ``d`` from the
        centre); every vertex lies at ``d / cos(pi / edges)``.
    edges : int
        Number of edges ``r`` (at least 3).
    phase_rad : float
        Direction of the first edge's normal. The paper fixes the polytope; 0 puts an edge
        normal due north.

    Returns
    -------
    normals : (r, 2) array
        Outward unit normals ``n_k``.
    offsets : (r,) array
        ``c_k = n_k . centre + d``, so that "outside edge k" is ``n_k . z >= c_k``.
    """
    normals = _normals(int(edges), float(phase_rad)).copy()
    offsets = normals @ np.asarray(centre, dtype=float) + float(radius)
    return normals, offsets


@functools.lru_cache(maxsize=64)
def _normals(edges: int, phase_rad: float) -> Array:
    """Outward unit normals of the regular ``edges``-gon (read-only: shared by every call)."""
    if edges < 3:
        raise ValueError(f"a polytope needs at least 3 edges, got {edges}")
    angles = phase_rad + 2.0 * math.pi * np.arange(edges) / edges
    normals = np.column_stack((np.cos(angles), np.sin(angles)))
    normals.setflags(write=False)
    return normals


def polytope_vertices(centre: Array, radius: float, edges: int, phase_rad: float = 0.0) -> Array:
    """Vertices of :func:`circumscribed_polytope`, in order, as an ``(r, 2)`` array."""
    # Vertex k lies between the normals k and k+1, at d / cos(pi/r) from the centre.
    angles = phase_rad + 2.0 * math.pi * (np.arange(edges) + 0.5) / edges
    rv = float(radius) / math.cos(math.pi / edges)
    return np.asarray(centre, dtype=float) + rv * np.column_stack((np.cos(angles), np.sin(angles)))


def rho(normals: Array, offsets: Array, z: Array) -> Array:
    """The operator of eq. (6): signed distance of ``z`` from each edge's line.

    Negative when ``z`` lies on the same side of the line as the centre (the hazard), positive
    (the distance to the line) on the far side. With unit normals this is ``n_k . z - c_k``, the
    sign convention of (6) without the paper's ``a x + b y + 1`` normalisation.
    """
    return np.asarray(normals @ np.asarray(z, dtype=float) - offsets, dtype=float)


def select_edge(normals: Array, offsets: Array, z_prev: Array) -> int:
    """Edge selection (6): ``k_bar = argmax_k rho_k(z_prev)``, the most separating edge."""
    return int(np.argmax(rho(normals, offsets, z_prev)))


def avoidance_halfplane(
    centre: Array, radius: float, edges: int, z_prev: Array, phase_rad: float = 0.0
) -> tuple[Array, float]:
    """Constraint (7) for one hazard: the half-plane ``n . z >= c`` of the selected edge.

    Parameters
    ----------
    centre, radius, edges, phase_rad
        The circle and polytope, as :func:`circumscribed_polytope`.
    z_prev : (2,) array
        The previous reference point ``z~(t+N-1)`` that selects the edge.

    Returns
    -------
    n : (2,) array
        Outward unit normal of the selected edge.
    c : float
        Offset; the new point must satisfy ``n . z >= c``.
    """
    cx, cy = (float(v) for v in np.asarray(centre, dtype=float).reshape(2))
    zx, zy = (float(v) for v in np.asarray(z_prev, dtype=float).reshape(2))
    nx, ny, c = avoidance_edge(cx, cy, float(radius), int(edges), zx, zy, float(phase_rad))
    return np.array([nx, ny]), c


def avoidance_edge(cx: float, cy: float, radius: float, edges: int, zx: float, zy: float,
                   phase_rad: float = 0.0) -> tuple[float, float, float]:
    """:func:`avoidance_halfplane` in plain floats: ``(n_x, n_y, c)`` for the circle at
    ``(cx, cy)`` and the previous point ``(zx, zy)`` (the reference layer's hot path)."""
    # rho_k = n_k . (z_prev - c) - d is a cosine in k, peaking at the normal nearest the
    # direction of z_prev - c: only that normal and its two neighbours can be the maximiser,
    # taken first-first as np.argmax.
    normals = _normal_pairs(edges, phase_rad)
    vx, vy = zx - cx, zy - cy
    if math.hypot(vx, vy) > 1e-9 * (1.0 + math.hypot(cx, cy) + math.hypot(zx, zy)):
        k0 = round((math.atan2(vy, vx) - phase_rad) * edges / (2.0 * math.pi)) % edges
        cand: Iterable[int] = sorted({(k0 - 1) % edges, k0, (k0 + 1) % edges})
    else:  # z_prev at the centre: every edge ties up to rounding; scan them all
        cand = range(edges)
    best_k, best = 0, -math.inf
    for k in cand:
        nx, ny = normals[k]
        r = (nx * zx + ny * zy) - ((nx * cx + ny * cy) + radius)  # rho_k
        if r > best:
            best_k, best = k, r
    nx, ny = normals[best_k]
    return nx, ny, (nx * cx + ny * cy) + radius


@functools.lru_cache(maxsize=64)
def _normal_pairs(edges: int, phase_rad: float) -> tuple[tuple[float, float], ...]:
    """:func:`_normals` as tuples of floats (the same numbers)."""
    return tuple((float(a), float(b)) for a, b in _normals(edges, phase_rad).tolist())


def performance_region(
    p: Array,
    theta_rad: float,
    d_min: float,
    d_max: float,
    max_turn_rad: float,
    chords: int,
) -> tuple[Array, Array]:
    """Convex inner approximation of the performance region B (1c) as ``H z <= h``.

    Parameters
    ----------
    p : (2,) array
        Previous reference point ``z~(t+N-1)``.
    theta_rad : float
        Direction of the previous step ``z~(t+N-1) - z~(t+N-2)``.
    d_min, d_max : float
        Step-length bounds ``V_stall tau`` and ``V_cruise tau`` (m), ``0 <= d_min < d_max``.
    max_turn_rad : float
        ``psi_dot_max tau``, clipped below 90 deg (the sector must be convex).
    chords : int
        Chords of the outer arc, rounded up to an even number (straight ahead is a vertex).

    Returns
    -------
    H : (4 + m, 2) array
    h : (4 + m,) array
        Rows in order: direction limit at ``theta + max_turn`` (left-hand row of the sector,
        label ``dir+``), direction limit at ``theta - max_turn`` (``dir-``), the tangent segment
        at ``d_min`` (``dmin``), the ``m`` chords (``chord0..``). Use :func:`region_labels`.
    """
    px, py = (float(v) for v in np.asarray(p, dtype=float).reshape(2))
    rows, rhs = performance_region_rows(px, py, theta_rad, d_min, d_max, max_turn_rad, chords)
    return np.array(rows), np.array(rhs)


def performance_region_rows(
    px: float, py: float, theta_rad: float, d_min: float, d_max: float, max_turn_rad: float,
    chords: int,
) -> tuple[list[tuple[float, float]], list[float]]:
    """:func:`performance_region` as plain lists ``([(H_k0, H_k1)...], [h_k...])`` for the
    previous point ``(px, py)`` (the reference layer's hot path)."""
    psi = min(max(float(max_turn_rad), 0.0), MAX_TURN_LIMIT_RAD)
    m = max(2, 2 * math.ceil(chords / 2))
    # Plain floats, one array at the end: this runs every step.
    # Direction limits: the cross product of the limit direction with s keeps s on the inner
    # side. cross(a, s) = a_x s_y - a_y s_x = [-a_y, a_x] . s.
    upx, upy = math.cos(theta_rad + psi), math.sin(theta_rad + psi)
    umx, umy = math.cos(theta_rad - psi), math.sin(theta_rad - psi)
    utx, uty = math.cos(theta_rad), math.sin(theta_rad)
    rows = [(-upy, upx), (umy, -umx),  # cross(u+, s) <= 0; cross(u-, s) >= 0
            (-utx, -uty)]  # tangent of the stall circle at the middle: s . u_theta >= d_min
    rhs = [-upy * px + upx * py, umy * px - umx * py, -utx * px - uty * py - d_min]
    # Chords between m + 1 vertices on the outer arc: normal at the chord's middle direction,
    # offset d_max cos(half chord angle) (inscribed polygon: every point within d_max).
    half = psi / m
    reach = d_max * math.cos(half)
    for j in range(m):
        mid = theta_rad - psi + (2 * j + 1) * half
        ux, uy = math.cos(mid), math.sin(mid)
        rows.append((ux, uy))
        rhs.append(ux * px + uy * py + reach)
    return rows, rhs


def region_labels(chords: int) -> list[str]:
    """Row labels of :func:`performance_region` for a given chord count."""
    return list(_region_labels(int(chords)))


@functools.lru_cache(maxsize=16)
def _region_labels(chords: int) -> tuple[str, ...]:
    m = max(2, 2 * math.ceil(chords / 2))
    return ("1c:dir+", "1c:dir-", "1c:dmin", *(f"1c:chord{j}" for j in range(m)))


def region_vertices(H: Array, h: Array, tol: float = 1e-7) -> Array:
    """Vertices of the bounded polygon ``H z <= h`` (pairwise line intersections kept if inside).

    Small problems only (O(m^3)); used by tests, docs and the fallback's sampling. Returns an
    ``(n, 2)`` array sorted by angle about the centroid, empty when the region is empty.
    """
    # Plain floats: the fallback calls this every time it samples B (m ~ 10 rows, 45 pairs),
    # and numpy's per-call cost (a 2x2 solve, a product and a test per pair) was ~2 ms of it.
    rows = [(float(g0), float(g1), float(hv), tol * (1.0 + abs(float(hv))))
            for (g0, g1), hv in zip(np.asarray(H, dtype=float).reshape(-1, 2).tolist(),
                                    np.asarray(h, dtype=float).reshape(-1).tolist(),
                                    strict=True)]
    pts: list[tuple[float, float]] = []
    n = len(rows)
    for a in range(n):
        a0, a1, ha, _ = rows[a]
        for b in range(a + 1, n):
            b0, b1, hb, _ = rows[b]
            det = a0 * b1 - a1 * b0
            if abs(det) < 1e-12:
                continue
            z0, z1 = (ha * b1 - a1 * hb) / det, (a0 * hb - ha * b0) / det  # Cramer's rule
            ok = True
            for g0, g1, hv, tl in rows:
                if not g0 * z0 + g1 * z1 <= hv + tl:  # False for a NaN too
                    ok = False
                    break
            if ok:
                pts.append((z0, z1))
    if not pts:
        return np.zeros((0, 2))
    # Distinct rounded rows in lexicographic order, as np.unique(axis=0) (which costs ~50x).
    V = np.array(sorted(set(map(tuple, np.round(np.array(pts), 9).tolist()))), dtype=float)
    c = V.mean(axis=0)
    order = np.argsort(np.arctan2(V[:, 1] - c[1], V[:, 0] - c[0]))
    return np.asarray(V[order], dtype=float)


def in_region(H: Array, h: Array, z: Array, tol: float = 1e-6) -> bool:
    """Whether ``z`` satisfies ``H z <= h`` within ``tol`` (m)."""
    return bool(np.all(H @ np.asarray(z, dtype=float) <= h + tol))
