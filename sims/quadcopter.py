"""The quadcopter plant: an MJCF model built from the vehicle parameters, read/write on ``mjx.Data``,
and a pure-JAX rigid-body backend that reproduces MuJoCo's Euler step.

Model (SPEC, Simulation): one free body with an explicit inertial (mass m, diagonal inertia at the
body origin, so the body frame is the principal frame at the centre of mass), four rotor sites in the
"+" layout of (3.8) (rotor 1 at (-l, 0), 2 at (0, -l), 3 at (+l, 0), 4 at (0, +l)) and one ``motor``
per rotor on its site with gear ``(0, 0, 1, 0, 0, s_i c_T)``, ``s = (-1, +1, -1, +1)``: rotor i pushes
T_i along the body z axis at its site and adds the yaw reaction torque s_i c_T T_i, so the wrench on
the body is ``u = M_Tu^{-1} T`` (:func:`jaxguide.dynamics.mixer_inv`).  ``ctrlrange = [0, T_max]``;
contacts and constraints are disabled; gravity is ``(0, 0, -g)``; the integrator is Euler at 2 ms by
default.  Geoms are visual only (no collision, no mass: ``inertiafromgeom="false"``).

State read from MuJoCo (checked in the tests against ``qfrc_bias = omega x I omega``): the free
joint's ``qpos = [r, q]`` with the quaternion ``q = (w, x, y, z)`` body -> world, and ``qvel = [v,
omega]`` with the *linear* velocity in the world frame and the *angular* velocity in the body frame,
i.e. exactly the body rates omega of (3.9).  :func:`state_of_qpos_qvel` converts to
``x = [r, phi, theta, psi, v, omega]`` with 3-2-1 Euler angles (R = Rz(psi) Ry(theta) Rx(phi), (3.10)).

Rigid-body backend (:class:`RigidModel`): MuJoCo's Euler step for this model is the semi-implicit
update ``[v, omega] += h qacc``, ``r += h v``, ``q <- normalize(q (x) exp(h omega / 2))`` with
``qacc = [R e3 u1 / m - g e3, I^{-1} (u_{2:4} - omega x I omega)]`` evaluated at the start of the
step; :func:`rigid_step` implements it in plain JAX (tested against MJX to ~1e-12 in float64).

A :class:`Plant` bundles either backend behind three pure functions used by the rollouts:
:func:`plant_init` (pose -> plant state), :func:`plant_read` (plant state -> x[12]) and
:func:`plant_step` (plant state, rotor thrusts T[4] -> next plant state).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from jaxguide.dynamics import ROTOR_DIRECTIONS, ROTOR_SPIN
from jaxguide.params import ParameterError, Vehicle
from sims._quiet import quiet_optional_backends

with quiet_optional_backends():  # mjx prints "Failed to import warp" when its optional GPU backend is absent
    from mujoco import mjx

__all__ = [
    "INTEGRATORS",
    "mjcf",
    "build_model",
    "put_model",
    "euler_of_quat",
    "quat_of_euler",
    "quat_to_matrix",
    "state_of_qpos_qvel",
    "qpos_qvel_of_state",
    "read_state",
    "write_thrusts",
    "make_data",
    "cast_data",
    "RigidModel",
    "RigidState",
    "rigid_model",
    "rigid_step",
    "Plant",
    "mjx_plant",
    "rigid_plant",
    "plant_init",
    "plant_read",
    "plant_step",
]

#: integrators accepted by :func:`build_model` (MuJoCo's names)
INTEGRATORS = ("Euler", "RK4", "implicitfast")


def _concrete_vehicle(vehicle: Vehicle) -> dict:
    """Float values of the vehicle's physical parameters; raises ParameterError on bad values."""
    out = {}
    for name in ("m", "g", "arm", "c_T", "T_max"):
        x = getattr(vehicle, name)
        if isinstance(x, jax.core.Tracer):
            raise ParameterError(f"vehicle.{name} must be concrete to build the MJCF (the plant is fixed per batch)")
        a = np.asarray(x, float)
        if a.shape != () or not np.isfinite(a) or a <= 0:
            raise ParameterError(f"vehicle.{name} = {x!r} must be a finite scalar > 0")
        out[name] = float(a)
    inertia = np.asarray(vehicle.inertia, float)
    if inertia.shape != (3,) or not np.all(np.isfinite(inertia)) or np.any(inertia <= 0):
        raise ParameterError(f"vehicle.inertia = {vehicle.inertia!r} must be 3 finite values > 0 (kg m^2)")
    out["inertia"] = inertia
    return out


