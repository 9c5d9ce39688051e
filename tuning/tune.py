"""``jaxguide tune``: a Taguchi, random, grid or gradient study of the factors of a factor file over a case set.

Steps: read the factor file (:mod:`tuning.factors`); build the design (Taguchi: the smallest catalogue
orthogonal array holding the factors' level counts; random: ``budget // n_cases`` seeded draws; grid:
the full factorial of the levels); check the budget, which counts rollouts (design rows x cases); fly
every row over every case in one sweep (:func:`tuning.sweep.sweep`); score each rollout with the
weighted objective (smaller is better).  Taguchi: the S/N ratio (smaller-the-better) of each row over
the noise cases, main effects, ANOVA (factors pooled as asked, or Taguchi's pooling-up when the
design leaves fewer than 2 error df), the predicted optimum with its confidence interval (by default from
the factors significant at ``alpha`` only, as Taguchi practice has it: summing the best-level effects of
factors that are noise, F ~ 1, biases the prediction upward by the largest of their noisy level means;
``predict="all"`` sums every unpooled factor), and a
confirmation run of the optimum over the same cases, reported against the interval.  Random / grid:
the row of least mean objective (its rerun is the confirmation).  Gradient (:mod:`tuning.gradient`):
optax Adam on the factors (each must be differentiable; bounded by a sigmoid onto its factor range), one
value_and_grad over the cases per step, charged as :data:`GRAD_COST` rollouts per case (measured:
``benchmarks/results/tuning.jsonl``, calibration line), so ``budget // (cases x GRAD_COST)`` evaluations;
the best iterate's rerun is the confirmation.

Output folder: ``results.json`` (design, rows, objective, ANOVA, prediction, confirmation, budget,
timing), ``best_params.json`` (a parameter file for ``jaxguide fly --params``), ``confirmation.txt``,
``response_table.txt`` and the plots ``main_effects.png`` (mean S/N per level) and ``sn_ratios.png``;
gradient: ``gradient_loss.png`` (loss per step) and ``checkpoint.pkl`` (a rerun resumes).
"""

from __future__ import annotations

import json
import math
import pathlib
import time

import numpy as np

from jaxguide.params import ParameterError
from tuning import factors as fac
from tuning import objectives as objm
from tuning import taguchi as tg

GRAD_COST = 3.0  #: rollouts one value_and_grad is charged per case (wall time vs a forward run; see the docstring)


def _cases(name, base, factors, n_noise, steps, seed):
    from tuning.cases import case_set
    from tuning.sweep import PLANNER_FIELDS

    planner = [f.name for f in factors if f.name in PLANNER_FIELDS or f.name == "mu7-mu6"]
    if planner:  # the path depends on the member: re-plan per group of planner values
        return (lambda p: case_set(name, p, n_noise=n_noise, steps=steps, seed=seed)), planner
    return case_set(name, base, n_noise=n_noise, steps=steps, seed=seed), planner


