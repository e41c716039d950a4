"""``PolygonCrowdEnv``: the simulator of N differential-drive robots with convex polygon footprints.

Batch ``[num_envs]`` worlds × N robots, multi-agent group ``"agents"``. The env holds the physics
only: poses, velocities, contacts (continuous over each step), done flags and the reward
(``envs/reward.py``). It writes the raw keys of SPEC §8.1; everything a controller reads beyond
them (nominal, reference with the detour, GSFs, the policy's observation) is added by the
perception transform, :class:`~srl_mpc_tensordict.perception.transforms.Perception`, which
``make_env`` appends, as it would to any other env that writes these keys.

Specs of the raw env (B = num_envs, N = robots, V = max vertices, M = obstacle parts)::

    observation: agents (B, N): state (3), velocity (2), goal (2), start (2), footprint (V, 2)
                 float64; arrived/collided/active (1) bool; nearest_distance (1) float32
                 root: episode () int64, step () int64, obstacles.vertices (M, V_o, 2) float64 if M > 0
    action:      agents.action (2) = v [m/s], ω [rad/s]; optionally agents.mpc_params (3), the λ the
                 controller applied (the reward's own-d_safe barrier reads its d_safe)
    reward:      agents.reward (1)
    done:        done/terminated/truncated (1) per world and per robot (agents.*)

Modes: ``"evaluation"`` (one episode per world; it ends when every robot arrived or stopped, or at
``max_steps``) and ``"training"`` (robots that collide or time out respawn through the partial reset
``("agents", "_reset")``; arrived robots park as obstacles until their world resets).
"""

from __future__ import annotations

import dataclasses
import functools

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from .. import keys as K
from ..config import Formulation, ParamSpace, RewardConfig, RobotLimits, check_int
from ..dynamics import apply_command_limits, unicycle_step
from ..geometry.ccd import swept_contact, swept_discs_near
from ..geometry.gsf import nearest_and_contact, object_vertex_counts, polygons_from_vertices
from ..geometry.polygon import pad_polygons, random_polygon, to_world
from ..perception.perceiver import Scene
from .reward import crowd_reward
from .scenarios import Layout, WorldConfig, _heading, _Placer, custom_layout, sample_layout


