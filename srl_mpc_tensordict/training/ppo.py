"""PPO for the SRL-MPC parameter policy as a Lightning module fed by TorchRL collectors.

Data flow per batch: a TorchRL collector (``Collector`` in-process, or a ``MultiSyncCollector``)
rolls the pipeline ``actor → ParameterUpdate → SRLMPCModule`` in training worlds under ``no_grad``
(PPO needs no gradient through the MPC) → GAE (γ, λ) on the multi-agent keys → advantages
normalised per robot slot over (world, time) on active frames only (not across the agent dimension)
→ frames of parked or inactive robots dropped → ``ClipPPOLoss`` epochs over minibatches with
manual optimisation (Adam, gradient clip by norm).
"""

from __future__ import annotations

import contextlib
import functools
import logging
import math
import signal
import threading
import time
from collections import deque

import lightning.pytorch as pl
import torch
from tensordict import TensorDict, TensorDictBase
from torch.utils.data import IterableDataset
from torchrl.objectives import ClipPPOLoss
from torchrl.objectives.value import GAE

from .. import keys as K
from ..config import Formulation, RobotLimits
from ..envs import make_env
from ..policy import LOG_PROB, VALUE, PolicyNetworks, make_srl_mpc_policy, read_policy_checkpoint
from .config import TrainConfig
from .stopping import shield_worker
from .weight_sync import ReportingWeightSyncScheme, WeightSyncError

EPISODE_RETURN = (K.AGENTS, "episode_return")  # (*batch, 1) running per-robot return
ADVANTAGE = (K.AGENTS, "advantage")
VALUE_TARGET = (K.AGENTS, "value_target")
_LOSS_KEYS = [K.OBS_GSF, K.OBS_SELF, K.DELTA_PARAMS, LOG_PROB, ADVANTAGE, VALUE_TARGET, VALUE]


def make_train_env(cfg: TrainConfig, formulation: Formulation, seed: int,
                   scenario: str | None = None, n_robots: int | None = None):
    """Training worlds (``mode="training"``: per-robot respawn, parked arrivals) with a per-robot
    running return; λ space and reward from ``cfg``; ``scenario`` and ``n_robots`` default to
    ``cfg``'s (a ``mix`` stage passes its own)."""
    from torchrl.envs import RewardSum

    shield_worker()  # in a collector worker: the main process handles SIGTERM / SIGINT
    return make_env(scenario or cfg.scenario, n_robots=n_robots or cfg.n_robots,
                    num_envs=cfg.num_envs, seed=seed,
                    mode="training", formulation=formulation, params=cfg.param_space(),
                    reward=cfg.reward_config(),
                    transforms=[RewardSum(in_keys=[K.REWARD], out_keys=[EPISODE_RETURN],
                                          reset_keys=[K.RESET])])


def active_mask(batch: TensorDictBase) -> torch.Tensor:
    """(*batch, N) bool: the robot was active (neither arrived nor stopped) when it acted."""
    return batch.get(K.ACTIVE)[..., 0]


def normalize_advantage(adv: torch.Tensor, mask: torch.Tensor, eps: float = 1e-8) -> torch.Tensor:
    """Standardise ``adv`` (E, T, N, 1) per robot slot n over (E, T), using masked frames only.

    Statistics are not pooled across the agent dimension (issue: "advantage normalisation not
    across the agent dimension"); a slot with < 2 active frames is only centred.
    """
    m = mask[..., None].to(adv.dtype)
    count = m.sum((0, 1), keepdim=True)
    mean = (adv * m).sum((0, 1), keepdim=True) / count.clamp_min(1)
    var = ((adv - mean).square() * m).sum((0, 1), keepdim=True) / (count - 1).clamp_min(1)
    std = torch.where(count > 1, var.sqrt(), torch.ones_like(var))
    return (adv - mean) / (std + eps)


def flatten_active(batch: TensorDictBase) -> TensorDictBase:
    """Robot frames of active robots only, as a flat ``TensorDict`` with ``"agents"`` keys
    (batch [M]); inactive frames carry no gradient because they are not in it."""
    agents = batch.get(K.AGENTS).select(*[k[1:] for k in _LOSS_KEYS])
    mask = active_mask(batch)
    flat = agents[mask]
    return TensorDict({K.AGENTS: flat}, batch_size=flat.batch_size)


