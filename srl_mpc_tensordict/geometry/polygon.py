"""Convex polygon footprints: validation, the IR-SIM-style generator, world transforms, support functions.

No TorchRL here. Polygons are ``(n, 2)`` arrays of body-frame vertices in metres, counter-clockwise,
centred at the robot's reference point. Batched footprints are padded to ``V`` vertices by repeating the
last vertex (this leaves the polygon, its area and its support function unchanged).
"""

from __future__ import annotations

import math

import numpy as np
import torch

_EPS_CROSS = 1e-9


def validate_polygon(vertices, name: str = "polygon") -> np.ndarray:
    """Check a convex polygon and return it as a float64 ``(n, 2)`` array.

    Args:
        vertices: ``(n, 2)`` array-like, counter-clockwise [m].
        name: how the polygon is called in error messages (e.g. ``"robot 3 footprint"``).

    Raises:
        ValueError: fewer than 3 vertices, wrong shape, non-finite values, clockwise order,
            non-strictly-convex (collinear or reflex) vertices, or zero area.
    """
    v = np.asarray(vertices, dtype=np.float64)
    if v.ndim != 2 or v.shape[1] != 2:
        raise ValueError(f"{name}: vertices must have shape (n, 2), got {v.shape}")
    if v.shape[0] < 3:
        raise ValueError(f"{name}: needs >= 3 vertices, got {v.shape[0]}")
    if not np.isfinite(v).all():
        raise ValueError(f"{name}: vertices must be finite, got {v.tolist()}")
    area = 0.5 * float(np.sum(v[:, 0] * np.roll(v[:, 1], -1) - np.roll(v[:, 0], -1) * v[:, 1]))
    if abs(area) < 1e-9:
        raise ValueError(f"{name}: degenerate polygon with zero area ({v.tolist()})")
    if area < 0:
        raise ValueError(f"{name}: vertices must be counter-clockwise (signed area {area:.4g} < 0)")
    e = np.roll(v, -1, axis=0) - v
    cross = e[:, 0] * np.roll(e, -1, axis=0)[:, 1] - e[:, 1] * np.roll(e, -1, axis=0)[:, 0]
    bad = np.nonzero(cross <= _EPS_CROSS)[0]
    if bad.size:
        raise ValueError(
            f"{name}: not strictly convex at vertex {int((bad[0] + 1) % len(v))} "
            f"(turn {cross[bad[0]]:.3g}; every turn must be a strict left turn)"
        )
    return v


def random_polygon(
    rng: np.random.Generator,
    num_vertices_range: tuple[int, int] = (4, 9),
    avg_radius_range: tuple[float, float] = (0.1, 0.4),
    irregularity_range: tuple[float, float] = (0.1, 1.0),
    max_tries: int = 100,
) -> np.ndarray:
    """Random convex polygon as IR-SIM's ``random_generate_polygon`` with spikeyness 0.

    n vertices uniform in ``num_vertices_range`` (inclusive), average radius and irregularity
    uniform; angle steps U(2π/n ± irr·2π/n) renormalised to 2π from a random start angle, CCW.
    With spikeyness 0 every vertex lies on the circle of the average radius, so the polygon is
    convex; a draw whose turn is numerically straight is redrawn.

    Returns:
        ``(n, 2)`` float64 body-frame vertices [m], CCW, centred at the circle centre.
    """
    for _ in range(max_tries):
        n = int(rng.integers(num_vertices_range[0], num_vertices_range[1] + 1))
        radius = float(rng.uniform(*avg_radius_range))
        irr = float(rng.uniform(*irregularity_range)) * 2 * math.pi / n
        steps = rng.uniform(2 * math.pi / n - irr, 2 * math.pi / n + irr, size=n)
        steps = steps / (steps.sum() / (2 * math.pi))
        start = rng.uniform(0, 2 * math.pi)
        angles = start + np.concatenate([[0.0], np.cumsum(steps[:-1])])
        v = radius * np.stack([np.cos(angles), np.sin(angles)], axis=1)
        try:
            return validate_polygon(v)
        except ValueError:
            continue
    raise RuntimeError(f"random_polygon: no strictly convex draw in {max_tries} tries")


