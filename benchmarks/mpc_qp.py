"""Benchmark: the LQ-MPC QP solver (``jaxguide.qp.solve``) against general QP solvers.

Instances are realistic MPC problems for the 14-state output-feedback-linearized quadcopter
(three 4th-order chains for x, y, z, one 2nd-order chain for psi, Hurwitz pole placement, ZOH at
dT = 0.05 s): per stage m = 76 row slots of which 16-32 polytope planes on the position (of 64
slots), 2 yaw rows, 8 tilt-polygon rows on r'' (x, y) and 2 thrust rows on r''_z are unmasked;
mT = 24 soft terminal rows (position and acceleration pairs, plus velocity and jerk pairs); the
reference moves away from the start so that planes become active.

Cases (one JSON line each, medians):

- ``mode == "single"``: latency of one jitted solve (batch 1, no vmap) for N in {20, 40, 80},
  float64 and float32, against OSQP, PIQP and Clarabel called one at a time through
  ``qpsolvers.solve_qp`` on the same QPs (sparse matrices; eps ~ 1e-8), and proxsuite dense and
  sparse called directly with the reference settings (eps_abs 1e-8, duality-gap check; through
  qpsolvers its infeasibility threshold cannot be set, SPEC) on a subset: 2 instances at N = 20
  only (8-25 s per instance at N = 20, about 200 s at N = 40 on this machine).  ``max_abs_diff`` is our max
  primal difference to Clarabel (all instances), ``max_abs_diff_vs_proxsuite`` to proxsuite dense
  on its subset; ``passes`` the Newton passes (IPM iterations, each one Riccati factorization +
  two solves) per solve and ``us_per_pass`` the time per pass.
- ``mode == "batch"``: per-solve time of ``jit(vmap(solve))`` over batches of 64 and 1024 (CPU),
  ratio against the one-at-a-time peers; under vmap every member runs as many passes as the
  slowest one (``passes`` = max).
- ``mode == "gpu"``: batches up to 16384, only when ``jax.devices()[0].platform == "gpu"``.
- ``mode == "targets"``: the stretch targets met or not.

``--quick``: N = 20, batch {1, 64}, float64, 4 instances, proxsuite dense on one, OSQP and PIQP
(about a minute on an idle 2-core CPU: proxsuite's one instance takes ~25 s).  The full run writes
``benchmarks/results/mpc_qp.jsonl`` line by line.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time
import warnings
from pathlib import Path

os.environ.setdefault("JAX_ENABLE_X64", "1")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import scipy.sparse as sp  # noqa: E402

jax.config.update("jax_enable_x64", True)

from jaxguide import TACTICAL, qp  # noqa: E402
from jaxguide.linearization import discretize  # noqa: E402
from jaxguide.status import ok  # noqa: E402

NX, NU, M, MT, NPL = 14, 4, 76, 24, 64
OUT = Path(__file__).parent / "results" / "mpc_qp.jsonl"


def machine() -> str:
    la = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    dev = jax.devices()[0]
    return (
        f"{os.cpu_count()}-core {platform.machine()}, jax {jax.__version__}, {dev.platform} ({dev.device_kind}), "
        f"shared machine load avg {la:.1f}"
    )


def instance(rng, N):
    """One realistic MPC QP (dict of NumPy arrays, LQProblem fields)."""
    Ad, Bd = (np.asarray(m) for m in discretize(TACTICAL.guidance))  # ZOH, dT 0.05 s, poles -2
    A, B = np.repeat(Ad[None], N, 0), np.repeat(Bd[None], N, 0)
    c = np.zeros((N, NX))
    x0 = np.zeros(NX)
    x0[3:6] = rng.uniform(-0.4, 0.4, 3)
    x0[12] = rng.uniform(-0.2, 0.2)
    goal = rng.uniform(-1, 1, 3)
    goal *= 1.2 / np.linalg.norm(goal)
    qd = np.zeros(NX)
    qd[:3], qd[12], qd[3:6] = 1.0, 0.3, 0.05
    Q = np.repeat(np.diag(qd)[None], N + 1, 0)
    S = np.zeros((N, NX, NU))
    R = np.repeat(np.diag([0.02, 0.02, 0.02, 0.05])[None], N, 0)
    alpha = np.minimum(1.0, (np.arange(N + 1) + 1) / N)[:, None]
    xref = np.zeros((N + 1, NX))
    xref[:, :3] = alpha * goal
    q = -np.einsum("jab,jb->ja", Q, xref)
    r = np.zeros((N, NU))
    C, d = np.zeros((N + 1, M, NX)), np.zeros((N + 1, M))
    mask = np.zeros((N + 1, M), bool)
    n_pl = rng.integers(16, 33)
    nrm = rng.standard_normal((n_pl, 3))
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    off = rng.uniform(0.3, 1.5, n_pl)
    C[:, :n_pl, :3], d[:, :n_pl] = nrm, off
    mask[:, :n_pl] = True
    k = NPL
    C[:, k, 12], C[:, k + 1, 12], d[:, k : k + 2] = 1.0, -1.0, 0.8  # yaw
    k += 2
    ang = 2 * np.pi * np.arange(8) / 8
    amax = 9.81 * np.tan(np.radians(15.0)) * np.cos(np.pi / 8)
    C[:, k : k + 8, 6], C[:, k : k + 8, 7], d[:, k : k + 8] = np.cos(ang), np.sin(ang), amax  # tilt polygon
    k += 8
    C[:, k, 8], C[:, k + 1, 8] = 1.0, -1.0  # thrust on r''_z
    d[:, k], d[:, k + 1] = 15.0, 9.81 - 1.0
    mask[:, NPL : k + 2] = True
    mask[0] = False  # stage 0 is the measured state: checked, not constrained
    w = np.full((N + 1, M), 1e4)
    hard = np.ones((N + 1, M), bool)
    CT, dT = np.zeros((MT, NX)), np.zeros(MT)
    for blk, off_ in enumerate((0, 3, 6, 9)):  # position, velocity, acceleration, jerk pairs
        for i in range(3):
            row = 6 * blk + 2 * i
            CT[row, off_ + i], CT[row + 1, off_ + i] = 1.0, -1.0
            if blk == 0:
                dT[row], dT[row + 1] = goal[i], -goal[i]
    maskT = np.ones(MT, bool)
    wT = np.full(MT, 1e3)
    hardT = np.zeros(MT, bool)
    return dict(A=A, B=B, c=c, Q=Q, S=S, R=R, q=q, r=r, x0=x0, C=C, d=d, w=w, row_mask=mask,
                CT=CT, dT=dT, wT=wT, maskT=maskT, hard=hard, hardT=hardT)  # fmt: skip


def to_problem(ps, dtype, batched=True):
    # the rows are the same at every stage (as in jaxguide.mpc): pass C as [m, nx]
    shared = lambda k, a: a[..., 0, :, :] if k == "C" else a
    if batched:
        return qp.LQProblem(**{
            k: jnp.asarray(shared(k, np.stack([p[k] for p in ps])), None if ps[0][k].dtype == bool else dtype)
            for k in ps[0]
        })
    return qp.LQProblem(**{k: jnp.asarray(shared(k, v), None if v.dtype == bool else dtype) for k, v in ps.items()})


def qpsolvers_form(p):
    """min 1/2 z'Pz + g'z, G z <= h, A z = b, lb <= z over z = [x, u, t (unmasked), tT]."""
    N = p["B"].shape[0]
    nX, nU = (N + 1) * NX, N * NU
    rows = np.argwhere(p["row_mask"])
    rowsT = np.flatnonzero(p["maskT"])
    nt, ntT = len(rows), len(rowsT)
    n = nX + nU + nt + ntT
    P = sp.block_diag([*p["Q"], *p["R"], sp.csr_matrix((nt + ntT, nt + ntT))], format="csc")
    g = np.concatenate([p["q"].ravel(), p["r"].ravel(), p["w"][p["row_mask"]], p["wT"][p["maskT"]]])
    Aeq = sp.lil_matrix(((N + 1) * NX, n))
    beq = np.zeros((N + 1) * NX)
    Aeq[:NX, :NX] = np.eye(NX)
    beq[:NX] = p["x0"]
    for j in range(N):
        e = slice((j + 1) * NX, (j + 2) * NX)
        Aeq[e, (j + 1) * NX : (j + 2) * NX] = np.eye(NX)
        Aeq[e, j * NX : (j + 1) * NX] = -p["A"][j]
        Aeq[e, nX + j * NU : nX + (j + 1) * NU] = -p["B"][j]
        beq[e] = p["c"][j]
    G = sp.lil_matrix((nt + ntT, n))
    h = np.zeros(nt + ntT)
    for k, (j, i) in enumerate(rows):
        G[k, j * NX : (j + 1) * NX] = p["C"][j, i]
        G[k, nX + nU + k] = -1.0
        h[k] = p["d"][j, i]
    for k, i in enumerate(rowsT):
        G[nt + k, N * NX : (N + 1) * NX] = p["CT"][i]
        G[nt + k, nX + nU + nt + k] = -1.0
        h[nt + k] = p["dT"][i]
    lb = np.full(n, -np.inf)
    lb[nX + nU :] = 0.0
    return dict(P=P, q=g, G=G.tocsc(), h=h, A=Aeq.tocsc(), b=beq, lb=lb, nz=nX + nU)


PEERS = {
    # proxsuite is called directly (SPEC: through qpsolvers its infeasibility threshold cannot be
    # set and it misreports these problems); the others through qpsolvers.solve_qp
    "proxsuite_dense": None,
    "proxsuite_sparse": None,
    "osqp": dict(solver="osqp", eps_abs=1e-8, eps_rel=0.0, polish=True, max_iter=200_000),
    "osqp_default": dict(solver="osqp"),  # OSQP's own defaults (eps 1e-3): fast, inaccurate
    "piqp": dict(solver="piqp", eps_abs=1e-8, eps_rel=0.0),
    "clarabel": dict(solver="clarabel", tol_gap_abs=1e-8, tol_gap_rel=1e-8, tol_feas=1e-8),
}


def run_proxsuite(F, dense, eps=1e-8):
    """proxsuite called directly with the project's reference settings (setup + solve timed)."""
    import proxsuite

    n = F["P"].shape[0]
    Cin = sp.vstack([F["G"], sp.eye(n, format="csc")[F["nz"] :]], format="csc")
    lo = np.concatenate([np.full(F["G"].shape[0], -1e20), np.zeros(n - F["nz"])])
    up = np.concatenate([F["h"], np.full(n - F["nz"], 1e20)])
    t0 = time.perf_counter()
    if dense:
        solver = proxsuite.proxqp.dense.QP(n, F["A"].shape[0], Cin.shape[0])
        H, A, C = F["P"].toarray(), F["A"].toarray(), Cin.toarray()
    else:
        solver = proxsuite.proxqp.sparse.QP(n, F["A"].shape[0], Cin.shape[0])
        H, A, C = F["P"], F["A"], Cin
    s = solver.settings
    s.eps_abs, s.eps_rel = eps, 0.0
    s.check_duality_gap, s.eps_duality_gap_abs = True, eps
    s.eps_primal_inf = s.eps_dual_inf = 1e-12
    solver.init(H, F["q"], A, F["b"], C, lo, up)
    solver.solve()
    dt = time.perf_counter() - t0
    ok = solver.results.info.status == proxsuite.proxqp.PROXQP_SOLVED
    return dt, (solver.results.x.copy() if ok else None)


