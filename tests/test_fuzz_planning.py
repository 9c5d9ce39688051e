"""Fuzz of every planner entry point (issue 13): zero wrong results, zero NaN answers, zero unhandled exceptions.

Entry points: ``astar``, ``lpastar``, ``LPAStar`` / ``DStarLite`` (``plan``, ``add_obstacles``,
``update``, ``move_start``, ``set_danger``) and ``safety.plan_safe``.  Valid inputs are random and
adversarial maps (empty, full, single voxel, thin slabs, the aisle maps of ``planning_maps`` where
the keys tie, anisotropic voxels, mu8 = 0), endpoints on voxel boundaries, in O, within the
clearance, outside the map.  Every answer is checked against scipy's Dijkstra on the reference
graph of ``jaxguide.reference.planning_numpy`` (cost to 1e-12, and the error class a fresh search must
raise); every invalid input must raise a ValueError subclass (PlanningError, ParameterError) with a
message.  The default run stays well under 60 s; ``-m slow`` runs many more examples.
"""

import math
import re

import numpy as np
import planning_maps as maps  # registered by tests/conftest.py
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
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
    lpastar,
    plan_safe,
)
from jaxguide.reference import planning_numpy as ref
from jaxguide.status import Status, has, ok
from jaxguide.voxels import make_map

PRESETS = maps.PRESETS
RTOL = 1e-12
FAST = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
SLOW = settings(max_examples=1500, deadline=None, suppress_health_check=[HealthCheck.too_slow])


# ----------------------------------------------------------------------------------------------
# the oracle: scipy Dijkstra on the reference graph, and the error a fresh search must raise


def _params(preset, zero_mu8):
    p = PRESETS[preset]
    return p.replace(mu8=0.0) if zero_mu8 else p


def _ref_dist(d2, vox, p, s, conn, danger=None, mode="both"):
    g = p.guidance
    M = float(g.M) if mode == "both" else float(g.M1)
    mu = (float(g.mu6), float(g.mu7), float(g.mu8))
    A = ref.csgraph_matrix(d2, vox, jaxguide.clearance(p), *mu, conn, danger, M, mode, float(g.M1))
    return cs_dijkstra(A, indices=np.ravel_multi_index(tuple(s), d2.shape)).reshape(d2.shape)


def _index(x, vox, shape):
    """The voxel of world point x (origin 0, round half up) or None outside the map (independent)."""
    i = np.floor(np.asarray(x, float) / vox + 0.5).astype(int)
    return None if np.any(i < 0) or np.any(i >= np.asarray(shape)) else i


def expected(d2, vox, p, start, goal, conn, danger=None, mode="both"):
    """("ok", cost, snapped) or (error class, None, None) for a fresh search from start to goal (m)."""
    s, t = _index(start, vox, d2.shape), _index(goal, vox, d2.shape)
    if s is None or t is None:
        return OutsideMapError, None, None
    clear = jaxguide.clearance(p)
    if d2[tuple(s)] == 0:
        return StartInObstacleError, None, None
    if d2[tuple(t)] == 0:
        return GoalInObstacleError, None, None
    if not d2[tuple(t)] > clear:
        return GoalOffGraphError, None, None
    snapped = not d2[tuple(s)] > clear
    if snapped:
        return "snap", None, True  # the snap target is checked on the answer (see check_answer)
    cost = _ref_dist(d2, vox, p, s, conn, danger, mode)[tuple(t)]
    if not np.isfinite(cost):
        return UnreachableGoalError, None, None
    return "ok", float(cost), False


def snap_targets(d2, vox, p, s, conn):
    """The graph voxels nearest to s by free-space path length (all of them when tied), int[K, 3].

    Independent of the planner's numba snap: scipy Dijkstra over the free voxels (d2 > 0) with
    plain edge lengths (kappa = 1: its band is put out of reach).
    """
    A = ref.csgraph_matrix(d2, vox, 0.0, 1e300, 2e300, 0.5, conn)
    D = cs_dijkstra(A, indices=np.ravel_multi_index(tuple(s), d2.shape)).reshape(d2.shape)
    D = np.where(d2 > jaxguide.clearance(p), D, np.inf)
    if not np.isfinite(D.min()):
        return np.zeros((0, 3), int)
    return np.argwhere(D <= D.min() * (1 + 1e-12))


