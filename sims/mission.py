"""The coverage mission: Algorithm 3.1 with replanning, the camera and a growing map (Sect. 3.5; issue 16).

::

    m = run_mission("two_story", "tactical", time_limit=300.0)     # -> Mission (metrics, arrays, events)

The loop (host Python: it is sequential; every numeric stage is its own jitted call):

1. **see** from r0: one camera frame (:mod:`sims.camera`) at the start pose; ``World.update``.
2. **goal** (Algorithm 3.1, :func:`jaxguide.select_goal`) on the current World from the measured r, v,
   preferring a *seen-accessible* partition (:func:`choose_goal`: not reached by climbing through unseen
   space, such as a second floor through an unseen ceiling).
   MAPPED ends the mission (``MAPPED``); NO_REACHABLE_GOAL ends it (``NO_REACHABLE_GOAL``).  A goal
   whose voxel is already explored is skipped and its partition excluded (below).
3. **plan**: Algorithm 3.3 (:class:`jaxguide.planning.safety.SafetyMonitor`: the danger cylinder while
   the goal is in the blind cone and rays toward it meet unexplored voxels), then the replanning front
   door :class:`jaxguide.planning.Replanner` (D* Lite's initial search, ``throw=False``; one
   :class:`~jaxguide.planning.CostModel` shared by all goals) from the UAV's voxel; a failed Path (status
   not ok: unreachable, goal in O ...) excludes the partition and goes back to 2.
4. **schedule** (:func:`jaxguide.schedule`) into a trajectory of fixed ``L_max`` rows (a longer path is
   cut to its first ``(L_max - 4)`` rows' arclength and replanned when that end is reached).  Only the
   path's prefix through *seen* space is flown (**frontier cut**): it stops before the first waypoint
   with an *unseen* voxel within :data:`SEEN_R` m or :data:`SEEN_Z` voxels above or below it
   (:func:`sims.mission_paths.seen_safe`: neither explored nor swept by the UAV's sphere, nor a gap
   between rays in free space: most neighbours seen, none a known obstacle; the former one-neighbour
   tolerance let a climbing UAV touch an unseen cube voxel beside it).  Unexplored voxels count as
   free for the planner (Remark 3.1), but flying into
   space the camera has not seen is how a UAV whose camera looks forward meets a ceiling it never saw
   (a steep climb keeps the ceiling above the camera's +fov_v / 2); a frontier-cut trajectory is
   replanned every chunk, so it grows as the camera sees more.  When nothing ahead is seen, the UAV turns
   toward the path (twice at most, when its heading is more than :data:`LOOK_TOL` off) and otherwise
   gives the goal up (its partition is excluded).  A new
   trajectory whose first final yaw psi_f (3.12) is more than :data:`TURN_TOL` from the UAV's yaw starts
   with a **turn in place** (hover, psi_f stepped by :data:`TURN_STEP` per chunk): the MPC's yaw bound
   (3.34) |psi - psi_f| <= psi_max would otherwise make its QP infeasible.
5. **fly** the closed loop (:class:`sims.closed_loop.ClosedLoop`, MPC + Bubble Bath + MJX) in chunks of
   ``chunk`` MPC steps; the trajectory and World of a running flight are swapped with
   :func:`retarget` (no reset of the plant, no recompile).
6. **camera** frames at ``cam_rate`` from the chunk's recorded MPC-step states, then one
   ``World.update`` per chunk (the map lags the camera by at most one chunk).
7. **replan** when (a) the goal is detected (its voxel explored) or reached: back to 2; (b) the
   remaining trajectory comes within the planner clearance of the new O ("blocked"): the Replanner's
   ``update(world, start=r)`` (one D* Lite repair or one fresh A*, whichever its cost model predicts
   cheaper) and back to 4; (c) the closed loop ended the flight because n_infeas consecutive MPC steps
   were not ok: **hover fallback**, a one-waypoint trajectory at the current position for one chunk, then
   (b)'s replan; (d) the cut trajectory's end is reached.  Every not-ok MPC step, also a single one, is
   flown with the closed loop's ``fallback="hover"``: lambda = 0 about the point where the not-ok run
   began (the Hurwitz law of (3.17) alone), never the failed solve's elastic solution; and psi_f is
   governed (``yaw_margin`` = :data:`YAW_MARGIN`): within psi_max - YAW_MARGIN of the measured yaw.

Stop rules (``Mission.status``, a name, never an exception): ``MAPPED`` (Algorithm 3.1 on the true explored
set: no partition's explored ratio is below mu1, judged with the root divided (:data:`DIVIDE_ROOT`): the
printed rule leaves the root undivided once 90 % of *all* voxels are explored (mu1 = 0.9), which on
``two_story``, 4.49 % unobservable, is 94.2 % of the observable ones, while the chapter's missions end at
96.5-97.2 %); ``NO_REACHABLE_GOAL`` (no reachable qualifying partition remains, exclusions included);
``TIME_LIMIT`` (simulated time >= ``time_limit``, default :data:`TIME_LIMIT` = 900 s); ``COLLISION`` (the
UAV sphere touches a true occupied voxel box, checked at physics rate after every chunk: the mission stops, flagged);
``DIVERGED`` (the closed loop's DIVERGED bit).  Exclusion: a partition is excluded (no goal may lie in its box:
:func:`choose_goal` passes over or moves such goals; the map ``select_goal`` partitions is the true one) when
its goal voxel was explored before the flight to it started (:func:`choose_goal` first moves such a goal
to the partition's nearest unexplored free voxel, so this happens only to a partition without one), when
the planner fails, or when its goal
was detected while the explored count grew by fewer than :data:`MIN_GAIN` voxels since the goal was
chosen (``min_gain``); and, *temporarily*, when its goal stalled (no seen path ahead, or not detected
within :data:`GOAL_TIMEOUT`): such an exclusion lapses once :data:`REVISIT_SHARE` of all voxels has been
explored since, and all of them lapse when the exclusions would otherwise end a mission (no candidate
left) whose map grew since the last such re-admission (a stalled second-floor goal is retried once the
camera may have seen the stairs).

Seeds: ``seed=0`` starts at the scenario's r0 with yaw 0; another seed draws the start voxel from the
free space reachable from r0 (with the planner clearance) and a yaw in [-pi, pi) from
``numpy.random.default_rng(seed)``.  Everything else is deterministic, the Replanner's repair-or-fresh choice
included: its CostModel predicts from work figures of counts (expanded nodes, changed nodes; not from
measured milliseconds), so the same seed gives the same metrics (the timings apart), forced or not.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import pathlib
import time

import jax
import jax.numpy as jnp
import numpy as np

from jaxguide.goals import node_boxes
from jaxguide.params import ParameterError, Params, clearance, preset, validate
from jaxguide.status import Status, ok
from jaxguide.voxels import make_map, world_to_index
from jaxguide.world import World
from sims import camera, scenarios
from sims.metrics import distance_to_known_obstacles
from sims.mission_goals import ACCESS_Z, choose_goal  # noqa: F401 - re-exported (tests, users)
from sims.mission_paths import (  # noqa: F401
    _blocked,
    _cut,
    _frontier,
    _goal_map,
    _heading,
    _scout,
    _wrap,
    goal_voxel,
    layer_distance,
    mark_sphere,
    seen_access,
    seen_safe,
)
from sims.mission_report import Mission, MissionMetrics, params_hash
from sims.mission_report import version as _version

__all__ = ["TIME_LIMIT", "MIN_GAIN", "END_STATUSES", "MissionError", "MissionMetrics", "Mission", "retarget",
           "run_mission", "start_pose", "params_hash", "choose_goal"]

#: default simulated time limit (s): a guard, the mission ends MAPPED before it; on ``two_story`` (seed 0) both
#: presets end MAPPED at 538-548 s with the goal rules of :func:`choose_goal` and 594 s (tactical) with
#: :data:`DIVIDE_ROOT` (was 300 s, the chapter's mission times being 262.7 s reckless and 216-309 s
#: tactical: it cut both presets at 84 %).  The CLI's ``--time-limit`` has its own default (jaxguide/cli.py)
TIME_LIMIT = 900.0
SEEN_Z = 3  #: voxels above and below a path voxel that must be seen (0.6 m at 0.2 m: radius + margin)
SEEN_R = 0.45  #: m: the ball around a flown path voxel that must hold no unseen voxel (UAV radius 0.3 + tracking)
SCOUT_M = 1.0  #: m: the longest level scouting leg when a climb or descent ahead is unseen (see _scout)
MAX_SCOUTS = 6  #: scouting legs per goal
#: rad: a new trajectory whose first psi_f is farther from the yaw starts with a turn in place (1 rad: a
#: 45-degree grid heading is flown, not turned to; was 0.5 rad, which turned in place before ~60 of the
#: replanned paths of a 230 s two_story mission, about 14% of its time)
TURN_TOL = 1.0
#: rad: the closed loop's yaw governor keeps psi_f within psi_max - YAW_MARGIN of the measured yaw (a stair
#: climbed, then left backward, turns psi_f by pi between two segments: an infeasible yaw bound (3.34))
YAW_MARGIN = 0.35
LOOK_TOL = 0.5  #: rad: when nothing ahead is seen, look along a path whose heading is farther from the yaw
TURN_STEP = 1.0  #: rad of yaw per turn-in-place chunk (below psi_max = pi/2)
GOAL_TIMEOUT = 90.0  #: s of flight toward one goal before its partition is excluded
MIN_GAIN = 50  #: explored voxels a goal must add between its choice and its detection (else excluded)
#: a stalled goal's exclusion (no seen path ahead, timeout) lapses once this share of all voxels has been
#: explored since (the camera may have seen the way by then), and all lapse when MAPPED would end a mission
#: whose map grew since the last such re-admission
REVISIT_SHARE = 0.02
#: default of ``run_mission(divide_root=)``: MAPPED only when no partition qualifies with the root divided
#: (:func:`choose_goal`); Algorithm 3.2's own root rule ends the mission at mu1 = 90 % of all voxels, 94.2 % of
#: the observable ones on two_story (tactical seed 0: MAPPED at 538 s, 94.75 %; with it: 594 s, 97.67 %)
DIVIDE_ROOT = True
END_STATUSES = ("MAPPED", "NO_REACHABLE_GOAL", "TIME_LIMIT", "COLLISION", "DIVERGED")


class MissionError(ValueError):
    """A mission cannot be set up (unknown scenario, a start without clearance, a bad argument)."""


def retarget(state, traj, world, psi_f=None):
    """The running flight's :class:`sims.closed_loop.LoopState` with a new trajectory and World.

    The plant, thrust state, held input, yaw and the MPC's warm start are kept (the flight goes on);
    the segment clock restarts (s = 0), the goal bookkeeping (GOAL_REACHED, DONE, goal_time) and the
    not-ok streak are cleared; counters (n_phys, n_not_ok, n_infeas, n_clamped) run on.  ``traj`` must
    have the state's L_max rows (then nothing recompiles).  The fixed ``box`` is kept (unused with
    Bubble Bath corridors).

    Args:
        state: a single-member LoopState (from ``ClosedLoop.reset`` / ``run``).
        traj: a :class:`jaxguide.Trajectory` with ``waypoints`` f[L_max, 3] and ``length``.
        world: the new :class:`jaxguide.World` (same shape).
        psi_f: optional carried final yaw (rad) to install: the yaw a one-waypoint (hold) trajectory
            keeps, which is how :func:`run_mission` turns in place.
    """
    wp = jnp.asarray(traj.waypoints, state.waypoints.dtype)
    if wp.shape != state.waypoints.shape:
        raise ParameterError(f"retarget: trajectory waypoints must have the state's shape {state.waypoints.shape}, "
                             f"got {wp.shape}")
    clear = ~jnp.int32(int(Status.DONE | Status.GOAL_REACHED))
    dtype = state.waypoints.dtype
    return dataclasses.replace(
        state, waypoints=wp, length=jnp.asarray(traj.length, jnp.int32), world=world, s=jnp.int32(0),
        status=state.status & clear, done=jnp.asarray(False), not_ok_run=jnp.int32(0),
        goal_time=jnp.asarray(jnp.inf, dtype),
        psi_f=state.psi_f if psi_f is None else jnp.asarray(psi_f, dtype),
    )  # fmt: skip


def start_pose(sc: scenarios.Scenario, params: Params, seed: int = 0):
    """(r0 f[3] m, yaw rad) of a seed (see the module docstring); MissionError if r0 lacks clearance."""
    reach = camera.reachable_free(sc.map, sc.start, params)
    i = np.asarray(world_to_index(sc.map, np.asarray(sc.start, float)))
    if not reach.any() or not reach[tuple(i)]:
        raise MissionError(f"start {np.asarray(sc.start).tolist()} m has no clearance ({clearance(params):.3f} m "
                           "from the occupied voxels) or lies outside the map")
    if seed == 0:
        return np.asarray(sc.start, float), 0.0
    rng = np.random.default_rng(seed)
    idx = np.argwhere(reach)
    j = idx[rng.integers(len(idx))]
    return np.asarray(sc.map.origin, float) + j * np.asarray(sc.map.voxel, float), float(rng.uniform(-np.pi, np.pi))


# ----------------------------------------------------------------------------------------------
# the loop


def _choices(planners) -> dict:
    out: dict = {}
    for p in planners:
        for e in p.log:
            out[e["choice"]] = out.get(e["choice"], 0) + 1
    return out


def run_mission(scenario="two_story", preset_name: str = "tactical", *, small: bool = False, seed: int = 0,
                time_limit: float = TIME_LIMIT, params: Params | None = None, chunk: int = 20, L_max: int = 256,
                min_gain: int = MIN_GAIN, goal_timeout: float = GOAL_TIMEOUT, max_goals: int = 200,
                progress: bool = True, out_dir=None,
                plots: bool = True, observable_cache: bool = True, prior_explored=None,
                animate: bool = False, controller=None, plant=None, corridors: str = "bubble_bath",
                profile: bool = False, prefer_seen: bool = True, divide_root: bool = DIVIDE_ROOT,
                replan_choice: str | None = None) -> Mission:
    """Fly the coverage mission (see the module docstring).

    Args:
        scenario: a name of :func:`sims.scenarios.get` ("two_story", "office", "house", "random",
            "building") or a :class:`sims.scenarios.Scenario` (e.g. from :func:`sims.scenarios.load`).
        preset_name: "tactical" or "reckless" (the parameters unless ``params`` is given).
        small: the scenario's small variant.
        seed: the start pose (0: the scenario's r0, yaw 0; see :func:`start_pose`).
        time_limit: simulated seconds, > 0.
        params: parameters (default the preset's).
        chunk: MPC steps per jitted closed-loop chunk (>= the camera period).
        L_max: trajectory rows (static; 256 rows = 51 m at 0.2 m per row).
        min_gain: see :data:`MIN_GAIN`.
        goal_timeout: see :data:`GOAL_TIMEOUT` (s).
        max_goals: stop choosing goals after this many (a guard; ends as ``NO_REACHABLE_GOAL``).
        progress: show a tqdm bar (simulated time, explored %, goals).
        out_dir: write ``metrics.json``, ``mission.npz`` and plots there (None: nothing).
        prior_explored: bool[nx, ny, nz] explored before the mission (default nothing).
        controller, plant, corridors: the closed loop's (default ``jaxguide.MPC()``, the MJX plant
            :func:`sims.quadcopter.mjx_plant`, Bubble Bath corridors); tests pass
            ``jaxguide.control.Linear()``, :func:`sims.quadcopter.rigid_plant` and ``"box"`` for a cheap loop.
        animate: keep the explored set of every 5th chunk and write ``mission_top.gif`` (with out_dir).
        replan_choice: None (the Replanner's CostModel predicts repair or fresh A* from deterministic
            work figures of counts, :data:`jaxguide.planning.replan.WORK_COEF`, not from measured
            milliseconds: the same seed gives the same metrics), or "repair" / "fresh" (forced, also
            reproducible; the slow same-seed test uses "repair").
        divide_root: MAPPED only when no partition qualifies with the root divided (:func:`choose_goal`;
            default :data:`DIVIDE_ROOT`; False: Algorithm 3.1's printed rule, MAPPED once 90 % of all voxels
            are explored at mu1 = 0.9).
        prefer_seen: goals by :func:`choose_goal` (seen-accessible first); False: the plain
            :func:`jaxguide.select_goal` (the behaviour before; for comparisons).
        profile: after the mission, time every stage alone on the inputs of the last flown chunk
            (:func:`sims.mission_profile.profile_stages`): ``Mission.profile``, and ``profile.json`` plus a
            ``profile`` entry in ``metrics.json`` (with out_dir).

    Returns:
        :class:`Mission`.

    Raises:
        MissionError: unknown scenario, bad arguments, a start without clearance.
    """
    from tqdm.auto import tqdm

    from jaxguide.mpc import MPC
    from jaxguide.planning import CostModel, Replanner
    from jaxguide.planning.safety import SafetyMonitor
    from jaxguide.trajectory import schedule
    from sims import quadcopter as quad
    from sims.closed_loop import ClosedLoop, initial_state

    t_call, cpu0 = time.perf_counter(), time.process_time()
    if isinstance(scenario, scenarios.Scenario):
        sc = scenario
    else:
        try:
            sc = scenarios.get(scenario, small=small)
        except (ValueError, TypeError) as e:
            raise MissionError(str(e)) from e
    if not (isinstance(time_limit, (int, float)) and math.isfinite(time_limit) and time_limit > 0):
        raise MissionError(f"time_limit must be a finite number of seconds > 0, got {time_limit!r}")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise MissionError(f"seed must be an integer >= 0, got {seed!r}")
    custom = params is not None
    try:
        params = validate(params if params is not None else preset(preset_name))
    except ParameterError as e:
        raise MissionError(str(e)) from e
    cam = camera.Camera.of(params)
    if not (isinstance(chunk, int) and chunk >= cam.period):
        raise MissionError(f"chunk must be an integer >= the camera period {cam.period} MPC steps, got {chunk!r}")
    occ = np.asarray(sc.map.occupied, bool)
    shape = occ.shape
    r0, yaw0 = start_pose(sc, params, seed)
    truth = World.from_map(sc.map.replace(explored=np.ones(shape, bool)), params)
    obs = camera.observable(sc.map, sc.start, params, cache=observable_cache)
    exp0 = np.zeros(shape, bool) if prior_explored is None else np.asarray(prior_explored, bool)
    vm = make_map(occ, exp0, origin=sc.map.origin, voxel=sc.map.voxel)
    x0 = np.zeros(12)
    x0[0:3], x0[5] = r0, yaw0
    explored, _ = camera.observe(vm, x0[None], params)
    world = World.from_map(vm.replace(explored=np.asarray(explored)), params)
    explored = np.asarray(explored)
    # when each voxel was first explored (s; the end of the chunk whose frames saw it): O as known at time t
    explored_at = np.where(explored, 0.0, np.inf)
    # space known free without being seen: the start's clearance ball (validated on the true map by start_pose)
    # and every voxel centre the UAV's sphere has covered without a collision (the frontier cut's seen set)
    c0 = np.asarray(sc.map.origin, float) + np.asarray(world_to_index(sc.map, r0)) * np.asarray(sc.map.voxel, float)
    swept = mark_sphere(np.zeros(occ.shape, bool), sc.map.origin, sc.map.voxel, np.asarray(r0, float)[None],
                        clearance(params) - float(np.linalg.norm(np.asarray(r0, float) - c0)), strict=True)
    plant = quad.mjx_plant(params.vehicle) if plant is None else plant
    loop = ClosedLoop(plant, MPC() if controller is None else controller, corridors=corridors, record_physics=True,
                      fallback="hover", yaw_margin=YAW_MARGIN)
    h = float(np.asarray(plant.h))
    dT = float(params.guidance.dT)
    clear = clearance(params)
    radius = float(params.vehicle.radius)
    rows_m = (L_max - 4) * float(params.guidance.n_t) * dT * float(params.guidance.nominal_speed)
    monitor = SafetyMonitor(params)
    if replan_choice not in (None, "repair", "fresh"):
        raise MissionError(f"replan_choice must be None, 'repair' or 'fresh', got {replan_choice!r}")
    cost_model, planners = CostModel(force=replan_choice), []
    prof = dict.fromkeys(("goals", "planner", "schedule", "closed_loop", "camera", "map_update",
                          "collision_check"), 0.0)

    def traj_of(points):
        t0 = time.perf_counter()
        pts = np.asarray(points, float)
        if len(pts) <= L_max:  # padded to L_max rows: one compiled schedule, not one per path length
            pad = np.repeat(pts[-1:], L_max, axis=0)
            pad[: len(pts)] = pts
            tr = schedule(pad, params, max_len=L_max, length=len(pts))
        else:
            tr = schedule(pts, params, max_len=L_max)
        prof["schedule"] += time.perf_counter() - t0
        return tr

    hover = lambda r: traj_of(np.asarray(r, float)[None])  # noqa: E731
    state = loop.reset(params, jnp.asarray(initial_state(params, np.asarray(r0)[None], r0=r0, psi0=yaw0)),
                       hover(r0), world, goal_hold=math.inf)
    events: list = []
    xs_all, t_all, exp_t, exp_n = [], [], [0.0], [int(explored.sum())]
    goals, goal_t = [], []
    hist: list = []
    excluded: list = []  # (lo, hi, temporary, explored count when excluded)
    n_readmit = -1
    n_det = n_reach = n_replan = n_hover = 0
    status = None
    chunk_wall: list = []
    last_chunk: dict = {}
    t_sim = 0.0
    r, v = np.asarray(r0, float), np.zeros(3)

    def log(kind, **kw):
        events.append(dict(t=round(t_sim, 4), kind=kind, **kw))

    def fly_chunk(st):
        nonlocal t_sim, explored, world, status
        t0 = time.perf_counter()
        g0 = int(round(float(np.asarray(st.n_phys)) * h / dT))  # global MPC step: the camera's clock
        st_in, world_in, explored_in = st, world, explored
        st, rec = loop.run(st, chunk)
        rec = jax.tree_util.tree_map(np.asarray, rec)
        if profile:
            last_chunk.update(state=st_in, world=world_in, explored=explored_in, xs=rec.x, r=rec.x[0, 0:3])
        chunk_wall.append(time.perf_counter() - t0)
        prof["closed_loop"] += chunk_wall[-1]
        t1 = time.perf_counter()
        act = rec.active.astype(bool)
        px = rec.phys_x[act].reshape(-1, 12)
        n_phys = int(np.asarray(st.n_phys))
        ts = h * np.arange(n_phys - len(px) + 1, n_phys + 1)
        xs_all.append(px)
        t_all.append(ts)
        t_sim = n_phys * h
        # camera frames at cam_rate from the MPC-step states, then one map update
        fx, fv = cam.frames(rec.x, g0)
        explored, _ = camera.observe(world.map.replace(occupied=occ, explored=explored), fx, params, valid=fv)
        explored = np.asarray(explored)
        explored_at[explored & np.isinf(explored_at)] = t_sim
        t2 = time.perf_counter()
        prof["camera"] += t2 - t1
        world = world.update(explored_new=explored)
        world.host_field()
        t3 = time.perf_counter()
        prof["map_update"] += t3 - t2
        st = dataclasses.replace(st, world=world)  # Bubble Bath sees the new O from the next chunk on
        exp_t.append(t_sim)
        exp_n.append(int(explored.sum()))
        if animate and len(exp_t) % 5 == 0:
            hist.append((t_sim, np.packbits(explored)))
        if len(px):
            _, d_box = truth.distance_metrics(px[:, 0:3])
            if d_box.min() <= radius:
                status = "COLLISION"
            else:
                mark_sphere(swept, sc.map.origin, sc.map.voxel, px[::10, 0:3], radius, boxes=True)
        prof["collision_check"] += time.perf_counter() - t3
        if int(np.asarray(st.status)) & int(Status.DIVERGED):
            status = status or "DIVERGED"
        if t_sim >= time_limit - 1e-9:
            status = status or "TIME_LIMIT"
        return st, rec

    def seen_free():
        """Voxels the path may enter: with every voxel within SEEN_Z voxels above and below it explored or
        adjacent to an explored voxel (the one-voxel tolerance bridges the gaps between the camera's rays;
        the vertical window keeps the UAV's sphere out of unseen floors and ceilings, which the forward
        camera sees only from a distance)."""
        from scipy import ndimage

        near = ndimage.maximum_filter(explored, size=3, mode="nearest")
        return ndimage.minimum_filter1d(near, size=2 * SEEN_Z + 1, axis=2, mode="nearest")

    def turn_to(st, r, psi_target):
        """Turn in place (hover at r) toward psi_target, TURN_STEP per chunk, at most 6 chunks."""
        v = np.zeros(3)
        for _ in range(6):
            yaw = float(np.asarray(quad.plant_read(plant, st.plant))[5])
            dpsi = _wrap(psi_target - yaw)
            if abs(dpsi) <= TURN_TOL or status is not None:
                break
            log("turn", yaw=round(yaw, 3), target=round(psi_target, 3))
            st = retarget(st, hover(r), world, psi_f=yaw + float(np.clip(dpsi, -TURN_STEP, TURN_STEP)))
            st, rec = fly_chunk(st)
            r, v = np.asarray(rec.x[-1])[0:3], np.asarray(rec.x[-1])[6:9]
        return st, r, v

    def exclude(goal, why, temporary=False):
        lo, hi, _ = node_boxes(goal.part.counts.shape, goal.part.counts.depth)
        excluded.append((np.asarray(lo[goal.partition]), np.asarray(hi[goal.partition]), temporary,
                         int(explored.sum())))
        log("exclude", partition=int(goal.partition), why=why, temporary=temporary)

    revisit = max(1, int(REVISIT_SHARE * explored.size))

    def active_exclusions():
        n = int(explored.sum())
        return [(lo, hi) for lo, hi, temp, n0 in excluded if not temp or n - n0 < revisit]

    bar = tqdm(total=float(time_limit), desc=f"mission {sc.name} ({preset_name})", unit="s sim",
               disable=not progress, bar_format="{l_bar}{bar}| {n:.1f}/{total:.0f} s sim [{elapsed}] {postfix}")
    try:
        while status is None:
            # -- Algorithm 3.1 ---------------------------------------------------------------------------
            if len(goals) >= max_goals:
                status = "NO_REACHABLE_GOAL"
                log("max_goals")
                break
            tg = time.perf_counter()
            gm, d2 = _goal_map(world, [])  # the true explored set: MAPPED is Algorithm 3.1's rule on it
            goal, access = choose_goal(gm, d2, r, v, params, seen_free() if prefer_seen else None,
                                       excluded=active_exclusions(), divide_root=divide_root)
            prof["goals"] += time.perf_counter() - tg
            if goal.status & int(Status.MAPPED):
                status = "MAPPED"
                break
            if access == "excluded":  # every reachable qualifying partition is excluded
                waiting = [i for i, e in enumerate(excluded) if e[2] and int(explored.sum()) - e[3] < revisit]
                if waiting and int(explored.sum()) > n_readmit:  # the map grew since: try the stalled ones again
                    n_readmit = int(explored.sum())
                    for i in waiting:
                        excluded[i] = (*excluded[i][:3], -revisit)
                    log("readmit", partitions=len(waiting))
                    continue
                status = "NO_REACHABLE_GOAL"
                break
            if not ok(goal.status):
                status = "NO_REACHABLE_GOAL"
                break
            gp = np.asarray(goal.point, float)
            if camera.detected(explored, world.map, gp):
                exclude(goal, "goal voxel already explored")
                continue
            goals.append(gp)
            goal_t.append(t_sim)
            log("goal", point=gp.round(3).tolist(), partition=int(goal.partition), access=access)
            n_e0 = int(explored.sum())
            tp = time.perf_counter()
            bias = monitor(world, r, gp)
            planner = Replanner(world, r, gp, params, danger=bias.danger, throw=False, model=cost_model)
            planners.append(planner)
            path = planner.plan()
            prof["planner"] += time.perf_counter() - tp
            n_looks = n_scouts = 0
            # -- fly toward this goal ----------------------------------------------------------------------
            while status is None:
                if not ok(path.status):
                    exclude(goal, f"planner: {path.message}")
                    break
                pfull = np.asarray(path.waypoints, float)
                pw, cut = _cut(pfull, rows_m)
                safe = seen_safe(explored, occ, sc.map.voxel, SEEN_R, SEEN_Z, swept)
                pw, fcut = _frontier(pw, safe, world.map)
                replan = None
                if len(pw) < 2:  # nothing seen ahead: look along the path, scout level toward it, or give up
                    head = _heading(pfull, r)
                    yaw = float(np.asarray(quad.plant_read(plant, state.plant))[5])
                    leg = _scout(r, head, safe, world.host_field().d2, world.map, clear, SCOUT_M)
                    if head is not None and abs(_wrap(head - yaw)) > LOOK_TOL and n_looks < 2:
                        n_looks += 1
                        state, r, v = turn_to(state, r, head)
                        replan = "repair"
                    elif leg is not None and n_scouts < MAX_SCOUTS:
                        n_scouts += 1
                        log("scout", length=round(float(np.linalg.norm(leg[-1] - leg[0])), 3))
                        pw, fcut = leg, True
                    else:
                        exclude(goal, "no seen path ahead (unexplored space the camera cannot see)", True)
                        break
                if replan is None:
                    traj = traj_of(pw)
                    # turn in place first when the trajectory's first final yaw (3.12) is beyond TURN_TOL of
                    # the UAV's yaw: the yaw bound (3.34) |psi - psi_f| <= psi_max would make the MPC infeasible
                    state, r, v = turn_to(state, r, float(initial_state(params, traj, r0=r)[5]))
                    state = retarget(state, traj, world)
                    tw = np.asarray(traj.waypoints)[: int(traj.length)]
                while status is None and replan is None:
                    state, rec = fly_chunk(state)
                    x = np.asarray(rec.x[-1])
                    r, v = x[0:3], x[6:9]
                    bar.n = min(t_sim, float(time_limit))
                    bar.set_postfix_str(f"explored {100 * (explored & obs).sum() / max(obs.sum(), 1):.1f}%, "
                                        f"goals {len(goals)}", refresh=True)
                    if camera.detected(explored, world.map, gp):
                        reached = bool(np.isfinite(float(np.asarray(state.goal_time))))
                        n_det += 1
                        n_reach += int(reached)
                        log("detected", reached=reached, gain=int(explored.sum()) - n_e0)
                        if int(explored.sum()) - n_e0 < min_gain:
                            exclude(goal, f"detected with a gain < {min_gain} voxels")
                        replan = "goal"
                    elif bool(np.asarray(state.done)):  # n_infeas not-ok MPC steps: hover, then repair
                        n_hover += 1
                        log("hover_fallback")
                        yaw = float(np.asarray(quad.plant_read(plant, state.plant))[5])
                        state = retarget(state, hover(r), world, psi_f=yaw)  # hold the measured yaw
                        state, rec = fly_chunk(state)
                        r, v = np.asarray(rec.x[-1])[0:3], np.asarray(rec.x[-1])[6:9]
                        replan = "repair"
                    elif fcut or _blocked(world.host_field().d2, world.map,
                                          tw[min(int(np.asarray(state.s)) // int(params.guidance.n_t), len(tw) - 1):],
                                          clear):
                        replan = "repair"  # extend a frontier-cut trajectory as the camera sees more, or go round
                    elif cut and np.isfinite(float(np.asarray(state.goal_time))):
                        replan = "repair"
                if replan != "repair":
                    break
                n_replan += 1
                log("replan")
                if t_sim - goal_t[-1] > goal_timeout:
                    exclude(goal, f"not detected within {goal_timeout:g} s", True)
                    break
                tp = time.perf_counter()
                path = planner.update(world, start=r)  # the front door: D* Lite repair or a fresh A*
                bias = monitor(world, r, gp)
                if bias.active and ok(path.status):
                    path = planner.set_danger(bias.danger)
                prof["planner"] += time.perf_counter() - tp
    finally:
        bar.close()
    status = status or "NO_REACHABLE_GOAL"
    wall = time.perf_counter() - t_call
    cpu = time.process_time() - cpu0
    x = np.concatenate(xs_all) if xs_all else np.zeros((0, 12))
    t = np.concatenate(t_all) if t_all else np.zeros(0)
    if len(x):
        d_c, d_box = truth.distance_metrics(x[:, 0:3])
    else:
        d_c = d_box = np.zeros(0)
    speed = np.linalg.norm(x[:, 6:9], axis=1) if len(x) else np.zeros(0)
    d_w = layer_distance(occ, sc.map.origin, sc.map.voxel, x[:, 0:3]) if len(x) else np.zeros(0)
    d_w = d_w[np.isfinite(d_w)]
    d_k = distance_to_known_obstacles(x[:, 0:3], t, occ, explored_at, sc.map.origin, sc.map.voxel) if len(x) else \
        np.zeros(0)
    d_k = d_k[np.isfinite(d_k)]
    compile_s = max(chunk_wall[0] - float(np.median(chunk_wall[1:])), 0.0) if len(chunk_wall) > 1 else (
        chunk_wall[0] if chunk_wall else 0.0)
    f = lambda a, fn: float(fn(a)) if len(a) else float("nan")  # noqa: E731
    n_all = int(np.prod(shape))
    n_obs = int(obs.sum())
    veh = params.vehicle
    met = MissionMetrics(
        status=status, scenario=sc.name, preset="custom" if custom else preset_name, seed=int(seed),
        params_hash=params_hash(params), version=_version(),
        explored_of_observable=float((explored & obs).sum() / max(n_obs, 1)),
        explored_of_all=float(explored.sum() / n_all), unobservable_share=float(1 - n_obs / n_all),
        observable_voxels=n_obs, total_voxels=n_all, explored_voxels=int(explored.sum()),
        mission_time_s=float(t_sim), time_limit_s=float(time_limit),
        distance_flown_m=float(np.linalg.norm(np.diff(x[:, 0:3], axis=0), axis=1).sum()) if len(x) > 1 else 0.0,
        mean_distance_to_O_m=f(d_c, np.mean), std_distance_to_O_m=f(d_c, np.std),
        mean_distance_to_walls_m=f(d_w, np.mean), std_distance_to_walls_m=f(d_w, np.std),
        mean_distance_to_known_O_m=f(d_k, np.mean), std_distance_to_known_O_m=f(d_k, np.std),
        mean_speed_mps=f(speed, np.mean), std_speed_mps=f(speed, np.std),
        max_roll_deg=f(np.degrees(np.abs(x[:, 3])), np.max), max_pitch_deg=f(np.degrees(np.abs(x[:, 4])), np.max),
        roll_limit_deg=float(np.degrees(veh.phi_max)), pitch_limit_deg=float(np.degrees(veh.theta_max)),
        voxels_per_s=float((exp_n[-1] - exp_n[0]) / t_sim) if t_sim > 0 else float("nan"),
        goal_points=len(goals), goals_detected=n_det, goals_reached=n_reach, excluded_partitions=len(excluded),
        replans=n_replan, replan_choices=_choices(planners), hover_fallbacks=n_hover,
        not_ok_mpc_steps=int(np.asarray(state.n_not_ok)),
        mpc_steps=int(round(t_sim / dT)), min_clearance_m=f(d_box, np.min), uav_radius_m=float(veh.radius),
        collision=status == "COLLISION", compile_time_s=float(compile_s), wall_time_s=float(wall),
        cpu_time_s=float(cpu), real_time_factor=float(t_sim / max(wall - compile_s, 1e-9)),
        load_average=[round(a, 2) for a in os.getloadavg()],
        stage_wall_s={**{k: round(v, 3) for k, v in prof.items()},
                      "other_host": round(wall - sum(prof.values()), 3)},
    )  # fmt: skip
    arrays = dict(t=t, x=x, explored=explored, observable=obs, occupied=occ, origin=np.asarray(sc.map.origin, float),
                  voxel=np.asarray(sc.map.voxel, float), goals=np.asarray(goals).reshape(-1, 3),
                  goal_t=np.asarray(goal_t), explored_t=np.asarray(exp_t), explored_n=np.asarray(exp_n), d_O=d_c,
                  start=np.asarray(r0))
    mission = Mission(met, arrays, events)
    if animate and hist:
        arrays["explored_hist"] = np.stack([np.unpackbits(b, count=n_all).reshape(shape).astype(bool)
                                            for _, b in hist])
        arrays["explored_hist_t"] = np.array([t for t, _ in hist])
    out = None if out_dir is None else pathlib.Path(out_dir)

    def write_metrics():
        extra = {"profile": mission.profile} if mission.profile else {}
        (out / "metrics.json").write_text(json.dumps({**json.loads(met.to_json()), "events": events, **extra},
                                                     indent=2, sort_keys=True))

    if out is not None:  # written before the profile, which takes minutes (its compiles)
        out.mkdir(parents=True, exist_ok=True)
        write_metrics()
        np.savez_compressed(out / "mission.npz", **{k: v for k, v in arrays.items() if k != "explored_hist"})
        if plots:
            from sims import plots as plotmod

            plotmod.mission_plots(arrays, out, animate=animate)
    if profile and last_chunk:
        from sims.mission_profile import profile_stages

        ms_plan = [e["ms"] for p in planners for e in p.log if e["choice"] in ("repair", "fresh")]
        mission.profile = profile_stages(
            loop, last_chunk["state"], last_chunk["xs"], last_chunk["world"], last_chunk["explored"], occ,
            goals[-1] if goals else last_chunk["r"], last_chunk["r"], params, chunk=chunk, planner_ms=ms_plan,
            n_replans=n_replan + len(goals), n_goals=len(goals) + len(excluded), sim_s=t_sim)
        mission.profile["measured_real_time_factor"] = met.real_time_factor
        if out is not None:
            write_metrics()
            (out / "profile.json").write_text(json.dumps(mission.profile, indent=2, sort_keys=True))
    return mission
