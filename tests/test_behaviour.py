"""Closed-loop behaviour of manual_mpc with the default ``Formulation()`` on small custom worlds.

Each world is one episode of the evaluation protocol (SPEC §2): success means every robot arrived
and nobody touched anybody. These are the interaction patterns behind most failures of the literal
reading (docs/reproduction.md): head-on face-offs, symmetric crossings, and a parked robot on the
straight path to the goal.
"""

from __future__ import annotations

import math

import pytest
import torch

from srl_mpc_tensordict import evaluate


def _square(half: float) -> list[list[float]]:
    return [[-half, -half], [half, -half], [half, half], [-half, half]]


def _pentagon(radius: float) -> list[list[float]]:
    return [[radius * math.cos(2 * math.pi * a / 5), radius * math.sin(2 * math.pi * a / 5)]
            for a in range(5)]


def _run(robots, max_steps=None, obstacles=None):
    from srl_mpc_tensordict.envs.scenarios import WorldConfig

    env_kwargs = {"robots": robots, "obstacles": obstacles or []}
    if max_steps is not None:
        env_kwargs["world"] = WorldConfig(max_steps=max_steps)
    return evaluate("manual_mpc", scenario="custom", episodes=1, seed=0, progress=False,
                    env_kwargs=env_kwargs)


@pytest.fixture(autouse=True)
def _one_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def test_head_on_pair_passes():
    robots = [
        {"start": [2.0, 5.0, 0.0], "goal": [8.0, 5.0], "footprint": _square(0.3)},
        {"start": [8.0, 5.0, math.pi], "goal": [2.0, 5.0], "footprint": _pentagon(0.35)},
    ]
    res = _run(robots, max_steps=250)
    ep = res.episodes[0]
    assert ep["outcome"] == "success", ep
    assert res.summary["speed_mean"] > 0.6


def test_symmetric_crossing_of_four():
    c, r = 5.0, 3.5
    robots = []
    for a in range(4):
        ang = a * math.pi / 2
        start = [c + r * math.cos(ang), c + r * math.sin(ang), ang + math.pi]
        goal = [c - r * math.cos(ang), c - r * math.sin(ang)]
        robots.append({"start": start, "goal": goal, "footprint": _square(0.25)})
    res = _run(robots, max_steps=300)
    assert res.episodes[0]["outcome"] == "success", res.episodes[0]


def test_robot_blocked_by_parked_robot_reaches_goal():
    robots = [
        {"start": [2.0, 5.0, 0.0], "goal": [8.0, 5.0], "footprint": _square(0.25)},
        # Starts on its own goal: it parks at once, a static obstacle on robot 0's straight path.
        {"start": [5.0, 5.0, 0.3], "goal": [5.0, 5.0], "footprint": _pentagon(0.4)},
    ]
    res = _run(robots, max_steps=300)
    assert res.episodes[0]["outcome"] == "success", res.episodes[0]


def test_literal_reading_stays_selectable():
    import dataclasses

    from srl_mpc_tensordict import make_controller
    from srl_mpc_tensordict.config import Formulation

    lit = make_controller("manual_mpc", formulation="literal").formulation
    assert lit == Formulation.literal()
    changed = {f.name for f in dataclasses.fields(Formulation)
               if getattr(Formulation(), f.name) != getattr(lit, f.name)}
    assert changed == {"reference", "ref_taper_m", "avoid_turn_rad", "avoid_turn_static", "detour", "guard",
                       "rho_obs", "omega_weight_scale", "static_d_safe_m", "detour_replan_m"}


@pytest.mark.parametrize("fields", [
    {"nominal": "previous_plan"},
    {"ref_turn_cap": True, "ref_align_speed": True, "ref_align_free_rad": 1.0},
])
def test_optional_formulation_choices_run(fields):
    robots = [
        {"start": [2.0, 5.0, 0.0], "goal": [4.0, 5.0], "footprint": _square(0.25)},
        {"start": [4.0, 6.0, -1.0], "goal": [3.0, 4.0], "footprint": _pentagon(0.3)},
    ]
    from srl_mpc_tensordict.envs.scenarios import WorldConfig

    res = evaluate("manual_mpc", scenario="custom", episodes=1, seed=0, progress=False,
                   env_kwargs={"robots": robots, "world": WorldConfig(max_steps=40)}, **fields)
    assert res.summary["speed_mean"] > 0.1
