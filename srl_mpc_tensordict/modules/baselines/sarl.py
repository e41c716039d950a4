"""SARL (Chen et al. 2019): an attention-pooled state-value network with a one-step lookahead
over 81 holonomic actions (SPEC §11; reference: CrowdNav ``crowd_nav/policy/sarl.py``,
``cadrl.py``, ``multi_human_rl.py``, read from their code).

Everything here is batched torch: the lookahead evaluates actions × robots × worlds in one call
of the value network (CrowdNav loops over the actions in Python, one network call each).

Adaptations to our setting (ours, not the paper's):

- every robot runs the same SARL, decentralised; its "humans" are the robots it senses (SPEC §9)
  and the static obstacle parts, each a disc of its circumscribed radius about its reference
  point (obstacle parts: about their vertex centroid, velocity 0);
- the value network takes a variable number of neighbours per robot, padded to H with a
  ``mask``; the attention softmax runs over the real ones only. CrowdNav masks scores that are
  exactly 0 instead, which also drops a real neighbour whose score happens to be 0;
- the kinematics are holonomic (CrowdNav's ``holonomic``: the 16 headings cover the full circle,
  θ' = 0 in the rotated state); the chosen (vx, vy) becomes (v, ω) through the heading controller
  that the VO baselines use (``heading.holonomic_to_unicycle``).

Shapes: ``...`` is any batch (worlds, robots); H the padded neighbour count; A = 81 actions.
Ego state rows are ``(px, py, vx, vy, r, gx, gy, v_pref, θ)`` (9), neighbour rows
``(px, py, vx, vy, r)`` (5), in the world frame [m, m/s, rad].
"""

from __future__ import annotations

import math

import torch
from tensordict import TensorDict
from torch import nn
from torchrl.data import Categorical
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import EGreedyModule, QValueModule
from torchrl.objectives import LossModule

from ...geometry.sensing import sensed_robots
from .heading import HolonomicBaseline, circumradius

SELF_DIM = 6  # (d_g, v_pref, θ', r, vx', vy') of the rotated row
ROW_DIM = 13  # the rotated joint row: self (6) + neighbour (7)
N_SPEEDS, N_HEADINGS = 5, 16
N_ACTIONS = 1 + N_SPEEDS * N_HEADINGS  # stop + 5 speeds × 16 headings = 81


def _mlp(dims: list[int], last_relu: bool = False) -> nn.Sequential:
    """CrowdNav's ``mlp``: Linear layers with ReLU between them (and after the last one if
    ``last_relu``)."""
    layers: list[nn.Module] = []
    for i in range(len(dims) - 1):
        layers.append(nn.Linear(dims[i], dims[i + 1]))
        if i < len(dims) - 2 or last_relu:
            layers.append(nn.ReLU())
    return nn.Sequential(*layers)


