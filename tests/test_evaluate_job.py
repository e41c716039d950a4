"""lightning_jobs/evaluate.py: resuming a sweep keeps finished cells and runs only the missing ones."""

import csv
import json

import pytest

from lightning_jobs.evaluate import main

BASE = ["--episodes", "1", "--gifs", "0", "--no-mlflow", "--threads", "1", "--seed", "100"]


def _rows(path):
    return {(r["controller"], r["robots"]): r for r in csv.DictReader((path / "results.csv").open())}


def test_resume_keeps_finished_cells_and_runs_the_rest(tmp_path):
    fresh, resumed = tmp_path / "fresh", tmp_path / "resumed"
    main(["--controllers", "orca", "--robots", "3", "4", "--out", str(fresh)] + BASE)
    main(["--controllers", "orca", "--robots", "3", "--out", str(resumed)] + BASE)
    # Mark the finished cell: a resumed run must keep it as it is, not recompute it.
    text = (resumed / "results.csv").read_text().splitlines()
    header = text[0].split(",")
    cells = text[1].split(",")
    cells[header.index("path_mean")] = "123.0"
    (resumed / "results.csv").write_text("\n".join([text[0], ",".join(cells)]) + "\n")
    rows = main(["--controllers", "orca", "--robots", "3", "4", "--out", str(resumed),
                 "--resume"] + BASE)
    assert [(r["controller"], r["robots"]) for r in rows] == [("orca", 3), ("orca", 4)]
    got, want = _rows(resumed), _rows(fresh)
    assert got[("orca", "3")]["path_mean"] == "123"
    assert got[("orca", "4")] == want[("orca", "4")]  # the missing cell was run, deterministically
    # episodes.csv holds the kept cell's episodes (read back) and the new cell's, as a fresh run.
    assert (resumed / "episodes.csv").read_text() == (fresh / "episodes.csv").read_text()
    assert "--resume" in (resumed / "results.md").read_text()
    # A different episode count is a different cell: nothing is kept.
    rows = main(["--controllers", "orca", "--robots", "3", "--out", str(resumed), "--resume",
                 "--episodes", "2"] + BASE[2:])
    assert rows[0]["episodes"] == 2


def _mark(path, value):
    """Overwrite path_mean of the only row of OUT/results.csv: a resumed run must keep it."""
    head, row = (path / "results.csv").read_text().splitlines()[:2]
    cells = row.split(",")
    cells[head.split(",").index("path_mean")] = value
    (path / "results.csv").write_text("\n".join([head, ",".join(cells)]) + "\n")


def test_fixed_lambda_flags_match_a_direct_evaluate_call(tmp_path):
    import pytest

    from srl_mpc_tensordict.evaluation import evaluate

    lam = ["--controllers", "manual_mpc", "--robots", "3", "--w-p", "1.0", "--d-safe", "0.3"]
    direct = evaluate("manual_mpc", n_robots=3, episodes=1, seed=100, progress=False, w_p=1.0,
                      d_safe=0.3).summary
    # A plain manual_mpc cell already in the CSV is not the labelled cell: --resume must run it.
    plain = main(["--controllers", "manual_mpc", "--robots", "3", "--out", str(tmp_path)] + BASE)
    assert direct["path_mean"] != pytest.approx(plain[0]["path_mean"])  # the flags do something
    _mark(tmp_path, "123.0")
    # Logged to a real MLflow store: the label must be a valid metric name.
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    rows = main(lam + ["--out", str(tmp_path), "--resume", "--tracking-uri", uri]
                + [a for a in BASE if a != "--no-mlflow"])
    assert rows[0]["controller"] == "manual_mpc_wp1_dsafe0.3"
    assert rows[0]["path_mean"] == pytest.approx(direct["path_mean"])
    # The labelled cell is found again by --resume (and kept as it is on disk).
    _mark(tmp_path, "456.0")
    again = main(lam + ["--out", str(tmp_path), "--resume"] + BASE)
    assert again[0]["path_mean"] == 456.0
    with pytest.raises(SystemExit, match="apply to"):
        main(["--controllers", "orca", "--w-u", "5", "--out", str(tmp_path)] + BASE)


