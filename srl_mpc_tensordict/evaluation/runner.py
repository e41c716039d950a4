"""The evaluation runner: episodes batched across worlds, per-episode records, SPEC §2 summary."""

from __future__ import annotations

import dataclasses

import math
import time
from dataclasses import dataclass, field

import numpy as np
import torch
from torchrl.envs.utils import step_mdp

from .. import keys as K
from ..config import check_int
from ..controllers import make_controller
from ..envs import make_env
from ..modules.guard import BrakeGuard
from ..perturbations import make_perturbation
from ..render import frame_from_td
from .diagnostics import CAUSES, episode_cause

COLUMNS = ("controller", "scenario", "robots", "episodes", "seed", "success", "collision", "timeout",
           "time_mean", "time_std", "speed_mean", "speed_std", "path_mean", "path_std")


@dataclass
class EvalResult:
    """``summary``: the SPEC §8 columns plus ``ctrl_ms_mean/std`` (per-robot per-step controller
    time, ms) and ``steps``; ``episodes``: one record per episode; ``frames``: recorded frames of
    the episodes asked for (episode index -> list of frame dicts)."""

    summary: dict
    episodes: list[dict]
    frames: dict[int, list[dict]] = field(default_factory=dict)


def _std(x):
    return float(np.std(x)) if len(x) else float("nan")


def _mean(x):
    return float(np.mean(x)) if len(x) else float("nan")


def summarize(records: list[dict], controller: str, scenario: str, robots: int, seed: int,
              ctrl_ms: list[float]) -> dict:
    """Aggregate episode records into the SPEC §2 metrics (± are stds over the pooled samples)."""
    n = len(records)
    times = np.concatenate([r["times_s"] for r in records]) if n else np.zeros(0)
    paths = np.concatenate([r["paths_m"] for r in records]) if n else np.zeros(0)
    frames = sum(r["active_frames"] for r in records)
    s1 = sum(r["speed_sum"] for r in records)
    s2 = sum(r["speed_sq_sum"] for r in records)
    speed_mean = s1 / frames if frames else float("nan")
    speed_std = math.sqrt(max(s2 / frames - speed_mean**2, 0.0)) if frames else float("nan")
    rate = lambda key: 100.0 * sum(r["outcome"] == key for r in records) / max(n, 1)
    causes = {f"cause_{c}": 100.0 * sum(r.get("cause") == c for r in records) / max(n, 1)
              for c in CAUSES if c != "success"}
    return {**causes,
        "controller": controller, "scenario": scenario, "robots": robots, "episodes": n,
        "seed": seed, "success": rate("success"), "collision": rate("collision"),
        "timeout": rate("timeout"), "time_mean": _mean(times), "time_std": _std(times),
        "speed_mean": speed_mean, "speed_std": speed_std, "path_mean": _mean(paths),
        "path_std": _std(paths), "ctrl_ms_mean": _mean(ctrl_ms), "ctrl_ms_std": _std(ctrl_ms),
    }


def check_guard_matches_env(controller, env) -> None:
    """Raise if a ``BrakeGuard`` in ``controller`` predicts with other limits or another arrival
    radius than ``env`` applies (its no-contact argument rests on predicting the env exactly)."""

    for m in controller.modules() if hasattr(controller, "modules") else []:
        if not isinstance(m, BrakeGuard):
            continue
        if m.limits != env.limits:
            raise ValueError(f"BrakeGuard: limits={m.limits} differ from the env's "
                             f"limits={env.limits}; build the controller with limits=env.limits")
        if m.goal_tolerance_m != env.world.goal_tolerance_m:
            raise ValueError(f"BrakeGuard: goal_tolerance_m={m.goal_tolerance_m} differs from the "
                             f"env's world.goal_tolerance_m={env.world.goal_tolerance_m}")


def _chunk_records(base, chunk: list[int], done_step: torch.Tensor, dt: float) -> list[dict]:
    """Per-episode records of a finished chunk, read from the env's episode statistics."""
    records = []
    st = base.stats
    for w, ep in enumerate(chunk):
        arrived = base._arrived[w].cpu()
        collided = bool(st["collision"][w])
        steps = st["arrive_step"][w]
        world_steps = int(done_step[w]) if done_step[w] >= 0 else int(base._world_steps[w])
        outcome = "collision" if collided else "success" if bool(arrived.all()) else "timeout"
        swept = int(st["swept_contacts"][w])
        records.append({
            "episode": int(ep), "outcome": outcome, "arrived": int(arrived.sum()),
            "collided": int(base._collided[w].sum()), "steps": world_steps,
            # robots whose contact fell between two control instants (continuous check)
            "swept_contacts": swept,
            "cause": episode_cause(base, w, outcome, swept),
            "times_s": (steps[arrived].double() * dt).numpy(),
            "paths_m": st["path_m"][w][arrived].numpy(),
            "speed_sum": float(st["speed_sum"][w].sum()),
            "speed_sq_sum": float(st["speed_sq_sum"][w].sum()),
            "active_frames": int(st["active_frames"][w].sum()),
        })
    return records


