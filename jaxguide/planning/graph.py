"""The planner's voxel graph: free mask with clearance and the neighbour offsets.

Shared by goal selection (reachability check) and the planners (SPEC, Path planning).  A voxel
is a graph node iff its distance to O exceeds the planner clearance (``jaxguide.clearance``),
so every waypoint lies strictly inside the Bubble Bath polytope built there.
"""

from __future__ import annotations

import functools
import itertools

import numpy as np


@functools.cache
def neighbour_offsets(connectivity: int = 26) -> np.ndarray:
    """Integer offsets int32[K, 3] of the 6-, 18- or 26-neighbourhood, K = connectivity.

    6: faces; 18: faces and edges; 26: faces, edges and corners.  Ordered by (squared length,
    lexicographic offset) so every consumer breaks ties the same way.
    """
    if connectivity not in (6, 18, 26):
        raise ValueError(f"connectivity must be 6, 18 or 26, got {connectivity!r}")
    max_sq = {6: 1, 18: 2, 26: 3}[connectivity]
    offs = [o for o in itertools.product((-1, 0, 1), repeat=3) if 0 < sum(c * c for c in o) <= max_sq]
    offs.sort(key=lambda o: (sum(c * c for c in o), o))
    out = np.array(offs, dtype=np.int32)
    out.setflags(write=False)
    return out


def free_mask(d2, clearance: float):
    """Graph membership bool[nx, ny, nz]: d2(voxel centre, O) > clearance (m).

    Works on NumPy and JAX arrays alike (d2 = inf where O is empty, so every voxel is free).
    """
    return d2 > clearance
