"""Why an evaluation episode failed: a per-cause breakdown read from the env's final state.

Causes (one per episode, SPEC §2 outcomes refined):

- ``collision_between_steps``: a contact that only the continuous check saw (it fell between
  two control instants); ``collision_at_step``: any other collision.
- timeouts, by the robots still driving at the end (each judged by the nearest object within
  ``near_m`` of its footprint, shapely distances):
  ``stuck_by_static`` (a parked or collided robot, or an obstacle part: a deadlock next to the
  static set), ``mutual_stall`` (another robot still driving), ``stuck_in_open`` (nothing that
  close: the robot is slow, oscillating or circling). An episode takes the first of these that
  any of its robots shows, in that order.
"""

from __future__ import annotations

import numpy as np
import shapely

from .. import keys as K
from ..geometry.polygon import to_world

CAUSES = ("success", "collision_between_steps", "collision_at_step", "stuck_by_static",
          "mutual_stall", "stuck_in_open")


def episode_cause(base, w: int, outcome: str, swept_contacts: int, near_m: float = 0.3) -> str:
    """The cause of world ``w``'s episode (``CAUSES``), from ``base`` (a ``PolygonCrowdEnv``)
    after the episode ended."""
    if outcome == "success":
        return "success"
    if outcome == "collision":
        return "collision_between_steps" if swept_contacts else "collision_at_step"
    arrived, collided = base._arrived[w].numpy(), base._collided[w].numpy()
    driving = ~arrived & ~collided
    polys = shapely.polygons(np.ascontiguousarray(to_world(base._foot[w], base._state[w]).numpy()))
    static = [p for p, s in zip(polys, arrived | collided) if s]
    if base.n_obstacles:
        static += list(shapely.polygons(np.ascontiguousarray(base._obstacles[w].numpy())))
    found = set()
    for i in np.nonzero(driving)[0]:
        d_static = min((polys[i].distance(p) for p in static), default=np.inf)
        d_moving = min((polys[i].distance(polys[j]) for j in np.nonzero(driving)[0] if j != i),
                       default=np.inf)
        if min(d_static, d_moving) > near_m:
            found.add("stuck_in_open")
        elif d_static <= d_moving:
            found.add("stuck_by_static")
        else:
            found.add("mutual_stall")
    for cause in ("stuck_by_static", "mutual_stall", "stuck_in_open"):
        if cause in found:
            return cause
    return "stuck_in_open"


__all__ = ["CAUSES", "DISC_MARGINS_M", "disc_path_margin", "episode_cause", "unfinished_robots"]


# Fields of :func:`unfinished_robots`, in print order.
UNFINISHED_FIELDS = ("episode", "robot", "d_goal_m", "radius_m", "w_p", "w_u", "d_safe_m", "v_mps",
                     "w_radps", "d_parked_m", "d_unfinished_m", "goal_to_parked_m",
                     "parked_within_1m", "goal_disc_blocked", "disc_path_margin_m")

# Clearances [m] beyond a robot's circumscribed radius tried by :func:`disc_path_margin`.
DISC_MARGINS_M = (0.0, 0.05, 0.1, 0.2)


