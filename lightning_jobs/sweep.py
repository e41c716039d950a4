#!/usr/bin/env python
"""Sweep MPC formulation choices: one evaluation per grid cell, a markdown table, csv/md, MLflow.

    python lightning_jobs/sweep.py --controller manual_mpc --robots 15 --episodes 20 --seed 100 \
        --grid rho_obs=100,1000 omega_weight_scale=0,1 --workers 1 --out outputs/sweep

A grid field is any ``Formulation`` field (``rho_obs``, ``reference``, ...), a fixed MPC parameter
(``w_p``, ``w_u``, ``d_safe``), ``world.<WorldConfig field>`` or ``limits.<RobotLimits field>``.
``--grid`` values are crossed (Cartesian product). A YAML file (``--config``) may hold

    grid: {rho_obs: [100, 1000]}          # crossed like --grid
    base: {reference: goal}               # applied to every cell
    cells:                                # explicit cells (not crossed), each a dict of fields
      - {name: literal, formulation: literal}
      - {name: B, rho_obs: 1000}

``formulation: literal`` in a cell (or ``--formulation literal``) starts that cell from
``Formulation.literal()`` instead of ``Formulation()``. Each cell is logged as one MLflow run
(default ``sqlite:///mlflow.db`` in the working directory).
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import itertools
import shlex
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path

METRICS = ("success", "collision", "timeout", "speed_mean", "time_mean", "path_mean",
           "arrived_pct", "stuck_robots", "ctrl_ms_mean")


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--controller", default="manual_mpc", help="controller name (make_controller)")
    p.add_argument("--scenario", default="random_polygon", help="scenario name or YAML world file")
    p.add_argument("--robots", nargs="+", type=int, default=[15], help="robot counts N (crossed)")
    p.add_argument("--episodes", type=int, default=20, help="episodes per cell")
    p.add_argument("--seed", type=int, nargs="+", default=[100], help="scenario seeds (crossed)")
    p.add_argument("--num-envs", type=int, default=20, help="worlds simulated in parallel per cell")
    p.add_argument("--formulation", default="default", choices=["default", "literal"],
                   help="base formulation preset of every cell")
    p.add_argument("--grid", nargs="*", default=[], metavar="FIELD=V1,V2",
                   help="grid axes, crossed; e.g. rho_obs=100,1000 reference=path,goal")
    p.add_argument("--base", nargs="*", default=[], metavar="FIELD=V",
                   help="fixed overrides applied to every cell")
    p.add_argument("--config", help="YAML file with grid / base / cells")
    p.add_argument("--workers", type=int, default=2, help="process pool size (1 = in process)")
    p.add_argument("--out", default="outputs/sweep", help="output directory (sweep.csv, sweep.md)")
    p.add_argument("--tracking-uri", default=None)
    p.add_argument("--experiment", default="srl-mpc-sweep")
    p.add_argument("--no-mlflow", action="store_true", help="skip MLflow logging")
    return p.parse_args(argv)


def _field_types() -> dict[str, type]:
    from srl_mpc_tensordict.config import Formulation, RobotLimits
    from srl_mpc_tensordict.envs.scenarios import WorldConfig

    types = {f.name: type(f.default) for f in dataclasses.fields(Formulation)}
    types.update({k: float for k in ("w_p", "w_u", "d_safe")})
    types.update({f"world.{f.name}": type(f.default) for f in dataclasses.fields(WorldConfig)})
    types.update({f"limits.{f.name}": type(f.default) for f in dataclasses.fields(RobotLimits)})
    types.update(formulation=str, name=str)
    return types


def _convert(field: str, value):
    types = _field_types()
    if field not in types:
        raise ValueError(f"grid field {field!r} is unknown; allowed: {sorted(types)}")
    kind = types[field]
    if not isinstance(value, str):
        return kind(value) if kind in (int, float) else value
    if kind is bool:
        if value.lower() not in ("true", "false", "1", "0"):
            raise ValueError(f"grid field {field!r}: {value!r} is not a bool (true/false)")
        return value.lower() in ("true", "1")
    if kind is tuple:
        return tuple(float(x) for x in value.split(":"))
    return kind(value)


def _pairs(items: list[str]) -> dict[str, list[str]]:
    out = {}
    for item in items:
        if "=" not in item:
            raise ValueError(f"grid item {item!r} must look like FIELD=V1,V2")
        k, v = item.split("=", 1)
        out[k.strip()] = [x.strip() for x in v.split(",") if x.strip()]
    return out


def build_cells(args) -> list[dict]:
    """Every cell as a dict of field -> value (converted), before N and seed are crossed in."""
    grid, base, cells = {}, {}, []
    if args.config:
        import yaml

        data = yaml.safe_load(Path(args.config).read_text()) or {}
        grid.update({k: list(v) if isinstance(v, list) else [v] for k, v in (data.get("grid") or {}).items()})
        base.update(data.get("base") or {})
        cells = list(data.get("cells") or [])
    grid.update(_pairs(args.grid))
    base.update({k: v[0] for k, v in _pairs(args.base).items()})
    if args.formulation != "default":
        base.setdefault("formulation", args.formulation)
    crossed = [dict(zip(grid, combo)) for combo in itertools.product(*grid.values())] if grid else []
    if not crossed and not cells:
        crossed = [{}]
    out = []
    for cell in cells + crossed:
        merged = {**base, **cell}
        out.append({k: _convert(k, v) for k, v in merged.items()})
    return out


def _label(cell: dict) -> str:
    if "name" in cell:
        return str(cell["name"])
    return " ".join(f"{k}={v}" for k, v in cell.items()) or "default"


def run_cell(controller: str, scenario: str, n_robots: int, episodes: int, seed: int,
             num_envs: int, cell: dict, threads: int = 1) -> dict:
    """Evaluate one cell; returns the summary plus the cell's fields and outcome breakdown."""
    import torch

    torch.set_num_threads(threads)
    from srl_mpc_tensordict.config import RobotLimits
    from srl_mpc_tensordict.envs.scenarios import WorldConfig
    from srl_mpc_tensordict.evaluation import evaluate

    overrides = {k: v for k, v in cell.items() if "." not in k and k != "name"}
    world = {k.split(".", 1)[1]: v for k, v in cell.items() if k.startswith("world.")}
    limits = {k.split(".", 1)[1]: v for k, v in cell.items() if k.startswith("limits.")}
    env_kwargs = {}
    if world:
        env_kwargs["world"] = WorldConfig(**world)
    if limits:
        lim = RobotLimits(**limits)
        env_kwargs["limits"] = lim
        overrides["limits"] = lim
    t0 = time.time()
    res = evaluate(controller, scenario=scenario, n_robots=n_robots, episodes=episodes, seed=seed,
                   num_envs=min(num_envs, episodes), progress=False, env_kwargs=env_kwargs,
                   **overrides)
    s = dict(res.summary)
    n = res.summary["robots"]
    s["arrived_pct"] = 100.0 * sum(e["arrived"] for e in res.episodes) / (n * len(res.episodes))
    # Robots neither arrived nor collided at the end of an episode (deadlocks, creeping).
    s["stuck_robots"] = sum(n - e["arrived"] - e["collided"] for e in res.episodes) / len(res.episodes)
    s["failed_episodes"] = " ".join(f"{e['episode']}{e['outcome'][0]}" for e in res.episodes
                                    if e["outcome"] != "success")
    s["wall_s"] = time.time() - t0
    s["cell"] = _label(cell)
    s["fields"] = {k: v for k, v in cell.items() if k != "name"}
    return s