def test_no_detour_flag_reaches_the_controller_and_names_the_cell(tmp_path, monkeypatch):
    import srl_mpc_tensordict.evaluation as evaluation

    seen = []
    real = evaluation.evaluate

    def spy(name, **kw):
        seen.append((name, kw.get("detour")))
        return real(name, **kw)

    monkeypatch.setattr(evaluation, "evaluate", spy)
    rows = main(["--controllers", "manual_mpc", "orca", "--robots", "3", "--no-detour",
                 "--out", str(tmp_path)] + BASE)
    assert seen == [("manual_mpc", False), ("orca", None)]  # ORCA has no formulation
    assert [r["controller"] for r in rows] == ["manual_mpc_nodetour", "orca"]
    # --resume finds the labelled cell again and does not take it for a plain one.
    _mark(tmp_path, "123.0")
    seen.clear()
    again = main(["--controllers", "manual_mpc", "--robots", "3", "--no-detour", "--resume",
                  "--out", str(tmp_path)] + BASE)
    assert seen == [] and again[0]["path_mean"] == 123.0
    main(["--controllers", "manual_mpc", "--robots", "3", "--resume", "--out", str(tmp_path)] + BASE)
    assert seen == [("manual_mpc", None)]


def test_no_guard_flag_reaches_the_controller_and_names_the_cell(tmp_path, monkeypatch):
    import srl_mpc_tensordict.evaluation as evaluation

    seen = []
    real = evaluation.evaluate

    def spy(name, **kw):
        seen.append((name, kw.get("guard"), kw.get("detour"), kw.get("static_d_safe_m", "unset")))
        return real(name, **kw)

    monkeypatch.setattr(evaluation, "evaluate", spy)
    rows = main(["--controllers", "manual_mpc", "orca", "--robots", "3", "--no-guard",
                 "--no-detour", "--no-static-cap", "--out", str(tmp_path)] + BASE)
    assert seen == [("manual_mpc", False, False, None), ("orca", None, None, "unset")]
    assert [r["controller"] for r in rows] == ["manual_mpc_nodetour_noguard_nostaticcap", "orca"]


def test_mlflow_metrics_chart_across_n_and_the_table_is_logged(tmp_path):
    import mlflow

    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    rows = main(["--controllers", "manual_mpc", "--robots", "2", "3", "--out", str(tmp_path),
                 "--tracking-uri", uri, "--experiment", "eval-test"]
                + [a for a in BASE if a != "--no-mlflow"])
    client = mlflow.MlflowClient(tracking_uri=uri)
    run = client.search_runs([client.get_experiment_by_name("eval-test").experiment_id])[0]
    history = client.get_metric_history(run.info.run_id, "manual_mpc/success")
    assert sorted((m.step, m.value) for m in history) == [(r["robots"], r["success"]) for r in rows]
    mlflow.artifacts.download_artifacts(run_id=run.info.run_id, artifact_path="results_table.json",
                                        dst_path=str(tmp_path / "dl"), tracking_uri=uri)
    data = json.loads((tmp_path / "dl" / "results_table.json").read_text())
    assert data["columns"] and len(data["data"]) == 2
    assert data["data"][0][data["columns"].index("robots")] == 2


def test_recorded_episodes_get_a_lambda_plot(tmp_path):
    from PIL import Image

    main(["--controllers", "manual_mpc", "orca", "--robots", "3", "--out", str(tmp_path),
          "--episodes", "1", "--gifs", "1", "--no-mlflow", "--threads", "1", "--seed", "100"])
    plot = tmp_path / "manual_mpc_N3_ep0_lambda.png"
    assert plot.is_file() and Image.open(plot).size[0] > 500
    assert (tmp_path / "manual_mpc_N3_ep0.gif").is_file()
    assert not (tmp_path / "orca_N3_ep0_lambda.png").exists()  # no λ without an MPC


