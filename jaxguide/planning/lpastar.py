"""Lifelong Planning A* (LPA*, Koenig, Likhachev & Furcy 2004) over the tactical voxel graph.

Same problem as :mod:`jaxguide.planning.astar` ((3.2)-(3.5)): edge u -> v costs
kappa(d2(v, O)) ||r_v - r_u||, heuristic mu8 ||r - goal||.  LPA* keeps g (cost-to-come) and the
one-step look-ahead rhs(v) = min_{u in pred(v)} g(u) + c(u, v) for every node, and a queue of the
locally inconsistent nodes (g != rhs) keyed by [min(g, rhs) + h, min(g, rhs)].  When edge costs
change, only the nodes whose incoming edges changed are re-examined, and ComputeShortestPath
repairs the search instead of restarting it.

Incremental map updates.  The planner's edge costs and graph membership read only the capped
distance min(d2, cap), cap = max(mu7, clearance) (kappa = 1 beyond mu7, membership is d2 >
clearance), stored as d (d = inf where d2 >= cap).  A map change arrives as a new
:class:`jaxguide.World` (``planner.update(world_new)``; ``add_obstacles`` and an O mask build one).
When the new World is a local update of the planner's own World (``World.update`` adding O, exact
within its cap >= this cap), only the voxels whose nearest obstacle changed are re-weighted;
otherwise its distance field gives the new weights on the whole grid in one numba pass.  Comparing
them with the current ones gives the exact set of nodes whose weight or graph membership changed
(additions, removals and explorations alike).  The World's field is the only distance code path.

Exactness.  The loop's stop test treats k1 values within a relative 1e-9 as tied and expands exact
key ties (``_core.key_not_above``): on a path at the kappa minimum the keys tie analytically and a
one-ulp excess used to stop a repair with the pre-change cost (issue 13).  With mu8 < 1e-6 a
zero-cost plateau can keep a stale g alive, so repairs restart the search.  The path is read back
only along g-consistent steps (``_core.extract_path``); a state that does not yield one raises
PathExtractionError (Status.PATH_BROKEN) instead of returning a broken path.
"""

from __future__ import annotations

import time

import numpy as np
from numba import njit

from jaxguide.params import Params
from jaxguide.planning._core import (
    INF,
    GoalInObstacleError,
    GoalOffGraphError,
    OutsideMapError,
    Path,
    PathExtractionError,
    PlanningError,
    StartInObstacleError,
    UnreachableGoalError,
    _padded_weights,
    _snap,
    _voxel_weights,
    build_grid,
    extract_path,
    guarded,
    hdist,
    heap_pop,
    heap_remove,
    heap_set,
    key_not_above,
    make_path,
    pad,
    resolve_endpoints,
    world_inputs,
)
from jaxguide.status import Status
from jaxguide.voxels import _as_mask, make_map
from jaxguide.world import _DELTA, World

__all__ = ["LPAStar", "lpastar"]


#: Smallest mu8 for which LPA* and D* Lite repair incrementally (below it they restart, see
#: ``_IncrementalBase.incremental``): edge costs are then >= mu8 * voxel, far above the ulp of g.
MIN_MU8_INCREMENTAL = 1e-6


