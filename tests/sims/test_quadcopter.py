"""The quadcopter MJCF, the MJX plant interface and the rigid-body backend, against MuJoCo and dynamics.py."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from mujoco import mjx

from jaxguide import dynamics
from jaxguide.params import ParameterError, Vehicle
from sims import quadcopter as quad

V = Vehicle()
HOVER_T = float(V.m * V.g / 4)


@pytest.fixture(scope="session")
def mj_model():
    return quad.build_model(V)


@pytest.fixture(scope="session")
def mx64(mj_model):
    return quad.put_model(mj_model, jnp.float64)


N_RUN = 200  # one scan length for every MJX / rigid run below (one compile per plant and dtype)


def _runner(plant):
    def body(s, t):
        s, clamped = quad.plant_step(plant, s, t)
        qpos = s.qpos if plant.kind == "mjx" else jnp.concatenate([s.pos, s.quat])
        return s, (quad.plant_read(plant, s), qpos, clamped)

    return jax.jit(lambda x, T: jax.lax.scan(body, quad.plant_init(plant, x), T)[1])


@pytest.fixture(scope="session")
def runners(mj_model):
    out = {}
    for dtype in (jnp.float32, jnp.float64):
        mplant = quad.Plant(quad.put_model(mj_model, dtype), jnp.asarray(V.T_max, dtype), jnp.asarray(0.002, dtype))
        out["mjx", dtype] = _runner(mplant)
        out["rigid", dtype] = _runner(quad.rigid_plant(V, 0.002, dtype))
    return out


@pytest.fixture(scope="session")
def forward64(mx64):
    def fwd(x, t):
        d = mjx.forward(mx64, quad.make_data(mx64, x).replace(ctrl=t))
        return d.qfrc_actuator, d.qfrc_bias, d.cvel

    return jax.jit(jax.vmap(fwd))


def _rot_np(phi, th, psi):
    cf, sf, ct, st_, cp, sp = np.cos(phi), np.sin(phi), np.cos(th), np.sin(th), np.cos(psi), np.sin(psi)
    Rx = np.array([[1, 0, 0], [0, cf, -sf], [0, sf, cf]])
    Ry = np.array([[ct, 0, st_], [0, 1, 0], [-st_, 0, ct]])
    Rz = np.array([[cp, -sp, 0], [sp, cp, 0], [0, 0, 1]])
    return Rz @ Ry @ Rx


def _random_state(rng, att=0.5):
    return np.concatenate(
        [rng.normal(size=3), rng.uniform(-att, att, 2), rng.uniform(-3, 3, 1), rng.normal(size=3),
         0.5 * rng.normal(size=3)]
    )


# ----------------------------------------------------------------------------------------------
# the model


def test_mjcf_matches_vehicle(mj_model):
    m = mj_model
    assert m.nbody == 2 and m.njnt == 1 and m.jnt_type[0] == mujoco.mjtJoint.mjJNT_FREE
    np.testing.assert_allclose(m.body_mass[1], V.m, rtol=1e-12)
    np.testing.assert_allclose(m.body_inertia[1], V.inertia, rtol=1e-12)
    np.testing.assert_allclose(m.body_ipos[1], 0.0, atol=0)
    np.testing.assert_allclose(m.opt.gravity, [0, 0, -V.g])
    assert m.opt.timestep == 0.002 and m.opt.integrator == mujoco.mjtIntegrator.mjINT_EULER
    assert m.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_CONTACT
    assert m.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_CONSTRAINT
    assert m.nu == 4
    for i, ((dx, dy), s) in enumerate(zip(dynamics.ROTOR_DIRECTIONS, dynamics.ROTOR_SPIN, strict=True)):
        np.testing.assert_allclose(m.site_pos[m.actuator_trnid[i, 0]], [dx * V.arm, dy * V.arm, 0.0], atol=1e-15)
        np.testing.assert_allclose(m.actuator_gear[i], [0, 0, 1, 0, 0, s * V.c_T], atol=1e-15)
        np.testing.assert_allclose(m.actuator_ctrlrange[i], [0.0, V.T_max])
        assert m.actuator_ctrllimited[i]
    # visual geoms only: no collisions, no mass
    assert np.all(m.geom_contype == 0) and np.all(m.geom_conaffinity == 0)


def test_mjcf_options_and_bad_input():
    m = quad.build_model(Vehicle(m=2.0), timestep=0.001, integrator="RK4")
    assert m.opt.integrator == mujoco.mjtIntegrator.mjINT_RK4 and m.opt.timestep == 0.001
    np.testing.assert_allclose(m.body_mass[1], 2.0)
    with pytest.raises(ParameterError, match="integrator"):
        quad.mjcf(V, integrator="Verlet")
    with pytest.raises(ParameterError, match="timestep"):
        quad.mjcf(V, timestep=0.0)
    with pytest.raises(ParameterError, match="vehicle.m"):
        quad.mjcf(Vehicle(m=-1.0))
    with pytest.raises(ParameterError, match="inertia"):
        quad.mjcf(Vehicle(inertia=np.array([1.0, 0.0, 1.0])))


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_put_model_dtypes(mj_model, dtype, runners, rng):
    mx = quad.put_model(mj_model, dtype)
    x0 = np.array([0, 0, 1.0, 0.1, -0.1, 0.3, 0, 0, 0, 0, 0, 0])
    d = quad.make_data(mx, x0)
    assert d.qpos.dtype == dtype and mx.opt.timestep.dtype == dtype and mx.body_mass.dtype == dtype
    # a hover-thrust run stays in the model's dtype and finite
    xs, qpos, clamped = runners["mjx", dtype](jnp.asarray(x0, dtype), jnp.full((N_RUN, 4), HOVER_T, dtype))
    assert xs.dtype == dtype and qpos.dtype == dtype and bool(jnp.all(jnp.isfinite(xs)))
    assert not bool(jnp.any(clamped))
    # hover thrust at a tilted attitude: the total thrust R e3 m g no longer cancels gravity vertically
    np.testing.assert_allclose(np.asarray(xs)[-1, 3:6], x0[3:6], atol=1e-4)


# ----------------------------------------------------------------------------------------------
# the plant interface


def test_wrench_equals_inverse_mixer(forward64, rng):
    """qfrc_actuator = [R e3 u1 (world force), u2..u4 (body torques)] with u = M_Tu^{-1} T for random T."""
    n = 16
    X = np.stack([_random_state(rng) for _ in range(n)])
    T = rng.uniform(0.0, V.T_max, (n, 4))
    got = np.asarray(forward64(X, T)[0])
    Minv = np.asarray(dynamics.mixer_inv(V))
    for x, t, w in zip(X, T, got, strict=True):
        u = Minv @ t
        R = _rot_np(*x[3:6])
        np.testing.assert_allclose(w[0:3], R[:, 2] * u[0], rtol=0, atol=1e-12)
        np.testing.assert_allclose(w[3:6], u[1:4], rtol=0, atol=1e-12)
        # and the mixer inverts it
        np.testing.assert_allclose(np.asarray(dynamics.mixer(V)) @ u, t, atol=1e-12)


def test_free_joint_angular_velocity_is_body_frame(forward64, rng):
    """qfrc_bias's rotational part is omega x (I omega) with qvel[3:6] = omega in the body frame."""
    n = 16
    X = np.stack([_random_state(rng) for _ in range(n)])
    _, bias, cvel = (np.asarray(a) for a in forward64(X, np.zeros((n, 4))))
    I = np.asarray(V.inertia)
    for x, b, cv in zip(X, bias, cvel, strict=True):
        om = x[9:12]
        np.testing.assert_allclose(b[3:6], np.cross(om, I * om), atol=1e-14)
        np.testing.assert_allclose(b[0:3], [0, 0, V.m * V.g], atol=1e-12)
        # the world angular velocity (cvel's angular part, world frame) is R omega
        np.testing.assert_allclose(cv[1, 0:3], _rot_np(*x[3:6]) @ om, atol=1e-12)


