"""Paired comparison of two controllers (``evaluation/paired.py``, ``lightning_jobs/compare.py``)."""

from __future__ import annotations

import csv
import math

import pytest

from srl_mpc_tensordict.evaluation.paired import paired_markdown, paired_success


def _rows(controller, outcomes, robots=20, seed=9000, scenario="traffic"):
    return [{"controller": controller, "scenario": scenario, "robots": robots, "seed": seed,
             "episode": e, "outcome": o} for e, o in enumerate(outcomes)]


def _mcnemar(only_a: int, only_b: int) -> float:
    """Exact two-sided McNemar p-value from its definition: twice the smaller binomial tail of
    the discordant split at ½, capped at 1."""
    n, k = only_a + only_b, min(only_a, only_b)
    return min(1.0, 2 * sum(math.comb(n, i) for i in range(k + 1)) / 2 ** n)


def test_paired_counts_and_p_value_follow_mcnemars_definition():
    # 20 episodes: 12 both solve, A alone solves 1 (episode 12), B alone 6 (13-18), neither 1.
    a = ["success"] * 13 + ["timeout"] * 7
    b = ["success"] * 12 + ["collision"] + ["success"] * 6 + ["timeout"]
    (res,) = paired_success(_rows("a", a) + _rows("b", b), "a", "b")
    assert (res["only_a"], res["only_b"], res["episodes"]) == (1, 6, 20)
    assert (res["success_a"], res["success_b"]) == (65.0, 90.0)
    assert res["p"] == pytest.approx(_mcnemar(1, 6)) and res["p"] == pytest.approx(0.125)
    # The same success rates with no discordant episode are no evidence at all.
    (same,) = paired_success(_rows("a", a) + _rows("b", a), "a", "b")
    assert (same["only_a"], same["only_b"], same["p"]) == (0, 0, 1.0)
    # Order of the episodes and other controllers in the rows do not matter.
    mixed = _rows("c", b) + _rows("b", b)[::-1] + _rows("a", a)
    assert paired_success(mixed, "a", "b") == [res]
    assert "| traffic, N = 20, seed 9000 | 20 | 65 | 90 | 1 | 6 | 0.125 |" in paired_markdown(
        [res], "a", "b")


def test_cells_are_paired_separately_and_unpaired_episodes_are_refused():
    rows = (_rows("a", ["success"] * 4, robots=10) + _rows("b", ["timeout"] * 4, robots=10)
            + _rows("a", ["timeout"] * 3, robots=40) + _rows("b", ["success"] * 3, robots=40)
            + _rows("a", ["success"], robots=15))  # a cell that only A ran is left out
    res = paired_success(rows, "a", "b")
    assert [(r["robots"], r["only_a"], r["only_b"]) for r in res] == [(10, 4, 0), (40, 0, 3)]
    assert res[0]["p"] == pytest.approx(_mcnemar(4, 0))
    with pytest.raises(ValueError, match=r"episodes \[3\]"):
        paired_success(_rows("a", ["success"] * 4) + _rows("b", ["success"] * 3), "a", "b")
    with pytest.raises(ValueError, match="share no cell"):
        paired_success(_rows("a", ["success"], robots=10) + _rows("b", ["success"]), "a", "b")
    with pytest.raises(ValueError, match="two controllers"):
        paired_success(rows, "a", "a")


def test_compare_job_reads_the_episodes_the_evaluation_job_writes(tmp_path, capsys):
    from lightning_jobs.compare import main as compare
    from lightning_jobs.evaluate import main as evaluate

    out = tmp_path / "eval"
    rows = evaluate(["--controllers", "orca", "manual_mpc", "--robots", "3", "--episodes", "2",
                     "--gifs", "0", "--no-mlflow", "--threads", "1", "--seed", "100",
                     "--out", str(out)])
    episodes = list(csv.DictReader((out / "episodes.csv").open()))
    assert [(r["controller"], r["episode"]) for r in episodes] == [
        ("orca", "0"), ("orca", "1"), ("manual_mpc", "0"), ("manual_mpc", "1")]
    for r in rows:  # each cell's episodes give its success rate
        mine = [e for e in episodes if e["controller"] == r["controller"]]
        assert 100.0 * sum(e["outcome"] == "success" for e in mine) / len(mine) == r["success"]
    (res,) = compare([str(out), "--a", "orca", "--b", "manual_mpc"])
    assert (res["scenario"], res["robots"], res["seed"], res["episodes"]) == (
        "random_polygon", 3, 100, 2)
    assert "| random_polygon, N = 3, seed 100 | 2 |" in capsys.readouterr().out
    with pytest.raises(SystemExit, match="controller 'rule_mpc' is in none"):
        compare([str(out), "--a", "orca", "--b", "rule_mpc"])
    with pytest.raises(SystemExit, match="no episodes.csv"):
        compare([str(tmp_path), "--a", "orca", "--b", "manual_mpc"])