class _IncrementalBase:
    """Graph state shared by LPA* and D* Lite: the capped distance, O and the local updates."""

    def __init__(self, world, start, goal, params: Params, *, voxel=None, origin=None, connectivity=None,
                 danger=None, bias_mode="both", throw: bool = True):
        if not isinstance(throw, (bool, np.bool_)):
            raise ValueError(f"throw must be a bool, got {throw!r}")
        self.throw = bool(throw)
        d2, O, vox, org, self.world = world_inputs(world, voxel, origin, params)
        self.params = params
        self.grid = build_grid(d2, O, vox, org, params, connectivity, danger, bias_mode)
        gr = self.grid
        self.cap = max(gr.mu[1], gr.clearance)
        self._d2 = d2  # the current field (read-only); the capped, padded view is :attr:`d`
        self.O = np.array(O, dtype=bool)
        self.status = 0
        try:
            s, t, self.status = resolve_endpoints(gr, start, goal)
        except PlanningError as e:
            # with throw=False the planner is built anyway and plan() reports the error as a failed
            # Path (the same checks run again there); a point outside the map always raises
            if self.throw or isinstance(e, OutsideMapError):
                raise
            s, t = gr.lin(gr.to_index(start, "start")), gr.lin(gr.to_index(goal, "goal"))
        self.start, self.goal = int(s), int(t)
        # the UAV's own voxel (before any snapping): every repair re-snaps from here, never from a
        # previously snapped start, so the effective start equals a fresh search's on the new map
        self.anchor = int(gr.lin(gr.to_index(start, "start")))
        N = gr.w.size
        self.g = np.full(N, INF)
        self.rhs = np.full(N, INF)
        self.k1 = np.zeros(N)
        self.k2 = np.zeros(N)
        self.heap = np.empty(N, np.int64)
        self.pos = np.full(N, -1, np.int64)
        self.hn = np.zeros(1, np.int64)
        self.expanded_total = 0
        self.timing: dict = {}
        # Repairs are exact only while every edge costs more than the rounding of g: an
        # underconsistent node's stale g must key strictly below the rhs it hands on.  With kappa's
        # minimum mu8 = 0 (kappa = 0 at the kappa minimum) a plateau of zero-cost edges can keep a
        # stale g alive in a cycle, so there every repair restarts the search from scratch.
        self.incremental = gr.mu[2] >= MIN_MU8_INCREMENTAL

    def copy(self):
        """An independent copy of the planner's whole state (e.g. to branch several repairs).

        The World (immutable) is shared, not copied.
        """
        import copy

        memo = {} if self.world is None else {id(self.world): self.world}
        return copy.deepcopy(self, memo)

    # -- map changes: the new World's distance field, copied to the host once per update ------------

    def _as_idx(self, idx) -> np.ndarray:
        """Voxel indices int[K, 3] (or int[3]) as int64[K, 3], checked: integers inside the map."""
        try:
            a = np.asarray(idx, dtype=float)
        except (TypeError, ValueError):
            a = None
        shape_ok = a is not None and (a.shape == (3,) or (a.ndim == 2 and a.shape[1] == 3))
        if not shape_ok or not np.all(np.isfinite(a)) or not np.all(a == np.round(a)):
            raise ValueError(f"obstacle voxel indices idx must be integers int[K, 3], got {np.asarray(idx).tolist()!r}")
        idx = a.reshape(-1, 3).astype(np.int64)
        n = np.asarray(self.grid.shape)
        if np.any(idx < 0) or np.any(idx >= n):
            raise ValueError(f"obstacle voxel indices idx must lie in [0, {self.grid.shape}) per axis")
        return idx

    def _world_of(self, new, base: World | None = None) -> World:
        """The World to install: ``new`` itself (checked against the grid) or one for an O mask
        (an update of ``base``, default the planner's World)."""
        gr = self.grid
        base = self.world if base is None else base
        if isinstance(new, World):
            if new.shape != gr.shape:
                raise ValueError(f"the new World must have the planner's shape {gr.shape}, got {new.shape}")
            hf = new.host_field()
            if not (np.array_equal(hf.voxel, gr.voxel) and np.array_equal(hf.origin, gr.origin)):
                raise ValueError(f"the new World's voxel {hf.voxel.tolist()} / origin {hf.origin.tolist()} differ from "
                                 f"the planner's {gr.voxel.tolist()} / {gr.origin.tolist()}")
            return new
        if np.shape(new) != gr.shape:
            raise ValueError(f"O_new must be a World or a bool mask of the map's shape {gr.shape}, "
                             f"got {type(new).__name__} of shape {np.shape(new)}")
        O_new = _as_mask(new, "O_new")
        if base is None:  # built from a raw d2: a map with everything explored
            m = make_map(O_new, True, gr.origin, gr.voxel)
            return World.from_map(m, self.params, window=(1, 1, 1))
        occ = np.asarray(base.map.occupied, bool)
        exp = np.asarray(base.map.explored, bool)
        # O becomes exactly O_new; occupied-but-unexplored voxels stay as they were
        return base.update(occupied_new=(occ & ~exp) | O_new, explored_new=exp | O_new)

    def _install(self, world: World):
        """Replace the distance field by the World's (host copy); returns (changed nodes, membership changed).

        The weights kappa(d2) (3.5) are recomputed on the whole grid in one numba pass and compared
        with the current ones: the changed nodes are exactly those whose weight or graph membership
        changed, whatever the map change (additions, removals, explorations).
        """
        gr = self.grid
        if world.exact_cap() < self.cap:
            raise ValueError(f"the new World's distance field is exact only below {world.exact_cap()} m; the planner "
                             f"reads it up to max(mu7, clearance) = {self.cap} m (update it with a larger cap)")
        hf = world.host_field()
        delta = _DELTA.get(world)
        if delta is not None and self.world is not None and delta[0]() is self.world:
            # a local World update from the planner's own World: only its changed voxels can change
            vox = delta[1]
            xyz = np.unravel_index(vox, gr.shape)
            lin = np.ravel_multi_index(tuple(a + 1 for a in xyz), gr.pshape).astype(np.int64)
            w_c = _voxel_weights(hf.d2.reshape(-1)[vox], gr.clearance, *gr.mu)
            keep = w_c != gr.w[lin]
            ch, w_c = lin[keep], w_c[keep]
            mem = np.isinf(w_c) != np.isinf(gr.w[ch])
            gr.w[ch] = w_c
            gr.free[lin] = ~hf.O.reshape(-1)[vox]
            self._note(compared=int(vox.size))
        else:
            w_new = _padded_weights(hf.d2, gr.clearance, *gr.mu)
            ch = np.flatnonzero(w_new != gr.w).astype(np.int64)
            mem = np.isinf(w_new[ch]) != np.isinf(gr.w[ch])
            gr.w[:] = w_new
            gr.free[:] = pad(~hf.O, False).ravel()
            self._note(compared=int(gr.w.size))
        self._d2 = hf.d2
        self.O = np.array(hf.O, dtype=bool)
        self.world = world
        return ch, mem

    @property
    def d(self) -> np.ndarray:
        """float64[prod(pshape)]: the capped distance min(d2, cap) (inf where d2 >= cap), padded and flat."""
        return pad(np.where(self._d2 < self.cap, self._d2, INF), 0.0).ravel()

    def _note(self, **kw):
        """Record per-call figures in :attr:`timing` (world_ms, install_ms, rekey_ms, search_ms, extract_ms,
        changed, rekeyed, expanded, compared (the voxels whose weights the install recomputed): where a
        repair's work goes)."""
        t = getattr(self, "timing", None)
        if t is None:
            t = self.timing = {}
        t.update(kw)

    def _effective_start(self) -> int:
        """The start a fresh search would use on the current map: the anchor, or its snap.

        Sets or clears Status.START_SNAPPED accordingly.

        Raises:
            StartInObstacleError: the UAV's voxel now lies in O.
            GoalInObstacleError, GoalOffGraphError: the goal lost its place on the graph.
            UnreachableGoalError: the anchor lost its clearance and no graph voxel is reachable from it.
        """
        gr = self.grid
        a = self.anchor
        if not gr.free[a]:
            raise StartInObstacleError(f"start voxel {_fmt(gr.unlin(a))} now lies in an obstacle (O)")
        self._check_goal()  # before the snap, in a fresh search's order of checks
        self.status &= ~int(Status.START_SNAPPED)
        if np.isfinite(gr.w[a]):
            return a
        s2 = int(_snap(gr.free, gr.w, gr.offs, gr.L, a))
        if s2 < 0:
            raise UnreachableGoalError(
                f"start voxel {_fmt(gr.unlin(a))} is within the planner clearance {gr.clearance:.3f} m of O and no "
                f"graph voxel is reachable from it through free space"
            )
        self.status |= int(Status.START_SNAPPED)
        return s2

    def _check_goal(self):
        gr = self.grid
        if not gr.free[self.goal]:
            raise GoalInObstacleError(f"goal voxel {_fmt(gr.unlin(self.goal))} now lies in an obstacle (O)")
        if not np.isfinite(gr.w[self.goal]):
            raise GoalOffGraphError(
                f"goal voxel {_fmt(gr.unlin(self.goal))} is now within the planner clearance {gr.clearance:.3f} m of O"
            )

    # -- the public repair API, shared by LPA* and D* Lite (subclasses give path, _compute, _repair)

    def plan(self) -> Path:
        """Run (or finish) the search and return the optimal path.

        A repair with no map change: the start is re-derived from the UAV's voxel first, so a
        call after an error (a start in O, a goal off the graph) plans as a fresh search would.
        With ``throw=False`` (constructor) a PlanningError becomes a failed :class:`Path`.
        """
        self.timing = {"world_ms": 0.0, "install_ms": 0.0, "changed": 0}
        return guarded(self.throw, lambda: self._timed_path(self._repair(np.zeros(0, np.int64), np.zeros(0, bool))))

    def update(self, world) -> Path:
        """Install a new map and repair; return the path.

        Args:
            world: the updated :class:`jaxguide.World` (same shape, voxel and origin; e.g.
                ``world.update(occupied_new, explored_new)``), or an O mask bool[nx, ny, nz]
                (additions and removals; a World is built for it: one distance transform).

        The changed nodes are found by comparing the weights of the new field with the current ones.
        """
        t0 = time.perf_counter()
        new = self._world_of(world)
        t1 = time.perf_counter()
        changed = self._install(new)
        t2 = time.perf_counter()
        self.timing = {"world_ms": (t1 - t0) * 1e3, "install_ms": (t2 - t1) * 1e3, "changed": int(changed[0].size)}
        return guarded(self.throw, lambda: self._timed_path(self._repair(*changed)))

    def _timed_path(self, expanded: int) -> Path:
        t0 = time.perf_counter()
        p = self.path(expanded)
        self.timing["extract_ms"] = (time.perf_counter() - t0) * 1e3
        self.timing["expanded"] = int(expanded)
        return p

    def add_obstacles(self, idx) -> Path:
        """Add O voxels int[K, 3] (indices; they become occupied and explored), repair; return the path."""
        idx = self._as_idx(idx)
        O_new = self.O.copy()
        O_new[tuple(idx.T)] = True
        return self.update(O_new)

    def set_danger(self, danger) -> Path:
        """Replace Algorithm 3.3's danger set (bool[nx, ny, nz] or None); repair; return the path."""
        gr = self.grid
        if danger is not None and np.shape(danger) != gr.shape:
            raise ValueError(f"danger must be a bool mask of the map's shape {gr.shape}, got shape {np.shape(danger)}")
        new = np.zeros(gr.w.size, bool) if danger is None else pad(np.asarray(danger, bool), False).ravel()
        diff = np.flatnonzero(new != gr.danger).astype(np.int64)
        gr.danger[:] = new
        # a flag change alters the node's in- and out-edges: treat it like a membership change
        return guarded(self.throw, lambda: self.path(self._repair(diff, np.ones(diff.size, bool))))


