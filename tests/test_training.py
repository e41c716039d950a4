"""The training job end to end: a tiny run, SIGKILL, ``--resume`` into the same MLflow run."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
TINY = ["--frames", "2400", "--frames-per-batch", "200", "--minibatch", "100", "--num-envs", "2",
        "--n-robots", "4", "--val-every", "0", "--ckpt-every", "2", "--threads", "1"]


def _train(tmp_path, *extra, **popen):
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    cmd = [sys.executable, str(ROOT / "lightning_jobs" / "train.py"), *TINY, "--out-dir",
           str(tmp_path / "out"), "--tracking-uri", uri, "--experiment", "resume-test", *extra]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    return subprocess.Popen(cmd, cwd=tmp_path, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, **popen), uri


def _children(pid: int) -> list[int]:
    """Child pids of ``pid`` (Linux /proc)."""
    out = []
    for task in Path(f"/proc/{pid}/task").iterdir():
        out += [int(c) for c in (task / "children").read_text().split()]
    return out


def _alive(pid: int) -> bool:
    """Whether process ``pid`` still runs (a zombie counts as gone)."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except FileNotFoundError:
        return False
    return stat.rsplit(")", 1)[1].split()[0] != "Z"


# Slow (about 40 s on 2 cores: a real training run, a SIGKILL, then a resumed run). The fast
# suite keeps the job's own checks (test_resume_without_checkpoint_is_a_clear_error,
# test_bad_config_is_rejected); `make test-slow` runs this one.
@pytest.mark.slow
def test_sigkill_then_resume_continues_the_same_mlflow_run(tmp_path):
    proc, uri = _train(tmp_path)
    ckpts = tmp_path / "out" / "checkpoints"
    deadline = time.time() + 240
    while time.time() < deadline and proc.poll() is None:
        if list(ckpts.glob("batch*.ckpt")):
            break
        time.sleep(0.5)
    assert proc.poll() is None, f"training ended before it could be killed:\n{proc.stdout.read()}"
    assert list(ckpts.glob("batch*.ckpt")), "no checkpoint written within 240 s"
    time.sleep(1.0)
    # The default collector is a 2-process MultiSyncCollector: its workers (and multiprocessing's
    # resource tracker) must not outlive a killed trainer.
    children = _children(proc.pid)
    assert len(children) >= 2, f"expected multisync worker processes, found {children}"
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    deadline = time.time() + 30
    while time.time() < deadline and any(_alive(c) for c in children):
        time.sleep(0.5)
    assert not [c for c in children if _alive(c)], "collector workers outlived the killed trainer"
    state = torch.load(ckpts / "last.ckpt", map_location="cpu", weights_only=False)["srl_mpc"]
    killed_at = state["frames_done"]
    assert 0 < killed_at < 2400

    # Resuming may change a field (here: extend training); the MLflow run keeps its params.
    proc, _ = _train(tmp_path, "--resume", "--frames", "2600")
    out, _ = proc.communicate(timeout=400)
    assert proc.returncode == 0, out
    assert "resuming from" in out
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert summary["frames"] >= 2600
    assert summary["mlflow_run_id"] == state["mlflow_run_id"]

    import mlflow

    client = mlflow.MlflowClient(tracking_uri=uri)
    exp = client.get_experiment_by_name("resume-test")
    runs = client.search_runs([exp.experiment_id])
    assert len(runs) == 1, "resume must not open a second MLflow run"
    history = client.get_metric_history(runs[0].info.run_id, "train/frames")
    frames = sorted(m.value for m in history)
    assert frames[0] <= killed_at < frames[-1]  # logged before the kill and after the resume
    assert (tmp_path / "out" / "policy.pt").is_file()
    arts = {a.path for a in client.list_artifacts(runs[0].info.run_id, "policy")}
    assert "policy/policy.pt" in arts


def test_resume_without_checkpoint_is_a_clear_error(tmp_path):
    proc, _ = _train(tmp_path, "--resume")
    out, _ = proc.communicate(timeout=300)
    assert proc.returncode != 0
    assert "does not exist" in out and "last.ckpt" in out


