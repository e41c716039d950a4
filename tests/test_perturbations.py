"""Robustness perturbations (SPEC §7): identity at level 0, real delays, noisy GSFs over an exact
simulator, seeding, errors, and the evaluate / evaluate.py hooks."""

import csv
from typing import ClassVar

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModuleBase
from torchrl.envs.utils import check_env_specs, step_mdp

from srl_mpc_tensordict import keys as K
from srl_mpc_tensordict.controllers import Controller, make_controller
from srl_mpc_tensordict.envs import WorldConfig, make_env
from srl_mpc_tensordict.modules.mpc import SRLMPCModule
from srl_mpc_tensordict.perception.transforms import find_perception
from srl_mpc_tensordict.perturbations import (
    ActionDelay,
    DelayedParamsMPC,
    NeighbourPositionNoise,
    PerceptionNoise,
    make_perturbation,
)

SQ = [[-0.2, -0.2], [0.2, -0.2], [0.2, 0.2], [-0.2, 0.2]]
# Two squares facing each other along x, 0.6 m apart, goals far away (nobody arrives).
FACING = [{"start": [1.0, 5.0, 0.0], "goal": [9.0, 9.0], "footprint": SQ},
          {"start": [1.8 + 0.2, 5.0, 0.0], "goal": [9.0, 1.0], "footprint": SQ}]


@pytest.fixture(autouse=True)
def _one_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    with torch.no_grad():
        yield
    torch.set_num_threads(threads)


def _rollout(name, level, steps=12, controller="rule_mpc", n=4, seed=100):
    ctrl = make_controller(controller)
    transforms = []
    if name is not None:
        ctrl, transforms = make_perturbation(name, level, ctrl, seed=seed)
    env = make_env("random_polygon", n_robots=n, num_envs=2, seed=seed, transforms=transforms)
    return env.rollout(steps, ctrl, break_when_any_done=False)


@pytest.mark.parametrize("name", ["noise", "action_delay", "param_delay"])
def test_level_zero_is_the_unperturbed_run(name):
    ref = _rollout(None, None)
    out = _rollout(name, 0)
    for key in (K.ACTION, K.STATE, K.GSF_DISTANCE, K.MPC_PARAMS, ("next", *K.STATE)):
        assert torch.equal(out[key], ref[key]), key


def test_perturbed_envs_pass_check_env_specs():
    for name, level in (("noise", 0.05), ("action_delay", 2)):
        _, transforms = make_perturbation(name, level, make_controller("manual_mpc"), seed=1)
        check_env_specs(make_env("random_polygon", n_robots=5, num_envs=2, seed=3,
                                 transforms=transforms))


def _commands(t, b, n):
    # Smooth commands within the rate limits (dv 0.2 m/s, dω 0.4 rad/s per step), so the applied
    # velocity equals the (delayed) command exactly.
    v = 0.1 * (t + 1) + 0.01 * torch.arange(n)
    w = 0.05 * (-1) ** t + 0.01 * torch.arange(n)
    return torch.stack([v, w], -1).expand(b, n, 2).clone()


@pytest.mark.parametrize("k", [1, 3])
def test_action_delay_applies_the_command_k_steps_earlier(k):
    env = make_env("custom", robots=FACING, num_envs=2, transforms=[ActionDelay(k)])
    b, n = 2, 2
    td = env.reset()
    for t in range(8):
        cmd = _commands(t, b, n)
        td.set(K.ACTION, cmd)
        td = env.step(td)
        assert torch.equal(td[K.ACTION], cmd)  # the caller's tensordict keeps the command
        applied = td["next", *K.VELOCITY].double()
        expected = _commands(t - k, b, n).double() if t >= k else torch.zeros(b, n, 2).double()
        assert torch.allclose(applied, expected.float().double(), atol=1e-6), t
        td = step_mdp(td)
    env.reset()  # a full reset clears the FIFO: the robots stand still again
    td = env.reset()
    td.set(K.ACTION, _commands(0, b, n))
    assert torch.equal(env.step(td)["next", *K.VELOCITY], torch.zeros(b, n, 2))


def test_action_delay_partial_reset_clears_only_reset_robots():
    delay = ActionDelay(2)
    env = make_env("random_polygon", n_robots=3, num_envs=2, seed=5, mode="training",
                   transforms=[delay])
    td = env.reset()
    for t in range(2):
        td.set(K.ACTION, _commands(t, 2, 3))
        td = step_mdp(env.step(td))
    before = delay._buffer.clone()
    assert before.abs().sum() > 0
    mask = torch.zeros(2, 3, 1, dtype=torch.bool)
    mask[1, 0] = True
    env.reset(TensorDict({"agents": TensorDict({"_reset": mask}, [2, 3])}, [2]))
    rows = mask[..., 0]
    assert torch.equal(delay._buffer[:, rows], torch.zeros_like(before[:, rows]))
    assert torch.equal(delay._buffer[:, ~rows], before[:, ~rows])