def check_path_valid(path, d2, vox, p, t, conn, danger=None, mode="both"):
    """A Path: finite, SOLVED and ok, steps between distinct graph neighbours, no repeats, cost (3.3)."""
    idx = path.indices
    assert ok(path.status) and has(path.status, Status.SOLVED)
    assert np.all(np.isfinite(path.waypoints)) and math.isfinite(path.cost) and path.cost >= 0
    assert np.array_equal(idx[-1], t)
    assert np.all(d2[tuple(idx.T)] > jaxguide.clearance(p))
    steps = np.diff(idx, axis=0)
    assert np.all(np.abs(steps).max(axis=1) == 1) if len(idx) > 1 else True
    assert np.all((steps**2).sum(1) <= {6: 1, 18: 2, 26: 3}[conn])
    assert len(np.unique(idx, axis=0)) == len(idx)
    np.testing.assert_allclose(path.waypoints, idx * vox, rtol=0, atol=1e-9)
    g = p.guidance
    M = float(g.M) if mode == "both" else float(g.M1)
    direct = ref.path_cost(d2, vox, idx, float(g.mu6), float(g.mu7), float(g.mu8), danger, M, mode, float(g.M1))
    assert path.cost == pytest.approx(direct, rel=RTOL, abs=1e-15)


def check_answer(run, d2, vox, p, start, goal, conn, danger=None, mode="both"):
    """Run ``run()`` and check its Path or its error against the oracle; returns the Path or None."""
    want, cost, snapped = expected(d2, vox, p, start, goal, conn, danger, mode)
    try:
        path = run()
    except PlanningError as e:
        assert str(e)
        if want == "snap":  # no graph voxel reachable, or the nearest one (of those tied) is cut off
            assert isinstance(e, UnreachableGoalError), e
            targets = snap_targets(d2, vox, p, _index(start, vox, d2.shape), conn)
            t = _index(goal, vox, d2.shape)
            assert len(targets) == 0 or any(
                not np.isfinite(_ref_dist(d2, vox, p, x, conn, danger, mode)[tuple(t)]) for x in targets), e
            return None
        assert type(e) is want, (e, want)
        return None
    assert want in ("ok", "snap"), (path, want)
    t = _index(goal, vox, d2.shape)
    check_path_valid(path, d2, vox, p, t, conn, danger, mode)
    s0 = path.indices[0]
    if snapped:
        assert has(path.status, Status.START_SNAPPED)
        targets = snap_targets(d2, vox, p, _index(start, vox, d2.shape), conn)
        assert any(np.array_equal(s0, x) for x in targets), (s0, targets)  # the nearest graph voxel
        cost = _ref_dist(d2, vox, p, s0, conn, danger, mode)[tuple(t)]
    else:
        assert not has(path.status, Status.START_SNAPPED)
        assert np.array_equal(s0, _index(start, vox, d2.shape))
    assert path.cost == pytest.approx(cost, rel=RTOL, abs=1e-15), (path.cost, cost)
    return path


# ----------------------------------------------------------------------------------------------
# case generation


SHAPES = [(1, 1, 1), (1, 6, 1), (7, 1, 3), (8, 7, 5), (12, 9, 6), (5, 5, 5)]


