"""PolygonCrowdEnv: specs, dynamics, status logic, seeding, training resets, custom worlds."""

import math

import numpy as np
import pytest
import shapely
import torch
from torchrl.envs.utils import check_env_specs, step_mdp

from srl_mpc_tensordict import keys as K
from srl_mpc_tensordict.envs import SCENARIOS, make_env
from srl_mpc_tensordict.geometry import to_world
from srl_mpc_tensordict.perception.transforms import find_perception

SQ = [[-0.2, -0.2], [0.2, -0.2], [0.2, 0.2], [-0.2, 0.2]]


def _act(env, td, v, w=0.0):
    td = td.clone()
    b, n = env.batch_size[0], env.base_env.n_robots
    td.set(K.ACTION, torch.tensor([v, w]).expand(b, n, 2).clone())
    return td


@pytest.mark.parametrize("scenario", [s for s in SCENARIOS if s != "custom"])
def test_check_env_specs_every_scenario(scenario):
    env = make_env(scenario, n_robots=8, num_envs=2, seed=3)
    check_env_specs(env)
    td = env.rollout(3, break_when_any_done=False)
    assert td[K.STATE].shape == (2, 3, 8, 3)
    assert td[K.GSF_DIRECTION].shape == (2, 3, 8, 5, 5, 2)
    assert td[K.OBS_GSF].shape == (2, 3, 8, 3, 5, 5)
    assert td[K.OBS_SELF].shape == (2, 3, 8, 4)
    if scenario == "nonconvex":
        assert td["obstacles", "vertices"].shape[:3] == (2, 3, 5)


def test_starts_and_goals_respect_clearance():
    env = make_env("random_polygon", n_robots=25, num_envs=3, seed=100)
    td = env.reset()
    world = to_world(td[K.FOOTPRINT].double(), td[K.STATE].double())
    for b in range(3):
        polys = [shapely.Polygon(w) for w in world[b].numpy()]
        for i in range(25):
            for j in range(i + 1, 25):
                assert shapely.distance(polys[i], polys[j]) >= 0.1 - 1e-6
        heading = td[K.STATE][b, :, 2]
        bearing = torch.atan2(*(td[K.GOAL][b] - td[K.STATE][b, :, :2]).flip(-1).unbind(-1))
        assert torch.allclose(torch.cos(heading - bearing), torch.ones(25), atol=1e-4)
    lo, hi = td[K.GOAL].min(), td[K.GOAL].max()
    assert lo >= 0.5 and hi <= 9.5


def test_euler_dynamics_limits_and_increments():
    robots = [{"start": [1, 1, 0.3], "goal": [9, 9], "footprint": SQ}]
    env = make_env("custom", robots=robots)
    td = env.reset()
    td = env.step(_act(env, td, 5.0, -5.0))  # far outside the limits: clipped to the increments
    nxt = td["next"]
    assert torch.allclose(nxt[K.VELOCITY][0, 0], torch.tensor([0.2, -0.4]))
    x, y, th = 1 + 0.1 * 0.2 * math.cos(0.3), 1 + 0.1 * 0.2 * math.sin(0.3), 0.3 - 0.04
    assert torch.allclose(nxt[K.STATE][0, 0], torch.tensor([x, y, th]), atol=1e-6)
    td = step_mdp(td)
    for _ in range(20):
        td = step_mdp(env.step(_act(env, td, 5.0, 5.0)))
    assert torch.allclose(td[K.VELOCITY][0, 0], torch.tensor([1.5, 1.5]))


def test_non_finite_action_names_robot():
    robots = [{"start": [1, 1, 0], "goal": [9, 9], "footprint": SQ},
              {"start": [5, 5, 0], "goal": [1, 9], "footprint": SQ}]
    env = make_env("custom", robots=robots)
    td = env.reset()
    td.set(K.ACTION, torch.tensor([[[0.5, 0.0], [float("nan"), 0.0]]]))
    with pytest.raises(ValueError, match=r"\(0, 1\)"):
        env.step(td)


