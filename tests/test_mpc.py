"""Tests of the HOCBF-MPC module (SPEC §4): accuracy against an independent uncondensed solve,
gradients, HOCBF residuals, the fallback and shapes/dtypes."""

from __future__ import annotations

import math

import cvxpy as cp
import numpy as np
import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule, TensorDictSequential

from srl_mpc_tensordict import keys
from srl_mpc_tensordict.config import Formulation, ParamSpace, RobotLimits
from srl_mpc_tensordict.envs import make_env
from srl_mpc_tensordict.modules.mpc import (
    DEFAULT_SOLVER,
    SOLVERS,
    SRLMPCModule,
    brake_controls,
    hocbf_residual,
    safety_affine,
)

torch.set_num_threads(2)

LIMITS = RobotLimits()


# ---------------------------------------------------------------------------- instances
def random_instances(n: int, seed: int, formulation: Formulation | None = None,
                     dtype=torch.float64) -> TensorDict:
    """Plausible random robots: nominal = current state held at the last control, goal-aimed
    reference, neighbours (robots 0.1-2 m away, some moving, some padding) as circles of 0.2 m;
    the ones that do not move are flagged static (``("agents","gsf","static")``)."""
    f = formulation or Formulation()
    T, K, dt = f.horizon, f.n_neighbors, LIMITS.dt_s
    g = torch.Generator().manual_seed(seed)

    def U(*shape, lo=0.0, hi=1.0):
        return lo + (hi - lo) * torch.rand(*shape, generator=g, dtype=torch.float64)

    state = torch.stack((U(n, lo=-5, hi=5), U(n, lo=-5, hi=5), U(n, lo=-math.pi, hi=math.pi)), -1)
    vel = torch.stack((U(n, lo=-0.3, hi=1.5), U(n, lo=-1.5, hi=1.5)), -1)
    nom_u = vel[:, None].expand(n, T, 2).clone()
    nom_s = [state]
    for k in range(T):
        s = nom_s[-1]
        nom_s.append(torch.stack((s[:, 0] + dt * nom_u[:, k, 0] * torch.cos(s[:, 2]),
                                  s[:, 1] + dt * nom_u[:, k, 0] * torch.sin(s[:, 2]),
                                  s[:, 2] + dt * nom_u[:, k, 1]), -1))
    nom_s = torch.stack(nom_s, 1)
    bearing = state[:, 2] + U(n, lo=-1.2, hi=1.2)
    step = LIMITS.v_ref_mps * dt * torch.arange(1, T + 1, dtype=torch.float64)
    ref_p = state[:, None, :2] + step[None, :, None] * torch.stack(
        (torch.cos(bearing), torch.sin(bearing)), -1)[:, None]
    ref_s = torch.cat((ref_p, bearing[:, None, None].expand(n, T, 1)), -1)
    ref_u = torch.tensor([LIMITS.v_ref_mps, 0.0], dtype=torch.float64).expand(n, T, 2).clone()
    # Neighbours: circles of radius 0.2 around the ego, ego also a 0.2 circle.
    rng = U(n, K, lo=0.1, hi=2.0) + 0.4
    ang = U(n, K, lo=-math.pi, hi=math.pi)
    q0 = state[:, None, :2] + rng[..., None] * torch.stack((torch.cos(ang), torch.sin(ang)), -1)
    qv = U(n, K, 2, lo=-1.0, hi=1.0) * (U(n, K) < 0.5)[..., None]
    q = q0[:, :, None] + dt * torch.arange(1, T + 1, dtype=torch.float64)[None, None, :, None] \
        * qv[:, :, None]
    diff = nom_s[:, None, 1:, :2] - q
    dist_c = diff.norm(dim=-1)
    direction = diff / dist_c[..., None]
    distance = (dist_c - 0.4).clamp_min(0.0)
    order = distance.min(-1).values.argsort(-1)
    direction = direction.gather(1, order[..., None, None].expand(-1, -1, T, 2))
    distance = distance.gather(1, order[..., None].expand(-1, -1, T))
    static = (qv == 0).all(-1).gather(1, order)
    n_valid = torch.randint(1, K + 1, (n,), generator=g)
    neighbor = torch.arange(K).expand(n, K).clone()
    pad = torch.arange(K)[None] >= n_valid[:, None]
    neighbor[pad] = -1
    static &= ~pad
    direction = torch.where(pad[..., None, None], torch.tensor([1.0, 0.0], dtype=torch.float64),
                            direction)
    distance = torch.where(pad[..., None], torch.full_like(distance, 10.0), distance)
    params = torch.stack((U(n, lo=0.01, hi=1.0), U(n, lo=0.1, hi=10.0), U(n, lo=0.2, hi=1.0)), -1)
    td = TensorDict(
        {
            keys.STATE: state, keys.VELOCITY: vel, keys.NOMINAL_STATES: nom_s,
            keys.NOMINAL_CONTROLS: nom_u, keys.REFERENCE_STATES: ref_s,
            keys.REFERENCE_CONTROLS: ref_u, keys.GSF_NEIGHBOR: neighbor,
            keys.GSF_DIRECTION: direction, keys.GSF_DISTANCE: distance, keys.MPC_PARAMS: params,
            keys.GSF_STATIC: static,
        },
        batch_size=[],
    )
    return td.apply(lambda t: t.to(dtype) if t.is_floating_point() else t)


