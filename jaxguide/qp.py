r"""Structure-exploiting, batched, differentiable interior-point solver for the LQ-MPC QP.

The problem (one instance; shapes are static, ``vmap`` adds a leading batch axis)::

    minimize    sum_{j<N} [ 1/2 x_j' Q_j x_j + x_j' S_j u_j + 1/2 u_j' R_j u_j + q_j' x_j + r_j' u_j ]
                + 1/2 x_N' Q_N x_N + q_N' x_N + sum_rows w_i t_i
    subject to  x_0 = x0,   x_{j+1} = A_j x_j + B_j u_j + c_j                  (j = 0 .. N-1)
                C_j x_j - t_j <= d_j,   t_j >= 0                               (j = 0 .. N, m rows)
                CT x_N  - tT  <= dT,    tT  >= 0                               (terminal, mT rows)

over x_0 .. x_N (nx each), u_0 .. u_{N-1} (nu each) and one elastic slack t >= 0 per unmasked
inequality row (an exact L1 penalty w > 0; masked rows are absent: no constraint, no slack).
With the Lagrangian ``J + y_0'(x0 - x_0) + sum_j y_{j+1}'(A_j x_j + B_j u_j + c_j - x_{j+1})
+ z'(C x - t - d) - v't`` the KKT conditions solved here are, with s = d + t - C x >= 0,

    Q_j x_j + S_j u_j + q_j + C_j' z_j + A_j' y_{j+1} - y_j = 0,   S_j' x_j + R_j u_j + r_j + B_j' y_{j+1} = 0,
    w - z - v = 0,   s o z = 0,   t o v = 0,   (s, z, t, v) >= 0,

so ``y_j`` is the gradient of the optimal cost-to-go at stage j (``-y_0`` is d J / d x0) and
``0 <= z <= w`` are the inequality multipliers (``z = w`` on rows whose slack is in use).

Method: Mehrotra predictor-corrector primal-dual interior point.  Each row's slack pair (s, t)
and duals (z, v) are eliminated analytically: the Newton system reduces to an equality-
constrained LQ problem whose state weight is ``Q_j + C_j' diag(D_j) C_j`` with the per-row
diagonal ``D = z v / (t z + s v)`` (the series combination of the two complementarity pairs).
That LQ problem is solved by a Riccati recursion in ``lax.scan`` (one factorization per
iteration, reused by predictor and corrector): work linear in N, no dense KKT matrix.
Iterations run in ``lax.while_loop`` with a fixed maximum; under ``vmap`` converged members are
frozen (the batching rule of ``while_loop`` selects on the per-member predicate), so batched
and unbatched answers agree.

Numerics that decide how far it converges (float64 reaches a mean complementarity of ~1e-14,
float32 ~1e-6; see the MPC tests):

- the row elimination never divides by the elastic slack t (:func:`_row_e`): on inactive rows
  t ~ mu / w, and the textbook form's ``r / t ~ w`` terms cancel to ulp(w), the size of z there;
- the cost-to-go update is the Joseph form (:func:`_factor`), a sum of PSD terms in rounding;
- D is capped row by row at 1e8 (float64) times
  ``max(h, z_i |C_i| / xs) / |C_i|^2`` (h = max|Q, R|, xs = 1 + max|x0, c|) by raising s
  (:func:`_cap_D_rows`; float32 keeps the former cap, 1e5 (1 + max|q, r, w|)), and the
  corrector's Newton solve takes one step of iterative refinement with the same factorization,
  which recovers the accuracy the cap's conditioning costs.  (A cap scaled by the penalty w
  instead, 1e8 (1 + max|q, r, w|), let the rounding of the Newton solves grow the dual residual
  from 1e-12 to 1e-1 once mu < 1e-9: the float64 stalls of issue 14.)

Gradients (``adjoint="implicit"``, the default) come from a ``jax.custom_vjp`` that
differentiates the KKT conditions at the solution (OptNet style): the transposed KKT system has
the same structure, so the same row elimination and one Riccati solve give the adjoint, and a
``jax.vjp`` of the KKT residual w.r.t. the problem data maps it to every problem array.
``adjoint="unrolled"`` differentiates through a fixed number of frozen iterations instead
(``lax.scan``), for tests.

Input conventions: Q and R enter through their symmetric parts ``(M + M')/2`` (an asymmetric
matrix defines the same quadratic form; the residuals used to take ``Q x`` as given and solved
another problem); ``+inf`` in ``d``/``dT`` means "no bound" (the row is masked); masks and
``hard`` are bool.  Convexity means: every ``G_j = R_j + B_j' P_{j+1} B_j`` of the barrier-free
Riccati recursion is positive definite (the reduced Hessian on the dynamics' null space; Q may be
indefinite), checked once per solve (NONCONVEX otherwise).

Status (``jaxguide.status``; test a result with ``ok(sol.status)``: SOLVED and no failure bit):
failures are MAX_ITERATIONS, PRIMAL_INFEASIBLE (converged, and a hard row's slack above
``infeas_tol + 10 tol`` even after raising the hard rows' w x100 twice),
NONCONVEX, BREAKDOWN (a clamped Cholesky pivot or a non-finite step), NONFINITE_INPUT and
INVALID_INPUT (w <= 0 on an unmasked row, or a traced infeas_tol/soft_tol not > 0; every output is
zero); advisories are TERMINAL_SOFTENED (a soft row's slack above ``soft_tol``),
PENALTY_SATURATED (feasible only with the raised w) and WARM_START_REJECTED (a non-finite warm
start replaced by the cold start).  ``objective`` is the posed objective (quadratic + linear + the
soft rows' ``w t``); ``hard_penalty`` is the hard rows' elastic term.
"""

