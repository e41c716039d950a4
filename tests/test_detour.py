"""The parked-robot detour (``Formulation.detour``, ``guidance/detour.py``) against shapely geometry."""

from __future__ import annotations

import numpy as np
import pytest
import shapely
import torch

from srl_mpc_tensordict import keys as K
from srl_mpc_tensordict.config import Formulation
from srl_mpc_tensordict.envs import make_env
from srl_mpc_tensordict.guidance.detour import ParkedDetour
from srl_mpc_tensordict.perception.transforms import find_perception
from test_grid_search import scipy_graph

RADIUS, MARGIN = 0.3, 0.1


def _boxes(centres, half=0.3):
    return [shapely.box(x - half, y - half, x + half, y + half) for x, y in centres]


def _vertices(polys):
    """(1, 1 + P, 4, 2) world vertices: a placeholder for the (active) robot 0, then the boxes."""
    boxes = [np.asarray(p.exterior.coords)[:4] for p in polys]
    return np.stack([np.asarray(_boxes([(0.0, 0.0)], 0.1)[0].exterior.coords)[:4]] + boxes)[None]


def _follow(planner, polys, start, goal, steps=400, step_m=0.1):
    """Move a point 0.1 m per step towards the planner's aim; returns the visited points."""
    stopped = np.ones((1, len(polys) + 1), dtype=bool)
    stopped[0, 0] = False
    active = ~stopped
    shapes = _vertices(polys)
    p = np.array(start, dtype=float)
    trail = [p.copy()]
    g = np.array(goal, dtype=float)
    for _ in range(steps):
        pos = np.zeros((1, len(polys) + 1, 2))
        pos[0, 0] = p
        goals = pos.copy()
        goals[0, 0] = g
        aim, _, _ = planner.aim(pos, goals, np.full((1, len(polys) + 1), RADIUS), active, stopped,
                             shapes)
        d = aim[0, 0] - p
        p = p + d / max(np.linalg.norm(d), 1e-9) * min(step_m, np.linalg.norm(d))
        trail.append(p.copy())
        if np.linalg.norm(p - g) < 0.05:
            break
    return np.array(trail)


def _wall_world():
    # A wall of five 0.6 m boxes across the line (2, 5) → (8, 5), gaps of 0.1 m (too narrow).
    return _boxes([(5.0, y) for y in (3.6, 4.3, 5.0, 5.7, 6.4)])


def test_free_line_keeps_the_goal():
    planner = ParkedDetour(1, 2, margin_m=MARGIN)
    polys = _vertices(_boxes([(5.0, 8.0)]))
    pos = np.array([[[2.0, 5.0], [5.0, 8.0]]])
    goal = np.array([[[8.0, 5.0], [5.0, 8.0]]])
    aim, _, used = planner.aim(pos, goal, np.full((1, 2), RADIUS), np.array([[True, False]]),
                            np.array([[False, True]]), polys)
    assert not used.any()
    np.testing.assert_array_equal(aim, goal)


def test_blocked_line_aims_round_the_wall_with_clearance():
    wall = _wall_world()
    planner = ParkedDetour(1, 6, margin_m=MARGIN)
    shapes = _vertices(wall)
    pos = np.zeros((1, 6, 2))
    pos[0, 0] = (3.5, 5.0)
    goal = pos.copy()
    goal[0, 0] = (8.0, 5.0)
    stopped = np.array([[False] + [True] * 5])
    aim, _, used = planner.aim(pos, goal, np.full((1, 6), RADIUS), ~stopped, stopped, shapes)
    assert used[0, 0]
    seg = shapely.LineString([pos[0, 0], aim[0, 0]])
    union = shapely.union_all(wall)
    # Oracle: shapely's distance; the grid may cut one cell (0.1 m) into the margin.
    assert seg.distance(union) >= RADIUS + MARGIN - planner.cell - 1e-9
    assert np.linalg.norm(aim[0, 0] - pos[0, 0]) <= planner.lookahead + planner.cell
    assert abs(aim[0, 0, 1] - 5.0) > 1.0  # round the end of the wall, not through it


def test_following_the_aims_reaches_a_goal_inside_a_pocket():
    # Goal (6, 5) inside a U of boxes open to the east; the robot comes from the west.
    walls = [(5.0, y) for y in (3.6, 4.3, 5.0, 5.7, 6.4)] + [
        (x, y) for x in (5.7, 6.4, 7.1) for y in (3.6, 6.4)]
    polys = _boxes(walls)
    union = shapely.union_all(polys)
    start, goal = (2.0, 5.0), (6.0, 5.0)
    # The straight line goes through the wall (so this world needs a detour at all).
    assert shapely.LineString([start, goal]).intersects(union)
    trail = _follow(ParkedDetour(1, len(polys) + 1, margin_m=MARGIN), polys, start, goal)
    assert np.linalg.norm(trail[-1] - goal) < 0.05
    path = shapely.LineString(trail)
    assert not path.intersects(union)
    assert path.distance(union) >= RADIUS + MARGIN - 2 * 0.1  # margin kept within two cells


def _square(h):
    return [[-h, -h], [h, -h], [h, h], [-h, h]]


def test_env_reference_unchanged_for_a_robot_whose_line_is_free():
    # Two robots park at once 0.8 m off robot 0's line (2, 5) → (8, 5): near enough for the
    # planner to check the line on its map, not close enough to block it; robot 0's reference
    # is the plain one bit for bit.
    robots = [{"start": [2.0, 5.0, 0.0], "goal": [8.0, 5.0], "footprint": _square(0.25)}]
    robots += [{"start": [5.0, y, 0.0], "goal": [5.0, y], "footprint": _square(0.3)}
               for y in (6.1, 3.9)]
    refs = []
    for detour in (False, True):
        # (every robot sensed, whatever the default range)
        env = make_env("custom", robots=robots,
                       formulation=Formulation(detour=detour, sensing_range_m=None))
        td = env.reset()
        td.set(("agents", "action"), torch.tensor([[[0.2, 0.0]] * 3]))  # the same for both
        td = env.step(td)
        assert td["next", "agents", "arrived"][0, 1:].all()
        refs.append(td["next", "agents", "reference", "states"][0, 0])
    maps = find_perception(env).perceiver.detour._clears[0].values()
    assert any(np.isfinite(c).any() for c in maps)  # the parked robots are on the map
    torch.testing.assert_close(refs[0], refs[1], rtol=0, atol=0)


