"""Guidance round stopped robots: a grid shortest path that re-aims the reference (ours).

The paper's robots track a reference *path* (SPEC §4) but the paper does not say where that path
comes from. With a straight path to the goal, the main cause of timeouts at N ≥ 20 is a robot
that stops in front of parked robots lying across its line to the goal (measured with
``lightning_jobs/diagnose.py``): the MPC's 0.5 s horizon cannot see a way round them.
Parked robots and obstacle parts never move, so a global planner over them is cheap and exact
enough: ``Formulation.detour = True`` turns this on (off in the literal reading and by default).

For each world, a clearance map (distance from every cell centre to the nearest stopped robot or
obstacle part) is rebuilt when the set of stopped robots changes, as the minimum of per-object
distance maps that are computed once per world. A robot whose line keeps farther from every
object's bounding disc than its needed clearance plus the grid's rounding cannot be blocked,
and keeps the plain goal without a look at the map. A robot whose straight segment
to its goal dips below ``radius + d_safe + margin`` of that set (its circumscribed radius, its
current d_safe and ``detour_margin_m``; deeper than at either end, so robots that start or end
next to a parked robot are not counted as blocked) gets a Dijkstra distance-to-goal field over the grid
(8-connected; cells closer than that cost ``detour_penalty`` times more, so the
field is finite everywhere and a robot already inside the margin leaves it the short way). Its
reference is then aimed at the farthest point, up to ``detour_lookahead_m`` of grid steps along
the shortest path (Dijkstra's predecessors), that it sees in a straight line without going deeper into the margin.
Robots whose segment is free keep the plain goal reference, bit for bit. A robot's field is kept
while the static set and its goal stay the same and its needed clearance stays within
``replan_m`` of the one it was planned for (d_safe moves every step in training; re-planning on
each 5 cm of it cost most of the env's time); the sight checks always use the current clearance.
With ``keep_path``, a change of the static set does not re-plan a robot whose path from where it
stands keeps out of the new margin cells: the costs only rise as the set grows, so that path is
still a shortest one (only ties between equal paths may differ from a new search).

A goal next to a parked robot (goals only keep 0.1 m between footprints, less than d_safe) can
be out of reach for a robot that keeps its d_safe. With ``goal_shift_m`` > 0 such a goal moves,
within that radius (below the 0.3 m arrival radius), to where the clearance is largest.

The graph search is ``grid_search.GridSearch``: scipy's csgraph Dijkstra, bit for bit, compiled
with numba as a bucket queue on the fixed grid and paused once the robot's cell is settled (a
later step continues it). ndimage's Euclidean distance transform gives the clearance map; shapely rasterises the
polygons. Everything is deterministic.

Known limits: a stopped polygon that holds no cell centre (a footprint of about 0.1 m, ~0.1 % of
random footprints) is not on the map, so the planner does not plan round it (the MPC still
avoids it). Reference points run on along the aim direction, clipped at the goal distance, not
at the aim point.
"""

from __future__ import annotations

import math

import numpy as np
import shapely
from scipy import ndimage
from scipy.sparse import csr_matrix

from ..geometry.gsf import polygons_from_vertices
from .grid_search import GridGraph, GridSearch
from .sight import segments_blocked

# 8-connected grid moves (the four forward ones; edges are added both ways).
_MOVES = ((1, 0), (0, 1), (1, 1), (1, -1))


# Relative (and absolute, in metres) room above a known path's cost at which a re-plan's search
# stops first (``ParkedDetour._field``).
_SLACK = 0.2

# ``route_slack``: how far [m] from its old route a robot may be to keep it, and the absolute
# room [m] added to the relative slack.
_ROUTE_REACH_M = 0.5


