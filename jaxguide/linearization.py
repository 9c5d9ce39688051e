"""Output-feedback linearization of the quadcopter (3.13)–(3.23).

Output ``y = [r, psi]`` has vector relative degree {4, 4, 4, 2} for the augmented system of
:func:`jaxguide.dynamics.augmented_field`, so

    [r''''; psi''] = f(xa) + D(xa) w,        w = [eta1, u2, u3, u4]          (3.13, erratum 2)

``f`` and the input matrix ``D`` (the chapter's ``G^{-1}``) are computed here by Lie derivatives
with JAX autodiff; the chapter's closed form (3.14), corrected (erratum 10), is kept as an
independent check (:func:`G_closed_form`).  The linearizing law (3.17)/(3.20)

    zeta = G (-f + K chi + lambda),   G = D^{-1}

makes ``chi = [r, r', r'', r''', psi, psi']`` obey ``chi' = A~ chi + B~ lambda`` (3.21), discretized by
zero-order hold (3.22).  ``K`` holds the Hurwitz gains of (3.18).  In *error coordinates* the
position and yaw are taken relative to an origin ``(r_ref, psi_ref)`` so that the pre-stabilizing
term ``A_r0 r`` pulls toward the MPC's terminal waypoint, not the world origin.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import jax.scipy.linalg as jsl
import numpy as np

from jaxguide import dynamics
from jaxguide.params import Guidance, Params, Vehicle

NX = 14  #: size of chi
NU = 4  #: size of lambda (and of w)
E3 = (0.0, 0.0, 1.0)


class StateError(ValueError):
    """A state is outside the linearization's domain (u1 <= 0, |phi| or |theta| >= pi/2, NaN, shape)."""


