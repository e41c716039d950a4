"""VO-polytope baseline: polygon velocity obstacles (Huang et al., RA-L 2023), vectorised in numpy.

For ego polygon A and neighbour polygon B (both extended outwards by ``margin_m``), A moving at
relative velocity w = v_A − v_B hits B iff the ray {t w : t ≥ 0} meets the Minkowski difference
B ⊕ (−A) = conv{q_b − p_a}. The velocity obstacle is therefore the cone from the origin spanned by
the extreme angles of the vertex-to-vertex vectors q_b − p_a. Angles are measured relative to the
mean vector (a point inside the hull), so a cone straddling ±π needs no special case. When A and B
already overlap the cone degenerates; the VO becomes the half-plane of relative velocities that
move further into B along the minimum-penetration axis.

The controller evaluates a grid of holonomic velocities around the current one (the acceleration
window): the one closest to the preferred velocity outside every cone wins; if none is free, it
minimises ``penalty_weight / t_c + ‖v − v_pref‖`` with t_c the time to collision (separating-axis
test of the translating polygons). Cones use the RVO apex (v_i + v_j)/2 for moving neighbours and
the VO apex v_j for static ones (parked, stopped robots and obstacle parts).
"""

from __future__ import annotations

import math

import numpy as np

from srl_mpc_tensordict.config import RobotLimits, check_positive
from srl_mpc_tensordict.dynamics import wrap_angle
from srl_mpc_tensordict.modules.baselines.heading import HolonomicBaseline, Scene, circumradius


def _edge_valid(verts: np.ndarray, tol: float = 1e-9) -> tuple[np.ndarray, np.ndarray]:
    edges = np.roll(verts, -1, axis=-2) - verts
    return edges, np.linalg.norm(edges, axis=-1) > tol


