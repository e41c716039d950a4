"""RL-RVO's observation (Han et al. 2022; reference: ``hanruihua/rl_rvo_nav``,
``gym_env/envs/rvo_inter.py`` and ``reciprocal_vel_obs.py``, read from their code): the RVO
features of each neighbour, batched in torch (the reference loops over neighbours in Python).

Per neighbour j within the neighbour region, an 8-vector
``[apex_x, apex_y, cos θ_l, sin θ_l, cos θ_r, sin θ_r, d_j − r_j, 1 / (t_col + 0.2)]``:

- the apex is (v + v_j)/2 for a moving neighbour (RVO) and v_j for a static one (VO);
- θ_l, θ_r are the cone's edges, the direction to j ± asin((r + r_j) / d_j) (d_j clamped to
  r + r_j when they overlap);
- d_j is the centre distance;
- t_col is the time to collision of the evaluated velocity ``action`` if it lies inside the cone
  and t_col < ``ctime_threshold`` (5 s), else ∞; for RVO the relative velocity is
  2·action − v_j − v, for VO action − v_j.

Adaptations (ours): every neighbour is a disc (robots and obstacle parts with their circumscribed
radius; the reference also has line obstacles), and the observation keeps the ``keep`` most
urgent, the reference's order (largest 1/(t_col + 0.2) first, then the smallest distance).

Shapes: ``...`` any batch; H the padded neighbour count. ``ego`` rows ``(x, y, vx, vy, r)``,
``neighbors`` rows ``(x, y, vx, vy, r)``, world frame [m, m/s].
"""

from __future__ import annotations

import math

import torch

FEATURES = 8


def time_to_collision(rel_p: torch.Tensor, rel_v: torch.Tensor, radius: torch.Tensor) -> torch.Tensor:
    """The reference's ``cal_exp_tim``: the first t ≥ 0 with ‖rel_p + t·rel_v‖ = radius; 0 when
    already within it, ∞ when never.

    Args:
        rel_p: (..., 2) position of A relative to B [m]; rel_v: (..., 2) velocity of A relative to
            the motion the cone is built for [m/s]; radius: (...) r_A + r_B [m].
    """
    a = (rel_v ** 2).sum(-1)
    b = 2 * (rel_p * rel_v).sum(-1)
    c = (rel_p ** 2).sum(-1) - radius ** 2
    disc = b ** 2 - 4 * a * c
    root = torch.sqrt(disc.clamp_min(0))
    safe_a = torch.where(a > 0, a, torch.ones_like(a))
    t1, t2 = (-b + root) / (2 * safe_a), (-b - root) / (2 * safe_a)
    inf = torch.full_like(a, math.inf)
    t1 = torch.where(t1 >= 0, t1, inf)
    t2 = torch.where(t2 >= 0, t2, inf)
    t = torch.where((disc <= 0) | (a <= 0), inf, torch.minimum(t1, t2))
    return torch.where(c <= 0, torch.zeros_like(t), t)


def _wrap(a: torch.Tensor) -> torch.Tensor:
    # the reference's wraptopi: one 2π shift (enough for a sum of two angles in [−π, π])
    a = torch.where(a > math.pi, a - 2 * math.pi, a)
    return torch.where(a < -math.pi, a + 2 * math.pi, a)


