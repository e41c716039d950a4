"""ORCA baseline (van den Berg et al., "Reciprocal n-body collision avoidance", ISRR 2011).

Two parts:

* :class:`OrcaController`: ORCA through RVO2 (the PyPI binding ``pyrvo``), the ``orca`` row of
  SPEC §6. Each robot is the disc about its reference point that holds its footprint, plus 0.1 m.
* :func:`orca_velocities`: our own numpy implementation of the ORCA half-planes and of the 2-D / 3-D
  linear programs, with a per-pair responsibility instead of ORCA's fixed ½. AVOCADO builds on it;
  with responsibility ½ it reproduces RVO2's velocities (``tests/test_baselines.py``).
"""

from __future__ import annotations

import math

import numpy as np

from srl_mpc_tensordict.config import RobotLimits, check_positive
from srl_mpc_tensordict.modules.baselines.heading import HolonomicBaseline, Scene, circumradius

# RVO2 treats lines as parallel below this |det| (float32 build); we keep its value so that the
# LP takes the same branches.
_EPS = 1e-5


def orca_half_planes(
    pos: np.ndarray,
    vel: np.ndarray,
    radius: np.ndarray,
    responsibility: np.ndarray | float,
    time_horizon_s: float,
    dt_s: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """ORCA half-planes of every ordered pair (i, j), vectorised.

    The permitted set of robot i w.r.t. j is {v : det(direction, point − v) ≤ 0}, i.e. left of the
    directed line through ``point``.

    Args:
        pos: (N, 2) positions [m]. vel: (N, 2) current velocities [m/s]. radius: (N,) [m].
        responsibility: (N, N) or scalar, share of the avoidance robot i takes for pair (i, j)
            (ORCA: ½; 1 = i avoids alone).
        time_horizon_s: τ [s]. dt_s: time step [s], used for the cut-off when already colliding.

    Returns:
        direction (N, N, 2) unit, point (N, N, 2) [m/s], u (N, N, 2) [m/s] = smallest change of the
        relative velocity v_i − v_j that leaves the truncated velocity obstacle. The diagonal is
        meaningless.
    """
    rel_p = pos[None, :, :] - pos[:, None, :]
    rel_v = vel[:, None, :] - vel[None, :, :]
    dist_sq = (rel_p**2).sum(-1)
    comb = radius[:, None] + radius[None, :]
    comb_sq = comb**2
    inv_tau = 1.0 / time_horizon_s

    w = rel_v - inv_tau * rel_p
    w_len_sq = (w**2).sum(-1)
    dot = (w * rel_p).sum(-1)
    w_len = np.sqrt(w_len_sq)
    unit_w = w / np.maximum(w_len, 1e-12)[..., None]
    # Cut-off circle of the truncated cone: the relative velocity projects onto the circle.
    on_cutoff = (dot < 0.0) & (dot * dot > comb_sq * w_len_sq)
    dir_cut = np.stack([unit_w[..., 1], -unit_w[..., 0]], -1)
    u_cut = ((comb * inv_tau - w_len)[..., None]) * unit_w
    # Otherwise onto the nearer leg of the cone.
    leg = np.sqrt(np.maximum(dist_sq - comb_sq, 0.0))
    px, py = rel_p[..., 0], rel_p[..., 1]
    d_safe = np.maximum(dist_sq, 1e-12)
    left = np.stack([px * leg - py * comb, px * comb + py * leg], -1) / d_safe[..., None]
    right = -np.stack([px * leg + py * comb, -px * comb + py * leg], -1) / d_safe[..., None]
    det_pw = px * w[..., 1] - py * w[..., 0]
    dir_leg = np.where((det_pw > 0.0)[..., None], left, right)
    u_leg = (rel_v * dir_leg).sum(-1, keepdims=True) * dir_leg - rel_v
    # Already overlapping: leave within one time step (cut-off at 1/dt).
    w_c = rel_v - rel_p / dt_s
    w_c_len = np.sqrt((w_c**2).sum(-1))
    unit_c = w_c / np.maximum(w_c_len, 1e-12)[..., None]
    dir_col = np.stack([unit_c[..., 1], -unit_c[..., 0]], -1)
    u_col = ((comb / dt_s - w_c_len)[..., None]) * unit_c

    free = dist_sq > comb_sq
    direction = np.where(free[..., None], np.where(on_cutoff[..., None], dir_cut, dir_leg), dir_col)
    u = np.where(free[..., None], np.where(on_cutoff[..., None], u_cut, u_leg), u_col)
    resp = np.broadcast_to(np.asarray(responsibility, dtype=np.float64), dist_sq.shape)
    point = vel[:, None, :] + resp[..., None] * u
    return direction, point, u


def _det(ax: float, ay: float, bx: float, by: float) -> float:
    return ax * by - ay * bx


def _lp1(lines, line_no, radius, opt, direction_opt):
    """1-D LP on line ``line_no`` within the speed disc and lines 0..line_no−1; None if infeasible."""
    (dx, dy), (px, py) = lines[line_no]
    dot = px * dx + py * dy
    disc = dot * dot + radius * radius - (px * px + py * py)
    if disc < 0.0:
        return None
    sq = math.sqrt(disc)
    t_left, t_right = -dot - sq, -dot + sq
    for i in range(line_no):
        (ex, ey), (qx, qy) = lines[i]
        denom = _det(dx, dy, ex, ey)
        numer = _det(ex, ey, px - qx, py - qy)
        if abs(denom) <= _EPS:
            if numer < 0.0:
                return None
            continue
        t = numer / denom
        if denom >= 0.0:
            t_right = min(t_right, t)
        else:
            t_left = max(t_left, t)
        if t_left > t_right:
            return None
    if direction_opt:
        t = t_right if opt[0] * dx + opt[1] * dy > 0.0 else t_left
    else:
        t = dx * (opt[0] - px) + dy * (opt[1] - py)
        t = min(max(t, t_left), t_right)
    return (px + t * dx, py + t * dy)


def _lp2(lines, radius, opt, direction_opt):
    """2-D LP: closest point to ``opt`` (or furthest along it) in the disc ∩ half-planes.

    Returns (index of the first infeasible line or len(lines), result).
    """
    if direction_opt:
        result = (opt[0] * radius, opt[1] * radius)
    else:
        norm_sq = opt[0] * opt[0] + opt[1] * opt[1]
        if norm_sq > radius * radius:
            norm = math.sqrt(norm_sq)
            result = (opt[0] / norm * radius, opt[1] / norm * radius)
        else:
            result = (opt[0], opt[1])
    for i, ((dx, dy), (px, py)) in enumerate(lines):
        if _det(dx, dy, px - result[0], py - result[1]) > 0.0:
            new = _lp1(lines, i, radius, opt, direction_opt)
            if new is None:
                return i, result
            result = new
    return len(lines), result


def _lp3(lines, n_obst, begin, radius, result):
    """3-D LP fallback when the half-planes are infeasible: minimise the largest violation of the
    agent lines (obstacle lines stay hard), sweeping from the first failed line."""
    distance = 0.0
    for i in range(begin, len(lines)):
        (dx, dy), (px, py) = lines[i]
        if _det(dx, dy, px - result[0], py - result[1]) > distance:
            proj = list(lines[:n_obst])
            for j in range(n_obst, i):
                (ex, ey), (qx, qy) = lines[j]
                determinant = _det(dx, dy, ex, ey)
                if abs(determinant) <= _EPS:
                    if dx * ex + dy * ey > 0.0:
                        continue
                    point = (0.5 * (px + qx), 0.5 * (py + qy))
                else:
                    s = _det(ex, ey, px - qx, py - qy) / determinant
                    point = (px + s * dx, py + s * dy)
                nx, ny = ex - dx, ey - dy
                norm = math.hypot(nx, ny)
                proj.append(((nx / norm, ny / norm), point))
            fail, new = _lp2(proj, radius, (-dy, dx), True)
            # Failure here is floating-point noise (the current result is feasible by
            # construction), so the current result is kept.
            if fail >= len(proj):
                result = new
            distance = _det(dx, dy, px - result[0], py - result[1])
    return result


def solve_orca_lp(
    direction: np.ndarray, point: np.ndarray, pref: np.ndarray, max_speed: float, n_obst: int = 0
) -> np.ndarray:
    """Velocity closest to ``pref`` satisfying the half-planes (LP2), else least-violating (LP3).

    Args:
        direction, point: (L, 2) half-planes in priority order (the first ``n_obst`` are hard).
        pref: (2,) preferred velocity [m/s]. max_speed: speed disc radius [m/s].

    Returns:
        (2,) velocity [m/s].
    """
    lines = [
        ((float(d[0]), float(d[1])), (float(p[0]), float(p[1]))) for d, p in zip(direction, point)
    ]
    opt = (float(pref[0]), float(pref[1]))
    fail, result = _lp2(lines, max_speed, opt, False)
    if fail < len(lines):
        result = _lp3(lines, n_obst, fail, max_speed, result)
    return np.array(result)


def orca_velocities(
    pos: np.ndarray,
    vel: np.ndarray,
    radius: np.ndarray,
    pref: np.ndarray,
    responsibility: np.ndarray | float = 0.5,
    *,
    neighbor_dist_m: float = 15.0,
    max_neighbors: int | None = None,
    time_horizon_s: float = 0.5,
    max_speed_mps: float = 1.5,
    dt_s: float = 0.1,
    active: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """ORCA new velocities of N disc agents (numpy; RVO2's algorithm with per-pair responsibility).

    Neighbours are the ``max_neighbors`` nearest within ``neighbor_dist_m``, nearest first (as in
    RVO2, the order decides the LP3 fallback).

    Args:
        pos, vel, pref: (N, 2) positions [m], current and preferred velocities [m/s].
        radius: (N,) [m]. responsibility: (N, N) or scalar, see :func:`orca_half_planes`.
        active: (N,) bool, robots to solve for (others keep their velocity; default all).

    Returns:
        new velocity (N, 2) [m/s], u (N, N, 2) (see :func:`orca_half_planes`) and binding (N, N)
        bool: the relative velocity lies in the truncated velocity obstacle, i.e. u is a change the
        pair has to make (otherwise u only measures the slack).
    """
    n = pos.shape[0]
    direction, point, u = orca_half_planes(pos, vel, radius, responsibility, time_horizon_s, dt_s)
    dist_sq = ((pos[None, :, :] - pos[:, None, :]) ** 2).sum(-1)
    np.fill_diagonal(dist_sq, np.inf)
    k = n - 1 if max_neighbors is None else min(max_neighbors, n - 1)
    new_vel = vel.copy()
    for i in range(n):
        if active is not None and not active[i]:
            continue
        order = np.argsort(dist_sq[i], kind="stable")[:k]
        order = order[dist_sq[i, order] < neighbor_dist_m**2]
        new_vel[i] = solve_orca_lp(direction[i, order], point[i, order], pref[i], max_speed_mps)
    # u points to the permitted side (left of the line) exactly when it is a required change.
    binding = (u[..., 1] * direction[..., 0] - u[..., 0] * direction[..., 1]) > 0.0
    return new_vel, u, binding


def regular_polygon(center: np.ndarray, radius: float, n: int = 12) -> np.ndarray:
    """CCW n-gon (n, 2) that circumscribes the disc (centre (2,), radius [m])."""
    angles = 2.0 * math.pi * np.arange(n) / n
    r = radius / math.cos(math.pi / n)
    return center + r * np.stack([np.cos(angles), np.sin(angles)], -1)


def dedupe_ring(vertices: np.ndarray, tol: float = 1e-9) -> np.ndarray:
    """Drop consecutive duplicate vertices (the padding of shorter polygons), (V, 2) → (V', 2)."""
    keep = np.linalg.norm(vertices - np.roll(vertices, 1, axis=0), axis=-1) > tol
    if not keep.any():
        return vertices[:1]
    return vertices[keep]


class OrcaController(HolonomicBaseline):
    """ORCA through RVO2 (``pyrvo``) → heading controller (SPEC §6 ``orca``).

    Each call builds one RVO2 simulator per env from the observations (positions, achieved
    velocities v (cos θ, sin θ), preferred velocities towards the goals), steps it once and reads the
    new velocities; RVO2 thus carries no hidden state between calls. Robots are discs about their
    reference point holding the footprint, enlarged by ``radius_margin_m``. Parked and stopped robots
    are static discs with zero velocity: as RVO2 agents (``static_as="agent"``, ORCA's reciprocity
    assumption, so a moving robot takes only half the avoidance) or as polygon obstacles
    (``static_as="obstacle"``, full avoidance). Static obstacle parts are RVO2 polygon obstacles.
    Keys: see :class:`HolonomicBaseline`.

    Args:
        limits: robot limits. radius_margin_m: added to the circumscribed radius [m].
        neighbor_dist_m: neighbour range [m]. max_neighbors: neighbours per agent (None = all).
        time_horizon_s, time_horizon_obst_s: τ for agents / obstacles [s].
        max_speed_mps: RVO2 speed disc (None = ``limits.v_max_mps``).
        static_as: ``"agent"`` or ``"obstacle"``.
        **kwargs: see :class:`HolonomicBaseline` (pref_speed_mps, slow_radius_m, ...).
    """

    def __init__(
        self,
        limits: RobotLimits | None = None,
        *,
        radius_margin_m: float = 0.1,
        neighbor_dist_m: float = 15.0,
        max_neighbors: int | None = None,
        time_horizon_s: float = 0.5,
        time_horizon_obst_s: float = 0.5,
        max_speed_mps: float | None = None,
        static_as: str = "agent",
        **kwargs,
    ):
        super().__init__(limits, **kwargs)
        import pyrvo  # noqa: F401 (fail at construction, not at the first step)

        if static_as not in ("agent", "obstacle"):
            raise ValueError(
                f"OrcaController: static_as={static_as!r}; allowed: 'agent', 'obstacle'"
            )
        check_positive("OrcaController", {"radius_margin_m": radius_margin_m},
                       neighbor_dist_m=neighbor_dist_m, time_horizon_s=time_horizon_s,
                       time_horizon_obst_s=time_horizon_obst_s)
        self.radius_margin_m = float(radius_margin_m)
        self.neighbor_dist_m = float(neighbor_dist_m)
        self.max_neighbors = max_neighbors
        self.time_horizon_s = float(time_horizon_s)
        self.time_horizon_obst_s = float(time_horizon_obst_s)
        self.max_speed_mps = float(
            max_speed_mps if max_speed_mps is not None else self.limits.v_max_mps
        )
        self.static_as = static_as

    def plan(self, scene: Scene) -> np.ndarray:
        import pyrvo

        radius = circumradius(scene.footprint) + self.radius_margin_m
        out = np.zeros_like(scene.pos)
        n_env, n = scene.pos.shape[:2]
        for e in range(n_env):
            sim = pyrvo.RVOSimulator()
            sim.set_time_step(self.limits.dt_s)
            as_agent = ~scene.static[e] if self.static_as == "obstacle" else np.ones(n, dtype=bool)
            n_agents = int(as_agent.sum())
            max_nb = n_agents if self.max_neighbors is None else self.max_neighbors
            ids = {}
            for i in np.flatnonzero(as_agent):
                ids[i] = sim.add_agent(
                    scene.pos[e, i].tolist(),
                    self.neighbor_dist_m,
                    max_nb,
                    self.time_horizon_s,
                    self.time_horizon_obst_s,
                    float(radius[e, i]),
                    self.max_speed_mps,
                    scene.vel[e, i].tolist(),
                )
                sim.set_agent_pref_velocity(ids[i], scene.pref[e, i].tolist())
            has_obstacle = False
            for i in np.flatnonzero(~as_agent):
                sim.add_obstacle(regular_polygon(scene.pos[e, i], float(radius[e, i])).tolist())
                has_obstacle = True
            for part in scene.obstacles[e]:
                ring = dedupe_ring(part)
                if len(ring) >= 2:
                    sim.add_obstacle(ring.tolist())
                    has_obstacle = True
            if has_obstacle:
                sim.process_obstacles()
            sim.do_step()
            for i, agent in ids.items():
                out[e, i] = sim.get_agent_velocity(agent).to_tuple()
        return out
