#!/usr/bin/env python
"""Env step time per robot-step, split into geometry (GSFs + contact checks) and the rest.

    python benchmarks/env_step.py [--repeats 5] [--steps 30]

Robots drive straight at 0.8 m/s (no controller), so only the env is timed. Prints the median over
repeats for N ∈ {10, 15, 20, 25} × num_envs ∈ {1, 16}.
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

import srl_mpc_tensordict.envs.crowd_env as ce
from srl_mpc_tensordict import keys as K
from srl_mpc_tensordict.envs import make_env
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


def bench(n, b, steps, repeats):
    timer = _Timer()
    orig = (ce.compute_gsf, ce.nearest_and_contact)
    ce.compute_gsf, ce.nearest_and_contact = timer.wrap(gsf_mod.compute_gsf), timer.wrap(gsf_mod.nearest_and_contact)
    try:
        env = make_env("random_polygon", n_robots=n, num_envs=b, seed=100)
        totals, geos = [], []
        for _ in range(repeats):
            td = env.reset()
            act = torch.tensor([0.8, 0.0]).expand(b, n, 2).clone()
            timer.total = 0.0
            t0 = time.perf_counter()
            for _ in range(steps):
                td.set(K.ACTION, act)
                td = env.step(td)["next"]
            totals.append((time.perf_counter() - t0) / (steps * b * n) * 1e3)
            geos.append(timer.total / (steps * b * n) * 1e3)
    finally:
        ce.compute_gsf, ce.nearest_and_contact = orig
    return statistics.median(totals), statistics.median(geos)


def main():
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--steps", type=int, default=30)
    p.add_argument("--threads", type=int, default=2)
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    print("| N | num_envs | env step [ms/robot-step] | geometry (GSF + contacts) | rest |")
    print("| --- | --- | --- | --- | --- |")
    for n in (10, 15, 20, 25):
        for b in (1, 16):
            tot, geo = bench(n, b, args.steps, args.repeats)
            print(f"| {n} | {b} | {tot:.4f} | {geo:.4f} | {tot - geo:.4f} |", flush=True)


if __name__ == "__main__":
    main()
