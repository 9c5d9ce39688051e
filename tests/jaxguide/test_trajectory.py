"""Trajectory stage (issue 15 item 4): arclength resampling against an independent NumPy reference."""

import doctest
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.integrate import cumulative_trapezoid

import jaxguide as jg
from jaxguide import trajectory
from jaxguide.params import ParameterError
from jaxguide.status import Status, ok
from jaxguide.trajectory import MIN_GAP, N_GRID, Trajectory, schedule

P0 = jg.TACTICAL
TAU = P0.guidance.n_t * P0.guidance.dT  # 0.5 s per row
VOX = 0.2


# ----------------------------------------------------------------------------------------------
# the independent reference: np.interp on the cumulative arclength of the deduplicated path


def ref_schedule(path, v=0.4, tau=TAU, profile=None, n_grid=N_GRID):
    """(rows f[n, 3], arclengths f[n]) by a plain loop: s_j = j v tau (or t^-1(j tau)) while <= S - MIN_GAP."""
    P = np.asarray(path, float)
    keep = np.concatenate([[True], np.any(P[1:] != P[:-1], axis=1)])
    Q = P[keep]
    c = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(Q, axis=0), axis=1))])
    S = c[-1]
    if S < MIN_GAP:
        return P[-1:].copy(), np.array([S])
    if profile is None:
        s_at = lambda j: j * tau * v  # noqa: E731
    else:
        sg = np.linspace(0.0, S, n_grid)
        tg = cumulative_trapezoid(1.0 / np.asarray(profile(sg, S, None)), sg, initial=0.0)
        s_at = lambda j: np.interp(j * tau, tg, sg)  # noqa: E731
    s, j = [0.0], 1
    while s_at(j) <= S - MIN_GAP:
        s.append(s_at(j))
        j += 1
    s = np.array(s + [S])
    rows = np.stack([np.interp(s, c, Q[:, k]) for k in range(3)], -1)
    rows[-1] = P[-1]
    return rows, s


def voxel_path(steps, start=(0.0, 0.0, 1.0)):
    """A 26-connected voxel path (0.2 m voxels) from lattice steps."""
    idx = np.concatenate([[[0, 0, 0]], np.cumsum(np.asarray(steps), axis=0)])
    return np.asarray(start) + VOX * idx


STRAIGHT = voxel_path([[1, 0, 0]] * 7)
L_SHAPED = voxel_path([[1, 0, 0]] * 4 + [[0, 1, 0]] * 5)
ZIGZAG = voxel_path([[1, 1, 0], [1, -1, 0], [1, 0, 0], [1, 1, 1], [0, 1, 1], [1, 1, 0], [1, -1, -1], [0, 0, 1]])
TWO = np.array([[0.1, -0.3, 1.0], [1.3, 0.4, 1.7]])
PATHS = {"straight": STRAIGHT, "L": L_SHAPED, "zigzag": ZIGZAG, "two": TWO}


def valid(t):
    n = int(t.length)
    return np.asarray(t.waypoints)[:n], np.asarray(t.arclength)[:n], n


def assert_mpc_ready(t, path):
    """Finite rows, padding repeats the end, no two equal consecutive valid rows, the end exact."""
    W = np.asarray(t.waypoints)
    rows, _, n = valid(t)
    assert np.all(np.isfinite(W)) and np.all(np.isfinite(np.asarray(t.times)))
    assert np.array_equal(rows[-1], np.asarray(path, float)[-1])  # bit for bit
    assert np.array_equal(W[n:], np.broadcast_to(rows[-1], W[n:].shape))
    if n > 1:
        assert np.all(np.linalg.norm(np.diff(rows, axis=0), axis=1) >= MIN_GAP)
    np.testing.assert_array_equal(np.asarray(t.mask), np.arange(t.max_len) < n)
    assert ok(int(t.status))


# ----------------------------------------------------------------------------------------------
# against the reference


