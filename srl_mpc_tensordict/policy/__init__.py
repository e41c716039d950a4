"""The learned part of SRL-MPC: the Δλ policy, its critic, and the shipped checkpoint.

``make_srl_mpc_policy`` builds the collection pipeline ``actor → ParameterUpdate → SRLMPCModule`` (one
``TensorDictSequential``) and the modules PPO needs; ``load_srl_mpc`` turns a checkpoint into the
``srl_mpc`` controller (deterministic actor: the mode of the squashed Gaussian).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path

import torch
from tensordict import TensorDictBase
from tensordict.nn import (
    InteractionType,
    TensorDictModule,
    TensorDictModuleBase,
    TensorDictSequential,
    set_interaction_type,
)
from torch import nn
from torchrl.modules import ProbabilisticActor, TanhNormal

from .. import keys as K
from ..config import Formulation, ParamSpace, RobotLimits
from ..modules.guard import BrakeGuard
from ..modules.mpc import DEFAULT_ROLLOUT_SOLVER, DEFAULT_SOLVER, SRLMPCModule
from ..modules.params import ParameterUpdate
from ..modules.stack import controller_stack
from .networks import ActorHead, CriticHead, GSFEncoder

FEATURE = (K.AGENTS, "feature")  # (*batch, 36) shared encoder output
LOC = (K.AGENTS, "loc")  # (*batch, 3) pre-tanh location of Δλ
SCALE = (K.AGENTS, "scale")  # (*batch, 3) pre-tanh scale of Δλ
LOG_PROB = (K.AGENTS, "delta_params_log_prob")  # (*batch,) log π(Δλ | o)
VALUE = (K.AGENTS, "state_value")  # (*batch, 1) V(o)

CHECKPOINT_FORMAT = "srl-mpc-policy/1"
CHECKPOINT_DIR = Path(__file__).resolve().parent.parent / "checkpoints"
DEFAULT_CHECKPOINT = CHECKPOINT_DIR / "srl_mpc.pt"


class PolicyNetworks(nn.Module):
    """All trainable weights: the shared GSF encoder, the actor head and the critic head."""

    def __init__(self, init_log_scale: float = -1.0):
        super().__init__()
        self.encoder = GSFEncoder()
        self.actor = ActorHead(self.encoder.out_dim, init_log_scale=init_log_scale)
        self.critic = CriticHead(self.encoder.out_dim)


@dataclass
class SRLMPCPolicy:
    """What :func:`make_srl_mpc_policy` returns.

    Attributes:
        pipeline: ``actor → ParameterUpdate → SRLMPCModule [→ BrakeGuard]`` (collection; samples
            Δλ; the guard where ``formulation.guard`` is set).
        actor: probabilistic actor writing ``("agents","delta_params")`` and its log-prob.
        critic: value module writing ``("agents","state_value")``.
        networks: the weights (``state_dict`` of a checkpoint).
        mpc: the ``SRLMPCModule`` of the pipeline.
        guard: ``[BrakeGuard]`` behind it, or ``[]``.
    """

    pipeline: TensorDictSequential
    actor: ProbabilisticActor
    critic: TensorDictSequential
    networks: PolicyNetworks
    mpc: TensorDictModuleBase
    guard: list


def make_srl_mpc_policy(
    formulation: Formulation | None = None,
    limits: RobotLimits | None = None,
    params: ParamSpace | None = None,
    networks: PolicyNetworks | None = None,
    solver: str | None = None,
    solver_args: dict | None = None,
    rollout_solver: str | None = None,
) -> SRLMPCPolicy:
    """Build the SRL-MPC policy pipeline and the modules ``ClipPPOLoss`` needs.

    The actor reads ``("agents","observation","gsf")`` (*batch, 3, K, T) and
    ``("agents","observation","self")`` (*batch, 4) and samples Δλ from a TanhNormal over the
    increment bounds of ``params`` (SPEC §5); ``ParameterUpdate`` applies λ ← clip(λ + Δλ, Λ) to
    ``("agents","mpc_params")``; the MPC writes ``("agents","action")``. ``solver`` /
    ``solver_args`` / ``rollout_solver`` go to :class:`SRLMPCModule` (None = its defaults).
    """

    params = params or ParamSpace()
    networks = networks or PolicyNetworks()
    encoder = TensorDictModule(networks.encoder, in_keys=[K.OBS_GSF, K.OBS_SELF], out_keys=[FEATURE])
    head = TensorDictModule(networks.actor, in_keys=[FEATURE], out_keys=[LOC, SCALE])
    actor = ProbabilisticActor(
        TensorDictSequential(encoder, head),
        in_keys={"loc": LOC, "scale": SCALE},
        out_keys=[K.DELTA_PARAMS],
        distribution_class=TanhNormal,
        distribution_kwargs={"low": torch.tensor(params.delta_low),
                             "high": torch.tensor(params.delta_high)},
        return_log_prob=True,
        log_prob_key=LOG_PROB,
        default_interaction_type=InteractionType.RANDOM,
    )
    critic = TensorDictSequential(
        encoder, TensorDictModule(networks.critic, in_keys=[FEATURE], out_keys=[VALUE])
    )
    mpc = SRLMPCModule(formulation, limits, solver or DEFAULT_SOLVER, solver_args,
                       rollout_solver=rollout_solver or DEFAULT_ROLLOUT_SOLVER)
    guard = BrakeGuard.for_formulation(mpc.formulation, mpc.limits)
    pipeline = TensorDictSequential(actor, ParameterUpdate(params), mpc, *guard)
    return SRLMPCPolicy(pipeline, actor, critic, networks, mpc, guard)


class DeterministicActor(TensorDictModuleBase):
    """Runs a probabilistic actor at its deterministic setting (the squashed mode) for deployment."""

    def __init__(self, actor: ProbabilisticActor):
        super().__init__()
        self.actor = actor
        self.in_keys, self.out_keys = actor.in_keys, actor.out_keys

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        with set_interaction_type(InteractionType.DETERMINISTIC):
            return self.actor(tensordict)


def deployed_controller(policy: SRLMPCPolicy, formulation: Formulation, params: ParamSpace,
                        lambda_stages: tuple = ()):
    """The ``srl_mpc`` controller of a policy: deterministic actor → ParameterUpdate (→
    ``lambda_stages``, e.g. a :class:`~srl_mpc_tensordict.modules.params.StallSwitch`) → its MPC
    (→ its guard), carrying the formulation and the λ space (initial λ) its envs must use."""

    if policy.mpc.formulation != formulation:
        raise ValueError("deployed_controller: the policy's MPC was built with another "
                         "formulation than the one given")
    return controller_stack("srl_mpc", [DeterministicActor(policy.actor), ParameterUpdate(params),
                                        *lambda_stages], policy.mpc, policy.guard, params=params)


def save_policy_checkpoint(path, networks: PolicyNetworks, formulation: Formulation,
                           limits: RobotLimits, params: ParamSpace, summary: dict | None = None,
                           config: dict | None = None) -> Path:
    """Write weights + the configuration they were trained with (+ a training summary)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save({
        "format": CHECKPOINT_FORMAT,
        "state_dict": {k: v.detach().cpu() for k, v in networks.state_dict().items()},
        "formulation": dataclasses.asdict(formulation),
        "limits": dataclasses.asdict(limits),
        "params": {k: list(v) for k, v in dataclasses.asdict(params).items()},
        "summary": summary or {},
        "config": config or {},
    }, path)
    return path