def mjcf(vehicle: Vehicle | None = None, timestep: float = 0.002, integrator: str = "Euler") -> str:
    """The quadcopter MJCF (XML string) for ``vehicle`` (mass, inertia, arm l, c_T, T_max, g).

    Args:
        vehicle: physical parameters (concrete floats); default ``Vehicle()``.
        timestep: physics step h (s), > 0.
        integrator: one of :data:`INTEGRATORS`.
    """
    v = _concrete_vehicle(vehicle or Vehicle())
    if not (np.isfinite(timestep) and timestep > 0):
        raise ParameterError(f"timestep = {timestep!r} must be > 0 s")
    if integrator not in INTEGRATORS:
        raise ParameterError(f"integrator = {integrator!r} must be one of {INTEGRATORS}")
    l, c = v["arm"], v["c_T"]
    I = [float(a) for a in v["inertia"]]
    sites, motors, props = [], [], []
    for i, ((dx, dy), s) in enumerate(zip(ROTOR_DIRECTIONS, ROTOR_SPIN, strict=True), start=1):
        x, y = dx * l, dy * l
        sites.append(f'      <site name="rotor{i}" pos="{x!r} {y!r} 0" size="0.01"/>')
        props.append(
            f'      <geom name="prop{i}" type="cylinder" pos="{x!r} {y!r} 0.02" size="{0.4 * l!r} 0.005" '
            f'rgba="0.2 0.6 0.9 0.5"/>'
        )
        motors.append(
            f'    <motor name="thrust{i}" site="rotor{i}" gear="0 0 1 0 0 {s * c!r}" '
            f'ctrllimited="true" ctrlrange="0 {v["T_max"]!r}"/>'
        )
    return "\n".join(
        [
            '<mujoco model="jaxguide_quadcopter">',
            '  <compiler inertiafromgeom="false" angle="radian"/>',
            f'  <option timestep="{float(timestep)!r}" integrator="{integrator}" gravity="0 0 {-v["g"]!r}">',
            '    <flag contact="disable" constraint="disable"/>',
            "  </option>",
            '  <default><geom contype="0" conaffinity="0" mass="0"/></default>',
            "  <worldbody>",
            '    <body name="quad" pos="0 0 0">',
            '      <freejoint name="root"/>',
            f'      <inertial pos="0 0 0" mass="{v["m"]!r}" diaginertia="{I[0]!r} {I[1]!r} {I[2]!r}"/>',
            '      <geom name="hub" type="box" size="0.08 0.08 0.03" rgba="0.3 0.3 0.3 1"/>',
            f'      <geom name="arm_x" type="box" size="{l!r} 0.01 0.01" rgba="0.5 0.5 0.5 1"/>',
            f'      <geom name="arm_y" type="box" size="0.01 {l!r} 0.01" rgba="0.5 0.5 0.5 1"/>',
            *props,
            *sites,
            "    </body>",
            "  </worldbody>",
            "  <actuator>",
            *motors,
            "  </actuator>",
            "</mujoco>",
        ]
    )


def build_model(vehicle: Vehicle | None = None, timestep: float = 0.002, integrator: str = "Euler") -> mujoco.MjModel:
    """Compile :func:`mjcf` into a ``mujoco.MjModel`` (see :func:`mjcf` for the arguments)."""
    return mujoco.MjModel.from_xml_string(mjcf(vehicle, timestep, integrator))


def put_model(model: mujoco.MjModel, dtype=None) -> mjx.Model:
    """``mjx.put_model`` with every floating leaf cast to ``dtype`` (default: JAX's default float).

    float64 needs ``jax_enable_x64``; float32 works either way.
    """
    mx = mjx.put_model(model)
    if dtype is None:
        return mx
    dtype = jnp.dtype(dtype)

    def cast(a):
        if isinstance(a, jax.Array | np.ndarray) and jnp.issubdtype(a.dtype, jnp.floating):
            return jnp.asarray(a, dtype) if isinstance(a, jax.Array) else np.asarray(a, dtype)
        return a

    return jax.tree_util.tree_map(cast, mx)


# ----------------------------------------------------------------------------------------------
# quaternions and Euler angles


def quat_of_euler(phi, theta, psi):
    """Unit quaternion (w, x, y, z) of R = Rz(psi) Ry(theta) Rx(phi) (3.10), float[4]."""
    cf, sf = jnp.cos(phi / 2), jnp.sin(phi / 2)
    ct, st = jnp.cos(theta / 2), jnp.sin(theta / 2)
    cp, sp = jnp.cos(psi / 2), jnp.sin(psi / 2)
    return jnp.stack(
        [
            cp * ct * cf + sp * st * sf,
            cp * ct * sf - sp * st * cf,
            cp * st * cf + sp * ct * sf,
            sp * ct * cf - cp * st * sf,
        ]
    )


