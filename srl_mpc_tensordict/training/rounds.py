"""Lightning around a round-based trainer of a learned baseline (SARL, RL-RVO).

A *trainer core* (``training.sarl.SARLTrainer``, ``training.rl_rvo.RLRVOTrainer``) owns its env,
networks, optimiser and buffers and advances one *round* (collection plus its updates) per
:meth:`round` call. :class:`RoundModule` runs one round per Lightning training step: it logs the
round's metrics to the run's logger, shows one progress bar (robot-episodes or robot-frames), validates
every ``val_every`` rounds, honours a :class:`~.stopping.GracefulStop`, and keeps the core's whole
state in Lightning checkpoints (so ``--resume`` continues the same run, buffers included).
"""

from __future__ import annotations

import time

import lightning.pytorch as pl
import torch
from torch.utils.data import DataLoader, IterableDataset


class _Rounds(IterableDataset):
    """An endless stream of round indices (the core knows when it is done)."""

    def __iter__(self):
        i = 0
        while True:
            yield i
            i += 1


class RoundModule(pl.LightningModule):
    """One round of ``core`` per training step.

    Args:
        core: a trainer core with ``round() -> dict``, ``done``, ``rounds_done``, ``progress()``
            (done, total, unit), ``state_dict()`` / ``load_state_dict()``, ``network``.
        name: the bar's label. validate: ``f(module) -> dict`` of ``val/*`` metrics or None.
        val_every: validate every this many rounds (0 = never); ckpt_every: checkpoint every
            this many rounds (through ``checkpoint(module)``).
    """

    def __init__(self, core, name: str, validate=None, val_every: int = 0, ckpt_every: int = 1,
                 checkpoint=None):
        super().__init__()
        self.automatic_optimization = False
        self.core = core
        self.network = core.network  # registered, so Lightning counts and moves its weights
        self.name = name
        self.validate_fn, self.val_every = validate, int(val_every)
        self.ckpt_every, self.checkpoint_fn = max(1, int(ckpt_every)), checkpoint
        self.stop = None
        self.stopped_by: str | None = None
        self.wall_s = 0.0
        self.best_val_success = -1.0
        self.mlflow_run_id: str | None = None
        self.last_val: dict = {}
        self._bar = None

    def train_dataloader(self):
        return DataLoader(_Rounds(), batch_size=None)

    def configure_optimizers(self):
        return None  # the core steps its own optimiser(s)

    def on_train_start(self):
        from tqdm.auto import tqdm

        done, total, unit = self.core.progress()
        self._bar = tqdm(total=total, initial=min(done, total), unit=unit, unit_scale=True,
                         desc=self.name, dynamic_ncols=True)

    def on_train_end(self):
        if self._bar is not None:
            self._bar.close()

    def training_step(self, batch, batch_idx):
        if self.core.done:
            self.trainer.should_stop = True
            return
        t0 = time.perf_counter()
        before = self.core.progress()[0]
        metrics = self.core.round()
        self.wall_s += time.perf_counter() - t0
        metrics["time/wall_s"] = self.wall_s
        rounds = self.core.rounds_done
        if self.logger is not None:
            self.logger.log_metrics(metrics, step=rounds)
        if self._bar is not None:
            self._bar.update(self.core.progress()[0] - before)
            shown = {k.split("/")[-1]: f"{v:.2f}" for k, v in metrics.items()
                     if k in ("train/success", "train/collision", "train/epsilon")}
            self._bar.set_postfix(shown)
        ready = getattr(self.core, "ready_to_validate", True)  # e.g. SARL after imitation
        if self.validate_fn is not None and self.val_every and ready and (
                rounds % self.val_every == 0 or self.core.done):
            self.run_validation()
        if self.checkpoint_fn is not None and (rounds % self.ckpt_every == 0 or self.core.done):
            self.checkpoint_fn(self)
        if self.stop is not None and self.stop.requested:
            self.stopped_by = self.stop.requested
            self.trainer.should_stop = True
        elif self.core.done:
            self.trainer.should_stop = True
        return

    def run_validation(self) -> dict:
        was = self.network.training
        self.network.eval()
        try:
            val = self.validate_fn(self) or {}
        finally:
            self.network.train(was)
        self.last_val = val
        if self.logger is not None and val:
            self.logger.log_metrics({k: float(v) for k, v in val.items()
                                     if isinstance(v, (int, float))}, step=self.core.rounds_done)
        return val

    def on_save_checkpoint(self, checkpoint):
        checkpoint["baseline"] = {"core": self.core.state_dict(), "wall_s": self.wall_s,
                                  "best_val_success": self.best_val_success,
                                  "mlflow_run_id": self.mlflow_run_id, "last_val": self.last_val}

    def on_load_checkpoint(self, checkpoint):
        st = checkpoint["baseline"]
        self.core.load_state_dict(st["core"])
        self.wall_s = float(st.get("wall_s", 0.0))
        self.best_val_success = float(st.get("best_val_success", -1.0))
        self.mlflow_run_id = st.get("mlflow_run_id")
        self.last_val = dict(st.get("last_val", {}))


def read_round_checkpoint(path) -> dict:
    """The ``baseline`` part of a Lightning checkpoint written by :class:`RoundModule`."""
    state = torch.load(path, map_location="cpu", weights_only=False)
    if "baseline" not in state:
        raise ValueError(f"{path}: not a checkpoint of lightning_jobs/train_baseline.py "
                         "(no 'baseline' entry)")
    return state["baseline"]
