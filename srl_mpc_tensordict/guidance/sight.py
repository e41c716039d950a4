"""The detour's sight checks, compiled with numba (ours).

A sight check asks whether the straight segment from a robot to a point dips deeper into the
margin round the static set than either of its ends. ``ParkedDetour._blocked`` asks it of
hundreds of segments per step. In numpy each segment had to be sampled along its whole length;
this loop stops at the first sample that fails. The samples, their cells and the comparison are
the same floating-point operations as the numpy version, so the answers are the same
(``tests/test_detour.py`` checks them against each segment sampled alone in numpy).
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True, nogil=True, inline="always")
def _sample(flat, base, size, lo, cell, sx, sy, gx, gy, t):
    """The clearance at the point ``start + t · seg``, from the map at ``flat[base:]``."""
    i = min(max(np.rint((sx + t * gx - lo) / cell), 0.0), size - 1.0)
    j = min(max(np.rint((sy + t * gy - lo) / cell), 0.0), size - 1.0)
    return flat[base + np.int64(i) * size + np.int64(j)]


@njit(cache=True, nogil=True)
def segments_blocked(flat, base, size, lo, cell, start, ends, thr, out):
    """Write into ``out`` (E,) bool whether each segment start[e] → ends[e] ((E, 2) [m]) dips
    below min(thr[e], the clearance at either end) less half a cell.

    Args:
        flat: the clearance maps raveled one after the other; base: (E,) int64 where segment
            e's map starts in ``flat``; size: cells per grid side; lo, cell: the grid's low
            corner and cell size [m].

    Each segment is sampled every half cell from its start, ``t = min(k · step / length, 1)``
    for k = 0 … ⌈length / step⌉, each sample read at its nearest cell centre (clamped onto the
    grid).
    """
    step = 0.5 * cell
    for e in range(ends.shape[0]):
        sx, sy = start[e, 0], start[e, 1]
        gx, gy = ends[e, 0] - sx, ends[e, 1] - sy
        length = np.sqrt(gx * gx + gy * gy)
        n = np.int64(np.ceil(length / step))
        span = max(length, 1e-12)
        b = base[e]
        first = _sample(flat, b, size, lo, cell, sx, sy, gx, gy, 0.0)
        last = _sample(flat, b, size, lo, cell, sx, sy, gx, gy, min(n * step / span, 1.0))
        floor = min(thr[e], min(first, last)) - step  # half a cell of slack
        blocked = False
        for k in range(1, n):
            if _sample(flat, b, size, lo, cell, sx, sy, gx, gy, min(k * step / span, 1.0)) < floor:
                blocked = True
                break
        out[e] = blocked
