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


# ---------------------------------------------------------------------------------- network
class RVOEncoder(torch.nn.Module):
    """The reference's shared encoder (``rl_rvo_nav`` ``policy/policy_rnn_ac.py``): a
    bidirectional GRU over the (most urgent first) neighbour features, the final hidden
    states of both directions summed, concatenated with the robot's own 6-vector, LayerNorm.

    The reference feeds each robot's neighbours as one sequence of their true length; here the
    batch is padded to ``keep`` and packed (``pack_padded_sequence``), so a robot's encoding
    does not depend on the padding. A robot with no neighbour reads one all-zero neighbour, as
    in the reference (``ir_gym.observation``: ``exter_obs = zeros(8)``).

    Shapes: own (..., 6), features (..., K, 8), mask (..., K) bool, valid entries first (as
    :func:`most_urgent` returns them) → (..., 6 + hidden).
    """

    def __init__(self, hidden: int = 256, own: int = 6):
        super().__init__()
        self.hidden, self.own = hidden, own
        self.gru = torch.nn.GRU(FEATURES, hidden, batch_first=True, bidirectional=True)
        self.norm = torch.nn.LayerNorm(own + hidden)

    def forward(self, own: torch.Tensor, features: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        from torch.nn.utils.rnn import pack_padded_sequence

        batch = own.shape[:-1]
        k = features.shape[-2]
        x = features.reshape(-1, k, FEATURES).to(own.dtype)
        valid = mask.reshape(-1, k)
        x = torch.where(valid[..., None], x, torch.zeros_like(x))  # no neighbour: one zero row
        lengths = valid.sum(-1).clamp_min(1)
        packed = pack_padded_sequence(x, lengths.cpu(), batch_first=True, enforce_sorted=False)
        _, h = self.gru(packed)  # (2, R, hidden): forward and backward final states
        out = torch.cat([own.reshape(-1, self.own), h.sum(0)], -1)
        return self.norm(out).reshape(*batch, self.own + self.hidden)


class RVOActorCritic(torch.nn.Module):
    """Actor 262→256→256→2 (tanh mean, state-independent log-std, init −1) and critic
    262→256→256→1 on one shared :class:`RVOEncoder` (the reference's sizes; ReLU as there).

    ``forward(own, features, mask)`` → (mean (..., 2) in [−1, 1], std (..., 2), value (..., 1)).
    """

    def __init__(self, hidden: int = 256, own: int = 6, log_std: float = -1.0):
        super().__init__()
        self.encoder = RVOEncoder(hidden, own)
        width = own + hidden
        mlp = lambda out: torch.nn.Sequential(torch.nn.Linear(width, 256), torch.nn.ReLU(),
                                              torch.nn.Linear(256, 256), torch.nn.ReLU(),
                                              torch.nn.Linear(256, out))
        self.actor, self.critic = mlp(2), mlp(1)
        self.log_std = torch.nn.Parameter(torch.full((2,), float(log_std)))

    def forward(self, own, features, mask):
        z = self.encoder(own, features, mask)
        mean = torch.tanh(self.actor(z))
        return mean, self.log_std.exp().expand_as(mean), self.critic(z)


def omni_command(velocity: torch.Tensor, increment: torch.Tensor, training: bool = True,
                 acceleration: float = 0.5, v_max_mps: float = 1.5) -> torch.Tensor:
    """The reference's action (``multi_ppo.training_loop``): the omni command
    v + ``acceleration``·a while training (``ir_gym``'s ``acceler`` 0.5), v + a at test (SPEC
    §11), each component clipped at ±``v_max_mps`` (its ``vxmax`` / ``vymax`` 1.5 m/s). The
    reference also rounds to 0.01; we do not. velocity, increment: (..., 2) [m/s]."""
    cmd = velocity + (acceleration if training else 1.0) * increment
    return cmd.clamp(-v_max_mps, v_max_mps)
