#!/usr/bin/env python
"""The searching guard's candidate checks (``BrakeGuard._search``, one guard pass for every
candidate) against the search it replaced (one pass per rank of the candidates, cheapest first).

    python benchmarks/guard_search.py [--robots 40] [--num-envs 8] [--steps 150] [--repeats 5]

Records the guard's input at every step of an srl_mpc run with
``configs/variants/srl_mpc_guard_search_cap.yaml``'s options (validation family 1000), then
replays the recorded steps through the guard with either search and with the braking fallback
(no search, the floor), repeats interleaved. Prints the median time of all the calls and the
ratios, after checking that both searches command the same actions.
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch
from torchrl.envs.utils import step_mdp

from srl_mpc_tensordict import keys as K
from srl_mpc_tensordict.controllers import make_controller
from srl_mpc_tensordict.envs import make_env
from srl_mpc_tensordict.modules.guard import BrakeGuard

OPTIONS = dict(guard_fallback="search", detour_margin_m=0.0, static_d_safe_m=0.08)


def sequential_search(self, td, foot, s_ego, u_ego, go, brake, goal, stopped, hyps, unsafe, seen,
                      margin):
    """The baseline: the same candidates and costs, one guard pass per rank (every rejected
    robot's r-th cheapest candidate at once), until each robot has one that passes."""
    cands, cost = self.search_candidates(u_ego, go, brake)
    best = brake.clone()
    order = cost.argsort(dim=0, stable=True)
    todo, got = unsafe.clone(), torch.zeros_like(unsafe)
    for rank in range(len(cands)):
        idx = order[rank]
        c = cands.gather(0, idx[None, ..., None].expand(1, *idx.shape, 2))[0]
        todo = todo & torch.isfinite(cost.gather(0, idx[None])[0])
        if not todo.any():
            break
        ego = self._rollout(s_ego, self._braking(c, self.n_steps), goal, stopped)
        bad = self._unsafe(td, foot, ego, hyps, todo, seen, margin)
        found = todo & ~bad
        best = torch.where(found[..., None], c, best)
        got, todo = got | found, todo & bad
    return best, got


def record(robots: int, num_envs: int, steps: int) -> tuple[BrakeGuard, list]:
    """The controller's guard and its input at each step of one run."""
    ctrl = make_controller("srl_mpc", **OPTIONS)
    env = make_env("random_polygon", n_robots=robots, num_envs=num_envs, seed=1000,
                   **ctrl.env_kwargs())
    guard = next(m for m in ctrl.modules() if isinstance(m, BrakeGuard))
    inputs, original = [], guard.guard
    guard.guard = lambda td, *a, **k: (inputs.append(td.clone()), original(td, *a, **k))[1]
    td = env.reset()
    ctrl.reset()
    with torch.no_grad():
        for _ in range(steps):
            td = env.step(ctrl(td))
            if bool(td.get(("next", "done")).all()):
                break
            td = step_mdp(td, keep_other=False)
    del guard.guard
    return guard, inputs


def replay(guard: BrakeGuard, inputs: list, fallback: str, search=None) -> tuple[float, list]:
    guard.fallback = fallback
    if search is not None:
        guard._search = search.__get__(guard)
    actions, t0 = [], time.perf_counter()
    for td in inputs:
        actions.append(guard.guard(td.clone()).get(K.ACTION))
    elapsed = time.perf_counter() - t0
    guard.__dict__.pop("_search", None)
    return elapsed, actions


def main():
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--robots", type=int, default=40)
    p.add_argument("--num-envs", type=int, default=8)
    p.add_argument("--steps", type=int, default=150)
    p.add_argument("--repeats", type=int, default=5)
    args = p.parse_args()
    torch.set_num_threads(1)
    guard, inputs = record(args.robots, args.num_envs, args.steps)
    searched = guard.searched
    times = {"brake": [], "search, one pass per rank": [], "search, one pass": []}
    for _ in range(args.repeats):
        times["brake"].append(replay(guard, inputs, "brake")[0])
        t_seq, a_seq = replay(guard, inputs, "search", sequential_search)
        t_one, a_one = replay(guard, inputs, "search")
        times["search, one pass per rank"].append(t_seq)
        times["search, one pass"].append(t_one)
        if not all(torch.equal(x, y) for x, y in zip(a_seq, a_one)):
            raise SystemExit("the two searches commanded different actions")
    calls = len(inputs)
    print(f"{calls} guard calls, {args.num_envs} worlds × {args.robots} robots, "
          f"{searched} searched robots in the recorded run; median of {args.repeats}, interleaved")
    print("| guard fallback | all calls [s] | per call [ms] | × brake |")
    print("| --- | --- | --- | --- |")
    base = statistics.median(times["brake"])
    for name, ts in times.items():
        m = statistics.median(ts)
        print(f"| {name} | {m:.3f} | {1e3 * m / calls:.2f} | {m / base:.2f} |")
    print("both searches commanded the same actions at every step")


if __name__ == "__main__":
    main()
