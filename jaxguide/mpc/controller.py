"""The MPC as a controller object: static solver settings, an explicit state with the warm start.

``MPC(max_iter=..., adjoint=...)`` holds static settings only (hashable: jit it, close over it, use
it as a static argument); everything that varies from step to step or from member to member of a
sweep is an argument: the :class:`MPCState` (previous predictions and the warm start), the measured
chi, the :class:`MPCReference`, the polytope and the parameters (penalties, infeasibility and
terminal tolerances are traced :class:`jaxguide.Params` leaves, so sweeps over them do not
recompile).
"""

from __future__ import annotations

import dataclasses
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxguide import qp
from jaxguide.linearization import NU, NX, from_error_coords
from jaxguide.mpc.checks import MPCInputError, check_inputs, invalid_inputs
from jaxguide.mpc.problem import N_TERMINAL_ROWS, build_qp, predictions
from jaxguide.params import Params
from jaxguide.status import Status, ok

#: tolerance (m) of the start-inside-polytope check
START_TOL = 1e-6
#: stand-ins (s, kg) for an invalid dT or m while the QP runs on sanitized data (its answer is discarded)
_SAFE_DT = 0.05
_SAFE_M = 1.0
#: interior-point iterations per MPC step unless told otherwise (qp.solve's default)
DEFAULT_MAX_ITER = 50


def _dataclass(cls):
    return jax.tree_util.register_dataclass(dataclasses.dataclass(frozen=True)(cls))


@_dataclass
class MPCReference:
    """What the MPC tracks at one step (world frame; nu_s = ``params.guidance.nu_s``).

    Attributes:
        i: int32 step within the current segment k, 0 <= i < n_t.
        waypoints: [nu_s + 2, 3] r_hat_k .. r_hat_{k+nu_s+1} (m), consecutive valid ones distinct.
        waypoint_mask: [nu_s + 2] bool, a non-empty valid prefix (nu_eff + 2 long, or nu_eff + 1 at a
            path's end: hold mode).
        r_O: [nu_s, 3] nearest obstacle point to r_hat_l, l = k .. k + nu_s - 1 (m).
        r_O_mask: [nu_s] bool (a masked segment uses mu13 = 1).
        d_term: distance of r_hat_{k+nu_s} to O (m), for a_hat (3.47a).
        psi_f: final yaw (3.12) on the window (rad).
    """

    i: Any
    waypoints: Any
    waypoint_mask: Any
    r_O: Any
    r_O_mask: Any
    d_term: Any
    psi_f: Any


class WarmStart(NamedTuple):
    """A QP iterate (``jaxguide.qp.QPSolution``'s primal and dual parts) in its step's error coordinates."""

    x: Any  #: [N + 1, 14]
    u: Any  #: [N, 4]
    t: Any  #: [N + 1, m] stage-row slacks
    tT: Any  #: [24] terminal slacks
    y: Any  #: [N + 1, 14] dynamics multipliers
    z: Any  #: [N + 1, m] stage-row multipliers
    zT: Any  #: [24]


@_dataclass
class MPCState:
    """The MPC's state between steps; its tree structure never changes (jit, scan, vmap).

    Attributes:
        roll, pitch: [N + 1] the previous step's predicted angles (rad), relative stages (j = 0: its
            measured state); thrust: [N + 1, 4] its predicted rotor thrusts (N).  They set the barrier
            weights (3.41) of the next step (hover before the first step).
        warm: :class:`WarmStart`, the previous step's QP iterate (absolute stages, its error coordinates).
        has_warm: bool, ``warm`` holds an ``ok`` solution (False before the first step and after a
            failed step: the next solve starts cold).
        i: int32, the previous step's i (-1 before the first step).
        r_ref: [3], psi_ref: the origin of ``warm``'s error coordinates.
    """

    roll: Any
    pitch: Any
    thrust: Any
    warm: Any
    has_warm: Any
    i: Any
    r_ref: Any
    psi_ref: Any


@_dataclass
class MPCOutput:
    """Result of :meth:`MPC.step` (relative stage index j = 0 .. N: j = 0 is the measured state).

    Attributes:
        lam: [N, 4] virtual inputs (valid for j < N - i; padded with the last valid one).
        chi_pred: [N + 1, 14] predicted chi in the world frame (valid for j <= N - i).
        roll, pitch: [N + 1] predicted angles (rad); thrust: [N + 1, 4] predicted rotor thrusts (N).
        lam0: [4] the input to apply now; r_ref: [3], psi_ref: origin of lam's error coordinates.
        valid: [N + 1] bool, the predicted stages in the horizon.
        status: int32 Status bits (test with ``jaxguide.ok``); iterations: interior-point iterations;
            objective: J incl. constants and the soft rows' L1 penalty (the hard rows' elastic term is
            in ``qp.hard_penalty``).
        warm_started: bool, the solve started from the previous step's solution.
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
    warm_started: Any
    qp: Any


def n_rows(params: Params, n_planes: int) -> int:
    """Inequality rows per stage of the MPC's QP: the polytope, two yaw rows and the tilt rows."""
    g = params.guidance
    return int(n_planes) + 2 + (int(g.tilt_sides) + 2 if g.attitude_constraints else 0)


