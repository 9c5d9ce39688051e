"""Tests of jaxguide.corridors: Bubble Bath against the NumPy reference, geometric guarantees,
status bits, the LP solver, box_polytope and the MDCA / SFC baselines."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st
from scipy.optimize import linprog

from jaxguide import TACTICAL, Status
from jaxguide.corridors import (
    DEFAULT_CHILDREN,
    ObstaclePoints,
    box_polytope,
    bubble_bath,
    bubble_bath_path,
    bubble_window,
    iris,
    is_bounded,
    mdca,
    pad_map,
    polytope_volume,
    pyramid_cell,
    sfc,
)
from jaxguide.corridors.lp import _smallest3, _vertex_walk, lp_active
from jaxguide.pyramids import alpha_max, pyramid_axes
from jaxguide.reference.corridors_numpy import bubble_bath_np, cell_np
from jaxguide.voxels import VoxelMap

SHAPE = (12, 12, 10)
ORIGIN = np.array([0.1, -0.3, 0.0])
VOX = 0.2
# small horizon radius so the gather window (and the compile) stays small
P = TACTICAL.replace(v_cap=0.5, K_H=128)
W = bubble_window(P, (VOX,) * 3)
R_UAV = float(P.vehicle.radius)
MARGIN = R_UAV + 0.5 * math.sqrt(3) * VOX
HYP = settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def _map(occ, exp):
    return VoxelMap(jnp.asarray(occ), jnp.asarray(exp), jnp.asarray(ORIGIN), jnp.full(3, VOX))


@pytest.fixture(scope="session")
def bb():
    """Bubble Bath on the fixed test shape: (occ, exp, r, v) -> Polytope.

    Not wrapped in another jit: every test that calls ``bubble_bath`` with (P, W) then shares
    the one compiled program of the module's internal jit.
    """
    return lambda occ, exp, r, v: bubble_bath(_map(occ, exp), r, v, P, window=W, throw=False)


def _world(seed, density=0.06):
    rng = np.random.default_rng(seed)
    occ = rng.random(SHAPE) < density
    exp = rng.random(SHAPE) < 0.9
    return rng, occ, exp


def _pose(rng, occ, exp, centred, min_d=0.35):
    """A random pose at least min_d from every O voxel centre (centred or off-grid), and v."""
    pts = np.argwhere(occ & exp) * VOX + ORIGIN
    for _ in range(200):
        i = rng.integers(1, np.array(SHAPE) - 1)
        r = ORIGIN + i * VOX + (0.0 if centred else rng.uniform(-0.1, 0.1, 3))
        if len(pts) == 0 or np.min(np.linalg.norm(pts - r, axis=1)) > min_d:
            break
    v = rng.normal(size=3) * 0.4 if rng.random() < 0.7 else np.array([0.4, 0.0, 0.0])
    return r, v


def _frame_diag(e, U):
    return np.diag(np.asarray(U).T @ np.asarray(e.Q) @ np.asarray(U))


# ----------------------------------------------------------------------------------------------
# box polytope


def test_box_polytope():
    lo, hi = np.array([-1.0, 0.0, 0.5]), np.array([2.0, 3.0, 1.5])
    box = box_polytope(lo, hi, 32)
    assert box.F.shape == (32, 3) and box.f.shape == (32,)
    assert int(box.plane_mask.sum()) == 6 and not bool(box.plane_mask[6:].any())
    rng = np.random.default_rng(1)
    x = rng.uniform(-2, 4, (2000, 3))
    inside = np.all((x >= lo) & (x <= hi), axis=1)
    np.testing.assert_array_equal(np.asarray(box.contains(x)), inside)
    # padding rows read 0 <= 1 even without the mask
    assert np.all(np.asarray(box.F[6:]) == 0) and np.all(np.asarray(box.f[6:]) > 0)
    with pytest.raises(ValueError, match="n_p"):
        box_polytope(lo, hi, 5)
    with pytest.raises(ValueError, match="lo < hi"):
        box_polytope(hi, lo, 32)
    # jit: static n_p, traced bounds
    b2 = jax.jit(box_polytope, static_argnums=2)(lo, hi, 32)
    np.testing.assert_array_equal(np.asarray(b2.f), np.asarray(box.f))


# ----------------------------------------------------------------------------------------------
# Bubble Bath vs the NumPy reference


@HYP
@given(seed=st.integers(0, 10_000), centred=st.booleans())
def test_matches_reference(bb, seed, centred):
    rng, occ, exp = _world(seed)
    r, v = _pose(rng, occ, exp, centred)
    out = bb(occ, exp, r, v)
    ref = bubble_bath_np(_map(occ, exp), r, v, P, window=W)
    assert int(out.info.n_H) == ref.n_H
    n = min(ref.n_H, P.guidance.K_H)
    np.testing.assert_allclose(np.asarray(out.info.points)[:n], ref.H, atol=1e-12)
    np.testing.assert_allclose(_frame_diag(out.info.parent, out.info.frame), ref.q, rtol=1e-7)
    # O_c agrees except for points within 1e-6 of the (1 + mu12) threshold
    np.testing.assert_array_equal(np.asarray(out.info.oc_mask)[:n], ref.oc)
    np.testing.assert_allclose(np.asarray(out.f), ref.f, atol=1e-9)
    assert int(out.status) == ref.status


@pytest.mark.slow
@settings(max_examples=6, deadline=None)
@given(seed=st.integers(0, 10_000))
def test_chapter_rule_matches_reference(seed):
    rng, occ, exp = _world(seed)
    r, v = _pose(rng, occ, exp, True)
    m = _map(occ, exp)
    out = bubble_bath(m, r, v, P, window=W, rule="chapter", throw=False)
    ref = bubble_bath_np(m, r, v, P, window=W, rule="chapter")
    np.testing.assert_allclose(np.asarray(out.f), ref.f, atol=1e-9)
    assert int(out.status) == ref.status


# ----------------------------------------------------------------------------------------------
# geometric guarantees


@HYP
@given(seed=st.integers(0, 10_000), centred=st.booleans())
def test_excludes_O_c_body_clear_and_contains_centre(bb, seed, centred):
    rng, occ, exp = _world(seed, density=0.04)
    r, v = _pose(rng, occ, exp, centred, min_d=0.3)
    out = bb(occ, exp, r, v)
    F, f = np.asarray(out.F), np.asarray(out.f)
    oc = np.asarray(out.info.oc_mask)
    pts = np.asarray(out.info.points)[oc]
    # every point of O_c lies beyond some plane (its pyramid's) by at least the margin
    if len(pts):
        assert np.all(np.max(pts @ F.T - f, axis=1) >= MARGIN - 1e-9)
    # the UAV body at every allowed centre stays clear of every O_c voxel box (sampling)
    # samples in a 3 m cube and, so a small polytope gets some (seed 4973: 0.013 m^3, ~2 expected in the
    # cube alone), in a 0.6 m cube about r
    x = r + np.concatenate([rng.uniform(-1.5, 1.5, (4000, 3)), rng.uniform(-0.3, 0.3, (4000, 3))])
    x = x[np.all(x @ F.T <= f, axis=1)]
    assert len(x) > 0 or int(out.status) & Status.BELOW_CLEARANCE  # may be empty only that close
    for p in pts if len(x) else []:
        dbox = np.linalg.norm(np.maximum(np.abs(x - p) - VOX / 2, 0.0), axis=1)
        assert dbox.min() >= R_UAV - 1e-9
    # containment vs clearance
    clear = MARGIN / math.cos(alpha_max(8, 4))
    d_oc = np.min(np.linalg.norm(pts - r, axis=1)) if len(pts) else np.inf
    st_ = int(out.status)
    if d_oc > clear:
        assert np.all(F @ r < f)
        assert not st_ & Status.BELOW_CLEARANCE and not st_ & Status.START_OUTSIDE_POLYTOPE
    else:
        assert st_ & Status.BELOW_CLEARANCE
    assert bool(st_ & Status.START_OUTSIDE_POLYTOPE) == bool(np.max(F @ r - f) > 1e-9)


@settings(max_examples=8, deadline=None)
@given(seed=st.integers(0, 10_000))
def test_full_set_excludes_every_point_within_sensing_radius(seed):
    p = P.replace(sensing_radius=1.5)
    w = bubble_window(p, (VOX,) * 3, full_set=True)
    rng, occ, exp = _world(seed, density=0.02)
    r, v = _pose(rng, occ, exp, bool(seed % 2))
    out = bubble_bath(_map(occ, exp), r, v, p, window=w, full_set=True, throw=False)
    assert not int(out.status) & Status.H_TRUNCATED
    pts = np.argwhere(occ & exp) * VOX + ORIGIN
    near = pts[np.linalg.norm(pts - r, axis=1) <= 1.5]
    assert int(out.info.n_H) == len(near)
    F, f = np.asarray(out.F), np.asarray(out.f)
    assert np.all(np.max(near @ F.T - f, axis=1) >= MARGIN - 1e-9)


@HYP
@given(seed=st.integers(0, 10_000), centred=st.booleans())
def test_parent_and_children_ellipsoids(bb, seed, centred):
    rng, occ, exp = _world(seed)
    r, v = _pose(rng, occ, exp, centred)
    out = bb(occ, exp, r, v)
    info = out.info
    Q, Pm, c = np.asarray(info.parent.Q), np.asarray(info.parent.P), float(info.parent.c)
    ev = np.linalg.eigvalsh(Q)
    rs = float(P.guidance.sensing_radius)
    assert ev.max() <= 1 / R_UAV**2 * (1 + 1e-9)  # contains the UAV's ball
    assert ev.min() >= 1 / rs**2 * (1 - 1e-9)
    assert np.linalg.eigvalsh(Pm + np.eye(3)).max() <= 1e-9 and c < 0
    np.testing.assert_allclose(Pm / c, Q, rtol=1e-12, atol=1e-14)
    h = np.asarray(info.offsets)[np.asarray(info.h_mask)]
    if len(h):
        assert np.einsum("ij,jk,ik->i", h, Q, h).min() >= 1 - 1e-9  # excludes H
    mu11 = float(P.guidance.mu11)
    for cen, Qc in zip(np.asarray(info.children.centre), np.asarray(info.children.Q), strict=True):
        d = cen - r
        np.testing.assert_allclose(d @ Q @ d, 1 / mu11, rtol=1e-9)  # on the shrunk boundary
        hw = np.asarray(info.points)[np.asarray(info.h_mask)] - cen
        if len(hw):
            assert np.einsum("ij,jk,ik->i", hw, Qc, hw).min() >= 1 - 1e-9
        assert np.linalg.eigvalsh(Qc).min() >= 1 / rs**2 * (1 - 1e-9)


def test_empty_world_offsets_are_sensing_radius(bb):
    occ = np.zeros(SHAPE, bool)
    r = ORIGIN + np.array([5, 5, 5]) * VOX + 0.03
    out = bb(occ, occ, r, np.array([0.3, 0.1, 0.0]))
    F = pyramid_axes(8, 4)
    np.testing.assert_allclose(np.asarray(out.f), F @ r + P.guidance.sensing_radius, atol=1e-12)
    assert int(out.status) == 0 and int(out.info.n_H) == 0
    # unexplored occupied voxels are free (Remark 3.1)
    out2 = bb(np.ones(SHAPE, bool), occ, r, np.array([0.3, 0.1, 0.0]))
    np.testing.assert_allclose(np.asarray(out2.f), np.asarray(out.f), atol=0)


def test_touching_obstacle_raises_or_sets_status(bb):
    occ = np.zeros(SHAPE, bool)
    occ[6, 6, 5] = True
    exp = np.ones(SHAPE, bool)
    r = ORIGIN + np.array([6, 6, 5]) * VOX + np.array([0.15, 0.0, 0.0])
    with pytest.raises(ValueError, match="touches an obstacle"):
        bubble_bath(_map(occ, exp), r, np.zeros(3), P, window=W)
    out = bb(occ, exp, r, np.zeros(3))
    st_ = int(out.status)
    assert st_ & Status.PRIMAL_INFEASIBLE and st_ & Status.BELOW_CLEARANCE and st_ & Status.START_OUTSIDE_POLYTOPE


def test_nonfinite_input_sets_status(bb):
    occ = np.zeros(SHAPE, bool)
    out = bb(occ, occ, np.array([np.nan, 0.0, 0.0]), np.zeros(3))
    assert int(out.status) & Status.NONFINITE_INPUT
    assert np.all(np.isfinite(np.asarray(out.f)))
    with pytest.raises(ValueError, match="finite"):
        bubble_bath(_map(occ, occ), np.array([np.nan, 0.0, 0.0]), np.zeros(3), P, window=W)


def test_truncation_keeps_the_nearest_by_rank():
    p = P.replace(K_H=16)
    rng, occ, exp = _world(3, density=0.2)
    r, v = _pose(rng, occ, exp, True, min_d=0.3)
    m = _map(occ, exp)
    out = bubble_bath(m, r, v, p, window=W, throw=False)
    ref = bubble_bath_np(m, r, v, p, window=W)
    assert ref.n_H > 16 and int(out.status) & Status.H_TRUNCATED
    np.testing.assert_allclose(np.asarray(out.info.points), ref.H, atol=1e-12)
    np.testing.assert_allclose(np.asarray(out.f), ref.f, atol=1e-9)
    assert int(out.status) == ref.status


def test_path_vmap_equals_single_calls(bb):
    rng, occ, exp = _world(11)
    poses = [_pose(rng, occ, exp, i % 2 == 0) for i in range(6)]
    rs = np.array([p_[0] for p_ in poses])
    vs = np.array([p_[1] for p_ in poses])
    m = _map(occ, exp)
    # the map padded once (what a rollout passes), vmapped over the poses
    path = jax.jit(lambda pm, rs, vs: bubble_bath_path(pm, rs, vs, P))(pad_map(m, W), rs, vs)
    for k in range(len(rs)):
        one = bb(occ, exp, rs[k], vs[k])
        np.testing.assert_allclose(np.asarray(path.f[k]), np.asarray(one.f), atol=1e-12)
        assert int(path.status[k]) == int(one.status)


@pytest.mark.slow
def test_points_input_equals_map(bb):
    rng, occ, exp = _world(12)
    pts = np.argwhere(occ & exp) * VOX + ORIGIN
    op = ObstaclePoints(jnp.asarray(pts), jnp.ones(len(pts), bool))
    f = jax.jit(lambda op, r, v: bubble_bath(op, r, v, P, throw=False))
    for k in range(6):
        r, v = _pose(rng, occ, exp, k % 2 == 0)
        one = bb(occ, exp, r, v)
        if not int(one.status) & Status.H_TRUNCATED:
            viap = f(op, r, v)
            np.testing.assert_allclose(np.asarray(viap.f), np.asarray(one.f), atol=1e-9)


def test_no_recompile_on_second_call(bb):
    from jaxguide.corridors.bubble_bath import _core_jit

    rng, occ, exp = _world(5)
    r, v = _pose(rng, occ, exp, True)
    bb(occ, exp, r, v)
    n = _core_jit._cache_size()
    rng, occ, exp = _world(6)
    r, v = _pose(rng, occ, exp, False)
    bb(occ, exp, r, v)
    bubble_bath(_map(occ, exp), r + 0.01, v, P.replace(mu12=0.2), window=W, throw=False)  # a new leaf value
    assert _core_jit._cache_size() == n


@pytest.mark.slow
def test_float32_runs():
    rng, occ, exp = _world(8)
    r, v = _pose(rng, occ, exp, False)
    m = VoxelMap(jnp.asarray(occ), jnp.asarray(exp), jnp.asarray(ORIGIN, jnp.float32), jnp.full(3, VOX, jnp.float32))
    out = bubble_bath(m, jnp.asarray(r, jnp.float32), jnp.asarray(v, jnp.float32), P, window=W, throw=False)
    ref = bubble_bath(_map(occ, exp), r, v, P, window=W, throw=False)
    assert out.f.dtype == jnp.float32
    np.testing.assert_allclose(np.asarray(out.f), np.asarray(ref.f), atol=2e-4)


def test_bad_inputs():
    occ = np.zeros(SHAPE, bool)
    m = _map(occ, occ)
    with pytest.raises(ValueError, match="rule"):
        bubble_bath(m, np.zeros(3), np.zeros(3), P, window=W, rule="nope")
    with pytest.raises(ValueError, match="shape"):
        bubble_bath(m, np.zeros(2), np.zeros(3), P, window=W)
    with pytest.raises(ValueError, match="mu11"):
        bubble_bath(m, np.zeros(3), np.zeros(3), P.replace(mu11=1.0), window=W)
    with pytest.raises(ValueError, match="window"):
        jax.jit(lambda p: bubble_bath(m, np.zeros(3), np.zeros(3), p))(P)


# ----------------------------------------------------------------------------------------------
# static buckets: H's rows (ROW_BUCKETS) and window prefixes (WINDOW_RADII)

# K_H = 256 > the 128-row bucket and a window of radius v_cap n_t nu_s dT = 3 m = 15 voxels, so both
# switches have several branches; dense worlds give poses with |H| above 128 and speeds span the prefixes
P_BIG = TACTICAL.replace(v_cap=1.5, K_H=256)
W_BIG = bubble_window(P_BIG, (VOX,) * 3)
SPEEDS = (0.0, 0.4, 0.9, 1.4, 3.0)  # rho = 0.6 m (v_bar), 0.8, 1.8, 2.8, 3.0 (v_cap): every prefix


SHAPE_BIG = (20, 20, 12)


def _bucket_poses(seed, n):
    """A 4 x 4 x 2.4 m world at 10% density and n poses >= 0.3 m from O (on and off voxel centres)."""
    rng = np.random.default_rng(seed)
    occ = rng.random(SHAPE_BIG) < 0.1
    exp = rng.random(SHAPE_BIG) < 0.95
    pts = np.argwhere(occ & exp) * VOX + ORIGIN
    cand = np.argwhere(np.ones(SHAPE_BIG, bool)) * VOX + ORIGIN
    rs, vs = [], []
    while len(rs) < n:
        r = cand[rng.integers(len(cand))] + (0.0 if len(rs) % 2 == 0 else rng.uniform(-0.1, 0.1, 3))
        if np.min(np.linalg.norm(pts - r, axis=1)) > 0.3:
            v = rng.normal(size=3)
            rs.append(r)
            vs.append(v / np.linalg.norm(v) * SPEEDS[len(vs) % len(SPEEDS)])
    m = VoxelMap(jnp.asarray(occ), jnp.asarray(exp), jnp.asarray(ORIGIN), jnp.full(3, VOX))
    return m, np.array(rs), np.array(vs)


def _same(a, b, tol=0.0):
    """Polytopes, status, H, O_c and ellipsoids equal: bit-identical (tol 0) or floats to rtol = atol = tol."""
    eq = np.testing.assert_array_equal if tol == 0 else lambda x, y, **k: np.testing.assert_allclose(
        x, y, rtol=tol, atol=tol, **k)
    for name in ("F", "f"):
        eq(np.asarray(getattr(a, name)), np.asarray(getattr(b, name)), err_msg=name)
    np.testing.assert_array_equal(np.asarray(a.status), np.asarray(b.status))
    for name in ("h_mask", "oc_mask", "n_H"):
        np.testing.assert_array_equal(np.asarray(getattr(a.info, name)), np.asarray(getattr(b.info, name)),
                                      err_msg=name)
    for name in ("points", "offsets"):
        eq(np.asarray(getattr(a.info, name)), np.asarray(getattr(b.info, name)), err_msg=name)
    eq(np.asarray(a.info.parent.Q), np.asarray(b.info.parent.Q), err_msg="parent Q")
    if a.info.children is not None:
        eq(np.asarray(a.info.children.Q), np.asarray(b.info.children.Q), err_msg="children Q")


@pytest.mark.parametrize("children", [(), pytest.param(DEFAULT_CHILDREN, marks=pytest.mark.slow)],
                         ids=["parent_only", "children"])
def test_buckets_match_reference_batched_and_single(children):
    """A vmapped batch mixing small and large |H| and every window prefix (the batch runs the largest
    member's branch) against the NumPy reference (tolerances of test_matches_reference), and each pose
    alone (its own, smaller branch) equal to its batch row (masks and status exactly, floats to 1e-12
    relative and absolute, as in test_path_vmap_equals_single_calls: XLA fuses a batch differently)."""
    import importlib

    bbm = importlib.import_module("jaxguide.corridors.bubble_bath")
    m, rs, vs = _bucket_poses(7, 10)
    pm = pad_map(m, W_BIG)
    path = jax.jit(lambda pm, rs, vs: bubble_bath_path(pm, rs, vs, P_BIG, children=children))(pm, rs, vs)
    one = jax.jit(lambda pm, r, v: bubble_bath(pm, r, v, P_BIG, children=children, throw=False))
    n_H = np.asarray(path.info.n_H)
    assert n_H.max() > max(bbm.ROW_BUCKETS) and n_H.min() <= max(bbm.ROW_BUCKETS), n_H  # both row buckets
    for k in range(len(rs)):
        ref = bubble_bath_np(m, rs[k], vs[k], P_BIG, window=W_BIG, children=children)
        assert int(path.info.n_H[k]) == ref.n_H
        n = min(ref.n_H, P_BIG.guidance.K_H)
        np.testing.assert_allclose(np.asarray(path.info.points[k])[:n], ref.H, atol=1e-12)
        np.testing.assert_allclose(_frame_diag(jax.tree_util.tree_map(lambda x, k=k: x[k], path.info.parent),
                                               path.info.frame[k]), ref.q, rtol=1e-7)
        np.testing.assert_array_equal(np.asarray(path.info.oc_mask[k])[:n], ref.oc)
        np.testing.assert_allclose(np.asarray(path.f[k]), ref.f, atol=1e-9)
        assert int(path.status[k]) == ref.status
        _same(one(pm, rs[k], vs[k]), jax.tree_util.tree_map(lambda x, k=k: x[k], path), tol=1e-12)


@pytest.mark.slow
@pytest.mark.parametrize("seed", [7, 1234])
def test_buckets_bit_identical_to_the_full_rows_and_window(seed):
    """The bucketed Bubble Bath against itself with one bucket (all K_H rows, the full window), batched
    (10 poses) and single (2 poses): status, H's masks and O_c exactly, floats (f, H, ellipsoids) to 1e-13
    relative and absolute (seed 7: 3 of 320 f one ulp apart, XLA fuses the prefix gather differently;
    the 2,306 house poses are bit-identical)."""
    import importlib

    bbm = importlib.import_module("jaxguide.corridors.bubble_bath")
    m, rs, vs = _bucket_poses(seed, 10)
    pm = pad_map(m, W_BIG)
    run = lambda: jax.jit(lambda pm, rs, vs: bubble_bath_path(pm, rs, vs, P_BIG))(pm, rs, vs)  # noqa: E731
    one = lambda k: jax.jit(lambda pm, r, v: bubble_bath(pm, r, v, P_BIG, throw=False))(pm, rs[k], vs[k])  # noqa: E731
    got, got1 = run(), [one(k) for k in (0, 3)]
    saved = bbm.ROW_BUCKETS, bbm.WINDOW_RADII
    try:
        bbm.ROW_BUCKETS, bbm.WINDOW_RADII = (), ()
        want, want1 = run(), [one(k) for k in (0, 3)]  # fresh jits: traced again with a single branch
    finally:
        bbm.ROW_BUCKETS, bbm.WINDOW_RADII = saved
    _same(got, want, tol=1e-13)
    for a, b in zip(got1, want1, strict=True):
        _same(a, b, tol=1e-13)


@settings(max_examples=60, deadline=None)
@given(W=st.tuples(*[st.integers(1, 9)] * 3), radius=st.floats(0.0, 12.0) | st.sampled_from([0.5, 1.0, 2.0, 3.0]))
def test_window_prefix_holds_every_offset_within_the_radius(W, radius):
    """Every window offset whose voxel centre can be within ``radius`` voxels of a pose in the centre
    voxel ((|o_a| - 1/2)_+ per axis; integer radii put offsets exactly on the boundary) lies in the
    prefix; the prefix is a multiple of 32 and at most the padded window."""
    from jaxguide.corridors._common import window_offsets, window_prefix

    offs = window_offsets(W)
    n = window_prefix(W, radius)
    Np = -(-len(offs) // 32) * 32
    assert n % 32 == 0 and n <= Np
    near = np.sum(np.maximum(np.abs(offs) - 0.5, 0.0) ** 2, axis=1) <= radius**2
    assert not np.any(near[n:])


def test_f_derivative_in_r_is_the_axis_on_empty_pyramids(bb):
    """f_q = F_q . p - margin for a pyramid holding a point p of O_c (no r), F_q . r + rho_s otherwise:
    the Jacobian of f in r is F_q on empty pyramids and 0 elsewhere (forward and reverse mode)."""
    rng, occ, exp = _world(3)
    r, v = _pose(rng, occ, exp, False)
    m = _map(occ, exp)
    f = lambda r: bubble_bath(m, r, v, P, window=W, throw=False).f  # noqa: E731
    out = bubble_bath(m, r, v, P, window=W, throw=False)
    empty = np.abs(np.asarray(out.f) - (np.asarray(out.F) @ r + P.guidance.sensing_radius)) < 1e-9
    assert empty.any() and not empty.all()
    want = np.where(empty[:, None], np.asarray(out.F), 0.0)
    np.testing.assert_allclose(np.asarray(jax.jacfwd(f)(jnp.asarray(r))), want, atol=1e-12)
    np.testing.assert_allclose(np.asarray(jax.jacrev(f)(jnp.asarray(r))), want, atol=1e-12)


# ----------------------------------------------------------------------------------------------
# pieces


def test_pyramid_cells_on_edges_agree_and_axes_map_to_own_cell():
    o = np.stack(np.meshgrid(*[np.arange(-6, 7)] * 3, indexing="ij"), -1).reshape(-1, 3)
    o = o[np.any(o != 0, axis=1)].astype(float) * VOX
    cell = jax.jit(pyramid_cell, static_argnums=(1, 2))
    for n_az, n_el in ((8, 4), (6, 3)):
        np.testing.assert_array_equal(np.asarray(cell(jnp.asarray(o), n_az, n_el)), cell_np(o, n_az, n_el))
        ax = pyramid_axes(n_az, n_el)
        np.testing.assert_array_equal(np.asarray(cell(jnp.asarray(ax), n_az, n_el)), np.arange(len(ax)))


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 10_000), n=st.integers(0, 40))
def test_lp_active_matches_highs(seed, n):
    rng = np.random.default_rng(seed)
    K = 48
    pts = rng.normal(size=(K, 3))
    pts *= rng.uniform(0.35, 3.0, (K, 1)) / np.linalg.norm(pts, axis=1, keepdims=True)
    pts = pts[np.argsort(np.linalg.norm(pts, axis=1))]
    Wt = (pts**2).T
    mask = np.arange(K) < n
    lo, hi = np.full(3, 1 / 25), np.full(3, 1 / 0.09)
    c = np.array([1.002, 1.001, 1.0])
    q, conv = jax.jit(lp_active)(c, Wt, mask, lo, hi)
    res = linprog(c, A_ub=-Wt.T[mask] if n else None, b_ub=-np.ones(n) if n else None,
                  bounds=list(zip(lo, hi, strict=True)), method="highs")
    if bool(conv):
        np.testing.assert_allclose(np.asarray(q), res.x, rtol=1e-7)
    else:  # not converged: must be flagged with a violated row, never silently wrong
        assert np.min(Wt.T[mask] @ np.asarray(q)) < 1 - 1e-9


@pytest.mark.parametrize("seed", range(4))
def test_vertex_walk_from_a_near_vertex_reaches_the_optimum(seed):
    """The walk's near start (an unpolished but feasible vertex) pivots to HiGHS's optimum."""
    rng = np.random.default_rng(seed)
    K = 32
    pts = rng.normal(size=(K, 3))
    pts *= rng.uniform(0.35, 3.0, (K, 1)) / np.linalg.norm(pts, axis=1, keepdims=True)
    Wt, mask = (pts**2).T, np.ones(K, bool)
    lo, hi, c = np.full(3, 1 / 25), np.full(3, 1 / 0.09), np.array([1.002, 1.001, 1.0])
    x = linprog(c, A_ub=-Wt.T, b_ub=-np.ones(K), bounds=list(zip(lo, hi, strict=True)), method="highs").x
    # a feasible, non-optimal vertex: q1, q2 at their upper bounds, q0 as small as the rows allow
    need = (1.0 - Wt[1:].T @ hi[1:]) / Wt[0]
    j = int(np.argmax(need))
    v = np.array([max(need[j], lo[0]), hi[1], hi[2]])
    act = np.array([j if need[j] > lo[0] else K, K + 4, K + 5], np.int32)
    assert np.all(Wt.T @ v >= 1 - 1e-9) and v[0] <= hi[0] and c @ v > c @ x + 1e-6

    def walk(start, pivots):
        return np.asarray(_vertex_walk(c, Wt, mask, lo, hi, hi, jnp.bool_(False), act, start, pivots=pivots))

    P = next(p for p in range(13) if np.allclose(walk(v, p), x, rtol=1e-9))  # the near start gets there
    assert not np.allclose(walk(None, P), x, rtol=1e-9)  # from hi, P pivots are one short: the start is used


_smallest3_jit = jax.jit(_smallest3)


@settings(max_examples=60, deadline=None)
# subnormals excluded: XLA's CPU kernels flush them to zero (a tie), NumPy's argsort does not
@given(
    st.lists(
        st.sampled_from([0.0, -0.0, -1.5, 2.0, 1e-300, np.inf, 3.0]) | st.floats(-5, 5, allow_subnormal=False),
        min_size=3,
        max_size=40,
    )
)
@example([0.0, 0.0, -0.0])  # CI found it: top_k orders -0.0 below +0.0, the polish (by value) ties them
def test_smallest3_is_top_k_of_the_negation(x):
    """The polish's replacement for lax.top_k(-x, 3): the first 3 of a stable argsort (ties to the lower
    index, infs included), which is top_k's order once signed zeros are merged (top_k ranks by total order)."""
    x = np.asarray(x, float)
    got = np.asarray(_smallest3_jit(jnp.asarray(x)))
    np.testing.assert_array_equal(got, np.argsort(x, kind="stable")[:3])
    want = np.asarray(jax.lax.top_k(-jnp.asarray(x + 0.0), 3)[1])  # x + 0.0 turns -0.0 into +0.0
    np.testing.assert_array_equal(got, want)


