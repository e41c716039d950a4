"""Training RL-RVO in our env (SPEC §11; reference ``hanruihua/rl_rvo_nav``): PPO on the RVO
features, with a two-stage curriculum.

The pipeline is TorchRL's:

- :class:`RVOPerception`, a transform on the project env, writes each robot's RVO observation
  (``rl_rvo.OWN`` / ``FEATURES_KEY`` / ``MASK``, and the world-frame discs the reward needs) at
  every reset and step, and replaces the env's reward by the reference's RVO-shaped reward of
  the omni command the robot took (``rl_rvo.rvo_reward``, plus ``collision_reward`` /
  ``arrival_reward``);
- the policy is a ``ProbabilisticActor`` (``IndependentNormal`` over the increment a, tanh mean,
  state-independent log-std) followed by :class:`RVOCommand` (omni v + 0.5·a → (v, ω) by the
  heading controller); the critic a ``TensorDictModule`` on the same encoder;
- a ``torchrl.collectors.Collector`` gathers ``frames_per_batch`` robot-frames; ``GAE`` (γ 0.99,
  λ 0.97) and ``ClipPPOLoss`` (clip 0.2, no entropy bonus) on the multi-agent keys, active robot
  frames only.

Curriculum: stage 1 ``stage1_frames`` robot-frames of ``stage1_robots`` robots on the
``stage1_scenario`` (the reference: 4 robots on a circle, 5·10⁵), then ``stage2_frames`` of
``stage2_robots`` in ``stage2_scenario`` (10 random robots, 10⁷).

Adaptations (ours): robots and obstacle parts are discs of their circumscribed radius; the
neighbour region is the SPEC §9 sensing range (3 m; the reference's is 4 m); the desired
velocity is the one the other holonomic baselines use (1 m/s towards the goal, tapering within
1 m of it); the collector's worlds respawn robots that collide or time out (``mode="training"``),
where the reference restarts whole episodes; one Adam with two learning rates (actor head and
log-std ``lr_policy``; critic head and the shared encoder ``lr_value``), where the reference
steps two optimisers that share the encoder.
"""

from __future__ import annotations

import dataclasses
import math
import typing
from dataclasses import dataclass

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictModuleBase, TensorDictSequential
from torchrl.data import Categorical, Composite, Unbounded
from torchrl.envs import Transform

from .. import keys as K
from ..config import Formulation, check_int
from ..envs import make_env
from ..modules.baselines import rl_rvo as R
from ..modules.baselines.heading import HolonomicBaseline, holonomic_to_unicycle
from ..seeds import HELD_OUT


