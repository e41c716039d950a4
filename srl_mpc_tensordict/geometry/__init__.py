"""Geometry layer: convex footprints, support functions, GSFs and collision checks (no TorchRL)."""

from .gsf import (
    GSF,
    compute_gsf,
    convex_shortest_diff,
    nearest_and_contact,
    polygons_from_vertices,
)
from .polygon import (
    circle_gsf,
    circumradius,
    pad_polygons,
    random_polygon,
    rotation_matrix,
    separation_along,
    support_function_circle,
    support_function_polygon,
    to_world,
    validate_polygon,
)

__all__ = [
    "GSF",
    "circle_gsf",
    "circumradius",
    "compute_gsf",
    "convex_shortest_diff",
    "nearest_and_contact",
    "pad_polygons",
    "polygons_from_vertices",
    "random_polygon",
    "rotation_matrix",
    "separation_along",
    "support_function_circle",
    "support_function_polygon",
    "to_world",
    "validate_polygon",
]
