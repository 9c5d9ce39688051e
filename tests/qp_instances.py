"""Random LQ-MPC QP instances for fuzzing ``jaxguide.qp.solve``, and Clarabel as their truth.

Every instance is a dict of NumPy arrays (the :class:`jaxguide.qp.LQProblem` fields) of its own
horizon N (3..20), 6 states, nu (1..3) inputs, m <= 8 stage rows and mT <= 4 terminal rows, with a
category that says how it was built and what the solver must report:

=================  ==========================================================================
feasible           random stable/unstable system, PSD Q, PD R, cross terms S keeping convexity,
                   random rows the cold start may violate, loose offsets
tight              offsets near 0 and a reference pulling outside: many active rows
degenerate         duplicate rows, zero rows (0 <= d), parallel rows, a row active at x0
asymmetric         Q and R with a skew part (the QP is the one of their symmetric parts)
scaled             cost, state and row scales in 10^[-1.5, 1.5] (data ~1e-3..1e3)
all_masked         every row masked: an unconstrained convex LQ
inf_bound          some offsets d, dT are +inf (no bound)
saturated          hard rows whose multipliers exceed the elastic penalty w (small w)
convex_indefinite  an indefinite Q whose reduced Hessian is still positive definite
infeasible         hard rows the fixed x0 violates, or contradicting pairs (must not be ok)
nonconvex          reduced Hessian indefinite (must set NONCONVEX)
nonfinite          a NaN or -inf/+inf in a matrix (must set NONFINITE_INPUT), or -inf in d
=================  ==========================================================================

:func:`pad` embeds an instance in one shape (``NMAX``, 6, ``NUMAX``, ``MMAX``, ``MTMAX``) without
changing its solution (padded stages: A = I, B = 0, Q = 0, R = I, no rows; padded inputs: zero
columns of B, R = 1; padded rows: masked), so a whole fuzz run compiles once per dtype.
:func:`truth` solves the condensed QP (states eliminated; hard rows as hard constraints, soft
rows with their L1 penalty) with Clarabel.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

NX, NMAX, NUMAX, MMAX, MTMAX = 6, 20, 3, 8, 4

CATEGORIES = (
    "feasible", "tight", "degenerate", "asymmetric", "scaled", "all_masked", "inf_bound", "saturated",
    "convex_indefinite", "infeasible", "nonconvex", "nonfinite",
)  # fmt: skip
#: categories whose instances are valid convex QPs (unless the truth says infeasible)
VALID = frozenset(CATEGORIES) - {"infeasible", "nonconvex", "nonfinite"}


def _system(rng, nx, nu):
    A = rng.standard_normal((nx, nx)) / np.sqrt(nx)
    rho = max(abs(np.linalg.eigvals(A)))
    A *= rng.choice([rng.uniform(0.5, 0.98), rng.uniform(1.0, 1.15)]) / rho  # stable or unstable
    B = rng.standard_normal((nx, nu)) / np.sqrt(nx)
    return A, B


def _psd(rng, n, rank=None, scale=1.0):
    rank = n if rank is None else rank
    L = rng.standard_normal((n, rank))
    return scale * (L @ L.T) / n


def reduced_hessian_pd(p, margin=0.0):
    """True when every G_j = R_j + B_j' P_{j+1} B_j of the barrier-free Riccati recursion on the
    symmetric parts of (Q, S, R) is positive definite (min eigenvalue > margin * scale)."""
    sym = lambda M: 0.5 * (M + np.swapaxes(M, -1, -2))
    Q, R, S, A, B = sym(p["Q"]), sym(p["R"]), p["S"], p["A"], p["B"]
    P = Q[-1]
    for j in range(len(A) - 1, -1, -1):
        G = R[j] + B[j].T @ P @ B[j]
        G = sym(G)
        ev = np.linalg.eigvalsh(G)
        if not np.all(np.isfinite(ev)) or ev.min() <= margin * max(1.0, np.abs(ev).max()):
            return False
        H = S[j].T + B[j].T @ P @ A[j]
        K = -np.linalg.solve(G, H)
        P = sym(Q[j] + A[j].T @ P @ A[j] + H.T @ K)
    return True


def instance(rng, category, N=None, dtype_scale=1.0):
    """One random instance of ``category`` (see the module docstring); returns (problem dict, N, nu)."""
    N = int(rng.integers(3, NMAX + 1)) if N is None else N
    nu = int(rng.integers(1, NUMAX + 1))
    nx, m, mT = NX, MMAX, MTMAX
    A1, B1 = _system(rng, nx, nu)
    tv = rng.random() < 0.3  # time-varying dynamics
    A = np.stack([A1 + (0.02 * rng.standard_normal((nx, nx)) if tv else 0) for _ in range(N)])
    B = np.stack([B1 for _ in range(N)])
    c = 0.05 * rng.standard_normal((N, nx)) * (rng.random() < 0.5)
    Qs = _psd(rng, nx, rank=int(rng.integers(1, nx + 1)))
    Q = np.stack([Qs] * (N + 1))
    Q[-1] = Q[-1] * rng.uniform(1, 10)
    R = np.stack([_psd(rng, nu) + rng.uniform(0.01, 1) * np.eye(nu) for _ in range(N)])
    S = np.zeros((N, nx, nu))
    if rng.random() < 0.5:  # cross terms inside [Q S; S' R] >= 0: S = L_Q M L_R' with ||M|| < 1
        for j in range(N):
            lq = np.linalg.cholesky(Q[j] + 1e-9 * np.eye(nx))
            lr = np.linalg.cholesky(R[j])
            M = rng.standard_normal((nx, nu))
            M *= rng.uniform(0, 0.9) / max(np.linalg.norm(M, 2), 1e-12)
            S[j] = lq @ M @ lr.T
    x0 = rng.standard_normal(nx)
    xref = 3.0 * rng.standard_normal(nx)
    q = -np.einsum("jab,b->ja", Q, xref)
    r = 0.1 * rng.standard_normal((N, nu))
    # stage rows: random normals, offsets around the cold start so some are violated or active
    C = rng.standard_normal((N + 1, m, nx))
    C /= np.linalg.norm(C, axis=2, keepdims=True)
    xs = [x0]
    for j in range(N):
        xs.append(A[j] @ xs[-1] + c[j])
    xs = np.array(xs)
    off = rng.uniform(0.2, 2.0, (N + 1, m))
    d = np.einsum("jmi,ji->jm", C, np.zeros_like(xs)) + np.abs(np.einsum("jmi,i->jm", C, x0)) + off
    mask = rng.random((N + 1, m)) < rng.uniform(0.3, 1.0)
    mask[0] = mask[0] & (rng.random(m) < 0.5)
    w = np.full((N + 1, m), 10.0 ** rng.uniform(3, 5))
    hard = rng.random((N + 1, m)) < 0.85
    CT = rng.standard_normal((mT, nx))
    CT /= np.linalg.norm(CT, axis=1, keepdims=True)
    dT = rng.uniform(0.1, 2.0, mT)
    maskT = rng.random(mT) < 0.7
    wT = np.full(mT, 10.0 ** rng.uniform(2, 4))
    hardT = rng.random(mT) < 0.5
    # rows at stage 0 are constant in the decision: keep the hard ones satisfied by x0
    d[0] = np.maximum(d[0], C[0] @ x0 + 0.1)

    if category == "tight":
        d = np.abs(np.einsum("jmi,i->jm", C, x0)) * rng.uniform(0, 0.3) + rng.uniform(0.0, 0.2, (N + 1, m))
        d[0] = np.maximum(d[0], C[0] @ x0 + 1e-3)
        mask[1:] |= rng.random((N, m)) < 0.5
        dT = rng.uniform(0.0, 0.3, mT)
        maskT[:] = True
    elif category == "degenerate":
        k = int(rng.integers(1, m // 2))
        C[:, k] = C[:, 0]  # duplicate rows
        d[:, k] = d[:, 0]
        mask[:, k] = mask[:, 0]
        hard[:, k] = hard[:, 0]
        C[:, k + 1] = 0.0  # zero rows, feasible
        d[:, k + 1] = rng.choice([0.0, 1.0])
        C[:, k + 2] = 2.0 * C[:, 0]  # parallel rows, the same bound
        d[:, k + 2] = 2.0 * d[:, 0]
        mask[1:, : k + 3] = True
        d[1:, 0] = d[1:, k] = 0.5 * d[1:, 0] * rng.uniform(0, 1)
        d[1:, k + 2] = 2.0 * d[1:, 0]
        d[0] = np.maximum(d[0], C[0] @ x0 + 0.1)
        CT[1] = CT[0]
        dT[1] = dT[0]
    elif category == "asymmetric":
        for M, n in ((Q, nx), (R, nu)):
            K = rng.standard_normal((n, n))
            M += rng.uniform(0.1, 3.0) * (K - K.T) * (rng.random() < 0.8)
    elif category == "scaled":
        # cost, state and row scales each in 10^[-1.5, 1.5]: the data (Q, R, q, x0, d, C, w / 1e4)
        # then spans ~1e-3..1e3 (the objective up to ~1e4.5 times the unscaled one)
        sQ, sX, sC = 10.0 ** rng.uniform(-1.5, 1.5, 3)
        Q, S, R, q, r = sQ * Q, sQ * S, sQ * R, sQ * sX * q, sQ * sX * r
        x0, c, d, dT = sX * x0, sX * c, sX * d, sX * dT
        C, CT, d, dT = sC * C, sC * CT, sC * d, sC * dT
        w, wT = sQ * sX / sC * w, sQ * sX / sC * wT
    elif category == "all_masked":
        mask[:] = False
        maskT[:] = False
    elif category == "inf_bound":
        d[rng.random((N + 1, m)) < 0.3] = np.inf
        dT[rng.random(mT) < 0.5] = np.inf
    elif category == "saturated":
        d = np.abs(np.einsum("jmi,i->jm", C, x0)) * 0.1 + rng.uniform(0.0, 0.1, (N + 1, m))
        d[0] = np.maximum(d[0], C[0] @ x0 + 0.1)
        mask[1:] = True
        hard[:] = True
        Q *= 1e2
        q *= 1e2
        w[:] = 10.0 ** rng.uniform(0, 1.5)  # multipliers ~ |Q xref| well above w
    elif category == "convex_indefinite":
        # lower the Q eigenvalues into negative territory while the reduced Hessian stays PD
        for _ in range(30):
            Qn = Q - rng.uniform(0.05, 0.5) * np.eye(nx) * np.abs(np.linalg.eigvalsh(R[0])).min()
            if np.linalg.eigvalsh(Qn[0]).min() < 0 and reduced_hessian_pd({**_p(locals()), "Q": Qn}, 1e-6):
                Q = Qn
                break
    elif category == "infeasible":
        kind = rng.integers(0, 2)
        if kind == 0:  # x0 violates a hard stage-0 row
            mask[0, 0], hard[0, 0] = True, True
            d[0, 0] = C[0, 0] @ x0 - rng.uniform(0.1, 1.0)
        else:  # a contradicting hard pair at stage j: c x <= -a and -c x <= -a
            j = int(rng.integers(1, N + 1))
            C[j, 1] = -C[j, 0]
            d[j, 0] = d[j, 1] = -rng.uniform(0.1, 1.0)
            mask[j, :2], hard[j, :2] = True, True
    elif category == "nonconvex":
        Q = Q - rng.uniform(2.0, 20.0) * np.eye(nx)[None] * (1 + np.abs(np.linalg.eigvalsh(Q[0])).max())
        if rng.random() < 0.3:
            R[int(rng.integers(0, N))] = -np.eye(nu) * rng.uniform(0.1, 1.0)
    elif category == "nonfinite":
        kind = rng.integers(0, 4)
        if kind == 0:
            Q[int(rng.integers(0, N + 1)), 0, 0] = np.nan
        elif kind == 1:
            A[int(rng.integers(0, N)), 1, 2] = np.inf
        elif kind == 2:
            x0[3] = np.nan
        else:
            j, i = int(rng.integers(1, N + 1)), int(rng.integers(0, m))
            d[j, i], mask[j, i] = -np.inf, True
    p = dict(A=A, B=B, c=c, Q=Q, S=S, R=R, q=q, r=r, x0=x0, C=C, d=d, w=w, row_mask=mask,
             CT=CT, dT=dT, wT=wT, maskT=maskT, hard=hard, hardT=hardT)  # fmt: skip
    return p, N, nu


def _p(loc):
    return {k: loc[k] for k in ("A", "B", "Q", "R", "S")}


def pad(p, N, nu):
    """Embed an instance of horizon N and nu inputs in the fixed shape (same solution)."""
    nx, m, mT = NX, MMAX, MTMAX
    o = {}
    A = np.broadcast_to(np.eye(nx), (NMAX, nx, nx)).copy()
    A[:N] = p["A"]
    B = np.zeros((NMAX, nx, NUMAX))
    B[:N, :, :nu] = p["B"]
    c = np.zeros((NMAX, nx))
    c[:N] = p["c"]
    Q = np.zeros((NMAX + 1, nx, nx))
    Q[:N] = p["Q"][:N]
    Q[NMAX] = p["Q"][N]
    q = np.zeros((NMAX + 1, nx))
    q[:N] = p["q"][:N]
    q[NMAX] = p["q"][N]
    S = np.zeros((NMAX, nx, NUMAX))
    S[:N, :, :nu] = p["S"]
    R = np.broadcast_to(np.eye(NUMAX), (NMAX, NUMAX, NUMAX)).copy()
    R[:N, :nu, :nu] = p["R"]
    R[:N, :nu, nu:] = R[:N, nu:, :nu] = 0.0
    r = np.zeros((NMAX, NUMAX))
    r[:N, :nu] = p["r"]
    C = np.zeros((NMAX + 1, m, nx))
    C[: N + 1] = p["C"]
    d = np.ones((NMAX + 1, m))
    d[: N + 1] = p["d"]
    w = np.ones((NMAX + 1, m))
    w[: N + 1] = p["w"]
    mask = np.zeros((NMAX + 1, m), bool)
    mask[: N + 1] = p["row_mask"]
    hard = np.ones((NMAX + 1, m), bool)
    hard[: N + 1] = p["hard"]
    o.update(A=A, B=B, c=c, Q=Q, S=S, R=R, q=q, r=r, x0=p["x0"], C=C, d=d, w=w, row_mask=mask, hard=hard)
    o.update(CT=p["CT"], dT=p["dT"], wT=p["wT"], maskT=p["maskT"], hardT=p["hardT"])
    del mT
    return o


def unpad(sol, N, nu):
    """(x [N+1, nx], u [N, nu], y [N+1, nx], z [N+1, m], zT) of instance-shaped arrays from a padded
    solution (NumPy arrays of one member)."""
    x = np.concatenate([sol["x"][:N], sol["x"][NMAX:]], 0)
    y = np.concatenate([sol["y"][:N], sol["y"][N : N + 1]], 0)
    return x, sol["u"][:N, :nu], y, sol["z"][: N + 1], sol["zT"]


def truth(p, N, nu):
    """Clarabel on the condensed QP: hard rows hard, soft rows with their L1 slack.

    Returns a dict with ``status`` ("solved", "infeasible" or Clarabel's status name), and when
    solved ``x``, ``u``, ``y``, ``z``, ``zT``, ``objective`` (quadratic + linear + soft w t).
    """
    import clarabel

    nx = NX
    sym = lambda M: 0.5 * (M + np.swapaxes(M, -1, -2))
    Q, R, S = sym(p["Q"]), sym(p["R"]), p["S"]
    A, B, c = p["A"], p["B"], p["c"]
    nU = N * nu
    # x_j = Phi_j x0 + Gam_j u + e_j
    Gam = np.zeros((N + 1, nx, nU))
    xb = np.zeros((N + 1, nx))
    xb[0] = p["x0"]
    for j in range(N):
        Gam[j + 1] = A[j] @ Gam[j]
        Gam[j + 1][:, j * nu : (j + 1) * nu] += B[j]
        xb[j + 1] = A[j] @ xb[j] + c[j]
    Iu = np.eye(nU).reshape(N, nu, nU)
    H = np.zeros((nU, nU))
    g = np.zeros(nU)
    const = 0.0
    for j in range(N + 1):
        H += Gam[j].T @ Q[j] @ Gam[j]
        g += Gam[j].T @ (Q[j] @ xb[j] + p["q"][j])
        const += 0.5 * xb[j] @ Q[j] @ xb[j] + p["q"][j] @ xb[j]
        if j < N:
            Xu = Gam[j].T @ S[j] @ Iu[j]
            H += Xu + Xu.T + Iu[j].T @ R[j] @ Iu[j]
            g += Iu[j].T @ (S[j].T @ xb[j] + p["r"][j]) + Gam[j].T @ np.zeros(nx)
            const += p["r"][j] @ np.zeros(nu)
    H = sym(H)
    rows = []  # (j or None, i, Crow [nU], rhs, hard, w)
    for j in range(N + 1):
        for i in range(p["d"].shape[1]):
            if p["row_mask"][j, i] and np.isfinite(p["d"][j, i]) or (p["row_mask"][j, i] and p["d"][j, i] < 0):
                cj = p["C"][j, i]
                rows.append((j, i, cj @ Gam[j], p["d"][j, i] - cj @ xb[j], bool(p["hard"][j, i]), p["w"][j, i]))
    for i in range(len(p["dT"])):
        if p["maskT"][i] and (np.isfinite(p["dT"][i]) or p["dT"][i] < 0):
            cj = p["CT"][i]
            rows.append((None, i, cj @ Gam[N], p["dT"][i] - cj @ xb[N], bool(p["hardT"][i]), p["wT"][i]))
    if any(not np.isfinite(rw[3]) for rw in rows):
        return dict(status="infeasible")
    soft = [k for k, rw in enumerate(rows) if not rw[4]]
    ns = len(soft)
    n = nU + ns
    P = np.zeros((n, n))
    P[:nU, :nU] = H
    qv = np.concatenate([g, [rows[k][5] for k in soft]])
    Ain, bin_ = [], []
    for k, rw in enumerate(rows):
        a = np.zeros(n)
        a[:nU] = rw[2]
        if not rw[4]:
            a[nU + soft.index(k)] = -1.0
        Ain.append(a)
        bin_.append(rw[3])
    for k in range(ns):
        a = np.zeros(n)
        a[nU + k] = -1.0
        Ain.append(a)
        bin_.append(0.0)
    Ain = np.array(Ain).reshape(-1, n)
    bin_ = np.array(bin_)
    s = clarabel.DefaultSettings()
    s.verbose = False
    s.tol_gap_abs = s.tol_gap_rel = s.tol_feas = 1e-10
    s.max_iter = 400
    cones = [clarabel.NonnegativeConeT(len(bin_))] if len(bin_) else []
    solver = clarabel.DefaultSolver(
        sp.csc_matrix(np.triu(P)), qv, sp.csc_matrix(Ain) if len(bin_) else sp.csc_matrix((0, n)), bin_, cones, s
    )
    sol = solver.solve()
    st = str(sol.status)
    if "Infeasible" in st:
        return dict(status="infeasible")
    if st not in ("Solved", "AlmostSolved"):
        return dict(status=st)
    zc = np.array(sol.x)
    u = zc[:nU]
    x = np.einsum("jab,b->ja", Gam, u) + xb
    lam = np.array(sol.z)[: len(rows)]
    z = np.zeros_like(p["d"], dtype=float)
    zT = np.zeros(len(p["dT"]))
    for k, rw in enumerate(rows):
        if rw[0] is None:
            zT[rw[1]] = lam[k]
        else:
            z[rw[0], rw[1]] = lam[k]
    # y from stationarity in x (backwards): y_N = Q_N x_N + q_N + C_N' z_N + CT' zT
    y = np.zeros((N + 1, nx))
    y[N] = Q[N] @ x[N] + p["q"][N] + p["C"][N].T @ z[N] + p["CT"].T @ zT
    us = u.reshape(N, nu)
    for j in range(N - 1, -1, -1):
        y[j] = Q[j] @ x[j] + S[j] @ us[j] + p["q"][j] + p["C"][j].T @ z[j] + A[j].T @ y[j + 1]
    tsoft = zc[nU:]
    J = 0.5 * u @ H @ u + g @ u + const + sum(rows[k][5] * tsoft[i] for i, k in enumerate(soft))
    return dict(status="solved", x=x, u=us, y=y, z=z, zT=zT, objective=J, clarabel=st)
