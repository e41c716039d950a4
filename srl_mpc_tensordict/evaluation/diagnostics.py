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


__all__ = ["CAUSES", "episode_cause"]
