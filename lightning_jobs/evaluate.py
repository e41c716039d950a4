#!/usr/bin/env python
"""Evaluate controllers over a density sweep and write results.csv / results.md / plots / GIFs.

    python lightning_jobs/evaluate.py --controllers manual_mpc rule_mpc dist_mpc \
        --scenario random_polygon --robots 10 15 20 25 --episodes 100 --seed test --out results/main/test_9000

    python lightning_jobs/evaluate.py --config experiments/main_test.yaml   # a committed table

``--config FILE``: a YAML file of these options (keys as the flags' names with ``_``, e.g.
``num_envs: 8``); unknown keys are refused, and flags given on the command line override it.
The committed tables are made from the files under ``experiments/``.

Every cell is logged to MLflow (default ``sqlite:///mlflow.db`` in the working directory,
``MLFLOW_TRACKING_URI`` or ``--tracking-uri`` override it). OUT gets ``results.csv``,
``results.md``, ``episodes.csv`` (each episode's outcome and cause, for paired comparisons:
``lightning_jobs/compare.py``), the plots and ``manifest.json`` (the command, commit, options,
machine, date and wall time that made them).
"""

from __future__ import annotations

import argparse
import shlex
import sys
import time
from pathlib import Path

import torch

from srl_mpc_tensordict.seeds import resolve_seed


def _apply_config(p: argparse.ArgumentParser, argv) -> None:
    """Defaults from ``--config FILE`` (YAML), checked against the parser's options."""
    pre = argparse.ArgumentParser(add_help=False)
    pre.add_argument("--config")
    known, _ = pre.parse_known_args(argv)
    if not known.config:
        return
    import yaml

    path = Path(known.config)
    if not path.is_file():
        raise SystemExit(f"evaluate.py: --config {path}: no such file")
    cfg = yaml.safe_load(path.read_text()) or {}
    dests = {a.dest for a in p._actions} - {"help", "config"}
    unknown = sorted(set(cfg) - dests)
    if unknown:
        raise SystemExit(f"evaluate.py: --config {path}: unknown keys {unknown}; known: "
                         f"{sorted(dests)}")
    if "seed" in cfg:
        cfg["seed"] = resolve_seed(cfg["seed"])
    p.set_defaults(**cfg)


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--controllers", nargs="+", default=["manual_mpc"],
                   help="controller names (make_controller) or controller files (YAML, "
                        "controller_from_file; the cells are named after the file)")
    p.add_argument("--scenario", default="random_polygon", help="scenario name or YAML world file")
    p.add_argument("--robots", nargs="+", type=int, default=[15], help="robot counts N")
    p.add_argument("--episodes", type=int, default=100)
    p.add_argument("--seed", type=resolve_seed, default=100,
                   help="scenario seed, or a family name: paper (100), test (9000), validation "
                        "(1000), validation2 (2000) (srl_mpc_tensordict.seeds)")
    p.add_argument("--num-envs", type=int, default=16, help="worlds simulated in parallel")
    p.add_argument("--formulation", default="default", choices=["default", "literal"],
                   help="MPC formulation preset for the MPC controllers")
    p.add_argument("--perturbation", choices=["noise", "action_delay", "param_delay"])
    p.add_argument("--level", type=float, help="perturbation level (σ in m, or K in steps)")
    p.add_argument("--gifs", type=int, default=1, help="GIFs per cell (first episodes); 0 = none")
    p.add_argument("--threads", type=int, default=2, help="torch threads (per worker)")
    p.add_argument("--workers", type=int, default=1,
                   help="processes the cells are split across (2 = both cores; use --threads 1)")
    p.add_argument("--checkpoint", help="policy file for srl_mpc (default: the shipped policy)")
    p.add_argument("--srl-formulation", default="trained", choices=["trained", "current"],
                   help="srl_mpc's MPC formulation: the one stored in its checkpoint, or the "
                        "current Formulation() defaults")
    for flag, what in (("--w-p", "w_p"), ("--w-u", "w_u"), ("--d-safe", "d_safe [m]")):
        p.add_argument(flag, type=float, default=None,
                       help=f"fixed {what} for manual_mpc / dist_mpc (rule_mpc: its base setting)")
    p.add_argument("--no-detour", action="store_true",
                   help="MPC controllers without the detour round parked robots "
                        "(Formulation.detour = False; cells are named e.g. manual_mpc_nodetour)")
    p.add_argument("--no-guard", action="store_true",
                   help="MPC controllers without the braking guard behind the MPC "
                        "(Formulation.guard = False; cells are named e.g. manual_mpc_noguard)")
    p.add_argument("--no-static-cap", action="store_true",
                   help="MPC controllers without the smaller d_safe against parked robots near "
                        "the goal (Formulation.static_d_safe_m = None; cells are named e.g. "
                        "manual_mpc_nostaticcap)")
    p.add_argument("--label", default=None,
                   help="controller column suffix for runs with --w-p/--w-u/--d-safe, e.g. '_wp1' "
                        "writes manual_mpc_wp1 (default: the λ given, e.g. manual_mpc_wp1); "
                        "--resume matches cells by this name, so keep one label per λ")
    p.add_argument("--replicate", type=int, default=0,
                   help="WorldConfig.replicate: 0 = the worlds as drawn; R > 0 moves every start "
                        "by about 1e-6 m (the same worlds up to rounding), cells named e.g. "
                        "srl_mpc_r1: compare.py against R = 0 counts the outcomes rounding decides")
    p.add_argument("--out", default="outputs/eval", help="output directory")
    p.add_argument("--tracking-uri", default=None)
    p.add_argument("--experiment", default="srl-mpc-evaluate")
    p.add_argument("--no-mlflow", action="store_true", help="skip MLflow logging")
    p.add_argument("--resume", action="store_true",
                   help="keep the cells already in OUT/results.csv (same controller, scenario, N, "
                        "episodes, seed, perturbation level) and run only the missing ones; the "
                        "CSV must come from the same settings (checkpoint, formulation)")
    p.add_argument("--config", help="YAML file of these options (flags override it)")
    _apply_config(p, argv)
    return p.parse_args(argv)


