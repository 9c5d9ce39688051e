r"""Bubble Bath collision-avoidance polytopes (Sect. 3.4.4, (3.24)-(3.33), errata 5-7 and 16).

At the UAV position r with velocity v (world frame):

1. **H** (erratum 16): the points p of O within rho = max(min(|v|, v_cap), v_bar) n_t nu_s dT
   with (p - r) . v >= 0, plus every point of O within the safety radius
   (``safety_radius_factor`` x margin) whatever its direction; truncated to the ``K_H`` nearest,
   ranked by (integer squared offset from r's voxel, linear voxel index), with
   ``Status.H_TRUNCATED`` when truncated.  Points are read from a static window of voxels around
   r (sorted once, at trace time, in that rank order, so truncation is a prefix: no sort per pose).
   *Static buckets:* the gather reads the smallest prefix of the sorted window that holds every
   voxel within max(rho, safety radius) (:data:`WINDOW_RADII`), and the LPs and pyramids run on the
   smallest bucket of :data:`ROW_BUCKETS` holding all of H's valid rows (K_H otherwise), so the
   work follows |H| and rho, not K_H and v_cap; nothing is truncated by a bucket and the answer is
   the full computation's (the 2,306 house-path poses bit-identical).  A ``vmap`` batch shares the
   branch of its largest member (``custom_vmap``), so a batch runs one branch, not all.
2. **Parent ellipsoid** (erratum 7): with Q = -P / (-c), minimize trace(Q) subject to
   h^T Q h >= 1 (h in H, relative to r), lambda_max(Q) <= 1 / R_uav^2 and Q >= I / rho_s^2.
   *Decision:* Q is kept diagonal in the velocity frame U (e1 along v, e2 horizontal), Q = U
   diag(q) U^T, which turns the SDP into a 3-unknown LP: min c^T q, sum_i q_i (U^T h)_i^2 >= 1,
   1/rho_s^2 <= q_i <= 1/R_uav^2.  The cost is trace(Q) with weights (1 + 2 delta, 1 + delta, 1),
   delta = 1e-3, so the optimum is unique (the LP is degenerate for symmetric voxel layouts) and
   ties favour a longer axis along v.  Solved by a fixed-iteration interior-point method on the
   rows of smallest margin (:func:`jaxguide.corridors.lp.lp_cutting`), exact when it converges
   (``Status.MAX_ITERATIONS`` otherwise).  P = -Q / lambda_min(Q), c = -1 / lambda_min(Q), so
   P + I <= 0 by construction.  If a point of H lies within R_uav of r no ellipsoid contains the
   UAV: the bound is relaxed to 1 / min |h|^2 and ``Status.PRIMAL_INFEASIBLE`` is set (a concrete
   call with ``throw=True`` raises instead).
3. **Children** (3.32): centres r_l = r + (Q^{-1} / mu11)^{1/2} d_l on the boundary of the
   parent shrunk by mu11, d_l = [cos g cos e, sin g cos e, sin e] for the user directions
   (gamma_l, eta_l) (world frame, as printed); each solves the same LP about r_l without the UAV's
   bound (an upper bound 4 / min |h - r_l|^2 that never binds keeps the LP compact).
4. **O_c** (3.33): points of H whose scaled radius sqrt((h - centre)^T Q (h - centre)) in the
   unshrunk parent or any child is <= 1 + mu12.
5. **Polytope** (3.24)-(3.26), errata 5-6: normals F_q = the pyramid axes; f_q = F_q . r +
   min {F_q . (p - r) : p in O_c in S_q} - margin, or F_q . r + rho_s where S_q holds no point of
   O_c.  ``rule="chapter"`` takes the printed (3.26)-(3.27) instead: the minimum also runs over
   the other pyramids' closest points p_s (then minus the margin).

Margin and clearance use the map's voxel: margin = R_uav + |voxel| / 2 (= ``params.margin`` for
cubic voxels), clearance = margin / cos(alpha_max).  Status bits: BELOW_CLEARANCE when
min |p - r| over O_c < clearance (advisory); START_OUTSIDE_POLYTOPE when max_q (F_q . r - f_q) >
tol; NONFINITE_INPUT for a non-finite r or v (then computed at 0).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Any

import jax
import jax.custom_batching
import jax.numpy as jnp
import numpy as np

from jaxguide.corridors._common import (
    CELL_TOL,
    Ellipsoid,
    ObstaclePoints,
    PaddedObstacles,
    Polytope,
    _map_shape,
    _register,
    axes,
    first_k,
    gather,
    map_clearance,
    map_margin,
    pad_obstacles,
    pyramid_cell_soa,
    velocity_frame,
    window_halfwidth,
    window_pose,
    window_prefix,
    window_table,
)
from jaxguide.corridors.lp import lp_active
from jaxguide.params import check
from jaxguide.status import Status

__all__ = ["bubble_bath", "bubble_bath_path", "bubble_window", "BubbleInfo", "DEFAULT_CHILDREN", "TRACE_WEIGHTS"]

#: (gamma_l, eta_l) of the children (3.32), world frame: +-x, +-y, +-z
DEFAULT_CHILDREN: tuple[tuple[float, float], ...] = (
    (0.0, 0.0),
    (math.pi / 2, 0.0),
    (math.pi, 0.0),
    (3 * math.pi / 2, 0.0),
    (0.0, math.pi / 2),
    (0.0, -math.pi / 2),
)
#: weights of trace(Q) in the velocity frame (unique optimum, ties toward a long axis along v)
TRACE_WEIGHTS = (1.0 + 2e-3, 1.0 + 1e-3, 1.0)
RULES = ("pyramid", "chapter")


@_register(["parent", "children", "points", "offsets", "h_mask", "oc_mask", "n_H", "frame"])
@dataclass(frozen=True)
class BubbleInfo:
    """What Bubble Bath computed on the way (for tests, plots and diagnostics).

    Attributes:
        parent: :class:`Ellipsoid`, the unshrunk parent (centre r); the shrunk one is Q * mu11.
        children: :class:`Ellipsoid` with a leading axis L.
        points: f[K_H, 3] world positions of H's points (rows past n_H are padding).
        offsets: f[K_H, 3] the same relative to r (m).
        h_mask: bool[K_H] rows of H; oc_mask: bool[K_H] rows of O_c (subset of h_mask).
        n_H: int32, |H| before truncation.
        frame: f[3, 3] the velocity frame U (columns) in which every Q is diagonal.
    """

    parent: Any
    children: Any
    points: Any
    offsets: Any
    h_mask: Any
    oc_mask: Any
    n_H: Any
    frame: Any


def _horizon(g):
    return g.n_t * g.nu_s * g.dT


def bubble_window(params, voxel=None, full_set: bool = False) -> tuple[int, int, int]:
    """Static half-widths (voxels) of the gather window for concrete ``params``.

    Radius: max(v_cap n_t nu_s dT, safety radius) (or the sensing radius with ``full_set``).
    Compute it outside jit and pass it as ``window=`` when ``params`` are traced.
    """
    g, veh = params.guidance, params.vehicle
    vox = np.broadcast_to(np.asarray(g.voxel if voxel is None else voxel, dtype=float), (3,))
    if full_set:
        R = float(g.sensing_radius)
    else:
        mg = float(veh.radius) + 0.5 * float(np.linalg.norm(vox))
        R = max(float(g.v_cap) * float(_horizon(g)), float(g.safety_radius_factor) * mg)
    return window_halfwidth(R, vox)


def _is_map(src):
    return hasattr(src, "occupied") and hasattr(src, "explored")


def _unwrap(src):
    """A World's padded obstacles (built once with the World), else ``src`` itself."""
    from jaxguide.world import World

    return src.padded if isinstance(src, World) else src


