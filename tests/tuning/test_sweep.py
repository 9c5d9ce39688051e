"""Sweeps: one compile per group, chunks equal single rollouts, resumable JSONL, sharding over 2 host devices.

The closed-loop compiles take minutes on a small CPU: the tests that fly are marked slow.  The fast ones
check grouping, factor files, designs and objectives without compiling the loop.
"""

import json
import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest

import jaxguide as jg
from jaxguide.params import ParameterError
from tuning import factors as fac
from tuning import objectives as objm
from tuning.sweep import group_key


def test_group_key_separates_shape_fixing_values_and_planner_fields():
    a, b = jg.TACTICAL.replace(mu13=0.7), jg.TACTICAL.replace(mu13=0.9)
    assert group_key(a, False) == group_key(b, False)  # a vmapped leaf: same group
    assert group_key(a, False) != group_key(jg.TACTICAL.replace(n_t=8), False)  # horizon: grouped by value
    assert group_key(a, False) != group_key(jg.TACTICAL.replace(n_az=6), False)
    c = jg.TACTICAL.replace(mu8=0.5)
    assert group_key(a, False) == group_key(c, False)  # fixed cases: mu8 is just a leaf
    assert group_key(a, True) != group_key(c, True)  # re-planned cases: the planner's mu8 splits groups


def test_factor_file_levels_ranges_defaults_and_coupling(tmp_path):
    d = {"version": 1, "base": "reckless", "factors": [
        {"name": "mu13", "levels": [0.4, 0.7, 1.0]}, {"name": "mu14", "range": [0.2, 1.0]},
        {"name": "q_psi"}, {"name": "mu7-mu6", "levels": [0.4, 0.8, 1.2]}, {"name": "mu17/max", "levels": [0, 0.5]}]}
    (tmp_path / "f.json").write_text(json.dumps(d))
    base, fs = fac.load_factors(tmp_path / "f.json")
    assert base.guidance.mu13 == 1.0  # reckless
    assert [f.levels for f in fs[:2]] == [(0.4, 0.7, 1.0), (0.2, 0.6, 1.0)]
    assert fs[2].levels == (0.25, 0.5, 0.75)  # q_psi 0.5 x (0.5, 1, 1.5)
    p = fac.apply(base, {"mu7-mu6": 0.4, "mu17/max": 0.5, "mu13": 0.4})
    assert np.isclose(p.guidance.mu7, base.guidance.mu6 + 0.4) and p.guidance.mu13 == 0.4
    assert np.isclose(p.guidance.mu17, 0.5 * jg.params.max_mu17(p))
    rows = fac.design_values(fs, "taguchi")
    name, _, _ = fac.taguchi_rows(fs)
    assert name == "L18" and len(rows) == 18  # 2^1 3^4: the smallest holding a 2-level and four 3-level
    assert len(fac.design_values(fs, "grid")) == 3 * 3 * 3 * 3 * 2
    rnd = fac.design_values(fs, "random", n=5, seed=1)
    assert all(0.2 <= r["mu14"] <= 1.0 for r in rnd) and rnd == fac.design_values(fs, "random", n=5, seed=1)


@pytest.mark.parametrize("bad, fragment", [
    ({"name": "n_t", "levels": [8, 10]}, "cannot be a factor"),
    ({"name": "mu99"}, "cannot be a factor"),
    ({"name": "mu13", "levels": [0.5]}, ">= 2 distinct"),
    ({"name": "mu13", "range": [1.0, 0.5]}, "lo < hi"),
    ({"name": "mu13", "step": 0.1}, "unknown key"),
])  # fmt: skip
def test_factor_file_errors(bad, fragment):
    with pytest.raises(ParameterError, match=fragment):
        fac.parse_factors({"version": 1, "factors": [bad]})


def test_invalid_design_point_names_the_field():
    with pytest.raises(ParameterError, match="mu13"):
        fac.apply(jg.TACTICAL, {"mu13": 1.5}, where="row 3")


def test_objective_spec_parse_and_weighted():
    w = objm.parse("exposure+0.5*tracking")
    assert w == {"exposure": 1.0, "tracking": 0.5}
    assert objm.weighted({"exposure": 2.0, "tracking": 4.0}, w) == 4.0
    assert objm.OBJECTIVES["tracking"].differentiable and not objm.OBJECTIVES["time_to_goal"].differentiable
    with pytest.raises(ValueError, match="not one of"):
        objm.parse("exposure+speed")


