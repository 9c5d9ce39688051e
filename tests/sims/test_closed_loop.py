"""The closed loop (sims.closed_loop): references, hover, tracking, thrust limits, batching, divergence,
gradients; the linear controller (jaxguide.control.Linear) in the default run, the MPC in slow tests.

Compile budget: one MJX chunk (L_MAX waypoints, CHUNK MPC steps) shared by every MJX test, one
rigid-body chunk, one batched rigid-body chunk and one gradient; the runs loop over chunks in Python.
"""

import math
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxguide as jg
from jaxguide.control import Command, Linear
from jaxguide.params import TACTICAL, ParameterError
from jaxguide.status import Status, ok
from jaxguide.voxels import distance_transform_np, make_map
from sims import quadcopter as quad
from sims import references as refs
from sims.closed_loop import ClosedLoop, initial_state, substeps

P = TACTICAL
V = P.vehicle
L_MAX = 8
CHUNK = 20  # MPC steps per chunk (1 s at dT = 0.05 s)


class Traj(NamedTuple):
    """A trajectory as the loop reads it (jaxguide.Trajectory has these fields)."""

    waypoints: Any
    length: Any


def _pad(path):
    path = np.asarray(path, float)
    out = np.zeros((L_MAX, 3))
    out[: len(path)] = path
    out[len(path):] = path[-1]
    return jnp.asarray(out), len(path)


def _traj(path):
    pp, L = _pad(path)
    return Traj(pp, jnp.int32(L))


@pytest.fixture(scope="session")
def mjx_plant():
    return quad.mjx_plant(V)


@pytest.fixture(scope="session")
def rigid_plant():
    return quad.rigid_plant(V)


def _run(plant, params, path, x0, n_chunks, goal_hold=math.inf, controller=Linear()):
    """Run n_chunks chunks of CHUNK MPC steps (one compile per plant kind); records concatenated."""
    loop = ClosedLoop(plant, controller, corridors="box")
    carry = loop.reset(params, jnp.asarray(x0), _traj(path), goal_hold=goal_hold)
    recs = []
    for _ in range(n_chunks):
        carry, rec = loop.run(carry, CHUNK)
        recs.append(rec)
    rec = jax.tree_util.tree_map(lambda *a: jnp.concatenate(a), *recs)
    return carry, rec


# ----------------------------------------------------------------------------------------------
# MPC arguments against a NumPy reference


