"""The MPC cost (3.37)–(3.45), boundary conditions (3.46)–(3.47) and the horizon structure.

Horizon (Sect. 3.4.8, SPEC "Cost"): at step i (0 <= i < n_t) of segment k the horizon covers the rest
of segment k and the full segments k+1 .. k+nu_s-1.  jaxguide stores it in *absolute* stage indices
s = 0 .. N (N = n_t nu_s): stages s < i are inert (they belong to the part of segment k already
flown), the measured state sits at s = i, and the terminal state is always s = N.  Stage s belongs to
segment offset o = s // n_t (segment l = k + o), which tracks r_hat_{l+1} with discount nu_dis^o,
tactical anchor r_hat_l and nearest obstacle point r_O,l.

Stage cost (3.38a) with r~ of (3.40) substituted (errata 3, 4):

    r~ = mu13 (r - r_hat_{l+1}) + (1 - mu13) f_sat(mu14 (r_hat_l - r_O,l)) (r - r_O,l)  =  a r - b,
    l~ = [r~; lam]' R~ [r~; lam] + q_psi (psi - psi_f)^2 + q~_r' r~ + q~_l' lam,

a masked r_O,l uses mu13 = 1.  The quadratic form in (r, lam) is expanded here directly
(:func:`stage_quadratic`) and tested against :func:`stage_cost_direct`.  The stage cost is divided by
g_barrier (3.44)–(3.45), evaluated on the previous solution's predicted roll, pitch and rotor thrusts,
each factor normalized by its hover value and clipped at ``clip_floor`` (:func:`barrier_weights`,
shared by the JAX MPC and the NumPy reference).  Mayer terms (3.38b) sit at the end of each segment.

Everything here is pure JAX on one problem; ``vmap`` batches.
"""

from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np

from jaxguide.params import Params, tilt_angle
from jaxguide.params import check as _check_params


def safe_norm(x, axis=-1, keepdims=False):
    """||x|| with a finite gradient at 0 (double where)."""
    sq = jnp.sum(x * x, axis=axis, keepdims=keepdims)
    nz = sq > 0
    return jnp.where(nz, jnp.sqrt(jnp.where(nz, sq, 1.0)), 0.0)


def safe_unit(x):
    """x / ||x||, and 0 where x = 0."""
    n = safe_norm(x, keepdims=True)
    return jnp.where(n > 0, x / jnp.where(n > 0, n, 1.0), 0.0)


def f_sat(w):
    """f_sat(w) = sat(||w||) / ||w|| = min(1, 1 / ||w||) (3.40); 1 at w = 0, NaN-safe."""
    n = safe_norm(w)
    return jnp.where(n > 1.0, 1.0 / jnp.where(n > 1.0, n, 1.0), 1.0)


def tactical_affine(target, anchor, r_O, r_O_valid, mu13, mu14):
    """Coefficients of r~ = a r - b (3.40): a scalar, b[3].

    Args:
        target: r_hat_{l+1}[3]; anchor: r_hat_l[3]; r_O: nearest obstacle point r_O,l[3];
        r_O_valid: bool, False -> mu13 = 1 (pure waypoint tracking); mu13, mu14: user parameters.
    """
    m13 = jnp.where(r_O_valid, mu13, 1.0)
    fs = f_sat(mu14 * (anchor - r_O))
    a = m13 + (1.0 - m13) * fs
    b = m13 * target + (1.0 - m13) * fs * jnp.where(r_O_valid, r_O, 0.0)
    return a, b


