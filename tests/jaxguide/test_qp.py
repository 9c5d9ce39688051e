"""Tests of ``jaxguide.qp`` against proxsuite on an independently assembled dense QP.

Instances: the 14-state output-feedback-linearized quadcopter (three 4th-order chains for x, y, z
and a 2nd-order chain for psi, Hurwitz pole placement, zero-order hold at dT = 0.05 s via
``scipy.linalg.expm``), random polytope planes on the position around the start, yaw rows, box
rows on r'' (tilt-like), stage-0 rows partly masked, and soft terminal position/acceleration
conditions written as pairs of inequalities.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import proxsuite
import pytest
import scipy.linalg as sla

from jaxguide import qp
from jaxguide.status import Status, describe, ok

N, M, MT, NX, NU = 10, 12, 12, 14, 4


def system(dt=0.05, pole=2.0):
    """ZOH discretization (A, B) of the 14-state chain-of-integrators model with pole placement."""
    Ac = np.zeros((NX, NX))
    Bc = np.zeros((NX, NU))
    k4 = np.array([pole**4, 4 * pole**3, 6 * pole**2, 4 * pole])  # (s + pole)^4
    for a in range(3):
        idx = [a, 3 + a, 6 + a, 9 + a]
        for i in range(3):
            Ac[idx[i], idx[i + 1]] = 1.0
        Ac[idx[3], idx] = -k4
        Bc[idx[3], a] = 1.0
    Ac[12, 13] = 1.0
    Ac[13, 12:14] = -np.array([pole**2, 2 * pole])
    Bc[13, 3] = 1.0
    Mx = np.zeros((NX + NU, NX + NU))
    Mx[:NX, :NX] = Ac
    Mx[:NX, NX:] = Bc
    E = sla.expm(Mx * dt)
    return E[:NX, :NX], E[:NX, NX:]


def instance(rng, n_planes=6, offset=(0.4, 1.0), infeasible=False, cross=False):
    """A random LQ-MPC instance as a dict of NumPy arrays (LQProblem fields)."""
    Ad, Bd = system()
    A = np.repeat(Ad[None], N, 0)
    B = np.repeat(Bd[None], N, 0)
    c = 1e-3 * rng.standard_normal((N, NX))
    qd = np.zeros(NX)
    qd[:3] = rng.uniform(0.5, 2, 3)
    qd[12] = rng.uniform(0.1, 1)
    qd[6:9] = 0.01
    Q = np.repeat(np.diag(qd)[None], N + 1, 0)
    Q[-1] *= 2
    S = 1e-3 * rng.standard_normal((N, NX, NU)) if cross else np.zeros((N, NX, NU))
    R = np.repeat(np.diag(rng.uniform(0.01, 0.1, NU))[None], N, 0)
    x0 = np.zeros(NX)
    x0[:3] = rng.uniform(-0.2, 0.2, 3)
    x0[3:6] = rng.uniform(-0.5, 0.5, 3)
    x0[12] = rng.uniform(-0.3, 0.3)
    xref = np.zeros(NX)
    xref[:3] = rng.uniform(-1.5, 1.5, 3)
    xref[12] = rng.uniform(-1, 1)
    q = -(Q @ xref)
    r = 0.01 * rng.standard_normal((N, NU))
    C = np.zeros((N + 1, M, NX))
    d = np.zeros((N + 1, M))
    mask = np.zeros((N + 1, M), bool)
    nrm = rng.standard_normal((n_planes, 3))
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    off = rng.uniform(*offset, n_planes)
    C[:, :n_planes, :3] = nrm
    d[:, :n_planes] = nrm @ x0[:3] + off
    k = n_planes
    C[:, k, 12], C[:, k + 1, 12] = 1, -1  # yaw bounds
    d[:, k : k + 2] = 0.6
    k += 2
    for i in range(2):  # box on r'' x, y (tilt-like)
        C[:, k + 2 * i, 6 + i], C[:, k + 2 * i + 1, 6 + i] = 1, -1
    d[:, k : k + 4] = 2.0
    k += 4
    mask[:, :k] = True
    mask[0, :] = rng.random(M) < 0.5
    w = np.full((N + 1, M), 1e4)
    hard = np.ones((N + 1, M), bool)
    CT = np.zeros((MT, NX))
    dT = np.zeros(MT)
    rhat = x0[:3] + rng.uniform(-0.5, 0.5, 3)
    for i in range(3):  # soft terminal r = rhat, r'' = 0 as pairs of inequalities
        CT[2 * i, i], CT[2 * i + 1, i] = 1, -1
        dT[2 * i], dT[2 * i + 1] = rhat[i], -rhat[i]
        CT[6 + 2 * i, 6 + i], CT[7 + 2 * i, 6 + i] = 1, -1
    maskT = np.ones(MT, bool)
    wT = np.full(MT, 1e3)
    hardT = np.zeros(MT, bool)
    if infeasible:  # a hard plane the fixed start violates (stages 0 and 1)
        C[:2, 0, :3] = nrm[0]
        d[:2, 0] = nrm[0] @ x0[:3] - 0.3
        mask[:2, 0] = True
    return dict(A=A, B=B, c=c, Q=Q, S=S, R=R, q=q, r=r, x0=x0, C=C, d=d, w=w, row_mask=mask,
                CT=CT, dT=dT, wT=wT, maskT=maskT, hard=hard, hardT=hardT)  # fmt: skip


def to_problem(p, dtype=jnp.float64):
    return qp.LQProblem(**{k: jnp.asarray(v, None if v.dtype == bool else dtype) for k, v in p.items()})


def stack(ps, dtype=jnp.float64):
    return to_problem({k: np.stack([p[k] for p in ps]) for k in ps[0]}, dtype)


def dense_qp(p):
    """The same QP assembled densely over z = [x_0..x_N, u_0..u_{N-1}, t (unmasked rows), tT]."""
    nX, nU = (N + 1) * NX, N * NU
    rows = [(j, i) for j in range(N + 1) for i in range(M) if p["row_mask"][j, i]]
    rowsT = [i for i in range(MT) if p["maskT"][i]]
    nt, ntT = len(rows), len(rowsT)
    n = nX + nU + nt + ntT
    H, g = np.zeros((n, n)), np.zeros(n)
    xs = lambda j: slice(j * NX, (j + 1) * NX)
    us = lambda j: slice(nX + j * NU, nX + (j + 1) * NU)
    for j in range(N + 1):
        H[xs(j), xs(j)] += p["Q"][j]
        g[xs(j)] += p["q"][j]
    for j in range(N):
        H[xs(j), us(j)] += p["S"][j]
        H[us(j), xs(j)] += p["S"][j].T
        H[us(j), us(j)] += p["R"][j]
        g[us(j)] += p["r"][j]
    g[nX + nU : nX + nU + nt] = [p["w"][j, i] for j, i in rows]
    g[nX + nU + nt :] = [p["wT"][i] for i in rowsT]
    Aeq, beq = np.zeros(((N + 1) * NX, n)), np.zeros((N + 1) * NX)
    Aeq[:NX, xs(0)] = np.eye(NX)
    beq[:NX] = p["x0"]
    for j in range(N):
        e = slice((j + 1) * NX, (j + 2) * NX)
        Aeq[e, xs(j + 1)] = np.eye(NX)
        Aeq[e, xs(j)] = -p["A"][j]
        Aeq[e, us(j)] = -p["B"][j]
        beq[e] = p["c"][j]
    nin = 2 * (nt + ntT)
    Cin, lo, up = np.zeros((nin, n)), np.full(nin, -1e20), np.zeros(nin)
    for k, (j, i) in enumerate(rows):
        Cin[k, xs(j)] = p["C"][j, i]
        Cin[k, nX + nU + k] = -1.0
        up[k] = p["d"][j, i]
    for k, i in enumerate(rowsT):
        Cin[nt + k, xs(N)] = p["CT"][i]
        Cin[nt + k, nX + nU + nt + k] = -1.0
        up[nt + k] = p["dT"][i]
    for k in range(nt + ntT):  # -t <= 0
        Cin[nt + ntT + k, nX + nU + k] = -1.0
    return dict(H=H, g=g, A=Aeq, b=beq, C=Cin, l=lo, u=up, n=n, nz=nX + nU)


def proxsuite_solve(D):
    """proxsuite dense QP with the project's reference settings; asserts success."""
    solver = proxsuite.proxqp.dense.QP(D["n"], D["A"].shape[0], D["C"].shape[0])
    s = solver.settings
    s.eps_abs, s.eps_rel = 1e-10, 0.0
    s.check_duality_gap, s.eps_duality_gap_abs = True, 1e-10
    s.eps_primal_inf = s.eps_dual_inf = 1e-12
    s.max_iter = 100_000
    solver.init(D["H"], D["g"], D["A"], D["b"], D["C"], D["l"], D["u"])
    solver.solve()
    assert solver.results.info.status == proxsuite.proxqp.PROXQP_SOLVED
    zr = solver.results.x.copy()
    return zr, 0.5 * zr @ D["H"] @ zr + D["g"] @ zr