def _source(src, params, window, full_set):
    """(Oflat, pshape, W, voxel) for a map / padded map, or Nones for a point list."""
    if isinstance(src, PaddedObstacles):
        if window is not None and tuple(int(w) for w in window) != src.window:
            raise ValueError(f"window={tuple(window)} differs from the padded map's window {src.window}")
        return src.flat, src.pshape, src.window, jnp.asarray(src.voxel)
    if _is_map(src):
        if window is None:
            if not _concrete(src.voxel, params):
                raise ValueError("window= is required when params or the map's voxel are traced: "
                                 "pass window=bubble_window(params, voxel, full_set) computed outside jit")
            window = bubble_window(params, np.asarray(src.voxel), full_set)
        W = tuple(int(w) for w in window)
        Oflat, pshape = pad_obstacles(src, W)
        return Oflat, pshape, W, jnp.asarray(src.voxel)
    return None, None, None, jnp.broadcast_to(jnp.asarray(params.guidance.voxel), (3,))


def _in_H(dp, v, rho, srad, occ):
    d2 = dp[0] * dp[0] + dp[1] * dp[1] + dp[2] * dp[2]
    ahead = dp[0] * v[0] + dp[1] * v[1] + dp[2] * v[2] >= 0.0
    return occ & (((d2 <= rho * rho * (1 + CELL_TOL)) & ahead) | (d2 <= srad * srad * (1 + CELL_TOL)))


