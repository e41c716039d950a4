"""lightning_jobs/profile_controllers.py on a tiny config: one row per controller (and MPC
backend), finite positive times, CSV and markdown written. No timing thresholds: the figures
depend on the machine."""

import csv
import importlib.util
import math
from pathlib import Path

import pytest

pytest.importorskip("pyrvo")

JOB = Path(__file__).resolve().parents[1] / "lightning_jobs" / "profile_controllers.py"
CONTROLLERS = ["manual_mpc", "srl_mpc", "orca", "avocado", "vo_polytope"]


def _load_job():
    spec = importlib.util.spec_from_file_location("profile_job", JOB)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_profile_tiny_config(tmp_path):
    job = _load_job()
    rows = job.main(["--controllers", *CONTROLLERS, "--robots", "4", "--episodes", "1",
                     "--steps", "5", "--num-envs", "1", "--solvers", "moreau", "scs",
                     "--threads", "1", "--no-mlflow", "--no-progress", "--out", str(tmp_path)])
    md = (tmp_path / "profile.md").read_text()
    with (tmp_path / "profile.csv").open() as f:
        table = list(csv.DictReader(f))
    assert len(table) == len(rows)
    names = {r["controller"] for r in rows}
    # srl_mpc is either timed or skipped with a message (its checkpoint may not be shipped yet).
    if "srl_mpc" not in names:
        assert "Skipped `srl_mpc`" in md
    assert {"manual_mpc", "orca", "avocado", "vo_polytope"} <= names
    mpc = [r for r in table if r["controller"] == "manual_mpc"]
    assert [r["solver"] for r in mpc] == ["scs", "moreau"]  # SCS first: the ratio's reference
    assert float(mpc[0]["ratio_vs_scs"]) == pytest.approx(1.0)
    for r in table:
        assert r["robots"] == "4" and r["num_envs"] == "1" and r["steps"] == "5"
        for key in ("ctrl_ms", "ctrl_ms_mean", "obs_ms", "gsf_ms", "step_ms", "obs_ctrl_ms"):
            value = float(r[key])
            assert math.isfinite(value) and value > 0, (r["controller"], key, value)
        assert float(r["obs_ctrl_ms"]) >= float(r["ctrl_ms"])
        assert f"| {r['controller']} | {r['solver']} |" in md
    ratio = float(mpc[1]["ratio_vs_scs"])
    assert math.isfinite(ratio) and ratio > 0


def test_profile_rejects_bad_counts():
    job = _load_job()
    with pytest.raises(SystemExit):
        job.parse_args(["--robots", "0"])
