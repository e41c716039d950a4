"""SARL and RL-RVO in our env: training targets and rewards against direct computations, the
RL-RVO transform against the inputs computed by hand, decentralised inputs, policy files, and a
short training job of each (MLflow, resume)."""

import math

import numpy as np
import pytest
import torch

from srl_mpc_tensordict import keys as K
from srl_mpc_tensordict.controllers import make_controller
from srl_mpc_tensordict.envs import make_env
from srl_mpc_tensordict.modules.baselines import rl_rvo as R
from srl_mpc_tensordict.training import sarl as S
from tests.test_rl_rvo import _features_one


# ------------------------------------------------------------------------------------- SARL
def test_imitation_returns_are_crowdnavs_discounted_sums():
    """CrowdNav's update_memory (imitation): value_i = Σ_{t ≥ i} γ̄^{t−i}·r_t over the robot's
    own steps, per robot, ending at its terminal step."""
    g = torch.Generator().manual_seed(0)
    t_len, robots = 12, 5
    reward = torch.randn(t_len, robots, generator=g)
    ends = [12, 7, 3, 12, 1]  # robot k drives for ends[k] steps; a terminal last step or timeout
    active = torch.zeros(t_len, robots, dtype=torch.bool)
    terminated = torch.zeros(t_len, robots, dtype=torch.bool)
    for k, e in enumerate(ends):
        active[:e, k] = True
        if e < t_len:
            terminated[e - 1, k] = True
    gam = 0.9 ** 0.1
    out = S.discounted_returns(reward, terminated, active, gam)
    for k, e in enumerate(ends):
        for i in range(t_len):
            want = sum(gam ** (t - i) * float(reward[t, k]) for t in range(i, e)) if i < e else 0.0
            assert float(out[i, k]) == pytest.approx(want, abs=1e-5)


def _pair_env():
    """Two robots: one arrives at its first step, one drives into a parked box."""
    box = [[0.15, 0.15], [-0.15, 0.15], [-0.15, -0.15], [0.15, -0.15]]
    robots = [{"start": [5.0, 5.0, 0.0], "goal": [5.05, 5.0], "footprint": box},
              {"start": [2.0, 2.0, 0.0], "goal": [8.0, 2.0], "footprint": box}]
    return make_env("custom", robots=robots, num_envs=1, seed=1)


def test_sarl_rewards_are_crowdnavs_on_what_the_env_measures():
    env = _pair_env()
    reader = S.SARLPolicy(max_neighbors=5)
    rec = S._Recorder(reader)
    td = env.reset()
    td.set(K.ACTION, torch.tensor([[[0.0, 0.0], [0.5, 0.0]]], dtype=torch.float64))
    td = env.step(td)
    rec(td)
    step = rec.steps[0]
    nxt = td["next"]
    arrived = bool(nxt.get(K.ARRIVED)[0, 0, 0])
    gap = float(nxt.get(K.NEAREST_DISTANCE)[0, 1, 0])
    assert arrived and step["reward"][0, 0] == 1.0 and step["terminated"][0, 0]
    want = (gap - 0.2) * 0.5 * 0.1 if gap < 0.2 else 0.0
    assert float(step["reward"][0, 1]) == pytest.approx(want, abs=1e-7)
    # the rows are SARL's own view (rotate ∘ scene_states) before and after the step
    ego, nb, _ = S.scene_states(reader.scene(td)[0], 3.0, 5)
    assert torch.allclose(step["rows"], S.rotate(ego, nb).float())


def test_sarl_collision_reward():
    box = [[0.15, 0.15], [-0.15, 0.15], [-0.15, -0.15], [0.15, -0.15]]
    robots = [{"start": [5.0, 5.0, 0.0], "goal": [8.0, 5.0], "footprint": box},
              {"start": [5.32, 5.0, math.pi], "goal": [2.0, 5.0], "footprint": box}]
    env = make_env("custom", robots=robots, num_envs=1, seed=1)
    rec = S._Recorder(S.SARLPolicy())
    td = env.reset()
    td.set(K.ACTION, torch.tensor([[[0.3, 0.0], [0.3, 0.0]]], dtype=torch.float64))
    td = env.step(td)
    rec(td)
    assert td["next"].get(K.COLLIDED).all()
    assert (rec.steps[0]["reward"] == -0.25).all() and rec.steps[0]["terminated"].all()


