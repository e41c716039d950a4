#!/usr/bin/env python
"""Where the robots that neither arrived nor collided are at the end of an episode.

    python results/srl_mpc/diagnose_stalls.py --robots 25 --episodes 32            # shipped srl_mpc
    python results/srl_mpc/diagnose_stalls.py --robots 25 --episodes 32 --controller manual_mpc

Runs the evaluation protocol on the validation seed family (1000 by default, not the test seed 100)
and prints one line per unfinished robot: distance to its goal [m], its λ at the end (d_safe [m],
w_u), its speed [m/s], the shapely distance to the nearest parked and the nearest unfinished robot
[m] (9 = none), and the distance from its goal to the nearest parked robot [m].
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

if sys.path and Path(sys.path[0] or ".").resolve() == Path(__file__).resolve().parent:
    del sys.path[0]

import numpy as np
import shapely
import torch


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--controller", default="srl_mpc")
    p.add_argument("--checkpoint", default=None, help="srl_mpc policy file (default: shipped)")
    p.add_argument("--robots", type=int, default=25)
    p.add_argument("--episodes", type=int, default=32)
    p.add_argument("--seed", type=int, default=1000)
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    from srl_mpc_tensordict.controllers import make_controller
    from srl_mpc_tensordict.envs import make_env
    from srl_mpc_tensordict.evaluation.runner import run_episodes
    from srl_mpc_tensordict.geometry import to_world

    # A diagnostic: it reads the env's per-robot state (private attributes) after each chunk.
    kw = {"checkpoint": args.checkpoint} if args.checkpoint else {}
    ctrl = make_controller(args.controller, **kw)
    n = args.robots
    env = make_env("random_polygon", n_robots=n, num_envs=min(16, args.episodes), seed=args.seed,
                   **ctrl.env_kwargs())
    base = env.base_env
    print("episode robot d_goal d_safe w_u v d_parked d_unfinished goal_to_parked")
    for start in range(0, args.episodes, base.batch_size[0]):
        records, _, _ = run_episodes(ctrl, env, list(range(start, min(start + base.batch_size[0],
                                                                       args.episodes))))
        world = to_world(base._foot, base._state).numpy()
        for w, rec in enumerate(records):
            arrived, collided = base._arrived[w].numpy(), base._collided[w].numpy()
            polys = [shapely.Polygon(v) for v in world[w]]
            goal = base._goal[w].numpy()
            for i in np.nonzero(~arrived & ~collided)[0]:
                def near(mask, geom, i=i, polys=polys):
                    return min([geom.distance(polys[j]) for j in range(n) if j != i and mask[j]]
                               or [9.0])

                print(rec["episode"], i, *(f"{x:.2f}" for x in (
                    float(np.linalg.norm(base._state[w, i, :2].numpy() - goal[i])),
                    float(base.perceiver.params[w, i, 2]), float(base.perceiver.params[w, i, 1]),
                    float(base._vel[w, i, 0]), near(arrived, polys[i]),
                    near(~arrived & ~collided, polys[i]), near(arrived, shapely.Point(goal[i])))))


if __name__ == "__main__":
    main()
