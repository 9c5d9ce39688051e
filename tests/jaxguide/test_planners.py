"""Tactical planners: kappa (3.5), A*, LPA*, D* Lite against scipy's Dijkstra and a heapq reference."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import planning_maps as maps  # registered by tests/conftest.py
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy import ndimage
from scipy.sparse.csgraph import dijkstra as cs_dijkstra

import jaxguide
from jaxguide.planning import (
    DStarLite,
    GoalInObstacleError,
    GoalOffGraphError,
    LPAStar,
    OutsideMapError,
    PathExtractionError,
    PlanningError,
    StartInObstacleError,
    UnreachableGoalError,
    astar,
    biased_length,
    kappa,
    kappa_jax,
)
from jaxguide.planning.graph import neighbour_offsets
from jaxguide.reference import planning_numpy as ref
from jaxguide.status import Status, has, ok

PRESETS = {"tactical": jaxguide.TACTICAL, "reckless": jaxguide.RECKLESS}
SHAPE = (12, 9, 7)  # one small shape for the numba kernels' random-map tests
COST_RTOL = 1e-12  # float64 sums of <= a few hundred positive terms in a different order


def _mus(p):
    g = p.guidance
    return float(g.mu6), float(g.mu7), float(g.mu8)


def _random_map(seed, density, voxel, shape=SHAPE):
    rng = np.random.default_rng(seed)
    O = rng.random(shape) < density
    d2 = ndimage.distance_transform_edt(~O, sampling=voxel) if O.any() else np.full(shape, np.inf)
    return O, d2, rng


def _pick(rng, d2, clear, n=2):
    mem = np.argwhere(d2 > clear)
    if len(mem) < n:
        return None
    return [mem[i] for i in rng.choice(len(mem), n, replace=False)]


def _scipy_cost(d2, voxel, p, s, t, conn, danger=None, mode="both"):
    g = p.guidance
    M = float(g.M) if mode == "both" else float(g.M1)
    A = ref.csgraph_matrix(d2, voxel, jaxguide.clearance(p), *_mus(p), conn, danger, M, mode, float(g.M1))
    D = cs_dijkstra(A, indices=np.ravel_multi_index(tuple(s), d2.shape))
    return D[np.ravel_multi_index(tuple(t), d2.shape)]


def _check_path(path, d2, voxel, p, s, t, conn, danger=None, mode="both"):
    """Independent checks of a Path: endpoints, steps, graph membership, no repeats, cost (3.3)."""
    idx = path.indices
    assert np.array_equal(idx[0], s) and np.array_equal(idx[-1], t)
    steps = np.diff(idx, axis=0)
    assert np.all(np.abs(steps).max(axis=1) == 1), "consecutive waypoints must be distinct neighbours"
    assert np.all((steps**2).sum(1) <= {6: 1, 18: 2, 26: 3}[conn])
    assert np.all(d2[tuple(idx.T)] > jaxguide.clearance(p))
    assert np.all(np.linalg.norm(np.diff(path.waypoints, axis=0), axis=1) > 0)
    assert len(np.unique(idx, axis=0)) == len(idx), "no voxel may repeat on a path"
    np.testing.assert_allclose(path.waypoints, idx * voxel, rtol=0, atol=1e-12)
    g = p.guidance
    M = float(g.M) if mode == "both" else float(g.M1)
    direct = ref.path_cost(d2, voxel, idx, *_mus(p), danger, M, mode, float(g.M1))
    assert path.cost == pytest.approx(direct, rel=COST_RTOL)


# ----------------------------------------------------------------------------------------------
# kappa (3.5), erratum 1


def test_kappa_shape_and_values():
    mu6, mu7, mu8 = 0.8, 1.6, 0.45
    a = np.array([0.0, 0.5, 0.8, 1.0, 1.2, 1.4, 1.6, 2.0, np.inf])
    k = kappa(a, mu6, mu7, mu8)
    # by hand: kappa = mu8 + (1 - mu8) (1 + cos(2 pi (a - mu6)/(mu7 - mu6))) / 2 inside the band
    q1 = mu8 + 0.55 * 0.5 * (1 + math.cos(math.pi / 2))
    q3 = mu8 + 0.55 * 0.5 * (1 + math.cos(1.5 * math.pi))
    hand = [1, 1, 1, q1, mu8, q3, 1, 1, 1]
    np.testing.assert_allclose(k, hand, rtol=0, atol=1e-15)
    # continuity at the band ends and the minimum at the midpoint
    eps = 1e-9
    for e in (mu6, mu7):
        assert abs(kappa(e - eps, mu6, mu7, mu8) - kappa(e + eps, mu6, mu7, mu8)) < 1e-6
    x = np.linspace(0, 3, 3001)
    assert kappa(x, mu6, mu7, mu8).min() == pytest.approx(mu8, abs=1e-12)
    assert x[np.argmin(kappa(x, mu6, mu7, mu8))] == pytest.approx(1.2, abs=1e-3)


@settings(max_examples=40, deadline=None)
@given(
    a=st.lists(st.floats(0, 5, allow_nan=False), min_size=1, max_size=20),
    mu6=st.floats(0.05, 2.0),
    width=st.floats(0.05, 3.0),
    mu8=st.floats(0.0, 0.99),
)
def test_kappa_jax_matches_numpy(a, mu6, width, mu8):
    mu7 = mu6 + width
    a = np.array(a + [np.inf])
    kj = np.asarray(jax.jit(kappa_jax)(jnp.asarray(a), mu6, mu7, mu8))
    np.testing.assert_allclose(kj, kappa(a, mu6, mu7, mu8), rtol=0, atol=1e-12)
    assert np.all(kj >= mu8 - 1e-12) and np.all(kj <= 1 + 1e-12)


def test_kappa_jax_grad_vmap_finite():
    a = jnp.array([0.3, 1.0, 1.2, 1.5, 3.0, jnp.inf])
    g = jax.vmap(jax.grad(lambda x: kappa_jax(x, 0.8, 1.6, 0.45)))(a)
    assert np.all(np.isfinite(np.asarray(g)))
    # d kappa / d a = -(1 - mu8) pi / (mu7 - mu6) sin(2 pi (a - mu6) / (mu7 - mu6)) in the band
    expect = -(0.55) * math.pi / 0.8 * math.sin(2 * math.pi * 0.2 / 0.8)
    assert float(g[1]) == pytest.approx(expect, rel=1e-12)
    assert float(g[0]) == 0.0 and float(g[-1]) == 0.0
    gm = jax.grad(lambda m8: kappa_jax(1.2, 0.8, 1.6, m8))(0.45)  # kappa(mid) = mu8
    assert float(gm) == pytest.approx(1.0, abs=1e-12)


def test_biased_length_variants():
    d = np.array([[0.2, 0.0, 0.2], [0.0, 0.2, -0.2], [0.2, 0.2, 0.0]])
    r = math.sqrt
    np.testing.assert_allclose(biased_length(d, 100.0, "both"), [r(0.04 + 4), r(0.04 + 4), r(0.08)])
    np.testing.assert_allclose(biased_length(d, 1.0, "up", 50.0), [r(0.04 + 2), r(0.08), r(0.08)])
    np.testing.assert_allclose(biased_length(d, 1.0, "down", 50.0), [r(0.08), r(0.04 + 2), r(0.08)])
    with pytest.raises(ValueError, match="mode"):
        biased_length(d, 2.0, "sideways")


@settings(max_examples=60, deadline=None)
@given(
    d=st.floats(0.0, 4.0),
    k=st.integers(0, 25),
    r=st.tuples(*[st.integers(-30, 30)] * 3),
    preset=st.sampled_from(sorted(PRESETS)),
    aniso=st.tuples(*[st.floats(0.1, 0.4)] * 3),
)
def test_heuristic_consistent(d, k, r, preset, aniso):
    """h(u) <= c(u, v) + h(v) for every edge u -> v: kappa >= mu8 and the triangle inequality (3.4)."""
    p = PRESETS[preset]
    mu6, mu7, mu8 = _mus(p)
    vox = np.array(aniso)
    off = neighbour_offsets(26)[k]
    goal = np.zeros(3)
    u = np.array(r, float) * vox
    v = u + off * vox
    c = float(kappa(d, mu6, mu7, mu8)) * float(np.linalg.norm(off * vox))
    h = lambda x: mu8 * np.linalg.norm(x - goal)
    assert h(u) <= c + h(v) + 1e-12


# ----------------------------------------------------------------------------------------------
# A* against scipy.sparse.csgraph.dijkstra and the heapq reference


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    seed=st.integers(0, 10_000),
    density=st.floats(0.0, 0.06),
    preset=st.sampled_from(sorted(PRESETS)),
    conn=st.sampled_from([6, 18, 26]),
    aniso=st.booleans(),
)
def test_astar_equals_scipy_dijkstra(seed, density, preset, conn, aniso):
    p = PRESETS[preset]
    vox = np.array([0.2, 0.25, 0.3]) if aniso else np.full(3, 0.2)
    O, d2, rng = _random_map(seed, density, vox)
    st_ = _pick(rng, d2, jaxguide.clearance(p))
    if st_ is None:
        return
    s, t = st_
    want = _scipy_cost(d2, vox, p, s, t, conn)
    if not np.isfinite(want):
        with pytest.raises(UnreachableGoalError):
            astar(d2, s * vox, t * vox, p, voxel=vox, connectivity=conn)
        return
    path = astar(d2, s * vox, t * vox, p, voxel=vox, connectivity=conn)
    assert path.cost == pytest.approx(want, rel=COST_RTOL)
    assert has(path.status, Status.SOLVED) and not has(path.status, Status.START_SNAPPED)
    _check_path(path, d2, vox, p, s, t, conn)


@pytest.mark.parametrize("preset", sorted(PRESETS))
def test_astar_equals_heapq_reference_and_voxelmap_input(preset):
    p = PRESETS[preset]
    vox = np.array([0.2, 0.2, 0.25])
    O, d2, rng = _random_map(7, 0.04, vox)
    G = ref.dict_graph(d2, vox, jaxguide.clearance(p), *_mus(p), 26)
    want = math.inf
    while not math.isfinite(want):
        s, t = _pick(rng, d2, jaxguide.clearance(p))
        want, _ = ref.dijkstra(G, tuple(s), tuple(t))
    path = astar(d2, s * vox, t * vox, p, voxel=vox)
    assert path.cost == pytest.approx(want, rel=COST_RTOL)

    class Map:  # duck-typed VoxelMap: O = occupied & explored; an unexplored occupied voxel is free
        occupied = O | np.pad(np.ones((1, 1, 1), bool), [(0, SHAPE[0] - 1), (0, SHAPE[1] - 1), (0, SHAPE[2] - 1)])
        explored = O.copy()
        origin = np.array([1.0, -2.0, 0.5])
        voxel = vox

    pm = astar(Map, Map.origin + s * vox, Map.origin + t * vox, p)
    assert pm.cost == pytest.approx(want, rel=COST_RTOL)
    np.testing.assert_allclose(pm.waypoints, Map.origin + pm.indices * vox, atol=1e-12)


@pytest.mark.parametrize("mode", ["both", "up", "down"])
def test_astar_biased_metric_equals_scipy(mode):
    p = jaxguide.TACTICAL
    vox = np.full(3, 0.2)
    O, d2, rng = _random_map(3, 0.02, vox)
    danger = np.zeros(SHAPE, bool)
    danger[2:9, 2:7, :] = True
    s = np.array([5, 4, 1])
    t = np.array([5, 4, 5])
    d2 = np.where(np.isfinite(d2), d2, np.inf)
    d2[tuple(s)] = d2[tuple(t)] = 5.0  # keep both on the graph
    want = _scipy_cost(d2, vox, p, s, t, 26, danger, mode)
    path = astar(d2, s * vox, t * vox, p, voxel=vox, danger=danger, bias_mode=mode)
    assert path.cost == pytest.approx(want, rel=COST_RTOL)
    _check_path(path, d2, vox, p, s, t, 26, danger, mode)
    plain = astar(d2, s * vox, t * vox, p, voxel=vox)
    if mode == "down":  # climbing is not penalized: same cost as the plain metric
        assert path.cost == pytest.approx(plain.cost, rel=COST_RTOL)
    else:
        assert path.cost > plain.cost


# ----------------------------------------------------------------------------------------------
# errors and snapping


@pytest.fixture(scope="module")
def wall_map():
    """A 20 x 10 x 8 box (0.2 m) with a full wall at x = 10: the two halves are disconnected."""
    O = np.zeros((20, 10, 8), bool)
    O[10] = True
    O[3, 5, 4] = True
    return O, ndimage.distance_transform_edt(~O, sampling=0.2)


def test_errors_are_named(wall_map):
    O, d2 = wall_map
    p = jaxguide.TACTICAL
    a, b = np.array([0.4, 0.4, 0.8]), np.array([3.4, 1.0, 0.8])
    with pytest.raises(OutsideMapError, match="start .* outside the map"):
        astar(d2, (-1.0, 1.0, 0.8), a, p)
    with pytest.raises(OutsideMapError, match="goal .* outside the map"):
        astar(d2, a, (0.4, 1.0, 1.7), p)
    with pytest.raises(StartInObstacleError, match="start"):
        astar(d2, (0.6, 1.0, 0.8), a, p)
    with pytest.raises(GoalInObstacleError, match="goal"):
        astar(d2, a, (2.0, 1.0, 0.8), p)
    with pytest.raises(GoalOffGraphError, match="clearance"):
        astar(d2, a, (0.8, 1.0, 0.8), p)
    with pytest.raises(UnreachableGoalError) as e:
        astar(d2, a, b, p)
    assert has(e.value.status, Status.UNREACHABLE)
    for cls in (LPAStar, DStarLite):
        with pytest.raises(StartInObstacleError):
            cls(d2, (0.6, 1.0, 0.8), a, p)
        with pytest.raises(UnreachableGoalError):
            cls(d2, a, b, p).plan()
    assert issubclass(PlanningError, ValueError)
    with pytest.raises(ValueError, match="connectivity"):
        astar(d2, a, a, p, connectivity=8)
    with pytest.raises(jaxguide.ParameterError, match="mu8"):
        astar(d2, a, a, p.replace(mu8=1.0))


def test_start_within_clearance_snaps(wall_map):
    O, d2 = wall_map
    p = jaxguide.TACTICAL
    start = np.array([3, 5, 5])  # 0.2 m above the single obstacle voxel: free, off the graph
    goal = np.array([3, 1, 4])
    assert 0 < d2[tuple(start)] <= jaxguide.clearance(p)
    path = astar(d2, start * 0.2, goal * 0.2, p)
    assert has(path.status, Status.START_SNAPPED) and has(path.status, Status.SOLVED)
    first = path.indices[0]
    assert d2[tuple(first)] > jaxguide.clearance(p)
    # the nearest graph voxel (free space and straight line agree here: no wall in between)
    mem = np.argwhere(d2 > jaxguide.clearance(p))
    dmin = np.linalg.norm((mem - start) * 0.2, axis=1).min()
    assert np.linalg.norm((first - start) * 0.2) == pytest.approx(dmin, abs=1e-12)
    for cls in (LPAStar, DStarLite):
        q = cls(d2, start * 0.2, goal * 0.2, p).plan()
        assert has(q.status, Status.START_SNAPPED) and q.cost == pytest.approx(path.cost, rel=COST_RTOL)


def test_start_equals_goal_single_waypoint(wall_map):
    _, d2 = wall_map
    a = np.array([0.4, 0.4, 0.8])
    for path in (astar(d2, a, a, jaxguide.TACTICAL), LPAStar(d2, a, a, jaxguide.TACTICAL).plan(),
                 DStarLite(d2, a, a, jaxguide.TACTICAL).plan()):
        assert len(path) == 1 and path.cost == 0.0


# ----------------------------------------------------------------------------------------------
# incremental planners: repairs equal a fresh A*


def _fresh_cost(O, vox, s, t, p, conn):
    d2 = ndimage.distance_transform_edt(~O, sampling=vox) if O.any() else np.full(O.shape, np.inf)
    try:
        return astar(d2, s * vox, t * vox, p, voxel=vox, connectivity=conn).cost, d2
    except PlanningError:
        return np.inf, d2


# derandomize: a random CI run must not flip on a rare counterexample (issue 5's is pinned below)
@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.too_slow], derandomize=True)
@given(
    seed=st.integers(0, 10_000),
    preset=st.sampled_from(sorted(PRESETS)),
    conn=st.sampled_from([6, 18, 26]),
    dstar=st.booleans(),
)
def test_incremental_repairs_equal_fresh_astar(seed, preset, conn, dstar):
    _incremental_case(seed, preset, conn, dstar)


def test_incremental_repair_counterexample_seed38():
    """Regression (issue 5): the start snaps twice; the second snap must start from the UAV's voxel.

    Snapping from the previously snapped start walked the start away from the UAV into a
    component that still reached the goal (cost 0.89) while a fresh A* found it unreachable.
    """
    _incremental_case(38, "reckless", 18, False)


def test_incremental_start_resnaps_from_uav_voxel():
    """A snapped start follows the map: when the UAV's voxel regains its clearance the start returns there."""
    p = jaxguide.TACTICAL
    vox = np.full(3, 0.2)
    s, t = np.array([3, 4, 3]), np.array([10, 4, 3])
    O = np.zeros(SHAPE, bool)
    O[5, 4, 3] = True  # 0.4 m from the start (< clearance), 1.0 m from the goal
    d2 = ndimage.distance_transform_edt(~O, sampling=vox)
    for cls in (LPAStar, DStarLite):
        planner = cls(d2, s * vox, t * vox, p, voxel=vox)
        first = planner.plan()
        assert has(first.status, Status.START_SNAPPED) and not np.array_equal(first.indices[0], s)
        path = planner.update(np.zeros(SHAPE, bool))
        assert not has(path.status, Status.START_SNAPPED)
        _check_path(path, np.full(SHAPE, np.inf), vox, p, s, t, 26)
        assert path.cost == pytest.approx(_fresh_cost(np.zeros(SHAPE, bool), vox, s, t, p, 26)[0], rel=COST_RTOL)


