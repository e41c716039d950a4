"""Configuration value types shared by the env, the MPC and the jobs.

Every choice the paper leaves open is a named field here (SPEC §4.1). ``Formulation.literal()`` is the
literal reading of SPEC §4; ``Formulation()`` holds the defaults that every MPC controller and training
use (chosen by measurement, see ``docs/reproduction.md``).
"""

from __future__ import annotations

import dataclasses
import math
import numbers
from dataclasses import dataclass, field

from .geometry.gsf import BACKENDS as GSF_BACKENDS


@dataclass(frozen=True)
class RobotLimits:
    """Differential-drive limits (SPEC §2; not in the paper, our configurable defaults).

    Attributes:
        v_min_mps, v_max_mps: forward speed bounds [m/s].
        w_max_radps: |omega| bound [rad/s].
        dv_max_mps: per-step |Δv| bound [m/s]; dw_max_radps: per-step |Δω| bound [rad/s].
        v_ref_mps: desired speed [m/s].
        dt_s: control period [s].
    """

    v_min_mps: float = -0.5
    v_max_mps: float = 1.5
    w_max_radps: float = 1.5
    dv_max_mps: float = 0.2
    dw_max_radps: float = 0.4
    v_ref_mps: float = 1.0
    dt_s: float = 0.1

    def __post_init__(self):
        check_field_types("RobotLimits", self)
        if not self.v_min_mps < self.v_max_mps:
            raise ValueError(
                f"RobotLimits: v_min_mps={self.v_min_mps} must be < v_max_mps={self.v_max_mps}"
            )
        for name in ("w_max_radps", "dv_max_mps", "dw_max_radps", "dt_s"):
            if not getattr(self, name) > 0:
                raise ValueError(f"RobotLimits: {name}={getattr(self, name)} must be > 0")


# The sensing range of every robot (SPEC §9): chosen on the validation families
# (docs/reproduction.md, "Decentralised information").
SENSING_RANGE_M = 3.0
# What the guard commands when the MPC's command fails its check (Formulation.guard_fallback).
GUARD_FALLBACKS = ("brake", "search")
# The largest actuation latency a robot estimates [steps] (modules/latency.py).
LATENCY_MAX_STEPS = 3


_DEFAULT = object()


def _option(default, stages: tuple[str, ...], literal=_DEFAULT):
    """A ``Formulation`` field: its default, the stages that read it and its literal reading
    (SPEC §4; the default where not given)."""
    return field(default=default, metadata={"stages": stages,
                                            "literal": default if literal is _DEFAULT else literal})


