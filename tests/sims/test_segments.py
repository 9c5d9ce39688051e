"""sims.segments: per-goal segments of a mission trajectory against brute force, and the kappa minimum."""

import numpy as np
import pytest

import jaxguide
from sims.segments import (
    CLASSES,
    kappa_minimum,
    obstacle_distances,
    pair_by_goal,
    path_profile,
    segment_bounds,
    segment_stats,
    summary,
)

ORIGIN = np.array([-0.3, 0.2, 0.1])
VOXEL = np.array([0.2, 0.25, 0.3])


def _room(rng):
    """A 9 x 8 x 7 room: floor (k = 0), ceiling (k = 6), a wall at i = 0, a pillar, a step and random clutter."""
    occ = np.zeros((9, 8, 7), bool)
    occ[:, :, 0] = occ[:, :, 6] = True
    occ[0, :, :] = True
    occ[5, 4, 1:4] = True  # pillar, not to the ceiling: a ceiling above it at k = 4 .. 5 is open
    occ[6:, :3, 1] = True  # a step: the floor is higher there
    occ |= rng.random(occ.shape) < 0.03
    return occ


def _brute(occ, p):
    """Per point: (d_O, d_walls, d_floor, d_ceiling, nearest) by loops over every occupied voxel."""
    idx = np.argwhere(occ)
    c = ORIGIN + idx * VOXEL
    i, j, k = np.clip(np.floor((p - ORIGIN) / VOXEL + 0.5).astype(int), 0, np.array(occ.shape) - 1)
    d_O = np.min(np.linalg.norm(c - p, axis=1))
    own = ORIGIN + np.array([i, j, k]) * VOXEL  # the layer distance is read at the position's voxel centre
    lay = idx[:, 2] == k
    d_w = np.min(np.linalg.norm((c[lay] - own)[:, :2], axis=1)) if lay.any() else np.inf
    col = (idx[:, 0] == i) & (idx[:, 1] == j)
    below = col & (idx[:, 2] < k)
    above = col & (idx[:, 2] > k)
    d_f = p[2] - c[below, 2].max() if below.any() else np.inf
    d_c = c[above, 2].min() - p[2] if above.any() else np.inf
    near = int(np.argmin([d_f, d_c, d_w]))
    return d_O, d_w, d_f, d_c, near


def _trajectory(rng, n=240):
    t = np.arange(n) * 0.05
    r = np.stack([rng.uniform(-0.1, 1.4, n), rng.uniform(0.3, 1.9, n), rng.uniform(0.25, 1.8, n)], axis=1)
    x = np.zeros((n, 12))
    x[:, 0:3] = r
    x[:, 6:9] = rng.normal(size=(n, 3))
    return t, x


def test_obstacle_distances_are_brute_force():
    rng = np.random.default_rng(7)
    occ = _room(rng)
    _, x = _trajectory(rng)
    got = obstacle_distances(occ, ORIGIN, VOXEL, x[:, 0:3])
    for n, p in enumerate(x[:, 0:3]):
        d_O, d_w, d_f, d_c, near = _brute(occ, p)
        assert got["d_O"][n] == pytest.approx(d_O, rel=1e-12)
        for key, want in (("d_walls", d_w), ("d_floor", d_f), ("d_ceiling", d_c)):
            assert got[key][n] == pytest.approx(want, rel=1e-9) if np.isfinite(want) else np.isinf(got[key][n]), key
        assert got["nearest"][n] == near
    # the hand-built parts are met: every class is nearest somewhere; the 3-D distance is at most the
    # distance to the column's floor / ceiling centre (within half a voxel's horizontal diagonal)
    assert set(np.unique(got["nearest"])) == {0, 1, 2}
    half = 0.5 * np.linalg.norm(VOXEL[:2])
    assert np.all(got["d_O"] <= np.sqrt(np.minimum(got["d_floor"], got["d_ceiling"]) ** 2 + half**2) + 1e-12)


