"""Parameters: presets, the table, validation errors, pytree structure."""

import json
import math
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxguide as jg
from jaxguide.params import SPECS, ParameterError, max_mu17, table, validate


def test_presets_validate_and_match_chapter():
    t, r = validate(jg.TACTICAL).guidance, validate(jg.RECKLESS).guidance
    assert (float(t.mu1), float(t.mu3), int(t.mu4), float(t.mu5)) == (0.90, 1.00, 16, 0.28)
    assert (t.mu6, t.mu7, t.mu8) == (0.8, 1.6, 0.45)  # erratum 14: voxel counts (4, 8) at 0.2 m
    assert (r.mu6, r.mu7, r.mu8) == (0.6, 1.4, 0.75)
    assert r.mu13 == 1.0 and t.mu13 < 1.0
    assert math.isclose(t.mu9, math.pi / t.n_az) and math.isclose(t.mu10, math.pi / (2 * t.n_el))


def test_every_field_is_in_the_table():
    names = {s.name for s in SPECS}
    for obj in (jg.Vehicle(), jg.Guidance()):
        for f in obj.__dataclass_fields__:
            if f in ("hard_terminal", "barrier_weighting", "attitude_constraints", "erratum15_strict"):
                continue  # mode switches
            assert f in names, f


def test_table_lists_values():
    txt = table(jg.TACTICAL)
    for name in ("mu1", "mu8", "mu17", "clearance", "R_l"):
        assert name in txt


@pytest.mark.parametrize(
    "kw, fragment",
    [
        ({"mu8": 1.0}, "mu8"),
        ({"mu1": 0.0}, "mu1"),
        ({"mu7": 0.5}, "mu7"),
        ({"mu13": 0.0}, "mu13"),
        ({"mu4": 0}, "mu4"),
        ({"mu3": 0.05}, "mu3"),
        ({"mu16": 0.7}, "mu16"),
        ({"nu_dis": 1.0}, "nu_dis"),
        ({"hurwitz_r": np.array([-16.0, -32.0, -24.0, 8.0])}, "hurwitz_r"),
        ({"R_rl": np.ones((3, 4))}, "erratum 15"),
        ({"mu17": 50.0}, "mu17"),
        ({"n_az": 9, "n_el": 8}, "64"),
        ({"phi_max": 2.0}, "phi_max"),
        ({"mu2": float("nan")}, "mu2"),
    ],
)
def test_out_of_range_raises_named_error(kw, fragment):
    with pytest.raises(ParameterError, match=fragment):
        validate(jg.TACTICAL.replace(**kw))


def test_unknown_parameter_and_preset():
    with pytest.raises(ParameterError, match="unknown parameter"):
        jg.TACTICAL.replace(mu99=1.0)
    with pytest.raises(ParameterError, match="unknown preset"):
        jg.preset("sneaky")


def test_mu17_bound_is_tight():
    m = max_mu17(jg.TACTICAL)
    validate(jg.TACTICAL.replace(mu17=0.99 * m))
    with pytest.raises(ParameterError, match="mu17"):
        validate(jg.TACTICAL.replace(mu17=1.01 * m))


def test_erratum15_strict_factor_two():
    # R_rl with R_r - R_rl R_l^-1 R_rl^T > 0 but R_r - 2 (...) not
    R_rl = np.zeros((3, 4))
    R_rl[0, 0] = 0.08  # 0.08^2 / 0.01 = 0.64 -> 1 - 0.64 > 0, 1 - 1.28 < 0
    p = jg.TACTICAL.replace(R_rl=R_rl)
    validate(p)
    with pytest.raises(ParameterError, match="erratum 15"):
        validate(p.replace(erratum15_strict=True))


def test_pytree_leaves_and_static_fields():
    leaves, treedef = jax.tree_util.tree_flatten(jg.TACTICAL)
    assert len(leaves) > 40
    # static fields are in the treedef: changing them changes the structure
    t2 = jax.tree_util.tree_structure(jg.TACTICAL.replace(nu_s=3))
    assert t2 != treedef
    # mu4 is an integer-valued array leaf
    assert np.asarray(jg.TACTICAL.guidance.mu4).dtype.kind == "i"