log = logging.getLogger(__name__)


class CollectorStalled(RuntimeError):
    """A collector gave no batch, or did not take new weights, within its watchdog time."""


class _Dog:
    fired = False


@contextlib.contextmanager
def watchdog(seconds: float, what: str):
    """Raise ``CollectorStalled`` in the block once it has run ``seconds`` (a SIGALRM timer;
    a blocking pipe read is interrupted too). Yields an object whose ``fired`` tells whether
    the timer went off, also when code in the block caught the exception. A no-op for
    ``seconds`` <= 0, off the main thread or where there is no SIGALRM."""
    dog = _Dog()
    if seconds <= 0 or threading.current_thread() is not threading.main_thread() \
            or not hasattr(signal, "SIGALRM"):
        yield dog
        return

    def _fire(signum, frame):
        dog.fired = True
        raise CollectorStalled(f"{what} took longer than {seconds:g} s")

    previous = signal.signal(signal.SIGALRM, _fire)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield dog
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)


class CollectorDataset(IterableDataset):
    """Yields one collected batch (a TensorDict, batch [E, T]) per item from a TorchRL collector
    built lazily in the training process.

    A watchdog guards the collector: when a batch takes longer than ``stall_s`` seconds (or
    ``update_weights`` takes longer than min(``stall_s``, 30 s)), the collector's worker
    processes are killed and a new collector (``make_collector(rebuild)``, the policy's current
    weights) takes over, at most ``max_rebuilds`` times; then ``CollectorStalled`` ends the run.
    A weight update that a worker fails to apply (``WeightSyncError``, ``training/weight_sync.py``)
    marks the collector for replacement too. ``stall_s`` = 0 turns the watchdog off.
    """

    def __init__(self, make_collector, stall_s: float = 0.0, max_rebuilds: int = 3,
                 stage_of=None):
        super().__init__()
        self.make_collector = make_collector
        # () -> the curriculum turn of the next batch (``TrainConfig.mix``): when it changes, the
        # collector is shut down and the next one built for the new stage (not a restart).
        self.stage_of = stage_of
        self._stage = None
        self.stall_s, self.max_rebuilds = float(stall_s), int(max_rebuilds)
        self.weights_s = 30.0
        self.collector = None
        self.rebuilds = 0
        self._stalled: str | None = None
        self._closed: set[int] = set()

    def close(self) -> None:
        """Shut the current collector down now (idempotent; the iterator's end does it too)."""
        if self.collector is not None:
            self._shutdown(self.collector)

    def __iter__(self):
        self._stage = self.stage_of() if self.stage_of else None
        self.collector = self.make_collector(self.rebuilds)
        it = iter(self.collector)
        try:
            while True:
                if self._stalled is not None:  # from this loop or from update_weights
                    it = self._rebuild()
                elif self.stage_of is not None and self.stage_of() != self._stage:
                    it = self._next_stage()
                try:
                    with watchdog(self.stall_s, "collecting a batch"):
                        batch = next(it)
                except StopIteration:
                    return
                except CollectorStalled as err:
                    self._stalled = str(err)
                    continue
                yield batch
        finally:
            self._shutdown(self.collector)

    def update_weights(self) -> None:
        """Send the policy's new weights to the collector's workers, under the watchdog (at
        most ``weights_s`` seconds: a healthy update takes milliseconds). The multisync
        collector's weight sync (``training/weight_sync.py``) raises ``WeightSyncError`` when a
        worker fails to apply the weights or does not answer; either marks the collector as
        stalled, so the next batch comes from a new one. (TorchRL's own scheme waits forever
        and catches the watchdog's exception, so there a fired timer alone tells.)"""

        what = "sending the new weights to the collector"
        seconds = min(self.stall_s, self.weights_s)
        try:
            with watchdog(seconds, what) as dog:
                self.collector.update_policy_weights_()
        except CollectorStalled:
            pass
        except WeightSyncError as err:  # a worker said why, or did not answer in time
            self._stalled = f"{what}: {err}"
            return
        if dog.fired:
            self._stalled = f"{what} took longer than {seconds:g} s"  # next batch: new collector

    def _next_stage(self):
        """The collector of the curriculum's next stage (the current one is shut down)."""
        self._shutdown(self.collector)
        self._stage = self.stage_of()
        self.collector = self.make_collector(self.rebuilds)
        return iter(self.collector)

    def _rebuild(self):
        if self.rebuilds >= self.max_rebuilds:
            raise CollectorStalled(f"{self._stalled}, after {self.rebuilds} collector restarts; "
                                   "giving up (resume from the last checkpoint with --resume)")
        self.rebuilds += 1
        log.warning("%s: killing its workers and starting a new collector (%d of at most %d)",
                    self._stalled, self.rebuilds, self.max_rebuilds)
        self._shutdown(self.collector, kill=True)
        self._stalled = None
        self._stage = self.stage_of() if self.stage_of else None
        self.collector = self.make_collector(self.rebuilds)
        return iter(self.collector)

    def _shutdown(self, collector, kill: bool = False) -> None:
        if id(collector) in self._closed:
            return
        self._closed.add(id(collector))
        procs = list(getattr(collector, "procs", []) or [])
        if kill:
            for proc in procs:
                with contextlib.suppress(Exception):
                    proc.kill()
            for proc in procs:
                with contextlib.suppress(Exception):
                    proc.join(5)
        try:  # (TorchRL's shutdown has its own timeouts for workers that do not answer)
            collector.shutdown()
        except Exception as err:  # a collector whose workers were killed may not shut down cleanly
            if not kill:
                raise
            log.warning("collector shutdown after a stall: %s", err)


