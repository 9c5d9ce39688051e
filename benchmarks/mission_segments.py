"""Per-segment statistics of the two_story coverage mission (issue 16's "distance to O" item), both presets.

    python benchmarks/mission_segments.py [--presets tactical reckless] [--seed 0] [--time-limit 900]
                                          [--replan auto|repair|fresh] [--arrays-dir DIR] [--label TEXT]
                                          [--out FILE] [--append] [--top 8] [--quick]

For each preset: the full two_story mission (seed 0, run_mission's defaults, as
``benchmarks/mission_two_story.py``), or its saved arrays when ``DIR/<preset>/mission.npz`` and
``metrics.json`` exist (a run without them writes them there when ``--arrays-dir`` is given), split into
segments by :func:`sims.segments.segment_stats` (one per goal: from its choice to the next choice).
Writes (overwrites; ``--append`` appends) ``benchmarks/results/mission_two_story_segments.jsonl``: one
``"kind": "segment"`` line per segment (preset, segment index, goal, how it ended, times, the per-segment stats) and one
``"kind": "summary"`` line per preset (the segments' time means, the mission's own metrics for a check,
the kappa minimum d* found on a grid, and the tactical A* path of open two_story rooms on the fully known
map, read like a trajectory), each with the commit and the load average.  Prints a markdown table.
``--quick``: the small two_story, tactical, 20 s simulated, one small-room path; prints, writes nothing.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import sys
import time

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

#: open two_story rooms (start, goal), m: the first floor's hall along y = 6.8 (walls at y = 4.6 and 9.0), the
#: first floor's south side (the chapter's reckless first and last goals), the second floor's west room
ROOMS = {"first floor hall": ((1.0, 6.8, 1.0), (13.0, 6.8, 1.0)),
         "first floor south": ((4.6, 1.6, 1.8), (13.8, 3.8, 1.0)),
         "second floor west": ((1.0, 2.0, 5.0), (8.0, 16.0, 5.0))}
ROOMS_SMALL = {"small first floor": ((1.0, 5.0, 1.0), (5.0, 6.0, 1.0))}
#: (slab bottom z, (x0, x1, y0, y1) of the stair column with 0.2 m margin), m: sims.scenarios.two_story's
STAIR = (3.0, (14.4, 17.4, 6.8, 14.2))
STAIR_SMALL = (2.4, (5.4, 7.8, 1.4, 5.6))

def _commit() -> str:
    import subprocess

    try:
        out = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                             timeout=10).stdout.strip() or "unknown"
        dirty = subprocess.run(["git", "-C", str(ROOT), "status", "--porcelain", "--untracked-files=no", "--", ".",
                                ":!benchmarks/results"], capture_output=True, text=True, timeout=10).stdout.strip()
        return out + ("+dirty" if dirty else "")
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def _mission(preset: str, a) -> tuple[dict, list, dict, str]:
    """(arrays, events, metrics dict, source) of one preset's mission: loaded, or run (and saved)."""
    d = None if a.arrays_dir is None else pathlib.Path(a.arrays_dir) / preset
    if d is not None and (d / "mission.npz").exists() and (d / "metrics.json").exists() and not a.quick:
        z = np.load(d / "mission.npz")
        met = json.loads((d / "metrics.json").read_text())
        return {k: z[k] for k in z.files}, met.pop("events", []), met, f"loaded {d}"
    from sims.mission import run_mission

    m = run_mission("two_story", preset, small=a.quick, seed=a.seed, time_limit=20.0 if a.quick else a.time_limit,
                    progress=False, out_dir=None if a.quick else d, plots=False,
                    replan_choice=None if a.replan == "auto" else a.replan)
    return m.arrays, m.events, m.metrics.to_dict(), "run"


def _fmt(v, nd=2):
    return "-" if v is None or (isinstance(v, float) and not np.isfinite(v)) else f"{v:.{nd}f}"


