"""Closed-loop rollout throughput: MPC at 20 Hz, physics (MJX) at 500 Hz, the box polytope.

For each batch size B (1, 64, 1024; ``--quick``: 4, linear controller only) and controller (the MPC of jaxguide.mpc,
and the linear pole-placement controller), in one process on the same inputs, after warm-up:

* ``mjx_raw``: the raw MJX step of the same model and batch (hover thrusts, one jitted scan over
  n_sub steps of ``vmap(mjx.step)``): the ceiling;
* ``mpc_solve``: one batched ``mpc_step`` (vmap) on the rollout's first MPC inputs;
* ``closed``: the closed loop, ``n_mpc`` MPC steps x n_sub physics steps in one jitted scan.

The implied rate is B n_sub / (t_mpc + n_sub t_mjx) physics steps per second (per MPC interval: one
solve and n_sub MJX steps, measured separately); the target is closed >= 2/3 implied.  The split of
time between controller and physics is t_mpc / t_interval (separate measurements) and, measured in
the loop, (t_closed(mpc) - t_closed(linear)) / t_closed(mpc).  Compile times (first call minus a
warm call) and the cost of one gradient (value_and_grad of a tracking loss w.r.t. mu13 at B = 1)
are reported separately.  Times are medians over repeats; one JSON line per case on stdout; the full
run also writes benchmarks/results/rollouts.jsonl.

Usage: python benchmarks/rollouts.py [--quick] [--dtype float64|float32]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import time
from pathlib import Path

os.environ.setdefault("JAX_ENABLE_X64", "1")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from mujoco import mjx  # noqa: E402

from jaxguide.params import TACTICAL  # noqa: E402
from sims import quadcopter as quad  # noqa: E402
from sims import rollout as ro  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results" / "rollouts.jsonl"
PATH = np.array([[0.2 * j, 0.0, 1.0] for j in range(8)])  # a straight 1.4 m path, 0.2 m waypoints


def machine() -> str:
    dev = jax.devices()[0]
    return f"{os.cpu_count()}-core {platform.machine()}, jax {jax.__version__}, {dev.platform}"


def _block(x):
    return jax.block_until_ready(x)


def timed(fn, *args, reps=3):
    """(compile_s, median_s): the first call (compile + run) minus the median warm call."""
    t0 = time.perf_counter()
    _block(fn(*args))
    first = time.perf_counter() - t0
    ts = []
    for _ in range(reps):
        t0 = time.perf_counter()
        _block(fn(*args))
        ts.append(time.perf_counter() - t0)
    med = float(np.median(ts))
    return max(first - med, 0.0), med


def setup(B, dtype, params):
    plant = quad.mjx_plant(params.vehicle, dtype=dtype)
    path = jnp.asarray(PATH, dtype)
    x0 = np.asarray(ro.initial_state(params, path), float)
    rng = np.random.default_rng(0)
    X0 = np.tile(x0, (B, 1))
    X0[:, 0:3] += 0.02 * rng.standard_normal((B, 3))
    return plant, path, jnp.asarray(X0, dtype)


def raw_mjx(plant, X0, n_sub):
    B = X0.shape[0]
    hover = float(TACTICAL.vehicle.m * TACTICAL.vehicle.g / 4)
    d0 = jax.vmap(lambda x: quad.make_data(plant.model, x))(X0)
    d0 = d0.replace(ctrl=jnp.full((B, 4), hover, d0.ctrl.dtype))
    step = jax.vmap(mjx.step, in_axes=(None, 0))

    @jax.jit
    def run(model, d):
        return jax.lax.scan(lambda dd, _: (step(model, dd), None), d, None, length=n_sub)[0].qpos

    return timed(run, plant.model, d0)


def mpc_solve(params, path, X0, plant):
    from jaxguide import linearization, mpc

    problem = ro.make_problem(params, path, len(PATH), goal_hold=math.inf)
    v = params.vehicle
    prev = mpc.hover_prev(params, X0.dtype)

    def one(x):
        xa = jnp.concatenate([x, jnp.stack([jnp.asarray(v.m * v.g, x.dtype), jnp.zeros((), x.dtype)])])
        chi0 = linearization.chi_of_state(xa, v)
        inp, _, _ = ro.mpc_arguments(problem, chi0, jnp.int32(0), x[5])
        out = mpc.mpc_step(*inp[:11], prev, params, max_iter=60)
        return out.lam0, out.iterations

    fn = jax.jit(jax.vmap(one))
    c, t = timed(fn, X0)
    iters = np.asarray(fn(X0)[1])
    return c, t, float(np.median(iters))


def closed_loop(params, path, X0, plant, controller, n_mpc, reps=2):
    """(compile_s, median_s, median MPC iterations per step in the loop)."""
    problem = ro.make_problem(params, path, len(PATH), goal_hold=math.inf)
    carry = jax.vmap(lambda x: ro.init_carry(problem, x, plant, controller))(X0)
    chunk = ro.make_chunk(plant, problem, controller, batched=True, problem_axis=None)
    fn = lambda c: chunk(c, n_mpc)[1]
    c, t = timed(fn, carry, reps=reps)
    iters = float(np.median(np.asarray(fn(carry).ctrl_iterations))) if reps else 0.0
    return c, t, iters


def gradient_cost(params, path, X0, plant, controller, n_mpc):
    problem0 = ro.make_problem(params, path, len(PATH), goal_hold=math.inf)
    n_sub = ro.substeps(params, plant)
    x0 = X0[0]

    # the MPC's mu13 (3.40); the linear controller ignores mu13, so its gradient is taken w.r.t. the
    # controller model's mass instead (a zero gradient would let XLA prune the backward pass)
    pname = "mu13" if controller.name.startswith("mpc") else "m"

    def loss(val):
        p = params.replace(**{pname: val})
        problem = ro.Problem(p, problem0.path, problem0.path_len, problem0.F, problem0.f, problem0.plane_mask,
                             problem0.goal_hold)
        carry = ro.init_carry(problem, x0, plant, controller)
        _, rec = ro.run_chunk(plant, problem, carry, n_mpc, controller=controller, n_sub=n_sub)
        return jnp.sum((rec.x[:, 0:3] - jnp.asarray(PATH[-1], x0.dtype)) ** 2)

    fwd = jax.jit(loss)
    vg = jax.jit(jax.value_and_grad(loss))
    obj = params.guidance if pname == "mu13" else params.vehicle
    mu = jnp.asarray(float(getattr(obj, pname)), x0.dtype)
    cf, tf = timed(fwd, mu, reps=2)
    cg, tg = timed(vg, mu, reps=2)
    g = float(vg(mu)[1])
    return cf, tf, cg, tg, pname, g


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true",
                    help="small version (< 60 s on an idle 2-core CPU): batch 4, linear, rigid-plant gradient")
    ap.add_argument("--dtype", default="float64", choices=["float64", "float32"])
    ap.add_argument("--batches", type=int, nargs="*", help="override the batch sizes")
    ap.add_argument("--controllers", nargs="*", choices=["mpc", "linear"], help="override the controllers")
    ap.add_argument("--grad-controller", choices=["mpc", "linear"], help="controller of the gradient case")
    ap.add_argument("--grad-only", action="store_true", help="only the gradient case")
    ap.add_argument("--append", action="store_true", help="append to the results file instead of replacing it")
    args = ap.parse_args(argv)
    dtype = jnp.dtype(args.dtype)
    params = TACTICAL
    n_sub = 25  # dT = 0.05 s over h = 2 ms
    batches = [4] if args.quick else [1, 64, 1024]
    controllers = [("linear", ro.LINEAR)]
    have_mpc = True
    try:
        controllers.insert(0, ("mpc", ro.mpc_controller()))
    except ImportError:
        have_mpc = False
    if args.quick:
        controllers = [c for c in controllers if c[0] == "linear"]
    if args.batches:
        batches = args.batches
    run_ctrl = [c for c in controllers if not args.controllers or c[0] in args.controllers]
    lines = []
    mach = machine()
    for B in [] if args.grad_only else batches:
        n_mpc = 2 if args.quick else (10 if B <= 64 else 4)  # batch 1024 x MPC: ~seconds per MPC step on 2 cores
        plant, path, X0 = setup(B, dtype, params)
        c_raw, t_raw = raw_mjx(plant, X0, n_sub)  # n_sub steps at batch B
        t_mjx = t_raw / n_sub
        res = {}
        for name, ctrl in run_ctrl:
            res[name] = closed_loop(params, path, X0, plant, ctrl, n_mpc, reps=2 if B <= 64 else 1)
        t_lin = res["linear"][1] / n_mpc if "linear" in res else float("nan")  # per MPC interval
        for name, _ in run_ctrl:
            c_cl, t_cl, it_loop = res[name]
            t_int = t_cl / n_mpc  # closed loop, per MPC interval (n_sub physics steps)
            case = {"batch": B, "controller": name, "dtype": args.dtype, "n_sub": n_sub, "n_mpc": n_mpc,
                    "polytope": "box", "plant": "mjx"}
            line = {
                "bench": "rollouts",
                "case": case,
                "ours_ms": 1e3 * t_int,
                "peers_ms": {"mjx_raw": 1e3 * t_raw},
                "ratio": {"mjx_raw": t_int / t_raw},
                "steps_per_s": B * n_sub / t_int,
                "mjx_raw_steps_per_s": B * n_sub / t_raw,
                "compile_s": {"closed_loop": c_cl, "mjx_raw": c_raw},
                "machine": mach,
            }
            if name == "mpc":
                c_m, t_m, iters = mpc_solve(params, path, X0, plant)
                implied = t_m + n_sub * t_mjx
                line["peers_ms"]["mpc_solve"] = 1e3 * t_m
                line["peers_ms"]["implied"] = 1e3 * implied
                line["ratio"]["implied"] = t_int / implied
                line["rate_vs_implied"] = implied / t_int  # target >= 2/3
                line["mpc_iterations_median"] = {"separate": iters, "in_loop": it_loop}
                # the separate solve starts from hover; the loop's problems need more iterations: scale the
                # solve time by the iteration ratio for a like-for-like implied rate
                implied_adj = t_m * it_loop / max(iters, 1.0) + n_sub * t_mjx
                line["peers_ms"]["implied_iteration_adjusted"] = 1e3 * implied_adj
                line["rate_vs_implied_iteration_adjusted"] = implied_adj / t_int
                line["split"] = {
                    "controller_share_separate": t_m / implied,
                    "controller_share_in_loop": max(t_int - t_lin, 0.0) / t_int,
                }
                line["compile_s"]["mpc_solve"] = c_m
            lines.append(line)
            print(json.dumps(line), flush=True)
    # the cost of one gradient (B = 1, the first controller)
    name, ctrl = controllers[0]
    if args.grad_controller:
        name, ctrl = next(c for c in controllers if c[0] == args.grad_controller)
    plant, path, X0 = setup(1, dtype, params)
    plant_kind = "mjx"
    if args.quick:  # the MJX gradient alone compiles for ~1 min on a 2-core CPU
        plant, plant_kind = quad.rigid_plant(params.vehicle, dtype=dtype), "rigid"
    n_mpc = 2 if args.quick else 10
    cf, tf, cg, tg, pname, gval = gradient_cost(params, path, X0, plant, ctrl, n_mpc)
    line = {
        "bench": "rollouts",
        "case": {"batch": 1, "controller": name, "dtype": args.dtype, "n_sub": n_sub, "n_mpc": n_mpc,
                 "what": f"value_and_grad wrt {pname} of a tracking loss", "plant": plant_kind},
        "grad": gval,
        "ours_ms": 1e3 * tg,
        "peers_ms": {"forward": 1e3 * tf},
        "ratio": {"forward": tg / tf},
        "compile_s": {"grad": cg, "forward": cf},
        "machine": mach,
    }
    lines.append(line)
    print(json.dumps(line), flush=True)
    if not args.quick:
        RESULTS.parent.mkdir(parents=True, exist_ok=True)
        with RESULTS.open("a" if args.append else "w") as fh:
            fh.write("".join(json.dumps(x) + "\n" for x in lines))
    if not have_mpc:
        print(json.dumps({"bench": "rollouts", "note": "jaxguide.mpc not available: linear controller only"}))


if __name__ == "__main__":
    main()