def test_config_file_sets_options_flags_override_and_a_manifest_is_written(tmp_path):
    import json

    cfg = tmp_path / "exp.yaml"
    cfg.write_text("controllers: [orca]\nrobots: [3]\nepisodes: 2\nseed: validation\n"
                   f"out: {tmp_path / 'a'}\n")
    rows = main(["--config", str(cfg), "--no-mlflow", "--gifs", "0", "--num-envs", "2"])
    assert [(r["controller"], r["robots"], r["episodes"], r["seed"]) for r in rows] == \
        [("orca", 3, 2, 1000)]
    manifest = json.loads((tmp_path / "a" / "manifest.json").read_text())
    assert manifest["options"]["controllers"] == ["orca"] and manifest["options"]["seed"] == 1000
    assert manifest["command"].startswith("python lightning_jobs/evaluate.py --config")
    assert {"commit", "machine", "date_utc", "wall_s"} <= set(manifest)
    # a flag given on the command line wins over the file
    rows = main(["--config", str(cfg), "--robots", "4", "--no-mlflow", "--gifs", "0",
                 "--out", str(tmp_path / "b")])
    assert [r["robots"] for r in rows] == [4]
    cfg.write_text("controller: orca\n")
    with pytest.raises(SystemExit, match=r"unknown keys \['controller'\]; known: .*'controllers'"):
        main(["--config", str(cfg)])


def test_pool_workers_exit_when_the_job_is_killed(tmp_path, repo_root):
    """A killed evaluate.py (SIGKILL: no shutdown of its pool) leaves no worker running a cell."""
    import os
    import signal
    import subprocess
    import sys
    import time

    script = tmp_path / "job.py"
    script.write_text(
        "import concurrent.futures as cf, multiprocessing as mp, os, sys, time\n"
        f"sys.path.insert(0, {str(repo_root / 'lightning_jobs')!r})\n"
        "from evaluate import _die_with_parent\n"
        "if __name__ == '__main__':\n"
        "    pool = cf.ProcessPoolExecutor(1, mp_context=mp.get_context('spawn'),\n"
        "                                  initializer=_die_with_parent)\n"
        "    print(pool.submit(os.getpid).result(), flush=True)\n"
        "    pool.submit(time.sleep, 600)\n"
        "    time.sleep(600)\n")
    job = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE, text=True)
    worker = int(job.stdout.readline())
    os.kill(job.pid, signal.SIGKILL)
    job.wait()
    deadline = time.time() + 20
    while time.time() < deadline:
        try:
            os.kill(worker, 0)
        except ProcessLookupError:
            return
        time.sleep(0.5)
    os.kill(worker, signal.SIGKILL)
    raise AssertionError(f"worker {worker} outlived its killed job")


def test_a_controller_file_is_a_cell_named_after_the_file(tmp_path, repo_root):
    # A controller file's options reach the controller: its cell equals a direct evaluate call
    # with the same options, differs from the plain controller, and is named after the file.
    from srl_mpc_tensordict.evaluation import evaluate

    path = tmp_path / "manual_wp1.yaml"
    path.write_text("controller: manual_mpc\nw_p: 1.0\nd_safe: 0.3\n")
    rows = main(["--controllers", str(path), "manual_mpc", "--robots", "3",
                 "--out", str(tmp_path / "out")] + BASE)
    assert [r["controller"] for r in rows] == ["manual_wp1", "manual_mpc"]
    direct = evaluate("manual_mpc", n_robots=3, episodes=1, seed=100, progress=False, w_p=1.0,
                      d_safe=0.3).summary
    assert rows[0]["path_mean"] == pytest.approx(direct["path_mean"])
    assert rows[0]["path_mean"] != pytest.approx(rows[1]["path_mean"])
    # The file's own controller decides what the λ flags may apply to.
    with pytest.raises(SystemExit, match="apply to"):
        main(["--controllers", str(repo_root / "configs/variants/srl_mpc_stall_switch.yaml"),
              "--w-u", "5",
              "--out", str(tmp_path / "bad")] + BASE)
    with pytest.raises(SystemExit, match="does not exist"):
        main(["--controllers", str(tmp_path / "missing.yaml"), "--out", str(tmp_path / "bad")]
             + BASE)
