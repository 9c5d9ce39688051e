"""Fuzz of the parameter checks (issue 13, item 3): every field, every public entry that consumes params.

For every Params field: wrong types (str, bool for a number or an int, float for an int, int for a
bool, None, complex), non-integral, out of range (just past each bound), NaN and +-inf.  ``validate``,
``check`` and each public entry must raise ParameterError naming the field -- never accept, never
return NaN, never raise anything else.  Valid values drawn inside each range are accepted.
"""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import jaxguide as jg
from jaxguide.params import SPECS, ParameterError, check, validate
from jaxguide.params.specs import _parse_bound

P = jg.TACTICAL


def _bad_values(s):
    """Adversarial values of spec s: wrong types, non-integral, NaN / inf, just past each bound."""
    out = [None, "1", b"1", 1j]
    if s.kind == "bool":
        return out + [0, 1, 1.0, "no", "False", np.float64(1.0)]
    if s.kind == "array":
        shape = s.shape
        x = np.ones(shape)
        out += [np.ones(shape[:-1] + (shape[-1] + 1,)), np.ones(shape).astype(bool), np.full(shape, "a"),
                np.where(np.arange(x.size).reshape(shape) == 0, np.nan, 1.0), np.full(shape, np.inf)]
    else:
        out += [True, False, np.bool_(True), float("nan"), float("inf"), float("-inf"), np.float64("nan")]
        if s.kind == "int":
            out += [2.5, 8.0, "8", np.float64(8.0)]
        if s.kind == "intleaf":
            out += [2.5, "16", np.array([16.0, 2.5])]
    b = _parse_bound(s.bound)
    if b is not None:
        lo, lo_c, hi, hi_c = b
        if lo is not None:
            out.append(np.nextafter(lo, -np.inf) if lo_c else lo)
            out.append(lo - 1.0)
        if hi is not None:
            out.append(np.nextafter(hi, np.inf) if hi_c else hi)
            out.append(hi + 1.0)
    if s.choices:
        out += [c + 1 for c in s.choices] + [0, -6]
    if s.kind in ("int", "intleaf") and b is not None and b[0] is not None:
        out.append(int(math.floor(b[0])) - 1)
    if s.name in ("R_l",):
        out += [-np.eye(4), np.triu(np.ones((4, 4)))]
    if s.name in ("R_rf",):
        out += [-np.eye(3), np.triu(np.ones((3, 3)))]
    if s.name in ("hurwitz_r", "hurwitz_psi"):
        out.append(np.ones(s.shape))
    if s.kind == "array" and b is not None:
        out.append(np.zeros(s.shape))
    return out


CASES = [(s.name, v) for s in SPECS for v in _bad_values(s)]


def _with(name, v):
    return P.replace(**{name: v})


def _assert_names(e, name, where):
    msg = str(e.value)
    assert type(e.value) is ParameterError, type(e.value)
    assert e.value.name == name and f"parameter {name}" in msg and msg.startswith(where + ":"), msg


def test_case_count():
    assert len(CASES) > 600  # every field, about 10 adversarial values each


@pytest.mark.parametrize("name", [s.name for s in SPECS])
def test_every_bad_value_of_every_field_is_rejected_by_validate_and_check(name):
    for _, v in [c for c in CASES if c[0] == name]:
        p = _with(name, v)
        with pytest.raises(ParameterError) as e:
            validate(p)
        _assert_names(e, name, "validate")
        with pytest.raises(ParameterError) as e:
            check(p, (name,), where="fuzz")
        _assert_names(e, name, "fuzz")


def _valid_value(s, u):
    """A value inside the spec's range, from u in [0, 1) (one per scalar spec)."""
    b = _parse_bound(s.bound)
    lo, lo_c, hi, hi_c = b if b is not None else (None, False, None, False)
    lo = -10.0 if lo is None else lo
    hi = lo + 10.0 if hi is None else hi
    x = lo + (hi - lo) * (0.001 + 0.998 * u)
    if s.kind in ("int", "intleaf"):
        x = int(math.ceil(lo + (0 if lo_c else 1e-9))) + int(u * 10)
        return x if s.kind == "int" else np.int32(x)
    return float(x)


SCALARS = [s for s in SPECS if s.kind in ("float", "int", "intleaf") and not s.choices]


