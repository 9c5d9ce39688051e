"""Sharded parameter sweeps: throughput of ``tuning.sweep.sweep`` on 1, 2, 4, 8 devices of one host.

A sweep of ``--members`` parameter sets (TACTICAL with mu13, mu14, nu_dis and q_psi drawn uniformly within
+-20% of the preset, seeded) over one high-bay case (``--steps`` MPC steps of MJX each, 25 physics steps per
MPC step), with a fixed chunk per device (``--chunk-per-device``; the chunk is that times the device count, so
every device always holds the same number of members).  For each device count n (the first n local devices):
a warm-up sweep of one chunk compiles (its wall time is the compile time), then the whole sweep is timed.

One JSON line per device count: rollouts/s, MPC solves/s and physics steps/s (members x steps and x 25 per
second of wall time), the scaling efficiency (throughput / (n x the 1-device throughput)), per-device peak
memory (``Device.memory_stats()``, GPU only), compile time, and the final states against the 1-device run
(``bitwise_equal`` and the max absolute difference of every member's MPC-rate state trajectory).

``--quick`` (CI): 4 forced host CPU devices (``--xla_force_host_platform_device_count=4``), 16 members,
2 per device, 2 MPC steps, device counts 1, 2 and 4, the box polytope: a check that sharding runs and agrees,
not a measurement (the host devices share the same cores).  The full run (65,536 members, 4,096 per device,
20 MPC steps, float32) is for a host with several GPUs; ``--dtype float32`` runs with ``jax_enable_x64`` off.

    python benchmarks/sweep_scaling.py [--quick] [--members M] [--chunk-per-device C] [--steps S]
        [--devices 1 2 4 8] [--dtype float32|float64] [--corridors box|bubble_bath] [--out FILE]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

RESULTS = Path(__file__).parent / "results" / "sweep_scaling.jsonl"
# run as a script, this folder is sys.path[0], and benchmarks/tuning.py would shadow the package ``tuning``
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).resolve().parent]


def _args(argv):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--members", type=int, default=65536)
    ap.add_argument("--chunk-per-device", type=int, default=4096)
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--devices", type=int, nargs="+", default=[1, 2, 4, 8])
    ap.add_argument("--dtype", default="float32", choices=["float32", "float64"])
    ap.add_argument("--corridors", default="box", choices=["box", "bubble_bath"])
    ap.add_argument("--repeats", type=int, default=1, help="timed sweeps per device count (median reported)")
    ap.add_argument("--out", type=Path, default=None, help=f"append the lines here (full run default {RESULTS})")
    a = ap.parse_args(argv)
    if a.quick:
        a.members, a.chunk_per_device, a.steps, a.devices, a.dtype = 16, 2, 2, [1, 2, 4], "float64"
    if min(a.members, a.chunk_per_device, a.steps, min(a.devices)) < 1:
        ap.error("--members, --chunk-per-device, --steps and --devices must be >= 1")
    return a


def main(argv=None):
    a = _args(argv)
    if a.quick and "jax" not in sys.modules:  # forced host devices: before jax is imported
        os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=4")
        os.environ.setdefault("JAX_PLATFORMS", "cpu")
    import jax
    import numpy as np

    jax.config.update("jax_enable_x64", a.dtype == "float64")
    import jaxguide as jg
    from tuning.cases import case_set
    from tuning.sweep import sweep

    devs = jax.local_devices()
    counts = [n for n in a.devices if n <= len(devs)]
    skipped = [n for n in a.devices if n > len(devs)]
    machine = (f"{devs[0].device_kind} x{len(devs)} ({devs[0].platform}), {os.cpu_count()}-core "
               f"{platform.machine()}, jax {jax.__version__}")
    rng = np.random.default_rng(0)
    g = jg.TACTICAL.guidance
    draw = lambda v: float(v) * rng.uniform(0.8, 1.2)
    members = [jg.TACTICAL.replace(mu13=draw(g.mu13), mu14=draw(g.mu14), nu_dis=min(draw(g.nu_dis), 0.99),
                                   q_psi=draw(g.q_psi)) for _ in range(a.members)]
    cases = case_set("high_bay", jg.TACTICAL, n_noise=1, steps=a.steps)
    out = a.out or (None if a.quick else RESULTS)
    if out is not None:
        out.parent.mkdir(parents=True, exist_ok=True)
    base, ref_x, diffs = None, None, []
    for n in counts:
        chunk = a.chunk_per_device * n
        sub = devs[:n]
        t0 = time.perf_counter()
        sweep(members[:chunk], cases, chunk=chunk, progress=False, corridors=a.corridors, devices=sub)
        compile_s = time.perf_counter() - t0
        walls, res = [], None
        for _ in range(a.repeats):
            t0 = time.perf_counter()
            res = sweep(members, cases, chunk=chunk, progress=not a.quick, corridors=a.corridors, devices=sub,
                        keep_states=True)
            walls.append(time.perf_counter() - t0)
        wall = float(np.median(walls))
        thr = len(members) / wall
        x = np.stack([res.info["x"][(i, 0)] for i in range(len(members))])
        if base is None:
            base, ref_x = thr / n, x
        mem = [d.memory_stats() or {} for d in sub]
        line = {
            "bench": "sweep_scaling",
            "case": {"devices": n, "members": len(members), "chunk_per_device": a.chunk_per_device, "chunk": chunk,
                     "mpc_steps": a.steps, "n_sub": 25, "dtype": a.dtype, "corridors": a.corridors,
                     "cases": 1, "repeats": a.repeats, "quick": a.quick},
            "wall_s": wall, "wall_s_all": walls, "compile_s": compile_s, "compiles": res.compiles,
            "rollouts_per_s": thr, "solves_per_s": thr * a.steps, "physics_steps_per_s": thr * a.steps * 25,
            "efficiency": thr / (n * base),
            "peak_bytes_per_device": [m.get("peak_bytes_in_use") for m in mem],
            "bitwise_equal_to_1_device": bool(np.array_equal(x, ref_x)),
            "max_abs_diff_to_1_device": float(np.max(np.abs(x - ref_x))),
            "finite": bool(np.all(np.isfinite(x))),
            "machine": machine, "load_avg_1min": os.getloadavg()[0],
        }  # fmt: skip
        diffs.append(line["max_abs_diff_to_1_device"])
        print(json.dumps(line), flush=True)
        if out is not None:
            with out.open("a") as fh:
                fh.write(json.dumps(line) + "\n")
    if skipped:
        print(json.dumps({"bench": "sweep_scaling", "skipped_device_counts": skipped,
                          "why": f"{len(devs)} local device(s)", "machine": machine}))
    if a.quick:  # the check CI relies on: sharding runs and agrees with one device (float64)
        assert counts == [1, 2, 4], counts
        assert max(diffs) <= 1e-9, diffs
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
