"""``WorldConfig.replicate``: the same worlds up to rounding, to count the outcomes rounding decides."""

from __future__ import annotations

import pytest
import torch

from srl_mpc_tensordict.envs import make_env
from srl_mpc_tensordict.envs.scenarios import WorldConfig


def _worlds(replicate: int, scenario="random_polygon"):
    env = make_env(scenario, n_robots=6, num_envs=3, seed=1000, world=WorldConfig(replicate=replicate))
    env.base_env.set_episodes([4, 5, 6])
    env.reset()
    base = env.base_env  # (the float64 state; the observations are float32)
    return base._state.clone(), base._goal.clone(), base._foot.clone()


@pytest.mark.parametrize("scenario", ["random_polygon", "circular"])
def test_a_replicate_moves_only_the_starts_and_only_at_the_scale_of_rounding(scenario):
    drawn, again = _worlds(0, scenario), _worlds(0, scenario)
    one, one_again, two = _worlds(1, scenario), _worlds(1, scenario), _worlds(2, scenario)
    for a, b in zip(drawn, again):
        assert torch.equal(a, b)
    # Goals, footprints and headings are the drawn ones; every start moved, by about 1e-9 m.
    for r in (one, two):
        assert torch.equal(r[1], drawn[1]) and torch.equal(r[2], drawn[2])
        assert torch.equal(r[0][..., 2], drawn[0][..., 2])
        shift = (r[0][..., :2] - drawn[0][..., :2]).norm(dim=-1)
        assert (shift > 0).all() and (shift < 1e-5).all()
    # A replicate is a fixed world: the same offsets every time, others for another replicate.
    assert torch.equal(one[0], one_again[0])
    assert not torch.equal(one[0], two[0])


@pytest.mark.parametrize("fields, match", [
    ({"replicate": -1}, "replicate=-1"),
    ({"replicate": 1.5}, "replicate=1.5"),
    ({"replicate": True}, "replicate=True"),
    ({"replicate_jitter_m": 0.0}, "replicate_jitter_m=0.0"),
    ({"replicate_jitter_m": 0.01}, "replicate_jitter_m=0.01"),
])
def test_bad_replicate_settings_are_refused(fields, match):
    with pytest.raises(ValueError, match=match):
        WorldConfig(**fields)


def test_the_evaluation_job_names_a_replicate_and_compare_pairs_it(tmp_path, capsys):
    from lightning_jobs.compare import main as compare
    from lightning_jobs.evaluate import main as evaluate
    from srl_mpc_tensordict.evaluation import evaluate as evaluate_fn

    base = ["--controllers", "orca", "--robots", "3", "--episodes", "2", "--gifs", "0",
            "--no-mlflow", "--threads", "1", "--seed", "100"]
    evaluate(base + ["--out", str(tmp_path / "r0")])
    rows = evaluate(base + ["--out", str(tmp_path / "r1"), "--replicate", "1"])
    assert [r["controller"] for r in rows] == ["orca_r1"]
    direct = evaluate_fn("orca", n_robots=3, episodes=2, seed=100, progress=False, replicate=1)
    assert rows[0]["path_mean"] == pytest.approx(direct.summary["path_mean"])
    plain = evaluate_fn("orca", n_robots=3, episodes=2, seed=100, progress=False)
    assert direct.summary["path_mean"] != plain.summary["path_mean"]  # the starts did move
    (res,) = compare([str(tmp_path / "r0"), str(tmp_path / "r1"), "--a", "orca", "--b", "orca_r1"])
    assert res["episodes"] == 2
    with pytest.raises(ValueError, match="replicate"):
        evaluate_fn("orca", n_robots=3, episodes=1, seed=100, progress=False, replicate=-2)
