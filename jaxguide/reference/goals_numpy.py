"""NumPy reference for goal selection: literal recursive Algorithm 3.2 and Algorithm 3.1.

Shares no code with :mod:`jaxguide.goals`.  Counts are plain ``ndarray.sum`` over box slices,
the recursion follows the chapter's Divide procedure, reachability uses connected components
(``scipy.ndimage.label``) instead of a search, and snapping is a brute-force nearest neighbour.

Conventions (the same as the JAX path, SPEC "Goal selection"): a box is [lo, hi) in voxel
indices; Divide splits every axis at lo + floor(n / 2) (an axis of length 1 is not split, so
empty children are dropped); the root divides iff n_explored < mu1 n; a child divides iff
n_explored < mu1 n, n_a >= ceil(2 mu3 / v_a - 1e-9) on every axis, and (n_explored >= mu4 or
n_O >= mu5 n).  O = occupied & explored.
"""

from __future__ import annotations

import math

import numpy as np


def partition_np(occupied, explored, voxel, mu1, mu3, mu4, mu5):
    """Recursive Algorithm 3.2.

    Returns:
        list of partitions ``(level, lo (3,), hi (3,), n, n_explored, n_O)``, in the canonical
        order (level, lo) (the order of the vectorized implementation's node table).
    """
    occupied = np.asarray(occupied, bool)
    explored = np.asarray(explored, bool)
    O = occupied & explored
    voxel = np.broadcast_to(np.asarray(voxel, float), (3,))
    t = [math.ceil(2.0 * float(mu3) / float(v) - 1e-9) for v in voxel]
    out = []

    def counts(lo, hi):
        sl = tuple(slice(a, b) for a, b in zip(lo, hi, strict=True))
        n = int(np.prod([b - a for a, b in zip(lo, hi, strict=True)]))
        return n, int(explored[sl].sum()), int(O[sl].sum())

    def children(lo, hi):
        halves = []
        for a in range(3):
            m = lo[a] + (hi[a] - lo[a]) // 2
            halves.append([(lo[a], m), (m, hi[a])])
        for (x0, x1) in halves[0]:
            for (y0, y1) in halves[1]:
                for (z0, z1) in halves[2]:
                    if x1 > x0 and y1 > y0 and z1 > z0:
                        yield (x0, y0, z0), (x1, y1, z1)

    def divide(lo, hi, level):
        for clo, chi in children(lo, hi):
            n, ne, no = counts(clo, chi)
            size_ok = all(chi[a] - clo[a] >= t[a] for a in range(3))
            if ne < mu1 * n and size_ok and (ne >= mu4 or no >= mu5 * n):
                divide(clo, chi, level + 1)
            else:
                out.append((level + 1, clo, chi, n, ne, no))

    lo0, hi0 = (0, 0, 0), tuple(occupied.shape)
    n, ne, no = counts(lo0, hi0)
    if ne < mu1 * n:
        divide(lo0, hi0, 0)
    else:
        out.append((0, lo0, hi0, n, ne, no))
    out.sort(key=lambda p: (p[0], p[1]))
    return out


def select_goal_np(occupied, explored, origin, voxel, parts, r, v, mu1, mu2, free, v_min=0.05):
    """Algorithm 3.1 on a list of partitions (from :func:`partition_np`).

    Args:
        free: bool[nx, ny, nz] graph voxels (d2 > clearance).

    Returns:
        dict with keys ``status`` ("mapped", "unreachable" or "ok"), ``prox``, ``max`` (indices
        into parts), ``blend`` f[3], ``order`` (candidate indices in trial order), ``chosen``
        (index or None), ``goal`` f[3] (snapped) or None.
    """
    from scipy import ndimage

    origin = np.asarray(origin, float)
    voxel = np.broadcast_to(np.asarray(voxel, float), (3,))
    r = np.asarray(r, float)
    v = np.asarray(v, float)
    qual = [i for i, p in enumerate(parts) if p[4] < mu1 * p[3]]
    if not qual:
        return dict(status="mapped", prox=None, max=None, blend=None, order=[], chosen=None, goal=None)
    bary = {i: origin + (np.array(parts[i][1]) + np.array(parts[i][2]) - 1) / 2.0 * voxel for i in qual}
    speed = float(np.linalg.norm(v))
    ahead = [i for i in qual if speed < v_min or float(np.dot(bary[i] - r, v)) >= 0.0]
    pool = ahead if ahead else qual
    prox = min(pool, key=lambda i: (round(float(np.linalg.norm(bary[i] - r)) / 1e-9), i))
    mx = max(qual, key=lambda i: (parts[i][3] - parts[i][4], -i))
    blend = mu2 * bary[prox] + (1.0 - mu2) * bary[mx]

    def box_dist(i):
        lo = origin + (np.array(parts[i][1]) - 0.5) * voxel
        hi = origin + (np.array(parts[i][2]) - 0.5) * voxel
        gap = np.maximum(np.maximum(lo - blend, blend - hi), 0.0)
        return float(np.sqrt(np.sum(gap * gap)))

    def key(i):
        return round(box_dist(i) / 1e-9), round(float(np.linalg.norm(bary[i] - blend)) / 1e-9), i

    order = sorted(qual, key=key)
    lab, _ = ndimage.label(free, structure=np.ones((3, 3, 3)))
    pts = np.argwhere(free)
    if len(pts) == 0:
        return dict(status="unreachable", prox=prox, max=mx, blend=blend, order=order, chosen=None, goal=None)
    world = origin + pts * voxel
    s = np.floor((r - origin) / voxel + 0.5).astype(int)
    inside = np.all((s >= 0) & (s < np.array(free.shape)))
    if not (inside and free[tuple(s)]):
        s = pts[np.argmin(np.linalg.norm(world - r, axis=1))]
    comp = lab[tuple(s)]
    for i in order:
        # nearest graph voxel to the barycenter, in doubled index units (exact ties -> first in C order)
        c2 = np.array(parts[i][1]) + np.array(parts[i][2]) - 1
        g = pts[np.argmin((((2 * pts - c2) ** 2) * voxel**2).sum(axis=1))]
        if lab[tuple(g)] == comp:
            return dict(status="ok", prox=prox, max=mx, blend=blend, order=order, chosen=i,
                        goal=origin + g * voxel)
    return dict(status="unreachable", prox=prox, max=mx, blend=blend, order=order, chosen=None, goal=None)
