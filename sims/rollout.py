"""Closed-loop, batched, differentiable rollouts of the guidance law on the quadcopter plant.

Loop (SPEC, Simulation).  Every MPC step (dT = ``params.guidance.dT``) the controller is called once on
the state read from the plant; its virtual input lambda and error-coordinate origin (r_ref, psi_ref)
are then held for the ``n_sub = dT / h`` physics steps of the interval.  At every physics step h:

    xa  = [x (read from the plant), delta]
    w   = zeta(xa, lambda, params, r_ref, psi_ref)            (3.17)/(3.20), error coordinates
    T   = M_Tu [delta_0, w_2, w_3, w_4]                         (3.8)
    delta <- thrust_update(delta, w_1, h)                       (3.23), erratum 11
    plant <- plant_step(plant, clip(T, 0, T_max))              one MJX (or rigid-body) step

The thrust state delta = [u1, du1] and the origin live in the scan's carry.

MPC arguments at MPC step s (path of ``path_len`` waypoints, padded to L_max):
``k = min(s // n_t, path_len - 2)``; ``i = s % n_t`` while ``s < n_t (path_len - 1)``, then *hold*:
``k = path_len - 2`` and ``i = 0`` (the last segment is re-posed in full toward the last waypoint, whose
window is the end-of-path prefix of length 2, i.e. the MPC's hold mode).  A one-waypoint path is hold at
that point from the start (k = 0, window prefix of length 1).  ``window = path[k : k + nu_s + 2]``,
masked at path_len.  ``psi_f`` is (3.12) on the window's terminal segment (the segment ending at
r_hat_{k + nu_eff}, nu_eff = min(nu_s, path_len - 1 - k)), carried from step to step and kept on
vertical segments and in hold.  ``r_O[l]`` (l = 0 .. nu_s - 1) is the centre of the O voxel nearest to
window[l] and ``d_term`` the distance from the terminal waypoint to its nearest O voxel centre, both from
the world's distance transform; without a world (or where O is empty or farther than the sensing radius)
r_O is masked and d_term is :data:`NO_WORLD_DISTANCE`.  The polytope is the fixed box around the
path's bounding box plus ``box_margin`` (``jaxguide.corridors.box_polytope`` when present), padded to
n_az n_el planes, under ``stop_gradient``.

Done criteria: a non-finite state, |phi| or |theta| >= pi/2 - eps_att, u1 <= 0 (each sets
DIVERGED | DONE and the member's plant state and thrust state are frozen with ``jnp.where`` at the last
good values, so no NaN reaches the carry or the records), a controller status that is not ``ok``
(:func:`jaxguide.status.ok`: PRIMAL_INFEASIBLE, MAX_ITERATIONS, INVALID_INPUT, NONCONVEX, ...) on n_infeas
consecutive MPC steps (DONE), or the goal held for ``goal_hold`` seconds (DONE).  A single not-ok step is
applied as the controller returned it (the MPC's elastic solution; its hover command on INVALID_INPUT)
and counted (``n_not_ok``; ``n_infeas`` counts the PRIMAL_INFEASIBLE ones among them).  The goal (the
last waypoint) is reached when ||r - goal|| <= 0.1 m and ||v|| <= 0.1 m/s (GOAL_REACHED; ``goal_time`` is
the first such physics step's time).  Rotor commands outside the ctrlrange [0, T_max] are clamped and counted (CLAMPED).

Signature of the rollout (one member; :func:`batched_rollout` vmaps it)::

    rollout(params: Params, x0: f[12], path: f[L_max, 3], path_len: int, n_steps: int (static, MPC steps),
            *, world: World | None = None, plant: Plant | None = None, controller: Controller = LINEAR,
            delta0: f[2] | None = None, box_margin: float = 1.0, goal_hold: float = 2.0,
            record_physics: bool = False) -> (Carry, Records)

The chunk is ``chunk(carry, n) -> (carry, records)`` (:func:`make_chunk`), jitted; the CLI loops over
chunks.  Everything is differentiable w.r.t. the float leaves of ``params`` and of ``x0`` (autodiff
through MJX; the polytope and the world lookups are under stop_gradient).
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxguide import dynamics, linearization
from jaxguide.params import ParameterError, Params, check
from jaxguide.status import Status, ok
from sims import quadcopter as quad

__all__ = [
    "NO_WORLD_DISTANCE",
    "GOAL_TOL_POS",
    "GOAL_TOL_VEL",
    "World",
    "world_of_map",
    "BubbleSource",
    "bubble_bath_source",
    "MPCInputs",
    "Controller",
    "LINEAR",
    "mpc_controller",
    "Problem",
    "make_problem",
    "Carry",
    "Records",
    "init_carry",
    "substeps",
    "run_chunk",
    "make_chunk",
    "rollout",
    "batched_rollout",
    "initial_state",
    "mpc_arguments",
]

NO_WORLD_DISTANCE = 1.0e3  #: d_term (m) when there is no world or O is empty: "exposed"
GOAL_TOL_POS = 0.1  #: goal reached when ||r - goal|| <= this (m) ...
GOAL_TOL_VEL = 0.1  #: ... and ||v|| <= this (m/s)

_RAW_BITS = int(Status.DIVERGED | Status.DONE)


def _register(cls, static=()):
    names = list(cls.__dataclass_fields__)
    data = [n for n in names if n not in static]
    return jax.tree_util.register_dataclass(cls, data_fields=data, meta_fields=list(static))


# ----------------------------------------------------------------------------------------------
# world and controller interfaces


class World(NamedTuple):
    """What the rollout reads of a world: the distance transform of its voxel map.

    Attributes:
        origin: f[3] (m), centre of voxel (0, 0, 0).
        voxel: f[3] (m), voxel edges.
        d2: f[nx, ny, nz] (m), distance from each voxel centre to the nearest O voxel centre.
        nearest: int32[nx, ny, nz, 3], index of that O voxel (-1 when O is empty).
        has_O: bool[], O is not empty.
    """

    origin: Any
    voxel: Any
    d2: Any
    nearest: Any
    has_O: Any


def world_of_map(vmap, field=None) -> World:
    """A :class:`World` from a ``jaxguide.voxels.VoxelMap`` (and optionally its ``DistanceField``)."""
    from jaxguide import voxels

    field = voxels.distance_transform(vmap) if field is None else field
    return World(jnp.asarray(vmap.origin), jnp.asarray(vmap.voxel), field.d2, field.nearest, field.has_O)


class MPCInputs(NamedTuple):
    """The arguments of ``jaxguide.mpc.mpc_step`` built by the rollout at one MPC step (world frame).

    chi0 f[14]; i int32 (step within segment k); waypoints f[nu_s + 2, 3]; waypoint_mask bool[nu_s + 2];
    F f[n_p, 3], f f[n_p], plane_mask bool[n_p]; r_O f[nu_s, 3], r_O_mask bool[nu_s]; d_term f (m);
    psi_f f (rad); params Params.
    """

    chi0: Any
    i: Any
    waypoints: Any
    waypoint_mask: Any
    F: Any
    f: Any
    plane_mask: Any
    r_O: Any
    r_O_mask: Any
    d_term: Any
    psi_f: Any
    params: Any


class Controller(NamedTuple):
    """A pluggable controller: pure functions, defined at module level so they hash by identity.

    ``init(params) -> ctrl_state``;
    ``step(ctrl_state, inputs: MPCInputs) -> (lam0 f[4], r_ref f[3], psi_ref f, status int32, new_ctrl_state)``.
    The rollout tests ``status`` with :func:`jaxguide.status.ok`: a usable step must carry SOLVED and no failure
    bit (a word of 0 counts as not ok).
    """

    init: Callable
    step: Callable
    name: str = "custom"


def _linear_init(params):
    return jnp.zeros((), jnp.int32)


def _linear_step(state, inp: MPCInputs):
    # lambda = 0 with the origin at the current segment's target waypoint (window[1], or window[0] when
    # the path has one waypoint): the pole-placement law of (3.17) alone tracks the waypoints
    target = jnp.where(inp.waypoint_mask[1], inp.waypoints[1], inp.waypoints[0])
    lam = jnp.zeros(4, inp.chi0.dtype)
    return lam, target, inp.psi_f, jnp.int32(int(Status.SOLVED)), state


#: the built-in controller: lambda = 0, origin at the current segment's target waypoint
LINEAR = Controller(_linear_init, _linear_step, "linear")


def _mpc_init(params):
    from jaxguide import mpc

    return mpc.hover_prev(params)


def _mpc_ctrl_step(prev, inp: MPCInputs, max_iter=40, tol=None, adjoint="implicit"):
    from jaxguide import mpc

    out = mpc.mpc_step(
        inp.chi0, inp.i, inp.waypoints, inp.waypoint_mask, inp.F, inp.f, inp.plane_mask, inp.r_O,
        inp.r_O_mask, inp.d_term, inp.psi_f, prev, inp.params, max_iter=max_iter, tol=tol, adjoint=adjoint,
    )
    # the raw QP solution is dropped: the carried prev keeps hover_prev's pytree structure
    out = dataclasses.replace(out, qp=None)
    return out.lam0, out.r_ref, out.psi_ref, jnp.asarray(out.status, jnp.int32), out


@functools.lru_cache(maxsize=32)
def mpc_controller(max_iter: int = 60, tol=None, adjoint: str = "implicit") -> Controller:
    """The MPC of ``jaxguide.mpc`` (``mpc_step`` every dT, ``hover_prev`` as the first ``prev``).

    Cached, so equal settings give the same (hashable, static) :class:`Controller` and no recompile.
    ``max_iter`` defaults to 60 interior-point iterations (mpc_step's 40 is sometimes one short at
    the first step from hover).  ``adjoint`` is passed to ``jaxguide.qp.solve`` ("implicit" gradients).
    """
    try:
        from jaxguide import mpc  # noqa: F401
    except ImportError as e:  # pragma: no cover - until the MPC lands
        raise ImportError("jaxguide.mpc is not available; use sims.rollout.LINEAR") from e
    step = functools.partial(_mpc_ctrl_step, max_iter=int(max_iter), tol=tol, adjoint=adjoint)
    return Controller(_mpc_init, step, f"mpc(max_iter={max_iter}, tol={tol}, adjoint={adjoint})")


# ----------------------------------------------------------------------------------------------
# the problem (inputs that stay constant over a rollout) and the carry


@functools.partial(_register, static=("pshape", "W"))
@dataclass(frozen=True)
class BubbleSource:
    """A Bubble Bath polytope source: the world's map with O padded once for the static gather window.

    Built by :func:`bubble_bath_source`; with it, :func:`mpc_arguments` builds the Bubble Bath polytope
    (``jaxguide.corridors``) at every MPC step from the measured position and velocity, under
    stop_gradient (Bubble Bath is piecewise: argmin, K-nearest, an LP), and applies it to every stage.
    """

    map: Any
    Oflat: Any
    pshape: tuple = ()
    W: tuple = ()


def bubble_bath_source(vmap, params: Params) -> BubbleSource:
    """A :class:`BubbleSource` for a ``jaxguide.voxels.VoxelMap`` (O = occupied & explored)."""
    from jaxguide.corridors._common import pad_obstacles
    from jaxguide.corridors.bubble_bath import bubble_window

    W = tuple(int(w) for w in bubble_window(params, np.asarray(vmap.voxel)))
    Oflat, pshape = pad_obstacles(vmap, W)
    return BubbleSource(vmap, Oflat, tuple(int(p) for p in pshape), W)


def _bubble_polytope(src: BubbleSource, r, v, params: Params):
    from jaxguide.corridors.bubble_bath import DEFAULT_CHILDREN, _core

    src = jax.tree_util.tree_map(jax.lax.stop_gradient, src)
    P = _core(src.map, src.Oflat, src.pshape, src.W, jax.lax.stop_gradient(r), jax.lax.stop_gradient(v), params,
              False, "pyramid", DEFAULT_CHILDREN, 1e-9, jnp.asarray(src.map.voxel))
    return (jax.lax.stop_gradient(P.F).astype(r.dtype), jax.lax.stop_gradient(P.f).astype(r.dtype),
            P.plane_mask, P.status)


@functools.partial(_register, static=("has_world", "has_poly"))
@dataclass(frozen=True)
class Problem:
    """Rollout inputs constant over time.

    Attributes:
        params: Params (controller's model and the guidance parameters; vmappable).
        path: f[L_max, 3] waypoints (m); rows >= path_len are padding.
        path_len: int32 number of valid waypoints (>= 1).
        F, f, plane_mask: the fixed polytope (f[n_p, 3], f[n_p], bool[n_p]).
        goal_hold: seconds the goal is held before the member is done (inf: never).
        world: :class:`World` or None (then ``has_world`` is False).
        has_world: static flag.
        poly: :class:`BubbleSource` or None (then the fixed box polytope F, f is used).
        has_poly: static flag.
    """

    params: Any
    path: Any
    path_len: Any
    F: Any
    f: Any
    plane_mask: Any
    goal_hold: Any
    world: Any = None
    has_world: bool = False
    poly: Any = None
    has_poly: bool = False


def _box(lo, hi, n_p, dtype):
    try:  # the corridors engineer's box when present (same convention: rows 6.. are padding)
        from jaxguide.corridors import box_polytope

        P = box_polytope(lo, hi, n_p)
        return P.F.astype(dtype), P.f.astype(dtype), P.plane_mask
    except ImportError:
        eye = jnp.eye(3, dtype=dtype)
        F = jnp.zeros((n_p, 3), dtype).at[:6].set(jnp.concatenate([eye, -eye]))
        f = jnp.ones((n_p,), dtype).at[:6].set(jnp.concatenate([hi, -lo]).astype(dtype))
        return F, f, jnp.arange(n_p) < 6


def make_problem(params: Params, path, path_len=None, world: World | None = None, box_margin=1.0, goal_hold=2.0,
                 polytope_source: BubbleSource | None = None):
    """Build and check a :class:`Problem` (the API boundary: shapes and ranges raise here).

    Every concrete parameter is checked by ``jaxguide.params.check`` (traced ones, under jit / vmap,
    are skipped).

    Args:
        params: Params.
        path: f[L_max, 3] waypoints (m).
        path_len: number of valid waypoints, 1 <= path_len <= L_max (default L_max).
        world: optional :class:`World` (distance transform of the map).
        box_margin: margin (m) of the fixed box polytope around the path's bounding box, > 0.
        goal_hold: seconds to hold the goal before done, > 0 (inf: never done on the goal).
        polytope_source: optional :class:`BubbleSource`: a Bubble Bath polytope at every MPC step
            instead of the fixed box.
    """
    check(params, None, "make_problem")  # every field (generated from SPECS); traced values are skipped
    if not isinstance(path, jax.core.Tracer):
        path = np.asarray(path)
        if path.dtype.kind != "f":
            path = path.astype(jnp.asarray(1.0).dtype)
    if path.ndim != 2 or path.shape[1] != 3 or path.shape[0] < 1:
        raise ParameterError(f"path must have shape [L_max >= 1, 3], got {path.shape}")
    L = path.shape[0]
    path_len = L if path_len is None else path_len
    if not isinstance(path_len, jax.core.Tracer):
        pl = int(path_len)
        if not 1 <= pl <= L:
            raise ParameterError(f"path_len = {path_len} must lie in [1, L_max = {L}]")
        if not isinstance(path, jax.core.Tracer) and not np.all(np.isfinite(np.asarray(path)[:pl])):
            raise ParameterError("path contains NaN or inf in its first path_len rows")
    if not (float(box_margin) > 0):
        raise ParameterError(f"box_margin = {box_margin} must be > 0 m")
    if not (float(goal_hold) > 0):
        raise ParameterError(f"goal_hold = {goal_hold} must be > 0 s")
    path = jnp.asarray(path)
    path_len = jnp.asarray(path_len, jnp.int32)
    valid = (jnp.arange(L) < path_len)[:, None]
    big = jnp.asarray(jnp.finfo(path.dtype).max, path.dtype)
    lo = jax.lax.stop_gradient(jnp.min(jnp.where(valid, path, big), axis=0) - box_margin)
    hi = jax.lax.stop_gradient(jnp.max(jnp.where(valid, path, -big), axis=0) + box_margin)
    g = params.guidance
    F, f, pm = _box(lo, hi, g.n_az * g.n_el, path.dtype)
    return Problem(params, path, path_len, F, f, pm, jnp.asarray(goal_hold, path.dtype), world, world is not None,
                   polytope_source, polytope_source is not None)


@functools.partial(_register, static=())
@dataclass(frozen=True)
class Carry:
    """The scan's carry (one member).

    Attributes:
        plant: plant state (``mjx.Data`` or :class:`sims.quadcopter.RigidState`).
        delta: f[2], thrust state [u1 (N), du1 (N/s)].
        lam: f[4], the held virtual input; r_ref f[3], psi_ref f: its error-coordinate origin.
        psi_f: f, carried final yaw (3.12).
        ctrl: controller state (``prev`` of the MPC).
        s: int32, MPC steps done; n_phys: int32, physics steps done.
        status: int32, rollout bits (DIVERGED, DONE, GOAL_REACHED, CLAMPED).
        done: bool.
        not_ok_run: int32 consecutive MPC steps whose controller status is not ``ok`` (jaxguide.status.ok);
        n_infeas: int32 total PRIMAL_INFEASIBLE steps; n_not_ok: int32 total not-ok steps (those included).
        n_clamped: int32 physics steps with at least one clamped rotor command.
        goal_time: f, first time (s) the goal criterion held (inf if never).
        thrust: f[4], the last rotor command applied (N, before clamping; hover at time 0).
    """

    plant: Any
    delta: Any
    lam: Any
    r_ref: Any
    psi_ref: Any
    psi_f: Any
    ctrl: Any
    s: Any
    n_phys: Any
    status: Any
    done: Any
    not_ok_run: Any
    n_infeas: Any
    n_not_ok: Any
    n_clamped: Any
    goal_time: Any
    thrust: Any


class Records(NamedTuple):
    """Per-MPC-step records of a chunk (leading axis n; vmap adds a batch axis in front).

    t: f[n] time (s) at the start of the step; x: f[n, 12] state there; delta: f[n, 2];
    lam: f[n, 4]; r_ref: f[n, 3]; psi_ref: f[n]; psi_f: f[n]; k, i: int32[n];
    ctrl_status: int32[n] (the controller's status word); ctrl_iterations: int32[n] (the MPC's
    interior-point iterations, 0 for controllers without); status: int32[n] (rollout bits after the step);
    done: bool[n]; thrust: f[n, 4] last rotor command (N) of the interval; thrust_min, thrust_max:
    f[n, 4] over the interval (commands, before clamping); max_tilt: f[n] max(|phi|, |theta|) over
    the interval's physics steps (rad); n_clamped: int32[n] physics steps with clamping;
    phys_x: f[n, n_sub, 12] and phys_thrust: f[n, n_sub, 4] physics-rate states (after each step) and
    commands, only with ``record_physics`` (else None).
    """

    t: Any
    x: Any
    delta: Any
    lam: Any
    r_ref: Any
    psi_ref: Any
    psi_f: Any
    k: Any
    i: Any
    ctrl_status: Any
    ctrl_iterations: Any
    status: Any
    done: Any
    thrust: Any
    thrust_min: Any
    thrust_max: Any
    max_tilt: Any
    n_clamped: Any
    phys_x: Any = None
    phys_thrust: Any = None


# ----------------------------------------------------------------------------------------------
# per-step construction of the MPC arguments


def _segment(s, path_len, n_t):
    """(k, i, hold) at MPC step s (see the module docstring)."""
    n_seg = jnp.maximum(path_len - 1, 0)
    hold = s >= n_t * n_seg
    k = jnp.clip(jnp.minimum(s // n_t, path_len - 2), 0, None)
    i = jnp.where(hold, 0, s % n_t)
    return k.astype(jnp.int32), i.astype(jnp.int32), hold


def _window(path, path_len, k, nu_s):
    idx = k + jnp.arange(nu_s + 2)
    mask = idx < path_len
    w = jnp.take(path, jnp.clip(idx, 0, path.shape[0] - 1), axis=0)
    last = jnp.take(path, jnp.clip(path_len - 1, 0, path.shape[0] - 1), axis=0)
    return jnp.where(mask[:, None], w, last), mask  # padding repeats the last waypoint (finite)


def _psi_f(window, mask, psi_prev, nu_s, guidance):
    """(3.12) on the window's terminal segment; kept when vertical or when there is no segment."""
    n_valid = jnp.sum(mask.astype(jnp.int32))
    j = jnp.clip(jnp.minimum(nu_s, n_valid - 1), 1, nu_s + 1)  # terminal waypoint index in the window
    a = jnp.take(window, j - 1, axis=0)
    b = jnp.take(window, j, axis=0)
    d = b - a
    has_seg = (n_valid >= 2) & (jnp.sum(d * d) > 0)
    b_safe = jnp.where(has_seg, b, a + jnp.array([1.0, 0.0, 0.0], a.dtype))  # NaN-safe for a zero segment
    psi = linearization.psi_final(a, b_safe, psi_prev, guidance)
    return jnp.where(has_seg, psi, psi_prev)


def _nearest_O(world: World, p, sensing_radius):
    """(centre f[3] of the O voxel nearest to p, valid bool) from the distance transform."""
    shape = jnp.asarray(world.d2.shape, jnp.int32)
    idx = jnp.floor((p - world.origin) / world.voxel + 0.5).astype(jnp.int32)
    inside = jnp.all((idx >= 0) & (idx < shape))
    idx = jnp.clip(idx, 0, shape - 1)
    n = world.nearest[idx[0], idx[1], idx[2]]
    c = world.origin + n * world.voxel
    dist = jnp.linalg.norm(c - p)
    ok = world.has_O & inside & jnp.all(n >= 0) & (dist <= sensing_radius)
    return jnp.where(ok, c, p), jnp.where(world.has_O & inside & jnp.all(n >= 0), dist, NO_WORLD_DISTANCE), ok


def mpc_arguments(problem: Problem, chi0, s, psi_prev) -> tuple[MPCInputs, Any, Any]:
    """The MPC's arguments at MPC step s (see the module docstring).

    Returns:
        (inputs, k, hold).
    """
    params = problem.params
    g = params.guidance
    nu_s, n_t = g.nu_s, g.n_t
    k, i, hold = _segment(s, problem.path_len, n_t)
    window, wmask = _window(problem.path, problem.path_len, k, nu_s)
    psi_f = jnp.where(hold, psi_prev, _psi_f(window, wmask, psi_prev, nu_s, g))
    dtype = window.dtype
    if problem.has_world:
        world = jax.tree_util.tree_map(jax.lax.stop_gradient, problem.world)
        rO, _, okO = jax.vmap(lambda p: _nearest_O(world, p, g.sensing_radius))(window[:nu_s])
        okO = okO & wmask[:nu_s]
        n_valid = jnp.sum(wmask.astype(jnp.int32))
        term = jnp.take(window, jnp.clip(jnp.minimum(nu_s, n_valid - 1), 0, nu_s + 1), axis=0)
        _, d_term, _ = _nearest_O(world, term, jnp.inf)
        rO = jax.lax.stop_gradient(rO)
        d_term = jax.lax.stop_gradient(d_term).astype(dtype)
    else:
        rO = jnp.zeros((nu_s, 3), dtype)
        okO = jnp.zeros((nu_s,), bool)
        d_term = jnp.asarray(NO_WORLD_DISTANCE, dtype)
    if problem.has_poly:
        F, f, pm, _ = _bubble_polytope(problem.poly, chi0[0:3], chi0[3:6], params)
    else:
        F, f, pm = jax.lax.stop_gradient(problem.F), jax.lax.stop_gradient(problem.f), problem.plane_mask
    inputs = MPCInputs(chi0, i, window, wmask, F, f, pm, rO, okO, d_term, psi_f, params)
    return inputs, k, hold


def initial_state(params: Params, path, path_len=None, r0=None, psi0=None):
    """x0[12] at rest at r0 (default the first waypoint) with yaw psi0 (default the first psi_f)."""
    problem = make_problem(params, path, path_len)
    r0 = problem.path[0] if r0 is None else jnp.asarray(r0, problem.path.dtype)
    if psi0 is None:
        window, wmask = _window(problem.path, problem.path_len, jnp.int32(0), params.guidance.nu_s)
        psi0 = _psi_f(window, wmask, jnp.asarray(0.0, r0.dtype), params.guidance.nu_s, params.guidance)
    z = jnp.zeros(3, r0.dtype)
    return jnp.concatenate([r0, jnp.stack([0.0 * psi0, 0.0 * psi0, jnp.asarray(psi0, r0.dtype)]), z, z])


# ----------------------------------------------------------------------------------------------
# the loop


def substeps(params: Params, plant: quad.Plant) -> int:
    """n_sub = dT / h (static): the physics steps per MPC step; dT must be a multiple of h."""
    dT = np.asarray(params.guidance.dT, float)
    h = float(np.asarray(plant.h))
    if dT.size > 1 and not np.allclose(dT, dT.flat[0]):
        raise ParameterError("dT must be the same for every member of a batch (it fixes the scan length)")
    dT = float(dT.flat[0])
    n = round(dT / h)
    if n < 1 or abs(n * h - dT) > 1e-6 * max(dT, 1.0):  # h may be a float32 0.002
        raise ParameterError(f"dT = {dT} s must be a positive multiple of the physics step h = {h} s")
    return n


def _tree_where(c, a, b):
    return jax.tree_util.tree_map(lambda x, y: jnp.where(c, x, y), a, b)


def init_carry(problem: Problem, x0, plant: quad.Plant, controller: Controller = LINEAR, delta0=None) -> Carry:
    """The carry at time 0 (x0[12], thrust state delta0 = [m g, 0] by default)."""
    params = problem.params
    dtype = problem.path.dtype
    x0 = jnp.asarray(x0, dtype)
    v = params.vehicle
    if delta0 is None:
        delta0 = jnp.stack([jnp.asarray(v.m * v.g, dtype), jnp.zeros((), dtype)])
    z = jnp.zeros((), dtype)
    return Carry(
        plant=quad.plant_init(plant, x0),
        delta=jnp.asarray(delta0, dtype),
        lam=jnp.zeros(4, dtype),
        r_ref=x0[0:3],
        psi_ref=x0[5],
        psi_f=x0[5],
        ctrl=controller.init(params),
        s=jnp.int32(0),
        n_phys=jnp.int32(0),
        status=jnp.int32(0),
        done=jnp.asarray(False),
        not_ok_run=jnp.int32(0),
        n_infeas=jnp.int32(0),
        n_not_ok=jnp.int32(0),
        n_clamped=jnp.int32(0),
        goal_time=z + jnp.inf,
        thrust=jnp.full(4, 0.25, dtype) * (v.m * v.g),
    )


def _physics_step(problem: Problem, plant: quad.Plant, goal, c: Carry, dtype):
    """One physics step under the held (lam, r_ref, psi_ref); freezes a member that leaves the domain."""
    params = problem.params
    v = params.vehicle
    h = plant.h.astype(dtype)
    x = quad.plant_read(plant, c.plant).astype(dtype)
    xa = jnp.concatenate([x, c.delta])
    w = linearization.zeta(xa, c.lam, params, c.r_ref, c.psi_ref)
    u = jnp.concatenate([c.delta[0:1], w[1:4]])
    T = dynamics.mixer(v) @ u
    new_plant, clamped = quad.plant_step(plant, c.plant, T)
    new_delta = linearization.thrust_update(c.delta, w[0], h)
    xn = quad.plant_read(plant, new_plant).astype(dtype)
    lim = jnp.pi / 2 - params.guidance.eps_att
    bad = (
        ~jnp.all(jnp.isfinite(xn))
        | ~jnp.all(jnp.isfinite(new_delta))
        | (jnp.abs(xn[3]) >= lim)
        | (jnp.abs(xn[4]) >= lim)
        | (new_delta[0] <= 0)
    )
    active = ~c.done
    diverged = active & bad
    keep = c.done | bad
    plant_s = _tree_where(keep, c.plant, new_plant)
    delta_s = jnp.where(keep, c.delta, new_delta)
    x_s = jnp.where(keep, x, xn)
    any_clamp = active & ~bad & jnp.any(clamped)
    t_new = (c.n_phys + 1).astype(dtype) * h
    at_goal = (jnp.linalg.norm(x_s[0:3] - goal) <= GOAL_TOL_POS) & (jnp.linalg.norm(x_s[6:9]) <= GOAL_TOL_VEL)
    first_goal = active & ~diverged & at_goal & ~jnp.isfinite(c.goal_time)
    goal_time = jnp.where(first_goal, t_new, c.goal_time)
    goal_done = active & ~diverged & (t_new - goal_time >= problem.goal_hold)
    status = c.status
    status = status | jnp.where(diverged, jnp.int32(_RAW_BITS), 0)
    status = status | jnp.where(any_clamp, jnp.int32(int(Status.CLAMPED)), 0)
    status = status | jnp.where(jnp.isfinite(goal_time), jnp.int32(int(Status.GOAL_REACHED)), 0)
    status = status | jnp.where(goal_done, jnp.int32(int(Status.DONE)), 0)
    T_s = jnp.where(keep, c.thrust, T)  # frozen members report their last applied command
    c = Carry(
        plant=plant_s, delta=delta_s, lam=c.lam, r_ref=c.r_ref, psi_ref=c.psi_ref, psi_f=c.psi_f, ctrl=c.ctrl,
        s=c.s, n_phys=c.n_phys + 1, status=status, done=c.done | diverged | goal_done,
        not_ok_run=c.not_ok_run, n_infeas=c.n_infeas, n_not_ok=c.n_not_ok,
        n_clamped=c.n_clamped + any_clamp.astype(jnp.int32),
        goal_time=goal_time, thrust=T_s,
    )
    tilt = jnp.maximum(jnp.abs(x_s[3]), jnp.abs(x_s[4]))
    return c, (x_s, T_s, tilt, any_clamp)


def _mpc_step(problem: Problem, plant: quad.Plant, controller: Controller, n_sub: int, record_physics: bool,
              c: Carry):
    params = problem.params
    dtype = problem.path.dtype
    goal = jnp.take(problem.path, jnp.clip(problem.path_len - 1, 0, problem.path.shape[0] - 1), axis=0)
    x = quad.plant_read(plant, c.plant).astype(dtype)
    t0 = c.n_phys.astype(dtype) * plant.h.astype(dtype)
    xa = jnp.concatenate([x, c.delta])
    chi0 = linearization.chi_of_state(xa, params.vehicle)
    inputs, k, _ = mpc_arguments(problem, chi0, c.s, c.psi_f)
    lam, r_ref, psi_ref, cstatus, ctrl = controller.step(c.ctrl, inputs)
    cstatus = jnp.asarray(cstatus, jnp.int32)
    # a controller that returns a non-finite input or origin ends the member (DIVERGED | DONE) before it
    # is applied: its last finite outputs and controller state are kept
    finite = jnp.all(jnp.isfinite(lam)) & jnp.all(jnp.isfinite(r_ref)) & jnp.isfinite(psi_ref)
    bad_ctrl = ~c.done & ~finite
    c = dataclasses.replace(c, done=c.done | bad_ctrl,
                            status=c.status | jnp.where(bad_ctrl, jnp.int32(_RAW_BITS), 0))
    active = ~c.done
    # a done member keeps its last controller outputs (its plant is frozen anyway)
    lam = jnp.where(active, lam.astype(dtype), c.lam)
    r_ref = jnp.where(active, r_ref.astype(dtype), c.r_ref)
    psi_ref = jnp.where(active, jnp.asarray(psi_ref, dtype), c.psi_ref)
    iters = jnp.asarray(getattr(ctrl, "iterations", 0), jnp.int32)
    ctrl = _tree_where(active, ctrl, c.ctrl)
    # the one truth test: infeasible, unconverged, invalid-input, nonconvex ... steps all count
    not_ok = active & ~ok(cstatus)
    infeasible = active & ((cstatus & jnp.int32(int(Status.PRIMAL_INFEASIBLE))) != 0)
    not_ok_run = jnp.where(not_ok, c.not_ok_run + 1, jnp.where(active, 0, c.not_ok_run))
    stop = active & (not_ok_run >= params.guidance.n_infeas)
    c = Carry(
        plant=c.plant, delta=c.delta, lam=lam, r_ref=r_ref, psi_ref=psi_ref,
        psi_f=jnp.where(active, inputs.psi_f, c.psi_f), ctrl=ctrl, s=c.s + active.astype(jnp.int32),
        n_phys=c.n_phys, status=c.status | jnp.where(stop, jnp.int32(int(Status.DONE)), 0),
        done=c.done | stop, not_ok_run=not_ok_run, n_infeas=c.n_infeas + infeasible.astype(jnp.int32),
        n_not_ok=c.n_not_ok + not_ok.astype(jnp.int32), n_clamped=c.n_clamped, goal_time=c.goal_time, thrust=c.thrust,
    )
    start = c

    def body(cc, _):
        cc, out = _physics_step(problem, plant, goal, cc, dtype)
        return cc, out

    c, (xs, Ts, tilts, clamps) = jax.lax.scan(body, c, None, length=n_sub)
    rec = Records(
        t=t0, x=x, delta=start.delta, lam=lam, r_ref=r_ref, psi_ref=psi_ref, psi_f=start.psi_f, k=k,
        i=inputs.i, ctrl_status=cstatus, ctrl_iterations=iters, status=c.status, done=c.done, thrust=Ts[-1],
        thrust_min=jnp.min(Ts, axis=0), thrust_max=jnp.max(Ts, axis=0), max_tilt=jnp.max(tilts),
        n_clamped=jnp.sum(clamps.astype(jnp.int32)),
        phys_x=xs if record_physics else None, phys_thrust=Ts if record_physics else None,
    )
    return c, rec


@functools.partial(jax.jit, static_argnames=("controller", "n", "n_sub", "record_physics"))
def run_chunk(plant: quad.Plant, problem: Problem, carry: Carry, n: int, *, controller: Controller = LINEAR,
              n_sub: int, record_physics: bool = False):
    """Advance one member by n MPC steps (n n_sub physics steps): ``(carry, records)``, jitted.

    Args:
        plant: the plant (not vmapped).
        problem: :class:`Problem`.
        carry: :class:`Carry` from :func:`init_carry` or a previous chunk.
        n: static number of MPC steps.
        controller: static :class:`Controller`.
        n_sub: static physics steps per MPC step (:func:`substeps`).
        record_physics: also record physics-rate states and commands.
    """
    step = functools.partial(_mpc_step, problem, plant, controller, n_sub, record_physics)
    return jax.lax.scan(lambda c, _: step(c), carry, None, length=n)


def make_chunk(plant: quad.Plant, problem: Problem, controller: Controller = LINEAR, record_physics=False,
               batched: bool = False, problem_axis=0):
    """``chunk(carry, n) -> (carry, records)`` for this plant and problem (jitted; vmapped if ``batched``).

    With ``batched``, the carry has a leading batch axis and ``problem`` is mapped along ``problem_axis``
    (0: one problem per member, e.g. a parameter sweep; None: shared).
    """
    n_sub = substeps(problem.params, plant)
    if not batched:
        return lambda carry, n: run_chunk(plant, problem, carry, n, controller=controller, n_sub=n_sub,
                                          record_physics=record_physics)
    fn = _batched_chunk(controller, n_sub, record_physics, problem_axis)
    return lambda carry, n: fn(plant, problem, carry, n)


@functools.lru_cache(maxsize=64)
def _batched_chunk(controller, n_sub, record_physics, problem_axis):
    def one(plant, problem, carry, n):
        step = functools.partial(_mpc_step, problem, plant, controller, n_sub, record_physics)
        return jax.lax.scan(lambda c, _: step(c), carry, None, length=n)

    def run(plant, problem, carry, n):
        return jax.vmap(lambda pr, ca: one(plant, pr, ca, n), in_axes=(problem_axis, 0))(problem, carry)

    return jax.jit(run, static_argnums=(3,))


def rollout(params: Params, x0, path, path_len=None, n_steps: int = 20, *, world: World | None = None,
            plant: quad.Plant | None = None, controller: Controller = LINEAR, delta0=None, box_margin=1.0,
            goal_hold=2.0, record_physics=False):
    """One closed-loop rollout of ``n_steps`` MPC steps (see the module docstring for the signature).

    Returns:
        (final :class:`Carry`, :class:`Records` with leading axis n_steps).
    """
    plant = plant or quad.mjx_plant(params.vehicle)
    problem = make_problem(params, path, path_len, world, box_margin, goal_hold)
    _check_x0(x0)
    carry = init_carry(problem, x0, plant, controller, delta0)
    n_sub = substeps(params, plant)
    return run_chunk(plant, problem, carry, int(n_steps), controller=controller, n_sub=n_sub,
                     record_physics=record_physics)


def _check_x0(x0):
    if isinstance(x0, jax.core.Tracer):
        return
    a = np.asarray(x0)
    if a.shape[-1:] != (12,):
        raise ParameterError(f"x0 must have shape [..., 12] (r, phi, theta, psi, v, omega), got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ParameterError("x0 contains NaN or inf")
    if np.any(np.abs(a[..., 3:5]) >= math.pi / 2):
        raise ParameterError("x0's roll and pitch must lie in (-pi/2, pi/2)")


def batched_rollout(params: Params, x0, path, path_len=None, n_steps: int = 20, *, params_batched: bool = True,
                    world: World | None = None, plant: quad.Plant | None = None, controller: Controller = LINEAR,
                    delta0=None, box_margin=1.0, goal_hold=2.0, record_physics=False):
    """A batch of rollouts: x0[B, 12] and, if ``params_batched``, params with a leading batch axis B.

    The plant (physical model) is shared; path, path_len and world are shared.  delta0 is f[B, 2] or None.

    Returns:
        (Carry with leading axis B, Records with leading axes [B, n_steps]).
    """
    x0 = jnp.asarray(x0)
    _check_x0(x0)
    if x0.ndim != 2:
        raise ParameterError(f"x0 must have shape [B, 12], got {x0.shape}")
    B = x0.shape[0]
    if plant is None:
        v0 = jax.tree_util.tree_map(lambda a: np.asarray(a)[0] if params_batched else a, params.vehicle)
        plant = quad.mjx_plant(v0)
    path = jnp.asarray(path)
    pax = 0 if params_batched else None
    if params_batched:
        problem = jax.vmap(lambda p: make_problem(p, path, path_len, world, box_margin, goal_hold))(params)
    else:
        problem = make_problem(params, path, path_len, world, box_margin, goal_hold)
    if delta0 is None:
        carry = jax.vmap(lambda pr, x: init_carry(pr, x, plant, controller), in_axes=(pax, 0))(problem, x0)
    else:
        carry = jax.vmap(lambda pr, x, d: init_carry(pr, x, plant, controller, d), in_axes=(pax, 0, 0))(
            problem, x0, jnp.asarray(delta0))
    del B
    fn = _batched_chunk(controller, substeps(params, plant), record_physics, pax)
    return fn(plant, problem, carry, int(n_steps))