# ---------------------------------------------------------------------------- reference solve
def reference_solve(td: TensorDict, i: int, f: Formulation, lim: RobotLimits = LIMITS) -> np.ndarray:
    """Uncondensed QP with states as variables, explicit linearised dynamics and explicit neg()
    penalty, solved directly by cvxpy + Clarabel at tight tolerance. Returns U (T, 2)."""
    g = {k: td.get(k)[i].detach().double().numpy() for k in
         (keys.STATE, keys.VELOCITY, keys.NOMINAL_STATES, keys.NOMINAL_CONTROLS,
          keys.REFERENCE_STATES, keys.REFERENCE_CONTROLS, keys.GSF_DIRECTION, keys.GSF_DISTANCE,
          keys.MPC_PARAMS)}
    nbr = td.get(keys.GSF_NEIGHBOR)[i].numpy()
    static = (td.get(keys.GSF_STATIC)[i].numpy() if f.static_d_safe_m is not None
              else np.zeros(nbr.shape, dtype=bool))
    T, dt = f.horizon, lim.dt_s
    s0, u_prev = g[keys.STATE], g[keys.VELOCITY]
    sb, ub = g[keys.NOMINAL_STATES].copy(), g[keys.NOMINAL_CONTROLS]
    w_p, w_u, d_safe = g[keys.MPC_PARAMS]
    S = cp.Variable((T + 1, 3))
    Uv = cp.Variable((T, 2))
    cons = [S[0] == s0]
    for k in range(T):
        th, v = sb[k, 2], ub[k, 0]
        vj = v
        if f.lin_speed_floor_mps > 0 and abs(v) < f.lin_speed_floor_mps:
            vj = math.copysign(f.lin_speed_floor_mps, v if v != 0 else 1.0)
        # First-order Taylor expansion of the unicycle around (s̄_k, ū_k).
        fx = np.array([sb[k, 0] + dt * v * np.cos(th), sb[k, 1] + dt * v * np.sin(th),
                       th + dt * ub[k, 1]])
        cons += [
            S[k + 1, 0] == fx[0] - dt * vj * np.sin(th) * (S[k, 2] - th)
            + (S[k, 0] - sb[k, 0]) + dt * np.cos(th) * (Uv[k, 0] - v),
            S[k + 1, 1] == fx[1] + dt * vj * np.cos(th) * (S[k, 2] - th)
            + (S[k, 1] - sb[k, 1]) + dt * np.sin(th) * (Uv[k, 0] - v),
            S[k + 1, 2] == fx[2] + (S[k, 2] - th) + dt * (Uv[k, 1] - ub[k, 1]),
        ]
    cons += [Uv[:, 0] >= lim.v_min_mps, Uv[:, 0] <= lim.v_max_mps,
             cp.abs(Uv[:, 1]) <= lim.w_max_radps]
    if f.increment_limits:
        dU = cp.vstack([Uv[0:1] - u_prev[None], Uv[1:] - Uv[:-1]])
        cons += [cp.abs(dU[:, 0]) <= lim.dv_max_mps, cp.abs(dU[:, 1]) <= lim.dw_max_radps]
    th_ref = g[keys.REFERENCE_STATES][:, 2]
    cost = (w_p * cp.sum_squares(S[1:, :2] - g[keys.REFERENCE_STATES][:, :2])
            + f.w_theta * cp.sum_squares(S[1:, 2] - th_ref)
            + w_u * cp.sum_squares(Uv[:, 0] - g[keys.REFERENCE_CONTROLS][:, 0])
            + w_u * f.omega_weight_scale * cp.sum_squares(Uv[:, 1] - g[keys.REFERENCE_CONTROLS][:, 1]))
    pen = 0
    for j in range(f.n_cbf):
        if nbr[j] < 0 or f.penalty == "none":
            continue
        mu, d = g[keys.GSF_DIRECTION][j], g[keys.GSF_DISTANCE][j]
        ds = min(d_safe, f.static_d_safe_m) if static[j] else d_safe
        H = [d[k - 1] + mu[k - 1] @ (S[k, :2] - sb[k, :2]) - ds for k in range(1, T + 1)]
        a = 1 - f.gamma
        if f.penalty == "hocbf":
            terms = [H[k + 1] - 2 * a * H[k] + a * a * H[k - 1] for k in range(1, f.hocbf_horizon + 1)]
        else:
            terms = H
        pen = pen + sum(cp.square(cp.neg(t)) for t in terms)
    prob = cp.Problem(cp.Minimize(cost + f.rho_obs / 2 * pen), cons)
    prob.solve(solver=cp.CLARABEL, tol_gap_abs=1e-11, tol_gap_rel=1e-11, tol_feas=1e-11)
    assert prob.status == cp.OPTIMAL, prob.status
    return Uv.value