def test_arrival_parks_and_episode_ends():
    robots = [{"start": [1, 1, 0], "goal": [1.5, 1], "footprint": SQ}]
    env = make_env("custom", robots=robots)
    td = env.reset()
    for t in range(30):
        td = env.step(_act(env, td, 1.0))
        if td["next", "done"].all():
            break
        td = step_mdp(td)
    nxt = td["next"]
    assert nxt[K.ARRIVED].all() and not nxt[K.COLLIDED].any()
    assert (nxt[K.VELOCITY] == 0).all()
    assert nxt[K.REWARD].item() == pytest.approx(40 - 0.05)
    st = env.base_env.stats
    assert st["arrive_step"][0, 0] == t + 1 and not st["collision"].any()
    pos = nxt[K.STATE].clone()
    td = env.step(_act(env, step_mdp(td), 1.0))
    assert torch.equal(td["next", *K.STATE], pos), "a parked robot stays put"


def test_collision_stops_both_robots():
    robots = [{"start": [1, 5, 0], "goal": [9, 5], "footprint": SQ},
              {"start": [2, 5, math.pi], "goal": [0.5, 5], "footprint": SQ}]
    env = make_env("custom", robots=robots)
    td = env.reset()
    for _ in range(40):
        td = env.step(_act(env, td, 1.0))
        if td["next", *K.COLLIDED].any():
            break
        td = step_mdp(td)
    nxt = td["next"]
    assert nxt[K.COLLIDED].all()
    assert torch.allclose(nxt[K.REWARD][0, :, 0], torch.tensor([-81.05, -81.05]), atol=1e-4)  # −80 − 0.05 − full barrier
    assert nxt["done"].all()
    pos = nxt[K.STATE].clone()
    td = env.step(_act(env, step_mdp(td), 1.0))
    assert torch.equal(td["next", *K.STATE], pos)


def test_safety_log_barrier_reward():
    robots = [{"start": [1, 5, 0], "goal": [9, 5], "footprint": SQ},
              {"start": [1.6, 5, 0], "goal": [9, 9], "footprint": SQ}]
    env = make_env("custom", robots=robots)
    td = env.reset()
    td.set(K.MPC_PARAMS, torch.tensor([[[1.0, 1.0, 0.5], [1.0, 1.0, 0.2]]]))
    td.set(K.ACTION, torch.zeros(1, 2, 2))
    nxt = env.step(td)["next"]
    d = 0.2  # gap between the squares
    expected = -0.05 - math.log(0.5 / d) / math.log(1.0 / 0.2)
    assert nxt[K.REWARD][0, 0, 0].item() == pytest.approx(expected, abs=1e-5)
    assert nxt[K.REWARD][0, 1, 0].item() == pytest.approx(-0.05, abs=1e-6)
    assert torch.allclose(nxt[K.MPC_PARAMS][0, 0], torch.tensor([1.0, 1.0, 0.5])), "λ persists"


def test_seeded_and_independent_of_num_envs():
    a = make_env("random_polygon", n_robots=10, num_envs=4, seed=100).reset()
    b = make_env("random_polygon", n_robots=10, num_envs=2, seed=100).reset()
    c = make_env("random_polygon", n_robots=10, num_envs=2, seed=101).reset()
    assert torch.equal(a[K.STATE][:2], b[K.STATE])
    assert torch.equal(a["episode"], torch.arange(4))
    assert not torch.equal(b[K.STATE], c[K.STATE])
    env = make_env("random_polygon", n_robots=10, num_envs=2, seed=100)
    env.set_episodes([3, 1])
    td = env.reset()
    assert torch.equal(td[K.STATE][0], a[K.STATE][3]) and torch.equal(td[K.STATE][1], a[K.STATE][1])


