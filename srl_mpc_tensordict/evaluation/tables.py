"""results.csv / results.md writers and the paper's reference numbers (SPEC §6–7)."""

from __future__ import annotations

import csv
from pathlib import Path

from ..config import SENSING_RANGE_M
from ..envs.scenarios import WorldConfig
from ..seeds import family_of
from .diagnostics import CAUSES
from .runner import COLUMNS

PAPER = {  # (controller, N) -> (success, collision, timeout) %, paper Tables baseline/ablation
    ("orca", 10): (86, 8, 6), ("orca", 15): (64, 20, 16), ("orca", 20): (29, 41, 30),
    ("orca", 25): (7, 58, 35), ("avocado", 10): (95, 0, 5), ("avocado", 15): (72, 0, 28),
    ("avocado", 20): (37, 0, 63), ("avocado", 25): (11, 0, 89), ("vo_polytope", 10): (65, 35, 0),
    ("vo_polytope", 15): (52, 47, 1), ("vo_polytope", 20): (21, 78, 1),
    ("vo_polytope", 25): (8, 91, 1), ("sarl", 10): (89, 8, 3), ("sarl", 15): (65, 32, 3),
    ("sarl", 20): (38, 62, 0), ("sarl", 25): (21, 79, 0), ("rl_rvo", 10): (79, 14, 7),
    ("rl_rvo", 15): (43, 41, 16), ("rl_rvo", 20): (12, 71, 17), ("rl_rvo", 25): (1, 90, 9),
    ("dist_mpc", 15): (51, 46, 3), ("dist_mpc", 20): (15, 84, 1), ("dist_mpc", 25): (7, 92, 1),
    ("manual_mpc", 15): (93, 2, 5), ("manual_mpc", 20): (75, 5, 20),
    ("manual_mpc", 25): (68, 13, 19), ("rule_mpc", 15): (92, 1, 7), ("rule_mpc", 20): (85, 1, 14),
    ("rule_mpc", 25): (75, 2, 23), ("srl_mpc", 10): (100, 0, 0), ("srl_mpc", 15): (98, 1, 1),
    ("srl_mpc", 20): (93, 6, 1), ("srl_mpc", 25): (92, 6, 2),
}
# The paper ran RL-RVO as the reference's pre-trained policy, which rl_rvo_reference loads.
PAPER.update({("rl_rvo_reference", n): PAPER[("rl_rvo", n)] for n in (10, 15, 20, 25)})
PAPER_ROBUST = {  # (perturbation, level) -> success %, srl_mpc N = 15
    ("noise", 0.0): 98, ("noise", 0.02): 100, ("noise", 0.05): 83, ("noise", 0.1): 40,
    ("noise", 0.2): 1, ("action_delay", 0): 98, ("action_delay", 1): 99, ("action_delay", 2): 82,
    ("action_delay", 3): 2, ("action_delay", 5): 0, ("param_delay", 0): 98, ("param_delay", 1): 98,
    ("param_delay", 2): 100, ("param_delay", 3): 99, ("param_delay", 5): 100,
}


def write_csv(rows: list[dict], path: str | Path, extra: tuple[str, ...] = (),
              columns: tuple[str, ...] = COLUMNS) -> Path:
    """Write rows with ``columns`` (default the SPEC §8 summary columns; e.g.
    ``paired.EPISODE_COLUMNS`` for ``episodes.csv``) + ``extra`` (e.g. perturbation, level)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    cols = list(columns) + list(extra)
    with path.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=cols, extrasaction="ignore")
        w.writeheader()
        for r in rows:
            w.writerow({k: (f"{r[k]:.4g}" if isinstance(r.get(k), float) else r.get(k)) for k in cols})
    return path


def read_csv(path: str | Path) -> list[dict]:
    """Rows of a ``results.csv`` written by :func:`write_csv`, numbers parsed back to int/float."""

    def num(v: str):
        for kind in (int, float):
            try:
                return kind(v)
            except ValueError:
                pass
        return v

    with Path(path).open(newline="") as f:
        return [{k: num(v) for k, v in r.items()} for r in csv.DictReader(f)]


def _sct(r) -> str:
    return f"{r['success']:.0f} / {r['collision']:.0f} / {r['timeout']:.0f}"


def current_commit() -> str:
    """The code's git commit (``git describe --always --dirty``), or ``"unknown"`` outside git."""
    import subprocess

    try:
        return subprocess.run(["git", "describe", "--always", "--dirty", "--abbrev=7"],
                              capture_output=True, text=True, check=True,
                              cwd=Path(__file__).parent).stdout.strip() or "unknown"
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def protocol_line(commit: str | None = None) -> str:
    """The evaluation protocol every table states (SPEC §9): collision check, sensing range,
    and the commit of the code that ran (``commit``; default: the current one)."""

    w = WorldConfig()
    commit = commit or current_commit()
    ccd = (f"continuous over each step (tolerance {w.ccd_tolerance_m * 1e3:g} mm)"
           if w.continuous_collisions else "at the end of each step only")
    return (f"Protocol: collisions {ccd}; decentralised information, sensing range "
            f"{SENSING_RANGE_M:g} m (default; controllers built with another state it in their "
            f"name); code at commit {commit}.")