#: static radii (voxels) of the window prefixes H may be read from, the full window past the last:
#: a pose reads the smallest prefix that holds every voxel within max(rho, safety radius) of it
WINDOW_RADII = (6.0, 10.0, 15.0)


def _select_map(src, Oflat, pshape, W, r, v, rho, srad, K):
    """H from the voxel window: (dp f[3, K], world f[3, K], valid bool[K], n_H).

    The window's offsets are sorted by rank, so every voxel within R = max(rho, srad) of r lies
    in a prefix of them (:func:`window_prefix`); the gather and the selection read the smallest
    static prefix of :data:`WINDOW_RADII` that does (:func:`_switch`), with the same positions,
    count and padding as the full window.
    """
    origin, voxel, shape = jnp.asarray(src.origin), jnp.asarray(src.voxel), _map_shape(src)
    o_tab = window_table(W)
    N = o_tab.shape[1]
    Kk = min(K, N)
    lens, radii = [], []
    for R in WINDOW_RADII:
        n = window_prefix(W, R)
        if n < N and n not in lens:
            lens.append(n)
            radii.append(R)
    lens.append(N)
    idx, resid, vox, dtype = window_pose(origin, voxel, r)

    def index(args):
        _, _, vx, _, _, rho, srad = args
        Rv = jnp.maximum(rho, srad) * math.sqrt(1 + CELL_TOL) / jnp.min(vx) * (1 + 1e-9)
        return jnp.sum((Rv > jnp.asarray(radii, Rv.dtype)).astype(jnp.int32))

    def branch(n, args):
        Of, org, vx, r, v, rho, srad = args
        occ, dp, _, _ = gather(Of, org, vx, shape, pshape, W, r, n)
        kb = min(Kk, n)
        pos, valid, n_H = first_k(_in_H(dp, v, rho, srad, occ), kb)
        if kb < Kk:  # the full window's padding: position 0, invalid
            pos = jnp.concatenate([pos, jnp.zeros(Kk - kb, pos.dtype)])
            valid = jnp.concatenate([valid, jnp.zeros(Kk - kb, bool)])
        return pos, valid, n_H, dp[:, pos]

    sg = jax.lax.stop_gradient
    args = (Oflat, origin, voxel, sg(r), sg(v), sg(jnp.asarray(rho, dtype)), sg(jnp.asarray(srad, dtype)))
    pos, valid, n_H, dpk = _switch(index, [functools.partial(branch, n) for n in lens], args)
    dpk = dpk + (resid - sg(resid))[:, None]  # + 0: the derivative of p - r in r (-1), as before
    wk = jnp.asarray(origin, dtype)[:, None] + (idx[:, None] + jnp.asarray(o_tab, dtype)[:, pos]) * vox[:, None]
    if Kk < K:
        pad = K - Kk
        dpk = jnp.concatenate([dpk, jnp.zeros((3, pad), dpk.dtype)], 1)
        wk = jnp.concatenate([wk, jnp.zeros((3, pad), wk.dtype)], 1)
        valid = jnp.concatenate([valid, jnp.zeros(pad, bool)])
    return dpk, wk, valid, n_H


