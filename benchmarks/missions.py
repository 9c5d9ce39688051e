"""Coverage-mission benchmark (issue 16, item 8): seeds x presets on the small maps, one JSONL line each.

    python benchmarks/missions.py [--seeds 20] [--time-limit 180] [--out benchmarks/results/missions.jsonl]
                                  [--scenarios two_story office random] [--shard K/N]
    python benchmarks/missions.py --quick        # one small mission of 20 s simulated

Jobs, seed-major: for each seed s in [0, seeds) and preset (tactical, reckless): the small two_story and the
small office from the start pose of seed s (:func:`sims.mission.start_pose`; seed 0 is the scenario's r0), and the
small random cube map of seed s (its own suggested start).  Each mission writes one line (the
metrics, or ``{"crash": "..."}`` for an exception or a non-finite state) to the JSONL file; jobs already in
the file are skipped (resumable).  The summary prints, per preset, the distribution (median, 10-90 %) of
every numeric metric, the collisions and the crashes counted apart, and the share of missions that reach
>= 95 % of the observable voxels.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import pathlib
import sys
import time
import traceback

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


SCENARIOS = ("two_story", "office", "random")


def jobs(seeds: int, presets=("tactical", "reckless"), scenarios=SCENARIOS):
    """Seed-major order (seed 0 of every preset and scenario first), so a partial run covers both presets."""
    for s in range(seeds):
        for preset in presets:
            for sc in scenarios:
                yield dict(preset=preset, scenario=sc, seed=s)


def key(j: dict) -> str:
    return f"{j['preset']}/{j['scenario']}/{j['seed']}"


def _commit() -> str:
    import subprocess

    try:
        return subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                              timeout=10).stdout.strip() or "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def run_one(j: dict, time_limit: float) -> dict:
    from sims import scenarios
    from sims.mission import run_mission

    if j["scenario"] == "random":
        sc, seed = scenarios.random_cubes(seed=j["seed"], small=True), 0
    else:
        sc, seed = scenarios.get(j["scenario"], small=True), j["seed"]
    t0 = time.perf_counter()
    try:
        m = run_mission(sc, j["preset"], seed=seed, time_limit=time_limit, progress=False)
        d = json.loads(m.metrics.to_json())
        finite = all(math.isfinite(v) for v in m.arrays["x"].ravel()) if len(m.arrays["x"]) else True
        if not finite or m.metrics.status == "DIVERGED":
            d["crash"] = "non-finite state" if not finite else "diverged"
    except Exception as e:  # noqa: BLE001 - a crash is a result here
        d = {"crash": f"{type(e).__name__}: {e}", "traceback": traceback.format_exc(limit=3)}
    d.update(job=key(j), **j, wall_s=time.perf_counter() - t0, commit=_commit())
    return d


def summary(lines: list[dict]) -> str:
    import numpy as np

    out = []
    for preset in sorted({d["preset"] for d in lines}):
        ds = [d for d in lines if d["preset"] == preset]
        ok = [d for d in ds if "crash" not in d]
        out.append(f"{preset}: {len(ds)} missions, crashes {len(ds) - len(ok)}, "
                   f"collisions {sum(bool(d.get('collision')) for d in ok)}, "
                   f">= 95 % observable explored {sum(d['explored_of_observable'] >= 0.95 for d in ok)}/{len(ok)}")
        keys = [k for k, v in (ok[0].items() if ok else []) if isinstance(v, (int, float)) and not isinstance(v, bool)]
        for k in keys:
            a = np.array([d[k] for d in ok if d.get(k) is not None], float)
            if len(a):
                out.append(f"  {k:28s} median {np.median(a):10.3f}  p10 {np.percentile(a, 10):10.3f}  "
                           f"p90 {np.percentile(a, 90):10.3f}")
    return "\n".join(out)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--time-limit", type=float, default=180.0)
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "missions.jsonl"))
    ap.add_argument("--scenarios", nargs="+", choices=SCENARIOS, default=list(SCENARIOS))
    ap.add_argument("--quick", action="store_true", help="one small mission of 20 s simulated")
    ap.add_argument("--shard", default="0/1", help="K/N: only the jobs whose index is K mod N (parallel processes)")
    a = ap.parse_args(argv)
    try:
        k_sh, n_sh = (int(x) for x in a.shard.split("/"))
        assert n_sh >= 1 and 0 <= k_sh < n_sh
    except (ValueError, AssertionError):
        ap.error(f"--shard must be K/N with 0 <= K < N, got {a.shard!r}")
    import jax

    jax.config.update("jax_enable_x64", True)
    # the console script's persistent compile cache (a resumed run loads the loop instead of compiling it;
    # JAXGUIDE_COMPILE_CACHE=0 turns it off, another value names the folder)
    cache = os.environ.get("JAXGUIDE_COMPILE_CACHE", "").strip()
    if cache.lower() not in ("0", "off", "false", "no"):
        jax.config.update("jax_compilation_cache_dir",
                          cache or str(pathlib.Path.home() / ".cache" / "jaxguide" / "jax"))
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
    if a.quick:
        d = run_one(dict(preset="tactical", scenario="two_story", seed=0), 20.0)
        print(json.dumps(d, indent=1, sort_keys=True))
        return 0 if "crash" not in d and not d.get("collision") else 1
    out = pathlib.Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    done = {}
    if out.exists():
        for line in out.read_text().splitlines():
            if line.strip():
                d = json.loads(line)
                done[d["job"]] = d
    for n, j in enumerate(jobs(a.seeds, scenarios=tuple(a.scenarios))):
        if key(j) in done or n % n_sh != k_sh:
            continue
        d = run_one(j, a.time_limit)
        done[key(j)] = d
        with out.open("a") as fh:
            fh.write(json.dumps(d, sort_keys=True) + "\n")
        print(f"{key(j)}: {d.get('status', d.get('crash'))} in {d['wall_s']:.0f} s", flush=True)
    print(summary(list(done.values())))
    return 0


if __name__ == "__main__":
    sys.exit(main())
