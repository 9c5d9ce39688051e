"""What the controller tracks at each MPC step: the segment, the waypoint window, psi_f and the
obstacle lookups (SPEC, Simulation), from a trajectory and a world.

MPC arguments at MPC step s (a trajectory of ``length`` waypoints, padded to L_max):
``k = min(s // n_t, length - 2)``; ``i = s % n_t`` while ``s < n_t (length - 1)``, then *hold*:
``k = length - 2`` and ``i = 0`` (the last segment is re-posed in full toward the last waypoint, whose
window is the end-of-path prefix of length 2, i.e. the MPC's hold mode).  A one-waypoint trajectory is
hold at that point from the start (k = 0, window prefix of length 1).  ``window = waypoints[k : k + nu_s
+ 2]``, masked at length.  ``psi_f`` is (3.12) on the window's terminal segment (the segment ending at
r_hat_{k + nu_eff}, nu_eff = min(nu_s, length - 1 - k)), carried from step to step and kept on vertical
segments and in hold.  ``r_O[l]`` (l = 0 .. nu_s - 1) is the centre of the O voxel nearest to window[l]
and ``d_term`` the distance from the terminal waypoint to its nearest O voxel centre, both from the
world's distance field; without a world (or where O is empty or farther than the sensing radius) r_O
is masked and d_term is :data:`NO_WORLD_DISTANCE`.  World lookups are under stop_gradient.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from jaxguide import linearization
from jaxguide.mpc import MPCReference

NO_WORLD_DISTANCE = 1.0e3  #: d_term (m) when there is no world or O is empty: "exposed"


def segment(s, length, n_t):
    """(k, i, hold) at MPC step s (see the module docstring)."""
    n_seg = jnp.maximum(length - 1, 0)
    hold = s >= n_t * n_seg
    k = jnp.clip(jnp.minimum(s // n_t, length - 2), 0, None)
    i = jnp.where(hold, 0, s % n_t)
    return k.astype(jnp.int32), i.astype(jnp.int32), hold


def window(waypoints, length, k, nu_s):
    """(window f[nu_s + 2, 3], mask bool[nu_s + 2]); padding repeats the last waypoint (finite)."""
    idx = k + jnp.arange(nu_s + 2)
    mask = idx < length
    w = jnp.take(waypoints, jnp.clip(idx, 0, waypoints.shape[0] - 1), axis=0)
    last = jnp.take(waypoints, jnp.clip(length - 1, 0, waypoints.shape[0] - 1), axis=0)
    return jnp.where(mask[:, None], w, last), mask


def psi_final(win, mask, psi_prev, nu_s, guidance):
    """(3.12) on the window's terminal segment; kept when vertical or when there is no segment."""
    n_valid = jnp.sum(mask.astype(jnp.int32))
    j = jnp.clip(jnp.minimum(nu_s, n_valid - 1), 1, nu_s + 1)  # terminal waypoint index in the window
    a = jnp.take(win, j - 1, axis=0)
    b = jnp.take(win, j, axis=0)
    d = b - a
    has_seg = (n_valid >= 2) & (jnp.sum(d * d) > 0)
    b_safe = jnp.where(has_seg, b, a + jnp.array([1.0, 0.0, 0.0], a.dtype))  # NaN-safe for a zero segment
    psi = linearization.psi_final(a, b_safe, psi_prev, guidance)
    return jnp.where(has_seg, psi, psi_prev)


def nearest_obstacle(world, p, sensing_radius):
    """(centre f[3] of the O voxel nearest to p, distance (m), valid bool) from the world's distance field."""
    origin, voxel, nearest, has_O = world.origin, world.voxel, world.field.nearest, world.field.has_O
    shape = jnp.asarray(nearest.shape[:3], jnp.int32)
    idx = jnp.floor((p - origin) / voxel + 0.5).astype(jnp.int32)
    inside = jnp.all((idx >= 0) & (idx < shape))
    idx = jnp.clip(idx, 0, shape - 1)
    n = nearest[idx[0], idx[1], idx[2]]
    c = origin + n * voxel
    dist = jnp.linalg.norm(c - p)
    found = has_O & inside & jnp.all(n >= 0)
    return jnp.where(found & (dist <= sensing_radius), c, p), jnp.where(found, dist, NO_WORLD_DISTANCE), \
        found & (dist <= sensing_radius)


def reference_at(waypoints, length, world, s, psi_prev, params):
    """The :class:`jaxguide.mpc.MPCReference` at MPC step s; returns (reference, k, hold)."""
    g = params.guidance
    nu_s, n_t = g.nu_s, g.n_t
    k, i, hold = segment(s, length, n_t)
    win, wmask = window(waypoints, length, k, nu_s)
    psi_f = jnp.where(hold, psi_prev, psi_final(win, wmask, psi_prev, nu_s, g))
    dtype = win.dtype
    if world is not None:
        world = jax.tree_util.tree_map(jax.lax.stop_gradient, world)
        rO, _, okO = jax.vmap(lambda p: nearest_obstacle(world, p, g.sensing_radius))(win[:nu_s])
        okO = okO & wmask[:nu_s]
        n_valid = jnp.sum(wmask.astype(jnp.int32))
        term = jnp.take(win, jnp.clip(jnp.minimum(nu_s, n_valid - 1), 0, nu_s + 1), axis=0)
        _, d_term, _ = nearest_obstacle(world, term, jnp.inf)
        rO = jax.lax.stop_gradient(rO).astype(dtype)
        d_term = jax.lax.stop_gradient(d_term).astype(dtype)
    else:
        rO = jnp.zeros((nu_s, 3), dtype)
        okO = jnp.zeros((nu_s,), bool)
        d_term = jnp.asarray(NO_WORLD_DISTANCE, dtype)
    ref = MPCReference(i=i, waypoints=win, waypoint_mask=wmask, r_O=rO, r_O_mask=okO, d_term=d_term,
                       psi_f=jnp.asarray(psi_f, dtype))
    return ref, k, hold


__all__ = ["NO_WORLD_DISTANCE", "nearest_obstacle", "psi_final", "reference_at", "segment", "window"]
