"""A*'s heuristic (3D octile / Manhattan, Euclidean fallback) and its bucketed frontier (issue 20).

Every check is against an independent computation: lattice distances by scipy's Dijkstra on the
lattice itself, optimal costs by scipy's Dijkstra on the reference graph, the exact key ties of a
hand-built map by exact binary arithmetic.
"""

import importlib
import itertools

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy import ndimage, sparse
from scipy.sparse.csgraph import dijkstra as cs_dijkstra

import jaxguide
from jaxguide.planning import astar, build_grid, resolve_endpoints
from jaxguide.planning.graph import neighbour_offsets
from jaxguide.reference import planning_numpy as ref

A = importlib.import_module("jaxguide.planning.astar")  # the module (the package's ``astar`` is the function)
PRESETS = {"tactical": jaxguide.TACTICAL, "reckless": jaxguide.RECKLESS}
RTOL = 1e-12


def _grid(d2, vox, p, conn=None, O=None):
    O = np.zeros(d2.shape, bool) if O is None else O
    return build_grid(d2, O, np.asarray(vox, float), np.zeros(3), p, conn)


def _lattice_distances(conn, vox, r=4):
    """Shortest lattice-path lengths (m) from the centre of a (2r+1)^3 box, by scipy's Dijkstra."""
    n = 2 * r + 1
    idx = np.array(list(itertools.product(range(n), repeat=3)))
    lin = np.ravel_multi_index(idx.T, (n, n, n))
    rows, cols, vals = [], [], []
    for o in neighbour_offsets(conn):
        j = idx + o
        ok = np.all((j >= 0) & (j < n), axis=1)
        rows.append(lin[ok])
        cols.append(np.ravel_multi_index(j[ok].T, (n, n, n)))
        vals.append(np.full(ok.sum(), np.linalg.norm(o * vox)))
    G = sparse.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(n**3,) * 2)
    D = cs_dijkstra(G, indices=int(np.ravel_multi_index((r, r, r), (n, n, n))))
    return idx - r, D


@pytest.mark.parametrize("conn, vox, mode", [(26, (0.2, 0.2, 0.2), A.H_OCTILE), (6, (0.2, 0.25, 0.3), A.H_MANHATTAN),
                                             (6, (0.2, 0.2, 0.2), A.H_MANHATTAN)])
def test_lattice_heuristic_is_the_lattice_distance(conn, vox, mode):
    """h / mu8 equals the shortest lattice path length (so it is consistent and admissible)."""
    vox = np.asarray(vox, float)
    d2 = np.full((5, 5, 5), np.inf)
    assert A.heuristic_mode(_grid(d2, vox, jaxguide.TACTICAL, conn)) == mode
    rel, D = _lattice_distances(conn, vox)
    h = np.array([A._h(mode, *map(int, d), *vox, 1.0) for d in rel])
    np.testing.assert_allclose(h, D, rtol=1e-12, atol=1e-15)
    assert np.all(h >= np.linalg.norm(rel * vox, axis=1) - 1e-12)  # never weaker than (3.4)


@pytest.mark.parametrize("conn, vox", [(26, (0.2, 0.25, 0.3)), (18, (0.2, 0.2, 0.2)), (18, (0.2, 0.25, 0.3))])
def test_heuristic_falls_back_to_euclidean(conn, vox):
    """26-connectivity with non-cubic voxels and 18-connectivity keep the Euclidean (3.4)."""
    grid = _grid(np.full((5, 5, 5), np.inf), vox, jaxguide.TACTICAL, conn)
    assert A.heuristic_mode(grid) == A.H_EUCLID
    assert A._h(A.H_EUCLID, 3, -2, 1, *map(float, vox), 0.5) == pytest.approx(
        0.5 * np.linalg.norm(np.array([3, -2, 1]) * vox), rel=1e-15)


@settings(max_examples=200, deadline=None)
@given(r=st.tuples(*[st.integers(-40, 40)] * 3), conn=st.sampled_from([6, 18, 26]), cubic=st.booleans(),
       preset=st.sampled_from(sorted(PRESETS)), bias=st.sampled_from(["both", "up", "down"]))
def test_heuristic_consistent_on_every_offset(r, conn, cubic, preset, bias):
    """h(u) <= c(u, v) + h(v) on every offset, with the cheapest edge (kappa = mu8) and both metrics."""
    p = PRESETS[preset]
    vox = (0.2, 0.2, 0.2) if cubic else (0.2, 0.25, 0.3)
    grid = build_grid(np.full((5, 5, 5), np.inf), np.zeros((5, 5, 5), bool), np.asarray(vox), np.zeros(3), p,
                      conn, None, bias)
    mode, mu8 = A.heuristic_mode(grid), grid.mu[2]
    hu = A._h(mode, *r, *vox, mu8)
    for k, o in enumerate(grid.ioffs):
        hv = A._h(mode, *(int(a) + int(b) for a, b in zip(r, o, strict=True)), *vox, mu8)
        for length in (grid.L[k], grid.LD[k]):
            assert hu <= mu8 * length + hv + 1e-12 * max(hu, 1.0)


