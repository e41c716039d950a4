"""The braking guard (``Formulation.guard``, ``modules/guard.py``) against shapely distances."""

from __future__ import annotations

import numpy as np
import pytest
import shapely
import torch
from tensordict import TensorDict
from torchrl.envs.utils import step_mdp

from srl_mpc_tensordict import keys as K
from srl_mpc_tensordict import make_env
from srl_mpc_tensordict.config import Formulation, RobotLimits
from srl_mpc_tensordict.controllers import make_controller
from srl_mpc_tensordict.dynamics import apply_command_limits, unicycle_step
from srl_mpc_tensordict.geometry.polygon import pad_polygons, random_polygon, to_world
from srl_mpc_tensordict.modules.guard import GUARD, BrakeGuard

LIM = RobotLimits()


def _td(state, vel, foot, goal, action, stopped=None, obstacles=None):
    b, n = state.shape[:2]
    stopped = torch.zeros(b, n, 1, dtype=torch.bool) if stopped is None else stopped
    agents = {"state": state, "velocity": vel, "footprint": foot, "goal": goal, "action": action,
              "arrived": stopped.clone(), "collided": torch.zeros_like(stopped)}
    data = {"agents": TensorDict(agents, [b, n])}
    if obstacles is not None:
        data["obstacles"] = TensorDict({"vertices": obstacles}, [b])
    return TensorDict(data, [b])


def _min_distance(foot, state, obstacles=None):
    """Smallest shapely distance between any two robots (and robot-obstacle) of world 0."""
    polys = shapely.polygons(to_world(foot, state)[0].numpy())
    n = len(polys)
    d = [shapely.distance(polys[i], polys[j]) for i in range(n) for j in range(i + 1, n)]
    if obstacles is not None:
        obs = shapely.polygons(obstacles[0].numpy())
        d += [shapely.distance(p, o) for p in polys for o in obs]
    return min(d)


def _flat(controller):
    """A controller's stages, with the latency wrapper's MPC and guard in its place."""
    from srl_mpc_tensordict.modules.latency import LatencyAdaptiveMPC

    out = []
    for m in controller.module:
        out += list(m.module) if isinstance(m, LatencyAdaptiveMPC) else [m]
    return out


def _crowd(seed, n=8):
    """n random convex robots on a 3 m circle, facing the centre, goals far across."""
    rng = np.random.default_rng(seed)
    foot = torch.as_tensor(pad_polygons([random_polygon(rng, avg_radius_range=(0.15, 0.4))
                                         for _ in range(n)]))[None]
    ang = np.linspace(0, 2 * np.pi, n, endpoint=False) + rng.uniform(-0.1, 0.1, n)
    xy = 3.0 * np.stack([np.cos(ang), np.sin(ang)], -1)
    state = torch.as_tensor(np.concatenate([xy, (ang + np.pi)[:, None]], -1))[None]
    goal = torch.as_tensor(-3 * xy)[None]  # far beyond the centre: nobody parks
    return foot, state, goal


def _approach():
    """Robot 0 (0.4 m square) at 1 m/s towards parked robot 1, 0.45 m between them: after going
    on and braking (0.3 m) it is 0.15 m clear."""
    sq = np.array([[0.2, -0.2], [0.2, 0.2], [-0.2, 0.2], [-0.2, -0.2]])
    foot = torch.as_tensor(pad_polygons([sq, sq]))[None]
    state = torch.tensor([[[0.0, 0.0, 0.0], [0.85, 0.0, 0.0]]], dtype=torch.float64)
    vel = torch.tensor([[[1.0, 0.0], [0.0, 0.0]]], dtype=torch.float64)
    goal = torch.tensor([[[5.0, 0.0], [0.85, 0.0]]], dtype=torch.float64)
    return state, vel, foot, goal, torch.tensor([[[False], [True]]])


def _drive(guard, foot, state, goal, steps=80, obstacles=None, command=None):
    """Every robot commands full speed ahead (plus ``command`` turns); returns min distances."""
    b, n = state.shape[:2]
    vel = torch.zeros(b, n, 2, dtype=torch.float64)
    active = torch.ones(b, n, dtype=torch.bool)
    dists, braked = [], 0
    for t in range(steps):
        cmd = torch.stack([torch.full((b, n), LIM.v_max_mps, dtype=torch.float64),
                           torch.zeros(b, n, dtype=torch.float64) if command is None
                           else command(t, state)], -1)
        if guard is not None:
            td = guard(_td(state, vel, foot, goal, cmd.clone(), obstacles=obstacles))
            braked += int(td.get(GUARD).sum())
            cmd = td.get(K.ACTION)
        u = apply_command_limits(cmd, vel, active, LIM)
        state, vel = unicycle_step(state, u, LIM.dt_s), u
        dists.append(_min_distance(foot, state, obstacles))
    return np.array(dists), braked


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_guard_keeps_a_converging_crowd_apart(seed):
    """Eight robots drive at full speed at one point. Without the guard they collide (shapely
    distance 0); with it no pair ever comes closer than the margin."""
    foot, state, goal = _crowd(seed)
    bare, _ = _drive(None, foot, state, goal)
    assert bare.min() == 0.0
    guard = BrakeGuard(LIM, margin_m=0.02)
    guarded, braked = _drive(guard, foot, state, goal)
    assert guarded.min() >= 0.02 - 1e-9
    assert braked > 0