# --no-<feature> flags: the Formulation field each switches off, and the cell-name suffix.
# --no-<feature> flag → (Formulation field, cell-name suffix, the field's "off" value).
FEATURES_OFF = {"no_detour": ("detour", "_nodetour", False), "no_guard": ("guard", "_noguard", False),
                "no_static_cap": ("static_d_safe_m", "_nostaticcap", None)}


def fixed_params(args: dict) -> dict:
    """The ``--w-p/--w-u/--d-safe`` overrides given, as ``make_controller`` keywords."""
    return {k: args[k] for k in ("w_p", "w_u", "d_safe") if args.get(k) is not None}


def is_controller_file(entry: str) -> bool:
    """Whether a ``--controllers`` entry is a controller file (``controller_from_file``)."""
    return entry.endswith((".yaml", ".yml"))


def base_name(entry: str) -> str:
    """The registry name behind a ``--controllers`` entry: the entry itself, or a controller
    file's ``controller:`` key (refused with a clear error when the file has none)."""
    if not is_controller_file(entry):
        return entry
    from srl_mpc_tensordict.controllers import read_controller_file

    try:
        cfg = read_controller_file(entry)
    except (FileNotFoundError, ValueError) as err:
        raise SystemExit(f"evaluate.py: {err}") from None
    return str(cfg["controller"])


def label(args: dict, name: str) -> str:
    """The controller column of a cell: ``name`` (a controller file: its file name without
    ``.yaml``) plus ``--label`` (or the λ overrides given), plus ``_nodetour`` / ``_noguard`` /
    ``_nostaticcap`` for an MPC controller run with ``--no-detour`` / ``--no-guard`` /
    ``--no-static-cap``."""
    from srl_mpc_tensordict.controllers import MPC_CONTROLLERS

    base = base_name(name)
    if is_controller_file(name):
        name = Path(name).stem
    if base in MPC_CONTROLLERS:
        name += "".join(suffix for flag, (_, suffix, _) in FEATURES_OFF.items() if args.get(flag))
    rep = f"_r{args['replicate']}" if args.get("replicate") else ""
    lam = fixed_params(args)
    if not lam:
        return name + rep
    if args.get("label"):
        return name + args["label"] + rep
    # MLflow metric names and file names allow letters, digits, "_", "-", "." and "/" only.
    return name + "".join(f"_{k.replace('_', '')}{v:g}" for k, v in lam.items()) + rep


def _die_with_parent(poll_s: float = 2.0) -> None:
    """Pool worker initializer: exit when the job that started the worker is gone (killed by
    SIGTERM or SIGKILL, its pool cannot shut the workers down), so no cell runs on for nobody."""
    import multiprocessing as mp
    import os
    import threading

    parent = mp.parent_process()

    def watch():
        while parent is not None and parent.is_alive():
            time.sleep(poll_s)
        os._exit(143)

    threading.Thread(target=watch, daemon=True).start()


