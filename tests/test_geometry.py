"""Geometry against independent oracles: analytic cases, shapely, paper eq. dual_distance."""

import math

import numpy as np
import pytest
import shapely
import torch

from srl_mpc_tensordict.geometry import (
    circle_gsf,
    compute_gsf,
    nearest_and_contact,
    pad_polygons,
    polygons_from_vertices,
    random_polygon,
    separation_along,
    support_function_circle,
    support_function_polygon,
    to_world,
    validate_polygon,
)

SQUARE = np.array([[-0.5, -0.5], [0.5, -0.5], [0.5, 0.5], [-0.5, 0.5]])


def _gsf_for(states, feet, horizon=1, signed=False, obstacles=None):
    """GSFs for robots that stand still at ``states`` (B=1)."""
    body = torch.as_tensor(pad_polygons(feet))[None]
    st = torch.as_tensor(np.asarray(states, dtype=float))[None]
    nom = st[:, :, None].expand(-1, -1, horizon + 1, -1).clone()
    world = to_world(body[:, :, None], nom)
    obs = None if obstacles is None else torch.as_tensor(pad_polygons(obstacles))[None]
    rows = torch.ones(1, len(feet), dtype=torch.bool)
    return compute_gsf(world, body, nom, obs, rows, n_neighbors=5, signed_overlap=signed)


@pytest.mark.parametrize(
    "bad, match",
    [
        ([[0, 0], [1, 0]], ">= 3 vertices"),
        ([[0, 0], [0, 1], [1, 1], [1, 0]], "counter-clockwise"),
        ([[0, 0], [1, 0], [2, 0]], "zero area"),
        ([[0, 0], [2, 0], [1, 0.2], [1, 1]], "convex"),
        ([[0, 0], [1, 0], [float("nan"), 1]], "finite"),
        ([[0, 0], [1, 0], [2, 0], [1, 1]], "convex"),
    ],
)
def test_validate_polygon_rejects(bad, match):
    with pytest.raises(ValueError, match=match):
        validate_polygon(bad, "robot 3 footprint")


def test_random_polygon_matches_spec_ranges():
    rng = np.random.default_rng(0)
    counts = set()
    for _ in range(300):
        p = random_polygon(rng)
        validate_polygon(p)
        r = np.linalg.norm(p, axis=1)
        assert np.allclose(r, r[0]), "spikeyness 0: every vertex on one circle"
        assert 0.1 <= r[0] <= 0.4
        assert 4 <= len(p) <= 9
        counts.add(len(p))
    assert counts == set(range(4, 10))
    a, b = random_polygon(np.random.default_rng(5)), random_polygon(np.random.default_rng(5))
    assert np.array_equal(a, b)


def test_two_axis_aligned_squares_analytic():
    g = _gsf_for([[0, 0, 0], [3, 0, 0]], [SQUARE, SQUARE])
    assert g.neighbor[0, 0, 0] == 1 and (g.neighbor[0, 0, 1:] == -1).all()
    assert torch.allclose(g.distance[0, 0, 0], torch.tensor([2.0], dtype=torch.float64))
    # Direction from the neighbour (at +x) to the ego: −x.
    assert torch.allclose(g.direction[0, 0, 0, 0], torch.tensor([-1.0, 0.0], dtype=torch.float64))
    assert torch.allclose(g.direction[0, 1, 0, 0], torch.tensor([1.0, 0.0], dtype=torch.float64))


def test_rotated_square_vertex_distance():
    rot = [[0, 0, math.pi / 4], [3, 0, 0]]
    g = _gsf_for(rot, [SQUARE, SQUARE])
    assert math.isclose(float(g.distance[0, 0, 0, 0]), 3 - 0.5 - math.sqrt(0.5), abs_tol=1e-9)


def test_touching_and_overlapping_pairs():
    g = _gsf_for([[0, 0, 0], [1, 0, 0]], [SQUARE, SQUARE])  # touching
    assert float(g.distance[0, 0, 0, 0]) == 0.0
    assert torch.allclose(g.direction[0, 0, 0, 0], torch.tensor([-1.0, 0.0], dtype=torch.float64))
    g = _gsf_for([[0, 0, 0], [0.6, 0.0, 0]], [SQUARE, SQUARE], signed=True)  # overlap 0.4 m
    assert torch.allclose(g.direction[0, 0, 0, 0], torch.tensor([-1.0, 0.0], dtype=torch.float64))
    assert math.isclose(float(g.distance[0, 0, 0, 0]), -0.4, abs_tol=1e-9)
    g = _gsf_for([[0, 0, 0], [0.6, 0.0, 0]], [SQUARE, SQUARE], signed=False)
    assert float(g.distance[0, 0, 0, 0]) == 0.0
    world = to_world(torch.as_tensor(np.stack([SQUARE, SQUARE]))[None],
                     torch.tensor([[[0, 0, 0], [1.0, 0, 0]]], dtype=torch.float64))
    geoms = polygons_from_vertices(world.numpy())
    nearest, contact = nearest_and_contact(world, geoms, 2)
    assert contact.all() and (nearest == 0).all()


