"""The first flight (`jaxguide fly`): end to end on a small scenario, metrics vs trajectory, bad options."""

import json
import subprocess
import sys

import numpy as np
import pytest

import jaxguide as jg
from jaxguide.status import Status as S
from jaxguide.status import ok
from sims import fly as flymod
from sims import scenarios
from sims.metrics import mpc_health


@pytest.fixture(scope="module")
def small_flight(tmp_path_factory):
    """`jaxguide fly` end to end (console script entry point) on the small office: a short flight."""
    out = tmp_path_factory.mktemp("fly")
    res = subprocess.run([sys.executable, "-m", "jaxguide.cli", "fly", "--small", "--out", str(out), "--no-progress"],
                         capture_output=True, text=True)
    assert res.returncode == 0, res.stdout + res.stderr
    assert "fully explored" in res.stdout and "metrics.json" in res.stdout
    return res, out


def test_fly_writes_files_and_reaches_goal(small_flight):
    fl, out = small_flight
    for name in ("trajectory.npz", "metrics.json", "flight_3d.png", "flight_time.png"):
        assert (out / name).exists(), name
    m = json.loads((out / "metrics.json").read_text())
    assert m["reached_goal"], m
    assert not m["collision"] and m["min_clearance_m"] > m["uav_radius_m"]
    assert m["max_roll_deg"] < m["roll_limit_deg"] and m["max_pitch_deg"] < m["pitch_limit_deg"]
    assert not m["diverged"]


