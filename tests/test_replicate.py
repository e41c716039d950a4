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


def test_merged_draws_are_the_metrics_over_every_draws_episodes():
    """``merge_draws`` against the records themselves: counts over both draws' episodes, the
    mean arrival time over every arrived robot of both, and the first draw's name."""
    import numpy as np

    from srl_mpc_tensordict.evaluation import evaluate
    from srl_mpc_tensordict.training.artifacts import merge_draws

    draws = [evaluate("manual_mpc", n_robots=4, episodes=2, seed=1000, progress=False,
                      replicate=r) for r in (0, 1)]
    merged = merge_draws(draws)
    records = draws[0].episodes + draws[1].episodes
    assert merged.summary["episodes"] == 4 and merged.summary["draws"] == 2
    for outcome in ("success", "collision", "timeout"):
        expected = 100.0 * sum(r["outcome"] == outcome for r in records) / 4
        assert merged.summary[outcome] == pytest.approx(expected)
    times = np.concatenate([r["times_s"] for r in records])
    assert merged.summary["time_mean"] == pytest.approx(float(times.mean()))
    assert merged.summary["controller"] == draws[0].summary["controller"]
    assert merge_draws(draws[:1]) is draws[0]


def test_validation_rolls_each_cell_out_once_per_draw(monkeypatch):
    """``TrainConfig.val_draws`` R: every validation cell is evaluated R times, draw r with
    ``replicate=r``, and each cell comes back as one result of R × episodes records."""
    from types import SimpleNamespace

    from srl_mpc_tensordict.evaluation.runner import EvalResult
    from srl_mpc_tensordict.training import artifacts
    from srl_mpc_tensordict.training.config import TrainConfig

    calls = []

    def fake_evaluate(controller, scenario, n_robots, episodes, seed, replicate=0, **kw):
        calls.append((scenario, n_robots, episodes, seed, replicate))
        records = [{"outcome": "success" if replicate == 0 else "timeout", "times_s": [1.0],
                    "paths_m": [1.0], "active_frames": 1, "speed_sum": 1.0,
                    "speed_sq_sum": 1.0, "cause": "success" if replicate == 0 else "stuck_in_open"}
                   for _ in range(episodes)]
        summary = artifacts.summarize(records, "srl_mpc", scenario, n_robots, seed, [0.1])
        return EvalResult(summary, records)

    monkeypatch.setattr(artifacts, "evaluate", fake_evaluate)
    monkeypatch.setattr(artifacts, "deploy_controller", lambda module: None)
    cfg = TrainConfig(val_cells="random_polygon:40:3,traffic:15:2", val_draws=2, val_seed=1000)
    module = SimpleNamespace(cfg=cfg, networks=torch.nn.Linear(1, 1))
    out = artifacts.validate(module)
    assert calls == [("random_polygon", 40, 3, 1000, 0), ("random_polygon", 40, 3, 1000, 1),
                     ("traffic", 15, 2, 1000, 0), ("traffic", 15, 2, 1000, 1)]
    assert [r.summary["episodes"] for r in out] == [6, 4]
    assert [r.summary["success"] for r in out] == [50.0, 50.0]
    assert artifacts.pooled_summary(out)["success"] == 50.0
    with pytest.raises(ValueError, match="val_draws=0"):
        TrainConfig(val_draws=0)
