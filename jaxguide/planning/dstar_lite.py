"""D* Lite (Koenig & Likhachev 2002) over the tactical voxel graph: a moving start and a changing map.

Same costs as :mod:`jaxguide.planning.astar` ((3.3)-(3.5)).  D* Lite searches backward from the
goal: g(v) is the cost-to-go, rhs(v) = min_{s in succ(v)} c(v, s) + g(s), and the queue holds the
inconsistent nodes keyed by [min(g, rhs) + h(start, v) + km, min(g, rhs)], h(a, b) = mu8 ||a - b||
(consistent, (3.4)).  When the UAV moves, km grows by h(old start, new start) so the old keys
stay lower bounds and nothing is re-keyed eagerly; when edge costs change, only the tails of the
changed edges are re-examined.  Map updates use the exact local update of the capped distance
field described in :mod:`jaxguide.planning.lpastar`; the stop test, the restarts at mu8 = 0 and
the verified path extraction (PathExtractionError) are the ones described there too.
"""

from __future__ import annotations

import time

import numpy as np
from numba import njit

from jaxguide.params import Params
from jaxguide.planning._core import (
    Path,
    PathExtractionError,
    StartInObstacleError,
    UnreachableGoalError,
    extract_path,
    guarded,
    hdist,
    heap_remove,
    heap_set,
    key_not_above,
    make_path,
)
from jaxguide.planning.lpastar import _fmt, _IncrementalBase

__all__ = ["DStarLite"]


@njit(cache=True)
def _ds_queue(g, rhs, k1, k2, heap, pos, hn, u, s, km, nyz, nz, vx, vy, vz, mu8):
    if g[u] != rhs[u]:
        m = min(g[u], rhs[u])
        heap_set(heap, pos, k1, k2, hn, u, m + mu8 * hdist(u, s, nyz, nz, vx, vy, vz) + km, m)
    elif pos[u] >= 0:
        heap_remove(heap, pos, k1, k2, hn, u)


@njit(cache=True)
def _ds_rhs(w, danger, offs, L, LD, g, u):
    """rhs(u) = min over successors v = u + offs[k] of c(u, v) + g(v)."""
    best = np.inf
    if w[u] == np.inf:
        return best
    for k in range(offs.size):
        v = u + offs[k]
        gv = g[v]
        if gv == np.inf or w[v] == np.inf:
            continue
        c = w[v] * (LD[k] if (danger[u] and danger[v]) else L[k]) + gv
        if c < best:
            best = c
    return best


@njit(cache=True)
def _ds_update_nodes(w, danger, offs, L, LD, g, rhs, k1, k2, heap, pos, hn, nodes, s, t, km, nyz, nz,
                     vx, vy, vz, mu8):
    for u in nodes:
        if u != t:
            rhs[u] = _ds_rhs(w, danger, offs, L, LD, g, u)
        _ds_queue(g, rhs, k1, k2, heap, pos, hn, u, s, km, nyz, nz, vx, vy, vz, mu8)


