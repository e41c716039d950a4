"""SRL-MPC policy networks, PPO data path (GAE, masking, advantage normalisation), checkpoints."""

import math

import pytest
import torch
from tensordict import TensorDict

from srl_mpc_tensordict import keys as K
from srl_mpc_tensordict.config import ParamSpace
from srl_mpc_tensordict.envs import make_env
from srl_mpc_tensordict.perception.transforms import find_perception
from srl_mpc_tensordict.policy import (
    LOG_PROB,
    PolicyNetworks,
    load_srl_mpc,
    make_srl_mpc_policy,
    read_policy_checkpoint,
    save_policy_checkpoint,
)
from srl_mpc_tensordict.policy.networks import GSFEncoder
from srl_mpc_tensordict.training.config import TrainConfig, build_parser, config_from_args
from srl_mpc_tensordict.training.ppo import (
    ADVANTAGE,
    PPOModule,
    flatten_active,
    normalize_advantage,
)


@pytest.fixture(scope="module")
def batch_and_module():
    torch.manual_seed(0)
    # One in-process collector: the loss tests need one batch, not the default two workers.
    cfg = TrainConfig(n_robots=6, num_envs=2, frames_per_batch=240, minibatch=120, val_every=0,
                      collector="sync")
    module = PPOModule(cfg)
    col = module.make_collector()
    batch = next(iter(col))
    col.shutdown()
    return batch, module


def test_encoder_shapes_and_errors():
    enc = GSFEncoder()
    out = enc(torch.randn(2, 7, 3, 5, 5), torch.randn(2, 7, 4))
    assert out.shape == (2, 7, 36)
    with pytest.raises(ValueError, match="gsf"):
        enc(torch.randn(7, 2, 5, 5), torch.randn(7, 4))


def test_pipeline_applies_clipped_increments():
    env = make_env("random_polygon", n_robots=5, num_envs=2, seed=1)
    pol = make_srl_mpc_policy()
    td = env.reset()
    lam0 = td.get(K.MPC_PARAMS).clone()
    td = pol.pipeline(td)
    space = ParamSpace()
    d = td.get(K.DELTA_PARAMS)
    assert d.shape == (2, 5, 3)
    assert (d >= torch.tensor(space.delta_low) - 1e-6).all()
    assert (d <= torch.tensor(space.delta_high) + 1e-6).all()
    expected = (lam0 + d).clamp(torch.tensor(space.low), torch.tensor(space.high))
    torch.testing.assert_close(td.get(K.MPC_PARAMS), expected)
    assert td.get(K.ACTION).shape == (2, 5, 2) and torch.isfinite(td.get(K.ACTION)).all()
    assert td.get(LOG_PROB).shape == (2, 5)


def _gae_oracle(r, v, v_next, term, done, gamma, lmbda):
    """Textbook GAE recursion over time (dim 1) for (E, T, N, 1) tensors."""
    adv = torch.zeros_like(r)
    last = torch.zeros_like(r[:, 0])
    for t in reversed(range(r.shape[1])):
        delta = r[:, t] + gamma * v_next[:, t] * (~term[:, t]) - v[:, t]
        last = delta + gamma * lmbda * (~done[:, t]) * last
        adv[:, t] = last
    return adv


def test_gae_on_multi_agent_keys_matches_textbook(batch_and_module):
    batch, module = batch_and_module
    b = batch.clone()
    with torch.no_grad():
        module.gae(b)
        v = module.policy.critic(b.clone()).get(("agents", "state_value"))
        v_next = module.policy.critic(b.get("next").clone()).get(("agents", "state_value"))
    nxt = b.get("next")
    oracle = _gae_oracle(nxt.get(K.REWARD), v, v_next, nxt.get(K.TERMINATED), nxt.get(K.DONE),
                         module.cfg.gamma, module.cfg.gae_lambda)
    torch.testing.assert_close(b.get(ADVANTAGE), oracle, rtol=1e-4, atol=1e-4)


