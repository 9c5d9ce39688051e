"""jaxguide.cost: the (3.38a)/(3.40) expansion, f_sat, a_hat (3.47), tilt rows, barrier weights, erratum 15.

References: direct evaluation (cost.stage_cost_direct) and the NumPy re-derivations in
jaxguide.reference.mpc_numpy (a_hat_np, tilt_rows_np, its own stage cost), plus params'
in_tilt_polygon_margin.
"""

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from jaxguide import cost
from jaxguide.params import TACTICAL, ParameterError, in_tilt_polygon_margin, validate
from jaxguide.reference.mpc_numpy import _stage_cost_np, a_hat_np, tilt_rows_np

SEEDS = st.integers(0, 2**31 - 1)


def _random_weights(rng, p=TACTICAL):
    """Random (not necessarily erratum-15-valid) weights and mu13, mu14 in their ranges."""
    Qr = np.linalg.qr(rng.normal(size=(3, 3)))[0]
    R_r = Qr @ np.diag(rng.uniform(0.1, 5.0, 3)) @ Qr.T
    Ql = np.linalg.qr(rng.normal(size=(4, 4)))[0]
    R_l = Ql @ np.diag(rng.uniform(1e-3, 1.0, 4)) @ Ql.T
    return p.replace(
        R_r=R_r, R_l=R_l, R_rl=0.1 * rng.normal(size=(3, 4)), q_r=rng.normal(size=3), q_l=rng.normal(size=4),
        q_psi=rng.uniform(0.01, 3.0), mu13=rng.uniform(0.05, 1.0), mu14=rng.uniform(0.05, 5.0),
    )


@settings(max_examples=40, deadline=None)
@given(SEEDS, st.booleans())
def test_stage_quadratic_equals_direct(seed, valid):
    rng = np.random.default_rng(seed)
    p = _random_weights(rng)
    r, target, anchor, r_O = (rng.normal(scale=2.0, size=3) for _ in range(4))
    psi_e, lam = rng.uniform(-math.pi, math.pi), rng.normal(scale=3.0, size=4)
    H_rr, H_rl, H_ll, H_pp, h_r, h_l, c = (np.asarray(a) for a in cost.stage_quadratic(target, anchor, r_O, valid, p))
    quad = (0.5 * r @ H_rr @ r + r @ H_rl @ lam + 0.5 * lam @ H_ll @ lam + 0.5 * H_pp * psi_e**2 + h_r @ r
            + h_l @ lam + c)
    direct = float(cost.stage_cost_direct(r, psi_e, lam, target, anchor, r_O, valid, p))
    ref = _stage_cost_np(r, psi_e, lam, target, anchor, r_O, valid, p.guidance)
    scale = max(1.0, abs(ref))
    assert abs(quad - ref) <= 1e-11 * scale
    assert abs(direct - ref) <= 1e-11 * scale


@settings(max_examples=30, deadline=None)
@given(SEEDS)
def test_f_sat(seed):
    rng = np.random.default_rng(seed)
    u = rng.normal(size=3)
    u /= np.linalg.norm(u)
    inside = u * rng.uniform(0.0, 1.0)
    outside = u * rng.uniform(1.0 + 1e-9, 100.0)
    assert float(cost.f_sat(jnp.asarray(inside))) == 1.0
    fo = float(cost.f_sat(jnp.asarray(outside)))
    assert fo < 1.0
    assert abs(fo - 1.0 / np.linalg.norm(outside)) <= 1e-14


def test_f_sat_nan_safe_at_zero():
    g = jax.grad(lambda w: cost.f_sat(w))(jnp.zeros(3))
    assert np.all(np.isfinite(g)) and np.all(g == 0)
    # and the tactical coefficients of (3.40) when the anchor sits on r_O
    ga = jax.grad(lambda a: cost.tactical_affine(jnp.zeros(3), a, a, True, 0.6, 0.5)[0])(jnp.ones(3))
    assert np.all(np.isfinite(ga))
    gn = jax.grad(lambda w: cost.safe_norm(w))(jnp.zeros(3))
    assert np.all(np.isfinite(gn))


def test_a_hat_magnitude_piecewise():
    p = TACTICAL.replace(mu15=0.5, mu16=1.5, mu17=0.8)
    cases = {0.0: 0.0, 0.5: 0.0, 0.75: 0.2, 1.0: 0.4, 1.25: 0.6, 1.5: 0.8, 4.0: 0.8}
    for d, want in cases.items():
        assert abs(float(cost.terminal_accel_magnitude(d, p)) - want) <= 1e-14, d


@settings(max_examples=30, deadline=None)
@given(SEEDS, st.booleans())
def test_terminal_accel_matches_numpy(seed, hold):
    rng = np.random.default_rng(seed)
    p = TACTICAL.replace(mu17=rng.uniform(0.0, 1.0), mu18=rng.uniform(0.0, 1.0), mu15=0.4, mu16=1.2)
    r_prev, r_term, r_next = rng.normal(size=(3, 3))
    d = rng.uniform(0.0, 2.0)
    a = np.asarray(cost.terminal_accel(d, r_prev, r_term, r_next, not hold, p))
    a_ref = a_hat_np(d, r_prev, r_term, r_next, hold, p)
    assert np.max(np.abs(a - a_ref)) <= 1e-13
    if hold:
        assert np.all(a == 0)


