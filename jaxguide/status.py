"""Status bitmask shared by every module, by ``sims`` and by ``tuning``.

Every result pytree carries one ``int32`` status word.  Bits combine with ``|``; test one
with ``has(status, Status.SOLVED)`` (works on Python ints and on traced arrays).

The one truth test is :func:`ok`: ``ok(status)`` is True where the result may be used as
the answer it claims to be -- SOLVED is set and no *failure* bit is.  Every bit is classified
as either a failure (:data:`FAILURE`, the answer must not be used) or an advisory
(:data:`ADVISORY`, the answer is usable but the caller may want to know).  Callers should test
``ok(s)``, never ``has(s, Status.SOLVED)`` alone: SOLVED with PRIMAL_INFEASIBLE, for example,
means "the elastic relaxation converged but the hard rows are violated".
"""

from __future__ import annotations

import enum

import jax.numpy as jnp


class Status(enum.IntFlag):
    """Bits of the int32 status word (SPEC, Conventions)."""

    SOLVED = 1 << 0  #: the solver met its tolerances
    MAX_ITERATIONS = 1 << 1  #: the iteration limit was reached first
    PRIMAL_INFEASIBLE = 1 << 2  #: the elastic slack stayed above its threshold
    START_OUTSIDE_POLYTOPE = 1 << 3  #: max_q (F_q . r - f_q) > tol at the measured position
    TERMINAL_SOFTENED = 1 << 4  #: the soft terminal slack exceeded its tolerance
    LIMIT_PREDICTED = 1 << 5  #: a per-rotor thrust or attitude limit is predicted to be violated
    FACTOR_CLIPPED = 1 << 6  #: a g_barrier factor was clipped at its floor
    H_TRUNCATED = 1 << 7  #: Bubble Bath kept only the K_H nearest points of H
    BELOW_CLEARANCE = 1 << 8  #: advisory: closer to O_c than the planner clearance
    START_SNAPPED = 1 << 9  #: a start within the clearance was moved to the nearest graph voxel
    NO_REACHABLE_GOAL = 1 << 10  #: no qualifying partition could be reached
    MAPPED = 1 << 11  #: no partition qualifies as a goal region
    UNREACHABLE = 1 << 12  #: the planner found no path
    DIVERGED = 1 << 13  #: a rollout member went non-finite or lost its attitude/thrust domain
    NONFINITE_INPUT = 1 << 14  #: a NaN/inf reached a jitted function
    CLAMPED = 1 << 15  #: a rotor command was clamped to the actuator range
    DONE = 1 << 16  #: a rollout member has finished (goal held, diverged or infeasible)
    GOAL_REACHED = 1 << 17  #: ||r - goal|| <= 0.1 m and |v| <= 0.1 m/s was met
    NONCONVEX = 1 << 18  #: the QP's Hessian is not positive definite on the dynamics' null space
    BREAKDOWN = 1 << 19  #: a pivot of the Newton factorization was clamped (or the penalty w <= 0)
    PENALTY_SATURATED = 1 << 20  #: advisory: feasible only after raising the elastic penalty w
    INVALID_INPUT = 1 << 21  #: an input failed its range/shape check inside jit (a safe answer returned)
    WARM_START_REJECTED = 1 << 22  #: advisory: a non-finite warm start was replaced by the cold start
    PATH_BROKEN = 1 << 23  #: path extraction did not reach its end or broke the g-consistency check


#: Bits that make a result unusable: ``ok`` is False where any of them is set.
FAILURE = (
    Status.MAX_ITERATIONS
    | Status.PRIMAL_INFEASIBLE
    | Status.START_OUTSIDE_POLYTOPE
    | Status.NO_REACHABLE_GOAL
    | Status.UNREACHABLE
    | Status.DIVERGED
    | Status.NONFINITE_INPUT
    | Status.NONCONVEX
    | Status.BREAKDOWN
    | Status.INVALID_INPUT
    | Status.PATH_BROKEN
)

#: Bits that inform but do not invalidate a SOLVED result.
ADVISORY = (
    Status.TERMINAL_SOFTENED
    | Status.LIMIT_PREDICTED
    | Status.FACTOR_CLIPPED
    | Status.H_TRUNCATED
    | Status.BELOW_CLEARANCE
    | Status.START_SNAPPED
    | Status.MAPPED
    | Status.CLAMPED
    | Status.DONE
    | Status.GOAL_REACHED
    | Status.PENALTY_SATURATED
    | Status.WARM_START_REJECTED
)


def ok(status):
    """The one truth test: SOLVED is set and no :data:`FAILURE` bit is.

    Works on a Python int (returns ``bool``) and on a (traced, batched) int32 array (returns a
    bool array of the same shape), so ``jnp.where(ok(out.status), ...)`` works inside ``jit``.
    """
    good, bad = int(Status.SOLVED), int(FAILURE)
    if isinstance(status, int):
        return bool(status & good) and not status & bad
    s = jnp.asarray(status)
    return ((s & jnp.int32(good)) != 0) & ((s & jnp.int32(bad)) == 0)


def has(status, bit: Status):
    """True where ``status`` has ``bit`` set (Python int or JAX array)."""
    if isinstance(status, int):
        return bool(status & int(bit))
    return (jnp.asarray(status) & jnp.int32(int(bit))) != 0


def failures(status: int) -> list[str]:
    """Names of the failure bits set in a concrete status word (empty when none)."""
    return [b.name for b in Status if int(status) & int(b) & int(FAILURE)]


def describe(status: int) -> str:
    """Human-readable list of the bits set in a concrete status word."""
    status = int(status)
    names = [b.name for b in Status if status & int(b)]
    return "|".join(names) if names else "0"


assert int(FAILURE) & int(ADVISORY) == 0 and int(FAILURE | ADVISORY | Status.SOLVED) == sum(int(b) for b in Status), (
    "every Status bit must be classified as failure or advisory"
)
