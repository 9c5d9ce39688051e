"""Input checks of the MPC step, in two tiers: concrete bad inputs raise :class:`MPCInputError` at the
API boundary; traced bad inputs are flagged by :func:`invalid_inputs` (INVALID_INPUT inside jit)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from jaxguide.linearization import NX
from jaxguide.params import Params

#: dT and m must be at least this (float32's smallest normal number): XLA flushes subnormals to zero, so a
#: subnormal "positive" value would be positive to NumPy and zero inside jit; the two tiers must agree
TINY = float(np.finfo(np.float32).tiny)
#: most planes a polytope may have
MAX_PLANES = 64


class MPCInputError(ValueError):
    """Bad input to :meth:`jaxguide.MPC.step` (shape, NaN, out-of-range value); the message names it."""


def invalid_inputs(chi0, ref, params: Params) -> dict:
    """The range checks of :func:`check_inputs` as traced predicates (jit- and vmap-safe).

    Returns:
        dict of bool scalars, True where the input is invalid: "i" (outside [0, n_t)), "waypoint_mask"
        (empty or not a prefix), "waypoints" (two consecutive valid waypoints exactly equal), "chi0"
        (r''_z <= -g), "dT" and "m" (not > 0, or subnormal: below :data:`TINY`, NaN included).  NaN/inf
        in chi0 and the waypoints are left to NONFINITE_INPUT.
    """
    g, v = params.guidance, params.vehicle
    i = jnp.asarray(ref.i)
    mask = jnp.asarray(ref.waypoint_mask).astype(bool)
    n = mask.shape[0]
    nv = jnp.sum(mask.astype(jnp.int32))
    prefix = jnp.all(mask == (jnp.arange(n) < nv))
    wp = jnp.asarray(ref.waypoints)
    same = jnp.all(wp[1:] == wp[:-1], axis=1) & (jnp.arange(1, n) < nv)  # pairs inside the valid prefix
    return {
        "i": (i < 0) | (i >= g.n_t),
        "waypoint_mask": (nv < 1) | ~prefix,
        "waypoints": jnp.any(same),
        "chi0": jnp.asarray(chi0)[8] <= -v.g,
        "dT": ~(jnp.asarray(g.dT) >= TINY),
        "m": ~(jnp.asarray(v.m) >= TINY),
    }


def _concrete(*xs) -> bool:
    """True where no leaf of xs is a tracer (so its value can be read in Python)."""
    return not any(isinstance(leaf, jax.core.Tracer) for x in xs for leaf in jax.tree_util.tree_leaves(x))


def check_inputs(chi0, ref, polytope, params: Params) -> None:
    """Raise :class:`MPCInputError` for bad inputs of :meth:`jaxguide.MPC.step`.

    Shapes are always checked (they are static); every value check runs where the arguments it reads are
    concrete (not a ``jax.core.Tracer``) and is skipped for traced ones (:func:`invalid_inputs` covers
    those inside jit).
    """
    g = params.guidance
    nu = g.nu_s

    def shape(name, x, s):
        if np.shape(x) != s:
            raise MPCInputError(f"{name} must have shape {s}, got {np.shape(x)}")

    for name in ("i", "waypoints", "waypoint_mask", "r_O", "r_O_mask", "d_term", "psi_f"):
        if not hasattr(ref, name):
            raise MPCInputError(f"reference must be an MPCReference (missing {name!r}), got {type(ref).__name__}")
    for name in ("F", "f", "plane_mask"):
        if not hasattr(polytope, name):
            raise MPCInputError(f"polytope must have F, f and plane_mask (missing {name!r}), got "
                                f"{type(polytope).__name__}")
    F, f = polytope.F, polytope.f
    shape("chi0", chi0, (NX,))
    shape("reference.i", ref.i, ())
    shape("reference.waypoints", ref.waypoints, (nu + 2, 3))
    shape("reference.waypoint_mask", ref.waypoint_mask, (nu + 2,))
    shape("reference.r_O", ref.r_O, (nu, 3))
    shape("reference.r_O_mask", ref.r_O_mask, (nu,))
    shape("reference.d_term", ref.d_term, ())
    shape("reference.psi_f", ref.psi_f, ())
    if np.ndim(F) != 2 or np.shape(F)[1] != 3 or np.shape(F)[0] > MAX_PLANES:
        raise MPCInputError(f"polytope.F must have shape [n_p <= {MAX_PLANES}, 3], got {np.shape(F)}")
    shape("polytope.f", f, (np.shape(F)[0],))
    shape("polytope.plane_mask", polytope.plane_mask, (np.shape(F)[0],))
    for name, x in (("chi0", chi0), ("reference.waypoints", ref.waypoints), ("polytope.F", F), ("polytope.f", f),
                    ("reference.d_term", ref.d_term), ("reference.psi_f", ref.psi_f)):
        if _concrete(x) and not np.all(np.isfinite(np.asarray(x))):
            raise MPCInputError(f"{name} contains NaN or inf")
    if _concrete(ref.r_O, ref.r_O_mask) and not np.all(
            np.isfinite(np.asarray(ref.r_O)[np.asarray(ref.r_O_mask, bool)])):
        raise MPCInputError("reference.r_O contains NaN or inf on a valid segment")
    if _concrete(ref.i) and not 0 <= int(ref.i) < g.n_t:
        raise MPCInputError(f"reference.i = {int(ref.i)} must lie in [0, n_t) = [0, {g.n_t})")
    if _concrete(ref.waypoint_mask):
        mask = np.asarray(ref.waypoint_mask, bool)
        nv = int(mask.sum())
        if nv < 1 or not mask[:nv].all():
            raise MPCInputError("reference.waypoint_mask must be a non-empty valid prefix (True^n False^m, n >= 1), "
                                f"got {mask.astype(int).tolist()}")
        if _concrete(ref.waypoints):
            wp = np.asarray(ref.waypoints)[:nv]
            same = np.flatnonzero(np.all(wp[1:] == wp[:-1], axis=1))
            if len(same):
                raise MPCInputError(f"reference.waypoints {same[0]} and {same[0] + 1} are equal: consecutive valid "
                                    "waypoints must differ (Sect. 3.4.3)")
    v = params.vehicle
    if _concrete(chi0, v.g) and not np.asarray(chi0)[8] > -float(v.g):
        raise MPCInputError(f"chi0[8] = r''_z = {float(np.asarray(chi0)[8])} m/s^2 must be > -g = {-float(v.g)} "
                            "(a positive thrust)")
    if _concrete(g.dT) and not np.all(np.asarray(g.dT) >= TINY):
        raise MPCInputError(f"params.guidance.dT = {g.dT} s must be > 0 (a normal float, >= {TINY:.3g})")
    if _concrete(v.m) and not np.all(np.asarray(v.m) >= TINY):
        raise MPCInputError(f"params.vehicle.m = {v.m} kg must be > 0 (a normal float, >= {TINY:.3g})")


__all__ = ["MAX_PLANES", "MPCInputError", "TINY", "check_inputs", "invalid_inputs"]
