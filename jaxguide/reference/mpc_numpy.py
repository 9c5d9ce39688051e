r"""NumPy/SciPy reference of one MPC step (3.43), independent of ``jaxguide.mpc`` and ``jaxguide.qp``.

The same quadratic program as :func:`jaxguide.mpc.mpc_step`, assembled plainly with ``scipy.sparse``
over the stacked variables ``z = [x_0 .. x_N (14 each), u_0 .. u_{N-1} (4 each), t (elastic slacks)]``
and solved by ``proxsuite.proxqp.sparse.QP`` called directly (eps_abs = 1e-10, eps_rel = 0, duality
gap checked to 1e-10, infeasibility thresholds 1e-12: proxsuite's default 1e-4, which qpsolvers cannot
change, reports feasible instances of this problem as infeasible), or by OSQP / Clarabel through
``qpsolvers``.  Only :func:`jaxguide.cost.barrier_weights` (the one shared weight function) and the
parameters are shared with the JAX path; the ZOH, the cost expansion, the tilt rows, a_hat and the
objective are re-derived here.

Problem (absolute stages s = 0 .. N, N = n_t nu_s, error coordinates: positions minus
r_ref = r_hat_{k+nu_s}, yaw minus psi_f unwrapped to (-pi, pi])::

    min  sum_{s=i}^{N-1} w_s l~(x_s, u_s)  +  sum_{o<nu_s} nu_dis^o l_f(x_{(o+1) n_t})
         + sum_{s<i} 1/2 |u_s|^2  +  sum_rows pen_k t_k
    s.t. x_0 = chi0,  x_{s+1} = x_s (s < i),  x_{s+1} = A x_s + B u_s (s >= i)       (3.22)
         g_k(x_s) - t_k <= d_k,  t_k >= 0   for the polytope, yaw and tilt/thrust rows of s = i+1..N
         and the terminal rows on x_N (r_N = 0, r''_N = a_hat; hold: also v_N = 0, r'''_N = 0)

with w_s = nu_dis^(s // n_t) / g_barrier_s, l~ of (3.38a) with r~ of (3.40), l_f of (3.38b).
"""

from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np
import scipy.linalg
import scipy.sparse as sp

from jaxguide import cost
from jaxguide.params import Params
from jaxguide.status import Status

__all__ = [
    "ReferenceSolveError",
    "a_hat_np",
    "attitude_np",
    "mpc_step_numpy",
    "pack_z",
    "qp_objective",
    "qp_violation",
    "tilt_rows_np",
    "wrap_angle",
    "zoh_np",
]

NX, NU = 14, 4
#: tolerance (m) of the start-inside-polytope check (the same meaning as jaxguide.mpc.START_TOL)
START_TOL = 1e-6


class ReferenceSolveError(AssertionError):
    """The reference QP solver did not report success."""


def wrap_angle(a):
    """a wrapped to (-pi, pi] (rad)."""
    return math.pi - np.mod(math.pi - np.asarray(a, float), 2 * math.pi)


def zoh_np(params: Params):
    """(A[14, 14], B[14, 4]) of (3.22): zero-order hold of (3.18)-(3.21) by scipy's expm.

    chi = [r, r', r'', r''', psi, psi']: three chains r^(4) = a0 r + a1 r' + a2 r'' + a3 r''' + lam_r
    and psi'' = b0 psi + b1 psi' + lam_psi (a = hurwitz_r, b = hurwitz_psi, identical on x, y, z).
    """
    g = params.guidance
    a = np.asarray(g.hurwitz_r, float)
    b = np.asarray(g.hurwitz_psi, float)
    At = np.zeros((NX, NX))
    Bt = np.zeros((NX, NU))
    for ax in range(3):
        for k in range(3):  # derivative k of axis ax is at 3 k + ax
            At[3 * k + ax, 3 * (k + 1) + ax] = 1.0
        for k in range(4):
            At[9 + ax, 3 * k + ax] = a[k]
        Bt[9 + ax, ax] = 1.0
    At[12, 13] = 1.0
    At[13, 12], At[13, 13] = b[0], b[1]
    Bt[13, 3] = 1.0
    M = np.zeros((NX + NU, NX + NU))
    M[:NX, :NX], M[:NX, NX:] = At, Bt
    E = scipy.linalg.expm(M * float(g.dT))
    return E[:NX, :NX], E[:NX, NX:]


