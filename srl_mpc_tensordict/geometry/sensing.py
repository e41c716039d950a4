"""What a robot senses (SPEC §9): the other robots within ``sensing_range_m``.

One definition for every stage that reads other robots (GSF neighbours, the guard, the detour):
robot j is sensed by robot i when j's bounding disc (its largest vertex distance about its
reference point) comes within ``sensing_range_m`` of i's reference point,
``‖p_j − p_i‖ − r_j ≤ range``. Static obstacle parts are a known map and always sensed.
"""

from __future__ import annotations

import torch


def sensed_robots(pos: torch.Tensor, radius: torch.Tensor, range_m: float | None) -> torch.Tensor:
    """``(B, N, N)`` bool: robot j (last dim) is sensed by robot i (never itself).

    Args:
        pos: ``(B, N, 2)`` reference points [m]; radius: ``(B, N)`` bounding radii [m];
        range_m: the sensing range [m], or None for every robot of the world.
    """
    b, n = pos.shape[:2]
    eye = torch.eye(n, dtype=torch.bool, device=pos.device)[None]
    if range_m is None:
        return ~eye.expand(b, n, n)
    d = torch.cdist(pos, pos) - radius[:, None, :]
    return (d <= range_m) & ~eye


__all__ = ["sensed_robots"]
