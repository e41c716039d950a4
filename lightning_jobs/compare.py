#!/usr/bin/env python
"""Compare two controllers episode by episode on the cells both ran (exact McNemar test).

    python lightning_jobs/compare.py OUT_A [OUT_B ...] --a srl_mpc --b manual_mpc_wp1_wu10_dsafe0.2

Reads the ``episodes.csv`` that ``lightning_jobs/evaluate.py`` writes into each OUT (a folder or
the file itself), pairs the episodes of controllers A and B by (scenario, N, seed, episode) and
prints, per shared cell, both success rates, the episodes only one of them solves and the
two-sided p-value of the exact McNemar test (``srl_mpc_tensordict.evaluation.paired``). A small
p says the difference would rarely arise between two equally good controllers on these worlds.
"""

from __future__ import annotations

import argparse
from pathlib import Path


def main(argv=None) -> list[dict]:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("outs", nargs="+", help="evaluation folders (or their episodes.csv)")
    p.add_argument("--a", required=True, help="controller A, as named in episodes.csv")
    p.add_argument("--b", required=True, help="controller B")
    args = p.parse_args(argv)
    from srl_mpc_tensordict.evaluation.paired import paired_markdown, paired_success
    from srl_mpc_tensordict.evaluation.tables import read_csv

    rows = []
    for out in map(Path, args.outs):
        path = out / "episodes.csv" if out.is_dir() else out
        if not path.is_file():
            raise SystemExit(f"compare.py: {out}: no episodes.csv (evaluate.py writes it into "
                             "its --out folder)")
        rows += read_csv(path)
    names = sorted({r["controller"] for r in rows})
    for name in (args.a, args.b):
        if name not in names:
            raise SystemExit(f"compare.py: controller {name!r} is in none of {args.outs}; "
                             f"found: {names}")
    try:
        results = paired_success(rows, args.a, args.b)
    except ValueError as err:
        raise SystemExit(f"compare.py: {err}") from None
    print(paired_markdown(results, args.a, args.b), end="")
    return results


if __name__ == "__main__":
    main()