def test_metrics_match_trajectory(small_flight):
    fl, out = small_flight
    m = json.loads((out / "metrics.json").read_text())
    tr = np.load(out / "trajectory.npz")
    x, T = tr["x"], tr["thrust"]
    r = x[:, 0:3]
    # recompute the metrics from the saved trajectory, independently of sims.fly
    flown = np.linalg.norm(np.diff(np.concatenate([x[:1, 0:3], r]), axis=0), axis=1).sum()
    np.testing.assert_allclose(m["distance_flown_m"], flown, rtol=1e-9)
    np.testing.assert_allclose(m["max_speed_mps"], np.linalg.norm(x[:, 6:9], axis=1).max(), rtol=1e-9)
    np.testing.assert_allclose(m["max_roll_deg"], np.degrees(np.abs(x[:, 3]).max()), rtol=1e-9)
    np.testing.assert_allclose(m["rotor_thrust_max_N"], T.max(), rtol=1e-9)
    sc = scenarios.get("office", small=True)
    O = np.argwhere(sc.map.occupied)  # fully explored: O = occupied
    centres = np.asarray(sc.map.origin) + O * np.asarray(sc.map.voxel)
    sample = r[:: max(1, len(r) // 50)]
    d = np.sqrt(((sample[:, None, :] - centres[None]) ** 2).sum(-1)).min(1)
    world = jg.World.from_map(sc.map.replace(explored=np.ones_like(sc.map.occupied)), jg.TACTICAL)
    d_c, _ = world.distance_metrics(sample)
    np.testing.assert_allclose(d_c, d, rtol=1e-12)
    # the metrics' distances are the trajectory's (the file holds the flown physics steps)
    d_all, _ = world.distance_metrics(r)
    np.testing.assert_allclose(m["mean_distance_to_O_m"], d_all.mean(), rtol=1e-12)
    np.testing.assert_allclose(m["mpc_iterations_mean"], tr["mpc_iterations"].mean(), rtol=1e-12)
    # the flown trajectory was resampled at the nominal speed: rows nominal_speed n_t dT apart in arclength
    # but the last (chords at the planner's corners are shorter), on the planned path
    g = jg.TACTICAL.guidance
    spacing = g.nominal_speed * g.n_t * g.dT
    np.testing.assert_allclose(np.diff(tr["trajectory_s"])[:-1], spacing, rtol=1e-9)
    gaps = np.linalg.norm(np.diff(tr["trajectory"], axis=0), axis=1)
    assert np.all(gaps <= spacing * (1 + 1e-9)) and np.median(gaps) == pytest.approx(spacing, rel=1e-9)
    np.testing.assert_allclose(tr["trajectory"][[0, -1]], tr["path"][[0, -1]], atol=1e-12)
    assert m["warm_started_mpc_steps"] > 0.9 * m["mpc_steps"]
    goal = tr["goal"]
    reach = (np.linalg.norm(r - goal, axis=1) <= 0.1) & (np.linalg.norm(x[:, 6:9], axis=1) <= 0.1)
    np.testing.assert_allclose(m["flight_time_s"], tr["t"][np.argmax(reach)], atol=1e-9)
    # MPC step health by the one truth test, recomputed from the recorded status words
    st = tr["mpc_status"]
    n_ok = sum(ok(int(x)) for x in st)
    assert (m["ok_mpc_steps"], m["not_ok_mpc_steps"]) == (n_ok, len(st) - n_ok) and len(st) == m["mpc_steps"]
    assert sum(m["mpc_failure_bits"].values()) >= m["not_ok_mpc_steps"]
    assert m["mpc_failure_bits"].get("PRIMAL_INFEASIBLE", 0) == m["infeasible_mpc_steps"]


def test_mpc_health_counts_by_ok():
    """ok / not-ok MPC steps by jaxguide.status.ok (advisory bits are ok; SOLVED | PRIMAL_INFEASIBLE is not),
    failure bits by name; a word without SOLVED and without a failure bit counts as NOT_SOLVED."""
    words = [S.SOLVED, S.SOLVED | S.TERMINAL_SOFTENED | S.LIMIT_PREDICTED, S.SOLVED | S.PRIMAL_INFEASIBLE,
             S.INVALID_INPUT, 0, S.SOLVED | S.MAX_ITERATIONS | S.PRIMAL_INFEASIBLE]
    h = mpc_health(np.array([int(w) for w in words], np.int32))
    assert h == {"ok_mpc_steps": 2, "not_ok_mpc_steps": 4,
                 "mpc_failure_bits": {"INVALID_INPUT": 1, "MAX_ITERATIONS": 1, "NOT_SOLVED": 1, "PRIMAL_INFEASIBLE": 2}}


@pytest.mark.parametrize(
    "args, fragment",
    [
        (["--scenario", "moon"], "is not one of office"),
        (["--small", "--start", "-50", "0", "1"], "outside"),
    ],
)
def test_cli_bad_options(args, fragment, tmp_path):
    res = subprocess.run([sys.executable, "-m", "jaxguide.cli", "fly", "--out", str(tmp_path), "--no-progress", *args],
                         capture_output=True, text=True)
    assert res.returncode == 2
    assert fragment in res.stderr.lower(), res.stderr


def test_cli_start_in_obstacle(tmp_path):
    sc = scenarios.get("office", small=True)
    occ = np.argwhere(sc.map.occupied)
    p = np.asarray(sc.map.origin) + occ[len(occ) // 2] * np.asarray(sc.map.voxel)
    res = subprocess.run([sys.executable, "-m", "jaxguide.cli", "fly", "--small", "--no-progress", "--out",
                          str(tmp_path), "--start", *map(str, p)], capture_output=True, text=True)
    assert res.returncode != 0 and "obstacle" in res.stderr.lower(), res.stderr


@pytest.fixture(scope="module")
def bay_flights():
    """Both presets on the small high bay, in one process (padded paths, whole chunks: one compile for both)."""
    sc = scenarios.high_bay()
    return sc, {p: flymod.fly(sc, p, out_dir=None, progress=False, plots=False) for p in ("tactical", "reckless")}


@pytest.mark.slow
def test_tactical_hugs_closer_than_reckless_in_the_bay(bay_flights):
    """Issue 8, reckless vs tactical: the straight route crosses open space 2 m above the floor; only the
    tactical preset's strong pull (kappa minimum 0.45 at 1.2 m) pays for the detour down to the floor
    (the reckless minimum 0.75 at 1.0 m does not), so the tactical flight keeps closer to O."""
    sc, fl = bay_flights
    tac, rec = fl["tactical"], fl["reckless"]
    # the mechanism, on the planned paths: the tactical path dives to the floor, the reckless one is straight
    zt, zr = tac.trajectory["path"][:, 2], rec.trajectory["path"][:, 2]
    assert zt.min() < 1.3 and np.allclose(zr, sc.start[2])
    for m in (tac.metrics, rec.metrics):
        assert m.reached_goal and not m.diverged, m
        assert not m.collision and m.min_clearance_m > m.uav_radius_m
        assert m.max_roll_deg < m.roll_limit_deg and m.max_pitch_deg < m.pitch_limit_deg
        assert m.infeasible_mpc_steps == 0
    assert tac.metrics.mean_distance_to_O_m + 0.2 < rec.metrics.mean_distance_to_O_m, (
        tac.metrics.mean_distance_to_O_m, rec.metrics.mean_distance_to_O_m)


def test_office_default_route_is_the_bay_route():
    """The full office's default route is the bay hop (the small office and the others keep their own)."""
    s, g = flymod.default_route("office")
    np.testing.assert_allclose([s, g], scenarios.OFFICE_BAY_ROUTE)
    sc = scenarios.get("office", small=True)
    s, g = flymod.default_route("office", small=True, sc=sc)
    np.testing.assert_allclose([s, g], [sc.start, sc.goal])
