"""``BrakeGuard``: a discrete-time collision guard behind the MPC (``Formulation.guard``; ours).

The HOCBF terms of the MPC are soft (slack penalised by ρ_obs), and in crowds of three or more
robots they give way: at N = 25 most failures of the shipped controller were collisions. The guard
is an emergency-braking rule with a guarantee instead of a penalty. Each robot shares one intent,
its next command; the guard then lets a robot apply its command only if, for every step until it
could stand still again, the robot stays at least ``margin_m`` away from every other object
whatever that object does:

- **A_i** "go, then brake": robot i applies its command once (after the env's bounds and
  increment limits) and then brakes at the increment limits (v, ω → 0 by dv_max, dω_max per step);
- **B_i** "brake now": robot i brakes from its last applied control.

Robot i keeps its command iff A_i clears A_j and B_j of every other robot j, and every obstacle
part, at every step k = 1..L (L = steps to stand still from the fastest control, ``margin_m``
apart; stopped robots and obstacles are a fixed footprint). Otherwise it brakes (B_i). A robot that
reaches its goal region on the way stands there from then on (the env parks it).

Why this is safe: both robots of a pair either keep their command (A vs A: checked) or one brakes
(A vs B: checked) or both brake (B_i at t + 1 is the tail of what i did at t, so B vs B at t + 1
is a tail of a pair checked at t). By induction no two robots come closer than ``margin_m`` at the
control instants, as long as the first state had the brake-now trajectories apart; where it had not
(a spawn too close, a perturbed command), the guard still brakes every robot that would close in.
The guarantee holds for the env's model (unicycle, Δt steps, collisions checked at the steps,
the same limits and arrival radius: ``evaluate`` checks that). It does not cover a command the env
changes after the guard (uncompensated action delay; with ``compensate=True`` the guard runs
inside ``DelayCompensatedMPC``), training respawns, or a robot that ends a step within float
rounding of the arrival radius (the guard's "it parks here" and the env's can then disagree).

Geometry: bounding discs in torch select the (pair, step) entries that can be within the margin;
shapely measures those exactly (``shapely.distance`` of the footprints at both poses).
"""

from __future__ import annotations

import math

import numpy as np
import shapely
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from .. import keys as K
from ..config import RobotLimits
from ..geometry.polygon import to_world

GUARD = K.GUARD  # (1,) bool: the guard replaced the command by braking


def _brake_step(u: torch.Tensor, limits: RobotLimits) -> torch.Tensor:
    """One braking step from applied controls ``(..., 2)``: v, ω toward 0 by dv_max, dω_max."""
    step = torch.tensor([limits.dv_max_mps, limits.dw_max_radps], dtype=u.dtype)
    return u - torch.maximum(torch.minimum(u, step), -step)


def _unicycle(s: torch.Tensor, u: torch.Tensor, dt: float) -> torch.Tensor:
    th = s[..., 2]
    return s + dt * torch.stack((u[..., 0] * torch.cos(th), u[..., 0] * torch.sin(th), u[..., 1]), -1)


