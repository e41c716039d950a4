"""Geometric separation features (GSFs, SPEC §3) and collision checks, vectorised with shapely 2.

Objects of one world are indexed robots first (``0..N-1``) then static obstacle parts
(``N..N+M-1``). With the default ``backend="shapely"`` every exact distance is GEOS's: from the
vertex tensors through ``geos_distance`` (GEOS's algorithm compiled, bit for bit, no shapely
objects), or from shapely itself (``shapely.distance`` / ``shapely.shortest_line``) where the
caller passes shapely polygons. ``backend="torch"`` computes the same quantities up to rounding
from the padded vertex tensors (:func:`convex_shortest_diff`). Either way torch prunes pairs that
cannot be among the K closest, using bounding discs about each polygon's vertex centroid (inside
a convex polygon, so the centroid distance is an upper bound and centroid distance minus both
radii a lower bound).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import shapely
import torch

from .geos_distance import polygon_distance, polygon_shortest_diff
from .polygon import separation_along

BACKENDS = ("shapely", "torch")
_CHUNK_ELEMENTS = 1 << 14  # convex_shortest_diff's edges per chunk (small temporaries are faster)


@dataclass
class GSF:
    """GSFs of every robot against its K closest objects, for prediction steps k = 1..T.

    Attributes:
        neighbor: ``(B, N, K)`` int64 object index, closest first (at the distance horizon), −1 = pad.
        direction: ``(B, N, K, T, 2)`` unit μ̄ from the neighbour set to the ego set (0 for pads).
        distance: ``(B, N, K, T)`` d̄ [m] (0 for pads; ≤ 0 on overlap, see ``compute_gsf``).
    """

    neighbor: torch.Tensor
    direction: torch.Tensor
    distance: torch.Tensor


def polygons_from_vertices(world_vertices: np.ndarray) -> np.ndarray:
    """Shapely polygons from ``(..., V, 2)`` world vertices; returns an object array of shape (...)."""
    flat = np.ascontiguousarray(world_vertices.reshape(-1, *world_vertices.shape[-2:]))
    return shapely.polygons(flat).reshape(world_vertices.shape[:-2])


def _check_backend(backend: str) -> None:
    if backend not in BACKENDS:
        raise ValueError(f"backend={backend!r} is not one of {BACKENDS}")


def _lowest(p: torch.Tensor) -> torch.Tensor:
    """``(P, 1)`` index of the lowest, then leftmost vertex of ``(2, P, V)`` polygons."""
    y = p[1]
    return p[0].masked_fill(y > y.amin(-1, keepdim=True), math.inf).argmin(-1, keepdim=True)


def convex_shortest_diff(a: torch.Tensor, b: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Shortest line between P pairs of convex polygons, vectorised (the torch backend's GEOS).

    The closest points' difference is the point of the Minkowski difference A ⊕ (−B) nearest the
    origin. That polygon's boundary is both polygons' edges sorted by angle, walked from the sum
    of their lowest (then leftmost) vertices, so this is the minimum over Va + Vb point–segment
    distances; the origin inside or on it means overlap, containment or touching (0). Pairs go
    in chunks of ``_CHUNK_ELEMENTS`` edges. Agrees with GEOS to rounding (~1e-14 m at 20 m from
    the origin); pairs that touch to within rounding may come out 0 where GEOS gives ~1e-17 m,
    or the other way round.

    Args:
        a: ``(P, Va, 2)`` vertices [m] of convex counter-clockwise polygons, padded by repeating a
            vertex (zero-length edges add nothing to the boundary).
        b: ``(P, Vb, 2)`` the same for the other polygon of each pair.

    Returns:
        diff ``(P, 2)`` [m] closest point on ``a`` − closest point on ``b`` (the zero vector where
        the polygons intersect or touch) and dist ``(P,)`` [m] its norm.
    """
    p = a.shape[0]
    step = max(1, _CHUNK_ELEMENTS // (a.shape[1] + b.shape[1]))
    if p > step:
        parts = [convex_shortest_diff(a[s:s + step], b[s:s + step]) for s in range(0, p, step)]
        return torch.cat([d for d, _ in parts]), torch.cat([n for _, n in parts])
    pa = a.permute(2, 0, 1).contiguous()  # (2, P, Va): x and y planes of A
    pb = b.permute(2, 0, 1).neg()  # (2, P, Vb): −B
    start = (pa.gather(2, _lowest(pa).expand(2, -1, -1))
             + pb.gather(2, _lowest(pb).expand(2, -1, -1)))  # (2, P, 1)
    e = torch.cat([pa.roll(-1, 2) - pa, pb.roll(-1, 2) - pb], 2)  # (2, P, Va + Vb) edges
    # Angles in [0, 2π); an edge leaving a lowest-leftmost vertex has dy ≥ 0, so it sorts first.
    ang = torch.atan2(e[1], e[0])
    ang = ang + (ang < 0) * (2 * math.pi)
    e = e.gather(2, ang.argsort(-1).expand(2, -1, -1))
    v = e.cumsum(2).sub_(e).add_(start)  # boundary vertex k = start + Σ_{l<k} e_l
    outside = (e[1] * v[0] < e[0] * v[1]).any(-1)  # the origin is right of some CCW edge
    ee = (e * e).sum(0).clamp_min_(torch.finfo(e.dtype).tiny)
    t = (v * e).sum(0).div_(ee).neg_().clamp_(0.0, 1.0)
    q = v.addcmul_(t, e)  # each edge's point nearest the origin
    d2, best = (q * q).sum(0).min(-1, keepdim=True)
    diff = torch.where(outside[:, None], q.gather(2, best.expand(2, -1, -1))[:, :, 0].T, 0.0)
    return diff, torch.where(outside, d2[:, 0].sqrt(), 0.0)


def _step_world(robot_world: torch.Tensor, obstacle_world: torch.Tensor | None) -> torch.Tensor:
    """``(B, N + M, T+1, max(V, W), 2)`` world vertices of all objects per step (static obstacles
    repeat across steps), each padded by repeating its last vertex; detached, as shapely's."""
    robot_world = robot_world.detach()
    if obstacle_world is None or not obstacle_world.shape[1]:
        return robot_world
    obstacle_world = obstacle_world.detach()
    t1, v, w = robot_world.shape[2], robot_world.shape[-2], obstacle_world.shape[-2]
    width = max(v, w)
    pad = lambda x: torch.cat([x, x[..., -1:, :].expand(*x.shape[:-2], width - x.shape[-2], 2)], -2)
    obs = pad(obstacle_world)[:, :, None].expand(-1, -1, t1, -1, -1)
    return torch.cat([pad(robot_world), obs], 1)


def _bounding_discs(world_vertices: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    center = world_vertices.mean(-2)
    radius = (world_vertices - center[..., None, :]).norm(dim=-1).amax(-1)
    return center, radius


def _candidate_pairs(
    center: torch.Tensor,
    radius: torch.Tensor,
    n_robots: int,
    keep: int,
    rows: torch.Tensor,
    visible: torch.Tensor | None = None,
) -> torch.Tensor:
    """Pairs (b, i, j) whose exact distance may be among the ``keep`` smallest for robot i.

    Args:
        center, radius: ``(B, O, 2)``, ``(B, O)`` bounding discs of all O objects.
        n_robots: N (rows are robots 0..N-1).
        keep: how many closest objects are wanted per robot.
        rows: ``(B, N)`` bool, robots to compute for.
        visible: ``(B, N, O)`` bool, objects each robot may pair with (default all).

    Returns:
        ``(P, 3)`` int64 indices (b, i, j), j ≠ i.
    """
    b, o = center.shape[:2]
    cdist = torch.cdist(center[:, :n_robots], center)  # (B, N, O)
    eye = torch.zeros(b, n_robots, o, dtype=torch.bool, device=center.device)
    eye[:, torch.arange(n_robots), torch.arange(n_robots)] = True
    hidden = eye if visible is None else eye | ~visible
    ub = cdist.masked_fill(hidden, float("inf"))
    lb = cdist - radius[:, :n_robots, None] - radius[:, None, :]
    k = min(keep, o - 1)
    if k <= 0:
        return torch.zeros(0, 3, dtype=torch.long)
    kth = ub.topk(k, dim=-1, largest=False).values[..., -1:]
    cand = (lb <= kth) & ~hidden & rows[..., None]
    return cand.nonzero()


def pair_distances(
    geoms: np.ndarray | None, pairs: torch.Tensor, n_objects: int, backend: str = "shapely",
    world_vertices: torch.Tensor | None = None, n_vertices: np.ndarray | None = None,
) -> np.ndarray | torch.Tensor:
    """Exact distances [m] for pairs (b, i, j) of objects.

    ``backend="shapely"``: a ``(P,)`` numpy array of GEOS's distances, from the ``(B, O)``
    geometry array ``geoms`` with shapely, or (``geoms`` None) from the ``(B, O, V, 2)``
    ``world_vertices`` with the compiled GEOS (object o is its first ``n_vertices[o]`` vertices,
    default all V: the rings the polygons were built from). ``backend="torch"``: a ``(P,)``
    tensor from ``world_vertices`` (``geoms`` unused)."""
    _check_backend(backend)
    b, i, j = pairs.unbind(-1)
    if backend == "torch":
        return convex_shortest_diff(world_vertices[b, i], world_vertices[b, j])[1]
    if geoms is None:
        counts = (None, None) if n_vertices is None else (n_vertices[i.numpy()], n_vertices[j.numpy()])
        wv = world_vertices.detach()
        return polygon_distance(wv[b, i].numpy(), wv[b, j].numpy(), *counts)
    idx = pairs.cpu().numpy()
    return shapely.distance(geoms[idx[:, 0], idx[:, 1]], geoms[idx[:, 0], idx[:, 2]])


def object_vertex_counts(n_robots: int, robot_v: int, n_obstacles: int, obstacle_w: int):
    """(N + M,) int64: how many of an object's padded vertices are its own (robots V, obstacle
    parts W), i.e. the rings their shapely polygons are built from."""
    return np.r_[np.full(n_robots, robot_v), np.full(n_obstacles, obstacle_w)].astype(np.int64)


def nearest_and_contact(
    world_vertices: torch.Tensor,
    geoms: np.ndarray | None,
    n_robots: int,
    rows: torch.Tensor | None = None,
    backend: str = "shapely",
    n_vertices: np.ndarray | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Current distance of each robot to its nearest object, and which robots touch one.

    Args:
        world_vertices: ``(B, O, V, 2)`` world vertices [m] of all objects (robots first), padded
            to V by repeating each polygon's last vertex.
        geoms: ``(B, O)`` the same as shapely polygons, or None: GEOS's distances then come from
            ``world_vertices`` through the compiled GEOS (unused with ``"torch"``).
        n_robots: N.
        rows: ``(B, N)`` bool robots to evaluate (default all).
        backend: ``"shapely"`` (GEOS) or ``"torch"`` (:func:`convex_shortest_diff` on
            ``world_vertices``); the same up to rounding, so contact can differ only for pairs
            touching to within ~1e-16 m.
        n_vertices: optional ``(O,)`` own vertex count of each object (see
            :func:`object_vertex_counts`; default all V).

    Returns:
        nearest ``(B, N)`` [m] (inf where not evaluated or no other object) and contact ``(B, N)``
        bool (polygon intersection, touching counts).
    """
    _check_backend(backend)
    b = world_vertices.shape[0]
    rows = torch.ones(b, n_robots, dtype=torch.bool) if rows is None else rows
    center, radius = _bounding_discs(world_vertices)
    pairs = _candidate_pairs(center, radius, n_robots, 1, rows)
    nearest = torch.full((b, n_robots), float("inf"), dtype=world_vertices.dtype)
    if len(pairs):
        d = torch.as_tensor(pair_distances(geoms, pairs, world_vertices.shape[1], backend,
                                           world_vertices, n_vertices), dtype=nearest.dtype)
        flat = nearest.view(-1)
        flat.scatter_reduce_(0, pairs[:, 0] * n_robots + pairs[:, 1], d, reduce="amin")
    return nearest, nearest <= 0.0


def _rank(geoms, rob_center, rob_radius, obs_center, obs_radius, n, k_keep, rows, visible,
          distance_horizon, backend: str = "shapely", world: torch.Tensor | None = None,
          n_vertices: np.ndarray | None = None) -> torch.Tensor:
    """(B, N, N + M) each robot's minimum exact distance to each candidate object over steps
    k = 1..``distance_horizon`` (inf for objects pruned as never among its ``k_keep`` closest),
    from ``geoms`` (B, O, T+1) polygons (``"shapely"`` with shapely) or ``world``
    (B, O, T+1, V, 2) vertices (``"shapely"`` compiled, with ``n_vertices``, or ``"torch"``)."""
    b, o = (world if geoms is None else geoms).shape[:2]
    rank = torch.full((b, n, o), float("inf"), dtype=rob_center.dtype)
    for k in range(1, distance_horizon + 1):
        center = rob_center[:, :, k]
        radius = rob_radius[:, :, k]
        if obs_center is not None:
            center = torch.cat([center, obs_center], 1)
            radius = torch.cat([radius, obs_radius], 1)
        pairs = _candidate_pairs(center, radius, n, k_keep, rows, visible)
        if not len(pairs):
            continue
        d = pair_distances(None if geoms is None else geoms[:, :, k], pairs, o, backend,
                           None if world is None else world[:, :, k], n_vertices)
        d = torch.as_tensor(d, dtype=rank.dtype)
        cur = rank[pairs[:, 0], pairs[:, 1], pairs[:, 2]]
        rank[pairs[:, 0], pairs[:, 1], pairs[:, 2]] = torch.minimum(cur, d)
    return rank


def _shortest_lines(geoms, bi, ii, jj, o: int, dtype, backend: str = "shapely",
                    world: torch.Tensor | None = None, n_vertices: np.ndarray | None = None
                    ) -> torch.Tensor:
    """(P, T, 2) ego point − neighbour point of the shortest line for each pair (bi, ii, jj) at
    steps k = 1..T: GEOS's (``"shapely"``), from ``geoms`` (B, O, T+1) polygons with shapely or
    from ``world`` (B, O, T+1, V, 2) vertices (own counts ``n_vertices``) with the compiled GEOS;
    or :func:`convex_shortest_diff`'s on ``world`` (``"torch"``)."""
    # Most kNN relations are mutual and the shortest line of (i, j) is that of (j, i) reversed:
    # solve each unordered pair once.
    lo, hi = torch.minimum(ii, jj), torch.maximum(ii, jj)
    codes, inverse = torch.unique((bi * o + lo) * o + hi, return_inverse=True)
    sign = torch.where(ii == lo, 1.0, -1.0).to(dtype)[:, None, None]
    if geoms is None:  # on the vertices: torch, or GEOS compiled
        horizon, v = world.shape[2] - 1, world.shape[-2]
        ub, ua, uc = codes // (o * o), (codes // o) % o, codes % o
        ks = torch.arange(1, horizon + 1, device=world.device)
        ego = world[ub[:, None], ua[:, None], ks[None, :]].reshape(-1, v, 2)  # (U·T, V, 2)
        nbr = world[ub[:, None], uc[:, None], ks[None, :]].reshape(-1, v, 2)
        if backend == "torch":
            diff = convex_shortest_diff(ego, nbr)[0]
        else:
            counts = (None, None) if n_vertices is None else (
                np.repeat(n_vertices[ua.numpy()], horizon), np.repeat(n_vertices[uc.numpy()], horizon))
            diff = torch.as_tensor(polygon_shortest_diff(ego.numpy(), nbr.numpy(), *counts)[0])
        return diff.to(dtype).view(len(codes), horizon, 2)[inverse] * sign
    horizon = geoms.shape[2] - 1
    ub = (codes // (o * o)).numpy()
    ua = ((codes // o) % o).numpy()
    uc = (codes % o).numpy()
    ks = np.arange(1, horizon + 1)
    ego = geoms[ub[:, None], ua[:, None], ks[None, :]]  # (U, T)
    nbr = geoms[ub[:, None], uc[:, None], ks[None, :]]
    lines = shapely.shortest_line(ego.ravel(), nbr.ravel())
    pts = torch.as_tensor(shapely.get_coordinates(lines), dtype=dtype).view(len(codes), horizon, 2, 2)
    return (pts[:, :, 0] - pts[:, :, 1])[inverse] * sign


def _overlap_features(overlap, mu, dist, bi, ii, jj, n, rob_center, obs_center, signed_overlap,
                      nominal_states, robot_body, robot_world, obstacle_world) -> None:
    """Overlapping or touching pairs (``overlap`` (P, T) bool): μ̄ = the normalised centroid
    difference, d̄ = Φ(μ̄) ≤ 0 with ``signed_overlap``, else 0 (``mu``, ``dist`` in place)."""
    dtype = mu.dtype
    p_idx, k_idx = overlap.nonzero(as_tuple=True)
    ego_c = rob_center[bi[p_idx], ii[p_idx], k_idx + 1]
    j_o = jj[p_idx]
    is_rob = j_o < n
    nbr_c = torch.empty_like(ego_c)
    if is_rob.any():
        nbr_c[is_rob] = rob_center[bi[p_idx][is_rob], j_o[is_rob], k_idx[is_rob] + 1]
    if (~is_rob).any():
        nbr_c[~is_rob] = obs_center[bi[p_idx][~is_rob], j_o[~is_rob] - n]
    cd = ego_c - nbr_c
    cn = cd.norm(dim=-1, keepdim=True)
    fallback = torch.tensor([1.0, 0.0], dtype=dtype).expand_as(cd)
    mu_o = torch.where(cn > 1e-12, cd / cn.clamp_min(1e-12), fallback)
    mu[p_idx, k_idx] = mu_o
    if signed_overlap:
        ego_state = nominal_states[bi[p_idx], ii[p_idx], k_idx + 1]
        body = robot_body[bi[p_idx], ii[p_idx]]
        nbr_world = _object_world(robot_world, obstacle_world, bi[p_idx], j_o, k_idx + 1, n)
        dist[p_idx, k_idx] = separation_along(mu_o, body, ego_state, nbr_world).clamp_max(0.0)
    else:
        dist[p_idx, k_idx] = 0.0


def compute_gsf(
    robot_world: torch.Tensor,
    robot_body: torch.Tensor,
    nominal_states: torch.Tensor,
    obstacle_world: torch.Tensor | None,
    rows: torch.Tensor,
    n_neighbors: int = 5,
    distance_horizon: int = 1,
    signed_overlap: bool = False,
    robot_geoms: np.ndarray | None = None,
    obstacle_geoms: np.ndarray | None = None,
    visible: torch.Tensor | None = None,
    backend: str = "shapely",
) -> GSF:
    """GSFs of SPEC §3 for every robot in ``rows`` along its nominal trajectory.

    Neighbours are ranked by their minimum exact distance over steps k = 1..``distance_horizon``
    and the closest K kept. For each kept pair and k = 1..T, ShortestLine gives d̄ and μ̄ (neighbour
    → ego). Overlapping or touching sets (d̄ = 0) take μ̄ = normalised centroid difference; with
    ``signed_overlap`` their d̄ is Φ(μ̄) ≤ 0 (paper eq. dual_distance along μ̄), otherwise 0.

    Args:
        robot_world: ``(B, N, T+1, V, 2)`` world vertices along the nominal trajectory [m].
        robot_body: ``(B, N, V, 2)`` body-frame footprints [m].
        nominal_states: ``(B, N, T+1, 3)``.
        obstacle_world: ``(B, M, W, 2)`` static obstacle parts (world frame) or None.
        rows: ``(B, N)`` bool, robots to compute for (others get padding).
        n_neighbors: K.
        distance_horizon: steps used for ranking.
        signed_overlap: report Φ(μ̄) < 0 instead of 0 for overlapping pairs.
        robot_geoms: optional ``(B, N, T+1)`` shapely polygons of ``robot_world`` (step 0 is
            never read and may be None): with ``backend="shapely"``, GEOS's answers then come
            from shapely on them; without, from the compiled GEOS on the vertex tensors (the
            same doubles, ``tests/test_geos_distance.py``). Unused with ``backend="torch"``.
        obstacle_geoms: optional ``(B, M)`` shapely polygons of ``obstacle_world`` (read only
            with ``robot_geoms``; built there if None).
        visible: optional ``(B, N, N + M)`` bool, the objects each robot senses (the others are
            never its neighbours; ``geometry/sensing.py``). Default: all.
        backend: ``"shapely"`` (GEOS's answers) or ``"torch"``
            (:func:`convex_shortest_diff` on the padded vertex tensors; no shapely polygons are
            built). Both give the same neighbours and features up to rounding (d̄ to ~1e-14 m),
            except the order of exact ties and pairs touching to within rounding.

    Returns:
        :class:`GSF` with T = nominal horizon.
    """
    _check_backend(backend)
    b, n, t1 = robot_world.shape[:3]
    horizon = t1 - 1
    dtype = robot_world.dtype
    m = 0 if obstacle_world is None else obstacle_world.shape[1]
    geoms = world = counts = None
    if backend == "torch" or robot_geoms is None:
        world = _step_world(robot_world, obstacle_world)  # (B, O, T+1, V', 2)
        if backend == "shapely":  # GEOS compiled: each object's own ring
            counts = object_vertex_counts(n, robot_world.shape[-2], m,
                                          obstacle_world.shape[-2] if m else 0)
    else:
        if m and obstacle_geoms is None:
            obstacle_geoms = polygons_from_vertices(obstacle_world.detach().cpu().numpy())
        # Object geometry per step: (B, O, T+1); static obstacles repeat across steps.
        if m:
            geoms = np.concatenate(
                [robot_geoms, np.repeat(obstacle_geoms[:, :, None], t1, axis=2)], axis=1
            )
        else:
            geoms = robot_geoms
    if m:
        obs_center, obs_radius = _bounding_discs(obstacle_world)
    rob_center, rob_radius = _bounding_discs(robot_world)  # (B, N, T+1, 2), (B, N, T+1)

    k_keep = n_neighbors
    neighbor = torch.full((b, n, k_keep), -1, dtype=torch.long)
    direction = torch.zeros(b, n, k_keep, horizon, 2, dtype=dtype)
    distance = torch.zeros(b, n, k_keep, horizon, dtype=dtype)
    if n + m < 2 or not rows.any():
        return GSF(neighbor, direction, distance)

    rank = _rank(geoms, rob_center, rob_radius, obs_center if m else None,
                 obs_radius if m else None, n, k_keep, rows, visible, distance_horizon,
                 backend, world, counts)
    kk = min(k_keep, n + m - 1)
    top = rank.topk(kk, dim=-1, largest=False)
    valid = torch.isfinite(top.values)
    neighbor[..., :kk] = torch.where(valid, top.indices, torch.full_like(top.indices, -1))

    sel = valid.nonzero()  # (P, 3): b, i, slot
    if not len(sel):
        return GSF(neighbor, direction, distance)
    bi, ii, slot = sel[:, 0], sel[:, 1], sel[:, 2]
    jj = neighbor[bi, ii, slot]
    # ego point − neighbour point
    diff = _shortest_lines(geoms, bi, ii, jj, n + m, dtype, backend, world, counts)
    dist = diff.norm(dim=-1)
    mu = diff / dist.clamp_min(1e-12)[..., None]

    overlap = dist <= 1e-9
    if overlap.any():
        _overlap_features(overlap, mu, dist, bi, ii, jj, n, rob_center,
                          obs_center if m else None, signed_overlap, nominal_states, robot_body,
                          robot_world, obstacle_world)
    direction[bi, ii, slot] = mu
    distance[bi, ii, slot] = dist
    return GSF(neighbor, direction, distance)


def _object_world(robot_world, obstacle_world, b, j, k, n):
    """World vertices of objects j (robots at step k, or obstacles), padded to a common V."""
    v = robot_world.shape[-2]
    w = v if obstacle_world is None else max(v, obstacle_world.shape[-2])
    out = torch.empty(len(j), w, 2, dtype=robot_world.dtype)
    is_rob = j < n
    if is_rob.any():
        rv = robot_world[b[is_rob], j[is_rob], k[is_rob]]
        out[is_rob] = torch.cat([rv, rv[:, -1:].expand(-1, w - v, -1)], 1)
    if (~is_rob).any():
        ov = obstacle_world[b[~is_rob], j[~is_rob] - n]
        out[~is_rob] = torch.cat([ov, ov[:, -1:].expand(-1, w - ov.shape[1], -1)], 1)
    return out