def primal(sol, i=None):
    get = (lambda a: np.asarray(a)) if i is None else (lambda a: np.asarray(a[i]))
    return np.concatenate([get(sol.x).ravel(), get(sol.u).ravel()])


def violation(p, sol, i):
    """Max violation of dynamics, x_0 = x0, C x - t <= d and t >= 0 by member i (NumPy)."""
    x, u, t, tT = (np.asarray(a[i]) for a in (sol.x, sol.u, sol.t, sol.tT))
    dyn = np.einsum("jab,jb->ja", p["A"], x[:-1]) + np.einsum("jab,jb->ja", p["B"], u) + p["c"] - x[1:]
    ineq = np.where(p["row_mask"], np.einsum("jmi,ji->jm", p["C"], x) - t - p["d"], -np.inf)
    ineqT = np.where(p["maskT"], p["CT"] @ x[-1] - tT - p["dT"], -np.inf)
    return max(np.abs(dyn).max(), np.abs(x[0] - p["x0"]).max(), ineq.max(), ineqT.max(), -t.min(), -tT.min())


TRACES = {"n": 0}


def _solve1(p, w=None, valid=True):
    TRACES["n"] += 1  # runs at trace time only
    return qp.solve(p, warm=w, warm_valid=valid)


@pytest.fixture(scope="session")
def solve1():
    return jax.jit(_solve1)


