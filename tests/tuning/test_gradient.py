"""Gradient tuning (tuning.gradient): the reparametrization and its errors (no compile), one small smoke test of
the optimizer through the closed loop, and (slow) gradients against central finite differences through 20 MPC
steps of MJX with the polytopes held fixed, and the reckless tracking reduction."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxguide as jg
from jaxguide.params import ParameterError, validate
from tuning import gradient as gr

NAMES = ["mu13", "mu14", "mu16-mu15", "mu17/max", "q_psi", "nu_dis", "R_r", "R_l", "hurwitz_r", "hurwitz_psi"]


def test_reparam_round_trip_and_every_z_is_a_valid_parameter_set():
    rp = gr.Reparam(jg.TACTICAL, NAMES)
    p = rp.params(rp.z0)
    g0, g = jg.TACTICAL.guidance, p.guidance
    for n in ("mu13", "mu14", "mu16", "mu17", "q_psi", "nu_dis"):
        np.testing.assert_allclose(float(getattr(g, n)), float(getattr(g0, n)), rtol=1e-12, err_msg=n)
    for n in ("R_r", "R_l", "hurwitz_r", "hurwitz_psi"):
        np.testing.assert_allclose(np.asarray(getattr(g, n)), np.asarray(getattr(g0, n)), rtol=1e-12, err_msg=n)
    rng = np.random.default_rng(0)
    for scale in (1.0, 8.0):  # far into the sigmoid / softplus tails every value stays in its range
        z = {k: jnp.asarray(v + scale * rng.standard_normal(np.shape(v))) for k, v in rp.z0.items()}
        q = rp.params(z)
        validate(jax.tree_util.tree_map(np.asarray, q))


def test_poly_gains_match_numpy_and_are_hurwitz():
    poles = np.array([0.5, 1.5, 2.0, 7.0])
    a = np.asarray(gr._poly_gains(jnp.asarray(poles)))
    np.testing.assert_allclose(np.concatenate([[1.0], -a[::-1]]), np.poly(-poles), rtol=1e-12)


def test_factor_range_bounds_the_sigmoid():
    rp = gr.Reparam(jg.TACTICAL, ["mu14"], ranges={"mu14": (0.2, 1.0)})
    for z in (-40.0, 0.0, 40.0):
        v = float(rp.values({"mu14": jnp.asarray([z])})["mu14"])
        assert 0.2 <= v <= 1.0
    assert rp.handles["mu14"].kind == "sigmoid"


@pytest.mark.parametrize("names, kw, fragment", [
    (["speed"], {}, "unknown parameter 'speed'"),
    (["n_az"], {}, r"n_az .*range integer >= 3.*not continuous"),
    (["mu6"], {}, r"mu6 .*range > 0.*stop_gradient"),
    (["v_bar"], {}, r"v_bar .*not reach the objective"),
    (["mu16"], {}, "mu16-mu15"),
    (["mu14"], {"ranges": {"mu14": (-1.0, 2.0)}}, r"factor range \[-1.0, 2.0\] of mu14 leaves its range"),
    (["mu13"], {"init": {"mu13": 1.0}}, r"mu13 = 1.0 must lie strictly inside \(0, 1\)"),
    (["q_psi"], {"init": {"q_psi": float("nan")}}, r"q_psi = nan is not finite; range \(0, inf\)"),
    (["hurwitz_r"], {"init": {"hurwitz_r": np.array([-16.0, -32.0, -24.0, 8.0])}}, "real negative poles"),
    (["mu14", "mu14"], {}, "listed twice"),
])  # fmt: skip
def test_bad_input_names_the_parameter_and_its_range(names, kw, fragment):
    with pytest.raises(ParameterError, match=fragment):
        gr.Reparam(jg.TACTICAL, names, **kw)


def test_non_differentiable_objective_and_bad_settings_are_refused():
    with pytest.raises(ParameterError, match="time_to_goal.*not differentiable"):
        gr.check_objective({"time_to_goal": 1.0})
    with pytest.raises(ParameterError, match="lr = nan"):
        gr.tune_gradient(jg.TACTICAL, ["mu14"], [object()], "tracking", lr=float("nan"))
    with pytest.raises(ParameterError, match="steps = 0"):
        gr.tune_gradient(jg.TACTICAL, ["mu14"], [object()], "tracking", steps=0)


# ----------------------------------------------------------------------------------------------
# through the closed loop (compiles: one small smoke test by default)


@pytest.fixture(scope="session")
def tiny_cases():
    from tuning.cases import case_set

    return case_set("high_bay", jg.RECKLESS, n_noise=1, steps=4)


def test_smoke_two_steps_decrease_nothing_skipped_and_resume(tiny_cases, tmp_path):
    ck = tmp_path / "ck.pkl"
    kw = dict(steps=2, lr=0.3, checkpoint=ck, progress=False, truncate=2)
    r = gr.tune_gradient(jg.RECKLESS, ["R_r", "mu14"], tiny_cases, "tracking+0.01*effort", **kw)
    assert len(r.history) == 3 and r.skipped == 0 and all(h["finite"] for h in r.history)
    assert r.history[0]["grad_norm"] > 0  # R_r reaches the tracking error
    assert r.best_loss <= r.initial_loss and np.isfinite(r.best_loss)
    assert r.timing["value_and_grad_calls"] == 3
    r2 = gr.tune_gradient(jg.RECKLESS, ["R_r", "mu14"], tiny_cases, "tracking+0.01*effort", **kw)
    assert r2.resumed_from == 2 and r2.timing["value_and_grad_calls"] == 1  # only the last evaluation reruns
    np.testing.assert_allclose(r2.best_loss, r.best_loss, rtol=1e-12)


# ----------------------------------------------------------------------------------------------
# slow: finite differences through 20 MPC steps, and the reckless tracking reduction


@pytest.mark.slow
def test_gradient_matches_central_differences_through_20_mpc_steps():
    """Each differentiable objective (tracking, effort, exposure): the implicit-adjoint gradient through 20 MPC
    steps of MJX (wind case) against central differences (h = 1e-4 in z), polytopes recorded and held fixed."""
    from sims import quadcopter as quad
    from sims.closed_loop import ClosedLoop
    from tuning.cases import case_set

    objs = ["tracking", "effort", "exposure"]
    cases = case_set("high_bay", jg.TACTICAL, n_noise=1, steps=20)
    names = ["mu13", "mu14", "mu15", "q_psi", "nu_dis", "R_r"]
    # mu14 = 0.7, not the preset's 0.5: at 0.5 the first waypoint sits exactly on the kink of f_sat (3.40)
    # (mu14 ||r_hat - r_O|| = 1.0), where the one-sided derivative (0) and a central difference disagree
    rp = gr.Reparam(jg.TACTICAL, names, init={"mu14": 0.7})
    plant = quad.mjx_plant(jg.TACTICAL.vehicle)
    rec_loop = ClosedLoop(plant, jg.MPC(), corridors="bubble_bath", record_polytopes=True)
    st = gr.initial_states(rec_loop, jg.TACTICAL, cases, [0], plant)
    polys = jax.jit(lambda z, s: rec_loop.run(dataclasses.replace(s, params=rp.params(z)), 20)[1].poly)(rp.z0, st)
    held = ClosedLoop(plant, jg.MPC(), corridors="recorded")
    st_h = gr.initial_states(held, jg.TACTICAL, cases, [0], plant, polytopes=polys)

    def f(z, s):  # the state (holding the recorded polytopes) an argument: no baked-in constants
        _, aux = gr.case_losses(held, rp, dict.fromkeys(objs, 1.0), z, plant, s, 20)
        return jnp.stack([aux[k].sum() for k in objs])

    z0 = {k: jnp.asarray(v) for k, v in rp.z0.items()}
    J = jax.jit(jax.jacrev(f))(z0, st_h)
    fj = lambda z, _f=jax.jit(f): _f(z, st_h)
    v0 = np.asarray(fj(z0))
    assert np.all(np.isfinite(v0)) and np.all(v0 > 0), v0
    h = 1e-4
    worst = 0.0
    for n in names:
        for i in range(np.size(z0[n])):
            zp, zm = dict(z0), dict(z0)
            zp[n] = z0[n].at[i].add(h)
            zm[n] = z0[n].at[i].add(-h)
            fd = (np.asarray(fj(zp)) - np.asarray(fj(zm))) / (2 * h)
            g = np.asarray(J[n])[:, i]
            for k, o in enumerate(objs):
                norm = max(float(np.sqrt(sum(np.sum(np.asarray(J[m])[k] ** 2) for m in names))), 1e-12)
                err = abs(g[k] - fd[k]) / max(abs(fd[k]), 1e-2 * norm)  # relative; tiny components vs the norm
                worst = max(worst, err)
                assert err <= 1e-3, (o, n, i, g[k], fd[k])
    print(f"worst relative error {worst:.2e}; gradients {[(n, np.round(np.asarray(J[n]), 6).tolist()) for n in names]}")


@pytest.mark.slow
def test_reckless_tracking_drops_3x_in_20_steps_with_mu13_fixed():
    from tuning.cases import case_set

    cases = case_set("high_bay", jg.RECKLESS, n_noise=1, steps=100)
    names = ["R_r", "R_rf", "R_l", "q_psi", "nu_dis", "mu14", "hurwitz_r"]
    r = gr.tune_gradient(jg.RECKLESS, names, cases, "tracking", steps=20, lr=0.3, progress=False)
    print(f"tracking {r.initial_loss:.5f} -> {r.best_loss:.5f} m ({r.initial_loss / r.best_loss:.2f}x) in "
          f"{len(r.history) - 1} steps; skipped {r.skipped}; {r.timing}; values {r.values}")
    assert r.skipped == 0
    assert r.best_loss <= r.initial_loss / 3, (r.initial_loss, r.best_loss)
