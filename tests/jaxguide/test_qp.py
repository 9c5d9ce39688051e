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
from jaxguide.status import Status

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


def _solve1(p, w=None):
    TRACES["n"] += 1  # runs at trace time only
    return qp.solve(p, warm=w)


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
    for i in range(0, len(batch), 7):
        s = solve1(to_problem(batch[i]))
        assert np.abs(primal(s) - primal(batch_sol, i)).max() <= 1e-10
        assert int(s.iterations) == int(batch_sol.iterations[i])
        assert int(s.status) == int(batch_sol.status[i])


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
