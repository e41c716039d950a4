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

from .heading import HolonomicBaseline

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


# ---------------------------------------------------------------------------- in our env
# Keys of RL-RVO's observation (written by :class:`RVOPerception`) and of its policy.
OWN = ("agents", "rvo", "own")  # (6,) vx, vy, desired vx, vy, θ, r
FEATURES_KEY = ("agents", "rvo", "features")  # (keep, 8) most urgent neighbours first
MASK = ("agents", "rvo", "mask")  # (keep,) bool
EGO = ("agents", "rvo", "ego")  # (5,) x, y, vx, vy, r (world frame; the reward's cones)
NEIGHBORS = ("agents", "rvo", "neighbors")  # (H, 5) every sensed neighbour, nearest first
NEIGHBOR_MASK = ("agents", "rvo", "neighbor_mask")  # (H,) bool
DESIRED = ("agents", "rvo", "desired")  # (2,) desired omni velocity [m/s]
INCREMENT = ("agents", "rvo", "increment")  # (2,) the actor's sample a
COMMAND = ("agents", "rvo", "command")  # (2,) the omni command v + c·a [m/s]
LOG_PROB = ("agents", "rvo", "log_prob")
VALUE = ("agents", "rvo", "state_value")

# The reference's training reward (``train_process_s1.py``: ``reward_parameter=(3.0, 0.3, 0.0,
# 6.0, 0.3, 3.0, -0, 0)``): p1..p6 shape the RVO reward, p7 / p8 are the collision / arrival
# rewards (both 0 there: a collision or an arrival ends the robot's episode).
REWARD_PARAMETER = (3.0, 0.3, 0.0, 6.0, 0.3, 3.0, 0.0, 0.0)


# The order the encoder reads a robot's kept neighbours in: most urgent first (ours, the first
# policies trained here) or most urgent last (the reference: ``rvo_inter.config_vo_inf`` sorts
# with ``reverse=True, key=(-urgency, distance)`` and keeps the last ``neighbors_num``).
ORDERS = ("urgent_first", "urgent_last")


def check_observation_options(owner: str, radius_exp_m: float, order: str,
                              decimals: int | None) -> None:
    """Refuse observation options outside what :func:`rvo_inputs` allows, naming ``owner``."""
    if not (isinstance(radius_exp_m, (int, float)) and math.isfinite(radius_exp_m)
            and radius_exp_m >= 0):
        raise ValueError(f"{owner}: radius_exp_m={radius_exp_m!r} must be a finite number >= 0")
    if order not in ORDERS:
        raise ValueError(f"{owner}: order={order!r} is not allowed; allowed: {list(ORDERS)}")
    if decimals is not None and (isinstance(decimals, bool) or not isinstance(decimals, int)
                                 or decimals < 0):
        raise ValueError(f"{owner}: decimals={decimals!r} must be None or an int >= 0")


