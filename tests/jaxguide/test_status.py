"""Status bits: every bit classified once, ``ok`` on ints and (batched) arrays."""

import jax
import jax.numpy as jnp
import numpy as np

from jaxguide.status import ADVISORY, FAILURE, Status, describe, failures, ok


def test_every_bit_classified_exactly_once():
    for b in Status:
        if b is Status.SOLVED:
            continue
        assert bool(b & FAILURE) != bool(b & ADVISORY), b.name


def test_ok_on_ints():
    assert ok(int(Status.SOLVED))
    assert ok(int(Status.SOLVED | Status.TERMINAL_SOFTENED | Status.PENALTY_SATURATED))
    assert not ok(0)
    assert not ok(int(Status.SOLVED | Status.PRIMAL_INFEASIBLE))  # converged relaxation, hard rows violated
    assert not ok(int(Status.TERMINAL_SOFTENED))  # advisory alone is not a solution
    for b in Status:
        if b & FAILURE:
            assert not ok(int(Status.SOLVED | b)), b.name
    assert failures(int(Status.SOLVED | Status.MAX_ITERATIONS | Status.H_TRUNCATED)) == ["MAX_ITERATIONS"]
    assert describe(int(Status.SOLVED | Status.NONCONVEX)) == "SOLVED|NONCONVEX"


def test_ok_on_traced_batched_arrays():
    s = jnp.array([Status.SOLVED, Status.SOLVED | Status.BREAKDOWN, Status.SOLVED | Status.CLAMPED, 0], jnp.int32)
    expect = np.array([True, False, True, False])
    np.testing.assert_array_equal(np.asarray(jax.jit(ok)(s)), expect)
    np.testing.assert_array_equal(np.asarray(jax.vmap(ok)(s)), expect)
