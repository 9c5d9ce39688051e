"""NumPy/SciPy reference of the Bubble Bath polytope (independent of ``jaxguide.corridors``' code).

The same algorithm as :func:`jaxguide.corridors.bubble_bath`, written plainly for one pose: the
obstacle voxels are enumerated with ``np.argwhere``, H is sorted with ``np.lexsort`` by (integer
squared offset, linear voxel index), every ellipsoid LP is solved by ``scipy.optimize.linprog``
(HiGHS), and pyramid cells use ``np.arctan2``.  Only the named constants (tolerance, trace weights,
default children) are shared with the JAX code, so that both solve the same problem.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.optimize import linprog

from jaxguide.corridors._common import CELL_TOL
from jaxguide.corridors.bubble_bath import DEFAULT_CHILDREN, TRACE_WEIGHTS
from jaxguide.pyramids import alpha_max, pyramid_axes
from jaxguide.status import Status

__all__ = ["RefResult", "bubble_bath_np", "frame_np", "cell_np"]


@dataclass
class RefResult:
    F: np.ndarray
    f: np.ndarray
    status: int
    q: np.ndarray  # parent diag in the frame
    U: np.ndarray
    q_children: np.ndarray  # [L, 3]
    centres: np.ndarray  # [L, 3] world
    H: np.ndarray  # [n, 3] world points of H (after truncation, in rank order)
    dH: np.ndarray  # [n, 3] offsets from r
    oc: np.ndarray  # bool[n]
    n_H: int


def frame_np(v):
    v = np.asarray(v, float)
    n = np.linalg.norm(v)
    e1 = v / n if n > 1e-9 else np.array([1.0, 0.0, 0.0])
    t = np.cross([0.0, 0.0, 1.0], e1)
    tn = np.linalg.norm(t)
    e2 = t / tn if tn > 1e-9 else np.array([0.0, 1.0, 0.0])
    return np.column_stack([e1, e2, np.cross(e1, e2)])


def cell_np(d, n_az, n_el):
    d = np.atleast_2d(d)
    az = np.arctan2(d[:, 1], d[:, 0])
    az = np.where(az < 0, az + 2 * np.pi, az)
    a = np.floor(az / (2 * np.pi / n_az) + CELL_TOL).astype(int) % n_az
    el = np.arctan2(d[:, 2], np.hypot(d[:, 0], d[:, 1]))
    e = np.clip(np.floor((el + np.pi / 2) / (np.pi / n_el) + CELL_TOL).astype(int), 0, n_el - 1)
    return a * n_el + e


def _lp(W, lo, hi):
    c = np.asarray(TRACE_WEIGHTS)
    if len(W) == 0:
        return np.full(3, lo)
    res = linprog(c, A_ub=-W, b_ub=-np.ones(len(W)), bounds=[(lo, hi)] * 3, method="highs")
    assert res.status == 0, res.message
    return res.x


def _in_window(off, W):
    Wf = np.asarray(W, float)
    u = np.maximum(np.abs(off) - 0.5, 0.0) / np.maximum(Wf - 0.5, 0.5)
    return np.all(np.abs(off) <= np.asarray(W), axis=1) & (np.sum(u * u, axis=1) <= 1.0 + 1e-12)


def bubble_bath_np(m, r, v, params, *, full_set=False, rule="pyramid", children=DEFAULT_CHILDREN, window=None,
                   tol=1e-9) -> RefResult:
    """Reference Bubble Bath for one pose on a VoxelMap-like ``m`` (NumPy leaves)."""
    g, veh = params.guidance, params.vehicle
    n_az, n_el, K = g.n_az, g.n_el, int(g.K_H)
    n_p = n_az * n_el
    r = np.asarray(r, float)
    v = np.asarray(v, float)
    vox = np.asarray(m.voxel, float)
    org = np.asarray(m.origin, float)
    Rr = float(veh.radius)
    rs = float(g.sensing_radius)
    mg = Rr + 0.5 * float(np.linalg.norm(vox))
    clear = mg / math.cos(alpha_max(n_az, n_el))
    O = np.asarray(m.occupied, bool) & np.asarray(m.explored, bool)
    iO = np.argwhere(O)
    u = (r - org) / vox
    ir = np.floor(u + 0.5).astype(int)
    resid = (ir - u) * vox
    resid[np.abs(resid) < 1e-9 * vox] = 0.0
    off = iO - ir
    d = off * vox + resid
    if window is not None:
        keep = _in_window(off, window)
        iO, off, d = iO[keep], off[keep], d[keep]
    d2 = np.einsum("ij,ij->i", d, d)
    if full_set:
        rho = srad = rs
    else:
        T = g.n_t * g.nu_s * float(g.dT)
        rho = max(min(float(np.linalg.norm(v)), float(g.v_cap)), float(g.v_bar)) * T
        srad = float(g.safety_radius_factor) * mg
    ahead = d @ v >= 0.0
    inH = ((d2 <= rho * rho * (1 + CELL_TOL)) & ahead) | (d2 <= srad * srad * (1 + CELL_TOL))
    iO, off, d = iO[inH], off[inH], d[inH]
    n_H = len(iO)
    shape = np.array(O.shape)
    lin = (iO[:, 0] * shape[1] + iO[:, 1]) * shape[2] + iO[:, 2]
    order = np.lexsort((lin, np.sum(off * off, axis=1)))[:K]
    iO, d = iO[order], d[order]
    Hw = org + iO * vox

    U = frame_np(v)
    hl = d @ U
    lo = 1.0 / rs**2
    dmin2 = np.min(np.sum(hl**2, 1)) if len(hl) else np.inf
    touching = dmin2 < Rr * Rr * (1 - CELL_TOL)
    hi = max(1.0 / Rr**2, 1.0 / dmin2 if np.isfinite(dmin2) else 0.0)
    q = _lp(hl**2, lo, hi)
    thr = (1 + float(g.mu12)) ** 2 * (1 + CELL_TOL)
    oc = (hl**2) @ q <= thr
    qs, cents = [], []
    for gam, eta in children:
        dl = np.array([math.cos(gam) * math.cos(eta), math.sin(gam) * math.cos(eta), math.sin(eta)])
        cl = (U.T @ dl) / np.sqrt(q) / math.sqrt(float(g.mu11))
        X = hl - cl
        dm = np.min(np.sum(X**2, 1)) if len(X) else np.inf
        hic = max(2.0 * lo, 4.0 / dm if np.isfinite(dm) else 0.0)
        qc = _lp(X**2, lo, hic)
        oc |= (X**2) @ qc <= thr
        qs.append(qc)
        cents.append(r + U @ cl)
    if full_set:
        oc[:] = True

    F = np.asarray(pyramid_axes(n_az, n_el))
    cells = cell_np(d, n_az, n_el) if len(d) else np.zeros(0, int)
    mn = np.full(n_p, np.inf)
    arg = np.full(n_p, -1)
    for k in np.flatnonzero(oc):
        qk = cells[k]
        val = F[qk] @ d[k]
        if val < mn[qk]:
            mn[qk], arg[qk] = val, k
    if rule == "chapter":
        mn2 = mn.copy()
        for qq in range(n_p):
            for s_ in range(n_p):
                if s_ != qq and arg[s_] >= 0:
                    mn2[qq] = min(mn2[qq], F[qq] @ d[arg[s_]])
        mn = mn2
    f = F @ r + np.where(np.isfinite(mn), mn - mg, rs)
    st = 0
    if n_H > K:
        st |= int(Status.H_TRUNCATED)
    if oc.any() and np.sqrt(np.min(np.sum(d[oc] ** 2, 1))) < clear:
        st |= int(Status.BELOW_CLEARANCE)
    if np.max(F @ r - f) > tol:
        st |= int(Status.START_OUTSIDE_POLYTOPE)
    if touching:
        st |= int(Status.PRIMAL_INFEASIBLE)
    return RefResult(F, f, st, q, U, np.array(qs).reshape(-1, 3), np.array(cents).reshape(-1, 3), Hw, d, oc, n_H)