def tilt_rows_np(params: Params):
    """Rows C[n + 2, 3] a <= d on r'' = a: inner n-gon of the tilt cone, then the total-thrust bounds.

    The regular ``tilt_sides``-gon inscribed in ||a_xy|| <= tan(beta) (a_z + g) with a vertex on +x
    (facet normals at (2 j + 1) pi / n, apothem cos(pi / n) of the radius), beta = min(phi_max,
    theta_max); then 4 T_min + Delta <= m (a_z + g) <= (4 T_max - Delta) cos(beta).
    """
    v, g = params.vehicle, params.guidance
    n = int(g.tilt_sides)
    beta = min(float(v.phi_max), float(v.theta_max))
    grav, m = float(v.g), float(v.m)
    apo = math.tan(beta) * math.cos(math.pi / n)
    rows, rhs = [], []
    for j in range(n):
        ang = (2 * j + 1) * math.pi / n
        rows.append([math.cos(ang), math.sin(ang), -apo])
        rhs.append(apo * grav)
    rows.append([0.0, 0.0, -m])
    rhs.append(m * grav - 4 * float(v.T_min) - float(g.thrust_reserve))
    rows.append([0.0, 0.0, m])
    rhs.append((4 * float(v.T_max) - float(g.thrust_reserve)) * math.cos(beta) - m * grav)
    return np.array(rows), np.array(rhs)


def _unit(x):
    n = np.linalg.norm(x)
    return x / n if n > 0 else np.zeros_like(x)


def a_hat_np(d_term, r_prev, r_term, r_next, hold, params: Params):
    """Terminal acceleration a_hat[3] of (3.46)-(3.47), scaled radially into the tilt rows (m/s^2).

    Magnitude (3.47a): 0 for d_term <= mu15, mu17 for d_term >= mu16, linear between; direction
    (3.47b): mu18 along the last segment, 1 - mu18 along the next one.  0 in hold mode.
    """
    g = params.guidance
    if hold:
        return np.zeros(3)
    mu15, mu16, mu17, mu18 = (float(x) for x in (g.mu15, g.mu16, g.mu17, g.mu18))
    d = float(d_term)
    mag = 0.0 if d <= mu15 else mu17 if d >= mu16 else mu17 * (d - mu15) / (mu16 - mu15)
    r_prev, r_term, r_next = (np.asarray(x, float) for x in (r_prev, r_term, r_next))
    a = mag * (mu18 * _unit(r_term - r_prev) + (1 - mu18) * _unit(r_next - r_term))
    C, dd = tilt_rows_np(params)
    Ca = C @ a
    scale = 1.0
    for c_k, d_k in zip(Ca, dd, strict=True):
        if c_k > 0:
            scale = min(scale, d_k / c_k)
    return a * scale


def attitude_np(acc, psi, params: Params):
    """Roll and pitch (rad) from the flat outputs: b3 = (r'' + g e3) / || . ||, R = Rz Ry Rx (3.10).

    Rz(-psi) b3 = [sin(theta) cos(phi), -sin(phi), cos(theta) cos(phi)].  acc [S, 3], psi [S].
    """
    acc = np.asarray(acc, float)
    n = acc + np.array([0.0, 0.0, float(params.vehicle.g)])
    b3 = n / np.linalg.norm(n, axis=-1, keepdims=True)
    c, s = np.cos(psi), np.sin(psi)
    bx = c * b3[..., 0] + s * b3[..., 1]
    by = -s * b3[..., 0] + c * b3[..., 1]
    return -np.arcsin(np.clip(by, -1, 1)), np.arctan2(bx, b3[..., 2])


