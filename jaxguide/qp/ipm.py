"""The interior-point iteration of :func:`jaxguide.qp.solve`: iterates, KKT residuals, row elimination,
the Mehrotra predictor-corrector step, the caps of D, the convergence test, the ``while_loop`` and
``scan`` drivers, initial iterates and warm starts, and the escalation of the hard rows' penalty.

The method and its numerics are described in the :mod:`jaxguide.qp` docstring.
"""

from __future__ import annotations

import dataclasses
import functools
from functools import partial
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
from jax import lax

from jaxguide.qp import batched
from jaxguide.qp.riccati import _factor, _lq_solve, _lq_solve_refined, _mtv, _mv, _ops


class _Rows(NamedTuple):
    """Interior-point row variables of one block (stage rows ``[N+1, m]`` or terminal ``[mT]``)."""

    t: Any  # elastic slack
    s: Any  # s = d + t - C x
    z: Any  # multiplier of C x - t <= d
    v: Any  # multiplier of t >= 0


class _Iterate(NamedTuple):
    x: Any
    u: Any
    y: Any
    rs: _Rows  # stage rows
    rT: _Rows  # terminal rows


# --------------------------------------------------------------------------------------------
# KKT residuals and the Newton step


def _stage_Cx(prob, x):
    return _Cx(prob.C, x), prob.CT @ x[-1]


# C is [N+1, m, nx] (stage-varying rows) or [m, nx] (the same rows at every stage, as in the MPC):
# the shared form turns the row products into one matrix product per call instead of N+1 small ones


def _Cx(C, x):
    return x @ C.T if C.ndim == 2 else jnp.einsum("jmi,ji->jm", C, x)


def _CTz(C, z):
    return z @ C if C.ndim == 2 else _mtv(C, z)


def _CDC(C, D):
    if C.ndim == 2:
        # one [(N+1) nx, m] x [m, nx] matrix product instead of N+1 batched ones
        n1, nx = D.shape[0], C.shape[1]
        W = (D[:, None, :] * C.T[None]).reshape(n1 * nx, -1)
        return (W @ C).reshape(n1, nx, nx)
    return jnp.einsum("jmi,jm,jmk->jik", C, D, C)


def _residuals(prob, it):
    """KKT residuals: (rx, ru, f, (rt, rp) per block)."""
    x, u, y, rs, rT = it
    ms, mT = prob.row_mask, prob.maskT
    zs, zT = ms * rs.z, mT * rT.z
    Qx = _mv(prob.Q, x)
    rx = Qx + prob.q + _CTz(prob.C, zs)
    rx = rx.at[:-1].add(_mv(prob.S, u) + _mtv(prob.A, y[1:]))
    rx = rx - y
    rx = rx.at[-1].add(prob.CT.T @ zT)
    ru = _mtv(prob.S, x[:-1]) + _mv(prob.R, u) + prob.r + _mtv(prob.B, y[1:])
    f0 = prob.x0 - x[0]
    fd = _mv(prob.A, x[:-1]) + _mv(prob.B, u) + prob.c - x[1:]
    f = jnp.concatenate([f0[None], fd], 0)
    Cxs, CxT = _stage_Cx(prob, x)
    rts = ms * (prob.w - rs.z - rs.v)
    rtT = mT * (prob.wT - rT.z - rT.v)
    rps = ms * (rs.s + Cxs - rs.t - prob.d)
    rpT = mT * (rT.s + CxT - rT.t - prob.dT)
    return rx, ru, f, (rts, rps), (rtT, rpT)


def _pos(a):
    # guards divisions: a slack or dual rounded to exactly 0 (float32) must not give inf/NaN
    return jnp.maximum(a, jnp.finfo(a.dtype).tiny)


def _row_D(rw, mask):
    return mask * rw.z * rw.v / _pos(rw.t * rw.z + rw.s * rw.v)