@pytest.mark.parametrize("name", sorted(PATHS))
@pytest.mark.parametrize("v", [0.4, 1.9])
def test_matches_numpy_reference(name, v):
    path = PATHS[name]
    t = schedule(path, P0.replace(nominal_speed=v))
    rows, arc, n = valid(t)
    ref, s = ref_schedule(path, v)
    assert n == len(ref)
    np.testing.assert_allclose(rows, ref, rtol=0, atol=1e-12)
    np.testing.assert_allclose(arc, s, rtol=0, atol=1e-12)
    np.testing.assert_allclose(np.asarray(t.times)[:n], np.arange(n) * TAU, rtol=0, atol=1e-12)
    np.testing.assert_allclose(np.asarray(t.speed), v, rtol=0, atol=1e-15)
    assert t.max_len == math.ceil(s[-1] / (v * TAU)) + 2  # the default L_max
    assert_mpc_ready(t, path)


def test_voxel_path_speed_is_uniform():
    # the planner's steps are 0.2, 0.28 and 0.35 m; after scheduling every interior row is 0.2 m of arclength
    t = schedule(ZIGZAG, P0)
    _, arc, n = valid(t)
    np.testing.assert_allclose(np.diff(arc)[:-1], 0.4 * TAU, rtol=0, atol=1e-12)
    assert 0 < arc[-1] - arc[-2] <= 0.4 * TAU + MIN_GAP


def test_planner_path_object():
    from jaxguide.planning import astar

    d2 = np.full((10, 4, 4), np.inf)
    p = astar(d2, (0.0, 0.2, 0.2), (1.8, 0.2, 0.2), P0, voxel=0.2)
    t = schedule(p, P0)
    ref, _ = ref_schedule(p.waypoints)
    np.testing.assert_allclose(valid(t)[0], ref, rtol=0, atol=1e-12)
    assert_mpc_ready(t, p.waypoints)


def test_one_waypoint_path_is_hold():
    p = np.array([[0.3, 0.2, 1.1]])
    t = schedule(p, P0)
    assert int(t.length) == 1 and np.array_equal(np.asarray(t.waypoints), np.broadcast_to(p[0], (t.max_len, 3)))
    assert np.all(np.asarray(t.times) == 0.0)
    assert_mpc_ready(t, p)


def test_repeated_points_are_deduplicated():
    dup = np.concatenate([L_SHAPED[:1], L_SHAPED[:4], L_SHAPED[3:5], L_SHAPED[4:], L_SHAPED[-1:]])
    assert np.any(np.all(np.diff(dup, axis=0) == 0, axis=1))
    a, b = schedule(dup, P0, max_len=16), schedule(L_SHAPED, P0, max_len=16)
    np.testing.assert_allclose(np.asarray(a.waypoints), np.asarray(b.waypoints), rtol=0, atol=1e-15)
    assert int(a.length) == int(b.length)
    assert_mpc_ready(a, dup)
    same = np.repeat(L_SHAPED[2:3], 4, axis=0)  # every point equal: a point path
    t = schedule(same, P0)
    assert int(t.length) == 1 and np.array_equal(np.asarray(t.waypoints)[0], same[0])


def test_exact_multiple_of_spacing_has_no_duplicate_final_sample():
    h = 0.4 * TAU
    for k in (1, 5, 7, 13):
        path = np.array([[0.0, 0.0, 1.0], [k * h, 0.0, 1.0]])
        t = schedule(path, P0)
        rows, arc, n = valid(t)
        assert n == k + 1, (k, n)
        np.testing.assert_allclose(np.diff(arc), h, rtol=0, atol=1e-12)  # the last gap is a full h
        assert_mpc_ready(t, path)
    # a remainder below MIN_GAP: that interior sample is dropped, the last gap is h + remainder
    path = np.array([[0.0, 0.0, 1.0], [5 * h + 0.5 * MIN_GAP, 0.0, 1.0]])
    rows, arc, n = valid(schedule(path, P0))
    assert n == 6 and abs(arc[-1] - arc[-2] - (h + 0.5 * MIN_GAP)) < 1e-12
    # just above MIN_GAP: kept, a short last gap
    path = np.array([[0.0, 0.0, 1.0], [5 * h + 2 * MIN_GAP, 0.0, 1.0]])
    rows, arc, n = valid(schedule(path, P0))
    assert n == 7 and abs(arc[-1] - arc[-2] - 2 * MIN_GAP) < 1e-12


