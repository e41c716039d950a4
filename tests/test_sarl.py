"""SARL's parts against independent oracles: CrowdNav's formulas element by element, a Python
loop over the actions, and the geometry of the goal frame."""

import math

import pytest
import torch

from srl_mpc_tensordict.modules.baselines import sarl


def _world(seed=0, batch=(3, 4), h=5):
    g = torch.Generator().manual_seed(seed)
    ego = torch.rand(*batch, 9, generator=g, dtype=torch.float64) * 8
    ego[..., 2:4] = torch.rand(*batch, 2, generator=g, dtype=torch.float64) * 2 - 1
    ego[..., 4] = 0.1 + 0.3 * torch.rand(batch, generator=g, dtype=torch.float64)
    ego[..., 7] = 1.0
    ego[..., 8] = torch.rand(batch, generator=g, dtype=torch.float64) * 6 - 3
    nb = torch.rand(*batch, h, 5, generator=g, dtype=torch.float64) * 8
    nb[..., 2:4] = torch.rand(*batch, h, 2, generator=g, dtype=torch.float64) * 2 - 1
    nb[..., 4] = 0.1 + 0.3 * torch.rand(*batch, h, generator=g, dtype=torch.float64)
    return ego, nb


def _rotate_one(e, n):
    """CrowdNav's cadrl.rotate for one (ego, neighbour) pair, scalar by scalar (holonomic)."""
    px, py, vx, vy, r, gx, gy, v_pref, _ = e
    qx, qy, wx, wy, rj = n
    rot = math.atan2(gy - py, gx - px)
    c, s = math.cos(rot), math.sin(rot)
    return [math.hypot(gx - px, gy - py), v_pref, 0.0, r, vx * c + vy * s, vy * c - vx * s,
            (qx - px) * c + (qy - py) * s, (qy - py) * c - (qx - px) * s,
            wx * c + wy * s, wy * c - wx * s, rj, math.hypot(px - qx, py - qy), r + rj]


def test_rotate_matches_crowdnav_formulas_element_by_element():
    ego, nb = _world()
    rows = sarl.rotate(ego, nb)
    assert rows.shape == (3, 4, 5, 13)
    for i in range(3):
        for j in range(4):
            for k in range(5):
                want = _rotate_one(ego[i, j].tolist(), nb[i, j, k].tolist())
                assert rows[i, j, k].tolist() == pytest.approx(want, abs=1e-12)


def test_rotated_rows_do_not_depend_on_the_world_frame():
    ego, nb = _world(seed=1)
    phi, shift = 0.7, torch.tensor([3.0, -2.0], dtype=torch.float64)
    rot = torch.tensor([[math.cos(phi), -math.sin(phi)], [math.sin(phi), math.cos(phi)]],
                       dtype=torch.float64)

    def move(x, cols, pos=True):
        out = x.clone()
        out[..., cols] = x[..., cols] @ rot.T + (shift if pos else 0)
        return out

    ego2 = move(move(move(ego, [0, 1]), [5, 6]), [2, 3], pos=False)
    nb2 = move(move(nb, [0, 1]), [2, 3], pos=False)
    assert torch.allclose(sarl.rotate(ego2, nb2), sarl.rotate(ego, nb), atol=1e-10)
    # In the goal frame the goal lies on +x': a robot moving straight at it has vy' = 0.
    e = torch.tensor([1.0, 1.0, 0.6, 0.8, 0.2, 4.0, 5.0, 1.0, 0.0], dtype=torch.float64)
    row = sarl.rotate(e, torch.zeros(1, 5, dtype=torch.float64))[0]
    assert row[0].item() == pytest.approx(5.0) and row[4].item() == pytest.approx(1.0)
    assert row[5].item() == pytest.approx(0.0, abs=1e-12)


def test_action_space_is_stop_plus_five_exponential_speeds_by_sixteen_headings():
    a = sarl.action_space(1.0, torch.float64)
    assert a.shape == (sarl.N_ACTIONS, 2) == (81, 2)
    assert a[0].tolist() == [0.0, 0.0]
    speeds = [(math.exp((i + 1) / 5) - 1) / (math.e - 1) for i in range(5)]
    for h in range(16):
        for i in range(5):
            v = a[1 + 5 * h + i]
            assert v.norm().item() == pytest.approx(speeds[i])
            assert math.atan2(v[1].item(), v[0].item()) % (2 * math.pi) == pytest.approx(
                h * 2 * math.pi / 16, abs=1e-9)
    assert speeds[-1] == pytest.approx(1.0)