def _fmt(idx):
    return tuple(int(i) for i in idx)


# ----------------------------------------------------------------------------------------------
# LPA* kernels


@njit(cache=True, inline="always")
def _cost(w, danger, L, LD, u, v, k):
    """c(u, v = u + offs[k])."""
    if w[u] == np.inf or w[v] == np.inf:
        return np.inf
    return w[v] * (LD[k] if (danger[u] and danger[v]) else L[k])


@njit(cache=True)
def _lpa_queue(g, rhs, k1, k2, heap, pos, hn, u, t, nyz, nz, vx, vy, vz, mu8):
    """Put u in the queue with its key iff it is inconsistent (the heap part of UpdateVertex)."""
    if g[u] != rhs[u]:
        m = min(g[u], rhs[u])
        heap_set(heap, pos, k1, k2, hn, u, m + mu8 * hdist(u, t, nyz, nz, vx, vy, vz), m)
    elif pos[u] >= 0:
        heap_remove(heap, pos, k1, k2, hn, u)


@njit(cache=True)
def _lpa_rhs(w, danger, offs, L, LD, g, u):
    """rhs(u) = min over predecessors p = u - offs[k] of g(p) + c(p, u)."""
    best = np.inf
    if w[u] == np.inf:
        return best
    for k in range(offs.size):
        p = u - offs[k]
        gp = g[p]
        if gp == np.inf or w[p] == np.inf:
            continue
        c = gp + w[u] * (LD[k] if (danger[u] and danger[p]) else L[k])
        if c < best:
            best = c
    return best


