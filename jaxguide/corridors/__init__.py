"""Collision-avoidance polytopes (Sect. 3.4.4): Bubble Bath and the MDCA / SFC / IRIS baselines.

All builders return a :class:`Polytope` ``F x <= f`` (world frame) padded to a static number of
planes with ``plane_mask``, exactly what the MPC step takes.
"""

from jaxguide.corridors._common import (
    Ellipsoid,
    ObstaclePoints,
    PaddedObstacles,
    Polytope,
    box_polytope,
    pad_map,
    pyramid_cell,
    velocity_frame,
    window_halfwidth,
)
from jaxguide.corridors.baselines import iris, is_bounded, mdca, mdca_path, polytope_volume, sfc, sfc_path
from jaxguide.corridors.bubble_bath import (
    DEFAULT_CHILDREN,
    BubbleInfo,
    bubble_bath,
    bubble_bath_path,
    bubble_window,
)

__all__ = [
    "BubbleInfo",
    "DEFAULT_CHILDREN",
    "Ellipsoid",
    "ObstaclePoints",
    "PaddedObstacles",
    "Polytope",
    "box_polytope",
    "iris",
    "is_bounded",
    "mdca",
    "mdca_path",
    "pad_map",
    "polytope_volume",
    "sfc",
    "sfc_path",
    "bubble_bath",
    "bubble_bath_path",
    "bubble_window",
    "pyramid_cell",
    "velocity_frame",
    "window_halfwidth",
]
