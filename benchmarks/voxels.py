"""Benchmark: the JAX distance transform (``jaxguide.voxels.distance_transform``) against SciPy.

On the planner benchmark's maps (the 300k random map and the office, fully explored), with the
map's isotropic 0.2 m voxels (the integer path) and with anisotropic (0.2, 0.25, 0.3) m voxels (the
float path), we time, in this process and alternately, our jitted transform (after a warm-up;
compile time reported) and ``scipy.ndimage.distance_transform_edt(~O, sampling=voxel,
return_indices=True)`` (both return distances and nearest-O indices).  Medians over repeats of the
process CPU time (``time.process_time``: every thread of the process; XLA's CPU runtime may use
several) and of the wall time, with the load average (1 min) at the start of each case.  Each
case also checks the result: max |d - d_scipy| and the fraction of voxels whose nearest index
equals SciPy's (the rest are ties).

One JSON line per case on stdout; the full run writes ``benchmarks/results/voxels.jsonl``.
``--quick`` (CI) uses the small maps and 3 repeats (< 30 s).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time
from pathlib import Path

os.environ.setdefault("JAX_ENABLE_X64", "1")

import jax  # noqa: E402
import numpy as np  # noqa: E402
from scipy import ndimage  # noqa: E402

jax.config.update("jax_enable_x64", True)

from jaxguide.voxels import distance_transform  # noqa: E402
from sims import scenarios  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results"
ANISO = (0.2, 0.25, 0.3)


def machine() -> str:
    return f"{os.cpu_count()}-core {platform.machine()}, jax {jax.__version__}, {jax.default_backend()}"


def _once(f):
    c0, t0 = time.process_time(), time.perf_counter()
    jax.block_until_ready(f())
    return (time.process_time() - c0) * 1e3, (time.perf_counter() - t0) * 1e3


def compare(m, repeats):
    """Alternate ours and SciPy's ``repeats`` times: medians (cpu ms, wall ms) of each, and checks."""
    O = np.asarray(m.occupied, bool) & np.asarray(m.explored, bool)
    vox = np.asarray(m.voxel, float)
    t0 = time.perf_counter()
    res = jax.block_until_ready(distance_transform(m))
    compile_ms = (time.perf_counter() - t0) * 1e3
    ours, peer = [], []
    for _ in range(repeats):
        ours.append(_once(lambda: distance_transform(m)))
        peer.append(_once(lambda: ndimage.distance_transform_edt(~O, sampling=vox, return_indices=True)))
    d_ref, i_ref = ndimage.distance_transform_edt(~O, sampling=vox, return_indices=True)
    same = np.asarray(res.nearest) == np.moveaxis(i_ref, 0, -1)
    med = [statistics.median(x) for x in (*zip(*ours, strict=True), *zip(*peer, strict=True))]
    return med, compile_ms, float(np.max(np.abs(np.asarray(res.d2) - d_ref))), float(np.mean(np.all(same, -1)))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="small maps, 3 repeats (< 30 s, no file)")
    ap.add_argument("--repeats", type=int, default=None)
    args = ap.parse_args(argv)
    repeats = args.repeats or (3 if args.quick else 15)
    if args.quick:
        maps = [("office_small", scenarios.office(small=True).map),
                ("random_small", scenarios.random_cubes(0, small=True).map)]
    else:
        maps = [("random300k", scenarios.random_cubes(0).map), ("office", scenarios.office().map)]
    lines = []
    for name, m in maps:
        m = m.replace(explored=np.ones_like(np.asarray(m.occupied)))
        for vname, vox in (("isotropic", np.asarray(m.voxel, float)), ("anisotropic", np.asarray(ANISO))):
            mm = m.replace(voxel=vox)
            load = os.getloadavg()[0]
            (oc, ow, pc, pw), compile_ms, err, same = compare(mm, repeats)
            d = {"bench": "voxels", "case": {"kind": "distance_transform", "map": name, "shape": list(mm.shape),
                                             "voxel": vox.tolist(), "path": "integer" if vname == "isotropic" else
                                             "float", "repeats": repeats},
                 "ours_cpu_ms": oc, "ours_ms": ow, "peers_cpu_ms": {"scipy_edt": pc}, "peers_ms": {"scipy_edt": pw},
                 "ratio_cpu": oc / pc, "ratio_wall": ow / pw, "compile_ms": compile_ms,
                 "max_abs_err_m": err, "nearest_equal_scipy_frac": same, "load_avg_1min": load,
                 "machine": machine()}
            s = json.dumps(d)
            print(s, flush=True)
            lines.append(s)
    if not args.quick:
        RESULTS.mkdir(parents=True, exist_ok=True)
        (RESULTS / "voxels.jsonl").write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
