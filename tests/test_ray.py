"""Training on Ray (``collector="ray"``): batches from Ray actors, new weights reach them."""

import pytest
import torch

from srl_mpc_tensordict.training.config import TrainConfig

TINY = {"frames": 2000, "frames_per_batch": 200, "minibatch": 100, "num_envs": 2,
        "n_robots": 4, "val_every": 0, "collector": "ray", "workers": 2}


def test_ray_collector_is_a_named_option_with_a_clear_error_without_ray(monkeypatch):
    import builtins

    from srl_mpc_tensordict.training.ppo import PPOModule

    real = builtins.__import__

    def no_ray(name, *a, **kw):
        if name == "ray" or name.startswith("ray."):
            raise ImportError("No module named 'ray'")
        return real(name, *a, **kw)

    monkeypatch.setattr(builtins, "__import__", no_ray)
    with pytest.raises(ImportError, match=r"pip install -e '\.\[ray\]'"):
        PPOModule(TrainConfig(**TINY)).make_collector()
    with pytest.raises(ValueError, match="allowed: 'sync', 'multisync', 'ray', 'multiasync'"):
        TrainConfig(collector="rai")


# About 40 s on 2 cores (a local Ray, two actors that build the env and the MPC).
@pytest.mark.slow
def test_ray_batches_have_every_worker_and_new_weights_reach_the_workers():
    pytest.importorskip("ray", reason="needs the [ray] extra (make test-slow installs it)")
    import ray

    from srl_mpc_tensordict.training.ppo import PPOModule

    module = PPOModule(TrainConfig(**TINY))
    cfg = module.cfg
    collector = module.make_collector()
    try:
        batch = next(iter(collector))
        # Every worker's worlds side by side, as the multisync collector gives them.
        assert batch.batch_size == torch.Size([cfg.workers * cfg.num_envs, cfg.steps_per_batch])
        assert batch.get(("agents", "active")).shape[2] == cfg.n_robots

        name, param = next(iter(module.policy.pipeline.named_parameters()))
        with torch.no_grad():
            param.add_(0.5)  # a weight change the workers have not seen
        before = [ray.get(w.cascade_execute.remote("policy.state_dict"))[name]
                  for w in collector.remote_collectors]
        assert not any(torch.equal(b, param) for b in before)
        collector.update_policy_weights_()
        after = [ray.get(w.cascade_execute.remote("policy.state_dict"))[name]
                 for w in collector.remote_collectors]
        assert all(torch.equal(a, param.detach()) for a in after)
        # The MPC layer's problem data are constants, not weights: not in the state sent.
        assert not [k for k in module.policy.pipeline.state_dict() if "_layer" in k]
    finally:
        collector.shutdown()
