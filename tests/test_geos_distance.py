"""The compiled GEOS distance against shapely (GEOS itself), which is the oracle: every answer
must be the same double, not merely close."""

import math

import numpy as np
import pytest
import shapely
import torch

from srl_mpc_tensordict.geometry import geos_distance as gd
from srl_mpc_tensordict.geometry.gsf import (
    compute_gsf,
    nearest_and_contact,
    object_vertex_counts,
    polygons_from_vertices,
)
from srl_mpc_tensordict.geometry.polygon import pad_polygons, random_polygon, to_world

SQUARE = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])


def _geos(a, b, na=None, nb=None):
    """shapely's distances and shortest-line vectors (a's point − b's point) of the pairs."""
    def polys(x, n):
        if n is None:
            return shapely.polygons(np.ascontiguousarray(x))
        return np.array([shapely.polygons(np.ascontiguousarray(x[k, :n[k]])) for k in range(len(x))])
    pa, pb = polys(a, na), polys(b, nb)
    xy = shapely.get_coordinates(shapely.shortest_line(pa, pb)).reshape(-1, 2, 2)
    return shapely.distance(pa, pb), xy[:, 0] - xy[:, 1]


def _assert_geos(a, b, na=None, nb=None):
    d_ref, v_ref = _geos(a, b, na, nb)
    v, d = gd.polygon_shortest_diff(a, b, na, nb)
    assert np.array_equal(d, d_ref), np.nonzero(d != d_ref)[0][:5]
    assert np.array_equal(v, v_ref), np.nonzero((v != v_ref).any(-1))[0][:5]
    assert np.array_equal(gd.polygon_distance(a, b, na, nb), d_ref)
    return d_ref


def _placed(rng, feet, n, spread):
    """n footprints drawn from ``feet`` (F, V, 2) at random headings and positions."""
    idx = rng.integers(0, len(feet), n)
    th = rng.uniform(-math.pi, math.pi, n)
    rot = np.stack([np.stack([np.cos(th), -np.sin(th)], -1), np.stack([np.sin(th), np.cos(th)], -1)], -2)
    return np.einsum("nij,nvj->nvi", rot, feet[idx]) + rng.uniform(3.0, 3.0 + spread, (n, 1, 2))


@pytest.mark.parametrize("spread", [0.5, 1.0, 2.0, 6.0])
def test_random_footprints_bit_for_bit(spread):
    rng = np.random.default_rng(int(spread * 10))
    feet = pad_polygons([random_polygon(rng) for _ in range(200)])  # padded by repetition
    a, b = _placed(rng, feet, 4000, spread), _placed(rng, feet, 4000, spread)
    d = _assert_geos(a, b)
    assert (d == 0).any() and (d > 0).any()


def test_touching_contained_and_hairline_pairs():
    rng = np.random.default_rng(3)
    n = 3000
    th = rng.uniform(0, 2 * math.pi, n)
    rot = np.stack([np.stack([np.cos(th), -np.sin(th)], -1), np.stack([np.sin(th), np.cos(th)], -1)], -2)
    a = np.einsum("nij,vj->nvi", rot, np.array([[0, 0], [1, 0], [0.3, 0.8]])) + 5.0
    e = a[:, 1] - a[:, 0]
    normal = np.stack([e[:, 1], -e[:, 0]], -1) / np.linalg.norm(e, axis=-1, keepdims=True)
    for gap in (0.0, 1e-17, 1e-15, 1e-12, 1e-9, 1e-6):
        shared_edge = np.stack([a[:, 1], a[:, 0], a[:, 0] + 0.5 * e + 0.8 * normal], 1)
        _assert_geos(a, shared_edge + normal[:, None] * gap)
        _assert_geos(a, a + e[:, None] * (1 + gap))  # a vertex on a vertex
    centre = a.mean(1, keepdims=True)
    small = (a - centre) * 0.5 + centre
    assert (_assert_geos(a, small) == 0).all() and (_assert_geos(small, a) == 0).all()
    assert (_assert_geos(a, a.copy()) == 0).all()


def test_undecided_orientations_are_answered_by_geos():
    """Unit squares on a half-metre grid: collinear edges and shared corners, where GEOS's
    floating-point filter cannot decide and GEOS itself answers."""
    rng = np.random.default_rng(0)
    oa, ob = rng.integers(-4, 5, (4000, 2)) * 0.5, rng.integers(-4, 5, (4000, 2)) * 0.5
    a, b = SQUARE[None] + oa[:, None], SQUARE[None] + ob[:, None]
    assert gd._run(a, b)[:, 3].sum() > 0, "the fallback is exercised"
    _assert_geos(a, b)
    padded = np.concatenate([SQUARE, SQUARE[-1:].repeat(3, 0)])
    _assert_geos(padded[None] + oa[:, None], padded[None] + ob[:, None])


def test_vertex_counts_select_each_ring():
    rng = np.random.default_rng(5)
    feet = pad_polygons([random_polygon(rng) for _ in range(50)], 12)
    a, b = _placed(rng, feet, 2000, 1.5), _placed(rng, feet, 2000, 1.5)
    na, nb = rng.integers(9, 13, 2000), rng.integers(9, 13, 2000)  # extra padding or not
    _assert_geos(a, b, na, nb)


