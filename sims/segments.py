"""Per-segment flight statistics of a coverage mission, and what the planner's weighing prefers (issue 16).

A *segment* is the flight toward one goal point: from the time the goal was chosen (``Mission.arrays["goal_t"]``)
to the next goal choice (the last one to the mission's end).  Samples before the first choice (none on a
run_mission trajectory: the first goal is chosen at t = 0) belong to the first segment.

Per segment, :func:`segment_stats` reports the duration, the distance flown, the mean speed and, on the
*true* map (every occupied voxel, as :class:`jaxguide.World.distance_metrics` and the mission's metrics):

- distance to O: to the nearest occupied voxel centre (3-D), as ``MissionMetrics.mean_distance_to_O_m``;
- distance to walls: to the nearest occupied centre in the position's own horizontal voxel layer
  (:func:`sims.mission_paths.layer_distance`, as ``mean_distance_to_walls_m``);
- height above the floor: z minus the centre of the nearest occupied voxel straight below in the
  position's voxel column (the ramp of a stair counts as floor); distance to the ceiling: the centre
  of the nearest occupied voxel straight above minus z;
- the nearest obstacle class: ``"floor"``, ``"ceiling"`` or ``"wall"``, whichever of those three
  distances is smallest at a sample (ties: floor, then ceiling, then wall), and the share of the
  segment's samples each class was nearest; ``nearest`` is the class nearest most of the time.

Samples are uniform in time (run_mission records the physics-rate states), so means are time means.
A distance with no obstacle (an empty layer, an open column) is inf and left out of its mean.

:func:`kappa_minimum` and :func:`path_profile` show why the statistics look as they do: the weighing
function (3.5) has its minimum mu8 at d* = (mu6 + mu7) / 2, and the planner's d2 is the distance to the
*nearest* obstacle, which in a room is the floor, so the cheapest open-room path flies at about d*
above the floor whatever the walls do.
"""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np

__all__ = ["CLASSES", "obstacle_distances", "segment_bounds", "segment_stats", "summary", "pair_by_goal", "breakdown",
           "kappa_minimum", "path_profile"]

CLASSES = ("floor", "ceiling", "wall")


def _index(pos, origin, voxel, shape) -> np.ndarray:
    """int[T, 3]: the voxel holding each position (floor((p - origin) / voxel + 1/2), clipped to the grid)."""
    u = (np.asarray(pos, float) - np.asarray(origin, float)) / np.broadcast_to(np.asarray(voxel, float), (3,))
    return np.clip(np.floor(u + 0.5).astype(int), 0, np.array(shape) - 1)


def obstacle_distances(occupied, origin, voxel, pos) -> dict:
    """Distances (m) from positions f[T, 3] to the true map's obstacles (see the module docstring).

    Args:
        occupied: bool[nx, ny, nz], the true map.
        origin: f[3], world position (m) of voxel (0, 0, 0)'s centre.
        voxel: a number or f[3] (m).
        pos: f[T, 3] (m).

    Returns:
        dict of f[T]: ``d_O`` (3-D, nearest occupied centre), ``d_walls`` (own layer), ``d_floor`` (height
        above the nearest occupied centre straight below), ``d_ceiling`` (to the nearest straight above);
        inf where there is none; and ``nearest`` int[T], an index into :data:`CLASSES`.
    """
    from scipy.spatial import cKDTree

    from sims.mission_paths import layer_distance

    occ = np.asarray(occupied, bool)
    p = np.asarray(pos, float).reshape(-1, 3)
    org = np.asarray(origin, float)
    vox = np.broadcast_to(np.asarray(voxel, float), (3,)).astype(float)
    n = len(p)
    centres = org + np.argwhere(occ) * vox
    d_O = cKDTree(centres).query(p)[0] if len(centres) and n else np.full(n, np.inf)
    d_w = layer_distance(occ, org, vox, p) if n else np.zeros(0)
    nz = occ.shape[2]
    k = np.arange(nz)
    # below[i, j, k]: highest occupied index < k in column (i, j), -1 if none; above: lowest > k, nz if none
    below = np.maximum.accumulate(np.where(occ, k, -1), axis=2)
    below = np.concatenate([np.full(occ.shape[:2] + (1,), -1), below[:, :, :-1]], axis=2)
    above = np.minimum.accumulate(np.where(occ, k, nz)[:, :, ::-1], axis=2)[:, :, ::-1]
    above = np.concatenate([above[:, :, 1:], np.full(occ.shape[:2] + (1,), nz)], axis=2)
    idx = _index(p, org, vox, occ.shape)
    b = below[idx[:, 0], idx[:, 1], idx[:, 2]]
    a = above[idx[:, 0], idx[:, 1], idx[:, 2]]
    d_f = np.where(b >= 0, p[:, 2] - (org[2] + b * vox[2]), np.inf)
    d_c = np.where(a < nz, (org[2] + a * vox[2]) - p[:, 2], np.inf)
    nearest = np.argmin(np.stack([d_f, d_c, d_w]), axis=0) if n else np.zeros(0, int)
    return dict(d_O=np.asarray(d_O, float), d_walls=np.asarray(d_w, float), d_floor=d_f, d_ceiling=d_c,
                nearest=nearest)