def results_markdown(rows: list[dict], title: str = "Results", command: str | None = None,
                     commit: str | None = None) -> str:
    """Paper layout: one row per controller, one column per N (S / C / T %), paper beside ours,
    followed by the navigation metrics table."""
    ns = sorted({r["robots"] for r in rows})
    ctrls = list(dict.fromkeys(r["controller"] for r in rows))
    by = {(r["controller"], r["robots"]): r for r in rows}
    lines = [f"# {title}", ""]
    if command:
        lines += ["Command:", "", f"    {command}", ""]
    eps = sorted({r["episodes"] for r in rows})

    seed = rows[0]["seed"]
    lines += [f"Success / collision / timeout % ({', '.join(map(str, eps))} episodes per cell, "
              f"seed {seed} ({family_of(int(seed))} family), scenario {rows[0]['scenario']}); "
              "paper in brackets.", "", protocol_line(commit), ""]
    lines.append("| controller | " + " | ".join(f"N = {n}" for n in ns) + " |")
    lines.append("| --- |" + " --- |" * len(ns))
    for c in ctrls:
        cells = []
        for n in ns:
            r = by.get((c, n))
            ref = PAPER.get((c, n))
            ref_s = f" ({'/'.join(map(str, ref))})" if ref else ""
            cells.append((_sct(r) if r else "—") + ref_s)
        lines.append(f"| {c} | " + " | ".join(cells) + " |")
    lines += ["", "| controller | N | time [s] | speed [m/s] | path [m] | ctrl [ms/robot] |",
              "| --- | --- | --- | --- | --- | --- |"]
    for c in ctrls:
        for n in ns:
            r = by.get((c, n))
            if r:
                lines.append(
                    f"| {c} | {n} | {r['time_mean']:.2f} ± {r['time_std']:.2f} | "
                    f"{r['speed_mean']:.2f} ± {r['speed_std']:.2f} | {r['path_mean']:.2f} ± "
                    f"{r['path_std']:.2f} | {r.get('ctrl_ms_mean', float('nan')):.3f} |")
    caused = [r for r in rows if "cause_stuck_in_open" in r]
    if caused:

        names = [c for c in CAUSES if c != "success"]
        lines += ["", "Failures by cause (% of episodes; `srl_mpc_tensordict/evaluation/"
                  "diagnostics.py`):", "", "| controller | N | " + " | ".join(names) + " |",
                  "| --- | --- |" + " --- |" * len(names)]
        for r in caused:
            lines.append(f"| {r['controller']} | {r['robots']} | "
                         + " | ".join(f"{r[f'cause_{c}']:.0f}" for c in names) + " |")
    return "\n".join(lines) + "\n"


def side_by_side_markdown(tables: dict[str, list[dict]], paper: bool = True) -> str:
    """One S / C / T % table with a column per (label, N): e.g. seed 100 beside the test family,
    or a table before a change beside the one after. ``tables``: label -> summary rows."""
    ns = sorted({r["robots"] for rows in tables.values() for r in rows})
    ctrls = list(dict.fromkeys(r["controller"] for rows in tables.values() for r in rows))
    by = {(lab, r["controller"], r["robots"]): r for lab, rows in tables.items() for r in rows}
    head = ["controller", "N"] + list(tables) + (["paper"] if paper else [])
    lines = ["| " + " | ".join(head) + " |", "|" + " --- |" * len(head)]
    for c in ctrls:
        for n in ns:
            cells = [_sct(by[(lab, c, n)]) if (lab, c, n) in by else "—" for lab in tables]
            if paper:
                ref = PAPER.get((c, n))
                cells.append(" / ".join(map(str, ref)) if ref else "—")
            lines.append(f"| {c} | {n} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def robustness_markdown(rows: list[dict], command: str | None = None) -> str:
    """Paper Table robustness_results layout: a table per perturbation, a column per level
    (σ [m] or K [steps]), a row per controller; cells "success (paper) / C collision" in %."""
    lines = ["# Robustness (success %, paper in brackets)", ""]
    if command:
        lines += ["Command:", "", f"    {command}", ""]
    for kind in ("noise", "action_delay", "param_delay"):
        sub = sorted((r for r in rows if r.get("perturbation") == kind),
                     key=lambda r: float(r["level"]))
        if not sub:
            continue
        levels = [r["level"] for r in sub]
        lines.append(f"| {kind} | " + " | ".join(str(lv) for lv in levels) + " |")
        lines.append("| --- |" + " --- |" * len(levels))
        cells = []
        for r in sub:
            key = (kind, float(r["level"]) if kind == "noise" else int(r["level"]))
            ref = PAPER_ROBUST.get(key)
            cells.append(f"{r['success']:.0f}" + (f" ({ref})" if ref is not None else "")
                         + f" / C {r['collision']:.0f}")
        lines.append(f"| {sub[0]['controller']} | " + " | ".join(cells) + " |")
        lines.append("")
    return "\n".join(lines) + "\n"


def write_manifest(path, command: str, commit: str, options: dict, wall_s: float) -> None:
    """``manifest.json`` beside a results folder: what made it (command, commit, every option),
    on what machine (OS, CPUs, Python, torch), when (UTC) and in how long [s]."""
    import datetime
    import json
    import os
    import platform

    import torch

    data = {
        "command": command, "commit": commit,
        "options": {k: v for k, v in options.items()},
        "machine": {"platform": platform.platform(), "processor": platform.processor(),
                    "cpus": os.cpu_count(), "python": platform.python_version(),
                    "torch": torch.__version__},
        "date_utc": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "wall_s": round(wall_s, 1),
    }
    Path(path).write_text(json.dumps(data, indent=1, default=str) + "\n")
