"""A user's own TorchRL env + ``ctrl.perception()`` runs the project's controllers as
``PolygonCrowdEnv`` does: same trajectories on the same world, no contact (shapely oracle)."""

import numpy as np
import pytest
import shapely
import torch
from tensordict import TensorDict
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase, TransformedEnv
from torchrl.envs.utils import check_env_specs, step_mdp

from srl_mpc_tensordict import keys as K
from srl_mpc_tensordict.config import RobotLimits
from srl_mpc_tensordict.controllers import make_controller
from srl_mpc_tensordict.dynamics import apply_command_limits, unicycle_step
from srl_mpc_tensordict.envs import make_env
from srl_mpc_tensordict.geometry import to_world
from srl_mpc_tensordict.geometry.polygon import pad_polygons
from srl_mpc_tensordict.perception import Perception


class UserCrowd(EnvBase):
    """What a user writes: unicycle robots with polygon footprints, raw keys only (state,
    velocity, goal, footprint, arrived, collided), arrival within 0.3 m of the goal."""

    def __init__(self, robots, limits=None, goal_tolerance_m=0.3, obstacles=None):
        super().__init__(batch_size=[1])
        self.robots, self.limits, self.tol = robots, limits or RobotLimits(), goal_tolerance_m
        # Fixed obstacle parts: world-frame convex polygons, (1, M, W, 2).
        self.obstacles = (None if not obstacles else
                          torch.tensor(pad_polygons([np.asarray(o, float) for o in obstacles]))[None])
        n = len(robots)
        v = max(len(r["footprint"]) for r in robots)
        bn = (1, n)
        u = lambda *s: Unbounded(shape=(*bn, *s), dtype=torch.float64)
        flag = lambda: Categorical(2, shape=(*bn, 1), dtype=torch.bool)
        self.observation_spec = Composite(agents=Composite(
            state=u(3), velocity=u(2), goal=u(2), footprint=u(v, 2), arrived=flag(),
            collided=flag(), shape=bn), shape=(1,))
        if self.obstacles is not None:
            self.observation_spec["obstacles"] = Composite(vertices=Unbounded(
                shape=self.obstacles.shape, dtype=torch.float64), shape=(1,))
        self.action_spec = Composite(agents=Composite(action=Bounded(-2.0, 2.0, shape=(*bn, 2)),
                                                      shape=bn), shape=(1,))
        self.reward_spec = Composite(agents=Composite(reward=Unbounded(shape=(*bn, 1)), shape=bn),
                                     shape=(1,))
        wflag = lambda: Categorical(2, shape=(1, 1), dtype=torch.bool)
        self.done_spec = Composite(done=wflag(), terminated=wflag(), truncated=wflag(), shape=(1,))
        # Footprints of different vertex counts in one (N, V, 2) array: last vertex repeated.
        self.foot = torch.tensor(pad_polygons([np.asarray(r["footprint"], float) for r in robots]))[None]

    def _observation(self):
        out = TensorDict({"agents": TensorDict({
            "state": self.state.clone(), "velocity": self.vel.clone(), "goal": self.goal.clone(),
            "footprint": self.foot.clone(), "arrived": self.arrived[..., None].clone(),
            "collided": torch.zeros_like(self.arrived)[..., None]}, batch_size=[1, len(self.robots)])},
            batch_size=[1])
        if self.obstacles is not None:
            out["obstacles"] = TensorDict({"vertices": self.obstacles.clone()}, batch_size=[1])
        return out

    def _reset(self, tensordict=None, **kwargs):
        self.state = torch.tensor([r["start"] for r in self.robots], dtype=torch.float64)[None]
        self.goal = torch.tensor([r["goal"] for r in self.robots], dtype=torch.float64)[None]
        self.vel = torch.zeros(1, len(self.robots), 2, dtype=torch.float64)
        self.arrived = torch.zeros(1, len(self.robots), dtype=torch.bool)
        out = self._observation()
        out.update({"done": torch.zeros(1, 1, dtype=torch.bool),
                    "terminated": torch.zeros(1, 1, dtype=torch.bool),
                    "truncated": torch.zeros(1, 1, dtype=torch.bool)})
        return out

    def _step(self, tensordict):
        action = tensordict.get(K.ACTION).to(torch.float64)
        self.vel = apply_command_limits(action, self.vel, ~self.arrived, self.limits)
        self.state = unicycle_step(self.state, self.vel, self.limits.dt_s)
        self.arrived |= (self.state[..., :2] - self.goal).norm(dim=-1) < self.tol
        self.vel = torch.where(self.arrived[..., None], torch.zeros_like(self.vel), self.vel)
        out = self._observation()
        done = self.arrived.all(1, keepdim=True)
        out.update({"done": done, "terminated": done.clone(),
                    "truncated": torch.zeros_like(done),
                    K.REWARD: torch.zeros(1, len(self.robots), 1)})
        return out

    def _set_seed(self, seed):
        pass


