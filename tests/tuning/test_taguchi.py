"""Orthogonal arrays (constructions vs the pyDOE3 catalogue) and the Taguchi analysis (vs statsmodels, Montgomery)."""

import itertools

import numpy as np
import pytest

from tuning import arrays as oa_mod
from tuning import taguchi as tg

# name -> (two-level columns, three-level columns, other levels)
EXPECTED = {
    "L4": (3, 0, ()), "L8": (7, 0, ()), "L9": (0, 4, ()), "L12": (11, 0, ()), "L16": (15, 0, ()),
    "L16(4^5)": (0, 0, (4,) * 5), "L18": (1, 7, ()), "L20": (19, 0, ()), "L25": (0, 0, (5,) * 6),
    "L27": (0, 13, ()), "L32": (31, 0, ()), "L36": (11, 12, ()), "L54": (1, 25, ()), "L64": (63, 0, ()),
    "L64(4^21)": (0, 0, (4,) * 21), "L81": (0, 40, ()),
}  # fmt: skip


@pytest.mark.parametrize("name", tg.CATALOGUE)
def test_catalogue_arrays_are_balanced_strength_2_with_the_named_levels(name):
    A = tg.oa(name)
    lv = tg.levels(A)
    two, three, other = EXPECTED[name]
    assert len(A) == int(name[1:].split("(")[0])
    assert (lv.count(2), lv.count(3), tuple(x for x in lv if x > 3)) == (two, three, other)
    assert tg.is_balanced(A)
    assert tg.strength(A, t_max=2) == 2
    if len(lv) <= 40:  # A_1 = A_2 = 0 is strength 2 in word-length terms
        w = tg.gwlp(A)
        assert w[0] == 0 and w[1] == 0 and w[2] > 0
    with pytest.raises(ValueError):
        A[0, 0] = 1  # read-only: the cached array cannot be corrupted by a caller


def test_strength_3_of_the_resolution_iv_fold_over():
    # L8's columns 1, 2, 4, 7 (= a, b, c, abc) form the 2^(4-1) resolution IV design: strength 3
    A = tg.oa("L8")
    cols = [j for j in range(7) if tg.strength(A[:, [0, 1, j]], 3) == 3]
    assert len(cols) >= 1 and tg.strength(A, 3) == 2  # the full L8 is strength 2 only


pyDOE3 = pytest.importorskip("pyDOE3")
# our name -> pyDOE3's; pyDOE3's labels of L27 ("2^1 3^12") and L36 ("3^23") do not match their arrays
# (13 three-level columns; 11 two-level and 12 three-level), checked below by levels
PYDOE3 = {
    "L4": "L4(2^3)", "L8": "L8(2^7)", "L9": "L9(3^4)", "L12": "L12(2^11)", "L16": "L16(2^15)",
    "L16(4^5)": "L16(4^5)", "L25": "L25(5^6)", "L27": "L27(2^1 3^12)", "L32": "L32(2^31)", "L36": "L36(3^23)",
    "L54": "L54(2^1 3^25)", "L64(4^21)": "L64(4^21)", "L81": "L81(3^40)",
}  # fmt: skip


def _catalogue(name):
    from pyDOE3.doe_taguchi import get_orthogonal_array

    A = np.asarray(get_orthogonal_array(name))
    return A - A.min(0)


@pytest.mark.parametrize("ours", sorted(PYDOE3))
def test_construction_matches_pydoe3_catalogue_by_strength_and_word_length_pattern(ours):
    A, B = tg.oa(ours), _catalogue(PYDOE3[ours])
    assert A.shape == B.shape
    assert sorted(tg.levels(A)) == sorted(tg.levels(B))
    assert tg.strength(B, 2) == 2 and tg.is_balanced(B)
    np.testing.assert_allclose(tg.gwlp(A), tg.gwlp(B), rtol=1e-9, atol=1e-9)


def test_l18_matches_pydoe3_both_forms():
    B = _catalogue("L18(6^1 3^6)")  # OA(18, 6^1 3^6)
    A6 = oa_mod.from_difference_scheme(np.array(oa_mod._D6), 3)  # ours in the same form
    np.testing.assert_allclose(tg.gwlp(A6), tg.gwlp(B), atol=1e-9)
    # the 2^1 3^7 form: the 6-level column replaced by the 2 x 3 full factorial
    f23 = np.array(list(itertools.product(range(2), range(3))))
    B27 = oa_mod.replace_column(B, 0, f23)
    A = tg.oa("L18")
    assert sorted(tg.levels(A)) == sorted(tg.levels(B27))
    assert tg.strength(B27, 2) == 2
    np.testing.assert_allclose(tg.gwlp(A), tg.gwlp(B27), atol=1e-9)


