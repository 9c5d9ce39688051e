"""Graph path planning over voxels (Sect. 3.3.4-3.3.6).

Tactical A*, LPA* and D* Lite over the clearance graph with the weighing function kappa (3.5),
and the safety bias of Algorithm 3.3 (3.6).  Every planner reads a :class:`jaxguide.World` (or a
VoxelMap, from which it builds one, or a raw distance field) and returns a :class:`Path`; it raises
:class:`PlanningError` subclasses (ValueErrors) on a bad start/goal or an unreachable goal, or, with
``throw=False``, returns a failed Path whose status has the failure bit (``jaxguide.ok`` False).
``build_grid`` / ``resolve_endpoints`` / ``astar_grid`` expose the search on a prepared graph
(benchmarks time the search alone with them).
"""

from jaxguide.planning._core import (
    GoalInObstacleError,
    GoalOffGraphError,
    Grid,
    OutsideMapError,
    Path,
    PathExtractionError,
    PlanningError,
    StartInObstacleError,
    UnreachableGoalError,
    build_grid,
    resolve_endpoints,
)
from jaxguide.planning.astar import astar, astar_grid
from jaxguide.planning.dstar_lite import DStarLite
from jaxguide.planning.kappa import biased_length, edge_lengths, heuristic, kappa, kappa_jax, kappa_of
from jaxguide.planning.lpastar import LPAStar, lpastar
from jaxguide.planning.replan import CostModel, Replanner
from jaxguide.planning.safety import SafetyBias, SafetyMonitor, assess, plan_safe, theta_blind

__all__ = [
    "CostModel",
    "DStarLite",
    "GoalInObstacleError",
    "GoalOffGraphError",
    "Grid",
    "LPAStar",
    "OutsideMapError",
    "Path",
    "PathExtractionError",
    "PlanningError",
    "Replanner",
    "SafetyBias",
    "SafetyMonitor",
    "StartInObstacleError",
    "UnreachableGoalError",
    "assess",
    "astar",
    "astar_grid",
    "biased_length",
    "build_grid",
    "edge_lengths",
    "heuristic",
    "kappa",
    "kappa_jax",
    "kappa_of",
    "lpastar",
    "plan_safe",
    "resolve_endpoints",
    "theta_blind",
]