_N_ACC = 100
_FORMS = {"default": Formulation(), "literal_distance": Formulation.literal(penalty="distance"),
          "floor": Formulation(lin_speed_floor_mps=0.3)}


def env_instances(n: int, seed: int) -> TensorDict:
    """``n`` robot states from real ``random_polygon`` rollouts (4 envs × 15 robots, 12 steps driven
    by the default MPC), robots still moving, λ drawn uniformly from the admissible box Λ."""
    env = make_env("random_polygon", n_robots=15, num_envs=4, seed=0)
    with torch.no_grad():
        ro = env.rollout(12, SRLMPCModule(), break_when_any_done=False)
    agents = ro.get("agents")
    flat = agents.reshape(-1)
    moving = ~(flat.get("arrived") | flat.get("collided")).squeeze(-1)
    g = torch.Generator().manual_seed(seed)
    idx = moving.nonzero().squeeze(-1)
    idx = idx[torch.randperm(idx.numel(), generator=g)[:n]]
    assert idx.numel() == n
    td = TensorDict({k: flat.get(k[1:])[idx] for k in _MPC_IN_KEYS}, batch_size=[])
    box = ParamSpace()
    low, high = torch.tensor(box.low), torch.tensor(box.high)
    td.set(keys.MPC_PARAMS, low + (high - low) * torch.rand(n, 3, generator=g))
    return td.apply(lambda t: t.double() if t.is_floating_point() else t)


_MPC_IN_KEYS = SRLMPCModule().in_keys


@pytest.fixture(scope="module")
def accuracy_cases():
    cases = {}
    env_td = env_instances(_N_ACC, seed=0)
    for name, f in _FORMS.items():
        cases[name] = (env_td, np.stack([reference_solve(env_td, i, f) for i in range(_N_ACC)]))
    # Random instances add what a short rollout rarely shows: reversing, fast turns, high speed.
    f = _FORMS["default"]
    td = random_instances(_N_ACC, seed=1, formulation=f)
    cases["random"] = (td, np.stack([reference_solve(td, i, f) for i in range(_N_ACC)]))
    return cases


_MODULES: dict = {}


# Every cvxpylayers backend on its own (the layer solves no-grad calls too), and DAQP, the default
# solver of no-grad calls.
_ALL_SOLVERS = [*SOLVERS, "daqp"]


def _module(solver: str, f: Formulation, **kw) -> SRLMPCModule:
    key = (solver, f, tuple(sorted(kw.items())))
    if key not in _MODULES:
        if solver == "daqp":
            _MODULES[key] = SRLMPCModule(f, LIMITS, solver=DEFAULT_SOLVER, rollout_solver="daqp", **kw)
        else:
            _MODULES[key] = SRLMPCModule(f, LIMITS, solver=solver, rollout_solver="layer", **kw)
    return _MODULES[key]


# ---------------------------------------------------------------------------- (a) accuracy
@pytest.mark.parametrize("form", [*_FORMS, "random"])
@pytest.mark.parametrize("solver", _ALL_SOLVERS)
def test_matches_uncondensed_reference(accuracy_cases, solver, form):
    td, ref = accuracy_cases[form]
    mod = _module(solver, _FORMS.get(form, _FORMS["default"]))
    with torch.no_grad():
        out = mod(td.clone())
    assert (out.get(keys.MPC_STATUS) == 0).all()
    U = out.get(keys.PLAN_CONTROLS).numpy()
    assert np.abs(U - ref).max() <= 1e-4


def test_full_cost_factor_matches_qr(accuracy_cases):
    td, ref = accuracy_cases["random"]
    with torch.no_grad():
        out = _module("clarabel", _FORMS["default"], cost_factor="full")(td.clone())
    assert np.abs(out.get(keys.PLAN_CONTROLS).numpy() - ref).max() <= 1e-4