@pytest.fixture(scope="session")
def solveb():
    return jax.jit(jax.vmap(lambda p: qp.solve(p)))


@pytest.fixture(scope="session")
def batch():
    rng = np.random.default_rng(42)
    return [instance(rng, cross=bool(k % 2)) for k in range(50)]


@pytest.fixture(scope="session")
def batch_sol(batch, solveb):
    return solveb(stack(batch))


def check_vs_proxsuite(ps, sol):
    worst = worst_J = worst_v = 0.0
    for i, p in enumerate(ps):
        D = dense_qp(p)
        zr, Jr = proxsuite_solve(D)
        zj = primal(sol, i)
        worst = max(worst, np.abs(zj - zr[: D["nz"]]).max() / max(1.0, np.abs(zr[: D["nz"]]).max()))
        worst_J = max(worst_J, abs(float(sol.objective[i]) - Jr) / max(1.0, abs(Jr)))
        worst_v = max(worst_v, violation(p, sol, i))
        assert Status.SOLVED in Status(int(sol.status[i])), Status(int(sol.status[i]))
    print(f"\nvs proxsuite on {len(ps)}: primal {worst:.2e}, objective {worst_J:.2e}, violation {worst_v:.2e}")
    assert worst <= 1e-6
    assert worst_J <= 1e-8
    assert worst_v <= 1e-8


def test_vs_proxsuite(batch, batch_sol):
    check_vs_proxsuite(batch, batch_sol)
    assert not np.any(np.asarray(batch_sol.status) & int(Status.PRIMAL_INFEASIBLE))
    # the soft terminal conditions are in use (cost pulls elsewhere): softened is reported
    assert np.any(np.asarray(batch_sol.status) & int(Status.TERMINAL_SOFTENED))
    its = np.asarray(batch_sol.iterations)
    print(f"iterations: median {np.median(its)}, max {its.max()}")


@pytest.mark.slow
def test_vs_proxsuite_many(solveb):
    rng = np.random.default_rng(7)
    for _ in range(4):
        ps = [instance(rng, cross=True, offset=(0.1, 1.0)) for _ in range(50)]
        check_vs_proxsuite(ps, solveb(stack(ps)))


def test_float32(batch, batch_sol):
    sol32 = jax.jit(jax.vmap(lambda p: qp.solve(p)))(stack(batch, jnp.float32))
    assert sol32.x.dtype == jnp.float32
    assert np.all(np.isfinite(np.asarray(sol32.x))) and np.all(np.isfinite(np.asarray(sol32.u)))
    err = max(
        np.abs(primal(sol32, i) - primal(batch_sol, i)).max() / max(1.0, np.abs(primal(batch_sol, i)).max())
        for i in range(len(batch))
    )
    its = np.asarray(sol32.iterations)
    print(f"\nfloat32 primal error vs float64: {err:.2e}; iterations median {np.median(its)}, max {its.max()}")
    assert err <= 1e-2


def test_vmap_equals_loop(batch, batch_sol, solve1):
    # issue 19: the bound is x, u to 1e-8 relative (was 1e-10 absolute), the acceptance bound of the
    # batched kernels (products="auto"/"last" run other products under vmap than the single solve)
    _check_batched_equals_single(batch, solve1, batch_sol, every=7)


def test_products_dot_equals_fused(batch, batch_sol):
    """The two product forms of the Riccati recursions (a speed choice) give the same solutions."""
    dot = jax.jit(lambda p: qp.solve(p, products="dot"))
    for i in range(0, len(batch), 12):
        s = dot(to_problem(batch[i]))
        assert np.abs(primal(s) - primal(batch_sol, i)).max() <= 1e-9 * max(1.0, np.abs(primal(s)).max())
        assert int(s.status) == int(batch_sol.status[i])


