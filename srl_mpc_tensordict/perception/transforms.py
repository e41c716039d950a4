"""The perception stage as a TorchRL transform, for any env that exposes the raw keys.

    env = TransformedEnv(MyEnv(), ctrl.perception())

``MyEnv`` exposes, under ``"agents"`` (batch ``(B, N)``):

- ``state`` (3) x, y [m], θ [rad]; ``velocity`` (2) the last *applied* v [m/s], ω [rad/s];
- ``goal`` (2) [m]; ``footprint`` (V, 2) body-frame CCW vertices [m] of a convex polygon;
- optionally ``start`` (2) [m] (where the reference path begins; default: the position at the
  robot's last reset), ``arrived`` and ``collided`` (1) bool, or ``active`` (1) bool alone (a
  robot that is not active counts as stopped), and ``("obstacles", "vertices")`` (M, W, 2)
  world vertices [m] of fixed obstacle parts.

:class:`Perception` adds everything the controllers of ``make_controller`` read (SPEC §8.1):
``nominal``, ``reference``, ``gsf``, ``observation``, ``mpc_params``, plus ``start``,
``arrived``, ``collided`` and ``active`` where the env gives none. It runs the
:class:`~srl_mpc_tensordict.perception.perceiver.Perceiver`, exactly as on ``PolygonCrowdEnv``
(``make_env`` appends this same transform), so on the same world it gives the same observation.
It computes in float64 from the raw keys and writes the
raw float keys back as float32, the dtype of the project env's observation: an env that keeps
float64 raw keys is perceived exactly as the project env perceives its own state.

The transform remembers, per robot, the λ its controller wrote (``mpc_params`` of the step's
input), the last MPC plan, the robots it has sensed and the detour's maps. A world reset
(``"_reset"``, or a full reset) forgets that world. A robot reset (``("agents", "_reset")``, the
partial resets of training) forgets the robots the env redrew: those whose state, goal or
footprint changed (a robot flagged but left in place, e.g. one parked at its goal, is still the
same robot); the worlds with no redrawn robot repeat the step's shapely and detour results.

``make_env`` builds ``TransformedEnv(PolygonCrowdEnv(...), Compose(Perception(...), ...))``: the
project env is perceived by this transform too.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs.transforms import Compose, Transform

from .. import keys as K
from ..config import Formulation, ParamSpace, RobotLimits
from ..geometry.gsf import polygons_from_vertices
from .perceiver import Perceiver, Scene

_F64 = torch.float64


class MissingKeyError(KeyError):
    """A raw key the perception needs is not in the env's tensordict (readable message)."""

    def __str__(self) -> str:
        return str(self.args[0])
_RAW = (K.STATE, K.VELOCITY, K.GOAL, K.FOOTPRINT)