# ----------------------------------------------------------------------------------------------
# baselines and volumes

P_SMALL = P.replace(sensing_radius=1.5)  # small windows for the baselines' tests


@settings(max_examples=8, deadline=None)
@given(seed=st.integers(0, 10_000), centred=st.booleans())
def test_mdca_planes_at_nearest_points(seed, centred):
    _check_mdca_planes(seed, centred)


def _check_mdca_planes(seed, centred):
    rng, occ, exp = _world(seed, density=0.03)
    r, _ = _pose(rng, occ, exp, centred)
    out = mdca(_map(occ, exp), r, P_SMALL)
    pts = np.argwhere(occ & exp) * VOX + ORIGIN
    pts = pts[np.linalg.norm(pts - r, axis=1) <= 1.5]
    assert not int(out.status) & Status.H_TRUNCATED
    F, f = np.asarray(out.F), np.asarray(out.f)
    cells = cell_np(pts - r, 8, 4) if len(pts) else np.zeros(0, int)
    ax = pyramid_axes(8, 4)
    for q in range(32):
        inq = pts[cells == q]
        if len(inq) == 0:
            np.testing.assert_allclose(F[q], ax[q], atol=1e-12)
            np.testing.assert_allclose(f[q], ax[q] @ r + 1.5, atol=1e-12)
            continue
        # the plane of any of the nearest points: several can tie exactly (seed 5086, centred: two at
        # sqrt(14) voxels), and the implementation may take any one of them
        assert any(np.allclose(F[q], (p - r) / np.linalg.norm(p - r), atol=1e-9, rtol=0)
                   and np.isclose(f[q], (p - r) / np.linalg.norm(p - r) @ p - MARGIN, atol=1e-9, rtol=0)
                   for p in _nearest_ties(inq, r)), q


