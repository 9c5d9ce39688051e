"""The replanning front door (issue 20): repair the D* Lite search or run a fresh A*, by predicted work.

A :class:`Replanner` holds a :class:`~jaxguide.planning.DStarLite` and the current World.  On every
map change (:meth:`Replanner.update`, :meth:`Replanner.add_obstacles`) or move
(:meth:`Replanner.move_start`) the front door predicts the work of the two ways to the new optimal
path and takes the cheaper:

* repair: absorb the change into the D* Lite state and finish its ComputeShortestPath (predicted
  work: the median of the latest observed repairs for changes that met the current path at the same
  place, :func:`bucket_of`: off the path, or the quarter of it, from the start, of its changed node
  nearest the goal; D* Lite's work depends on it);
* fresh: :func:`~jaxguide.planning.astar` on the new World (predicted work: the median of the latest
  observed fresh searches).

A fresh A* costs a fresh A* and nothing else: the D* Lite state absorbs the new World (new weights
of the changed voxels, the tails of the changed edges re-keyed, the whole grid compared when
several Worlds went by) only at the next repair, which then completes it exactly.  Both ways
return the optimal cost (the repair equals a fresh search to 1e-12 relative), so the choice
changes only the time.  :meth:`Replanner.plan` runs one A* beside the initial search (the fresh
searches' first observation); the first change of each bucket is
repaired (a probe: nothing is known yet about such repairs on this map), and so is the change after
``probe_every`` fresh searches in a row (and, symmetrically, a fresh search after ``probe_every``
repairs in a row unless repairs are predicted at most half as costly); the other choices follow the
observations.  What is observed (:attr:`CostModel.clock`) is by default a work figure of counts
(:data:`WORK_COEF`: expanded nodes, changed nodes, recomputed voxels, fitted once to measured CPU
ms), so the choices, and with them the equal-cost paths taken, do not depend on the machine's load;
``clock="ms"`` observes the measured CPU ms instead.  Each choice is appended to
:attr:`Replanner.log` (``choice``, ``probe``, ``bucket``, the two predictions, the measured CPU
``ms``, the counts ``expanded``, ``changed``, ``compared``, ``voxels``, their ``work_ms`` and the
path's ``cost``, inf for a failed replan, which is not observed; the initial entry's ``fresh_seed``
holds the seeding A*'s).  The observations live in a :class:`CostModel`, which copies of the
Replanner share.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from jaxguide.params import Params
from jaxguide.planning._core import Path, StartInObstacleError, guarded
from jaxguide.planning.astar import astar
from jaxguide.planning.dstar_lite import DStarLite

__all__ = ["Replanner", "CostModel", "BUCKETS", "CLOCKS", "WORK_COEF", "bucket_of"]

#: the front door's clock: the process's CPU time (the work itself; on a shared machine wall time
#: also counts the time other processes held the cores, which makes a poor predictor)
_clock = time.process_time

#: what a CostModel observes and predicts: "work", the deterministic work figure of the counts
#: (:data:`WORK_COEF`; the same seed gives the same choices), or "ms", the measured CPU ms (:data:`_clock`)
CLOCKS = ("work", "ms")

#: ms per unit of the work figure (clock "work"): a replan's predicted CPU ms on the calibration machine
#: (2-core x86_64, numba 0.68.1), sum of coefficient x count over
#:
#: * repair: ``expanded`` D* Lite nodes, ``changed`` nodes installed and re-keyed (their predecessors
#:   re-examined), ``compared`` voxels whose weights the install recomputed (the World's changed voxels
#:   after one local update, the whole grid after several Worlds went by), one ``call`` (path extraction,
#:   the start's snap);
#: * fresh: ``expanded`` A* nodes, the grid's ``voxels`` (the weight pass), one ``call``.
#:
#: Fitted by ``benchmarks/replan_work.py`` (results/replan_work.jsonl): 208 repairs and 196 fresh A* on
#: office, random300k and their small variants, both presets, changes of 0-3 cubes on the path, every
#: third step a move, the way forced at random; non-negative least squares of the relative error, 1 and
#: 2 rows off by more than 2x dropped (kernels' first calls, a lost core).  Measured ms 10/50/90 %:
#: repair 0.46 / 13.2 / 108, fresh 2.0 / 15.7 / 21.8; the figure's relative error 10/50/90 %: repair
#: -34 / -11 / +27 %, fresh -23 / -2 / +16 % (per map, medians: repair -23 to +11 %, fresh -15 to +38 %,
#: the worst random_small's fresh searches).  About the spread of the same call's CPU ms on this shared
#: machine; the choice compares the two ways' figures, so only their ratio matters.
WORK_COEF = {"repair": {"expanded": 1.37e-3, "changed": 3.3e-4, "compared": 4.25e-6, "call": 0.37},
             "fresh": {"expanded": 3.8e-4, "voxels": 8.1e-6, "call": 0.62}}


#: where a change meets the current path, as the fraction of the path (from the start) before the
#: changed node on it nearest the goal: the repair's work depends on it (D* Lite's search is rooted at
#: the goal, so a change there invalidates the tree behind it, all the way to the start)
BUCKETS = ("off_path", "0-25%", "25-50%", "50-75%", "75-100%", "unknown")


def bucket_of(hit) -> str:
    """The :data:`BUCKETS` entry of a change: ``hit`` bool[L] marks the current path's voxels (start
    first) whose weight may have changed (None: unknown)."""
    if hit is None or len(hit) == 0:
        return "unknown"
    idx = np.flatnonzero(hit)
    if idx.size == 0:
        return "off_path"
    f = idx[-1] / max(len(hit) - 1, 1)  # the change nearest the goal: D* Lite's tree is rooted there
    return BUCKETS[1 + min(int(f * 4), 3)]


@dataclass
class CostModel:
    """What the front door predicts from: the median of the latest ``window`` observations of each way.

    What is observed is set by ``clock``: "work" (default), the work figure :meth:`work_ms` of the
    replan's counts (expanded nodes, changed nodes, recomputed voxels), deterministic, so the same
    map and change sequence give the same choices and paths (a repair and a fresh A* return equal
    costs but may pick different equal-cost paths); "ms", the measured CPU ms (``_clock``), which
    follows the machine's load.  The probes, streaks and medians are the same for both.

    A median, not a running mean: on a shared machine one search that lost the core for a while
    (2-3x its usual time) must not flip the choice, and a mean of the fresh searches is only
    re-measured when a fresh search is chosen, so one slow outlier could make every later change a
    (slower) repair.  For the same reason both ways are probed: a repair after ``probe_every`` fresh
    searches in a row, and a fresh search after ``probe_every`` repairs in a row unless the repairs are
    predicted at most half a fresh search (then a stale fresh figure cannot change the choice).

    Attributes:
        window: observations kept per way (and per bucket for repairs).
        repair_hist: {bucket: [ms, ...]} observed repairs (work figures or measured ms) per
            :data:`BUCKETS` entry of the change (the whole repair: installing the World, re-keying, the
            search, the path extraction).
        fresh_hist: [ms, ...] observed fresh A* calls.
        repair_ms, fresh_ms, repair_expanded, fresh_expanded: the medians (properties; None until
            measured); the expansions are logged, not used to choose.
        probe_every, fresh_streak, repair_streak: the probe period and the current runs of each way.
        force: "repair" or "fresh" to override the prediction (tests), None to predict.
        clock: "work" or "ms" (:data:`CLOCKS`), what is observed; checked at construction.
        work_coef: {way: {count: ms per unit}} of the work figure (default :data:`WORK_COEF`).
    """

    window: int = 8
    probe_every: int = 16
    fresh_streak: int = 0
    repair_streak: int = 0
    repair_hist: dict = field(default_factory=dict)
    fresh_hist: list = field(default_factory=list)
    repair_exp_hist: dict = field(default_factory=dict)
    fresh_exp_hist: list = field(default_factory=list)
    force: str | None = None
    clock: str = "work"
    work_coef: dict = field(default_factory=lambda: {w: dict(c) for w, c in WORK_COEF.items()})

    def __post_init__(self):
        if self.clock not in CLOCKS:
            raise ValueError(f"CostModel.clock must be one of {CLOCKS}, got {self.clock!r}")
        if self.force not in (None, "repair", "fresh"):
            raise ValueError(f"CostModel.force must be None, 'repair' or 'fresh', got {self.force!r}")

    def work_ms(self, choice: str, expanded: int, changed: int = 0, compared: int = 0, voxels: int = 0) -> float:
        """The work figure (ms, :attr:`work_coef`, default :data:`WORK_COEF`) of a replan by ``choice``
        from its counts: expanded nodes, changed nodes installed and re-keyed, voxels whose weights the
        install recomputed (``compared``), the grid's voxels (a fresh A*'s weight pass), plus one call."""
        n = {"expanded": expanded, "changed": changed, "compared": compared, "voxels": voxels, "call": 1}
        return float(sum(c * n[k] for k, c in self.work_coef[choice].items()))

    def _push(self, hist: list, x: float):
        hist.append(float(x))
        del hist[: max(len(hist) - self.window, 0)]

    def observe(self, choice: str, expanded: int, ms: float, bucket: str = "unknown", work_ms: float | None = None):
        """Record a replan by ``choice``: its measured ``ms`` (clock "ms") or its ``work_ms`` (clock "work",
        :meth:`work_ms`; required there)."""
        if self.clock == "work":
            if work_ms is None:
                raise ValueError("CostModel(clock='work').observe needs work_ms (CostModel.work_ms of the counts)")
            ms = work_ms
        if choice == "repair":
            self._push(self.repair_hist.setdefault(bucket, []), ms)
            self._push(self.repair_exp_hist.setdefault(bucket, []), expanded)
        else:
            self._push(self.fresh_hist, ms)
            self._push(self.fresh_exp_hist, expanded)

    @staticmethod
    def _median(h):
        return float(np.median(h)) if h else None

    @property
    def repair_ms(self) -> dict:
        return {b: self._median(h) for b, h in self.repair_hist.items()}

    @property
    def fresh_ms(self):
        return self._median(self.fresh_hist)

    @property
    def repair_expanded(self) -> dict:
        return {b: self._median(h) for b, h in self.repair_exp_hist.items()}

    @property
    def fresh_expanded(self):
        return self._median(self.fresh_exp_hist)

    def predict(self, bucket: str = "unknown"):
        """(predicted repair ms, predicted fresh ms) for a change in ``bucket`` (work figures with clock
        "work"); None where nothing is known."""
        if self.force is not None:
            return (0.0, 1.0) if self.force == "repair" else (1.0, 0.0)
        return self._median(self.repair_hist.get(bucket)), self.fresh_ms

    def choose(self, bucket: str = "unknown") -> tuple[str, bool, float | None, float | None]:
        """(choice, probe, predicted repair ms, predicted fresh ms) for a change in ``bucket``."""
        rep, fre = self.predict(bucket)
        if self.force is not None:
            return self.force, False, rep, fre
        if rep is None or fre is None or self.fresh_streak >= self.probe_every:
            return "repair", True, rep, fre  # nothing known of such repairs (or fresh), or a repair probe
        if self.repair_streak >= self.probe_every and rep > 0.5 * fre:
            return "fresh", True, rep, fre  # re-measure the fresh searches
        return ("repair" if rep <= fre else "fresh"), False, rep, fre

    def count(self, choice: str):
        """Advance the streaks after a replan by ``choice``."""
        self.fresh_streak = self.fresh_streak + 1 if choice == "fresh" else 0
        self.repair_streak = self.repair_streak + 1 if choice == "repair" else 0


class Replanner:
    """Front door of replanning: D* Lite repair or fresh A*, whichever is predicted cheaper.

    Args:
        world: a :class:`jaxguide.World` (or what :class:`~jaxguide.planning.DStarLite` accepts).
        start, goal: float[3] world positions (m).
        params: jaxguide.Params.
        model: a :class:`CostModel` to share (default: a new one).
        **kw: ``connectivity``, ``danger``, ``bias_mode``, ``throw`` as in :func:`~jaxguide.planning.astar`.

    :meth:`plan` runs the initial search (D* Lite's: the state later repairs start from);
    :meth:`update` (a new World or O mask), :meth:`add_obstacles` and :meth:`move_start` return the
    optimal :class:`Path` by the predicted cheaper way and log the choice.
    """

    def __init__(self, world, start, goal, params: Params, *, model: CostModel | None = None, **kw):
        self.ds = DStarLite(world, start, goal, params, **kw)
        self.params = params
        self.kw = {k: v for k, v in kw.items() if k in ("connectivity", "danger", "bias_mode")}
        self.throw = self.ds.throw
        self.goal_pos = np.asarray(goal, float)
        self.model = model if model is not None else CostModel()
        self.log: list[dict] = []
        self._pending = None  # a World the D* Lite state has not absorbed yet (after fresh searches)
        self._path_flat = None  # the last path's voxels (flat C-order indices, start first)
        self._bucket = "unknown"  # where the latest change meets that path

    def copy(self) -> Replanner:
        """An independent copy (its own D* Lite state and log) sharing the cost model and the World."""
        import copy

        memo = {id(self.model): self.model}
        for w in (self.ds.world, self._pending):
            if w is not None:
                memo[id(w)] = w
        return copy.deepcopy(self, memo)

    @property
    def world(self):
        """The current World (the latest installed or waiting to be installed in the D* Lite state)."""
        return self._pending if self._pending is not None else self.ds.world

    def _start_pos(self) -> np.ndarray:
        gr = self.ds.grid
        return gr.to_world(gr.unlin(self.ds.anchor))

    def plan(self) -> Path:
        """The initial search (D* Lite's, the state later repairs start from) and, to seed the
        prediction of a fresh search, one A* on the same map (when the model has none yet), observed
        as its work figure or its measured ms (:attr:`CostModel.clock`)."""
        t0 = _clock()
        p = self.ds.plan()
        ms = (_clock() - t0) * 1e3
        seed = None  # the fresh A* that seeds the prediction: its ms, counts and work figure
        if np.isfinite(p.cost):
            self._path_flat = np.ravel_multi_index(tuple(np.asarray(p.indices).T), self.ds.grid.shape)
            if self.model.fresh_ms is None:
                t0 = _clock()
                a = self._fresh()
                f_ms = (_clock() - t0) * 1e3
                if np.isfinite(a.cost):
                    seed = {"expanded": int(a.expanded), "voxels": int(self.ds.grid.w.size)}
                    seed.update(ms=f_ms, work_ms=self.model.work_ms("fresh", **seed))
                    self.model.observe("fresh", seed["expanded"], f_ms, work_ms=seed["work_ms"])
        self.log.append({"choice": "initial", "ms": ms, "expanded": int(p.expanded),
                         **({"fresh_seed": seed} if seed is not None else {})})
        return p

    def _fresh(self) -> Path:
        ds = self.ds
        w = self.world
        src, extra = (w, {}) if w is not None else (ds._d2, {"voxel": ds.grid.voxel, "origin": ds.grid.origin})
        return astar(src, self._start_pos(), self.goal_pos, self.params, throw=self.throw, **self.kw, **extra)

    def update(self, world, start=None) -> Path:
        """Install a new map (a World, e.g. ``world.update(...)``, or an O mask) and replan; with
        ``start`` float[3] (m) the UAV's new position too, in the same replan (what a mission does after
        each flown chunk: one repair or one fresh search, not two)."""
        prev = self.world
        new = self.ds._world_of(world, prev)
        hit = None
        if self._path_flat is not None and prev is not None:
            # the path's voxels whose distance changed below the planner's cap (where a weight can change):
            # O(path length), both host fields are at hand (the local update hands the new one on)
            d_old = prev.host_field().d2.reshape(-1)[self._path_flat]
            d_new = new.host_field().d2.reshape(-1)[self._path_flat]
            hit = (d_new != d_old) & (np.minimum(d_new, d_old) <= self.ds.cap)
        self._bucket = bucket_of(hit)
        self._pending = new
        if start is not None:
            failed = guarded(self.throw, lambda: self._set_anchor(start))
            if failed is not None:
                return failed
        return self._replan()

    def _set_anchor(self, start) -> None:
        """Record the UAV's voxel at start float[3] (m), checked against the current World's O: with a
        World pending (after fresh searches) the D* Lite state's O is older, and a voxel freed since
        would be refused (the next repair re-checks the start on the installed World).

        Raises:
            ValueError: outside the map; StartInObstacleError: the voxel lies in the current O.
        """
        if self._pending is None:
            return self.ds.set_anchor(start)
        gr = self.ds.grid
        si = gr.to_index(start, "new_start")
        if self._pending.host_field().O[si]:
            raise StartInObstacleError(f"new_start {np.asarray(start).tolist()} m (voxel {si}) lies in O")
        self.ds.anchor = int(gr.lin(si))
        return None

    def set_danger(self, danger) -> Path:
        """Replace Algorithm 3.3's danger set (bool[nx, ny, nz] or None) for both ways (the D* Lite state,
        after absorbing a pending World, and later fresh searches); returns the repaired path."""
        self.kw["danger"] = danger
        self._absorb()
        return self.ds.set_danger(danger)

    def add_obstacles(self, idx) -> Path:
        """Add O voxels int[K, 3] (occupied and explored) and replan."""
        idx = self.ds._as_idx(idx)
        w = self.world
        O_new = (np.asarray(w.host_field().O) if w is not None else self.ds.O).copy()
        O_new[tuple(idx.T)] = True
        return self.update(O_new)

    def _absorb(self) -> int:
        """Install the pending World in the D* Lite state and re-key the changed edges' tails."""
        ds = self.ds
        if self._pending is None:
            return 0
        ds.timing = {}
        changed, member = ds._install(self._pending)
        self._pending = None
        ds._queue_changes(changed, member)
        return int(changed.size)

    def _repair(self, counts: dict) -> Path:
        self.ds.timing = {}
        counts["changed"] = self._absorb()
        counts["compared"] = int(self.ds.timing.get("compared", 0))  # 0: nothing was pending
        return self.ds.path(self.ds._finish())

    def move_start(self, new_start) -> Path:
        """Move the UAV to new_start float[3] (m) and replan (a start in O raises / fails as in D* Lite)."""
        failed = guarded(self.throw, lambda: self._set_anchor(new_start))
        self._bucket = "off_path" if self._pending is None else self._bucket
        return failed if failed is not None else self._replan()

    def _replan(self) -> Path:
        m = self.model
        b = self._bucket
        choice, probe, rep, fre = m.choose(b)
        counts = {"changed": 0, "compared": 0}
        t0 = _clock()
        p = guarded(self.throw, lambda: self._repair(counts)) if choice == "repair" else self._fresh()
        ms = (_clock() - t0) * 1e3
        n = {"expanded": int(p.expanded), **counts, "voxels": int(self.ds.grid.w.size) if choice == "fresh" else 0}
        work = m.work_ms(choice, **n)
        if np.isfinite(p.cost):
            m.observe(choice, n["expanded"], ms, b, work_ms=work)
            self._path_flat = np.ravel_multi_index(tuple(np.asarray(p.indices).T), self.ds.grid.shape)
        m.count(choice)
        self.log.append({"choice": choice, "probe": bool(probe), "bucket": b, "predicted_repair_ms": rep,
                         "predicted_fresh_ms": fre, "ms": ms, **n, "work_ms": work, "cost": float(p.cost)})
        return p