def _switch(index, branches, args):
    """``lax.switch(index(args), branches, args)`` that stays a branch under ``vmap``.

    A plain switch on a batched index runs every branch (a select); here (``custom_vmap``) a batch
    runs one branch, the largest member index, so the branches must be ordered: a larger index
    gives the same answer wherever a smaller one applies.  ``args`` hold every traced input (none
    closed over, so a batched map or parameter is an ordinary batched argument) and carry no
    tangents (the callers stop their gradients).  ``index`` and ``branches`` may close over static
    values and NumPy constants only.
    """
    if len(branches) == 1:
        return branches[0](args)

    @jax.custom_batching.custom_vmap
    def call(args):
        return jax.lax.switch(index(args), branches, args)

    @call.def_vmap
    def _rule(axis_size, in_batched, args):
        (ax,) = in_batched
        axes_ = jax.tree_util.tree_map(lambda b: 0 if b else None, ax)
        i = jnp.max(jax.vmap(index, in_axes=(axes_,), axis_size=axis_size)(args))
        vb = [lambda a, f=f: jax.vmap(f, in_axes=(axes_,), axis_size=axis_size)(a) for f in branches]
        out = jax.lax.switch(i, vb, args)
        return out, jax.tree_util.tree_map(lambda _: True, out)

    return call(args)


def _select_points(src, r, v, rho, srad, K):
    """H from a padded point list, nearest first (ties by row index)."""
    pts = jnp.asarray(src.points, r.dtype)
    mask = jnp.asarray(src.mask, bool)
    M = pts.shape[0]
    if M < K:
        pts = jnp.concatenate([pts, jnp.zeros((K - M, 3), pts.dtype)])
        mask = jnp.concatenate([mask, jnp.zeros(K - M, bool)])
    dp = (pts - r).T
    inH = _in_H(dp, v, rho, srad, mask)
    n_H = jnp.sum(inH.astype(jnp.int32))
    d2 = jnp.sum(dp * dp, axis=0)
    # top_k puts equal keys in index order: ties by (distance, row index)
    _, sel = jax.lax.top_k(jnp.where(inH, -d2, -jnp.inf), K)
    return dp[:, sel], pts[sel].T, inH[sel], n_H


def _ellipsoid(centre, U, q):
    Q = (U * q) @ U.T
    lmin = jnp.min(q)
    return Ellipsoid(centre, Q, -Q / lmin, -1.0 / lmin)


def _quad(q, X):
    """sum_i q_i X_i^2 over the rows of X f[3, K]."""
    return q[0] * X[0] * X[0] + q[1] * X[1] * X[1] + q[2] * X[2] * X[2]


def _child_dirs(ang):
    """Directions d_l f[L, 3] of the children (3.32) from (gamma_l, eta_l) f[L, 2] (world frame)."""
    return jnp.stack(
        [jnp.cos(ang[:, 0]) * jnp.cos(ang[:, 1]), jnp.sin(ang[:, 0]) * jnp.cos(ang[:, 1]), jnp.sin(ang[:, 1])], -1
    )


def _rows(dp, hmask, U, R_uav, rs, mu11, thresh, *, n_az, n_el, children, full_set):
    """Everything Bubble Bath computes over H's rows dp f[3, B], hmask bool[B] (3.28)-(3.33), (3.26).

    Returns (q f[3] parent, qcs f[L, 3] children (frame diagonals), converged, oc bool[B],
    arg int32[n_p] the row of each pyramid's smallest F_q . (p - r) over O_c (-1: empty),
    min |h|^2 over H, min |h|^2 over O_c).  Only min / argmin / elementwise work runs along B,
    so trailing masked rows change nothing: any B holding every valid row gives the same answer.
    """
    dtype = dp.dtype
    hl = U.T @ dp  # [3, B] frame coordinates
    Wp = hl * hl
    d2h = Wp[0] + Wp[1] + Wp[2]
    dmin2 = jnp.min(jnp.where(hmask, d2h, jnp.inf))
    cvec = jnp.asarray(TRACE_WEIGHTS, dtype)
    lo = jnp.full(3, 1.0 / (rs * rs), dtype)
    hi_p = jnp.maximum(1.0 / (R_uav * R_uav), jnp.where(jnp.isfinite(dmin2), 1.0 / dmin2, 0.0))
    q, conv_p = lp_active(cvec, Wp, hmask, lo, jnp.full(3, hi_p, dtype))
    oc = hmask & (_quad(q, hl) <= thresh)

    # children (3.32): centres on the boundary of the parent shrunk by mu11
    if children:
        cl = (_child_dirs(jnp.asarray(children, dtype)) @ U) / jnp.sqrt(q) / jnp.sqrt(mu11)

        def child(c_l):
            X = hl - c_l[:, None]
            Wc = X * X
            dm = jnp.min(jnp.where(hmask, Wc[0] + Wc[1] + Wc[2], jnp.inf))
            hi = jnp.maximum(2.0 * lo[0], jnp.where(jnp.isfinite(dm), 4.0 / dm, 0.0))
            qc, conv = lp_active(cvec, Wc, hmask, lo, jnp.full(3, hi, dtype))
            return qc, conv, hmask & (_quad(qc, X) <= thresh)

        qcs, conv_c, occ_c = jax.vmap(child)(cl)
        oc = oc | jnp.any(occ_c, axis=0)
        converged = conv_p & jnp.all(conv_c)
    else:
        qcs = jnp.zeros((0, 3), dtype)
        converged = conv_p
    if full_set:
        oc = hmask

    F = axes(n_az, n_el, dtype)
    n_p = n_az * n_el
    cell = pyramid_cell_soa(dp[0], dp[1], dp[2], n_az, n_el)
    onehot = (jnp.arange(n_p)[:, None] == cell[None, :]) & oc[None, :]  # [n_p, B]
    proj = jnp.sum(F.T[:, cell] * dp, axis=0)
    pmat = jnp.where(onehot, proj[None, :], jnp.inf)
    arg = jnp.where(jnp.any(onehot, axis=1), jnp.argmin(pmat, axis=1), -1).astype(jnp.int32)
    doc2 = jnp.min(jnp.where(oc, d2h, jnp.inf))
    return q, qcs, converged, oc, arg, dmin2, doc2


