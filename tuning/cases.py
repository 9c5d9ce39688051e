"""Evaluation cases of a sweep: a case is (map, planned path, start pose, disturbance).

A :class:`Case` holds a :class:`jaxguide.World` built from a scenario's map (taken as fully explored),
the trajectory scheduled along the LPA* path between the scenario's start and goal, the start state
x0 (at rest at the start, yawed along the path), and the disturbance:

* wind: a constant force (N) and torque (N m) on the quadcopter body in the world frame, drawn from
  ``seed`` (force ~ N(0, wind_force^2 I), torque ~ N(0, wind_torque^2 I)).  It is applied through
  MJX's ``xfrc_applied`` of the plant state (:func:`apply_wind`), per batch member, so cases that share
  a plant model run in one batch.  The rigid-body plant has no external-force input: wind needs the
  MJX plant (:func:`apply_wind` raises otherwise).
* model mismatch: the plant's mass and inertia scaled by ``mass_scale`` and ``inertia_scale``
  (:func:`plant_vehicle`) while the controller keeps ``params.vehicle``: cases with different
  scales need different plant models (the same shapes: the same compiled program).

Built-in sets (:func:`case_set`): ``high_bay`` (the 8 x 4.6 x 4.4 m empty bay of
:func:`sims.scenarios.high_bay`, its 3.6 m route at 2 m height) with ``n_noise`` seeded noise cases
(default 2: wind 0.3 N / 0.005 N m, the second also 10 % heavier), 100 MPC steps (5 s).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import jax.numpy as jnp
import numpy as np

from jaxguide.params import Params, Vehicle


@dataclass(frozen=True)
class Case:
    """One evaluation case (see the module docstring).

    Attributes:
        name: label, e.g. "high_bay/0".
        world: :class:`jaxguide.World`.
        traj: :class:`jaxguide.Trajectory` (``max_len`` fixed per case set: shared shapes).
        x0: f[12] start state.
        wind: f[6] constant force (N) and torque (N m), world frame, on the body.
        mass_scale, inertia_scale: plant / controller model ratio (1 = no mismatch).
        steps: MPC steps to fly.
        seed: the seed the wind was drawn from (logged with the results).
        path_length_m: the planned path's length.
    """

    name: str
    world: Any
    traj: Any
    x0: np.ndarray
    wind: np.ndarray
    mass_scale: float = 1.0
    inertia_scale: float = 1.0
    steps: int = 100
    seed: int = 0
    path_length_m: float = 0.0

    @property
    def plant_key(self) -> tuple:
        """Cases with equal keys share a plant model (and may share a batch)."""
        return (float(self.mass_scale), float(self.inertia_scale))


def plant_vehicle(vehicle: Vehicle, case: Case) -> Vehicle:
    """The plant's vehicle for a case: mass and inertia scaled (model mismatch)."""
    return dataclasses.replace(vehicle, m=float(vehicle.m) * case.mass_scale,
                               inertia=np.asarray(vehicle.inertia, float) * case.inertia_scale)  # fmt: skip


def apply_wind(plant, plant_state, wind):
    """The plant state with the constant wind f[..., 6] in ``xfrc_applied`` of the quadcopter body (MJX).

    Args:
        plant: ``sims.quadcopter.Plant`` (kind "mjx").
        plant_state: ``mjx.Data`` (batched: leading axis B, then wind f[B, 6]).
        wind: f[6] or f[B, 6]: force (N) then torque (N m), world frame, at the body's centre of mass.
    """
    if plant.kind != "mjx":
        raise ValueError(f"apply_wind: wind needs the MJX plant (xfrc_applied); got plant kind {plant.kind!r}")
    x = plant_state.xfrc_applied
    w = jnp.asarray(wind, x.dtype)
    body = x.shape[-2] - 1  # body 0 is the world; the quadcopter is the last (only) body
    return plant_state.replace(xfrc_applied=x.at[..., body, :].set(jnp.broadcast_to(w, x[..., body, :].shape)))


def draw_wind(seed: int, force: float, torque: float) -> np.ndarray:
    """f[6] seeded wind: force ~ N(0, force^2 I_3) N, torque ~ N(0, torque^2 I_3) N m."""
    rng = np.random.default_rng(seed)
    return np.concatenate([force * rng.standard_normal(3), torque * rng.standard_normal(3)])


def _plan(sc, params: Params, max_len: int):
    from jaxguide.planning import lpastar
    from jaxguide.trajectory import schedule
    from jaxguide.world import World
    from sims.closed_loop import initial_state

    vm = sc.map.replace(explored=np.ones_like(np.asarray(sc.map.occupied)))
    world = World.from_map(vm, params)
    path = lpastar(world, np.asarray(sc.start, float), np.asarray(sc.goal, float), params)
    traj = schedule(path, params, max_len=max_len)
    x0 = np.asarray(initial_state(params, traj, r0=np.asarray(sc.start, float)))
    length = float(np.linalg.norm(np.diff(np.asarray(path.waypoints), axis=0), axis=1).sum())
    return world, traj, x0, length


def case_set(name: str, params: Params, n_noise: int = 2, steps: int = 100, seed: int = 0,
             wind_force: float = 0.3, wind_torque: float = 0.005, mismatch: float = 0.1,
             max_len: int = 64) -> list[Case]:
    """A built-in case set, planned with ``params`` (its planner parameters mu6-mu8 shape the path).

    Args:
        name: "high_bay".
        params: parameters the path is planned and scheduled with.
        n_noise: noise cases (>= 1): case j has wind drawn from seed + j; odd j also have the plant
            ``1 + mismatch`` times heavier (mass and inertia).
        steps: MPC steps per case (>= 1).
        max_len: trajectory rows (L_max, equal for every case: one compiled program).
    """
    from sims import scenarios

    if name != "high_bay":
        raise ValueError(f"case_set: unknown case set {name!r}; allowed 'high_bay'")
    if n_noise < 1 or steps < 1:
        raise ValueError(f"case_set: n_noise = {n_noise} and steps = {steps} must be integers >= 1")
    sc = scenarios.high_bay()
    world, traj, x0, length = _plan(sc, params, max_len)
    out = []
    for j in range(n_noise):
        scale = 1.0 + mismatch if j % 2 else 1.0
        out.append(Case(f"{name}/{j}", world, traj, x0, draw_wind(seed + j, wind_force, wind_torque), scale, scale,
                        steps, seed + j, length))  # fmt: skip
    return out
