"""Fuzz ``jaxguide.qp.solve`` against Clarabel on the instances of ``tests/qp_instances.py``.

Every outcome is classified by the instance's category and its truth (Clarabel on the condensed
QP: "solved" or "infeasible").  Asserted everywhere: no wrong result (``ok`` True but the primal
answer or the objective disagreeing with Clarabel, or Clarabel-infeasible marked ok), no NaN/inf in
an output without a failure bit, no exception, every NONCONVEX/NONFINITE instance flagged.  The slow
run also asserts >= 99.5% ``ok`` on the valid convex (Clarabel-solved) float64 instances at
max_iter = 100 and writes its counts to ``tests/fuzz_qp_counts.json`` (the README's reliability
section).  All instances are padded to one shape (qp_instances.pad): one compile per dtype.
"""

from __future__ import annotations

import collections
import json
import os
import time

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import qp_instances as G  # registered by tests/conftest.py

from jaxguide import qp  # noqa: E402
from jaxguide.status import FAILURE, Status, describe, ok  # noqa: E402

MAX_ITER = 100
#: agreement with Clarabel where ok: x, u relative to max(1, |truth|); objective relative to max(1, |J|)
#: hard: a hard row's violation where ok, relative to 1 + max|d|
TOL = {jnp.float64: dict(xu=1e-5, J=1e-6, y=1e-4, hard=1e-4), jnp.float32: dict(xu=2e-2, J=2e-2, y=None, hard=5e-3)}
FAIL = int(FAILURE)


def stack(ps, dtype):
    return qp.LQProblem(
        **{k: jnp.asarray(np.stack([p[k] for p in ps]), None if ps[0][k].dtype == bool else dtype) for k in ps[0]}
    )


_SOLVERS = {}


def solver(dtype):
    if dtype not in _SOLVERS:
        _SOLVERS[dtype] = jax.jit(jax.vmap(lambda p: qp.solve(p, max_iter=MAX_ITER)))
    return _SOLVERS[dtype]


def generate(rng, n, categories=G.CATEGORIES):
    cats = [categories[k % len(categories)] for k in range(n)]
    return [(c, *G.instance(rng, c)) for c in cats]


def classify(insts, sol, dtype, counts, failures, with_truth=True):
    """Add the outcomes of one solved batch to ``counts`` (Counter keyed by (category, outcome))."""
    tol = TOL[dtype]
    leaves = {k: np.asarray(getattr(sol, k)) for k in ("x", "u", "y", "z", "zT", "t", "tT", "objective")}
    for i, (cat, p, N, nu) in enumerate(insts):
        st = int(sol.status[i])
        good = ok(st)
        member = {k: v[i] for k, v in leaves.items()}
        if not all(np.all(np.isfinite(v)) for v in member.values()) and not st & FAIL:
            failures.append(("nan_without_bit", cat, describe(st)))
        # non-finite data has no truth to compare with (it must be flagged, checked above)
        tr = G.truth(p, N, nu) if with_truth and cat != "nonfinite" else None
        truth = tr["status"] if tr else "unknown"
        if cat == "nonconvex" and not st & int(Status.NONCONVEX):
            failures.append(("nonconvex_not_flagged", cat, describe(st)))
        if cat == "nonfinite" and good:
            failures.append(("nonfinite_ok", cat, describe(st)))
        if good and truth == "infeasible":
            failures.append(("infeasible_marked_ok", cat, describe(st)))
        if good and truth == "solved":
            x, u, y, z, zT = G.unpad(member, N, nu)
            ex = np.abs(x - tr["x"]).max() / max(1.0, np.abs(tr["x"]).max())
            eu = np.abs(u - tr["u"]).max() / max(1.0, np.abs(tr["u"]).max())
            eJ = abs(float(member["objective"]) - tr["objective"]) / max(1.0, abs(tr["objective"]))
            # wrong: the objective off, or the primal answer off by more than 100x its tolerance; an
            # answer with the right objective within that band (a flat, ill-conditioned reduced
            # Hessian, where Clarabel's own x is no more accurate) is counted as primal_loose
            if eJ > tol["J"] or max(ex, eu) > 100 * tol["xu"]:
                failures.append(("wrong", cat, describe(st), f"x {ex:.1e} u {eu:.1e} J {eJ:.1e}"))
            elif max(ex, eu) > tol["xu"]:
                counts[(cat, "primal_loose")] += 1
            if tol["y"] is not None and cat != "degenerate":
                ey = np.abs(y - tr["y"]).max() / max(1.0, np.abs(tr["y"]).max())
                if ey > tol["y"]:
                    counts[(cat, "dual_y_off")] += 1
        if good:  # the hard rows must hold
            x, u, *_ = G.unpad(member, N, nu)
            dmax = np.abs(np.where(np.isfinite(p["d"]), p["d"], 0)).max()
            if _hard_violation(p, x, member["t"]) > tol["hard"] * (1 + dmax):
                failures.append(("hard_row_violated", cat, describe(st)))
        outcome = "ok" if good else "+".join(b for b in describe(st).split("|") if int(Status[b]) & FAIL)
        counts[(cat, truth, outcome)] += 1