def run_cell(args: dict, name: str, n: int):
    """Evaluate one (controller, N) cell; returns (summary, GIF paths, episode rows). Runs in a
    worker too."""
    torch.set_num_threads(args["threads"])
    from srl_mpc_tensordict.controllers import MPC_CONTROLLERS, controller_from_file
    from srl_mpc_tensordict.evaluation import evaluate
    from srl_mpc_tensordict.render import save_gif

    entry, name = name, base_name(name)
    kw = {}
    if name in MPC_CONTROLLERS and args["formulation"] != "default":
        kw["formulation"] = args["formulation"]
    if name == "srl_mpc" and args.get("srl_formulation") == "current" and "formulation" not in kw:
        kw["formulation"] = "default"
    if name == "srl_mpc" and args.get("checkpoint"):
        kw["checkpoint"] = args["checkpoint"]
    kw.update(fixed_params(args))
    if name in MPC_CONTROLLERS:
        kw.update({field: off for flag, (field, _, off) in FEATURES_OFF.items() if args.get(flag)})
    t0 = time.time()
    # A controller file is built here, with the flags' options over its own.
    controller, kw = (controller_from_file(entry, **kw), {}) if entry != name else (name, kw)
    res = evaluate(controller, scenario=args["scenario"], n_robots=n, episodes=args["episodes"],
                   seed=args["seed"], num_envs=min(args["num_envs"], args["episodes"]),
                   perturbation=args["perturbation"], level=args["level"],
                   record=list(range(args["gifs"])), progress=args["workers"] == 1,
                   replicate=args.get("replicate", 0), **kw)
    s = res.summary
    has_lambda = name in MPC_CONTROLLERS  # (the env carries a λ for every controller)
    name = s["controller"] = label(args, entry)
    from srl_mpc_tensordict.evaluation.paired import episode_rows

    episodes = episode_rows(name, s, res.episodes)
    s["wall_s"] = round(time.time() - t0, 1)
    print(f"{name:>12} N={n:<3} S/C/T = {s['success']:.0f}/{s['collision']:.0f}/"
          f"{s['timeout']:.0f} %  speed {s['speed_mean']:.2f} m/s  "
          f"ctrl {s['ctrl_ms_mean']:.3f} ms/robot  ({s['wall_s']:.0f} s)", flush=True)
    out = Path(args["out"])
    gifs = [save_gif(fr, out / f"{name}_N{n}_ep{ep}.gif", every=3) for ep, fr in res.frames.items()]
    # λ over the recorded episodes (MPC controllers): how the adaptation moves in a crowd.
    from srl_mpc_tensordict.evaluation.plots import lambda_over_episode

    for ep, fr in (res.frames.items() if has_lambda else ()):
        plot = lambda_over_episode(fr, out / f"{name}_N{n}_ep{ep}_lambda.png",
                                   f"{name}, N = {n}, seed {args['seed']}, episode {ep}")
        if plot is not None:
            gifs.append(plot)
    return s, gifs, episodes


