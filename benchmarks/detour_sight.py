#!/usr/bin/env python
"""The detour's sight checks (``ParkedDetour._blocked``, compiled in ``guidance/sight.py``)
against the plain numpy version (one sample grid for all segments).

    python benchmarks/detour_sight.py [--robots 25] [--num-envs 16] [--steps 30] [--repeats 7]

Records every sight check of an env run (robots driving straight at 0.8 m/s, as in
``env_step.py``), then replays them through ``_blocked`` and through the plain version it
replaced (every segment sampled on one grid as long as the longest, one gather per map), repeats
interleaved. Prints the median time of all the calls and their ratio, after checking that both
give the same answers.
"""

from __future__ import annotations

import statistics
import time

import numpy as np
import torch
from _planner_run import drive_straight, parse_args

from srl_mpc_tensordict.guidance.detour import ParkedDetour


def plain_blocked(planner: ParkedDetour, clear, start, ends, thr, which=None) -> np.ndarray:
    """The sight check on one sample grid for all segments (the baseline)."""
    start = np.broadcast_to(start, ends.shape)
    seg = ends - start
    length = np.linalg.norm(seg, axis=-1)
    step = 0.5 * planner.cell
    k = np.arange(int(np.ceil(length.max(initial=0.0) / step)) + 1)
    t = np.minimum(k[None, :] * step / np.maximum(length, 1e-12)[:, None], 1.0)
    i, j = np.moveaxis(planner._cells(start[:, None, :] + t[..., None] * seg[:, None, :]), -1, 0)
    if which is None:
        c = clear[i, j]
    else:
        c = np.empty(i.shape)
        for m in np.unique(which):
            rows = np.nonzero(which == m)[0]
            c[rows] = clear[m][i[rows], j[rows]]
    floor = np.minimum(np.asarray(thr, dtype=np.float64).reshape(-1, 1),
                       np.minimum(c[:, :1], c[:, -1:]))
    return (c < floor - 0.5 * planner.cell).any(-1)


def record(n: int, b: int, steps: int) -> tuple[ParkedDetour, list]:
    calls = []
    original = ParkedDetour._blocked

    def spy(self, clear, start, ends, thr, which=None):
        calls.append((clear, np.array(start), np.array(ends), np.array(thr),
                      None if which is None else np.array(which)))
        return original(self, clear, start, ends, thr, which)

    ParkedDetour._blocked = spy
    try:
        drive_straight(n, b, steps)
    finally:
        ParkedDetour._blocked = original
    return ParkedDetour(b, n), calls


def main():
    args = parse_args(__doc__, repeats=7)
    torch.set_num_threads(1)
    planner, calls = record(args.robots, args.num_envs, args.steps)
    variants = {"plain": lambda *c: plain_blocked(planner, *c), "_blocked": planner._blocked}
    for c in calls:
        if not np.array_equal(variants["plain"](*c), variants["_blocked"](*c)):
            raise SystemExit("the two sight checks disagree")
    times = {k: [] for k in variants}
    for _ in range(args.repeats):
        for name, f in variants.items():
            t0 = time.perf_counter()
            for c in calls:
                f(*c)
            times[name].append((time.perf_counter() - t0) * 1e3)
    plain, new = (statistics.median(times[k]) for k in variants)
    segs = sum(len(c[2]) for c in calls)
    print(f"{len(calls)} sight-check calls ({segs} segments) of N = {args.robots} × "
          f"{args.num_envs} worlds, {args.steps} steps; median of {args.repeats}\n")
    print("| plain [ms] | `_blocked` [ms] | speed-up |")
    print("| --- | --- | --- |")
    print(f"| {plain:.1f} | {new:.1f} | {plain / new:.2f} |")


if __name__ == "__main__":
    main()
