"""Plots of flights: a 3-D view of the map, path and trajectory, and time plots of attitude and thrusts."""

from __future__ import annotations

import pathlib

import numpy as np

from jaxguide import voxels


def _mpl():
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    return plt


def obstacle_points_near(vm: voxels.VoxelMap, pts, radius=3.0, max_points=6000, seed=0):
    """Centres of O voxels within ``radius`` of a polyline's points (subsampled for plotting)."""
    from scipy.spatial import cKDTree

    idx = np.argwhere(np.asarray(voxels.obstacles(vm)))
    centres = np.asarray(vm.origin) + idx * np.asarray(vm.voxel)
    if len(centres) == 0:
        return centres
    tree = cKDTree(pts[:: max(1, len(pts) // 400)])
    d, _ = tree.query(centres)
    near = centres[d <= radius]
    if len(near) > max_points:
        near = near[np.random.default_rng(seed).choice(len(near), max_points, replace=False)]
    return near


def flight_plots(vm: voxels.VoxelMap, traj: dict, out_dir) -> list[pathlib.Path]:
    """Write ``flight_3d.png`` and ``flight_time.png`` into out_dir; returns their paths."""
    plt = _mpl()
    out = pathlib.Path(out_dir)
    x, T, t, path = traj["x"], traj["thrust"], traj["t"], traj["path"]
    files = []
    fig = plt.figure(figsize=(9, 6))
    ax = fig.add_subplot(projection="3d")
    obs = obstacle_points_near(vm, np.concatenate([path, x[:, 0:3]]))
    if len(obs):
        # one mid grey: a colormap on z made the floor (z = 0) white, i.e. invisible
        ax.scatter(obs[:, 0], obs[:, 1], obs[:, 2], s=2, color="0.45", alpha=0.3, label="obstacles (O)")
    ax.plot(path[:, 0], path[:, 1], path[:, 2], "b.-", ms=2, lw=0.8, label="LPA* path")
    ax.plot(x[:, 0], x[:, 1], x[:, 2], "r-", lw=1.5, label="MJX trajectory")
    ax.scatter(*traj["start"], c="g", s=40, label="start")
    ax.scatter(*traj["goal"], c="m", s=60, marker="*", label="goal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_zlabel("z [m]")
    ax.legend(loc="upper left", fontsize=8)
    lo = np.minimum(path.min(0), x[:, :3].min(0)) - 1
    hi = np.maximum(path.max(0), x[:, :3].max(0)) + 1
    ax.set_box_aspect(hi - lo)
    fig.tight_layout()
    f = out / "flight_3d.png"
    fig.savefig(f, dpi=110)
    plt.close(fig)
    files.append(f)

    fig, ax = plt.subplots(3, 1, figsize=(9, 7), sharex=True)
    ax[0].plot(t, np.degrees(x[:, 3]), label="roll")
    ax[0].plot(t, np.degrees(x[:, 4]), label="pitch")
    ax[0].set_ylabel("angle [deg]")
    ax[0].legend()
    ax[1].plot(t, np.linalg.norm(x[:, 6:9], axis=1), "k")
    ax[1].set_ylabel("speed [m/s]")
    for p in range(4):
        ax[2].plot(t, T[:, p], lw=0.8, label=f"T{p + 1}")
    ax[2].set_ylabel("rotor thrust [N]")
    ax[2].set_xlabel("t [s]")
    ax[2].legend(ncol=4, fontsize=8)
    fig.tight_layout()
    f = out / "flight_time.png"
    fig.savefig(f, dpi=110)
    plt.close(fig)
    files.append(f)
    return files
