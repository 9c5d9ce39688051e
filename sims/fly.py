"""The first flight: planner -> corridors -> MPC -> MJX on a built-in map (``jaxguide fly``).

The scenario's map is taken as fully explored (the camera and online replanning come with the
mission); LPA* plans a tactical path from start to goal; the closed loop of :mod:`sims.rollout`
flies it with the MPC, a Bubble Bath polytope built at every MPC step from the measured position
and velocity, the attitude and thrust limits, and holds at the goal.  The flight runs in jitted
chunks under a progress bar and writes ``trajectory.npz``, ``metrics.json`` and plots.  On the full
office the default route is :data:`sims.scenarios.OFFICE_BAY_ROUTE` (a hop across the high bay where the
tactical and reckless presets plan differently, issue 8); elsewhere the scenario's suggested start/goal.

Metrics (SPEC, Simulation): distance to O = exact distance from the position to the nearest O voxel
centre, sampled at every physics step (time-weighted mean and std); min clearance = distance to the
nearest O voxel *box*; the goal is reached when ||r - goal|| <= 0.1 m and |v| <= 0.1 m/s (flight time
= first such time); MPC solve statistics from re-solving the recorded MPC inputs after the flight; MPC
step health by the one truth test :func:`jaxguide.status.ok`: ok and not-ok step counts and the failure
bits of the not-ok steps by name (``mpc_failure_bits``; ``infeasible_mpc_steps`` counts PRIMAL_INFEASIBLE).
"""

from __future__ import annotations

import dataclasses
import json
import math
import pathlib
import time
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np
from scipy.spatial import cKDTree

from jaxguide import mpc as mpc_mod
from jaxguide import voxels
from jaxguide.linearization import chi_of_state
from jaxguide.params import ParameterError, Params, preset, validate
from jaxguide.planning import lpastar
from jaxguide.status import Status, describe, failures, ok
from sims import quadcopter as quad
from sims import rollout as ro
from sims import scenarios


class FlightError(ValueError):
    """A flight cannot be set up (unknown scenario, start/goal in an obstacle, unreachable goal...)."""


@dataclass
class Flight:
    """What :func:`fly` returns: the metrics, the arrays written to trajectory.npz, and the paths."""

    metrics: dict
    trajectory: dict
    out_dir: pathlib.Path | None


def _obstacle_tree(vm: voxels.VoxelMap):
    O = np.asarray(voxels.obstacles(vm))
    idx = np.argwhere(O)
    centres = np.asarray(vm.origin) + idx * np.asarray(vm.voxel)
    return cKDTree(centres) if len(centres) else None, centres


def distance_metrics(positions, vm: voxels.VoxelMap):
    """Exact distances from positions[T, 3] to O: (to the nearest voxel centre [T], to the nearest voxel box [T])."""
    tree, centres = _obstacle_tree(vm)
    if tree is None:
        inf = np.full(len(positions), np.inf)
        return inf, inf
    d_c, _ = tree.query(positions)
    half = 0.5 * np.asarray(vm.voxel)
    # the nearest box is among the boxes whose centres lie within d_c + half-diagonal
    rad = d_c + np.linalg.norm(half) + 1e-9
    d_box = np.empty(len(positions))
    for n, (p, r) in enumerate(zip(positions, rad, strict=True)):
        cand = centres[tree.query_ball_point(p, r)]
        q = np.maximum(np.abs(cand - p) - half, 0.0)
        d_box[n] = np.sqrt((q * q).sum(1)).min()
    return d_c, d_box


def _default_steps(params: Params, path_len: int) -> int:
    g = params.guidance
    # the nominal schedule (n_t dT per waypoint) plus time to settle and the 2 s hold at the goal
    return int(g.n_t * max(path_len - 1, 1) + math.ceil(12.0 / float(g.dT)))


def plan(vm: voxels.VoxelMap, start, goal, params: Params):
    """LPA* on the map; named errors for start/goal problems and unreachable goals."""
    from jaxguide.planning import PlanningError

    try:
        return lpastar(vm, np.asarray(start, float), np.asarray(goal, float), params)
    except PlanningError as e:
        raise FlightError(str(e)) from e


@jax.jit
def _mpc_inputs(problem, xa, s, psi_prev):
    return ro.mpc_arguments(problem, chi_of_state(xa, problem.params.vehicle), s, psi_prev)[0]