# ---------------------------------------------------------------------------- (c) HOCBF
def test_hocbf_residual_matches_paper_equation():
    g = torch.Generator().manual_seed(0)
    H = torch.randn(4, 3, 5, generator=g, dtype=torch.float64)
    for gamma in (0.1, 0.9, 1.0):
        for H_c in (1, 2, 3):
            eta = hocbf_residual(H, gamma, H_c)
            for k in range(1, H_c + 1):  # paper indices k = 1..H_c; H index k−1 holds step k
                expect = H[..., k + 1] - 2 * (1 - gamma) * H[..., k] + (1 - gamma) ** 2 * H[..., k - 1]
                torch.testing.assert_close(eta[..., k - 1], expect)
    with pytest.raises(ValueError, match="H_c=4"):
        hocbf_residual(H, 0.9, 4)


def test_safety_affine_matches_direct_evaluation():
    g = torch.Generator().manual_seed(0)
    B, J, T, n_u = 3, 2, 5, 10
    pos_lin = torch.randn(B, T, 2, n_u, generator=g, dtype=torch.float64)
    pos_const = torch.randn(B, T, 2, generator=g, dtype=torch.float64)
    nom = torch.randn(B, T, 2, generator=g, dtype=torch.float64)
    mu = torch.nn.functional.normalize(torch.randn(B, J, T, 2, generator=g, dtype=torch.float64),
                                       dim=-1)
    d = torch.rand(B, J, T, generator=g, dtype=torch.float64)
    ds = torch.rand(B, generator=g, dtype=torch.float64)
    u = torch.randn(B, n_u, generator=g, dtype=torch.float64)
    H_lin, H_const = safety_affine(pos_lin, pos_const, nom, mu, d, ds)
    p = (pos_lin @ u[:, None, :, None]).squeeze(-1) + pos_const
    direct = d + (mu * (p - nom)[:, None]).sum(-1) - ds[:, None, None]
    torch.testing.assert_close((H_lin @ u[:, None, :, None]).squeeze(-1), direct - H_const)


# ---------------------------------------------------------------------------- (d) fallback
@pytest.mark.parametrize("solver", _ALL_SOLVERS)
def test_fallback_on_broken_robot(solver):
    f = Formulation()
    td = random_instances(6, seed=3, formulation=f)
    mod = _module(solver, f)
    with torch.no_grad():
        good = mod(td.clone())
    broken = td.clone()
    broken.get(keys.GSF_DISTANCE)[1, 0, 2] = float("nan")  # NaN in an active neighbour's GSF
    broken.get(keys.VELOCITY)[4] = torch.tensor([3.0, 0.0], dtype=torch.float64)  # infeasible Δu
    with torch.no_grad():
        out = mod(broken)
    status = out.get(keys.MPC_STATUS).squeeze(-1)
    assert status.tolist() == [0, 1, 0, 0, 1, 0]
    for k in (keys.ACTION, keys.PLAN_STATES, keys.PLAN_CONTROLS):
        assert torch.isfinite(out.get(k)).all()
    keep = torch.tensor([0, 2, 3, 5])
    torch.testing.assert_close(out.get(keys.PLAN_CONTROLS)[keep],
                               good.get(keys.PLAN_CONTROLS)[keep], atol=1e-6, rtol=0)
    brake = brake_controls(broken.get(keys.VELOCITY)[[1, 4]], LIMITS, f.horizon)
    torch.testing.assert_close(out.get(keys.PLAN_CONTROLS)[[1, 4]], brake)
    # Robot 1 brakes by at most dv_max from its last control.
    dv = (out.get(keys.ACTION)[1] - broken.get(keys.VELOCITY)[1]).abs()
    assert dv[0] <= LIMITS.dv_max_mps + 1e-12 and dv[1] <= LIMITS.dw_max_radps + 1e-12


def test_fallback_when_solver_raises(monkeypatch):
    f = Formulation()
    td = random_instances(4, seed=4, formulation=f)
    mod = SRLMPCModule(f, LIMITS, solver="clarabel", rollout_solver="layer")

    def boom(*args, **kwargs):
        raise RuntimeError("solver exploded")

    monkeypatch.setattr(mod, "_call_layer", boom)
    with torch.no_grad():
        out = mod(td)
    assert (out.get(keys.MPC_STATUS) == 1).all()
    assert torch.isfinite(out.get(keys.ACTION)).all()


def test_daqp_failure_on_one_robot_falls_back(monkeypatch):
    import daqp

    f = Formulation()
    td = random_instances(4, seed=4, formulation=f)
    mod = SRLMPCModule(f, LIMITS)
    assert mod.rollout_solver == "daqp"
    with torch.no_grad():
        good = mod(td.clone())
    real, calls = daqp.solve, []

    def flaky(*args, **kwargs):
        calls.append(1)
        if len(calls) == 2:
            raise RuntimeError("solver exploded")
        if len(calls) == 3:
            x, fval, _, info = real(*args, **kwargs)
            return x, fval, -4, info  # iteration limit
        return real(*args, **kwargs)

    monkeypatch.setattr(daqp, "solve", flaky)
    with torch.no_grad():
        out = mod(td.clone())
    assert out.get(keys.MPC_STATUS).squeeze(-1).tolist() == [0, 1, 1, 0]
    brake = brake_controls(td.get(keys.VELOCITY)[[1, 2]], LIMITS, f.horizon)
    torch.testing.assert_close(out.get(keys.PLAN_CONTROLS)[[1, 2]], brake)
    torch.testing.assert_close(out.get(keys.PLAN_CONTROLS)[[0, 3]],
                               good.get(keys.PLAN_CONTROLS)[[0, 3]])


