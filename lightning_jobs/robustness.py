#!/usr/bin/env python
"""Robustness sweeps of SPEC §7: perception noise, action delay and parameter delay at N = 15.

    python lightning_jobs/robustness.py --episodes 100 --out outputs/robustness      # srl_mpc
    ci/run_robustness.sh 100 outputs/robustness --check                             # the same, 2 cores

Cells: noise σ ∈ {0, 0.02, 0.05, 0.1, 0.2} m, action delay K ∈ {0, 1, 2, 3, 5}, parameter delay
K ∈ {0, 1, 2, 3, 5} steps, each ``evaluate(controller, "random_polygon", N, episodes, seed,
perturbation=..., level=...)`` (same seeds, so the same worlds in every cell). Cells run in
``--workers`` processes of ``--threads`` torch threads each. Writes OUT/robustness.csv (SPEC §8
columns + perturbation, level), OUT/robustness.md (paper table layout), OUT/success_vs_<kind>.png
and OUT/success_vs_level.png, and logs one MLflow run (default ``sqlite:///mlflow.db`` in the
working directory; ``MLFLOW_TRACKING_URI`` or ``--tracking-uri`` override it).

Exit status: 0 ok; 1 a cell failed to run; 2 bad arguments or the controller cannot be built (e.g.
no srl_mpc checkpoint yet); 3 ``--check`` found a cell below its threshold in
``ci/robustness_thresholds.yaml``.
"""

from __future__ import annotations

import argparse
import math
import os
import shlex
import sys
import time
import traceback
from pathlib import Path

from srl_mpc_tensordict.seeds import resolve_seed

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_THRESHOLDS = ROOT / "ci" / "robustness_thresholds.yaml"
KINDS = ("noise", "action_delay", "param_delay")


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--episodes", type=int, default=100, help="episodes per cell")
    p.add_argument("--out", default="outputs/robustness", help="output directory")
    p.add_argument("--controller", default="srl_mpc", help="controller name (make_controller)")
    p.add_argument("--checkpoint", default=None,
                   help="srl_mpc policy file (default: the shipped policy)")
    p.add_argument("--robots", type=int, default=15, help="robots N")
    p.add_argument("--seed", type=resolve_seed, default=100,
                   help="scenario seed or family name (paper = 100, test = 9000)")
    p.add_argument("--scenario", default="random_polygon")
    p.add_argument("--perturbations", nargs="+", default=list(KINDS), choices=KINDS)
    p.add_argument("--workers", type=int, default=2, help="worker processes (cells in parallel)")
    p.add_argument("--threads", type=int, default=1, help="torch threads per worker")
    p.add_argument("--num-envs", type=int, default=16, help="worlds simulated in parallel per cell")
    p.add_argument("--max-steps", type=int, default=None,
                   help="episode step limit override (smoke tests only; default: the world's 500)")
    p.add_argument("--compensate-delay", action="store_true",
                   help="action delay: the MPC plans from the state its queued commands lead to "
                        "(DelayCompensatedMPC; ours, not the paper's protocol; rows are named "
                        "<controller>_comp)")
    p.add_argument("--check", action="store_true",
                   help="exit 3 if a cell's success %% is below its threshold")
    p.add_argument("--thresholds", default=str(DEFAULT_THRESHOLDS), help="threshold YAML file")
    p.add_argument("--tracking-uri", default=None)
    p.add_argument("--experiment", default="srl-mpc-robustness")
    p.add_argument("--no-mlflow", action="store_true", help="skip MLflow logging")
    args = p.parse_args(argv)
    for name in ("episodes", "robots", "workers", "threads", "num_envs"):
        if getattr(args, name) < 1:
            p.error(f"--{name.replace('_', '-')}={getattr(args, name)} must be >= 1")
    if args.max_steps is not None and args.max_steps < 1:
        p.error(f"--max-steps={args.max_steps} must be >= 1")
    return args


def _set_threads(threads: int) -> None:
    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        os.environ[var] = str(threads)
    import torch

    torch.set_num_threads(threads)


def cells(kinds=KINDS) -> list[tuple[str, float | int]]:
    """(perturbation, level) of the paper sweep, in table order."""
    from srl_mpc_tensordict.perturbations import SWEEP_LEVELS

    return [(k, lv) for k in kinds for lv in SWEEP_LEVELS[k]]


