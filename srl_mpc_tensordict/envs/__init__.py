"""TorchRL environments: the polygon crowd env, its scenarios and ``make_env``."""

from __future__ import annotations

from pathlib import Path

from torchrl.envs import Compose, TransformedEnv

from ..perception.transforms import Perception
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
    """The project env: ``TransformedEnv(PolygonCrowdEnv(...), Compose(Perception(...), *transforms))``.

    The simulator writes the raw keys; the :class:`~srl_mpc_tensordict.perception.transforms.Perception`
    transform adds the nominal, the reference with the detour, the GSFs and the policy's
    observation, with the env's formulation, limits and λ space, exactly as it does on a user's
    own env (``ctrl.perception()``).

    Args:
        scenario: a name of ``SCENARIOS``, ``"custom"`` (pass ``robots=[...]``, ``obstacles=[...]``)
            or a path to a YAML world file with the same fields.
        n_robots, num_envs, seed, mode: see :class:`PolygonCrowdEnv`.
        transforms: optional TorchRL transforms appended (e.g. the robustness perturbations).
        **kwargs: ``world``, ``limits``, ``formulation``, ``params``, ``reward``, ``robots``,
            ``obstacles``, ``device``.
    """
    if scenario not in SCENARIOS and (str(scenario).endswith((".yaml", ".yml")) or Path(str(scenario)).is_file()):
        kwargs.update(load_world_file(scenario))
        scenario = "custom"
    env = PolygonCrowdEnv(scenario, n_robots=n_robots, num_envs=num_envs, seed=seed, mode=mode, **kwargs)
    if transforms is None:
        transforms = []
    elif not isinstance(transforms, (list, tuple)):
        transforms = [transforms]
    perception = Perception(env.formulation, env.limits, env.param_space,
                            extent_m=(-1.0, env.world.size_m + 1.0), pad_vertices=env.max_vertices)
    env = TransformedEnv(env, Compose(perception, *transforms))
    env.observation_spec  # noqa: B018 (builds the specs now, and with them the perceiver)
    return env


__all__ = ["PolygonCrowdEnv", "SCENARIOS", "Layout", "WorldConfig", "make_env", "sample_layout"]