def _incremental_case(seed, preset, conn, dstar):
    """k random obstacle insertions and explorations (occupied voxels becoming O), and D* Lite moves."""
    p = PRESETS[preset]
    vox = np.array([0.2, 0.25, 0.2])
    rng = np.random.default_rng(seed)
    occupied = rng.random(SHAPE) < 0.06
    explored = rng.random(SHAPE) < 0.4
    O = occupied & explored
    _, d2 = _fresh_cost(O, vox, np.zeros(3, int), np.zeros(3, int), p, conn)
    st_ = _pick(rng, d2, jaxguide.clearance(p))
    if st_ is None:
        return
    s, t = st_
    cls = DStarLite if dstar else LPAStar
    planner = cls(d2, s * vox, t * vox, p, voxel=vox, connectivity=conn)
    try:
        got = planner.plan().cost
    except UnreachableGoalError:
        got = np.inf
    assert got == pytest.approx(_fresh_cost(O, vox, s, t, p, conn)[0], rel=COST_RTOL)
    for k in range(4):
        if k % 2 == 0:  # insert a few obstacle voxels (never on start or goal)
            add = rng.integers(0, SHAPE, size=(3, 3))
            add = add[~(np.all(add == s, 1) | np.all(add == t, 1))]
            O = O.copy()
            O[tuple(add.T)] = True
            call, arg = planner.add_obstacles, add
        else:  # explore: a random block of the map becomes explored, its occupied voxels join O
            lo = rng.integers(0, np.array(SHAPE) - 3)
            explored[lo[0]:lo[0] + 4, lo[1]:lo[1] + 4, lo[2]:lo[2] + 4] = True
            O = O | (occupied & explored)
            O[tuple(s)] = O[tuple(t)] = False
            O_now = O.copy()
            call, arg = planner.update, O_now
        try:
            path = call(arg)
            got = path.cost
        except PlanningError:
            got, path = np.inf, None
        want, d2n = _fresh_cost(O, vox, s, t, p, conn)
        assert got == pytest.approx(want, rel=COST_RTOL) or (np.isinf(got) and np.isinf(want))
        if path is not None and not has(path.status, Status.START_SNAPPED):
            _check_path(path, d2n, vox, p, s, t, conn)
        if path is None:
            return
        if dstar and len(path) > 3:  # move the UAV two waypoints along its path
            s = path.indices[2]
            moved = planner.move_start(s * vox)
            assert moved.cost == pytest.approx(_fresh_cost(O, vox, s, t, p, conn)[0], rel=COST_RTOL)
    # the local distance field is exact: capped d2 equals scipy's EDT of the final O
    dloc = planner.d.reshape(planner.grid.pshape)[1:-1, 1:-1, 1:-1]
    _, d2n = _fresh_cost(O, vox, s, t, p, conn)
    np.testing.assert_allclose(dloc, np.where(d2n < planner.cap, d2n, np.inf), rtol=0, atol=1e-12)