def read_policy_checkpoint(path=None) -> dict:
    """Load and validate a policy checkpoint; clear errors for a missing or foreign file."""
    path = Path(path) if path is not None else DEFAULT_CHECKPOINT
    if not path.is_file():
        raise FileNotFoundError(
            f"srl_mpc checkpoint={str(path)!r} does not exist; train one with "
            "`python lightning_jobs/train.py` or pass checkpoint=<path to a .pt policy file>"
        )
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as err:
        raise ValueError(f"srl_mpc checkpoint={str(path)!r} is not a readable torch file: {err}") from err
    fmt = ckpt.get("format") if isinstance(ckpt, dict) else None
    if fmt != CHECKPOINT_FORMAT:
        raise ValueError(f"srl_mpc checkpoint={str(path)!r} has format={fmt!r}; expected "
                         f"{CHECKPOINT_FORMAT!r} (a Lightning .ckpt? export it with "
                         "lightning_jobs/train.py --export)")
    # A diverged run can save NaN weights; such a policy would still "drive" (NaN Δλ is clipped
    # away downstream), so refuse it here rather than score it.
    check_finite(ckpt.get("state_dict") or {}, f"srl_mpc checkpoint={str(path)!r}")
    return ckpt


def check_finite(state_dict: dict, what: str) -> None:
    """Refuse a state dict with a NaN or inf weight; ``what`` names the file in the error."""
    for name, value in state_dict.items():
        if torch.is_tensor(value) and value.is_floating_point() and not torch.isfinite(value).all():
            bad = int((~torch.isfinite(value)).sum())
            raise ValueError(f"{what}: parameter {name!r} has {bad} of {value.numel()} values "
                             "not finite (NaN/inf); every weight must be finite (a diverged "
                             "training run?)")