def shift_warm(state: MPCState, i, r_ref, psi_ref) -> WarmStart:
    """The previous iterate re-expressed for the step at ``i`` with origin (r_ref, psi_ref).

    One MPC step has passed: the previous problem's stage ``i_prev + 1`` is the new measured stage ``i``,
    so new stage j takes old stage ``j + i_prev + 1 - i`` (0 while i advances within a segment, n_t when
    the window advances, 1 in hold), padded at the end with the last stage; positions and yaw move to the
    new error coordinates (velocities and higher derivatives are unchanged).  qp.solve pushes the result
    back into the interior (``warm_floor``).
    """
    w = state.warm
    N = w.u.shape[0]
    sh = jnp.clip(state.i + 1 - i, 0, N)
    jx = jnp.clip(jnp.arange(N + 1) + sh, 0, N)
    ju = jnp.clip(jnp.arange(N) + sh, 0, N - 1)
    x = w.x[jx]
    x = x.at[:, 0:3].add(state.r_ref - r_ref).at[:, 12].add(state.psi_ref - psi_ref)
    return WarmStart(x=x, u=w.u[ju], t=w.t[jx], tT=w.tT, y=w.y[jx], z=w.z[jx], zT=w.zT)


@dataclasses.dataclass(frozen=True)
class MPC:
    """The tactical MPC (3.43) as an ``init`` / ``step`` pair, in the manner of optimistix solvers.

    Static settings only (hashable; equal settings compare equal, so jitted callers do not recompile):

    Attributes:
        max_iter: interior-point iterations per step (>= 1; default :data:`DEFAULT_MAX_ITER`).
        tol: convergence tolerance; None = the solver's default per dtype (1e-10 float64, 1e-4 float32;
            see :func:`jaxguide.qp.solve`).
        adjoint: "implicit" (KKT implicit differentiation) or "unrolled".
        products: "fused", "dot", "auto" or "last" (how the Riccati recursion multiplies, one instance and
            under ``vmap``; see :func:`jaxguide.qp.solve`).
        batch_compact: under ``vmap`` (a batch of closed loops or a sweep), gather the unconverged members
            into smaller static buckets so a few slow members do not set the batch's cost (see
            :func:`jaxguide.qp.solve`); no effect on one instance.
        batch_chunk: None, or under ``vmap`` iterate over consecutive chunks of this many members.
        warm_start: start each solve from the previous ``ok`` step's solution, shifted (:func:`shift_warm`).
        warm_floor: how far a warm start is pushed into the interior (see :func:`jaxguide.qp.solve`).

    Example::

        mpc = jg.MPC()
        state = mpc.init(params)
        out, state = mpc.step(state, chi0, reference, polytope, params)   # jg.ok(out.status)
    """

    max_iter: int = DEFAULT_MAX_ITER
    tol: float | None = None
    adjoint: str = "implicit"
    products: str = "fused"
    batch_compact: bool = False
    batch_chunk: int | None = None
    warm_start: bool = True
    warm_floor: float = 1e-2

    def __post_init__(self):
        if not (isinstance(self.max_iter, int | np.integer) and self.max_iter >= 1):
            raise ValueError(f"MPC max_iter = {self.max_iter!r} must be an integer >= 1")
        if self.tol is not None and not (float(self.tol) > 0):
            raise ValueError(f"MPC tol = {self.tol!r} must be > 0 (or None: the default per dtype)")
        if self.adjoint not in ("implicit", "unrolled"):
            raise ValueError(f"MPC adjoint must be 'implicit' or 'unrolled', got {self.adjoint!r}")
        if self.products not in ("fused", "dot", "auto", "last"):
            raise ValueError(f"MPC products must be 'fused', 'dot', 'auto' or 'last', got {self.products!r}")
        if not isinstance(self.batch_compact, bool):
            raise ValueError(f"MPC batch_compact must be a bool, got {self.batch_compact!r}")
        if self.batch_chunk is not None and not (isinstance(self.batch_chunk, int | np.integer)
                                                 and not isinstance(self.batch_chunk, bool) and self.batch_chunk >= 1):
            raise ValueError(f"MPC batch_chunk = {self.batch_chunk!r} must be None or an integer >= 1")
        if not isinstance(self.warm_start, bool):
            raise ValueError(f"MPC warm_start must be a bool, got {self.warm_start!r}")
        if not 0.0 < float(self.warm_floor) < 0.5:
            raise ValueError(f"MPC warm_floor = {self.warm_floor!r} must lie in (0, 0.5)")

    # ------------------------------------------------------------------------------------------
    def init(self, params: Params, *, n_planes: int | None = None, dtype=None) -> MPCState:
        """The state before the first step: hover predictions (phi = theta = 0, T = m g / 4), no warm start.

        Args:
            params: :class:`jaxguide.Params` (horizon N and the row counts).
            n_planes: planes of the polytopes the steps will get (default n_az n_el, Bubble Bath's).
            dtype: float dtype (default: JAX's default float).
        """
        g, v = params.guidance, params.vehicle
        N = g.horizon
        n_p = g.n_az * g.n_el if n_planes is None else int(n_planes)
        m = n_rows(params, n_p)
        dtype = dtype or jnp.result_type(float)
        z = lambda *s: jnp.zeros(s, dtype)
        warm = WarmStart(x=z(N + 1, NX), u=z(N, NU), t=z(N + 1, m), tT=z(N_TERMINAL_ROWS), y=z(N + 1, NX),
                         z=z(N + 1, m), zT=z(N_TERMINAL_ROWS))
        return MPCState(roll=z(N + 1), pitch=z(N + 1), thrust=jnp.full((N + 1, 4), v.m * v.g / 4.0, dtype),
                        warm=warm, has_warm=jnp.asarray(False), i=jnp.int32(-1), r_ref=z(3), psi_ref=z())

    # ------------------------------------------------------------------------------------------
    def step(self, state: MPCState, chi0, reference: MPCReference, polytope, params: Params):
        """One MPC step of (3.43) in world-frame inputs and outputs (error coordinates inside).

        Args:
            state: :class:`MPCState` from :meth:`init` or the previous step.
            chi0: [14] measured chi = [r, r', r'', r''', psi, psi'] (world frame); r''_z > -g (a positive
                thrust: the map chi -> x of (3.13) is singular at free fall).
            reference: :class:`MPCReference`.
            polytope: the collision polytope F r <= f (a ``jaxguide.corridors.Polytope`` or any object with
                ``F`` [n_p, 3], ``f`` [n_p], ``plane_mask`` [n_p] bool), world frame, n_p as in :meth:`init`.
            params: :class:`jaxguide.Params` (dT > 0 s and m > 0 kg are checked here too).
        Returns:
            (:class:`MPCOutput`, the next :class:`MPCState`); use the output where ``jaxguide.ok(out.status)``.

        Input checks, two tiers.  Shapes are checked at trace time (:class:`MPCInputError`).  The value
        checks of :func:`jaxguide.mpc.check_inputs` (NaN/inf, i in [0, n_t), the waypoint mask a non-empty
        prefix, distinct consecutive valid waypoints, r''_z > -g, dT > 0, m > 0) run in Python where the
        arguments they read are concrete (NumPy arrays, Python numbers, JAX arrays outside a trace or
        captured by a closure under ``jit``) and raise :class:`MPCInputError` naming the argument and its
        allowed range.  The range checks also run traced (:func:`jaxguide.mpc.invalid_inputs`): where one
        fails (only possible for traced inputs), the QP runs on sanitized data and its answer is
        discarded: the output is a hover command at the measured position (lam = 0, r_ref = chi0[0:3],
        psi_ref = chi0[12], roll = pitch = 0, thrust m g / 4 or 0 where m <= 0) with status INVALID_INPUT
        (plus NONFINITE_INPUT where the QP saw a NaN/inf elsewhere); no NaN unless chi0's own position or
        yaw is NaN.
        """
        g = params.guidance
        N = g.horizon
        check_inputs(chi0, reference, polytope, params)
        m_state = state.warm.t.shape[-1]
        m_prob = n_rows(params, np.shape(polytope.F)[0])
        if m_state != m_prob:
            raise MPCInputError(f"the polytope has {np.shape(polytope.F)[0]} planes but the state was made for "
                                f"{m_state - (m_prob - np.shape(polytope.F)[0])}: pass n_planes= to MPC.init")
        asj = lambda a: jnp.asarray(a) if isinstance(a, np.ndarray | np.generic) else a
        # NumPy inputs (e.g. captured by a closure under jit) meet traced indices below: make them JAX arrays
        chi0 = jnp.asarray(chi0)
        reference = jax.tree_util.tree_map(jnp.asarray, reference)
        poly = _Planes(jnp.asarray(polytope.F), jnp.asarray(polytope.f), jnp.asarray(polytope.plane_mask))
        state, params = jax.tree_util.tree_map(asj, (state, params))  # Python numbers stay (weakly typed)
        reference = dataclasses.replace(reference, i=jnp.asarray(reference.i, jnp.int32))
        dt = chi0.dtype
        bad = invalid_inputs(chi0, reference, params)
        invalid = jnp.any(jnp.stack(list(bad.values())))
        # sanitized data: every branch below stays finite (also its gradient: no NaN * 0 through jnp.where)
        v0 = params.vehicle
        params = params.replace(dT=jnp.where(bad["dT"], _SAFE_DT, g.dT), m=jnp.where(bad["m"], _SAFE_M, v0.m))
        g = params.guidance
        i = jnp.clip(reference.i, 0, g.n_t - 1)
        ref_s = dataclasses.replace(reference, i=i)
        chi0_s = chi0.at[8].set(jnp.where(bad["chi0"], jnp.zeros((), dt), chi0[8]))
        prob, aux = build_qp(chi0_s, ref_s, poly, state, params)
        r_ref, psi_ref = aux["r_ref"], aux["psi_ref"]
        use_warm = jnp.asarray(state.has_warm) & self.warm_start
        warm = shift_warm(jax.tree_util.tree_map(lambda a: jnp.asarray(a).astype(dt) if jnp.issubdtype(
            jnp.result_type(a), jnp.floating) else a, state), i, r_ref, psi_ref)
        sol = self._solve(prob, warm, use_warm, g)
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
        outside = jnp.max(jnp.where(poly.plane_mask, poly.F @ chi0[0:3] - poly.f, -jnp.inf)) > START_TOL
        status = status | jnp.where(outside, jnp.int32(Status.START_OUTSIDE_POLYTOPE | Status.PRIMAL_INFEASIBLE), 0)
        # invalid input: the hover command at the measured position, and no claim of a solution
        status_bad = jnp.int32(Status.INVALID_INPUT) | (sol.status & jnp.int32(Status.NONFINITE_INPUT))
        hover_chi = jnp.zeros((N + 1, NX), dt).at[:, 0:3].set(chi0[0:3]).at[:, 12].set(chi0[12])
        T_hover = jnp.where(bad["m"], 0.0, v0.m * v0.g / 4.0).astype(thrust.dtype)
        pick = lambda hover, x: jnp.where(invalid, hover, x)
        lam = pick(jnp.zeros_like(lam), lam)
        status = pick(status_bad, status).astype(jnp.int32)
        roll, pitch = pick(jnp.zeros_like(roll), roll), pick(jnp.zeros_like(pitch), pitch)
        thrust = pick(jnp.full_like(thrust, T_hover), thrust)
        out = MPCOutput(
            lam=lam, chi_pred=pick(hover_chi, chi_pred), roll=roll, pitch=pitch, thrust=thrust, lam0=lam[0],
            r_ref=pick(chi0[0:3], r_ref), psi_ref=pick(chi0[12], psi_ref), valid=valid, status=status,
            iterations=sol.iterations, objective=pick(jnp.zeros((), dt), sol.objective + aux["J_const"]),
            warm_started=use_warm, qp=sol,
        )
        sdt = state.roll.dtype
        new_state = MPCState(
            roll=roll.astype(sdt), pitch=pitch.astype(sdt), thrust=thrust.astype(sdt),
            warm=jax.tree_util.tree_map(lambda a: jax.lax.stop_gradient(a).astype(sdt),
                                        WarmStart(sol.x, sol.u, sol.t, sol.tT, sol.y, sol.z, sol.zT)),
            has_warm=ok(status) & ~invalid, i=i.astype(jnp.int32),
            r_ref=jax.lax.stop_gradient(r_ref).astype(sdt), psi_ref=jax.lax.stop_gradient(psi_ref).astype(sdt),
        )
        return out, new_state

    def _solve(self, prob, warm: WarmStart, use_warm, g):
        kw = dict(max_iter=self.max_iter, tol=self.tol, adjoint=self.adjoint, infeas_tol=g.infeas_tol,
                  soft_tol=g.terminal_tol, products=self.products, batch_compact=self.batch_compact,
                  batch_chunk=self.batch_chunk)
        if not self.warm_start:
            return qp.solve(prob, **kw)
        return qp.solve(prob, warm=warm, warm_valid=use_warm, warm_floor=self.warm_floor, **kw)


class _Planes(NamedTuple):
    F: Any
    f: Any
    plane_mask: Any


__all__ = ["DEFAULT_MAX_ITER", "MPC", "MPCOutput", "MPCReference", "MPCState", "START_TOL", "WarmStart", "n_rows",
           "shift_warm"]
