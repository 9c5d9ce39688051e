"""The simulated camera against an independent NumPy traversal (FOV edges, occlusion, range; explored grows)."""

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import jaxguide as jg
from jaxguide.voxels import make_map
from sims import camera

VOX = 0.2
# a small camera so the tests compile once and run fast; the parameters are the ones the camera reads
P = jg.TACTICAL.replace(cam_n_h=9, cam_n_v=7, cam_range=2.0)


def _room(shape=(30, 24, 16), wall_x=None):
    occ = np.zeros(shape, bool)
    occ[0], occ[-1], occ[:, 0], occ[:, -1], occ[:, :, 0], occ[:, :, -1] = (True,) * 6
    if wall_x is not None:
        occ[wall_x, 1:-1, 1:-1] = True
    return make_map(occ, None, voxel=VOX)


def _state(r, phi=0.0, theta=0.0, psi=0.0):
    x = np.zeros(12)
    x[0:3], x[3:6] = r, (phi, theta, psi)
    return x


def _reference(m, x, params, dt=1e-3):
    """Independent traversal: dense sampling along each ray (scipy's rotation, its own ray grid) up to
    cam_range, stopping after the first occupied voxel or on leaving the grid."""
    g = params.guidance
    occ = np.asarray(m.occupied)
    shape = np.array(occ.shape)
    rot = Rotation.from_euler("ZYX", [x[5], x[4], x[3]])  # Rz(psi) Ry(theta) Rx(phi)
    seen = np.zeros(occ.shape, bool)
    t = np.arange(0.0, float(g.cam_range) + 1e-12, dt)
    for a in np.linspace(-g.fov_h / 2, g.fov_h / 2, g.cam_n_h):
        for e in np.linspace(-g.fov_v / 2, g.fov_v / 2, g.cam_n_v):
            d = rot.apply([math.cos(e) * math.cos(a), math.cos(e) * math.sin(a), math.sin(e)])
            idx = np.floor((x[0:3] + t[:, None] * d) / VOX + 0.5).astype(int)
            for i in idx:
                if np.any(i < 0) or np.any(i >= shape):
                    break
                seen[tuple(i)] = True
                if occ[tuple(i)]:
                    break
    return seen


def _compare(m, x, params):
    got, n_new = camera.observe(m, x[None], params)
    got = np.asarray(got)
    ref = _reference(m, x, params)
    assert int(n_new) == got.sum()
    missing = ref & ~got
    extra = got & ~ref
    # the sampled traversal may only miss voxels a ray clips by < dt = 1 mm (and the caster's one face
    # neighbour at an exact edge crossing): at most 1 % of the seen voxels, none missing from the caster
    assert missing.sum() == 0, np.argwhere(missing)[:5]
    assert extra.sum() <= max(2, 0.01 * ref.sum()), (extra.sum(), ref.sum())
    return got


@pytest.mark.parametrize("pose", [
    dict(r=(1.13, 2.31, 1.47)),
    dict(r=(2.93, 2.37, 1.52), psi=2.5, theta=0.3, phi=-0.2),
    dict(r=(1.71, 1.33, 0.87), psi=-0.7, theta=-0.4),
])
def test_camera_matches_numpy_traversal(pose):
    m = _room(wall_x=22)
    _compare(m, _state(**pose), P)


def test_fov_edges_occlusion_range():
    g = P.guidance
    m = _room(shape=(40, 40, 30), wall_x=None)
    r = np.array([2.01, 4.03, 3.02])
    got = np.asarray(camera.observe(m, _state(r), P)[0])
    c = np.argwhere(got) * VOX - r
    dist = np.linalg.norm(c, axis=1)
    far = dist > 0.4
    half_diag = VOX * math.sqrt(3) / 2
    # range: nothing seen beyond cam_range (+ the half diagonal of the voxel the ray enters last)
    assert dist.max() <= float(g.cam_range) + half_diag + 1e-9
    # FOV: every seen voxel's centre lies within the field of view, up to its half diagonal's angle
    az = np.abs(np.arctan2(c[far, 1], c[far, 0]))
    el = np.abs(np.arcsin(c[far, 2] / dist[far]))
    slack = np.arcsin(half_diag / dist[far])
    assert np.all(az <= g.fov_h / 2 + slack + 1e-9)
    assert np.all(el <= g.fov_v / 2 + slack + 1e-9)
    # the edge rays reach: voxels along the corner directions at 1.5 m are seen, 15 deg outside are not
    for s_a, s_e in ((1, 1), (-1, 1), (1, -1), (-1, -1)):
        for extra, expect in ((0.0, True), (math.radians(15), False)):
            a, e = s_a * (g.fov_h / 2 + extra), s_e * (g.fov_v / 2 + extra)
            p = r + 1.5 * np.array([math.cos(e) * math.cos(a), math.cos(e) * math.sin(a), math.sin(e)])
            assert camera.detected(got, m, p) == expect, (s_a, s_e, extra)
    # occlusion: a wall 1 m ahead is seen (its voxels), nothing behind it is
    m2 = _room(shape=(40, 40, 30), wall_x=15)
    got2 = np.asarray(camera.observe(m2, _state(r), P)[0])
    assert got2[15].sum() > 10 and not got2[16:].any()


def test_explored_only_grows_and_padding_frames():
    m = _room(wall_x=22)
    xs = np.stack([_state((1.1, 2.3, 1.5)), _state((2.9, 2.4, 1.5), psi=2.5)])
    e1, n1 = camera.observe(m, xs[:1].repeat(2, 0), P)
    e_pad, _ = camera.observe(m, xs, P, valid=np.array([True, False]))
    np.testing.assert_array_equal(e1, e_pad)  # a padding frame sees nothing
    e2, n2 = camera.observe(m.replace(explored=np.asarray(e1)), xs, P)
    e1, e2 = np.asarray(e1), np.asarray(e2)
    assert (e2 >= e1).all() and e2.sum() == e1.sum() + int(n2) and int(n2) > 0
    # a non-finite pose sees nothing
    bad = xs.copy()
    bad[:, 0] = np.nan
    assert int(camera.observe(m, bad, P)[1]) == 0


def test_frame_clock_and_errors():
    cam = camera.Camera.of(P)  # 4 Hz at dT = 0.05 s: every 5 MPC steps
    assert cam.period == 5
    xs = np.arange(12 * 12, dtype=float).reshape(12, 12)
    f, v = cam.frames(xs, s0=3)  # steps 3..14: frames at 5 and 10
    assert f.shape == (3, 12) and v.tolist() == [True, True, False]
    np.testing.assert_array_equal(f[:2], xs[[2, 7]])
    with pytest.raises(jg.ParameterError, match="cam_n_h"):
        camera.observe(_room(), _state((1, 1, 1))[None], jg.TACTICAL.replace(cam_n_h=1))
    with pytest.raises(jg.ParameterError, match="xs must be"):
        camera.observe(_room(), np.zeros((2, 11)), P)
