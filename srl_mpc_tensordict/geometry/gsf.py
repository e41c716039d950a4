"""Geometric separation features (GSFs, SPEC §3) and collision checks, vectorised with shapely 2.

Objects of one world are indexed robots first (``0..N-1``) then static obstacle parts
(``N..N+M-1``). Every exact distance comes from GEOS (``shapely.distance`` / ``shapely.shortest_line``
over arrays of geometries); torch only prunes pairs that cannot be among the K closest, using
bounding discs about each polygon's vertex centroid (inside a convex polygon, so the centroid
distance is an upper bound and centroid distance minus both radii a lower bound).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import shapely
import torch

from .polygon import separation_along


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
    geoms: np.ndarray, pairs: torch.Tensor, n_objects: int
) -> np.ndarray:
    """Exact distances for pairs (b, i, j) of a ``(B, O)`` geometry array."""
    idx = pairs.cpu().numpy()
    return shapely.distance(geoms[idx[:, 0], idx[:, 1]], geoms[idx[:, 0], idx[:, 2]])


def nearest_and_contact(
    world_vertices: torch.Tensor,
    geoms: np.ndarray,
    n_robots: int,
    rows: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Current distance of each robot to its nearest object, and which robots touch one.

    Args:
        world_vertices: ``(B, O, V, 2)`` world vertices of all objects (robots first).
        geoms: ``(B, O)`` the same as shapely polygons.
        n_robots: N.
        rows: ``(B, N)`` bool robots to evaluate (default all).

    Returns:
        nearest ``(B, N)`` [m] (inf where not evaluated or no other object) and contact ``(B, N)``
        bool (polygon intersection, touching counts).
    """
    b = world_vertices.shape[0]
    rows = torch.ones(b, n_robots, dtype=torch.bool) if rows is None else rows
    center, radius = _bounding_discs(world_vertices)
    pairs = _candidate_pairs(center, radius, n_robots, 1, rows)
    nearest = torch.full((b, n_robots), float("inf"), dtype=world_vertices.dtype)
    if len(pairs):
        d = torch.as_tensor(pair_distances(geoms, pairs, geoms.shape[1]), dtype=nearest.dtype)
        flat = nearest.view(-1)
        flat.scatter_reduce_(0, pairs[:, 0] * n_robots + pairs[:, 1], d, reduce="amin")
    return nearest, nearest <= 0.0


def _rank(geoms, rob_center, rob_radius, obs_center, obs_radius, n, k_keep, rows, visible,
          distance_horizon) -> torch.Tensor:
    """(B, N, N + M) each robot's minimum exact distance to each candidate object over steps
    k = 1..``distance_horizon`` (inf for objects pruned as never among its ``k_keep`` closest)."""
    b, o = geoms.shape[0], geoms.shape[1]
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
        d = torch.as_tensor(pair_distances(geoms[:, :, k], pairs, o), dtype=rank.dtype)
        cur = rank[pairs[:, 0], pairs[:, 1], pairs[:, 2]]
        rank[pairs[:, 0], pairs[:, 1], pairs[:, 2]] = torch.minimum(cur, d)
    return rank


def _shortest_lines(geoms, bi, ii, jj, o: int, dtype) -> torch.Tensor:
    """(P, T, 2) ego point − neighbour point of shapely's shortest line for each pair
    (bi, ii, jj) at steps k = 1..T (``geoms`` (B, O, T+1) polygons)."""
    # Most kNN relations are mutual and the shortest line of (i, j) is that of (j, i) reversed:
    # solve each unordered pair once.
    horizon = geoms.shape[2] - 1
    lo, hi = torch.minimum(ii, jj), torch.maximum(ii, jj)
    codes, inverse = torch.unique((bi * o + lo) * o + hi, return_inverse=True)
    ub = (codes // (o * o)).numpy()
    ua = ((codes // o) % o).numpy()
    uc = (codes % o).numpy()
    ks = np.arange(1, horizon + 1)
    ego = geoms[ub[:, None], ua[:, None], ks[None, :]]  # (U, T)
    nbr = geoms[ub[:, None], uc[:, None], ks[None, :]]
    lines = shapely.shortest_line(ego.ravel(), nbr.ravel())
    pts = torch.as_tensor(shapely.get_coordinates(lines), dtype=dtype).view(len(codes), horizon, 2, 2)
    sign = torch.where(ii == lo, 1.0, -1.0).to(dtype)[:, None, None]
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
        robot_geoms: optional ``(B, N, T+1)`` shapely polygons of ``robot_world`` (built if None).
        obstacle_geoms: optional ``(B, M)`` shapely polygons of ``obstacle_world``.
        visible: optional ``(B, N, N + M)`` bool, the objects each robot senses (the others are
            never its neighbours; ``geometry/sensing.py``). Default: all.

    Returns:
        :class:`GSF` with T = nominal horizon.
    """
    b, n, t1 = robot_world.shape[:3]
    horizon = t1 - 1
    dtype = robot_world.dtype
    m = 0 if obstacle_world is None else obstacle_world.shape[1]
    if robot_geoms is None:
        robot_geoms = polygons_from_vertices(robot_world.detach().cpu().numpy())
    if m and obstacle_geoms is None:
        obstacle_geoms = polygons_from_vertices(obstacle_world.detach().cpu().numpy())
    # Object geometry per step: (B, O, T+1); static obstacles repeat across steps.
    if m:
        geoms = np.concatenate(
            [robot_geoms, np.repeat(obstacle_geoms[:, :, None], t1, axis=2)], axis=1
        )
        obs_center, obs_radius = _bounding_discs(obstacle_world)
    else:
        geoms = robot_geoms
    rob_center, rob_radius = _bounding_discs(robot_world)  # (B, N, T+1, 2), (B, N, T+1)

    k_keep = n_neighbors
    neighbor = torch.full((b, n, k_keep), -1, dtype=torch.long)
    direction = torch.zeros(b, n, k_keep, horizon, 2, dtype=dtype)
    distance = torch.zeros(b, n, k_keep, horizon, dtype=dtype)
    if n + m < 2 or not rows.any():
        return GSF(neighbor, direction, distance)

    rank = _rank(geoms, rob_center, rob_radius, obs_center if m else None,
                 obs_radius if m else None, n, k_keep, rows, visible, distance_horizon)
    kk = min(k_keep, n + m - 1)
    top = rank.topk(kk, dim=-1, largest=False)
    valid = torch.isfinite(top.values)
    neighbor[..., :kk] = torch.where(valid, top.indices, torch.full_like(top.indices, -1))

    sel = valid.nonzero()  # (P, 3): b, i, slot
    if not len(sel):
        return GSF(neighbor, direction, distance)
    bi, ii, slot = sel[:, 0], sel[:, 1], sel[:, 2]
    jj = neighbor[bi, ii, slot]
    diff = _shortest_lines(geoms, bi, ii, jj, n + m, dtype)  # ego point − neighbour point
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