class ParkedDetour:
    """Per-world grid planner round stopped robots and obstacle parts.

    Args:
        num_envs: B worlds; n_robots: N robots per world.
        extent_m: (low, high) of the square grid [m] (robots outside are clamped onto it).
        cell_m: grid resolution [m]; margin_m: clearance added to a robot's circumscribed radius
            [m]; penalty: cost factor of cells inside that clearance; lookahead_m: how far along
            the path the aim point may lie [m], counted as ``lookahead_m / cell_m`` grid steps
            (a diagonal step counts as one, so up to √2 times that on diagonals); goal_shift_m: how far a goal that lies closer
            than the needed clearance to the static set may move away from it [m] (0 = never;
            keep it below the arrival radius so that the shifted goal still counts as arrived);
            replan_m: a robot's path is planned again once its needed clearance differs by more
            than this from the one its path was planned for [m] (0 = on every change).
        keep_path: keep a robot's path when the static set grows but no cell of the path from
            the robot's cell has come within its clearance (``_still_shortest``).
        contact_penalty: cost factor of the cells where a robot's circumscribed disc would
            touch the static set (clearance below its radius; ``aim``'s ``disc``), instead of
            ``penalty`` (None = off: those cells cost ``penalty`` like the rest of the margin).
        route_slack: a detouring robot keeps the route it was aimed along at its last step while
            that route, from its cell nearest the robot (within ``_ROUTE_REACH_M``) and re-costed
            on the current map, costs at most (1 + route_slack) × the shortest path's cost +
            ``_ROUTE_REACH_M``; it is then aimed along it, not along the shortest path, so that
            its route does not change with every change of the map or of its cell (0 = off).
        narrow_m: record in ``narrow`` which robots' paths, from their own cell and over the next
            ``narrow_m`` of grid steps, pass a cell closer than their needed clearance (0 = off).
        commit_m: a detouring robot within this distance [m] of a cell of the path it was
            aimed along at its last step, and in sight of that cell, follows the path on from
            the nearest such cell instead of the shortest path from its own cell, so that a
            robot turning round (or pushed aside) does not flip to the other side of an
            obstacle each time it crosses where the two sides cost the same (0 = off).

    Attributes:
        narrow: (B, N) bool, after ``aim``: the detouring robots whose path ahead is narrower than
            their needed clearance (``narrow_m``; False for the others and in worlds not planned).
        searches, kept: how many Dijkstra searches ran, and how many re-plans ``keep_path``
            skipped, since construction (for benchmarks).
    """

    def __init__(self, num_envs: int, n_robots: int, extent_m: tuple[float, float] = (-1.0, 11.0),
                 cell_m: float = 0.1, margin_m: float = 0.1, penalty: float = 20.0,
                 lookahead_m: float = 3.0, goal_shift_m: float = 0.0, replan_m: float = 0.0,
                 keep_path: bool = False, commit_m: float = 0.0,
                 contact_penalty: float | None = None, narrow_m: float = 0.0,
                 route_slack: float = 0.0):
        if not cell_m > 0:
            raise ValueError(f"ParkedDetour: cell_m={cell_m} must be > 0")
        if not extent_m[1] - extent_m[0] > 2 * cell_m:
            raise ValueError(f"ParkedDetour: extent_m={extent_m} must span more than two cells")
        if contact_penalty is not None and not contact_penalty >= penalty:
            raise ValueError(f"ParkedDetour: contact_penalty={contact_penalty} must be None (off) "
                             f"or >= penalty={penalty}")
        self.contact_penalty = None if contact_penalty is None else float(contact_penalty)
        if not route_slack >= 0:
            raise ValueError(f"ParkedDetour: route_slack={route_slack} must be >= 0 (0 = off)")
        self.route_slack = float(route_slack)
        if not narrow_m >= 0:
            raise ValueError(f"ParkedDetour: narrow_m={narrow_m} must be >= 0 (0 = off)")
        self.narrow_steps = int(np.ceil(narrow_m / cell_m - 1e-9))
        self.narrow = np.zeros((num_envs, n_robots), dtype=bool)
        if margin_m < 0 or penalty < 1 or lookahead_m <= 0:
            raise ValueError(f"ParkedDetour: margin_m={margin_m} must be >= 0, penalty={penalty} "
                             f">= 1 and lookahead_m={lookahead_m} > 0")
        self.b, self.n = num_envs, n_robots
        self.lo, self.cell = float(extent_m[0]), float(cell_m)
        self.size = int(round((extent_m[1] - extent_m[0]) / cell_m)) + 1
        self.margin, self.penalty, self.lookahead = float(margin_m), float(penalty), float(lookahead_m)
        self._near = max(1, int(round(0.5 / self.cell)))
        if goal_shift_m < 0 or replan_m < 0 or commit_m < 0:
            raise ValueError(f"ParkedDetour: goal_shift_m={goal_shift_m}, replan_m={replan_m} "
                             f"and commit_m={commit_m} must be >= 0")
        self.commit_m = float(commit_m)
        self.replan_m = float(replan_m)
        self.keep_path = bool(keep_path)
        self.searches = self.kept = 0
        self.goal_shift_m = float(goal_shift_m)
        axis = self.lo + self.cell * np.arange(self.size)
        self._gx, self._gy = np.meshgrid(axis, axis, indexing="ij")
        self._ij = np.indices((self.size, self.size), dtype=np.int32)
        idx = np.arange(self.size * self.size).reshape(self.size, self.size)
        src, dst, length = [], [], []
        for dx, dy in _MOVES:
            j0, j1 = max(0, -dy), self.size - max(0, dy)
            src.append(idx[: self.size - dx, j0:j1].ravel())
            dst.append(idx[dx:, j0 + dy:j1 + dy].ravel())
            length.append(np.full(src[-1].size, np.hypot(dx, dy) * self.cell))
        self._src, self._dst = np.concatenate(src), np.concatenate(dst)
        self._len = np.concatenate(length)
        # One CSR structure for every grid graph (the one scipy's COO → CSR gives), built once
        # with the edge ids as data: ``order`` puts per-edge values in its entry order. The
        # search reads each entry's weight as half its length × the sum of its two cells' costs.
        m = self.size * self.size
        tpl = csr_matrix((np.arange(1.0, 2 * self._src.size + 1),
                          (np.r_[self._src, self._dst], np.r_[self._dst, self._src])), shape=(m, m))
        order = tpl.data.astype(np.int64) - 1
        self._grid = GridGraph.from_csr(tpl.indptr, tpl.indices,
                                        np.r_[self._len, self._len][order] * 0.5)
        self.reset()

    @property
    def graph(self) -> GridGraph:
        """The grid graph every search runs on (shared with ``guidance/crowd.py``)."""
        return self._grid

    def reset(self, worlds=None) -> None:
        """Forget the maps of ``worlds`` (all by default), e.g. after a reset or respawn."""
        worlds = range(self.b) if worlds is None else worlds
        if not hasattr(self, "_clears"):
            # per world: {known stopped set (bytes): clearance map}, {object: rasterised cells}
            self._clears: list[dict] = [{} for _ in range(self.b)]
            self._occ: list[dict] = [{} for _ in range(self.b)]
            self._sq: list[dict] = [{} for _ in range(self.b)]  # {object: squared distance map}
            self._fields: dict = {}
            self._paths: dict = {}  # {(world, robot): (L,) cells it was last aimed along}
            self._routes: dict = {}  # {(world, robot): (goal cell, (L,) its whole route)}
        for bi in worlds:
            for k in [k for k in self._paths if k[0] == bi]:
                del self._paths[k]
            for k in [k for k in self._routes if k[0] == bi]:
                del self._routes[k]
            self._clears[bi] = {}
            self._occ[bi] = {}
            self._sq[bi] = {}
            for k in [k for k in self._fields if k[0] == bi]:
                del self._fields[k]

    # ------------------------------------------------------------------ maps
    def _cells(self, xy: np.ndarray) -> np.ndarray:
        """(..., 2) [m] → (..., 2) int grid indices, clamped onto the grid."""
        return np.clip(np.rint((xy - self.lo) / self.cell), 0, self.size - 1).astype(np.int64)

    def _raster(self, g) -> tuple:
        """The grid cells whose centres lie in polygon ``g``: (i0, i1, j0, j1, mask) on its
        bounding box."""
        x0, y0, x1, y1 = g.bounds
        i0, j0 = self._cells(np.array([x0, y0]) - self.cell)
        i1, j1 = self._cells(np.array([x1, y1]) + self.cell) + 1
        return i0, i1, j0, j1, shapely.contains_xy(g, self._gx[i0:i1, j0:j1], self._gy[i0:i1, j0:j1])

    def _object_sq(self, bi: int, key: tuple, robot_vertices: np.ndarray, obstacle_polys):
        """(size, size) int32 squared distance, in cells², from every cell centre to the nearest
        cell centre inside object ``key`` of world ``bi`` (None where it holds none). Cached until
        the world's maps are reset: stopped robots and obstacle parts do not move."""
        cache = self._sq[bi]
        if key not in cache:
            occ_cache = self._occ[bi]
            if key not in occ_cache:
                g = (polygons_from_vertices(robot_vertices[key[1]][None])[0] if key[0] == "robot"
                     else obstacle_polys[key[1]])
                occ_cache[key] = self._raster(g)
            i0, i1, j0, j1, cells = occ_cache[key]
            if not cells.any():
                cache[key] = None
            else:
                occ = np.zeros((self.size, self.size), dtype=bool)
                occ[i0:i1, j0:j1] = cells
                # scipy's feature transform gives the nearest occupied cell; the squared
                # distance stays an exact integer (its distance map is the square root of it).
                d = ndimage.distance_transform_edt(~occ, return_distances=False,
                                                   return_indices=True) - self._ij
                cache[key] = d[0] * d[0] + d[1] * d[1]
        return cache[key]

    def _clearance(self, bi: int, stopped: np.ndarray, robot_vertices: np.ndarray,
                   obstacle_polys) -> np.ndarray:
        """Clearance map of world ``bi`` round the robots ``stopped`` ((N,) bool) and its obstacle
        parts: the distance from each cell centre to the nearest occupied one, less half a cell
        for the polygon edge lying between centres (0 inside; inf with nothing on the map).

        The nearest occupied cell of a union is the nearest of each object's own, so the map is
        the minimum of per-object squared distance maps, each computed once per world reset:
        bit for bit the Euclidean distance transform of the union, without one per stopped set
        (``tests/test_detour.py`` checks it against ``ndimage.distance_transform_edt``).
        """
        keys = [("robot", int(j)) for j in np.nonzero(stopped)[0]]
        if obstacle_polys is not None:
            keys += [("obstacle", m) for m in range(len(obstacle_polys))]
        maps = [sq for sq in (self._object_sq(bi, k, robot_vertices, obstacle_polys) for k in keys)
                if sq is not None]
        if not maps:  # nothing large enough to hold a cell centre: nothing to plan round
            return np.full((self.size, self.size), np.inf)
        sq = maps[0] if len(maps) == 1 else np.minimum.reduce(maps)
        return np.maximum(np.sqrt(sq.astype(np.float64)) * self.cell - 0.5 * self.cell, 0.0)

    def _factor(self, clear: np.ndarray, thr: float, contact: float | None) -> np.ndarray:
        """Cost factor of cells of clearance ``clear``: ``penalty`` closer than ``thr``,
        ``contact_penalty`` closer than ``contact`` (the robot's disc would touch; None = no such
        tier), else 1."""
        cost = np.where(clear < thr, self.penalty, 1.0)
        if contact is not None:
            cost = np.where(clear < contact, self.contact_penalty, cost)
        return cost

    def _costs(self, bi: int, known: bytes, thr: float, contact: float | None = None) -> np.ndarray:
        """(size²,) cost factor of every cell of world ``bi`` round the stopped set ``known`` for
        clearance ``thr`` (``_factor``; cached while that set is in use; robots that know the
        same set and need the same clearances share it). An edge of the grid graph costs its
        length × the mean of its two cells' factors."""
        key = (bi, "graph", known, round(thr, 6)) + (() if contact is None else (round(contact, 6),))
        cached = self._fields.get(key)
        if cached is not None:
            return cached[1]
        cost = self._factor(self._clears[bi][known], thr, contact).ravel()
        self._fields[key] = (known, cost)
        return cost

    def _field(self, bi: int, i: int, known: bytes, goal: np.ndarray, thr: float,
               start: np.ndarray, contact: float | None = None) -> GridSearch:
        """The Dijkstra search rooted at ``goal``'s cell that gives the robot at ``start`` its
        path: its ``pred`` holds the predecessor of every settled cell on its shortest path to
        the goal (−9999 at the goal), and ``start``'s cell is settled when it is within reach.

        Dijkstra stops at the cost of one known path from ``start``'s cell (the grid line to the
        goal): every cell on the shortest path from there costs less, so the path is the one the
        full search finds (up to ties). A cached field whose search did not reach the robot's
        current cell is searched again.

        The search first stops sooner, at the robot's previous path (planned for another
        clearance or static set) re-costed now, with ``_SLACK`` to spare, when that is below the
        line's cost. A cached field from such a search that does not reach the robot's cell is
        first searched on to the line's cost, with the clearance it was planned for: so every
        field the planner uses equals the one the line's bound gives.
        """
        key = (bi, i)
        cached = self._fields.get(key)
        tag = (known, tuple(goal.round(6)), round(thr, 6),
               None if contact is None else round(contact, 6))
        clear = self._clears[bi][known]
        si, sj = self._cells(start)
        gi, gj = self._cells(goal)
        s_node, g_node = si * self.size + sj, gi * self.size + gj
        if (cached is not None and cached[0][:2] == tag[:2] and cached[0][3] == tag[3]
                and abs(cached[0][2] - tag[2]) <= self.replan_m + 1e-9):
            if cached[1].reaches(s_node):
                return cached[1]
            if cached[3] < cached[2]:  # searched to the previous path only: on to the line
                search = self._search(bi, known, cached[0][2], g_node, cached[2], contact)
                self._fields[key] = (cached[0], search, cached[2], cached[2], clear)
                if search.reaches(s_node):
                    return search
        elif (self.keep_path and cached is not None and cached[0][1] == tag[1]
              and cached[0][3] == tag[3] and abs(cached[0][2] - tag[2]) <= self.replan_m + 1e-9
              and self._still_shortest(cached, clear, s_node, g_node)):
            self.kept += 1
            return cached[1]
        line = self._line_cost(clear, thr, (si, sj), (gi, gj), contact)
        limit = line
        previous = cached
        if previous is not None and previous[0][1] == tag[1]:
            cost = self._path_cost(previous[1], clear, thr, s_node, g_node, contact)
            limit = min(line, cost * (1 + _SLACK) + _SLACK)
        search = self._search(bi, known, thr, g_node, limit, contact)
        search.reaches(s_node)  # settles the robot's cell: its path is final
        self._fields[key] = (tag, search, line, limit, clear)
        return search

    def _still_shortest(self, cached: tuple, clear: np.ndarray, s_node: int, g_node: int) -> bool:
        """Whether the path that field ``cached`` gives from ``s_node`` is still a shortest one on
        map ``clear``, which is no clearer anywhere than the map the field was searched on (the
        static set only grows).

        Dijkstra's field holds shortest paths on its own graph. On ``clear`` no edge costs less,
        so a path whose cells all keep the cost they had (none has come within the clearance the
        field was planned for) costs what it did, and no other path costs less."""
        tag, search, clear0 = cached[0], cached[1], cached[4]
        if not (clear <= clear0).all():  # the set is not a superset of the planned one
            return False
        cells = self._trace(search, s_node, g_node)
        if cells is None:
            return False
        thr, contact = tag[2], tag[3]
        ci, cj = cells // self.size, cells % self.size
        return not (self._factor(clear[ci, cj], thr, contact)
                    != self._factor(clear0[ci, cj], thr, contact)).any()

    @staticmethod
    def _trace(search: GridSearch, s_node: int, g_node: int) -> np.ndarray | None:
        """(L,) the cells of the path ``search`` gives from ``s_node`` to ``g_node``, both
        included (None if it gives none)."""
        if not search.reaches(s_node):
            return None
        pred = search.pred
        nodes, node = [s_node], s_node
        while node != g_node:
            node = int(pred[node])
            if node < 0 or len(nodes) > pred.size:
                return None
            nodes.append(node)
        return np.array(nodes)

    def _search(self, bi: int, known: bytes, thr: float, g_node: int, limit: float,
                contact: float | None = None) -> GridSearch:
        """Dijkstra on world ``bi``'s grid graph round ``known`` for clearance ``thr`` (and
        ``contact``), rooted at ``g_node`` and stopped at cost ``limit`` (not run yet: it runs
        as far as it is asked)."""
        self.searches += 1
        top = self.penalty if contact is None else self.contact_penalty
        return GridSearch(self._grid, self._costs(bi, known, thr, contact), g_node,
                          limit * (1 + 1e-9) + 1e-9, cost_bounds=(1.0, top))

    def _line_cost(self, clear: np.ndarray, thr: float, a, b, contact: float | None = None) -> float:
        """Cost, in the grid graph for clearance ``thr``, of the 8-connected grid line from cell
        ``a`` to cell ``b`` (cells with ``clear`` < ``thr`` cost ``penalty``): a bound on the
        shortest path."""
        n = max(abs(b[0] - a[0]), abs(b[1] - a[1]))
        if n == 0:
            return 0.0
        t = np.arange(n + 1) / n
        ci = np.rint(a[0] + t * (b[0] - a[0])).astype(np.int64)
        cj = np.rint(a[1] + t * (b[1] - a[1])).astype(np.int64)
        return self._chain_cost(clear, thr, ci, cj, contact)

    def _path_cost(self, search: GridSearch, clear: np.ndarray, thr: float, s_node: int,
                   g_node: int, contact: float | None = None) -> float:
        """Cost, in the grid graph for clearance ``thr`` over ``clear``, of the path ``search``
        gives from ``s_node`` to ``g_node`` (inf if it gives none)."""
        cells = self._trace(search, s_node, g_node)
        if cells is None:
            return math.inf
        return self._chain_cost(clear, thr, cells // self.size, cells % self.size, contact)

    def _chain_cost(self, clear: np.ndarray, thr: float, ci: np.ndarray, cj: np.ndarray,
                    contact: float | None = None) -> float:
        """Cost of the chain of adjacent cells (ci, cj), with the grid graph's edge weights:
        length × the mean of the two cells' costs (``_factor``)."""
        cost = self._factor(clear[ci, cj], thr, contact)
        step = np.hypot(np.diff(ci), np.diff(cj)) * self.cell
        return float((step * 0.5 * (cost[:-1] + cost[1:])).sum())

    def _blocked(self, clear, start: np.ndarray, ends: np.ndarray, thr,
                 which: np.ndarray | None = None) -> np.ndarray:
        """(E,) whether the segments start[e] → ends[e] dip below min(thr, clearance at either
        end) (``start`` (2,) or (E, 2), ``thr`` scalar or (E,)). Each segment is sampled every
        half cell from its start, independently of the others. ``clear`` is one clearance map,
        or a list of maps with ``which`` (E,) the map of each segment."""
        start = np.broadcast_to(start, ends.shape)
        e_all = ends.shape[0]
        thr = np.broadcast_to(np.asarray(thr, dtype=np.float64).reshape(-1), (e_all,))
        if which is None:
            flat, base = clear.ravel(), np.zeros(e_all, dtype=np.int64)
        else:
            flat = self._stacked(clear)
            base = np.asarray(which, dtype=np.int64) * (self.size * self.size)
        out = np.empty(e_all, dtype=bool)
        # Compiled: each segment stops at its first sample that fails (``sight.py``).
        segments_blocked(flat, base, self.size, self.lo, self.cell, np.ascontiguousarray(start),
                         np.ascontiguousarray(ends), np.ascontiguousarray(thr), out)
        return out

    def _stacked(self, maps: list) -> np.ndarray:
        """The clearance maps ``maps`` raveled one after the other (cached while the same map
        objects come again, as within one ``aim`` call; the cache holds them, so their ids stay
        theirs)."""
        key = tuple(id(m) for m in maps)
        cached = getattr(self, "_stack", None)
        if cached is None or cached[0] != key:
            cached = self._stack = (key, np.concatenate([m.ravel() for m in maps]), list(maps))
        return cached[1]

    # ------------------------------------------------------------------ aim points
    def aim(self, pos: np.ndarray, goal: np.ndarray, radius: np.ndarray, active: np.ndarray,
            stopped: np.ndarray, robot_vertices: np.ndarray, obstacle_polys=None, line_start=None,
            worlds=None, known: np.ndarray | None = None,
            disc: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Aim points for the reference.

        Args:
            pos, goal: (B, N, 2) positions and goals [m]; radius: (B, N) the clearance each robot
            needs besides ``margin_m`` [m] (the env passes circumscribed radius + d_safe);
            active: (B, N) bool robots that still drive; stopped: (B, N) bool arrived or collided
            robots (the static set); robot_vertices: (B, N, V, 2) world vertices of the robots
            [m] (only the stopped ones are read, once per world reset);
            obstacle_polys: (B, M) shapely obstacle parts or None (a known map); line_start:
            (B, N, 2) where the line the reference follows starts, if not at the robot (the path
            reference's projection onto its start → goal line): a robot also counts as blocked
            when that line is; worlds: indices of the worlds to plan (default all; the others
            get the plain goal); known: (B, N, N) bool, the robots each robot knows of (it has
            sensed them, SPEC §9): robot i plans round the stopped robots it knows only
            (default: every stopped robot of its world); disc: (B, N) each robot's
            circumscribed radius [m], for ``contact_penalty`` (needed when that is set).

        Returns:
            aim (B, N, 2) [m] (the goal where no detour is needed), target (B, N, 2) the goal the
            reference ends at (shifted away from the static set, see ``goal_shift_m``) and
            used (B, N) bool where either differs from the plain goal reference.
        """
        aim, target = goal.copy(), goal.copy()
        used = np.zeros(active.shape, dtype=bool)
        self.narrow[list(range(self.b)) if worlds is None else list(worlds)] = False
        if self.commit_m > 0:
            # Only the robots that detour at this step keep a path; ``_committed`` reads the
            # last step's.
            planned = set(range(self.b) if worlds is None else (int(w) for w in worlds))
            self._last_paths = self._paths
            self._paths = {k: v for k, v in self._paths.items() if k[0] not in planned}
        near = self._near_static(pos, goal, radius, active, stopped, robot_vertices,
                                 obstacle_polys, line_start, known)
        jobs = []  # (world, stopped set, robots): each robot plans round its world's set
        for bi in range(self.b) if worlds is None else worlds:
            idx_all = np.nonzero(active[bi])[0]
            if known is None:
                groups = {stopped[bi].tobytes(): (stopped[bi], idx_all)}
            else:
                sets = known[bi] & stopped[bi][None, :]  # (N, N) what each robot plans round
                groups = {}
                for i in idx_all:
                    key = sets[i].tobytes()
                    groups.setdefault(key, (sets[i], []))[1].append(i)
                groups = {k: (m, np.asarray(v, dtype=np.int64)) for k, (m, v) in groups.items()}
            clears = self._clears[bi]
            for key in [k for k in clears if k not in groups]:  # sets no robot plans round now
                del clears[key]
            for key in [k for k in self._fields if k[0] == bi and k[1] == "graph"
                        and k[2] not in groups]:
                del self._fields[key]
            for key, (mask, idx) in groups.items():
                idx = idx[near[bi, idx]]  # the others keep the plain goal (``_near_static``)
                if not idx.size:
                    continue
                if key not in clears:
                    obst = None if obstacle_polys is None else obstacle_polys[bi]
                    clears[key] = self._clearance(bi, mask, robot_vertices[bi], obst)
                if np.isfinite(clears[key]).any():
                    jobs.append((bi, key, idx))
        if self.contact_penalty is not None and disc is None:
            raise ValueError("ParkedDetour.aim: contact_penalty is set, so disc (B, N), each "
                             "robot's circumscribed radius [m], is needed")
        if jobs:
            self._aim_jobs(jobs, pos, goal, radius, line_start, aim, target, used,
                           None if self.contact_penalty is None else disc)
        return aim, target, used

    def _near_static(self, pos, goal, radius, active, stopped, robot_vertices, obstacle_polys,
                     line_start, known) -> np.ndarray:
        """(B, N) bool: active robots whose lines to the goal may come within their needed
        clearance of an object they plan round; the others can be neither blocked nor have their
        goal shifted, so they keep the plain goal without a look at the map.

        The test is exact, not a heuristic: every occupied cell centre lies in its object's
        bounding disc (vertex mean, farthest vertex), a sample on a line rounds to a cell centre
        at most √2/2 cell away, and the map subtracts half a cell. A line whose distance to every
        disc is at least the needed clearance plus those (√2/2 + 1/2) cells has a clearance of
        at least that on every sample, where ``_blocked`` finds nothing. Lines that leave the
        grid (whose samples are clamped onto it) always count as near.
        """
        half = 0.5 * self.cell
        thr = half * np.ceil((radius + self.margin) / half - 1e-9)  # as in ``_aim_jobs``
        reach = thr + (math.sqrt(0.5) + 0.5) * self.cell + 1e-6  # (B, N)
        centre = robot_vertices.mean(-2)  # (B, N, 2)
        r = np.linalg.norm(robot_vertices - centre[..., None, :], axis=-1).max(-1)  # (B, N)
        plans_round = stopped[:, None, :] if known is None else known & stopped[:, None, :]
        hi = self.lo + self.cell * (self.size - 1)
        starts = [pos] if line_start is None else [pos, line_start]
        discs = None if obstacle_polys is None else self._obstacle_discs(obstacle_polys)
        near = np.zeros(active.shape, dtype=bool)
        for a in starts:
            near |= ((a < self.lo) | (a > hi) | (goal < self.lo) | (goal > hi)).any(-1)
            gap = self._segment_gap(a, goal, centre, r)  # (B, N, N)
            near |= (plans_round & (gap < reach[..., None])).any(-1)
            if discs is not None:
                near |= (self._segment_gap(a, goal, *discs) < reach[..., None]).any(-1)
        return near & active

    @staticmethod
    def _segment_gap(a: np.ndarray, b: np.ndarray, centre: np.ndarray, r: np.ndarray):
        """(B, N, O) distance from the segments a → b ((B, N, 2)) to the discs (centre (B, O, 2),
        radius (B, O)), negative inside."""
        seg = (b - a)[:, :, None, :]
        rel = centre[:, None, :, :] - a[:, :, None, :]
        t = np.clip((rel * seg).sum(-1) / np.maximum((seg * seg).sum(-1), 1e-12), 0.0, 1.0)
        return np.linalg.norm(rel - t[..., None] * seg, axis=-1) - r[:, None, :]

    def _obstacle_discs(self, obstacle_polys) -> tuple[np.ndarray, np.ndarray]:
        """(B, M, 2) centres and (B, M) radii of discs that hold each obstacle part (radius −inf
        for an empty part; cached while the env passes the same array: obstacles stay put)."""
        cached = getattr(self, "_odiscs", None)
        if cached is not None and cached[0] is obstacle_polys:
            return cached[1], cached[2]
        polys = np.asarray(obstacle_polys, dtype=object)
        flat = polys.ravel()
        xy, owner = shapely.get_coordinates(flat, return_index=True)
        count = np.bincount(owner, minlength=flat.size)
        centre = np.zeros((flat.size, 2))
        np.add.at(centre, owner, xy)
        centre /= np.maximum(count, 1)[:, None]
        r = np.full(flat.size, -np.inf)
        np.maximum.at(r, owner, np.linalg.norm(xy - centre[owner], axis=-1))
        out = centre.reshape(*polys.shape, 2), r.reshape(polys.shape)
        self._odiscs = (obstacle_polys, *out)
        return out

    def _aim_jobs(self, jobs, pos, goal, radius, line_start, aim, target, used,
                  disc=None) -> None:
        """``aim`` for the robots of every job (world ``bi``, stopped set ``key``, robots
        ``idx``), each robot on its own world's map of that set (writes ``aim``, ``target`` and
        ``used`` in place). The sight checks of all jobs go through one ``_blocked`` call per
        stage (each segment is sampled on its own map, so this is the per-robot answer)."""
        maps = [self._clears[bi][key] for bi, key, _ in jobs]
        which = np.concatenate([np.full(idx.size, m) for m, (_, _, idx) in enumerate(jobs)])
        bis = np.concatenate([np.full(idx.size, bi) for bi, _, idx in jobs])
        ids = np.concatenate([idx for _, _, idx in jobs])
        keys = [key for _, key, idx in jobs for _ in range(idx.size)]
        # Quantised to half a cell, so a d_safe that drifts does not re-plan every step.
        half = 0.5 * self.cell
        thr = half * np.ceil((radius[bis, ids] + self.margin) / half - 1e-9)
        goals = goal[bis, ids].copy()
        if self.goal_shift_m > 0:
            for e in range(ids.size):
                goals[e] = self._shift_goal(maps[which[e]], goal[bis[e], ids[e]], float(thr[e]))
            shifted = (goals != goal[bis, ids]).any(-1)
            target[bis, ids] = goals
            aim[bis, ids] = goals
            used[bis, ids] |= shifted
        ps = pos[bis, ids]
        if line_start is None:
            blocked = self._blocked(maps, ps, goals, thr, which)
        else:  # both lines in one call (each segment is sampled on its own)
            both = self._blocked(maps, np.concatenate([ps, line_start[bis, ids]]),
                                 np.concatenate([goals, goals]), np.concatenate([thr, thr]),
                                 np.concatenate([which, which]))
            blocked = both[:ids.size] | both[ids.size:]
        es = np.nonzero(blocked)[0]
        if not es.size:
            return
        # The contact tier's threshold, rounded down to half a cell: only cells where the disc
        # surely touches (up to the map's own rounding) cost ``contact_penalty``.
        contact = (None if disc is None else
                   half * np.floor(disc[bis[es], ids[es]] / half + 1e-9))
        fields = [self._field(bis[e], ids[e], keys[e], goals[e], float(thr[e]), ps[e],
                              None if contact is None else float(contact[k]))
                  for k, e in enumerate(es)]
        aim[bis[es], ids[es]] = self._aim_many(fields, maps, ps[es], goals[es], thr[es], which[es],
                                               robots=(bis[es], ids[es]))
        used[bis[es], ids[es]] = True

    def _committed(self, preds, clear, ps, thrs, which, robots, ci, cj, g_nodes):
        """(E,), (E,) the cells to trace the E robots' paths from (``commit_m``): the cell of
        the path a robot was last aimed along that is nearest to it, where that lies within
        ``commit_m``, in sight (``_blocked``) and on its current field (the path from there is
        the old one wherever the field is unchanged); else the robot's own cell."""
        ci, cj = ci.copy(), cj.copy()
        cand, anchors = [], []
        for e in range(len(preds)):
            old = self._last_paths.get((int(robots[0][e]), int(robots[1][e])))
            if old is None:
                continue
            pts = self.lo + self.cell * np.stack([old // self.size, old % self.size], -1)
            dist = np.linalg.norm(pts - ps[e], axis=-1)
            k = int(np.argmin(dist))
            if dist[k] <= self.commit_m and preds[e].reaches(int(old[k])):
                cand.append(e)
                anchors.append(old[k])
        if cand:
            cand, anchors = np.asarray(cand), np.asarray(anchors)
            ends = self.lo + self.cell * np.stack([anchors // self.size, anchors % self.size], -1)
            free = ~self._blocked(clear, ps[cand], ends.astype(np.float64), thrs[cand],
                                  None if which is None else which[cand])
            ci[cand[free]], cj[cand[free]] = anchors[free] // self.size, anchors[free] % self.size
        return ci, cj

    def _shift_goal(self, clear: np.ndarray, g: np.ndarray, thr: float) -> np.ndarray:
        """A goal closer than ``thr`` to the static set moves, by at most ``goal_shift_m``, to
        the cell of the largest clearance (capped at ``thr``; the nearest such cell to the goal)."""
        gi, gj = self._cells(g)
        if clear[gi, gj] >= thr:
            return g
        r = int(np.floor(self.goal_shift_m / self.cell))
        di, dj = np.meshgrid(np.arange(-r, r + 1), np.arange(-r, r + 1), indexing="ij")
        cells = np.stack([gi + di.ravel(), gj + dj.ravel()], -1)
        cells = cells[(cells >= 0).all(-1) & (cells < self.size).all(-1)]
        pts = self.lo + self.cell * cells
        off = np.linalg.norm(pts - g, axis=-1)
        keep = off <= self.goal_shift_m
        cells, pts, off = cells[keep], pts[keep], off[keep]
        c = np.minimum(clear[cells[:, 0], cells[:, 1]], thr)
        if c.max() <= clear[gi, gj]:
            return g
        best = np.nonzero(c >= c.max() - 1e-12)[0]
        return pts[best[np.argmin(off[best])]]

    def _aim_many(self, preds: list, clear, ps: np.ndarray, gs: np.ndarray, thrs: np.ndarray,
                  which: np.ndarray | None = None, robots: tuple | None = None) -> np.ndarray:
        """(E, 2) aim points of E robots at ``ps`` heading for ``gs`` with needed clearances
        ``thrs``, each along its own search ``preds[e]`` (a ``GridSearch`` that has settled the
        robot's cell, see ``_field``): the farthest point of the first
        ``lookahead_m`` of its path that is in sight (on map ``clear``, or ``clear[which[e]]``).

        The sight checks of all robots go through one ``_blocked`` call per stage (each segment
        is sampled on its own, so this is the per-robot answer). ``robots``: their (world,
        robot) indices, ((E,), (E,)), for ``commit_m``: each path is traced from the robot's
        cell, or from its committed cell (``_committed``)."""
        out = gs.copy()
        steps = int(np.ceil(self.lookahead / self.cell))
        e_all = len(preds)
        ci, cj = np.moveaxis(self._cells(ps), -1, 0)
        gi, gj = np.moveaxis(self._cells(gs), -1, 0)
        if self.commit_m > 0 and robots is not None:
            ci, cj = self._committed(preds, clear, ps, thrs, which, robots, ci, cj, gi * self.size + gj)
        # Every robot's path, traced along its own predecessors in one array pass per step: a
        # robot stops at the goal cell (−9999, or cut off, which the finite costs rule out).
        stack = np.stack([p.pred for p in preds])  # (E, size²); settled along every path
        rows_e = np.arange(e_all)
        node = ci * self.size + cj
        nodes = np.empty((e_all, steps), dtype=np.int64)
        alive = np.ones(e_all, dtype=bool)
        lengths = np.zeros(e_all, dtype=np.int64)
        for k in range(steps):
            nxt = np.where(alive, stack[rows_e, np.where(alive, node, 0)], -1)
            alive &= nxt >= 0
            node = np.where(alive, nxt, node)
            nodes[:, k] = node
            lengths += alive
            if not alive.any():
                break
        if self.route_slack > 0 and robots is not None:
            self._keep_routes(preds, clear, ps, thrs, which, robots, ci * self.size + cj,
                              gi * self.size + gj, nodes, lengths)
        if self.narrow_steps > 0 and robots is not None:
            # The robot's own cell and the next ``narrow_steps`` cells of its path.
            own = ci * self.size + cj
            for e in range(e_all):
                cells = np.r_[own[e], nodes[e, :min(int(lengths[e]), self.narrow_steps)]]
                m = clear if which is None else clear[which[e]]
                self.narrow[int(robots[0][e]), int(robots[1][e])] = bool(
                    (m.ravel()[cells] < thrs[e]).any())
        if self.commit_m > 0 and robots is not None:
            start = ci * self.size + cj
            for e in range(e_all):
                self._paths[(int(robots[0][e]), int(robots[1][e]))] = np.r_[start[e],
                                                                           nodes[e, :lengths[e]]]
        rows = np.nonzero(lengths > 0)[0]
        if not rows.size:
            return out
        paths = []
        for e in rows:
            cells = nodes[e, :lengths[e]]
            pts = (self.lo + self.cell * np.stack([cells // self.size, cells % self.size], -1)
                   ).astype(np.float64)
            if cells[-1] == gi[e] * self.size + gj[e]:
                pts[-1] = gs[e]
            paths.append(pts)
        sub = None if which is None else which[rows]
        # The farthest path point in sight; none in sight (the robot is in a corner of the
        # margin): half a metre along the path, which itself keeps out of the margin. The
        # farthest points alone are checked first: in open space they are in sight, and the
        # answer is the same as checking every point.
        far_blocked = self._blocked(clear, ps[rows], np.stack([q[-1] for q in paths]), thrs[rows],
                                    sub)
        for r, pts in zip(rows[~far_blocked], [q for q, b in zip(paths, far_blocked) if not b]):
            out[r] = pts[-1]
        again = np.nonzero(far_blocked)[0]
        if again.size:
            counts = [len(paths[a]) for a in again]
            starts = np.repeat(ps[rows[again]], counts, axis=0)
            free = ~self._blocked(clear, starts, np.concatenate([paths[a] for a in again]),
                                  np.repeat(thrs[rows[again]], counts),
                                  None if sub is None else np.repeat(sub[again], counts))
            for a, f in zip(again, np.split(free, np.cumsum(counts)[:-1])):
                pts = paths[a]
                k = int(np.nonzero(f)[0].max()) if f.any() else min(len(pts), self._near) - 1
                out[rows[a]] = pts[k]
        return out

    def _keep_routes(self, preds, clear, ps, thrs, which, robots, starts, g_nodes, nodes,
                     lengths) -> None:
        """``route_slack``: each robot's route is its old one, from the old route's cell nearest
        to the robot (at ``ps``; its path starts at cell ``starts``), where that lies within
        ``_ROUTE_REACH_M`` and costs at most (1 + route_slack) × the shortest path's +
        ``_ROUTE_REACH_M`` (the distance to that cell included); else its shortest path. A kept route replaces the traced path's first cells
        (``nodes`` (E, steps), ``lengths`` (E,), in place), so the robot is aimed along it as
        along any path. Each robot's route is remembered."""
        steps = nodes.shape[1]
        for e in range(len(preds)):
            key = (int(robots[0][e]), int(robots[1][e]))
            m = clear if which is None else clear[which[e]]
            thr = float(thrs[e])
            new = self._trace(preds[e], int(starts[e]), int(g_nodes[e]))
            if new is None:
                self._routes.pop(key, None)
                continue
            kept = None
            old = self._routes.get(key)
            if old is not None and old[0] == g_nodes[e] and len(old[1]) > 1:
                pts = self.lo + self.cell * np.stack([old[1] // self.size, old[1] % self.size], -1)
                dist = np.linalg.norm(pts - ps[e], axis=-1)
                k = int(np.argmin(dist))
                rest = old[1][k:]
                if dist[k] <= _ROUTE_REACH_M and len(rest) > 1:
                    cost = dist[k] + self._chain_cost(m, thr, rest // self.size, rest % self.size)
                    short = self._chain_cost(m, thr, new // self.size, new % self.size)
                    if cost <= (1 + self.route_slack) * short + _ROUTE_REACH_M:
                        kept = rest
            self._routes[key] = (int(g_nodes[e]), new if kept is None else kept)
            if kept is not None:
                head = kept[1:steps + 1]
                nodes[e, :len(head)] = head
                lengths[e] = len(head)
