"""HOCBF-MPC (paper Q2, SPEC §4) as a batched, differentiable TensorDict module.

The local problem of paper eq. ``cbf_optimization_problem`` is solved for every robot at once by one
``cvxpylayers.torch.CvxpyLayer``. The problem handed to the solver is kept tiny:

* the states are condensed out: with the kinematics linearised around the nominal trajectory
  (paper eq. ``app_diff_drive``), every predicted state is affine in the stacked controls
  ``u = [v_0, ω_0, …, v_{T-1}, ω_{T-1}]``; those affine maps are built in (differentiable) torch;
* the tracking cost (paper eq. ``cost``) becomes ``‖M u + m‖²``; by default ``M`` (5T × 2T) is
  reduced to its square QR factor ``R`` (2T × 2T, ``m → Qᵀm``), which leaves the minimiser unchanged;
* every HOCBF residual η (paper eq. ``hocbf_gamma``) with the geometry fixed by the GSFs is affine in
  ``u`` too, ``η = G u + h``; the penalty ``(ρ/2) Σ neg(η)²`` is written with slacks ``e ≥ 0``,
  ``e ≥ −η`` and ``(ρ/2) Σ e²``, so the problem stays a convex QP.

All parameter products (weights × matrices) are formed in torch, so the cvxpy problem is DPP with
parameters ``M, m, u_prev, G, h`` only.

Rollouts (collection, evaluation) need no gradient through the MPC. There the same QP goes, by
default, to DAQP (``rollout_solver="daqp"``), a dual active-set solver for small dense QPs: it
solves it to machine precision in tens of microseconds; the module's forward pass is about 6×
faster than through the layer's interior-point call (``benchmarks/mpc_solvers.py``). Whenever a
gradient is asked for, the cvxpylayers layer solves it.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Sequence
from dataclasses import dataclass

import cvxpy as cp
import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from srl_mpc_tensordict import keys
from srl_mpc_tensordict.config import Formulation, QPOptions, RobotLimits
from srl_mpc_tensordict.dynamics import (
    brake_controls,
    unicycle_rollout,
    unicycle_step,
    unwrap_sequence,
)

__all__ = [
    "DEFAULT_ROLLOUT_SOLVER",
    "DEFAULT_SOLVER",
    "ROLLOUT_SOLVERS",
    "SOLVERS",
    "SRLMPCModule",
    "brake_controls",
    "condense",
    "hocbf_residual",
    "linearize_unicycle",
    "safety_affine",
    "unicycle_rollout",
]

# Solver backends, all through cvxpylayers. ``solver`` is the CvxpyLayer ``solver`` argument (None =
# diffcp), ``args`` the default ``solver_args`` (merged with the user's).
# Why the tight tolerances: with ω unweighted (Formulation().omega_weight_scale = 0) ω is charged only
# through w_θ = 0.01 and the positions, so the cost is very flat along ω (Hessian eigenvalue ~1e-4).
# A solution within ε of the optimal cost can be off by sqrt(ε / 1e-4) in ω: the solvers' default
# tolerances (1e-8 gap, SCS 1e-4) leave ω off by up to 1e-2; these settings meet 1e-4.
_TIGHT_IPM = {"tol_gap_abs": 1e-12, "tol_gap_rel": 1e-12, "tol_feas": 1e-12, "tol_ktratio": 1e-10}
SOLVERS: dict[str, dict] = {
    # The paper's setting. Anderson acceleration off: at tight eps it stalls on some instances;
    # eps 1e-9 still leaves ω off by 2e-3 on some env states, 1e-11 meets 1e-4.
    "scs": {"solver": None, "args": {"solve_method": "SCS", "eps_abs": 1e-11, "eps_rel": 1e-11,
                                     "max_iters": 100000, "acceleration_lookback": 0}},
    # Iterative refinement to 1e-15: without it Clarabel's regularisation caps ω accuracy ~2e-4.
    "clarabel": {"solver": None, "args": {"solve_method": "Clarabel", **_TIGHT_IPM,
                                          "iterative_refinement_reltol": 1e-15,
                                          "iterative_refinement_abstol": 1e-15}},
    # moreau's default "auto" dispatch is ~3x slower than its interior-point method on these QPs.
    "moreau": {"solver": "MOREAU", "args": {"solver": "ipm", "ipm_settings": _TIGHT_IPM}},
}
DEFAULT_SOLVER = "moreau"
# Solvers for forward passes that need no gradient ("layer" = the cvxpylayers layer's own).
ROLLOUT_SOLVERS = ("daqp", "layer")
DEFAULT_ROLLOUT_SOLVER = "daqp"

# Tolerance on the solver's bound satisfaction before a solution is rejected [same unit as u].
_BOUND_TOL = 1e-3
_COST_FACTORS = ("qr", "full")
# diffcp options that only its derivative step accepts.
_DERIVATIVE_ONLY_ARGS = ("mode", "n_jobs_backward", "derivative_kwargs")


def hocbf_residual(H: torch.Tensor, gamma: float, H_c: int) -> torch.Tensor:
    """Discrete HOCBF residual of paper eq. ``hocbf_gamma`` along the last dim.

    η_k = H_{k+2} − 2(1−γ) H_{k+1} + (1−γ)² H_k for k = 1..H_c.

    Args:
        H: (..., T) barrier values H_1..H_T (index 0 holds k = 1).
        gamma: γ in (0, 1].
        H_c: HOCBF horizon, 1 <= H_c <= T − 2.

    Returns:
        (..., H_c) residuals η_1..η_{H_c}.
    """
    T = H.shape[-1]
    if not 1 <= H_c <= T - 2:
        raise ValueError(f"hocbf_residual: H_c={H_c} must be in [1, T-2={T - 2}] for H of shape "
                         f"{tuple(H.shape)}")
    a = 1.0 - gamma
    return H[..., 2:H_c + 2] - 2.0 * a * H[..., 1:H_c + 1] + a * a * H[..., 0:H_c]


def safety_affine(
    pos_lin: torch.Tensor,
    pos_const: torch.Tensor,
    nominal_pos: torch.Tensor,
    direction: torch.Tensor,
    distance: torch.Tensor,
    d_safe: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Fixed-geometry barrier H_j,k = d̄_j,k + μ̄_j,kᵀ(p_k − p̄_k) − d_safe as an affine map of u.

    Args:
        pos_lin: (B, T, 2, n_u) linear part of the predicted positions p_1..p_T.
        pos_const: (B, T, 2) constant part of p_1..p_T [m].
        nominal_pos: (B, T, 2) nominal positions p̄_1..p̄_T [m].
        direction: (B, J, T, 2) unit μ̄ (neighbour → ego) at k = 1..T.
        distance: (B, J, T) d̄ at k = 1..T [m].
        d_safe: (B,) safety margin [m], or (B, J) one per neighbour.

    Returns:
        ``(H_lin, H_const)`` of shapes (B, J, T, n_u) and (B, J, T): H = H_lin @ u + H_const [m].
    """
    H_lin = torch.einsum("bjtc,btcn->bjtn", direction, pos_lin)
    H_const = (
        distance
        + (direction * (pos_const - nominal_pos).unsqueeze(1)).sum(-1)
        - (d_safe[:, :, None] if d_safe.dim() == 2 else d_safe[:, None, None])
    )
    return H_lin, H_const