def test_guard_keeps_turning_robots_apart():
    """Commands that also turn (the sweep of a rotating polygon is checked step by step)."""
    foot, state, goal = _crowd(3, n=6)
    turn = lambda t, s: 1.5 * torch.sign(torch.sin(0.3 * t + torch.arange(6.0, dtype=torch.float64)))[None]
    bare, _ = _drive(None, foot, state, goal, command=turn)
    assert bare.min() == 0.0
    guarded, _ = _drive(BrakeGuard(LIM, margin_m=0.05), foot, state, goal, command=turn)
    assert guarded.min() >= 0.05 - 1e-9


def test_guard_stops_before_an_obstacle():
    foot = torch.as_tensor(pad_polygons([np.array([[0.3, 0.0], [0.0, 0.2], [-0.3, 0.0],
                                                   [0.0, -0.2]])]))[None]
    state = torch.tensor([[[0.0, 0.0, 0.0]]], dtype=torch.float64)
    goal = torch.tensor([[[5.0, 0.0]]], dtype=torch.float64)
    wall = torch.tensor([[[[2.0, -1.0], [2.5, -1.0], [2.5, 1.0], [2.0, 1.0]]]], dtype=torch.float64)
    bare, _ = _drive(None, foot, state, goal, steps=40, obstacles=wall)
    assert bare.min() == 0.0
    guarded, braked = _drive(BrakeGuard(LIM, margin_m=0.02), foot, state, goal, steps=40,
                             obstacles=wall)
    assert guarded.min() >= 0.02 - 1e-9 and braked > 0


def test_guard_leaves_free_robots_bit_for_bit():
    foot, state, goal = _crowd(4, n=5)
    state[..., :2] *= 3  # 9 m apart
    cmd = torch.rand(1, 5, 2, dtype=torch.float64)
    vel = torch.zeros(1, 5, 2, dtype=torch.float64)
    td = BrakeGuard(LIM)(_td(state, vel, foot, goal, cmd.clone()))
    assert torch.equal(td.get(K.ACTION), cmd)
    assert not td.get(GUARD).any()


def test_guard_brakes_only_the_robot_that_would_close_in():
    """Robot 0 drives at parked robot 1 (its footprint is fixed); robot 2, far away, drives on."""
    sq = np.array([[0.2, -0.2], [0.2, 0.2], [-0.2, 0.2], [-0.2, -0.2]])
    foot = torch.as_tensor(pad_polygons([sq, sq, sq]))[None]
    state = torch.tensor([[[0.0, 0.0, 0.0], [0.6, 0.0, 0.0], [5.0, 5.0, 0.0]]], dtype=torch.float64)
    vel = torch.tensor([[[1.0, 0.0], [0.0, 0.0], [1.0, 0.0]]], dtype=torch.float64)
    goal = torch.tensor([[[3.0, 0.0], [0.6, 0.0], [9.0, 5.0]]], dtype=torch.float64)
    cmd = torch.tensor([[[1.0, 0.0], [0.0, 0.0], [1.0, 0.0]]], dtype=torch.float64)
    stopped = torch.tensor([[[False], [True], [False]]])
    td = BrakeGuard(LIM)(_td(state, vel, foot, goal, cmd.clone(), stopped=stopped))
    assert td.get(GUARD)[0, :, 0].tolist() == [True, False, False]
    # The replacement is the first braking step: v 1.0 -> 0.8.
    assert torch.allclose(td.get(K.ACTION)[0, 0], torch.tensor([0.8, 0.0], dtype=torch.float64))
    assert torch.equal(td.get(K.ACTION)[0, 2], cmd[0, 2])