# ----------------------------------------------------------------------------------- RL-RVO
def _reward_one(e, nbs, act, des, p=R.REWARD_PARAMETER):
    """The reference's rvo_reward_cal, scalar by scalar (without its rounding)."""
    p1, p2, p3, p4, p5, p6 = p[:6]
    ts = [1 / f[7] - 0.2 for f in (_features_one(e, n, act) for n in nbs) if f[7] > 1 / (math.inf + 0.2)]
    ts = [t for t in ts if t < 5.0]
    dis = math.hypot(act[0] - des[0], act[1] - des[1])
    if ts:
        t = min(ts)
        r = p2 + p3 * (-dis / 3) + p4 * (-0.2 / (t + 0.2))
        if t < 0.1:
            r = p2 + p1 * p4 * (-0.2 / (t + 0.2))
        return r
    return p5 + p6 * (-dis / 3)


def test_rvo_reward_matches_the_reference_formula():
    g = np.random.default_rng(4)
    checked = {"cone": 0, "free": 0}
    for _ in range(200):
        e = np.concatenate([g.uniform(0, 5, 2), g.uniform(-1, 1, 2), g.uniform(0.1, 0.3, 1)])
        nbs = np.concatenate([g.uniform(0, 5, (4, 2)), g.uniform(-1, 1, (4, 2)),
                              g.uniform(0.1, 0.3, (4, 1))], -1)
        nbs[0, 2:4] = 0.0
        act, des = g.uniform(-1.5, 1.5, 2), g.uniform(-1, 1, 2)
        got = R.rvo_reward(torch.tensor(e), torch.tensor(nbs), torch.ones(4, dtype=torch.bool),
                           torch.tensor(act), torch.tensor(des))
        want = _reward_one(e, nbs, act, des)
        assert float(got) == pytest.approx(want, abs=1e-9)
        checked["cone" if want != pytest.approx(0.3 - math.hypot(*(act - des))) else "free"] += 1
    assert checked["cone"] > 10 and checked["free"] > 10
    # masked neighbours never count
    e = torch.tensor([0.0, 0.0, 0.0, 0.0, 0.2])
    nb = torch.tensor([[0.5, 0.0, 0.0, 0.0, 0.2]])
    act, des = torch.tensor([1.0, 0.0]), torch.tensor([1.0, 0.0])
    assert float(R.rvo_reward(e, nb, torch.tensor([False]), act, des)) == pytest.approx(0.3)
    assert float(R.rvo_reward(e, nb, torch.tensor([True]), act, des)) < 0.3


def test_rvo_transform_writes_the_inputs_and_rewards_of_the_command_taken():
    from srl_mpc_tensordict.config import RobotLimits
    from srl_mpc_tensordict.training.rl_rvo import RVOCommand, RVOPerception

    tf = RVOPerception(3.0, 5)
    env = make_env("random_polygon", n_robots=6, num_envs=2, seed=3, transforms=[tf])
    td = env.reset()
    x = R.rvo_inputs(tf.reader.scene(td)[0], 3.0, 5)
    assert torch.allclose(td.get(R.OWN), x["own"].float())
    assert torch.equal(td.get(R.MASK), x["mask"])
    g = torch.Generator().manual_seed(0)
    td.set(R.INCREMENT, torch.rand(2, 6, 2, generator=g) * 2 - 1)
    RVOCommand(RobotLimits())(td)
    cmd = td.get(R.COMMAND).double()
    assert torch.allclose(cmd, (td.get(R.OWN)[..., :2].double()
                                + 0.5 * td.get(R.INCREMENT).double()).clamp(-1.5, 1.5), atol=1e-6)
    want = R.rvo_reward(td.get(R.EGO).double(), td.get(R.NEIGHBORS).double(),
                        td.get(R.NEIGHBOR_MASK), cmd, td.get(R.DESIRED).double())
    out = env.step(td)["next"]
    assert torch.allclose(out.get(K.REWARD)[..., 0].double(), want, atol=1e-5)
    x = R.rvo_inputs(tf.reader.scene(out)[0], 3.0, 5)
    assert torch.allclose(out.get(R.FEATURES_KEY), x["features"].float())


