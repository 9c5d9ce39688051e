"""Closed-loop rollout throughput: MPC at 20 Hz, physics (MJX) at 500 Hz, the box polytope.

For each batch size B (1, 64, 1024; ``--quick``: 4, linear controller only) and controller (the MPC of jaxguide.mpc,
and the linear pole-placement controller), in one process on the same inputs, after an ahead-of-time compile:

* ``mjx_raw``: the raw MJX step of the same model and batch (hover thrusts, one jitted scan over
  10 n_sub steps of ``vmap(mjx.step)`` returning the whole final Data; reported per n_sub steps): the
  ceiling;
* ``mpc_solve``: one batched MPC step (``jaxguide.MPC``, vmap) on the loop's first MPC inputs (from hover,
  cold: no warm start yet);
* ``closed``: the closed loop (``sims.closed_loop.ClosedLoop``), ``n_mpc`` MPC steps x n_sub physics steps in
  one jitted scan; the MPC warm-starts each solve from the previous step's (``jaxguide.MPC()``'s default).

The implied rate is B n_sub / (t_mpc + n_sub t_mjx) physics steps per second (per MPC interval: one
solve and n_sub MJX steps, measured separately); the target is closed >= 2/3 implied.  Under vmap
the interior-point while_loop runs until the batch's slowest member converges, so the MPC iteration
counts (median and batch max, separate and in the loop) are reported, and an implied rate with the
solve time scaled by the ratio of batch-max iterations.  The split of time between controller and
physics is t_mpc / t_interval (separate measurements) and, measured in the loop,
(t_closed(mpc) - t_closed(linear)) / t_closed(mpc).  Compile times (``jit(f).lower().compile()``) and
the cost of one gradient (value_and_grad of a tracking loss w.r.t. mu13 along a wall at B = 1) are
reported separately.  Times are medians over timed runs (at least 2-3, more until they total 1 s); at
B > 64 the MPC closed loop runs ``--n-mpc-large`` MPC steps once and the separate solve twice (each
case says its n_mpc and its numbers of runs).
One JSON line per case on stdout, with the 1-minute load average (the machine may be shared); a full
run also writes benchmarks/results/rollouts.jsonl (``--out``), a line as each case ends.

Usage: python benchmarks/rollouts.py [--quick] [--dtype float64|float32] [--batches B ...] [--no-grad]
"""

from __future__ import annotations

import argparse
import dataclasses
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

from jaxguide.control import Linear  # noqa: E402
from jaxguide.mpc import MPC  # noqa: E402
from jaxguide.params import TACTICAL  # noqa: E402
from jaxguide.status import ok  # noqa: E402
from jaxguide.world import World  # noqa: E402
from sims import quadcopter as quad  # noqa: E402
from sims.closed_loop import ClosedLoop, initial_state  # noqa: E402
from sims.references import reference_at  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results" / "rollouts.jsonl"
PATH = np.array([[0.2 * j, 0.0, 1.0] for j in range(8)])  # a straight 1.4 m path, 0.2 m waypoints


def machine() -> str:
    dev = jax.devices()[0]
    kind = "" if dev.platform == "cpu" else f" ({dev.device_kind})"
    return f"{os.cpu_count()}-core {platform.machine()}, jax {jax.__version__}, {dev.platform}{kind}"


def _block(x):
    return jax.block_until_ready(x)


def timed(fn, *args, reps=3, min_total=1.0, max_reps=50):
    """(compile_s, median_s, last output, runs): ahead-of-time trace + compile, then timed runs.

    Compiling ahead of time (``jit(fn).lower(*args).compile()``) measures the compile exactly and saves
    the extra run a "first call minus warm call" estimate needs (the batch-1024 MPC cases run once).
    At least ``reps`` runs, and more (up to ``max_reps``) until they total ``min_total`` seconds, so that
    millisecond cases are medians over many runs on a shared machine.
    """
    t0 = time.perf_counter()
    compiled = jax.jit(fn).lower(*args).compile()
    comp = time.perf_counter() - t0
    ts, out = [], None
    while len(ts) < max(reps, 1) or (sum(ts) < min_total and len(ts) < max_reps):
        t0 = time.perf_counter()
        out = _block(compiled(*args))
        ts.append(time.perf_counter() - t0)
    return comp, float(np.median(ts)), out, len(ts)


