"""The World: everything derived from one voxel map, built once and read by every stage.

A :class:`World` holds the :class:`~jaxguide.voxels.VoxelMap`, its obstacles' set
O = occupied & explored (Remark 3.1), the exact Euclidean distance field of O (one call of
:func:`jaxguide.voxels.distance_transform`: d2 = distance (m) from each voxel centre to the
nearest O voxel centre, its ``nearest`` index and ``has_O``) and O padded once for Bubble Bath's
static gather window (:class:`~jaxguide.corridors.PaddedObstacles`).  The planners
(:mod:`jaxguide.planning`), goal selection (:func:`jaxguide.goals.select_goal`) and Bubble Bath
(:func:`jaxguide.corridors.bubble_bath`) all accept a World and never transform the map again.

A World is a frozen pytree: its arrays are leaves, the grid shape and the gather window are static
(they live in the padded obstacles' meta fields), so ``jax.jit`` / ``vmap`` take it as an argument
and :meth:`World.update` (a new map of the same shape) never recompiles a consumer.  When O only
grows, :meth:`World.update` updates the field locally within a cap (:func:`local_cap`: the largest
distance any consumer reads) instead of transforming the whole map again (issue 20).

Host-side views for the numba planners and the flight metrics are computed once per World object
and cached (:meth:`World.host_field`, :meth:`World.box_distance`).  The host d2 is evaluated in
float64 from the field's ``nearest`` index, d2 = ||(i - nearest(i)) voxel||, the same expression
scipy's ``distance_transform_edt`` evaluates, so it is exact whatever the JAX float dtype.

Example:
    >>> import numpy as np, jaxguide
    >>> occ = np.zeros((8, 6, 5), bool); occ[4, 3, 2] = True
    >>> w = jaxguide.World.from_map(jaxguide.make_map(occ, True, voxel=0.2), jaxguide.TACTICAL)
    >>> w.shape, round(float(w.d2[0, 3, 2]), 6)
    ((8, 6, 5), 0.8)
"""

from __future__ import annotations

import dataclasses
import functools
import math
import weakref
from dataclasses import dataclass
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from numba import njit

from jaxguide import voxels
from jaxguide.voxels import DistanceField, VoxelMap

__all__ = ["World", "HostField", "local_cap"]


class HostField(NamedTuple):
    """NumPy view of a World for host-side code (the numba planners, goal selection).

    Attributes:
        d2: float64[nx, ny, nz], distance (m) from each voxel centre to the nearest O voxel centre
            (0 on O, inf everywhere when O is empty); read-only.
        O: bool[nx, ny, nz], the obstacles' set; read-only.
        voxel: float64[3] (m).  origin: float64[3] (m), centre of voxel (0, 0, 0).
    """

    d2: np.ndarray
    O: np.ndarray
    voxel: np.ndarray
    origin: np.ndarray


#: per-World caches of host-side views (keyed by the World object; entries die with it)
_HOST: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()
_TREE: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()
#: the cap (m) of a World's local updates (recorded by from_map, handed on by update)
_CAP: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()
#: a World's exactness cap (m): min(d2, cap) is exact (absent: the field is exact everywhere)
_EXACT: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()
#: a locally updated World -> (weakref to the World it was updated from, changed voxels as flat
#: C-order indices int64[K]): consumers holding the old World (the planners) update only those
_DELTA: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()

#: site distances one local update may evaluate, per map voxel (and at least LOCAL_BUDGET_MIN), before it
#: gives up for the full transform
LOCAL_BUDGET_PER_VOXEL = 8
LOCAL_BUDGET_MIN = 1 << 18


def local_cap(params) -> float:
    """Cap (m) of :meth:`World.update`'s local update: max(sensing radius, mu7, planner clearance).

    Everything that reads the distance field reads it below this cap: the planners' weights (kappa
    is 1 beyond mu7) and graph membership (d2 > clearance), the nearest obstacle within the sensing
    radius (the MPC reference).
    """
    from jaxguide.params import clearance

    g = params.guidance
    return max(float(g.sensing_radius), float(g.mu7), float(clearance(params)))