def _row_e(rw, mask, rt, rp, rsz, rtv):
    """Eliminate one row block's (t, s, z, v): ``dz = D C dx + e``; returns (e, g) for :func:`_row_back`.

    Written without dividing by t: on an inactive row t ~ mu / w, and the textbook form's
    ``rtv / t ~ w`` terms cancel to ulp(w) ~ 1e-12 (w ~ 1e4), which is the size of z there; that
    noise blocked the steps and floored the complementarity near 1e-11 in float64 (it now reaches
    1e-14) and near 1e-3 in float32.
    """
    den = _pos(rw.t * rw.z + rw.s * rw.v)
    a = rw.z * rp - rsz
    b = rw.t * rt + rtv
    return mask * (rw.v * a + rw.z * b) / den, rw.t * a - rw.s * b


def _row_back(rw, mask, Cdx, e, g, rp, rtv):
    den = _pos(rw.t * rw.z + rw.s * rw.v)
    dt = mask * (rw.t * rw.z * Cdx + g) / den
    dz = mask * (rw.z * rw.v * Cdx / den + e)
    ds = mask * (-rp - Cdx + dt)
    # ~ulp(v) absolute where t is tiny (v ~ w there), relative to v where t is not
    dv = mask * (-rtv - rw.v * dt) / _pos(rw.t)
    return _Rows(dt, ds, dz, dv)


def _qtilde(prob, Ds, DT):
    Qt = prob.Q + _CDC(prob.C, Ds)
    return Qt.at[-1].add(jnp.einsum("mi,m,mk->ik", prob.CT, DT, prob.CT))


def _kernels(products):
    """(factor(Qt, S, R, A, B), lq_solve(fac, A, B, gx, gu, f)) for a ``products`` setting: "last" is
    the batch-last pair of :mod:`jaxguide.qp.batched` (per-instance "fused" unless vmapped)."""
    if products == "last":
        return batched.factor, batched.lq_solve
    if products == "auto":
        return batched.factor_auto, batched.lq_solve_auto
    ops = _ops(products)
    return partial(_factor, ops=ops), partial(_lq_solve, ops=ops)


def _direction(prob, fac, Qt, n_refine, products, it, res, comp_s, comp_T):
    """Newton direction for complementarity targets ``comp = (rsz, rtv)`` per block."""
    rx, ru, f, (rts, rps), (rtT, rpT) = res
    ms, mT = prob.row_mask, prob.maskT
    es, gs = _row_e(it.rs, ms, rts, rps, *comp_s)
    eT, gT = _row_e(it.rT, mT, rtT, rpT, *comp_T)
    gx = rx + _CTz(prob.C, es)
    gx = gx.at[-1].add(prob.CT.T @ eT)
    solve = _kernels(products)[1]
    dx, du, dy = _lq_solve_refined(fac, Qt, prob.S, prob.R, prob.A, prob.B, gx, ru, f, n_refine, solve=solve)
    Cdxs, CdxT = _stage_Cx(prob, dx)
    ds_ = _row_back(it.rs, ms, Cdxs, es, gs, rps, comp_s[1])
    dT_ = _row_back(it.rT, mT, CdxT, eT, gT, rpT, comp_T[1])
    return _Iterate(dx, du, dy, ds_, dT_)


def _max_step(rw, drw, mask):
    """Largest alpha in (0, 1] keeping every (t, s, z, v) of unmasked rows nonnegative."""
    a = jnp.asarray(1.0, rw.t.dtype)
    for val, dval in zip(rw, drw, strict=True):
        ratio = jnp.where((mask > 0) & (dval < 0), -val / jnp.where(dval < 0, dval, -1.0), jnp.inf)
        a = jnp.minimum(a, jnp.min(ratio, initial=jnp.inf))
    return a


def _comp_sum(rw, mask):
    return jnp.sum(mask * (rw.s * rw.z + rw.t * rw.v))


def _axpy(a, d, it):
    return jax.tree_util.tree_map(lambda p, q: p + a * q, it, d)


class _Config(NamedTuple):
    max_iter: int
    tol: float
    tau: float
    dmax: float | None = None  # cap of D in the iterations, relative to 1 + max|q, r, w|
    dmax_bwd: float | None = None  # cap of D in the adjoint
    products: str = "fused"  # see _Ops; "last": jaxguide.qp.batched
    chunk: int | None = None  # under vmap, the iterations run in chunks of this many members (see _run_while)
    compact: bool = False  # under vmap, unconverged members are compacted into smaller buckets (see _run_while)


