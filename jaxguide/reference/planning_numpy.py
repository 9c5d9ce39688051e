"""Pure-Python / SciPy references for the planners (tests and benchmarks; independent of jaxguide.planning).

Independent of the numba kernels: an explicit dict graph over voxel tuples built with plain
loops, Dijkstra with ``heapq``, and the same graph as a scipy.sparse matrix for
``scipy.sparse.csgraph.dijkstra``.  Costs follow (3.3), (3.5) (erratum 1) and (3.6).
"""

from __future__ import annotations

import heapq
import itertools
import math

import numpy as np
import scipy.sparse as sp


def _kappa(a, mu6, mu7, mu8):
    if mu6 <= a <= mu7:
        return mu8 + 0.5 * (1 - mu8) * (1 + math.cos(2 * math.pi * (a - mu6) / (mu7 - mu6)))
    return 1.0


def _offsets(connectivity):
    m = {6: 1, 18: 2, 26: 3}[connectivity]
    return [o for o in itertools.product((-1, 0, 1), repeat=3) if 0 < sum(c * c for c in o) <= m]


def _length(o, voxel, danger_edge, M, mode, M1):
    dx, dy, dz = (o[i] * voxel[i] for i in range(3))
    mz = 1.0
    if danger_edge:
        if mode == "both":
            mz = M
        elif mode == "up" and dz > 0:
            mz = M1
        elif mode == "down" and dz < 0:
            mz = M1
    return math.sqrt(dx * dx + dy * dy + mz * dz * dz)


def dict_graph(d2, voxel, clearance, mu6, mu7, mu8, connectivity=26, danger=None, M=1.0, mode="both", M1=1.0):
    """{node: [(neighbour, cost), ...]} over voxels with d2 > clearance."""
    d2 = np.asarray(d2, float)
    nx, ny, nz = d2.shape
    nodes = {(i, j, k) for i in range(nx) for j in range(ny) for k in range(nz) if d2[i, j, k] > clearance}
    G = {}
    for u in nodes:
        out = []
        for o in _offsets(connectivity):
            v = (u[0] + o[0], u[1] + o[1], u[2] + o[2])
            if v not in nodes:
                continue
            de = danger is not None and bool(danger[u]) and bool(danger[v])
            out.append((v, _kappa(float(d2[v]), mu6, mu7, mu8) * _length(o, voxel, de, M, mode, M1)))
        G[u] = out
    return G


def dijkstra(G, s, t):
    """(cost, path) from s to t in dict graph G, (inf, []) when unreachable."""
    dist = {s: 0.0}
    prev = {}
    pq = [(0.0, s)]
    done = set()
    while pq:
        d, u = heapq.heappop(pq)
        if u in done:
            continue
        done.add(u)
        if u == t:
            break
        for v, c in G[u]:
            nd = d + c
            if nd < dist.get(v, math.inf):
                dist[v] = nd
                prev[v] = u
                heapq.heappush(pq, (nd, v))
    if t not in done:
        return math.inf, []
    path = [t]
    while path[-1] != s:
        path.append(prev[path[-1]])
    return dist[t], path[::-1]


def csgraph_matrix(d2, voxel, clearance, mu6, mu7, mu8, connectivity=26, danger=None, M=1.0, mode="both", M1=1.0):
    """The same graph as a scipy.sparse CSR matrix over C-order voxel indices (vectorized NumPy)."""
    d2 = np.asarray(d2, float)
    shape = d2.shape
    n = d2.size
    member = d2 > clearance
    kap = np.where((d2 >= mu6) & (d2 <= mu7),
                   mu8 + 0.5 * (1 - mu8) * (1 + np.cos(2 * np.pi * (np.where(np.isfinite(d2), d2, 0) - mu6)
                                                       / (mu7 - mu6))), 1.0)
    idx = np.indices(shape).reshape(3, -1).T
    rows, cols, vals = [], [], []
    dg = np.zeros(shape, bool) if danger is None else np.asarray(danger, bool)
    for o in _offsets(connectivity):
        v = idx + np.array(o)
        ok = np.all((v >= 0) & (v < np.array(shape)), axis=1)
        u_i, v_i = idx[ok], v[ok]
        uf = np.ravel_multi_index(u_i.T, shape)
        vf = np.ravel_multi_index(v_i.T, shape)
        keep = member.ravel()[uf] & member.ravel()[vf]
        uf, vf = uf[keep], vf[keep]
        de = dg.ravel()[uf] & dg.ravel()[vf]
        lp = _length(o, voxel, False, M, mode, M1)
        ld = _length(o, voxel, True, M, mode, M1)
        rows.append(uf)
        cols.append(vf)
        vals.append(kap.ravel()[vf] * np.where(de, ld, lp))
    A = sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(n, n))
    return A


def path_cost(d2, voxel, path_idx, mu6, mu7, mu8, danger=None, M=1.0, mode="both", M1=1.0):
    """Cost (3.3) of a voxel path int[L, 3] evaluated directly."""
    total = 0.0
    for a, b in zip(path_idx[:-1], path_idx[1:], strict=True):
        o = tuple(int(x) for x in (np.asarray(b) - np.asarray(a)))
        de = danger is not None and bool(danger[tuple(a)]) and bool(danger[tuple(b)])
        total += _kappa(float(d2[tuple(b)]), mu6, mu7, mu8) * _length(o, voxel, de, M, mode, M1)
    return total
