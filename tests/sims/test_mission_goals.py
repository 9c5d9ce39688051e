"""The mission's goal choice: seen-accessible goals first (:func:`sims.mission.choose_goal`,
:func:`sims.mission_paths.seen_access`)."""

import numpy as np
from scipy import ndimage

import jaxguide as jg
from jaxguide.voxels import make_map
from sims import camera, mission, scenarios
from sims.mission_paths import _goal_map, seen_access


def _two_floor(shape=(30, 20, 24)):
    """A box with a slab at z index 11-12 and a 4 x 4 voxel hole at x 24-27, y 8-11."""
    occ = np.zeros(shape, bool)
    occ[0], occ[-1], occ[:, 0], occ[:, -1], occ[:, :, 0], occ[:, :, -1] = (True,) * 6
    occ[:, :, 11:13] = True
    occ[24:28, 8:12, 11:13] = False
    return occ


def test_seen_access_layers_not_unseen_ceilings():
    occ = _two_floor()
    free = ~occ  # nothing explored: every unexplored voxel is free (Remark 3.1)
    seen = np.zeros(occ.shape, bool)
    seen[1:8, 1:8, 3:8] = True  # a seen pocket around the UAV on the first floor
    acc = seen_access(free, seen, (4, 4, 5), z_tol=0)
    assert acc[4, 4, 5] and acc[25, 15, 5] and acc[25, 15, 3]  # along the seen layers, through unseen space
    assert not acc[:, :, 8:].any()  # the unseen layers above: not reached by climbing through unseen space
    acc1 = seen_access(free, seen, (4, 4, 5), z_tol=2)
    assert acc1[:, :, 8:10].any() and not acc1[:, :, 10:].any()
    # the stairwell seen: the seen space climbs through the hole, and the second floor's layers open
    seen[24:28, 8:12, 3:20] = True
    seen[1:28, 1:12, 3:8] = True
    acc2 = seen_access(free, seen, (4, 4, 5), z_tol=0)
    assert acc2[5, 15, 16] and acc2[5, 15, 19]
    # the UAV's own column unseen: the seen components near it seed R; nothing seen and not free: None
    assert seen_access(free, seen, (4, 4, 2), z_tol=0)[4, 4, 2]
    assert seen_access(np.zeros(occ.shape, bool), seen, (4, 4, 5), z_tol=0) is None


def test_choose_goal_prefers_the_first_floor_while_the_ceiling_is_unseen():
    """two_story at its first frame: the plain Algorithm 3.1 goal is on the second floor (through the unseen
    first-floor ceiling; what the mission flew before choose_goal), the seen-accessible one on the first."""
    p = jg.TACTICAL
    sc = scenarios.get("two_story")
    occ = np.asarray(sc.map.occupied)
    vm = make_map(occ, np.zeros(occ.shape, bool), origin=sc.map.origin, voxel=sc.map.voxel)
    x0 = np.zeros(12)
    x0[0:3] = sc.start
    ex = np.asarray(camera.observe(vm, x0[None], p)[0])
    gm, d2 = _goal_map(jg.World.from_map(vm.replace(explored=ex), p), [])
    seen = ndimage.minimum_filter1d(ndimage.maximum_filter(ex, size=3, mode="nearest"), size=2 * mission.SEEN_Z + 1,
                                    axis=2, mode="nearest")
    g0, a0 = mission.choose_goal(gm, d2, sc.start, np.zeros(3), p, None)
    assert a0 == "plain" and g0.point[2] > 3.4  # second floor (slab z in [3.0, 3.4] m)
    plain = jg.select_goal(gm, sc.start, np.zeros(3), p, d2=d2)
    np.testing.assert_array_equal(g0.point, plain.point)
    g1, a1 = mission.choose_goal(gm, d2, sc.start, np.zeros(3), p, seen)
    assert a1 == "seen" and g1.point[2] < 3.0 and jg.ok(g1.status)
    assert g1.partition != g0.partition and g1.tried >= 1
    # nothing seen-accessible qualifies (all but the second floor's layers counted explored): the plain goal
    ex2 = ex.copy()
    ex2[:, :, :17] = True
    gm2, d22 = _goal_map(jg.World.from_map(vm.replace(explored=ex2), p), [])
    g2, a2 = mission.choose_goal(gm2, d22, sc.start, np.zeros(3), p, seen)
    assert a2 == "any" and g2.point[2] > 3.4


