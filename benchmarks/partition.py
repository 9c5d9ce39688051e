"""Benchmark: Algorithm 3.2 (octree partition) and the distance transform (Sect. 3.3.3.1, Fig. 3.4).

Study of Sect. 3.3.3.1: 10 random obstacle maps x 10 explored sets, each for every (mu1, mu3) in
S1 = {(0.35 + 0.05 i, 0.20 + 0.20 i), i = 0..11} and (mu4, mu5) in S2 = {(160 - 12 i, 0.01 + 0.022 i),
i = 0..13}.  Per single call (``jaxguide.goals.partition``: counts table + division rules, after
jit) we report time and partition-count statistics per (mu1, mu3) over S2 and per (mu4, mu5)
over S1, as box plots like Figs. 3.2-3.3; the whole study is also run batched (one counts table
per map, ``vmap`` over the 168 parameter sets).  The office map (Fig. 3.4) at ~63k / 98k / 152k
explored voxels, 10 runs each, with a partition plot.  Peers, in the same process on the same
inputs: the literal recursive NumPy reference (``jaxguide.reference.goals_numpy``, on a subset)
and ``scipy.ndimage.distance_transform_edt`` against ``jaxguide.voxels.distance_transform``.

Prints one JSON line per case; ``--quick`` runs a small version (< 60 s, nothing written); the
full run writes ``benchmarks/results/partition.jsonl`` and PNGs there.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

os.environ.setdefault("JAX_ENABLE_X64", "1")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

jax.config.update("jax_enable_x64", True)

from jaxguide import goals as G  # noqa: E402
from jaxguide import voxels as V  # noqa: E402
from jaxguide.reference.goals_numpy import partition_np  # noqa: E402
from sims import scenarios as S  # noqa: E402

RESULTS = Path(__file__).parent / "results"
S1 = [(0.35 + 0.05 * i, 0.20 + 0.20 * i) for i in range(12)]
S2 = [(160 - 12 * i, 0.01 + 0.022 * i) for i in range(14)]
CHAPTER_P = np.array([0.0002, -0.0116, 0.2317, -2.1865, 10.0547, -22.3011, 36.8072, 220.3555])  # p(tau)
CHAPTER_OFFICE = {"e63k": (213, 3), "e98k": (372, 9), "e152k": (617, 11)}  # mean, std (ms)


def machine() -> str:
    la = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    return (f"{os.cpu_count()}-core {platform.machine()}, jax {jax.__version__}, {jax.default_backend()}, "
            f"float64, shared machine load avg {la:.1f}")


def emit(rows, **row):
    row.setdefault("machine", machine())
    line = json.dumps(row)
    print(line, flush=True)
    rows.append(line)


def timed(f, *a, reps=1):
    ts = []
    for _ in range(reps):
        t = time.perf_counter()
        out = f(*a)
        jax.block_until_ready(out)
        ts.append(time.perf_counter() - t)
    return out, ts


def to_device(m):
    return jax.tree_util.tree_map(jnp.asarray, m)


def one_partition(m, mu):
    return G.partition(m, mu[0], mu[1], int(mu[2]), mu[3])


def study(rows, n_maps, n_sets, s1, s2, quick):
    """Single calls and the batched path over the random maps."""
    maps = [S.random_cubes(seed=k) for k in range(n_maps)]
    m0 = to_device(maps[0].with_explored("sphere0"))
    D = G.depth_for(m0.shape)
    # compile (excluded from the timings, reported separately)
    t0 = time.perf_counter()
    jax.block_until_ready(one_partition(m0, (*s1[0], *s2[0])).leaf)
    compile_single = time.perf_counter() - t0
    mus = np.array([(a, b, c, d) for (a, b) in s1 for (c, d) in s2])
    # the sweep keeps only the partition counts, so XLA drops the per-set leaf masks
    batched = jax.jit(lambda t, *mu: jax.vmap(G.leaves_from_counts, in_axes=(None, 0, 0, 0, 0))(t, *mu).n_partitions)
    mj = [jnp.asarray(mus[:, k]) for k in range(4)]
    t0 = time.perf_counter()
    jax.block_until_ready(batched(G.counts_table(m0, D), *mj))
    compile_batched = time.perf_counter() - t0
    times = np.zeros((n_maps, n_sets, len(s1), len(s2)))
    counts = np.zeros_like(times, dtype=np.int64)
    batch_times = []
    for a, sc in enumerate(maps):
        for b in range(n_sets):
            m = to_device(sc.with_explored(f"sphere{b}"))
            for i, p1 in enumerate(s1):
                for j, p2 in enumerate(s2):
                    out, ts = timed(one_partition, m, (*p1, *p2))
                    times[a, b, i, j] = ts[0] * 1e3
                    counts[a, b, i, j] = int(out.n_partitions)
            t = time.perf_counter()
            nb = np.asarray(batched(G.counts_table(m, D), *mj))
            batch_times.append(time.perf_counter() - t)
            assert (nb.reshape(len(s1), len(s2)) == counts[a, b]).all(), "batched and single calls disagree"
    per_s1 = times.transpose(2, 0, 1, 3).reshape(len(s1), -1)
    per_s2 = times.transpose(3, 0, 1, 2).reshape(len(s2), -1)
    cnt_s1 = counts.transpose(2, 0, 1, 3).reshape(len(s1), -1)
    cnt_s2 = counts.transpose(3, 0, 1, 2).reshape(len(s2), -1)
    for p1, row, crow in zip(s1, per_s1, cnt_s1, strict=True):
        tau = S1.index(p1) + 1
        emit(rows, bench="partition", case=dict(map="random", voxels=int(np.prod(m0.shape)), mu1=round(p1[0], 3),
                                                 mu3=round(p1[1], 3), over="S2", n=int(row.size)),
             ours_ms=float(np.median(row)), ours_mean_ms=float(row.mean()),
             ours_iqr_ms=float(np.subtract(*np.percentile(row, [75, 25]))),
             partitions_mean=float(crow.mean()), partitions_max=int(crow.max()),
             chapter_ms=float(np.polyval(CHAPTER_P, tau)), chapter_note="p(tau) fit, C++ i7-11800H")
    for p2, row, crow in zip(s2, per_s2, cnt_s2, strict=True):
        emit(rows, bench="partition", case=dict(map="random", voxels=int(np.prod(m0.shape)), mu4=int(p2[0]),
                                                 mu5=round(p2[1], 4), over="S1", n=int(row.size)),
             ours_ms=float(np.median(row)), ours_mean_ms=float(row.mean()),
             ours_iqr_ms=float(np.subtract(*np.percentile(row, [75, 25]))),
             partitions_mean=float(crow.mean()), chapter_ms=291.0, chapter_note="~291 ms mean over S2, C++")
    emit(rows, bench="partition_study", case=dict(maps=n_maps, explored_sets=n_sets, param_sets=len(mus),
                                                   partitions=int(times.size)),
         ours_ms=float(np.sum(batch_times) * 1e3), single_calls_total_ms=float(times.sum()),
         per_map_batch_ms=float(np.median(batch_times) * 1e3), compile_single_s=compile_single,
         compile_batched_s=compile_batched, target_ms=30000.0)
    return maps, times, counts, per_s1, per_s2, cnt_s1, cnt_s2


def deepest_vs_reference(rows, maps, counts, s1, s2, reps_ref):
    """Our single call vs the recursive NumPy reference on the setting with the most partitions."""
    a, b, i, j = np.unravel_index(np.argmax(counts), counts.shape)
    mu = (*s1[i], *s2[j])
    m_np = maps[a].with_explored(f"sphere{b}")
    m = to_device(m_np)
    out, ts = timed(one_partition, m, mu, reps=20)
    ref_ts = []
    for _ in range(reps_ref):
        t = time.perf_counter()
        ref = partition_np(m_np.occupied, m_np.explored, m_np.voxel, *mu)
        ref_ts.append(time.perf_counter() - t)
    assert len(ref) == int(out.n_partitions)
    ours, peer = float(np.median(ts) * 1e3), float(np.median(ref_ts) * 1e3)
    emit(rows, bench="partition", case=dict(map="random", voxels=int(np.prod(m.shape)), deepest=True,
                                             mu=[round(float(x), 4) for x in mu], partitions=len(ref)),
         ours_ms=ours, peers_ms={"numpy_recursive": peer}, ratio={"numpy_recursive": peer / ours},
         chapter_ms=291.0, same_partitions=True)
    # a subset of the study for the reference: one map and set, S1 x S2 corners
    sub = [(s1[k], s2[l]) for k in (0, len(s1) - 1) for l in (0, len(s2) - 1)]
    for p1, p2 in sub:
        mu = (*p1, *p2)
        out, ts = timed(one_partition, m, mu, reps=10)
        t = time.perf_counter()
        ref = partition_np(m_np.occupied, m_np.explored, m_np.voxel, *mu)
        peer = (time.perf_counter() - t) * 1e3
        ours = float(np.median(ts) * 1e3)
        emit(rows, bench="partition", case=dict(map="random", voxels=int(np.prod(m.shape)),
                                                 mu=[round(float(x), 4) for x in mu], partitions=len(ref)),
             ours_ms=ours, peers_ms={"numpy_recursive": peer}, ratio={"numpy_recursive": peer / ours},
             same_partitions=len(ref) == int(out.n_partitions))


def distance_transform(rows, maps, reps):
    m_np = maps[0].with_explored("sphere0").replace(explored=np.ones(maps[0].map.shape, bool))
    m = to_device(m_np)
    t0 = time.perf_counter()
    jax.block_until_ready(V.distance_transform(m))
    comp = time.perf_counter() - t0
    out, ts = timed(V.distance_transform, m, reps=reps)
    _, ps = timed(V.distance_transform_np, m_np, reps=reps)
    ref = V.distance_transform_np(m_np)
    ours, peer = float(np.median(ts) * 1e3), float(np.median(ps) * 1e3)
    emit(rows, bench="distance_transform", case=dict(map="random fully explored", shape=list(m.shape),
                                                      voxels=int(np.prod(m.shape)), indices=True),
         ours_ms=ours, peers_ms={"scipy_edt": peer}, ratio={"scipy_edt": peer / ours},
         max_abs_diff=float(np.max(np.abs(np.asarray(out.d2) - ref.d2))), compile_s=comp,
         chapter_note="spec: scipy ~42-52 ms for 300k voxels with indices")


def office(rows, runs, small, plot):
    sc = S.office(small=small)
    mu = (0.90, 1.00, 16, 0.28)
    parts = {}
    for k in ("e63k", "e98k", "e152k"):
        m_np = sc.with_explored(k)
        m = to_device(m_np)
        jax.block_until_ready(one_partition(m, mu).leaf)
        out, ts = timed(one_partition, m, mu, reps=runs)
        t = time.perf_counter()
        ref = partition_np(m_np.occupied, m_np.explored, m_np.voxel, *mu)
        peer = (time.perf_counter() - t) * 1e3
        ours = float(np.median(ts) * 1e3)
        parts[k] = (m_np, G.partition_boxes(out))
        cm, cs = CHAPTER_OFFICE[k]
        emit(rows, bench="partition", case=dict(map="office" + (" small" if small else ""),
                                                 voxels=int(np.prod(m.shape)), n_explored=int(m_np.explored.sum()),
                                                 mu=list(mu), runs=runs, partitions=int(out.n_partitions)),
             ours_ms=ours, ours_std_ms=float(np.std(ts) * 1e3), peers_ms={"numpy_recursive": peer},
             ratio={"numpy_recursive": peer / ours}, chapter_ms=cm, chapter_std_ms=cs,
             chapter_note="C++ on an Intel NUC", same_partitions=len(ref) == int(out.n_partitions))
    if plot:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(3, 3, figsize=(13, 10))
        for r, (k, (m_np, b)) in enumerate(parts.items()):
            boxes = np.stack([b["lo"], b["hi"]], 1)
            S.plot_slices(m_np, z=[0.6, 1.4, 3.6], ax=list(ax[r]), partitions=boxes)
            ax[r, 0].set_ylabel(f"{k}: {int(m_np.explored.sum())} explored\ny (m)")
        fig.suptitle("Office map (Fig. 3.4): occupied black, explored purple, partitions red; mu = (0.9, 1, 16, 0.28)")
        fig.tight_layout()
        fig.savefig(RESULTS / "partition_office.png", dpi=110)
        plt.close(fig)


def box_plots(per_s1, per_s2, cnt_s1, cnt_s2, s1, s2):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(2, 2, figsize=(13, 8))
    ax[0, 0].boxplot(list(per_s1), showfliers=False)
    ax[0, 0].plot(range(1, len(s1) + 1), [np.polyval(CHAPTER_P, S1.index(p) + 1) for p in s1], "r.-",
                  label="chapter p(tau) (C++)")
    ax[0, 0].set_yscale("log")
    ax[0, 0].set_title("time per (mu1, mu3) in S1, over S2 (Fig. 3.2)")
    ax[0, 0].set_ylabel("ms")
    ax[0, 0].legend()
    ax[0, 1].boxplot(list(per_s2), showfliers=False)
    ax[0, 1].axhline(291.0, color="r", label="chapter ~291 ms (C++)")
    ax[0, 1].set_yscale("log")
    ax[0, 1].set_title("time per (mu4, mu5) in S2, over S1 (Fig. 3.3)")
    ax[0, 1].legend()
    ax[1, 0].boxplot(list(cnt_s1), showfliers=False)
    ax[1, 0].set_title("partitions per (mu1, mu3)")
    ax[1, 0].set_yscale("log")
    ax[1, 1].boxplot(list(cnt_s2), showfliers=False)
    ax[1, 1].set_title("partitions per (mu4, mu5)")
    ax[1, 1].set_yscale("log")
    ax[1, 0].set_xticks(range(1, len(s1) + 1), [f"{a:.2f}\n{b:.1f}" for a, b in s1], fontsize=7)
    ax[1, 1].set_xticks(range(1, len(s2) + 1), [f"{a}\n{b:.3f}" for a, b in s2], fontsize=7)
    fig.tight_layout()
    fig.savefig(RESULTS / "partition_boxplots.png", dpi=110)
    plt.close(fig)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="small version (< 60 s), writes nothing")
    args = ap.parse_args(argv)
    rows = []
    if args.quick:
        s1, s2 = [S1[0], S1[5], S1[11]], [S2[0], S2[13]]
        maps, times, counts, *_ = study(rows, 1, 2, s1, s2, True)
        deepest_vs_reference(rows, maps, counts, s1, s2, reps_ref=1)
        distance_transform(rows, maps, reps=3)
        office(rows, runs=3, small=True, plot=False)
        return
    RESULTS.mkdir(parents=True, exist_ok=True)
    maps, times, counts, per_s1, per_s2, cnt_s1, cnt_s2 = study(rows, 10, 10, S1, S2, False)
    box_plots(per_s1, per_s2, cnt_s1, cnt_s2, S1, S2)
    deepest_vs_reference(rows, maps, counts, S1, S2, reps_ref=3)
    distance_transform(rows, maps, reps=10)
    office(rows, runs=10, small=False, plot=True)
    (RESULTS / "partition.jsonl").write_text("\n".join(rows) + "\n")


if __name__ == "__main__":
    main()
