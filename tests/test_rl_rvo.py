"""RL-RVO's neighbour features against a direct scalar computation of the reference's formulas,
sampled collision times and the cone's tangency."""

import math

import numpy as np
import pytest
import torch

from srl_mpc_tensordict.modules.baselines import rl_rvo


def _wrap(a):
    return a - 2 * math.pi if a > math.pi else (a + 2 * math.pi if a < -math.pi else a)


def _ttc(rx, ry, vx, vy, r):
    a, b, c = vx * vx + vy * vy, 2 * rx * vx + 2 * ry * vy, rx * rx + ry * ry - r * r
    if c <= 0:
        return 0.0
    disc = b * b - 4 * a * c
    if disc <= 0:
        return math.inf
    ts = [t for t in ((-b + math.sqrt(disc)) / (2 * a), (-b - math.sqrt(disc)) / (2 * a)) if t >= 0]
    return min(ts) if ts else math.inf


def _features_one(e, n, act, thr=5.0):
    """One neighbour, scalar by scalar, as the reference's config_vo_circle2 (env_train)."""
    x, y, vx, vy, r = e
    mx, my, mvx, mvy, mr = n
    mode = "vo" if mvx == 0 and mvy == 0 else "rvo"
    d = math.hypot(x - mx, y - my)
    real = d
    d = max(r + mr, d)
    ang = math.atan2(my - y, mx - x)
    half = math.asin((r + mr) / d)
    left, right = _wrap(ang + half), _wrap(ang - half)
    if mode == "vo":
        apex, rvx, rvy = (mvx, mvy), act[0] - mvx, act[1] - mvy
    else:
        apex, rvx, rvy = ((vx + mvx) / 2, (vy + mvy) / 2), 2 * act[0] - mvx - vx, 2 * act[1] - mvy - vy
    rel = (act[0] - apex[0], act[1] - apex[1])
    cl = math.cos(left) * rel[1] - math.sin(left) * rel[0]
    cr = math.cos(right) * rel[1] - math.sin(right) * rel[0]
    t = math.inf
    if cl <= 0 and cr >= 0:
        t = _ttc(x - mx, y - my, rvx, rvy, r + mr)
        if not t < thr:
            t = math.inf
    return [apex[0], apex[1], math.cos(left), math.sin(left), math.cos(right), math.sin(right),
            real - mr, 1 / (t + 0.2)]


def _scene(seed=0, b=6, h=7):
    g = np.random.default_rng(seed)
    ego = np.concatenate([g.uniform(0, 10, (b, 2)), g.uniform(-1, 1, (b, 2)),
                          g.uniform(0.1, 0.4, (b, 1))], -1)
    nb = np.concatenate([g.uniform(0, 10, (b, h, 2)), g.uniform(-1, 1, (b, h, 2)),
                         g.uniform(0.1, 0.4, (b, h, 1))], -1)
    nb[:, :2, 2:4] = 0.0  # two static neighbours per robot (VO apex)
    nb[:, 2, :2] = ego[:, :2] + 0.2  # one overlapping neighbour (a collision)
    # aim the action at the first moving neighbour, so some cones hold it
    act = (nb[:, 3, :2] - ego[:, :2]) / np.linalg.norm(nb[:, 3, :2] - ego[:, :2], axis=-1,
                                                        keepdims=True)
    return ego, nb, act


def test_features_match_the_reference_formulas_neighbour_by_neighbour():
    ego, nb, act = _scene()
    out = rl_rvo.rvo_features(torch.tensor(ego), torch.tensor(nb), torch.tensor(act))
    assert out["features"].shape == (6, 7, 8)
    inside = 0
    for i in range(6):
        for j in range(7):
            want = _features_one(ego[i], nb[i, j], act[i])
            assert out["features"][i, j].tolist() == pytest.approx(want, abs=1e-9), (i, j)
            inside += bool(out["in_cone"][i, j])
    assert inside >= 3  # the test does reach the time-to-collision branch
    assert out["collision"][:, 2].all() and (out["distance"][:, 2] < 0.4).all()
    # The observation's default action is 0, as in the reference's config_vo_observe.
    zero = rl_rvo.rvo_features(torch.tensor(ego), torch.tensor(nb))["features"]
    assert zero[0, 4].tolist() == pytest.approx(_features_one(ego[0], nb[0, 4], (0.0, 0.0)))