@njit(cache=True)
def _lpa_update_nodes(w, danger, offs, L, LD, g, rhs, k1, k2, heap, pos, hn, nodes, s, t, nyz, nz,
                      vx, vy, vz, mu8):
    for u in nodes:
        if u != s:
            rhs[u] = _lpa_rhs(w, danger, offs, L, LD, g, u)
        _lpa_queue(g, rhs, k1, k2, heap, pos, hn, u, t, nyz, nz, vx, vy, vz, mu8)


@njit(cache=True)
def _lpa_compute(w, danger, offs, L, LD, g, rhs, k1, k2, heap, pos, hn, s, t, nyz, nz, vx, vy, vz, mu8):
    """ComputeShortestPath (optimized LPA*); returns the number of expansions."""
    K = offs.size
    expanded = 0
    while hn[0] > 0:
        mt = min(g[t], rhs[t])
        # stop once the top key is above the goal's [mt + h(goal) = mt, mt] (k1 ties within
        # rounding go to k2, exact ties are expanded: key_not_above) and the goal is consistent
        if not key_not_above(k1[0], k2[0], mt, mt) and rhs[t] == g[t]:
            break
        u = heap_pop(heap, pos, k1, k2, hn)
        expanded += 1
        if g[u] > rhs[u]:
            g[u] = rhs[u]
            gu = g[u]
            for k in range(K):
                v = u + offs[k]
                if v == s:
                    continue
                c = _cost(w, danger, L, LD, u, v, k)
                if gu + c < rhs[v]:
                    rhs[v] = gu + c
                    _lpa_queue(g, rhs, k1, k2, heap, pos, hn, v, t, nyz, nz, vx, vy, vz, mu8)
        else:
            gold = g[u]
            g[u] = np.inf
            if u != s:
                rhs[u] = _lpa_rhs(w, danger, offs, L, LD, g, u)
            _lpa_queue(g, rhs, k1, k2, heap, pos, hn, u, t, nyz, nz, vx, vy, vz, mu8)
            for k in range(K):
                v = u + offs[k]
                if v == s:
                    continue
                # only successors whose rhs came through u need a recomputation (edges whose cost
                # changed were recomputed by _lpa_update_nodes, so rhs matches the current costs)
                c = _cost(w, danger, L, LD, u, v, k)
                if c < np.inf and rhs[v] == gold + c:
                    rhs[v] = _lpa_rhs(w, danger, offs, L, LD, g, v)
                    _lpa_queue(g, rhs, k1, k2, heap, pos, hn, v, t, nyz, nz, vx, vy, vz, mu8)
    return expanded


