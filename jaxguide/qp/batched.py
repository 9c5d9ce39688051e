r"""Batch-last Riccati kernels, used automatically when :func:`jaxguide.qp.solve` is vmapped.

Under ``vmap`` the recursions of :mod:`jaxguide.qp.riccati` become, per stage, batched products of
14 x 14 matrices: each a library call on a tiny GEMM.  Here the batch axis is the last one
(``[..., n, n, batch]``) and every product is a broadcast multiply-sum over the matrix indices,
which XLA fuses into loops that vectorize over the batch (SIMD lanes on a CPU, threads on a GPU).

:func:`factor` and :func:`lq_solve` are ``jax.custom_batching.custom_vmap`` functions: called on one
instance they are exactly :func:`~jaxguide.qp.riccati._factor` / :func:`~jaxguide.qp.riccati._lq_solve`
(the "fused" products); under ``vmap`` their rule moves the batch axis last, runs the batch-last
recursions and moves it back.  Both compute the same operations in the same order as the
per-instance recursions (rounding aside).  ``custom_vmap`` supports forward mode only, so the
interior-point iterations (never differentiated with ``adjoint="implicit"``) and the implicit
adjoint's solve use them, and ``adjoint="unrolled"`` keeps the per-instance kernels.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from jaxguide.qp.riccati import _DOT, _FUSED, _Ops, _spd_inverse_piv_last
from jaxguide.qp.riccati import _factor as _factor1
from jaxguide.qp.riccati import _lq_solve as _lq_solve1

# products with the batch axis last: a [n, k, b], b [k, m, b], v [k, b]


def _mm(a, b):
    return jnp.einsum("ikb,kjb->ijb", a, b)


def _mtm(a, b):
    return jnp.einsum("kib,kjb->ijb", a, b)


def _mv(a, v):
    return jnp.einsum("ikb,kb->ib", a, v)


def _mtv(a, v):
    return jnp.einsum("kib,kb->ib", a, v)


#: the recursions of jaxguide.qp.riccati with every product over a trailing batch axis
_LAST = _Ops(_mm, _mtm, _mv, _mtv, T=lambda a: jnp.swapaxes(a, 0, 1), spd_inverse=_spd_inverse_piv_last,
             stage_mv=lambda M, v: jnp.einsum("jikb,jkb->jib", M, v))


def _factor_last(Qt, S, R, A, B):
    """:func:`jaxguide.qp.riccati._factor` on batch-last arrays (``Qt [N+1, nx, nx, b]`` ...)."""
    return _factor1(Qt, S, R, A, B, _LAST)


def _lq_solve_last(fac, A, B, gx, gu, f):
    """:func:`jaxguide.qp.riccati._lq_solve` on batch-last arrays."""
    return _lq_solve1(fac, A, B, gx, gu, f, _LAST)


def _batch_first(axis_size, in_batched, args):
    """The args with a leading batch axis (broadcast where unbatched)."""
    return [
        a if b else jnp.broadcast_to(a, (axis_size, *jnp.shape(a)))
        for a, b in zip(args, jax.tree_util.tree_leaves(in_batched), strict=True)
    ]


def _last(a):
    return jnp.moveaxis(a, 0, -1)


def _first(a):
    return jnp.moveaxis(a, -1, 0)


@jax.custom_batching.custom_vmap
def factor(Qt, S, R, A, B):
    """:func:`jaxguide.qp.riccati._factor` ("fused" products); batch-last under ``vmap``."""
    return _factor1(Qt, S, R, A, B, _FUSED)


@factor.def_vmap
def _factor_rule(axis_size, in_batched, Qt, S, R, A, B):
    args = [_last(a) for a in _batch_first(axis_size, in_batched, [Qt, S, R, A, B])]
    out = jax.tree_util.tree_map(_first, _factor_last(*args))
    return out, jax.tree_util.tree_map(lambda _: True, out)


@jax.custom_batching.custom_vmap
def lq_solve(fac, A, B, gx, gu, f):
    """:func:`jaxguide.qp.riccati._lq_solve` ("fused" products); batch-last under ``vmap``."""
    return _lq_solve1(fac, A, B, gx, gu, f, _FUSED)


@lq_solve.def_vmap
def _lq_solve_rule(axis_size, in_batched, fac, A, B, gx, gu, f):
    leaves, tree = jax.tree_util.tree_flatten((fac, A, B, gx, gu, f))
    leaves = [_last(a) for a in _batch_first(axis_size, in_batched, leaves)]
    fac, A, B, gx, gu, f = jax.tree_util.tree_unflatten(tree, leaves)
    out = tuple(_first(a) for a in _lq_solve_last(fac, A, B, gx, gu, f))
    return out, (True, True, True)


# "auto": the per-instance "fused" products, and under vmap the "dot" products (batched GEMMs; the
# fastest batched form on a CPU: at N = 40, batch 1024, float64, per problem and factorization
# 0.73 ms against 1.0 ms batch-last and 1.7 ms "fused" vmapped, same process)


@jax.custom_batching.custom_vmap
def factor_auto(Qt, S, R, A, B):
    """:func:`jaxguide.qp.riccati._factor`: "fused" products, "dot" under ``vmap``."""
    return _factor1(Qt, S, R, A, B, _FUSED)


@factor_auto.def_vmap
def _factor_auto_rule(axis_size, in_batched, Qt, S, R, A, B):
    args = _batch_first(axis_size, in_batched, [Qt, S, R, A, B])
    out = jax.vmap(lambda *a: _factor1(*a, _DOT))(*args)
    return out, jax.tree_util.tree_map(lambda _: True, out)


@jax.custom_batching.custom_vmap
def lq_solve_auto(fac, A, B, gx, gu, f):
    """:func:`jaxguide.qp.riccati._lq_solve`: "fused" products, "dot" under ``vmap``."""
    return _lq_solve1(fac, A, B, gx, gu, f, _FUSED)


@lq_solve_auto.def_vmap
def _lq_solve_auto_rule(axis_size, in_batched, fac, A, B, gx, gu, f):
    leaves, tree = jax.tree_util.tree_flatten((fac, A, B, gx, gu, f))
    args = jax.tree_util.tree_unflatten(tree, _batch_first(axis_size, in_batched, leaves))
    out = jax.vmap(lambda *a: _lq_solve1(*a, _DOT))(*args)
    return out, (True, True, True)
