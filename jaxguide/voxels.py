"""Voxel maps: the map pytree, world <-> index conversion, the distance transform, ray casting.

A :class:`VoxelMap` is a regular grid of ``nx x ny x nz`` voxels with (possibly anisotropic)
edges ``voxel = (vx, vy, vz)`` in metres.  ``origin`` is the world position of the centre of
voxel (0, 0, 0), so voxel ``i`` covers ``origin + (i - 1/2) voxel <= x < origin + (i + 1/2) voxel``
and ``index = floor((x - origin) / voxel + 1/2)`` (round half up, so a point on a face belongs
to the voxel above it, the same convention the ray caster uses when it crosses that face).

The obstacles' set is ``O = occupied & explored`` (Remark 3.1: unexplored voxels count as free).

``distance_transform`` computes, for every voxel centre, the exact Euclidean distance d2 (m) to
the nearest O voxel centre and that voxel's index, in JAX, by three separable 1-D passes
(Felzenszwalb & Huttenlocher's decomposition of the squared EDT, with voxel-size weights):

    pass x:  g1[i, j, k] = min_{i'} (O[i', j, k] ? ((i - i') vx)^2 : inf)
    pass y:  g2[i, j, k] = min_{j'} g1[i, j', k] + ((j - j') vy)^2
    pass z:  d2^2[i, j, k] = min_{k'} g2[i, j, k'] + ((k - k') vz)^2

Pass x is linear (nearest O to the left and to the right by a running max / min).  Passes y and
z evaluate the 1-D lower envelope as a dense min-plus product over the line (O(n^2) per line
instead of the sequential O(n) parabola scan), reduced over the line in blocks of 16 so that XLA
fuses each block into one vectorised loop; on isotropic voxels the value and its argmin come from
one integer min over packed keys.  This is faster than a scanned, data-dependent envelope
construction and exact all the same.  Ties in the argmin go to the smallest index along the pass.

``ray_cast`` is the Amanatides & Woo voxel traversal, batched over rays with ``vmap`` and driven by
a ``lax.scan`` of static length ``max_steps``.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxguide.status import Status

__all__ = [
    "VoxelMap",
    "make_map",
    "check_map",
    "obstacles",
    "world_to_index",
    "index_to_world",
    "in_bounds",
    "distance_transform",
    "distance_transform_np",
    "DistanceField",
    "ray_cast",
    "RayCast",
    "scatter_mask",
]


@functools.partial(
    jax.tree_util.register_dataclass,
    data_fields=["occupied", "explored", "origin", "voxel"],
    meta_fields=[],
)
@dataclass(frozen=True)
class VoxelMap:
    """A voxel map (SPEC, Voxel map).  All fields are pytree leaves.

    Attributes:
        occupied: bool[nx, ny, nz], the ground truth (what the camera sees).
        explored: bool[nx, ny, nz], voxels classified by the navigation system so far.
        origin: f[3], world position (m) of the centre of voxel (0, 0, 0).
        voxel: f[3], voxel edges (m) along x, y, z.
    """

    occupied: Any
    explored: Any
    origin: Any
    voxel: Any

    @property
    def shape(self) -> tuple[int, int, int]:
        """Grid shape (nx, ny, nz) (static)."""
        return tuple(int(s) for s in self.occupied.shape[-3:])

    def replace(self, **kw) -> VoxelMap:
        """A copy with the given fields replaced."""
        d = {k: getattr(self, k) for k in ("occupied", "explored", "origin", "voxel")}
        d.update(kw)
        return VoxelMap(**d)


def _as_mask(x, name: str) -> np.ndarray:
    """x as a NumPy bool array, accepting only bool or numbers exactly 0 / 1 (no truthiness casts)."""
    if isinstance(x, (str, bytes)):
        raise ValueError(f"{name} must be bool or 0/1 (integers or floats exactly 0 or 1), got a string {x!r}")
    dt = getattr(x, "dtype", None)
    if dt is not None and np.dtype(dt) == np.bool_:
        return np.asarray(x)
    a = np.asarray(x)
    if a.dtype == np.bool_:
        return a
    if a.dtype == object and all(isinstance(e, (bool, int, float, np.bool_, np.integer, np.floating)) for e in a.flat):
        a = a.astype(float)  # e.g. a list mixing True and 1.0
    if a.dtype.kind not in "iuf":
        raise ValueError(f"{name} must be bool or 0/1 (integers or floats exactly 0 or 1), got dtype {a.dtype}")
    bad = ~((a == 0) | (a == 1))  # NaN, -1, 0.4 are neither
    if bad.any():
        v = a[bad].flat[0].item()
        raise ValueError(f"{name} must be bool or 0/1 (integers or floats exactly 0 or 1), got {v!r} at voxel "
                         f"{tuple(int(i) for i in np.argwhere(bad)[0])}")
    return a != 0


def check_map(m: VoxelMap) -> VoxelMap:
    """Validate a concrete map at the API boundary; returns it unchanged.

    Raises:
        ValueError: naming the field and its allowed form, if ``occupied`` / ``explored`` are not
            3-D arrays of equal shape (each axis >= 1) holding bool or 0/1, or ``origin`` /
            ``voxel`` are not 3 finite numbers (``voxel`` > 0).  Traced fields are checked for
            shape only.
    """
    if not all(hasattr(m, f) for f in ("occupied", "explored", "origin", "voxel")):
        raise ValueError(f"map must be a jaxguide.voxels.VoxelMap (occupied, explored, origin, voxel), "
                         f"got {type(m).__name__}")
    occ = np.shape(m.occupied)
    exp = np.shape(m.explored)
    if len(occ) != 3 or min(occ, default=0) < 1:
        raise ValueError(f"map.occupied must be a 3-D array [nx, ny, nz] with every axis >= 1, got shape {occ}")
    if exp != occ:
        raise ValueError(f"map.explored must have the shape of map.occupied {occ}, got {exp}")
    for name in ("occupied", "explored"):
        x = getattr(m, name)
        if not isinstance(x, jax.core.Tracer):
            _as_mask(x, f"map.{name}")
    for name in ("origin", "voxel"):
        v = getattr(m, name)
        if np.shape(v) != (3,):
            raise ValueError(f"map.{name} must have shape (3,), got {np.shape(v)}")
        if isinstance(v, jax.core.Tracer):
            continue
        if isinstance(v, (str, bytes)) or np.asarray(v).dtype.kind not in "iuf":
            raise ValueError(f"map.{name} must be 3 real numbers (m), got {v!r}")
        a = np.asarray(v, dtype=float)
        if not np.all(np.isfinite(a)):
            raise ValueError(f"map.{name} must be finite, got {a.tolist()}")
    if not isinstance(m.voxel, jax.core.Tracer) and not np.all(np.asarray(m.voxel, dtype=float) > 0):
        raise ValueError(f"map.voxel must be > 0 on every axis, got {np.asarray(m.voxel).tolist()}")
    return m


def make_map(occupied, explored=None, origin=(0.0, 0.0, 0.0), voxel=0.2) -> VoxelMap:
    """Build and validate a :class:`VoxelMap` (NumPy leaves; pass it to jitted functions as is).

    Args:
        occupied: bool[nx, ny, nz], or numbers exactly 0 / 1 (NaN, -1, 0.4 or strings are
            rejected, not cast by truthiness).
        explored: the same, or None (nothing explored) or True (everything explored).
        origin: 3 numbers, world position (m) of the centre of voxel (0, 0, 0).
        voxel: a number or 3 numbers, voxel edges (m).

    Raises:
        ValueError: on occupancy that is not bool or 0/1, shape mismatch, non-finite origin or
            non-positive voxel (see :func:`check_map`).
    """
    occ = _as_mask(occupied, "occupied")
    if explored is None:
        exp = np.zeros_like(occ)
    elif explored is True:
        exp = np.ones_like(occ)
    else:
        exp = _as_mask(explored, "explored")
    for name, x in (("origin", origin), ("voxel", voxel)):
        if isinstance(x, (str, bytes)) or np.asarray(x).dtype.kind not in "iuf":
            raise ValueError(f"{name} must be real numbers (m), got {x!r}")
    org = np.asarray(origin, dtype=float)
    vox = np.broadcast_to(np.asarray(voxel, dtype=float), (3,)).copy() if np.ndim(voxel) == 0 else np.asarray(
        voxel, dtype=float
    )
    return check_map(VoxelMap(occ, exp, org, vox))


def obstacles(m: VoxelMap):
    """The obstacles' set O = occupied & explored, bool[nx, ny, nz] (Remark 3.1)."""
    return jnp.logical_and(m.occupied, m.explored)