def test_incremental_obstacle_removal_exact():
    p = jaxguide.TACTICAL
    vox = np.full(3, 0.2)
    O, d2, rng = _random_map(11, 0.05, vox)
    s, t = _pick(rng, d2, jaxguide.clearance(p))
    for cls in (LPAStar, DStarLite):
        planner = cls(d2, s * vox, t * vox, p, voxel=vox)
        planner.plan()
        O2 = O.copy()
        rem = np.argwhere(O2)[:5]
        O2[tuple(rem.T)] = False
        got = planner.update(O2).cost
        assert got == pytest.approx(_fresh_cost(O2, vox, s, t, p, 26)[0], rel=COST_RTOL)
        d2n = ndimage.distance_transform_edt(~O2, sampling=vox)
        dloc = planner.d.reshape(planner.grid.pshape)[1:-1, 1:-1, 1:-1]
        np.testing.assert_allclose(dloc, np.where(d2n < planner.cap, d2n, np.inf), rtol=0, atol=1e-12)


def test_repair_is_local():
    """LPA* repairs a change near the goal, D* Lite one near the start, with a fraction of a restart."""
    p = jaxguide.TACTICAL
    vox = np.full(3, 0.2)
    shape = (40, 16, 10)
    rng = np.random.default_rng(0)
    O = rng.random(shape) < 0.003
    O[:, :, 0] = True  # floor
    s, t = np.array([3, 8, 5]), np.array([36, 8, 5])
    for c in (s, t):
        O[max(c[0] - 3, 0):c[0] + 4, c[1] - 3:c[1] + 4, c[2] - 3:c[2] + 4] = False
    d2 = ndimage.distance_transform_edt(~O, sampling=vox)
    lpa = LPAStar(d2, s * vox, t * vox, p, voxel=vox)
    ds = DStarLite(d2, s * vox, t * vox, p, voxel=vox)
    first = lpa.plan()
    ds.plan()
    near_goal = first.indices[int(0.9 * (len(first) - 1))]
    near_start = first.indices[int(0.1 * (len(first) - 1))]
    for planner, v in ((lpa, near_goal), (ds, near_start)):
        O2 = O.copy()
        O2[tuple(v)] = True
        d2n = ndimage.distance_transform_edt(~O2, sampling=vox)
        fresh = type(planner)(d2n, s * vox, t * vox, p, voxel=vox).plan()
        rep = planner.add_obstacles([v])
        assert rep.cost == pytest.approx(fresh.cost, rel=COST_RTOL)
        assert rep.expanded < fresh.expanded / 3


