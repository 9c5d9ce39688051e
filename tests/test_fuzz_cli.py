"""Fuzz of the console script (issue 13, item 5): bad arguments exit 2 with one line, before flying.

Every bad-argument case runs ``jaxguide.cli.main([...])`` in-process with ``sims.fly.fly`` replaced by
a stub that records the call: a bad argument must be rejected before anything flies (so these cases
are fast).  Real flights are marked slow.
"""

import math
import os
import subprocess
import sys

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from jaxguide import cli


@pytest.fixture(autouse=True)
def _no_compile_cache(monkeypatch):
    """No persistent compilation cache here (in-process or in the subprocesses): the tests must not write
    to the user's cache folder nor set JAX's cache options for the rest of the session (test_cli_cache.py
    tests the cache)."""
    monkeypatch.setenv("JAXGUIDE_COMPILE_CACHE", "0")


@pytest.fixture
def flown(monkeypatch):
    """Replace the flight by a stub; the list records every call (it must stay empty on bad arguments)."""
    import sims.fly

    calls = []

    def stub(*a, **kw):
        calls.append((a, kw))
        raise AssertionError("flew despite a bad argument")

    monkeypatch.setattr(sims.fly, "fly", stub)
    return calls


def _run(argv, capsys):
    rc = cli.main(argv)
    out, err = capsys.readouterr()
    return rc, out, err


def _assert_one_line(err, option):
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("jaxguide") and "error:" in lines[0], err
    assert option in lines[0], (option, err)


BAD = [
    (["fly", "--max-steps", "-5"], "--max-steps"),  # old: flew, then IndexError
    (["fly", "--max-steps", "0"], "--max-steps"),
    (["fly", "--max-steps", "2.5"], "--max-steps"),
    (["fly", "--max-steps", "x"], "--max-steps"),
    (["fly", "--cold-start", "yes"], "unrecognized"),
    (["fly", "--scenario", "moon"], "--scenario"),
    (["fly", "--scenario", ""], "--scenario"),
    (["fly", "--preset", "sneaky"], "--preset"),
    (["fly", "--polytopes", "tri"], "--polytopes"),
    (["fly", "--start", "nan", "1", "1"], "--start"),
    (["fly", "--start", "1", "inf", "1"], "--start"),
    (["fly", "--start", "1", "1"], "--start"),
    (["fly", "--start", "a", "b", "c"], "--start"),
    (["fly", "--goal", "1", "1", "-inf"], "--goal"),
    (["fly", "--goal", "1e400", "0", "0"], "--goal"),
    (["fly", "--bogus"], "--bogus"),
    (["params", "--preset", "x"], "--preset"),
    (["bogus"], "cmd"),
    ([], "cmd"),
]


@pytest.mark.parametrize("argv, option", BAD, ids=[" ".join(a) or "empty" for a, _ in BAD])
def test_bad_argument_exits_2_with_one_line_before_flying(argv, option, flown, capsys, tmp_path):
    argv = argv + (["--out", str(tmp_path / "o")] if argv[:1] == ["fly"] else [])
    rc, out, err = _run(argv, capsys)
    assert rc == 2 and flown == []
    _assert_one_line(err, option)
    assert not (tmp_path / "o").exists()  # nothing was created for a call that failed on another argument


def test_unwritable_out_is_rejected_before_flying(flown, capsys, tmp_path):
    f = tmp_path / "a_file"
    f.write_text("x")
    for out in (f / "sub", f, ""):  # old: flew the whole route, then FileNotFoundError, exit code 1
        rc, _, err = _run(["fly", "--small", "--out", str(out)], capsys)
        assert rc == 2 and flown == [], err
        _assert_one_line(err, "--out")


def test_out_folder_is_created_and_probed(monkeypatch, capsys, tmp_path):
    import sims.fly

    seen = {}

    def stub(*a, **kw):
        seen.update(kw)
        raise sims.fly.FlightError("stub: start [0, 0, 0] m is outside the map")

    monkeypatch.setattr(sims.fly, "fly", stub)
    out = tmp_path / "new" / "deeper"
    rc, _, err = _run(["fly", "--small", "--out", str(out), "--max-steps", "3"], capsys)
    assert out.is_dir() and os.listdir(out) == []  # created; the probe file is gone
    assert seen["out_dir"] == str(out) and seen["max_steps"] == 3
    assert rc == 2  # a library error (FlightError): one line, exit code 2
    _assert_one_line(err, "outside the map")


