"""Objectives of a sweep, computed from one member's rollout records (smaller is better for all).

Each :class:`Objective` has a host function ``fn(records, metrics, case, params) -> float`` over one
member's NumPy records (:class:`sims.closed_loop.Records`, leading axis MPC steps) and its
:class:`sims.metrics.Metrics`; ``differentiable`` says whether a JAX version (``jax_fn(records,
traj_waypoints, params, world=None)``, traced, for gradient tuning through the closed loop) exists:

=================  ====  ==================================================================  ==============
name               unit  definition                                                          differentiable
=================  ====  ==================================================================  ==============
exposure           m     time-weighted mean distance to the nearest O voxel centre           yes (site of r's voxel)
tracking           m     RMS distance from r to the trajectory polyline (active steps)       yes
time_to_goal       s     first time at the goal (metrics), else simulated time + penalty s   no (discrete event)
effort             N^2   mean squared deviation of the rotor commands from hover m g / 4     yes
attitude_margin    rad   -(min over steps of tilt limit - max tilt): negative = margin left  no (max)
thrust_margin      N     -(min margin of the rotor commands to [T_min, T_max])               no (min)
clearance_margin   m     -(min clearance - UAV radius)                                        no (min)
=================  ====  ==================================================================  ==============

A rollout that diverged or collided gets ``FAIL_PENALTY`` added to every objective (finite, so ANOVA
and S/N ratios stay defined).  :func:`weighted` sums named objectives with weights.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

FAIL_PENALTY = 100.0  #: added to every objective of a diverged or colliding rollout
TIME_PENALTY = 10.0  #: seconds added to the simulated time when the goal is not reached


@dataclass(frozen=True)
class Objective:
    """A named objective: host ``fn``, optional JAX ``jax_fn``, unit and whether it is differentiable."""

    name: str
    fn: Callable
    unit: str
    differentiable: bool
    jax_fn: Callable | None = None


def _polyline_distance(r, wp):
    """Distance from points r[n, 3] to the polyline wp[L, 3] (NumPy)."""
    a, b = wp[:-1], wp[1:]
    ab = b - a
    den = np.maximum((ab**2).sum(-1), 1e-12)
    t = np.clip(((r[:, None] - a[None]) * ab[None]).sum(-1) / den[None], 0, 1)
    p = a[None] + t[..., None] * ab[None]
    d = np.linalg.norm(r[:, None] - p, axis=-1)
    return d.min(1) if len(wp) > 1 else np.linalg.norm(r - wp[0], axis=-1)


def _active(rec):
    return np.asarray(rec.active).astype(bool)


def _traj_rows(case):
    wp = np.asarray(case.traj.waypoints)
    return wp[: int(case.traj.length)]


def exposure(rec, m, case, params):
    return float(m.mean_distance_to_O_m)


def tracking(rec, m, case, params):
    r = np.asarray(rec.x)[_active(rec), 0:3]
    return float(np.sqrt(np.mean(_polyline_distance(r, _traj_rows(case)) ** 2))) if len(r) else 0.0


def exposure_jax(rec, waypoints, params, world=None):
    """JAX exposure: mean over active steps of the distance (m) from rec.x[:, :3] to the nearest O voxel centre.

    The centre is the distance field's nearest site of the voxel holding r (``world.field.nearest``, an index:
    under stop_gradient), the distance to it differentiable in r.  It equals the host value (a KD-tree over
    every O centre) when r's nearest site is its voxel centre's, and is within a voxel half-diagonal of it
    otherwise.  Needs ``world`` (a :class:`jaxguide.World` with O not empty).
    """
    import jax
    import jax.numpy as jnp

    if world is None:
        raise ValueError("exposure_jax needs the world (jaxguide.World) of the rollout")
    r = rec.x[:, 0:3]
    org = jnp.asarray(world.map.origin, r.dtype)
    vox = jnp.asarray(world.map.voxel, r.dtype)
    near = world.field.nearest
    hi = jnp.asarray(near.shape[:3], jnp.int32) - 1
    ijk = jnp.clip(jnp.round(jax.lax.stop_gradient((r - org) / vox)).astype(jnp.int32), 0, hi)
    site = near[ijk[:, 0], ijk[:, 1], ijk[:, 2]]
    c = jax.lax.stop_gradient(org + site.astype(r.dtype) * vox)
    d = jnp.sqrt(((r - c) ** 2).sum(-1) + 1e-12)
    w = rec.active.astype(r.dtype)
    return jnp.sum(w * d) / jnp.maximum(jnp.sum(w), 1.0)


def tracking_jax(rec, waypoints, params, world=None):
    """JAX tracking error: RMS distance of rec.x[:, :3] to the polyline through ``waypoints`` [L, 3]."""
    import jax.numpy as jnp

    r = rec.x[:, 0:3]
    a, b = waypoints[:-1], waypoints[1:]
    ab = b - a
    den = jnp.maximum((ab**2).sum(-1), 1e-12)
    t = jnp.clip(((r[:, None] - a[None]) * ab[None]).sum(-1) / den[None], 0, 1)
    d2 = ((r[:, None] - (a[None] + t[..., None] * ab[None])) ** 2).sum(-1).min(1)
    w = rec.active.astype(r.dtype)
    return jnp.sqrt(jnp.sum(w * d2) / jnp.maximum(jnp.sum(w), 1.0) + 1e-12)


def time_to_goal(rec, m, case, params):
    return float(m.flight_time_s) if m.flight_time_s is not None else float(m.simulated_time_s) + TIME_PENALTY


def _hover(params):
    v = params.vehicle
    return float(v.m) * float(v.g) / 4


def effort(rec, m, case, params):
    T = np.asarray(rec.thrust)[_active(rec)]
    return float(np.mean((T - _hover(params)) ** 2)) if len(T) else 0.0


def effort_jax(rec, waypoints, params, world=None):
    """JAX control effort: mean squared rotor command deviation from hover over active steps."""
    import jax.numpy as jnp

    v = params.vehicle
    w = rec.active.astype(rec.thrust.dtype)
    e = ((rec.thrust - v.m * v.g / 4) ** 2).mean(-1)
    return jnp.sum(w * e) / jnp.maximum(jnp.sum(w), 1.0)


def attitude_margin(rec, m, case, params):
    lim = min(float(params.vehicle.phi_max), float(params.vehicle.theta_max))
    tilt = np.asarray(rec.max_tilt)[_active(rec)]
    return -float(lim - tilt.max()) if len(tilt) else -lim


def thrust_margin(rec, m, case, params):
    v = params.vehicle
    act = _active(rec)
    lo, hi = np.asarray(rec.thrust_min)[act], np.asarray(rec.thrust_max)[act]
    return -float(min((lo - float(v.T_min)).min(), (float(v.T_max) - hi).min())) if len(lo) else 0.0


def clearance_margin(rec, m, case, params):
    return -float(m.min_clearance_m - m.uav_radius_m)


OBJECTIVES = {
    o.name: o
    for o in (
        Objective("exposure", exposure, "m", True, exposure_jax),
        Objective("tracking", tracking, "m", True, tracking_jax),
        Objective("time_to_goal", time_to_goal, "s", False),
        Objective("effort", effort, "N^2", True, effort_jax),
        Objective("attitude_margin", attitude_margin, "rad", False),
        Objective("thrust_margin", thrust_margin, "N", False),
        Objective("clearance_margin", clearance_margin, "m", False),
    )
}


def parse(spec: str) -> dict[str, float]:
    """``"exposure+0.5*tracking"`` -> {"exposure": 1.0, "tracking": 0.5} (names from :data:`OBJECTIVES`)."""
    out = {}
    for term in spec.replace(" ", "").split("+"):
        w, _, name = term.rpartition("*")
        if name not in OBJECTIVES:
            raise ValueError(f"objective {name!r} is not one of {', '.join(OBJECTIVES)} (spec {spec!r})")
        try:
            out[name] = out.get(name, 0.0) + (float(w) if w else 1.0)
        except ValueError:
            raise ValueError(f"objective weight {w!r} in {spec!r} is not a number") from None
    return out


def evaluate(rec, m, case, params, names=None) -> dict[str, float]:
    """Every objective (or ``names``) of one member, with :data:`FAIL_PENALTY` on failed rollouts."""
    fail = bool(m.diverged or m.collision)
    out = {}
    for n in names or OBJECTIVES:
        v = OBJECTIVES[n].fn(rec, m, case, params)
        out[n] = (v if np.isfinite(v) else 0.0) + (FAIL_PENALTY if fail or not np.isfinite(v) else 0.0)
    return out


def weighted(values: dict[str, float], weights: dict[str, float]) -> float:
    """sum_k weights[k] values[k]."""
    return float(sum(w * values[k] for k, w in weights.items()))