def test_lookahead_equals_a_loop_over_actions():
    torch.manual_seed(0)
    net = sarl.SARLValueNetwork().double()
    ego, nb = _world(seed=2, batch=(2, 3), h=4)
    mask = torch.tensor([[[True, True, False, True]] * 3, [[True, False, False, False]] * 3])
    actions = sarl.action_space(1.0, torch.float64)
    got = sarl.lookahead(net, ego, nb, mask, actions, dt=0.1, gamma=0.9)
    assert got.shape == (2, 3, 81)
    for k, a in enumerate(actions):
        e = ego.clone()
        e[..., 0:2] += a * 0.1
        e[..., 2:4] = a
        n = nb.clone()
        n[..., 0:2] += n[..., 2:4] * 0.1
        want = (sarl.reward(e, n, mask, 0.1)
                + 0.9 ** (0.1 * e[..., 7]) * net(sarl.rotate(e, n), mask).squeeze(-1))
        assert torch.allclose(got[..., k], want, atol=1e-12), k


def test_padding_does_not_change_the_value_and_an_empty_scene_still_evaluates():
    torch.manual_seed(1)
    net = sarl.SARLValueNetwork().double()
    ego, nb = _world(seed=3, batch=(2,), h=3)
    rows = sarl.rotate(ego, nb)
    padded = torch.cat([rows, torch.randn(2, 4, 13, dtype=torch.float64)], -2)
    mask = torch.tensor([[True] * 3 + [False] * 4] * 2)
    assert torch.allclose(net(rows), net(padded, mask), atol=1e-12)
    values = sarl.lookahead(net, ego, nb[..., :0, :], None, sarl.action_space(1.0, torch.float64))
    assert values.shape == (2, 81) and torch.isfinite(values).all()
    # The layer sizes of SPEC §11 (CrowdNav's sarl.config).
    dims = [m.out_features for m in net.modules() if isinstance(m, torch.nn.Linear)]
    assert dims == [150, 100, 100, 50, 100, 100, 1, 150, 100, 100, 1]


def test_reward_collision_goal_and_discomfort():
    e = torch.tensor([0.0, 0.0, 0.0, 0.0, 0.2, 5.0, 0.0, 1.0, 0.0], dtype=torch.float64)

    def nb_at(x):
        return torch.tensor([[x, 0.0, 0.0, 0.0, 0.2]], dtype=torch.float64)

    assert sarl.reward(e, nb_at(0.3), None, 0.1).item() == -0.25  # gap −0.1: collision
    assert sarl.reward(e, nb_at(0.5), None, 0.1).item() == pytest.approx((0.1 - 0.2) * 0.5 * 0.1)
    assert sarl.reward(e, nb_at(3.0), None, 0.1).item() == 0.0
    at_goal = e.clone()
    at_goal[5] = 0.1
    assert sarl.reward(at_goal, nb_at(3.0), None, 0.1).item() == 1.0
    # A masked neighbour is ignored.
    assert sarl.reward(e, nb_at(0.3), torch.tensor([False]), 0.1).item() == 0.0


def _env_td(n=6, seed=0):
    from srl_mpc_tensordict.envs import make_env

    env = make_env("random_polygon", n_robots=n, num_envs=1, seed=seed)
    return env, env.reset()


def test_neighbours_are_the_sensed_robots_and_the_obstacle_parts_nearest_first():
    import numpy as np

    from srl_mpc_tensordict.modules.baselines.heading import circumradius

    _, td = _env_td(n=8, seed=3)
    scene, _ = sarl.SARLPolicy().scene(td)
    ego, nb, mask = sarl.scene_states(scene, 3.0, None)
    r, pos, obs = circumradius(scene.footprint)[0], scene.pos[0], scene.obstacles[0]
    centres = (obs.min(-2) + obs.max(-2)) / 2
    for i in range(8):
        # Oracle: a loop over the other robots with the sensing rule of SPEC §9, plus every
        # obstacle part (a known map).
        want = [tuple(np.round(pos[j], 9)) for j in range(8)
                if j != i and np.linalg.norm(pos[j] - pos[i]) - r[j] <= 3.0]
        want += [tuple(np.round(c, 9)) for c in centres]
        real = nb[0, i][mask[0, i]]
        assert sorted(tuple(np.round(x, 9)) for x in real[:, :2].numpy()) == sorted(want)
        gaps = np.hypot(*(real[:, :2].numpy() - pos[i]).T) - r[i] - real[:, 4].numpy()
        assert (np.diff(gaps) >= -1e-12).all()  # nearest first
    assert torch.equal(ego[0, :, :2], torch.from_numpy(pos))


