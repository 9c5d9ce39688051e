"""Scenario worlds: geometry, free start/goal, connectivity through doors and stairs, persistence."""

import matplotlib

matplotlib.use("Agg")

import numpy as np  # noqa: E402
import pytest  # noqa: E402
from scipy import ndimage  # noqa: E402

from jaxguide import TACTICAL, clearance  # noqa: E402
from jaxguide.voxels import world_to_index  # noqa: E402
from sims import scenarios as S  # noqa: E402

CLEAR = clearance(TACTICAL)
NAMES = ["random", "office", "house", "building"]


@pytest.fixture(scope="module")
def small():
    return {n: S.get(n, small=True) for n in NAMES}


def _free(m):
    return S.free_graph_voxels(m.occupied, m.voxel, CLEAR)


def _connected(m, a, b):
    lab, _ = ndimage.label(_free(m), structure=np.ones((3, 3, 3)))
    ia, ib = (tuple(np.asarray(world_to_index(m, p))) for p in (a, b))
    return lab[ia] > 0 and lab[ia] == lab[ib]


@pytest.mark.parametrize("name", NAMES)
def test_small_variant_basics(small, name):
    s = small[name]
    m = s.map
    assert np.prod(m.shape) <= 50_000
    np.testing.assert_allclose(m.voxel, 0.2)
    occ = m.occupied
    for face in (occ[0], occ[-1], occ[:, 0], occ[:, -1], occ[:, :, 0], occ[:, :, -1]):
        assert face.all()  # outer walls, floor and ceiling
    free = _free(m)
    for p in (s.start, s.goal):
        assert free[tuple(np.asarray(world_to_index(m, p)))], (name, p)
    for e in s.explored.values():
        assert e.shape == m.shape and e.dtype == bool


@pytest.mark.parametrize("name", ["office", "house", "building"])
def test_start_reaches_goal(small, name):
    s = small[name]
    assert _connected(s.map, s.start, s.goal)


def test_random_maps_follow_the_study():
    s = S.random_cubes(seed=4)
    m = s.map
    assert m.shape == (100, 60, 50)  # 20 x 12 x 10 m = 2400 m^3 at 0.2 m
    assert 0.30 <= m.occupied.mean() < 0.31
    assert len(s.explored) == 10
    fr = np.array([e.mean() for e in s.explored.values()])
    assert np.all((fr > 0.08) & (fr < 0.12))
    # explored set q = voxels within 4 m of centre q (5 x 2 grid at mid-height)
    c = np.array(s.info["centres"])
    np.testing.assert_allclose(c[:5, 0], [2, 6, 10, 14, 18])
    np.testing.assert_allclose(c[:, 2], 5.0)
    idx = np.argwhere(s.explored["sphere7"])
    pts = np.asarray(m.origin) + idx * 0.2
    assert np.linalg.norm(pts - c[7], axis=1).max() <= 4.0 + 1e-9
    # 1 m cubes: every occupied interior voxel belongs to a 5 x 5 x 5 block of occupied voxels
    assert ndimage.binary_opening(m.occupied[1:-1, 1:-1, 1:-1], np.ones((5, 5, 5))).sum() > 0.9 * (
        m.occupied[1:-1, 1:-1, 1:-1].sum() - 1
    )
    # seeded
    s2 = S.random_cubes(seed=4)
    np.testing.assert_array_equal(s2.map.occupied, m.occupied)
    assert (S.random_cubes(seed=5).map.occupied != m.occupied).any()


def test_office_explored_sizes_and_open_route():
    s = S.office()
    assert np.prod(s.map.shape) >= 300_000
    for k, target in s.info["targets"].items():
        assert abs(int(s.explored[k].sum()) - target) <= 0.01 * target, k
    # the straight start -> goal route crosses open space (every sample free with clearance)
    free = _free(s.map)
    t = np.linspace(0, 1, 400)[:, None]
    pts = s.start + t * (s.goal - s.start)
    assert free[tuple(np.asarray(world_to_index(s.map, pts)).T)].all()
    assert np.linalg.norm(s.goal - s.start) > 20.0
    # south part has a low ceiling: above 3 m at y < 6 m is solid, the bay is open up to 5 m
    m = s.map
    ij = np.asarray(world_to_index(m, np.array([[10.0, 3.0, 3.5], [10.0, 11.0, 4.5]])))
    assert m.occupied[tuple(ij[0])] and not m.occupied[tuple(ij[1])]


