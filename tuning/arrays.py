r"""Orthogonal arrays by construction, their strength check and generalized word-length pattern.

An orthogonal array OA(N, s_1^{k_1} ... s_g^{k_g}, t) is an N x k integer matrix whose column j takes
levels 0..s_j-1 and in which every N x t submatrix holds every level combination equally often
(strength t; Hedayat, Sloane and Stufken, *Orthogonal Arrays*, Springer 1999, "HSS" below).  Taguchi's
designs L_N are strength-2 arrays.  Constructions here (each array is strength-checked when built):

* Rao-Hamming (HSS Thm 3.20): OA(q^n, (q^n - 1)/(q - 1), q, 2) for q in {2, 3, 4, 5, 7}: rows are all of
  GF(q)^n, columns the dot products with one representative of each projective point.  n = 2 is
  Bose's OA(q^2, q + 1, q, 2).  Gives L4, L8, L16, L32, L64 (two levels), L9, L27, L81, L16(4^5), L25.
* Sylvester / Paley (HSS Sect. 7.4): two-level arrays from Hadamard matrices; Paley I for prime
  p = 3 mod 4 gives L12 (p = 11) and L20 (p = 19).
* Addelman-Kempthorne (1961; HSS Sect. 3.3): OA(2q^2, 2q + 1, q, 2) for odd prime q; with the block
  index as a two-level column, L18 = OA(18, 2^1 3^7).
* Difference schemes (HSS Ch. 6): a D(r, c, s) over GF(s) gives OA(rs, s^c r^1) (rows d_i + u, and
  the row index i); the r-level column is then replaced by an OA(r, ...) (expansive replacement).
  D(12, 12, 3) (a generalized Hadamard matrix GH(12, 3), found by an exhaustive normalized search
  and tabulated below) with L12 gives L36 = OA(36, 2^11 3^12); D(18, 18, 3) = D(6, 6, 3) (+) D(3, 3, 3)
  (Kronecker sum) with L18 gives L54 = OA(54, 2^1 3^25), the smallest of :data:`CATALOGUE` with 18
  three-level columns.
* Mixed levels by collapsing (:func:`collapse`): merge the levels of a column (e.g. 3 -> 2 by
  0, 1, 2 -> 0, 1, 0); the array stays orthogonal in the proportional-frequency sense.

:func:`strength` (the largest t such that every t columns are balanced, in proportional frequencies)
and :func:`gwlp` (the generalized word-length pattern of Xu and Wu, Ann. Statist. 29 (2001) 1066-1077,
from the distance distribution by their MacWilliams identity) summarize an array; arrays with equal
parameters need not be isomorphic, so the tests compare these, not rows.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass
from functools import cache

import numpy as np


class DesignError(ValueError):
    """A design cannot be built or used as asked (the message names the argument and what is allowed)."""


# ----------------------------------------------------------------------------------------------
# finite fields GF(q), q in {2, 3, 4, 5, 7}


@cache
def _gf(q: int):
    """(add, mul) tables of GF(q), read-only int arrays [q, q]."""
    if q in (2, 3, 5, 7, 11, 13):
        e = np.arange(q)
        add, mul = (e[:, None] + e[None]) % q, (e[:, None] * e[None]) % q
    elif q == 4:  # GF(2)[x] / (x^2 + x + 1): 0, 1, x = 2, x + 1 = 3
        e = np.arange(4)
        add = e[:, None] ^ e[None]
        mul = np.zeros((4, 4), int)
        for a, b in itertools.product(range(4), repeat=2):
            p = 0
            for bit in range(2):  # carry-less product
                if b >> bit & 1:
                    p ^= a << bit
            if p & 4:
                p ^= 0b111
            mul[a, b] = p
    else:
        raise DesignError(f"GF(q): q = {q} is not supported; allowed q in 2, 3, 4, 5, 7, 11, 13")
    add.setflags(write=False)
    mul.setflags(write=False)
    return add, mul


def _ro(a: np.ndarray) -> np.ndarray:
    a = np.ascontiguousarray(a, dtype=np.int64)
    a.setflags(write=False)
    return a


# ----------------------------------------------------------------------------------------------
# constructions


def rao_hamming(q: int, n: int) -> np.ndarray:
    """OA(q^n, (q^n - 1)/(q - 1), q, 2) over GF(q) (HSS Thm 3.20); n = 2 is Bose's OA(q^2, q + 1, q, 2).

    Args:
        q: levels, a prime power in 2, 3, 4, 5, 7.
        n: n >= 2 (runs q^n).
    Returns:
        int array [q^n, (q^n - 1)/(q - 1)], levels 0..q-1.
    """
    if n < 2:
        raise DesignError(f"rao_hamming: n = {n} must be an integer >= 2")
    add, mul = _gf(q)
    rows = np.array(list(itertools.product(range(q), repeat=n)))  # all of GF(q)^n
    cols = [v for v in rows if v.any() and v[np.flatnonzero(v)[0]] == 1]  # projective points
    out = np.zeros((len(rows), len(cols)), int)
    for c, v in enumerate(cols):
        acc = np.zeros(len(rows), int)
        for k in range(n):
            acc = add[acc, mul[rows[:, k], v[k]]]
        out[:, c] = acc
    return _ro(out)


def bose(q: int) -> np.ndarray:
    """Bose's OA(q^2, q + 1, q, 2) (= :func:`rao_hamming` (q, 2))."""
    return rao_hamming(q, 2)


