"""``BrakeGuard``: a collision guard behind the MPC (``Formulation.guard``; ours).

The HOCBF terms of the MPC are soft (slack penalised by ρ_obs), and in crowds of three or more
robots they give way: at N = 25 most failures of the shipped controller were collisions. The guard
is an emergency-braking rule instead of a penalty. It is decentralised (SPEC §9): robot i judges
its own command against what each neighbour within ``sensing_range_m`` may do from what i can
sense of it, its current pose, footprint and last applied velocity, never its command for this
step. Robot i keeps its command only if, for every step until it could stand still again, it
stays at least ``margin_m`` away from every sensed robot and every obstacle part at the control
instants, and never touches one in between (the continuous check of ``geometry/ccd.py``):

- **A_i** "go, then brake": robot i applies its command once (after the env's bounds and
  increment limits) and then brakes at the increment limits (v, ω → 0 by dv_max, dω_max per step);
- **B_i** "brake now": robot i brakes from its last applied control (what it does otherwise);
- neighbour j "goes on": it applies a control near its last applied velocity for one step and
  then brakes (``neighbor_model``: any corner of its increment box by default; its last
  velocity alone with ``"keep"``);
- neighbour j "brakes now";
- with ``neighbor_parks`` (``Formulation.guard_neighbor_parks``), neighbour j "parks": it stays
  where it stands (the env stops a robot dead the step it reaches its goal).

Robot i keeps its command iff A_i clears every neighbour hypothesis and every obstacle part at
every step k = 1..L (L = steps to stand still from the fastest control; stopped robots and
obstacles are a fixed footprint). Otherwise it brakes (B_i), or, with ``fallback="search"``
(``Formulation.guard_fallback``), it applies the candidate command nearest the MPC's that
passes the same check (the increment box round its last control: corners and edge midpoints,
and braking v with the MPC's ω), braking only where none does. Each candidate is checked
exactly as the MPC's command is, so the argument below covers it too. Robot i stops at its own goal
region on the way (the env parks it); a neighbour's goal is not sensed, so without
``neighbor_parks`` it is never assumed to park.

What this guarantees: with the shared-command guard this replaces (every robot read the others'
commands of the same step), A_i vs A_j was checked and an induction gave no contact at all. A
robot cannot know A_j, so the guarantee now holds against neighbours that do one of the
hypotheses; a neighbour whose control falls between the corners of its increment box is not
covered (``docs/protocol.md`` has the validation figures of each model). With an action delay of K
steps the robot knows its own queued commands (``DelayCompensatedMPC`` passes them as the lead):
A_i and B_i then start after them, and the neighbours' hypotheses are advanced K steps. The guard
predicts with the env's model (unicycle, Δt steps, the same limits and arrival radius:
``evaluate`` checks that).

Geometry: swept bounding discs in torch select the (pair, step) entries that can come within the
margin; GEOS's distance measures those exactly (compiled, ``geometry/geos_distance.py``): at the
control instants, and by conservative advancement in between (tolerance ``tol_m``).
"""

from __future__ import annotations

import math

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from .. import keys as K
from ..config import GUARD_FALLBACKS, RobotLimits
from ..dynamics import (
    apply_command_limits,
    brake_controls,
    brake_step,
    unicycle_rollout,
    unicycle_step,
)
from ..geometry.ccd import swept_contact, swept_discs_near
from ..geometry.geos_distance import polygon_distance
from ..geometry.polygon import to_world
from ..geometry.sensing import sensed_robots

GUARD = K.GUARD  # (1,) bool: the guard replaced the command by braking
NEIGHBOR_MODELS = ("keep", "speed", "increments")