class _RampParams(TensorDictModuleBase):
    """λ_t = (0.5, 5, 0.2 + 0.02 t) at its t-th call (inside the admissible box for t ≤ 40)."""

    in_keys: ClassVar = [K.STATE]
    out_keys: ClassVar = [K.MPC_PARAMS]

    def __init__(self):
        super().__init__()
        self.t = 0

    def reset(self):
        self.t = 0

    def lam(self, t):
        return torch.tensor([0.5, 5.0, 0.2 + 0.02 * t])

    def forward(self, td):
        state = td.get(K.STATE)
        td.set(K.MPC_PARAMS, self.lam(self.t).to(state).expand(*state.shape[:-1], 3).clone())
        self.t += 1
        return td


@pytest.mark.parametrize("k", [1, 3])
def test_param_delay_mpc_sees_lambda_k_steps_earlier_env_carries_current(k):
    ramp = _RampParams()
    ctrl = Controller("ramp_mpc", ramp, SRLMPCModule())
    delayed, transforms = make_perturbation("param_delay", k, ctrl, seed=0)
    assert transforms == []
    assert isinstance(delayed.module[1], DelayedParamsMPC) and delayed.name == "ramp_mpc"
    assert isinstance(ctrl.module[1], SRLMPCModule)  # the original controller is left alone
    seen = []
    mpc = delayed.module[1].mpc
    mpc.register_forward_pre_hook(lambda m, args: seen.append(args[0].get(K.MPC_PARAMS).clone()))
    env = make_env("random_polygon", n_robots=3, num_envs=1, seed=7)
    td = env.reset()
    delayed.reset()
    for t in range(6):
        td = delayed(td)
        lam_mpc = seen[-1][0, 0]
        assert torch.allclose(lam_mpc, ramp.lam(max(t - k, 0)).float()), t
        assert torch.allclose(td[K.MPC_PARAMS][0, 0], ramp.lam(t).float())
        td = env.step(td)
        assert torch.allclose(td["next", *K.MPC_PARAMS][0, 0], ramp.lam(t).float(), atol=1e-6)
        td = step_mdp(td)


def test_param_delay_changes_rule_controller_only_through_lambda():
    ctrl, _ = make_perturbation("param_delay", 2, make_controller("manual_mpc"), seed=0)
    assert any(isinstance(m, DelayedParamsMPC) for m in ctrl.modules())
    ref = _rollout(None, None, controller="manual_mpc")
    out = _rollout("param_delay", 2, controller="manual_mpc")
    # manual_mpc's λ is constant: a delayed copy of it is the same λ.
    assert torch.equal(out[K.ACTION], ref[K.ACTION])


def test_noise_changes_gsfs_not_the_simulator():
    from srl_mpc_tensordict.config import Formulation

    # The default reference turns away from perceived neighbours ahead (avoid_turn_rad), so it
    # legitimately sees the noise; with the turn off it must be exactly the noise-free reference.
    form = Formulation(avoid_turn_rad=0.0)

    def run(transforms):
        env = make_env("random_polygon", n_robots=6, num_envs=2, seed=11, transforms=transforms,
                       formulation=form)
        td, out = env.reset(), []
        for t in range(6):
            td.set(K.ACTION, _commands(t, 2, 6))
            td = env.step(td)
            out.append(td["next"].clone())
            td = step_mdp(td)
        return torch.stack(out, 1)

    exact = run([])
    noisy = run([PerceptionNoise(0.1, seed=3)])
    for key in (K.STATE, K.VELOCITY, K.NOMINAL_STATES, K.REFERENCE_STATES, K.NEAREST_DISTANCE,
                K.REWARD, K.COLLIDED):
        assert torch.equal(noisy[key], exact[key]), key
    assert not torch.allclose(noisy[K.GSF_DISTANCE], exact[K.GSF_DISTANCE])
    assert not torch.allclose(noisy[K.GSF_DIRECTION], exact[K.GSF_DIRECTION])
    assert torch.equal(noisy[K.OBS_GSF][..., 2, :, :], noisy[K.GSF_DISTANCE])
    again = run([PerceptionNoise(0.1, seed=3)])
    other = run([PerceptionNoise(0.1, seed=4)])
    assert torch.equal(again[K.GSF_DISTANCE], noisy[K.GSF_DISTANCE])
    assert not torch.equal(other[K.GSF_DISTANCE], noisy[K.GSF_DISTANCE])