_mpc_step_jit = jax.jit(mpc_mod.mpc_step)


def resolve_mpc_inputs(problem, records, params: Params, max_steps: int = 300):
    """Re-solve the recorded MPC inputs in sequence (same prev chain); returns (iterations, times_ms).

    ``problem.params`` builds the inputs (as in the flight), ``params`` solves them.  Module-level jits:
    flights with equal shapes (e.g. both presets on one map) compile once.
    """
    n = min(len(records["t"]), max_steps)
    step, args_fn = _mpc_step_jit, _mpc_inputs
    prev = mpc_mod.hover_prev(params)
    iters, times = [], []
    for s in range(n):
        xa = jnp.concatenate([jnp.asarray(records["x"][s]), jnp.asarray(records["delta"][s])])
        psi_prev = jnp.asarray(records["psi_f_prev"][s])
        # the polytope is rebuilt from chi0 exactly as in the flight (deterministic)
        inp = args_fn(problem, xa, jnp.int32(s), psi_prev)
        args = (inp.chi0, inp.i, inp.waypoints, inp.waypoint_mask, inp.F, inp.f, inp.plane_mask, inp.r_O,
                inp.r_O_mask, inp.d_term, inp.psi_f, prev, params)
        t0 = time.perf_counter()
        out = step(*args)
        jax.block_until_ready(out.lam)
        times.append((time.perf_counter() - t0) * 1e3)
        iters.append(int(out.iterations))
        prev = dataclasses.replace(out, qp=None)  # the carried prev keeps hover_prev's structure
    # the first call compiles: drop it from the timing statistics
    return np.array(iters), np.array(times[1:] if len(times) > 1 else times)


def default_route(scenario: str, small: bool = False, sc: scenarios.Scenario | None = None):
    """The default (start, goal) of ``jaxguide fly`` (m): the office's bay route, else the scenario's own.

    On the full office the default is :data:`sims.scenarios.OFFICE_BAY_ROUTE`, a 7 m hop across the high
    bay at mid-height, where the chapter's presets differ (the tactical planner dives to the floor, the
    reckless one flies straight); the small office and the other scenarios use their suggested start/goal.
    """
    if scenario == "office" and not small:
        return tuple(np.array(p, float) for p in scenarios.OFFICE_BAY_ROUTE)
    sc = scenarios.get(scenario, small=small) if sc is None else sc
    return np.asarray(sc.start, float), np.asarray(sc.goal, float)


def _pad_path(wps, multiple: int = 64):
    """Pad waypoints to a multiple of rows (the last one repeated; masked by path_len): equal shapes, one compile."""
    n = len(wps)
    L = multiple * math.ceil(n / multiple)
    return np.concatenate([wps, np.repeat(wps[-1:], L - n, axis=0)]), n