_CONTROLLERS: dict = {}  # per process: built once (the MPC layer takes a while to construct)


def _controller_kwargs(cfg: dict) -> dict:
    """make_controller keywords: the policy file for srl_mpc when one is given."""
    if cfg["controller"] == "srl_mpc" and cfg.get("checkpoint"):
        return {"checkpoint": cfg["checkpoint"]}
    return {}


def run_cell(cfg: dict, kind: str, level) -> dict:
    """One cell: the summary row of ``evaluate`` plus ``wall_s``. Runs in a worker process.

    The controller is built once per process and reused: ``evaluate`` resets it before every
    batch of episodes and ``make_perturbation`` wraps a copy, never the cached one.
    """
    _set_threads(cfg["threads"])
    import torch

    from srl_mpc_tensordict.controllers import make_controller
    from srl_mpc_tensordict.envs.scenarios import WorldConfig
    from srl_mpc_tensordict.evaluation import evaluate

    if cfg["controller"] not in _CONTROLLERS:
        _CONTROLLERS[cfg["controller"]] = make_controller(cfg["controller"],
                                                          **_controller_kwargs(cfg))

    env_kwargs = {}
    if cfg["max_steps"] is not None:
        env_kwargs["world"] = WorldConfig(max_steps=cfg["max_steps"])
    t0 = time.perf_counter()
    with torch.no_grad():
        res = evaluate(_CONTROLLERS[cfg["controller"]], scenario=cfg["scenario"], n_robots=cfg["robots"],
                       episodes=cfg["episodes"], seed=cfg["seed"],
                       num_envs=min(cfg["num_envs"], cfg["episodes"]), perturbation=kind,
                       level=level, progress=False, env_kwargs=env_kwargs,
                       compensate_delay=cfg.get("compensate_delay", False))
    return {**res.summary, "wall_s": time.perf_counter() - t0}


def _fmt_s(s: float) -> str:
    s = round(s)
    return f"{s // 3600}h{s % 3600 // 60:02d}m{s % 60:02d}s" if s >= 3600 else f"{s // 60}m{s % 60:02d}s"


def run_cells(cfg: dict, todo: list, workers: int, log=print) -> tuple[list[dict], list[str]]:
    """Run every cell (in ``workers`` processes when > 1); prints progress and an ETA.

    Returns:
        (rows in ``todo`` order, error messages of the cells that failed).
    """
    # Level 0 of every perturbation is the same unperturbed run (make_perturbation returns the
    # controller and env unchanged; tests/test_perturbations.py): it runs once, and its row is
    # copied to the other perturbations' level-0 cells.
    zero = [i for i, (_, level) in enumerate(todo) if level == 0]
    copies = {i: zero[0] for i in zero[1:]}
    full_todo, todo = todo, [c for i, c in enumerate(todo) if i not in copies]
    rows, errors = _run_unique(cfg, todo, workers, log)
    index = {todo[i]: r for i, r in rows.items()}
    out = []
    for i, (kind, level) in enumerate(full_todo):
        src = full_todo[copies.get(i, i)]
        if src in index:
            out.append({**index[src], "perturbation": kind, "level": level})
    return out, errors


def _run_unique(cfg: dict, todo: list, workers: int, log=print) -> tuple[dict, list[str]]:
    """Run the cells of ``todo``; returns ({index in todo: row} of the cells that ran, errors)."""
    rows: dict[int, dict] = {}
    errors: list[str] = []
    t0 = time.perf_counter()

    def done(i, row=None, err=None):
        kind, level = todo[i]
        n_done = len(rows) + len(errors) + 1
        elapsed = time.perf_counter() - t0
        eta = elapsed / n_done * (len(todo) - n_done)
        if err is None:
            rows[i] = row
            what = (f"S/C/T {row['success']:.0f}/{row['collision']:.0f}/{row['timeout']:.0f} % "
                    f"({row['wall_s']:.1f} s)")
        else:
            errors.append(f"{kind} level={level}: {err}")
            what = f"FAILED: {err}"
        log(f"[{n_done:>2}/{len(todo)}] {kind:<12} level={level:<5} {what}  elapsed "
            f"{_fmt_s(elapsed)}, ETA {_fmt_s(eta)}", flush=True)

    if workers <= 1:
        for i, (kind, level) in enumerate(todo):
            try:
                row = run_cell(cfg, kind, level)
            except Exception as exc:  # noqa: BLE001 - a failing cell must not lose the others
                traceback.print_exc()
                done(i, err=f"{type(exc).__name__}: {exc}")
            else:
                done(i, row)
    else:
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor, as_completed

        ctx = mp.get_context("spawn")  # no forked torch / OpenMP state in the workers
        with ProcessPoolExecutor(max_workers=workers, mp_context=ctx,
                                 initializer=_set_threads, initargs=(cfg["threads"],)) as pool:
            futures = {pool.submit(run_cell, cfg, kind, level): i
                       for i, (kind, level) in enumerate(todo)}
            for fut in as_completed(futures):
                exc = fut.exception()
                if exc is not None:
                    done(futures[fut], err=f"{type(exc).__name__}: {exc}")
                else:
                    done(futures[fut], fut.result())
    return rows, errors


