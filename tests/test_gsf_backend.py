"""The torch GSF backend against the shapely (GEOS) one, which is the oracle."""

import math

import numpy as np
import pytest
import shapely
import torch

from srl_mpc_tensordict.geometry import gsf
from srl_mpc_tensordict.geometry.gsf import (
    compute_gsf,
    convex_shortest_diff,
    nearest_and_contact,
    pair_distances,
    polygons_from_vertices,
)
from srl_mpc_tensordict.geometry.polygon import pad_polygons, random_polygon, to_world

SQUARE = np.array([[-0.5, -0.5], [0.5, -0.5], [0.5, 0.5], [-0.5, 0.5]])


def _posed(rng, center, radius=(0.1, 0.4)):
    """A random convex polygon (CCW) at a random heading about ``center``."""
    p = random_polygon(rng, avg_radius_range=radius)
    th = rng.uniform(-math.pi, math.pi)
    rot = np.array([[math.cos(th), -math.sin(th)], [math.sin(th), math.cos(th)]])
    return p @ rot.T + np.asarray(center)


def _random_pairs(seed=0):
    """Pairs (a, b) of every kind: random offsets (overlap or not), far apart, one inside the
    other, and touching-ish (moved onto each other along the shortest line)."""
    rng = np.random.default_rng(seed)
    pairs = []
    for _ in range(300):  # mixed: overlapping and disjoint
        ang, r = rng.uniform(-math.pi, math.pi), rng.uniform(0.0, 1.2)
        pairs.append((_posed(rng, (0, 0)), _posed(rng, (r * math.cos(ang), r * math.sin(ang)))))
    for _ in range(50):  # far apart
        pairs.append((_posed(rng, (0, 0)), _posed(rng, rng.uniform(-50, 50, 2))))
    for _ in range(50):  # containment, either way round
        big, small = _posed(rng, (0, 0), (0.8, 1.0)), _posed(rng, rng.uniform(-0.2, 0.2, 2),
                                                             (0.05, 0.1))
        pairs.append((big, small) if rng.random() < 0.5 else (small, big))
    for _ in range(100):  # touching-ish: b moved towards a by the distance (± a hair)
        a, b = _posed(rng, (0, 0)), _posed(rng, (1.5, 0.3))
        line = shapely.shortest_line(shapely.Polygon(a), shapely.Polygon(b))
        pa, pb = shapely.get_coordinates(line)
        pairs.append((a, b + (pa - pb) * (1 + rng.choice([-1e-6, -1e-12, 0.0, 1e-12]))))
    # Exactly touching along an edge and at a corner.
    pairs.append((SQUARE, SQUARE + [1.0, 0.0]))
    pairs.append((SQUARE, SQUARE + [1.0, 1.0]))
    return pairs


def _padded(polys, v):
    return torch.as_tensor(pad_polygons(polys, v))


@pytest.mark.parametrize("shift", [(0.0, 0.0), (17.3, -11.9)])
def test_convex_shortest_diff_matches_shapely(shift):
    pairs = [(p + shift, q + shift) for p, q in _random_pairs()]
    a = _padded([p for p, _ in pairs], 10)  # every polygon is padded (≤ 9 vertices)
    b = _padded([q for _, q in pairs], 12)
    diff, dist = convex_shortest_diff(a, b)
    ga = np.array([shapely.Polygon(p) for p, _ in pairs], dtype=object)
    gb = np.array([shapely.Polygon(q) for _, q in pairs], dtype=object)
    ref_d = shapely.distance(ga, gb)
    pts = shapely.get_coordinates(shapely.shortest_line(ga, gb)).reshape(-1, 2, 2)
    ref_diff = pts[:, 0] - pts[:, 1]
    assert np.abs(dist.numpy() - ref_d).max() < 1e-9
    assert torch.allclose(dist, diff.norm(dim=-1))
    # For disjoint convex sets the difference vector of the closest points is unique.
    far = ref_d > 1e-9
    assert np.abs(diff.numpy()[far] - ref_diff[far]).max() < 1e-9
    # Overlapping, contained or touching: zero, up to rounding for the touching-ish pairs.
    zero = torch.as_tensor(ref_d == 0.0)
    assert (dist[zero] < 1e-15).all() and (dist[zero] == 0).float().mean() > 0.98
    assert (dist[300 + 50:300 + 100] == 0).all() and (dist[-2:] == 0).all()  # containment, squares
    assert far.sum() > 250 and (ref_d == 0).sum() > 150, "both kinds are exercised"
    # Order of the pair: swapping a and b negates diff.
    diff_ba, dist_ba = convex_shortest_diff(b, a)
    assert torch.allclose(diff_ba, -diff, atol=1e-12) and torch.allclose(dist_ba, dist, atol=1e-12)
    # Chunking gives the same result.
    old = gsf._CHUNK_ELEMENTS
    try:
        gsf._CHUNK_ELEMENTS = (10 + 12) * 7  # 7 pairs a chunk
        diff_chunk, _ = convex_shortest_diff(a, b)
    finally:
        gsf._CHUNK_ELEMENTS = old
    assert torch.equal(diff_chunk, diff)