def setup(B, dtype, params):
    plant = quad.mjx_plant(params.vehicle, dtype=dtype)
    path = jnp.asarray(PATH, dtype)
    x0 = np.asarray(initial_state(params, path), float)
    rng = np.random.default_rng(0)
    X0 = np.tile(x0, (B, 1))
    X0[:, 0:3] += 0.02 * rng.standard_normal((B, 3))
    return plant, path, jnp.asarray(X0, dtype)


def raw_mjx(plant, X0, n_steps):
    """(compile_s, seconds per call of n_steps steps, runs): the raw batched MJX step at hover thrusts."""
    B = X0.shape[0]
    hover = float(TACTICAL.vehicle.m * TACTICAL.vehicle.g / 4)
    d0 = jax.vmap(lambda x: quad.make_data(plant.model, x))(X0)
    d0 = d0.replace(ctrl=jnp.full((B, 4), hover, d0.ctrl.dtype))
    step = jax.vmap(mjx.step, in_axes=(None, 0))

    def run(model, d):  # the whole final Data is returned: XLA may not drop any part of mjx.step
        return jax.lax.scan(lambda dd, _: (step(model, dd), None), d, None, length=n_steps)[0]

    c, t, _, n = timed(run, plant.model, d0)
    return c, t, n


def mpc_solve(params, path, X0, plant, reps=3, ctrl=None):
    """(compile_s, median_s, median and max iterations, timed runs, ok fraction): one batched MPC step from
    hover at s = 0 (the ok fraction by jaxguide.status.ok over the batch).

    Under ``vmap`` the interior-point ``while_loop`` runs until its slowest member converges, so the
    batch's time follows the max iteration count, which is reported next to the median.
    """
    from jaxguide import linearization

    box = ClosedLoop(plant, Linear(), corridors="box").reset(params, X0[0], path).box
    v = params.vehicle
    ctrl = MPC() if ctrl is None else ctrl
    state0 = ctrl.init(params, dtype=X0.dtype)

    def one(x):
        xa = jnp.concatenate([x, jnp.stack([jnp.asarray(v.m * v.g, x.dtype), jnp.zeros((), x.dtype)])])
        chi0 = linearization.chi_of_state(xa, v)
        ref, _, _ = reference_at(path, len(PATH), None, jnp.int32(0), x[5], params)
        out, _ = ctrl.step(state0, chi0, ref, box, params)
        return out.lam0, out.iterations, out.status

    c, t, out, n = timed(jax.vmap(one), X0, reps=reps)
    iters = np.asarray(out[1])
    return c, t, float(np.median(iters)), int(iters.max()), n, float(np.mean(np.asarray(ok(out[2]))))


def closed_loop(params, path, X0, plant, controller, n_mpc, reps=2):
    """(compile_s, median_s, median MPC iterations per member and step, mean over steps of the batch max,
    timed runs, fraction of member-steps whose controller status is ok (jaxguide.status.ok)).

    The batch max per MPC step is what the vmapped interior-point loop runs for.
    """
    loop = ClosedLoop(plant, controller, corridors="box")
    state = loop.reset(params, X0, path, goal_hold=math.inf, params_axis=None)  # a batch sharing params and path
    # the plant and the state are arguments (traced, as in a sweep), not compile-time constants; the state
    # is returned too, as a chunk does: discarding it would let XLA drop the parts of mjx.step that only the
    # state reads (the closed loop then ran faster than the raw MJX step)
    c, t, (_, rec), n = timed(lambda pl, st: dataclasses.replace(loop, plant=pl).run(st, n_mpc), plant, state,
                              reps=reps)
    it = np.asarray(rec.ctrl_iterations)  # [B, n_mpc]
    ok_frac = float(np.mean(np.asarray(ok(rec.ctrl_status))))
    return c, t, float(np.median(it)), float(it.max(axis=0).mean()), n, ok_frac


def wall_world(dtype):
    """A wall of O voxels at y = 1 m along the path (so r_O is unmasked on every segment and mu13 acts)."""
    from jaxguide.voxels import make_map

    occ = np.zeros((30, 15, 12), bool)
    occ[:, 10, :] = True  # y = -1 + 10 * 0.2 = 1.0 m
    w = World.from_map(make_map(occ, np.ones_like(occ), origin=(-1.0, -1.0, 0.0), voxel=0.2), TACTICAL)
    return jax.tree_util.tree_map(lambda a: a.astype(dtype) if jnp.issubdtype(a.dtype, jnp.floating) else a, w)


