"""The tactical MPC (3.43): the structured QP of one step, solved by :mod:`jaxguide.qp`, as a controller.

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

Inputs are checked in two tiers (:meth:`MPC.step`): concrete bad inputs raise :class:`MPCInputError`;
traced bad inputs set INVALID_INPUT and return a hover command (:func:`invalid_inputs`).

The API (static settings in the object, everything else an argument)::

    mpc = MPC(max_iter=50, adjoint="implicit")      # hashable; tol None = one default per dtype
    state = mpc.init(params)                        # MPCState: hover predictions, no warm start
    out, state = mpc.step(state, chi0, reference, polytope, params)   # MPCOutput, next MPCState

Modules: :mod:`~jaxguide.mpc.problem` (QP assembly), :mod:`~jaxguide.mpc.checks` (input checks),
:mod:`~jaxguide.mpc.controller` (the object, its state and the warm-start shift).
"""

from __future__ import annotations

from jaxguide.mpc.checks import MPCInputError, check_inputs, invalid_inputs
from jaxguide.mpc.controller import (
    DEFAULT_MAX_ITER,
    MPC,
    MPCOutput,
    MPCReference,
    MPCState,
    WarmStart,
    n_rows,
    shift_warm,
)
from jaxguide.mpc.problem import build_qp, pad_window, predictions

__all__ = [
    "DEFAULT_MAX_ITER",
    "MPC",
    "MPCInputError",
    "MPCOutput",
    "MPCReference",
    "MPCState",
    "WarmStart",
    "build_qp",
    "check_inputs",
    "invalid_inputs",
    "n_rows",
    "pad_window",
    "predictions",
    "shift_warm",
]