def test_segments_are_brute_force_and_sum_to_the_trajectory():
    rng = np.random.default_rng(11)
    occ = _room(rng)
    t, x = _trajectory(rng)
    goal_t = np.array([0.0, 2.0, 2.0, 7.3, 11.0])  # an empty segment (two choices at 2.0 s) and a late last one
    goals = rng.uniform(0, 1, (5, 3))
    end = 12.5
    segs = segment_stats(t, x, goal_t, goals, occ, ORIGIN, VOXEL, end_time=end)
    assert [s["segment"] for s in segs] == list(range(5))
    r, v = x[:, 0:3], x[:, 6:9]
    bf = [_brute(occ, p) for p in r]
    for i, s in enumerate(segs):
        hi = goal_t[i + 1] if i + 1 < len(goal_t) else np.inf
        j = [n for n in range(len(t)) if goal_t[i] <= t[n] < hi]
        assert s["samples"] == len(j)
        assert s["t_start_s"] == goal_t[i] and s["t_end_s"] == (goal_t[i + 1] if i + 1 < len(goal_t) else end)
        assert s["duration_s"] == pytest.approx(s["t_end_s"] - s["t_start_s"])
        assert s["goal"] == pytest.approx(goals[i].tolist(), abs=5e-4)
        if not j:
            assert s["nearest"] is None and np.isnan(s["mean_distance_to_O_m"]) and s["distance_flown_m"] == 0
            continue
        assert s["distance_flown_m"] == pytest.approx(sum(np.linalg.norm(r[n] - r[n - 1]) for n in j if n > 0))
        assert s["mean_speed_mps"] == pytest.approx(np.mean([np.linalg.norm(v[n]) for n in j]))
        assert s["mean_z_m"] == pytest.approx(np.mean(r[j, 2]))
        for key, col in (("mean_distance_to_O_m", 0), ("mean_distance_to_walls_m", 1),
                         ("mean_height_above_floor_m", 2), ("mean_distance_to_ceiling_m", 3)):
            vals = [bf[n][col] for n in j if np.isfinite(bf[n][col])]
            assert s[key] == pytest.approx(np.mean(vals)), key
        counts = np.bincount([bf[n][4] for n in j], minlength=3)
        assert s["nearest"] == CLASSES[int(counts.argmax())]
        assert s["nearest_share"] == pytest.approx({c: counts[m] / len(j) for m, c in enumerate(CLASSES)})
    assert segs[1]["samples"] == 0 and segs[2]["samples"] > 0  # 2.0 .. 2.0 is empty; t = 2.0 belongs to segment 2
    tot = summary(segs)
    assert tot["samples"] == len(t)
    assert tot["distance_flown_m"] == pytest.approx(np.linalg.norm(np.diff(r, axis=0), axis=1).sum())
    assert tot["mean_speed_mps"] == pytest.approx(np.linalg.norm(v, axis=1).mean())
    assert tot["mean_distance_to_O_m"] == pytest.approx(np.mean([b[0] for b in bf]))
    assert tot["duration_s"] == pytest.approx(end)


def test_segment_bounds_and_events():
    t = np.arange(10.0)
    b = segment_bounds(t, [1.0, 4.0])
    assert [list(j) for _, _, j in b] == [[0, 1, 2, 3], [4, 5, 6, 7, 8, 9]]  # samples before the first choice join it
    assert b[-1][1] == 9.0
    with pytest.raises(ValueError, match="non-decreasing"):
        segment_bounds(t, [4.0, 1.0])
    occ = np.zeros((4, 4, 4), bool)
    occ[:, :, 0] = True
    x = np.zeros((10, 12))
    x[:, 0:3] = [0.3, 0.3, 0.5]
    events = [dict(t=1.0, kind="goal", point=[0, 0, 0], partition=3), dict(t=3.0, kind="detected", gain=80),
              dict(t=4.0, kind="goal", point=[1, 1, 1], partition=5),
              dict(t=6.0, kind="exclude", partition=5, why="planner: no path", temporary=False)]
    segs = segment_stats(t, x, [1.0, 4.0], [[0, 0, 0], [1, 1, 1]], occ, (0, 0, 0), 0.2, events=events)
    assert [s["how"] for s in segs] == ["detected", "excluded: planner: no path"]
    assert segs[0]["nearest"] == "floor" and segs[0]["mean_height_above_floor_m"] == pytest.approx(0.5)
    assert np.isinf(obstacle_distances(occ, (0, 0, 0), 0.2, x[:1, 0:3])["d_ceiling"][0])
    with pytest.raises(ValueError, match="goal_t"):
        segment_stats(t, x, [1.0], [[0, 0, 0], [1, 1, 1]], occ, (0, 0, 0), 0.2)