class Perception(Transform):
    """Nominal, reference (with the detour), sensing, GSFs and the policy's observation from the
    raw keys of any env (see the module docstring).

    Args:
        formulation: the controller's :class:`~srl_mpc_tensordict.config.Formulation`
            (``ctrl.formulation``; default: the default preset).
        limits: robot limits (Δt, v_ref, ω_max); default :class:`RobotLimits`.
        params: the λ space and initial λ (``ctrl.params`` for a learned controller).
        extent_m: (low, high) of the detour's grid [m]: the workspace and a margin.
        pad_vertices: footprints with fewer vertices are padded to this many by repeating
            their last vertex, as ``PolygonCrowdEnv`` pads them (``WorldConfig.vertices_range``'s
            upper end, 9). The polygon is the same, but GEOS's choice among equally near points
            (parallel edges facing each other) follows the vertex sequence, so the same padding
            gives the same GSF directions.
    """

    def __init__(self, formulation: Formulation | None = None, limits: RobotLimits | None = None,
                 params: ParamSpace | None = None, extent_m: tuple[float, float] = (-1.0, 11.0),
                 pad_vertices: int = 9):
        super().__init__(in_keys=[], out_keys=[])
        self.formulation = formulation or Formulation()
        self.limits = limits or RobotLimits()
        self.params = params or ParamSpace()
        self.extent_m = extent_m
        self.pad_vertices = int(pad_vertices)
        self.perceiver: Perceiver | None = None
        # Optional perception model that replaces the exact GSFs (``perturbations.PerceptionNoise``
        # installs one): a callable (scene, episode (B,), step (B,), visible, PerceptionOptions,
        # robot_world (B,N,T+1,V,2), nominal_states (B,N,T+1,3), active (B,N)) -> GSF.
        self.gsf_model = None
        self._start: torch.Tensor | None = None
        self._obstacle_cache = None  # (vertices, shapely polygons) of the last obstacle parts
        self._last_raw: tuple[torch.Tensor, ...] | None = None  # (state, goal, footprint) last seen

    # ------------------------------------------------------------------ reading the raw keys
    def _raw(self, td: TensorDictBase, key, what: str) -> torch.Tensor:
        value = td.get(key, None)
        if value is None:
            raise MissingKeyError(f"Perception: the env's tensordict has no {key!r} ({what}); present: "
                           f"{sorted(str(k) for k in td.keys(True, True))}")
        return value

    def _scene(self, td: TensorDictBase) -> Scene:
        state = self._raw(td, K.STATE, "(B, N, 3) x, y [m], θ [rad]").to(_F64)
        if state.dim() != 3 or state.shape[-1] != 3:
            raise ValueError(f"Perception: {K.STATE!r} has shape {tuple(state.shape)}; expected "
                             "(B, N, 3)")
        b, n = state.shape[:2]
        vel = self._raw(td, K.VELOCITY, "(B, N, 2) last applied v [m/s], ω [rad/s]").to(_F64)
        goal = self._raw(td, K.GOAL, "(B, N, 2) [m]").to(_F64)
        foot = self._raw(td, K.FOOTPRINT, "(B, N, V, 2) body-frame vertices [m]").to(_F64)
        for key, value, shape in ((K.VELOCITY, vel, (b, n, 2)), (K.GOAL, goal, (b, n, 2))):
            if tuple(value.shape) != shape:
                raise ValueError(f"Perception: {key!r} has shape {tuple(value.shape)}; expected "
                                 f"{shape}")
        if foot.dim() != 4 or tuple(foot.shape[:2]) != (b, n) or foot.shape[-1] != 2:
            raise ValueError(f"Perception: {K.FOOTPRINT!r} has shape {tuple(foot.shape)}; "
                             f"expected (B, N, V, 2) = ({b}, {n}, V, 2)")
        if foot.shape[2] < self.pad_vertices:
            last = foot[:, :, -1:].expand(-1, -1, self.pad_vertices - foot.shape[2], -1)
            foot = torch.cat([foot, last], 2)
        arrived, collided = td.get(K.ARRIVED, None), td.get(K.COLLIDED, None)
        if arrived is None or collided is None:
            active = td.get(K.ACTIVE, None)
            stopped = (torch.zeros(b, n, dtype=torch.bool) if active is None
                       else ~active.reshape(b, n).bool())
            arrived = stopped if arrived is None else arrived.reshape(b, n).bool()
            collided = torch.zeros_like(stopped) if collided is None else collided.reshape(b, n).bool()
        else:
            arrived, collided = arrived.reshape(b, n).bool(), collided.reshape(b, n).bool()
        start = td.get(K.START, None)
        start = self._start if start is None else start.to(_F64)
        obstacles = td.get(K.OBSTACLE_VERTICES, None)
        geoms = None
        if obstacles is not None and obstacles.shape[1]:
            obstacles = obstacles.to(_F64)
            # Obstacle parts do not move: their polygons are built again only when they change.
            cached = self._obstacle_cache
            if cached is None or not torch.equal(cached[0], obstacles):
                self._obstacle_cache = cached = (obstacles.clone(),
                                                 polygons_from_vertices(obstacles.numpy()))
            geoms = cached[1]
        else:
            obstacles = None
        return Scene(state, vel, goal, start, foot, arrived, collided, obstacles, geoms)

    def _gsf_fn(self, td: TensorDictBase, sc: Scene):
        model = self.gsf_model
        if model is None:
            return None
        for key in ("episode", "step"):
            if key not in td.keys():  # noqa: SIM118
                raise MissingKeyError(f"Perception: the perception model {model!r} needs the "
                                      f"env's root {key!r} entry (B,) (the noise draws are keyed "
                                      f"by it)")
        episode, step = td.get("episode").reshape(-1), td.get("step").reshape(-1)
        # (visible is read when the perceiver calls the model: after this step's sensing)
        return lambda rw, nom, active: model(sc, episode, step, self.perceiver.visible(
            sc.n_obstacles), self.perceiver.options, rw, nom, active)

    def _write(self, td: TensorDictBase, sc: Scene, worlds: torch.Tensor | None = None
               ) -> TensorDictBase:
        seen = self.perceiver.observe(sc, None, worlds, self._gsf_fn(td, sc))
        self._last_raw = (sc.state, sc.goal, sc.footprint)
        f32 = lambda x: x.to(torch.float32)
        agents = td.get(K.AGENTS)
        for name, value in (("state", sc.state), ("velocity", sc.velocity), ("goal", sc.goal),
                            ("start", sc.start), ("footprint", sc.footprint)):
            agents.set(name, f32(value))
        for name, value in (("arrived", sc.arrived), ("collided", sc.collided),
                            ("active", ~sc.stopped)):
            if name not in agents.keys():  # noqa: SIM118 (a TensorDict has no "in")
                agents.set(name, value[..., None].clone())
        agents.update(seen)
        if sc.obstacles is not None:
            td.set(K.OBSTACLE_VERTICES, f32(sc.obstacles))
        return td

    def _redrawn(self, sc: Scene, robots: torch.Tensor) -> torch.Tensor:
        """``(B, N)`` bool: the robots of ``robots`` whose state, goal or footprint changed since
        the last observation (all of them when there is none)."""
        if self._last_raw is None or self._last_raw[2].shape != sc.footprint.shape:
            return robots.clone()
        state, goal, foot = self._last_raw
        same = ((state == sc.state).all(-1) & (goal == sc.goal).all(-1)
                & (foot == sc.footprint).flatten(2).all(-1))
        return robots & ~same

    # ------------------------------------------------------------------ transform hooks
    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase
               ) -> TensorDictBase:
        sc = self._scene(tensordict_reset)
        b, n = sc.state.shape[:2]
        keys = set(tensordict.keys(True)) if tensordict is not None else set()
        if self._start is None or tuple(self._start.shape[:2]) != (b, n):
            self._perceiver_for(b, n)
            self._start, self._last_raw = sc.state[..., :2].clone(), None
            keys = set()
        if "_reset" in keys or K.RESET not in keys:
            worlds = (tensordict.get("_reset").reshape(b) if "_reset" in keys
                      else torch.ones(b, dtype=torch.bool))
            self._forget(worlds[:, None].expand(b, n), worlds, sc)
            return self._write(tensordict_reset, self._rescene(tensordict_reset, sc))
        redrawn = self._redrawn(sc, tensordict.get(K.RESET).reshape(b, n).bool())
        self._forget(redrawn, redrawn.all(1), sc)
        changed = redrawn.any(1)
        return self._write(tensordict_reset, self._rescene(tensordict_reset, sc), changed)

    def _rescene(self, td: TensorDictBase, sc: Scene) -> Scene:
        """The scene after a reset: read again only where the env writes no ``start`` (the
        reference paths of the robots just forgotten begin where they stand now)."""
        return sc if K.START in td.keys(True) else self._scene(td)

    def _perceiver_for(self, b: int, n: int) -> None:
        if self.perceiver is None or (self.perceiver.b, self.perceiver.n) != (b, n):
            self.perceiver = Perceiver(b, n, self.formulation, self.limits, self.params,
                                       extent_m=self.extent_m)

    def _forget(self, robots: torch.Tensor, worlds: torch.Tensor, sc: Scene) -> None:
        """Forget the worlds ``worlds`` ((B,) bool) and the robots ``robots`` ((B, N) bool) of
        the other worlds, and restart their reference paths where they stand (when the env
        writes no ``start``)."""
        whole = worlds.nonzero()[:, 0].tolist()
        self.perceiver.reset_worlds(whole)
        for bi, i in (robots & ~worlds[:, None]).nonzero().tolist():
            self.perceiver.reset_robot(bi, i)
        self.perceiver.reset_detour((robots.any(1) & ~worlds).nonzero()[:, 0].tolist())
        self._start = torch.where(robots[..., None], sc.state[..., :2], self._start)

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase
              ) -> TensorDictBase:
        if self.perceiver is None:
            raise RuntimeError("Perception: step before reset; call env.reset() first")
        self.perceiver.take_commands(tensordict)
        return self._write(next_tensordict, self._scene(next_tensordict))

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:  # pragma: no cover
        raise RuntimeError("Perception needs the step's input (the controller's λ and plan); "
                           "it runs inside a TransformedEnv only")

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        state = observation_spec[K.STATE]
        foot = observation_spec[K.FOOTPRINT]
        bn = tuple(state.shape[:-1])
        if len(bn) == 2:  # the perceiver exists as soon as the transform knows (B, N)
            self._perceiver_for(*bn)
        t, k = self.formulation.horizon, self.formulation.n_neighbors
        v = max(foot.shape[-2], self.pad_vertices)
        n = bn[-1]
        m = observation_spec[K.OBSTACLE_VERTICES].shape[-3] if K.OBSTACLE_VERTICES in \
            observation_spec.keys(True) else 0
        u = lambda *s: Unbounded(shape=(*bn, *s), dtype=torch.float32)
        flag = lambda: Categorical(2, shape=(*bn, 1), dtype=torch.bool)
        agents = observation_spec[K.AGENTS]
        for name, shape in (("state", (3,)), ("velocity", (2,)), ("goal", (2,)), ("start", (2,)),
                            ("footprint", (v, 2))):
            agents[name] = u(*shape)
        for name in ("arrived", "collided", "active"):
            if name not in agents.keys():  # noqa: SIM118 (a TensorDict has no "in")
                agents[name] = flag()
        ps = self.params
        agents["nominal"] = Composite(states=u(t + 1, 3), controls=u(t, 2), shape=bn)
        agents["reference"] = Composite(states=u(t, 3), controls=u(t, 2), shape=bn)
        agents["gsf"] = Composite(
            neighbor=Bounded(-1, n + m - 1, shape=(*bn, k), dtype=torch.long),
            direction=Bounded(-1.0, 1.0, shape=(*bn, k, t, 2)), distance=u(k, t),
            static=Categorical(2, shape=(*bn, k), dtype=torch.bool), shape=bn)
        # (with a device: a device-less Composite cannot hold a key named "self")
        agents["observation"] = Composite({"gsf": u(3, k, t), "self": u(4)}, shape=bn,
                                          device=agents.device or torch.device("cpu"))
        agents["mpc_params"] = Bounded(torch.tensor(ps.low).expand(*bn, 3),
                                       torch.tensor(ps.high).expand(*bn, 3), shape=(*bn, 3))
        if m:
            spec = observation_spec[K.OBSTACLE_VERTICES]
            observation_spec[K.OBSTACLE_VERTICES] = Unbounded(shape=spec.shape,
                                                              dtype=torch.float32)
        return observation_spec

    def __repr__(self) -> str:
        return f"{type(self).__name__}(horizon={self.formulation.horizon}, " \
               f"detour={self.formulation.detour}, sensing_range_m={self.formulation.sensing_range_m})"


def find_perception(env, who: str = "find_perception") -> Perception:
    """The :class:`Perception` transform of ``env`` (a ``TransformedEnv``, or the transforms'
    parent env that a transform sees as ``self.parent``); a clear error where it has none."""
    if env is None:
        raise RuntimeError(f"{who}: append it to an env (TransformedEnv) before use")
    transform = getattr(env, "transform", None)
    stack = list(transform) if isinstance(transform, Compose) else [transform]
    for t in stack:
        if isinstance(t, Perception):
            return t
    base = getattr(env, "base_env", None)
    if base is not None and base is not env:
        return find_perception(base, who)
    raise RuntimeError(f"{who}: the env has no Perception transform; build it with make_env(...) "
                       f"or TransformedEnv(env, ctrl.perception())")


__all__ = ["MissingKeyError", "Perception", "find_perception"]