class RVOPerception(Transform):
    """RL-RVO's observation and reward as a transform (see the module docstring).

    Args:
        sensing_range_m, keep: what a robot reads. reward_parameter: the reference's p1..p8.
        limits: robot limits (for the scene reader).
        radius_exp_m, order, decimals: the observation's conventions (``rl_rvo.rvo_inputs``).
        pref_speed_mps, slow_radius_m: the desired velocity (``heading.preferred_velocity``).
    """

    _KEYS: typing.ClassVar[dict] = {"own": R.OWN, "features": R.FEATURES_KEY, "mask": R.MASK, "ego": R.EGO,
             "neighbors": R.NEIGHBORS, "neighbor_mask": R.NEIGHBOR_MASK, "desired": R.DESIRED}

    def __init__(self, sensing_range_m: float | None = 3.0, keep: int = 5,
                 reward_parameter=R.REWARD_PARAMETER, limits=None, radius_exp_m: float = 0.0,
                 order: str = "urgent_first", decimals: int | None = None,
                 pref_speed_mps: float = 1.0, slow_radius_m: float = 1.0):
        super().__init__(in_keys=[], out_keys=list(self._KEYS.values()))
        self.sensing_range_m, self.keep = sensing_range_m, int(keep)
        self.reward_parameter = tuple(float(p) for p in reward_parameter)
        if len(self.reward_parameter) != 8:
            raise ValueError(f"RVOPerception: reward_parameter={reward_parameter} must hold 8 "
                             "values (p1..p8)")
        R.check_observation_options("RVOPerception", radius_exp_m, order, decimals)
        self.radius_exp_m, self.order, self.decimals = float(radius_exp_m), order, decimals
        # Only its scene() reader is used (and the desired velocity it writes).
        self.reader = HolonomicBaseline(limits, pref_speed_mps=pref_speed_mps,
                                        slow_radius_m=slow_radius_m)

    def _observe(self, td: TensorDictBase) -> TensorDictBase:
        scene, batch = self.reader.scene(td)
        x = R.rvo_inputs(scene, self.sensing_range_m, self.keep, self.radius_exp_m, self.order,
                         self.decimals)
        for name, key in self._KEYS.items():
            v = x[name]
            v = v if v.dtype == torch.bool else v.float()
            td.set(key, v.reshape(*batch, *v.shape[2:]))
        return td

    def _reset(self, tensordict, tensordict_reset):
        return self._observe(tensordict_reset)

    def _step(self, tensordict, next_tensordict):
        p = self.reward_parameter
        if R.COMMAND in tensordict.keys(True):
            r = R.rvo_reward(tensordict.get(R.EGO).double(), tensordict.get(R.NEIGHBORS).double(),
                             tensordict.get(R.NEIGHBOR_MASK), tensordict.get(R.COMMAND).double(),
                             tensordict.get(R.DESIRED).double(), p)
            was = tensordict.get(K.ACTIVE)[..., 0]
            col = next_tensordict.get(K.COLLIDED)[..., 0] & was
            arr = next_tensordict.get(K.ARRIVED)[..., 0] & was
            r = torch.where(col, torch.full_like(r, p[6]), torch.where(arr, r + p[7], r))
            reward = next_tensordict.get(K.REWARD)
            next_tensordict.set(K.REWARD, r.to(reward.dtype).reshape(reward.shape))
        return self._observe(next_tensordict)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        bn = tuple(observation_spec[K.STATE].shape[:-1])
        n = bn[-1]
        m = observation_spec[K.OBSTACLE_VERTICES].shape[-3] if K.OBSTACLE_VERTICES in \
            observation_spec.keys(True) else 0
        h = max(n + m, 1)
        u = lambda *s: Unbounded(shape=(*bn, *s), dtype=torch.float32)
        flag = lambda *s: Categorical(2, shape=(*bn, *s), dtype=torch.bool)
        observation_spec[K.AGENTS]["rvo"] = Composite(
            own=u(6), features=u(self.keep, 8), mask=flag(self.keep), ego=u(5),
            neighbors=u(h, 5), neighbor_mask=flag(h), desired=u(2), shape=bn)
        return observation_spec


class RVOCommand(TensorDictModuleBase):
    """Increment a (clipped to [−1, 1]²) → omni command v + ``acceleration``·a (clipped at
    ±v_max per axis) → (v, ω) by the heading controller; 0 for robots that do not drive."""

    def __init__(self, limits, acceleration: float = 0.5, min_speed_mps: float = 0.05,
                 turn_time_s: float = 0.2):
        super().__init__()
        self.limits, self.acceleration = limits, float(acceleration)
        self.min_speed_mps, self.turn_time_s = float(min_speed_mps), float(turn_time_s)
        self.in_keys = [R.INCREMENT, R.OWN, K.STATE, K.VELOCITY, K.ACTIVE]
        self.out_keys = [R.COMMAND, K.ACTION]

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        own = td.get(R.OWN)
        a = td.get(R.INCREMENT).clamp(-1.0, 1.0).double()
        v = own[..., 0:2].double()
        cmd = R.omni_command(v, a, acceleration=self.acceleration, v_max_mps=self.limits.v_max_mps)
        state, last = td.get(K.STATE), td.get(K.VELOCITY)
        act = holonomic_to_unicycle(cmd.numpy(), state[..., 2].double().numpy(),
                                    last.double().numpy(), self.limits, self.min_speed_mps,
                                    self.turn_time_s)
        act = np.where(td.get(K.ACTIVE).numpy(), act, 0.0)
        td.set(R.COMMAND, cmd.float())
        td.set(K.ACTION, torch.as_tensor(act, dtype=state.dtype))
        return td


class _Actor(torch.nn.Module):
    def __init__(self, net):
        super().__init__()
        self.net = net

    def forward(self, own, features, mask):
        z = self.net.encoder(own, features, mask)
        mean = torch.tanh(self.net.actor(z))
        return mean, self.net.log_std.exp().expand_as(mean)


class _Critic(torch.nn.Module):
    def __init__(self, net):
        super().__init__()
        self.net = net

    def forward(self, own, features, mask):
        return self.net.critic(self.net.encoder(own, features, mask))


