"""Robustness perturbations (SPEC §7) that compose with any controller and any scenario.

* ``"noise"``: :class:`PerceptionNoise`, a transform that installs :class:`NeighbourPositionNoise`
  as the perception model of the env's :class:`~srl_mpc_tensordict.perception.transforms.Perception`. Every robot observes every neighbour robot at a position shifted by Gaussian noise
  (σ [m], independent per observer, neighbour and step); the GSFs (and the neighbour nominal
  trajectories they are computed from) use these positions. The ego's own state, nominal and
  reference, the static obstacles and the simulator stay exact. Controllers that see neighbours
  through their raw states instead of GSFs (the VO baselines) get the same ε through
  :class:`NoisyNeighbourStates`.
* ``"action_delay"``: :class:`ActionDelay`, an inverse transform on ``("agents","action")``: the env
  applies the control commanded K steps earlier (zeros before that).
* ``"param_delay"``: :class:`DelayedParamsMPC`, a wrapper around the controller's MPC stage (the
  module reading ``("agents","mpc_params")`` and writing ``("agents","action")``, e.g.
  :class:`~srl_mpc_tensordict.modules.mpc.SRLMPCModule`): the MPC solves with
  λ = ``("agents","mpc_params")`` from K controller calls ago while the tensordict (and so the
  env's carried λ) keeps the current, undelayed λ.

:func:`make_perturbation` builds any of them from a name and a level; level 0 is exactly the
unperturbed run. All randomness is drawn from generators keyed by the seed, so runs are
reproducible and independent of how episodes are batched.
"""

from __future__ import annotations

import math
import numbers

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase, TensorDictSequential
from torchrl.envs import Transform

from . import keys as K
from .geometry.gsf import GSF, compute_gsf
from .modules.guard import BrakeGuard
from .modules.latency import plan_from_queue
from .modules.stack import Controller
from .perception.perceiver import Scene
from .perception.transforms import find_perception

PERTURBATIONS = ("noise", "action_delay", "param_delay")
# Paper sweep levels (SPEC §7): σ [m] for noise, K [steps] for the delays.
SWEEP_LEVELS = {
    "noise": (0.0, 0.02, 0.05, 0.1, 0.2),
    "action_delay": (0, 1, 2, 3, 5),
    "param_delay": (0, 1, 2, 3, 5),
}
_NOISE_STREAM = 0x6E6F6973  # distinguishes the noise draws from the env's layout streams


