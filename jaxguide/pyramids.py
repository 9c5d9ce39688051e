"""The static azimuth x elevation grid of spherical pyramids (erratum 5, SPEC Collision sets).

Pyramid (a, e), a = 1..n_az, e = 1..n_el, covers azimuths [2 (a-1) mu9, 2 a mu9) and elevations
[-pi/2 + 2 (e-1) mu10, -pi/2 + 2 e mu10), mu9 = pi / n_az and mu10 = pi / (2 n_el).  Its axis
(the plane normal F_q) points at the cell's centre angles (mu9 (2a - 1), -pi/2 + mu10 (2e - 1)).
Plain NumPy: these are constants of the static counts, shared by params (clearance) and corridors.
"""

from __future__ import annotations

import functools

import numpy as np


def _unit(az, el):
    return np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], axis=-1)


@functools.cache
def pyramid_axes(n_az: int, n_el: int) -> np.ndarray:
    """Unit axes of the n_az x n_el pyramids, float64[n_az * n_el, 3], row q = (a - 1) n_el + (e - 1)."""
    mu9, mu10 = np.pi / n_az, np.pi / (2 * n_el)
    az = mu9 * (2 * np.arange(1, n_az + 1) - 1)
    el = -np.pi / 2 + mu10 * (2 * np.arange(1, n_el + 1) - 1)
    A, E = np.meshgrid(az, el, indexing="ij")
    axes = _unit(A.ravel(), E.ravel())
    axes.setflags(write=False)
    return axes


@functools.cache
def alpha_max(n_az: int, n_el: int, samples: int = 257) -> float:
    """Largest angle (rad) between a pyramid's axis and any direction inside its cell.

    The angular distance to a fixed axis has no interior maximum in a cell smaller than a
    hemisphere, so the maximum is found on the cell boundary, sampled densely (corners included).
    """
    mu9, mu10 = np.pi / n_az, np.pi / (2 * n_el)
    t = np.linspace(0.0, 1.0, samples)
    worst = 0.0
    for e in range(1, n_el + 1):  # by symmetry one azimuth suffices
        e0, e1 = -np.pi / 2 + 2 * (e - 1) * mu10, -np.pi / 2 + 2 * e * mu10
        a0, a1 = 0.0, 2 * mu9
        axis = _unit(np.array(mu9), np.array(-np.pi / 2 + mu10 * (2 * e - 1)))
        az = np.concatenate([a0 + (a1 - a0) * t, np.full_like(t, a1), a0 + (a1 - a0) * t, np.full_like(t, a0)])
        el = np.concatenate([np.full_like(t, e0), e0 + (e1 - e0) * t, np.full_like(t, e1), e0 + (e1 - e0) * t])
        cosang = np.clip(_unit(az, el) @ axis, -1.0, 1.0)
        worst = max(worst, float(np.arccos(cosang.min())))
    return worst