def _nearest_ties(pts, r, tol=1e-9):
    """Every point of pts whose distance to r is within tol (m) of the minimum (all the tied answers)."""
    d = np.linalg.norm(pts - r, axis=1)
    return pts[d <= d.min() + tol]


def test_mdca_tie_seed5086_accepts_either_nearest_point():
    # issue 13 item 6: the old test took np.argmin's point and failed when the implementation took the other
    rng, occ, exp = _world(5086, density=0.03)
    r, _ = _pose(rng, occ, exp, True)
    pts = np.argwhere(occ & exp) * VOX + ORIGIN
    pts = pts[np.linalg.norm(pts - r, axis=1) <= 1.5]
    cells = cell_np(pts - r, 8, 4)
    ties = [q for q in range(32) if (cells == q).sum() > 1 and len(_nearest_ties(pts[cells == q], r)) > 1]
    assert ties, "seed 5086 has a pyramid with two equally near points"
    _check_mdca_planes(5086, True)


@settings(max_examples=8, deadline=None)
@given(seed=st.integers(0, 10_000))
def test_sfc_excludes_all_points_and_follows_segment(seed):
    rng, occ, exp = _world(seed, density=0.03)
    a, _ = _pose(rng, occ, exp, True, min_d=0.6)
    b = a + rng.normal(size=3) * 0.3
    out = sfc(_map(occ, exp), a, b, P_SMALL)
    mid = 0.5 * (a + b)
    pts = np.argwhere(occ & exp) * VOX + ORIGIN
    pts = pts[np.linalg.norm(pts - mid, axis=1) <= 1.5]
    F, f, mk = np.asarray(out.F), np.asarray(out.f), np.asarray(out.plane_mask)
    assert not int(out.status) & Status.H_TRUNCATED
    assert np.allclose(np.linalg.norm(F[mk], axis=1), 1.0)
    if len(pts):
        assert np.all(np.max(pts @ F[mk].T - f[mk], axis=1) >= MARGIN - 1e-9)
    assert bool(int(out.status) & Status.START_OUTSIDE_POLYTOPE) == bool(np.max(F[mk] @ a - f[mk]) > 1e-9)
    # with a bounding box the set is bounded and its first 6 rows are the box
    boxed = sfc(_map(occ, exp), a, b, P_SMALL, bbox=1.0)
    assert is_bounded(np.asarray(boxed.F), np.asarray(boxed.f), np.asarray(boxed.plane_mask))