class NeighbourPositionNoise:
    """Perception model for :attr:`Perception.gsf_model <srl_mpc_tensordict.perception.transforms.Perception>`:
    noisy neighbour positions.

    World b, observer i sees robot j ≠ i translated by ε_bij ~ N(0, σ² I₂) [m], drawn afresh every
    env step from ``numpy.random.default_rng([seed, stream, episode_b, step_b])``; ε_bii = 0.
    A translated start translates the whole constant-velocity nominal trajectory, so robot j's
    nominal vertices (T+1, V, 2) are shifted by ε_bij at every prediction step. The GSFs of
    observer i are computed in a copy of its world holding those shifted neighbours (static
    obstacles exact): one batched :func:`compute_gsf` over B·N worlds in which only the observer's
    row is evaluated.

    Args:
        sigma_m: σ [m], ≥ 0.
        seed: base seed of the noise draws.
    """

    def __init__(self, sigma_m: float, seed: int = 0):
        self.sigma_m = float(sigma_m)
        self.seed = int(seed)
        # The observers' filter (Formulation.position_filter): per world, the episode and step
        # of the last call, the pairs sensed then and the estimate's error (B, N, N, 2).
        self._filter: tuple[torch.Tensor, ...] | None = None

    def filtered_offsets(self, episodes: torch.Tensor, steps: torch.Tensor, n: int, alpha: float,
                         visible: torch.Tensor | None = None) -> torch.Tensor:
        """The error ``(B, N, N, 2)`` [m] of each observer's estimate of each robot's position
        under ``Formulation.position_filter`` α: e_t = α·ε_t + (1 − α)·e_{t−1} (the estimate
        moves with the neighbour's exactly sensed motion, so only the sensing error is
        filtered). A world at a new episode or not at the next step of its last call, and a
        pair not sensed at the last call, start again from e = ε. α = 1 gives ε.

        Args:
            episodes, steps: ``(B,)`` as for :meth:`offsets`.
            n: N.
            alpha: α in (0, 1].
            visible: ``(B, N, N + M)`` bool of the last sensing, or None (every pair).
        """
        eps = self.offsets(episodes, steps, n)
        if alpha >= 1.0:
            return eps
        sensed = (torch.ones(eps.shape[:3], dtype=torch.bool) if visible is None
                  else visible[..., :n].clone())
        last = self._filter
        if last is None or last[3].shape != eps.shape:
            e = eps
        else:
            ep0, st0, sensed0, e0 = last
            same = ((ep0 == episodes) & (st0 == steps))[:, None, None, None]
            if bool(same.all()):
                return e0
            go_on = ((ep0 == episodes) & (st0 + 1 == steps))[:, None, None] & sensed0
            e = torch.where(go_on[..., None], alpha * eps + (1.0 - alpha) * e0, eps)
            e = torch.where(same, e0, e)
        self._filter = (episodes.clone(), steps.clone(), sensed, e)
        return e

    def offsets(self, episodes: torch.Tensor, steps: torch.Tensor, n: int) -> torch.Tensor:
        """ε ``(B, N, N, 2)`` float64 [m] (observer, observed), zero on the diagonal, for worlds
        with episode indices and world step counters ``(B,)``."""
        eps = np.stack([
            np.random.default_rng([self.seed, _NOISE_STREAM, int(e), int(s)]).standard_normal((n, n, 2))
            for e, s in zip(episodes.tolist(), steps.tolist())
        ]) * self.sigma_m
        eps[:, np.arange(n), np.arange(n)] = 0.0
        return torch.as_tensor(eps, dtype=torch.float64)

    def __call__(self, scene: Scene, episodes: torch.Tensor, steps: torch.Tensor,
                 visible: torch.Tensor | None, formulation, robot_world: torch.Tensor,
                 nominal_states: torch.Tensor, active: torch.Tensor) -> GSF:
        """GSFs ``(B, N, K, ...)`` as observed through noisy neighbour positions.

        Args:
            scene: the raw state (footprints, obstacle parts and their polygons).
            episodes, steps: ``(B,)`` the worlds' episode indices and step counters (the root
                ``"episode"`` and ``"step"`` entries), which key the draws.
            visible: ``(B, N, N + M)`` bool, the objects each robot may take as neighbours, or
                None (no sensing range).
            formulation: the perception's options (neighbours K, signed overlap, the
                position filter α).
            robot_world: ``(B, N, T+1, V, 2)`` exact world vertices along the nominal trajectories.
            nominal_states: ``(B, N, T+1, 3)`` exact nominal states.
            active: ``(B, N)`` bool, robots whose GSFs are computed.
        """
        b, n, t1, v, _ = robot_world.shape
        eps = self.filtered_offsets(episodes, steps, n, formulation.position_filter,
                                    visible)  # (B, N_obs, N, 2)
        world = robot_world[:, None] + eps[:, :, :, None, None, :]  # (B, N_obs, N, T+1, V, 2)
        nominal = nominal_states[:, None].repeat(1, n, 1, 1, 1)
        nominal[..., :2] += eps[:, :, :, None, :]
        rows = torch.eye(n, dtype=torch.bool)[None] & active[:, :, None]  # world (b, i): row i
        obstacles = scene.obstacles.repeat_interleave(n, 0) if scene.n_obstacles else None
        f = formulation
        gsf = compute_gsf(world.reshape(b * n, n, t1, v, 2), scene.footprint.repeat_interleave(n, 0),
                          nominal.reshape(b * n, n, t1, 3), obstacles, rows.reshape(b * n, n),
                          n_neighbors=f.n_neighbors, signed_overlap=f.signed_overlap,
                          visible=None if visible is None else visible.repeat_interleave(n, 0),
                          backend=f.gsf_backend)
        ar = torch.arange(n)
        pick = lambda x: x.reshape(b, n, n, *x.shape[2:])[:, ar, ar]
        return GSF(pick(gsf.neighbor), pick(gsf.direction), pick(gsf.distance))


