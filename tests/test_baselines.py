"""Velocity-obstacle baselines (issue 7): heading controller, ORCA (pyrvo and our numpy ORCA),
AVOCADO opinion dynamics and VO-polytope cones."""

from __future__ import annotations

import math

import numpy as np
import pytest
import shapely
import torch
from tensordict import TensorDict

import srl_mpc_tensordict.modules.baselines.vo_polytope as vp
from srl_mpc_tensordict import keys as K
from srl_mpc_tensordict.config import RobotLimits
from srl_mpc_tensordict.envs import make_env
from srl_mpc_tensordict.modules.baselines import (
    AvocadoController,
    OrcaController,
    VOPolytopeController,
    holonomic_to_unicycle,
    orca_velocities,
    polygon_vo,
)
from srl_mpc_tensordict.modules.baselines.heading import circumradius
from srl_mpc_tensordict.modules.baselines.vo_polytope import extend_polygons, in_vo

pyrvo = pytest.importorskip("pyrvo")

SQUARE = [[0.2, -0.2], [0.2, 0.2], [-0.2, 0.2], [-0.2, -0.2]]
TRIANGLE = [[0.3, 0.0], [-0.2, 0.25], [-0.2, -0.25]]
CONTROLLERS = {
    "orca": OrcaController,
    "avocado": AvocadoController,
    "vo_polytope": VOPolytopeController,
}


def make_td(states, goals, footprints, velocity=None, arrived=None, collided=None, obstacles=None):
    """Tensordict of one world with the keys the baselines read (batch (1, N))."""
    n = len(states)
    v = max(len(f) for f in footprints)
    foot = np.array([list(f) + [f[-1]] * (v - len(f)) for f in footprints], dtype=float)
    td = TensorDict(
        {
            K.STATE: torch.tensor([states], dtype=torch.float64),
            K.VELOCITY: torch.zeros(1, n, 2, dtype=torch.float64)
            if velocity is None
            else torch.tensor([velocity], dtype=torch.float64),
            K.GOAL: torch.tensor([goals], dtype=torch.float64),
            K.FOOTPRINT: torch.tensor(foot[None]),
            K.ARRIVED: torch.zeros(1, n, 1, dtype=torch.bool)
            if arrived is None
            else torch.tensor(arrived).reshape(1, n, 1),
            K.COLLIDED: torch.zeros(1, n, 1, dtype=torch.bool)
            if collided is None
            else torch.tensor(collided).reshape(1, n, 1),
        },
        batch_size=[1],
    )
    if obstacles is not None:
        td.set(K.OBSTACLE_VERTICES, torch.tensor(np.asarray(obstacles, dtype=float)[None]))
    return td


def world_polygons(td) -> list[shapely.Polygon]:
    s = td.get(K.STATE)[0].numpy()
    f = td.get(K.FOOTPRINT)[0].numpy()
    out = []
    for (x, y, th), fp in zip(s, f):
        c, sn = math.cos(th), math.sin(th)
        out.append(shapely.Polygon(fp @ np.array([[c, sn], [-sn, c]]) + [x, y]))
    return out


def simulate(td, controller, steps, override=None):
    """Tiny unicycle + shapely loop: returns (arrival step per robot, collided?, td).

    ``override`` maps a robot index to a fixed (v, ω) it applies regardless of the controller.
    """
    limits = RobotLimits()
    n = td.get(K.STATE).shape[1]
    arrive = [-1] * n
    for t in range(steps):
        controller(td)
        action = td.get(K.ACTION)[0].numpy().copy()
        for i, u in (override or {}).items():
            action[i] = u
        s = td.get(K.STATE)[0].numpy().copy()
        s[:, 0] += limits.dt_s * action[:, 0] * np.cos(s[:, 2])
        s[:, 1] += limits.dt_s * action[:, 0] * np.sin(s[:, 2])
        s[:, 2] += limits.dt_s * action[:, 1]
        td.set(K.STATE, torch.tensor(s[None]))
        td.set(K.VELOCITY, torch.tensor(action[None]))
        polys = world_polygons(td)
        for i in range(n):
            for j in range(i + 1, n):
                if polys[i].intersects(polys[j]):
                    return arrive, True, td
        dist = np.linalg.norm(s[:, :2] - td.get(K.GOAL)[0].numpy(), axis=-1)
        arrived = td.get(K.ARRIVED)[0, :, 0].numpy() | (dist < 0.3)
        for i in np.flatnonzero(arrived):
            arrive[i] = t if arrive[i] < 0 else arrive[i]
        td.set(K.ARRIVED, torch.tensor(arrived).reshape(1, n, 1))
        if arrived.all():
            break
    return arrive, False, td


