"""Stage profile of a coverage mission (issue 16, item 4): every stage timed alone on recorded inputs.

:func:`profile_stages` takes what a mission recorded (its closed-loop state at the start of a late
chunk, that chunk's MPC-step states, the World and explored set of that time, the goal and the UAV
position) and times each stage as its own call, after one warm-up call (compile excluded), as the
median of ``repeats`` calls:

* per MPC step (dT): ``corridors`` (Bubble Bath at the measured r, v), ``mpc`` (the reference lookup
  and one ``controller.step``), ``physics`` (the n_sub plant steps of one interval, with the
  linearizing law and the mixer), each one jitted function of the recorded loop state;
* per chunk: ``camera`` (the chunk's frames, :func:`sims.camera.observe`) and ``map_update``
  (``World.update`` plus the host distance field);
* per replan / goal: ``planner`` (the Replanner's recorded CPU ms, median over the mission; one fresh
  A* on the recorded World when none was recorded) and ``goals`` (:func:`jaxguide.select_goal`).

The result's ``per_sim_s_ms`` charges each stage per simulated second (MPC steps per second, chunks per
second, and the mission's own counts of replans and goals per second); the largest is ``dominant``;
``predicted_real_time_factor`` = 1000 / (the sum), what a mission spending nothing but these stages
would reach.
"""

from __future__ import annotations

import statistics
import time

import jax
import numpy as np

__all__ = ["profile_stages"]


def _median_ms(fn, repeats: int) -> float:
    jax.block_until_ready(fn())  # warm-up: compile excluded
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        ts.append((time.perf_counter() - t0) * 1e3)
    return float(statistics.median(ts))


def profile_stages(loop, state, xs_chunk, world, explored, occupied, goal, r, params, *, chunk: int,
                   planner_ms=(), n_replans: int = 0, n_goals: int = 0, sim_s: float = 1.0,
                   repeats: int = 5) -> dict:
    """Time every stage alone (see the module docstring).

    Args:
        loop: the mission's :class:`sims.closed_loop.ClosedLoop`; state: its single-member LoopState at
            the start of a recorded chunk; xs_chunk: f[chunk, 12] that chunk's MPC-step states.
        world, explored, occupied: the World, the explored set and the true occupied set of that time.
        goal, r: f[3] the goal and the UAV position (m) then.  params: the mission's parameters.
        chunk: MPC steps per chunk.  planner_ms: the Replanner's measured CPU ms per call.
        n_replans, n_goals, sim_s: the mission's counts and simulated seconds (per-second charges).
        repeats: timed calls per stage (after one warm-up).

    Returns:
        dict: ``ms_per_call`` {stage: ms}, ``calls_per_sim_s`` {stage: calls}, ``per_sim_s_ms``
        {stage: ms per simulated second}, ``dominant`` (stage name), ``predicted_real_time_factor``.
    """
    from jaxguide import linearization
    from jaxguide.goals import select_goal
    from jaxguide.planning import astar
    from sims import camera
    from sims import closed_loop as cl
    from sims import quadcopter as quad
    from sims.references import reference_at

    plant, ctrl, corr = loop.plant, loop.controller, loop.corridors
    dtype = state.waypoints.dtype

    def chi_of(c):
        x = quad.plant_read(plant, c.plant).astype(dtype)
        return linearization.chi_of_state(jax.numpy.concatenate([x, c.delta]), c.params.vehicle)

    corridors = jax.jit(lambda c: cl._polytope(corr, c, chi_of(c)))
    poly = corridors(state)

    @jax.jit
    def mpc(c, P):
        ref, _, _ = reference_at(c.waypoints, c.length, c.world, c.s, c.psi_f, c.params)
        return ctrl.step(c.ctrl, chi_of(c), ref, P, c.params)

    @jax.jit
    def physics(c):
        return jax.lax.scan(lambda cc, _: cl._physics_step(plant, cc, dtype), c, None, length=c.n_sub)

    ms = {"corridors": _median_ms(lambda: corridors(state), repeats),
          "mpc": _median_ms(lambda: mpc(state, poly), repeats),
          "physics": _median_ms(lambda: physics(state), repeats)}
    cam = camera.Camera.of(params)
    fx, fv = cam.frames(np.asarray(xs_chunk), 0)
    m = world.map.replace(occupied=np.asarray(occupied), explored=np.asarray(explored))
    ms["camera"] = _median_ms(lambda: camera.observe(m, fx, params, valid=fv)[0], repeats)

    def update():
        w = world.update(explored_new=np.asarray(explored))
        return w.host_field().d2

    ms["map_update"] = _median_ms(update, max(1, repeats // 2))
    if len(planner_ms):
        ms["planner"] = float(np.median(np.asarray(planner_ms, float)))
    else:
        ms["planner"] = _median_ms(lambda: astar(world, r, goal, params, throw=False).cost, max(1, repeats // 2))
    hf = world.host_field()
    from jaxguide.voxels import make_map

    gm = make_map(np.asarray(hf.O), np.asarray(explored), origin=hf.origin, voxel=hf.voxel)
    ms["goals"] = _median_ms(lambda: select_goal(gm, r, np.zeros(3), params, d2=hf.d2).status,
                             max(1, repeats // 2))
    steps_per_s = 1.0 / float(params.guidance.dT)
    calls = {"corridors": steps_per_s, "mpc": steps_per_s, "physics": steps_per_s,
             "camera": steps_per_s / chunk, "map_update": steps_per_s / chunk,
             "planner": n_replans / max(sim_s, 1e-9), "goals": n_goals / max(sim_s, 1e-9)}
    per_s = {k: ms[k] * calls[k] for k in ms}
    total = sum(per_s.values())
    return {"ms_per_call": {k: round(v, 3) for k, v in ms.items()},
            "calls_per_sim_s": {k: round(v, 4) for k, v in calls.items()},
            "per_sim_s_ms": {k: round(v, 2) for k, v in per_s.items()},
            "dominant": max(per_s, key=per_s.get),
            "predicted_real_time_factor": round(1e3 / total, 4) if total > 0 else None,
            "repeats": repeats, "machine_load_average": [round(a, 2) for a in __import__("os").getloadavg()]}