def run_episodes(controller, env, episodes: list[int], record: set[int] = frozenset(),
                 progress=None, max_steps: int | None = None, callback=None):
    """Run the given episode indices on ``env`` in chunks of ``num_envs`` worlds.

    Returns:
        (records, frames, ctrl_ms): per-episode dicts, recorded frames, per-step controller time
        per robot [ms].
    """

    base = env.base_env if hasattr(env, "base_env") else env
    b, n = base.batch_size[0], base.n_robots
    dt = base.limits.dt_s
    limit = max_steps or base.world.max_steps
    records, frames, ctrl_ms = [], {}, []
    for start in range(0, len(episodes), b):
        chunk = list(episodes[start : start + b])
        padded = chunk + [episodes[-1] + 1 + i for i in range(b - len(chunk))]
        base.set_episodes(padded)
        td = env.reset()
        if hasattr(controller, "reset"):
            controller.reset()
        rec_worlds = [w for w, e in enumerate(chunk) if e in record]
        for w in rec_worlds:
            frames[chunk[w]] = [frame_from_td(td, w)]
        done = torch.zeros(b, dtype=torch.bool)
        # The world step at which each world became done: a world that finishes before the rest
        # of its chunk keeps its own count (records do not depend on how episodes are batched).
        done_step = torch.full((b,), -1, dtype=torch.long)
        for _ in range(limit):
            with torch.no_grad():
                t0 = time.perf_counter()
                td = controller(td)
                ctrl_ms.append(1e3 * (time.perf_counter() - t0) / (b * n))
                td = env.step(td)
            nxt = td["next"]
            for w in rec_worlds:
                if not done[w]:
                    fr = frame_from_td(nxt, w)
                    if K.PLAN_STATES in td.keys(True):
                        fr["plan"] = td.get(K.PLAN_STATES)[w].detach().cpu().double()
                    frames[chunk[w]].append(fr)
            now_done = nxt.get("done").reshape(b).cpu()
            done_step = torch.where(now_done & ~done, base._world_steps.cpu(), done_step)
            done = done | now_done
            if callback is not None:
                callback(td)
            td = step_mdp(td)
            if done[: len(chunk)].all():
                break
        records += _chunk_records(base, chunk, done_step, dt)
        if progress is not None:
            progress.update(len(chunk))
    return records, frames, ctrl_ms


def evaluate(
    controller="manual_mpc",
    scenario: str = "random_polygon",
    n_robots: int = 15,
    episodes: int = 100,
    seed: int = 100,
    num_envs: int | None = None,
    perturbation: str | None = None,
    level: float | None = None,
    record: list[int] | None = None,
    progress: bool = True,
    env_kwargs: dict | None = None,
    compensate_delay: bool = False,
    replicate: int = 0,
    **controller_overrides,
) -> EvalResult:
    """Evaluate a controller on ``episodes`` worlds of a scenario (SPEC §2 protocol).

    Args:
        controller: a name of ``make_controller`` or a tensordict module writing
            ``("agents","action")`` (its ``formulation`` attribute, if any, configures the env).
        scenario: scenario name, ``"custom"`` (pass ``env_kwargs={"robots": ..., "obstacles": ...}``)
            or a YAML world path.
        n_robots, episodes, seed: episode e is world ``(scenario, n_robots, seed, e)``.
        num_envs: worlds simulated in parallel (None = min(episodes, 16)); results do not depend
            on it.
        perturbation, level: robustness perturbation (``"noise"`` σ [m], ``"action_delay"`` or
            ``"param_delay"`` K [steps]).
        record: episode indices whose frames are kept (for GIFs).
        progress: show a tqdm bar.
        env_kwargs: extra ``make_env`` keywords.
        compensate_delay: with ``perturbation="action_delay"``, plan from the state the queued
            commands lead to (:class:`~srl_mpc_tensordict.perturbations.DelayCompensatedMPC`).
        replicate: ``WorldConfig.replicate`` of the env (0 = the worlds as drawn; r > 0 moves
            every start at the scale of rounding, to count the outcomes rounding decides).
        **controller_overrides: passed to ``make_controller``.
    """

    episodes = check_int("evaluate", "episodes", episodes, 1)
    n_robots = check_int("evaluate", "n_robots", n_robots, 1)
    name = controller if isinstance(controller, str) else getattr(controller, "name", "custom")
    if isinstance(controller, str):
        controller = make_controller(controller, **controller_overrides)
    elif controller_overrides:
        raise ValueError(f"evaluate: controller overrides {sorted(controller_overrides)} need a name")
    if num_envs is None:
        num_envs = min(episodes, 16)
    num_envs = check_int("evaluate", "num_envs", num_envs, 1)
    kwargs = dict(env_kwargs or {})
    if hasattr(controller, "env_kwargs"):  # a registry Controller: formulation and λ space
        env_kw = controller.env_kwargs()
    elif getattr(controller, "formulation", None) is not None:  # any other module with one
        env_kw = {"formulation": controller.formulation}
    else:
        env_kw = {}
    kwargs = {**env_kw, **kwargs}
    transforms = []
    if perturbation is not None:

        controller, transforms = make_perturbation(perturbation, level, controller, seed=seed,
                                                   compensate=compensate_delay)
    env = make_env(scenario, n_robots=n_robots, num_envs=num_envs, seed=seed,
                   transforms=transforms, **kwargs)
    if replicate:
        base = env.base_env
        base.world = dataclasses.replace(base.world, replicate=check_int("evaluate", "replicate",
                                                                         replicate, 0))
    check_guard_matches_env(controller, env.base_env)
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=episodes, desc=f"{name} {scenario} N={n_robots}", unit="ep", leave=False)
    try:
        records, frames, ctrl_ms = run_episodes(controller, env, list(range(episodes)),
                                                set(record or []), bar)
    finally:
        if bar is not None:
            bar.close()
    if compensate_delay and perturbation == "action_delay":
        name = f"{name}_comp"  # a different controller: never mixed up with the paper's protocol
    summary = summarize(records, name, str(scenario), env.base_env.n_robots, seed, ctrl_ms)
    if perturbation is not None:
        summary.update(perturbation=perturbation, level=level)
    return EvalResult(summary, records, frames)