# ---------------------------------------------------------------- heading controller and module I/O


def test_heading_controller_limits_and_direction():
    lim = RobotLimits()
    theta = np.zeros(4)
    v_h = np.array([[1.0, 0.0], [0.0, 1.0], [0.0, -1.0], [0.01, 0.0]])
    last = np.array([[1.0, 0.0], [0.0, 0.0], [0.0, 0.0], [0.5, 0.3]])
    out = holonomic_to_unicycle(v_h, theta, last, lim)
    assert out[0].tolist() == pytest.approx([1.0, 0.0])
    # Sideways target: no forward speed, turn towards it (left = ω > 0) within the increment bound.
    assert out[1, 0] == pytest.approx(0.0) and out[1, 1] == pytest.approx(lim.dw_max_radps)
    assert out[2, 1] == pytest.approx(-lim.dw_max_radps)
    # Below the minimum speed the target is (0, 0), approached within the increment bounds.
    assert out[3].tolist() == pytest.approx([0.5 - lim.dv_max_mps, 0.0])
    behind = holonomic_to_unicycle(np.array([[-1.0, 0.0]]), np.zeros(1), np.zeros((1, 2)), lim)
    assert behind[0, 0] == 0.0  # forward only
    assert abs(behind[0, 1]) == pytest.approx(lim.dw_max_radps)


@pytest.mark.parametrize("name", sorted(CONTROLLERS))
def test_module_batches_zeroes_static_and_respects_limits(name):
    lim = RobotLimits()
    ctrl = CONTROLLERS[name](lim)
    rng = np.random.default_rng(1)
    envs, n = 2, 4
    pos = np.stack([rng.permutation(np.arange(n)) * 2.0 + 1.0, rng.uniform(1, 9, n)], -1)
    state = np.concatenate([pos, rng.uniform(-3, 3, (n, 1))], -1)
    state = np.broadcast_to(state, (3, envs, n, 3)).copy()
    velocity = np.broadcast_to(rng.uniform([0, -1], [1.2, 1], (n, 2)), (3, envs, n, 2)).copy()
    arrived = np.zeros((3, envs, n, 1), dtype=bool)
    arrived[1, 0, 2] = True
    collided = np.zeros_like(arrived)
    collided[2, 1, 0] = True
    td = TensorDict(
        {
            K.STATE: torch.tensor(state, dtype=torch.float32),
            K.VELOCITY: torch.tensor(velocity, dtype=torch.float32),
            K.GOAL: torch.tensor(rng.uniform(1, 9, (3, envs, n, 2)), dtype=torch.float32),
            K.FOOTPRINT: torch.tensor([SQUARE] * n, dtype=torch.float32).expand(3, envs, n, 4, 2),
            K.ARRIVED: torch.tensor(arrived),
            K.COLLIDED: torch.tensor(collided),
        },
        batch_size=[3, envs],
    )
    td = ctrl(td)
    action = td.get(K.ACTION)
    assert action.shape == (3, envs, n, 2) and action.dtype == torch.float32
    a = action.numpy().astype(float)
    assert np.isfinite(a).all()
    assert a[1, 0, 2].tolist() == [0.0, 0.0] and a[2, 1, 0].tolist() == [0.0, 0.0]
    static = (arrived | collided)[..., 0]
    moving = a[~static]
    last = velocity[~static]
    assert (moving[:, 0] >= -1e-6).all() and (moving[:, 0] <= lim.v_max_mps + 1e-6).all()
    assert (np.abs(moving[:, 1]) <= lim.w_max_radps + 1e-6).all()
    assert (np.abs(moving[:, 0] - last[:, 0]) <= lim.dv_max_mps + 1e-5).all()
    assert (np.abs(moving[:, 1] - last[:, 1]) <= lim.dw_max_radps + 1e-5).all()