def test_an_episode_does_not_depend_on_the_worlds_before_it():
    # The detour's maps are per world and cleared on reset: episode 1 after episode 0 in the same
    # env gives the same record as episode 1 alone.
    from srl_mpc_tensordict import make_controller
    from srl_mpc_tensordict.envs.scenarios import WorldConfig
    from srl_mpc_tensordict.evaluation.runner import run_episodes

    ctrl = make_controller("manual_mpc")
    used = []

    def make():
        env = make_env("random_polygon", n_robots=12, num_envs=1, seed=5,
                       world=WorldConfig(max_steps=150), **ctrl.env_kwargs())
        planner = find_perception(env).perceiver.detour
        aim = planner.aim

        def spy(*a, **k):
            out = aim(*a, **k)
            used.append(bool(out[2].any()))
            return out

        planner.aim = spy
        return env

    with torch.no_grad():
        both, _, _ = run_episodes(ctrl, make(), [0, 1])
        alone, _, _ = run_episodes(ctrl, make(), [1])
    assert any(used)  # the detour was active somewhere, so a stale map would show
    for key in ("outcome", "arrived", "collided", "steps"):
        assert both[1][key] == alone[0][key]
    np.testing.assert_array_equal(both[1]["paths_m"], alone[0]["paths_m"])


@pytest.mark.parametrize("reference", ["goal", "path"])
def test_env_reference_aims_round_a_parked_wall(reference):
    robots = [{"start": [3.5, 5.0, 0.0], "goal": [8.0, 5.0], "footprint": _square(0.25)}]
    robots += [{"start": [5.0, y, 0.0], "goal": [5.0, y], "footprint": _square(0.3)}
               for y in (3.6, 4.3, 5.0, 5.7, 6.4)]
    out = {}
    for detour in (False, True):
        env = make_env("custom", robots=robots,
                       formulation=Formulation(detour=detour, reference=reference))
        td = env.reset()
        td.set(("agents", "action"), torch.zeros(1, 6, 2))
        td = env.step(td)  # the wall robots park on their goals at step 1
        assert td["next", "agents", "arrived"][0, 1:].all()
        out[detour] = td["next", "agents", "reference", "states"][0, 0]
    straight, detoured = out[False], out[True]
    assert torch.allclose(straight[:, 1], torch.tensor(5.0), atol=0.05)  # points along y = 5
    assert (detoured[-1, 1] - 5.0).abs() > 0.1  # the detour leaves the line


@pytest.mark.parametrize("fields, match", [
    ({"detour_lookahead_m": 0.0}, "detour_lookahead_m"),
    ({"detour_margin_m": -0.1}, "detour_margin_m"),
    ({"detour_replan_m": -0.1}, "detour_replan_m"),
    ({"detour_commit_m": -0.5}, "detour_commit_m=-0.5"),
    ({"detour_penalty": 0.5}, "detour_penalty=0.5"),
])
def test_bad_detour_settings_are_rejected(fields, match):
    with pytest.raises(ValueError, match=match):
        Formulation(**fields)


def test_bad_planner_arguments_are_rejected():
    with pytest.raises(ValueError, match="cell_m"):
        ParkedDetour(1, 1, cell_m=0.0)
    with pytest.raises(ValueError, match="penalty"):
        ParkedDetour(1, 1, penalty=0.5)
    with pytest.raises(ValueError, match="replan_m=-1"):
        ParkedDetour(1, 1, replan_m=-1)
    with pytest.raises(ValueError, match="commit_m=-1"):
        ParkedDetour(1, 1, commit_m=-1)


def _aim_past_the_wall(planner, y: float) -> np.ndarray:
    """The aim point of a robot at (3, y) heading for (8, 5) through ``_wall_world``'s wall."""
    shapes = _vertices(_wall_world())
    stopped = np.array([[False] + [True] * 5])
    pos = np.zeros((1, 6, 2))
    pos[0, 0] = (3.0, y)
    goal = pos.copy()
    goal[0, 0] = (8.0, 5.0)
    aim, _, used = planner.aim(pos, goal, np.full((1, 6), RADIUS), ~stopped, stopped, shapes)
    assert used[0, 0]
    return aim[0, 0]


def test_a_committed_robot_keeps_its_side_of_the_wall_within_commit_m():
    # The wall is symmetric about y = 5: the shortest path passes above it from y = 5.2 and
    # below it from y = 4.8, so a robot moving across y = 5 flips sides without commit_m.
    fresh = ParkedDetour(1, 6, margin_m=MARGIN)
    assert _aim_past_the_wall(fresh, 5.2)[1] > 6.4 and _aim_past_the_wall(fresh, 4.8)[1] < 3.6
    committed = ParkedDetour(1, 6, margin_m=MARGIN, commit_m=0.5)
    above = _aim_past_the_wall(committed, 5.2)
    np.testing.assert_array_equal(above, _aim_past_the_wall(ParkedDetour(1, 6, margin_m=MARGIN), 5.2))
    # 0.4 m from the path it followed (and in sight of it): it follows that path on, above.
    assert _aim_past_the_wall(committed, 4.8)[1] > 6.4
    # 0.9 m from it: farther than commit_m, so its own shortest path, below.
    far = _aim_past_the_wall(committed, 4.3)
    np.testing.assert_array_equal(far, _aim_past_the_wall(ParkedDetour(1, 6, margin_m=MARGIN), 4.3))
    assert far[1] < 3.6
    # A reset forgets the path.
    committed.reset()
    _aim_past_the_wall(committed, 5.2)
    committed.reset()
    assert _aim_past_the_wall(committed, 4.8)[1] < 3.6


