"""Parameters: the vehicle and the guidance system's user parameters, as frozen pytrees.

Tunable floats are pytree *leaves* (``jax.grad`` and ``vmap`` reach them); counts that fix a
shape and mode switches are *static* fields.  ``mu4`` is an integer-valued array leaf (vmapped,
not differentiated).  :data:`SPECS` is the one place that lists every parameter with its
meaning, unit, type, allowed range and default; every check is generated from it.
:func:`check` checks the named fields (each public entry calls it for the fields it consumes)
and :func:`validate` all of them, raising :class:`ParameterError` naming the entry point, the
parameter, its value and its allowed range.  Concrete values are checked; traced values (inside
jit / vmap) are skipped, so check at the API boundary.

Defaults are the chapter's values where it gives them ((mu1, mu3, mu4, mu5) = (0.90, 1.00 m, 16,
0.28); (mu6, mu7, mu8) tactical (0.8 m, 1.6 m, 0.45), reckless (0.6 m, 1.4 m, 0.75), erratum 14;
mu13 = 1 for reckless) and documented choices elsewhere (see each spec's ``note``).

Modules: :mod:`~jaxguide.params.model` (the pytrees, derived quantities, presets) and
:mod:`~jaxguide.params.specs` (the table and the checks generated from it).
"""

from jaxguide.params.io import SCHEMA_VERSION, load, save
from jaxguide.params.model import (
    PRESETS,
    RECKLESS,
    TACTICAL,
    Guidance,
    ParameterError,
    Params,
    Vehicle,
    clearance,
    in_tilt_polygon_margin,
    margin,
    preset,
    tilt_angle,
)
from jaxguide.params.specs import (
    CROSS,
    SPEC_BY_NAME,
    SPECS,
    Cross,
    Spec,
    check,
    check_batch,
    check_value,
    max_mu17,
    table,
    validate,
)

__all__ = [
    "CROSS",
    "Cross",
    "Guidance",
    "PRESETS",
    "ParameterError",
    "Params",
    "RECKLESS",
    "SCHEMA_VERSION",
    "SPECS",
    "SPEC_BY_NAME",
    "Spec",
    "TACTICAL",
    "Vehicle",
    "check",
    "check_batch",
    "check_value",
    "clearance",
    "in_tilt_polygon_margin",
    "load",
    "margin",
    "max_mu17",
    "preset",
    "save",
    "table",
    "tilt_angle",
    "validate",
]