class PerceptionNoise(Transform):
    """Gaussian noise σ [m] on the neighbour positions the controller observes (SPEC §7).

    Installs :class:`NeighbourPositionNoise` as the perception model of the env's
    :class:`~srl_mpc_tensordict.perception.transforms.Perception` before every reset (so the
    first observation is already noisy); the keys it changes are
    ``("agents","gsf",*)`` and ``("agents","observation","gsf")``. σ = 0 installs nothing.

    Args:
        sigma_m: σ [m], ≥ 0.
        seed: base seed of the noise draws.
    """

    def __init__(self, sigma_m: float, seed: int = 0):
        super().__init__(in_keys=[], out_keys=[])
        self.model = NeighbourPositionNoise(sigma_m, seed) if sigma_m > 0 else None

    def _reset_env_preprocess(self, tensordict):
        find_perception(self.container, type(self).__name__).gsf_model = self.model
        return super()._reset_env_preprocess(tensordict)

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        return next_tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return tensordict_reset

    def __repr__(self) -> str:
        sigma = 0.0 if self.model is None else self.model.sigma_m
        return f"{type(self).__name__}(sigma_m={sigma})"


class NoisyNeighbourStates(TensorDictModuleBase):
    """Runs a controller stage that reads every robot's ``("agents","state")`` (the VO baselines)
    with neighbour positions shifted by the ε of :class:`NeighbourPositionNoise` (SPEC §7 noise).

    Observer i of world b acts in its own copy of the world in which every robot j ≠ i is
    translated by ε_bij (its own state exact): the wrapped module runs once on a batch of B·N
    worlds ``(B·N, N, ...)`` and robot i's ``("agents","action")`` is taken from copy (b, i).
    Noise draws are keyed by the root ``"episode"`` and ``"step"`` entries ``(B,)`` the env writes.
    Only the action (and a ``BrakeGuard``'s ``("agents","guard")`` flag) is written back; the
    module's other outputs refer to the copies.

    Args:
        module: stage reading ``("agents", *)`` entries ``(B, N, ...)`` (and optionally
            ``("obstacles","vertices")``), writing ``("agents","action")``.
        sigma_m: σ [m], > 0.
        seed: base seed of the noise draws (the same ε as the GSF noise for that seed).
    """

    def __init__(self, module: TensorDictModuleBase, sigma_m: float, seed: int = 0):
        super().__init__()
        self.module = module
        self.model = NeighbourPositionNoise(sigma_m, seed)
        self.in_keys = list(dict.fromkeys([*module.in_keys, "episode", "step"]))
        self.out_keys = [K.ACTION] + [K.GUARD] * (K.GUARD in _keys(module, "out_keys"))

    def reset(self):
        if hasattr(self.module, "reset"):
            self.module.reset()

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        state = tensordict.get(K.STATE)
        if state.dim() != 3:
            raise ValueError(f"NoisyNeighbourStates: {K.STATE} shape {tuple(state.shape)} must be "
                             f"(B, N, 3)")
        for key in ("episode", "step"):
            if key not in tensordict:
                raise KeyError(f"NoisyNeighbourStates needs the env's root {key!r} entry (B,)")
        b, n, _ = state.shape
        eps = self.model.offsets(tensordict.get("episode").reshape(b),
                                 tensordict.get("step").reshape(b), n).to(state)
        agents = {}
        for key in self.module.in_keys:
            key = (key,) if isinstance(key, str) else tuple(key)
            if key[0] != K.AGENTS or key not in tensordict.keys(True):
                continue
            x = tensordict.get(key)
            x = x[:, None].expand(b, n, *x.shape[1:])
            if key == K.STATE:
                x = x.clone()
                x[..., :2] += eps
            agents[key[1:]] = x.reshape(b * n, *x.shape[2:])
        copies = TensorDict({K.AGENTS: TensorDict({}, [b * n, n])}, [b * n])
        for sub, x in agents.items():
            copies.set((K.AGENTS, *sub), x)
        if K.OBSTACLE_VERTICES in tensordict.keys(True):
            copies.set(K.OBSTACLE_VERTICES,
                       tensordict.get(K.OBSTACLE_VERTICES).repeat_interleave(n, 0))
        out = self.module(copies)
        ar = torch.arange(n)
        for key in (K.ACTION, K.GUARD):  # the guard's flag too, where the stage is a BrakeGuard
            if key in out.keys(True):
                x = out.get(key)
                tensordict.set(key, x.reshape(b, n, n, *x.shape[2:])[:, ar, ar])
        return tensordict