def pad_polygons(polygons: list[np.ndarray], num_vertices: int | None = None) -> np.ndarray:
    """Stack polygons into ``(P, V, 2)``, repeating each polygon's last vertex up to V."""
    v_max = max(len(p) for p in polygons) if num_vertices is None else num_vertices
    out = np.empty((len(polygons), v_max, 2))
    for i, p in enumerate(polygons):
        if len(p) > v_max:
            raise ValueError(f"polygon {i} has {len(p)} vertices > V={v_max}")
        out[i, : len(p)] = p
        out[i, len(p) :] = p[-1]
    return out


def circumradius(vertices: torch.Tensor) -> torch.Tensor:
    """Largest vertex distance from the reference point: ``(..., V, 2) -> (...)`` [m]."""
    return vertices.norm(dim=-1).amax(dim=-1)


def rotation_matrix(theta: torch.Tensor) -> torch.Tensor:
    """R(θ) of paper eq. app_rotation_matrix: ``(...) -> (..., 2, 2)``."""
    c, s = torch.cos(theta), torch.sin(theta)
    return torch.stack([torch.stack([c, -s], -1), torch.stack([s, c], -1)], -2)


def to_world(vertices: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
    """Z(s) = R(θ) z + p for body-frame vertices.

    Args:
        vertices: ``(..., V, 2)`` body frame [m].
        state: ``(..., 3)`` x, y [m], θ [rad]; broadcast against ``vertices[..., 0, 0]``.

    Returns:
        ``(..., V, 2)`` world-frame vertices [m].
    """
    c = torch.cos(state[..., 2])[..., None]
    s = torch.sin(state[..., 2])[..., None]
    x = vertices[..., 0] * c - vertices[..., 1] * s + state[..., None, 0]
    y = vertices[..., 0] * s + vertices[..., 1] * c + state[..., None, 1]
    return torch.stack([x, y], dim=-1)


def support_function_polygon(vertices: torch.Tensor, xi: torch.Tensor) -> torch.Tensor:
    """σ_poly(ξ) = max_a v_aᵀ ξ (paper eq. app_support_function_examples).

    Args:
        vertices: ``(..., V, 2)`` [m]; xi: ``(..., 2)``.

    Returns:
        ``(...)`` support value [m·|ξ|].
    """
    return (vertices * xi[..., None, :]).sum(-1).amax(-1)


def support_function_circle(radius: torch.Tensor, xi: torch.Tensor) -> torch.Tensor:
    """σ_circle(ξ) = r‖ξ‖ for a body-centred disc: radius ``(...)``, xi ``(..., 2)`` -> ``(...)``."""
    return radius * xi.norm(dim=-1)


def separation_along(
    mu: torch.Tensor,
    ego_vertices: torch.Tensor,
    ego_state: torch.Tensor,
    other_vertices_world: torch.Tensor,
) -> torch.Tensor:
    """Φ(μ) of paper eq. dual_distance: signed separation of two convex sets along unit μ.

    Φ(μ) = μᵀ(p_i − p_j) − σ_Ci(−R_iᵀμ) − σ_Cj(R_jᵀμ); evaluated with the neighbour already in the
    world frame (σ of its world vertices about its own reference point is the same quantity written
    with world coordinates, so p_j cancels): Φ(μ) = min_a μᵀ v_i,a(world) − max_b μᵀ v_j,b(world).

    Args:
        mu: ``(..., 2)`` unit direction, neighbour → ego.
        ego_vertices: ``(..., V, 2)`` body frame; ego_state: ``(..., 3)``.
        other_vertices_world: ``(..., W, 2)`` world frame.

    Returns:
        ``(...)`` Φ(μ) [m]; equals the distance at the optimal μ, negative when the sets overlap
        along μ.
    """
    rot_t_mu = torch.einsum("...ji,...j->...i", rotation_matrix(ego_state[..., 2]), mu)
    sigma_i = support_function_polygon(ego_vertices, -rot_t_mu)
    proj_j = (other_vertices_world * mu[..., None, :]).sum(-1).amax(-1)
    return (mu * ego_state[..., :2]).sum(-1) - sigma_i - proj_j


def circle_gsf(
    center_i: torch.Tensor, radius_i: torch.Tensor, center_j: torch.Tensor, radius_j: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Closed-form GSF of two discs: unit μ (j → i) ``(..., 2)`` and signed distance ``(...)`` [m]."""
    diff = center_i - center_j
    norm = diff.norm(dim=-1, keepdim=True)
    mu = torch.where(norm > 1e-12, diff / norm.clamp_min(1e-12), torch.tensor([1.0, 0.0]).to(diff))
    return mu, norm[..., 0] - radius_i - radius_j
