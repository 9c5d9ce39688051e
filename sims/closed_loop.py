"""The closed loop: a controller (``jaxguide.MPC`` by default) on the quadcopter plant, brax style.

::

    loop = ClosedLoop(plant, jg.MPC(), corridors="bubble_bath")
    state = loop.reset(params, x0, traj, world)     # LoopState: fixed max shapes + masks
    state, records = loop.run(state, n)             # jit-compiled; vmap and grad through it

Every MPC step (dT = ``params.guidance.dT``) the controller is called once on the state read from the
plant with the reference of :mod:`sims.references` and a polytope (Bubble Bath on the world at the
measured position and velocity, or a fixed box around the trajectory's bounding box plus
``box_margin``, padded to n_az n_el planes; under stop_gradient); its virtual input lambda and
error-coordinate origin (r_ref, psi_ref) are then held for the ``n_sub = dT / h`` physics steps of
the interval.  At every physics step h::

    xa  = [x (read from the plant), delta]
    w   = zeta(xa, lambda, params, r_ref, psi_ref)            (3.17)/(3.20), error coordinates
    T   = M_Tu [delta_0, w_2, w_3, w_4]                         (3.8)
    delta <- thrust_update(delta, w_1, h)                       (3.23), erratum 11
    plant <- plant_step(plant, clip(T, 0, T_max))              one MJX (or rigid-body) step

The trajectory, the world and the parameters are part of the :class:`LoopState` (leaves of fixed
shape), so a new trajectory of the same L_max, a map update or new parameters reuse the compiled
loop.  Done criteria: a non-finite state, |phi| or |theta| >= pi/2 - eps_att, u1 <= 0 (each sets
DIVERGED | DONE and the member's plant and thrust state are frozen at the last good values, so no NaN
reaches the state or the records), a controller status that is not ``ok`` (:func:`jaxguide.ok`) on
n_infeas consecutive MPC steps (DONE), or the goal held for ``goal_hold`` seconds (DONE).  A single
not-ok step is counted and, with ``fallback="elastic"`` (the default), applied as the controller returned
it (the MPC's elastic solution; its hover command on INVALID_INPUT); with ``fallback="hover"`` the loop
applies its own hover command instead: lambda = 0 with the error-coordinate origin at the *hold point*
(the position and yaw measured at the first step of the not-ok run), so that (3.17)'s pre-stabilizing
Hurwitz law alone brings the UAV to rest there (linear and exponentially stable wherever the
linearization is defined; no solver output is applied while the solver fails).  With ``yaw_margin``
(rad) the final yaw psi_f (3.12) handed to the controller is kept within psi_max - yaw_margin of the
measured yaw (a yaw reference governor): a path whose heading turns by more than psi_max between
segments (a stair climbed up, then left backward: psi_f jumps by pi) would otherwise put the measured
state outside the yaw bound (3.34), an infeasible QP at every step until the yaw catches up; governed,
psi_f approaches the path's heading at the pace the yaw follows.  The goal (the
trajectory's last waypoint) is reached when ||r - goal|| <=
0.1 m and ||v|| <= 0.1 m/s (GOAL_REACHED; ``goal_time`` is the first such physics step's time).
Rotor commands outside [0, T_max] are clamped and counted (CLAMPED).  Everything is differentiable
w.r.t. the float leaves of ``params`` and of ``x0`` (autodiff through MJX; polytopes and world
lookups are under stop_gradient).
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxguide import dynamics, linearization
from jaxguide.params import ParameterError, Params, check, check_batch
from jaxguide.status import Status, ok
from sims import quadcopter as quad
from sims.references import reference_at

GOAL_TOL_POS = 0.1  #: goal reached when ||r - goal|| <= this (m) ...
GOAL_TOL_VEL = 0.1  #: ... and ||v|| <= this (m/s)
CORRIDORS = ("bubble_bath", "box", "recorded")
FALLBACKS = ("elastic", "hover")
_RAW_BITS = int(Status.DIVERGED | Status.DONE)


def _register(static=()):
    def deco(cls):
        names = list(cls.__dataclass_fields__)
        data = [n for n in names if n not in static]
        return jax.tree_util.register_dataclass(cls, data_fields=data, meta_fields=list(static))

    return deco


@_register(static=("n_sub", "mapped"))
@dataclasses.dataclass(frozen=True)
class LoopState:
    """The closed loop's state (one member; vmap adds a leading axis to every leaf).

    Attributes:
        params: :class:`jaxguide.Params` (the controller's model and the guidance parameters).
        waypoints: f[L_max, 3] the trajectory (m); rows >= length repeat the last valid one.
        length: int32 valid waypoints (>= 1).
        world: the ``jaxguide.World`` (or None: no obstacle lookups, box corridors only).
        box: ``jaxguide.corridors.Polytope``, the fixed box (used with ``corridors="box"``).
        goal_hold: seconds the goal is held before the member is done (inf: never).
        plant: plant state (``mjx.Data`` or ``sims.quadcopter.RigidState``).
        delta: f[2] thrust state [u1 (N), du1 (N/s)].
        lam: f[4] the held virtual input; r_ref f[3], psi_ref f: its error-coordinate origin.
        psi_f: f carried final yaw (3.12).
        ctrl: the controller's state (``jaxguide.MPCState`` for the MPC).
        s: int32 MPC steps done; n_phys: int32 physics steps done.
        status: int32 loop bits (DIVERGED, DONE, GOAL_REACHED, CLAMPED).  done: bool.
        not_ok_run: int32 consecutive not-ok controller steps; n_not_ok: int32 total not-ok steps;
        n_infeas: int32 total PRIMAL_INFEASIBLE steps (among the not-ok ones).
        n_clamped: int32 physics steps with a clamped rotor command.
        r_hold: f[3], psi_hold: f the hold point of the current not-ok run (``fallback="hover"``).
        goal_time: f first time (s) the goal criterion held (inf if never).
        thrust: f[4] the last rotor command applied (N, before clamping).
        recorded: ``corridors="recorded"`` only: the polytopes of an earlier run (``Records.poly``, leading
            axis n steps), step s uses row min(s, n - 1); else None.
        n_sub: static physics steps per MPC step.
        mapped: static; None for one member, else the names of the fields with a leading batch axis
            (a batch from :meth:`ClosedLoop.reset` with x0 [B, 12]: the world and the trajectory are shared).
    """

    params: Any
    waypoints: Any
    length: Any
    world: Any
    box: Any
    goal_hold: Any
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
    n_not_ok: Any
    n_infeas: Any
    n_clamped: Any
    goal_time: Any
    thrust: Any
    r_hold: Any
    psi_hold: Any
    recorded: Any = None
    n_sub: int = 1
    mapped: tuple | None = None

    @property
    def goal(self):
        return jnp.take(self.waypoints, jnp.clip(self.length - 1, 0, self.waypoints.shape[-2] - 1), axis=-2)


class Records(NamedTuple):
    """Per-MPC-step records of :meth:`ClosedLoop.run` (leading axis n; vmap adds a batch axis in front).

    t: f[n] time (s) at the start of the step; x: f[n, 12] state there; delta: f[n, 2]; lam: f[n, 4];
    r_ref: f[n, 3]; psi_ref, psi_f: f[n]; k, i: int32[n]; ctrl_status: int32[n] (the controller's
    status word); ctrl_iterations: int32[n] (interior-point iterations, 0 for controllers without);
    warm_started: bool[n]; active: bool[n] (the member was not done at the start of the step);
    status: int32[n] (loop bits after the step); done: bool[n]; thrust: f[n, 4] last rotor command (N)
    of the interval; thrust_min, thrust_max: f[n, 4] over the interval (before clamping); max_tilt:
    f[n] max(|phi|, |theta|) over the interval (rad); n_clamped: int32[n] physics steps with clamping;
    phys_x: f[n, n_sub, 12] and phys_thrust: f[n, n_sub, 4] physics-rate states (after each step) and
    commands, only with ``record_physics`` (else None); poly: the step's polytope (``Polytope`` with F
    f[n, n_p, 3], f f[n, n_p], plane_mask, status; info dropped), only with ``record_polytopes`` (else None).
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
    warm_started: Any
    active: Any
    status: Any
    done: Any
    thrust: Any
    thrust_min: Any
    thrust_max: Any
    max_tilt: Any
    n_clamped: Any
    phys_x: Any = None
    phys_thrust: Any = None
    poly: Any = None


