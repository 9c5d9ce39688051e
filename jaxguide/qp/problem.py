"""The data and result types of the LQ-MPC QP, and the input checks of :func:`jaxguide.qp.solve`.

The problem itself is stated in the :mod:`jaxguide.qp` docstring.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any

import jax
import jax.numpy as jnp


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
