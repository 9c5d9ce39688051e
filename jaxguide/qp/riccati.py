r"""Riccati factorization and solves of the equality-constrained LQ Newton system.

Each interior-point iteration (:mod:`jaxguide.qp.ipm`) eliminates the rows and is left with::

    minimize  sum_{j<N} [ 1/2 dx_j' Qt_j dx_j + dx_j' S_j du_j + 1/2 du_j' R_j du_j + gx_j' dx_j + gu_j' du_j ]
              + 1/2 dx_N' Qt_N dx_N + gx_N' dx_N
    subject to  dx_0 = f_0,   dx_{j+1} = A_j dx_j + B_j du_j + f_{j+1},

whose KKT system :func:`_factor` (backward Riccati recursion, Joseph form) and :func:`_lq_solve`
(backward then forward sweep in ``lax.scan``) solve in work linear in N.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax.numpy as jnp
from jax import lax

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
    Lim, piv = _chol_inv_factor(lambda i, j: G[..., i, j], G.shape[-1], G.dtype, -1)
    return jnp.einsum("...ki,...kj->...ij", Lim, Lim), piv


def _spd_inverse_piv_last(G):
    """:func:`_spd_inverse_piv` on ``[n, n, batch]`` (the batch axis last)."""
    Lim, piv = _chol_inv_factor(lambda i, j: G[i, j], G.shape[0], G.dtype, 0)
    return jnp.sum(Lim[:, :, None] * Lim[:, None, :], axis=0), piv


def _chol_inv_factor(g, n, dtype, axis):
    """``L^-1`` of the Cholesky factor of the SPD matrices whose entries ``g(i, j)`` are arrays of the
    batch shape, stacked into ``[..., n, n]`` (axis -1) or ``[n, n, ...]`` (axis 0), and the pivot."""
    L = [[None] * n for _ in range(n)]
    piv = None
    tiny = jnp.finfo(dtype).tiny
    for i in range(n):
        for j in range(i + 1):
            acc = g(i, j)
            for k in range(j):
                acc = acc - L[i][k] * L[j][k]
            if i == j:
                rel = jnp.where(acc > tiny, acc / jnp.maximum(jnp.abs(g(i, i)), acc), -1.0)
                piv = rel if piv is None else jnp.minimum(piv, rel)
                L[i][i] = jnp.sqrt(jnp.maximum(acc, tiny))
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
    zero = jnp.zeros_like(g(0, 0))
    rows = [jnp.stack([Li[i][j] if j <= i else zero for j in range(n)], axis) for i in range(n)]
    return jnp.stack(rows, axis - 1 if axis < 0 else 0), piv


# --------------------------------------------------------------------------------------------
# Riccati solver of the equality-constrained LQ Newton system


# Products inside the scan bodies.  "fused": broadcast multiplies and sums, which XLA fuses into a
# few loops per step, where each 14 x 14 dot is a library call (a single N = 40 solve on the 2-core
# CPU: ~1.5x faster); "dot": matrix products, which batch into efficient batched GEMMs under vmap
# (~1.3x faster than "fused" at batch 64 there).


class _Ops(NamedTuple):
    """How the recursions multiply (one stage's matrices; the batch-last kernels of
    :mod:`jaxguide.qp.batched` carry a trailing batch axis through the same recursions)."""

    mm: Any  # a @ b
    mtm: Any  # a' @ b
    mv: Any  # a @ v
    mtv: Any  # a' @ v
    T: Any = lambda a: a.T  # a'
    spd_inverse: Any = None  # (inverse, smallest relative pivot) of an SPD matrix; None: _spd_inverse_piv
    stage_mv: Any = None  # M[j] @ v[j] over a stack of stages; None: _mv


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

    mm, mtm, T = ops.mm, ops.mtm, ops.T
    spd_inverse = ops.spd_inverse or _spd_inverse_piv

    def step(P, inp):
        Qj, Sj, Rj, Aj, Bj = inp
        PA = mm(P, Aj)
        PB = mm(P, Bj)
        Guu = Rj + mtm(Bj, PB)
        Gux = T(Sj) + mtm(Bj, PA)
        Ginv, piv = spd_inverse(0.5 * (Guu + T(Guu)))
        K = -mm(Ginv, Gux)
        Acl = Aj + mm(Bj, K)
        SK = mm(Sj, K)
        Pn = Qj + SK + T(SK) + mtm(K, mm(Rj, K)) + mtm(Acl, mm(P, Acl))
        Pn = 0.5 * (Pn + T(Pn))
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
    dy = (ops.stage_mv or _mv)(fac.P, dx) + p
    return dx, du, dy


def _lq_residual(Qt, S, R, A, B, gx, gu, f, dx, du, dy):
    """Residual of the LQ KKT system that :func:`_lq_solve` solves, at (dx, du, dy)."""
    rx = _mv(Qt, dx) + gx - dy
    rx = rx.at[:-1].add(_mv(S, du) + _mtv(A, dy[1:]))
    ru = _mtv(S, dx[:-1]) + _mv(R, du) + _mtv(B, dy[1:]) + gu
    rf = jnp.concatenate([(f[0] - dx[0])[None], _mv(A, dx[:-1]) + _mv(B, du) + f[1:] - dx[1:]], 0)
    return rx, ru, rf


def _lq_solve_refined(fac, Qt, S, R, A, B, gx, gu, f, n_refine, ops=_FUSED, solve=None):
    """:func:`_lq_solve` plus ``n_refine`` steps of iterative refinement with the same factorization
    (see ``jaxguide.qp.ipm._N_REFINE``); ``solve(fac, A, B, gx, gu, f)`` replaces :func:`_lq_solve`
    (e.g. the batch-last kernel of :mod:`jaxguide.qp.batched`)."""
    if solve is None:
        solve = lambda fac, A, B, gx, gu, f: _lq_solve(fac, A, B, gx, gu, f, ops)
    dx, du, dy = solve(fac, A, B, gx, gu, f)
    for _ in range(n_refine):
        rx, ru, rf = _lq_residual(Qt, S, R, A, B, gx, gu, f, dx, du, dy)
        cx, cu, cy = solve(fac, A, B, rx, ru, rf)
        dx, du, dy = dx + cx, du + cu, dy + cy
    return dx, du, dy