@settings(max_examples=50, deadline=None)
@given(
    st.floats(-1.5, 1.5), st.floats(-1.5, 1.5), st.floats(-3.1, 3.1),
)
def test_euler_quaternion_roundtrip(phi, theta, psi):
    q = quad.quat_of_euler(jnp.float64(phi), jnp.float64(theta), jnp.float64(psi))
    np.testing.assert_allclose(float(jnp.linalg.norm(q)), 1.0, atol=1e-14)
    np.testing.assert_allclose(np.asarray(quad.quat_to_matrix(q)), _rot_np(phi, theta, psi), atol=1e-14)
    np.testing.assert_allclose(np.asarray(quad.euler_of_quat(q)), [phi, theta, psi], atol=1e-9)
    # MuJoCo's own conversion agrees (mju_quat2Mat)
    mat = np.zeros(9)
    mujoco.mju_quat2Mat(mat, np.asarray(q))
    np.testing.assert_allclose(mat.reshape(3, 3), _rot_np(phi, theta, psi), atol=1e-14)


def test_mjx_matches_mj_step(mj_model, runners, rng):
    """MJX and MuJoCo's own mj_step: qpos within 1e-4 after 20 steps (random state and thrusts)."""
    x0 = _random_state(rng)
    T = rng.uniform(0.5 * HOVER_T, 1.5 * HOVER_T, (N_RUN, 4))
    d = mujoco.MjData(mj_model)
    qpos, qvel = quad.qpos_qvel_of_state(jnp.asarray(x0))
    d.qpos[:], d.qvel[:] = np.asarray(qpos), np.asarray(qvel)
    ref = []
    for t in T:
        d.ctrl[:] = t
        mujoco.mj_step(mj_model, d)
        ref.append(d.qpos.copy())
    got = np.asarray(runners["mjx", jnp.float64](x0, T)[1])
    ref = np.array(ref)
    assert np.abs(got[19] - ref[19]).max() <= 1e-4
    # in float64 the two implementations agree to rounding over the whole run
    assert np.abs(got - ref).max() <= 1e-10