def disc_path_margin(start, goal, radius: float, static, margins=DISC_MARGINS_M,
                     cell_m: float = 0.02, extent_m: tuple[float, float] = (-1.0, 11.0),
                     goal_tolerance_m: float = 0.3) -> float:
    """The largest of ``margins`` [m] at which a disc of radius ``radius + margin`` [m] can move
    from ``start`` (2,) [m] to within ``goal_tolerance_m`` of ``goal`` (2,) [m] past the
    ``static`` shapely geometries (parked footprints, obstacle parts), NaN where none can.

    A grid of ``cell_m`` cells over the square ``extent_m`` (4-connected free cell centres);
    the start counts from the nearest free cell within 5 cells. A disc that fits is a
    sufficient test for the polygon inside it, so a robot left at the end with a margin here
    had a way to its goal; the clearance the controller keeps decides whether it takes it.
    """
    from scipy import ndimage

    xs = np.arange(extent_m[0], extent_m[1] + 0.5 * cell_m, cell_m)
    gx, gy = np.meshgrid(xs, xs, indexing="ij")
    ix, iy = (np.clip(np.round((np.asarray(start, float) - extent_m[0]) / cell_m), 0, len(xs) - 1)
              .astype(int))
    at_goal = np.hypot(gx - goal[0], gy - goal[1]) < goal_tolerance_m
    union = shapely.union_all(list(static))
    best = float("nan")
    for m in sorted(margins):
        blocked = shapely.buffer(union, radius + m)
        shapely.prepare(blocked)
        lab, _ = ndimage.label(~shapely.contains_xy(blocked, gx, gy))
        x0, y0 = max(ix - 5, 0), max(iy - 5, 0)
        near = lab[x0:ix + 6, y0:iy + 6]
        free = np.argwhere(near > 0)
        if not len(free):
            break
        fx, fy = free[np.argmin(np.hypot(free[:, 0] + x0 - ix, free[:, 1] + y0 - iy))]
        if near[fx, fy] in set(np.unique(lab[at_goal & (lab > 0)])):
            best = float(m)
        else:
            break  # a wider disc fits through no gap that a narrower one does not
    return best


def unfinished_robots(td, episodes: list[int], disc_margin_m: float = 0.1) -> list[dict]:
    """Every robot that neither arrived nor collided, read from the public keys of the final
    observation ``td`` (the ``"next"`` of an episode's last step; batch (B, N)).

    Per robot (``UNFINISHED_FIELDS``): its distance to its goal, circumscribed radius, λ at the
    end, last (v, ω), the shapely distances to the nearest parked robot and to the nearest other
    unfinished robot (inf = none), the distance from its goal point to the nearest parked
    footprint, how many parked footprints lie within 1 m of that goal, and whether the goal lies
    inside the disc a disc-based planner (ORCA, AVOCADO) keeps free round a parked robot
    (circumscribed radius + ``disc_margin_m`` each, less the 0.3 m arrival tolerance), which
    such a planner can never reach, and :func:`disc_path_margin`: the largest clearance of
    ``DISC_MARGINS_M`` at which a disc of its circumscribed radius still has a way from where it
    stands to its goal past the parked robots and obstacle parts (NaN = none).

    Args:
        td: final observation; episodes: (B,) the episode index of each world (the first
            ``len(episodes)`` worlds are read).
    """

    state = td.get(K.STATE).double()
    foot = td.get(K.FOOTPRINT).double()
    goal = td.get(K.GOAL).double().numpy()
    arrived = td.get(K.ARRIVED)[..., 0].numpy()
    collided = td.get(K.COLLIDED)[..., 0].numpy()
    lam = td.get(K.MPC_PARAMS).double().numpy()
    vel = td.get(K.VELOCITY).double().numpy()
    world = to_world(foot, state).numpy()
    radius = foot.norm(dim=-1).amax(-1).numpy()
    pos = state[..., :2].numpy()
    obs = td.get(K.OBSTACLE_VERTICES, None)
    obstacles = [[] if obs is None or not obs.shape[1]
                 else list(shapely.polygons(obs[w].double().numpy())) for w in range(len(episodes))]
    rows = []
    for w, ep in enumerate(episodes):
        polys = shapely.polygons(world[w])
        parked = np.nonzero(arrived[w])[0]
        open_ = np.nonzero(~arrived[w] & ~collided[w])[0]
        for i in open_:
            def nearest(idx, geom, i=i, polys=polys):
                d = [geom.distance(polys[j]) for j in idx if j != i]
                return min(d) if d else float("inf")

            g = shapely.Point(goal[w, i])
            disc = np.linalg.norm(goal[w, i] - pos[w, parked], axis=-1) \
                < radius[w, i] + radius[w, parked] + 2 * disc_margin_m - 0.3
            rows.append({
                "episode": int(ep), "robot": int(i),
                "d_goal_m": float(np.linalg.norm(pos[w, i] - goal[w, i])),
                "radius_m": float(radius[w, i]),
                "w_p": float(lam[w, i, 0]), "w_u": float(lam[w, i, 1]), "d_safe_m": float(lam[w, i, 2]),
                "v_mps": float(vel[w, i, 0]), "w_radps": float(vel[w, i, 1]),
                "d_parked_m": nearest(parked, polys[i]), "d_unfinished_m": nearest(open_, polys[i]),
                "goal_to_parked_m": nearest(parked, g),
                "parked_within_1m": int(sum(g.distance(polys[j]) < 1.0 for j in parked)),
                "goal_disc_blocked": bool(disc.any()),
                "disc_path_margin_m": disc_path_margin(pos[w, i], goal[w, i], float(radius[w, i]),
                                                       [polys[j] for j in parked] + obstacles[w]),
            })
    return rows


