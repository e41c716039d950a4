"""Ablation: manual_mpc held at the corner the learned policy sits at, λ = (1.0, 10.0, 0.2 m).

    python results/srl_mpc/constant_wp1/run.py      # N = 10–25, 100 episodes, seed 100 (≈ 8 min)

Is the shipped policy's gain an adaptation, or just a better constant? This runs the same protocol
as results/srl_mpc/results.md with the fixed λ the policy drifts to.
"""

import time
from pathlib import Path

import torch

from srl_mpc_tensordict.evaluation import evaluate
from srl_mpc_tensordict.evaluation.tables import results_markdown, write_csv

OUT = Path(__file__).resolve().parent

if __name__ == "__main__":
    torch.set_num_threads(1)
    rows = []
    for n in (10, 15, 20, 25):
        t0 = time.time()
        s = evaluate("manual_mpc", n_robots=n, episodes=100, seed=100, progress=False,
                     w_p=1.0).summary
        s["controller"] = "manual_mpc_wp1"
        rows.append(s)
        print(f"N={n}: {s['success']:.0f}/{s['collision']:.0f}/{s['timeout']:.0f} % "
              f"({time.time() - t0:.0f} s)", flush=True)
        write_csv(rows, OUT / "results.csv")
    (OUT / "results.md").write_text(results_markdown(
        rows, "manual_mpc with w_p = 1.0", "python results/srl_mpc/constant_wp1/run.py"))
