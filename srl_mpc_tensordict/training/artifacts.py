"""Validation and artifacts of a training run: held-out table, rollout GIF, reactive-pair plot."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from .. import keys as K
from ..envs import make_env
from ..evaluation import evaluate
from ..evaluation.runner import EvalResult, summarize
from ..policy import deployed_controller


def deploy_controller(module):
    """The current policy as an ``srl_mpc`` controller (deterministic actor) sharing its weights."""

    return deployed_controller(module.policy, module.formulation, module.param_space)


def validate(module, record: bool = False) -> list:
    """Evaluate the current policy on each validation cell (``TrainConfig.validation_cells``:
    scenario, N, episodes), on its own seed family; one evaluation result per cell, the first
    with a recorded episode when ``record``. With ``TrainConfig.val_draws`` R > 1 each cell's
    worlds are rolled out R times (draw r with ``replicate=r``) and its result holds all
    R × episodes records (:func:`merge_draws`)."""

    cfg = module.cfg
    was_training = module.networks.training
    module.networks.eval()
    try:
        out = []
        for c, (scenario, n, episodes) in enumerate(cfg.validation_cells()):
            controller = deploy_controller(module)  # evaluate resets it for every chunk
            draws = [evaluate(controller, scenario=scenario, n_robots=n,
                              episodes=episodes, seed=cfg.val_seed, num_envs=min(episodes, 16),
                              record=[0] if record and c == 0 and r == 0 else None,
                              progress=False, replicate=r)
                     for r in range(cfg.val_draws)]
            out.append(merge_draws(draws))
    finally:
        module.networks.train(was_training)
    return out


def merge_draws(draws: list) -> EvalResult:
    """One cell's results from several draws of the same worlds as one result: the SPEC §2
    metrics over all their episode records (``summarize``), named and timed as the first draw,
    with ``draws`` = how many; its recorded frames. One draw is returned unchanged."""
    if len(draws) == 1:
        return draws[0]
    first = draws[0].summary
    records = [rec for d in draws for rec in d.episodes]
    summary = summarize(records, first["controller"], first["scenario"], first["robots"],
                        first["seed"], [])
    summary.update(ctrl_ms_mean=first["ctrl_ms_mean"], ctrl_ms_std=first["ctrl_ms_std"],
                   draws=len(draws))
    return EvalResult(summary, records, draws[0].frames)


def pooled_summary(results: list) -> dict:
    """The validation cells' summaries pooled over all their episodes: success / collision /
    timeout [%] and the means of speed and time, each weighted by the cell's episodes; robots
    is the one cell's N, or e.g. ``"40+15"``. One cell gives its own figures unchanged."""
    if len(results) == 1:
        return dict(results[0].summary)
    total = sum(r.summary["episodes"] for r in results)
    out = {"episodes": total, "seed": results[0].summary["seed"],
           "robots": "+".join(str(r.summary["robots"]) for r in results)}
    for k in ("success", "collision", "timeout", "speed_mean", "time_mean"):
        out[k] = sum(float(r.summary[k]) * r.summary["episodes"] for r in results) / total
    return out


HEAD_ON_PAIR = [
    {"start": [2.0, 5.05, 0.0], "goal": [8.0, 5.0],
     "footprint": [[0.3, 0.0], [0.1, 0.25], [-0.25, 0.2], [-0.25, -0.2], [0.1, -0.25]]},
    {"start": [8.0, 4.95, np.pi], "goal": [2.0, 5.0],
     "footprint": [[0.25, -0.25], [0.25, 0.25], [-0.25, 0.25], [-0.25, -0.25]]},
]


def reactive_pair_trace(controller, steps: int = 120) -> dict:
    """Roll a head-on pair and record λ and the nearest distance per step (paper fig.
    app_reactive_pair_parameters). Returns arrays (steps, 2) keyed w_p, w_u, d_safe, nearest."""

    env = make_env("custom", robots=HEAD_ON_PAIR, **controller.env_kwargs())
    td = env.reset()
    if hasattr(controller, "reset"):
        controller.reset()
    trace = {k: [] for k in ("w_p", "w_u", "d_safe", "nearest")}
    from torchrl.envs.utils import step_mdp

    for _ in range(steps):
        with torch.no_grad():
            td = controller(td)
            td = env.step(td)
        lam = td.get(K.MPC_PARAMS)[0].double().numpy()
        for i, k in enumerate(("w_p", "w_u", "d_safe")):
            trace[k].append(lam[:, i])
        trace["nearest"].append(td.get(("next",) + K.NEAREST_DISTANCE)[0, :, 0].double().numpy())
        if bool(td.get(("next", "done")).all()):
            break
        td = step_mdp(td)
    return {k: np.stack(v) for k, v in trace.items()}


def plot_reactive_pair(trace: dict, path) -> Path:
    """Four stacked panels (w_p, w_u, d_safe, nearest distance) against time for both robots."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    t = np.arange(len(trace["nearest"])) * 0.1
    fig, axes = plt.subplots(4, 1, figsize=(6, 7), sharex=True)
    labels = {"w_p": "$w_p$", "w_u": "$w_u$", "d_safe": "$d_{safe}$ [m]", "nearest": "nearest [m]"}
    for ax, key in zip(axes, ("w_p", "w_u", "d_safe", "nearest")):
        for r in range(trace[key].shape[1]):
            y = trace[key][:, r]
            if key == "nearest":  # "no neighbour" is reported as a huge distance
                y = np.minimum(y, 10.0)
            ax.plot(t, y, label=f"robot {r}")
        ax.set_ylabel(labels[key])
        ax.grid(alpha=0.3)
    axes[0].legend(loc="upper right", fontsize=8)
    axes[-1].set_xlabel("time [s]")
    fig.suptitle("SRL-MPC parameters of a head-on pair")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def copy_export(dest, out: Path, final: Path) -> Path:
    """``--export``: copy the best validated policy file of ``out`` (else ``final``) to
    ``dest``; returns the source."""
    import shutil

    src = out / "best_policy.pt" if (out / "best_policy.pt").is_file() else final
    Path(dest).parent.mkdir(parents=True, exist_ok=True)
    shutil.copy(src, dest)
    print(f"exported {src} -> {dest}")
    return src