def _reset_rows(tensordict: TensorDictBase | None, shape: torch.Size) -> torch.Tensor:
    """``(B, N)`` bool: robots being reset (world-level ``"_reset"`` or ``("agents","_reset")``;
    all of them when the reset carries no mask)."""
    b, n = shape
    keys = set(tensordict.keys(True)) if tensordict is not None else set()
    if "_reset" not in keys and K.RESET not in keys:
        return torch.ones(b, n, dtype=torch.bool)
    rows = torch.zeros(b, n, dtype=torch.bool)
    if "_reset" in keys:
        rows |= tensordict.get("_reset").reshape(b, 1).cpu()
    if K.RESET in keys:
        rows |= tensordict.get(K.RESET).reshape(b, n).cpu()
    return rows


class ActionDelay(Transform):
    """The env applies ``("agents","action")`` commanded K steps earlier (SPEC §7).

    Per-world FIFO of the last K commands, ``(K, B, N, 2)``, oldest first; it starts (and a reset
    robot restarts) with zeros, so a robot stands still for its first K steps. Reset masks: the
    world-level ``"_reset"`` clears every robot of the world, ``("agents","_reset")`` (training
    partial resets) the robots flagged. The tensordict the caller keeps holds the commanded action;
    only the copy passed to the env is delayed. K = 0 is the identity.

    Args:
        steps: K ≥ 0.
        action_key: the action entry (default ``("agents","action")``).
    """

    def __init__(self, steps: int, action_key=K.ACTION):
        super().__init__(in_keys=[], out_keys=[], in_keys_inv=[action_key], out_keys_inv=[action_key])
        self.steps = int(steps)
        self.action_key = action_key
        self._buffer: torch.Tensor | None = None

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        if self.steps == 0:
            return tensordict
        action = tensordict.get(self.action_key)
        if self._buffer is None or self._buffer.shape[1:] != action.shape:
            self._buffer = torch.zeros(self.steps, *action.shape, dtype=action.dtype,
                                       device=action.device)
        applied = self._buffer[0]
        self._buffer = torch.cat([self._buffer[1:], action.detach().clone()[None]])
        tensordict.set(self.action_key, applied)
        return tensordict

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        return next_tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        if self._buffer is not None:
            rows = _reset_rows(tensordict, self._buffer.shape[1:3]).to(self._buffer.device)
            self._buffer[:, rows] = 0.0
        return tensordict_reset

    def __repr__(self) -> str:
        return f"{type(self).__name__}(steps={self.steps})"


class _DelayedMPCStage(TensorDictModuleBase):
    """Wraps the MPC stage ``mpc`` with a memory of the last K ≥ 0 calls (``steps``), keeping its
    keys. :meth:`reset` (called by ``Controller.reset``) clears the memory (``_clear``) and
    resets ``mpc``."""

    def __init__(self, mpc: TensorDictModuleBase, steps: int):
        super().__init__()
        self.mpc = mpc
        self.steps = int(steps)
        self.in_keys = list(mpc.in_keys)
        self.out_keys = list(mpc.out_keys)
        self._clear()

    def _clear(self):
        raise NotImplementedError

    def reset(self):
        self._clear()
        if hasattr(self.mpc, "reset"):
            self.mpc.reset()