@njit(cache=True)
def _ds_compute(w, danger, offs, L, LD, g, rhs, k1, k2, heap, pos, hn, s, t, km, nyz, nz, vx, vy, vz, mu8):
    """ComputeShortestPath of the optimized D* Lite; returns the number of expansions."""
    K = offs.size
    expanded = 0
    while hn[0] > 0:
        u = heap[0]
        ms = min(g[s], rhs[s])
        ks1 = ms + km  # h(s, s) = 0
        old1, old2 = k1[0], k2[0]
        # stop once the top key is above the start's (key_not_above: k1 ties within rounding go to
        # k2, exact ties are expanded; km adds its own rounding) and the start is consistent
        if not key_not_above(old1, old2, ks1, ms) and rhs[s] == g[s]:
            break
        expanded += 1
        m = min(g[u], rhs[u])
        new1 = m + mu8 * hdist(u, s, nyz, nz, vx, vy, vz) + km
        if old1 < new1 or (old1 == new1 and old2 < m):
            heap_set(heap, pos, k1, k2, hn, u, new1, m)
        elif g[u] > rhs[u]:
            g[u] = rhs[u]
            heap_remove(heap, pos, k1, k2, hn, u)
            gu = g[u]
            if w[u] == np.inf:
                continue
            for k in range(K):
                p = u - offs[k]
                if p == t or w[p] == np.inf:
                    continue
                c = w[u] * (LD[k] if (danger[u] and danger[p]) else L[k]) + gu
                if c < rhs[p]:
                    rhs[p] = c
                    _ds_queue(g, rhs, k1, k2, heap, pos, hn, p, s, km, nyz, nz, vx, vy, vz, mu8)
        else:
            gold = g[u]
            g[u] = np.inf
            if u != t:
                rhs[u] = _ds_rhs(w, danger, offs, L, LD, g, u)
            _ds_queue(g, rhs, k1, k2, heap, pos, hn, u, s, km, nyz, nz, vx, vy, vz, mu8)
            if w[u] == np.inf:
                continue
            for k in range(K):
                p = u - offs[k]
                if p == t or w[p] == np.inf:
                    continue
                c = w[u] * (LD[k] if (danger[u] and danger[p]) else L[k]) + gold
                if rhs[p] == c:
                    rhs[p] = _ds_rhs(w, danger, offs, L, LD, g, p)
                    _ds_queue(g, rhs, k1, k2, heap, pos, hn, p, s, km, nyz, nz, vx, vy, vz, mu8)
    return expanded


def _ds_extract(w, danger, offs, L, LD, g, s, t):
    """Descend from s along g-consistent successors to t (:func:`extract_path`).

    Returns:
        (padded path s..t int64[n], reached t).
    """
    return extract_path(w, danger, offs, L, LD, g, s, t, False)