@dataclass(frozen=True)
class Formulation:
    """HOCBF-MPC formulation: the paper's numbers plus every choice it leaves open.

    Env side (how nominal, reference and GSFs are produced):
        horizon: T, prediction steps.
        n_neighbors: K, neighbours kept in the GSF tensor.
        reference: ``"path"`` (points advance v_ref·Δt along the start→goal line from the robot's
            projection, θ_ref = path heading; the literal reading) or ``"goal"`` (re-aimed at the goal
            from the current position every step, θ_ref = bearing to the goal).
        ref_taper_m: reference speed tapers linearly to 0 within this distance of the goal [m]
            (0 = no taper, the literal reading).
        avoid_turn_rad: θ_ref is turned this much to the right while a moving neighbour is within
            ``avoid_turn_range_m`` ahead (0 = off, the literal reading).
        avoid_turn_static: the turn also applies to parked robots and obstacle parts ahead
            ("ahead": the GSF direction μ̄ points against the heading).
        ref_align_speed: scale v_ref by clip(cos α / cos α_free, 0, 1), α = θ_ref − θ, α_free =
            ``ref_align_free_rad`` (full v_ref while |α| <= α_free, 0 once the robot faces 90° or
            more away from the reference; False = literal).
        ref_turn_cap: cap v_ref at ω_max·d/(2|sin α|), the speed at which the circle tangent to the
            current heading through the goal (distance d) is still turnable (False = literal).
        nominal: ``"last_control"`` (current state propagated with the last applied control; the
            literal reading) or ``"previous_plan"`` (each robot's last MPC plan shifted by one step,
            repeating its last control; last control where no plan exists yet).
        signed_overlap: for overlapping predicted sets report d̄ = Φ(μ̄) < 0 (signed penetration
            along the centre direction) instead of 0.
        gsf_backend: what computes the GSFs' exact distances: ``"shapely"`` (GEOS) or
            ``"torch"`` (``geometry.gsf.convex_shortest_diff`` on the vertex tensors; the same
            up to rounding, ~1e-14 m, and faster).
        detour: re-aim the reference of a robot whose straight line to the goal passes parked
            (or collided) robots or obstacle parts along a grid shortest path round them
            (``guidance/detour.py``; False = literal). With either reference a blocked robot's
            reference points run from its position towards the aim point.
        detour_margin_m: clearance the detour adds to the robot's circumscribed radius and its
            d_safe [m].
        detour_lookahead_m: farthest aim point along the detour path [m].
        detour_replan_m: a robot's detour path is planned again once the clearance it needs
            (radius + d_safe + margin) has moved by more than this since it was planned [m]
            (0 = on every 5 cm step of d_safe; the sight checks always use the current one).
        detour_goal_shift_m: with ``detour``, a goal closer to a stopped robot than the robot's
            radius + d_safe + margin moves up to this far to where it is clearest, so that the
            reference does not end where d_safe forbids (0 = off; below the 0.3 m arrival radius).
        detour_keep_path: when the static set grows, a robot keeps its detour path if no cell of
            the path from where it stands has come within the needed clearance: the path is still
            a shortest one (costs only rise as the set grows), so only its ties may differ from a
            new search, which is skipped (False = search again on every change).
        detour_commit_m: a detouring robot within this distance [m] of the path it was aimed
            along at its last step, and in sight of it, follows that path on instead of the
            shortest path from where it stands, so that it does not flip sides round an obstacle
            while it turns (0 = off: the shortest path from its own cell on every step).
        detour_penalty: cost factor of a grid cell closer than the needed clearance to a stopped
            robot or obstacle part (>= 1; 20 by default). High: a detour goes a long way round
            rather than through a gap narrower than 2 × clearance; low: it takes the gap.
        detour_contact_penalty: cost factor of a grid cell where the robot's circumscribed disc
            would touch a stopped robot or obstacle part (None = off: such a cell costs
            ``detour_penalty`` like the rest of the clearance; else >= ``detour_penalty``). High:
            a detour goes round rather than through a gap the disc does not fit, where the MPC,
            which keeps d_safe, stalls.

    MPC side (the QP ``SRLMPCModule`` solves):
        n_cbf: |N_cbf|, neighbours with HOCBF terms; hocbf_horizon: H_c; gamma: γ.
        rho_obs: penalty weight ρ_obs of the residual.
        w_theta: fixed heading weight.
        penalty: ``"hocbf"`` (SRL-MPC), ``"distance"`` (dist_mpc) or ``"none"``.
        omega_weight_scale: ω is charged ``omega_weight_scale · w_u`` (1 = literal, 0 = only v).
        increment_limits: enforce |Δu| bounds in the QP.
        lin_speed_floor_mps: linearise a (nearly) stopped robot as if it moved at this speed, so
            steering stays visible to the linear model (0 = literal).
        static_d_safe_m: against a stopped (parked or collided) robot or an obstacle part the
            barrier uses min(d_safe, this) [m]; a neighbour that does not move needs no margin
            for its own motion, and the guard keeps contact away (None = d_safe for every
            neighbour, the literal reading).
        static_d_safe_range_m: apply ``static_d_safe_m`` only while the robot is within this
            distance of its goal [m] (None = everywhere): a goal next to a parked robot can lie
            closer to it than d_safe allows.
        static_d_safe_path_m: with ``detour``, also apply ``static_d_safe_m`` (wherever the robot
            is) while its detour path, from its own cell and over this distance [m], passes
            closer to the static set than the clearance it plans for: the planner chose a gap
            narrower than radius + d_safe, and the barrier lets the robot through it (None = off).
        static_d_safe_stall_steps: a robot whose distance to its goal has not fallen by
            ``static_d_safe_stall_m`` for this many steps is stalled until it arrives: it applies
            ``static_d_safe_m`` wherever it is, and its detour plans for radius +
            min(d_safe, ``static_d_safe_m``) (0 = off). Only robots that would otherwise stay where
            they are get the narrower clearance; the others keep the default's behaviour.
        static_d_safe_stall_m: the progress [m] that resets a robot's stall count.
        detour_route_slack: a detouring robot keeps the route it was aimed along while that route,
            re-costed on the current map, costs at most (1 + this) × the shortest path's (plus
            0.5 m), instead of switching to each new shortest path (0 = off; ``ParkedDetour``'s
            ``route_slack``).
        crowd_escape_steps: with ``detour``, a robot that has moved less than ``crowd_escape_m``
            over the last this many steps, farther than 1 m from its goal, is jammed: for the
            next ``crowd_escape_hold_steps`` steps its reference is aimed along a grid path that
            goes round every robot it senses, moving ones included (``guidance/crowd.py``;
            0 = off).
        crowd_escape_m: the displacement [m] under which a robot counts as jammed.
        crowd_escape_hold_steps: how many steps a jammed robot follows its way out (>= 1).
        detour_static_cap: the detour plans for radius + min(d_safe, ``static_d_safe_m``) where
            the barrier keeps that from static objects (within ``static_d_safe_range_m`` of the
            goal), instead of radius + d_safe everywhere (False).
        static_rho_scale: the barriers against neighbours flagged static (the ones
            ``static_d_safe_m`` applies to) penalise their slack by ρ_obs × this (> 0; 1 = the
            same ρ as every barrier). Above 1 a robot held off a parked robot by the smaller
            clearance keeps it, instead of being pulled on into it by its reference.
        rear_cone_rad: a robot drops the barrier against a neighbour that closes in on it from
            behind, within this half-angle of its back [rad] (0 = off, the literal reading; below
            π/2): the neighbour, which has the robot ahead of it, keeps its barrier against it.
            Each barrier predicts the other robot at its last velocity, so without this a robot
            with a faster one behind it must run ahead of it, and is pushed far off its way.
            "Closes in from behind": μ̄ at k = 1 lies within the cone round the robot's heading,
            the robot's nominal speed is >= 0 and d̄ falls over the horizon.

    Behind the MPC:
        guard: a robot keeps its MPC command only if, going on and then braking, it stays
            ``guard_margin_m`` clear of what every other robot may do (go on or brake) and of the
            obstacles; otherwise it brakes (``modules/guard.py``; the HOCBF terms are soft, and in
            crowds they give way; False = literal).
        guard_margin_m: clearance the guard keeps at every predicted step [m].
        guard_neighbor_model: what the guard assumes a sensed neighbour may do before it brakes,
            from its last applied velocity: ``"keep"`` (hold it), ``"speed"`` (hold it or speed
            up by dv_max) or ``"increments"`` (any corner of its increment box); braking now is
            always included.
        guard_neighbor_parks: the guard also assumes that any sensed neighbour may park where
            it stands now. The env parks a robot the step it reaches its goal, and stops it dead
            (no braking), and a neighbour's goal is not sensed, so a robot that follows
            another closely may not be able to brake in time (``docs/dense_crowds.md``: it
            removes those collisions and costs about two points of success on the test family).
            False: neighbours only go on or brake.
        guard_fallback: what the guard commands when the MPC's command fails its check:
            ``"brake"`` (brake at the increment limits) or ``"search"`` (the command closest to
            the MPC's, in units of the increment limits, among the corners and edge midpoints of
            the increment box round the last applied control (v ± dv_max, ω ± dω_max) and
            (braking v, the MPC's ω), that passes the same check; brake where none does). A
            robot stopped next to a parked one, facing it, can then turn or back away instead
            of standing still while every forward command fails (``docs/dense_crowds.md``).
        guard_noise_k: against other robots the guard keeps guard_margin_m + k·σ̂, σ̂ the
            position noise each robot estimates online from what it senses (a sensed robot's
            position against the step its sensed velocity predicts; ``BrakeGuard.noise_sigma``;
            0 = off). With ``guard_noise_filter`` α < 1, σ̂ is that of the filtered positions,
            σ̂·√(α / (2 − α)). Without sensing noise σ̂ = 0, so nothing changes.
        guard_noise_filter: α of the guard's neighbour-position filter, in (0, 1] (1 = off):
            once σ̂ > 0, each sensed position is blended, α·sensed + (1 − α)·predicted, with the
            step its sensed velocity predicts from the last estimate (a constant-velocity
            filter; ``BrakeGuard.filtered``). It assumes independent position noise between
            steps; without sensing noise σ̂ = 0 and nothing changes.
        latency_max_steps: each robot estimates its own actuation latency, up to this many
            steps, from its applied velocity and its command history, and plans and guards from
            where its queued commands take it (``modules/latency.py``; 0 = off: the command is
            assumed to act at once).

    Information (SPEC §9):
        sensing_range_m: a robot senses another robot when that robot's bounding disc comes
            within this distance of its reference point [m] (``geometry/sensing.py``); the GSF
            neighbours, the guard and the detour read only sensed robots (the detour: the
            stopped robots a robot has sensed so far). Obstacle parts are a known map. None =
            every robot of the world (not a decentralised setting).
        position_filter: α in (0, 1] of each robot's filter of the positions it senses of other
            robots, for its GSFs: estimate = α·sensed + (1 − α)·(last estimate moved by the
            neighbour's sensed motion over the step); a pair not sensed at the last step starts
            again from the sensed position (1 = off). The neighbour's motion (velocity, heading)
            is sensed exactly, so with exact positions the estimate is exact and nothing
            changes; with position noise σ its error is σ·√(α / (2 − α)) (0.28σ at the default
            0.15, chosen on the validation families). In this project the
            only position noise is the noise perturbation's, so the filter runs in its model
            (``perturbations.NeighbourPositionNoise``).
    """

    horizon: int = _option(5, ("perception", "reference", "qp"))
    n_neighbors: int = _option(5, ("perception", "qp"))
    reference: str = _option("goal", ("reference",), literal="path")
    ref_taper_m: float = _option(1.0, ("reference",), literal=0.0)
    avoid_turn_rad: float = _option(0.3, ("reference",), literal=0.0)
    avoid_turn_range_m: float = _option(1.0, ("reference",))
    avoid_turn_static: bool = _option(True, ("reference",), literal=False)
    ref_align_speed: bool = _option(False, ("reference",))
    ref_align_free_rad: float = _option(0.0, ("reference",))
    ref_turn_cap: bool = _option(False, ("reference",))
    nominal: str = _option("last_control", ("perception",))
    signed_overlap: bool = _option(False, ("perception",))
    gsf_backend: str = _option("shapely", ("perception",))
    detour: bool = _option(True, ("detour",), literal=False)
    detour_margin_m: float = _option(0.1, ("detour",))
    detour_lookahead_m: float = _option(3.0, ("detour",))
    detour_replan_m: float = _option(0.1, ("detour",), literal=0.0)
    detour_goal_shift_m: float = _option(0.0, ("detour",))
    detour_keep_path: bool = _option(False, ("detour",))
    detour_commit_m: float = _option(0.0, ("detour",))
    detour_penalty: float = _option(20.0, ("detour",))
    detour_contact_penalty: float | None = _option(None, ("detour",))
    n_cbf: int = _option(3, ("qp",))
    hocbf_horizon: int = _option(3, ("qp",))
    gamma: float = _option(0.9, ("qp",))
    rho_obs: float = _option(1000.0, ("qp",), literal=100.0)
    w_theta: float = _option(0.01, ("qp",))
    penalty: str = _option("hocbf", ("qp",))
    omega_weight_scale: float = _option(0.0, ("qp",), literal=1.0)
    increment_limits: bool = _option(True, ("qp",))
    lin_speed_floor_mps: float = _option(0.0, ("qp",))
    static_d_safe_m: float | None = _option(0.15, ("qp",), literal=None)
    static_d_safe_range_m: float | None = _option(1.0, ("perception", "qp"))
    static_d_safe_path_m: float | None = _option(None, ("perception", "detour"))
    static_d_safe_stall_steps: int = _option(0, ("perception",))
    static_d_safe_stall_m: float = _option(0.25, ("perception",))
    static_rho_scale: float = _option(1.0, ("qp",))
    rear_cone_rad: float = _option(0.0, ("qp",))
    detour_static_cap: bool = _option(False, ("detour",))
    detour_route_slack: float = _option(0.0, ("detour",))
    crowd_escape_steps: int = _option(0, ("detour",))
    crowd_escape_m: float = _option(0.5, ("detour",))
    crowd_escape_hold_steps: int = _option(30, ("detour",))
    guard: bool = _option(True, ("guard",), literal=False)
    guard_margin_m: float = _option(0.005, ("guard",))
    guard_neighbor_model: str = _option("increments", ("guard",))
    guard_neighbor_parks: bool = _option(False, ("guard",))
    guard_fallback: str = _option("brake", ("guard",))
    latency_max_steps: int = _option(LATENCY_MAX_STEPS, ("guard",))
    guard_noise_k: float = _option(0.0, ("guard",))
    guard_noise_filter: float = _option(1.0, ("guard",))
    sensing_range_m: float | None = _option(SENSING_RANGE_M, ("perception", "detour", "guard"))
    # A no-op without position noise (bit-identical rollouts), as latency_max_steps is without
    # latency, so the literal reading (and so a policy file written before it) has it too.
    position_filter: float = _option(0.15, ("perception",))

    def __post_init__(self):
        check_field_types("Formulation", self)
        _choice("reference", self.reference, ("path", "goal"))
        _choice("nominal", self.nominal, ("last_control", "previous_plan"))
        _choice("gsf_backend", self.gsf_backend, GSF_BACKENDS)
        _choice("penalty", self.penalty, ("hocbf", "distance", "none"))
        _choice("guard_neighbor_model", self.guard_neighbor_model, ("keep", "speed", "increments"))
        _choice("guard_fallback", self.guard_fallback, GUARD_FALLBACKS)
        if self.horizon < 3:
            raise ValueError(f"Formulation: horizon={self.horizon} must be >= 3 (HOCBF needs k+2)")
        if not 1 <= self.hocbf_horizon <= self.horizon - 2:
            raise ValueError(
                f"Formulation: hocbf_horizon={self.hocbf_horizon} must be in [1, horizon-2="
                f"{self.horizon - 2}]"
            )
        if not 1 <= self.n_cbf <= self.n_neighbors:
            raise ValueError(
                f"Formulation: n_cbf={self.n_cbf} must be in [1, n_neighbors={self.n_neighbors}]"
            )
        if not 0 <= self.ref_align_free_rad < 1.5:
            raise ValueError(f"Formulation: ref_align_free_rad={self.ref_align_free_rad} must be "
                             "in [0, 1.5) rad")
        if not 0 < self.gamma <= 1:
            raise ValueError(f"Formulation: gamma={self.gamma} must be in (0, 1]")
        if not 0 < self.position_filter <= 1:
            raise ValueError(f"Formulation: position_filter={self.position_filter} must be in "
                             "(0, 1] (1 = off)")
        if not 0 < self.guard_noise_filter <= 1:
            raise ValueError(f"Formulation: guard_noise_filter={self.guard_noise_filter} must be "
                             "in (0, 1] (1 = off)")
        optional = ("static_d_safe_m", "static_d_safe_range_m", "static_d_safe_path_m")  # None = off
        for name in ("rho_obs", "w_theta", "omega_weight_scale", "ref_taper_m", "lin_speed_floor_mps",
                     "guard_noise_k",
                     "detour_margin_m", "detour_goal_shift_m", "detour_replan_m", "detour_commit_m",
                     "detour_route_slack",
                     "guard_margin_m", *optional):
            value = getattr(self, name)
            if value is not None and not value >= 0:
                allowed = "None (off) or >= 0" if name in optional else ">= 0"
                raise ValueError(f"Formulation: {name}={value} must be {allowed}")
        if not 0 <= self.rear_cone_rad < math.pi / 2:
            raise ValueError(f"Formulation: rear_cone_rad={self.rear_cone_rad} must be in "
                             "[0, π/2) rad (0 = off)")
        if self.crowd_escape_steps and not self.detour:
            raise ValueError(f"Formulation: crowd_escape_steps={self.crowd_escape_steps} needs "
                             "detour=True (it plans on the detour's grid)")
        if not (self.crowd_escape_steps >= 0 and self.crowd_escape_m > 0
                and self.crowd_escape_hold_steps >= 1):
            raise ValueError(f"Formulation: crowd_escape_steps={self.crowd_escape_steps} must be "
                             f">= 0 (0 = off), crowd_escape_m={self.crowd_escape_m} > 0 and "
                             f"crowd_escape_hold_steps={self.crowd_escape_hold_steps} >= 1")
        if not self.static_rho_scale > 0:
            raise ValueError(f"Formulation: static_rho_scale={self.static_rho_scale} must be > 0 "
                             "(1 = the same slack penalty as every barrier)")
        if not (self.static_d_safe_stall_steps >= 0 and self.static_d_safe_stall_m > 0):
            raise ValueError(f"Formulation: static_d_safe_stall_steps="
                             f"{self.static_d_safe_stall_steps} must be >= 0 (0 = off) and "
                             f"static_d_safe_stall_m={self.static_d_safe_stall_m} > 0")
        if (self.static_d_safe_stall_steps or self.static_d_safe_path_m is not None) and \
                self.static_d_safe_m is None:
            raise ValueError("Formulation: static_d_safe_stall_steps / static_d_safe_path_m "
                             "need static_d_safe_m (the clearance they apply); it is None")
        if not self.latency_max_steps >= 0:
            raise ValueError(f"Formulation: latency_max_steps={self.latency_max_steps} must be "
                             ">= 0 (0 = off)")
        if self.sensing_range_m is not None and not self.sensing_range_m > 0:
            raise ValueError(f"Formulation: sensing_range_m={self.sensing_range_m} must be None "
                             "(every robot) or > 0")
        if not self.detour_lookahead_m > 0:
            raise ValueError(f"Formulation: detour_lookahead_m={self.detour_lookahead_m} must be > 0")
        if not self.detour_penalty >= 1:
            raise ValueError(f"Formulation: detour_penalty={self.detour_penalty} must be >= 1 "
                             "(the cost factor of a cell inside the clearance; 1 = no penalty)")
        if self.detour_contact_penalty is not None and not (
                self.detour_contact_penalty >= self.detour_penalty):
            raise ValueError(f"Formulation: detour_contact_penalty={self.detour_contact_penalty} "
                             f"must be None (off) or >= detour_penalty={self.detour_penalty}")

    @classmethod
    def literal(cls, **overrides) -> Formulation:
        """The literal reading of SPEC §4 / the paper (ρ_obs 100, path reference, ω charged by w_u)."""
        # Each field's literal value is pinned in its metadata (``_option(..., literal=...)``), so
        # changing a default never changes the literal reading.
        base = {f.name: f.metadata["literal"] for f in dataclasses.fields(cls)}
        base.update(overrides)
        return cls(**base)

    @classmethod
    def preset(cls, name: str | None, **overrides) -> Formulation:
        """``"default"`` / None (our measured defaults) or ``"literal"``; overrides replace fields."""
        if name in (None, "default"):
            return cls(**overrides)
        if name == "literal":
            return cls.literal(**overrides)
        raise ValueError(f"formulation={name!r} is unknown; allowed: 'default', 'literal'")

    def replace(self, **changes) -> Formulation:
        return dataclasses.replace(self, **changes)

    def stage(self, name: str):
        """The options of one stage, a frozen value type holding only that stage's fields:
        ``"perception"`` (:class:`PerceptionOptions`), ``"reference"``, ``"detour"``, ``"qp"`` or
        ``"guard"`` (see :data:`STAGE_OPTIONS`). Each stage reads only its own."""
        if name not in STAGE_OPTIONS:
            raise ValueError(f"Formulation.stage: name={name!r} is unknown; allowed: "
                             f"{sorted(STAGE_OPTIONS)}")
        cls = STAGE_OPTIONS[name]
        return cls(**{f.name: getattr(self, f.name) for f in dataclasses.fields(cls)})


