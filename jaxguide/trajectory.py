"""Trajectory stage: time the planner's path for the MPC by resampling it by arclength.

The MPC flies waypoint j -> j+1 of its path in n_t steps of dT (``params.guidance.n_t``, ``dT``), so
the spacing of the waypoints *is* the speed.  A planner's voxel path (steps of 1, sqrt 2 or sqrt 3
voxels) would be flown at a speed set by the direction of each step; :func:`schedule` resamples it so
that the MPC's segment clock gives the speed a profile asks for.

Problem.  Let P_0 .. P_{n-1} be the path (m), c_i the cumulative arclength at P_i (c_0 = 0, total
S = c_{n-1}) and P(s) the polyline at arclength s in [0, S].  With tau = n_t dT (s) and a speed
profile v(s) > 0 (m/s), the arclength at time t solves ds/dt = v(s), s(0) = 0:

    t(s) = int_0^s dsigma / v(sigma),        s_j = t^{-1}(j tau),        q_j = P(s_j).

For the default constant profile v = ``nominal_speed``, s_j = j h exactly, h = v tau (the spacing).
For a user profile, t is integrated by the trapezoid rule on ``n_grid`` uniform arclength nodes and
inverted by linear interpolation (s_j = interp(j tau, t_grid, s_grid)).

Rows (the samples the MPC flies): q_0 = P_0; the *interior* samples q_j, j >= 1, with
s_j <= S - MIN_GAP; then the path's end P_{n-1} itself (bit for bit).  So consecutive valid rows are
spaced h in arclength except the last gap, which lies in [MIN_GAP, h + MIN_GAP): an interior sample
closer than MIN_GAP = 1e-6 m to the end is dropped rather than kept as a near-duplicate of the end (a
path whose length is an exact multiple of h ends on a full gap h, never on a duplicate; the MPC rejects
equal consecutive waypoints, and a sub-micrometre last segment would give it a meaningless heading).
A path shorter than MIN_GAP (a one-waypoint path, or all its points equal) is the single row P_{n-1}
(``length == 1``: the MPC's hold mode at the goal).

Repeated consecutive points are *deduplicated*: a zero-length segment adds no arclength, so the result
is that of the path with the repeats removed (planner paths have none; hand-made ones may).

Corner cutting.  The rows lie on the polyline but the chords between them cut its corners.  Let l be
the arclength between two consecutive rows (l = h, the last gap < h + MIN_GAP; with a profile
l <= max v tau).  Every point of the chord is within l / 2 of the polyline (it is within l / 2 of an
end of the chord) and every point of the polyline between the two rows within l / 2 of the chord (it
lies in the ellipsoid with foci at the two rows and axis sum l, whose semi-minor axis is <= l / 2):
the Hausdorff distance between the resampled and the original polylines is at most l / 2.  Where the
chord spans a single corner of turning angle phi (true when h <= the shortest segment, as for a voxel
path at h <= one voxel), the bound is (l / 2) sin(phi / 2), reached by the symmetric chord.  For a
voxel path of 0.2 m voxels at 0.4 m/s (h = 0.4 x 10 x 0.05 = 0.2 m): at most 0.1 m in general,
0.0707 m at a 90 degree turn and 0.0383 m at a 45 degree turn.

Shapes are fixed by ``max_len`` (static): a :class:`Trajectory` has L_max = ``max_len`` rows, rows >=
``length`` repeat the last valid one, so a second path with the same L_max does not recompile a jitted
consumer.  Inputs are checked in two tiers: concrete bad inputs (path shape, NaN, ``length``, a
profile returning speeds <= 0 or NaN, a path needing more than ``max_len`` rows) raise ``ValueError``
(:class:`jaxguide.ParameterError` for the parameters); traced ones set a status bit (see
:class:`Trajectory`) and give a finite, unusable answer.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import operator
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from jaxguide.params import Params, check
from jaxguide.status import Status

#: interior samples closer than this (m) to the path's end are dropped (float64; float32 uses a floor
#: of 64 eps max(1, S), see :func:`min_gap`)
MIN_GAP = 1e-6
#: default number of arclength nodes of the time integral of a user profile
N_GRID = 2049
#: the parameters :func:`schedule` consumes (checked at the boundary)
TRAJECTORY_FIELDS = ("nominal_speed", "v_cap", "n_t", "dT")


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Trajectory:
    """A timed path for the MPC: waypoints resampled by arclength (:func:`schedule`).

    Attributes (L_max = ``max_len``, static; a leading batch axis under ``vmap``):
        waypoints: f[L_max, 3] samples on the path (m, world frame); rows >= ``length`` repeat row
            ``length - 1`` (the path's end), so every row is finite.
        length: int32, the number of valid rows (>= 1).
        times: f[L_max] the time each row is scheduled (s): ``j n_t dT`` for row j < length (the MPC's
            segment clock: the last, shorter gap is flown in a full n_t steps too); rows >= length
            repeat the last valid time.
        speed: f[L_max] the profile's speed at each row's arclength (m/s), v(arclength[j]).
        arclength: f[L_max] each row's arclength along the original path (m): 0, s_1, .., S.
        status: int32 :class:`jaxguide.Status` bits.  SOLVED on success.  Otherwise (only for traced
            inputs; concrete ones raise): INVALID_INPUT where the path needs more than L_max rows
            (the rows are then the first L_max samples, ``length == L_max``, and do not reach the
            end), ``length`` is outside [1, L], the speed profile or ``nominal_speed`` is <= 0 or
            non-finite somewhere on the path, or dT <= 0; NONFINITE_INPUT where a valid path row is
            NaN/inf (read as 0).  Test with ``jaxguide.ok(traj.status)``.
    """

    waypoints: Any
    length: Any
    times: Any
    speed: Any
    arclength: Any
    status: Any

    @property
    def mask(self):
        """bool[L_max]: the valid rows (``arange(L_max) < length``; batched under a leading axis)."""
        n = self.waypoints.shape[-2]
        return jnp.arange(n) < jnp.asarray(self.length)[..., None]

    @property
    def max_len(self) -> int:
        """L_max, the static number of rows."""
        return int(self.waypoints.shape[-2])


Profile = Callable[[Any, Any, Params], Any]


def min_gap(S, dtype):
    """The drop distance (m): MIN_GAP, or 64 eps max(1, S) where that is larger (float32)."""
    return jnp.maximum(jnp.asarray(MIN_GAP, dtype), 64 * jnp.finfo(dtype).eps * jnp.maximum(1.0, S))


def _safe_norm(d):
    d2 = jnp.sum(d * d, axis=-1)
    pos = d2 > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, d2, 1.0)), 0.0)


def _prepare(P, n):
    """(P with invalid / non-finite rows replaced, clipped n, cumulative arclength f[L], S, bits)."""
    L = P.shape[0]
    n = jnp.asarray(n, jnp.int32)
    bad_len = (n < 1) | (n > L)
    n = jnp.clip(n, 1, L)
    valid = (jnp.arange(L) < n)[:, None]
    nonfinite = jnp.any(valid & ~jnp.isfinite(P))
    P = jnp.where(jnp.isfinite(P), P, 0.0)
    P = jnp.where(valid, P, P[n - 1])  # padding repeats the end: zero-length segments
    cum = jnp.concatenate([jnp.zeros((1,), P.dtype), jnp.cumsum(_safe_norm(P[1:] - P[:-1]))])
    return P, n, cum, cum[-1], bad_len, nonfinite


def _clock(S, params, profile, n_grid, dtype):
    """(s_of_t, v_of_s, T, bad): arclength at times t, speed at arclengths, time to go t(S), bad profile."""
    g = params.guidance
    tau = g.n_t * jnp.asarray(g.dT, dtype)
    bad = ~(tau > 0) | ~jnp.isfinite(tau)
    if profile is None:
        v = jnp.asarray(g.nominal_speed, dtype)
        bad = bad | ~(v > 0) | ~jnp.isfinite(v)
        v = jnp.where(bad, 1.0, v)
        return (lambda t: t * v), (lambda s: jnp.broadcast_to(v, jnp.shape(s))), S / v, bad, tau
    sg = S * jnp.linspace(0.0, 1.0, n_grid, dtype=dtype)
    vg = jnp.broadcast_to(jnp.asarray(profile(sg, S, params), dtype), sg.shape)
    good = jnp.isfinite(vg) & (vg > 0)
    bad = bad | ~jnp.all(good)
    inv = jnp.where(good, 1.0 / jnp.where(good, vg, 1.0), 1.0)
    tg = jnp.concatenate([jnp.zeros((1,), dtype), jnp.cumsum(jnp.diff(sg) * 0.5 * (inv[1:] + inv[:-1]))])

    def s_of_t(t):
        s = jnp.interp(t, tg, sg)
        return jnp.clip(jnp.where(jnp.isfinite(s), s, S), 0.0, S)

    def v_of_s(s):
        v = jnp.broadcast_to(jnp.asarray(profile(s, S, params), dtype), jnp.shape(s))
        return jnp.where(jnp.isfinite(v), v, 0.0)

    return s_of_t, v_of_s, tg[-1], bad, tau


def _at(P, cum, s):
    """Points P(s) f[..., 3] on the polyline at arclengths s (0 <= s <= S)."""
    L = P.shape[0]
    if L == 1:
        return jnp.broadcast_to(P[0], jnp.shape(s) + (3,))
    k = jnp.clip(jnp.searchsorted(cum, s, side="right") - 1, 0, L - 2)
    c0, seg = cum[k], cum[k + 1] - cum[k]
    frac = jnp.where(seg > 0, (s - c0) / jnp.where(seg > 0, seg, 1.0), 0.0)
    return P[k] + frac[..., None] * (P[k + 1] - P[k])


@functools.partial(jax.jit, static_argnums=(3, 4, 5))
def _core(P, n, params, profile, max_len, n_grid) -> Trajectory:
    """The traced computation (one path): see the module docstring.  Jitted, so eager calls compile once per
    (L, max_len, profile, n_grid, static params) and a second path of the same shapes reuses it."""
    dtype = P.dtype
    P, n, cum, S, bad_len, nonfinite = _prepare(P, n)
    s_of_t, v_of_s, _, bad_clock, tau = _clock(S, params, profile, n_grid, dtype)
    gap = min_gap(S, dtype)
    r = jnp.arange(max_len)
    s = s_of_t(r.astype(dtype) * tau)
    interior = (r >= 1) & (s <= S - gap)
    J = jnp.sum(interior).astype(jnp.int32)  # a prefix of rows 1.. (s is non-decreasing)
    moving = S >= gap
    length = jnp.where(moving, jnp.minimum(J + 2, max_len), 1).astype(jnp.int32)
    overflow = moving & (J + 2 > max_len)
    end = P[n - 1]
    pts = _at(P, cum, s)
    first = jnp.where(moving, P[0], end)
    wp = jnp.where((r == 0)[:, None], first, jnp.where((r <= J)[:, None], pts, end))
    arc = jnp.where(moving, jnp.where(r == 0, 0.0, jnp.where(r <= J, s, S)), S)
    times = jnp.minimum(r, length - 1).astype(dtype) * tau
    status = jnp.where(bad_len | bad_clock | overflow, jnp.int32(Status.INVALID_INPUT), jnp.int32(0))
    status = status | jnp.where(nonfinite, jnp.int32(Status.NONFINITE_INPUT), 0)
    status = jnp.where(status == 0, jnp.int32(Status.SOLVED), status)
    return Trajectory(wp, length, times, v_of_s(arc), arc, status)


def _is_concrete(*xs) -> bool:
    return not any(isinstance(leaf, jax.core.Tracer) for x in xs for leaf in jax.tree_util.tree_leaves(x))


@functools.partial(jax.jit, static_argnums=(3, 4))
def _time_to_go(P, n, params, profile, n_grid):
    """(S, t(S), tau): the path's arclength (m), its time to go (s) and the time per row (s)."""
    _, _, _, S, _, _ = _prepare(P, n)
    _, _, T, _, tau = _clock(S, params, profile, n_grid, P.dtype)
    return S, T, tau


def _rows_needed(P, n, params, profile, n_grid) -> int:
    """Rows enough for the path (concrete inputs): ceil(t(S) / tau) + 2 (one to spare)."""
    _, T, tau = _time_to_go(P, n, params, profile, n_grid)
    return int(math.ceil(float(T) / float(tau))) + 2


def schedule(path, params: Params, *, profile: Profile | None = None, max_len: int | None = None,
             length=None, n_grid: int = N_GRID) -> Trajectory:
    """Resample a path by arclength so that the MPC's segment clock (n_t dT per row) flies a speed profile.

    Args:
        path: the planner's path: a :class:`jaxguide.planning.Path` (or any object with
            ``.waypoints`` f[L, 3] and optionally ``.length``), or an array f[L, 3] (m, world frame),
            L >= 1, start to goal; with ``length``, an array padded to L rows of which the first
            ``length`` are valid (the rest are ignored).  Repeated consecutive points are allowed
            (deduplicated).
        params: :class:`jaxguide.Params`; reads ``nominal_speed`` (m/s), ``n_t`` and ``dT`` (s),
            checked with ``v_cap`` (nominal_speed <= v_cap).
        profile: None (constant ``nominal_speed``), or ``profile(s, path_length, params) -> v``:
            s f[...] arclengths (m) in [0, path_length], path_length the path's arclength S (m);
            returns speeds f[...] (m/s), finite and > 0 on [0, S].  Traced with jnp; static under
            jit (pass a module-level function, not a fresh closure, to avoid recompiles).
        max_len: L_max, the number of rows (static int >= 1).  Default (concrete inputs only):
            ceil(t(S) / (n_t dT)) + 2, t(S) the time to go (S / nominal_speed for the constant
            profile).  Required under jit / vmap.
        length: number of valid rows of a padded ``path`` (int in [1, L], may be traced); default L.
        n_grid: arclength nodes of the time integral of a user profile (static int >= 2).

    Returns:
        :class:`Trajectory` with L_max rows.

    Raises:
        ValueError: a malformed path (shape, NaN/inf in the valid rows, ``length``), a profile that
            is not callable or returns speeds <= 0 or NaN, ``max_len`` missing under jit, or a
            path that needs more than ``max_len`` rows (all on concrete inputs).
        jaxguide.ParameterError: a parameter outside its range (named, ``schedule:``).

    Example:
        >>> import numpy as np, jaxguide as jg
        >>> traj = jg.schedule(np.array([[0.0, 0, 1], [0.5, 0, 1]]), jg.TACTICAL)  # 0.2 m per row
        >>> int(traj.length), np.round(np.asarray(traj.waypoints)[:int(traj.length), 0], 6).tolist()
        (4, [0.0, 0.2, 0.4, 0.5])
    """
    check(params, TRAJECTORY_FIELDS, "schedule")
    if length is None:
        length = getattr(path, "length", None)
    P = getattr(path, "waypoints", path)
    if not isinstance(P, jax.core.Tracer):
        try:
            P = np.asarray(P)
        except Exception:  # noqa: BLE001 - an object NumPy cannot read is a malformed path
            raise ValueError(f"schedule: path must be an array f[L >= 1, 3] of waypoints (m), got {type(P)}") from None
        if P.dtype.kind not in "iuf":
            raise ValueError(f"schedule: path must be a real array f[L >= 1, 3] (m), got dtype {P.dtype}")
    if P.ndim != 2 or P.shape[0] < 1 or P.shape[1] != 3:
        raise ValueError(f"schedule: path must have shape [L >= 1, 3] (m), got {tuple(P.shape)}")
    if not jnp.issubdtype(P.dtype, jnp.floating):
        P = P.astype(jnp.result_type(float))
    L = P.shape[0]
    if length is None:
        length = L
    elif not isinstance(length, jax.core.Tracer):
        a = np.asarray(length)
        if a.shape != () or a.dtype.kind not in "iu" or not 1 <= int(a) <= L:
            raise ValueError(f"schedule: length must be an integer in [1, {L}] (valid rows of path), got {length!r}")
        length = int(a)
    if _is_concrete(P, length) and not np.all(np.isfinite(np.asarray(P)[:length])):
        raise ValueError("schedule: path has NaN/inf waypoints (m); all valid rows must be finite")
    if profile is not None and not callable(profile):
        raise ValueError(f"schedule: profile must be a function profile(s, path_length, params) -> v, got "
                         f"{type(profile).__name__}")
    n_grid = operator.index(n_grid)
    if n_grid < 2:
        raise ValueError(f"schedule: n_grid must be an integer >= 2, got {n_grid}")
    concrete = _is_concrete(P, length, params)
    P = jnp.asarray(P)
    if profile is not None and concrete:
        _check_profile(P, length, params, profile, n_grid)
    if max_len is None:
        if not concrete:
            raise ValueError("schedule: max_len (static int) is required under jit / vmap: the number of rows "
                             "cannot depend on traced values")
        max_len = _rows_needed(P, length, params, profile, n_grid)
    if isinstance(max_len, (bool, np.bool_)) or not isinstance(max_len, (int, np.integer)) or max_len < 1:
        raise ValueError(f"schedule: max_len must be an integer >= 1 (rows), got {max_len!r}")
    traj = _core(P, length, params, profile, int(max_len), n_grid)
    if _is_concrete(traj.status) and int(traj.status) & int(Status.INVALID_INPUT):
        need = _rows_needed(P, length, params, profile, n_grid) - 1
        raise ValueError(f"schedule: the path needs about {need} rows at this speed (n_t dT = "
                         f"{params.guidance.n_t * float(params.guidance.dT):g} s per row) but max_len = {max_len}; "
                         f"raise max_len")
    return traj


def _check_profile(P, length, params, profile, n_grid):
    """Raise ValueError where a concrete profile gives a speed <= 0 or NaN on the path's arclength grid."""
    S, _, _ = _time_to_go(P, length, params, None, n_grid)
    sg = S * jnp.linspace(0.0, 1.0, n_grid, dtype=P.dtype)
    try:
        v = jnp.broadcast_to(jnp.asarray(profile(sg, S, params), P.dtype), sg.shape)
    except (TypeError, ValueError) as e:
        raise ValueError(f"schedule: profile(s, path_length, params) must return speeds of s's shape "
                         f"{sg.shape} (m/s): {e}") from None
    if isinstance(v, jax.core.Tracer):
        return
    v = np.asarray(v)
    bad = ~(np.isfinite(v) & (v > 0))
    if np.any(bad):
        i = int(np.argmax(bad))
        raise ValueError(f"schedule: profile returned a non-positive or non-finite speed v = {v[i]!r} m/s at "
                         f"s = {float(sg[i]):.6g} m (path length {float(S):.6g} m); speeds must be finite and > 0")
