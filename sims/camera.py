"""The simulated forward camera of the coverage mission (Sect. 3.5; issue 16, item 2).

The camera looks along the UAV's roll axis (body x).  One frame casts a fixed grid of
``cam_n_h x cam_n_v`` rays from the UAV's centre r: in the body frame the ray (a, e) has direction

    d_body(a, e) = (cos e cos a, cos e sin a, sin e),   a in linspace(-fov_h/2, fov_h/2, cam_n_h),
                                                        e in linspace(-fov_v/2, fov_v/2, cam_n_v),

turned to the world frame by R(phi, theta, psi) = Rz(psi) Ry(theta) Rx(phi) (3.10), the attitude read
from the plant (MJX).  Every ray is traversed by :func:`jaxguide.voxels.ray_cast` (Amanatides & Woo)
against the *true* occupied set, up to ``cam_range`` m: the free voxels it traverses and the first
occupied voxel it meets become explored; voxels behind that voxel, beyond the range, or outside the
field of view stay as they were.  The explored set only grows (explored_new = explored | seen).

How the floor and the ceiling are seen: like any other surface, through the rays whose elevation
(e plus the pitch, seen in the world frame) points down or up.  With fov_v = 70 deg the lowest ray is
35 deg below the horizon at zero pitch, so the floor 1 m below is first seen 1 / tan(35 deg) = 1.43 m
ahead and the ceiling likewise; the cone about the vertical that no ray reaches at any pitch within
theta_max is Algorithm 3.3's blind cone (theta_blind = (pi - fov_v) / 2 - theta_max).

Shapes are fixed by the static ``cam_n_h``, ``cam_n_v`` and the map's shape (``max_steps`` follows from
cam_range / min voxel), so frames taken as the map grows never recompile.  A goal is detected when its
voxel is explored (:func:`detected`).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from jaxguide import dynamics
from jaxguide.params import ParameterError, Params, check
from jaxguide.voxels import VoxelMap, ray_cast, scatter_mask, world_to_index

__all__ = ["CAMERA_FIELDS", "Camera", "body_directions", "frame_rays", "observe", "detected", "max_steps_for",
           "observable", "reachable_free"]

#: the parameters the camera reads
CAMERA_FIELDS = ("fov_h", "fov_v", "cam_range", "cam_n_h", "cam_n_v", "cam_rate")


def max_steps_for(cam_range: float, voxel) -> int:
    """Voxels a ray of length cam_range (m) can enter: ceil(sqrt(3) range / min voxel) + 2."""
    return int(math.ceil(math.sqrt(3.0) * float(cam_range) / float(np.min(voxel)))) + 2


def body_directions(fov_h, fov_v, n_h: int, n_v: int):
    """f[n_h n_v, 3] unit ray directions in the body frame (x forward), row-major in (a, e)."""
    a = jnp.linspace(-0.5, 0.5, n_h) * fov_h
    e = jnp.linspace(-0.5, 0.5, n_v) * fov_v
    A, E = jnp.meshgrid(a, e, indexing="ij")
    d = jnp.stack([jnp.cos(E) * jnp.cos(A), jnp.cos(E) * jnp.sin(A), jnp.sin(E)], -1)
    return d.reshape(-1, 3)


def frame_rays(x, params: Params):
    """(origins f[R, 3], dirs f[R, 3]) of one frame at the plant state x f[12] (r, phi, theta, psi, ...)."""
    g = params.guidance
    d = body_directions(g.fov_h, g.fov_v, g.cam_n_h, g.cam_n_v).astype(x.dtype)
    R = dynamics.rotation(x[3], x[4], x[5])
    dirs = d @ R.T
    return jnp.broadcast_to(x[0:3], dirs.shape), dirs


@functools.partial(jax.jit, static_argnames=("max_steps",))
def _observe(m: VoxelMap, xs, valid, params: Params, max_steps: int):
    def one(x):
        o, d = frame_rays(x, params)
        t = jnp.full(o.shape[0], params.guidance.cam_range, o.dtype)
        rc = ray_cast(m, o, d, t, m.occupied, max_steps)
        return rc.voxels, rc.valid

    vox, ok = jax.vmap(one)(xs)
    ok = ok & valid[:, None, None]
    seen = scatter_mask(m.shape, vox, ok)
    explored = jnp.logical_or(m.explored, seen)
    return explored, jnp.sum(explored) - jnp.sum(m.explored)


def observe(m: VoxelMap, xs, params: Params, valid=None):
    """Take frames at the plant states ``xs`` and mark what they see explored.

    Args:
        m: the map: ``occupied`` the ground truth (it stops the rays), ``explored`` the set so far.
        xs: f[F, 12] plant states (r m, phi, theta, psi rad, ...), one frame each (f[12]: one frame).
        params: :class:`jaxguide.Params` (fov_h, fov_v, cam_range, cam_n_h, cam_n_v).
        valid: bool[F], frames to take (default all): padding frames of a fixed-size batch are ignored.

    Returns:
        (explored bool[nx, ny, nz] = m.explored | seen, n_new int32: voxels newly explored).  Jitted
        once per (map shape, F, cam_n_h, cam_n_v, max_steps); a frame whose pose is not finite sees nothing
        (the ray caster's status).
    """
    check(params, CAMERA_FIELDS, "camera")
    xs = jnp.asarray(xs)
    if xs.ndim == 1:
        xs = xs[None]
    if xs.ndim != 2 or xs.shape[1] != 12:
        raise ParameterError(f"camera: xs must be f[F, 12] plant states, got shape {xs.shape}")
    valid = jnp.ones(xs.shape[0], bool) if valid is None else jnp.asarray(valid, bool)
    if valid.shape != xs.shape[:1]:
        raise ParameterError(f"camera: valid must be bool[{xs.shape[0]}], got shape {valid.shape}")
    ms = max_steps_for(params.guidance.cam_range, m.voxel)
    m = VoxelMap(jnp.asarray(m.occupied, bool), jnp.asarray(m.explored, bool), jnp.asarray(m.origin, xs.dtype),
                 jnp.asarray(m.voxel, xs.dtype))
    return _observe(m, xs, valid, params, ms)


def detected(explored, m: VoxelMap, point) -> bool:
    """A goal point f[3] (m) is detected when its voxel is explored (False outside the grid)."""
    i = np.asarray(world_to_index(m, np.asarray(point, float)))
    ex = np.asarray(explored)
    if np.any(i < 0) or np.any(i >= np.array(ex.shape)):
        return False
    return bool(ex[tuple(i)])


@dataclass(frozen=True)
class Camera:
    """The camera's frame clock: one frame every ``period`` MPC steps (cam_rate against dT).

    Attributes:
        period: MPC steps between frames, max(1, round(1 / (cam_rate dT))).
    """

    period: int

    @staticmethod
    def of(params: Params) -> Camera:
        check(params, CAMERA_FIELDS + ("dT",), "camera")
        g = params.guidance
        return Camera(max(1, int(round(1.0 / (float(g.cam_rate) * float(g.dT))))))

    def frames(self, xs, s0: int):
        """(states f[F, 12], valid bool[F]) of the frames among MPC-step states xs f[n, 12] recorded from
        MPC step s0 on (a frame at every step s with s % period == 0).  F = ceil(n / period) (fixed)."""
        xs = np.asarray(xs)
        n = xs.shape[0]
        F = -(-n // self.period)
        steps = s0 + np.arange(n)
        idx = np.flatnonzero(steps % self.period == 0)
        out = np.zeros((F, 12), xs.dtype)
        valid = np.zeros(F, bool)
        out[: len(idx)] = xs[idx]
        valid[: len(idx)] = True
        if len(idx) < F:
            out[len(idx):] = xs[-1]
        return out, valid


# ----------------------------------------------------------------------------------------------
# observable voxels: the denominator of coverage (issue 16, item 3)


def reachable_free(m: VoxelMap, start, params: Params):
    """bool[nx, ny, nz]: the planner's free voxels (d2 > clearance on the true map, every voxel explored)
    in the 26-connected component of the start's voxel (empty if the start has no clearance)."""
    from scipy import ndimage

    from jaxguide.params import clearance

    occ = np.asarray(m.occupied, bool)
    free = ndimage.distance_transform_edt(~occ, sampling=np.asarray(m.voxel, float)) > clearance(params)
    lab, _ = ndimage.label(free, structure=np.ones((3, 3, 3)))
    i = np.asarray(world_to_index(m, np.asarray(start, float)))
    if np.any(i < 0) or np.any(i >= np.array(occ.shape)) or lab[tuple(i)] == 0:
        return np.zeros(occ.shape, bool)
    return lab == lab[tuple(i)]


def _cache_dir():
    import os
    import pathlib

    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return pathlib.Path(base) / "jaxguide" / "observable"


_OBS_MEMO: dict = {}


def observable(m: VoxelMap, start, params: Params, *, lattice: float = 1.0, batch: int = 32,
               cache: bool = True) -> np.ndarray:
    """bool[nx, ny, nz]: the voxels a camera ray can hit from the free space reachable from ``start``.

    Rays of length cam_range are cast (through the true occupied set, as the camera's) from a
    ``lattice`` (m) grid of voxel centres over :func:`reachable_free` (aligned with the start's voxel),
    at every heading (azimuth step fov_h / (cam_n_h - 1) over 360 deg) and every elevation within the
    camera's reach, |e| <= min(fov_v / 2 + theta_max, pi / 2) (step fov_v / (cam_n_v - 1)): a voxel is
    observable when at least one ray traverses it.  Computed once per (map, start, camera parameters,
    lattice) and cached in memory and under ``$XDG_CACHE_HOME/jaxguide/observable`` (``cache=False``: not
    on disk).  Coverage is explored / observable; 1 - observable / all is the unobservable share (the
    chapter: about 3.30 %).
    """
    import hashlib

    check(params, CAMERA_FIELDS, "observable")
    if not (isinstance(lattice, (int, float)) and lattice > 0):
        raise ParameterError(f"observable: lattice must be a spacing > 0 (m), got {lattice!r}")
    g, veh = params.guidance, params.vehicle
    occ = np.asarray(m.occupied, bool)
    vox = np.asarray(m.voxel, float)
    key_src = [occ.tobytes(), str(occ.shape).encode(), vox.tobytes(), np.asarray(m.origin, float).tobytes(),
               np.round(np.asarray(start, float), 9).tobytes(),
               repr([float(g.fov_h), float(g.fov_v), float(g.cam_range), int(g.cam_n_h), int(g.cam_n_v),
                     float(veh.theta_max), float(lattice)]).encode()]
    key = hashlib.sha256(b"|".join(key_src)).hexdigest()[:24]
    if key in _OBS_MEMO:
        return _OBS_MEMO[key]
    f = _cache_dir() / f"{key}.npy"
    if cache and f.exists():
        try:
            out = np.load(f)
            if out.shape == occ.shape:
                _OBS_MEMO[key] = out
                return out
        except (OSError, ValueError):
            pass
    reach = reachable_free(m, start, params)
    s = np.asarray(world_to_index(m, np.asarray(start, float)))
    k = np.maximum(np.round(lattice / vox).astype(int), 1)
    idx = np.argwhere(reach)
    idx = idx[np.all((idx - s) % k == 0, axis=1)]
    pts = np.asarray(m.origin, float) + idx * vox
    d_az = float(g.fov_h) / (int(g.cam_n_h) - 1)
    n_az = int(math.ceil(2 * math.pi / d_az))
    e_max = min(0.5 * float(g.fov_v) + float(veh.theta_max), 0.5 * math.pi)
    n_el = int(math.ceil(2 * e_max / (float(g.fov_v) / (int(g.cam_n_v) - 1)))) + 1
    a = np.arange(n_az) * (2 * math.pi / n_az)
    e = np.linspace(-e_max, e_max, n_el)
    A, E = np.meshgrid(a, e, indexing="ij")
    dirs = np.stack([np.cos(E) * np.cos(A), np.cos(E) * np.sin(A), np.sin(E)], -1).reshape(-1, 3)
    ms = max_steps_for(g.cam_range, vox)
    seen = jnp.zeros(occ.shape, bool)
    mj = VoxelMap(jnp.asarray(occ), jnp.zeros(occ.shape, bool), jnp.asarray(m.origin, float), jnp.asarray(vox))
    fn = _observable_batch(ms)
    for b0 in range(0, len(pts), batch):
        p = pts[b0:b0 + batch]
        valid = np.ones(batch, bool)
        valid[len(p):] = False
        p = np.concatenate([p, np.repeat(p[-1:], batch - len(p), 0)])
        seen = fn(mj, seen, jnp.asarray(p), jnp.asarray(dirs), jnp.asarray(valid), float(g.cam_range))
    out = np.asarray(seen)
    _OBS_MEMO[key] = out
    if cache:
        try:
            f.parent.mkdir(parents=True, exist_ok=True)
            np.save(f, out)
        except OSError:
            pass
    return out


@functools.lru_cache(maxsize=8)
def _observable_batch(max_steps: int):
    @jax.jit
    def fn(m, seen, pts, dirs, valid, cam_range):
        B, R = pts.shape[0], dirs.shape[0]
        o = jnp.repeat(pts, R, axis=0)
        d = jnp.tile(dirs, (B, 1))
        rc = ray_cast(m, o, d, jnp.full(B * R, cam_range), m.occupied, max_steps)
        ok = rc.valid & jnp.repeat(valid, R)[:, None]
        return seen | scatter_mask(m.shape, rc.voxels, ok)

    return fn