def linearize_unicycle(
    nominal_states: torch.Tensor, nominal_controls: torch.Tensor, dt: float, speed_floor: float = 0.0
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Affine model s_{k+1} = A_k s_k + B_k u_k + c_k around the nominal (s̄_k, ū_k), k = 0..T−1.

    The model is exact at the nominal (s_{k+1} = f(s̄_k, ū_k) there). With ``speed_floor > 0`` the
    heading Jacobian of a robot with |v̄_k| < floor uses v̄ = ±floor (sign of v̄, + when 0), so that a
    stopped robot's steering still moves its predicted position.

    Args:
        nominal_states: (B, T+1, 3) s̄_0..s̄_T (only s̄_0..s̄_{T−1} are used).
        nominal_controls: (B, T, 2) ū_0..ū_{T−1}.
        dt: step [s].
        speed_floor: [m/s], 0 = plain linearisation.

    Returns:
        A (B, T, 3, 3), B (B, T, 3, 2), c (B, T, 3).
    """
    sb = nominal_states[:, :-1]
    ub = nominal_controls
    th = sb[..., 2]
    cos, sin = torch.cos(th), torch.sin(th)
    v_jac = ub[..., 0]
    if speed_floor > 0:
        sign = torch.where(v_jac < 0, -1.0, 1.0).to(v_jac)
        v_jac = torch.where(v_jac.abs() < speed_floor, sign * speed_floor, v_jac)
    Bsz, T = th.shape
    A = torch.eye(3, dtype=th.dtype, device=th.device).expand(Bsz, T, 3, 3).clone()
    A[..., 0, 2] = -dt * v_jac * sin
    A[..., 1, 2] = dt * v_jac * cos
    Bm = torch.zeros(Bsz, T, 3, 2, dtype=th.dtype, device=th.device)
    Bm[..., 0, 0] = dt * cos
    Bm[..., 1, 0] = dt * sin
    Bm[..., 2, 1] = dt
    f = unicycle_step(sb, ub, dt)
    c = f - (A @ sb.unsqueeze(-1)).squeeze(-1) - (Bm @ ub.unsqueeze(-1)).squeeze(-1)
    return A, Bm, c


def condense(
    s0: torch.Tensor, A: torch.Tensor, B: torch.Tensor, c: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Predicted states s_1..s_T as affine maps of the stacked controls u = [u_0; …; u_{T−1}].

    Args:
        s0: (B, 3) current state; A (B, T, 3, 3), B (B, T, 3, 2), c (B, T, 3) from
            :func:`linearize_unicycle`.

    Returns:
        ``(S_lin, S_const)``, shapes (B, T, 3, 2T) and (B, T, 3): s_k = S_lin[:, k−1] @ u + S_const.
    """
    Bsz, T = A.shape[:2]
    lin = torch.zeros(Bsz, 3, 2 * T, dtype=A.dtype, device=A.device)
    const = s0
    lins, consts = [], []
    for k in range(T):
        lin = A[:, k] @ lin
        # u_k enters s_{k+1} through B_k only: columns 2k, 2k+1 of the stacked controls.
        lin = torch.cat((lin[..., : 2 * k], lin[..., 2 * k: 2 * k + 2] + B[:, k],
                         lin[..., 2 * k + 2:]), dim=-1)
        const = (A[:, k] @ const.unsqueeze(-1)).squeeze(-1) + c[:, k]
        lins.append(lin)
        consts.append(const)
    return torch.stack(lins, 1), torch.stack(consts, 1)


@dataclass(frozen=True)
class SoftQP:
    """The MPC's soft QP, written once; the cvxpylayers layer and DAQP both solve it.

        min_u,e  ‖M u + m‖² + (ρ/2)‖e‖²
        s.t.     lo ≤ u ≤ hi                       (input box, u = [v_0, ω_0, …, v_{T−1}, ω_{T−1}])
                 |D u − P u_prev| ≤ δ              (increment bounds, u_{−1} = u_prev; optional)
                 e ≥ 0,  e + G u ≥ −h              (softened safety constraints; n_e of them)

    Data ``(M, m, u_prev[, G, h])`` change every step (:meth:`SRLMPCModule.qp_parameters`);
    the structure here depends on the formulation and the limits only.

    Attributes:
        n_u: 2T controls; n_r: rows of M; n_e: slacks; rho: ρ (``rho_obs``);
        lo, hi: (n_u,) input bounds [m/s, rad/s]; delta: (n_u,) increment bounds, or None
        without increment limits; D: (n_u, n_u) u_k − u_{k−1}; P: (n_u, 2) u_prev's place.
    """

    n_u: int
    n_r: int
    n_e: int
    rho: float
    lo: np.ndarray
    hi: np.ndarray
    delta: np.ndarray | None
    D: np.ndarray
    P: np.ndarray

    @classmethod
    def of(cls, formulation: QPOptions, limits: RobotLimits, n_r: int, n_e: int) -> SoftQP:
        T = formulation.horizon
        n_u = 2 * T
        lo = np.tile([limits.v_min_mps, -limits.w_max_radps], T).astype(np.float64)
        hi = np.tile([limits.v_max_mps, limits.w_max_radps], T).astype(np.float64)
        delta = (np.tile([limits.dv_max_mps, limits.dw_max_radps], T).astype(np.float64)
                 if formulation.increment_limits else None)
        D = np.eye(n_u) - np.eye(n_u, k=-2)  # u_k − u_{k−1}; k = 0 against u_prev
        P = np.zeros((n_u, 2))
        P[:2] = np.eye(2)
        return cls(n_u, n_r, n_e, float(formulation.rho_obs), lo, hi, delta, D, P)

    def cvxpy_problem(self):
        """(problem, parameters [M, m, u_prev(, G, h)], variables [u(, e)]) for cvxpylayers."""
        u = cp.Variable(self.n_u, name="u")
        M = cp.Parameter((self.n_r, self.n_u), name="M")
        m = cp.Parameter(self.n_r, name="m")
        u_prev = cp.Parameter(2, name="u_prev")
        # The same constraints, written per input (v, ω) and with the increments as
        # differences: the conic solvers reach a tighter optimum from this form than from the
        # D and P matrices (clarabel: 1e-4 m/s against an uncondensed solve, tests/test_mpc.py).
        v, w = u[0::2], u[1::2]
        cons = [v >= self.lo[0], v <= self.hi[0], w >= self.lo[1], w <= self.hi[1]]
        if self.delta is not None:
            du = cp.hstack([u[0:2] - u_prev, u[2:] - u[:-2]])  # = D u − P u_prev
            cons += [cp.abs(du[0::2]) <= self.delta[0], cp.abs(du[1::2]) <= self.delta[1]]
        objective = cp.sum_squares(M @ u + m)
        params, variables = [M, m, u_prev], [u]
        if self.n_e:
            e = cp.Variable(self.n_e, name="e")
            G = cp.Parameter((self.n_e, self.n_u), name="G")
            h = cp.Parameter(self.n_e, name="h")
            cons += [e >= 0, e >= -(G @ u + h)]
            objective = objective + (self.rho / 2.0) * cp.sum_squares(e)
            params += [G, h]
            variables.append(e)
        return cp.Problem(cp.Minimize(objective), cons), params, variables

    def daqp_data(self, M, m, u_prev, G, h):
        """DAQP's ``min ½xᵀHx + fᵀx``, ``lower ≤ [x; A x] ≤ upper`` for x = [u, e], batched
        (numpy, float64): (H, f, A, upper, lower)."""
        b, n_u, n_e = M.shape[0], self.n_u, G.shape[1]
        n_x = n_u + n_e
        inf = 1e30  # DAQP's infinity
        H = np.zeros((b, n_x, n_x))
        H[:, :n_u, :n_u] = 2.0 * np.einsum("bri,brj->bij", M, M)
        H[:, n_u:, n_u:] = self.rho * np.eye(n_e)
        f = np.zeros((b, n_x))
        f[:, :n_u] = 2.0 * np.einsum("bri,br->bi", M, m)
        lo = np.concatenate([self.lo, np.zeros(n_e)])
        hi = np.concatenate([self.hi, np.full(n_e, inf)])
        rows_A, lo_A, hi_A = [], [], []
        if self.delta is not None:
            D = np.zeros((n_u, n_x))
            D[:, :n_u] = self.D
            c = np.zeros((b, n_u))
            c[:, :2] = u_prev
            rows_A.append(np.broadcast_to(D, (b, n_u, n_x)))
            lo_A.append(c - self.delta)
            hi_A.append(c + self.delta)
        if n_e:
            S = np.concatenate([G, np.broadcast_to(np.eye(n_e), (b, n_e, n_e))], -1)  # e + G u
            rows_A.append(S)
            lo_A.append(-h)
            hi_A.append(np.full((b, n_e), inf))
        A = np.ascontiguousarray(np.concatenate(rows_A, 1) if rows_A else np.zeros((b, 0, n_x)))
        upper = np.concatenate([np.broadcast_to(hi, (b, n_x))] + hi_A, 1)
        lower = np.concatenate([np.broadcast_to(lo, (b, n_x))] + lo_A, 1)
        return H, f, A, upper, lower


def solve_qp_daqp(params: Sequence[torch.Tensor], qp: SoftQP) -> tuple[torch.Tensor, torch.Tensor]:
    """Solve the batched :class:`SoftQP` with DAQP, one problem at a time (no gradient).

    The set-up is batched in numpy (:meth:`SoftQP.daqp_data`); only the solver call loops (DAQP
    has no batch interface).

    Args:
        params: ``(M, m, u_prev[, G, h])`` as the layer takes them: (b, r, 2T), (b, r), (b, 2),
            (b, E, 2T), (b, E).

    Returns:
        u (b, 2T) float64 and ok (b,) bool (False where DAQP did not report an optimum; u is 0
        there).
    """
    import daqp

    M, m, u_prev = (p.detach().cpu().numpy().astype(np.float64) for p in params[:3])
    b, _, n_u = M.shape
    if len(params) > 3:
        G, h = (p.detach().cpu().numpy().astype(np.float64) for p in params[3:5])
    else:
        G, h = np.zeros((b, 0, n_u)), np.zeros((b, 0))
    H, f, A, upper, lower = qp.daqp_data(M, m, u_prev, G, h)
    sense = np.zeros(upper.shape[1], dtype=np.int32)
    u = np.zeros((b, n_u))
    ok = np.zeros(b, dtype=bool)
    for i in range(b):
        try:
            x, _, flag, _ = daqp.solve(H[i], f[i], A[i], upper[i], lower[i], sense.copy())
        except Exception:  # noqa: BLE001, S112 - a failing robot gets the braking fallback (ok False)
            continue
        if flag == 1 and np.isfinite(x).all():
            u[i], ok[i] = x[:n_u], True
    return torch.from_numpy(u), torch.from_numpy(ok)


def _clip_controls(u: torch.Tensor, limits: RobotLimits) -> torch.Tensor:
    return torch.stack(
        (u[..., 0].clamp(limits.v_min_mps, limits.v_max_mps),
         u[..., 1].clamp(-limits.w_max_radps, limits.w_max_radps)),
        dim=-1,
    )


@dataclass
class _Inputs:
    state: torch.Tensor
    velocity: torch.Tensor
    nominal_states: torch.Tensor
    nominal_controls: torch.Tensor
    reference_states: torch.Tensor
    reference_controls: torch.Tensor
    neighbor: torch.Tensor
    direction: torch.Tensor
    distance: torch.Tensor
    params: torch.Tensor
    static: torch.Tensor | None = None

    def select(self, idx: torch.Tensor) -> _Inputs:
        return _Inputs(**{f: None if getattr(self, f) is None else getattr(self, f)[idx]
                          for f in self.__dataclass_fields__})


class SRLMPCModule(TensorDictModuleBase):
    """SRL-MPC's local HOCBF-MPC (paper Q2, SPEC §4) for a batch of robots.

    Keys (group ``"agents"``, leading dims ``(*batch)`` = ``(*env_batch, n_robots)``; any number of
    leading dims, flattened to one batched solve and reshaped back):

    Reads:
        ``("agents","state")`` (*batch, 3): current x, y [m], θ [rad] (= s_0).
        ``("agents","velocity")`` (*batch, 2): last applied v [m/s], ω [rad/s] (= u_{−1}).
        ``("agents","nominal","states")`` (*batch, T+1, 3), ``("agents","nominal","controls")``
            (*batch, T, 2): linearisation point; nominal positions p̄_1..p̄_T enter H.
        ``("agents","reference","states")`` (*batch, T, 3): p_ref, θ_ref for k = 1..T (θ_ref is
            unwrapped here relative to the robot's heading, step by step).
        ``("agents","reference","controls")`` (*batch, T, 2): U_ref for k = 0..T−1.
        ``("agents","gsf","neighbor")`` (*batch, K) int64, −1 = padding (term inactive).
        ``("agents","gsf","direction")`` (*batch, K, T, 2): unit μ̄ neighbour → ego, k = 1..T.
        ``("agents","gsf","distance")`` (*batch, K, T): d̄ [m], k = 1..T. The first ``n_cbf``
            neighbours (closest first) get safety terms.
        ``("agents","mpc_params")`` (*batch, 3): λ = [w_p, w_u, d_safe [m]].
        ``("agents","gsf","static")`` (*batch, K) bool, read only with
            ``Formulation.static_d_safe_m``: neighbours whose barrier uses min(d_safe, that).
        ``("agents","arrived")``, ``("agents","collided")`` (*batch, 1) bool, optional: a robot with
            either set is not solved (zero action, plan = hold, status 0).

    Writes:
        ``("agents","action")`` (*batch, 2): first planned control [v, ω], clipped to ``limits``.
        ``("agents","plan","states")`` (*batch, T+1, 3): nonlinear unicycle rollout of the planned
            controls from the current state (not the linear prediction).
        ``("agents","plan","controls")`` (*batch, T, 2): planned U.
        ``("agents","mpc_status")`` (*batch, 1) int64: 0 solved (or skipped), 1 fallback (solver
            failure, non-finite input/output, infeasible increment bounds); a fallback robot brakes.

    Outputs keep the dtype and device of ``("agents","state")``; the QP runs in float64 on CPU.
    Gradients of the outputs flow to ``mpc_params``, the GSFs, reference and state through
    cvxpylayers' implicit differentiation.

    Args:
        formulation: QP choices (horizon, n_cbf, H_c, γ, ρ, penalty, ...); default ``Formulation()``.
        limits: robot limits and Δt; default ``RobotLimits()``.
        solver: the cvxpylayers backend: ``"moreau"`` (default, fastest that passes the accuracy
            tests), ``"clarabel"`` (diffcp + Clarabel) or ``"scs"`` (diffcp + SCS, the paper's).
        rollout_solver: ``"daqp"`` (default): forward passes that need no gradient (no
            ``requires_grad`` input, or under ``torch.no_grad``) solve the same QP with DAQP;
            ``"layer"``: the layer solves every call.
        solver_args: extra solver options merged over the backend defaults (e.g. ``{"eps_abs":
            1e-9}`` for SCS, ``{"mode": "dense"}`` for exact diffcp gradients).
        cost_factor: ``"qr"`` (cost factor reduced to its 2T × 2T QR factor) or ``"full"``
            (5T × 2T); both give the same minimiser.
    """

    def __init__(
        self,
        formulation: Formulation | None = None,
        limits: RobotLimits | None = None,
        solver: str = DEFAULT_SOLVER,
        solver_args: dict | None = None,
        *,
        cost_factor: str = "qr",
        rollout_solver: str = DEFAULT_ROLLOUT_SOLVER,
    ):
        super().__init__()
        self.formulation = formulation if formulation is not None else Formulation()
        # The stage reads only its own options (the QP's, ``QPOptions``); the whole record
        # travels with the controller (``controller_stack``) so that its env produces what it
        # reads.
        self.options = self.formulation.stage("qp")
        self.limits = limits if limits is not None else RobotLimits()
        if solver not in SOLVERS:
            raise ValueError(f"SRLMPCModule: solver={solver!r} is unknown; allowed: {list(SOLVERS)}")
        if cost_factor not in _COST_FACTORS:
            raise ValueError(
                f"SRLMPCModule: cost_factor={cost_factor!r} is unknown; allowed: {_COST_FACTORS}"
            )
        if rollout_solver not in ROLLOUT_SOLVERS:
            raise ValueError(f"SRLMPCModule: rollout_solver={rollout_solver!r} is unknown; "
                             f"allowed: {list(ROLLOUT_SOLVERS)}")
        self.solver = solver
        self.rollout_solver = rollout_solver
        self.cost_factor = cost_factor
        self.solver_args = {**SOLVERS[solver]["args"], **(solver_args or {})}
        self.in_keys = [
            keys.STATE, keys.VELOCITY, keys.NOMINAL_STATES, keys.NOMINAL_CONTROLS,
            keys.REFERENCE_STATES, keys.REFERENCE_CONTROLS, keys.GSF_NEIGHBOR, keys.GSF_DIRECTION,
            keys.GSF_DISTANCE, keys.MPC_PARAMS,
        ]
        if self.options.static_d_safe_m is not None:
            self.in_keys.append(keys.GSF_STATIC)
        self.out_keys = [keys.ACTION, keys.PLAN_STATES, keys.PLAN_CONTROLS, keys.MPC_STATUS]
        # The layer is kept out of the module tree on purpose: cvxpylayers registers its problem
        # data (P, q, A) as sparse CSR buffers, which are constants of the formulation, not
        # weights. In the tree they would enter every state_dict and every collector weight
        # update, and Ray's weight sync cannot send sparse tensors ("Sparse CSR tensors do not
        # have is_contiguous"). Pickling (collector workers) still carries the layer.
        f = self.options
        self.qp = SoftQP.of(f, self.limits, 2 * f.horizon if cost_factor == "qr" else 5 * f.horizon,
                            self.n_safety)
        object.__setattr__(self, "_layer", self._build_layer())

    # ------------------------------------------------------------------ problem
    @property
    def n_safety(self) -> int:
        """Number of penalised residuals per robot (slack count)."""
        f = self.options
        if f.penalty == "hocbf":
            return f.n_cbf * f.hocbf_horizon
        if f.penalty == "distance":
            return f.n_cbf * f.horizon
        return 0

    def _build_layer(self):
        from cvxpylayers.torch import CvxpyLayer

        # A fresh cp.Problem per layer: two layers sharing one problem return wrong solutions.
        problem, params, variables = self.qp.cvxpy_problem()
        if not problem.is_dpp():
            raise RuntimeError("SRLMPCModule: the QP is not DPP (internal error)")
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            # Options go in at construction too: moreau reads them when it builds its solver.
            layer = CvxpyLayer(
                problem, parameters=params, variables=variables,
                solver=SOLVERS[self.solver]["solver"],
                solver_args={k: v for k, v in self.solver_args.items()
                             if k not in _DERIVATIVE_ONLY_ARGS},
            )
        return layer

    def qp_parameters(self, x: _Inputs) -> tuple[torch.Tensor, ...]:
        """Differentiable QP data ``(M, m, u_prev, G, h)`` for flattened inputs (B, ...) (float64)."""
        f, lim = self.options, self.limits
        T = f.horizon
        s0 = x.state
        th0 = s0[:, 2]
        nom_s = torch.cat((x.nominal_states[..., :2],
                           unwrap_sequence(th0, x.nominal_states[..., 2]).unsqueeze(-1)), -1)
        A, Bm, c = linearize_unicycle(nom_s, x.nominal_controls, lim.dt_s, f.lin_speed_floor_mps)
        S_lin, S_const = condense(s0, A, Bm, c)
        th_ref = unwrap_sequence(th0, x.reference_states[..., 2])
        w_p, w_u, d_safe = x.params.unbind(-1)
        sq_wp = w_p.clamp_min(1e-12).sqrt()
        sq_wu = w_u.clamp_min(1e-12).sqrt()
        sq_wth = math.sqrt(f.w_theta)
        Bsz, n_u = s0.shape[0], 2 * T
        pos_lin = S_lin[:, :, :2]
        M_pos = sq_wp[:, None, None] * pos_lin.reshape(Bsz, 2 * T, n_u)
        m_pos = sq_wp[:, None] * (S_const[..., :2] - x.reference_states[..., :2]).reshape(Bsz, -1)
        M_th = sq_wth * S_lin[:, :, 2]
        m_th = sq_wth * (S_const[..., 2] - th_ref)
        u_scale = torch.tensor([1.0, math.sqrt(f.omega_weight_scale)], dtype=s0.dtype,
                               device=s0.device).repeat(T)
        diag_u = sq_wu[:, None] * u_scale
        M_u = torch.diag_embed(diag_u)
        m_u = -diag_u * x.reference_controls.reshape(Bsz, -1)
        M = torch.cat((M_pos, M_th, M_u), dim=1)
        m = torch.cat((m_pos, m_th, m_u), dim=1)
        if self.cost_factor == "qr":
            # ‖Mu + m‖² = ‖Ru + Qᵀm‖² + const: same minimiser, 2T instead of 5T residual rows.
            Q, R = torch.linalg.qr(M, mode="reduced")
            m = (Q.transpose(-1, -2) @ m.unsqueeze(-1)).squeeze(-1)
            M = R
        out = [M, m, x.velocity]
        if self.n_safety:
            J = f.n_cbf
            if f.static_d_safe_m is not None:
                d_safe = torch.where(x.static[:, :J], d_safe.clamp(max=f.static_d_safe_m)[:, None],
                                     d_safe[:, None])
            H_lin, H_const = safety_affine(
                pos_lin, S_const[..., :2], x.nominal_states[:, 1:, :2], x.direction[:, :J],
                x.distance[:, :J], d_safe,
            )
            valid = (x.neighbor[:, :J] >= 0).to(s0.dtype)
            if f.rear_cone_rad > 0:
                valid = valid * ~self._closing_from_behind(x, J)
            if f.penalty == "hocbf":
                G = hocbf_residual(H_lin.transpose(-1, -2), f.gamma, f.hocbf_horizon)
                G = G.transpose(-1, -2)
                h = hocbf_residual(H_const, f.gamma, f.hocbf_horizon)
            else:
                G, h = H_lin, H_const
            if f.static_d_safe_m is not None and f.static_rho_scale != 1.0:
                # A row scaled by √s needs a √s times larger slack: its penalty is ρ·s, with
                # the QP's structure (and its DPP parameters) unchanged.
                valid = valid * torch.where(x.static[:, :J], math.sqrt(f.static_rho_scale), 1.0)
            # A padding neighbour gets G = 0, h = 0: its slack is 0 and it adds nothing.
            G = G * valid[:, :, None, None]
            h = h * valid[:, :, None]
            out += [G.reshape(Bsz, -1, n_u), h.reshape(Bsz, -1)]
        return tuple(out)

    def _closing_from_behind(self, x: _Inputs, J: int) -> torch.Tensor:
        """(B, J) bool: neighbours that close in on the robot from behind (``rear_cone_rad``).

        μ̄ (neighbour → ego) at k = 1 within ``rear_cone_rad`` of the robot's heading puts the
        neighbour behind it; with the robot's nominal speed >= 0 its own motion opens that gap,
        so a d̄ that falls from k = 1 to k = T is the neighbour's doing (a parked robot behind
        never closes in).
        """
        th = x.state[:, 2]
        heading = torch.stack((th.cos(), th.sin()), -1)  # (B, 2)
        behind = (x.direction[:, :J, 0] * heading[:, None]).sum(-1) > math.cos(self.options.rear_cone_rad)
        forward = (x.nominal_controls[:, :, 0] >= 0).all(-1)[:, None]
        closing = x.distance[:, :J, -1] < x.distance[:, :J, 0]
        return behind & forward & closing & (x.neighbor[:, :J] >= 0)

    # ------------------------------------------------------------------ solve
    def _call_layer(self, params: Sequence[torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
        """One batched layer call. Returns (u (b, 2T), ok (b,) bool)."""
        args = self.solver_args
        if not (torch.is_grad_enabled() and any(p.requires_grad for p in params)):
            # diffcp's solve-only path hands every option to the solver, which rejects these.
            args = {k: v for k, v in args.items() if k not in _DERIVATIVE_ONLY_ARGS}
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            sol = self._layer(*params, solver_args=args)
        u = sol[0]
        ok = torch.isfinite(u).all(-1)
        if self.solver == "moreau":
            info = self._layer.ctx.solver_ctx.get_torch_solver("cpu").info
            status = getattr(info, "status", None)
            if status is not None:
                if not isinstance(status, (list, tuple)):
                    status = [status]
                solved = torch.tensor([int(s) in (1, 4) for s in status], device=u.device)
                ok = ok & solved
        return u, ok

    def _solve(self, params: Sequence[torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
        """Batched solve that never raises. No gradient asked for (and ``rollout_solver`` daqp):
        DAQP, robot by robot. Otherwise the layer; on an exception, retried robot by robot."""
        needs_grad = torch.is_grad_enabled() and any(p.requires_grad for p in params)
        if self.rollout_solver == "daqp" and not needs_grad:
            return solve_qp_daqp(params, self.qp)
        try:
            return self._call_layer(params)
        except Exception as err:  # noqa: BLE001 - any solver error must end in the fallback
            warnings.warn(f"SRLMPCModule: batched {self.solver} solve failed ({err!r}); "
                          "retrying robot by robot", RuntimeWarning, stacklevel=2)
        us, oks = [], []
        n_u = 2 * self.options.horizon
        for i in range(params[0].shape[0]):
            try:
                u, ok = self._call_layer([p[i:i + 1] for p in params])
            except Exception:  # noqa: BLE001
                u = params[0].new_zeros(1, n_u)
                ok = torch.zeros(1, dtype=torch.bool)
            us.append(u)
            oks.append(ok)
        return torch.cat(us), torch.cat(oks)

    def _feasible(self, x: _Inputs, u: torch.Tensor) -> torch.Tensor:
        """(b,) whether u satisfies the input and increment bounds within ``_BOUND_TOL``."""
        lim, T = self.limits, self.options.horizon
        U = u.detach().reshape(-1, T, 2)
        tol = _BOUND_TOL
        ok = ((U[..., 0] >= lim.v_min_mps - tol) & (U[..., 0] <= lim.v_max_mps + tol)
              & (U[..., 1].abs() <= lim.w_max_radps + tol)).all(-1)
        if self.options.increment_limits:
            dU = torch.diff(torch.cat((x.velocity.detach().unsqueeze(1), U), 1), dim=1)
            ok &= ((dU[..., 0].abs() <= lim.dv_max_mps + tol)
                   & (dU[..., 1].abs() <= lim.dw_max_radps + tol)).all(-1)
        return ok

    def _admissible(self, x: _Inputs) -> torch.Tensor:
        """(B,) robots whose inputs can be handed to the solver (finite, convex, feasible)."""
        lim, f = self.limits, self.options
        finite = torch.ones(x.state.shape[0], dtype=torch.bool, device=x.state.device)
        for name in ("state", "velocity", "nominal_states", "nominal_controls", "reference_states",
                     "reference_controls", "params"):
            t = getattr(x, name)
            finite &= torch.isfinite(t).reshape(t.shape[0], -1).all(-1)
        J = f.n_cbf
        valid = x.neighbor[:, :J] >= 0
        gsf_ok = (torch.isfinite(x.direction[:, :J]).all(-1).all(-1)
                  & torch.isfinite(x.distance[:, :J]).all(-1)) | ~valid
        finite &= gsf_ok.all(-1)
        convex = (x.params[:, 0] >= 0) & (x.params[:, 1] >= 0)
        ok = finite & convex
        if f.increment_limits:
            # u_0 exists iff u_{-1} is within one increment of the input box.
            v, w = x.velocity[:, 0], x.velocity[:, 1]
            ok &= ((v >= lim.v_min_mps - lim.dv_max_mps) & (v <= lim.v_max_mps + lim.dv_max_mps)
                   & (w.abs() <= lim.w_max_radps + lim.dw_max_radps))
        return ok

    # ------------------------------------------------------------------ forward
    def _read(self, td: TensorDictBase) -> tuple[_Inputs, torch.Size]:
        f = self.options
        T = f.horizon
        state = td.get(keys.STATE)
        if state.shape[-1:] != (3,):
            raise ValueError(f"SRLMPCModule: {keys.STATE} has shape {tuple(state.shape)}; "
                             "expected (*batch, 3)")
        lead = state.shape[:-1]
        tensors = {}
        specs = {
            "velocity": (keys.VELOCITY, (2,)),
            "nominal_states": (keys.NOMINAL_STATES, (T + 1, 3)),
            "nominal_controls": (keys.NOMINAL_CONTROLS, (T, 2)),
            "reference_states": (keys.REFERENCE_STATES, (T, 3)),
            "reference_controls": (keys.REFERENCE_CONTROLS, (T, 2)),
            "neighbor": (keys.GSF_NEIGHBOR, None),
            "direction": (keys.GSF_DIRECTION, None),
            "distance": (keys.GSF_DISTANCE, None),
            "params": (keys.MPC_PARAMS, (3,)),
        }
        neighbor = td.get(keys.GSF_NEIGHBOR)
        K = neighbor.shape[-1] if neighbor.dim() > len(lead) else 0
        if K < f.n_cbf:
            raise ValueError(f"SRLMPCModule: {keys.GSF_NEIGHBOR} has shape {tuple(neighbor.shape)};"
                             f" expected (*batch, K) with K >= n_cbf={f.n_cbf}")
        specs["neighbor"] = (keys.GSF_NEIGHBOR, (K,))
        specs["direction"] = (keys.GSF_DIRECTION, (K, T, 2))
        specs["distance"] = (keys.GSF_DISTANCE, (K, T))
        if f.static_d_safe_m is not None:
            specs["static"] = (keys.GSF_STATIC, (K,))
        for name, (key, tail) in specs.items():
            t = td.get(key, None)
            if t is None:
                why = " (Formulation.static_d_safe_m is set)" if name == "static" else ""
                raise KeyError(f"SRLMPCModule: {key} is missing from the input{why}")
            if tuple(t.shape) != tuple(lead) + tail:
                raise ValueError(f"SRLMPCModule: {key} has shape {tuple(t.shape)}; expected "
                                 f"{tuple(lead) + tail} (*batch={tuple(lead)}, T={T}, K={K})")
            tensors[name] = t
        B = int(math.prod(lead))
        dev = state.device
        flat = {"state": state.reshape(B, 3).to(torch.float64)}
        for name, t in tensors.items():
            t = t.reshape(B, *t.shape[len(lead):]).to(dev)
            flat[name] = t if name in ("neighbor", "static") else t.to(torch.float64)
        return _Inputs(**flat), lead

    def _inactive(self, td: TensorDictBase, lead: torch.Size) -> torch.Tensor:
        B = int(math.prod(lead))
        out = torch.zeros(B, dtype=torch.bool, device=td.get(keys.STATE).device)
        for key in (keys.ARRIVED, keys.COLLIDED):
            flag = td.get(key, None)
            if flag is not None:
                out |= flag.reshape(B, -1).any(-1).to(out.device)
        return out

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Solve the HOCBF-MPC for every robot in ``tensordict`` and write the out_keys."""
        x, lead = self._read(tensordict)
        out_dtype = tensordict.get(keys.STATE).dtype
        out_dtype = out_dtype if out_dtype.is_floating_point else torch.float32
        U, status = self._plan(x, self._inactive(tensordict, lead))
        T = self.options.horizon
        s0 = torch.nan_to_num(x.state, nan=0.0, posinf=0.0, neginf=0.0)
        states = unicycle_rollout(s0, U, self.limits.dt_s)
        action = _clip_controls(U[:, 0], self.limits)
        tensordict.set(keys.ACTION, action.reshape(*lead, 2).to(out_dtype))
        tensordict.set(keys.PLAN_STATES, states.reshape(*lead, T + 1, 3).to(out_dtype))
        tensordict.set(keys.PLAN_CONTROLS, U.reshape(*lead, T, 2).to(out_dtype))
        tensordict.set(keys.MPC_STATUS, status.reshape(*lead, 1))
        return tensordict

    def _plan(self, x: _Inputs, inactive: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Planned controls (B, T, 2) float64 and status (B,) int64 for flattened inputs."""
        T = self.options.horizon
        admissible = self._admissible(x)
        solve = admissible & ~inactive
        fallback = brake_controls(x.velocity, self.limits, T)
        status = (~admissible & ~inactive).to(torch.int64)
        U = torch.where(inactive[:, None, None], torch.zeros_like(fallback), fallback)
        idx = solve.nonzero().squeeze(-1)
        if idx.numel() == 0:
            return U, status
        xs = x.select(idx)
        params = [p.cpu() for p in self.qp_parameters(xs)]
        u, ok = self._solve(params)
        u = u.to(x.state.device)
        ok = ok.to(u.device) & self._feasible(xs, u)
        # Rejected solutions are replaced before scattering, so no NaN enters the graph.
        u = torch.where(ok[:, None], u, torch.zeros_like(u))
        U_sol = torch.where(ok[:, None, None], u.reshape(-1, T, 2), fallback[idx])
        U = U.index_copy(0, idx, U_sol)
        status = status.index_copy(0, idx, (~ok).to(torch.int64))
        return U, status
