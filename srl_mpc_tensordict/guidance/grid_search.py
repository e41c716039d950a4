"""Dijkstra on the detour's grid graph, compiled with numba and resumable (ours).

``ParkedDetour`` asks one question of a search: the shortest path from one robot's cell to its
goal. scipy's ``csgraph.dijkstra`` answers it by searching every cell within a cost bound, on a
sparse matrix that has to be built for every clearance map. This module runs a search on the
fixed grid structure (``GridGraph``), with the edge weights read from the cell costs as it goes,
and pauses as soon as the cell asked about is settled. A later question about another cell (the
robot has moved on) continues the paused search.

Why hand-written: scipy has no resumable or early-stopping Dijkstra, its graph build costs as
much as a search, and its binary heap is most of a search's time
(``benchmarks/detour_search.py`` measures both).

The answers are scipy 1.17's, bit for bit (``tests/test_grid_search.py`` compares distances and
predecessors):

- The weights are computed with the same floating-point operations as the matrix the detour
  gave scipy: ``(length × 0.5) × (cost[u] + cost[v])``.
- Distances: a cell's distance is the smallest ``dist[v] + w(v, u)`` (in floating point) over its
  neighbours, the same fixed point whatever order the cells are settled in, as long as every
  neighbour that gives the minimum is settled first.
- The queue is a bucket queue (Dial's algorithm): bucket ``⌊dist / width⌋`` with ``width`` just
  under half the smallest edge weight. A cell's minimising neighbours are at least one edge
  weight nearer, so they lie in earlier buckets, and the cells of one bucket cannot improve each
  other: a bucket's cells are final when it is reached, in any order within it.
- Predecessors: scipy writes one on a strict improvement only and settles cells in the order of
  its ``std::priority_queue`` of (−distance, index) pairs: smallest distance first, then the
  largest index. So its predecessor of a cell is, among the neighbours that give the minimum,
  the one with the smallest distance and then the largest index. Here an equal candidate
  replaces the predecessor when it comes first in that order, which gives the same choice.
- Bounds: as in scipy, a cell is reached only when its distance is at most ``limit``.

A settled cell's field entry, and every cell on its path (all settled before it), is final, so a
search paused at one cell and continued later gives what one full search gives.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numba import njit

# scipy's "no predecessor" marker.
NULL = -9999


class GridGraph(NamedTuple):
    """The fixed structure of a grid graph, shared by every search on it.

    Args:
        indptr, indices: (M + 1,), (nnz,) int32 CSR structure; half_len: (nnz,) each entry's edge
            length × 0.5 [m]; max_degree: the most entries of one row.
    """

    indptr: np.ndarray
    indices: np.ndarray
    half_len: np.ndarray
    max_degree: int

    @classmethod
    def from_csr(cls, indptr, indices, half_len) -> "GridGraph":
        indptr, indices = np.asarray(indptr, np.int32), np.asarray(indices, np.int32)
        return cls(indptr, indices, np.asarray(half_len, np.float64), int(np.diff(indptr).max()))


@njit(cache=True, nogil=True)
def _run(indptr, indices, half_len, cost, limit, inv_width, max_degree, dist, pred, settled,
         e_node, e_next, head, state, target):
    """Continue the search until ``target`` is settled (−1: until nothing is left), at a bucket's
    end. ``head`` (2^k,) holds each bucket's linked list of entries (``e_node``, ``e_next``);
    ``state`` is (current bucket, live entries, entries used). Returns 0 paused, 1 finished, 2
    the entry pool needs room."""
    mask = head.size - 1
    cur, live, used = state[0], state[1], state[2]
    status = 1
    while live > 0:
        if target >= 0 and settled[target]:
            status = 0
            break
        slot = cur & mask
        while head[slot] >= 0:
            if used + max_degree > e_node.size:
                status = 2
                break
            e = head[slot]
            head[slot] = e_next[e]
            live -= 1
            v = e_node[e]
            if settled[v]:
                continue
            dv = dist[v]
            if np.int64(dv * inv_width) != cur:  # stale: v was pushed again, nearer
                continue
            settled[v] = True
            cv = cost[v]
            for j in range(indptr[v], indptr[v + 1]):
                c = indices[j]
                if settled[c]:
                    continue
                nxt = dv + half_len[j] * (cv + cost[c])
                if nxt > limit:
                    continue
                dc = dist[c]
                if nxt < dc:
                    dist[c] = nxt
                    pred[c] = v
                    b = np.int64(nxt * inv_width) & mask
                    e_node[used] = c
                    e_next[used] = head[b]
                    head[b] = used
                    used += 1
                    live += 1
                elif nxt == dc:  # scipy's choice: the one it settles first
                    p = pred[c]
                    dp = dist[p]
                    if dv < dp or (dv == dp and v > p):
                        pred[c] = v
        if status == 2:
            break
        cur += 1
    state[0], state[1], state[2] = cur, live, used
    return status


def dijkstra_field(graph: GridGraph, cost: np.ndarray, source: int,
                   limit: float = np.inf) -> tuple[np.ndarray, np.ndarray]:
    """(M,) distances and (M,) predecessors of a full search (``GridSearch``'s arguments): what
    ``scipy.sparse.csgraph.dijkstra(matrix, indices=source, return_predecessors=True,
    limit=limit)`` returns on the same graph."""
    search = GridSearch(graph, cost, source, limit)
    dist = search.dist
    return dist, search.finish()


class GridSearch:
    """One Dijkstra search from ``source`` over a grid graph, run as far as it is asked.

    Args:
        graph: the grid's structure (``GridGraph``); cost: (M,) float64 cost factor (> 0) of
            every cell (an edge costs its length × the mean of its two cells' factors); source:
            the root cell; limit: the search's cost bound (cells beyond it are never reached, as
            with scipy's ``limit``); cost_bounds: (low, high) bounds on ``cost`` that the caller
            guarantees (low > 0), which size the buckets without a pass over ``cost`` (default:
            its own minimum and maximum, checked).

    ``pred`` is the (M,) predecessor field (int32, ``NULL`` at the source and where unreached);
    only settled entries are final, so ask ``reaches`` first.
    """

    __slots__ = ("graph", "cost", "limit", "dist", "pred", "settled", "done", "_inv_width",
                 "_node", "_next", "_head", "_state")

    def __init__(self, graph: GridGraph, cost: np.ndarray, source: int, limit: float,
                 cost_bounds: tuple[float, float] | None = None):
        m = graph.indptr.size - 1
        if cost.shape != (m,):
            raise ValueError(f"GridSearch: cost has shape {cost.shape}, expected ({m},)")
        lo, hi = (float(cost.min()), float(cost.max())) if cost_bounds is None else cost_bounds
        if not (lo > 0 and np.isfinite(hi)):
            raise ValueError(f"GridSearch: cost factors must be finite and > 0, got [{lo}, {hi}]")
        if not 0 <= source < m:
            raise ValueError(f"GridSearch: source={source} is not a cell of the {m}-cell grid")
        self.graph, self.cost, self.limit = graph, cost, float(limit)
        # Just under half the smallest edge weight, so that rounding cannot move a cell into the
        # bucket of a neighbour one edge nearer; enough buckets to hold the largest edge ahead.
        width = 0.499 * 2.0 * float(graph.half_len.min()) * lo
        ahead = 2.0 * float(graph.half_len.max()) * hi / width
        self._inv_width = 1.0 / width
        self._head = np.full(1 << int(np.ceil(np.log2(ahead + 3))), -1, dtype=np.int32)
        self.dist = np.full(m, np.inf)
        self.pred = np.full(m, NULL, dtype=np.int32)
        self.settled = np.zeros(m, dtype=np.bool_)
        self._node = np.empty(max(1024, 2 * graph.max_degree), dtype=np.int32)
        self._next = np.empty_like(self._node)
        self.dist[source] = 0.0
        self._node[0], self._next[0], self._head[0] = source, -1, 0
        self._state = np.array([0, 1, 1], dtype=np.int64)  # bucket, live entries, entries used
        self.done = False

    def reaches(self, node: int) -> bool:
        """Run the search until ``node`` is settled or nothing is left to search; returns whether
        ``node`` is settled (i.e. within the limit; the source is). Its path to the source is
        then final."""
        if not (self.done or self.settled[node]):
            self._continue(int(node))
        return bool(self.settled[node])

    def finish(self) -> np.ndarray:
        """Run the search to its end; returns the full predecessor field (what scipy returns)."""
        if not self.done:
            self._continue(-1)
        return self.pred

    def _continue(self, target: int) -> None:
        g = self.graph
        while True:
            status = _run(g.indptr, g.indices, g.half_len, self.cost, self.limit,
                          self._inv_width, g.max_degree, self.dist, self.pred, self.settled,
                          self._node, self._next, self._head, self._state, target)
            if status == 2:  # a bigger entry pool, and on
                self._node = np.concatenate([self._node, np.empty_like(self._node)])
                self._next = np.concatenate([self._next, np.empty_like(self._next)])
                continue
            if status == 1:
                self.done = True
                # A finished search needs neither its queue nor its distances again.
                self._node = self._next = self._head = self.dist = None
            return