def test_vmap_and_grad_over_a_leaf():
    def f(p):
        return p.guidance.mu13 ** 2 * p.vehicle.m

    # mu4 is an integer leaf: grad over the whole tree needs allow_int (its cotangent is float0)
    grad = jax.grad(f, allow_int=True)(jg.TACTICAL)
    assert math.isclose(float(grad.guidance.mu13), 2 * 0.6 * 1.3)
    batch = jg.TACTICAL.replace(mu13=jnp.linspace(0.2, 1.0, 5))
    axes = jax.tree_util.tree_map(lambda _: None, jg.TACTICAL).replace(mu13=0)
    out = jax.vmap(f, in_axes=(axes,))(batch)
    np.testing.assert_allclose(out, np.linspace(0.2, 1.0, 5) ** 2 * 1.3)


def test_clearance_formula():
    p = jg.TACTICAL
    from jaxguide.pyramids import alpha_max

    m = 0.3 + 0.1 * math.sqrt(3)
    assert math.isclose(jg.clearance(p), m / math.cos(alpha_max(8, 4)))
    assert jg.clearance(p.replace(extra_clearance=2.0)) == 2.0


def test_cli_params():
    out = subprocess.run([sys.executable, "-m", "jaxguide.cli", "params", "--preset", "reckless"],
                         capture_output=True, text=True, check=True).stdout
    assert "reckless" in out and "mu8" in out and "0.75" in out
    bad = subprocess.run([sys.executable, "-m", "jaxguide.cli", "params", "--preset", "x"], capture_output=True,
                         text=True)
    assert bad.returncode != 0


def test_public_api_resolves():
    import jaxguide

    for name in jaxguide.__all__:
        assert getattr(jaxguide, name) is not None, name
    with pytest.raises(AttributeError):
        jaxguide.not_a_thing  # noqa: B018


# ----------------------------------------------------------------------------------------------
# issue 13, item 3: one validator generated from SPECS (regression tests: each failed on the old code)


@pytest.mark.parametrize(
    "kw, name",
    [
        ({"n_az": 8.5}, "n_az"),  # old: accepted (int(8.5) >= 3)
        ({"n_t": 2.5}, "n_t"),  # old: accepted
        ({"mu4": "16"}, "mu4"),  # old: accepted (float('16') == 16)
        ({"hard_terminal": "no"}, "hard_terminal"),  # old: accepted, and read as True
        ({"attitude_constraints": "off"}, "attitude_constraints"),  # old: accepted
        ({"n_az": "8"}, "n_az"),  # old: TypeError from n_az * n_el
        ({"K_H": True}, "K_H"),  # bool for int
        ({"m": True}, "m"),  # bool for float
        ({"mu13": "0.6"}, "mu13"),  # str for float
        ({"mu4": 2.5}, "mu4"),  # non-integral
        ({"connectivity": 26.0}, "connectivity"),
    ],
)
def test_validate_rejects_wrong_types(kw, name):
    with pytest.raises(ParameterError) as e:
        validate(jg.TACTICAL.replace(**kw))
    assert e.value.name == name and f"parameter {name}" in str(e.value) and "validate" in str(e.value)


def test_check_error_names_entry_field_value_and_range():
    from jaxguide.params import check

    with pytest.raises(ParameterError) as e:
        check(jg.TACTICAL.replace(mu8=1.5), ("mu8",), where="astar")
    msg = str(e.value)
    assert msg.startswith("astar: parameter mu8") and "1.5" in msg and "[0, 1)" in msg
    assert (e.value.name, e.value.value, e.value.where) == ("mu8", 1.5, "astar")
    # only the named fields are checked; cross conditions apply when all their fields are named
    check(jg.TACTICAL.replace(mu8=1.5), ("mu6", "mu7"), where="x")
    check(jg.TACTICAL.replace(mu7=0.5), ("mu7",), where="x")
    with pytest.raises(ParameterError, match="x: parameter mu7 = 0.5 must exceed mu6"):
        check(jg.TACTICAL.replace(mu7=0.5), ("mu6", "mu7"), where="x")
    with pytest.raises(KeyError):
        check(jg.TACTICAL, ("mu99",))


def test_every_spec_range_is_generated_and_defaults_pass():
    from jaxguide.params import SPEC_BY_NAME

    for s in SPECS:
        x = getattr(jg.TACTICAL.vehicle if s.group == "vehicle" else jg.TACTICAL.guidance, s.name)
        assert s.check(x), s.name
        assert s.range, s.name
    assert SPEC_BY_NAME["mu13"].range == "(0, 1]" and SPEC_BY_NAME["connectivity"].range == "6, 18 or 26"
    assert SPEC_BY_NAME["n_az"].range == "integer >= 3, n_az n_el <= 64"