def test_guard_lets_a_robot_drive_into_its_goal_next_to_a_parked_one():
    """A robot that will stand inside its goal region stops there (the env parks it): its
    frozen footprint is what the guard checks, not a braking path through the parked robot."""
    sq = np.array([[0.1, -0.1], [0.1, 0.1], [-0.1, 0.1], [-0.1, -0.1]])
    foot = torch.as_tensor(pad_polygons([sq, sq]))[None]
    # Going on and braking would take robot 0 0.4 m ahead, 0.05 m into robot 1.
    state = torch.tensor([[[0.3, 0.0, 0.0], [0.75, 0.0, 0.0]]], dtype=torch.float64)
    vel = torch.tensor([[[1.0, 0.0], [0.0, 0.0]]], dtype=torch.float64)
    cmd = vel.clone()
    stopped = torch.tensor([[[False], [True]]])
    guard = BrakeGuard(LIM, goal_tolerance_m=0.3)
    near_goal = torch.tensor([[[0.45, 0.0], [0.75, 0.0]]], dtype=torch.float64)
    assert not guard(_td(state, vel, foot, near_goal, cmd.clone(), stopped)).get(GUARD).any()
    far_goal = torch.tensor([[[3.0, 0.0], [0.75, 0.0]]], dtype=torch.float64)
    assert guard(_td(state, vel, foot, far_goal, cmd.clone(), stopped)).get(GUARD)[0, 0, 0]


def test_guard_rejects_bad_input():
    with pytest.raises(ValueError, match="margin_m=-0.1"):
        BrakeGuard(LIM, margin_m=-0.1)
    with pytest.raises(ValueError, match="guard_margin_m=-1"):
        Formulation(guard_margin_m=-1)
    foot, state, goal = _crowd(0, n=3)
    td = _td(state, torch.zeros(1, 3, 2, dtype=torch.float64), foot, goal,
             torch.zeros(1, 3, 2, dtype=torch.float64))
    flat = td["agents"].reshape(-1)
    with pytest.raises(ValueError, match=r"expected \(B, N, 3\)"):
        BrakeGuard(LIM)(TensorDict({"agents": flat}, [3]))


def test_guard_is_a_stage_of_every_mpc_controller_by_default_and_off_in_the_literal_reading():
    for name in ("manual_mpc", "rule_mpc", "dist_mpc", "srl_mpc"):
        stages = [type(m).__name__ for m in _flat(make_controller(name))]
        assert stages[-1] == "BrakeGuard", (name, stages)
        literal = [type(m).__name__ for m in _flat(make_controller(name, formulation="literal"))]
        assert "BrakeGuard" not in literal
        off = [type(m).__name__ for m in _flat(make_controller(name, guard=False))]
        assert "BrakeGuard" not in off


def test_noise_perturbation_shows_the_guard_the_shifted_neighbours():
    """The guard reads raw neighbour states, so under the noise perturbation it sees them shifted
    as the MPC's GSFs do (SPEC §7), not the true positions."""
    from srl_mpc_tensordict.perturbations import NoisyNeighbourStates, make_perturbation

    ctrl, _ = make_perturbation("noise", 0.1, make_controller("manual_mpc"))
    last = _flat(ctrl)[-1]
    assert isinstance(last, NoisyNeighbourStates) and isinstance(last.module, BrakeGuard)
    # The shifted copies change what the guard decides: a robot that is clear by 0.15 m is not
    # clear once its neighbour is drawn closer in some copies.
    state, vel, foot, goal, stopped = _approach()
    exact = BrakeGuard(LIM)(_td(state, vel, foot, goal, vel.clone(), stopped)).get(K.ACTION)
    assert torch.equal(exact, vel)  # 0.15 m clear after going on and braking
    noisy = NoisyNeighbourStates(BrakeGuard(LIM), sigma_m=0.3, seed=0)
    braked = 0
    for step in range(20):
        td = _td(state, vel, foot, goal, vel.clone(), stopped)
        td.set("episode", torch.zeros(1, dtype=torch.long))
        td.set("step", torch.full((1,), step, dtype=torch.long))
        out = noisy(td)
        hit = not torch.equal(out.get(K.ACTION)[0, 0], vel[0, 0])
        assert bool(out.get(GUARD)[0, 0, 0]) == hit  # the flag comes back with the action
        braked += int(hit)
    assert 0 < braked < 20