# ----------------------------------------------------------------------------------------------
# issue 13, item 1: repairs on shelving aisles, where the optimal path runs at the kappa minimum


def _aisle_fresh(O, vox, s, t, p):
    """Fresh A* on the new map: (cost, error class or None, path or None)."""
    try:
        path = astar(maps.edt(O, vox), s * vox, t * vox, p, voxel=vox, connectivity=26)
    except PlanningError as e:
        return np.inf, type(e), None
    return path.cost, None, path


def aisle_sequence(seed, preset, dstar, ops, reference=False, zero_mu8=False):
    """Apply the changes ``ops`` to an LPA* / D* Lite planner on a random aisle map.

    ``ops``: "add" (add_obstacles near the path), "update" (a new O mask: additions near the path
    and removals), "move_add" (D* Lite: move_start along the path, then add_obstacles ahead; LPA*,
    whose start is fixed: add_obstacles twice).  After every change the repaired cost must equal a
    fresh A*'s (and, with ``reference``, scipy's Dijkstra on the reference graph) to COST_RTOL, an
    error must be the fresh search's, and the path must pass :func:`_check_path`.  ``zero_mu8``:
    the preset with mu8 = 0 (zero-cost edges along the kappa-minimum rows).

    Returns:
        (cases, failures): the number of comparisons and a list of (op, got, want) that failed.
    """
    p = PRESETS[preset].replace(mu8=0.0) if zero_mu8 else PRESETS[preset]
    rng = np.random.default_rng(seed)
    amap = maps.random_aisle_map(rng, preset)
    vox = amap.voxel
    O = amap.O.copy()
    s, t = amap.start.copy(), amap.goal.copy()
    cls = DStarLite if dstar else LPAStar
    planner = cls(maps.edt(O, vox), s * vox, t * vox, p, voxel=vox, connectivity=26)
    cases, bad = 0, []

    def compare(op, call, *args):
        nonlocal cases
        cases += 1
        want, err, _ = _aisle_fresh(O, vox, s, t, p)
        try:
            path = call(*args)
        except PlanningError as e:
            if type(e) is not err:
                bad.append((op, type(e).__name__, want if err is None else err.__name__))
            return None
        if err is not None or not path.cost == pytest.approx(want, rel=COST_RTOL):
            bad.append((op, path.cost, want if err is None else err.__name__))
            return None
        if reference:
            ref_cost = _scipy_cost(maps.edt(O, vox), vox, p, path.indices[0], t, 26)
            if not path.cost == pytest.approx(ref_cost, rel=COST_RTOL):
                bad.append((op + "/dijkstra", path.cost, ref_cost))
        if not has(path.status, Status.START_SNAPPED):
            _check_path(path, maps.edt(O, vox), vox, p, s, t, 26)
        return path

    path = compare("plan", planner.plan)
    for op in ops:
        if path is None:
            break
        if op == "move_add" and dstar and len(path) > 3:
            s = path.indices[int(rng.integers(1, len(path) - 2))].copy()
            path = compare("move_start", planner.move_start, s * vox)
            if path is None:
                break
        if op in ("add", "move_add"):
            add = maps.change_near_path(rng, amap, O, path.indices, s, t, p)
            O[tuple(add.T)] = True
            path = compare(op, planner.add_obstacles, add)
            if op == "move_add" and not dstar and path is not None:
                add = maps.change_near_path(rng, amap, O, path.indices, s, t, p)
                O[tuple(add.T)] = True
                path = compare(op, planner.add_obstacles, add)
        elif op == "update":
            O_new = O.copy()
            add = maps.change_near_path(rng, amap, O, path.indices, s, t, p)
            O_new[tuple(add.T)] = True
            occ = np.argwhere(O)
            if len(occ) and rng.random() < 0.5:  # remove a few O voxels too (a shelf gap)
                rem = occ[rng.choice(len(occ), min(len(occ), int(rng.integers(1, 6))), replace=False)]
                O_new[tuple(rem.T)] = False
            O_new[tuple(s)] = O_new[tuple(t)] = False
            O = O_new
            path = compare(op, planner.update, O_new.copy())
    return cases, bad


