"""GEOS's polygon distance and shortest line, compiled with numba, bit for bit (ours).

The env asks GEOS (through shapely) for thousands of polygon distances per step: the GSFs'
ranking and shortest lines, the contact checks, the guard and the continuous checks. Each call
first needs shapely polygons built from the vertex arrays, and the work per pair is small, so
the polygons and the per-call overheads cost as much as the distances. This module runs GEOS
3.14's own algorithm (``operation/distance/DistanceOp.cpp``) on the vertex arrays directly:

1. containment (``computeContainmentDistance``): the first vertex of A located in B, then the
   first vertex of B in A, by GEOS's ray-crossing counter; on or inside gives distance 0;
2. facets (``computeMinDistance(LineString, LineString)``): every segment of A's ring against
   every segment of B's, in GEOS's order, with its envelope pruning, ``segmentToSegment`` and,
   for each new minimum, ``LineSegment::closestPoints``.

Every floating-point operation is GEOS's, in its order, so the results are the same doubles
(``tests/test_geos_distance.py`` checks them against shapely). GEOS decides two things with its
robust orientation predicate (a floating-point filter, then double-double arithmetic): whether a
point lies in a ring and whether two segments intersect. Where the filter cannot decide, this
module does not guess: the pair is marked and answered by shapely itself, so every answer is
GEOS's. Polygons are hole-free rings given as ``(V, 2)`` vertices (GEOS closes each ring with its
first vertex, as ``shapely.polygons`` does); padding by repeating a vertex is allowed.
"""

from __future__ import annotations

import numpy as np
import shapely
from numba import njit

# GEOS's filter (``CGAlgorithmsDD::orientationIndexFilter``): 2 means "undecided".
_UNDECIDED = 2
_ERR = 3.3306690621773724e-16


@njit(cache=True, nogil=True, inline="always")
def _orient(ax, ay, bx, by, cx, cy):
    """Orientation of c relative to the segment a → b (1 left, −1 right, 0 collinear), or 2
    where GEOS's floating-point filter cannot tell (GEOS would go on in double-double)."""
    detleft = (ax - cx) * (by - cy)
    detright = (ay - cy) * (bx - cx)
    det = detleft - detright
    error = abs(detleft + detright) * _ERR
    if abs(det) >= error:
        return (det > 0) - (det < 0)
    return _UNDECIDED


@njit(cache=True, nogil=True, inline="always")
def _pt_dist(ax, ay, bx, by):
    """``Coordinate::distance``."""
    dx = ax - bx
    dy = ay - by
    return np.sqrt(dx * dx + dy * dy)


@njit(cache=True, nogil=True, inline="always")
def _point_to_segment(px, py, ax, ay, bx, by):
    """``Distance::pointToSegment``."""
    if ax == bx and ay == by:
        return _pt_dist(px, py, ax, ay)
    r = (((px - ax) * (bx - ax) + (py - ay) * (by - ay))
         / ((bx - ax) * (bx - ax) + (by - ay) * (by - ay)))
    if r <= 0.0:
        return _pt_dist(px, py, ax, ay)
    if r >= 1.0:
        return _pt_dist(px, py, bx, by)
    s = (((ay - py) * (bx - ax) - (ax - px) * (by - ay))
         / ((bx - ax) * (bx - ax) + (by - ay) * (by - ay)))
    return abs(s) * np.sqrt((bx - ax) * (bx - ax) + (by - ay) * (by - ay))


@njit(cache=True, nogil=True, inline="always")
def _env_intersects(ax, ay, bx, by, cx, cy, dx, dy):
    """``Envelope::intersects(p1, p2, q1, q2)``."""
    minq = min(cx, dx)
    maxq = max(cx, dx)
    minp = min(ax, bx)
    maxp = max(ax, bx)
    if minp > maxq or maxp < minq:
        return False
    minq = min(cy, dy)
    maxq = max(cy, dy)
    minp = min(ay, by)
    maxp = max(ay, by)
    if minp > maxq or maxp < minq:
        return False
    return True


@njit(cache=True, nogil=True, inline="always")
def _min(a, b):
    """``std::min``."""
    return b if b < a else a


@njit(cache=True, nogil=True, inline="always")
def _max(a, b):
    """``std::max``."""
    return b if a < b else a


