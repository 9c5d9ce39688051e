"""The coverage mission: its host logic on tiny maps (default run), observable voxels, the map file, the CLI;
a slow test flies a small mission to its end status and checks that the same seed gives the same metrics."""

import json
import math

import numpy as np
import pytest

import jaxguide as jg
from jaxguide import cli
from jaxguide.goals import node_boxes
from jaxguide.status import Status
from jaxguide.voxels import make_map
from sims import camera, mapfile, mission, scenarios

P = jg.TACTICAL.replace(cam_n_h=9, cam_n_v=7, cam_range=2.0)


def _box_map(shape=(30, 25, 20), cavity=False):
    occ = np.zeros(shape, bool)
    occ[0], occ[-1], occ[:, 0], occ[:, -1], occ[:, :, 0], occ[:, :, -1] = (True,) * 6
    if cavity:  # a sealed 1.2 m hollow block: its inside can never be seen
        occ[18:26, 12:20, 6:14] = True
        occ[19:25, 13:19, 7:13] = False
    return make_map(occ, None, voxel=0.2)


def test_observable_excludes_what_no_ray_reaches(tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    m = _box_map(cavity=True)
    start = np.array([1.0, 1.0, 1.0])
    obs = camera.observable(m, start, P, lattice=1.0)
    occ = np.asarray(m.occupied)
    inside = np.zeros(occ.shape, bool)
    inside[19:25, 13:19, 7:13] = True
    assert not (obs & inside).any()  # the cavity's hollow
    assert obs[18, 15, 10] and obs[10, 10, 1]  # the cavity's outer face and the floor near the start
    reach = camera.reachable_free(m, start, P)
    assert obs[reach].mean() > 0.95  # nearly every reachable free voxel lies on some ray (gaps between rays)
    assert obs[5, 5, 5]  # the start's own voxel (a lattice point)
    # one camera frame from a lattice point at zero attitude sees only observable voxels here
    x = np.zeros(12)
    x[0:3] = start
    seen = np.asarray(camera.observe(m, x[None], P)[0])
    assert (seen <= obs).mean() > 0.99
    # cached: the second call is the same array (memory), and the file exists on disk
    assert camera.observable(m, start, P, lattice=1.0) is obs
    assert len(list((tmp_path / "jaxguide" / "observable").glob("*.npy"))) == 1
    with pytest.raises(jg.ParameterError, match="lattice"):
        camera.observable(m, start, P, lattice=0.0)


def test_goal_map_exclusion_and_helpers():
    m = _box_map()
    world = jg.World.from_map(m.replace(explored=np.zeros(m.shape, bool)), P)
    r, v = np.array([1.0, 1.0, 1.0]), np.zeros(3)
    gm, d2 = mission._goal_map(world, [])
    g0 = jg.select_goal(gm, r, v, P, d2=d2)
    assert jg.ok(g0.status)
    lo, hi, _ = node_boxes(g0.part.counts.shape, g0.part.counts.depth)
    ex = [(lo[g0.partition], hi[g0.partition])]
    gm1, _ = mission._goal_map(world, ex)
    np.testing.assert_array_equal(np.asarray(gm1.occupied) & np.asarray(gm1.explored), np.asarray(world.O))  # O kept
    g1 = jg.select_goal(gm1, r, v, P, d2=d2)
    assert jg.ok(g1.status)
    b = np.asarray(g1.voxel)
    assert not np.all((b >= lo[g0.partition]) & (b < hi[g0.partition]))  # not inside the excluded box
    # everything excluded: MAPPED
    gm2, _ = mission._goal_map(world, [(np.zeros(3, int), np.array(m.shape))])
    assert jg.select_goal(gm2, r, v, P, d2=d2).status & int(Status.MAPPED)
    # the path cut, the blocked test, the yaw wrap
    p = np.stack([np.linspace(0, 10, 51), np.zeros(51), np.zeros(51)], 1)
    q, cut = mission._cut(p, 4.0)
    assert cut and q[-1, 0] <= 4.0 + 1e-9 and q[-1, 0] >= 3.8 - 1e-9
    assert mission._cut(p, 20.0) == (p, False) or not mission._cut(p, 20.0)[1]
    d2 = np.asarray(jg.World.from_map(m.replace(explored=np.ones(m.shape, bool)), P).host_field().d2)
    assert mission._blocked(d2, m, np.array([[0.4, 2.0, 2.0]]), 0.55)
    assert not mission._blocked(d2, m, np.array([[2.0, 2.0, 2.0]]), 0.55)
    assert math.isclose(mission._wrap(3 * math.pi / 2), -math.pi / 2)
    # the frontier cut: the prefix before the first unsafe waypoint (the first one always kept)
    safe = np.zeros(m.shape, bool)
    safe[:, :, :] = True
    safe[12:, :, :] = False  # x >= 2.4 m unseen
    q, fc = mission._frontier(p[:20], safe, m)  # x = 0 .. 3.8 m
    assert fc and len(q) == 12 and q[-1, 0] < 2.4
    assert mission._frontier(p[:5], safe, m)[1] is False
    assert math.isclose(mission._heading(np.array([[0.0, 0, 1], [0.0, 1.0, 1]]), (0.0, 0.0, 1.0)), math.pi / 2)
    assert mission._heading(np.array([[0.0, 0, 1], [0.0, 0.0, 2.0]]), (0.0, 0.0, 1.0)) is None


def test_layer_distance_ignores_floor_and_ceiling():
    m = _box_map((30, 25, 20))  # walls at x = 0 and 5.8 m, y = 0 and 4.8 m, floor z = 0, ceiling z = 3.8 m
    occ = np.asarray(m.occupied)
    pos = np.array([[3.0, 2.4, 0.4], [1.0, 2.4, 1.0], [3.0, 2.4, 3.8]])
    d = mission.layer_distance(occ, m.origin, m.voxel, pos)
    np.testing.assert_allclose(d[:2], [2.4, 1.0])  # the nearest wall, although the floor is 0.4 m below
    assert d[2] == 0.0  # in the ceiling's own layer
    empty = np.zeros_like(occ)
    assert np.isinf(mission.layer_distance(empty, m.origin, m.voxel, pos)).all()


def test_start_pose_seed_and_errors():
    sc = scenarios.two_story(small=True)
    r0, yaw = mission.start_pose(sc, jg.TACTICAL, 0)
    np.testing.assert_allclose(r0, [1.0, 1.0, 1.0])
    assert yaw == 0.0
    a, b = mission.start_pose(sc, jg.TACTICAL, 7), mission.start_pose(sc, jg.TACTICAL, 7)
    np.testing.assert_array_equal(a[0], b[0])
    assert a[1] == b[1] and -math.pi <= a[1] < math.pi
    reach = camera.reachable_free(sc.map, sc.start, jg.TACTICAL)
    from jaxguide.voxels import world_to_index

    assert reach[tuple(np.asarray(world_to_index(sc.map, a[0])))]
    sc.start = np.array([0.3, 0.3, 0.3])
    with pytest.raises(mission.MissionError, match="clearance"):
        mission.start_pose(sc, jg.TACTICAL, 0)
    with pytest.raises(mission.MissionError, match="time_limit"):
        mission.run_mission("two_story", small=True, time_limit=-1.0, progress=False)
    with pytest.raises(mission.MissionError, match="scenario name"):
        mission.run_mission("castle", progress=False)
    with pytest.raises(mission.MissionError, match="seed"):
        mission.run_mission("two_story", small=True, seed=-2, progress=False)


def test_params_hash_and_metrics_json():
    assert mission.params_hash(jg.TACTICAL) == mission.params_hash(jg.preset("tactical"))
    assert mission.params_hash(jg.TACTICAL) != mission.params_hash(jg.RECKLESS)
    assert mission.params_hash(jg.TACTICAL) != mission.params_hash(jg.TACTICAL.replace(cam_n_h=25))
    fields = {f: 0.0 for f in mission.MissionMetrics.__dataclass_fields__}
    fields.update(status="MAPPED", scenario="s", preset="p", params_hash="h", version="v", load_average=[1.0],
                  stage_wall_s={}, mean_distance_to_O_m=float("nan"), voxels_per_s=float("inf"))
    d = json.loads(mission.MissionMetrics(**fields).to_json())
    assert d["mean_distance_to_O_m"] is None and d["voxels_per_s"] is None and d["status"] == "MAPPED"


def test_segments_from_events():
    ev = [dict(t=0.0, kind="goal", point=[1, 1, 1], partition=3), dict(t=1.0, kind="turn"),
          dict(t=2.0, kind="replan"), dict(t=3.0, kind="replan"), dict(t=5.0, kind="detected", reached=False, gain=900),
          dict(t=5.0, kind="goal", point=[2, 2, 2], partition=7), dict(t=6.0, kind="hover_fallback"),
          dict(t=9.0, kind="exclude", partition=7, why="not detected within 90 s"),
          dict(t=9.0, kind="goal", point=[3, 3, 3], partition=8)]
    fields = {f: 0.0 for f in mission.MissionMetrics.__dataclass_fields__}
    fields.update(status="TIME_LIMIT", mission_time_s=12.0)
    seg = mission.Mission(mission.MissionMetrics(**fields), {}, ev).segments()
    assert [(s["partition"], s["how"], s["duration_s"]) for s in seg] == [
        (3, "detected", 5.0), (7, "excluded: not detected within 90 s", 4.0), (8, "TIME_LIMIT", 3.0)]
    assert (seg[0]["replans"], seg[0]["turns"], seg[0]["gain"], seg[1]["hover_fallbacks"]) == (2, 1, 900, 1)


def test_load_map_variants_and_errors(tmp_path):
    occ = np.zeros((10, 8, 6), bool)
    occ[4, 4, 2] = True
    f = tmp_path / "bare.npz"
    np.savez(f, occupied=occ, voxel=np.float64(0.25), explored=np.ones_like(occ))
    sc = mapfile.load_map(f, start=(1.0, 1.0, 0.75))
    assert sc.map.shape == (12, 10, 8)  # outside the grid counts as occupied: an occupied shell
    np.testing.assert_allclose(sc.map.voxel, 0.25)
    np.testing.assert_allclose(sc.map.origin, -0.25)
    assert not np.asarray(sc.map.explored).any()  # the stored explored set is ignored ...
    assert np.asarray(mapfile.load_map(f, prior_explored=True).map.explored)[1:-1, 1:-1, 1:-1].all()  # ... unless
    s2 = mapfile.load_map(scenarios.save(scenarios.two_story(small=True), tmp_path / "t.npz"))
    assert s2.name == "two_story" and s2.map.shape == (40, 35, 28)  # a saved scenario: shell already there
    bad = tmp_path / "bad.npz"
    np.savez(bad, occ=occ)
    with pytest.raises(mapfile.MapFileError, match="no 'occupied'"):
        mapfile.load_map(bad)
    np.savez(bad, occupied=occ[0])
    with pytest.raises(mapfile.MapFileError, match="3-D"):
        mapfile.load_map(bad)
    (tmp_path / "junk.npz").write_text("junk")
    with pytest.raises(mapfile.MapFileError, match="not a readable"):
        mapfile.load_map(tmp_path / "junk.npz")


@pytest.mark.parametrize("argv, msg", [
    (["mission", "--scenario", "castle"], "--scenario"),
    (["mission", "--time-limit", "0"], "--time-limit"),
    (["mission", "--seed", "-1"], "--seed"),
    (["mission", "--map", "/nonexistent.npz"], "--map"),
    (["mission", "--prior-explored"], "--prior-explored"),
    (["mission", "--start", "1", "nan", "1"], "--start"),
])
def test_cli_mission_bad_arguments(argv, msg, capsys, tmp_path):
    assert cli.main(argv + ["--out", str(tmp_path), "--no-compile-cache"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and msg in err[0] and err[0].startswith("jaxguide mission: error:")


def test_cli_mission_start_without_clearance(capsys, tmp_path):
    assert cli.main(["mission", "--small", "--start", "0.3", "0.3", "0.3", "--out", str(tmp_path),
                     "--no-progress", "--no-compile-cache"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "clearance" in err[0]


@pytest.mark.slow
def test_small_mission_to_its_end_and_same_seed_same_metrics(tmp_path):
    # replan_choice unforced (the default): the CostModel's work clock (counts, not measured ms) makes the
    # repair/fresh choice reproducible; the ms clock made two unforced runs differ (0.71821 vs 0.71823 explored)
    kw = dict(small=True, time_limit=60.0, progress=False, replan_choice=None)
    a = mission.run_mission("two_story", "tactical", out_dir=tmp_path, **kw)
    m = a.metrics
    assert m.status in mission.END_STATUSES
    assert not m.collision and m.status != "DIVERGED"
    assert m.min_clearance_m > m.uav_radius_m
    assert m.max_roll_deg < m.roll_limit_deg and m.max_pitch_deg < m.pitch_limit_deg
    assert m.goal_points >= 1 and m.explored_of_observable > 0.3
    # explored only grows over the mission
    assert np.all(np.diff(a.arrays["explored_n"]) >= 0)
    for f in ("metrics.json", "mission.npz", "mission_top.png", "mission_time.png"):
        assert (tmp_path / f).exists()
    d = json.loads((tmp_path / "metrics.json").read_text())
    assert d["seed"] == 0 and d["params_hash"] == mission.params_hash(jg.TACTICAL) and d["version"]
    b = mission.run_mission("two_story", "tactical", **kw)
    assert a.deterministic() == b.deterministic()


def _tiny_scenario():
    """Two rooms (3.2 x 2.4 x 2.0 m inside) joined by a 1.6 m door: a mission that ends in seconds."""
    occ = np.zeros((34, 14, 11), bool)
    occ[0], occ[-1], occ[:, 0], occ[:, -1], occ[:, :, 0], occ[:, :, -1] = (True,) * 6
    occ[17, :, :] = True
    occ[17, 3:11, 1:10] = False
    m = make_map(occ, None, voxel=0.2)
    return scenarios.Scenario("tiny", m, np.array([1.4, 1.4, 1.0]), np.array([5.0, 1.4, 1.0]), {}, [], {})


@pytest.mark.slow  # ~2 min on the loaded 2-core machine (select_goal, loop, schedule, camera compiles)
def test_mission_loop_on_a_tiny_map_cheap_controller(tmp_path):
    """The whole loop of run_mission (goals, D* Lite, frontier cut, turns, camera, map updates, stop rules)
    with the pole-placement controller on the rigid-body plant: cheap to compile; same seed, same metrics."""
    from jaxguide.control import Linear
    from sims import quadcopter as quad

    kw = dict(params=P, time_limit=25.0, progress=False, chunk=10, L_max=64, controller=Linear(),
              plant=quad.rigid_plant(P.vehicle), corridors="box", observable_cache=False, replan_choice="repair")
    a = mission.run_mission(_tiny_scenario(), out_dir=tmp_path, profile=True, **kw)
    m = a.metrics
    pr = a.profile  # every stage timed alone on the last chunk's inputs
    stages = {"corridors", "mpc", "physics", "camera", "map_update", "planner", "goals"}
    assert set(pr["ms_per_call"]) == stages and pr["dominant"] in stages
    assert all(v >= 0 and math.isfinite(v) for v in pr["per_sim_s_ms"].values())
    assert pr["predicted_real_time_factor"] > 0
    assert json.loads((tmp_path / "profile.json").read_text())["dominant"] == pr["dominant"]
    assert json.loads((tmp_path / "metrics.json").read_text())["profile"]["dominant"] == pr["dominant"]
    assert m.status in mission.END_STATUSES and m.status not in ("COLLISION", "DIVERGED")
    assert m.goal_points >= 1 and m.explored_voxels > 0
    assert np.all(np.diff(a.arrays["explored_n"]) >= 0)  # explored only grows
    assert 0 < m.explored_of_observable <= 1 and m.mission_time_s <= 25.0 + 1e-9
    kinds = {e["kind"] for e in a.events}
    assert "goal" in kinds
    assert (tmp_path / "metrics.json").exists() and (tmp_path / "mission_top.png").exists()
    b = mission.run_mission(_tiny_scenario(), **kw)
    assert a.deterministic() == b.deterministic()
