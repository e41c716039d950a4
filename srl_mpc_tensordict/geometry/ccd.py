"""Continuous collision checks over one control step (SPEC §9), by conservative advancement.

The env integrates the unicycle with an Euler step: over one control period a robot's reference
point moves along the straight chord from its pose at t to its pose at t + Δt while its heading
turns linearly. That is the motion checked here (``pose = s0 + τ (s1 − s0)``, τ ∈ [0, 1]), for
robots and for the guard's predicted steps alike.

Why not dense sampling: samples can miss a contact between them (two thin robots crossing at
1.5 m/s pass 0.3 m per step), and a fine enough grid for every pair costs hundreds of shapely
calls. Conservative advancement (Mirtich's rule) is exact up to a stated tolerance instead:
every point of a body moves at most ``D = |p1 − p0| + |θ1 − θ0| · r`` per unit of τ (r: the
footprint's largest vertex distance from the reference point, which bounds every point of a
convex polygon), so the distance of a pair can shrink at most at rate ``D_a + D_b``. From a
distance d above the threshold h, no contact is possible before τ + (d − h) / (D_a + D_b); the
check jumps there and measures again (GEOS's distance, ``geos_distance.py``). It stops with a contact when the
distance is within ``tol`` of h, and with none when τ reaches 1. So:

- a contact (distance ≤ h at some τ) is never missed;
- a reported contact has a true minimum distance ≤ h + tol (``tol`` bounds the false contacts);
- every step that goes on advances τ by at least tol / (D_a + D_b), so a pair needs at most
  (D_a + D_b) / tol + 2 distance evaluations (≈ 400 for two robots at full speed and
  tol = 1 mm, a grazing pass); most pairs need one to three.

Bodies are given as body-frame vertices and start/end poses; a static polygon (an obstacle part,
world frame) is a body with the zero pose at both ends.
"""

from __future__ import annotations

import torch

from .geos_distance import polygon_distance
from .polygon import to_world


def motion_bound(body: torch.Tensor, s0: torch.Tensor, s1: torch.Tensor) -> torch.Tensor:
    """``(P,)`` largest distance any point of a body moves per unit τ over a chord step.

    Args:
        body: ``(P, V, 2)`` body-frame vertices [m]; s0, s1: ``(P, 3)`` poses at τ = 0 and 1.
    """
    radius = body.norm(dim=-1).amax(-1)
    return (s1[:, :2] - s0[:, :2]).norm(dim=-1) + (s1[:, 2] - s0[:, 2]).abs() * radius


def _pose(s0: torch.Tensor, s1: torch.Tensor, tau: torch.Tensor) -> torch.Tensor:
    return s0 + tau[:, None] * (s1 - s0)


def swept_contact(body_a: torch.Tensor, a0: torch.Tensor, a1: torch.Tensor,
                  body_b: torch.Tensor, b0: torch.Tensor, b1: torch.Tensor,
                  threshold: float = 0.0, tol: float = 1e-3, include_end: bool = True,
                  max_iter: int = 100_000) -> tuple[torch.Tensor, torch.Tensor]:
    """Whether each pair comes within ``threshold`` at some τ ∈ [0, 1] of a chord step.

    Args:
        body_a, body_b: ``(P, V, 2)`` / ``(P, W, 2)`` body-frame vertices [m] (padded polygons).
        a0, a1, b0, b1: ``(P, 3)`` poses x, y [m], θ [rad] at τ = 0 and τ = 1.
        threshold: the clearance that counts as contact [m] (0: touching; the guard: its margin).
        tol: distance slack [m] > 0: a pair closer than ``threshold + tol`` is reported (the
            bound on false contacts; it also bounds the number of evaluations, see the module
            docstring).
        include_end: also check τ = 1 (False when the caller checks the end poses itself).
        max_iter: a safety cap on the advancement loop; pairs still open then are reported as
            contacts (conservative; never reached with tol ≥ 1e-6 at robot speeds).

    Returns:
        hit ``(P,)`` bool and tau ``(P,)`` float64: the τ of the first evaluation within
        ``threshold + tol`` (1 where no contact).
    """
    if not tol > 0:
        raise ValueError(f"swept_contact: tol={tol} must be > 0")
    p = body_a.shape[0]
    f64 = torch.float64
    body_a, body_b = body_a.to(f64), body_b.to(f64)
    a0, a1, b0, b1 = a0.to(f64), a1.to(f64), b0.to(f64), b1.to(f64)
    rate = motion_bound(body_a, a0, a1) + motion_bound(body_b, b0, b1)  # (P,)
    tau = torch.zeros(p, dtype=f64)
    hit = torch.zeros(p, dtype=torch.bool)
    open_ = torch.ones(p, dtype=torch.bool)
    for _ in range(max_iter):
        idx = open_.nonzero()[:, 0]
        if not len(idx):
            break
        t = tau[idx]
        wa = to_world(body_a[idx], _pose(a0[idx], a1[idx], t)).numpy()
        wb = to_world(body_b[idx], _pose(b0[idx], b1[idx], t)).numpy()
        d = torch.as_tensor(polygon_distance(wa, wb))  # GEOS's, compiled
        close = d <= threshold + tol
        if not include_end:
            close &= t < 1.0
        hit[idx[close]] = True
        done = close | (t >= 1.0)
        r = rate[idx]
        nxt = torch.where(r > 0, t + (d - threshold) / r.clamp_min(1e-300), torch.full_like(t, 2.0))
        # A pair that does not move can only touch where it already is.
        nxt = torch.where(nxt >= 1.0, torch.ones_like(nxt), nxt)
        if not include_end:
            done |= nxt >= 1.0
        tau[idx] = torch.where(done, t, nxt)
        open_[idx[done]] = False
    else:
        hit |= open_
    tau = torch.where(hit, tau, torch.ones_like(tau))
    return hit, tau


def swept_discs_near(c0: torch.Tensor, c1: torch.Tensor, radius: torch.Tensor,
                     d0: torch.Tensor, d1: torch.Tensor, radius_d: torch.Tensor,
                     gap: float) -> torch.Tensor:
    """Broad phase: whether two bodies' swept discs over a chord step come within ``gap``.

    A body whose reference point moves from ``c0`` to ``c1`` stays inside the disc about the
    chord's midpoint of radius ``radius + |c1 − c0| / 2`` (``radius``: the footprint's largest
    vertex distance from the reference point). Shapes broadcast; returns a bool tensor.
    """
    mid_a, mid_b = 0.5 * (c0 + c1), 0.5 * (d0 + d1)
    ra = radius + 0.5 * (c1 - c0).norm(dim=-1)
    rb = radius_d + 0.5 * (d1 - d0).norm(dim=-1)
    return (mid_a - mid_b).norm(dim=-1) - ra - rb <= gap


__all__ = ["motion_bound", "swept_contact", "swept_discs_near"]
