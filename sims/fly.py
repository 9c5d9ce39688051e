"""The first flight: World -> planner -> trajectory -> closed loop -> Metrics on a built-in map (``jaxguide fly``).

The scenario's map is taken as fully explored (the camera and online replanning come with the
mission); LPA* plans a tactical path from start to goal on the :class:`jaxguide.World`;
:func:`jaxguide.schedule` resamples it at the nominal speed; the closed loop of :mod:`sims.closed_loop`
flies it with the MPC (warm-started from step to step), a Bubble Bath polytope built at every MPC step
from the measured position and velocity, the attitude and thrust limits, and holds at the goal.  The
flight runs in jitted chunks under a progress bar and writes ``trajectory.npz``, ``metrics.json`` and
plots.  On the full office the default route is :data:`sims.scenarios.OFFICE_BAY_ROUTE` (a hop across
the high bay where the tactical and reckless presets plan differently, issue 8); elsewhere the
scenario's suggested start/goal.

Metrics: :class:`sims.metrics.Metrics` (typed) plus the flight's own facts (path, trajectory, timing:
``loop_ms_per_mpc_step`` is the wall time of the chunks after the first, which compiles, per MPC step;
``time_to_first_chunk_s`` runs from the call to the end of the first chunk, compile included).
"""

from __future__ import annotations

import json
import math
import pathlib
import time
from dataclasses import dataclass

import jax
import numpy as np

from jaxguide.mpc import MPC
from jaxguide.params import ParameterError, Params, preset, validate
from jaxguide.planning import lpastar
from jaxguide.trajectory import schedule
from jaxguide.world import World
from sims import quadcopter as quad
from sims import scenarios
from sims.closed_loop import ClosedLoop, initial_state
from sims.metrics import Metrics


class FlightError(ValueError):
    """A flight cannot be set up (unknown scenario, start/goal in an obstacle, unreachable goal...)."""


@dataclass
class Flight:
    """What :func:`fly` returns: the metrics, the flight's facts, the arrays of trajectory.npz, the folder."""

    metrics: Metrics
    info: dict
    trajectory: dict
    out_dir: pathlib.Path | None

    def to_dict(self) -> dict:
        """metrics.json's content: the metrics and the flight's facts."""
        return {**json.loads(self.metrics.to_json()), **self.info}


def _default_steps(params: Params, traj_len: int) -> int:
    g = params.guidance
    # the schedule (n_t dT per trajectory row) plus time to settle and the 2 s hold at the goal
    return int(g.n_t * max(traj_len - 1, 1) + math.ceil(12.0 / float(g.dT)))


def plan(world: World, start, goal, params: Params):
    """LPA* on the world; named errors for start/goal problems and unreachable goals."""
    from jaxguide.planning import PlanningError

    try:
        return lpastar(world, np.asarray(start, float), np.asarray(goal, float), params)
    except PlanningError as e:
        raise FlightError(str(e)) from e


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


def _rows(n: int, multiple: int = 64) -> int:
    """Trajectory rows padded to a multiple (equal shapes across flights: one compile)."""
    return multiple * math.ceil(n / multiple)



