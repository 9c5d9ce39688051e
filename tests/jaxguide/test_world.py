"""The World: one map, one distance transform, read by the planners, goals and Bubble Bath."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy import ndimage

import jaxguide
from jaxguide import Status, World, ok, voxels
from jaxguide.corridors import bubble_bath, bubble_window, pad_map
from jaxguide.planning import (
    DStarLite,
    LPAStar,
    StartInObstacleError,
    UnreachableGoalError,
    astar,
    lpastar,
    plan_safe,
)

SHAPE = (14, 10, 8)
VOX = np.array([0.2, 0.25, 0.2])
P = jaxguide.TACTICAL


def _map(seed=0, density=0.05, voxel=VOX, explored_frac=0.8):
    rng = np.random.default_rng(seed)
    occ = rng.random(SHAPE) < density
    exp = rng.random(SHAPE) < explored_frac
    return jaxguide.make_map(occ, exp, origin=(0.3, -0.2, 0.1), voxel=voxel)


@pytest.fixture(scope="module")
def world():
    return World.from_map(_map(), P)


def _edt(O, vox):
    return ndimage.distance_transform_edt(~O, sampling=vox) if O.any() else np.full(O.shape, np.inf)


# ----------------------------------------------------------------------------------------------
# fields


@pytest.mark.parametrize("voxel", [0.2, (0.2, 0.25, 0.2)])
def test_from_map_fields_match_scipy(voxel):
    m = _map(1, voxel=voxel)
    w = World.from_map(m, P)
    O = np.asarray(m.occupied) & np.asarray(m.explored)
    vox = np.broadcast_to(np.asarray(voxel, float), (3,))
    want = _edt(O, vox)
    np.testing.assert_array_equal(np.asarray(w.obstacles), O)
    np.testing.assert_allclose(np.asarray(w.d2), want, rtol=0, atol=1e-12)
    np.testing.assert_allclose(w.host_field().d2, want, rtol=0, atol=1e-15)  # scipy's own expression
    ref = voxels.distance_transform_np(m)
    np.testing.assert_allclose(np.asarray(w.field.d2), ref.d2, rtol=0, atol=1e-12)
    # the nearest index reaches an O voxel at distance d2 (unique or tied nearest alike)
    near = np.asarray(w.field.nearest)
    assert O[tuple(near.reshape(-1, 3).T)].all()
    idx = np.indices(SHAPE).transpose(1, 2, 3, 0)
    np.testing.assert_allclose(np.linalg.norm((idx - near) * vox, axis=-1), want, atol=1e-12)
    assert bool(w.field.has_O)
    assert w.shape == SHAPE and w.window == bubble_window(P, vox)
    np.testing.assert_array_equal(np.asarray(w.voxel), vox)
    np.testing.assert_array_equal(np.asarray(w.origin), [0.3, -0.2, 0.1])
    pm = pad_map(m, w.window)
    np.testing.assert_array_equal(np.asarray(w.padded.flat), np.asarray(pm.flat))
    assert (w.padded.pshape, w.padded.shape) == (pm.pshape, pm.shape)


def test_empty_map_and_window_override():
    m = jaxguide.make_map(np.zeros(SHAPE, bool), True, voxel=0.2)
    w = World.from_map(m, P, window=(3, 4, 5))
    assert w.window == (3, 4, 5) and not bool(w.field.has_O)
    assert np.all(np.isinf(w.host_field().d2))
    d_c, d_box = w.distance_metrics(np.zeros((2, 3)))
    assert np.all(np.isinf(d_c)) and np.all(np.isinf(d_box))


def test_update_equals_from_map_of_updated_map(world):
    rng = np.random.default_rng(5)
    occ = np.asarray(world.map.occupied) | (rng.random(SHAPE) < 0.03)
    occ[0, 0, 0] = False  # a removal too
    exp = np.asarray(world.map.explored) | (rng.random(SHAPE) < 0.3)
    new = world.update(occupied_new=occ, explored_new=exp, cap=np.inf)  # the full transform
    fresh = World.from_map(world.map.replace(occupied=occ, explored=exp), P)
    for a, b in zip(jax.tree_util.tree_leaves(new), jax.tree_util.tree_leaves(fresh), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert jax.tree_util.tree_structure(new) == jax.tree_util.tree_structure(world)
    np.testing.assert_allclose(new.host_field().d2, _edt(occ & exp, VOX), rtol=0, atol=1e-15)
    only_exp = world.update(explored_new=exp)
    np.testing.assert_array_equal(np.asarray(only_exp.obstacles), np.asarray(world.map.occupied) & exp)


def test_update_under_jit_and_host_field_cached(world):
    occ = np.asarray(world.map.occupied).copy()
    occ[7, 5, 4] = True
    eager = world.update(occupied_new=occ)
    jitted = jax.jit(lambda w, o: w.update(occupied_new=o))(world, jnp.asarray(occ))
    np.testing.assert_allclose(np.asarray(jitted.d2), np.asarray(eager.d2), rtol=0, atol=1e-12)
    np.testing.assert_array_equal(np.asarray(jitted.padded.flat), np.asarray(eager.padded.flat))
    assert eager.host_field() is eager.host_field()  # computed once per World
    assert not eager.host_field().d2.flags.writeable


# ----------------------------------------------------------------------------------------------
# box distances (the flight metrics)


def _box_brute(points, world):
    O = np.asarray(world.obstacles)
    vox = np.asarray(world.voxel, float)
    c = np.asarray(world.origin, float) + np.argwhere(O) * vox
    e = np.maximum(np.abs(points[:, None, :] - c[None]) - 0.5 * vox, 0.0)
    return np.sqrt((e * e).sum(-1)).min(1), np.linalg.norm(points[:, None, :] - c[None], axis=-1).min(1)


def test_box_distance_matches_brute_force(world):
    rng = np.random.default_rng(3)
    lo = np.asarray(world.origin) - 1.0
    hi = lo + np.array(SHAPE) * VOX + 2.0
    pts = lo + rng.random((300, 3)) * (hi - lo)
    O_idx = np.argwhere(np.asarray(world.obstacles))
    centres = np.asarray(world.origin) + O_idx[:20] * VOX
    inside = centres + (rng.random((20, 3)) - 0.5) * 0.9 * VOX  # strictly inside a box: 0
    faces = centres + np.array([0.5, 0.0, 0.0]) * VOX  # on a face: 0
    corners = centres + 0.5 * VOX * np.sign(rng.random((20, 3)) - 0.5)
    P_ = np.concatenate([pts, inside, faces, corners])
    want_box, want_c = _box_brute(P_, world)
    d_c, d_box = world.distance_metrics(P_)
    np.testing.assert_allclose(d_box, want_box, rtol=0, atol=1e-12)
    np.testing.assert_allclose(d_c, want_c, rtol=0, atol=1e-12)
    np.testing.assert_allclose(world.box_distance(P_), want_box, rtol=0, atol=1e-12)
    assert np.all(d_box[300:320] == 0.0) and np.all(d_box[320:360] <= 1e-15)  # faces: 0 up to rounding
    with pytest.raises(ValueError, match="points must be finite"):
        world.box_distance(np.array([[np.nan, 0, 0]]))


# ----------------------------------------------------------------------------------------------
# one transform per World: nothing downstream transforms again


def test_transforms_are_counted_once(monkeypatch):
    calls = {"jax": 0, "scipy": 0}
    real_dt, real_edt = voxels.distance_transform, ndimage.distance_transform_edt

    def dt(m):
        calls["jax"] += 1
        return real_dt(m)

    def edt(*a, **k):
        calls["scipy"] += 1
        return real_edt(*a, **k)

    monkeypatch.setattr(voxels, "distance_transform", dt)
    monkeypatch.setattr(ndimage, "distance_transform_edt", edt)
    occ = np.zeros(SHAPE, bool)
    occ[7, 5, 3:6] = True
    m = jaxguide.make_map(occ, True, voxel=0.2)
    w = World.from_map(m, P)
    assert calls == {"jax": 1, "scipy": 0}
    a, b = np.array([0.4, 1.0, 0.8]), np.array([2.4, 1.0, 0.8])
    path = astar(w, a, b, P)
    lpastar(w, a, b, P)
    plan_safe(w, a, b, P)
    lpa, ds = LPAStar(w, a, b, P), DStarLite(w, a, b, P)
    lpa.plan(), ds.plan()
    jaxguide.select_goal(w, a, np.zeros(3), P)
    bubble_bath(w, jnp.asarray(a), jnp.zeros(3), P, throw=False)
    w.host_field(), w.box_distance(path.waypoints)
    assert calls == {"jax": 1, "scipy": 0}
    occ2 = occ.copy()
    occ2[7, 5, 1] = True
    w2 = w.update(occupied_new=occ2)
    assert calls == {"jax": 1, "scipy": 0}  # an addition: the local update, no transform
    lpa.update(w2), ds.update(w2)
    assert calls == {"jax": 1, "scipy": 0}
    lpa.add_obstacles([[7, 5, 7]])  # the planner builds the updated World locally too
    assert calls == {"jax": 1, "scipy": 0}
    w.update(occupied_new=occ2, cap=np.inf)  # forced full transform
    assert calls == {"jax": 2, "scipy": 0}
    occ3 = occ2.copy()
    occ3[7, 5, 3] = False  # a removal: one full transform
    w3 = w2.update(occupied_new=occ3)
    assert calls == {"jax": 3, "scipy": 0} and w3.exact_cap() == np.inf


# ----------------------------------------------------------------------------------------------
# planners on a World


def test_planners_on_world_match_scipy_field(world):
    hf = world.host_field()
    d2 = _edt(np.asarray(world.obstacles), VOX)
    org = np.asarray(world.origin)
    free = np.argwhere(d2 > jaxguide.clearance(P))
    a, b = org + free[0] * VOX, org + free[-1] * VOX
    want = astar(d2, a, b, P, voxel=VOX, origin=org, throw=False)
    got = astar(world, a, b, P, throw=False)
    assert got.cost == pytest.approx(want.cost, rel=1e-12) or (np.isinf(got.cost) and np.isinf(want.cost))
    assert got.status == want.status
    assert np.array_equal(hf.d2 > 0, d2 > 0)
    with pytest.raises(ValueError, match="a World fixes its voxel"):
        astar(world, a, b, P, voxel=0.3)


def test_incremental_update_with_world_equals_fresh(world):
    d2 = world.host_field().d2
    org = np.asarray(world.origin)
    free = np.argwhere(d2 > jaxguide.clearance(P))
    a, b = org + free[len(free) // 5] * VOX, org + free[-len(free) // 5] * VOX
    occ = np.asarray(world.map.occupied).copy()
    exp = np.asarray(world.map.explored)
    rng = np.random.default_rng(2)
    for cls in (LPAStar, DStarLite):
        pl = cls(world, a, b, P, throw=False)
        pl.plan()
        w = world
        for k in range(3):
            occ2 = occ | (rng.random(SHAPE) < 0.01)
            w = w.update(occupied_new=occ2, explored_new=exp | (rng.random(SHAPE) < 0.1 * k))
            got = pl.update(w)
            want = astar(w, a, b, P, throw=False)
            assert got.cost == pytest.approx(want.cost, rel=1e-12) or (np.isinf(got.cost) and np.isinf(want.cost))
            assert ok(got.status) == ok(want.status)
        with pytest.raises(ValueError, match="World or a bool mask"):
            pl.update(np.zeros((3, 3, 3), bool))


def test_throw_false_returns_failed_path():
    occ = np.zeros(SHAPE, bool)
    occ[7, :, :] = True  # a wall across x: the two halves are disconnected
    w = World.from_map(jaxguide.make_map(occ, True, voxel=0.2), P)
    a, b, inside = np.array([0.4, 1.0, 0.8]), np.array([2.4, 1.0, 0.8]), np.array([1.4, 1.0, 0.8])
    for plan in (astar, lpastar):
        with pytest.raises(UnreachableGoalError):
            plan(w, a, b, P)
        p = plan(w, a, b, P, throw=False)
        assert not ok(p.status) and p.status & int(Status.UNREACHABLE) and not p.status & int(Status.SOLVED)
        assert len(p) == 0 and p.waypoints.shape == (0, 3) and np.isinf(p.cost) and "unreachable" in p.message
        with pytest.raises(StartInObstacleError):
            plan(w, inside, b, P)
        p = plan(w, inside, b, P, throw=False)
        assert not ok(p.status) and p.status & int(Status.UNREACHABLE) and "obstacle" in p.message
        p = plan(w, np.array([-5.0, 0, 0]), b, P, throw=False)  # outside the map
        assert not ok(p.status) and p.status & int(Status.INVALID_INPUT)
        good = plan(w, a, a + np.array([0.4, 0.0, 0.0]), P, throw=False)
        assert ok(good.status) and len(good) == 3
    for cls in (LPAStar, DStarLite):
        pl = cls(w, inside, b, P, throw=False)  # built anyway; plan() reports
        p = pl.plan()
        assert not ok(p.status) and p.status & int(Status.UNREACHABLE)
        occ2 = occ.copy()
        occ2[7, 2:4, 2:4] = False  # open a hole: the start stays in O
        assert not ok(pl.update(w.update(occupied_new=occ2)).status)
    ds = DStarLite(w, a, a + np.array([0.4, 0.0, 0.0]), P, throw=False)
    assert ok(ds.plan().status)
    assert not ok(ds.move_start(inside).status)
    with pytest.raises(ValueError, match="throw must be a bool"):
        astar(w, a, b, P, throw="no")


# ----------------------------------------------------------------------------------------------
# Bubble Bath and goals on a World


def test_bubble_bath_on_world_jit_and_vmap(world):
    hf = world.host_field()
    free = np.argwhere(hf.d2 > 0.6)
    rs = jnp.asarray(hf.origin + free[:: max(1, len(free) // 4)][:4] * hf.voxel + 0.03)
    vs = jnp.asarray(np.tile([0.5, 0.2, 0.0], (len(rs), 1)))
    f = jax.jit(lambda w, r, v: jaxguide.bubble_bath(w, r, v, P, throw=False))
    for r, v in zip(rs, vs, strict=True):
        eager = jaxguide.bubble_bath(world, r, v, P, throw=False)
        via_map = jaxguide.bubble_bath(world.map, r, v, P, throw=False)
        jitted = f(world, r, v)
        np.testing.assert_allclose(np.asarray(jitted.f), np.asarray(eager.f), rtol=0, atol=1e-10)
        np.testing.assert_allclose(np.asarray(jitted.F), np.asarray(eager.F), rtol=0, atol=1e-12)
        assert int(jitted.status) == int(eager.status)
        np.testing.assert_array_equal(np.asarray(via_map.f), np.asarray(eager.f))
    batched = jax.jit(jax.vmap(lambda r, v, w: jaxguide.bubble_bath(w, r, v, P, throw=False),
                               (0, 0, None)))(rs, vs, world)
    for k in range(len(rs)):
        np.testing.assert_allclose(np.asarray(batched.f[k]), np.asarray(f(world, rs[k], vs[k]).f), atol=1e-10)
    # a new World of the same shape does not recompile
    n = f._cache_size()
    f(world.update(explored_new=np.ones(SHAPE, bool)), rs[0], vs[0])
    assert f._cache_size() == n


def test_select_goal_on_world_matches_map():
    m = _map(4, density=0.03, voxel=0.2, explored_frac=0.3)
    w = World.from_map(m, P)
    r, v = np.array([1.3, 1.0, 0.7]), np.array([0.3, 0.0, 0.0])
    a = jaxguide.select_goal(w, r, v, P)
    b = jaxguide.select_goal(m, r, v, P)
    assert a.status == b.status and a.partition == b.partition
    np.testing.assert_array_equal(a.point, b.point)
    with pytest.raises(ValueError, match="d2 must be None with a World"):
        jaxguide.select_goal(w, r, v, P, d2=w.host_field().d2)


# ----------------------------------------------------------------------------------------------
# pytree and boundary errors


def test_pytree_round_trip(world):
    leaves, tree = jax.tree_util.tree_flatten(world)
    back = jax.tree_util.tree_unflatten(tree, leaves)
    assert isinstance(back, World) and back.window == world.window and back.shape == world.shape
    np.testing.assert_array_equal(np.asarray(back.d2), np.asarray(world.d2))
    doubled = jax.jit(lambda w: w.d2 * 2.0)(world)
    np.testing.assert_array_equal(np.asarray(doubled), 2.0 * np.asarray(world.d2))


def test_boundary_errors(world):
    m = _map()
    with pytest.raises(ValueError, match="window must be 3 integers >= 1"):
        World.from_map(m, P, window=(3, 0, 3))
    with pytest.raises(ValueError, match="window must be 3 integers >= 1"):
        World.from_map(m, P, window=(3, 3))
    with pytest.raises(ValueError, match="params must be a jaxguide.Params"):
        World.from_map(m, None)
    with pytest.raises(ValueError, match="map.voxel must be > 0"):
        World.from_map(m.replace(voxel=np.array([0.2, -0.2, 0.2])), P)
    with pytest.raises(ValueError, match="map.explored must have the shape"):
        World.from_map(m.replace(explored=np.ones((3, 3, 3), bool)), P)
    with pytest.raises(ValueError, match="occupied_new must be a bool mask of the world's shape"):
        world.update(occupied_new=np.ones((3, 3, 3), bool))
    with pytest.raises(ValueError, match="explored_new must be bool or 0/1"):
        world.update(explored_new=np.full(SHAPE, 0.5))
    with pytest.raises(ValueError, match="the map must be a jaxguide.World or a VoxelMap"):
        from jaxguide.world import as_world

        as_world(np.zeros(SHAPE), P)


# ----------------------------------------------------------------------------------------------
# the local update for added obstacles (issue 20): min(d2, cap) equals scipy's EDT of the new O


def _check_local(w_new, O_new, vox, cap):
    want = _edt(O_new, vox)
    hf = w_new.host_field()
    assert w_new.exact_cap() <= cap
    np.testing.assert_array_equal(np.asarray(w_new.obstacles), O_new)
    np.testing.assert_allclose(np.minimum(hf.d2, cap), np.minimum(want, cap), rtol=0, atol=1e-12)
    # the host field a fresh World would derive from the nearest index equals the cached one
    near = np.asarray(w_new.field.nearest)
    idx = np.indices(O_new.shape).transpose(1, 2, 3, 0)
    np.testing.assert_array_equal(np.sqrt((((near - idx) * vox) ** 2).sum(-1)), hf.d2)
    assert O_new[tuple(near.reshape(-1, 3).T)].all()  # nearest indices reach O (ties: any tied voxel)
    d = np.asarray(w_new.d2)
    np.testing.assert_allclose(np.minimum(d, cap), np.minimum(want, cap), rtol=1e-6, atol=1e-12)
    pm = pad_map(w_new.map, w_new.window)
    np.testing.assert_array_equal(np.asarray(w_new.padded.flat), np.asarray(pm.flat))
    assert jax.tree_util.tree_structure(w_new) == jax.tree_util.tree_structure(
        World.from_map(w_new.map, P, window=w_new.window))


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2**31 - 1), iso=st.booleans(), cap=st.sampled_from([0.2, 0.45, 0.8, 1.6, 5.0]),
       kind=st.sampled_from(["cube", "voxels", "slab", "corner", "lattice"]), steps=st.integers(1, 3))
def test_local_update_equals_scipy_within_cap(seed, iso, cap, kind, steps):
    """Adversarial additions: cubes, single voxels, slabs, map corners and a regular lattice (many exact
    ties in the nearest index), isotropic and anisotropic voxels, caps at voxel multiples (ties at the cap),
    and successive updates (each exact within the cap of the one before)."""
    rng = np.random.default_rng(seed)
    shape = [(9, 7, 5), (11, 10, 8), (3, 12, 6)][int(rng.integers(3))]  # few shapes: few compiles
    vox = np.full(3, 0.2) if iso else np.array([0.2, 0.25, 0.15])
    O = rng.random(shape) < rng.choice([0.0, 0.01, 0.05])
    O[tuple(rng.integers(0, shape))] = True  # O is not empty (else the full transform runs)
    w = World.from_map(jaxguide.make_map(O, True, voxel=vox), P, window=(1, 1, 1))
    if rng.random() < 0.5:
        w.host_field()  # the cached host field is updated locally too
    for _ in range(steps):
        add = np.zeros(shape, bool)
        c = rng.integers(0, shape)
        if kind == "cube":
            add[tuple(slice(max(ci - 1, 0), ci + 2) for ci in c)] = True
        elif kind == "voxels":
            add[tuple(rng.integers(0, shape, (int(rng.integers(1, 6)), 3)).T)] = True
        elif kind == "slab":
            a = int(rng.integers(3))
            sl = [slice(None)] * 3
            sl[a] = slice(c[a], c[a] + 1)
            add[tuple(sl)] = True
        elif kind == "corner":
            add[tuple(rng.choice([0, -1], 3))] = True
        else:
            add[::3, ::3, ::3] = True
        O = O | add
        w = w.update(occupied_new=O, cap=cap)
        _check_local(w, O, vox, cap)
    assert w.exact_cap() == cap


def test_local_update_default_cap_and_fallbacks(world):
    from jaxguide.world import local_cap

    cap = local_cap(P)
    assert cap == max(float(P.guidance.sensing_radius), float(P.guidance.mu7), jaxguide.clearance(P))
    occ = np.asarray(world.map.occupied).copy()
    exp = np.asarray(world.map.explored)
    occ[2:5, 2:5, 2:5] = True
    w2 = world.update(occupied_new=occ)  # the cap recorded by from_map
    assert w2.exact_cap() == cap
    _check_local(w2, occ & exp, VOX, cap)
    w3 = w2.update(explored_new=exp | (occ & ~exp))  # exploring reveals more O: local again
    assert w3.exact_cap() == cap
    _check_local(w3, occ, VOX, cap)
    # nothing added: the same field
    w4 = w3.update(occupied_new=occ)
    np.testing.assert_array_equal(np.asarray(w4.field.nearest), np.asarray(w3.field.nearest))
    # an empty old O or a budget overrun: the full transform (exact everywhere)
    empty = World.from_map(jaxguide.make_map(np.zeros(SHAPE, bool), True, voxel=0.2), P)
    one = np.zeros(SHAPE, bool)
    one[3, 3, 3] = True
    assert empty.update(occupied_new=one).exact_cap() == np.inf
    import jaxguide.world as jw

    old = jw.LOCAL_BUDGET_PER_VOXEL, jw.LOCAL_BUDGET_MIN
    try:
        jw.LOCAL_BUDGET_PER_VOXEL = jw.LOCAL_BUDGET_MIN = 0
        w5 = world.update(occupied_new=occ)
    finally:
        jw.LOCAL_BUDGET_PER_VOXEL, jw.LOCAL_BUDGET_MIN = old
    assert w5.exact_cap() == np.inf
    np.testing.assert_allclose(w5.host_field().d2, _edt(occ & exp, VOX), rtol=0, atol=1e-12)
    with pytest.raises(ValueError, match="cap must be a distance > 0"):
        world.update(occupied_new=occ, cap=0.0)
