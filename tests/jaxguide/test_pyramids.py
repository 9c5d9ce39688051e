"""Pyramid grid geometry: unit axes tiling the sphere; alpha_max against brute force."""

import numpy as np

from jaxguide.pyramids import alpha_max, pyramid_axes


def test_axes_unit_and_count():
    a = pyramid_axes(8, 4)
    assert a.shape == (32, 3)
    np.testing.assert_allclose(np.linalg.norm(a, axis=1), 1.0, atol=1e-14)


def test_alpha_max_brute_force(rng):
    n_az, n_el = 8, 4
    axes = pyramid_axes(n_az, n_el)
    # random directions: angle to the axis of their own cell never exceeds alpha_max, and comes close
    d = rng.normal(size=(200000, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    az = np.mod(np.arctan2(d[:, 1], d[:, 0]), 2 * np.pi)
    el = np.arcsin(np.clip(d[:, 2], -1, 1))
    a = np.minimum((az / (2 * np.pi / n_az)).astype(int), n_az - 1)
    e = np.minimum(((el + np.pi / 2) / (np.pi / n_el)).astype(int), n_el - 1)
    ang = np.arccos(np.clip(np.sum(d * axes[a * n_el + e], 1), -1, 1))
    am = alpha_max(n_az, n_el)
    assert ang.max() <= am + 1e-9
    assert ang.max() >= am - 0.02