@pytest.mark.parametrize("a_shape, b_shape, counts, match", [
    ((5, 4, 2), (4, 4, 2), None, r"\(P, V, 2\) and \(P, W, 2\).*\(5, 4, 2\) and \(4, 4, 2\)"),
    ((5, 4, 3), (5, 4, 2), None, r"vertex arrays"),
    ((5, 4, 2), (5, 4, 2), (np.full(5, 2), None), r"na: vertex counts must be \(5,\) in \[3, 4\]"),
    ((5, 4, 2), (5, 4, 2), (None, np.full(5, 5)), r"nb: vertex counts must be \(5,\) in \[3, 4\]"),
    ((5, 4, 2), (5, 4, 2), (np.full(3, 4), None), r"na: .*got shape \(3,\)"),
])
def test_bad_input_is_refused(a_shape, b_shape, counts, match):
    with pytest.raises(ValueError, match=match):
        gd.polygon_distance(np.zeros(a_shape), np.zeros(b_shape), *(counts or (None, None)))


@pytest.mark.filterwarnings("ignore:invalid value encountered:RuntimeWarning")
def test_non_finite_vertices_raise_as_geos_does():
    a = np.array([[[0.0, 0.0], [1.0, 0.0], [np.nan, 1.0]]])
    b = np.array([[[3.0, 0.0], [4.0, 0.0], [4.0, 1.0]]])
    with pytest.raises(shapely.errors.GEOSException, match="NaN/Inf"):
        shapely.distance(shapely.polygons(a), shapely.polygons(b))
    with pytest.raises(shapely.errors.GEOSException, match="NaN/Inf"):
        gd.polygon_distance(a, b)


def _scene(seed, b=3, n=12, m=3, t=4):
    rng = np.random.default_rng(seed)
    body = torch.as_tensor(pad_polygons([random_polygon(rng) for _ in range(b * n)], 9)).view(b, n, 9, 2)
    start = torch.as_tensor(np.c_[rng.uniform(0, 4, (b * n, 2)), rng.uniform(-3, 3, b * n)]).view(b, n, 3)
    step = torch.as_tensor(rng.uniform(-0.1, 0.1, (b, n, t, 3)))
    nom = torch.cat([start[:, :, None], start[:, :, None] + step.cumsum(2)], 2)
    world = to_world(body[:, :, None], nom)
    obs = torch.as_tensor(pad_polygons([random_polygon(rng, (4, 6), (0.3, 0.5)) + rng.uniform(0, 4, 2)
                                        for _ in range(b * m)], 6)).view(b, m, 6, 2)
    rows = torch.as_tensor(rng.random((b, n)) < 0.9)
    return world, body, nom, obs, rows


@pytest.mark.parametrize("signed", [False, True])
def test_compute_gsf_compiled_equals_shapely_objects(signed):
    """The env's path (vertex tensors, no shapely objects) against shapely on the polygons,
    robot footprints (V = 9) and obstacle parts (W = 6) alike."""
    for seed in range(3):
        world, body, nom, obs, rows = _scene(seed)
        kw = dict(n_neighbors=5, distance_horizon=2, signed_overlap=signed)
        ref = compute_gsf(world, body, nom, obs, rows, robot_geoms=polygons_from_vertices(world.numpy()),
                          obstacle_geoms=polygons_from_vertices(obs.numpy()), **kw)
        got = compute_gsf(world, body, nom, obs, rows, **kw)
        assert torch.equal(got.neighbor, ref.neighbor)
        assert torch.equal(got.direction, ref.direction) and torch.equal(got.distance, ref.distance)
        assert (ref.neighbor >= world.shape[1]).any() and (ref.distance[..., 0] == 0).any()


def test_nearest_and_contact_compiled_equals_shapely_objects():
    world, _, _, obs, rows = _scene(11, b=4, n=10)
    wv = world[:, :, 0]
    pad = lambda x: torch.cat([x, x[..., -1:, :].expand(*x.shape[:-2], 9 - x.shape[-2], 2)], -2)
    allv = torch.cat([wv, pad(obs)], 1)  # obstacles padded to the robots' 9 vertices
    geoms = np.concatenate([polygons_from_vertices(wv.numpy()), polygons_from_vertices(obs.numpy())], 1)
    counts = object_vertex_counts(10, 9, 3, 6)
    for r in (None, rows):
        ref = nearest_and_contact(allv, geoms, 10, r)
        got = nearest_and_contact(allv, None, 10, r, n_vertices=counts)
        assert torch.equal(got[0], ref[0]) and torch.equal(got[1], ref[1])
    assert ref[1].any() and not ref[1].all()


@pytest.mark.slow
def test_a_million_pairs_bit_for_bit_including_hairline_contacts():
    """3–12-vertex footprints far from the origin and in hairline contact (moved onto each other
    along GEOS's shortest line, ± up to 1e-9 m): every distance and vector is GEOS's."""
    rng = np.random.default_rng(12345)
    feet = pad_polygons([random_polygon(rng, (3, 12), (0.05, 0.8)) for _ in range(2000)])
    for lo in (0.0, 100.0):
        a, b = _placed(rng, feet, 250_000, 1.2) + lo, _placed(rng, feet, 250_000, 1.2) + lo
        _assert_geos(a, b)
        _, v = _geos(a, b)
        hair = rng.choice([-1e-9, -1e-13, 0.0, 1e-13, 1e-9], len(a))[:, None]
        _assert_geos(a, b + (v * (1 + hair))[:, None])
