"""jaxguide: tactical coverage guidance for quadcopters, in JAX.

The small public API (``import jaxguide as jg``):

* parameters: ``Params``, ``Vehicle``, ``Guidance``, ``TACTICAL``, ``RECKLESS``, ``preset``, ``validate``,
  ``clearance``, ``ParameterError``; status bits: ``Status`` and the one truth test ``ok(status)``;
* maps and goals: ``VoxelMap``, ``make_map``, ``World`` (a map with its distance field and padded
  obstacles, built once and read by planners, goals and Bubble Bath), ``distance_transform``,
  ``ray_cast``, ``partition``, ``select_goal``;
* planning: ``astar``, ``lpastar``, ``LPAStar``, ``DStarLite``, ``PlanningError``, ``PathExtractionError``;
* corridors: ``bubble_bath``, ``box_polytope``;
* trajectory: ``schedule``, ``Trajectory`` (the planner's path resampled by arclength for the MPC);
* dynamics and MPC: ``zeta``, ``discretize``; the controller ``MPC`` (static settings; ``init`` ->
  ``MPCState``, ``step(state, chi0, MPCReference, polytope, params)`` -> (``MPCOutput``, ``MPCState``)),
  ``MPCInputError``, the pole-placement controller ``Linear``; the QP ``solve_qp``, ``LQProblem``,
  ``QPSolution``.

Everything but the parameters is imported lazily on first use (``import jaxguide`` stays cheap).
"""

import importlib

from jaxguide.params import (
    RECKLESS,
    TACTICAL,
    Guidance,
    ParameterError,
    Params,
    Vehicle,
    clearance,
    preset,
    validate,
)
from jaxguide.status import Status, ok

_LAZY = {
    "VoxelMap": ("jaxguide.voxels", "VoxelMap"),
    "make_map": ("jaxguide.voxels", "make_map"),
    "World": ("jaxguide.world", "World"),
    "distance_transform": ("jaxguide.voxels", "distance_transform"),
    "ray_cast": ("jaxguide.voxels", "ray_cast"),
    "partition": ("jaxguide.goals", "partition"),
    "select_goal": ("jaxguide.goals", "select_goal"),
    "astar": ("jaxguide.planning", "astar"),
    "lpastar": ("jaxguide.planning", "lpastar"),
    "LPAStar": ("jaxguide.planning", "LPAStar"),
    "DStarLite": ("jaxguide.planning", "DStarLite"),
    "PlanningError": ("jaxguide.planning", "PlanningError"),
    "PathExtractionError": ("jaxguide.planning", "PathExtractionError"),
    "bubble_bath": ("jaxguide.corridors", "bubble_bath"),
    "box_polytope": ("jaxguide.corridors", "box_polytope"),
    "schedule": ("jaxguide.trajectory", "schedule"),
    "Trajectory": ("jaxguide.trajectory", "Trajectory"),
    "zeta": ("jaxguide.linearization", "zeta"),
    "discretize": ("jaxguide.linearization", "discretize"),
    "MPC": ("jaxguide.mpc", "MPC"),
    "MPCState": ("jaxguide.mpc", "MPCState"),
    "MPCReference": ("jaxguide.mpc", "MPCReference"),
    "MPCOutput": ("jaxguide.mpc", "MPCOutput"),
    "MPCInputError": ("jaxguide.mpc", "MPCInputError"),
    "Linear": ("jaxguide.control", "Linear"),
    "solve_qp": ("jaxguide.qp", "solve"),
    "LQProblem": ("jaxguide.qp", "LQProblem"),
    "QPSolution": ("jaxguide.qp", "QPSolution"),
}


def __getattr__(name):
    if name in _LAZY:
        module, attr = _LAZY[name]
        value = getattr(importlib.import_module(module), attr)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'jaxguide' has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | set(_LAZY))


__all__ = [
    "Guidance",
    "ParameterError",
    "Params",
    "RECKLESS",
    "Status",
    "TACTICAL",
    "Vehicle",
    "clearance",
    "preset",
    "validate",
    "ok",
    *_LAZY,
]
__version__ = "0.1.0"