def _is_traced(*xs) -> bool:
    return any(isinstance(x, jax.core.Tracer) for x in jax.tree_util.tree_leaves(xs))


def _check_window(window) -> tuple[int, int, int]:
    try:
        W = tuple(int(w) for w in window)
        good = len(W) == 3 and all(float(w) == int(w) and int(w) >= 1 for w in window)
    except (TypeError, ValueError):
        good = False
    if not good:
        raise ValueError(f"window must be 3 integers >= 1 (gather half-widths in voxels), got {window!r}")
    return W


def _mask(x, name: str, shape):
    """x as a bool array of ``shape`` (concrete: bool or exactly 0 / 1; traced: cast)."""
    if np.shape(x) != tuple(shape):
        raise ValueError(f"{name} must be a bool mask of the world's shape {tuple(shape)}, got shape {np.shape(x)}")
    if isinstance(x, jax.core.Tracer):
        return jnp.asarray(x).astype(bool)
    return voxels._as_mask(x, name)


@functools.partial(jax.tree_util.register_dataclass, data_fields=["map", "O", "field", "padded"], meta_fields=[])
@dataclass(frozen=True, eq=False)
class World:
    """One map and everything derived from it (see the module docstring).  Build with :meth:`from_map`.

    Attributes:
        map: the :class:`~jaxguide.voxels.VoxelMap` (occupied, explored, origin f[3] m, voxel f[3] m).
        O: bool[nx, ny, nz], occupied & explored.
        field: :class:`~jaxguide.voxels.DistanceField` of O (d2 f[nx, ny, nz] m, nearest
            int32[nx, ny, nz, 3], has_O bool), from one :func:`jaxguide.voxels.distance_transform`.
        padded: :class:`~jaxguide.corridors.PaddedObstacles`, O padded for Bubble Bath's gather
            window (static ``padded.window``).

    Equality is identity (``eq=False``): host-side caches are keyed by the object.
    """

    map: VoxelMap
    O: Any
    field: DistanceField
    padded: Any

    # -- construction ----------------------------------------------------------------------------

    @staticmethod
    def from_map(voxel_map: VoxelMap, params, *, window=None) -> World:
        """Build the World of ``voxel_map``: O, its distance field (one transform) and padded O.

        Args:
            voxel_map: a :class:`~jaxguide.voxels.VoxelMap` (checked by :func:`~jaxguide.voxels.check_map`).
            params: :class:`jaxguide.Params`; fixes Bubble Bath's gather window when ``window`` is None.
            window: static gather half-widths (3 integers >= 1, voxels); default
                :func:`jaxguide.corridors.bubble_window` ``(params, voxel)``.  A sweep over parameters
                builds one World with the window of the largest values.

        Raises:
            ValueError: a malformed map, a ``params`` that is not a Params, a bad ``window``, or
                ``window=None`` with traced params or voxel.
        """
        from jaxguide.corridors import bubble_window
        from jaxguide.params import Params

        voxels.check_map(voxel_map)
        if window is None:
            if not isinstance(params, Params):
                raise ValueError(f"params must be a jaxguide.Params, got {type(params).__name__}")
            if _is_traced(params, voxel_map.voxel):
                raise ValueError("window= is required when params or the map's voxel are traced: pass "
                                 "window=bubble_window(params, voxel) computed outside jit")
            window = bubble_window(params, np.asarray(voxel_map.voxel, float))
        W = _check_window(window)
        occ, exp = voxel_map.occupied, voxel_map.explored
        if not _is_traced(occ, exp):
            occ, exp = voxels._as_mask(occ, "map.occupied"), voxels._as_mask(exp, "map.explored")
        # concrete origin / voxel stay NumPy float64 (jit converts them; the host views keep full precision)
        org, vox = voxel_map.origin, voxel_map.voxel
        org = org if _is_traced(org) else np.asarray(org, dtype=float)
        vox = vox if _is_traced(vox) else np.asarray(vox, dtype=float)
        m = VoxelMap(occ, exp, org, vox)
        w = World._build(m, W)
        if isinstance(params, Params) and not _is_traced(params.guidance.sensing_radius, params.guidance.mu7):
            try:
                _CAP[w] = local_cap(params)
            except (TypeError, ValueError):  # a parameter that is not a scalar: no local updates
                pass
        return w

    @staticmethod
    def _build(m: VoxelMap, W) -> World:
        from jaxguide.corridors import pad_map

        field = voxels.distance_transform(m)  # the one transform of this map
        O = voxels.obstacles(m)
        return World(m, O, field, pad_map(m, W))

    def update(self, occupied_new=None, explored_new=None, *, cap=None) -> World:
        """A new World for the same grid with new occupancy and / or exploration masks.

        Shapes, origin, voxel and window are kept, so nothing that consumes a World recompiles.
        Works under ``jax.jit`` (masks may be traced).  O usually only grows during a mission
        (explored grows), but any masks are allowed.

        Local update.  When O only grows and everything is concrete, the field is updated locally
        (numba) instead of transformed again: the nearest index changes only at voxels within
        ``cap`` of an added O voxel that is strictly nearer than the current nearest (exact ties
        keep it), so min(d2, cap) equals a full recompute's (the host d2, scipy's expression of
        the nearest index, to rounding: bit for bit where the nearest index is the same; nearest
        indices up to ties; the JAX d2 leaf to its dtype's rounding; beyond the cap d2 may stay
        above the true distance) and every reader of the field reads it below the cap
        (:func:`local_cap`).  The padded obstacles and the
        cached host field are updated at the changed voxels only.  :meth:`exact_cap` tells how far
        a World's field is exact.  A removal, an empty old O, traced masks, no recorded cap, or
        more site distances than ``LOCAL_BUDGET_PER_VOXEL`` per map voxel (at least
        ``LOCAL_BUDGET_MIN``) fall back to one full
        transform.

        Args:
            occupied_new, explored_new: bool[nx, ny, nz] (or exactly 0 / 1), or None to keep the
                current one.
            cap: cap (m) of the local update; default the one recorded by :meth:`from_map`
                (:func:`local_cap` of its params) and handed on by every update; ``math.inf``
                forces the full transform.

        Raises:
            ValueError: a mask of another shape or with values other than 0 / 1, or a cap that is
                not a number > 0.
        """
        m = self.map
        occ = m.occupied if occupied_new is None else _mask(occupied_new, "occupied_new", self.shape)
        exp = m.explored if explored_new is None else _mask(explored_new, "explored_new", self.shape)
        c = _CAP.get(self) if cap is None else cap
        if c is not None:
            try:
                c = float(c)
            except (TypeError, ValueError):
                c = None
            if c is None or not c > 0:
                raise ValueError(f"cap must be a distance > 0 (m) or math.inf, got {cap!r}")
        m2 = m.replace(occupied=occ, explored=exp)
        w = None
        if c is not None and math.isfinite(c) and not _is_traced(self, occ, exp):
            w = self._local_update(m2, c)
        if w is None:
            w = World._build(m2, self.window)
        if c is not None:
            _CAP[w] = c
        return w

    def exact_cap(self) -> float:
        """min(d2, exact_cap()) is exact: inf for a transformed field, the cap after local updates."""
        return _EXACT.get(self, math.inf)

    def _local_update(self, m2: VoxelMap, cap: float):
        """The World of map m2 by a local update of this World's field (see :meth:`update`), or None."""
        if not bool(np.asarray(self.field.has_O)):
            return None
        O_old = np.ascontiguousarray(self.O, dtype=bool)
        O_new = np.ascontiguousarray(np.asarray(m2.occupied, dtype=bool) & np.asarray(m2.explored, dtype=bool))
        added, removed = _added(O_old, O_new)
        if removed:
            return None
        vox = np.asarray(self.voxel, dtype=np.float64)
        shape = self.shape
        N = int(np.prod(shape))
        near = np.array(self.field.nearest, dtype=np.int32)  # a writable host copy
        mark = np.zeros(N, np.bool_)
        changed = np.empty(N, np.int64)
        nchg = 0
        if len(added):
            flat = np.ravel_multi_index(tuple(added.T), shape).astype(np.int64)
            near.reshape(-1, 3)[flat] = added  # an added voxel is its own nearest
            mark[flat] = True
            changed[: len(flat)] = flat
            nchg = len(flat)
            sites = _boundary(O_new, added)
            budget = max(LOCAL_BUDGET_PER_VOXEL * N, LOCAL_BUDGET_MIN)
            work = 0
            if len(sites):
                labels, n = _cluster_sites(sites, np.asarray(shape, np.int64))
                order = np.argsort(labels, kind="stable")
                bounds = np.searchsorted(labels[order], np.arange(n + 1))
                for c in range(n):
                    sc = np.ascontiguousarray(sites[order[bounds[c]:bounds[c + 1]]])
                    nchg, wk = _local_nearest(near, vox, sc, sc.min(0), sc.max(0), cap, budget - work, changed, nchg,
                                              mark)
                    if wk < 0:
                        return None
                    work += wk
        changed = changed[:nchg].copy()
        # the d2 leaf at the changed voxels, in the field's dtype (the transform's own expression
        # for isotropic voxels: sqrt of the integer squared count times the voxel edge)
        near_c = near.reshape(-1, 3)[changed]
        idx_c = np.stack(np.unravel_index(changed, shape), -1)
        diff = (near_c - idx_c).astype(np.float64) * vox
        dsq = diff[:, 0] * diff[:, 0] + diff[:, 1] * diff[:, 1] + diff[:, 2] * diff[:, 2]
        d2 = np.array(self.field.d2)
        dt = d2.dtype
        if vox[0] == vox[1] == vox[2]:
            isq = ((near_c - idx_c).astype(np.int64) ** 2).sum(1)
            vals = np.sqrt(isq.astype(dt)) * dt.type(vox[0])
        else:
            vals = np.sqrt(dsq).astype(dt)
        d2.reshape(-1)[changed] = vals
        field = voxels.DistanceField(_to_jax(d2), _to_jax(near), self.field.has_O)
        # padded O: set the added voxels
        pd = self.padded
        flat_p = np.array(pd.flat)
        if len(added):
            off = np.array([2 * w + 1 for w in pd.window])
            flat_p[np.ravel_multi_index(tuple((added + off).T), pd.pshape)] = True
        padded = dataclasses.replace(pd, flat=_to_jax(flat_p))
        w = World(m2, _to_jax(O_new), field, padded)
        hf = _HOST.get(self)
        if hf is not None:  # the cached host field, at the changed voxels only
            hd = hf.d2.copy()
            hd.reshape(-1)[changed] = np.sqrt(dsq)
            O_h = O_new.copy()
            for x in (hd, O_h):
                x.setflags(write=False)
            _HOST[w] = HostField(hd, O_h, hf.voxel, hf.origin)
        _EXACT[w] = min(cap, self.exact_cap())
        _DELTA[w] = (weakref.ref(self), changed)
        return w

    # -- accessors -------------------------------------------------------------------------------

    @property
    def obstacles(self):
        """bool[nx, ny, nz], O = occupied & explored."""
        return self.O

    @property
    def d2(self):
        """f[nx, ny, nz], distance (m) from each voxel centre to the nearest O voxel centre."""
        return self.field.d2

    @property
    def voxel(self):
        """f[3], voxel edges (m)."""
        return self.map.voxel

    @property
    def origin(self):
        """f[3], world position (m) of the centre of voxel (0, 0, 0)."""
        return self.map.origin

    @property
    def shape(self) -> tuple[int, int, int]:
        """Grid shape (nx, ny, nz) (static)."""
        return tuple(int(s) for s in self.padded.shape)

    @property
    def window(self) -> tuple[int, int, int]:
        """Bubble Bath's static gather half-widths (voxels)."""
        return tuple(self.padded.window)

    # -- host-side views (cached per World) ------------------------------------------------------

    def _require_concrete(self, what: str):
        if _is_traced(self):
            raise ValueError(f"World.{what} needs a concrete World (it runs on the host), got a traced one "
                             "(call it outside jit)")

    def host_field(self) -> HostField:
        """:class:`HostField` (float64 d2, O, voxel, origin as NumPy), computed once per World.

        d2 = ||(i - nearest(i)) voxel|| in float64 from the field's nearest-O index (scipy's own
        expression, exact whatever the JAX dtype); inf everywhere when O is empty.  The voxel is
        the World's own (float64 for a World built eagerly; a World returned from a jit with x64
        off carries float32 voxel and origin).
        """
        hf = _HOST.get(self)
        if hf is not None:
            return hf
        self._require_concrete("host_field")
        vox = np.asarray(self.voxel, dtype=np.float64)
        org = np.asarray(self.origin, dtype=np.float64)
        O = np.asarray(self.O, dtype=bool)
        if bool(np.asarray(self.field.has_O)):
            near = np.asarray(self.field.nearest)
            d = np.zeros(O.shape)
            for a, n in enumerate(O.shape):
                shp = [1, 1, 1]
                shp[a] = n
                dx = (near[..., a] - np.arange(n).reshape(shp)).astype(np.float64) * vox[a]
                d += dx * dx
            d2 = np.sqrt(d)
        else:
            d2 = np.full(O.shape, np.inf)
        for x in (d2, O, vox, org):
            x.setflags(write=False)
        hf = HostField(d2, O, vox, org)
        _HOST[self] = hf
        return hf

    def _tree(self):
        t = _TREE.get(self)
        if t is None:
            from scipy.spatial import cKDTree

            self._require_concrete("box_distance")
            hf = self.host_field()
            centres = hf.origin + np.argwhere(hf.O) * hf.voxel
            t = (cKDTree(centres) if len(centres) else None, centres)
            _TREE[self] = t
        return t

    def _points(self, points) -> np.ndarray:
        try:
            p = np.asarray(points, dtype=np.float64)
        except (TypeError, ValueError):
            p = None
        if p is None or p.ndim != 2 or p.shape[1] != 3 or not np.all(np.isfinite(p)):
            raise ValueError(f"points must be finite world positions f[T, 3] (m), got shape {np.shape(points)}")
        return p

    def distance_metrics(self, points) -> tuple[np.ndarray, np.ndarray]:
        """Exact distances (m) from points f[T, 3] to O: (to the nearest O voxel centre, to the nearest O voxel box).

        A box is the closed voxel [centre - voxel / 2, centre + voxel / 2]: a point inside or on a
        face of an O voxel is at box distance 0.  Both are inf when O is empty.  The KD-tree of
        O's centres is built once per World.
        """
        p = self._points(points)
        tree, centres = self._tree()
        if tree is None:
            inf = np.full(len(p), np.inf)
            return inf, inf.copy()
        d_c, _ = tree.query(p)
        half = 0.5 * self.host_field().voxel
        # the nearest box is among the boxes whose centres lie within d_c + half-diagonal
        rad = d_c + np.linalg.norm(half) + 1e-9
        d_box = np.empty(len(p))
        for n, (q, r) in enumerate(zip(p, rad, strict=True)):
            cand = centres[tree.query_ball_point(q, r)]
            e = np.maximum(np.abs(cand - q) - half, 0.0)
            d_box[n] = np.sqrt((e * e).sum(1)).min()
        return np.asarray(d_c, float), d_box

    def box_distance(self, points) -> np.ndarray:
        """float64[T]: exact distance (m) from points f[T, 3] to the nearest O voxel box.

        See :meth:`distance_metrics` (inf when O is empty; 0 inside or on a face of an O voxel).
        """
        return self.distance_metrics(points)[1]