def test_tiny_paths():
    a = np.array([0.0, 0.0, 1.0])
    for d in (0.05, 0.19999, 1e-5):
        path = np.stack([a, a + [d, 0, 0]])
        t = schedule(path, P0)
        rows, _, n = valid(t)
        assert n == 2 and np.array_equal(rows, path)  # start and end, one short gap
        assert_mpc_ready(t, path)
    path = np.stack([a, a + [1e-9, 0, 0]])  # shorter than MIN_GAP: the end alone
    t = schedule(path, P0)
    assert int(t.length) == 1 and np.array_equal(np.asarray(t.waypoints)[0], path[1])


PAD, ROWS = 8, 1024  # the property tests use one padded shape (one compile): L = 8 rows, L_max = 1024


@st.composite
def polylines(draw):
    """(path padded to PAD rows, its number of valid rows n in [2, PAD])."""
    n = draw(st.integers(2, PAD))
    pts = draw(st.lists(st.tuples(*[st.floats(-2, 2, allow_nan=False)] * 3), min_size=n, max_size=n))
    path = np.array(pts, float)
    return np.concatenate([path, np.zeros((PAD - n, 3))]), n


@settings(max_examples=60, deadline=None)
@given(padded=polylines(), v=st.floats(0.1, 2.0))
def test_spacing_property(padded, v):
    path, k = padded
    t = schedule(path, P0.replace(nominal_speed=v), length=k, max_len=ROWS)
    path = path[:k]
    rows, arc, n = valid(t)
    ref, s = ref_schedule(path, v)
    assert n == len(ref)
    np.testing.assert_allclose(rows, ref, rtol=0, atol=1e-9)
    h = v * TAU
    if n > 1:
        gaps = np.diff(arc)
        np.testing.assert_allclose(gaps[:-1], h, rtol=0, atol=1e-9)  # every pair but the last
        assert MIN_GAP - 1e-12 <= gaps[-1] < h + MIN_GAP + 1e-9
        assert np.all(np.linalg.norm(np.diff(rows, axis=0), axis=1) <= gaps + 1e-9)  # chords <= arcs
    assert_mpc_ready(t, path)


# ----------------------------------------------------------------------------------------------
# a speed profile


def slow_at_goal(s, S, params):
    """0.8 m/s, falling linearly to 0.2 m/s at the goal."""
    return 0.8 - 0.6 * s / S


def test_profile_matches_numpy_time_integral():
    for path in (ZIGZAG, L_SHAPED, TWO):
        t = schedule(path, P0, profile=slow_at_goal)
        rows, arc, n = valid(t)
        ref, s = ref_schedule(path, profile=slow_at_goal)
        assert n == len(ref)
        np.testing.assert_allclose(rows, ref, rtol=0, atol=1e-12)
        np.testing.assert_allclose(arc, s, rtol=0, atol=1e-12)
        np.testing.assert_allclose(np.asarray(t.speed)[:n], slow_at_goal(s, s[-1], None), rtol=0, atol=1e-12)
        assert_mpc_ready(t, path)


def test_profile_matches_the_exact_solution():
    # v(s) = a - b s: ds/dt = a - b s  ->  s(t) = (a / b) (1 - exp(-b t)); trapezoid error O(grid^2)
    S = float(np.linalg.norm(np.diff(ZIGZAG, axis=0), axis=1).sum())
    a, b = 0.8, 0.6 / S
    rows, arc, n = valid(schedule(ZIGZAG, P0, profile=slow_at_goal))
    exact = (a / b) * (1 - np.exp(-b * TAU * np.arange(n - 1)))
    np.testing.assert_allclose(arc[:-1], exact, rtol=0, atol=1e-6)
    constant = schedule(ZIGZAG, P0, profile=lambda s, S, p: jnp.full_like(s, 0.4))
    np.testing.assert_allclose(np.asarray(constant.waypoints), np.asarray(schedule(ZIGZAG, P0).waypoints),
                               rtol=0, atol=1e-12)