#: iterative-refinement steps per corrector solve (both precisions): with D capped at ``_dmax`` the
#: Newton systems have condition ~1e12 (float64), and one step with the same factorization takes
#: their error from ~1e-4 to ~1e-8 relative; without it the dual residual stalled near 1e-7 on
#: softened terminals (3 of 1024 random QPs, and the 30 m unreachable terminal)
_N_REFINE = 1


def _dmax(dtype, value):
    """Cap of D relative to 1 + max|q, r, w| (see :func:`_cap_D`): 1e10 stalled the dual residual on
    softened terminals; 1e6 stalls the complementarity on ordinary instances."""
    if value is not None:
        return value
    return 1e8 if dtype == jnp.float64 else 1e5


class _State(NamedTuple):
    it: _Iterate
    res: Any  # KKT residuals at it
    k: Any  # iterations done
    done: Any  # converged (or non-finite input)
    conv: Any  # converged
    brk: Any  # a Cholesky pivot was clamped in some iteration (BREAKDOWN)


def _amax(*xs):
    return jnp.max(jnp.stack([jnp.max(jnp.abs(a), initial=0.0) for a in xs]))


def _measures(prob, it, res):
    rx, ru, f, (rts, rps), (rtT, rpT) = res
    rprim = _amax(f, rps, rpT)
    # w - z - v is relative to the penalties w (~1e4): its floor is ulp(w), not ulp(1)
    wmax = 1.0 + _amax(prob.row_mask * prob.w, prob.maskT * prob.wT)
    rdual = jnp.maximum(_amax(rx, ru), _amax(rts, rtT) / wmax)
    nrow = 2.0 * jnp.maximum(jnp.sum(prob.row_mask) + jnp.sum(prob.maskT), 1.0)
    mu = (_comp_sum(it.rs, prob.row_mask) + _comp_sum(it.rT, prob.maskT)) / nrow
    return rprim, rdual, mu, nrow


def _scales(prob, it):
    """Scales of the primal and dual residuals: the data's magnitudes, and for the dual residual also
    the multipliers it sums (y ~ 1e5 on active constraints: its floor is ulp(max|y|), not ulp(1))."""
    sp = 1.0 + _amax(prob.x0, prob.c, prob.row_mask * prob.d, prob.maskT * prob.dT)
    sd = 1.0 + _amax(prob.q, prob.r, it.y, prob.row_mask * it.rs.z, prob.maskT * it.rT.z)
    return sp, sd


def _cap_scale(prob):
    return 1.0 + _amax(prob.q, prob.r, prob.row_mask * prob.w, prob.maskT * prob.wT)


def _cap_D_rows(prob, it, dmax):
    """Raise s so that ``D_i <= dmax max(h, z_i |C_i| / xs) / |C_i|^2`` on every row, with
    h = max|Q, R| and xs = 1 + max|x0, c|.

    The cap bounds each row's term ``D_i C_i' C_i`` in ``Q + C' D C`` relative to the Hessian's
    scale (units: both terms are cost / x^2), and grows with the row's own multiplier z_i (active
    rows of softened terminals need ~w there).  The former cap ``dmax (1 + max|q, r, w|)`` scaled
    every row by the penalty w (1e3..1e5) whatever its multiplier: D ~ 1e13 on rows with z ~ 1 lost the dual residual to
    rounding (it grew from 1e-12 to 1e-1 once mu < 1e-9), the cause of the stalls of issue 14.
    """
    h = _amax(prob.Q, prob.R)
    h = jnp.where(h > 0, h, 1.0)
    xs = 1.0 + _amax(prob.x0, prob.c)
    c2 = jnp.sum(prob.C * prob.C, -1)
    cT2 = jnp.sum(prob.CT * prob.CT, -1)

    def cap(rw, c2):
        tiny = jnp.finfo(rw.v.dtype).tiny
        cn = jnp.sqrt(c2)
        dm = dmax * jnp.maximum(h, rw.z * cn / xs) / jnp.maximum(c2, tiny)
        s = jnp.maximum(rw.s, rw.z / dm - rw.t * rw.z / jnp.maximum(rw.v, tiny))
        return rw._replace(s=s)

    return it._replace(rs=cap(it.rs, c2), rT=cap(it.rT, cT2))


