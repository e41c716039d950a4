"""Training on TorchRL's ``MultiAsyncCollector`` (``collector="multiasync"``): each batch is one
worker's worlds, the workers go on collecting during the update, and new weights reach them."""

import pytest
import torch

from srl_mpc_tensordict.training.config import TrainConfig

TINY = {"frames": 2000, "frames_per_batch": 200, "minibatch": 100, "num_envs": 2,
        "n_robots": 4, "val_every": 0, "collector": "multiasync", "workers": 2}


def test_batch_size_threads_and_batch_count_follow_one_worker_per_batch(monkeypatch):
    cfg = TrainConfig(**TINY)
    # One worker fills a batch: ceil(200 / (2 worlds × 4 robots)) = 25 steps, 200 robot-frames.
    assert (cfg.steps_per_batch, cfg.robot_frames_per_batch) == (25, 200)
    assert cfg.total_batches == 10
    assert cfg.remote_workers and not TrainConfig(collector="sync").remote_workers
    # The update shares the cores with the collecting workers: at most cores - workers threads.
    monkeypatch.setattr("os.sched_getaffinity", lambda pid: {0, 1})
    assert TrainConfig(**TINY, ppo_threads=2).ppo_threads_used == 1
    monkeypatch.setattr("os.sched_getaffinity", lambda pid: set(range(8)))
    assert TrainConfig(**TINY, ppo_threads=4).ppo_threads_used == 4
    assert TrainConfig(**{**TINY, "collector": "multisync"}, ppo_threads=2).ppo_threads_used == 2


# About 15 s on 2 cores (two worker processes that build the env and the MPC).
def test_batches_come_from_one_worker_and_new_weights_reach_the_workers():
    from srl_mpc_tensordict.training.ppo import PPOModule

    module = PPOModule(TrainConfig(**TINY))
    cfg = module.cfg
    hi = torch.tensor(module.param_space.delta_high)
    collector = module.make_collector()
    try:
        it = iter(collector)
        batch = next(it)
        assert batch.batch_size == torch.Size([cfg.num_envs, cfg.steps_per_batch])
        assert batch.get(("agents", "active")).shape[2] == cfg.n_robots
        delta = batch.get(("agents", "delta_params"))
        assert not torch.allclose(delta, hi.expand_as(delta), atol=1e-3)  # a fresh policy

        # Weights the workers have not seen: every Δλ at its upper bound (loc ≫ 0, scale e⁻⁵).
        last = module.networks.actor.net[-1]
        with torch.no_grad():
            last.weight.zero_()
            last.bias.copy_(torch.tensor([20.0] * 3 + [-10.0] * 3))
        # TorchRL's shared-memory weight sync keeps the trainer's parameters in shared memory,
        # so the workers see an update as it happens; update_policy_weights_ tells them too.
        collector.update_policy_weights_()
        # A worker may hand over the batch it was collecting (old weights) before its next one.
        later = [next(it) for _ in range(2 * cfg.workers + 1)]
        delta = later[-1].get(("agents", "delta_params"))
        torch.testing.assert_close(delta, hi.expand_as(delta), atol=1e-3, rtol=0)
    finally:
        collector.shutdown()


@pytest.mark.slow
def test_a_short_multiasync_training_run_completes(tmp_path):
    import json
    import os
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    cmd = [sys.executable, str(root / "lightning_jobs" / "train.py"), "--collector", "multiasync",
           "--frames", "2000", "--frames-per-batch", "200", "--minibatch", "100",
           "--num-envs", "2", "--n-robots", "4", "--val-every", "0", "--out-dir",
           str(tmp_path / "out"), "--tracking-uri", f"sqlite:///{tmp_path / 'mlflow.db'}"]
    proc = subprocess.run(cmd, cwd=tmp_path, capture_output=True, text=True, timeout=600,
                          env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "from one of 2 workers" in proc.stdout
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert summary["frames"] >= 2000