def test_pydoe3_l64_two_level_is_broken_and_we_do_not_use_it():
    # the issue's warning, checked: pyDOE3's "L64(2^31)" is not even balanced (strength < 2)
    B = _catalogue("L64(2^31)")
    assert tg.strength(B, 2) < 2 or not tg.is_balanced(B)
    A = tg.oa("L64")  # ours: Sylvester H64, 63 columns; its first 31 columns are strength 2
    assert tg.strength(A[:, :31], 2) == 2


def _gwlp_by_contrasts(A, j_max):
    """A_j for j <= j_max from orthonormal contrasts (Xu and Wu 2001, Definition 1), independent of the
    MacWilliams route of tuning.arrays.gwlp."""
    N, k = A.shape
    lv = tg.levels(A)
    basis = []
    for j in range(k):
        s = lv[j]
        # orthonormal contrasts on Z_s: QR of a Vandermonde matrix, scaled to sum_l c_l^2 = s
        Q, _ = np.linalg.qr(np.vander(np.arange(s, dtype=float), s, increasing=True))
        C = Q[:, 1:] * np.sqrt(s)
        basis.append(C[A[:, j]])  # [N, s - 1]
    out = []
    for jj in range(1, j_max + 1):
        tot = 0.0
        for cols in itertools.combinations(range(k), jj):
            for comb in itertools.product(*[range(basis[c].shape[1]) for c in cols]):
                x = np.prod([basis[c][:, i] for c, i in zip(cols, comb, strict=True)], axis=0)
                tot += x.sum() ** 2
        out.append(tot / N**2)
    return np.array(out)


@pytest.mark.parametrize("name", ["L12", "L16(4^5)", "L18"])
def test_gwlp_macwilliams_equals_contrast_definition(name):
    A = tg.oa(name)
    np.testing.assert_allclose(tg.gwlp(A)[:3], _gwlp_by_contrasts(A, 3), rtol=1e-9, atol=1e-9)


def test_gwlp_of_a_non_orthogonal_array(rng):
    A = np.stack([rng.integers(0, 2, 10), rng.integers(0, 3, 10), rng.integers(0, 3, 10)], 1)
    A[:3] = [[0, 0, 0], [1, 1, 1], [1, 2, 2]]  # every level present
    w = tg.gwlp(A)
    np.testing.assert_allclose(w, _gwlp_by_contrasts(A, 3), rtol=1e-9, atol=1e-9)
    assert w[0] > 0  # unbalanced columns: A_1 > 0


def test_difference_schemes_and_replacement():
    assert oa_mod.is_difference_scheme(np.array(oa_mod._GH12), 3)
    assert oa_mod.is_difference_scheme(np.array(oa_mod._GH12).T, 3)
    assert oa_mod.is_difference_scheme(oa_mod.kron_sum(np.array(oa_mod._D6), oa_mod._bose_d3(), 3), 3)
    bad = np.array(oa_mod._D6)
    bad[1, 1] = 2
    assert not oa_mod.is_difference_scheme(bad, 3)
    with pytest.raises(tg.DesignError, match="difference scheme"):
        oa_mod.from_difference_scheme(bad, 3)
    with pytest.raises(tg.DesignError, match="runs"):
        oa_mod.replace_column(tg.oa("L9"), 0, tg.oa("L4"))


def test_collapse_keeps_proportional_strength():
    A = oa_mod.collapse(tg.oa("L9"), 0, (0, 1, 0))  # 2^1 3^3 in 9 runs
    assert tg.levels(A) == (2, 3, 3, 3) and not tg.is_balanced(A) and tg.strength(A, 2) == 2
    with pytest.raises(tg.DesignError, match="mapping"):
        oa_mod.collapse(tg.oa("L9"), 0, (0, 2, 0))


