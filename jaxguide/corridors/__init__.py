"""Collision-avoidance polytopes (Sect. 3.4.4): Bubble Bath and the MDCA / SFC / IRIS baselines.

All builders return a :class:`Polytope` ``F x <= f`` (world frame) padded to a static number of
planes with ``plane_mask``, exactly what the MPC step takes.
"""

from jaxguide.corridors._common import Ellipsoid, ObstaclePoints, Polytope, box_polytope, pyramid_cell, velocity_frame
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
    "Polytope",
    "box_polytope",
    "bubble_bath",
    "bubble_bath_path",
    "bubble_window",
    "pyramid_cell",
    "velocity_frame",
]