def test_noise_model_at_zero_sigma_matches_exact_gsf():
    exact = make_env("nonconvex", n_robots=6, num_envs=2, seed=2).reset()
    env = make_env("nonconvex", n_robots=6, num_envs=2, seed=2)
    find_perception(env).gsf_model = NeighbourPositionNoise(0.0)
    forced = env.reset()
    assert torch.equal(forced[K.GSF_NEIGHBOR], exact[K.GSF_NEIGHBOR])
    assert torch.allclose(forced[K.GSF_DISTANCE], exact[K.GSF_DISTANCE], atol=1e-6)
    assert torch.allclose(forced[K.GSF_DIRECTION], exact[K.GSF_DIRECTION], atol=1e-5)


@pytest.mark.parametrize("alpha", [1.0, 0.15])
def test_noise_shifts_observed_distance_by_sigma_independently_per_observer(alpha):
    """The sensed distance errs by the neighbour's ε (α = 1, no filter) or by the filtered
    error, σ √(α / (2 − α)) (the default Formulation.position_filter)."""
    from srl_mpc_tensordict.config import Formulation

    sigma = 0.05
    env = make_env("custom", robots=FACING, transforms=[PerceptionNoise(sigma, seed=9)],
                   formulation=Formulation(position_filter=alpha))
    td = env.reset()
    d = []
    for _ in range(150):
        td.set(K.ACTION, torch.zeros(1, 2, 2))  # robots stand still: only the noise changes
        td = step_mdp(env.step(td))
        d.append(td[K.GSF_DISTANCE][0, :, 0, 0].double())
    err = torch.stack(d) - 0.6  # faces 0.6 m apart: d̄ error = x component of the neighbour's ε
    scale = sigma * (alpha / (2 - alpha)) ** 0.5
    assert err.mean(0).abs().max() < 3 * sigma / 150**0.5 + 1e-3
    assert torch.allclose(err.std(0), torch.full((2,), scale, dtype=torch.float64), rtol=0.3)
    corr = torch.corrcoef(err.T)[0, 1]
    assert corr.abs() < 0.3
    assert torch.equal(td[K.STATE][0, :, :2], torch.tensor([[1.0, 5.0], [2.0, 5.0]]))


def test_noise_independent_of_batching():
    def world0(num_envs):
        transforms = [PerceptionNoise(0.1, seed=1)]
        env = make_env("random_polygon", n_robots=5, num_envs=num_envs, seed=4,
                       transforms=transforms)
        env.base_env.set_episodes(list(range(num_envs)))
        return env.reset()[K.GSF_DISTANCE][0]

    assert torch.equal(world0(1), world0(3))


@pytest.mark.parametrize("name, level, match", [
    ("jitter", 0.1, "perturbation='jitter' is unknown; allowed"),
    ("noise", -0.1, "level=-0.1 for perturbation='noise'.*>= 0"),
    ("noise", float("nan"), "must be a finite number"),
    ("noise", None, "level=None.*finite number"),
    ("action_delay", 1.5, "level=1.5 for perturbation='action_delay'.*integer >= 0"),
    ("param_delay", -1, "level=-1 for perturbation='param_delay'"),
    ("action_delay", True, "finite number"),
])
def test_bad_name_or_level(name, level, match):
    with pytest.raises(ValueError, match=match):
        make_perturbation(name, level, make_controller("manual_mpc"), seed=0)


def test_param_delay_refuses_baselines():
    with pytest.raises(ValueError, match="controller='orca' has none"):
        make_perturbation("param_delay", 2, make_controller("orca"), seed=0)
    _, transforms = make_perturbation("action_delay", 2, make_controller("orca"), seed=0)
    assert len(transforms) == 1  # the env-side perturbations compose with any controller


def test_evaluate_and_job_report_perturbation(tmp_path):
    from lightning_jobs.evaluate import main
    from srl_mpc_tensordict.evaluation import evaluate

    res = evaluate("manual_mpc", n_robots=3, episodes=1, seed=100, perturbation="action_delay",
                   level=2, progress=False, env_kwargs={"world": WorldConfig(max_steps=15)})
    assert res.summary["perturbation"] == "action_delay" and res.summary["level"] == 2
    main(["--controllers", "orca", "--robots", "3", "--episodes", "1", "--perturbation", "noise",
          "--level", "0.05", "--gifs", "0", "--no-mlflow", "--threads", "1", "--out", str(tmp_path)])
    rows = list(csv.DictReader((tmp_path / "results.csv").open()))
    assert rows[0]["perturbation"] == "noise" and float(rows[0]["level"]) == 0.05
    with pytest.raises(SystemExit, match="--perturbation and --level go together"):
        main(["--perturbation", "noise", "--no-mlflow", "--out", str(tmp_path)])