def test_no_recompile(batch, solve1):
    solve1(to_problem(batch[0]))
    n = TRACES["n"]
    s = solve1(to_problem(batch[1]))
    solve1(to_problem(batch[2])).x.block_until_ready()
    assert TRACES["n"] == n
    assert Status.SOLVED in Status(int(s.status))


def test_infeasible(solve1):
    p = instance(np.random.default_rng(3), infeasible=True)
    s = solve1(to_problem(p))
    assert Status.PRIMAL_INFEASIBLE in Status(int(s.status))
    leaves = jax.tree_util.tree_leaves(s)
    assert all(np.all(np.isfinite(np.asarray(a))) for a in leaves)
    # the hard row's slack carries exactly the start's violation (0.3) at stage 0
    assert abs(float(s.t[0, 0]) - 0.3) <= 1e-8


def test_nonfinite_input(batch, solve1):
    p = dict(batch[0])
    p["q"] = p["q"].copy()
    p["q"][3, 1] = np.nan
    s = solve1(to_problem(p))
    assert Status.NONFINITE_INPUT in Status(int(s.status))
    assert Status.SOLVED not in Status(int(s.status))
    for a in (s.x, s.u, s.t, s.z, s.y, s.objective):
        assert np.all(np.asarray(a) == 0.0)


def test_warm_start(batch, solve1):
    p = batch[3]
    s0 = solve1(to_problem(p))
    p1 = dict(p)
    p1["x0"] = p["x0"] + 0.02
    cold = solve1(to_problem(p1))
    warm = solve1(to_problem(p1), s0)
    print(f"\ncold {int(cold.iterations)} iterations, warm {int(warm.iterations)}")
    assert int(warm.iterations) < int(cold.iterations)
    assert np.abs(primal(warm) - primal(cold)).max() <= 1e-7


def test_warm_valid_false_is_the_cold_start(batch, solve1):
    """warm_valid (traced, one compiled program): False ignores the warm start (bit-identical to the cold
    solve, no WARM_START_REJECTED: the MPC's first step), True uses it (the warm solve)."""
    p = batch[3]
    s0 = solve1(to_problem(p))
    p1 = dict(p, x0=p["x0"] + 0.02)
    cold, warm = solve1(to_problem(p1)), solve1(to_problem(p1), s0)
    off, on = (solve1(to_problem(p1), s0, jnp.asarray(v)) for v in (False, True))
    for a, b in ((off, cold), (on, warm)):
        for name in ("x", "u", "y", "z", "t", "status", "iterations"):
            np.testing.assert_array_equal(np.asarray(getattr(a, name)), np.asarray(getattr(b, name)), err_msg=name)
    assert not int(off.status) & int(Status.WARM_START_REJECTED) and ok(int(off.status))
    assert int(on.iterations) < int(off.iterations)


def test_bad_input_raises(batch):
    prob = to_problem(batch[0])
    with pytest.raises(ValueError, match="adjoint"):
        qp.solve(prob, adjoint="forward")
    with pytest.raises(ValueError, match="LQProblem.d must have shape"):
        qp.solve(dataclasses.replace(prob, d=prob.d[:-1]))
    with pytest.raises(ValueError, match="max_iter"):
        qp.solve(prob, max_iter=0)
    with pytest.raises(ValueError, match="products"):
        qp.solve(prob, products="blas")


# ------------------------------------------------------------------------------------------
# gradients


@pytest.fixture(scope="session")
def solve13():
    # tight enough that finite differences at h = 1e-5 are not dominated by the solver's noise
    return jax.jit(lambda pr: qp.solve(pr, tol=1e-13, max_iter=100))


W_X = np.random.default_rng(5).standard_normal((N + 1, NX))
W_U = np.random.default_rng(6).standard_normal((N, NU))


def loss_of(sol):
    """The scalar loss of x and u used for the gradient tests."""
    return jnp.sum(W_X * sol.x) + jnp.sum(W_U * sol.u)


def loss_fn(adjoint="implicit", tol=1e-12, max_iter=50):
    return lambda prob: loss_of(qp.solve(prob, adjoint=adjoint, tol=tol, max_iter=max_iter))


@pytest.fixture(scope="session")
def grad_case(solve13):
    """An instance with active hard polytope planes (tight offsets, reference outside)."""
    rng = np.random.default_rng(11)
    for _ in range(20):
        p = instance(rng, offset=(0.05, 0.3), cross=True)
        p["maskT"][6:] = False  # keep the KKT system regular (no opposite active pairs)
        prob = to_problem(p)
        s = solve13(prob)
        z, t = np.asarray(s.z), np.asarray(s.t)
        sl = p["d"] + t - np.einsum("jmi,ji->jm", p["C"], np.asarray(s.x))
        act = np.argwhere(p["row_mask"] & (z > 1e-2 * p["w"]) & (z < 0.99 * p["w"]) & (sl < 1e-9))
        act = act[act[:, 0] > 0]
        if len(act):
            return prob, tuple(int(a) for a in act[0])
    raise AssertionError("no instance with an active row")


