"""The detour's compiled Dijkstra against scipy's ``csgraph.dijkstra`` on the same graphs.

Oracle: scipy's Dijkstra on the sparse matrix built from the cell costs as the detour built it
before (edge weight = length × 0.5 × (cost[u] + cost[v])). The distances and predecessors must
be equal bit for bit, for full searches, bounded ones and searches paused and continued.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra

from srl_mpc_tensordict.guidance.detour import ParkedDetour
from srl_mpc_tensordict.guidance.grid_search import NULL, GridGraph, GridSearch, dijkstra_field


def scipy_graph(planner: ParkedDetour, cost: np.ndarray) -> csr_matrix:
    """The grid graph with cell costs ``cost`` (size²,) as a scipy matrix, from the edge list."""
    w = planner._len * 0.5 * (cost[planner._src] + cost[planner._dst])
    m = planner.size * planner.size
    return csr_matrix((np.r_[w, w], (np.r_[planner._src, planner._dst],
                                      np.r_[planner._dst, planner._src])), shape=(m, m))


def _costs(planner, rng, kind):
    m = planner.size * planner.size
    if kind == "uniform":  # every cell alike: the most ties between equal paths
        return np.ones(m)
    if kind == "noise":
        return np.where(rng.random(m) < rng.uniform(0.05, 0.5), planner.penalty, 1.0)
    # discs of penalty cells, as round parked robots
    ij = np.indices((planner.size, planner.size)).reshape(2, -1).T
    cost = np.ones(m)
    for c in rng.uniform(0, planner.size, size=(int(rng.integers(1, 12)), 2)):
        cost[np.linalg.norm(ij - c, axis=1) < rng.uniform(2, 12)] = planner.penalty
    return cost


@pytest.fixture(scope="module")
def planner():
    return ParkedDetour(1, 1, extent_m=(-1.0, 5.0))  # a 61 × 61 grid keeps the test short


@pytest.mark.parametrize("kind", ["uniform", "noise", "discs"])
def test_full_and_bounded_searches_equal_scipys_bit_for_bit(planner, kind):
    rng = np.random.default_rng({"uniform": 0, "noise": 1, "discs": 2}[kind])
    m = planner.size * planner.size
    for trial in range(6):
        cost = _costs(planner, rng, kind)
        source = int(rng.integers(m))
        limit = np.inf if trial == 0 else float(rng.uniform(0.5, 30.0))
        want_d, want_p = dijkstra(scipy_graph(planner, cost), indices=source,
                                  return_predecessors=True, limit=limit)
        dist, pred = dijkstra_field(planner._grid, cost, source, limit)
        np.testing.assert_array_equal(dist, want_d)  # inf beyond the limit, as scipy's
        np.testing.assert_array_equal(pred, want_p)
        assert pred.dtype == want_p.dtype and pred[source] == NULL


def test_a_paused_search_settles_what_the_full_search_gives_and_finishes_to_it(planner):
    rng = np.random.default_rng(3)
    m = planner.size * planner.size
    for _ in range(4):
        cost = _costs(planner, rng, "discs")
        source, limit = int(rng.integers(m)), float(rng.uniform(3.0, 30.0))
        _, full = dijkstra(scipy_graph(planner, cost), indices=source, return_predecessors=True,
                           limit=limit)
        search = GridSearch(planner._grid, cost, source, limit)
        for node in rng.integers(m, size=25):
            node = int(node)
            reached = search.reaches(node)
            assert reached == (full[node] >= 0 or node == source)
            if reached:  # the whole path to the source is final
                while node != source:
                    assert search.pred[node] == full[node]
                    node = int(search.pred[node])
        assert not search.done or search.settled.sum() == (full >= 0).sum() + 1
        np.testing.assert_array_equal(search.finish(), full)
        assert search.done


def test_the_entry_pool_grows_without_changing_the_answer(planner):
    """The queue's entry pool starts small; a search that needs more room grows it, goes on,
    and gives the same field."""
    cost = _costs(planner, np.random.default_rng(4), "noise")
    search = GridSearch(planner._grid, cost, 0, np.inf)
    search._node, search._next = search._node[:17].copy(), search._next[:17].copy()
    _, want = dijkstra(scipy_graph(planner, cost), indices=0, return_predecessors=True)
    np.testing.assert_array_equal(search.finish(), want)
    assert search.done and search._node is None


def test_cost_bounds_from_the_caller_give_the_same_field(planner):
    """Looser bounds than the costs' own minimum and maximum only change the bucket width."""
    rng = np.random.default_rng(5)
    for bounds in [(1.0, planner.penalty), (0.25, 4 * planner.penalty)]:
        cost = _costs(planner, rng, "discs")
        _, want = dijkstra(scipy_graph(planner, cost), indices=7, return_predecessors=True)
        search = GridSearch(planner._grid, cost, 7, np.inf, cost_bounds=bounds)
        np.testing.assert_array_equal(search.finish(), want)


def test_bad_input_is_refused_with_the_field_and_value(planner):
    m = planner.size * planner.size
    with pytest.raises(ValueError, match=r"cost has shape \(5,\)"):
        GridSearch(planner._grid, np.ones(5), 0, 1.0)
    with pytest.raises(ValueError, match="must be finite and > 0"):
        GridSearch(planner._grid, np.zeros(m), 0, 1.0)
    with pytest.raises(ValueError, match=f"source={m} is not a cell"):
        GridSearch(planner._grid, np.ones(m), m, 1.0)


def test_grid_graph_reads_the_largest_row():
    indptr = np.array([0, 2, 5, 6])
    g = GridGraph.from_csr(indptr, np.array([1, 2, 0, 1, 2, 0]), np.ones(6))
    assert g.max_degree == 3 and g.indptr.dtype == np.int32 and g.indices.dtype == np.int32