def test_convex_shortest_diff_analytic():
    a = _padded([SQUARE, SQUARE, SQUARE], 6)
    b = _padded([SQUARE + [3.0, 0.0], SQUARE + [0.3, 0.2], SQUARE * 0.2], 5)
    diff, dist = convex_shortest_diff(a, b)
    expected = torch.tensor([[-2.0, 0.0], [0.0, 0.0], [0.0, 0.0]], dtype=torch.float64)
    assert torch.allclose(diff, expected)
    assert torch.allclose(dist, torch.tensor([2.0, 0.0, 0.0], dtype=torch.float64))


def _scene(seed, b=3, n=9, t=3, m=0, v=10, w=11):
    """Robots with random footprints along straight, turning nominal trajectories (k = 0..T) in a
    2.5 m square (some overlap), optional obstacle parts, random rows and visibility."""
    rng = np.random.default_rng(seed)
    body = torch.as_tensor(np.stack([pad_polygons([random_polygon(rng) for _ in range(n)], v)
                                     for _ in range(b)]))
    k = torch.arange(t + 1, dtype=torch.float64)[None, None, :, None] * 0.3
    start = torch.as_tensor(np.c_[rng.uniform(0, 2.5, (b * n, 2)), rng.uniform(-3, 3, b * n)])
    vel = torch.as_tensor(np.c_[rng.uniform(-0.8, 0.8, (b * n, 2)), rng.uniform(-1, 1, b * n)])
    nom = start.view(b, n, 1, 3) + vel.view(b, n, 1, 3) * k
    world = to_world(body[:, :, None], nom)
    obs = None
    if m:
        obs = torch.as_tensor(np.stack([
            pad_polygons([_posed(rng, rng.uniform(0, 2.5, 2), (0.3, 0.8)) for _ in range(m)], w)
            for _ in range(b)]))
    rows = torch.as_tensor(rng.random((b, n)) < 0.85)
    visible = torch.as_tensor(rng.random((b, n, n + m)) < 0.8)
    return world, body, nom, obs, rows, visible


def _assert_same_gsf(g_ref, g):
    assert torch.equal(g.neighbor, g_ref.neighbor)
    assert torch.allclose(g.distance, g_ref.distance, rtol=0, atol=1e-9)
    assert torch.allclose(g.direction, g_ref.direction, rtol=0, atol=1e-9)


@pytest.mark.parametrize("m", [0, 4])
@pytest.mark.parametrize("signed", [False, True])
@pytest.mark.parametrize("horizon, use_visible", [(1, True), (2, False)])
def test_compute_gsf_torch_matches_shapely(m, signed, horizon, use_visible):
    overlaps = 0
    for seed in range(3):
        world, body, nom, obs, rows, visible = _scene(seed, m=m)
        kw = dict(n_neighbors=5, distance_horizon=horizon, signed_overlap=signed,
                  visible=visible if use_visible else None)
        ref = compute_gsf(world, body, nom, obs, rows, **kw)
        got = compute_gsf(world, body, nom, obs, rows, backend="torch", **kw)
        _assert_same_gsf(ref, got)
        assert (ref.neighbor >= 0).sum() > 50
        if m:
            assert (ref.neighbor >= world.shape[1]).any(), "obstacle parts are neighbours"
        overlaps += int(((ref.distance < 0) if signed else
                         ((ref.distance == 0) & (ref.neighbor >= 0)[..., None])).sum())
    assert overlaps > 0, "the overlap branch is exercised"


def test_compute_gsf_torch_builds_no_shapely(monkeypatch):
    world, body, nom, obs, rows, visible = _scene(7, m=3)
    ref = compute_gsf(world, body, nom, obs, rows, visible=visible, signed_overlap=True)
    monkeypatch.setattr(gsf, "shapely", None)  # any shapely call in gsf.py would fail
    got = compute_gsf(world, body, nom, obs, rows, visible=visible, signed_overlap=True,
                      robot_geoms=None, obstacle_geoms=None, backend="torch")
    _assert_same_gsf(ref, got)