def load_thresholds(path: str | Path, controller: str) -> dict:
    """{(perturbation, level): (paper %, tolerance %)} of ``controller``, and the reference
    episode count, from the YAML file (see ci/robustness_thresholds.yaml)."""
    import yaml

    data = yaml.safe_load(Path(path).read_text())
    table = (data.get("controllers") or {}).get(controller)
    if table is None:
        raise ValueError(f"thresholds file {str(path)!r} has no entry for controller={controller!r}; "
                         f"it has {sorted(data.get('controllers') or {})}")
    out = {}
    for kind, levels in table.items():
        if kind not in KINDS:
            raise ValueError(f"thresholds file {str(path)!r}: perturbation={kind!r} is unknown; "
                             f"allowed: {list(KINDS)}")
        for level, entry in levels.items():
            out[(kind, float(level))] = (float(entry["paper"]), float(entry["tolerance"]))
    return {"cells": out, "reference_episodes": int(data.get("reference_episodes", 100))}


def check_rows(rows: list[dict], thresholds: dict, episodes: int) -> list[str]:
    """Cells whose success % is below paper − tolerance.

    The tolerances hold for ``reference_episodes``; with fewer episodes each is widened by the
    growth of two binomial standard deviations, 2·100·√(p(1−p))·(1/√E − 1/√E_ref) points.
    """
    e_ref = thresholds["reference_episodes"]
    failures = []
    for r in rows:
        key = (r["perturbation"], float(r["level"]))
        if key not in thresholds["cells"]:
            continue
        paper, tol = thresholds["cells"][key]
        p = min(max(paper / 100.0, 0.05), 0.95)
        widen = max(0.0, 200.0 * math.sqrt(p * (1 - p)) * (1 / math.sqrt(episodes) - 1 / math.sqrt(e_ref)))
        floor = paper - tol - widen
        if r["success"] < floor:
            failures.append(f"{key[0]} level={r['level']}: success {r['success']:.1f} % < "
                            f"{floor:.1f} % (paper {paper:.0f} − tolerance {tol:.0f}"
                            + (f" − {widen:.1f} for {episodes} episodes" if widen else "") + ")")
    return failures


def write_outputs(rows: list[dict], out: Path, command: str, wall_s: float, args) -> list[Path]:
    from srl_mpc_tensordict.evaluation.plots import success_vs_level
    from srl_mpc_tensordict.evaluation.tables import (
        protocol_line,
        robustness_markdown,
        write_csv,
        write_manifest,
    )

    files = [write_csv(rows, out / "robustness.csv", extra=("perturbation", "level", "wall_s"))]
    md = robustness_markdown(rows, command)
    per_cell = [r["wall_s"] for r in rows]
    md += (f"\n{args.controller}, scenario {args.scenario}, N = {args.robots}, {args.episodes} "
           f"episodes per cell, seed {args.seed}"
           + (f", max_steps {args.max_steps} (smoke run)" if args.max_steps else "")
           + f". Wall time {wall_s:.0f} s with {args.workers} worker(s) × {args.threads} thread(s); "
           f"{sum(per_cell) / max(len(per_cell), 1):.1f} s per cell on average.\n"
           f"\n{protocol_line(getattr(args, 'commit', None))}\n")
    (out / "robustness.md").write_text(md)
    files.append(out / "robustness.md")
    write_manifest(out / "manifest.json", command, getattr(args, "commit", None) or "", vars(args),
                   wall_s)
    files.append(out / "manifest.json")
    if rows:
        files.append(success_vs_level(rows, out / "success_vs_level.png"))
        for kind in dict.fromkeys(r["perturbation"] for r in rows):
            sub = [r for r in rows if r["perturbation"] == kind]
            files.append(success_vs_level(sub, out / f"success_vs_{kind}.png"))
    return files