def fly(scenario="office", preset_name: str = "tactical", start=None, goal=None, out_dir="jaxguide_out",
        small: bool = False, max_steps: int | None = None, chunk: int = 40, progress: bool = True,
        polytopes: str = "bubble_bath", params: Params | None = None, plots: bool = True,
        resolve_steps: int = 300) -> Flight:
    """Fly a tactical path on a built-in scenario closed-loop in MJX with the MPC.

    Args:
        scenario: "office" (default), "building", "house" or "random", or a
            :class:`sims.scenarios.Scenario` (e.g. :func:`sims.scenarios.high_bay`).
        preset_name: "tactical" or "reckless" (ignored when ``params`` is given).
        start, goal: f[3] (m); default :func:`default_route` (full office: the bay route
            :data:`sims.scenarios.OFFICE_BAY_ROUTE`; otherwise the scenario's own).
        out_dir: output folder (None: write nothing).
        small: the scenario's small variant (tests, quick looks).
        max_steps: MPC steps before the time limit (default: nominal schedule + 12 s), rounded up to
            whole chunks (every chunk has the same static length: one compile).
        chunk: MPC steps per jitted chunk (progress granularity).
        polytopes: "bubble_bath" (built at every MPC step from the measured r, v) or "box".
        resolve_steps: MPC steps re-solved after the flight for the solve-time statistics (0: none;
            then the iteration statistics come from the flight and the solve times are None).
    Returns:
        :class:`Flight`.
    Raises:
        FlightError: unknown scenario, start or goal outside the map or in an obstacle, unreachable goal.
    """
    from tqdm.auto import tqdm

    if isinstance(scenario, scenarios.Scenario):
        sc, scenario = scenario, scenario.name
    elif scenario not in ("office", "building", "house", "random"):
        raise FlightError(f"unknown scenario {scenario!r}; choose one of office, building, house, random")
    else:
        sc = None
    if polytopes not in ("bubble_bath", "box"):
        raise FlightError(f"polytopes must be 'bubble_bath' or 'box', got {polytopes!r}")
    try:
        params = validate(params if params is not None else preset(preset_name))
    except ParameterError as e:
        raise FlightError(str(e)) from e
    if sc is None:
        sc = scenarios.get(scenario, small=small)
        d_start, d_goal = default_route(scenario, small, sc)
    else:
        d_start, d_goal = np.asarray(sc.start, float), np.asarray(sc.goal, float)
    vm = sc.map.replace(explored=np.ones_like(np.asarray(sc.map.occupied)))  # taken as fully explored
    start = np.asarray(d_start if start is None else start, float)
    goal = np.asarray(d_goal if goal is None else goal, float)
    for name, p in (("start", start), ("goal", goal)):
        if p.shape != (3,) or not np.all(np.isfinite(p)):
            raise FlightError(f"{name} must be 3 finite coordinates (m), got {p}")
    path = plan(vm, start, goal, params)
    wps = np.asarray(path.waypoints, float)
    world = ro.world_of_map(vm)
    poly = ro.bubble_bath_source(vm, params) if polytopes == "bubble_bath" else None
    padded, n_wps = _pad_path(wps)
    problem = ro.make_problem(params, padded, n_wps, world=world, goal_hold=2.0, polytope_source=poly)
    plant = quad.mjx_plant(params.vehicle)
    ctrl = ro.mpc_controller()
    x0 = ro.initial_state(params, padded, n_wps, r0=start)
    carry = ro.init_carry(problem, x0, plant, ctrl)
    chunk_fn = ro.make_chunk(plant, problem, ctrl, record_physics=True)
    n_total = int(max_steps or _default_steps(params, len(wps)))
    n_total = chunk * math.ceil(n_total / chunk)
    recs = []
    t_wall = time.perf_counter()
    done_steps = 0
    with tqdm(total=n_total, desc=f"fly {scenario} ({preset_name})", unit="MPC step", disable=not progress) as bar:
        while done_steps < n_total:
            n = chunk
            carry, rec = chunk_fn(carry, n)
            rec = jax.tree_util.tree_map(np.asarray, rec)
            recs.append(rec)
            done_steps += n
            bar.update(n)
            if bool(carry.done):
                break
    wall = time.perf_counter() - t_wall
    rec = {k: np.concatenate([getattr(r, k) for r in recs]) for k in recs[0]._fields if getattr(recs[0], k) is not None}
    if rec["done"].any():  # drop the frozen steps after the member is done (end of the hold at the goal)
        n_keep = int(np.argmax(rec["done"])) + 1
        rec = {k: v[:n_keep] for k, v in rec.items()}
    rec["psi_f_prev"] = np.concatenate([[float(x0[5])], rec["psi_f"][:-1]]) if len(rec["psi_f"]) else rec["psi_f"]
    traj = _trajectory(rec, plant, wps, start, goal)
    metrics = _metrics(traj, rec, vm, params, carry, wall, path)
    if resolve_steps > 0:
        iters, times = resolve_mpc_inputs(problem, rec, params, max_steps=resolve_steps)
        metrics.update(
            mpc_iterations_mean=float(iters.mean()), mpc_iterations_max=int(iters.max()),
            mpc_solve_ms_median=float(np.median(times)), mpc_solve_ms_p95=float(np.percentile(times, 95)),
            mpc_resolved_steps=int(len(iters)),
        )
    else:  # no re-solve: the in-flight iteration counts only
        it = rec["ctrl_iterations"]
        metrics.update(mpc_iterations_mean=float(it.mean()), mpc_iterations_max=int(it.max()),
                       mpc_solve_ms_median=None, mpc_solve_ms_p95=None, mpc_resolved_steps=0)
    metrics.update(scenario=scenario, preset=preset_name, small=small, polytopes=polytopes,
                   explored="fully explored (camera and online replanning come with the mission)")
    if out_dir is not None:
        out = pathlib.Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(out / "trajectory.npz", **traj)
        (out / "metrics.json").write_text(json.dumps(metrics, indent=2, sort_keys=True))
        if plots:
            from sims import plots as plotmod

            plotmod.flight_plots(vm, traj, out)
    return Flight(metrics, traj, pathlib.Path(out_dir) if out_dir is not None else None)


