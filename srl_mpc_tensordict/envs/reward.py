"""The per-robot reward: paper eq. ``rl_reward`` and our named extra terms (``RewardConfig``)."""

from __future__ import annotations

import math

import torch

from ..config import RewardConfig


def safety_barrier(rc: RewardConfig, nearest: torch.Tensor, d_safe) -> torch.Tensor:
    """The log-barrier of paper eq. ``rl_reward``: log(d_safe / d_near) / log(d_max / d_min),
    clipped to [0, 1], where the nearest object is closer than ``d_safe``.

    Args:
        nearest: (B, N) distance to the nearest object [m]; d_safe: (B, N) or a float [m].
    """
    d_near = nearest.clamp_max(1e6)
    ratio = torch.log(d_safe / d_near.clamp_min(rc.eps_d_m)) / math.log(rc.d_safe_max_m / rc.d_safe_min_m)
    return (d_near < d_safe) * ratio.clamp(0.0, 1.0)


def crowd_reward(rc: RewardConfig, *, arrived: torch.Tensor, collided: torch.Tensor,
                 active: torch.Tensor, nearest: torch.Tensor, d_safe,
                 progress_m: torch.Tensor, stalled: torch.Tensor) -> torch.Tensor:
    """(B, N) reward of one step.

    The paper's terms: + ``arrival`` on arriving, − ``collision`` on colliding, − ``step`` and
    − ``safe`` × :func:`safety_barrier` while active. Ours, each 0 by default: + ``progress`` per
    metre gained towards the goal (``progress_m``), − ``stall`` for a stalled robot and
    − ``world_stall`` for every active robot of a world with a stalled robot. The training-only
    timeout penalty is added by the env, which knows the step limit.

    Args:
        arrived, collided: (B, N) bool, this step's new arrivals and collisions;
        active: (B, N) bool, robots that drove this step; nearest: (B, N) [m];
        d_safe: the barrier's distance [m] ((B, N) or a float, see ``RewardConfig.barrier``);
        progress_m: (B, N) [m]; stalled: (B, N) bool.
    """
    reward = (rc.arrival * arrived - rc.collision * collided - rc.step * active
              - rc.safe * safety_barrier(rc, nearest, d_safe) * active)
    if rc.progress:
        reward = reward + rc.progress * progress_m * active
    if rc.stall or rc.world_stall:
        reward = (reward - rc.stall * stalled
                  - rc.world_stall * stalled.any(1, keepdim=True) * active)
    return reward


__all__ = ["crowd_reward", "safety_barrier"]