def test_gradient_calls_use_the_layer_and_match_daqp():
    """With a gradient asked for, the cvxpylayers layer solves; its solution is DAQP's."""
    f = Formulation()
    td = random_instances(8, seed=6, formulation=f)
    mod = SRLMPCModule(f, LIMITS)
    with torch.no_grad():
        fast = mod(td.clone()).get(keys.PLAN_CONTROLS)
    params = td.get(keys.MPC_PARAMS).clone().requires_grad_(True)
    grad_td = td.clone()
    grad_td.set(keys.MPC_PARAMS, params)
    out = mod(grad_td).get(keys.PLAN_CONTROLS)
    assert out.requires_grad
    out.sum().backward()
    assert torch.isfinite(params.grad).all() and params.grad.abs().sum() > 0
    torch.testing.assert_close(out.detach(), fast, atol=1e-5, rtol=0)


def test_unknown_rollout_solver_is_rejected():
    with pytest.raises(ValueError, match="rollout_solver='osqp'"):
        SRLMPCModule(rollout_solver="osqp")


def test_inactive_robots_are_skipped():
    f = Formulation()
    td = random_instances(4, seed=5, formulation=f)
    td.set(keys.ARRIVED, torch.tensor([[True], [False], [False], [False]]))
    td.set(keys.COLLIDED, torch.tensor([[False], [False], [True], [False]]))
    with torch.no_grad():
        out = _module("clarabel", f)(td)
    assert out.get(keys.MPC_STATUS).squeeze(-1).tolist() == [0, 0, 0, 0]
    assert (out.get(keys.ACTION)[[0, 2]] == 0).all()
    assert (out.get(keys.ACTION)[[1, 3]] != 0).any()


# ---------------------------------------------------------------------------- (e) shapes
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_leading_dims_dtype_and_sequential(dtype):
    f = Formulation()
    flat = random_instances(2 * 3 * 4, seed=6, formulation=f)
    td = TensorDict(
        {k: flat.get(k).reshape(2, 3, 4, *flat.get(k).shape[1:]) for k in flat.keys(True, True)},
        batch_size=[2, 3],
    )
    td = td.apply(lambda t: t.to(dtype) if t.is_floating_point() else t)
    mod = _module("clarabel", f)
    seq = TensorDictSequential(
        TensorDictModule(lambda p: p, in_keys=[keys.MPC_PARAMS], out_keys=[keys.MPC_PARAMS]), mod
    )
    with torch.no_grad():
        out = seq(td.clone())
    T = f.horizon
    expect = {keys.ACTION: (2,), keys.PLAN_STATES: (T + 1, 3), keys.PLAN_CONTROLS: (T, 2)}
    for k, tail in expect.items():
        assert out.get(k).shape == (2, 3, 4, *tail)
        assert out.get(k).dtype == dtype
    assert out.get(keys.MPC_STATUS).shape == (2, 3, 4, 1)
    assert out.get(keys.MPC_STATUS).dtype == torch.int64
    with torch.no_grad():
        flat_out = mod(flat.apply(lambda t: t.to(dtype) if t.is_floating_point() else t))
    torch.testing.assert_close(out.get(keys.ACTION).reshape(-1, 2), flat_out.get(keys.ACTION),
                               atol=1e-4 if dtype == torch.float32 else 1e-7, rtol=0)
    # Plan states are the nonlinear rollout of the plan controls, starting at the current state.
    torch.testing.assert_close(out.get(keys.PLAN_STATES)[..., 0, :], td.get(keys.STATE))


def test_policy_in_env_rollout():
    env = make_env("random_polygon", n_robots=5, num_envs=2, seed=3)
    with torch.no_grad():
        ro = env.rollout(3, _module("moreau", Formulation()), break_when_any_done=False)
    assert ro.get(keys.ACTION).shape == (2, 3, 5, 2)
    assert torch.isfinite(ro.get(keys.ACTION)).all()
    assert (ro.get(keys.MPC_STATUS) == 0).all()


def test_bad_shape_names_the_key():
    f = Formulation()
    td = random_instances(3, seed=7, formulation=f)
    td.set(keys.REFERENCE_STATES, torch.zeros(3, f.horizon + 1, 3, dtype=torch.float64))
    with pytest.raises(ValueError, match="reference"):
        _module("clarabel", f)(td)