from __future__ import annotations

import dataclasses
import functools
from functools import partial
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
from jax import lax

from jaxguide.status import Status

__all__ = ["LQProblem", "QPSolution", "solve", "kkt_residual"]


def _register(cls):
    names = [f.name for f in dataclasses.fields(cls)]
    return jax.tree_util.register_dataclass(cls, data_fields=names, meta_fields=[])


def _full_precision(fn):
    """Trace ``fn`` with full-precision matmuls: on GPUs JAX's default float32 dot is TF32 (~1e-3
    relative), which stalls the interior point (0% SOLVED on an H100 before this).  Applied to
    :func:`solve` and to the VJP's backward pass, which is traced at differentiation time."""

    @functools.wraps(fn)
    def wrapped(*args, **kwargs):
        with jax.default_matmul_precision("highest"):
            return fn(*args, **kwargs)

    return wrapped


@_register
@dataclasses.dataclass(frozen=True)
class LQProblem:
    """One LQ-MPC QP instance (see the module docstring); every field is an array leaf.

    Attributes:
        A: ``[N, nx, nx]`` dynamics matrices.
        B: ``[N, nx, nu]`` input matrices.
        c: ``[N, nx]`` dynamics offsets.
        Q: ``[N+1, nx, nx]`` state weights (PSD; ``Q[N]`` is the terminal weight).
        S: ``[N, nx, nu]`` state-input cross weights.
        R: ``[N, nu, nu]`` input weights (PD).
        q: ``[N+1, nx]`` linear state costs.
        r: ``[N, nu]`` linear input costs.
        x0: ``[nx]`` the fixed initial state.
        C: ``[N+1, m, nx]`` stage inequality rows ``C_j x_j - t_j <= d_j``, or ``[m, nx]``: the
            same rows at every stage (cheaper; masks and offsets stay per stage).
        d: ``[N+1, m]`` their offsets.
        w: ``[N+1, m]`` L1 penalties (> 0) of their elastic slacks.
        row_mask: ``[N+1, m]`` bool, False = the row is absent.
        CT: ``[mT, nx]`` terminal rows ``CT x_N - tT <= dT``.
        dT: ``[mT]`` their offsets.
        wT: ``[mT]`` their penalties (> 0).
        maskT: ``[mT]`` bool.
        hard: ``[N+1, m]`` bool, True = a slack above ``infeas_tol`` means primal infeasibility;
            False = a soft row (its slack above ``soft_tol`` sets TERMINAL_SOFTENED).
        hardT: ``[mT]`` bool, the same for the terminal rows.
    """

    A: Any
    B: Any
    c: Any
    Q: Any
    S: Any
    R: Any
    q: Any
    r: Any
    x0: Any
    C: Any
    d: Any
    w: Any
    row_mask: Any
    CT: Any
    dT: Any
    wT: Any
    maskT: Any
    hard: Any
    hardT: Any


@_register
@dataclasses.dataclass(frozen=True)
class QPSolution:
    """Solution of :func:`solve` (one instance; ``vmap`` adds a leading axis).

    Attributes:
        x: ``[N+1, nx]`` states.  u: ``[N, nu]`` inputs.
        t: ``[N+1, m]`` elastic slacks of the stage rows (0 on masked rows).  tT: ``[mT]``.
        y: ``[N+1, nx]`` dynamics multipliers (``y_0`` belongs to ``x_0 = x0``).
        z: ``[N+1, m]`` inequality multipliers in ``[0, w]`` (0 on masked rows).  zT: ``[mT]``.
        objective: quadratic + linear terms + the soft rows' ``w t`` (the posed L1 penalty).
        hard_penalty: the hard rows' elastic term ``w t`` (~0 when the hard rows are feasible).
        status: int32 :class:`~jaxguide.status.Status` bits.
        iterations: int32 interior-point iterations (two Riccati solves, one factorization each).
        primal_residual: max abs violation of dynamics and ``s + C x - t - d = 0``.
        dual_residual: max abs residual of the stationarity conditions.
        complementarity: mean of ``s z`` and ``t v`` over the unmasked rows.
    """

    x: Any
    u: Any
    t: Any
    tT: Any
    y: Any
    z: Any
    zT: Any
    objective: Any
    hard_penalty: Any
    status: Any
    iterations: Any
    primal_residual: Any
    dual_residual: Any
    complementarity: Any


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
# small dense helpers (nu is tiny and static: closed-form Cholesky, vectorizes across vmap)


def _mv(M, v):
    return jnp.einsum("...ij,...j->...i", M, v)


def _mtv(M, v):
    return jnp.einsum("...ji,...j->...i", M, v)