def world_to_index(m: VoxelMap, x):
    """Voxel index int32[..., 3] of world points x f[..., 3] (m): floor((x - origin) / voxel + 1/2).

    Indices may lie outside the grid; test with :func:`in_bounds`.
    """
    u = (jnp.asarray(x) - m.origin) / m.voxel
    return jnp.floor(u + 0.5).astype(jnp.int32)


def index_to_world(m: VoxelMap, idx):
    """World position f[..., 3] (m) of the centres of voxels idx int[..., 3]."""
    return m.origin + jnp.asarray(idx) * m.voxel


def in_bounds(m: VoxelMap, idx):
    """bool[...]: voxel indices idx int[..., 3] lie inside the grid."""
    shape = jnp.asarray(m.shape, dtype=jnp.int32)
    idx = jnp.asarray(idx)
    return jnp.all((idx >= 0) & (idx < shape), axis=-1)


# ----------------------------------------------------------------------------------------------
# distance transform


class DistanceField(NamedTuple):
    """Result of :func:`distance_transform`.

    Attributes:
        d2: f[nx, ny, nz], Euclidean distance (m) from each voxel centre to the nearest O voxel
            centre (0 on O; inf everywhere when O is empty).
        nearest: int32[nx, ny, nz, 3], index of that O voxel (-1 when O is empty).
        has_O: bool scalar, O is not empty.
    """

    d2: Any
    nearest: Any
    has_O: Any


