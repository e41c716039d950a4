"""``make_controller``: every controller of SPEC §6 by name, as a tensordict module.

Each controller reads the env's keys and writes ``("agents","action")``. MPC controllers carry the
``Formulation`` they were built with (``controller.formulation``) so that the evaluation runner
builds the env (nominal, reference, GSFs) with the same choices.
"""

from __future__ import annotations

import dataclasses
import inspect
import numbers
from pathlib import Path

from .config import SENSING_RANGE_M, Formulation, ParamSpace, RobotLimits
from .modules import baselines
from .modules.guard import BrakeGuard
from .modules.mpc import SRLMPCModule
from .modules.params import ConstantParams, StallSwitch, StuckRuleParams
from .modules.stack import Controller, controller_stack, mpc_stages  # noqa: F401 (public)
from .policy import load_srl_mpc

# The built-in controllers (``register_controller`` adds more).
MPC_CONTROLLERS = ("manual_mpc", "rule_mpc", "dist_mpc", "srl_mpc")
BASELINES = ("orca", "avocado", "vo_polytope", "sarl", "rl_rvo", "rl_rvo_reference")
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
    if name not in _BUILDERS:
        raise ValueError(f"controller={name!r} is unknown; allowed: {list(_BUILDERS)}")
    limits = overrides.pop("limits", None) or RobotLimits()
    build, is_mpc, _ = _BUILDERS[name]
    if not is_mpc:
        if formulation not in (None, "default"):
            raise ValueError(f"controller={name!r} has no MPC formulation; got {formulation!r}")
        return build(limits, **_checked_options(name, overrides))
    names = {f.name for f in dataclasses.fields(Formulation)}
    f_fields = {k: overrides.pop(k) for k in list(overrides) if k in names}
    mpc_kw = {k: overrides.pop(k) for k in ("solver", "solver_args", "rollout_solver")
              if k in overrides}
    return build(formulation, f_fields, limits, mpc_kw, **_checked_options(name, overrides))


@dataclasses.dataclass(frozen=True)
class FixedMPCConfig:
    """``manual_mpc`` / ``dist_mpc``: the fixed λ (paper Table evaluation_parameters)."""

    w_p: float = MANUAL_PARAMS[0]
    w_u: float = MANUAL_PARAMS[1]
    d_safe: float = MANUAL_PARAMS[2]


@dataclasses.dataclass(frozen=True)
class RuleMPCConfig:
    """``rule_mpc``: its base λ, and the stuck rule's options (``modules.params.StuckRuleParams``)."""

    w_p: float = RULE_BASE_PARAMS[0]
    w_u: float = RULE_BASE_PARAMS[1]
    d_safe: float = RULE_BASE_PARAMS[2]
    patience: int = 10
    hold: int = 10
    speed_threshold_mps: float = 0.05
    jump_m: float = 1.0


@dataclasses.dataclass(frozen=True)
class SRLMPCConfig:
    """``srl_mpc``: the policy file (None = the shipped one), and rule_mpc's stuck switch behind
    the learned λ (``modules.params.StallSwitch``; off by default): a robot slower than
    ``stall_speed_mps`` for ``stall_patience`` steps uses ``stall_lambda`` for ``stall_hold``."""

    checkpoint: str | None = None
    stall_switch: bool = False
    stall_lambda: tuple = RULE_SWITCHED_PARAMS
    stall_patience: int = 10
    stall_hold: int = 10
    stall_speed_mps: float = 0.05


def _keyword_fields(cls, default_of, skip=()) -> list:
    """Dataclass fields for the keyword options of ``cls``'s constructor and of
    ``HolonomicBaseline``'s (the baselines' common base), each with ``default_of(parameter)``."""
    fields, seen = [], set(skip)
    for init in (cls.__init__, baselines.heading.HolonomicBaseline.__init__):
        for p in inspect.signature(init).parameters.values():
            if p.kind is p.KEYWORD_ONLY and p.name not in seen:
                fields.append((p.name, object, dataclasses.field(default=default_of(p))))
                seen.add(p.name)
    return fields


def _vo_config(name: str, cls) -> type:
    """The config type of a VO baseline: the keyword options of its constructor and of
    ``HolonomicBaseline``'s (their defaults; ``neighbor_dist_m`` = the sensing range)."""
    fields = _keyword_fields(
        cls, lambda p: SENSING_RANGE_M if p.name == "neighbor_dist_m" else p.default)
    return dataclasses.make_dataclass(f"{cls.__name__}Config", fields, frozen=True)


def controller_config(name: str) -> type:
    """The config type of controller ``name``: a frozen dataclass of its options with their
    defaults (the MPC controllers also take ``formulation``, any ``Formulation`` field and the
    solver options, which have their own types). ``configs/controllers/<name>.yaml`` holds the
    same defaults."""
    if name not in _BUILDERS:
        raise ValueError(f"controller={name!r} is unknown; allowed: {list(_BUILDERS)}")
    return _BUILDERS[name][2]