class DelayedParamsMPC(_DelayedMPCStage):
    """Runs ``mpc`` with λ = ``("agents","mpc_params")`` from K calls ago (SPEC §7 parameter delay).

    Placed where the MPC stage was, after the parameter module (``ConstantParams``,
    ``StuckRuleParams``, policy + ``ParameterUpdate``): it stores the current λ ``(*batch, 3)``,
    hands the MPC the λ of K calls earlier (the first λ of the episode until K calls have passed),
    and writes the current λ back afterwards, so the env carries the undelayed λ. History is per
    episode: :meth:`reset` (called by ``Controller.reset``) clears it, as does a batch-shape change.
    K = 0 runs ``mpc`` unchanged.

    Args:
        mpc: the MPC module (reads ``("agents","mpc_params")``).
        steps: K ≥ 0.
    """

    def _clear(self):
        self._history: torch.Tensor | None = None

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if self.steps == 0:
            return self.mpc(tensordict)
        lam = tensordict.get(K.MPC_PARAMS)
        if self._history is None or self._history.shape[1:] != lam.shape:
            self._history = lam.detach().clone()[None].repeat(self.steps, *([1] * lam.dim()))
        delayed = self._history[0]
        self._history = torch.cat([self._history[1:], lam.detach().clone()[None]])
        tensordict.set(K.MPC_PARAMS, delayed)
        tensordict = self.mpc(tensordict)
        tensordict.set(K.MPC_PARAMS, lam)
        return tensordict


class DelayCompensatedMPC(_DelayedMPCStage):
    """Action-delay compensation (ours, not in the paper): plan from where the robot will be.

    With an action delay of K steps (:class:`ActionDelay`), the control the MPC outputs now is
    applied K steps later, after the K commands already queued. This wrapper keeps the same FIFO
    of its own last K commands, ``(K, *batch, 2)``, rolls each robot's state forward through them
    with the env's own clamps (:func:`~srl_mpc_tensordict.dynamics.apply_command_limits`)
    and the unicycle step, and runs the MPC from that predicted state, with the last queued
    command as its last control. A robot uses only its own queued commands (SPEC §9): a
    ``BrakeGuard`` behind the MPC checks the command from the robot's own prediction against
    the other robots' hypotheses from their sensed state now, advanced K steps
    (``BrakeGuard.guard(..., lead_steps=K)``). The nominal trajectory,
    the GSFs and the reference stay as the env computed them for the current time: the barrier's
    linearisation point p̄ must match the GSFs' (so the plan is compared with the neighbours'
    predictions K steps too early, a first-order approximation). The caller's tensordict gets
    its state and velocity entries back after the call; the prediction of the last call is kept
    in ``last_prediction`` ``(*batch, 3)``.
    :meth:`reset` clears the FIFO (zeros: a robot stands still for its first K steps, as in
    :class:`ActionDelay`). K = 0 runs ``mpc`` unchanged.

    Args:
        mpc: the MPC module (reads state, velocity and nominal; writes ``("agents","action")``).
        steps: K ≥ 0, the delay of the env's :class:`ActionDelay`.
        limits: the robots' limits (default: ``mpc.limits``).
    """

    def __init__(self, mpc: TensorDictModuleBase, steps: int, limits=None):
        super().__init__(mpc, steps)
        self.limits = limits if limits is not None else mpc.limits
        self.last_prediction: torch.Tensor | None = None

    def _clear(self):
        self._queue: torch.Tensor | None = None

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if self.steps == 0:
            return self.mpc(tensordict)
        vel = tensordict.get(K.VELOCITY)
        if self._queue is None or self._queue.shape[1:] != vel.shape:
            self._queue = torch.zeros(self.steps, *vel.shape, dtype=vel.dtype, device=vel.device)
        guarded = isinstance(self.mpc, _GuardedMPC)
        mpc, guard = (self.mpc.module[0], self.mpc.module[1]) if guarded else (self.mpc, None)
        tensordict, s = plan_from_queue(mpc, guard, tensordict, self._queue, self.limits)
        self.last_prediction = s.detach()
        action = tensordict.get(K.ACTION)
        self._queue = torch.cat([self._queue[1:], action.detach().to(vel.dtype)[None]])
        return tensordict


