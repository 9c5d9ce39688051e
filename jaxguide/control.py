"""The controller protocol of the closed loop, and the simplest controller.

A controller is an object with two pure methods (static settings in the object, hashable):

* ``init(params, *, n_planes=None, dtype=None) -> state``;
* ``step(state, chi0, reference, polytope, params) -> (output, state)``, where ``output`` has ``lam0``
  f[4] (the virtual input to hold for dT), ``r_ref`` f[3] and ``psi_ref`` (the origin of its error
  coordinates), ``status`` int32 (tested with :func:`jaxguide.ok`: SOLVED and no failure bit) and
  ``iterations`` int32; the state's tree structure never changes.

:class:`jaxguide.MPC` is one; :class:`Linear` is the pole-placement law of (3.17) alone.
"""

from __future__ import annotations

import dataclasses
from typing import Any, NamedTuple

import jax.numpy as jnp

from jaxguide.status import Status


class Command(NamedTuple):
    """A controller output with the fields the closed loop reads (see the module docstring)."""

    lam0: Any
    r_ref: Any
    psi_ref: Any
    status: Any
    iterations: Any


@dataclasses.dataclass(frozen=True)
class Linear:
    """lambda = 0 with the origin at the current segment's target waypoint (window[1], or window[0]
    when the path has one waypoint): the pole-placement law of (3.17) tracks the waypoints alone."""

    def init(self, params, *, n_planes=None, dtype=None):
        del params, n_planes, dtype
        return jnp.zeros((), jnp.int32)

    def step(self, state, chi0, reference, polytope, params):
        del polytope, params
        target = jnp.where(reference.waypoint_mask[1], reference.waypoints[1], reference.waypoints[0])
        lam = jnp.zeros(4, chi0.dtype)
        return Command(lam, target, reference.psi_f, jnp.int32(int(Status.SOLVED)), jnp.int32(0)), state


__all__ = ["Command", "Linear"]