def test_delay_compensation_runs_the_guard_from_the_predicted_state_and_queues_its_command():
    """With --compensate-delay the guard sits inside DelayCompensatedMPC: it checks the command
    from where the robot will be when the command is applied, and the FIFO holds the guarded
    command (what the env's ActionDelay will apply), not the MPC's."""
    from srl_mpc_tensordict.perturbations import DelayCompensatedMPC, make_perturbation

    comp, _ = make_perturbation("action_delay", 2, make_controller("manual_mpc"), compensate=True)
    stage = comp.module[-1]
    assert isinstance(stage, DelayCompensatedMPC)
    assert [type(m).__name__ for m in stage.mpc.module] == ["SRLMPCModule", "BrakeGuard"]
    plain, _ = make_perturbation("action_delay", 2, make_controller("manual_mpc"))
    assert type(_flat(plain)[-1]).__name__ == "BrakeGuard"  # uncompensated: unchanged

    # Robot 0 drives at a parked robot 1. Now it is 0.15 m clear after going on and braking; the
    # two queued full-speed commands bring it 0.2 m closer first, so the guard must brake.
    state, vel, foot, goal, stopped = _approach()

    class Go(torch.nn.Module):  # stands in for the MPC: full speed ahead
        def forward(self, state):
            return torch.tensor([[[1.0, 0.0], [0.0, 0.0]]], dtype=torch.float64)

    assert not BrakeGuard(LIM)(_td(state, vel, foot, goal, vel.clone(), stopped)).get(GUARD).any()
    from tensordict.nn import TensorDictModule, TensorDictSequential

    wrapped = DelayCompensatedMPC(TensorDictSequential(TensorDictModule(
        Go(), in_keys=[K.STATE], out_keys=[K.ACTION]), BrakeGuard(LIM)), 2, limits=LIM)
    wrapped._queue = torch.tensor([[[[1.0, 0.0], [0.0, 0.0]]]] * 2, dtype=torch.float64)
    td = wrapped(_td(state, vel, foot, goal, vel.clone(), stopped))
    assert td.get(GUARD)[0, 0, 0]
    assert torch.equal(wrapped._queue[-1], td.get(K.ACTION))
    assert torch.equal(td.get(K.STATE), state)  # the caller's state is restored


def test_guard_decides_each_world_alone():
    """Two worlds in one batch get the same commands as each world run alone (world indexing
    of the (pair, step) entries), from moving and reversing starts."""
    worlds = []
    for seed in (5, 6):
        foot, state, goal = _crowd(seed, n=6)
        state[..., :2] *= 0.25  # 0.75 m circle: neighbours close
        vel = torch.as_tensor(np.random.default_rng(seed).uniform([-0.5, -1.5], [1.5, 1.5], (1, 6, 2)))
        cmd = apply_command_limits(torch.full((1, 6, 2), 1.5, dtype=torch.float64), vel,
                                   torch.ones(1, 6, dtype=torch.bool), LIM)
        worlds.append((state, vel, foot, goal, cmd))
    v = max(w[2].shape[-2] for w in worlds)  # pad footprints to one vertex count
    worlds = [(w[0], w[1], torch.cat([w[2], w[2][..., -1:, :].expand(1, 6, v - w[2].shape[-2], 2)],
                                     -2), *w[3:]) for w in worlds]
    guard = BrakeGuard(LIM)
    alone = [guard(_td(*w[:4], w[4].clone())).get(K.ACTION) for w in worlds]
    both = guard(_td(*[torch.cat([w[i] for w in worlds]) for i in range(5)])).get(K.ACTION)
    assert torch.equal(both, torch.cat(alone))
    assert any(not torch.equal(a, w[4]) for a, w in zip(alone, worlds))  # the guard acted


def test_guard_in_the_env_removes_the_literal_readings_collisions():
    """Inside PolygonCrowdEnv (float32 observations, parking, the env's collision check): the
    literal reading collides in these episodes; with the guard nobody does."""
    from srl_mpc_tensordict.envs import make_env
    from srl_mpc_tensordict.evaluation.runner import run_episodes

    out = {}
    for guard in (False, True):
        ctrl = make_controller("manual_mpc", formulation="literal", guard=guard)
        env = make_env("random_polygon", n_robots=15, num_envs=2, seed=3, **ctrl.env_kwargs())
        recs, _, _ = run_episodes(ctrl, env, [0, 1], max_steps=120)
        out[guard] = sum(r["collided"] for r in recs)
    assert out[False] > 0 and out[True] == 0, out


def test_evaluate_refuses_a_guard_that_predicts_other_limits():
    from srl_mpc_tensordict.evaluation import evaluate

    ctrl = make_controller("manual_mpc", limits=RobotLimits(v_max_mps=1.0))
    with pytest.raises(ValueError, match="limits="):
        evaluate(ctrl, n_robots=3, episodes=1)


