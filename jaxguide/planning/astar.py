"""A* over the tactical voxel graph (Sect. 3.3.4, (3.2)-(3.5)).

Minimize f = g + h over paths of graph voxels (free voxels farther than the planner clearance
from O), with the cost-to-come g of (3.3), edge u -> v costing kappa(d2(v, O)) ||r_v - r_u|| (or
the biased length (3.6) inside Algorithm 3.3's danger set).

Heuristic: h(v) = mu8 D(v, goal), D the length of a shortest lattice path of the neighbourhood in
metres: for 26-connectivity and cubic voxels of edge e the "3D octile" distance e (a + (sqrt 2 - 1)
b + (sqrt 3 - sqrt 2) c), with a >= b >= c the sorted |voxel steps| to the goal (c cube diagonals,
b - c face diagonals, a - b axis steps); for 6-connectivity the Manhattan distance sum |d_i| e_i
(any voxels); otherwise (18-connectivity, 26 with non-cubic voxels) the Euclidean distance of (3.4).
Each is consistent: every edge costs w L >= mu8 L (w = kappa >= mu8, and the biased length LD >= L,
M, M1 >= 1), and D(u) <= L(u, v) + D(v) (D is a shortest-path distance of a lattice whose edges are
the graph's, with their plain lengths).  D >= the Euclidean distance, so it expands fewer nodes
than (3.4) (4x fewer on the office map) and the cost stays optimal: no closed node is reopened and
the first time the goal leaves the queue its cost is optimal.

Frontier: buckets of width ``BUCKET_WIDTH`` x the shortest edge length on the key f (bucket index
floor(f / width), monotone in f).  With h consistent the popped f never decreases, so only the
current bucket is ordered: an exact D-ary heap on (f, h), ties in f going to the smaller h (the
deeper node), ties in both in heap order; later buckets are unsorted lists in a circular array
(entries of a later lap stay in their list when it is scanned).  An entry pushed below the current
bucket (by rounding) joins the heap, where it is the minimum.  Pops therefore follow the same
(f, h) order as one heap over everything.  Lazy deletion: a better g pushes a new entry; dead
entries (closed node, or f no longer g + h) are dropped when popped, when a list is scanned, and
when a full heap or pool is compacted.  One state byte per voxel (new, open, closed or off the
graph) is the only array a neighbour test reads before the edge cost; g and h are read for open
nodes only.  Measured against dijkstra3d's A* on the same weights: ``benchmarks/planners.py
--astar-only`` (``results/planners_astar.jsonl``).

The search runs in a numba kernel over the flat padded grid of :mod:`jaxguide.planning._core`.
"""

from __future__ import annotations

import math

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


# heuristic modes (see the module docstring)
H_EUCLID, H_OCTILE, H_MANHATTAN = 0, 1, 2
C1, C2 = math.sqrt(2.0) - 1.0, math.sqrt(3.0) - math.sqrt(2.0)
D = 4  # heap arity: half the depth of a binary heap, the four children share a cache line or two


def heuristic_mode(grid: Grid) -> int:
    """The tightest consistent heuristic for the grid's neighbourhood and voxels (module docstring)."""
    K = grid.offs.size
    if K == 6:
        return H_MANHATTAN
    if K == 26 and grid.voxel[0] == grid.voxel[1] == grid.voxel[2]:
        return H_OCTILE
    return H_EUCLID


@njit(cache=True, inline="always")
def _h(mode, dx, dy, dz, vx, vy, vz, mu8):
    """h = mu8 * D for the integer offset (dx, dy, dz) to the goal."""
    if mode == H_OCTILE:
        a, b, c = abs(dx), abs(dy), abs(dz)
        if a < b:
            a, b = b, a
        if b < c:
            b, c = c, b
            if a < b:
                a, b = b, a
        return mu8 * vx * (a + C1 * b + C2 * c)
    if mode == H_MANHATTAN:
        return mu8 * (abs(dx) * vx + abs(dy) * vy + abs(dz) * vz)
    ex, ey, ez = dx * vx, dy * vy, dz * vz
    return mu8 * np.sqrt(ex * ex + ey * ey + ez * ez)