@pytest.fixture(scope="session")
def grad_implicit():
    return jax.jit(jax.grad(loss_fn(), allow_int=True))


def _fd(solve13, prob, name, idx):
    a = getattr(prob, name)
    h = 1e-5 * max(1.0, abs(float(a[idx])))
    lp = loss_of(solve13(dataclasses.replace(prob, **{name: a.at[idx].add(h)})))
    lm = loss_of(solve13(dataclasses.replace(prob, **{name: a.at[idx].add(-h)})))
    return float(lp - lm) / (2 * h)


def test_implicit_gradient_vs_fd(grad_case, grad_implicit, solve13):
    prob, act = grad_case
    g = grad_implicit(prob)
    checks = [("q", (4, 0)), ("q", (7, 12)), ("r", (2, 1)), ("r", (6, 3)), ("Q", (3, 1, 1)), ("Q", (N, 0, 0)),
              ("x0", (0,)), ("x0", (5,)), ("d", act), ("C", (*act, 1)), ("R", (4, 2, 2)), ("S", (3, 2, 1)),
              ("A", (2, 3, 5)), ("B", (5, 9, 0)), ("c", (2, 3)), ("dT", (1,)), ("CT", (0, 0))]  # fmt: skip
    worst, bad = 0.0, []
    for name, idx in checks:
        gf = _fd(solve13, prob, name, idx)
        gi = float(getattr(g, name)[idx])
        worst = max(worst, abs(gi - gf) / (1e-4 * abs(gf) + 1e-6))
        if abs(gi - gf) > 1e-4 * abs(gf) + 1e-6:
            bad.append((name, idx, gi, gf))
    print(f"\nimplicit vs FD: worst |g - g_fd| / (1e-4 |g_fd| + 1e-6) = {worst:.2e}")
    assert not bad, bad
    assert abs(float(g.d[act])) > 1e-3  # the active row's offset matters


@pytest.mark.slow  # reverse mode through 16 unrolled iterations: ~30 s of compile on the 2-core CPU
def test_implicit_vs_unrolled(grad_case, grad_implicit):
    prob, _ = grad_case
    gi = grad_implicit(prob)
    gu = jax.jit(jax.grad(loss_fn("unrolled", max_iter=16), allow_int=True))(prob)
    worst = 0.0
    for name in ("q", "r", "Q", "R", "S", "x0", "d", "C", "A", "B", "c", "dT", "CT"):
        a, b = np.asarray(getattr(gi, name)), np.asarray(getattr(gu, name))
        err = np.abs(a - b).max() / max(1e-2, np.abs(b).max())
        worst = max(worst, err)
        assert err <= 1e-5, (name, err)
    print(f"\nimplicit vs unrolled: worst relative {worst:.2e}")


@pytest.mark.slow
def test_grad_under_vmap(grad_case, grad_implicit):
    prob, _ = grad_case
    probs = jax.tree_util.tree_map(lambda a: jnp.stack([a, a]), prob)
    probs = dataclasses.replace(probs, Q=probs.Q.at[1].multiply(1.1))  # d sol / d q depends on Q
    gb = jax.jit(jax.vmap(grad_implicit))(probs)
    g1 = grad_implicit(prob)
    for name in ("q", "x0", "d", "Q", "A"):
        np.testing.assert_allclose(
            np.asarray(getattr(gb, name)[0]), np.asarray(getattr(g1, name)), atol=1e-8, rtol=1e-5
        )
    assert np.abs(np.asarray(gb.q[1] - gb.q[0])).max() > 1e-6  # members differ


# ------------------------------------------------------------------------------------------
# issue 14 regressions (each failed before its fix)


def _dense_solve_hard(p):
    """proxsuite on the dense QP with every hard row's slack fixed at 0 (t <= 0 added)."""
    D = dense_qp(p)
    rows = [(j, i) for j in range(N + 1) for i in range(M) if p["row_mask"][j, i]]
    rowsT = [i for i in range(MT) if p["maskT"][i]]
    hard = [bool(p["hard"][j, i]) for j, i in rows] + [bool(p["hardT"][i]) for i in rowsT]
    extra = np.zeros((sum(hard), D["n"]))
    for k, kk in enumerate(np.flatnonzero(hard)):
        extra[k, D["nz"] + kk] = 1.0
    D = dict(D, C=np.vstack([D["C"], extra]), l=np.concatenate([D["l"], np.full(len(extra), -1e20)]),
             u=np.concatenate([D["u"], np.zeros(len(extra))]))  # fmt: skip
    return proxsuite_solve(D)


