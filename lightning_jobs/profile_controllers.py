#!/usr/bin/env python
"""Per-robot per-step controller time, the paper's Table compute_cost, split from the env's GSF work.

    python lightning_jobs/profile_controllers.py \
        --controllers manual_mpc srl_mpc orca avocado vo_polytope \
        --robots 10 15 20 25 --num-envs 1 16 --solvers scs clarabel moreau daqp --out outputs/profile

For every controller (and, for the MPC controllers, every ``--solvers`` backend: a cvxpylayers
backend solving every call, or ``daqp``, the default no-grad solver), N and world
count B, the job runs ``--episodes`` × ``--steps`` control cycles of ``random_polygon`` worlds
(episode e of cell B uses worlds e·B .. e·B + B − 1 of ``--seed``) and times, per control cycle:

* ``ctrl``: the controller call (MPC: QP data + solve; policy forward for
  ``srl_mpc``; the velocity-obstacle planners for the baselines);
* ``obs``: the perception transform (``Perception``: nominal trajectories, GSFs and the
  reference, i.e. what the MPC needs besides the solve); ``gsf``: the GSF part of it alone
  (``compute_gsf``);
* ``step``: the whole ``env.step`` (physics, contact checks, reward and ``obs``).

Each time is divided by B·N (every robot of every world, as the evaluation runner's ``ctrl_ms``) and
the table reports the median over all timed cycles; ``obs+ctrl`` is the per-cycle cost of the method
(GSF + MPC). One untimed controller call per cell comes first (solver set-up). ``ratio`` is a
backend's ``ctrl`` over diffcp + SCS's in the same run (when ``scs`` is among ``--solvers``).

Writes ``profile.csv`` and ``profile.md`` into ``--out`` and logs them to MLflow (default
``sqlite:///mlflow.db`` in the working directory) unless ``--no-mlflow``. Timings depend on the
machine and its load: the markdown records the CPU count, thread settings and load average.
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import math
import os
import platform
import shlex
import statistics
import sys
import time
from pathlib import Path

import torch

DEFAULT_CONTROLLERS = ["manual_mpc", "srl_mpc", "orca", "avocado", "vo_polytope"]
# Paper Table compute_cost (per-robot per-step controller time, ms, Apple M4 Pro).
PAPER_MS = {
    "srl_mpc": {10: 5.79, 15: 6.73, 20: 9.37, 25: 10.34},
    "orca": {10: 0.02, 15: 0.02, 20: 0.02, 25: 0.02},
}
CSV_COLUMNS = ("controller", "solver", "robots", "num_envs", "episodes", "steps", "ctrl_ms",
               "ctrl_ms_mean", "obs_ms", "gsf_ms", "step_ms", "obs_ctrl_ms", "ratio_vs_scs")
_THREAD_VARS = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")


def parse_args(argv=None):
    from srl_mpc_tensordict.modules.mpc import DEFAULT_ROLLOUT_SOLVER, SOLVERS

    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--controllers", nargs="+", default=DEFAULT_CONTROLLERS,
                   help="controller names (make_controller); srl_mpc is skipped with a message "
                        "when its checkpoint cannot be loaded")
    p.add_argument("--robots", nargs="+", type=int, default=[10, 15, 20, 25], help="robot counts N")
    p.add_argument("--num-envs", nargs="+", type=int, default=[1, 16],
                   help="worlds simulated (and solved) as one batch")
    p.add_argument("--episodes", type=int, default=3, help="episodes (world batches) per cell")
    p.add_argument("--steps", type=int, default=50, help="timed control cycles per episode")
    p.add_argument("--seed", type=int, default=100)
    p.add_argument("--solvers", nargs="+", default=[DEFAULT_ROLLOUT_SOLVER],
                   choices=[*SOLVERS, "daqp", "all"],
                   help="MPC solvers to time: a cvxpylayers backend of modules/mpc.py SOLVERS "
                        "(the layer solves every call), 'daqp' (the default no-grad solver) or "
                        "'all' (every one)")
    p.add_argument("--formulation", default="default", choices=["default", "literal"],
                   help="MPC formulation preset for the MPC controllers")
    p.add_argument("--threads", type=int, default=2,
                   help="torch intra-op threads; also the BLAS/OpenMP limit")
    p.add_argument("--out", default="outputs/profile", help="output directory")
    p.add_argument("--tracking-uri", default=None)
    p.add_argument("--experiment", default="srl-mpc-profile")
    p.add_argument("--no-mlflow", action="store_true", help="skip MLflow logging")
    p.add_argument("--no-progress", action="store_true", help="no tqdm bar")
    args = p.parse_args(argv)
    if "all" in args.solvers:
        args.solvers = [*SOLVERS, "daqp"]
    # SCS first: it is the reference of the ratio column.
    args.solvers = sorted(dict.fromkeys(args.solvers), key=lambda s: (s != "scs", s))
    for name, values in (("--robots", args.robots), ("--num-envs", args.num_envs)):
        if min(values) < 1:
            p.error(f"{name} values must be >= 1, got {values}")
    if args.episodes < 1 or args.steps < 1 or args.threads < 1:
        p.error("--episodes, --steps and --threads must be >= 1")
    return args


def set_threads(n: int):
    """Fix torch's and the native libraries' thread counts; returns a context to keep open."""
    for var in _THREAD_VARS:
        os.environ[var] = str(n)
    torch.set_num_threads(n)
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:  # optional: without it only torch and later-initialised libraries obey
        return contextlib.nullcontext()
    return threadpool_limits(n)


class _Timer:
    """Wall time spent inside the wrapped callable since the last ``zero()`` [s]."""

    def __init__(self, fn):
        self.fn = fn
        self.total = 0.0

    def zero(self):
        self.total = 0.0

    def __call__(self, *args, **kwargs):
        t0 = time.perf_counter()
        try:
            return self.fn(*args, **kwargs)
        finally:
            self.total += time.perf_counter() - t0


@contextlib.contextmanager
def _timed_env(env):
    """Wrap the env's perception transform and the ``compute_gsf`` it calls with timers."""
    from srl_mpc_tensordict.perception import perceiver  # the module that calls compute_gsf
    from srl_mpc_tensordict.perception.transforms import find_perception

    perception = find_perception(env)
    obs, gsf = _Timer(perception._write), _Timer(perceiver.compute_gsf)
    perception._write = obs
    perceiver.compute_gsf = gsf
    try:
        yield obs, gsf
    finally:
        perceiver.compute_gsf = gsf.fn
        del perception._write


