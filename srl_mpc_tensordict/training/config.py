"""Training configuration: one flat dataclass whose defaults are the paper's (SPEC §2, §5).

Every field is a command-line flag of ``lightning_jobs/train.py`` (``--frames-per-batch 1000``) and a
key of the optional YAML file (``--config FILE``); flags override the file, the file overrides the
defaults.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import os
import types
from dataclasses import dataclass, fields
from pathlib import Path

from ..config import Formulation, ParamSpace, RewardConfig
from ..seeds import HELD_OUT, PAPER_SEED, TEST_SEED, VALIDATION_SEEDS

# The scenarios a ``mix`` stage may name: every generated one of ``envs.scenarios.SCENARIOS``
# (not "custom", which takes the robots from a file). Spelled out so that reading a config does
# not import the env (torch, torchrl); a test keeps the two lists equal.
# The training collectors (``TrainConfig.collector``).
COLLECTORS = ("sync", "multisync", "ray", "multiasync")
TRAIN_SCENARIOS = ("random_polygon", "cross", "nonconvex", "circular", "traffic")


def _parse_cells(field: str, value: str, what: str, count: str,
                 example: str) -> list[tuple[str, int, int]]:
    """``"scenario:N:count,..."`` (``mix``, ``val_cells``) as (scenario, N, count) triples;
    a malformed part is refused with the field, the part and what is allowed."""
    out = []
    for part in value.split(","):
        fields = [x.strip() for x in part.split(":")]
        if len(fields) != 3:
            raise ValueError(f"TrainConfig: {field}={value!r}: {what} {part.strip()!r} must be "
                             f"'scenario:N:{count}', e.g. {example!r}")
        name, n, k = fields
        if name not in TRAIN_SCENARIOS:
            raise ValueError(f"TrainConfig: {field}={value!r}: scenario {name!r} is unknown; "
                             f"allowed: {list(TRAIN_SCENARIOS)}")
        try:
            n, k = int(n), int(k)
        except ValueError:
            raise ValueError(f"TrainConfig: {field}={value!r}: {what} {part.strip()!r} needs "
                             f"whole numbers for N and {count}") from None
        if n < 1 or k < 1:
            raise ValueError(f"TrainConfig: {field}={value!r}: {what} {part.strip()!r} needs "
                             f"N >= 1 and {count} >= 1")
        out.append((name, n, k))
    return out


@dataclass
class TrainConfig:
    """PPO on the polygon crowd (frames = robot steps).

    Attributes (units in brackets):
        frames: total robot-frames to train on (paper 10⁷).
        frames_per_batch: robot-frames per PPO batch (paper 1000), from all collector processes
            together; rounded up to whole world steps of every process (``steps_per_batch``).
        minibatch: robot-frames per PPO minibatch (paper 500); epochs: passes per batch (paper 3).
        gamma, gae_lambda: discount and GAE λ (0.99, 0.95).
        clip_epsilon, entropy_coeff, critic_coeff: ClipPPOLoss coefficients (0.2, 0.01, 1.0).
        entropy_coeff_final: an entropy schedule: the coefficient goes linearly from
            ``entropy_coeff`` at frame 0 to this value at ``frames`` (:meth:`entropy_coeff_at`;
            resumed runs carry on from their frame count). None = ``entropy_coeff`` throughout
            (the paper's loss).
        kl_to_init: weight of a KL(π_θ ‖ π_init) penalty on every minibatch, π_init being the
            frozen ``init_from`` policy (0 = off, the paper's loss). An anchor against the drift
            of long fine-tunes to low w_u; needs ``init_from``.
        lr, max_grad_norm: Adam learning rate and gradient clip norm (3e-4, 1.0).
        scenario, n_robots, num_envs: training worlds (random_polygon, 15 robots) batched per env.
        mix: a curriculum of training worlds, ``"scenario:N:batches,..."`` (e.g.
            ``"random_polygon:20:50,circular:20:25,random_polygon:40:25"``): the stages take
            turns in that order, each for its number of PPO batches, and the cycle repeats. Each
            turn starts a new collector on new worlds (its own env seed). Empty = ``scenario``
            and ``n_robots`` throughout (they still name the validation scenario and the run).
        seed: training seed (0; never a held-out family of ``srl_mpc_tensordict.seeds``).
        collector: ``"multisync"`` (``MultiSyncCollector`` with ``workers`` processes of
            ``num_envs`` worlds each, one thread each; 1.6–1.7× the robot-frames/s of one process
            on 2 cores), ``"sync"`` (one process, ``torchrl.collectors.Collector``) or ``"ray"``
            (TorchRL's ``RayCollector``: ``workers`` Ray actors of one CPU each, each a
            ``Collector`` of ``num_envs`` worlds; ``pip install -e ".[ray]"``), or
            ``"multiasync"`` (TorchRL's ``MultiAsyncCollector``: ``workers`` processes that keep
            collecting while the PPO update runs; each batch is one worker's ``num_envs`` worlds.
            The trainer's parameters are in shared memory, so a batch may hold steps from before
            and during an update; PPO's ratio to the stored log-probabilities accounts for it).
            multiasync changes what training sees and is not repeatable bit for bit, so it is
            an option, not the default; ``results/srl_mpc/README.md`` (Throughput) measures it.
        ray_address: the Ray cluster to join (``ray start --head`` prints it; ``"auto"`` = the
            one this machine belongs to); None = start a local Ray with this machine's cores.
        formulation: MPC formulation preset (``"default"`` / ``"literal"``); solver: MPC backend
            (the cvxpylayers layer); rollout_solver: the solver of the no-grad collection and
            validation rollouts (``"daqp"``, or ``"layer"`` for the layer's own).
        val_every: validate every this many batches (0 = never); val_first: also validate
            (and so export a policy and upload it) after this many batches, so that a short or
            stopped run has results in MLflow (0 = only every ``val_every``); val_episodes, val_robots,
            val_seed: validation episodes on their own seed family (a validation family, never
                the paper seed 100, the test family or the training seed).
        val_cells: validate on several cells at once, ``"scenario:N:episodes,..."`` (e.g.
            ``"random_polygon:40:12,traffic:15:12"``), each on ``val_seed``; the logged and
            checkpoint-selecting ``val/success`` is then the success over all their episodes,
            and each cell is logged on its own too. Empty = one cell (``scenario``,
            ``val_robots``, ``val_episodes``).
        val_draws: how often each validation world is rolled out (1 = once, as drawn). Draw r
            moves every start by about 1 µm (``WorldConfig.replicate`` r), so each cell's figures
            are the mean over the draws of the same worlds: at N = 40 rounding alone decides
            about 40 % of the outcomes, and the checkpoint kept on one draw is the one that draw
            favoured (``results/srl_mpc/README.md``). Costs ``val_draws`` times the validation
            time.
        ckpt_every: Lightning checkpoint every this many batches (resume points).
        collect_timeout_s: watchdog [s]: a collector that gives no batch (or does not take new
            weights) within this time is replaced by a new one, at most 3 times (0 = off).
        out_dir: checkpoints, exported policies and artifacts; tracking_uri, experiment, run_name:
            MLflow (default ``sqlite:///mlflow.db`` in the working directory).
        init_from: start from the weights of a policy file (fine-tuning, e.g. after a formulation
            change); None = fresh networks.
        threads: torch threads of the main process (1: on 2 shared cores, intra-op threads of
            the tiny networks and the env ops cost more in contention than they gain).
        ppo_threads: torch threads during the PPO update only (2: nothing else runs then, the
            multisync workers wait for the next batch; 1.5× faster PPO on the 2 cores). With
            ``multiasync`` the workers keep running, so the update takes at most the cores they
            leave (the cores this process may use, less ``workers``; at least 1).
        lambda0_w_p, lambda0_w_u, lambda0_d_safe: initial λ of every robot (paper: 1.0, 1.0,
            0.2 m; manual_mpc's 0.01, 10.0, 0.2 m makes the untrained policy equal manual_mpc).
            Stored in the exported policy, so evaluation starts robots from the same λ.
        reward_progress: reward per metre of progress towards the goal (0 = the paper's reward;
            see ``RewardConfig.progress``).
        lambda_frozen: comma-separated λ components held at their λ₀ (``"w_u"``, ``"w_p,w_u"``;
            empty = all three adapted, the paper). A frozen component's Λ is the single point λ₀,
            stored with the exported policy, so evaluation holds it too. The actor still samples
            that Δλ component: it has no effect, but enters the log-prob and the entropy bonus.
        lambda_high_w_p: the top of Λ for w_p (SPEC §5: 1.0). The shipped policy keeps w_p at
            1.0 whenever it can, so a wider box lets training find out whether it wants more.
            Stored with the exported policy, so evaluation clips to the same box.
        reward_barrier: what the safety log-barrier measures against: ``"own"`` d_safe (the
            paper) or ``"fixed"`` 0.2 m (see ``RewardConfig.barrier``).
        reward_timeout: one-off penalty when a training robot times out (0 = the paper's).
        reward_stall, reward_world_stall: per-step cost of a stalled training robot, and of every
            active robot of a world while any robot of it is stalled (0 = the paper's reward;
            see ``RewardConfig.stall``).
        init_log_scale: initial log-scale of the pre-tanh Δλ Gaussian of fresh networks (−1).
        detour: ``Formulation.detour`` of the training env and the exported policy (None = the
            preset's value: on for ``"default"``, off for ``"literal"``). The shipped weights
            were trained without it (``configs/srl_mpc_manual_init.yaml`` and
            ``srl_mpc_dsafe.yaml`` set ``false``).
        guard: ``Formulation.guard`` (the braking guard behind the MPC) of the training pipeline
            and the exported policy (None = the preset's value: on for ``"default"``, off for
            ``"literal"``). The shipped weights were trained without it (the three stage
            configs set ``false``).
        detour_keep_path, gsf_backend: ``Formulation.detour_keep_path`` and
            ``Formulation.gsf_backend`` of the training env and the exported policy, two speed
            options (None = the preset's value: off and ``"shapely"``).
        guard_fallback, detour_margin_m, static_d_safe_m: ``Formulation.guard_fallback``,
            ``Formulation.detour_margin_m`` and ``Formulation.static_d_safe_m`` of the training env
            and the exported policy, so that a policy trains with the controller it will run with,
            e.g. ``configs/variants/srl_mpc_guard_search_cap.yaml`` (None = the preset's value:
            ``"brake"``, 0.1 m and 0.15 m; this config cannot switch the static cap off).
    """

    frames: int = 10_000_000
    frames_per_batch: int = 1000
    minibatch: int = 500
    epochs: int = 3
    gamma: float = 0.99
    gae_lambda: float = 0.95
    clip_epsilon: float = 0.2
    entropy_coeff: float = 0.01
    entropy_coeff_final: float | None = None
    kl_to_init: float = 0.0
    critic_coeff: float = 1.0
    lr: float = 3e-4
    max_grad_norm: float = 1.0
    scenario: str = "random_polygon"
    n_robots: int = 15
    mix: str = ""
    num_envs: int = 8
    seed: int = 0
    collector: str = "multisync"
    workers: int = 2
    ray_address: str | None = None
    formulation: str = "default"
    solver: str = "moreau"
    rollout_solver: str = "daqp"
    val_every: int = 400
    val_first: int = 50
    val_episodes: int = 16
    val_robots: int = 15
    val_seed: int = 1000
    val_cells: str = ""
    val_draws: int = 1
    ckpt_every: int = 20
    collect_timeout_s: float = 300.0
    out_dir: str = "outputs/train"
    tracking_uri: str | None = None
    experiment: str = "srl-mpc-train"
    run_name: str | None = None
    threads: int = 1
    ppo_threads: int = 2
    init_from: str | None = None
    lambda0_w_p: float = 1.0
    lambda0_w_u: float = 1.0
    lambda0_d_safe: float = 0.2
    reward_progress: float = 0.0
    lambda_frozen: str = ""
    lambda_high_w_p: float = 1.0
    reward_barrier: str = "own"
    reward_timeout: float = 0.0
    reward_stall: float = 0.0
    reward_world_stall: float = 0.0
    init_log_scale: float = -1.0
    detour: bool | None = None
    guard: bool | None = None
    detour_keep_path: bool | None = None
    gsf_backend: str | None = None
    guard_fallback: str | None = None
    detour_margin_m: float | None = None
    static_d_safe_m: float | None = None

    def validates_at(self, batch: int) -> bool:
        """Whether training validates after its ``batch``-th batch (1-based)."""
        if not self.val_every:
            return False
        return batch % self.val_every == 0 or batch == self.val_first

    def __post_init__(self):
        positive = ("frames", "frames_per_batch", "minibatch", "epochs", "n_robots", "num_envs",
                    "workers", "ckpt_every", "threads", "ppo_threads", "val_episodes",
                    "val_robots", "val_draws")
        for name in positive:
            if getattr(self, name) < 1:
                raise ValueError(f"TrainConfig: {name}={getattr(self, name)} must be >= 1")
        if self.collector not in COLLECTORS:
            raise ValueError(f"TrainConfig: collector={self.collector!r} is not allowed; "
                             f"allowed: {', '.join(map(repr, COLLECTORS))}")
        for name in ("gamma", "gae_lambda"):
            if not 0 < getattr(self, name) <= 1:
                raise ValueError(f"TrainConfig: {name}={getattr(self, name)} must be in (0, 1]")

        if self.seed in HELD_OUT:
            raise ValueError(f"TrainConfig: seed={self.seed} is a held-out family (validation "
                             f"{list(VALIDATION_SEEDS)}, paper {PAPER_SEED}, test {TEST_SEED}); "
                             "training draws its worlds from any other seed (default 0)")
        if self.val_seed in (PAPER_SEED, TEST_SEED) or self.val_seed == self.seed:
            raise ValueError(f"TrainConfig: val_seed={self.val_seed} must be a validation family "
                             f"(e.g. {list(VALIDATION_SEEDS)}), not the paper seed {PAPER_SEED}, "
                             f"the test family {TEST_SEED} or the training seed {self.seed}")
        if not self.collect_timeout_s >= 0:
            raise ValueError(f"TrainConfig: collect_timeout_s={self.collect_timeout_s} must be "
                             ">= 0 (0 = no watchdog)")
        for name in ("val_every", "val_first"):
            if getattr(self, name) < 0:
                raise ValueError(f"TrainConfig: {name}={getattr(self, name)} must be >= 0")
        if self.entropy_coeff_final is not None and not self.entropy_coeff_final >= 0:
            raise ValueError(f"TrainConfig: entropy_coeff_final={self.entropy_coeff_final} must "
                             "be >= 0 (None = entropy_coeff throughout)")
        if not self.kl_to_init >= 0:
            raise ValueError(f"TrainConfig: kl_to_init={self.kl_to_init} must be >= 0 (0 = off)")
        if self.kl_to_init > 0 and not self.init_from:
            raise ValueError(f"TrainConfig: kl_to_init={self.kl_to_init} needs init_from (the "
                             "policy file it anchors to); init_from is not set")
        if not -5.0 <= self.init_log_scale <= 0.0:
            raise ValueError(f"TrainConfig: init_log_scale={self.init_log_scale} must be in "
                             "[-5, 0] (the actor's log-scale clamp)")
        if not isinstance(self.lambda_frozen, str):
            raise TypeError(f"TrainConfig: lambda_frozen={self.lambda_frozen!r} must be a "
                             "comma-separated string, e.g. 'w_u' or 'w_p,w_u'")
        if not (math.isfinite(float(self.lambda_high_w_p)) and self.lambda_high_w_p > 0):
            raise ValueError(f"TrainConfig: lambda_high_w_p={self.lambda_high_w_p} must be a "
                             "finite number > 0 (the top of Λ for w_p; SPEC §5: 1.0)")
        try:
            self.param_space()
        except ValueError as err:
            raise ValueError(f"TrainConfig: lambda0_* / lambda_frozen / lambda_high_w_p: "
                             f"{err}") from None
        self.stages()  # a malformed mix is refused here
        try:
            self.formulation_preset()
        except ValueError as err:
            raise ValueError(f"TrainConfig: formulation / detour / guard / detour_keep_path / "
                             f"gsf_backend / guard_fallback / detour_margin_m / static_d_safe_m: "
                             f"{err}") from None
        self.validation_cells()  # and malformed validation cells
        try:
            self.reward_config()
        except ValueError as err:
            raise ValueError(f"TrainConfig: reward_* (RewardConfig field names): {err}") from None

    def param_space(self):
        """The λ space of training: SPEC §5's box and increments, initial λ from ``lambda0_*``,
        the top of w_p from ``lambda_high_w_p``."""

        names = ("w_p", "w_u", "d_safe")
        frozen = [x.strip() for x in self.lambda_frozen.split(",") if x.strip()]
        unknown = sorted(set(frozen) - set(names))
        if unknown:
            raise ValueError(f"lambda_frozen={self.lambda_frozen!r} names {unknown}; allowed: "
                             f"comma-separated {list(names)}")
        initial = (self.lambda0_w_p, self.lambda0_w_u, self.lambda0_d_safe)
        spec = ParamSpace()
        top = (float(self.lambda_high_w_p), *spec.high[1:])
        low = tuple(x if n in frozen else lo for n, x, lo in zip(names, initial, spec.low))
        high = tuple(x if n in frozen else hi for n, x, hi in zip(names, initial, top))
        return ParamSpace(initial=initial, low=low, high=high)

    def stages(self) -> list[tuple[str, int, int]]:
        """The curriculum of ``mix`` as (scenario, N, batches) stages; one stage of
        (``scenario``, ``n_robots``) without a mix."""
        if not self.mix.strip():
            return [(self.scenario, self.n_robots, 1)]
        return _parse_cells("mix", self.mix, "stage", "batches", "random_polygon:20:50")

    def validation_cells(self) -> list[tuple[str, int, int]]:
        """The validation cells as (scenario, N, episodes): ``val_cells``, or the one cell
        (``scenario``, ``val_robots``, ``val_episodes``) without it."""
        if not self.val_cells.strip():
            return [(self.scenario, self.val_robots, self.val_episodes)]
        return _parse_cells("val_cells", self.val_cells, "cell", "episodes",
                            "random_polygon:40:12")

    def stage_at(self, batch: int) -> tuple[int, str, int]:
        """(turn, scenario, N) of the 0-based PPO batch ``batch``; ``turn`` counts the stage
        turns before it (always 0 without a mix)."""
        if not self.mix.strip():
            return 0, self.scenario, self.n_robots
        stages = self.stages()
        cycle, rest = divmod(int(batch), sum(k for *_, k in stages))
        for j, (name, n, k) in enumerate(stages):
            if rest < k:
                return cycle * len(stages) + j, name, n
            rest -= k
        raise AssertionError("unreachable")

    def formulation_preset(self):
        """The training env's :class:`~srl_mpc_tensordict.config.Formulation`."""

        extra = {k: bool(getattr(self, k)) for k in ("detour", "guard", "detour_keep_path")
                 if getattr(self, k) is not None}
        for k in ("gsf_backend", "guard_fallback"):
            if getattr(self, k) is not None:
                extra[k] = str(getattr(self, k))
        for k in ("detour_margin_m", "static_d_safe_m"):
            if getattr(self, k) is not None:
                extra[k] = float(getattr(self, k))
        return Formulation.preset(self.formulation, **extra)

    def reward_config(self):

        return RewardConfig(progress=self.reward_progress, barrier=self.reward_barrier,
                            timeout=self.reward_timeout, stall=self.reward_stall,
                            world_stall=self.reward_world_stall)

    @property
    def remote_workers(self) -> bool:
        """Whether the collector runs its envs in worker processes (or Ray actors) that must be
        sent the policy's new weights after every update: every collector but ``sync``."""
        return self.collector != "sync"

    @property
    def ppo_threads_used(self) -> int:
        """The torch threads of the PPO update: ``ppo_threads``, with ``multiasync`` at most the
        cores its collecting workers leave (at least 1)."""
        if self.collector != "multiasync":
            return self.ppo_threads
        cores = (len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity")
                 else os.cpu_count() or 1)
        return max(1, min(self.ppo_threads, cores - self.workers))

    @property
    def collector_processes(self) -> int:
        """Processes that collect a batch: ``workers`` for ``multisync`` and ``ray``, else 1
        (``multiasync``'s ``workers`` processes each collect whole batches)."""
        return self.workers if self.collector in ("multisync", "ray") else 1

    def steps_for(self, n_robots: int) -> int:
        """World steps each collector process takes per batch of worlds of ``n_robots``:
        ceil(frames_per_batch / (processes · num_envs · n_robots))."""
        per_step = self.collector_processes * self.num_envs * n_robots
        return -(-self.frames_per_batch // per_step)

    @property
    def steps_per_batch(self) -> int:
        """``steps_for(n_robots)``."""
        return self.steps_for(self.n_robots)

    @property
    def robot_frames_per_batch(self) -> int:
        """Robot-frames per PPO batch (≥ ``frames_per_batch``; one chunk from each process)."""
        return self.steps_per_batch * self.num_envs * self.n_robots * self.collector_processes

    @property
    def total_batches(self) -> int:
        """PPO batches until ``frames`` (following the curriculum of ``mix``; without one, its
        single stage: ceil(frames / robot_frames_per_batch))."""
        per = [(self.steps_for(n) * self.num_envs * n * self.collector_processes, k)
               for _, n, k in self.stages()]
        cycle_frames, cycle_batches = sum(f * k for f, k in per), sum(k for _, k in per)
        full, left = divmod(self.frames, cycle_frames)
        batches = full * cycle_batches
        for f, k in per:
            if left <= 0:
                break
            take = min(k, -(-left // f))
            batches, left = batches + take, left - take * f
        return batches

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    def section(self, name: str) -> types.SimpleNamespace:
        """One section's values under the section's own keys (``cfg.section("reward").stall``
        is ``cfg.reward_stall``; sections: :data:`SECTIONS`)."""
        if name not in SECTIONS:
            raise ValueError(f"TrainConfig.section: name={name!r} is unknown; allowed: "
                             f"{list(SECTIONS)}")
        return types.SimpleNamespace(**flat_to_nested(self.to_dict())[name])

    def entropy_coeff_at(self, frames: int) -> float:
        """The entropy coefficient after ``frames`` robot-frames: ``entropy_coeff`` without a
        schedule, else linear from ``entropy_coeff`` (frame 0) to ``entropy_coeff_final``
        (``self.frames`` and beyond)."""
        if self.entropy_coeff_final is None:
            return self.entropy_coeff
        t = min(max(frames, 0) / self.frames, 1.0)
        return self.entropy_coeff + t * (self.entropy_coeff_final - self.entropy_coeff)

    def to_nested(self) -> dict:
        """The config as a nested mapping: sections ppo, collector, task, reward, formulation,
        run (``configs/*.yaml``'s format; :func:`nested_to_flat` reads it back)."""
        return flat_to_nested(self.to_dict())


# The sections of a nested config file, and the TrainConfig field each key names. A key of a
# section is the field's name, less the section's prefix where the field has one
# (``reward: {progress: 1.0}`` is ``reward_progress``).
SECTIONS: dict[str, tuple[str, ...]] = {
    "ppo": ("frames", "frames_per_batch", "minibatch", "epochs", "gamma", "gae_lambda",
            "clip_epsilon", "entropy_coeff", "entropy_coeff_final", "kl_to_init", "critic_coeff",
            "lr", "max_grad_norm", "init_log_scale", "init_from", "ppo_threads"),
    "collector": ("collector", "workers", "num_envs", "ray_address", "collect_timeout_s",
                  "threads"),
    "task": ("scenario", "n_robots", "mix", "seed", "lambda0_w_p", "lambda0_w_u", "lambda0_d_safe",
             "lambda_frozen", "lambda_high_w_p"),
    "reward": ("reward_progress", "reward_barrier", "reward_timeout", "reward_stall",
               "reward_world_stall"),
    "formulation": ("formulation", "solver", "rollout_solver", "detour", "guard",
                    "detour_keep_path", "gsf_backend", "guard_fallback", "detour_margin_m",
                    "static_d_safe_m"),
    "run": ("val_every", "val_first", "val_episodes", "val_robots", "val_seed", "val_cells",
            "val_draws", "ckpt_every",
            "out_dir", "tracking_uri", "experiment", "run_name"),
}


def _section_key(section: str, field_name: str) -> str:
    prefix = section + "_"
    if section == "formulation" and field_name == "formulation":
        return "preset"
    return field_name.removeprefix(prefix)


def nested_to_flat(mapping: dict, where: str = "config") -> dict:
    """TrainConfig field values from a config mapping: nested (``{ppo: {lr: 3e-4}, ...}``, the
    format of ``configs/``) or flat (``{lr: 3e-4}``, the format before sections; both may mix).
    Unknown sections and keys are refused with the known ones."""
    known = {f.name for f in fields(TrainConfig)}
    flat: dict = {}
    for key, value in mapping.items():
        if key in SECTIONS and isinstance(value, dict):
            names = {_section_key(key, f): f for f in SECTIONS[key]}
            for sub, v in value.items():
                if sub not in names:
                    raise ValueError(f"{where}: unknown key {key}.{sub}; allowed in {key}: "
                                     f"{sorted(names)}")
                flat[names[sub]] = v
        elif key in known:
            flat[key] = value
        else:
            raise ValueError(f"{where}: unknown key {key!r}; allowed: the sections "
                             f"{sorted(SECTIONS)} or TrainConfig fields {sorted(known)}")
    return flat


def flat_to_nested(values: dict) -> dict:
    """The nested form of TrainConfig field values (the inverse of :func:`nested_to_flat`)."""
    out: dict = {}
    for section, names in SECTIONS.items():
        sub = {_section_key(section, f): values[f] for f in names if f in values}
        if sub:
            out[section] = sub
    return out


def _flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def _parse_bool(text: str) -> bool:
    value = text.strip().lower()
    if value in ("1", "true", "yes", "on"):
        return True
    if value in ("0", "false", "no", "off"):
        return False
    raise argparse.ArgumentTypeError(f"{text!r} is not a boolean; allowed: true/false, yes/no, 1/0")


def build_parser(parser: argparse.ArgumentParser | None = None) -> argparse.ArgumentParser:
    """An argparse parser with one flag per :class:`TrainConfig` field (default from the class)."""
    p = parser or argparse.ArgumentParser()
    for f in fields(TrainConfig):
        default = f.default
        kind = type(default) if default is not None else str
        if "bool" in str(f.type):
            kind = _parse_bool
        elif default is None and "float" in str(f.type):
            kind = float
        help_ = f"default: {default!r}"
        if f.name == "collector":
            help_ += f"; one of {', '.join(COLLECTORS)}"
        p.add_argument(_flag(f.name), dest=f.name, type=kind, default=None, help=help_)
    return p


def config_from_args(args: argparse.Namespace, config_file: str | None = None) -> TrainConfig:
    """Defaults ← YAML file ← flags given on the command line."""
    values: dict = {}
    if config_file:
        import yaml

        path = Path(config_file)
        if not path.is_file():
            raise FileNotFoundError(f"--config={config_file!r} does not exist")
        loaded = yaml.safe_load(path.read_text()) or {}
        if not isinstance(loaded, dict):
            raise ValueError(f"--config={config_file!r} must hold a mapping of TrainConfig fields")
        values.update(nested_to_flat(loaded, where=f"--config={config_file!r}"))
    for f in fields(TrainConfig):
        v = getattr(args, f.name, None)
        if v is not None:
            values[f.name] = v
    return TrainConfig(**values)


if __name__ == "__main__":  # python -m srl_mpc_tensordict.training.config OLD.yaml > NEW.yaml
    import sys

    import yaml

    if len(sys.argv) != 2:
        raise SystemExit("usage: python -m srl_mpc_tensordict.training.config CONFIG.yaml "
                         "(prints it in sections)")
    raw = yaml.safe_load(Path(sys.argv[1]).read_text()) or {}
    values = nested_to_flat(raw, where=sys.argv[1])
    TrainConfig(**values)  # refuse what the job would refuse
    print(yaml.safe_dump(flat_to_nested(values), sort_keys=False), end="")