def random_case(rng):
    """(O, vox, start m, goal m) with adversarial choices mixed in."""
    kind = rng.integers(0, 6)
    if kind == 0:  # an aisle map: keys tie along the kappa-minimum row
        amap = maps.random_aisle_map(rng, str(rng.choice(sorted(PRESETS))))
        O, vox = amap.O, amap.voxel
        s, t = amap.start.astype(float), amap.goal.astype(float)
    else:
        shape = SHAPES[int(rng.integers(0, len(SHAPES)))]
        vox = np.array([0.2, 0.25, 0.3]) if rng.random() < 0.3 else np.full(3, 0.2)
        if kind == 1:
            O = np.zeros(shape, bool)  # empty: every voxel on the graph, many tied optimal paths
        elif kind == 2:
            O = np.ones(shape, bool)  # full
        elif kind == 3:  # a slab with a hole
            O = np.zeros(shape, bool)
            O[shape[0] // 2] = True
            if rng.random() < 0.5:
                O[shape[0] // 2, rng.integers(0, shape[1]), rng.integers(0, shape[2])] = False
        else:
            O = rng.random(shape) < rng.choice([0.0, 0.02, 0.06, 0.2])
        s, t = (rng.integers(0, shape).astype(float) for _ in range(2))
    # endpoints: voxel centres, the round-half-up boundary, a jitter, outside the map, equal
    for x in (s, t):
        r = rng.random()
        if r < 0.1:
            x += 0.5 - 1e-12 * rng.random()  # just below the boundary: stays in the voxel
        elif r < 0.15:
            x += 0.5  # on the boundary: rounds half up into the next voxel (or off the map)
        elif r < 0.25:
            x += rng.uniform(-0.49, 0.49, 3)
        elif r < 0.3:
            x[int(rng.integers(0, 3))] = rng.choice([-1.0, O.shape[0] + 0.5, 1e9])
    if rng.random() < 0.1:
        t = s.copy()
    return O, vox, s * vox, t * vox


def _world(O, vox, explored=None):
    class Map:  # duck-typed VoxelMap (O = occupied & explored)
        occupied = O
        origin = np.zeros(3)
        voxel = vox

    Map.explored = np.ones(O.shape, bool) if explored is None else explored
    return Map


# ----------------------------------------------------------------------------------------------
# one-shot entry points


def _one_shot(seed):
    rng = np.random.default_rng(seed)
    O, vox, start, goal = random_case(rng)
    preset = str(rng.choice(sorted(PRESETS)))
    p = _params(preset, rng.random() < 0.15)
    conn = int(rng.choice([6, 18, 26]))
    d2 = maps.edt(O, vox)
    danger, mode = None, "both"
    if rng.random() < 0.3:
        danger = rng.random(O.shape) < 0.5
        mode = str(rng.choice(["both", "up", "down"]))
    world = d2 if rng.random() < 0.5 else _world(O, vox)
    kw = dict(voxel=vox, connectivity=conn, danger=danger, bias_mode=mode)
    runs = [
        lambda: astar(world, start, goal, p, **kw),
        lambda: lpastar(world, start, goal, p, **kw),
        lambda: LPAStar(world, start, goal, p, **kw).plan(),
        lambda: DStarLite(world, start, goal, p, **kw).plan(),
    ]
    for run in runs:
        check_answer(run, d2, vox, p, start, goal, conn, danger, mode)


@FAST
@given(seed=st.integers(0, 2**31 - 1))
def test_fuzz_one_shot_planners(seed):
    _one_shot(seed)


@pytest.mark.slow
@SLOW
@given(seed=st.integers(0, 2**31 - 1))
def test_fuzz_one_shot_planners_slow(seed):
    _one_shot(seed)


# ----------------------------------------------------------------------------------------------
# incremental methods, valid and invalid calls interleaved


INVALID_IDX = [
    np.array([[-1, 0, 0]]), np.array([[0, 0, 10**6]]), np.array([[0.5, 1, 1]]), np.array([[np.nan, 0, 0]]),
    np.array([1, 2]), np.zeros((2, 4)), "x",
]


def _bad_mask(shape, rng):
    return [np.zeros(shape[:2], bool), np.zeros(tuple(s + 1 for s in shape), bool), np.zeros((), bool)][
        int(rng.integers(0, 3))]


def _bad_point(rng):
    return [(np.nan, 0.0, 0.0), (0.0, 0.0), (np.inf, 1.0, 1.0), "start", (-50.0, 0.0, 0.0)][int(rng.integers(0, 5))]


def _incremental(seed):
    rng = np.random.default_rng(seed)
    O, vox, start, goal = random_case(rng)
    preset = str(rng.choice(sorted(PRESETS)))
    p = _params(preset, rng.random() < 0.15)
    conn = int(rng.choice([6, 18, 26]))
    O = O.copy()
    d2 = maps.edt(O, vox)
    danger = None
    cls = DStarLite if rng.random() < 0.5 else LPAStar
    made = {}

    def first():  # the constructor raises the endpoint errors, plan() the rest
        made["planner"] = cls(d2, start, goal, p, voxel=vox, connectivity=conn)
        return made["planner"].plan()

    path = check_answer(first, d2, vox, p, start, goal, conn)
    if "planner" not in made:
        return
    planner = made["planner"]
    for _ in range(5):
        r = rng.random()
        if r < 0.15:  # an invalid call: a named ValueError, the planner's state untouched
            which = int(rng.integers(0, 4))
            with pytest.raises(ValueError) as e:
                if which == 0:
                    planner.add_obstacles(INVALID_IDX[int(rng.integers(0, len(INVALID_IDX)))])
                elif which == 1:
                    planner.update(_bad_mask(O.shape, rng))
                elif which == 2:
                    planner.set_danger(_bad_mask(O.shape, rng))
                else:
                    if cls is LPAStar:
                        raise ValueError("LPAStar has no move_start")
                    planner.move_start(_bad_point(rng))
            assert str(e.value)
            continue
        if r < 0.45:
            n = int(rng.integers(0, 6))
            add = rng.integers(0, O.shape, size=(n, 3))
            if path is not None and len(path) > 2 and rng.random() < 0.7:
                add = np.concatenate([add, path.indices[1:-1][rng.integers(0, len(path) - 2, size=2)]])
            O[tuple(add.T)] = True
            call = lambda a=add: planner.add_obstacles(a)  # noqa: E731
        elif r < 0.7:
            O = O.copy()
            O ^= rng.random(O.shape) < 0.03
            call = lambda m=O.copy(): planner.update(m)  # noqa: E731
        elif r < 0.85:
            danger = None if rng.random() < 0.3 else rng.random(O.shape) < 0.4
            call = lambda m=danger: planner.set_danger(m)  # noqa: E731
        else:
            if cls is LPAStar:
                continue
            new = rng.integers(0, O.shape).astype(float) * vox
            call = lambda x=new: planner.move_start(x)  # noqa: E731
            if expected(maps.edt(O, vox), vox, p, new, goal, conn, danger)[0] in (StartInObstacleError,):
                with pytest.raises(StartInObstacleError):
                    call()
                continue
            start = new
        d2 = maps.edt(O, vox)
        # errors included: a start or goal that lost its place raises until a later change restores it
        path = check_answer(call, d2, vox, p, start, goal, conn, danger)


@FAST
@given(seed=st.integers(0, 2**31 - 1))
def test_fuzz_incremental_methods(seed):
    _incremental(seed)


@pytest.mark.slow
@SLOW
@given(seed=st.integers(0, 2**31 - 1))
def test_fuzz_incremental_methods_slow(seed):
    _incremental(seed)


# ----------------------------------------------------------------------------------------------
# Algorithm 3.3 as a planner entry: plan_safe with every planner


def _safe(seed):
    rng = np.random.default_rng(seed)
    shape = (8, 8, 12)
    vox = np.full(3, 0.2)
    occ = rng.random(shape) < 0.03
    explored = rng.random(shape) < rng.choice([0.3, 0.9, 1.0])
    O = occ & explored
    p = PRESETS[str(rng.choice(sorted(PRESETS)))]
    s = np.array([4, 4, int(rng.integers(0, 3))])
    t = np.array([4 + int(rng.integers(-1, 2)), 4, int(rng.integers(8, 12))])  # nearly overhead: the blind cone
    mode = str(rng.choice(["both", "up", "down"]))
    planner = [None, lpastar, lambda *a, **k: DStarLite(*a, **k).plan()][int(rng.integers(0, 3))]
    world = make_map(occ, explored, origin=(0.0, 0.0, 0.0), voxel=0.2)
    out = {}

    def run():
        out["path"], out["bias"] = plan_safe(world, s * vox, t * vox, p, planner=planner, mode=mode)
        return out["path"]

    bias = jaxguide.planning.assess(world, s * vox, t * vox, p, mode=mode)
    d2 = maps.edt(O, vox)
    check_answer(run, d2, vox, p, s * vox, t * vox, 26, bias.danger, mode)
    if "bias" in out:
        assert out["bias"].active == bias.active
        assert (out["bias"].danger is None) == (bias.danger is None)


@settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2**31 - 1))
def test_fuzz_plan_safe(seed):
    _safe(seed)