def run_peer(name, F, reps=1):
    import qpsolvers

    if name.startswith("proxsuite"):
        best = [run_proxsuite(F, name.endswith("dense")) for _ in range(reps)]
        return min(b[0] for b in best), best[-1][1]
    kw = dict(PEERS[name])
    solver = kw.pop("solver")
    args = dict(P=F["P"], q=F["q"], G=F["G"], h=F["h"], A=F["A"], b=F["b"], lb=F["lb"])
    times, x = [], None
    for _ in range(reps):
        t0, c0 = time.perf_counter(), time.process_time()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            x = qpsolvers.solve_qp(**args, solver=solver, **kw)
        times.append((time.perf_counter() - t0, time.process_time() - c0))
    CPU_S[0] = min(c for _, c in times)  # process CPU time of the fastest repeat (robust to a shared machine)
    return min(t for t, _ in times), x


def timeit(fn, *args, reps=5):
    out = fn(*args)
    jax.block_until_ready(out)
    ts, cs = [], []
    for _ in range(reps):
        t0, c0 = time.perf_counter(), time.process_time()
        out = fn(*args)
        jax.block_until_ready(out)
        ts.append(time.perf_counter() - t0)
        cs.append(time.process_time() - c0)
    CPU_S[0] = statistics.median(cs)  # process CPU time (all of XLA's threads), median
    return statistics.median(ts), out