def test_building_fixed_geometry():
    for small in (True, False):
        s = S.building(small=small, R=1.2)
        m = s.map
        np.testing.assert_allclose(s.start, [17.0, 17.0, 1.4])
        np.testing.assert_allclose(s.goal, [17.0, 17.0, 4.6])
        # the slab between start and goal is occupied; the disc variant leaves it unexplored
        z = np.arange(m.shape[2]) * 0.2
        col = world_to_index(m, np.array([17.0, 17.0, 0.0]))
        slab = (z >= 2.8 - 1e-9) & (z <= 3.2 + 1e-9)
        assert m.occupied[col[0], col[1], slab].all()
        assert not s.explored["all_but_disc"][col[0], col[1], slab].any()
        unexp = ~s.explored["all_but_disc"]
        X = np.asarray(m.origin)[:2] + np.argwhere(unexp)[:, :2] * 0.2
        assert np.linalg.norm(X - 17.0, axis=1).max() <= 1.2 + 1e-9
        assert s.explored["all"].all()
        # doors: at least 1.8 m clear in the west wall, one per floor
        f0 = s.info["footprint"][0]
        wall = m.occupied[int(round((f0 - m.origin[0]) / 0.2))]
        for zd in (1.4, 4.4):
            k = int(round(zd / 0.2))
            assert (~wall[:, k]).sum() * 0.2 >= 1.8
        # the doors are the only way up: blocking them disconnects start and goal
        assert _connected(m, s.start, s.goal)
        occ = m.occupied.copy()
        occ[int(round((f0 - m.origin[0]) / 0.2))] = True
        assert not _connected(m.replace(occupied=occ), s.start, s.goal)
    with pytest.raises(ValueError, match="R must be"):
        S.building(R=0.0)


def test_house_small_paths(small):
    s = small["house"]
    _check_house_paths(s, min_len=20, max_len=400)


@pytest.mark.slow
def test_house_full_paths():
    s = S.house()
    assert s.map.shape[0] * 0.2 >= 25 and s.map.shape[1] * 0.2 >= 20
    assert len(s.paths) == 10
    _check_house_paths(s, min_len=175, max_len=400)
    # every path climbs the stair (x in [21, 24] m while between the floors)
    for p in s.paths:
        mid = p[(p[:, 2] > 2.5) & (p[:, 2] < 3.9)]  # above the first-floor band, below the second
        assert len(mid) and (mid[:, 0] > 20.5).all() and (mid[:, 0] < 24.5).all()


def _check_house_paths(s, min_len, max_len):
    free = _free(s.map)
    d_free = ndimage.distance_transform_edt(~free, sampling=s.map.voxel)
    starts = set()
    for p in s.paths:
        assert min_len <= len(p) <= max_len
        step = np.linalg.norm(np.diff(p, axis=0), axis=1)
        assert step.max() <= 0.2 + 1e-9 and step.min() > 0.1
        np.testing.assert_allclose(p[-1], s.goal, atol=1e-9)
        assert p[0][2] < s.info["slab"][0] and p[-1][2] > s.info["slab"][1]  # first floor -> second
        # each waypoint lies within half a voxel diagonal of a graph voxel
        ij = np.asarray(world_to_index(s.map, p))
        assert (d_free[tuple(ij.T)] <= 0.2 * np.sqrt(3) / 2 + 1e-9).all()
        starts.add(tuple(np.round(p[0], 6)))
    assert len(starts) == len(s.paths)  # from different rooms


