"""What the detour benchmarks share: the env run they record and their command line.

The run is ``env_step.py``'s: robots driving straight at 0.8 m/s (no controller), so robots
collide and park and the detour planner has work.
"""

from __future__ import annotations

import argparse

import torch

from srl_mpc_tensordict import keys as K
from srl_mpc_tensordict.envs import make_env


def drive_straight(n: int, b: int, steps: int) -> None:
    """``steps`` env steps of N = ``n`` robots in ``b`` ``random_polygon`` worlds (seed 100)."""
    env = make_env("random_polygon", n_robots=n, num_envs=b, seed=100)
    td = env.reset()
    act = torch.tensor([0.8, 0.0]).expand(b, n, 2).clone()
    for _ in range(steps):
        td.set(K.ACTION, act)
        td = env.step(td)["next"]


def parse_args(doc: str, repeats: int) -> argparse.Namespace:
    """``--robots``, ``--num-envs``, ``--steps`` and ``--repeats`` (default ``repeats``)."""
    p = argparse.ArgumentParser(description=doc, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--robots", type=int, default=25)
    p.add_argument("--num-envs", type=int, default=16)
    p.add_argument("--steps", type=int, default=30)
    p.add_argument("--repeats", type=int, default=repeats)
    return p.parse_args()
