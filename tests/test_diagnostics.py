"""Per-cause failure breakdown (``evaluation/diagnostics.py``) against hand-placed worlds."""

import math

import numpy as np
import pytest
import torch

from srl_mpc_tensordict import keys as K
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
    from srl_mpc_tensordict.evaluation.tables import (
        protocol_line,
        results_markdown,
        side_by_side_markdown,
    )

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


def test_unfinished_robots_reads_the_public_keys_against_shapely():
    """A parked square, an unfinished robot whose goal sits on the parked footprint, and a
    collided one (not unfinished): the fields against direct shapely and numpy values."""
    import math

    import shapely
    import torch
    from tensordict import TensorDict

    from srl_mpc_tensordict.evaluation.diagnostics import unfinished_robots

    sq = torch.tensor([[-0.1, -0.1], [0.1, -0.1], [0.1, 0.1], [-0.1, 0.1]], dtype=torch.float64)
    state = torch.tensor([[[5.0, 5.0, 0.0], [5.5, 5.0, 0.0], [8.0, 8.0, 0.0]]])
    agents = TensorDict({
        "state": state, "footprint": sq.expand(1, 3, 4, 2).clone(),
        "goal": torch.tensor([[[5.0, 5.0], [5.1, 5.0], [1.0, 1.0]]]),
        "arrived": torch.tensor([[[True], [False], [False]]]),
        "collided": torch.tensor([[[False], [False], [True]]]),
        "mpc_params": torch.tensor([[[0.01, 10.0, 0.2], [0.5, 4.0, 0.25], [1.0, 1.0, 0.2]]]),
        "velocity": torch.tensor([[[0.0, 0.0], [0.03, -0.2], [0.0, 0.0]]]),
    }, batch_size=[1, 3])
    rows = unfinished_robots(TensorDict({"agents": agents}, batch_size=[1]), [7])
    assert [r["robot"] for r in rows] == [1]
    r = rows[0]
    parked = shapely.box(4.9, 4.9, 5.1, 5.1)
    me = shapely.box(5.4, 4.9, 5.6, 5.1)
    assert r["episode"] == 7
    assert r["d_goal_m"] == pytest.approx(0.4)
    assert r["radius_m"] == pytest.approx(math.sqrt(0.02))
    assert (r["w_p"], r["w_u"], r["d_safe_m"]) == pytest.approx((0.5, 4.0, 0.25))
    assert (r["v_mps"], r["w_radps"]) == pytest.approx((0.03, -0.2))
    assert r["d_parked_m"] == pytest.approx(me.distance(parked))
    assert r["d_unfinished_m"] == math.inf  # the collided robot is not unfinished
    assert r["goal_to_parked_m"] == pytest.approx(shapely.Point(5.1, 5.0).distance(parked))
    assert r["parked_within_1m"] == 1
    # |goal − parked centre| = 0.1 < 2·0.1414 + 2·0.1 − 0.3: out of a disc planner's reach.
    assert r["goal_disc_blocked"] is True
    # A disc of radius 0.1414 + m must stand 0.1414 + m clear of the box (x >= 5.2414 + m) and
    # within 0.3 m of the goal (x < 5.4): m = 0.1 fits, 0.2 does not.
    assert r["disc_path_margin_m"] == 0.1


@pytest.mark.parametrize("gap, expected", [(0.55, 0.05), (0.75, 0.1), (0.3, float("nan"))])
def test_disc_path_margin_finds_the_widest_disc_through_a_gap(gap, expected):
    """A wall of parked squares across the whole grid with one gap of ``gap`` metres: a disc of
    radius 0.2 + m passes iff 2 (0.2 + m) < gap (0.55: m = 0.05; 0.75: 0.1; 0.3: no margin)."""
    import math

    import shapely

    from srl_mpc_tensordict.evaluation.diagnostics import disc_path_margin

    lo, hi = 5.0 - gap / 2, 5.0 + gap / 2
    wall = [shapely.box(4.8, -2.0, 5.2, lo), shapely.box(4.8, hi, 5.2, 12.0)]
    got = disc_path_margin((0.5, 5.0), (9.0, 5.0), 0.2, wall)
    assert (math.isnan(got) and math.isnan(expected)) or got == expected
    # Without the wall every margin fits.
    assert disc_path_margin((0.5, 5.0), (9.0, 5.0), 0.2, []) == 0.2


def test_diagnose_job_runs_and_summarises(capsys, repo_root):
    import importlib.util

    spec = importlib.util.spec_from_file_location("diagnose", repo_root / "lightning_jobs" / "diagnose.py")
    job = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(job)
    rows = job.main(["--controller", "manual_mpc", "--robots", "4", "--episodes", "2",
                     "--num-envs", "2", "--seed", "validation"])
    out = capsys.readouterr().out
    assert "manual_mpc N=4: 2 episodes, S/C/T" in out
    assert out.splitlines()[0].startswith("episode robot d_goal_m")
    assert len(out.splitlines()) == len(rows) + 2


def test_time_budget_counts_path_rest_and_arrival_against_a_hand_made_episode():
    """``TimeBudget``: robot 0 drives 0.1 m a step along x and arrives at its 5th step; robot 1
    stands 3 steps, then drives 0.2 m a step to the end (8 steps, never arrives). Oracle: the
    sums written out by hand."""
    from tensordict import TensorDict

    from srl_mpc_tensordict.evaluation.diagnostics import TimeBudget

    def pose(t):
        x0 = 0.1 * min(t, 5)
        x1 = 0.2 * max(t - 3, 0)
        return torch.tensor([[[x0, 0.0, 0.0], [x1, 5.0, 0.0]]], dtype=torch.float64)

    budget = TimeBudget(1, dt_s=0.1, rest_mps=0.1)
    for t in range(8):
        arrived = torch.tensor([[[t + 1 >= 5], [False]]])
        td = TensorDict({K.STATE: pose(t), "next": TensorDict({K.STATE: pose(t + 1),
                                                               K.ARRIVED: arrived}, [1])}, [1])
        budget.update(td)
    budget.close(np.array([[[0.5, 0.0], [3.0, 5.0]]]))
    (a0, s0, p0, r0), (a1, s1, p1, r1) = budget.rows
    assert (a0, r0) == (5, 0) and math.isclose(s0, 0.5) and math.isclose(p0, 0.5)
    assert (a1, r1) == (8, 3) and math.isclose(s1, 3.0) and math.isclose(p1, 1.0)
    rows = budget.table(bins=(0, 6, 9))
    assert [r["robots"] for r in rows] == [1, 1]
    assert math.isclose(rows[1]["speed_moving_mps"], 1.0 / (5 * 0.1))
    assert math.isclose(rows[1]["ratio"], 1.0 / 3.0)
