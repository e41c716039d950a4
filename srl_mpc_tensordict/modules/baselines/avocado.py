"""AVOCADO baseline: ORCA with per-neighbour cooperation from opinion dynamics.

Martinez-Baselga et al., "AVOCADO: Adaptive Optimal Collision Avoidance driven by Opinion",
T-RO 2025. Written from the equations in issue 7 (the reference code is AGPL and was not used):

    attention   η_ij ← (1 − δ) η_ij + δ tanh(κ / τ_ij)       τ_ij: time to collision [s]
    evidence    α̂_ij = tanh(ε (‖proj_u Δv_j‖ / ‖u_ij‖ − 0.5))  u_ij: last step's ORCA u,
                                                               Δv_j: neighbour's velocity change
    opinion     α_ij ← α_ij + Δt (−d α_ij + d η_ij tanh(a α_ij + c α̂_ij) + b) + noise
    responsibility of i for pair (i, j) = 1 − clip((α_ij + 1) / 2, 0, 1)   (ORCA: ½ for α = 0)

A neighbour that takes half of the avoidance keeps α near 0 (ORCA); one that ignores robot i drives
α towards −1, so robot i takes (almost) all of it. Parked or stopped robots and static obstacle parts
(as their circumscribed discs) are known not to react: i takes full responsibility for them.
"""

from __future__ import annotations

import numpy as np

from srl_mpc_tensordict.config import RobotLimits
from srl_mpc_tensordict.modules.baselines.heading import HolonomicBaseline, Scene, circumradius
from srl_mpc_tensordict.modules.baselines.orca import dedupe_ring, orca_velocities


def disc_time_to_collision(rel_p: np.ndarray, rel_v: np.ndarray, comb: np.ndarray) -> np.ndarray:
    """Time [s] until two discs touch at constant velocity (0 if overlapping, inf if never).

    Args:
        rel_p: (..., 2) p_j − p_i [m]. rel_v: (..., 2) v_i − v_j [m/s]. comb: (...,) r_i + r_j [m].
    """
    a = (rel_v**2).sum(-1)
    b = (rel_p * rel_v).sum(-1)
    c = (rel_p**2).sum(-1) - comb**2
    disc = b * b - a * c
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (b - np.sqrt(np.maximum(disc, 0.0))) / a
    t = np.where((disc > 0.0) & (a > 1e-12) & (b > 0.0), t, np.inf)
    return np.where(c <= 0.0, 0.0, t)


