"""The MPC object's state (jaxguide.MPC): one tree structure before and after a step, the warm-start shift
(shift_warm) against a NumPy reference, and the settings' checks.  No QP is compiled here: the structure is
read with jax.eval_shape (tracing only)."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxguide as jg
from jaxguide import mpc
from jaxguide.corridors import box_polytope

P = jg.TACTICAL
G = P.guidance
N, NU_S, N_T = G.horizon, G.nu_s, G.n_t


def _reference(i=3):
    wp = np.array([[0.2 * k, 0.0, 1.0] for k in range(NU_S + 2)])
    return mpc.MPCReference(i=np.int32(i), waypoints=wp, waypoint_mask=np.ones(NU_S + 2, bool),
                            r_O=wp[:NU_S] + [0.0, 1.0, 0.0], r_O_mask=np.ones(NU_S, bool), d_term=np.float64(1.0),
                            psi_f=np.float64(0.0))


def _chi0():
    c = np.zeros(14)
    c[0:3] = [0.05, 0.0, 1.0]
    return c


def test_state_tree_structure_is_fixed():
    """MPCState has the same tree structure, shapes and dtypes before and after a step (scan/jit/vmap carry)."""
    m = jg.MPC()
    s0 = m.init(P)
    poly = box_polytope(np.array([-1.0, -1.0, 0.0]), np.array([2.0, 1.0, 2.0]), G.n_az * G.n_el)
    out, s1 = jax.eval_shape(lambda s: m.step(s, _chi0(), _reference(), poly, P), s0)
    a, b = jax.tree_util.tree_structure(s0), jax.tree_util.tree_structure(s1)
    assert a == b, (a, b)
    for x, y in zip(jax.tree_util.tree_leaves(s0), jax.tree_util.tree_leaves(s1), strict=True):
        assert (x.shape, x.dtype) == (y.shape, y.dtype)
    assert out.lam0.shape == (4,) and out.qp.x.shape == (N + 1, 14)
    assert not bool(s0.has_warm) and int(s0.i) == -1


def test_state_size_mismatch_is_named():
    m = jg.MPC()
    poly = box_polytope(np.zeros(3), np.ones(3), 16)
    with pytest.raises(mpc.MPCInputError, match="n_planes"):
        m.step(m.init(P), _chi0(), _reference(), poly, P)  # the state was made for n_az n_el = 32 planes


@pytest.mark.parametrize("kw, frag", [(dict(max_iter=0), "max_iter"), (dict(max_iter=2.5), "max_iter"),
                                      (dict(tol=-1.0), "tol"), (dict(adjoint="fd"), "adjoint"),
                                      (dict(products="x"), "products"), (dict(warm_start=1), "warm_start"),
                                      (dict(warm_floor=0.5), "warm_floor"), (dict(products="last"), None),
                                      (dict(batch_compact=1), "batch_compact"), (dict(batch_chunk=0), "batch_chunk"),
                                      (dict(batch_chunk=True), "batch_chunk")])
def test_settings_checked(kw, frag):
    if frag is None:  # accepted
        assert jg.MPC(**kw) == jg.MPC(**kw)
        return
    with pytest.raises(ValueError, match=frag):
        jg.MPC(**kw)


def test_batched_settings_reach_the_solver(monkeypatch):
    """products, batch_compact and batch_chunk are passed to qp.solve as given (cold and warm paths)."""
    seen = []
    monkeypatch.setattr(mpc.controller.qp, "solve", lambda prob, **kw: seen.append(kw))
    g = P.guidance
    for ws in (False, True):
        m = jg.MPC(products="auto", batch_compact=True, batch_chunk=64, warm_start=ws)
        m._solve(None, None, True, g)
    assert len(seen) == 2
    for kw in seen:
        assert (kw["products"], kw["batch_compact"], kw["batch_chunk"]) == ("auto", True, 64)


def test_equal_settings_hash_equal():
    assert jg.MPC() == jg.MPC() and hash(jg.MPC(max_iter=7)) == hash(jg.MPC(max_iter=7))
    assert jg.MPC(warm_start=False) != jg.MPC()


def _state_with(i_prev, r_ref, psi_ref, m_rows):
    rng = np.random.default_rng(i_prev + 7)
    s = jg.MPC().init(P)
    w = mpc.WarmStart(*(jnp.asarray(rng.normal(size=a.shape)) for a in s.warm))
    assert w.t.shape == (N + 1, m_rows)
    return dataclasses.replace(s, warm=w, has_warm=jnp.asarray(True), i=jnp.int32(i_prev), r_ref=jnp.asarray(r_ref),
                               psi_ref=jnp.asarray(psi_ref))


@pytest.mark.parametrize("i_prev, i, shift", [(2, 3, 0), (N_T - 1, 0, N_T), (0, 0, 1), (-1, 0, 0), (5, 2, 4)])
def test_shift_warm_matches_numpy(i_prev, i, shift):
    """New stage j takes old stage j + i_prev + 1 - i (clipped to the horizon, the tail padded with the last
    stage); positions and yaw move to the new origin, the other coordinates and the duals are unchanged."""
    m_rows = mpc.n_rows(P, G.n_az * G.n_el)
    r_old, r_new, psi_old, psi_new = np.array([1.0, 2.0, 3.0]), np.array([1.3, 1.9, 3.4]), 0.4, -0.2
    s = _state_with(i_prev, r_old, psi_old, m_rows)
    w = mpc.shift_warm(s, jnp.int32(i), jnp.asarray(r_new), jnp.asarray(psi_new))
    jx = np.minimum(np.arange(N + 1) + shift, N)
    ju = np.minimum(np.arange(N) + shift, N - 1)
    old = jax.tree_util.tree_map(np.asarray, s.warm)
    x = old.x[jx].copy()
    x[:, 0:3] += r_old - r_new
    x[:, 12] += psi_old - psi_new
    np.testing.assert_allclose(np.asarray(w.x), x, rtol=0, atol=1e-15)
    np.testing.assert_array_equal(np.asarray(w.u), old.u[ju])
    for name in ("t", "y", "z"):
        np.testing.assert_array_equal(np.asarray(getattr(w, name)), getattr(old, name)[jx], err_msg=name)
    np.testing.assert_array_equal(np.asarray(w.tT), old.tT)
    np.testing.assert_array_equal(np.asarray(w.zT), old.zT)
    # the error coordinates round-trip: the world-frame prediction is unchanged by the re-expression
    np.testing.assert_allclose(np.asarray(w.x)[:, 0:3] + r_new, old.x[jx, 0:3] + r_old, atol=1e-14)


@pytest.mark.slow  # one MPC compile
def test_warm_start_only_after_an_ok_step():
    """The next state carries a warm start only after an ok step: a start outside its polytope (PRIMAL_INFEASIBLE)
    clears it, so the following solve starts cold; an ok step sets it (one vmapped program, two members)."""
    m = jg.MPC()
    n_p = G.n_az * G.n_el
    inside = box_polytope(np.array([-1.0, -1.0, 0.0]), np.array([2.0, 1.0, 2.0]), n_p)
    outside = box_polytope(np.array([1.0, -1.0, 0.0]), np.array([2.0, 1.0, 2.0]), n_p)  # x >= 1 m: chi0 is out
    polys = jax.tree_util.tree_map(lambda a, b: jnp.stack([jnp.asarray(a), jnp.asarray(b)]), inside, outside)
    s0 = m.init(P)
    step = jax.jit(jax.vmap(lambda poly: m.step(s0, jnp.asarray(_chi0()), _reference(), poly, P)))
    out, s1 = step(polys)
    st = np.asarray(out.status)
    assert jg.ok(int(st[0])) and not jg.ok(int(st[1])) and int(st[1]) & int(jg.Status.START_OUTSIDE_POLYTOPE)
    np.testing.assert_array_equal(np.asarray(s1.has_warm), [True, False])
    assert not np.any(np.asarray(out.warm_started))  # the first step is cold for both
