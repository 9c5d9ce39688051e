"""Shared machinery of the planners: errors, the Path result, the flat padded grid, a numba heap.

The graph is implicit.  The grid is padded by one voxel on every side and flattened in C order
(``lin = ((x + 1) * (ny + 2) + (y + 1)) * (nz + 2) + (z + 1)``), so a neighbour is ``lin +
offs[k]`` with no bounds test: padding voxels, like every voxel off the graph, carry weight
``w = inf``.  The edge u -> v = u + offs[k] costs ``w[v] * L[k]`` (3.3), or ``w[v] * LD[k]`` when
both u and v lie in Algorithm 3.3's danger set (the biased metric (3.6)).

The priority queue is an indexed binary heap over flat numba arrays (``heap``: nodes in heap
order, ``k1``, ``k2``: their keys in the same order, ``pos``: a node's slot or -1), ordered
lexicographically by (k1, k2), with push, pop, remove and re-key in O(log n).
"""

from __future__ import annotations

import math
import sys
from dataclasses import dataclass

import numpy as np
from numba import njit, types
from numba.typed import Dict

from jaxguide.params import Params, check, check_value, clearance
from jaxguide.planning.graph import neighbour_offsets
from jaxguide.planning.kappa import BIAS_MODES, edge_lengths, kappa
from jaxguide.status import Status

INF = np.inf


# ----------------------------------------------------------------------------------------------
# errors and result


class PlanningError(ValueError):
    """Base class of the planners' errors (a ValueError).

    ``status`` holds the failure bit a planner called with ``throw=False`` puts in the returned
    :class:`Path` instead of raising (Status.UNREACHABLE unless a subclass says otherwise).
    """

    status: int = int(Status.UNREACHABLE)


class OutsideMapError(PlanningError):
    """The start or goal lies outside the map (``status``: Status.INVALID_INPUT)."""

    status = int(Status.INVALID_INPUT)


class StartInObstacleError(PlanningError):
    """The start voxel belongs to O."""


class GoalInObstacleError(PlanningError):
    """The goal voxel belongs to O."""


class GoalOffGraphError(PlanningError):
    """The goal is free but within the planner clearance of O (no graph voxel there)."""


class UnreachableGoalError(PlanningError):
    """No path connects the start to the goal on the graph (``status`` has Status.UNREACHABLE)."""

    def __init__(self, msg: str, status: int = int(Status.UNREACHABLE)):
        super().__init__(msg)
        self.status = status


class PathExtractionError(PlanningError):
    """The search state does not yield a valid path (``status`` has Status.PATH_BROKEN).

    Raised when backtracking from the goal (LPA*) or descending from the start (D* Lite) cannot
    follow g-consistent steps g(p) + c(p, v) = g(v) to its end: the planner's state is stale or
    corrupted, so no path is returned rather than a wrong one.
    """

    def __init__(self, msg: str, status: int = int(Status.PATH_BROKEN)):
        super().__init__(msg)
        self.status = status


@dataclass(frozen=True)
class Path:
    """A planned path, or a failed plan (``throw=False``); test it with ``jaxguide.ok(path.status)``.

    Attributes:
        waypoints: float64[L, 3], voxel centres in world coordinates (m), start to goal, no two
            equal consecutive points (Sect. 3.4.3); L = 1 when start and goal share a voxel;
            L = 0 for a failed plan.
        indices: int64[L, 3], their voxel indices.
        cost: optimal cost (3.3) of the path (m, kappa-weighted); inf for a failed plan.
        status: int, jaxguide.status bits: SOLVED [| START_SNAPPED] for a path; for a failed plan
            the error's failure bit (UNREACHABLE: unreachable goal, start or goal in O or off the
            graph; INVALID_INPUT: start or goal outside the map; PATH_BROKEN) and no SOLVED.
        expanded: number of nodes the search expanded (or re-expanded, for the incremental ones).
        message: the error message of a failed plan ("" for a path).
    """

    waypoints: np.ndarray
    indices: np.ndarray
    cost: float
    status: int
    expanded: int = 0
    message: str = ""

    def __len__(self) -> int:
        return int(self.waypoints.shape[0])