def make_profiled_controller(name: str, solver: str | None, formulation: str):
    """The controller to time, or raise (srl_mpc without a checkpoint)."""
    from srl_mpc_tensordict.controllers import MPC_CONTROLLERS, make_controller

    kw = {}
    if name in MPC_CONTROLLERS:
        # "daqp": the layer's default backend behind DAQP for no-grad calls (what rollouts run);
        # a layer backend: that backend solves every call.
        if solver == "daqp":
            kw["rollout_solver"] = "daqp"
        else:
            kw.update(solver=solver, rollout_solver="layer")
        if formulation != "default":
            kw["formulation"] = formulation
    return make_controller(name, **kw)


def profile_cell(controller, n_robots: int, num_envs: int, episodes: int, steps: int, seed: int,
                 progress=None) -> dict:
    """Time ``episodes`` × ``steps`` control cycles; returns medians per robot per cycle [ms]."""
    from torchrl.envs.utils import step_mdp

    from srl_mpc_tensordict.envs import make_env

    env = make_env("random_polygon", n_robots=n_robots, num_envs=num_envs, seed=seed,
                   **controller.env_kwargs())
    scale = 1e3 / (num_envs * n_robots)
    ctrl, obs, gsf, step = [], [], [], []
    with _timed_env(env) as (obs_timer, gsf_timer), torch.no_grad():
        for ep in range(episodes):
            env.base_env.set_episodes(range(ep * num_envs, (ep + 1) * num_envs))
            td = env.reset()
            if hasattr(controller, "reset"):
                controller.reset()
            if ep == 0:  # untimed: first calls build solver structures
                controller(td.clone())
                if hasattr(controller, "reset"):
                    controller.reset()
            for _ in range(steps):
                t0 = time.perf_counter()
                td = controller(td)
                t1 = time.perf_counter()
                obs_timer.zero()
                gsf_timer.zero()
                td = env.step(td)
                t2 = time.perf_counter()
                ctrl.append((t1 - t0) * scale)
                step.append((t2 - t1) * scale)
                obs.append(obs_timer.total * scale)
                gsf.append(gsf_timer.total * scale)
                if progress is not None:
                    progress.update(1)
                td = step_mdp(td)
    med = statistics.median
    return {"ctrl_ms": med(ctrl), "ctrl_ms_mean": statistics.fmean(ctrl), "obs_ms": med(obs),
            "gsf_ms": med(gsf), "step_ms": med(step),
            "obs_ctrl_ms": med([a + b for a, b in zip(obs, ctrl)]), "steps": len(ctrl)}