def _ref_arguments(path, L, s, psi_prev, nu_s, n_t):
    hold = s >= n_t * max(L - 1, 0)
    k = max(min(s // n_t, L - 2), 0)
    i = 0 if hold else s % n_t
    idx = k + np.arange(nu_s + 2)
    mask = idx < L
    win = np.where(mask[:, None], path[np.minimum(idx, L - 1)], path[L - 1])
    psi = psi_prev
    if not hold and mask.sum() >= 2:
        j = min(nu_s, mask.sum() - 1)
        d = win[j] - win[j - 1]
        if np.hypot(d[0], d[1]) > 1e-9:
            psi = math.atan2(d[1], d[0])
    return k, i, hold, win, mask, psi


def test_references_match_numpy():
    g = P.guidance
    path = np.array([[0, 0, 1.0], [0.2, 0, 1], [0.4, 0.2, 1], [0.4, 0.2, 1.2], [0.4, 0.2, 1.4], [0.2, 0.4, 1.4]])
    pp, L = _pad(path)
    fn = jax.jit(lambda s, psi: refs.reference_at(pp, L, None, s, psi, P))
    psi_j = psi_r = 0.3
    for s in range(g.n_t * (L - 1) + 12):
        inp, k, hold = fn(jnp.int32(s), psi_j)
        kr, ir, hr, wr, mr, psi_r = _ref_arguments(np.asarray(pp), L, s, psi_r, g.nu_s, g.n_t)
        assert (int(k), int(inp.i), bool(hold)) == (kr, ir, hr), s
        np.testing.assert_array_equal(np.asarray(inp.waypoint_mask), mr)
        np.testing.assert_allclose(np.asarray(inp.waypoints), wr, atol=0)
        np.testing.assert_allclose(float(inp.psi_f), psi_r, atol=1e-12)
        psi_j = inp.psi_f
        assert not bool(jnp.any(inp.r_O_mask)) and float(inp.d_term) == refs.NO_WORLD_DISTANCE
    # the one-waypoint path is hold at that point
    pp1, _ = _pad(path[:1])
    inp, k, hold = refs.reference_at(pp1, 1, None, jnp.int32(3), 0.7, P)
    assert bool(hold) and int(k) == 0 and int(inp.i) == 0 and float(inp.psi_f) == 0.7
    np.testing.assert_array_equal(np.asarray(inp.waypoint_mask), [True] + [False] * (g.nu_s + 1))


def test_box_polytope_contains_trajectory(rigid_plant):
    """The fixed box: n_az n_el rows, 6 real planes, the whole trajectory inside with the margin."""
    g = P.guidance
    pp, L = _pad([[0, 0, 1.0], [0.2, 0, 1], [0.4, 0.2, 1], [0.4, 0.2, 1.4]])
    st = ClosedLoop(rigid_plant, Linear(), corridors="box").reset(P, initial_state(P, Traj(pp, L)), Traj(pp, L))
    box = st.box
    assert box.F.shape == (g.n_az * g.n_el, 3) and int(jnp.sum(box.plane_mask)) == 6
    assert bool(jnp.all(jnp.where(box.plane_mask, pp @ box.F.T - box.f <= -1.0 + 1e-12, True)))


def test_references_world_lookup(rng):
    g = P.guidance
    occ = np.zeros((30, 20, 15), bool)
    occ[20:23, 5:9, 0:10] = True
    occ[3, 15, 7] = True
    vmap = make_map(occ, np.ones_like(occ), origin=(-1.0, -1.0, 0.0), voxel=0.2)
    world = jg.World.from_map(vmap, P)
    path = np.array([[0, 0, 1.0], [0.4, 0, 1], [0.8, 0.2, 1], [1.2, 0.4, 1.2], [1.6, 0.4, 1.4], [2.0, 0.6, 1.4]])
    pp, L = _pad(path)
    O = np.argwhere(occ) * 0.2 + np.array([-1.0, -1.0, 0.0])
    for s in (0, 13, 41, 80):
        inp, _, _ = refs.reference_at(pp, L, world, jnp.int32(s), 0.0, P)
        win, mask = np.asarray(inp.waypoints), np.asarray(inp.waypoint_mask)
        for l in range(g.nu_s):
            d = np.linalg.norm(O - win[l], axis=1)
            np.testing.assert_allclose(np.linalg.norm(np.asarray(inp.r_O[l]) - win[l]), d.min(), atol=1e-12)
            assert bool(inp.r_O_mask[l]) == (bool(mask[l]) and d.min() <= float(g.sensing_radius))
        j = min(g.nu_s, int(mask.sum()) - 1)
        np.testing.assert_allclose(float(inp.d_term), np.linalg.norm(O - win[j], axis=1).min(), atol=1e-12)
    # the NumPy distance transform agrees with the one the loop read
    np.testing.assert_allclose(np.asarray(world.d2), distance_transform_np(vmap).d2, atol=1e-12)


def test_references_empty_world_and_map_edges():
    """An empty O (no obstacle anywhere) and waypoints outside the grid: r_O masked and d_term the 'exposed'
    constant, never a NaN or a lookup of a clipped index."""
    occ = np.zeros((10, 10, 10), bool)
    empty = jg.World.from_map(make_map(occ, np.ones_like(occ), voxel=0.2), P)
    occ[9, 9, 9] = True  # one obstacle voxel in the far corner
    corner = jg.World.from_map(make_map(occ, np.ones_like(occ), voxel=0.2), P)
    path = np.array([[0.4, 0.4, 0.4], [0.6, 0.4, 0.4], [-3.0, 0.4, 0.4], [-3.2, 0.4, 0.4], [-3.4, 0.4, 0.4],
                     [-3.6, 0.4, 0.4]])  # rows 2.. lie outside the 2 m grid
    pp, L = _pad(path)
    inp, _, _ = refs.reference_at(pp, L, empty, jnp.int32(0), 0.0, P)
    assert not bool(jnp.any(inp.r_O_mask)) and float(inp.d_term) == refs.NO_WORLD_DISTANCE
    inp, _, _ = refs.reference_at(pp, L, corner, jnp.int32(0), 0.0, P)
    assert [bool(m) for m in inp.r_O_mask] == [True, True, False, False]  # inside the grid: the corner voxel found
    np.testing.assert_allclose(np.asarray(inp.r_O[0]), [1.8, 1.8, 1.8], atol=1e-12)
    assert float(inp.d_term) == refs.NO_WORLD_DISTANCE  # the terminal waypoint lies outside the grid
    assert all(bool(jnp.all(jnp.isfinite(a))) for a in (inp.r_O, inp.d_term, inp.psi_f))


def test_bad_inputs_raise(mjx_plant):
    pp, L = _pad([[0, 0, 1.0], [1, 0, 1]])
    loop = ClosedLoop(mjx_plant, Linear(), corridors="box")
    x0 = np.array([0, 0, 1.0] + [0.0] * 9)
    with pytest.raises(ParameterError, match="waypoints must have shape"):
        loop.reset(P, x0, Traj(np.zeros((4, 2)), 2))
    with pytest.raises(ParameterError, match="length"):
        loop.reset(P, x0, Traj(pp, 0))
    with pytest.raises(ParameterError, match="length"):
        loop.reset(P, x0, Traj(pp, L_MAX + 1))
    bad = np.asarray(pp).copy()
    bad[1, 0] = np.nan
    with pytest.raises(ParameterError, match="NaN"):
        loop.reset(P, x0, Traj(bad, L))
    with pytest.raises(ParameterError, match="x0"):
        loop.reset(P, np.full(12, np.nan), Traj(pp, L))
    with pytest.raises(ParameterError, match="x0"):
        loop.reset(P, np.zeros(11), Traj(pp, L))
    with pytest.raises(ParameterError, match="multiple of the physics step"):
        substeps(P.replace(dT=0.051), mjx_plant)
    with pytest.raises(ParameterError, match="needs a world"):
        ClosedLoop(mjx_plant).reset(P, x0, Traj(pp, L))
    with pytest.raises(ParameterError, match="corridors"):
        ClosedLoop(mjx_plant, corridors="tube")
    with pytest.raises(TypeError, match="init and step"):
        ClosedLoop(mjx_plant, controller=object())
    # a repeated waypoint (zero-length segment) is named at the boundary, not solved as INVALID_INPUT steps
    rep = Traj(jnp.asarray([[0, 0, 1.0], [0.5, 0, 1.0], [0.5, 0, 1.0]]), 3)
    with pytest.raises(ParameterError, match="waypoints 1 and 2 are equal"):
        loop.reset(P, x0, rep)
    loop.reset(P, x0, Traj(rep.waypoints, 2))  # the repeat beyond the valid rows is padding: accepted
    # a batch whose parameters lack the batch axis is named (params_axis=0 is the default for x0 [B, 12])
    with pytest.raises(ParameterError, match="leading batch axis"):
        loop.reset(P, np.stack([x0, x0]), Traj(pp, L))
    loop.reset(P, np.stack([x0, x0]), Traj(pp, L), params_axis=None)


# ----------------------------------------------------------------------------------------------
# closed loop on MJX


def test_initial_state_yaw_is_first_psi_f():
    x0 = initial_state(P, _traj([[0, 0, 1.0], [0.2, 0.2, 1], [0.4, 0.4, 1], [0.6, 0.6, 1], [0.8, 0.8, 1]]))
    np.testing.assert_allclose(np.asarray(x0), [0, 0, 1, 0, 0, math.pi / 4, 0, 0, 0, 0, 0, 0], atol=1e-15)


def test_hover_holds_position(mjx_plant):
    """Hover at a one-waypoint path: position within 1 cm for 5 s (MJX, linear controller)."""
    r = [0.3, -0.2, 1.5]
    x0 = np.array([*r, 0, 0, 0.2, 0, 0, 0, 0, 0, 0])
    carry, rec = _run(mjx_plant, P, [r], x0, 5)
    assert rec.x.shape == (5 * CHUNK, 12)
    err = np.linalg.norm(np.asarray(rec.x)[:, 0:3] - r, axis=1)
    assert err.max() <= 0.01
    assert int(Status.GOAL_REACHED) & int(carry.status) and not int(carry.done)
    assert int(carry.n_phys) == 5 * CHUNK * 25


GENTLE = [[0, 0, 1.0], [0.2, 0, 1.0], [0.4, 0.0, 1.0], [0.6, 0.2, 1.1], [0.6, 0.4, 1.2], [0.4, 0.6, 1.2],
          [0.2, 0.6, 1.2]]


@pytest.fixture(scope="session")
def tracked(mjx_plant):
    x0 = initial_state(P, _traj(GENTLE))
    return _run(mjx_plant, P, GENTLE, x0, 7)


def test_waypoints_tracked(tracked):
    """A waypoint sequence is tracked: final error <= 5 cm, roll and pitch within their limits."""
    carry, rec = tracked
    x = np.asarray(rec.x)
    err = np.linalg.norm(x[-1, 0:3] - GENTLE[-1])
    assert err <= 0.05, err
    assert float(rec.max_tilt.max()) <= min(float(V.phi_max), float(V.theta_max))
    assert np.abs(x[:, 3:5]).max() <= min(float(V.phi_max), float(V.theta_max))
    assert int(carry.status) & int(Status.GOAL_REACHED) and not int(carry.status) & int(Status.DIVERGED)
    # the path was followed: every waypoint passed within 0.25 m (the linear law cuts corners)
    for w in GENTLE:
        assert np.linalg.norm(x[:, 0:3] - w, axis=1).min() <= 0.25, w
    # the segment index ran through the path and into hold
    np.testing.assert_array_equal(np.asarray(rec.k)[:: P.guidance.n_t][:6], np.arange(6))


def test_new_trajectory_and_params_reuse_the_compiled_loop(tracked, mjx_plant):
    """The trajectory and the parameters are loop state: another path of the same L_max, and new parameter
    values, run on the compiled loop (no new trace of the jitted run or reset)."""
    from sims import closed_loop as CL

    n_run, n_reset = CL._run._cache_size(), CL._reset._cache_size()
    other = [[0.1, 0.1, 1.2], [0.3, 0.1, 1.2], [0.5, 0.2, 1.2]]
    carry, rec = _run(mjx_plant, P.replace(mu13=0.7, R_l=2e-2 * np.eye(4)), other,
                      initial_state(P, _traj(other)), 1)
    assert bool(jnp.all(jnp.isfinite(rec.x)))
    assert (CL._run._cache_size(), CL._reset._cache_size()) == (n_run, n_reset)


def test_gentle_sequence_within_thrust_limits(tracked):
    """On the gentle sequence every rotor command stays in [T_min, T_max] and nothing is clamped."""
    carry, rec = tracked
    assert float(rec.thrust_min.min()) >= float(V.T_min)
    assert float(rec.thrust_max.max()) <= float(V.T_max)
    assert int(carry.n_clamped) == 0 and not int(carry.status) & int(Status.CLAMPED)
    # the commands were not constant (the check can fail)
    assert float(rec.thrust_max.max() - rec.thrust_min.min()) > 0.05


def test_aggressive_step_is_clamped_and_counted(mjx_plant):
    """A 3 m step with fast poles saturates the rotors: clamping is counted (same compiled chunk)."""
    fast = P.replace(hurwitz_r=np.array([-1296.0, -864.0, -216.0, -24.0]))  # poles at -6 (x4)
    carry, rec = _run(mjx_plant, fast, [[0, 0, 1.0], [3.0, 0, 1.0]], np.array([0, 0, 1.0] + [0.0] * 9), 1)
    assert int(carry.n_clamped) > 0 and int(carry.status) & int(Status.CLAMPED)
    assert int(np.asarray(rec.n_clamped).sum()) == int(carry.n_clamped)
    assert bool(jnp.all(jnp.isfinite(rec.x)))


# ----------------------------------------------------------------------------------------------
# batching and divergence (rigid-body plant: MJX-exact, tested in test_quadcopter.py)


@pytest.fixture(scope="session")
def batch_setup(rigid_plant):
    traj = _traj(GENTLE[:4])
    x0 = np.asarray(initial_state(P, traj))
    X0 = np.stack([x0, x0 + np.r_[0.05, -0.03, 0.02, 0.0, 0.0, 0.1, np.zeros(6)], x0.copy()])
    X0[2, 9] = 60.0  # a 60 rad/s roll rate: member 2 leaves the attitude domain
    scales = np.array([1.0, 1.1, 1.0])
    masses = np.array([1.3, 1.25, 1.3])  # member 1's controller model has the wrong mass
    params = jax.tree_util.tree_map(lambda a: jnp.stack([jnp.asarray(a)] * 3), P)
    params = params.replace(m=jnp.asarray(masses), hurwitz_r=jnp.asarray(P.guidance.hurwitz_r)[None] * scales[:, None])
    loop = ClosedLoop(rigid_plant, Linear(), corridors="box")
    carry = loop.reset(params, X0, traj, goal_hold=math.inf)
    carry, rec = loop.run(carry, 2 * CHUNK)
    return params, X0, traj, carry, rec


def test_batched_equals_single(batch_setup, rigid_plant):
    params, X0, traj, carry, rec = batch_setup
    loop = ClosedLoop(rigid_plant, Linear(), corridors="box")
    assert carry.world is None and carry.waypoints.shape == (L_MAX, 3)  # shared, not copied per member
    for b in range(3):
        pb = jax.tree_util.tree_map(lambda a, b=b: a[b], params)
        c1 = loop.reset(pb, jnp.asarray(X0[b]), traj, goal_hold=math.inf)
        c1, r1 = loop.run(c1, CHUNK)
        c1, r2 = loop.run(c1, CHUNK)
        single = np.concatenate([np.asarray(r1.x), np.asarray(r2.x)])
        np.testing.assert_allclose(np.asarray(rec.x[b]), single, atol=1e-10, rtol=0)
        np.testing.assert_allclose(np.asarray(rec.thrust[b]), np.concatenate([r1.thrust, r2.thrust]), atol=1e-10)
        assert int(rec.status[b, -1]) == int(r2.status[-1])
    # the members really differ
    assert np.abs(np.asarray(rec.x[0] - rec.x[1])).max() > 1e-3


def test_diverging_member_flagged_and_isolated(batch_setup):
    params, X0, traj, carry, rec = batch_setup
    st = np.asarray(carry.status)
    assert st[2] & int(Status.DIVERGED) and st[2] & int(Status.DONE) and bool(carry.done[2])
    assert not st[0] & int(Status.DIVERGED) and not st[1] & int(Status.DIVERGED)
    assert not bool(carry.done[0]) and not bool(carry.done[1])
    # nothing non-finite anywhere in the batch, and the diverged member is frozen
    for leaf in jax.tree_util.tree_leaves(rec):
        if jnp.issubdtype(leaf.dtype, jnp.floating):
            assert bool(jnp.all(jnp.isfinite(leaf)))
    x2 = np.asarray(rec.x[2])
    first = int(np.argmax(np.asarray(rec.done[2])))
    assert first < 5  # it diverged within the first steps
    np.testing.assert_array_equal(x2[first + 1:], np.broadcast_to(x2[first + 1], x2[first + 1:].shape))
    assert np.abs(x2[:, 3:5]).max() < math.pi / 2 - float(P.guidance.eps_att)


#: the scripted controller's status at its calls 0, 1, ...: two invalid-input steps, one ok step (advisory
#: bits only), two unconverged steps, then primal infeasibility for ever
_SCRIPT = [Status.INVALID_INPUT] * 2 + [Status.SOLVED | Status.TERMINAL_SOFTENED | Status.LIMIT_PREDICTED] + [
    Status.SOLVED | Status.MAX_ITERATIONS] * 2 + [Status.SOLVED | Status.PRIMAL_INFEASIBLE]


class Scripted(Linear):
    """The linear law with the status words of _SCRIPT, one per call (the state counts the calls)."""

    def step(self, state, chi0, reference, polytope, params):
        out, _ = super().step(state, chi0, reference, polytope, params)
        st = jnp.asarray([int(b) for b in _SCRIPT], jnp.int32)[jnp.minimum(state, len(_SCRIPT) - 1)]
        return Command(out.lam0, out.r_ref, out.psi_ref, st, out.iterations), state + 1


def test_consecutive_not_ok_steps_end_member(rigid_plant):
    """n_infeas consecutive MPC steps whose status is not ok (jaxguide.status.ok) end the member: invalid
    input, MAX_ITERATIONS and PRIMAL_INFEASIBLE all count, an ok step with advisory bits resets the run.
    (Before, only PRIMAL_INFEASIBLE counted: the member ended two steps later, at step 9.)"""
    traj = _traj(GENTLE[:3])
    loop = ClosedLoop(rigid_plant, Scripted(), corridors="box")
    carry = loop.reset(P, initial_state(P, traj), traj, goal_hold=math.inf)
    carry, rec = loop.run(carry, 10)
    n = P.guidance.n_infeas
    assert n == 5
    done = np.asarray(rec.done)
    assert not done[:7].any() and done[7:].all()  # the run: calls 3..7 (the ok call 2 reset it)
    assert int(carry.ctrl) == 8  # the controller was not called once done
    assert int(carry.n_not_ok) == 7 and int(carry.n_infeas) == 3
    assert int(carry.status) & int(Status.DONE) and not int(carry.status) & int(Status.DIVERGED)
    st = np.asarray(rec.ctrl_status)
    assert [ok(int(x)) for x in st[:8]] == [False, False, True, False, False, False, False, False]


class Wild(Linear):
    """Holds the path's first waypoint, but four calls in five return a wild input (the kind an elastic
    solution of an infeasible QP can carry: 300 m/s^4 on z, 50 rad/s^2 on yaw) with PRIMAL_INFEASIBLE;
    the fifth is ok, which resets the not-ok run (so n_infeas = 5 never ends the member)."""

    def step(self, state, chi0, reference, polytope, params):
        out, _ = super().step(state, chi0, reference, polytope, params)
        bad = state % 5 != 4
        lam = jnp.where(bad, jnp.asarray([0.0, 0.0, 300.0, 50.0], chi0.dtype), out.lam0)
        st = jnp.where(bad, jnp.int32(int(Status.SOLVED | Status.PRIMAL_INFEASIBLE)), jnp.int32(int(Status.SOLVED)))
        return Command(lam, reference.waypoints[0], reference.psi_f, st, out.iterations), state + 1


@pytest.mark.parametrize("fallback", ["elastic", "hover"])
def test_not_ok_steps_hover_fallback_cannot_diverge(rigid_plant, fallback):
    """fallback="hover": a not-ok step applies lambda = 0 about the hold point, not the controller's output,
    so runs of failed solves leave the UAV at rest near where they began; the elastic default applies the
    wild inputs and diverges (the mission's DIVERGED at the stair: vz 4.2 m/s, yaw rate 8 rad/s)."""
    traj = _traj(GENTLE[:1])
    loop = ClosedLoop(rigid_plant, Wild(), corridors="box", fallback=fallback)
    carry = loop.reset(P, initial_state(P, traj), traj, goal_hold=math.inf)
    xs = []
    for _ in range(3):
        carry, rec = loop.run(carry, CHUNK)
        xs.append(np.asarray(rec.x))
    x = np.concatenate(xs)
    diverged = bool(int(carry.status) & int(Status.DIVERGED))
    assert int(carry.n_not_ok) >= 40 and not bool(carry.done) or diverged
    if fallback == "elastic":
        assert diverged or np.abs(x[:, 6:9]).max() > 2.0 or np.abs(x[:, 11]).max() > 2.0
    else:
        assert not diverged and not bool(carry.done)
        assert np.linalg.norm(x[:, 0:3] - np.asarray(GENTLE[0]), axis=1).max() < 0.05
        assert np.abs(x[:, 6:12]).max() < 0.1  # at rest: velocities and body rates
        with pytest.raises(ParameterError, match="fallback"):
            ClosedLoop(rigid_plant, Wild(), corridors="box", fallback="brake")


#: a stair as the mission flew it at 188 s (two_story, tactical, 300 s run that DIVERGED at 225 s): up along
#: +x +y, straight up, then back along -x: psi_f (3.12) turns from ~0 to pi between two segments
STAIR = np.array([[15.4, 7.8, 2.6], [15.5155, 7.9155, 2.7155], [15.6, 8.0, 2.8536], [15.6, 8.0, 3.0536],
                  [15.6, 8.0, 3.2536], [15.5621, 8.0, 3.4379], [15.4207, 8.0, 3.5793], [15.4, 8.0, 3.6]])
#: the recorded plant state and thrust state at the start of that chunk (yaw 0.125 rad)
STAIR_X0 = np.array([15.551, 7.9408, 2.6785, 0.0078, -0.0102, 0.125, -0.0531, -0.0523, -0.0995, -0.0385, 0.0504,
                     -0.3755])
STAIR_D0 = np.array([12.4007, 1.2666])


def _wrap(a):
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


@pytest.mark.parametrize("yaw_margin", [None, 0.35])
def test_yaw_governor_keeps_psi_f_within_the_yaw_bound(rigid_plant, yaw_margin):
    """On the recorded stair the path's psi_f jumps by pi; governed, the psi_f handed to the controller stays
    within psi_max - yaw_margin of the measured yaw at every step (the yaw bound (3.34) stays feasible)."""
    loop = ClosedLoop(rigid_plant, Linear(), corridors="box", yaw_margin=yaw_margin)
    carry = loop.reset(P, STAIR_X0, _traj(STAIR), delta0=STAIR_D0, goal_hold=math.inf)
    off = []
    for _ in range(4):
        carry, rec = loop.run(carry, CHUNK)
        off.append(np.abs(_wrap(np.asarray(rec.psi_f) - np.asarray(rec.x)[:, 5])))
    off = np.concatenate(off)
    psi_max = float(P.guidance.psi_max)
    if yaw_margin is None:
        assert off.max() > psi_max  # the ungoverned reference leaves the yaw bound (what made the QP infeasible)
    else:
        assert off.max() <= psi_max - yaw_margin + 1e-9
        assert abs(_wrap(float(np.asarray(rec.x)[-1, 5]) - math.pi)) < 0.3  # and the yaw still gets to the heading
    with pytest.raises(ParameterError, match="yaw_margin"):
        ClosedLoop(rigid_plant, Linear(), corridors="box", yaw_margin=2.0)


@pytest.mark.slow  # the MPC's compile (twice)
@pytest.mark.parametrize("fix", [False, True])
def test_stair_heading_reversal_with_the_mpc(rigid_plant, fix):
    """The recorded stair with the MPC: ungoverned psi_f with the elastic fallback gives a run of infeasible
    steps whose elastic yaw inputs spin the UAV and throw it upward (the mission's DIVERGED); governed, with
    the hover fallback, the stair is flown without a failed step."""
    loop = ClosedLoop(rigid_plant, jg.MPC(), corridors="box", fallback="hover" if fix else "elastic",
                      yaw_margin=0.35 if fix else None)
    carry = loop.reset(P, STAIR_X0, _traj(STAIR), delta0=STAIR_D0, goal_hold=math.inf)
    xs = []
    for _ in range(4):
        carry, rec = loop.run(carry, CHUNK)
        xs.append(np.asarray(rec.x))
    x = np.concatenate(xs)
    wild = np.abs(x[:, 8]).max() > 1.0 or np.abs(x[:, 11]).max() > 3.0 or bool(int(carry.status) & int(Status.DIVERGED))
    if not fix:
        assert int(carry.n_not_ok) >= 5 and wild
    else:
        assert int(carry.n_not_ok) == 0 and not wild
        assert np.linalg.norm(x[-1, 0:3] - STAIR[-1]) < 0.3


# ----------------------------------------------------------------------------------------------
# gradients


@pytest.mark.parametrize("kind", ["rigid", pytest.param("mjx", marks=pytest.mark.slow)])
def test_smoke_gradient_matches_fd(kind, request):
    """d loss / d (controller mass) through 10 MPC steps (250 physics steps) vs central differences.

    The default run differentiates through the rigid-body plant (MJX-exact); the MJX variant (autodiff
    through mjx.step, ~2 min of compile on a loaded 2-core machine) is marked slow.
    """
    plant = request.getfixturevalue(f"{kind}_plant")
    traj = _traj(GENTLE[:3])
    x0 = initial_state(P, traj)
    target = jnp.asarray(GENTLE[2])
    loop = ClosedLoop(plant, Linear(), corridors="box")

    def loss(m):
        params = P.replace(m=m)
        carry = loop.reset(params, x0, traj, delta0=jnp.stack([jnp.asarray(V.m * V.g), 0.0]), goal_hold=math.inf)
        _, rec = loop.run(carry, 10)
        return jnp.sum((rec.x[:, 0:3] - target) ** 2) + jnp.sum(rec.x[:, 6:9] ** 2)

    vg = jax.jit(jax.value_and_grad(loss))
    m0 = float(V.m)
    val, g = vg(m0)
    eps = 1e-5
    g_fd = (vg(m0 + eps)[0] - vg(m0 - eps)[0]) / (2 * eps)
    assert np.isfinite(float(g)) and abs(float(g_fd)) > 1e-6
    assert abs(float(g) - float(g_fd)) <= 1e-3 * abs(float(g_fd)) + 1e-6, (float(g), float(g_fd))


# ----------------------------------------------------------------------------------------------
# with the MPC (jaxguide.mpc): slow, each variant compiles the interior-point QP inside the loop


def _wall_world():
    occ = np.zeros((30, 15, 12), bool)
    occ[:, 10, :] = True  # a wall at y = 1.0 m along the path
    return jg.World.from_map(make_map(occ, np.ones_like(occ), origin=(-1.0, -1.0, 0.0), voxel=0.2), P)


WALL_PATH = [[0.2 * j, 0.0, 1.0] for j in range(8)]


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["rigid", "mjx"])
def test_mpc_gradient_along_wall_matches_fd(kind, request):
    """d loss / d (mu13, R_l scale) through 10 MPC steps along a wall (box polytope) vs central FD."""
    plant = request.getfixturevalue(f"{kind}_plant")
    world = _wall_world()
    traj = _traj(WALL_PATH)
    x0 = initial_state(P, traj)
    loop = ClosedLoop(plant, jg.MPC(), corridors="box")

    def loss(mu13, wl):
        params = P.replace(mu13=mu13, R_l=jnp.eye(4) * wl)
        carry = loop.reset(params, x0, traj, world, goal_hold=math.inf)
        _, rec = loop.run(carry, 10)
        return jnp.sum((rec.x[:, 1] - 0.5) ** 2) + jnp.sum(rec.x[:, 6:9] ** 2), rec

    vg = jax.jit(jax.value_and_grad(lambda a, b: loss(a, b)[0], argnums=(0, 1)))
    mu, wl = 0.6, 1e-2
    (_, (g_mu, g_wl)) = vg(mu, wl)
    e1, e2 = 1e-5, 1e-7
    fd_mu = (vg(mu + e1, wl)[0] - vg(mu - e1, wl)[0]) / (2 * e1)
    fd_wl = (vg(mu, wl + e2)[0] - vg(mu, wl - e2)[0]) / (2 * e2)
    for g, fd in ((g_mu, fd_mu), (g_wl, fd_wl)):
        assert abs(float(fd)) > 1e-6
        assert abs(float(g) - float(fd)) <= 1e-3 * abs(float(fd)) + 1e-6, (float(g), float(fd))
    rec = jax.jit(loss)(mu, wl)[1]
    assert all(ok(int(s)) for s in np.asarray(rec.ctrl_status))


@pytest.mark.slow
def test_warm_start_same_flight_fewer_iterations(rigid_plant):
    """Warm-started MPC (the default) against cold starts on the same closed loop along the wall, with Bubble
    Bath: the same states to 1e-7 m (both solve to the default tolerance), and fewer interior-point
    iterations (measured on the 2 s run: about 0.6x)."""
    world = _wall_world()
    traj = Traj(jnp.asarray([[0.2 * j, 0.0, 1.0] for j in range(20)]), 20)
    out = {}
    for warm in (True, False):
        loop = ClosedLoop(rigid_plant, jg.MPC(warm_start=warm), corridors="bubble_bath")
        carry = loop.reset(P, initial_state(P, traj), traj, world, goal_hold=math.inf)
        out[warm] = loop.run(carry, 40)[1]
    w, c = out[True], out[False]
    assert all(ok(int(x)) for x in np.asarray(w.ctrl_status)) and all(ok(int(x)) for x in np.asarray(c.ctrl_status))
    assert int(np.sum(w.warm_started)) == 39 and int(np.sum(c.warm_started)) == 0
    np.testing.assert_allclose(np.asarray(w.x), np.asarray(c.x), atol=1e-7)
    ratio = float(np.mean(w.ctrl_iterations)) / float(np.mean(c.ctrl_iterations))
    print(f"\nwarm / cold interior-point iterations: {ratio:.3f}")
    assert ratio <= 0.8, ratio


@pytest.mark.slow
def test_mpc_closed_loop_along_wall(rigid_plant):
    """The MPC in the loop along a wall: finite, within the attitude limits, moving along the path."""
    world = _wall_world()
    traj = Traj(jnp.asarray([[0.2 * j, 0.0, 1.0] for j in range(20)]), 20)  # the 2 s run stays clear of the end
    loop = ClosedLoop(rigid_plant, jg.MPC(), corridors="bubble_bath")
    carry = loop.reset(P, initial_state(P, traj), traj, world, goal_hold=math.inf)
    carry, rec = loop.run(carry, 40)
    assert bool(jnp.all(jnp.isfinite(rec.x)))
    assert float(rec.max_tilt.max()) <= min(float(V.phi_max), float(V.theta_max))
    assert float(rec.x[-1, 0]) > 0.3  # it advanced along the wall
    assert not int(carry.status) & int(Status.DIVERGED) and not bool(carry.done)