_ZERO = st.integers(0, 7).map(lambda i: i == 0)  # mu8 = 0 in one case in eight
_OPS = st.lists(st.sampled_from(["add", "update", "move_add"]), min_size=1, max_size=4)


@settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2**31 - 1), preset=st.sampled_from(sorted(PRESETS)), dstar=st.booleans(), ops=_OPS,
       zero=_ZERO)
def test_aisle_repairs_equal_fresh_astar(seed, preset, dstar, ops, zero):
    """Issue 13, item 1: after every change a repair equals a fresh A* and scipy's Dijkstra (1e-12).

    Before the fix (exact k1 comparison in the stop tests) 201 of 5,551 comparisons on 2,000
    such sequences returned the stale pre-change cost (or a path where the goal had become
    unreachable), both presets, every kind of change.  One case in eight sets mu8 = 0.
    """
    cases, bad = aisle_sequence(seed, preset, dstar, ops, reference=True, zero_mu8=zero)
    assert cases >= 2 and not bad, bad


@pytest.mark.slow
@settings(max_examples=2000, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2**31 - 1), preset=st.sampled_from(sorted(PRESETS)), dstar=st.booleans(), ops=_OPS,
       zero=_ZERO)
def test_aisle_repairs_equal_fresh_astar_slow(seed, preset, dstar, ops, zero):
    cases, bad = aisle_sequence(seed, preset, dstar, ops, reference=True, zero_mu8=zero)
    assert cases >= 2 and not bad, bad


