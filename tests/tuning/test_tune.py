"""``jaxguide tune``: argument errors exit 2 before anything flies; the study's analysis and output files on a
stubbed sweep (a synthetic response, no closed-loop compile); the real study is a slow test."""

import json
import pathlib

import numpy as np
import pytest

import jaxguide as jg
from jaxguide import cli
from tuning.sweep import SweepResult

EXAMPLES = pathlib.Path(__file__).parents[2] / "tuning" / "examples"


@pytest.fixture(autouse=True)
def _no_cache(monkeypatch):
    monkeypatch.setenv("JAXGUIDE_COMPILE_CACHE", "0")


@pytest.mark.parametrize("argv, fragment", [
    (["tune", "--factors", "nope.json", "--budget", "10"], "--factors"),
    (["tune", "--factors", str(EXAMPLES / "factors_small.json"), "--budget", "0"], "--budget"),
    (["tune", "--factors", str(EXAMPLES / "factors_small.json"), "--budget", "9", "--objective", "speed"],
     "--objective"),
    (["tune", "--factors", str(EXAMPLES / "factors_small.json"), "--budget", "9", "--method", "bayes"], "--method"),
])  # fmt: skip
def test_tune_bad_arguments_exit_2_with_one_line(argv, fragment, capsys, tmp_path):
    rc = cli.main(argv + ["--out", str(tmp_path / "o")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and fragment in err[0], err


class _Case:
    def __init__(self, j):
        self.name, self.seed = f"stub/{j}", j


def _stub_sweep(calls):
    """A sweep whose tracking objective is an additive function of mu13 and q_psi plus a noise-case term."""

    def sweep(members, cases, **kw):
        calls.append(len(members))
        rows = []
        for i, p in enumerate(members):
            g = p.guidance
            for j in range(2):
                t = 0.05 + 0.3 * (float(g.mu13) - 0.6) ** 2 + 0.02 * float(g.q_psi) + 0.01 * j
                rows.append({"member": i, "case": j, "tracking": t, "exposure": 1.0})
        return SweepResult(rows, [], len(members), 2, 4, 1, 0, 1, 0.1, 1)

    return sweep


def test_run_tune_taguchi_on_a_stubbed_sweep_writes_every_output(monkeypatch, tmp_path):
    import tuning.sweep
    import tuning.tune

    calls = []
    monkeypatch.setattr(tuning.sweep, "sweep", _stub_sweep(calls))
    monkeypatch.setattr(tuning.tune, "_cases", lambda *a: ([_Case(0), _Case(1)], []))
    r = tuning.tune.run_tune("taguchi", "tracking", EXAMPLES / "factors_small.json", 18, tmp_path, progress=False)
    assert r["array"] == "L9" and r["budget"] == {"limit": 18, "rollouts": 18, "rows": 9, "cases": 2}
    assert calls[:2] == [9, 1]  # the design, then the confirmation run
    assert r["prediction"]["levels"]["mu13"] == 1  # mu13 = 0.6 minimizes the stub
    assert r["confirmation"]["values"]["mu13"] == 0.6
    # the predicted optimum sums the factors significant at alpha only (the default); "all" sums every one
    sig = {row["source"] for row in r["anova"] if row.get("p") is not None and row["p"] < 0.05}
    assert "mu13" in sig and set(r["prediction"]["factors_in_sum"]) == sig
    r_all = tuning.tune.run_tune("taguchi", "tracking", EXAMPLES / "factors_small.json", 18, tmp_path / "all",
                                 progress=False, predict="all")
    unpooled = {row["source"] for row in r_all["anova"] if row.get("p") is not None}
    assert set(r_all["prediction"]["factors_in_sum"]) == unpooled >= sig
    with pytest.raises(jg.ParameterError, match="--predict"):
        tuning.tune.run_tune("taguchi", "tracking", EXAMPLES / "factors_small.json", 18, tmp_path, predict="some")
    for f in ("results.json", "best_params.json", "confirmation.txt", "response_table.txt", "main_effects.png",
              "sn_ratios.png"):
        assert (tmp_path / f).exists(), f
    best = jg.params.load(tmp_path / "best_params.json")
    assert best.guidance.mu13 == 0.6
    assert json.loads((tmp_path / "results.json").read_text())["anova"][-1]["source"] == "total"
    with pytest.raises(jg.ParameterError, match="over --budget"):
        tuning.tune.run_tune("taguchi", "tracking", EXAMPLES / "factors_small.json", 17, tmp_path, progress=False)


def test_run_tune_random_and_grid_on_a_stubbed_sweep(monkeypatch, tmp_path):
    import tuning.sweep
    import tuning.tune

    calls = []
    monkeypatch.setattr(tuning.sweep, "sweep", _stub_sweep(calls))
    monkeypatch.setattr(tuning.tune, "_cases", lambda *a: ([_Case(0), _Case(1)], []))
    r = tuning.tune.run_tune("random", "tracking", EXAMPLES / "factors_small.json", 20, tmp_path, progress=False)
    assert r["budget"]["rows"] == 10 and calls[0] == 10
    y = np.asarray(r["y"])
    assert r["best_row"] == int(np.argmin(y.mean(1)))
    r = tuning.tune.run_tune("grid", "tracking", EXAMPLES / "factors_small.json", 162, tmp_path, progress=False)
    assert r["budget"]["rows"] == 81


def test_run_tune_gradient_on_a_stubbed_optimizer_writes_every_output(monkeypatch, tmp_path):
    import tuning.gradient
    import tuning.sweep
    import tuning.tune

    calls = []
    seen = {}

    def fake_tune(base, names, cases, weights, steps, ranges, checkpoint, progress):
        seen.update(names=names, steps=steps, ranges=ranges)
        vals = {"mu13": 0.61, "mu14": 0.5, "q_psi": 0.5, "nu_dis": 0.8}
        hist = [{"step": i, "loss": 0.1 - 0.01 * i, "grad_norm": 1.0, "finite": True, "values": vals}
                for i in range(steps + 1)]  # fmt: skip
        return tuning.gradient.GradientResult(vals, {}, base, hist, 0, hist[-1]["loss"], 0.1, steps + 1,
                                              {"wall_s": 1.0}, 0)  # fmt: skip

    monkeypatch.setattr(tuning.sweep, "sweep", _stub_sweep(calls))
    monkeypatch.setattr(tuning.gradient, "tune_gradient", fake_tune)
    monkeypatch.setattr(tuning.tune, "_cases", lambda *a: ([_Case(0), _Case(1)], []))
    r = tuning.tune.run_tune("gradient", "tracking", EXAMPLES / "factors_small.json", 30, tmp_path, progress=False)
    assert r["method"] == "gradient" and r["budget"]["rows"] == 5 and r["confirmation"]["mean"] > 0
    assert seen["steps"] == 30 // (2 * tuning.tune.GRAD_COST) - 1 and seen["ranges"]["mu13"] == (0.4, 0.9)
    assert calls == [1]  # the confirmation run only
    for f in ("results.json", "best_params.json", "confirmation.txt", "gradient_loss.png"):
        assert (tmp_path / f).exists(), f
    assert jg.params.load(tmp_path / "best_params.json").guidance.mu13 == 0.61
    assert "0 step(s) skipped" in (tmp_path / "confirmation.txt").read_text()
    with pytest.raises(jg.ParameterError, match=r"mu11 .*not reach the objective"):
        tuning.tune.run_tune("gradient", "tracking", EXAMPLES / "factors_l54.json", 30, tmp_path, progress=False)
    with pytest.raises(jg.ParameterError, match="needs --budget >= 12"):
        tuning.tune.run_tune("gradient", "tracking", EXAMPLES / "factors_small.json", 11, tmp_path, progress=False)
    with pytest.raises(jg.ParameterError, match="time_to_goal.*not differentiable"):
        tuning.tune.run_tune("gradient", "time_to_goal", EXAMPLES / "factors_small.json", 30, tmp_path,
                             progress=False)