def _keys(module, attr) -> set:
    return {(k,) if isinstance(k, str) else tuple(k) for k in getattr(module, attr, [])}


def _is_mpc_stage(module) -> bool:
    """Reads λ and writes the action: the stage ``param_delay`` wraps (e.g. SRLMPCModule)."""
    return K.MPC_PARAMS in _keys(module, "in_keys") and K.ACTION in _keys(module, "out_keys")


def _reads_raw_neighbours(module) -> bool:
    """Writes the action from raw robot states, without GSFs (the VO baselines)."""
    ins = _keys(module, "in_keys")
    return (K.STATE in ins and K.ACTION in _keys(module, "out_keys")
            and not ins & {K.GSF_NEIGHBOR, K.GSF_DIRECTION, K.GSF_DISTANCE, K.OBS_GSF})


class _GuardedMPC(TensorDictSequential):
    """An MPC stage and the ``BrakeGuard`` behind it as one stage, so that
    :class:`DelayCompensatedMPC` runs both from the predicted state and queues the command the
    robot really applies (the guarded one)."""

    def __init__(self, mpc: TensorDictModuleBase, guard: TensorDictModuleBase):
        super().__init__(mpc, guard)
        self.limits = mpc.limits


def _checked_controller(controller) -> Controller:
    if not isinstance(controller, Controller):
        raise TypeError(f"make_perturbation: controller must be a Controller (make_controller, "
                        f"controller_stack or Controller(name, *stages)); got "
                        f"{type(controller).__name__}")
    return controller


def _wrap_roles(controller: Controller, match, wrap) -> tuple[Controller, int]:
    """The controller with each stage where ``match(role, module)`` replaced by ``wrap(module)``
    (the other stages shared), and how many were wrapped."""
    stages = controller.stages()
    hits = [match(r, m) for r, m in stages]
    if not any(hits):
        return controller, 0
    return controller.with_stages([(r, wrap(m)) if hit else (r, m)
                                   for (r, m), hit in zip(stages, hits)]), sum(hits)


def _mpc_role(role: str, module) -> bool:
    """The MPC stage (with the latency estimate round it, if any); a stage of no declared role
    counts when it reads λ and writes the action."""
    return role in ("mpc", "latency_mpc") or (role == "stage" and _is_mpc_stage(module))


def _noisy_raw_states(controller: Controller, sigma_m: float, seed: int) -> Controller:
    """The controller with each stage that reads the neighbours' raw states (a ``"planner"``, the
    ``"guard"``, the guard inside a ``"latency_mpc"``, or an undeclared stage by its keys) in
    :class:`NoisyNeighbourStates`."""
    noisy = lambda m: NoisyNeighbourStates(m, sigma_m, seed)
    out = []
    for role, m in controller.stages():
        if role in ("planner", "guard") or (role == "stage" and _reads_raw_neighbours(m)):
            m = noisy(m)
        elif role == "latency_mpc" and m.guard_stage is not None:
            m = m.with_guard(noisy(m.guard_stage))
        out.append((role, m))
    return controller.with_stages(out)


def _compensated(controller: Controller, steps: int) -> tuple[Controller, int]:
    """The controller with its MPC stage, and the guard behind it, inside one
    :class:`DelayCompensatedMPC`. A ``latency_mpc`` stage gives up its estimate: a known delay is
    compensated instead of estimated."""
    stages, out, count, i = controller.stages(), [], 0, 0
    while i < len(stages):
        role, m = stages[i]
        nxt = stages[i + 1] if i + 1 < len(stages) else None
        if role == "latency_mpc":
            inner = m.mpc if m.guard_stage is None else _GuardedMPC(m.mpc, m.guard_stage)
        elif _mpc_role(role, m) and nxt is not None and (nxt[0] == "guard"
                                                         or isinstance(nxt[1], BrakeGuard)):
            inner, i = _GuardedMPC(m, nxt[1]), i + 1
        elif _mpc_role(role, m):
            inner = m
        else:
            out.append((role, m))
            i += 1
            continue
        out.append(("mpc", DelayCompensatedMPC(inner, steps)))
        count += 1
        i += 1
    return (controller.with_stages(out) if count else controller), count