def test_rl_rvo_and_sarl_read_only_what_they_sense():
    """Moving a robot that nobody senses (far beyond 3 m) changes no other robot's command."""
    box = [[0.15, 0.15], [-0.15, 0.15], [-0.15, -0.15], [0.15, -0.15]]

    def robots(far_x):
        return [{"start": [2.0, 2.0, 0.0], "goal": [4.0, 2.0], "footprint": box},
                {"start": [3.0, 2.5, 3.0], "goal": [1.0, 2.5], "footprint": box},
                {"start": [far_x, 9.0, 0.0], "goal": [1.0, 9.0], "footprint": box}]

    torch.manual_seed(0)
    ctrls = [R.RLRVOController(network=R.RVOActorCritic()), S.SARLPolicy(max_neighbors=5)]
    for ctrl in ctrls:
        acts = []
        for far_x in (9.0, 8.0):
            env = make_env("custom", robots=robots(far_x), num_envs=1, seed=0)
            ctrl.reset()
            acts.append(ctrl(env.reset()).get(K.ACTION)[0, :2])
        assert torch.equal(acts[0], acts[1]), type(ctrl).__name__


# ---------------------------------------------------------------------------- policy files
def test_baseline_policy_files_are_checked(tmp_path):
    net = R.RVOActorCritic()
    good = tmp_path / "rl_rvo.pt"
    torch.save({"algo": "rl_rvo", "state_dict": net.state_dict(), "options": {"keep": 3}}, good)
    ctrl = make_controller("rl_rvo", checkpoint=str(good))
    assert dict(ctrl.stages())["planner"].keep == 3  # the stored option
    assert make_controller("rl_rvo", checkpoint=str(good), keep=4).stages()[0][1].keep == 4
    with pytest.raises(ValueError, match="holds algo='rl_rvo', not 'sarl'"):
        make_controller("sarl", checkpoint=str(good))
    sd = net.state_dict()
    sd["log_std"] = torch.full_like(sd["log_std"], float("nan"))
    bad = tmp_path / "nan.pt"
    torch.save({"algo": "rl_rvo", "state_dict": sd}, bad)
    with pytest.raises(ValueError, match="'log_std' has 2 of 2 values not finite"):
        make_controller("rl_rvo", checkpoint=str(bad))
    with pytest.raises(FileNotFoundError, match="train_baseline.py --algo sarl"):
        make_controller("sarl", checkpoint=str(tmp_path / "none.pt"))


# ------------------------------------------------------------------------------ training jobs
def _run_job(tmp_path, argv):
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "lightning_jobs" / "train_baseline.py"
    spec = importlib.util.spec_from_file_location("train_baseline", path)
    job = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(job)
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    return job.main([*argv, "--out-dir", str(tmp_path / "out"), "--tracking-uri", uri]), uri


@pytest.mark.parametrize("algo, argv, more", [
    ("sarl", ["--n-robots", "4", "--num-envs", "2", "--il-episodes", "8", "--il-epochs", "2",
              "--rl-episodes", "8", "--train-batches", "2", "--val-every", "1",
              "--val-episodes", "2", "--val-robots", "4"], ["--rl-episodes", "16"]),
    ("rl_rvo", ["--stage1-frames", "400", "--stage2-frames", "400", "--frames-per-batch", "200",
                "--num-envs", "2", "--stage1-robots", "2", "--n-robots", "4", "--val-every", "2",
                "--val-episodes", "2", "--val-robots", "4", "--minibatch", "100"],
     ["--stage2-frames", "800"]),
])
def test_training_job_logs_exports_and_resumes(tmp_path, algo, argv, more):
    import mlflow

    summary, uri = _run_job(tmp_path, ["--algo", algo, *argv])
    out = tmp_path / "out"
    assert (out / "policy.pt").is_file() and (out / "best_policy.pt").is_file()
    ctrl = make_controller(algo, checkpoint=str(out / "best_policy.pt"))
    env = make_env("random_polygon", n_robots=4, num_envs=1, seed=1000, **ctrl.env_kwargs())
    assert torch.isfinite(ctrl(env.reset()).get(K.ACTION)).all()
    client = mlflow.tracking.MlflowClient(uri)
    run = client.get_run(summary["mlflow_run_id"])
    assert run.info.status == "FINISHED" and "val/success" in run.data.metrics
    rounds = summary["rounds"]
    resumed, _ = _run_job(tmp_path, ["--algo", algo, *argv, *more, "--resume"])
    assert resumed["mlflow_run_id"] == summary["mlflow_run_id"]
    assert resumed["rounds"] > rounds
    steps = [m.step for m in client.get_metric_history(summary["mlflow_run_id"], "time/wall_s")]
    assert len(steps) == len(set(steps)) == resumed["rounds"]  # no step logged twice