def test_guard_ignores_the_other_robots_commands():
    """Decentralised (SPEC §9): robot i's guarded command depends on its own command and what it
    senses of the others (pose, footprint, last applied velocity), never on their commands."""
    foot, state, goal = _crowd(4)
    b, n = state.shape[:2]
    rng = torch.Generator().manual_seed(0)
    vel = torch.stack([torch.rand(b, n, generator=rng) * 1.2, torch.zeros(b, n)], -1).double()
    # close in first, so that the guard has decisions to make
    state = state.clone()
    state[..., :2] *= 0.3
    guard = BrakeGuard(LIM, margin_m=0.02)
    cmd = torch.stack([torch.full((b, n), 1.5), torch.zeros(b, n)], -1).double()
    ref = guard(_td(state, vel, foot, goal, cmd.clone()))
    flags = ref.get(GUARD)[0, :, 0]
    assert flags.any() and not flags.all()
    for trial in range(3):
        other = torch.rand(b, n, 2, generator=rng).double() * torch.tensor([2.0, 3.0]) - torch.tensor(
            [0.5, 1.5])
        for i in range(n):
            mixed = other.clone()
            mixed[:, i] = cmd[:, i]
            out = guard(_td(state, vel, foot, goal, mixed))
            assert torch.equal(out.get(K.ACTION)[:, i], ref.get(K.ACTION)[:, i])
            assert torch.equal(out.get(GUARD)[:, i], ref.get(GUARD)[:, i])


def test_guard_reads_only_sensed_neighbours():
    """A parked robot outside the sensing range is not seen: robot 0 keeps its command."""
    state, vel, foot, goal, stopped = _approach()
    state = state.clone()
    state[0, 1, 0] = 0.62  # 0.22 m gap: going on and braking (0.3 m) would hit it
    cmd = torch.tensor([[[1.2, 0.0], [0.0, 0.0]]], dtype=torch.float64)
    seen = BrakeGuard(LIM, margin_m=0.005, sensing_range_m=1.0)
    blind = BrakeGuard(LIM, margin_m=0.005, sensing_range_m=0.3)  # 0.62 − 0.28 > 0.3
    assert seen(_td(state, vel, foot, goal, cmd.clone(), stopped)).get(GUARD)[0, 0, 0]
    assert not blind(_td(state, vel, foot, goal, cmd.clone(), stopped)).get(GUARD)[0, 0, 0]


def test_guard_checks_between_the_control_instants():
    """A thin robot at 1.5 m/s would pass through a thin parked bar between two instants, with
    the margin kept at every instant: the continuous check brakes it."""
    bar = np.array([[-0.02, -0.3], [0.02, -0.3], [0.02, 0.3], [-0.02, 0.3]])
    foot = torch.as_tensor(pad_polygons([bar, bar]))[None]
    state = torch.tensor([[[0.0, 0.0, 0.0], [0.215, 0.0, 0.0]]], dtype=torch.float64)
    vel = torch.tensor([[[1.5, 0.0], [0.0, 0.0]]], dtype=torch.float64)
    goal = torch.tensor([[[5.0, 0.0], [0.215, 0.0]]], dtype=torch.float64)
    stopped = torch.tensor([[[False], [True]]])
    cmd = torch.tensor([[[1.5, 0.0], [0.0, 0.0]]], dtype=torch.float64)
    guard = BrakeGuard(LIM, margin_m=0.005)
    # the oracle: at every instant of "go, then brake" the pair keeps the margin ...
    s, u = state.clone(), vel[0, 0].clone()
    instants = []
    for k in range(guard.n_steps):
        s = s.clone()
        s[0, 0] = unicycle_step(s[0, 0], u, LIM.dt_s)
        instants.append(_min_distance(foot, s))
        u = u - torch.minimum(u, torch.tensor([LIM.dv_max_mps, LIM.dw_max_radps]).double())
    assert min(instants) > 0.005
    # ... yet it passes through the bar between instants 1 and 2
    assert guard(_td(state, vel, foot, goal, cmd.clone(), stopped)).get(GUARD)[0, 0, 0]


@pytest.mark.parametrize("model", ["speed", "increments"])
def test_neighbour_models_that_cover_speeding_up_keep_an_accelerating_crowd_apart(model):
    """The converging crowd accelerates every step: a guard that assumes its neighbours hold
    their last velocity ("keep") lets them collide; the models that cover a speed-up do not."""
    foot, state, goal = _crowd(0)
    keep, _ = _drive(BrakeGuard(LIM, margin_m=0.02, neighbor_model="keep"), foot, state, goal)
    assert keep.min() == 0.0
    covered, _ = _drive(BrakeGuard(LIM, margin_m=0.02, neighbor_model=model), foot, state, goal)
    assert covered.min() >= 0.02 - 1e-9


def _commands(ctrl, steps: int = 30) -> torch.Tensor:
    """(steps, B, N, 2) commands of ``ctrl`` on two validation worlds of 8 robots."""
    env = make_env("random_polygon", n_robots=8, num_envs=2, seed=1000, **ctrl.env_kwargs())
    td, acts = env.reset(), []
    ctrl.reset()
    for _ in range(steps):
        td = ctrl(td)
        acts.append(td[K.ACTION].clone())
        td = step_mdp(env.step(td))
    return torch.stack(acts)