def _check_level(name: str, level) -> float | int:
    if isinstance(level, bool) or not isinstance(level, numbers.Real) or not math.isfinite(level):
        raise ValueError(f"level={level!r} for perturbation={name!r} must be a finite number")
    if name == "noise":
        if level < 0:
            raise ValueError(f"level={level!r} for perturbation='noise' is σ [m]; allowed: >= 0")
        return float(level)
    if level < 0 or float(level) != int(level):
        raise ValueError(f"level={level!r} for perturbation={name!r} is K [steps]; allowed: an "
                         f"integer >= 0")
    return int(level)


def make_perturbation(name: str, level, controller, seed: int = 0, compensate: bool = False):
    """One robustness perturbation of SPEC §7, for ``evaluate`` / the robustness sweep.

    Args:
        name: ``"noise"`` (level σ [m]), ``"action_delay"`` or ``"param_delay"`` (level K [steps]).
        level: σ ≥ 0 or integer K ≥ 0; 0 gives exactly the unperturbed run.
        controller: the controller (a tensordict module writing ``("agents","action")``).
        seed: seed of the perturbation's random draws (noise).
        compensate: ``"action_delay"`` only: wrap the MPC stage, with the ``BrakeGuard`` behind
            it if there is one, in :class:`DelayCompensatedMPC` (ours; False = the paper's
            protocol, the MPC ignores the delay).

    Returns:
        ``(controller, transforms)``: the controller to run and the env transforms to append. The
        controller is a new :class:`Controller` (:meth:`Controller.with_stages`) with its
        ``"mpc"`` stage wrapped for ``"param_delay"``, or its ``"planner"`` stages (the VO
        baselines) in :class:`NoisyNeighbourStates` for ``"noise"``; otherwise the one given.

    Raises:
        ValueError: unknown name, bad level, or ``"param_delay"`` on a controller without an MPC
            stage reading ``("agents","mpc_params")`` (the VO baselines).
    """
    if name not in PERTURBATIONS:
        raise ValueError(f"perturbation={name!r} is unknown; allowed: {list(PERTURBATIONS)}")
    level = _check_level(name, level)
    controller = _checked_controller(controller)
    if name == "noise":
        if level > 0:
            controller = _noisy_raw_states(controller, level, seed)
        return controller, [PerceptionNoise(level, seed)]
    if name == "action_delay":
        if compensate and level > 0:
            # The guard goes inside the compensation: it checks the command from the predicted
            # state, and the FIFO holds what the robot will apply.
            controller, count = _compensated(controller, level)
            if not count:
                label = getattr(controller, "name", type(controller).__name__)
                raise ValueError(f"compensate=True needs a controller with an MPC stage; "
                                 f"controller={label!r} has none")
        return controller, [ActionDelay(level)]
    wrapped, count = _wrap_roles(controller, _mpc_role, lambda m: DelayedParamsMPC(m, level))
    if not count:
        label = getattr(controller, "name", type(controller).__name__)
        raise ValueError(f"perturbation='param_delay' needs a controller with an MPC stage reading "
                         f"('agents','mpc_params') (e.g. SRLMPCModule); controller={label!r} has "
                         f"none (the VO baselines orca/avocado/vo_polytope have no MPC parameters)")
    return wrapped, []


__all__ = ["PERTURBATIONS", "SWEEP_LEVELS", "ActionDelay", "DelayCompensatedMPC", "DelayedParamsMPC",
           "NeighbourPositionNoise", "NoisyNeighbourStates", "PerceptionNoise", "make_perturbation"]