def _converged(prob, cfg, it):
    """Convergence test; returns (converged, residuals at it)."""
    res = _residuals(prob, it)
    rprim, rdual, mu, nrow = _measures(prob, it, res)
    sp, sd = _scales(prob, it)
    # mean complementarity (the duality gap over the row count), in the objective's units
    conv = (rprim <= cfg.tol * sp) & (rdual <= cfg.tol * sd) & (mu <= cfg.tol)
    # a NaN/inf anywhere in the iterate reaches one of the three measures
    finite = jnp.isfinite(rprim) & jnp.isfinite(rdual) & jnp.isfinite(mu)
    return conv, res, finite


def _cap_D(it, dmax):
    """Raise s so that D = z v / (t z + s v) <= dmax on every row (a consistent perturbation)."""

    def cap(rw):
        tiny = jnp.finfo(rw.v.dtype).tiny
        s = jnp.maximum(rw.s, rw.z / dmax - rw.t * rw.z / jnp.maximum(rw.v, tiny))
        return rw._replace(s=s)

    return it._replace(rs=cap(it.rs), rT=cap(it.rT))


def _ipm_step(prob, cfg, it, res):
    """One Mehrotra predictor-corrector iteration from ``it`` with residuals ``res``."""
    ms, mT = prob.row_mask, prob.maskT
    _, _, mu, nrow = _measures(prob, it, res)
    # cap D (see _cap_D): without it the Riccati products lose all precision near mu ~ 1e-13
    if it.x.dtype == jnp.float64:
        itc = _cap_D_rows(prob, it, _dmax(it.x.dtype, cfg.dmax))
    else:  # float32: the former cap (the row cap solved 85 instead of 93 of 94 MPC instances there)
        itc = _cap_D(it, _dmax(it.x.dtype, cfg.dmax) * _cap_scale(prob))
    Qt = _qtilde(prob, _row_D(itc.rs, ms), _row_D(itc.rT, mT))
    ops = cfg.products
    fac = _kernels(ops)[0](Qt, prob.S, prob.R, prob.A, prob.B)
    # predictor (affine scaling)
    comp_s, comp_T = (it.rs.s * it.rs.z, it.rs.t * it.rs.v), (it.rT.s * it.rT.z, it.rT.t * it.rT.v)
    # the predictor only sets the centring and the second-order term: no refinement needed there
    aff = _direction(prob, fac, Qt, 0, ops, itc, res, comp_s, comp_T)
    a_aff = jnp.minimum(_max_step(it.rs, aff.rs, ms), _max_step(it.rT, aff.rT, mT))
    trial = _axpy(a_aff, aff, it)
    mu_aff = (_comp_sum(trial.rs, ms) + _comp_sum(trial.rT, mT)) / nrow
    # no unmasked row (mu = 0, an unconstrained LQ): no centring; 0/0 was NaN and stopped the solve
    sigma = jnp.where(mu > 0, jnp.clip((mu_aff / jnp.where(mu > 0, mu, 1.0)) ** 3, 0.0, 1.0), 0.0)
    smu = sigma * mu

    def target(rw, drw):
        return (rw.s * rw.z + drw.s * drw.z - smu, rw.t * rw.v + drw.t * drw.v - smu)

    d = _direction(prob, fac, Qt, _N_REFINE, ops, itc, res, target(it.rs, aff.rs), target(it.rT, aff.rT))
    alpha = jnp.minimum(_max_step(it.rs, d.rs, ms), _max_step(it.rT, d.rT, mT))
    alpha = jnp.minimum(1.0, cfg.tau * alpha)
    return _axpy(alpha, d, it), jnp.min(fac.piv, initial=jnp.inf) <= 0


def _init_state(prob, cfg, it0, ok):
    conv0, res0, _ = _converged(prob, cfg, it0)
    conv0 = conv0 & ok
    return _State(it0, res0, jnp.int32(0), conv0 | ~ok, conv0, jnp.asarray(False))