def _stage_cost_np(r, psi_e, lam, target, anchor, r_O, r_O_valid, g):
    """(3.38a) with (3.40), evaluated directly (error coordinates)."""
    m13 = float(g.mu13) if r_O_valid else 1.0
    w = float(g.mu14) * (anchor - r_O)
    nw = np.linalg.norm(w)
    fs = 1.0 / nw if nw > 1 else 1.0
    rt = m13 * (r - target) + ((1 - m13) * fs * (r - r_O) if r_O_valid else 0.0)
    zz = np.concatenate([rt, lam])
    Rt = np.block([[np.asarray(g.R_r, float), np.asarray(g.R_rl, float)],
                   [np.asarray(g.R_rl, float).T, np.asarray(g.R_l, float)]])
    return zz @ Rt @ zz + float(g.q_psi) * psi_e**2 + np.asarray(g.q_r, float) @ rt + np.asarray(g.q_l, float) @ lam


def _solve_proxsuite(P, q, Aeq, beq, G, h, lo):
    import proxsuite

    n = P.shape[0]
    qp = proxsuite.proxqp.sparse.QP(n, Aeq.shape[0], G.shape[0])
    s = qp.settings
    s.eps_abs = 1e-10
    s.eps_rel = 0.0
    s.check_duality_gap = True
    s.eps_duality_gap_abs = 1e-10
    s.eps_duality_gap_rel = 0.0
    s.eps_primal_inf = 1e-12
    s.eps_dual_inf = 1e-12
    s.max_iter = 100000
    s.verbose = False
    qp.init(sp.csc_matrix(P), q, sp.csc_matrix(Aeq), beq, sp.csc_matrix(G), lo, h)
    qp.solve()
    info = qp.results.info
    if info.status != proxsuite.proxqp.QPSolverOutput.PROXQP_SOLVED:
        raise ReferenceSolveError(f"proxsuite did not solve the reference QP: {info.status}")
    return np.array(qp.results.x), {"iterations": int(info.iter), "pri_res": info.pri_res, "dua_res": info.dua_res,
                                    "duality_gap": info.duality_gap}


def _solve_qpsolvers(P, q, Aeq, beq, G, h, lo, solver):
    import qpsolvers

    # two-sided rows l <= G z <= h as G z <= h, -G z <= -l (only finite l)
    fin = np.isfinite(lo)
    GG = sp.vstack([G, -G[fin]]).tocsc()
    hh = np.concatenate([h, -lo[fin]])
    fh = np.isfinite(hh)
    opts = {"osqp": dict(eps_abs=1e-10, eps_rel=0.0, max_iter=400000, polish=True, verbose=False),
            "clarabel": dict(tol_gap_abs=1e-11, tol_gap_rel=1e-12, tol_feas=1e-11, verbose=False)}[solver]
    prob = qpsolvers.Problem(sp.csc_matrix(P), q, GG[fh], hh[fh], sp.csc_matrix(Aeq), beq)
    sol = qpsolvers.solve_problem(prob, solver=solver, **opts)
    if not sol.found:
        raise ReferenceSolveError(f"{solver} did not solve the reference QP")
    return np.asarray(sol.x), {"iterations": -1}


