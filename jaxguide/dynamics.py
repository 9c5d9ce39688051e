"""Quadcopter rigid-body dynamics (3.7)–(3.11) and the "+" mixer (3.8).

State ``x = [r(3), phi, theta, psi, v(3), omega(3)]`` (12), world frame Z up, 3-2-1 Euler angles,
``omega`` the body rates.  Control ``u = [u1, u2, u3, u4]``: total thrust (N) and body moments (N m).
Thrust state ``delta = [u1, du1]`` with ``delta' = [du1, eta1]`` (3.7).  The augmented state used
by the linearization is ``xa = [x(12), u1, du1]`` (14) with input ``w = [eta1, u2, u3, u4]``.

Rotor layout read off (3.8): rotor 1 at (-l, 0), 2 at (0, -l), 3 at (+l, 0), 4 at (0, +l) in the
body frame; ``u2 = l (T4 - T2)``, ``u3 = l (T1 - T3)``, ``u4 = c_T (T2 + T4 - T1 - T3)``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from jaxguide.params import Vehicle

#: rotor positions in the body frame, in units of the arm length l (matches (3.8))
ROTOR_DIRECTIONS = ((-1.0, 0.0), (0.0, -1.0), (1.0, 0.0), (0.0, 1.0))
#: yaw-torque sign of each rotor (+c_T T for rotors 2 and 4, -c_T T for 1 and 3)
ROTOR_SPIN = (-1.0, 1.0, -1.0, 1.0)


def rotation(phi, theta, psi):
    """R(phi, theta, psi) = Rz(psi) Ry(theta) Rx(phi) (3.10): body -> world, float[3, 3]."""
    cf, sf = jnp.cos(phi), jnp.sin(phi)
    ct, st = jnp.cos(theta), jnp.sin(theta)
    cp, sp = jnp.cos(psi), jnp.sin(psi)
    return jnp.array(
        [
            [cp * ct, cp * st * sf - sp * cf, cp * st * cf + sp * sf],
            [sp * ct, sp * st * sf + cp * cf, sp * st * cf - cp * sf],
            [-st, ct * sf, ct * cf],
        ]
    )


def gamma(phi, theta):
    """Gamma(phi, theta) of (3.11): body rates omega = Gamma [phi', theta', psi'], float[3, 3]."""
    cf, sf = jnp.cos(phi), jnp.sin(phi)
    ct, st = jnp.cos(theta), jnp.sin(theta)
    z = jnp.zeros_like(phi)
    o = jnp.ones_like(phi)
    return jnp.array([[o, z, -st], [z, cf, ct * sf], [z, -sf, ct * cf]])


def gamma_inv(phi, theta):
    """Gamma^{-1}: Euler rates = Gamma^{-1} omega (closed form, valid for |theta| < pi/2)."""
    cf, sf = jnp.cos(phi), jnp.sin(phi)
    ct, tt = jnp.cos(theta), jnp.tan(theta)
    z = jnp.zeros_like(phi)
    o = jnp.ones_like(phi)
    return jnp.array([[o, sf * tt, cf * tt], [z, cf, -sf], [z, sf / ct, cf / ct]])


def mixer(vehicle: Vehicle):
    """M_Tu of (3.8): rotor thrusts T = M_Tu u, float[4, 4]."""
    li, ci = 1.0 / vehicle.arm, 1.0 / vehicle.c_T
    one = jnp.ones_like(li)
    zero = jnp.zeros_like(li)
    return 0.25 * jnp.array(
        [
            [one, zero, 2 * li, -ci],
            [one, -2 * li, zero, ci],
            [one, zero, -2 * li, -ci],
            [one, 2 * li, zero, ci],
        ]
    )


def mixer_inv(vehicle: Vehicle):
    """M_Tu^{-1}: u = M_Tu^{-1} T (u1 = sum T, u2 = l (T4 - T2), u3 = l (T1 - T3), u4 = c_T (T2 + T4 - T1 - T3))."""
    l, c = vehicle.arm, vehicle.c_T
    one = jnp.ones_like(l)
    zero = jnp.zeros_like(l)
    return jnp.array(
        [
            [one, one, one, one],
            [zero, -l, zero, l],
            [l, zero, -l, zero],
            [-c, c, -c, c],
        ]
    )


def thrusts(u, vehicle: Vehicle):
    """Rotor thrusts T[4] (N) from u = [u1, u2, u3, u4] (3.8)."""
    return mixer(vehicle) @ u


def vector_field(x, u, vehicle: Vehicle):
    """Equations of motion (3.9): x' for x[12] and u[4] (no drag, no gyroscopic effect)."""
    phi, theta, psi = x[3], x[4], x[5]
    v, om = x[6:9], x[9:12]
    I = jnp.asarray(vehicle.inertia)
    R = rotation(phi, theta, psi)
    acc = R[:, 2] * (u[0] / vehicle.m) - jnp.array([0.0, 0.0, 1.0]) * vehicle.g
    euler_dot = gamma_inv(phi, theta) @ om
    om_dot = (u[1:4] - jnp.cross(om, I * om)) / I
    return jnp.concatenate([v, euler_dot, acc, om_dot])


def augmented_field(xa, w, vehicle: Vehicle):
    """(3.9) with the thrust state (3.7): xa = [x(12), u1, du1], w = [eta1, u2, u3, u4] -> xa'[14]."""
    u = jnp.concatenate([xa[12:13], w[1:4]])
    return jnp.concatenate([vector_field(xa[:12], u, vehicle), xa[13:14], w[0:1]])


def rk4_step(f, x, u, h):
    """One classical RK4 step of x' = f(x, u) with u held over [0, h]."""
    k1 = f(x, u)
    k2 = f(x + 0.5 * h * k1, u)
    k3 = f(x + 0.5 * h * k2, u)
    k4 = f(x + h * k3, u)
    return x + (h / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4)


def simulate_rk4(x0, controls, h, vehicle: Vehicle):
    """Reference simulation: RK4 of (3.9) over controls[T, 4] held for h each; returns x[T + 1, 12]."""
    f = lambda x, u: vector_field(x, u, vehicle)

    def body(x, u):
        xn = rk4_step(f, x, u, h)
        return xn, xn

    _, xs = jax.lax.scan(body, x0, controls)
    return jnp.concatenate([x0[None], xs])


def hover_state(r=(0.0, 0.0, 0.0), psi=0.0, vehicle: Vehicle | None = None):
    """Augmented hover state xa[14] at position r and yaw psi (u1 = m g, du1 = 0)."""
    vehicle = vehicle or Vehicle()
    r = jnp.asarray(r, dtype=float)
    z3 = jnp.zeros(3)
    return jnp.concatenate(
        [r, jnp.array([0.0, 0.0, psi]), z3, z3, jnp.array([vehicle.m * vehicle.g, 0.0])]
    )