@pytest.mark.parametrize(
    "kw, name",
    [
        ({"radius": -1.0}, "radius"),  # old: planned with clearance 0
        ({"voxel": -1.0}, "voxel"),  # old: planned with clearance 0
        ({"extra_clearance": float("nan")}, "extra_clearance"),  # old: planned with clearance 0
        ({"n_el": 0}, "n_el"),  # old: ZeroDivisionError
    ],
)
def test_planner_entries_check_their_params(kw, name):
    from jaxguide.planning import DStarLite, LPAStar, astar

    d2 = np.full((10, 4, 4), np.inf)
    for entry, label in ((astar, "astar"), (LPAStar, "LPAStar"), (DStarLite, "DStarLite")):
        with pytest.raises(ParameterError) as e:
            entry(d2, (0.0, 0.2, 0.2), (1.8, 0.2, 0.2), jg.TACTICAL.replace(**kw), voxel=0.2)
        assert e.value.name == name and str(e.value).startswith(f"{label}: parameter {name}"), str(e.value)


def test_connectivity_error_names_the_bad_value():
    from jaxguide.planning import astar

    d2 = np.full((10, 4, 4), np.inf)
    with pytest.raises(ParameterError, match="connectivity .* = 7 is outside its range 6, 18 or 26"):
        astar(d2, (0.0, 0.2, 0.2), (1.8, 0.2, 0.2), jg.TACTICAL.replace(connectivity=7), voxel=0.2)  # old: "got None"
    with pytest.raises(ParameterError, match="= 5 is outside"):
        astar(d2, (0.0, 0.2, 0.2), (1.8, 0.2, 0.2), jg.TACTICAL, voxel=0.2, connectivity=5)


def test_safety_bubble_goals_cost_entries_use_the_generated_check():
    from jaxguide import cost, goals
    from jaxguide.corridors import bubble_bath
    from jaxguide.planning import SafetyMonitor
    from jaxguide.voxels import make_map

    with pytest.raises(ParameterError, match="SafetyMonitor: parameter n_rays"):
        SafetyMonitor(jg.TACTICAL.replace(n_rays=2.0))  # old: accepted (int(2.0) >= 1)
    with pytest.raises(ParameterError, match="SafetyMonitor: parameter M1"):
        SafetyMonitor(jg.TACTICAL.replace(M1=float("nan")))
    m = make_map(np.zeros((8, 8, 8), bool), True, voxel=0.2)
    with pytest.raises(ParameterError, match="bubble_bath: parameter mu12"):
        bubble_bath(m, np.full(3, 0.8), np.zeros(3), jg.TACTICAL.replace(mu12="0.1"))  # old: accepted
    with pytest.raises(ParameterError, match="bubble_bath: parameter K_H"):
        bubble_bath(m, np.full(3, 0.8), np.zeros(3), jg.TACTICAL.replace(K_H=0))
    with pytest.raises(ParameterError, match="partition: parameter mu4"):
        goals.partition(m, 0.9, 1.0, "16", 0.28)  # old: accepted
    with pytest.raises(ParameterError, match="select_goal: parameter mu4"):
        goals.select_goal(m, np.full(3, 0.8), np.zeros(3), jg.TACTICAL.replace(mu4=True))
    with pytest.raises(ParameterError, match="cost.validate_weights: parameter R_l"):
        cost.validate_weights(jg.TACTICAL.replace(R_l=np.eye(3)))


def test_traced_params_are_skipped_inside_jit():
    from jaxguide import goals
    from jaxguide.params import check
    from jaxguide.voxels import make_map

    # under jit the leaves are tracers: check skips them (a NaN mu13 cannot be seen) and does not raise
    f = jax.jit(lambda p: check(p, where="jitted").guidance.mu13 * 2.0)
    assert float(f(jg.TACTICAL)) == 1.2
    assert np.isnan(float(f(jg.TACTICAL.replace(mu13=float("nan")))))
    m = make_map(np.zeros((8, 8, 8), bool), True, voxel=0.2)
    n = jax.jit(lambda mu1: goals.partition(m, mu1, 1.0, 16, 0.28, max_depth=3).n_partitions)(0.9)
    assert int(n) >= 1
    # static fields are never traced, so they are checked even under jit
    with pytest.raises(ParameterError, match="n_az"):
        f(jg.TACTICAL.replace(n_az=2))