def test_asymmetric_hessian_is_symmetrized(batch, solve1):
    """Q and R are used through (M + M')/2: an added skew part changes nothing (it moved the answer)."""
    p = dict(batch[5])
    rng = np.random.default_rng(1)
    K, L = rng.standard_normal((N + 1, NX, NX)), rng.standard_normal((N, NU, NU))
    pa = dict(p, Q=p["Q"] + (K - K.transpose(0, 2, 1)), R=p["R"] + 0.05 * (L - L.transpose(0, 2, 1)))
    s, sa = solve1(to_problem(p)), solve1(to_problem(pa))
    assert ok(int(sa.status))
    assert np.abs(primal(sa) - primal(s)).max() <= 1e-8 * max(1.0, np.abs(primal(s)).max())
    assert abs(float(sa.objective) - float(s.objective)) <= 1e-8 * max(1.0, abs(float(s.objective)))


def test_nonconvex_flagged(batch, solve1):
    """An indefinite reduced Hessian sets NONCONVEX (it was reported SOLVED)."""
    p = dict(batch[2])
    p["Q"] = p["Q"] - 50.0 * np.eye(NX)[None]
    s = solve1(to_problem(p))
    assert Status.NONCONVEX in Status(int(s.status)) and not ok(int(s.status))
    # an indefinite Q whose reduced Hessian stays PD (R large) is convex: not flagged
    p2 = dict(batch[2], Q=batch[2]["Q"] - 1e-3 * np.eye(NX)[None], R=batch[2]["R"] + 10.0 * np.eye(NU)[None])
    s2 = solve1(to_problem(p2))
    assert not Status.NONCONVEX & Status(int(s2.status)), describe(int(s2.status))


def test_nonpositive_penalty_invalid(batch, solve1):
    """w <= 0 on an unmasked row is INVALID_INPUT (it ran to MAX_ITERATIONS)."""
    p = dict(batch[1])
    p["w"] = p["w"].copy()
    j, i = np.argwhere(p["row_mask"])[3]
    p["w"][j, i] = 0.0
    s = solve1(to_problem(p))
    assert Status.INVALID_INPUT in Status(int(s.status)) and not ok(int(s.status))
    assert np.all(np.asarray(s.x) == 0)


def test_all_rows_masked_unconstrained_lq(batch, solve1):
    """No unmasked row: the unconstrained LQ is solved (sigma = 0/0 was NaN: one iteration, unsolved)."""
    p = dict(batch[4], row_mask=np.zeros((N + 1, M), bool), maskT=np.zeros(MT, bool))
    s = solve1(to_problem(p))
    assert ok(int(s.status)), describe(int(s.status))
    D = dense_qp(p)  # no rows: the KKT system of the equality-constrained QP
    nz, ne = D["nz"], D["A"].shape[0]
    K = np.block([[D["H"][:nz, :nz], D["A"][:, :nz].T], [D["A"][:, :nz], np.zeros((ne, ne))]])
    zr = np.linalg.solve(K, np.concatenate([-D["g"][:nz], D["b"]]))[:nz]
    assert np.abs(primal(s) - zr).max() <= 1e-8 * max(1.0, np.abs(zr).max())


def test_max_iterations_is_not_infeasible(batch):
    """Unconverged slacks at MAX_ITERATIONS do not set PRIMAL_INFEASIBLE (35 of 35 did at max_iter = 1)."""
    s = jax.jit(jax.vmap(lambda p: qp.solve(p, max_iter=1)))(stack(batch[:10]))
    st = np.asarray(s.status)
    assert np.all(st & int(Status.MAX_ITERATIONS))
    assert not np.any(st & int(Status.PRIMAL_INFEASIBLE))


def test_penalty_saturated_resolved(solve1):
    """Multipliers above w: re-solved with w raised, PENALTY_SATURATED and the hard-constrained answer
    (it reported PRIMAL_INFEASIBLE on a feasible problem)."""
    # tight planes (active multipliers); w set to a tenth of the largest (escalations: x100, x1e4)
    rng = np.random.default_rng(11)
    for _ in range(10):
        p = instance(rng, offset=(0.05, 0.3), cross=True)
        zmax = float(np.asarray(solve1(to_problem(p)).z).max())
        if zmax > 1e-2:
            break
    assert zmax > 1e-2
    p = dict(p, w=np.full_like(p["w"], 0.1 * zmax))
    s = solve1(to_problem(p))
    st = int(s.status)
    assert ok(st) and Status.PENALTY_SATURATED in Status(st), describe(st)
    zr, _ = _dense_solve_hard(p)
    D = dense_qp(p)
    assert np.abs(primal(s) - zr[: D["nz"]]).max() <= 1e-6 * max(1.0, np.abs(zr[: D["nz"]]).max())
    # no raise helps a truly infeasible instance: PRIMAL_INFEASIBLE, the posed w's solution kept
    pi = instance(np.random.default_rng(3), infeasible=True)
    si = solve1(to_problem(pi))
    assert Status.PRIMAL_INFEASIBLE in Status(int(si.status)) and not ok(int(si.status))
    assert Status.PENALTY_SATURATED not in Status(int(si.status))