def load_srl_mpc(checkpoint=None, formulation: Formulation | str | None = None,
                 limits: RobotLimits | None = None, solver: str | None = None,
                 solver_args: dict | None = None, rollout_solver: str | None = None,
                 lambda_stages: tuple = (), **formulation_fields):
    """The ``srl_mpc`` controller from a checkpoint (default: the shipped policy).

    ``formulation`` None uses the formulation stored in the checkpoint: what the policy was
    trained with, plus any later fields its file names (the shipped file names ``detour`` and
    ``guard`` on although its weights were trained without them; ``summary["formulation_note"]``
    says so). A preset name or :class:`Formulation` overrides it, as do single fields.
    ``lambda_stages`` run after the policy's λ update (``deployed_controller``).
    """
    ckpt = read_policy_checkpoint(checkpoint)
    if isinstance(formulation, Formulation):
        form = formulation
    elif formulation in (None, "trained"):
        known = {f.name for f in dataclasses.fields(Formulation)}
        # A file written before a field existed was trained without it: a missing field takes
        # the literal reading's value (features added later are off there), not today's default.
        stored = {**dataclasses.asdict(Formulation.literal()), **ckpt["formulation"]}
        form = Formulation(**{k: v for k, v in stored.items() if k in known})
    else:
        form = Formulation.preset(formulation)
    if formulation_fields:
        form = form.replace(**formulation_fields)
    limits = limits or RobotLimits(**ckpt["limits"])
    params = ParamSpace(**{k: tuple(v) for k, v in ckpt["params"].items()})
    networks = PolicyNetworks()
    try:
        networks.load_state_dict(ckpt["state_dict"])
    except RuntimeError as err:
        raise ValueError(f"srl_mpc checkpoint={str(checkpoint or DEFAULT_CHECKPOINT)!r} does not "
                         f"match the policy networks: {err}") from err
    networks.eval()
    ctrl = deployed_controller(make_srl_mpc_policy(form, limits, params, networks, solver,
                                                   solver_args, rollout_solver), form, params,
                               tuple(lambda_stages))
    ctrl.checkpoint = ckpt
    return ctrl


__all__ = [
    "DEFAULT_CHECKPOINT",
    "DeterministicActor",
    "PolicyNetworks",
    "SRLMPCPolicy",
    "deployed_controller",
    "load_srl_mpc",
    "make_srl_mpc_policy",
    "read_policy_checkpoint",
    "save_policy_checkpoint",
]
