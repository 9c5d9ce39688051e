"""jaxguide: tactical coverage guidance for quadcopters, in JAX.

The public API is small; see the README for the map of modules.
"""

from jaxguide.params import (
    RECKLESS,
    TACTICAL,
    Guidance,
    ParameterError,
    Params,
    Vehicle,
    clearance,
    preset,
    validate,
)
from jaxguide.status import Status

__all__ = [
    "Guidance",
    "ParameterError",
    "Params",
    "RECKLESS",
    "Status",
    "TACTICAL",
    "Vehicle",
    "clearance",
    "preset",
    "validate",
]
__version__ = "0.1.0"
