"""Factor files: which parameters a study tunes, their levels or ranges, and coupled constraints.

Format (JSON)::

    {
      "version": 1,
      "base": "tactical",                    # a preset name, or a parameter-file object (Params.to_json)
      "factors": [
        {"name": "mu13", "levels": [0.4, 0.7, 1.0]},    # explicit levels
        {"name": "mu14", "range": [0.2, 1.0]},          # a range (random / grid designs; 3 levels for Taguchi)
        {"name": "q_psi"},                               # default: preset value x (0.5, 1, 1.5), kept in range
        {"name": "mu7-mu6", "levels": [0.4, 0.8, 1.2]}   # coupled: mu7 = mu6 + width
      ]
    }

Coupled constraints are reparametrizations (:data:`COUPLED`), applied after the plain fields:
``mu7-mu6`` (mu7 = mu6 + width > mu6), ``mu16-mu15`` (mu16 = mu15 + gap > mu15) and ``mu17/max``
(mu17 = fraction x :func:`jaxguide.params.max_mu17`, inside the tilt polygon for fraction in [0, 1]).
Every factor must be a float leaf (a tunable scalar) of :data:`jaxguide.params.SPECS` or a coupled name;
shape-fixing statics (horizon, counts) are rejected here (a sweep groups them by value instead).
Each parameter set a design produces is validated; an invalid one raises naming the row and field.
"""

from __future__ import annotations

import itertools
import json
import math
from dataclasses import dataclass

import numpy as np

from jaxguide.params import SPEC_BY_NAME, ParameterError, Params, max_mu17, preset, validate
from jaxguide.params.io import from_dict

COUPLED = {
    "mu7-mu6": ("mu7", "width of the kappa band mu7 - mu6", "m", (0.0, None)),
    "mu16-mu15": ("mu16", "exposed minus sheltered distance mu16 - mu15", "m", (0.0, None)),
    "mu17/max": ("mu17", "mu17 as a fraction of its largest value inside the tilt polygon", "-", (0.0, 1.0)),
}


@dataclass(frozen=True)
class Factor:
    """One factor: ``name`` (a float parameter or a :data:`COUPLED` name), ``levels`` (float tuple) and
    ``range`` (lo, hi) (for random designs)."""

    name: str
    levels: tuple
    range: tuple


def _default_levels(name: str, base: Params) -> tuple:
    if name in COUPLED:
        g = base.guidance
        v = {"mu7-mu6": float(g.mu7) - float(g.mu6), "mu16-mu15": float(g.mu16) - float(g.mu15),
             "mu17/max": float(g.mu17) / max(max_mu17(base), 1e-12)}[name]  # fmt: skip
        lo, hi = COUPLED[name][3]
    else:
        s = SPEC_BY_NAME[name]
        obj = base.vehicle if s.group == "vehicle" else base.guidance
        v = float(np.asarray(getattr(obj, name)))
        raw = [0.5 * v, v, 1.5 * v] if v != 0 else [0.0, 0.5, 1.0]
        out = []
        for x in raw:  # a level outside the spec's range moves toward the preset value until it is inside
            for _ in range(60):
                if s.check(x):
                    break
                x = v + 0.5 * (x - v)
            out.append(float(x))
        return tuple(out)
    raw = [0.5 * v, v, 1.5 * v] if v != 0 else [0.0, 0.5, 1.0]
    eps = 1e-3 * max(abs(v), 1e-3)
    lo_c = -math.inf if lo is None else lo + eps
    hi_c = math.inf if hi is None else hi - eps
    return tuple(float(min(max(x, lo_c), hi_c)) for x in raw)


