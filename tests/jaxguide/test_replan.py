"""The replanning front door: its clock (CostModel.clock: the work figure makes the choices reproducible,
measured ms does not), its work figure, a move while a World is pending."""

import numpy as np
import planning_maps as maps  # registered by tests/conftest.py
import pytest

import jaxguide
from jaxguide.planning import astar, replan
from jaxguide.planning.replan import CLOCKS, WORK_COEF, CostModel, Replanner
from jaxguide.status import ok

STEPS = 14  # enough changes for every bucket's probe and then choices by the prediction


def _noisy_clock(seed):
    """A process clock whose every reading advances by a random 0.01-100 ms (log-uniform)."""
    rng = np.random.default_rng(seed)
    t = [0.0]

    def clock():
        t[0] += 10.0 ** rng.uniform(-5, -1)  # s
        return t[0]

    return clock


def _sequence(monkeypatch, clock, noise_seed, preset="reckless", map_seed=5):
    """One Replanner on an aisle map through STEPS map changes (a box of O on or beside the path, and
    the box of two steps before removed, so the aisle stays open; the start moves one voxel along the
    path every fourth step); returns it and its paths (indices, cost), each checked against a fresh A*."""
    monkeypatch.setattr(replan, "_clock", _noisy_clock(noise_seed))
    rng = np.random.default_rng(map_seed)
    p = maps.PRESETS[preset]
    amap = maps.random_aisle_map(rng, preset)
    O = amap.O.copy()
    world = jaxguide.World.from_map(jaxguide.make_map(O, True, voxel=amap.voxel), p)
    s, t = amap.world(amap.start), amap.world(amap.goal)
    rp = Replanner(world, s, t, p, model=CostModel(clock=clock), throw=False)
    got = rp.plan()
    paths, start_idx, boxes = [(got.indices.tolist(), got.cost)], np.asarray(amap.start), []
    for step in range(STEPS):
        if step % 4 == 3 and len(got) > 2:
            start_idx = np.asarray(got.indices[1])
            got = rp.move_start(amap.world(start_idx))
        else:
            ref = got.indices if len(got) > 2 else np.array([start_idx, amap.goal])
            c = ref[int(rng.integers(0, len(ref)))] + rng.integers(-1, 2, size=3)
            box = maps.block(np.clip(c, 0, np.asarray(O.shape) - 1), rng.integers(0, 2, size=3), O.shape)
            boxes.append(box)
            O = amap.O.copy()
            for b in boxes[-2:]:
                O[tuple(b.T)] = True
            O[tuple(start_idx)] = O[tuple(amap.goal)] = False  # the UAV's and the goal's voxels stay free
            got = rp.update(O)
        want = astar(rp.world, amap.world(start_idx), t, p, throw=False)
        assert ok(got.status) == ok(want.status)
        if ok(want.status):  # either way the optimal cost (the repair equals a fresh search)
            assert got.cost == pytest.approx(want.cost, rel=1e-12)
        paths.append((got.indices.tolist(), got.cost))
    return rp, paths


def _choices(rp):
    return [(e["choice"], e.get("probe")) for e in rp.log]


def test_work_clock_is_reproducible_and_ms_follows_the_clock(monkeypatch):
    a, pa = _sequence(monkeypatch, "work", 1)
    b, pb = _sequence(monkeypatch, "work", 2)  # other clock readings: the same choices and paths
    assert len(a.log) > 8 and {e["choice"] for e in a.log[1:]} == {"repair", "fresh"}
    assert sum(not e["probe"] for e in a.log[1:]) >= 3  # choices by the prediction, not only probes
    assert _choices(a) == _choices(b) and pa == pb
    assert [e["work_ms"] for e in a.log[1:]] == [e["work_ms"] for e in b.log[1:]]
    assert [e["ms"] for e in a.log] != [e["ms"] for e in b.log]  # the noise reached the log
    # the measured-ms model with the same two clocks: its choices follow the readings
    c, _ = _sequence(monkeypatch, "ms", 1)
    d, _ = _sequence(monkeypatch, "ms", 2)
    assert _choices(c) != _choices(d)
    for e in c.log[1:]:  # each choice by the prediction takes the way of the smaller median of readings
        if not e["probe"] and e["predicted_repair_ms"] is not None:
            assert e["choice"] == ("repair" if e["predicted_repair_ms"] <= e["predicted_fresh_ms"] else "fresh")