def as_world(src, params, *, where: str = "planning") -> World:
    """``src`` if it is a World, else ``World.from_map(src, params)`` for a VoxelMap (one transform)."""
    if isinstance(src, World):
        return src
    if isinstance(src, VoxelMap) or (hasattr(src, "occupied") and hasattr(src, "explored")):
        return World.from_map(src, params)
    raise ValueError(f"{where}: the map must be a jaxguide.World or a VoxelMap, got {type(src).__name__}")


# ----------------------------------------------------------------------------------------------
# local distance update for added obstacles (numba)


def _to_jax(a: np.ndarray):
    """An uncommitted JAX array of a NumPy array this module owns and never writes again (like the
    transform's outputs, so a jitted consumer does not recompile; ``may_alias`` skips the slow copy path)."""
    return jax.device_put(a, may_alias=True)


@njit(cache=True)
def _added(O_old, O_new):
    """(voxels in O_new but not O_old int64[m, 3], whether some O_old voxel is missing from O_new)."""
    nx, ny, nz = O_old.shape
    n = 0
    removed = False
    for x in range(nx):
        for y in range(ny):
            for z in range(nz):
                if O_new[x, y, z] != O_old[x, y, z]:
                    if O_new[x, y, z]:
                        n += 1
                    else:
                        removed = True
    out = np.empty((n, 3), np.int64)
    i = 0
    if n:
        for x in range(nx):
            for y in range(ny):
                for z in range(nz):
                    if O_new[x, y, z] and not O_old[x, y, z]:
                        out[i, 0], out[i, 1], out[i, 2] = x, y, z
                        i += 1
    return out, removed


