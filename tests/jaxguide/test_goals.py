"""Goal selection: vectorized Algorithm 3.2 vs the recursive reference, Algorithm 3.1 vs NumPy."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxguide import TACTICAL, Status, clearance
from jaxguide import goals as G
from jaxguide.reference.goals_numpy import partition_np, select_goal_np
from jaxguide.voxels import distance_transform, make_map

SHAPES = [(16, 12, 10), (13, 7, 9)]  # one power-of-two-ish, one odd / non-power-of-two


def random_case(rng, shape, voxel=None):
    """A map with cube obstacles and a spherical explored blob, plus random mus."""
    occ = rng.random(shape) < rng.uniform(0.0, 0.25)
    grid = np.stack(np.meshgrid(*[np.arange(s) for s in shape], indexing="ij"), -1)
    c = rng.uniform(0, 1, 3) * np.array(shape)
    rad = rng.uniform(1.5, 0.45 * max(shape))
    exp = np.linalg.norm(grid - c, axis=-1) <= rad
    exp |= rng.random(shape) < rng.uniform(0.0, 0.2)
    voxel = voxel if voxel is not None else (0.2, 0.2, 0.2)
    m = make_map(occ, exp, origin=rng.uniform(-2, 2, 3), voxel=voxel)
    vmax = max(voxel)
    mus = (float(rng.uniform(0.3, 0.97)), float(rng.uniform(0.5 * vmax + 1e-3, 0.8)),
           int(rng.integers(1, 30)), float(rng.uniform(0.0, 0.5)))
    return m, mus


def assert_same_partitions(p, ref):
    b = G.partition_boxes(p)
    assert len(ref) == len(b["lo"]) == int(p.n_partitions)
    for k, r in enumerate(ref):
        assert tuple(b["lo"][k]) == tuple(r[1]) and tuple(b["hi"][k]) == tuple(r[2]), k
        assert (b["level"][k], b["n"][k], b["n_explored"][k], b["n_O"][k]) == (r[0], r[3], r[4], r[5]), k


def assert_tiles(p, shape):
    b = G.partition_boxes(p)
    cover = np.zeros(shape, np.int32)
    for lo, hi in zip(b["lo"], b["hi"], strict=True):
        assert np.all(hi > lo)
        cover[lo[0] : hi[0], lo[1] : hi[1], lo[2] : hi[2]] += 1
    assert (cover == 1).all()  # tile P0 without overlap


def _cases(n, seed):
    rng = np.random.default_rng(seed)
    out = []
    for k in range(n):
        shape = SHAPES[k % len(SHAPES)]
        voxel = (0.2, 0.2, 0.2) if k % 3 else (0.2, 0.3, 0.25)
        out.append(random_case(rng, shape, voxel))
    return out


_CASES = _cases(30, 123)


@pytest.mark.parametrize("k", range(30))
def test_partition_matches_recursive_reference(k):
    m, mus = _CASES[k]
    p = G.partition(m, *mus)
    ref = partition_np(m.occupied, m.explored, m.voxel, *mus)
    assert_same_partitions(p, ref)
    assert_tiles(p, m.shape)
    assert not bool(p.truncated)


@pytest.mark.slow
def test_partition_matches_reference_many():
    for m, mus in _cases(220, 99):
        p = G.partition(m, *mus)
        assert_same_partitions(p, partition_np(m.occupied, m.explored, m.voxel, *mus))
        assert_tiles(p, m.shape)


def test_partition_deep_split_and_depth_for():
    """mu3 at its minimum with everything dividing: the octree reaches single-voxel-thin boxes."""
    shape = (13, 7, 9)
    rng = np.random.default_rng(5)
    occ = rng.random(shape) < 0.5
    m = make_map(occ, rng.random(shape) < 0.3, voxel=0.2)
    mus = (0.95, 0.1 + 1e-6, 1, 0.0)
    p = G.partition(m, *mus)
    ref = partition_np(m.occupied, m.explored, m.voxel, *mus)
    assert_same_partitions(p, ref)
    assert max(r[0] for r in ref) == G.depth_for(shape)
    # a depth from depth_for(mu3_min) is exact for mu3 >= mu3_min, and truncation is reported
    D = G.depth_for(shape, m.voxel, mu3_min=0.4)
    assert D < G.depth_for(shape)
    mus2 = (0.95, 0.4, 1, 0.0)
    assert_same_partitions(G.partition(m, *mus2, max_depth=D), partition_np(m.occupied, m.explored, m.voxel, *mus2))
    assert bool(G.partition(m, *mus, max_depth=1).truncated)


def test_root_rule_and_trivial_cases():
    shape = (8, 8, 8)
    m = make_map(np.zeros(shape, bool), True, voxel=0.2)  # fully explored: root does not divide
    p = G.partition(m, 0.9, 0.3, 1, 0.2)
    assert int(p.n_partitions) == 1
    m = make_map(np.zeros(shape, bool), None, voxel=0.2)  # nothing explored: root divides, children not
    p = G.partition(m, 0.9, 0.3, 1, 0.2)
    assert int(p.n_partitions) == 8 and (G.partition_boxes(p)["level"] == 1).all()


def test_vmap_over_mus_and_maps_shares_one_table():
    cases = _CASES[:6:2]  # same shape SHAPES[0]
    m0 = cases[0][0]
    D = G.depth_for(m0.shape)
    table = G.counts_table(m0, D)
    rng = np.random.default_rng(1)
    mus = np.stack([rng.uniform(0.1, 0.95, 16), rng.uniform(0.11, 1.0, 16), rng.integers(1, 40, 16),
                    rng.uniform(0, 0.4, 16)], 1)
    mus[:, 1] = np.repeat([0.16, 0.45], 8)  # two depths for the single calls (fewer compiles)
    batched = jax.vmap(G.leaves_from_counts, in_axes=(None, 0, 0, 0, 0))(
        table, jnp.asarray(mus[:, 0]), jnp.asarray(mus[:, 1]), jnp.asarray(mus[:, 2]), jnp.asarray(mus[:, 3]))
    for b in range(0, 16, 3):
        single = G.partition(m0, float(mus[b, 0]), float(mus[b, 1]), int(mus[b, 2]), float(mus[b, 3]), max_depth=D)
        auto = G.partition(m0, float(mus[b, 0]), float(mus[b, 1]), int(mus[b, 2]), float(mus[b, 3]))
        assert auto.counts.depth <= D and int(auto.n_partitions) == int(single.n_partitions)
        np.testing.assert_array_equal(np.asarray(G.flat(batched.leaf)[b]), np.asarray(G.flat(single.leaf)))
    maps = jax.tree_util.tree_map(lambda *a: np.stack(a), *[c[0] for c in cases])
    pm = jax.vmap(lambda m: G.partition(m, 0.8, 0.4, 5, 0.1))(maps)
    for b, (m, _) in enumerate(cases):
        single = G.partition(m, 0.8, 0.4, 5, 0.1, max_depth=G.depth_for(m.shape))
        np.testing.assert_array_equal(np.asarray(G.flat(pm.leaf)[b]), np.asarray(G.flat(single.leaf)))


def test_float32_partition():
    m, mus = _CASES[3]
    m32 = m.replace(voxel=np.asarray(m.voxel, np.float32), origin=np.asarray(m.origin, np.float32))
    p = G.partition(m32, jnp.float32(mus[0]), jnp.float32(mus[1]), mus[2], jnp.float32(mus[3]))
    assert_tiles(p, m.shape)


def test_partition_bad_input():
    m, _ = _CASES[0]
    with pytest.raises(ValueError, match="mu1"):
        G.partition(m, 1.0, 1.0, 16, 0.28)
    with pytest.raises(ValueError, match="mu1"):
        G.partition(m, 0.0, 1.0, 16, 0.28)
    with pytest.raises(ValueError, match="mu3"):
        G.partition(m, 0.9, 0.1, 16, 0.28)
    with pytest.raises(ValueError, match="mu4"):
        G.partition(m, 0.9, 1.0, 0, 0.28)
    with pytest.raises(ValueError, match="mu5"):
        G.partition(m, 0.9, 1.0, 16, 1.0)
    with pytest.raises(ValueError, match="explored"):
        G.partition(m.replace(explored=np.zeros((3, 3, 3), bool)), 0.9, 1.0, 16, 0.28)
    with pytest.raises(ValueError, match="origin"):
        G.partition(m.replace(origin=np.array([0.0, np.nan, 0.0])), 0.9, 1.0, 16, 0.28)


# ----------------------------------------------------------------------------------------------
# Algorithm 3.1


def _params(mu1, mu2, mu3=0.3, mu4=4, mu5=0.2):
    return TACTICAL.replace(mu1=mu1, mu2=mu2, mu3=mu3, mu4=np.int32(mu4), mu5=mu5)


def _room(rng, shape=(24, 20, 14), wall=True):
    occ = np.zeros(shape, bool)
    occ[0], occ[-1], occ[:, 0], occ[:, -1], occ[:, :, 0], occ[:, :, -1] = (True,) * 6
    for _ in range(4):
        c = rng.integers(3, np.array(shape) - 5)
        occ[c[0] : c[0] + 3, c[1] : c[1] + 3, : c[2] + 3] = True
    if wall:  # a wall with a gap, so some regions are reachable only around it
        occ[12, :, :] = True
        occ[12, 8:13, 4:10] = False
    grid = np.stack(np.meshgrid(*[np.arange(s) for s in shape], indexing="ij"), -1)
    exp = np.linalg.norm(grid - [5, 10, 7], axis=-1) <= rng.uniform(5, 9)
    return make_map(occ, exp, origin=(0.0, 0.0, 0.0), voxel=0.2)


def _compare_goal(m, r, v, prm):
    goal = G.select_goal(m, r, v, prm)
    g = prm.guidance
    parts = partition_np(m.occupied, m.explored, m.voxel, float(g.mu1), float(g.mu3), int(g.mu4), float(g.mu5))
    free = np.asarray(distance_transform(m).d2) > clearance(prm)
    ref = select_goal_np(m.occupied, m.explored, m.origin, m.voxel, parts, r, v, float(g.mu1), float(g.mu2), free)
    leaf_idx = G.partition_boxes(goal.part)["index"]
    pos = {int(i): k for k, i in enumerate(leaf_idx)}  # node index -> reference list position
    if ref["status"] == "mapped":
        assert goal.status & Status.MAPPED
        return goal, ref
    assert pos[goal.prox] == ref["prox"] and pos[goal.max] == ref["max"]
    np.testing.assert_allclose(goal.blend, ref["blend"], atol=1e-12)
    if ref["status"] == "ok":
        assert goal.status & Status.SOLVED
        assert pos[goal.partition] == ref["chosen"]
        np.testing.assert_allclose(goal.point, ref["goal"], atol=1e-12)
    else:
        assert goal.status & Status.NO_REACHABLE_GOAL
    return goal, ref


@pytest.mark.parametrize("seed", range(6))
def test_select_goal_matches_numpy(seed):
    rng = np.random.default_rng(seed)
    m = _room(rng)
    r = np.array([1.0, 2.0, 1.4])
    v = rng.normal(size=3) * (0.0 if seed == 0 else 0.5)
    prm = _params(float(rng.uniform(0.4, 0.95)), float(rng.uniform(0, 1)))
    goal, ref = _compare_goal(m, r, v, prm)
    assert ref["status"] == "ok"


def test_mu2_selects_pmax_and_pprox():
    rng = np.random.default_rng(11)
    m = _room(rng, wall=False)
    r, v = np.array([1.0, 2.0, 1.4]), np.array([0.3, 0.1, 0.0])
    g0, _ = _compare_goal(m, r, v, _params(0.8, 0.0))
    g1, _ = _compare_goal(m, r, v, _params(0.8, 1.0))
    assert g0.partition == g0.max and g1.partition == g1.prox
    assert g0.prox != g0.max  # the two choices differ on this map


def test_ahead_rule():
    """P_prox is the nearest partition ahead of the UAV; flying the other way changes it."""
    rng = np.random.default_rng(2)
    m = _room(rng, wall=False)
    r = np.array([2.4, 2.0, 1.4])
    ga, _ = _compare_goal(m, r, np.array([1.0, 0.0, 0.0]), _params(0.8, 1.0))
    gb, _ = _compare_goal(m, r, np.array([-1.0, 0.0, 0.0]), _params(0.8, 1.0))
    gc, _ = _compare_goal(m, r, np.array([0.0, 0.0, 0.0]), _params(0.8, 1.0))
    lo, hi, _ = G.node_boxes(m.shape, G.depth_for(m.shape))
    bx = m.origin[0] + (lo[ga.prox, 0] + hi[ga.prox, 0] - 1) / 2 * 0.2
    assert bx >= r[0]
    assert ga.prox != gb.prox or gc.prox == ga.prox


def test_mapped_and_unreachable():
    rng = np.random.default_rng(3)
    m = _room(rng)
    full = m.replace(explored=np.ones(m.shape, bool))
    goal = G.select_goal(full, np.array([1.0, 2.0, 1.4]), np.zeros(3), _params(0.9, 0.5))
    assert goal.status == Status.MAPPED and goal.partition == -1 and np.isnan(goal.point).all()
    # seal the UAV into the explored west part: every qualifying partition is east of the wall
    occ = m.occupied.copy()
    occ[12] = True
    exp = np.zeros(m.shape, bool)
    exp[:13] = True
    sealed = m.replace(occupied=occ, explored=exp)
    goal, ref = _compare_goal(sealed, np.array([1.0, 2.0, 1.4]), np.zeros(3), _params(0.9, 0.5, mu3=0.6))
    assert ref["status"] == "unreachable" and goal.status & Status.NO_REACHABLE_GOAL
    assert goal.tried == goal.n_qualifying > 1


def test_greedy_reachable_matches_labels(rng):
    from scipy import ndimage

    free = rng.random((12, 10, 8)) < 0.55
    lab, _ = ndimage.label(free, structure=np.ones((3, 3, 3)))
    pts = np.argwhere(free)
    for _ in range(30):
        a, b = pts[rng.integers(len(pts), size=2)]
        found, vis = G.greedy_reachable(free, a, b, (0.2, 0.2, 0.2))
        assert found == (lab[tuple(a)] == lab[tuple(b)])
        if not found:
            np.testing.assert_array_equal(vis, lab == lab[tuple(a)])


def test_select_goal_bad_input():
    rng = np.random.default_rng(4)
    m = _room(rng)
    with pytest.raises(ValueError, match="mu1"):
        G.select_goal(m, np.ones(3), np.zeros(3), _params(1.2, 0.5))
    with pytest.raises(ValueError, match="mu2"):
        G.select_goal(m, np.ones(3), np.zeros(3), _params(0.9, 1.5))
    with pytest.raises(ValueError, match="r and v"):
        G.select_goal(m, np.array([np.nan, 0, 0]), np.zeros(3), _params(0.9, 0.5))
