#!/usr/bin/env python
"""Where the robots that neither arrived nor collided are when their episodes end.

    python lightning_jobs/diagnose.py --controller srl_mpc --robots 25 --episodes 32 --seed validation
    python lightning_jobs/diagnose.py --controller orca --robots 25 --episodes 16 --seed validation

Runs the evaluation protocol and prints one row per unfinished robot
(``srl_mpc_tensordict.evaluation.diagnostics.unfinished_robots``: distance to its goal, λ, speed,
distances to parked and unfinished robots, whether its goal is out of reach of a disc planner,
the clearance at which a disc round it still has a way to its goal),
then a summary. Use the validation families; a choice made on the test family does not count.
"""

from __future__ import annotations

import argparse
import ast


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--controller", default="srl_mpc")
    p.add_argument("--checkpoint", default=None, help="srl_mpc policy file (default: shipped)")
    p.add_argument("--scenario", default="random_polygon")
    p.add_argument("--robots", type=int, default=25)
    p.add_argument("--episodes", type=int, default=32)
    p.add_argument("--first-episode", type=int, default=0)
    p.add_argument("--seed", default="validation", help="a seed or a family name (seeds.py)")
    p.add_argument("--num-envs", type=int, default=16)
    p.add_argument("--set", nargs="*", default=[], metavar="FIELD=VALUE",
                   help="make_controller options, e.g. detour_margin_m=0.2")
    args = p.parse_args(argv)
    import numpy as np
    import torch

    from srl_mpc_tensordict.controllers import make_controller
    from srl_mpc_tensordict.envs import make_env
    from srl_mpc_tensordict.evaluation.diagnostics import UNFINISHED_FIELDS, unfinished_robots
    from srl_mpc_tensordict.evaluation.runner import run_episodes
    from srl_mpc_tensordict.seeds import resolve_seed

    torch.set_num_threads(1)
    kw = {k: ast.literal_eval(v) for k, v in (a.split("=", 1) for a in args.set)}
    if args.checkpoint:
        kw["checkpoint"] = args.checkpoint
    ctrl = make_controller(args.controller, **kw)
    episodes = list(range(args.first_episode, args.first_episode + args.episodes))
    b = min(args.num_envs, len(episodes))
    env = make_env(args.scenario, n_robots=args.robots, num_envs=b, seed=resolve_seed(args.seed),
                   **ctrl.env_kwargs())
    last = {}
    outcomes, rows = [], []
    for start in range(0, len(episodes), b):
        chunk = episodes[start:start + b]
        records, _, _ = run_episodes(ctrl, env, chunk,
                                     callback=lambda td: last.__setitem__("td", td["next"]))
        outcomes += [r["outcome"] for r in records]
        rows += unfinished_robots(last["td"], chunk)
    print(" ".join(UNFINISHED_FIELDS))
    for r in rows:
        print(" ".join(f"{r[k]:.2f}" if isinstance(r[k], float) else str(r[k])
                       for k in UNFINISHED_FIELDS))
    slow = sum(abs(r["v_mps"]) < 0.05 for r in rows)
    print(f"{args.controller} N={args.robots}: {len(outcomes)} episodes, S/C/T "
          f"{outcomes.count('success')}/{outcomes.count('collision')}/{outcomes.count('timeout')}; "
          f"{len(rows)} unfinished robots: {slow} at rest, "
          f"{sum(r['d_parked_m'] < 0.2 for r in rows)} within 0.2 m of a parked robot, "
          f"{sum(r['goal_disc_blocked'] for r in rows)} with a goal a disc planner cannot reach, "
          f"{sum(r['disc_path_margin_m'] >= 0 for r in rows)} with a way to it for the disc round "
          f"them ({sum(r['disc_path_margin_m'] >= 0.2 for r in rows)} with 0.2 m to spare); "
          f"median distance to goal {np.median([r['d_goal_m'] for r in rows] or [np.nan]):.2f} m")
    return rows


if __name__ == "__main__":
    main()