def _body(prob, cfg, st):
    it, clamped = _ipm_step(prob, cfg, st.it, st.res)
    conv, res, finite = _converged(prob, cfg, it)
    brk = st.brk | clamped
    new = _State(it, res, st.k + 1, conv, conv, brk)
    # a non-finite step (numerical breakdown) keeps the last iterate and stops, unconverged
    stop = _State(st.it, st.res, st.k + 1, jnp.asarray(True), jnp.asarray(False), jnp.asarray(True))
    return jax.tree_util.tree_map(lambda a, b: jnp.where(finite, a, b), new, stop)


def _run_while1(prob, cfg, it0, ok):
    st = lax.while_loop(
        lambda st: (~st.done) & (st.k < cfg.max_iter), partial(_body, prob, cfg), _init_state(prob, cfg, it0, ok)
    )
    return st.it, st.k, st.conv, st.brk


def _run_while(prob, cfg, it0, ok):
    """The iterations (``lax.while_loop``) from ``it0``; returns (it, k, conv, brk).

    Under ``vmap`` a ``while_loop`` runs every member until the slowest one has converged.  With
    ``cfg.chunk`` set, the vmapped loop instead runs over consecutive chunks of ``chunk`` members
    (``lax.map``; the batch is padded with done members to a multiple), each chunk stopping at its
    own slowest member: a few slow members cost their chunks' time, not the batch's.  Each member's
    iterations are those of the plain vmapped loop (converged members are frozen either way), up to
    rounding: a batched product's rounding may depend on the batch size.
    """
    if cfg.compact:
        return _compacted_while(cfg)(prob, it0, ok)
    if cfg.chunk is None:
        return _run_while1(prob, cfg, it0, ok)
    return _chunked_while(cfg)(prob, it0, ok)


#: compaction (cfg.compact): the vmapped loop runs the whole batch until at most 1/_BUCKET_RATIO of
#: it is unconverged, then gathers those members into a bucket of that static size and goes on
#: there, and so on, down to buckets of _MIN_BUCKET members
_BUCKET_RATIO = 8
_MIN_BUCKET = 8


def _batched_while(cfg, batched_run):
    """The while loop of one member, and under ``vmap`` ``batched_run(prob, it0, ok, size)`` on the batch."""

    @jax.custom_batching.custom_vmap
    def run(prob, it0, ok):
        return _run_while1(prob, cfg, it0, ok)

    @run.def_vmap
    def rule(axis_size, in_batched, prob, it0, ok):
        leaves, tree = jax.tree_util.tree_flatten((prob, it0, ok))
        prob, it0, ok = jax.tree_util.tree_unflatten(tree, batched._batch_first(axis_size, in_batched, leaves))
        out = batched_run(prob, it0, ok, axis_size)
        return out, jax.tree_util.tree_map(lambda _: True, out)

    return run


@functools.cache
def _compacted_while(cfg):
    def batched_run(prob, it0, ok, size):
        st = jax.vmap(partial(_init_state, cfg=cfg))(prob, it0=it0, ok=ok)
        st = _compact_run(cfg, prob, st, size)
        return st.it, st.k, st.conv, st.brk

    return _batched_while(cfg, batched_run)


def _compact_run(cfg, prob, st, size):
    """Iterate the batch ``st`` (``size`` members) until every member is done, compacting (see above)."""
    active = lambda st: (~st.done) & (st.k < cfg.max_iter)
    sub = size // _BUCKET_RATIO
    limit = sub if sub >= _MIN_BUCKET else 0
    body1 = jax.vmap(partial(_body, cfg=cfg))

    def body(st):
        new = body1(prob, st=st)
        on = active(st)
        return jax.tree_util.tree_map(lambda a, b: jnp.where(on.reshape(on.shape + (1,) * (a.ndim - 1)), a, b), new, st)

    st = lax.while_loop(lambda st: jnp.sum(active(st)) > limit, body, st)
    if limit == 0:
        return st
    # the (at most ``sub``) unconverged members first, then done ones (unchanged by the bucket's loop)
    idx = jnp.argsort(~active(st), stable=True)[:sub]
    take = lambda a: a[idx]
    st_sub = _compact_run(cfg, jax.tree_util.tree_map(take, prob), jax.tree_util.tree_map(take, st), sub)
    return jax.tree_util.tree_map(lambda a, b: a.at[idx].set(b), st, st_sub)