def test_advantage_normalised_per_robot_slot_on_active_frames():
    torch.manual_seed(1)
    adv = torch.randn(3, 7, 4, 1) * torch.tensor([1.0, 5.0, 0.1, 2.0])[:, None] + 3.0
    mask = torch.rand(3, 7, 4) > 0.3
    out = normalize_advantage(adv, mask)
    for n in range(4):
        a = out[..., n, 0][mask[..., n]]
        assert abs(float(a.mean())) < 1e-5
        assert abs(float(a.std()) - 1.0) < 1e-4


def test_inactive_frames_do_not_change_the_loss(batch_and_module):
    batch, module = batch_and_module
    b = batch.clone()
    with torch.no_grad():
        module.gae(b)
    active = b.get(K.ACTIVE).clone()
    active[:, ::2, 0] = False  # park every other frame of the first robot slot
    b.set(K.ACTIVE, active)
    torch.manual_seed(3)
    loss_a = module.loss(flatten_active(b))
    garbage = b.clone()
    inactive = ~active[..., 0]
    for key in (K.OBS_GSF, K.OBS_SELF, K.DELTA_PARAMS, LOG_PROB, ADVANTAGE):
        t = garbage.get(key).clone()
        t[inactive] = torch.randn_like(t[inactive]) * 100
        garbage.set(key, t)
    loss_b = module.loss(flatten_active(garbage))
    for k in ("loss_objective", "loss_critic"):
        torch.testing.assert_close(loss_a[k], loss_b[k])
    n_active = int(active.sum())
    assert flatten_active(b).shape[0] == n_active < active.numel()


def test_loss_runs_the_encoder_once_and_equals_the_full_critic_loss(batch_and_module):
    """The loss's critic is the head on the actor's feature; oracle: ClipPPOLoss with the full
    critic (encoder + head), which computes the encoder a second time."""
    from torchrl.objectives import ClipPPOLoss

    batch, module = batch_and_module
    b = batch.clone()
    with torch.no_grad():
        module.gae(b)
    data = flatten_active(b)
    cfg = module.cfg
    full = ClipPPOLoss(module.policy.actor, module.policy.critic, clip_epsilon=cfg.clip_epsilon,
                       entropy_coeff=cfg.entropy_coeff, critic_coeff=cfg.critic_coeff,
                       normalize_advantage=False, functional=False)
    full.set_keys(**{k: getattr(module.loss.tensor_keys, k) for k in (
        "action", "sample_log_prob", "value", "advantage", "value_target")})
    assert module.loss.critic_network is module.policy.critic[-1]
    params = list(module.networks.parameters())
    with torch.no_grad():  # off the zero-initialised actor output, so every weight has a gradient
        saved = [p.clone() for p in params]
        for p in params:
            p.add_(0.02 * torch.randn_like(p))
    calls = []
    hook = module.networks.encoder.register_forward_hook(lambda *a: calls.append(1))
    try:
        results = []
        for loss in (module.loss, full):
            module.networks.zero_grad()
            calls.clear()
            torch.manual_seed(5)
            out = loss(data.clone())
            (out["loss_objective"] + out["loss_critic"] + out["loss_entropy"]).backward()
            results.append((out, [p.grad.clone() for p in params], len(calls)))
    finally:
        hook.remove()
        with torch.no_grad():
            for p, v in zip(params, saved):
                p.copy_(v)
        module.networks.zero_grad()
    (mine, g_mine, n_mine), (ref, g_ref, n_ref) = results
    assert (n_mine, n_ref) == (1, 2)
    for k in ("loss_objective", "loss_critic", "loss_entropy"):
        torch.testing.assert_close(mine[k], ref[k])
    for a, r in zip(g_mine, g_ref):
        torch.testing.assert_close(a, r, rtol=1e-4, atol=1e-6)
    assert any(g.abs().sum() > 0 for g in g_mine[:8])  # the encoder's weights get a gradient