def _table(preset: str, segs: list[dict], summ: dict, top: int) -> str:
    rows = sorted(segs, key=lambda s: -s["duration_s"])[:top]
    head = ("| preset | seg | goal (m) | t (s) | dur (s) | flown (m) | d_O (m) | walls (m) | floor (m) | "
            "ceiling (m) | nearest (floor share) |")
    out = [head, "|" + "---|" * 11]
    for s in sorted(rows, key=lambda s: s["segment"]):
        out.append(f"| {preset} | {s['segment']} | {tuple(round(v, 1) for v in s['goal'])} | {s['t_start_s']:.0f} | "
                   f"{s['duration_s']:.0f} | {_fmt(s['distance_flown_m'], 1)} | {_fmt(s['mean_distance_to_O_m'])} | "
                   f"{_fmt(s['mean_distance_to_walls_m'])} | {_fmt(s['mean_height_above_floor_m'])} | "
                   f"{_fmt(s['mean_distance_to_ceiling_m'])} | {s['nearest']} ({s['nearest_share']['floor']:.2f}) |")
    out.append(f"| {preset} | all {summ['segments']} | | | {summ['duration_s']:.0f} | {summ['distance_flown_m']:.1f} | "
               f"{_fmt(summ['mean_distance_to_O_m'])} | {_fmt(summ['mean_distance_to_walls_m'])} | "
               f"{_fmt(summ['mean_height_above_floor_m'])} | {_fmt(summ['mean_distance_to_ceiling_m'])} | "
               f"floor {summ['nearest_share']['floor']:.2f} |")
    return "\n".join(out)