def _trajectory(rec, plant, wps, start, goal):
    h = float(np.asarray(plant.h))
    px = rec["phys_x"].reshape(-1, 12)
    pT = rec["phys_thrust"].reshape(-1, 4)
    n = len(px)
    return {
        "t": h * np.arange(1, n + 1), "x": px, "thrust": pT, "path": wps, "start": start, "goal": goal,
        "mpc_t": rec["t"], "mpc_status": rec["ctrl_status"], "h": np.array(h),
    }


def mpc_health(ctrl_status) -> dict:
    """MPC step health from the recorded controller status words: ok / not-ok counts (jaxguide.status.ok)
    and, for the not-ok steps, how many carry each failure bit (by name)."""
    st = [int(s) for s in np.asarray(ctrl_status).ravel()]
    bits: dict[str, int] = {}
    for s in st:
        # a word without SOLVED and without a failure bit is not ok either: count it by that name
        for name in failures(s) or ([] if ok(s) else ["NOT_SOLVED"]):
            bits[name] = bits.get(name, 0) + 1
    n_ok = sum(ok(s) for s in st)
    return {"ok_mpc_steps": n_ok, "not_ok_mpc_steps": len(st) - n_ok, "mpc_failure_bits": dict(sorted(bits.items()))}


def _metrics(traj, rec, vm, params, carry, wall, path):
    x, T, t = traj["x"], traj["thrust"], traj["t"]
    h = float(traj["h"])
    r = x[:, 0:3]
    d_c, d_box = distance_metrics(r, vm)
    speed = np.linalg.norm(x[:, 6:9], axis=1)
    goal_time = float(np.asarray(carry.goal_time))
    status = int(np.asarray(carry.status))
    flown = float(np.linalg.norm(np.diff(np.concatenate([x[:1, 0:3], r]), axis=0), axis=1).sum())
    v = params.vehicle
    health = mpc_health(rec["ctrl_status"])
    return {
        "reached_goal": bool(np.isfinite(goal_time)),
        "flight_time_s": goal_time if np.isfinite(goal_time) else None,
        "simulated_time_s": float(t[-1]) if len(t) else 0.0,
        "distance_flown_m": flown,
        "path_length_m": float(np.linalg.norm(np.diff(traj["path"], axis=0), axis=1).sum()),
        "path_waypoints": int(len(traj["path"])),
        "path_cost": float(path.cost),
        "mean_distance_to_O_m": float(np.mean(d_c)),
        "std_distance_to_O_m": float(np.std(d_c)),
        "min_clearance_m": float(np.min(d_box)),
        "uav_radius_m": float(v.radius),
        "collision": bool(np.min(d_box) <= float(v.radius)),
        "mean_speed_mps": float(np.mean(speed)),
        "max_speed_mps": float(np.max(speed)),
        "max_roll_deg": float(np.degrees(np.max(np.abs(x[:, 3])))),
        "max_pitch_deg": float(np.degrees(np.max(np.abs(x[:, 4])))),
        "roll_limit_deg": float(np.degrees(v.phi_max)),
        "pitch_limit_deg": float(np.degrees(v.theta_max)),
        "rotor_thrust_min_N": float(T.min()),
        "rotor_thrust_max_N": float(T.max()),
        "rotor_thrust_range_allowed_N": [float(v.T_min), float(v.T_max)],
        "clamped_physics_steps": int(np.asarray(carry.n_clamped)),
        "infeasible_mpc_steps": int(np.asarray(carry.n_infeas)),  # PRIMAL_INFEASIBLE steps
        **health,  # ok_mpc_steps, not_ok_mpc_steps, mpc_failure_bits
        "mpc_steps": int(len(rec["t"])),
        "physics_steps": int(len(t)),
        "physics_step_s": h,
        "final_status": describe(status),
        "diverged": bool(status & int(Status.DIVERGED)),
        "wall_time_s": float(wall),
    }
