"""Dynamics: rotation, Gamma, the "+" mixer, the vector field and RK4."""

import jax
import jax.numpy as jnp
import numpy as np
from scipy.integrate import solve_ivp
from scipy.spatial.transform import Rotation

from jaxguide import TACTICAL, dynamics

V = TACTICAL.vehicle


def test_rotation_matches_scipy_321(rng):
    for _ in range(50):
        phi, th, psi = rng.uniform(-1.5, 1.5), rng.uniform(-1.5, 1.5), rng.uniform(-np.pi, np.pi)
        ref = Rotation.from_euler("ZYX", [psi, th, phi]).as_matrix()
        np.testing.assert_allclose(dynamics.rotation(phi, th, psi), ref, atol=1e-14)


def test_gamma_inverse_and_body_rates(rng):
    for _ in range(50):
        phi, th = rng.uniform(-1.5, 1.5, 2)
        np.testing.assert_allclose(dynamics.gamma(phi, th) @ dynamics.gamma_inv(phi, th), np.eye(3), atol=1e-12)
    # Gamma maps Euler rates to body rates: R^T R' = [omega]x
    phi, th, psi = 0.3, -0.2, 1.1
    rates = np.array([0.4, -0.7, 0.25])
    h = 1e-6
    Rp = dynamics.rotation(*(np.array([phi, th, psi]) + h * rates))
    Rm = dynamics.rotation(*(np.array([phi, th, psi]) - h * rates))
    W = np.asarray(dynamics.rotation(phi, th, psi)).T @ (np.asarray(Rp) - np.asarray(Rm)) / (2 * h)
    omega = np.array([W[2, 1], W[0, 2], W[1, 0]])
    np.testing.assert_allclose(omega, dynamics.gamma(phi, th) @ rates, atol=1e-8)


def test_mixer_round_trip_and_plus_geometry(rng):
    M, Mi = np.asarray(dynamics.mixer(V)), np.asarray(dynamics.mixer_inv(V))
    np.testing.assert_allclose(M @ Mi, np.eye(4), atol=1e-12)
    for _ in range(20):
        T = rng.uniform(0.5, 10, 4)
        u = Mi @ T
        # wrench from the rotor geometry: force along body z at the rotor, reaction torque +-c_T T
        tau = np.zeros(3)
        for (dx, dy), s, Ti in zip(dynamics.ROTOR_DIRECTIONS, dynamics.ROTOR_SPIN, T, strict=True):
            p = V.arm * np.array([dx, dy, 0.0])
            tau += np.cross(p, [0, 0, Ti]) + s * V.c_T * Ti * np.array([0, 0, 1.0])
        np.testing.assert_allclose(u, np.concatenate([[T.sum()], tau]), atol=1e-12)
        np.testing.assert_allclose(M @ u, T, atol=1e-12)


def test_hover_is_equilibrium():
    xa = dynamics.hover_state([1.0, 2.0, 3.0], 0.4, V)
    u = jnp.array([V.m * V.g, 0.0, 0.0, 0.0])
    np.testing.assert_allclose(dynamics.vector_field(xa[:12], u, V), 0.0, atol=1e-14)


def test_rk4_matches_scipy_ode(rng):
    x0 = np.concatenate([[0, 0, 1], [0.1, -0.1, 0.3], [0.2, 0, 0], [0.3, -0.2, 0.1]])
    u = np.array([V.m * V.g * 1.02, 0.001, -0.002, 0.0005])
    f = lambda x, u: dynamics.vector_field(x, u, V)
    xs = dynamics.simulate_rk4(jnp.asarray(x0), jnp.tile(u, (1000, 1)), 1e-3, V)
    sol = solve_ivp(lambda t, x: np.asarray(f(jnp.asarray(x), jnp.asarray(u))), (0, 1.0), x0, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(xs[-1], sol.y[:, -1], atol=1e-9)


def test_jit_vmap_grad_finite():
    f = jax.jit(jax.vmap(lambda x, u: dynamics.vector_field(x, u, V)))
    x = jnp.zeros((3, 12)).at[:, 3].set(jnp.array([0.1, 0.2, 0.3]))
    u = jnp.tile(jnp.array([12.0, 0.1, 0.0, 0.0]), (3, 1))
    assert np.all(np.isfinite(f(x, u)))
    g = jax.grad(lambda m: dynamics.vector_field(x[0], u[0], V.__class__(m=m)).sum())(1.3)
    assert np.isfinite(g)