def stage_cost_direct(r, psi_e, lam, target, anchor, r_O, r_O_valid, params: Params):
    """(3.38a) with (3.40) evaluated directly (no expansion), psi_e = psi - psi_f. Scalar."""
    g = params.guidance
    m13 = jnp.where(r_O_valid, g.mu13, 1.0)
    fs = f_sat(g.mu14 * (anchor - r_O))
    rt = m13 * (r - target) + (1.0 - m13) * fs * (r - r_O)
    z = jnp.concatenate([rt, lam])
    Rt = jnp.block([[jnp.asarray(g.R_r), jnp.asarray(g.R_rl)], [jnp.asarray(g.R_rl).T, jnp.asarray(g.R_l)]])
    return z @ Rt @ z + g.q_psi * psi_e**2 + jnp.asarray(g.q_r) @ rt + jnp.asarray(g.q_l) @ lam


def stage_quadratic(target, anchor, r_O, r_O_valid, params: Params):
    """Expansion of (3.38a) in (r, psi_e, lam): 1/2 z'Hz + h'z + c with z = [r, psi_e, lam].

    Returns:
        (H_rr[3,3], H_rl[3,4], H_ll[4,4], H_pp scalar, h_r[3], h_l[4], const).
    """
    g = params.guidance
    R_r, R_rl, R_l = jnp.asarray(g.R_r), jnp.asarray(g.R_rl), jnp.asarray(g.R_l)
    q_r, q_l = jnp.asarray(g.q_r), jnp.asarray(g.q_l)
    a, b = tactical_affine(target, anchor, r_O, r_O_valid, g.mu13, g.mu14)
    # r~ = a r - b: r~'R_r r~ = a^2 r'R_r r - 2 a b'R_r r + b'R_r b;  2 r~'R_rl lam = 2 a r'R_rl lam - 2 b'R_rl lam
    H_rr = 2.0 * a * a * R_r
    H_rl = 2.0 * a * R_rl
    H_ll = 2.0 * R_l
    H_pp = 2.0 * g.q_psi
    h_r = -2.0 * a * (R_r @ b) + a * q_r
    h_l = -2.0 * (R_rl.T @ b) + q_l
    const = b @ R_r @ b - q_r @ b
    return H_rr, H_rl, H_ll, H_pp, h_r, h_l, const


def terminal_accel_magnitude(d_term, params: Params):
    """a^(d) of (3.47a): 0 up to mu15, linear to mu17 at mu16, mu17 beyond (m/s^2)."""
    g = params.guidance
    ramp = g.mu17 * (d_term - g.mu15) / (g.mu16 - g.mu15)
    return jnp.where(d_term <= g.mu15, 0.0, jnp.where(d_term >= g.mu16, g.mu17, ramp))


def tilt_rows(params: Params):
    """Linear rows on r'' (SPEC, attitude limits): C[n_sides + 2, 3] a <= d[n_sides + 2].

    The regular n-gon inscribed in the tilt cone ||a_xy|| <= tan(beta) (a_z + g), beta = min(phi_max,
    theta_max), a vertex on +x; then 4 T_min + Delta <= m (a_z + g) <= (4 T_max - Delta) cos(beta).
    """
    v, g = params.vehicle, params.guidance
    n = g.tilt_sides
    beta = jnp.minimum(v.phi_max, v.theta_max)
    ang = (2 * np.arange(n) + 1) * np.pi / n
    k = jnp.tan(beta) * math.cos(math.pi / n)
    Cp = jnp.stack([jnp.cos(ang), jnp.sin(ang), -k * jnp.ones(n)], axis=1)
    dp = k * v.g * jnp.ones(n)
    Ct = jnp.array([[0.0, 0.0, -1.0], [0.0, 0.0, 1.0]]) * v.m
    lo = v.m * v.g - (4 * v.T_min + g.thrust_reserve)
    hi = (4 * v.T_max - g.thrust_reserve) * jnp.cos(beta) - v.m * v.g
    dt = jnp.stack([lo, hi])
    return jnp.concatenate([Cp, Ct]), jnp.concatenate([dp, dt])


def clip_into_tilt(a, params: Params):
    """Scale a[3] radially (toward 0) into the tilt polygon and thrust bounds (a = 0 is inside)."""
    C, d = tilt_rows(params)
    Ca = C @ a
    ratio = jnp.where(Ca > 0, d / jnp.where(Ca > 0, Ca, 1.0), jnp.inf)
    return a * jnp.minimum(1.0, jnp.min(ratio))


