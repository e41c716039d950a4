#!/usr/bin/env python
"""Print a SHA-256 of short rollouts, to check that a refactor leaves behaviour unchanged.

    python ci/rollout_hashes.py [--steps 120] [--out hashes.json] [--compare hashes.json]

Each cell is (scenario, controller): 2 worlds of 8 robots (the scenario's own count where it
fixes one), seed 100, ``steps`` world steps in evaluation mode, plus one training-mode cell
(robots respawn, partial resets). The hash covers every tensor of every step's tensordict
(observations, actions, plans, rewards, done flags), in key order. ``--compare`` exits 1 when
a cell differs from the file.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys

import torch
from torchrl.envs.utils import step_mdp

from srl_mpc_tensordict.controllers import make_controller
from srl_mpc_tensordict.envs import make_env

SCENARIOS = ("random_polygon", "cross", "nonconvex", "circular", "traffic")
CONTROLLERS = ("manual_mpc", "srl_mpc")


def _digest(h, td) -> None:
    for key in sorted(td.keys(True, True), key=str):
        t = td.get(key)
        if isinstance(t, torch.Tensor):
            h.update(str(key).encode())
            h.update(t.detach().contiguous().cpu().numpy().tobytes())


def rollout_hash(scenario: str, controller: str, steps: int, mode: str = "evaluation") -> str:
    torch.manual_seed(0)
    ctrl = make_controller(controller)
    env = make_env(scenario, n_robots=8, num_envs=2, seed=100, mode=mode, **ctrl.env_kwargs())
    h = hashlib.sha256()
    td = env.reset()
    ctrl.reset()
    with torch.no_grad():
        for _ in range(steps):
            td = ctrl(td)
            if mode == "training":
                td, nxt = env.step_and_maybe_reset(td)
                _digest(h, td)
                td = nxt
            else:
                td = env.step(td)
                _digest(h, td)
                if bool(td.get(("next", "done")).all()):
                    break
                td = step_mdp(td, keep_other=False)
    return h.hexdigest()[:16]


def main():
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--steps", type=int, default=120)
    p.add_argument("--out")
    p.add_argument("--compare")
    args = p.parse_args()
    torch.set_num_threads(1)
    cells = {f"{s}/{c}": rollout_hash(s, c, args.steps) for s in SCENARIOS for c in CONTROLLERS}
    cells["random_polygon/manual_mpc/training"] = rollout_hash("random_polygon", "manual_mpc",
                                                               args.steps, mode="training")
    for k, v in cells.items():
        print(f"{k:40s} {v}")
    if args.out:
        with open(args.out, "w") as fh:
            json.dump(cells, fh, indent=1)
    if args.compare:
        ref = json.load(open(args.compare))
        bad = [k for k in ref if ref[k] != cells.get(k)]
        print("unchanged" if not bad else f"CHANGED: {bad}")
        sys.exit(1 if bad else 0)


if __name__ == "__main__":
    main()