#: in-line block of the min-plus reductions: XLA's CPU backend splits a reduction longer than 32
#: into a reduce-window and a reduce that it does not fuse with the broadcast sum (materialising
#: the [lines, n, n] tensor, ~30x slower); blocks of 16 stay one fused, vectorised loop each
_BLOCK = 16


def _int_inf(shape) -> int:
    """Sentinel squared voxel distance of the integer path: above every finite one on the grid."""
    return sum((int(s) - 1) ** 2 for s in shape) + 1


def _pass_x(O, vx, dtype, integer):
    """Exact 1-D nearest O along axis 0: (squared distance, nearest i').

    The nearest O at or before / at or after each i comes from two ``lax.scan`` sweeps along x
    with a carry of one [ny, nz] slab (about 10x faster on a CPU than ``cummax`` / ``cummin``).
    """
    nx = O.shape[0]
    big = jnp.int32(1 << 30)
    ii = jnp.arange(nx, dtype=jnp.int32)

    def sweep(c, x):
        o, k = x
        c = jnp.where(o, k, c)
        return c, c

    _, left = jax.lax.scan(sweep, jnp.full(O.shape[1:], -big, jnp.int32), (O, ii))
    _, right = jax.lax.scan(sweep, jnp.full(O.shape[1:], big, jnp.int32), (O, ii), reverse=True)
    i = ii[:, None, None]
    dl = i - left
    dr = right - i
    # ties go to the smaller index (left)
    use_left = dl <= dr
    nearest = jnp.where(use_left, left, right)
    any_o = (left >= 0) | (right < big)
    if integer:
        dist = jnp.where(any_o, jnp.where(use_left, dl, dr), 0)
        return jnp.where(any_o, dist * dist, _int_inf(O.shape)), nearest
    dist = jnp.where(use_left, dl, dr).astype(dtype) * vx
    return jnp.where(any_o, dist * dist, jnp.inf).astype(dtype), nearest