def test_time_to_collision_equals_the_first_sampled_contact():
    g = np.random.default_rng(1)
    for _ in range(50):
        rel_p, rel_v, rad = g.uniform(-3, 3, 2), g.uniform(-2, 2, 2), g.uniform(0.2, 0.8)
        t = rl_rvo.time_to_collision(torch.tensor(rel_p), torch.tensor(rel_v),
                                     torch.tensor(rad)).item()
        ts = np.linspace(0, 20, 200001)
        hit = np.linalg.norm(rel_p + ts[:, None] * rel_v, axis=-1) <= rad
        if np.linalg.norm(rel_p) <= rad:
            assert t == 0.0
        elif hit.any():
            assert t == pytest.approx(ts[hit.argmax()], abs=2e-4)
        else:
            assert t > 20  # never within 20 s (∞, or a contact later than the sampled window)


def test_cone_edges_are_tangent_to_the_combined_disc():
    ego, nb, _ = _scene(seed=2)
    f = rl_rvo.rvo_features(torch.tensor(ego), torch.tensor(nb))["features"].numpy()
    for i in range(6):
        for j in range(7):
            d = nb[i, j, :2] - ego[i, :2]
            rr = ego[i, 4] + nb[i, j, 4]
            if np.linalg.norm(d) <= rr:
                continue  # overlapping: the cone is a half-plane
            for c, s in (f[i, j, 2:4], f[i, j, 4:6]):
                # distance from the neighbour's centre to the edge's line through the robot
                assert abs(c * d[1] - s * d[0]) == pytest.approx(rr, abs=1e-9)


def test_most_urgent_keeps_the_reference_order_and_pads():
    ego, nb, act = _scene(seed=3)
    out = rl_rvo.rvo_features(torch.tensor(ego), torch.tensor(nb), torch.tensor(act))
    mask = torch.ones(6, 7, dtype=torch.bool)
    mask[:, -1] = False
    kept, m = rl_rvo.most_urgent(out["features"], mask, keep=5)
    for i in range(6):
        rows = [out["features"][i, j].tolist() for j in range(6)]
        rows.sort(key=lambda x: (-x[7], x[6]))
        assert torch.allclose(kept[i], torch.tensor(rows[:5], dtype=kept.dtype))
    assert m.all()
    kept, m = rl_rvo.most_urgent(out["features"][:, :2], mask[:, :2], keep=5)
    assert kept.shape == (6, 5, 8) and m.sum(-1).tolist() == [2] * 6
    assert (kept[:, 2:] == 0).all()


def test_encoder_batched_and_packed_equals_one_robot_at_a_time():
    """The packed batch against a direct per-robot GRU run over its valid neighbours only
    (any padding beyond them must not change the encoding)."""
    from srl_mpc_tensordict.modules.baselines.rl_rvo import RVOActorCritic, RVOEncoder

    torch.manual_seed(0)
    enc = RVOEncoder(hidden=16).double()
    own = torch.randn(2, 3, 6, dtype=torch.float64)
    feats = torch.randn(2, 3, 5, 8, dtype=torch.float64)
    counts = torch.tensor([[5, 2, 0], [1, 3, 4]])
    mask = torch.arange(5) < counts[..., None]
    out = enc(own, torch.where(mask[..., None], feats, torch.full_like(feats, 7.0)), mask)
    for b in range(2):
        for i in range(3):
            c = int(counts[b, i])
            seq = feats[b, i, :c] if c else torch.zeros(1, 8, dtype=torch.float64)
            _, h = enc.gru(seq[None])  # the reference: one zero row for no neighbour
            summary = h.sum(0)[0]
            expected = enc.norm(torch.cat([own[b, i], summary]))
            assert torch.allclose(out[b, i], expected, atol=1e-12)
    net = RVOActorCritic(hidden=16).double()
    mean, std, value = net(own, feats, mask)
    assert mean.shape == (2, 3, 2) and value.shape == (2, 3, 1)
    assert (mean.abs() <= 1).all() and torch.allclose(std, torch.full_like(std, math.exp(-1.0)))


