#!/usr/bin/env python
"""Env step time per robot-step, split into geometry (GSFs + contact checks) and the rest.

    python benchmarks/env_step.py [--repeats 5] [--steps 30] [--continuous both]
    python benchmarks/env_step.py --robots 25 --num-envs 16 \
        --option detour_keep_path=true --option gsf_backend=torch

Robots drive straight at 0.8 m/s (no controller), so only the env is timed. Prints the median over
repeats for N ∈ {10, 15, 20, 25} × num_envs ∈ {1, 16}. ``--continuous both`` times every cell
with the end-of-step contact check alone and with the continuous check (SPEC §9), repeats
interleaved, and prints their ratio. ``--option KEY=VALUE`` (repeatable) does the same for the
defaults against the env with those ``Formulation`` overrides (ratio = defaults / options).
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

import srl_mpc_tensordict.envs.crowd_env as ce
import srl_mpc_tensordict.perception.perceiver as pc
from srl_mpc_tensordict import keys as K
from srl_mpc_tensordict.config import Formulation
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


def bench(n, b, steps, repeats, variants: dict) -> dict:
    """Median ms per robot-step (total, geometry) of each variant {label: (WorldConfig,
    Formulation)}, their repeats interleaved."""
    timer = _Timer()
    orig = (pc.compute_gsf, ce.nearest_and_contact)
    pc.compute_gsf, ce.nearest_and_contact = timer.wrap(gsf_mod.compute_gsf), timer.wrap(gsf_mod.nearest_and_contact)
    try:
        envs = {c: make_env("random_polygon", n_robots=n, num_envs=b, seed=100, world=w,
                            formulation=f) for c, (w, f) in variants.items()}
        totals = {c: [] for c in variants}
        geos = {c: [] for c in variants}
        for _, c in ((r, c) for r in range(repeats) for c in variants):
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
    return {c: (statistics.median(totals[c]), statistics.median(geos[c])) for c in variants}


def _options(pairs: list[str]) -> dict:
    """``KEY=VALUE`` Formulation overrides, the values read as YAML (``true``, ``0.2``,
    ``torch``)."""
    import dataclasses

    import yaml

    names = {f.name for f in dataclasses.fields(Formulation)}
    out = {}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        if not sep or key not in names:
            raise SystemExit(f"--option {pair!r}: expected KEY=VALUE with KEY a Formulation field, "
                             f"one of {sorted(names)}")
        out[key] = yaml.safe_load(value)
    return out


def main():
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--steps", type=int, default=30)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--robots", type=int, nargs="+", default=[10, 15, 20, 25])
    p.add_argument("--num-envs", type=int, nargs="+", default=[1, 16])
    p.add_argument("--continuous", choices=["on", "off", "both"], default="on",
                   help="contact check: continuous (on), end of step only (off), or both")
    p.add_argument("--option", action="append", default=[], metavar="KEY=VALUE",
                   help="a Formulation override (repeatable): time the defaults and the env "
                        "with these options, interleaved, and print their ratio")
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    options = _options(args.option)
    if options and args.continuous == "both":
        raise SystemExit("--option and --continuous both: choose one comparison")
    modes = {"on": (True,), "off": (False,), "both": (False, True)}[args.continuous]
    if options:
        w = WorldConfig(continuous_collisions=modes[0])
        variants = {"default": (w, Formulation()), "options": (w, Formulation(**options))}
        print("options: " + ", ".join(f"{k}={v!r}" for k, v in options.items()))
        print("| N | num_envs | defaults [ms/robot-step] | with the options [ms/robot-step] "
              "| speed-up |")
    elif len(modes) == 1:
        variants = {modes[0]: (WorldConfig(continuous_collisions=modes[0]), Formulation())}
        print("| N | num_envs | env step [ms/robot-step] | geometry (GSF + contacts) | rest |")
    else:
        variants = {c: (WorldConfig(continuous_collisions=c), Formulation()) for c in modes}
        print("| N | num_envs | end-of-step check [ms/robot-step] | continuous [ms/robot-step] "
              "| ratio |")
    print("| --- | --- | --- | --- | --- |")
    for n in args.robots:
        for b in args.num_envs:
            res = bench(n, b, args.steps, args.repeats, variants)
            if len(variants) == 1:
                tot, geo = next(iter(res.values()))
                print(f"| {n} | {b} | {tot:.4f} | {geo:.4f} | {tot - geo:.4f} |", flush=True)
            else:
                first, second = (res[c][0] for c in variants)
                # continuous / end-of-step (what the check costs); defaults / options (speed-up)
                ratio = first / second if options else second / first
                print(f"| {n} | {b} | {first:.4f} | {second:.4f} | {ratio:.2f} |", flush=True)


if __name__ == "__main__":
    main()