def test_bad_input_names_the_field():
    td = make_td([[1, 1, 0], [3, 3, 0]], [[5, 5], [6, 6]], [SQUARE, SQUARE])
    td.set(K.GOAL, torch.zeros(1, 2, 3, dtype=torch.float64))
    with pytest.raises(ValueError, match="goal"):
        OrcaController()(td)
    with pytest.raises(ValueError, match="margin_m"):
        VOPolytopeController(margin_m=-1.0)
    with pytest.raises(ValueError, match="static_as"):
        OrcaController(static_as="wall")


# ---------------------------------------------------------------------------------------- ORCA


def _pyrvo_step(pos, vel, rad, pref, tau=0.5):
    sim = pyrvo.RVOSimulator()
    sim.set_time_step(0.1)
    for i in range(len(pos)):
        sim.add_agent(
            pos[i].tolist(), 15.0, len(pos), tau, tau, float(rad[i]), 1.5, vel[i].tolist()
        )
        sim.set_agent_pref_velocity(i, pref[i].tolist())
    sim.do_step()
    out = np.array([sim.get_agent_velocity(i).to_tuple() for i in range(len(pos))])
    lines = [
        [sim.get_agent_orca_line(i, k) for k in range(sim.get_agent_num_orca_lines(i))]
        for i in range(len(pos))
    ]
    return out, lines


def _f32(a):
    return a.astype(np.float32).astype(float)  # RVO2 runs in float32: give both the same inputs


def test_numpy_orca_matches_pyrvo_on_random_scenes():
    rng = np.random.default_rng(0)
    n_feasible = n_fallback = 0
    for trial in range(200):
        n = int(rng.integers(2, 16))
        pos = _f32(rng.uniform(0, 4 if trial % 2 else 10, (n, 2)))
        vel = _f32(rng.uniform(-1, 1, (n, 2)))
        pref = _f32(rng.uniform(-1.2, 1.2, (n, 2)))
        rad = _f32(rng.uniform(0.2, 0.5, n))
        ref, lines = _pyrvo_step(pos, vel, rad, pref)
        mine, _, _ = orca_velocities(pos, vel, rad, pref, 0.5)
        for i in range(n):
            viol = [(d[0] * (p[1] - ref[i, 1]) - d[1] * (p[0] - ref[i, 0])) for d, p in lines[i]]
            if max(viol, default=0.0) <= 1e-4 and np.linalg.norm(ref[i]) <= 1.5 + 1e-5:
                # Feasible half-planes (2-D LP): the optimum is unique, so the velocities agree.
                n_feasible += 1
                assert np.abs(mine[i] - ref[i]).max() < 1e-5, (trial, i)
            else:
                # 3-D LP fallback: RVO2's float32 sweep drifts by up to ~1e-2 (it even leaves the
                # speed disc); the least violation agrees.
                n_fallback += 1
                mine_viol = max(
                    d[0] * (p[1] - mine[i, 1]) - d[1] * (p[0] - mine[i, 0]) for d, p in lines[i]
                )
                assert mine_viol <= max(viol) + 2e-4, (trial, i)
                assert np.abs(mine[i] - ref[i]).max() < 5e-2, (trial, i)
    assert n_feasible > 1000 and n_fallback > 0  # both LP paths exercised


def test_orca_reciprocity():
    # Two identical discs on a collision course, already at their preferred velocities: each takes
    # exactly half of the avoidance (Δv_i = u/2 = −Δv_j), in pyrvo and in our ORCA.
    pos = np.array([[0.0, 0.0], [3.0, 0.2]])
    vel = np.array([[1.0, 0.0], [-1.0, 0.0]])
    rad = np.array([0.4, 0.4])
    ref, _ = _pyrvo_step(pos, vel, rad, vel, tau=2.0)
    mine, u, _ = orca_velocities(pos, vel, rad, vel, 0.5, time_horizon_s=2.0)
    assert np.abs(ref - mine).max() < 1e-5
    dv = mine - vel
    assert np.linalg.norm(dv[0]) > 0.05
    assert dv[0] == pytest.approx(-dv[1], abs=1e-6)
    assert dv[0] == pytest.approx(0.5 * u[0, 1], abs=1e-6)
    # The controller turns mirror-symmetric robots identically in their own frames.
    td = make_td([[2, 5, 0], [8, 5, math.pi]], [[8, 5], [2, 5]], [SQUARE, SQUARE], [[1, 0], [1, 0]])
    a = OrcaController()(td).get(K.ACTION)[0]
    assert torch.allclose(a[0], a[1], atol=1e-5)