def failed_path(err: PlanningError) -> Path:
    """The :class:`Path` a planner returns with ``throw=False`` instead of raising ``err``."""
    return Path(np.zeros((0, 3)), np.zeros((0, 3), np.int64), INF, int(err.status), 0, str(err))


def guarded(throw: bool, fn, *args, **kw) -> Path:
    """``fn(*args, **kw)``; with ``throw=False`` a PlanningError becomes :func:`failed_path`."""
    if not isinstance(throw, (bool, np.bool_)):
        raise ValueError(f"throw must be a bool, got {throw!r}")
    try:
        return fn(*args, **kw)
    except PlanningError as e:
        if throw:
            raise
        return failed_path(e)


# ----------------------------------------------------------------------------------------------
# grid preparation


def _as_vec3(x, name: str) -> np.ndarray:
    try:
        a = np.asarray(x, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be 3 finite numbers (m), got {x!r}") from None
    if a.ndim == 0:
        a = np.full(3, float(a))
    if a.shape != (3,) or not np.all(np.isfinite(a)):
        raise ValueError(f"{name} must be 3 finite numbers (m), got {np.asarray(x).tolist()!r}")
    return a


def world_inputs(world, voxel=None, origin=None, params=None):
    """(d2 float64[nx, ny, nz], O bool[...], voxel f[3], origin f[3], World or None) for a planner.

    ``world`` is a :class:`jaxguide.World` (its cached float64 host field; ``voxel`` / ``origin``
    must be None or equal its own), a VoxelMap (a World is built from it with ``params``: one
    distance transform; ``voxel`` / ``origin`` override the map's own), or a distance field d2
    float[nx, ny, nz] (m, 0 on O, inf where O is empty) with ``voxel`` and ``origin`` given
    separately (then no World: the field is used as given).
    """
    from jaxguide.world import World

    if isinstance(world, World):
        hf = world.host_field()
        for name, given, own in (("voxel", voxel, hf.voxel), ("origin", origin, hf.origin)):
            if given is not None and not np.array_equal(_as_vec3(given, name), own):
                raise ValueError(f"{name}={np.asarray(given).tolist()} differs from the World's {own.tolist()}: "
                                 f"a World fixes its {name}; pass None")
        return hf.d2, hf.O, hf.voxel.copy(), hf.origin.copy(), world
    if hasattr(world, "occupied") and hasattr(world, "explored"):
        if params is None:
            raise ValueError("params are needed to build a World from a VoxelMap")
        from jaxguide.voxels import VoxelMap

        m = VoxelMap(world.occupied, world.explored, world.origin if origin is None else _as_vec3(origin, "origin"),
                     world.voxel if voxel is None else _as_vec3(voxel, "voxel"))
        return world_inputs(World.from_map(m, params))
    d2 = np.asarray(world, dtype=float)
    if d2.ndim != 3 or min(d2.shape) < 1:
        raise ValueError(f"d2 must be a 3-D distance field [nx, ny, nz] (m), got shape {d2.shape}")
    if np.isnan(d2).any() or (d2 < 0).any():
        raise ValueError("d2 must be >= 0 (m, inf allowed) with no NaN")
    vox = _as_vec3(0.2 if voxel is None else voxel, "voxel")
    if not np.all(vox > 0):
        raise ValueError(f"voxel must be > 0 on every axis (m), got {vox.tolist()}")
    org = _as_vec3(0.0 if origin is None else origin, "origin")
    return d2, d2 == 0.0, vox, org, None


#: the parameters a planner consumes: kappa (3.5), the vertical bias (3.6) and the clearance (radius,
#: voxel, n_az, n_el, extra_clearance); the neighbourhood is checked by :func:`check_connectivity` (an
#: explicit ``connectivity`` argument overrides ``params.guidance.connectivity``)
PLANNER_FIELDS = ("mu6", "mu7", "mu8", "M", "M1", "radius", "voxel", "n_az", "n_el", "extra_clearance")


def _entry() -> str:
    """Name of the public planning entry on the stack (the outermost jaxguide.planning frame)."""
    f, name = sys._getframe(1), "planning"
    while f is not None:
        mod = f.f_globals.get("__name__", "")
        if mod.startswith("jaxguide.planning"):
            q = f.f_code.co_qualname
            name = q.removesuffix(".__init__")
        elif name != "planning":
            break
        f = f.f_back
    return name


def check_params(params: Params, where: str | None = None):
    """Check the planner's parameters (:data:`PLANNER_FIELDS`) and return (mu6, mu7, mu8) as floats.

    Generated from ``jaxguide.params.SPECS`` (:func:`jaxguide.params.check`): type, range, NaN and
    the cross conditions (mu6 < mu7, n_az n_el <= 64).  Raises ParameterError naming ``where``
    (default: the public planning entry that was called), the parameter, its value and its range.
    """
    where = where or _entry()
    check(params, PLANNER_FIELDS, where)
    g = params.guidance
    return float(g.mu6), float(g.mu7), float(g.mu8)


def check_connectivity(connectivity, params: Params, where: str | None = None) -> int:
    """The neighbourhood to use: ``connectivity`` or, when None, ``params.guidance.connectivity``; checked."""
    where = where or _entry()
    c = params.guidance.connectivity if connectivity is None else connectivity
    check_value("connectivity", c, where)
    return int(c)


@dataclass
class Grid:
    """The flat padded graph (see the module docstring). Built by :func:`build_grid`."""

    shape: tuple  # unpadded (nx, ny, nz)
    pshape: tuple  # padded
    voxel: np.ndarray
    origin: np.ndarray
    clearance: float
    mu: tuple  # (mu6, mu7, mu8)
    offs: np.ndarray  # int64[K] linear offsets
    ioffs: np.ndarray  # int64[K, 3]
    L: np.ndarray  # float64[K] plain lengths
    LD: np.ndarray  # float64[K] biased lengths (danger set)
    w: np.ndarray  # float64[Np] kappa on the graph, inf off it
    danger: np.ndarray  # bool[Np]
    free: np.ndarray  # bool[Np] voxel not in O (inside the grid)

    def lin(self, idx) -> int:
        x, y, z = (int(i) + 1 for i in idx)
        return (x * self.pshape[1] + y) * self.pshape[2] + z

    def unlin(self, lin) -> np.ndarray:
        lin = np.asarray(lin, dtype=np.int64)
        nyz = self.pshape[1] * self.pshape[2]
        x, r = np.divmod(lin, nyz)
        y, z = np.divmod(r, self.pshape[2])
        return np.stack([x - 1, y - 1, z - 1], axis=-1)

    def to_world(self, idx) -> np.ndarray:
        return self.origin + np.asarray(idx, float) * self.voxel

    def to_index(self, x, name: str) -> tuple:
        """Voxel index of world point x (round half up), raising OutsideMapError outside the map."""
        try:
            p = np.asarray(x, dtype=float)
        except (TypeError, ValueError):
            p = None
        if p is None or p.shape != (3,) or not np.all(np.isfinite(p)):
            shown = np.asarray(x, dtype=object).tolist()
            raise ValueError(f"{name} must be 3 finite world coordinates (m), got {shown!r}")
        idx = np.floor((p - self.origin) / self.voxel + 0.5).astype(np.int64)
        n = np.asarray(self.shape)
        if np.any(idx < 0) or np.any(idx >= n):
            lo = self.origin - 0.5 * self.voxel
            hi = self.origin + (n - 0.5) * self.voxel
            raise OutsideMapError(
                f"{name} {p.tolist()} m is outside the map: allowed [{lo.tolist()}, {hi.tolist()}) per axis"
            )
        return tuple(int(i) for i in idx)


def pad(a, fill):
    return np.pad(a, 1, mode="constant", constant_values=fill)


def weights(d, clear, mu6, mu7, mu8):
    """Node weights: kappa(d) where d > clearance (the graph), inf elsewhere (3.3), (3.5)."""
    d = np.asarray(d, dtype=float)
    w = np.where(d > clear, 1.0, INF)
    band = (d >= mu6) & (d <= mu7) & (d > clear)  # kappa != 1 only there: evaluate cos on the band
    w[band] = kappa(d[band], mu6, mu7, mu8)
    return w


@njit(cache=True)
def _padded_weights(d2, clear, mu6, mu7, mu8):
    """Flat padded node weights in one pass: kappa(d2) (3.5) on the graph, inf off it and on the padding."""
    nx, ny, nz = d2.shape
    py, pz = ny + 2, nz + 2
    w = np.full((nx + 2) * py * pz, np.inf)
    for x in range(nx):
        for y in range(ny):
            base = ((x + 1) * py + y + 1) * pz + 1
            for z in range(nz):
                a = d2[x, y, z]
                if a > clear:
                    if a >= mu6 and a <= mu7:
                        c = math.cos(2.0 * math.pi * (a - mu6) / (mu7 - mu6))
                        w[base + z] = mu8 + 0.5 * (1.0 - mu8) * (1.0 + c)
                    else:
                        w[base + z] = 1.0
    return w


@njit(cache=True)
def _voxel_weights(d, clear, mu6, mu7, mu8):
    """The node weights of :func:`_padded_weights` for the distances d float64[K] (the same expression)."""
    w = np.full(d.size, np.inf)
    for i in range(d.size):
        a = d[i]
        if a > clear:
            if a >= mu6 and a <= mu7:
                c = math.cos(2.0 * math.pi * (a - mu6) / (mu7 - mu6))
                w[i] = mu8 + 0.5 * (1.0 - mu8) * (1.0 + c)
            else:
                w[i] = 1.0
    return w


def build_grid(d2, O, voxel, origin, params: Params, connectivity=None, danger=None, bias_mode="both"):
    """The planner's graph for distance field d2 (m), obstacle mask O and the given parameters."""
    mu6, mu7, mu8 = check_params(params)
    conn = check_connectivity(connectivity, params)
    if bias_mode not in BIAS_MODES:
        raise ValueError(f"bias_mode must be one of {BIAS_MODES}, got {bias_mode!r}")
    clear = float(clearance(params))
    shape = tuple(int(s) for s in d2.shape)
    pshape = tuple(s + 2 for s in shape)
    ioffs = neighbour_offsets(conn).astype(np.int64)
    offs = (ioffs[:, 0] * pshape[1] + ioffs[:, 1]) * pshape[2] + ioffs[:, 2]
    g = params.guidance
    M = float(g.M) if bias_mode == "both" else float(g.M1)
    L = edge_lengths(ioffs, voxel)
    LD = edge_lengths(ioffs, voxel, M, bias_mode, float(g.M1))
    w = _padded_weights(np.ascontiguousarray(d2, dtype=np.float64), clear, mu6, mu7, mu8)
    if danger is None:
        dz = np.zeros(int(np.prod(pshape)), dtype=np.bool_)
    else:
        danger = np.asarray(danger, dtype=bool)
        if danger.shape != shape:
            raise ValueError(f"danger must be a bool mask of the map's shape {shape}, got {danger.shape}")
        dz = pad(danger, False).ravel()
    free = pad(~np.asarray(O, bool), False).ravel()
    return Grid(shape, pshape, voxel, origin, clear, (mu6, mu7, mu8), offs, ioffs, L, LD, w, dz, free)


def resolve_endpoints(grid: Grid, start, goal):
    """Linear indices of start and goal, snapping the start onto the graph if needed.

    Returns:
        (s_lin, g_lin, status_bits).
    Raises:
        OutsideMapError, StartInObstacleError, GoalInObstacleError, GoalOffGraphError,
        UnreachableGoalError (a start with no graph voxel reachable through free space).
    """
    si = grid.to_index(start, "start")
    gi = grid.to_index(goal, "goal")
    s, t = grid.lin(si), grid.lin(gi)
    if not grid.free[s]:
        raise StartInObstacleError(f"start {np.asarray(start).tolist()} m (voxel {si}) lies in an obstacle (O)")
    if not grid.free[t]:
        raise GoalInObstacleError(f"goal {np.asarray(goal).tolist()} m (voxel {gi}) lies in an obstacle (O)")
    if not np.isfinite(grid.w[t]):
        raise GoalOffGraphError(
            f"goal {np.asarray(goal).tolist()} m (voxel {gi}) is within the planner clearance "
            f"{grid.clearance:.3f} m of O; choose a goal farther than the clearance from obstacles"
        )
    status = 0
    if not np.isfinite(grid.w[s]):
        s2 = int(_snap(grid.free, grid.w, grid.offs, grid.L, s))
        if s2 < 0:
            raise UnreachableGoalError(
                f"start {np.asarray(start).tolist()} m: no graph voxel is reachable through free space"
            )
        s, status = s2, int(Status.START_SNAPPED)
    return s, t, status


def make_path(grid: Grid, lins, cost: float, status: int, expanded: int) -> Path:
    idx = grid.unlin(np.asarray(lins, dtype=np.int64))
    wp = grid.to_world(idx)
    return Path(wp, idx, float(cost), int(status) | int(Status.SOLVED), int(expanded))


# ----------------------------------------------------------------------------------------------
# numba: indexed binary heap, keys (k1, k2) compared lexicographically and stored in heap order
# (k1[i], k2[i] belong to heap[i]; pos[node] is its slot or -1), so sifts touch contiguous memory


@njit(cache=True)
def heap_sift_up(heap, pos, k1, k2, i):
    a, b, node = k1[i], k2[i], heap[i]
    while i > 0:
        p = (i - 1) >> 1
        if a < k1[p] or (a == k1[p] and b < k2[p]):
            k1[i], k2[i], heap[i] = k1[p], k2[p], heap[p]
            pos[heap[i]] = i
            i = p
        else:
            break
    k1[i], k2[i], heap[i] = a, b, node
    pos[node] = i


@njit(cache=True)
def heap_sift_down(heap, pos, k1, k2, i, n):
    a, b, node = k1[i], k2[i], heap[i]
    while True:
        c = 2 * i + 1
        if c >= n:
            break
        if c + 1 < n and (k1[c + 1] < k1[c] or (k1[c + 1] == k1[c] and k2[c + 1] < k2[c])):
            c += 1
        if k1[c] < a or (k1[c] == a and k2[c] < b):
            k1[i], k2[i], heap[i] = k1[c], k2[c], heap[c]
            pos[heap[i]] = i
            i = c
        else:
            break
    k1[i], k2[i], heap[i] = a, b, node
    pos[node] = i


@njit(cache=True)
def heap_push(heap, pos, k1, k2, hn, node, a, b):
    n = hn[0]
    k1[n], k2[n], heap[n] = a, b, node
    pos[node] = n
    hn[0] = n + 1
    heap_sift_up(heap, pos, k1, k2, n)


@njit(cache=True)
def heap_pop(heap, pos, k1, k2, hn):
    top = heap[0]
    pos[top] = -1
    n = hn[0] - 1
    hn[0] = n
    if n > 0:
        k1[0], k2[0], heap[0] = k1[n], k2[n], heap[n]
        pos[heap[0]] = 0
        heap_sift_down(heap, pos, k1, k2, 0, n)
    return top


@njit(cache=True)
def heap_remove(heap, pos, k1, k2, hn, node):
    i = pos[node]
    pos[node] = -1
    n = hn[0] - 1
    hn[0] = n
    if i < n:
        k1[i], k2[i], heap[i] = k1[n], k2[n], heap[n]
        moved = heap[i]
        pos[moved] = i
        heap_sift_up(heap, pos, k1, k2, i)
        heap_sift_down(heap, pos, k1, k2, pos[moved], n)


@njit(cache=True)
def heap_set(heap, pos, k1, k2, hn, node, a, b):
    """Push node with keys (a, b), or change its keys if it is in the heap."""
    i = pos[node]
    if i < 0:
        heap_push(heap, pos, k1, k2, hn, node, a, b)
        return
    k1[i], k2[i] = a, b
    heap_sift_up(heap, pos, k1, k2, i)
    heap_sift_down(heap, pos, k1, k2, pos[node], hn[0])


#: Relative tolerance within which the incremental planners' stop tests treat two k1 keys as tied.
#: Along a path at the kappa minimum the heuristic is exact and k1 of the nodes on it equals the
#: goal's (start's) k1 analytically; the two are sums of different terms, so in float64 they may
#: differ by a few ulps per step.  1e-9 covers paths of millions of steps and only ever costs extra
#: expansions (see :func:`key_not_above`).
KEY_RTOL = 1e-9


@njit(cache=True, inline="always")
def key_not_above(a1, a2, b1, b2):
    """Whether key (a1, a2) <= (b1, b2), with k1 values within KEY_RTOL * max(1, |b1|) counted as tied.

    The stop tests of LPA* and D* Lite run the loop while the queue's top key is not above the
    goal's (start's) key; the heap keeps its exact order.  Two kinds of ties must keep it running
    (issue 13):

    * k1 equal analytically but one ulp above the goal's (paths at the kappa minimum, where h is
      exact): the k2 tie-break must decide, as in exact arithmetic, or the loop stops with a stale g;
    * both keys equal exactly, which zero-cost edges allow (mu8 = 0: kappa = 0 at the kappa
      minimum): a node on a zero-cost plateau with a stale g equal to the goal's has the goal's key
      and must be expanded too.  With mu8 > 0 an exact k2 tie needs g(u) = g(goal) and h(u) within
      the tolerance, i.e. (almost always) u = goal, which is queued only while inconsistent, when
      the loop goes on anyway.

    The test is true whenever the exact test "(a1, a2) < (b1, b2)" is, so the loop only runs longer;
    it still ends, at the latest when the queue is empty.
    """
    if a1 < b1:
        return True
    return a1 - b1 <= KEY_RTOL * max(1.0, abs(b1)) and a2 <= b2


@njit(cache=True, inline="always")
def hdist(a, b, nyz, nz, vx, vy, vz):
    """Euclidean distance (m) between padded linear indices a and b."""
    ax = a // nyz
    ar = a - ax * nyz
    ay = ar // nz
    az = ar - ay * nz
    bx = b // nyz
    br = b - bx * nyz
    by = br // nz
    bz = br - by * nz
    dx = (ax - bx) * vx
    dy = (ay - by) * vy
    dz = (az - bz) * vz
    return math.sqrt(dx * dx + dy * dy + dz * dz)


@njit(cache=True)
def _snap(free, w, offs, L, s):
    """Nearest graph voxel (w < inf) to s by free-space path length (Dijkstra over free voxels)."""
    N = w.size
    dist = np.full(N, np.inf)
    k1 = np.empty(N)
    k2 = np.zeros(N)
    heap = np.empty(N, np.int64)
    pos = np.full(N, -1, np.int64)
    hn = np.zeros(1, np.int64)
    dist[s] = 0.0
    heap_push(heap, pos, k1, k2, hn, s, 0.0, 0.0)
    while hn[0] > 0:
        u = heap_pop(heap, pos, k1, k2, hn)
        if w[u] < np.inf:
            return u
        for k in range(offs.size):
            v = u + offs[k]
            if not free[v]:
                continue
            nd = dist[u] + L[k]
            if nd < dist[v]:
                dist[v] = nd
                heap_set(heap, pos, k1, k2, hn, v, nd, 0.0)
    return -1


# ----------------------------------------------------------------------------------------------
# path extraction of the incremental planners (LPA* backward from the goal, D* Lite forward from
# the start), verified step by step

#: Relative tolerance of the extraction's consistency test g(p) + c(p, v) = g(v).  In a consistent
#: state the two sides are the same float64 expression and agree exactly; 1e-12 leaves room for
#: nothing but rounding.
EXTRACT_RTOL = 1e-12


@njit(cache=True, inline="always")
def _step(w, danger, L, LD, u, n, k, back):
    """(g-side neighbour n of u, cost of the edge between them): n -> u (back) or u -> n."""
    dest = u if back else n
    return w[dest] * (LD[k] if (danger[u] and danger[n]) else L[k])


@njit(cache=True)
def _strict_step(w, danger, offs, L, LD, g, u, back, rtol):
    """The neighbour n with g(n) < g(u) and g(n) + c = g(u) (to rtol) of least g(n) + c, or -1."""
    gu = g[u]
    tol = rtol * abs(gu)
    sgn = -1 if back else 1
    best, bn = np.inf, -1
    for k in range(offs.size):
        n = u + sgn * offs[k]
        gn = g[n]
        if not gn < gu or w[n] == np.inf:
            continue
        val = gn + _step(w, danger, L, LD, u, n, k, back)
        if abs(val - gu) <= tol and val < best:
            best, bn = val, n
    return bn


@njit(cache=True)
def extract_path(w, danger, offs, L, LD, g, a, b, back):
    """Follow g-consistent steps from a to b; returns (padded nodes a..b, reached b).

    LPA* (``back``): a = goal, b = start, g the cost-to-come, steps to predecessors p with g(p) +
    c(p, v) = g(v).  D* Lite: a = start, b = goal, g the cost-to-go, steps to successors v with
    c(u, v) + g(v) = g(u).  Each step must lower g strictly (the candidate of least g(n) + c, the
    equality to EXTRACT_RTOL relative), or, where only zero-cost edges continue (mu8 = 0 gives
    kappa = 0 at the kappa minimum, so a whole plateau of nodes can share one g), a breadth-first
    search over that plateau (steps with g(n) = g(u) and g(n) + c = g(u) exactly) finds the nearest
    node with a strict step (or b) and the walk continues from there.  g strictly decreases
    between plateaus and a plateau is crossed along a BFS path, so no node repeats.  A node with
    no consistent way on ends the walk: the caller reports a broken path.
    """
    out = np.empty(64, np.int64)
    out[0] = a
    n = 1
    u = a
    sgn = -1 if back else 1
    while u != b:
        nxt = _strict_step(w, danger, offs, L, LD, g, u, back, EXTRACT_RTOL)
        if nxt >= 0:
            if n == out.size:
                out = np.concatenate((out, np.empty(out.size, np.int64)))
            out[n] = nxt
            n += 1
            u = nxt
            continue
        # zero-cost plateau: BFS over neighbours with the same g joined by zero-cost edges
        gu = g[u]
        parent = Dict.empty(key_type=types.int64, value_type=types.int64)
        parent[u] = u
        queue = np.empty(64, np.int64)
        queue[0] = u
        qh, qt = 0, 1
        z = -1
        while qh < qt and z < 0:
            q = queue[qh]
            qh += 1
            for k in range(offs.size):
                r = q + sgn * offs[k]
                if g[r] != gu or w[r] == np.inf or r in parent:
                    continue
                if g[r] + _step(w, danger, L, LD, q, r, k, back) != gu:  # a zero (or absorbed) cost
                    continue
                parent[r] = q
                if r == b or _strict_step(w, danger, offs, L, LD, g, r, back, EXTRACT_RTOL) >= 0:
                    z = r
                    break
                if qt == queue.size:
                    queue = np.concatenate((queue, np.empty(queue.size, np.int64)))
                queue[qt] = r
                qt += 1
        if z < 0:
            return out[:n].copy(), False
        m = 0
        x = z
        while x != u:
            m += 1
            x = parent[x]
        while n + m > out.size:
            out = np.concatenate((out, np.empty(out.size, np.int64)))
        x = z
        for i in range(m - 1, -1, -1):
            out[n + i] = x
            x = parent[x]
        n += m
        u = z
    return out[:n].copy(), True
