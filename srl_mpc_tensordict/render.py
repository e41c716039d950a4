"""Headless (Agg) rendering of one world: polygons coloured by status, goals, trails, ids, plans."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from . import keys as K
from .geometry.polygon import to_world

STATUS_COLORS = {"active": "#1f77b4", "arrived": "#2ca02c", "collided": "#d62728"}


def frame_from_td(td, world: int = 0) -> dict:
    """Extract what one frame needs from an env tensordict (batch ``[B]``) for world ``world``."""
    get = lambda key: td.get(key)[world].detach().cpu()  # noqa: E731
    frame = {
        "state": get(K.STATE).double(), "footprint": get(K.FOOTPRINT).double(),
        "goal": get(K.GOAL).double(), "arrived": get(K.ARRIVED)[..., 0],
        "collided": get(K.COLLIDED)[..., 0],
        "step": int(td.get("step")[world]) if "step" in td.keys() else None,
    }
    if K.PLAN_STATES in td.keys(True):
        frame["plan"] = get(K.PLAN_STATES).double()
    if K.MPC_PARAMS in td.keys(True):
        frame["mpc_params"] = get(K.MPC_PARAMS).double()  # (N, 3) λ = (w_p, w_u, d_safe)
    if "obstacles" in td.keys():
        frame["obstacles"] = td.get(K.OBSTACLE_VERTICES)[world].detach().cpu().double()
    return frame


def render_frame(frame: dict, trails: list[np.ndarray] | None = None, size_m: float = 10.0,
                 dpi: int = 80, title: str | None = None, show_ids: bool = True) -> np.ndarray:
    """Draw one frame; returns an ``(H, W, 3)`` uint8 RGB array."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Polygon

    fig, ax = plt.subplots(figsize=(5, 5), dpi=dpi)
    ax.set_xlim(0, size_m)
    ax.set_ylim(0, size_m)
    ax.set_aspect("equal")
    ax.set_xticks(range(0, int(size_m) + 1, 2))
    ax.set_yticks(range(0, int(size_m) + 1, 2))
    ax.grid(alpha=0.2)
    for o in frame.get("obstacles", []):
        ax.add_patch(Polygon(np.asarray(o), closed=True, color="#555555", alpha=0.8))
    world = to_world(frame["footprint"], frame["state"]).numpy()
    n = world.shape[0]
    for i in range(n):
        status = ("collided" if frame["collided"][i] else "arrived" if frame["arrived"][i]
                  else "active")
        color = STATUS_COLORS[status]
        g = frame["goal"][i].numpy()
        ax.plot(*g, marker="x", color=color, ms=5, alpha=0.6)
        if trails is not None and len(trails[i]) > 1:
            ax.plot(trails[i][:, 0], trails[i][:, 1], color=color, lw=0.8, alpha=0.5)
        ax.add_patch(Polygon(world[i], closed=True, fc=color, ec="k", lw=0.6, alpha=0.75))
        s = frame["state"][i].numpy()
        ax.plot([s[0], s[0] + 0.3 * np.cos(s[2])], [s[1], s[1] + 0.3 * np.sin(s[2])], "k-", lw=0.8)
        if "plan" in frame and status == "active":
            p = frame["plan"][i].numpy()
            ax.plot(p[:, 0], p[:, 1], "-", color="orange", lw=1.2)
        if show_ids:
            ax.text(s[0], s[1], str(i), fontsize=6, ha="center", va="center")
    ax.set_title(title or (f"step {frame['step']}" if frame.get("step") is not None else ""),
                 fontsize=9)
    fig.tight_layout()
    fig.canvas.draw()
    img = np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()
    plt.close(fig)
    return img


def render_frames(frames: list[dict], every: int = 1, **kwargs) -> list[np.ndarray]:
    """Render a list of frames with trails accumulated from the start."""
    hist = [[] for _ in range(frames[0]["state"].shape[0])] if frames else []
    images = []
    for t, fr in enumerate(frames):
        for i, s in enumerate(fr["state"].numpy()):
            hist[i].append(s[:2])
        if t % every == 0 or t == len(frames) - 1:
            images.append(render_frame(fr, [np.array(h) for h in hist], **kwargs))
    return images


def save_gif(rollout, path: str | Path, world: int = 0, every: int = 2, fps: int = 10, **kwargs) -> Path:
    """Write a GIF of a rollout.

    Args:
        rollout: a stacked rollout tensordict (batch ``[B, T]`` as returned by ``env.rollout``) or
            a list of frame dicts (:func:`frame_from_td`).
        path: output file.
        world: which world of the batch to draw.
        every: keep every ``every``-th step.
    """
    import imageio.v2 as imageio

    if isinstance(rollout, list):
        frames = rollout
    else:
        frames = [frame_from_td(rollout[:, t], world) for t in range(rollout.shape[1])]
    images = render_frames(frames, every=every, **kwargs)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    imageio.mimsave(path, images, duration=1000 * every / (fps * every), loop=0)
    return path


def save_png(frame: dict, path: str | Path, **kwargs) -> Path:
    import imageio.v2 as imageio

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    imageio.imwrite(path, render_frame(frame, **kwargs))
    return path


__all__ = ["frame_from_td", "render_frame", "render_frames", "save_gif", "save_png", "torch"]