def _thrust_history(rng, n, hold):
    """Piecewise-constant thrusts within hover +/- 5%."""
    k = -(-n // hold)
    T = HOVER_T * (1 + rng.uniform(-0.05, 0.05, (k, 4)))
    return np.repeat(T, hold, axis=0)[:n]


def test_mjx_rk4_matches_simulate_rk4(rng):
    """MJX's RK4 at h = 1 ms vs dynamics.simulate_rk4: position and rotation within 1e-6 over 0.3 s."""
    h, n = 1e-3, 300
    mx = quad.put_model(quad.build_model(V, timestep=h, integrator="RK4"), jnp.float64)
    Minv = np.asarray(dynamics.mixer_inv(V))

    def body(dd, t):
        dd = mjx.step(mx, dd.replace(ctrl=t))
        return dd, (dd.qpos, quad.read_state(dd))

    run = jax.jit(lambda d0, T: jax.lax.scan(body, d0, T)[1])
    sim = jax.jit(lambda x0, U: dynamics.simulate_rk4(x0, U, h, V))
    for trial in range(3):
        x0 = np.concatenate([rng.normal(size=3), rng.uniform(-0.2, 0.2, 3), 0.3 * rng.normal(size=3),
                             0.2 * rng.normal(size=3)])
        T = _thrust_history(rng, n, 50)
        qpos, xs = run(quad.make_data(mx, x0), T)
        ref = np.asarray(sim(jnp.asarray(x0), jnp.asarray(T @ Minv.T)))[1:]
        assert np.abs(ref[:, 3:5]).max() <= 0.5, f"trial {trial} left the |phi|, |theta| <= 0.5 envelope"
        np.testing.assert_allclose(np.asarray(qpos)[:, 0:3], ref[:, 0:3], atol=1e-6, rtol=0)
        Rm = np.stack([np.asarray(quad.quat_to_matrix(q)) for q in np.asarray(qpos)[::10, 3:7]])
        Rr = np.stack([_rot_np(*x[3:6]) for x in ref[::10]])
        np.testing.assert_allclose(Rm, Rr, atol=1e-6, rtol=0)
        np.testing.assert_allclose(np.asarray(xs)[:, 6:12], ref[:, 6:12], atol=1e-6, rtol=0)


@pytest.mark.parametrize("dtype,tol", [(jnp.float64, 1e-12), (jnp.float32, 2e-4)])
def test_rigid_backend_matches_mjx(runners, rng, dtype, tol):
    """The pure-JAX rigid-body step reproduces MJX's Euler step (200 steps, random thrusts)."""
    x0 = jnp.asarray(_random_state(rng, att=0.3), dtype)
    # includes commands outside [0, T_max]: both backends clamp them
    T = rng.uniform(-1.0, 1.5 * V.T_max, (N_RUN, 4)) * (rng.uniform(size=(N_RUN, 1)) < 0.1)
    T = jnp.asarray(T + _thrust_history(rng, N_RUN, 20), dtype)
    (xm, _, cm), (xr, _, cr) = runners["mjx", dtype](x0, T), runners["rigid", dtype](x0, T)
    assert xm.dtype == dtype and xr.dtype == dtype
    xm, xr = np.asarray(xm, np.float64), np.asarray(xr, np.float64)
    assert np.max(np.abs(xm - xr) / (1.0 + np.abs(xm))) <= tol
    np.testing.assert_array_equal(np.asarray(cm), np.asarray(cr))
    assert np.asarray(cm).any()


def test_write_thrusts_clamps(mx64):
    d = quad.make_data(mx64, np.zeros(12))
    d, clamped = quad.write_thrusts(d, jnp.array([-1.0, 2.0, 20.0, 13.0]), V.T_max)
    np.testing.assert_array_equal(np.asarray(d.ctrl), [0.0, 2.0, V.T_max, 13.0])
    np.testing.assert_array_equal(np.asarray(clamped), [True, False, True, False])
