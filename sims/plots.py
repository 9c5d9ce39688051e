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


# ----------------------------------------------------------------------------------------------
# the coverage mission (Figs. 3.18-3.19)


def _floors(occ: np.ndarray):
    """z indices of horizontal slabs: interior layers that are mostly occupied (floor / ceiling slabs)."""
    frac = occ[1:-1, 1:-1].mean(axis=(0, 1))
    return [k for k in range(1, occ.shape[2] - 1) if frac[k] > 0.6]


def mission_top_view(arrays: dict, ax=None, explored=None, upto=None):
    """Top view like Figs. 3.18-3.19: a filled contour of the explored fraction of each (x, y) column,
    obstacle outlines (occupied at 1 m above each floor), the trajectory, the start and the goal points.

    Args:
        arrays: :attr:`sims.mission.Mission.arrays` (or mission.npz loaded).
        ax: a matplotlib Axes (or None: a new figure).
        explored: bool[nx, ny, nz] to show instead of the final set (animation frames).
        upto: draw the trajectory up to this time (s).
    """
    plt = _mpl()
    occ = np.asarray(arrays["occupied"], bool)
    exp = np.asarray(arrays["explored"] if explored is None else explored, bool)
    org, vox = np.asarray(arrays["origin"], float), np.asarray(arrays["voxel"], float)
    if ax is None:
        _, ax = plt.subplots(figsize=(6.4, 5.6))
    X = org[0] + vox[0] * np.arange(occ.shape[0])
    Y = org[1] + vox[1] * np.arange(occ.shape[1])
    frac = exp.mean(axis=2)
    cs = ax.contourf(X, Y, frac.T, levels=np.linspace(0, 1, 11), cmap="spring")
    slabs = _floors(occ)
    levels = [0] + slabs
    for k0 in levels:
        k = min(k0 + int(round(1.0 / vox[2])), occ.shape[2] - 2)
        ax.contour(X, Y, occ[:, :, k].T.astype(float), levels=[0.5], colors="k", linewidths=0.8)
    x, t = np.asarray(arrays["x"]), np.asarray(arrays["t"])
    if upto is not None:
        x = x[t <= upto]
    if len(x):
        ax.plot(x[:, 0], x[:, 1], "r-", lw=1.0, label="UAV")
    st = np.asarray(arrays["start"])
    ax.plot(st[0], st[1], "g*", ms=12, label="start")
    g = np.asarray(arrays["goals"]).reshape(-1, 3)
    if upto is not None and len(g):
        g = g[np.asarray(arrays["goal_t"]) <= upto]
    if len(g):
        ax.plot(g[:, 0], g[:, 1], "b^", ms=6, label="goal points")
        ax.plot(g[-1, 0], g[-1, 1], "b*", ms=12)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_aspect("equal")
    ax.legend(loc="upper left", fontsize=7)
    return ax, cs


def mission_plots(arrays: dict, out_dir, animate: bool = False, frames: int = 40) -> list[pathlib.Path]:
    """Write ``mission_top.png`` (top view) and ``mission_time.png`` (explored fraction, speed and distance
    to O over time); with ``animate`` also ``mission_top.gif`` (needs per-chunk explored sets:
    ``arrays["explored_hist"]`` bool[C, nx, ny, nz] and ``explored_hist_t`` f[C] s).  Returns the paths written."""
    plt = _mpl()
    out = pathlib.Path(out_dir)
    written = []
    fig, ax = plt.subplots(figsize=(6.4, 5.6))
    _, cs = mission_top_view(arrays, ax)
    fig.colorbar(cs, ax=ax, label="explored fraction of the column")
    fig.tight_layout()
    fig.savefig(out / "mission_top.png", dpi=120)
    plt.close(fig)
    written.append(out / "mission_top.png")
    t, x = np.asarray(arrays["t"]), np.asarray(arrays["x"])
    obs = np.asarray(arrays["observable"], bool)
    fig, axs = plt.subplots(3, 1, figsize=(7, 6.4), sharex=True)
    axs[0].plot(arrays["explored_t"], 100 * np.asarray(arrays["explored_n"]) / max(obs.sum(), 1))
    axs[0].set_ylabel("explored / observable (%)")
    if len(x):
        axs[1].plot(t, np.linalg.norm(x[:, 6:9], axis=1), lw=0.8)
        axs[2].plot(t, arrays["d_O"], lw=0.8)
    axs[1].set_ylabel("speed (m/s)")
    axs[2].set_ylabel("distance to O (m)")
    axs[2].set_xlabel("t (s)")
    for gt in np.asarray(arrays["goal_t"]):
        for a in axs:
            a.axvline(gt, color="0.8", lw=0.6, zorder=0)
    fig.tight_layout()
    fig.savefig(out / "mission_time.png", dpi=120)
    plt.close(fig)
    written.append(out / "mission_time.png")
    if animate and "explored_hist" in arrays:
        from matplotlib.animation import FuncAnimation, PillowWriter

        hist, ht = np.asarray(arrays["explored_hist"]), np.asarray(arrays["explored_hist_t"])
        sel = np.unique(np.linspace(0, len(hist) - 1, min(frames, len(hist))).astype(int))
        fig, ax = plt.subplots(figsize=(6.4, 5.6))

        def draw(i):
            ax.clear()
            mission_top_view(arrays, ax, explored=hist[sel[i]], upto=ht[sel[i]])
            ax.set_title(f"t = {ht[sel[i]]:.1f} s")

        anim = FuncAnimation(fig, draw, frames=len(sel))
        anim.save(out / "mission_top.gif", writer=PillowWriter(fps=5))
        plt.close(fig)
        written.append(out / "mission_top.gif")
    return written