def test_goal_next_to_a_parked_robot_moves_to_the_clear_side():
    box = _boxes([(5.0, 5.0)])[0]
    shift = 0.25
    planner = ParkedDetour(1, 2, margin_m=MARGIN, goal_shift_m=shift)
    shapes = _vertices([box])
    stopped = np.array([[False, True]])
    goal = np.array([[[5.45, 5.0], [5.0, 5.0]]])  # 0.15 m from the box, closer than RADIUS + MARGIN
    far_goal = np.array([[[8.0, 8.0], [5.0, 5.0]]])
    pos = np.array([[[8.0, 5.0], [5.0, 5.0]]])
    for g, moved in ((goal, True), (far_goal, False)):
        aim, target, used = planner.aim(pos, g, np.full((1, 2), RADIUS), ~stopped, stopped, shapes)
        if not moved:
            np.testing.assert_array_equal(target, g)
            assert not used[0, 0]
            continue
        t = target[0, 0]
        assert used[0, 0]
        assert np.linalg.norm(t - g[0, 0]) <= shift + 1e-9
        # Oracle: shapely distance to the parked box grows by (nearly) the whole shift.
        before, after = box.distance(shapely.Point(g[0, 0])), box.distance(shapely.Point(t))
        assert after >= before + shift - planner.cell
        assert t[0] > g[0, 0, 0]  # away from the box, on the side the goal already lay


def test_goal_shift_must_stay_inside_the_arrival_radius():
    with pytest.raises(ValueError, match="detour_goal_shift_m"):
        make_env("random_polygon", n_robots=3, formulation=Formulation(detour_goal_shift_m=0.3))
    with pytest.raises(ValueError, match="goal_shift_m"):
        ParkedDetour(1, 1, goal_shift_m=-0.1)


def test_training_config_sets_the_detour_and_old_policy_files_keep_it_off(tmp_path, repo_root):
    import argparse

    from srl_mpc_tensordict import make_controller
    from srl_mpc_tensordict.training.config import build_parser, config_from_args

    def form(*argv, config=None):
        return config_from_args(build_parser().parse_args(list(argv)), config).formulation_preset()

    assert form().detour is True  # the default preset
    assert form("--formulation", "literal").detour is False
    assert form("--detour", "false").detour is False
    assert form("--formulation", "literal", "--detour", "yes").detour is True
    (tmp_path / "c.yaml").write_text("detour: false\n")
    assert form(config=str(tmp_path / "c.yaml")).detour is False
    with pytest.raises((SystemExit, argparse.ArgumentTypeError)):
        build_parser().parse_args(["--detour", "maybe"])
    # A policy file written before the field existed was trained without it.
    stage1_file = repo_root / "results/srl_mpc/stage1/policy.pt"
    stage1 = make_controller("srl_mpc", checkpoint=str(stage1_file))
    assert "detour" not in stage1.checkpoint["formulation"]
    assert stage1.formulation.detour is False
    assert make_controller("srl_mpc").formulation.detour is True  # the shipped file names it


def test_bounded_search_gives_the_full_searchs_path():
    """Dijkstra stops at the cost of the grid line from the robot; oracle: scipy's unbounded
    Dijkstra on the same graph. The predecessor chains from the robot's cell must be identical."""
    from scipy.sparse.csgraph import dijkstra

    rng = np.random.default_rng(0)
    planner = ParkedDetour(1, 1, margin_m=MARGIN)
    for trial in range(12):
        polys = _boxes(rng.uniform(1.0, 9.0, size=(6, 2)), half=rng.uniform(0.2, 0.5))
        planner.reset()
        key = b"trial"
        planner._clears[0][key] = planner._clearance(0, np.zeros(0, bool), None, polys)
        start, goal = rng.uniform(0.0, 10.0, size=(2, 2))
        thr = 0.45
        pred = planner._field(0, 0, key, goal, thr, start).pred  # settled along the path
        gi, gj = planner._cells(goal)
        _, full = dijkstra(scipy_graph(planner, planner._costs(0, key, thr)),
                           indices=gi * planner.size + gj, return_predecessors=True)
        si, sj = planner._cells(start)

        def chain(p, node=si * planner.size + sj):
            out = [node]
            while p[node] >= 0:
                node = int(p[node])
                out.append(node)
            return out

        assert chain(pred) == chain(full)
        assert chain(pred)[-1] == gi * planner.size + gj


def test_a_path_is_planned_again_only_when_the_clearance_moves_beyond_replan_m():
    planner = ParkedDetour(1, 1, margin_m=MARGIN, replan_m=0.1)
    polys = _wall_world()
    key = b"wall"
    planner._clears[0][key] = planner._clearance(0, np.zeros(0, bool), None, polys)
    start, goal = np.array([2.0, 5.0]), np.array([8.0, 5.0])
    first = planner._field(0, 0, key, goal, 0.40, start)
    assert planner._field(0, 0, key, goal, 0.45, start) is first  # within 0.1 m: kept
    assert planner._field(0, 0, key, goal, 0.30, start) is first
    moved = planner._field(0, 0, key, goal, 0.55, start)  # 0.15 m: planned again
    assert moved is not first
    # The re-planned field is the one a fresh planner finds for that clearance.
    fresh = ParkedDetour(1, 1, margin_m=MARGIN)
    fresh._clears[0][key] = planner._clears[0][key]
    np.testing.assert_array_equal(moved.finish(), fresh._field(0, 0, key, goal, 0.55, start).finish())
    # The search stops at the cost of a path from the robot: a robot that then leaves the
    # searched region gets a new search.
    near, far = np.array([7.6, 5.0]), np.array([1.0, 1.0])
    node = lambda p: int(planner._cells(p) @ [planner.size, 1])
    short = planner._field(0, 1 - 1, key, np.array([8.0, 5.0]), 0.2, near)
    assert short.reaches(node(near)) and not short.reaches(node(far))
    again = planner._field(0, 0, key, np.array([8.0, 5.0]), 0.2, far)
    assert again is not short and again.reaches(node(far))