def terminal_accel(d_term, r_prev, r_term, r_next, has_next, params: Params):
    """a_hat of (3.46)–(3.47): magnitude by (3.47a), direction by the mu18 blend (3.47b), clipped.

    Args:
        d_term: distance of the terminal waypoint r_hat_{k+nu_s} to O (m).
        r_prev, r_term, r_next: r_hat_{k+nu_s-1}, r_hat_{k+nu_s}, r_hat_{k+nu_s+1} (m).
        has_next: False in hold mode (the terminal waypoint is the path's last): a_hat = 0.
    """
    g = params.guidance
    d = g.mu18 * safe_unit(r_term - r_prev) + (1.0 - g.mu18) * safe_unit(r_next - r_term)
    a = terminal_accel_magnitude(d_term, params) * d
    return jnp.where(has_next, clip_into_tilt(a, params), 0.0)


def barrier_weights(roll, pitch, thrust, params: Params):
    """Stage weights 1 / g_barrier of (3.44)–(3.45), normalized by the hover value, factors clipped.

    Args:
        roll, pitch: [S] predicted angles (rad); thrust: [S, 4] predicted rotor thrusts (N).
    Returns:
        (weights[S], clipped bool): each normalized factor (phi_max^2 - phi^2) / phi_max^2, ...,
        (T_p - T_min) / (T_hover - T_min), (T_max - T_p) / (T_max - T_hover) is clipped at
        ``clip_floor``; ``clipped`` says whether any was.  All ones when barrier_weighting is off.
    """
    v, g = params.vehicle, params.guidance
    Th = v.m * v.g / 4.0
    factors = jnp.concatenate(
        [
            ((v.phi_max**2 - roll**2) / v.phi_max**2)[:, None],
            ((v.theta_max**2 - pitch**2) / v.theta_max**2)[:, None],
            (thrust - v.T_min) / (Th - v.T_min),
            (v.T_max - thrust) / (v.T_max - Th),
        ],
        axis=1,
    )
    clipped = jnp.any(factors < g.clip_floor)
    gb = jnp.prod(jnp.maximum(factors, g.clip_floor), axis=1)
    if not g.barrier_weighting:
        return jnp.ones_like(roll), jnp.zeros((), bool)
    return 1.0 / gb, clipped


def horizon(i, params: Params):
    """Static horizon structure for step i: per absolute stage s = 0..N-1.

    Returns:
        dict with ``seg[N]`` (segment offset o = s // n_t), ``active[N]`` (s >= i), ``discount[N]``
        (nu_dis^o), and ``seg_end[N+1]`` (True at s = (o + 1) n_t, where Mayer terms sit).
    """
    g = params.guidance
    N = g.horizon
    s = jnp.arange(N)
    seg = s // g.n_t
    se = jnp.arange(N + 1)
    return {
        "seg": seg,
        "active": s >= i,
        "discount": jnp.asarray(g.nu_dis) ** seg,
        "seg_end": (se > 0) & (se % g.n_t == 0),
        "end_seg": jnp.maximum(se // g.n_t - 1, 0),
    }


def validate_weights(params: Params) -> Params:
    """Erratum 15: R_l > 0 and R~_r - R~_rl R_l^-1 R~_rl^T > 0 (raises ParameterError). Also all ranges.

    The generated check of every field (:func:`jaxguide.params.check`; traced values skipped).
    """
    return _check_params(params, None, "cost.validate_weights")


__all__ = [
    "barrier_weights",
    "clip_into_tilt",
    "f_sat",
    "horizon",
    "safe_norm",
    "stage_cost_direct",
    "stage_quadratic",
    "tactical_affine",
    "terminal_accel",
    "terminal_accel_magnitude",
    "tilt_angle",
    "tilt_rows",
    "validate_weights",
]

