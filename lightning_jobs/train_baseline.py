#!/usr/bin/env python
"""Train a learned baseline of the paper (SARL or RL-RVO) in our env (SPEC §11).

    python lightning_jobs/train_baseline.py --algo sarl                    # configs/baselines/sarl.yaml
    python lightning_jobs/train_baseline.py --algo rl_rvo                  # configs/baselines/rl_rvo.yaml
    python lightning_jobs/train_baseline.py --algo sarl --rl-episodes 400  # flags override the file
    python lightning_jobs/train_baseline.py --algo sarl --resume           # continue <out-dir>

Every field of the algorithm's config (``SARLTrainConfig`` / ``RLRVOTrainConfig``) is a flag and
a key of the YAML file (``--config``; default ``configs/baselines/<algo>.yaml``). MLflow: ``--tracking-uri`` >
``$MLFLOW_TRACKING_URI`` > ``sqlite:///mlflow.db``. Outputs under ``--out-dir`` (default
``outputs/<algo>``): ``checkpoints/last.ckpt`` (resumable: weights, optimiser, replay buffer,
counters), ``policy.pt`` (the last weights), ``best_policy.pt`` (the best validation) and
``validated/policy_roundNNNNN.pt`` (every validated one), which
``make_controller(ALGO, checkpoint=...)`` loads, and ``summary.json``. SIGTERM / SIGINT finish the
round, write the checkpoint, upload it and mark the MLflow run KILLED.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import shlex
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _algos():
    from srl_mpc_tensordict.training.rl_rvo import RLRVOTrainConfig, RLRVOTrainer
    from srl_mpc_tensordict.training.sarl import SARLTrainConfig, SARLTrainer

    return {"sarl": (SARLTrainConfig, SARLTrainer), "rl_rvo": (RLRVOTrainConfig, RLRVOTrainer)}


def _flag_type(field):
    name = str(field.type)
    if name.endswith(" | None"):  # e.g. int | None: "none" (or "null") is None
        inner = {"int": int, "float": float, "str": str}.get(name[:-len(" | None")], str)
        return lambda s: None if s.lower() in ("none", "null") else inner(s)
    t = field.type if isinstance(field.type, type) else {"int": int, "float": float,
                                                          "str": str, "bool": bool}.get(
        name, str)
    if t is bool:
        return lambda s: {"true": True, "false": False}[s.lower()]
    return t


def parse_args(argv=None):
    pre = argparse.ArgumentParser(add_help=False)
    pre.add_argument("--algo", choices=("sarl", "rl_rvo"), default="sarl")
    known, _ = pre.parse_known_args(argv)
    cfg_type, _ = _algos()[known.algo]
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--algo", choices=("sarl", "rl_rvo"), default="sarl")
    p.add_argument("--config", help="YAML file of the config's fields (default configs/baselines/<algo>.yaml)")
    p.add_argument("--resume", nargs="?", const="last", default=None,
                   help="resume from a checkpoint (default: <out-dir>/checkpoints/last.ckpt)")
    p.add_argument("--out-dir", default=None, help="outputs (default outputs/<algo>)")
    p.add_argument("--tracking-uri", default=None)
    p.add_argument("--experiment", default="srl_mpc_baselines")
    p.add_argument("--run-name", default=None)
    p.add_argument("--threads", type=int, default=1, help="torch threads (1)")
    p.add_argument("--ckpt-every", type=int, default=1, help="checkpoint every this many rounds")
    p.add_argument("--export", help="also copy the best (else last) policy file to this path")
    for f in dataclasses.fields(cfg_type):
        p.add_argument("--" + f.name.replace("_", "-"), dest=f.name, type=_flag_type(f),
                       default=None, help=f"(default {f.default!r})")
    args = p.parse_args(argv)
    return args, config_from(args, cfg_type)


def config_from(args, cfg_type):
    """The config: defaults < YAML file < flags; unknown YAML keys are refused."""
    import yaml

    path = Path(args.config) if args.config else ROOT / "configs" / "baselines" / f"{args.algo}.yaml"
    data = {}
    if args.config or path.is_file():
        if not path.is_file():
            raise FileNotFoundError(f"--config={args.config!r}: no such file")
        data = yaml.safe_load(path.read_text()) or {}
        if not isinstance(data, dict):
            raise ValueError(f"{path}: must be a mapping of {cfg_type.__name__} fields")
    names = [f.name for f in dataclasses.fields(cfg_type)]
    unknown = sorted(set(data) - set(names))
    if unknown:
        raise ValueError(f"{path}: unknown keys {unknown}; known: {names}")
    data.update({n: getattr(args, n) for n in names if getattr(args, n) is not None})
    return cfg_type(**data)


def resolve_resume(resume, out: Path):
    if resume is None:
        return None
    path = out / "checkpoints" / "last.ckpt" if resume == "last" else Path(resume)
    if not path.is_file():
        raise FileNotFoundError(f"--resume={resume!r}: checkpoint {str(path)!r} does not exist")
    return path


def main(argv=None):
    args, cfg = parse_args(argv)
    out = Path(args.out_dir or f"outputs/{args.algo}")
    ckpt_path = resolve_resume(args.resume, out)
    os.environ.setdefault("OMP_NUM_THREADS", str(args.threads))
    import logging
    import warnings

    import torch

    torch.set_num_threads(args.threads)
    warnings.filterwarnings("ignore", message=".*wasn't part of the annotations")
    warnings.filterwarnings("ignore", message=".*configure_optimizers.*")
    warnings.filterwarnings("ignore", message=".*isinstance\\(treespec, LeafSpec\\)")
    warnings.filterwarnings("ignore", message="Updated already initialized")
    import lightning.pytorch as pl

    logging.getLogger("lightning.pytorch.utilities.rank_zero").addFilter(
        lambda record: "litlogger" not in record.getMessage())
    logging.getLogger("torchrl").setLevel(logging.WARNING)
    from lightning.pytorch.loggers import MLFlowLogger

    from srl_mpc_tensordict.evaluation import evaluate
    from srl_mpc_tensordict.evaluation.tables import results_markdown
    from srl_mpc_tensordict.tracking import artifact_root, get_experiment_id, tracking_uri
    from srl_mpc_tensordict.training.rounds import RoundModule, read_round_checkpoint
    from srl_mpc_tensordict.training.stopping import GracefulStop

    pl.seed_everything(cfg.seed, workers=True, verbose=False)
    _, core_type = _algos()[args.algo]
    core = core_type(cfg)
    uri = tracking_uri(args.tracking_uri)
    get_experiment_id(args.experiment, uri)
    run_id = read_round_checkpoint(ckpt_path).get("mlflow_run_id") if ckpt_path else None
    name = args.run_name or (f"{args.algo}_{cfg.scenario}_N{cfg.n_robots}_"
                             f"{time.strftime('%Y%m%d-%H%M%S')}")
    logger = MLFlowLogger(experiment_name=args.experiment, run_name=name, tracking_uri=uri,
                          artifact_location=artifact_root(uri), run_id=run_id, log_model=False)
    client, rid = logger.experiment, logger.run_id
    command = "python lightning_jobs/train_baseline.py " + " ".join(
        shlex.quote(a) for a in (argv if argv is not None else sys.argv[1:]))
    if ckpt_path is None:
        logger.log_hyperparams({"algo": args.algo, **cfg.to_dict()})
        client.set_tag(rid, "command", command)
        client.log_dict(rid, cfg.to_dict(), "config.yaml")
    else:
        client.set_tag(rid, f"resume.{int(time.time())}", command)
        print(f"resuming from {ckpt_path} (MLflow run {run_id})")
    (out / "checkpoints").mkdir(parents=True, exist_ok=True)

    def export(path: Path) -> Path:
        state = core.export()
        state["summary"] = {"rounds": core.rounds_done, "wall_time_s": round(module.wall_s, 1),
                            "validation": module.last_val, "mlflow_run_id": rid,
                            "command": command}
        path.parent.mkdir(parents=True, exist_ok=True)
        torch.save(state, path)
        return path

    def validate(mod):
        res = evaluate(core.controller(), scenario=cfg.scenario, n_robots=cfg.val_robots,
                       episodes=cfg.val_episodes, seed=cfg.val_seed,
                       num_envs=min(cfg.val_episodes, 16), progress=False)
        s = res.summary
        val = {f"val/{k}": float(s[k]) for k in ("success", "collision", "timeout")}
        client.log_text(rid, results_markdown([s]), f"validation/round_{core.rounds_done:05d}.md")
        print(f"\n[val @ round {core.rounds_done}] success/collision/timeout = "
              f"{s['success']:.0f}/{s['collision']:.0f}/{s['timeout']:.0f} % "
              f"(N={cfg.val_robots}, {cfg.val_episodes} episodes, seed {cfg.val_seed})",
              flush=True)
        mod.last_val = val  # the exported files carry this validation
        # Every validated policy is kept, so candidates can be re-evaluated on more episodes.
        validated = export(out / "validated" / f"policy_round{core.rounds_done:05d}.pt")
        client.log_artifact(rid, str(validated), "policy/validated")
        if s["success"] >= mod.best_val_success:
            mod.best_val_success = float(s["success"])
            client.log_artifact(rid, str(export(out / "best_policy.pt")), "policy")
        return val

    def checkpoint(mod):
        trainer.save_checkpoint(out / "checkpoints" / "last.ckpt", weights_only=False)

    module = RoundModule(core, args.algo.upper().replace("_", "-"), validate=validate,
                         val_every=cfg.val_every, ckpt_every=args.ckpt_every,
                         checkpoint=checkpoint)
    module.mlflow_run_id = rid
    trainer = pl.Trainer(accelerator="cpu", devices=1, max_epochs=-1, logger=logger,
                         enable_progress_bar=False, enable_model_summary=False,
                         enable_checkpointing=False, log_every_n_steps=1,
                         num_sanity_val_steps=0, limit_val_batches=0)
    trainer._signal_connector.register_signal_handlers = lambda: None  # GracefulStop's (train.py)
    _, total, unit = core.progress()
    print(f"{args.algo}: {total:,} {unit} in {cfg.total_rounds} rounds of {cfg.num_envs} worlds "
          f"× {cfg.n_robots} robots; MLflow {uri} run {rid}", flush=True)
    with GracefulStop("finishing the current round, then checkpoint and stop") as stop:
        module.stop = stop
        trainer.fit(module, ckpt_path=str(ckpt_path) if ckpt_path else None)
    module.mlflow_run_id = rid
    checkpoint(module)
    stopped = module.stopped_by or stop.requested
    final = export(out / "policy.pt")
    for path, where in ((final, "policy"), (out / "checkpoints" / "last.ckpt", "checkpoints")):
        client.log_artifact(rid, str(path), where)
    summary = {"algo": args.algo, "rounds": core.rounds_done, "progress": core.progress()[:2],
               "wall_time_s": round(module.wall_s, 1), "best_val_success": module.best_val_success,
               "validation": module.last_val, "mlflow_run_id": rid, "stopped_by": stopped}
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    client.log_artifact(rid, str(out / "summary.json"))
    if args.export:
        from srl_mpc_tensordict.training.artifacts import copy_export

        copy_export(args.export, out, final)
    if stopped:
        print(f"{stopped}: stopped after round {core.rounds_done}; continue with --resume",
              file=sys.stderr)
        client.set_terminated(rid, status="KILLED")
    print(json.dumps(summary, indent=2))
    return summary


if __name__ == "__main__":
    try:
        main()
    except (ValueError, FileNotFoundError, TypeError) as err:
        sys.exit(f"train_baseline.py: error: {err}")
    except KeyboardInterrupt as err:
        print(f"train_baseline.py: stopped at once ({err or 'interrupt'}); the last checkpoint "
              "is in <out-dir>/checkpoints, continue with --resume", file=sys.stderr)
        sys.exit(130)