class _SpyBaseline(TensorDictModuleBase):
    """Reads raw robot states like the VO baselines; records them; action = own (x, y)."""

    in_keys: ClassVar = [K.STATE, K.GOAL]
    out_keys: ClassVar = [K.ACTION]

    def __init__(self):
        super().__init__()
        self.seen = []

    def forward(self, td):
        state = td.get(K.STATE)
        self.seen.append(state.clone())
        td.set(K.ACTION, state[..., :2].clone())
        return td


def test_noise_on_raw_state_controllers_uses_per_observer_copies():
    spy = _SpyBaseline()
    ctrl, transforms = make_perturbation("noise", 0.1, Controller("spy", spy), seed=5)
    env = make_env("random_polygon", n_robots=4, num_envs=2, seed=8, transforms=transforms)
    td = env.reset()
    td = ctrl(td)
    copies = spy.seen[-1].view(2, 4, 4, 3)  # (world, observer, robot, 3)
    eps = ctrl.module[0].model.offsets(td["episode"], td["step"], 4).float()
    assert torch.allclose(copies[..., :2] - td[K.STATE][:, None, :, :2], eps, atol=1e-6)
    ar = torch.arange(4)
    assert torch.equal(copies[:, ar, ar], td[K.STATE])  # each observer's own state is exact
    assert torch.equal(td[K.ACTION], td[K.STATE][..., :2])
    assert eps.abs().sum() > 0


def test_noise_perturbs_orca():
    ref = _rollout(None, None, controller="orca", steps=10, n=6)
    out = _rollout("noise", 0.1, controller="orca", steps=10, n=6)
    assert torch.equal(out[K.STATE][:, 0], ref[K.STATE][:, 0])
    assert not torch.equal(out[K.ACTION], ref[K.ACTION])


@pytest.mark.parametrize("k", [1, 2])
def test_delay_compensation_predicts_the_state_the_env_reaches(k):
    """Oracle: the simulator. The state the compensated MPC plans from at step t is where the env
    puts the robot at step t + K, after applying the K queued commands."""
    from srl_mpc_tensordict.perturbations import DelayCompensatedMPC, make_perturbation

    robots = [{"start": [1, 5, 0.3], "goal": [9, 5], "footprint": SQ},
              {"start": [5, 1, 1.5], "goal": [5, 9], "footprint": SQ}]
    ctrl, transforms = make_perturbation("action_delay", k, make_controller("manual_mpc"),
                                         compensate=True)
    wrapper = [m for m in ctrl.module if isinstance(m, DelayCompensatedMPC)]
    assert len(wrapper) == 1
    env = make_env("custom", robots=robots, transforms=transforms)
    td = env.reset()
    ctrl.reset()
    predictions, states = [], [td[K.STATE][0].double().clone()]
    for _ in range(12):
        td = ctrl(td)
        predictions.append(wrapper[0].last_prediction[0].double().clone())
        td = step_mdp(env.step(td))
        states.append(td[K.STATE][0].double().clone())
    for t in range(len(predictions) - k):
        assert torch.allclose(predictions[t], states[t + k], atol=1e-5), t
    assert not torch.allclose(states[k + 4], states[4], atol=1e-3)  # the robots do move


def test_delay_compensation_changes_the_plan_and_refuses_baselines():
    from srl_mpc_tensordict.perturbations import make_perturbation

    plain, _ = make_perturbation("action_delay", 2, make_controller("manual_mpc"))
    comp, _ = make_perturbation("action_delay", 2, make_controller("manual_mpc"), compensate=True)
    assert SRLMPCModule in [m.__class__ for m in plain.modules()]
    assert SRLMPCModule not in [m.__class__ for m in comp.module]  # wrapped
    with pytest.raises(ValueError, match="compensate=True needs a controller with an MPC stage"):
        make_perturbation("action_delay", 1, make_controller("orca"), compensate=True)