@settings(max_examples=200, deadline=None)
@given(i=st.integers(0, len(SCALARS) - 1), u=st.floats(0, 1, exclude_max=True))
def test_valid_values_pass_the_field_check(i, u):
    s = SCALARS[i]
    v = _valid_value(s, u)
    assert check(_with(s.name, v), (s.name,), where="fuzz") is not None  # no false rejection
    assert s.check(v)


@settings(max_examples=200, deadline=None)
@given(i=st.integers(0, len(CASES) - 1))
def test_spec_check_agrees_with_the_error(i):
    name, v = CASES[i]
    from jaxguide.params import SPEC_BY_NAME

    assert not SPEC_BY_NAME[name].check(v)


# ----------------------------------------------------------------------------------------------
# the public entries: each checks the fields it consumes before doing any work


def _few(name):
    """Three adversarial values per field for the entry fuzz: a type error, a NaN-ish one and a range one."""
    vs = [v for n, v in CASES if n == name]
    return [vs[1], vs[-1], vs[len(vs) // 2]]


def _planner_entries():
    from jaxguide.planning import DStarLite, LPAStar, astar

    d2 = np.full((10, 4, 4), np.inf)
    for f, label in ((astar, "astar"), (LPAStar, "LPAStar"), (DStarLite, "DStarLite")):
        yield label, (lambda p, f=f: f(d2, (0.0, 0.2, 0.2), (1.8, 0.2, 0.2), p, voxel=0.2))


def _entries():
    from jaxguide import cost, goals
    from jaxguide.corridors import bubble_bath
    from jaxguide.corridors.bubble_bath import BUBBLE_FIELDS
    from jaxguide.planning import SafetyMonitor, assess, plan_safe
    from jaxguide.planning._core import PLANNER_FIELDS
    from jaxguide.planning.safety import SAFETY_FIELDS
    from jaxguide.voxels import make_map

    m = make_map(np.zeros((8, 8, 8), bool), True, voxel=0.2)
    r = np.full(3, 0.8)
    for label, f in _planner_entries():
        yield label, f, PLANNER_FIELDS + ("connectivity",)
    yield "assess", (lambda p: assess(m, r, r + 1, p)), SAFETY_FIELDS
    yield "assess", (lambda p: plan_safe(m, r, r + 1, p)), SAFETY_FIELDS
    yield "SafetyMonitor", (lambda p: SafetyMonitor(p)), SAFETY_FIELDS
    yield "bubble_bath", (lambda p: bubble_bath(m, r, np.zeros(3), p)), BUBBLE_FIELDS
    yield "select_goal", (lambda p: goals.select_goal(m, r, np.zeros(3), p)), goals.GOAL_FIELDS
    yield "cost.validate_weights", cost.validate_weights, [s.name for s in SPECS]


def test_every_entry_rejects_bad_values_of_the_fields_it_consumes():
    n = 0
    for where, f, fields in _entries():
        for name in fields:
            for v in _few(name):
                with pytest.raises(ParameterError) as e:
                    f(_with(name, v))
                _assert_names(e, name, where)
                n += 1
    assert n > 300


def test_closed_loop_reset_rejects_bad_params():
    from jaxguide.control import Linear
    from sims.closed_loop import ClosedLoop

    loop = ClosedLoop(None, Linear(), corridors="box")  # reset checks the parameters before it reads the plant
    path = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 1.0]])
    x0 = np.array([0.0, 0.0, 1.0] + [0.0] * 9)
    n = 0
    for name in ("mu13", "n_t", "nu_s", "hard_terminal", "R_l", "dT", "m", "n_az"):
        for v in _few(name):
            with pytest.raises(ParameterError) as e:
                loop.reset(_with(name, v), x0, path)
            _assert_names(e, name, "ClosedLoop.reset")
            n += 1
    assert n == 24


def test_cross_conditions_are_named():
    for kw, frag in [({"mu7": 0.7}, "mu7"), ({"T_max": 0.3}, "T_max"), ({"mu16": 0.5}, "mu16"),
                     ({"v_cap": 0.1}, "v_cap"), ({"sensing_radius": 0.2}, "sensing_radius"),
                     ({"n_az": 16, "n_el": 8}, "64"), ({"mu3": 0.05}, "mu3"), ({"mu17": 40.0}, "mu17")]:
        with pytest.raises(ParameterError, match=frag):
            validate(P.replace(**kw))
