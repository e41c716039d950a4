#!/usr/bin/env python
"""Train the SRL-MPC parameter policy with PPO (TorchRL collectors + loss, Lightning, MLflow).

    python lightning_jobs/train.py                                  # the paper's settings (10⁷ frames)
    python lightning_jobs/train.py --frames 200000 --val-every 50   # a short run
    python lightning_jobs/train.py --config my.yaml --num-envs 16   # YAML fields, flags override
    python lightning_jobs/train.py --resume                         # continue outputs/train (same MLflow run)

Every TrainConfig field is a flag (see below). MLflow: ``--tracking-uri`` > ``$MLFLOW_TRACKING_URI`` >
``sqlite:///mlflow.db`` in the working directory. Outputs under ``--out-dir``: ``checkpoints/``
(Lightning, resumable), ``policy.pt`` / ``best_policy.pt`` (the deployable policy files that
``make_controller("srl_mpc", checkpoint=...)`` loads), ``validated/policy_batchNNNNNN.pt`` (every
validated policy), ``artifacts/`` (GIF, reactive-pair plot).
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import sys
import time
from pathlib import Path


def parse_args(argv=None):
    from srl_mpc_tensordict.training.config import build_parser, config_from_args

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", help="YAML file of TrainConfig fields, in sections (ppo, collector, "
                                    "task, reward, formulation, run) as configs/*.yaml, or flat")
    p.add_argument("--resume", nargs="?", const="last", default=None,
                   help="resume from a Lightning checkpoint (default: <out-dir>/checkpoints/last.ckpt)")
    p.add_argument("--export", help="also copy the best (else final) policy file to this path")
    build_parser(p)
    args = p.parse_args(argv)
    return args, config_from_args(args, args.config)


def resolve_resume(resume: str | None, out_dir: Path) -> Path | None:
    if resume is None:
        return None
    path = out_dir / "checkpoints" / "last.ckpt" if resume == "last" else Path(resume)
    if not path.is_file():
        raise FileNotFoundError(f"--resume={resume!r}: checkpoint {str(path)!r} does not exist "
                                f"(train first, or pass the path of a .ckpt file)")
    return path


def main(argv=None):
    args, cfg = parse_args(argv)
    out = Path(cfg.out_dir)
    ckpt_path = resolve_resume(args.resume, out)  # fail fast, before the heavy imports
    os.environ.setdefault("OMP_NUM_THREADS", str(cfg.threads))
    import warnings

    import torch

    torch.set_num_threads(cfg.threads)
    # We checkpoint after each PPO update on purpose (resume continues from the updated weights).
    warnings.filterwarnings("ignore", message="Using ModelCheckpoint with manual optimization")
    warnings.filterwarnings("ignore", message=".*isinstance\\(treespec, LeafSpec\\)")
    import logging

    import lightning.pytorch as pl

    # Lightning advertises a cloud logger on every run; this job logs to MLflow.
    logging.getLogger("lightning.pytorch.utilities.rank_zero").addFilter(
        lambda record: "litlogger" not in record.getMessage())
    from lightning.pytorch.callbacks import ModelCheckpoint
    from lightning.pytorch.loggers import MLFlowLogger

    from srl_mpc_tensordict.evaluation.tables import results_markdown
    from srl_mpc_tensordict.policy import save_policy_checkpoint
    from srl_mpc_tensordict.tracking import artifact_root, get_experiment_id, tracking_uri
    from srl_mpc_tensordict.training.artifacts import pooled_summary, validate
    from srl_mpc_tensordict.training.ppo import PPOModule
    from srl_mpc_tensordict.training.stopping import GracefulStop

    (out / "artifacts").mkdir(parents=True, exist_ok=True)
    pl.seed_everything(cfg.seed, workers=True, verbose=False)
    module = PPOModule(cfg)

    uri = tracking_uri(cfg.tracking_uri)
    get_experiment_id(cfg.experiment, uri)
    run_id = None
    if ckpt_path is not None:
        state = torch.load(ckpt_path, map_location="cpu", weights_only=False).get("srl_mpc", {})
        run_id = state.get("mlflow_run_id")
        print(f"resuming from {ckpt_path} (frames {state.get('frames_done', 0):,}, "
              f"MLflow run {run_id})")
    logger = MLFlowLogger(experiment_name=cfg.experiment, run_name=cfg.run_name or default_run_name(cfg),
                          tracking_uri=uri, artifact_location=artifact_root(uri), run_id=run_id,
                          log_model=False)
    module.mlflow_run_id = logger.run_id
    client, rid = logger.experiment, logger.run_id
    command = "python lightning_jobs/train.py " + " ".join(shlex.quote(a) for a in (argv or sys.argv[1:]))
    if ckpt_path is None:
        logger.log_hyperparams({**cfg.to_dict(), **{f"formulation.{k}": v for k, v in
                                                     vars(module.formulation).items()}})
        client.set_tag(rid, "command", command)
        client.log_dict(rid, cfg.to_nested(), "config.yaml")  # the run's config, as a config file
    else:
        client.set_tag(rid, f"resume.{int(time.time())}", command)  # what the resume changed

    last_val: dict = {}

    def export(path: Path) -> Path:
        summary = {"frames": module.frames_done, "batches": module.batches_done,
                   "wall_time_s": round(module.wall_s, 1), "validation": last_val,
                   "best_val_success": module.best_val_success, "mlflow_run_id": rid,
                   "command": command}
        return save_policy_checkpoint(path, module.networks, module.formulation, module.limits,
                                      module.param_space, summary=summary, config=cfg.to_dict())

    def on_validate(mod, record: bool = False):
        results = validate(mod, record=record)
        s = pooled_summary(results)  # one cell: that cell's own figures
        last_val.clear()
        last_val.update({k: s[k] for k in ("success", "collision", "timeout", "speed_mean",
                                           "time_mean", "episodes", "seed", "robots")})
        metrics = {f"val/{k}": float(s[k]) for k in ("success", "collision", "timeout",
                                                      "speed_mean", "time_mean")}
        if len(results) > 1:  # each cell on its own as well, e.g. val/traffic_N15/success
            for r in results:
                cell = f"val/{r.summary['scenario']}_N{r.summary['robots']}"
                metrics.update({f"{cell}/{k}": float(r.summary[k])
                                for k in ("success", "collision", "timeout")})
            last_val["cells"] = [{k: r.summary[k] for k in ("scenario", "robots", "episodes",
                                                            "success", "collision", "timeout")}
                                 for r in results]
        logger.log_metrics(metrics, step=mod.batches_done)
        client.log_text(rid, results_markdown([r.summary for r in results]),
                        f"validation/batch_{mod.batches_done:06d}.md")
        cells = ", ".join(f"{r.summary['scenario']} N={r.summary['robots']}: "
                          f"{r.summary['success']:.0f}/{r.summary['collision']:.0f}/"
                          f"{r.summary['timeout']:.0f}" for r in results)
        print(f"\n[val @ {mod.frames_done:,} frames] success/collision/timeout = "
              f"{s['success']:.0f}/{s['collision']:.0f}/{s['timeout']:.0f} % "
              f"({cells}; {s['episodes']} episodes, seed {cfg.val_seed})")
        # Every validated policy is kept (≈ 55 kB each), so candidates can be re-evaluated later
        # on more episodes instead of trusting one noisy validation.
        validated = export(out / "validated" / f"policy_batch{mod.batches_done:06d}.pt")
        client.log_artifact(rid, str(validated), "policy/validated")
        if s["success"] >= mod.best_val_success:
            mod.best_val_success = float(s["success"])
            client.log_artifact(rid, str(export(out / "best_policy.pt")), "policy")
        return results[0]

    module.val_callback = on_validate
    steps_per_batch = cfg.epochs * module.n_minibatches  # optimizer steps (Lightning global_step)
    checkpoint = ModelCheckpoint(dirpath=out / "checkpoints", filename="batch{step}",
                                 every_n_train_steps=cfg.ckpt_every * steps_per_batch,
                                 save_last=True, save_top_k=1)
    trainer = pl.Trainer(
        accelerator="cpu", devices=1, max_epochs=-1,
        max_steps=cfg.total_batches * steps_per_batch, logger=logger, callbacks=[checkpoint],
        enable_progress_bar=False, enable_model_summary=False, log_every_n_steps=1,
        num_sanity_val_steps=0, limit_val_batches=0,
    )
    # SIGTERM / SIGINT belong to GracefulStop (finish the batch, checkpoint, upload, KILLED).
    # Lightning's own SIGTERM handler would raise SIGTERMException at the end of the batch
    # instead, skipping all of that; Lightning has no public switch for it, hence the override.
    trainer._signal_connector.register_signal_handlers = lambda: None
    workers = (f", from one of {cfg.workers} workers" if cfg.collector == "multiasync"
               else f" × {cfg.workers} workers" if cfg.remote_workers else "")
    if cfg.mix.strip():
        stages = ", ".join(f"{k} batches of {name} N = {n} ({cfg.num_envs} worlds × "
                           f"{cfg.steps_for(n)} steps{workers})" for name, n, k in cfg.stages())
        print(f"PPO: {cfg.frames:,} robot-frames = {cfg.total_batches} batches, the curriculum "
              f"{stages} in turn; MLflow {uri} run {rid}")
    else:
        print(f"PPO: {cfg.frames:,} robot-frames = {cfg.total_batches} batches of "
              f"{cfg.robot_frames_per_batch} ({cfg.num_envs} worlds × {cfg.n_robots} robots × "
              f"{cfg.steps_per_batch} steps{workers}); MLflow {uri} run {rid}")
    with GracefulStop() as stop:
        module.stop = stop
        try:
            trainer.fit(module, ckpt_path=str(ckpt_path) if ckpt_path else None)
        except SystemExit:  # Lightning's exit on a second signal (a KeyboardInterrupt in fit)
            if stop.requested:
                client.set_terminated(rid, status="KILLED")
            raise
        trainer.save_checkpoint(out / "checkpoints" / "last.ckpt", weights_only=False)
        stopped = module.stopped_by or stop.requested
        if stopped:
            print(f"{stopped}: stopped after {module.batches_done} batches "
                  f"({module.frames_done:,} frames); checkpoint {out / 'checkpoints' / 'last.ckpt'}"
                  f"; continue with --resume", file=sys.stderr)

        # Final validation (with a recorded episode for the GIF; skipped on a stop request),
        # exports and artifacts.
        res = on_validate(module, record=True) if cfg.val_every and not stopped else None
        _finish(args, cfg, out, module, client, rid, res, export, last_val, stopped)
    if stopped:
        client.set_terminated(rid, status="KILLED")
    return module.summary


def default_run_name(cfg) -> str:
    """``ppo_<scenario>_N<robots>_<start time>`` (``ppo_mix_<start time>`` with a ``mix``): tells
    runs apart in the MLflow run list."""
    what = "mix" if cfg.mix.strip() else f"{cfg.scenario}_N{cfg.n_robots}"
    return f"ppo_{what}_{time.strftime('%Y%m%d-%H%M%S')}"


def _finish(args, cfg, out, module, client, rid, res, export, last_val, stopped):
    from srl_mpc_tensordict.render import save_gif
    from srl_mpc_tensordict.training.artifacts import (
        deploy_controller,
        plot_reactive_pair,
        reactive_pair_trace,
    )

    if res is not None and res.frames:
        gif = save_gif(next(iter(res.frames.values())), out / "artifacts" / "validation.gif", every=2)
        client.log_artifact(rid, str(gif), "media")
    final = export(out / "policy.pt")
    module.networks.eval()
    trace = reactive_pair_trace(deploy_controller(module))
    plot = plot_reactive_pair(trace, out / "artifacts" / "reactive_pair_parameters.png")
    for path, where in ((final, "policy"), (out / "best_policy.pt", "policy"), (plot, "media"),
                        (out / "checkpoints" / "last.ckpt", "checkpoints")):
        if Path(path).is_file():
            client.log_artifact(rid, str(path), where)
    summary = {"frames": module.frames_done, "wall_time_s": round(module.wall_s, 1),
               "fps": module.frames_done / max(module.wall_s, 1e-9), "validation": last_val,
               "best_val_success": module.best_val_success, "mlflow_run_id": rid,
               "stopped_by": stopped}
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    client.log_artifact(rid, str(out / "summary.json"))
    if args.export:
        from srl_mpc_tensordict.training.artifacts import copy_export

        copy_export(args.export, out, final)
    print(json.dumps(summary, indent=2))
    module.summary = summary


if __name__ == "__main__":
    try:
        main()
    except (ValueError, FileNotFoundError) as err:  # configuration errors: one clear line
        sys.exit(f"train.py: error: {err}")
    except KeyboardInterrupt as err:  # a second SIGINT / SIGTERM outside the fit: stop at once
        print(f"train.py: stopped at once ({err or 'interrupt'}); the last checkpoint is in "
              "<out-dir>/checkpoints, continue with --resume", file=sys.stderr)
        sys.exit(130)
