"""The controller stack: one function builds every MPC controller's pipeline.

    λ stage (a constant, a rule, or the learned policy and ParameterUpdate) → SRLMPCModule
    → BrakeGuard (→ both inside LatencyAdaptiveMPC where the formulation asks for it)

:func:`controller_stack` builds it for the fixed-λ MPCs (``make_controller``) and for the learned
``srl_mpc`` (``policy.deployed_controller``) alike. A :class:`Controller` names the role of each of its
stages (:data:`ROLES`), and robustness perturbations (``perturbations.py``) wrap stages by role
through :meth:`Controller.stages` and :meth:`Controller.with_stages`, without reaching into the
modules.
"""

from __future__ import annotations

from tensordict.nn import TensorDictModuleBase, TensorDictSequential
from torchrl.envs import Compose

from ..config import Formulation, ParamSpace, RobotLimits
from ..perception.transforms import Perception
from .latency import LatencyAdaptiveMPC

# The roles of a controller's stages: the modules that write λ ("lambda"), the MPC ("mpc"),
# the BrakeGuard behind it ("guard"), the MPC and its guard inside the latency estimate
# ("latency_mpc"), a planner that reads the neighbours' raw states (the VO baselines,
# "planner"), and any other stage ("stage", matched by its keys where a role is needed).
ROLES = ("lambda", "mpc", "guard", "latency_mpc", "planner", "stage")


class Controller(TensorDictSequential):
    """A named controller pipeline; ``reset()`` clears per-episode state of its modules.

    Args:
        name: the controller's name (``make_controller``'s).
        *modules: its stages, run in order.
        formulation, params, limits: what its env must produce (``env_kwargs``, ``perception``).
        roles: one of :data:`ROLES` per stage (default ``"stage"`` for each).
    """

    def __init__(self, name: str, *modules, formulation: Formulation | None = None,
                 params: ParamSpace | None = None, limits: RobotLimits | None = None,
                 roles=None):
        super().__init__(*modules)
        self.name = name
        self.formulation = formulation
        self.params = params
        self.limits = limits or RobotLimits()
        roles = ("stage",) * len(modules) if roles is None else tuple(roles)
        bad = [r for r in roles if r not in ROLES]
        if len(roles) != len(modules) or bad:
            raise ValueError(f"Controller {name!r}: roles={roles} must name one of {ROLES} per "
                             f"stage ({len(modules)} stages)")
        self.roles = roles

    def stages(self) -> list[tuple[str, TensorDictModuleBase]]:
        """``(role, module)`` for each stage, in order."""
        return list(zip(self.roles, self.module))

    def with_stages(self, stages) -> Controller:
        """A controller like this one (name, formulation, λ space, limits) that runs ``stages``,
        ``(role, module)`` pairs, instead; the modules are shared, not copied."""
        roles = tuple(r for r, _ in stages)
        return Controller(self.name, *(m for _, m in stages), formulation=self.formulation,
                          params=self.params, limits=self.limits, roles=roles)

    def perception(self, extent_m: tuple[float, float] = (-1.0, 11.0), pad_vertices: int = 9):
        """The TorchRL transform that gives this controller, on any env exposing the raw keys
        (state, velocity, goal, footprint; see ``perception/transforms.py``), everything it
        reads: ``TransformedEnv(my_env, ctrl.perception())``. It runs the perception of
        ``PolygonCrowdEnv``, with this controller's formulation, limits and initial λ.
        ``extent_m``: the detour's grid [m] (the workspace and a margin); ``pad_vertices``:
        see :class:`~srl_mpc_tensordict.perception.transforms.Perception`."""
        return Compose(Perception(self.formulation, self.limits, self.params, extent_m=extent_m,
                                  pad_vertices=pad_vertices))

    def env_kwargs(self) -> dict:
        """``make_env`` keywords this controller needs: the ``formulation`` its env must produce
        observations for and, for a learned controller, the λ ``params`` (initial value) it was
        trained with."""
        out = {}
        if self.formulation is not None:
            out["formulation"] = self.formulation
        if self.params is not None:
            out["params"] = self.params
        return out

    def reset(self):
        for m in self.module:
            if hasattr(m, "reset"):
                m.reset()


def mpc_stages(mpc, guard: list) -> list:
    """The MPC stage and its guard (a list of 0 or 1), as the controller runs them: wrapped in
    :class:`~srl_mpc_tensordict.modules.latency.LatencyAdaptiveMPC` where the MPC's formulation
    sets ``latency_max_steps``."""
    steps = mpc.formulation.stage("guard").latency_max_steps
    if not steps:
        return [mpc, *guard]
    return [LatencyAdaptiveMPC(mpc, guard[0] if guard else None, max_steps=steps)]


def controller_stack(name: str, lam_stages: list[TensorDictModuleBase], mpc, guard: list,
                     params: ParamSpace | None = None) -> Controller:
    """The controller ``name``: ``lam_stages`` (the modules that write ``("agents",
    "mpc_params")``), then the MPC and its guard (:func:`mpc_stages`). It carries the MPC's
    formulation and limits, and ``params`` (the λ space with the initial λ a learned
    controller was trained with), so that ``env_kwargs()`` and ``perception()`` match it."""
    stages = mpc_stages(mpc, guard)
    roles = ("lambda",) * len(lam_stages) + (
        ("latency_mpc",) if isinstance(stages[0], LatencyAdaptiveMPC) else ("mpc", "guard")[:len(stages)])
    return Controller(name, *lam_stages, *stages, formulation=mpc.formulation, params=params,
                      limits=mpc.limits, roles=roles)


__all__ = ["ROLES", "Controller", "controller_stack", "mpc_stages"]