def test_save_load_roundtrip(small, tmp_path):
    for name in ("house", "building"):
        s = small[name]
        f = S.save(s, tmp_path / f"{name}.npz")
        r = S.load(f)
        assert r.name == s.name and r.info == s.info
        np.testing.assert_array_equal(r.map.occupied, s.map.occupied)
        np.testing.assert_array_equal(r.map.explored, s.map.explored)
        np.testing.assert_array_equal(r.start, s.start)
        assert set(r.explored) == set(s.explored)
        for a, b in zip(r.paths, s.paths, strict=True):
            np.testing.assert_array_equal(a, b)
        v = r.with_explored(sorted(r.explored)[0])
        np.testing.assert_array_equal(v.explored, s.explored[sorted(r.explored)[0]])


def test_plot_slices_and_errors(small):
    s = small["office"]
    ax = S.plot_slices(s.map, z=[0.6, 1.4], paths=[np.stack([s.start, s.goal])],
                       partitions=np.array([[[0, 0, 0], [10, 10, 10]]]))
    assert len(ax) == 2 and len(ax[0].images) == 1
    with pytest.raises(ValueError, match="scenario name"):
        S.get("castle")
    with pytest.raises(ValueError, match="explored set"):
        s.with_explored("nope")


@pytest.mark.parametrize("small", [True, False])
def test_two_story_follows_the_text(small):
    s = S.two_story(small=small)
    m = s.map
    occ = np.asarray(m.occupied)
    np.testing.assert_allclose(s.start, [1.0, 1.0, 1.0])
    assert not np.asarray(m.explored).any()  # the mission starts with nothing explored
    for face in (occ[0], occ[-1], occ[:, 0], occ[:, -1], occ[:, :, 0], occ[:, :, -1]):
        assert face.all()
    n = int(np.prod(m.shape))
    if small:
        assert n <= 50_000
    else:
        assert 2.8e5 <= n <= 3.2e5  # 538.30 / 0.0018 and 1028 / 0.0034 both ~3.0e5
        assert len(s.info["goals"]) == 5
    pts = [s.start, s.goal] + [np.asarray(p) for p in s.info["goals"]]
    free = _free(m)
    lab, _ = ndimage.label(free, structure=np.ones((3, 3, 3)))
    ids = {int(lab[tuple(np.asarray(world_to_index(m, p)))]) for p in pts}
    assert len(ids) == 1 and 0 not in ids  # all free with clearance, all in the start's component
    # a first-floor ceiling: the slab is solid except above the stair
    slab = s.info["slab"]
    k = int(round(0.5 * (slab[0] + slab[1]) / 0.2))
    x0, x1, y0, y1 = s.info["stair"]
    layer = occ[1:-1, 1:-1, k]
    assert 0.8 < layer.mean() < 1.0
    i = np.asarray(world_to_index(m, np.array([0.5 * (x0 + x1), 0.5 * (y0 + y1), 0.0])))
    assert not occ[i[0], i[1], k]  # the opening
    # the stair is the only way up: filling its opening disconnects the first floor from the second
    occ2 = occ.copy()
    ia = np.asarray(world_to_index(m, np.array([x0, y0, slab[0]])))
    ib = np.asarray(world_to_index(m, np.array([x1, y1, slab[1]])))
    occ2[ia[0]:ib[0] + 1, ia[1]:ib[1] + 1, ia[2]:ib[2] + 1] = True
    assert _connected(m, s.start, s.goal) and not _connected(m.replace(occupied=occ2), s.start, s.goal)
    assert s.start[2] < slab[0] < slab[1] < s.goal[2]
    if not small:  # the corners near (7, 5, 1) and (10, 5, 1): a wall ends there
        for x, dx in ((7.0, -0.4), (10.0, 0.4)):
            j_in = np.asarray(world_to_index(m, np.array([x - np.sign(dx) * 0.1, 4.6, 1.0])))
            j_out = np.asarray(world_to_index(m, np.array([x + dx, 4.6, 1.0])))
            assert occ[tuple(j_in)] and not occ[tuple(j_out)]


def test_two_story_registered_and_saved(tmp_path):
    s = S.get("two_story", small=True)
    r = S.load(S.save(s, tmp_path / "t.npz"))
    assert r.name == "two_story" and r.info == s.info
    np.testing.assert_array_equal(r.map.occupied, s.map.occupied)