def test_objective_excludes_hard_penalty(solve1):
    """objective = quadratic + linear + soft w t; the hard rows' w t is hard_penalty (it was included)."""
    p = instance(np.random.default_rng(3), infeasible=True)
    s = solve1(to_problem(p))
    t, tT = np.asarray(s.t), np.asarray(s.tT)
    hard_pen = np.sum(p["w"] * t * p["hard"]) + np.sum(p["wT"] * tT * p["hardT"])
    soft_pen = np.sum(p["w"] * t * ~p["hard"]) + np.sum(p["wT"] * tT * ~p["hardT"])
    D = dense_qp(p)
    zc = primal(s)
    J0 = 0.5 * zc @ D["H"][: D["nz"], : D["nz"]] @ zc + D["g"][: D["nz"]] @ zc
    assert hard_pen > 1.0  # the violated hard row (slack 0.3, w 1e4) carries a large term
    assert abs(float(s.hard_penalty) - hard_pen) <= 1e-8 * hard_pen
    assert abs(float(s.objective) - (J0 + soft_pen)) <= 1e-8 * max(1.0, abs(J0))


def test_bad_settings_rejected(batch):
    """Concrete out-of-range settings and wrong dtypes raise, naming the argument (they were accepted)."""
    prob = to_problem(batch[0])
    for kw, name in ((dict(infeas_tol=float("nan")), "infeas_tol"), (dict(infeas_tol=0.0), "infeas_tol"),
                     (dict(tau=0.0), "tau"), (dict(tau=1.5), "tau"), (dict(warm_floor=0.0), "warm_floor"),
                     (dict(warm_floor=-1.0), "warm_floor"), (dict(soft_tol=-1.0), "soft_tol"),
                     (dict(tol=float("nan")), "tol")):  # fmt: skip
        with pytest.raises(ValueError, match=name):
            qp.solve(prob, **kw)
    with pytest.raises(ValueError, match="LQProblem.hard must be a bool"):
        qp.solve(dataclasses.replace(prob, hard=prob.hard.astype(jnp.int32)))
    p0 = dict(batch[0], B=batch[0]["B"][:, :, :0], S=batch[0]["S"][:, :, :0], R=np.zeros((N, 0, 0)),
              r=np.zeros((N, 0)))  # fmt: skip
    with pytest.raises(ValueError, match="nu"):
        qp.solve(to_problem(p0))


def test_traced_infeas_tol_nan_flagged(batch):
    """A traced NaN infeas_tol is INVALID_INPUT (it silently disabled infeasibility reports)."""
    p = instance(np.random.default_rng(3), infeasible=True)
    s = jax.jit(lambda pr, tl: qp.solve(pr, infeas_tol=tl))(to_problem(p), jnp.float64(np.nan))
    assert Status.INVALID_INPUT in Status(int(s.status)) and not ok(int(s.status))


def test_nan_warm_start_falls_back(batch, solve1):
    """A NaN warm start is replaced by the cold start (WARM_START_REJECTED), the problem still solved
    (it returned NONFINITE_INPUT and zeros)."""
    prob = to_problem(batch[3])
    cold = solve1(prob)
    bad = dataclasses.replace(cold, x=cold.x.at[2, 1].set(jnp.nan))
    s = solve1(prob, bad)
    st = int(s.status)
    assert ok(st) and Status.WARM_START_REJECTED in Status(st), describe(st)
    assert np.abs(primal(s) - primal(cold)).max() <= 1e-10 * max(1.0, np.abs(primal(cold)).max())


def test_inf_bound_is_no_bound(batch, solve1):
    """+inf in d / dT means no bound (the row is masked; it was NONFINITE_INPUT); -inf is flagged."""
    p = dict(batch[7])
    p["d"], p["dT"] = p["d"].copy(), p["dT"].copy()
    sel = np.zeros_like(p["row_mask"])
    sel[1::2, 6:8] = True  # yaw rows at odd stages
    p["d"][sel] = np.inf
    p["dT"][:2] = np.inf
    pm = dict(p, row_mask=p["row_mask"] & ~sel, maskT=p["maskT"].copy())
    pm["maskT"][:2] = False
    pm["d"] = np.where(sel, 1.0, p["d"])
    pm["dT"] = np.where(np.isinf(p["dT"]), 1.0, p["dT"])
    s, sm = solve1(to_problem(p)), solve1(to_problem(pm))
    assert ok(int(s.status)), describe(int(s.status))
    assert np.abs(primal(s) - primal(sm)).max() <= 1e-10 * max(1.0, np.abs(primal(sm)).max())
    p["d"][3, 0] = -np.inf
    s = solve1(to_problem(p))
    assert Status.NONFINITE_INPUT in Status(int(s.status)) and not ok(int(s.status))


