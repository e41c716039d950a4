"""Continuous collision checks against a dense-sampling shapely oracle (SPEC §9)."""

import math

import numpy as np
import shapely
import torch

from srl_mpc_tensordict import make_env
from srl_mpc_tensordict.geometry.ccd import swept_contact
from srl_mpc_tensordict.geometry.polygon import pad_polygons, random_polygon

SUBSTEPS = 400
TOL = 1e-3


def _world(body, pose):
    c, s = math.cos(pose[2]), math.sin(pose[2])
    return shapely.Polygon(body @ np.array([[c, -s], [s, c]]).T + pose[:2])


def oracle_min_distance(body_a, a0, a1, body_b, b0, b1, substeps=SUBSTEPS):
    """Minimum shapely distance over ``substeps + 1`` evenly spaced τ of the chord step."""
    best = math.inf
    for tau in np.linspace(0.0, 1.0, substeps + 1):
        pa, pb = a0 + tau * (a1 - a0), b0 + tau * (b1 - b0)
        best = min(best, _world(body_a, pa).distance(_world(body_b, pb)))
    return best


def _square(half):
    return np.array([[-half, -half], [half, -half], [half, half], [-half, half]])


def _bar(length, width):
    return np.array([[-length / 2, -width / 2], [length / 2, -width / 2], [length / 2, width / 2],
                     [-length / 2, width / 2]])


def _check(cases, threshold=0.0):
    bodies_a = pad_polygons([c[0] for c in cases], 9)
    bodies_b = pad_polygons([c[3] for c in cases], 9)
    t = lambda k: torch.tensor(np.stack([c[k] for c in cases]), dtype=torch.float64)  # noqa: E731
    hit, _ = swept_contact(torch.as_tensor(bodies_a), t(1), t(2), torch.as_tensor(bodies_b), t(4),
                           t(5), threshold, TOL)
    for (ba, a0, a1, bb, b0, b1), h in zip(cases, hit.tolist()):
        d = oracle_min_distance(ba, a0, a1, bb, b0, b1)
        if d <= threshold:
            assert h, f"missed contact (oracle min distance {d:.5f})"
        if h:
            # a reported contact is within the tolerance (plus the oracle's sampling error)
            assert d <= threshold + TOL + 1e-3, f"false contact at oracle distance {d:.5f}"
    return hit


def test_head_on_squares_tunnelling_is_a_contact():
    # two squares of circumradius 0.1 m, 1.5 m/s each, centre gap +0.15 -> -0.15 m in one step
    half = 0.1 / math.sqrt(2)
    sq = _square(half)
    a0, a1 = np.array([0.0, 0.0, 0.0]), np.array([0.15, 0.0, 0.0])
    b0, b1 = np.array([0.15, 0.0, math.pi]), np.array([0.0, 0.0, math.pi])
    hit = _check([(sq, a0, a1, sq, b0, b1)])
    assert hit.all()
    # neither the start nor the end poses touch: the end-of-step check alone misses it
    assert _world(sq, a0).distance(_world(sq, b0)) > 0
    assert _world(sq, a1).distance(_world(sq, b1)) > 0


def test_thin_bars_swapping_sides_are_contacts():
    bar = _bar(0.6, 0.06)  # thin along the motion (x), long across it
    cases = []
    for off in np.linspace(-0.7, 0.7, 29):
        a0, a1 = np.array([0.0, off, math.pi / 2]), np.array([0.15, off, math.pi / 2])
        b0, b1 = np.array([0.15, 0.0, math.pi / 2]), np.array([0.0, 0.0, math.pi / 2])
        cases.append((bar, a0, a1, bar, b0, b1))
    hit = _check(cases)
    assert hit.sum() >= 20  # offsets with overlapping extents cross each other


def test_rotating_bars_and_obstacle_corners():
    bar = _bar(0.8, 0.04)
    tri = np.array([[0.0, 0.0], [0.5, 0.0], [0.0, 0.5]])  # a static part's corner at the origin
    cases = []
    for k in range(24):
        ang = k * math.pi / 12
        # a bar spinning by 0.15 rad next to another bar, and a bar sweeping past a corner
        cases.append((bar, np.array([0.0, 0.0, ang]), np.array([0.0, 0.0, ang + 0.15]),
                      bar, np.array([0.42, 0.05, math.pi / 2]), np.array([0.42, 0.05, math.pi / 2])))
        y = -0.45 + 0.04 * k
        cases.append((bar, np.array([-0.5, y, 0.3]), np.array([-0.35, y + 0.05, 0.45]),
                      tri, np.zeros(3), np.zeros(3)))
    _check(cases)