class SARLValueNetwork(nn.Module):
    """V(s) of SARL: mlp1 13→150→100 (ReLU after the last layer), mlp2 100→100→50, attention
    200→100→100→1 on ``[e_j, mean_j e_j]`` with a masked softmax, mlp3 (6 + 50)→150→100→100→1.

    Args of forward:
        rows: (..., H, 13) rotated joint rows (:func:`rotate`); the self part (first 6) is the
            same in every row of a robot.
        mask: (..., H) bool, True for real neighbours (None = all real). A robot with no real
            neighbour gets a zero pooled feature.

    Returns:
        (..., 1) state value.
    """

    def __init__(self, mlp1=(150, 100), mlp2=(100, 50), attention=(100, 100, 1),
                 mlp3=(150, 100, 100, 1)):
        super().__init__()
        self.mlp1 = _mlp([ROW_DIM, *mlp1], last_relu=True)
        self.mlp2 = _mlp([mlp1[-1], *mlp2])
        self.attention = _mlp([2 * mlp1[-1], *attention])
        self.mlp3 = _mlp([SELF_DIM + mlp2[-1], *mlp3])

    def forward(self, rows: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        if rows.shape[-1] != ROW_DIM or rows.dim() < 2:
            raise ValueError(f"SARLValueNetwork: rows shape {tuple(rows.shape)} must be "
                             f"(..., H, {ROW_DIM})")
        if rows.shape[-2] == 0:
            raise ValueError("SARLValueNetwork: H = 0 rows; pad with one masked row")
        if mask is None:
            mask = torch.ones(rows.shape[:-1], dtype=torch.bool, device=rows.device)
        if mask.shape != rows.shape[:-1]:
            raise ValueError(f"SARLValueNetwork: mask shape {tuple(mask.shape)} must be "
                             f"{tuple(rows.shape[:-1])}")
        if not torch.is_grad_enabled() and self._plain():
            return self._infer(rows, mask)
        e = self.mlp1(rows)  # (..., H, 100)
        m = mask.unsqueeze(-1).to(e.dtype)
        count = m.sum(-2, keepdim=True)
        mean = (e * m).sum(-2, keepdim=True) / count.clamp_min(1.0)  # mean over real neighbours
        scores = self.attention(torch.cat([e, mean.expand_as(e)], -1)).squeeze(-1)  # (..., H)
        scores = scores.masked_fill(~mask, float("-inf"))
        weights = torch.softmax(scores, -1)
        weights = torch.where(mask, weights, torch.zeros_like(weights))  # all-padding rows: 0
        pooled = (weights.unsqueeze(-1) * self.mlp2(e)).sum(-2)  # (..., 50)
        return self.mlp3(torch.cat([rows[..., 0, :SELF_DIM], pooled], -1))

    def _plain(self) -> bool:
        """The default layout (the one :meth:`_infer` is written for)."""
        return (len(self.mlp1) == 4 and len(self.attention) == 5 and len(self.mlp2) == 3)

    # Rows per chunk of the no-grad path: the hidden layers of a chunk stay in the CPU caches.
    _CHUNK_ROWS = 4096

    def _infer(self, rows: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """The same value without autograd, for the lookahead's 81 × robots × worlds states:
        in chunks that stay in the caches, with in-place ReLUs, the attention's first layer
        split as W·[e; ē] = W_e·e + W_ē·ē (ē once per state, not per row), that layer and
        mlp2's first one in one matmul, and mlp2's last (affine) layer applied after the
        weighted sum (Σ_j w_j (A h_j + b) = A Σ_j w_j h_j + b Σ_j w_j). Equal to
        :meth:`forward` up to float rounding (``tests/test_sarl.py``)."""
        import torch.nn.functional as F

        h = rows.shape[-2]
        batch = rows.shape[:-2]
        x = rows.reshape(-1, h, ROW_DIM)
        msk = mask.reshape(-1, h)
        l1a, l1b = self.mlp1[0], self.mlp1[2]
        at1, at2, at3 = self.attention[0], self.attention[2], self.attention[4]
        m2a, m2b = self.mlp2[0], self.mlp2[2]
        width = l1b.out_features
        w_e, w_mean = at1.weight[:, :width], at1.weight[:, width:]
        w_both = torch.cat([w_e, m2a.weight], 0)  # (100 + 100, 100)
        b_both = torch.cat([at1.bias, m2a.bias])
        n_att = at1.out_features
        out = torch.empty(x.shape[0], 1, dtype=rows.dtype)
        step = max(1, self._CHUNK_ROWS // h)
        for i in range(0, x.shape[0], step):
            xc, mc = x[i:i + step], msk[i:i + step]
            s = xc.shape[0]
            e = F.linear(F.linear(xc, l1a.weight, l1a.bias).relu_(), l1b.weight, l1b.bias).relu_()
            m = mc.unsqueeze(-1).to(e.dtype)
            mean = (e * m).sum(-2) / m.sum(-2).clamp_min(1.0)  # (s, 100)
            both = F.linear(e, w_both, b_both)  # (s, H, 200)
            att = both[..., :n_att] + F.linear(mean, w_mean).unsqueeze(-2)
            scores = F.linear(F.linear(att.relu_(), at2.weight, at2.bias).relu_(), at3.weight,
                              at3.bias).squeeze(-1)
            scores = scores.masked_fill(~mc, float("-inf"))
            weights = torch.softmax(scores, -1)
            weights = torch.where(mc, weights, torch.zeros_like(weights))
            hidden = both[..., n_att:].relu_()  # mlp2's hidden layer
            pooled = F.linear((weights.unsqueeze(-1) * hidden).sum(-2), m2b.weight) + (
                weights.sum(-1, keepdim=True) * m2b.bias)
            out[i:i + s] = self.mlp3(torch.cat([xc[:, 0, :SELF_DIM], pooled], -1))
        return out.reshape(*batch, 1)


def rotate(ego: torch.Tensor, neighbors: torch.Tensor) -> torch.Tensor:
    """Joint rows in the robot's goal-aligned frame (x' towards the goal), CrowdNav's ``rotate``
    for holonomic kinematics.

    Args:
        ego: (..., 9) ``(px, py, vx, vy, r, gx, gy, v_pref, θ)``.
        neighbors: (..., H, 5) ``(px, py, vx, vy, r)``.

    Returns:
        (..., H, 13) ``[d_g, v_pref, θ' = 0, r, vx', vy', px_j', py_j', vx_j', vy_j', r_j, d_j,
        r + r_j]`` with d_j the centre distance.
    """
    if ego.shape[-1] != 9 or neighbors.shape[-1] != 5 or ego.shape[:-1] != neighbors.shape[:-2]:
        raise ValueError(f"rotate: ego {tuple(ego.shape)} must be (..., 9) and neighbors "
                         f"{tuple(neighbors.shape)} (..., H, 5) with the same batch")
    e = ego.unsqueeze(-2).expand(*neighbors.shape[:-1], 9)
    px, py, vx, vy, r, gx, gy, v_pref = (e[..., i] for i in range(8))
    rot = torch.atan2(gy - py, gx - px)
    c, s = torch.cos(rot), torch.sin(rot)
    dg = torch.hypot(gx - px, gy - py)
    qx, qy, wx, wy, rj = (neighbors[..., i] for i in range(5))
    dx, dy = qx - px, qy - py
    cols = [dg, v_pref, torch.zeros_like(dg), r,
            vx * c + vy * s, vy * c - vx * s,
            dx * c + dy * s, dy * c - dx * s,
            wx * c + wy * s, wy * c - wx * s,
            rj, torch.hypot(dx, dy), r + rj]
    return torch.stack(cols, -1)


def action_space(v_pref: float = 1.0, dtype=torch.float32) -> torch.Tensor:
    """(81, 2) holonomic velocities [m/s]: stop, then for each of 16 headings in [0, 2π) the 5
    speeds (e^{(i+1)/5} − 1)/(e − 1)·v_pref (CrowdNav's order)."""
    speeds = torch.tensor([(math.exp((i + 1) / N_SPEEDS) - 1) / (math.e - 1) * v_pref
                           for i in range(N_SPEEDS)], dtype=torch.float64)
    heads = torch.arange(N_HEADINGS, dtype=torch.float64) * (2 * math.pi / N_HEADINGS)
    h, sp = torch.meshgrid(heads, speeds, indexing="ij")
    moves = torch.stack([sp * torch.cos(h), sp * torch.sin(h)], -1).reshape(-1, 2)
    return torch.cat([torch.zeros(1, 2, dtype=torch.float64), moves]).to(dtype)


def reward(ego: torch.Tensor, neighbors: torch.Tensor, mask: torch.Tensor | None,
           dt: float) -> torch.Tensor:
    """CrowdNav's ``compute_reward`` on a (propagated) state: −0.25 on a collision (a disc
    overlap), else +1 within r of the goal, else (d_min − 0.2)·0.5·dt if d_min < 0.2 m, else 0.

    Args:
        ego: (..., 9); neighbors: (..., H, 5); mask: (..., H) bool (None = all real).

    Returns:
        (...,) reward.
    """
    gap = (torch.hypot(neighbors[..., 0] - ego[..., None, 0], neighbors[..., 1] - ego[..., None, 1])
           - ego[..., None, 4] - neighbors[..., 4])
    if mask is not None:
        gap = gap.masked_fill(~mask, float("inf"))
    d_min = gap.min(-1).values if gap.shape[-1] else torch.full(ego.shape[:-1], float("inf"))
    at_goal = torch.hypot(ego[..., 0] - ego[..., 5], ego[..., 1] - ego[..., 6]) < ego[..., 4]
    out = torch.zeros_like(d_min)
    out = torch.where(d_min < 0.2, (d_min - 0.2) * 0.5 * dt, out)
    out = torch.where(at_goal, torch.ones_like(out), out)
    return torch.where(d_min < 0, torch.full_like(out, -0.25), out)


def lookahead(net: SARLValueNetwork, ego: torch.Tensor, neighbors: torch.Tensor,
              mask: torch.Tensor | None, actions: torch.Tensor, dt: float = 0.1,
              gamma: float = 0.9) -> torch.Tensor:
    """One-step lookahead values of every action: r(s, a) + γ^{dt·v_pref}·V(s′), with the robot
    moved by the action and its neighbours at constant velocity for dt (CrowdNav's
    ``MultiHumanRL.predict`` without querying the env).

    Args:
        net: the value network. ego: (..., 9); neighbors: (..., H, 5); mask: (..., H) or None.
        actions: (A, 2) holonomic velocities [m/s] (:func:`action_space`).
        dt: step [s]; gamma: discount per unit of dt·v_pref.

    Returns:
        (..., A) action values, one network call for all actions, robots and worlds.
    """
    if neighbors.shape[-2] == 0:  # no neighbour at all: one masked placeholder row
        neighbors = torch.zeros(*neighbors.shape[:-2], 1, 5, dtype=ego.dtype)
        mask = torch.zeros(neighbors.shape[:-1], dtype=torch.bool)
    a = actions.to(ego.dtype)
    n_a = a.shape[0]
    nxt = ego.unsqueeze(-2).expand(*ego.shape[:-1], n_a, 9).clone()  # (..., A, 9)
    nxt[..., 0:2] = nxt[..., 0:2] + a * dt
    nxt[..., 2:4] = a
    nb = neighbors.clone()
    nb[..., 0:2] = nb[..., 0:2] + nb[..., 2:4] * dt  # constant velocity
    nb = nb.unsqueeze(-3).expand(*nb.shape[:-2], n_a, *nb.shape[-2:])  # (..., A, H, 5)
    m = None if mask is None else mask.unsqueeze(-2).expand(*mask.shape[:-1], n_a, mask.shape[-1])
    rows = rotate(nxt, nb)
    value = net(rows, m).squeeze(-1)  # (..., A)
    return reward(nxt, nb, m, dt) + gamma ** (dt * ego[..., 7:8]) * value


def scene_states(scene, sensing_range_m: float | None, max_neighbors: int | None,
                 v_pref: float = 1.0) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """SARL's inputs for every robot of a :class:`~.heading.Scene`, decentralised (SPEC §9).

    A robot's neighbours are the robots it senses (``geometry.sensing.sensed_robots``: bounding
    disc within ``sensing_range_m``; parked and stopped robots with velocity 0) and every static
    obstacle part (a known map), each a disc: robots about their reference point with their
    circumscribed radius, obstacle parts about their bounding-box centre. The ``max_neighbors``
    nearest (by gap between the discs) are kept (None = all).

    Returns:
        ``ego`` (E, N, 9), ``neighbors`` (E, N, H, 5), ``mask`` (E, N, H) bool, float64.
    """
    import numpy as np


    pos = torch.from_numpy(scene.pos)
    n_env, n = pos.shape[:2]
    radius = torch.from_numpy(circumradius(scene.footprint))
    vel = torch.from_numpy(scene.vel)
    ego = torch.cat([pos, vel, radius[..., None], torch.from_numpy(scene.goal),
                     torch.full((n_env, n, 1), float(v_pref), dtype=torch.float64),
                     torch.from_numpy(scene.theta)[..., None]], -1)
    robots = torch.cat([pos, vel, radius[..., None]], -1)  # (E, N, 5)
    obs = scene.obstacles
    if obs.shape[1]:
        lo, hi = obs.min(-2), obs.max(-2)
        centre = (lo + hi) / 2
        r_obs = np.linalg.norm(obs - centre[..., None, :], axis=-1).max(-1)
        parts = torch.cat([torch.from_numpy(centre), torch.zeros(n_env, obs.shape[1], 2,
                           dtype=torch.float64), torch.from_numpy(r_obs)[..., None]], -1)
    else:
        parts = torch.zeros(n_env, 0, 5, dtype=torch.float64)
    cand = torch.cat([robots, parts], 1)  # (E, N + M, 5)
    seen = torch.cat([sensed_robots(pos, radius, sensing_range_m),
                      torch.ones(n_env, n, parts.shape[1], dtype=torch.bool)], -1)  # (E, N, N+M)
    gap = torch.cdist(pos, cand[..., :2]) - radius[..., None] - cand[:, None, :, 4]
    gap = gap.masked_fill(~seen, float("inf"))
    h = cand.shape[1] if max_neighbors is None else min(int(max_neighbors), cand.shape[1])
    h = max(h, 1)
    if cand.shape[1] == 0:
        return ego, torch.zeros(n_env, n, 1, 5, dtype=torch.float64), torch.zeros(
            n_env, n, 1, dtype=torch.bool)
    order = gap.argsort(-1)[..., :h]  # nearest first
    nb = torch.gather(cand[:, None].expand(n_env, n, *cand.shape[1:]), 2,
                      order[..., None].expand(n_env, n, h, 5))
    mask = torch.gather(seen, 2, order)
    return ego, nb, mask


class SARLPolicy(HolonomicBaseline):
    """SARL as a controller: every robot takes the action of highest lookahead value
    (ε-greedy while training) over its sensed neighbours; the holonomic velocity becomes (v, ω)
    through the heading controller (keys: :class:`~.heading.HolonomicBaseline`).

    Args:
        limits: robot limits. network: the value network (default: fresh weights).
        sensing_range_m: SPEC §9 range for other robots [m] (None = all).
        max_neighbors: the nearest neighbours kept per robot (CrowdNav trains with 5 humans;
            10 here, ours). v_pref: preferred speed [m/s]; gamma: discount; epsilon: ε of the
            ε-greedy choice (0 = greedy); seed: its generator's seed.
        **kwargs: :class:`~.heading.HolonomicBaseline` (pref_speed_mps, slow_radius_m, ...).

    After a call, :attr:`last_values` holds the (E, N, 81) action values and
    :attr:`last_index` the chosen action per robot.
    """

    def __init__(self, limits=None, *, network: SARLValueNetwork | None = None,
                 sensing_range_m: float | None = 3.0, max_neighbors: int | None = 10,
                 v_pref: float = 1.0, gamma: float = 0.9, epsilon: float = 0.0, seed: int = 0,
                 **kwargs):
        super().__init__(limits, **kwargs)
        if not 0.0 <= epsilon <= 1.0:
            raise ValueError(f"SARLPolicy: epsilon={epsilon} must be in [0, 1]")
        if sensing_range_m is not None and not sensing_range_m > 0:
            raise ValueError(f"SARLPolicy: sensing_range_m={sensing_range_m} must be > 0 or None")
        if max_neighbors is not None and max_neighbors < 1:
            raise ValueError(f"SARLPolicy: max_neighbors={max_neighbors} must be >= 1 or None")
        # float32: twice as fast as float64 on the CPU, and the values only rank actions.
        self.network = (network if network is not None else SARLValueNetwork()).float()
        self.sensing_range_m, self.max_neighbors = sensing_range_m, max_neighbors
        self.v_pref, self.gamma, self.epsilon = float(v_pref), float(gamma), float(epsilon)
        self.actions = action_space(self.v_pref, torch.float32)
        self._gen = torch.Generator().manual_seed(int(seed))
        # TorchRL's greedy choice over the action values and its ε-greedy exploration (on a
        # Categorical spec of the 81 actions); ε is set per call from ``epsilon``.
        self._greedy = QValueModule(action_space="categorical", action_value_key="action_value",
                                    out_keys=["action", "action_value", "chosen_action_value"])
        self._explore = EGreedyModule(Categorical(N_ACTIONS), eps_init=1.0, eps_end=1.0,
                                      annealing_num_steps=1)
        self.last_values: torch.Tensor | None = None
        self.last_index: torch.Tensor | None = None

    def plan(self, scene):
        ego, nb, mask = scene_states(scene, self.sensing_range_m, self.max_neighbors, self.v_pref)
        ego, nb = ego.float(), nb.float()
        # Only the robots that drive are looked ahead for: a parked or collided robot's action is
        # zeroed anyway (HolonomicBaseline.forward), and late in a dense episode most robots are
        # parked. Their values stay 0 (action 0, stop).
        drive = torch.from_numpy(~scene.static)
        values = torch.zeros(*ego.shape[:-1], self.actions.shape[0], dtype=ego.dtype)
        if drive.any():
            with torch.no_grad():
                values[drive] = lookahead(self.network, ego[drive], nb[drive], mask[drive],
                                          self.actions, self.limits.dt_s, self.gamma)
        td = self._greedy(TensorDict({"action_value": values}, batch_size=values.shape[:-1]))
        if self.epsilon > 0:
            # EGreedyModule draws from torch's global generator: seed a forked copy of it from
            # this policy's own generator, so the draws are reproducible and leave the global
            # stream untouched.
            with torch.random.fork_rng(devices=[]):
                torch.manual_seed(int(torch.randint(2**62, (1,), generator=self._gen)))
                self._explore.eps.fill_(self.epsilon)
                with set_exploration_type(ExplorationType.RANDOM):
                    td = self._explore(td)
        index = td.get("action")
        # A robot at its goal stops (CrowdNav's reach_destination).
        at_goal = torch.hypot(ego[..., 0] - ego[..., 5], ego[..., 1] - ego[..., 6]) < ego[..., 4]
        index = torch.where(at_goal, torch.zeros_like(index), index)
        self.last_values, self.last_index = values, index
        return self.actions[index].double().numpy()


# ---------------------------------------------------------------------- training (TorchRL parts)
ROWS, MASK, STATE_VALUE = "rows", "mask", "state_value"


class _ValueOfRows(nn.Module):
    def __init__(self, net: SARLValueNetwork):
        super().__init__()
        self.net = net

    def forward(self, rows: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        return self.net(rows, mask)


def value_module(net: SARLValueNetwork):
    """``net`` as a ``TensorDictModule``: ``rows`` (B, H, 13), ``mask`` (B, H) → ``state_value``
    (B, 1)."""
    from tensordict.nn import TensorDictModule

    return TensorDictModule(_ValueOfRows(net), in_keys=[ROWS, MASK], out_keys=[STATE_VALUE])


class SARLValueLoss(LossModule):
    """TD(0) regression of SARL's state value, CrowdNav's RL stage: MSE between V(s) and
    r + γ̄·(1 − terminated)·V_target(s′), with γ̄ = γ^{Δt·v_pref} and a target network that
    ``torchrl.objectives.HardUpdate`` copies every so often (CrowdNav: every 50 episodes).

    ``DQNLoss`` does not fit: it regresses the action value Q(s, a) of the action taken, read from
    an action-value head, where SARL learns the state value V(s) and gets its action values from
    the one-step lookahead (:func:`lookahead`). The target is TorchRL's ``TD0Estimator``.

    Input tensordict, batch [B]: ``rows`` (B, H, 13), ``mask`` (B, H) and under ``"next"`` the
    same for s′ plus ``reward``, ``done``, ``terminated`` (B, 1). Output: ``loss_value`` and the
    ``value_target`` it regressed to.

    Args:
        net: the value network; gamma: CrowdNav's γ (0.9); dt [s], v_pref [m/s].
    """

    def __init__(self, net: SARLValueNetwork, gamma: float = 0.9, dt: float = 0.1,
                 v_pref: float = 1.0):
        super().__init__()
        from torchrl.objectives.value import TD0Estimator

        self.convert_to_functional(value_module(net), "value_network", create_target_params=True)
        self.discount = float(gamma) ** (float(dt) * float(v_pref))
        self._value_estimator = TD0Estimator(gamma=self.discount, value_network=self.value_network)

    def forward(self, tensordict):
        td = tensordict.clone(False)
        target = self._value_estimator.value_estimate(
            td, target_params=self.target_value_network_params).detach()
        with self.value_network_params.to_module(self.value_network, preserve_module_state=False):
            value = self.value_network(td.select(ROWS, MASK).clone(False)).get(STATE_VALUE)
        loss = torch.nn.functional.mse_loss(value, target)
        return TensorDict({"loss_value": loss, "value_target": target.mean()}, [])