def _fmt(x, digits=3):
    return "—" if x is None or math.isnan(x) else f"{x:.{digits}f}"


def profile_markdown(rows: list[dict], args, command: str, skipped: dict[str, str],
                     load: tuple[tuple[float, ...], tuple[float, ...]], wall_s: float) -> str:
    """Paper-layout tables (one per world count) followed by the full table."""
    ns = sorted({r["robots"] for r in rows})
    lines = ["# Per-robot per-step controller time (paper Table compute_cost)", "",
             "Command:", "", f"    {command}", "",
             (f"Machine: {platform.machine()} {platform.processor() or ''}, "
             f"{os.cpu_count()} CPUs, torch {torch.__version__}, {args.threads} thread(s); "
             f"load average (1/5/15 min) {'/'.join(f'{x:.1f}' for x in load[0])} at the start, "
             f"{'/'.join(f'{x:.1f}' for x in load[1])} at the end. Wall time {wall_s:.0f} s."),
             "",
             (f"Each cell: median over {args.episodes} episodes × {args.steps} control cycles of "
             "the time divided by (worlds × robots), ms. `ctrl` = controller call, `obs` = the "
             "env's observation (nominal + GSFs + reference), `obs+ctrl` = GSF + MPC pipeline. "
             "Paper (Apple M4 Pro, one world): SRL-MPC 5.79 / 6.73 / 9.37 / 10.34 ms at "
             "N = 10 / 15 / 20 / 25, ORCA ≈ 0.02, RL-RVO ≈ 0.36, SARL ≈ 16."), ""]
    for name, reason in skipped.items():
        lines += [f"Skipped `{name}`: {reason}", ""]
    for b in sorted({r["num_envs"] for r in rows}):
        sub = [r for r in rows if r["num_envs"] == b]
        lines += [f"## {b} world{'s' if b > 1 else ''} batched: ctrl (obs+ctrl) ms per robot", "",
                  "| controller | solver | " + " | ".join(f"N = {n}" for n in ns) + " |",
                  "| --- | --- | " + " | ".join("---" for _ in ns) + " |"]
        keys = list(dict.fromkeys((r["controller"], r["solver"]) for r in sub))
        by = {(r["controller"], r["solver"], r["robots"]): r for r in sub}
        for c, s in keys:
            cells = []
            for n in ns:
                r = by.get((c, s, n))
                cells.append("—" if r is None else f"{_fmt(r['ctrl_ms'])} ({_fmt(r['obs_ctrl_ms'])})")
            lines.append(f"| {c} | {s} | " + " | ".join(cells) + " |")
        for c, ref in PAPER_MS.items():
            lines.append(f"| paper {c} | — | " + " | ".join(_fmt(ref.get(n), 2) for n in ns) + " |")
        lines.append("")
    lines += ["## All figures", "",
              "| " + " | ".join(CSV_COLUMNS) + " |", "| " + " | ".join("---" for _ in CSV_COLUMNS)
              + " |"]
    for r in rows:
        lines.append("| " + " | ".join(_fmt(r[k], 4) if isinstance(r[k], float) else str(r[k])
                                       for k in CSV_COLUMNS) + " |")
    return "\n".join(lines) + "\n"