def rvo_features(ego: torch.Tensor, neighbors: torch.Tensor, action: torch.Tensor | None = None,
                 ctime_threshold: float = 5.0) -> dict[str, torch.Tensor]:
    """Every neighbour's RVO features (the reference's ``config_vo_circle2``).

    Args:
        ego: (..., 5); neighbors: (..., H, 5); action: (..., 2) the velocity judged against the
            cones (None = 0, as in the reference's observation); ctime_threshold: [s].

    Returns:
        ``features`` (..., H, 8), ``in_cone`` (..., H) bool (the action inside the cone with
        t_col below the threshold), ``t_col`` (..., H) [s] (∞ outside), ``collision`` (..., H)
        bool (the discs overlap), ``distance`` (..., H) d_j − r_j [m].
    """
    if ego.shape[-1] != 5 or neighbors.shape[-1] != 5 or ego.shape[:-1] != neighbors.shape[:-2]:
        raise ValueError(f"rvo_features: ego {tuple(ego.shape)} must be (..., 5) and neighbors "
                         f"{tuple(neighbors.shape)} (..., H, 5) with the same batch")
    if action is None:
        action = torch.zeros(*ego.shape[:-1], 2, dtype=ego.dtype)
    e = ego.unsqueeze(-2)
    p, v, r = e[..., 0:2], e[..., 2:4], e[..., 4]
    q, w, rj = neighbors[..., 0:2], neighbors[..., 2:4], neighbors[..., 4]
    act = action.unsqueeze(-2)
    d = (q - p).norm(dim=-1)
    collision = d <= r + rj
    d_c = torch.where(collision, r + rj, d)
    centre = torch.atan2(q[..., 1] - p[..., 1], q[..., 0] - p[..., 0])
    half = torch.asin(((r + rj) / d_c).clamp(max=1.0))
    left, right = _wrap(centre + half), _wrap(centre - half)
    static = (w == 0).all(-1)
    apex = torch.where(static[..., None], w, (v + w) / 2)
    rel_v = torch.where(static[..., None], act - w, 2 * act - w - v)
    # Inside the cone: the reference's between_vector (left × rel ≤ 0 and right × rel ≥ 0).
    rel = act - apex
    cross = lambda ang: torch.cos(ang) * rel[..., 1] - torch.sin(ang) * rel[..., 0]
    inside = (cross(left) <= 0) & (cross(right) >= 0)
    t = time_to_collision(p - q, rel_v, r + rj)
    in_cone = inside & (t < ctime_threshold)
    t = torch.where(in_cone, t, torch.full_like(t, math.inf))
    dist = d - rj
    feats = torch.stack([apex[..., 0], apex[..., 1], torch.cos(left), torch.sin(left),
                         torch.cos(right), torch.sin(right), dist, 1.0 / (t + 0.2)], -1)
    return {"features": feats, "in_cone": in_cone, "t_col": t, "collision": collision,
            "distance": dist}


def most_urgent(features: torch.Tensor, mask: torch.Tensor, keep: int = 5
                ) -> tuple[torch.Tensor, torch.Tensor]:
    """The ``keep`` most urgent neighbours: largest 1/(t_col + 0.2), then smallest distance
    (the reference's sort); padding (``mask`` False) last.

    Args:
        features: (..., H, 8); mask: (..., H) bool.

    Returns:
        (..., keep, 8) features (zeros where fewer) and (..., keep) mask.
    """
    h = features.shape[-2]
    urgency = torch.where(mask, features[..., 7], torch.full_like(features[..., 7], -math.inf))
    dist = torch.where(mask, features[..., 6], torch.full_like(features[..., 6], math.inf))
    # Lexicographic (urgency desc, distance asc) by two stable sorts.
    order = torch.argsort(dist, dim=-1, stable=True)
    order = torch.gather(order, -1, torch.argsort(torch.gather(-urgency, -1, order), dim=-1,
                                                   stable=True))
    if keep > h:
        pad = keep - h
        features = torch.cat([features, features.new_zeros(*features.shape[:-2], pad, 8)], -2)
        mask = torch.cat([mask, mask.new_zeros(*mask.shape[:-1], pad)], -1)
        order = torch.cat([order, torch.arange(h, keep).expand(*order.shape[:-1], pad)], -1)
    order = order[..., :keep]
    out = torch.gather(features, -2, order[..., None].expand(*order.shape, 8))
    m = torch.gather(mask, -1, order)
    return torch.where(m[..., None], out, torch.zeros_like(out)), m
