"""Host-side path helpers of the coverage mission (split from :mod:`sims.mission`): the goal map with
excluded partitions, the path's arclength and frontier cuts, the heading, the blocked test."""

from __future__ import annotations

import math

import numpy as np

from jaxguide.voxels import VoxelMap, make_map, world_to_index
from jaxguide.world import World


def _wrap(a):
    return float(a - 2 * math.pi * math.floor((a + math.pi) / (2 * math.pi)))


def _goal_map(world: World, excluded) -> tuple[VoxelMap, np.ndarray]:
    """The map goal selection sees: O unchanged, excluded boxes counted as explored (and d2)."""
    hf = world.host_field()
    m = world.map
    exp = np.array(np.asarray(m.explored), bool)
    for lo, hi in excluded:
        exp[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]] = True
    return make_map(np.asarray(hf.O), exp, origin=hf.origin, voxel=hf.voxel), hf.d2


def _cut(path_w: np.ndarray, max_len_m: float) -> tuple[np.ndarray, bool]:
    """The path's prefix of arclength <= max_len_m (and whether it was cut)."""
    seg = np.linalg.norm(np.diff(path_w, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    if s[-1] <= max_len_m:
        return path_w, False
    n = int(np.searchsorted(s, max_len_m, side="right"))
    return path_w[:max(n, 2)], True


def _frontier(path_w: np.ndarray, safe: np.ndarray, m: VoxelMap) -> tuple[np.ndarray, bool]:
    """The path's prefix before its first waypoint (after the first) outside ``safe`` (and whether cut)."""
    i = np.clip(np.asarray(world_to_index(m, path_w)), 0, np.array(safe.shape) - 1)
    ok_ = safe[tuple(i.T)]
    ok_[0] = True
    bad = np.flatnonzero(~ok_)
    if not len(bad):
        return path_w, False
    return path_w[: bad[0]], True


def _heading(path_w: np.ndarray, r, ahead: float = 0.6):
    """Yaw (rad) toward the first path point >= ``ahead`` m from r horizontally (None if none)."""
    dh = np.linalg.norm(path_w[:, :2] - np.asarray(r)[:2], axis=1)
    j = np.flatnonzero(dh >= ahead)
    if not len(j):
        return None
    d = path_w[j[0]] - np.asarray(r)
    return float(math.atan2(d[1], d[0]))


def _blocked(d2: np.ndarray, m: VoxelMap, waypoints: np.ndarray, clear: float) -> bool:
    i = np.asarray(world_to_index(m, waypoints))
    i = np.clip(i, 0, np.array(d2.shape) - 1)
    return bool((d2[tuple(i.T)] <= clear).any())


def layer_distance(occupied: np.ndarray, origin, voxel, pos: np.ndarray) -> np.ndarray:
    """f[T]: distance (m) from each position f[T, 3] to the nearest occupied voxel centre in its own
    horizontal voxel layer (walls, furniture, stair steps: floors and ceilings are not in a position's
    layer).  One 2-D Euclidean transform per visited layer; inf where the layer holds no occupied voxel."""
    from scipy import ndimage

    occ = np.asarray(occupied, bool)
    vox = np.asarray(voxel, float)
    idx = np.clip(np.round((np.asarray(pos, float) - np.asarray(origin, float)) / vox).astype(int), 0,
                  np.array(occ.shape) - 1)
    out = np.full(len(idx), np.inf)
    for k in np.unique(idx[:, 2]):
        layer = occ[:, :, k]
        if not layer.any():
            continue
        dt = ndimage.distance_transform_edt(~layer, sampling=vox[:2])
        m = idx[:, 2] == k
        out[m] = dt[idx[m, 0], idx[m, 1]]
    return out