def test_replan_after_a_robot_parks_stops_at_the_old_path_and_extends_to_the_line_bound():
    """When the static set changes, the search stops at the robot's previous path (re-costed);
    a robot that then leaves that region gets the field the line's bound gives. Oracle: scipy's
    unbounded Dijkstra on the same graph (identical chains from the robot's cell)."""
    from scipy.sparse.csgraph import dijkstra

    wall = _wall_world()
    extra = _boxes([(6.5, 8.5)])  # parks later, away from the path round the wall's south end
    planner = ParkedDetour(1, 7, margin_m=MARGIN)
    shapes = np.concatenate([_vertices(wall), _vertices(extra)[:, 1:]], 1)
    pos = np.zeros((1, 7, 2))
    pos[0, 0] = (3.5, 5.0)
    goal = pos.copy()
    goal[0, 0] = (8.0, 5.0)
    radius = np.full((1, 7), RADIUS)
    stopped = np.array([[False] + [True] * 5 + [False]])
    planner.aim(pos, goal, radius, ~stopped, stopped, shapes)
    first = planner._fields[(0, 0)]
    assert first[3] == first[2]  # no previous path: the line's bound
    stopped[0, 6] = True
    planner.aim(pos, goal, radius, ~stopped, stopped, shapes)
    tag, pred, line, limit = planner._fields[(0, 0)][:4]
    assert tag[0] != first[0][0] and limit < line  # planned again, stopped sooner
    thr = tag[2]
    g_node = int(planner._cells(goal[0, 0]) @ [planner.size, 1])
    _, full = dijkstra(scipy_graph(planner, planner._costs(0, tag[0], thr)), indices=g_node,
                       return_predecessors=True)

    def chain(p, start):
        p = p if isinstance(p, np.ndarray) else p.pred  # a search: settled along the path
        node = int(planner._cells(start) @ [planner.size, 1])
        out = [node]
        while p[node] >= 0:
            node = int(p[node])
            out.append(node)
        return out

    assert chain(pred, pos[0, 0]) == chain(full, pos[0, 0])
    far = np.array([0.5, 9.5])  # beyond the shorter search, within the line's
    assert not pred.reaches(int(planner._cells(far) @ [planner.size, 1]))
    extended = planner._field(0, 0, tag[0], goal[0, 0], thr, far)
    assert planner._fields[(0, 0)][3] == line
    assert chain(extended, far) == chain(full, far)
    shorter, longer = pred.finish(), extended.finish()
    np.testing.assert_array_equal(longer[shorter >= 0], shorter[shorter >= 0])


def test_sight_checks_of_many_segments_equal_each_segment_checked_alone():
    # Oracle: one segment at a time, sampled every half cell from its start (its end point
    # last), against min(thr, the clearance at either end) less half a cell.
    planner = ParkedDetour(1, 1)
    rng = np.random.default_rng(3)
    maps = [rng.uniform(0.0, 1.5, (planner.size, planner.size)) for _ in range(4)]
    half = 0.5 * planner.cell

    def alone(clear, a, b, thr):
        n = int(np.ceil(np.linalg.norm(b - a) / half))
        pts = [a + min(k * half / max(np.linalg.norm(b - a), 1e-12), 1.0) * (b - a)
               for k in range(n + 1)]
        c = np.array([clear[tuple(planner._cells(q))] for q in pts])
        return bool((c < min(thr, c[0], c[-1]) - half).any())

    # Lengths from 0 to across the grid, so that they fall into several sample grids.
    starts = rng.uniform(-1.5, 11.5, (300, 2))
    ends = starts + rng.uniform(-1, 1, (300, 2)) * rng.choice([0.0, 0.05, 0.5, 3.0, 12.0], (300, 1))
    thr = rng.uniform(0.2, 0.8, 300)
    which = rng.integers(0, 4, 300)
    got = planner._blocked(maps, starts, ends, thr, which)
    want = [alone(maps[m], a, b, t) for m, a, b, t in zip(which, starts, ends, thr)]
    assert got.tolist() == want and 0 < sum(want) < 300
    # One map, one start, one threshold.
    got = planner._blocked(maps[1], starts[0], ends, 0.5)
    assert got.tolist() == [alone(maps[1], starts[0], b, 0.5) for b in ends]
    assert planner._blocked(maps[0], starts[:0], ends[:0], 0.5).shape == (0,)


def test_clearance_map_is_the_distance_transform_of_the_union():
    """The clearance map is built from per-object squared distance maps; oracle: scipy's
    Euclidean distance transform of the union of every occupied cell, equal bit for bit."""
    from scipy import ndimage

    rng = np.random.default_rng(3)
    planner = ParkedDetour(1, 12, margin_m=MARGIN)
    for trial in range(20):
        planner.reset()
        centres = rng.uniform(-0.5, 10.5, size=(12, 2))
        # Boxes from 0.04 m (no cell centre inside: left off the map) to 0.8 m across.
        shapes = np.stack([np.asarray(p.exterior.coords)[:4]
                           for p in _boxes(centres, half=0.02)])
        shapes = centres[:, None] + (shapes - centres[:, None]) * rng.uniform(1.0, 20.0, (12, 1, 1))
        stopped = rng.random(12) < 0.6
        obstacles = _boxes(rng.uniform(1.0, 9.0, size=(int(trial % 3), 2)), half=0.4) or None
        clear = planner._clearance(0, stopped, shapes, obstacles)
        objects = [shapely.Polygon(shapes[j]) for j in np.nonzero(stopped)[0]] + (obstacles or [])
        occ = np.zeros((planner.size, planner.size), dtype=bool)
        for g in objects:
            occ |= shapely.contains_xy(g, planner._gx, planner._gy)
        if not occ.any():
            assert np.isinf(clear).all()
            continue
        expected = np.maximum(ndimage.distance_transform_edt(~occ) * planner.cell
                              - 0.5 * planner.cell, 0.0)
        np.testing.assert_array_equal(clear, expected)