def test_a_robot_outside_the_sensing_range_does_not_change_the_action():
    import numpy as np

    torch.manual_seed(0)
    policy = sarl.SARLPolicy(sensing_range_m=3.0)
    _, td = _env_td(n=6, seed=5)
    scene, _ = policy.scene(td)
    far = [j for j in range(1, 6) if np.linalg.norm(scene.pos[0, j] - scene.pos[0, 0])
           - np.linalg.norm(scene.footprint[0, j], axis=-1).max() > 3.5]
    assert far, "the world must have a robot beyond robot 0's sensing range"
    policy.plan(scene)
    before = policy.last_values[0, 0].clone()
    scene.pos[0, far[0]] += np.array([0.3, -0.2])  # still outside the range
    scene.vel[0, far[0]] = [0.7, 0.1]
    policy.plan(scene)
    assert torch.equal(policy.last_values[0, 0], before)


def test_parked_robots_are_not_looked_ahead_for_and_the_others_keep_their_values():
    torch.manual_seed(0)
    policy = sarl.SARLPolicy()
    _, td = _env_td(n=6, seed=2)
    scene, _ = policy.scene(td)
    scene.static[0, [1, 4]] = True  # parked: their velocity and preferred velocity are 0
    scene.vel[0, [1, 4]] = 0.0
    policy.plan(scene)
    # Oracle: the lookahead of every robot, parked ones included, in one call.
    ego, nb, mask = sarl.scene_states(scene, policy.sensing_range_m, policy.max_neighbors)
    with torch.no_grad():
        full = sarl.lookahead(policy.network, ego.float(), nb.float(), mask, policy.actions,
                              policy.limits.dt_s, policy.gamma)
    drive = [0, 2, 3, 5]
    torch.testing.assert_close(policy.last_values[0, drive], full[0, drive], rtol=1e-5,
                               atol=1e-5)
    assert torch.equal(policy.last_index[0, drive], full[0, drive].argmax(-1))
    assert torch.equal(policy.last_values[0, [1, 4]], torch.zeros(2, sarl.N_ACTIONS))
    assert (policy.last_index[0, [1, 4]] == 0).all()  # stop


def test_policy_writes_bounded_actions_and_epsilon_greedy_is_seeded():
    _, td = _env_td(n=5, seed=1)
    greedy = sarl.SARLPolicy()
    out = greedy(td.clone())
    act = out.get(("agents", "action"))
    assert act.shape == (1, 5, 2) and torch.isfinite(act).all()
    assert (act[..., 0] >= 0).all() and (act[..., 0] <= greedy.limits.v_max_mps + 1e-9).all()
    assert torch.equal(greedy.last_index, greedy.last_values.argmax(-1))
    a = sarl.SARLPolicy(network=greedy.network, epsilon=1.0, seed=7)
    b = sarl.SARLPolicy(network=greedy.network, epsilon=1.0, seed=7)
    a(td.clone()), b(td.clone())
    assert torch.equal(a.last_index, b.last_index)
    with pytest.raises(ValueError, match="epsilon=1.5"):
        sarl.SARLPolicy(epsilon=1.5)


def test_epsilon_greedy_is_torchrls_and_leaves_the_global_generator_alone():
    """TorchRL's QValueModule picks the greedy action and EGreedyModule explores with
    probability ε, drawn from the policy's own seeded generator, not torch's global one."""
    from torchrl.modules import EGreedyModule, QValueModule

    _, td = _env_td(n=6, seed=4)
    greedy = sarl.SARLPolicy(network=sarl.SARLValueNetwork())
    assert isinstance(greedy._greedy, QValueModule) and isinstance(greedy._explore, EGreedyModule)
    greedy(td.clone())
    policy = sarl.SARLPolicy(network=greedy.network, epsilon=0.3, seed=2)
    state = torch.random.get_rng_state()
    changed = []
    for _ in range(40):
        policy(td.clone())
        changed.append((policy.last_index != greedy.last_index).float().mean())
    assert torch.equal(torch.random.get_rng_state(), state)
    # a random action equals the greedy one 1/81 of the time: P(changed) = 0.3 · 80/81
    assert abs(float(torch.stack(changed).mean()) - 0.3 * 80 / 81) < 0.06