_GOOD = {
    "--scenario": ["office", "house"],
    "--preset": ["tactical", "reckless"],
    "--max-steps": ["1", "40"],
    "--polytopes": ["box", "bubble_bath"],
    "--start": [["1", "1", "1"]],
    "--goal": [["2", "2", "1.5"]],
}
_BADV = {
    "--scenario": ["moon", "Office", "1"],
    "--preset": ["TACTICAL", ""],
    "--max-steps": ["-5", "0", "-1", "1.0", "ten", "nan"],
    "--polytopes": ["sphere", ""],
    "--start": [["nan", "0", "0"], ["0", "0"], ["0", "0", "inf"], ["x", "y", "z"]],
    "--goal": [["-inf", "0", "0"], ["1e999", "0", "0"]],
}


@st.composite
def _argv(draw):
    opts = draw(st.lists(st.sampled_from(sorted(_GOOD)), unique=True, min_size=1, max_size=5))
    bad = set(draw(st.lists(st.sampled_from(opts), unique=True, min_size=1)))
    argv = ["fly"]
    for o in opts:
        v = draw(st.sampled_from(_BADV[o] if o in bad else _GOOD[o]))
        argv += [o] + (v if isinstance(v, list) else [v])
    return argv, bad


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(case=_argv())
def test_fuzz_bad_combinations(case, flown, capsys, tmp_path):
    argv, bad = case
    rc, out, err = _run(argv + ["--out", str(tmp_path / "o"), "--small"], capsys)
    assert rc == 2 and flown == [], (argv, err)
    lines = err.strip().splitlines()
    assert len(lines) == 1 and any(o in lines[0] for o in bad), (argv, err)


def test_params_command_prints_the_table(capsys):
    rc, out, err = _run(["params", "--preset", "reckless"], capsys)
    assert rc == 0 and err == ""
    assert "mu8" in out and "0.75" in out and "hard_terminal" in out and "clearance" in out


def _subprocess(args, cwd):
    env = dict(os.environ, JAX_PLATFORMS="cpu", PYTHONPATH=os.pathsep.join([os.getcwd()] + sys.path))
    return subprocess.run([sys.executable, "-m", "jaxguide.cli", *args], capture_output=True, text=True, cwd=cwd,
                          env=env, timeout=600)


def test_cli_does_not_print_mujoco_warp_notices(tmp_path):
    # imports sims (and MJX), builds the scenario, then fails on the start: no flight; a fresh process, so the
    # import really happens (old: "Failed to import warp" / "Failed to import mujoco_warp" on stdout)
    r = _subprocess(["fly", "--small", "--start", "100", "100", "100", "--out", str(tmp_path / "o")], tmp_path)
    assert r.returncode == 2, r.stderr
    assert "Failed to import" not in r.stdout and "Failed to import" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and "outside the map" in r.stderr


def test_quiet_filter_drops_only_the_warp_lines(capsys):
    from sims._quiet import quiet_optional_backends

    with quiet_optional_backends():
        print("Failed to import warp:", "No module named 'warp'")
        print("keep me")
        print("Failed to import mujoco_warp:", "No module named 'warp'")
        print("Failed to import something else")
        sys.stderr.write("Failed to import warp: x\nstderr kept\n")
    out, err = capsys.readouterr()
    assert out == "keep me\nFailed to import something else\n" and err == "stderr kept\n"


@pytest.mark.slow
def test_real_small_flight(tmp_path):
    r = _subprocess(["fly", "--small", "--max-steps", "40", "--no-progress", "--out",
                     str(tmp_path / "o")], tmp_path)
    assert r.returncode in (0, 1), r.stderr  # 1: goal not reached within 40 steps
    assert (tmp_path / "o" / "metrics.json").exists()
    assert "Failed to import" not in r.stdout + r.stderr
    assert not math.isnan(float(r.stdout.split("flown ")[1].split(" m")[0]))


def test_mission_defaults_match_the_library_and_replan_reaches_run_mission(monkeypatch, tmp_path):
    """The parser's literal --time-limit default is sims.mission.TIME_LIMIT; --replan maps to replan_choice."""
    from sims import mission

    args = cli.build_parser().parse_args(["mission"])
    assert args.time_limit == mission.TIME_LIMIT and args.replan == "auto"
    seen = {}

    def fake(sc, preset, **kw):
        seen.update(kw)
        raise SystemExit(0)

    monkeypatch.setattr(mission, "run_mission", fake)
    for flag, want in (("auto", None), ("repair", "repair"), ("fresh", "fresh")):
        with pytest.raises(SystemExit):
            cli.main(["mission", "--small", "--replan", flag, "--out", str(tmp_path / flag)])
        assert seen["replan_choice"] == want
