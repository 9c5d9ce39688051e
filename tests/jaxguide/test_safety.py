"""Algorithm 3.3 (blind cone, rays toward the goal, danger cylinder with (3.6)) and Fig. 3.12."""

import math
import warnings

import numpy as np
import pytest

import jaxguide
from jaxguide.planning import DStarLite, LPAStar, astar
from jaxguide.planning.safety import (
    SafetyMonitor,
    assess,
    danger_cylinder,
    in_blind_cone,
    origins_disc,
    plan_safe,
    theta_blind,
)
from jaxguide.voxels import make_map
from sims import scenarios

P = jaxguide.TACTICAL


def test_theta_blind_defaults():
    g, v = P.guidance, P.vehicle
    want = (math.pi - float(g.fov_v)) / 2 - float(v.theta_max)
    assert theta_blind(P) == pytest.approx(want, abs=1e-15)
    assert 0.3 < theta_blind(P) < 0.4  # fov_v = 70 deg, theta_max = 0.6 rad
    # SPEC: r_danger > R (the scenario's unexplored disc, 1 m), h_danger >= 2 m, M >= 100
    assert float(g.r_danger) > 1.0 and float(g.h_danger) >= 2.0 and float(g.M) >= 100


def test_blind_cone_test():
    r = np.array([1.0, 2.0, 1.0])
    tb = theta_blind(P)
    up = r + [0, 0, 3.2]
    assert in_blind_cone(r, up, P) and in_blind_cone(r, r - [0, 0, 2.0], P)  # above or below
    assert not in_blind_cone(r, r + [3.0, 0, 0.5], P)
    for ang, inside in ((tb - 1e-6, True), (tb + 1e-6, False)):
        g = r + 2.0 * np.array([math.sin(ang), 0.0, math.cos(ang)])
        assert in_blind_cone(r, g, P) is inside
    assert not in_blind_cone(r, r + [0, 0, float(P.guidance.cone_height) + 0.1], P)  # beyond the height
    wide = P.replace(fov_v=math.radians(170.0))
    with pytest.warns(RuntimeWarning, match="off"):
        assert not in_blind_cone(r, up, wide)


def test_origins_disc_and_cylinder():
    c = np.array([1.0, -1.0, 2.0])
    o = origins_disc(c, 1.5, 16)
    rad = np.linalg.norm(o[:, :2] - c[:2], axis=1)
    assert o.shape == (16, 3) and np.all(o[:, 2] == 2.0)
    assert rad[0] == 0.0 and rad.max() == pytest.approx(1.5) and np.all(rad <= 1.5 + 1e-12)
    ang = np.arctan2(o[1:, 1] - c[1], o[1:, 0] - c[0])
    assert np.ptp(np.cos(ang)) > 1.5  # spread around the centre
    shape, org, vox = (9, 8, 7), np.array([0.0, -2.0, 0.5]), np.array([0.2, 0.3, 0.25])
    m = danger_cylinder(shape, org, vox, c, 0.7, 0.6)
    ref = np.zeros(shape, bool)
    for idx in np.ndindex(shape):
        x = org + np.array(idx) * vox
        ref[idx] = np.hypot(x[0] - c[0], x[1] - c[1]) <= 0.7 + 1e-9 and abs(x[2] - c[2]) <= 0.6 + 1e-9
    assert np.array_equal(m, ref) and ref.any()


@pytest.fixture(scope="module")
def room():
    """A 4 x 4 x 4 m room (0.2 m) with a slab at z in [1.8, 2.0] m; a disc of it unexplored."""
    n = 20
    occ = np.zeros((n, n, n), bool)
    occ[0], occ[-1], occ[:, 0], occ[:, -1], occ[:, :, 0], occ[:, :, -1] = (True,) * 6
    occ[:, :, 9:11] = True
    X, Y = np.meshgrid(np.arange(n) * 0.2, np.arange(n) * 0.2, indexing="ij")
    exp = np.ones(occ.shape, bool)
    exp[:, :, 9:11] &= ~(((X - 2.0) ** 2 + (Y - 2.0) ** 2 <= 0.5**2)[:, :, None])
    return make_map(occ, exp, voxel=0.2), make_map(occ, True, voxel=0.2)


def test_assess_room(room):
    m_disc, m_all = room
    r, goal = np.array([2.0, 2.0, 1.0]), np.array([2.0, 2.0, 3.0])
    b = assess(m_disc, r, goal, P)
    assert b.active and b.in_cone and b.unexplored_hit
    assert np.array_equal(b.danger, danger_cylinder(m_disc.shape, m_disc.origin, m_disc.voxel, r, 1.5, 2.0))
    b_all = assess(m_all, r, goal, P)
    assert b_all.in_cone and not b_all.unexplored_hit and not b_all.active and b_all.danger is None
    side = assess(m_disc, r, np.array([3.4, 2.0, 1.2]), P)
    assert not side.in_cone and not side.active
    # rays start from the disc of radius r_danger: a UAV 1.2 m beside the unexplored disc sees it
    b_off = assess(m_disc, np.array([3.0, 2.0, 1.0]), np.array([3.0, 2.0, 3.0]), P)
    assert b_off.active
    # ... but not with a disc of origins too small to reach it (0.5 + 0.2 m away from its rim)
    small = P.replace(r_danger=0.3)
    assert not assess(m_disc, np.array([3.2, 2.0, 1.0]), np.array([3.2, 2.0, 3.0]), small).active