def test_noise_estimate_is_zero_without_noise_and_close_to_sigma_with_it():
    """The guard's online σ̂ (``BrakeGuard.noise_sigma``): 0 for exact sensing (so a noise-aware
    guard changes nothing), about σ for positions with N(0, σ²) noise per axis."""

    exact = make_controller("manual_mpc", guard_noise_k=3.0)
    assert torch.equal(_commands(exact), _commands(make_controller("manual_mpc")))
    guard = next(m for m in exact.modules() if isinstance(m, BrakeGuard))
    assert float(guard._noise_var.max()) < 1e-8
    # synthetic: robots drive straight at 1 m/s, observed with σ = 0.1 m
    g = BrakeGuard(LIM, noise_k=3.0)
    gen = torch.Generator().manual_seed(0)
    s = torch.zeros(4, 10, 3, dtype=torch.float64)
    vel = torch.zeros(4, 10, 2, dtype=torch.float64)
    vel[..., 0] = 1.0
    stopped = torch.zeros(4, 10, dtype=torch.bool)
    for _ in range(200):
        s = unicycle_step(s, vel, LIM.dt_s)
        noisy = s.clone()
        noisy[..., :2] += 0.1 * torch.randn(4, 10, 2, generator=gen, dtype=torch.float64)
        sigma = g.noise_sigma(noisy, vel, stopped)
    assert torch.allclose(sigma, torch.full_like(sigma, 0.1), atol=0.02), sigma


def test_noise_filter_changes_nothing_without_noise_and_shrinks_the_error_with_it():
    """``Formulation.guard_noise_filter``: bit-identical commands with exact sensing; with
    N(0, σ²) position noise per axis, the filtered error is about sqrt(α / (2 − α)) of the raw
    one for a robot at constant velocity (the steady state of the blend)."""
    filt = make_controller("manual_mpc", guard_noise_filter=0.3)
    assert torch.equal(_commands(filt), _commands(make_controller("manual_mpc")))
    g = BrakeGuard(LIM, noise_filter=0.3)
    gen = torch.Generator().manual_seed(0)
    s = torch.zeros(4, 10, 3, dtype=torch.float64)
    s[..., 2] = torch.linspace(-3, 3, 10)
    vel = torch.zeros(4, 10, 2, dtype=torch.float64)
    vel[..., 0] = 1.0
    stopped = torch.zeros(4, 10, dtype=torch.bool)
    raw_err, filt_err = [], []
    for t in range(300):
        s = unicycle_step(s, vel, LIM.dt_s)
        noisy = s.clone()
        noisy[..., :2] += 0.1 * torch.randn(4, 10, 2, generator=gen, dtype=torch.float64)
        out = g.filtered(noisy, vel, stopped, g.noise_sigma(noisy, vel, stopped))
        assert torch.equal(out[..., 2], noisy[..., 2])  # headings as sensed
        if t >= 50:
            raw_err.append((noisy[..., :2] - s[..., :2]).square().sum(-1).mean())
            filt_err.append((out[..., :2] - s[..., :2]).square().sum(-1).mean())
    ratio = (torch.stack(filt_err).mean() / torch.stack(raw_err).mean()).sqrt().item()
    assert ratio == pytest.approx((0.3 / 1.7) ** 0.5, abs=0.06), ratio
    with pytest.raises(ValueError, match="noise_filter=0"):
        BrakeGuard(LIM, noise_filter=0.0)


def test_pair_filter_keeps_every_pair_the_per_step_broad_phase_finds():
    """``BrakeGuard.pairs_within`` drops a pair only if no step of the robot's "go, then brake"
    trajectory and no step of any hypothesis of the other pass the per-step swept-disc test
    (random-walk trajectories, gaps round the pairs' distances, so both answers occur)."""
    from srl_mpc_tensordict.geometry.ccd import swept_discs_near

    g = torch.Generator().manual_seed(0)
    b, n, h, steps = 3, 12, 10, 9
    start = 10 * torch.rand(b, n, 1, 2, generator=g, dtype=torch.float64)
    walk = lambda *s: torch.cat([torch.zeros(*s, 1, 2, dtype=torch.float64), torch.cumsum(
        0.1 * torch.randn(*s, steps, 2, generator=g, dtype=torch.float64), -2)], -2)
    ego = torch.cat([start + walk(b, n), torch.zeros(b, n, steps + 1, 1, dtype=torch.float64)], -1)
    hyps = torch.cat([start + 0.3 * torch.randn(h, b, n, 1, 2, generator=g, dtype=torch.float64)
                      + walk(h, b, n), torch.zeros(h, b, n, steps + 1, 1, dtype=torch.float64)], -1)
    r = 0.1 + 0.3 * torch.rand(b, n, generator=g, dtype=torch.float64)
    kept = dropped = 0
    for gap in (0.0, 0.5, 1.0, 2.0):
        full = swept_discs_near(ego[:, :, None, :-1, :2], ego[:, :, None, 1:, :2],
                                r[:, :, None, None], hyps[:, :, None, :, :-1, :2],
                                hyps[:, :, None, :, 1:, :2], r[:, None, :, None], gap)
        needed = full.any(-1).any(0)  # (B, N, N)
        within = BrakeGuard.pairs_within(ego, hyps, r, gap)
        assert not (needed & ~within).any()
        kept, dropped = kept + int(needed.sum()), dropped + int((~within).sum())
    assert kept > 0 and dropped > 0