#: static row buckets of H (each at most K_H): a pose's rows run in the smallest bucket holding all of
#: its valid rows (a prefix of the K_H slots), so the LPs scale with |H|, not K_H; never truncates
ROW_BUCKETS = (128,)


def _bucketed(rows, K, dp, hmask, *rest):
    """``rows`` on the smallest static bucket of :data:`ROW_BUCKETS` holding every valid row (a prefix
    of H's K slots), O_c padded back to K (:func:`_switch`: one bucket for a vmapped batch)."""
    buckets = tuple(sorted({b for b in ROW_BUCKETS if b < K})) + (K,)
    small = np.asarray(buckets[:-1], np.int32)  # NumPy: a jnp array made here would be a closed-over tracer

    def index(args):
        return jnp.sum((jnp.sum(args[1].astype(jnp.int32)) > small).astype(jnp.int32))

    def run(b, args):
        dp, hm, *rest = args
        q, qcs, conv, oc, arg, dmin2, doc2 = rows(dp[:, :b], hm[:b], *rest)
        return q, qcs, conv, jnp.pad(oc, (0, K - b)), arg, dmin2, doc2

    return _switch(index, [functools.partial(run, b) for b in buckets], (dp, hmask, *rest))


def _core(src, Oflat, pshape, W, r, v, params, full_set, rule, children, tol, voxel):
    g, veh = params.guidance, params.vehicle
    n_az, n_el, K = g.n_az, g.n_el, g.K_H
    dtype = jnp.result_type(jnp.asarray(r).dtype, jnp.float32)
    r = jnp.asarray(r, dtype)
    v = jnp.asarray(v, dtype)
    finite = jnp.all(jnp.isfinite(r)) & jnp.all(jnp.isfinite(v))
    r = jnp.where(finite, r, 0.0)
    v = jnp.where(finite, v, 0.0)
    R_uav = jnp.asarray(veh.radius, dtype)
    rs = jnp.asarray(g.sensing_radius, dtype)
    mg = map_margin(R_uav, voxel).astype(dtype)
    clear = map_clearance(R_uav, voxel, n_az, n_el).astype(dtype)
    speed = jnp.sqrt(jnp.sum(v * v))
    if full_set:
        rho, srad = rs, rs
    else:
        rho = jnp.maximum(jnp.minimum(speed, g.v_cap), g.v_bar) * _horizon(g)
        srad = g.safety_radius_factor * mg
    if Oflat is not None:
        dp, world, hmask, n_H = _select_map(src, Oflat, pshape, W, r, v, rho, srad, K)
    else:
        dp, world, hmask, n_H = _select_points(src, r, v, rho, srad, K)
    dp = dp.astype(dtype)  # [3, K]

    U = velocity_frame(v).astype(dtype)
    thresh = (1.0 + g.mu12) ** 2 * (1 + CELL_TOL)
    scal = tuple(jax.lax.stop_gradient(jnp.asarray(x, dtype)) for x in (R_uav, rs, g.mu11, thresh))
    rows = functools.partial(_rows, n_az=n_az, n_el=n_el, children=children, full_set=full_set)
    q, qcs, converged, oc, arg, dmin2, doc2 = _bucketed(rows, K, jax.lax.stop_gradient(dp), hmask,
                                                        jax.lax.stop_gradient(U), *scal)
    parent = _ellipsoid(r, U, q)
    if children:
        ang = jnp.asarray(children, dtype)
        cl = (_child_dirs(ang) @ U) / jnp.sqrt(q) / jnp.sqrt(g.mu11)  # [L, 3] frame coordinates
        centres = r + cl @ U.T
        kids = jax.vmap(lambda c, qq: _ellipsoid(c, U, qq))(centres, qcs)
    else:
        kids = None
    touching = dmin2 < R_uav * R_uav * (1 - CELL_TOL)

    # offsets per pyramid (3.26), erratum 6: the minimizing point of each pyramid (from the rows'
    # bucket), its projection recomputed here so that f keeps its derivatives in r and the margin
    F = axes(n_az, n_el, dtype)
    n_p = n_az * n_el
    nonempty = arg >= 0
    a = jnp.maximum(arg, 0)
    mn = jnp.where(nonempty, jnp.sum(F.T * dp[:, a], axis=0), jnp.inf)
    if rule == "chapter":
        cross = F @ dp[:, a]  # [q, s] = F_q . (p_s - r), p_s of (3.27)
        cross = jnp.where(nonempty[None, :] & ~jnp.eye(n_p, dtype=bool), cross, jnp.inf)
        mn = jnp.minimum(mn, jnp.min(cross, axis=1))
    Fr = F @ r
    f = Fr + jnp.where(jnp.isfinite(mn), mn - mg, rs)

    dist_oc = jnp.sqrt(doc2)
    status = jnp.int32(0)
    status |= jnp.where(n_H > K, jnp.int32(Status.H_TRUNCATED), 0)
    status |= jnp.where(dist_oc < clear, jnp.int32(Status.BELOW_CLEARANCE), 0)
    status |= jnp.where(jnp.max(Fr - f) > tol, jnp.int32(Status.START_OUTSIDE_POLYTOPE), 0)
    status |= jnp.where(touching, jnp.int32(Status.PRIMAL_INFEASIBLE), 0)
    status |= jnp.where(converged, 0, jnp.int32(Status.MAX_ITERATIONS))
    status |= jnp.where(finite, 0, jnp.int32(Status.NONFINITE_INPUT))
    info = BubbleInfo(parent, kids, world.T.astype(dtype), dp.T, hmask, oc, n_H.astype(jnp.int32), U)
    return Polytope(F, f, jnp.ones(n_p, bool), status, info)