def test_smallest_for():
    assert tg.smallest_for([3] * 18)[0] == "L54"  # the 18 three-level factors
    assert tg.smallest_for([3] * 13)[0] == "L27"
    assert tg.smallest_for([2] + [3] * 7)[0] == "L18"
    assert tg.smallest_for([2] * 11 + [3] * 12)[0] == "L36"
    assert tg.smallest_for([2] * 8)[0] == "L12"
    name, cols = tg.smallest_for([2, 3, 3])
    assert name == "L18" and len(set(cols.tolist())) == 3
    with pytest.raises(tg.DesignError, match="no catalogue"):
        tg.smallest_for([7])
    with pytest.raises(tg.DesignError, match="unknown array"):
        tg.oa("L7")


def test_generators_reject_bad_arguments():
    for f, a in ((oa_mod.paley, 13), (oa_mod.sylvester, 12), (oa_mod.addelman_kempthorne, 4),
                 (oa_mod.rao_hamming, 6)):  # fmt: skip
        with pytest.raises(tg.DesignError):
            f(a) if f is not oa_mod.rao_hamming else f(a, 2)


# ----------------------------------------------------------------------------------------------
# analysis


def test_sn_ratios_by_hand():
    y = np.array([[1.0, 2.0, 3.0], [2.0, 2.0, 2.0 + 1e-3]])
    np.testing.assert_allclose(tg.sn_ratio(y, "smaller")[0], -10 * np.log10((1 + 4 + 9) / 3), rtol=1e-14)
    np.testing.assert_allclose(tg.sn_ratio(y, "larger")[0], -10 * np.log10((1 + 1 / 4 + 1 / 9) / 3), rtol=1e-14)
    np.testing.assert_allclose(tg.sn_ratio(y, "nominal")[0], 10 * np.log10(4 / 1.0), rtol=1e-14)  # mean 2, var 1
    np.testing.assert_allclose(tg.sn_ratio(y, "nominal_var")[0], 0.0, atol=1e-14)
    assert tg.sn_ratio(y, "nominal")[1] > 60  # nearly constant: high S/N
    with pytest.raises(tg.DesignError, match="kind"):
        tg.sn_ratio(y, "biggest")
    with pytest.raises(tg.DesignError, match="nonzero"):
        tg.sn_ratio(np.zeros((1, 2)), "larger")


def test_crossed_design_pairs():
    pairs = tg.crossed(tg.oa("L9"), 2)
    assert pairs.shape == (9, 2, 2) and pairs[4, 1].tolist() == [4, 1]
    assert tg.crossed(tg.oa("L9"), tg.oa("L4")).shape == (9, 4, 2)


def _statsmodels_anova(D, Y, names, keep):
    pd = pytest.importorskip("pandas")
    smf = pytest.importorskip("statsmodels.formula.api")
    from statsmodels.stats.anova import anova_lm

    r = Y.shape[1]
    df = pd.DataFrame({f"x_{n}": np.repeat(D[:, j], r) for j, n in enumerate(names)})  # x_: no clash with patsy's C
    df["y"] = Y.ravel()
    fit = smf.ols("y ~ " + " + ".join(f"C(x_{n})" for n in keep), df).fit()
    return anova_lm(fit, typ=1), fit, df


@pytest.mark.parametrize("replicates", [1, 3])
def test_anova_with_pooling_matches_statsmodels(rng, replicates):
    D = tg.oa("L18")
    names = ["A", "B", "C", "D", "E", "F", "G", "H"]
    eff = {"A": [0, 1.5], "B": [0, 2, -1], "D": [1, 0, -1], "G": [0, 0.2, 0.1]}
    Y = 10 + sum(np.asarray(v)[D[:, names.index(k)]] for k, v in eff.items())[:, None]
    Y = Y + 0.3 * rng.standard_normal((18, replicates))
    pool = ["C", "E", "H"]
    t = tg.anova(D, Y if replicates > 1 else Y[:, 0], names, pool=pool)
    keep = [n for n in names if n not in pool]
    ref, _, _ = _statsmodels_anova(D, Y, names, keep)
    assert t.factors == tuple(keep) and t.pooled == tuple(pool)
    for i, n in enumerate(keep):
        row = ref.loc[f"C(x_{n})"]
        np.testing.assert_allclose([t.ss[i], t.df[i], t.f[i], t.p[i]], [row.sum_sq, row.df, row.F, row["PR(>F)"]],
                                   rtol=1e-10, atol=1e-12)  # fmt: skip
    np.testing.assert_allclose([t.ss_e, t.df_e], [ref.loc["Residual"].sum_sq, ref.loc["Residual"].df], rtol=1e-10)
    np.testing.assert_allclose(t.ss_t, ref.sum_sq.sum(), rtol=1e-10)
    np.testing.assert_allclose(t.rho.sum() + t.rho_e, 100.0, rtol=1e-12)
    assert t.rho[keep.index("B")] > t.rho[keep.index("G")]


