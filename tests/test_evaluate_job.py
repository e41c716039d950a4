"""lightning_jobs/evaluate.py: resuming a sweep keeps finished cells and runs only the missing ones."""

import csv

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
    assert "--resume" in (resumed / "results.md").read_text()
    # A different episode count is a different cell: nothing is kept.
    rows = main(["--controllers", "orca", "--robots", "3", "--out", str(resumed), "--resume",
                 "--episodes", "2"] + BASE[2:])
    assert rows[0]["episodes"] == 2
