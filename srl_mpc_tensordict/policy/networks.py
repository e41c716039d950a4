"""The SRL-MPC parameter policy networks (paper Fig. neural_network, SPEC §5).

Observation per robot: the GSF image ``("agents","observation","gsf")`` (3, K, T) — channels
(μ̄_x, μ̄_y, d̄ [m]) over the neighbour × horizon grid — and the self observation
``("agents","observation","self")`` (4,) = [v (m/s), w_p, w_u, d_safe (m)].
"""

from __future__ import annotations

import torch
from torch import nn

FEATURE_DIM = 32  # CNN feature; + 4 self inputs = 36 (paper Table rl_parameters)
HIDDEN_DIM = 64
LOG_SCALE_MIN, LOG_SCALE_MAX = -5.0, 0.0


class GSFEncoder(nn.Module):
    """Shared encoder: GSF image → Conv 3→16 (3×3, pad 1) + ReLU → Conv 16→32 (3×3, pad 1) + ELU →
    adaptive max-pool → Linear + LayerNorm (32), concatenated with the self observation.

    Shapes: ``gsf`` (*B, 3, K, T), ``self_obs`` (*B, 4) → (*B, 36).
    """

    def __init__(self, feature_dim: int = FEATURE_DIM):
        super().__init__()
        self.conv = nn.Sequential(
            nn.Conv2d(3, 16, 3, padding=1), nn.ReLU(),
            nn.Conv2d(16, 32, 3, padding=1), nn.ELU(),
            nn.AdaptiveMaxPool2d(1), nn.Flatten(),
        )
        self.proj = nn.Sequential(nn.Linear(32, feature_dim), nn.LayerNorm(feature_dim))
        self.out_dim = feature_dim + 4

    def forward(self, gsf: torch.Tensor, self_obs: torch.Tensor) -> torch.Tensor:
        if gsf.shape[-3] != 3 or self_obs.shape[-1] != 4 or gsf.shape[:-3] != self_obs.shape[:-1]:
            raise ValueError(f"GSFEncoder: gsf {tuple(gsf.shape)} must be (*B, 3, K, T) and self "
                             f"{tuple(self_obs.shape)} must be (*B, 4) with the same *B")
        lead = gsf.shape[:-3]
        x = self.conv(gsf.reshape(-1, *gsf.shape[-3:]))
        feat = self.proj(x).reshape(*lead, -1)
        return torch.cat([feat, self_obs], -1)


class ActorHead(nn.Module):
    """Actor 36 → 64 → 6: location (3) and scale (3) of the pre-tanh Gaussian over Δλ.

    The log-scale is clamped to [−5, 0] (paper Table rl_parameters); returns ``(loc, scale)``.
    """

    def __init__(self, in_dim: int = FEATURE_DIM + 4, hidden: int = HIDDEN_DIM,
                 init_log_scale: float = -1.0):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(in_dim, hidden), nn.Tanh(), nn.Linear(hidden, 6))
        # Start at "no change" (loc 0 → Δλ = 0 at the mode, the bounds being symmetric) with
        # moderate exploration (scale e^init_log_scale on the tanh pre-image).
        nn.init.zeros_(self.net[-1].weight)
        with torch.no_grad():
            self.net[-1].bias.copy_(torch.tensor([0.0] * 3 + [float(init_log_scale)] * 3))

    def forward(self, feature: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        loc, log_scale = self.net(feature).chunk(2, -1)
        return loc, log_scale.clamp(LOG_SCALE_MIN, LOG_SCALE_MAX).exp()


class CriticHead(nn.Module):
    """Critic 36 → 64 (LeakyReLU, LayerNorm) → 1 state value."""

    def __init__(self, in_dim: int = FEATURE_DIM + 4, hidden: int = HIDDEN_DIM):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(in_dim, hidden), nn.LeakyReLU(), nn.LayerNorm(hidden),
                                 nn.Linear(hidden, 1))

    def forward(self, feature: torch.Tensor) -> torch.Tensor:
        return self.net(feature)