def _spd_inverse(G):
    """Inverse of small SPD matrices ``[..., n, n]`` by an unrolled Cholesky (n static)."""
    return _spd_inverse_piv(G)[0]


def _spd_inverse_piv(G):
    """:func:`_spd_inverse` and the smallest relative pivot ``acc_i / |G_ii|`` of its Cholesky
    (``[...]``; <= 0 where a pivot was clamped at finfo.tiny: G is not positive definite)."""
    n = G.shape[-1]
    L = [[None] * n for _ in range(n)]
    piv = None
    for i in range(n):
        for j in range(i + 1):
            acc = G[..., i, j]
            for k in range(j):
                acc = acc - L[i][k] * L[j][k]
            if i == j:
                rel = jnp.where(acc > jnp.finfo(G.dtype).tiny, acc / jnp.maximum(jnp.abs(G[..., i, i]), acc), -1.0)
                piv = rel if piv is None else jnp.minimum(piv, rel)
                L[i][i] = jnp.sqrt(jnp.maximum(acc, jnp.finfo(G.dtype).tiny))
            else:
                L[i][j] = acc / L[j][j]
    # inverse of L (lower triangular), then G^-1 = L^-T L^-1
    Li = [[None] * n for _ in range(n)]
    for i in range(n):
        Li[i][i] = 1.0 / L[i][i]
        for j in range(i):
            acc = 0.0
            for k in range(j, i):
                acc = acc + L[i][k] * Li[k][j]
            Li[i][j] = -acc * Li[i][i]
    zero = jnp.zeros_like(G[..., 0, 0])
    Lim = jnp.stack([jnp.stack([Li[i][j] if j <= i else zero for j in range(n)], -1) for i in range(n)], -2)
    return jnp.einsum("...ki,...kj->...ij", Lim, Lim), piv


# --------------------------------------------------------------------------------------------
# Riccati solver of the equality-constrained LQ Newton system


# Products inside the scan bodies.  "fused": broadcast multiplies and sums, which XLA fuses into a
# few loops per step, where each 14 x 14 dot is a library call (a single N = 40 solve on the 2-core
# CPU: ~1.5x faster); "dot": matrix products, which batch into efficient batched GEMMs under vmap
# (~1.3x faster than "fused" at batch 64 there).


class _Ops(NamedTuple):
    mm: Any  # a @ b
    mtm: Any  # a' @ b
    mv: Any  # a @ v
    mtv: Any  # a' @ v


_FUSED = _Ops(
    lambda a, b: jnp.sum(a[:, :, None] * b[None, :, :], axis=1),
    lambda a, b: jnp.sum(a[:, :, None] * b[:, None, :], axis=0),
    lambda a, v: jnp.sum(a * v[None, :], axis=1),
    lambda a, v: jnp.sum(a * v[:, None], axis=0),
)
_DOT = _Ops(lambda a, b: a @ b, lambda a, b: a.T @ b, lambda a, v: a @ v, lambda a, v: a.T @ v)


def _ops(products):
    return _FUSED if products == "fused" else _DOT


class _Factor(NamedTuple):
    P: Any  # [N+1, nx, nx] cost-to-go Hessians
    K: Any  # [N, nu, nx] feedback gains
    Ginv: Any  # [N, nu, nu] inverse of R + B' P B
    piv: Any  # [N] smallest relative Cholesky pivot of R + B' P B (<= 0: clamped, not PD)


def _factor(Qt, S, R, A, B, ops=_FUSED):
    """Backward Riccati factorization for the state weights ``Qt`` (``[N+1, nx, nx]``).

    The cost-to-go update is the Joseph form ``[I; K]' [Q S; S' R] [I; K] + (A + B K)' P (A + B K)``,
    a sum of PSD terms whatever the rounding in K: the textbook ``Q + A'PA - Gux' Guu^-1 Gux``
    subtracts two ~D-sized terms (D ~ 1e9 on active terminal rows) and in float32 lost definiteness,
    then overflowed, on 13 of 64 MPC instances.
    """

    def step(P, inp):
        Qj, Sj, Rj, Aj, Bj = inp
        mm, mtm = ops.mm, ops.mtm
        PA = mm(P, Aj)
        PB = mm(P, Bj)
        Guu = Rj + mtm(Bj, PB)
        Gux = Sj.T + mtm(Bj, PA)
        Ginv, piv = _spd_inverse_piv(0.5 * (Guu + Guu.T))
        K = -mm(Ginv, Gux)
        Acl = Aj + mm(Bj, K)
        SK = mm(Sj, K)
        Pn = Qj + SK + SK.T + mtm(K, mm(Rj, K)) + mtm(Acl, mm(P, Acl))
        Pn = 0.5 * (Pn + Pn.T)
        return Pn, (Pn, K, Ginv, piv)

    PN = Qt[-1]
    _, (P, K, Ginv, piv) = lax.scan(step, PN, (Qt[:-1], S, R, A, B), reverse=True)
    return _Factor(jnp.concatenate([P, PN[None]], 0), K, Ginv, piv)