@pytest.mark.slow
@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2**31 - 1))
def test_fuzz_plan_safe_slow(seed):
    _safe(seed)


# ----------------------------------------------------------------------------------------------
# invalid inputs at the API boundary (handled today)


D2 = np.full((6, 5, 4), np.inf)
A, B = (0.2, 0.2, 0.2), (0.8, 0.6, 0.4)
P = jaxguide.TACTICAL
ENTRIES = {
    "astar": lambda *a, **k: astar(*a, **k),
    "lpastar": lambda *a, **k: lpastar(*a, **k),
    "LPAStar": lambda *a, **k: LPAStar(*a, **k).plan(),
    "DStarLite": lambda *a, **k: DStarLite(*a, **k).plan(),
}
INVALID_CALLS = {
    "start NaN": ((D2, (np.nan, 0.2, 0.2), B, P), {}),
    "start inf": ((D2, (np.inf, 0.2, 0.2), B, P), {}),
    "start 2 numbers": ((D2, (0.2, 0.2), B, P), {}),
    "start string": ((D2, "origin", B, P), {}),
    "goal None": ((D2, A, None, P), {}),
    "goal outside": ((D2, A, (0.2, 5.0, 0.2), P), {}),
    "d2 2-D": ((np.full((6, 5), np.inf), A, B, P), {}),
    "d2 empty": ((np.zeros((0, 5, 4)), A, B, P), {}),
    "d2 NaN": ((np.where(np.arange(120).reshape(6, 5, 4) == 7, np.nan, np.inf), A, B, P), {}),
    "d2 negative": ((np.full((6, 5, 4), -1.0), A, B, P), {}),
    "voxel 0": ((D2, A, B, P), {"voxel": 0.0}),
    "voxel negative": ((D2, A, B, P), {"voxel": (0.2, -0.2, 0.2)}),
    "voxel NaN": ((D2, A, B, P), {"voxel": np.nan}),
    "voxel 2 numbers": ((D2, A, B, P), {"voxel": (0.2, 0.2)}),
    "origin NaN": ((D2, A, B, P), {"origin": (0.0, np.nan, 0.0)}),
    "connectivity 8": ((D2, A, B, P), {"connectivity": 8}),
    "connectivity string": ((D2, A, B, P), {"connectivity": "six"}),
    "danger shape": ((D2, A, B, P), {"danger": np.zeros((6, 5), bool)}),
    "bias_mode": ((D2, A, B, P), {"bias_mode": "sideways"}),
    "params not Params": ((D2, A, B, {"mu8": 0.4}), {}),
    "mu8 = 1": ((D2, A, B, P.replace(mu8=1.0)), {}),
    "mu8 < 0": ((D2, A, B, P.replace(mu8=-0.1)), {}),
    "mu6 >= mu7": ((D2, A, B, P.replace(mu6=1.6, mu7=0.8)), {}),
    "mu7 inf": ((D2, A, B, P.replace(mu7=np.inf)), {}),
    "M < 1": ((D2, A, B, P.replace(M=0.5)), {}),
}


