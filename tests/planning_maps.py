"""Fixture maps for the planner tests: long shelving aisles that put the optimal path at the kappa minimum.

kappa (3.5) has its minimum mu8 at a* = (mu6 + mu7) / 2 (1.2 m tactical, 1.0 m reckless).  On an
isotropic 0.2 m grid a* is an integer number of voxels m (6 tactical, 5 reckless), so a shelf
(a slab of O voxels, full height) at y = y_w puts the voxel row y = y_w + m at exactly a* from O.
Between a start and a goal on that row the optimal path runs straight along it, every edge costs
mu8 * length, and the heuristic mu8 * ||r - goal|| is exact there: the keys of LPA* and D* Lite tie
analytically along the path (issue 13, item 1), which is where rounding decides the loop's stop.

Everything here is plain NumPy/SciPy (no planner code), so the tests can use it as an independent
fixture.  The tests import it by path: ``maps = _tests_module("planning_maps")`` (see
``tests/test_fuzz_planning.py``).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy import ndimage

import jaxguide

PRESETS = {"tactical": jaxguide.TACTICAL, "reckless": jaxguide.RECKLESS}
VOXEL = 0.2  # m, isotropic: a* = (mu6 + mu7) / 2 is an integer number of voxels for both presets


def kappa_min_voxels(params, voxel: float = VOXEL) -> int:
    """a* = (mu6 + mu7) / 2 in voxels (6 tactical, 5 reckless at 0.2 m); asserts it is an integer."""
    g = params.guidance
    a = 0.5 * (float(g.mu6) + float(g.mu7)) / voxel
    m = int(round(a))
    assert abs(a - m) < 1e-9, f"kappa minimum {a * voxel} m is not an integer number of {voxel} m voxels"
    return m


def edt(O, voxel=VOXEL) -> np.ndarray:
    """d2(r, O) float64[nx, ny, nz] (m) by scipy's exact EDT; inf everywhere when O is empty."""
    O = np.asarray(O, bool)
    vox = np.broadcast_to(np.asarray(voxel, float), (3,))
    return ndimage.distance_transform_edt(~O, sampling=vox) if O.any() else np.full(O.shape, np.inf)


@dataclass
class AisleMap:
    """A shelving-aisle map with a start and a goal on a row at the kappa minimum.

    Attributes:
        O: bool[nx, ny, nz], obstacle voxels (the shelves).
        voxel: float64[3] (m).
        start, goal: int64[3] voxel indices (on the kappa-minimum row of one shelf).
        m: a* in voxels.
        shelves: list of (y_lo, y_hi) voxel rows of each shelf (O for y_lo <= y < y_hi).
        x_lo, x_hi: the shelves span x_lo <= x < x_hi.
    """

    O: np.ndarray
    voxel: np.ndarray
    start: np.ndarray
    goal: np.ndarray
    m: int
    shelves: list = field(default_factory=list)
    x_lo: int = 0
    x_hi: int = 0

    @property
    def d2(self) -> np.ndarray:
        return edt(self.O, self.voxel)

    def world(self, idx) -> np.ndarray:
        """Voxel index int[3] -> world position (m) (origin 0)."""
        return np.asarray(idx, float) * self.voxel