def test_robots_far_from_the_static_set_are_never_blocked():
    """``_near_static`` skips robots whose lines keep far from every object they plan round.
    Oracle: the full sight check on the clearance map says none of the skipped lines is blocked,
    and their goals do not move."""
    rng = np.random.default_rng(5)
    n = 16
    planner = ParkedDetour(1, n, margin_m=MARGIN, goal_shift_m=0.25)
    skipped = 0
    for trial in range(30):
        planner.reset()
        centres = rng.uniform(0.0, 10.0, size=(n, 2))
        shapes = np.stack([np.asarray(p.exterior.coords)[:4]
                           for p in _boxes(centres, half=0.05)])
        shapes = centres[:, None] + (shapes - centres[:, None]) * rng.uniform(1.0, 6.0, (n, 1, 1))
        stopped = rng.random(n) < 0.4
        known = rng.random((1, n, n)) < 0.7
        obstacles = _boxes(rng.uniform(1.0, 9.0, size=(2, 2)), half=0.3)
        pos, goal = centres[None].copy(), rng.uniform(0.0, 10.0, size=(1, n, 2))
        radius = rng.uniform(0.1, 0.5, size=(1, n))
        near = planner._near_static(pos, goal, radius, ~stopped[None], stopped[None], shapes[None],
                                    [obstacles], None, known)
        assert not near[0, stopped].any()  # stopped robots never plan
        for i in np.nonzero(~stopped & ~near[0])[0]:
            skipped += 1
            clear = planner._clearance(0, known[0, i] & stopped, shapes, obstacles)
            thr = 0.05 * np.ceil((radius[0, i] + MARGIN) / 0.05 - 1e-9)
            assert not planner._blocked(clear, pos[0, i], goal[0, i][None], thr)[0]
            np.testing.assert_array_equal(planner._shift_goal(clear, goal[0, i], thr), goal[0, i])
    assert skipped > 50  # the test covers the skip


def test_the_near_filter_leaves_every_aim_point_unchanged(monkeypatch):
    """Oracle: the same rollout with every active robot planned (the filter switched off)."""
    def run(filtered: bool):
        if not filtered:
            monkeypatch.setattr(ParkedDetour, "_near_static",
                                lambda self, pos, goal, radius, active, *a: active.copy())
        out = []
        real = ParkedDetour.aim

        def spy(self, *a, **k):
            res = real(self, *a, **k)
            out.append(res)
            return res

        monkeypatch.setattr(ParkedDetour, "aim", spy)
        env = make_env("nonconvex", n_robots=12, num_envs=2, seed=7,
                       formulation=Formulation.preset("default"))
        td = env.reset()
        act = torch.tensor([0.6, 0.3]).expand(2, 12, 2).clone()
        for _ in range(40):
            td.set(("agents", "action"), act)
            td = env.step(td)["next"]
        monkeypatch.undo()
        return out

    fast, full = run(True), run(False)
    assert len(fast) == len(full) == 41 and any(r[2].any() for r in full)
    for a, b in zip(fast, full):
        for x, y in zip(a, b):
            np.testing.assert_array_equal(x, y)


