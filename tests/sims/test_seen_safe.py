"""The frontier cut's safety mask :func:`sims.mission_paths.seen_safe` and :func:`mark_sphere` against
brute-force NumPy definitions (loops over voxels, no SciPy), on hand-built adversarial cases (the stop-26
collision voxels, exact distance ties, grid edges) and random maps (hypothesis)."""

import itertools

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from sims.mission_paths import mark_sphere, seen_safe


def _brute(explored, occupied, voxel, radius, column=0, known_free=None):
    """Seen: explored or known free; unseen: not seen and (at most half of the in-grid 26-neighbours seen, or a
    known-occupied neighbour); safe: no unseen centre within ``radius`` (inclusive), and each voxel within
    ``column`` voxels straight up or down seen or next to a seen voxel (26-neighbourhood)."""
    seen = explored if known_free is None else explored | known_free
    k = occupied & explored
    shape = seen.shape
    unseen = np.zeros(shape, bool)
    loose = np.zeros(shape, bool)
    for i in itertools.product(*map(range, shape)):
        if seen[i]:
            continue
        nb = [tuple(np.add(i, o)) for o in itertools.product((-1, 0, 1), repeat=3) if any(o)]
        nb = [j for j in nb if all(0 <= j[a] < shape[a] for a in range(3))]
        n_seen = sum(seen[j] for j in nb)
        unseen[i] = n_seen * 2 <= len(nb) or any(k[j] for j in nb)
        loose[i] = not any(seen[j] for j in nb)
    vox = np.broadcast_to(np.asarray(voxel, float), (3,))
    u_idx = np.argwhere(unseen)
    safe = np.ones(shape, bool)
    for i in itertools.product(*map(range, shape)):
        if len(u_idx):
            d = np.sqrt((((u_idx - np.asarray(i)) * vox) ** 2).sum(axis=1))
            safe[i] = not (d <= radius + 1e-9).any()
        safe[i] &= not loose[i[0], i[1], max(i[2] - column, 0):i[2] + column + 1].any()
    return safe


def test_the_stop_26_collision_voxels_are_unseen():
    e = np.ones((9, 9, 9), bool)
    occ = np.zeros_like(e)
    e[4, 4, 4] = False  # a ray gap in free space (26 seen neighbours): seen
    assert seen_safe(e, occ, 0.2, 0.45, 3).all()
    occ[4, 5, 4] = True  # ...unless a neighbour is a known obstacle (random seed 11: 2 known O neighbours)
    s = seen_safe(e, occ, 0.2, 0.45, 3)
    assert not s[4, 4, 4] and not s[4, 2, 4] and s[4, 1, 4]  # the ball: 0.4 m beside unsafe, 0.6 m safe
    assert not s[5, 6, 4] and s[6, 6, 4]  # (1, 2, 0) voxels = 0.447 m < 0.45: unsafe; (2, 2, 0) = 0.566 m: safe
    np.testing.assert_array_equal(s, _brute(e, occ, 0.2, 0.45, 3))
    occ[4, 5, 4] = False
    # random seed 15: an unexplored voxel with only 3 of 26 neighbours explored (the UAV descended onto it)
    e[:] = True
    e[3:6, 3:6, 3:6] = False
    e[3, 3, 3] = e[3, 4, 3] = e[4, 3, 3] = True
    s = seen_safe(e, occ, 0.2, 0.45, 3)
    assert not s[4, 4, 4] and s[4, 4, 8] and s[0, 0, 0]
    np.testing.assert_array_equal(s, _brute(e, occ, 0.2, 0.45, 3))
    # the column: a voxel 3 voxels below with no seen neighbour makes the path voxel unsafe, 4 below does not
    e[:] = True
    e[2:7, 2:7, 0:3] = False
    s = seen_safe(e, occ, 0.2, 0.0, 3)
    assert not s[4, 4, 4] and s[4, 4, 5] and not s[4, 4, 1]
    # the same voxels known free (swept by the UAV's sphere): safe there
    kf = ~e
    kf[4, 4, 0] = False  # one voxel left unseen: 4 voxels below the path voxel, outside the ball, in the column
    s = seen_safe(e, occ, 0.2, 0.45, 3, kf)
    assert s.all()  # its neighbours are all seen, none is known O: a gap between rays
    occ[4, 5, 0] = e[4, 5, 0] = True  # now beside a known obstacle: unseen, and the ball (0.45 m) around it unsafe
    s = seen_safe(e, occ, 0.2, 0.45, 3, kf)
    assert not s[4, 4, 0] and not s[4, 4, 2] and s[4, 4, 3] and not s[4, 2, 0] and s[4, 1, 0]
    np.testing.assert_array_equal(s, _brute(e, occ, 0.2, 0.45, 3, kf))
    occ[4, 5, 0] = e[4, 5, 0] = False
    occ[4, 4, 4] = True  # an unexplored occupied voxel is not O: the true map's unseen part is not read
    e[:] = True
    e[4, 4, 4] = False
    assert seen_safe(e, occ, 0.2, 0.45, 3).all()