# ----------------------------------------------------------------------------------------------
# parameter files (jaxguide.params.io)


def _assert_params_equal(a, b):
    from dataclasses import fields

    for group in ("vehicle", "guidance"):
        ga, gb = getattr(a, group), getattr(b, group)
        for f in fields(ga):
            xa, xb = getattr(ga, f.name), getattr(gb, f.name)
            assert type(xa) is type(xb) or (isinstance(xa, np.ndarray) and isinstance(xb, np.ndarray)), f.name
            assert np.array_equal(np.asarray(xa), np.asarray(xb)), f.name  # bit for bit
            assert np.asarray(xa).dtype == np.asarray(xb).dtype, f.name


@pytest.mark.parametrize("name", ["tactical", "reckless"])
def test_params_json_round_trip_presets(name):
    p = jg.preset(name)
    q = jg.Params.from_json(p.to_json())
    _assert_params_equal(p, q)
    assert jax.tree_util.tree_structure(p) == jax.tree_util.tree_structure(q)  # static fields equal too


def test_params_json_round_trip_every_field_changed():
    # every field moved off its default (static ones too), floats with awkward binary expansions
    p = jg.TACTICAL.replace(
        m=1.2345678901234567, inertia=np.array([0.011, 0.0125, 0.021]), mu1=0.1 + 0.2, mu4=np.array(7, np.int32),
        mu8=1 / 3,
        n_az=6, n_el=3, nu_s=3, n_t=7, K_H=256, connectivity=18, n_rays=8, tilt_sides=6, n_infeas=3,
        hard_terminal=True, barrier_weighting=False, erratum15_strict=True,
        R_r=np.diag([2.0, 3.0, 4.0]), R_l=np.eye(4) * 0.02, q_r=np.array([0.1, -0.2, 0.3]), dT=0.04,
    )  # fmt: skip
    validate(p)
    text = p.to_json()
    d = json.loads(text)
    assert d["schema"] == "jaxguide.params" and d["version"] == jg.params.SCHEMA_VERSION
    assert set(d["vehicle"]) == set(jg.Vehicle.__dataclass_fields__)
    assert set(d["guidance"]) == set(jg.Guidance.__dataclass_fields__)
    assert d["guidance"]["n_az"] == 6 and d["guidance"]["hard_terminal"] is True and d["guidance"]["mu4"] == 7
    q = jg.Params.from_json(text)
    _assert_params_equal(p, q)
    assert q.guidance.n_az == 6 and q.guidance.erratum15_strict is True


def test_params_json_batched_round_trip():
    p = jg.TACTICAL.replace(mu8=np.array([0.3, 0.45, 0.6]), mu4=np.array([8, 16, 32], np.int32))
    q = jg.Params.from_json(p.to_json())
    _assert_params_equal(p, q)


def test_params_file_save_load(tmp_path):
    from jaxguide.params import load, save

    save(jg.RECKLESS, tmp_path / "r.json")
    _assert_params_equal(jg.RECKLESS, load(tmp_path / "r.json"))


def test_params_json_partial_file_takes_base():
    q = jg.Params.from_json('{"version": 1, "guidance": {"mu8": 0.5}}', base=jg.RECKLESS)
    assert q.guidance.mu8 == 0.5 and q.guidance.mu13 == jg.RECKLESS.guidance.mu13


@pytest.mark.parametrize(
    "text, fragment",
    [
        ('{"version": 2}', "version 2"),
        ('{"schema": "other", "version": 1}', "schema"),
        ('{"version": 1, "guidance": {"mu99": 1}}', "mu99"),
        ('{"version": 1, "rotor": {}}', "rotor"),
        ('{"version": 1, "guidance": {"mu8": 1.5}}', "mu8"),  # range, on load
        ('{"version": 1, "guidance": {"mu7": 0.7}}', "mu7"),  # cross condition mu7 > mu6
        ('{"version": 1, "guidance": {"n_az": 8.0}}', "n_az"),  # static int as float
        ('{"version": 1, "guidance": {"hard_terminal": 1}}', "hard_terminal"),
        ('{"version": 1, "guidance": {"R_r": [1, 2, 3]}}', "R_r"),
        ('{"version": 1, "guidance": {"mu4": 2.5}}', "mu4"),
        ('{"version": 1, "guidance": {"mu2": "half"}}', "mu2"),
        ("{not json", "not valid JSON"),
    ],
)
def test_params_json_bad_files_raise_named_errors(text, fragment):
    with pytest.raises(ParameterError, match=fragment):
        jg.Params.from_json(text)


