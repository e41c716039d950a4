"""What a robot's controller perceives, computed from the raw physical state (SPEC §8.1).

The env's simulator holds the raw state of every robot: pose, last applied velocity, goal,
start, footprint, arrived/collided flags, and the obstacle parts. Everything a controller reads
beyond that is computed here, by :class:`Perceiver`:

- the nominal trajectory (the current state propagated with the last applied control, or the
  previous MPC plan shifted by one step);
- the path-tracking reference, with the detour round stopped robots (``guidance/detour.py``);
- what each robot senses (``geometry/sensing.py``) and remembers having sensed;
- the GSFs against the K closest sensed objects, their static flags, and the policy's
  observation.

The TorchRL transform :class:`~srl_mpc_tensordict.perception.transforms.Perception` runs it, on
the project env (``make_env``) and on any other env that writes the raw keys alike, so both give
the same observation of the same world, bit for bit.

A :class:`Perceiver` keeps per-robot memory between steps: the λ each robot uses (written by its
controller), its last MPC plan, the robots it has sensed, and the detour's maps. The host calls
:meth:`Perceiver.reset_worlds` / :meth:`Perceiver.reset_robot` when it redraws worlds or robots,
and :meth:`Perceiver.take_commands` with each step's controller output.

Shapes: B worlds, N robots, T horizon, K neighbours, V footprint vertices, M obstacle parts
(W vertices each). Float tensors are float64 inside; the observation keys are float32.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from tensordict import TensorDictBase

from .. import keys as K
from ..config import Formulation, ParamSpace, RobotLimits
from ..dynamics import unicycle_rollout, wrap_angle
from ..geometry.gsf import GSF, compute_gsf
from ..geometry.polygon import to_world
from ..geometry.sensing import sensed_robots
from ..guidance import ParkedDetour
from ..guidance.crowd import REPLAN_STEPS, CrowdEscape


def _from_position(mask, pos, aim_dir, goal, length_new, goal_pt, origin, direction, s0, length):
    """Where ``mask`` (B, N) holds, restart a straight reference at the robot's position ``pos``
    (B, N, 2) along ``aim_dir`` (B, N, 2), towards ``goal`` (B, N, 2) over ``length_new`` (B, N)
    [m]; elsewhere keep (goal_pt, origin, direction, s0, length) as they are."""
    m2 = mask[..., None]
    return (torch.where(m2, goal, goal_pt), torch.where(m2, pos, origin),
            torch.where(m2, aim_dir, direction), torch.where(mask, torch.zeros_like(s0), s0),
            torch.where(mask, length_new, length))


@dataclass
class Scene:
    """The raw physical state of B worlds (float64 tensors; a view, not a copy).

    Attributes:
        state: (B, N, 3) x, y [m], θ [rad]; velocity: (B, N, 2) last applied v [m/s], ω [rad/s];
        goal, start: (B, N, 2) [m] (start: where the reference path begins);
        footprint: (B, N, V, 2) body-frame CCW vertices [m];
        arrived, collided: (B, N) bool;
        obstacles: (B, M, W, 2) world vertices [m] of the obstacle parts, or None;
        obstacle_geoms: (B, M) their shapely polygons, or None.
    """

    state: torch.Tensor
    velocity: torch.Tensor
    goal: torch.Tensor
    start: torch.Tensor
    footprint: torch.Tensor
    arrived: torch.Tensor
    collided: torch.Tensor
    obstacles: torch.Tensor | None = None
    obstacle_geoms: np.ndarray | None = None

    @property
    def n_obstacles(self) -> int:
        return 0 if self.obstacles is None else int(self.obstacles.shape[1])

    @property
    def stopped(self) -> torch.Tensor:
        return self.arrived | self.collided


class Perceiver:
    """The perception of B worlds of N robots (see the module docstring).

    Args:
        num_envs: B; n_robots: N.
        formulation: the controller's :class:`~srl_mpc_tensordict.config.Formulation` (horizon,
            reference, detour, sensing range, neighbours, static flags).
        limits: robot limits (Δt, v_ref, ω_max).
        param_space: the λ box and initial λ (a robot's λ before its controller writes one).
        extent_m: (low, high) of the detour's square grid [m] (the workspace and a margin).
    """

    def __init__(self, num_envs: int, n_robots: int, formulation: Formulation | None = None,
                 limits: RobotLimits | None = None, param_space: ParamSpace | None = None,
                 extent_m: tuple[float, float] = (-1.0, 11.0)):
        self.b, self.n = num_envs, n_robots
        formulation = formulation or Formulation()
        # Each part reads only its own options (``Formulation.stage``).
        self.options = f = formulation.stage("perception")
        self.static_cap_m = formulation.static_d_safe_m  # the QP's clearance from static objects
        self.reference_options = formulation.stage("reference")
        self.detour_options = d = formulation.stage("detour")
        self.limits = limits or RobotLimits()
        self.param_space = param_space or ParamSpace()
        b, n, f64 = num_envs, n_robots, torch.float64
        self.params = torch.zeros(b, n, 3, dtype=f64)
        # Last MPC plan per robot (Formulation.nominal == "previous_plan").
        self.plan_u = torch.zeros(b, n, f.horizon, 2, dtype=f64)
        self.plan_valid = torch.zeros(b, n, dtype=torch.bool)
        # Sensing (SPEC §9): which robots each robot senses now, (B, N, N), and which it has
        # ever sensed since its world or it was (re)drawn (the detour's map of parked robots:
        # a stopped robot does not move, so a robot remembers it once seen).
        self.sensed = torch.zeros(b, n, n, dtype=torch.bool)
        self.seen = torch.zeros(b, n, n, dtype=torch.bool)
        self.detour = (ParkedDetour(b, n, extent_m=extent_m, margin_m=d.detour_margin_m,
                                    lookahead_m=d.detour_lookahead_m,
                                    goal_shift_m=d.detour_goal_shift_m, replan_m=d.detour_replan_m,
                                    keep_path=d.detour_keep_path, commit_m=d.detour_commit_m,
                                    penalty=d.detour_penalty,
                                    contact_penalty=d.detour_contact_penalty,
                                    narrow_m=d.static_d_safe_path_m or 0.0,
                                    route_slack=d.detour_route_slack)
                       if d.detour else None)
        # ``crowd_escape_steps``: a way out of jams round every sensed robot (``guidance/crowd.py``):
        # each robot's positions over the last W steps (a ring, slot = step % W), how many steps
        # it has counted, the steps left of its way out and its aim point.
        self.escape = None
        if d.crowd_escape_steps:
            g = self.detour
            self.escape = CrowdEscape(g.graph, g.size, g.lo, g.cell, penalty=d.detour_penalty,
                                      contact_penalty=max(d.detour_contact_penalty or 400.0,
                                                          d.detour_penalty))
            self.esc_hist = torch.zeros(d.crowd_escape_steps, b, n, 2, dtype=f64)
            self.esc_ptr = 0
            self.esc_count = torch.zeros(b, n, dtype=torch.int64)
            self.esc_left = torch.zeros(b, n, dtype=torch.int64)
            self.esc_aim = torch.zeros(b, n, 2, dtype=f64)
        # The last observation's shapely and detour results, which a partial training reset
        # reuses for the worlds it did not redraw (``observe(worlds=...)``).
        self.last_gsf = self.last_detour = None
        self.last_narrow = np.zeros((b, n), dtype=bool)  # ``ParkedDetour.narrow`` of the last call
        # ``static_d_safe_stall_steps``: each robot's best distance to its goal [m], the steps
        # since it last improved by ``static_d_safe_stall_m``, and whether it is stalled.
        self.best_goal_m = torch.full((b, n), math.inf, dtype=f64)
        self.since_progress = torch.zeros(b, n, dtype=torch.int64)
        self.stalled = torch.zeros(b, n, dtype=torch.bool)

    # ------------------------------------------------------------------ memory
    def reset_worlds(self, worlds) -> None:
        """Forget everything about the worlds ``worlds`` (indices): they were redrawn."""
        for bi in worlds:
            self.plan_valid[bi] = False
            self.seen[bi] = False
            self.params[bi] = torch.tensor(self.param_space.initial, dtype=torch.float64)
            self._reset_stall(bi)
            if self.detour is not None:
                self.detour.reset([bi])

    def reset_robot(self, bi: int, i: int) -> None:
        """Forget robot ``i`` of world ``bi`` (it was redrawn); the world's detour maps are reset
        by the caller once all of its robots are (:meth:`reset_detour`)."""
        self.plan_valid[bi, i] = False
        self.seen[bi, i] = False
        self.seen[bi, :, i] = False
        self.params[bi, i] = torch.tensor(self.param_space.initial, dtype=torch.float64)
        self._reset_stall(bi, i)

    def _reset_stall(self, bi, i=slice(None)) -> None:
        self.best_goal_m[bi, i] = math.inf
        self.since_progress[bi, i] = 0
        self.stalled[bi, i] = False
        if self.escape is not None:
            self.esc_count[bi, i] = 0
            self.esc_left[bi, i] = 0

    def update_stall(self, sc: Scene, worlds: torch.Tensor | None = None) -> torch.Tensor:
        """``static_d_safe_stall_steps``: count each active robot's steps without
        ``static_d_safe_stall_m`` of progress towards its goal; a robot whose count reaches the
        limit stays stalled until it (or its world) is redrawn. Returns ``stalled`` (B, N) bool.
        ``worlds`` ((B,) bool): update those worlds only (partial training resets)."""
        f = self.options
        d = (sc.state[..., :2] - sc.goal).norm(dim=-1)
        better = d < self.best_goal_m - f.static_d_safe_stall_m
        live = ~sc.stopped if worlds is None else ~sc.stopped & worlds[:, None]
        self.best_goal_m = torch.where(live & better, d, self.best_goal_m)
        self.since_progress = torch.where(live, torch.where(better, 0, self.since_progress + 1),
                                          self.since_progress)
        self.stalled |= live & (self.since_progress >= f.static_d_safe_stall_steps)
        return self.stalled

    def crowd_escape(self, sc: Scene, worlds: torch.Tensor | None = None
                     ) -> tuple[torch.Tensor, torch.Tensor]:
        """``crowd_escape_steps``: update each robot's jam count and plan the ways out.

        Returns ``(B, N)`` bool, the robots on their way out of a jam this step, and ``(B, N, 2)``
        their aim points [m] (``guidance/crowd.py``). ``worlds`` ((B,) bool): those worlds only.
        """
        d = self.detour_options
        w, hold = d.crowd_escape_steps, d.crowd_escape_hold_steps
        pos = sc.state[..., :2]
        live = ~sc.stopped if worlds is None else ~sc.stopped & worlds[:, None]
        slot = self.esc_ptr % w
        moved = (pos - self.esc_hist[slot]).norm(dim=-1)
        far = (pos - sc.goal).norm(dim=-1) > 1.0
        jam = live & far & (self.esc_count >= w) & (moved < d.crowd_escape_m) & (self.esc_left == 0)
        self.esc_hist[slot] = pos
        self.esc_ptr += 1
        self.esc_count = torch.where(live, self.esc_count + 1, torch.zeros_like(self.esc_count))
        self.esc_left = torch.where(jam, hold, torch.where(live, self.esc_left, 0))
        escaping = self.esc_left > 0
        if escaping.any():
            radius = sc.footprint.norm(dim=-1).amax(-1)  # (B, N) circumscribed [m]
            need = radius + self.params[..., 2]
            if sc.n_obstacles:
                o_c = sc.obstacles.mean(-2)
                o_r = (sc.obstacles - o_c[..., None, :]).norm(dim=-1).amax(-1)
            for bi, i in escaping.nonzero().tolist():
                if (hold - int(self.esc_left[bi, i])) % REPLAN_STEPS:  # plan again every few steps
                    continue
                objs = self.sensed[bi, i] | (self.seen[bi, i] & sc.stopped[bi])
                objs[i] = False
                centres, radii = pos[bi, objs], radius[bi, objs]
                if sc.n_obstacles:
                    centres, radii = torch.cat([centres, o_c[bi]]), torch.cat([radii, o_r[bi]])
                self.esc_aim[bi, i] = torch.as_tensor(self.escape.aim(
                    pos[bi, i].numpy(), sc.goal[bi, i].numpy(), float(radius[bi, i]),
                    float(need[bi, i]), centres.numpy(), radii.numpy()))
            self.esc_left = torch.where(escaping, self.esc_left - 1, self.esc_left)
            # A robot whose way out ends counts its steps afresh.
            self.esc_count = torch.where(escaping & (self.esc_left == 0), 0, self.esc_count)
        return escaping, self.esc_aim

    def reset_detour(self, worlds) -> None:
        if self.detour is not None:
            self.detour.reset(list(worlds))

    def take_commands(self, tensordict: TensorDictBase) -> None:
        """Read what the controller wrote this step: each robot's λ (``mpc_params``, clamped
        into the λ box; non-finite entries keep the last value) and, for the ``previous_plan``
        nominal, its plan (kept where finite and solved, ``mpc_status`` 0)."""
        b, n = self.b, self.n
        if K.MPC_PARAMS in tensordict.keys(True):
            p = tensordict.get(K.MPC_PARAMS).to(torch.float64).reshape(b, n, 3)
            lo = torch.tensor(self.param_space.low, dtype=torch.float64)
            hi = torch.tensor(self.param_space.high, dtype=torch.float64)
            self.params = torch.where(torch.isfinite(p), p, self.params).clamp(lo, hi)
        if self.options.nominal == "previous_plan":
            plan = tensordict.get(K.PLAN_CONTROLS, None)
            if plan is None:
                self.plan_valid[:] = False
            else:
                plan = plan.to(torch.float64).reshape(b, n, -1, 2)
                ok = torch.isfinite(plan).all(-1).all(-1)
                status = tensordict.get(K.MPC_STATUS, None)
                if status is not None:
                    ok &= status.reshape(b, n) == 0
                self.plan_u = torch.where(ok[..., None, None], torch.nan_to_num(plan), self.plan_u)
                self.plan_valid = ok

    # ------------------------------------------------------------------ sensing
    def sense(self, sc: Scene) -> None:
        """Update what each robot senses from the current poses (``geometry/sensing.py``)."""
        radius = sc.footprint.norm(dim=-1).amax(-1)
        self.sensed = sensed_robots(sc.state[..., :2], radius, self.options.sensing_range_m)
        self.seen |= self.sensed

    def visible(self, n_obstacles: int) -> torch.Tensor | None:
        """``(B, N, N + M)`` bool: the objects each robot may take as GSF neighbours, the robots
        it senses and every obstacle part (the known map); None without a sensing range."""
        if self.options.sensing_range_m is None:
            return None
        return torch.cat([self.sensed, torch.ones(self.b, self.n, n_obstacles, dtype=torch.bool)],
                         -1)

    # ------------------------------------------------------------------ nominal / reference
    def nominal(self, sc: Scene) -> tuple[torch.Tensor, torch.Tensor]:
        """Current states propagated with the last applied control; stopped robots stay still.

        Returns:
            states ``(B, N, T+1, 3)`` and controls ``(B, N, T, 2)`` (float64).
        """
        t, dt = self.options.horizon, self.limits.dt_s
        active = ~sc.stopped
        u = torch.where(active[..., None], sc.velocity, torch.zeros_like(sc.velocity))
        u = u[:, :, None].expand(-1, -1, t, -1).clone()
        if self.options.nominal == "previous_plan":
            shifted = torch.cat([self.plan_u[:, :, 1:], self.plan_u[:, :, -1:]], 2)
            use = (self.plan_valid & active)[..., None, None]
            u = torch.where(use, shifted, u)
        return unicycle_rollout(sc.state, u, dt), u

    def reference(self, sc: Scene, gsf: GSF | None = None, world_v: torch.Tensor | None = None,
                  worlds: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Path-tracking reference for k = 1..T (states) and k = 0..T−1 (controls), SPEC §4.

        ``Formulation.reference == "path"``: points advance v_ref·Δt per step along the start→goal
        line from the robot's projection, clipped at the goal; θ_ref = path heading.
        ``"goal"``: the same along the line from the current position to the goal (θ_ref = bearing).
        ``ref_taper_m`` scales v_ref linearly down to 0 within that distance of the goal. θ_ref is
        unwrapped to the robot's heading; v_ref,k is the reference's own advance over step k.
        ``detour``: a robot whose line to the goal is blocked by stopped robots or obstacle parts
        gets reference points from its position towards an aim point along a path round them
        (``guidance/detour.py``, either reference); the taper measures the straight distance to
        the goal, or to the shifted goal of ``detour_goal_shift_m``. ``worlds`` ((B,) bool): plan
        detours in those worlds only and repeat the last call's aim points elsewhere (partial
        training resets).

        Returns:
            states ``(B, N, T, 3)`` and controls ``(B, N, T, 2)`` (float64).
        """
        f, lim = self.reference_options, self.limits
        t, dt = f.horizon, lim.dt_s
        pos, th = sc.state[..., :2], sc.state[..., 2]
        if f.reference == "path":
            origin = sc.start
            seg = sc.goal - origin
            length = seg.norm(dim=-1)
            direction = seg / length.clamp_min(1e-9)[..., None]
            s0 = ((pos - origin) * direction).sum(-1).clamp(min=0.0)
            s0 = torch.minimum(s0, length)
        else:
            origin = pos
            seg = sc.goal - pos
            length = seg.norm(dim=-1)
            direction = seg / length.clamp_min(1e-9)[..., None]
            s0 = torch.zeros_like(length)
        goal_pt = sc.goal
        if self.detour is not None:
            line_start = origin + s0[..., None] * direction if f.reference == "path" else None
            if world_v is None:
                world_v = to_world(sc.footprint, sc.state)
            used, aim_dir, target = self._detour_direction(sc, world_v, line_start, worlds)
            if used.any():
                # A blocked robot's reference starts at its position and heads for the aim point.
                goal_pt, origin, direction, s0, length = _from_position(
                    used, pos, aim_dir, target, (target - pos).norm(dim=-1),
                    goal_pt, origin, direction, s0, length)
        if self.escape is not None:
            esc, esc_aim = self.crowd_escape(sc, worlds)
            if esc.any():
                # A jammed robot heads for its way out's aim point, with its goal's length.
                to_aim = esc_aim - pos
                esc_dir = to_aim / to_aim.norm(dim=-1, keepdim=True).clamp_min(1e-9)
                goal_pt, origin, direction, s0, length = _from_position(
                    esc, pos, esc_dir, sc.goal, (sc.goal - pos).norm(dim=-1),
                    goal_pt, origin, direction, s0, length)
        remaining = (length - s0).clamp(min=0.0)
        v_ref = torch.full_like(length, lim.v_ref_mps)
        if f.ref_taper_m > 0:
            v_ref = v_ref * (remaining / f.ref_taper_m).clamp(max=1.0)
        heading = torch.atan2(direction[..., 1], direction[..., 0])
        heading = torch.where(length > 1e-9, heading, th)
        alpha = wrap_angle(heading - th)
        if f.ref_align_speed:
            scale = torch.cos(alpha) / math.cos(f.ref_align_free_rad)
            v_ref = v_ref * scale.clamp(0.0, 1.0)
        if f.ref_turn_cap:
            # Radius of the circle tangent to the heading through the goal: d / (2 |sin α|).
            d_goal = (goal_pt - pos).norm(dim=-1)
            cap = lim.w_max_radps * d_goal / (2.0 * torch.sin(alpha).abs()).clamp_min(1e-9)
            v_ref = torch.minimum(v_ref, cap)
        ks = torch.arange(0, t + 1, dtype=torch.float64)
        s = torch.minimum(s0[..., None] + ks * v_ref[..., None] * dt, length[..., None])  # (B,N,T+1)
        pts = origin[..., None, :] + s[..., None] * direction[..., None, :]
        if f.avoid_turn_rad > 0 and gsf is not None:
            heading = heading - f.avoid_turn_rad * self._moving_neighbor_ahead(sc, gsf)
        theta_ref = th + wrap_angle(heading - th)
        states = torch.cat([pts[..., 1:, :], theta_ref[..., None, None].expand(-1, -1, t, 1)], -1)
        v_k = (s[..., 1:] - s[..., :-1]) / dt
        controls = torch.stack([v_k, torch.zeros_like(v_k)], -1)
        return states, controls

    def _detour_direction(self, sc: Scene, world_v: torch.Tensor,
                          line_start: torch.Tensor | None = None,
                          worlds: torch.Tensor | None = None
                          ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(B, N) bool robots that need a detour, (B, N, 2) unit directions to their aim points and
        (B, N, 2) the (possibly shifted) goals their references end at. With ``worlds`` ((B,)
        bool) only those worlds are planned; the others repeat the previous call's answer."""
        stopped = sc.stopped
        pos = sc.state[..., :2]
        known = None if self.detour_options.sensing_range_m is None else self.seen.numpy()
        d_safe = self.params[..., 2]
        capped = torch.zeros_like(sc.stopped)
        if self.options.static_d_safe_stall_steps:  # a stalled robot plans for its static cap
            capped = capped | self.stalled
        if self.detour_options.detour_static_cap:  # ... and so does a robot near its goal
            capped = capped | self.near_goal(sc)
        if self.static_cap_m is not None:
            d_safe = torch.where(capped, d_safe.clamp(max=self.static_cap_m), d_safe)
        disc = sc.footprint.norm(dim=-1).amax(-1)  # circumscribed radius
        aim, target, used = self.detour.aim(
            pos.numpy(), sc.goal.numpy(), (disc + d_safe).numpy(),
            (~stopped).numpy(), stopped.numpy(), world_v.numpy(), sc.obstacle_geoms,
            None if line_start is None else line_start.numpy(),
            worlds=None if worlds is None else worlds.nonzero()[:, 0].tolist(), known=known,
            disc=disc.numpy())
        if worlds is not None:
            keep = ~worlds.numpy()
            last_aim, last_target, last_used = self.last_detour
            aim[keep], target[keep], used[keep] = last_aim[keep], last_target[keep], last_used[keep]
        narrow = self.detour.narrow.copy()
        if worlds is not None:
            narrow[keep] = self.last_narrow[keep]
        self.last_detour, self.last_narrow = (aim, target, used), narrow
        to_aim = torch.as_tensor(aim) - pos
        return (torch.as_tensor(used), to_aim / to_aim.norm(dim=-1, keepdim=True).clamp_min(1e-9),
                torch.as_tensor(target))

    def near_goal(self, sc: Scene) -> torch.Tensor:
        """(B, N) bool: robots within ``static_d_safe_range_m`` of their goals, where
        ``static_d_safe_m`` applies (every robot without a range)."""
        rng = self.options.static_d_safe_range_m
        if rng is None:
            return torch.ones_like(sc.stopped)
        return (sc.state[..., :2] - sc.goal).norm(dim=-1) < rng

    def neighbor_stopped(self, sc: Scene, neighbor: torch.Tensor) -> torch.Tensor:
        """``(B, N, K)`` whether each GSF neighbour slot holds an arrived or collided robot
        (False for padding; obstacle parts are checked by index, ``neighbor >= N``)."""
        b, n = self.b, self.n
        stopped = sc.stopped[:, None, :].expand(b, n, n)
        return torch.gather(stopped, 2, neighbor.clamp(0, n - 1)) & (neighbor >= 0) & (neighbor < n)

    def _moving_neighbor_ahead(self, sc: Scene, gsf: GSF) -> torch.Tensor:
        """``(B, N)`` 1.0 where a moving robot neighbour (any neighbour, parked robots and obstacle
        parts included, with ``avoid_turn_static``) is within range and in front."""
        b, n = self.b, self.n
        f = self.reference_options
        is_robot = (gsf.neighbor >= 0) & (gsf.neighbor < n)
        idx = gsf.neighbor.clamp(0, n - 1)  # (B, N, K)
        moving = ~self.neighbor_stopped(sc, gsf.neighbor)
        pos = sc.state[..., :2]
        head = torch.stack([torch.cos(sc.state[..., 2]), torch.sin(sc.state[..., 2])], -1)
        close = gsf.distance[..., 0] < f.avoid_turn_range_m
        if f.avoid_turn_static:
            # μ̄ points neighbour → ego, so a neighbour ahead has μ̄·heading < 0 (works for
            # obstacle parts, which have no centre state).
            ahead = (gsf.direction[..., 0, :] * head[:, :, None]).sum(-1) < 0
            return ((gsf.neighbor >= 0) & close & ahead).any(-1).double()
        nbr_pos = torch.gather(pos[:, None].expand(b, n, n, 2), 2, idx[..., None].expand(-1, -1, -1, 2))
        ahead = ((nbr_pos - pos[:, :, None]) * head[:, :, None]).sum(-1) > 0
        return (is_robot & moving & close & ahead).any(-1).double()

    # ------------------------------------------------------------------ observation
    def gsf(self, sc: Scene, robot_world: torch.Tensor, nominal_states: torch.Tensor,
            worlds: torch.Tensor | None = None) -> GSF:
        """Exact GSFs along the nominal trajectories (``robot_world`` (B, N, T+1, V, 2)); with
        ``worlds`` ((B,) bool) only those worlds are computed and the others repeat the last
        call's features."""
        f = self.options
        active = ~sc.stopped
        gsf = compute_gsf(robot_world, sc.footprint, nominal_states,
                          sc.obstacles if sc.n_obstacles else None,
                          active if worlds is None else active & worlds[:, None],
                          n_neighbors=f.n_neighbors, signed_overlap=f.signed_overlap,
                          visible=self.visible(sc.n_obstacles), backend=f.gsf_backend)
        if worlds is not None:
            last, w = self.last_gsf, worlds
            gsf = GSF(torch.where(w[:, None, None], gsf.neighbor, last.neighbor),
                      torch.where(w[:, None, None, None, None], gsf.direction, last.direction),
                      torch.where(w[:, None, None, None], gsf.distance, last.distance))
        return gsf

    def observe(self, sc: Scene, world_v: torch.Tensor | None = None,
                worlds: torch.Tensor | None = None, gsf_fn=None) -> dict:
        """Everything the controllers read beyond the raw state, for every world.

        Args:
            sc: the raw state; world_v: (B, N, V, 2) world vertices (computed if None);
            worlds: (B,) bool, partial training resets only: the worlds whose state changed
                since the last call (the others repeat its shapely and detour results);
            gsf_fn: optional perception model ``(robot_world, nominal_states, active) -> GSF``
                that replaces the exact GSFs (e.g. ``perturbations.py``'s noise).

        Returns:
            ``{"nominal": {...}, "reference": {...}, "gsf": {...}, "observation": {...},
            "mpc_params": ...}``: the ``"agents"`` entries of SPEC §8 (float32; int64 and bool
            where the key says so).
        """
        n = self.n
        f = self.options
        if worlds is not None and (gsf_fn is not None or self.last_gsf is None):
            worlds = None
        if world_v is None:
            world_v = to_world(sc.footprint, sc.state)
        nom_s, nom_u = self.nominal(sc)
        self.sense(sc)
        if f.static_d_safe_stall_steps:
            self.update_stall(sc, worlds)
        robot_world = to_world(sc.footprint[:, :, None], nom_s)
        if gsf_fn is not None:
            gsf = gsf_fn(robot_world, nom_s, ~sc.stopped)
        else:
            gsf = self.gsf(sc, robot_world, nom_s, worlds)
        self.last_gsf = gsf
        ref_s, ref_u = self.reference(sc, gsf, world_v, worlds)
        static = (gsf.neighbor >= n) | self.neighbor_stopped(sc, gsf.neighbor)
        if f.static_d_safe_range_m is not None:
            # With a range, only robots that near their goals see their static neighbours so.
            near = self.near_goal(sc)
            if f.static_d_safe_path_m is not None and self.detour is not None:
                # ... and robots whose detour path ahead takes a gap narrower than they plan for
                near = near | torch.as_tensor(self.last_narrow)
            if f.static_d_safe_stall_steps:
                near = near | self.stalled
            static = static & near[..., None]
        f32 = lambda x: x.to(torch.float32)
        obs_gsf = torch.cat([gsf.direction.permute(0, 1, 4, 2, 3), gsf.distance[:, :, None]], 2)
        obs_self = torch.cat([sc.velocity[..., :1], self.params], -1)
        return {
            "nominal": {"states": f32(nom_s), "controls": f32(nom_u)},
            "reference": {"states": f32(ref_s), "controls": f32(ref_u)},
            "gsf": {"neighbor": gsf.neighbor, "direction": f32(gsf.direction),
                    "distance": f32(gsf.distance), "static": static},
            "observation": {"gsf": f32(obs_gsf), "self": f32(obs_self)},
            "mpc_params": f32(self.params),
        }


__all__ = ["Perceiver", "Scene"]
