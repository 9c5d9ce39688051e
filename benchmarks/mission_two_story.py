"""The two_story coverage mission (issue 16's acceptance run), both presets one after the other, one JSON line
each appended to ``benchmarks/results/mission_two_story.jsonl``.

    python benchmarks/mission_two_story.py [--presets tactical reckless] [--seed 0] [--time-limit 900]
                                           [--divide-root default|on|off] [--label TEXT] [--out-dir DIR] [--quick]

Each line: the commit, a label, the mission's metrics (explored / observable and / all, time, distance, distance
to O and to walls, max roll / pitch and their limits, not-ok MPC steps, hover fallbacks, collision, status,
goals ...), wall and CPU time, the load average, and the machine.  ``--out-dir`` keeps each run's metrics.json,
mission.npz and plots under DIR/<preset>.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import platform
import sys

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from missions import _commit  # noqa: E402  (one git-hash helper for both mission benchmarks)

KEYS = ["scenario", "preset", "seed", "status", "time_limit_s", "explored_of_observable", "explored_of_all",
        "unobservable_share", "explored_voxels", "observable_voxels", "total_voxels", "mission_time_s",
        "distance_flown_m", "mean_distance_to_O_m", "std_distance_to_O_m", "mean_distance_to_walls_m",
        "std_distance_to_walls_m", "mean_distance_to_known_O_m", "std_distance_to_known_O_m", "mean_speed_mps",
        "std_speed_mps", "max_roll_deg", "max_pitch_deg",
        "roll_limit_deg", "pitch_limit_deg", "not_ok_mpc_steps", "mpc_steps", "hover_fallbacks", "collision",
        "min_clearance_m", "voxels_per_s", "goal_points", "goals_detected", "excluded_partitions", "replans",
        "compile_time_s", "wall_time_s", "cpu_time_s", "real_time_factor", "load_average", "params_hash"]


def run(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--presets", nargs="+", default=["tactical", "reckless"])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--time-limit", type=float, default=900.0)
    ap.add_argument("--divide-root", choices=["default", "on", "off"], default="default",
                    help="run_mission's divide_root: its default (sims.mission.DIVIDE_ROOT), on or off")
    ap.add_argument("--label", default="")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "mission_two_story.jsonl"))
    ap.add_argument("--out-dir", default=None)
    ap.add_argument("--quick", action="store_true",
                    help="CI smoke run: the small two_story, tactical, 20 s simulated; prints its line, writes nothing")
    a = ap.parse_args(argv)
    from sims.mission import DIVIDE_ROOT, run_mission

    divide_root = DIVIDE_ROOT if a.divide_root == "default" else a.divide_root == "on"
    commit = _commit()
    dirty = bool(os.popen(f"git -C {ROOT} status --porcelain --untracked-files=no -- . ':!benchmarks/results'")
                 .read().strip())  # the results file itself does not make the code dirty
    presets, limit = (["tactical"], 20.0) if a.quick else (a.presets, a.time_limit)
    for preset in presets:
        out_dir = None if a.out_dir is None or a.quick else pathlib.Path(a.out_dir) / preset
        m = run_mission("two_story", preset, small=a.quick, seed=a.seed, time_limit=limit, progress=False,
                        out_dir=out_dir, divide_root=divide_root)
        d = m.metrics.to_dict()
        row = {"commit": commit + ("+dirty" if dirty else ""), "label": a.label, "divide_root": divide_root,
               **{k: d[k] for k in KEYS},
               "machine": f"{os.cpu_count()}-core {platform.machine()} CPU, JAX_PLATFORMS=cpu, shared"}
        if not a.quick:
            with open(a.out, "a") as f:
                f.write(json.dumps(row) + "\n")
        print(json.dumps({k: row[k] for k in ("preset", "status", "explored_of_observable", "mission_time_s",
                                              "wall_time_s", "cpu_time_s", "load_average")}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(run())