def test_delay_compensation_uses_only_the_robots_own_queued_commands():
    """Decentralised (SPEC §9): with delay compensation a robot predicts from its own queued
    commands; changing the other robots' queued commands leaves its command unchanged."""
    import math

    from srl_mpc_tensordict.perturbations import DelayCompensatedMPC, make_perturbation

    robots = []
    for i in range(4):
        a = i * math.pi / 2
        robots.append({"start": [5 + 1.1 * math.cos(a), 5 + 1.1 * math.sin(a), a + math.pi],
                       "goal": [5 - 3 * math.cos(a), 5 - 3 * math.sin(a)], "footprint": SQ})
    ctrl, transforms = make_perturbation("action_delay", 2, make_controller("manual_mpc"),
                                         compensate=True)
    wrapper = next(m for m in ctrl.module if isinstance(m, DelayCompensatedMPC))
    env = make_env("custom", robots=robots, transforms=transforms)
    td = env.reset()
    ctrl.reset()
    guarded = 0
    gen = torch.Generator().manual_seed(0)
    for _ in range(8):
        queue = wrapper._queue.clone() if wrapper._queue is not None else None
        ref = ctrl(td.clone())
        guarded += int(ref[K.GUARD].sum())
        if queue is not None:
            for i in range(4):
                wrapper._queue = queue.clone()
                others = torch.rand(queue.shape, generator=gen, dtype=queue.dtype) * 2 - 0.5
                keep = torch.arange(4) == i
                wrapper._queue[:, :, ~keep] = others[:, :, ~keep]
                out = ctrl(td.clone())
                assert torch.equal(out[K.ACTION][:, i], ref[K.ACTION][:, i])
            wrapper._queue = torch.cat([queue[1:], ref[K.ACTION].detach().to(queue.dtype)[None]])
        td = step_mdp(env.step(ref))
    assert guarded > 0  # the guard had decisions to make


def test_position_filter_recursion_and_error_scale():
    """Formulation.position_filter α: e_t = α ε_t + (1 − α) e_{t−1} per observer and neighbour
    (oracle: the recursion on the raw draws), restarted at a new episode and for pairs not
    sensed at the last step; its error std is σ √(α / (2 − α))."""
    sigma, alpha, n = 0.1, 0.3, 3
    model = NeighbourPositionNoise(sigma, seed=2)
    ep = torch.tensor([5, 6])
    raw = [model.offsets(ep, torch.tensor([t, t]), n) for t in range(400)]
    assert torch.equal(model.filtered_offsets(ep, torch.tensor([0, 0]), n, 1.0), raw[0])
    e, out = raw[0], [model.filtered_offsets(ep, torch.tensor([0, 0]), n, alpha)]
    for t in range(1, 400):
        e = alpha * raw[t] + (1 - alpha) * e
        out.append(model.filtered_offsets(ep, torch.tensor([t, t]), n, alpha))
        assert torch.allclose(out[-1], e, atol=1e-12)
    # the same step again gives the same estimate; a new episode starts from the draw
    assert torch.equal(model.filtered_offsets(ep, torch.tensor([399, 399]), n, alpha), out[-1])
    again = model.filtered_offsets(torch.tensor([7, 6]), torch.tensor([0, 400]), n, alpha)
    assert torch.equal(again[0], model.offsets(torch.tensor([7]), torch.tensor([0]), n)[0])
    # a pair not sensed at the last call starts again from its draw
    vis = torch.ones(2, n, n, dtype=torch.bool)
    vis[1, 0, 2] = False
    model.filtered_offsets(torch.tensor([7, 6]), torch.tensor([1, 401]), n, alpha, visible=vis)
    nxt = model.filtered_offsets(torch.tensor([7, 6]), torch.tensor([2, 402]), n, alpha)
    assert torch.equal(nxt[1, 0, 2], model.offsets(torch.tensor([6]), torch.tensor([402]), n)[0, 0, 2])
    errs = torch.stack(out[50:])[:, :, ~torch.eye(n, dtype=torch.bool)]  # off-diagonal pairs
    assert errs.std().item() == pytest.approx(sigma * (alpha / (2 - alpha)) ** 0.5, rel=0.15)
    assert torch.stack(out)[:, :, torch.arange(n), torch.arange(n)].abs().max() == 0  # own position exact


def test_position_filter_needs_noise_to_change_anything():
    from srl_mpc_tensordict.config import Formulation

    with pytest.raises(ValueError, match="position_filter=0.0 must be in"):
        Formulation(position_filter=0.0)
    plain = make_env("nonconvex", n_robots=6, num_envs=2, seed=2).reset()
    filt = make_env("nonconvex", n_robots=6, num_envs=2, seed=2,
                    formulation=Formulation(position_filter=0.3)).reset()
    assert torch.equal(plain[K.GSF_DISTANCE], filt[K.GSF_DISTANCE])