def test_nominal_and_reference_literal_path():
    from srl_mpc_tensordict.config import Formulation

    robots = [{"start": [1, 1, 0], "goal": [1.35, 1], "footprint": SQ}]
    env = make_env("custom", robots=robots, formulation=Formulation.literal())
    td = env.reset()
    ref = td[K.REFERENCE_STATES][0, 0]
    assert torch.allclose(ref[:, 0], torch.tensor([1.1, 1.2, 1.3, 1.35, 1.35]))
    assert torch.allclose(td[K.REFERENCE_CONTROLS][0, 0, :, 0], torch.tensor([1.0, 1.0, 1.0, 0.5, 0]), atol=1e-5)
    td = step_mdp(env.step(_act(env, td, 0.2, 0.4)))
    nom = td[K.NOMINAL_STATES][0, 0]
    for k in range(5):
        x, y, th = nom[k].double()
        assert torch.allclose(nom[k + 1].double(), torch.stack([
            x + 0.1 * 0.2 * torch.cos(th), y + 0.1 * 0.2 * torch.sin(th), th + 0.04]), atol=1e-5)


def test_training_mode_respawns_collided_keeps_parked():
    from torchrl.collectors import Collector

    env = make_env("random_polygon", n_robots=15, num_envs=2, seed=0, mode="training")
    check_env_specs(env)

    def policy(td):
        td.set(K.ACTION, torch.tensor([1.0, 0.0]).expand(*td.batch_size, 15, 2).clone())
        return td

    collector = Collector(env, policy, frames_per_batch=60, total_frames=240)
    spawned_before = None
    for batch in collector:
        spawned_before = env.base_env.stats["spawned"].sum().item()
    collector.shutdown()
    st = env.base_env.stats
    assert st["collisions"].sum() > 0
    assert spawned_before > 30, "collided robots were respawned"
    arrived = env.base_env._arrived
    assert not (arrived & env.base_env._collided).any()


@pytest.mark.parametrize(
    "robots, obstacles, match",
    [
        ([{"start": [1, 1, 0], "goal": [2, 2], "footprint": [[0, 0], [0, 1], [1, 0]]}], [], "robot 0 footprint"),
        ([{"start": [1, 1, 0], "goal": [2, 2], "footprint": SQ},
          {"start": [1.2, 1, 0], "goal": [3, 3], "footprint": SQ}], [], "robot 0 and robot 1 overlap"),
        ([{"start": [1, 1, 0], "goal": [5, 5], "footprint": SQ}],
         [[[4, 4], [6, 4], [6, 6], [4, 6]]], "goal of robot 0 lies inside obstacle 0"),
        ([{"start": [1, 1, 0], "goal": [5, 5], "footprint": SQ}],
         [[[4, 4], [6, 4], [5, 4.5], [6, 6], [4, 6]]], "obstacle 0"),
        ([{"start": [1, 1], "goal": [5, 5], "footprint": SQ}], [], "robot 0: start"),
    ],
)
def test_invalid_custom_worlds(robots, obstacles, match):
    with pytest.raises(ValueError, match=match):
        make_env("custom", robots=robots, obstacles=obstacles)


def test_yaml_world_file_roundtrip(tmp_path):
    from srl_mpc_tensordict.envs.scenarios import WorldConfig, layout_to_yaml, sample_layout

    layout = sample_layout("nonconvex", 6, np.random.default_rng(0), WorldConfig())
    path = tmp_path / "world.yaml"
    path.write_text(layout_to_yaml(layout))
    env = make_env(str(path))
    td = env.reset()
    assert torch.allclose(td[K.GOAL][0].double(), torch.as_tensor(layout.goals), atol=1e-4)
    assert td["obstacles", "vertices"].shape == (1, 5, 4, 2)
    check_env_specs(env)


def test_unknown_scenario_and_unplaceable_n():
    with pytest.raises(ValueError, match="scenario='nope' is unknown"):
        make_env("nope")
    from srl_mpc_tensordict.envs.scenarios import WorldConfig

    with pytest.raises(ValueError, match="could not place n_robots=400"):
        make_env("random_polygon", n_robots=400, world=WorldConfig(max_tries=20, max_world_tries=2))


