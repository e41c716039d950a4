#!/usr/bin/env python
"""Screenshots of an MLflow run in a real headless browser (docs/screenshots/).

    mlflow ui --backend-store-uri sqlite:///mlflow.db --port 5055 &
    python ci/mlflow_screenshots.py --url http://127.0.0.1:5055 --experiment 1 --run RUN_ID \\
        --out docs/screenshots

Needs Playwright (``pip install playwright``) and Chromium from the OS packages
(``apt-get install chromium``); Playwright's own browser download is not used. The UI is opened
in its "Model training" view; each page waits until its charts have drawn.
"""

from __future__ import annotations

import argparse
from pathlib import Path


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--url", default="http://127.0.0.1:5055")
    p.add_argument("--experiment", required=True, help="experiment id")
    p.add_argument("--run", required=True, help="run id")
    p.add_argument("--eval-experiment", help="experiment id of an evaluation run (optional)")
    p.add_argument("--eval-run", help="evaluation run id (optional)")
    p.add_argument("--out", default="docs/screenshots")
    p.add_argument("--chromium", default="/usr/bin/chromium")
    p.add_argument("--wait-ms", type=int, default=8000, help="time for the charts to draw")
    args = p.parse_args(argv)
    from playwright.sync_api import sync_playwright

    q = "?workflowType=machine_learning"
    e, r = args.experiment, args.run
    pages = {"train_runs": f"#/experiments/{e}/runs{q}",
             "train_run_overview": f"#/experiments/{e}/runs/{r}{q}",
             "train_run_metrics": f"#/experiments/{e}/runs/{r}/model-metrics{q}",
             "train_run_artifacts": f"#/experiments/{e}/runs/{r}/artifacts{q}"}
    if args.eval_run:
        pages["evaluate_run_metrics"] = (f"#/experiments/{args.eval_experiment}/runs/"
                                         f"{args.eval_run}/model-metrics{q}")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=args.chromium, args=["--no-sandbox"])
        page = browser.new_page(viewport={"width": 1500, "height": 1000})
        for name, frag in pages.items():
            page.goto(f"{args.url}/{frag}")
            page.wait_for_load_state("load")  # (never "networkidle": the UI polls)
            page.wait_for_timeout(args.wait_ms)
            path = out / f"{name}.png"
            page.screenshot(path=str(path))
            print(f"wrote {path}")
        browser.close()


if __name__ == "__main__":
    main()