def test_omni_command_is_the_references_increment_rule():
    from srl_mpc_tensordict.modules.baselines.rl_rvo import omni_command

    v = torch.tensor([[0.2, 0.0], [1.2, -1.4]])
    a = torch.tensor([[1.0, 0.4], [1.0, -1.0]])
    assert torch.allclose(omni_command(v, a), torch.tensor([[0.7, 0.2], [1.5, -1.5]]))
    assert torch.allclose(omni_command(v, a, training=False), torch.tensor([[1.2, 0.4], [1.5, -1.5]]))


def test_urgent_last_is_the_references_sort_and_keep():
    """The reference's ``config_vo_inf``: ``sort(reverse=True, key=(-urgency, distance))``, then
    the last ``neighbors_num`` (most urgent last), against most_urgent + urgent_last."""
    ego, nb, act = _scene(seed=4)
    out = rl_rvo.rvo_features(torch.tensor(ego), torch.tensor(nb), torch.tensor(act))
    counts = [7, 6, 5, 3, 1, 0]
    mask = torch.arange(7) < torch.tensor(counts)[:, None]
    kept, m = rl_rvo.most_urgent(out["features"], mask, keep=5)
    ordered = rl_rvo.urgent_last(kept, m)
    for i, c in enumerate(counts):
        rows = [out["features"][i, j].tolist() for j in range(c)]
        rows.sort(reverse=True, key=lambda x: (-x[-1], x[-2]))
        want = rows[-5:] if len(rows) > 5 else rows
        if want:
            assert torch.allclose(ordered[i, :len(want)], torch.tensor(want, dtype=ordered.dtype))
        assert int(m[i].sum()) == len(want)
        assert (ordered[i, len(want):] == 0).all()  # padding stays at the end


def test_radius_inflation_widens_the_cones_and_is_read_as_the_own_radius():
    """``radius_exp_m`` against the scalar formulas with the ego radius grown by it (the
    reference's ``radius_collision``), neighbours keeping theirs; rounding to 2 decimals."""
    from srl_mpc_tensordict.modules.baselines.heading import HolonomicBaseline, circumradius
    from srl_mpc_tensordict.envs import make_env

    env = make_env("random_polygon", n_robots=6, num_envs=1, seed=11)
    scene, _ = HolonomicBaseline().scene(env.reset())
    scene.vel[0] = np.random.default_rng(0).uniform(-0.5, 0.5, (6, 2))
    plain = rl_rvo.rvo_inputs(scene, None, keep=5)
    grown = rl_rvo.rvo_inputs(scene, None, keep=5, radius_exp_m=0.2)
    rounded = rl_rvo.rvo_inputs(scene, None, keep=5, radius_exp_m=0.2, decimals=2)
    r = circumradius(scene.footprint)[0]
    assert torch.allclose(grown["own"][0, :, 5], torch.tensor(r + 0.2))
    assert torch.allclose(plain["own"][0, :, 5], torch.tensor(r))
    ego = grown["ego"][0].numpy()
    for i in range(6):
        nbs = grown["neighbors"][0, i][grown["neighbor_mask"][0, i]].numpy()
        rows = sorted((_features_one(ego[i], n, ego[i, 2:4]) for n in nbs),
                      key=lambda x: (-x[7], x[6]))[:5]
        assert torch.allclose(grown["features"][0, i, :len(rows)],
                              torch.tensor(rows, dtype=torch.float64), atol=1e-12)
    assert torch.equal(rounded["features"], grown["features"].round(decimals=2))
    assert torch.equal(rounded["own"], grown["own"].round(decimals=2))
    with pytest.raises(ValueError, match="order='newest' is not allowed"):
        rl_rvo.RLRVOController(order="newest")
    with pytest.raises(ValueError, match="radius_exp_m=-0.1"):
        rl_rvo.RLRVOController(radius_exp_m=-0.1)


