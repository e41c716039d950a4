"""ci/run_robustness.sh and lightning_jobs/robustness.py: a smoke sweep through the script (so it
cannot rot), the threshold file and check, and the failure exit codes."""

import csv
import json
import os
import subprocess
import sys

import pytest
import yaml

from lightning_jobs.robustness import check_rows, load_thresholds, main
from srl_mpc_tensordict.evaluation.tables import PAPER_ROBUST
from srl_mpc_tensordict.perturbations import SWEEP_LEVELS

SMOKE = ["--controller", "manual_mpc", "--robots", "3", "--max-steps", "12", "--num-envs", "2"]


def _env(tmp_path):
    return {**os.environ, "PYTHON": sys.executable,
            "MLFLOW_TRACKING_URI": f"sqlite:///{tmp_path / 'mlflow.db'}"}


def test_script_smoke_sweep_writes_everything_and_check_fails(tmp_path, repo_root):
    script, out = repo_root / "ci" / "run_robustness.sh", tmp_path / "rob"
    # A threshold no smoke run can meet (all episodes time out at 12 steps): --check must fail.
    strict = tmp_path / "strict.yaml"
    strict.write_text(yaml.safe_dump({"reference_episodes": 100, "controllers": {
        "manual_mpc": {"noise": {0.0: {"paper": 101, "tolerance": 0}}}}}))
    proc = subprocess.run([str(script), "2", str(out), *SMOKE, "--check", "--thresholds",
                           str(strict)], cwd=tmp_path, env=_env(tmp_path), capture_output=True,
                          text=True, timeout=300, check=False)
    assert proc.returncode == 3, proc.stdout + proc.stderr
    assert "--check failed" in proc.stderr and "noise level=0.0" in proc.stderr
    # 15 cells, of which the three level-0 cells are one unperturbed run.
    assert "[13/13]" in proc.stdout and "ETA" in proc.stdout
    rows = list(csv.DictReader((out / "robustness.csv").open()))
    assert [(r["perturbation"], float(r["level"])) for r in rows] == [
        (k, float(lv)) for k in SWEEP_LEVELS for lv in SWEEP_LEVELS[k]]
    zero = [r for r in rows if float(r["level"]) == 0]
    assert len(zero) == 3 and len({(r["success"], r["path_mean"], r["time_mean"]) for r in zero}) == 1
    for col in ("controller", "robots", "episodes", "seed", "success", "collision", "timeout",
                "time_mean", "speed_mean", "path_mean", "perturbation", "level"):
        assert col in rows[0]
    assert {r["controller"] for r in rows} == {"manual_mpc"} and rows[0]["episodes"] == "2"
    md = (out / "robustness.md").read_text()
    for kind in SWEEP_LEVELS:
        assert f"| {kind} |" in md
        assert (out / f"success_vs_{kind}.png").stat().st_size > 0
    assert (out / "success_vs_level.png").stat().st_size > 0
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["options"]["controller"] == "manual_mpc" and manifest["wall_s"] > 0
    assert manifest["command"].startswith("python lightning_jobs/robustness.py")

    import mlflow

    mlflow.set_tracking_uri(f"sqlite:///{tmp_path / 'mlflow.db'}")
    runs = mlflow.search_runs(experiment_names=["srl-mpc-robustness"], output_format="list")
    assert len(runs) == 1
    run = runs[0]
    assert run.data.params["controller"] == "manual_mpc"
    assert "noise.0.05.success" in run.data.metrics and run.data.metrics["check_failures"] == 1
    artifacts = {a.path for a in mlflow.MlflowClient().list_artifacts(run.info.run_id)}
    assert {"robustness.csv", "robustness.md", "success_vs_level.png", "manifest.json"} <= artifacts


def test_srl_mpc_without_checkpoint_says_so(tmp_path, repo_root):
    script, missing = repo_root / "ci" / "run_robustness.sh", tmp_path / "no_such_policy.pt"
    proc = subprocess.run([str(script), "1", str(tmp_path / "o"), "--no-mlflow", "--checkpoint",
                           str(missing)], cwd=tmp_path,
                          env=_env(tmp_path), capture_output=True, text=True, timeout=120, check=False)
    assert proc.returncode == 2
    assert "cannot build controller 'srl_mpc'" in proc.stderr
    assert "--controller manual_mpc" in proc.stderr
    assert str(missing) in proc.stderr


def test_cell_failure_exits_nonzero(tmp_path, capsys):
    # param_delay needs an MPC stage: every orca cell fails, the job reports them and exits 1.
    status = main(["--episodes", "1", "--out", str(tmp_path), "--controller", "orca",
                   "--perturbations", "param_delay", "--workers", "1", "--no-mlflow"])
    assert status == 1
    err = capsys.readouterr().err
    assert "cells failed to run" in err and "controller='orca' has none" in err


def test_committed_thresholds_cover_the_paper_sweep(repo_root):
    th = load_thresholds(repo_root / "ci" / "robustness_thresholds.yaml", "srl_mpc")
    assert th["reference_episodes"] == 100
    assert set(th["cells"]) == {(k, float(lv)) for k, lv in PAPER_ROBUST}
    for (kind, level), (paper, tol) in th["cells"].items():
        ref = PAPER_ROBUST[(kind, level if kind == "noise" else int(level))]
        assert paper == ref and 0 <= tol <= paper
    with pytest.raises(ValueError, match="no entry for controller='orca'"):
        load_thresholds(repo_root / "ci" / "robustness_thresholds.yaml", "orca")


def test_check_rows_floor_and_widening():
    th = {"reference_episodes": 100, "cells": {("noise", 0.05): (83.0, 20.0)}}
    row = lambda s: {"perturbation": "noise", "level": 0.05, "success": s}
    assert check_rows([row(63.0)], th, 100) == []
    (msg,) = check_rows([row(62.0)], th, 100)
    assert "success 62.0 % < 63.0 %" in msg
    # 25 episodes: floor lowered by 2·100·√(0.83·0.17)·(1/5 − 1/10) ≈ 7.5 points.
    assert check_rows([row(56.0)], th, 25) == []
    assert check_rows([row(55.0)], th, 25)
    assert check_rows([{"perturbation": "action_delay", "level": 1, "success": 0.0}], th, 100) == []