def fly(scenario="office", preset_name: str = "tactical", start=None, goal=None, out_dir="jaxguide_out",
        small: bool = False, max_steps: int | None = None, chunk: int = 40, progress: bool = True,
        polytopes: str = "bubble_bath", params: Params | None = None, plots: bool = True,
        mpc: MPC | None = None) -> Flight:
    """Fly a tactical path on a built-in scenario closed-loop in MJX with the MPC.

    Args:
        scenario: "office" (default), "building", "house" or "random", or a
            :class:`sims.scenarios.Scenario` (e.g. :func:`sims.scenarios.high_bay`).
        preset_name: "tactical" or "reckless" (ignored when ``params`` is given).
        start, goal: f[3] (m); default :func:`default_route` (full office: the bay route
            :data:`sims.scenarios.OFFICE_BAY_ROUTE`; otherwise the scenario's own).
        out_dir: output folder (None: write nothing).
        small: the scenario's small variant (tests, quick looks).
        max_steps: MPC steps before the time limit (default: the trajectory's schedule + 12 s), rounded
            up to whole chunks (every chunk has the same static length: one compile).
        chunk: MPC steps per jitted chunk (progress granularity).
        polytopes: "bubble_bath" (built at every MPC step from the measured r, v) or "box".
        params: parameters (default the preset's).
        mpc: the controller (default ``jaxguide.MPC()``: warm-started; ``MPC(warm_start=False)`` for cold
            starts).
    Returns:
        :class:`Flight`.
    Raises:
        FlightError: unknown scenario, start or goal outside the map or in an obstacle, unreachable goal.
    """
    from tqdm.auto import tqdm

    t_call = time.perf_counter()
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
    world = World.from_map(vm, params)
    path = plan(world, start, goal, params)
    traj = schedule(path, params)
    traj = schedule(path, params, max_len=_rows(int(traj.max_len)))  # padded: one compile for equal shapes
    n_traj = int(traj.length)
    mpc = MPC() if mpc is None else mpc
    plant = quad.mjx_plant(params.vehicle)
    loop = ClosedLoop(plant, mpc, corridors=polytopes, record_physics=True)
    x0 = initial_state(params, traj, r0=start)
    state = loop.reset(params, x0, traj, world, goal_hold=2.0)
    n_total = int(max_steps or _default_steps(params, n_traj))
    n_total = chunk * math.ceil(n_total / chunk)
    recs, chunk_s = [], []
    t_first = None
    t_wall = time.perf_counter()
    done_steps = 0
    with tqdm(total=n_total, desc=f"fly {scenario} ({preset_name})", unit="MPC step", disable=not progress) as bar:
        while done_steps < n_total:
            t0 = time.perf_counter()
            state, rec = loop.run(state, chunk)
            rec = jax.tree_util.tree_map(np.asarray, rec)
            chunk_s.append(time.perf_counter() - t0)
            t_first = t_first or time.perf_counter() - t_call
            recs.append(rec)
            done_steps += chunk
            bar.update(chunk)
            if bool(state.done):
                break
    wall = time.perf_counter() - t_wall
    rec = jax.tree_util.tree_map(lambda *a: np.concatenate(a), *recs)
    h = float(np.asarray(plant.h))
    metrics = Metrics.of(rec, world, params, state, h)
    act = rec.active.astype(bool)
    # per-step loop time: chunks after the first (which compiles), per active MPC step
    later = [(t, int(r.active.sum())) for t, r in zip(chunk_s[1:], recs[1:], strict=True) if r.active.any()]
    loop_ms = 1e3 * sum(t for t, _ in later) / max(sum(n for _, n in later), 1) if later else None
    info = {
        "scenario": scenario, "preset": preset_name, "small": small, "polytopes": polytopes,
        "explored": "fully explored (camera and online replanning come with the mission)",
        "path_waypoints": int(len(path)), "path_cost": float(path.cost),
        "path_length_m": float(np.linalg.norm(np.diff(np.asarray(path.waypoints), axis=0), axis=1).sum()),
        "trajectory_rows": n_traj, "nominal_speed_mps": float(params.guidance.nominal_speed),
        "mpc": {"max_iter": mpc.max_iter, "tol": mpc.tol, "warm_start": mpc.warm_start},
        "loop_ms_per_mpc_step": loop_ms, "time_to_first_chunk_s": float(t_first or 0.0),
        "wall_time_s": float(wall),
    }  # fmt: skip
    traj_out = {
        "t": h * np.arange(1, int(act.sum()) * rec.phys_x.shape[1] + 1), "x": rec.phys_x[act].reshape(-1, 12),
        "thrust": rec.phys_thrust[act].reshape(-1, 4), "path": np.asarray(path.waypoints),
        "trajectory": np.asarray(traj.waypoints)[:n_traj], "trajectory_s": np.asarray(traj.arclength)[:n_traj],
        "start": start, "goal": goal, "mpc_t": rec.t[act],
        "mpc_status": rec.ctrl_status[act], "mpc_iterations": rec.ctrl_iterations[act], "h": np.array(h),
    }  # fmt: skip
    flight = Flight(metrics, info, traj_out, pathlib.Path(out_dir) if out_dir is not None else None)
    if out_dir is not None:
        out = pathlib.Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(out / "trajectory.npz", **traj_out)
        (out / "metrics.json").write_text(json.dumps(flight.to_dict(), indent=2, sort_keys=True))
        if plots:
            from sims import plots as plotmod

            plotmod.flight_plots(vm, traj_out, out)
    return flight
