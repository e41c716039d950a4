"""Velocity-obstacle baselines of SPEC §6 as tensordict controllers (issue 7).

* :class:`OrcaController` (``orca``): ORCA through RVO2 (``pyrvo``).
* :class:`AvocadoController` (``avocado``): our ORCA with opinion-dynamics responsibilities.
* :class:`VOPolytopeController` (``vo_polytope``): polygon velocity obstacles, sampled choice.
* :class:`~.sarl.SARLPolicy` (``sarl``) and :class:`~.rl_rvo.RLRVOController` (``rl_rvo``): the
  learned baselines, trained here (``lightning_jobs/train_baseline.py``).

All read the env's keys and write ``("agents","action")`` = (v, ω) through the shared heading
controller (:func:`holonomic_to_unicycle`).
"""

from srl_mpc_tensordict.modules.baselines import rl_rvo, sarl
from srl_mpc_tensordict.modules.baselines.avocado import AvocadoController
from srl_mpc_tensordict.modules.baselines.heading import (
    HolonomicBaseline,
    holonomic_to_unicycle,
    preferred_velocity,
)
from srl_mpc_tensordict.modules.baselines.orca import OrcaController, orca_velocities
from srl_mpc_tensordict.modules.baselines.rl_rvo import RLRVOController
from srl_mpc_tensordict.modules.baselines.sarl import SARLPolicy
from srl_mpc_tensordict.modules.baselines.vo_polytope import VOPolytopeController, polygon_vo

__all__ = [
    "AvocadoController",
    "HolonomicBaseline",
    "OrcaController",
    "RLRVOController",
    "SARLPolicy",
    "VOPolytopeController",
    "holonomic_to_unicycle",
    "orca_velocities",
    "polygon_vo",
    "preferred_velocity",
]