def test_random_pairs_never_miss_a_contact():
    rng = np.random.default_rng(3)
    cases = []
    for _ in range(150):
        fa, fb = random_polygon(rng), random_polygon(rng)
        a0 = np.r_[rng.uniform(-0.6, 0.6, 2), rng.uniform(-math.pi, math.pi)]
        b0 = np.r_[rng.uniform(-0.6, 0.6, 2), rng.uniform(-math.pi, math.pi)]
        va, vb = rng.uniform(-0.5, 1.5, 2)
        wa, wb = rng.uniform(-1.5, 1.5, 2)
        a1 = a0 + 0.1 * np.array([va * math.cos(a0[2]), va * math.sin(a0[2]), wa])
        b1 = b0 + 0.1 * np.array([vb * math.cos(b0[2]), vb * math.sin(b0[2]), wb])
        cases.append((fa, a0, a1, fb, b0, b1))
    hit = _check(cases)
    assert 0 < int(hit.sum()) < len(cases)
    # with a threshold (the guard's margin) too
    _check(cases, threshold=0.05)


def test_env_records_a_collision_between_control_instants():
    half = 0.1 / math.sqrt(2)
    sq = _square(half).tolist()
    robots = [{"start": [5.0, 5.0, 0.0], "goal": [9.0, 5.0], "footprint": sq},
              {"start": [5.3, 5.0, math.pi], "goal": [1.0, 5.0], "footprint": sq}]
    seen = {}
    for continuous in (False, True):
        from srl_mpc_tensordict.envs.scenarios import WorldConfig

        env = make_env("custom", robots=robots, world=WorldConfig(continuous_collisions=continuous))
        td = env.reset()
        base = env.base_env
        # drive head on at 1.5 m/s from standstill is limited by Δv; set the velocity directly
        base._vel[:] = torch.tensor([[1.5, 0.0], [1.5, 0.0]], dtype=torch.float64)
        base._state[0, 1, 0] = 5.0 + 0.15
        td.set(("agents", "action"), torch.tensor([[[1.5, 0.0], [1.5, 0.0]]]))
        out = env.step(td)["next"]
        seen[continuous] = bool(out.get(("agents", "collided")).any())
        # the end poses are apart: the centre gap went +0.15 -> -0.15 m
        x = base._state[0, :, 0]
        assert float(x[1] - x[0]) < 0
    assert seen == {False: False, True: True}


# Seed 100, manual_mpc, N = 25, episode 1, steps 68 -> 69, robots 13 and 15, under the end-of-step
# check and the shared-command guard (commit 8c77807): 0.013 and 0.034 m apart at the two
# instants, in contact in between (the end-of-step check recorded nothing).
REAL_FOOT_13 = np.array([[-0.10155133639369293, -0.16269033523641727],
 [ 0.07873642363023567, -0.17487536903921855],
 [ 0.18898300322337058, -0.0326533856645574 ],
 [ 0.14600734439221696,  0.12434900275521057],
 [-0.00285206805809945,  0.19176205258203402],
 [-0.0782480950185453 ,  0.17509441661187122],
 [-0.18124085657497874,  0.06271021456390335],
 [-0.1910042176916757 , -0.01726869788587947]])
REAL_FOOT_15 = np.array([[-0.3853945661818923 ,  0.10008745168141425],
 [-0.37509027418109936, -0.1336179473025838 ],
 [-0.2755408288771138 , -0.28744342269100787],
 [-0.04650346344169441, -0.39545403969935033],
 [ 0.19002655107902783, -0.3499091017844749 ],
 [ 0.3638933716445711 ,  0.1616418377146041 ],
 [-0.04083248799714497,  0.3960797616018412 ]])
REAL_POSES = np.array([[[ 6.177542353416514 ,  4.244418072841761 ,  2.5543963002882686],
  [ 5.605718523557488 ,  4.118798036144526 , -1.3397052245138354]],

 [[ 6.177542353416514 ,  4.244418072841761 ,  2.5543963002882686],
  [ 5.624568897259366 ,  4.03868410425269  , -1.4897052245138354]]])  # (instant, robot 13/15, x y θ)


def test_a_real_unrecorded_contact_between_two_steps():
    (a0, b0), (a1, b1) = REAL_POSES
    assert _world(REAL_FOOT_13, a0).distance(_world(REAL_FOOT_15, b0)) > 0.01
    assert _world(REAL_FOOT_13, a1).distance(_world(REAL_FOOT_15, b1)) > 0.03
    assert oracle_min_distance(REAL_FOOT_13, a0, a1, REAL_FOOT_15, b0, b1) == 0.0
    assert _check([(REAL_FOOT_13, a0, a1, REAL_FOOT_15, b0, b1)]).all()