def test_no_stall_on_random_systems():
    """Random 6-state instances (tests/qp_instances.py) that stalled at MAX_ITERATIONS with the dual
    residual stuck at 1e-4..1e1 (the D cap scaled by the penalty w): solved, = Clarabel."""
    import qp_instances as G  # registered by tests/conftest.py

    rng = np.random.default_rng(0)
    insts = [G.instance(rng, "feasible") for _ in range(8)]  # members 0 and 2 stalled before
    probs = to_problem({k: np.stack([G.pad(p, n, nu)[k] for p, n, nu in insts]) for k in G.pad(*insts[0])})
    s = jax.tree_util.tree_map(np.asarray, jax.jit(jax.vmap(lambda p: qp.solve(p, max_iter=100)))(probs))
    n_checked = 0
    for k, (p, n, nu) in enumerate(insts):
        tr = G.truth(p, n, nu)
        if tr["status"] != "solved":
            continue
        n_checked += 1
        assert ok(int(s.status[k])), (k, describe(int(s.status[k])))
        x, u, *_ = G.unpad({a: getattr(s, a)[k] for a in ("x", "u", "y", "z", "zT")}, n, nu)
        assert np.abs(u - tr["u"]).max() <= 1e-6 * max(1.0, np.abs(tr["u"]).max())
    assert n_checked >= 6



# ------------------------------------------------------------------------------------------
# issue 19: the batched kernels and the compacted loop (speed choices: same answers)


def _rel(a, b):
    return float(np.abs(np.asarray(a) - np.asarray(b)).max() / max(1.0, np.abs(np.asarray(b)).max()))


def _check_batched_equals_single(batch, solve1, sol, every=1):
    """Every member's x, u to 1e-8 relative of the single solve (tol 1e-10, the default), the same
    status and iterations."""
    for i in range(0, len(batch), every):
        s = solve1(to_problem(batch[i]))
        assert _rel(sol.x[i], s.x) <= 1e-8 and _rel(sol.u[i], s.u) <= 1e-8, i
        assert int(sol.status[i]) == int(s.status), (i, describe(int(sol.status[i])), describe(int(s.status)))
        assert int(sol.iterations[i]) == int(s.iterations), i


def test_batch_last_compacted_equals_single(batch, solve1):
    """vmap with the batch-last Riccati kernels and the compacted loop (64 members: one bucket of 8
    after the full batch) gives each member's single-solve answer, status and iteration count."""
    ps = (batch * 2)[:64]
    sol = jax.jit(jax.vmap(lambda p: qp.solve(p, products="last", batch_compact=True)))(stack(ps))
    _check_batched_equals_single(ps[:50], solve1, sol, every=3)


@pytest.mark.slow
def test_auto_chunked_equals_single(batch, solve1):
    sol = jax.jit(jax.vmap(lambda p: qp.solve(p, products="auto", batch_chunk=16)))(stack(batch))
    _check_batched_equals_single(batch, solve1, sol)


def test_grad_through_batched_kernels(grad_case, grad_implicit):
    """vmap of grad and grad of vmap through the custom_vmap paths (batch-last kernels in the
    iterations and in the implicit adjoint, the compacted loop) equal the single-path gradients."""
    prob, _ = grad_case
    probs = jax.tree_util.tree_map(lambda a: jnp.stack([a, a]), prob)
    probs = dataclasses.replace(probs, Q=probs.Q.at[1].multiply(1.1))
    kw = dict(products="last", batch_compact=True, tol=1e-12)
    loss = lambda p: loss_of(qp.solve(p, **kw))
    g_vg = jax.jit(jax.vmap(jax.grad(loss, allow_int=True)))(probs)
    g_gv = jax.jit(jax.grad(lambda ps: jnp.sum(jax.vmap(loss)(ps)), allow_int=True))(probs)
    g1 = grad_implicit(prob)
    g2 = grad_implicit(jax.tree_util.tree_map(lambda a: a[1], probs))
    for name in ("q", "x0", "d", "Q", "A"):
        for gb in (g_vg, g_gv):
            for i, gs in ((0, g1), (1, g2)):
                np.testing.assert_allclose(
                    np.asarray(getattr(gb, name)[i]), np.asarray(getattr(gs, name)), atol=1e-8, rtol=1e-5
                )
    assert np.abs(np.asarray(g_vg.q[1] - g_vg.q[0])).max() > 1e-6  # members differ
