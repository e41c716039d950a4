"""The controller stack: one function builds every MPC controller's pipeline.

    λ stage (a constant, a rule, or the learned policy and ParameterUpdate) → SRLMPCModule
    → BrakeGuard (→ both inside LatencyAdaptiveMPC where the formulation asks for it)

:func:`controller_stack` builds it for the fixed-λ MPCs (``make_controller``) and for the learned
``srl_mpc`` (``policy.deployed_controller``) alike; robustness perturbations wrap its stages
(``perturbations.py``) without reaching into the modules.
"""

from __future__ import annotations

from tensordict.nn import TensorDictModuleBase, TensorDictSequential

from ..config import Formulation, ParamSpace, RobotLimits
from ..perception.transforms import Perception
from .latency import LatencyAdaptiveMPC


class Controller(TensorDictSequential):
    """A named controller pipeline; ``reset()`` clears per-episode state of its modules."""

    def __init__(self, name: str, *modules, formulation: Formulation | None = None,
                 params: ParamSpace | None = None, limits: RobotLimits | None = None):
        super().__init__(*modules)
        self.name = name
        self.formulation = formulation
        self.params = params
        self.limits = limits or RobotLimits()

    def perception(self, extent_m: tuple[float, float] = (-1.0, 11.0), pad_vertices: int = 9):
        """The TorchRL transform that gives this controller, on any env exposing the raw keys
        (state, velocity, goal, footprint; see ``perception/transforms.py``), everything it
        reads: ``TransformedEnv(my_env, ctrl.perception())``. It runs the perception of
        ``PolygonCrowdEnv``, with this controller's formulation, limits and initial λ.
        ``extent_m``: the detour's grid [m] (the workspace and a margin); ``pad_vertices``:
        see :class:`~srl_mpc_tensordict.perception.transforms.Perception`."""
        from torchrl.envs import Compose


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
    steps = mpc.formulation.latency_max_steps
    if not steps:
        return [mpc, *guard]
    return [LatencyAdaptiveMPC(mpc, guard[0] if guard else None, max_steps=steps)]


def controller_stack(name: str, lam_stages: list[TensorDictModuleBase], mpc, guard: list,
                     params: ParamSpace | None = None) -> Controller:
    """The controller ``name``: ``lam_stages`` (the modules that write ``("agents",
    "mpc_params")``), then the MPC and its guard (:func:`mpc_stages`). It carries the MPC's
    formulation and limits, and ``params`` (the λ space with the initial λ a learned
    controller was trained with), so that ``env_kwargs()`` and ``perception()`` match it."""
    return Controller(name, *lam_stages, *mpc_stages(mpc, guard), formulation=mpc.formulation,
                      params=params, limits=mpc.limits)


__all__ = ["Controller", "controller_stack", "mpc_stages"]