@njit(cache=True)
def _cluster_sites(sites, shape):
    """Connected components (26-neighbourhood) of the sites int64[m, 3]: labels int64[m], count.

    A dense id grid over the sites' bounding box and a union-find over face/edge/corner neighbours.
    """
    m = sites.shape[0]
    lo = np.empty(3, np.int64)
    hi = np.empty(3, np.int64)
    for a in range(3):
        lo[a] = sites[0, a]
        hi[a] = sites[0, a]
    for i in range(m):
        for a in range(3):
            lo[a] = min(lo[a], sites[i, a])
            hi[a] = max(hi[a], sites[i, a])
    bx, by, bz = hi[0] - lo[0] + 1, hi[1] - lo[1] + 1, hi[2] - lo[2] + 1
    ids = np.full((bx, by, bz), -1, np.int64)
    for i in range(m):
        ids[sites[i, 0] - lo[0], sites[i, 1] - lo[1], sites[i, 2] - lo[2]] = i
    parent = np.arange(m)
    for i in range(m):
        x, y, z = sites[i, 0] - lo[0], sites[i, 1] - lo[1], sites[i, 2] - lo[2]
        for dx in range(-1, 2):
            for dy in range(-1, 2):
                for dz in range(-1, 2):
                    xx, yy, zz = x + dx, y + dy, z + dz
                    if xx < 0 or yy < 0 or zz < 0 or xx >= bx or yy >= by or zz >= bz:
                        continue
                    j = ids[xx, yy, zz]
                    if j < 0:
                        continue
                    a, b = i, j
                    while parent[a] != a:
                        a = parent[a]
                    while parent[b] != b:
                        b = parent[b]
                    if a != b:
                        parent[max(a, b)] = min(a, b)
    labels = np.empty(m, np.int64)
    root_label = np.full(m, -1, np.int64)
    n = 0
    for i in range(m):
        r = i
        while parent[r] != r:
            r = parent[r]
        if root_label[r] < 0:
            root_label[r] = n
            n += 1
        labels[i] = root_label[r]
    return labels, n