def mpc_step_numpy(chi0, i, waypoints, waypoint_mask, F, f, plane_mask, r_O, r_O_mask, d_term, psi_f, prev,
                   params: Params, solver: str = "proxsuite", escalations: int = 2) -> dict:
    """The MPC step's QP (see the module docstring) assembled in NumPy and solved by a reference solver.

    Args: as :func:`jaxguide.mpc.mpc_step` (world frame; ``prev`` needs ``roll``, ``pitch`` [N + 1]
        and ``thrust`` [N + 1, 4]); ``solver``: "proxsuite" (direct, default), "osqp" or "clarabel"
        (through qpsolvers).
    Returns:
        dict with ``lam`` [N, 4] and ``chi_pred`` [N + 1, 14] (relative stage j = s - i, clipped, world
        frame), ``x`` [N + 1, 14], ``u`` [N, 4] (absolute stages, error coordinates), ``t`` (all
        slacks), ``t_stage`` [N + 1, m] (stage-row slacks, 0 where absent), ``t_term`` [24],
        ``objective`` (direct evaluation of the cost incl. constants and the soft rows' slack
        penalties; the hard rows' elastic term is excluded, as in ``jaxguide.qp``; the hard rows'
        penalty is raised x100 up to twice while infeasible: PENALTY_SATURATED),
        ``objective_qp`` (the same number from the assembled QP),
        ``status`` (int Status bits), ``r_ref``, ``psi_ref``, ``a_hat``, ``hold``, ``weights`` [N],
        ``roll``, ``pitch`` [N + 1] (relative stages), ``violation`` (max violation of the QP's
        constraints at the returned z), ``info`` (solver statistics).
    Raises:
        ReferenceSolveError: if the solver does not report success.
        ValueError: unknown solver.
    """
    if solver not in ("proxsuite", "osqp", "clarabel"):
        raise ValueError(f"solver must be 'proxsuite', 'osqp' or 'clarabel', got {solver!r}")
    g = params.guidance
    nt, nus = int(g.n_t), int(g.nu_s)
    N = nt * nus
    i = int(i)
    chi0 = np.asarray(chi0, float)
    wmask = np.asarray(waypoint_mask, bool)
    n_valid = max(int(wmask.sum()), 1)
    wp = np.asarray(waypoints, float)[np.minimum(np.arange(nus + 2), n_valid - 1)]
    hold = n_valid <= nus + 1
    r_ref = wp[nus].copy()
    psi_ref = float(psi_f)
    x0 = chi0.copy()
    x0[0:3] -= r_ref
    x0[12] = wrap_angle(chi0[12] - psi_ref)
    wp_e = wp - r_ref
    rO_e = np.asarray(r_O, float) - r_ref
    rO_m = np.asarray(r_O_mask, bool)
    F = np.asarray(F, float)
    f = np.asarray(f, float)
    pm = np.asarray(plane_mask, bool)
    A, B = zoh_np(params)

    # --- stage weights: discount / g_barrier of prev shifted by one stage (the shared function)
    rel = np.clip(np.arange(N) - i + 1, 0, N)
    pr = [jnp.asarray(np.asarray(a)[rel]) for a in (prev.roll, prev.pitch, prev.thrust)]
    bw, clipped = cost.barrier_weights(*pr, params)
    seg = np.arange(N) // nt
    nu_dis = float(g.nu_dis)
    w = nu_dis**seg * np.asarray(bw, float)
    w[:i] = 0.0

    nXv, nUv = (N + 1) * NX, N * NU
    ix = lambda s: nXv * 0 + s * NX  # noqa: E731
    iu = lambda s: nXv + s * NU  # noqa: E731

    # --- inequality rows (before the slacks are counted)
    Ct, dt_ = tilt_rows_np(params)
    stage_rows = []  # (s, G_k [14], d_k, penalty, hard, row index within the stage)
    for s in range(i + 1, N + 1):
        k = 0
        for q_ in range(F.shape[0]):
            if pm[q_]:
                gk = np.zeros(NX)
                gk[0:3] = F[q_]
                stage_rows.append((s, gk, f[q_] - F[q_] @ r_ref, float(g.elastic_penalty), True, k))
            k += 1
        for sign in (-1.0, 1.0):
            gk = np.zeros(NX)
            gk[12] = sign
            stage_rows.append((s, gk, float(g.psi_max), float(g.elastic_penalty), True, k))
            k += 1
        if g.attitude_constraints:
            for c_k, d_k in zip(Ct, dt_, strict=True):
                gk = np.zeros(NX)
                gk[6:9] = c_k
                stage_rows.append((s, gk, d_k, float(g.elastic_penalty), True, k))
                k += 1
    m_stage = F.shape[0] + 2 + (Ct.shape[0] if g.attitude_constraints else 0)
    a_hat = a_hat_np(d_term, wp[nus - 1], wp[nus], wp[nus + 1], hold, params)
    pen_T = float(g.elastic_penalty) if g.hard_terminal else float(g.terminal_penalty)
    term_rows = []  # (G [14], d, k in 0..23)
    for blk, (col, tgt) in enumerate(((0, np.zeros(3)), (6, a_hat), (3, np.zeros(3)), (9, np.zeros(3)))):
        if blk >= 2 and not hold:
            continue
        for sign in (1.0, -1.0):
            for ax in range(3):
                gk = np.zeros(NX)
                gk[col + ax] = sign
                term_rows.append((gk, sign * tgt[ax], 6 * blk + (0 if sign > 0 else 3) + ax))
    nS, nT = len(stage_rows), len(term_rows)
    nt_all = nS + nT
    n = nXv + nUv + nt_all
    it0 = nXv + nUv

    # --- objective 1/2 z'Pz + qv'z + const
    P = sp.lil_matrix((n, n))
    qv = np.zeros(n)
    const = 0.0
    R_r, R_rl, R_l = (np.asarray(x, float) for x in (g.R_r, g.R_rl, g.R_l))
    Rt = np.block([[R_r, R_rl], [R_rl.T, R_l]])
    qlin = np.concatenate([np.asarray(g.q_r, float), np.asarray(g.q_l, float)])
    q_psi = float(g.q_psi)
    mu13, mu14 = float(g.mu13), float(g.mu14)
    idx_s = lambda s: np.r_[ix(s):ix(s) + NX, iu(s):iu(s) + NU]  # noqa: E731
    for s in range(N):
        if s < i:  # inert stage: u_s weighted by the identity
            for j in range(NU):
                P[iu(s) + j, iu(s) + j] = 1.0
            continue
        o = seg[s]
        valid = bool(rO_m[o])
        m13 = mu13 if valid else 1.0
        nw = np.linalg.norm(mu14 * (wp_e[o] - rO_e[o]))
        fs = 1.0 / nw if nw > 1 else 1.0
        a = m13 + (1 - m13) * fs
        b = m13 * wp_e[o + 1] + ((1 - m13) * fs * rO_e[o] if valid else 0.0)
        # [r~; lam] = M y - m0 with y = [x_s (14); u_s (4)]
        M = np.zeros((7, NX + NU))
        M[0:3, 0:3] = a * np.eye(3)
        M[3:7, NX:] = np.eye(4)
        m0 = np.concatenate([b, np.zeros(4)])
        Hs = 2 * w[s] * (M.T @ Rt @ M)
        Hs[12, 12] += 2 * w[s] * q_psi
        hs = w[s] * (-2 * M.T @ Rt @ m0 + M.T @ qlin)
        const += w[s] * (m0 @ Rt @ m0 - qlin @ m0)
        ids = idx_s(s)
        for a_, ia in enumerate(ids):
            qv[ia] += hs[a_]
            for b_, ib in enumerate(ids):
                if Hs[a_, b_] != 0:
                    P[ia, ib] += Hs[a_, b_]
    R_rf = np.asarray(g.R_rf, float)
    for o in range(nus):  # Mayer terms (3.38b) at the end of each segment
        s = (o + 1) * nt
        dsc = nu_dis**o
        tgt = wp_e[o + 1]
        for a_ in range(3):
            for b_ in range(3):
                P[ix(s) + a_, ix(s) + b_] += 2 * dsc * R_rf[a_, b_]
            qv[ix(s) + a_] += -2 * dsc * (R_rf @ tgt)[a_]
        P[ix(s) + 12, ix(s) + 12] += 2 * dsc * q_psi
        const += dsc * tgt @ R_rf @ tgt
    for k, row in enumerate(stage_rows):
        qv[it0 + k] = row[3]
    qv[it0 + nS:] = pen_T

    # --- equalities: x_0 = x0; x_{s+1} = x_s (s < i), = A x_s + B u_s (s >= i)
    Aeq = sp.lil_matrix(((N + 1) * NX, n))
    beq = np.zeros((N + 1) * NX)
    for j in range(NX):
        Aeq[j, ix(0) + j] = 1.0
    beq[:NX] = x0
    for s in range(N):
        r0 = (s + 1) * NX
        for j in range(NX):
            Aeq[r0 + j, ix(s + 1) + j] = 1.0
        if s < i:
            for j in range(NX):
                Aeq[r0 + j, ix(s) + j] = -1.0
        else:
            for j in range(NX):
                for c in range(NX):
                    if A[j, c] != 0:
                        Aeq[r0 + j, ix(s) + c] = -A[j, c]
                for c in range(NU):
                    if B[j, c] != 0:
                        Aeq[r0 + j, iu(s) + c] = -B[j, c]

    # --- inequalities: g'x_s - t_k <= d_k (lower -inf), and 0 <= t_k (upper +inf)
    G = sp.lil_matrix((2 * nt_all, n))
    h = np.zeros(2 * nt_all)
    lo = np.full(2 * nt_all, -np.inf)
    for k, (s, gk, dk, _pen, _hard, _kk) in enumerate(stage_rows):
        for c in np.flatnonzero(gk):
            G[k, ix(s) + c] = gk[c]
        G[k, it0 + k] = -1.0
        h[k] = dk
    for kt, (gk, dk, _kk) in enumerate(term_rows):
        k = nS + kt
        for c in np.flatnonzero(gk):
            G[k, ix(N) + c] = gk[c]
        G[k, it0 + k] = -1.0
        h[k] = dk
    for k in range(nt_all):
        G[nt_all + k, it0 + k] = 1.0
        lo[nt_all + k] = 0.0
        h[nt_all + k] = np.inf

    P = P.tocsc()
    P = 0.5 * (P + P.T)
    Aeq, G = Aeq.tocsc(), G.tocsc()
    # the hard rows' elastic penalty is raised x100 up to twice while a hard slack exceeds infeas_tol
    # (as jaxguide.qp.solve does: feasible instances whose multipliers exceed w are PENALTY_SATURATED)
    hard_t = np.zeros(nt_all, bool)
    hard_t[:nS] = True
    hard_t[nS:] = bool(g.hard_terminal)
    # (when no raise helps, the solution with the posed penalty is kept: PRIMAL_INFEASIBLE)
    qv_posed = qv.copy()
    fac = 1.0
    for esc in range(escalations + 1):
        qv = qv_posed.copy()
        qv[it0:] = np.where(hard_t, fac * qv_posed[it0:], qv_posed[it0:])
        if solver == "proxsuite":
            z, info = _solve_proxsuite(P, qv, Aeq, beq, G, h, lo)
        else:
            z, info = _solve_qpsolvers(P, qv, Aeq, beq, G, h, lo, solver)
        if esc == 0:
            z_posed, info_posed = z, info
        if np.max(z[it0:][hard_t], initial=0.0) <= float(g.infeas_tol):
            break
        if esc == escalations:  # still infeasible: the posed problem's solution
            z, info, fac, qv = z_posed, info_posed, 1.0, qv_posed
        fac *= 100.0 if esc < escalations else 1.0

    x = z[:nXv].reshape(N + 1, NX)
    u = z[nXv:it0].reshape(N, NU)
    t = z[it0:]
    Gz = G @ z
    violation = max(np.max(np.abs(Aeq @ z - beq)), np.max(Gz - h, initial=0.0), np.max(lo - Gz, initial=0.0))

    # --- the objective, evaluated directly (an independent check of the assembly and its constant)
    J = 0.0
    for s in range(i, N):
        o = seg[s]
        J += w[s] * _stage_cost_np(x[s, 0:3], x[s, 12], u[s], wp_e[o + 1], wp_e[o], rO_e[o], bool(rO_m[o]), g)
    for o in range(nus):
        s = (o + 1) * nt
        e = x[s, 0:3] - wp_e[o + 1]
        J += nu_dis**o * (e @ R_rf @ e + q_psi * x[s, 12] ** 2)
    # the posed objective: the soft rows' L1 penalty, not the hard rows' elastic term (jaxguide.qp's objective)
    J += 0.5 * np.sum(u[:i] ** 2) + np.where(hard_t, 0.0, qv[it0:]) @ t
    J_qp = 0.5 * z @ (P @ z) + qv[:it0] @ z[:it0] + np.where(hard_t, 0.0, qv[it0:]) @ t + const

    t_stage = np.zeros((N + 1, m_stage))
    hard_max, soft_max = 0.0, 0.0
    for k, (s, _gk, _dk, _pen, _hard, kk) in enumerate(stage_rows):
        t_stage[s, kk] = t[k]
        hard_max = max(hard_max, t[k])
    t_term = np.zeros(24)
    for kt, (_gk, _dk, kk) in enumerate(term_rows):
        t_term[kk] = t[nS + kt]
    if g.hard_terminal:
        hard_max = max(hard_max, np.max(t_term))
    else:
        soft_max = np.max(t_term)

    status = int(Status.SOLVED)
    if hard_max > float(g.infeas_tol):
        status |= int(Status.PRIMAL_INFEASIBLE)
    elif fac > 1.0:
        status |= int(Status.PENALTY_SATURATED)
    if soft_max > float(g.terminal_tol):
        status |= int(Status.TERMINAL_SOFTENED)
    if bool(np.asarray(clipped)):
        status |= int(Status.FACTOR_CLIPPED)
    if pm.any() and np.max(F[pm] @ chi0[0:3] - f[pm]) > START_TOL:
        status |= int(Status.START_OUTSIDE_POLYTOPE | Status.PRIMAL_INFEASIBLE)

    jrel = np.arange(N + 1)
    chi_e = x[np.clip(i + jrel, 0, N)]
    chi_pred = chi_e.copy()
    chi_pred[:, 0:3] += r_ref
    chi_pred[:, 12] += psi_ref
    lam = u[np.clip(i + jrel[:N], 0, N - 1)]
    roll, pitch = attitude_np(chi_pred[:, 6:9], chi_pred[:, 12], params)
    return {
        "lam": lam, "chi_pred": chi_pred, "x": x, "u": u, "t": t, "t_stage": t_stage, "t_term": t_term,
        "objective": float(J), "objective_qp": float(J_qp), "status": status, "r_ref": r_ref, "psi_ref": psi_ref,
        "a_hat": a_hat, "hold": hold, "weights": w, "roll": roll, "pitch": pitch, "violation": float(violation),
        "info": info, "z": z,
        "qp": {"P": P, "q": qv, "const": const, "Aeq": Aeq, "beq": beq, "G": G, "h": h, "lo": lo,
               "stage_rows": [(r[0], r[5]) for r in stage_rows], "term_rows": [r[2] for r in term_rows]},
    }


def pack_z(ref: dict, x, u, t_stage, t_term):
    """Stack another solution (absolute stages, error coordinates, slacks in jaxguide.qp's row layout:
    ``t_stage`` [N + 1, m], ``t_term`` [24]) into the reference's variable vector z."""
    qp = ref["qp"]
    ts = np.asarray(t_stage, float)
    tt = np.asarray(t_term, float)
    t = np.concatenate([[ts[s, k] for s, k in qp["stage_rows"]], [tt[k] for k in qp["term_rows"]]])
    return np.concatenate([np.asarray(x, float).ravel(), np.asarray(u, float).ravel(), t])


def qp_objective(ref: dict, z):
    """The reference QP's objective 1/2 z'Pz + q'z + const (incl. constants) at z."""
    qp = ref["qp"]
    return float(0.5 * z @ (qp["P"] @ z) + qp["q"] @ z + qp["const"])


def qp_violation(ref: dict, z):
    """Max violation of the reference QP's equalities and inequalities at z."""
    qp = ref["qp"]
    Gz = qp["G"] @ z
    return float(max(np.max(np.abs(qp["Aeq"] @ z - qp["beq"])), np.max(Gz - qp["h"], initial=0.0),
                     np.max(qp["lo"] - Gz, initial=0.0)))