@pytest.mark.parametrize("flag", ["--frames=0", "--collector=async"])
def test_bad_config_is_rejected(tmp_path, flag):
    proc = subprocess.run([sys.executable, str(ROOT / "lightning_jobs" / "train.py"), flag],
                          cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert proc.returncode != 0
    assert flag.split("=")[0][2:] in proc.stderr


class _HangingCollector:
    """Stands in for a TorchRL collector: yields ``good`` batches, then blocks for good on a
    pipe read, as the stalled multisync run did. With ``hang_weights`` its weight update blocks
    the same way. ``procs`` are real processes, as a MultiSyncCollector's workers."""

    def __init__(self, tag, good, hang_weights=False, procs=()):
        self.tag, self.good, self.hang_weights, self.procs = tag, good, hang_weights, list(procs)
        self._r, self._w = os.pipe()  # nothing is ever written: a read blocks
        self.shut = False

    def __iter__(self):
        for i in range(self.good):
            yield (self.tag, i)
        os.read(self._r, 1)

    def update_policy_weights_(self):
        if self.hang_weights:
            try:  # as TorchRL's _wait_for_ack: blocks, and catches and logs any exception
                os.read(self._r, 1)
            except Exception:
                pass

    def shutdown(self):
        self.shut = True


def test_watchdog_replaces_a_stalled_collector_and_gives_up_after_max_rebuilds():
    import multiprocessing as mp

    from srl_mpc_tensordict.training.ppo import CollectorDataset, CollectorStalled

    worker = mp.get_context("spawn").Process(target=time.sleep, args=(120,), daemon=True)
    worker.start()
    made = []

    def make(rebuild):
        made.append(_HangingCollector(rebuild, good=2, procs=[worker] if rebuild == 0 else []))
        return made[-1]

    ds = CollectorDataset(make, stall_s=0.3, max_rebuilds=2)
    got, t0, it = [], time.time(), iter(ds)
    with pytest.raises(CollectorStalled, match="collecting a batch took longer than 0.3 s, after 2"):
        while True:
            got.append(next(it))
    assert time.time() - t0 < 20
    # Two batches from each collector; each stall gives a fresh one (its own rebuild index).
    assert got == [(0, 0), (0, 1), (1, 0), (1, 1), (2, 0), (2, 1)]
    assert ds.rebuilds == 2 and all(c.shut for c in made)
    worker.join(5)
    assert not worker.is_alive(), "the stalled collector's worker must be killed"


def test_watchdog_replaces_a_collector_whose_weight_update_stalls():
    from srl_mpc_tensordict.training.config import TrainConfig
    from srl_mpc_tensordict.training.ppo import CollectorDataset

    made = []

    def make(rebuild):
        made.append(_HangingCollector(rebuild, good=5, hang_weights=rebuild == 0))
        return made[-1]

    ds = CollectorDataset(make, stall_s=0.3)
    it = iter(ds)
    assert next(it) == (0, 0)
    t0 = time.time()
    ds.update_weights()  # blocks on the pipe until the watchdog fires
    assert time.time() - t0 < 5
    assert next(it) == (1, 0) and ds.rebuilds == 1 and made[0].shut
    ds.update_weights()  # the new collector takes weights at once
    assert next(it) == (1, 1) and ds.rebuilds == 1
    # Off: the same collector would block; here it only yields.
    off = CollectorDataset(lambda r: _HangingCollector(r, good=1), stall_s=0)
    assert next(iter(off)) == (0, 0)
    with pytest.raises(ValueError, match="collect_timeout_s=-1"):
        TrainConfig(collect_timeout_s=-1)


def _wait_for_checkpoint(proc, ckpts: Path, seconds: float = 240) -> None:
    deadline = time.time() + seconds
    while time.time() < deadline and proc.poll() is None:
        if list(ckpts.glob("batch*.ckpt")):
            return
        time.sleep(0.5)
    assert proc.poll() is None, f"training ended before it could be stopped:\n{proc.stdout.read()}"
    raise AssertionError(f"no checkpoint written within {seconds} s")


# About 40 s each on 2 cores: a real run of each multi-process collector stopped as `timeout`
# stops it (SIGTERM to the whole process group, workers included), then resumed.
@pytest.mark.parametrize("collector", ["multisync", "multiasync"])
@pytest.mark.parametrize("sig", [signal.SIGTERM])
def test_sigterm_stops_cleanly_marks_the_run_killed_and_resumes_without_duplicate_steps(
        tmp_path, sig, collector):
    proc, uri = _train(tmp_path, "--frames", "48000", "--collector", collector,
                       start_new_session=True)
    ckpts = tmp_path / "out" / "checkpoints"
    _wait_for_checkpoint(proc, ckpts)
    children = _children(proc.pid)
    assert len(children) >= 2, f"expected {collector} worker processes, found {children}"
    os.killpg(proc.pid, sig)  # as `timeout` and Ctrl-C do: the trainer and its workers
    out, _ = proc.communicate(timeout=120)
    assert proc.returncode == 0, out
    assert "Traceback" not in out and "process failed" not in out, out
    assert f"{signal.Signals(sig).name}: stopped after" in out
    deadline = time.time() + 30
    while time.time() < deadline and any(_alive(c) for c in children):
        time.sleep(0.5)
    assert not [c for c in children if _alive(c)], "collector workers outlived the stop"

    import mlflow

    client = mlflow.MlflowClient(tracking_uri=uri)
    run = client.search_runs([client.get_experiment_by_name("resume-test").experiment_id])[0]
    assert run.info.status == "KILLED"
    assert run.info.run_name.startswith("ppo_random_polygon_N4_")
    assert "checkpoints/last.ckpt" in {a.path for a in client.list_artifacts(run.info.run_id,
                                                                             "checkpoints")}
    state = torch.load(ckpts / "last.ckpt", map_location="cpu", weights_only=False)["srl_mpc"]
    stopped_batches = state["batches_done"]
    assert 0 < state["frames_done"] < 48000
    history = client.get_metric_history(run.info.run_id, "train/frames")
    assert max(m.step for m in history) == stopped_batches  # the checkpoint has every batch

    proc, _ = _train(tmp_path, "--resume", "--frames", str(state["frames_done"] + 400),
                     "--collector", collector)
    out, _ = proc.communicate(timeout=300)
    assert proc.returncode == 0, out
    run = client.get_run(run.info.run_id)
    assert run.info.status == "FINISHED"
    steps = [m.step for m in client.get_metric_history(run.info.run_id, "train/frames")]
    assert len(steps) == len(set(steps)), f"duplicate metric steps after the resume: {sorted(steps)}"
    assert max(steps) > stopped_batches


def test_one_stop_delivered_twice_is_one_request_and_a_later_signal_stops_at_once():
    from srl_mpc_tensordict.training.stopping import GracefulStop

    with GracefulStop(repeat_s=0.5) as stop:
        os.kill(os.getpid(), signal.SIGTERM)
        os.kill(os.getpid(), signal.SIGTERM)  # `timeout make run`: the group's and make's
        time.sleep(0.05)
        assert stop.requested == "SIGTERM"
        time.sleep(0.6)
        with pytest.raises(KeyboardInterrupt, match="second SIGINT"):
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(0.05)
    assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL  # handlers restored


def test_validation_on_several_cells_logs_each_and_selects_on_all_their_episodes(tmp_path):
    """``--val-cells``: each cell's success is logged on its own, and ``val/success`` (which
    picks ``best_policy.pt``) is the success over all the cells' episodes."""
    import mlflow

    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    cmd = [sys.executable, str(ROOT / "lightning_jobs" / "train.py"), "--frames", "200",
           "--frames-per-batch", "100", "--minibatch", "100", "--num-envs", "2", "--n-robots",
           "3", "--collector", "sync", "--val-every", "1", "--val-first", "0",
           "--val-cells", "random_polygon:3:2,circular:4:1", "--threads", "1", "--out-dir",
           str(tmp_path / "out"), "--tracking-uri", uri, "--experiment", "val-cells"]
    done = subprocess.run(cmd, cwd=tmp_path, env={**os.environ, "OMP_NUM_THREADS": "1"},
                          capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stdout + done.stderr
    assert "random_polygon N=3:" in done.stdout and "circular N=4:" in done.stdout
    client = mlflow.tracking.MlflowClient(uri)
    run = client.search_runs([client.get_experiment_by_name("val-cells").experiment_id])[0]
    hist = lambda key: {m.step: m.value for m in client.get_metric_history(run.info.run_id, key)}
    pooled = hist("val/success")
    a, b = hist("val/random_polygon_N3/success"), hist("val/circular_N4/success")
    assert pooled and set(pooled) == set(a) == set(b)
    for step in pooled:
        assert pooled[step] == pytest.approx((2 * a[step] + 1 * b[step]) / 3)
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert [c["scenario"] for c in summary["validation"]["cells"]] == ["random_polygon", "circular"]
