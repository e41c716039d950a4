"""Shared plumbing of the velocity-obstacle baselines (ORCA, AVOCADO, VO-polytope).

Every baseline plans a holonomic (world-frame) velocity per robot; a differential-drive robot cannot
follow one directly, so :func:`holonomic_to_unicycle` turns it into (v, ω) with the usual heading
controller (issue 7): v = max(0, ‖v_h‖ cos Δθ), ω = Δθ / 0.2 s, zero below a minimum speed, then
the robot's limits and per-step increment bounds.

:class:`HolonomicBaseline` is the tensordict module all three derive from. It reads the env's keys,
flattens the leading env batch, hands a :class:`Scene` (numpy, float64) to the method's ``plan`` and
writes ``("agents","action")``. It also detects robots that were reset between calls (position jump),
so stateful methods can clear their per-robot memory.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from srl_mpc_tensordict.config import RobotLimits
from srl_mpc_tensordict.dynamics import wrap_angle
from srl_mpc_tensordict.keys import (
    ACTION,
    ARRIVED,
    COLLIDED,
    FOOTPRINT,
    GOAL,
    OBSTACLE_VERTICES,
    STATE,
    VELOCITY,
)


def holonomic_to_unicycle(
    v_h: np.ndarray,
    theta: np.ndarray,
    last: np.ndarray,
    limits: RobotLimits,
    min_speed_mps: float = 0.05,
    turn_time_s: float = 0.2,
) -> np.ndarray:
    """Heading controller: holonomic velocity → differential-drive command.

    Args:
        v_h: (..., 2) desired world-frame velocity [m/s].
        theta: (...,) current heading [rad].
        last: (..., 2) last applied (v [m/s], ω [rad/s]); the increment bounds are relative to it.
        limits: speed, turn-rate and per-step increment bounds.
        min_speed_mps: below this desired speed the target command is (0, 0) (no turning on the
            spot towards a direction that is mostly noise).
        turn_time_s: ω = Δθ / turn_time_s before clipping.

    Returns:
        (..., 2) command (v [m/s], ω [rad/s]); v ≥ 0 before the increment bound (forward only).
    """
    speed = np.linalg.norm(v_h, axis=-1)
    # Δθ > 0 when the desired direction lies counter-clockwise of the heading, so ω > 0 turns to it.
    dtheta = wrap_angle(np.arctan2(v_h[..., 1], v_h[..., 0]) - theta)
    moving = speed >= min_speed_mps
    v_target = np.where(moving, np.maximum(0.0, speed * np.cos(dtheta)), 0.0)
    w_target = np.where(moving, dtheta / turn_time_s, 0.0)
    v = np.clip(v_target, last[..., 0] - limits.dv_max_mps, last[..., 0] + limits.dv_max_mps)
    v = np.clip(v, limits.v_min_mps, limits.v_max_mps)
    w = np.clip(w_target, last[..., 1] - limits.dw_max_radps, last[..., 1] + limits.dw_max_radps)
    w = np.clip(w, -limits.w_max_radps, limits.w_max_radps)
    return np.stack([v, w], axis=-1)


def preferred_velocity(
    pos: np.ndarray, goal: np.ndarray, speed_mps: float, slow_radius_m: float
) -> np.ndarray:
    """Velocity towards the goal, capped at ``speed_mps`` and tapering linearly inside
    ``slow_radius_m`` so robots do not overshoot the 0.3 m arrival radius.

    Args:
        pos, goal: (..., 2) [m].
        speed_mps: cruise speed [m/s]; slow_radius_m: taper radius [m] (0 = no taper).

    Returns:
        (..., 2) preferred velocity [m/s].
    """
    delta = goal - pos
    dist = np.linalg.norm(delta, axis=-1, keepdims=True)
    scale = np.ones_like(dist) if slow_radius_m <= 0 else np.minimum(1.0, dist / slow_radius_m)
    return delta / np.maximum(dist, 1e-9) * speed_mps * scale


@dataclass
class Scene:
    """One call's observations, flattened to E envs × N robots, numpy float64.

    Attributes:
        pos: (E, N, 2) reference-point positions [m]. theta: (E, N) headings [rad].
        command: (E, N, 2) last applied (v, ω). vel: (E, N, 2) achieved world velocity
            v (cos θ, sin θ) [m/s], zero for static robots.
        goal: (E, N, 2) [m]. pref: (E, N, 2) preferred velocity [m/s], zero for static robots.
        footprint: (E, N, V, 2) body-frame CCW vertices [m]. world: (E, N, V, 2) world-frame.
        static: (E, N) bool, arrived (parked) or collided (stopped).
        obstacles: (E, M, V_o, 2) world-frame static convex parts (M may be 0).
        reset: (E, N) bool, robot was (re)spawned since the previous call.
    """

    pos: np.ndarray
    theta: np.ndarray
    command: np.ndarray
    vel: np.ndarray
    goal: np.ndarray
    pref: np.ndarray
    footprint: np.ndarray
    world: np.ndarray
    static: np.ndarray
    obstacles: np.ndarray
    reset: np.ndarray


def _check_shape(name: str, value: torch.Tensor, tail: tuple[int | None, ...], batch) -> None:
    ok = value.dim() >= len(tail) and tuple(value.shape[: value.dim() - len(tail)]) == tuple(batch)
    ok = ok and all(t is None or s == t for s, t in zip(value.shape[-len(tail) :], tail))
    if not ok:
        raise ValueError(
            f"{name}: shape {tuple(value.shape)} does not match (*batch={tuple(batch)}, {tail})"
        )


class HolonomicBaseline(TensorDictModuleBase):
    """Base of the velocity-obstacle baselines: keys in, (v, ω) out.

    Reads (group ``"agents"``, batch ``(*env_batch, n_robots)``): ``state`` (3,) x, y [m], θ [rad];
    ``velocity`` (2,) last applied v [m/s], ω [rad/s]; ``goal`` (2,) [m]; ``footprint`` (V, 2)
    body-frame CCW vertices [m]; ``arrived`` / ``collided`` (1,) bool; optionally the root key
    ``("obstacles","vertices")`` (*env_batch, M, V, 2) world-frame static parts. Writes
    ``("agents","action")`` (2,) = (v, ω) within ``limits`` (forward only, increment-bounded), zero
    for arrived or collided robots.

    Subclasses implement :meth:`plan` (Scene → (E, N, 2) holonomic velocities) and, when stateful,
    :meth:`reset_robots`.

    Args:
        limits: robot limits (default :class:`RobotLimits`).
        pref_speed_mps: preferred speed towards the goal [m/s].
        slow_radius_m: preferred speed tapers to 0 within this distance of the goal [m].
        min_speed_mps: heading controller dead band [m/s]. turn_time_s: ω = Δθ / turn_time_s.
        reset_jump_m: a robot whose position moved more than this in one call is treated as reset.
    """

    def __init__(
        self,
        limits: RobotLimits | None = None,
        *,
        pref_speed_mps: float = 1.0,
        slow_radius_m: float = 1.0,
        min_speed_mps: float = 0.05,
        turn_time_s: float = 0.2,
        reset_jump_m: float = 1.0,
    ):
        super().__init__()
        self.in_keys = [STATE, VELOCITY, GOAL, FOOTPRINT, ARRIVED, COLLIDED]
        self.out_keys = [ACTION]
        self.limits = limits if limits is not None else RobotLimits()
        for name, value in (
            ("pref_speed_mps", pref_speed_mps),
            ("turn_time_s", turn_time_s),
            ("reset_jump_m", reset_jump_m),
        ):
            if not value > 0:
                raise ValueError(f"{type(self).__name__}: {name}={value} must be > 0")
        for name, value in (("slow_radius_m", slow_radius_m), ("min_speed_mps", min_speed_mps)):
            if value < 0:
                raise ValueError(f"{type(self).__name__}: {name}={value} must be >= 0")
        self.pref_speed_mps = float(pref_speed_mps)
        self.slow_radius_m = float(slow_radius_m)
        self.min_speed_mps = float(min_speed_mps)
        self.turn_time_s = float(turn_time_s)
        self.reset_jump_m = float(reset_jump_m)
        self._prev_pos: np.ndarray | None = None

    def reset(self) -> None:
        """Forget all per-robot memory (call at every episode start)."""
        self._prev_pos = None
        self.reset_robots(None)

    def reset_robots(self, mask: np.ndarray | None) -> None:
        """Clear memory of robots where ``mask`` (E, N) is True (all when None); stateless here."""

    def plan(self, scene: Scene) -> np.ndarray:
        """Holonomic velocity (E, N, 2) [m/s] for every robot (static ones are ignored)."""
        raise NotImplementedError

    def scene(self, td: TensorDictBase) -> tuple[Scene, torch.Size]:
        """Read and validate the keys, flatten the env batch; also tracks resets."""
        state = td.get(STATE)
        if state.shape[-1:] != (3,) or state.dim() < 2:
            raise ValueError(f"{STATE}: shape {tuple(state.shape)} must be (*env_batch, N, 3)")
        batch = state.shape[:-1]
        for key, tail in ((VELOCITY, (2,)), (GOAL, (2,)), (FOOTPRINT, (None, 2))):
            _check_shape(str(key), td.get(key), tail, batch)
        for key in (ARRIVED, COLLIDED):
            value = td.get(key)
            if tuple(value.shape) not in (tuple(batch) + (1,), tuple(batch)):
                raise ValueError(f"{key}: shape {tuple(value.shape)} must be (*batch, 1)")
        n = batch[-1]

        def arr(key, tail):
            return td.get(key).detach().cpu().to(torch.float64).numpy().reshape(-1, n, *tail)

        s = arr(STATE, (3,))
        footprint = arr(FOOTPRINT, td.get(FOOTPRINT).shape[-2:])
        if footprint.shape[-2] < 3:
            raise ValueError(f"{FOOTPRINT}: V={footprint.shape[-2]} vertices, need >= 3")
        static = np.zeros(s.shape[:2], dtype=bool)
        for key in (ARRIVED, COLLIDED):
            static |= td.get(key).detach().cpu().numpy().reshape(s.shape[:2]).astype(bool)
        pos, theta = s[..., :2], s[..., 2]
        command = arr(VELOCITY, (2,))
        heading = np.stack([np.cos(theta), np.sin(theta)], axis=-1)
        vel = np.where(static[..., None], 0.0, command[..., :1] * heading)
        goal = arr(GOAL, (2,))
        pref = preferred_velocity(pos, goal, self.pref_speed_mps, self.slow_radius_m)
        pref = np.where(static[..., None], 0.0, pref)
        # Row vectors: world = fp @ R(θ)ᵀ + p, and R(θ)ᵀ has rows (cos, sin), (−sin, cos).
        rot_t = np.stack([heading, np.stack([-heading[..., 1], heading[..., 0]], -1)], -2)
        world = footprint @ rot_t + pos[..., None, :]
        obstacles = td.get(OBSTACLE_VERTICES, None)
        n_env = s.shape[0]
        if obstacles is None:
            obs = np.zeros((n_env, 0, 3, 2))
        else:
            if obstacles.dim() != len(batch) + 2 or obstacles.shape[-1] != 2:
                raise ValueError(
                    f"{OBSTACLE_VERTICES}: shape {tuple(obstacles.shape)} must be "
                    f"(*env_batch={tuple(batch[:-1])}, M, V, 2)"
                )
            obs = obstacles.detach().cpu().to(torch.float64).numpy()
            obs = obs.reshape(n_env, *obs.shape[-3:])
        reset = self._track(pos)
        scene = Scene(pos, theta, command, vel, goal, pref, footprint, world, static, obs, reset)
        return scene, batch

    def _track(self, pos: np.ndarray) -> np.ndarray:
        if self._prev_pos is None or self._prev_pos.shape != pos.shape:
            reset = np.ones(pos.shape[:2], dtype=bool)
        else:
            reset = np.linalg.norm(pos - self._prev_pos, axis=-1) > self.reset_jump_m
        self._prev_pos = pos.copy()
        if reset.all():
            self.reset_robots(None)
        elif reset.any():
            self.reset_robots(reset)
        return reset

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        scene, batch = self.scene(tensordict)
        v_h = self.plan(scene)
        action = holonomic_to_unicycle(
            v_h, scene.theta, scene.command, self.limits, self.min_speed_mps, self.turn_time_s
        )
        action = np.where(scene.static[..., None], 0.0, action)
        state = tensordict.get(STATE)
        out = torch.as_tensor(action.reshape(*batch, 2), dtype=state.dtype, device=state.device)
        tensordict.set(ACTION, out)
        return tensordict


def circumradius(footprint: np.ndarray) -> np.ndarray:
    """Radius [m] of the disc about the reference point (origin) holding each (…, V, 2) polygon."""
    return np.linalg.norm(footprint, axis=-1).max(axis=-1)
