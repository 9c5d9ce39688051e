"""Sweeps: many parameter sets over many cases as one compiled closed-loop program, chunk by chunk.

::

    res = sweep(members, cases, memory_mb=1024, out="runs/sweep.jsonl")
    res.matrix("tracking")          # f[n_members, n_cases]

Members (a list of :class:`jaxguide.Params`) are grouped by everything that fixes a shape or is not
vmapped (:func:`group_key`): the static fields (horizon n_t nu_s, n_az, n_el, K_H, switches...), the
leaf shapes, the vehicle (the plant is shared by a batch) and, when ``cases`` is a function
``cases(params) -> list[Case]``, the planner and trajectory parameters (mu6-mu8, clearance and
Algorithm 3.3 fields, nominal speed, n_t, dT; LPA* runs on the host, so each group re-plans its paths:
the outer loop over precomputed paths).  The sweep says so: ``res.groups`` lists each group's key
and members.  Within a group, every (member, case) pair of cases sharing a plant model, world and
trajectory is one element of a batch; elements run in chunks of one fixed size (the last one
padded by repeating its last element), so a group compiles ``ClosedLoop.run`` once and every chunk
reuses that executable.  The chunk size fits ``memory_mb`` (an estimate: the batch's loop state and
records per member, times :data:`WORK_FACTOR` for the solver's temporaries).  With several local
devices the chunk is rounded to a multiple of their count and the batch axis is sharded over them
(``jax.sharding.NamedSharding``; shared leaves replicated).

Results: one row per (member, case) with every objective of :mod:`tuning.objectives` and the flight's
outcome.  With ``out`` each finished chunk appends one JSON line (the sweep's hash, group, batch,
chunk, elements, case seeds, rows); a rerun with the same sweep (same hash) skips the chunks already in
the file, so an interrupted sweep resumes.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import time
from dataclasses import dataclass, field

import jax
import numpy as np

from jaxguide.params import Params
from jaxguide.planning.safety import SAFETY_FIELDS
from jaxguide.trajectory import TRAJECTORY_FIELDS
from tuning import objectives as obj
from tuning.cases import Case, apply_wind, plant_vehicle

WORK_FACTOR = 8  #: solver temporaries per member, in units of its state + records (an estimate)
#: what shapes the planned path and its schedule (the planner's, Algorithm 3.3's and the trajectory stage's)
#: (the graph planner's fields, as jaxguide.planning checks them, plus the safety bias's and the trajectory stage's)
_GRAPH_FIELDS = ("mu6", "mu7", "mu8", "M", "M1", "radius", "voxel", "n_az", "n_el", "extra_clearance", "connectivity")
PLANNER_FIELDS = tuple(dict.fromkeys(_GRAPH_FIELDS + SAFETY_FIELDS + TRAJECTORY_FIELDS))


def _vals(p: Params, names):
    out = []
    for n in names:
        obj_ = p.vehicle if n in p.vehicle.__dataclass_fields__ else p.guidance
        out.append(np.asarray(getattr(obj_, n)).tolist())
    return tuple(json.dumps(v) for v in out)


def group_key(p: Params, replans: bool) -> tuple:
    """What must be equal within a group: tree structure (static fields), leaf shapes, the vehicle and,
    when the cases are re-planned per group, the planner and trajectory parameters."""
    leaves, tree = jax.tree_util.tree_flatten(p)
    key = (tree, tuple(np.shape(a) for a in leaves), _vals(p, list(p.vehicle.__dataclass_fields__)))
    return key + (_vals(p, PLANNER_FIELDS),) if replans else key


def _describe(p: Params, replans: bool) -> dict:
    g = p.guidance
    d = {"n_t": g.n_t, "nu_s": g.nu_s, "horizon": g.horizon, "n_az": g.n_az, "n_el": g.n_el, "K_H": g.K_H}
    if replans:
        d.update({n: json.loads(v) for n, v in zip(PLANNER_FIELDS, _vals(p, PLANNER_FIELDS), strict=True)})
    return d


def stack(members) -> Params:
    """Parameter sets stacked along a leading axis (every leaf; the static fields must agree)."""
    return jax.tree_util.tree_map(lambda *a: np.stack([np.asarray(x) for x in a]), *members)


@dataclass
class SweepResult:
    """Rows (one dict per member and case), the groups, compile and chunk counts, timing."""

    rows: list
    groups: list
    n_members: int
    n_cases: int
    chunk: int
    chunks_run: int
    chunks_skipped: int
    compiles: int
    wall_s: float
    devices: int
    info: dict = field(default_factory=dict)

    def matrix(self, name: str) -> np.ndarray:
        """f[n_members, n_cases] of objective ``name`` (NaN where missing)."""
        M = np.full((self.n_members, self.n_cases), np.nan)
        for r in self.rows:
            M[r["member"], r["case"]] = r[name]
        return M

    def weighted(self, weights: dict) -> np.ndarray:
        """f[n_members, n_cases] of sum_k w_k objective_k."""
        return sum(w * self.matrix(k) for k, w in weights.items())


def _hash(members, cases_desc, steps) -> str:
    h = hashlib.sha256()
    for p in members:
        h.update(p.to_json(indent=None).encode())
    h.update(json.dumps([cases_desc, steps], sort_keys=True).encode())
    return h.hexdigest()[:16]


def _done_chunks(path, digest):
    done = {}
    if path is None or not os.path.exists(path):
        return done
    with open(path) as f:
        for line in f:
            try:
                d = json.loads(line)
            except json.JSONDecodeError:
                continue  # a line cut short by an interruption: that chunk reruns
            if d.get("sweep") == digest and d.get("type") == "chunk":
                done[(d["group"], d["batch"], d["chunk"])] = d["rows"]
    return done


def _bytes(tree) -> int:
    return int(sum(np.prod(np.shape(a)) * np.dtype(a.dtype).itemsize for a in jax.tree_util.tree_leaves(tree)))


def _shard(state, mesh):
    from jax.sharding import NamedSharding, PartitionSpec

    rep, bat = NamedSharding(mesh, PartitionSpec()), NamedSharding(mesh, PartitionSpec("b"))
    kw = {}
    for f in dataclasses.fields(state):
        if f.name in ("n_sub", "mapped"):
            continue
        s = bat if f.name in state.mapped else rep
        kw[f.name] = jax.tree_util.tree_map(lambda a, s=s: jax.device_put(a, s) if isinstance(a, jax.Array) else a,
                                            getattr(state, f.name))
    return dataclasses.replace(state, **kw)


def _replicate(tree, mesh):
    from jax.sharding import NamedSharding, PartitionSpec

    rep = NamedSharding(mesh, PartitionSpec())
    return jax.tree_util.tree_map(lambda a: jax.device_put(a, rep) if isinstance(a, jax.Array) else a, tree)


def run_count() -> int:
    """Compiled executables of the batched closed loop so far (the sweep's compile counter)."""
    from sims import closed_loop

    return closed_loop._run_batch._cache_size()


def sweep(members, cases, *, memory_mb: float = 1024.0, chunk: int | None = None, out=None, progress: bool = True,
          mpc=None, corridors: str = "bubble_bath", goal_hold: float = 2.0, devices=None,
          keep_states: bool = False, backend: str = "local") -> SweepResult:
    """Fly every member over every case (see the module docstring).

    Args:
        members: list of :class:`jaxguide.Params` (validated when the loop resets).
        cases: list of :class:`tuning.cases.Case` (the same for all members), or ``cases(params)``
            returning one (re-planned per group of planner parameters; the same number of cases each).
        memory_mb: memory budget of one chunk (MB), > 0.
        chunk: fixed chunk size (elements per batch) instead of the budget.
        out: JSONL file (appended; resumable) or None.
        progress: a tqdm bar over the elements.
        mpc: the controller (default ``jaxguide.MPC()``); corridors: "bubble_bath" or "box".
        goal_hold: seconds at the goal before a member is done.
        devices: devices to shard over (default ``jax.local_devices()``).
        backend: "local" (this process, sharded over ``devices``) or "ray" (each chunk one Ray task on the
            cluster of ``ray.init()``, one jitted vmapped chunk per task; install the ``tune`` extra).
        keep_states: also keep each element's MPC-rate states (``res.info["x"][(member, case)]`` f[steps, 12]).
    Returns:
        :class:`SweepResult`.
    """
    from tqdm.auto import tqdm

    import jaxguide as jg
    from sims import quadcopter as quad
    from sims.closed_loop import ClosedLoop

    members = list(members)
    if not members:
        raise ValueError("sweep: members must be a non-empty list of jaxguide.Params")
    if not memory_mb > 0:
        raise ValueError(f"sweep: memory_mb = {memory_mb} must be > 0")
    if chunk is not None and chunk < 1:
        raise ValueError(f"sweep: chunk = {chunk} must be an integer >= 1")
    if backend not in ("local", "ray"):
        raise ValueError(f"sweep: backend {backend!r} is not one of local, ray")
    if backend == "ray":
        try:
            import ray
        except ImportError:
            raise ImportError("sweep(backend='ray') needs Ray: pip install 'jaxguide[tune]'") from None
        if not ray.is_initialized():
            raise RuntimeError("sweep(backend='ray'): call ray.init(...) first (a local or a cluster address)")
    replans = callable(cases)
    devices = list(jax.local_devices() if devices is None else devices)
    n_dev = len(devices)
    mesh = jax.sharding.Mesh(np.array(devices), ("b",)) if n_dev > 1 else None
    mpc = jg.MPC() if mpc is None else mpc
    t0 = time.perf_counter()
    groups: dict = {}
    for i, p in enumerate(members):
        groups.setdefault(group_key(p, replans), []).append(i)
    group_cases = [(idx, cases(members[idx[0]]) if replans else list(cases)) for idx in groups.values()]
    n_cases = len(group_cases[0][1])
    if any(len(cs) != n_cases for _, cs in group_cases) or n_cases == 0:
        raise ValueError("sweep: every group needs the same (non-zero) number of cases")
    desc = [[c.name, c.seed, c.steps, c.plant_key, np.asarray(c.wind).tolist()] for c in group_cases[0][1]]
    digest = _hash(members, desc, None)
    done = _done_chunks(out, digest)
    compiles0 = run_count()
    rows, ginfo, xs = [], [], {}
    n_skip = 0
    total = len(members) * n_cases
    bar = tqdm(total=total, desc="sweep", unit="rollout", disable=not progress)
    size = None
    pending = []
    counts = {"run": 0}

    def finish(key, part, cs, outs):
        chunk_rows = []
        for (i, ci), (vals, x) in zip(part, outs, strict=True):
            if keep_states:
                xs[(i, ci)] = x
            chunk_rows.append({"member": i, "case": ci, "case_name": cs[ci].name, "seed": cs[ci].seed, **vals})
        rows.extend(chunk_rows)
        counts["run"] += 1
        bar.update(len(part))
        if out is not None:
            gi, bi, k = key
            line = {"type": "chunk", "sweep": digest, "group": gi, "batch": bi, "chunk": k,
                    "elements": [list(e) for e in part], "seeds": [cs[ci].seed for _, ci in part],
                    "rows": chunk_rows}  # fmt: skip
            with open(out, "a") as f:
                f.write(json.dumps(line) + "\n")

    for gi, (idx, cs) in enumerate(group_cases):
        rep = members[idx[0]]
        ginfo.append({"group": gi, "members": idx, "static": _describe(rep, replans)})
        batches: dict = {}
        for ci, c in enumerate(cs):
            batches.setdefault((c.plant_key, id(c.world), id(c.traj), c.steps), []).append(ci)
        plants = {}
        for bi, (bkey, cidx) in enumerate(batches.items()):
            c0 = cs[cidx[0]]
            elems = [(i, ci) for i in idx for ci in cidx]
            if bkey[0] not in plants:
                plants[bkey[0]] = quad.mjx_plant(plant_vehicle(rep.vehicle, c0))
                if mesh is not None:  # the shared plant model replicated on every device (NumPy leaves stay)
                    plants[bkey[0]] = _replicate(plants[bkey[0]], mesh)
            plant = plants[bkey[0]]
            loop = ClosedLoop(plant, mpc, corridors=corridors)
            if size is None:  # one chunk size for the whole sweep: one executable per group
                if chunk is None:  # from the budget, no larger than the sweep
                    size = min(_chunk_size(loop, rep, c0, memory_mb), max(total, 1))
                else:  # as given, even past the sweep's size: a later sweep of the same chunk reuses the executable
                    size = chunk
                size = n_dev * math.ceil(size / n_dev)
            n_chunks = math.ceil(len(elems) / size)
            for k in range(n_chunks):
                part = elems[k * size:(k + 1) * size]
                if (gi, bi, k) in done:
                    rows.extend(done[(gi, bi, k)])
                    n_skip += 1
                    bar.update(len(part))
                    continue
                padded = part + [part[-1]] * (size - len(part))
                args = ([members[i] for i, _ in padded], [cs[ci] for _, ci in padded], len(part), goal_hold)
                if backend == "ray":
                    pv = plant_vehicle(rep.vehicle, c0)
                    pending.append(((gi, bi, k), part, cs, _ray_task().remote(pv, mpc, corridors, *args)))
                else:
                    finish((gi, bi, k), part, cs, _fly_chunk(loop, plant, *args, mesh=mesh))
    if backend == "ray":
        import ray

        for key, part, cs, fut in pending:
            finish(key, part, cs, ray.get(fut))
    bar.close()
    rows.sort(key=lambda r: (r["member"], r["case"]))
    return SweepResult(rows, ginfo, len(members), n_cases, int(size or 0), counts["run"], n_skip,
                       run_count() - compiles0 if backend == "local" else 0,
                       time.perf_counter() - t0, n_dev, {"sweep": digest, "work_factor": WORK_FACTOR, "x": xs})


def _fly_chunk(loop, plant, members, cases, n_real: int, goal_hold: float, mesh=None):
    """One chunk: reset a batch of (member, case) elements, apply the wind, run, score the first ``n_real``.

    Returns a list of (values dict: objectives and outcome, MPC-rate states f[steps, 12]).
    """
    from sims.metrics import Metrics

    c0 = cases[0]
    state = loop.reset(stack(members), np.stack([c.x0 for c in cases]), c0.traj, c0.world, goal_hold=goal_hold)
    state = dataclasses.replace(state, plant=apply_wind(plant, state.plant, np.stack([c.wind for c in cases])))
    if mesh is not None:
        state = _shard(state, mesh)
    state, rec = loop.run(state, c0.steps)
    rec = jax.tree_util.tree_map(np.asarray, rec)
    fin = jax.tree_util.tree_map(np.asarray, state)
    outs = []
    for e in range(n_real):
        pick = lambda a, e=e: a[e]
        rec_e = jax.tree_util.tree_map(pick, rec)
        st_e = dataclasses.replace(fin, **{f: jax.tree_util.tree_map(pick, getattr(fin, f))
                                           for f in ("goal_time", "status", "n_phys", "n_clamped", "n_infeas")})
        m = Metrics.of(rec_e, c0.world, members[e], st_e, float(np.asarray(plant.h)))
        vals = obj.evaluate(rec_e, m, cases[e], members[e])
        vals.update(reached_goal=m.reached_goal, diverged=m.diverged, collision=m.collision,
                    final_status=m.final_status)
        outs.append((vals, np.asarray(rec_e.x)))
    return outs


_WORKER_LOOPS: dict = {}


def _ray_chunk(plant_vehicle_, mpc, corridors, members, cases, n_real, goal_hold):
    """A Ray task: one chunk on a worker (its plant and loop built once per worker process and reused, so the
    worker compiles once per group)."""
    jax.config.update("jax_enable_x64", True)
    from sims import quadcopter as quad
    from sims.closed_loop import ClosedLoop

    key = (Params(plant_vehicle_).to_json(indent=None), repr(mpc), corridors)
    if key not in _WORKER_LOOPS:
        plant = quad.mjx_plant(plant_vehicle_)
        _WORKER_LOOPS[key] = (ClosedLoop(plant, mpc, corridors=corridors), plant)
    loop, plant = _WORKER_LOOPS[key]
    return _fly_chunk(loop, plant, members, cases, n_real, goal_hold)


def _ray_task():
    import ray

    return ray.remote(_ray_chunk)


def _chunk_size(loop, p: Params, case: Case, memory_mb: float) -> int:
    """Members per chunk within ``memory_mb``: WORK_FACTOR x (state + records) per member (estimated)."""
    st = jax.eval_shape(lambda: loop.reset(stack([p]), case.x0[None], case.traj, case.world))
    per_state = _bytes([getattr(st, f) for f in st.mapped])
    per_rec = case.steps * 8 * (12 + 2 + 4 + 3 + 2 + 2 + 3 + 1 + 12 + 1 + 1)
    return max(1, int(memory_mb * 2**20 // (WORK_FACTOR * (per_state + per_rec))))
