r"""Goal selection: the octree partition of Algorithm 3.2, vectorized, and Algorithm 3.1 with (3.1).

Partition (SPEC, Goal selection).  P0 is the whole grid.  Boxes are [lo, hi) in voxel indices;
a box splits every axis at lo + floor(n_a / 2) (so an axis of length 1 is not split and the
empty child is dropped).  Because the split of an axis depends only on the parent's interval on
that axis, the nodes of level L form a fixed (2^L)^3 grid whose cuts along each axis are known
from the grid shape alone.  The recursive algorithm is therefore equivalent to:

1. count every node of every level L = 0..D: a 3-D summed-area table is built on the *cut grid*
   of the deepest level (prefix sums along one axis, sampled at the cuts, then the next axis),
   and each level's counts are 8-term differences of a strided view of it;
2. evaluate the division rule on all nodes at once (root: n_e < mu1 n; child: n_e < mu1 n, and
   n_a >= ceil(2 mu3 / v_a - 1e-9) on every axis, and (n_e >= mu4 or n_O >= mu5 n));
3. a node is *live* iff all its ancestors divided; the partitions are the live, non-empty nodes
   that do not divide.

D is static.  The default D is the depth at which no node can pass the size test for any mu3
(> voxel / 2), so the result is exact for every (mu1, mu3, mu4, mu5); a smaller ``max_depth``
(see :func:`depth_for`) is exact for mu3 >= the mu3 it was computed for, and ``truncated`` reports
when a live node at depth D would still have divided.  The counts (:class:`CountTable`) do not
depend on the mus, so one table serves a whole vmapped parameter sweep.

Goal (Algorithm 3.1).  Qualifying partitions have n_e < mu1 n.  P_prox is the qualifying partition
whose barycenter is nearest to the UAV among those ahead of it ((b - r) . v >= 0, all of them when
|v| < v_min or none is ahead); P_max has the most unexplored voxels (erratum 17).  The blended
point (3.1) is p = mu2 b_prox + (1 - mu2) b_max; candidates are tried in order of the distance
from p to their box (0 for the box containing p), then of the distance from p to their barycenter;
each barycenter is snapped to the nearest graph voxel (``planning/graph.py``: d2 > clearance)
and accepted if a greedy best-first search on the graph reaches it from the UAV's voxel.  Ties in
distances are broken at 1e-9 m, then by node index (level, then C order).
"""

from __future__ import annotations

import functools
import heapq
import math
from dataclasses import dataclass
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numba
import numpy as np

from jaxguide import voxels
from jaxguide.planning.graph import free_mask, neighbour_offsets
from jaxguide.status import Status
from jaxguide.voxels import VoxelMap, check_map

__all__ = [
    "CountTable",
    "Partition",
    "Goal",
    "depth_for",
    "counts_table",
    "leaves_from_counts",
    "partition",
    "node_boxes",
    "partition_boxes",
    "rank_goals",
    "select_goal",
    "greedy_reachable",
    "check_mus",
    "flat",
]

_TIE = 1e-9  # distances equal within this (m) are ties


# ----------------------------------------------------------------------------------------------
# static geometry of the node grid


@functools.lru_cache(maxsize=64)
def _cuts(n: int, depth: int) -> tuple[np.ndarray, ...]:
    """Cut positions per level along one axis of length n: cuts[L] int[2^L + 1]."""
    out = [np.array([0, n], np.int64)]
    for _ in range(depth):
        c = out[-1]
        mid = c[:-1] + (c[1:] - c[:-1]) // 2
        nxt = np.empty(2 * len(c) - 1, np.int64)
        nxt[0::2], nxt[1::2] = c, mid
        out.append(nxt)
    for c in out:
        c.setflags(write=False)
    return tuple(out)