def test_assess_matches_dense_sampling(room):
    """unexplored_hit agrees with a dense-sampling reference of the rays (stop at O)."""
    m_disc, _ = room
    rng = np.random.default_rng(1)
    O = np.asarray(m_disc.occupied) & np.asarray(m_disc.explored)
    exp = np.asarray(m_disc.explored)
    for _ in range(8):
        r = np.array([rng.uniform(0.4, 3.6), rng.uniform(0.4, 3.6), rng.uniform(0.4, 1.6)])
        goal = r + [rng.uniform(-0.3, 0.3), rng.uniform(-0.3, 0.3), 2.0]
        if not in_blind_cone(r, goal, P):
            continue
        dist = np.linalg.norm(goal - r)
        u = (goal - r) / dist
        hit = False
        for o in origins_disc(r, 1.5, int(P.guidance.n_rays)):
            for t in np.arange(0.0, dist, 0.005):
                idx = np.floor((o + t * u) / 0.2 + 0.5).astype(int)
                if np.any(idx < 0) or np.any(idx >= 20):
                    break
                if not exp[tuple(idx)]:
                    hit = True
                if O[tuple(idx)]:
                    break
        assert assess(m_disc, r, goal, P).unexplored_hit == hit


def test_monitor_keeps_bias_until_goal_changes(room):
    m_disc, _ = room
    mon = SafetyMonitor(P)
    r, goal = np.array([2.0, 2.0, 1.0]), np.array([2.0, 2.0, 3.0])
    b1 = mon(m_disc, r, goal)
    assert b1.active
    b2 = mon(m_disc, np.array([3.2, 3.2, 1.0]), goal)  # moved off the axis: same goal keeps the bias
    assert b2 is b1
    b3 = mon(m_disc, r, np.array([3.4, 2.0, 1.2]))  # new goal: reassessed, not in the cone
    assert not b3.active


@pytest.mark.parametrize("mode, z0, z1", [("both", 1.0, 0.7), ("up", 0.7, 1.0)])
def test_incremental_planners_with_danger_equal_astar(room, mode, z0, z1):
    m_disc, _ = room
    r, goal = np.array([2.0, 2.0, z0]), np.array([0.8, 1.0, z1])
    danger = danger_cylinder(m_disc.shape, m_disc.origin, m_disc.voxel, r, 3.0, 0.6)  # holds the goal
    want = astar(m_disc, r, goal, P, danger=danger, bias_mode=mode).cost
    for cls in (LPAStar, DStarLite):
        planner = cls(m_disc, r, goal, P, bias_mode=mode)
        plain = planner.plan().cost
        assert want > plain
        assert planner.set_danger(danger).cost == pytest.approx(want, rel=1e-12)
        assert planner.set_danger(None).cost == pytest.approx(plain, rel=1e-12)


# ----------------------------------------------------------------------------------------------
# Fig. 3.12 on the two-story building


def _fig312(small):
    sc = scenarios.building(small=small)
    m_disc, m_all = sc.with_explored("all_but_disc"), sc.with_explored("all")
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # theta_blind > 0: the test must be on
        safe, bias = plan_safe(m_disc, sc.start, sc.goal, P)
    naive = astar(m_disc, sc.start, sc.goal, P)
    explored = astar(m_all, sc.start, sc.goal, P)
    return sc, bias, safe, naive, explored


def _crosses_unexplored_floor(sc, path):
    """Does the path enter a voxel of the slab that is occupied but unexplored (the disc)?"""
    m = sc.map
    bad = np.asarray(m.occupied) & ~sc.explored["all_but_disc"]
    assert bad.any()
    return bool(bad[tuple(path.indices.T)].any())


def _doors(sc, path):
    """(y, z) of every waypoint within half a voxel of the west wall (the door plane)."""
    w = path.waypoints
    near = np.abs(w[:, 0] - sc.info["footprint"][0]) < 0.11
    return w[near][:, 1:]


def _check_fig312(sc, bias, safe, naive, explored):
    assert bias.in_cone and bias.unexplored_hit and bias.active
    assert not _crosses_unexplored_floor(sc, safe)
    assert _crosses_unexplored_floor(sc, naive)
    # with Algorithm 3.3 and with the floor explored, the path leaves by the first-floor door and
    # returns by the second-floor door
    d = sc.info["doors"]
    for path in (safe, explored):
        yz = _doors(sc, path)
        assert len(yz) >= 2
        assert np.all((yz[:, 0] >= d["y"][0]) & (yz[:, 0] <= d["y"][1]))
        assert np.any((yz[:, 1] >= d["z1"][0]) & (yz[:, 1] <= d["z1"][1]))
        assert np.any((yz[:, 1] >= d["z2"][0]) & (yz[:, 1] <= d["z2"][1]))
        assert path.waypoints[:, 0].min() < sc.info["footprint"][0]
    assert naive.waypoints[:, 0].min() > sc.info["footprint"][0]  # straight up, never leaving
    assert safe.cost > naive.cost


def test_fig312_small_building():
    _check_fig312(*_fig312(small=True))


@pytest.mark.slow
def test_fig312_full_building():
    _check_fig312(*_fig312(small=False))