def _lq_solve(fac, A, B, gx, gu, f, ops=_FUSED):
    """Solve the LQ KKT system with linear terms ``gx [N+1,nx]``, ``gu [N,nu]``.

    Solves, for (dx, du, dy)::

        Qt_j dx_j + S_j du_j + A_j' dy_{j+1} - dy_j = -gx_j,  S_j' dx_j + R_j du_j + B_j' dy_{j+1} = -gu_j,
        dx_0 = f_0,  dx_{j+1} = A_j dx_j + B_j du_j + f_{j+1},   (terminal: Qt_N dx_N - dy_N = -gx_N)

    using the factorization of ``Qt`` (``dy_j = P_j dx_j + p_j``).
    """

    def bwd(p, inp):
        Pn, Aj, Bj, Kj, Gj, gxj, guj, fn = inp
        mv, mtv = ops.mv, ops.mtv
        b = mv(Pn, fn) + p
        hu = guj + mtv(Bj, b)
        k = -mv(Gj, hu)
        pj = gxj + mtv(Aj, b) + mtv(Kj, hu)
        return pj, (pj, k)

    pN = gx[-1]
    _, (p, k) = lax.scan(bwd, pN, (fac.P[1:], A, B, fac.K, fac.Ginv, gx[:-1], gu, f[1:]), reverse=True)
    p = jnp.concatenate([p, pN[None]], 0)

    def fwd(dx, inp):
        Kj, kj, Aj, Bj, fn = inp
        du = ops.mv(Kj, dx) + kj
        return ops.mv(Aj, dx) + ops.mv(Bj, du) + fn, (dx, du)

    dxN, (dx, du) = lax.scan(fwd, f[0], (fac.K, k, A, B, f[1:]))
    dx = jnp.concatenate([dx, dxN[None]], 0)
    dy = _mv(fac.P, dx) + p
    return dx, du, dy


def _lq_residual(Qt, S, R, A, B, gx, gu, f, dx, du, dy):
    """Residual of the LQ KKT system that :func:`_lq_solve` solves, at (dx, du, dy)."""
    rx = _mv(Qt, dx) + gx - dy
    rx = rx.at[:-1].add(_mv(S, du) + _mtv(A, dy[1:]))
    ru = _mtv(S, dx[:-1]) + _mv(R, du) + _mtv(B, dy[1:]) + gu
    rf = jnp.concatenate([(f[0] - dx[0])[None], _mv(A, dx[:-1]) + _mv(B, du) + f[1:] - dx[1:]], 0)
    return rx, ru, rf


def _lq_solve_refined(fac, Qt, S, R, A, B, gx, gu, f, n_refine, ops=_FUSED):
    """:func:`_lq_solve` plus ``n_refine`` steps of iterative refinement with the same factorization
    (see ``_N_REFINE``)."""
    dx, du, dy = _lq_solve(fac, A, B, gx, gu, f, ops)
    for _ in range(n_refine):
        rx, ru, rf = _lq_residual(Qt, S, R, A, B, gx, gu, f, dx, du, dy)
        cx, cu, cy = _lq_solve(fac, A, B, rx, ru, rf, ops)
        dx, du, dy = dx + cx, du + cu, dy + cy
    return dx, du, dy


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


def _direction(prob, fac, Qt, n_refine, ops, it, res, comp_s, comp_T):
    """Newton direction for complementarity targets ``comp = (rsz, rtv)`` per block."""
    rx, ru, f, (rts, rps), (rtT, rpT) = res
    ms, mT = prob.row_mask, prob.maskT
    es, gs = _row_e(it.rs, ms, rts, rps, *comp_s)
    eT, gT = _row_e(it.rT, mT, rtT, rpT, *comp_T)
    gx = rx + _CTz(prob.C, es)
    gx = gx.at[-1].add(prob.CT.T @ eT)
    dx, du, dy = _lq_solve_refined(fac, Qt, prob.S, prob.R, prob.A, prob.B, gx, ru, f, n_refine, ops)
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
    products: str = "fused"  # see _Ops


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
    ops = _ops(cfg.products)
    fac = _factor(Qt, prob.S, prob.R, prob.A, prob.B, ops)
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


def _run_while(prob, cfg, it0, ok):
    st = lax.while_loop(
        lambda st: (~st.done) & (st.k < cfg.max_iter), partial(_body, prob, cfg), _init_state(prob, cfg, it0, ok)
    )
    return st.it, st.k, st.conv, st.brk


def _run_scan(prob, cfg, it0, ok):
    def body(st, _):
        new = _body(prob, cfg, st)
        return jax.tree_util.tree_map(lambda a, b: jnp.where(st.done, a, b), st, new), None

    st, _ = lax.scan(body, _init_state(prob, cfg, it0, ok), None, length=cfg.max_iter)
    return st.it, st.k, st.conv, st.brk


# --------------------------------------------------------------------------------------------
# implicit differentiation


def kkt_residual(prob, it):
    """The KKT residual map F(w, theta) whose zero is the solution (complementarity excluded).

    Args:
        prob: :class:`LQProblem` with float masks.
        it: the primal-dual iterate.

    Returns:
        ``(rx, ru, f, (rt, rp) stage rows, (rt, rp) terminal rows)``.
    """
    return _residuals(prob, it)


@partial(jax.custom_vjp, nondiff_argnums=(0,))
def _at_solution(cfg, prob, it):
    """The identity on the (already computed) solution ``it`` of ``prob``; its VJP is the implicit
    one (the iterations run before, without gradients, and the escalation may re-solve)."""
    return it