def segment_bounds(t, goal_t, end_time=None) -> list[tuple[float, float, np.ndarray]]:
    """[(start s, end s, sample indices int[k])] per goal: samples with goal_t[i] <= t < goal_t[i + 1]
    (the last segment to ``end_time``, default the last sample's time, inclusive; samples before the first
    choice join the first segment).  ``goal_t`` must be non-decreasing."""
    t = np.asarray(t, float).ravel()
    g = np.asarray(goal_t, float).ravel()
    if len(g) > 1 and np.any(np.diff(g) < 0):
        raise ValueError("goal_t must be non-decreasing")
    if not len(g):
        return []
    end = float(t[-1]) if end_time is None and len(t) else float(end_time if end_time is not None else g[-1])
    if g[-1] > end:  # a segment would end before it starts (negative duration)
        raise ValueError(f"goal_t[-1] = {g[-1]} s lies after the segments' end {end} s (end_time or the last sample)")
    seg = np.searchsorted(g, t, side="right") - 1  # the last choice at or before each sample
    seg = np.maximum(seg, 0)
    return [(float(g[i]), float(g[i + 1]) if i + 1 < len(g) else end, np.flatnonzero(seg == i))
            for i in range(len(g))]


def _mean(a) -> float:
    a = np.asarray(a, float)
    a = a[np.isfinite(a)]
    return float(a.mean()) if len(a) else float("nan")