def write_csv(rows: list[dict], path: Path) -> Path:
    with path.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=CSV_COLUMNS, extrasaction="ignore")
        w.writeheader()
        for r in rows:
            w.writerow({k: (f"{r[k]:.6g}" if isinstance(r[k], float) else r[k])
                        for k in CSV_COLUMNS})
    return path


def main(argv=None):
    args = parse_args(argv)
    from srl_mpc_tensordict.controllers import MPC_CONTROLLERS
    from srl_mpc_tensordict.tracking import start_run

    command = "python lightning_jobs/profile_controllers.py " + " ".join(
        shlex.quote(a) for a in (sys.argv[1:] if argv is None else argv))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    # Build every controller first, so a missing checkpoint is reported before any timing.
    controllers, skipped = [], {}
    for name in args.controllers:
        for solver in (args.solvers if name in MPC_CONTROLLERS else [None]):
            try:
                controllers.append((name, solver or "—",
                                    make_profiled_controller(name, solver, args.formulation)))
            except Exception as err:
                if name != "srl_mpc":
                    raise
                skipped[name] = f"{type(err).__name__}: {err}"
                print(f"skipping srl_mpc: make_controller('srl_mpc') failed ({skipped[name]})",
                      flush=True)
                break
    rows = []
    run = None
    if not args.no_mlflow:
        import mlflow

        run = start_run(args.experiment, run_name="profile " + "+".join(args.controllers),
                        uri=args.tracking_uri)
        run.__enter__()
        mlflow.log_params({k: str(v) for k, v in vars(args).items()})
    bar = None
    if not args.no_progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=len(controllers) * len(args.robots) * len(args.num_envs) * args.episodes
                   * args.steps, desc="profile", unit="cycle")
    load_start, t_start = os.getloadavg(), time.time()
    try:
        with set_threads(args.threads):
            for n in args.robots:
                for b in args.num_envs:
                    scs = None
                    for name, solver, ctrl in controllers:
                        if bar is not None:
                            bar.set_postfix_str(f"{name} {solver} N={n} B={b}")
                        r = profile_cell(ctrl, n, b, args.episodes, args.steps, args.seed, bar)
                        if solver == "scs":
                            scs = r["ctrl_ms"]
                        r.update(controller=name, solver=solver, robots=n, num_envs=b,
                                 episodes=args.episodes,
                                 ratio_vs_scs=(r["ctrl_ms"] / scs if scs and solver != "—"
                                               else float("nan")))
                        rows.append(r)
                        msg = (f"{name:>12} {solver:>8} N={n:<3} B={b:<3} ctrl {r['ctrl_ms']:.4f} "
                               f"obs {r['obs_ms']:.4f} (gsf {r['gsf_ms']:.4f}) obs+ctrl "
                               f"{r['obs_ctrl_ms']:.4f} ms/robot")
                        if bar is not None:
                            bar.write(msg)
                        else:
                            print(msg, flush=True)
                        if run is not None:
                            import mlflow

                            tag = f"{name}.{solver}.N{n}.B{b}".replace("—", "none")
                            mlflow.log_metrics({f"{tag}.{k}": float(r[k]) for k in
                                                ("ctrl_ms", "obs_ms", "gsf_ms", "step_ms",
                                                 "obs_ctrl_ms")})
        if bar is not None:
            bar.close()
        wall = time.time() - t_start
        write_csv(rows, out / "profile.csv")
        md = profile_markdown(rows, args, command, skipped, (load_start, os.getloadavg()), wall)
        (out / "profile.md").write_text(md)
        print(md)
        if run is not None:
            import mlflow

            for f in ("profile.csv", "profile.md"):
                mlflow.log_artifact(str(out / f))
    finally:
        if run is not None:
            run.__exit__(None, None, None)
    print(f"wrote {out / 'profile.csv'} and {out / 'profile.md'}")
    return rows


if __name__ == "__main__":
    main()