@pytest.mark.parametrize("preset, d_star", [(jaxguide.TACTICAL, 1.2), (jaxguide.RECKLESS, 1.0)])
def test_kappa_minimum_is_the_band_middle(preset, d_star):
    k = kappa_minimum(preset)
    assert k["d_star_m"] == pytest.approx(d_star, abs=2e-4)
    assert k["kappa_min"] == pytest.approx(float(preset.guidance.mu8), abs=1e-6)


def test_open_room_path_flies_at_d_star_above_the_floor():
    """A room 6 m wide and 3 m high, start and goal at 0.6 m: the tactical A* path climbs to d* = 1.2 m
    above the floor (its nearest obstacle) and the reckless one to 1.0 m; neither hugs a wall."""
    occ = np.zeros((40, 30, 16), bool)
    occ[:, :, 0] = occ[:, :, -1] = True
    occ[0, :, :] = occ[-1, :, :] = occ[:, 0, :] = occ[:, -1, :] = True
    for preset, d_star in ((jaxguide.TACTICAL, 1.2), (jaxguide.RECKLESS, 1.0)):
        pp = path_profile(occ, (0, 0, 0), 0.2, (1.0, 3.0, 0.6), (7.0, 3.0, 0.6), preset)
        assert pp["d2_median_m"] == pytest.approx(d_star, abs=1e-9)
        assert pp["height_above_floor_median_m"] == pytest.approx(d_star, abs=1e-9)
        assert pp["nearest_share"]["floor"] > 0.8
        assert pp["walls_mean_m"] > 2.0


def test_pair_by_goal_matches_the_nearest_long_enough_goal():
    def seg(i, goal, dur, d):
        return dict(segment=i, goal=goal, duration_s=dur, samples=10, mean_distance_to_O_m=d)

    a = [seg(0, [0, 0, 0], 10, 1.2), seg(1, [5, 0, 0], 10, 1.1), seg(2, [9, 9, 9], 10, 1.0), seg(3, [0, 0, 0], 1, 0.1)]
    b = [seg(0, [0.5, 0, 0], 10, 0.9), seg(1, [0.1, 0, 0], 2, 3.0), seg(2, [5, 0.8, 0], 6, 1.7)]
    p = pair_by_goal(a, b)
    assert [(q["a"], q["b"]) for q in p] == [(1, 2), (0, 0)]  # b's segment 1 is too short, a's 2 has no match
    assert p[0]["diff_distance_to_O_m"] == pytest.approx(-0.6) and p[1]["diff_distance_to_O_m"] == pytest.approx(0.3)
    assert pair_by_goal(a, b, max_goal_m=0.6) == p[1:]


def test_degenerate_segments_and_bad_input():
    """Tied goal times give a zero-length segment (no samples: nan means, nearest None); a goal after the
    end, an empty or unsorted trajectory raise named errors (a negative duration was returned before)."""
    occ = np.zeros((5, 5, 5), bool)
    occ[:, :, 0] = True
    t = np.linspace(0.0, 2.0, 21)
    x = np.zeros((21, 12))
    x[:, 2] = 0.4
    segs = segment_stats(t, x, [0.0, 0.0, 1.0], np.zeros((3, 3)), occ, (0, 0, 0), 0.2)
    assert segs[0]["duration_s"] == 0.0 and segs[0]["samples"] == 0 and segs[0]["nearest"] is None
    assert np.isnan(segs[0]["mean_distance_to_O_m"])
    assert sum(s["samples"] for s in segs) == len(t) and all(s["duration_s"] >= 0 for s in segs)
    with pytest.raises(ValueError, match="after the segments' end"):
        segment_stats(t, x, [0.0, 5.0], np.zeros((2, 3)), occ, (0, 0, 0), 0.2)
    with pytest.raises(ValueError, match="t is empty"):
        segment_stats(np.zeros(0), np.zeros((0, 12)), [0.0], np.zeros((1, 3)), occ, (0, 0, 0), 0.2)
    with pytest.raises(ValueError, match="t must be non-decreasing"):
        segment_stats(t[::-1], x, [0.0], np.zeros((1, 3)), occ, (0, 0, 0), 0.2)
