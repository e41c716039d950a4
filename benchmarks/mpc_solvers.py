"""Per-problem solve time of every SRLMPCModule backend, and of QP size choices.

Prints, for batch sizes 1, 25, 250, 400, the median (over ``--repeats``) forward and forward+backward
time per problem [ms] of every backend, with the ratio to diffcp + SCS measured in the same run; then
the same for the QP size variants (QR-reduced 10×10 cost factor vs the full 25×10 one, and the
uncondensed problem with states as variables). Instances are robot states from real
``random_polygon`` rollouts. Run: ``python benchmarks/mpc_solvers.py --threads 2``.
"""

from __future__ import annotations

import argparse
import statistics
import time
import warnings

import torch
from tensordict import TensorDict

from srl_mpc_tensordict import keys
from srl_mpc_tensordict.config import Formulation
from srl_mpc_tensordict.envs import make_env
from srl_mpc_tensordict.modules.mpc import SOLVERS, SRLMPCModule

BATCHES = (1, 25, 250, 400)


def instances(n: int) -> TensorDict:
    """n robot states (float64) from rollouts of 8 × 50 robots driven by the default MPC."""
    env = make_env("random_polygon", n_robots=50, num_envs=8, seed=0)
    with torch.no_grad():
        ro = env.rollout(6, SRLMPCModule(), break_when_any_done=False)
    flat = ro.get("agents").reshape(-1)
    in_keys = SRLMPCModule().in_keys
    td = TensorDict({k: flat.get(k[1:])[:n] for k in in_keys}, batch_size=[])
    return td.apply(lambda t: t.double() if t.is_floating_point() else t)


def time_module(mod: SRLMPCModule, td: TensorDict, batch: int, repeats: int) -> tuple[float, float]:
    """Median per-problem ms of forward and forward+backward (grad w.r.t. mpc_params)."""
    sub = td[:batch] if td.batch_size else None
    sub = TensorDict({k: td.get(k)[:batch] for k in td.keys(True, True)}, batch_size=[])
    fwd, bwd = [], []
    for _ in range(repeats):
        t = sub.clone()
        t0 = time.perf_counter()
        with torch.no_grad():
            mod(t)
        fwd.append(time.perf_counter() - t0)
        t = sub.clone()
        p = t.get(keys.MPC_PARAMS).clone().requires_grad_(True)
        t.set(keys.MPC_PARAMS, p)
        t0 = time.perf_counter()
        out = mod(t)
        (out.get(keys.ACTION).sum() + out.get(keys.PLAN_STATES).sum()).backward()
        bwd.append(time.perf_counter() - t0)
    return (1e3 * statistics.median(fwd) / batch, 1e3 * statistics.median(bwd) / batch)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=2, help="torch threads (default 2 cores)")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--batches", type=int, nargs="+", default=list(BATCHES))
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    warnings.simplefilter("ignore")
    f = Formulation()
    td = instances(max(args.batches))
    layer = {"rollout_solver": "layer"}  # the named backend solves the no-grad calls too
    variants = {name: SRLMPCModule(f, solver=name, **layer) for name in SOLVERS}
    # DAQP solves the no-grad calls (fwd); the fwd+bwd column is the default layer's (moreau).
    variants["daqp (fwd; bwd = moreau)"] = SRLMPCModule(f, rollout_solver="daqp")
    variants["scs (mode=dense)"] = SRLMPCModule(f, solver="scs", solver_args={"mode": "dense"},
                                                **layer)
    variants["clarabel (mode=dense)"] = SRLMPCModule(f, solver="clarabel",
                                                     solver_args={"mode": "dense"}, **layer)
    for name in SOLVERS:
        variants[f"{name} (full 25x10 cost)"] = SRLMPCModule(f, solver=name, cost_factor="full",
                                                             **layer)
    for mod in variants.values():  # warm-up: first calls set up solver structures
        time_module(mod, td, 2, 1)
    print(f"torch threads = {torch.get_num_threads()}, repeats = {args.repeats}, per-problem ms "
          "(median), ratio = time / diffcp+SCS time in this run")
    print(f"{'variant':32s} {'batch':>5s} {'fwd ms':>9s} {'fwd+bwd ms':>11s} {'fwd ratio':>9s} "
          f"{'f+b ratio':>9s}")
    for batch in args.batches:
        base = None
        for name, mod in variants.items():
            fw, fb = time_module(mod, td, batch, args.repeats)
            if name == "scs":
                base = (fw, fb)
            print(f"{name:32s} {batch:5d} {fw:9.3f} {fb:11.3f} {fw / base[0]:9.2f} "
                  f"{fb / base[1]:9.2f}")
        print()


if __name__ == "__main__":
    main()