def quat_to_matrix(q):
    """Rotation matrix float[3, 3] (body -> world) of a quaternion q = (w, x, y, z) (normalized here)."""
    q = q / jnp.linalg.norm(q)
    w, x, y, z = q[0], q[1], q[2], q[3]
    return jnp.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def euler_of_quat(q):
    """3-2-1 Euler angles (phi, theta, psi) of a quaternion (w, x, y, z), float[3] (rad).

    theta in [-pi/2, pi/2] (its sine is clipped, so a quaternion off by rounding cannot give NaN).
    """
    q = q / jnp.linalg.norm(q)
    w, x, y, z = q[0], q[1], q[2], q[3]
    phi = jnp.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    theta = jnp.arcsin(jnp.clip(2 * (w * y - z * x), -1.0, 1.0))
    psi = jnp.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return jnp.stack([phi, theta, psi])


def state_of_qpos_qvel(qpos, qvel):
    """x[12] = [r, phi, theta, psi, v, omega] from the free joint's qpos[7] and qvel[6].

    qvel's linear part is the world-frame velocity, its angular part the body rates (MuJoCo's
    free-joint convention), so both are copied unchanged.
    """
    return jnp.concatenate([qpos[0:3], euler_of_quat(qpos[3:7]), qvel[0:3], qvel[3:6]])


def qpos_qvel_of_state(x):
    """Inverse of :func:`state_of_qpos_qvel`: (qpos[7], qvel[6]) from x[12]."""
    return jnp.concatenate([x[0:3], quat_of_euler(x[3], x[4], x[5])]), jnp.concatenate([x[6:9], x[9:12]])


def read_state(data: mjx.Data):
    """x[12] of the quadcopter from an ``mjx.Data`` (or a ``mujoco.MjData``)."""
    return state_of_qpos_qvel(jnp.asarray(data.qpos), jnp.asarray(data.qvel))


def write_thrusts(data: mjx.Data, T, T_max):
    """Set the rotor thrusts T[4] (N) as ``ctrl``, clamped to ``[0, T_max]`` (the ctrlrange).

    Returns:
        (data, clamped) with clamped a bool[4]: which rotor commands were outside the range.
    """
    clamped = (T < 0) | (T > T_max)
    return data.replace(ctrl=jnp.clip(T, 0.0, T_max).astype(data.ctrl.dtype)), clamped


def cast_data(data: mjx.Data, dtype) -> mjx.Data:
    """``data`` with every floating leaf cast to ``dtype``.

    Under ``jax_enable_x64`` MJX promotes a float32 model's step to float64 in places; casting back
    keeps a float32 plant float32 (and a scan carry's dtype fixed).
    """
    return jax.tree_util.tree_map(
        lambda a: a.astype(dtype) if isinstance(a, jax.Array) and jnp.issubdtype(a.dtype, jnp.floating) else a, data
    )


def make_data(model: mjx.Model, x):
    """``mjx.Data`` at state x[12] (zero ctrl), in the model's float dtype."""
    d = cast_data(mjx.make_data(model), model.opt.timestep.dtype)
    qpos, qvel = qpos_qvel_of_state(jnp.asarray(x))
    return d.replace(qpos=qpos.astype(d.qpos.dtype), qvel=qvel.astype(d.qvel.dtype))


# ----------------------------------------------------------------------------------------------
# pure-JAX rigid-body backend (MuJoCo's Euler step for this model)


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class RigidModel:
    """Physical constants of the rigid-body backend (all leaves; same values as the MJCF).

    Attributes:
        m: mass (kg). g: gravity (m/s^2). inertia: f[3] (kg m^2). arm: l (m). c_T: drag coefficient (m).
        T_max: upper rotor thrust (N, the ctrlrange). h: physics step (s).
    """

    m: Any
    g: Any
    inertia: Any
    arm: Any
    c_T: Any
    T_max: Any
    h: Any


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class RigidState:
    """Rigid-body plant state: pos f[3] (m), quat f[4] (w, x, y, z), vel f[3] world (m/s), omega f[3] body (rad/s)."""

    pos: Any
    quat: Any
    vel: Any
    omega: Any


def rigid_model(vehicle: Vehicle | None = None, timestep: float = 0.002, dtype=None) -> RigidModel:
    """:class:`RigidModel` from the vehicle parameters (the constants of :func:`mjcf`)."""
    v = _concrete_vehicle(vehicle or Vehicle())
    dtype = jnp.dtype(dtype) if dtype is not None else jnp.asarray(1.0).dtype
    c = lambda a: jnp.asarray(a, dtype)
    return RigidModel(c(v["m"]), c(v["g"]), c(v["inertia"]), c(v["arm"]), c(v["c_T"]), c(v["T_max"]), c(timestep))


def _quat_mul(a, b):
    w1, x1, y1, z1 = a[0], a[1], a[2], a[3]
    w2, x2, y2, z2 = b[0], b[1], b[2], b[3]
    return jnp.stack(
        [
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        ]
    )