@dataclass
class RLRVOTrainConfig:
    """RL-RVO training (the reference's values where our budget allows; see the docstring).

    Attributes:
        stage1_scenario, stage1_robots, stage1_frames: curriculum stage 1 (circular, 4, 5·10⁵).
        scenario, n_robots, stage2_frames: stage 2 (random_polygon, 10, 10⁷ in the reference).
        num_envs: worlds per collector; frames_per_batch: robot-frames per PPO batch.
        epochs, minibatch: PPO passes per batch and robot-frames per minibatch.
        gamma, gae_lambda, clip_epsilon: 0.99, 0.97, 0.2. lr_policy, lr_value: Adam (4e-6 / 5e-5).
        max_grad_norm: gradient clip. acceleration: the training command's c in v + c·a (0.5).
        sensing_range_m, keep: 3 m, 5 neighbours. collision_reward, arrival_reward: p7, p8 (0).
        radius_exp_m, order, decimals: the observation's conventions (the reference's: 0.1 m,
            most urgent last, 2 decimals; ``rl_rvo.rvo_inputs``).
        pref_speed_mps, slow_radius_m: the desired velocity, speed and taper radius (the
            reference's: 1.5 m/s, no taper).
        init_from: a policy file (``make_controller("rl_rvo", checkpoint=...)``'s kind, e.g.
            the reference's converted ``checkpoints/rl_rvo_reference.pt``) whose weights start
            the run; None = fresh weights.
        seed: training seed (never a held-out family). val_every (batches, 0 = never),
        val_episodes, val_robots, val_seed: validation of the deterministic controller.
    """

    stage1_scenario: str = "circular"
    stage1_robots: int = 4
    stage1_frames: int = 500_000
    scenario: str = "random_polygon"
    n_robots: int = 10
    stage2_frames: int = 10_000_000
    num_envs: int = 8
    frames_per_batch: int = 4000
    epochs: int = 4
    minibatch: int = 1000
    gamma: float = 0.99
    gae_lambda: float = 0.97
    clip_epsilon: float = 0.2
    lr_policy: float = 4e-6
    lr_value: float = 5e-5
    max_grad_norm: float = 1.0
    acceleration: float = 0.5
    sensing_range_m: float = 3.0
    keep: int = 5
    collision_reward: float = 0.0
    arrival_reward: float = 0.0
    radius_exp_m: float = 0.1
    order: str = "urgent_last"
    decimals: int | None = 2
    pref_speed_mps: float = 1.5
    slow_radius_m: float = 0.0
    init_from: str | None = None
    seed: int = 0
    val_every: int = 25
    val_episodes: int = 16
    val_robots: int = 15
    val_seed: int = 1000

    def __post_init__(self):
        for name in ("stage1_robots", "n_robots", "num_envs", "frames_per_batch", "epochs",
                     "minibatch", "keep", "val_episodes", "val_robots"):
            check_int("RLRVOTrainConfig", name, getattr(self, name), 1)
        for name in ("stage1_frames", "stage2_frames", "val_every"):
            check_int("RLRVOTrainConfig", name, getattr(self, name), 0)
        if self.seed in HELD_OUT:
            raise ValueError(f"RLRVOTrainConfig: seed={self.seed} is a held-out family "
                             f"{HELD_OUT}; train on any other seed")
        if self.val_seed in HELD_OUT[2:]:
            raise ValueError(f"RLRVOTrainConfig: val_seed={self.val_seed} is the paper or test "
                             "family; validate on 1000 or 2000")
        for name in ("lr_policy", "lr_value", "gamma", "gae_lambda", "clip_epsilon",
                     "max_grad_norm", "acceleration", "sensing_range_m", "pref_speed_mps"):
            if not getattr(self, name) > 0:
                raise ValueError(f"RLRVOTrainConfig: {name}={getattr(self, name)} must be > 0")
        if not self.slow_radius_m >= 0:
            raise ValueError(f"RLRVOTrainConfig: slow_radius_m={self.slow_radius_m} must be >= 0")
        R.check_observation_options("RLRVOTrainConfig", self.radius_exp_m, self.order,
                                    self.decimals)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    def steps_per_batch(self, robots: int) -> int:
        return max(1, math.ceil(self.frames_per_batch / (self.num_envs * robots)))

    @property
    def total_frames(self) -> int:
        return self.stage1_frames + self.stage2_frames

    @property
    def total_rounds(self) -> int:
        return (math.ceil(self.stage1_frames / (self.steps_per_batch(self.stage1_robots)
                                                * self.num_envs * self.stage1_robots))
                + math.ceil(self.stage2_frames / (self.steps_per_batch(self.n_robots)
                                                  * self.num_envs * self.n_robots)))