def _checked_options(name: str, options: dict) -> dict:
    """``options`` validated against the config type of ``name`` (a clear error naming the
    unknown ones and the allowed ones)."""
    _, is_mpc, cfg = _BUILDERS[name]
    allowed = [f.name for f in dataclasses.fields(cfg)]
    unknown = sorted(set(options) - set(allowed))
    if unknown:
        more = ", plus 'formulation', any Formulation field and the solver options" if is_mpc else ""
        raise ValueError(f"make_controller({name!r}): unknown options {unknown}; allowed: "
                         f"{allowed}{more}")
    return options


def register_controller(name: str, mpc: bool, config: type | None = None):
    """Register a controller builder under ``name`` (a decorator), for :func:`make_controller`.

    An MPC builder is called as ``build(formulation, formulation_fields, limits, mpc_kw,
    **options)``; ``formulation`` is the preset name, a ``Formulation`` or None,
    ``formulation_fields`` the ``Formulation`` fields given, ``mpc_kw`` the solver options. Any
    other builder is called as ``build(limits, **options)``. Both return a :class:`Controller`.
    ``config``: the dataclass of the builder's options (:func:`controller_config`); None = an
    empty one (every option is then refused).
    """
    def deco(fn):
        if name in _BUILDERS:
            raise ValueError(f"register_controller: {name!r} is registered already")
        cfg = config or dataclasses.make_dataclass(f"{name}_config", [], frozen=True)
        _BUILDERS[name] = (fn, mpc, cfg)
        return fn

    return deco


_BUILDERS: dict[str, tuple] = {}  # name -> (builder, is_mpc, config type)


def _no_options(name: str, options: dict) -> None:
    if options:
        raise ValueError(f"make_controller({name!r}): unknown options {sorted(options)}")


def _fixed_mpc(name, formulation, f_fields, limits, mpc_kw, lam_stage):

    form = _formulation(formulation, f_fields)
    return controller_stack(name, [lam_stage], SRLMPCModule(form, limits, **mpc_kw),
                            BrakeGuard.for_formulation(form, limits))


def _lambda(name: str, options: dict, defaults: tuple) -> tuple:
    lam = {k: options.pop(k) for k in ("w_p", "w_u", "d_safe") if k in options}
    _check_lambda(name, lam)
    return tuple(lam.get(k, v) for k, v in zip(("w_p", "w_u", "d_safe"), defaults))


@register_controller("manual_mpc", mpc=True, config=FixedMPCConfig)
def _manual_mpc(formulation, f_fields, limits, mpc_kw, **options):

    w = _lambda("manual_mpc", options, MANUAL_PARAMS)
    _no_options("manual_mpc", options)
    return _fixed_mpc("manual_mpc", formulation, f_fields, limits, mpc_kw, ConstantParams(*w))


@register_controller("rule_mpc", mpc=True, config=RuleMPCConfig)
def _rule_mpc(formulation, f_fields, limits, mpc_kw, **options):

    base = _lambda("rule_mpc", options, RULE_BASE_PARAMS)
    stage = StuckRuleParams(base=base, switched=RULE_SWITCHED_PARAMS, **options)
    return _fixed_mpc("rule_mpc", formulation, f_fields, limits, mpc_kw, stage)


@register_controller("dist_mpc", mpc=True, config=FixedMPCConfig)
def _dist_mpc(formulation, f_fields, limits, mpc_kw, **options):

    w = _lambda("dist_mpc", options, MANUAL_PARAMS)
    _no_options("dist_mpc", options)
    f_fields = {"penalty": "distance", **f_fields}
    return _fixed_mpc("dist_mpc", formulation, f_fields, limits, mpc_kw, ConstantParams(*w))


@register_controller("srl_mpc", mpc=True, config=SRLMPCConfig)
def _srl_mpc(formulation, f_fields, limits, mpc_kw, checkpoint=None, stall_switch=False,
             stall_lambda=RULE_SWITCHED_PARAMS, stall_patience=10, stall_hold=10,
             stall_speed_mps=0.05, **options):

    _no_options("srl_mpc", options)
    stages = ()
    if stall_switch:
        if isinstance(stall_lambda, str) or len(stall_lambda) != 3:
            raise ValueError(f"make_controller('srl_mpc'): stall_lambda={stall_lambda!r} must be "
                             "(w_p, w_u, d_safe)")
        _check_lambda("srl_mpc", dict(zip(("w_p", "w_u", "d_safe"), stall_lambda)))
        lam = tuple(float(x) for x in stall_lambda)
        stages = (StallSwitch(lam, patience=stall_patience, hold=stall_hold,
                              speed_threshold_mps=stall_speed_mps),)
    # formulation None = the one stored in the checkpoint (what the policy was trained with).
    return load_srl_mpc(checkpoint, formulation=formulation, limits=limits, lambda_stages=stages,
                        **mpc_kw, **f_fields)


def _vo(name: str, cls_name: str):
    def build(limits, **options):
        # Decentralised (SPEC §9): a VO robot reads the robots within the sensing range only
        # (their centres within it; the MPC's rule, ``geometry/sensing.py``, also counts a
        # robot whose footprint reaches into it, so the VO robots never see more).
        options.setdefault("neighbor_dist_m", SENSING_RANGE_M)
        return Controller(name, getattr(baselines, cls_name)(limits, **options),
                          formulation=Formulation(), limits=limits, roles=("planner",))

    register_controller(name, mpc=False, config=_vo_config(name, getattr(baselines, cls_name)))(build)