def _hard_violation(p, x, t):
    N = len(p["A"])
    v = np.einsum("jmi,ji->jm", p["C"], x) - p["d"]
    v = np.where(p["row_mask"] & p["hard"], v, -np.inf)
    return max(float(v.max(initial=-np.inf)), 0.0) if N else 0.0


def valid_ok_rate(counts, dtype_key=None):
    """(ok, total) over the valid convex categories whose truth is "solved"."""
    n_ok = n = 0
    for key, v in counts.items():
        if len(key) == 3 and key[0] in G.VALID and key[1] == "solved":
            n += v
            n_ok += v if key[2] == "ok" else 0
    return n_ok, n


def run(seed, n, dtype, batch, with_truth=True, counts=None, failures=None):
    rng = np.random.default_rng(seed)
    counts = collections.Counter() if counts is None else counts
    failures = [] if failures is None else failures
    for start in range(0, n, batch):
        insts = generate(rng, min(batch, n - start))
        sol = solver(dtype)(stack([G.pad(p, N, nu) for _, p, N, nu in insts], dtype))
        classify(insts, jax.tree_util.tree_map(np.asarray, sol), dtype, counts, failures, with_truth)
    return counts, failures


def report(counts, failures, title):
    print(f"\n{title}")
    for key in sorted(counts):
        print("  ", key, counts[key])
    for f in failures[:20]:
        print("   FAIL", f)


def test_fuzz_float64():
    counts, failures = run(0, 3 * len(G.CATEGORIES), jnp.float64, 36)
    report(counts, failures, "float64 fuzz")
    assert not failures
    n_ok, n = valid_ok_rate(counts)
    assert n >= 15 and n_ok >= n - 1, (n_ok, n)


def test_fuzz_float32():
    counts, failures = run(1, 12, jnp.float32, 12)
    report(counts, failures, "float32 fuzz")
    assert not failures


def test_float32_slack_between_the_two_thresholds_is_feasible():
    """Issue 14 item 4, float32: a feasible instance (Clarabel solves it) whose float32 hard slack ends at
    2.8e-4, above infeas_tol = 1e-4 (the old PRIMAL_INFEASIBLE threshold, equal to float32's tolerance: this
    member was reported infeasible) and below infeas_tol + 10 tol = 1.1e-3 (the threshold now): ok.  The
    instance is member 292 of the second 500-instance batch of the slow float32 run's seed (200), found by
    searching that run for ok members with a hard slack above 1e-4 (one of 1,000)."""
    rng = np.random.default_rng(200)
    generate(rng, 500)
    cat, p, N, nu = generate(rng, 500)[292]
    assert cat == "scaled" and G.truth(p, N, nu)["status"] == "solved"
    sol = jax.tree_util.tree_map(np.asarray, solver(jnp.float32)(stack([G.pad(p, N, nu)] * 12, jnp.float32)))
    pp = G.pad(p, N, nu)
    slack = max(float(np.max(np.where(pp["hard"] & pp["row_mask"], sol.t[0], 0.0))),
                float(np.max(np.where(pp["hardT"] & pp["maskT"], sol.tT[0], 0.0), initial=0.0)))
    infeas_tol, tol = 1e-4, 1e-4  # qp.solve's defaults (float32 tol)
    assert infeas_tol < slack <= infeas_tol + 10 * tol, slack  # the old rule flagged it, the new one does not
    assert ok(int(sol.status[0])), describe(int(sol.status[0]))