class PolygonCrowdEnv(EnvBase):
    """TorchRL env of polygon robots crossing a workspace (SPEC §2).

    Args:
        scenario: a named scenario (``random_polygon``, ``cross``, ``nonconvex``, ``circular``,
            ``traffic``) or ``"custom"`` with ``robots``/``obstacles``.
        n_robots: N (ignored for custom worlds).
        num_envs: worlds in the batch.
        seed: scenario seed; world episode e is drawn from ``numpy.random.default_rng([seed, e])``.
        mode: ``"evaluation"`` or ``"training"``.
        world, limits, formulation, params, reward: configuration value types.
        robots, obstacles: custom world fields (SPEC §8).
    """

    batch_locked = True

    def __init__(
        self,
        scenario: str = "random_polygon",
        n_robots: int = 15,
        num_envs: int = 1,
        seed: int = 0,
        mode: str = "evaluation",
        world: WorldConfig | None = None,
        limits: RobotLimits | None = None,
        formulation: Formulation | None = None,
        params: ParamSpace | None = None,
        reward: RewardConfig | None = None,
        robots: list[dict] | None = None,
        obstacles: list | None = None,
        device: str | torch.device = "cpu",
    ):
        if mode not in ("evaluation", "training"):
            raise ValueError(f"mode={mode!r} is not allowed; allowed: 'evaluation', 'training'")
        num_envs = check_int("make_env", "num_envs", num_envs, 1)
        seed = check_int("make_env", "seed", seed, 0)
        if scenario != "custom":  # a custom world has as many robots as it lists
            n_robots = check_int("make_env", "n_robots", n_robots, 1)
        super().__init__(batch_size=torch.Size([num_envs]), device=device)
        self.scenario = scenario
        self.mode = mode
        self.world = world or WorldConfig()
        self.limits = limits or RobotLimits()
        self.formulation = formulation or Formulation()
        self.param_space = params or ParamSpace()
        self.reward_cfg = reward or RewardConfig()
        self._custom = None
        if scenario == "custom":
            self._custom = custom_layout(robots or [], obstacles, self.world)
            n_robots = len(self._custom.starts)
        elif scenario not in ("random_polygon", "cross", "nonconvex", "circular", "traffic"):
            sample_layout(scenario, n_robots, np.random.default_rng(0), self.world)
        if n_robots < 1:
            raise ValueError(f"n_robots={n_robots} must be >= 1")
        self.n_robots = n_robots
        probe = self._custom or sample_layout(scenario, n_robots, np.random.default_rng([seed, 0]),
                                              self.world)
        self.n_obstacles = len(probe.obstacles)
        self.max_vertices = max(self.world.vertices_range[1], *(len(f) for f in probe.footprints))
        self.obstacle_vertices = max([4] + [len(o) for o in probe.obstacles])
        self.seed = seed
        self._next_episode = 0
        self._allocate(num_envs, n_robots)
        f = self.formulation
        if f.detour and not f.detour_goal_shift_m < self.world.goal_tolerance_m:
            raise ValueError(f"Formulation: detour_goal_shift_m={f.detour_goal_shift_m} must be < the "
                             f"arrival radius goal_tolerance_m={self.world.goal_tolerance_m}")
        # The last observation's contact distances, which a partial training reset reuses for
        # the worlds it did not redraw (``_observe(worlds=...)``).
        self._last_nearest = None
        self._allow_done_after_reset = mode == "evaluation"
        self._make_spec()

    def _allocate(self, b: int, n: int) -> None:
        """The physical state of B worlds of N robots, and the episode statistics (zeros)."""
        # The env holds N robots' physical state as tensors (like VMAS); the tensordict is the view.
        v = self.max_vertices
        f64 = torch.float64
        self._state = torch.zeros(b, n, 3, dtype=f64)
        self._vel = torch.zeros(b, n, 2, dtype=f64)
        self._goal = torch.zeros(b, n, 2, dtype=f64)
        self._start = torch.zeros(b, n, 2, dtype=f64)
        self._foot = torch.zeros(b, n, v, 2, dtype=f64)
        self._arrived = torch.zeros(b, n, dtype=torch.bool)
        self._collided = torch.zeros(b, n, dtype=torch.bool)
        self._robot_steps = torch.zeros(b, n, dtype=torch.long)
        self._slow_steps = torch.zeros(b, n, dtype=torch.long)  # consecutive slow steps (stall reward)
        self._world_steps = torch.zeros(b, dtype=torch.long)
        # Each robot's d_safe [m] as its controller last applied it (agents.mpc_params of the
        # step's input, held in the λ box; the reward's "own" barrier measures against it).
        self._d_safe = torch.full((b, n), float(self.param_space.initial[2]), dtype=f64)
        self._episode = torch.zeros(b, dtype=torch.long)
        self._obstacles = torch.zeros(b, self.n_obstacles, self.obstacle_vertices, 2, dtype=f64)
        self._obstacle_geoms = None
        self._respawn_rng: list[np.random.Generator | None] = [None] * b
        # Episode statistics (SPEC §2 metrics).
        self.stats = {
            "arrive_step": torch.full((b, n), -1, dtype=torch.long),
            "path_m": torch.zeros(b, n, dtype=f64),
            "speed_sum": torch.zeros(b, n, dtype=f64),
            "speed_sq_sum": torch.zeros(b, n, dtype=f64),
            "active_frames": torch.zeros(b, n, dtype=torch.long),
            "collision": torch.zeros(b, dtype=torch.bool),
            "spawned": torch.zeros(b, dtype=torch.long),
            "arrivals": torch.zeros(b, dtype=torch.long),
            "collisions": torch.zeros(b, dtype=torch.long),
            "timeouts": torch.zeros(b, dtype=torch.long),
            # contacts found only between the control instants (continuous check)
            "swept_contacts": torch.zeros(b, dtype=torch.long),
        }

    # ------------------------------------------------------------------ specs
    def _make_spec(self):
        b, n = self.batch_size[0], self.n_robots
        v, lim = self.max_vertices, self.limits
        bn = (b, n)
        C = functools.partial(Composite, device=self.device)  # a device-less Composite cannot hold a key named "self"
        u = lambda *s, dtype=torch.float32: Unbounded(shape=(*bn, *s), dtype=dtype)
        flag = lambda: Categorical(2, shape=(*bn, 1), dtype=torch.bool)
        d = lambda *s: Unbounded(shape=(*bn, *s), dtype=torch.float64)
        agents = C(
            state=d(3), velocity=d(2), goal=d(2), start=d(2), footprint=d(v, 2),
            arrived=flag(), collided=flag(), active=flag(), nearest_distance=u(1),
            shape=bn,
        )
        obs = C(
            agents=agents,
            episode=Unbounded(shape=(b,), dtype=torch.long),
            step=Unbounded(shape=(b,), dtype=torch.long),
            shape=(b,),
        )
        if self.n_obstacles:
            obs["obstacles"] = C(
                vertices=Unbounded(shape=(b, self.n_obstacles, self.obstacle_vertices, 2),
                                   dtype=torch.float64), shape=(b,)
            )
        self.observation_spec = obs
        low = torch.tensor([lim.v_min_mps, -lim.w_max_radps]).expand(*bn, 2)
        high = torch.tensor([lim.v_max_mps, lim.w_max_radps]).expand(*bn, 2)
        self.action_spec = C(
            agents=C(action=Bounded(low, high, shape=(*bn, 2)), shape=bn), shape=(b,)
        )
        self.reward_spec = C(agents=C(reward=u(1), shape=bn), shape=(b,))
        wflag = lambda: Categorical(2, shape=(b, 1), dtype=torch.bool)
        robot_done = C(done=flag(), terminated=flag(), truncated=flag(), shape=bn)
        if self.mode == "training":
            # Robot-level done only: TorchRL lets root done keys override nested ones when it
            # decides on resets, and training resets robots one by one (a finished world flags
            # all of its robots, and _reset then redraws the whole world).
            self.done_spec = C(agents=robot_done, shape=(b,))
        else:
            self.done_spec = C(done=wflag(), terminated=wflag(), truncated=wflag(),
                               agents=robot_done, shape=(b,))

    def set_episodes(self, episodes) -> None:
        """Draw the worlds of the next full reset as these episode indices ``(B,)`` (each world's
        layout is fully determined by (scenario, N, seed, episode))."""
        episodes = torch.as_tensor(episodes, dtype=torch.long).reshape(-1)
        if episodes.numel() != self.batch_size[0]:
            raise ValueError(f"episodes: expected {self.batch_size[0]} indices, got {episodes.numel()}")
        self._episode_queue = episodes

    def _set_seed(self, seed: int | None):
        self.seed = int(seed or 0)
        self._next_episode = 0

    # ------------------------------------------------------------------ layouts
    def _write_layout(self, bi: int, layout: Layout):
        n = self.n_robots
        self._state[bi] = torch.as_tensor(layout.starts)
        self._goal[bi] = torch.as_tensor(layout.goals)
        self._start[bi] = torch.as_tensor(layout.starts[:, :2])
        self._foot[bi] = torch.as_tensor(pad_polygons(layout.footprints, self.max_vertices))
        if self.n_obstacles:
            self._obstacles[bi] = torch.as_tensor(pad_polygons(layout.obstacles, self.obstacle_vertices))
        self._vel[bi] = 0.0
        self._arrived[bi] = False
        self._collided[bi] = False
        self._robot_steps[bi] = 0
        self._slow_steps[bi] = 0
        self._world_steps[bi] = 0
        self._d_safe[bi] = float(self.param_space.initial[2])
        for key, val in self.stats.items():
            val[bi] = -1 if key == "arrive_step" else 0
        self.stats["spawned"][bi] = n

    def _new_world(self, bi: int, episode: int):
        self._episode[bi] = episode
        rng = np.random.default_rng([self.seed, episode])
        layout = self._custom or sample_layout(self.scenario, self.n_robots, rng, self.world)
        self._respawn_rng[bi] = np.random.default_rng([self.seed, episode, 1])
        if self.world.replicate:  # the same world, its starts moved at the scale of rounding
            jitter = np.random.default_rng([self.seed, episode, 2, self.world.replicate]).normal(
                0.0, self.world.replicate_jitter_m, (len(layout.starts), 2))
            starts = layout.starts.copy()
            starts[:, :2] += jitter
            layout = dataclasses.replace(layout, starts=starts)
        self._write_layout(bi, layout)

    def _respawn(self, bi: int, robots: torch.Tensor):
        """Training: redraw footprint, start and goal of ``robots`` (indices) in world ``bi``."""
        rng = self._respawn_rng[bi]
        cfg = self.world
        world_v = to_world(self._foot[bi], self._state[bi]).numpy()
        obstacles = [o for o in self._obstacles[bi].numpy()]
        for i in robots.tolist():
            placer = _Placer(cfg, obstacles)
            for j in range(self.n_robots):
                if j != i:
                    placer.start_polys.append(polygons_from_vertices(world_v[j][None])[0])
                    placer.goal_discs.append((self._goal[bi, j].numpy(), float(self._foot[bi, j].norm(dim=-1).max())))
            for _ in range(cfg.max_tries * 4):
                foot = random_polygon(rng, cfg.vertices_range, cfg.radius_range_m, cfg.irregularity_range)
                s_xy = rng.uniform(cfg.margin_m, cfg.size_m - cfg.margin_m, 2)
                goal = rng.uniform(cfg.margin_m, cfg.size_m - cfg.margin_m, 2)
                pose = np.array([s_xy[0], s_xy[1], _heading(s_xy, goal)])
                if placer.fits(foot, pose, goal):
                    break
            else:
                raise ValueError(f"training respawn: no free place for robot {i} in world {bi} "
                                 f"after {cfg.max_tries * 4} tries")
            self._state[bi, i] = torch.as_tensor(pose)
            self._goal[bi, i] = torch.as_tensor(goal)
            self._start[bi, i] = torch.as_tensor(s_xy)
            self._foot[bi, i] = torch.as_tensor(pad_polygons([foot], self.max_vertices)[0])
            world_v[i] = to_world(self._foot[bi, i], self._state[bi, i]).numpy()
            self._vel[bi, i] = 0.0
            self._collided[bi, i] = False
            self._arrived[bi, i] = False
            self._d_safe[bi, i] = float(self.param_space.initial[2])
            self._robot_steps[bi, i] = 0
            self._slow_steps[bi, i] = 0
            self.stats["spawned"][bi] += 1

    # ------------------------------------------------------------------ reset / step
    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        b = self.batch_size[0]
        world_mask = torch.ones(b, dtype=torch.bool)
        robot_mask = torch.zeros(b, self.n_robots, dtype=torch.bool)
        episodes, self._episode_queue = getattr(self, "_episode_queue", None), None
        if tensordict is not None:
            if "_reset" in tensordict.keys():
                world_mask = tensordict.get("_reset").reshape(b).clone()
            elif K.RESET in tensordict.keys(True):
                world_mask = torch.zeros(b, dtype=torch.bool)
            if K.RESET in tensordict.keys(True):
                robot_mask = tensordict.get(K.RESET).reshape(b, self.n_robots)
                if self.mode == "training" and "_reset" not in tensordict.keys():
                    world_mask = robot_mask.all(1) & self._training_world_end()
            if "episode" in tensordict.keys() and "_reset" not in tensordict.keys():
                episodes = tensordict.get("episode")
        for bi in world_mask.nonzero()[:, 0].tolist():
            if episodes is not None:
                ep = int(episodes[bi])
            else:
                ep = self._next_episode
                self._next_episode += 1
            self._new_world(bi, ep)
        if self.mode == "training":
            timed_out = self._robot_steps >= self.world.max_steps
            respawn = robot_mask & ~world_mask[:, None] & (self._collided | (timed_out & ~self._arrived))
            for bi in respawn.any(1).nonzero()[:, 0].tolist():
                self._respawn(bi, respawn[bi].nonzero()[:, 0])
        self._obstacle_geoms = (
            polygons_from_vertices(self._obstacles.numpy()) if self.n_obstacles else None
        )
        changed = None
        # (``keys()``: a TensorDict has no ``in``.)
        partial = tensordict is not None and "_reset" not in tensordict.keys()  # noqa: SIM118
        if self.mode == "training" and partial:
            # A partial reset: TorchRL keeps the step's observation of every robot not reset
            # (``_update_during_reset`` masks by ("agents", "_reset")), and the worlds in which
            # nothing was redrawn are as the step left them, so only the redrawn worlds are
            # observed again (the others repeat the step's shapely and detour results).
            changed = world_mask.clone()
            changed[respawn.any(1)] = True
        out = self._observe(worlds=changed)
        zeros = torch.zeros(b, self.n_robots, 1, dtype=torch.bool)
        if self.mode == "training":
            for key in (K.DONE, K.TERMINATED, K.TRUNCATED):
                out.set(key, zeros.clone())
        else:
            fin = (self._arrived | self._collided)[..., None]
            out.set(K.DONE, fin.clone())
            out.set(K.TERMINATED, fin.clone())
            out.set(K.TRUNCATED, zeros.clone())
            wdone = self._world_done()[:, None]
            out.set("done", wdone.clone())
            out.set("terminated", wdone.clone())
            out.set("truncated", torch.zeros(b, 1, dtype=torch.bool))
        return out

    def _training_world_end(self) -> torch.Tensor:
        return self._arrived.all(1) | (self._world_steps >= self.world.world_max_steps)

    def _world_done(self) -> torch.Tensor:
        finished = (self._arrived | self._collided).all(1)
        return finished | (self._world_steps >= self.world.max_steps)

    def _checked_action(self, tensordict: TensorDictBase) -> torch.Tensor:
        """The step's ``(B, N, 2)`` commands as float64; a clear error when missing, misshaped
        or not finite for an active robot."""
        b, n = self.batch_size[0], self.n_robots
        action = tensordict.get(K.ACTION, None)
        if action is None:
            raise KeyError(f"env.step: the tensordict has no {K.ACTION!r}; expected the controls "
                           f"(v, omega) of shape (B, N, 2) = {(b, n, 2)}")
        if tuple(action.shape) != (b, n, 2):
            raise ValueError(f"env.step: {K.ACTION!r} has shape {tuple(action.shape)}; expected "
                             f"(B, N, 2) = {(b, n, 2)}")
        action = action.to(torch.float64)
        bad = ~torch.isfinite(action).all(-1) & ~(self._arrived | self._collided)
        if bad.any():
            where = [tuple(x) for x in bad.nonzero().tolist()]
            raise ValueError(f"agents.action is not finite for (world, robot) {where[:10]}")
        return action

    def _take_d_safe(self, tensordict: TensorDictBase) -> None:
        """Keep each robot's applied d_safe from the step's ``agents.mpc_params`` (if given):
        non-finite entries keep the last value, the rest are held in the λ box."""
        if K.MPC_PARAMS not in tensordict.keys(True):
            return
        b, n = self.batch_size[0], self.n_robots
        d = tensordict.get(K.MPC_PARAMS).to(torch.float64).reshape(b, n, 3)[..., 2]
        ps = self.param_space
        self._d_safe = torch.where(torch.isfinite(d), d, self._d_safe).clamp(ps.low[2], ps.high[2])

    def _contacts(self, state_before: torch.Tensor, active: torch.Tensor):
        """World vertices (B, N, V, 2), nearest distances (B, N) and contacts (B, N) bool after
        the move from ``state_before`` (continuous over the step when configured)."""
        world_v = to_world(self._foot, self._state)
        nearest, contact = self._nearest(world_v)
        if self.world.continuous_collisions:
            swept = self._swept_contacts(state_before, active) & ~contact
            self.stats["swept_contacts"] += (swept & active).sum(1)
            contact = contact | swept
        return world_v, nearest, contact

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        lim, rc = self.limits, self.reward_cfg
        action = self._checked_action(tensordict)
        active = ~(self._arrived | self._collided)
        self._take_d_safe(tensordict)
        v, w = apply_command_limits(torch.nan_to_num(action), self._vel, active, lim).unbind(-1)
        state_before = self._state
        d_goal_before = (self._state[..., :2] - self._goal).norm(dim=-1)
        self._vel = torch.stack([v, w], -1)
        self._state = unicycle_step(self._state, self._vel, lim.dt_s)
        self._world_steps += 1
        self._robot_steps += active.long()
        st = self.stats
        st["path_m"] += v.abs() * lim.dt_s * active
        st["speed_sum"] += v.abs() * active
        st["speed_sq_sum"] += v.square() * active
        st["active_frames"] += active.long()

        world_v, nearest, contact = self._contacts(state_before, active)
        new_col = contact & active
        d_goal_after = (self._state[..., :2] - self._goal).norm(dim=-1)
        new_arr = (d_goal_after < self.world.goal_tolerance_m) & active & ~new_col
        self._collided |= new_col
        self._arrived |= new_arr
        stopped = self._arrived | self._collided
        self._vel = torch.where(stopped[..., None], torch.zeros_like(self._vel), self._vel)
        st["arrive_step"] = torch.where(new_arr & (st["arrive_step"] < 0), self._world_steps[:, None],
                                        st["arrive_step"])
        st["collision"] |= new_col.any(1)
        st["arrivals"] += new_arr.sum(1)
        st["collisions"] += new_col.sum(1)

        slow = active & ~stopped & (v.abs() < rc.stall_speed_mps)
        self._slow_steps = torch.where(slow, self._slow_steps + 1, torch.zeros_like(self._slow_steps))
        reward = crowd_reward(
            rc, arrived=new_arr, collided=new_col, active=active, nearest=nearest,
            d_safe=self._d_safe if rc.barrier == "own" else rc.d_safe_min_m,
            progress_m=d_goal_before - d_goal_after, stalled=self._slow_steps >= rc.stall_steps)
        out = self._observe(world_v=world_v, nearest=nearest)
        reward = self._set_done(out, active, stopped, new_arr | new_col, reward)
        out.set(K.REWARD, reward[..., None].float())  # after the training-only timeout penalty
        return out

    def _set_done(self, out: TensorDictBase, active, stopped, ended, reward) -> torch.Tensor:
        """Write the done flags of the mode into ``out``; returns the reward with the
        training-only timeout penalty. ``ended``: (B, N) robots that arrived or collided now."""
        if self.mode == "training":
            timeout = active & ~stopped & (self._robot_steps >= self.world.max_steps)
            self.stats["timeouts"] += timeout.sum(1)
            if self.reward_cfg.timeout:
                reward = reward - self.reward_cfg.timeout * timeout
            term = ended[..., None]
            trunc = (timeout | self._training_world_end()[:, None])[..., None] & ~term
            out.set(K.TERMINATED, term)
            out.set(K.TRUNCATED, trunc)
            out.set(K.DONE, term | trunc)
        else:
            fin = stopped[..., None]
            out.set(K.TERMINATED, fin.clone())
            out.set(K.TRUNCATED, torch.zeros_like(fin))
            out.set(K.DONE, fin.clone())
            finished = stopped.all(1, keepdim=True)
            limit = (self._world_steps >= self.world.max_steps)[:, None]
            out.set("terminated", finished)
            out.set("truncated", limit & ~finished)
            out.set("done", finished | limit)
        return reward

    def _swept_contacts(self, state_before: torch.Tensor, active: torch.Tensor) -> torch.Tensor:
        """``(B, N)`` bool: robots that touched another robot or an obstacle part at some time
        during the step just taken (SPEC §9; ``geometry/ccd.py``), for pairs with at least one
        active robot. Every robot of such a pair is marked; the caller keeps the active ones.

        The broad phase keeps the pairs whose swept discs come within the tolerance; conservative
        advancement then decides each one exactly up to ``world.ccd_tolerance_m``."""
        b, n = self.batch_size[0], self.n_robots
        tol = self.world.ccd_tolerance_m
        s0, s1, foot = state_before, self._state, self._foot
        radius = foot.norm(dim=-1).amax(-1)  # (B, N)
        hit = torch.zeros(b, n, dtype=torch.bool)
        near = swept_discs_near(s0[:, :, None, :2], s1[:, :, None, :2], radius[:, :, None],
                                s0[:, None, :, :2], s1[:, None, :, :2], radius[:, None, :], tol)
        near &= torch.ones(n, n, dtype=torch.bool).triu(1)
        near &= active[:, :, None] | active[:, None, :]
        idx = near.nonzero()
        bodies, poses, owners = [], [], []
        if len(idx):
            bi, i, j = idx.unbind(-1)
            bodies.append((foot[bi, i], foot[bi, j]))
            poses.append((s0[bi, i], s1[bi, i], s0[bi, j], s1[bi, j]))
            owners.append((bi, i, j))
        if self.n_obstacles:
            ov = self._obstacles  # (B, M, W, 2) world frame: a body at the zero pose
            oc = ov.mean(-2)
            orad = (ov - oc[..., None, :]).norm(dim=-1).amax(-1)
            near_o = swept_discs_near(s0[:, :, None, :2], s1[:, :, None, :2], radius[:, :, None],
                                      oc[:, None], oc[:, None], orad[:, None], tol)
            near_o &= active[:, :, None]
            oidx = near_o.nonzero()
            if len(oidx):
                bi, i, j = oidx.unbind(-1)
                zero = torch.zeros(len(bi), 3, dtype=s0.dtype)
                bodies.append((foot[bi, i], ov[bi, j]))
                poses.append((s0[bi, i], s1[bi, i], zero, zero))
                owners.append((bi, i, None))
        if not bodies:
            return hit
        width = max(max(x.shape[-2], y.shape[-2]) for x, y in bodies)
        pad = lambda x: torch.cat([x, x[:, -1:].expand(-1, width - x.shape[1], -1)], 1)  # noqa: E731
        body_a = torch.cat([pad(x) for x, _ in bodies])
        body_b = torch.cat([pad(y) for _, y in bodies])
        a0, a1, c0, c1 = (torch.cat([p[k] for p in poses]) for k in range(4))
        touched, _ = swept_contact(body_a, a0, a1, body_b, c0, c1, 0.0, tol, include_end=False)
        start = 0
        for bi, i, j in owners:
            t = touched[start:start + len(bi)]
            start += len(bi)
            hit[bi[t], i[t]] = True
            if j is not None:
                hit[bi[t], j[t]] = True
        return hit

    # ------------------------------------------------------------------ observations
    def _all_world_vertices(self, world_v: torch.Tensor) -> torch.Tensor:
        if not self.n_obstacles:
            return world_v
        v, w = world_v.shape[-2], self.obstacle_vertices
        width = max(v, w)
        pad = lambda x: torch.cat([x, x[..., -1:, :].expand(*x.shape[:-2], width - x.shape[-2], 2)], -2)
        return torch.cat([pad(world_v), pad(self._obstacles)], 1)

    def _nearest(self, world_v: torch.Tensor, worlds: torch.Tensor | None = None):
        """``(B, N)`` distance to the nearest object [m] and contact; with ``worlds`` ((B,) bool)
        only those worlds are computed (the others are inf / False). GEOS's distances, from the
        vertices (``geometry/geos_distance.py``)."""
        rows = None if worlds is None else worlds[:, None].expand(-1, self.n_robots)
        counts = object_vertex_counts(self.n_robots, world_v.shape[-2], self.n_obstacles,
                                      self.obstacle_vertices)
        return nearest_and_contact(self._all_world_vertices(world_v), None, self.n_robots, rows,
                                   n_vertices=counts)

    def scene(self) -> Scene:
        """The raw physical state of every world, as the perception reads it (a view)."""
        return Scene(self._state, self._vel, self._goal, self._start, self._foot, self._arrived,
                     self._collided, self._obstacles if self.n_obstacles else None,
                     self._obstacle_geoms)

    def _observe(self, world_v=None, nearest=None, worlds: torch.Tensor | None = None
                 ) -> TensorDictBase:
        """The raw observation of every world (SPEC §8.1). ``worlds`` ((B,) bool, training resets
        only): the worlds whose state changed since the last call; the contact distances of the
        others are taken from that call (they would give the same answer)."""
        b, n = self.batch_size[0], self.n_robots
        if worlds is not None and self._last_nearest is None:
            worlds = None
        if world_v is None:
            world_v = to_world(self._foot, self._state)
        if nearest is None:
            nearest, _ = self._nearest(world_v, worlds)
            if worlds is not None:
                nearest = torch.where(worlds[:, None], nearest, self._last_nearest)
        self._last_nearest = nearest
        agents = {
            "state": self._state.clone(), "velocity": self._vel.clone(), "goal": self._goal.clone(),
            "start": self._start.clone(), "footprint": self._foot.clone(),
            "arrived": self._arrived[..., None].clone(), "collided": self._collided[..., None].clone(),
            "active": ~(self._arrived | self._collided)[..., None],
            "nearest_distance": nearest.clamp_max(1e3)[..., None].to(torch.float32),
        }
        data = {"agents": TensorDict(agents, batch_size=[b, n]),
                "episode": self._episode.clone(), "step": self._world_steps.clone()}
        if self.n_obstacles:
            data["obstacles"] = TensorDict({"vertices": self._obstacles.clone()}, batch_size=[b])
        return TensorDict(data, batch_size=[b], device=self.device)
