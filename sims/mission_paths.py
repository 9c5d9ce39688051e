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


def seen_access(free: np.ndarray, seen: np.ndarray, start, z_tol: int, near: int = 3) -> np.ndarray | None:
    """bool[nx, ny, nz]: the voxels a goal may lie in to be *seen-accessible* from the UAV's voxel ``start``
    (None when neither ``start`` nor any voxel of ``free & seen`` within ``near`` voxels of it is free:
    no preference then).

    R = the UAV's voxel and the 26-connected components of ``free & seen`` (space the camera has seen,
    with the planner clearance) that come within ``near`` voxels of it (the forward camera does not see
    the UAV's own column); H = the voxels of ``free`` connected to R within their own horizontal layer
    (8-connected in x, y: unseen space that a flight along the layer meets head-on, where the forward
    camera sees walls before reaching them); the result is (R | H) dilated by ``z_tol`` voxels up and
    down, within ``free`` (a goal that far above or below is in the camera's vertical reach, +-fov_v / 2,
    from a distance).  What it leaves out is reached only by climbing or descending through unseen space,
    e.g. a second floor seen from the first through an unseen ceiling (Remark 3.1 counts it free), which
    the forward camera cannot see until the UAV is under it.
    """
    from scipy import ndimage

    free = np.asarray(free, bool)
    s = np.clip(np.asarray(start, int), 0, np.array(free.shape) - 1)
    fs = free & np.asarray(seen, bool)
    lab, _ = ndimage.label(fs, structure=np.ones((3, 3, 3), bool))
    lo, hi = np.maximum(s - near, 0), s + near + 1
    ids = np.unique(lab[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]])
    comp = np.isin(lab, ids[ids > 0])
    comp[tuple(s)] |= free[tuple(s)]
    if not comp.any():
        return None
    acc = comp.copy()
    for k in np.flatnonzero(comp.any(axis=(0, 1))):
        lab2, _ = ndimage.label(free[:, :, k], structure=np.ones((3, 3), bool))
        keep = np.unique(lab2[comp[:, :, k]])
        acc[:, :, k] |= np.isin(lab2, keep[keep > 0])
    if z_tol > 0:
        acc = ndimage.maximum_filter1d(acc, size=2 * int(z_tol) + 1, axis=2, mode="constant", cval=False)
    return acc & free


def goal_voxel(free_pts: np.ndarray, lo, hi, voxel) -> np.ndarray:
    """The voxel :func:`jaxguide.select_goal` snaps a partition's barycentre to: the free voxel nearest
    the centre of the box [lo, hi) (the same formula, so both agree on every partition)."""
    c2 = np.asarray(lo).astype(np.int64) + np.asarray(hi) - 1
    return free_pts[np.argmin((((2 * free_pts - c2) ** 2) * np.asarray(voxel, float) ** 2).sum(axis=1))]
