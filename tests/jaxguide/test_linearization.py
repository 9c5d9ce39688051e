"""Output-feedback linearization: autodiff vs the corrected closed form, exactness, ZOH, R_f."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.signal

from jaxguide import TACTICAL, dynamics
from jaxguide import linearization as L

P = TACTICAL
V = P.vehicle


def random_states(rng, n):
    """Random admissible augmented states: |phi|, |theta| < 1.4, u1 in [2, 50] N."""
    return np.column_stack(
        [
            rng.normal(size=(n, 3)) * 3,
            rng.uniform(-1.4, 1.4, (n, 2)),
            rng.uniform(-np.pi, np.pi, n),
            rng.normal(size=(n, 3)),
            rng.normal(size=(n, 3)) * 2,
            rng.uniform(2, 50, n),
            rng.normal(size=n) * 5,
        ]
    )


@functools.cache
def _batched():
    f = jax.jit(jax.vmap(lambda xa: (L.lie_f_D(xa, V), L.G_closed_form(xa, V), L.det_D_closed_form(xa, V),
                                     L.f_D_analytic(xa, V))))
    return f


def test_closed_form_G_is_inverse_of_autodiff_D(rng):
    xa = random_states(rng, 1000)
    (f, D), G, det, (fa, Da) = _batched()(jnp.asarray(xa))
    D, G = np.asarray(D), np.asarray(G)
    # the analytic f, D used at every physics step equal the autodiff Lie derivatives
    np.testing.assert_allclose(Da, D, rtol=1e-10, atol=1e-10 * np.abs(D).max())
    np.testing.assert_allclose(fa, f, rtol=1e-10, atol=1e-10 * np.abs(np.asarray(f)).max())
    err = np.abs(np.linalg.inv(D) - G).max(axis=(1, 2)) / np.abs(G).max(axis=(1, 2))
    assert err.max() <= 1e-10, err.max()
    det_err = np.abs(np.linalg.det(D) - np.asarray(det)) / np.abs(np.asarray(det))
    assert det_err.max() <= 1e-10, det_err.max()
    print(f"max rel err inv(D) vs (3.14): {err.max():.2e}; det: {det_err.max():.2e}")


def test_chi_maps_round_trip(rng):
    xa = jnp.asarray(random_states(rng, 200))
    chi_cf = jax.vmap(lambda x: L.chi_of_state(x, V))(xa)
    chi_ad = jax.vmap(lambda x: L.chi_autodiff(x, V))(xa)
    np.testing.assert_allclose(chi_cf, chi_ad, rtol=1e-11, atol=1e-10)
    back = jax.vmap(lambda c: L.state_of_chi(c, V))(chi_cf)
    np.testing.assert_allclose(back, xa, rtol=1e-10, atol=1e-9)


def _closed_loop_rhs(xa, lam, r_ref, psi_ref):
    w = L.zeta(xa, lam, P, r_ref, psi_ref)
    return dynamics.augmented_field(xa, w, V)


@functools.cache
def _exact_sim(substeps):
    """Nonlinear (3.9)+(3.7) under zeta evaluated at every RK4 stage, lambda piecewise constant."""
    dT = P.guidance.dT
    h = dT / substeps

    def one_sample(xa, lam, r_ref, psi_ref):
        f = lambda x, l: _closed_loop_rhs(x, l, r_ref, psi_ref)
        xa = jax.lax.fori_loop(0, substeps, lambda _, x: dynamics.rk4_step(f, x, lam, h), xa)
        return xa

    def run(xa0, lams, r_ref, psi_ref):
        def body(xa, lam):
            xn = one_sample(xa, lam, r_ref, psi_ref)
            return xn, L.chi_of_state(xn, V)

        return jax.lax.scan(body, xa0, lams)[1]

    return jax.jit(run)


@functools.cache
def _held_sim(substeps):
    """Sample-and-hold: zeta computed at each sample time and held over dT (a real controller)."""
    dT = P.guidance.dT
    h = dT / substeps

    def run(xa0, lams, r_ref, psi_ref):
        def body(xa, lam):
            w = L.zeta(xa, lam, P, r_ref, psi_ref)
            f = lambda x, _: dynamics.augmented_field(x, w, V)
            xn = jax.lax.fori_loop(0, substeps, lambda _, x: dynamics.rk4_step(f, x, None, h), xa)
            return xn, L.chi_of_state(xn, V)

        return jax.lax.scan(body, xa0, lams)[1]

    return jax.jit(run)


def _linear_prediction(chi0_e, lams):
    A, B = L.discretize(P.guidance)

    def body(c, lam):
        c = A @ c + B @ lam
        return c, c

    return jax.lax.scan(body, chi0_e, lams)[1]


def _exactness_case(rng):
    n = int(round(2.0 / P.guidance.dT))  # 2 s
    lams = jnp.asarray(rng.normal(size=(n, 4)) * np.array([0.8, 0.8, 0.8, 0.3]))
    xa0 = jnp.asarray(dynamics.hover_state([1.0, -2.0, 1.5], 0.3, V)).at[6:9].set(jnp.array([0.2, -0.1, 0.05]))
    r_ref, psi_ref = jnp.array([1.5, -1.0, 1.2]), 0.5
    chi0_e = L.to_error_coords(L.chi_of_state(xa0, V), r_ref, psi_ref)
    lin = np.asarray(_linear_prediction(chi0_e, lams))
    return xa0, lams, r_ref, psi_ref, lin


def test_linearizing_law_is_exact(rng):
    xa0, lams, r_ref, psi_ref, lin = _exactness_case(rng)
    chis = _exact_sim(50)(xa0, lams, r_ref, psi_ref)
    chis_e = np.asarray(jax.vmap(lambda c: L.to_error_coords(c, r_ref, psi_ref))(chis))
    err = np.abs(chis_e - lin).max()
    assert err <= 1e-8, err
    held = _held_sim(50)(xa0, lams, r_ref, psi_ref)
    held_e = np.asarray(jax.vmap(lambda c: L.to_error_coords(c, r_ref, psi_ref))(held))
    dev = np.abs(held_e[:, :3] - lin[:, :3]).max()
    print(f"exact closed loop max |chi - chi_lin| over 2 s: {err:.2e}; sample-and-hold position deviation {dev:.2e} m")
    assert dev > err  # holding zeta is not exact; its size is reported, not bounded


def test_translation_invariance_in_error_coordinates():
    xa = jnp.asarray(dynamics.hover_state([1.0, 2.0, 3.0], 0.2, V)).at[6].set(0.3)
    lam = jnp.array([0.1, -0.2, 0.3, 0.05])
    z = jax.jit(L.zeta, static_argnames="method")
    w1 = z(xa, lam, P, jnp.array([1.5, 2.5, 3.0]), 0.1)
    shift = jnp.array([10.0, -4.0, 2.0])
    w2 = z(xa.at[0:3].add(shift), lam, P, jnp.array([1.5, 2.5, 3.0]) + shift, 0.1)
    np.testing.assert_allclose(w1, w2, rtol=1e-12, atol=1e-12)
    # the three ways to evaluate the law agree
    for method in ("closed_form", "autodiff"):
        np.testing.assert_allclose(z(xa, lam, P, jnp.array([1.5, 2.5, 3.0]), 0.1, method=method), w1,
                                   rtol=1e-10, atol=1e-10)


def test_zoh_matches_scipy():
    At, Bt = L.continuous_model(P.guidance)
    A, B = L.discretize(P.guidance)
    Ad, Bd, *_ = scipy.signal.cont2discrete((np.asarray(At), np.asarray(Bt), np.eye(14), np.zeros((14, 4))), 0.05)
    np.testing.assert_allclose(A, Ad, atol=1e-13)
    np.testing.assert_allclose(B, Bd, atol=1e-13)
    # A~ is Hurwitz with the default gains
    assert np.all(np.linalg.eigvals(np.asarray(At)).real < 0)


def test_thrust_update_is_exact_zoh():
    # erratum 11: for a step h the ZOH of (3.7) is [[1, h], [0, 1]] delta + [h^2/2, h] eta1
    At = np.array([[0.0, 1.0], [0.0, 0.0]])
    Bt = np.array([[0.0], [1.0]])
    for h in (0.002, 0.05, 1.0):
        Ad, Bd, *_ = scipy.signal.cont2discrete((At, Bt, np.eye(2), np.zeros((2, 1))), h)
        delta = np.array([12.0, -0.4])
        np.testing.assert_allclose(L.thrust_update(jnp.asarray(delta), 3.0, h), Ad @ delta + Bd[:, 0] * 3.0, atol=1e-12)


def test_final_attitude(rng):
    g = P.guidance
    for _ in range(300):
        a, b = rng.normal(size=3), rng.normal(size=3)
        Rf, phi, th, psi, vert = L.final_attitude(jnp.asarray(a), jnp.asarray(b), 0.7, g)
        Rf = np.asarray(Rf)
        np.testing.assert_allclose(Rf.T @ Rf, np.eye(3), atol=1e-12)
        assert np.isclose(np.linalg.det(Rf), 1.0)
        np.testing.assert_allclose(Rf[:, 0], (b - a) / np.linalg.norm(b - a), atol=1e-12)
        assert not bool(vert) and Rf[2, 2] > 0 and abs(phi) < np.pi / 2 and abs(th) < np.pi / 2
        np.testing.assert_allclose(dynamics.rotation(phi, th, psi), Rf, atol=1e-10)
    for dz in (1.0, -0.6):
        _, _, _, psi, vert = L.final_attitude(jnp.zeros(3), jnp.array([0.0, 0.0, dz]), 0.7, g)
        assert bool(vert) and float(psi) == 0.7


def test_boundary_thrust():
    acc = jnp.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    np.testing.assert_allclose(L.thrust_at_boundary(acc, V), V.m * np.array([9.81, np.hypot(1.0, 9.81)]))


def test_jit_vmap_grad_of_zeta_and_maps(rng):
    xa = jnp.asarray(random_states(rng, 8)) * jnp.array([1] * 3 + [0.3] * 3 + [1] * 8)
    lam = jnp.asarray(rng.normal(size=(8, 4)))
    z = jax.jit(jax.vmap(lambda x, l: L.zeta(x, l, P)))(xa, lam)
    assert z.shape == (8, 4) and np.all(np.isfinite(z))
    g = jax.jit(jax.grad(lambda x: L.zeta(x, lam[0], P).sum()))(xa[0])
    assert np.all(np.isfinite(g))
    g2 = jax.jit(jax.jacfwd(lambda c: L.state_of_chi(c, V)))(L.chi_of_state(xa[0], V))
    assert np.all(np.isfinite(g2))
    gk = jax.jit(jax.grad(lambda p: L.zeta(xa[0], lam[0], p).sum(), allow_int=True))(P)
    assert np.isfinite(gk.guidance.hurwitz_r).all() and np.isfinite(gk.vehicle.m)


@pytest.mark.parametrize(
    "edit, msg",
    [
        (lambda x: x.at[12].set(0.0), "u1"),
        (lambda x: x.at[12].set(-1.0), "u1"),
        (lambda x: x.at[3].set(np.pi / 2), "phi"),
        (lambda x: x.at[4].set(-2.0), "theta"),
        (lambda x: x.at[0].set(np.nan), "NaN"),
        (lambda x: x[:12], "shape"),
    ],
)
def test_bad_states_raise(edit, msg):
    xa = jnp.asarray(dynamics.hover_state(vehicle=V))
    with pytest.raises(L.StateError, match=msg):
        L.check_state(edit(xa))
