"""MPC parameter modules: λ = [w_p, w_u, d_safe] per robot (SPEC §5–6).

All read/write ``("agents", "mpc_params")`` (*batch, N, 3); the env carries λ from step to step and
resets it to the initial value with its robot.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from .. import keys as K
from ..config import ParamSpace


class ParameterUpdate(TensorDictModuleBase):
    """λ ← clip(λ + clip(Δλ, Δ bounds), Λ) (paper eq. parameter_update).

    Reads ``("agents","mpc_params")`` and ``("agents","delta_params")`` (*batch, N, 3); writes
    ``("agents","mpc_params")``.
    """

    in_keys = [K.MPC_PARAMS, K.DELTA_PARAMS]
    out_keys = [K.MPC_PARAMS]

    def __init__(self, space: ParamSpace | None = None):
        super().__init__()
        space = space or ParamSpace()
        self.register_buffer("low", torch.tensor(space.low))
        self.register_buffer("high", torch.tensor(space.high))
        self.register_buffer("dlow", torch.tensor(space.delta_low))
        self.register_buffer("dhigh", torch.tensor(space.delta_high))

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        lam = tensordict.get(K.MPC_PARAMS)
        delta = tensordict.get(K.DELTA_PARAMS)
        if lam.shape[-1] != 3 or delta.shape != lam.shape:
            raise ValueError(
                f"ParameterUpdate: mpc_params {tuple(lam.shape)} and delta_params "
                f"{tuple(delta.shape)} must both be (..., 3)"
            )
        d = torch.minimum(torch.maximum(delta, self.dlow.to(delta)), self.dhigh.to(delta))
        new = torch.minimum(torch.maximum(lam + d, self.low.to(lam)), self.high.to(lam))
        tensordict.set(K.MPC_PARAMS, new)
        return tensordict


class ConstantParams(TensorDictModuleBase):
    """Writes fixed λ = (w_p, w_u, d_safe) for every robot (manual_mpc, dist_mpc)."""

    in_keys = [K.STATE]
    out_keys = [K.MPC_PARAMS]

    def __init__(self, w_p: float, w_u: float, d_safe: float):
        super().__init__()
        for name, val, lo in (("w_p", w_p, 0.0), ("w_u", w_u, 0.0), ("d_safe", d_safe, 0.0)):
            if not val >= lo:
                raise ValueError(f"ConstantParams: {name}={val} must be >= {lo}")
        self.register_buffer("value", torch.tensor([w_p, w_u, d_safe]))

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        state = tensordict.get(K.STATE)
        tensordict.set(K.MPC_PARAMS, self.value.to(state).expand(*state.shape[:-1], 3).clone())
        return tensordict


class StuckRuleParams(TensorDictModuleBase):
    """rule_mpc's switch (SPEC §6): (w_p, w_u, d_safe) = ``base`` until a robot has been stuck for
    ``patience`` consecutive steps, then ``switched`` for ``hold`` steps.

    "Stuck" is defined precisely as: the robot is active (neither arrived nor collided) and its
    speed |v| (last applied control, ``("agents","velocity")[..., 0]``) is below
    ``speed_threshold_mps``; the counter resets to 0 on any step where it is not stuck and when the
    robot respawns (its position jumps by more than ``jump_m``). While switched, a robot that is not
    stuck counts ``hold`` steps back down to the base setting.

    State (the per-robot counters) lives in the module, keyed to the batch shape; call
    :meth:`reset` at each episode start.
    """

    in_keys = [K.STATE, K.VELOCITY]
    out_keys = [K.MPC_PARAMS]

    def __init__(
        self,
        base: tuple[float, float, float] = (0.01, 10.0, 0.30),
        switched: tuple[float, float, float] = (1.0, 0.1, 0.20),
        patience: int = 10,
        hold: int = 10,
        speed_threshold_mps: float = 0.05,
        jump_m: float = 1.0,
    ):
        super().__init__()
        if patience < 1:
            raise ValueError(f"StuckRuleParams: patience={patience} must be >= 1")
        self.register_buffer("base", torch.tensor(base))
        self.register_buffer("switched", torch.tensor(switched))
        self.patience, self.hold = patience, hold
        self.speed_threshold_mps, self.jump_m = speed_threshold_mps, jump_m
        self.reset()

    def reset(self):
        self._stuck = None
        self._hold = None
        self._last_pos = None

    def switched_mask(self, tensordict: TensorDictBase) -> torch.Tensor:
        """(*batch, N) bool: the robots that use ``switched`` this step (advances the counters)."""
        state = tensordict.get(K.STATE)
        speed = tensordict.get(K.VELOCITY)[..., 0].abs()
        shape = state.shape[:-1]
        active = torch.ones(shape, dtype=torch.bool, device=state.device)
        for key in (K.ARRIVED, K.COLLIDED):
            if key in tensordict.keys(True):
                active &= ~tensordict.get(key)[..., 0]
        if self._stuck is None or self._stuck.shape != shape:
            self._stuck = torch.zeros(shape, dtype=torch.long, device=state.device)
            self._hold = torch.zeros(shape, dtype=torch.long, device=state.device)
            self._last_pos = state[..., :2].clone()
        jumped = (state[..., :2] - self._last_pos).norm(dim=-1) > self.jump_m
        self._last_pos = state[..., :2].clone()
        stuck_now = active & (speed < self.speed_threshold_mps) & ~jumped
        self._stuck = torch.where(stuck_now, self._stuck + 1, torch.zeros_like(self._stuck))
        trigger = self._stuck >= self.patience
        self._hold = torch.where(trigger, torch.full_like(self._hold, self.hold),
                                 (self._hold - 1).clamp(min=0))
        self._hold = torch.where(jumped, torch.zeros_like(self._hold), self._hold)
        return self._hold > 0

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        state = tensordict.get(K.STATE)
        use = self.switched_mask(tensordict)[..., None]
        lam = torch.where(use, self.switched.to(state), self.base.to(state))
        tensordict.set(K.MPC_PARAMS, lam.expand(*state.shape[:-1], 3).clone())
        return tensordict


class StallSwitch(StuckRuleParams):
    """rule_mpc's stuck switch behind a learned λ (``srl_mpc``'s ``stall_switch`` option): a
    robot stuck for ``patience`` steps (as :class:`StuckRuleParams` defines it) uses ``switched``
    for ``hold`` steps; every other robot keeps the λ the stages before wrote.

    Reads and writes ``("agents","mpc_params")`` (*batch, N, 3); the switched λ is what the
    policy's next update starts from, as for any λ it wrote itself.
    """

    in_keys = [K.STATE, K.VELOCITY, K.MPC_PARAMS]
    out_keys = [K.MPC_PARAMS]

    def __init__(self, switched: tuple[float, float, float] = (1.0, 0.1, 0.20), patience: int = 10,
                 hold: int = 10, speed_threshold_mps: float = 0.05, jump_m: float = 1.0):
        super().__init__(base=switched, switched=switched, patience=patience, hold=hold,
                         speed_threshold_mps=speed_threshold_mps, jump_m=jump_m)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        lam = tensordict.get(K.MPC_PARAMS)
        use = self.switched_mask(tensordict)[..., None]
        tensordict.set(K.MPC_PARAMS, torch.where(use, self.switched.to(lam), lam))
        return tensordict
