"""Fuzz of the map entries (issue 13, item 4): make_map, distance_transform, ray_cast, partition, select_goal.

Bad inputs raise a ValueError naming the argument; valid ones give the right answer (occupancy equals
the 0/1 values, distances equal scipy's, rays are SOLVED or carry the status bit of their defect); no
NaN answer and no other exception.  One jit compile per function (fixed shapes).
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import ndimage

import jaxguide as jg
from jaxguide import goals as G
from jaxguide import voxels as V
from jaxguide.params import ParameterError
from jaxguide.status import Status

SHAPE = (6, 5, 4)
GOOD01 = [0, 1, 0.0, 1.0, True, False, -0.0]
BAD01 = [np.nan, -1, 0.4, 2, np.inf, -np.inf, 1.0000001, -1e-300]


@settings(max_examples=150, deadline=None)
@given(data=st.data(), bad=st.booleans(), which=st.sampled_from(["occupied", "explored"]))
def test_make_map_occupancy(data, bad, which):
    n = int(np.prod(SHAPE))
    vals = data.draw(st.lists(st.sampled_from(GOOD01), min_size=n, max_size=n))
    a = np.array(vals, dtype=data.draw(st.sampled_from([float, np.float32, object]))).reshape(SHAPE)
    if bad:
        k = data.draw(st.integers(0, n - 1))
        a.flat[k] = data.draw(st.sampled_from(BAD01))
        a = a.astype(float) if a.dtype == object else a
    other = np.zeros(SHAPE, bool)
    args = (a, other) if which == "occupied" else (other, a)
    if bad and not np.all((a == 0) | (a == 1)):
        with pytest.raises(ValueError, match=f"{which} must be bool or 0/1"):
            V.make_map(*args)
    else:
        m = V.make_map(*args)
        got = m.occupied if which == "occupied" else m.explored
        assert got.dtype == bool
        np.testing.assert_array_equal(got, np.asarray(a, float) != 0)  # zero wrong results


@pytest.mark.parametrize("occ", ["no", np.array(["a"] * 8).reshape(2, 2, 2), np.full((2, 2, 2), None),
                                 np.full((2, 2, 2), 1j)])
def test_make_map_rejects_non_numeric_occupancy(occ):
    with pytest.raises(ValueError, match="occupied must be bool or 0/1"):
        V.make_map(occ)


BAD_GEOM = [
    ("origin", (0.0, np.nan, 0.0)), ("origin", (0.0, np.inf, 0.0)), ("origin", (0.0, 0.0)), ("origin", "abc"),
    ("origin", (True, False, True)), ("voxel", 0.0), ("voxel", -0.2), ("voxel", np.nan), ("voxel", np.inf),
    ("voxel", (0.2, 0.2)), ("voxel", "0.2"), ("voxel", True), ("voxel", (0.2, -0.1, 0.2)),
]


@pytest.mark.parametrize("name, value", BAD_GEOM)
def test_make_map_and_distance_transform_reject_bad_geometry(name, value):
    occ = np.zeros(SHAPE, bool)
    occ[1, 1, 1] = True
    with pytest.raises(ValueError, match=name):
        V.make_map(occ, True, **{name: value})
    ok = V.make_map(occ, True)
    raw = value if isinstance(value, str) else np.asarray(value)
    if name == "voxel" and np.ndim(raw) == 0 and not isinstance(raw, str):
        raw = np.full(3, raw)
    with pytest.raises(ValueError, match=f"map.{name}"):
        V.distance_transform(ok.replace(**{name: raw}))  # a VoxelMap built by hand: still checked


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), p=st.floats(0.0, 0.3), aniso=st.booleans())
def test_distance_transform_no_nan_and_equals_scipy(seed, p, aniso):
    rng = np.random.default_rng(seed)
    occ = rng.random(SHAPE) < p
    vox = (0.2, 0.3, 0.25) if aniso else 0.2
    m = V.make_map(occ, True, voxel=vox)
    df = V.distance_transform(m)
    d = np.asarray(df.d2)
    assert not np.isnan(d).any()
    if occ.any():
        ref = ndimage.distance_transform_edt(~occ, sampling=np.asarray(m.voxel))
        np.testing.assert_allclose(d, ref, rtol=1e-12, atol=1e-12)
    else:
        assert np.isinf(d).all()


# ----------------------------------------------------------------------------------------------
# ray_cast: concrete inputs raise; traced ones get a status bit and traverse nothing

R, MAX_STEPS = 8, 16


@pytest.fixture(scope="module")
def ray_map():
    rng = np.random.default_rng(3)
    return V.make_map(rng.random(SHAPE) < 0.15, True, voxel=0.2)


@pytest.fixture(scope="module")
def cast_jit(ray_map):
    return jax.jit(lambda o, d, t: V.ray_cast(ray_map, o, d, t, ray_map.occupied, MAX_STEPS))


SPECIAL = [np.nan, np.inf, -np.inf, 0.0, 5e-324, 1e-310]  # 5e-324, 1e-310: subnormal


@st.composite
def _rays(draw):
    o = np.array(draw(st.lists(st.floats(-0.5, 1.5), min_size=3 * R, max_size=3 * R))).reshape(R, 3)
    d = np.array(draw(st.lists(st.floats(-1, 1), min_size=3 * R, max_size=3 * R))).reshape(R, 3)
    t = np.array(draw(st.lists(st.floats(-0.5, 3.0), min_size=R, max_size=R)))
    for _ in range(draw(st.integers(0, 4))):  # adversarial: NaN / inf coordinates, zero directions, NaN t_max
        arr = draw(st.sampled_from(["o", "d", "t", "dzero"]))
        i = draw(st.integers(0, R - 1))
        if arr == "dzero":
            d[i] = 0.0
        elif arr == "t":
            t[i] = draw(st.sampled_from([np.nan, np.inf, -np.inf]))
        else:
            (o if arr == "o" else d)[i, draw(st.integers(0, 2))] = draw(st.sampled_from(SPECIAL))
    return o, d, t


def _expected_status(o, d, t):
    finite = np.isfinite(o).all(1) & np.isfinite(d).all(1) & ~np.isnan(t)
    nonzero = (np.abs(d) >= np.finfo(float).tiny).any(1)  # subnormal directions count as zero
    return np.where(finite, np.where(nonzero, int(Status.SOLVED), int(Status.INVALID_INPUT)),
                    int(Status.NONFINITE_INPUT))


@settings(max_examples=80, deadline=None)
@given(rays=_rays())
def test_ray_cast_fuzz(rays, ray_map, cast_jit):
    o, d, t = rays
    want = _expected_status(o, d, t)
    res = cast_jit(jnp.asarray(o), jnp.asarray(d), jnp.asarray(t))
    st_, n, hit, valid = (np.asarray(a) for a in (res.status, res.n, res.hit, res.valid))
    np.testing.assert_array_equal(st_, want)
    bad = want != int(Status.SOLVED)
    assert (n[bad] == 0).all() and not hit[bad].any() and not valid[bad].any()  # never a fake hit
    vox = np.asarray(res.voxels)
    assert (vox[~valid] == -1).all() and (vox[valid] >= 0).all()
    assert (vox[valid] < np.array(SHAPE)).all()
    # a hit is the last traversed voxel and it is occupied
    for i in np.flatnonzero(hit):
        assert ray_map.occupied[tuple(vox[i, n[i] - 1])]
    if bad.any():
        with pytest.raises(ValueError, match="ray_cast: (origins|dirs|t_max)"):
            V.ray_cast(ray_map, o, d, t, ray_map.occupied, MAX_STEPS)
    else:
        eager = V.ray_cast(ray_map, o, d, t, ray_map.occupied, MAX_STEPS)
        np.testing.assert_array_equal(np.asarray(eager.voxels), vox)


@pytest.mark.parametrize("kw, frag", [
    ({"max_steps": 0}, "max_steps"), ({"max_steps": 2.5}, "max_steps"), ({"max_steps": True}, "max_steps"),
    ({"max_steps": "8"}, "max_steps"), ({"stop_mask": np.zeros((2, 2, 2), bool)}, "stop_mask"),
    ({"stop_mask": np.full(SHAPE, 0.5)}, "stop_mask"), ({"origins": np.zeros((R, 2))}, "origins"),
    ({"dirs": np.ones((R + 1, 3))}, "dirs"),
])
def test_ray_cast_shape_and_option_errors(kw, frag, ray_map):
    a = dict(origins=np.full((R, 3), 0.4), dirs=np.tile([1.0, 0, 0], (R, 1)), t_max=np.ones(R),
             stop_mask=ray_map.occupied, max_steps=MAX_STEPS)
    a.update(kw)
    with pytest.raises(ValueError, match=frag):
        V.ray_cast(ray_map, **a)


# ----------------------------------------------------------------------------------------------
# goals: partition and select_goal entry checks

MUS = dict(mu1=0.9, mu3=0.3, mu4=4, mu5=0.2)
BAD_MU = {
    "mu1": [0.0, 1.0, -0.1, np.nan, np.inf, "0.9", True, 1j],
    "mu3": [0.05, 0.1, 0.0, -1.0, np.nan, "0.3", True],
    "mu4": [0, -1, 2.5, "16", True, np.nan, np.array([4.0, 2.5])],
    "mu5": [1.0, -0.01, np.nan, np.inf, "0.2", False],
}


@pytest.fixture(scope="module")
def small_map():
    rng = np.random.default_rng(1)
    return V.make_map(rng.random((8, 8, 8)) < 0.1, rng.random((8, 8, 8)) < 0.6, voxel=0.2)


@pytest.mark.parametrize("name", sorted(BAD_MU))
def test_partition_rejects_bad_mus(name, small_map):
    for v in BAD_MU[name]:
        kw = dict(MUS, **{name: v})
        with pytest.raises(ParameterError) as e:
            G.partition(small_map, kw["mu1"], kw["mu3"], kw["mu4"], kw["mu5"])
        assert e.value.name == name and name in str(e.value) and "partition" in str(e.value), str(e.value)


@pytest.mark.parametrize("depth", [0, -1, 2.5, "3", True])
def test_partition_rejects_bad_depth(depth, small_map):
    with pytest.raises(ValueError, match="max_depth"):
        G.partition(small_map, **MUS, max_depth=depth)


def test_partition_rejects_bad_maps(small_map):
    for kw, frag in [({"occupied": np.full((8, 8, 8), 0.5)}, "occupied"), ({"explored": np.zeros((8, 8))}, "explored"),
                     ({"voxel": np.array([0.2, np.nan, 0.2])}, "voxel"), ({"origin": np.zeros(2)}, "origin")]:
        with pytest.raises(ValueError, match=frag):
            G.partition(small_map.replace(**kw), **MUS)


def _gp(**kw):
    return jg.TACTICAL.replace(**dict(dict(mu1=0.9, mu2=0.5, mu3=0.3, mu4=np.int32(4), mu5=0.2), **kw))


def test_select_goal_entry_checks(small_map):
    r, v = np.full(3, 0.7), np.zeros(3)
    cases = [({"r": np.array([np.nan, 0, 0])}, "r and v"), ({"v": np.array([0, np.inf, 0])}, "r and v"),
             ({"r": np.zeros(2)}, "r and v"), ({"r": "abc"}, "r and v"),
             ({"d2": np.zeros((2, 2, 2))}, "d2"), ({"d2": np.full((8, 8, 8), np.nan)}, "d2"),
             ({"d2": -np.ones((8, 8, 8))}, "d2"), ({"max_depth": 0}, "max_depth"), ({"max_depth": 1.5}, "max_depth"),
             ({"v_min": -1.0}, "v_min"), ({"v_min": np.nan}, "v_min"), ({"v_min": None}, "v_min"),
             ({"max_tries": 0}, "max_tries"), ({"max_tries": 2.0}, "max_tries")]
    for kw, frag in cases:
        a = dict(r=r, v=v, d2=None)
        a.update(kw)
        with pytest.raises(ValueError, match=frag):
            G.select_goal(small_map, a.pop("r"), a.pop("v"), _gp(), **a)
    for name, vals in BAD_MU.items():
        for val in vals:
            with pytest.raises(ParameterError) as e:
                G.select_goal(small_map, r, v, _gp(**{name: val}))
            assert e.value.name == name and "select_goal" in str(e.value), str(e.value)
    with pytest.raises(ParameterError, match="mu2"):
        G.select_goal(small_map, r, v, _gp(mu2=1.5))
    # a valid call answers: a finite goal or a named status, never NaN with SOLVED
    g = G.select_goal(small_map, r, v, _gp())
    if g.status & int(Status.SOLVED):
        assert np.isfinite(g.point).all()