# (seed, preset, D* Lite, change): sequences that returned a stale cost before the fix
_STALE_REPAIRS = [
    (1, "reckless", False, "add"), (1, "reckless", False, "update"), (1, "reckless", False, "move_add"),
    (1, "reckless", True, "add"), (1, "reckless", True, "update"), (12, "reckless", True, "move_add"),
    (25, "tactical", False, "add"), (25, "tactical", False, "update"), (25, "tactical", False, "move_add"),
    (28, "tactical", True, "add"), (28, "tactical", True, "update"), (28, "tactical", True, "move_add"),
]


@pytest.mark.parametrize("seed, preset, dstar, op", _STALE_REPAIRS)
def test_aisle_stale_repair_regression(seed, preset, dstar, op):
    """Regression (issue 13, item 1): k1 ties one ulp apart stopped the repair with the old cost."""
    cases, bad = aisle_sequence(seed, preset, dstar, [op], reference=True)
    assert cases >= 2 and not bad, bad


@pytest.mark.parametrize("cls", [LPAStar, DStarLite])
def test_aisle_single_obstacle_on_kappa_minimum_row(cls):
    """Regression (issue 13, item 1): one voxel on a path along a shelf at a* = 1.0 m (reckless).

    Before the fix both planners kept the straight path's cost 3.15 (the row is blocked) instead
    of the detour's 3.928.
    """
    p = jaxguide.RECKLESS
    amap = maps.aisle_map("reckless", length=24, n_shelves=2, gap_extra=1, nz=5)
    vox, s, t = amap.voxel, amap.start, amap.goal
    assert amap.d2[tuple(s)] == pytest.approx(1.0, abs=1e-12) == amap.d2[tuple(t)]
    planner = cls(amap.d2, s * vox, t * vox, p, voxel=vox)
    first = planner.plan()
    assert first.cost == pytest.approx(float(p.guidance.mu8) * np.linalg.norm((t - s) * vox), rel=COST_RTOL)
    O = amap.O.copy()
    v = first.indices[12]
    O[tuple(v)] = True
    rep = planner.add_obstacles([v])
    want, _, _ = _aisle_fresh(O, vox, s, t, p)
    assert rep.cost == pytest.approx(want, rel=COST_RTOL) and rep.cost > first.cost * 1.2
    _check_path(rep, maps.edt(O, vox), vox, p, s, t, 26)


# ----------------------------------------------------------------------------------------------
# issue 13, item 2: extraction is verified (ends at its end, g-consistent steps, no repeats)


def _solved_lpa(params=jaxguide.RECKLESS, **kw):
    amap = maps.aisle_map("reckless", length=20, n_shelves=1, nz=5, **kw)
    vox = amap.voxel
    return amap, LPAStar(amap.d2, amap.start * vox, amap.goal * vox, params, voxel=vox)