def test_checkpoint_from_before_the_head_only_critic_loads(batch_and_module):
    """Lightning checkpoints whose loss critic held the encoder too still load strictly."""
    _, module = batch_and_module
    sd = module.state_dict()
    old = {}
    for k, v in sd.items():
        if k.startswith("loss.critic_network.module."):
            old["loss.critic_network.module.1.module." + k[len("loss.critic_network.module."):]] = v
        else:
            old[k] = v
    for k, v in module.networks.encoder.state_dict().items():
        old["loss.critic_network.module.0.module." + k] = v
    ck = {"state_dict": old, "srl_mpc": {"frames_done": 7}}
    fresh = PPOModule(module.cfg)
    fresh.on_load_checkpoint(ck)
    fresh.load_state_dict(ck["state_dict"], strict=True)
    for (k, a), b in zip(fresh.state_dict().items(), sd.values()):
        torch.testing.assert_close(a, b, msg=k)
    assert fresh.frames_done == 7


def test_ppo_update_changes_weights_and_reports_losses(batch_and_module):
    batch, module = batch_and_module
    before = [p.detach().clone() for p in module.networks.parameters()]

    class _Opt:  # stand-in for the Lightning-wrapped optimizer outside a Trainer
        def __init__(self, params):
            self.opt = torch.optim.Adam(params, lr=1e-3)

        def zero_grad(self):
            self.opt.zero_grad()

        def step(self):
            self.opt.step()

    opt = _Opt(module.networks.parameters())
    module.optimizers = lambda: opt
    module.manual_backward = lambda loss: loss.backward()
    module.clip_gradients = lambda o, gradient_clip_val, gradient_clip_algorithm: \
        torch.nn.utils.clip_grad_norm_(module.networks.parameters(), gradient_clip_val)
    seen = []
    real_loss = module.loss

    class _Spy(torch.nn.Module):  # records the torch threads the loss runs with
        def forward(self, td):
            seen.append(torch.get_num_threads())
            return real_loss(td)

    module.loss = _Spy()
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        logs = module.ppo_update(batch.clone())
        after = torch.get_num_threads()
    finally:
        torch.set_num_threads(threads)
        module.loss = real_loss
    assert module.cfg.ppo_threads == 2
    assert seen and set(seen) == {2}  # PPO runs with cfg.ppo_threads ...
    assert after == 1  # ... and the collector's setting comes back
    assert {"loss_objective", "loss_critic", "loss_entropy"} <= set(logs)
    assert all(math.isfinite(v) for v in logs.values())
    changed = any(not torch.equal(a, p) for a, p in zip(before, module.networks.parameters()))
    assert changed


def test_checkpoint_roundtrip_and_errors(tmp_path):
    pol = make_srl_mpc_policy()
    from srl_mpc_tensordict.config import Formulation, RobotLimits

    path = save_policy_checkpoint(tmp_path / "p.pt", pol.networks, Formulation(), RobotLimits(),
                                  ParamSpace(), summary={"frames": 1})
    ctrl = load_srl_mpc(path)
    env = make_env("random_polygon", n_robots=4, num_envs=1, seed=2)
    td = env.reset()
    a = ctrl(td.clone()).get(K.DELTA_PARAMS)
    net = PolicyNetworks()
    net.load_state_dict(read_policy_checkpoint(path)["state_dict"])
    b = load_srl_mpc(path)(td.clone()).get(K.DELTA_PARAMS)
    torch.testing.assert_close(a, b)  # deterministic actor: same input, same Δλ
    with pytest.raises(FileNotFoundError, match="does not exist"):
        load_srl_mpc(tmp_path / "missing.pt")
    torch.save({"hello": 1}, tmp_path / "foreign.pt")
    with pytest.raises(ValueError, match="format"):
        load_srl_mpc(tmp_path / "foreign.pt")
    ck = read_policy_checkpoint(path)
    ck["state_dict"].pop(next(iter(ck["state_dict"])))
    torch.save(ck, tmp_path / "broken.pt")
    with pytest.raises(ValueError, match="does not match"):
        load_srl_mpc(tmp_path / "broken.pt")