@njit(cache=True, inline="always")
def _sift_down(af, an, H, i, n):
    """Heap order (f, then h = H[node]) restored below slot i of the n-entry heap af/an."""
    fi, ni = af[i], an[i]
    hi = H[ni]
    while True:
        c = D * i + 1
        if c >= n:
            break
        b = c
        for j in range(c + 1, min(c + D, n)):
            if af[j] < af[b] or (af[j] == af[b] and H[an[j]] < H[an[b]]):
                b = j
        if af[b] < fi or (af[b] == fi and H[an[b]] < hi):
            af[i], an[i] = af[b], an[b]
            i = b
        else:
            break
    af[i], an[i] = fi, ni


@njit(cache=True, inline="always")
def _heapify(af, an, H, n):
    for r in range((n - 2) // D, -1, -1):
        _sift_down(af, an, H, r, n)


@njit(cache=True, inline="always")
def _live(f, x, g, H, state):
    """An entry (f, x) is live iff x is not closed and f is its current key (pushes strictly lower g)."""
    return state[x] != 2 and f == g[x] + H[x]


@njit(cache=True)
def _astar_kernel(w, danger, offs, ioffs, L, LD, s, t, nyz, nz, vx, vy, vz, mu8, mode, invd, B, A, P):
    """A* with a bucketed frontier; returns (cost, path lins, expanded, compactions).

    invd: 1 / bucket width; B: bucket count (a power of two); A, P: capacities of the current bucket's
    heap and of the pool of future entries; expanded = -1 if live entries overflow one of them (the
    number of graph nodes + 1 is always enough).
    """
    N = w.size
    g = np.empty(N)  # read only where state > 0
    H = np.empty(N)  # h of every node reached
    parent = np.empty(N, np.int32)
    state = np.empty(N, np.uint8)  # 0 new, 1 open, 2 closed or off the graph: one byte per neighbour test
    for i in range(N):
        state[i] = 2 if w[i] == np.inf else 0
    af = np.empty(A)  # the current bucket: an exact (f, h) D-ary heap, lazy deletion
    an = np.empty(A, np.int32)
    pf = np.empty(P)  # future buckets: singly linked lists of pool entries (f, node)
    pn = np.empty(P, np.int32)
    pnext = np.empty(P, np.int32)
    head = np.full(B, -1, np.int32)
    mask = B - 1
    free, top, nfut, compactions = -1, 0, 0, 0  # pool: free list, bump pointer, entries in use
    K = offs.size
    ox, oy, oz = ioffs[:, 0].copy(), ioffs[:, 1].copy(), ioffs[:, 2].copy()
    tx = t // nyz
    ty = (t - tx * nyz) // nz
    tz = t - tx * nyz - ty * nz
    sx = s // nyz
    sy = (s - sx * nyz) // nz
    sz = s - sx * nyz - sy * nz
    g[s] = 0.0
    if state[s] == 0:
        state[s] = 1
    H[s] = _h(mode, sx - tx, sy - ty, sz - tz, vx, vy, vz, mu8)
    af[0], an[0] = H[s], s
    n = 1
    cb = np.int64(H[s] * invd)  # the current bucket's index: floor(f / width)
    expanded = 0
    rnyz, rnz = 1.0 / nyz, 1.0 / nz  # coordinates by multiplication, not integer division
    found = False
    while True:
        if n == 0:  # the next non-empty bucket: its live entries of this index go to the heap
            while n == 0 and nfut > 0:
                cb += 1
                sl = cb & mask
                q = head[sl]
                head[sl] = -1
                while q >= 0:
                    nq = pnext[q]
                    x, fq = pn[q], pf[q]
                    keep = False
                    if _live(fq, x, g, H, state):
                        if np.int64(fq * invd) == cb:
                            af[n], an[n] = fq, x
                            n += 1
                        else:  # a later lap of the circular bucket array
                            keep = True
                    if keep:
                        pnext[q] = head[sl]
                        head[sl] = q
                    else:
                        pnext[q] = free
                        free = q
                        nfut -= 1
                    q = nq
            if n == 0:
                break
            _heapify(af, an, H, n)
        u = an[0]
        n -= 1
        if n > 0:
            af[0], an[0] = af[n], an[n]
            _sift_down(af, an, H, 0, n)
        if state[u] == 2:
            continue
        state[u] = 2
        if u == t:
            found = True
            break
        expanded += 1
        gu = g[u]
        du = danger[u]
        ux = np.int64((u + 0.5) * rnyz)  # exact: u / nyz is >= 0.5 / nyz from an integer
        r = u - ux * nyz
        uy = np.int64((r + 0.5) * rnz)
        uz = r - uy * nz
        for k in range(K):
            v = u + offs[k]
            sv = state[v]
            if sv == 2:  # off the graph, or closed (an improvement only by rounding: h is consistent)
                continue
            ng = gu + w[v] * (LD[k] if (du and danger[v]) else L[k])
            if sv == 0:
                hv = _h(mode, ux + ox[k] - tx, uy + oy[k] - ty, uz + oz[k] - tz, vx, vy, vz, mu8)
                H[v] = hv
                state[v] = 1
            else:
                if not ng < g[v]:
                    continue
                hv = H[v]
            g[v] = ng
            parent[v] = u
            fv = ng + hv
            bv = np.int64(fv * invd)
            if bv <= cb:  # into the heap (bv < cb only by rounding: it is the minimum then)
                if n == A:  # drop dead entries (live ones < the graph's node count <= A)
                    m = 0
                    for q in range(n):
                        if _live(af[q], an[q], g, H, state):
                            af[m], an[m] = af[q], an[q]
                            m += 1
                    n = m
                    _heapify(af, an, H, n)
                    compactions += 1
                    if n == A:
                        return np.inf, np.empty(0, np.int64), -1, compactions
                i = n
                n += 1
                while i > 0:
                    p = (i - 1) // D
                    if fv < af[p] or (fv == af[p] and hv < H[an[p]]):
                        af[i], an[i] = af[p], an[p]
                        i = p
                    else:
                        break
                af[i], an[i] = fv, v
            else:  # into bucket bv's list
                if free < 0 and top == P:  # drop dead entries from every list
                    for sl in range(B):
                        q = head[sl]
                        head[sl] = -1
                        while q >= 0:
                            nq = pnext[q]
                            if _live(pf[q], pn[q], g, H, state):
                                pnext[q] = head[sl]
                                head[sl] = q
                            else:
                                pnext[q] = free
                                free = q
                                nfut -= 1
                            q = nq
                    compactions += 1
                    if free < 0:
                        return np.inf, np.empty(0, np.int64), -1, compactions
                if free >= 0:
                    q = free
                    free = pnext[q]
                else:
                    q = top
                    top += 1
                pf[q], pn[q] = fv, v
                sl = bv & mask
                pnext[q] = head[sl]
                head[sl] = q
                nfut += 1
    if not found:
        return np.inf, np.empty(0, np.int64), expanded, compactions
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
    return g[t], out, expanded, compactions


#: bucket width / the shortest edge length (measured on the office and random maps: 0.05-1 all beat
#: one heap on the 300k map, 0.05-0.1 by a few % more than 0.2-0.5, on the office searches too)
BUCKET_WIDTH = 0.1


def search(grid: Grid, s: int, t: int, *, width: float = BUCKET_WIDTH, capacity: int | None = None,
           buckets: int | None = None):
    """The raw kernel on a prepared grid: (cost, path lins, expanded, compactions).

    ``capacity`` (default: the padded grid's voxel count + 1, always enough) bounds the heap and the
    pool, ``buckets`` (a power of two) overrides the bucket count; tests lower both to exercise the
    compactions and the entries of a later lap.  expanded = -1: the capacity was too small.
    """
    vx, vy, vz = (float(v) for v in grid.voxel)
    nyz, nz = grid.pshape[1] * grid.pshape[2], grid.pshape[2]
    lmin = float(grid.L.min())
    cmax = float(max(grid.L.max(), grid.LD.max()))  # w <= 1: f of a push <= popped f + 2 cmax
    delta = width * lmin
    B = 1 << max(1, math.ceil(math.log2(2.0 * cmax / delta + 3.0))) if buckets is None else int(buckets)
    if B < 1 or B & (B - 1):
        raise ValueError(f"buckets must be a power of two, got {B}")
    cap = grid.w.size + 1 if capacity is None else int(capacity)
    return _astar_kernel(grid.w, grid.danger, grid.offs, grid.ioffs, grid.L, grid.LD, s, t, nyz, nz, vx, vy, vz,
                         grid.mu[2], heuristic_mode(grid), 1.0 / delta, B, cap, cap)


def astar_grid(grid: Grid, s: int, t: int, status: int = 0) -> Path:
    """A* between padded linear indices s and t of a prepared :class:`Grid`.

    Raises:
        UnreachableGoalError: no path (the error's ``status`` has Status.UNREACHABLE).
    """
    cost, lins, expanded, _ = search(grid, s, t)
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