# ----------------------------------------------------------------------------------------------
# transforms: jit, vmap, no recompile


def test_jit_equals_eager_and_does_not_recompile():
    f = jax.jit(schedule, static_argnames=("max_len", "profile"))
    for profile in (None, slow_at_goal):
        eager = schedule(ZIGZAG, P0, profile=profile, max_len=24)
        jitted = f(ZIGZAG, P0, profile=profile, max_len=24)
        for a, b in zip(jax.tree_util.tree_leaves(eager), jax.tree_util.tree_leaves(jitted), strict=True):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=0, atol=1e-14)
    h = jax.jit(lambda p, prm: schedule(p, prm, max_len=24))
    h(ZIGZAG, P0)
    other = ZIGZAG + np.array([0.4, -0.2, 0.6])  # a second path of the same shape, another speed
    t = h(other, P0.replace(nominal_speed=0.55))
    assert h._cache_size() == 1
    np.testing.assert_allclose(valid(t)[0], ref_schedule(other, 0.55)[0], rtol=0, atol=1e-12)
    # padded paths of different lengths: one compile of the padded shape
    g = jax.jit(lambda p, n: schedule(p, P0, length=n, max_len=24))
    pad = np.concatenate([L_SHAPED, np.full((6, 3), np.nan)])  # padding is ignored, NaN included
    for k in (10, 4, 1, 7):
        t = g(pad, k)
        rows, _, n = valid(t)
        ref, _ = ref_schedule(L_SHAPED[:k])
        assert n == len(ref)
        np.testing.assert_allclose(rows, ref, rtol=0, atol=1e-12)
        assert ok(int(t.status))
    assert g._cache_size() == 1


def test_vmap_over_nominal_speed():
    speeds = np.array([0.2, 0.4, 0.65, 1.3])
    batch = jax.vmap(lambda v: schedule(ZIGZAG, P0.replace(nominal_speed=v), max_len=30))(speeds)
    assert batch.waypoints.shape == (4, 30, 3) and batch.mask.shape == (4, 30)
    for i, v in enumerate(speeds):
        n = int(batch.length[i])
        ref, _ = ref_schedule(ZIGZAG, v)
        assert n == len(ref)
        np.testing.assert_allclose(np.asarray(batch.waypoints[i, :n]), ref, rtol=0, atol=1e-12)
    assert np.all(np.asarray(ok(batch.status)))


def test_grad_over_nominal_speed_matches_finite_differences():
    def f(v):
        t = schedule(ZIGZAG, P0.replace(nominal_speed=v), max_len=30)
        return jnp.sum(jnp.where(t.mask[:, None], t.waypoints, 0.0) ** 2)

    v, eps = 0.43, 1e-6
    g = jax.grad(f)(v)
    fd = (f(v + eps) - f(v - eps)) / (2 * eps)
    assert np.isfinite(float(g)) and float(g) == pytest.approx(float(fd), rel=1e-6)


# ----------------------------------------------------------------------------------------------
# overflow and the two tiers of input checks


def test_overflow_raises_on_concrete_input_and_sets_status_under_jit():
    with pytest.raises(ValueError, match="needs about .* rows .* max_len = 5"):
        schedule(ZIGZAG, P0, max_len=5)
    t = jax.jit(lambda p: schedule(p, P0, max_len=5))(ZIGZAG)
    assert int(t.status) & int(Status.INVALID_INPUT) and not ok(int(t.status))
    assert int(t.length) == 5 and np.all(np.isfinite(np.asarray(t.waypoints)))
    np.testing.assert_allclose(valid(t)[0], ref_schedule(ZIGZAG)[0][:5], rtol=0, atol=1e-12)
    with pytest.raises(ValueError, match="max_len = 1"):
        schedule(TWO, P0, max_len=1)
    assert int(schedule(TWO[:1], P0, max_len=1).length) == 1  # a point path fits one row


