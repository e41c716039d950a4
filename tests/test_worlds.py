"""The world files shipped in ``srl_mpc_tensordict/worlds/``: they load, and manual_mpc solves the
example world within the episode limit."""

import numpy as np
import pytest
import shapely
import torch
import yaml

from srl_mpc_tensordict import keys as K
from srl_mpc_tensordict import worlds
from srl_mpc_tensordict.envs import make_env
from srl_mpc_tensordict.envs.scenarios import WorldConfig
from srl_mpc_tensordict.evaluation import evaluate


def test_path_finds_shipped_worlds_and_names_them_when_it_cannot(repo_root):
    shipped = worlds.path("four_way_swap")
    assert shipped == repo_root / "srl_mpc_tensordict" / "worlds" / "four_way_swap.yaml"
    assert shipped.is_file() and worlds.path("four_way_swap.yaml") == shipped
    assert "four_way_swap" in worlds.names()
    with pytest.raises(FileNotFoundError, match=r"no shipped world named 'nope'; shipped: "
                                                r"\[.*'four_way_swap'.*\]"):
        worlds.path("nope")
    with pytest.raises(FileNotFoundError):
        worlds.path("../worlds/four_way_swap")  # only the shipped names, not paths


@pytest.mark.parametrize("name", worlds.names())
def test_every_shipped_world_passes_validation(name):
    env = make_env(str(worlds.path(name)))
    data = yaml.safe_load(worlds.path(name).read_text())
    assert env.base_env.n_robots == len(data["robots"])
    assert env.base_env.n_obstacles == len(data.get("obstacles") or [])


def test_four_way_swap_loads_with_make_env():
    path = worlds.path("four_way_swap")
    data = yaml.safe_load(path.read_text())
    env = make_env(str(path))
    assert env.base_env.n_robots == 4 and env.base_env.n_obstacles == 1
    td = env.reset()
    goals = np.array([r["goal"] for r in data["robots"]])
    assert torch.allclose(td[K.GOAL][0].double(), torch.as_tensor(goals), atol=1e-6)
    # Four different footprints (3, 4, 4 and 5 vertices), each within the 0.15-0.35 m radius range.
    feet = [np.array(r["footprint"]) for r in data["robots"]]
    assert sorted(len(f) for f in feet) == [3, 4, 4, 5]
    radii = [float(np.linalg.norm(f, axis=1).max()) for f in feet]
    assert all(0.15 <= r <= 0.35 for r in radii), radii
    # Every robot swaps to the opposite side; the obstacle part blocks the north-south pair's
    # straight lines, so they must drive round it.
    size = WorldConfig().size_m
    starts = np.array([r["start"] for r in data["robots"]])
    np.testing.assert_allclose(goals, size - starts[:, :2])
    obstacle = shapely.Polygon(data["obstacles"][0])
    blocked = [shapely.LineString([s[:2], g]).intersects(obstacle) for s, g in zip(starts, goals)]
    assert blocked == [False, False, True, True]


def test_manual_mpc_solves_four_way_swap():
    path = worlds.path("four_way_swap")
    result = evaluate("manual_mpc", scenario=str(path), episodes=1, progress=False)
    (episode,) = result.episodes
    assert episode["outcome"] == "success", episode
    assert episode["arrived"] == 4 and episode["collided"] == 0
    assert episode["steps"] < WorldConfig().max_steps
    assert result.summary["robots"] == 4 and result.summary["success"] == 100.0
    # No robot can arrive along a path shorter than its straight line less the arrival radius.
    data = yaml.safe_load(path.read_text())
    straight = [np.hypot(*(np.array(r["goal"]) - r["start"][:2])) for r in data["robots"]]
    assert (episode["paths_m"] >= np.array(straight) - WorldConfig().goal_tolerance_m).all()