def test_train_config_cli_and_validation(tmp_path):
    p = build_parser()
    helptext = p.format_help()
    assert "multiasync" in " ".join(helptext.split())  # the collector flag lists its choices
    for flag in ("--frames", "--frames-per-batch", "--minibatch", "--tracking-uri", "--collector",
                 "--val-seed", "--entropy-coeff"):
        assert flag in helptext
    args = p.parse_args(["--frames", "5000", "--num-envs", "3"])
    (tmp_path / "c.yaml").write_text("frames: 100\nn_robots: 7\n")
    cfg = config_from_args(args, str(tmp_path / "c.yaml"))
    assert (cfg.frames, cfg.num_envs, cfg.n_robots) == (5000, 3, 7)
    assert cfg.robot_frames_per_batch >= cfg.frames_per_batch
    assert TrainConfig().collector == "multisync"
    multi = TrainConfig(collector="multisync", workers=2, frames=10**6)
    sync = TrainConfig(collector="sync", frames=10**6)
    # frames_per_batch counts the PPO batch, whichever the collector: 2 workers × 5 steps × 8
    # worlds × 15 robots = 1200 and 9 steps × 120 = 1080 (the least whole steps ≥ 1000).
    assert (multi.steps_per_batch, multi.robot_frames_per_batch) == (5, 1200)
    assert (sync.steps_per_batch, sync.robot_frames_per_batch) == (9, 1080)
    assert multi.total_batches == -(-10**6 // 1200)
    (tmp_path / "bad.yaml").write_text("framez: 1\n")
    with pytest.raises(ValueError, match="framez"):
        config_from_args(p.parse_args([]), str(tmp_path / "bad.yaml"))
    with pytest.raises(ValueError, match="val_seed=100"):
        TrainConfig(val_seed=100)
    with pytest.raises(ValueError, match="collector"):
        TrainConfig(collector="async")


def test_flatten_keeps_agents_layout(batch_and_module):
    batch, module = batch_and_module
    batch = batch.clone()
    with torch.no_grad():
        module.gae(batch)
    flat = flatten_active(batch)
    assert isinstance(flat, TensorDict) and flat.ndim == 1
    assert flat.get(K.OBS_GSF).shape[1:] == (3, 5, 5)


def test_shipped_policy_loads_by_default_and_drives():
    from srl_mpc_tensordict.controllers import make_controller
    from srl_mpc_tensordict.policy import DEFAULT_CHECKPOINT

    assert DEFAULT_CHECKPOINT.is_file(), "the shipped policy file is missing"
    ctrl = make_controller("srl_mpc")
    summary = ctrl.checkpoint["summary"]
    assert summary["frames"] > 0 and "validation" in summary
    env = make_env("random_polygon", n_robots=6, num_envs=2, seed=5, formulation=ctrl.formulation)
    td = ctrl(env.reset())
    space = ParamSpace()
    lam = td.get(K.MPC_PARAMS)
    assert ((lam >= torch.tensor(space.low) - 1e-6) & (lam <= torch.tensor(space.high) + 1e-6)).all()
    assert torch.isfinite(td.get(K.ACTION)).all() and (td.get(K.MPC_STATUS) == 0).all()
    with pytest.raises(FileNotFoundError, match="does not exist"):
        make_controller("srl_mpc", checkpoint="no/such/policy.pt")


def test_untrained_policy_from_manual_initial_lambda_is_manual_mpc():
    """Δλ = 0 at the mode of a fresh actor, so starting from manual_mpc's λ reproduces manual_mpc
    action for action (oracle: the fixed-parameter controller)."""
    from torchrl.envs.utils import step_mdp

    from srl_mpc_tensordict.config import MANUAL_INITIAL, Formulation
    from srl_mpc_tensordict.controllers import make_controller
    from srl_mpc_tensordict.policy import deployed_controller

    torch.manual_seed(3)
    space = ParamSpace(initial=MANUAL_INITIAL)
    pol = make_srl_mpc_policy(Formulation(), params=space, networks=PolicyNetworks(-1.5))
    srl = deployed_controller(pol, Formulation(), space)
    manual = make_controller("manual_mpc")
    tds = {}
    for name, ctrl in (("srl", srl), ("manual", manual)):
        env = make_env("random_polygon", n_robots=8, num_envs=2, seed=11, **ctrl.env_kwargs())
        td, actions = env.reset(), []
        with torch.no_grad():
            for _ in range(15):
                td = env.step(ctrl(td))
                actions.append(td[K.ACTION].clone())
                td = step_mdp(td)
        tds[name] = (torch.stack(actions), td)
    assert torch.allclose(tds["srl"][0], tds["manual"][0], atol=1e-6)
    lam = tds["srl"][1][K.MPC_PARAMS]
    assert torch.allclose(lam, torch.tensor(MANUAL_INITIAL).expand_as(lam))


def test_initial_lambda_travels_with_the_checkpoint(tmp_path):
    from srl_mpc_tensordict.config import MANUAL_INITIAL, Formulation, RobotLimits

    space = ParamSpace(initial=MANUAL_INITIAL)
    path = save_policy_checkpoint(tmp_path / "p.pt", PolicyNetworks(), Formulation(), RobotLimits(),
                                  space)
    ctrl = load_srl_mpc(path)
    assert ctrl.params == space
    td = make_env("random_polygon", n_robots=4, num_envs=1, seed=2, **ctrl.env_kwargs()).reset()
    assert torch.allclose(td[K.MPC_PARAMS], torch.tensor(MANUAL_INITIAL).expand(1, 4, 3))


def test_lambda_space_and_train_config_reject_bad_values():
    with pytest.raises(ValueError, match=r"initial w_u=20.0 is outside"):
        ParamSpace(initial=(0.5, 20.0, 0.2))
    with pytest.raises(ValueError, match=r"lambda0_\* .*d_safe=0.1 is outside"):
        TrainConfig(lambda0_d_safe=0.1)
    with pytest.raises(ValueError, match="init_log_scale=1.0"):
        TrainConfig(init_log_scale=1.0)
    cfg = TrainConfig(lambda0_w_p=0.01, lambda0_w_u=10.0, reward_progress=1.5)
    assert cfg.param_space().initial == (0.01, 10.0, 0.2)
    assert cfg.reward_config().progress == 1.5


def test_frozen_lambda_component_stays_at_lambda0():
    from srl_mpc_tensordict.modules.params import ParameterUpdate

    cfg = TrainConfig(lambda0_w_p=0.01, lambda0_w_u=10.0, lambda_frozen="w_u")
    space = cfg.param_space()
    assert (space.low[1], space.high[1]) == (10.0, 10.0)
    assert (space.low[0], space.high[2]) == (0.01, 1.0)  # the others keep SPEC §5's box
    td = TensorDict({K.MPC_PARAMS: torch.tensor([[0.01, 10.0, 0.2]]),
                     K.DELTA_PARAMS: torch.tensor([[0.5, -0.5, 0.1]])}, [1])
    lam = ParameterUpdate(space)(td)[K.MPC_PARAMS][0]
    assert torch.allclose(lam, torch.tensor([0.51, 10.0, 0.3]))
    with pytest.raises(ValueError, match="lambda_frozen='w_v' names"):
        TrainConfig(lambda_frozen="w_v")


def test_frozen_lambda_space_survives_save_and_load(tmp_path):
    from srl_mpc_tensordict.config import Formulation, RobotLimits

    space = TrainConfig(lambda0_w_p=0.01, lambda0_w_u=10.0, lambda_frozen="w_u").param_space()
    path = save_policy_checkpoint(tmp_path / "p.pt", PolicyNetworks(), Formulation(), RobotLimits(),
                                  space)
    ctrl = load_srl_mpc(path)
    assert ctrl.params == space
    env = make_env("random_polygon", n_robots=3, num_envs=1, seed=2, **ctrl.env_kwargs())
    td = env.reset()
    td.set(K.MPC_PARAMS, torch.tensor([[[0.5, 2.0, 0.4]] * 3]))  # w_u outside the one-point Λ
    td.set(K.ACTION, torch.zeros(1, 3, 2))
    env.step(td)
    assert torch.allclose(find_perception(env).perceiver.params[0, :, 1], torch.full((3,), 10.0, dtype=torch.float64))
    assert torch.allclose(find_perception(env).perceiver.params[0, :, 0], torch.full((3,), 0.5, dtype=torch.float64))


def test_lambda_high_w_p_widens_the_box_and_travels_with_the_policy_file(tmp_path):
    """``lambda_high_w_p``: the top of Λ for w_p only; the exported file carries it, so the
    env clips the deployed λ to the same box. Oracle: SPEC §5's box for the other bounds, and
    the clip λ + Δλ ∈ Λ worked by hand."""
    from srl_mpc_tensordict.config import Formulation, ParamSpace, RobotLimits
    from srl_mpc_tensordict.modules.params import ParameterUpdate

    assert TrainConfig().param_space().high == ParamSpace().high  # default: SPEC §5
    space = TrainConfig(lambda0_w_p=0.01, lambda0_w_u=10.0, lambda_high_w_p=3.0).param_space()
    assert space.high == (3.0, *ParamSpace().high[1:]) and space.low == ParamSpace().low
    td = TensorDict({K.MPC_PARAMS: torch.tensor([[0.8, 10.0, 0.2], [2.8, 5.0, 0.2]]),
                     K.DELTA_PARAMS: torch.tensor([[0.5, 0.0, 0.0], [0.5, 0.0, 0.0]])}, [2])
    lam = ParameterUpdate(space)(td)[K.MPC_PARAMS]
    assert torch.allclose(lam[:, 0], torch.tensor([1.3, 3.0]))  # above SPEC's 1.0, clipped at 3
    path = save_policy_checkpoint(tmp_path / "p.pt", PolicyNetworks(), Formulation(),
                                  RobotLimits(), space)
    ctrl = load_srl_mpc(path)
    assert ctrl.params == space
    env = make_env("random_polygon", n_robots=2, num_envs=1, seed=2, **ctrl.env_kwargs())
    td = env.reset()
    td.set(K.MPC_PARAMS, torch.tensor([[[2.5, 5.0, 0.3], [4.0, 5.0, 0.3]]]))
    td.set(K.ACTION, torch.zeros(1, 2, 2))
    env.step(td)
    w_p = find_perception(env).perceiver.params[0, :, 0]
    assert torch.allclose(w_p, torch.tensor([2.5, 3.0], dtype=torch.float64))
    with pytest.raises(ValueError, match="lambda_high_w_p=-1.0 must be a finite number > 0"):
        TrainConfig(lambda_high_w_p=-1.0)
    with pytest.raises(ValueError, match=r"initial w_p=1.0 is outside Λ = \[0.01, 0.5\]"):
        TrainConfig(lambda0_w_p=1.0, lambda_high_w_p=0.5)


def test_kl_to_init_is_the_kl_of_the_tanh_normals_and_zero_at_the_start(batch_and_module):
    """``kl_to_init``'s penalty: closed-form KL of the pre-tanh Gaussians. Oracle: a Monte Carlo
    estimate of KL(π_θ ‖ π_init) on the actor's own TanhNormal distributions."""
    from srl_mpc_tensordict.policy import DEFAULT_CHECKPOINT

    batch, base = batch_and_module
    cfg = TrainConfig(**{**base.cfg.to_dict(), "init_from": str(DEFAULT_CHECKPOINT),
                         "kl_to_init": 0.5})
    module = PPOModule(cfg)
    batch = batch.clone()
    with torch.no_grad():
        module.gae(batch)
    data = flatten_active(batch)[:64]
    kl0 = module.kl_to_anchor(data)
    assert kl0.item() == 0.0  # the fine-tune starts at its anchor
    torch.manual_seed(1)
    with torch.no_grad():  # move the policy away from its anchor
        for p in module.networks.actor.parameters():
            p.add_(0.02 * torch.randn_like(p))
    kl = module.kl_to_anchor(data)
    kl.backward()
    assert kl.item() > 0 and any(p.grad is not None and p.grad.abs().sum() > 0
                                 for p in module.networks.actor.parameters())
    # Monte Carlo on the TanhNormals, over frames whose pre-tanh means are away from saturation.
    (anchor,) = module._anchor
    anchored = make_srl_mpc_policy(module.formulation, module.limits, module.param_space, anchor)
    with torch.no_grad():
        d_new = module.policy.actor.get_dist(data.clone())
        d_old = anchored.actor.get_dist(data.clone())
        x = d_new.sample((20000,))
        mc = (d_new.log_prob(x) - d_old.log_prob(x)).mean(0)  # (M,)
        loc, scale = module.networks.actor(module.networks.encoder(data.get(K.OBS_GSF),
                                                                   data.get(K.OBS_SELF)))
        loc0, scale0 = anchor.actor(anchor.encoder(data.get(K.OBS_GSF), data.get(K.OBS_SELF)))
        closed = torch.distributions.kl_divergence(torch.distributions.Normal(loc, scale),
                                                   torch.distributions.Normal(loc0, scale0)).sum(-1)
    ok = (loc.abs().amax(-1) < 1.5) & (loc0.abs().amax(-1) < 1.5)
    assert ok.sum() >= 8
    assert ((mc[ok] - closed[ok]).abs() <= 0.01 + 0.05 * closed[ok]).all()
    assert torch.isclose(kl.detach(), closed.mean(), rtol=1e-5)


def test_entropy_schedule_is_linear_in_frames_and_drives_the_loss(batch_and_module):
    """``entropy_coeff_final``: the coefficient the PPO update uses after f frames is
    c0 + (c1 − c0)·min(f / frames, 1). Oracle: that formula, and torchrl's entropy term,
    loss_entropy = −coefficient × entropy, on the loss the update computes."""
    batch, base = batch_and_module
    cfg = TrainConfig(**{**base.cfg.to_dict(), "frames": 4000, "entropy_coeff": 0.02,
                         "entropy_coeff_final": 0.004})
    for f, want in ((0, 0.02), (1000, 0.016), (2000, 0.012), (4000, 0.004), (9000, 0.004)):
        assert cfg.entropy_coeff_at(f) == pytest.approx(want)
    assert base.cfg.entropy_coeff_at(3000) == base.cfg.entropy_coeff  # no schedule: constant
    module = PPOModule(cfg)
    module.frames_done = 3000
    assert module.apply_entropy_schedule() == pytest.approx(0.008)  # what ppo_update calls first
    batch = batch.clone()
    with torch.no_grad():
        module.gae(batch)
        out = module.loss(flatten_active(batch)[:64])
    assert float(out["loss_entropy"]) == pytest.approx(-0.008 * float(out["entropy"]), rel=1e-5)
    with pytest.raises(ValueError, match="entropy_coeff_final=-0.1 must be >= 0"):
        TrainConfig(entropy_coeff_final=-0.1)


def test_kl_to_init_needs_an_anchor_and_a_non_negative_weight():
    with pytest.raises(ValueError, match="kl_to_init=0.1 needs init_from"):
        TrainConfig(kl_to_init=0.1)
    with pytest.raises(ValueError, match="kl_to_init=-1.0 must be >= 0"):
        TrainConfig(kl_to_init=-1.0, init_from="x.pt")
    assert PPOModule(TrainConfig(n_robots=6, num_envs=2, collector="sync"))._anchor == ()


def test_a_mix_switches_the_collector_at_each_stage_turn_on_new_worlds():
    """``TrainConfig.mix``: the batches follow the curriculum's N, each turn on its own worlds,
    and a stage switch is not counted as a collector restart."""
    from srl_mpc_tensordict.training.ppo import CollectorDataset

    cfg = TrainConfig(mix="random_polygon:4:1,circular:6:1", num_envs=1, frames_per_batch=24,
                      minibatch=24, val_every=0, collector="sync")
    module = PPOModule(cfg)
    ds = CollectorDataset(module.make_collector,
                          stage_of=lambda: cfg.stage_at(module.batches_done)[0])
    robots, starts = [], []
    for batch in ds:
        robots.append(batch.get(K.ACTIVE).shape[-2])
        starts.append(batch.get(K.STATE)[0, 0].clone())
        module.batches_done += 1
        if module.batches_done == 3:
            break
    assert robots == [4, 6, 4]
    assert ds.rebuilds == 0
    assert not torch.equal(starts[0], starts[2])  # turn 2 draws new random_polygon worlds