def _quat_exp(rotvec):
    """Quaternion of the rotation vector rotvec[3] (NaN-safe at zero, also under autodiff)."""
    a2 = jnp.sum(rotvec * rotvec)
    small = a2 < 1e-24
    a = jnp.sqrt(jnp.where(small, 1.0, a2))
    half = 0.5 * jnp.where(small, 0.0, a)
    s = jnp.where(small, 0.5, jnp.sin(half) / a)  # sin(a/2)/a -> 1/2
    return jnp.concatenate([jnp.cos(half)[None], s * rotvec])


def rigid_wrench(T, model: RigidModel):
    """Body wrench (u1, [u2, u3, u4]) of rotor thrusts T[4] (clamped to [0, T_max]), (3.8) inverted."""
    T = jnp.clip(T, 0.0, model.T_max)
    l, c = model.arm, model.c_T
    u1 = jnp.sum(T)
    tau = jnp.stack([l * (T[3] - T[1]), l * (T[0] - T[2]), c * (T[1] + T[3] - T[0] - T[2])])
    return u1, tau


def rigid_step(state: RigidState, T, model: RigidModel) -> RigidState:
    """One MuJoCo-style semi-implicit Euler step of the rigid body under rotor thrusts T[4] (N).

    ``qacc`` at the start of the step, then ``v, omega += h qacc``, ``r += h v``,
    ``q <- normalize(q (x) exp(h omega / 2))`` (MuJoCo's ``mj_Euler`` + ``mj_integratePos``).
    """
    h, I = model.h, model.inertia
    u1, tau = rigid_wrench(T, model)
    R = quat_to_matrix(state.quat)
    e3 = jnp.array([0.0, 0.0, 1.0], R.dtype)
    acc = R[:, 2] * (u1 / model.m) - e3 * model.g
    om = state.omega
    alpha = (tau - jnp.cross(om, I * om)) / I
    vel = state.vel + h * acc
    omega = om + h * alpha
    pos = state.pos + h * vel
    q = _quat_mul(state.quat, _quat_exp(h * omega))
    return RigidState(pos, q / jnp.linalg.norm(q), vel, omega)


# ----------------------------------------------------------------------------------------------
# the plant interface used by the rollouts


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class Plant:
    """A plant for the closed loop: ``kind`` ("mjx" or "rigid", static) and its model pytree.

    Attributes:
        kind: "mjx" (``model`` is an ``mjx.Model``) or "rigid" (``model`` is a :class:`RigidModel`).
        model: the backend's model pytree (not vmapped: the plant is fixed within a batch).
        T_max: rotor thrust upper bound (N), the ctrlrange.
        h: physics step (s).
    """

    model: Any
    T_max: Any
    h: Any
    kind: str = dataclasses.field(default="mjx", metadata={"static": True})


def mjx_plant(vehicle: Vehicle | None = None, timestep: float = 0.002, integrator: str = "Euler", dtype=None) -> Plant:
    """The MJX plant of the quadcopter MJCF (see :func:`mjcf`)."""
    vehicle = vehicle or Vehicle()
    mx = put_model(build_model(vehicle, timestep, integrator), dtype)
    dt = mx.opt.timestep.dtype
    return Plant(mx, jnp.asarray(float(vehicle.T_max), dt), jnp.asarray(timestep, dt), "mjx")


def rigid_plant(vehicle: Vehicle | None = None, timestep: float = 0.002, dtype=None) -> Plant:
    """The pure-JAX rigid-body plant (:func:`rigid_step`), the same model as :func:`mjx_plant`."""
    rm = rigid_model(vehicle, timestep, dtype)
    return Plant(rm, rm.T_max, rm.h, "rigid")


def plant_init(plant: Plant, x):
    """Plant state at x[12] (r, Euler 3-2-1, v world, body rates)."""
    if plant.kind == "mjx":
        return make_data(plant.model, x)
    qpos, qvel = qpos_qvel_of_state(jnp.asarray(x, plant.h.dtype))
    return RigidState(qpos[0:3], qpos[3:7], qvel[0:3], qvel[3:6])


def plant_read(plant: Plant, state):
    """x[12] of a plant state."""
    if plant.kind == "mjx":
        return read_state(state)
    return jnp.concatenate([state.pos, euler_of_quat(state.quat), state.vel, state.omega])


def plant_step(plant: Plant, state, T):
    """Apply rotor thrusts T[4] (N; clamped to [0, T_max]) for one physics step.

    Returns:
        (next state, clamped bool[4]).
    """
    clamped = (T < 0) | (T > plant.T_max)
    if plant.kind == "mjx":
        data, _ = write_thrusts(state, T, plant.T_max)
        return cast_data(mjx.step(plant.model, data), plant.h.dtype), clamped
    return rigid_step(state, T.astype(plant.h.dtype), plant.model), clamped
