"""Perception: what the controllers read beyond the raw state (SPEC §8.1).

:class:`Perceiver` computes it; :class:`Perception` is the TorchRL transform that runs it on any
env exposing the raw keys (state, velocity, goal, footprint; optionally start, active /
arrived / collided, obstacle vertices).
"""

from .perceiver import Perceiver, Scene
from .transforms import Perception

__all__ = ["Perceiver", "Perception", "Scene"]