class AvocadoController(HolonomicBaseline):
    """AVOCADO (ORCA + opinion-dynamics responsibilities) → heading controller.

    State per (env, robot i, neighbour j): attention η, opinion α, last ORCA u and the neighbours'
    last velocities; it is sized by the batch shape and cleared by :meth:`reset`, for a robot whose
    position jumps more than ``reset_jump_m`` in one call, or when the batch shape changes. Keys:
    see :class:`HolonomicBaseline`.

    Args:
        limits: robot limits. radius_margin_m: added to the circumscribed radius [m].
        a, c, d, kappa, epsilon, delta, b: opinion-dynamics constants (paper defaults).
        noise: standard deviation of the Gaussian term of each opinion update (breaks ties between
            symmetric robots). seed: seed of that noise (``numpy.random.Generator``).
        neighbor_dist_m, max_neighbors, time_horizon_s, max_speed_mps: ORCA settings as in
            :class:`~srl_mpc_tensordict.modules.baselines.orca.OrcaController`.
        **kwargs: see :class:`HolonomicBaseline`.
    """

    def __init__(
        self,
        limits: RobotLimits | None = None,
        *,
        radius_margin_m: float = 0.1,
        a: float = 0.3,
        c: float = 0.7,
        d: float = 2.0,
        kappa: float = 14.15,
        epsilon: float = 3.22,
        delta: float = 0.57,
        b: float = 0.0,
        noise: float = 1e-4,
        seed: int = 0,
        evidence_gate: bool = False,
        neighbor_dist_m: float = 15.0,
        max_neighbors: int | None = None,
        time_horizon_s: float = 0.5,
        max_speed_mps: float | None = None,
        **kwargs,
    ):
        super().__init__(limits, **kwargs)
        if not 0.0 < delta <= 1.0:
            raise ValueError(f"AvocadoController: delta={delta} must be in (0, 1]")
        for name, value in (("noise", noise), ("radius_margin_m", radius_margin_m)):
            if value < 0:
                raise ValueError(f"AvocadoController: {name}={value} must be >= 0")
        for name, value in (
            ("neighbor_dist_m", neighbor_dist_m),
            ("time_horizon_s", time_horizon_s),
        ):
            if not value > 0:
                raise ValueError(f"AvocadoController: {name}={value} must be > 0")
        self.radius_margin_m = float(radius_margin_m)
        self.a, self.c, self.d, self.b = float(a), float(c), float(d), float(b)
        self.kappa, self.epsilon, self.delta = float(kappa), float(epsilon), float(delta)
        self.noise = float(noise)
        self.seed = int(seed)
        self.evidence_gate = bool(evidence_gate)
        self.neighbor_dist_m = float(neighbor_dist_m)
        self.max_neighbors = max_neighbors
        self.time_horizon_s = float(time_horizon_s)
        self.max_speed_mps = float(
            max_speed_mps if max_speed_mps is not None else self.limits.v_max_mps
        )
        self.rng = np.random.default_rng(self.seed)
        self._alpha: np.ndarray | None = None  # (E, N, K) opinions, K = N robots + M parts
        self._eta: np.ndarray | None = None  # (E, N, K) attention
        self._u: np.ndarray | None = None  # (E, N, K, 2) last ORCA u [m/s]
        self._prev_vel: np.ndarray | None = None  # (E, K, 2) last observed velocities [m/s]
        self.responsibility: np.ndarray | None = None  # (E, N, K) last responsibilities used

    def reset(self) -> None:
        """Clear all opinions and restart the noise stream from ``seed``."""
        self.rng = np.random.default_rng(self.seed)
        super().reset()

    def reset_robots(self, mask: np.ndarray | None) -> None:
        if mask is None or self._alpha is None:
            self._alpha = self._eta = self._u = self._prev_vel = None
            return
        n = mask.shape[1]
        # A respawned robot starts neutral towards everyone, and everyone towards it.
        rows = mask[:, :, None]
        cols = np.zeros(self._alpha.shape, dtype=bool)
        cols[:, :, :n] = mask[:, None, :]
        both = rows | cols
        self._alpha[both] = 0.0
        self._eta[both] = 0.0
        self._u[both] = 0.0
        self._prev_vel[:, :n][mask] = np.nan

    def plan(self, scene: Scene) -> np.ndarray:
        n_env, n = scene.pos.shape[:2]
        radius = circumradius(scene.footprint) + self.radius_margin_m
        # Static obstacle parts join as zero-velocity discs about their vertex mean.
        parts = [
            [
                (ring.mean(0), np.linalg.norm(ring - ring.mean(0), axis=-1).max())
                for ring in (dedupe_ring(p) for p in scene.obstacles[e])
            ]
            for e in range(n_env)
        ]
        m = scene.obstacles.shape[1]
        k = n + m
        if self._alpha is None or self._alpha.shape != (n_env, n, k):
            self._alpha = np.zeros((n_env, n, k))
            self._eta = np.zeros((n_env, n, k))
            self._u = np.zeros((n_env, n, k, 2))
            self._prev_vel = np.full((n_env, k, 2), np.nan)
        out = np.zeros_like(scene.pos)
        self.responsibility = np.zeros((n_env, n, k))
        for e in range(n_env):
            pos = np.concatenate([scene.pos[e], np.array([c for c, _ in parts[e]]).reshape(m, 2)])
            rad = np.concatenate([radius[e], np.array([r for _, r in parts[e]]).reshape(m)])
            vel = np.concatenate([scene.vel[e], np.zeros((m, 2))])
            pref = np.concatenate([scene.pref[e], np.zeros((m, 2))])
            static = np.concatenate([scene.static[e], np.ones(m, dtype=bool)])
            resp = self._update_opinions(e, pos, vel, rad, static)
            self.responsibility[e] = resp[:n]
            new_vel, u, binding = orca_velocities(
                pos,
                vel,
                rad,
                pref,
                resp,
                neighbor_dist_m=self.neighbor_dist_m,
                max_neighbors=self.max_neighbors,
                time_horizon_s=self.time_horizon_s,
                max_speed_mps=self.max_speed_mps,
                dt_s=self.limits.dt_s,
                active=~static,
            )
            # Gated: only a required change (relative velocity inside the VO) counts as evidence.
            self._u[e] = np.where(binding[:n, :, None], u[:n], 0.0) if self.evidence_gate else u[:n]
            self._prev_vel[e] = vel
            out[e] = new_vel[:n]
        return out

    def _update_opinions(
        self, e: int, pos: np.ndarray, vel: np.ndarray, rad: np.ndarray, static: np.ndarray
    ) -> np.ndarray:
        """One opinion step for env ``e``; returns the (K, K) responsibility matrix."""
        n = self._alpha.shape[1]
        rel_p = pos[None, :, :] - pos[:n, None, :]
        rel_v = vel[:n, None, :] - vel[None, :, :]
        tau = disc_time_to_collision(rel_p, rel_v, rad[:n, None] + rad[None, :])
        with np.errstate(divide="ignore"):
            target = np.tanh(self.kappa / tau)
        eta = (1.0 - self.delta) * self._eta[e] + self.delta * target
        u = self._u[e]
        u_sq = (u**2).sum(-1)
        dv = vel - self._prev_vel[e]  # NaN for robots without a previous observation
        # ‖proj_u Δv_j‖ / ‖u‖ = |Δv_j · u| / ‖u‖²; no evidence without a last u or Δv.
        with np.errstate(divide="ignore", invalid="ignore"):
            ratio = np.abs((u * dv[None, :, :]).sum(-1)) / u_sq
        evidence = np.where(
            np.isfinite(ratio) & (u_sq > 1e-12), np.tanh(self.epsilon * (ratio - 0.5)), 0.0
        )
        alpha = self._alpha[e]
        drift = (
            -self.d * alpha + self.d * eta * np.tanh(self.a * alpha + self.c * evidence) + self.b
        )
        alpha = (
            alpha + self.limits.dt_s * drift + self.noise * self.rng.standard_normal(alpha.shape)
        )
        self._alpha[e], self._eta[e] = alpha, eta
        resp = 1.0 - np.clip((alpha + 1.0) / 2.0, 0.0, 1.0)
        resp = np.where(static[None, :], 1.0, resp)
        full = np.full((pos.shape[0], pos.shape[0]), 0.5)
        full[:n] = resp
        return full