def urgent_last(features: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Reverse each robot's real neighbours (the first ``mask.sum()`` rows of
    :func:`most_urgent`'s output), so the most urgent comes last; padding stays at the end.
    features (..., K, 8), mask (..., K) bool → (..., K, 8)."""
    k = features.shape[-2]
    count = mask.sum(-1, keepdim=True)
    pos = torch.arange(k).expand_as(mask)
    idx = torch.where(pos < count, count - 1 - pos, pos)
    return torch.gather(features, -2, idx[..., None].expand_as(features))


def rvo_inputs(scene, sensing_range_m: float | None, keep: int = 5, radius_exp_m: float = 0.0,
               order: str = "urgent_first", decimals: int | None = None
               ) -> dict[str, torch.Tensor]:
    """RL-RVO's inputs for every robot of a :class:`~.heading.Scene`, decentralised (SPEC §9):
    its neighbours are the robots it senses and the obstacle parts, discs of their circumscribed
    radius (``sarl.scene_states``, which sorts them nearest first). The features judge the cones
    for the robot's current omni velocity v·(cos θ, sin θ).

    Args:
        scene: the robots' scene; sensing_range_m [m]; keep: neighbours kept.
        radius_exp_m: added to the robot's own radius in its observation, its cones and its
            reward (the reference's ``radius_exp``: 0.1 m in training, 0.2 m in its test world);
            neighbours keep their plain radius, as there.
        order: the sequence order of the kept neighbours (:data:`ORDERS`).
        decimals: round ``own`` and ``features`` to this many decimals (the reference rounds its
            observation to 2; None = no rounding).

    Returns float64 tensors: ``own`` (E, N, 6) = (vx, vy, desired vx, vy, θ, r + radius_exp),
    ``features`` (E, N, keep, 8) and ``mask`` (E, N, keep) (:func:`most_urgent`, real
    neighbours first in ``order``), ``ego`` (E, N, 5), ``neighbors`` (E, N, H, 5),
    ``neighbor_mask`` (E, N, H), ``desired`` (E, N, 2).
    """
    from .sarl import scene_states

    ego9, nb, nmask = scene_states(scene, sensing_range_m, None)
    ego = ego9[..., :5].clone()
    ego[..., 4] += radius_exp_m
    # The cones are judged for the robot's current omni velocity: the reference's observation
    # (``ir_gym.observation_reward``) passes the command just taken, which an omni robot moves
    # at (0 after a reset). With 0 the urgency of a head-on pair would read 0.
    feats, fmask = most_urgent(rvo_features(ego, nb, ego[..., 2:4])["features"], nmask, keep)
    if order == "urgent_last":
        feats = urgent_last(feats, fmask)
    desired = torch.from_numpy(scene.pref)
    own = torch.cat([ego[..., 2:4], desired, ego9[..., 8:9], ego[..., 4:5]], -1)
    if decimals is not None:
        own, feats = own.round(decimals=decimals), feats.round(decimals=decimals)
    return {"own": own, "features": feats, "mask": fmask, "ego": ego, "neighbors": nb,
            "neighbor_mask": nmask, "desired": desired}


def rvo_reward(ego: torch.Tensor, neighbors: torch.Tensor, neighbor_mask: torch.Tensor,
               command: torch.Tensor, desired: torch.Tensor, parameter=REWARD_PARAMETER,
               ctime_threshold: float = 5.0) -> torch.Tensor:
    """The reference's ``rvo_reward_cal`` for the omni ``command`` (..., 2) [m/s].

    With d = ‖command − desired‖ and t the smallest time to collision over the cones the command
    lies in (t < ``ctime_threshold``): inside a cone p2 − p3·d/3 − p4·0.2/(t + 0.2), below
    0.1 s p2 − p1·p4·0.2/(t + 0.2); else p5 − p6·d/3 (SPEC §11 with the training values:
    0.3 − 1.2/(t + 0.2), 0.3 − 3.6/(t + 0.2), 0.3 − d). The reference rounds to 0.01; we do
    not. Shapes: ego (..., 5), neighbors (..., H, 5), neighbor_mask (..., H) → (...,).
    """
    p1, p2, p3, p4, p5, p6 = parameter[:6]
    f = rvo_features(ego, neighbors, command, ctime_threshold)
    inside = f["in_cone"] & neighbor_mask
    t = torch.where(inside, f["t_col"], torch.full_like(f["t_col"], math.inf)).amin(-1) \
        if inside.shape[-1] else torch.full(inside.shape[:-1], math.inf, dtype=ego.dtype)
    d = (command - desired).norm(dim=-1)
    exp_time = -0.2 / (t + 0.2)
    vo = torch.where(t < 0.1, p2 + p1 * p4 * exp_time, p2 - p3 * d / 3 + p4 * exp_time)
    return torch.where(inside.any(-1), vo, p5 - p6 * d / 3)


class RLRVOController(HolonomicBaseline):
    """RL-RVO as a controller: every robot's actor, on what it senses, gives a velocity
    increment a; the omni command v + ``acceleration``·a (1 at test, the reference's) becomes
    (v, ω) by the heading controller.

    Args:
        limits: robot limits. network: an :class:`RVOActorCritic` (default: fresh weights).
        sensing_range_m: SPEC §9 range [m] (the reference's neighbour region is 4 m; the
            smaller of the two is ours). keep: neighbours read (5). acceleration: 1 at test.
        radius_exp_m, order, decimals: the observation's conventions (:func:`rvo_inputs`); a
            policy file stores the ones it was trained with.
        deterministic: the actor's mean (True) or a sample (seeded by ``seed``).
        **kwargs: :class:`~.heading.HolonomicBaseline` (pref_speed_mps = the desired speed, ...).
    """

    def __init__(self, limits=None, *, network: RVOActorCritic | None = None,
                 sensing_range_m: float | None = 3.0, keep: int = 5, acceleration: float = 1.0,
                 radius_exp_m: float = 0.0, order: str = "urgent_first",
                 decimals: int | None = None, deterministic: bool = True, seed: int = 0,
                 **kwargs):
        super().__init__(limits, **kwargs)
        if keep < 1:
            raise ValueError(f"RLRVOController: keep={keep} must be >= 1")
        if sensing_range_m is not None and not sensing_range_m > 0:
            raise ValueError(f"RLRVOController: sensing_range_m={sensing_range_m} must be > 0 "
                             "or None")
        check_observation_options("RLRVOController", radius_exp_m, order, decimals)
        self.network = network if network is not None else RVOActorCritic()
        self.sensing_range_m, self.keep = sensing_range_m, int(keep)
        self.radius_exp_m, self.order, self.decimals = float(radius_exp_m), order, decimals
        self.acceleration, self.deterministic = float(acceleration), bool(deterministic)
        self._gen = torch.Generator().manual_seed(int(seed))

    def plan(self, scene):
        x = rvo_inputs(scene, self.sensing_range_m, self.keep, self.radius_exp_m, self.order,
                       self.decimals)
        with torch.no_grad():
            z = self.network.encoder(x["own"].float(), x["features"].float(), x["mask"])
            mean = torch.tanh(self.network.actor(z))
            a = mean if self.deterministic else (
                mean + self.network.log_std.exp() * torch.randn(mean.shape, generator=self._gen))
        cmd = omni_command(x["own"][..., 0:2], a.double().clamp(-1, 1),
                           acceleration=self.acceleration, v_max_mps=self.limits.v_max_mps)
        return cmd.numpy()


# ------------------------------------------------------------- the reference's trained weights
# Where the reference's pre-trained policy lives (MIT licence, Ruihua Han 2022): the file is a
# pickled ``rnn_ac`` module of its own package, read here without that package.
REFERENCE_URL = ("https://github.com/hanruihua/rl_rvo_nav/raw/main/rl_rvo_nav/pre_trained_model/"
                 "pre_trained/pre_train.pt")
# How the reference observes and acts at test (``pre_trained/pre_train.txt``, ``test_world.yaml``,
# ``policy_test_pre_train.py`` and ir_sim v2.5's ``mobile_robot``): the ego radius grows by the
# test world's ``radius_exp`` 0.2 m, neighbours most urgent last, the observation rounded to 2
# decimals, the desired velocity 1.5 m/s (``vel_max``) straight at the goal, the command v + a.
REFERENCE_OPTIONS = {"keep": 5, "radius_exp_m": 0.2, "order": "urgent_last", "decimals": 2,
                     "pref_speed_mps": 1.5, "slow_radius_m": 0.0}
# The reference module's parameter names → ours (its actor and critic share one rnn_reader).
_REFERENCE_KEYS = (("pi.rnn_reader.rnn_net.", "encoder.gru."), ("pi.rnn_reader.ln.", "encoder.norm."),
                   ("pi.net_out.", "actor."), ("v.v_net.", "critic."), ("pi.log_std", "log_std"))


def reference_state_dict(path) -> dict[str, torch.Tensor]:
    """The reference's pre-trained ``pre_train.pt`` (:data:`REFERENCE_URL`) as a state dict of
    :class:`RVOActorCritic`.

    The file pickles the reference's own classes (``project.policy.policy_rnn_ac.rnn_ac`` and
    its parts). The unpickler here builds them as bare ``nn.Module`` shells, which is all a
    state dict needs, and refuses any global outside torch's module, tensor and storage types,
    so the file cannot run code. The architecture is the one :class:`RVOActorCritic` copies; a
    file with other shapes is refused by ``load_state_dict``.
    """
    import pickle
    import types

    class _Shell(torch.nn.Module):
        pass

    class _Unpickler(pickle.Unpickler):
        def find_class(self, module, name):
            if module.startswith(("project.", "rl_rvo_nav.")):
                return type(name, (_Shell,), {})
            allowed = (module.startswith("torch.nn.modules.") or module == "torch._utils"
                       or (module == "torch" and (name.endswith("Storage") or name == "Size"))
                       or (module, name) in (("collections", "OrderedDict"),
                                             ("__builtin__", "set"), ("builtins", "set"),
                                             ("torch.nn.parameter", "Parameter"),
                                             ("torch.storage", "UntypedStorage")))
            if not allowed:
                raise pickle.UnpicklingError(f"reference_state_dict: {path}: global "
                                             f"{module}.{name} is not allowed in a policy file")
            return super().find_class(module, name)

    shim = types.SimpleNamespace(Unpickler=_Unpickler, load=pickle.load, __name__="pickle")
    module = torch.load(path, map_location="cpu", weights_only=False, pickle_module=shim)
    if not isinstance(module, torch.nn.Module):
        raise ValueError(f"reference_state_dict: {path} holds {type(module).__name__}, not the "
                         "reference's pickled policy module")
    out = {}
    for key, value in module.state_dict().items():
        for theirs, ours in _REFERENCE_KEYS:
            if key.startswith(theirs):
                out[ours + key[len(theirs):]] = value.detach().clone()
    net = RVOActorCritic()
    net.load_state_dict(out, strict=True)  # refuses a file of another architecture
    return net.state_dict()