def run(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--presets", nargs="+", default=["tactical", "reckless"])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--time-limit", type=float, default=900.0)
    ap.add_argument("--replan", choices=["auto", "repair", "fresh"], default="auto",
                    help="run_mission's replan_choice (auto: the CostModel's, from work figures; all reproducible)")
    ap.add_argument("--label", default="")
    ap.add_argument("--append", action="store_true", help="append to --out instead of overwriting it")
    ap.add_argument("--arrays-dir", default=None, help="load DIR/<preset>/mission.npz + metrics.json if present, "
                    "else run the mission and save them there")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "mission_two_story_segments.jsonl"))
    ap.add_argument("--top", type=int, default=8, help="segments per preset in the printed table (longest)")
    ap.add_argument("--quick", action="store_true",
                    help="CI smoke run: the small two_story, tactical, 20 s simulated; prints, writes nothing")
    a = ap.parse_args(argv)
    import jaxguide
    from jaxguide.params import clearance
    from sims.segments import (
        breakdown,
        kappa_minimum,
        obstacle_distances,
        pair_by_goal,
        path_profile,
        segment_stats,
        summary,
    )

    commit = _commit()
    presets = ["tactical"] if a.quick else a.presets
    rooms = ROOMS_SMALL if a.quick else ROOMS
    lines, tables, means = [], [], {}
    for preset in presets:
        t0 = time.perf_counter()
        arr, events, met, source = _mission(preset, a)
        occ, org, vox = arr["occupied"], arr["origin"], arr["voxel"]
        x = arr["x"]
        dist = obstacle_distances(occ, org, vox, x[:, 0:3])
        segs = segment_stats(arr["t"], x, arr["goal_t"], arr["goals"], occ, org, vox, end_time=met["mission_time_s"],
                             events=events, dist=dist)
        summ = summary(segs)
        params = jaxguide.TACTICAL if preset == "tactical" else jaxguide.RECKLESS
        kap = kappa_minimum(params)
        slab, (x0, x1, y0, y1) = STAIR_SMALL if a.quick else STAIR
        stair = (x[:, 0] >= x0) & (x[:, 0] <= x1) & (x[:, 1] >= y0) & (x[:, 1] <= y1)
        regions = {"first floor": (x[:, 2] < slab) & ~stair, "stair column": stair,
                   "second floor": (x[:, 2] >= slab) & ~stair}
        paths = {name: path_profile(occ, org, vox, s, g, params) for name, (s, g) in rooms.items()}
        load = [round(v, 2) for v in os.getloadavg()]
        common = {"commit": commit, "label": a.label, "replan": a.replan,
                  "scenario": "two_story" + (" small" if a.quick else ""), "preset": preset,
                  "seed": a.seed, "time_limit_s": met["time_limit_s"], "arrays": source, "load_average": load}
        for s in segs:
            lines.append({"kind": "segment", **common, **s})
        lines.append({"kind": "summary", **common, **summ, "kappa": kap, "planner_clearance_m": clearance(params),
                      "breakdown": breakdown(dist, kap["d_star_m"], regions), "room_paths": paths,
                      "mission": {k: met.get(k) for k in ("status", "mission_time_s", "explored_of_observable",
                                                          "distance_flown_m", "mean_distance_to_O_m",
                                                          "mean_distance_to_walls_m", "goal_points")},
                      "wall_s": round(time.perf_counter() - t0, 1)})
        means[preset] = (segs, summ)
        br = lines[-1]["breakdown"]
        tables.append(_table(preset, segs, summ, a.top) + f"\n\n{preset}: d* = {kap['d_star_m']:.2f} m, planner "
                      f"clearance {clearance(params):.3f} m; d_O percentiles (5/25/50/75/95) "
                      + "/".join(f"{v:.2f}" for v in br["d_O_percentiles_m"])
                      + f" m, {100 * br['share_within_0.2_m_of_d_star']:.0f}% of the time within 0.2 m of d*; "
                      + "; ".join(f"{k} {100 * v['share']:.0f}% (d_O {_fmt(v['mean_distance_to_O_m'])}, floor "
                                  f"{_fmt(v['mean_height_above_floor_m'])}, "
                                  f"walls {_fmt(v['mean_distance_to_walls_m'])})"
                                  for k, v in br.items() if isinstance(v, dict)))
        print(json.dumps({"preset": preset, "arrays": source, "segments": len(segs),
                          "mean_distance_to_O_m": round(summ["mean_distance_to_O_m"], 3),
                          "mission_mean_distance_to_O_m": met.get("mean_distance_to_O_m"),
                          "mean_height_above_floor_m": round(summ["mean_height_above_floor_m"], 3),
                          "d_star_m": kap["d_star_m"],
                          "room_d2_median_m": {k: round(v["d2_median_m"], 3) for k, v in paths.items()}}), flush=True)
    print("\n\n".join(tables))
    if "tactical" in means and "reckless" in means:
        rk = means["reckless"][1]["mean_distance_to_O_m"]
        tac = [s for s in means["tactical"][0] if s["samples"]]
        close = [s["segment"] for s in tac if s["mean_distance_to_O_m"] <= rk - 0.5]
        print(f"\ntactical segments with mean distance to O <= reckless mission mean - 0.5 m ({rk - 0.5:.2f} m): "
              f"{close or 'none'}; closest tactical segment {min(s['mean_distance_to_O_m'] for s in tac):.2f} m")
        pairs = pair_by_goal(means["tactical"][0], means["reckless"][0])
        if pairs:
            diffs = [q["diff_distance_to_O_m"] for q in pairs]
            print(f"segment pairs toward the same goal (within 1 m, both >= 5 s): {len(pairs)}; tactical minus "
                  f"reckless distance to O min {min(diffs):.2f} / median {float(np.median(diffs)):.2f} / max "
                  f"{max(diffs):.2f} m; tactical closer in {sum(d < 0 for d in diffs)}, >= 0.5 m closer in "
                  f"{sum(d <= -0.5 for d in diffs)}")
            for q in pairs[:3]:
                print(f"  tactical {q['a']} {q['goal_a']} {q['a_distance_to_O_m']:.2f} m vs reckless {q['b']} "
                      f"{q['goal_b']} {q['b_distance_to_O_m']:.2f} m")
        lines.extend({"kind": "pair", "commit": commit, "label": a.label, **q} for q in pairs)
    if not a.quick:
        with open(a.out, "a" if a.append else "w") as f:
            for row in lines:
                f.write(json.dumps(_clean(row), allow_nan=False) + "\n")
        print(f"wrote {len(lines)} lines to {a.out}")
    return 0


def _clean(v):
    """NaN / inf written as null."""
    if isinstance(v, dict):
        return {k: _clean(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_clean(x) for x in v]
    if isinstance(v, float) and not np.isfinite(v):
        return None
    return v


if __name__ == "__main__":
    sys.exit(run())