def test_nothing_seen_is_all_unsafe_and_non_cubic_voxels():
    e = np.zeros((5, 6, 7), bool)
    assert not seen_safe(e, e, 0.2, 0.45).any()
    rng = np.random.default_rng(3)
    e = rng.random((6, 5, 7)) < 0.8
    occ = rng.random(e.shape) < 0.2
    for vox, col in (((0.2, 0.3, 0.1), 2), ((0.25, 0.25, 0.25), 0)):
        np.testing.assert_array_equal(seen_safe(e, occ, vox, 0.5, col), _brute(e, occ, vox, 0.5, col))


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 2**31 - 1), st.floats(0.3, 0.95), st.sampled_from([0.0, 0.2, 0.4, 0.45]),
       st.integers(0, 3), st.booleans())
@example(seed=0, p_e=0.9, radius=0.4, column=0, with_kf=False)  # exact ties: 2 voxels at 0.4 m are unsafe
def test_matches_brute_force(seed, p_e, radius, column, with_kf):
    rng = np.random.default_rng(seed)
    shape = tuple(int(n) for n in rng.integers(2, 7, size=3))
    e = rng.random(shape) < p_e
    occ = rng.random(shape) < 0.3
    kf = (rng.random(shape) < 0.3) if with_kf else None
    np.testing.assert_array_equal(seen_safe(e, occ, 0.2, radius, column, kf),
                                  _brute(e, occ, 0.2, radius, column, kf))


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 2**31 - 1), st.floats(0.05, 0.7), st.booleans())
@example(seed=1, radius=0.2, strict=True)  # centres exactly 1 voxel away: in unless strict
def test_mark_sphere_matches_brute_force(seed, radius, strict):
    rng = np.random.default_rng(seed)
    shape, origin, vox = (7, 6, 5), np.array([0.3, -0.2, 0.1]), np.array([0.2, 0.2, 0.25])
    pts = origin + rng.integers(-1, 8, size=(3, 3)) * vox + rng.choice([0.0, 0.07], size=(3, 3))
    got = mark_sphere(np.zeros(shape, bool), origin, vox, pts, radius, strict=strict)
    want = np.zeros(shape, bool)
    for i in itertools.product(*map(range, shape)):
        d = np.sqrt(((origin + np.asarray(i) * vox - pts) ** 2).sum(axis=1))
        want[i] = bool(((d < radius) if strict else (d <= radius + 1e-9)).any())
    np.testing.assert_array_equal(got, want)


def test_mark_sphere_empty_balls_and_no_points():
    m = np.zeros((4, 4, 4), bool)
    origin, vox = np.zeros(3), 0.2
    at_centre = np.array([[0.2, 0.2, 0.2]])
    assert not mark_sphere(m.copy(), origin, vox, at_centre, -0.1).any()  # negative radius: not a 0.1 m ball
    assert not mark_sphere(m.copy(), origin, vox, at_centre, 0.0, strict=True).any()
    got = mark_sphere(m.copy(), origin, vox, at_centre, 0.0)  # radius 0, inclusive: the voxel at the point
    assert got.sum() == 1 and got[1, 1, 1]
    assert not mark_sphere(m.copy(), origin, vox, np.zeros((0, 3)), 1.0).any()
    outside = mark_sphere(m.copy(), origin, vox, np.array([[-5.0, -5.0, -5.0]]), 0.3)  # beyond the map edge
    assert not outside.any()


def test_seen_safe_bad_input_named_errors():
    e = np.ones((3, 4, 5), bool)
    with pytest.raises(ValueError, match="one shape"):
        seen_safe(e, np.zeros((3, 4, 4), bool), 0.2, 0.45)
    with pytest.raises(ValueError, match="one shape"):
        seen_safe(e, e, 0.2, 0.45, 0, np.zeros((4, 4, 5), bool))
    with pytest.raises(ValueError, match="radius >= 0"):
        seen_safe(e, e, 0.2, -0.1)
    with pytest.raises(ValueError, match="column >= 0"):
        seen_safe(e, e, 0.2, 0.4, -1)
    assert seen_safe(np.ones((1, 1, 1), bool), np.zeros((1, 1, 1), bool), 0.2, 0.45, 3).all()  # one voxel