def test_polytope_volume():
    box = box_polytope(np.zeros(3), np.array([1.0, 2.0, 3.0]), 32)
    assert polytope_volume(box.F, box.f, box.plane_mask) == pytest.approx(6.0, rel=1e-12)
    half = np.array([[1.0, 0, 0]])
    assert polytope_volume(half, np.array([1.0])) == math.inf
    assert polytope_volume(box.F, box.f - 10.0, box.plane_mask) == 0.0
    # a Bubble Bath set in an empty world: the polytope of the pyramid axes at the sensing radius
    occ = np.zeros(SHAPE, bool)
    out = bubble_bath(_map(occ, occ), ORIGIN + 1.0, np.zeros(3), P, window=W, throw=False)
    vol = polytope_volume(out.F, out.f)
    assert 4 / 3 * math.pi * 5.0**3 < vol < (10.0**3)


def test_iris_optional():
    pytest.importorskip("pydrake")
    occ = np.zeros(SHAPE, bool)
    occ[8, :, :] = True
    r = ORIGIN + np.array([4, 5, 5]) * VOX
    F, f = iris(_map(occ, np.ones(SHAPE, bool)), r, P_SMALL)
    assert np.all(F @ r <= f)


# ----------------------------------------------------------------------------------------------
# found by the thorough hypothesis profile (issue 13, item 6)