def test_keep_path_skips_the_search_only_while_the_path_stays_shortest():
    """``keep_path``: a robot that parks away from robot 0's detour path leaves the path as it
    is (no search), one that parks on it makes robot 0 plan again. Either way the path from the
    robot costs what the shortest path on the new map costs. Oracle: scipy's unbounded Dijkstra
    on the new graph."""
    from scipy.sparse.csgraph import dijkstra

    start, goal_xy = np.array([3.5, 5.0]), np.array([8.0, 5.0])

    def world(keep, on_path=(0.0, 0.0)):
        planner = ParkedDetour(1, 8, margin_m=MARGIN, keep_path=keep)
        away = (8.0, 9.0)  # far from either way round the wall
        boxes = _vertices(_boxes([away, on_path]))[:, 1:]
        shapes = np.concatenate([_vertices(_wall_world()), boxes], 1)
        pos = np.zeros((1, 8, 2))
        pos[0, 0] = start
        goal = pos.copy()
        goal[0, 0] = goal_xy
        return planner, shapes, pos, goal

    def plan(planner, shapes, pos, goal, stopped):
        planner.aim(pos, goal, np.full((1, 8), RADIUS), ~stopped, stopped, shapes)
        tag, pred = planner._fields[(0, 0)][:2]
        return tag, pred

    def cost_and_shortest(planner, pred, stopped):
        known = stopped[0].tobytes()
        thr = planner._fields[(0, 0)][0][2]
        s, g = (int(planner._cells(p) @ [planner.size, 1]) for p in (start, goal_xy))
        dist = dijkstra(scipy_graph(planner, planner._costs(0, known, thr)), indices=g)
        return planner._path_cost(pred, planner._clears[0][known], thr, s, g), dist[s]

    stopped = np.array([[False] + [True] * 5 + [False, False]])
    # Where the first path passes the wall: a robot parks there in the third world.
    probe, shapes, pos, goal = world(True)
    _, pred = plan(probe, shapes, pos, goal, stopped.copy())
    cells = probe._trace(pred, int(probe._cells(start) @ [probe.size, 1]),
                         int(probe._cells(goal_xy) @ [probe.size, 1]))
    xy = probe.lo + probe.cell * np.stack([cells // probe.size, cells % probe.size], -1)
    crossing = tuple(xy[np.argmin(np.abs(xy[:, 0] - 5.0))])

    for keep in (False, True):
        planner, shapes, pos, goal = world(keep, crossing)
        plan(planner, shapes, pos, goal, stopped.copy())
        searches = planner.searches
        away = stopped.copy()
        away[0, 6] = True
        _, pred = plan(planner, shapes, pos, goal, away)
        assert planner.searches == searches + (0 if keep else 1)
        assert planner.kept == (1 if keep else 0)
        cost, shortest = cost_and_shortest(planner, pred, away)
        assert cost == pytest.approx(shortest, rel=1e-12)
        on = away.copy()
        on[0, 7] = True  # parks where the path passes the wall
        searches = planner.searches
        _, moved = plan(planner, shapes, pos, goal, on)
        assert planner.searches == searches + 1
        cost, shortest = cost_and_shortest(planner, moved, on)
        assert cost == pytest.approx(shortest, rel=1e-12)


def test_detour_penalty_trades_a_narrow_gap_against_the_long_way_round():
    """A wall across the line with one gap narrower than twice the needed clearance (so its
    cells cost ``penalty``) but wide enough for the robot's disc: the default penalty (20) goes
    round the wall's end, a low one through the gap. Oracle: shapely's distances of the
    followed path to the wall."""
    # Boxes 0.6 m wide along x = 5; a 0.7 m gap between the two middle ones (edges at y 4.65 and
    # 5.35), 0.1 m gaps elsewhere (too narrow for the 0.3 m disc). Needed clearance 0.3 + 0.25 m.
    ys = [5.0 + s * (0.65 + 0.7 * k) for s in (-1, 1) for k in range(5)]
    wall = _boxes([(5.0, y) for y in ys])
    union = shapely.union_all(wall)
    gap = shapely.box(4.7, 4.65, 5.3, 5.35)
    assert gap.distance(union) < 1e-9 and 2 * RADIUS < 0.7 < 2 * (RADIUS + 0.25)
    start, goal = (3.0, 5.0), (7.0, 5.0)
    n = len(wall) + 1
    around = _follow(ParkedDetour(1, n, margin_m=0.25), wall, start, goal, steps=600)
    through = _follow(ParkedDetour(1, n, margin_m=0.25, penalty=1.5), wall, start, goal, steps=600)
    for trail in (around, through):
        assert np.linalg.norm(trail[-1] - np.array(goal)) < 0.05
        assert not shapely.LineString(trail).intersects(union)
    assert np.abs(around[:, 1] - 5.0).max() > abs(ys[-1] - 5.0)  # past the wall's end
    assert np.abs(through[:, 1] - 5.0).max() < 0.5  # through the gap
    assert shapely.LineString(through).distance(union) >= RADIUS - 0.1  # the disc, within a cell
    assert len(through) < 0.6 * len(around)
    with pytest.raises(ValueError, match="detour_penalty=0.5"):
        Formulation(detour_penalty=0.5)
    env = make_env("random_polygon", n_robots=3, num_envs=1, seed=1,
                   formulation=Formulation(detour_penalty=3.0))
    assert find_perception(env).perceiver.detour.penalty == 3.0


def _gap_wall(narrow=0.5, wide=0.9, wide_y=7.5):
    """A wall of long boxes along x = 5 (0.6 m thick, y 1 → 9.5) with two gaps: one at y = 5,
    ``narrow`` wide (narrower than the 0.6 m disc of ``_follow``), and one at ``wide_y``,
    ``wide`` wide (the disc fits, but closer than radius + margin to both sides)."""
    cuts = sorted([(5.0 - narrow / 2, 5.0 + narrow / 2), (wide_y - wide / 2, wide_y + wide / 2)])
    edges = [1.0] + [e for c in cuts for e in c] + [9.5]
    return [shapely.box(4.7, lo, 5.3, hi) for lo, hi in zip(edges[::2], edges[1::2])]


def _follow_disc(planner, polys, start, goal, disc, steps=600):
    """``_follow`` with each robot's disc radius passed for ``contact_penalty``."""
    aim = planner.aim
    planner.aim = lambda *a, **k: aim(*a, **k, disc=np.full((1, len(polys) + 1), disc))
    try:
        return _follow(planner, polys, start, goal, steps=steps)
    finally:
        planner.aim = aim


def test_contact_penalty_keeps_the_detour_out_of_a_gap_the_disc_does_not_fit():
    """A wall with a short way through a gap narrower than the robot's disc and a longer one
    through a gap it fits: with a low ``penalty`` both gaps cost alike per cell, and the detour
    takes the short one; ``contact_penalty`` charges the cells where the disc would touch, and the
    detour takes the gap the disc fits. Oracle: shapely's distances of the followed paths."""
    wall = _gap_wall()
    union = shapely.union_all(wall)
    start, goal, n = (3.0, 5.0), (7.0, 5.0), len(wall) + 1
    # RADIUS (0.3 m) is both the needed clearance and the disc; the margin makes the 0.9 m gap
    # narrower than the clearance planned for (2 × 0.55 m) and the 0.5 m gap narrower than the disc.
    plain = _follow_disc(ParkedDetour(1, n, margin_m=0.25, penalty=1.5), wall, start, goal, RADIUS)
    tiered = _follow_disc(ParkedDetour(1, n, margin_m=0.25, penalty=1.5, contact_penalty=400.0),
                          wall, start, goal, RADIUS)
    for trail in (plain, tiered):
        assert np.linalg.norm(trail[-1] - np.array(goal)) < 0.05
        assert not shapely.LineString(trail).intersects(union)
    assert np.abs(plain[:, 1] - 5.0).max() < 0.5  # through the narrow gap, where the disc
    assert shapely.LineString(plain).distance(union) < RADIUS - 0.03  # cannot keep clear
    crossing = tiered[np.argmin(np.abs(tiered[:, 0] - 5.0)), 1]
    assert 7.05 < crossing < 7.95  # through the wide gap
    # The planned path keeps the disc clear on shapely's distances, within the map's rounding of
    # a cell at the wall's corners (the follower cuts corners along its lines of sight).
    planner = ParkedDetour(1, n, margin_m=0.25, penalty=1.5, contact_penalty=400.0)
    _follow_disc(planner, wall, start, goal, RADIUS, steps=1)
    field = planner._fields[(0, 0)][1]
    s_cell, g_cell = planner._cells(np.array(start)), planner._cells(np.array(goal))
    cells = planner._trace(field, s_cell[0] * planner.size + s_cell[1],
                           g_cell[0] * planner.size + g_cell[1])
    pts = planner.lo + planner.cell * np.stack([cells // planner.size, cells % planner.size], -1)
    assert min(shapely.Point(p).distance(union) for p in pts) >= RADIUS - planner.cell
    # Off (None) or equal to penalty, the tier changes nothing.
    same = _follow_disc(ParkedDetour(1, n, margin_m=0.25, penalty=1.5, contact_penalty=1.5),
                        wall, start, goal, RADIUS)
    np.testing.assert_array_equal(same, plain)


def test_contact_penalty_settings_are_checked_and_reach_the_planner():
    with pytest.raises(ValueError, match="detour_contact_penalty=10"):
        Formulation(detour_contact_penalty=10.0)  # below detour_penalty (20)
    with pytest.raises(ValueError, match="contact_penalty=1"):
        ParkedDetour(1, 1, penalty=2.0, contact_penalty=1.0)
    with pytest.raises(ValueError, match="disc"):
        ParkedDetour(1, 2, contact_penalty=50.0).aim(
            np.zeros((1, 2, 2)), np.ones((1, 2, 2)), np.full((1, 2), 0.3),
            np.array([[True, False]]), np.array([[False, True]]),
            np.zeros((1, 2, 4, 2)) + np.array(_square(0.2)))
    env = make_env("random_polygon", n_robots=3, num_envs=1, seed=1,
                   formulation=Formulation(detour_contact_penalty=300.0, static_d_safe_path_m=1.0))
    planner = find_perception(env).perceiver.detour
    assert planner.contact_penalty == 300.0 and planner.narrow_steps == 10
    assert find_perception(make_env("random_polygon", n_robots=3, num_envs=1, seed=1)
                           ).perceiver.detour.contact_penalty is None
    with pytest.raises(ValueError, match="static_d_safe_path_m=-1"):
        Formulation(static_d_safe_path_m=-1.0)


def test_narrow_flags_a_robot_whose_path_ahead_takes_a_gap_narrower_than_its_clearance():
    """``narrow_m``: a robot whose path, within that distance, passes a cell closer than its
    needed clearance is flagged; far from the gap, or on a free line, it is not. Oracle: the
    gap's width against 2 × (radius + margin), from shapely."""
    wall = _gap_wall(narrow=0.05, wide=0.9)  # the 0.05 m gap is closed for the 0.6 m disc
    gap = shapely.box(4.7, 7.05, 5.3, 7.95)
    assert gap.distance(shapely.union_all(wall)) < 1e-9 and 2 * RADIUS < 0.9 < 2 * (RADIUS + 0.25)
    n = len(wall) + 1
    stopped = np.ones((1, n), dtype=bool)
    stopped[0, 0] = False
    shapes = _vertices(wall)
    planner = ParkedDetour(1, n, margin_m=0.25, penalty=1.5, narrow_m=1.0)

    def flag(p, g=(7.0, 7.5)):
        pos = np.zeros((1, n, 2))
        pos[0, 0] = p
        goal = pos.copy()
        goal[0, 0] = g
        planner.aim(pos, goal, np.full((1, n), RADIUS), ~stopped, stopped, shapes)
        return bool(planner.narrow[0, 0])

    assert flag((4.0, 7.5))  # 0.7 m before the gap's mouth, heading through it
    assert not flag((1.5, 7.5))  # 3.2 m before it: farther than narrow_m
    assert not flag((1.5, 7.5), g=(1.5, 9.0))  # a free line: no detour, no flag
    off = ParkedDetour(1, n, margin_m=0.25, penalty=1.5)
    pos = np.zeros((1, n, 2))
    pos[0, 0] = (4.0, 7.5)
    goal = pos.copy()
    goal[0, 0] = (7.0, 7.5)
    off.aim(pos, goal, np.full((1, n), RADIUS), ~stopped, stopped, shapes)
    assert not off.narrow.any()


def test_static_d_safe_path_m_flags_the_static_neighbours_of_a_robot_in_a_narrow_gap():
    """In the env: robot 0 heads for a goal 3 m beyond a parked wall whose only passage is
    narrower than its circumscribed radius + d_safe + margin but wider than its disc. Its
    parked neighbours are static for the barrier (``("agents", "gsf", "static")``) with
    ``static_d_safe_path_m``, and not without it (its goal is farther than
    ``static_d_safe_range_m``)."""
    foot = _square(0.2)  # circumradius 0.283 m: a disc 0.57 m across
    robots = [{"start": [4.2, 5.0, 0.0], "goal": [8.0, 5.0], "footprint": foot}]
    # A wall of 0.6 m squares along x = 5, 0.1 m apart, with one 0.8 m gap at y = 5.
    ys = [5.0 + s * (0.7 + 0.7 * k) for s in (-1, 1) for k in range(6)]
    robots += [{"start": [5.0, y, 0.0], "goal": [5.0, y], "footprint": _square(0.3)} for y in ys]
    flags = {}
    for path_m in (None, 1.0):
        f = Formulation(detour_penalty=1.5, static_d_safe_m=0.08, static_d_safe_range_m=1.0,
                        static_d_safe_path_m=path_m, detour_margin_m=0.1, sensing_range_m=None)
        env = make_env("custom", robots=robots, formulation=f)
        td = env.reset()
        td.set(("agents", "action"), torch.zeros(1, len(robots), 2))
        td = env.step(td)  # the wall parks at step 1
        assert td["next", "agents", "arrived"][0, 1:].all()
        nxt = td["next"]
        nbr = nxt.get(K.GSF_NEIGHBOR)[0, 0]
        assert (nbr >= 1).all()  # its neighbours are parked wall robots
        flags[path_m] = nxt.get(K.GSF_STATIC)[0, 0]
        if path_m is not None:
            assert find_perception(env).perceiver.last_narrow[0, 0]
    assert not flags[None].any() and flags[1.0].all()


def _record_radii(planner) -> list:
    """Wrap ``planner.aim`` so that each call appends its ``radius`` array (B, N) to the list
    returned: the clearance each robot plans for."""
    radii, aim = [], planner.aim

    def spy(pos, goal, radius, *args, **kwargs):
        radii.append(radius.copy())
        return aim(pos, goal, radius, *args, **kwargs)

    planner.aim = spy
    return radii


def test_a_robot_without_progress_for_stall_steps_gets_the_static_cap_until_it_arrives():
    """``static_d_safe_stall_steps``: robot 0 is held still 3 m from its goal next to a parked
    robot. For the first T − 1 steps its parked neighbour is not static for the barrier (its goal
    is farther than ``static_d_safe_range_m``); from step T on it is, and the detour plans for
    radius + min(d_safe, ``static_d_safe_m``). Robot 1, driven towards its goal, never stalls."""
    robots = [{"start": [2.0, 5.0, 0.0], "goal": [5.0, 5.0], "footprint": _square(0.2)},
              {"start": [2.0, 2.0, 0.0], "goal": [8.0, 2.0], "footprint": _square(0.2)},
              {"start": [2.0, 5.6, 0.0], "goal": [2.0, 5.6], "footprint": _square(0.2)}]
    steps = 6
    f = Formulation(static_d_safe_m=0.08, static_d_safe_range_m=1.0,
                    static_d_safe_stall_steps=steps, static_d_safe_stall_m=0.25,
                    sensing_range_m=None)
    env = make_env("custom", robots=robots, formulation=f)
    perceiver = find_perception(env).perceiver
    radii = _record_radii(perceiver.detour)
    td = env.reset()
    flags = []
    for t in range(steps + 3):
        td.set(("agents", "action"), torch.tensor([[[0.0, 0.0], [0.5, 0.0], [0.0, 0.0]]]))
        td = env.step(td)["next"]
        nbr = td.get(K.GSF_NEIGHBOR)[0, 0]
        flags.append(bool(td.get(K.GSF_STATIC)[0, 0][nbr == 2].all()))
    # The reset's observation sets its best distance; the T-th step after it stalls it.
    assert flags == [False] * (steps - 1) + [True] * 4
    assert perceiver.stalled[0].tolist() == [True, False, False]
    r0 = float(torch.tensor(_square(0.2)).norm(dim=-1).max())
    d_safe = float(perceiver.params[0, 0, 2])
    assert d_safe > 0.08
    assert radii[0][0, 0] == pytest.approx(r0 + d_safe) and radii[-1][0, 0] == pytest.approx(r0 + 0.08)
    assert radii[-1][0, 1] == pytest.approx(r0 + d_safe)
    perceiver.reset_worlds([0])
    assert not perceiver.stalled.any()
    with pytest.raises(ValueError, match="static_d_safe_stall_steps=-1"):
        Formulation(static_d_safe_stall_steps=-1)
    with pytest.raises(ValueError, match="need static_d_safe_m"):
        Formulation(static_d_safe_stall_steps=5, static_d_safe_m=None)


def test_detour_static_cap_plans_for_the_barriers_clearance_within_its_range():
    """``detour_static_cap``: a robot within ``static_d_safe_range_m`` of its goal plans for
    radius + min(d_safe, ``static_d_safe_m``), the clearance its barrier keeps from parked
    robots there; a robot farther away, and every robot without the option, for radius + d_safe."""
    robots = [{"start": [2.0, 5.0, 0.0], "goal": [2.8, 5.0], "footprint": _square(0.2)},
              {"start": [2.0, 2.0, 0.0], "goal": [8.0, 2.0], "footprint": _square(0.2)},
              {"start": [5.0, 8.0, 0.0], "goal": [5.0, 8.0], "footprint": _square(0.2)}]
    r0 = float(torch.tensor(_square(0.2)).norm(dim=-1).max())
    for on in (False, True):
        f = Formulation(static_d_safe_m=0.08, static_d_safe_range_m=1.0, detour_static_cap=on)
        env = make_env("custom", robots=robots, formulation=f)
        perceiver = find_perception(env).perceiver
        radii = _record_radii(perceiver.detour)
        env.reset()
        d_safe = float(perceiver.params[0, 0, 2])
        assert d_safe > 0.08
        assert radii[-1][0, 1] == pytest.approx(r0 + d_safe)  # 6 m from its goal
        assert radii[-1][0, 0] == pytest.approx(r0 + (0.08 if on else d_safe))  # 0.8 m from it


def test_route_slack_keeps_a_route_that_a_new_parked_robot_makes_a_little_longer():
    """``route_slack``: robot 0 heads past ``_wall_world``'s wall, whose two ends tie, and takes
    the way above it. Then a robot parks just above the wall's top end, inside the clearance
    the way above plans for, so that way now costs more than the way below. Without slack the
    robot turns to the way below; with it, it keeps the way above, and its line to the kept aim
    point keeps clear of the wall and the new robot (shapely)."""
    wall = _wall_world()
    # 0.3 m from the way above at the wall's top end: inside its clearance, off its disc.
    extra = _boxes([(5.0, 7.65)], half=0.2)[0]
    n = len(wall) + 2
    shapes = _vertices(wall + [extra])
    pos = np.zeros((1, n, 2))
    pos[0, 0] = (3.0, 5.2)
    pos[0, -1] = (9.5, 9.5)
    goal = pos.copy()
    goal[0, 0] = (8.0, 5.0)
    before = np.array([[False] + [True] * len(wall) + [False]])
    after = before.copy()
    after[0, -1] = True
    aims = {}
    for slack in (0.0, 1.0):
        planner = ParkedDetour(1, n, margin_m=MARGIN, penalty=3.0, route_slack=slack)
        first, _, used = planner.aim(pos, goal, np.full((1, n), RADIUS), ~before, before, shapes)
        assert used[0, 0] and first[0, 0, 1] > 6.0  # above the wall
        aims[slack], _, _ = planner.aim(pos, goal, np.full((1, n), RADIUS), ~after, after, shapes)
    assert aims[0.0][0, 0, 1] < 4.0  # the new shortest way, below
    assert aims[1.0][0, 0, 1] > 6.0  # kept: above
    line = shapely.LineString([pos[0, 0], aims[1.0][0, 0]])
    assert line.distance(shapely.union_all(wall + [extra])) > 0
    # Far from the old route (more than 0.5 m), the robot takes the shortest way again.
    planner = ParkedDetour(1, n, margin_m=MARGIN, penalty=3.0, route_slack=1.0)
    planner.aim(pos, goal, np.full((1, n), RADIUS), ~before, before, shapes)
    moved = pos.copy()
    moved[0, 0] = (3.0, 4.0)
    aim, _, _ = planner.aim(moved, goal, np.full((1, n), RADIUS), ~after, after, shapes)
    assert aim[0, 0, 1] < 4.0
    with pytest.raises(ValueError, match="route_slack=-1"):
        ParkedDetour(1, 1, route_slack=-1.0)
    with pytest.raises(ValueError, match="detour_route_slack=-1"):
        Formulation(detour_route_slack=-1.0)
    env = make_env("random_polygon", n_robots=3, num_envs=1, seed=1,
                   formulation=Formulation(detour_route_slack=1.0))
    assert find_perception(env).perceiver.detour.route_slack == 1.0