@pytest.mark.parametrize("entry", sorted(ENTRIES))
@pytest.mark.parametrize("case", sorted(INVALID_CALLS))
def test_invalid_inputs_raise_value_errors(entry, case):
    args, kw = INVALID_CALLS[case]
    with pytest.raises(ValueError) as e:
        ENTRIES[entry](*args, **kw)
    assert len(str(e.value)) > 10


def test_invalid_method_arguments_raise_value_errors():
    for cls in (LPAStar, DStarLite):
        planner = cls(D2, A, B, P)
        first = planner.plan()
        for idx in INVALID_IDX:
            with pytest.raises(ValueError, match="idx|obstacle voxel"):
                planner.add_obstacles(idx)
        for m in (np.zeros((6, 5), bool), np.zeros((7, 5, 4), bool), np.zeros((), bool), None):
            with pytest.raises(ValueError, match="O_new"):
                planner.update(m)
        for m in (np.zeros((6, 5), bool), np.zeros((7, 5, 4), bool), np.zeros((), bool)):
            with pytest.raises(ValueError, match="danger"):
                planner.set_danger(m)
        if cls is DStarLite:
            for x in ((np.nan, 0.0, 0.0), (0.0, 0.0), "start", (-50.0, 0.0, 0.0)):
                with pytest.raises(ValueError, match="new_start"):
                    planner.move_start(x)
        assert planner.plan().cost == first.cost  # nothing above changed the planner


# ----------------------------------------------------------------------------------------------
# invalid parameters that helper B's validator (issue 13, item 3) is to reject


B_PARAMS = {
    "radius -1": P.replace(radius=-1.0),
    "voxel -1": P.replace(voxel=-1.0),
    "extra_clearance NaN": P.replace(extra_clearance=float("nan")),
    "n_el 0": P.replace(n_el=0),
}


@pytest.mark.parametrize("case", sorted(B_PARAMS))
def test_invalid_parameters_raise_parameter_errors(case):
    for entry in ENTRIES.values():
        with pytest.raises(jaxguide.ParameterError, match=case.split()[0]):
            entry(D2, A, B, B_PARAMS[case])


@pytest.mark.parametrize("case", ["params.connectivity 8", "argument 26.5"])
def test_connectivity_error_names_the_bad_value(case):
    """A bad connectivity from the params must be named ("got None" today); 26.5 must not pass as 26."""
    p, conn, bad = (P.replace(connectivity=8), None, "8") if case.startswith("params") else (P, 26.5, "26.5")
    for entry in ENTRIES.values():
        with pytest.raises(ValueError, match=rf"connectivity.*(?<![\d.]){re.escape(bad)}(?![\d.])"):
            entry(D2, A, B, p, connectivity=conn)
