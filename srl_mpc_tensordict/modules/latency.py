"""``LatencyAdaptiveMPC``: the MPC and its guard, robust to an actuation latency nobody announces.

Every real robot applies its commands some time after it issues them. The controller is not
told how long (SPEC §7's action delay K is unannounced), but each robot knows its own command
history and senses its own applied velocity (``("agents","velocity")``: the control the env
applied during the last step). With a delay of d steps the control applied during the last step
is the command issued d + 1 calls ago, after the env's bounds and increment limits. So each robot
checks, for every d = 0..``max_steps``, whether its observed velocity matches that command
(``apply_command_limits`` of the command from d + 1 calls ago, or zero for calls before the
episode: the delay line starts empty). It counts each d's mismatches since the episode began.
Its estimate is the d with the fewest, the smallest on a tie. Usually one step of
motion is enough: a robot that starts from rest sees zero velocity after commanding a speed-up.

With an estimate d > 0 the robot plans and guards from where its own queued commands take it
(the d commands it issued last, as :class:`~srl_mpc_tensordict.perturbations.
DelayCompensatedMPC` does for a known K). The MPC starts from that predicted state and velocity;
the guard checks the command from there against the neighbours' hypotheses advanced d steps
(``BrakeGuard.guard(..., lead_steps=d)``). Every robot estimates its own d, so robots are
grouped by estimate. With every estimate at 0 the wrapped stages run exactly as without the
wrapper, so nothing changes when there is no latency (bit-identical rollouts).

Only the robot's own information is read (SPEC §9): its velocity, its state and its command
history; the neighbours enter only through the guard, as sensed now.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictSequential

from .. import keys as K
from ..config import RobotLimits
from ..dynamics import apply_command_limits, unicycle_step

LATENCY = (K.AGENTS, "latency_steps")  # (1,) int64: the robot's latency estimate [steps]


class LatencyAdaptiveMPC(TensorDictSequential):
    """The MPC stage (and the ``BrakeGuard`` behind it) with an online latency estimate.

    Reads what the wrapped stages read; writes their keys plus ``("agents","latency_steps")``
    (B, N, 1) int64.

    Args:
        mpc: the MPC stage (reads state, velocity, λ and the GSFs; writes the action).
        guard: the ``BrakeGuard`` behind it, or None.
        max_steps: the largest latency considered [steps] (>= 1).
        limits: the robots' limits (default ``mpc.limits``).
        tol: velocity match tolerance [m/s, rad/s] (observations are float32).
    """

    def __init__(self, mpc, guard=None, max_steps: int = 3, limits: RobotLimits | None = None,
                 tol: float = 1e-4):
        super().__init__(*([mpc] if guard is None else [mpc, guard]))
        if isinstance(max_steps, bool) or not isinstance(max_steps, int) or max_steps < 1:
            raise ValueError(f"LatencyAdaptiveMPC: max_steps={max_steps!r} must be an int >= 1")
        self.max_steps = max_steps
        self.limits = limits if limits is not None else mpc.limits
        self.tol = float(tol)
        self.out_keys = list(dict.fromkeys([*self.out_keys, LATENCY]))
        self.reset()

    @property
    def mpc(self):
        return self.module[0]

    @property
    def guard_stage(self):
        return self.module[1] if len(self.module) > 1 else None

    def with_guard(self, guard) -> LatencyAdaptiveMPC:
        """The same stage (MPC, settings) with ``guard`` behind the MPC instead."""
        return LatencyAdaptiveMPC(self.mpc, guard, max_steps=self.max_steps, limits=self.limits,
                                  tol=self.tol)

    def reset(self):
        # issued commands, newest last: (max_steps + 1, B, N, 2); mismatches (B, N, max_steps + 1)
        self._issued: torch.Tensor | None = None
        self._miss: torch.Tensor | None = None
        self._last_vel: torch.Tensor | None = None
        for m in self.module:
            if hasattr(m, "reset"):
                m.reset()

    # ------------------------------------------------------------------ estimate
    def _estimate(self, vel: torch.Tensor, active: torch.Tensor) -> torch.Tensor:
        """(B, N) int64 latency estimates, after matching the velocity just observed."""

        d_max = self.max_steps
        if self._issued is None or self._issued.shape[1:] != vel.shape:
            self._issued = torch.zeros(d_max + 1, *vel.shape, dtype=torch.float64)
            self._miss = torch.zeros(*vel.shape[:-1], d_max + 1, dtype=torch.long)
            self._last_vel = None
        if self._last_vel is not None:
            # The control applied during the last step, under each delay d: the command issued
            # d + 1 calls ago (index -1 - d of the history), limited from the velocity before.
            pred = torch.stack([apply_command_limits(self._issued[-1 - d], self._last_vel,
                                                     active, self.limits)
                                for d in range(d_max + 1)], -2)  # (B, N, D+1, 2)
            off = (pred - vel[..., None, :]).abs().amax(-1) > self.tol
            self._miss += (off & active[..., None]).long()
        self._last_vel = vel.clone()
        # fewest mismatches, smallest d on a tie
        score = self._miss * (d_max + 1) + torch.arange(d_max + 1)
        return score.argmin(-1)

    # ------------------------------------------------------------------ forward
    def forward(self, tensordict: TensorDictBase, **kwargs) -> TensorDictBase:
        state, vel = tensordict.get(K.STATE), tensordict.get(K.VELOCITY)
        vel64 = vel.detach().cpu().to(torch.float64)
        active = tensordict.get(K.ACTIVE, None)
        active = (torch.ones(vel.shape[:-1], dtype=torch.bool) if active is None
                  else active[..., 0].cpu())
        est = self._estimate(vel64, active)
        if not est.any():
            out = super().forward(tensordict)
        else:
            out = self._grouped(tensordict, state, vel, est)
        out.set(LATENCY, est[..., None].to(state.device))
        action = out.get(K.ACTION).detach().cpu().to(torch.float64)
        self._issued = torch.cat([self._issued[1:], torch.nan_to_num(action)[None]])
        return out

    def _grouped(self, tensordict, state, vel, est):
        """Run the stages once per distinct estimate and keep each robot's own rows."""
        result = None
        for d in est.unique().tolist():
            td = tensordict.clone()
            if d == 0:
                td = super().forward(td)
            else:
                td, _ = plan_from_queue(self.mpc, self.guard_stage, td, self._issued[-d:],
                                        self.limits)
            rows = (est == d).to(state.device)
            if result is None:
                result = td
            else:
                for key in td.keys(True, True):
                    if not (isinstance(key, tuple) and key[0] == K.AGENTS):
                        continue
                    new, old = td.get(key), result.get(key, None)
                    if old is None or old.shape != new.shape:
                        result.set(key, new)
                        continue
                    m = rows.reshape(*rows.shape, *([1] * (new.dim() - rows.dim())))
                    result.set(key, torch.where(m, new, old))
        return result