def outward_normals(verts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit outward normals of the edges v_k → v_{k+1} of CCW polygons (..., V, 2).

    Returns normals (..., V, 2) and a (..., V) mask of non-degenerate edges (padding repeats the
    last vertex, which makes zero-length edges).
    """
    edges, valid = _edge_valid(verts)
    length = np.maximum(np.linalg.norm(edges, axis=-1, keepdims=True), 1e-12)
    normals = np.stack([edges[..., 1], -edges[..., 0]], -1) / length
    return np.where(valid[..., None], normals, 0.0), valid


def extend_polygons(verts: np.ndarray, margin_m: float) -> np.ndarray:
    """Mitred outward offset of CCW convex polygons (..., V, 2): every edge moves out by margin_m.

    Each vertex moves to the intersection of its two offset neighbouring edges (shapely
    ``buffer(margin, join_style="mitre")`` with an unbounded mitre limit). Duplicated padding
    vertices move with the vertex they repeat.
    """
    if margin_m == 0:
        return verts.copy()
    normals, valid = outward_normals(verts)
    v = verts.shape[-2]
    n_out = np.zeros_like(normals)  # normal of the first valid edge at or after k
    n_in = np.zeros_like(normals)  # normal of the last valid edge before k
    for shift in range(v - 1, -1, -1):
        idx = (np.arange(v) + shift) % v
        n_out = np.where(valid[..., idx, None], normals[..., idx, :], n_out)
        idx = (np.arange(v) - 1 - shift) % v
        n_in = np.where(valid[..., idx, None], normals[..., idx, :], n_in)
    denom = 1.0 + (n_in * n_out).sum(-1, keepdims=True)
    return verts + margin_m * (n_in + n_out) / np.maximum(denom, 1e-9)


def polygon_vo(ego: np.ndarray, other: np.ndarray) -> dict[str, np.ndarray]:
    """Velocity-obstacle cones of ego polygons against neighbour polygons (broadcast batch).

    Args:
        ego: (..., V, 2) world-frame CCW vertices [m]. other: (..., W, 2) likewise.

    Returns:
        dict with ``center`` (...,) angle [rad] of the mean vertex-to-vertex vector, ``lo``, ``hi``
        (...,) cone edges relative to it [rad] (lo ≤ 0 ≤ hi), ``overlap`` (...,) bool, ``normal``
        (..., 2) unit minimum-penetration axis pointing from ego to neighbour (used when
        overlapping), and the separating-axis data ``axes``, ``a_min``, ``a_max``, ``b_min``,
        ``b_max``, ``axis_valid`` for :func:`time_to_collision`.
    """
    d = other[..., None, :, :] - ego[..., :, None, :]  # (..., V, W, 2) q_b − p_a
    d = d.reshape(*d.shape[:-3], d.shape[-3] * d.shape[-2], 2)
    mean = d.mean(-2)
    center = np.arctan2(mean[..., 1], mean[..., 0])
    rel = wrap_angle(np.arctan2(d[..., 1], d[..., 0]) - center[..., None])
    na, va = outward_normals(ego)
    nb, vb = outward_normals(other)
    shape = np.broadcast_shapes(na.shape[:-2], nb.shape[:-2])
    axes = np.concatenate(
        [np.broadcast_to(na, shape + na.shape[-2:]), np.broadcast_to(nb, shape + nb.shape[-2:])], -2
    )
    axis_valid = np.concatenate(
        [np.broadcast_to(va, shape + va.shape[-1:]), np.broadcast_to(vb, shape + vb.shape[-1:])], -1
    )
    pa = np.einsum("...ad,...vd->...av", axes, np.broadcast_to(ego, shape + ego.shape[-2:]))
    pb = np.einsum("...ad,...vd->...av", axes, np.broadcast_to(other, shape + other.shape[-2:]))
    a_min, a_max, b_min, b_max = pa.min(-1), pa.max(-1), pb.min(-1), pb.max(-1)
    depth = np.minimum(a_max - b_min, b_max - a_min)  # overlap length on each axis
    depth = np.where(axis_valid, depth, np.inf)
    overlap = (depth >= 0).all(-1)  # touching counts as overlap, as in the env
    best = np.argmin(depth, -1)
    normal = np.take_along_axis(axes, best[..., None, None], -2)[..., 0, :]
    sign = np.sign((normal * mean).sum(-1, keepdims=True))
    normal = normal * np.where(sign == 0, 1.0, sign)
    return {
        "center": center,
        "lo": rel.min(-1),
        "hi": rel.max(-1),
        "overlap": overlap,
        "normal": normal,
        "axes": axes,
        "axis_valid": axis_valid,
        "a_min": a_min,
        "a_max": a_max,
        "b_min": b_min,
        "b_max": b_max,
    }


def in_vo(w: np.ndarray, vo: dict[str, np.ndarray]) -> np.ndarray:
    """Whether relative velocities w (..., 2) [m/s] lie in the VO (broadcast against ``vo``)."""
    angle = wrap_angle(np.arctan2(w[..., 1], w[..., 0]) - vo["center"])
    moving = (w**2).sum(-1) > 1e-18
    cone = moving & (angle >= vo["lo"]) & (angle <= vo["hi"])
    towards = (w * vo["normal"]).sum(-1) > 0.0
    return np.where(vo["overlap"], towards, cone)


def time_to_collision(w: np.ndarray, vo: dict[str, np.ndarray]) -> np.ndarray:
    """First time [s] the translating ego (relative velocity w (..., 2)) touches the neighbour.

    Separating-axis test over the edge normals of both polygons (exact for convex polygons).
    Returns 0 when overlapping and moving further in, inf when no contact ahead; an overlapping
    pair moving apart also gets inf (it is leaving the contact).
    """
    nw = np.einsum("...ad,...d->...a", vo["axes"], w)
    lo_num = vo["b_min"] - vo["a_max"]
    hi_num = vo["b_max"] - vo["a_min"]
    still = np.abs(nw) < 1e-12
    with np.errstate(divide="ignore", invalid="ignore"):
        t1, t2 = lo_num / nw, hi_num / nw
    t_lo = np.where(
        still, np.where((lo_num <= 0) & (hi_num >= 0), -np.inf, np.inf), np.minimum(t1, t2)
    )
    t_hi = np.where(
        still, np.where((lo_num <= 0) & (hi_num >= 0), np.inf, -np.inf), np.maximum(t1, t2)
    )
    t_lo = np.where(vo["axis_valid"], t_lo, -np.inf).max(-1)
    t_hi = np.where(vo["axis_valid"], t_hi, np.inf).min(-1)
    hit = (t_lo <= t_hi) & (t_hi >= 0)
    t = np.where(hit, np.maximum(t_lo, 0.0), np.inf)
    leaving = vo["overlap"] & ((w * vo["normal"]).sum(-1) <= 0.0)
    return np.where(leaving, np.inf, t)


def _pad_vertices(verts: np.ndarray, v: int) -> np.ndarray:
    if verts.shape[-2] >= v:
        return verts
    pad = np.repeat(verts[..., -1:, :], v - verts.shape[-2], axis=-2)
    return np.concatenate([verts, pad], -2)


def _per_ego(ufunc, values: np.ndarray, ego: np.ndarray, n: int, empty) -> np.ndarray:
    """(n, ...) ``ufunc`` reduction of the pair rows ``values`` (P, ...) per ego robot, ``ego``
    (P,) sorted; ``empty`` for robots with no pair."""
    out = np.full((n, *values.shape[1:]), empty, dtype=values.dtype)
    counts = np.bincount(ego, minlength=n)
    has = counts > 0
    if has.any():
        out[has] = ufunc.reduceat(values, (np.cumsum(counts) - counts)[has], axis=0)
    return out


class VOPolytopeController(HolonomicBaseline):
    """Polygon velocity obstacles with sampled velocity choice → heading controller.

    Keys: see :class:`HolonomicBaseline`.

    Args:
        limits: robot limits. margin_m: outward extension of every polygon [m].
        neighbor_dist_m: neighbours whose circumscribed discs are within this gap [m].
        window_mps: half-width of the square sample grid around the current velocity [m/s].
        grid_step_mps: grid spacing [m/s].
        penalty_weight: weight of 1/t_c when no sample is outside every cone [m/s · s].
        max_speed_mps: samples faster than this are dropped (None = ``limits.v_max_mps``).
        reciprocal: RVO apex (v_i + v_j)/2 for moving neighbours (False: VO apex v_j everywhere).
        **kwargs: see :class:`HolonomicBaseline`.
    """

    def __init__(
        self,
        limits: RobotLimits | None = None,
        *,
        margin_m: float = 0.1,
        neighbor_dist_m: float = 3.0,
        window_mps: float = 0.5,
        grid_step_mps: float = 0.05,
        penalty_weight: float = 10.0,
        max_speed_mps: float | None = None,
        reciprocal: bool = True,
        **kwargs,
    ):
        super().__init__(limits, **kwargs)
        check_positive("VOPolytopeController", {"margin_m": margin_m},
                       neighbor_dist_m=neighbor_dist_m, window_mps=window_mps,
                       grid_step_mps=grid_step_mps, penalty_weight=penalty_weight)
        self.margin_m = float(margin_m)
        self.neighbor_dist_m = float(neighbor_dist_m)
        self.penalty_weight = float(penalty_weight)
        self.max_speed_mps = float(
            max_speed_mps if max_speed_mps is not None else self.limits.v_max_mps
        )
        self.reciprocal = bool(reciprocal)
        half = math.floor(window_mps / grid_step_mps + 1e-9)
        ticks = np.arange(-half, half + 1) * grid_step_mps
        self.offsets = np.stack(np.meshgrid(ticks, ticks, indexing="ij"), -1).reshape(-1, 2)

    def plan(self, scene: Scene) -> np.ndarray:
        out = np.zeros_like(scene.pos)
        for e in range(scene.pos.shape[0]):
            out[e] = self._plan_env(scene, e)
        return out

    def _plan_env(self, scene: Scene, e: int) -> np.ndarray:
        n = scene.pos.shape[1]
        parts = scene.obstacles[e]
        m = parts.shape[0]
        v = max(scene.world.shape[-2], parts.shape[-2] if m else 0)
        polys = _pad_vertices(scene.world[e], v)
        centers = scene.pos[e]
        radius = circumradius(scene.footprint[e])
        if m:
            part_c = parts.mean(-2)
            part_r = np.linalg.norm(parts - part_c[:, None, :], axis=-1).max(-1)
            polys = np.concatenate([polys, _pad_vertices(parts, v)])
            centers = np.concatenate([centers, part_c])
            radius = np.concatenate([radius, part_r])
        polys = extend_polygons(polys, self.margin_m)
        vel = np.concatenate([scene.vel[e], np.zeros((m, 2))])
        static = np.concatenate([scene.static[e], np.ones(m, dtype=bool)])
        gap = np.linalg.norm(centers[None, :] - scene.pos[e][:, None], axis=-1)
        gap = gap - radius[None, :] - radius[:n, None]
        near = gap < self.neighbor_dist_m
        near[np.arange(n), np.arange(n)] = False
        near &= ~static[:n, None]
        # Only the near pairs are computed: every quantity below is per pair and every other
        # pair is masked out, so this is the dense all-pairs answer at a fraction of its cost
        # (``tests/test_baselines.py`` checks it against the dense reference).
        ego_i, nb_k = np.nonzero(near)  # (P,) pairs, sorted by ego
        vo = polygon_vo(polys[ego_i], polys[nb_k])  # (P, ...)
        mutual = self.reciprocal & ~static  # (K,)
        apex = np.where(mutual[nb_k, None], 0.5 * (vel[ego_i] + vel[nb_k]), vel[nb_k])  # (P, 2)
        samples = scene.vel[e][:, None, :] + self.offsets[None]  # (N, S, 2)
        fast = np.linalg.norm(samples, axis=-1) > self.max_speed_mps + 1e-9
        vo_s = {k: val[:, None] for k, val in vo.items()}  # (P, 1, ...)
        inside = in_vo(samples[ego_i] - apex[:, None], vo_s)  # (P, S)
        free = ~_per_ego(np.logical_or, inside, ego_i, n, False) & ~fast
        cost = np.linalg.norm(samples - scene.pref[e][:, None], axis=-1)
        chosen = np.zeros((n, 2))
        has_free = free.any(-1)
        best_free = np.argmin(np.where(free, cost, np.inf), -1)
        chosen[has_free] = samples[has_free, best_free[has_free]]
        stuck = np.flatnonzero(~has_free & ~static[:n])
        if stuck.size:
            # Effective relative velocity: RVO assumes the neighbour makes the mirrored change.
            pairs = np.flatnonzero(np.isin(ego_i, stuck))
            s = samples[ego_i[pairs]]  # (Q, S, 2)
            k = nb_k[pairs]
            w = np.where(mutual[k, None, None], 2.0 * s - vel[ego_i[pairs], None] - vel[k, None],
                         s - vel[k, None])
            vo_k = {key: val[pairs][:, None] for key, val in vo.items()}
            tc = _per_ego(np.minimum, time_to_collision(w, vo_k), ego_i[pairs], n, np.inf)[stuck]
            # t_c = 0 (moving deeper into a contact) still ranks samples by the second term.
            penalty = self.penalty_weight / np.maximum(tc, 1e-6) + cost[stuck]
            penalty = np.where(fast[stuck], np.inf, penalty)
            chosen[stuck] = samples[stuck, np.argmin(penalty, -1)]
        return chosen
