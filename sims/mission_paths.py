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


def _scout(r, head, safe: np.ndarray, d2: np.ndarray, m: VoxelMap, clear: float, length: float = 1.0,
           min_len: float = 0.4) -> np.ndarray | None:
    """A level scouting leg f[n, 3] from r along the yaw ``head`` (rad), at most ``length`` m, through ``safe``
    voxels at more than ``clear`` (m, ``d2``: the World's distance to O) from the known obstacles; None if
    shorter than ``min_len`` m.  The forward camera cannot see the space just above or below the UAV
    (+-fov_v / 2): a path that climbs or descends at once is cut there; a level leg lets the camera see that
    space from a distance, after which the path is flown."""
    if head is None:
        return None
    step = float(np.min(np.asarray(m.voxel, float)))
    s = step * np.arange(1, int(length / step + 1e-9) + 1)
    pts = np.asarray(r, float) + s[:, None] * np.array([math.cos(head), math.sin(head), 0.0])
    i = np.asarray(world_to_index(m, pts))
    inside = ((i >= 0) & (i < np.array(safe.shape))).all(axis=1)
    i = np.clip(i, 0, np.array(safe.shape) - 1)
    ok_ = inside & safe[tuple(i.T)] & (d2[tuple(i.T)] > clear)
    n = int(np.argmin(ok_)) if not ok_.all() else len(ok_)
    if n == 0 or s[n - 1] < min_len - 1e-9:
        return None
    return np.vstack([np.asarray(r, float)[None], pts[:n]])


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


def seen_safe(explored: np.ndarray, occupied: np.ndarray, voxel, radius: float, column: int = 0,
              known_free: np.ndarray | None = None) -> np.ndarray:
    """bool[nx, ny, nz]: the voxels a flown path may enter: no *unseen* voxel within ``radius`` m (a ball) nor
    within ``column`` voxels straight above or below.

    A voxel is *seen* when it is explored or in ``known_free`` (space the UAV's sphere has occupied without a
    collision, and the start's validated clearance ball); an unexplored voxel also counts as seen, as a gap
    between the camera's rays, when more than half of its in-grid 26-neighbours are seen and none is a known
    obstacle (O = occupied & explored).  The stop-26 collisions met unexplored occupied voxels that the
    former one-neighbour tolerance passed: one with 13 explored neighbours, 2 of them known O, 0.3 m beside a
    climbing UAV (outside the path voxel's column), one with 3, 0.4 m below a descending UAV.  The ball keeps the
    UAV's sphere and its tracking error out of unseen voxels beside the path, the column the sphere out of
    unseen floors and ceilings, which the forward camera sees only from a distance.  Distances are between
    voxel centres, ``radius`` inclusive; outside the grid is not unseen.  Only the explored part of the true
    ``occupied`` is read.
    """
    from scipy import ndimage

    e = np.asarray(explored, bool)
    shapes = {np.shape(occupied), None if known_free is None else np.shape(known_free)} - {None}
    if e.ndim != 3 or shapes != {e.shape} or radius < 0 or column < 0:
        raise ValueError(f"seen_safe: explored, occupied (and known_free) must be bool[nx, ny, nz] of one shape "
                         f"(got {e.shape}, {sorted(shapes)}), radius >= 0 m and column >= 0 voxels "
                         f"(got {radius}, {column})")
    k = np.asarray(occupied, bool) & e
    seen = e if known_free is None else e | np.asarray(known_free, bool)
    cube = np.ones((3, 3, 3), np.int32)
    cube[1, 1, 1] = 0
    n_seen = ndimage.convolve(seen.astype(np.int32), cube, mode="constant", cval=0)
    n_grid = ndimage.convolve(np.ones(e.shape, np.int32), cube, mode="constant", cval=0)
    near_k = ndimage.binary_dilation(k, structure=np.ones((3, 3, 3), bool))
    unseen = ~seen & ((2 * n_seen <= n_grid) | near_k)
    if not unseen.any():
        return np.ones(e.shape, bool)
    d = ndimage.distance_transform_edt(~unseen, sampling=np.broadcast_to(np.asarray(voxel, float), (3,)))
    safe = d > float(radius) + 1e-9
    if column > 0:  # the former rule: each voxel of the column explored, known free or next to one of those
        loose = ~ndimage.binary_dilation(seen, structure=np.ones((3, 3, 3), bool))
        safe &= ndimage.minimum_filter1d(~loose, size=2 * int(column) + 1, axis=2, mode="constant", cval=True)
    return safe


def mark_sphere(mask: np.ndarray, origin, voxel, points: np.ndarray, radius: float, strict: bool = False,
                boxes: bool = False):
    """Set ``mask`` (in place) at every voxel whose centre (``boxes``: whose box) lies within ``radius`` m of one
    of ``points`` (f[n, 3] m; ``strict``: closer than ``radius``).  Voxel centres are at origin + index * voxel
    (VoxelMap), boxes the voxel-sized cubes around them."""
    vox = np.broadcast_to(np.asarray(voxel, float), (3,))
    pts = np.asarray(points, float).reshape(-1, 3)
    if not len(pts) or radius < 0 or (strict and radius == 0):  # an empty ball (radius**2 would not say so)
        return mask
    reach = np.ceil(radius / vox).astype(int) + 1
    off = np.stack(np.meshgrid(*[np.arange(-r, r + 1) for r in reach], indexing="ij"), -1).reshape(-1, 3)
    base = np.round((pts - np.asarray(origin, float)) / vox).astype(int)
    idx = (base[:, None, :] + off[None]).reshape(-1, 3)
    gap = np.abs((idx * vox + np.asarray(origin, float)) - np.repeat(pts, len(off), axis=0))
    if boxes:  # distance from the point to the box: per axis, beyond the half-voxel
        gap = np.maximum(gap - vox / 2, 0.0)
    d2 = (gap**2).sum(axis=1)
    inside = (d2 < radius**2) if strict else (d2 <= radius**2 + 1e-12)
    inside &= ((idx >= 0) & (idx < np.array(mask.shape))).all(axis=1)
    idx = idx[inside]
    mask[idx[:, 0], idx[:, 1], idx[:, 2]] = True
    return mask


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