# ---------------------------------------------------------------------------- (b) gradients
def _crafted_instance(f: Formulation) -> TensorDict:
    """One robot at 0.8 m/s heading +x toward a static neighbour 0.25 m off its path, interior
    optimum (no bound active) and an active HOCBF term: a locally stable active set."""
    T, dt, K = f.horizon, LIMITS.dt_s, f.n_neighbors
    td = random_instances(1, seed=0, formulation=f)
    v = torch.tensor([[0.8, 0.0]], dtype=torch.float64)
    nom_s = torch.tensor([[0.8 * dt * k, 0.0, 0.0] for k in range(T + 1)], dtype=torch.float64)[None]
    td.set(keys.STATE, nom_s[:, 0].clone())
    td.set(keys.VELOCITY, v)
    td.set(keys.NOMINAL_STATES, nom_s)
    td.set(keys.NOMINAL_CONTROLS, v[:, None].expand(1, T, 2).clone())
    td.set(keys.REFERENCE_STATES, nom_s[:, 1:].clone())
    td.set(keys.REFERENCE_CONTROLS, v[:, None].expand(1, T, 2).clone())
    qs = torch.tensor([(1.0, 0.25), (0.5, -1.5), (-1.5, 0.4), (3.0, 3.0), (4.0, 4.0)],
                      dtype=torch.float64)[:K]
    diff = nom_s[:, None, 1:, :2] - qs[None, :, None]
    dc = diff.norm(dim=-1)
    td.set(keys.GSF_DIRECTION, diff / dc[..., None])
    td.set(keys.GSF_DISTANCE, dc - 0.4)
    td.set(keys.GSF_NEIGHBOR, torch.arange(K)[None])
    td.set(keys.MPC_PARAMS, torch.tensor([[0.5, 1.0, 0.3]], dtype=torch.float64))
    return td


_GRAD_KEYS = (keys.MPC_PARAMS, keys.GSF_DIRECTION, keys.GSF_DISTANCE)


def _outputs_fn(mod: SRLMPCModule, base: TensorDict):
    def fn(*inputs):
        t = base.clone()
        for k, v in zip(_GRAD_KEYS, inputs):
            t.set(k, v)
        out = mod(t)
        assert (out.get(keys.MPC_STATUS) == 0).all()
        return out.get(keys.ACTION), out.get(keys.PLAN_STATES)

    return fn


@pytest.mark.parametrize("omega_scale", [0.0, 1.0])
def test_gradcheck_params_and_gsf(omega_scale):
    # moreau: its forward solve is smooth enough in the inputs for finite differences at 1e-6.
    f = Formulation(omega_weight_scale=omega_scale)
    base = _crafted_instance(f)
    fn = _outputs_fn(SRLMPCModule(f, LIMITS, solver="moreau"), base)
    inputs = tuple(base.get(k).clone().requires_grad_(True) for k in _GRAD_KEYS)
    action, _ = fn(*inputs)
    grads = torch.autograd.grad(action.sum(), inputs)
    assert all(g.abs().sum() > 0 for g in grads)
    assert torch.autograd.gradcheck(fn, inputs, eps=1e-6, atol=1e-5, rtol=1e-4)


@pytest.mark.parametrize("solver", ["scs", "clarabel"])
def test_diffcp_gradients_match_moreau(solver):
    # diffcp + SCS/Clarabel forward solutions carry ~1e-9 noise, too much for finite differences,
    # so their (exact, mode="dense") implicit gradients are checked against gradchecked moreau.
    f = Formulation()
    base = _crafted_instance(f)
    inputs = tuple(base.get(k).clone().requires_grad_(True) for k in _GRAD_KEYS)
    ref = torch.autograd.functional.jacobian(
        _outputs_fn(SRLMPCModule(f, LIMITS, solver="moreau"), base), inputs)
    got = torch.autograd.functional.jacobian(
        _outputs_fn(SRLMPCModule(f, LIMITS, solver=solver, solver_args={"mode": "dense"}), base),
        inputs)
    for r_out, g_out in zip(ref, got):
        for r, g in zip(r_out, g_out):
            torch.testing.assert_close(g, r, atol=1e-5, rtol=1e-4)