@njit(cache=True, nogil=True)
def _segment_to_segment(ax, ay, bx, by, cx, cy, dx, dy):
    """``Distance::segmentToSegment`` (its intersection test is plain floating point)."""
    if ax == bx and ay == by:
        return _point_to_segment(ax, ay, cx, cy, dx, dy)
    if cx == dx and cy == dy:
        return _point_to_segment(dx, dy, ax, ay, bx, by)
    no_intersection = False
    if not _env_intersects(ax, ay, bx, by, cx, cy, dx, dy):
        no_intersection = True
    else:
        denom = (bx - ax) * (dy - cy) - (by - ay) * (dx - cx)
        if denom == 0:
            no_intersection = True
        else:
            r_num = (ay - cy) * (dx - cx) - (ax - cx) * (dy - cy)
            s_num = (ay - cy) * (bx - ax) - (ax - cx) * (by - ay)
            s = s_num / denom
            r = r_num / denom
            if r < 0 or r > 1 or s < 0 or s > 1:
                no_intersection = True
    if no_intersection:
        return _min(_point_to_segment(ax, ay, cx, cy, dx, dy),
                    _min(_point_to_segment(bx, by, cx, cy, dx, dy),
                         _min(_point_to_segment(cx, cy, ax, ay, bx, by),
                              _point_to_segment(dx, dy, ax, ay, bx, by))))
    return 0.0


@njit(cache=True, nogil=True)
def _closest_point(px, py, ax, ay, bx, by):
    """``LineSegment::closestPoint`` of p on the segment a → b (with ``projectionFactor``)."""
    if px == ax and py == ay:
        factor = 0.0
    elif px == bx and py == by:
        factor = 1.0
    elif ax == bx and ay == by:
        factor = 0.0
    else:
        ddx = bx - ax
        ddy = by - ay
        len2 = ddx * ddx + ddy * ddy
        factor = ((px - ax) * ddx + (py - ay) * ddy) / len2
    if factor > 0 and factor < 1:  # ``project(factor)``
        return ax + factor * (bx - ax), ay + factor * (by - ay)
    if _pt_dist(ax, ay, px, py) < _pt_dist(bx, by, px, py):
        return ax, ay
    return bx, by


@njit(cache=True, nogil=True)
def _segments_intersect(ax, ay, bx, by, cx, cy, dx, dy):
    """``LineIntersector::computeIntersect`` ≠ no intersection: 1 yes, 0 no, 2 undecided
    (an orientation the filter cannot tell, or the collinear case)."""
    if not _env_intersects(ax, ay, bx, by, cx, cy, dx, dy):
        return 0
    pq1 = _orient(ax, ay, bx, by, cx, cy)
    pq2 = _orient(ax, ay, bx, by, dx, dy)
    if pq1 == _UNDECIDED or pq2 == _UNDECIDED:
        return _UNDECIDED
    if (pq1 > 0 and pq2 > 0) or (pq1 < 0 and pq2 < 0):
        return 0
    qp1 = _orient(cx, cy, dx, dy, ax, ay)
    qp2 = _orient(cx, cy, dx, dy, bx, by)
    if qp1 == _UNDECIDED or qp2 == _UNDECIDED:
        return _UNDECIDED
    if (qp1 > 0 and qp2 > 0) or (qp1 < 0 and qp2 < 0):
        return 0
    if pq1 == 0 and pq2 == 0 and qp1 == 0 and qp2 == 0:
        return _UNDECIDED
    return 1


@njit(cache=True, nogil=True)
def _in_ring(ring, n, px, py):
    """Whether p is not exterior to the closed ring ``ring[:n + 1]`` (n vertices, then the
    first again), as GEOS's ``PointLocator::locateInPolygonRing``: 1 yes, 0 no, 2 undecided."""
    minx = maxx = ring[0, 0]
    miny = maxy = ring[0, 1]
    for i in range(1, n):
        minx = min(minx, ring[i, 0])
        maxx = max(maxx, ring[i, 0])
        miny = min(miny, ring[i, 1])
        maxy = max(maxy, ring[i, 1])
    if px < minx or px > maxx or py < miny or py > maxy:
        return 0
    # GEOS first asks ``isOnLine`` (an orientation for every segment whose envelope holds p):
    # exact orientations make it agree with the ray-crossing count below, so only the cases
    # the filter cannot decide need GEOS itself.
    for i in range(n):
        j = i + 1 if i + 1 < n else 0
        x1, y1, x2, y2 = ring[i, 0], ring[i, 1], ring[j, 0], ring[j, 1]
        if min(x1, x2) <= px <= max(x1, x2) and min(y1, y2) <= py <= max(y1, y2):
            if _orient(x1, y1, x2, y2, px, py) == _UNDECIDED:
                return _UNDECIDED
    crossings = 0
    for i in range(1, n + 1):  # ``RayCrossingCounter::countSegment``
        k = i - 1
        j = i if i < n else 0
        x1, y1, x2, y2 = ring[k, 0], ring[k, 1], ring[j, 0], ring[j, 1]
        if x1 < px and x2 < px:
            continue
        if px == x2 and py == y2:
            return 1
        if y1 == py and y2 == py:
            lo, hi = x1, x2
            if lo > hi:
                lo, hi = x2, x1
            if px >= lo and px <= hi:
                return 1
            continue
        if (y1 > py and y2 <= py) or (y2 > py and y1 <= py):
            sign = _orient(x1, y1, x2, y2, px, py)
            if sign == _UNDECIDED:
                return _UNDECIDED
            if sign == 0:
                return 1
            if y2 < y1:
                sign = -sign
            if sign > 0:
                crossings += 1
    return 1 if crossings % 2 == 1 else 0