def test_orca_avoids_static_obstacle_part():
    # A wall part between start and goal: ORCA's polygon obstacle lines steer around it.
    wall = [[4.8, 3.5], [5.2, 3.5], [5.2, 6.5], [4.8, 6.5]]
    td = make_td([[2, 5.3, 0]], [[8, 5.3]], [SQUARE], obstacles=[wall])
    ctrl = OrcaController()
    wall_poly = shapely.Polygon(wall)
    for _ in range(200):
        ctrl(td)
        a = td.get(K.ACTION)[0].numpy()
        s = td.get(K.STATE)[0].numpy().copy()
        s[:, 0] += 0.1 * a[:, 0] * np.cos(s[:, 2])
        s[:, 1] += 0.1 * a[:, 0] * np.sin(s[:, 2])
        s[:, 2] += 0.1 * a[:, 1]
        td.set(K.STATE, torch.tensor(s[None]))
        td.set(K.VELOCITY, torch.tensor(a[None]))
        assert not world_polygons(td)[0].intersects(wall_poly)


# ------------------------------------------------------------------------- behaviour in the env


def _env_rollout(robots, controller, steps=300):
    envs = pytest.importorskip("srl_mpc_tensordict.envs")
    env = envs.make_env("custom", robots=robots)
    td = env.rollout(steps, controller, break_when_any_done=False)
    arrived = td["next", "agents", "arrived"][0, :, :, 0]
    first = [int(a.float().argmax()) if a.any() else -1 for a in arrived.T]
    return first, bool(td["next", "agents", "collided"].any())


def _head_on():
    # 0.1 m lateral offset: the exactly symmetric face-off is ORCA's known deadlock.
    return [
        {"start": [2, 5, 0], "goal": [8, 5], "footprint": SQUARE},
        {"start": [8, 5.1, math.pi], "goal": [2, 5.1], "footprint": TRIANGLE},
    ]


def _crossing():
    robots = []
    for k in range(4):
        a = k * math.pi / 2
        start = [5 + 3.5 * math.cos(a), 5 + 3.5 * math.sin(a), a + math.pi]
        goal = [5 - 3.5 * math.cos(a), 5 - 3.5 * math.sin(a)]
        robots.append({"start": start, "goal": goal, "footprint": SQUARE if k % 2 else TRIANGLE})
    return robots


@pytest.mark.parametrize("name", sorted(CONTROLLERS))
def test_head_on_pair_passes(name):
    first, collided = _env_rollout(_head_on(), CONTROLLERS[name]())
    assert not collided
    assert min(first) >= 0, first


@pytest.mark.parametrize("name", sorted(CONTROLLERS))
def test_symmetric_crossing_of_four(name):
    first, collided = _env_rollout(_crossing(), CONTROLLERS[name]())
    assert not collided
    if name == "vo_polytope":
        assert min(first) >= 0, first
    # ORCA / AVOCADO (τ = 0.5 s) jam at the centre of the exactly symmetric crossing: their
    # velocities shrink below the heading controller's dead band; no collision is the property.


# ------------------------------------------------------------------------------------- AVOCADO


def test_avocado_with_responsibility_half_is_orca():
    # Opinions start at 0 (responsibility ½); without noise the first step equals our ORCA.
    rng = np.random.default_rng(3)
    n = 6
    states = np.concatenate([rng.uniform(1, 9, (n, 2)), rng.uniform(-3, 3, (n, 1))], -1)
    td = make_td(
        states.tolist(),
        rng.uniform(1, 9, (n, 2)).tolist(),
        [SQUARE] * n,
        np.stack([rng.uniform(0, 1, n), np.zeros(n)], -1).tolist(),
    )
    ctrl = AvocadoController(noise=0.0)
    scene, _ = ctrl.scene(td)
    ctrl.reset()
    ours = ctrl.plan(scene)[0]
    rad = np.full(n, math.hypot(0.2, 0.2) + 0.1)
    ref, _, _ = orca_velocities(scene.pos[0], scene.vel[0], rad, scene.pref[0], 0.5)
    assert np.abs(ours - ref).max() < 1e-6