def test_anova_montgomery_example_6_1_on_l4():
    """Montgomery, *Design and Analysis of Experiments*, 8th ed. (Wiley 2013), Example 6.1 (Table 6.1): the
    2^2 factorial of reactant concentration (A) and catalyst (B) with three replicates; its ANOVA (Table
    6.4): SS_A = 208.33, SS_B = 75.00, SS_AB = 8.33, SS_E = 31.34 on 8 df, SS_T = 323.00; F = 53.15, 19.13,
    2.13.  On the L4 the columns (a, b, ab) are A, B and the AB interaction."""
    D = tg.oa("L4")
    A, B = D[:, 0], D[:, 1]
    assert np.array_equal(D[:, 2], A ^ B)  # the third column is the interaction column
    data = {(0, 0): [28, 25, 27], (1, 0): [36, 32, 32], (0, 1): [18, 19, 23], (1, 1): [31, 30, 29]}
    Y = np.array([data[(int(a), int(b))] for a, b in zip(A, B, strict=True)], float)
    t = tg.anova(D, Y, ["A", "B", "AB"])
    np.testing.assert_allclose(t.ss, [208.333, 75.000, 8.333], atol=5e-4)
    np.testing.assert_allclose([t.ss_e, t.ss_t, t.df_e], [31.34, 323.00, 8], atol=1e-2)
    np.testing.assert_allclose(t.ms_e, 3.92, atol=5e-3)
    # the book divides by the rounded MS_E = 3.92 (exact 31.333 / 8 = 3.9167): F agrees to 0.2 %
    np.testing.assert_allclose(t.f, [53.15, 19.13, 2.13], rtol=2e-3)


def test_anova_needs_error_df_and_auto_pool(rng):
    D = tg.oa("L9")
    y = rng.standard_normal(9) + np.array([0, 3, 6])[D[:, 0]]
    with pytest.raises(tg.DesignError, match="error degrees of freedom"):
        tg.anova(D, y)  # saturated
    t = tg.anova(D, y, pool="auto")
    assert "c0" in t.factors and t.df_e >= 4  # the strong factor stays, half the df pooled
    with pytest.raises(tg.DesignError, match="unknown column"):
        tg.anova(D, y, pool=["zz"])


def test_prediction_equals_ols_and_ci_covers_at_the_stated_rate(rng):
    D = tg.oa("L18")
    names = list("ABCDEFGH")
    truth = 5 + np.array([0, 1.0])[D[:, 0]] + np.array([0, 2.0, -1.0])[D[:, 1]] + np.array([1, 0, -1.0])[D[:, 3]]
    keep = ["A", "B", "D"]
    pool = [n for n in names if n not in keep]
    Y = truth[:, None] + 0.5 * rng.standard_normal((18, 2))
    t = tg.anova(D, Y, names, pool=pool)
    lv = {"A": 1, "B": 1, "D": 0}
    pred = tg.predict(t, lv)
    _, fit, df = _statsmodels_anova(D, Y, names, keep)
    import pandas as pd

    ols = fit.get_prediction(pd.DataFrame({**{f"x_{n}": [0] for n in names}, **{f"x_{k}": [v] for k, v in lv.items()}}))
    np.testing.assert_allclose(pred.value, ols.predicted_mean[0], rtol=1e-10)
    # for an orthogonal array n_eff is exact: the OLS confidence half-width of the mean equals ci_mean
    lo, hi = ols.conf_int(alpha=0.05)[0]
    np.testing.assert_allclose(pred.ci_mean, (hi - lo) / 2, rtol=1e-10)
    assert pred.n_eff == 36 / (1 + 1 + 2 + 2)
    best = tg.optimum(t)
    assert best.levels == {"A": 1, "B": 1, "D": 0}
    # coverage of the confirmation interval (mean of r = 2 new runs at the optimum), 2000 repetitions
    mu = 5 + 1 + 2 + 1
    hits = 0
    for _ in range(2000):
        Yk = truth[:, None] + 0.5 * rng.standard_normal((18, 2))
        p = tg.predict(tg.anova(D, Yk, names, pool=pool), lv, r=2)
        hits += p.contains(mu + 0.5 * rng.standard_normal(2).mean())
    assert abs(hits / 2000 - 0.95) < 0.02
