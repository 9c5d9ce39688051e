"""What a coverage mission reports: :class:`MissionMetrics` (one JSON line), :class:`Mission`
(metrics, arrays, events) and the parameters' hash (split from :mod:`sims.mission`)."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
from dataclasses import dataclass, field

import jax
import numpy as np

from jaxguide.params import Params

__all__ = ["MissionMetrics", "Mission", "params_hash", "version"]


def version() -> str:
    """The installed jaxguide distribution's version ("unknown" when not installed)."""
    from importlib.metadata import PackageNotFoundError
    from importlib.metadata import version as dist_version

    try:
        return dist_version("jaxguide")
    except PackageNotFoundError:
        return "unknown"


def params_hash(params: Params) -> str:
    """sha256 (16 hex) of the parameters' values (the leaves and the static fields)."""
    leaves, tree = jax.tree_util.tree_flatten(params)
    h = hashlib.sha256(str(tree).encode())
    for x in leaves:
        h.update(np.asarray(x, float).tobytes())
    return h.hexdigest()[:16]


@dataclass(frozen=True)
class MissionMetrics:
    """What a mission did (SI units, angles in degrees).  ``to_json`` writes NaN / inf as null."""

    status: str
    scenario: str
    preset: str
    seed: int
    params_hash: str
    version: str
    explored_of_observable: float  #: |explored & observable| / |observable|
    explored_of_all: float  #: |explored| / all voxels
    unobservable_share: float  #: 1 - |observable| / all voxels
    observable_voxels: int
    total_voxels: int
    explored_voxels: int
    mission_time_s: float
    time_limit_s: float
    distance_flown_m: float
    mean_distance_to_O_m: float  #: to the true map's occupied voxel centres, physics rate
    std_distance_to_O_m: float
    mean_distance_to_walls_m: float  #: to the true occupied centres in the UAV's own horizontal layer (no floor
    #: or ceiling), physics rate: how close the UAV flies to walls and furniture
    std_distance_to_walls_m: float
    mean_distance_to_known_O_m: float  #: to O as known at the time (occupied AND explored by then: the set the
    #: guidance sees, Remark 3.1; the chapter's "distance from the obstacles' set O"), physics rate, samples
    #: while O was empty left out
    std_distance_to_known_O_m: float
    mean_speed_mps: float
    std_speed_mps: float
    max_roll_deg: float
    max_pitch_deg: float
    roll_limit_deg: float
    pitch_limit_deg: float
    voxels_per_s: float
    goal_points: int
    goals_detected: int
    goals_reached: int
    excluded_partitions: int
    replans: int
    replan_choices: dict  #: the Replanner front door's choices counted: initial, repair, fresh
    hover_fallbacks: int
    not_ok_mpc_steps: int
    mpc_steps: int
    min_clearance_m: float  #: to the true occupied voxel boxes, physics rate
    uav_radius_m: float
    collision: bool
    compile_time_s: float  #: first chunk's wall time minus a later chunk's (compile, approximately)
    wall_time_s: float
    cpu_time_s: float
    real_time_factor: float  #: simulated time / (wall time - compile time)
    load_average: list
    stage_wall_s: dict  #: wall time (s) per stage: goals, planner, schedule, closed_loop (MPC + Bubble Bath +
    #: MJX, compile included), camera, map_update (World.update + host field), collision_check, other_host (the rest:
    #: set-up, observable voxels, frontier filters, eager JAX glue)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    def to_json(self, **kw) -> str:
        clean = {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in self.to_dict().items()}
        return json.dumps(clean, **kw)


@dataclass
class Mission:
    """What :func:`run_mission` returns.

    Attributes:
        metrics: :class:`MissionMetrics`.
        arrays: ``t`` f[T] (s), ``x`` f[T, 12] physics-rate states, ``explored`` bool[nx, ny, nz] (final),
            ``observable`` bool[...], ``occupied`` bool[...], ``origin``, ``voxel``, ``goals`` f[G, 3],
            ``goal_t`` f[G] (s, when chosen), ``explored_t`` f[C] and ``explored_n`` int[C] (per chunk),
            ``d_O`` f[T] (m, distance to the true occupied centres).
        events: list of dicts (time, kind, detail) in order.
        profile: :func:`sims.mission_profile.profile_stages`'s dict (with ``profile=True``), else {}.
    """

    metrics: MissionMetrics
    arrays: dict
    events: list = field(default_factory=list)
    profile: dict = field(default_factory=dict)  #: the stage profile (``run_mission(profile=True)``), else {}

    def segments(self) -> list[dict]:
        """Per goal (in order): when it was chosen and ended, how (detected, excluded and why, or the
        mission's end), the explored voxels gained, and the replans, turns in place and hover fallbacks
        spent on it: where a mission's time went."""
        out: list[dict] = []
        for e in self.events:
            if e["kind"] == "goal":
                if out and out[-1]["end"] is None:
                    out[-1].update(end=e["t"], how="next goal")
                out.append(dict(goal=e["point"], partition=e["partition"], start=e["t"], end=None, how=None,
                                gain=None, replans=0, turns=0, hover_fallbacks=0))
            elif out and out[-1]["end"] is None:
                seg = out[-1]
                if e["kind"] in ("replan", "turn", "hover_fallback"):
                    seg[{"replan": "replans", "turn": "turns", "hover_fallback": "hover_fallbacks"}[e["kind"]]] += 1
                elif e["kind"] == "detected":
                    seg.update(end=e["t"], how="detected", gain=e["gain"])
                elif e["kind"] == "exclude" and e["partition"] == seg["partition"]:
                    seg.update(end=e["t"], how=f"excluded: {e['why']}")
        if out and out[-1]["end"] is None:
            out[-1].update(end=self.metrics.mission_time_s, how=self.metrics.status)
        for seg in out:
            seg["duration_s"] = round(seg["end"] - seg["start"], 3)
        return out

    def deterministic(self) -> dict:
        """The metrics without the timings (equal for equal seeds).  ``replan_choices`` stays: the
        Replanner's CostModel picks repair or fresh A* from work figures of counts, not from measured
        milliseconds (``CostModel.clock``), so the split is reproducible too."""
        d = self.metrics.to_dict()
        for k in ("compile_time_s", "wall_time_s", "cpu_time_s", "real_time_factor", "load_average", "stage_wall_s"):
            d.pop(k)
        return d