def _at_solution_fwd(cfg, prob, it):
    return it, (prob, it)


@_full_precision
def _at_solution_bwd(cfg, resid, bar):
    prob, it = resid
    ms, mT = prob.row_mask, prob.maskT
    # D ~ z^2 / mu reaches 1e18 on active rows at mu ~ 1e-12, which wipes out the Riccati
    # products in float64 (and D C lambda_x multiplies huge by tiny); capping it is a
    # consistent O(1/D_MAX) perturbation of the active constraints (tested against FD).
    dmax = cfg.dmax_bwd if cfg.dmax_bwd is not None else (1e8 if it.x.dtype == jnp.float64 else 1e3)
    it = _cap_D(it, dmax * _cap_scale(prob))
    ops = _ops(cfg.products)
    fac = _factor(_qtilde(prob, _row_D(it.rs, ms), _row_D(it.rT, mT)), prob.S, prob.R, prob.A, prob.B, ops)

    def row_e(rw, brw, mask):
        # transposed row elimination with b = -bar (b_s, b_v are 0: s and v are internal)
        den = rw.t * rw.z + rw.s * rw.v
        bz, bt = -brw.z, -brw.t
        return -mask * rw.z * (rw.v * bz + rw.t * bt) / den

    es = row_e(it.rs, bar.rs, ms)
    eT = row_e(it.rT, bar.rT, mT)
    gx = bar.x + _CTz(prob.C, es)
    gx = gx.at[-1].add(prob.CT.T @ eT)
    lx, lu, ly = _lq_solve(fac, prob.A, prob.B, gx, bar.u, bar.y, ops)
    Cls, ClT = _stage_Cx(prob, lx)

    def row_l(rw, brw, mask, Cl):
        den = rw.t * rw.z + rw.s * rw.v
        bz, bt = -brw.z, -brw.t
        lt = mask * (rw.z * rw.t * (Cl - bz) + rw.s * rw.t * bt) / den
        lp = mask * (rw.z * rw.v * Cl / den) + row_e(rw, brw, mask)
        return lt, lp

    lts, lps = row_l(it.rs, bar.rs, ms, Cls)
    ltT, lpT = row_l(it.rT, bar.rT, mT, ClT)
    lam = (lx, lu, ly, (lts, lps), (ltT, lpT))
    _, vjp = jax.vjp(lambda p: _residuals(p, it), prob)
    (gprob,) = vjp(lam)
    zero_masks = dict(
        row_mask=jnp.zeros_like(prob.row_mask),
        maskT=jnp.zeros_like(prob.maskT),
        hard=jnp.zeros_like(prob.hard),
        hardT=jnp.zeros_like(prob.hardT),
    )
    gprob = dataclasses.replace(gprob, **zero_masks)
    return gprob, jax.tree_util.tree_map(jnp.zeros_like, it)


_at_solution.defvjp(_at_solution_fwd, _at_solution_bwd)


# --------------------------------------------------------------------------------------------
# initialization, warm start, API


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


def _all_finite(tree):
    leaves = [jnp.all(jnp.isfinite(a)) for a in jax.tree_util.tree_leaves(tree) if jnp.issubdtype(a.dtype, jnp.inexact)]
    return jnp.all(jnp.stack(leaves)) if leaves else jnp.asarray(True)


def _safe_problem(prob):
    """A benign problem of the same shapes (substituted for non-finite input)."""
    nx = prob.A.shape[-1]
    nu = prob.B.shape[-1]
    zeros = jax.tree_util.tree_map(jnp.zeros_like, prob)
    eye_u = jnp.broadcast_to(jnp.eye(nu, dtype=prob.R.dtype), prob.R.shape)
    del nx
    return dataclasses.replace(
        zeros,
        R=eye_u,
        d=jnp.ones_like(prob.d),
        dT=jnp.ones_like(prob.dT),
        w=jnp.ones_like(prob.w),
        wT=jnp.ones_like(prob.wT),
    )


def _check_shapes(prob):
    N, nx, nu = prob.B.shape
    m = prob.d.shape[-1]
    mT = prob.CT.shape[0]
    want = dict(
        A=(N, nx, nx), B=(N, nx, nu), c=(N, nx), Q=(N + 1, nx, nx), S=(N, nx, nu), R=(N, nu, nu),
        q=(N + 1, nx), r=(N, nu), x0=(nx,), C=(N + 1, m, nx) if jnp.ndim(prob.C) == 3 else (m, nx),
        d=(N + 1, m), w=(N + 1, m),
        row_mask=(N + 1, m), CT=(mT, nx), dT=(mT,), wT=(mT,), maskT=(mT,), hard=(N + 1, m), hardT=(mT,),
    )  # fmt: skip
    for name, shape in want.items():
        got = tuple(jnp.shape(getattr(prob, name)))
        if got != shape:
            raise ValueError(
                f"LQProblem.{name} must have shape {shape} (N={N}, nx={nx}, nu={nu}, m={m}, mT={mT}), got {got}"
            )
    if N < 1:
        raise ValueError(f"LQProblem horizon N must be >= 1, got {N}")
    if nu < 1:
        raise ValueError(f"LQProblem needs nu >= 1 inputs (B is [N, nx, nu]), got nu = {nu}")


