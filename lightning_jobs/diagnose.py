#!/usr/bin/env python
"""Where the robots that neither arrived nor collided are when their episodes end.

    python lightning_jobs/diagnose.py --controller srl_mpc --robots 25 --episodes 32 --seed validation
    python lightning_jobs/diagnose.py --controller orca --robots 25 --episodes 16 --seed validation
    python lightning_jobs/diagnose.py --controller srl_mpc --robots 40 --episodes 24 --time-budget

Runs the evaluation protocol and prints one row per unfinished robot
(``srl_mpc_tensordict.evaluation.diagnostics.unfinished_robots``: distance to its goal, λ, speed,
distances to parked and unfinished robots, whether its goal is out of reach of a disc planner,
the clearance at which a disc round it still has a way to its goal),
then a summary. With ``--time-budget`` it also prints where the robots' time goes before they
arrive, binned by arrival step (``TimeBudget``: path against the straight line, steps at rest
and under way). Use the validation families; a choice made on the test family does not count.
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
    p.add_argument("--time-budget", action="store_true",
                   help="also print each arrival-step bin's path, rest and speed (TimeBudget)")
    args = p.parse_args(argv)
    import numpy as np
    import torch

    from srl_mpc_tensordict import keys as K
    from srl_mpc_tensordict.config import RobotLimits
    from srl_mpc_tensordict.controllers import make_controller
    from srl_mpc_tensordict.envs import make_env
    from srl_mpc_tensordict.evaluation.diagnostics import (
        UNFINISHED_FIELDS,
        TimeBudget,
        unfinished_robots,
    )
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
    budget = None
    for start in range(0, len(episodes), b):
        chunk = episodes[start:start + b]
        if args.time_budget:
            budget = budget or TimeBudget(len(chunk), dt_s=RobotLimits().dt_s)
            budget.n_worlds = len(chunk)

        def on_step(td):
            last["td"] = td["next"]
            if budget is not None:
                budget.update(td)

        records, _, _ = run_episodes(ctrl, env, chunk, callback=on_step)
        outcomes += [r["outcome"] for r in records]
        rows += unfinished_robots(last["td"], chunk)
        if budget is not None:
            budget.close(last["td"].get(K.GOAL).double().numpy())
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
    if budget is not None:
        table = budget.table()
        print("| " + " | ".join(table[0]) + " |")
        print("| " + " | ".join("---" for _ in table[0]) + " |")
        for r in table:
            print("| " + " | ".join(f"{v:.2f}" if isinstance(v, float) else str(v)
                                    for v in r.values()) + " |")
    return rows


if __name__ == "__main__":
    main()
