"""Tuning methods at equal rollout budgets: normalized regret of gradient, Taguchi, two-stage, random, Sobol,
Optuna TPE and CMA-ES on the exposure-plus-tracking objective.

Problem: the 12 continuous factors of ``tuning/examples/factors_gradient.json`` (ranges; three levels lo,
mid, hi for the orthogonal arrays) over the built-in ``high_bay`` case set (``--n-noise`` noise cases,
``--steps`` MPC steps of MJX), objective ``exposure + tracking`` (host values, :mod:`tuning.objectives`;
smaller is better), mean over the cases.  Every evaluation is a rollout per case through
:func:`tuning.sweep.sweep` with one fixed chunk (one executable for every method).

Methods, at budget B rollouts (B in ``--budgets``; a sequential method runs once to the largest budget and
its best-so-far is read at each B, so a smaller budget is a prefix of the larger one):

* ``gradient``: :func:`tuning.gradient.tune_gradient` (Adam, sigmoid reparametrization onto the factor
  ranges, polytopes live under stop_gradient), started at a seeded uniform point of the middle half of the
  ranges; one value_and_grad over the cases is charged as ``rho`` rollouts per case, rho = t(value_and_grad)
  / t(forward) measured on this machine (the ``calibration`` line), so B allows floor(B / (n_cases rho))
  evaluations; its pick is the iterate of least loss (the JAX objective), scored once by the host
  objective (uncharged, as every method's final pick).  The sweep's forward carries host scoring and a
  vmapped batch of CHUNK (whose interior-point loop runs to the slowest member), so rho is low; the row
  ``gradient_b1`` reads the same runs charged against the same program's lean forward at the cases' batch
  (rho_b1, the ``calibration_b1`` line), the larger charge;
* ``taguchi``: the largest three-level catalogue array with N <= B rows (L27 / L54 / L81), factors on a
  seeded random choice of its columns, levels by the best mean S/N (smaller-the-better), plus the
  confirmation run of that optimum; its value is the better of the confirmation and the best row;
* ``two_stage``: L20 screening (levels lo / hi, seeded columns), the 6 factors of largest main effect
  then in an L27 over (lo, mid, hi) with the others at their better screening level (47 rollouts in
  all; a larger budget is not used), plus confirmation;
* ``random`` (uniform), ``sobol`` (``scipy.stats.qmc.Sobol``, scrambled), ``tpe`` (Optuna's TPESampler,
  ask / tell in batches of the chunk size: each batch one vmapped call), ``cmaes`` (the ``cmaes``
  package on the ranges scaled to [0, 1], population = the chunk size): the best value evaluated.

Normalized regret of a pick f: (f - f_best) / (f_base - f_best), with f_best the least value any method
found (any budget or seed: every evaluation and every confirmation counts) and f_base the value of the
base preset (the factor file's ``base``); 0 = the best found, 1 = no better than the preset.  Both are
stated in the summary.  Seeds change every method's draws (the cases stay fixed).

Output: one JSON line per finished (method, seed) cell in ``--out`` (default
benchmarks/results/tuning.jsonl; resumable: cells already there with the same configuration are skipped),
a calibration line, and a summary line per budget and method (median, quartiles, mean and std of the
regret over seeds) after each run, with the machine, load average, CPU and wall time.  ``--quick``: one
seed, budget 54, 10 MPC steps, no ``calibration_b1``, written to stdout only (mostly compiling: the sweep's
chunk and the value_and_grad).

Usage: python benchmarks/tuning.py [--quick] [--seeds 0 1 ...] [--budgets 54 108 500] [--steps 20]
       [--methods gradient taguchi ...] [--out FILE]
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import os
import platform
import sys
import time
from pathlib import Path

# run as a script, this file's folder is sys.path[0] and its name would shadow the package ``tuning``
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).resolve().parent]
os.environ.setdefault("JAX_ENABLE_X64", "1")

import jax  # noqa: E402
import numpy as np  # noqa: E402

jax.config.update("jax_enable_x64", True)

from tuning import factors as fac  # noqa: E402
from tuning import objectives as objm  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
OUT = Path(__file__).resolve().parent / "results" / "tuning.jsonl"
FACTORS = ROOT / "tuning" / "examples" / "factors_gradient.json"
METHODS = ("gradient", "taguchi", "two_stage", "random", "sobol", "tpe", "cmaes")
#: summary rows: gradient_b1 is the gradient run charged against a lean batch-of-the-cases forward (calibrate_b1)
ROWS = ("gradient", "gradient_b1", "taguchi", "two_stage", "random", "sobol", "tpe", "cmaes")
OBJECTIVE = "exposure+tracking"
CHUNK = 9


def machine() -> str:
    dev = jax.devices()[0]
    kind = "" if dev.platform == "cpu" else f" ({dev.device_kind})"
    return f"{os.cpu_count()}-core {platform.machine()}, jax {jax.__version__}, {dev.platform}{kind}"


class Problem:
    """The base parameters, factors, cases and a counting evaluator (mean weighted objective over the cases)."""

    def __init__(self, steps: int, n_noise: int):
        from tuning.cases import case_set

        self.base, self.factors = fac.load_factors(FACTORS)
        self.names = [f.name for f in self.factors]
        self.lo = np.array([f.range[0] for f in self.factors])
        self.hi = np.array([f.range[1] for f in self.factors])
        self.cases = case_set("high_bay", self.base, n_noise=n_noise, steps=steps)
        self.weights = objm.parse(OBJECTIVE)
        self.rollouts = 0

    def point(self, u) -> dict:
        """Factor values of a point u in [0, 1]^k."""
        return {n: float(self.lo[j] + (self.hi[j] - self.lo[j]) * u[j]) for j, n in enumerate(self.names)}

    def evaluate(self, values: list[dict]) -> np.ndarray:
        """f[len(values)]: the objective of each factor-value dict (len(values) x n_cases rollouts)."""
        from tuning.sweep import sweep

        members = [fac.apply(self.base, v, where="benchmark point") for v in values]
        res = sweep(members, self.cases, chunk=CHUNK, progress=False)
        self.rollouts += len(values) * len(self.cases)
        return np.asarray(res.weighted(self.weights)).mean(1)


def _best_so_far(vals, budgets, per_eval: float):
    """{B: (best value within B rollouts, rollouts used)} of a sequence of evaluations costing per_eval each."""
    out = {}
    for B in budgets:
        n = int(math.floor(B / per_eval + 1e-9))
        v = vals[:n]
        out[B] = (float(np.min(v)) if len(v) else math.nan, n * per_eval)
    return out


def run_sequence(pb: Problem, method: str, seed: int, budgets) -> dict:
    """random / sobol / tpe / cmaes to the largest budget, in batches of CHUNK evaluations."""
    nc = len(pb.cases)
    n_max = max(budgets) // nc
    rng = np.random.default_rng(seed)
    k = len(pb.names)
    vals: list[float] = []
    if method in ("random", "sobol"):
        if method == "random":
            U = rng.uniform(size=(n_max, k))
        else:
            from scipy.stats import qmc

            U = qmc.Sobol(d=k, scramble=True, seed=seed).random(n_max)
        for i in range(0, n_max, CHUNK):
            vals.extend(pb.evaluate([pb.point(u) for u in U[i:i + CHUNK]]).tolist())
    elif method == "tpe":
        import optuna

        optuna.logging.set_verbosity(optuna.logging.WARNING)
        study = optuna.create_study(sampler=optuna.samplers.TPESampler(seed=seed))
        while len(vals) < n_max:
            m = min(CHUNK, n_max - len(vals))
            trials = [study.ask() for _ in range(m)]
            pts = [{n: t.suggest_float(n, float(pb.lo[j]), float(pb.hi[j])) for j, n in enumerate(pb.names)}
                   for t in trials]  # fmt: skip
            ys = pb.evaluate(pts)
            for t, y in zip(trials, ys, strict=True):
                study.tell(t, float(y))
            vals.extend(ys.tolist())
    elif method == "cmaes":
        from cmaes import CMA

        opt = CMA(mean=np.full(k, 0.5), sigma=0.25, bounds=np.tile([0.0, 1.0], (k, 1)), seed=seed,
                  population_size=CHUNK)
        while len(vals) < n_max:
            xs = [opt.ask() for _ in range(opt.population_size)]
            ys = pb.evaluate([pb.point(x) for x in xs])
            opt.tell(list(zip(xs, ys.tolist(), strict=True)))
            vals.extend(ys.tolist())
        vals = vals[:n_max]
    else:
        raise ValueError(method)
    return {"values": vals, "at": _best_so_far(np.asarray(vals), budgets, nc)}


def _oa_design(pb: Problem, name: str, idx, levels_of, rng):
    from tuning.arrays import levels, oa

    A = np.asarray(oa(name))
    s = len(levels_of(idx[0]))
    cols = [j for j, x in enumerate(levels(A)) if x == s]
    pick = rng.choice(cols, size=len(idx), replace=False)
    return A[:, pick]


def _taguchi_pick(D, y, lv):
    """Best level per column by mean S/N (smaller-the-better, one value per row here: -20 log10 y)."""
    from tuning.taguchi import sn_ratio

    sn = sn_ratio(np.asarray(y)[:, None], "smaller")
    best = []
    for j in range(D.shape[1]):
        means = [sn[D[:, j] == a].mean() for a in range(len(lv[j]))]
        best.append(int(np.argmax(means)))
    return best


def run_taguchi(pb: Problem, seed: int, budgets) -> dict:
    """The largest of L27 / L54 / L81 with N x n_cases <= B at each budget, plus confirmation."""
    nc = len(pb.cases)
    rng = np.random.default_rng(seed)
    lv = [f.levels for f in pb.factors]
    out, vals, arrays = {}, [], {}
    cache = {}
    for B in budgets:
        name = next((n for n, N in (("L81", 81), ("L54", 54), ("L27", 27)) if N * nc <= B), None)
        arrays[B] = name
        if name is None:
            out[B] = (math.nan, 0)
            continue
        if name not in cache:
            D = _oa_design(pb, name, list(range(len(lv))), lambda i: lv[i], rng)
            pts = [{f.name: f.levels[int(a)] for f, a in zip(pb.factors, row, strict=True)} for row in D]
            y = pb.evaluate(pts)
            best = _taguchi_pick(D, y, lv)
            yc = float(pb.evaluate([{f.name: f.levels[b] for f, b in zip(pb.factors, best, strict=True)}])[0])
            vals.extend(y.tolist() + [yc])
            cache[name] = (min(yc, float(y.min())), len(D) * nc)
        out[B] = cache[name]
    return {"values": vals, "at": out, "arrays": {str(B): a for B, a in arrays.items()}}


def run_two_stage(pb: Problem, seed: int, budgets, keep: int = 6) -> dict:
    """L20 screening (lo / hi), then L27 on the ``keep`` largest effects (others at their better level)."""
    nc = len(pb.cases)
    rng = np.random.default_rng(seed)
    k = len(pb.factors)
    two = [(f.range[0], f.range[1]) for f in pb.factors]
    D1 = _oa_design(pb, "L20", list(range(k)), lambda i: two[i], rng)
    y1 = pb.evaluate([{f.name: two[j][int(a)] for j, (f, a) in enumerate(zip(pb.factors, row, strict=True))}
                      for row in D1])  # fmt: skip
    eff = np.array([abs(y1[D1[:, j] == 1].mean() - y1[D1[:, j] == 0].mean()) for j in range(k)])
    better = [int(y1[D1[:, j] == 1].mean() < y1[D1[:, j] == 0].mean()) for j in range(k)]
    top = list(np.argsort(-eff)[:keep])
    fixed = {pb.factors[j].name: two[j][better[j]] for j in range(k) if j not in top}
    lv = [pb.factors[j].levels for j in top]
    D2 = _oa_design(pb, "L27", list(range(keep)), lambda i: lv[i], rng)
    pts = [{**fixed, **{pb.factors[j].name: pb.factors[j].levels[int(a)] for j, a in zip(top, row, strict=True)}}
           for row in D2]  # fmt: skip
    y2 = pb.evaluate(pts)
    best = _taguchi_pick(D2, y2, lv)
    yc = float(pb.evaluate([{**fixed, **{pb.factors[j].name: pb.factors[j].levels[b]
                                          for j, b in zip(top, best, strict=True)}}])[0])  # fmt: skip
    used = (len(D1) + len(D2)) * nc
    v = min(yc, float(y1.min()), float(y2.min()))
    return {"values": y1.tolist() + y2.tolist() + [yc], "screened": [pb.names[j] for j in top],
            "at": {B: ((v, used) if used <= B else (math.nan, 0)) for B in budgets}}


def calibrate(pb: Problem, reps: int = 3) -> dict:
    """rho = t(value_and_grad over the cases) / t(forward rollouts of the cases), both after their compiles.

    The forward time is what the other methods pay: one sweep chunk of CHUNK members (the executable they
    all use) divided by CHUNK members.
    """
    from tuning.gradient import Reparam, make_value_and_grad

    rp = Reparam(pb.base, pb.names, {f.name: f.range for f in pb.factors})
    vg = make_value_and_grad(rp, pb.weights, pb.cases)
    t0 = time.perf_counter()
    vg(rp.z0)
    c_vg = time.perf_counter() - t0
    tf, tg = [], []
    pts = [pb.point(u) for u in np.random.default_rng(123).uniform(size=(CHUNK, len(pb.names)))]
    for _ in range(reps):
        t0 = time.perf_counter()
        pb.evaluate(pts)
        tf.append((time.perf_counter() - t0) / CHUNK)
        t0 = time.perf_counter()
        vg(rp.z0)
        tg.append(time.perf_counter() - t0)
    pb.rollouts -= reps * CHUNK * len(pb.cases)  # calibration, not charged to a method
    t_f, t_g = float(np.median(tf)) * len(pb.cases), float(np.median(tg))
    return {"t_forward_s": t_f, "t_value_and_grad_s": t_g, "rho": t_g / t_f, "first_value_and_grad_s": c_vg,
            "reps": reps, "forward_of": f"one sweep chunk of {CHUNK} members / {CHUNK}, x {len(pb.cases)} cases"}


def calibrate_b1(pb: Problem, reps: int = 3) -> dict:
    """rho_b1 = t(value_and_grad) / t(the same program's forward, no gradient), batch = the cases: the charge
    against a lean forward rollout (no host scoring, no vmapped batch of CHUNK)."""
    from tuning.gradient import Reparam, make_value_and_grad

    rp = Reparam(pb.base, pb.names, {f.name: f.range for f in pb.factors})
    vg = make_value_and_grad(rp, pb.weights, pb.cases)
    t0 = time.perf_counter()
    vg.forward(rp.z0)
    c_fw = time.perf_counter() - t0
    tf, tg = [], []
    for _ in range(reps):
        t0 = time.perf_counter()
        vg.forward(rp.z0)
        tf.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        vg(rp.z0)
        tg.append(time.perf_counter() - t0)
    t_f, t_g = float(np.median(tf)), float(np.median(tg))
    return {"t_forward_b1_s": t_f, "t_value_and_grad_s": t_g, "rho_b1": t_g / t_f, "first_forward_s": c_fw,
            "reps": reps}


def run_gradient(pb: Problem, seed: int, budgets, rho: float, lr: float = 0.2, rho_b1: float | None = None) -> dict:
    from tuning.gradient import tune_gradient

    nc = len(pb.cases)
    per = nc * rho
    per_b1 = nc * max(rho, rho_b1 or rho)
    n_eval = int(math.floor(max(budgets) / per + 1e-9))
    if n_eval < 1:
        return {"values": [], "at": {B: (math.nan, 0) for B in budgets}}
    u = np.random.default_rng(seed).uniform(0.25, 0.75, len(pb.names))
    init = pb.point(u)
    res = tune_gradient(pb.base, pb.names, pb.cases, pb.weights, steps=n_eval - 1, lr=lr, clip=1.0,
                        ranges={f.name: f.range for f in pb.factors}, init=init, progress=False)  # fmt: skip
    losses = np.array([h["loss"] if h["finite"] else np.inf for h in res.history])
    scored = {}

    def at(p):
        out = {}
        for B in budgets:
            n = int(math.floor(B / p + 1e-9))
            if n < 1:
                out[B] = (math.nan, 0)
                continue
            i = int(np.argmin(losses[:n]))
            if i not in scored:  # the pick, scored by the host objective (uncharged, like every final pick)
                vals = {k: (float(v) if np.ndim(v) == 0 else v) for k, v in res.history[i]["values"].items()}
                scored[i] = float(pb.evaluate([vals])[0])
            out[B] = (scored[i], n * p)
        return out

    out, out_b1 = at(per), at(per_b1)
    return {"values": list(scored.values()), "at": out, "at_b1": {str(B): list(v) for B, v in out_b1.items()},
            "rho": rho, "rho_b1": rho_b1, "jax_losses": losses.tolist(), "skipped": res.skipped,
            "steps": len(res.history), "diverged": [h["diverged"] for h in res.history]}


def _config(args) -> dict:
    return {"steps": args.steps, "n_noise": args.n_noise, "objective": OBJECTIVE, "chunk": CHUNK,
            "factors": json.loads(FACTORS.read_text())["factors"], "budgets": sorted(args.budgets)}


def _digest(cfg) -> str:
    return hashlib.sha256(json.dumps(cfg, sort_keys=True).encode()).hexdigest()[:12]


def _lines(path):
    if path is None or not Path(path).exists():
        return []
    out = []
    for line in Path(path).read_text().splitlines():
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError:
            continue  # a line cut short by an interruption
    return out


def summarize(lines, digest, budgets, f_base) -> list[dict]:
    last = {}
    for d in lines:  # a cell rerun supersedes the earlier line of the same method and seed
        if d.get("type") == "cell" and d.get("config") == digest:
            last[(d["method"], d["seed"])] = d
    cells = list(last.values())
    cells += [{**d, "method": "gradient_b1", "at": d["at_b1"]} for d in cells if "at_b1" in d]
    if not cells:
        return []
    allv = [v for d in cells for v in d["values"] if np.isfinite(v)]
    allv += [a[0] for d in cells for a in d["at"].values() if np.isfinite(a[0])]
    f_best = float(min(allv))
    out = []
    for B in budgets:
        for m in ROWS:
            r = [(d["at"][str(B)][0] - f_best) / (f_base - f_best) for d in cells
                 if d["method"] == m and np.isfinite(d["at"][str(B)][0])]  # fmt: skip
            if not r:
                continue
            r = np.asarray(r)
            used = [d["at"][str(B)][1] for d in cells if d["method"] == m]
            out.append({"type": "summary", "config": digest, "budget": B, "method": m, "seeds": len(r),
                        "regret_median": float(np.median(r)), "regret_q25": float(np.quantile(r, 0.25)),
                        "regret_q75": float(np.quantile(r, 0.75)), "regret_mean": float(r.mean()),
                        "regret_std": float(r.std(ddof=1)) if len(r) > 1 else 0.0,
                        "rollouts_used_mean": float(np.mean(used)), "f_best": f_best, "f_base": f_base})
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="one seed, budget 54, 10 MPC steps, stdout only")
    ap.add_argument("--seeds", type=int, nargs="+", default=list(range(10)))
    ap.add_argument("--budgets", type=int, nargs="+", default=[54, 108, 500])
    ap.add_argument("--steps", type=int, default=20, help="MPC steps per rollout (default 20: 1 s)")
    ap.add_argument("--n-noise", type=int, default=1, help="noise cases of the high_bay set (default 1)")
    ap.add_argument("--methods", nargs="+", default=list(METHODS), choices=METHODS)
    ap.add_argument("--out", default=None, help=f"JSONL (default {OUT.relative_to(ROOT)}; --quick: none)")
    args = ap.parse_args(argv)
    if args.quick:
        args.seeds, args.budgets, args.steps = [0], [54], 10
    out = None if args.quick and args.out is None else Path(args.out or OUT)
    cfg = _config(args)
    digest = _digest(cfg)
    t_all, c_all = time.perf_counter(), time.process_time()
    pb = Problem(args.steps, args.n_noise)
    lines = _lines(out)

    def emit(d):
        d = {"machine": machine(), "load_avg_1m": round(os.getloadavg()[0], 2), **d}
        print(json.dumps(d), flush=True)
        if out is not None:
            out.parent.mkdir(parents=True, exist_ok=True)
            with open(out, "a") as f:
                f.write(json.dumps(d) + "\n")
        lines.append(d)

    base_line = next((d for d in lines if d.get("type") == "base" and d.get("config") == digest), None)
    if base_line is None:
        t0 = time.perf_counter()
        f_base = float(pb.evaluate([{}])[0])
        emit({"type": "base", "config": digest, "cfg": cfg, "f_base": f_base, "wall_s": time.perf_counter() - t0})
    else:
        f_base = base_line["f_base"]
    cal = next((d for d in lines if d.get("type") == "calibration" and d.get("config") == digest), None)
    if "gradient" in args.methods and cal is None:
        c0, t0 = time.process_time(), time.perf_counter()
        cal = {"type": "calibration", "config": digest, **calibrate(pb), "wall_s": time.perf_counter() - t0,
               "cpu_s": time.process_time() - c0}  # fmt: skip
        emit(cal)
    cal1 = next((d for d in lines if d.get("type") == "calibration_b1" and d.get("config") == digest), None)
    if "gradient" in args.methods and cal1 is None and not args.quick:  # --quick: one compile less
        c0, t0 = time.process_time(), time.perf_counter()
        cal1 = {"type": "calibration_b1", "config": digest, **calibrate_b1(pb), "wall_s": time.perf_counter() - t0,
                "cpu_s": time.process_time() - c0}  # fmt: skip
        emit(cal1)
    done = {(d["method"], d["seed"]) for d in lines if d.get("type") == "cell" and d.get("config") == digest
            and (d["method"] != "gradient" or "at_b1" in d)}  # fmt: skip
    for seed in args.seeds:
        for m in args.methods:
            if (m, seed) in done:
                continue
            c0, t0, r0 = time.process_time(), time.perf_counter(), pb.rollouts
            if m == "gradient":
                r = run_gradient(pb, seed, args.budgets, cal["rho"], rho_b1=cal1["rho_b1"] if cal1 else None)
            elif m == "taguchi":
                r = run_taguchi(pb, seed, args.budgets)
            elif m == "two_stage":
                r = run_two_stage(pb, seed, args.budgets)
            else:
                r = run_sequence(pb, m, seed, args.budgets)
            at = r.pop("at")
            emit({"type": "cell", "config": digest, "method": m, "seed": seed,
                  "at": {str(B): list(v) for B, v in at.items()}, **r, "rollouts_run": pb.rollouts - r0,
                  "wall_s": time.perf_counter() - t0, "cpu_s": time.process_time() - c0})  # fmt: skip
    for s in summarize(lines, digest, sorted(args.budgets), f_base):
        emit({**s, "total_wall_s": time.perf_counter() - t_all, "total_cpu_s": time.process_time() - c_all})


if __name__ == "__main__":
    main()
