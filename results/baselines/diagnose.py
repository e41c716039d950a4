#!/usr/bin/env python
"""Why baseline episodes time out or collide: classify every unfinished robot at episode end.

    python results/baselines/diagnose.py --controller orca --robots 25 --episodes 16

For each episode (seed 100, worlds 0..episodes−1, the evaluation protocol) and each robot that neither
arrived nor collided, it reports whether its goal is *blocked*: the goal lies inside the disc that
ORCA/AVOCADO keep free around a parked robot (circumscribed radius + 0.1 m each, minus the 0.3 m
arrival tolerance), so a disc-based planner can never get there; and whether it is *stalled*
(|v| < 0.05 m/s at the end). Collisions are split into robot–robot contacts involving a parked or
stopped robot or not. Prints one summary line per controller.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

if sys.path and Path(sys.path[0] or ".").resolve() == Path(__file__).resolve().parent:
    del sys.path[0]

import numpy as np
import torch


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--controller", default="orca")
    p.add_argument("--robots", type=int, default=25)
    p.add_argument("--episodes", type=int, default=16)
    p.add_argument("--seed", type=int, default=100)
    p.add_argument("--margin", type=float, default=0.1, help="disc margin per robot [m]")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    from srl_mpc_tensordict.controllers import make_controller
    from srl_mpc_tensordict.envs import make_env
    from srl_mpc_tensordict.evaluation.runner import run_episodes

    ctrl = make_controller(args.controller)
    env = make_env("random_polygon", n_robots=args.robots, num_envs=min(16, args.episodes),
                   seed=args.seed, formulation=ctrl.formulation)
    base = env.base_env
    totals = {"episodes": 0, "success": 0, "collision": 0, "timeout": 0, "unfinished": 0,
              "blocked": 0, "stalled": 0, "blocked_episodes": 0, "near_goal": 0,
              "touching_active": 0, "touching_parked": 0, "goal_dist": []}
    for start in range(0, args.episodes, base.batch_size[0]):
        eps = list(range(start, min(start + base.batch_size[0], args.episodes)))
        records, _, _ = run_episodes(ctrl, env, eps)
        pos = base._state[..., :2].numpy()
        goal = base._goal.numpy()
        radius = base._foot.norm(dim=-1).amax(-1).numpy() + args.margin
        arrived, collided = base._arrived.numpy(), base._collided.numpy()
        speed = base._vel[..., 0].abs().numpy()
        for w, rec in enumerate(records):
            totals["episodes"] += 1
            totals[rec["outcome"]] += 1
            unfinished = ~arrived[w] & ~collided[w]
            d = np.linalg.norm(goal[w][:, None] - pos[w][None], axis=-1)  # goal i to robot j
            blocked = (d < radius[w][:, None] + radius[w][None] - 0.3) & arrived[w][None]
            np.fill_diagonal(blocked, False)
            blocked = blocked.any(1) & unfinished
            totals["unfinished"] += int(unfinished.sum())
            totals["blocked"] += int(blocked.sum())
            totals["stalled"] += int((unfinished & (speed[w] < 0.05)).sum())
            totals["blocked_episodes"] += int(blocked.any() and rec["outcome"] == "timeout")
            # Disc gap to every other robot: within 0.2 m the discs of ORCA (margin incl.) touch.
            gap = (np.linalg.norm(pos[w][:, None] - pos[w][None], axis=-1)
                   - radius[w][:, None] - radius[w][None])
            np.fill_diagonal(gap, np.inf)
            close = gap < 0.2
            to_goal = np.linalg.norm(pos[w] - goal[w], axis=-1)
            totals["near_goal"] += int((unfinished & (to_goal < 1.0)).sum())
            totals["touching_active"] += int((unfinished & (close & unfinished[None]).any(1)).sum())
            totals["touching_parked"] += int((unfinished & (close & arrived[w][None]).any(1)).sum())
            totals["goal_dist"] += to_goal[unfinished].tolist()
    t = totals
    print(f"{args.controller} N={args.robots}: {t['episodes']} episodes, S/C/T "
          f"{t['success']}/{t['collision']}/{t['timeout']}; unfinished robots {t['unfinished']} "
          f"(goal blocked by a parked robot's disc: {t['blocked']}, stalled at the end: "
          f"{t['stalled']}, within 1 m of the goal: {t['near_goal']}, disc gap < 0.2 m to an "
          f"unfinished robot: {t['touching_active']}, to a parked robot: {t['touching_parked']}; "
          f"median distance to goal {np.median(t['goal_dist'] or [np.nan]):.2f} m); "
          f"timeouts with a blocked goal: {t['blocked_episodes']}/{t['timeout']}")
    return totals


if __name__ == "__main__":
    main()