_core_jit = jax.jit(_core, static_argnames=("pshape", "W", "full_set", "rule", "children", "tol"))


#: the parameters Bubble Bath consumes (generated checks: ``jaxguide.params.check``; traced ones skipped)
BUBBLE_FIELDS = ("mu11", "mu12", "sensing_radius", "radius", "n_az", "n_el", "K_H", "v_bar", "v_cap",
                 "safety_radius_factor", "n_t", "nu_s", "dT", "voxel")


def _check(src, r, v, params, rule, children, where="bubble_bath"):
    if rule not in RULES:
        raise ValueError(f"rule must be one of {RULES}, got {rule!r}")
    for name, x in (("r", r), ("v", v)):
        if np.shape(x)[-1:] != (3,):
            raise ValueError(f"{name} must have shape (3,) (world frame, m or m/s), got {np.shape(x)}")
    for c in children:
        if len(c) != 2:
            raise ValueError(f"children must be (gamma_l, eta_l) pairs (rad), got {c!r}")
    check(params, BUBBLE_FIELDS, where)
    if not isinstance(src, (ObstaclePoints, PaddedObstacles)) and not _is_map(src):
        raise ValueError("map_or_points must be a jaxguide.World, a VoxelMap (occupied, explored, origin, voxel), "
                         "PaddedObstacles or ObstaclePoints")


def _concrete(*xs):
    return not any(isinstance(x, jax.core.Tracer) for x in jax.tree_util.tree_leaves(xs))


