"""Example YAML world files shipped with the package.

    from srl_mpc_tensordict import make_env, worlds

    env = make_env(str(worlds.path("four_way_swap")))

A world file lists ``robots:`` (each ``start: [x, y, theta]``, ``goal: [x, y]`` and
``footprint:``, counter-clockwise convex body-frame vertices) and optional ``obstacles:`` (convex
world-frame parts); see ``envs/scenarios.py`` (``load_world_file``, ``custom_layout``).
"""

from __future__ import annotations

from pathlib import Path

_HERE = Path(__file__).resolve().parent


def names() -> list[str]:
    """The names of the shipped world files (without ``.yaml``), sorted."""
    return sorted(p.stem for p in _HERE.glob("*.yaml"))


def path(name: str) -> Path:
    """The path of the shipped world file ``name`` (with or without the ``.yaml`` suffix).

    Raises:
        FileNotFoundError: no shipped world has that name; the message lists the shipped ones.
    """
    stem = name[:-len(".yaml")] if name.endswith(".yaml") else name
    if stem not in names():
        raise FileNotFoundError(f"no shipped world named {name!r}; shipped: {names()}")
    return _HERE / f"{stem}.yaml"


__all__ = ["names", "path"]