def _avocado_head_on(ctrl, override):
    """Head-on at 1 m/s vs 0.5 m/s; returns (arrival steps, collided, responsibility of 0 for 1 and
    of 1 for 0 per step)."""
    td = make_td(
        [[2, 5, 0], [8, 5.15, math.pi]],
        [[8, 5], [2, 5.15]],
        [SQUARE, TRIANGLE],
        [[1.0, 0.0], [0.5, 0.0]],
    )
    resp = []
    plan = ctrl.plan

    def recording_plan(scene):
        out = plan(scene)
        resp.append(ctrl.responsibility[0, [0, 1], [1, 0]].copy())
        return out

    ctrl.plan = recording_plan
    arrive, collided, _ = simulate(td, ctrl, 150, override=override)
    return arrive, collided, np.array(resp)


@pytest.mark.parametrize("gate", [False, True])
def test_avocado_responsibility_adapts_to_non_cooperative_neighbour(gate):
    # Robot 1 drives straight at robot 0 and ignores it: robot 0's responsibility for it rises
    # well above ORCA's ½, and robot 0 gets out of the way.
    arrive, collided, resp = _avocado_head_on(
        AvocadoController(evidence_gate=gate), override={1: (0.5, 0.0)}
    )
    assert not collided and min(arrive) >= 0
    assert resp[0, 0] == pytest.approx(0.5, abs=1e-3)
    assert resp[:, 0].max() > 0.75
    assert resp[-1, 0] < 0.6  # once the pair has passed, attention fades and α relaxes to 0
    if gate:
        # Against a cooperating AVOCADO neighbour the responsibilities stay closer to ½.
        arrive, collided, coop = _avocado_head_on(AvocadoController(evidence_gate=True), None)
        assert not collided and min(arrive) >= 0
        assert coop.max() < resp[:, 0].max() - 0.1


def test_avocado_resets_robot_state_on_jump():
    td = make_td(
        [[2, 5, 0], [8, 5.1, math.pi]],
        [[8, 5], [2, 5.1]],
        [SQUARE, SQUARE],
        [[1.0, 0.0], [1.0, 0.0]],
    )
    ctrl = AvocadoController()
    for _ in range(5):
        simulate(td, ctrl, 1, override={1: (1.0, 0.0)})
    assert abs(ctrl._alpha[0, 0, 1]) > 1e-3
    s = td.get(K.STATE).clone()
    s[0, 1, :2] = torch.tensor([5.0, 9.0])  # respawned elsewhere
    td.set(K.STATE, s)
    ctrl(td)
    # One fresh opinion step from 0: only the noise and one Δt of drift.
    assert abs(ctrl._alpha[0, 0, 1]) < 0.05 and abs(ctrl._alpha[0, 1, 0]) < 0.05


# --------------------------------------------------------------------------------- VO-polytope


def _random_convex(rng, n_max=9):
    n = int(rng.integers(3, n_max + 1))
    angles = np.sort(rng.uniform(0, 2 * math.pi, n))
    r = rng.uniform(0.1, 0.5, n)
    pts = np.stack([r * np.cos(angles), r * np.sin(angles)], -1)
    hull = np.asarray(shapely.MultiPoint(pts).convex_hull.exterior.coords)[:-1]
    if shapely.Polygon(hull).exterior.is_ccw is False:
        hull = hull[::-1]
    return hull


def _pad(v, n):
    return np.concatenate([v, np.repeat(v[-1:], n - len(v), 0)])


