"""Parameter files: :class:`~jaxguide.params.Params` to and from JSON, every field included.

Format (schema ``jaxguide.params``, version :data:`SCHEMA_VERSION`)::

    {
      "schema": "jaxguide.params",
      "version": 1,
      "vehicle":  {"m": 1.3, "inertia": [0.0123, 0.0123, 0.0224], ...},
      "guidance": {"mu1": 0.9, "mu4": 16, "n_az": 8, "hard_terminal": false, "R_r": [[1, 0, 0], ...], ...}
    }

Every field of :class:`~jaxguide.params.Vehicle` and :class:`~jaxguide.params.Guidance` is written,
static ones (counts, switches) too; arrays as nested lists (row-major), ``mu4`` as an integer (or a
list of integers when batched), static ints as ints, switches as booleans.  Floats are written with
Python's shortest round-trip ``repr``, so a file reads back bit for bit.

On load (:func:`from_dict`, :func:`from_json`, :func:`load`): the schema name and version are checked,
unknown fields are errors, missing fields take the value of ``base`` (default the tactical preset; a
file written by :func:`to_json` has none missing), each value is converted to its field's type
(float leaves to Python floats, or float64 arrays when a list is given: a batch of parameter sets;
array leaves to read-only float64 arrays of their spec's shape; ``mu4`` to int32) and the result is
validated against :data:`~jaxguide.params.SPECS` and :data:`~jaxguide.params.CROSS` (``validate=False``
skips that).  Every problem raises :class:`~jaxguide.params.ParameterError` naming the field.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import fields
from typing import Any

import numpy as np

from jaxguide.params.model import TACTICAL, Guidance, ParameterError, Params, Vehicle
from jaxguide.params.specs import SPEC_BY_NAME, check

SCHEMA = "jaxguide.params"
SCHEMA_VERSION = 1

_SWITCHES = {"hard_terminal", "barrier_weighting", "attitude_constraints", "erratum15_strict"}


def _kind(name: str) -> str:
    s = SPEC_BY_NAME.get(name)
    if s is not None:
        return s.kind
    return "bool" if name in _SWITCHES else "float"  # pragma: no cover - every field has a spec or is a switch


def _encode(name: str, x) -> Any:
    kind = _kind(name)
    if kind == "bool":
        return bool(x)
    if kind == "int":
        return int(x)
    a = np.asarray(x)
    if kind == "intleaf":
        return np.asarray(a, dtype=np.int64).tolist()
    a = np.asarray(a, dtype=np.float64)
    for v in a.ravel():
        if not math.isfinite(float(v)):
            raise ParameterError(f"to_json: parameter {name} = {v!r} is not finite; JSON holds finite numbers only",
                                 name=name, value=x, where="to_json")
    return a.tolist()


def to_dict(p: Params) -> dict:
    """The JSON-ready dict of ``p`` (schema, version, every vehicle and guidance field)."""
    if not isinstance(p, Params):
        raise ParameterError(f"to_json: params must be jaxguide.Params, got {type(p).__name__}", name="params",
                             value=p, where="to_json")
    return {
        "schema": SCHEMA,
        "version": SCHEMA_VERSION,
        "vehicle": {f.name: _encode(f.name, getattr(p.vehicle, f.name)) for f in fields(Vehicle)},
        "guidance": {f.name: _encode(f.name, getattr(p.guidance, f.name)) for f in fields(Guidance)},
    }


def to_json(p: Params, indent: int | None = 1) -> str:
    """``p`` as JSON text (see the module docstring for the format)."""
    return json.dumps(to_dict(p), indent=indent, allow_nan=False)


def _decode(name: str, v, where: str):
    kind = _kind(name)
    bad = lambda why: ParameterError(f"{where}: parameter {name} = {v!r} {why}", name=name, value=v, where=where)
    if kind == "bool":
        if not isinstance(v, bool):
            raise bad("must be true or false")
        return v
    if kind == "int":
        if isinstance(v, bool) or not isinstance(v, int):
            raise bad("must be an integer")
        return v
    if isinstance(v, bool) or (not isinstance(v, (int, float, list))):
        raise bad("must be a number or a list of numbers")
    try:
        a = np.array(v, dtype=np.float64)
    except (ValueError, TypeError):
        raise bad("must be a number or a (rectangular) list of numbers") from None
    if kind == "intleaf":
        if not np.all(a == np.round(a)):
            raise bad("must be an integer (or a list of integers)")
        out = np.array(a, dtype=np.int32)
    elif kind == "array":
        shape = SPEC_BY_NAME[name].shape
        if a.shape[a.ndim - len(shape):] != shape:
            raise bad(f"must have shape {shape} (or a batch of them)")
        out = a
    elif a.ndim == 0:
        return float(a)
    else:
        out = a
    out.setflags(write=False)
    return out


def from_dict(d: dict, base: Params | None = None, validate: bool = True, where: str = "from_json") -> Params:
    """Parameters from a dict in the file format; missing fields from ``base`` (default the tactical preset).

    Raises:
        ParameterError: wrong schema or version, unknown group or field, a value of the wrong type or
            shape, or (``validate=True``) a value outside its range.
    """
    if not isinstance(d, dict):
        raise ParameterError(f"{where}: a parameter file holds a JSON object, got {type(d).__name__}", where=where)
    if d.get("schema", SCHEMA) != SCHEMA:
        raise ParameterError(f"{where}: schema {d.get('schema')!r} is not {SCHEMA!r}", name="schema", where=where)
    ver = d.get("version")
    if ver != SCHEMA_VERSION:
        raise ParameterError(f"{where}: version {ver!r} is not supported (this jaxguide reads version "
                             f"{SCHEMA_VERSION})", name="version", value=ver, where=where)
    extra = set(d) - {"schema", "version", "vehicle", "guidance", "comment"}
    if extra:
        raise ParameterError(f"{where}: unknown top-level key(s) {sorted(extra)}; allowed schema, version, vehicle, "
                             "guidance, comment", where=where)
    base = TACTICAL if base is None else base
    groups = {}
    for group, cls in (("vehicle", Vehicle), ("guidance", Guidance)):
        g = d.get(group, {})
        if not isinstance(g, dict):
            raise ParameterError(f"{where}: {group!r} must be a JSON object", name=group, where=where)
        names = {f.name for f in fields(cls)}
        unknown = sorted(set(g) - names)
        if unknown:
            raise ParameterError(f"{where}: unknown {group} parameter(s) {unknown}", name=unknown[0], where=where)
        groups[group] = {k: _decode(k, v, where) for k, v in g.items()}
    p = base.replace(**groups["vehicle"], **groups["guidance"])
    return check(p, None, where) if validate else p


def from_json(text: str, base: Params | None = None, validate: bool = True) -> Params:
    """Parameters from JSON text (see :func:`from_dict`)."""
    try:
        d = json.loads(text)
    except json.JSONDecodeError as e:
        raise ParameterError(f"from_json: not valid JSON ({e})", where="from_json") from None
    return from_dict(d, base, validate)


def save(p: Params, path: str | os.PathLike) -> None:
    """Write ``p`` to a parameter file."""
    with open(path, "w") as f:
        f.write(to_json(p) + "\n")


def load(path: str | os.PathLike, base: Params | None = None, validate: bool = True) -> Params:
    """Read a parameter file (see :func:`from_dict`); errors name the file."""
    with open(path) as f:
        text = f.read()
    try:
        return from_json(text, base, validate)
    except ParameterError as e:
        raise ParameterError(f"{os.fspath(path)}: {e}", name=e.name, value=e.value, where=e.where) from None
