"""Plots of evaluation results (Agg): outcome bars (paper fig. baseline_comparison), success vs N."""

from __future__ import annotations

from pathlib import Path

from .tables import PAPER_ROBUST


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(plt, fig, path: str | Path, dpi: int = 120) -> Path:
    """Lay out, write and close ``fig``; returns the path."""
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
    return path


def outcome_bars(rows: list[dict], path: str | Path) -> Path:
    """Stacked success / collision / timeout bars per controller, one panel per N."""
    plt = _plt()
    ns = sorted({r["robots"] for r in rows})
    ctrls = list(dict.fromkeys(r["controller"] for r in rows))
    fig, axes = plt.subplots(1, len(ns), figsize=(3.2 * len(ns), 3.2), sharey=True, squeeze=False)
    for ax, n in zip(axes[0], ns):
        sub = {r["controller"]: r for r in rows if r["robots"] == n}
        x = range(len(ctrls))
        s = [sub.get(c, {}).get("success", 0) for c in ctrls]
        c_ = [sub.get(c, {}).get("collision", 0) for c in ctrls]
        t = [sub.get(c, {}).get("timeout", 0) for c in ctrls]
        ax.bar(x, s, color="#2ca02c", label="success")
        ax.bar(x, c_, bottom=s, color="#d62728", label="collision")
        ax.bar(x, t, bottom=[a + b for a, b in zip(s, c_)], color="#ff7f0e", label="timeout")
        ax.set_xticks(list(x), ctrls, rotation=45, ha="right", fontsize=7)
        ax.set_title(f"N = {n}", fontsize=9)
    axes[0][0].set_ylabel("%")
    axes[0][-1].legend(fontsize=7, loc="lower right")
    return _save(plt, fig, path)


def success_vs_n(rows: list[dict], path: str | Path) -> Path:
    plt = _plt()
    fig, ax = plt.subplots(figsize=(4.5, 3.2))
    for c in dict.fromkeys(r["controller"] for r in rows):
        sub = sorted((r for r in rows if r["controller"] == c), key=lambda r: r["robots"])
        ax.plot([r["robots"] for r in sub], [r["success"] for r in sub], "o-", label=c)
    ax.set_xlabel("robots N")
    ax.set_ylabel("success %")
    ax.set_ylim(-2, 102)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    return _save(plt, fig, path)


def success_vs_level(rows: list[dict], path: str | Path) -> Path:
    """Robustness: success vs level, one panel per perturbation, the paper's srl_mpc (dashed)."""

    plt = _plt()
    kinds = list(dict.fromkeys(r["perturbation"] for r in rows))
    fig, axes = plt.subplots(1, len(kinds), figsize=(3.4 * len(kinds), 3.0), squeeze=False)
    for ax, kind in zip(axes[0], kinds):
        sub = sorted((r for r in rows if r["perturbation"] == kind), key=lambda r: float(r["level"]))
        ax.plot([float(r["level"]) for r in sub], [r["success"] for r in sub], "o-",
                label=sub[0]["controller"])
        paper = sorted((lv, s) for (k, lv), s in PAPER_ROBUST.items() if k == kind)
        ax.plot([lv for lv, _ in paper], [s for _, s in paper], "k--", lw=1, alpha=0.6,
                label="paper srl_mpc")
        ax.legend(fontsize=7)
        ax.set_title(kind, fontsize=9)
        ax.set_ylim(-2, 102)
        ax.set_xlabel("σ [m]" if kind == "noise" else "K [steps]")
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel("success %")
    return _save(plt, fig, path)


def lambda_over_episode(frames: list[dict], path: str | Path, title: str = "") -> Path | None:
    """λ = (w_p, w_u, d_safe) of every robot over one recorded episode (one panel each; a line
    per robot, drawn until it arrives or stops), from frames with ``mpc_params`` (N, 3). None when
    the frames carry no λ (controllers without an MPC)."""
    import numpy as np

    if not frames or "mpc_params" not in frames[0]:
        return None
    plt = _plt()
    lam = np.stack([f["mpc_params"].numpy() for f in frames])  # (T, N, 3)
    done = np.stack([(f["arrived"] | f["collided"]).numpy() for f in frames])  # (T, N)
    t = np.arange(len(frames)) * 0.1
    fig, axes = plt.subplots(1, 3, figsize=(11, 3.0))
    for k, (ax, name) in enumerate(zip(axes, ("w_p", "w_u", "d_safe [m]"))):
        for i in range(lam.shape[1]):
            y = np.where(done[:, i], np.nan, lam[:, i, k])
            ax.plot(t, y, lw=0.8, alpha=0.7)
        ax.set_xlabel("t [s]")
        ax.set_title(name, fontsize=9)
        ax.grid(alpha=0.3)
        if k < 2:
            ax.set_yscale("log")
    if title:
        fig.suptitle(title, fontsize=9)
    return _save(plt, fig, path, dpi=110)