@pytest.mark.parametrize("margin", [0.0, 0.1])
def test_vo_cone_is_exactly_the_colliding_relative_velocities(margin):
    rng = np.random.default_rng(7)
    checked = 0
    for _ in range(40):
        a = _random_convex(rng) + rng.uniform(-0.2, 0.2, 2)
        b = _random_convex(rng) + rng.uniform(-2.5, 2.5, 2)
        pa, pb = _pad(a, 9), _pad(b, 9)  # padding must not change anything
        ea, eb = extend_polygons(pa, margin), extend_polygons(pb, margin)
        sa = shapely.Polygon(a).buffer(margin, join_style="mitre", mitre_limit=100.0)
        sb = shapely.Polygon(b).buffer(margin, join_style="mitre", mitre_limit=100.0)
        assert shapely.Polygon(ea).symmetric_difference(sa).area < 1e-9
        vo = polygon_vo(ea, eb)
        assert bool(vo["overlap"]) == sa.intersects(sb)
        w = rng.uniform(-1, 1, (200, 2))
        inside = in_vo(w, vo)
        for wk, ins in zip(w, inside):
            if sa.intersects(sb):
                # Overlapping: forbidden iff moving further in along the penetration axis.
                assert ins == (float(wk @ vo["normal"]) > 0)
                continue
            # Ego A translating by t·w for t ∈ [0, 100 s] sweeps the hull of A and A + 100 w.
            swept = shapely.MultiPolygon(
                [sa, shapely.affinity.translate(sa, *(100 * wk))]
            ).convex_hull
            ang = math.atan2(wk[1], wk[0]) - float(vo["center"])
            ang = (ang + math.pi) % (2 * math.pi) - math.pi
            if min(abs(ang - vo["lo"]), abs(ang - vo["hi"])) < 1e-6:
                continue  # on the cone edge: touching, either answer is right
            assert ins == swept.intersects(sb), (wk, ins)
            checked += 1
    assert checked > 2000


def test_vo_cone_straddling_pi():
    # Neighbour directly behind (−x): the cone straddles ±π and must still be narrow.
    ego = np.array(SQUARE, dtype=float)
    other = np.array(SQUARE, dtype=float) + [-2.0, 0.0]
    vo = polygon_vo(ego, other)
    assert not vo["overlap"]
    assert vo["hi"] - vo["lo"] < math.pi / 2
    assert in_vo(np.array([-1.0, 0.0]), vo) and not in_vo(np.array([1.0, 0.0]), vo)
    assert in_vo(np.array([-1.0, 0.05]), vo) and in_vo(np.array([-1.0, -0.05]), vo)


def test_vo_polytope_falls_back_to_time_to_collision_penalty(monkeypatch):
    # Robot 0 is boxed in by five robots driving at it: no sample is outside every cone, so the
    # choice minimises 10 / t_c + ‖v − v_pref‖ and must still be finite and within the limits.
    import srl_mpc_tensordict.modules.baselines.vo_polytope as vp

    calls = []
    ttc = vp.time_to_collision
    monkeypatch.setattr(vp, "time_to_collision", lambda w, vo: calls.append(1) or ttc(w, vo))
    angles = np.linspace(0, 2 * math.pi, 6)[:-1]
    states = [[5.0, 5.0, 0.0]] + [
        [5 + 0.75 * math.cos(a), 5 + 0.75 * math.sin(a), a + math.pi] for a in angles
    ]
    goals = [[9.0, 5.0]] + [[5 - 3 * math.cos(a), 5 - 3 * math.sin(a)] for a in angles]
    td = make_td(states, goals, [SQUARE] * 6, [[0.5, 0.0]] + [[1.0, 0.0]] * 5)
    action = VOPolytopeController()(td).get(K.ACTION)[0].numpy()
    assert calls and np.isfinite(action).all()
    assert abs(action[0, 0] - 0.5) <= 0.2 + 1e-6