def _lpa_extract(w, danger, offs, L, LD, g, s, t):
    """Backtrack from t along g-consistent predecessors to s (:func:`extract_path`).

    Returns:
        (padded path s..t int64[n], reached s).
    """
    lins, ok = extract_path(w, danger, offs, L, LD, g, t, s, True)
    return lins[::-1].copy(), ok


def _dedupe(changed, member, offs, include_succ_sign=+1):
    """Nodes whose in-edges changed: the changed nodes, plus the neighbours of membership changes."""
    nodes = [changed]
    mc = changed[member]
    if mc.size:
        nodes.append((mc[:, None] + include_succ_sign * offs[None, :]).ravel())
    return np.unique(np.concatenate(nodes))


class LPAStar(_IncrementalBase):
    """Incremental tactical planner (LPA*) with a fixed start and goal and a changing map.

    Args:
        world: a World, a VoxelMap or a distance field d2 float[nx, ny, nz] (m) (see :func:`astar`).
        start, goal: float[3] world positions (m).
        params: jaxguide.Params.
        voxel, origin, connectivity, danger, bias_mode: as in :func:`jaxguide.planning.astar`.
        throw: raise PlanningErrors (default) or return failed Paths (``ok(path.status)`` False);
            a start or goal outside the map raises at construction either way.

    Use :meth:`plan` for the first search, then :meth:`update` (the updated World, or a new O
    mask) or :meth:`add_obstacles` (voxel indices), which install the new distance field and repair
    the search, and return the new optimal :class:`Path`.  :meth:`set_danger` changes Algorithm 3.3's
    danger set (the affected edges are repaired too).

    Example:
        >>> import numpy as np, jaxguide
        >>> d2 = np.full((12, 6, 6), np.inf)
        >>> lpa = LPAStar(d2, (0.0, 0.6, 0.6), (2.2, 0.6, 0.6), jaxguide.TACTICAL, voxel=0.2)
        >>> round(lpa.plan().cost, 6)
        2.2
        >>> lpa.add_obstacles([[6, 3, 3]]).cost > 2.2
        True
    """

    def __init__(self, world, start, goal, params: Params, **kw):
        super().__init__(world, start, goal, params, **kw)
        self.rhs[self.start] = 0.0
        self._queue(self.start)
        self._args()

    def _args(self):
        gr = self.grid
        self._geo = (gr.pshape[1] * gr.pshape[2], gr.pshape[2], *(float(v) for v in gr.voxel), gr.mu[2])

    def _queue(self, u):
        gr = self.grid
        _lpa_queue(self.g, self.rhs, self.k1, self.k2, self.heap, self.pos, self.hn, u, self.goal,
                   gr.pshape[1] * gr.pshape[2], gr.pshape[2], *(float(v) for v in gr.voxel), gr.mu[2])

    def _compute(self) -> int:
        gr = self.grid
        e = _lpa_compute(gr.w, gr.danger, gr.offs, gr.L, gr.LD, self.g, self.rhs, self.k1, self.k2, self.heap,
                         self.pos, self.hn, self.start, self.goal, *self._geo)
        self.expanded_total += int(e)
        return int(e)

    def _reset(self, start: int):
        """Restart the search from a new start voxel (LPA*'s start is fixed)."""
        self.start = int(start)
        self.g[:] = INF
        self.rhs[:] = INF
        self.pos[:] = -1
        self.hn[0] = 0
        self.rhs[self.start] = 0.0
        self._queue(self.start)

    def _repair(self, changed, member) -> int:
        t0 = time.perf_counter()
        # queue the changed nodes first: if the start check below raises, the map change is already
        # in the search state and the next repair completes it
        if changed.size and not self.incremental:
            self._reset(self.start)  # zero-cost edges (mu8 = 0): a repair is not exact, restart
        elif changed.size:
            gr = self.grid
            nodes = _dedupe(changed, member, gr.offs, +1)
            _lpa_update_nodes(gr.w, gr.danger, gr.offs, gr.L, gr.LD, self.g, self.rhs, self.k1, self.k2,
                              self.heap, self.pos, self.hn, nodes, self.start, self.goal, *self._geo)
            self._note(rekeyed=int(nodes.size))
        self._note(rekey_ms=(time.perf_counter() - t0) * 1e3)
        s_eff = self._effective_start()
        if s_eff != self.start:
            # the effective start moved (the UAV's voxel lost or regained its clearance, or its
            # nearest graph voxel changed): LPA*'s start is fixed, so restart from the new one
            self._reset(s_eff)
        t1 = time.perf_counter()
        e = self._compute()
        self._note(search_ms=(time.perf_counter() - t1) * 1e3)
        return e

    def path(self, expanded: int = 0) -> Path:
        """The current optimal path (after :meth:`plan` or a repair).

        Raises:
            UnreachableGoalError: the goal cannot be reached on the current graph.
            PathExtractionError: the search state does not yield a valid path (Status.PATH_BROKEN).
        """
        gr = self.grid
        self._check_goal()
        if not np.isfinite(self.g[self.goal]):
            raise UnreachableGoalError(f"goal voxel {_fmt(gr.unlin(self.goal))} is unreachable on the current graph")
        lins, ok = _lpa_extract(gr.w, gr.danger, gr.offs, gr.L, gr.LD, self.g, self.start, self.goal)
        if not ok:
            raise PathExtractionError(
                f"path extraction broke at voxel {_fmt(gr.unlin(lins[0]))}, {lins.size - 1} steps back from the goal "
                f"voxel {_fmt(gr.unlin(self.goal))}: no predecessor p with g(p) + c(p, v) = g(v) (stale or "
                f"corrupted search state)"
            )
        return make_path(gr, lins, self.g[self.goal], self.status, expanded)


def lpastar(world, start, goal, params: Params, *, throw: bool = True, **kw) -> Path:
    """One LPA* search (equivalent to :func:`astar`, same arguments); see :class:`LPAStar` for repairs."""
    return guarded(throw, lambda: LPAStar(world, start, goal, params, throw=throw, **kw).plan())