@pytest.mark.parametrize("cls", [LPAStar, DStarLite])
def test_extraction_rejects_perturbed_g(cls):
    """Regression (issue 13, item 2): a g off by 0.1 m on the path breaks the g(p) + c = g(v) chain.

    The old extraction followed argmin g(p) + c(p, v) without checking it and returned SOLVED.
    """
    amap = maps.aisle_map("tactical", length=20, n_shelves=2, nz=5)
    vox = amap.voxel
    planner = cls(amap.d2, amap.start * vox, amap.goal * vox, jaxguide.TACTICAL, voxel=vox)
    path = planner.plan()
    mid = planner.grid.lin(path.indices[len(path) // 2])
    for delta in (0.1, -0.1):
        bad = planner.copy()
        bad.g[mid] += delta
        with pytest.raises(PathExtractionError, match="path extraction broke") as e:
            bad.path()
        assert has(e.value.status, Status.PATH_BROKEN) and not ok(e.value.status)
        assert isinstance(e.value, PlanningError)
    assert planner.path().cost == path.cost  # the untouched planner still extracts


def test_extraction_rejects_a_cycle():
    """Regression (issue 13, item 2): a zero-cost plateau cut off from the start cannot be left.

    With mu8 = 0 the kappa-minimum row costs nothing, so every node on it has g = 0 (the start's).
    Raising g(start) leaves the row a plateau whose nodes are each other's only consistent
    predecessors: the old extraction cycled over two of them up to its node-count cap (thousands
    of "waypoints") and returned SOLVED.
    """
    p = jaxguide.RECKLESS.replace(mu8=0.0)
    amap, planner = _solved_lpa(p)
    assert planner.plan().cost == 0.0
    planner.g[planner.start] = 1.0
    with pytest.raises(PathExtractionError) as e:
        planner.path()
    assert not ok(e.value.status)


@pytest.mark.parametrize("preset", sorted(PRESETS))
@pytest.mark.parametrize("cls", [LPAStar, DStarLite])
def test_extraction_zero_cost_edges_mu8_zero(preset, cls):
    """mu8 = 0: kappa = 0 at a*, whole planes of zero-cost edges, and the paths are still valid.

    The start lies 3 voxels off the kappa-minimum row, so the path has a positive part and a free
    one.  Before the fix the extraction cycled between two zero-cost nodes (thousands of
    waypoints over 2-3 voxels, SOLVED).
    """
    p = PRESETS[preset].replace(mu8=0.0)
    amap = maps.aisle_map(preset, length=22, n_shelves=2, gap_extra=2, nz=5)
    vox = amap.voxel
    s, t = amap.start.copy(), amap.goal
    s[1] += 3
    d2 = amap.d2
    planner = cls(d2, s * vox, t * vox, p, voxel=vox)
    path = planner.plan()
    want = _scipy_cost(d2, vox, p, s, t, 26)
    assert 0 < want and path.cost == pytest.approx(want, rel=COST_RTOL)
    assert path.cost == pytest.approx(astar(d2, s * vox, t * vox, p, voxel=vox).cost, rel=COST_RTOL)
    _check_path(path, d2, vox, p, s, t, 26)
    assert len(path) <= 2 * np.abs(t - s).max()
    # and after a repair that blocks the row
    O = amap.O.copy()
    v = path.indices[len(path) // 2]
    O[tuple(v)] = True
    rep = planner.add_obstacles([v])
    assert rep.cost == pytest.approx(_aisle_fresh(O, vox, s, t, p)[0], rel=COST_RTOL)
    _check_path(rep, maps.edt(O, vox), vox, p, s, t, 26)


@pytest.mark.parametrize("cls", [LPAStar, DStarLite])
def test_repair_after_start_in_obstacle_keeps_the_change(cls):
    """Regression: a change made with the start in O (StartInObstacleError) is not lost afterwards.

    LPA* used to check the start before queueing the changed nodes: the error dropped them, so
    once the start was freed again the repair kept the path through the new obstacle.
    """
    p = jaxguide.TACTICAL
    amap = maps.aisle_map("tactical", length=24, n_shelves=1, nz=5)
    vox, s, t = amap.voxel, amap.start, amap.goal
    planner = cls(amap.d2, s * vox, t * vox, p, voxel=vox)
    first = planner.plan()
    block = first.indices[len(first) // 2]
    with pytest.raises(StartInObstacleError):
        planner.add_obstacles([s, block])
    O = amap.O.copy()
    O[tuple(block)] = True
    rep = planner.update(O)  # frees the start voxel again, keeps the block
    want, _, _ = _aisle_fresh(O, vox, s, t, p)
    assert rep.cost == pytest.approx(want, rel=COST_RTOL) and rep.cost > first.cost
    _check_path(rep, maps.edt(O, vox), vox, p, s, t, 26)


# ----------------------------------------------------------------------------------------------
# the replanning front door (issue 20): repair or fresh A*, the optimal cost either way


@pytest.mark.parametrize("preset", ["tactical", "reckless"])
@pytest.mark.parametrize("force", [None, "repair", "fresh", "alternate"])
def test_replanner_costs_equal_fresh_astar(preset, force):
    """Aisle maps (keys tie at the kappa minimum) and changes on / beside the path or across the aisle;
    the front door's choice forced each way, alternating (a pending D* Lite queue completed by a later
    repair) or left to the cost model; moves of the start in between."""
    from jaxguide.planning import CostModel, Replanner

    rng = np.random.default_rng(11 if preset == "tactical" else 12)
    p = maps.PRESETS[preset]
    for _ in range(3):
        amap = maps.random_aisle_map(rng, preset)
        O = amap.O.copy()
        world = jaxguide.World.from_map(jaxguide.make_map(O, True, voxel=amap.voxel), p)
        s, t = amap.world(amap.start), amap.world(amap.goal)
        model = CostModel()
        rp = Replanner(world, s, t, p, model=model, throw=False)
        first = rp.plan()
        want = astar(world, s, t, p, throw=False)
        assert first.cost == pytest.approx(want.cost, rel=1e-12) or (np.isinf(first.cost) and np.isinf(want.cost))
        path_idx = first.indices if len(first) else np.array([amap.start])
        start_idx = np.asarray(amap.start)
        for step in range(5):
            if force is not None:
                model.force = force if force != "alternate" else ("fresh", "repair")[step % 2]
            if step == 2 and len(path_idx) > 2:  # the UAV moves along its path
                start_idx = np.asarray(path_idx[1])
                got = rp.move_start(amap.world(start_idx))
            else:
                add = maps.change_near_path(rng, amap, O, path_idx, start_idx, amap.goal, p)
                O[tuple(add.T)] = True
                got = rp.add_obstacles(add)
            wnow = rp.world
            want = astar(wnow, amap.world(start_idx), t, p, throw=False)
            assert ok(got.status) == ok(want.status)
            if ok(want.status):
                assert got.cost == pytest.approx(want.cost, rel=1e-12)
                path_idx = got.indices
            entry = rp.log[-1]
            if force is not None and force != "alternate":
                assert entry["choice"] == force
            assert entry["choice"] in ("repair", "fresh") and entry["ms"] >= 0.0
    assert rp.log[0]["choice"] == "initial"


def test_replanner_chooses_by_predicted_work():
    from jaxguide.planning.replan import CostModel, bucket_of

    m = CostModel(clock="ms")  # the probe / median logic on measured ms (the work clock: test_replan.py)
    assert m.predict("0-25%") == (None, None)
    m.observe("repair", 100, 10.0, "0-25%")
    m.observe("fresh", 50, 2.0)
    assert m.predict("0-25%") == (10.0, 2.0)
    assert m.predict("50-75%")[0] is None  # another bucket: nothing known (the next such change is a probe)
    m.observe("repair", 10, 4.0, "0-25%")
    assert m.predict("0-25%")[0] == pytest.approx(7.0) and m.repair_expanded["0-25%"] == pytest.approx(55.0)
    m.force = "fresh"
    assert m.predict("0-25%") == (1.0, 0.0) and m.choose("0-25%")[:2] == ("fresh", False)
    m.force = None
    # one outlier (a search that lost the core) does not flip the choice: medians of the latest window
    for ms in (2.1, 1.9, 30.0):
        m.observe("fresh", 50, ms)
    assert m.fresh_ms == pytest.approx(2.05) and m.choose("0-25%")[0] == "fresh"
    for _ in range(20):
        m.observe("fresh", 50, 2.0)
    assert len(m.fresh_hist) == m.window and m.fresh_ms == 2.0
    # probes: a new bucket is repaired; after probe_every fresh in a row a repair, after probe_every repairs
    # in a row a fresh search unless repairs are predicted at most half as costly
    assert m.choose("50-75%")[:2] == ("repair", True)
    for _ in range(m.probe_every):
        m.count("fresh")
    assert m.choose("0-25%")[:2] == ("repair", True)
    m.count("repair")
    assert m.fresh_streak == 0 and m.choose("0-25%")[:2] == ("fresh", False)
    m.observe("repair", 10, 1.5, "25-50%")  # repairs here cost 0.75 fresh: chosen, re-checked every 16
    m.count("fresh")
    for _ in range(m.probe_every):
        assert m.choose("25-50%")[:2] == ("repair", False)
        m.count("repair")
    assert m.choose("25-50%")[:2] == ("fresh", True)
    m.observe("repair", 10, 0.5, "75-100%")  # at most half a fresh search: no fresh probe
    assert m.choose("75-100%")[:2] == ("repair", False)
    hit = np.zeros(10, bool)
    assert bucket_of(hit) == "off_path" and bucket_of(None) == "unknown"
    hit[0] = True
    assert bucket_of(hit) == "0-25%"
    hit[[1, 5]] = True
    assert bucket_of(hit) == "50-75%"  # the hit nearest the goal decides
    hit[9] = True
    assert bucket_of(hit) == "75-100%"


@pytest.mark.parametrize("force", ["repair", "fresh"])
def test_replanner_update_with_start_and_set_danger(force):
    """update(world, start) replans once for a new map and a moved UAV; set_danger reaches both ways."""
    from jaxguide.planning import CostModel, Replanner

    rng = np.random.default_rng(21)
    p = maps.PRESETS["tactical"]
    amap = maps.random_aisle_map(rng, "tactical")
    O = amap.O.copy()
    world = jaxguide.World.from_map(jaxguide.make_map(O, True, voxel=amap.voxel), p)
    s, t = amap.world(amap.start), amap.world(amap.goal)
    rp = Replanner(world, s, t, p, model=CostModel(force=force), throw=False)
    first = rp.plan()
    assert ok(first.status) and len(first) > 4
    add = maps.change_near_path(rng, amap, O, first.indices, np.asarray(amap.start), amap.goal, p)
    O[tuple(add.T)] = True
    w2 = jaxguide.World.from_map(jaxguide.make_map(O, True, voxel=amap.voxel), p)
    s2 = amap.world(np.asarray(first.indices[2]))
    got = rp.update(w2, start=s2)
    want = astar(w2, s2, t, p, throw=False)
    assert ok(got.status) == ok(want.status)
    assert got.cost == pytest.approx(want.cost, rel=1e-12)
    assert [e["choice"] for e in rp.log] == ["initial", force]  # one replan for the map and the move
    danger = np.zeros(O.shape, bool)
    mid = np.asarray(want.indices[len(want) // 2])
    danger[tuple(slice(max(c - 6, 0), c + 6) for c in mid)] = True
    want_d = astar(w2, s2, t, p, danger=danger, throw=False)
    assert want_d.cost > want.cost  # the danger set lies across the path
    assert rp.set_danger(danger).cost == pytest.approx(want_d.cost, rel=1e-12)
    rp.model.force = "fresh"  # a later fresh search keeps the danger set
    assert rp.move_start(s2).cost == pytest.approx(want_d.cost, rel=1e-12)
