"""Paired comparison of two controllers run on the same episodes.

Episode e of a cell is the same world for every controller (``(scenario, robots, seed, e)``,
SPEC §9), so two controllers' success rates are compared episode by episode: only the
episodes that one solves and the other does not say which is better. The exact McNemar test
asks whether those discordant episodes split unevenly: under "equally good" each of them goes
either way with probability ½, so the two-sided p-value is that of a binomial test (scipy's
``binomtest``) of the split.

The episode rows are those ``lightning_jobs/evaluate.py`` writes to ``episodes.csv``
(:data:`EPISODE_COLUMNS`).
"""

from __future__ import annotations

from scipy.stats import binomtest

# One row per episode of an evaluation cell (``episodes.csv``).
EPISODE_COLUMNS = ("controller", "scenario", "robots", "seed", "episode", "outcome", "cause",
                   "arrived", "collided", "steps")
# What names a cell (the perturbation columns where a robustness sweep writes them).
CELL_KEYS = ("scenario", "robots", "seed", "perturbation", "level")


def episode_rows(controller: str, summary: dict, records: list[dict]) -> list[dict]:
    """``episodes.csv`` rows of one evaluated cell: ``summary`` is its ``EvalResult.summary``,
    ``records`` its ``EvalResult.episodes``."""
    cell = {k: summary[k] for k in CELL_KEYS if k in summary}
    return [{"controller": controller, **cell,
             **{k: r[k] for k in EPISODE_COLUMNS if k in r}} for r in records]


def _cell(row: dict) -> tuple:
    return tuple(row.get(k) for k in CELL_KEYS)


def paired_success(rows: list[dict], a: str, b: str) -> list[dict]:
    """Per cell that both controllers ran, their paired success comparison.

    Args:
        rows: episode rows (:data:`EPISODE_COLUMNS`) of any controllers and cells.
        a, b: the two controller names to compare.

    Returns:
        One dict per cell (in the order the cells first appear): the cell keys, ``episodes``,
        ``success_a`` / ``success_b`` [%], ``only_a`` / ``only_b`` (episodes only that one
        solves) and ``p`` (exact two-sided McNemar; 1.0 when no episode is discordant).

    Raises:
        ValueError: if ``a`` and ``b`` share no cell, or a shared cell holds other episodes for
        one than for the other (they were not run on the same worlds).
    """
    if a == b:
        raise ValueError(f"paired_success: a={a!r} and b={b!r} must be two controllers")
    by = {a: {}, b: {}}
    for r in rows:
        if r["controller"] in by:
            by[r["controller"]].setdefault(_cell(r), {})[int(r["episode"])] = r["outcome"]
    shared = [c for c in by[a] if c in by[b]]
    if not shared:
        raise ValueError(f"paired_success: controllers {a!r} and {b!r} share no cell; cells of "
                         f"{a!r}: {sorted(map(str, by[a]))}, of {b!r}: {sorted(map(str, by[b]))}")
    out = []
    for cell in shared:
        ea, eb = by[a][cell], by[b][cell]
        if set(ea) != set(eb):
            raise ValueError(f"paired_success: cell {dict(zip(CELL_KEYS, cell))} holds episodes "
                             f"{sorted(set(ea) ^ set(eb))} for only one of {a!r} and {b!r}")
        sa = {e for e, o in ea.items() if o == "success"}
        sb = {e for e, o in eb.items() if o == "success"}
        only_a, only_b = len(sa - sb), len(sb - sa)
        n = len(ea)
        p = binomtest(only_a, only_a + only_b, 0.5).pvalue if only_a + only_b else 1.0
        out.append({**{k: v for k, v in zip(CELL_KEYS, cell) if v is not None}, "episodes": n,
                    "success_a": 100.0 * len(sa) / n, "success_b": 100.0 * len(sb) / n,
                    "only_a": only_a, "only_b": only_b, "p": float(p)})
    return out


def paired_markdown(results: list[dict], a: str, b: str) -> str:
    """A markdown table of :func:`paired_success`'s results."""
    lines = [f"| cell | episodes | {a} S % | {b} S % | only {a} | only {b} | McNemar p |",
             "| --- | --- | --- | --- | --- | --- | --- |"]
    for r in results:
        cell = f"{r['scenario']}, N = {r['robots']}, seed {r['seed']}"
        if "perturbation" in r:
            cell += f", {r['perturbation']} {r['level']}"
        lines.append(f"| {cell} | {r['episodes']} | {r['success_a']:.0f} | {r['success_b']:.0f} "
                     f"| {r['only_a']} | {r['only_b']} | {r['p']:.3g} |")
    return "\n".join(lines) + "\n"


__all__ = ["CELL_KEYS", "EPISODE_COLUMNS", "episode_rows", "paired_markdown", "paired_success"]