def gradient_cost(params, path, X0, plant, controller, n_mpc):
    """The cost of one gradient (B = 1): value_and_grad of a tracking loss through n_mpc MPC steps.

    With the MPC the parameter is mu13 (3.40), along the wall world (without a world r_O is masked and
    mu13 has no effect: the gradient would be exactly 0); the linear controller ignores mu13, so its
    gradient is taken w.r.t. the controller model's mass instead.
    """
    is_mpc = isinstance(controller, MPC)
    world = wall_world(path.dtype) if is_mpc else None
    loop = ClosedLoop(plant, controller, corridors="box")
    x0 = X0[0]
    pname = "mu13" if is_mpc else "m"

    def loss(val):
        p = params.replace(**{pname: val})
        state = loop.reset(p, x0, path, world, goal_hold=math.inf)
        _, rec = loop.run(state, n_mpc)
        return jnp.sum((rec.x[:, 0:3] - jnp.asarray(PATH[-1], x0.dtype)) ** 2)

    obj = params.guidance if pname == "mu13" else params.vehicle
    mu = jnp.asarray(float(getattr(obj, pname)), x0.dtype)
    cf, tf, _, _ = timed(loss, mu, reps=2)
    cg, tg, (_, g), _ = timed(jax.value_and_grad(loss), mu, reps=2)
    return cf, tf, cg, tg, pname, float(g)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true",
                    help="small version (< 60 s on an idle 2-core CPU): batch 4, linear, rigid-plant gradient")
    ap.add_argument("--dtype", default="float64", choices=["float64", "float32"])
    ap.add_argument("--batches", type=int, nargs="*", help="override the batch sizes")
    ap.add_argument("--controllers", nargs="*", choices=["mpc", "linear"], help="override the controllers")
    ap.add_argument("--grad-controller", choices=["mpc", "linear"], help="controller of the gradient case")
    ap.add_argument("--grad-only", action="store_true", help="only the gradient case")
    ap.add_argument("--no-grad", action="store_true", help="skip the gradient case")
    ap.add_argument("--append", action="store_true", help="append to the results file instead of replacing it")
    ap.add_argument("--out", type=Path, default=RESULTS, help="results file of a full run (default %(default)s)")
    ap.add_argument("--mpc-settings", nargs="*", default=[],
                    help="extra MPC controllers to time beside jaxguide.MPC(): JSON objects of MPC settings, e.g. "
                         "'{\"products\": \"auto\", \"batch_compact\": true}' (case name mpc+<settings>)")
    ap.add_argument("--n-mpc-large", type=int, default=4,
                    help="MPC steps of the closed-loop MPC case at batch > 64 (run once; default %(default)s)")
    args = ap.parse_args(argv)
    dtype = jnp.dtype(args.dtype)
    params = TACTICAL
    n_sub = 25  # dT = 0.05 s over h = 2 ms
    batches = [4] if args.quick else [1, 64, 1024]
    controllers = [("mpc", MPC()), ("linear", Linear())]
    for js in args.mpc_settings:
        kw = json.loads(js)
        controllers.insert(-1, ("mpc+" + ",".join(f"{k}={v}" for k, v in kw.items()), MPC(**kw)))
    if args.quick:
        controllers = [c for c in controllers if c[0] == "linear"]
    if args.batches:
        batches = args.batches
    run_ctrl = [c for c in controllers if not args.controllers or c[0].split("+")[0] in args.controllers]
    lines = []
    mach = machine()
    out = None
    if not args.quick:  # one line per case as it finishes (a run cut short keeps what it measured)
        args.out.parent.mkdir(parents=True, exist_ok=True)
        out = args.out.open("a" if args.append else "w")

    def emit(line):
        line["load_avg_1min"] = os.getloadavg()[0]  # the machine is shared: the load when the case ended
        lines.append(line)
        print(json.dumps(line), flush=True)
        if out is not None:
            out.write(json.dumps(line) + "\n")
            out.flush()

    for B in [] if args.grad_only else batches:
        large = B > 64
        plant, path, X0 = setup(B, dtype, params)
        # as many raw steps per call as the closed loop's 10 MPC intervals, so that the per-call cost of
        # returning the batch's mjx.Data is amortized alike (it dominates 25 steps at batch 1)
        n_raw_steps = n_sub * (2 if args.quick else 10)
        c_raw, t_call, n_raw = raw_mjx(plant, X0, n_raw_steps)
        t_mjx = t_call / n_raw_steps  # one batched MJX step
        t_raw = n_sub * t_mjx  # per MPC interval
        res = {}
        for name, ctrl in run_ctrl:
            # MPC steps per closed-loop call and timed repeats: batch 1024 x MPC costs seconds per MPC step
            # on 2 cores, so the large MPC case runs --n-mpc-large steps once (said in its case)
            is_mpc = name.startswith("mpc")
            n_mpc = 2 if args.quick else (10 if not large else (args.n_mpc_large if is_mpc else 4))
            reps = 1 if large else 2
            res[name] = (n_mpc,) + closed_loop(params, path, X0, plant, ctrl, n_mpc, reps=reps)
        t_lin = res["linear"][2] / res["linear"][0] if "linear" in res else float("nan")  # per MPC interval
        for name, ctrl in run_ctrl:
            n_mpc, c_cl, t_cl, it_med, it_max, reps, ok_loop = res[name]
            t_int = t_cl / n_mpc  # closed loop, per MPC interval (n_sub physics steps)
            case = {"batch": B, "controller": name, "dtype": args.dtype, "n_sub": n_sub, "n_mpc": n_mpc,
                    "reps": reps, "mjx_raw_steps": n_raw_steps, "mjx_raw_reps": n_raw, "polytope": "box",
                    "plant": "mjx"}
            line = {
                "bench": "rollouts",
                "case": case,
                "ours_ms": 1e3 * t_int,
                "peers_ms": {"mjx_raw": 1e3 * t_raw},
                "ratio": {"mjx_raw": t_int / t_raw},
                "steps_per_s": B * n_sub / t_int,
                "mjx_raw_steps_per_s": B * n_sub / t_raw,
                "compile_s": {"closed_loop": c_cl, "mjx_raw": c_raw},
                "ok_fraction": {"in_loop": ok_loop},  # controller steps with jaxguide.status.ok
                "machine": mach,
            }
            if name.startswith("mpc"):
                m_reps = 2 if large else 3
                c_m, t_m, iters, iters_max, m_n, ok_sep = mpc_solve(params, path, X0, plant, reps=m_reps, ctrl=ctrl)
                line["ok_fraction"]["separate"] = ok_sep
                case["mpc_solve_reps"] = m_n
                implied = t_m + n_sub * t_mjx
                line["peers_ms"]["mpc_solve"] = 1e3 * t_m
                line["peers_ms"]["implied"] = 1e3 * implied
                line["ratio"]["implied"] = t_int / implied
                line["rate_vs_implied"] = implied / t_int  # target >= 2/3
                line["mpc_iterations"] = {"separate_median": iters, "separate_max": iters_max,
                                          "in_loop_median": it_med, "in_loop_batch_max_mean": it_max}
                # the separate solve starts from hover; under vmap a batch runs for its slowest member's
                # iterations: scale the solve time by the ratio of batch-max iterations (loop / separate)
                # for a like-for-like implied rate
                implied_adj = t_m * it_max / max(iters_max, 1) + n_sub * t_mjx
                line["peers_ms"]["implied_iteration_adjusted"] = 1e3 * implied_adj
                line["rate_vs_implied_iteration_adjusted"] = implied_adj / t_int
                line["split"] = {
                    "controller_share_separate": t_m / implied,
                    "controller_share_in_loop": max(t_int - t_lin, 0.0) / t_int,
                }
                line["compile_s"]["mpc_solve"] = c_m
            emit(line)
    if not args.no_grad:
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
                     "what": f"value_and_grad wrt {pname} of a tracking loss", "plant": plant_kind,
                     "world": "wall at y = 1 m" if pname == "mu13" else None},
            "grad": gval,
            "ours_ms": 1e3 * tg,
            "peers_ms": {"forward": 1e3 * tf},
            "ratio": {"forward": tg / tf},
            "compile_s": {"grad": cg, "forward": cf},
            "machine": mach,
        }
        emit(line)
    if out is not None:
        out.close()


if __name__ == "__main__":
    main()
