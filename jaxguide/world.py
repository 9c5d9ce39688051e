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
and :meth:`World.update` (a new map of the same shape) never recompiles a consumer.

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

import functools
import weakref
from dataclasses import dataclass
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxguide import voxels
from jaxguide.voxels import DistanceField, VoxelMap

__all__ = ["World", "HostField"]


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
        return World._build(m, W)

    @staticmethod
    def _build(m: VoxelMap, W) -> World:
        from jaxguide.corridors import pad_map

        field = voxels.distance_transform(m)  # the one transform of this map
        O = voxels.obstacles(m)
        return World(m, O, field, pad_map(m, W))

    def update(self, occupied_new=None, explored_new=None) -> World:
        """A new World for the same grid with new occupancy and / or exploration masks.

        Shapes, origin, voxel and window are kept, so nothing that consumes a World recompiles;
        one distance transform.  Works under ``jax.jit`` (masks may be traced).  O usually only
        grows during a mission (explored grows), but any masks are allowed.

        Args:
            occupied_new, explored_new: bool[nx, ny, nz] (or exactly 0 / 1), or None to keep the
                current one.

        Raises:
            ValueError: a mask of another shape or with values other than 0 / 1.
        """
        m = self.map
        occ = m.occupied if occupied_new is None else _mask(occupied_new, "occupied_new", self.shape)
        exp = m.explored if explored_new is None else _mask(explored_new, "explored_new", self.shape)
        return World._build(m.replace(occupied=occ, explored=exp), self.window)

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