class BrakeGuard(TensorDictModuleBase):
    """Replaces a robot's command by braking when going on could bring it within ``margin_m`` of
    a sensed robot or an obstacle part before it can stand still (see the module docstring).

    Reads (group ``"agents"``, batch ``(B, N)``; one world per row, all robots of a world together):
        ``state`` (B, N, 3) [m, m, rad], ``velocity`` (B, N, 2) last applied [m/s, rad/s],
        ``footprint`` (B, N, V, 2) body-frame vertices [m], ``goal`` (B, N, 2) [m] (each robot
        reads only its own), ``action`` (B, N, 2) the commands to guard (each robot's own),
        ``arrived`` / ``collided`` (B, N, 1) bool; ``("obstacles","vertices")`` (B, M, W, 2)
        world vertices, when the world has obstacles (the known static map).

    Writes:
        ``action`` (B, N, 2): the command, or the first braking step where the guard intervened;
        ``("agents","guard")`` (B, N, 1) bool: where it intervened.
        Where it intervened, ``("agents","plan", "controls"/"states")`` become the braking plan,
        if present, so that a ``previous_plan`` nominal follows what the robot does.

    Args:
        limits: the robots' limits (the env's; the guard predicts with its bounds and Δt).
        margin_m: the clearance kept at every predicted control instant [m], >= 0.
        goal_tolerance_m: the env's arrival radius [m] (a robot inside it is parked by the env).
        sensing_range_m: neighbours farther than this are not seen (``geometry/sensing.py``;
            None = every robot of the world) [m].
        tol_m: tolerance of the continuous no-contact check between the instants [m] > 0.
        neighbor_model: what a neighbour may do before it brakes, from its last applied
            velocity (v, ω): ``"keep"`` (holds it), ``"speed"`` (holds it or speeds up by
            dv_max along its heading) or ``"increments"`` (any corner of its increment box,
            v ± dv_max × ω ± dω_max, and the centre); braking now is always one of them.
        neighbor_parks: also the hypothesis that a neighbour parks where it stands (the env
            stops a robot dead at its goal, and a neighbour's goal is not sensed).
        noise_k: against robots, keep ``margin_m + noise_k · σ̂`` at the instants, σ̂ the
            position noise each robot estimates online from what it senses (``noise_sigma``;
            0 = off, exact sensing assumed).
        noise_filter: α in (0, 1] of the neighbour-position filter (:meth:`filtered`; 1 = off).
        fallback: ``"brake"`` or ``"search"``, what replaces a command that fails the check
            (see the module docstring; ``Formulation.guard_fallback``).

    Attributes:
        searched, found: robots whose command failed the check and were searched, and those for
            which a candidate passed, since construction (``fallback="search"``; diagnostics).
    """

    @classmethod
    def for_formulation(cls, formulation, limits: RobotLimits | None = None,
                        goal_tolerance_m: float = 0.3) -> list[BrakeGuard]:
        """``[BrakeGuard]`` where ``formulation.guard`` is set, else ``[]`` (pipeline stages)."""
        formulation = formulation.stage("guard")  # the guard reads only its own options
        if not formulation.guard:
            return []
        return [cls(limits, margin_m=formulation.guard_margin_m, goal_tolerance_m=goal_tolerance_m,
                    sensing_range_m=formulation.sensing_range_m,
                    neighbor_model=formulation.guard_neighbor_model,
                    neighbor_parks=formulation.guard_neighbor_parks,
                    noise_k=formulation.guard_noise_k,
                    noise_filter=formulation.guard_noise_filter,
                    fallback=formulation.guard_fallback)]

    def __init__(self, limits: RobotLimits | None = None, margin_m: float = 0.02,
                 goal_tolerance_m: float = 0.3, sensing_range_m: float | None = None,
                 tol_m: float = 1e-3, neighbor_model: str = "increments", noise_k: float = 0.0,
                 noise_filter: float = 1.0, neighbor_parks: bool = False,
                 fallback: str = "brake"):
        super().__init__()
        self.in_keys = [K.STATE, K.VELOCITY, K.FOOTPRINT, K.GOAL, K.ACTION, K.ARRIVED, K.COLLIDED]
        self.out_keys = [K.ACTION, GUARD]
        if not margin_m >= 0:
            raise ValueError(f"BrakeGuard: margin_m={margin_m} must be >= 0")
        if not goal_tolerance_m >= 0:
            raise ValueError(f"BrakeGuard: goal_tolerance_m={goal_tolerance_m} must be >= 0")
        if sensing_range_m is not None and not sensing_range_m > 0:
            raise ValueError(f"BrakeGuard: sensing_range_m={sensing_range_m} must be None or > 0")
        if not tol_m > 0:
            raise ValueError(f"BrakeGuard: tol_m={tol_m} must be > 0")
        self.limits = limits or RobotLimits()
        self.margin_m = float(margin_m)
        self.goal_tolerance_m = float(goal_tolerance_m)
        self.sensing_range_m = None if sensing_range_m is None else float(sensing_range_m)
        self.tol_m = float(tol_m)
        if neighbor_model not in NEIGHBOR_MODELS:
            raise ValueError(f"BrakeGuard: neighbor_model={neighbor_model!r} is not allowed; "
                             f"allowed: {NEIGHBOR_MODELS}")
        self.neighbor_model = neighbor_model
        self.neighbor_parks = bool(neighbor_parks)
        lim = self.limits
        # Steps that can move: the command, then braking until (0, 0); from the fastest control
        # the last moving step is the one before v reaches 0 (8 steps with the default limits).
        self.n_steps = max(math.ceil(max(lim.v_max_mps, -lim.v_min_mps) / lim.dv_max_mps),
                           math.ceil(lim.w_max_radps / lim.dw_max_radps))
        if not noise_k >= 0:
            raise ValueError(f"BrakeGuard: noise_k={noise_k} must be >= 0 (0 = off)")
        self.noise_k = float(noise_k)
        if not 0 < noise_filter <= 1:
            raise ValueError(f"BrakeGuard: noise_filter={noise_filter} must be in (0, 1] (1 = off)")
        self.noise_filter = float(noise_filter)
        if fallback not in GUARD_FALLBACKS:
            raise ValueError(f"BrakeGuard: fallback={fallback!r} is not allowed; allowed: "
                             f"{GUARD_FALLBACKS}")
        self.fallback = fallback
        self.searched = self.found = 0
        self.reset()

    def reset(self):
        """Forget the sensed states of the last call (a new episode)."""
        self._prev_state: torch.Tensor | None = None
        self._prev_stopped: torch.Tensor | None = None
        self._noise_var: torch.Tensor | None = None
        self._filt: torch.Tensor | None = None

    def noise_sigma(self, state: torch.Tensor, vel: torch.Tensor,
                    stopped: torch.Tensor) -> torch.Tensor:
        """``(B,)`` each world row's estimate of the position noise σ [m] of what it senses.

        A sensed robot's position now should be its last sensed position moved by one Euler
        step with its sensed (applied) velocity; what is left is the sensing error of the two
        observations, whose mean square is 4σ² for independent 2-D noise. The estimate is an
        exponential average (weight 0.1 per step) of that over the row's robots; a robot that
        stopped since the last call (its velocity reads 0 after its last step), and jumps over
        1 m (a respawn), are left out, and estimates below 1e-4 m (float rounding) are 0."""
        b = state.shape[0]
        if self._prev_state is None or self._prev_state.shape != state.shape:
            self._prev_state, self._noise_var = state.clone(), torch.zeros(b, dtype=state.dtype)
            self._prev_stopped = stopped.clone()
            return torch.zeros(b, dtype=state.dtype)
        prev = self._prev_state
        pred = unicycle_step(prev, vel, self.limits.dt_s)[..., :2]
        r2 = (state[..., :2] - pred).square().sum(-1)  # (B, N)
        ok = (r2 < 1.0) & ~(stopped & ~self._prev_stopped)
        self._prev_stopped = stopped.clone()
        sample = (r2 * ok).sum(-1) / ok.sum(-1).clamp_min(1) / 4.0
        self._noise_var = 0.9 * self._noise_var + 0.1 * sample
        self._prev_state = state.clone()
        sigma = self._noise_var.sqrt()
        return torch.where(sigma < 1e-4, torch.zeros_like(sigma), sigma)

    def filtered(self, state: torch.Tensor, vel: torch.Tensor, stopped: torch.Tensor,
                 sigma: torch.Tensor) -> torch.Tensor:
        """``state`` (B, N, 3) with each sensed position replaced by a constant-velocity
        filter's estimate, α·sensed + (1 − α)·(last estimate moved one Euler step by the sensed
        velocity), in the rows whose noise estimate ``sigma`` (B,) is > 0; other rows, and
        robots that jumped over 1 m (a respawn) or stopped since the last call, are passed as
        sensed. Headings are passed as sensed (the noise model moves positions only)."""
        a = self.noise_filter
        if self._filt is None or self._filt.shape != state.shape:
            self._filt = state.clone()
            self._still = torch.zeros(state.shape[:2], dtype=torch.float64)
            return state
        pred = unicycle_step(self._filt, vel, self.limits.dt_s)[..., :2]
        z = state[..., :2]
        keep = (z - pred).norm(dim=-1) < 1.0
        # A stopped robot does not move: its estimate is the mean of what was sensed since it
        # stopped (weight min(α, 1/(n + 1)) after n steps), which converges to where it is.
        self._still = torch.where(stopped & keep, self._still + 1, torch.zeros_like(self._still))
        w = torch.where(stopped, (1.0 / (self._still + 1)).clamp(max=a), a)
        w = torch.where(keep, w, 1.0)  # a jump (respawn): take what is sensed
        est = w[..., None] * z + (1 - w[..., None]) * pred
        out = state.clone()
        out[..., :2] = torch.where((sigma > 0)[:, None, None], est, z)
        self._filt = out.clone()
        return out

    # ------------------------------------------------------------------ prediction
    def _rollout(self, s0, controls, goal, stopped) -> torch.Tensor:
        """States ``(..., S+1, 3)`` for k = 0..S under ``controls`` ``(S, ..., 2)`` (applied
        controls; ``...`` is (B, N) or (H, B, N)). A robot is frozen once stopped, and from the first state inside its goal
        region on where ``goal`` is given."""
        dt = self.limits.dt_s
        states, s = [s0], s0
        parked = stopped.clone()
        for u in controls:
            s = torch.where(parked[..., None], s, unicycle_step(s, u, dt))
            if goal is not None:
                parked = parked | ((s[..., :2] - goal).norm(dim=-1) < self.goal_tolerance_m)
            states.append(s)
        return torch.stack(states, -2)

    def _braking(self, u0: torch.Tensor, steps: int, hold: int = 0) -> torch.Tensor:
        """``(hold + steps, *u0.shape)``: ``u0`` held for ``hold`` steps, then ``u0`` and braking
        from it (the first of the ``steps`` controls is ``u0`` itself)."""
        out, u = [u0] * hold, u0
        for _ in range(steps):
            out.append(u)
            u = brake_step(u, self.limits)
        return torch.stack(out)

    def _neighbor_controls(self, vel: torch.Tensor) -> list[torch.Tensor]:
        """The controls a neighbour with last applied velocity ``vel`` (B, N, 2) is assumed to
        hold before it brakes (``neighbor_model``), each within its bounds and increments."""
        lim = self.limits
        dv = [0.0] if self.neighbor_model == "keep" else [0.0, lim.dv_max_mps]
        dw = [0.0]
        if self.neighbor_model == "increments":
            dv, dw = [-lim.dv_max_mps, 0.0, lim.dv_max_mps], [-lim.dw_max_radps, 0.0,
                                                               lim.dw_max_radps]
        out = []
        for a in dv:
            for w in dw:
                u = torch.stack([(vel[..., 0] + a).clamp(lim.v_min_mps, lim.v_max_mps),
                                 (vel[..., 1] + w).clamp(-lim.w_max_radps, lim.w_max_radps)], -1)
                out.append(u)
        return out

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        return self.guard(tensordict)

    def guard(self, tensordict: TensorDictBase, ego_state: torch.Tensor | None = None,
              ego_velocity: torch.Tensor | None = None, lead_steps: int = 0) -> TensorDictBase:
        """Guard the commands in ``tensordict`` (see the class docstring).

        Args:
            ego_state, ego_velocity: ``(B, N, 3)``, ``(B, N, 2)`` where each robot will be, and
                its applied control, when its command takes effect (default: now). Each robot's
                own prediction from its own queued commands (``DelayCompensatedMPC``).
            lead_steps: K, the steps until then; the neighbours' hypotheses, which start from
                what is sensed now, are advanced K steps (keep going: K + 1 steps held).
        """

        # The geometry needs no gradient and runs on the CPU (GEOS); a kept command keeps its
        # own (the MPC's) graph and device.
        state = tensordict.get(K.STATE).detach().cpu().to(torch.float64)
        if state.dim() != 3 or state.shape[-1] != 3:
            raise ValueError(f"BrakeGuard: {K.STATE} has shape {tuple(state.shape)}; expected "
                             "(B, N, 3), one world per row")
        b, n = state.shape[:2]
        vel = torch.nan_to_num(tensordict.get(K.VELOCITY).detach().cpu().to(torch.float64))
        foot = tensordict.get(K.FOOTPRINT).detach().cpu().to(torch.float64)
        goal = tensordict.get(K.GOAL).detach().cpu().to(torch.float64)
        action = tensordict.get(K.ACTION)
        # A non-finite command is predicted as 0 but passed on unchanged, so the env still
        # raises on it.
        cmd = torch.nan_to_num(action.detach().cpu().to(torch.float64))
        stopped = (tensordict.get(K.ARRIVED).reshape(b, n) | tensordict.get(K.COLLIDED).reshape(b, n)).cpu()
        active = ~stopped
        lim = self.limits
        if self.noise_k > 0 or self.noise_filter < 1:  # sensing noise, estimated online
            sigma = self.noise_sigma(state, vel, stopped)
            if self.noise_filter < 1:
                state = self.filtered(state, vel, stopped, sigma)
        s_ego = state if ego_state is None else ego_state.detach().cpu().to(torch.float64)
        u_ego = vel if ego_velocity is None else torch.nan_to_num(
            ego_velocity.detach().cpu().to(torch.float64))

        go = apply_command_limits(cmd, u_ego, active, lim)
        brake = torch.where(active[..., None], brake_step(u_ego, lim), torch.zeros_like(u_ego))
        ego = self._rollout(s_ego, self._braking(go, self.n_steps), goal, stopped)  # (B,N,L+1,3)
        lead = int(lead_steps)
        # The neighbours' hypotheses from what is sensed now: hold a control near the last
        # velocity for lead + 1 steps and then brake, or brake now; all from time K on.
        # All H hypotheses in one rollout: controls (S, H, B, N, 2) → states (H, B, N, S+1, 3).
        plans = [self._braking(torch.stack(self._neighbor_controls(vel)), self.n_steps, hold=lead),
                 self._braking(brake_step(vel, lim), lead + self.n_steps)[:, None]]
        if self.neighbor_parks:  # parks where it stands: the env stops an arriving robot dead
            plans.append(torch.zeros(lead + self.n_steps, 1, *vel.shape, dtype=vel.dtype))
        plans = torch.cat(plans, 1)
        h = plans.shape[1]
        hyps = self._rollout(state.expand(h, -1, -1, -1), plans, None,
                             stopped.expand(h, -1, -1))[..., lead:lead + self.n_steps + 1, :]
        seen = sensed_robots(state[..., :2], foot.norm(dim=-1).amax(-1), self.sensing_range_m)
        margin = torch.full((b,), self.margin_m, dtype=torch.float64)
        if self.noise_k > 0:
            # σ̂ of the positions the guard uses: the filter's steady-state error where it runs
            eff = math.sqrt(self.noise_filter / (2 - self.noise_filter))
            margin = margin + self.noise_k * eff * sigma
        unsafe = self._unsafe(tensordict, foot, ego, hyps, active, seen, margin)
        unsafe &= (go - brake).abs().amax(-1) > 0  # braking already: nothing to change

        fallback, found = brake, None
        if self.fallback == "search" and unsafe.any():
            fallback, found = self._search(tensordict, foot, s_ego, u_ego, go, brake, goal,
                                           stopped, hyps, unsafe, seen, margin)
        flag = unsafe.to(action.device)[..., None]
        tensordict.set(K.ACTION, torch.where(flag, fallback.to(action), action))
        tensordict.set(GUARD, flag)
        if unsafe.any() and K.PLAN_CONTROLS in tensordict.keys(True):
            self._write_brake_plan(tensordict, s_ego, u_ego, unsafe, fallback, found)
        return tensordict

    def search_candidates(self, u_ego, go, brake) -> tuple[torch.Tensor, torch.Tensor]:
        """The search's candidates (C, B, N, 2) and their costs (C, B, N): v0 + {-dv, 0, dv} ×
        ω0 + {-dω, 0, dω} less (v0, ω0) itself, and (braking v, ``go``'s ω), clipped to the
        bounds; cost = the distance to ``go`` in units of (dv_max, dω_max), inf where a
        candidate is ``brake`` itself (braking is the last resort anyway)."""
        lim = self.limits
        v0, w0 = u_ego[..., 0], u_ego[..., 1]
        cands = [torch.stack([brake[..., 0], go[..., 1]], -1)]
        for a in (-lim.dv_max_mps, 0.0, lim.dv_max_mps):
            for w in (-lim.dw_max_radps, 0.0, lim.dw_max_radps):
                if a or w:
                    cands.append(torch.stack([v0 + a, w0 + w], -1))
        cands = torch.stack(cands)
        cands = torch.stack([cands[..., 0].clamp(lim.v_min_mps, lim.v_max_mps),
                             cands[..., 1].clamp(-lim.w_max_radps, lim.w_max_radps)], -1)
        scale = torch.tensor([lim.dv_max_mps, lim.dw_max_radps], dtype=go.dtype)
        cost = ((cands - go) / scale).abs().sum(-1)
        cost = torch.where(((cands - brake) / scale).abs().amax(-1) > 1e-9, cost,
                           torch.full_like(cost, math.inf))
        return cands, cost

    def _search(self, td, foot, s_ego, u_ego, go, brake, goal, stopped, hyps, unsafe, seen,
                margin) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, N, 2): for each robot in ``unsafe`` the cheapest of :meth:`search_candidates`
        whose "apply once, then brake" clears the same check, else ``brake``; ``brake`` for the
        others; and (B, N) bool, where a candidate was found."""
        cands, cost = self.search_candidates(u_ego, go, brake)
        # Every candidate of every rejected robot in one guard pass: the C candidates become C
        # copies of the worlds that hold a rejected robot (a robot's check reads only its own
        # rollout and the others' hypotheses, so each copy's answer is the one a pass of that
        # candidate alone gives). The cheapest candidate that passes is the one a search in
        # cost order stops at.
        C = len(cands)
        b, n = unsafe.shape
        todo = unsafe[None] & torch.isfinite(cost)  # (C, B, N)
        best, got = brake.clone(), torch.zeros_like(unsafe)
        rows = todo.reshape(C * b, n).any(-1).nonzero()[:, 0]  # copies c·B + world to check
        if len(rows):
            w = rows % b
            ego = self._rollout(s_ego[w], self._braking(cands.reshape(C * b, n, 2)[rows],
                                                        self.n_steps), goal[w], stopped[w])
            obstacles = td.get(K.OBSTACLE_VERTICES, None)
            bad = torch.zeros(C * b, n, dtype=torch.bool)
            bad[rows] = self._unsafe(None, foot[w], ego, hyps[:, w], todo.reshape(C * b, n)[rows],
                                     seen[w], margin[w],
                                     obstacles=None if obstacles is None else obstacles[w])
            bad = bad.reshape(C, b, n)
            order = cost.argsort(dim=0, stable=True)  # (C, B, N): cheapest first
            ok = (todo & ~bad).gather(0, order)  # (C, B, N), in each robot's cost order
            got = ok.any(0)
            first = order.gather(0, ok.to(torch.int8).argmax(0)[None])[0]  # (B, N)
            c = cands.gather(0, first[None, ..., None].expand(1, b, n, 2))[0]
            best = torch.where(got[..., None], c, best)
        self.searched += int(unsafe.sum())
        self.found += int(got.sum())
        return best, got

    def _write_brake_plan(self, td, state, vel, unsafe, first, found=None):
        """Replace the plan of every ``unsafe`` robot by what it now does: braking, or where
        the search ``found`` a command, ``first`` (B, N, 2) and then braking."""
        plan_u = td.get(K.PLAN_CONTROLS)
        T = plan_u.shape[-2]
        bu = brake_controls(vel, self.limits, T)
        if found is not None and found.any():
            bu = torch.where(found[..., None, None], self._braking(first, T).movedim(0, -2), bu)
        bs = unicycle_rollout(state, bu, self.limits.dt_s).to(plan_u.device)
        bu = bu.to(plan_u.device)
        m = unsafe[..., None, None]
        td.set(K.PLAN_CONTROLS, torch.where(m, bu.to(plan_u.dtype), plan_u))
        if K.PLAN_STATES in td.keys(True):
            plan_s = td.get(K.PLAN_STATES)
            td.set(K.PLAN_STATES, torch.where(m, bs.to(plan_s.dtype), plan_s))

    # ------------------------------------------------------------------ geometry
    def _obstacle_candidates(self, obstacles, foot, ego, r, active, m) -> tuple:
        """The (robot, obstacle part, step) triples whose swept discs come within ``m`` + tol:
        (ego body, obstacle vertices, ego at k, ego at k + 1, 0, 0, flat row, margin), each
        stacked over the triples (an obstacle part does not move: its pose is 0)."""
        n = ego.shape[1]
        e0, e1 = ego[:, :, :-1, :2], ego[:, :, 1:, :2]
        ov = obstacles.detach().cpu().to(torch.float64)  # (B, M, W, 2)
        oc = ov.mean(-2)
        orad = (ov - oc[..., None, :]).norm(dim=-1).amax(-1)  # (B, M)
        near = swept_discs_near(e0[:, :, None], e1[:, :, None], r[:, :, None, None],
                                oc[:, None, :, None], oc[:, None, :, None],
                                orad[:, None, :, None], m + self.tol_m)
        near &= active[:, :, None, None]
        bi, i, j, k = near.nonzero().unbind(-1)
        zero = torch.zeros(len(bi), 3, dtype=ego.dtype)
        return (foot[bi, i], ov[bi, j], ego[bi, i, k], ego[bi, i, k + 1], zero, zero, bi * n + i,
                torch.full((len(bi),), self.margin_m, dtype=torch.float64))  # the exact map

    @staticmethod
    def pairs_within(ego: torch.Tensor, hyps: torch.Tensor, r: torch.Tensor,
                     gap: float) -> torch.Tensor:
        """(B, N, N) bool: pairs (i, j) for which some step of ``ego`` (B, N, L+1, 3) and some
        step of some hypothesis ``hyps`` (H, B, N, L+1, 3) may pass the broad phase
        (``swept_discs_near`` with bounding radii ``r`` (B, N) [m] and ``gap`` [m]); False
        only where none can.

        Every step's swept disc of a body lies in the disc about one point of its trajectory of
        radius footprint + its farthest state from there + half its longest chord (a chord's
        midpoint is no farther than its farther end), over all its steps and hypotheses. A pair
        whose two such discs keep ``gap`` apart has no step that comes within it
        (``tests/test_guard.py`` checks it against the per-step broad phase).
        """
        p_e, p_h = ego[:, :, 0, :2], hyps[0, :, :, 0, :2]  # (B, N, 2): the discs' centres
        e0, e1 = ego[:, :, :-1, :2], ego[:, :, 1:, :2]
        h0, h1 = hyps[..., :-1, :2], hyps[..., 1:, :2]
        reach_e = ((ego[..., :2] - p_e[:, :, None]).norm(dim=-1).amax(-1)
                   + 0.5 * (e1 - e0).norm(dim=-1).amax(-1))
        reach_h = ((hyps[..., :2] - p_h[:, :, None]).norm(dim=-1).amax(-1).amax(0)
                   + 0.5 * (h1 - h0).norm(dim=-1).amax(-1).amax(0))
        dist = torch.cdist(p_e, p_h, compute_mode="donot_use_mm_for_euclid_dist")
        return dist - (r + reach_e)[:, :, None] - (r + reach_h)[:, None, :] <= gap + 1e-6

    def _unsafe(self, td, foot, ego, hyps, active, seen, margin, obstacles=None) -> torch.Tensor:
        """(B, N) bool: A_i (``ego`` (B, N, L+1, 3)) comes within the margin of a sensed robot's
        hypothesis (``hyps``: (H, B, N, L+1, 3), one row per hypothesis) at an instant
        k = 1..L, touches one between two instants, or does either with an obstacle part
        (``obstacles`` (B, M, W, 2), default: the tensordict's ``OBSTACLE_VERTICES``; ``td``
        may be None where they are given or there are none)."""
        b, n = ego.shape[:2]
        m = float(margin.max())  # the broad phase uses the largest row margin
        r = foot.norm(dim=-1).amax(-1)  # (B, N) bounding disc about the reference point
        unsafe = torch.zeros(b, n, dtype=torch.bool)
        e0, e1 = ego[:, :, :-1, :2], ego[:, :, 1:, :2]  # (B, N, L, 2) each step's chord
        gap = m + self.tol_m
        pairs = active[:, :, None] & seen & ~torch.eye(n, dtype=torch.bool)[None]
        pairs &= self.pairs_within(ego, hyps, r, gap)
        pb, pi, pj = pairs.nonzero().unbind(-1)  # (P,) in (world, i, j) order
        # The broad phase over every hypothesis and step of those pairs: (H, P, L). Its
        # candidates come in the order (hypothesis, world, i, j, step).
        h0, h1 = hyps[..., :-1, :2], hyps[..., 1:, :2]
        near = swept_discs_near(e0[pb, pi][None], e1[pb, pi][None], r[pb, pi][None, :, None],
                                h0[:, pb, pj], h1[:, pb, pj], r[pb, pj][None, :, None], gap)
        hi, p, k = near.nonzero().unbind(-1)
        bi, i, j = pb[p], pi[p], pj[p]
        body_a, body_b = [foot[bi, i]], [foot[bi, j]]
        a0, a1 = [ego[bi, i, k]], [ego[bi, i, k + 1]]
        c0, c1 = [hyps[hi, bi, j, k]], [hyps[hi, bi, j, k + 1]]
        rows, thr = [bi * n + i], [margin[bi]]
        if obstacles is None and td is not None:
            obstacles = td.get(K.OBSTACLE_VERTICES, None)
        if obstacles is not None and obstacles.shape[1]:
            for out, x in zip((body_a, body_b, a0, a1, c0, c1, rows, thr),
                              self._obstacle_candidates(obstacles, foot, ego, r, active, m)):
                out.append(x)
        flat = torch.cat(rows)
        if not len(flat):
            return unsafe
        width = max(x.shape[-2] for x in body_a + body_b)
        pad = lambda x: torch.cat([x, x[:, -1:].expand(-1, width - x.shape[1], -1)], 1)
        ba, bb = torch.cat([pad(x) for x in body_a]), torch.cat([pad(x) for x in body_b])
        a0, a1, c0, c1 = torch.cat(a0), torch.cat(a1), torch.cat(c0), torch.cat(c1)
        # The margin at the control instants (each step's end) ...
        wa = to_world(ba, a1).numpy()
        wb = to_world(bb, c1).numpy()
        dist = torch.as_tensor(polygon_distance(wa, wb))  # GEOS's, compiled
        bad = dist <= torch.cat(thr)
        # ... and no contact in between (the entries that keep the margin at the end).
        rest = (~bad).nonzero()[:, 0]
        if len(rest):
            touch, _ = swept_contact(ba[rest], a0[rest], a1[rest], bb[rest], c0[rest], c1[rest],
                                     0.0, self.tol_m, include_end=False)
            bad[rest[touch]] = True
        unsafe.view(-1)[flat[bad]] = True
        return unsafe