def _write_reference_like(path, net):
    """A file as the reference writes it: ``torch.save`` of its own ``rnn_ac`` module (classes
    of a package we do not have), with the parameter names of its ``policy_rnn_ac.py``."""
    import sys
    import types

    from torch import nn

    mod = types.ModuleType("project.policy.policy_rnn_ac")
    names = ("rnn_ac", "rnn_Reader", "GaussianActor", "Critic")
    for n in names:
        setattr(mod, n, type(n, (nn.Module,), {"__module__": mod.__name__}))
    parents = {n: types.ModuleType(n) for n in ("project", "project.policy")}
    added = {**parents, mod.__name__: mod}
    sys.modules.update(added)
    try:
        reader = mod.rnn_Reader()
        reader.rnn_net, reader.ln = net.encoder.gru, net.encoder.norm
        pi = mod.GaussianActor()
        pi.rnn_reader = reader
        pi.net_out = nn.Sequential(*net.actor, nn.Tanh())
        pi.log_std = net.log_std
        v = mod.Critic()
        v.v_net, v.rnn_reader = net.critic, reader
        ac = mod.rnn_ac()
        ac.pi, ac.v = pi, v
        torch.save(ac, path)
    finally:
        for n in added:
            del sys.modules[n]


def test_reference_file_converts_without_its_package_and_code_in_it_is_refused(tmp_path):
    import pickle

    torch.manual_seed(3)
    net = rl_rvo.RVOActorCritic()
    _write_reference_like(tmp_path / "pre_train.pt", net)
    state = rl_rvo.reference_state_dict(tmp_path / "pre_train.pt")
    assert state.keys() == net.state_dict().keys()
    assert all(torch.equal(state[k], v) for k, v in net.state_dict().items())

    class Evil:
        def __reduce__(self):
            import os
            return (os.system, ("true",))

    torch.save({"x": Evil()}, tmp_path / "evil.pt")
    with pytest.raises(pickle.UnpicklingError, match="is not allowed in a policy file"):
        rl_rvo.reference_state_dict(tmp_path / "evil.pt")


def test_import_job_writes_a_policy_file_the_reference_controller_loads(tmp_path, repo_root):
    """The import job's file, loaded by make_controller('rl_rvo_reference'), gives the
    reference's test-time conventions unless overridden, and its actions are those of an
    RLRVOController built by hand with the same weights and options."""
    import importlib.util

    from srl_mpc_tensordict import keys as K
    from srl_mpc_tensordict.controllers import make_controller
    from srl_mpc_tensordict.envs import make_env

    torch.manual_seed(5)
    net = rl_rvo.RVOActorCritic()
    _write_reference_like(tmp_path / "pre_train.pt", net)
    spec = importlib.util.spec_from_file_location(
        "import_rl_rvo_reference", repo_root / "lightning_jobs" / "import_rl_rvo_reference.py")
    job = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(job)
    out = job.main(["--source", str(tmp_path / "pre_train.pt"), "--out", str(tmp_path / "r.pt")])
    ctrl = make_controller("rl_rvo_reference", checkpoint=str(out))
    m = ctrl.stages()[0][1]
    assert (m.radius_exp_m, m.order, m.decimals, m.pref_speed_mps, m.slow_radius_m,
            m.sensing_range_m) == (0.2, "urgent_last", 2, 1.5, 0.0, 3.0)
    assert make_controller("rl_rvo_reference", checkpoint=str(out), order="urgent_first"
                           ).stages()[0][1].order == "urgent_first"
    by_hand = rl_rvo.RLRVOController(network=net.eval(), **rl_rvo.REFERENCE_OPTIONS,
                                     sensing_range_m=3.0)
    td = make_env("random_polygon", n_robots=5, num_envs=2, seed=1000).reset()
    with torch.no_grad():
        assert torch.equal(ctrl(td.clone()).get(K.ACTION), by_hand(td.clone()).get(K.ACTION))
    with pytest.raises(FileNotFoundError, match="download it from"):
        job.main(["--source", str(tmp_path / "missing.pt")])
