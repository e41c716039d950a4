#!/usr/bin/env python
"""Env step time per robot-step, split into geometry (GSFs + contact checks) and the rest.

    python benchmarks/env_step.py [--repeats 5] [--steps 30] [--continuous both]

Robots drive straight at 0.8 m/s (no controller), so only the env is timed. Prints the median over
repeats for N ∈ {10, 15, 20, 25} × num_envs ∈ {1, 16}. ``--continuous both`` times every cell
with the end-of-step contact check alone and with the continuous check (SPEC §9), repeats
interleaved, and prints their ratio.
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

import srl_mpc_tensordict.envs.crowd_env as ce
import srl_mpc_tensordict.perception.perceiver as pc
from srl_mpc_tensordict import keys as K
from srl_mpc_tensordict.envs import make_env
from srl_mpc_tensordict.envs.scenarios import WorldConfig
from srl_mpc_tensordict.geometry import gsf as gsf_mod


class _Timer:
    """Accumulates wall time spent inside wrapped geometry functions."""

    def __init__(self):
        self.total = 0.0

    def wrap(self, fn):
        def inner(*a, **k):
            t = time.perf_counter()
            try:
                return fn(*a, **k)
            finally:
                self.total += time.perf_counter() - t

        return inner


def bench(n, b, steps, repeats, continuous=(True,)):
    """Median ms per robot-step (total, geometry) for each value of ``continuous``."""
    timer = _Timer()
    orig = (pc.compute_gsf, ce.nearest_and_contact)
    pc.compute_gsf, ce.nearest_and_contact = timer.wrap(gsf_mod.compute_gsf), timer.wrap(gsf_mod.nearest_and_contact)
    try:
        envs = {c: make_env("random_polygon", n_robots=n, num_envs=b, seed=100,
                            world=WorldConfig(continuous_collisions=c)) for c in continuous}
        totals = {c: [] for c in continuous}
        geos = {c: [] for c in continuous}
        for _, c in ((r, c) for r in range(repeats) for c in continuous):
            env = envs[c]
            td = env.reset()
            act = torch.tensor([0.8, 0.0]).expand(b, n, 2).clone()
            timer.total = 0.0
            t0 = time.perf_counter()
            for _ in range(steps):
                td.set(K.ACTION, act)
                td = env.step(td)["next"]
            totals[c].append((time.perf_counter() - t0) / (steps * b * n) * 1e3)
            geos[c].append(timer.total / (steps * b * n) * 1e3)
    finally:
        pc.compute_gsf, ce.nearest_and_contact = orig
    return {c: (statistics.median(totals[c]), statistics.median(geos[c])) for c in continuous}


def main():
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--steps", type=int, default=30)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--continuous", choices=["on", "off", "both"], default="on",
                   help="contact check: continuous (on), end of step only (off), or both")
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    modes = {"on": (True,), "off": (False,), "both": (False, True)}[args.continuous]
    if len(modes) == 1:
        print("| N | num_envs | env step [ms/robot-step] | geometry (GSF + contacts) | rest |")
        print("| --- | --- | --- | --- | --- |")
    else:
        print("| N | num_envs | end-of-step check [ms/robot-step] | continuous [ms/robot-step] "
              "| ratio |")
        print("| --- | --- | --- | --- | --- |")
    for n in (10, 15, 20, 25):
        for b in (1, 16):
            res = bench(n, b, args.steps, args.repeats, modes)
            if len(modes) == 1:
                tot, geo = res[modes[0]]
                print(f"| {n} | {b} | {tot:.4f} | {geo:.4f} | {tot - geo:.4f} |", flush=True)
            else:
                off, on = res[False][0], res[True][0]
                print(f"| {n} | {b} | {off:.4f} | {on:.4f} | {on / off:.2f} |", flush=True)


if __name__ == "__main__":
    main()