@pytest.mark.parametrize(
    "path, match",
    [
        (np.zeros((0, 3)), r"shape \[L >= 1, 3\]"),
        (np.zeros((4, 2)), r"shape \[L >= 1, 3\]"),
        (np.zeros(3), r"shape \[L >= 1, 3\]"),
        (np.array([[0.0, 0, 0], [np.nan, 0, 0]]), "NaN/inf"),
        (np.array([[0.0, 0, 0], [np.inf, 0, 0]]), "NaN/inf"),
        (np.array([["a", "b", "c"]]), "real array"),
    ],
)
def test_malformed_paths_raise(path, match):
    with pytest.raises(ValueError, match=match):
        schedule(path, P0)


def test_length_and_max_len_checks():
    with pytest.raises(ValueError, match=r"length must be an integer in \[1, 10\]"):
        schedule(L_SHAPED, P0, length=0)
    with pytest.raises(ValueError, match="length must be"):
        schedule(L_SHAPED, P0, length=11)
    with pytest.raises(ValueError, match="length must be"):
        schedule(L_SHAPED, P0, length=2.0)
    for bad in (0, True, 2.5, "8"):
        with pytest.raises(ValueError, match="max_len must be"):
            schedule(L_SHAPED, P0, max_len=bad)
    with pytest.raises(ValueError, match="max_len .* is required under jit"):
        jax.jit(lambda p: schedule(p, P0))(L_SHAPED)
    t = jax.jit(lambda n: schedule(L_SHAPED, P0, length=n, max_len=16))(0)  # traced bad length
    assert int(t.status) & int(Status.INVALID_INPUT)


def test_profile_checks():
    with pytest.raises(ValueError, match="profile returned a non-positive .* speed"):
        schedule(ZIGZAG, P0, profile=lambda s, S, p: 0.4 - 0.4 * s / S)  # 0 at the goal
    with pytest.raises(ValueError, match="profile returned a non-positive or non-finite"):
        schedule(ZIGZAG, P0, profile=lambda s, S, p: jnp.where(s > 0.5, jnp.nan, 0.4))
    with pytest.raises(ValueError, match="profile must be a function"):
        schedule(ZIGZAG, P0, profile=0.4)
    with pytest.raises(ValueError, match="profile.*must return speeds of s's shape"):
        schedule(ZIGZAG, P0, profile=lambda s, S, p: jnp.ones(3))
    f = jax.jit(lambda p: schedule(p, P0, profile=lambda s, S, q: 0.4 - 0.4 * s / S, max_len=40))
    assert int(f(ZIGZAG).status) & int(Status.INVALID_INPUT)
    t = jax.jit(lambda p: schedule(p, P0, max_len=40))(np.array([[0.0, 0, 0], [np.nan, 0, 0]]))
    assert int(t.status) & int(Status.NONFINITE_INPUT) and np.all(np.isfinite(np.asarray(t.waypoints)))


def test_parameter_checks():
    for kw in ({"nominal_speed": 0.0}, {"nominal_speed": float("nan")}, {"nominal_speed": "0.4"},
               {"n_t": 2.5}, {"dT": -0.05}):
        name = next(iter(kw))
        with pytest.raises(ParameterError) as e:
            schedule(ZIGZAG, P0.replace(**kw))
        assert e.value.name == name and str(e.value).startswith(f"schedule: parameter {name}"), str(e.value)
    with pytest.raises(ParameterError, match="nominal_speed = 2.5 must be <= v_cap"):
        schedule(ZIGZAG, P0.replace(nominal_speed=2.5))
    with pytest.raises(ParameterError, match="nominal_speed"):
        jg.validate(P0.replace(nominal_speed=3.0))
    for p in (jg.TACTICAL, jg.RECKLESS):
        assert p.guidance.nominal_speed == 0.4
    t = jax.jit(lambda v: schedule(ZIGZAG, P0.replace(nominal_speed=v), max_len=40))(-1.0)  # traced: a bit
    assert int(t.status) & int(Status.INVALID_INPUT) and np.all(np.isfinite(np.asarray(t.waypoints)))


