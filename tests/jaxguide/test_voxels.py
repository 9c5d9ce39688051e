"""Voxel map: conversion, distance transform vs scipy, ray casting vs a NumPy traversal."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import ndimage

from jaxguide import voxels as V
from jaxguide.status import Status

SHAPE = (13, 9, 7)
VOX = (0.2, 0.3, 0.25)


def random_map(rng, shape=SHAPE, p_occ=0.08, p_exp=0.8, voxel=VOX, origin=(-1.0, 0.5, 2.0)):
    occ = rng.random(shape) < p_occ
    exp = rng.random(shape) < p_exp
    return V.make_map(occ, exp, origin=origin, voxel=voxel)


# ----------------------------------------------------------------------------------------------
# construction and conversion


def test_make_map_errors():
    occ = np.zeros((4, 5, 6), bool)
    with pytest.raises(ValueError, match="explored"):
        V.make_map(occ, np.zeros((4, 5, 5), bool))
    with pytest.raises(ValueError, match="origin"):
        V.make_map(occ, origin=(0.0, np.nan, 0.0))
    with pytest.raises(ValueError, match="voxel"):
        V.make_map(occ, voxel=(0.2, 0.0, 0.2))
    with pytest.raises(ValueError, match="occupied"):
        V.make_map(np.zeros((4, 5), bool))
    m = V.make_map(occ, True, voxel=0.2)
    assert m.shape == (4, 5, 6) and m.explored.all()
    np.testing.assert_array_equal(m.voxel, [0.2, 0.2, 0.2])


def test_world_index_roundtrip(rng):
    m = random_map(rng)
    idx = rng.integers(-3, 15, size=(200, 3))
    x = np.asarray(V.index_to_world(m, idx))
    np.testing.assert_allclose(x, np.asarray(m.origin) + idx * np.asarray(m.voxel), rtol=0, atol=1e-12)
    # any point strictly inside a voxel maps back to it
    jitter = (rng.random((200, 3)) - 0.5) * 0.999 * np.asarray(m.voxel)
    np.testing.assert_array_equal(np.asarray(V.world_to_index(m, x + jitter)), idx)
    inb = np.asarray(V.in_bounds(m, idx))
    np.testing.assert_array_equal(inb, np.all((idx >= 0) & (idx < np.array(SHAPE)), axis=1))


def test_obstacles_is_occupied_and_explored(rng):
    m = random_map(rng, p_occ=0.5, p_exp=0.5)
    np.testing.assert_array_equal(np.asarray(V.obstacles(m)), m.occupied & m.explored)


# ----------------------------------------------------------------------------------------------
# distance transform


def _check_dt(m, res):
    O = m.occupied & m.explored
    d_ref, i_ref = ndimage.distance_transform_edt(~O, sampling=m.voxel, return_indices=True)
    i_ref = np.moveaxis(i_ref, 0, -1)
    d2 = np.asarray(res.d2)
    nearest = np.asarray(res.nearest)
    np.testing.assert_allclose(d2, d_ref, rtol=0, atol=1e-12)
    # every nearest point is in O and at scipy's distance
    assert O[nearest[..., 0], nearest[..., 1], nearest[..., 2]].all()
    grid = np.stack(np.meshgrid(*[np.arange(s) for s in O.shape], indexing="ij"), -1)
    dn = np.linalg.norm((grid - nearest) * m.voxel, axis=-1)
    np.testing.assert_allclose(dn, d_ref, rtol=0, atol=1e-12)
    # index equals scipy's where the nearest O voxel is unique (brute force count of ties)
    Opts = np.argwhere(O)
    dall = np.linalg.norm((grid.reshape(-1, 1, 3) - Opts[None]) * m.voxel, axis=-1)
    unique = (np.abs(dall - dall.min(axis=1, keepdims=True)) < 1e-9).sum(axis=1) == 1
    unique = unique.reshape(O.shape)
    np.testing.assert_array_equal(nearest[unique], i_ref[unique])
    assert bool(res.has_O)
    return unique.mean()


@pytest.mark.parametrize("voxel", [VOX, (0.2, 0.2, 0.2)], ids=["anisotropic", "isotropic-int"])
@pytest.mark.parametrize("seed", range(4))
def test_distance_transform_matches_scipy(seed, voxel):
    rng = np.random.default_rng(seed)
    m = random_map(rng, p_occ=[0.01, 0.05, 0.2, 0.6][seed], voxel=voxel)
    if not (m.occupied & m.explored).any():
        pytest.skip("empty O")
    frac_unique = _check_dt(m, V.distance_transform(m))
    assert frac_unique > 0.3  # the index comparison is not vacuous
    np_res = V.distance_transform_np(m)
    np.testing.assert_allclose(np_res.d2, np.asarray(V.distance_transform(m).d2), atol=1e-12)


def test_distance_transform_single_obstacle_isotropic():
    occ = np.zeros((8, 11, 5), bool)
    occ[3, 7, 1] = True
    m = V.make_map(occ, True, voxel=0.5)
    res = V.distance_transform(m)
    g = np.stack(np.meshgrid(*[np.arange(s) for s in occ.shape], indexing="ij"), -1)
    np.testing.assert_allclose(np.asarray(res.d2), 0.5 * np.linalg.norm(g - [3, 7, 1], axis=-1), atol=1e-12)
    assert (np.asarray(res.nearest) == [3, 7, 1]).all()


@pytest.mark.parametrize("what", ["nothing", "unexplored"])
def test_distance_transform_empty_O(rng, what):
    occ = np.zeros(SHAPE, bool) if what == "nothing" else rng.random(SHAPE) < 0.5
    m = V.make_map(occ, None, voxel=VOX)
    for res in (V.distance_transform(m), V.distance_transform_np(m)):
        assert np.isinf(np.asarray(res.d2)).all()
        assert (np.asarray(res.nearest) == -1).all()
        assert not bool(res.has_O)


def test_distance_transform_integer_and_float_paths_agree(rng):
    m = random_map(rng, voxel=(0.25, 0.25, 0.25))
    a = V._distance_transform(m, True)
    b = V._distance_transform(m, False)
    np.testing.assert_allclose(np.asarray(a.d2), np.asarray(b.d2), rtol=0, atol=1e-12)
    O = m.occupied & m.explored
    na, nb = np.asarray(a.nearest), np.asarray(b.nearest)
    assert O[na[..., 0], na[..., 1], na[..., 2]].all() and O[nb[..., 0], nb[..., 1], nb[..., 2]].all()


def test_distance_transform_vmap_and_float32(rng):
    maps = [random_map(rng) for _ in range(3)]
    stacked = jax.tree_util.tree_map(lambda *a: np.stack(a), *maps)
    res = jax.vmap(V.distance_transform)(stacked)
    for b, m in enumerate(maps):
        d_ref = ndimage.distance_transform_edt(~(m.occupied & m.explored), sampling=m.voxel)
        np.testing.assert_allclose(np.asarray(res.d2[b]), d_ref, atol=1e-12)
    m32 = maps[0].replace(voxel=np.asarray(maps[0].voxel, np.float32), origin=np.asarray(maps[0].origin, np.float32))
    r32 = V.distance_transform(m32)
    assert r32.d2.dtype == jnp.float32
    d_ref = ndimage.distance_transform_edt(~(m32.occupied & m32.explored), sampling=maps[0].voxel)
    np.testing.assert_allclose(np.asarray(r32.d2), d_ref, rtol=1e-6, atol=1e-6)


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 2**31 - 1), st.floats(0.0, 0.7))
def test_distance_transform_property(seed, p):
    rng = np.random.default_rng(seed)
    occ = rng.random((6, 5, 4)) < p
    occ.flat[rng.integers(occ.size)] = True
    m = V.make_map(occ, True, voxel=(0.3, 0.2, 0.45))
    _check_dt(m, V.distance_transform(m))


def _brute_sq(O):
    """Exact squared voxel-count distance from every voxel to the nearest O voxel (int64, brute force)."""
    grid = np.stack(np.meshgrid(*[np.arange(s) for s in O.shape], indexing="ij"), -1).reshape(-1, 1, 3)
    return np.min(np.sum((grid - np.argwhere(O)[None]) ** 2, axis=-1), axis=1).reshape(O.shape)


# axis lengths around the min-plus block (16): 1-wide axes, one block, a padded second block
_AXES = st.sampled_from([1, 2, 15, 16, 17, 33])


def _check_both_paths(occ, iso):
    m = V.make_map(occ, True, voxel=0.25 if iso else (0.3, 0.2, 0.45))
    _check_dt(m, V.distance_transform(m))
    _check_dt(m, V._distance_transform(m, False))
    if iso:
        b = V._distance_transform(m, True)
        _check_dt(m, b)
        # the integer path's squared voxel counts are exact: d = sqrt(n) * voxel with n the brute-force count
        n = np.rint((np.asarray(b.d2) / 0.25) ** 2).astype(np.int64)
        np.testing.assert_array_equal(n, _brute_sq(occ))
        np.testing.assert_allclose(np.asarray(b.d2), np.sqrt(_brute_sq(occ)) * 0.25, rtol=0, atol=1e-12)


@pytest.mark.parametrize("iso", [True, False], ids=["isotropic", "anisotropic"])
@pytest.mark.parametrize("shape,p", [((1, 1, 1), 1.0), ((1, 17, 1), 1.0), ((16, 1, 33), 0.02), ((17, 2, 16), 0.3),
                                     ((2, 33, 15), 0.0)])
def test_distance_transform_blocks_and_degenerate_shapes(shape, p, iso):
    """One voxel, everything occupied, a lone obstacle, 1-wide axes, lengths off the block size (16)."""
    rng = np.random.default_rng(7)
    occ = rng.random(shape) < p
    occ.flat[rng.integers(occ.size)] = True
    _check_both_paths(occ, iso)


@pytest.mark.slow
@settings(max_examples=25, deadline=None)
@given(st.tuples(_AXES, _AXES, _AXES).filter(lambda s: s[0] * s[1] * s[2] <= 2000),  # _check_dt is O(N |O|)
       st.sampled_from([0.0, 0.02, 0.3, 1.0]), st.integers(0, 2**31 - 1), st.booleans())
def test_distance_transform_blocks_property(shape, p, seed, iso):
    rng = np.random.default_rng(seed)
    occ = rng.random(shape) < p
    occ.flat[rng.integers(occ.size)] = True
    _check_both_paths(occ, iso)


@pytest.mark.parametrize("shape", [(2, 1100, 1), (1, 1, 1100)], ids=["y", "z"])
def test_distance_transform_wide_axes_use_int64_keys(shape):
    """(inf + (n - 1)^2) << bits(n - 1) >= 2^30 here, so the packed keys are int64: still exact."""
    inf = V._int_inf(shape)
    n = max(shape[1:])
    assert ((inf + (n - 1) ** 2) << int(n - 1).bit_length()) >= 2**30
    occ = np.zeros(shape, bool)
    occ.flat[[3, occ.size // 2, occ.size - 5]] = True
    m = V.make_map(occ, True, voxel=0.2)
    res = V.distance_transform(m)
    _check_dt(m, res)
    n2 = np.rint((np.asarray(res.d2) / 0.2) ** 2).astype(np.int64)
    np.testing.assert_array_equal(n2, _brute_sq(occ))


def test_distance_transform_wide_axis_without_x64_stays_int32():
    """With x64 off the packed keys cannot be int64: the int32 two-reduction fallback is exact too."""
    occ = np.zeros((2, 1100, 1), bool)
    occ.flat[[3, occ.size // 2, occ.size - 5]] = True
    with jax.enable_x64(False):
        m = V.make_map(occ, True, voxel=np.float32(0.25))
        res = V.distance_transform(m)
        nearest = np.asarray(res.nearest)
    assert res.d2.dtype == jnp.float32
    np.testing.assert_array_equal(np.rint((np.asarray(res.d2, np.float64) / 0.25) ** 2).astype(np.int64),
                                  _brute_sq(occ))
    assert occ[nearest[..., 0], nearest[..., 1], nearest[..., 2]].all()


@pytest.mark.parametrize("integer", [True, False])
def test_distance_transform_ties_go_to_the_smaller_index_of_each_pass(integer):
    occ = np.zeros((5, 5, 5), bool)
    occ[[0, 4], 2, 2] = True  # equidistant along x from (2, 2, 2)
    occ[2, [0, 4], 0] = True  # equidistant along y from (2, 2, 0)
    m = V.make_map(occ, True, voxel=0.5)
    nearest = np.asarray(V._distance_transform(m, integer).nearest)
    assert nearest[2, 2, 2].tolist() == [0, 2, 2]
    assert nearest[2, 2, 0].tolist() == [2, 0, 0]
    # all four obstacles at sqrt(5) voxels: pass z takes k' = 0 over k' = 2, pass y had taken j' = 0
    assert nearest[2, 2, 1].tolist() == [2, 0, 0]


# ----------------------------------------------------------------------------------------------
# ray casting


def ray_cast_np(occ_shape, origin, voxel, stop_mask, p, d, t_max, max_steps):
    """Plain NumPy/Python Amanatides-Woo traversal of one ray (the test's reference)."""
    shape = np.array(occ_shape)
    u = (np.asarray(p, float) - origin) / voxel
    idx = np.floor(u + 0.5).astype(int)
    out = []
    if np.any(idx < 0) or np.any(idx >= shape) or t_max < 0:
        return out, False
    step = np.sign(d).astype(int)
    t_next = np.full(3, np.inf)
    t_delta = np.full(3, np.inf)
    for a in range(3):
        if d[a] != 0:
            face = idx[a] + (0.5 if d[a] > 0 else -0.5)
            t_next[a] = abs(face - u[a]) * voxel[a] / abs(d[a])
            t_delta[a] = voxel[a] / abs(d[a])
    while len(out) < max_steps:
        out.append(tuple(int(c) for c in idx))
        if stop_mask[tuple(idx)]:
            return out, True
        a = int(np.argmin(t_next))
        if t_next[a] > t_max:
            break
        idx = idx.copy()
        idx[a] += step[a]
        t_next[a] += t_delta[a]
        if np.any(idx < 0) or np.any(idx >= shape):
            break
    return out, False


def _segment_hits_box(p, d, t0, t1, lo, hi):
    """Slab test: does p + t d, t in [t0, t1], meet the closed box [lo, hi]?"""
    for a in range(3):
        if d[a] == 0:
            if p[a] < lo[a] or p[a] > hi[a]:
                return False
            continue
        ta, tb = sorted(((lo[a] - p[a]) / d[a], (hi[a] - p[a]) / d[a]))
        t0, t1 = max(t0, ta), min(t1, tb)
    return t0 <= t1 + 1e-12


@pytest.fixture(scope="module")
def ray_case():
    rng = np.random.default_rng(7)
    m = random_map(rng, p_occ=0.08)
    R = 300
    lo = np.asarray(m.origin) - 0.5 * np.asarray(m.voxel)
    ext = np.array(SHAPE) * np.asarray(m.voxel)
    # origins mostly inside, some outside the grid
    origins = lo + (rng.random((R, 3)) * 1.3 - 0.15) * ext
    dirs = rng.normal(size=(R, 3))
    dirs[:20, 1:] = 0.0  # axis-aligned rays
    dirs[20:40, 2] = 0.0  # rays in a plane
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    t_max = rng.uniform(0.0, 4.0, R)
    t_max[:10] = 100.0  # long enough to leave the grid
    return m, origins, dirs, t_max


@pytest.mark.parametrize("stop", ["occupied", "none"])
def test_ray_cast_matches_numpy(ray_case, stop):
    m, origins, dirs, t_max = ray_case
    stop_mask = m.occupied if stop == "occupied" else np.zeros(SHAPE, bool)
    max_steps = 40
    res = V.ray_cast(m, origins, dirs, t_max, stop_mask, max_steps)
    vox, valid, hit, n, status = (np.asarray(a) for a in res)
    assert (status == int(Status.SOLVED)).all()  # well-posed rays (an origin outside the grid included)
    n_outside = n_hit = 0
    for r in range(len(origins)):
        ref, ref_hit = ray_cast_np(SHAPE, np.asarray(m.origin), np.asarray(m.voxel), stop_mask,
                                   origins[r], dirs[r], t_max[r], max_steps)
        assert n[r] == len(ref), r
        assert hit[r] == ref_hit, r
        np.testing.assert_array_equal(vox[r, : n[r]], np.array(ref, dtype=int).reshape(-1, 3))
        np.testing.assert_array_equal(valid[r], np.arange(max_steps) < n[r])
        assert (vox[r, n[r]:] == -1).all()
        n_outside += n[r] == 0
        n_hit += ref_hit
    assert n_outside > 10  # origins outside the grid were exercised
    if stop == "occupied":
        assert n_hit > 20


def test_ray_cast_visits_exactly_the_voxels_the_segment_meets(ray_case):
    """Geometric check independent of the traversal: the visited set = the voxels whose box meets
    the segment up to its stopping parameter, and consecutive voxels are face neighbours."""
    m, origins, dirs, t_max = ray_case
    stop_mask = np.zeros(SHAPE, bool)
    res = V.ray_cast(m, origins, dirs, t_max, stop_mask, 60)
    vox, n = np.asarray(res.voxels), np.asarray(res.n)
    org, vs = np.asarray(m.origin), np.asarray(m.voxel)
    grid = np.argwhere(np.ones(SHAPE, bool))
    checked = 0
    for r in range(60, 140):
        if n[r] == 0 or n[r] == 60:
            continue
        checked += 1
        seq = vox[r, : n[r]]
        assert (np.abs(np.diff(seq, axis=0)).sum(axis=1) == 1).all()
        meets = {tuple(g) for g in grid
                 if _segment_hits_box(origins[r], dirs[r], 0.0, t_max[r], org + (g - 0.5) * vs, org + (g + 0.5) * vs)}
        # boundary-touching boxes (measure zero for random rays) are tolerated by the 1e-12 slack
        assert {tuple(s) for s in seq} == meets, r
    assert checked > 25


def test_ray_cast_edge_cases():
    occ = np.zeros((10, 10, 10), bool)
    occ[5, 2, 2] = True
    m = V.make_map(occ, True, voxel=0.2)
    o = np.array([[0.4, 0.4, 0.4], [0.4, 0.4, 0.4], [5.0, 0.4, 0.4], [0.4, 0.4, 0.4], [0.4, 0.4, 0.4]])
    d = np.array([[1.0, 0, 0], [-1.0, 0, 0], [1.0, 0, 0], [1.0, 0, 0], [1.0, 0, 0]])
    t = np.array([10.0, 10.0, 10.0, 0.25, 0.0])
    res = V.ray_cast(m, o, d, t, m.occupied, 12)
    np.testing.assert_array_equal(np.asarray(res.n), [4, 3, 0, 2, 1])
    np.testing.assert_array_equal(np.asarray(res.hit), [True, False, False, False, False])
    np.testing.assert_array_equal(np.asarray(res.voxels[0, :4, 0]), [2, 3, 4, 5])  # includes the hit
    np.testing.assert_array_equal(np.asarray(res.voxels[1, :3, 0]), [2, 1, 0])  # leaves the grid
    with pytest.raises(ValueError, match="stop_mask"):
        V.ray_cast(m, o, d, t, np.zeros((3, 3, 3), bool), 12)
    with pytest.raises(ValueError, match="max_steps"):
        V.ray_cast(m, o, d, t, m.occupied, 0)


def test_scatter_mask():
    vox = np.array([[[1, 2, 3], [-1, -1, -2]], [[0, 0, 0], [4, 4, 4]]])
    valid = np.array([[True, False], [True, True]])
    mask = np.asarray(V.scatter_mask((5, 5, 5), vox, valid))
    assert mask.sum() == 3 and mask[1, 2, 3] and mask[0, 0, 0] and mask[4, 4, 4] and not mask[4, 4, 3]


# ----------------------------------------------------------------------------------------------
# issue 13, item 4: maps and rays (regression tests: each failed on the old code)


@pytest.mark.parametrize("bad", [np.nan, -1.0, 0.4, 2, "no"])
def test_make_map_rejects_occupancy_that_is_not_bool_or_01(bad):
    occ = np.zeros((3, 4, 5)).astype(type(bad)) if not isinstance(bad, str) else np.full((3, 4, 5), "yes")
    occ[0, 1, 2] = bad
    with pytest.raises(ValueError, match="occupied must be bool or 0/1"):
        V.make_map(occ, True)  # old: cast by truthiness (NaN, -1, 0.4, 'no' -> occupied)
    with pytest.raises(ValueError, match="explored must be bool or 0/1"):
        V.make_map(np.zeros((3, 4, 5), bool), occ)


def test_make_map_accepts_exact_01_numbers():
    occ = np.zeros((3, 4, 5))
    occ[1, 2, 3] = 1.0
    m = V.make_map(occ, np.ones((3, 4, 5), np.int8))
    assert m.occupied.dtype == bool and m.occupied.sum() == 1 and m.occupied[1, 2, 3] and m.explored.all()


def test_distance_transform_checks_the_map():
    occ = np.zeros((4, 4, 4), bool)
    occ[1, 1, 1] = True
    bad = V.VoxelMap(occ, occ, np.zeros(3), np.array([np.nan, 0.2, 0.2]))
    with pytest.raises(ValueError, match="map.voxel must be finite"):
        V.distance_transform(bad)  # old: NaN distances
    with pytest.raises(ValueError, match="map.voxel must be > 0"):
        V.distance_transform(bad.replace(voxel=np.array([0.2, -0.2, 0.2])))
    with pytest.raises(ValueError, match="map.occupied must be bool or 0/1"):
        V.distance_transform(bad.replace(voxel=np.full(3, 0.2), occupied=np.full((4, 4, 4), 0.5)))


def _one_ray_map():
    occ = np.zeros((6, 6, 6), bool)
    occ[0, 0, 0] = True  # a NaN origin used to "traverse" (0, 0, 0) and hit this
    return V.make_map(occ, True, voxel=0.2)


_BAD_RAYS = [
    ("origins", [np.nan, 0.4, 0.4], [1.0, 0.0, 0.0], 1.0, Status.NONFINITE_INPUT),
    ("dirs", [0.4, 0.4, 0.4], [0.0, 0.0, 0.0], 1.0, Status.INVALID_INPUT),
    ("dirs", [0.4, 0.4, 0.4], [0.0, 0.0, 5e-324], 1.0, Status.INVALID_INPUT),  # subnormal: XLA flushes it to 0
    ("dirs", [0.4, 0.4, 0.4], [np.nan, 0.0, 0.0], 1.0, Status.NONFINITE_INPUT),
    ("dirs", [0.4, 0.4, 0.4], [np.inf, 0.0, 0.0], 1.0, Status.NONFINITE_INPUT),
    ("t_max", [0.4, 0.4, 0.4], [1.0, 0.0, 0.0], np.nan, Status.NONFINITE_INPUT),
]


@pytest.mark.parametrize("name, o, d, t, bit", _BAD_RAYS)
def test_ray_cast_rejects_bad_rays_at_the_boundary(name, o, d, t, bit):
    m = _one_ray_map()
    with pytest.raises(ValueError, match=f"ray_cast: {name}"):  # old: accepted silently
        V.ray_cast(m, np.array([o]), np.array([d]), np.array([t]), m.occupied, 8)


def test_ray_cast_bad_rays_inside_jit_get_a_status_bit_and_no_traversal():
    m = _one_ray_map()
    good = ([0.4, 0.0, 0.0], [-1.0, 0.0, 0.0], 10.0)  # (2, 0, 0) -> (0, 0, 0): hits
    rows = [good] + [(o, d, t) for _, o, d, t, _ in _BAD_RAYS]
    o, d, t = (np.array([r[i] for r in rows], float) for i in range(3))
    f = jax.jit(lambda o, d, t: V.ray_cast(m, o, d, t, m.occupied, 8))
    res = f(o, d, t)
    status = np.asarray(res.status)
    assert status[0] == int(Status.SOLVED) and np.asarray(res.n)[0] == 3 and bool(res.hit[0])
    np.testing.assert_array_equal(status[1:], [int(b) for *_, b in _BAD_RAYS])
    assert not np.asarray(res.hit)[1:].any() and (np.asarray(res.n)[1:] == 0).all()  # old: NaN origin hit (0,0,0)
    assert not np.asarray(res.valid)[1:].any() and (np.asarray(res.voxels)[1:] == -1).all()


def test_ray_cast_stop_mask_must_be_bool_or_01():
    m = _one_ray_map()
    o, d, t = np.array([[0.4, 0.4, 0.4]]), np.array([[1.0, 0, 0]]), np.array([1.0])
    with pytest.raises(ValueError, match="stop_mask must be bool or 0/1"):
        V.ray_cast(m, o, d, t, np.full(m.shape, 0.5), 8)