def test_circle_closed_form_and_support_functions():
    mu, d = circle_gsf(torch.tensor([0.0, 0.0]), torch.tensor(0.5), torch.tensor([3.0, 4.0]),
                       torch.tensor(1.0))
    assert torch.allclose(mu, torch.tensor([-0.6, -0.8])) and math.isclose(float(d), 3.5)
    disc = shapely.Point(0, 0).buffer(0.5, 256)
    other = shapely.Point(3, 4).buffer(1.0, 256)
    assert math.isclose(shapely.distance(disc, other), 3.5, abs_tol=1e-3)
    xi = torch.tensor([[0.3, -0.7], [1.0, 2.0]])
    assert torch.allclose(support_function_circle(torch.tensor(2.0), xi), 2 * xi.norm(dim=-1))
    verts = torch.as_tensor(SQUARE)
    expected = torch.tensor([max(v @ x for v in SQUARE) for x in xi.double().numpy()])
    assert torch.allclose(support_function_polygon(verts, xi.double()), expected)


def test_random_pairs_match_shapely_and_dual_identity():
    """d̄ equals shapely's distance, and d̄ = Φ(μ̄) = max_μ Φ(μ) (paper eq. dual_distance)."""
    rng = np.random.default_rng(1)
    n = 12
    feet = [random_polygon(rng) for _ in range(n)]
    states = np.c_[rng.uniform(0, 4, (n, 2)), rng.uniform(-math.pi, math.pi, n)]
    g = _gsf_for(states, feet)
    body = torch.as_tensor(pad_polygons(feet))
    st = torch.as_tensor(states)
    world = to_world(body, st)
    polys = [shapely.Polygon(w) for w in world.numpy()]
    checked = 0
    for i in range(n):
        ref = sorted((shapely.distance(polys[i], polys[j]), j) for j in range(n) if j != i)[:5]
        got = g.neighbor[0, i].tolist()
        # Ties (several overlapping neighbours at distance 0) may come in any order.
        assert [shapely.distance(polys[i], polys[j]) for j in got] == pytest.approx([d for d, _ in ref])
        for slot, j in enumerate(got):
            d_ref = shapely.distance(polys[i], polys[j])
            d = float(g.distance[0, i, slot, 0])
            assert math.isclose(d, d_ref, abs_tol=1e-9)
            if d_ref > 1e-6:
                mu = g.direction[0, i, slot, 0]
                assert math.isclose(float(mu.norm()), 1.0, abs_tol=1e-9)
                phi = separation_along(mu, body[i], st[i], world[j])
                assert math.isclose(float(phi), d_ref, abs_tol=1e-7)
                # No other direction separates more (maximum of Φ over the unit circle).
                ang = torch.linspace(0, 2 * math.pi, 721, dtype=torch.float64)
                mus = torch.stack([ang.cos(), ang.sin()], -1)
                phis = separation_along(mus, body[i].expand(721, -1, -1), st[i].expand(721, -1),
                                        world[j].expand(721, -1, -1))
                assert float(phis.max()) <= d_ref + 1e-9
                # Direction sign: moving the ego along μ̄ increases the distance.
                moved = shapely.affinity.translate(polys[i], *(0.05 * mu.numpy()))
                assert shapely.distance(moved, polys[j]) > d_ref
                checked += 1
    assert checked > 30


def test_obstacles_are_neighbours_with_index_after_robots():
    obstacle = np.array([[2.0, -1.0], [3.0, -1.0], [3.0, 1.0], [2.0, 1.0]])
    g = _gsf_for([[0, 0, 0], [0, 5, 0]], [SQUARE, SQUARE], obstacles=[obstacle])
    assert g.neighbor[0, 0, 0] == 2  # robots 0..1, then the obstacle part
    assert math.isclose(float(g.distance[0, 0, 0, 0]), 1.5, abs_tol=1e-9)


def test_polygons_from_vertices_are_shapelys_bit_for_bit():
    """polygons_from_vertices gives shapely.polygons' geometries: the same closed rings,
    coordinate for coordinate, and so the same GEOS distances (padded footprints included)."""
    rng = np.random.default_rng(7)
    feet = pad_polygons([random_polygon(rng) for _ in range(24)])  # (24, V, 2), padded
    states = np.c_[rng.uniform(0, 10, (24, 2)), rng.uniform(-math.pi, math.pi, 24)]
    world = to_world(torch.as_tensor(feet), torch.as_tensor(states)).numpy().reshape(2, 3, 4, -1, 2)
    ours = polygons_from_vertices(world)
    ref = shapely.polygons(np.ascontiguousarray(world))
    assert ours.shape == ref.shape == (2, 3, 4)
    assert np.array_equal(shapely.get_coordinates(ours.ravel()), shapely.get_coordinates(ref.ravel()))
    assert shapely.equals_exact(ours, ref, tolerance=0.0).all()
    a, b = ours.ravel()[:12], ours.ravel()[12:]
    assert np.array_equal(shapely.distance(a, b), shapely.distance(ref.ravel()[:12], ref.ravel()[12:]))
    assert polygons_from_vertices(world[:0]).shape == (0, 3, 4)