def aisle_map(preset: str, *, length: int = 34, n_shelves: int = 2, thickness: int = 1, gap_extra: int = 0,
              nz: int = 5, row_side: int = +1, shelf: int = 0, start_x: int | None = None,
              goal_x: int | None = None, z: int | None = None, end_gap: int = 3) -> AisleMap:
    """Build a map of ``n_shelves`` parallel shelves along x with aisles between them.

    Args:
        preset: "tactical" or "reckless" (fixes m = a* in voxels).
        length: shelf length in voxels (x).
        n_shelves: number of shelves (>= 1).
        thickness: shelf thickness in voxels (y).
        gap_extra: the aisle has 2 m - 1 + gap_extra free rows between shelves (0: its centre row is
            at a* from both shelves, the most tied case).
        nz: map height in voxels; shelves span the full height (no floor: the map edge is not O).
        row_side: +1 / -1, the start and goal sit on the row m voxels above / below ``shelf``.
        shelf: index of the shelf whose kappa-minimum row carries start and goal.
        start_x, goal_x: x of start and goal (default: near the two shelf ends).
        z: height of start and goal (default nz // 2).
        end_gap: free voxels between the map's x edges and the shelf ends (paths around a shelf).

    Returns:
        AisleMap with d2(start) = d2(goal) = m voxels exactly (to the EDT's rounding).
    """
    p = PRESETS[preset]
    m = kappa_min_voxels(p)
    gap = 2 * m - 1 + gap_extra
    margin_y = m + 2  # rows outside the outer shelves: wide enough for the kappa-minimum row
    ny = 2 * margin_y + n_shelves * thickness + (n_shelves - 1) * gap
    nx = length + 2 * end_gap
    O = np.zeros((nx, ny, nz), bool)
    shelves = []
    y = margin_y
    for _ in range(n_shelves):
        O[end_gap:end_gap + length, y:y + thickness, :] = True
        shelves.append((y, y + thickness))
        y += thickness + gap
    lo, hi = shelves[shelf]
    row = hi - 1 + m if row_side > 0 else lo - m
    zz = nz // 2 if z is None else z
    sx = end_gap + 1 if start_x is None else start_x
    gx = end_gap + length - 2 if goal_x is None else goal_x
    start = np.array([sx, row, zz], np.int64)
    goal = np.array([gx, row, zz], np.int64)
    return AisleMap(O, np.full(3, VOXEL), start, goal, m, shelves, end_gap, end_gap + length)


def random_aisle_map(rng: np.random.Generator, preset: str) -> AisleMap:
    """An aisle map with random shelf count, thickness, aisle width, length, height and row."""
    n_shelves = int(rng.integers(1, 4))
    shelf = int(rng.integers(0, n_shelves))
    side = int(rng.choice([-1, 1]))
    length = int(rng.integers(16, 40))
    nz = int(rng.integers(3, 8))
    amap = aisle_map(preset, length=length, n_shelves=n_shelves, thickness=int(rng.integers(1, 3)),
                     gap_extra=int(rng.choice([0, 0, 1, 2, 3])), nz=nz, row_side=side, shelf=shelf,
                     z=int(rng.integers(0, nz)), end_gap=int(rng.integers(2, 5)))
    # start and goal anywhere along the row (both directions), at least 4 voxels apart
    lo, hi = amap.x_lo, amap.x_hi - 1
    a = int(rng.integers(lo, hi - 3))
    b = int(rng.integers(a + 4, hi + 1))
    if rng.random() < 0.5:
        a, b = b, a
    amap.start[0], amap.goal[0] = a, b
    return amap


def on_graph(d2, idx, params) -> bool:
    return bool(d2[tuple(idx)] > jaxguide.clearance(params))


def block(center, half, shape) -> np.ndarray:
    """Voxel indices int[K, 3] of the box center +- half (clipped to the map)."""
    c = np.asarray(center, np.int64)
    h = np.broadcast_to(np.asarray(half, np.int64), (3,))
    lo = np.maximum(c - h, 0)
    hi = np.minimum(c + h + 1, np.asarray(shape))
    g = np.meshgrid(*[np.arange(a, b) for a, b in zip(lo, hi, strict=True)], indexing="ij")
    return np.stack([x.ravel() for x in g], axis=1)


def change_near_path(rng: np.random.Generator, amap: AisleMap, O, path_idx, s, t, params):
    """New O voxels int[K, 3] near a voxel of the current path, never making s or t an obstacle.

    Mostly small boxes on the path (the repair must raise g along the old path), sometimes a box
    beside it or a whole cross-aisle blockade (the path must go round a shelf).
    """
    shape = O.shape
    k = int(rng.integers(1, max(2, len(path_idx) - 1))) if len(path_idx) > 2 else 0
    c = np.array(path_idx[k], np.int64)
    kind = rng.random()
    if kind < 0.55:
        add = block(c, rng.integers(0, 2, size=3), shape)
    elif kind < 0.8:
        c = c + rng.integers(-3, 4, size=3)
        c = np.clip(c, 0, np.asarray(shape) - 1)
        add = block(c, rng.integers(0, 2, size=3), shape)
    else:  # a wall across the aisle through c (full height, one voxel thick)
        add = np.array([[c[0], y, zz] for y in range(shape[1]) for zz in range(shape[2])
                        if abs(y - c[1]) <= 2 * amap.m + 1], np.int64)
    keep = ~(np.all(add == s, 1) | np.all(add == t, 1))
    return add[keep]