@njit(cache=True)
def _local_nearest(near, vox, sites, lo, hi, cap, budget, changed, nchg, mark):
    """Lower the nearest-O index ``near`` (in place) to the sites where a site is strictly nearer.

    ``sites`` int64[m, 3] is one cluster with bounding box [lo, hi]; only voxels within ``cap`` (m)
    of it are visited (the box grown by cap; rows and voxels whose distance to the bounding box
    already reaches cap or the current distance are skipped).  Distances are compared as the float64
    sum of squares sum_a ((near_a - i_a) vox_a)^2, the expression of the host field, so an exact tie
    keeps the current index.  Changed voxels (flat C-order indices) are appended to ``changed``
    once (``mark``).  Returns (nchg, work) with work the site distances evaluated, or work = -1 when
    ``budget`` is exceeded (the caller then recomputes the whole field).
    """
    nx, ny, nz = near.shape[0], near.shape[1], near.shape[2]
    vx, vy, vz = vox[0], vox[1], vox[2]
    cap2 = cap * cap
    r = np.empty(3, np.int64)
    for a in range(3):
        r[a] = int(math.floor(cap / vox[a])) + 1
    x0, x1 = max(lo[0] - r[0], 0), min(hi[0] + r[0], nx - 1)
    y0, y1 = max(lo[1] - r[1], 0), min(hi[1] + r[1], ny - 1)
    z0, z1 = max(lo[2] - r[2], 0), min(hi[2] + r[2], nz - 1)
    m = sites.shape[0]
    work = 0
    for x in range(x0, x1 + 1):
        ex = (lo[0] - x) * vx if x < lo[0] else ((x - hi[0]) * vx if x > hi[0] else 0.0)
        for y in range(y0, y1 + 1):
            ey = (lo[1] - y) * vy if y < lo[1] else ((y - hi[1]) * vy if y > hi[1] else 0.0)
            lxy = ex * ex + ey * ey
            if lxy > cap2:
                continue
            for z in range(z0, z1 + 1):
                ez = (lo[2] - z) * vz if z < lo[2] else ((z - hi[2]) * vz if z > hi[2] else 0.0)
                lb = lxy + ez * ez  # squared distance to the bounding box: a lower bound
                if lb > cap2:
                    continue
                dx = (near[x, y, z, 0] - x) * vx
                dy = (near[x, y, z, 1] - y) * vy
                dz = (near[x, y, z, 2] - z) * vz
                cur = dx * dx + dy * dy + dz * dz
                if lb >= cur:
                    continue
                best, bi = cur, -1
                for i in range(m):
                    dx = (sites[i, 0] - x) * vx
                    dy = (sites[i, 1] - y) * vy
                    dz = (sites[i, 2] - z) * vz
                    s = dx * dx + dy * dy + dz * dz
                    if s < best:
                        best, bi = s, i
                work += m
                if work > budget:
                    return nchg, -1
                if bi >= 0 and best <= cap2:
                    near[x, y, z, 0] = sites[bi, 0]
                    near[x, y, z, 1] = sites[bi, 1]
                    near[x, y, z, 2] = sites[bi, 2]
                    f = (x * ny + y) * nz + z
                    if not mark[f]:
                        mark[f] = True
                        changed[nchg] = f
                        nchg += 1
    return nchg, work


@njit(cache=True)
def _boundary(O, added):
    """The added O voxels int64[m, 3] with a face neighbour inside the grid that is not in O.

    Only those can be strictly nearest to a voxel outside O: from any other one a face step toward
    the voxel stays inside the grid and in O and is strictly closer.
    """
    nx, ny, nz = O.shape
    keep = np.zeros(added.shape[0], np.bool_)
    for i in range(added.shape[0]):
        x, y, z = added[i, 0], added[i, 1], added[i, 2]
        b = False
        if x > 0 and not O[x - 1, y, z]:
            b = True
        elif x < nx - 1 and not O[x + 1, y, z]:
            b = True
        elif y > 0 and not O[x, y - 1, z]:
            b = True
        elif y < ny - 1 and not O[x, y + 1, z]:
            b = True
        elif z > 0 and not O[x, y, z - 1]:
            b = True
        elif z < nz - 1 and not O[x, y, z + 1]:
            b = True
        keep[i] = b
    return added[keep]
