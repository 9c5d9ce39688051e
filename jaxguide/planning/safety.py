"""Algorithm 3.3: the safety bias for goals in the UAV's blind cone (Sect. 3.3.6, (3.6)).

The forward camera, with vertical field of view fov_v (full angle) and pitch limited to theta_max,
never observes the cone about the vertical (yaw) axis of semi-aperture

    theta_blind = (pi - fov_v) / 2 - theta_max

above and below the UAV.  Given the UAV position r and a goal, Algorithm 3.3 (with errata 12 and
18) does:

1. if |u . e3| >= cos(theta_blind), u = (goal - r) / ||goal - r||, and the goal lies within
   ``cone_height`` of r along the axis (the closed cone of height h), the goal is in the blind cone;
2. cast ``n_rays`` parallel rays toward the goal (erratum 18) from points of the disc C_origins of
   radius r_danger about r in the horizontal plane through r (its centre and its rim included), each
   stopping at O or at the goal's distance;
3. if a ray meets an unexplored voxel, the path cost (3.3) uses the biased metric (3.6)
   sqrt(dx^2 + dy^2 + M dz^2) for every edge with both ends in the danger cylinder C_danger (radius
   r_danger, semi-height h_danger, axis vertical through r), or a one-sided variant with M1.

The bias persists until the goal changes (:class:`SafetyMonitor`).  If theta_blind <= 0 the
camera sees the whole vertical and the test is off, with a warning.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass

import numpy as np

from jaxguide.params import Params, check
from jaxguide.planning.kappa import BIAS_MODES

__all__ = ["theta_blind", "in_blind_cone", "origins_disc", "danger_cylinder", "SafetyBias", "assess",
           "SafetyMonitor", "plan_safe"]


def theta_blind(params: Params) -> float:
    """Semi-aperture (rad) of the blind cone: (pi - fov_v) / 2 - theta_max (erratum 12)."""
    return 0.5 * (math.pi - float(params.guidance.fov_v)) - float(params.vehicle.theta_max)


def in_blind_cone(r, goal, params: Params) -> bool:
    """Whether ``goal`` lies in the closed blind cone at ``r`` (line 1 of Algorithm 3.3, erratum 12).

    Args:
        r, goal: float[3], UAV and goal positions (m).
        params: jaxguide.Params (fov_v, theta_max, cone_height).

    Returns:
        True iff theta_blind > 0, |u . e3| >= cos(theta_blind) and |goal_z - r_z| <= cone_height.
        False (with a RuntimeWarning) when theta_blind <= 0: the test is off.
    """
    tb = theta_blind(params)
    if tb <= 0:
        warnings.warn(
            f"Algorithm 3.3 is off: theta_blind = (pi - fov_v)/2 - theta_max = {tb:.3f} rad <= 0",
            RuntimeWarning,
            stacklevel=2,
        )
        return False
    d = np.asarray(goal, float) - np.asarray(r, float)
    n = float(np.linalg.norm(d))
    if n == 0.0:
        return False
    return bool(abs(d[2]) / n >= math.cos(tb) and abs(d[2]) <= float(params.guidance.cone_height))


def origins_disc(centre, r_danger: float, n_rays: int) -> np.ndarray:
    """Ray origins float[n_rays, 3] on the horizontal disc C_origins (centre, rim, and between).

    The centre, then a Vogel (golden-angle) spiral whose radii r_danger sqrt(i / (n - 1)) end on
    the rim, so the points cover the disc evenly.
    """
    c = np.asarray(centre, float)
    if n_rays < 1:
        raise ValueError(f"n_rays must be an integer >= 1, got {n_rays}")
    if n_rays == 1:
        return c[None].copy()
    i = np.arange(n_rays)
    rad = r_danger * np.sqrt(i / (n_rays - 1))
    ang = i * math.pi * (3.0 - math.sqrt(5.0))
    return c + np.stack([rad * np.cos(ang), rad * np.sin(ang), np.zeros(n_rays)], axis=1)


def danger_cylinder(shape, origin, voxel, centre, r_danger: float, h_danger: float) -> np.ndarray:
    """bool[nx, ny, nz]: voxel centres in the closed vertical cylinder C_danger about ``centre``."""
    axes = [float(origin[a]) + float(voxel[a]) * np.arange(shape[a]) for a in range(3)]
    dx = (axes[0] - centre[0])[:, None, None]
    dy = (axes[1] - centre[1])[None, :, None]
    dz = (axes[2] - centre[2])[None, None, :]
    tol = 1e-9
    return (dx**2 + dy**2 <= r_danger**2 + tol) & (np.abs(dz) <= h_danger + tol)


@dataclass(frozen=True)
class SafetyBias:
    """Outcome of Algorithm 3.3 for one (position, goal) pair.

    Attributes:
        active: the biased metric (3.6) applies inside ``danger``.
        in_cone: the goal is in the blind cone (line 1).
        unexplored_hit: a ray met an unexplored voxel (line 4).
        centre: float[3], the UAV position of the test (the cylinder's centre), m.
        goal: float[3], the goal it was made for, m.
        danger: bool[nx, ny, nz] C_danger when active, else None.
        mode: ``"both"``, ``"up"`` or ``"down"`` (which vertical moves are penalized).
    """

    active: bool
    in_cone: bool
    unexplored_hit: bool
    centre: np.ndarray
    goal: np.ndarray
    danger: np.ndarray | None
    mode: str = "both"


#: the parameters Algorithm 3.3 consumes
SAFETY_FIELDS = ("fov_v", "theta_max", "cone_height", "r_danger", "h_danger", "M", "M1", "n_rays")


def _check(params: Params, mode: str, where: str = "assess"):
    """Check ``mode`` and :data:`SAFETY_FIELDS` (generated from ``jaxguide.params.SPECS``; ParameterError)."""
    if mode not in BIAS_MODES:
        raise ValueError(f"mode must be one of {BIAS_MODES}, got {mode!r}")
    check(params, SAFETY_FIELDS, where)


def assess(vmap, r, goal, params: Params, *, mode: str = "both") -> SafetyBias:
    """Run Algorithm 3.3 at UAV position r for ``goal`` on a VoxelMap.

    Args:
        vmap: a jaxguide.World or a VoxelMap (occupied, explored, origin, voxel); O = occupied & explored.
        r, goal: float[3] (m).
        params: jaxguide.Params (fov_v, theta_max, cone_height, r_danger, h_danger, M, M1, n_rays).
        mode: which vertical moves (3.6) penalizes: ``"both"`` (M), ``"up"`` / ``"down"`` (M1).

    Returns:
        :class:`SafetyBias`.  Rays are cast with :func:`jaxguide.voxels.ray_cast` (stop mask O,
        t_max = ||goal - r||).
    """
    from jaxguide.voxels import ray_cast
    from jaxguide.world import World

    if isinstance(vmap, World):
        vmap = vmap.map
    _check(params, mode)
    r = np.asarray(r, float)
    goal = np.asarray(goal, float)
    g = params.guidance
    inactive = SafetyBias(False, False, False, r, goal, None, mode)
    if not in_blind_cone(r, goal, params):
        return inactive
    occ = np.asarray(vmap.occupied, bool)
    exp = np.asarray(vmap.explored, bool)
    O = occ & exp
    vox = np.asarray(vmap.voxel, float)
    org = np.asarray(vmap.origin, float)
    dist = float(np.linalg.norm(goal - r))
    u = (goal - r) / dist
    origins = origins_disc(r, float(g.r_danger), int(g.n_rays))
    steps = int(math.ceil(dist / float(vox.min()) * math.sqrt(3))) + 4
    max_steps = 1 << max(4, (steps - 1).bit_length())  # powers of two: few distinct compilations
    rc = ray_cast(vmap, origins, np.tile(u, (len(origins), 1)), np.full(len(origins), dist), O, max_steps)
    vox_idx = np.asarray(rc.voxels)
    valid = np.asarray(rc.valid)
    hit_unexplored = False
    if valid.any():
        pts = vox_idx[valid]
        hit_unexplored = bool((~exp[pts[:, 0], pts[:, 1], pts[:, 2]]).any())
    if not hit_unexplored:
        return SafetyBias(False, True, False, r, goal, None, mode)
    danger = danger_cylinder(occ.shape, org, vox, r, float(g.r_danger), float(g.h_danger))
    return SafetyBias(True, True, True, r, goal, danger, mode)


class SafetyMonitor:
    """Keeps Algorithm 3.3's bias for a goal until the goal changes.

    Call it at every planning step with the current map, UAV position and goal: a new goal resets
    the bias and re-runs the test; the same goal keeps an active bias (the cylinder stays where it
    was set), or re-runs the test while none is active.
    """

    def __init__(self, params: Params, mode: str = "both", goal_tol: float = 1e-9):
        _check(params, mode, "SafetyMonitor")
        self.params, self.mode, self.goal_tol = params, mode, goal_tol
        self.bias: SafetyBias | None = None

    def __call__(self, vmap, r, goal) -> SafetyBias:
        goal = np.asarray(goal, float)
        same = self.bias is not None and np.linalg.norm(goal - self.bias.goal) <= self.goal_tol
        if same and self.bias.active:
            return self.bias
        self.bias = assess(vmap, r, goal, self.params, mode=self.mode)
        return self.bias


def plan_safe(vmap, start, goal, params: Params, *, planner=None, mode: str = "both", **kw):
    """Plan with Algorithm 3.3: assess, then run ``planner`` (default A*) with the danger set.

    ``vmap`` is a World (read by both stages: no transform) or a VoxelMap (a World is built once
    for both).  Keyword arguments (e.g. ``throw=False``) go to the planner.

    Returns:
        (Path, SafetyBias).
    """
    from jaxguide.planning.astar import astar
    from jaxguide.world import as_world

    if hasattr(vmap, "occupied") and hasattr(vmap, "explored"):
        vmap = as_world(vmap, params, where="plan_safe")
    bias = assess(vmap, start, goal, params, mode=mode)
    plan = astar if planner is None else planner
    path = plan(vmap, start, goal, params, danger=bias.danger, bias_mode=mode, **kw)
    return path, bias