def _objective(prob, x, u, t, tT):
    """(objective, hard_penalty): quadratic + linear terms + the soft rows' ``w t``; the hard rows'
    elastic term ``w t`` (0 when feasible) separately."""
    J = 0.5 * jnp.einsum("ji,jik,jk->", x, prob.Q, x) + jnp.sum(prob.q * x)
    J += jnp.einsum("ji,jik,jk->", x[:-1], prob.S, u) + 0.5 * jnp.einsum("ji,jik,jk->", u, prob.R, u)
    J += jnp.sum(prob.r * u)
    hs, hT = prob.hard, prob.hardT
    J += jnp.sum((1 - hs) * prob.w * t) + jnp.sum((1 - hT) * prob.wT * tT)
    return J, jnp.sum(hs * prob.w * t) + jnp.sum(hT * prob.wT * tT)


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
        # warm from the elastic solution (its slacks and duals): ~half the iterations of a cold start
        ms, mT = p.row_mask, p.maskT
        warm = _WarmView(it.x, it.u, ms * it.rs.t, mT * it.rT.t, ms * it.rs.z, mT * it.rT.z, it.y)
        it, k2, conv, brk2 = _run_while(p, cfg, _initial_iterate(p, warm, warm_floor), ok)
        return r + 1, it, k + k2, conv, brk | brk2, fac

    init = (jnp.int32(0), it, k, conv, brk, one)
    _, ite, ke, conve, brke, fac = lax.while_loop(need, body, init)
    use = (fac > 1) & conve & ~infeasible(ite, conve)
    pick = lambda a, b: jax.tree_util.tree_map(lambda x, y: jnp.where(use, x, y), a, b)
    return pick(ite, it), ke, jnp.where(use, conve, conv), jnp.where(use, brke, brk), jnp.where(use, fac, one)


def _nonconvex(prob):
    """True when some G_j = R_j + B_j' P_{j+1} B_j of the barrier-free Riccati recursion on (Q, S,
    R, A, B) is not positive definite: the reduced Hessian (on the dynamics' null space) is not PD,
    so the QP is not strictly convex in u (an indefinite Q with PD G_j is fine)."""
    fac = _factor(prob.Q, prob.S, prob.R, prob.A, prob.B)
    return jnp.min(fac.piv, initial=jnp.inf) <= 10 * jnp.finfo(prob.Q.dtype).eps


def _is_concrete(a):
    return not isinstance(a, jax.core.Tracer)


def _check_setting(name, value, lo, hi, lo_open=True, hi_open=False):
    """ValueError for a concrete setting outside its range (traced values are checked in jit)."""
    if not _is_concrete(value):
        return
    v = float(value)
    bad = not (v > lo if lo_open else v >= lo) or not (v < hi if hi_open else v <= hi)
    if bad or v != v:
        rng = f"{'(' if lo_open else '['}{lo}, {hi}{')' if hi_open else ']'}"
        raise ValueError(f"{name} must be a finite number in {rng}, got {value!r}")


_MASKS = ("row_mask", "maskT", "hard", "hardT")