def test_neighbor_parks_brakes_a_follower_that_could_not_stop_behind_a_parking_leader():
    """The env stops an arriving robot dead. Robot 0 follows robot 1 at 1 m/s, 0.25 m behind:
    against a leader that brakes, going on is safe and the default guard keeps the command; if
    the leader parks where it stands, going on and then braking runs into it (shapely), and only
    braking now stops in time. With ``neighbor_parks`` the guard brakes now."""
    sq = np.array([[0.2, -0.2], [0.2, 0.2], [-0.2, 0.2], [-0.2, -0.2]])
    foot = torch.as_tensor(pad_polygons([sq, sq]))[None]
    state = torch.tensor([[[0.0, 0.0, 0.0], [0.65, 0.0, 0.0]]], dtype=torch.float64)
    vel = torch.tensor([[[1.0, 0.0], [1.0, 0.0]]], dtype=torch.float64)
    goal = torch.tensor([[[9.0, 0.0], [9.0, 0.0]]], dtype=torch.float64)
    cmd = torch.tensor([[[1.0, 0.0], [1.0, 0.0]]], dtype=torch.float64)
    kept = BrakeGuard(LIM, margin_m=0.005)(_td(state, vel, foot, goal, cmd.clone()))
    assert not kept.get(GUARD)[0, 0, 0]
    parks = BrakeGuard(LIM, margin_m=0.005, neighbor_parks=True)(_td(state, vel, foot, goal, cmd.clone()))
    assert parks.get(GUARD)[0, 0, 0]
    assert torch.allclose(parks.get(K.ACTION)[0, 0], torch.tensor([0.8, 0.0], dtype=torch.float64))
    # The oracle: robot 0's two futures against robot 1 standing where it is.
    leader = shapely.polygons(to_world(foot[0, 1], state[0, 1]).numpy())

    def closest(first):
        s, u, d = state[0, 0], torch.tensor([first, 0.0], dtype=torch.float64), []
        while u[0] > 0:
            s = unicycle_step(s, u, LIM.dt_s)
            d.append(shapely.distance(shapely.polygons(to_world(foot[0, 0], s).numpy()), leader))
            u = torch.stack([(u[0] - LIM.dv_max_mps).clamp_min(0.0), u[1]])
        return min(d)

    assert closest(1.0) == 0.0 and closest(0.8) > 0.005
    # Parking is one more hypothesis: a robot far from everyone is left alone.
    far = state.clone()
    far[0, 1, 0] = 5.0
    td = BrakeGuard(LIM, neighbor_parks=True)(_td(far, vel, foot, goal, cmd.clone()))
    assert not td.get(GUARD).any() and torch.equal(td.get(K.ACTION), cmd)


def test_neighbor_parks_is_a_formulation_option_off_by_default():
    assert Formulation().guard_neighbor_parks is False
    assert Formulation.literal().guard_neighbor_parks is False
    ctrl = make_controller("manual_mpc", guard_neighbor_parks=True)
    (guard,) = [m for m in _flat(ctrl) if isinstance(m, BrakeGuard)]
    assert guard.neighbor_parks
    (default,) = [m for m in _flat(make_controller("manual_mpc")) if isinstance(m, BrakeGuard)]
    assert not default.neighbor_parks


def _pressed():
    """Robot 0 (0.4 m square) at rest, facing parked robot 1 with 3 mm between their faces:
    any forward step, or a turn on the spot (a corner swings out), comes within 5 mm of it."""
    sq = np.array([[0.2, -0.2], [0.2, 0.2], [-0.2, 0.2], [-0.2, -0.2]])
    foot = torch.as_tensor(pad_polygons([sq, sq]))[None]
    state = torch.tensor([[[0.0, 0.0, 0.0], [0.403, 0.0, 0.0]]], dtype=torch.float64)
    vel = torch.zeros(1, 2, 2, dtype=torch.float64)
    goal = torch.tensor([[[5.0, 0.0], [0.403, 0.0]]], dtype=torch.float64)
    cmd = torch.tensor([[[1.0, 0.5], [0.0, 0.0]]], dtype=torch.float64)
    return state, vel, foot, goal, cmd, torch.tensor([[[False], [True]]])


