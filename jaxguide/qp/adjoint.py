"""Implicit differentiation of :func:`jaxguide.qp.solve` at its solution (``adjoint="implicit"``).

The transposed KKT system has the structure of the Newton system: the same row elimination and one
Riccati solve give the adjoint, and a ``jax.vjp`` of the KKT residual maps it to the problem data.
"""

from __future__ import annotations

import dataclasses
from functools import partial

import jax
import jax.numpy as jnp

from jaxguide.qp.ipm import _cap_D, _cap_scale, _CTz, _kernels, _qtilde, _residuals, _row_D, _stage_Cx
from jaxguide.qp.problem import _full_precision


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
    factor, lq_solve = _kernels(cfg.products)
    fac = factor(_qtilde(prob, _row_D(it.rs, ms), _row_D(it.rT, mT)), prob.S, prob.R, prob.A, prob.B)

    def row_e(rw, brw, mask):
        # transposed row elimination with b = -bar (b_s, b_v are 0: s and v are internal)
        den = rw.t * rw.z + rw.s * rw.v
        bz, bt = -brw.z, -brw.t
        return -mask * rw.z * (rw.v * bz + rw.t * bt) / den

    es = row_e(it.rs, bar.rs, ms)
    eT = row_e(it.rT, bar.rT, mT)
    gx = bar.x + _CTz(prob.C, es)
    gx = gx.at[-1].add(prob.CT.T @ eT)
    lx, lu, ly = lq_solve(fac, prob.A, prob.B, gx, bar.u, bar.y)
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
