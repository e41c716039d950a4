"""Training SARL in our env (SPEC §11): imitation from ORCA, then TD(0) value learning.

CrowdNav's two stages (``crowd_nav/train.py``, ``utils/trainer.py``, ``utils/explorer.py``), on
TorchRL's replay buffer, value estimator and target update:

1. **Imitation.** ORCA drives ``il_episodes`` robot-episodes. Each state a robot visits gets its
   discounted return Σ_{t ≥ i} γ̄^{t−i}·r_t as value target (CrowdNav's ``update_memory`` with
   ``imitation_learning=True``), γ̄ = γ^{Δt·v_pref}; the value network fits them for
   ``il_epochs`` epochs (SGD, lr ``il_lr``, momentum 0.9, batches of ``batch_size``).
2. **Reinforcement.** SARL itself drives, ε-greedy (``epsilon_start`` → ``epsilon_end``
   linearly over ``epsilon_decay_episodes`` robot-episodes); every transition
   (s, r, s′, terminated) goes into a ``TensorDictReplayBuffer(LazyTensorStorage(replay_size))``.
   After each round of worlds, ``train_batches`` batches per finished robot-episode regress
   V(s) on r + γ̄·V_target(s′) (:class:`~..modules.baselines.sarl.SARLValueLoss`, a
   ``TD0Estimator``), SGD lr ``rl_lr``; ``HardUpdate`` copies the target every
   ``target_update_episodes`` robot-episodes (rounded to whole rounds).

Adaptations (ours):

- an episode is one world of ``n_robots`` robots; each robot's trajectory is one of CrowdNav's
  episodes, its "humans" the robots it senses and the obstacle parts (``SARLPolicy``);
- the reward is CrowdNav's on what our env measures: +1 on arrival, −0.25 on a collision, else
  (d − 0.2)·0.5·Δt when the polygon gap d to the nearest object (``nearest_distance``) is below
  0.2 m. CrowdNav's discs give the disc gap; the lookahead still judges actions with discs;
- a robot's last step before a timeout (the env's 500-step limit) is not terminal: its target
  bootstraps on V_target(s′), CrowdNav's truncation at its time limit counts it as terminal.

Everything is seeded: ORCA and ε-greedy episodes are worlds ``(scenario, n_robots, seed, e)``
with e counting up over the run; the ε draws come from the policy's own generator.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import torch
from tensordict import TensorDict

from .. import keys as K
from ..config import check_int
from ..envs import make_env
from ..evaluation.runner import run_episodes
from ..modules.baselines.orca import OrcaController
from ..modules.baselines.sarl import (
    MASK,
    ROWS,
    SARLPolicy,
    SARLValueLoss,
    SARLValueNetwork,
    rotate,
    scene_states,
)
from ..seeds import HELD_OUT


@dataclass
class SARLTrainConfig:
    """SARL training (CrowdNav's defaults; counts are robot-episodes as in CrowdNav).

    Attributes:
        scenario, n_robots, num_envs: training worlds (random_polygon, 10 robots, 8 in parallel).
        seed: training seed family (never a held-out one of ``srl_mpc_tensordict.seeds``).
        il_episodes, il_epochs, il_lr: imitation stage (3000, 50, 0.01).
        rl_episodes: reinforcement robot-episodes (CrowdNav ``train_episodes`` 10000; 4000 here,
            the end of its ε schedule). epsilon_start, epsilon_end, epsilon_decay_episodes: the
            ε-greedy schedule (0.5 → 0.1 over 4000).
        rl_lr, momentum: SGD of the RL stage (0.001, 0.9).
        replay_size, batch_size: replay buffer capacity and batch (100k, 100).
        train_batches: optimiser steps per finished robot-episode (CrowdNav: 100 per episode).
        target_update_episodes: target copy period (50).
        gamma, v_pref_mps: CrowdNav's γ (0.9) and preferred speed (1 m/s).
        sensing_range_m, max_neighbors: what a robot reads (SPEC §9 range 3 m; 5 nearest,
            CrowdNav's 5 humans).
        val_every, val_episodes, val_robots, val_seed: greedy validation every this many rounds
            (0 = never) on the validation family.
    """

    scenario: str = "random_polygon"
    n_robots: int = 10
    num_envs: int = 8
    seed: int = 0
    il_episodes: int = 3000
    il_epochs: int = 50
    il_lr: float = 0.01
    rl_episodes: int = 4000
    epsilon_start: float = 0.5
    epsilon_end: float = 0.1
    epsilon_decay_episodes: int = 4000
    rl_lr: float = 0.001
    momentum: float = 0.9
    replay_size: int = 100_000
    batch_size: int = 100
    train_batches: int = 100
    target_update_episodes: int = 50
    gamma: float = 0.9
    v_pref_mps: float = 1.0
    sensing_range_m: float = 3.0
    max_neighbors: int = 5
    val_every: int = 10
    val_episodes: int = 16
    val_robots: int = 15
    val_seed: int = 1000

    def __post_init__(self):
        for name in ("n_robots", "num_envs", "il_episodes", "il_epochs", "rl_episodes",
                     "epsilon_decay_episodes", "replay_size", "batch_size", "train_batches",
                     "target_update_episodes", "max_neighbors", "val_episodes", "val_robots"):
            check_int("SARLTrainConfig", name, getattr(self, name), 0 if "episodes" in name
                      and name != "val_episodes" else 1)
        check_int("SARLTrainConfig", "val_every", self.val_every, 0)
        if self.seed in HELD_OUT:
            raise ValueError(f"SARLTrainConfig: seed={self.seed} is a held-out family "
                             f"{HELD_OUT}; train on any other seed")
        if self.val_seed in HELD_OUT[2:]:
            raise ValueError(f"SARLTrainConfig: val_seed={self.val_seed} is the paper or test "
                             f"family; validate on 1000 or 2000")
        for name in ("epsilon_start", "epsilon_end"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"SARLTrainConfig: {name}={getattr(self, name)} must be in [0, 1]")
        for name in ("il_lr", "rl_lr", "gamma", "v_pref_mps", "sensing_range_m"):
            if not getattr(self, name) > 0:
                raise ValueError(f"SARLTrainConfig: {name}={getattr(self, name)} must be > 0")

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @property
    def robot_episodes_per_round(self) -> int:
        return self.n_robots * self.num_envs

    @property
    def il_rounds(self) -> int:
        return math.ceil(self.il_episodes / self.robot_episodes_per_round)

    @property
    def total_rounds(self) -> int:
        return self.il_rounds + math.ceil(self.rl_episodes / self.robot_episodes_per_round)


class _Recorder:
    """Records SARL's view of every step of ``run_episodes`` (its ``callback``): per step the
    rotated rows and mask of each robot before and after the step, the reward, and whether the
    robot was driving and ended."""

    def __init__(self, reader: SARLPolicy):
        self.reader = reader
        self.steps: list[dict] = []
        self._prev = None

    def start(self):
        self.steps, self._prev = [], None

    def _rows(self, td):
        scene, _ = self.reader.scene(td)
        ego, nb, mask = scene_states(scene, self.reader.sensing_range_m,
                                     self.reader.max_neighbors, self.reader.v_pref)
        return rotate(ego, nb).float(), mask

    def __call__(self, td):
        nxt = td.get("next")
        cur = self._prev if self._prev is not None else self._rows(td)
        after = self._rows(nxt)
        self._prev = after
        b, n = td.get(K.ARRIVED).shape[:2]
        was = ~(td.get(K.ARRIVED) | td.get(K.COLLIDED)).reshape(b, n)
        arrived = nxt.get(K.ARRIVED).reshape(b, n) & was
        collided = nxt.get(K.COLLIDED).reshape(b, n) & was
        gap = nxt.get(K.NEAREST_DISTANCE).reshape(b, n).float()
        dt = self.reader.limits.dt_s
        r = torch.where(gap < 0.2, (gap - 0.2) * 0.5 * dt, torch.zeros_like(gap))
        r = torch.where(arrived, torch.ones_like(r), r)
        r = torch.where(collided, torch.full_like(r, -0.25), r)
        self.steps.append({"rows": cur[0], "mask": cur[1], "next_rows": after[0],
                           "next_mask": after[1], "reward": r, "active": was,
                           "terminated": arrived | collided})


def discounted_returns(reward: torch.Tensor, terminated: torch.Tensor, active: torch.Tensor,
                       discount: float) -> torch.Tensor:
    """Per robot, G_t = r_t + γ̄·G_{t+1} over its own driving steps (0 after its last one).

    Args:
        reward, terminated, active: (T, ...) per step; discount: γ̄.

    Returns:
        (T, ...) returns (0 where not active).
    """
    g = torch.zeros_like(reward[0])
    out = torch.zeros_like(reward)
    for t in range(reward.shape[0] - 1, -1, -1):
        g = torch.where(terminated[t], reward[t], reward[t] + discount * g)
        g = torch.where(active[t], g, torch.zeros_like(g))
        out[t] = g
    return out


class SARLTrainer:
    """The two stages round by round (one round = ``num_envs`` worlds run to their end);
    :meth:`round` advances one round and returns its metrics. State for a resume:
    :meth:`state_dict` / :meth:`load_state_dict` (weights, optimiser, replay buffer, counters)."""

    def __init__(self, cfg: SARLTrainConfig):
        from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
        from torchrl.data.replay_buffers.samplers import RandomSampler
        from torchrl.objectives import HardUpdate

        self.cfg = cfg
        self.network = SARLValueNetwork()
        self.policy = SARLPolicy(network=self.network, sensing_range_m=cfg.sensing_range_m,
                                 max_neighbors=cfg.max_neighbors, v_pref=cfg.v_pref_mps,
                                 gamma=cfg.gamma, epsilon=cfg.epsilon_start, seed=cfg.seed)
        self.reader = SARLPolicy(network=self.network, sensing_range_m=cfg.sensing_range_m,
                                 max_neighbors=cfg.max_neighbors, v_pref=cfg.v_pref_mps)
        self.orca = OrcaController(neighbor_dist_m=cfg.sensing_range_m)
        self.env = make_env(cfg.scenario, n_robots=cfg.n_robots, num_envs=cfg.num_envs,
                            seed=cfg.seed)
        self.loss = SARLValueLoss(self.network, gamma=cfg.gamma,
                                  dt=self.policy.limits.dt_s, v_pref=cfg.v_pref_mps)
        self.discount = self.loss.discount
        per_round = cfg.robot_episodes_per_round
        self.updater = HardUpdate(self.loss, value_network_update_interval=max(
            1, round(cfg.target_update_episodes / per_round)))
        self.buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(cfg.replay_size),
                                             sampler=RandomSampler(), batch_size=cfg.batch_size)
        self.generator = torch.Generator().manual_seed(cfg.seed)
        self.optimizer = torch.optim.SGD(self.network.parameters(), lr=cfg.il_lr,
                                         momentum=cfg.momentum)
        self.rounds_done = 0
        self.episodes_run = 0  # world-episodes drawn so far (the next world index)
        self.robot_episodes = {"il": 0, "rl": 0}
        self.recorder = _Recorder(self.reader)

    # --------------------------------------------------------------------------- rounds
    @property
    def stage(self) -> str:
        return "il" if self.rounds_done < self.cfg.il_rounds else "rl"

    @property
    def done(self) -> bool:
        return self.rounds_done >= self.cfg.total_rounds

    @property
    def ready_to_validate(self) -> bool:
        """Validation means something once the imitation stage has fitted the network."""
        return self.rounds_done >= self.cfg.il_rounds

    def progress(self) -> tuple[int, int, str]:
        """(robot-episodes run, robot-episodes in all, unit) for the progress bar."""
        per = self.cfg.robot_episodes_per_round
        return self.rounds_done * per, self.cfg.total_rounds * per, "robot-ep"

    def epsilon(self) -> float:
        c = self.cfg
        frac = min(1.0, self.robot_episodes["rl"] / max(c.epsilon_decay_episodes, 1))
        return c.epsilon_start + frac * (c.epsilon_end - c.epsilon_start)

    def _collect(self, controller) -> dict:
        b = self.cfg.num_envs
        episodes = list(range(self.episodes_run, self.episodes_run + b))
        self.episodes_run += b
        self.recorder.start()
        records, _, _ = run_episodes(controller, self.env, episodes, callback=self.recorder)
        steps = self.recorder.steps
        data = {k: torch.stack([s[k] for s in steps]) for k in steps[0]}  # (T, B, N, ...)
        outcomes = [r["outcome"] for r in records]
        stats = {f"train/{o}": outcomes.count(o) / len(outcomes)
                 for o in ("success", "collision", "timeout")}
        stats["train/robot_arrivals"] = float(sum(r["arrived"] for r in records)) / (
            b * self.cfg.n_robots)
        return data, stats

    def round(self) -> dict:
        """Run one round (collection and updates); returns its metrics."""
        stage = self.stage
        if stage == "il":
            data, stats = self._collect(self.orca)
            ret = discounted_returns(data["reward"], data["terminated"], data["active"],
                                     self.discount)
            sel = data["active"]
            self.buffer.extend(TensorDict({ROWS: data["rows"][sel], MASK: data["mask"][sel],
                                           "value_target": ret[sel].unsqueeze(-1)},
                                          batch_size=[int(sel.sum())]))
            self.robot_episodes["il"] += self.cfg.robot_episodes_per_round
            self.rounds_done += 1
            if self.rounds_done == self.cfg.il_rounds:
                stats.update(self.imitate())
        else:
            self.policy.epsilon = self.epsilon()
            data, stats = self._collect(self.policy)
            stats["train/epsilon"] = self.policy.epsilon
            if self.robot_episodes["rl"] == 0:  # the IL memory is not RL's (other targets)
                self.buffer.empty()
            sel = data["active"]
            term = data["terminated"][sel].unsqueeze(-1)
            self.buffer.extend(TensorDict({
                ROWS: data["rows"][sel], MASK: data["mask"][sel],
                "next": {ROWS: data["next_rows"][sel], MASK: data["next_mask"][sel],
                         "reward": data["reward"][sel].unsqueeze(-1), "terminated": term,
                         "done": term}}, batch_size=[int(sel.sum())]))
            self.robot_episodes["rl"] += self.cfg.robot_episodes_per_round
            self.rounds_done += 1
            stats.update(self.reinforce(self.cfg.train_batches * self.cfg.robot_episodes_per_round))
        stats["train/stage_rl"] = float(stage == "rl")
        stats["train/robot_episodes"] = float(sum(self.robot_episodes.values()))
        return stats

    def _set_lr(self, lr: float) -> None:
        for group in self.optimizer.param_groups:
            group["lr"] = lr

    def imitate(self) -> dict:
        """Fit V to the imitation returns in the buffer for ``il_epochs`` epochs."""
        self._set_lr(self.cfg.il_lr)
        storage = self.buffer[: len(self.buffer)]
        n, bs = len(storage), self.cfg.batch_size
        losses = []
        for _ in range(self.cfg.il_epochs):
            perm = torch.randperm(n, generator=self.generator)
            for i in range(0, n, bs):
                batch = storage[perm[i:i + bs]]
                value = self.network(batch.get(ROWS), batch.get(MASK))
                loss = torch.nn.functional.mse_loss(value, batch.get("value_target"))
                self.optimizer.zero_grad()
                loss.backward()
                self.optimizer.step()
                losses.append(float(loss.detach()))
        self.updater.init_()  # the target starts from the imitated weights
        return {"train/il_loss": sum(losses[-max(1, n // bs):]) / max(1, min(len(losses), n // bs)),
                "train/il_states": float(n)}

    def reinforce(self, batches: int) -> dict:
        """``batches`` TD(0) steps on replay samples; the target copy every few rounds."""
        self._set_lr(self.cfg.rl_lr)
        losses = []
        for _ in range(batches):
            out = self.loss(self.buffer.sample())
            self.optimizer.zero_grad()
            out["loss_value"].backward()
            self.optimizer.step()
            losses.append(float(out["loss_value"]))
        self.updater.step()
        return {"train/td_loss": sum(losses) / max(len(losses), 1),
                "train/replay": float(len(self.buffer))}

    # --------------------------------------------------------------------------- state
    def state_dict(self) -> dict:
        return {"network": self.network.state_dict(), "loss": self.loss.state_dict(),
                "optimizer": self.optimizer.state_dict(), "buffer": self.buffer.state_dict(),
                "rounds_done": self.rounds_done, "episodes_run": self.episodes_run,
                "robot_episodes": dict(self.robot_episodes),
                "generator": self.generator.get_state(), "eps_generator": self.policy._gen.get_state()}

    def load_state_dict(self, state: dict) -> None:
        self.network.load_state_dict(state["network"])
        self.loss.load_state_dict(state["loss"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.buffer.load_state_dict(state["buffer"])
        self.rounds_done = int(state["rounds_done"])
        self.episodes_run = int(state["episodes_run"])
        self.robot_episodes = dict(state["robot_episodes"])
        self.generator.set_state(state["generator"])
        self.policy._gen.set_state(state["eps_generator"])

    def export(self) -> dict:
        """The deployable policy file's contents (``make_controller("sarl", checkpoint=...)``)."""
        return {"algo": "sarl", "state_dict": self.network.state_dict(),
                "options": {"sensing_range_m": self.cfg.sensing_range_m,
                            "max_neighbors": self.cfg.max_neighbors,
                            "v_pref": self.cfg.v_pref_mps, "gamma": self.cfg.gamma},
                "config": self.cfg.to_dict()}

    def controller(self):
        """The current network as a greedy controller (shares the weights)."""
        return SARLPolicy(network=self.network, sensing_range_m=self.cfg.sensing_range_m,
                          max_neighbors=self.cfg.max_neighbors, v_pref=self.cfg.v_pref_mps,
                          gamma=self.cfg.gamma)