def _blocks(gm, w, pad_value):
    """gm [n_in, ...] and w [n_in, n_out] padded to whole blocks: ([nb, B, ...], [nb, B, 1.., n_out], idx)."""
    n_in, n_out = w.shape
    nb = -(-n_in // _BLOCK)
    pad = nb * _BLOCK - n_in
    if pad:
        gm = jnp.concatenate([gm, jnp.full((pad,) + gm.shape[1:], pad_value, gm.dtype)])
        w = np.concatenate([w, np.zeros((pad, n_out), w.dtype)])
    lead = (1,) * (gm.ndim - 1)
    gb = gm.reshape((nb, _BLOCK) + gm.shape[1:])
    wb = jnp.asarray(w, gm.dtype).reshape((nb, _BLOCK) + lead + (n_out,))
    idx = jnp.arange(nb * _BLOCK, dtype=jnp.int32).reshape((nb, _BLOCK) + lead + (1,))
    return gb, wb, idx


def _scan_min_first(gb, wb, idx, key, kdt):
    """Blockwise min over j' of key(gb + wb) and the first j' attaining it (scan over the blocks)."""

    def body(c, x):
        cv, ca = c
        gx, wx, ix = x
        tot = key(gx[..., None] + wx)
        bv = jnp.min(tot, axis=0)
        ba = jnp.min(jnp.where(tot == bv, ix, jnp.int32(2**30)), axis=0)
        better = bv < cv  # earlier blocks keep ties
        return (jnp.where(better, bv, cv), jnp.where(better, ba, ca)), None

    shape = gb.shape[2:] + wb.shape[-1:]
    init = (jnp.full(shape, jnp.iinfo(kdt).max, kdt), jnp.zeros(shape, jnp.int32))
    return jax.lax.scan(body, init, (gb, wb, idx))[0]


def _min_plus(g, v, axis, integer, inf=None):
    """Lower envelope along ``axis``: min_{j'} g[.., j', ..] + ((j - j') v)^2 and its argmin j'.

    Ties go to the smallest j'.  The reduction over j' runs in blocks of :data:`_BLOCK` rows inside a
    ``lax.scan`` (a block is one fused loop whose inner dimension is the contiguous output axis; the
    scan keeps XLA from fusing the running minimum into the next pass, where it would be
    recomputed per read).  With ``integer`` the squared distances are exact int voxel counts
    (isotropic voxels, v = 1, ``inf`` the sentinel of :func:`_int_inf`) and the value and its
    argmin come out of one min over packed keys (value << bits(n - 1) | j'), int32 where they fit.
    In floats the sums (>= 0 or +inf) are compared as their IEEE bit patterns, which order as
    integers (XLA vectorises an integer min, not the NaN-propagating float min), and each block
    also finds its first j' attaining the minimum (the sum is recomputed bit-identically, so the
    equality is exact).
    """
    n = g.shape[axis]
    gm = jnp.moveaxis(g, axis, 0)  # [n_in, ...]
    j = np.arange(n, dtype=np.int64)
    dj2 = (j[:, None] - j[None, :]) ** 2  # [n_in, n_out]
    out_shape = gm.shape[1:] + (n,)
    if integer:
        b = int(n - 1).bit_length()
        top = ((inf + int(dj2.max())) << b) | (n - 1)
        if top < 2**30 or jax.config.jax_enable_x64:
            kdt = jnp.int32 if top < 2**30 else jnp.int64
            big = int(jnp.iinfo(kdt).max) // 2
            gb, wb, _ = _blocks(gm.astype(kdt) << b, (dj2 << b) | j[:, None], big)

            def body(c, x):
                return jnp.minimum(c, jnp.min(x[0][..., None] + x[1], axis=0)), None

            key, _ = jax.lax.scan(body, jnp.full(out_shape, big, kdt), (gb, wb))
            arg = (key & ((1 << b) - 1)).astype(jnp.int32)
            best = jnp.minimum(key >> b, inf).astype(jnp.int32)
        else:  # packed keys would need int64, which x64 mode off does not give: plain int32 sums
            gb, wb, idx = _blocks(gm.astype(jnp.int32), dj2.astype(np.int32), 2**30)
            best, arg = _scan_min_first(gb, wb, idx, lambda t: t, jnp.int32)
            best = jnp.minimum(best, inf)
    else:
        idt = jnp.int64 if jnp.dtype(g.dtype).itemsize == 8 else jnp.int32
        gb, wb, idx = _blocks(gm, np.abs(j[:, None] - j[None, :]).astype(np.float64), jnp.inf)
        bits, arg = _scan_min_first(gb, (wb * v) ** 2, idx, lambda t: jax.lax.bitcast_convert_type(t, idt), idt)
        best = jax.lax.bitcast_convert_type(bits, g.dtype)
    return jnp.moveaxis(best, -1, axis), jnp.moveaxis(arg, -1, axis)


@functools.partial(jax.jit, static_argnames=("integer",))
def _distance_transform(m: VoxelMap, integer: bool) -> DistanceField:
    O = obstacles(m)
    vox = jnp.asarray(m.voxel)
    dtype = jnp.result_type(vox.dtype, jnp.float32)
    vox = vox.astype(dtype)
    inf = _int_inf(O.shape) if integer else None
    g1, ix = _pass_x(O, vox[0], dtype, integer)  # ix[i, j, k]: nearest i' on row (., j, k)
    g2, jy = _min_plus(g1, vox[1], 1, integer, inf)  # jy[i, j, k]: best j'
    ix2 = jnp.take_along_axis(ix, jy, axis=1)  # nearest i' of (i, jy, k)
    g3, kz = _min_plus(g2, vox[2], 2, integer, inf)  # kz[i, j, k]: best k'
    ix3 = jnp.take_along_axis(ix2, kz, axis=2)
    jy3 = jnp.take_along_axis(jy, kz, axis=2)
    has_O = jnp.any(O)
    nearest = jnp.stack([ix3, jy3, kz], axis=-1)
    nearest = jnp.where(has_O, nearest, -1).astype(jnp.int32)
    d = jnp.sqrt(g3.astype(dtype)) * vox[0] if integer else jnp.sqrt(g3)
    d2 = jnp.where(has_O, d, jnp.inf)
    return DistanceField(d2, nearest, has_O)


def distance_transform(m: VoxelMap) -> DistanceField:
    """Exact Euclidean distance transform of O with nearest-O indices, in JAX (jit inside).

    Args:
        m: the map; O = occupied & explored.  Voxel edges may differ per axis.

    Returns:
        :class:`DistanceField` ``(d2 f[nx, ny, nz] (m), nearest int32[nx, ny, nz, 3], has_O bool)``;
        d2 = inf and nearest = -1 everywhere when O is empty.  The float dtype is that of
        ``m.voxel`` (float64 under x64).  Equals ``scipy.ndimage.distance_transform_edt(~O,
        sampling=voxel, return_indices=True)`` up to rounding (indices equal where the nearest O
        voxel is unique).  With concrete isotropic voxels the passes run on exact int32 squared
        voxel counts (3-4x faster than floats); under an outer jit / vmap (traced voxel) in floats.

    Raises:
        ValueError: a malformed concrete map (:func:`check_map`: e.g. a NaN or non-positive voxel).
    """
    check_map(m)
    v = m.voxel
    integer = False
    if not isinstance(v, jax.core.Tracer):
        a = np.asarray(v, dtype=float)
        integer = bool(a.shape == (3,) and a[0] == a[1] == a[2])
    return _distance_transform(m, integer)


def distance_transform_np(m: VoxelMap) -> DistanceField:
    """The same transform with ``scipy.ndimage.distance_transform_edt`` (NumPy in, NumPy out)."""
    from scipy import ndimage

    O = np.asarray(m.occupied, dtype=bool) & np.asarray(m.explored, dtype=bool)
    if not O.any():
        return DistanceField(
            np.full(O.shape, np.inf), np.full(O.shape + (3,), -1, dtype=np.int32), np.bool_(False)
        )
    d, idx = ndimage.distance_transform_edt(
        ~O, sampling=np.asarray(m.voxel, dtype=float), return_distances=True, return_indices=True
    )
    return DistanceField(d, np.moveaxis(idx, 0, -1).astype(np.int32), np.bool_(True))


# ----------------------------------------------------------------------------------------------
# ray casting


class RayCast(NamedTuple):
    """Result of :func:`ray_cast` for R rays.

    Attributes:
        voxels: int32[R, max_steps, 3], traversed voxels in order (-1 where not valid).
        valid: bool[R, max_steps], the first n entries of each row.
        hit: bool[R], the ray stopped at a stop_mask voxel (which is its last valid entry).
        n: int32[R], number of traversed voxels.
        status: int32[R], ``Status.SOLVED`` for a well-posed ray; ``NONFINITE_INPUT`` (NaN / inf
            origin or direction, NaN t_max) or ``INVALID_INPUT`` (zero direction) for a ray that
            reached the jitted traversal malformed: it traverses nothing (n = 0, hit False).
    """

    voxels: Any
    valid: Any
    hit: Any
    n: Any
    status: Any


def _cast_one(stop_mask, origin, voxel, shape, p, d, t_max, max_steps):
    dtype = voxel.dtype
    u = (p - origin) / voxel  # position in voxel units
    idx0 = jnp.floor(u + 0.5).astype(jnp.int32)
    pos = d > 0
    neg = d < 0
    step = jnp.where(pos, 1, jnp.where(neg, -1, 0)).astype(jnp.int32)
    absd = jnp.abs(d)
    safe = jnp.where(absd > 0, absd, 1.0)
    # parameter t (m along the unit ray) of the first face crossing on each axis
    bound = idx0.astype(dtype) + jnp.where(pos, 0.5, -0.5)
    t_next0 = jnp.where(absd > 0, jnp.abs(bound - u) * voxel / safe, jnp.inf)
    t_delta = jnp.where(absd > 0, voxel / safe, jnp.inf)
    inside0 = jnp.all((idx0 >= 0) & (idx0 < shape))
    # a malformed ray traverses nothing (never a fake hit at a NaN origin's cast index)
    finite = jnp.all(jnp.isfinite(p)) & jnp.all(jnp.isfinite(d)) & ~jnp.isnan(t_max)
    # subnormal components count as zero (XLA flushes them on CPU): a direction needs a normal component
    nonzero = jnp.any(absd >= jnp.finfo(dtype).tiny)
    active0 = inside0 & (t_max >= 0) & finite & nonzero

    def body(carry, _):
        idx, t_next, active, hit, n = carry
        safe_idx = jnp.clip(idx, 0, shape - 1)
        stops = stop_mask[safe_idx[0], safe_idx[1], safe_idx[2]]
        rec = jnp.where(active, idx, -1)
        valid = active
        n = n + active.astype(jnp.int32)
        hit = hit | (active & stops)
        # advance along the axis whose face is crossed first (ties: smallest axis)
        a = jnp.argmin(t_next)
        t_enter = t_next[a]
        idx_new = idx.at[a].add(step[a])
        t_next_new = t_next.at[a].add(t_delta[a])
        inside = jnp.all((idx_new >= 0) & (idx_new < shape))
        active_new = active & ~stops & (t_enter <= t_max) & inside
        return (idx_new, t_next_new, active_new, hit, n), (rec, valid)

    init = (idx0, t_next0, active0, jnp.bool_(False), jnp.int32(0))
    (_, _, _, hit, n), (vox, valid) = jax.lax.scan(body, init, None, length=max_steps)
    status = jnp.where(finite, jnp.where(nonzero, jnp.int32(Status.SOLVED), jnp.int32(Status.INVALID_INPUT)),
                       jnp.int32(Status.NONFINITE_INPUT))
    return vox, valid, hit, n, status


@functools.partial(jax.jit, static_argnames=("max_steps",))
def _ray_cast(m, origins, dirs, t_max, stop, max_steps: int):
    voxel = jnp.asarray(m.voxel)
    dtype = jnp.result_type(voxel.dtype, origins.dtype, jnp.float32)
    voxel = voxel.astype(dtype)
    shape = jnp.asarray(m.shape, dtype=jnp.int32)
    f = functools.partial(_cast_one, stop, jnp.asarray(m.origin, dtype), voxel, shape, max_steps=max_steps)
    return RayCast(*jax.vmap(f)(origins.astype(dtype), dirs.astype(dtype), t_max.astype(dtype)))


def _check_rays(origins, dirs, t_max):
    """Concrete ray inputs: finite origins, finite non-zero directions, t_max not NaN (ValueError)."""
    o, d, t = np.asarray(origins, float), np.asarray(dirs, float), np.asarray(t_max, float)
    bad = ~np.all(np.isfinite(o), axis=-1)
    if bad.any():
        i = int(np.argmax(bad))
        raise ValueError(f"ray_cast: origins[{i}] = {o[i].tolist()} must be finite (m)")
    tiny = np.finfo(np.result_type(np.asarray(dirs).dtype, np.float32)).tiny  # subnormals flush to 0 in XLA
    bad = ~np.all(np.isfinite(d), axis=-1) | ~np.any(np.abs(d) >= tiny, axis=-1)
    if bad.any():
        i = int(np.argmax(bad))
        raise ValueError(f"ray_cast: dirs[{i}] = {d[i].tolist()} must be a finite non-zero (unit) direction "
                         "(a component >= the dtype's smallest normal number)")
    if np.isnan(t).any():
        i = int(np.argmax(np.isnan(t)))
        raise ValueError(f"ray_cast: t_max[{i}] is NaN (allowed: a length in m; < 0 traverses nothing, inf to the "
                         "grid's edge)")


def ray_cast(m: VoxelMap, origins, dirs, t_max, stop_mask, max_steps: int) -> RayCast:
    """Batched Amanatides-Woo traversal of R rays through the grid.

    A ray starts in the voxel containing its origin and visits every voxel its segment
    ``origin + t dir, 0 <= t <= t_max`` enters, in order.  It stops after the first ``stop_mask``
    voxel (which it includes, ``hit`` = True), when the next face crossing lies beyond ``t_max``,
    on leaving the grid, or after ``max_steps`` voxels.  An origin outside the grid (or t_max < 0)
    gives ``n = 0``.  When a ray crosses an edge or corner exactly, it steps one axis at a time
    (x before y before z), visiting one face neighbour in between.

    Args:
        m: the map (only its shape, origin and voxel are used).
        origins: f[R, 3], ray origins (m, world frame).
        dirs: f[R, 3], unit directions.
        t_max: f[R], ray lengths (m).
        stop_mask: bool[nx, ny, nz], voxels that stop a ray (the camera passes ``occupied``;
            Algorithm 3.3 passes O).
        max_steps: static, the most voxels recorded per ray.

    Returns:
        :class:`RayCast` ``(voxels int32[R, max_steps, 3], valid bool[R, max_steps], hit bool[R],
        n int32[R], status int32[R])``.

    Raises:
        ValueError: with concrete inputs, a non-finite origin, a zero or non-finite direction, a NaN
            t_max, a stop_mask that is not bool / 0-1 of the map's shape, or max_steps < 1.  Under an
            outer jit (traced rays) such a ray instead gets a status bit and traverses nothing.
    """
    if isinstance(max_steps, bool) or not isinstance(max_steps, (int, np.integer)) or int(max_steps) < 1:
        raise ValueError(f"max_steps must be an integer >= 1, got {max_steps!r}")
    if np.shape(stop_mask) != tuple(m.shape):
        raise ValueError(f"stop_mask must have the map's shape {m.shape}, got {np.shape(stop_mask)}")
    origins = jnp.asarray(origins)
    dirs = jnp.asarray(dirs)
    if origins.ndim != 2 or origins.shape[-1] != 3 or dirs.shape != origins.shape:
        raise ValueError(f"origins and dirs must be f[R, 3] of equal shape, got {origins.shape} and {dirs.shape}")
    t_max = jnp.broadcast_to(jnp.asarray(t_max), origins.shape[:1])
    if not any(isinstance(x, jax.core.Tracer) for x in (origins, dirs, t_max)):
        _check_rays(origins, dirs, t_max)
    if not isinstance(stop_mask, jax.core.Tracer):
        stop_mask = _as_mask(stop_mask, "stop_mask")
    stop = jnp.asarray(stop_mask, dtype=bool)
    return _ray_cast(m, origins, dirs, t_max, stop, int(max_steps))


def scatter_mask(shape, voxels, valid):
    """bool[shape]: True at the valid entries of ``voxels`` int[..., 3] (e.g. a :class:`RayCast`).

    Invalid entries are dropped (they never wrap around as negative indices would).
    """
    shape = tuple(int(s) for s in shape)
    v = jnp.asarray(voxels).reshape(-1, 3)
    ok = jnp.asarray(valid).reshape(-1)
    v = jnp.where(ok[:, None], v, jnp.asarray(shape, dtype=v.dtype))  # out of range -> dropped
    out = jnp.zeros(shape, dtype=bool)
    return out.at[v[:, 0], v[:, 1], v[:, 2]].set(True, mode="drop")
