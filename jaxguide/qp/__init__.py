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
and unbatched answers agree.  Under ``vmap`` the Riccati kernels switch, through
``jax.custom_batching.custom_vmap``, to batched matrix products or to batch-last loops
(:mod:`jaxguide.qp.batched`; the ``products`` setting), and ``batch_compact`` gathers the
unconverged members into smaller static buckets so that a few slow members do not set the batch's
cost.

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
from typing import Any

import jax
import jax.numpy as jnp
from jax import lax

from jaxguide.qp.adjoint import _at_solution, kkt_residual
from jaxguide.qp.ipm import (
    _Config,
    _escalate,
    _initial_iterate,
    _measures,
    _nonconvex,
    _residuals,
    _run_scan,
    _run_while,
    _WarmView,
    _with_hard_penalty,
)
from jaxguide.qp.problem import (
    _MASKS,
    LQProblem,
    QPSolution,
    _all_finite,
    _check_setting,
    _check_shapes,
    _full_precision,
    _objective,
    _safe_problem,
)
from jaxguide.status import Status

__all__ = ["LQProblem", "QPSolution", "solve", "kkt_residual"]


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
    batch_chunk: int | None = None,
    batch_compact: bool = False,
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
            multiply-sums that XLA fuses; the fastest single solve on CPU, ~1.5x at N = 40), "dot"
            (matrix products; faster than "fused" under ``vmap`` on CPU, where they become batched
            GEMMs), "auto" ("fused" for one instance, "dot" when vmapped, through
            ``jax.custom_batching.custom_vmap``) or "last" ("fused" for one instance; vmapped, the
            batch axis moved last and every product vectorized over it: :mod:`jaxguide.qp.batched`).
            Same results to rounding (but rounding decides some float32 outcomes: on 240 fuzz
            instances vmapped "auto" changed 10 float32 statuses of "fused", none in float64).
            ``adjoint="unrolled"`` runs "auto" and "last" as "fused".
        batch_chunk: None, or under ``vmap`` run the iterations over consecutive chunks of this many
            members (static), each chunk stopping when its own slowest member has converged (a
            ``while_loop`` under ``vmap`` otherwise runs the whole batch until its slowest member
            is done).  Each member runs the same iterations (rounding apart: a batched product's
            rounding may depend on the batch size).  No effect on one instance.
        batch_compact: under ``vmap``, run the whole batch until at most 1/8 of it is unconverged,
            then gather those members into a bucket of 1/8 the size (static) and go on there, down
            to buckets of 8 (static bool; overrides ``batch_chunk``).  Each member runs the same
            iterations (rounding apart, as for ``batch_chunk``: on 240 fuzz instances float64 agreed
            to 9e-13 with the same statuses and iteration counts; float32 to 9e-3 on a few
            ill-conditioned members, 3 iteration counts differing); the batch costs about the sum over the
            buckets of (bucket size x its iterations) instead of (batch size x the slowest
            member's iterations).  No effect on one instance.

    Returns:
        :class:`QPSolution`.  Test it with ``jaxguide.status.ok(sol.status)`` (SOLVED and no
        failure bit), never with SOLVED alone.

    Raises:
        ValueError: bad shapes or dtypes, nu = 0, or a concrete setting out of range (tol, tau,
        warm_floor, infeas_tol, soft_tol, max_iter, adjoint, products, batch_chunk).  Bad *data* (NaN/inf,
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
    if products not in ("auto", "fused", "dot", "last"):
        raise ValueError(f"products must be 'auto', 'fused', 'dot' or 'last', got {products!r}")
    if batch_chunk is not None and (not isinstance(batch_chunk, int) or batch_chunk < 1):
        raise ValueError(f"batch_chunk must be None or an integer >= 1, got {batch_chunk!r}")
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
    cfg = _Config(int(max_iter), float(tol), float(tau), products=products, chunk=batch_chunk,
                  compact=bool(batch_compact))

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
        # custom_vmap (the batch-last kernels, the chunked loop) has no reverse mode
        cfg = cfg._replace(products="fused" if products in ("auto", "last") else products, chunk=None, compact=False)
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
        | i32(_nonconvex(probs_ng, cfg.products), Status.NONCONVEX)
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