def test_lp_active_seed8146_is_optimal_when_converged():
    # the 12-iteration interior point stopped 2.5e-6 (relative) short of HiGHS' vertex with every row
    # holding, reported converged; the KKT-verified vertex polish now returns the exact optimum
    test_lp_active_matches_highs.hypothesis.inner_test(seed=8146, n=6)


def test_bubble_bath_seed3664_child_lp_matches_reference(bb):
    # a child LP ended far from its optimum (q = (1641, 126, 164) vs the reference's (1096, 1.85, 1.02)),
    # feasible, so "converged", and O_c missed 2 points; the vertex walk from q = hi finds the optimum
    test_matches_reference.hypothesis.inner_test(bb, seed=3664, centred=True)


def test_sampled_body_check_seed4973_has_samples(bb):
    # a 0.013 m^3 polytope got no sample of the 3 m cube (the test, not Bubble Bath, failed)
    test_excludes_O_c_body_clear_and_contains_centre.hypothesis.inner_test(bb, seed=4973, centred=True)


def test_bubble_bath_seed1521_children_exclude_H(bb):
    # a child LP ended infeasible after the active-set rounds (MAX_ITERATIONS; child 5 held a point of H,
    # 0.977 < 1) where the reference solves it; the vertex walk's certified optimum replaces it
    test_parent_and_children_ellipsoids.hypothesis.inner_test(bb, seed=1521, centred=True)