class DStarLite(_IncrementalBase):
    """Incremental tactical planner with a moving start (D* Lite).

    Args:
        world: a World, a VoxelMap or a distance field d2 float[nx, ny, nz] (m) (see :func:`astar`).
        start, goal: float[3] world positions (m).
        params: jaxguide.Params.
        voxel, origin, connectivity, danger, bias_mode: as in :func:`jaxguide.planning.astar`.
        throw: raise PlanningErrors (default) or return failed Paths (``ok(path.status)`` False).

    :meth:`plan` runs the first search; :meth:`move_start` moves the UAV (a start within the
    clearance snaps to the nearest graph voxel, Status.START_SNAPPED); :meth:`add_obstacles` /
    :meth:`update` (a new World or O mask) install the new distance field and repair.  Each returns the optimal
    :class:`Path` from the current start.

    Example:
        >>> import numpy as np, jaxguide
        >>> d2 = np.full((12, 6, 6), np.inf)
        >>> ds = DStarLite(d2, (0.0, 0.6, 0.6), (2.2, 0.6, 0.6), jaxguide.TACTICAL, voxel=0.2)
        >>> round(ds.plan().cost, 6), round(ds.move_start((1.0, 0.6, 0.6)).cost, 6)
        (2.2, 1.2)
    """

    def __init__(self, world, start, goal, params: Params, **kw):
        super().__init__(world, start, goal, params, **kw)
        self.km = 0.0
        self.last = self.start
        self.rhs[self.goal] = 0.0
        gr = self.grid
        self._geo = (gr.pshape[1] * gr.pshape[2], gr.pshape[2], *(float(v) for v in gr.voxel), gr.mu[2])
        _ds_queue(self.g, self.rhs, self.k1, self.k2, self.heap, self.pos, self.hn, self.goal, self.start,
                  self.km, *self._geo)

    def _compute(self) -> int:
        gr = self.grid
        e = _ds_compute(gr.w, gr.danger, gr.offs, gr.L, gr.LD, self.g, self.rhs, self.k1, self.k2, self.heap,
                        self.pos, self.hn, self.start, self.goal, self.km, *self._geo)
        self.expanded_total += int(e)
        return int(e)

    def _restart(self):
        """Forget the search (with mu8 = 0, where repairs are not exact) and start it again."""
        self.g[:] = np.inf
        self.rhs[:] = np.inf
        self.pos[:] = -1
        self.hn[0] = 0
        self.km = 0.0
        self.last = self.start
        self.rhs[self.goal] = 0.0
        _ds_queue(self.g, self.rhs, self.k1, self.k2, self.heap, self.pos, self.hn, self.goal, self.start,
                  self.km, *self._geo)

    def _repair(self, changed, member) -> int:
        self._queue_changes(changed, member)
        return self._finish()

    def _queue_changes(self, changed, member):
        """The re-keying half of a repair: re-examine the tails of the changed edges (queue them).

        The state stays valid with the queue pending; :meth:`_finish` (any later repair) completes it.
        """
        t0 = time.perf_counter()
        if changed.size and not self.incremental:
            # zero-cost edges (mu8 = 0): a repair is not exact, restart (before the start check, which
            # may raise: the fresh search is valid for any start and the next call completes it)
            self._restart()
        elif changed.size:
            gr = self.grid
            # a weight change at v alters the edges into v: re-examine v's predecessors; a
            # membership change alters v's out-edges too: re-examine v itself
            preds = (changed[:, None] - gr.offs[None, :]).ravel()
            nodes = np.unique(np.concatenate([preds, changed[member]]))
            _ds_update_nodes(gr.w, gr.danger, gr.offs, gr.L, gr.LD, self.g, self.rhs, self.k1, self.k2,
                             self.heap, self.pos, self.hn, nodes, self.start, self.goal, self.km, *self._geo)
            self._note(rekeyed=int(nodes.size))
        self._note(rekey_ms=(time.perf_counter() - t0) * 1e3)

    def _finish(self) -> int:
        """The search half of a repair: move to the effective start and run ComputeShortestPath."""
        s_eff = self._effective_start()  # re-snap from the UAV's voxel, not the previous snap
        if s_eff != self.start:
            self._move_to(s_eff)
        t1 = time.perf_counter()
        e = self._compute()
        self._note(search_ms=(time.perf_counter() - t1) * 1e3)
        return e

    def _move_to(self, s_new: int):
        gr = self.grid
        self.km += gr.mu[2] * float(np.linalg.norm((gr.unlin(self.last) - gr.unlin(s_new)) * gr.voxel))
        self.last = self.start = int(s_new)

    def path(self, expanded: int = 0) -> Path:
        """The current optimal path from the current start.

        Raises:
            UnreachableGoalError: the goal cannot be reached on the current graph.
            PathExtractionError: the search state does not yield a valid path (Status.PATH_BROKEN).
        """
        gr = self.grid
        self._check_goal()
        if not np.isfinite(self.rhs[self.start]) and not np.isfinite(self.g[self.start]):
            raise UnreachableGoalError(
                f"goal voxel {_fmt(gr.unlin(self.goal))} is unreachable from {_fmt(gr.unlin(self.start))}"
            )
        lins, ok = _ds_extract(gr.w, gr.danger, gr.offs, gr.L, gr.LD, self.g, self.start, self.goal)
        if not ok:
            raise PathExtractionError(
                f"path extraction broke at voxel {_fmt(gr.unlin(lins[-1]))}, {lins.size - 1} steps from the start "
                f"voxel {_fmt(gr.unlin(self.start))}: no successor v with c(u, v) + g(v) = g(u) (stale or "
                f"corrupted search state)"
            )
        return make_path(gr, lins, min(self.g[self.start], self.rhs[self.start]), self.status, expanded)

    def move_start(self, new_start) -> Path:
        """Move the UAV to world position new_start float[3] (m); return the path from there.

        The UAV's voxel is recorded even when planning from it fails (e.g. UnreachableGoalError):
        later calls plan from there, as a fresh search would.
        """

        def move():
            self.set_anchor(new_start)
            return self.plan()  # checks the goal, snaps the start, moves it (km) and repairs

        return guarded(self.throw, move)

    def set_anchor(self, new_start) -> None:
        """Record the UAV's voxel at world position new_start float[3] (m) without replanning.

        Raises:
            ValueError: outside the map; StartInObstacleError: the voxel lies in O.
        """
        gr = self.grid
        si = gr.to_index(new_start, "new_start")
        s = gr.lin(si)
        if not gr.free[s]:
            raise StartInObstacleError(f"new_start {np.asarray(new_start).tolist()} m (voxel {si}) lies in O")
        self.anchor = int(s)