def make_ray_collector(make_envs, policy, cfg: TrainConfig, **kw):
    """TorchRL's ``RayCollector``: one Ray actor (1 CPU) per entry of ``make_envs``, each an
    in-process ``Collector`` of ``num_envs`` worlds; a batch is every actor's chunk side by side
    (``sync=True``, as the multisync collector), batch [workers · num_envs, T].

    ``cfg.ray_address`` joins a running cluster; None starts a local Ray with this machine's
    cores. ``update_policy_weights_()`` sends the weights through Ray's object store."""
    try:
        import ray  # noqa: F401
        from torchrl.collectors.distributed import RayCollector
    except ImportError as err:
        raise ImportError("collector='ray' needs Ray: pip install -e '.[ray]'") from err
    import os

    from torchrl.collectors import Collector

    class _WorkersSideBySide(RayCollector):
        # RayCollector stacks the workers' [E, T] chunks into [W, E, T]; the PPO step (and the
        # multisync collector) take them side by side, [W·E, T].
        def iterator(self):
            for td in super().iterator():
                yield td.flatten(0, 1) if td is not None and td.batch_dims == 3 else td

    # One torch thread per worker, as the multisync workers; their warnings stay in Ray's logs.
    env_vars = {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "RL_WARNINGS": "False",
                "PYTHONWARNINGS": "ignore"}
    init = {"address": cfg.ray_address} if cfg.ray_address else {
        "num_cpus": os.cpu_count(), "include_dashboard": False, "log_to_driver": False}
    init.update(runtime_env={"env_vars": env_vars}, ignore_reinit_error=True)
    # RayCollector reads total_frames=-1 literally (its loop runs while collected < total) where
    # the other collectors read it as "no end"; the fit ends the run, not the collector.
    kw["total_frames"] = 2 ** 62
    # Stopping (training/stopping.py): `timeout` and batch schedulers send SIGTERM to the whole
    # process group, and a local Ray's processes are in it; Ray blocks SIGINT in them but not
    # SIGTERM, so they would die mid-batch. They inherit the signal mask of the process that
    # starts them, so SIGTERM is blocked while Ray starts (the trainer's own SIGTERM waits
    # meanwhile and is handled once it is unblocked). ray.init also installs a C-level SIGTERM
    # handler in this process that ends it at once: the job's handler is put back.
    import signal

    handlers = {sig: signal.getsignal(sig) for sig in (signal.SIGTERM, signal.SIGINT)}
    mask = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGTERM})
    try:
        collector = _WorkersSideBySide(
            make_envs, policy, collector_class=Collector, num_collectors=len(make_envs),
            sync=True, ray_init_config=init, remote_configs={"num_cpus": 1, "num_gpus": 0},
            collector_kwargs={"auto_register_policy_transforms": False}, **kw)
        collector.update_policy_weights_(policy)  # connects the weight sync before a batch
    finally:
        for sig, handler in handlers.items():
            if handler is not None:
                signal.signal(sig, handler)
        signal.pthread_sigmask(signal.SIG_SETMASK, mask)
    return collector