def test_progress_reward_is_the_goal_distance_gained():
    from srl_mpc_tensordict.config import RewardConfig

    robots = [{"start": [1, 5, 0], "goal": [9, 5], "footprint": SQ},
              {"start": [5, 1, 0.5], "goal": [5, 9], "footprint": SQ}]
    rewards = {}
    for k in (0.0, 2.5):
        env = make_env("custom", robots=robots, reward=RewardConfig(progress=k))
        td = env.reset()
        for _ in range(3):  # accelerate: the per-step Δv bound keeps the first steps short
            td.set(K.ACTION, torch.tensor([[[1.0, 0.0], [1.0, 0.3]]]))
            td = env.step(td)
            start = td[K.STATE][0, :, :2].double()
            td = td["next"]
        end = td[K.STATE][0, :, :2].double()
        rewards[k] = td[K.REWARD][0, :, 0].double()
    goal = torch.tensor([[9.0, 5.0], [5.0, 9.0]], dtype=torch.float64)
    gained = (start - goal).norm(dim=-1) - (end - goal).norm(dim=-1)
    assert (gained > 0).all()
    assert torch.allclose(rewards[2.5] - rewards[0.0], 2.5 * gained, atol=1e-5)


@pytest.mark.parametrize("barrier", ["own", "fixed"])
def test_safety_barrier_reference_distance(barrier):
    """The barrier of paper eq. rl_reward, with d_near from shapely: ``own`` measures against the
    robot's d_safe, ``fixed`` against d_safe_min_m (0.2 m) whatever d_safe the policy chose."""
    from srl_mpc_tensordict.config import RewardConfig

    # Two squares whose edges are 0.3 m apart, standing still; robot 0 uses d_safe 0.5 m.
    robots = [{"start": [4.0, 5, 0], "goal": [1, 5], "footprint": SQ},
              {"start": [4.7, 5, 0], "goal": [9, 5], "footprint": SQ}]
    rc = RewardConfig(barrier=barrier)
    env = make_env("custom", robots=robots, reward=rc)
    td = env.reset()
    td.set(K.ACTION, torch.zeros(1, 2, 2))
    td.set(K.MPC_PARAMS, torch.tensor([[[1.0, 1.0, 0.5], [1.0, 1.0, 0.2]]]))
    reward = env.step(td)["next", K.REWARD][0, :, 0].double()
    d_near = shapely.Polygon(np.array(SQ) + [4.0, 5]).distance(shapely.Polygon(np.array(SQ) + [4.7, 5]))
    assert d_near == pytest.approx(0.3)
    d_ref = 0.5 if barrier == "own" else 0.2
    barrier_0 = max(0.0, min(1.0, math.log(d_ref / d_near) / math.log(1.0 / 0.2))) * (d_near < d_ref)
    assert reward[0].item() == pytest.approx(-rc.step - rc.safe * barrier_0, abs=1e-6)
    assert reward[1].item() == pytest.approx(-rc.step, abs=1e-6)  # 0.3 m > its own 0.2 m
    if barrier == "own":
        assert barrier_0 > 0.3  # the case the two readings differ on


def test_timeout_penalty_only_in_training_and_only_once():
    from srl_mpc_tensordict.config import RewardConfig
    from srl_mpc_tensordict.envs.scenarios import WorldConfig

    robots = [{"start": [1, 5, 0], "goal": [9, 5], "footprint": SQ}]
    for mode, expected in (("training", -0.05 - 7.0), ("evaluation", -0.05)):
        env = make_env("custom", robots=robots, mode=mode, world=WorldConfig(max_steps=3),
                       reward=RewardConfig(timeout=7.0))
        td = env.reset()
        rewards, truncated = [], []
        for _ in range(3 if mode == "evaluation" else 4):
            td.set(K.ACTION, torch.zeros(1, 1, 2))
            td, td_next = env.step_and_maybe_reset(td)
            rewards.append(td["next", K.REWARD][0, 0, 0].item())
            truncated.append(bool(td["next", K.TRUNCATED].all()) if mode == "training" else None)
            td = td_next
        assert rewards[:2] == pytest.approx([-0.05, -0.05])
        assert rewards[2] == pytest.approx(expected)
        if mode == "training":
            assert truncated[:3] == [False, False, True]
            assert rewards[3] == pytest.approx(-0.05)  # the respawned robot starts a new count


