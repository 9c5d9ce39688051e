"""A fixed-iteration primal-dual interior-point method for tiny LPs (3 unknowns), in JAX.

Problem (one instance; ``vmap`` batches)::

    minimize    c^T x            x in R^n (n = 3 here)
    subject to  G x >= h         (m rows; masked rows are dropped)

Mehrotra predictor-corrector on the slack form G x - s = h, s >= 0, with dual z >= 0.  Each Newton
system reduces to the 3 x 3 normal matrix G^T diag(z / s) G, so one iteration costs O(m).
The loop has a fixed length (``lax.fori_loop``): a batch needs no freezing to agree with single
instances, and the function is jit- and vmap-friendly.  The caller guarantees a non-empty, bounded
feasible set (Bubble Bath always passes box bounds that contain a feasible point).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

__all__ = ["lp_ipm", "lp_active"]


def _max_step(v, dv):
    """Largest a in (0, 1] with v + a dv >= 0 (v > 0)."""
    ratio = jnp.where(dv < 0, -v / jnp.where(dv < 0, dv, -1.0), jnp.inf)
    return jnp.minimum(1.0, jnp.min(ratio))


def _solve3(M, b):
    """Closed-form symmetric 3x3 solve (adjugate) from the 6 entries M = (m00, m01, m02, m11, m12, m22)."""
    a, b_, c, d, e, f = M
    A00 = d * f - e * e
    A01 = c * e - b_ * f
    A02 = b_ * e - c * d
    A11 = a * f - c * c
    A12 = b_ * c - a * e
    A22 = a * d - b_ * b_
    det = a * A00 + b_ * A01 + c * A02
    return (
        (A00 * b[0] + A01 * b[1] + A02 * b[2]) / det,
        (A01 * b[0] + A11 * b[1] + A12 * b[2]) / det,
        (A02 * b[0] + A12 * b[1] + A22 * b[2]) / det,
    )


def lp_ipm(c, Gt, h, mask, iters: int = 14):
    """Solve min c^T x s.t. G x >= h (x in R^3) on the rows where ``mask`` holds.

    Args:
        c: f[3], cost.
        Gt: f[3, m], the constraint rows as columns (structure of arrays: every operation runs
            along m, which vectorizes under ``vmap``).
        h: f[m], right-hand sides.
        mask: bool[m], rows that exist (False rows are replaced by 0 >= -1, which never binds).
        iters: static iteration count (14 reaches ~1e-15 relative error on Bubble Bath's LPs of
            ~16 rows; checked against HiGHS in the tests).

    Returns:
        (x f[3], gap f[]) where gap = s^T z / m is the final complementarity (~0 at the optimum).
    """
    dtype = jnp.result_type(c, Gt, h)
    Gt = jnp.where(mask[None, :], Gt, 0.0).astype(dtype)
    h = jnp.where(mask, h, -1.0).astype(dtype)
    # scale rows to unit norm so slacks and duals are comparable across rows
    nrm = jnp.sqrt(Gt[0] ** 2 + Gt[1] ** 2 + Gt[2] ** 2)
    sc = jnp.where(nrm > 0, 1.0 / jnp.where(nrm > 0, nrm, 1.0), 1.0)
    g0, g1, g2 = Gt[0] * sc, Gt[1] * sc, Gt[2] * sc
    h = h * sc
    w = mask.astype(dtype)
    nm = jnp.maximum(jnp.sum(w), 1.0)
    m = h.shape[0]
    x = (jnp.zeros((), dtype),) * 3
    s = jnp.maximum(-h, 1.0)
    z = jnp.ones(m, dtype)

    def Gx(x):
        return g0 * x[0] + g1 * x[1] + g2 * x[2]

    def GTy(y):
        return (jnp.sum(g0 * y), jnp.sum(g1 * y), jnp.sum(g2 * y))

    def body(_, st):
        x0, x1, x2, s, z = st
        x = (x0, x1, x2)
        gz = GTy(z)
        rd = (c[0] - gz[0], c[1] - gz[1], c[2] - gz[2])
        rp = Gx(x) - s - h
        mu = jnp.sum(w * s * z) / nm
        d = z / s
        dg0, dg1, dg2 = d * g0, d * g1, d * g2
        tr = jnp.sum(dg0 * g0) + jnp.sum(dg1 * g1) + jnp.sum(dg2 * g2)
        reg = 1e-14 * tr
        M = (jnp.sum(dg0 * g0) + reg, jnp.sum(dg0 * g1), jnp.sum(dg0 * g2),
             jnp.sum(dg1 * g1) + reg, jnp.sum(dg1 * g2), jnp.sum(dg2 * g2) + reg)

        def direction(rc):
            # Z ds + S dz = rc, ds = G dx + rp, G^T dz = rd  ->  M dx = G^T (rc / s - d rp) - rd
            t = GTy(rc / s - d * rp)
            dx = _solve3(M, (t[0] - rd[0], t[1] - rd[1], t[2] - rd[2]))
            ds = Gx(dx) + rp
            dz = (rc - z * ds) / s
            return dx, ds, dz

        _, dsa, dza = direction(-s * z)
        ap, ad = _max_step(s, dsa), _max_step(z, dza)
        mu_aff = jnp.sum(w * (s + ap * dsa) * (z + ad * dza)) / nm
        sigma = jnp.clip((mu_aff / jnp.maximum(mu, 1e-300)) ** 3, 0.0, 1.0)
        dx, ds, dz = direction(-s * z - dsa * dza + sigma * mu)
        ap = 0.99 * _max_step(s, ds)
        ad = 0.99 * _max_step(z, dz)
        s_new = jnp.maximum(s + ap * ds, 1e-300)
        z_new = jnp.maximum(z + ad * dz, 1e-300)
        return x0 + ap * dx[0], x1 + ap * dx[1], x2 + ap * dx[2], s_new, z_new

    x0, x1, x2, s, z = jax.lax.fori_loop(0, iters, body, (*x, s, z))
    gap = jnp.sum(w * s * z) / nm
    return jnp.stack([x0, x1, x2]), gap


def lp_active(c, Wt, wmask, lo, hi, init: int = 4, rounds: int = 2, iters: int = 12, per_round: int = 3):
    """min c^T q s.t. Wt^T q >= 1 (columns where ``wmask``), lo <= q <= hi: an active-set LP.

    A 3-unknown LP has at most 3 binding rows.  The working set starts with the first ``init``
    valid rows (the caller orders rows nearest first) and each round adds the ``per_round`` most
    violated rows under the current optimum, then re-solves the restricted LP with :func:`lp_ipm`.  The
    restricted optimum is the full optimum as soon as it violates no row; ``converged`` says
    whether that held after the last (static) round.  Rows are columns of ``Wt`` f[3, K]
    (structure of arrays: the margin pass over K vectorizes).  The fixed-length interior point can
    stop short of the optimum, so its answer is then replaced by an exact vertex certified by the
    KKT conditions over every row (:func:`_polish`, :func:`_vertex_walk`), when one is found.
    Two rounds (three before) give the same polytopes on the 2,306 house-path poses (Q to 1e-15
    relative, f and status identical) and every one of 2,000 random LPs converged; each round is
    a 12-iteration interior point, ~13% of a Bubble Bath call.

    Returns:
        (q f[3], converged bool): converged iff min over valid rows of Wt^T q - 1 >= -1e-9.
    """
    K = Wt.shape[1]
    S = min(init, K)
    dtype = Wt.dtype
    eye = jnp.eye(3, dtype=dtype)
    Gb = jnp.concatenate([eye, -eye])
    hb = jnp.concatenate([lo, -hi]).astype(dtype)
    n_rows = S + rounds * per_round

    def margins(q):
        m = q[0] * Wt[0] + q[1] * Wt[1] + q[2] * Wt[2] - 1.0
        return jnp.where(wmask, m, jnp.inf)

    def solve(rows, rmask):
        G = jnp.concatenate([Wt[:, rows], Gb.T], axis=1)
        h = jnp.concatenate([jnp.ones(n_rows, dtype), hb])
        m = jnp.concatenate([rmask, jnp.ones(6, bool)])
        return lp_ipm(c, G, h, m, iters)[0]

    rows = jnp.zeros(n_rows, jnp.int32).at[:S].set(jnp.arange(S, dtype=jnp.int32))
    rmask = jnp.zeros(n_rows, bool).at[:S].set(wmask[:S])
    q = solve(rows, rmask)

    def one_round(carry, t):
        q, rows, rmask = carry
        m = margins(q)
        any_add = jnp.zeros((), bool)
        for k in range(per_round):
            j = jnp.argmin(m).astype(jnp.int32)
            add = m[j] < -1e-12
            rows = rows.at[S + t * per_round + k].set(j)
            rmask = rmask.at[S + t * per_round + k].set(add)
            any_add = any_add | add
            m = m.at[j].set(jnp.inf)
        q = jnp.where(any_add, solve(rows, rmask), q)
        return (q, rows, rmask), None

    (q, _, _), _ = jax.lax.scan(one_round, (q, rows, rmask), jnp.arange(rounds))
    q, polished, act, vertex = _polish(c, Wt, wmask, lo, hi, q)
    q = _vertex_walk(c, Wt, wmask, lo, hi, q, polished, act, vertex)
    converged = jnp.min(margins(q)) >= -1e-9
    return q, converged


_PIVOTS = 12  # simplex pivots of the vertex walk (static; 10 sufficed on 62 test poses, 6 did not)


def _inv3(A):
    """Inverse of a general 3x3 matrix in closed form (cross products of its rows; no LAPACK call in loops)."""
    a0, a1, a2 = A[0], A[1], A[2]
    cols = jnp.stack([jnp.cross(a1, a2), jnp.cross(a2, a0), jnp.cross(a0, a1)], axis=1)
    return cols / jnp.dot(a0, jnp.cross(a1, a2))


def _vertex_walk(c, Wt, wmask, lo, hi, q, polished, act, vertex=None, pivots: int | None = None):
    """Primal simplex over every row; its optimum replaces q if KKT-verified and better (or q infeasible).

    It starts at the polished vertex when :func:`_polish` certified one (then it stops at once),
    else at the polish's candidate vertex ``vertex`` (f[3] or NaN) when that is feasible though not
    optimal (a degenerate vertex or a near miss: a pivot or two from the optimum), and otherwise at
    the vertex q = hi, feasible whenever every valid row has Wt^T hi >= 1 (Bubble Bath's upper
    bounds are chosen so).  Under vmap the loop runs until its slowest member is optimal, so the
    near start saves the whole batch the ~10 pivots from hi.  Each pivot (Bland's rule: the
    lowest-indexed negative multiplier leaves the active set, the lowest blocking row enters) keeps
    two active rows and moves along the edge that frees the third until a row blocks.  A
    ``while_loop`` of at most ``pivots`` steps (under vmap: until every member is optimal).  q is
    kept whenever the walk cannot certify a vertex.
    """
    pivots = _PIVOTS if pivots is None else pivots
    dtype = Wt.dtype
    eye = jnp.eye(3, dtype=dtype)
    G = jnp.concatenate([Wt, eye, -eye], axis=1)  # [3, M], rows G^T q >= h
    h = jnp.concatenate([jnp.ones(Wt.shape[1], dtype), lo.astype(dtype), -hi.astype(dtype)])
    m = jnp.concatenate([wmask, jnp.ones(6, bool)])
    M = G.shape[1]
    K = Wt.shape[1]
    tol = 1e-12
    cs = jnp.max(jnp.abs(c)) + 1e-300
    c = c.astype(dtype)
    B_hi = jnp.array([K + 3, K + 4, K + 5], jnp.int32)  # the upper bounds: q = hi
    hi_ok = jnp.all(jnp.where(m, hi.astype(dtype) @ G - h >= -tol * (1.0 + jnp.abs(h)), True))
    vertex = jnp.full(3, jnp.nan, dtype) if vertex is None else jnp.asarray(vertex, dtype)
    polished = jnp.asarray(polished, bool)
    near = ~polished & jnp.all(jnp.isfinite(vertex))
    B0 = jnp.where(polished | near, act, B_hi)
    v0 = jnp.where(polished, q, jnp.where(near, vertex, hi.astype(dtype)))
    start_ok = polished | near | hi_ok

    def step(st):
        k, B, v, done = st
        Ai = _inv3(G[:, B].T)  # rows of A: the active constraints
        z = Ai.T @ c  # multipliers: A^T z = c
        neg = z < -tol * cs
        opt = ~jnp.any(neg)
        j = jnp.argmax(neg)
        d = Ai[:, j]  # A d = e_j: row j's slack grows, the other two stay active
        gd = d @ G
        sl = jnp.maximum(v @ G - h, 0.0)
        inB = jnp.zeros(M, bool).at[B].set(True)
        block = m & ~inB & (gd < -tol * (1.0 + jnp.max(jnp.abs(d))))
        t = jnp.where(block, sl / jnp.where(block, -gd, 1.0), jnp.inf)
        tmin = jnp.min(t)
        i = jnp.argmax(t <= tmin)
        stop = done | opt | ~jnp.isfinite(tmin)
        v_new = jnp.where(stop, v, v + tmin * d)
        B_new = jnp.where(stop, B, B.at[j].set(i.astype(jnp.int32)))
        return k + 1, B_new, v_new, done | opt | ~jnp.isfinite(tmin)

    _, B, v, _ = jax.lax.while_loop(lambda st: (st[0] <= pivots) & ~st[3], step,
                                    (jnp.int32(0), B0, v0, ~start_ok))
    z = _inv3(G[:, B].T).T @ c
    feasible = jnp.all(jnp.where(m, v @ G - h >= -1e-9 * (1.0 + jnp.abs(h)), True))
    certified = start_ok & jnp.all(z >= -tol * cs) & feasible & jnp.all(jnp.isfinite(v))
    q_feasible = jnp.all(jnp.where(m, q @ G - h >= -1e-9 * (1.0 + jnp.abs(h)), True))
    better = (c @ v < c @ q - 1e-12 * jnp.abs(c @ q)) | ~q_feasible
    return jnp.where(certified & better, v, q)


def _smallest3(x):
    """Indices int32[3] of the 3 smallest entries of x f[M] (M >= 3), ties to the lower index.

    The order and tie rule of a stable ``argsort(x)[:3]``, which is ``lax.top_k(-x, 3)``'s on every input
    without NaN once -0.0 and +0.0 are merged (top_k ranks by total order, -0.0 above +0.0), as three
    masked min passes: XLA's CPU TopK costs ~30x more at M ~ 500 (it dominated Bubble Bath).
    """
    ar = jnp.arange(x.shape[0], dtype=jnp.int32)
    chosen = jnp.zeros(x.shape, bool)
    out = []
    for _ in range(3):
        y = jnp.where(chosen, jnp.inf, x)
        j = jnp.argmax(~chosen & (y == jnp.min(y))).astype(jnp.int32)  # first unchosen minimum
        out.append(j)
        chosen = chosen | (ar == j)
    return jnp.stack(out)


def _polish(c, Wt, wmask, lo, hi, q):
    """The exact vertex behind an approximate optimum q, when the KKT conditions confirm it.

    The fixed-length interior point can stop short of the optimum (at 12 iterations about 2 in 1000
    random LPs were off by more than 1e-7 relative, one child ellipsoid by a factor 100 on two axes)
    while every row holds.  A non-degenerate optimum of a 3-unknown LP is a vertex: the 3 rows
    (of Wt^T q >= 1 and the bounds) with the smallest scaled slack at q are taken as the active set,
    the vertex q* solves them exactly and its multipliers z solve A^T z = c.  q* replaces q only if
    it is feasible for every row and z >= 0 (then it is optimal); otherwise q is kept.

    Returns:
        (q, ok, act int32[3], vertex f[3]): vertex = q* when it is feasible (optimal or not), else NaN.
    """
    dtype = Wt.dtype
    eye = jnp.eye(3, dtype=dtype)
    G = jnp.concatenate([Wt, eye, -eye], axis=1)  # [3, K + 6], rows G^T q >= h
    h = jnp.concatenate([jnp.ones(Wt.shape[1], dtype), lo.astype(dtype), -hi.astype(dtype)])
    m = jnp.concatenate([wmask, jnp.ones(6, bool)])
    nrm = jnp.sqrt(jnp.sum(G * G, axis=0))
    nrm = jnp.where(nrm > 0, nrm, 1.0)
    slack = jnp.where(m, (q @ G - h) / nrm, jnp.inf)
    act = _smallest3(slack)
    Ai = _inv3(G[:, act].T)  # the active rows' matrix A [3, 3], inverted in closed form
    qs = Ai @ h[act]
    z = Ai.T @ c.astype(dtype)
    scale = jnp.max(jnp.abs(c)) + 1e-300
    feasible = jnp.all(jnp.where(m, (qs @ G - h) / nrm >= -1e-12 * (1.0 + jnp.max(jnp.abs(qs))), True))
    ok = jnp.all(jnp.isfinite(qs)) & jnp.all(jnp.isfinite(z)) & jnp.all(z >= -1e-12 * scale) & feasible
    ok = ok & (c @ qs <= c @ q + 1e-12 * jnp.abs(c @ q))  # never worse than the interior point's answer
    vertex = jnp.where(feasible & jnp.all(jnp.isfinite(qs)), qs, jnp.nan)  # a feasible start for the walk
    return jnp.where(ok, qs, q), ok, act.astype(jnp.int32), vertex