# ---------------------------------------------------------------------------- static d_safe
def test_static_d_safe_caps_the_margin_of_static_neighbours_only():
    """``static_d_safe_m``: a static neighbour's barrier uses min(d_safe, cap); oracle: the plain
    module with d_safe lowered to the cap (every neighbour static) or unchanged (none static)."""
    cap = 0.15
    f = Formulation(static_d_safe_m=cap, static_d_safe_range_m=None)
    td = random_instances(12, seed=11, formulation=f)
    td.set(keys.MPC_PARAMS, torch.tensor([0.5, 2.0, 0.6], dtype=torch.float64).expand(12, 3).clone())
    K = td.get(keys.GSF_NEIGHBOR).shape[-1]
    mod, plain = _module("clarabel", f), _module("clarabel", Formulation(static_d_safe_m=None))
    assert keys.GSF_STATIC in mod.in_keys and keys.GSF_STATIC not in plain.in_keys
    missing = td.clone()
    del missing[keys.GSF_STATIC]
    with pytest.raises(KeyError, match="static"):
        mod(missing)  # the flag is required once the option is on
    results = {}
    for name, flag in (("all", True), ("none", False)):
        t = td.clone()
        t.set(keys.GSF_STATIC, torch.full((12, K), flag))
        with torch.no_grad():
            results[name] = mod(t).get(keys.PLAN_CONTROLS)
    lowered = td.clone()
    lowered.get(keys.MPC_PARAMS)[:, 2] = cap
    with torch.no_grad():
        expect_all = plain(lowered).get(keys.PLAN_CONTROLS)
        expect_none = plain(td.clone()).get(keys.PLAN_CONTROLS)
    torch.testing.assert_close(results["all"], expect_all, atol=1e-6, rtol=0)
    torch.testing.assert_close(results["none"], expect_none, atol=1e-6, rtol=0)
    assert (results["all"] - results["none"]).abs().max() > 1e-3  # the cap changes plans here
    with pytest.raises(ValueError, match="static_d_safe_m=-0.1"):
        Formulation(static_d_safe_m=-0.1)


def test_static_rho_scale_is_rho_obs_times_it_for_static_neighbours_only():
    """``static_rho_scale``: the barrier of a static neighbour penalises its slack by ρ_obs ×
    the scale. Oracle: the module with ρ_obs itself scaled (every neighbour static) or unscaled
    (none static). d_safe 0.6 m keeps slacks active, so ρ shapes the plans."""
    scale, rho = 10.0, Formulation().rho_obs
    f = Formulation(static_d_safe_m=1.0, static_d_safe_range_m=None, static_rho_scale=scale)
    td = random_instances(12, seed=11, formulation=f)
    td.set(keys.MPC_PARAMS, torch.tensor([0.5, 2.0, 0.6], dtype=torch.float64).expand(12, 3).clone())
    K = td.get(keys.GSF_NEIGHBOR).shape[-1]
    mod = _module("clarabel", f)
    stiff = _module("clarabel", Formulation(static_d_safe_m=1.0, static_d_safe_range_m=None,
                                            rho_obs=rho * scale))
    soft = _module("clarabel", Formulation(static_d_safe_m=1.0, static_d_safe_range_m=None))
    plans = {}
    for flag in (True, False):
        t = td.clone()
        t.set(keys.GSF_STATIC, torch.full((12, K), flag))
        with torch.no_grad():
            plans[flag] = mod(t.clone()).get(keys.PLAN_CONTROLS)
            expect = (stiff if flag else soft)(t.clone()).get(keys.PLAN_CONTROLS)
        torch.testing.assert_close(plans[flag], expect, atol=1e-5, rtol=0)
    assert (plans[True] - plans[False]).abs().max() > 1e-3  # the scale changes plans here
    with pytest.raises(ValueError, match="static_rho_scale=0"):
        Formulation(static_rho_scale=0.0)


def test_rear_cone_drops_the_barrier_of_a_neighbour_closing_in_from_behind_only():
    """``rear_cone_rad``: a neighbour whose μ̄ at k = 1 lies within the cone round the robot's
    heading, and whose d̄ falls over the horizon while the robot's nominal speed is >= 0, adds
    no barrier. Oracle: the plain module with exactly those neighbours made padding (their
    index −1), the rest untouched; d_safe 0.6 m keeps barriers active, so dropping one shows."""
    cone = 1.0
    n = 40
    td = random_instances(n, seed=23)
    td.set(keys.MPC_PARAMS, torch.tensor([0.5, 2.0, 0.6], dtype=torch.float64).expand(n, 3).clone())
    J = Formulation().n_cbf
    th = td.get(keys.STATE)[:, 2].numpy()
    mu1 = td.get(keys.GSF_DIRECTION)[:, :J, 0].numpy()  # (n, J, 2)
    dist = td.get(keys.GSF_DISTANCE)[:, :J].numpy()
    nbr = td.get(keys.GSF_NEIGHBOR)[:, :J].numpy()
    fwd = (td.get(keys.NOMINAL_CONTROLS)[..., 0] >= 0).all(-1).numpy()
    behind = mu1[..., 0] * np.cos(th)[:, None] + mu1[..., 1] * np.sin(th)[:, None] > math.cos(cone)
    drop = behind & fwd[:, None] & (dist[..., -1] < dist[..., 0]) & (nbr >= 0)
    assert 3 <= drop.sum() and drop.any(-1).sum() < n  # some robots drop a term, some do not
    padded = td.clone()
    padded.get(keys.GSF_NEIGHBOR)[:, :J][torch.as_tensor(drop)] = -1
    with torch.no_grad():
        got = _module("clarabel", Formulation(rear_cone_rad=cone))(td.clone()).get(keys.PLAN_CONTROLS)
        expect = _module("clarabel", Formulation())(padded).get(keys.PLAN_CONTROLS)
        plain = _module("clarabel", Formulation())(td.clone()).get(keys.PLAN_CONTROLS)
    torch.testing.assert_close(got, expect, atol=1e-6, rtol=0)
    rows = torch.as_tensor(drop.any(-1))
    torch.testing.assert_close(got[~rows], plain[~rows], atol=1e-6, rtol=0)
    assert (got[rows] - plain[rows]).abs().amax() > 1e-3  # dropping the term changes plans here
    with pytest.raises(ValueError, match="rear_cone_rad=2"):
        Formulation(rear_cone_rad=2.0)


