"""A* over the tactical voxel graph (Sect. 3.3.4, (3.2)-(3.5)).

Minimize f = g + h over paths of graph voxels (free voxels farther than the planner clearance
from O), with the cost-to-come g of (3.3), edge u -> v costing kappa(d2(v, O)) ||r_v - r_u|| (or
the biased length (3.6) inside Algorithm 3.3's danger set), and the consistent heuristic (3.4)
h(v) = mu8 ||r_v - goal||.  Because h is consistent no closed node is reopened, and the first
time the goal leaves the queue its cost is optimal.  Ties in f go to the smaller h (deeper node).

The search runs in a numba kernel over the flat padded grid of :mod:`jaxguide.planning._core`.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from jaxguide.params import Params
from jaxguide.planning._core import (
    Grid,
    Path,
    UnreachableGoalError,
    build_grid,
    guarded,
    make_path,
    resolve_endpoints,
    world_inputs,
)

__all__ = ["astar", "astar_grid"]


@njit(cache=True, inline="always")
def _hless(f, h, i, j):
    return f[i] < f[j] or (f[i] == f[j] and h[i] < h[j])


# a 4-ary heap (half the depth of a binary one; the four children share a cache line or two): about
# 20 % less CPU per search than the binary heap on the office and random maps, same keys, same order


@njit(cache=True)
def _up(hf, hh, hnode, pos, i):
    fi, hi, ni = hf[i], hh[i], hnode[i]
    while i > 0:
        p = (i - 1) >> 2
        if fi < hf[p] or (fi == hf[p] and hi < hh[p]):
            hf[i], hh[i], hnode[i] = hf[p], hh[p], hnode[p]
            pos[hnode[i]] = i
            i = p
        else:
            break
    hf[i], hh[i], hnode[i] = fi, hi, ni
    pos[ni] = i


@njit(cache=True)
def _down(hf, hh, hnode, pos, n):
    fi, hi, ni = hf[0], hh[0], hnode[0]
    i = 0
    while True:
        c = 4 * i + 1
        if c >= n:
            break
        b = c
        for j in range(c + 1, min(c + 4, n)):
            if _hless(hf, hh, j, b):
                b = j
        if hf[b] < fi or (hf[b] == fi and hh[b] < hi):
            hf[i], hh[i], hnode[i] = hf[b], hh[b], hnode[b]
            pos[hnode[i]] = i
            i = b
        else:
            break
    hf[i], hh[i], hnode[i] = fi, hi, ni
    pos[ni] = i


@njit(cache=True)
def _astar_kernel(w, danger, offs, ioffs, L, LD, s, t, nyz, nz, vx, vy, vz, mu8):
    """A* with a 4-ary heap whose keys (f, h) are stored in heap order (cache-friendly sifts)."""
    N = w.size
    g = np.full(N, np.inf)
    parent = np.empty(N, np.int32)
    pos = np.empty(N, np.int32)  # valid only while g < inf; -1 once closed
    hf = np.empty(N)
    hh = np.empty(N)
    hnode = np.empty(N, np.int32)
    K = offs.size
    ox = ioffs[:, 0].copy()
    oy = ioffs[:, 1].copy()
    oz = ioffs[:, 2].copy()
    tx = t // nyz
    ty = (t - tx * nyz) // nz
    tz = t - tx * nyz - ty * nz
    sx = s // nyz
    sy = (s - sx * nyz) // nz
    sz = s - sx * nyz - sy * nz
    g[s] = 0.0
    ex, ey, ez = (sx - tx) * vx, (sy - ty) * vy, (sz - tz) * vz
    hf[0] = mu8 * np.sqrt(ex * ex + ey * ey + ez * ez)
    hh[0] = hf[0]
    hnode[0] = s
    pos[s] = 0
    n = 1
    expanded = 0
    found = False
    while n > 0:
        u = hnode[0]
        pos[u] = -1
        n -= 1
        if n > 0:
            hf[0], hh[0], hnode[0] = hf[n], hh[n], hnode[n]
            pos[hnode[0]] = 0
            _down(hf, hh, hnode, pos, n)
        if u == t:
            found = True
            break
        expanded += 1
        gu = g[u]
        du = danger[u]
        ux = u // nyz
        uy = (u - ux * nyz) // nz
        uz = u - ux * nyz - uy * nz
        for k in range(K):
            v = u + offs[k]
            wv = w[v]
            if wv == np.inf:
                continue
            ng = gu + wv * (LD[k] if (du and danger[v]) else L[k])
            if ng < g[v]:
                if g[v] == np.inf:
                    ex = (ux + ox[k] - tx) * vx
                    ey = (uy + oy[k] - ty) * vy
                    ez = (uz + oz[k] - tz) * vz
                    hv = mu8 * np.sqrt(ex * ex + ey * ey + ez * ez)
                    g[v] = ng
                    parent[v] = u
                    hf[n] = ng + hv
                    hh[n] = hv
                    hnode[n] = v
                    pos[v] = n
                    n += 1
                    _up(hf, hh, hnode, pos, n - 1)
                else:
                    i = pos[v]
                    if i < 0:  # closed (only reachable by rounding: h is consistent)
                        continue
                    g[v] = ng
                    parent[v] = u
                    hf[i] = ng + hh[i]
                    _up(hf, hh, hnode, pos, i)
    if not found:
        return np.inf, np.empty(0, np.int64), expanded
    m = 1
    v = t
    while v != s:
        v = parent[v]
        m += 1
    out = np.empty(m, np.int64)
    v = t
    for i in range(m - 1, -1, -1):
        out[i] = v
        v = parent[v]
    return g[t], out, expanded


def astar_grid(grid: Grid, s: int, t: int, status: int = 0) -> Path:
    """A* between padded linear indices s and t of a prepared :class:`Grid`.

    Raises:
        UnreachableGoalError: no path (the error's ``status`` has Status.UNREACHABLE).
    """
    vx, vy, vz = (float(v) for v in grid.voxel)
    nyz, nz = grid.pshape[1] * grid.pshape[2], grid.pshape[2]
    cost, lins, expanded = _astar_kernel(
        grid.w, grid.danger, grid.offs, grid.ioffs, grid.L, grid.LD, s, t, nyz, nz, vx, vy, vz, grid.mu[2]
    )
    if not np.isfinite(cost):
        raise UnreachableGoalError(
            f"goal voxel {tuple(int(i) for i in grid.unlin(t))} is unreachable from start voxel "
            f"{tuple(int(i) for i in grid.unlin(s))} on the graph"
        )
    return make_path(grid, lins, cost, status, expanded)


def astar(
    world,
    start,
    goal,
    params: Params,
    *,
    voxel=None,
    origin=None,
    connectivity: int | None = None,
    danger=None,
    bias_mode: str = "both",
    throw: bool = True,
) -> Path:
    """Optimal tactical path from ``start`` to ``goal`` by A* ((3.2)-(3.5)).

    Args:
        world: a :class:`jaxguide.World` (its distance field; no transform), a VoxelMap (a World
            is built from it: one transform; O = occupied & explored) or a distance field d2
            float[nx, ny, nz] (m, 0 on O, inf where O is empty), used as given.
        start, goal: float[3], world positions (m); each maps to the voxel containing it.
        params: jaxguide.Params (mu6, mu7, mu8, clearance, connectivity, M, M1).
        voxel, origin: float[3] (m), needed with a d2 array (defaults 0.2 m and 0); with a map they
            override the map's own.
        connectivity: 6, 18 or 26 (default ``params.guidance.connectivity``).
        danger: optional bool[nx, ny, nz], Algorithm 3.3's danger set: edges with both ends in it
            use the biased metric (3.6) (see :mod:`jaxguide.planning.safety`).
        bias_mode: ``"both"`` (M), ``"up"`` or ``"down"`` (M1, one-sided).
        throw: raise the PlanningError (default); with False return a failed :class:`Path`
            instead (no waypoints, cost inf, the error's failure bit in ``status``, ``ok`` False).

    Returns:
        :class:`Path` (waypoints float[L, 3] m, indices, cost, status = SOLVED [| START_SNAPPED]).

    Raises:
        OutsideMapError, StartInObstacleError, GoalInObstacleError, GoalOffGraphError,
        UnreachableGoalError (all PlanningError, a ValueError; only with ``throw``); ParameterError
        for bad mu6..mu8 and ValueError for malformed arguments (always).

    Example:
        >>> import numpy as np, jaxguide
        >>> from jaxguide.planning import astar
        >>> d2 = np.full((10, 4, 4), np.inf)
        >>> p = astar(d2, (0.0, 0.2, 0.2), (1.8, 0.2, 0.2), jaxguide.TACTICAL, voxel=0.2)
        >>> len(p), round(p.cost, 6)
        (10, 1.8)
    """
    d2, O, vox, org, _ = world_inputs(world, voxel, origin, params)
    grid = build_grid(d2, O, vox, org, params, connectivity, danger, bias_mode)

    def run():
        s, t, status = resolve_endpoints(grid, start, goal)
        return astar_grid(grid, s, t, status)

    return guarded(throw, run)