def _transitions(b=8, h=4, seed=0):
    from tensordict import TensorDict

    g = torch.Generator().manual_seed(seed)
    td = TensorDict({
        "rows": torch.randn(b, h, 13, generator=g), "mask": torch.rand(b, h, generator=g) > 0.3,
        "next": TensorDict({
            "rows": torch.randn(b, h, 13, generator=g),
            "mask": torch.rand(b, h, generator=g) > 0.3,
            "reward": torch.randn(b, 1, generator=g),
            "done": torch.zeros(b, 1, dtype=torch.bool),
            "terminated": torch.zeros(b, 1, dtype=torch.bool)}, [b])}, [b])
    td["mask"][:, 0] = True
    td["next", "mask"][:, 0] = True
    td["next", "terminated"][::3] = True
    td["next", "done"][::3] = True
    return td


def test_td_targets_are_reward_plus_discounted_target_value_and_zero_after_the_end():
    from torchrl.objectives import HardUpdate

    torch.manual_seed(0)
    net = sarl.SARLValueNetwork()
    loss = sarl.SARLValueLoss(net, gamma=0.9, dt=0.1, v_pref=1.0)
    td = _transitions()
    # Move the online weights away from the target copy: the target must use the copy.
    target_net = sarl.SARLValueNetwork()
    target_net.load_state_dict(net.state_dict())
    with torch.no_grad():
        for p in loss.value_network_params.values(True, True):
            p.add_(0.3)
    nxt = td["next"]
    with torch.no_grad():
        v_next = target_net(nxt["rows"], nxt["mask"])
    want = nxt["reward"] + 0.9 ** 0.1 * (~nxt["terminated"]).float() * v_next
    got = loss._value_estimator.value_estimate(
        td.clone(False), target_params=loss.target_value_network_params)
    assert torch.allclose(got, want, atol=1e-6)
    out = loss(td)
    with torch.no_grad(), loss.value_network_params.to_module(loss.value_network):
        v = loss.value_network(td.select("rows", "mask").clone())["state_value"]
    assert out["loss_value"].item() == pytest.approx(((v - want) ** 2).mean().item(), rel=1e-5)
    # HardUpdate copies the online weights into the target.
    HardUpdate(loss, value_network_update_interval=1).step()
    for a, b in zip(loss.value_network_params.values(True, True),
                    loss.target_value_network_params.values(True, True)):
        assert torch.equal(a.data, b.data)


def test_value_regression_fits_a_fixed_batch():
    torch.manual_seed(0)
    loss = sarl.SARLValueLoss(sarl.SARLValueNetwork())
    td = _transitions(b=32)
    opt = torch.optim.SGD(loss.parameters(), lr=0.01, momentum=0.9)
    first = None
    for _ in range(200):
        out = loss(td)
        opt.zero_grad()
        out["loss_value"].backward()
        opt.step()
        first = first if first is not None else out["loss_value"].item()
    assert out["loss_value"].item() < 0.1 * first


def test_no_grad_path_equals_the_autograd_forward():
    """The lookahead's chunked, refactored inference path (split attention layer, mlp2's last
    layer after the pooling) gives the plain forward's values, padding and all-padding states
    included."""
    torch.manual_seed(0)
    net = sarl.SARLValueNetwork().double()
    rows = torch.randn(7, 81, 5, 13, dtype=torch.float64)
    mask = torch.rand(7, 81, 5) > 0.4
    mask[0] = False  # no real neighbour at all
    mask[1, :, 0] = True
    old = sarl.SARLValueNetwork._CHUNK_ROWS
    try:
        sarl.SARLValueNetwork._CHUNK_ROWS = 37 * 5  # chunks that split the states unevenly
        with torch.no_grad():
            fast = net(rows, mask)
    finally:
        sarl.SARLValueNetwork._CHUNK_ROWS = old
    with torch.enable_grad():
        plain = net(rows, mask)
    assert plain.requires_grad and not fast.requires_grad
    assert fast.shape == plain.shape == (7, 81, 1)
    assert torch.allclose(fast, plain.detach(), atol=1e-12, rtol=1e-12)