CPU_S = [0.0]  # the process CPU seconds of the last timeit / run_peer call


def emit(rows, **row):
    row.setdefault("machine", machine())
    line = json.dumps(row)
    print(line, flush=True)
    rows.append(row)
    if WRITE[0]:
        with OUT.open("a") as fh:
            fh.write(line + "\n")


WRITE = [False]


def primal(sol, i=None):
    g = (lambda a: np.asarray(a)) if i is None else (lambda a: np.asarray(a[i]))
    return np.concatenate([g(sol.x).ravel(), g(sol.u).ravel()])


def bench(args):
    rows = []
    if not args.quick:
        OUT.parent.mkdir(parents=True, exist_ok=True)
        if not args.append:
            OUT.write_text("")
        WRITE[0] = True
    rng = np.random.default_rng(0)
    Ns = [20] if args.quick else args.Ns
    batches = [64] if args.quick else args.batches
    variants = [json.loads(v) for v in args.variants]
    dtypes = [jnp.float64] if args.quick else [{"float64": jnp.float64, "float32": jnp.float32}[d] for d in args.dtypes]
    n_inst = 4 if args.quick else args.instances
    peers = ["proxsuite_dense", "osqp", "piqp"] if args.quick else (args.peers or list(PEERS))
    single_ms = {}
    osqp_ms = {}
    piqp_ms = {}
    cpu_ms = {}  # the same keys as single_ms and piqp ("piqp", N): process CPU time
    for N in Ns:
        insts = [instance(rng, N) for _ in range(n_inst)]
        forms = [qpsolvers_form(p) for p in insts]
        # peers, one at a time on the same QPs; proxsuite needs ~25 s per instance here (its
        # proximal iterations crawl with the 1e3-1e4 slack penalties), so it gets a subset
        n_prox = {20: 2}.get(N, 0) if not args.quick else 1
        peer_ms, peer_x, peer_cpu = {}, {}, {}
        for name in peers:
            sub = forms[:n_prox] if name.startswith("proxsuite") else forms
            if not sub:
                continue
            ts, xs, cs = [], [], []
            for F in sub:
                CPU_S[0] = float("nan")  # proxsuite is timed inside run_proxsuite (wall only)
                t, x = run_peer(name, F, reps=1 if (args.quick or name.startswith("proxsuite")) else 2)
                ts.append(t)
                xs.append(x)
                cs.append(CPU_S[0])
            peer_ms[name] = 1e3 * statistics.median(ts)
            peer_cpu[name] = 1e3 * statistics.median(cs)
            peer_x[name] = xs
        ref_name = "clarabel" if "clarabel" in peer_x else "piqp"
        ref = peer_x[ref_name]  # all instances; proxsuite agreement reported on its subset
        prox = peer_x.get("proxsuite_dense", [])
        osqp_ms[N] = peer_ms.get("osqp")
        piqp_ms[N] = peer_ms.get("piqp")
        cpu_ms[("piqp", N)] = peer_cpu.get("piqp")
        peer_diff = {
            k: float(max(np.abs(x[: F["nz"]] - r[: F["nz"]]).max() for x, r, F in zip(v, prox, forms, strict=False)))
            for k, v in peer_x.items()
            if prox and all(x is not None for x in v)
        }
        for dtype in dtypes:
            dname = jnp.dtype(dtype).name
            tol = 1e-8 if dtype == jnp.float64 else 1e-4
            f1 = jax.jit(lambda p, tol=tol: qp.solve(p, tol=tol))
            p0 = to_problem(insts[0], dtype, batched=False)
            t0 = time.perf_counter()
            jax.block_until_ready(f1(p0))
            compile_s = time.perf_counter() - t0
            ts, its, diff, dprox, cs = [], [], 0.0, 0.0, []
            for i, p in enumerate(insts):
                t, sol = timeit(f1, to_problem(p, dtype, batched=False), reps=3 if args.quick else 5)
                ts.append(t)
                cs.append(CPU_S[0])
                its.append(int(sol.iterations))
                diff = max(diff, float(np.abs(primal(sol) - ref[i][: forms[i]["nz"]]).max()))
                if i < len(prox) and prox[i] is not None:
                    dprox = max(dprox, float(np.abs(primal(sol) - prox[i][: forms[i]["nz"]]).max()))
            ours = 1e3 * statistics.median(ts)
            single_ms[(N, dname)] = ours
            cpu_ms[(N, dname)] = 1e3 * statistics.median(cs)
            emit(rows, bench="mpc_qp", case=dict(mode="single", N=N, batch=1, dtype=dname, m=M, mT=MT, tol=tol,
                                                 products="fused"),
                 ours_ms=ours, compile_s=compile_s, peers_ms=peer_ms,
                 ratio={k: v / ours for k, v in peer_ms.items()}, ours_cpu_ms=1e3 * statistics.median(cs),
                 peers_cpu_ms=peer_cpu, cpu_ratio={k: v / (1e3 * statistics.median(cs)) for k, v in peer_cpu.items()},
                 max_abs_diff=diff, diff_reference=ref_name,
                 max_abs_diff_vs_proxsuite=dprox if prox else None, n_proxsuite=len(prox),
                 peer_diff_vs_proxsuite=peer_diff,
                 passes=float(np.mean(its)), us_per_pass=1e3 * ours / float(np.mean(its)))  # fmt: skip
            batch_ps = {}
            for nb, kw in ((nb, kw) for nb in batches for kw in variants):
                if nb not in batch_ps:  # the same QPs for every variant
                    batch_ps[nb] = [insts[k % n_inst] if k < n_inst else instance(rng, N) for k in range(nb)]
                ps = batch_ps[nb]
                fb = jax.jit(jax.vmap(lambda p, tol=tol, kw=kw: qp.solve(p, tol=tol, **kw)))
                P = to_problem(ps, dtype)
                t0 = time.perf_counter()
                jax.block_until_ready(fb(P))
                compile_s = time.perf_counter() - t0
                t, sol = timeit(fb, P, reps=3 if nb <= 64 else args.reps_1024)
                per = 1e3 * t / nb
                per_cpu = 1e3 * CPU_S[0] / nb
                diff = max(float(np.abs(primal(sol, i) - ref[i][: forms[i]["nz"]]).max()) for i in range(n_inst))
                passes = int(np.max(np.asarray(sol.iterations)))
                emit(rows, bench="mpc_qp", case=dict(mode="batch", N=N, batch=nb, dtype=dname, m=M, mT=MT, tol=tol,
                                                     **kw),
                     ours_ms=per, compile_s=compile_s, peers_ms=peer_ms,
                     ratio={k: v / per for k, v in peer_ms.items()}, ours_cpu_ms=per_cpu, peers_cpu_ms=peer_cpu,
                     cpu_ratio={k: v / per_cpu for k, v in peer_cpu.items()}, max_abs_diff=diff, passes=passes,
                     passes_mean=float(np.mean(np.asarray(sol.iterations))), us_per_pass=1e3 * per / passes,
                     solved=float(np.mean(np.asarray(sol.status) & 1)),  # the SOLVED bit (kept for old results)
                     ok_fraction=float(np.mean(np.asarray(ok(sol.status)))))  # fmt: skip
                if nb == 1024:
                    single_ms[(N, dname, "b1024")] = min(per, single_ms.get((N, dname, "b1024"), per))
                    cpu_ms[(N, dname, "b1024")] = min(per_cpu, cpu_ms.get((N, dname, "b1024"), per_cpu))
    if jax.devices()[0].platform == "gpu":
        for N in Ns:
            for dtype in dtypes:
                dname = jnp.dtype(dtype).name
                tol = 1e-8 if dtype == jnp.float64 else 1e-4
                for nb in [64, 1024, 16384] if not args.quick else [64, 1024]:
                    ps = [instance(rng, N) for _ in range(min(nb, 256))]
                    ps = [ps[k % len(ps)] for k in range(nb)]
                    P = to_problem(ps, dtype)
                    for products in ("fused", "dot"):
                        fb = jax.jit(jax.vmap(lambda p, tol=tol, pr=products: qp.solve(p, tol=tol, products=pr)))
                        t0 = time.perf_counter()
                        jax.block_until_ready(fb(P))
                        compile_s = time.perf_counter() - t0
                        t, sol = timeit(fb, P, reps=3)
                        emit(rows, bench="mpc_qp",
                             case=dict(mode="gpu", N=N, batch=nb, dtype=dname, tol=tol, products=products),
                             ours_ms=1e3 * t / nb, total_ms=1e3 * t, solves_per_s=nb / t, compile_s=compile_s,
                             passes=int(np.max(np.asarray(sol.iterations))),
                             solved=float(np.mean(np.asarray(sol.status) & 1)),  # the SOLVED bit (kept for old results)
                             ok_fraction=float(np.mean(np.asarray(ok(sol.status)))))  # fmt: skip
    if not args.quick and jnp.float64 in dtypes:
        # issue 19's acceptance, against PIQP one problem at a time in the same run
        tg = {}
        s40 = single_ms.get((40, "float64"))
        pq = piqp_ms.get(40)
        if s40 is not None and pq:
            tg["single_N40_le_piqp"] = dict(value_ms=s40, piqp_ms=pq, met=bool(s40 <= pq))
        for dname, k in (("float64", 5), ("float32", 8)):
            b = single_ms.get((40, dname, "b1024"))
            if b is not None and pq:
                name = f"batch1024_{dname}_le_piqp_over_{k}"
                tg[name] = dict(value_ms=b, piqp_ms=pq, ratio=pq / b, met=bool(b <= pq / k))
        if (80, "float64") in single_ms and s40:
            r = single_ms[(80, "float64")] / s40
            tg["N80_over_N40_le_2.2"] = dict(ratio=r, met=bool(r <= 2.2))
        # the same targets in process CPU time (ours counts all of XLA's threads; PIQP runs on one), which a
        # shared machine's load inflates far less than wall time
        pc = cpu_ms.get(("piqp", 40))
        if pc and cpu_ms.get((40, "float64")):
            tg["cpu_single_N40_le_piqp"] = dict(value_ms=cpu_ms[(40, "float64")], piqp_ms=pc,
                                                met=bool(cpu_ms[(40, "float64")] <= pc))
        for dname, k in (("float64", 5), ("float32", 8)):
            b = cpu_ms.get((40, dname, "b1024"))
            if b is not None and pc:
                tg[f"cpu_batch1024_{dname}_le_piqp_over_{k}"] = dict(value_ms=b, piqp_ms=pc, ratio=pc / b,
                                                                     met=bool(b <= pc / k))
        emit(rows, bench="mpc_qp", case=dict(mode="targets"), targets=tg, load_avg_1min=os.getloadavg()[0])
    return rows


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="small smoke run (< 60 s), writes nothing")
    ap.add_argument("--instances", type=int, default=10, help="instances per N for the single-solve and peer cases")
    ap.add_argument("--dtypes", nargs="+", default=["float64", "float32"], choices=["float64", "float32"])
    ap.add_argument("--append", action="store_true", help="append to the results file instead of replacing it")
    ap.add_argument("--Ns", type=int, nargs="+", default=[20, 40, 80], help="horizons")
    ap.add_argument("--batches", type=int, nargs="+", default=[64, 1024], help="vmapped batch sizes")
    ap.add_argument("--peers", nargs="+", default=None, choices=list(PEERS), help="peers (default: all)")
    ap.add_argument("--reps-1024", type=int, default=3, help="timed repetitions of the batch-1024 cases")
    ap.add_argument(
        "--variants", nargs="+", default=['{"products": "dot"}', '{"products": "auto", "batch_compact": true}'],
        help="qp.solve keyword arguments of the batch cases, one JSON object each (the first: the former setting)",
    )
    bench(ap.parse_args())


if __name__ == "__main__":
    main()