def check_state(xa) -> None:
    """Raise :class:`StateError` if a concrete augmented state xa[14] is outside the domain.

    Skipped for traced values (inside jit the rollouts report these through status bits).
    """
    if isinstance(xa, jax.core.Tracer):
        return
    a = np.asarray(xa)
    if a.shape[-1:] != (14,):
        raise StateError(f"xa must have shape [..., 14] (x(12), u1, du1), got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise StateError("xa contains NaN or inf")
    if np.any(a[..., 12] <= 0):
        raise StateError(f"total thrust u1 = {a[..., 12].min()} must be > 0 N")
    if np.any(np.abs(a[..., 3]) >= np.pi / 2) or np.any(np.abs(a[..., 4]) >= np.pi / 2):
        raise StateError("roll phi and pitch theta must lie in (-pi/2, pi/2)")


# ----------------------------------------------------------------------------------------------
# Lie derivatives


def _drift(vehicle):
    return lambda xa: dynamics.augmented_field(xa, jnp.zeros(4, xa.dtype), vehicle)


def _input_matrix(xa, vehicle):
    # the augmented field is affine in w: its Jacobian in w is the input matrix [14, 4]
    return jax.jacfwd(lambda w: dynamics.augmented_field(xa, w, vehicle))(jnp.zeros(4, xa.dtype))


def _lie(phi, F):
    return lambda xa: jax.jvp(phi, (xa,), (F(xa),))[1]


def _output_derivatives(vehicle: Vehicle):
    F = _drift(vehicle)
    r0 = lambda xa: xa[0:3]
    r1 = _lie(r0, F)
    r2 = _lie(r1, F)
    r3 = _lie(r2, F)
    r4 = _lie(r3, F)
    p0 = lambda xa: xa[5:6]
    p1 = _lie(p0, F)
    p2 = _lie(p1, F)
    return (r0, r1, r2, r3, r4), (p0, p1, p2)


def lie_f_D(xa, vehicle: Vehicle):
    """f[4] and D[4, 4] of (3.13) at xa[14] by Lie derivatives (autodiff of the vector field)."""
    (r0, r1, r2, r3, r4), (p0, p1, p2) = _output_derivatives(vehicle)
    Gm = _input_matrix(xa, vehicle)
    f = jnp.concatenate([r4(xa), p2(xa)])
    D = jnp.concatenate([jax.jacfwd(r3)(xa) @ Gm, jax.jacfwd(p1)(xa) @ Gm])
    return f, D


def chi_autodiff(xa, vehicle: Vehicle):
    """chi[14] = [r, r', r'', r''', psi, psi'] from xa by Lie derivatives (reference for :func:`chi_of_state`)."""
    (r0, r1, r2, r3, _), (p0, p1, _) = _output_derivatives(vehicle)
    return jnp.concatenate([r0(xa), r1(xa), r2(xa), r3(xa), p0(xa), p1(xa)])


def f_D_analytic(xa, vehicle: Vehicle):
    """f[4] and D[4, 4] of (3.13) in closed form (hand-derived; equal to :func:`lie_f_D`, much cheaper).

    With a x e3 = [a2, -a1, 0] and the drift angular acceleration om0' = -I^{-1} (om x I om):
    r'''' = R [om x (om x e3) u1 + (om' x e3) u1 + 2 (om x e3) du1 + e3 eta1] / m and
    psi'' = gamma3' om + gamma3 . om', gamma3 = [0, s(phi)/c(theta), c(phi)/c(theta)] the last row of
    Gamma^{-1}.  Used by :func:`zeta` at every physics step of the rollouts.
    """
    phi, th, psi = xa[3], xa[4], xa[5]
    om, u1, du1 = xa[9:12], xa[12], xa[13]
    m = vehicle.m
    I = jnp.asarray(vehicle.inertia, xa.dtype)
    R = dynamics.rotation(phi, th, psi)
    e3 = jnp.array(E3, xa.dtype)
    om0 = -jnp.cross(om, I * om) / I

    def cross_e3(a):
        return jnp.stack([a[1], -a[0], jnp.zeros_like(a[0])])

    f_r = R @ (jnp.cross(om, cross_e3(om)) * u1 + cross_e3(om0) * u1 + 2.0 * cross_e3(om) * du1) / m
    cf, sf, ct, st = jnp.cos(phi), jnp.sin(phi), jnp.cos(th), jnp.sin(th)
    zero = jnp.zeros_like(phi)
    g3 = jnp.stack([zero, sf / ct, cf / ct])
    rates = dynamics.gamma_inv(phi, th) @ om
    dg3_dphi = jnp.stack([zero, cf / ct, -sf / ct])
    dg3_dth = jnp.stack([zero, sf * st / ct**2, cf * st / ct**2])
    f_psi = (dg3_dphi * rates[0] + dg3_dth * rates[1]) @ om + g3 @ om0
    # columns: eta1 -> R e3 / m; torque tau -> R ((I^-1 tau) x e3) u1 / m and gamma3 . I^-1 tau
    Iinv = 1.0 / I
    zeros3 = jnp.zeros(3, xa.dtype)
    Dr_tau = R @ jnp.stack([zeros3.at[1].set(Iinv[1]), zeros3.at[0].set(-Iinv[0]), zeros3]) * (u1 / m)
    D_r = jnp.concatenate([(R @ e3 / m)[:, None], Dr_tau], axis=1)
    D_psi = jnp.concatenate([jnp.zeros(1, xa.dtype), g3 * Iinv])[None, :]
    return jnp.concatenate([f_r, f_psi[None]]), jnp.concatenate([D_r, D_psi], axis=0)


def G_closed_form(xa, vehicle: Vehicle):
    """The chapter's (3.14), corrected (erratum 10): G = D^{-1}, float[4, 4].

    Entries (3,2) and (4,2) carry cos(theta) where cos(phi) is printed, and (4,4) is I3 cos(theta) / cos(phi).
    """
    phi, th, psi, u1 = xa[3], xa[4], xa[5], xa[12]
    m = vehicle.m
    I1, I2, I3 = vehicle.inertia[0], vehicle.inertia[1], vehicle.inertia[2]
    cf, sf, ct, st, cp, sp = jnp.cos(phi), jnp.sin(phi), jnp.cos(th), jnp.sin(th), jnp.cos(psi), jnp.sin(psi)
    z = jnp.zeros_like(phi)
    return jnp.array(
        [
            [m * (sf * sp + cf * cp * st), m * (cf * sp * st - cp * sf), m * cf * ct, z],
            [
                I1 * m * (cf * sp - cp * sf * st) / u1,
                -I1 * m * (cf * cp + sp * sf * st) / u1,
                -I1 * m * ct * sf / u1,
                z,
            ],
            [I2 * m * cp * ct / u1, I2 * m * ct * sp / u1, -I2 * m * st / u1, z],
            [
                -I3 * m * cp * ct * sf / (u1 * cf),
                -I3 * m * ct * sp * sf / (u1 * cf),
                I3 * m * st * sf / (u1 * cf),
                I3 * ct / cf,
            ],
        ]
    )


def det_D_closed_form(xa, vehicle: Vehicle):
    """det D = u1^2 cos(phi) / (m^3 det(I) cos(theta)) (the formula printed after (3.14), erratum 10)."""
    I = jnp.asarray(vehicle.inertia)
    return xa[12] ** 2 * jnp.cos(xa[3]) / (vehicle.m**3 * jnp.prod(I) * jnp.cos(xa[4]))


# ----------------------------------------------------------------------------------------------
# the maps (x, delta) <-> chi, closed form


def chi_of_state(xa, vehicle: Vehicle):
    """chi[14] from the augmented state xa = [x(12), u1, du1] (closed form of the Lie derivatives).

    r'' = R e3 u1 / m - g e3; r''' = R (omega x e3 u1 + e3 du1) / m; psi' = third row of Gamma^{-1} omega.
    """
    phi, th, psi = xa[3], xa[4], xa[5]
    om, u1, du1 = xa[9:12], xa[12], xa[13]
    R = dynamics.rotation(phi, th, psi)
    e3 = jnp.array(E3, xa.dtype)
    acc = R[:, 2] * u1 / vehicle.m - e3 * vehicle.g
    jerk = R @ (jnp.cross(om, e3) * u1 + e3 * du1) / vehicle.m
    psid = dynamics.gamma_inv(phi, th)[2] @ om
    return jnp.concatenate([xa[0:3], xa[6:9], acc, jerk, psi[None], psid[None]])


def state_of_chi(chi, vehicle: Vehicle):
    """Inverse map: xa[14] from chi[14] (valid while r''_z + g > 0, i.e. u1 > 0, and |phi|, |theta| < pi/2)."""
    r, v, acc, jerk, psi, psid = chi[0:3], chi[3:6], chi[6:9], chi[9:12], chi[12], chi[13]
    a = acc + jnp.array(E3, chi.dtype) * vehicle.g
    na = jnp.linalg.norm(a)
    u1 = vehicle.m * na
    b3 = a / na
    cp, sp = jnp.cos(psi), jnp.sin(psi)
    bx = cp * b3[0] + sp * b3[1]  # Rz(-psi) b3 = [s(th) c(phi), -s(phi), c(th) c(phi)]
    by = -sp * b3[0] + cp * b3[1]
    phi = -jnp.arcsin(jnp.clip(by, -1.0, 1.0))
    th = jnp.arctan2(bx, b3[2])
    R = dynamics.rotation(phi, th, psi)
    jb = vehicle.m * (R.T @ jerk)  # = [om2 u1, -om1 u1, du1]
    om1, om2, du1 = -jb[1] / u1, jb[0] / u1, jb[2]
    cf, sf, ct = jnp.cos(phi), jnp.sin(phi), jnp.cos(th)
    om3 = (psid - sf / ct * om2) * ct / cf
    return jnp.concatenate([r, jnp.stack([phi, th, psi]), v, jnp.stack([om1, om2, om3]), jnp.stack([u1, du1])])


def to_error_coords(chi, r_ref, psi_ref):
    """chi with position relative to r_ref and yaw relative to psi_ref, unwrapped to (-pi, pi]."""
    dpsi = chi[12] - psi_ref
    dpsi = dpsi - 2 * jnp.pi * jnp.ceil((dpsi - jnp.pi) / (2 * jnp.pi))
    return chi.at[0:3].add(-r_ref).at[12].set(dpsi)


def from_error_coords(chi_e, r_ref, psi_ref):
    """Inverse of :func:`to_error_coords` (yaw returned as psi_ref + relative yaw)."""
    return chi_e.at[0:3].add(r_ref).at[12].add(psi_ref)


# ----------------------------------------------------------------------------------------------
# the linear model


def gain_matrix(guidance: Guidance):
    """K[4, 14] of (3.17): the last rows of A~ (Hurwitz gains identical on x, y, z)."""
    a = jnp.asarray(guidance.hurwitz_r)
    b = jnp.asarray(guidance.hurwitz_psi)
    eye = jnp.eye(3, dtype=a.dtype)
    Kr = jnp.concatenate([a[0] * eye, a[1] * eye, a[2] * eye, a[3] * eye, jnp.zeros((3, 2), a.dtype)], axis=1)
    Kp = jnp.concatenate([jnp.zeros((1, 12), b.dtype), b[None, :]], axis=1)
    return jnp.concatenate([Kr, Kp], axis=0)


def continuous_model(guidance: Guidance):
    """A~[14, 14] and B~[14, 4] of (3.18)–(3.21)."""
    K = gain_matrix(guidance)
    At = jnp.zeros((NX, NX), K.dtype)
    At = At.at[0:9, 3:12].set(jnp.eye(9, dtype=K.dtype))
    At = At.at[9:12].set(K[0:3])
    At = At.at[12, 13].set(1.0)
    At = At.at[13].set(K[3])
    Bt = jnp.zeros((NX, NU), K.dtype)
    Bt = Bt.at[9:12, 0:3].set(jnp.eye(3, dtype=K.dtype))
    Bt = Bt.at[13, 3].set(1.0)
    return At, Bt


def discretize(guidance: Guidance, dT=None):
    """Zero-order hold (3.22): A = expm(A~ dT), B = int_0^dT expm(A~ s) ds B~, by one block expm."""
    At, Bt = continuous_model(guidance)
    dT = guidance.dT if dT is None else dT
    M = jnp.zeros((NX + NU, NX + NU), At.dtype)
    M = M.at[:NX, :NX].set(At).at[:NX, NX:].set(Bt)
    E = jsl.expm(M * dT)
    return E[:NX, :NX], E[:NX, NX:]


def zeta(xa, lam, params: Params, r_ref=None, psi_ref=0.0, method="analytic"):
    """Linearizing law (3.17)/(3.20): w = [eta1, u2, u3, u4] = G (-f + K chi_e + lambda).

    Args:
        xa: augmented state [x(12), u1, du1].
        lam: virtual input lambda[4] (from the MPC, in the error coordinates of (r_ref, psi_ref)).
        params: Params (vehicle for f, D; guidance for the Hurwitz gains K).
        r_ref, psi_ref: origin of the error coordinates (m, rad); default the world origin.
        method: "analytic" (default: :func:`f_D_analytic`, tested equal to the Lie derivatives),
            "autodiff" (f, D by Lie derivatives, :func:`lie_f_D`), or "closed_form" (f analytic, G from
            the corrected (3.14)).
    """
    v = params.vehicle
    f, D = lie_f_D(xa, v) if method == "autodiff" else f_D_analytic(xa, v)
    chi = chi_of_state(xa, v)
    r_ref = jnp.zeros(3, xa.dtype) if r_ref is None else r_ref
    chi_e = to_error_coords(chi, r_ref, psi_ref)
    rhs = -f + gain_matrix(params.guidance) @ chi_e + lam
    if method == "closed_form":
        return G_closed_form(xa, v) @ rhs
    return jnp.linalg.solve(D, rhs)


def thrust_update(delta, eta1, h):
    """Zero-order hold of (3.7) over a step h (3.23, erratum 11): delta+ = [[1, h], [0, 1]] delta + [h^2/2, h] eta1."""
    return jnp.stack([delta[0] + h * delta[1] + 0.5 * h * h * eta1, delta[1] + h * eta1])


def thrust_at_boundary(acc, vehicle: Vehicle):
    """u1 = m ||r'' + g e3|| (3.15)–(3.16) for an acceleration acc[..., 3]."""
    a = acc + jnp.asarray(E3, acc.dtype) * vehicle.g
    return vehicle.m * jnp.linalg.norm(a, axis=-1)


def final_attitude(r_from, r_to, psi_prev, guidance: Guidance, g=9.81, vertical_tol=1e-9):
    """R_f of (3.12) (erratum 8) and its 3-2-1 angles for the segment r_from -> r_to.

    n_x = (r_to - r_from) / norm, n_y = [0, eps, g] x n_x / norm, n_z = n_x x n_y; R_f = [n_x, n_y, n_z]
    (columns).  eps != 0 only when n_x is vertical; then psi_f keeps its previous value psi_prev.

    Returns:
        (R_f[3, 3], phi_f, theta_f, psi_f, vertical) with vertical a bool.
    """
    d = r_to - r_from
    nx_ = d / jnp.linalg.norm(d)
    hnorm = jnp.linalg.norm(nx_[:2])
    vertical = hnorm <= vertical_tol
    eps = jnp.where(vertical, guidance.eps, 0.0)
    c = jnp.cross(jnp.stack([jnp.zeros_like(eps), eps, jnp.asarray(g, eps.dtype)]), nx_)
    ny_ = c / jnp.linalg.norm(c)
    nz_ = jnp.cross(nx_, ny_)
    Rf = jnp.stack([nx_, ny_, nz_], axis=1)
    theta_f = -jnp.arcsin(jnp.clip(Rf[2, 0], -1.0, 1.0))
    phi_f = jnp.arctan2(Rf[2, 1], Rf[2, 2])
    psi_f = jnp.where(vertical, psi_prev, jnp.arctan2(Rf[1, 0], Rf[0, 0]))
    return Rf, phi_f, theta_f, psi_f, vertical


def psi_final(r_from, r_to, psi_prev, guidance: Guidance):
    """psi_f from (3.12): the yaw that points the roll axis along r_from -> r_to (kept when vertical)."""
    return final_attitude(r_from, r_to, psi_prev, guidance)[3]