def segment_stats(t, x, goal_t, goals, occupied, origin, voxel, end_time=None, events=None, dist=None) -> list[dict]:
    """Per-segment statistics of a mission trajectory (see the module docstring).

    Args:
        t: f[T] (s), sample times, non-decreasing; x: f[T, >= 9] states (r = x[:, 0:3], v = x[:, 6:9]).
        goal_t: f[G] (s), when each goal was chosen; goals: f[G, 3] (m).
        occupied, origin, voxel: the true map (see :func:`obstacle_distances`).
        end_time: the last segment's end (s; default the last sample's time).
        events: optional ``Mission.events``: each segment then gets ``how`` (detected, excluded: why, or
            the next goal) from :meth:`sims.mission_report.Mission.segments`'s reading.

    Returns:
        list of dicts, one per goal in order: ``segment``, ``goal`` [3], ``t_start_s``, ``t_end_s``,
        ``duration_s``, ``samples``, ``distance_flown_m`` (the steps ending at the segment's samples: the
        segments' sum is the trajectory's length), ``mean_speed_mps``, ``mean_z_m``, ``mean_distance_to_O_m``,
        ``mean_distance_to_walls_m``, ``mean_height_above_floor_m``, ``mean_distance_to_ceiling_m``,
        ``nearest`` (a :data:`CLASSES` name, None without samples) and ``nearest_share`` {class: share}.
    """
    t = np.asarray(t, float).ravel()
    if not len(t):
        raise ValueError("t is empty: a trajectory of at least one sample is needed")
    if np.any(np.diff(t) < 0):
        raise ValueError("t must be non-decreasing")
    x = np.asarray(x, float).reshape(len(t), -1)
    if x.shape[1] < 9:
        raise ValueError(f"x needs >= 9 columns (r, angles, v), got {x.shape[1]}")
    goals = np.asarray(goals, float).reshape(-1, 3)
    if len(goals) != len(np.asarray(goal_t).ravel()):
        raise ValueError(f"goals [{len(goals)}, 3] need goal_t [{len(goals)}]")
    r = x[:, 0:3]
    dist = obstacle_distances(occupied, origin, voxel, r) if dist is None else dist
    step = np.r_[0.0, np.linalg.norm(np.diff(r, axis=0), axis=1)] if len(r) else np.zeros(0)
    speed = np.linalg.norm(x[:, 6:9], axis=1)
    how = [None] * len(goals)
    if events is not None:
        from sims.mission_report import Mission

        end = float(end_time if end_time is not None else (t[-1] if len(t) else 0.0))
        fake = Mission(metrics=SimpleNamespace(mission_time_s=end, status="end"), arrays={}, events=list(events))
        how = [s["how"] for s in fake.segments()][: len(goals)] + [None] * max(0, len(goals) - len(fake.segments()))
    out = []
    for i, (lo, hi, j) in enumerate(segment_bounds(t, goal_t, end_time)):
        cls = dist["nearest"][j]
        share = {c: (float(np.mean(cls == n)) if len(j) else 0.0) for n, c in enumerate(CLASSES)}
        out.append(dict(
            segment=i, goal=[round(float(v), 3) for v in goals[i]], how=how[i], t_start_s=lo, t_end_s=hi,
            duration_s=hi - lo, samples=int(len(j)), distance_flown_m=float(step[j].sum()),
            mean_speed_mps=_mean(speed[j]), mean_z_m=_mean(r[j, 2]), mean_distance_to_O_m=_mean(dist["d_O"][j]),
            mean_distance_to_walls_m=_mean(dist["d_walls"][j]),
            mean_height_above_floor_m=_mean(dist["d_floor"][j]),
            mean_distance_to_ceiling_m=_mean(dist["d_ceiling"][j]),
            nearest=CLASSES[int(np.bincount(cls, minlength=3).argmax())] if len(j) else None, nearest_share=share,
        ))  # fmt: skip
    return out


def summary(segments: list[dict]) -> dict:
    """The segments' sample-weighted means (= the trajectory's time means, inf distances left out per segment
    as in :func:`segment_stats`), their total duration and distance, and the nearest-class time shares."""
    w = np.array([s["samples"] for s in segments], float)
    out: dict = {"segments": len(segments), "samples": int(w.sum()),
                 "duration_s": float(sum(s["duration_s"] for s in segments)),
                 "distance_flown_m": float(sum(s["distance_flown_m"] for s in segments))}
    for k in ("mean_speed_mps", "mean_z_m", "mean_distance_to_O_m", "mean_distance_to_walls_m",
              "mean_height_above_floor_m", "mean_distance_to_ceiling_m"):
        v = np.array([s[k] for s in segments], float)
        ok = np.isfinite(v) & (w > 0)
        out[k] = float((v[ok] * w[ok]).sum() / w[ok].sum()) if ok.any() else float("nan")
    out["nearest_share"] = {c: float(sum(s["nearest_share"][c] * s["samples"] for s in segments) / max(w.sum(), 1))
                            for c in CLASSES}
    return out


def pair_by_goal(a: list[dict], b: list[dict], max_goal_m: float = 1.0, min_duration_s: float = 5.0) -> list[dict]:
    """Segments of two missions toward (about) the same goal: for each segment of ``a`` lasting at least
    ``min_duration_s``, the segment of ``b`` whose goal is nearest, if within ``max_goal_m`` and lasting as
    long; with ``diff_distance_to_O_m`` = a's mean distance to O minus b's.  Sorted by that difference."""
    out = []
    bb = [s for s in b if s["samples"] and s["duration_s"] >= min_duration_s]
    for s in a:
        if not s["samples"] or s["duration_s"] < min_duration_s or not bb:
            continue
        gap = [float(np.linalg.norm(np.subtract(r["goal"], s["goal"]))) for r in bb]
        j = int(np.argmin(gap))
        if gap[j] <= max_goal_m:
            out.append(dict(a=s["segment"], b=bb[j]["segment"], goal_a=s["goal"], goal_b=bb[j]["goal"],
                            goal_gap_m=gap[j], a_distance_to_O_m=s["mean_distance_to_O_m"],
                            b_distance_to_O_m=bb[j]["mean_distance_to_O_m"],
                            diff_distance_to_O_m=s["mean_distance_to_O_m"] - bb[j]["mean_distance_to_O_m"]))
    return sorted(out, key=lambda p: p["diff_distance_to_O_m"])