def _stage_options(stage: str, doc: str) -> type:
    """A frozen dataclass of the ``Formulation`` fields whose metadata names ``stage``."""
    fields = [(f.name, f.type, field(default=f.default)) for f in dataclasses.fields(Formulation)
              if stage in f.metadata["stages"]]
    cls = dataclasses.make_dataclass(f"{stage.capitalize() if stage != 'qp' else 'QP'}Options",
                                     fields, frozen=True)
    cls.__doc__ = doc + " Fields: " + ", ".join(name for name, _, _ in fields) + \
        " (see :class:`Formulation`)."
    cls.__module__ = __name__
    return cls


PerceptionOptions = _stage_options("perception", "What the perception computes: the nominal, "
                                   "sensing and the GSFs.")
ReferenceOptions = _stage_options("reference", "The path-tracking reference.")
DetourOptions = _stage_options("detour", "The detour planner round stopped robots.")
QPOptions = _stage_options("qp", "The HOCBF-MPC quadratic programme.")
GuardOptions = _stage_options("guard", "The braking guard and the latency estimate behind the MPC.")
# The per-stage value types, by stage name (``Formulation.stage``).
STAGE_OPTIONS = {"perception": PerceptionOptions, "reference": ReferenceOptions,
                 "detour": DetourOptions, "qp": QPOptions, "guard": GuardOptions}


