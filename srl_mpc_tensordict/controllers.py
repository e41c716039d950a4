"""``make_controller``: every controller of SPEC §6 by name, as a tensordict module.

Each controller reads the env's keys and writes ``("agents","action")``. MPC controllers carry the
``Formulation`` they were built with (``controller.formulation``) so that the evaluation runner
builds the env (nominal, reference, GSFs) with the same choices.
"""

from __future__ import annotations

import dataclasses
import numbers

from tensordict.nn import TensorDictModuleBase

from .config import SENSING_RANGE_M, Formulation, ParamSpace, RobotLimits
from .modules.stack import Controller, controller_stack, mpc_stages  # noqa: F401 (public)

MPC_CONTROLLERS = ("manual_mpc", "rule_mpc", "dist_mpc", "srl_mpc")
BASELINES = ("orca", "avocado", "vo_polytope")
CONTROLLERS = MPC_CONTROLLERS + BASELINES

# SPEC §6 / paper Table evaluation_parameters.
MANUAL_PARAMS = (0.01, 10.0, 0.2)
RULE_BASE_PARAMS = (0.01, 10.0, 0.30)
RULE_SWITCHED_PARAMS = (1.0, 0.1, 0.20)


def _formulation(formulation, fields: dict) -> Formulation:
    if isinstance(formulation, Formulation):
        return formulation.replace(**fields) if fields else formulation
    return Formulation.preset(formulation, **fields)


def _check_lambda(controller: str, lam: dict) -> None:
    """Refuse a fixed λ component that is no real number or lies outside Λ (the ``ParamSpace``
    low/high box every λ of SPEC §5 lives in)."""
    space = ParamSpace()
    for i, key in enumerate(("w_p", "w_u", "d_safe")):
        if key not in lam:
            continue
        value, lo, hi = lam[key], space.low[i], space.high[i]
        if isinstance(value, bool) or not isinstance(value, numbers.Real):
            raise TypeError(f"make_controller({controller!r}): {key}={value!r} must be a real "
                            f"number in [{lo}, {hi}]")
        if not lo <= value <= hi:
            raise ValueError(f"make_controller({controller!r}): {key}={value!r} is outside the "
                             f"allowed range [{lo}, {hi}] (ParamSpace low/high)")


def make_controller(name: str, formulation: str | Formulation | None = None, **overrides):
    """Build a controller of SPEC §6.

    Args:
        name: one of ``CONTROLLERS``.
        formulation: ``"default"`` (our measured defaults), ``"literal"`` (SPEC §4 as written) or a
            :class:`Formulation` (MPC controllers only).
        **overrides: any ``Formulation`` field (e.g. ``rho_obs=1000``); ``w_p``, ``w_u``,
            ``d_safe`` for the fixed-parameter MPCs; ``solver``, ``solver_args``, ``rollout_solver``,
            ``limits``;
            ``checkpoint`` for ``srl_mpc`` (default: the shipped policy); constructor keywords for the baselines.

    Returns:
        A :class:`Controller` (a ``TensorDictSequential``) writing ``("agents","action")``.
    """
    if name not in CONTROLLERS:
        raise ValueError(f"controller={name!r} is unknown; allowed: {list(CONTROLLERS)}")
    limits = overrides.pop("limits", None) or RobotLimits()
    if name in BASELINES:
        if formulation not in (None, "default"):
            raise ValueError(f"controller={name!r} has no MPC formulation; got {formulation!r}")
        from .modules import baselines

        cls = {"orca": baselines.OrcaController, "avocado": baselines.AvocadoController,
               "vo_polytope": baselines.VOPolytopeController}[name]
        # Decentralised (SPEC §9): a VO robot reads the robots within the sensing range only
        # (their centres within it; the MPC's rule, ``geometry/sensing.py``, also counts a
        # robot whose footprint reaches into it, so the VO robots never see more).
        overrides.setdefault("neighbor_dist_m", SENSING_RANGE_M)
        return Controller(name, cls(limits, **overrides), formulation=Formulation(), limits=limits)

    from .modules.guard import BrakeGuard
    from .modules.mpc import SRLMPCModule
    from .modules.params import ConstantParams, StuckRuleParams

    names = {f.name for f in dataclasses.fields(Formulation)}
    f_fields = {k: overrides.pop(k) for k in list(overrides) if k in names}
    if name == "dist_mpc":
        f_fields.setdefault("penalty", "distance")
    mpc_kw = {k: overrides.pop(k) for k in ("solver", "solver_args", "rollout_solver")
              if k in overrides}
    if name == "srl_mpc":
        from .policy import load_srl_mpc

        checkpoint = overrides.pop("checkpoint", None)
        if overrides:
            raise ValueError(f"make_controller('srl_mpc'): unknown options {sorted(overrides)}")
        # formulation None = the one stored in the checkpoint (what the policy was trained with).
        return load_srl_mpc(checkpoint, formulation=formulation, limits=limits, **mpc_kw,
                            **f_fields)
    form = _formulation(formulation, f_fields)
    lam = {k: overrides.pop(k) for k in ("w_p", "w_u", "d_safe") if k in overrides}
    _check_lambda(name, lam)
    if name == "rule_mpc":
        base = tuple(lam.get(k, v) for k, v in zip(("w_p", "w_u", "d_safe"), RULE_BASE_PARAMS))
        params: TensorDictModuleBase = StuckRuleParams(base=base, switched=RULE_SWITCHED_PARAMS,
                                                       **overrides)
    else:
        if overrides:
            raise ValueError(f"make_controller({name!r}): unknown options {sorted(overrides)}")
        w = tuple(lam.get(k, v) for k, v in zip(("w_p", "w_u", "d_safe"), MANUAL_PARAMS))
        params = ConstantParams(*w)
    return controller_stack(name, [params], SRLMPCModule(form, limits, **mpc_kw),
                            BrakeGuard.for_formulation(form, limits))