def _dense_plan_env(self, scene, e):
    """The all-pairs VO-polytope choice (every ego × every neighbour computed, the far ones
    masked afterwards): the reference the near-pairs implementation must equal bit for bit."""
    n = scene.pos.shape[1]
    parts = scene.obstacles[e]
    m = parts.shape[0]
    v = max(scene.world.shape[-2], parts.shape[-2] if m else 0)
    polys = vp._pad_vertices(scene.world[e], v)
    centers = scene.pos[e]
    radius = circumradius(scene.footprint[e])
    if m:
        part_c = parts.mean(-2)
        part_r = np.linalg.norm(parts - part_c[:, None, :], axis=-1).max(-1)
        polys = np.concatenate([polys, vp._pad_vertices(parts, v)])
        centers = np.concatenate([centers, part_c])
        radius = np.concatenate([radius, part_r])
    polys = vp.extend_polygons(polys, self.margin_m)
    vel = np.concatenate([scene.vel[e], np.zeros((m, 2))])
    static = np.concatenate([scene.static[e], np.ones(m, dtype=bool)])
    gap = np.linalg.norm(centers[None, :] - scene.pos[e][:, None], axis=-1)
    gap = gap - radius[None, :] - radius[:n, None]
    near = gap < self.neighbor_dist_m
    near[np.arange(n), np.arange(n)] = False
    near &= ~static[:n, None]
    vo = vp.polygon_vo(polys[:n, None], polys[None, :])  # (N, K)
    mutual = self.reciprocal & ~static  # (K,)
    apex = np.where(mutual[None, :, None], 0.5 * (vel[:n, None] + vel[None, :]), vel[None, :])
    samples = scene.vel[e][:, None, :] + self.offsets[None]  # (N, S, 2)
    fast = np.linalg.norm(samples, axis=-1) > self.max_speed_mps + 1e-9
    vo_s = {k: val[:, None] for k, val in vo.items()}  # (N, 1, K, ...)
    inside = vp.in_vo(samples[:, :, None, :] - apex[:, None], vo_s) & near[:, None, :]
    free = ~inside.any(-1) & ~fast
    cost = np.linalg.norm(samples - scene.pref[e][:, None], axis=-1)
    chosen = np.zeros((n, 2))
    has_free = free.any(-1)
    best_free = np.argmin(np.where(free, cost, np.inf), -1)
    chosen[has_free] = samples[has_free, best_free[has_free]]
    stuck = np.flatnonzero(~has_free & ~static[:n])
    if stuck.size:
        # Effective relative velocity: RVO assumes the neighbour makes the mirrored change.
        s = samples[stuck][:, :, None, :]
        w = np.where(
            mutual[None, None, :, None],
            2.0 * s - vel[stuck, None, None] - vel[None, None],
            s - vel,
        )
        vo_k = {k: val[stuck][:, None] for k, val in vo.items()}
        tc = np.where(near[stuck][:, None, :], vp.time_to_collision(w, vo_k), np.inf).min(-1)
        # t_c = 0 (moving deeper into a contact) still ranks samples by the second term.
        penalty = self.penalty_weight / np.maximum(tc, 1e-6) + cost[stuck]
        penalty = np.where(fast[stuck], np.inf, penalty)
        chosen[stuck] = samples[stuck, np.argmin(penalty, -1)]
    return chosen


@pytest.mark.parametrize("scenario, n", [("random_polygon", 25), ("nonconvex", 12)])
def test_vo_polytope_near_pairs_equal_the_dense_all_pairs_choice(monkeypatch, scenario, n):
    # A dense crowd and the scenario with obstacle parts, 40 steps: at every step and world the
    # near-pairs choice equals the all-pairs reference exactly, the stuck fallback included.
    fast = vp.VOPolytopeController._plan_env
    seen = {"steps": 0, "stuck": 0}

    def both(self, scene, e):
        got = fast(self, scene, e)
        want = _dense_plan_env(self, scene, e)
        assert np.array_equal(got, want), np.abs(got - want).max()
        seen["steps"] += 1
        return got

    real_ttc = vp.time_to_collision
    monkeypatch.setattr(vp, "time_to_collision",
                        lambda w, vo: seen.__setitem__("stuck", seen["stuck"] + 1) or real_ttc(w, vo))
    monkeypatch.setattr(vp.VOPolytopeController, "_plan_env", both)
    ctrl = VOPolytopeController()
    env = make_env(scenario, n_robots=n, num_envs=2, seed=1000)
    td = env.reset()
    for _ in range(40):
        td = env.step(ctrl(td))["next"]
    assert seen["steps"] == 80 and seen["stuck"] > 0
