"""Per-cause failure breakdown (``evaluation/diagnostics.py``) against hand-placed worlds."""

import torch

from srl_mpc_tensordict import make_env
from srl_mpc_tensordict.evaluation.diagnostics import episode_cause

SQ = [[-0.2, -0.2], [0.2, -0.2], [0.2, 0.2], [-0.2, 0.2]]


def _env(xs):
    robots = [{"start": [x, 5.0, 0.0], "goal": [x, 8.0 if k else 2.0], "footprint": SQ}
              for k, x in enumerate(xs)]
    env = make_env("custom", robots=robots)
    env.reset()
    return env.base_env


def test_causes_of_timeouts_follow_the_nearest_object():
    base = _env([2.0, 2.5, 6.0])  # robots 0 and 1 are 0.1 m apart, robot 2 alone
    assert episode_cause(base, 0, "timeout", 0) == "mutual_stall"
    base._arrived[0, 0] = True  # robot 0 parked: robot 1 is stuck next to the static set
    assert episode_cause(base, 0, "timeout", 0) == "stuck_by_static"
    base._arrived[0, :2] = True  # only robot 2, in the open, is left
    assert episode_cause(base, 0, "timeout", 0) == "stuck_in_open"


def test_causes_of_successes_and_collisions():
    base = _env([2.0, 6.0])
    assert episode_cause(base, 0, "success", 0) == "success"
    assert episode_cause(base, 0, "collision", 2) == "collision_between_steps"
    assert episode_cause(base, 0, "collision", 0) == "collision_at_step"
    # a summary carries the breakdown in % of episodes
    from srl_mpc_tensordict.evaluation.runner import summarize

    recs = [{"outcome": o, "cause": c, "times_s": torch.zeros(0).numpy(),
             "paths_m": torch.zeros(0).numpy(), "active_frames": 1, "speed_sum": 0.0,
             "speed_sq_sum": 0.0} for o, c in (("timeout", "mutual_stall"), ("success", "success"))]
    s = summarize(recs, "x", "random_polygon", 2, 100, [])
    assert s["cause_mutual_stall"] == 50.0 and s["cause_stuck_in_open"] == 0.0


def test_tables_state_the_protocol_and_put_families_side_by_side():
    from srl_mpc_tensordict.evaluation.tables import (protocol_line, results_markdown,
                                                      side_by_side_markdown)

    row = {"controller": "srl_mpc", "robots": 25, "episodes": 100, "seed": 9000,
           "scenario": "random_polygon", "success": 91.0, "collision": 0.0, "timeout": 9.0,
           "time_mean": 1.0, "time_std": 0.0, "speed_mean": 0.8, "speed_std": 0.1,
           "path_mean": 5.0, "path_std": 1.0}
    line = protocol_line()
    assert "continuous" in line and "sensing range 3 m" in line and "commit" in line
    md = results_markdown([row])
    assert "seed 9000 (test family)" in md and line in md
    table = side_by_side_markdown({"seed 100": [dict(row, success=99.0)], "test": [row]})
    assert "| srl_mpc | 25 | 99 / 0 / 9 | 91 / 0 / 9 | 92 / 6 / 2 |" in table
