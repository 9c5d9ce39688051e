"""Assembly of one MPC step's structured QP (3.43) and its predicted attitude and thrust.

See :mod:`jaxguide.mpc` for the problem's structure (error coordinates, rows, terminal conditions).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from jaxguide import cost, qp
from jaxguide.linearization import NU, NX, discretize, state_of_chi, to_error_coords, zeta
from jaxguide.params import Params

N_TERMINAL_ROWS = 24


def pad_window(waypoints, waypoint_mask):
    """Replace masked waypoints by the last valid one; returns (padded[nu_s+2, 3], n_valid)."""
    n_valid = jnp.maximum(jnp.sum(waypoint_mask.astype(jnp.int32)), 1)
    idx = jnp.minimum(jnp.arange(waypoints.shape[0]), n_valid - 1)
    return waypoints[idx], n_valid


def build_qp(chi0, ref, polytope, prev, params):
    """Assemble the LQ problem of one MPC step (3.43).

    Args:
        chi0: [14] measured chi (world frame); ref: :class:`jaxguide.mpc.MPCReference`; polytope: an
            object with ``F`` [n_p, 3], ``f`` [n_p], ``plane_mask`` [n_p] (world frame); prev: the
            previous step's relative predictions (``roll``, ``pitch`` [N + 1], ``thrust`` [N + 1, 4]),
            e.g. an :class:`jaxguide.mpc.MPCState`; params: :class:`jaxguide.Params`.
    Returns:
        (LQProblem, aux dict with r_ref, psi_ref, J_const, clipped, a_hat, hold, weights).
    """
    i, waypoints, waypoint_mask = ref.i, ref.waypoints, ref.waypoint_mask
    r_O, r_O_mask, d_term, psi_f = ref.r_O, ref.r_O_mask, ref.d_term, ref.psi_f
    F, f, plane_mask = polytope.F, polytope.f, polytope.plane_mask
    dt = chi0.dtype
    # the parameters in the state's precision (float32 runs would otherwise scatter float64 into float32)
    params = jax.tree_util.tree_map(
        lambda a: jnp.asarray(a, dt) if jnp.issubdtype(jnp.result_type(a), jnp.floating) else a, params
    )
    g = params.guidance
    N, nu_s = g.horizon, g.nu_s
    wp, n_valid = pad_window(waypoints, waypoint_mask)
    hold = n_valid <= nu_s + 1  # the path's last waypoint is in the window: hold there
    r_ref = wp[nu_s]
    psi_ref = psi_f
    x0 = to_error_coords(chi0, r_ref, psi_ref)
    wp_e = wp - r_ref
    rO_e = r_O - r_ref
    H = cost.horizon(i, params)
    o = H["seg"]
    active = H["active"]

    # --- stage costs (3.38a)+(3.40), weighted by discount and 1 / g_barrier
    quad = jax.vmap(lambda t, a, ro, rv: cost.stage_quadratic(t, a, ro, rv, params))(
        wp_e[o + 1], wp_e[o], rO_e[o], jnp.asarray(r_O_mask)[o]
    )
    H_rr, H_rl, H_ll, H_pp, h_r, h_l, const = quad
    # prev is the previous call's output (relative index); shift by one stage and pad with its last
    rel = jnp.clip(jnp.arange(N) - i + 1, 0, N)
    bw, clipped = cost.barrier_weights(prev.roll[rel], prev.pitch[rel], prev.thrust[rel], params)
    w = jnp.where(active, H["discount"] * bw, 0.0).astype(dt)

    Q = jnp.zeros((N + 1, NX, NX), dt)
    Q = Q.at[:N, 0:3, 0:3].set(w[:, None, None] * H_rr)
    Q = Q.at[:N, 12, 12].set(w * H_pp)
    S = jnp.zeros((N, NX, NU), dt).at[:, 0:3, :].set(w[:, None, None] * H_rl)
    eye4 = jnp.eye(NU, dtype=dt)
    R = jnp.where(active[:, None, None], w[:, None, None] * H_ll, eye4)
    q = jnp.zeros((N + 1, NX), dt).at[:N, 0:3].set(w[:, None] * h_r)
    r = w[:, None] * h_l
    J_const = jnp.sum(w * const)

    # --- Mayer terms (3.38b) at the end of each segment, toward its end waypoint and psi_f
    se = H["seg_end"]
    oe = H["end_seg"]
    disc_e = jnp.where(se, jnp.asarray(g.nu_dis, dt) ** oe, 0.0)
    tgt_e = wp_e[oe + 1]
    R_rf = jnp.asarray(g.R_rf, dt)
    Q = Q.at[:, 0:3, 0:3].add(2.0 * disc_e[:, None, None] * R_rf)
    Q = Q.at[:, 12, 12].add(2.0 * disc_e * g.q_psi)
    q = q.at[:, 0:3].add(-2.0 * disc_e[:, None] * (tgt_e @ R_rf.T))
    J_const = J_const + jnp.sum(disc_e * jnp.einsum("si,ij,sj->s", tgt_e, R_rf, tgt_e))

    # --- dynamics (3.22); inert before the measured stage
    A, B = discretize(g)
    A, B = A.astype(dt), B.astype(dt)
    As = jnp.where(active[:, None, None], A, jnp.eye(NX, dtype=dt))
    Bs = jnp.where(active[:, None, None], B, 0.0)

    # --- stage inequality rows on x_s, s = 0..N (constrained for s > i)
    n_p = F.shape[0]
    F_e = F.astype(dt)
    f_e = f - F @ r_ref
    C_poly = jnp.zeros((n_p, NX), dt).at[:, 0:3].set(F_e)
    C_yaw = jnp.zeros((2, NX), dt).at[0, 12].set(-1.0).at[1, 12].set(1.0)
    d_yaw = jnp.full((2,), g.psi_max, dt)
    rows_C = [C_poly, C_yaw]
    rows_d = [f_e, d_yaw]
    rows_m = [plane_mask, jnp.ones(2, bool)]
    if g.attitude_constraints:
        Ct, dtilt = cost.tilt_rows(params)
        rows_C.append(jnp.zeros((Ct.shape[0], NX), dt).at[:, 6:9].set(jnp.asarray(Ct, dt)))
        rows_d.append(dtilt.astype(dt))
        rows_m.append(jnp.ones(Ct.shape[0], bool))
    C1, d1, m1 = jnp.concatenate(rows_C), jnp.concatenate(rows_d), jnp.concatenate(rows_m)
    m = C1.shape[0]
    stage_on = jnp.arange(N + 1) > i
    C = C1  # the same rows at every stage ([m, nx]: see jaxguide.qp.LQProblem)
    d = jnp.broadcast_to(d1, (N + 1, m))
    row_mask = stage_on[:, None] & m1[None, :]
    wrow = jnp.full((N + 1, m), g.elastic_penalty, dt)
    hard = jnp.ones((N + 1, m), bool)

    # --- terminal rows: r_N = 0 (the terminal waypoint), r''_N = a_hat; hold: v_N = 0, r'''_N = 0
    a_hat = cost.terminal_accel(d_term, wp[nu_s - 1], wp[nu_s], wp[nu_s + 1], ~hold, params)
    eye3 = jnp.eye(3, dtype=dt)
    blocks, targets = [], []
    for col, tgt in ((0, jnp.zeros(3, dt)), (6, a_hat.astype(dt)), (3, jnp.zeros(3, dt)), (9, jnp.zeros(3, dt))):
        E = jnp.zeros((3, NX), dt).at[:, col:col + 3].set(eye3)
        blocks += [E, -E]
        targets += [tgt, -tgt]
    CT = jnp.concatenate(blocks)
    dTv = jnp.concatenate(targets)
    maskT = jnp.concatenate([jnp.ones(12, bool), jnp.broadcast_to(hold, (12,))])
    pen = g.elastic_penalty if g.hard_terminal else g.terminal_penalty
    wT = jnp.full((N_TERMINAL_ROWS,), pen, dt)
    hardT = jnp.full((N_TERMINAL_ROWS,), bool(g.hard_terminal))

    prob = qp.LQProblem(
        A=As, B=Bs, c=jnp.zeros((N, NX), dt), Q=Q, S=S, R=R, q=q, r=r, x0=x0,
        C=C, d=d, w=wrow, row_mask=row_mask, CT=CT, dT=dTv, wT=wT, maskT=maskT, hard=hard, hardT=hardT,
    )
    aux = {"r_ref": r_ref, "psi_ref": psi_ref, "J_const": J_const, "clipped": clipped, "a_hat": a_hat,
           "hold": hold, "weights": w}
    return prob, aux


def predictions(chi_pred, lam, r_ref, psi_ref, params: Params):
    """Predicted roll, pitch and rotor thrusts along a prediction (world chi[S, 14], lam[S, 4]).

    The attitude comes from the flat-output map chi -> x (state_of_chi); the moments from the
    linearizing law zeta with that stage's lambda (in the same error coordinates), then the mixer.
    """
    from jaxguide.dynamics import mixer

    v = params.vehicle

    def one(c, l):
        xa = state_of_chi(c, v)
        wz = zeta(xa, l, params, r_ref, psi_ref)
        u = jnp.concatenate([xa[12:13], wz[1:4]])
        return xa[3], xa[4], mixer(v) @ u

    return jax.vmap(one)(chi_pred, lam)


__all__ = ["N_TERMINAL_ROWS", "build_qp", "pad_window", "predictions"]