def table_markdown(rows: list[dict]) -> str:
    head = ("| cell | N | seed | ep | S / C / T % | speed m/s | time s | arrived % | stuck/ep "
            "| failed episodes |")
    lines = [head, "|" + " --- |" * 10]
    for r in rows:
        lines.append(
            f"| {r['cell']} | {r['robots']} | {r['seed']} | {r['episodes']} | "
            f"{r['success']:.0f} / {r['collision']:.0f} / {r['timeout']:.0f} | "
            f"{r['speed_mean']:.2f} | {r['time_mean']:.1f} | {r['arrived_pct']:.1f} | "
            f"{r['stuck_robots']:.2f} | {r['failed_episodes']} |")
    return "\n".join(lines) + "\n"


def write_outputs(rows: list[dict], out: Path, command: str, wall_s: float) -> None:
    out.mkdir(parents=True, exist_ok=True)
    cols = ["cell", "controller", "scenario", "robots", "episodes", "seed", *METRICS,
            "failed_episodes", "wall_s"]
    with (out / "sweep.csv").open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=cols, extrasaction="ignore")
        w.writeheader()
        for r in rows:
            w.writerow({k: (f"{r[k]:.4g}" if isinstance(r.get(k), float) else r.get(k)) for k in cols})
    (out / "sweep.md").write_text(f"# Sweep\n\nCommand:\n\n    {command}\n\n{table_markdown(rows)}"
                                  f"\nWall time: {wall_s:.0f} s\n")


def _log_mlflow(args, row: dict) -> None:
    import mlflow

    from srl_mpc_tensordict.tracking import start_run

    with start_run(args.experiment, run_name=f"{row['controller']} N={row['robots']} {row['cell']}",
                   uri=args.tracking_uri):
        mlflow.log_params({"controller": row["controller"], "scenario": row["scenario"],
                           "robots": row["robots"], "episodes": row["episodes"], "seed": row["seed"],
                           **{k: str(v) for k, v in row["fields"].items()}})
        mlflow.log_metrics({k: float(row[k]) for k in METRICS if row.get(k) == row.get(k)})


def main(argv=None):
    args = parse_args(argv)
    from tqdm.auto import tqdm

    cells = build_cells(args)
    jobs = [(cell, n, seed) for cell in cells for n in args.robots for seed in args.seed]
    command = "python lightning_jobs/sweep.py " + " ".join(shlex.quote(a) for a in (argv or sys.argv[1:]))
    out = Path(args.out)
    rows: list[dict | None] = [None] * len(jobs)
    t_start = time.time()
    bar = tqdm(total=len(jobs), desc="sweep", unit="cell")

    def done(i, row):
        rows[i] = row
        bar.update(1)
        tqdm.write(f"{row['cell']:<40} N={row['robots']:<3} seed={row['seed']:<4} S/C/T = "
                   f"{row['success']:.0f}/{row['collision']:.0f}/{row['timeout']:.0f} %  speed "
                   f"{row['speed_mean']:.2f}  stuck/ep {row['stuck_robots']:.2f}  ({row['wall_s']:.0f} s)")
        if not args.no_mlflow:
            _log_mlflow(args, row)
        write_outputs([r for r in rows if r is not None], out, command, time.time() - t_start)

    call = lambda cell, n, seed: (args.controller, args.scenario, n, args.episodes, seed,
                                  args.num_envs, cell)
    if args.workers <= 1:
        for i, job in enumerate(jobs):
            done(i, run_cell(*call(*job)))
    else:
        with ProcessPoolExecutor(args.workers) as pool:
            futures = {pool.submit(run_cell, *call(*job)): i for i, job in enumerate(jobs)}
            for fut in as_completed(futures):
                done(futures[fut], fut.result())
    bar.close()
    print(table_markdown(rows))
    print(f"wrote {out / 'sweep.csv'} and {out / 'sweep.md'} ({time.time() - t_start:.0f} s)")
    return rows


if __name__ == "__main__":
    main()
