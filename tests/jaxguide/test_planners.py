"""Tactical planners: kappa (3.5), A*, LPA*, D* Lite against scipy's Dijkstra and a heapq reference."""

import math

import jax
import jax.numpy as jnp
import numpy as np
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
    PlanningError,
    StartInObstacleError,
    UnreachableGoalError,
    astar,
    biased_length,
    kappa,
    kappa_jax,
)
from jaxguide.planning import _reference as ref
from jaxguide.planning.graph import neighbour_offsets
from jaxguide.status import Status, has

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