def test_env_flags_stopped_neighbours_as_static():
    env = make_env("random_polygon", n_robots=12, num_envs=2, seed=5,
                   formulation=Formulation(static_d_safe_range_m=None))
    td = env.reset()
    with torch.no_grad():
        ro = env.rollout(60, SRLMPCModule(env.formulation), break_when_any_done=False)
    nxt = ro.get("next")
    static, nbr = nxt.get(keys.GSF_STATIC), nxt.get(keys.GSF_NEIGHBOR)
    stopped = (nxt.get(keys.ARRIVED) | nxt.get(keys.COLLIDED)).squeeze(-1)  # (B, t, N)
    assert stopped.any(), "the rollout should park some robots"
    expect = torch.gather(stopped[:, :, None, :].expand(-1, -1, 12, -1), 3, nbr.clamp_min(0))
    expect &= nbr >= 0
    assert torch.equal(static, expect)
    assert td.get(keys.GSF_STATIC).dtype == torch.bool


def test_static_range_flags_only_robots_near_their_goals():
    f = Formulation(static_d_safe_m=0.1, static_d_safe_range_m=1.0)
    env = make_env("random_polygon", n_robots=12, num_envs=2, seed=5, formulation=f)
    with torch.no_grad():
        ro = env.rollout(60, SRLMPCModule(f), break_when_any_done=False)
    nxt = ro.get("next")
    static, nbr = nxt.get(keys.GSF_STATIC), nxt.get(keys.GSF_NEIGHBOR)
    stopped = (nxt.get(keys.ARRIVED) | nxt.get(keys.COLLIDED)).squeeze(-1)
    d_goal = (nxt.get(keys.STATE)[..., :2].double() - nxt.get(("agents", "goal")).double()).norm(dim=-1)
    expect = torch.gather(stopped[:, :, None, :].expand(-1, -1, 12, -1), 3, nbr.clamp_min(0))
    expect &= (nbr >= 0) & (d_goal < 1.0)[..., None]
    clear = ((d_goal - 1.0).abs() > 1e-4)[..., None].expand_as(static)  # float32 keys
    assert (static & ~expect & clear).sum() == 0 and (expect & ~static & clear).sum() == 0
    assert expect.any() and (static != torch.gather(
        stopped[:, :, None, :].expand(-1, -1, 12, -1), 3, nbr.clamp_min(0)) & (nbr >= 0)).any()


def test_soft_qp_structure_is_the_one_both_backends_solve():
    """SoftQP: the increment rows D u − P u_prev are the consecutive differences the cvxpy
    problem writes, the bounds are the limits, and the layer is built from it."""
    from srl_mpc_tensordict.modules.mpc import SoftQP

    f = Formulation()
    qp = SoftQP.of(f, LIMITS, n_r=2 * f.horizon, n_e=3)
    rng = np.random.default_rng(0)
    u, u_prev = rng.normal(size=qp.n_u), rng.normal(size=2)
    diffs = np.concatenate([u[:2] - u_prev, u[2:] - u[:-2]])
    assert np.allclose(qp.D @ u - qp.P @ u_prev, diffs)
    assert qp.lo.tolist() == [LIMITS.v_min_mps, -LIMITS.w_max_radps] * f.horizon
    assert qp.delta.tolist() == [LIMITS.dv_max_mps, LIMITS.dw_max_radps] * f.horizon
    problem, params, _ = qp.cvxpy_problem()
    assert problem.is_dpp() and [p.name() for p in params] == ["M", "m", "u_prev", "G", "h"]
    assert SoftQP.of(Formulation(increment_limits=False), LIMITS, 10, 0).delta is None