def breakdown(dist: dict, d_star: float, masks: dict | None = None) -> dict:
    """How a trajectory's distance to O is made (samples: time shares): its percentiles (5, 25, 50, 75, 95),
    the share within 0.2 m of ``d_star``, and per nearest class (and per named bool[T] mask, e.g. a
    storey) the time share and the mean distances to O, to the floor below and to walls."""
    d = np.asarray(dist["d_O"], float)
    out: dict = {"d_O_percentiles_m": [float(v) for v in np.percentile(d, [5, 25, 50, 75, 95])] if len(d) else [],
                 "share_within_0.2_m_of_d_star": float(np.mean(np.abs(d - d_star) <= 0.2)) if len(d) else 0.0}
    groups = {c: dist["nearest"] == n for n, c in enumerate(CLASSES)} | dict(masks or {})
    for name, m in groups.items():
        m = np.asarray(m, bool)
        out[name] = dict(share=float(m.mean()) if len(m) else 0.0, mean_distance_to_O_m=_mean(d[m]),
                         mean_height_above_floor_m=_mean(dist["d_floor"][m]),
                         mean_distance_to_walls_m=_mean(dist["d_walls"][m]))
    return out


def kappa_minimum(params, step: float = 1e-4) -> dict:
    """Where the weighing function (3.5) of ``params`` is smallest, found on a grid (not from the formula):
    ``d_star_m`` (the argmin), ``kappa_min`` (its value), ``band_m`` [mu6, mu7] and ``formula_m``
    (mu6 + mu7) / 2, for a check."""
    from jaxguide.planning.kappa import kappa_of

    g = params.guidance
    a = np.arange(0.0, float(g.mu7) + 1.0, step)
    k = kappa_of(a, params)
    i = int(np.argmin(k))
    return dict(d_star_m=float(a[i]), kappa_min=float(k[i]), band_m=[float(g.mu6), float(g.mu7)],
                formula_m=0.5 * (float(g.mu6) + float(g.mu7)))


def path_profile(occupied, origin, voxel, start, goal, params) -> dict:
    """The tactical A* path (the planner's own, on the fully explored true map) from ``start`` to ``goal``,
    read like a trajectory: the per-voxel d2 the planner weighs (median, quartiles), the height above the
    floor, the distance to walls, the nearest class shares (:func:`obstacle_distances` at the voxel
    centres), the path's length and its voxels' mean kappa."""
    from jaxguide.planning import astar
    from jaxguide.planning.kappa import kappa_of
    from jaxguide.voxels import make_map
    from jaxguide.world import World

    occ = np.asarray(occupied, bool)
    m = make_map(occ, True, origin=origin, voxel=voxel)
    world = World.from_map(m, params)
    path = astar(world, np.asarray(start, float), np.asarray(goal, float), params)
    w = np.asarray(path.waypoints, float)
    d2 = np.asarray(world.host_field().d2)[tuple(np.asarray(path.indices).T)]
    dist = obstacle_distances(occ, origin, voxel, w)
    q = np.percentile(d2, [25, 50, 75])
    share = {c: float(np.mean(dist["nearest"] == n)) for n, c in enumerate(CLASSES)}
    return dict(start=[float(v) for v in start], goal=[float(v) for v in goal], voxels=int(len(w)),
                length_m=float(np.linalg.norm(np.diff(w, axis=0), axis=1).sum()),
                d2_median_m=float(q[1]), d2_quartiles_m=[float(q[0]), float(q[2])], d2_mean_m=float(d2.mean()),
                height_above_floor_median_m=float(np.median(dist["d_floor"])),
                walls_mean_m=_mean(dist["d_walls"]), nearest_share=share,
                kappa_mean=float(kappa_of(d2, params).mean()))