def parse_factors(d: dict) -> tuple[Params, list[Factor]]:
    """(base parameters, factors) of a factor-file dict (format in the module docstring)."""
    if d.get("version") != 1:
        raise ParameterError(f"factor file: version {d.get('version')!r} is not supported (version 1)")
    b = d.get("base", "tactical")
    base = preset(b) if isinstance(b, str) else from_dict(b, where="factor file base")
    raw = d.get("factors")
    if not isinstance(raw, list) or not raw:
        raise ParameterError("factor file: 'factors' must be a non-empty list of {name, levels | range}")
    out, seen = [], set()
    for f in raw:
        name = f.get("name") if isinstance(f, dict) else None
        if name in seen:
            raise ParameterError(f"factor file: factor {name!r} is listed twice", name=name)
        seen.add(name)
        if name not in COUPLED and (name not in SPEC_BY_NAME or SPEC_BY_NAME[name].kind != "float"):
            kind = SPEC_BY_NAME[name].kind if name in SPEC_BY_NAME else "unknown"
            raise ParameterError(f"factor file: {name!r} ({kind}) cannot be a factor; allowed: the float parameters "
                                 f"of jaxguide.params.SPECS or {', '.join(COUPLED)} (shape-fixing counts are "
                                 "grouped, not tuned)", name=name)
        extra = set(f) - {"name", "levels", "range", "comment"}
        if extra:
            raise ParameterError(f"factor file: factor {name!r} has unknown key(s) {sorted(extra)}", name=name)
        if "levels" in f:
            lv = tuple(float(x) for x in f["levels"])
            if len(lv) < 2 or len(set(lv)) != len(lv):
                raise ParameterError(f"factor file: factor {name!r} needs >= 2 distinct levels, got {lv}", name=name)
        elif "range" in f:
            lo, hi = (float(x) for x in f["range"])
            if not lo < hi:
                raise ParameterError(f"factor file: factor {name!r} range {f['range']} needs lo < hi", name=name)
            lv = (lo, 0.5 * (lo + hi), hi)
        else:
            lv = _default_levels(name, base)
        rng = tuple(float(x) for x in f.get("range", (min(lv), max(lv))))
        out.append(Factor(name, lv, rng))
    return base, out


def load_factors(path) -> tuple[Params, list[Factor]]:
    """Read a factor file (errors name the file)."""
    with open(path) as fh:
        try:
            d = json.load(fh)
        except json.JSONDecodeError as e:
            raise ParameterError(f"{path}: not valid JSON ({e})") from None
    try:
        return parse_factors(d)
    except ParameterError as e:
        raise ParameterError(f"{path}: {e}", name=e.name) from None


def apply(base: Params, values: dict[str, float], where: str = "design") -> Params:
    """``base`` with the factor values set (plain fields first, then the coupled ones), validated."""
    plain = {k: float(v) for k, v in values.items() if k not in COUPLED}
    p = base.replace(**plain)
    g = p.guidance
    kw = {}
    if "mu7-mu6" in values:
        kw["mu7"] = float(g.mu6) + float(values["mu7-mu6"])
    if "mu16-mu15" in values:
        kw["mu16"] = float(g.mu15) + float(values["mu16-mu15"])
    p = p.replace(**kw) if kw else p
    if "mu17/max" in values:
        p = p.replace(mu17=float(values["mu17/max"]) * max_mu17(p))
    try:
        return validate(p)
    except ParameterError as e:
        raise ParameterError(f"{where}: {e}", name=e.name, value=e.value) from None


def taguchi_rows(factors: list[Factor]):
    """(array name, columns, level-index rows int [N, k]) of the smallest catalogue OA for the factors."""
    from tuning.arrays import oa, smallest_for

    name, cols = smallest_for([len(f.levels) for f in factors])
    return name, cols, np.asarray(oa(name))[:, cols]


def design_values(factors: list[Factor], method: str, n: int | None = None, seed: int = 0) -> list[dict]:
    """Factor values of a design: "taguchi" (the OA rows), "grid" (the full factorial of levels) or
    "random" (n uniform draws in each range, seeded)."""
    if method == "taguchi":
        _, _, rows = taguchi_rows(factors)
        return [{f.name: f.levels[int(i)] for f, i in zip(factors, r, strict=True)} for r in rows]
    if method == "grid":
        return [{f.name: x for f, x in zip(factors, combo, strict=True)}
                for combo in itertools.product(*[f.levels for f in factors])]  # fmt: skip
    if method == "random":
        if n is None or n < 1:
            raise ParameterError(f"design_values: method 'random' needs n >= 1 draws, got {n}")
        rng = np.random.default_rng(seed)
        return [{f.name: float(rng.uniform(*f.range)) for f in factors} for _ in range(n)]
    raise ParameterError(f"design_values: method {method!r} is not one of taguchi, grid, random")