W_GRAD = np.random.default_rng(3).standard_normal((G.NMAX + 1, G.NX))


def _loss(pr):
    s = qp.solve(pr, max_iter=MAX_ITER)
    return jnp.sum(W_GRAD * s.x) + jnp.sum(s.u), s.status


_GRAD = jax.jit(jax.vmap(jax.grad(_loss, has_aux=True, allow_int=True)))


def grad_fuzz(seed, n, batch):
    """(statuses Counter, members with a NaN/inf gradient and no failure bit, Counter of the categories
    with one)."""
    rng = np.random.default_rng(seed)
    stats, bad, nonfinite = collections.Counter(), [], collections.Counter()
    for start in range(0, n, batch):
        insts = generate(rng, min(batch, n - start))
        g, st = _GRAD(stack([G.pad(p, N, nu) for _, p, N, nu in insts], jnp.float64))
        leaves = [np.asarray(a) for a in jax.tree_util.tree_leaves(g) if a.dtype.kind == "f"]
        for i in range(len(insts)):
            s = int(st[i])
            stats[(insts[i][0], "ok" if ok(s) else "not ok")] += 1
            if not all(np.all(np.isfinite(a[i])) for a in leaves):
                nonfinite[insts[i][0]] += 1
                if not s & FAIL:
                    bad.append((insts[i][0], describe(s)))
    return stats, bad, nonfinite


def test_fuzz_gradients():
    """No NaN/inf gradient without a failure bit (implicit VJP, one instance per category)."""
    stats, bad, nonfinite = grad_fuzz(2, 12, 12)
    print("\ngradient fuzz:", sorted(stats.items()), "non-finite gradients:", dict(nonfinite))
    assert not bad, bad


@pytest.mark.slow
def test_fuzz_gradients_many():
    stats, bad, nonfinite = grad_fuzz(300, 240, 48)
    print("\ngradient fuzz (240):", sorted(stats.items()), "non-finite gradients:", dict(nonfinite))
    assert not bad, bad


@pytest.mark.slow
def test_fuzz_many():
    """>= 10,000 instances in vmapped batches (float64, plus float32 batches), Clarabel on all."""
    t0 = time.time()
    counts, failures = run(100, 10_000, jnp.float64, 500)
    counts32, failures32 = run(200, 1_000, jnp.float32, 500)
    wall = time.time() - t0
    report(counts, failures, "float64")
    report(counts32, failures32, "float32")
    n_ok, n = valid_ok_rate(counts)
    n_ok32, n32 = valid_ok_rate(counts32)
    by_cat = collections.defaultdict(collections.Counter)
    for (cat, *rest), v in counts.items():
        by_cat[cat]["/".join(rest)] += v
    out = dict(
        float64={k: dict(v) for k, v in sorted(by_cat.items())},
        float64_valid_ok=[n_ok, n], float32_valid_ok=[n_ok32, n32],
        float32={"/".join(k): v for k, v in sorted(counts32.items())},
        failures=[list(map(str, f)) for f in failures + failures32], wall_s=round(wall, 1), max_iter=MAX_ITER,
    )  # fmt: skip
    with open(os.path.join(os.path.dirname(__file__), "fuzz_qp_counts.json"), "w") as fh:
        json.dump(out, fh, indent=1)
    print(f"\nvalid convex ok: float64 {n_ok}/{n}, float32 {n_ok32}/{n32}; wall {wall:.0f} s")
    assert not failures and not failures32
    assert n_ok >= 0.995 * n
