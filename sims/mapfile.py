"""Map files for ``jaxguide mission --map``: what :func:`sims.scenarios.save` writes, or less (issue 16, item 7)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from jaxguide.voxels import make_map
from sims.scenarios import TWO_STORY_START, VOXEL, Scenario

__all__ = ["MapFileError", "load_map"]



class MapFileError(ValueError):
    """A map file that cannot be read as a scenario (names the file and the problem)."""


def load_map(path, prior_explored: bool = False, start=None) -> Scenario:
    """Read a map file for ``jaxguide mission --map``: what :func:`save` writes, or less.

    Keys: ``occupied`` (required: a 3-D bool or 0/1 array), ``origin`` (f[3] m, default 0), ``voxel``
    (a scalar or f[3] m, default 0.2), ``start`` (f[3] m; default ``start`` or (1, 1, 1) m), ``goal``,
    ``explored`` (ignored unless ``prior_explored``), ``meta`` (optional JSON: name and info).  Outside the
    grid counts as occupied: a map whose six faces are not all occupied gets a one-voxel occupied shell
    around it (the origin moves out by one voxel).

    Raises:
        MapFileError: not an .npz, no or malformed ``occupied``, a bad origin / voxel / start.
    """
    p = Path(path)
    try:
        z = np.load(p, allow_pickle=False)
    except (OSError, ValueError) as e:
        raise MapFileError(f"--map {str(p)!r}: not a readable .npz file ({e})") from e
    with z:
        if "occupied" not in z.files:
            raise MapFileError(f"--map {str(p)!r}: no 'occupied' array (keys: {sorted(z.files)})")
        meta = {}
        if "meta" in z.files:
            try:
                meta = json.loads(str(z["meta"]))
            except (ValueError, TypeError):
                meta = {}
        arr = {k: z[k] for k in z.files if k in ("occupied", "explored", "origin", "voxel", "start", "goal")}
    try:
        occ = np.asarray(arr["occupied"])
        if occ.ndim != 3:
            raise ValueError(f"occupied must be a 3-D array, got shape {occ.shape}")
        origin = np.asarray(arr.get("origin", np.zeros(3)), float).reshape(-1)
        voxel = np.asarray(arr.get("voxel", VOXEL), float).reshape(-1)
        if voxel.size == 1:
            voxel = np.full(3, float(voxel[0]))
        exp = arr["explored"] if (prior_explored and "explored" in arr) else None
        m = make_map(occ, exp, origin=origin, voxel=voxel)
    except ValueError as e:
        raise MapFileError(f"--map {str(p)!r}: {e}") from e
    o = np.asarray(m.occupied)
    if not all(f.all() for f in (o[0], o[-1], o[:, 0], o[:, -1], o[:, :, 0], o[:, :, -1])):
        o2 = np.pad(o, 1, constant_values=True)
        e2 = np.pad(np.asarray(m.explored), 1, constant_values=False)
        m = make_map(o2, e2, origin=np.asarray(m.origin) - np.asarray(m.voxel), voxel=m.voxel)
    st = start if start is not None else arr.get("start", TWO_STORY_START)
    st = np.asarray(st, float).reshape(-1)
    if st.shape != (3,) or not np.all(np.isfinite(st)):
        raise MapFileError(f"--map {str(p)!r}: start must be 3 finite coordinates (m), got {st.tolist()}")
    goal = np.asarray(arr.get("goal", st), float).reshape(-1)
    name = str(meta.get("name", p.stem)) if isinstance(meta, dict) else p.stem
    info = meta.get("info", {}) if isinstance(meta, dict) else {}
    return Scenario(name, m, st, goal if goal.shape == (3,) else st, {}, [], info)