# ----------------------------------------------------------------------------------------------
# corner cutting


def _seg_dist(X, A, B):
    d = B - A
    u = np.clip(((X - A) @ d) / max(float(d @ d), 1e-300), 0.0, 1.0)
    return np.linalg.norm(X - (A + u[:, None] * d), axis=1)


def _dense(P, k=200):
    t = np.linspace(0, 1, k)[:, None]
    return np.concatenate([P[i] + t * (P[i + 1] - P[i]) for i in range(len(P) - 1)])


def hausdorff(P, Q):
    """Two-way Hausdorff distance of polylines P and Q (dense sampling of each against the other's segments)."""
    def one(X, R):
        return np.min(np.stack([_seg_dist(X, R[i], R[i + 1]) for i in range(len(R) - 1)]), axis=0).max()
    return max(one(_dense(P), Q), one(_dense(Q), P))


def max_turn(P):
    d = np.diff(P, axis=0)
    d = d / np.linalg.norm(d, axis=1, keepdims=True)
    return float(np.max(np.arccos(np.clip(np.sum(d[1:] * d[:-1], axis=1), -1, 1))))


# an L whose corner falls halfway between two samples (0.3 m = 1.5 h): the single-corner bound is reached
L_OFFSET = np.array([[0.0, 0.0, 1.0], [0.3, 0.0, 1.0], [0.3, 0.5, 1.0]])


@pytest.mark.parametrize("name, expected", [("L", 0.0), ("zigzag", 0.0676), ("L_offset", 0.0707)])
def test_corner_cutting_bound(name, expected):
    path = L_OFFSET if name == "L_offset" else PATHS[name]
    t = schedule(path, P0)  # 0.4 m/s: h = 0.2 m = one voxel, at most one corner per chord
    rows, _, _ = valid(t)
    h = 0.4 * TAU
    dist = hausdorff(path, rows)
    phi = max_turn(path)
    bound = 0.5 * (h + MIN_GAP) * math.sin(0.5 * phi)
    assert dist <= bound + 1e-9, (dist, bound)
    assert bound <= 0.5 * (h + MIN_GAP)
    # L: the samples land on the lattice corner (no cut); zigzag: turns up to 125 deg (bound 0.0888 m),
    # largest cut 0.0676 m; L_offset: 0.1 m on each side of a 90 degree corner, (h / 2) sin(45 deg) = 0.0707 m
    assert dist == pytest.approx(expected, abs=2e-4), dist


@settings(max_examples=30, deadline=None)
@given(padded=polylines(), v=st.floats(0.1, 2.0))
def test_corner_cutting_general_bound(padded, v):
    path, k = padded
    rows, arc, n = valid(schedule(path, P0.replace(nominal_speed=v), length=k, max_len=ROWS))
    if n < 2:
        return
    assert hausdorff(path[:k], rows) <= 0.5 * float(np.max(np.diff(arc))) + 1e-9


# ----------------------------------------------------------------------------------------------
# the package


def test_lazy_exports_and_doctest():
    assert jg.schedule is schedule and jg.Trajectory is Trajectory
    assert "schedule" in jg.__all__ and "Trajectory" in dir(jg)
    res = doctest.testmod(trajectory, optionflags=doctest.NORMALIZE_WHITESPACE)
    assert res.failed == 0 and res.attempted >= 1
    leaves, tree = jax.tree_util.tree_flatten(schedule(TWO, P0))
    assert len(leaves) == 6 and isinstance(jax.tree_util.tree_unflatten(tree, leaves), Trajectory)
