"""sims.metrics: distance to the obstacle set as known at each time."""

import numpy as np
import pytest

from jaxguide.voxels import VoxelMap, world_to_index
from sims.metrics import distance_to_known_obstacles


def test_distance_to_known_obstacles_is_brute_force_over_the_known_set():
    """Against a brute-force min over O(t) = occupied AND explored by t, ties in explored times and
    samples before anything is known (inf) included."""
    rng = np.random.default_rng(3)
    occ = rng.random((7, 6, 5)) < 0.2
    te = np.where(rng.random(occ.shape) < 0.7, rng.integers(0, 5, occ.shape).astype(float), np.inf)
    te[occ & (te == 0)] = 1.0  # nothing known before t = 1
    t = np.sort(rng.uniform(0, 6, 200))
    t[:5] = 0.5
    t[50:60] = 2.0  # exactly at an exploration time: known (<= t)
    t = np.sort(t)
    p = rng.uniform(-0.5, 2.5, (200, 3))
    origin, voxel = np.array([-0.2, 0.1, 0.0]), np.array([0.3, 0.4, 0.5])
    got = distance_to_known_obstacles(p, t, occ, te, origin, voxel)
    idx = np.argwhere(occ)
    c = origin + idx * voxel  # VoxelMap: origin is the centre of voxel (0, 0, 0)
    m = VoxelMap(occupied=occ, explored=np.ones_like(occ), origin=origin, voxel=voxel)
    np.testing.assert_array_equal(np.asarray(world_to_index(m, c)), idx)  # the library's own convention
    for i in range(200):
        known = te[tuple(idx.T)] <= t[i]
        want = np.min(np.linalg.norm(c[known] - p[i], axis=1)) if known.any() else np.inf
        assert got[i] == pytest.approx(want, rel=1e-12) if np.isfinite(want) else np.isinf(got[i])
    assert np.all(np.isinf(got[:5]))
    with pytest.raises(ValueError, match="non-decreasing"):
        distance_to_known_obstacles(p, t[::-1], occ, te, origin, voxel)
    with pytest.raises(ValueError, match="map's shape"):
        distance_to_known_obstacles(p, t, occ, te[:-1], origin, voxel)
