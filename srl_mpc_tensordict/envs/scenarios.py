"""World layouts: the named scenarios of SPEC §2, custom worlds and YAML world files.

A layout is plain numpy (no torch): robot starts, goals, footprints and static obstacle parts.
Every draw comes from the ``numpy.random.Generator`` passed in, so a layout is fully determined by
(scenario, N, seed, episode).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import shapely

from ..geometry.polygon import random_polygon, validate_polygon

SCENARIOS = ("random_polygon", "cross", "nonconvex", "circular", "traffic", "custom")
ROBOT_FIELDS = ("start", "goal", "footprint")  # the fields of one custom robot (SPEC §8)
WORLD_FILE_FIELDS = ("robots", "obstacles")  # the top-level keys of a YAML world file


@dataclass(frozen=True)
class WorldConfig:
    """Workspace and episode settings (SPEC §2).

    Attributes:
        size_m: square workspace side [m]; starts/goals uniform in [margin, size − margin]².
        margin_m: border kept free [m].
        clearance_m: minimum polygon clearance between starts, and between goal discs [m].
        goal_tolerance_m: arrival radius [m].
        max_steps: evaluation episode limit (and per-robot timeout in training) [steps].
        world_max_steps: training only: a world is reset after this many steps [steps].
        min_start_goal_m: minimum start–goal distance [m] (0 = SPEC's unconstrained draw).
        max_tries: placement attempts per robot before the world is redrawn; a world is redrawn
            at most ``max_world_tries`` times before a ValueError.
        continuous_collisions: check contacts over the whole control step, not only at its end
            (SPEC §9; ``geometry/ccd.py``): a pair that touches between two control instants has
            collided. False = the end-of-step check alone (robots can pass through each other).
        ccd_tolerance_m: the continuous check reports a pair whose distance came within this of
            contact [m]: it never misses a contact, and a reported one is at most this far from
            a true one.
        replicate: 0 = the episode's world as drawn. r > 0 moves every start by a fixed offset
            of about ``replicate_jitter_m``, drawn from ``default_rng([seed, episode, 2, r])``:
            the same world up to rounding, so that replicates show how many outcomes rounding
            decides (``docs/protocol.md``).
        replicate_jitter_m: the offsets' standard deviation per axis [m] (1 µm: about the
            rounding of the float32 observations at 10 m, which a smaller offset would not
            reach).
    """

    size_m: float = 10.0
    margin_m: float = 0.5
    clearance_m: float = 0.1
    goal_tolerance_m: float = 0.3
    max_steps: int = 500
    world_max_steps: int = 2000
    min_start_goal_m: float = 0.0
    max_tries: int = 500
    max_world_tries: int = 20
    radius_range_m: tuple[float, float] = (0.1, 0.4)
    irregularity_range: tuple[float, float] = (0.1, 1.0)
    vertices_range: tuple[int, int] = (4, 9)
    continuous_collisions: bool = True
    ccd_tolerance_m: float = 1e-3
    replicate: int = 0
    replicate_jitter_m: float = 1e-6

    def __post_init__(self):
        if not self.ccd_tolerance_m > 0:
            raise ValueError(f"WorldConfig: ccd_tolerance_m={self.ccd_tolerance_m} must be > 0")
        if isinstance(self.replicate, bool) or not isinstance(self.replicate, int) or self.replicate < 0:
            raise ValueError(f"WorldConfig: replicate={self.replicate!r} must be an int >= 0 "
                             "(0 = the world as drawn)")
        if not 0 < self.replicate_jitter_m <= 1e-3:
            raise ValueError(f"WorldConfig: replicate_jitter_m={self.replicate_jitter_m} must be "
                             "in (0, 1e-3] m (a perturbation at the scale of rounding)")


@dataclass
class Layout:
    """One world: ``starts`` (N, 3) x, y, θ; ``goals`` (N, 2); footprints: N arrays (n_i, 2) CCW
    body frame; obstacles: M arrays (m_j, 2) convex world-frame parts."""

    starts: np.ndarray
    goals: np.ndarray
    footprints: list[np.ndarray]
    obstacles: list[np.ndarray] = field(default_factory=list)


def _poly(vertices: np.ndarray, pose) -> shapely.Polygon:
    c, s = math.cos(pose[2]), math.sin(pose[2])
    rot = np.array([[c, -s], [s, c]])
    return shapely.Polygon(vertices @ rot.T + np.asarray(pose[:2]))


class _Placer:
    """Rejection sampler for one robot at a time against what is already placed."""

    def __init__(self, cfg: WorldConfig, obstacles: list[np.ndarray]):
        self.cfg = cfg
        self.start_polys: list[shapely.Polygon] = []
        self.goal_discs: list[tuple[np.ndarray, float]] = []
        self.obstacles = [shapely.Polygon(o) for o in obstacles]

    def fits(self, footprint: np.ndarray, start_pose, goal) -> bool:
        cfg = self.cfg
        radius = float(np.linalg.norm(footprint, axis=1).max())
        if np.hypot(*(np.asarray(goal) - start_pose[:2])) < cfg.min_start_goal_m:
            return False
        for g, r in self.goal_discs:
            if np.hypot(*(g - goal)) < r + radius + cfg.clearance_m:
                return False
        poly = _poly(footprint, start_pose)
        goal_disc = shapely.Point(goal).buffer(radius, 16)
        others = self.start_polys + self.obstacles
        if others:
            d = shapely.distance(np.array(others, dtype=object), poly)
            if (d < cfg.clearance_m).any():
                return False
        if self.obstacles:
            if (shapely.distance(np.array(self.obstacles, dtype=object), goal_disc) < cfg.clearance_m).any():
                return False
        return True

    def add(self, footprint, start_pose, goal):
        self.start_polys.append(_poly(footprint, start_pose))
        self.goal_discs.append((np.asarray(goal, dtype=float), float(np.linalg.norm(footprint, axis=1).max())))


def _heading(start_xy, goal) -> float:
    d = np.asarray(goal) - np.asarray(start_xy)
    return float(math.atan2(d[1], d[0])) if np.hypot(*d) > 1e-9 else 0.0


def _parked_pose(start, goal, tolerance_m: float) -> tuple[float, float, float]:
    """Where a custom robot parks: on its goal, heading as it drove there (start → goal), or with
    its start heading where it starts within the arrival radius and parks at once."""
    far = np.hypot(*(np.asarray(goal) - start[:2])) >= tolerance_m
    return float(goal[0]), float(goal[1]), _heading(start[:2], goal) if far else float(start[2])


def _sample_world(rng, n, cfg: WorldConfig, draw, obstacles=(), name="random_polygon") -> Layout:
    """Place n robots; ``draw(rng, i)`` proposes (start_xy, goal) for robot i."""
    obstacles = list(obstacles)
    for _ in range(cfg.max_world_tries):
        placer = _Placer(cfg, obstacles)
        starts, goals, feet = [], [], []
        for i in range(n):
            foot = random_polygon(rng, cfg.vertices_range, cfg.radius_range_m, cfg.irregularity_range)
            for _ in range(cfg.max_tries):
                s_xy, goal = draw(rng, i)
                pose = np.array([s_xy[0], s_xy[1], _heading(s_xy, goal)])
                if placer.fits(foot, pose, goal):
                    placer.add(foot, pose, goal)
                    starts.append(pose)
                    goals.append(np.asarray(goal, dtype=float))
                    feet.append(foot)
                    break
            else:
                break
        if len(starts) == n:
            return Layout(np.array(starts), np.array(goals), feet, obstacles)
    raise ValueError(
        f"scenario {name!r}: could not place n_robots={n} with clearance {cfg.clearance_m} m "
        f"after {cfg.max_world_tries} world draws of {cfg.max_tries} tries per robot; "
        "use fewer robots or a smaller clearance"
    )


def _uniform(rng, cfg: WorldConfig):
    return rng.uniform(cfg.margin_m, cfg.size_m - cfg.margin_m, size=2)


def random_polygon_layout(rng, n, cfg: WorldConfig) -> Layout:
    return _sample_world(rng, n, cfg, lambda r, i: (_uniform(r, cfg), _uniform(r, cfg)))


def cross_layout(rng, n, cfg: WorldConfig) -> Layout:
    """Four streams (W→E, E→W, S→N, N→S) crossing at the centre."""
    s, m = cfg.size_m, cfg.margin_m
    lo, hi = 0.3 * s, 0.7 * s

    def draw(r, i):
        along, across = r.uniform(m, 0.3 * s), r.uniform(lo, hi)
        side = i % 4
        if side == 0:
            return np.array([along, across]), np.array([s - along, across])
        if side == 1:
            return np.array([s - along, across]), np.array([along, across])
        if side == 2:
            return np.array([across, along]), np.array([across, s - along])
        return np.array([across, s - along]), np.array([across, along])

    return _sample_world(rng, n, cfg, draw, name="cross")


def traffic_layout(rng, n, cfg: WorldConfig) -> Layout:
    """Through-traffic: a W→E stream (two thirds of the robots) passes through a S→N stream."""
    s, m = cfg.size_m, cfg.margin_m

    def draw(r, i):
        along = r.uniform(m, 0.35 * s)
        if i % 3 != 2:
            across = r.uniform(0.35 * s, 0.65 * s)
            return np.array([along, across]), np.array([s - m - r.uniform(0, 0.15 * s), across])
        across = r.uniform(0.4 * s, 0.6 * s)
        return np.array([across, along]), np.array([across, s - m - r.uniform(0, 0.15 * s)])

    return _sample_world(rng, n, cfg, draw, name="traffic")


def circular_layout(rng, n, cfg: WorldConfig) -> Layout:
    """Robots on a circle about the centre, goals antipodal, starting angles evenly spaced."""
    c = cfg.size_m / 2
    radius = c - cfg.margin_m - 0.5
    phase = rng.uniform(0, 2 * math.pi)

    def draw(r, i):
        a = phase + 2 * math.pi * i / n + r.normal(0, 0.02)
        p = np.array([c + radius * math.cos(a), c + radius * math.sin(a)])
        return p, 2 * c - p

    return _sample_world(rng, n, cfg, draw, name="circular")


def nonconvex_obstacles(cfg: WorldConfig) -> list[np.ndarray]:
    """An L and a U shape near the centre, each a union of convex rectangles (world frame)."""

    def rect(x0, y0, x1, y1):
        return np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], dtype=float)

    k = cfg.size_m / 10.0
    return [
        rect(2.5 * k, 5.5 * k, 4.5 * k, 6.0 * k),  # L: horizontal bar
        rect(2.5 * k, 6.0 * k, 3.0 * k, 7.5 * k),  # L: vertical bar
        rect(5.5 * k, 2.5 * k, 7.5 * k, 3.0 * k),  # U: bottom
        rect(5.5 * k, 3.0 * k, 6.0 * k, 4.5 * k),  # U: left arm
        rect(7.0 * k, 3.0 * k, 7.5 * k, 4.5 * k),  # U: right arm
    ]


def nonconvex_layout(rng, n, cfg: WorldConfig) -> Layout:
    obstacles = nonconvex_obstacles(cfg)
    return _sample_world(
        rng, n, cfg, lambda r, i: (_uniform(r, cfg), _uniform(r, cfg)), obstacles, "nonconvex"
    )


_GENERATORS = {
    "random_polygon": random_polygon_layout,
    "cross": cross_layout,
    "traffic": traffic_layout,
    "circular": circular_layout,
    "nonconvex": nonconvex_layout,
}


def sample_layout(name: str, n_robots: int, rng: np.random.Generator, cfg: WorldConfig) -> Layout:
    """Draw a layout of a named scenario."""
    if name not in _GENERATORS:
        raise ValueError(f"scenario={name!r} is unknown; allowed: {sorted(_GENERATORS)}, "
                         "'custom' or a path to a YAML world file")
    if n_robots < 1:
        raise ValueError(f"n_robots={n_robots} must be >= 1")
    return _GENERATORS[name](rng, n_robots, cfg)


def custom_layout(robots: list[dict], obstacles: list | None = None,
                  cfg: WorldConfig | None = None) -> Layout:
    """Validate explicit robots ``{"start": [x, y, θ], "goal": [x, y], "footprint": [[x, y], ...]}``
    and convex obstacle parts (world frame); errors name the robot or obstacle. Starts and goals
    lie in the workspace [0, size_m]²; starts must not overlap, nor the robots parked on their
    goals (less than ``clearance_m`` apart)."""
    cfg = cfg or WorldConfig()
    if not robots:
        raise ValueError("custom world: 'robots' must list at least one robot")
    obs = [validate_polygon(o, f"obstacle {j}") for j, o in enumerate(obstacles or [])]
    starts, goals, feet = [], [], []
    size = cfg.size_m
    for i, r in enumerate(robots):
        if not isinstance(r, dict):
            raise ValueError(f"robot {i}: must be a mapping with fields {sorted(ROBOT_FIELDS)}, "
                             f"got {r!r}")
        missing = set(ROBOT_FIELDS) - set(r)
        if missing:
            raise ValueError(f"robot {i}: missing fields {sorted(missing)}")
        unknown = sorted(set(r) - set(ROBOT_FIELDS), key=str)
        if unknown:
            raise ValueError(f"robot {i}: unknown fields {unknown}; allowed: "
                             f"{sorted(ROBOT_FIELDS)}")
        start = np.asarray(r["start"], dtype=float)
        goal = np.asarray(r["goal"], dtype=float)
        if start.shape != (3,) or not np.isfinite(start).all():
            raise ValueError(f"robot {i}: start must be finite [x, y, theta], got {r['start']}")
        if goal.shape != (2,) or not np.isfinite(goal).all():
            raise ValueError(f"robot {i}: goal must be finite [x, y], got {r['goal']}")
        for what, xy in (("start", start[:2]), ("goal", goal)):
            if not ((xy >= 0) & (xy <= size)).all():
                raise ValueError(f"robot {i}: {what}={r[what]} lies outside the workspace; x and "
                                 f"y must be in [0, {size}] m (WorldConfig.size_m)")
        feet.append(validate_polygon(r["footprint"], f"robot {i} footprint"))
        starts.append(start)
        goals.append(goal)
    polys = [_poly(f, s) for f, s in zip(feet, starts)]
    parked = [_poly(f, _parked_pose(s, g, cfg.goal_tolerance_m))
              for f, s, g in zip(feet, starts, goals)]
    for i in range(len(polys)):
        for j in range(i + 1, len(polys)):
            if polys[i].intersects(polys[j]):
                raise ValueError(f"custom world: starts of robot {i} and robot {j} overlap")
            gap = parked[i].distance(parked[j])
            if gap < cfg.clearance_m - 1e-9:
                raise ValueError(
                    f"custom world: goals of robot {i} and robot {j} are too close: parked there, "
                    f"their footprints are {gap:.3f} m apart; allowed: >= clearance_m="
                    f"{cfg.clearance_m} m (parked robots must not overlap)"
                )
        for j, o in enumerate(obs):
            po = shapely.Polygon(o)
            if polys[i].intersects(po):
                raise ValueError(f"custom world: start of robot {i} overlaps obstacle {j}")
            if po.intersects(shapely.Point(goals[i])):
                raise ValueError(f"custom world: goal of robot {i} lies inside obstacle {j}")
    return Layout(np.array(starts), np.array(goals), feet, obs)


def load_world_file(path: str | Path) -> dict:
    """Read a YAML world file with ``robots:`` and optional ``obstacles:`` (SPEC §8 fields)."""
    import yaml

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"world file {str(path)!r} does not exist")
    data = yaml.safe_load(path.read_text()) or {}
    if not isinstance(data, dict):
        raise ValueError(f"world file {str(path)!r}: must be a mapping with keys "
                         f"{sorted(WORLD_FILE_FIELDS)}, got {type(data).__name__}")
    unknown = sorted(set(data) - set(WORLD_FILE_FIELDS), key=str)
    if unknown:
        raise ValueError(f"world file {str(path)!r}: unknown keys {unknown}; allowed: "
                         f"{sorted(WORLD_FILE_FIELDS)}")
    if "robots" not in data:
        raise ValueError(f"world file {str(path)!r}: missing top-level 'robots' list")
    return {"robots": data["robots"], "obstacles": data.get("obstacles", [])}


def layout_to_yaml(layout: Layout) -> str:
    """The YAML world-file form of a layout (what ``make_env(path)`` reads)."""
    import yaml

    robots = [
        {"start": [round(float(v), 4) for v in s], "goal": [round(float(v), 4) for v in g],
         "footprint": np.round(f, 4).tolist()}
        for s, g, f in zip(layout.starts, layout.goals, layout.footprints)
    ]
    return yaml.safe_dump({"robots": robots, "obstacles": [np.round(o, 4).tolist() for o in layout.obstacles]},
                          default_flow_style=None, sort_keys=False)