SQUARE = [[-0.1, -0.1], [0.1, -0.1], [0.1, 0.1], [-0.1, 0.1]]
HEAD_ON = [{"start": [2.0, 5.0, 0.0], "goal": [8.0, 5.0], "footprint": SQUARE},
           {"start": [8.0, 5.0, np.pi], "goal": [2.0, 5.0], "footprint": SQUARE}]
PENTAGON = [[0.15 * np.cos(a), 0.15 * np.sin(a)] for a in np.linspace(0, 2 * np.pi, 6)[:-1]]
SWAP = [{"start": [5 + 3 * np.cos(a), 5 + 3 * np.sin(a), a + np.pi],
         "goal": [5 - 3 * np.cos(a), 5 - 3 * np.sin(a)], "footprint": PENTAGON if i % 2 else SQUARE}
        for i, a in enumerate(np.arange(4) * np.pi / 2 + 0.3)]


# Two robots crossing; a wall part stands across the first one's line beyond the crossing, so
# its reference detours round an obstacle part.
CROSS = [{"start": [2.0, 5.0, 0.0], "goal": [8.0, 5.0], "footprint": SQUARE},
         {"start": [5.0, 2.0, np.pi / 2], "goal": [5.0, 8.0], "footprint": SQUARE}]
WALL = [[[6.3, 4.6], [6.6, 4.6], [6.6, 5.4], [6.3, 5.4]]]


def _run(env, ctrl, steps):
    """Poses (steps+1, N, 3) float64 and the smallest shapely distance between robots."""
    td = env.reset()
    ctrl.reset()
    poses, gap = [td.get(K.STATE)[0].double().clone()], np.inf
    with torch.no_grad():
        for _ in range(steps):
            td = step_mdp(env.step(ctrl(td)), keep_other=False)
            state = td.get(K.STATE)[0].double()
            poses.append(state.clone())
            foot = td.get(K.FOOTPRINT)[0].double()
            polys = shapely.polygons(to_world(foot, state).numpy())
            n = len(polys)
            gap = min([gap] + [shapely.distance(polys[i], polys[j])
                               for i in range(n) for j in range(i + 1, n)])
            if bool(td.get(K.ARRIVED).all()):
                break
    return torch.stack(poses), gap


@pytest.mark.parametrize("world, controller, steps, obstacles", [
    (HEAD_ON, "manual_mpc", 140, None), (HEAD_ON, "srl_mpc", 140, None),
    (SWAP, "manual_mpc", 160, None), (CROSS, "manual_mpc", 160, WALL)])
def test_user_env_with_perception_matches_the_project_env(world, controller, steps, obstacles):
    ctrl = make_controller(controller)
    user = TransformedEnv(UserCrowd(world, obstacles=obstacles), ctrl.perception())
    ours = make_env("custom", robots=world, obstacles=obstacles, **ctrl.env_kwargs())
    poses_user, gap_user = _run(user, ctrl, steps)
    poses_ours, gap_ours = _run(ours, ctrl, steps)
    goals = torch.tensor([r["goal"] for r in world], dtype=torch.float64)
    # Every robot arrives (within the 0.3 m tolerance) without touching another (shapely).
    assert ((poses_user[-1, :, :2] - goals).norm(dim=-1) < 0.3).all()
    assert gap_user > 0.0
    if obstacles:  # nor the wall, round which the first robot went
        wall = shapely.Polygon(obstacles[0])
        for pose in poses_user:
            polys = shapely.polygons(to_world(user.base_env.foot[0], pose).numpy())
            assert shapely.distance(polys, wall).min() > 0.0
        assert (poses_user[:, 0, 1] - 5.0).abs().max() > 0.4
    # The same world in the project env: the same trajectories, step for step.
    assert poses_user.shape == poses_ours.shape
    assert torch.equal(poses_user.float(), poses_ours.float())
    assert gap_user == pytest.approx(gap_ours)


def test_perception_specs_and_missing_keys():
    from srl_mpc_tensordict.envs.scenarios import WorldConfig

    # The default padding is the project env's (the upper end of its vertex counts).
    assert Perception().pad_vertices == WorldConfig().vertices_range[1]
    ctrl = make_controller("manual_mpc")
    env = TransformedEnv(UserCrowd(HEAD_ON), ctrl.perception())
    check_env_specs(env)
    td = env.reset()
    assert td.get(K.GSF_DISTANCE).shape == (1, 2, 5, ctrl.formulation.horizon)
    assert td.get(K.START).tolist() == [[[2.0, 5.0], [8.0, 5.0]]]
    rollout = env.rollout(3, ctrl)  # the README's recipe
    assert rollout.get(K.ACTION).shape == (1, 3, 2, 2)
    assert (rollout.get(("next",) + K.STATE)[0, -1, :, 0] - torch.tensor([2.0, 8.0])).abs().max() > 0

    class NoGoal(UserCrowd):
        def _observation(self):
            out = super()._observation()
            del out["agents", "goal"]
            return out

    bad = TransformedEnv(NoGoal(HEAD_ON), Perception(ctrl.formulation))
    with pytest.raises(KeyError, match=r"no \('agents', 'goal'\)"):
        bad.reset()