@njit(cache=True, nogil=True)
def _pair(a, na, b, nb, out):
    """GEOS's ``DistanceOp`` for one pair of closed rings: writes (distance, Δx, Δy, status)
    into ``out`` (Δ = nearest point on a − nearest point on b; status 0 answered, 1 undecided)."""
    for i in range(na):  # GEOS refuses non-finite coordinates: let it answer those
        if not (np.isfinite(a[i, 0]) and np.isfinite(a[i, 1])):
            out[3] = 1.0
            return
    for j in range(nb):
        if not (np.isfinite(b[j, 0]) and np.isfinite(b[j, 1])):
            out[3] = 1.0
            return
    # 1. containment: a's first vertex in b, then b's first vertex in a.
    inside = _in_ring(b, nb, a[0, 0], a[0, 1])
    if inside == 0:
        inside = _in_ring(a, na, b[0, 0], b[0, 1])
    if inside == _UNDECIDED:
        out[3] = 1.0
        return
    if inside == 1:
        out[0], out[1], out[2], out[3] = 0.0, 0.0, 0.0, 0.0
        return
    # 2. facets, with GEOS's envelope pruning (line envelopes first, then per segment).
    lminx = lmaxx = b[0, 0]
    lminy = lmaxy = b[0, 1]
    for j in range(1, nb):
        lminx = min(lminx, b[j, 0])
        lmaxx = max(lmaxx, b[j, 0])
        lminy = min(lminy, b[j, 1])
        lmaxy = max(lmaxy, b[j, 1])
    best = np.inf
    rx = ry = 0.0
    for i in range(na):
        i1 = i + 1 if i + 1 < na else 0
        ax, ay, bx, by = a[i, 0], a[i, 1], a[i1, 0], a[i1, 1]
        e0x0, e0x1 = (ax, bx) if ax < bx else (bx, ax)
        e0y0, e0y1 = (ay, by) if ay < by else (by, ay)
        if _env_dist2(e0x0, e0x1, e0y0, e0y1, lminx, lmaxx, lminy, lmaxy) > best * best:
            continue
        for j in range(nb):
            j1 = j + 1 if j + 1 < nb else 0
            cx, cy, dx, dy = b[j, 0], b[j, 1], b[j1, 0], b[j1, 1]
            e1x0, e1x1 = (cx, dx) if cx < dx else (dx, cx)
            e1y0, e1y1 = (cy, dy) if cy < dy else (dy, cy)
            if _env_dist2(e0x0, e0x1, e0y0, e0y1, e1x0, e1x1, e1y0, e1y1) > best * best:
                continue
            dist = _segment_to_segment(ax, ay, bx, by, cx, cy, dx, dy)
            if dist < best:
                best = dist
                # ``LineSegment::closestPoints``: an intersection gives one point twice.
                hit = _segments_intersect(ax, ay, bx, by, cx, cy, dx, dy)
                if hit == _UNDECIDED:
                    out[3] = 1.0
                    return
                if hit == 1:
                    rx = ry = 0.0
                else:
                    p0x, p0y = _closest_point(cx, cy, ax, ay, bx, by)
                    m = _pt_dist(p0x, p0y, cx, cy)
                    q0x, q0y, q1x, q1y = p0x, p0y, cx, cy
                    p1x, p1y = _closest_point(dx, dy, ax, ay, bx, by)
                    d = _pt_dist(p1x, p1y, dx, dy)
                    if d < m:
                        m = d
                        q0x, q0y, q1x, q1y = p1x, p1y, dx, dy
                    p2x, p2y = _closest_point(ax, ay, cx, cy, dx, dy)
                    d = _pt_dist(p2x, p2y, ax, ay)
                    if d < m:
                        m = d
                        q0x, q0y, q1x, q1y = ax, ay, p2x, p2y
                    p3x, p3y = _closest_point(bx, by, cx, cy, dx, dy)
                    d = _pt_dist(p3x, p3y, bx, by)
                    if d < m:
                        q0x, q0y, q1x, q1y = bx, by, p3x, p3y
                    rx = q0x - q1x
                    ry = q0y - q1y
            if best <= 0.0:  # GEOS's terminateDistance
                out[0], out[1], out[2], out[3] = best, rx, ry, 0.0
                return
    out[0], out[1], out[2], out[3] = best, rx, ry, 0.0


