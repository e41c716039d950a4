"""The multisync weight sync reports a worker that fails to take new weights (TorchRL 0.14.1's
own waits for it forever): real MultiSyncCollector, real worker processes."""

import time

import pytest
import torch
from tensordict.nn import TensorDictModule
from torchrl.collectors import MultiSyncCollector

from srl_mpc_tensordict import keys as K
from srl_mpc_tensordict.envs import make_env
from srl_mpc_tensordict.training.weight_sync import ReportingWeightSyncScheme, WeightSyncError

ROBOTS = [{"start": [2.0, 5.0, 0.0], "goal": [8.0, 5.0], "footprint": [[-0.1, -0.1], [0.1, -0.1],
                                                                      [0.1, 0.1], [-0.1, 0.1]]}]


def _env():
    return make_env("custom", robots=ROBOTS, mode="training")


class FailingScheme(ReportingWeightSyncScheme):
    """A worker that cannot apply new weights (its first weights come at start-up, not
    through the receiver thread)."""

    def _apply_received_weights(self):
        raise RuntimeError("injected: the worker cannot apply these weights")


class SilentScheme(ReportingWeightSyncScheme):
    """A worker that never answers (its receiver thread is gone)."""

    def _background_receive_loop(self):
        return


def _collector(scheme):
    policy = TensorDictModule(torch.nn.Linear(3, 2), in_keys=[K.STATE], out_keys=[K.ACTION])
    return policy, MultiSyncCollector([_env, _env], policy, frames_per_batch=4, total_frames=-1,
                                      num_threads=1, weight_sync_schemes={"policy": scheme})


@pytest.mark.parametrize("scheme, match", [
    (FailingScheme(ack_timeout_s=20),
     "(?s)worker 0 failed to apply the new weights:.*RuntimeError: injected: the worker"),
    (SilentScheme(ack_timeout_s=2), "did not acknowledge the new weights within 2 s"),
])
def test_a_worker_that_fails_to_take_weights_is_reported_not_waited_for(scheme, match):
    policy, collector = _collector(scheme)
    try:
        next(iter(collector))
        with torch.no_grad():
            policy.module.weight.add_(1.0)
        t0 = time.monotonic()
        with pytest.raises(WeightSyncError, match=match):
            collector.update_policy_weights_()
        assert time.monotonic() - t0 < 25
    finally:
        for proc in collector.procs:
            proc.kill()


def test_healthy_workers_acknowledge_and_receive_the_weights():
    policy, collector = _collector(ReportingWeightSyncScheme(ack_timeout_s=20))
    try:
        it = iter(collector)
        next(it)
        with torch.no_grad():
            policy.module.weight.zero_()
            policy.module.bias.fill_(0.25)
        collector.update_policy_weights_()
        batch = next(it)
        # every worker's policy now writes the bias (the env clamps v to its increment bound)
        assert torch.allclose(batch.get(K.ACTION), torch.full_like(batch.get(K.ACTION), 0.25))
    finally:
        collector.shutdown()


def test_the_training_dataset_replaces_a_collector_whose_worker_failed():
    from srl_mpc_tensordict.training.ppo import CollectorDataset

    class Broken:
        def update_policy_weights_(self):
            raise WeightSyncError("collector worker 1 failed to apply the new weights: boom")

    data = CollectorDataset(lambda rebuild: Broken(), stall_s=300)
    data.collector = Broken()
    data.update_weights()
    assert data._stalled == ("sending the new weights to the collector: collector worker 1 "
                             "failed to apply the new weights: boom")