class BrakeGuard(TensorDictModuleBase):
    """Replaces a robot's command by braking when going on could bring it within ``margin_m`` of
    another robot or an obstacle part before it can stand still (see the module docstring).

    Reads (group ``"agents"``, batch ``(B, N)``; one world per row, all robots of a world together):
        ``state`` (B, N, 3) [m, m, rad], ``velocity`` (B, N, 2) last applied [m/s, rad/s],
        ``footprint`` (B, N, V, 2) body-frame vertices [m], ``goal`` (B, N, 2) [m],
        ``action`` (B, N, 2) the commands to guard, ``arrived`` / ``collided`` (B, N, 1) bool;
        ``("obstacles","vertices")`` (B, M, W, 2) world vertices, when the world has obstacles.

    Writes:
        ``action`` (B, N, 2): the command, or the first braking step where the guard intervened;
        ``("agents","guard")`` (B, N, 1) bool: where it intervened.
        Where it intervened, ``("agents","plan", "controls"/"states")`` become the braking plan,
        if present, so that a ``previous_plan`` nominal follows what the robot does.

    Args:
        limits: the robots' limits (the env's; the guard predicts with its bounds and Δt).
        margin_m: the clearance kept at every predicted step [m], >= 0.
        goal_tolerance_m: the env's arrival radius [m] (a robot inside it is parked by the env).
    """

    @classmethod
    def for_formulation(cls, formulation, limits: RobotLimits | None = None,
                        goal_tolerance_m: float = 0.3) -> list[BrakeGuard]:
        """``[BrakeGuard]`` where ``formulation.guard`` is set, else ``[]`` (pipeline stages)."""
        if not formulation.guard:
            return []
        return [cls(limits, margin_m=formulation.guard_margin_m, goal_tolerance_m=goal_tolerance_m)]

    def __init__(self, limits: RobotLimits | None = None, margin_m: float = 0.02,
                 goal_tolerance_m: float = 0.3):
        super().__init__()
        self.in_keys = [K.STATE, K.VELOCITY, K.FOOTPRINT, K.GOAL, K.ACTION, K.ARRIVED, K.COLLIDED]
        self.out_keys = [K.ACTION, GUARD]
        if not margin_m >= 0:
            raise ValueError(f"BrakeGuard: margin_m={margin_m} must be >= 0")
        if not goal_tolerance_m >= 0:
            raise ValueError(f"BrakeGuard: goal_tolerance_m={goal_tolerance_m} must be >= 0")
        self.limits = limits or RobotLimits()
        self.margin_m = float(margin_m)
        self.goal_tolerance_m = float(goal_tolerance_m)
        lim = self.limits
        # Steps that can move: the command, then braking until (0, 0); from the fastest control
        # the last moving step is the one before v reaches 0 (8 steps with the default limits).
        self.n_steps = max(math.ceil(max(lim.v_max_mps, -lim.v_min_mps) / lim.dv_max_mps),
                           math.ceil(lim.w_max_radps / lim.dw_max_radps))

    # ------------------------------------------------------------------ prediction
    def _rollout(self, s0, u0, goal, stopped) -> torch.Tensor:
        """States ``(B, N, L, 3)`` for k = 1..L: apply ``u0`` (applied controls), then brake.
        A robot frozen from the first state inside its goal region on, or ``stopped``."""
        lim, dt = self.limits, self.limits.dt_s
        states, s, u = [], s0, u0
        parked = stopped.clone()
        for _ in range(self.n_steps):
            s = torch.where(parked[..., None], s, _unicycle(s, u, dt))
            parked = parked | ((s[..., :2] - goal).norm(dim=-1) < self.goal_tolerance_m)
            states.append(s)
            u = _brake_step(u, lim)
        return torch.stack(states, -2)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        from ..envs.crowd_env import apply_command_limits

        # The geometry needs no gradient and runs on the CPU (shapely); a kept command keeps its
        # own (the MPC's) graph and device.
        state = tensordict.get(K.STATE).detach().cpu().to(torch.float64)
        if state.dim() != 3 or state.shape[-1] != 3:
            raise ValueError(f"BrakeGuard: {K.STATE} has shape {tuple(state.shape)}; expected "
                             "(B, N, 3), one world per row")
        b, n = state.shape[:2]
        vel = torch.nan_to_num(tensordict.get(K.VELOCITY).detach().cpu().to(torch.float64))
        foot = tensordict.get(K.FOOTPRINT).detach().cpu().to(torch.float64)
        goal = tensordict.get(K.GOAL).detach().cpu().to(torch.float64)
        action = tensordict.get(K.ACTION)
        # A non-finite command is predicted as 0 but passed on unchanged, so the env still
        # raises on it.
        cmd = torch.nan_to_num(action.detach().cpu().to(torch.float64))
        stopped = (tensordict.get(K.ARRIVED).reshape(b, n) | tensordict.get(K.COLLIDED).reshape(b, n)).cpu()
        active = ~stopped
        lim = self.limits

        go = apply_command_limits(cmd, vel, active, lim)
        brake = torch.where(active[..., None], _brake_step(vel, lim), torch.zeros_like(vel))
        traj_go = self._rollout(state, go, goal, stopped)  # (B, N, L, 3)
        traj_brake = self._rollout(state, brake, goal, stopped)
        unsafe = self._unsafe(tensordict, foot, traj_go, traj_brake, active)
        unsafe &= (go - brake).abs().amax(-1) > 0  # braking already: nothing to change

        unsafe = unsafe.to(action.device)
        out = torch.where(unsafe[..., None], brake.to(action), action)
        tensordict.set(K.ACTION, out)
        tensordict.set(GUARD, unsafe[..., None])
        if unsafe.any() and K.PLAN_CONTROLS in tensordict.keys(True):
            self._write_brake_plan(tensordict, state, vel, unsafe)
        return tensordict

    def _write_brake_plan(self, td, state, vel, unsafe):
        from .mpc import brake_controls, unicycle_rollout

        plan_u = td.get(K.PLAN_CONTROLS)
        T = plan_u.shape[-2]
        bu = brake_controls(vel, self.limits, T).to(plan_u.device)
        bs = unicycle_rollout(state, bu.cpu(), self.limits.dt_s).to(plan_u.device)
        m = unsafe[..., None, None]
        td.set(K.PLAN_CONTROLS, torch.where(m, bu.to(plan_u.dtype), plan_u))
        if K.PLAN_STATES in td.keys(True):
            plan_s = td.get(K.PLAN_STATES)
            td.set(K.PLAN_STATES, torch.where(m, bs.to(plan_s.dtype), plan_s))

    # ------------------------------------------------------------------ geometry
    def _unsafe(self, td, foot, traj_go, traj_brake, active) -> torch.Tensor:
        """(B, N) bool: A_i comes within the margin of A_j, B_j or an obstacle at some step."""
        b, n = traj_go.shape[:2]
        m = self.margin_m
        # Bounding disc of each footprint about its reference point.
        r = foot.norm(dim=-1).amax(-1)  # (B, N)
        unsafe = torch.zeros(b, n, dtype=torch.bool)
        # Robot-robot entries (b, i, j, k) of A_i against A_j, then against B_j, whose bounding
        # discs come within the margin; only those go to shapely.
        pos_go = traj_go[..., :2]  # (B, N, L, 2)
        cand = []
        for tr in (traj_go, traj_brake):
            d = (pos_go[:, :, None] - tr[:, None, :, :, :2]).norm(dim=-1)  # (B, N, N, L)
            near = d - r[:, :, None, None] - r[:, None, :, None] <= m
            near &= active[:, :, None, None]
            near &= ~torch.eye(n, dtype=torch.bool)[None, :, :, None]
            idx = near.nonzero()
            if len(idx):
                cand.append((idx, tr))
        shapes, pairs = [], []
        for idx, tr in cand:
            bi, i, j, k = idx.unbind(-1)
            pairs.append((bi, i))
            wa = to_world(foot[bi, i], traj_go[bi, i, k])
            wb = to_world(foot[bi, j], tr[bi, j, k])
            shapes.append((wa, wb))
        obstacles = td.get(K.OBSTACLE_VERTICES, None)
        if obstacles is not None and obstacles.shape[1]:
            ov = obstacles.detach().cpu().to(torch.float64)  # (B, M, W, 2)
            oc = ov.mean(-2)
            orad = (ov - oc[..., None, :]).norm(dim=-1).amax(-1)  # (B, M)
            d = (pos_go[:, :, None] - oc[:, None, :, None]).norm(dim=-1)  # (B, N, M, L)
            near = (d - r[:, :, None, None] - orad[:, None, :, None] <= m) & active[:, :, None, None]
            idx = near.nonzero()
            if len(idx):
                bi, i, j, k = idx.unbind(-1)
                pairs.append((bi, i))
                shapes.append((to_world(foot[bi, i], traj_go[bi, i, k]), ov[bi, j]))
        if not shapes:
            return unsafe
        wa = torch.cat([s[0] for s in shapes]).numpy()
        wb_list = [s[1] for s in shapes]
        width = max(x.shape[-2] for x in wb_list)
        wb = torch.cat([torch.cat([x, x[..., -1:, :].expand(*x.shape[:-2], width - x.shape[-2], 2)], -2)
                        for x in wb_list]).numpy()
        dist = shapely.distance(shapely.polygons(np.ascontiguousarray(wa)),
                                shapely.polygons(np.ascontiguousarray(wb)))
        bad = torch.as_tensor(dist <= m)
        flat = torch.cat([p[0] * n + p[1] for p in pairs])
        unsafe.view(-1)[flat[bad]] = True
        return unsafe