# Arrival-step bins of ``TimeBudget.table`` (steps; the last bin holds the robots that never
# arrived, at the episode limit).
BUDGET_BINS = (0, 200, 300, 400, 501)


class TimeBudget:
    """Where each robot's time goes before it arrives: path driven against the straight line,
    steps at rest and steps under way, binned by arrival step.

    Call :meth:`update` with every step's ``td`` (the one ``run_episodes`` passes its callback:
    the observation before the step and its ``"next"``; batch (B, N)). A robot counts from the
    reset until the step it arrives (or the chunk's last step); a step "at rest" moves it less
    than ``rest_mps`` × Δt.

    Args:
        n_worlds: how many of the batch's worlds to read (the chunk's, not its padding);
            dt_s: the control period [s]; rest_mps: the speed under which a step is at rest.
    """

    def __init__(self, n_worlds: int, dt_s: float = 0.1, rest_mps: float = 0.1):
        self.n_worlds, self.dt, self.rest = int(n_worlds), float(dt_s), float(rest_mps)
        self.rows: list[tuple[int, float, float, int]] = []
        self._start = self._path = self._rest = self._steps = self._done = None

    def update(self, td) -> None:
        w = self.n_worlds
        pos = td.get(K.STATE)[:w, :, :2].double().numpy()
        nxt = td.get("next")
        new = nxt.get(K.STATE)[:w, :, :2].double().numpy()
        arrived = nxt.get(K.ARRIVED)[:w, :, 0].numpy()
        if self._start is None:
            shape = pos.shape[:2]
            self._start, self._path = pos.copy(), np.zeros(shape)
            self._rest, self._steps = np.zeros(shape, dtype=int), np.zeros(shape, dtype=int)
            self._done = np.zeros(shape, dtype=bool)
        live = ~self._done
        step = np.linalg.norm(new - pos, axis=-1)
        self._path += np.where(live, step, 0.0)
        self._rest += live & (step < self.rest * self.dt)
        self._steps += live
        self._done |= arrived

    def close(self, goal: np.ndarray) -> None:
        """End the chunk: record each robot's (arrival step, straight distance from its start to
        ``goal`` (B, N, 2) [m], path [m], steps at rest) and start afresh."""
        if self._start is None:
            return
        straight = np.linalg.norm(goal[: self.n_worlds] - self._start, axis=-1)
        for a, s, p, r in zip(self._steps.ravel(), straight.ravel(), self._path.ravel(),
                              self._rest.ravel()):
            if a > 0:  # robots that start inside the arrival radius take no step
                self.rows.append((int(a), float(s), float(p), int(r)))
        self._start = None

    def table(self, bins=BUDGET_BINS) -> list[dict]:
        """One row per arrival-step bin: robots, mean straight distance and path [m], median
        path / straight ratio, mean steps at rest and under way, mean speed under way [m/s]."""
        rows = np.array(self.rows, dtype=float).reshape(-1, 4)
        out = []
        for lo, hi in zip(bins[:-1], bins[1:]):
            m = (rows[:, 0] >= lo) & (rows[:, 0] < hi)
            if not m.any():
                continue
            a, s, p, r = rows[m].T
            way = a - r
            out.append({"arrival_steps": f"[{lo}, {hi})", "robots": int(m.sum()),
                        "straight_m": float(s.mean()), "path_m": float(p.mean()),
                        "ratio": float(np.median(p / np.maximum(s, 0.3))),
                        "rest_steps": float(r.mean()), "moving_steps": float(way.mean()),
                        "speed_moving_mps": float(p.sum() / max(way.sum() * self.dt, 1e-9))})
        return out
