"""Shared test setup: float64 everywhere, seeded generators."""

import importlib.util
import os
import pathlib
import sys

os.environ.setdefault("JAX_ENABLE_X64", "1")
os.environ.setdefault("XLA_FLAGS", "--xla_force_host_platform_device_count=1")

import jax  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

jax.config.update("jax_enable_x64", True)


def _register_helper(name):
    """Make tests/<name>.py importable as ``name``: pytest's importlib mode puts no test folder on
    sys.path, and putting tests/ there would shadow the packages ``sims`` and ``jaxguide`` by the
    test folders of the same names."""
    if name not in sys.modules:
        spec = importlib.util.spec_from_file_location(name, pathlib.Path(__file__).parent / f"{name}.py")
        mod = importlib.util.module_from_spec(spec)
        sys.modules[name] = mod
        spec.loader.exec_module(mod)


for _name in ("planning_maps", "qp_instances"):  # shared instance generators of the tests
    _register_helper(_name)


@pytest.fixture
def rng():
    return np.random.default_rng(0)


@pytest.fixture
def key():
    return jax.random.PRNGKey(0)


# Hypothesis profiles, selected by HYPOTHESIS_PROFILE (default: "ci" when CI is set, else hypothesis' own):
#   ci        derandomized (reproducible examples)
#   thorough  the slow exploration: at least HYPOTHESIS_MAX_EXAMPLES (default 2000) examples per test,
#             random (not derandomized), no deadline.  A test's own @settings(max_examples=n) is raised
#             to that count too (see pytest_collection_modifyitems), so every property test explores more.
#   HYPOTHESIS_PROFILE=thorough pytest tests/jaxguide/test_corridors.py
THOROUGH_EXAMPLES = int(os.environ.get("HYPOTHESIS_MAX_EXAMPLES", "2000"))
try:
    from hypothesis import HealthCheck, settings

    settings.register_profile("ci", derandomize=True, deadline=None, suppress_health_check=[HealthCheck.too_slow])
    settings.register_profile(
        "thorough",
        max_examples=THOROUGH_EXAMPLES,
        derandomize=False,
        deadline=None,
        suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much, HealthCheck.data_too_large],
    )
    _PROFILE = os.environ.get("HYPOTHESIS_PROFILE") or ("ci" if os.environ.get("CI") else None)
    if _PROFILE:
        settings.load_profile(_PROFILE)
except ImportError:  # pragma: no cover
    settings = None
    _PROFILE = None


def pytest_collection_modifyitems(config, items):
    """Under the thorough profile, raise every hypothesis test's explicit max_examples (and undo derandomize)."""
    if settings is None or _PROFILE != "thorough":
        return
    for item in items:
        fn = getattr(item, "obj", None)
        own = getattr(fn, "_hypothesis_internal_use_settings", None)  # the settings @settings attached
        if own is None:
            continue
        fn._hypothesis_internal_use_settings = settings(
            own,
            max_examples=max(own.max_examples, THOROUGH_EXAMPLES),
            derandomize=False,
            deadline=None,
            suppress_health_check=list(own.suppress_health_check)
            + [HealthCheck.too_slow, HealthCheck.filter_too_much, HealthCheck.data_too_large],
        )
