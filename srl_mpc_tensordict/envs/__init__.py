"""TorchRL environments: the polygon crowd env, its scenarios and ``make_env``."""

from __future__ import annotations

from pathlib import Path

from .crowd_env import PolygonCrowdEnv
from .scenarios import SCENARIOS, Layout, WorldConfig, load_world_file, sample_layout


def make_env(
    scenario: str = "random_polygon",
    n_robots: int = 15,
    num_envs: int = 1,
    seed: int = 0,
    mode: str = "evaluation",
    transforms=None,
    **kwargs,
):
    """Build a :class:`PolygonCrowdEnv` (GSFs, nominal and reference included) as a ``TransformedEnv``.

    Args:
        scenario: a name of ``SCENARIOS``, ``"custom"`` (pass ``robots=[...]``, ``obstacles=[...]``)
            or a path to a YAML world file with the same fields.
        n_robots, num_envs, seed, mode: see :class:`PolygonCrowdEnv`.
        transforms: optional TorchRL transforms appended (e.g. the robustness perturbations).
        **kwargs: ``world``, ``limits``, ``formulation``, ``params``, ``reward``, ``robots``,
            ``obstacles``, ``device``.
    """
    from torchrl.envs import Compose, TransformedEnv

    if scenario not in SCENARIOS and (str(scenario).endswith((".yaml", ".yml")) or Path(str(scenario)).is_file()):
        kwargs.update(load_world_file(scenario))
        scenario = "custom"
    env = PolygonCrowdEnv(scenario, n_robots=n_robots, num_envs=num_envs, seed=seed, mode=mode, **kwargs)
    if transforms is None:
        transforms = []
    elif not isinstance(transforms, (list, tuple)):
        transforms = [transforms]
    return TransformedEnv(env, Compose(*transforms))


__all__ = ["PolygonCrowdEnv", "SCENARIOS", "Layout", "WorldConfig", "make_env", "sample_layout"]