def run_tune(method: str, objective: str, factors_path, budget: int, out_dir, *, cases: str = "high_bay",
             n_noise: int = 2, steps: int = 100, seed: int = 0, pool=None, alpha: float = 0.05,
             chunk: int | None = None, memory_mb: float = 1024.0, progress: bool = True,
             predict: str = "significant") -> dict:
    """Run a study (module docstring); returns results.json's content."""
    t_start = time.perf_counter()
    if method not in ("taguchi", "random", "grid", "gradient"):
        raise ParameterError(f"tune: --method {method!r} is not one of taguchi, random, grid, gradient")
    if predict not in ("significant", "all"):
        raise ParameterError(f"tune: --predict {predict!r} is not one of significant, all")
    weights = objm.parse(objective)
    base, factors = fac.load_factors(factors_path)
    n_cases = n_noise
    if method == "gradient":
        return _run_gradient(weights, base, factors, budget, pathlib.Path(out_dir), cases, n_noise, steps, seed,
                             chunk, memory_mb, progress, t_start)
    if method == "random":
        values = fac.design_values(factors, "random", n=max(budget // n_cases, 0) or None, seed=seed)
    else:
        values = fac.design_values(factors, method)
    n_roll = len(values) * n_cases
    if n_roll > budget:
        raise ParameterError(f"tune: the {method} design needs {len(values)} rows x {n_cases} cases = {n_roll} "
                             f"rollouts, over --budget {budget}")
    members = [fac.apply(base, v, where=f"design row {r}") for r, v in enumerate(values)]
    case_arg, planner = _cases(cases, base, factors, n_noise, steps, seed)
    from tuning.sweep import sweep

    per_batch = len(members)  # elements per (plant, case) batch: chunks of about a third, so the confirmation
    chunk = chunk or max(1, math.ceil(per_batch / 3))  # run (padded to one chunk) costs little
    out = pathlib.Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    res = sweep(members, case_arg, chunk=chunk, memory_mb=memory_mb, out=out / "sweep.jsonl", progress=progress)
    y = np.stack([res.matrix(k) * w for k, w in weights.items()]).sum(0)  # [rows, cases]
    names = [f.name for f in factors]
    report = {"method": method, "objective": weights, "factors": [f.__dict__ for f in factors],
              "cases": {"set": cases, "n_noise": n_noise, "mpc_steps": steps, "seed": seed,
                        "replanned_for": planner},
              "budget": {"limit": budget, "rollouts": n_roll, "rows": len(values), "cases": n_cases},
              "design": values, "y": y.tolist(), "rows": res.rows,
              "sweep": {"chunk": res.chunk, "chunks": res.chunks_run, "compiles": res.compiles,
                        "wall_s": res.wall_s, "groups": len(res.groups)}}  # fmt: skip
    if method == "taguchi":
        name, cols, D = fac.taguchi_rows(factors)
        sn = tg.sn_ratio(y, "smaller")
        if pool:
            table = tg.anova(D, sn, names, pool=pool)
        else:  # Taguchi's pooling-up when the design leaves fewer than 2 error df (saturated arrays)
            saturated = len(D) - 1 - sum(len(f.levels) - 1 for f in factors) < 2
            table = tg.anova(D, sn, names, pool="auto" if saturated else ())
        pred = tg.optimum(table, maximize=True, significant=alpha if predict == "significant" else None,
                          alpha=alpha, r=1)
        best_vals = {f.name: f.levels[pred.levels.get(f.name, _best_level(D, sn, j))]
                     for j, f in enumerate(factors)}  # fmt: skip
        report.update({"array": name, "columns": cols.tolist(), "sn": sn.tolist(), "anova": table.as_rows(),
                       "response_table": {k: v.tolist() for k, v in tg.main_effects(D, sn, names).items()},
                       "prediction": {"sn": pred.value, "ci_mean": pred.ci_mean, "ci_confirm": pred.ci_confirm,
                                      "n_eff": pred.n_eff, "alpha": alpha, "levels": pred.levels, "predict": predict,
                                      "factors_in_sum": list(pred.factors)}})  # fmt: skip
    else:
        i = int(np.argmin(y.mean(1)))
        best_vals, pred = values[i], None
        report["best_row"] = i
    best = fac.apply(base, best_vals, where="best set")
    conf = sweep([best], case_arg, chunk=chunk, memory_mb=memory_mb, out=None, progress=False)
    y_conf = np.stack([conf.matrix(k) * w for k, w in weights.items()]).sum(0)[0]
    c = {"values": best_vals, "y": y_conf.tolist(), "mean": float(y_conf.mean()), "compiles": conf.compiles}
    if pred is not None:
        sn_c = float(tg.sn_ratio(y_conf[None], "smaller")[0])
        c.update({"sn": sn_c, "within_ci": pred.contains(sn_c),
                  "ci": [pred.value - pred.ci_confirm, pred.value + pred.ci_confirm],
                  "best_design_row_sn": float(np.max(report["sn"]))})  # fmt: skip
    report["confirmation"] = c
    report["wall_s"] = time.perf_counter() - t_start
    (out / "best_params.json").write_text(best.to_json() + "\n")
    (out / "results.json").write_text(json.dumps(report, indent=1, default=_jsonable))
    (out / "confirmation.txt").write_text(_confirmation_text(report) + "\n")
    if method == "taguchi":
        (out / "response_table.txt").write_text(_response_text(report) + "\n")
        _plots(report, out)
    return report


def _run_gradient(weights, base, factors, budget, out, cases, n_noise, steps, seed, chunk, memory_mb, progress,
                  t_start) -> dict:
    from tuning.gradient import check_objective, handle, tune_gradient
    from tuning.sweep import sweep

    check_objective(weights)
    for f in factors:  # every factor differentiable, its range inside the parameter's (errors name both)
        handle(f.name, base, f.range)
    n_eval = int(budget // (n_noise * GRAD_COST))
    if n_eval < 2:
        raise ParameterError(f"tune: --method gradient needs --budget >= {math.ceil(2 * n_noise * GRAD_COST)} "
                             f"(2 value_and_grad calls x {n_noise} cases x {GRAD_COST} rollouts each), got {budget}")
    case_arg, planner = _cases(cases, base, factors, n_noise, steps, seed)
    out.mkdir(parents=True, exist_ok=True)
    res = tune_gradient(base, [f.name for f in factors], case_arg, weights, steps=n_eval - 1,
                        ranges={f.name: f.range for f in factors}, checkpoint=out / "checkpoint.pkl",
                        progress=progress)  # fmt: skip
    vals = {k: (float(v) if np.ndim(v) == 0 else v) for k, v in res.values.items()}
    conf = sweep([fac.apply(base, vals, where="best set")], case_arg, chunk=chunk, memory_mb=memory_mb, out=None,
                 progress=False)  # fmt: skip
    y_conf = np.stack([conf.matrix(k) * w for k, w in weights.items()]).sum(0)[0]
    report = {"method": "gradient", "objective": weights, "factors": [f.__dict__ for f in factors],
              "cases": {"set": cases, "n_noise": n_noise, "mpc_steps": steps, "seed": seed, "replanned_for": planner},
              "budget": {"limit": budget, "rollouts": n_eval * n_noise * GRAD_COST, "rows": n_eval, "cases": n_noise,
                         "grad_cost": GRAD_COST},
              "history": res.history, "skipped_steps": res.skipped, "initial_loss": res.initial_loss,
              "best_loss": res.best_loss, "timing": res.timing, "resumed_from": res.resumed_from,
              "sweep": {"compiles": conf.compiles, "wall_s": res.timing["wall_s"]},
              "confirmation": {"values": vals, "y": y_conf.tolist(), "mean": float(y_conf.mean()),
                               "compiles": conf.compiles}}  # fmt: skip
    report["wall_s"] = time.perf_counter() - t_start
    (out / "best_params.json").write_text(fac.apply(base, vals, where="best set").to_json() + "\n")
    (out / "results.json").write_text(json.dumps(report, indent=1, default=_jsonable))
    (out / "confirmation.txt").write_text(_confirmation_text(report) + "\n")
    _loss_plot(report, out)
    return report


def _loss_plot(r: dict, out: pathlib.Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    h = r["history"]
    fig, ax = plt.subplots(figsize=(5, 2.8))
    ax.plot([x["step"] for x in h], [x["loss"] for x in h], "o-", ms=3)
    ax.axhline(r["confirmation"]["mean"], color="k", ls="--", lw=0.8, label="confirmation (host objective)")
    ax.set_xlabel("optimizer step")
    ax.set_ylabel("objective (JAX form)")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "gradient_loss.png", dpi=90)
    plt.close(fig)


def _best_level(D, sn, j):
    means = [sn[D[:, j] == lv].mean() for lv in range(int(D[:, j].max()) + 1)]
    return int(np.argmax(means))


def _jsonable(x):
    if isinstance(x, (np.floating, np.integer)):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, tuple):
        return list(x)
    return str(x)


def _confirmation_text(r: dict) -> str:
    c = r["confirmation"]
    lines = [f"jaxguide tune: method {r['method']}, objective {r['objective']}, budget {r['budget']['rollouts']} "
             f"rollouts ({r['budget']['rows']} rows x {r['budget']['cases']} cases; limit {r['budget']['limit']})",
             f"best set: {c['values']}", f"confirmation objective per case {np.round(c['y'], 5).tolist()}, "
             f"mean {c['mean']:.5g}"]  # fmt: skip
    if r["method"] == "gradient":
        lines.append(f"gradient: loss {r['initial_loss']:.5g} -> best {r['best_loss']:.5g} over {len(r['history'])} "
                     f"value_and_grad calls; {r['skipped_steps']} step(s) skipped by apply_if_finite (non-finite)")
    if "prediction" in r:
        p = r["prediction"]
        lines.append(f"predicted S/N {p['sn']:.3f} dB, {100 * (1 - p['alpha']):.0f}% confirmation interval "
                     f"[{c['ci'][0]:.3f}, {c['ci'][1]:.3f}] dB (n_eff {p['n_eff']:.2f}); confirmation S/N "
                     f"{c['sn']:.3f} dB: {'within' if c['within_ci'] else 'OUTSIDE'} the interval; best design row "
                     f"{c['best_design_row_sn']:.3f} dB")  # fmt: skip
        if not c["within_ci"]:
            y = np.asarray(r["y"])  # [rows, cases]: where the confirmation set stands among the design rows
            ranks = ", ".join(f"case {k}: {c['y'][k]:.4g} beats {int((y[:, k] > c['y'][k]).sum())} of {len(y)} rows"
                              f" (their mean {y[:, k].mean():.4g})" for k in range(y.shape[1]))
            lines.append("outside: the additive model misses interactions between the factors (or between factors "
                         "and noise cases), or the pooled error underestimates the noise (few noise cases); "
                         f"per case, smaller is better: {ranks}; see the ANOVA in results.json")
    return "\n".join(lines)


def _response_text(r: dict) -> str:
    rt = r["response_table"]
    width = max(len(v) for v in rt.values())
    lines = ["factor".ljust(14) + "".join(f"level {i}".rjust(11) for i in range(width)) + "      delta  rank"]
    deltas = {k: max(v) - min(v) for k, v in rt.items()}
    rank = {k: i + 1 for i, k in enumerate(sorted(deltas, key=deltas.get, reverse=True))}
    for k, v in rt.items():
        lines.append(k.ljust(14) + "".join(f"{x:11.3f}" for x in v) + " " * 11 * (width - len(v))
                     + f"{deltas[k]:11.3f}{rank[k]:6d}")  # fmt: skip
    return "\n".join(lines)


def _plots(r: dict, out: pathlib.Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rt = r["response_table"]
    n = len(rt)
    fig, axs = plt.subplots(1, n, figsize=(1.6 * n + 1, 2.6), sharey=True, squeeze=False)
    for ax, (k, v) in zip(axs[0], rt.items(), strict=True):
        ax.plot(range(len(v)), v, "o-")
        ax.set_title(k, fontsize=8)
        ax.set_xticks(range(len(v)))
    axs[0][0].set_ylabel("mean S/N (dB)")
    fig.tight_layout()
    fig.savefig(out / "main_effects.png", dpi=90)
    plt.close(fig)
    fig, ax = plt.subplots(figsize=(6, 2.6))
    ax.bar(range(len(r["sn"])), r["sn"])
    ax.axhline(r["confirmation"]["sn"], color="k", ls="--", label="confirmation")
    ax.set_xlabel("design row")
    ax.set_ylabel("S/N (dB)")
    ax.legend()
    fig.tight_layout()
    fig.savefig(out / "sn_ratios.png", dpi=90)
    plt.close(fig)
