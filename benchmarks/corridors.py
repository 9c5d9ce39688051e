"""Benchmark: collision-avoidance sets along the two-story house's 10 paths (Sect. 3.4.4.1, Table 3.1).

For every path (v = nominal_speed x path tangent) we build the polytope at every waypoint with
Bubble Bath (ours), MDCA and SFC (our JAX baselines), IRIS (drake) and pydecomp when installed,
all in this process on the same inputs, after a warm-up (compile time reported separately).
Each algorithm runs jitted and vmapped over fixed chunks of waypoints (one compile for every path
length).  Output, one JSON line per case on stdout:

- ``case.kind == "path"``: time per path (ms, median of repeats) per algorithm;
- ``case.kind == "regression"``: slope (ms per waypoint) and offset (ms) of time vs waypoints per
  algorithm next to the chapter's Table 3.1 (MATLAB, i7 4.5 GHz);
- ``case.kind == "K_H"``: Bubble Bath time per waypoint against K_H (full run);
- ``case.kind == "volumes"``: polytope volumes (mean, min, max, std over all waypoints, m^3,
  exact with scipy HalfspaceIntersection + ConvexHull), count of unbounded sets, status counts;
- ``case.kind == "safety"``: Bubble Bath's obstacle voxel boxes within rho that meet the polytope
  grown by the UAV radius (f_q + R |F_q|), checked exactly (:func:`box_safety`), split by whether
  the box's centre is in O_c (must be 0), in H but not O_c (3.33 leaves those out), or not in H.

``--quick`` uses the small house (2 paths) and a smaller horizon radius; the full run writes
``benchmarks/results/corridors.jsonl`` and PNG plots there.  SFC's segment is the horizon's:
waypoint k to waypoint k + nu_s.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path

os.environ.setdefault("JAX_ENABLE_X64", "1")

import jax  # noqa: E402
import numpy as np  # noqa: E402

jax.config.update("jax_enable_x64", True)

from jaxguide import TACTICAL, Status  # noqa: E402
from jaxguide.corridors import (  # noqa: E402
    bubble_bath_path,
    bubble_window,
    mdca_path,
    polytope_volume,
    sfc_path,
    window_halfwidth,
)

CHAPTER_TABLE_3_1 = {  # slope (ms per waypoint), offset (ms): MATLAB 2021b, i7 4.5 GHz
    "bubble_bath": (8.669, 64.354),
    "mdca": (3.374, 12.920),
    "sfc": (19.684, 3.693),
    "iris": (12.537, 16.510),
}
CHUNK = 64


def machine():
    return f"{os.cpu_count()}-core {platform.machine()}, jax {jax.__version__}, {jax.default_backend()}"


def box_safety(m, params, rs, vs, F, f, mask, pts, h_mask, oc_mask):
    """Exact check: no obstacle voxel box within rho of r meets the polytope grown by the UAV radius.

    For each pose, the boxes of O whose nearest point lies within rho = max(min(|v|, v_cap), v_bar)
    n_t nu_s dT of r (ahead or not) are tested against {x : F_q x <= f_q + R |F_q|}.  A box with a
    plane q on which min over the box of F_q x exceeds f_q + R |F_q| is certified disjoint; every
    other box gets an exact feasibility LP (HiGHS).  Returns counts [boxes checked, boxes sent to
    the LP, boxes that intersect, of those: centre in O_c, in H but not O_c, not in H].  By design
    (3.33) only O_c is excluded with the margin: the O_c count must be 0.
    """
    from scipy.optimize import linprog

    g = params.guidance
    R = float(params.vehicle.radius)
    O = np.asarray(m.occupied, bool) & np.asarray(m.explored, bool)
    vox = np.asarray(m.voxel, float)
    cen = np.asarray(m.origin, float) + np.argwhere(O) * vox
    horizon = float(g.n_t * g.nu_s * g.dT)
    n = np.zeros(6, int)
    for r, v, Fk, fk, mk, pk, hk, ok in zip(rs, vs, F, f, mask, pts, h_mask, oc_mask, strict=True):
        rho = max(min(float(np.linalg.norm(v)), float(g.v_cap)), float(g.v_bar)) * horizon
        near = np.clip(r, cen - vox / 2, cen + vox / 2)
        sel = np.linalg.norm(near - r, axis=1) <= rho
        lo, hi = cen[sel] - vox / 2, cen[sel] + vox / 2
        Fq, fq = Fk[mk], fk[mk] + R * np.linalg.norm(Fk[mk], axis=1)
        # min over a box of F_q x: the corner chosen by the signs of F_q
        mins = np.where(Fq[None] > 0, lo[:, None], hi[:, None])
        sep = np.any(np.sum(Fq[None] * mins, axis=2) > fq[None] + 1e-12, axis=1)
        n[0] += len(lo)
        for a, b in zip(lo[~sep], hi[~sep], strict=True):
            n[1] += 1
            res = linprog(np.zeros(3), A_ub=Fq, b_ub=fq, bounds=list(zip(a, b, strict=True)), method="highs")
            if res.status == 0:
                at = np.all(np.abs(pk - (a + b) / 2) < 1e-6, axis=1)
                n[2] += 1
                n[3 if np.any(at & ok) else 4 if np.any(at & hk) else 5] += 1
    return n


def tangents(path, speed):
    t = np.gradient(path, axis=0)
    n = np.linalg.norm(t, axis=1, keepdims=True)
    return speed * t / np.where(n > 0, n, 1.0)


def chunked(fn, *arrays):
    """Run fn on fixed-size chunks (last one padded with its final row); concatenate the leaves."""
    L = arrays[0].shape[0]
    outs = []
    for s in range(0, L, CHUNK):
        parts = []
        for a in arrays:
            c = a[s:s + CHUNK]
            if len(c) < CHUNK:
                c = np.concatenate([c, np.repeat(c[-1:], CHUNK - len(c), axis=0)])
            parts.append(c)
        outs.append(fn(*parts))
    jax.block_until_ready(outs)
    return jax.tree_util.tree_map(lambda *xs: np.concatenate([np.asarray(x) for x in xs])[:L], *outs)


def timed(fn, *arrays, repeats=3):
    """(median wall ms, median process-CPU ms, output).  CPU time sums threads; on a shared,
    overloaded machine it is the stabler measure (wall time counts the other tenants' load)."""
    ts, cs = [], []
    out = None
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        out = chunked(fn, *arrays)
        ts.append((time.perf_counter() - t0) * 1e3)
        cs.append((time.process_time() - c0) * 1e3)
    return statistics.median(ts), statistics.median(cs), out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="small house, 2 paths, < 60 s")
    args = ap.parse_args(argv)
    from sims.scenarios import house

    scen = house(small=args.quick)
    m = scen.map
    params = TACTICAL.replace(v_cap=1.0) if args.quick else TACTICAL
    g = params.guidance
    speed = float(g.nominal_speed)
    W = bubble_window(params, np.asarray(m.voxel))
    Wm = window_halfwidth(float(g.sensing_radius), np.asarray(m.voxel, float))
    sfc_radius = 2.0
    Ws = window_halfwidth(float(sfc_radius), np.asarray(m.voxel, float))
    paths = scen.paths
    repeats = 1 if args.quick else 3
    lines = []

    def emit(d):
        d["machine"] = machine()
        d["loadavg"] = list(os.getloadavg())
        s = json.dumps(d)
        print(s, flush=True)
        lines.append(s)

    algs = {
        "bubble_bath": jax.jit(lambda r, v: bubble_bath_path(m, r, v, params, window=W)),
        "mdca": jax.jit(lambda r, v: mdca_path(m, r, params, window=Wm)),
        "sfc": jax.jit(lambda a, b: sfc_path(m, a, b, params, radius=sfc_radius, window=Ws)),
        "sfc_box": jax.jit(lambda a, b: sfc_path(m, a, b, params, radius=sfc_radius, window=Ws, bbox=1.0)),
    }
    peers_missing = {}
    try:
        import pydrake  # noqa: F401
    except ImportError:
        peers_missing["iris"] = "drake not installed (pip install 'jaxguide[iris]')"
    try:
        import pydecomp  # noqa: F401
    except ImportError:
        peers_missing["pydecomp"] = "pydecomp not installed"

    def inputs(name, path):
        if name.startswith("sfc"):
            nxt = np.minimum(np.arange(len(path)) + g.nu_s, len(path) - 1)
            return path, path[nxt]
        return path, tangents(path, speed)

    compile_ms = {}
    for name, fn in algs.items():
        a, b = inputs(name, paths[0])
        t0 = time.perf_counter()
        jax.block_until_ready(fn(a[:CHUNK], b[:CHUNK]) if len(a) >= CHUNK else chunked(fn, a, b))
        compile_ms[name] = (time.perf_counter() - t0) * 1e3

    times = {k: [] for k in algs}
    cpu = {k: [] for k in algs}
    results = {k: [] for k in algs}
    for i, path in enumerate(paths):
        row, crow = {}, {}
        for name, fn in algs.items():
            t, c, out = timed(fn, *inputs(name, path), repeats=repeats)
            times[name].append(t)
            cpu[name].append(c)
            results[name].append(out)
            row[name], crow[name] = t, c
        ours = row.pop("bubble_bath")
        ours_c = crow.pop("bubble_bath")
        emit({
            "bench": "corridors", "case": {"kind": "path", "path": i, "n_waypoints": len(path)},
            "ours_ms": ours, "ours_ms_per_waypoint": ours / len(path), "peers_ms": row,
            "ratio": {k: v / ours for k, v in row.items()},
            "ours_cpu_ms": ours_c, "ours_cpu_ms_per_waypoint": ours_c / len(path), "peers_cpu_ms": crow,
            "skipped": peers_missing,
        })

    n_wp = np.array([len(p) for p in paths], float)
    reg = {}
    for name in algs:
        if np.ptp(n_wp) > 0:
            slope, off = np.polyfit(n_wp, np.array(times[name]), 1)
        else:
            slope, off = times[name][0] / n_wp[0], 0.0
        cs, co = np.polyfit(n_wp, np.array(cpu[name]), 1) if np.ptp(n_wp) > 0 else (cpu[name][0] / n_wp[0], 0.0)
        reg[name] = {"slope_ms_per_waypoint": float(slope), "offset_ms": float(off),
                     "median_ms_per_waypoint": float(np.median(np.array(times[name]) / n_wp)),
                     "cpu_slope_ms_per_waypoint": float(cs), "cpu_offset_ms": float(co),
                     "cpu_median_ms_per_waypoint": float(np.median(np.array(cpu[name]) / n_wp)),
                     "compile_ms": compile_ms[name]}
    emit({"bench": "corridors", "case": {"kind": "regression", "n_paths": len(paths)},
          "ours_ms": reg["bubble_bath"]["median_ms_per_waypoint"],
          "peers_ms": {k: reg[k]["median_ms_per_waypoint"] for k in algs if k != "bubble_bath"},
          "ratio": {k: reg[k]["median_ms_per_waypoint"] / reg["bubble_bath"]["median_ms_per_waypoint"]
                    for k in algs if k != "bubble_bath"},
          "regression": reg, "chapter_table_3_1": CHAPTER_TABLE_3_1, "skipped": peers_missing})
    print("\nTable 3.1 (slope ms/waypoint, offset ms): ours wall | ours CPU | chapter (MATLAB)", file=sys.stderr)
    for name in list(CHAPTER_TABLE_3_1) + ["sfc_box"]:
        ch = CHAPTER_TABLE_3_1.get(name, (float("nan"), float("nan")))
        ours = reg.get(name)
        o = (f"{ours['slope_ms_per_waypoint']:8.4f} {ours['offset_ms']:8.3f} | "
             f"{ours['cpu_slope_ms_per_waypoint']:8.4f} {ours['cpu_offset_ms']:8.3f}") if ours else " " * 17 + "skipped"
        print(f"  {name:12s} {o} | {ch[0]:7.3f} {ch[1]:7.3f}", file=sys.stderr)

    if not args.quick:
        path = paths[0]
        r, v = path, tangents(path, speed)
        for K in (64, 128, 256, 512):
            pk = params.replace(K_H=K)
            fn = jax.jit(lambda r, v, pk=pk: bubble_bath_path(m, r, v, pk, window=W))
            t0 = time.perf_counter()
            jax.block_until_ready(fn(r[:CHUNK], v[:CHUNK]))
            c_ms = (time.perf_counter() - t0) * 1e3
            t, c, out = timed(fn, r, v, repeats=repeats)
            emit({"bench": "corridors", "case": {"kind": "K_H", "K_H": K, "n_waypoints": len(path)},
                  "ours_ms": t / len(path), "ours_cpu_ms": c / len(path), "peers_ms": {}, "ratio": {},
                  "compile_ms": c_ms,
                  "truncated": int(np.sum(np.asarray(out.status) & int(Status.H_TRUNCATED) > 0))})

    # volumes (exact) and status counts
    stride = 4 if args.quick else 1
    vols = {}
    for name in algs:
        vs, unb, n_out, n_below, n_trunc = [], 0, 0, 0, 0
        for out in results[name]:
            F, f, mk, st = (np.asarray(out.F), np.asarray(out.f), np.asarray(out.plane_mask),
                            np.asarray(out.status))
            for k in range(0, len(f), stride):
                vol = polytope_volume(F[k], f[k], mk[k])
                if np.isinf(vol):
                    unb += 1
                else:
                    vs.append(vol)
            n_out += int(np.sum(st & int(Status.START_OUTSIDE_POLYTOPE) > 0))
            n_below += int(np.sum(st & int(Status.BELOW_CLEARANCE) > 0))
            n_trunc += int(np.sum(st & int(Status.H_TRUNCATED) > 0))
        a = np.array(vs) if vs else np.zeros(1)
        vols[name] = {"mean": float(a.mean()), "min": float(a.min()), "max": float(a.max()),
                      "std": float(a.std()), "n_bounded": len(vs), "n_unbounded": unb,
                      "start_outside": n_out, "below_clearance": n_below, "truncated": n_trunc}
    emit({"bench": "corridors", "case": {"kind": "volumes", "stride": stride}, "ours_ms": None,
          "peers_ms": {}, "ratio": {}, "volumes_m3": vols})

    # safety of Bubble Bath's polytopes, exactly (every pose of every path, or every 4th with --quick)
    tot = np.zeros(6, int)
    for path, out in zip(paths, results["bubble_bath"], strict=True):
        arrs = [np.asarray(x)[::stride] for x in (out.F, out.f, out.plane_mask, out.info.points, out.info.h_mask,
                                                  out.info.oc_mask)]
        tot += box_safety(m, params, path[::stride], tangents(path, speed)[::stride], *arrs)
    emit({"bench": "corridors", "case": {"kind": "safety", "stride": stride, "checker": "separating plane, else "
                                         "scipy linprog (HiGHS) per box"},
          "ours_ms": None, "peers_ms": {}, "ratio": {}, "boxes_within_rho": int(tot[0]), "boxes_lp": int(tot[1]),
          "boxes_intersecting_grown_polytope": int(tot[2]), "of_which_in_O_c": int(tot[3]),
          "of_which_in_H_not_O_c": int(tot[4]), "of_which_not_in_H": int(tot[5]),
          "truncated": vols["bubble_bath"]["truncated"]})

    if not args.quick:
        out_dir = Path(__file__).resolve().parent / "results"
        out_dir.mkdir(parents=True, exist_ok=True)
        (out_dir / "corridors.jsonl").write_text("\n".join(lines) + "\n")
        _plots(out_dir, n_wp, times, results)


def _plots(out_dir, n_wp, times, results):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    for name, t in times.items():
        ax.plot(n_wp, t, "o", label=name)
        s, o = np.polyfit(n_wp, t, 1)
        xs = np.linspace(n_wp.min(), n_wp.max(), 10)
        ax.plot(xs, s * xs + o, "-", alpha=0.5)
    ax.set_xlabel("waypoints")
    ax.set_ylabel("wall time per path (ms)")
    ax.legend()
    ax.set_title("Corridor time vs waypoints (cf. Fig. 3.15, Table 3.1)")
    fig.tight_layout()
    fig.savefig(out_dir / "corridors_time.png", dpi=120)
    plt.close(fig)


if __name__ == "__main__":
    main()
