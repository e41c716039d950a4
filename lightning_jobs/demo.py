#!/usr/bin/env python
"""A short demo rollout of manual_mpc in random_polygon that writes a GIF (no training needed).

    python lightning_jobs/demo.py --robots 15 --steps 200 --out outputs/demo.gif
"""

from __future__ import annotations

import argparse

import torch


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--controller", default="manual_mpc")
    p.add_argument("--scenario", default="random_polygon")
    p.add_argument("--robots", type=int, default=15)
    p.add_argument("--steps", type=int, default=200)
    p.add_argument("--seed", type=int, default=100)
    p.add_argument("--out", default="outputs/demo.gif")
    args = p.parse_args(argv)
    torch.set_num_threads(2)
    from srl_mpc_tensordict.controllers import make_controller
    from srl_mpc_tensordict.envs import make_env
    from srl_mpc_tensordict.evaluation import run_episodes
    from srl_mpc_tensordict.render import save_gif

    ctrl = make_controller(args.controller)
    env = make_env(args.scenario, n_robots=args.robots, num_envs=1, seed=args.seed,
                   **ctrl.env_kwargs())
    from tqdm.auto import tqdm

    bar = tqdm(total=args.steps, desc="demo rollout", unit="step")
    records, frames, _ = run_episodes(ctrl, env, [0], {0}, max_steps=args.steps,
                                      callback=lambda td: bar.update(1))
    bar.close()
    path = save_gif(frames[0], args.out, every=2)
    print(f"{args.controller}: outcome {records[0]['outcome']}, {records[0]['arrived']}/"
          f"{args.robots} arrived; GIF: {path}")


if __name__ == "__main__":
    main()