def test_tracking_objective_numpy_equals_jax():
    import jax.numpy as jnp

    rng = np.random.default_rng(0)
    wp = np.cumsum(rng.standard_normal((6, 3)), 0)

    class R:
        x = rng.standard_normal((20, 12))
        active = np.arange(20) < 15
        thrust = 3 + rng.standard_normal((20, 4))

    class C:
        class traj:
            waypoints, length = wp, 6

    v_np = objm.tracking(R, None, C, jg.TACTICAL)
    v_jx = objm.tracking_jax(type("J", (), {"x": jnp.asarray(R.x), "active": jnp.asarray(R.active)}), jnp.asarray(wp),
                             jg.TACTICAL)
    np.testing.assert_allclose(v_np, float(v_jx), rtol=1e-9)
    e_jx = objm.effort_jax(type("J", (), {"thrust": jnp.asarray(R.thrust), "active": jnp.asarray(R.active)}), None,
                           jg.TACTICAL)
    np.testing.assert_allclose(objm.effort(R, None, None, jg.TACTICAL), float(e_jx), rtol=1e-12)


@pytest.fixture(scope="module")
def high_bay_cases():
    from tuning.cases import case_set

    return case_set("high_bay", jg.TACTICAL, n_noise=2, steps=5)


@pytest.mark.slow
def test_sweep_compiles_once_and_equals_single_rollouts(high_bay_cases, tmp_path):
    """Acceptance: 16 random members x 2 high_bay cases (wind; case 1 also 10 % heavier plant), 5 MPC steps,
    chunks of 8: one compile of the batched loop for all 4 chunks and both plants, and every member equals
    its single (unbatched) rollout to 1e-9; a rerun resumes from the JSONL without flying."""
    from sims import quadcopter as quad
    from sims.closed_loop import ClosedLoop
    from tuning.cases import apply_wind, plant_vehicle
    from tuning.sweep import sweep

    fs = [fac.Factor("mu13", (0.4, 1.0), (0.4, 1.0)), fac.Factor("mu14", (0.2, 1.0), (0.2, 1.0)),
          fac.Factor("q_psi", (0.2, 1.0), (0.2, 1.0)), fac.Factor("mu8", (0.3, 0.7), (0.3, 0.7))]
    members = [fac.apply(jg.TACTICAL, v) for v in fac.design_values(fs, "random", n=16, seed=3)]
    out = tmp_path / "s.jsonl"
    res = sweep(members, high_bay_cases, chunk=8, out=out, progress=False, keep_states=True)
    assert res.compiles == 1 and res.chunks_run == 4 and res.chunk == 8
    assert len(res.rows) == 32 and np.all(np.isfinite(res.matrix("tracking")))
    assert np.ptp(res.matrix("tracking")[:, 0]) > 0  # the members differ
    for ci, c in enumerate(high_bay_cases):
        plant = quad.mjx_plant(plant_vehicle(jg.TACTICAL.vehicle, c))
        loop = ClosedLoop(plant, jg.MPC())
        for i in range(16):  # every member (the single rollouts share one compile)
            st = loop.reset(members[i], c.x0, c.traj, c.world, goal_hold=2.0)
            import dataclasses

            st = dataclasses.replace(st, plant=apply_wind(plant, st.plant, c.wind))
            _, rec = loop.run(st, c.steps)
            np.testing.assert_allclose(res.info["x"][(i, ci)], np.asarray(rec.x), rtol=0, atol=1e-9)
    again = sweep(members, high_bay_cases, chunk=8, out=out, progress=False)
    assert again.chunks_run == 0 and again.chunks_skipped == 4 and again.compiles == 0
    assert [r["tracking"] for r in again.rows] == [r["tracking"] for r in res.rows]
    lines = [json.loads(s) for s in out.read_text().splitlines()]
    assert len(lines) == 4 and all(len(d["seeds"]) == len(d["elements"]) for d in lines)
    one = sweep(members[:1], high_bay_cases, chunk=8, progress=False)  # a confirmation run: padded to the chunk
    assert one.compiles == 0 and one.chunks_run == 2
    assert [r["tracking"] for r in one.rows] == pytest.approx([r["tracking"] for r in res.rows[:2]], abs=1e-9)


