"""A way out of a jam: a robot that stands in a crowd plans round every robot it senses (ours).

``ParkedDetour`` plans round stopped robots only; moving robots are left to the MPC and the
guard. In dense crowds (N = 40) robots jam among moving robots for hundreds of steps.
``Formulation.crowd_escape_steps`` > 0 turns on this rule: a robot that has moved less than
``crowd_escape_m`` over the last ``crowd_escape_steps`` steps, farther than 1 m from its goal,
is jammed. For the next ``crowd_escape_hold_steps`` steps its reference is aimed along a grid
shortest path to its goal that goes round every robot it senses now (moving or not, each as
its circumscribed disc where it stands), the stopped robots it has seen and the obstacle parts
(as their bounding discs). The path is planned again every ``REPLAN_STEPS`` steps of the hold.
Afterwards the robot counts its steps afresh.

The grid and the search are the detour's (``ParkedDetour``'s ``GridGraph``, ``GridSearch``); a
cell closer to an object than the robot's radius + d_safe costs ``penalty`` times more, closer
than its radius ``contact_penalty`` times more, so the field is finite everywhere and a robot
inside a crowd leaves it by the cheapest way. The aim point is the farthest path cell, up to
``lookahead_m`` of grid steps, that the robot sees in a straight line without dipping below the
clearance of either end (``sight.segments_blocked``).
"""

from __future__ import annotations

import numpy as np

from .grid_search import NULL, GridGraph, GridSearch
from .sight import segments_blocked

# Steps between two plans of one escaping robot.
REPLAN_STEPS = 5


class CrowdEscape:
    """Grid shortest paths round discs, for robots jammed in a crowd.

    Args:
        graph: the detour's grid graph; size: cells per side; lo, cell: the grid's low corner and
            cell size [m]; penalty, contact_penalty: cost factors of cells within the needed
            clearance and within the robot's own radius of an object; lookahead_m: how far along
            the path the aim point may lie [m] (grid steps × cell).
    """

    def __init__(self, graph: GridGraph, size: int, lo: float, cell: float,
                 penalty: float = 20.0, contact_penalty: float = 400.0, lookahead_m: float = 2.0):
        if not 1 <= penalty <= contact_penalty:
            raise ValueError(f"CrowdEscape: need 1 <= penalty={penalty} <= contact_penalty="
                             f"{contact_penalty}")
        self.graph, self.size, self.lo, self.cell = graph, int(size), float(lo), float(cell)
        self.penalty, self.contact = float(penalty), float(contact_penalty)
        self.steps = max(1, int(round(lookahead_m / cell)))
        axis = self.lo + self.cell * np.arange(self.size)
        gx, gy = np.meshgrid(axis, axis, indexing="ij")
        self._cells = np.stack([gx.ravel(), gy.ravel()], 1)  # (M, 2) cell centres [m]
        self.plans = 0

    def _node(self, p: np.ndarray) -> int:
        i, j = np.clip(np.rint((p - self.lo) / self.cell), 0, self.size - 1).astype(np.int64)
        return int(i * self.size + j)

    def aim(self, pos: np.ndarray, goal: np.ndarray, radius: float, need: float,
            centres: np.ndarray, radii: np.ndarray) -> np.ndarray:
        """Aim point (2,) [m] for one robot at ``pos`` (2,) heading for ``goal`` (2,), with
        circumscribed ``radius`` and needed clearance ``need`` (radius + d_safe) [m], round the
        discs ``centres`` (J, 2), ``radii`` (J,) [m]. The goal itself when no object is given or
        the robot's cell is its goal's."""
        s_node, g_node = self._node(pos), self._node(goal)
        if not len(centres) or s_node == g_node:
            return goal.copy()
        self.plans += 1
        d = np.linalg.norm(self._cells[:, None, :] - centres[None], axis=-1) - radii[None]
        clear = d.min(1)  # (M,) clearance of each cell centre [m]
        cost = np.where(clear < need, self.penalty, 1.0)
        cost = np.where(clear < radius, self.contact, cost)
        search = GridSearch(self.graph, cost, g_node, np.inf, (1.0, self.contact))
        if not search.reaches(s_node):  # cannot happen on a connected grid; keep the goal
            return goal.copy()
        path = [s_node]
        while len(path) <= self.steps and path[-1] != g_node:
            nxt = int(search.pred[path[-1]])
            if nxt == NULL:
                break
            path.append(nxt)
        cells = self._cells[np.asarray(path[1:])] if len(path) > 1 else goal[None]
        blocked = np.zeros(len(cells), dtype=np.bool_)
        segments_blocked(clear, np.zeros(len(cells), dtype=np.int64), self.size, self.lo,
                         self.cell, np.repeat(pos[None], len(cells), 0), cells,
                         np.full(len(cells), need), blocked)
        free = np.nonzero(~blocked)[0]
        return cells[free[-1]].copy() if len(free) else cells[0].copy()