@njit(cache=True, nogil=True, inline="always")
def _env_dist2(aminx, amaxx, aminy, amaxy, bminx, bmaxx, bminy, bmaxy):
    """``Envelope::distanceSquared``."""
    dx = _max(0.0, _max(amaxx, bmaxx) - _min(aminx, bminx) - (amaxx - aminx) - (bmaxx - bminx))
    dy = _max(0.0, _max(amaxy, bmaxy) - _min(aminy, bminy) - (amaxy - aminy) - (bmaxy - bminy))
    return dx * dx + dy * dy


@njit(cache=True, nogil=True)
def _pairs(a, na, b, nb, out):
    for p in range(a.shape[0]):
        _pair(a[p], na[p], b[p], nb[p], out[p])


def _counts(n: np.ndarray | None, p: int, width: int, name: str) -> np.ndarray:
    if n is None:
        return np.full(p, width, dtype=np.int64)
    n = np.asarray(n, dtype=np.int64).reshape(-1)
    if n.shape != (p,) or (p and (n.min() < 3 or n.max() > width)):
        raise ValueError(f"{name}: vertex counts must be ({p},) in [3, {width}], got shape "
                         f"{n.shape}" + (f", range [{n.min()}, {n.max()}]" if n.size else ""))
    return n


def _run(a: np.ndarray, b: np.ndarray, na=None, nb=None) -> np.ndarray:
    """(P, 4) distance, Δx, Δy, status for the polygons a[p, :na[p]] and b[p, :nb[p]]
    (vertex arrays (P, V, 2) and (P, W, 2)); undecided pairs answered by shapely."""
    a = np.ascontiguousarray(a, dtype=np.float64)
    b = np.ascontiguousarray(b, dtype=np.float64)
    if a.ndim != 3 or b.ndim != 3 or a.shape[0] != b.shape[0] or a.shape[2] != 2 or b.shape[2] != 2:
        raise ValueError(f"polygon pairs need (P, V, 2) and (P, W, 2) vertex arrays, got "
                         f"{a.shape} and {b.shape}")
    p = a.shape[0]
    na, nb = _counts(na, p, a.shape[1], "na"), _counts(nb, p, b.shape[1], "nb")
    out = np.empty((p, 4))
    if p:
        _pairs(a, na, b, nb, out)
    for k in np.nonzero(out[:, 3])[0]:
        pa, pb = shapely.polygons(a[k, :na[k]]), shapely.polygons(b[k, :nb[k]])
        out[k, 0] = shapely.distance(pa, pb)
        xy = shapely.get_coordinates(shapely.shortest_line(pa, pb))
        out[k, 1:3] = xy[0] - xy[1]
    return out


def polygon_distance(a: np.ndarray, b: np.ndarray, na=None, nb=None) -> np.ndarray:
    """(P,) ``shapely.distance(shapely.polygons(a), shapely.polygons(b))`` [m], bit for bit.

    Args:
        a: ``(P, V, 2)`` and b: ``(P, W, 2)`` polygon vertices [m] (hole-free rings, not closed;
            padding by repeating a vertex is allowed).
        na, nb: optional ``(P,)`` vertex counts: pair p is the polygon ``a[p, :na[p]]`` against
            ``b[p, :nb[p]]`` (default: all V and W vertices).
    """
    return _run(a, b, na, nb)[:, 0]


def polygon_shortest_diff(a: np.ndarray, b: np.ndarray, na=None, nb=None
                          ) -> tuple[np.ndarray, np.ndarray]:
    """GEOS's shortest line of each pair as its (P, 2) vector [m], point on ``a`` − point on
    ``b`` (``shapely.shortest_line``'s two points, subtracted), and the (P,) distances
    (arguments as :func:`polygon_distance`)."""
    out = _run(a, b, na, nb)
    return out[:, 1:3].copy(), out[:, 0].copy()
