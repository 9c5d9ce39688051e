"""Graph path planning over voxels (Sect. 3.3.4-3.3.6).

Tactical A*, LPA* and D* Lite over the clearance graph with the weighing function kappa (3.5),
and the safety bias of Algorithm 3.3 (3.6).  All planners return a :class:`Path` and raise
:class:`PlanningError` subclasses (ValueErrors) on bad start/goal or an unreachable goal.
"""

from jaxguide.planning._core import (
    GoalInObstacleError,
    GoalOffGraphError,
    OutsideMapError,
    Path,
    PathExtractionError,
    PlanningError,
    StartInObstacleError,
    UnreachableGoalError,
)
from jaxguide.planning.astar import astar
from jaxguide.planning.dstar_lite import DStarLite
from jaxguide.planning.kappa import biased_length, edge_lengths, heuristic, kappa, kappa_jax, kappa_of
from jaxguide.planning.lpastar import LPAStar, lpastar
from jaxguide.planning.safety import SafetyBias, SafetyMonitor, assess, plan_safe, theta_blind

__all__ = [
    "DStarLite",
    "GoalInObstacleError",
    "GoalOffGraphError",
    "LPAStar",
    "OutsideMapError",
    "Path",
    "PathExtractionError",
    "PlanningError",
    "SafetyBias",
    "SafetyMonitor",
    "StartInObstacleError",
    "UnreachableGoalError",
    "assess",
    "astar",
    "biased_length",
    "edge_lengths",
    "heuristic",
    "kappa",
    "kappa_jax",
    "kappa_of",
    "lpastar",
    "plan_safe",
    "theta_blind",
]