def bubble_bath(
    map_or_points,
    r,
    v,
    params,
    *,
    full_set: bool = False,
    rule: str = "pyramid",
    children=DEFAULT_CHILDREN,
    window=None,
    tol: float = 1e-9,
    throw: bool = True,
) -> Polytope:
    """Bubble Bath polytope F x <= f around the UAV at r (3.24)-(3.33); see the module docstring.

    Pure and jit/vmap-able (``jax.vmap(bubble_bath, (None, 0, 0, None))`` over the poses of a
    path; or :func:`bubble_bath_path`, which pads the map once).  A World may be a traced argument:
    ``jax.jit(lambda w, r, v: bubble_bath(w, r, v, params, throw=False))``.

    Args:
        map_or_points: a :class:`jaxguide.World` (its padded obstacles: no re-padding; its static
            window is used and ``window``, if given, must equal it), a ``jaxguide.voxels.VoxelMap``
            (O = occupied & explored), the same padded once by :func:`pad_map`, or an
            :class:`ObstaclePoints` padded list (ranked by metric distance, ties by row).
        r: f[3] UAV position (m, world frame).  v: f[3] velocity (m/s).
        params: :class:`jaxguide.Params` (guidance n_az, n_el, K_H static; mu11, mu12, v_bar,
            v_cap, sensing_radius, safety_radius_factor, n_t, nu_s, dT; vehicle radius).
        full_set: O_c = all of O within the sensing radius (no ellipsoids needed; K_H nearest).
        rule: "pyramid" (erratum 6, default) or "chapter" ((3.26)-(3.27) as printed).
        children: static tuple of (gamma_l, eta_l) (rad) of the children (3.32).
        window: static half-widths (voxels) of the gather window; default
            :func:`bubble_window` (needs concrete params and map voxel; pass it under jit).
        tol: START_OUTSIDE_POLYTOPE threshold on max_q (F_q . r - f_q) (m).
        throw: with concrete inputs, raise ``ValueError`` when the UAV touches an obstacle
            (a point of H within the UAV radius) or the input is not finite.

    Returns:
        :class:`Polytope` with n_p = n_az n_el planes (plane_mask all True), status bits and a
        :class:`BubbleInfo`.

    Raises:
        ValueError: bad shapes, options or parameter ranges (ParameterError for :data:`BUBBLE_FIELDS`,
            generated from ``jaxguide.params.SPECS``: concrete values are checked, traced ones skipped);
            touching obstacle (``throw``).
    """
    map_or_points = _unwrap(map_or_points)
    _check(map_or_points, r, v, params, rule, children)
    children = tuple(tuple(float(a) for a in c) for c in children)
    Oflat, pshape, W, voxel = _source(map_or_points, params, window, full_set)
    out = _core_jit(map_or_points, Oflat, pshape, W, r, v, params, full_set, rule, children, float(tol), voxel)
    if throw and _concrete(map_or_points, r, v, params):
        st = int(out.status)
        if st & int(Status.NONFINITE_INPUT):
            raise ValueError(f"r and v must be finite, got r={np.asarray(r)}, v={np.asarray(v)}")
        if st & int(Status.PRIMAL_INFEASIBLE):
            raise ValueError(
                f"the UAV at r={np.asarray(r)} touches an obstacle: a point of O lies within the UAV radius "
                f"{params.vehicle.radius} m (allowed: every obstacle point farther than the radius)"
            )
    return out


def bubble_bath_path(map_or_points, rs, vs, params, *, window=None, **kw) -> Polytope:
    """Bubble Bath at every pose of a path: rs, vs f[L, 3] -> Polytope with a leading axis L.

    The map is padded once and the per-pose work is vmapped; jit it with ``params`` and the
    options closed over or static.  Accepts the keyword options of :func:`bubble_bath`.
    """
    map_or_points = _unwrap(map_or_points)
    rule = kw.get("rule", "pyramid")
    children = tuple(tuple(float(a) for a in c) for c in kw.get("children", DEFAULT_CHILDREN))
    _check(map_or_points, rs[0], vs[0], params, rule, children, "bubble_bath_path")
    full_set = kw.get("full_set", False)
    Oflat, pshape, W, voxel = _source(map_or_points, params, window, full_set)
    tol = kw.get("tol", 1e-9)
    return jax.vmap(
        lambda r, v: _core(map_or_points, Oflat, pshape, W, r, v, params, full_set, rule, children, tol, voxel)
    )(rs, vs)
