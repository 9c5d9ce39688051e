"""Flight metrics of one closed-loop member, typed (SPEC, Simulation).

Distance to O is the exact distance from the position to the nearest O voxel centre and clearance the
exact distance to the nearest O voxel *box* (``jaxguide.World.distance_metrics``), sampled at every
physics step when the records hold the physics-rate states (``ClosedLoop(record_physics=True)``), else
at every MPC step; means and standard deviations are time-weighted (uniform samples).  Only the steps
where the member was active count (after DONE its state is frozen).  MPC step health uses the one
truth test :func:`jaxguide.ok`: ok and not-ok counts and, for the not-ok steps, how many carry each
failure bit (``mpc_failure_bits``; ``infeasible_mpc_steps`` counts PRIMAL_INFEASIBLE).
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass

import numpy as np

from jaxguide.params import Params
from jaxguide.status import Status, describe, failures, ok


def mpc_health(ctrl_status) -> dict:
    """ok / not-ok counts of controller status words and, for the not-ok ones, the count per failure bit."""
    st = [int(s) for s in np.asarray(ctrl_status).ravel()]
    bits: dict[str, int] = {}
    for s in st:
        # a word without SOLVED and without a failure bit is not ok either: count it by that name
        for name in failures(s) or ([] if ok(s) else ["NOT_SOLVED"]):
            bits[name] = bits.get(name, 0) + 1
    n_ok = sum(ok(s) for s in st)
    return {"ok_mpc_steps": n_ok, "not_ok_mpc_steps": len(st) - n_ok, "mpc_failure_bits": dict(sorted(bits.items()))}


@dataclass(frozen=True)
class Metrics:
    """What one flight did (SI units; angles in degrees).  Build with :meth:`of`; write with :meth:`to_json`."""

    reached_goal: bool
    flight_time_s: float | None  #: first time the goal criterion held (None if never)
    simulated_time_s: float
    distance_flown_m: float
    mean_distance_to_O_m: float
    std_distance_to_O_m: float
    min_clearance_m: float  #: to the nearest O voxel box
    uav_radius_m: float
    collision: bool  #: min clearance <= UAV radius
    mean_speed_mps: float
    max_speed_mps: float
    max_roll_deg: float
    max_pitch_deg: float
    roll_limit_deg: float
    pitch_limit_deg: float
    rotor_thrust_min_N: float
    rotor_thrust_max_N: float
    rotor_thrust_range_allowed_N: tuple
    clamped_physics_steps: int
    infeasible_mpc_steps: int  #: PRIMAL_INFEASIBLE steps
    ok_mpc_steps: int
    not_ok_mpc_steps: int
    mpc_failure_bits: dict
    mpc_steps: int
    physics_steps: int
    physics_step_s: float
    mpc_iterations_mean: float
    mpc_iterations_max: int
    warm_started_mpc_steps: int
    final_status: str
    diverged: bool

    @classmethod
    def of(cls, records, world, params: Params, state, h: float) -> Metrics:
        """Metrics of one member from its records (leading axis: MPC steps, chunks concatenated), its
        ``jaxguide.World`` (None: distances are NaN), its parameters, its final ``LoopState`` and the
        physics step h (s, ``plant.h``)."""
        rec = {k: np.asarray(v) for k, v in records._asdict().items() if v is not None}
        if rec["t"].ndim != 1:
            raise ValueError("Metrics.of takes one member's records (leading axis: MPC steps); index a batch first")
        act = rec["active"].astype(bool)
        h = float(h)
        if "phys_x" in rec:
            x = rec["phys_x"][act].reshape(-1, 12)
            T = rec["phys_thrust"][act].reshape(-1, 4)
        else:
            x = rec["x"][act]
            T = np.concatenate([rec["thrust_min"][act], rec["thrust_max"][act]])
        r = x[:, 0:3]
        if world is not None and len(r):
            d_c, d_box = world.distance_metrics(r)
        else:
            d_c = d_box = np.full(len(r), np.nan)
        speed = np.linalg.norm(x[:, 6:9], axis=1)
        goal_time = float(np.asarray(state.goal_time))
        status = int(np.asarray(state.status))
        v = params.vehicle
        its = rec["ctrl_iterations"][act]
        empty = not len(r)
        mx = lambda a, f=np.max: float(f(a)) if len(a) else float("nan")
        return cls(
            reached_goal=bool(np.isfinite(goal_time)),
            flight_time_s=goal_time if np.isfinite(goal_time) else None,
            simulated_time_s=float(np.asarray(state.n_phys)) * h,
            distance_flown_m=0.0 if empty else float(np.linalg.norm(np.diff(r, axis=0), axis=1).sum()),
            mean_distance_to_O_m=mx(d_c, np.mean), std_distance_to_O_m=mx(d_c, np.std),
            min_clearance_m=mx(d_box, np.min), uav_radius_m=float(v.radius),
            collision=bool(len(d_box) and np.nanmin(d_box, initial=np.inf) <= float(v.radius)),
            mean_speed_mps=mx(speed, np.mean), max_speed_mps=mx(speed),
            max_roll_deg=mx(np.degrees(np.abs(x[:, 3]))), max_pitch_deg=mx(np.degrees(np.abs(x[:, 4]))),
            roll_limit_deg=float(np.degrees(v.phi_max)), pitch_limit_deg=float(np.degrees(v.theta_max)),
            rotor_thrust_min_N=mx(T, np.min), rotor_thrust_max_N=mx(T),
            rotor_thrust_range_allowed_N=(float(v.T_min), float(v.T_max)),
            clamped_physics_steps=int(np.asarray(state.n_clamped)),
            infeasible_mpc_steps=int(np.asarray(state.n_infeas)),
            **mpc_health(rec["ctrl_status"][act]),
            mpc_steps=int(act.sum()), physics_steps=int(np.asarray(state.n_phys)), physics_step_s=h,
            mpc_iterations_mean=mx(its, np.mean), mpc_iterations_max=int(its.max()) if len(its) else 0,
            warm_started_mpc_steps=int(rec["warm_started"][act].sum()),
            final_status=describe(status), diverged=bool(status & int(Status.DIVERGED)),
        )  # fmt: skip

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["rotor_thrust_range_allowed_N"] = list(self.rotor_thrust_range_allowed_N)
        return d

    def to_json(self, **kw) -> str:
        """JSON text (NaN and inf written as null)."""
        clean = {k: (None if isinstance(v, float) and not np.isfinite(v) else v) for k, v in self.to_dict().items()}
        return json.dumps(clean, **kw)


__all__ = ["Metrics", "mpc_health"]


def distance_to_known_obstacles(points, t, occupied, explored_at, origin, voxel) -> np.ndarray:
    """float64[T]: distance (m) from each position to O as it was known at its time (Remark 3.1).

    O(t) = occupied AND explored by time t: the obstacle set the guidance system itself sees, which grows
    over a mission, unlike the true occupied set of :meth:`jaxguide.World.distance_metrics`.  This is
    the chapter's "distance from the obstacles' set O" (Sect. 3.5) read with O's own definition.

    points f[T, 3] (m) at times t f[T] (s, non-decreasing); occupied bool[X, Y, Z] (the true map);
    explored_at f[X, Y, Z]: the time (s) each voxel was first explored, inf if never; origin, voxel (m;
    voxel a scalar or [3]).  Distances are to voxel centres, exact (a KD-tree of O(t) per distinct
    known-set, rebuilt only when O grew); inf while O(t) is empty.
    """
    p = np.asarray(points, float).reshape(-1, 3)
    t = np.asarray(t, float).ravel()
    occ = np.asarray(occupied, bool)
    te = np.asarray(explored_at, float)
    if len(t) != len(p) or te.shape != occ.shape:
        raise ValueError(f"points [{len(p)}, 3] need t [{len(p)}] (got {len(t)}); explored_at must have the "
                         f"map's shape {occ.shape} (got {te.shape})")
    if len(t) > 1 and np.any(np.diff(t) < 0):
        raise ValueError("t must be non-decreasing")
    from scipy.spatial import cKDTree

    idx = np.argwhere(occ & np.isfinite(te))
    when = te[tuple(idx.T)]
    order = np.argsort(when, kind="stable")
    idx, when = idx[order], when[order]
    # VoxelMap's convention: origin is the centre of voxel (0, 0, 0) (jaxguide.voxels.world_to_index)
    centres = np.asarray(origin, float) + idx * np.broadcast_to(np.asarray(voxel, float), (3,))
    # n_known[i]: how many O voxels were known at t[i]; samples with the same count share one tree
    n_known = np.searchsorted(when, t, side="right")
    out = np.full(len(p), np.inf)
    bounds = np.flatnonzero(np.diff(n_known)) + 1
    for lo, hi in zip(np.r_[0, bounds], np.r_[bounds, len(p)], strict=True):
        k = n_known[lo]
        if k:
            out[lo:hi] = cKDTree(centres[:k]).query(p[lo:hi])[0]
    return out
