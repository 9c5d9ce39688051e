"""Benchmark: tactical A* from scratch vs LPA* / D* Lite repairs (Sect. 3.3.5), and the peers.

Protocol (Sect. 3.3.5, Figs. 3.6-3.9): on a fully explored map, plan start -> goal once; then, for
n = 0 .. 12, in each of R runs introduce n obstacles along the planned path (3 x 3 x 3-voxel cubes,
0.6 m ~ one UAV length, centred on path voxels at least one UAV length apart and at least 1.2 m
from the start and the goal), and time

* ours: ``astar`` from scratch on the new distance field (full call: weights + search), and the
  search alone on prepared weights (``astar_search``, what the peers are given);
* ``LPAStar.add_obstacles`` / ``DStarLite.add_obstacles`` on a copy of the planner that solved
  the original map (built on its ``jaxguide.World``): the World update (the local update of the
  field within its cap, issue 20), the weights of the changed voxels, the repair and the path
  extraction; and, split, ``World.update`` alone (``world_update``; ``world_update_full``: the full
  JAX transform it replaced, 1 run) and ``planner.update(world_new)`` on a prepared World
  (``*_repair_given_world``); the planners' own breakdown (``repair_breakdown_median``: World
  update, re-weighting, re-keying, search, extraction ms, changed / re-keyed / expanded nodes) and
  process CPU ms beside wall ms (``cpu_ms_median``); rows for 0-12 obstacles anywhere on the path
  and 1-12 obstacles 1.2-3 m ahead of the start (no Dijkstra / scipy peers there);
* the front door (``Replanner.update`` given the new World, its cost model learning across the
  runs of a map and preset) against a fresh ``astar`` call on the same World
  (``front_door_given_world``, ``astar_given_world``, the choices); ``--front-door-only`` runs
  just that comparison into ``results/planners_front_door.jsonl``;
* ``--astar-only``: just ``astar`` (full call), ``astar_search`` and dijkstra3d's A* on the same
  fields, in rotating order, into ``results/planners_astar.jsonl`` (issue 20's "A* search <=
  dijkstra3d's A*": process CPU medians and their ratios);
* peers on the same graph: dijkstra3d with field = kappa * v_min (inf off the graph), anisotropy =
  voxel / v_min (its edge weight is field[destination] * the neighbour distance in anisotropy
  units, so this is exactly (3.3)), in A* (``compass=True``) and plain Dijkstra mode, its
  bidirectional mode (which ignores anisotropy; labelled), and scipy's csgraph Dijkstra on our
  exact sparse graph (a subset of runs; matrix assembly not timed).

Every peer's path is re-costed with (3.3) and compared with our optimal cost.  One JSON line per
(map, preset, n); the full run writes ``benchmarks/results/planners.jsonl`` and box plots
``planners_<map>_<preset>.png`` like Figs. 3.6-3.9.  ``--quick`` runs small maps in < 60 s.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path as FsPath

import dijkstra3d
import jax
import numba
import numpy as np
from scipy import ndimage
from scipy.sparse.csgraph import dijkstra as cs_dijkstra

import jaxguide
from jaxguide.planning import (
    CostModel,
    DStarLite,
    LPAStar,
    PlanningError,
    Replanner,
    astar,
    astar_grid,
    build_grid,
    kappa,
    resolve_endpoints,
)
from jaxguide.reference import planning_numpy as ref
from jaxguide.status import ok
from sims import scenarios

RESULTS = FsPath(__file__).resolve().parent / "results"
PRESETS = {"tactical": jaxguide.TACTICAL, "reckless": jaxguide.RECKLESS}


def machine() -> str:
    try:
        from importlib.metadata import version

        d3 = version("dijkstra3d")
    except Exception:  # noqa: BLE001
        d3 = "?"
    return (f"{os.cpu_count()}-core {platform.machine()}, python {platform.python_version()}, "
            f"numba {numba.__version__}, dijkstra3d {d3}, cpu")


_CPU: dict = {}


def timed(f, *a, **k):
    """(f(*a, **k), wall ms); the process CPU ms of the same call is left in ``_CPU["last"]``."""
    c0 = time.process_time()
    t0 = time.perf_counter()
    out = f(*a, **k)
    t = (time.perf_counter() - t0) * 1e3
    _CPU["last"] = (time.process_time() - c0) * 1e3
    return out, t


def edt(O, vox):
    return ndimage.distance_transform_edt(~O, sampling=vox) if O.any() else np.full(O.shape, np.inf)


def obstacle_cubes(rng, path_idx, n, vox, shape, start_idx, goal_idx, uav_len, ahead=False):
    """n cube obstacles (3^3 voxels) centred on path voxels >= uav_len apart, >= 1.2 m from the ends.

    ``ahead``: only path voxels 1.2-3 m from the start (what the camera finds in front of the UAV).
    """
    ds = np.linalg.norm((path_idx - start_idx) * vox, axis=1)
    far = (ds >= 1.2) & (np.linalg.norm((path_idx - goal_idx) * vox, axis=1) >= 1.2)
    if ahead:
        far &= ds <= 3.0
    cand = path_idx[far]
    chosen = []
    if n == 0:
        return np.zeros((0, 3), np.int64), 0
    for i in rng.permutation(len(cand)):
        c = cand[i]
        if all(np.linalg.norm((c - q) * vox) >= uav_len for q in chosen):
            chosen.append(c)
            if len(chosen) == n:
                break
    cube = np.stack(np.meshgrid(*[np.arange(-1, 2)] * 3, indexing="ij"), -1).reshape(-1, 3)
    if not chosen:
        return np.zeros((0, 3), np.int64), 0
    vox_idx = (np.array(chosen)[:, None, :] + cube[None]).reshape(-1, 3)
    vox_idx = vox_idx[np.all((vox_idx >= 0) & (vox_idx < np.array(shape)), axis=1)]
    return np.unique(vox_idx, axis=0), len(chosen)


def d3d_cost(path, d2, vox, p, clear):
    """Cost (3.3) of a dijkstra3d path (uint32 indices -> int64 first)."""
    path = np.asarray(path, np.int64)
    if len(path) == 0:
        return np.inf
    mu6, mu7, mu8 = (float(getattr(p.guidance, k)) for k in ("mu6", "mu7", "mu8"))
    steps = np.linalg.norm(np.diff(path, axis=0) * vox, axis=1)
    dd = d2[tuple(path[1:].T)]
    k = np.where(dd > clear, kappa(dd, mu6, mu7, mu8), np.inf)
    return float(np.sum(k * steps))


def stats(x):
    x = np.asarray([v for v in x if np.isfinite(v)], float)
    if len(x) == 0:
        return dict(median=None, mean=None, std=None)
    return dict(median=float(np.median(x)), mean=float(np.mean(x)), std=float(np.std(x)))


def warmup():
    """Load / compile the numba kernels on a tiny problem; returns seconds."""
    t0 = time.perf_counter()
    d2 = np.full((12, 8, 8), np.inf)
    d2[6, 4, 4] = 0.0
    d2 = edt(d2 == 0.0, np.full(3, 0.2))
    a, b = (0.2, 0.8, 0.8), (2.0, 0.8, 0.8)
    astar(d2, a, b, jaxguide.TACTICAL)
    for cls in (LPAStar, DStarLite):
        pl = cls(d2, a, b, jaxguide.TACTICAL)
        pl.plan()
        pl.add_obstacles([[6, 2, 2]])
    return time.perf_counter() - t0


def run_map(name, m, start, goal, ns, ahead_ns, runs, scipy_runs, d3_dijkstra_runs, seed, out_lines, times_by,
            sink=None):
    vox = np.asarray(m.voxel, float)
    O0 = np.asarray(m.occupied, bool) & np.asarray(m.explored, bool)
    vmin = float(vox.min())
    aniso = tuple(float(v) for v in vox / vmin)
    for pname, p in PRESETS.items():
        clear = jaxguide.clearance(p)
        mus = tuple(float(getattr(p.guidance, q)) for q in ("mu6", "mu7", "mu8"))
        uav_len = 2.0 * float(p.vehicle.radius)
        world0 = jaxguide.World.from_map(m, p)
        world0.host_field()
        lpa0, t_lpa_init = timed(lambda: LPAStar(world0, start, goal, p))  # noqa: B023
        base, t_lpa_plan = timed(lpa0.plan)
        ds0 = DStarLite(world0, start, goal, p)
        _, t_ds_plan = timed(ds0.plan)
        fd0 = Replanner(world0, start, goal, p, model=CostModel())  # the front door; its cost model learns
        fd0.plan()  # across the runs and cases of this map and preset
        si, ti = base.indices[0], base.indices[-1]
        rng = np.random.default_rng(seed)
        for n in [("anywhere", k) for k in ns] + [("ahead", k) for k in ahead_ns]:
            ahead = n[0] == "ahead"
            nn = n[1]
            T = {k: [] for k in ("astar", "astar_search", "lpastar_repair", "dstar_lite_repair", "world_update",
                                 "world_update_full", "lpastar_repair_given_world", "dstar_lite_repair_given_world",
                                 "front_door_given_world", "astar_given_world", "d3d_astar", "d3d_dijkstra",
                                 "d3d_bidirectional", "scipy_dijkstra")}
            choices = []
            C = {k: [] for k in ("astar_search", "front_door_given_world", "astar_given_world", "dstar_lite_repair",
                                 "dstar_lite_repair_given_world", "lpastar_repair_given_world", "world_update",
                                 "d3d_astar")}
            B = {}  # the planners' own breakdown of a repair (planner.timing)
            d3_runs, sp_runs = (0, 0) if ahead else (d3_dijkstra_runs, scipy_runs)
            diff = {k: [] for k in ("d3d_astar", "d3d_dijkstra", "d3d_bidirectional", "scipy_dijkstra",
                                    "lpastar", "dstar_lite", "front_door")}
            expanded = {k: [] for k in ("astar", "lpastar", "dstar_lite")}
            placed = []
            for r in range(runs):
                cubes, k = obstacle_cubes(rng, base.indices, nn, vox, m.shape, si, ti, uav_len, ahead)
                placed.append(k)
                O = O0.copy()
                if len(cubes):
                    O[tuple(cubes.T)] = True
                d2 = edt(O, vox)  # the full d2 is maintained elsewhere (voxels); not timed
                try:
                    pa, t = timed(astar, d2, start, goal, p)
                except PlanningError:
                    continue
                T["astar"].append(t)
                expanded["astar"].append(pa.expanded)
                grid = build_grid(d2, O, vox, np.asarray(m.origin, float), p)
                s, tt, st = resolve_endpoints(grid, start, goal)
                _, t = timed(astar_grid, grid, s, tt, st)
                T["astar_search"].append(t)
                C["astar_search"].append(_CPU["last"])
                lpa, ds = lpa0.copy(), ds0.copy()
                pl, t = timed(lpa.add_obstacles, cubes)
                T["lpastar_repair"].append(t)
                for key, v in lpa.timing.items():
                    B.setdefault(f"lpastar.{key}", []).append(v)
                expanded["lpastar"].append(pl.expanded)
                diff["lpastar"].append(abs(pl.cost - pa.cost) / pa.cost)
                pd, t = timed(ds.add_obstacles, cubes)
                T["dstar_lite_repair"].append(t)
                C["dstar_lite_repair"].append(_CPU["last"])
                for key, v in ds.timing.items():
                    B.setdefault(f"dstar_lite.{key}", []).append(v)
                expanded["dstar_lite"].append(pd.expanded)
                diff["dstar_lite"].append(abs(pd.cost - pa.cost) / pa.cost)
                wn, t = timed(lambda: jax.block_until_ready(world0.update(occupied_new=O)))  # noqa: B023
                T["world_update"].append(t)
                C["world_update"].append(_CPU["last"])
                if r < 1:  # before: the full transform of the whole map (cap = inf)
                    _, t = timed(lambda: jax.block_until_ready(world0.update(occupied_new=O, cap=np.inf)))  # noqa: B023
                    T["world_update_full"].append(t)
                lc = lpa0.copy()  # the copy is made before the clock starts
                _, t = timed(lc.update, wn)
                T["lpastar_repair_given_world"].append(t)
                C["lpastar_repair_given_world"].append(_CPU["last"])
                dc = ds0.copy()
                _, t = timed(dc.update, wn)
                T["dstar_lite_repair_given_world"].append(t)
                C["dstar_lite_repair_given_world"].append(_CPU["last"])
                # the front door vs a fresh A* full call, both given the new World
                _, t = timed(astar, wn, start, goal, p)
                T["astar_given_world"].append(t)
                C["astar_given_world"].append(_CPU["last"])
                fd = fd0.copy()
                pf, t = timed(fd.update, wn)
                T["front_door_given_world"].append(t)
                C["front_door_given_world"].append(_CPU["last"])
                choices.append(fd.log[-1]["choice"])
                diff["front_door"].append(abs(pf.cost - pa.cost) / pa.cost)
                kap = np.where(d2 > clear, kappa(d2, *mus), np.inf)
                field = kap * vmin
                s3, t3 = tuple(int(i) for i in pa.indices[0]), tuple(int(i) for i in pa.indices[-1])
                path3, t = timed(dijkstra3d.dijkstra, field, s3, t3, connectivity=26, compass=True, anisotropy=aniso)
                T["d3d_astar"].append(t)
                C["d3d_astar"].append(_CPU["last"])
                diff["d3d_astar"].append((d3d_cost(path3, d2, vox, p, clear) - pa.cost) / pa.cost)
                if r < d3_runs:
                    path3, t = timed(dijkstra3d.dijkstra, field, s3, t3, connectivity=26, anisotropy=aniso)
                    T["d3d_dijkstra"].append(t)
                    diff["d3d_dijkstra"].append((d3d_cost(path3, d2, vox, p, clear) - pa.cost) / pa.cost)
                    path3, t = timed(dijkstra3d.dijkstra, field, s3, t3, connectivity=26, bidirectional=True)
                    T["d3d_bidirectional"].append(t)
                    diff["d3d_bidirectional"].append((d3d_cost(path3, d2, vox, p, clear) - pa.cost) / pa.cost)
                if r < sp_runs:
                    A = ref.csgraph_matrix(d2, vox, clear, *mus)
                    src = int(np.ravel_multi_index(s3, m.shape))
                    D, t = timed(cs_dijkstra, A, indices=src)
                    T["scipy_dijkstra"].append(t)
                    diff["scipy_dijkstra"].append((D[np.ravel_multi_index(t3, m.shape)] - pa.cost) / pa.cost)
            S = {k: stats(v) for k, v in T.items()}
            med = {k: v["median"] for k, v in S.items()}
            peers = {k: med[k] for k in ("d3d_astar", "d3d_dijkstra", "d3d_bidirectional", "scipy_dijkstra")}
            ours = med["astar"]
            ratio = {k: (v / ours if (v and ours) else None) for k, v in peers.items()}
            ratio["d3d_astar_over_astar_search"] = (med["d3d_astar"] / med["astar_search"]
                                                    if med["d3d_astar"] and med["astar_search"] else None)
            for rep in ("lpastar_repair", "dstar_lite_repair"):
                ratio[f"{rep}_over_d3d_astar"] = (med[rep] / med["d3d_astar"] if med[rep] and med["d3d_astar"]
                                                  else None)
            # acceptance (issue 20): a repair <= 1/3 of a fresh A* search; the planner's own work (given the
            # new World, which every planner needs) and the whole add_obstacles call (World update included)
            fd_med, a_med = med["front_door_given_world"], med["astar_given_world"]
            ratio["front_door_over_astar_given_world"] = fd_med / a_med if fd_med and a_med else None
            for rep in ("lpastar_repair_given_world", "dstar_lite_repair_given_world", "lpastar_repair",
                        "dstar_lite_repair"):
                ratio[f"{rep}_over_astar_search"] = (med[rep] / med["astar_search"]
                                                     if med[rep] and med["astar_search"] else None)
            line = {
                "bench": "planners",
                "case": {"map": name, "shape": list(m.shape), "preset": pname, "n_obstacles": nn,
                         "placement": "1.2-3 m ahead of the start" if ahead else "anywhere on the path",
                         "runs": len(T["astar"]),
                         "placed_mean": float(np.mean(placed)) if placed else 0.0},
                "ours_ms": ours,
                "ours": {k: S[k] for k in ("astar", "astar_search", "lpastar_repair", "dstar_lite_repair",
                                           "world_update", "world_update_full", "lpastar_repair_given_world",
                                           "dstar_lite_repair_given_world", "front_door_given_world",
                                           "astar_given_world")},
                "front_door_choices": {c: choices.count(c) for c in ("repair", "fresh")},
                "cpu_ms_median": {k: stats(v)["median"] for k, v in C.items()},
                "repair_breakdown_median": {k: float(np.median(v)) for k, v in sorted(B.items())},
                "loadavg": list(os.getloadavg()),
                "peers_ms": peers,
                "peers": {k: S[k] for k in peers},
                "ratio": ratio,
                "cost_rel_diff_max": {k: (float(np.max(np.abs(v))) if v else None) for k, v in diff.items()},
                "expanded_median": {k: (float(np.median(v)) if v else None) for k, v in expanded.items()},
                "init_ms": {"lpastar_init": t_lpa_init, "lpastar_plan": t_lpa_plan, "dstar_lite_plan": t_ds_plan},
                "machine": machine(),
            }
            print(json.dumps(line), flush=True)
            out_lines.append(line)
            if sink is not None:
                sink.write(json.dumps(line) + "\n")
                sink.flush()
            times_by[(name, pname, nn, ahead)] = {k: T[k] for k in ("astar", "lpastar_repair", "dstar_lite_repair")}


def run_front_door(name, m, start, goal, ns, ahead_ns, runs, seed, sink=None):
    """The front door (``Replanner.update``) against a fresh ``astar`` call, both given the new World.

    One cost model per map and preset learns across its runs and cases (as in a mission).  One JSON
    line per case, with the choices and the ratio of medians (acceptance: <= 1.05).
    """
    vox = np.asarray(m.voxel, float)
    for pname, p in PRESETS.items():
        uav_len = 2.0 * float(p.vehicle.radius)
        world0 = jaxguide.World.from_map(m, p)
        world0.host_field()
        fd0 = Replanner(world0, start, goal, p, model=CostModel())
        base = fd0.plan()
        si, ti = base.indices[0], base.indices[-1]
        rng = np.random.default_rng(seed)
        for n in [("anywhere", k) for k in ns] + [("ahead", k) for k in ahead_ns]:
            ahead = n[0] == "ahead"
            T = {"astar_given_world": [], "front_door_given_world": []}
            C = {"astar_given_world": [], "front_door_given_world": []}
            choices, diff = [], []
            for _ in range(runs):
                cubes, _k = obstacle_cubes(rng, base.indices, n[1], vox, m.shape, si, ti, uav_len, ahead)
                O = np.asarray(world0.O).copy()
                if len(cubes):
                    O[tuple(cubes.T)] = True
                wn = world0.update(occupied_new=O)
                wn.host_field()
                # the copy first (a deep copy of the D* Lite state evicts the caches), then both calls in
                # alternating order, so neither is the one that runs on cold caches
                fd = fd0.copy()
                order = ("astar", "fd") if len(choices) % 2 == 0 else ("fd", "astar")
                try:
                    for who in order:
                        if who == "astar":
                            pa, ta = timed(astar, wn, start, goal, p)
                            ca = _CPU["last"]
                        else:
                            pf, tf = timed(fd.update, wn)
                            cf = _CPU["last"]
                except PlanningError:
                    continue
                T["astar_given_world"].append(ta)
                C["astar_given_world"].append(ca)
                T["front_door_given_world"].append(tf)
                C["front_door_given_world"].append(cf)
                choices.append(fd.log[-1]["choice"])
                diff.append(abs(pf.cost - pa.cost) / pa.cost)
            med = {k: stats(v)["median"] for k, v in T.items()}
            cpu = {k: stats(v)["median"] for k, v in C.items()}
            line = {
                "bench": "planners_front_door",
                "case": {"map": name, "shape": list(m.shape), "preset": pname, "n_obstacles": n[1],
                         "placement": "1.2-3 m ahead of the start" if ahead else "anywhere on the path",
                         "runs": len(T["astar_given_world"])},
                "ms_median": med, "cpu_ms_median": cpu,
                "ratio_front_door_over_astar": (med["front_door_given_world"] / med["astar_given_world"]
                                                if med["astar_given_world"] else None),
                "ratio_cpu": (cpu["front_door_given_world"] / cpu["astar_given_world"]
                              if cpu["astar_given_world"] else None),
                "choices": {c: choices.count(c) for c in ("repair", "fresh")},
                "cost_rel_diff_max": float(max(diff)) if diff else None,
                "loadavg": list(os.getloadavg()), "machine": machine(),
            }
            print(json.dumps(line), flush=True)
            if sink is not None:
                sink.write(json.dumps(line) + "\n")
                sink.flush()


def run_astar_only(name, m, start, goal, ns, ahead_ns, runs, seed, sink=None):
    """A* alone against dijkstra3d's A* on the same weights (issue 20: "A* search <= dijkstra3d's A*").

    Per run, on one new field (obstacles as in :func:`run_map`): ``astar`` (full call: weights +
    search), ``astar_search`` (``astar_grid`` on the prepared graph) and ``d3d_astar`` (given
    field = kappa v_min, as in :func:`run_map`), in a rotating order so that none always runs first on
    the same caches.  One JSON line per case: process CPU ms medians, the ratios of medians ours /
    d3d (< 1: ours is faster), the largest per-run ratio, expanded nodes, loadavg.
    """
    vox = np.asarray(m.voxel, float)
    O0 = np.asarray(m.occupied, bool) & np.asarray(m.explored, bool)
    vmin = float(vox.min())
    aniso = tuple(float(v) for v in vox / vmin)
    org = np.asarray(m.origin, float)
    for pname, p in PRESETS.items():
        clear = jaxguide.clearance(p)
        mus = tuple(float(getattr(p.guidance, q)) for q in ("mu6", "mu7", "mu8"))
        uav_len = 2.0 * float(p.vehicle.radius)
        base = astar(edt(O0, vox), start, goal, p)
        si, ti = base.indices[0], base.indices[-1]
        rng = np.random.default_rng(seed)
        for n in [("anywhere", k) for k in ns] + [("ahead", k) for k in ahead_ns]:
            ahead = n[0] == "ahead"
            C = {k: [] for k in ("astar", "astar_search", "d3d_astar")}
            W = {k: [] for k in C}
            expanded, diff, placed = [], [], []
            for r in range(runs):
                cubes, k = obstacle_cubes(rng, base.indices, n[1], vox, m.shape, si, ti, uav_len, ahead)
                placed.append(k)
                O = O0.copy()
                if len(cubes):
                    O[tuple(cubes.T)] = True
                d2 = edt(O, vox)
                try:
                    grid = build_grid(d2, O, vox, org, p)
                    s, tt, st = resolve_endpoints(grid, start, goal)
                except PlanningError:
                    continue
                field = np.where(d2 > clear, kappa(d2, *mus), np.inf) * vmin
                s3, t3 = (tuple(int(i) for i in grid.unlin(x)) for x in (s, tt))
                def search(grid=grid, s=s, tt=tt, st=st):
                    try:
                        return astar_grid(grid, s, tt, st)
                    except PlanningError:
                        return None

                calls = [("astar", lambda: astar(d2, start, goal, p, throw=False)),  # noqa: B023
                         ("astar_search", search),
                         ("d3d_astar", lambda: dijkstra3d.dijkstra(field, s3, t3, connectivity=26,  # noqa: B023
                                                                   compass=True, anisotropy=aniso))]
                out = {}
                for key, fn in calls[r % 3:] + calls[:r % 3]:
                    out[key], t = timed(fn)
                    W[key].append(t)
                    C[key].append(_CPU["last"])
                if out["astar_search"] is None or not ok(out["astar"].status):
                    for key in C:
                        C[key].pop()
                        W[key].pop()
                    continue
                expanded.append(out["astar_search"].expanded)
                diff.append((d3d_cost(out["d3d_astar"], d2, vox, p, clear) - out["astar_search"].cost)
                            / out["astar_search"].cost)
            cpu = {k: stats(v)["median"] for k, v in C.items()}
            per_run = np.asarray(C["astar_search"]) / np.maximum(np.asarray(C["d3d_astar"]), 1e-9)
            line = {
                "bench": "planners_astar",
                "case": {"map": name, "shape": list(m.shape), "preset": pname, "n_obstacles": n[1],
                         "placement": "1.2-3 m ahead of the start" if ahead else "anywhere on the path",
                         "runs": len(C["astar"]), "placed_mean": float(np.mean(placed)) if placed else 0.0},
                "cpu_ms_median": cpu,
                "wall_ms_median": {k: stats(v)["median"] for k, v in W.items()},
                "ratio_cpu": {
                    "astar_search_over_d3d_astar": (cpu["astar_search"] / cpu["d3d_astar"]
                                                    if cpu["astar_search"] and cpu["d3d_astar"] else None),
                    "astar_over_d3d_astar": (cpu["astar"] / cpu["d3d_astar"]
                                             if cpu["astar"] and cpu["d3d_astar"] else None),
                    "astar_search_over_d3d_astar_max_run": float(per_run.max()) if len(per_run) else None,
                },
                "expanded_median": float(np.median(expanded)) if expanded else None,
                "d3d_cost_rel_excess_max": float(np.max(diff)) if diff else None,
                "loadavg": list(os.getloadavg()), "machine": machine(),
            }
            print(json.dumps(line), flush=True)
            if sink is not None:
                sink.write(json.dumps(line) + "\n")
                sink.flush()


def plot(times_by, name, pname, ns, path, ahead=False):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(15, 4), sharey=False)
    for ax, key, title in zip(axes, ("astar", "lpastar_repair", "dstar_lite_repair"),
                              ("A* from scratch", "LPA* repair", "D* Lite repair"), strict=True):
        data = [times_by[(name, pname, n, ahead)][key] for n in ns]
        ax.boxplot(data, positions=list(ns), widths=0.6, medianprops=dict(color="tab:blue"),
                   flierprops=dict(marker=".", markerfacecolor="red", markeredgecolor="red"))
        ax.plot(list(ns), [np.mean(d) if len(d) else np.nan for d in data], "r-", label="mean")
        ax.set_xlabel("obstacles introduced 1.2-3 m ahead" if ahead else "obstacles introduced along the path")
        ax.set_ylabel("time (ms)")
        ax.set_title(f"{title} ({name}, {pname})")
        ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _counts(spec: str) -> tuple:
    if "-" in spec:
        a, b = (int(x) for x in spec.split("-"))
        return tuple(range(a, b + 1))
    return tuple(int(x) for x in spec.split(","))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="small maps, few runs (< 60 s, no files)")
    ap.add_argument("--runs", type=int, default=50)
    ap.add_argument("--anywhere", type=str, default="0-12",
                    help="obstacle counts of the anywhere rows: a range a-b or a comma list (default 0-12)")
    ap.add_argument("--ahead", type=str, default="1-12",
                    help="obstacle counts of the ahead rows: a range a-b or a comma list (default 1-12)")
    ap.add_argument("--front-door-only", action="store_true",
                    help="only the front door vs a fresh A* (writes results/planners_front_door.jsonl)")
    ap.add_argument("--astar-only", action="store_true",
                    help="only A* (full call and search) vs dijkstra3d's A* (writes results/planners_astar.jsonl)")
    args = ap.parse_args(argv)
    t_compile = warmup()
    print(json.dumps({"bench": "planners", "case": {"what": "numba kernel load/compile (cache=True)"},
                      "compile_s": t_compile, "machine": machine()}), flush=True)
    if args.quick:
        maps = [("office_small", scenarios.office(small=True)), ("random_small", scenarios.random_cubes(0, small=True))]
        ns, ahead_ns, runs, scipy_runs, d3r = (0, 1, 4), (1, 4), 3, 1, 2
    else:
        maps = [("office", scenarios.office()), ("random300k", scenarios.random_cubes(0))]
        ns, ahead_ns, runs = _counts(args.anywhere), _counts(args.ahead), args.runs
        scipy_runs, d3r = min(3, runs), min(10, runs)
    if args.astar_only:
        sink = None if args.quick else open(RESULTS / "planners_astar.jsonl", "w")
        for name, sc in maps:
            m = sc.map.replace(explored=np.ones(sc.map.shape, bool))
            run_astar_only(name, m, sc.start, sc.goal, ns, ahead_ns, runs, 0, sink)
        if sink is not None:
            sink.close()
        return 0
    if args.front_door_only:
        sink = None if args.quick else open(RESULTS / "planners_front_door.jsonl", "w")
        for name, sc in maps:
            m = sc.map.replace(explored=np.ones(sc.map.shape, bool))
            run_front_door(name, m, sc.start, sc.goal, ns, ahead_ns, runs, 0, sink)
        if sink is not None:
            sink.close()
        return 0
    lines, times_by = [], {}
    sink = None
    if not args.quick:  # written line by line, so a partial run keeps its cases
        RESULTS.mkdir(parents=True, exist_ok=True)
        sink = open(RESULTS / "planners.jsonl", "w")
    for name, sc in maps:
        m = sc.map.replace(explored=np.ones(sc.map.shape, bool))  # the fully mapped world
        run_map(name, m, sc.start, sc.goal, ns, ahead_ns, runs, scipy_runs, d3r, 0, lines, times_by, sink)
    if not args.quick:
        sink.close()
        for name, _ in maps:
            for pname in PRESETS:
                plot(times_by, name, pname, ns, RESULTS / f"planners_{name}_{pname}.png")
                plot(times_by, name, pname, ahead_ns, RESULTS / f"planners_{name}_{pname}_ahead.png", ahead=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
