"""Online latency estimate (``modules/latency.py``) against the env's own action delay."""

import pytest
import torch
from torchrl.envs.utils import step_mdp

from srl_mpc_tensordict import keys as K
from srl_mpc_tensordict import make_controller, make_env
from srl_mpc_tensordict.modules.latency import LATENCY, LatencyAdaptiveMPC
from srl_mpc_tensordict.perturbations import make_perturbation


def _rollout(ctrl, transforms=(), steps=40, n=8, seed=1000):
    env = make_env("random_polygon", n_robots=n, num_envs=2, seed=seed, transforms=list(transforms),
                   **ctrl.env_kwargs())
    td = env.reset()
    ctrl.reset()
    actions, estimates = [], []
    for _ in range(steps):
        td = ctrl(td)
        actions.append(td[K.ACTION].clone())
        if LATENCY in td.keys(True):
            estimates.append(td[LATENCY].clone())
        td = step_mdp(env.step(td))
    return torch.stack(actions), estimates


def test_without_latency_the_wrapper_changes_nothing():
    wrapped = make_controller("manual_mpc")
    assert any(isinstance(m, LatencyAdaptiveMPC) for m in wrapped.module)
    plain = make_controller("manual_mpc", latency_max_steps=0)
    assert not any(isinstance(m, LatencyAdaptiveMPC) for m in plain.module)
    a, est = _rollout(wrapped)
    b, _ = _rollout(plain)
    assert torch.equal(a, b)  # bit-identical
    assert all(not e.any() for e in est)


@pytest.mark.parametrize("k", [1, 2, 3])
def test_each_robot_finds_the_unannounced_delay(k):
    ctrl, transforms = make_perturbation("action_delay", k, make_controller("manual_mpc"))
    _, est = _rollout(ctrl, transforms, steps=12)
    # every robot knows K after a few steps of its own motion (it starts from rest)
    assert (est[-1] == k).all(), est[-1].flatten().tolist()


def test_delay_beyond_the_bound_takes_the_largest():
    ctrl, transforms = make_perturbation("action_delay", 5, make_controller("manual_mpc"))
    _, est = _rollout(ctrl, transforms, steps=14)
    assert (est[-1] == 3).all()