def depth_for(shape, voxel=None, mu3_min=None) -> int:
    """Static octree depth D: the first level at which no node can pass the size test.

    Args:
        shape: grid shape (nx, ny, nz).
        voxel: voxel edges (m); needed with ``mu3_min``.
        mu3_min: the smallest mu3 (m) the partition will be evaluated with; None for any mu3
            (size threshold 2 voxels), which is exact for every admissible mu3.

    Returns:
        D >= 1, such that nodes of level D never divide.
    """
    shape = tuple(int(s) for s in shape)
    if mu3_min is None:
        t = (2, 2, 2)
    else:
        v = np.broadcast_to(np.asarray(voxel, float), (3,))
        t = tuple(max(2, math.ceil(2.0 * float(mu3_min) / float(x) - 1e-9)) for x in v)
    L = 0
    # the longest interval of level L along axis a is ceil(n_a / 2^L)
    while all(-(-n // (1 << L)) >= ta for n, ta in zip(shape, t, strict=True)):
        L += 1
    return max(L, 1)


@functools.lru_cache(maxsize=16)
def node_boxes(shape, depth: int):
    """Boxes of all nodes of levels 0..depth in table order (NumPy, cached).

    Returns:
        (lo int32[N, 3], hi int32[N, 3], level int32[N]), N = sum_L 8^L; [lo, hi) in voxel indices.
    """
    cuts = [_cuts(int(n), depth) for n in shape]
    los, his, lev = [], [], []
    for L in range(depth + 1):
        c = [cuts[a][L] for a in range(3)]
        g_lo = np.meshgrid(c[0][:-1], c[1][:-1], c[2][:-1], indexing="ij")
        g_hi = np.meshgrid(c[0][1:], c[1][1:], c[2][1:], indexing="ij")
        los.append(np.stack([g.ravel() for g in g_lo], -1))
        his.append(np.stack([g.ravel() for g in g_hi], -1))
        lev.append(np.full(8**L, L))
    out = (np.concatenate(los).astype(np.int32), np.concatenate(his).astype(np.int32),
           np.concatenate(lev).astype(np.int32))
    for a in out:
        a.setflags(write=False)
    return out


def flat(levels):
    """Concatenate per-level node arrays [..., 2^L, 2^L, 2^L] into the flat table order [..., N]."""
    xs = [jnp.asarray(a) for a in levels]
    return jnp.concatenate([a.reshape(a.shape[:-3] + (-1,)) for a in xs], axis=-1)


# ----------------------------------------------------------------------------------------------
# counts


@functools.partial(jax.tree_util.register_dataclass, data_fields=["n", "n_explored", "n_O", "voxel"],
                   meta_fields=["shape", "depth"])
@dataclass(frozen=True)
class CountTable:
    """Counts of every octree node of levels 0..depth.

    Per-level tuples (no concatenation in the hot path: XLA:CPU's fused concatenate was the
    slowest step); :func:`flat` gives the flat node-table order (level-major, C order per level).

    Attributes:
        n, n_explored, n_O: tuples over L of int32[2^L, 2^L, 2^L]: voxels, explored voxels and O
            voxels per node.
        voxel: f[3] voxel edges (m).
        shape: static grid shape; depth: static D.
    """

    n: Any
    n_explored: Any
    n_O: Any
    voxel: Any
    shape: tuple = (0, 0, 0)
    depth: int = 1


def _sat_on_cuts(A, cuts):
    """Summed-area table of A int[nx, ny, nz] sampled on the cut grid: int[(K+1)^3].

    S[i, j, k] = sum of A over [0, cx_i) x [0, cy_j) x [0, cz_k): prefix sums along each axis
    sampled at the cuts before the next axis is summed (segment sums), so the later passes run
    on the much smaller cut grid.
    """
    S = A
    shape = A.shape
    for a in range(3):
        # the narrowest integer type that holds the partial sums (int16 scans vectorize twice as
        # wide); associative_scan is several times faster than jnp.cumsum on XLA:CPU
        bound = int(np.prod(shape[: a + 1]))
        S = S.astype(jnp.int16 if bound < 2**15 else jnp.int32)
        S = jax.lax.associative_scan(jnp.add, S, axis=a)
        pad = [(0, 0)] * 3
        pad[a] = (1, 0)
        S = jnp.pad(S, pad)
        S = jnp.take(S, jnp.asarray(cuts[a], jnp.int32), axis=a)
    return S.astype(jnp.int32)


def _level_counts(S, depth):
    """Per-level node counts (tuple of int32[2^L, 2^L, 2^L]) from a cut-grid SAT."""
    out = []
    for L in range(depth + 1):
        s = 1 << (depth - L)
        T = S[::s, ::s, ::s]
        c = (T[1:, 1:, 1:] - T[:-1, 1:, 1:] - T[1:, :-1, 1:] - T[1:, 1:, :-1]
             + T[:-1, :-1, 1:] + T[:-1, 1:, :-1] + T[1:, :-1, :-1] - T[:-1, :-1, :-1])
        out.append(c)
    return tuple(out)


def _lengths(shape, depth, L):
    return [np.diff(_cuts(int(n), depth)[L]).astype(np.int32) for n in shape]


@functools.partial(jax.jit, static_argnames=("depth",))
def counts_table(m: VoxelMap, depth: int) -> CountTable:
    """Counts of all octree nodes of a map (jit; vmap over maps of one shape).

    Args:
        m: the map; O = occupied & explored.
        depth: static D (see :func:`depth_for`).
    """
    shape = tuple(int(s) for s in m.occupied.shape)
    cuts = [_cuts(n, depth)[depth] for n in shape]
    E = jnp.asarray(m.explored)
    O = jnp.logical_and(m.occupied, m.explored)
    ne = _level_counts(_sat_on_cuts(E, cuts), depth)
    no = _level_counts(_sat_on_cuts(O, cuts), depth)
    n = []
    for L in range(depth + 1):
        lx, ly, lz = _lengths(shape, depth, L)
        n.append(jnp.asarray(lx[:, None, None] * ly[None, :, None] * lz[None, None, :]))
    n = tuple(n)
    voxel = jnp.asarray(m.voxel)
    return CountTable(n, ne, no, voxel, shape, depth)


# ----------------------------------------------------------------------------------------------
# division rules


class Partition(NamedTuple):
    """Result of the octree partition.

    Attributes:
        leaf: tuple over L of bool[2^L, 2^L, 2^L], node is a partition (:func:`flat` gives bool[N]
            in the order of :func:`node_boxes`).
        n_partitions: int32.
        truncated: bool, a live node at the static depth would still have divided.
        counts: the :class:`CountTable` it was computed from (None from
            :func:`leaves_from_counts`).
    """

    leaf: Any
    n_partitions: Any
    truncated: Any
    counts: Any = None


def _upsample(x):
    a, b, c = x.shape
    y = jnp.broadcast_to(x[:, None, :, None, :, None], (a, 2, b, 2, c, 2))
    return y.reshape(2 * a, 2 * b, 2 * c)


@jax.jit
def leaves_from_counts(table: CountTable, mu1, mu3, mu4, mu5) -> Partition:
    """Algorithm 3.2's division rules on every node of a :class:`CountTable` (jit, vmap over mus).

    Args:
        table: node counts of one map.
        mu1: explored-ratio threshold in (0, 1); mu3: minimum half-edge (m), > voxel / 2;
        mu4: explored voxels (>= 1); mu5: O ratio in [0, 1).

    Returns:
        :class:`Partition` with ``counts=None``.
    """
    D = table.depth
    ft = jnp.result_type(jnp.asarray(mu1).dtype, jnp.float32)
    t = jnp.ceil(2.0 * jnp.asarray(mu3, ft) / jnp.asarray(table.voxel, ft) - 1e-9)
    live = jnp.ones((1, 1, 1), bool)
    leaves = []
    truncated = jnp.bool_(False)
    for L in range(D + 1):
        exist = table.n[L] > 0
        if L == D and D >= depth_for(table.shape):
            leaves.append(live & exist)  # no node of this level can divide
            break
        n = table.n[L].astype(ft)
        ne = table.n_explored[L].astype(ft)
        no = table.n_O[L].astype(ft)
        ratio = ne < mu1 * n
        if L == 0:
            div = exist & ratio
        else:
            lx, ly, lz = _lengths(table.shape, D, L)
            size_ok = ((lx >= t[0])[:, None, None] & (ly >= t[1])[None, :, None] & (lz >= t[2])[None, None, :])
            div = exist & ratio & size_ok & ((ne >= mu4) | (no >= mu5 * n))
        if L == D:
            truncated = jnp.any(live & div)
            leaf = live & exist
        else:
            leaf = live & exist & ~div
            parent = live & div
            live = _upsample(parent)
            if L == D - 1:
                # the deepest level's partitions are the non-empty children of the nodes that
                # divided here: counted without materializing that level, so a caller that keeps
                # only n_partitions (a sweep) lets XLA drop the largest array
                lx, ly, lz = _lengths(table.shape, D, L)
                kids = [(lv // 2 > 0).astype(np.int32) + (lv - lv // 2 > 0) for lv in (lx, ly, lz)]
                n_kids = kids[0][:, None, None] * kids[1][None, :, None] * kids[2][None, None, :]
                n_deep = jnp.sum(jnp.where(parent, jnp.asarray(n_kids), 0), dtype=jnp.int32)
        leaves.append(leaf)
    n_parts = sum(jnp.sum(lf, dtype=jnp.int32) for lf in leaves[:D]) + n_deep
    return Partition(tuple(leaves), n_parts, truncated, None)


def _is_concrete(x) -> bool:
    return not isinstance(x, jax.core.Tracer)


def check_mus(mu1=None, mu3=None, mu4=None, mu5=None, voxel=None, mu2=None, where: str = "partition"):
    """Check the given concrete mu values; raise ParameterError (a ValueError) naming the parameter and its range.

    The per-field checks are generated from ``jaxguide.params.SPECS`` (type, integrality, NaN,
    range; batched arrays elementwise); ``voxel`` (the map's edges, m) adds mu3 > max(voxel) / 2.
    None and traced (jit / vmap) values are skipped.
    """
    from jaxguide.params import ParameterError, check_value

    def concrete(x):
        return x is not None and not isinstance(x, jax.core.Tracer)

    for name, x in (("mu1", mu1), ("mu2", mu2), ("mu3", mu3), ("mu4", mu4), ("mu5", mu5)):
        if concrete(x):
            check_value(name, x, where)
    if concrete(mu3) and concrete(voxel):
        vmax = float(np.max(np.asarray(voxel, dtype=float)))
        if not np.all(np.asarray(mu3, dtype=float) > 0.5 * vmax):
            raise ParameterError(f"{where}: parameter mu3 = {mu3} must exceed the map's voxel / 2 = {0.5 * vmax} m",
                                 name="mu3", value=mu3, where=where)


#: the parameters :func:`select_goal` consumes (mu1..mu5, the clearance, the neighbourhood)
GOAL_FIELDS = ("mu1", "mu2", "mu3", "mu4", "mu5", "radius", "voxel", "n_az", "n_el", "extra_clearance",
               "connectivity")


def _check_depth(max_depth):
    if isinstance(max_depth, (bool, np.bool_)) or not isinstance(max_depth, (int, np.integer)) or max_depth < 1:
        raise ValueError(f"max_depth must be an integer >= 1 (octree levels), got {max_depth!r}")


def partition(m: VoxelMap, mu1, mu3, mu4, mu5, max_depth: int | None = None) -> Partition:
    """Octree partition of P0 (Algorithm 3.2), vectorized.

    Jit-compiled inside; vmap-able over maps (of one shape) and over (mu1, mu3, mu4, mu5).
    Concrete arguments are validated first.

    Args:
        m: the map.
        mu1: in (0, 1); mu3: > voxel / 2 (m); mu4: integer >= 1; mu5: in [0, 1).
        max_depth: static depth D.  Default: ``depth_for(shape, voxel, mu3)`` when mu3 and the voxel
            are concrete (fewest levels, exact), else ``depth_for(shape)`` (exact for any mu3,
            used under vmap / jit).  Node indices depend on D (see ``counts.depth``).

    Returns:
        :class:`Partition` (with its :class:`CountTable`).

    Raises:
        ValueError: a mu outside its range, or a malformed map (see :func:`jaxguide.voxels.check_map`).

    Example:
        >>> import numpy as np
        >>> from jaxguide.voxels import make_map
        >>> m = make_map(np.zeros((8, 8, 8), bool), None, voxel=0.2)
        >>> int(partition(m, 0.9, 0.3, 1, 0.2).n_partitions)  # nothing explored: root's 8 children
        8
    """
    if not isinstance(m.occupied, jax.core.Tracer):
        check_map(m)
    check_mus(mu1=mu1, mu3=mu3, mu4=mu4, mu5=mu5, voxel=m.voxel)
    if max_depth is not None:
        _check_depth(max_depth)
        D = int(max_depth)
    elif _is_concrete(mu3) and _is_concrete(m.voxel) and np.ndim(mu3) == 0 and np.ndim(m.voxel) == 1:
        # a concrete mu3 bounds the depth (exact: no node of level D passes the size test)
        D = depth_for(m.occupied.shape[-3:], np.asarray(m.voxel), float(mu3))
    else:
        D = depth_for(m.occupied.shape[-3:])
    if D < 1:
        raise ValueError(f"max_depth must be an integer >= 1, got {max_depth}")
    table = counts_table(m, D)
    p = leaves_from_counts(table, mu1, mu3, mu4, mu5)
    return p._replace(counts=table)


def partition_boxes(p: Partition, shape=None, depth=None):
    """The partitions of a (single, concrete) :class:`Partition` as NumPy arrays, table order.

    Returns:
        dict with ``index`` int[P] (node indices), ``lo``, ``hi`` int32[P, 3], ``level`` int32[P],
        ``n``, ``n_explored``, ``n_O`` int[P].
    """
    t = p.counts
    shape = t.shape if shape is None else shape
    depth = t.depth if depth is None else depth
    lo, hi, lev = node_boxes(tuple(shape), depth)
    idx = np.flatnonzero(np.asarray(flat(p.leaf)))
    out = dict(index=idx, lo=lo[idx], hi=hi[idx], level=lev[idx])
    if t is not None:
        out.update(n=np.asarray(flat(t.n))[idx], n_explored=np.asarray(flat(t.n_explored))[idx],
                   n_O=np.asarray(flat(t.n_O))[idx])
    return out


# ----------------------------------------------------------------------------------------------
# Algorithm 3.1


class Ranking(NamedTuple):
    """Output of :func:`rank_goals` (all over the node table)."""

    qualifies: Any  #: bool[N]
    d_box: Any  #: f[N], distance (m) from the blended point to the box (inf if not qualifying)
    d_bary: Any  #: f[N], distance (m) from the blended point to the barycenter
    prox: Any  #: int32 node index of P_prox (-1 when mapped)
    max: Any  #: int32 node index of P_max (-1 when mapped)
    blend: Any  #: f[3], the point (3.1)
    bary: Any  #: f[N, 3] barycenters (m)
    mapped: Any  #: bool, no partition qualifies


def _tie(d):
    return jnp.round(d / _TIE)


@functools.partial(jax.jit, static_argnames=("v_min",))
def rank_goals(table: CountTable, leaf, origin, r, v, mu1, mu2, v_min: float = 0.05) -> Ranking:
    """Qualifying partitions, P_prox, P_max and the blend (3.1), in JAX.

    Args:
        table, leaf: a partition (:func:`partition`).
        origin: f[3] map origin (m).
        r, v: f[3] UAV position (m) and velocity (m/s).
        mu1: explored-ratio threshold; mu2: blend in [0, 1] (1: P_prox, 0: P_max).
        v_min: static speed (m/s) below which "ahead" is ignored.
    """
    lo, hi, _ = node_boxes(table.shape, table.depth)
    lo = jnp.asarray(lo)
    hi = jnp.asarray(hi)
    voxel = jnp.asarray(table.voxel)
    ft = voxel.dtype
    leaf = flat(leaf)
    n_i, ne_i = flat(table.n), flat(table.n_explored)
    n = n_i.astype(ft)
    ne = ne_i.astype(ft)
    qual = leaf & (ne < mu1 * n)
    mapped = ~jnp.any(qual)
    bary = origin + (lo + hi - 1).astype(ft) / 2.0 * voxel
    r = jnp.asarray(r, ft)
    v = jnp.asarray(v, ft)
    dr = jnp.sqrt(jnp.sum((bary - r) ** 2, axis=-1))
    speed = jnp.sqrt(jnp.sum(v * v))
    ahead = ((bary - r) @ v >= 0.0) | (speed < v_min)
    pool = qual & ahead
    pool = jnp.where(jnp.any(pool), pool, qual)
    prox = jnp.argmin(jnp.where(pool, _tie(dr), jnp.inf)).astype(jnp.int32)
    unexp = (n_i - ne_i).astype(jnp.int32)
    mx = jnp.argmax(jnp.where(qual, unexp, -1)).astype(jnp.int32)
    blend = mu2 * bary[prox] + (1.0 - mu2) * bary[mx]
    lo_w = origin + (lo.astype(ft) - 0.5) * voxel
    hi_w = origin + (hi.astype(ft) - 0.5) * voxel
    gap = jnp.maximum(jnp.maximum(lo_w - blend, blend - hi_w), 0.0)
    d_box = jnp.where(qual, jnp.sqrt(jnp.sum(gap * gap, axis=-1)), jnp.inf)
    d_bary = jnp.sqrt(jnp.sum((bary - blend) ** 2, axis=-1))
    prox = jnp.where(mapped, -1, prox)
    mx = jnp.where(mapped, -1, mx)
    return Ranking(qual, d_box, d_bary, prox, mx, blend, bary, mapped)


@numba.njit(cache=True)
def _greedy(free, shape, offs, start, goal, voxel):  # pragma: no cover - compiled
    nx, ny, nz = shape[0], shape[1], shape[2]
    size = nx * ny * nz
    visited = np.zeros(size, np.bool_)
    s = (start[0] * ny + start[1]) * nz + start[2]
    g = (goal[0] * ny + goal[1]) * nz + goal[2]
    visited[s] = True
    h0 = math.sqrt(((start[0] - goal[0]) * voxel[0]) ** 2 + ((start[1] - goal[1]) * voxel[1]) ** 2
                   + ((start[2] - goal[2]) * voxel[2]) ** 2)
    heap = [(h0, s)]
    while len(heap) > 0:
        _, u = heapq.heappop(heap)
        if u == g:
            return True, visited
        ux = u // (ny * nz)
        uy = (u // nz) % ny
        uz = u % nz
        for k in range(offs.shape[0]):
            x = ux + offs[k, 0]
            y = uy + offs[k, 1]
            z = uz + offs[k, 2]
            if x < 0 or y < 0 or z < 0 or x >= nx or y >= ny or z >= nz:
                continue
            w = (x * ny + y) * nz + z
            if visited[w] or not free[w]:
                continue
            visited[w] = True
            h = math.sqrt(((x - goal[0]) * voxel[0]) ** 2 + ((y - goal[1]) * voxel[1]) ** 2
                          + ((z - goal[2]) * voxel[2]) ** 2)
            heapq.heappush(heap, (h, w))
    return False, visited


def greedy_reachable(free, start, goal, voxel=(1.0, 1.0, 1.0), connectivity: int = 26):
    """Greedy best-first search on the voxel graph (numba): is ``goal`` reachable from ``start``?

    Args:
        free: bool[nx, ny, nz] graph voxels.
        start, goal: int[3] voxel indices (both must be free).
        voxel: edges (m) for the heuristic; connectivity: 6, 18 or 26.

    Returns:
        (found, visited bool[nx, ny, nz]); when not found, ``visited`` is start's whole component.
    """
    free = np.ascontiguousarray(np.asarray(free, bool))
    offs = np.asarray(neighbour_offsets(connectivity), np.int64)
    found, vis = _greedy(free.reshape(-1), np.array(free.shape, np.int64), offs,
                         np.asarray(start, np.int64), np.asarray(goal, np.int64),
                         np.broadcast_to(np.asarray(voxel, float), (3,)).copy())
    return bool(found), vis.reshape(free.shape)


class Goal(NamedTuple):
    """Result of :func:`select_goal`.

    Attributes:
        point: f[3] goal (m), the snapped voxel centre (NaN when none).
        voxel: int[3] its index (-1 when none).
        partition: node index of the chosen partition (-1 when none).
        status: int, Status bits: SOLVED on success, MAPPED, NO_REACHABLE_GOAL, START_SNAPPED.
        prox, max: node indices of P_prox and P_max (-1 when mapped).
        blend: f[3], the point (3.1).
        n_partitions, n_qualifying: counts.
        tried: candidates tried.
        part: the :class:`Partition`.
    """

    point: Any
    voxel: Any
    partition: int
    status: int
    prox: int
    max: int
    blend: Any
    n_partitions: int
    n_qualifying: int
    tried: int
    part: Any


def select_goal(m, r, v, params, d2=None, *, max_depth: int | None = None, v_min: float = 0.05,
                max_tries: int | None = None) -> Goal:
    """Algorithm 3.1: the next goal point (host-side driver around the jitted pieces).

    Args:
        m: a :class:`jaxguide.World` (its distance field: no transform; ``d2`` must be None) or a
            VoxelMap.
        r, v: f[3] UAV position (m) and velocity (m/s).
        params: :class:`jaxguide.Params` (mu1..mu5, clearance, connectivity).
        d2: f[nx, ny, nz] distance to O (m) from :func:`jaxguide.voxels.distance_transform`
            (computed when None).
        max_depth: static octree depth (default: exact for any mu3).
        v_min: speed (m/s) below which "ahead of the UAV" is ignored.
        max_tries: stop after this many unreachable candidates (default: all).

    Returns:
        :class:`Goal`.
    """
    from jaxguide.params import check, clearance
    from jaxguide.world import World

    if isinstance(m, World):
        if d2 is not None:
            raise ValueError("d2 must be None with a World (the World holds the map's distance field)")
        d2 = m.host_field().d2
        m = m.map
    check_map(m)
    check(params, GOAL_FIELDS, "select_goal")
    g = params.guidance
    check_mus(g.mu1, g.mu3, g.mu4, g.mu5, m.voxel, g.mu2, where="select_goal")
    try:
        r = np.asarray(r, float)
        v = np.asarray(v, float)
    except (TypeError, ValueError):
        raise ValueError(f"r and v must be finite f[3] (m, m/s), got {r!r} and {v!r}") from None
    if r.shape != (3,) or v.shape != (3,) or not (np.all(np.isfinite(r)) and np.all(np.isfinite(v))):
        raise ValueError(f"r and v must be finite f[3], got {r} and {v}")
    if max_depth is not None:
        _check_depth(max_depth)
    if not (isinstance(v_min, (int, float, np.integer, np.floating)) and not isinstance(v_min, bool)
            and v_min >= 0 and math.isfinite(v_min)):
        raise ValueError(f"v_min must be a speed >= 0 (m/s), got {v_min!r}")
    if max_tries is not None and (isinstance(max_tries, bool) or not isinstance(max_tries, (int, np.integer))
                                  or max_tries < 1):
        raise ValueError(f"max_tries must be None or an integer >= 1, got {max_tries!r}")
    if d2 is not None:
        d2a = np.asarray(d2)
        if d2a.shape != m.shape or d2a.dtype.kind not in "iuf" or np.isnan(d2a).any() or (d2a < 0).any():
            raise ValueError(f"d2 must be the map's distance field f{list(m.shape)} (m, >= 0, inf allowed, no NaN), "
                             f"got shape {d2a.shape} dtype {d2a.dtype}")
    part = partition(m, g.mu1, g.mu3, g.mu4, g.mu5, max_depth=max_depth)
    rk = rank_goals(part.counts, part.leaf, jnp.asarray(m.origin, float), r, v, g.mu1, g.mu2, v_min=v_min)
    n_parts = int(part.n_partitions)
    qual = np.asarray(rk.qualifies)
    nq = int(qual.sum())
    nan3 = np.full(3, np.nan)
    if bool(rk.mapped):
        return Goal(nan3, np.full(3, -1), -1, int(Status.MAPPED), -1, -1, nan3, n_parts, 0, 0, part)
    if d2 is None:
        d2 = voxels.distance_transform(m).d2
    free = np.asarray(free_mask(np.asarray(d2), clearance(params)))
    status = 0
    voxel = np.asarray(m.voxel, float)
    origin = np.asarray(m.origin, float)
    pts = np.argwhere(free)
    blend = np.asarray(rk.blend)
    prox, mx = int(rk.prox), int(rk.max)
    if len(pts) == 0:
        return Goal(nan3, np.full(3, -1), -1, int(Status.NO_REACHABLE_GOAL), prox, mx, blend, n_parts, nq, 0, part)
    s = np.floor((r - origin) / voxel + 0.5).astype(int)
    if not (np.all((s >= 0) & (s < np.array(free.shape))) and free[tuple(s)]):
        s = pts[np.argmin(np.linalg.norm(origin + pts * voxel - r, axis=1))]
        status |= int(Status.START_SNAPPED)
    cand = np.flatnonzero(qual)
    d_box = np.round(np.asarray(rk.d_box)[cand] / _TIE)
    d_bary = np.round(np.asarray(rk.d_bary)[cand] / _TIE)
    order = cand[np.lexsort((cand, d_bary, d_box))]
    lo, hi, _ = node_boxes(part.counts.shape, part.counts.depth)
    component = None
    tried = 0
    for i in order:
        if max_tries is not None and tried >= max_tries:
            break
        tried += 1
        c2 = lo[i].astype(np.int64) + hi[i] - 1
        gv = pts[np.argmin((((2 * pts - c2) ** 2) * voxel**2).sum(axis=1))]
        if component is not None:
            ok = bool(component[tuple(gv)])
        else:
            ok, vis = greedy_reachable(free, s, gv, voxel, int(g.connectivity))
            if not ok:
                component = vis  # the start's whole component: later checks are lookups
        if ok:
            return Goal(origin + gv * voxel, gv, int(i), status | int(Status.SOLVED), prox, mx, blend, n_parts, nq,
                        tried, part)
    return Goal(nan3, np.full(3, -1), -1, status | int(Status.NO_REACHABLE_GOAL), prox, mx, blend, n_parts, nq,
                tried, part)