@functools.cache
def _chunked_while(cfg):
    def batched_run(prob, it0, ok, size):
        c = min(cfg.chunk, size)
        n = -(-size // c)
        pad = n * c - size
        if pad:
            rep = lambda a: jnp.concatenate([a, jnp.repeat(a[:1], pad, 0)], 0)
            prob, it0 = jax.tree_util.tree_map(rep, (prob, it0))
            ok = jnp.concatenate([ok, jnp.zeros((pad,), bool)], 0)  # padding: done at the start
        split = lambda a: a.reshape(n, c, *a.shape[1:])
        xs = jax.tree_util.tree_map(split, (prob, it0, ok))
        out = lax.map(lambda a: jax.vmap(partial(_run_while1, cfg=cfg))(a[0], it0=a[1], ok=a[2]), xs)
        return jax.tree_util.tree_map(lambda a: a.reshape(n * c, *a.shape[2:])[:size], out)

    return _batched_while(cfg, batched_run)


def _run_scan(prob, cfg, it0, ok):
    def body(st, _):
        new = _body(prob, cfg, st)
        return jax.tree_util.tree_map(lambda a, b: jnp.where(st.done, a, b), st, new), None

    st, _ = lax.scan(body, _init_state(prob, cfg, it0, ok), None, length=cfg.max_iter)
    return st.it, st.k, st.conv, st.brk


# --------------------------------------------------------------------------------------------
# initial iterates and warm start


def _cold_start(prob):
    dt = prob.x0.dtype

    def roll(x, inp):
        Aj, cj = inp
        return Aj @ x + cj, x

    xN, xs = lax.scan(roll, prob.x0, (prob.A, prob.c))
    x = jnp.concatenate([xs, xN[None]], 0)
    u = jnp.zeros(prob.r.shape, dt)
    return x, u, None, None


def _rows_from(prob_d, prob_w, Cx, mask, t0, z0, floor):
    """Interior row variables from a primal guess (t0 None = cold) and duals (z0 None = cold)."""
    viol = Cx - prob_d
    if t0 is None:
        t = jnp.maximum(viol, 0.0) + 1.0
    else:
        t = jnp.maximum(jnp.maximum(t0, viol + floor), floor)
    s = jnp.maximum(prob_d + t - Cx, floor)
    if z0 is None:
        z = jnp.minimum(0.5 * prob_w, 1.0)
    else:
        z = jnp.clip(z0, floor * prob_w, (1.0 - floor) * prob_w)
    v = prob_w - z
    one = jnp.ones_like(t)
    pick = lambda a: jnp.where(mask > 0, a, one)
    return _Rows(pick(t), pick(s), pick(z), pick(v))


def _initial_iterate(prob, warm, warm_floor):
    if warm is None:
        x, u, _, _ = _cold_start(prob)
        ts = tT = zs = zT = y = None
        floor = 1.0
    else:
        x, u = warm.x, warm.u
        ts = getattr(warm, "t", None)
        tT = getattr(warm, "tT", None)
        zs = getattr(warm, "z", None)
        zT = getattr(warm, "zT", None)
        y = getattr(warm, "y", None)
        floor = warm_floor
    Cxs, CxT = _stage_Cx(prob, x)
    rs = _rows_from(prob.d, prob.w, Cxs, prob.row_mask, ts, zs, floor)
    rT = _rows_from(prob.dT, prob.wT, CxT, prob.maskT, tT, zT, floor)
    if y is None:
        y = jnp.zeros_like(x)
    return _Iterate(x, u, y, rs, rT)


#: penalty escalations (static): a converged solve whose hard rows keep a slack is re-solved with
#: the hard rows' w raised by _ESCALATE_FACTOR, at most this many times (issue 14: feasible
#: instances whose true multipliers, 1.2e5-4.4e5, exceed w = 1e4 were reported infeasible)
_N_ESCALATE = 2
_ESCALATE_FACTOR = 100.0


def _hard_slack(prob, it):
    hs, hT = prob.hard * prob.row_mask, prob.hardT * prob.maskT
    return jnp.maximum(jnp.max(hs * it.rs.t, initial=0.0), jnp.max(hT * it.rT.t, initial=0.0))


def _with_hard_penalty(prob, factor):
    return dataclasses.replace(
        prob,
        w=prob.w * jnp.where(prob.hard > 0, factor, 1.0),
        wT=prob.wT * jnp.where(prob.hardT > 0, factor, 1.0),
    )


def _escalate(prob, cfg, it, k, conv, brk, ok, thr, warm_floor):
    """Re-solve (warm) with the hard rows' penalty raised while converged and a hard slack > thr.

    A ``while_loop``: no work unless some member needs it (under ``vmap`` the members that do not
    are frozen).  When no raise makes the hard rows feasible, the solve with the posed w is kept
    (PRIMAL_INFEASIBLE, as before the escalation existed).  Returns (it, k, conv, brk, factor)."""
    one = jnp.ones((), it.x.dtype)
    infeasible = lambda it, conv: conv & (_hard_slack(prob, it) > thr)

    # float64 only: in float32 the solves at the raised w were off by 2e-2..1e-1 (4 of 94 MPC
    # instances), so float32 keeps PRIMAL_INFEASIBLE there
    n_esc = _N_ESCALATE if it.x.dtype == jnp.float64 else 0

    def need(st):
        r, it, _, conv, _, _ = st
        return (r < n_esc) & ok & infeasible(it, conv)

    def body(st):
        r, it, k, conv, brk, fac = st
        fac = fac * _ESCALATE_FACTOR
        p = _with_hard_penalty(prob, fac)
        # warm from the elastic solution's primal (x, u) and y only; the rows restart from their default
        # interior point there.  Its slacks and duals are not kept: a hard row's slack t > 0 with z at the
        # old w leaves v = w_new - z ~ w_new, a complementarity t v ~ 1e5-1e6 that made the raised solve
        # stall at max_iter (a feasible MPC instance whose multiplier 2.9e6 needs w = 1e8 was reported
        # PRIMAL_INFEASIBLE; test_mpc.py::test_escalation_restarts_the_rows)
        warm = _WarmView(it.x, it.u, None, None, None, None, it.y)
        # (not compacted: rare, and each compacted loop is one more compiled copy of the iteration)
        it, k2, conv, brk2 = _run_while(p, cfg._replace(compact=False), _initial_iterate(p, warm, warm_floor), ok)
        return r + 1, it, k + k2, conv, brk | brk2, fac

    init = (jnp.int32(0), it, k, conv, brk, one)
    _, ite, ke, conve, brke, fac = lax.while_loop(need, body, init)
    use = (fac > 1) & conve & ~infeasible(ite, conve)
    pick = lambda a, b: jax.tree_util.tree_map(lambda x, y: jnp.where(use, x, y), a, b)
    return pick(ite, it), ke, jnp.where(use, conve, conv), jnp.where(use, brke, brk), jnp.where(use, fac, one)


def _nonconvex(prob, products="fused"):
    """True when some G_j = R_j + B_j' P_{j+1} B_j of the barrier-free Riccati recursion on (Q, S,
    R, A, B) is not positive definite: the reduced Hessian (on the dynamics' null space) is not PD,
    so the QP is not strictly convex in u (an indefinite Q with PD G_j is fine)."""
    fac = _kernels(products)[0](prob.Q, prob.S, prob.R, prob.A, prob.B)
    return jnp.min(fac.piv, initial=jnp.inf) <= 10 * jnp.finfo(prob.Q.dtype).eps


class _WarmView(NamedTuple):
    x: Any
    u: Any
    t: Any = None
    tT: Any = None
    z: Any = None
    zT: Any = None
    y: Any = None

    @classmethod
    def of(cls, warm):
        if isinstance(warm, tuple) and not hasattr(warm, "x"):
            return cls(*warm)
        get = lambda n: getattr(warm, n, None)
        return cls(warm.x, warm.u, get("t"), get("tT"), get("z"), get("zT"), get("y"))