def sylvester(n: int) -> np.ndarray:
    """Two-level OA(n, n - 1, 2, 2) from the Sylvester Hadamard matrix of order n = 2^k >= 4."""
    if n < 4 or n & (n - 1):
        raise DesignError(f"sylvester: n = {n} must be a power of 2 >= 4")
    H = np.array([[1]])
    while len(H) < n:
        H = np.block([[H, H], [H, -H]])
    return _hadamard_oa(H)


def paley(p: int) -> np.ndarray:
    """Two-level OA(p + 1, p, 2, 2) from the Paley I Hadamard matrix, p a prime = 3 mod 4 (L12: 11, L20: 19)."""
    if p % 4 != 3 or p < 3 or any(p % d == 0 for d in range(2, int(math.isqrt(p)) + 1)):
        raise DesignError(f"paley: p = {p} must be a prime = 3 (mod 4)")
    residues = {(x * x) % p for x in range(1, p)}
    chi = np.array([0] + [1 if a in residues else -1 for a in range(1, p)])
    Q = chi[(np.arange(p)[None, :] - np.arange(p)[:, None]) % p]  # Jacobsthal Q[i, j] = chi(j - i)
    S = np.zeros((p + 1, p + 1), int)
    S[0, 1:], S[1:, 0], S[1:, 1:] = 1, -1, Q
    H = S + np.eye(p + 1, dtype=int)
    H = H * H[:, :1]  # normalize the first column to +1
    return _hadamard_oa(H)


def _hadamard_oa(H: np.ndarray) -> np.ndarray:
    n = len(H)
    assert np.array_equal(H @ H.T, n * np.eye(n, dtype=int)), "not a Hadamard matrix"
    H = H * H[:, :1]  # first column +1
    H = H * H[:1, :]  # first row +1
    return _ro((H[:, 1:] < 0).astype(int))