def _tie_map(n):
    """A (n+1) x (n+1) plane of voxels at exactly the kappa minimum (w = mu8 = 0.5), 0.25 m voxels.

    With 6-connectivity every plane voxel lies on an optimal staircase from (1, 1) to (n+1, n+1):
    f = g + h = 0.125 * 2n exactly (binary fractions), so all (n+1)^2 of them tie in f.
    """
    p = jaxguide.TACTICAL.replace(mu6=0.5, mu7=1.5, mu8=0.5)  # kappa(1.0) = mu8 exactly
    d2 = np.full((n + 3, n + 3, 3), 10.0)  # kappa = 1 off the plane
    d2[1:n + 2, 1:n + 2, 1] = 1.0
    return p, d2, np.full(3, 0.25)


@pytest.mark.parametrize("n", [6, 20])
def test_exact_f_ties_pop_the_smaller_h_first(n):
    """Equal-f nodes pop smaller h (deeper) first: one staircase is expanded, not the tied square."""
    p, d2, vox = _tie_map(n)
    grid = _grid(d2, vox, p, 6)
    assert grid.mu[2] == 0.5 and np.all(grid.w.reshape(grid.pshape)[2:n + 3, 2:n + 3, 2] == 0.5)
    s, t, _ = resolve_endpoints(grid, np.array([1, 1, 1]) * 0.25, np.array([n + 1, n + 1, 1]) * 0.25)
    cost, lins, expanded, _ = A.search(grid, s, t)
    assert cost == 0.125 * 2 * n
    assert len(lins) == 2 * n + 1
    assert expanded == 2 * n  # a (f)-only order would expand up to (n + 1)^2 tied nodes
    for width in (1e-3, 1.0, 100.0):  # ties inside one bucket whatever its width
        assert A.search(grid, s, t, width=width)[2] == 2 * n


def _random_case(seed, density, cubic, conn, preset):
    rng = np.random.default_rng(seed)
    vox = np.full(3, 0.2) if cubic else np.array([0.2, 0.25, 0.3])
    shape = (14, 10, 8)
    O = rng.random(shape) < density
    d2 = ndimage.distance_transform_edt(~O, sampling=vox) if O.any() else np.full(shape, np.inf)
    p = PRESETS[preset]
    mem = np.argwhere(d2 > jaxguide.clearance(p))
    if len(mem) < 2:
        return None
    s, t = (mem[i] for i in rng.choice(len(mem), 2, replace=False))
    g = p.guidance
    mus = (float(g.mu6), float(g.mu7), float(g.mu8))
    Amat = ref.csgraph_matrix(d2, vox, jaxguide.clearance(p), *mus, conn, None, float(g.M), "both", float(g.M1))
    want = cs_dijkstra(Amat, indices=np.ravel_multi_index(tuple(s), shape))[np.ravel_multi_index(tuple(t), shape)]
    return p, d2, O, vox, s, t, want


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 10_000), density=st.floats(0.0, 0.08), cubic=st.booleans(),
       conn=st.sampled_from([6, 18, 26]), preset=st.sampled_from(sorted(PRESETS)),
       width=st.sampled_from([1e-3, 0.05, 0.2, 1.0, 30.0]), buckets=st.sampled_from([None, 2, 4]))
def test_bucketed_search_equals_scipy(seed, density, cubic, conn, preset, width, buckets):
    """Any bucket width or (tiny) bucket count, entries of later laps included: the optimal cost."""
    case = _random_case(seed, density, cubic, conn, preset)
    if case is None:
        return
    p, d2, O, vox, s, t, want = case
    grid = _grid(d2, vox, p, conn, O)
    si, ti, _ = resolve_endpoints(grid, s * vox, t * vox)
    cost, lins, expanded, _ = A.search(grid, si, ti, width=width, buckets=buckets)
    if not np.isfinite(want):
        assert not np.isfinite(cost)
        return
    assert cost == pytest.approx(want, rel=RTOL)
    path = astar(d2, s * vox, t * vox, p, voxel=vox, connectivity=conn)
    assert path.cost == pytest.approx(want, rel=RTOL)
    assert expanded == path.expanded  # the same (f, h) order whatever the buckets (no exact double ties here)


def test_compactions_keep_the_result():
    """A heap / pool too small for the dead entries is compacted in place; too small for the live ones fails."""
    case = _random_case(3, 0.05, True, 26, "tactical")
    p, d2, O, vox, s, t, want = case
    grid = _grid(d2, vox, p, 26, O)
    si, ti, _ = resolve_endpoints(grid, s * vox, t * vox)
    full = A.search(grid, si, ti)
    assert full[3] == 0 and full[0] == pytest.approx(want, rel=RTOL)
    seen_fail = seen_compact = False
    for cap in range(2, 400):
        cost, lins, expanded, comp = A.search(grid, si, ti, capacity=cap)
        if expanded < 0:
            seen_fail = True
            continue
        assert cost == full[0] and np.array_equal(lins, full[1]) and expanded == full[2]
        seen_compact |= comp > 0
        if comp == 0:
            break
    assert seen_fail and seen_compact


def test_bucket_count_must_be_a_power_of_two():
    grid = _grid(np.full((4, 4, 4), np.inf), np.full(3, 0.2), jaxguide.TACTICAL)
    with pytest.raises(ValueError, match="power of two"):
        A.search(grid, 0, 1, buckets=3)
