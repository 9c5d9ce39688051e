"""Calibration of the front door's work figure (CostModel(clock="work")): CPU ms against counts.

On the benchmark maps (office, random300k and their small variants; ``--quick``: the small office) and both presets, a
:class:`~jaxguide.planning.Replanner` replans after a sequence of map changes (3^3-voxel cubes on the
current path, as in ``planners.py``, accumulating in one World; every third step the UAV also moves
3 voxels along its path), its choice forced at random (half repairs, half fresh A*), so that repairs
follow both local World updates (their install compares only the changed voxels) and several Worlds
gone by (it compares the whole grid).  Every replan's CPU ms (``time.process_time``) is logged with
its counts (expanded, changed, compared, voxels), and per way a least-squares fit (of the
relative error, non-negative) gives ms per unit:

* repair: ms ~ a * expanded + b * changed + c * compared + d (per call: path extraction, the start),
* fresh:  ms ~ a * expanded + c * voxels (the weight pass over the whole grid; changed = 0) + d.

One JSON line per way with the coefficients, the relative residuals' quantiles and the data's
count; ``results/replan_work.jsonl`` (not with ``--quick``, which runs in < 60 s).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path as FsPath

import numpy as np
from scipy.optimize import nnls

sys.path.insert(0, str(FsPath(__file__).resolve().parents[1]))  # `python benchmarks/replan_work.py` from a clone

import jaxguide  # noqa: E402
from benchmarks.planners import PRESETS, machine, obstacle_cubes, warmup  # noqa: E402
from jaxguide.planning import CostModel, PlanningError, Replanner  # noqa: E402
from sims import scenarios  # noqa: E402

RESULTS = FsPath(__file__).resolve().parent / "results"
TERMS = {"repair": ("expanded", "changed", "compared", "call"), "fresh": ("expanded", "voxels", "call")}


def collect(name, m, start, goal, steps, seqs, rng) -> list[dict]:
    """The logged replans (choice, ms and counts) of ``seqs`` change sequences of ``steps`` each."""
    vox = np.asarray(m.voxel, float)
    rows = []
    for pname, p in PRESETS.items():
        uav_len = 2.0 * float(p.vehicle.radius)
        world0 = jaxguide.World.from_map(m, p)
        world0.host_field()
        for _ in range(seqs):
            model = CostModel(clock="ms")
            rp = Replanner(world0, start, goal, p, model=model, throw=False)
            path = rp.plan()
            O = np.asarray(world0.O).copy()
            r = np.asarray(start, float)
            for k in range(steps):
                if not len(path) or len(path) < 8:
                    break
                cubes, _n = obstacle_cubes(rng, path.indices, int(rng.integers(0, 4)), vox, m.shape,
                                           path.indices[0], path.indices[-1], uav_len)
                if len(cubes):
                    O[tuple(cubes.T)] = True
                w = rp.world.update(occupied_new=O)
                w.host_field()
                model.force = ("repair", "fresh")[int(rng.integers(0, 2))]
                if k % 3 == 2:
                    r = np.asarray(path.indices[3], float) * vox + np.asarray(m.origin, float)
                try:
                    path = rp.update(w, start=r if k % 3 == 2 else None)
                except PlanningError:
                    break
                e = rp.log[-1]
                if np.isfinite(path.cost):
                    rows.append({"map": name, "preset": pname, **{k2: e[k2] for k2 in
                                 ("choice", "ms", "expanded", "changed", "compared", "voxels")}})
    return rows


def fit(rows, way) -> dict:
    """Non-negative least squares of the relative error (rows weighted 1 / ms: the choice compares
    ratios) of ms on the way's counts (the counts are correlated: more changes, more expansions; an
    unconstrained fit gave changed a small negative weight); rows predicted off by more than 2x (a
    kernel's first call, a lost core) are dropped and the fit repeated (3 rounds)."""
    r = [dict(x, call=1) for x in rows if x["choice"] == way]
    X = np.array([[x[t] for t in TERMS[way]] for x in r], float)
    y = np.array([x["ms"] for x in r])
    keep = np.ones(len(y), bool)
    for _ in range(3):
        coef = nnls(X[keep] / y[keep, None], np.ones(keep.sum()))[0]
        rel = (X @ coef - y) / y
        keep = np.abs(np.log(np.maximum(X @ coef, 1e-9) / y)) <= np.log(2.0)
    per_map = {m: np.quantile(rel[keep & np.array([x["map"] == m for x in r])], [0.1, 0.5, 0.9]).tolist()
               for m in dict.fromkeys(x["map"] for x in r)}
    return {"bench": "replan_work", "way": way, "n": len(r), "dropped": int((~keep).sum()),
            "dropped_ms": sorted(y[~keep].tolist()),
            "coef_ms_per_unit": dict(zip(TERMS[way], coef.tolist(), strict=True)),
            "ms_quantiles_10_50_90": np.quantile(y[keep], [0.1, 0.5, 0.9]).tolist(),
            "rel_residual_quantiles_10_25_50_75_90": np.quantile(rel[keep], [0.1, 0.25, 0.5, 0.75, 0.9]).tolist(),
            "rel_residual_quantiles_10_50_90_per_map": per_map,
            "counts_median": {t: float(np.median(X[keep, i])) for i, t in enumerate(TERMS[way])},
            "machine": machine(), "loadavg": list(os.getloadavg())}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="small maps, few steps (< 60 s, no files)")
    ap.add_argument("--rows", default=None, help="also write the raw rows (JSON lines) to this file")
    args = ap.parse_args(argv)
    warmup()
    rng = np.random.default_rng(0)
    if args.quick:
        maps, steps, seqs = [("office_small", scenarios.office(small=True))], 9, 2
    else:
        maps = [("office", scenarios.office()), ("random300k", scenarios.random_cubes(0)),
                ("office_small", scenarios.office(small=True)), ("random_small", scenarios.random_cubes(0, small=True))]
        steps, seqs = 24, 3
    # the first calls of some kernels (the local install, re-keying) load or compile them: discarded
    warm = scenarios.office(small=True)
    collect("warm", warm.map.replace(explored=np.ones(warm.map.shape, bool)), warm.start, warm.goal, 6, 1, rng)
    rows = []
    for name, sc in maps:
        m = sc.map.replace(explored=np.ones(sc.map.shape, bool))
        rows += collect(name, m, sc.start, sc.goal, steps, seqs, rng)
    if args.rows:
        with open(args.rows, "w") as f:
            f.writelines(json.dumps(x) + "\n" for x in rows)
    lines = [fit(rows, way) for way in ("repair", "fresh")]
    for line in lines:
        print(json.dumps(line), flush=True)
    if not args.quick:  # the repair and fresh fits
        with open(RESULTS / "replan_work.jsonl", "w") as f:
            f.writelines(json.dumps(x) + "\n" for x in lines)
    return 0


if __name__ == "__main__":
    sys.exit(main())