@pytest.mark.slow
def test_sweep_sharded_over_two_host_devices_equals_one_device(tmp_path):
    code = textwrap.dedent("""
        import os, json
        os.environ["XLA_FLAGS"] = "--xla_force_host_platform_device_count=2"
        import jax
        jax.config.update("jax_enable_x64", True)
        import numpy as np
        import jaxguide as jg
        from tuning.cases import case_set
        from tuning.sweep import sweep
        assert len(jax.local_devices()) == 2
        cases = case_set("high_bay", jg.TACTICAL, n_noise=1, steps=3)
        members = [jg.TACTICAL.replace(mu13=v) for v in (0.5, 0.6, 0.7, 0.8)]
        two = sweep(members, cases, chunk=4, progress=False, corridors="box", keep_states=True)
        one = sweep(members, cases, chunk=4, progress=False, corridors="box", keep_states=True,
                    devices=jax.local_devices()[:1])
        err = max(float(np.max(np.abs(two.info["x"][k] - one.info["x"][k]))) for k in one.info["x"])
        print(json.dumps({"devices": two.devices, "err": err}))
    """)
    env = {**os.environ, "JAX_PLATFORMS": "cpu", "XLA_FLAGS": "--xla_force_host_platform_device_count=2"}
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=1500)
    assert r.returncode == 0, r.stderr[-3000:]
    d = json.loads(r.stdout.strip().splitlines()[-1])
    assert d["devices"] == 2 and d["err"] <= 1e-9


@pytest.mark.slow
def test_chunk_size_follows_the_memory_budget(high_bay_cases):
    """The budget-derived chunk: proportional to memory_mb, at least 1 (abstract evaluation, no compile)."""
    from sims import quadcopter as quad
    from sims.closed_loop import ClosedLoop
    from tuning.sweep import _chunk_size

    loop = ClosedLoop(quad.mjx_plant(jg.TACTICAL.vehicle), jg.MPC())
    c = high_bay_cases[0]
    small, big = _chunk_size(loop, jg.TACTICAL, c, 64.0), _chunk_size(loop, jg.TACTICAL, c, 1024.0)
    assert 1 <= small < big and abs(big / small - 16) <= 1
    assert _chunk_size(loop, jg.TACTICAL, c, 1e-6) == 1


@pytest.mark.slow
def test_ray_backend_equals_local(tmp_path):
    """sweep(backend="ray") on a real local Ray (num_cpus=2): each chunk a task; equal to the local run."""
    ray = pytest.importorskip("ray")
    from tuning.cases import case_set
    from tuning.sweep import sweep

    root = str(__import__("pathlib").Path(__file__).parents[2])
    cases = case_set("high_bay", jg.TACTICAL, n_noise=2, steps=3)
    members = [jg.TACTICAL.replace(mu13=v) for v in (0.5, 0.6, 0.7, 0.8)]
    local = sweep(members, cases, chunk=4, progress=False, corridors="box", keep_states=True)
    ray.init(num_cpus=2, include_dashboard=False, runtime_env={"env_vars": {
        "PYTHONPATH": root, "JAX_PLATFORMS": "cpu", "JAX_ENABLE_X64": "1"}})  # fmt: skip
    try:
        remote = sweep(members, cases, chunk=4, progress=False, corridors="box", keep_states=True, backend="ray")
    finally:
        ray.shutdown()
    assert remote.chunks_run == local.chunks_run == 2
    for k in local.info["x"]:
        np.testing.assert_allclose(remote.info["x"][k], local.info["x"][k], rtol=0, atol=1e-12)
    assert [r["tracking"] for r in remote.rows] == pytest.approx([r["tracking"] for r in local.rows], abs=1e-12)


def test_ray_backend_without_init_or_unknown_backend_raises():
    from tuning.sweep import sweep

    with pytest.raises(ValueError, match="backend"):
        sweep([jg.TACTICAL], [], backend="dask")
    try:
        import ray
    except ImportError:
        with pytest.raises(ImportError, match="tune"):
            sweep([jg.TACTICAL], [], backend="ray")
        return
    if not ray.is_initialized():
        with pytest.raises(RuntimeError, match="ray.init"):
            sweep([jg.TACTICAL], [], backend="ray")
