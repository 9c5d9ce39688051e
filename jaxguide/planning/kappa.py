"""Tactical edge costs of the voxel graph: the weighing function (3.5) and the metrics (3.3), (3.6).

The cost-to-come of a path r_0, ..., r_k over graph voxels is (3.3)

    g_k = sum_{p=1}^{k} kappa(d2(r_p, O)) * d(r_p, r_{p-1}),

so an edge costs the weighing function of its *destination* voxel times its length, and the
heuristic (3.4) is h(r) = mu8 * ||r - goal||, consistent because kappa >= mu8.  The weighing
function (3.5), with the cosine's argument corrected to (a - mu6) (erratum 1), is

    kappa(a) = mu8 + 0.5 (1 - mu8) [1 + cos(2 pi (a - mu6) / (mu7 - mu6))]   for a in [mu6, mu7],
    kappa(a) = 1                                                           otherwise,

continuous, equal to 1 at both band ends and to its minimum mu8 at (mu6 + mu7) / 2.  Distances are
in metres, with anisotropic voxels (per-axis edge lengths).

Inside Algorithm 3.3's danger cylinder, the length of an edge with a vertical component is the
biased metric (3.6) d(r_p, r_q, M) = sqrt(dx^2 + dy^2 + M dz^2), M >= 1; its one-sided variants
(Sect. 3.3.6) use M1 only for climbing (``"up"``, dz = z_p - z_{p-1} > 0) or only for descending
(``"down"``) edges and the plain metric otherwise.
"""

from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np

__all__ = ["kappa", "kappa_jax", "kappa_of", "edge_lengths", "biased_length", "heuristic", "BIAS_MODES"]

#: Variants of the biased metric (3.6): ``"both"`` (M on every vertical move), ``"up"`` (M1 on climbs),
#: ``"down"`` (M1 on descents).
BIAS_MODES = ("both", "up", "down")


def kappa(a, mu6: float, mu7: float, mu8: float) -> np.ndarray:
    """Weighing function (3.5) with erratum 1, NumPy.

    Args:
        a: float[...], distance to O (m); inf allowed (kappa = 1).
        mu6, mu7: band [mu6, mu7] (m) where kappa < 1, 0 < mu6 < mu7.
        mu8: minimum of kappa, in [0, 1).

    Returns:
        float64[...], kappa(a) in [mu8, 1].
    """
    a = np.asarray(a, dtype=float)
    inside = (a >= mu6) & (a <= mu7)
    arg = np.where(inside, a, mu6)  # keeps inf out of cos
    val = mu8 + 0.5 * (1.0 - mu8) * (1.0 + np.cos(2.0 * math.pi * (arg - mu6) / (mu7 - mu6)))
    return np.where(inside, val, 1.0)


def kappa_jax(a, mu6, mu7, mu8):
    """Weighing function (3.5) with erratum 1, vectorized JAX (jit/vmap/grad-able in a and the mu's).

    Args:
        a: f[...], distance to O (m); inf allowed (kappa = 1, zero gradient).
        mu6, mu7, mu8: scalars or arrays broadcastable with ``a`` (m, m, -).

    Returns:
        f[...], kappa(a).
    """
    a = jnp.asarray(a)
    inside = (a >= mu6) & (a <= mu7)
    arg = jnp.where(inside, a, mu6)  # double-where: no inf/NaN reaches cos or its gradient
    val = mu8 + 0.5 * (1.0 - mu8) * (1.0 + jnp.cos(2.0 * jnp.pi * (arg - mu6) / (mu7 - mu6)))
    return jnp.where(inside, val, jnp.ones_like(val))


def kappa_of(a, params) -> np.ndarray:
    """kappa(a) with (mu6, mu7, mu8) from ``params.guidance`` (NumPy)."""
    g = params.guidance
    return kappa(a, float(g.mu6), float(g.mu7), float(g.mu8))


def biased_length(delta, M: float = 1.0, mode: str = "both", M1: float | None = None) -> np.ndarray:
    """Edge length (m) under the biased metric (3.6).

    Args:
        delta: float[..., 3], displacement r_p - r_{p-1} (m).
        M: vertical bias of the symmetric metric (``mode="both"``), >= 1.
        mode: ``"both"``, ``"up"`` (M1 on climbs, dz > 0) or ``"down"`` (M1 on descents, dz < 0).
        M1: one-sided bias (> 1) for ``"up"`` / ``"down"``; defaults to M.

    Returns:
        float64[...], sqrt(dx^2 + dy^2 + M' dz^2) with M' the bias that applies to the move.
    """
    if mode not in BIAS_MODES:
        raise ValueError(f"mode must be one of {BIAS_MODES}, got {mode!r}")
    d = np.asarray(delta, dtype=float)
    dz = d[..., 2]
    m1 = float(M if M1 is None else M1)
    if mode == "both":
        mz = np.full_like(dz, float(M))
    elif mode == "up":
        mz = np.where(dz > 0, m1, 1.0)
    else:
        mz = np.where(dz < 0, m1, 1.0)
    return np.sqrt(d[..., 0] ** 2 + d[..., 1] ** 2 + mz * dz**2)


def edge_lengths(offsets, voxel, M: float = 1.0, mode: str = "both", M1: float | None = None) -> np.ndarray:
    """Lengths (m) of the neighbour offsets int[K, 3] with voxel edges float[3], plain (M = 1) or biased."""
    d = np.asarray(offsets, dtype=float) * np.asarray(voxel, dtype=float)
    return biased_length(d, M, mode, M1)


def heuristic(r, goal, mu8: float) -> np.ndarray:
    """Heuristic (3.4): mu8 * ||r - goal|| (m); r float[..., 3], goal float[3]."""
    return float(mu8) * np.linalg.norm(np.asarray(r, float) - np.asarray(goal, float), axis=-1)
