r"""Baseline corridor builders on the same :class:`Polytope` interface (Table 3.1, Figs. 3.15-3.17).

- :func:`mdca` - minimum-distance collision avoidance after the chapter's ref. [2] (Marshall et
  al. 2021).  *Our reading* (the chapter does not restate it): the sphere around r is split into
  the same n_az x n_el pyramids; in each pyramid the point of O nearest to r (within the sensing
  radius) defines the plane through that point orthogonal to the line of minimum distance,
  n_q = (p_q - r) / |p_q - r|, f_q = n_q . p_q - margin; an empty pyramid gets F_q . r + rho_s.
  Unlike Bubble Bath's min-projection rule this does not exclude every point of the pyramid.
  Points come from the K nearest (``K``, default 2048) of the sensing-radius window; a pyramid with none of
  them but with points beyond (truncation) gets the conservative offset d_K cos(alpha_max) - margin
  (d_K the distance of the K-th point) and ``Status.H_TRUNCATED``.
- :func:`sfc` - safe flight corridor of Liu et al. (2017) for the segment a -> b: an ellipsoid
  (here a spheroid: one minor radius) with its major axis along the segment is dilated until it
  touches the nearest obstacle point; then, repeatedly, the point of O nearest in the ellipsoid's
  metric gives the tangent plane of the scaled ellipsoid through it, and every point beyond that
  plane is discarded, until none is left or the ``n_p`` planes are used (``Status.H_TRUNCATED``).
  Planes are moved in by the margin (they bound the UAV centre).  No bounding box by default, so
  the set can be unbounded (the chapter counts those); ``bbox`` adds a box around the segment.
- :func:`iris` - IRIS (Deits & Tedrake) through drake's ``pydrake.geometry.optimization.Iris``
  when drake is installed (``pip install jaxguide[iris]``); NumPy in, NumPy out, not jit-able.
- :func:`polytope_volume` - exact volume of {F x <= f} with scipy's HalfspaceIntersection and
  ConvexHull (inf when unbounded, 0 when empty).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from jaxguide.corridors._common import (
    Polytope,
    axes,
    first_k,
    gather_window,
    map_margin,
    pad_obstacles,
    pyramid_cell_soa,
    velocity_frame,
    window_halfwidth,
)
from jaxguide.pyramids import alpha_max
from jaxguide.status import Status

__all__ = ["mdca", "mdca_path", "sfc", "sfc_path", "iris", "polytope_volume", "is_bounded"]


def _nearest(m, Oflat, pshape, W, c, radius, K):
    """The K nearest O voxels (rank order) within radius of c: dp f[3, K], valid, n, d_K."""
    occ, dp, _, _ = gather_window(m, Oflat, pshape, W, c)
    d2 = dp[0] * dp[0] + dp[1] * dp[1] + dp[2] * dp[2]
    sel = occ & (d2 <= radius * radius)
    Kk = min(K, occ.shape[0])
    pos, valid, n = first_k(sel, Kk)
    dpk = dp[:, pos]
    dK = jnp.sqrt(jnp.max(jnp.where(valid, d2[pos], 0.0)))
    return dpk, valid, n, dK


def _mdca_core(m, Oflat, pshape, W, r, params, tol, K):
    g, veh = params.guidance, params.vehicle
    n_az, n_el = g.n_az, g.n_el
    n_p = n_az * n_el
    dtype = jnp.result_type(jnp.asarray(r).dtype, jnp.float32)
    r = jnp.asarray(r, dtype)
    rs = jnp.asarray(g.sensing_radius, dtype)
    mg = map_margin(veh.radius, m.voxel).astype(dtype)
    dp, valid, n, dK = _nearest(m, Oflat, pshape, W, r, rs, K)
    dp = dp.astype(dtype)
    cell = pyramid_cell_soa(dp[0], dp[1], dp[2], n_az, n_el)
    d2 = jnp.sum(dp * dp, axis=0)
    hit = (jnp.arange(n_p)[:, None] == cell[None, :]) & valid[None, :]
    key = jnp.where(hit, d2[None, :], jnp.inf)
    j = jnp.argmin(key, axis=1)
    has = jnp.isfinite(jnp.min(key, axis=1))
    p = dp[:, j].T  # [n_p, 3] relative
    dist = jnp.sqrt(jnp.sum(p * p, axis=1))
    F0 = axes(n_az, n_el, dtype)
    nq = jnp.where(has[:, None], p / jnp.where(has, dist, 1.0)[:, None], F0)
    truncated = n > K
    empty_off = jnp.where(truncated, dK * math.cos(alpha_max(n_az, n_el)) - mg, rs)
    f = nq @ r + jnp.where(has, dist - mg, empty_off)
    status = jnp.where(truncated, jnp.int32(Status.H_TRUNCATED), jnp.int32(0))
    status |= jnp.where(jnp.max(nq @ r - f) > tol, jnp.int32(Status.START_OUTSIDE_POLYTOPE), 0)
    return Polytope(nq, f, jnp.ones(n_p, bool), status, None)


_mdca_jit = jax.jit(_mdca_core, static_argnames=("pshape", "W", "tol", "K"))


def _window(m, radius):
    return window_halfwidth(float(radius), np.asarray(m.voxel, float))


def mdca(m, r, params, *, window=None, K: int = 2048, tol: float = 1e-9) -> Polytope:
    """MDCA polytope at r on map ``m`` (see the module docstring); jit/vmap-able.

    Args:
        m: VoxelMap.  r: f[3] position (m).  params: Params (n_az, n_el, K_H, sensing radius).
        window: static gather half-widths (default: the sensing radius; pass it under jit).
        K: static number of nearest obstacle voxels examined (more: ``Status.H_TRUNCATED``).
    """
    W = tuple(window or _window(m, params.guidance.sensing_radius))
    Oflat, pshape = pad_obstacles(m, W)
    return _mdca_jit(m, Oflat, pshape, W, r, params, float(tol), int(K))


def mdca_path(m, rs, params, *, window=None, K: int = 2048, tol: float = 1e-9) -> Polytope:
    """:func:`mdca` at every position rs f[L, 3] (map padded once, poses vmapped)."""
    W = tuple(window or _window(m, params.guidance.sensing_radius))
    Oflat, pshape = pad_obstacles(m, W)
    return jax.vmap(lambda r: _mdca_core(m, Oflat, pshape, W, r, params, tol, int(K)))(rs)


def _sfc_core(m, Oflat, pshape, W, a, b, params, radius, bbox, tol, K):
    g, veh = params.guidance, params.vehicle
    n_p = g.n_az * g.n_el
    dtype = jnp.result_type(jnp.asarray(a).dtype, jnp.float32)
    a = jnp.asarray(a, dtype)
    b = jnp.asarray(b, dtype)
    mg = map_margin(veh.radius, m.voxel).astype(dtype)
    d = 0.5 * (a + b)
    seg = b - a
    L = jnp.sqrt(jnp.sum(seg * seg))
    e1 = jnp.where(L > 1e-9, seg / jnp.where(L > 1e-9, L, 1.0), jnp.array([1.0, 0.0, 0.0], dtype))
    U = velocity_frame(e1).astype(dtype)
    dp, valid, n, _ = _nearest(m, Oflat, pshape, W, d, radius, K)
    x = U.T @ dp.astype(dtype)  # [3, K] in the segment frame about d
    al = jnp.maximum(0.5 * L, 1e-3)
    # dilation: the largest spheroid (semi-axes al, be, be) with no point inside
    ins = valid & (x[0] ** 2 < al * al)
    be_p = jnp.sqrt((x[1] ** 2 + x[2] ** 2) / jnp.maximum(1.0 - x[0] ** 2 / (al * al), 1e-300))
    be = jnp.clip(jnp.min(jnp.where(ins, be_p, al)), 1e-3, al)
    ax2 = jnp.stack([al * al, be * be, be * be])
    metric = jnp.sum(x * x / ax2[:, None], axis=0)
    world = d[:, None] + dp.astype(dtype)  # [3, K]
    n_box = 6 if bbox is not None else 0
    n_free = n_p - n_box

    def step(remaining, _):
        key = jnp.where(remaining, metric, jnp.inf)
        j = jnp.argmin(key)
        ok = jnp.isfinite(key[j])
        grad = U @ (x[:, j] / ax2)
        nv = grad / jnp.maximum(jnp.sqrt(jnp.sum(grad * grad)), 1e-300)
        off = nv @ world[:, j]
        beyond = nv @ world >= off - 1e-12
        remaining = remaining & ~(ok & beyond)
        return remaining, (nv, off, ok)

    remaining, (Fs, fs, oks) = jax.lax.scan(step, valid, None, length=n_free)
    fs = fs - mg
    if n_box:
        h = jnp.asarray(bbox, dtype)
        eye = jnp.eye(3, dtype=dtype)
        lo = jnp.minimum(a, b) - h
        hi = jnp.maximum(a, b) + h
        Fs = jnp.concatenate([jnp.concatenate([eye, -eye]), Fs])
        fs = jnp.concatenate([jnp.concatenate([hi, -lo]), fs])
        oks = jnp.concatenate([jnp.ones(6, bool), oks])
    Fs = jnp.where(oks[:, None], Fs, 0.0)
    fs = jnp.where(oks, fs, 1.0)
    status = jnp.where(jnp.any(remaining) | (n > K), jnp.int32(Status.H_TRUNCATED), jnp.int32(0))
    status |= jnp.where(jnp.max(jnp.where(oks, Fs @ a - fs, -jnp.inf)) > tol,
                        jnp.int32(Status.START_OUTSIDE_POLYTOPE), 0)
    return Polytope(Fs, fs, oks, status, None)


_sfc_jit = jax.jit(_sfc_core, static_argnames=("pshape", "W", "radius", "bbox", "tol", "K"))


def sfc(m, a, b, params, *, radius=None, bbox=None, window=None, K: int = 1024, tol: float = 1e-9) -> Polytope:
    """Safe-flight-corridor polytope of the segment a -> b (Liu et al. 2017); jit/vmap-able.

    Args:
        m: VoxelMap.  a, b: f[3] segment ends (m); the status checks a against the set.
        params: Params (n_az n_el = plane budget, K_H points, vehicle radius for the margin).
        radius: obstacle points within this distance (m) of the segment's midpoint are used
            (default: the sensing radius).  bbox: optional half-size (m) of a box around the segment.
        window: static gather half-widths (default from ``radius``; pass it under jit).
        K: static number of nearest obstacle voxels used (more: ``Status.H_TRUNCATED``).
    """
    radius = float(params.guidance.sensing_radius) if radius is None else radius
    W = tuple(window or _window(m, radius))
    Oflat, pshape = pad_obstacles(m, W)
    bbox = None if bbox is None else float(bbox)
    return _sfc_jit(m, Oflat, pshape, W, a, b, params, float(radius), bbox, float(tol), int(K))


def sfc_path(m, a, b, params, *, radius=None, bbox=None, window=None, K: int = 1024,
             tol: float = 1e-9) -> Polytope:
    """:func:`sfc` for every segment (a[k], b[k]), a, b f[L, 3] (map padded once)."""
    radius = float(params.guidance.sensing_radius) if radius is None else radius
    W = tuple(window or _window(m, radius))
    Oflat, pshape = pad_obstacles(m, W)
    return jax.vmap(lambda x, y: _sfc_core(m, Oflat, pshape, W, x, y, params, radius, bbox, tol, int(K)))(a, b)


# ----------------------------------------------------------------------------------------------
# IRIS (drake) and volumes (NumPy)


def iris(m, r, params, *, radius=None, iterations: int = 5):
    """IRIS region around r through drake (NumPy result ``(F, f)``); needs ``pydrake``.

    Obstacles: the O voxel boxes within ``radius`` (default the sensing radius) of r; domain:
    the box r +- radius.  The seed r is moved by nothing: it must be free.

    Raises:
        ImportError: drake is not installed (``pip install jaxguide[iris]``).
    """
    try:
        from pydrake.geometry.optimization import HPolyhedron, Iris, IrisOptions
    except ImportError as e:  # pragma: no cover - depends on the environment
        raise ImportError("iris() needs drake: pip install 'jaxguide[iris]'") from e
    radius = float(params.guidance.sensing_radius) if radius is None else float(radius)
    vox = np.asarray(m.voxel, float)
    O = np.asarray(m.occupied, bool) & np.asarray(m.explored, bool)
    c = np.argwhere(O) * vox + np.asarray(m.origin, float)
    c = c[np.linalg.norm(c - r, axis=1) <= radius]
    half = vox / 2 + float(params.vehicle.radius)  # inflate by the UAV radius: regions bound the centre
    obstacles = [HPolyhedron.MakeBox(p - half, p + half) for p in c]
    domain = HPolyhedron.MakeBox(np.asarray(r) - radius, np.asarray(r) + radius)
    opts = IrisOptions()
    opts.iteration_limit = iterations
    region = Iris(obstacles, np.asarray(r, float), domain, opts)
    return np.asarray(region.A()), np.asarray(region.b())


def is_bounded(F, f, mask=None) -> bool:
    """Whether {F x <= f} is bounded (it has no recession direction d != 0 with F d <= 0)."""
    from scipy.optimize import linprog

    F = np.asarray(F, float)
    if mask is not None:
        F = F[np.asarray(mask, bool)]
    for i in range(3):
        for sgn in (1.0, -1.0):
            c = np.zeros(3)
            c[i] = -sgn
            res = linprog(c, A_ub=F, b_ub=np.zeros(len(F)), bounds=[(-1, 1)] * 3, method="highs")
            if res.status == 0 and -res.fun > 1e-9:
                return False
    return True


def polytope_volume(F, f, mask=None) -> float:
    """Exact volume (m^3) of {F x <= f}: scipy HalfspaceIntersection + ConvexHull.

    Returns inf when unbounded and 0 when empty (or thinner than 1e-9 m).
    """
    from scipy.optimize import linprog
    from scipy.spatial import ConvexHull, HalfspaceIntersection

    F = np.asarray(F, float)
    f = np.asarray(f, float)
    if mask is not None:
        keep = np.asarray(mask, bool)
        F, f = F[keep], f[keep]
    if not is_bounded(F, f):
        return math.inf
    nrm = np.linalg.norm(F, axis=1)
    # Chebyshev centre: max t s.t. F x + t |F_i| <= f
    res = linprog(np.array([0, 0, 0, -1.0]), A_ub=np.column_stack([F, nrm]), b_ub=f,
                  bounds=[(None, None)] * 3 + [(0, None)], method="highs")
    if res.status != 0 or res.x[3] < 1e-9:
        return 0.0
    hs = HalfspaceIntersection(np.column_stack([F, -f]), res.x[:3])
    return float(ConvexHull(hs.intersections).volume)