# ----------------------------------------------------------------------------------------------
# checks and set-up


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


def check_x0(x0) -> None:
    """x0[..., 12] finite, roll and pitch inside (-pi/2, pi/2) (concrete values only)."""
    if isinstance(x0, jax.core.Tracer):
        return
    a = np.asarray(x0)
    if a.shape[-1:] != (12,):
        raise ParameterError(f"x0 must have shape [..., 12] (r, phi, theta, psi, v, omega), got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ParameterError("x0 contains NaN or inf")
    if np.any(np.abs(a[..., 3:5]) >= math.pi / 2):
        raise ParameterError("x0's roll and pitch must lie in (-pi/2, pi/2)")


def _trajectory(traj):
    """(waypoints f[L_max, 3], length) of a Trajectory, a Path or an array."""
    if hasattr(traj, "length") and hasattr(traj, "waypoints"):
        return traj.waypoints, traj.length
    wp = traj.waypoints if hasattr(traj, "waypoints") else traj
    return wp, None


def _check_waypoints(waypoints, length):
    if not isinstance(waypoints, jax.core.Tracer):
        waypoints = np.asarray(waypoints)
        if waypoints.dtype.kind != "f":
            waypoints = waypoints.astype(jnp.asarray(1.0).dtype)
    if waypoints.ndim != 2 or waypoints.shape[1] != 3 or waypoints.shape[0] < 1:
        raise ParameterError(f"trajectory waypoints must have shape [L_max >= 1, 3], got {waypoints.shape}")
    L = waypoints.shape[0]
    length = L if length is None else length
    if not isinstance(length, jax.core.Tracer):
        n = int(length)
        if not 1 <= n <= L:
            raise ParameterError(f"trajectory length = {length} must lie in [1, L_max = {L}]")
        if not isinstance(waypoints, jax.core.Tracer):
            valid = np.asarray(waypoints)[:n]
            if not np.all(np.isfinite(valid)):
                raise ParameterError("trajectory waypoints contain NaN or inf in their first `length` rows")
            same = np.flatnonzero(np.all(valid[1:] == valid[:-1], axis=1))
            if len(same):  # the MPC needs distinct consecutive waypoints (Sect. 3.4.3); inside jit: INVALID_INPUT
                raise ParameterError(f"trajectory waypoints {same[0]} and {same[0] + 1} are equal: consecutive valid "
                                     "waypoints must differ (jaxguide.schedule removes repeated points)")
    return jnp.asarray(waypoints), jnp.asarray(length, jnp.int32)


def _box(waypoints, length, margin, n_p):
    from jaxguide.corridors import box_polytope

    valid = (jnp.arange(waypoints.shape[0]) < length)[:, None]
    big = jnp.asarray(jnp.finfo(waypoints.dtype).max, waypoints.dtype)
    lo = jax.lax.stop_gradient(jnp.min(jnp.where(valid, waypoints, big), axis=0) - margin)
    hi = jax.lax.stop_gradient(jnp.max(jnp.where(valid, waypoints, -big), axis=0) + margin)
    P = box_polytope(lo, hi, n_p)
    return dataclasses.replace(P, F=P.F.astype(waypoints.dtype), f=P.f.astype(waypoints.dtype))


def initial_state(params: Params, traj, r0=None, psi0=None):
    """x0[12] at rest at r0 (default the first waypoint) with yaw psi0 (default the first psi_f)."""
    from sims.references import psi_final, window

    waypoints, length = _check_waypoints(*_trajectory(traj))
    r0 = waypoints[0] if r0 is None else jnp.asarray(r0, waypoints.dtype)
    if psi0 is None:
        win, wmask = window(waypoints, length, jnp.int32(0), params.guidance.nu_s)
        psi0 = psi_final(win, wmask, jnp.asarray(0.0, r0.dtype), params.guidance.nu_s, params.guidance)
    z = jnp.zeros(3, r0.dtype)
    return jnp.concatenate([r0, jnp.stack([0.0 * psi0, 0.0 * psi0, jnp.asarray(psi0, r0.dtype)]), z, z])


# ----------------------------------------------------------------------------------------------
# the loop object


@dataclasses.dataclass(frozen=True)
class ClosedLoop:
    """A controller flying a trajectory on a plant (see the module docstring).

    Attributes:
        plant: ``sims.quadcopter.Plant`` (MJX or rigid body; shared by a batch).
        controller: a controller (``init``/``step``, see :mod:`jaxguide.control`); default ``jaxguide.MPC()``.
        corridors: "bubble_bath" (a Bubble Bath polytope on the world at every MPC step; needs a world),
            "box" (the fixed box around the trajectory plus ``box_margin``) or "recorded" (the polytopes of an
            earlier run held fixed, ``reset(..., polytopes=records.poly)``: finite differences and gradients
            then see no polytope switching).
        box_margin: margin (m) of the box, > 0.
        record_physics: also record the physics-rate states and commands.
        fallback: what a not-ok controller step applies: "elastic" (the controller's output as returned)
            or "hover" (lambda = 0 about the hold point; see the module docstring).
        yaw_margin: None (psi_f as (3.12) gives it) or a margin in [0, psi_max) rad: psi_f is kept within
            psi_max - yaw_margin of the measured yaw (the yaw governor; see the module docstring).
        record_polytopes: also record each step's polytope (``Records.poly``).
    """

    plant: Any
    controller: Any = None
    corridors: str = "bubble_bath"
    box_margin: float = 1.0
    record_physics: bool = False
    fallback: str = "elastic"
    yaw_margin: float | None = None
    record_polytopes: bool = False

    def __post_init__(self):
        if self.controller is None:
            from jaxguide.mpc import MPC

            object.__setattr__(self, "controller", MPC())
        if self.corridors not in CORRIDORS:
            raise ParameterError(f"corridors must be one of {CORRIDORS}, got {self.corridors!r}")
        if self.yaw_margin is not None and not 0.0 <= float(self.yaw_margin) < math.pi / 2:
            raise ParameterError(f"yaw_margin = {self.yaw_margin!r} must be None or a float in [0, pi/2) rad")
        if self.fallback not in FALLBACKS:
            raise ParameterError(f"fallback must be one of {FALLBACKS}, got {self.fallback!r}")
        if not float(self.box_margin) > 0:
            raise ParameterError(f"box_margin = {self.box_margin} must be > 0 m")
        for name in ("init", "step"):
            if not callable(getattr(self.controller, name, None)):
                raise TypeError(f"controller must have init and step methods (jaxguide.control), got "
                                f"{type(self.controller).__name__}")

    def reset(self, params: Params, x0, traj, world=None, *, delta0=None, goal_hold: float = 2.0,
              params_axis: int | None = 0, polytopes=None) -> LoopState:
        """The loop state at time 0 (the API boundary: shapes and ranges raise here).

        Args:
            params: :class:`jaxguide.Params` (concrete values are checked; traced ones are not).
            x0: f[12] initial plant state (r, roll, pitch, yaw, v world, body rates), e.g. :func:`initial_state`;
                or f[B, 12] for a batch of B members (then ``run`` vmaps over them).
            traj: a ``jaxguide.Trajectory`` (``waypoints`` f[L_max, 3], ``length``), a planner ``Path`` or an
                array f[L, 3] (all rows valid); shared by a batch.
            world: the ``jaxguide.World`` (obstacle lookups and Bubble Bath), or None (box corridors only);
                shared by a batch (not copied per member).
            delta0: f[2] (f[B, 2] for a batch) thrust state [u1, du1] (default [m g, 0]).
            goal_hold: seconds to hold the goal before done, > 0 (inf: never done on the goal).
            params_axis: for a batch, 0 when every leaf of ``params`` has a leading axis B (a parameter
                sweep: stack presets with ``jax.tree_util.tree_map``), None when they are shared.
            polytopes: ``corridors="recorded"`` only (and needed there): ``Records.poly`` of an earlier run of the
                same batch (leading axes [B,] n).
        """
        if np.ndim(x0) == 2 and params_axis == 0:  # a sweep: every member (concrete ones) is checked
            B = np.shape(x0)[0]
            for path, leaf in jax.tree_util.tree_leaves_with_path(params):
                if np.shape(leaf)[:1] != (B,):
                    raise ParameterError(f"params_axis=0: every parameter needs a leading batch axis of x0's B = {B}; "
                                         f"params{jax.tree_util.keystr(path)} has shape {np.shape(leaf)} (stack "
                                         "presets with jax.tree_util.tree_map, or pass params_axis=None)")
            check_batch(params, B, "ClosedLoop.reset")  # member 0 in full, then the varying fields
        else:
            check(params, None, "ClosedLoop.reset")
        if self.corridors == "bubble_bath" and world is None:
            raise ParameterError("corridors='bubble_bath' needs a world (jaxguide.World); pass world= or use "
                                 "ClosedLoop(..., corridors='box')")
        if (self.corridors == "recorded") != (polytopes is not None):
            raise ParameterError("polytopes= is needed with corridors='recorded' and only there (Records.poly of a "
                                 "run with record_polytopes=True)")
        if not isinstance(goal_hold, jax.core.Tracer) and not float(goal_hold) > 0:
            raise ParameterError(f"goal_hold = {goal_hold} must be > 0 s")
        check_x0(x0)
        waypoints, length = _check_waypoints(*_trajectory(traj))
        n_sub = substeps(params, self.plant)
        x0 = jnp.asarray(x0, waypoints.dtype)
        static = dict(controller=self.controller, box_margin=float(self.box_margin), n_sub=n_sub)
        if x0.ndim == 1:  # one jitted program (cached on disk by the CLI), not hundreds of eager ops
            st = _reset(self.plant, params, x0, delta0, waypoints, length, world, goal_hold, mapped=None,
                        params_axis=None, d_axis=None, **static)
            return st if polytopes is None else dataclasses.replace(st, recorded=polytopes)
        if x0.ndim != 2:
            raise ParameterError(f"x0 must have shape [12] or [B, 12], got {x0.shape}")
        if params_axis not in (0, None):
            raise ParameterError(f"params_axis must be 0 or None, got {params_axis!r}")
        mapped = _MAPPED + (("params",) if params_axis == 0 else ())
        st = _reset(self.plant, params, x0, delta0, waypoints, length, world, goal_hold, mapped=mapped,
                    params_axis=params_axis, d_axis=None if delta0 is None else 0, **static)
        return st if polytopes is None else dataclasses.replace(st, recorded=polytopes, mapped=mapped + ("recorded",))

    def run(self, state: LoopState, n: int):
        """Advance by n MPC steps (n n_sub physics steps): ``(state, Records)``, jit-compiled once per
        (controller, corridors, record_physics, n, shapes); vmap and grad through it."""
        kw = dict(controller=self.controller, corridors=self.corridors,
                  record_physics=(self.record_physics, self.record_polytopes), fallback=self.fallback,
                  yaw_margin=self.yaw_margin)
        if state.mapped is None:
            return _run(self.plant, state, int(n), **kw)
        return _run_batch(self.plant, state, int(n), **kw)


#: the LoopState fields with a batch axis in a batch (params too when they are stacked)
_MAPPED = ("plant", "delta", "lam", "r_ref", "psi_ref", "psi_f", "ctrl", "s", "n_phys", "status", "done",
           "not_ok_run", "n_not_ok", "n_infeas", "n_clamped", "goal_time", "thrust", "r_hold", "psi_hold")


def _init_state(plant, controller, box_margin, params, x0, delta0, waypoints, length, world, goal_hold, n_sub,
                mapped) -> LoopState:
    dtype = waypoints.dtype
    g, v = params.guidance, params.vehicle
    n_p = g.n_az * g.n_el
    if delta0 is None:
        delta0 = jnp.stack([jnp.asarray(v.m * v.g, dtype), jnp.zeros((), dtype)])
    z = jnp.zeros((), dtype)
    return LoopState(
        params=params, waypoints=waypoints, length=length, world=world,
        box=_box(waypoints, length, box_margin, n_p), goal_hold=jnp.asarray(goal_hold, dtype),
        plant=quad.plant_init(plant, x0), delta=jnp.asarray(delta0, dtype), lam=jnp.zeros(4, dtype),
        r_ref=x0[0:3], psi_ref=x0[5], psi_f=x0[5], ctrl=controller.init(params, n_planes=n_p, dtype=dtype),
        s=jnp.int32(0), n_phys=jnp.int32(0), status=jnp.int32(0), done=jnp.asarray(False),
        not_ok_run=jnp.int32(0), n_not_ok=jnp.int32(0), n_infeas=jnp.int32(0), n_clamped=jnp.int32(0),
        goal_time=z + jnp.inf, thrust=jnp.full(4, 0.25, dtype) * (v.m * v.g), r_hold=x0[0:3], psi_hold=x0[5],
        n_sub=n_sub, mapped=mapped,
    )  # fmt: skip


@functools.partial(jax.jit, static_argnames=("controller", "box_margin", "n_sub", "mapped", "params_axis", "d_axis"))
def _reset(plant, params, x0, delta0, waypoints, length, world, goal_hold, *, controller, box_margin, n_sub, mapped,
           params_axis, d_axis):
    def one(p, x, d):
        return _init_state(plant, controller, box_margin, p, x, d, waypoints, length, world, goal_hold, n_sub, mapped)

    if mapped is None:
        return one(params, x0, delta0)
    first = lambda t, ax: jax.tree_util.tree_map(lambda a: a[0], t) if ax == 0 else t
    axes = _axes(jax.eval_shape(one, first(params, params_axis), x0[0], first(delta0, d_axis)), mapped)
    return jax.vmap(one, in_axes=(params_axis, 0, d_axis), out_axes=axes)(params, x0, delta0)


# ----------------------------------------------------------------------------------------------
# one MPC step and its physics steps


def _tree_where(c, a, b):
    return jax.tree_util.tree_map(lambda x, y: jnp.where(c, x, y), a, b)


def _polytope(corridors, c: LoopState, chi0):
    if corridors == "box":
        P = c.box
        return jax.tree_util.tree_map(jax.lax.stop_gradient, P)
    if corridors == "recorded":
        n = c.recorded.F.shape[0]
        row = jnp.minimum(c.s, n - 1)
        return jax.tree_util.tree_map(lambda a: jax.lax.stop_gradient(a[row]), c.recorded)
    from jaxguide.corridors import bubble_bath

    world = jax.tree_util.tree_map(jax.lax.stop_gradient, c.world)
    P = bubble_bath(world, jax.lax.stop_gradient(chi0[0:3]), jax.lax.stop_gradient(chi0[3:6]), c.params,
                    throw=False)
    dt = chi0.dtype
    return dataclasses.replace(P, F=jax.lax.stop_gradient(P.F).astype(dt), f=jax.lax.stop_gradient(P.f).astype(dt))


def _physics_step(plant: quad.Plant, c: LoopState, dtype):
    """One physics step under the held (lam, r_ref, psi_ref); freezes a member that leaves the domain."""
    params = c.params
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
    bad = (~jnp.all(jnp.isfinite(xn)) | ~jnp.all(jnp.isfinite(new_delta)) | (jnp.abs(xn[3]) >= lim)
           | (jnp.abs(xn[4]) >= lim) | (new_delta[0] <= 0))
    active = ~c.done
    diverged = active & bad
    keep = c.done | bad
    x_s = jnp.where(keep, x, xn)
    any_clamp = active & ~bad & jnp.any(clamped)
    t_new = (c.n_phys + 1).astype(dtype) * h
    at_goal = (jnp.linalg.norm(x_s[0:3] - c.goal) <= GOAL_TOL_POS) & (jnp.linalg.norm(x_s[6:9]) <= GOAL_TOL_VEL)
    first_goal = active & ~diverged & at_goal & ~jnp.isfinite(c.goal_time)
    goal_time = jnp.where(first_goal, t_new, c.goal_time)
    goal_done = active & ~diverged & (t_new - goal_time >= c.goal_hold)
    status = c.status
    status = status | jnp.where(diverged, jnp.int32(_RAW_BITS), 0)
    status = status | jnp.where(any_clamp, jnp.int32(int(Status.CLAMPED)), 0)
    status = status | jnp.where(jnp.isfinite(goal_time), jnp.int32(int(Status.GOAL_REACHED)), 0)
    status = status | jnp.where(goal_done, jnp.int32(int(Status.DONE)), 0)
    T_s = jnp.where(keep, c.thrust, T)  # frozen members report their last applied command
    c = dataclasses.replace(
        c, plant=_tree_where(keep, c.plant, new_plant), delta=jnp.where(keep, c.delta, new_delta),
        n_phys=c.n_phys + 1, status=status, done=c.done | diverged | goal_done,
        n_clamped=c.n_clamped + any_clamp.astype(jnp.int32), goal_time=goal_time, thrust=T_s,
    )  # fmt: skip
    tilt = jnp.maximum(jnp.abs(x_s[3]), jnp.abs(x_s[4]))
    return c, (x_s, T_s, tilt, any_clamp)


def _mpc_step(plant: quad.Plant, controller, corridors: str, record_physics, fallback: str, yaw_margin,
              c: LoopState):
    record_physics, record_poly = record_physics if isinstance(record_physics, tuple) else (record_physics, False)
    params = c.params
    dtype = c.waypoints.dtype
    x = quad.plant_read(plant, c.plant).astype(dtype)
    t0 = c.n_phys.astype(dtype) * plant.h.astype(dtype)
    chi0 = linearization.chi_of_state(jnp.concatenate([x, c.delta]), params.vehicle)
    ref, k, _ = reference_at(c.waypoints, c.length, c.world, c.s, c.psi_f, params)
    if yaw_margin is not None:  # the yaw governor: psi_f within psi_max - yaw_margin of the measured yaw
        lim = jnp.maximum(params.guidance.psi_max - yaw_margin, 0.0)
        d = ref.psi_f - x[5]
        d = d - 2 * jnp.pi * jnp.floor((d + jnp.pi) / (2 * jnp.pi))
        ref = dataclasses.replace(ref, psi_f=(x[5] + jnp.clip(d, -lim, lim)).astype(ref.psi_f.dtype))
    poly = _polytope(corridors, c, chi0)
    out, ctrl = controller.step(c.ctrl, chi0, ref, poly, params)
    lam, r_ref, psi_ref = out.lam0, out.r_ref, out.psi_ref
    cstatus = jnp.asarray(out.status, jnp.int32)
    # a controller that returns a non-finite input or origin ends the member (DIVERGED | DONE) before it
    # is applied: its last finite outputs and controller state are kept
    finite = jnp.all(jnp.isfinite(lam)) & jnp.all(jnp.isfinite(r_ref)) & jnp.isfinite(psi_ref)
    active0 = ~c.done
    not_ok0 = active0 & ~ok(cstatus)
    # the hold point: where the not-ok run began (kept along the run)
    r_hold = jnp.where(not_ok0 & (c.not_ok_run == 0), chi0[0:3], c.r_hold)
    psi_hold = jnp.where(not_ok0 & (c.not_ok_run == 0), chi0[12], c.psi_hold)
    if fallback == "hover":  # lambda = 0 about the hold point: the Hurwitz law of (3.17) alone
        lam = jnp.where(not_ok0, jnp.zeros_like(lam), lam)
        r_ref = jnp.where(not_ok0, r_hold.astype(r_ref.dtype), r_ref)
        psi_ref = jnp.where(not_ok0, jnp.asarray(psi_hold, jnp.result_type(psi_ref)), psi_ref)
        finite = jnp.all(jnp.isfinite(lam)) & jnp.all(jnp.isfinite(r_ref)) & jnp.isfinite(psi_ref)
    bad_ctrl = active0 & ~finite
    done = c.done | bad_ctrl
    active = ~done
    lam = jnp.where(active, lam.astype(dtype), c.lam)
    r_ref = jnp.where(active, r_ref.astype(dtype), c.r_ref)
    psi_ref = jnp.where(active, jnp.asarray(psi_ref, dtype), c.psi_ref)
    iters = jnp.asarray(getattr(out, "iterations", 0), jnp.int32)
    warm = jnp.asarray(getattr(out, "warm_started", False), bool)
    # the one truth test: infeasible, unconverged, invalid-input, nonconvex ... steps all count
    not_ok = active & ~ok(cstatus)
    infeasible = active & ((cstatus & jnp.int32(int(Status.PRIMAL_INFEASIBLE))) != 0)
    not_ok_run = jnp.where(not_ok, c.not_ok_run + 1, jnp.where(active, 0, c.not_ok_run))
    stop = active & (not_ok_run >= params.guidance.n_infeas)
    c = dataclasses.replace(
        c, lam=lam, r_ref=r_ref, psi_ref=psi_ref, psi_f=jnp.where(active, ref.psi_f, c.psi_f),
        ctrl=_tree_where(active, ctrl, c.ctrl), s=c.s + active.astype(jnp.int32),
        status=(c.status | jnp.where(bad_ctrl, jnp.int32(_RAW_BITS), 0)
                | jnp.where(stop, jnp.int32(int(Status.DONE)), 0)),
        done=done | stop, not_ok_run=not_ok_run, n_infeas=c.n_infeas + infeasible.astype(jnp.int32),
        n_not_ok=c.n_not_ok + not_ok.astype(jnp.int32), r_hold=r_hold.astype(dtype),
        psi_hold=jnp.asarray(psi_hold, dtype),
    )  # fmt: skip
    start = c
    c, (xs, Ts, tilts, clamps) = jax.lax.scan(lambda cc, _: _physics_step(plant, cc, dtype), c, None,
                                              length=c.n_sub)
    rec = Records(
        t=t0, x=x, delta=start.delta, lam=lam, r_ref=r_ref, psi_ref=psi_ref, psi_f=start.psi_f, k=k, i=ref.i,
        ctrl_status=cstatus, ctrl_iterations=iters, warm_started=warm & active, active=active, status=c.status,
        done=c.done, thrust=Ts[-1], thrust_min=jnp.min(Ts, axis=0), thrust_max=jnp.max(Ts, axis=0),
        max_tilt=jnp.max(tilts), n_clamped=jnp.sum(clamps.astype(jnp.int32)),
        phys_x=xs if record_physics else None, phys_thrust=Ts if record_physics else None,
        poly=dataclasses.replace(poly, info=None) if record_poly else None,
    )  # fmt: skip
    return c, rec


@functools.partial(jax.jit, static_argnames=("n", "controller", "corridors", "record_physics", "fallback",
                                             "yaw_margin"))
def _run(plant, state: LoopState, n: int, *, controller, corridors: str, record_physics, fallback: str,
         yaw_margin):
    step = functools.partial(_mpc_step, plant, controller, corridors, record_physics, fallback, yaw_margin)
    return jax.lax.scan(lambda c, _: step(c), state, None, length=n)


def _axes(state: LoopState, mapped):
    """vmap axes of a LoopState: 0 on the mapped fields, None (shared) on the others."""
    return dataclasses.replace(state, **{f.name: (0 if f.name in mapped else None) for f in dataclasses.fields(state)
                                         if f.name not in ("n_sub", "mapped")})


@functools.partial(jax.jit, static_argnames=("n", "controller", "corridors", "record_physics", "fallback",
                                             "yaw_margin"))
def _run_batch(plant, state: LoopState, n: int, *, controller, corridors: str, record_physics,
               fallback: str, yaw_margin):
    step = functools.partial(_mpc_step, plant, controller, corridors, record_physics, fallback, yaw_margin)
    axes = _axes(state, state.mapped)
    rec_axes = 0
    return jax.vmap(lambda c: jax.lax.scan(lambda cc, _: step(cc), c, None, length=n), in_axes=(axes,),
                    out_axes=(axes, rec_axes))(state)


__all__ = ["CORRIDORS", "FALLBACKS", "GOAL_TOL_POS", "GOAL_TOL_VEL", "ClosedLoop", "LoopState", "Records", "check_x0",
           "initial_state", "substeps"]