@dataclass(frozen=True)
class ParamSpace:
    """λ = [w_p, w_u, d_safe]: initial value, admissible box Λ and increment bounds (SPEC §5).

    ``initial`` is the paper's (1.0, 1.0, 0.2 m); ``MANUAL_INITIAL`` = manual_mpc's setting is the
    documented alternative (a policy that outputs Δλ = 0 then *is* manual_mpc).
    """

    initial: tuple[float, float, float] = (1.0, 1.0, 0.2)
    low: tuple[float, float, float] = (0.01, 0.1, 0.2)
    high: tuple[float, float, float] = (1.0, 10.0, 1.0)
    delta_low: tuple[float, float, float] = (-0.5, -0.5, -0.1)
    delta_high: tuple[float, float, float] = (0.5, 0.5, 0.1)

    def __post_init__(self):
        for field_name in ("initial", "low", "high", "delta_low", "delta_high"):
            value = getattr(self, field_name)
            if len(value) != 3:
                raise ValueError(f"ParamSpace: {field_name}={value} must have 3 entries "
                                 "(w_p, w_u, d_safe)")
        for i, name in enumerate(("w_p", "w_u", "d_safe")):
            lo, hi, x = self.low[i], self.high[i], self.initial[i]
            if not lo <= hi:
                raise ValueError(f"ParamSpace: low {name}={lo} must be <= high {name}={hi}")
            if not lo <= x <= hi:
                raise ValueError(f"ParamSpace: initial {name}={x} is outside Λ = [{lo}, {hi}]")
            if not self.delta_low[i] <= 0 <= self.delta_high[i]:
                raise ValueError(f"ParamSpace: increment bounds of {name} "
                                 f"[{self.delta_low[i]}, {self.delta_high[i]}] must contain 0")