class RLRVOTrainer:
    """PPO round by round (one round = one collector batch and its update)."""

    def __init__(self, cfg: RLRVOTrainConfig):
        from tensordict.nn import InteractionType
        from torchrl.modules import IndependentNormal, ProbabilisticActor
        from torchrl.objectives import ClipPPOLoss
        from torchrl.objectives.value import GAE

        from ..config import RobotLimits

        self.cfg = cfg
        self.limits = RobotLimits()
        self.network = R.RVOActorCritic()
        if cfg.init_from is not None:
            from ..controllers import read_baseline_checkpoint

            self.network.load_state_dict(read_baseline_checkpoint("rl_rvo", cfg.init_from)
                                         ["state_dict"])
        obs = [R.OWN, R.FEATURES_KEY, R.MASK]
        loc, scale = ("agents", "rvo", "loc"), ("agents", "rvo", "scale")
        self.actor = ProbabilisticActor(
            TensorDictModule(_Actor(self.network), in_keys=obs, out_keys=[loc, scale]),
            in_keys={"loc": loc, "scale": scale}, out_keys=[R.INCREMENT],
            distribution_class=IndependentNormal, return_log_prob=True, log_prob_key=R.LOG_PROB,
            default_interaction_type=InteractionType.RANDOM)
        self.critic = TensorDictModule(_Critic(self.network), in_keys=obs, out_keys=[R.VALUE])
        self.policy = TensorDictSequential(self.actor, RVOCommand(self.limits, cfg.acceleration))
        self.loss = ClipPPOLoss(self.actor, self.critic, clip_epsilon=cfg.clip_epsilon,
                                entropy_bonus=False, critic_coeff=1.0,
                                normalize_advantage=False, functional=False)
        adv, target = ("agents", "rvo", "advantage"), ("agents", "rvo", "value_target")
        keys = {"advantage": adv, "value_target": target, "value": R.VALUE, "reward": K.REWARD,
                "done": K.DONE, "terminated": K.TERMINATED}
        self.loss.set_keys(action=R.INCREMENT, sample_log_prob=R.LOG_PROB, **keys)
        # The GRU packs each robot's neighbours by their count, which vmap cannot trace.
        self.gae = GAE(gamma=cfg.gamma, lmbda=cfg.gae_lambda, value_network=self.critic,
                       average_gae=False, deactivate_vmap=True)
        self.gae.set_keys(**keys)
        net = self.network
        self.optimizer = torch.optim.Adam([
            {"params": list(net.actor.parameters()) + [net.log_std], "lr": cfg.lr_policy},
            {"params": list(net.critic.parameters()) + list(net.encoder.parameters()),
             "lr": cfg.lr_value}])
        self.frames_done = 0
        self.rounds_done = 0
        self.generator = torch.Generator().manual_seed(cfg.seed)
        self._collector = None
        self._stage = None

    # --------------------------------------------------------------------------- data
    @property
    def stage(self) -> int:
        return 1 if self.frames_done < self.cfg.stage1_frames else 2

    @property
    def done(self) -> bool:
        return self.frames_done >= self.cfg.total_frames

    def progress(self) -> tuple[int, int, str]:
        return self.frames_done, self.cfg.total_frames, "frame"

    def make_env(self, stage: int, seed: int):
        c = self.cfg
        scenario, robots = ((c.stage1_scenario, c.stage1_robots) if stage == 1
                            else (c.scenario, c.n_robots))
        # The MPC's perception stages are off: RL-RVO reads its own transform's keys only.
        form = Formulation(detour=False)
        return make_env(scenario, n_robots=robots, num_envs=c.num_envs, seed=seed,
                        mode="training", formulation=form,
                        transforms=[RVOPerception(c.sensing_range_m, c.keep,
                                                  (*R.REWARD_PARAMETER[:6], c.collision_reward,
                                                   c.arrival_reward), self.limits,
                                                  **self._observation())])

    def _collector_for(self, stage: int):
        from torchrl.collectors import Collector

        if self._stage != stage:
            if self._collector is not None:
                self._collector.shutdown()
            c = self.cfg
            robots = c.stage1_robots if stage == 1 else c.n_robots
            # A resumed run draws new worlds (its seed moves on with the rounds done).
            env = self.make_env(stage, c.seed + 1009 * stage + 7919 * self.rounds_done)
            self._collector = Collector(env, self.policy, frames_per_batch=c.steps_per_batch(
                robots) * c.num_envs, total_frames=-1, auto_register_policy_transforms=False)
            self._iter = iter(self._collector)
            self._stage = stage
        return self._iter

    def round(self) -> dict:
        batch = next(self._collector_for(self.stage))
        active = batch.get(K.ACTIVE)[..., 0]
        frames = int(active.numel())
        stats = self._episode_stats(batch, active)
        stats.update(self.update(batch, active))
        self.frames_done += frames
        self.rounds_done += 1
        stats["train/frames"] = float(self.frames_done)
        stats["train/stage"] = float(self.stage)
        return stats

    @staticmethod
    def _episode_stats(batch, active) -> dict:
        nxt = batch.get("next")
        arr = (nxt.get(K.ARRIVED)[..., 0] & active).sum()
        col = (nxt.get(K.COLLIDED)[..., 0] & active).sum()
        trunc = (nxt.get(K.TRUNCATED)[..., 0] & active).sum() - arr - col
        ended = max(int(arr + col + trunc.clamp_min(0)), 1)
        r = nxt.get(K.REWARD)[..., 0][active]
        return {"train/success": float(arr) / ended, "train/collision": float(col) / ended,
                "train/reward_per_frame": float(r.mean()) if r.numel() else 0.0}

    def update(self, batch: TensorDictBase, active: torch.Tensor) -> dict:
        """GAE on the whole batch, then ``epochs`` passes of ``ClipPPOLoss`` minibatches over
        the active robot frames."""
        c = self.cfg
        with torch.no_grad():
            self.gae(batch)
        keys = [R.OWN, R.FEATURES_KEY, R.MASK, R.INCREMENT, R.LOG_PROB,
                ("agents", "rvo", "advantage"), ("agents", "rvo", "value_target")]
        agents = batch.get(K.AGENTS).select(*[k[1:] for k in keys])[active]
        data = TensorDict({K.AGENTS: agents}, batch_size=agents.batch_size)
        m = data.shape[0]
        if m == 0:
            return {}
        adv = data.get(("agents", "rvo", "advantage"))
        data.set(("agents", "rvo", "advantage"), (adv - adv.mean()) / (adv.std() + 1e-8))
        n_mb = max(1, math.ceil(m / c.minibatch))
        logs: dict[str, list[float]] = {}
        for _ in range(c.epochs):
            perm = torch.randperm(m, generator=self.generator)
            for i in range(n_mb):
                idx = perm[i * c.minibatch:(i + 1) * c.minibatch]
                out = self.loss(data[idx])
                total = out["loss_objective"] + out["loss_critic"]
                self.optimizer.zero_grad()
                total.backward()
                torch.nn.utils.clip_grad_norm_(self.network.parameters(), c.max_grad_norm)
                self.optimizer.step()
                for k in ("loss_objective", "loss_critic", "kl_approx", "clip_fraction"):
                    if k in out:
                        logs.setdefault(k, []).append(float(out[k].detach().mean()))
        out = {f"train/{k}": sum(v) / len(v) for k, v in logs.items()}
        out["train/log_std"] = float(self.network.log_std.detach().mean())
        return out

    # --------------------------------------------------------------------------- state
    def state_dict(self) -> dict:
        return {"network": self.network.state_dict(), "optimizer": self.optimizer.state_dict(),
                "frames_done": self.frames_done, "rounds_done": self.rounds_done,
                "generator": self.generator.get_state()}

    def load_state_dict(self, state: dict) -> None:
        self.network.load_state_dict(state["network"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.frames_done = int(state["frames_done"])
        self.rounds_done = int(state["rounds_done"])
        self.generator.set_state(state["generator"])
        self._stage = None  # a new collector on the next round

    def _observation(self) -> dict:
        """The observation's conventions, as RVOPerception and RLRVOController take them."""
        c = self.cfg
        return {"radius_exp_m": c.radius_exp_m, "order": c.order, "decimals": c.decimals,
                "pref_speed_mps": c.pref_speed_mps, "slow_radius_m": c.slow_radius_m}

    def export(self) -> dict:
        return {"algo": "rl_rvo", "state_dict": self.network.state_dict(),
                "options": {"sensing_range_m": self.cfg.sensing_range_m, "keep": self.cfg.keep,
                            **self._observation()},
                "config": self.cfg.to_dict()}

    def controller(self):
        """The current actor as a deterministic controller (shares the weights)."""
        return R.RLRVOController(self.limits, network=self.network,
                                 sensing_range_m=self.cfg.sensing_range_m, keep=self.cfg.keep,
                                 **self._observation())