def main(argv=None) -> int:
    args = parse_args(argv)
    _set_threads(args.threads)
    from srl_mpc_tensordict.controllers import make_controller
    from srl_mpc_tensordict.evaluation.tables import current_commit

    args.commit = current_commit()  # the code that runs, not the one checked out when it ends

    argv = sys.argv[1:] if argv is None else argv
    command = "python lightning_jobs/robustness.py " + " ".join(shlex.quote(a) for a in argv)
    try:
        _CONTROLLERS[args.controller] = make_controller(args.controller,
                                                        **_controller_kwargs(vars(args)))
    except Exception as exc:  # noqa: BLE001 - any reason (no checkpoint, bad name) is reported
        hint = ""
        if args.controller == "srl_mpc":
            hint = ("\nThe srl_mpc policy checkpoint is not available (train one with "
                    "lightning_jobs/train.py), or run the sweep with --controller manual_mpc.")
        print(f"robustness: cannot build controller {args.controller!r}: {type(exc).__name__}: "
              f"{exc}{hint}", file=sys.stderr)
        return 2
    thresholds = None
    if args.check:
        try:
            thresholds = load_thresholds(args.thresholds, args.controller)
        except (OSError, ValueError, KeyError) as exc:
            print(f"robustness: --check: {exc}", file=sys.stderr)
            return 2
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    todo = cells(args.perturbations)
    workers = min(args.workers, len(todo))
    cfg = {k: getattr(args, k) for k in ("controller", "scenario", "robots", "episodes", "seed",
                                         "num_envs", "max_steps", "threads", "checkpoint",
                                         "compensate_delay")}
    runs = len(todo) - max(0, sum(1 for _, lv in todo if lv == 0) - 1)
    print(f"robustness: {args.controller}, N = {args.robots}, {len(todo)} cells × {args.episodes} "
          f"episodes ({runs} runs: level 0 is one unperturbed run), {workers} worker(s) × "
          f"{args.threads} thread(s) -> {out}", flush=True)
    run = None
    if not args.no_mlflow:
        from srl_mpc_tensordict.tracking import start_job_run

        run = start_job_run(args.experiment, f"robustness {args.controller} N={args.robots}",
                            args.tracking_uri, args)
    status = 0
    try:
        t0 = time.perf_counter()
        rows, errors = run_cells(cfg, todo, workers)
        wall_s = time.perf_counter() - t0
        files = write_outputs(rows, out, command, wall_s, args)
        failures = check_rows(rows, thresholds, args.episodes) if thresholds else []
        if run is not None:
            import mlflow

            metrics = {"wall_s": wall_s, "cells_failed": len(errors)}
            for r in rows:
                for key in ("success", "collision", "timeout", "time_mean", "speed_mean",
                            "path_mean", "ctrl_ms_mean", "wall_s"):
                    v = r.get(key)
                    if isinstance(v, (int, float)) and math.isfinite(v):
                        metrics[f"{r['perturbation']}.{r['level']}.{key}"] = float(v)
            mlflow.log_metrics(metrics)
            for f in files:
                mlflow.log_artifact(str(f))
            if args.check:
                mlflow.log_artifact(str(args.thresholds))
                mlflow.log_metric("check_failures", len(failures))
        print(f"wrote {out / 'robustness.csv'}, {out / 'robustness.md'} and plots "
              f"({_fmt_s(wall_s)})", flush=True)
        if errors:
            print("robustness: cells failed to run:\n  " + "\n  ".join(errors), file=sys.stderr)
            status = 1
        elif failures:
            print("robustness: --check failed:\n  " + "\n  ".join(failures), file=sys.stderr)
            status = 3
        elif args.check:
            print(f"robustness: --check passed ({len(rows)} cells against {args.thresholds})")
    finally:
        if run is not None:
            run.__exit__(None, None, None)
    return status


if __name__ == "__main__":
    sys.exit(main())