MANUAL_INITIAL = (0.01, 10.0, 0.2)  # manual_mpc's (w_p, w_u, d_safe) (SPEC §6)


@dataclass(frozen=True)
class RewardConfig:
    """Per-robot reward constants (paper eq. rl_reward, Table rl_parameters).

    ``progress`` is ours (0 = the paper's reward): + ``progress`` per metre the robot's distance to
    its goal shrank during the step (negative when it grew). The paper's reward pays for arrival
    only; with γ = 0.99 an arrival more than ~100 steps away is worth little, so a policy can learn
    to stall (timeouts are truncations, not penalised). A dense progress term removes that
    shortcut.

    ``barrier`` picks the distance the safety log-barrier measures against: ``"own"`` (the paper:
    the robot's own d_safe, so raising d_safe is itself penalised) or ``"fixed"`` (always
    ``d_safe_min_m``, so a larger d_safe costs nothing by itself and is judged only by the
    collisions and stalls it causes or prevents).

    ``timeout`` is ours (0 = the paper's reward): a one-off penalty when a training robot hits its
    per-robot step limit (timeouts are otherwise free truncations). The remaining time is not
    observed, so GAE credits the penalty mostly to the last steps before the limit.
    """

    arrival: float = 40.0
    collision: float = 80.0
    step: float = 0.05
    safe: float = 1.0
    d_safe_min_m: float = 0.2
    d_safe_max_m: float = 1.0
    eps_d_m: float = 0.01
    progress: float = 0.0
    barrier: str = "own"
    timeout: float = 0.0
    stall: float = 0.0
    world_stall: float = 0.0
    stall_speed_mps: float = 0.05
    stall_steps: int = 10

    def __post_init__(self):
        check_field_types("RewardConfig", self)
        if self.barrier not in ("own", "fixed"):
            raise ValueError(f"RewardConfig: barrier={self.barrier!r} is not allowed; "
                             "allowed: 'own', 'fixed'")
        if not 0 < self.d_safe_min_m < self.d_safe_max_m:
            raise ValueError(f"RewardConfig: need 0 < d_safe_min_m={self.d_safe_min_m} < "
                             f"d_safe_max_m={self.d_safe_max_m}")
        for name in ("timeout", "stall", "world_stall"):
            if getattr(self, name) < 0:
                raise ValueError(f"RewardConfig: {name}={getattr(self, name)} must be >= 0 "
                                 "(a penalty)")
        if not self.stall_speed_mps > 0 or self.stall_steps < 1:
            raise ValueError(f"RewardConfig: need stall_speed_mps={self.stall_speed_mps} > 0 "
                             f"and stall_steps={self.stall_steps} >= 1")