def plan_from_queue(mpc, guard, tensordict: TensorDictBase, queue: torch.Tensor,
                    limits: RobotLimits) -> tuple[TensorDictBase, torch.Tensor]:
    """Run ``mpc`` (and ``guard``) for robots whose own queued commands ``queue`` (K, B, N, 2),
    oldest first, act before the new one: the MPC plans from where the queue takes each robot
    (the env's clamps and unicycle step), the guard checks the command from there against the
    other robots as sensed now, advanced K steps (``BrakeGuard.guard(..., lead_steps=K)``).
    The tensordict keeps its own state and velocity. Returns (tensordict, predicted states)."""

    state, vel = tensordict.get(K.STATE), tensordict.get(K.VELOCITY)
    active = tensordict.get(K.ACTIVE, None)
    active = torch.ones_like(vel[..., 0], dtype=torch.bool) if active is None else active[..., 0]
    s, u = state, vel
    for queued in queue:  # oldest first, as the env applies them
        u = apply_command_limits(queued.to(vel), u, active, limits)
        s = unicycle_step(s, u, limits.dt_s)
    # Each robot's MPC reads only its own rows of state and velocity: its own prediction.
    tensordict.set(K.STATE, s)
    tensordict.set(K.VELOCITY, u)
    tensordict = mpc(tensordict)
    tensordict.set(K.STATE, state)
    tensordict.set(K.VELOCITY, vel)
    if hasattr(guard, "guard"):
        tensordict = guard.guard(tensordict, ego_state=s, ego_velocity=u, lead_steps=len(queue))
    elif guard is not None:  # a wrapped guard (e.g. perception noise) runs as it is
        tensordict = guard(tensordict)
    return tensordict, s


__all__ = ["LATENCY", "LatencyAdaptiveMPC", "plan_from_queue"]
