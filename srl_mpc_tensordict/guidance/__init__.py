"""Guidance: planners that shape a robot's reference (the detour round stopped robots)."""

from .detour import ParkedDetour

__all__ = ["ParkedDetour"]