@_full_precision
def solve(
    prob: LQProblem,
    *,
    max_iter: int = 50,
    tol: float | None = None,
    warm: Any = None,
    warm_valid: Any = True,
    adjoint: str = "implicit",
    infeas_tol: Any = 1e-4,
    soft_tol: Any = 1e-3,
    warm_floor: float = 1e-2,
    tau: float = 0.995,
    products: str = "fused",
) -> QPSolution:
    """Solve the LQ-MPC QP of the module docstring by a Riccati-based interior-point method.

    Args:
        prob: the problem (one instance; ``vmap`` for batches).  float32 or float64.  Q and R are
            used through their symmetric parts ``(M + M')/2`` (the quadratic form defines the QP);
            row_mask, maskT, hard, hardT must be bool; ``d``/``dT`` may hold ``+inf`` ("no
            bound": the row is treated as masked), ``-inf`` on an unmasked row is NONFINITE_INPUT.
        max_iter: maximum interior-point iterations (static; >= 1) per solve (a penalty escalation
            re-solves: see Status below).
        tol: convergence tolerance: primal residual <= tol (1 + max|x0, c, d|), dual residual <=
            tol (1 + max|q, r, y, z|) (the rows' ``w - z - v`` relative to 1 + max w) and mean
            complementarity (``s z``, ``t v`` over the unmasked rows, in the objective's units) <=
            tol.  Default 1e-10 in float64 (1e-12 is reachable: the MPC tests use it), 1e-4 in
            float32 (at 1e-5, 11 of 256 benchmark QPs at N = 40 stall in rounding, and a batch runs
            as many iterations as its slowest member).
        warm: a previous :class:`QPSolution` (primal and dual start) or any object with ``x``
            ``[N+1, nx]`` and ``u`` ``[N, nu]`` (primal start); None = cold start (rollout of
            u = 0).  Not differentiated.  A non-finite warm start is replaced by the cold start
            (WARM_START_REJECTED).
        warm_valid: bool (may be traced): False = ignore ``warm`` and start cold, with no advisory bit
            (one compiled program for callers whose first step has no warm start, e.g. the MPC).
        adjoint: "implicit" (KKT implicit differentiation, default) or "unrolled" (reverse
            mode through ``max_iter`` frozen iterations; slower, for tests; a penalty-escalated
            solution is not differentiated there).
        infeas_tol: a hard row's slack above ``infeas_tol + 10 tol`` at convergence sets
            PRIMAL_INFEASIBLE (> 0; the second term keeps the threshold above the slack's own
            accuracy: in float32 at tol 1e-4 the slack of a feasible row reaches ~1e-3).
        soft_tol: a soft row's slack above this sets TERMINAL_SOFTENED (> 0).
        warm_floor: how far a warm start is pushed into the interior (slacks >= floor, duals in
            ``[floor w, (1 - floor) w]``); in (0, 0.5).
        tau: fraction-to-the-boundary factor of the step length, in (0, 1).
        products: how the Riccati recursions multiply their small matrices: "fused" (broadcast
            multiply-sums that XLA fuses; the fastest single solve on CPU, ~1.5x at N = 40) or
            "dot" (matrix products; ~1.3x faster than "fused" under ``vmap`` on CPU, where they
            become batched GEMMs).  Same results to rounding.

    Returns:
        :class:`QPSolution`.  Test it with ``jaxguide.status.ok(sol.status)`` (SOLVED and no
        failure bit), never with SOLVED alone.

    Raises:
        ValueError: bad shapes or dtypes, nu = 0, or a concrete setting out of range (tol, tau,
        warm_floor, infeas_tol, soft_tol, max_iter, adjoint, products).  Bad *data* (NaN/inf,
        w <= 0 on an unmasked row) never raises: it is a status bit, so one bad member of a batch
        leaves the others untouched.

    Status bits (failures make ``ok`` False; advisories do not):
        SOLVED (tolerances met) or MAX_ITERATIONS (failure).  PRIMAL_INFEASIBLE (failure): at
        convergence a hard row's slack exceeds the threshold above, after the hard rows' penalty
        was raised x100 up to twice (float64 only: float32 is not accurate enough at the raised
        w; a converged but unconverged-slack iterate is never called
        infeasible); PENALTY_SATURATED (advisory): feasible only after such a raise.  NONCONVEX
        (failure): some G_j of the barrier-free factorization is not PD.  BREAKDOWN (failure): a
        Cholesky pivot was clamped in the iterations or a step went non-finite.
        NONFINITE_INPUT / INVALID_INPUT (failures; every output is zero): NaN/inf data (other than
        +inf in d, dT), or w <= 0 on an unmasked row, or a traced infeas_tol/soft_tol that is not
        > 0.  TERMINAL_SOFTENED (advisory): a soft row's slack exceeds ``soft_tol``.
        WARM_START_REJECTED (advisory).

    Example:
        >>> from jaxguide.status import ok  # doctest: +SKIP
        >>> sol = solve(prob)  # doctest: +SKIP
        >>> bool(ok(sol.status))  # doctest: +SKIP
        True
    """
    if adjoint not in ("implicit", "unrolled"):
        raise ValueError(f"adjoint must be 'implicit' or 'unrolled', got {adjoint!r}")
    if products not in ("fused", "dot"):
        raise ValueError(f"products must be 'fused' or 'dot', got {products!r}")
    if int(max_iter) < 1:
        raise ValueError(f"max_iter must be an integer >= 1, got {max_iter}")
    _check_shapes(prob)
    for name in _MASKS:
        if jnp.result_type(getattr(prob, name)) != jnp.bool_:
            raise ValueError(f"LQProblem.{name} must be a bool array, got dtype {jnp.result_type(getattr(prob, name))}")
    dtype = jnp.result_type(prob.Q)
    if not jnp.issubdtype(dtype, jnp.floating):
        raise ValueError(f"LQProblem.Q must be float32 or float64, got {dtype}")
    if tol is None:
        tol = 1e-10 if dtype == jnp.float64 else 1e-4
    _check_setting("tol", tol, 0.0, float("inf"), hi_open=True)
    _check_setting("tau", tau, 0.0, 1.0, hi_open=True)
    _check_setting("warm_floor", warm_floor, 0.0, 0.5, hi_open=True)
    _check_setting("infeas_tol", infeas_tol, 0.0, float("inf"), hi_open=True)
    _check_setting("soft_tol", soft_tol, 0.0, float("inf"), hi_open=True)
    cfg = _Config(int(max_iter), float(tol), float(tau), products=products)

    fl = lambda a: jnp.asarray(a, dtype)
    probf = jax.tree_util.tree_map(fl, prob)
    sym = lambda M: 0.5 * (M + jnp.swapaxes(M, -1, -2))
    # +inf offsets are "no bound": the row is masked (and its offset made finite)
    noboundS, noboundT = jnp.isposinf(probf.d), jnp.isposinf(probf.dT)
    probf = dataclasses.replace(
        probf, Q=sym(probf.Q), R=sym(probf.R),
        d=jnp.where(noboundS, 1.0, probf.d), dT=jnp.where(noboundT, 1.0, probf.dT),
        row_mask=probf.row_mask * ~noboundS, maskT=probf.maskT * ~noboundT,
    )  # fmt: skip
    finite = _all_finite(probf)
    itol, stol = fl(infeas_tol), fl(soft_tol)
    valid = (jnp.all((probf.w > 0) | (probf.row_mask == 0)) & jnp.all((probf.wT > 0) | (probf.maskT == 0))
             & (itol > 0) & (stol > 0))  # fmt: skip
    ok = finite & valid
    warm_ok = jnp.asarray(True)
    use_warm = jnp.asarray(True)
    if warm is not None:
        warm = jax.tree_util.tree_map(lambda a: lax.stop_gradient(fl(a)), _WarmView.of(warm))
        warm_ok = _all_finite(warm) | ~jnp.asarray(warm_valid, bool)
        use_warm = warm_ok & jnp.asarray(warm_valid, bool)
    safe = _safe_problem(probf)
    # double where: non-finite inputs never reach the numerics (nor their gradients)
    probs = jax.tree_util.tree_map(lambda a, b: jnp.where(ok, a, b), probf, safe)
    it0 = _initial_iterate(probs, None, warm_floor)
    if warm is not None:
        warm = jax.tree_util.tree_map(lambda a: jnp.where(use_warm, a, jnp.zeros_like(a)), warm)
        itw = _initial_iterate(probs, warm, warm_floor)
        it0 = jax.tree_util.tree_map(lambda a, b: jnp.where(use_warm, a, b), itw, it0)
    it0 = lax.stop_gradient(it0)

    # (absolute: a hard row's slack is in the row's units; scaled by 1 + max|d| it let a 1.8 cm
    # violation of an MPC polytope plane pass in float32)
    thr = lax.stop_gradient(itol + 10.0 * cfg.tol)
    probs_ng = lax.stop_gradient(probs)
    if adjoint == "implicit":
        it, k, conv, brk = _run_while(probs_ng, cfg, it0, ok)
        it, k, conv, brk, fac = _escalate(probs_ng, cfg, it, k, conv, brk, ok, thr, warm_floor)
        probs = _with_hard_penalty(probs, fac)
        # the differentiable identity at the solution: the implicit VJP there
        it = _at_solution(cfg, probs, lax.stop_gradient(it))
    else:
        it, k, conv, brk = _run_scan(probs, cfg, it0, ok)
        ite, ke, conve, brke, fac = _escalate(probs_ng, cfg, lax.stop_gradient(it), k, conv, brk, ok, thr, warm_floor)
        esc = fac > 1
        it = jax.tree_util.tree_map(lambda a, b: jnp.where(esc, a, b), ite, it)
        k, conv, brk = ke, conve, brke
        probs = _with_hard_penalty(probs, fac)

    ms, mT = probs.row_mask, probs.maskT
    t, tT = ms * it.rs.t, mT * it.rT.t
    z, zT = ms * it.rs.z, mT * it.rT.z
    J, Jh = _objective(probs, it.x, it.u, t, tT)
    res = _residuals(probs, lax.stop_gradient(it))
    rprim, rdual, mu, _ = _measures(probs, lax.stop_gradient(it), res)

    hard, hardT = probs.hard * ms, probs.hardT * mT
    soft, softT = (1 - probs.hard) * ms, (1 - probs.hardT) * mT
    tt, ttT = lax.stop_gradient(t), lax.stop_gradient(tT)
    # only a converged slack says anything about feasibility (at MAX_ITERATIONS it is unconverged)
    infeas = conv & ((jnp.max(hard * tt, initial=0.0) > thr) | (jnp.max(hardT * ttT, initial=0.0) > thr))
    softened = (jnp.max(soft * tt, initial=0.0) > stol) | (jnp.max(softT * ttT, initial=0.0) > stol)
    i32 = lambda flag, bit: jnp.where(flag, jnp.int32(int(bit)), jnp.int32(0))
    status = (
        i32(conv, Status.SOLVED)
        | i32(~conv, Status.MAX_ITERATIONS)
        | i32(infeas, Status.PRIMAL_INFEASIBLE)
        | i32(softened, Status.TERMINAL_SOFTENED)
        | i32(conv & ~infeas & (fac > 1), Status.PENALTY_SATURATED)
        | i32(_nonconvex(probs_ng), Status.NONCONVEX)
        | i32(brk, Status.BREAKDOWN)
        | i32(~warm_ok, Status.WARM_START_REJECTED)
    )
    bad = jnp.int32(int(Status.MAX_ITERATIONS)) | i32(~finite, Status.NONFINITE_INPUT)
    bad = bad | i32(finite & ~valid, Status.INVALID_INPUT)
    status = jnp.where(ok, status, bad)
    zf = lambda a: jnp.where(ok, a, jnp.zeros_like(a))
    return QPSolution(
        x=zf(it.x), u=zf(it.u), t=zf(t), tT=zf(tT), y=zf(it.y), z=zf(z), zT=zf(zT), objective=zf(J),
        hard_penalty=zf(Jh), status=status, iterations=jnp.where(ok, k, 0).astype(jnp.int32),
        primal_residual=zf(rprim), dual_residual=zf(rdual), complementarity=zf(mu),
    )  # fmt: skip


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
