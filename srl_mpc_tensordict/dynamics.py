"""The robots' dynamics, written once: the unicycle step, the command limits, braking, angle wrap.

The env steps its robots with these functions, and every stage that predicts a robot's motion
(the MPC's nominal and rollouts, the braking guard, delay compensation, the perception's nominal)
uses the same ones, so a prediction of the env's next state is the env's next state, bit for bit.

Units: positions [m], headings [rad], v [m/s], ω [rad/s], dt [s]. Tensors broadcast over any
leading batch shape (``...``).
"""

from __future__ import annotations

import math

import torch

from .config import RobotLimits


def wrap_angle(a):
    """Angles ``(...)`` [rad] wrapped into [−π, π) (a tensor, an array or a float)."""
    return (a + math.pi) % (2 * math.pi) - math.pi


def unwrap_sequence(theta0: torch.Tensor, seq: torch.Tensor) -> torch.Tensor:
    """Unwrap headings ``seq`` (B, T) [rad] so that seq[0] is within π of ``theta0`` (B,) and
    each next one within π of the last (the MPC's nominal headings).

    The step between two headings is wrapped as atan2(sin, cos), not with :func:`wrap_angle`:
    the two differ in the last bit near ±π, and the MPC's rollouts were measured with this one.
    """
    out, prev = [], theta0
    for k in range(seq.shape[-1]):
        d = seq[:, k] - prev
        prev = prev + torch.atan2(torch.sin(d), torch.cos(d))
        out.append(prev)
    return torch.stack(out, -1)


def unicycle_step(s: torch.Tensor, u: torch.Tensor, dt: float) -> torch.Tensor:
    """One forward-Euler step of paper eq. ``app_diff_drive``.

    Args:
        s: (..., 3) state [x m, y m, θ rad]; u: (..., 2) applied [v m/s, ω rad/s]; dt: step [s].

    Returns:
        (..., 3) the next state (θ not wrapped).
    """
    th = s[..., 2]
    return torch.stack(
        (s[..., 0] + dt * u[..., 0] * torch.cos(th), s[..., 1] + dt * u[..., 0] * torch.sin(th),
         th + dt * u[..., 1]),
        dim=-1,
    )


def unicycle_rollout(s0: torch.Tensor, U: torch.Tensor, dt: float) -> torch.Tensor:
    """Rollout of :func:`unicycle_step`. s0: (..., 3); U: (..., T, 2). Returns (..., T+1, 3)
    states s_0..s_T."""
    states = [s0]
    for k in range(U.shape[-2]):
        states.append(unicycle_step(states[-1], U[..., k, :], dt))
    return torch.stack(states, dim=-2)


def apply_command_limits(u: torch.Tensor, last: torch.Tensor, active: torch.Tensor,
                         limits: RobotLimits) -> torch.Tensor:
    """The control a robot actually applies for a command: bounds, then per-step increments
    relative to its last applied control, 0 for inactive robots.

    Args:
        u: (..., 2) commanded [v, ω] [m/s, rad/s]; last: (..., 2) last applied control;
        active: (...) bool; limits: the robots' limits.

    Returns:
        (..., 2) the applied [v, ω].
    """
    v = u[..., 0].clamp(limits.v_min_mps, limits.v_max_mps)
    w = u[..., 1].clamp(-limits.w_max_radps, limits.w_max_radps)
    v = torch.minimum(torch.maximum(v, last[..., 0] - limits.dv_max_mps),
                      last[..., 0] + limits.dv_max_mps)
    w = torch.minimum(torch.maximum(w, last[..., 1] - limits.dw_max_radps),
                      last[..., 1] + limits.dw_max_radps)
    applied = torch.stack((v, w), -1)
    return torch.where(active[..., None], applied, torch.zeros_like(applied))


def brake_step(u: torch.Tensor, limits: RobotLimits) -> torch.Tensor:
    """One braking step from applied controls ``(..., 2)``: v, ω toward 0 by dv_max, dω_max."""
    step = torch.tensor([limits.dv_max_mps, limits.dw_max_radps], dtype=u.dtype, device=u.device)
    return u - torch.maximum(torch.minimum(u, step), -step)


def brake_controls(last_control: torch.Tensor, limits: RobotLimits, horizon: int) -> torch.Tensor:
    """A braking plan: v and ω move toward 0 by at most dv_max / dω_max per step.

    Args:
        last_control: (..., 2) last applied [v, ω]; non-finite entries are read as 0.
        limits: robot limits.
        horizon: T.

    Returns:
        (..., T, 2) braking controls, clipped to the input bounds.
    """
    u = torch.nan_to_num(last_control, nan=0.0, posinf=0.0, neginf=0.0)
    out = []
    for _ in range(horizon):
        u = brake_step(u, limits)
        out.append(torch.stack((u[..., 0].clamp(limits.v_min_mps, limits.v_max_mps),
                                u[..., 1].clamp(-limits.w_max_radps, limits.w_max_radps)), -1))
    return torch.stack(out, dim=-2)


__all__ = ["apply_command_limits", "brake_controls", "brake_step", "unicycle_rollout", "unicycle_step",
           "unwrap_sequence", "wrap_angle"]