def test_work_figure_of_the_counts(monkeypatch):
    rp, _ = _sequence(monkeypatch, "work", 3, preset="tactical", map_seed=7)
    m, seed = rp.model, rp.log[0]["fresh_seed"]
    f, r = WORK_COEF["fresh"], WORK_COEF["repair"]
    assert seed["work_ms"] == pytest.approx(f["expanded"] * seed["expanded"] + f["voxels"] * seed["voxels"]
                                            + f["call"], rel=1e-12)
    entries = rp.log[1:]
    assert {e["choice"] for e in entries} == {"repair", "fresh"}
    for e in entries:
        if e["choice"] == "repair":
            want = (r["expanded"] * e["expanded"] + r["changed"] * e["changed"] + r["compared"] * e["compared"]
                    + r["call"])
        else:
            want = f["expanded"] * e["expanded"] + f["voxels"] * e["voxels"] + f["call"]
        assert e["work_ms"] == pytest.approx(want, rel=1e-12) and e["work_ms"] > 0.0
        if e["choice"] == "fresh":  # a fresh search installs nothing; its weight pass covers the grid
            assert e["changed"] == e["compared"] == 0 and e["voxels"] == rp.ds.grid.w.size
        else:
            assert e["voxels"] == 0 and e["compared"] >= e["changed"] >= 0
    # what the model holds are these figures, not the (noisy) readings
    done = [e for e in entries if np.isfinite(e["cost"])]  # a failed replan is not observed
    fresh = [seed["work_ms"]] + [e["work_ms"] for e in done if e["choice"] == "fresh"]
    assert m.fresh_hist == fresh[-m.window:]
    for b, h in m.repair_hist.items():
        assert h == [e["work_ms"] for e in done if e["choice"] == "repair" and e["bucket"] == b][-m.window:]


def test_clock_validated():
    assert CLOCKS == ("work", "ms") and CostModel().clock == "work"
    with pytest.raises(ValueError, match=r"CostModel.clock must be one of \('work', 'ms'\), got 'wall'"):
        CostModel(clock="wall")
    with pytest.raises(ValueError, match="CostModel.force"):
        CostModel(force="fast")
    with pytest.raises(ValueError, match="needs work_ms"):
        CostModel().observe("fresh", 10, 1.0)


def test_move_with_a_world_pending_checks_the_current_O():
    """A fresh search leaves its World pending; a move onto a voxel that World freed (in O in the D*
    Lite state's older World) is accepted, and one onto a voxel it occupies is refused."""
    rng = np.random.default_rng(3)
    p = maps.PRESETS["tactical"]
    amap = maps.random_aisle_map(rng, "tactical")
    O = amap.O.copy()
    world = jaxguide.World.from_map(jaxguide.make_map(O, True, voxel=amap.voxel), p)
    s, t = amap.world(amap.start), amap.world(amap.goal)
    rp = Replanner(world, s, t, p, model=CostModel(force="repair"), throw=False)
    first = rp.plan()
    v = np.asarray(first.indices[len(first) // 2])
    O2 = O.copy()
    O2[tuple(v)] = True
    assert ok(rp.update(O2).status)  # repaired: the D* Lite state holds v in O
    rp.model.force = "fresh"
    assert ok(rp.update(O).status) and rp._pending is not None  # v free again, in the pending World only
    got = rp.move_start(amap.world(v))
    want = astar(rp.world, amap.world(v), t, p, throw=False)
    assert ok(want.status) and ok(got.status) and got.cost == pytest.approx(want.cost, rel=1e-12)
    rp.model.force = "repair"  # the repair installs the World and agrees
    assert rp.move_start(amap.world(v)).cost == pytest.approx(want.cost, rel=1e-12)
    u = np.asarray(first.indices[len(first) // 2 + 1])  # a neighbour of v on the first path
    O3 = O.copy()
    O3[tuple(u)] = True
    rp.model.force = "fresh"
    assert ok(rp.update(O3).status) and rp._pending is not None  # u in O in the pending World only
    bad = rp.move_start(amap.world(u))
    assert not ok(bad.status) and "lies in O" in bad.message