def test_choose_goal_moves_an_explored_barycentre_voxel_inside_its_partition():
    """The plain goal's voxel explored while its partition is not: the goal moves to the partition's nearest
    unexplored free voxel (the mission used to exclude such a partition for good, ending MAPPED early)."""
    p = jg.TACTICAL
    occ = np.zeros((30, 25, 20), bool)
    occ[0], occ[-1], occ[:, 0], occ[:, -1], occ[:, :, 0], occ[:, :, -1] = (True,) * 6
    ex = np.zeros(occ.shape, bool)
    r, v = np.array([1.0, 1.0, 1.0]), np.zeros(3)
    m = make_map(occ, ex, voxel=0.2)
    gm, d2 = _goal_map(jg.World.from_map(m, p), [])
    g0 = jg.select_goal(gm, r, v, p, d2=d2)
    ex[tuple(g0.voxel)] = True  # one voxel: below mu4, the partition is unchanged
    m = make_map(occ, ex, voxel=0.2)
    gm, d2 = _goal_map(jg.World.from_map(m, p), [])
    plain = jg.select_goal(gm, r, v, p, d2=d2)
    assert plain.partition == g0.partition and ex[tuple(plain.voxel)]  # what the mission met: excluded for good
    g_old, a_old = mission.choose_goal(gm, d2, r, v, p, None, relocate=False)
    np.testing.assert_array_equal(g_old.voxel, plain.voxel)
    g1, a1 = mission.choose_goal(gm, d2, r, v, p, None)
    lo, hi, _ = jg.goals.node_boxes(plain.part.counts.shape, plain.part.counts.depth)
    b = np.asarray(g1.voxel)
    assert a1 == "plain" and g1.partition == plain.partition and not ex[tuple(b)]
    assert np.all(b >= lo[plain.partition]) and np.all(b < hi[plain.partition])
    assert np.abs(b - np.asarray(plain.voxel)).max() == 1  # the nearest unexplored voxel: a neighbour
    np.testing.assert_allclose(g1.point, np.asarray(m.origin) + b * 0.2)
    # the unexplored voxels left near the grid's top only (the border counts as occupied): no moved goal
    # within the clearance of it (a roof voxel as the goal flew reckless two_story into the roof)
    ex = np.ones(occ.shape, bool)
    ex[:, :, 17:] = False
    gm, d2 = _goal_map(jg.World.from_map(make_map(np.zeros_like(occ), ex, voxel=0.2), p), [])
    plain3 = jg.select_goal(gm, r, v, p, d2=d2)
    assert jg.ok(plain3.status) and plain3.voxel[2] >= 17  # the plain rule's goal: within the margin
    g3, a3 = mission.choose_goal(gm, d2, r, v, p, None)
    assert a3 == "excluded" or np.asarray(g3.voxel)[2] < 17

def test_exclusions_filter_goals_and_do_not_count_as_explored():
    """An excluded box used to count as explored in the map select_goal partitions: it lifted the root's
    explored ratio to mu1 and ended the mission MAPPED (on two_story at 89.4 % of all voxels).  Now the
    partition is the true one and the excluded box only keeps goals out."""
    p = jg.TACTICAL
    occ = np.zeros((30, 25, 20), bool)
    occ[0], occ[-1], occ[:, 0], occ[:, -1], occ[:, :, 0], occ[:, :, -1] = (True,) * 6
    ex = np.ones(occ.shape, bool)
    ex[0:10, 0:10, 0:10] = False  # A: 1000 voxels, excluded
    ex[20:28, 15:23, 5:15] = False  # B: 640 voxels: 89 % explored in all, 95.7 % with A counted explored
    world = jg.World.from_map(make_map(occ, ex, voxel=0.2), p)
    r, v = np.array([3.0, 1.0, 1.0]), np.zeros(3)
    box = (np.array([0, 0, 0]), np.array([10, 10, 10]))
    gm_old, d2 = _goal_map(world, [box])
    assert jg.select_goal(gm_old, r, v, p, d2=d2).status & int(jg.Status.MAPPED)  # the old rule: mapped
    gm, d2 = _goal_map(world, [])
    g, a = mission.choose_goal(gm, d2, r, v, p, None, excluded=[box])
    assert jg.ok(g.status) and a == "plain"
    b = np.asarray(g.voxel)
    assert not ex[tuple(b)] and not np.all(b < 10)  # unexplored, outside the excluded box: in B
    assert np.all(b >= [20, 15, 5]) and np.all(b < [28, 23, 15])
    # everything unexplored excluded: no candidate passes (the mission then re-admits or ends NO_REACHABLE_GOAL)
    g2, a2 = mission.choose_goal(gm, d2, r, v, p, None, excluded=[box, (np.array([20, 15, 5]), np.array([28, 23, 15]))])
    assert a2 == "excluded" and g2.status == int(jg.Status.NO_REACHABLE_GOAL)


def test_divide_root_looks_past_the_roots_mapped_ratio():
    """92 % of the map explored: Algorithm 3.2 leaves the root undivided and Algorithm 3.1 says MAPPED, with
    one octant 59 % unexplored; divide_root (an option) finds a goal there, and MAPPED once no partition
    below the root has a free unexplored voxel."""
    p = jg.TACTICAL
    occ = np.zeros((30, 25, 20), bool)
    occ[0], occ[-1], occ[:, 0], occ[:, -1], occ[:, :, 0], occ[:, :, -1] = (True,) * 6
    ex = np.ones(occ.shape, bool)
    ex[16:29, 13:24, 11:19] = False  # 1144 voxels, 7.6 % of all, in the octant x >= 15, y >= 12, z >= 10
    r, v = np.array([1.0, 1.0, 1.0]), np.zeros(3)
    gm, d2 = _goal_map(jg.World.from_map(make_map(occ, ex, voxel=0.2), p), [])
    g0, a0 = mission.choose_goal(gm, d2, r, v, p, None)
    assert g0.status & int(jg.Status.MAPPED) and a0 == "plain"
    g1, a1 = mission.choose_goal(gm, d2, r, v, p, None, divide_root=True)
    assert jg.ok(g1.status) and not ex[tuple(np.asarray(g1.voxel))]
    assert np.all(np.asarray(g1.voxel) >= [15, 12, 10])
    ex[16:29, 13:24, 11:17] = True  # what is left lies within the clearance of the roof: no free goal voxel
    gm, d2 = _goal_map(jg.World.from_map(make_map(occ, ex, voxel=0.2), p), [])
    g2, _ = mission.choose_goal(gm, d2, r, v, p, None, divide_root=True)
    assert g2.status & int(jg.Status.MAPPED)
