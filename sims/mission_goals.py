"""Goal choice of the coverage mission (split from :mod:`sims.mission`): Algorithm 3.1's candidates in its
order, read for a forward camera in an unknown building (see :func:`choose_goal`)."""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np

from jaxguide.goals import Goal, leaves_from_counts, node_boxes, rank_goals, select_goal
from jaxguide.params import Params, clearance
from jaxguide.status import Status, ok
from sims.mission_paths import goal_voxel, seen_access

#: m: a seen-accessible goal (:func:`choose_goal`) may lie this far above or below the space reached from
#: the UAV through seen space and along unseen horizontal layers (two voxels: a partition's snapped
#: barycentre need not share a layer with the seen space; 1.0 m put the first goal of two_story inside the
#: unseen first-floor slab, whose middle voxel no ray reaches)
ACCESS_Z = 0.4


def choose_goal(gm, d2, r, v, params: Params, seen=None, relocate: bool = True,
                excluded=(), divide_root: bool = False) -> tuple[Goal, str]:
    """Algorithm 3.1's goal, preferring one the UAV can reach through space its camera can see, and never
    a voxel already explored while its partition has unexplored free voxels.

    :func:`jaxguide.select_goal` takes, among the qualifying partitions ordered by their distance to the
    blend point (3.1), the first whose barycentre is *accessible* (greedy A* on the free space with the
    planner clearance, unexplored voxels free by Remark 3.1).  Two readings change that here:

    - **seen-accessible first** (``seen`` given): on a two-story map a second-floor partition is
      accessible from the first floor through the unseen first-floor ceiling: the path climbs into space
      the forward camera cannot see, the frontier cut stops the UAV under it, and it searches the ceiling
      for the stairwell until the goal stalls (70 s tactical, 91 + 64 s reckless on ``two_story`` seed 0,
      300 s missions, before this rule).  So "accessible" is read as *seen-accessible* first: the same
      candidates in the same order, the first whose goal voxel lies in
      :func:`sims.mission_paths.seen_access` (seen space, unseen space along its horizontal layers, and
      :data:`ACCESS_Z` above or below) and in the start's free component.  A second floor becomes
      seen-accessible once the camera has seen the stair (the seen space then climbs it).
    - **an unexplored goal voxel** (``relocate``): the barycentre's voxel may already be explored while
      its partition is not (Algorithm 3.1 would "detect" it at once and choose it again); the mission
      used to exclude such a partition for good, which on ``two_story`` ended a 600 s tactical mission
      MAPPED at 331 s with 92.0 % of the observable voxels (28 partitions excluded so, among them
      leaves 56 % explored).  The goal is then the partition's free unexplored voxel nearest its
      barycentre (same metric as the snap), in the start's free component and at least the planner
      clearance from the grid's border (outside counts as occupied); a partition without one is
      passed over (and excluded by the mission when it is the plain rule's only choice).

    - **exclusions filter candidates** (``excluded``: boxes [lo, hi)): a goal voxel inside an excluded box
      moves like an explored one (to the nearest unexplored free voxel of its partition outside every
      excluded box), or the partition is passed over.  The mission used to count excluded boxes as
      explored in the map ``select_goal`` partitions, which also raised the root's explored ratio: on
      ``two_story`` (tactical, 600 s) MAPPED came at 89.4 % of all voxels explored, below mu1 = 0.9,
      because two excluded boxes of 4356 voxels each counted as explored.  Now MAPPED is Algorithm 3.1's
      rule on the true explored set.

    - **the root divided** (``divide_root``; :func:`run_mission` turns it on by default): Algorithm 3.2
      leaves the root undivided once its explored ratio reaches mu1, so Algorithm 3.1 reports MAPPED at
      90 % of *all* voxels (mu1 = 0.9), 94.2 % of the observable ones on ``two_story``, whatever remains
      unexplored in one corner; the chapter's missions end at 96.5-97.2 % of all voxels, past that rule.
      With ``divide_root`` a MAPPED answer is re-examined with the root divided (its children judged by
      Algorithm 3.2's rules as usual): MAPPED only when none of those partitions qualifies.  A deviation
      from the printed stop rule (the SPEC: "the map is mapped when none qualifies"), stated here and at
      :data:`DIVIDE_ROOT`.

    MAPPED and the plain rule's NO_REACHABLE_GOAL are returned as they are (MAPPED: when no candidate
    passes with ``divide_root``); when no candidate passes, the
    plain goal comes back with status NO_REACHABLE_GOAL and access ``"excluded"`` (every reachable
    qualifying partition excluded or without a free unexplored voxel).

    Args:
        gm, d2: the goal map and its distance field (:func:`sims.mission_paths._goal_map`).
        r, v: f[3] UAV position (m) and velocity (m/s).
        params: the mission's Params.
        seen: bool[nx, ny, nz], voxels a path may enter (the mission's frontier mask); None: no
            seen-accessible preference.
        relocate: move an explored goal voxel to the partition's nearest unexplored free voxel.
        excluded: sequence of (lo int[3], hi int[3]) voxel boxes no goal may lie in.
        divide_root: re-examine MAPPED with the root divided (above).

    Returns:
        (:class:`jaxguide.goals.Goal`, access): ``"seen"`` (seen-accessible), ``"any"`` (none
        seen-accessible: the first passing candidate), ``"plain"`` (no seen preference: ``seen`` None or
        the UAV's voxel not in it) or ``"excluded"`` (none passes; status NO_REACHABLE_GOAL).
    """
    from scipy import ndimage

    from jaxguide.planning.graph import free_mask

    goal = select_goal(gm, r, v, params, d2=d2)
    mapped = None
    if divide_root and goal.status & int(Status.MAPPED) and goal.part is not None:
        t = goal.part.counts
        t2 = dataclasses.replace(t, n_explored=(jnp.zeros_like(t.n_explored[0]),) + tuple(t.n_explored[1:]))
        g_ = params.guidance
        p2 = leaves_from_counts(t2, g_.mu1, g_.mu3, g_.mu4, g_.mu5)._replace(counts=t2)
        mapped, goal = goal, goal._replace(part=p2, status=int(Status.SOLVED))
    if mapped is None and ((seen is None and not relocate and not len(excluded)) or not ok(goal.status)):
        return goal, "plain"
    free = np.asarray(free_mask(np.asarray(d2), clearance(params)))
    explored = np.asarray(gm.explored, bool)
    voxel = np.asarray(gm.voxel, float)
    origin = np.asarray(gm.origin, float)
    s = np.floor((np.asarray(r, float) - origin) / voxel + 0.5).astype(int)
    acc = None if seen is None else seen_access(free, seen, s, int(round(ACCESS_Z / float(voxel[2]))))
    kind = "plain" if acc is None else "seen"
    exc = np.zeros(free.shape, bool)
    for lo_e, hi_e in excluded:
        exc[lo_e[0]:hi_e[0], lo_e[1]:hi_e[1], lo_e[2]:hi_e[2]] = True
    # a goal keeps the planner clearance from the grid's border, which counts as occupied (the map files'
    # rule): the unexplored voxels left in a mostly explored partition are often the unseen shell itself (a
    # roof voxel as the moved goal flew reckless two_story into the roof at 575 s, min clearance 0.20 m)
    k = np.ceil(clearance(params) / voxel - 1e-9).astype(int)
    inner = np.zeros(free.shape, bool)
    inner[k[0]:free.shape[0] - k[0], k[1]:free.shape[1] - k[1], k[2]:free.shape[2] - k[2]] = True
    gv0 = tuple(np.asarray(goal.voxel))
    if (mapped is None and (acc is None or acc[gv0]) and (not relocate or not explored[gv0]) and not exc[gv0]
            and inner[gv0]):
        return goal, kind
    lab, _ = ndimage.label(free, structure=np.ones((3, 3, 3), bool))
    if mapped is None:
        s0 = tuple(np.asarray(goal.voxel))  # the plain goal is in the start's free component
    else:  # the start voxel, snapped to the nearest free one as select_goal does
        pf = np.argwhere(free)
        if not len(pf):
            return mapped, "plain"
        inside = np.all((s >= 0) & (s < np.array(free.shape)))
        s0 = tuple(s) if inside and free[tuple(s)] else tuple(pf[np.argmin(np.linalg.norm((pf - s) * voxel, axis=1))])
    comp = lab == lab[s0]  # the start's free component
    target = comp & ~exc & (~explored if relocate else True) & inner
    g = params.guidance
    part = goal.part
    rk = rank_goals(part.counts, part.leaf, jnp.asarray(origin), np.asarray(r, float), np.asarray(v, float),
                    g.mu1, g.mu2)
    cand = np.flatnonzero(np.asarray(rk.qualifies))
    tie = 1e-9  # jaxguide.goals._TIE: the same ordering as select_goal
    order = cand[np.lexsort((cand, np.round(np.asarray(rk.d_bary)[cand] / tie),
                             np.round(np.asarray(rk.d_box)[cand] / tie)))]
    lo, hi, _ = node_boxes(part.counts.shape, part.counts.depth)
    pts = np.argwhere(free)
    first = None
    for n, i in enumerate(order, 1):
        gv = goal_voxel(pts, lo[i], hi[i], voxel)
        if not comp[tuple(gv)]:
            continue
        if exc[tuple(gv)] or (relocate and explored[tuple(gv)]) or not inner[tuple(gv)]:
            box = target[lo[i][0]:hi[i][0], lo[i][1]:hi[i][1], lo[i][2]:hi[i][2]]
            if not box.any():
                continue
            gv = goal_voxel(np.argwhere(box) + lo[i], lo[i], hi[i], voxel)
        g_i = goal._replace(point=origin + gv * voxel, voxel=gv, partition=int(i), tried=n)
        if acc is None or acc[tuple(gv)]:
            return g_i, kind
        first = g_i if first is None else first
    if first is None:
        if mapped is not None:
            return mapped, "plain"
        return goal._replace(status=int(Status.NO_REACHABLE_GOAL)), "excluded"
    return first, "any"