@settings(max_examples=30, deadline=None)
@given(SEEDS)
def test_a_hat_clipped_into_tilt_polygon(seed):
    """A mu17 far beyond the polygon (not validated) is scaled radially onto its boundary."""
    rng = np.random.default_rng(seed)
    p = TACTICAL.replace(mu17=rng.uniform(20.0, 60.0), mu18=rng.uniform(0.0, 1.0))
    r_prev, r_term, r_next = rng.normal(size=(3, 3))
    a = np.asarray(cost.terminal_accel(5.0, r_prev, r_term, r_next, True, p))
    g = p.guidance
    d = g.mu18 * _unit(r_term - r_prev) + (1 - g.mu18) * _unit(r_next - r_term)
    raw = g.mu17 * d
    if np.min(in_tilt_polygon_margin(p, raw)) >= 0:  # the blended direction nearly cancelled
        assert np.max(np.abs(a - raw)) <= 1e-14
        return
    marg = in_tilt_polygon_margin(p, a)
    assert np.min(marg) >= -1e-10 and np.min(marg) <= 1e-10  # on the boundary
    assert np.linalg.norm(a) < np.linalg.norm(raw)
    assert np.linalg.norm(np.cross(a, raw)) <= 1e-10 * np.linalg.norm(raw) ** 2  # radial: parallel
    assert a @ raw > 0


def test_a_hat_inside_is_unclipped():
    p = TACTICAL.replace(mu17=0.5, mu18=1.0)
    a = np.asarray(cost.terminal_accel(5.0, np.zeros(3), np.array([1.0, 0, 0]), np.array([2.0, 0, 0]), True, p))
    assert np.max(np.abs(a - np.array([0.5, 0, 0]))) <= 1e-15


def _unit(x):
    return x / np.linalg.norm(x)


@pytest.mark.parametrize("sides", [3, 8, 13])
def test_tilt_rows_match_numpy(sides):
    p = TACTICAL.replace(tilt_sides=sides, phi_max=0.5, theta_max=0.7)
    C, d = (np.asarray(x) for x in cost.tilt_rows(p))
    Cn, dn = tilt_rows_np(p)
    assert np.max(np.abs(C - Cn)) <= 1e-14 and np.max(np.abs(d - dn)) <= 1e-12
    # the polygon's vertices lie on the cone ||a_xy|| = tan(beta) (a_z + g)
    az = 1.3
    ang = 2 * np.pi * np.arange(sides) / sides
    rad = math.tan(0.5) * (az + 9.81)
    verts = np.stack([rad * np.cos(ang), rad * np.sin(ang), np.full(sides, az)], 1)
    assert np.all(np.abs(np.max((verts @ Cn[:sides].T - dn[:sides]), axis=0)) <= 1e-12)


def test_barrier_weights_hover_and_clip():
    p = TACTICAL
    v = p.vehicle
    S = 7
    Th = v.m * v.g / 4
    w, clipped = cost.barrier_weights(jnp.zeros(S), jnp.zeros(S), jnp.full((S, 4), Th), p)
    assert np.max(np.abs(np.asarray(w) - 1.0)) <= 1e-14 and not bool(clipped)
    rng = np.random.default_rng(1)
    roll, pitch = rng.uniform(-0.5, 0.5, S), rng.uniform(-0.5, 0.5, S)
    thrust = rng.uniform(1.0, 10.0, (S, 4))
    w, clipped = cost.barrier_weights(jnp.asarray(roll), jnp.asarray(pitch), jnp.asarray(thrust), p)
    def factors(roll, pitch, thrust):
        return np.concatenate([((v.phi_max**2 - roll**2) / v.phi_max**2)[:, None],
                               ((v.theta_max**2 - pitch**2) / v.theta_max**2)[:, None],
                               (thrust - v.T_min) / (Th - v.T_min), (v.T_max - thrust) / (v.T_max - Th)], 1)

    fl = p.guidance.clip_floor
    assert np.max(np.abs(np.asarray(w) * np.prod(factors(roll, pitch, thrust), 1) - 1.0)) <= 1e-12
    assert not bool(clipped)
    thrust[3, 2] = v.T_max  # a factor of 0 -> clipped at clip_floor
    roll[5] = 0.7  # beyond phi_max: a negative factor -> clipped
    w, clipped = cost.barrier_weights(jnp.asarray(roll), jnp.asarray(pitch), jnp.asarray(thrust), p)
    want = 1.0 / np.prod(np.maximum(factors(roll, pitch, thrust), fl), 1)
    assert bool(clipped) and np.max(np.abs(np.asarray(w) / want - 1.0)) <= 1e-12
    assert float(w[3]) > 100 and float(w[5]) > 100  # the floor, not a division by ~0
    off = dataclasses.replace(p, guidance=dataclasses.replace(p.guidance, barrier_weighting=False))
    w, clipped = cost.barrier_weights(jnp.asarray(roll), jnp.asarray(pitch), jnp.asarray(thrust), off)
    assert np.all(np.asarray(w) == 1.0) and not bool(clipped)


def test_erratum15_validation():
    R_r, R_l = np.eye(3), np.eye(4) * 0.01
    ok = TACTICAL.replace(R_rl=np.full((3, 4), 0.02))  # Schur: 1 - 4 * 0.04 = 0.84 on the ones-direction
    validate(ok)
    cost.validate_weights(ok)
    bad = TACTICAL.replace(R_r=R_r, R_l=R_l, R_rl=np.full((3, 4), 0.06))  # 1 - 3*4*0.0036/0.01 < 0
    with pytest.raises(ParameterError, match="erratum 15"):
        cost.validate_weights(bad)
    # passes erratum 15 but fails the chapter's printed (strict, factor 2) condition
    mid = TACTICAL.replace(R_rl=np.eye(3, 4) * 0.08)  # Schur 1 - 0.64 = 0.36, strict 1 - 1.28 < 0
    cost.validate_weights(mid)
    with pytest.raises(ParameterError, match="erratum 15"):
        cost.validate_weights(mid.replace(erratum15_strict=True))
    with pytest.raises(ParameterError, match="R_l"):
        cost.validate_weights(TACTICAL.replace(R_l=-np.eye(4)))
