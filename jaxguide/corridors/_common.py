"""Shared pieces of the corridor builders: result types, pyramid cells, the static voxel window.

Result types are small pytrees (``jax.tree_util.register_dataclass``): a :class:`Polytope`
``F r <= f`` in the world frame with ``plane_mask`` (False only on padding rows) and an int32
``status`` word (:class:`jaxguide.status.Status`), plus an algorithm-specific ``info`` pytree.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from jaxguide.pyramids import alpha_max, pyramid_axes

__all__ = [
    "Polytope", "Ellipsoid", "ObstaclePoints", "PaddedObstacles", "box_polytope", "pad_map", "pyramid_cell",
    "velocity_frame",
]

#: relative tolerance of the angle-cell, radius and half-space tests (shared with the reference)
CELL_TOL = 1e-9


def _register(data, meta=()):
    def deco(cls):
        return jax.tree_util.register_dataclass(cls, data_fields=list(data), meta_fields=list(meta))

    return deco


@_register(["F", "f", "plane_mask", "status", "info"])
@dataclass(frozen=True)
class Polytope:
    """Convex set {x : F x <= f} (world frame, metres) as the MPC step takes it (3.24).

    Attributes:
        F: f[n_p, 3], plane normals (unit rows; zero rows on padding).
        f: f[n_p], offsets (m).
        plane_mask: bool[n_p], False only on padding rows.
        status: int32 bitmask of :class:`jaxguide.status.Status` bits.
        info: algorithm-specific pytree (e.g. :class:`BubbleInfo`) or None.
    """

    F: Any
    f: Any
    plane_mask: Any
    status: Any
    info: Any = None

    def contains(self, x, tol=0.0):
        """bool[...]: points x f[..., 3] satisfy F x <= f + tol on every real plane."""
        g = jnp.einsum("pi,...i->...p", self.F, x) - self.f
        return jnp.all(jnp.where(self.plane_mask, g <= tol, True), axis=-1)


@_register(["centre", "Q", "P", "c"])
@dataclass(frozen=True)
class Ellipsoid:
    """Ellipsoid {x : (x - centre)^T Q (x - centre) <= 1} (world frame).

    ``P = -Q / lambda_min(Q)`` and ``c = -1 / lambda_min(Q)`` are the chapter's (3.29)-(3.30)
    quantities, so that the set is {x : (x - centre)^T P (x - centre) >= c} and P + I <= 0.
    """

    centre: Any  #: f[3] (m)
    Q: Any  #: f[3, 3] (1/m^2), symmetric positive definite
    P: Any  #: f[3, 3], P + I <= 0
    c: Any  #: f[], c < 0


@_register(["points", "mask"])
@dataclass(frozen=True)
class ObstaclePoints:
    """A padded list of obstacle points (an alternative to a voxel map as corridor input).

    Attributes:
        points: f[M, 3] world positions (m), e.g. the centres of O's voxels.
        mask: bool[M], which rows are real points.
    """

    points: Any
    mask: Any


def box_polytope(lo, hi, n_p: int) -> Polytope:
    """The axis-aligned box lo <= x <= hi as a :class:`Polytope` padded to ``n_p`` planes.

    Rows 0..5 are +x, +y, +z, -x, -y, -z; rows 6.. are padding (F = 0, f = 1, plane_mask False,
    so even an unmasked consumer reads 0 <= 1).  Used by rollouts without a world.

    Args:
        lo, hi: f[3] (m), lo < hi.
        n_p: static number of rows (>= 6), normally n_az * n_el.

    Raises:
        ValueError: if n_p < 6 or (for concrete inputs) lo >= hi on some axis.
    """
    if int(n_p) < 6:
        raise ValueError(f"n_p must be >= 6 (the box has 6 planes), got {n_p!r}")
    lo = jnp.asarray(lo)
    hi = jnp.asarray(hi)
    if lo.shape != (3,) or hi.shape != (3,):
        raise ValueError(f"lo and hi must have shape (3,), got {lo.shape} and {hi.shape}")
    if not isinstance(lo, jax.core.Tracer) and not isinstance(hi, jax.core.Tracer):
        if not bool(jnp.all(hi > lo)):
            raise ValueError(f"box_polytope needs lo < hi on every axis, got lo={lo} hi={hi}")
    dtype = jnp.result_type(lo.dtype, hi.dtype, jnp.float32)
    eye = jnp.eye(3, dtype=dtype)
    F = jnp.zeros((n_p, 3), dtype).at[:6].set(jnp.concatenate([eye, -eye]))
    f = jnp.ones((n_p,), dtype).at[:6].set(jnp.concatenate([hi, -lo]).astype(dtype))
    mask = jnp.arange(n_p) < 6
    return Polytope(F, f, mask, jnp.int32(0), None)


def pyramid_cell(d, n_az: int, n_el: int):
    """Pyramid index of directions d f[..., 3]; see :func:`pyramid_cell_soa`."""
    return pyramid_cell_soa(d[..., 0], d[..., 1], d[..., 2], n_az, n_el)


def pyramid_cell_soa(dx, dy, dz, n_az: int, n_el: int):
    """Index q = (a - 1) n_el + (e - 1) of the pyramid S_q holding direction d f[..., 3].

    Half-open cells: azimuth [2 (a-1) mu9, 2 a mu9), elevation [-pi/2 + 2 (e-1) mu10, ...), the
    top cell closed at +pi/2.  A direction within ``CELL_TOL`` (relative) of a cell's lower edge
    belongs to that cell, so integer offsets that lie exactly on an edge land in the same cell in
    JAX and in NumPy whatever the last-bit rounding of atan2.  d = 0 gives cell (1, n_el // 2 + 1).
    """
    two_mu9 = 2 * math.pi / n_az
    two_mu10 = math.pi / n_el
    az = jnp.arctan2(dy, dx)
    az = jnp.where(az < 0, az + 2 * math.pi, az)
    a = jnp.floor(az / two_mu9 + CELL_TOL).astype(jnp.int32) % n_az
    el = jnp.arctan2(dz, jnp.sqrt(dx * dx + dy * dy))
    e = jnp.clip(jnp.floor((el + math.pi / 2) / two_mu10 + CELL_TOL).astype(jnp.int32), 0, n_el - 1)
    return a * n_el + e


def velocity_frame(v):
    """Orthonormal frame U f[3, 3] (columns): e1 along v, e2 horizontal (e_z x e1), e3 = e1 x e2.

    |v| ~ 0 gives e1 = e_x; a vertical v gives e2 = e_y (documented choices, NaN-free).
    """
    dtype = jnp.result_type(v, jnp.float32)
    n = jnp.sqrt(jnp.sum(v * v))
    e1 = jnp.where(n > 1e-9, v / jnp.where(n > 1e-9, n, 1.0), jnp.array([1.0, 0.0, 0.0], dtype))
    ez = jnp.array([0.0, 0.0, 1.0], dtype)
    t = jnp.cross(ez, e1)
    tn = jnp.sqrt(jnp.sum(t * t))
    e2 = jnp.where(tn > 1e-9, t / jnp.where(tn > 1e-9, tn, 1.0), jnp.array([0.0, 1.0, 0.0], dtype))
    e3 = jnp.cross(e1, e2)
    return jnp.stack([e1, e2, e3], axis=1)


def axes(n_az: int, n_el: int, dtype=jnp.float64):
    """Pyramid axes F f[n_az n_el, 3] as a JAX constant."""
    return jnp.asarray(pyramid_axes(n_az, n_el), dtype=dtype)


def map_margin(radius, voxel):
    """UAV radius + voxel half-diagonal (m) for the map's (possibly anisotropic) voxel."""
    return radius + 0.5 * jnp.sqrt(jnp.sum(jnp.asarray(voxel) ** 2))


def map_clearance(radius, voxel, n_az, n_el):
    """margin / cos(alpha_max): the distance beyond which the centre is strictly inside (SPEC)."""
    return map_margin(radius, voxel) / math.cos(alpha_max(n_az, n_el))


# ----------------------------------------------------------------------------------------------
# the static gather window


def window_halfwidth(radius: float, voxel) -> tuple[int, int, int]:
    """Static half-widths (voxels) of a window holding every voxel centre within ``radius`` (m).

    The pose may sit anywhere inside its voxel, hence the extra half voxel.
    """
    vox = np.broadcast_to(np.asarray(voxel, dtype=float), (3,))
    return tuple(int(math.ceil(float(radius) / float(v) + 0.5 - 1e-12)) for v in vox)


@functools.cache
def window_offsets(W: tuple[int, int, int]) -> np.ndarray:
    """Integer offsets int32[N, 3] of the ellipsoidal window of half-widths W, sorted.

    Kept: sum_a (max(|o_a| - 1/2, 0) / (W_a - 1/2))^2 <= 1 (contains every offset whose voxel
    centre can lie within the window's radius of a pose inside the centre voxel).  Order: by
    integer squared offset, then lexicographically (= linear voxel index), the tie rule of H.
    """
    rng = [np.arange(-w, w + 1) for w in W]
    o = np.stack(np.meshgrid(*rng, indexing="ij"), -1).reshape(-1, 3)
    Wf = np.asarray(W, float)
    u = np.maximum(np.abs(o) - 0.5, 0.0) / np.maximum(Wf - 0.5, 0.5)
    o = o[np.sum(u * u, axis=1) <= 1.0 + 1e-12]
    sq = np.sum(o * o, axis=1)
    order = np.lexsort((o[:, 2], o[:, 1], o[:, 0], sq))
    out = o[order].astype(np.int32)
    out.setflags(write=False)
    return out


@_register(["flat", "origin", "voxel"], ["window", "pshape", "shape"])
@dataclass(frozen=True)
class PaddedObstacles:
    """O = occupied & explored of a map, padded once for a gather window (see :func:`pad_map`).

    Pass it instead of the map to :func:`jaxguide.corridors.bubble_bath` when many poses share
    one map (e.g. every MPC step of a rollout between map updates): padding a large map costs
    more than a Bubble Bath call.
    """

    flat: Any  #: bool[prod(pshape)] padded O, flattened
    origin: Any  #: f[3] (m)
    voxel: Any  #: f[3] (m)
    window: tuple  #: static gather half-widths (voxels)
    pshape: tuple  #: static padded shape
    shape: tuple  #: static map shape (nx, ny, nz)


def pad_obstacles(m, W):
    """O = occupied & explored padded by 2 W + 1 voxels per side (flat bool, padded shape)."""
    O = jnp.logical_and(jnp.asarray(m.occupied), jnp.asarray(m.explored))
    pad = [(2 * w + 1, 2 * w + 1) for w in W]
    Op = jnp.pad(O, pad)
    return Op.reshape(-1), Op.shape


def pad_map(m, window) -> PaddedObstacles:
    """Pad a VoxelMap's O once for the static gather ``window`` (e.g. ``bubble_window(params, voxel)``)."""
    W = tuple(int(w) for w in window)
    flat, pshape = pad_obstacles(m, W)
    return PaddedObstacles(flat, jnp.asarray(m.origin), jnp.asarray(m.voxel), W, tuple(pshape),
                           tuple(int(s) for s in np.shape(m.occupied)))


def _map_shape(m):
    return m.shape if isinstance(m, PaddedObstacles) else m.occupied.shape


def _select_bit(w, j):
    """Position of the j-th (0-based) set bit of uint32 words w (binary search on popcounts)."""
    pos = jnp.zeros_like(j)
    for s in (16, 8, 4, 2, 1):
        low = jax.lax.population_count((w >> pos.astype(jnp.uint32)) & jnp.uint32((1 << s) - 1)).astype(j.dtype)
        go = low <= j
        j = jnp.where(go, j - low, j)
        pos = jnp.where(go, pos + s, pos)
    return pos


def first_k(mask, K: int):
    """Positions int32[K] of the first K True entries of mask bool[N] (N % 32 == 0), and valid[K].

    Packs the mask into 32-bit words, counts them and finds each slot's word by a search on the
    words' running count and its bit by a popcount bisection: O(N / 32 + K log N) instead of a
    cumsum over N.  Invalid slots (past the count) read position 0.
    """
    N = mask.shape[0]
    C = N // 32
    pw = jnp.asarray((np.uint64(1) << np.arange(32, dtype=np.uint64)).astype(np.uint32))
    words = jnp.sum(jnp.where(mask.reshape(C, 32), pw, jnp.uint32(0)), axis=1, dtype=jnp.uint32)
    cnt = jax.lax.population_count(words).astype(jnp.int32)
    cs = jnp.cumsum(cnt)
    total = cs[-1]
    k = jnp.arange(K, dtype=jnp.int32)
    chunk = jnp.clip(jnp.searchsorted(cs, k + 1, side="left"), 0, C - 1).astype(jnp.int32)
    j = k - (cs[chunk] - cnt[chunk])
    bit = _select_bit(words[chunk], j)
    valid = k < total
    return jnp.where(valid, chunk * 32 + bit, 0), valid, total


@functools.cache
def _window_tables(W: tuple[int, int, int], pshape: tuple[int, int, int]):
    offs = window_offsets(W)
    N = offs.shape[0]
    Np = -(-N // 32) * 32
    strides = np.array([pshape[1] * pshape[2], pshape[2], 1], dtype=np.int64)
    lin = np.zeros(Np, np.int64)
    lin[:N] = offs.astype(np.int64) @ strides
    o = np.zeros((3, Np), np.float64)
    o[:, :N] = offs.T
    valid = np.arange(Np) < N
    base_pad = np.array([2 * w + 1 for w in W], np.int64) @ strides
    return lin.astype(np.int32), o, valid, int(base_pad), strides.astype(np.int32)


def window_prefix(W: tuple[int, int, int], radius: float) -> int:
    """Static length (a multiple of 32, at most the padded window) of the prefix of the sorted window
    offsets holding every offset o whose voxel centre can lie within ``radius`` voxels of a pose in
    the centre voxel: per axis the centre is at least (|o_a| - 1/2)_+ away, and
    |o| <= |(|o_a| - 1/2)_+| + sqrt(3) / 2, so the prefix |o|^2 <= (radius + sqrt(3) / 2)^2 suffices.
    """
    offs = window_offsets(tuple(W))
    Np = -(-offs.shape[0] // 32) * 32
    sq = np.sum(offs.astype(np.int64) ** 2, axis=1)
    n = int(np.searchsorted(sq, (radius + math.sqrt(3) / 2) ** 2 + 1e-9, side="right"))
    return min(-(-n // 32) * 32, Np)


def gather_window(m, Oflat, pshape, W, r, n: int | None = None):
    """Window voxels around pose r, structure of arrays over the window's N (padded) offsets.

    Returns (occ bool[N], dp f[3, N] offset from r (m), o f[3, N] integer offsets, idx int32[3]).
    The voxel of r is floor((r - origin) / voxel + 1/2) (jaxguide.voxels' convention).  The offset
    is o * voxel + (centre(idx_r) - r), with a residual below 1e-9 voxel set to zero, so
    voxel-centred poses give exact multiples of the edges.  A pose far outside the grid sees only
    padding (no obstacles).  ``n``: only the first n (static, a multiple of 32) sorted offsets.
    """
    return gather(Oflat, m.origin, m.voxel, _map_shape(m), pshape, W, r, n)


def window_pose(origin, voxel, r):
    """(idx int32[3] the voxel of r, resid f[3] = centre(idx) - r (zeroed below 1e-9 voxel), voxel, dtype)."""
    vox = jnp.asarray(voxel)
    dtype = jnp.result_type(vox.dtype, jnp.asarray(r).dtype, jnp.float32)
    vox = vox.astype(dtype)
    u = (r - jnp.asarray(origin, dtype)) / vox
    idx = jnp.floor(u + 0.5).astype(jnp.int32)
    resid = (idx - u) * vox
    resid = jnp.where(jnp.abs(resid) < 1e-9 * vox, 0.0, resid)
    return idx, resid, vox, dtype


def window_table(W: tuple[int, int, int]) -> np.ndarray:
    """The sorted window offsets as f64[3, N] padded with zeros to a multiple of 32 (gather's o)."""
    offs = window_offsets(tuple(W))
    o = np.zeros((3, -(-offs.shape[0] // 32) * 32), np.float64)
    o[:, :offs.shape[0]] = offs.T
    return o


def gather(Oflat, origin, voxel, shape, pshape, W, r, n: int | None = None):
    """:func:`gather_window` on the map's arrays (``shape``, ``pshape``, ``W``, ``n`` static)."""
    lin, o, valid, base_pad, strides = _window_tables(tuple(W), tuple(pshape))
    idx, resid, vox, dtype = window_pose(origin, voxel, r)
    shape = jnp.asarray(shape)
    Wa = jnp.asarray(W)
    idx_c = jnp.clip(idx, -(Wa + 1), shape + Wa)
    base = jnp.sum(idx_c * jnp.asarray(strides)) + base_pad
    if n is not None:  # a static prefix of the sorted offsets (see window_prefix)
        lin, o, valid = lin[:n], o[:, :n], valid[:n]
    occ = Oflat[base + jnp.asarray(lin)] & jnp.asarray(valid)
    oj = jnp.asarray(o, dtype)
    dp = oj * vox[:, None] + resid[:, None]
    return occ, dp, oj, idx