def main(argv=None):
    args = parse_args(argv)
    if (args.perturbation is None) != (args.level is None):
        raise SystemExit("evaluate.py: --perturbation and --level go together (got "
                         f"--perturbation={args.perturbation!r}, --level={args.level!r})")
    lam = fixed_params(vars(args))
    fixed = ("manual_mpc", "dist_mpc", "rule_mpc")
    if lam and any(base_name(c) not in fixed for c in args.controllers):
        raise SystemExit(f"evaluate.py: --w-p/--w-u/--d-safe ({lam}) apply to {list(fixed)} only; "
                         f"got --controllers {args.controllers}")
    if args.label and not lam:
        raise SystemExit(f"evaluate.py: --label={args.label!r} needs --w-p, --w-u or --d-safe")
    torch.set_num_threads(args.threads)
    from srl_mpc_tensordict.evaluation.plots import outcome_bars, success_vs_n
    from srl_mpc_tensordict.evaluation.paired import EPISODE_COLUMNS
    from srl_mpc_tensordict.evaluation.tables import (
        current_commit,
        read_csv,
        results_markdown,
        write_csv,
        write_manifest,
    )
    from srl_mpc_tensordict.tracking import start_job_run

    commit = current_commit()  # the code that runs, not the one checked out when it ends
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    command = "python lightning_jobs/evaluate.py " + " ".join(shlex.quote(a) for a in (argv or sys.argv[1:]))
    rows, episodes = [], {}  # episodes: {(controller, N): its episode rows}
    extra = ("perturbation", "level") if args.perturbation else ()
    run = None
    if not args.no_mlflow:
        run = start_job_run(args.experiment, f"{'+'.join(args.controllers)} {args.scenario}",
                            args.tracking_uri, args)
    t_start = time.time()

    def publish(rows, tail):
        (out / "results.md").write_text(results_markdown(rows, "Evaluation", command, commit) + tail)
        write_manifest(out / "manifest.json", command, commit, vars(args), time.time() - t_start)
        outcome_bars(rows, out / "outcomes.png")
        success_vs_n(rows, out / "success_vs_n.png")

    try:
        cells = [(name, n) for name in args.controllers for n in args.robots]
        done = {}
        if args.resume and (out / "results.csv").is_file():
            for r in read_csv(out / "results.csv"):
                same = (r.get("scenario") == args.scenario and r.get("episodes") == args.episodes
                        and r.get("seed") == args.seed
                        and (not extra or (r.get("perturbation") == args.perturbation
                                           and float(r.get("level")) == args.level)))
                if same:
                    done[(r["controller"], r["robots"])] = r
            done = {(name, n): done[(label(vars(args), name), n)] for name, n in cells
                    if (label(vars(args), name), n) in done}
            kept = [c for c in cells if c in done]
            print(f"--resume: keeping {len(kept)} cells from {out / 'results.csv'}: {kept}")
            if (out / "episodes.csv").is_file():
                names = {(done[c]["controller"], c[1]): c for c in kept}
                for r in read_csv(out / "episodes.csv"):
                    c = names.get((r["controller"], r["robots"]))
                    if c is not None and r.get("seed") == args.seed:
                        episodes.setdefault(c, []).append(r)
        todo = [c for c in cells if c not in done]
        if args.workers > 1:
            import concurrent.futures as cf
            import multiprocessing as mp

            pool = cf.ProcessPoolExecutor(args.workers, mp_context=mp.get_context("spawn"),
                                          initializer=_die_with_parent)
            futures = {c: pool.submit(run_cell, vars(args), *c) for c in todo}
            results = (done[c] if c in done else futures[c].result() for c in cells)  # in order
        else:
            pool = None
            results = (done[c] if c in done else run_cell(vars(args), *c) for c in cells)
        for (name, n), res in zip(cells, results):
            if (name, n) in done:
                rows.append(res)
                continue
            s, gifs, episodes[(name, n)] = res
            rows.append(s)
            if run is not None:
                import mlflow

                # One series per controller and column, stepped by N: MLflow charts it across
                # the densities (the step axis is N).
                mlflow.log_metrics({f"{s['controller']}/{k}": float(v) for k, v in s.items()
                                    if isinstance(v, (int, float)) and k not in ("robots", "seed")},
                                   step=int(n))
                for g in gifs:
                    mlflow.log_artifact(str(g), "lambda" if Path(g).suffix == ".png" else "gifs")
            pending = [done[c] for c in cells[len(rows):] if c in done]  # kept cells stay on disk
            write_csv(rows + pending, out / "results.csv", extra=extra)
            write_csv([r for c in cells if c in episodes for r in episodes[c]],
                      out / "episodes.csv", extra=extra, columns=EPISODE_COLUMNS)
            if len(rows) < len(cells):  # a job stopped early still leaves its table so far
                publish(rows, f"\n{len(rows)} of {len(cells)} cells so far.\n")
        if pool is not None:
            pool.shutdown()
        publish(rows, f"\nWall time: {time.time() - t_start:.0f} s\n")
        if run is not None:
            import mlflow

            for f in ("results.csv", "results.md", "episodes.csv", "outcomes.png",
                      "success_vs_n.png", "manifest.json"):
                mlflow.log_artifact(str(out / f))
            # The table itself, which the MLflow UI shows (and compares across runs) as a table.
            cols = sorted({k for r in rows for k in r})
            mlflow.log_table({c: [r.get(c) for r in rows] for c in cols}, "results_table.json")
    finally:
        if run is not None:
            run.__exit__(None, None, None)
    print(f"wrote {out / 'results.csv'} and {out / 'results.md'}")
    return rows


if __name__ == "__main__":
    main()
