"""Batched MPC-QP throughput on a GPU (issue 3's GPU target: >= 1e5 solves/s at batch 16,384, N = 40).

Realistic instances: the MPC step's own QP (``jaxguide.mpc.build_qp``) for a straight 0.2 m waypoint
window with a box polytope, at random measured states near hover (random position offsets and
velocities) and random horizon positions i.  Times the vmapped ``jaxguide.qp.solve`` after warm-up and
prints one JSON line per (dtype, batch).  Without a GPU it prints a skip line and exits 0.

    python benchmarks/gpu_mpc_qp.py [--quick] [--batches 1024 16384] [--variants '{"products": "dot"}' ...]
        [--label NAME] [--out FILE]

``--variants``: the keyword arguments of ``qp.solve`` to time, one JSON object each (default: the
"fused" and "dot" products; "last" is the batch-last kernel, ``batch_chunk`` the chunked loop);
``--label`` names the code under test in every line (a baseline checkout run with the same script);
``--out`` appends the lines to a file as well.  Every line carries the host's load average.
"""

from __future__ import annotations

import argparse
import json
import os
import time

import jax
import jax.numpy as jnp
import numpy as np


def instances(P, B, dtype, seed=0):
    from jaxguide import dynamics, mpc
    from jaxguide.corridors import Polytope
    from jaxguide.linearization import chi_of_state

    g = P.guidance
    nu = g.nu_s
    rng = np.random.default_rng(seed)
    wps = jnp.asarray([[0.2 * k, 0.0, 1.0] for k in range(nu + 2)], dtype)
    mask = jnp.ones(nu + 2, bool)
    n_p = g.n_az * g.n_el
    eye = jnp.eye(3, dtype=dtype)
    F = jnp.zeros((n_p, 3), dtype).at[:6].set(jnp.concatenate([eye, -eye]))
    f = jnp.ones(n_p, dtype).at[:6].set(jnp.array([3.0, 1.0, 2.0, 1.0, 1.0, 0.5], dtype))
    pm = jnp.arange(n_p) < 6
    rO = jnp.asarray([[0.2 * k, -1.0, 1.0] for k in range(nu)], dtype)
    rOm = jnp.ones(nu, bool)
    hover = chi_of_state(dynamics.hover_state([0.0, 0.0, 1.0], 0.0, P.vehicle), P.vehicle).astype(dtype)
    chi0 = jnp.tile(hover, (B, 1))
    chi0 = chi0.at[:, 0:3].add(jnp.asarray(rng.uniform(-0.1, 0.1, (B, 3)), dtype))
    chi0 = chi0.at[:, 3:6].add(jnp.asarray(rng.uniform(-0.3, 0.3, (B, 3)), dtype))
    i = jnp.asarray(rng.integers(0, g.n_t, B), jnp.int32)
    prev = mpc.MPC().init(P, n_planes=n_p, dtype=dtype)  # hover predictions: the barrier weights of step one
    poly = Polytope(F, f, pm, jnp.int32(0))

    def one(c, ii):
        ref = mpc.MPCReference(i=ii, waypoints=wps, waypoint_mask=mask, r_O=rO, r_O_mask=rOm,
                               d_term=jnp.asarray(1.0, dtype), psi_f=jnp.asarray(0.0, dtype))
        prob, _ = mpc.build_qp(c, ref, poly, prev, P)
        return prob

    return jax.jit(jax.vmap(one))(chi0, i)


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--batches", type=int, nargs="+", default=None)
    ap.add_argument("--variants", nargs="+", default=['{"products": "fused"}', '{"products": "dot"}'])
    ap.add_argument("--dtypes", nargs="+", default=["float32", "float64"], choices=["float32", "float64"])
    ap.add_argument("--label", default="")
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    dev = jax.devices()[0]
    if dev.platform != "gpu":
        print(json.dumps({"bench": "gpu_mpc_qp", "skipped": f"no GPU (platform {dev.platform})"}))
        return 0
    jax.config.update("jax_enable_x64", True)
    from jaxguide import TACTICAL, qp
    from jaxguide.status import ok

    batches = args.batches or ([1024] if args.quick else [1, 1024, 4096, 16384])
    variants = [json.loads(v) for v in args.variants]
    tols = {"float32": (jnp.float32, 1e-4), "float64": (jnp.float64, 1e-8)}
    for dtype, tol in (tols[d] for d in args.dtypes):
        for B in batches:
            probs = instances(TACTICAL, B, dtype)
            for kw in variants:
                solve = jax.jit(jax.vmap(lambda p, tol=tol, kw=kw: qp.solve(p, max_iter=40, tol=tol, **kw)))
                t0 = time.perf_counter()
                sol = solve(probs)
                jax.block_until_ready(sol.x)
                compile_s = time.perf_counter() - t0
                times = []
                for _ in range(3 if args.quick else 5):
                    t0 = time.perf_counter()
                    sol = solve(probs)
                    jax.block_until_ready(sol.x)
                    times.append(time.perf_counter() - t0)
                med = float(np.median(times))
                st = np.asarray(sol.status)
                its = np.asarray(sol.iterations)
                line = json.dumps({
                    "bench": "gpu_mpc_qp", "code": args.label,
                    "case": {"N": TACTICAL.guidance.horizon, "batch": B, "dtype": jnp.dtype(dtype).name, "tol": tol,
                             **kw},
                    "batch_ms": med * 1e3, "us_per_solve": med / B * 1e6, "solves_per_s": B / med,
                    "iterations_max": int(its.max()), "iterations_mean": float(its.mean()),
                    "iterations_median": float(np.median(its)),
                    "solved_fraction": float(np.mean((st & 1) != 0)),  # the SOLVED bit (kept for old results)
                    "ok_fraction": float(np.mean(np.asarray(ok(st)))),  # jaxguide.status.ok: the usable share
                    "finite": bool(np.all(np.isfinite(np.asarray(sol.x)))), "compile_s": compile_s,
                    "machine": f"{dev.device_kind}, jax {jax.__version__}, host load avg {os.getloadavg()[0]:.1f}",
                })  # fmt: skip
                print(line, flush=True)
                if args.out:
                    with open(args.out, "a") as fh:
                        fh.write(line + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
