"""One step of the tactical MPC (3.43): assemble the structured QP and solve it with :mod:`jaxguide.qp`.

Decision variables are chi and lambda over the horizon (:mod:`jaxguide.cost` for its structure), in
*error coordinates*: positions relative to the terminal waypoint r_ref = r_hat_{k+nu_s} and yaw
relative to psi_ref = psi_f (unwrapped to (-pi, pi]).  Equalities: the ZOH dynamics (3.22) from the
measured chi (stages s < i are inert: A = I, B = 0).  Inequalities (all elastic, exact L1 penalty, so
the QP is always feasible and infeasibility is *reported*):

* stages s = i+1 .. N: the collision polytope F r <= f (3.24), the yaw bounds (3.35), and, when
  ``attitude_constraints``, the tilt polygon and total-thrust bounds on r'' (SPEC); hard rows;
* the terminal state (Table 3.2): r_N = r_hat_{k+nu_s} and r''_N = a_hat (3.46)–(3.47), soft by
  default (penalty ``terminal_penalty``; TERMINAL_SOFTENED above ``terminal_tol``), hard with
  ``hard_terminal``; at a path's end (hold mode) also v_N = 0 and r'''_N = 0, a_hat = 0.

Stage 0 (the measured state) is checked, not constrained: a start outside the polytope sets
START_OUTSIDE_POLYTOPE and PRIMAL_INFEASIBLE whatever the QP does.

Inputs are checked in two tiers (:func:`mpc_step`): concrete bad inputs raise :class:`MPCInputError`;
traced bad inputs set INVALID_INPUT and return a hover command (:func:`invalid_inputs`).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from jaxguide import cost, qp
from jaxguide.linearization import NU, NX, discretize, from_error_coords, state_of_chi, to_error_coords, zeta
from jaxguide.params import Params
from jaxguide.status import Status

#: tolerance (m) of the start-inside-polytope check
START_TOL = 1e-6
N_TERMINAL_ROWS = 24
#: stand-ins (s, kg) for an invalid dT or m while the QP runs on sanitized data (its answer is discarded)
_SAFE_DT = 0.05
_SAFE_M = 1.0
#: dT and m must be at least this (float32's smallest normal number): XLA flushes subnormals to zero, so a
#: subnormal "positive" value would be positive to NumPy and zero inside jit; the two tiers must agree
_TINY = float(np.finfo(np.float32).tiny)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class MPCOutput:
    """Result of :func:`mpc_step` (relative stage index j = 0 .. N: j = 0 is the measured state).

    Attributes:
        lam: [N, 4] virtual inputs (valid for j < N - i; padded with the last valid one).
        chi_pred: [N + 1, 14] predicted chi in the world frame (valid for j <= N - i).
        roll, pitch: [N + 1] predicted angles (rad); thrust: [N + 1, 4] predicted rotor thrusts (N).
        lam0: [4] the input to apply now; r_ref: [3], psi_ref: origin of lam's error coordinates.
        valid: [N + 1] bool, the predicted stages in the horizon.
        status: int32 Status bits; iterations: interior-point iterations; objective: J incl. constants
            and the soft rows' L1 penalty (the hard rows' elastic term is in ``qp.hard_penalty``).
        qp: the raw :class:`jaxguide.qp.QPSolution` (absolute stages, error coordinates).
    """

    lam: Any
    chi_pred: Any
    roll: Any
    pitch: Any
    thrust: Any
    lam0: Any
    r_ref: Any
    psi_ref: Any
    valid: Any
    status: Any
    iterations: Any
    objective: Any
    qp: Any = None


def hover_prev(params: Params, dtype=None) -> MPCOutput:
    """The ``prev`` to use before the first step: hover (phi = theta = 0, T = m g / 4)."""
    g, v = params.guidance, params.vehicle
    N = g.horizon
    dtype = dtype or jnp.result_type(float)
    z = lambda *s: jnp.zeros(s, dtype)
    return MPCOutput(
        lam=z(N, NU), chi_pred=z(N + 1, NX), roll=z(N + 1), pitch=z(N + 1),
        thrust=jnp.full((N + 1, 4), v.m * v.g / 4.0, dtype), lam0=z(NU), r_ref=z(3), psi_ref=z(),
        valid=jnp.ones(N + 1, bool), status=jnp.zeros((), jnp.int32), iterations=jnp.zeros((), jnp.int32),
        objective=z(), qp=None,
    )


def pad_window(waypoints, waypoint_mask):
    """Replace masked waypoints by the last valid one; returns (padded[nu_s+2, 3], n_valid)."""
    n_valid = jnp.maximum(jnp.sum(waypoint_mask.astype(jnp.int32)), 1)
    idx = jnp.minimum(jnp.arange(waypoints.shape[0]), n_valid - 1)
    return waypoints[idx], n_valid


def build_qp(chi0, i, waypoints, waypoint_mask, F, f, plane_mask, r_O, r_O_mask, d_term, psi_f, prev, params):
    """Assemble the LQ problem of one MPC step. Returns (LQProblem, aux dict). See :func:`mpc_step`."""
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


def mpc_step(chi0, i, waypoints, waypoint_mask, F, f, plane_mask, r_O, r_O_mask, d_term, psi_f, prev,
             params: Params, *, max_iter: int = 40, tol=None, adjoint: str = "implicit",
             products: str = "fused") -> MPCOutput:
    """One MPC step of (3.43) in world-frame inputs and outputs (error coordinates inside).

    Args:
        chi0: [14] measured chi = [r, r', r'', r''', psi, psi'] (world frame); r''_z > -g (a positive
            thrust: the map chi -> x of (3.13) is singular at free fall).
        i: int32 step within the current segment k, 0 <= i < n_t (may be traced).
        waypoints: [nu_s + 2, 3] r_hat_k .. r_hat_{k+nu_s+1} (m), consecutive valid ones distinct;
            waypoint_mask: [nu_s + 2] bool, a non-empty valid prefix (length nu_eff + 2, or nu_eff + 1 at a
            path's end: hold mode).
        F, f, plane_mask: the collision polytope F r <= f ([n_p, 3], [n_p], [n_p] bool), world frame.
        r_O: [nu_s, 3] nearest obstacle point to r_hat_l for l = k .. k+nu_s-1; r_O_mask: [nu_s] bool
            (a masked segment uses mu13 = 1).
        d_term: distance of r_hat_{k+nu_s} to O (m), for a_hat (3.47a).
        psi_f: final yaw from (3.12) on the window (rad).
        prev: the previous call's :class:`MPCOutput` (or :func:`hover_prev`).
        params: :class:`jaxguide.Params` (dT > 0 s and m > 0 kg are checked here too).
        max_iter, tol, adjoint, products: interior-point settings (see :func:`jaxguide.qp.solve`);
            tol=None is the solver's default: 1e-10 in float64 (z within ~5e-8 of the exact solution in ~15
            iterations on random MPC instances; the exactness tests pass 1e-12, ~16 iterations) and
            1e-4 in float32 (z within ~5e-3).
    Returns:
        :class:`MPCOutput`; use it where ``jaxguide.status.ok(out.status)``.

    Input checks, two tiers.  Shapes are checked at trace time (:class:`MPCInputError`).  The value
    checks of :func:`check_inputs` (NaN/inf, i in [0, n_t), the waypoint mask a non-empty prefix,
    distinct consecutive valid waypoints, r''_z > -g, dT > 0, m > 0) run in Python, each one where the
    arguments it reads are *concrete*, i.e. not a ``jax.core.Tracer``: NumPy arrays and Python numbers,
    and JAX arrays outside a trace or captured by a closure under ``jit``; a failed check raises
    :class:`MPCInputError` naming the argument and its allowed range.  The range checks also run as a
    traced predicate (:func:`invalid_inputs`) on every call: where it holds (only possible for traced
    inputs), the QP runs on sanitized data (i clipped, r''_z, dT and m replaced by valid stand-ins) and
    its answer is discarded: the output is a hover command at the measured position (lam = 0,
    r_ref = chi0[0:3], psi_ref = chi0[12], chi_pred the hover state there, roll = pitch = 0, thrust
    m g / 4 or 0 where m <= 0) with status INVALID_INPUT (plus NONFINITE_INPUT where the QP saw a
    NaN/inf elsewhere); no NaN unless chi0's own position or yaw is NaN.
    """
    g = params.guidance
    N = g.horizon
    check_inputs(chi0, i, waypoints, waypoint_mask, F, f, plane_mask, r_O, r_O_mask, d_term, psi_f, params)
    # NumPy inputs (e.g. captured by a closure under jit) meet traced indices below: make them JAX arrays
    chi0, waypoints, waypoint_mask, F, f, plane_mask, r_O, r_O_mask, d_term, psi_f = (
        jnp.asarray(a) for a in (chi0, waypoints, waypoint_mask, F, f, plane_mask, r_O, r_O_mask, d_term, psi_f))
    prev, params = jax.tree_util.tree_map(lambda a: jnp.asarray(a) if isinstance(a, np.ndarray | np.generic) else a,
                                          (prev, params))  # Python numbers stay (weakly typed)
    i = jnp.asarray(i, jnp.int32)
    dt = chi0.dtype
    bad = invalid_inputs(chi0, i, waypoints, waypoint_mask, params)
    invalid = jnp.any(jnp.stack(list(bad.values())))
    # sanitized data: every branch below stays finite (also its gradient: no NaN * 0 through jnp.where)
    v0 = params.vehicle
    params = params.replace(dT=jnp.where(bad["dT"], _SAFE_DT, g.dT), m=jnp.where(bad["m"], _SAFE_M, v0.m))
    g = params.guidance
    i = jnp.clip(i, 0, g.n_t - 1)
    chi0_s = chi0.at[8].set(jnp.where(bad["chi0"], jnp.zeros((), dt), chi0[8]))
    prob, aux = build_qp(chi0_s, i, waypoints, waypoint_mask, F, f, plane_mask, r_O, r_O_mask, d_term, psi_f,
                         prev, params)
    sol = qp.solve(prob, max_iter=max_iter, tol=tol, adjoint=adjoint, infeas_tol=g.infeas_tol,
                   soft_tol=g.terminal_tol, products=products)
    r_ref, psi_ref = aux["r_ref"], aux["psi_ref"]
    j = jnp.arange(N + 1)
    xi = jnp.clip(i + j, 0, N)
    ui = jnp.clip(i + j[:N], 0, N - 1)
    lam = sol.u[ui]
    chi_pred = jax.vmap(lambda c: from_error_coords(c, r_ref, psi_ref))(sol.x[xi])
    lam_ext = jnp.concatenate([lam, lam[-1:]])
    roll, pitch, thrust = predictions(chi_pred, lam_ext, r_ref, psi_ref, params)
    valid = j <= N - i
    v = params.vehicle
    limit = valid & ((jnp.abs(roll) > v.phi_max) | (jnp.abs(pitch) > v.theta_max)
                     | jnp.any(thrust < v.T_min, axis=1) | jnp.any(thrust > v.T_max, axis=1))
    status = sol.status
    status = status | jnp.where(jnp.any(limit), jnp.int32(Status.LIMIT_PREDICTED), 0)
    status = status | jnp.where(aux["clipped"], jnp.int32(Status.FACTOR_CLIPPED), 0)
    outside = jnp.max(jnp.where(plane_mask, F @ chi0[0:3] - f, -jnp.inf)) > START_TOL
    status = status | jnp.where(outside, jnp.int32(Status.START_OUTSIDE_POLYTOPE | Status.PRIMAL_INFEASIBLE), 0)
    # invalid input: the hover command at the measured position, and no claim of a solution
    status_bad = jnp.int32(Status.INVALID_INPUT) | (sol.status & jnp.int32(Status.NONFINITE_INPUT))
    hover_chi = jnp.zeros((N + 1, NX), dt).at[:, 0:3].set(chi0[0:3]).at[:, 12].set(chi0[12])
    T_hover = jnp.where(bad["m"], 0.0, v0.m * v0.g / 4.0).astype(thrust.dtype)
    pick = lambda hover, x: jnp.where(invalid, hover, x)
    lam = pick(jnp.zeros_like(lam), lam)
    return MPCOutput(
        lam=lam, chi_pred=pick(hover_chi, chi_pred), roll=pick(jnp.zeros_like(roll), roll),
        pitch=pick(jnp.zeros_like(pitch), pitch), thrust=pick(jnp.full_like(thrust, T_hover), thrust), lam0=lam[0],
        r_ref=pick(chi0[0:3], r_ref), psi_ref=pick(chi0[12], psi_ref), valid=valid,
        status=pick(status_bad, status).astype(jnp.int32), iterations=sol.iterations,
        objective=pick(jnp.zeros((), dt), sol.objective + aux["J_const"]), qp=sol,
    )


class MPCInputError(ValueError):
    """Bad input to :func:`mpc_step` (shape, NaN, out-of-range value); the message names the argument."""


def invalid_inputs(chi0, i, waypoints, waypoint_mask, params: Params) -> dict:
    """The range checks of :func:`check_inputs` as traced predicates (jit- and vmap-safe).

    Returns:
        dict of bool scalars, True where the input is invalid: "i" (outside [0, n_t)), "waypoint_mask"
        (empty or not a prefix), "waypoints" (two consecutive valid waypoints exactly equal), "chi0"
        (r''_z <= -g), "dT" and "m" (not > 0, or subnormal: below :data:`_TINY`, NaN included).  NaN/inf
        in chi0 and the waypoints are left to NONFINITE_INPUT.
    """
    g, v = params.guidance, params.vehicle
    mask = jnp.asarray(waypoint_mask).astype(bool)
    n = mask.shape[0]
    nv = jnp.sum(mask.astype(jnp.int32))
    prefix = jnp.all(mask == (jnp.arange(n) < nv))
    wp = jnp.asarray(waypoints)
    same = jnp.all(wp[1:] == wp[:-1], axis=1) & (jnp.arange(1, n) < nv)  # pairs inside the valid prefix
    return {
        "i": (i < 0) | (i >= g.n_t),
        "waypoint_mask": (nv < 1) | ~prefix,
        "waypoints": jnp.any(same),
        "chi0": chi0[8] <= -v.g,
        "dT": ~(jnp.asarray(g.dT) >= _TINY),
        "m": ~(jnp.asarray(v.m) >= _TINY),
    }


def _concrete(*xs) -> bool:
    """True where no leaf of xs is a tracer (so its value can be read in Python)."""
    return not any(isinstance(leaf, jax.core.Tracer) for x in xs for leaf in jax.tree_util.tree_leaves(x))


def check_inputs(chi0, i, waypoints, waypoint_mask, F, f, plane_mask, r_O, r_O_mask, d_term, psi_f, params):
    """Raise :class:`MPCInputError` for bad inputs of :func:`mpc_step`.

    Shapes are always checked (they are static); every value check runs where the arguments it reads are
    concrete (not a ``jax.core.Tracer``) and is skipped for traced ones (:func:`invalid_inputs` covers
    those inside jit).
    """
    g = params.guidance
    nu = g.nu_s

    def shape(name, x, s):
        if np.shape(x) != s:
            raise MPCInputError(f"{name} must have shape {s}, got {np.shape(x)}")

    shape("chi0", chi0, (NX,))
    shape("waypoints", waypoints, (nu + 2, 3))
    shape("waypoint_mask", waypoint_mask, (nu + 2,))
    shape("r_O", r_O, (nu, 3))
    shape("r_O_mask", r_O_mask, (nu,))
    if np.ndim(F) != 2 or np.shape(F)[1] != 3 or np.shape(F)[0] > 64:
        raise MPCInputError(f"F must have shape [n_p <= 64, 3], got {np.shape(F)}")
    shape("f", f, (np.shape(F)[0],))
    shape("plane_mask", plane_mask, (np.shape(F)[0],))
    for name, x in (("chi0", chi0), ("waypoints", waypoints), ("F", F), ("f", f), ("d_term", d_term),
                    ("psi_f", psi_f)):
        if _concrete(x) and not np.all(np.isfinite(np.asarray(x))):
            raise MPCInputError(f"{name} contains NaN or inf")
    if _concrete(r_O, r_O_mask) and not np.all(np.isfinite(np.asarray(r_O)[np.asarray(r_O_mask, bool)])):
        raise MPCInputError("r_O contains NaN or inf on a valid segment")
    if _concrete(i) and not 0 <= int(i) < g.n_t:
        raise MPCInputError(f"i = {int(i)} must lie in [0, n_t) = [0, {g.n_t})")
    if _concrete(waypoint_mask):
        mask = np.asarray(waypoint_mask, bool)
        nv = int(mask.sum())
        if nv < 1 or not mask[:nv].all():
            raise MPCInputError(f"waypoint_mask must be a non-empty valid prefix (True^n False^m, n >= 1), got "
                                f"{mask.astype(int).tolist()}")
        if _concrete(waypoints):
            wp = np.asarray(waypoints)[:nv]
            same = np.flatnonzero(np.all(wp[1:] == wp[:-1], axis=1))
            if len(same):
                raise MPCInputError(f"waypoints {same[0]} and {same[0] + 1} are equal: consecutive valid waypoints "
                                    "must differ (Sect. 3.4.3)")
    v = params.vehicle
    if _concrete(chi0, v.g) and not np.asarray(chi0)[8] > -float(v.g):
        raise MPCInputError(f"chi0[8] = r''_z = {float(np.asarray(chi0)[8])} m/s^2 must be > -g = {-float(v.g)} "
                            "(a positive thrust)")
    if _concrete(g.dT) and not np.all(np.asarray(g.dT) >= _TINY):
        raise MPCInputError(f"params.guidance.dT = {g.dT} s must be > 0 (a normal float, >= {_TINY:.3g})")
    if _concrete(v.m) and not np.all(np.asarray(v.m) >= _TINY):
        raise MPCInputError(f"params.vehicle.m = {v.m} kg must be > 0 (a normal float, >= {_TINY:.3g})")


__all__ = ["MPCOutput", "MPCInputError", "build_qp", "check_inputs", "hover_prev", "invalid_inputs", "mpc_step",
           "pad_window", "predictions"]
