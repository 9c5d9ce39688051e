r"""Taguchi designs and their analysis: S/N ratios, main effects, ANOVA with pooling, predicted optimum.

A Taguchi study crosses an inner (control) orthogonal array of parameter settings with an outer
(noise) array or list of noise cases (:func:`crossed`); each inner row i gives responses y[i, j]
over the outer cases j, summarized by a signal-to-noise ratio (:func:`sn_ratio`, in dB, larger is
better whatever the goal):

    smaller-the-better   eta = -10 log10(mean_j y_ij^2)
    larger-the-better    eta = -10 log10(mean_j 1 / y_ij^2)
    nominal-the-best     eta =  10 log10(ybar_i^2 / s_i^2)          (s^2 with ddof = 1)
    nominal (variance)   eta = -10 log10(s_i^2)

The main effect of factor f at level l is the mean response over the rows at that level
(:func:`main_effects`).  ANOVA (:func:`anova`) decomposes the total sum of squares of the responses
(one per row, or r replicates per row) into one term per factor, SS_f = sum_l n_l (ybar_fl - ybar)^2
with s_f - 1 degrees of freedom (exact for an orthogonal array, whose factor contrasts are
orthogonal), and the error: the rest, which also receives the factors listed in ``pool`` (Taguchi's
pooling, e.g. Ross, *Taguchi Techniques for Quality Engineering*, 2nd ed., McGraw-Hill 1996, Ch. 6).
Percent contribution rho_f = (SS_f - df_f V_e) / SS_T; the error's rho_e = 100 - sum rho_f.

The predicted response at chosen levels is ybar + sum_f (ybar_{f, l_f} - ybar) over the unpooled
factors (:func:`predict`), with the confidence half-widths (Ross 1996, Ch. 7)

    CI_mean = sqrt(F(alpha; 1, df_e) V_e / n_eff),   CI_conf = sqrt(F(alpha; 1, df_e) V_e (1/n_eff + 1/r))

for the mean and for the mean of r confirmation runs, n_eff = N_obs / (1 + sum of the df of the
factors in the prediction).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import stats

from tuning.arrays import CATALOGUE, DesignError, gwlp, is_balanced, levels, oa, smallest_for, strength

__all__ = [
    "CATALOGUE", "DesignError", "Anova", "Prediction", "anova", "auto_pool", "crossed", "gwlp", "is_balanced",
    "levels", "main_effects", "oa", "optimum", "predict", "smallest_for", "sn_ratio", "strength",
]  # fmt: skip

SN_KINDS = ("smaller", "larger", "nominal", "nominal_var")


def sn_ratio(y, kind: str = "smaller", axis: int = -1) -> np.ndarray:
    """Signal-to-noise ratio (dB, larger is better) of responses y along ``axis`` (the noise cases).

    Args:
        y: responses [..., n_noise] (``larger``: nonzero; ``nominal``: n_noise >= 2, not constant).
        kind: "smaller", "larger", "nominal" or "nominal_var" (formulas in the module docstring).
    Returns:
        float [...].
    """
    y = np.asarray(y, float)
    if kind == "smaller":
        return -10 * np.log10(np.mean(y**2, axis=axis))
    if kind == "larger":
        if np.any(y == 0):
            raise DesignError("sn_ratio: kind 'larger' needs nonzero responses y")
        return -10 * np.log10(np.mean(1.0 / y**2, axis=axis))
    if kind in ("nominal", "nominal_var"):
        if y.shape[axis] < 2:
            raise DesignError(f"sn_ratio: kind {kind!r} needs >= 2 noise cases along axis {axis}")
        var = np.var(y, axis=axis, ddof=1)
        if kind == "nominal_var":
            return -10 * np.log10(var)
        return 10 * np.log10(np.mean(y, axis=axis) ** 2 / var)
    raise DesignError(f"sn_ratio: kind {kind!r} is not one of {', '.join(SN_KINDS)}")


def crossed(inner, outer) -> np.ndarray:
    """The inner x outer (crossed) design: every inner row with every outer row.

    Args:
        inner: int [N_i, k_i] (control factors); outer: int [N_o, k_o] (noise factors), or an int
            N_o for N_o unstructured noise cases.
    Returns:
        int [N_i, N_o, 2]: (inner row, outer row) index pairs; run (i, j) uses inner[i] and outer[j],
        its response goes to y[i, j].
    """
    n_i = len(np.asarray(inner))
    n_o = int(outer) if np.ndim(outer) == 0 else len(np.asarray(outer))
    if n_i < 1 or n_o < 1:
        raise DesignError(f"crossed: the inner ({n_i} rows) and outer ({n_o} rows) designs must be non-empty")
    return np.stack(np.meshgrid(np.arange(n_i), np.arange(n_o), indexing="ij"), -1)


def _design_y(design, y):
    D = np.asarray(design)
    if D.ndim != 2 or not np.issubdtype(D.dtype, np.integer) or D.min() < 0:
        raise DesignError(f"design must be a non-negative int array [N, k], got shape {D.shape} dtype {D.dtype}")
    Y = np.asarray(y, float)
    if Y.ndim == 1:
        Y = Y[:, None]
    if Y.ndim != 2 or len(Y) != len(D):
        raise DesignError(f"y must be [N] or [N, r] with N = {len(D)} design rows, got shape {np.shape(y)}")
    if not np.all(np.isfinite(Y)):
        raise DesignError("y must be finite (a failed rollout needs a finite penalty value)")
    return D, Y


def _names(D, names):
    if names is None:
        return [f"c{j}" for j in range(D.shape[1])]
    names = list(names)
    if len(names) != D.shape[1] or len(set(names)) != len(names):
        raise DesignError(f"names must be {D.shape[1]} distinct column names, got {names}")
    return names


def main_effects(design, y, names=None) -> dict[str, np.ndarray]:
    """Mean response at each level of each column: {name: float [s_f]} (the response table).

    Args:
        design: int [N, k] (levels 0..s_f-1); y: [N] or [N, r] (r replicates per row, averaged).
        names: column names (default c0, c1, ...).
    """
    D, Y = _design_y(design, y)
    ym = Y.mean(1)
    return {n: np.array([ym[D[:, j] == lv].mean() for lv in range(int(D[:, j].max()) + 1)])
            for j, n in enumerate(_names(D, names))}  # fmt: skip


@dataclass(frozen=True)
class Anova:
    """An ANOVA table.  Per factor (unpooled, in column order): ``factors``, ``df``, ``ss``, ``ms``, ``f``,
    ``p`` and ``rho`` (percent contribution); ``pooled`` the names moved into the error; the error's
    ``df_e``, ``ss_e``, ``ms_e`` (V_e), ``rho_e``; ``ss_t`` the total (about the mean), ``n_obs``."""

    factors: tuple
    df: np.ndarray
    ss: np.ndarray
    ms: np.ndarray
    f: np.ndarray
    p: np.ndarray
    rho: np.ndarray
    pooled: tuple
    df_e: int
    ss_e: float
    ms_e: float
    rho_e: float
    ss_t: float
    n_obs: int
    means: dict
    grand: float

    def as_rows(self) -> list[dict]:
        """The table as dicts (for JSON and printing)."""
        rows = [dict(source=n, df=int(d), ss=float(s), ms=float(m), F=float(f), p=float(p), rho_pct=float(r))
                for n, d, s, m, f, p, r in zip(self.factors, self.df, self.ss, self.ms, self.f, self.p, self.rho,
                                               strict=True)]  # fmt: skip
        rows.append(dict(source="error" + (f" (pooled: {', '.join(self.pooled)})" if self.pooled else ""),
                         df=self.df_e, ss=self.ss_e, ms=self.ms_e, F=None, p=None, rho_pct=self.rho_e))
        rows.append(dict(source="total", df=self.n_obs - 1, ss=self.ss_t, ms=None, F=None, p=None, rho_pct=100.0))
        return rows

    def __str__(self) -> str:
        fmt = lambda v, w=".4g": "" if v is None else format(v, w)
        lines = [f"{'source':<28}{'df':>4}{'SS':>12}{'MS':>12}{'F':>10}{'p':>10}{'rho %':>8}"]
        for r in self.as_rows():
            lines.append(f"{r['source']:<28}{r['df']:>4}{fmt(r['ss']):>12}{fmt(r['ms']):>12}{fmt(r['F']):>10}"
                         f"{fmt(r['p']):>10}{fmt(r['rho_pct'], '.1f'):>8}")
        return "\n".join(lines)


def _ss(D, Y, j):
    ym, n = Y.mean(), Y.size
    out = 0.0
    for lv in np.unique(D[:, j]):
        sel = Y[D[:, j] == lv]
        out += sel.size * (sel.mean() - ym) ** 2
    return out if n else 0.0


def anova(design, y, names=None, pool=()) -> Anova:
    """ANOVA of responses over an orthogonal design, with explicit pooling.

    Args:
        design: int [N, k], the columns of an orthogonal array assigned to factors (an unassigned
            column may be left out: its variation goes to the error).
        y: [N] (one response per row, e.g. the S/N ratio) or [N, r] (r replicates per row).
        names: column names (default c0, c1, ...).
        pool: names of columns to pool into the error, or "auto" (:func:`auto_pool`).
    Returns:
        :class:`Anova`.
    Raises:
        DesignError: bad shapes, unknown pooled names, or no error degrees of freedom left (a
            saturated design needs ``pool``).
    """
    D, Y = _design_y(design, y)
    names = _names(D, names)
    if isinstance(pool, str):
        if pool != "auto":
            raise DesignError(f"pool must be a list of column names or 'auto', got {pool!r}")
        pool = auto_pool(D, Y, names)
    pool = tuple(pool)
    bad = [p for p in pool if p not in names]
    if bad:
        raise DesignError(f"pool: unknown column(s) {bad}; columns are {names}")
    n_obs = Y.size
    ss_t = float(((Y - Y.mean()) ** 2).sum())
    keep = [j for j, n in enumerate(names) if n not in pool]
    df = np.array([len(np.unique(D[:, j])) - 1 for j in keep])
    ss = np.array([_ss(D, Y, j) for j in keep])
    df_e = n_obs - 1 - int(df.sum())
    if df_e <= 0:
        raise DesignError(f"anova: no error degrees of freedom ({n_obs} observations, {int(df.sum())} factor df): "
                          "pool the smallest factors (pool=[...] or pool='auto') or add replicates")
    ss_e = max(ss_t - float(ss.sum()), 0.0)
    ms_e = ss_e / df_e
    ms = ss / df
    with np.errstate(divide="ignore", invalid="ignore"):
        f = np.where(ms_e > 0, ms / ms_e, np.inf)
    p = stats.f.sf(f, df, df_e)
    rho = 100 * (ss - df * ms_e) / ss_t if ss_t > 0 else np.zeros_like(ss)
    means = {names[j]: np.array([Y[D[:, j] == lv].mean() for lv in range(int(D[:, j].max()) + 1)]) for j in keep}
    return Anova(tuple(names[j] for j in keep), df, ss, ms, f, p, rho, pool, df_e, ss_e, ms_e,
                 float(100 - rho.sum()), ss_t, n_obs, means, float(Y.mean()))  # fmt: skip


def auto_pool(design, y, names=None) -> tuple:
    """Taguchi's "pooling up": pool the factors of smallest SS until the pooled df reach half the factor df.

    (Ross 1996, Ch. 6: pool about half the degrees of freedom; a rule of thumb, stated here so that a
    result using it can say so.)  Returns the pooled names, smallest SS first.
    """
    D, Y = _design_y(design, y)
    names = _names(D, names)
    ss = [_ss(D, Y, j) for j in range(D.shape[1])]
    df = [len(np.unique(D[:, j])) - 1 for j in range(D.shape[1])]
    order = np.argsort(ss, kind="stable")
    half, got, pooled = sum(df) / 2, 0, []
    for j in order:
        if got >= half:
            break
        pooled.append(names[j])
        got += df[j]
    return tuple(pooled)


@dataclass(frozen=True)
class Prediction:
    """A predicted mean response at chosen levels: ``value``, the half-widths ``ci_mean`` (of the mean)
    and ``ci_confirm`` (of the mean of ``r`` confirmation runs) at confidence 1 - ``alpha``, ``n_eff``,
    ``levels`` {factor: level}, ``factors`` used (the unpooled ones)."""

    value: float
    ci_mean: float
    ci_confirm: float
    n_eff: float
    alpha: float
    r: int
    levels: dict
    factors: tuple

    def contains(self, y_confirm: float) -> bool:
        """True iff a confirmation mean lies within value +- ci_confirm."""
        return abs(float(y_confirm) - self.value) <= self.ci_confirm


def predict(table: Anova, levels: dict, alpha: float = 0.05, r: int = 1) -> Prediction:
    """The additive-model prediction at ``levels`` ({factor: level}; unpooled factors not given are
    left out of the sum) with its confidence intervals (module docstring)."""
    if not 0 < alpha < 1:
        raise DesignError(f"predict: alpha = {alpha} must be in (0, 1)")
    if r < 1:
        raise DesignError(f"predict: r = {r} confirmation runs must be >= 1")
    unknown = [k for k in levels if k not in table.means]
    if unknown:
        raise DesignError(f"predict: {unknown} are not unpooled factors of the table ({list(table.means)})")
    used = tuple(k for k in table.factors if k in levels)
    val = table.grand + sum(table.means[k][int(levels[k])] - table.grand for k in used)
    dfs = sum(int(d) for n, d in zip(table.factors, table.df, strict=True) if n in used)
    n_eff = table.n_obs / (1 + dfs)
    F = float(stats.f.ppf(1 - alpha, 1, table.df_e))
    return Prediction(float(val), float(np.sqrt(F * table.ms_e / n_eff)),
                      float(np.sqrt(F * table.ms_e * (1 / n_eff + 1 / r))), float(n_eff), alpha, r,
                      {k: int(levels[k]) for k in used}, used)  # fmt: skip


def optimum(table: Anova, maximize: bool = True, significant: float | None = None, alpha: float = 0.05,
            r: int = 1) -> Prediction:
    """The best level of every unpooled factor (largest mean if ``maximize``, as for S/N ratios) and its
    prediction.  ``significant``: keep only factors with p < significant in the prediction (the others
    keep their best level in ``levels`` but add nothing to the sum)."""
    pick = {k: int(np.argmax(m) if maximize else np.argmin(m)) for k, m in table.means.items()}
    use = pick if significant is None else {k: v for k, v, p in zip(pick, pick.values(), table.p, strict=True)
                                            if p < significant}  # fmt: skip
    pred = predict(table, use, alpha, r)
    return Prediction(pred.value, pred.ci_mean, pred.ci_confirm, pred.n_eff, alpha, r, pick, pred.factors)