_vo("orca", "OrcaController")
_vo("avocado", "AvocadoController")
_vo("vo_polytope", "VOPolytopeController")


def read_baseline_checkpoint(name: str, path=None, file: str | None = None) -> dict:
    """A learned baseline's policy file (``lightning_jobs/train_baseline.py`` writes them;
    default: the shipped ``checkpoints/<file>``, ``<name>.pt`` unless given), refused when
    missing, foreign (its ``algo`` is not ``name``) or not finite."""
    import torch

    from .policy import CHECKPOINT_DIR, check_finite

    path = Path(path) if path is not None else CHECKPOINT_DIR / (file or f"{name}.pt")
    if not path.is_file():
        raise FileNotFoundError(f"{name} checkpoint={str(path)!r} does not exist; train one with "
                                f"`python lightning_jobs/train_baseline.py --algo {name}` or pass "
                                "checkpoint=<path to its policy.pt>")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as err:
        raise ValueError(f"{name} checkpoint={str(path)!r} is not a readable torch file: "
                         f"{err}") from err
    if not isinstance(ckpt, dict) or ckpt.get("algo") != name:
        got = ckpt.get("algo") if isinstance(ckpt, dict) else type(ckpt).__name__
        raise ValueError(f"{name} checkpoint={str(path)!r} holds algo={got!r}, not {name!r}")
    check_finite(ckpt["state_dict"], f"{name} checkpoint={str(path)!r}")
    return ckpt


# Options a learned baseline's policy file stores (what it was trained to read, and the
# desired velocity it was trained towards).
_STORED = ("sensing_range_m", "max_neighbors", "v_pref", "gamma", "keep", "radius_exp_m",
           "order", "decimals", "pref_speed_mps", "slow_radius_m")


def _learned(name: str, cls_name: str, net_cls, algo: str | None = None):
    """Register learned baseline ``name``: class ``cls_name`` on a network of ``net_cls``,
    loading policy files of ``algo`` (default ``name``), by default the shipped
    ``checkpoints/<name>.pt``."""
    cls = getattr(baselines, cls_name)
    algo = algo or name

    def build(limits, checkpoint=None, **options):
        ckpt = read_baseline_checkpoint(algo, checkpoint, f"{name}.pt")
        net = net_cls()
        net.load_state_dict(ckpt["state_dict"])
        net.eval()
        # What the policy was trained to read (sensing range, neighbours), unless overridden.
        known = {*inspect.signature(cls.__init__).parameters,
                 *inspect.signature(baselines.HolonomicBaseline.__init__).parameters}
        stored = {k: v for k, v in ckpt.get("options", {}).items() if k in known}
        given = {k: v for k, v in options.items() if not (k in _STORED and v is None)}
        module = cls(limits, network=net, **{**stored, **given})
        # No MPC stage reads the detour: the env need not plan it.
        return Controller(name, module, formulation=Formulation(detour=False), limits=limits,
                          roles=("planner",))

    # None = the value the policy file stores (else the class default).
    fields = [("checkpoint", object, dataclasses.field(default=None)), *_keyword_fields(
        cls, lambda p: None if p.name in _STORED else p.default, skip=("network",))]
    config = dataclasses.make_dataclass(f"{cls.__name__}Config", fields, frozen=True)
    register_controller(name, mpc=False, config=config)(build)


_learned("sarl", "SARLPolicy", lambda: baselines.sarl.SARLValueNetwork())
_learned("rl_rvo", "RLRVOController", lambda: baselines.rl_rvo.RVOActorCritic())
# The reference's own pre-trained RL-RVO (rl_rvo_nav, MIT), converted by
# ``lightning_jobs/import_rl_rvo_reference.py``: the policy the paper ran.
_learned("rl_rvo_reference", "RLRVOController", lambda: baselines.rl_rvo.RVOActorCritic(),
         algo="rl_rvo")


def read_controller_file(path) -> dict:
    """The mapping of a controller file (``controller: NAME`` plus its options), refused with
    a clear error when the file is missing or has no ``controller`` key."""
    from pathlib import Path

    import yaml

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"controller_from_file: {path}: no such file (does not exist)")
    cfg = yaml.safe_load(path.read_text()) or {}
    if not isinstance(cfg, dict) or "controller" not in cfg:
        raise ValueError(f"controller_from_file: {path} must be a mapping with a 'controller' "
                         f"key (one of {list(_BUILDERS)})")
    return cfg


def controller_from_file(path, **overrides):
    """A controller from a YAML file: ``controller: NAME`` plus its options, e.g.

        controller: manual_mpc
        formulation: default      # a preset (MPC controllers)
        w_u: 5.0                  # λ, Formulation fields, solver options, constructor keywords

    ``overrides`` win over the file. ``configs/controllers/`` holds one file per controller with
    its defaults."""
    cfg = {**read_controller_file(path), **overrides}
    return make_controller(cfg.pop("controller"), **cfg)