def _closest_go_then_brake(foot, state, first, other):
    """Shapely's smallest distance from robot 0 to the footprint ``other`` over "apply ``first``
    once, then brake at the increment limits" (the guard's A_i, rolled out here by hand)."""
    s, u, d = state[0, 0], first.clone(), []
    while u.abs().max() > 0:
        s = unicycle_step(s, u, LIM.dt_s)
        d.append(shapely.distance(shapely.polygons(to_world(foot[0, 0], s).numpy()), other))
        u = torch.stack([u[0] - u[0].clamp(-LIM.dv_max_mps, LIM.dv_max_mps),
                         u[1] - u[1].clamp(-LIM.dw_max_radps, LIM.dw_max_radps)])
    return min(d)


def test_search_fallback_backs_a_pressed_robot_away_where_braking_leaves_it_standing():
    """Braking leaves a robot that stands 3 mm from a parked one standing, while the MPC asks
    for forward motion every step: it never moves again. With ``fallback="search"`` the guard
    applies the candidate nearest the MPC's command that passes its check; here only backing
    away does. The oracle is shapely along the candidate's own "go once, then brake"."""
    state, vel, foot, goal, cmd, stopped = _pressed()
    brake = BrakeGuard(LIM, margin_m=0.005)(_td(state, vel, foot, goal, cmd.clone(), stopped))
    assert brake.get(GUARD)[0, 0, 0]
    assert torch.equal(brake.get(K.ACTION)[0, 0], torch.zeros(2, dtype=torch.float64))
    guard = BrakeGuard(LIM, margin_m=0.005, fallback="search")
    td = _td(state, vel, foot, goal, cmd.clone(), stopped)
    td.set(K.PLAN_CONTROLS, torch.zeros(1, 2, 5, 2, dtype=torch.float64))
    td.set(K.PLAN_STATES, torch.zeros(1, 2, 6, 3, dtype=torch.float64))
    out = guard(td)
    assert out.get(GUARD)[0, 0, 0]  # the MPC's command was replaced
    chosen = out.get(K.ACTION)[0, 0]
    assert chosen[0] < 0 and guard.searched == 1 and guard.found == 1
    # The written plan is what the robot now does: the chosen command, then braking.
    assert torch.equal(out.get(K.PLAN_CONTROLS)[0, 0, 0], chosen)
    torch.testing.assert_close(out.get(K.PLAN_STATES)[0, 0, 1],
                               unicycle_step(state[0, 0], chosen, LIM.dt_s))
    parked = shapely.polygons(to_world(foot[0, 1], state[0, 1]).numpy())
    assert _closest_go_then_brake(foot, state, chosen, parked) > 0.005
    # Every candidate that would have been nearer the MPC's command fails the same oracle.
    for nearer in ([LIM.dv_max_mps, LIM.dw_max_radps], [LIM.dv_max_mps, 0.0],
                   [0.0, LIM.dw_max_radps], [0.0, -LIM.dw_max_radps]):
        u = torch.tensor(nearer, dtype=torch.float64)
        assert _closest_go_then_brake(foot, state, u, parked) <= 0.005
    # The chosen command passes the guard's own check: fed back in, it is kept as it is.
    fed = cmd.clone()
    fed[0, 0] = chosen
    again = BrakeGuard(LIM, margin_m=0.005)(_td(state, vel, foot, goal, fed, stopped))
    assert not again.get(GUARD)[0, 0, 0]


def test_search_fallback_changes_nothing_where_the_command_passes():
    """A robot far from everyone keeps its command bit for bit, and no search runs."""
    state, vel, foot, goal, cmd, stopped = _pressed()
    far = state.clone()
    far[0, 1, 0] = 5.0
    guard = BrakeGuard(LIM, fallback="search")
    td = guard(_td(far, vel, foot, goal, cmd.clone(), stopped))
    assert not td.get(GUARD).any() and torch.equal(td.get(K.ACTION), cmd) and guard.searched == 0


def test_guard_fallback_is_a_formulation_option_braking_by_default():
    assert Formulation().guard_fallback == "brake" and Formulation.literal().guard_fallback == "brake"
    (guard,) = [m for m in _flat(make_controller("manual_mpc", guard_fallback="search"))
                if isinstance(m, BrakeGuard)]
    assert guard.fallback == "search"
    with pytest.raises(ValueError, match="guard_fallback='turn' is not allowed"):
        Formulation(guard_fallback="turn")
    with pytest.raises(ValueError, match="fallback='turn' is not allowed"):
        BrakeGuard(LIM, fallback="turn")