def test_stall_rewards_count_slow_steps_and_charge_the_whole_world():
    """A robot held still is stalled from its ``stall_steps``-th slow step on: it pays ``stall``
    per step and every active robot of its world pays ``world_stall``, the moving one too (the
    rewards are compared with the paper's on the same actions)."""
    from srl_mpc_tensordict.config import RewardConfig

    robots = [{"start": [1, 5, 0], "goal": [9, 5], "footprint": SQ},
              {"start": [5, 1, 1.5708], "goal": [5, 9], "footprint": SQ}]
    action = torch.tensor([[0.0, 0.0], [0.5, 0.0]])  # robot 0 stands, robot 1 drives
    rewards = {}
    for rc in (RewardConfig(), RewardConfig(stall=0.3, world_stall=0.7, stall_steps=4)):
        env = make_env("custom", robots=robots, reward=rc)
        td = env.reset()
        out = []
        for _ in range(6):
            td.set(K.ACTION, action[None].clone())
            td = env.step(td)["next"]
            out.append(td[K.REWARD][0, :, 0].double())
        rewards[rc.stall] = torch.stack(out)
    diffs = rewards[0.0] - rewards[0.3]  # (steps, robots): what the stall terms cost
    expected = torch.zeros(6, 2, dtype=torch.float64)
    expected[3:, 0] = 0.3 + 0.7  # robot 0: slow steps 4, 5, 6
    expected[3:, 1] = 0.7  # robot 1 shares its world's stall
    assert torch.allclose(diffs, expected, atol=1e-6)
    with pytest.raises(ValueError, match="world_stall=-1"):
        RewardConfig(world_stall=-1.0)
    with pytest.raises(ValueError, match="stall_steps=0"):
        RewardConfig(stall_steps=0)


def test_bad_reward_config_is_rejected():
    from srl_mpc_tensordict.config import RewardConfig
    from srl_mpc_tensordict.training.config import TrainConfig

    with pytest.raises(ValueError, match="barrier='nearest' is not allowed"):
        RewardConfig(barrier="nearest")
    with pytest.raises(ValueError, match="timeout=-1"):
        TrainConfig(reward_timeout=-1.0)


def test_partial_training_reset_observes_as_a_full_observation():
    """A training reset observes only the worlds it redrew; oracle: the full observation of every
    world computed right after (GSFs, nearest distances and detour references included)."""
    env = make_env("random_polygon", n_robots=12, num_envs=4, seed=3, mode="training")
    base = env.base_env
    perception = find_perception(env)
    checked, real_reset, real_perceive = [], base._reset, perception._reset
    assert perception.formulation.detour

    def reset(tensordict=None, **kw):
        out = real_reset(tensordict, **kw)
        if tensordict is not None and base._last_nearest is not None:
            full = base._observe()
            for key in full.keys(True, True):
                torch.testing.assert_close(out.get(key), full.get(key), msg=str(key))
        return out

    def perceive(tensordict, tensordict_reset):
        out = real_perceive(tensordict, tensordict_reset)
        if tensordict is not None and K.RESET in tensordict.keys(True):
            full = perception.perceiver.observe(base.scene())
            leaves = [((k, sub), v) for k, d in full.items() if isinstance(d, dict)
                      for sub, v in d.items()] + [((k,), v) for k, v in full.items()
                                                  if not isinstance(v, dict)]
            for key, value in leaves:
                torch.testing.assert_close(out.get((K.AGENTS, *key)), value, msg=str(key))
            checked.append(tensordict.get(K.RESET).reshape(4, 12).any(1).sum().item())
        return out

    base._reset = reset
    perception._reset = perceive

    def go_to_goal(td):
        state, goal = td.get((K.AGENTS, "state")), td.get((K.AGENTS, "goal"))
        err = torch.atan2(goal[..., 1] - state[..., 1], goal[..., 0] - state[..., 0]) - state[..., 2]
        err = torch.atan2(err.sin(), err.cos())
        td.set(K.ACTION, torch.stack([1.0 * err.cos().clamp(min=0.0), 2.0 * err], -1))
        return td

    with torch.no_grad():
        env.rollout(150, go_to_goal, break_when_any_done=False)
    assert base._arrived.any() and base.stats["collisions"].sum() > 0
    assert perception.perceiver.detour is not None
    assert checked and min(checked) < 4, "no reset that left some worlds as they were"
