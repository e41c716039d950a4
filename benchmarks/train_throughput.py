#!/usr/bin/env python
"""Training throughput (robot-frames/s) and where the time goes: MPC solve, policy network, env
(GSFs, nominal, reference, dynamics), PPO update; in-process ``Collector`` vs a 2-process
``MultiSyncCollector`` vs Ray (``--modes ray``: TorchRL's ``RayCollector``, the ``[ray]`` extra)
vs ``MultiAsyncCollector`` (``--modes multiasync``: the workers collect during the update).

    python benchmarks/train_throughput.py --batches 30 --num-envs 8

Prints a table of medians over batches (the first ``--warmup`` batches are dropped). Measure on an
otherwise idle machine; figures under load are not comparable.
"""

from __future__ import annotations

import argparse
import statistics
import time


class _Timed:
    """Wraps a tensordict module and accumulates its wall time (in the collecting process)."""

    def __init__(self, module, bucket: dict, name: str):
        self.module, self.bucket, self.name = module, bucket, name

    def __call__(self, td):
        t0 = time.perf_counter()
        out = self.module(td)
        self.bucket[self.name] = self.bucket.get(self.name, 0.0) + time.perf_counter() - t0
        return out


def run(mode: str, args) -> dict:
    import torch
    from tensordict.nn import TensorDictSequential

    from srl_mpc_tensordict.training.config import TrainConfig
    from srl_mpc_tensordict.training.ppo import PPOModule

    torch.manual_seed(0)
    off = {k: False for k in ("detour", "guard") if getattr(args, f"no_{k}")}
    if args.detour_keep_path:
        off["detour_keep_path"] = True
    if args.gsf_backend:
        off["gsf_backend"] = args.gsf_backend
    cfg = TrainConfig(num_envs=args.num_envs, collector=mode, val_every=0, threads=1,
                      frames_per_batch=args.frames_per_batch, minibatch=args.minibatch,
                      ppo_threads=args.ppo_threads, workers=args.workers, **off)
    module = PPOModule(cfg)
    bucket: dict[str, float] = {}
    if mode == "sync":
        actor, update, mpc, *guard = module.policy.pipeline.module
        timed = TensorDictSequential(actor, update, mpc, *guard)
        timed.module[0].forward = _Timed(actor.forward, bucket, "policy net")
        timed.module[2].forward = _Timed(mpc.forward, bucket, "MPC solve")
        if guard:  # Formulation.guard: the braking guard behind the MPC
            timed.module[3].forward = _Timed(guard[0].forward, bucket, "guard")
    opt = torch.optim.Adam(module.networks.parameters(), lr=cfg.lr)

    class _Opt:
        zero_grad, step = opt.zero_grad, opt.step

    module.optimizers = lambda: _Opt
    module.manual_backward = lambda loss: loss.backward()
    module.clip_gradients = lambda o, gradient_clip_val, gradient_clip_algorithm: \
        torch.nn.utils.clip_grad_norm_(module.networks.parameters(), gradient_clip_val)
    col = module.make_collector()
    rows = []
    t_last = time.perf_counter()
    for i, batch in enumerate(col):
        t_col = time.perf_counter() - t_last
        snap = dict(bucket)
        t0 = time.perf_counter()
        module.ppo_update(batch)
        if mode != "sync":  # worker processes or Ray actors
            col.update_policy_weights_()
        t_ppo = time.perf_counter() - t0
        frames = batch.get(("agents", "active")).numel()
        rows.append({"frames": frames, "collect": t_col, "ppo": t_ppo, **snap})
        bucket.clear()
        t_last = time.perf_counter()
        if i + 1 >= args.batches + args.warmup:
            break
    col.shutdown()
    rows = rows[args.warmup:]
    med = lambda k: statistics.median(r.get(k, float("nan")) for r in rows)
    total = med("collect") + med("ppo")
    # The median of per-batch rates, and all frames over all time: with multiasync a batch can
    # be waiting already when the update ends, so only the second is a fair comparison there.
    out = {"mode": mode, "fps": statistics.median(r["frames"] / (r["collect"] + r["ppo"]) for r in rows),
           "fps_all": sum(r["frames"] for r in rows) / sum(r["collect"] + r["ppo"] for r in rows),
           "collect_s": med("collect"), "ppo_s": med("ppo"), "frames": rows[0]["frames"], "total": total}
    if mode == "sync":
        out["mpc_s"], out["net_s"] = med("MPC solve"), med("policy net")
        out["guard_s"] = med("guard") if any("guard" in r for r in rows) else 0.0
        out["env_s"] = out["collect_s"] - out["mpc_s"] - out["net_s"] - out["guard_s"]
    return out


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--batches", type=int, default=20)
    p.add_argument("--warmup", type=int, default=3)
    p.add_argument("--num-envs", type=int, default=8)
    p.add_argument("--modes", nargs="+", default=["sync", "multisync"])
    p.add_argument("--frames-per-batch", type=int, default=1000,
                   help="TrainConfig.frames_per_batch (the PPO batch, from all workers)")
    p.add_argument("--minibatch", type=int, default=500, help="TrainConfig.minibatch")
    p.add_argument("--no-detour", action="store_true", help="train env without Formulation.detour")
    p.add_argument("--no-guard", action="store_true", help="pipeline without Formulation.guard")
    p.add_argument("--detour-keep-path", action="store_true",
                   help="train env with Formulation.detour_keep_path (a speed option)")
    p.add_argument("--gsf-backend", choices=["shapely", "torch"], default=None,
                   help="Formulation.gsf_backend of the train env (default: the preset's)")
    p.add_argument("--workers", type=int, default=2,
                   help="multisync worker processes (TrainConfig.workers)")
    p.add_argument("--ppo-threads", type=int, default=2,
                   help="torch threads of the PPO update (TrainConfig.ppo_threads)")
    args = p.parse_args(argv)
    import torch

    torch.set_num_threads(1)
    results = [run(m, args) for m in args.modes]
    off = [k for k in ("detour", "guard") if getattr(args, f"no_{k}")]
    print(f"\nTraining throughput, {args.num_envs} worlds × 15 robots per collector "
          f"({args.workers} multisync workers), median of "
          f"{args.batches} batches, default formulation"
          f"{' without ' + ' and '.join(off) if off else ''}"
          f"{', detour_keep_path on' if args.detour_keep_path else ''}"
          f"{f', gsf_backend {args.gsf_backend}' if args.gsf_backend else ''}\n")
    print("| collector | robot-frames/batch | frames/s | frames/s (all) | collect s | PPO s | MPC solve s | guard s | policy net s | env (GSF+step) s |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    for r in results:
        extra = (f"{r['mpc_s']:.3f} | {r['guard_s']:.3f} | {r['net_s']:.3f} | {r['env_s']:.3f}"
                 if "mpc_s" in r else "— | — | — | —")
        print(f"| {r['mode']} | {r['frames']} | {r['fps']:.0f} | {r['fps_all']:.0f} | {r['collect_s']:.3f} | "
              f"{r['ppo_s']:.3f} | {extra} |")
    by = {r["mode"]: r["fps_all"] for r in results}
    print("\n(ratios of frames/s (all))")
    for a, b in (("multisync", "sync"), ("ray", "multisync"), ("ray", "sync"),
                 ("multiasync", "multisync")):
        if a in by and b in by:
            print(f"\n{a} / {b} throughput ratio: {by[a] / by[b]:.2f}")


if __name__ == "__main__":
    main()