# What a field annotated ``int`` / ``float`` / ``bool`` / ``str`` accepts, and how to name it.
_KINDS = {
    "int": (numbers.Integral, "an int"),
    "float": (numbers.Real, "a real number (int or float)"),
    "bool": (bool, "a bool (True/False)"),
    "str": (str, "a str"),
}


def check_positive(owner: str, nonnegative: dict | None = None, **values) -> None:
    """Raise a ValueError naming ``owner``, the field and its value where a keyword value is not
    > 0, or a value of ``nonnegative`` is < 0."""
    for name, value in values.items():
        if not value > 0:
            raise ValueError(f"{owner}: {name}={value} must be > 0")
    for name, value in (nonnegative or {}).items():
        if not value >= 0:
            raise ValueError(f"{owner}: {name}={value} must be >= 0")


def check_field_types(owner: str, obj) -> None:
    """Raise a TypeError naming the field, the value and the expected type where a dataclass
    field annotated ``int``, ``float``, ``bool`` or ``str`` (optionally ``| None``) holds
    something else (a bool is no number here); fields of other types are left alone."""
    for f in dataclasses.fields(obj):
        kinds = [k.strip() for k in str(f.type).split("|")]
        value = getattr(obj, f.name)
        if value is None and "None" in kinds:
            continue
        kind = next((k for k in kinds if k in _KINDS), None)
        if kind is None:
            continue
        cls, what = _KINDS[kind]
        if not isinstance(value, cls) or (isinstance(value, bool) and kind != "bool"):
            allowed = f"{what} or None" if "None" in kinds else what
            raise TypeError(f"{owner}: {f.name}={value!r} must be {allowed}")


def check_int(owner: str, name: str, value, minimum: int) -> int:
    """``value`` as an int; a TypeError for a non-integer (or bool), a ValueError below
    ``minimum``, both naming ``owner``, the field and the value."""
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise TypeError(f"{owner}: {name}={value!r} must be an int >= {minimum}")
    if value < minimum:
        raise ValueError(f"{owner}: {name}={value!r} must be an int >= {minimum}")
    return int(value)


def _choice(name: str, value, allowed):
    if value not in allowed:
        raise ValueError(f"Formulation: {name}={value!r} is not allowed; allowed: {allowed}")


__all__ = ["MANUAL_INITIAL", "STAGE_OPTIONS", "DetourOptions", "Formulation", "GuardOptions",
           "ParamSpace", "PerceptionOptions", "QPOptions", "ReferenceOptions", "RewardConfig",
           "RobotLimits", "check_field_types", "check_int", "field"]
