"""SRL-MPC, TorchRL-native: shape-aware HOCBF-MPC whose weights a PPO policy adapts online.

Public API (SPEC §8)::

    from srl_mpc_tensordict import make_env, make_controller, evaluate, SRLMPCModule, ParameterUpdate
"""

from importlib import import_module

__version__ = "0.1.0"

_LAZY = {
    "make_env": "srl_mpc_tensordict.envs",
    "PolygonCrowdEnv": "srl_mpc_tensordict.envs",
    "make_controller": "srl_mpc_tensordict.controllers",
    "SRLMPCModule": "srl_mpc_tensordict.modules.mpc",
    "ParameterUpdate": "srl_mpc_tensordict.modules.params",
    "evaluate": "srl_mpc_tensordict.evaluation",
    "Formulation": "srl_mpc_tensordict.config",
    "RobotLimits": "srl_mpc_tensordict.config",
}


def __getattr__(name):
    # Lazy so that importing the geometry layer does not pull in cvxpy/torchrl.
    if name in _LAZY:
        return getattr(import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'srl_mpc_tensordict' has no attribute {name!r}")


__all__ = list(_LAZY)