class PPOModule(pl.LightningModule):
    """SRL-MPC PPO (SPEC §5) with manual optimisation.

    State saved in Lightning checkpoints besides weights/optimizer: frames done, batches done,
    accumulated wall time, restarts, best validation success and the MLflow run id.
    """

    def __init__(self, cfg: TrainConfig):
        super().__init__()
        self.cfg = cfg
        self.automatic_optimization = False
        # logger=False: train.py logs the config (plus the formulation) once, on a fresh run; a
        # resume that changes a field (e.g. --frames) must not re-log it, MLflow params being
        # immutable.
        self.save_hyperparameters(cfg.to_dict(), logger=False)
        self.formulation = cfg.formulation_preset()
        self.limits = RobotLimits()
        self.param_space = cfg.param_space()
        self.networks = PolicyNetworks(init_log_scale=cfg.init_log_scale)
        # The frozen policy that kl_to_init anchors to: a plain attribute, so that it is not
        # trained, saved or counted among the networks (a resume rebuilds it from init_from).
        self._anchor: tuple[PolicyNetworks, ...] = ()
        if cfg.init_from:
            state = read_policy_checkpoint(cfg.init_from)["state_dict"]
            self.networks.load_state_dict(state)
            if cfg.kl_to_init > 0:
                anchor = PolicyNetworks(init_log_scale=cfg.init_log_scale)
                anchor.load_state_dict(state)
                self._anchor = (anchor.requires_grad_(False).eval(),)
        self.policy = make_srl_mpc_policy(self.formulation, self.limits, self.param_space,
                                          self.networks, cfg.solver,
                                          rollout_solver=cfg.rollout_solver)
        # The loss's critic is the head alone: it reads the encoder feature that the actor wrote
        # into the same minibatch (ClipPPOLoss evaluates the policy before the critic), so the
        # shared encoder runs once per minibatch, not twice. This is the shared-trunk form that
        # ClipPPOLoss documents; the loss and its gradient are those of the full critic (tested).
        # GAE still uses the full critic.
        self.loss = ClipPPOLoss(
            self.policy.actor, self.policy.critic[-1], clip_epsilon=cfg.clip_epsilon,
            entropy_coeff=cfg.entropy_coeff, critic_coeff=cfg.critic_coeff,
            normalize_advantage=False, functional=False,
        )
        self.loss.set_keys(action=K.DELTA_PARAMS, sample_log_prob=LOG_PROB, value=VALUE,
                           advantage=ADVANTAGE, value_target=VALUE_TARGET, reward=K.REWARD,
                           done=K.DONE, terminated=K.TERMINATED)
        self.gae = GAE(gamma=cfg.gamma, lmbda=cfg.gae_lambda, value_network=self.policy.critic,
                       average_gae=False)
        self.gae.set_keys(advantage=ADVANTAGE, value_target=VALUE_TARGET, value=VALUE,
                          reward=K.REWARD, done=K.DONE, terminated=K.TERMINATED)
        self.frames_done = 0
        self.batches_done = 0
        self.wall_s = 0.0
        self.restarts = 0
        self.best_val_success = -1.0
        self.mlflow_run_id: str | None = None
        self.n_minibatches = max(1, math.ceil(cfg.frames_per_batch / cfg.minibatch))
        self._recent = deque(maxlen=20)  # (arrivals, collisions, truncations) of recent batches
        self._bar = None
        self._t_last = None
        self.val_callback = None  # set by the job: fn(module) -> dict of validation metrics
        self.stop = None  # set by the job: a GracefulStop; its request ends the fit after a batch
        self.stopped_by: str | None = None  # the signal's name when a stop request ended the fit

    # ------------------------------------------------------------------ data
    def make_collector(self, rebuild: int = 0):
        """The training collector; ``rebuild`` > 0 gives a replacement for a stalled one (its
        own env seeds)."""
        from torchrl.collectors import Collector, MultiAsyncCollector, MultiSyncCollector

        cfg = self.cfg
        # The curriculum stage of the next batch (``cfg.mix``); each turn has its own worlds.
        turn, scenario, n = cfg.stage_at(self.batches_done)
        seed = cfg.seed + 7919 * self.restarts + 1_000_003 * rebuild + 15_485_863 * turn
        steps = cfg.steps_for(n)
        kw = {"frames_per_batch": steps * cfg.num_envs, "total_frames": -1}
        if cfg.collector == "sync":
            env = make_train_env(cfg, self.formulation, seed, scenario, n)
            return Collector(env, self.policy.pipeline, auto_register_policy_transforms=False, **kw)
        make = [functools.partial(make_train_env, cfg, self.formulation, seed + 104729 * w,
                                  scenario, n)
                for w in range(cfg.workers)]
        # A worker that fails to take new weights is reported (and the collector replaced), not
        # waited for forever (``training/weight_sync.py``).
        scheme = ReportingWeightSyncScheme(ack_timeout_s=30.0)
        if cfg.collector == "multiasync":
            # Each worker collects whole batches (frames_per_batch of its own, steps from
            # ``cfg.steps_for`` with one process) and goes on collecting during the update.
            return MultiAsyncCollector(make, self.policy.pipeline, num_threads=1,
                                       weight_sync_schemes={"policy": scheme}, **kw)
        # Each worker collects frames_per_batch / workers; one thread per worker on 2 cores.
        kw["frames_per_batch"] = steps * cfg.num_envs * cfg.workers
        if cfg.collector == "ray":
            return make_ray_collector(make, self.policy.pipeline, cfg, **kw)
        return MultiSyncCollector(make, self.policy.pipeline, num_threads=1,
                                  weight_sync_schemes={"policy": scheme}, **kw)

    def train_dataloader(self):
        from torch.utils.data import DataLoader

        stage_of = ((lambda: self.cfg.stage_at(self.batches_done)[0]) if self.cfg.mix.strip()
                    else None)
        self._dataset = CollectorDataset(self.make_collector, stall_s=self.cfg.collect_timeout_s,
                                         stage_of=stage_of)
        return DataLoader(self._dataset, batch_size=None, collate_fn=lambda x: x)

    def transfer_batch_to_device(self, batch, device, dataloader_idx):
        return batch.to(device)

    def configure_optimizers(self):
        return torch.optim.Adam(self.networks.parameters(), lr=self.cfg.lr)

    # ------------------------------------------------------------------ training
    def on_train_start(self):
        from tqdm.auto import tqdm

        self._bar = tqdm(total=self.cfg.frames, initial=min(self.frames_done, self.cfg.frames),
                         unit="frame", unit_scale=True, desc="PPO", dynamic_ncols=True)
        self._t_last = time.perf_counter()

    def on_train_end(self):
        if self._bar is not None:
            self._bar.close()
        dataset = getattr(self, "_dataset", None)
        if dataset is not None:
            dataset.close()  # no worker outlives the fit, whatever ended it

    def on_train_batch_start(self, batch, batch_idx):
        if self.frames_done >= self.cfg.frames:
            # End the fit, not only this epoch: another epoch would build a new collector.
            self.trainer.should_stop = True
            return -1
        return None

    def ppo_update(self, batch: TensorDictBase) -> dict:
        """GAE + masked, per-slot-normalised advantages + ClipPPOLoss epochs; returns metrics.

        Runs with ``cfg.ppo_threads_used`` torch threads (collection is idle meanwhile, except
        with ``multiasync``)."""
        threads = torch.get_num_threads()
        torch.set_num_threads(self.cfg.ppo_threads_used)
        try:
            return self._ppo_update(batch)
        finally:
            torch.set_num_threads(threads)

    def _ppo_update(self, batch: TensorDictBase) -> dict:
        cfg = self.cfg
        opt = self.optimizers()
        with torch.no_grad():
            self.gae(batch)
        mask = active_mask(batch)
        batch.set(ADVANTAGE, normalize_advantage(batch.get(ADVANTAGE), mask))
        data = flatten_active(batch)
        m = data.shape[0]
        logs: dict[str, list[float]] = {}
        if m == 0:
            return {}
        mb = math.ceil(m / self.n_minibatches)
        if cfg.entropy_coeff_final is not None:
            logs["entropy_coeff"] = [self.apply_entropy_schedule()]
        for _ in range(cfg.epochs):
            perm = torch.randperm(m)
            for i in range(self.n_minibatches):
                idx = perm[i * mb:(i + 1) * mb]
                if idx.numel() == 0:
                    idx = perm[:1]
                minibatch = data[idx]
                out = self.loss(minibatch)
                total = out["loss_objective"] + out["loss_critic"] + out["loss_entropy"]
                if self._anchor:
                    # (the loss keeps no loc / scale in the minibatch: the actor runs again here)
                    out["kl_to_init"] = self.kl_to_anchor(minibatch)
                    total = total + cfg.kl_to_init * out["kl_to_init"]
                opt.zero_grad()
                self.manual_backward(total)
                self.clip_gradients(opt, gradient_clip_val=cfg.max_grad_norm,
                                    gradient_clip_algorithm="norm")
                opt.step()
                for k in ("loss_objective", "loss_critic", "loss_entropy", "entropy", "kl_approx",
                          "clip_fraction", "kl_to_init"):
                    if k in out:
                        logs.setdefault(k, []).append(float(out[k].detach().mean()))
        return {k: sum(v) / len(v) for k, v in logs.items()}

    def apply_entropy_schedule(self) -> float:
        """Set the loss's entropy coefficient to ``cfg.entropy_coeff_at`` the frames trained so
        far (``TrainConfig.entropy_coeff_final``), and return it."""
        value = self.cfg.entropy_coeff_at(self.frames_done)
        self.loss.entropy_coeff.fill_(value)
        return value

    def kl_to_anchor(self, data: TensorDictBase) -> torch.Tensor:
        """Mean over the (M,) frames of ``data`` of KL(π_θ(·|o) ‖ π_init(·|o)) [nats].

        Both policies are TanhNormals with the same bounds, i.e. the same bijection of their
        pre-tanh Gaussians, and a KL divergence is unchanged by a bijection: so it is the closed
        form of the two diagonal Gaussians (``tests/test_policy.py`` checks it against a Monte
        Carlo estimate on the TanhNormals)."""
        (anchor,) = self._anchor
        gsf, own = data.get(K.OBS_GSF), data.get(K.OBS_SELF)
        loc, scale = self.networks.actor(self.networks.encoder(gsf, own))
        with torch.no_grad():
            loc0, scale0 = anchor.actor(anchor.encoder(gsf, own))
        kl = torch.distributions.kl_divergence(torch.distributions.Normal(loc, scale),
                                               torch.distributions.Normal(loc0, scale0))
        return kl.sum(-1).mean()

    def training_step(self, batch: TensorDictBase, batch_idx: int):
        cfg = self.cfg
        t_collected = time.perf_counter()
        robot_frames = int(batch.get(K.ACTIVE).numel())
        active = int(active_mask(batch).sum())
        stats = self.episode_stats(batch)
        t0 = time.perf_counter()
        losses = self.ppo_update(batch)
        t_ppo = time.perf_counter() - t0
        if cfg.remote_workers:
            self._dataset.update_weights()
        now = time.perf_counter()
        dt = now - self._t_last
        self._t_last = now
        self.wall_s += dt
        self.frames_done += robot_frames
        self.batches_done += 1
        self._recent.append((stats["arrivals"], stats["collisions"], stats["truncations"]))
        a, c, tr = (sum(x[i] for x in self._recent) for i in range(3))
        ended = max(a + c + tr, 1)
        lam = batch.get(K.MPC_PARAMS)[active_mask(batch)]
        metrics = {f"train/{k}": v for k, v in losses.items()}
        metrics.update({
            "train/frames": float(self.frames_done), "train/fps": robot_frames / max(dt, 1e-9),
            "train/active_fraction": active / max(robot_frames, 1),
            "train/success_rate": a / ended, "train/collision_rate": c / ended,
            "train/timeout_rate": tr / ended,
            "train/reward_per_frame": float(batch.get(("next",) + K.REWARD)[active_mask(batch)].mean())
            if active else 0.0,
            "time/collect_s": t_collected - (now - dt) if dt else 0.0, "time/ppo_s": t_ppo,
            "time/wall_s": self.wall_s,
            "train/collector_restarts": float(self._dataset.rebuilds),
            "train/n_robots": float(batch.get(K.ACTIVE).shape[-2]),
        })
        if stats["returns"]:
            metrics["train/episode_return"] = sum(stats["returns"]) / len(stats["returns"])
        if lam.numel():
            for i, name in enumerate(("w_p", "w_u", "d_safe")):
                metrics[f"lambda/{name}"] = float(lam[:, i].mean())
        if self.logger is not None:
            self.logger.log_metrics(metrics, step=self.batches_done)
        if self._bar is not None:
            self._bar.update(min(robot_frames, max(cfg.frames - self._bar.n, 0)))
            # The bar's own rate (robot-frames/s) is the one rate shown.
            self._bar.set_postfix(success=f"{100 * a / ended:.0f}%",
                                  coll=f"{100 * c / ended:.0f}%")
        if self.stop is not None and self.stop.requested:
            self.stopped_by = self.stop.requested
            self.trainer.should_stop = True
            return
        if self.val_callback and cfg.validates_at(self.batches_done):
            self.val_callback(self)
            self._t_last = time.perf_counter()  # validation time is not training throughput

    @staticmethod
    def episode_stats(batch: TensorDictBase) -> dict:
        """Completed robot-episodes in a batch: arrivals, collisions, truncations (per-robot
        timeout or the world's cut-off) and their returns."""
        nxt = batch.get("next")
        was_active = active_mask(batch)
        arrived = nxt.get(K.ARRIVED)[..., 0] & was_active
        collided = nxt.get(K.COLLIDED)[..., 0] & was_active
        trunc = nxt.get(K.TRUNCATED)[..., 0] & was_active & ~arrived & ~collided
        done = arrived | collided | trunc
        returns = nxt.get(EPISODE_RETURN)[..., 0][done].tolist() if EPISODE_RETURN in nxt.keys(True) else []
        return {"arrivals": int(arrived.sum()), "collisions": int(collided.sum()),
                "truncations": int(trunc.sum()), "returns": returns}

    # ------------------------------------------------------------------ checkpoints
    def on_save_checkpoint(self, checkpoint):
        checkpoint["srl_mpc"] = {
            "frames_done": self.frames_done, "batches_done": self.batches_done,
            "wall_s": self.wall_s, "restarts": self.restarts,
            "best_val_success": self.best_val_success, "mlflow_run_id": self.mlflow_run_id,
        }

    def on_load_checkpoint(self, checkpoint):
        # Checkpoints written before the loss's critic became the head alone hold the encoder
        # a third time under loss.critic_network.module.0 (a copy of networks.encoder).
        sd = checkpoint.get("state_dict", {})
        head = "loss.critic_network.module.1."
        if any(k.startswith(head) for k in sd):
            for k in [k for k in sd if k.startswith("loss.critic_network.module.")]:
                v = sd.pop(k)
                if k.startswith(head):
                    sd["loss.critic_network." + k[len(head):]] = v
        # Checkpoints written while the MPC layer was in the module tree hold its problem data
        # (sparse P, q, A; constants rebuilt from the formulation).
        for k in [k for k in sd if k.rsplit(".", 2)[-2:-1] == ["_layer"]]:
            sd.pop(k)
        st = checkpoint.get("srl_mpc", {})
        self.frames_done = int(st.get("frames_done", 0))
        self.batches_done = int(st.get("batches_done", 0))
        self.wall_s = float(st.get("wall_s", 0.0))
        self.restarts = int(st.get("restarts", 0)) + 1
        self.best_val_success = float(st.get("best_val_success", -1.0))
        self.mlflow_run_id = st.get("mlflow_run_id")
