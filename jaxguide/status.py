"""Status bitmask shared by every module, by ``sims`` and by ``tuning``.

Every result pytree carries one ``int32`` status word.  Bits combine with ``|``; test one
with ``has(status, Status.SOLVED)`` (works on Python ints and on traced arrays).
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


def has(status, bit: Status):
    """True where ``status`` has ``bit`` set (Python int or JAX array)."""
    if isinstance(status, int):
        return bool(status & int(bit))
    return (jnp.asarray(status) & jnp.int32(int(bit))) != 0


def describe(status: int) -> str:
    """Human-readable list of the bits set in a concrete status word."""
    status = int(status)
    names = [b.name for b in Status if status & int(b)]
    return "|".join(names) if names else "0"