def test_params_json_validate_false_skips_range_checks():
    q = jg.Params.from_json('{"version": 1, "guidance": {"mu8": 1.5}}', validate=False)
    assert q.guidance.mu8 == 1.5


def test_cli_fly_params_file_reaches_fly_and_bad_file_exits_2(tmp_path, monkeypatch, capsys):
    """``jaxguide fly --params FILE``: the loaded (validated) parameters reach sims.fly.fly; a bad file
    or a missing one exits 2 with one line naming it, before anything flies."""
    import sims.fly
    from jaxguide import cli

    monkeypatch.setenv("JAXGUIDE_COMPILE_CACHE", "0")
    calls = []

    class _Stop(Exception):
        pass

    def stub(*a, **kw):
        calls.append(kw)
        raise _Stop

    monkeypatch.setattr(sims.fly, "fly", stub)
    good, bad = tmp_path / "good.json", tmp_path / "bad.json"
    good.write_text(jg.RECKLESS.replace(mu8=0.5).to_json())
    bad.write_text('{"version": 1, "guidance": {"mu8": 1.5}}')
    with pytest.raises(_Stop):
        cli.main(["fly", "--params", str(good), "--out", str(tmp_path / "o"), "--no-progress"])
    assert calls[0]["params"].guidance.mu8 == 0.5 and calls[0]["params"].guidance.mu13 == 1.0
    for path, fragment in ((bad, "mu8"), (tmp_path / "missing.json", "--params")):
        rc = cli.main(["fly", "--params", str(path), "--out", str(tmp_path / "o")])
        err = capsys.readouterr().err.strip().splitlines()
        assert rc == 2 and len(err) == 1 and fragment in err[0], err
    assert len(calls) == 1


def _stack(members):
    return jax.tree_util.tree_map(lambda *a: np.stack([np.asarray(x) for x in a]), *members)


def _loop_verdict(members):
    """The reference: check() on each member in turn; (member, parameter) of the first failure or None."""
    from jaxguide.params import check

    for b, m in enumerate(members):
        try:
            check(m, None, "x")
        except ParameterError as e:
            return b, e.name
    return None


@pytest.mark.parametrize(
    "case",
    [
        "valid",  # several fields vary, all valid
        "nan_late",  # NaN in the last member only
        "range_late",  # mu13 out of range in member 3
        "cross_late",  # mu6 raised above mu7 in member 2 only: a cross condition on one varying field
        "cross_partner",  # mu7 varies; the cross mu7 > mu6 fails although mu6 is constant
        "vehicle",  # a vehicle field (T_max) below T_min in one member
        "first",  # member 0 itself is bad
    ],
)
def test_check_batch_matches_a_loop_over_members(case):
    from jaxguide.params import check_batch

    base = jg.TACTICAL
    g = base.guidance
    members = [base.replace(mu13=0.3 + 0.1 * b, q_psi=float(g.q_psi) * (1 + 0.1 * b)) for b in range(5)]
    if case == "nan_late":
        members[4] = members[4].replace(mu14=float("nan"))
    elif case == "range_late":
        members[3] = members[3].replace(mu13=1.5)
    elif case == "cross_late":
        members[2] = members[2].replace(mu6=float(g.mu7) + 0.1)
    elif case == "cross_partner":
        members = [m.replace(mu7=float(g.mu7) + 0.05 * b) for b, m in enumerate(members)]
        members[3] = members[3].replace(mu7=float(g.mu6) - 0.01)
    elif case == "vehicle":
        members[1] = members[1].replace(T_max=float(base.vehicle.T_min) * 0.5)
    elif case == "first":
        members[0] = members[0].replace(mu13=-1.0)
    want = _loop_verdict(members)
    assert (want is None) == (case == "valid")
    pb = _stack(members)
    if want is None:
        assert check_batch(pb, 5, "x") is pb
    else:
        with pytest.raises(ParameterError, match=rf"\(member {want[0]}\)") as e:
            check_batch(pb, 5, "x")
        assert e.value.name == want[1]


def test_check_batch_needs_the_batch_axis_on_every_leaf():
    from jaxguide.params import check_batch

    pb = _stack([jg.TACTICAL] * 3)
    with pytest.raises(ParameterError, match="leading axis of 4"):
        check_batch(pb, 4, "x")