def addelman_kempthorne(q: int) -> np.ndarray:
    """Addelman-Kempthorne OA(2q^2, 2q + 1, q, 2) for an odd prime q (Ann. Math. Statist. 32 (1961) 1167).

    Block 1, rows (i, j) in GF(q)^2: j; i + m j (m = 1..q-1); i^2 + m i + j (m = 0..q-1); i.
    Block 2: j; i + m j + b_m; k i^2 + j; k i^2 + k m i + j + c_m (m = 1..q-1); i, with k a quadratic
    non-residue, b_m = (k - 1) / (4 k m), c_m = m^2 (k - 1) / 4 (the constants of A&K's Lemma 5).
    """
    if q % 2 == 0 or q not in (3, 5, 7, 11, 13):
        raise DesignError(f"addelman_kempthorne: q = {q} must be an odd prime in 3, 5, 7, 11, 13")
    inv = lambda a: pow(int(a) % q, q - 2, q)
    k = next(a for a in range(2, q) if pow(a, (q - 1) // 2, q) == q - 1)  # a non-residue
    four = 4 % q
    b = [0] + [((k - 1) * inv(four * k * m)) % q for m in range(1, q)]
    c = [0] + [(m * m * (k - 1) * inv(four)) % q for m in range(1, q)]
    rows = []
    for blk in (0, 1):
        for i, j in itertools.product(range(q), repeat=2):
            if blk == 0:
                r = [j, *[(i + m * j) % q for m in range(1, q)], *[(i * i + m * i + j) % q for m in range(q)], i]
            else:
                ks = k * i * i
                r = [j, *[(i + m * j + b[m]) % q for m in range(1, q)], (ks + j) % q,
                     *[(ks + k * m * i + j + c[m]) % q for m in range(1, q)], i]  # fmt: skip
            rows.append(r)
    return _ro(np.array(rows))


# D(6, 6, 3) (HSS Table 6.4 form) and a generalized Hadamard matrix GH(12, 3) = D(12, 12, 3) over GF(3)
# (first row and column zero; found by a depth-first search over normalized rows, each row with
# every symbol four times, and checked when used)
_D6 = ((0, 0, 0, 0, 0, 0), (0, 0, 1, 2, 2, 1), (0, 1, 0, 1, 2, 2), (0, 2, 1, 0, 1, 2), (0, 2, 2, 1, 0, 1),
       (0, 1, 2, 2, 1, 0))  # fmt: skip
_GH12 = (
    (0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0), (0, 0, 0, 0, 1, 1, 1, 1, 2, 2, 2, 2), (0, 0, 0, 1, 0, 2, 2, 2, 1, 1, 1, 2),
    (0, 0, 1, 2, 2, 0, 1, 2, 0, 1, 2, 1), (0, 1, 0, 2, 2, 1, 2, 0, 2, 0, 1, 1), (0, 1, 2, 0, 1, 2, 0, 2, 0, 2, 1, 1),
    (0, 1, 2, 1, 2, 0, 0, 1, 2, 1, 0, 2), (0, 1, 2, 2, 0, 2, 1, 1, 1, 0, 2, 0), (0, 2, 1, 0, 2, 0, 2, 1, 1, 2, 1, 0),
    (0, 2, 1, 1, 0, 2, 1, 0, 2, 2, 0, 1), (0, 2, 1, 2, 1, 1, 0, 2, 1, 0, 0, 2), (0, 2, 2, 1, 1, 1, 2, 0, 0, 1, 2, 0),
)  # fmt: skip


def is_difference_scheme(D, s: int) -> bool:
    """True iff every difference of two distinct columns of D (over Z_s) holds each element equally often."""
    D = np.asarray(D)
    r, c = D.shape
    if r % s:
        return False
    for a, b in itertools.combinations(range(c), 2):
        if not np.all(np.bincount((D[:, a] - D[:, b]) % s, minlength=s) == r // s):
            return False
    return True


def kron_sum(D1, D2, s: int) -> np.ndarray:
    """Kronecker sum over Z_s: entry ((i1, i2), (j1, j2)) = D1[i1, j1] + D2[i2, j2] (a difference scheme if both)."""
    D1, D2 = np.asarray(D1), np.asarray(D2)
    return (D1[:, None, :, None] + D2[None, :, None, :]).reshape(len(D1) * len(D2), -1) % s


def from_difference_scheme(D, s: int) -> np.ndarray:
    """OA(r s, s^c r^1, 2) from a difference scheme D(r, c, s) over Z_s (s prime): rows (D[i] + u, i)."""
    D = np.asarray(D)
    if not is_difference_scheme(D, s):
        raise DesignError(f"from_difference_scheme: D ({D.shape[0]} x {D.shape[1]}) is not a difference scheme "
                          f"over Z_{s}")
    r = len(D)
    rows = [np.concatenate([(D[i] + u) % s, [i]]) for i in range(r) for u in range(s)]
    return _ro(np.array(rows))


def replace_column(A, col: int, B) -> np.ndarray:
    """Expansive replacement: column ``col`` of A (levels 0..r-1) by the rows of an OA B with r runs.

    The result is strength 2 if A and B are (HSS Sect. 9.3).  B's columns go where ``col`` was.
    """
    A, B = np.asarray(A), np.asarray(B)
    r = int(A[:, col].max()) + 1
    if len(B) != r:
        raise DesignError(f"replace_column: column {col} has {r} levels but the replacing array has {len(B)} runs")
    return _ro(np.concatenate([A[:, :col], B[A[:, col]], A[:, col + 1:]], axis=1))


def collapse(A, col: int, mapping) -> np.ndarray:
    """Merge the levels of column ``col``: level l becomes ``mapping[l]`` (e.g. (0, 1, 0): 3 -> 2 levels).

    The array stays orthogonal in proportional frequencies (HSS Sect. 11.6, "collapsing").
    """
    A = np.array(A)
    m = np.asarray(mapping)
    if len(m) != A[:, col].max() + 1 or set(m.tolist()) != set(range(m.max() + 1)):
        raise DesignError(f"collapse: mapping {tuple(m.tolist())} must list a new level for each of the "
                          f"{A[:, col].max() + 1} levels of column {col}, using every new level")
    A[:, col] = m[A[:, col]]
    return _ro(A)


# ----------------------------------------------------------------------------------------------
# summaries


def levels(A) -> tuple[int, ...]:
    """Number of levels of each column (max + 1)."""
    A = np.asarray(A)
    return tuple(int(A[:, j].max()) + 1 for j in range(A.shape[1]))


def _balanced(A, cols) -> bool:
    """Every level combination of ``cols`` in proportion to its marginal frequencies (equal if balanced)."""
    N = len(A)
    sub = A[:, cols]
    s = [int(A[:, c].max()) + 1 for c in cols]
    idx = np.ravel_multi_index(sub.T, s)
    joint = np.bincount(idx, minlength=int(np.prod(s))).reshape(s).astype(float)
    marg = [np.bincount(A[:, c], minlength=sc) / N for c, sc in zip(cols, s, strict=True)]
    expect = N * np.einsum(",".join("abcdefgh"[: len(s)]) + "->" + "abcdefgh"[: len(s)], *marg)
    return bool(np.allclose(joint, expect, atol=1e-9))


def strength(A, t_max: int = 3) -> int:
    """Largest t <= t_max such that every t columns hold all level combinations in proportion (0 if none).

    For an array whose columns are each balanced this is the usual OA strength.
    """
    A = np.asarray(A)
    t = 0
    for tt in range(1, min(t_max, A.shape[1]) + 1):
        if all(_balanced(A, list(c)) for c in itertools.combinations(range(A.shape[1]), tt)):
            t = tt
        else:
            break
    return t


def is_balanced(A) -> bool:
    """Every column holds each of its levels equally often."""
    A = np.asarray(A)
    return all(np.ptp(np.bincount(A[:, j])) == 0 for j in range(A.shape[1]))


def _kraw(j: int, x: int, n: int, s: int) -> int:
    return sum((-1) ** r * (s - 1) ** (j - r) * math.comb(x, r) * math.comb(n - x, j - r) for r in range(j + 1))


def gwlp(A) -> np.ndarray:
    """Generalized word-length pattern (A_1, ..., A_k) of Xu and Wu (2001), by their MacWilliams identity.

    Columns are grouped by level count s_g (n_g columns each); B is the distance distribution
    (N^-1 times the number of ordered row pairs differing in d_g columns of each group g) and
    A_j = N^-1 sum_{j_1 + ... = j} sum_d B_d prod_g P_{j_g}(d_g; n_g, s_g) with Krawtchouk polynomials P.
    A_1 = A_2 = 0 for a balanced strength-2 array; A_3 measures aliasing of main effects with two-factor
    interactions.  Returns float [k] (A_0 = 1 left out).
    """
    A = np.asarray(A)
    N, k = A.shape
    lv = np.array(levels(A))
    groups = sorted(set(lv.tolist()))
    n_g = [int((lv == s).sum()) for s in groups]
    # distance counts per group for every ordered pair of rows
    d = np.stack([(A[:, None, lv == s] != A[None, :, lv == s]).sum(-1).ravel() for s in groups], -1)
    keys, counts = np.unique(d, axis=0, return_counts=True)
    B = counts / N
    out = np.zeros(k + 1)
    for js in itertools.product(*[range(n + 1) for n in n_g]):
        val = 0.0
        for key, b in zip(keys, B, strict=True):
            val += b * np.prod([_kraw(j, int(x), n, s) for j, x, n, s in zip(js, key, n_g, groups, strict=True)])
        out[sum(js)] += val / N
    out[np.abs(out) < 1e-9] = 0.0
    return out[1:]


# ----------------------------------------------------------------------------------------------
# the catalogue


@dataclass(frozen=True)
class Entry:
    """A catalogue array: its name, level counts, construction and reference."""

    name: str
    runs: int
    levels: tuple
    how: str


def _l18():
    return np.concatenate([np.repeat([0, 1], 9)[:, None], addelman_kempthorne(3)], 1)


def _l36():
    A = from_difference_scheme(np.array(_GH12).T, 3)  # OA(36, 3^12 12^1)
    return replace_column(A, 12, paley(11))[:, list(range(12, 23)) + list(range(12))]  # 2-level columns first


def _l54():
    D18 = kron_sum(np.array(_D6), _bose_d3(), 3)  # D(18, 18, 3)
    A = from_difference_scheme(D18, 3)  # OA(54, 3^18 18^1)
    return replace_column(A, 18, _l18())  # the 18-level column -> L18 (2^1 3^7): OA(54, 2^1 3^25) in place
    # column order: 18 three-level, then L18's 2-level, then its 7 three-level


def _bose_d3():
    e = np.arange(3)
    return (e[:, None] * e[None]) % 3  # D(3, 3, 3): the multiplication table of GF(3)


_BUILD = {
    "L4": (lambda: sylvester(4), "Sylvester H4"),
    "L8": (lambda: sylvester(8), "Sylvester H8"),
    "L9": (lambda: bose(3), "Bose q = 3"),
    "L12": (lambda: paley(11), "Paley I, p = 11"),
    "L16": (lambda: sylvester(16), "Sylvester H16"),
    "L16(4^5)": (lambda: bose(4), "Bose q = 4 over GF(4)"),
    "L18": (_l18, "Addelman-Kempthorne q = 3 + block column"),
    "L20": (lambda: paley(19), "Paley I, p = 19"),
    "L25": (lambda: bose(5), "Bose q = 5"),
    "L27": (lambda: rao_hamming(3, 3), "Rao-Hamming q = 3, n = 3"),
    "L32": (lambda: sylvester(32), "Sylvester H32"),
    "L36": (_l36, "difference scheme GH(12, 3) + Paley L12 replacement"),
    "L54": (_l54, "difference scheme D(6,6,3) (+) D(3,3,3) + L18 replacement"),
    "L64": (lambda: sylvester(64), "Sylvester H64"),
    "L64(4^21)": (lambda: rao_hamming(4, 3), "Rao-Hamming q = 4, n = 3 over GF(4)"),
    "L81": (lambda: rao_hamming(3, 4), "Rao-Hamming q = 3, n = 4"),
}
CATALOGUE = tuple(_BUILD)


@cache
def _built(name: str) -> np.ndarray:
    A = _ro(_BUILD[name][0]())
    if strength(A, 2) < 2 or not is_balanced(A):
        raise AssertionError(f"{name}: construction failed its strength-2 check")  # pragma: no cover
    return A


def oa(name: str) -> np.ndarray:
    """The catalogue array ``name`` (see :data:`CATALOGUE`), built by construction and strength-checked.

    Example:
        >>> oa("L9").shape
        (9, 4)
    """
    if name not in _BUILD:
        raise DesignError(f"oa: unknown array {name!r}; allowed {', '.join(CATALOGUE)}")
    return _built(name)


def entry(name: str) -> Entry:
    """The catalogue entry (runs, levels, construction) of ``name``."""
    A = oa(name)
    return Entry(name, len(A), levels(A), _BUILD[name][1])


def smallest_for(factor_levels) -> tuple[str, np.ndarray]:
    """The smallest catalogue array with a distinct column for each factor, and the columns assigned.

    Args:
        factor_levels: levels of each factor (ints >= 2).
    Returns:
        (name, columns): int [n_factors], the column of each factor (first fit, in column order).
    Raises:
        DesignError: no catalogue array holds these factors.
    """
    need = [int(s) for s in factor_levels]
    if any(s < 2 for s in need):
        raise DesignError(f"smallest_for: factor levels {need} must be integers >= 2")
    for name in sorted(CATALOGUE, key=lambda n: (len(oa(n)), n)):
        lv = list(levels(oa(name)))
        cols, used = [], set()
        for s in need:
            c = next((j for j, x in enumerate(lv) if x == s and j not in used), None)
            if c is None:
                break
            used.add(c)
            cols.append(c)
        else:
            return name, np.array(cols)
    raise DesignError(f"smallest_for: no catalogue array has columns for levels {need} (catalogue: "
                      f"{', '.join(CATALOGUE)})")