def test_compute_gsf_torch_touching_squares():
    body = _padded([SQUARE, SQUARE], 5)[None]
    nom = torch.tensor([[[0, 0, 0], [1.0, 0, 0]]], dtype=torch.float64)
    nom = nom[:, :, None].expand(-1, -1, 4, -1)
    world = to_world(body[:, :, None], nom)
    rows = torch.ones(1, 2, dtype=torch.bool)
    g = compute_gsf(world, body, nom, None, rows, backend="torch")
    assert (g.distance[0, :, 0] == 0).all()
    assert torch.allclose(g.direction[0, 0, 0], torch.tensor([-1.0, 0.0], dtype=torch.float64))


def test_nearest_and_contact_torch_matches_shapely():
    world, _, _, obs, rows, _ = _scene(3, b=4, n=10, m=3)
    wv = world[:, :, 0]
    width = max(wv.shape[-2], obs.shape[-2])
    pad = lambda x: torch.cat([x, x[..., -1:, :].expand(*x.shape[:-2], width - x.shape[-2], 2)], -2)
    allv = torch.cat([pad(wv), pad(obs)], 1)
    geoms = polygons_from_vertices(allv.numpy())
    checked = 0
    for r in (None, rows):
        ref_near, ref_contact = nearest_and_contact(allv, geoms, 10, r)
        near, contact = nearest_and_contact(allv, None, 10, r, backend="torch")
        fin = torch.isfinite(ref_near)
        assert torch.equal(fin, torch.isfinite(near))
        assert torch.allclose(near[fin], ref_near[fin], rtol=0, atol=1e-9)
        assert torch.equal(contact, ref_contact)
        checked += int(ref_contact.sum())
    assert checked > 0 and not ref_contact.all()
    # Exactly touching squares are in contact.
    sq = to_world(_padded([SQUARE, SQUARE], 4)[None],
                  torch.tensor([[[0, 0, 0], [1.0, 0, 0]]], dtype=torch.float64))
    near, contact = nearest_and_contact(sq, None, 2, backend="torch")
    assert contact.all() and (near == 0).all()


@pytest.mark.parametrize("bad", ["geos", "Torch", ""])
def test_unknown_backend_is_refused(bad):
    world, body, nom, obs, rows, _ = _scene(0, b=1, n=3, t=2)
    match = rf"backend='{bad}'.*'shapely', 'torch'"
    with pytest.raises(ValueError, match=match):
        compute_gsf(world, body, nom, obs, rows, backend=bad)
    with pytest.raises(ValueError, match=match):
        nearest_and_contact(world[:, :, 0], None, 3, backend=bad)
    with pytest.raises(ValueError, match=match):
        pair_distances(None, torch.zeros(1, 3, dtype=torch.long), 3, backend=bad,
                       world_vertices=world[:, :, 0])


@pytest.mark.parametrize("scenario", ["random_polygon", "nonconvex"])
def test_env_with_the_torch_backend_observes_what_shapely_gives(scenario):
    """``Formulation.gsf_backend="torch"`` in a whole env: the same GSF observation as the
    default (shapely) one, step after step, on the same actions."""
    from srl_mpc_tensordict import keys as K
    from srl_mpc_tensordict.config import Formulation
    from srl_mpc_tensordict.envs import make_env

    envs = [make_env(scenario, n_robots=10, num_envs=2, seed=3,
                     formulation=Formulation(gsf_backend=backend))
            for backend in ("shapely", "torch")]
    tds = [env.reset() for env in envs]
    act = torch.tensor([0.6, 0.3]).expand(2, 10, 2).clone()
    for _ in range(8):
        for key in (K.GSF_NEIGHBOR, K.GSF_STATIC):
            assert torch.equal(tds[0].get(key), tds[1].get(key))
        for key in (K.GSF_DIRECTION, K.GSF_DISTANCE, K.OBS_GSF):
            torch.testing.assert_close(tds[1].get(key), tds[0].get(key), rtol=0, atol=1e-9)
        tds = [env.step(td.set(K.ACTION, act))["next"] for env, td in zip(envs, tds)]


def test_formulation_refuses_an_unknown_gsf_backend():
    from srl_mpc_tensordict.config import Formulation

    with pytest.raises(ValueError, match="gsf_backend='geos'.*allowed"):
        Formulation(gsf_backend="geos")
