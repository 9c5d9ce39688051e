"""The console script's persistent compilation cache (issue 15, item 8): ``jaxguide._cache``.

In-process tests check which folder is chosen (argument, ``JAXGUIDE_COMPILE_CACHE``, JAX's own
setting, the XDG default), that ``--no-compile-cache`` and ``JAXGUIDE_COMPILE_CACHE=0`` turn it off and
that an unwritable folder warns in one line and flies without a cache (``sims.fly.fly`` is a stub:
nothing flies here).  One subprocess test runs a jitted function in two fresh processes and checks that
the first writes the cache and the second reads it.
"""

import os
import pathlib
import subprocess
import sys

import jax
import pytest

from jaxguide import _cache, cli

_OPTIONS = (
    "jax_compilation_cache_dir",
    "jax_persistent_cache_min_compile_time_secs",
    "jax_persistent_cache_min_entry_size_bytes",
)
ROOT = pathlib.Path(__file__).resolve().parents[1]


@pytest.fixture
def jax_cache_config(monkeypatch):
    """Restore JAX's cache options (and its cache state) after the test; start with no cache folder."""
    from jax.experimental.compilation_cache import compilation_cache

    saved = {k: getattr(jax.config, k) for k in _OPTIONS}
    monkeypatch.delenv(_cache.ENV, raising=False)
    jax.config.update("jax_compilation_cache_dir", None)
    yield
    for k, v in saved.items():
        jax.config.update(k, v)
    compilation_cache.reset_cache()


class _Flew(Exception):
    pass


@pytest.fixture
def flown(monkeypatch):
    """Replace the flight by a stub that records the cache folder JAX has when the flight starts."""
    import sims.fly

    seen = []

    def stub(*a, **kw):
        seen.append(jax.config.jax_compilation_cache_dir)
        raise _Flew

    monkeypatch.setattr(sims.fly, "fly", stub)
    return seen


def test_folder_choice(jax_cache_config, monkeypatch, tmp_path):
    env = {}
    assert _cache.cache_dir_setting(tmp_path / "arg", env) == tmp_path / "arg"
    env[_cache.ENV] = str(tmp_path / "env")
    assert _cache.cache_dir_setting(None, env) == tmp_path / "env"
    assert _cache.cache_dir_setting(tmp_path / "arg", env) == tmp_path / "arg"  # the argument wins
    for off in ("0", "off", "FALSE", "no"):
        assert _cache.cache_dir_setting(None, {_cache.ENV: off}) is None
    # unset (or empty): JAX's own folder if set, else the XDG user cache folder
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert _cache.cache_dir_setting(None, {_cache.ENV: ""}) == tmp_path / "xdg" / "jaxguide" / "jax"
    jax.config.update("jax_compilation_cache_dir", str(tmp_path / "jaxown"))
    assert _cache.cache_dir_setting(None, {}) == tmp_path / "jaxown"


def test_enable_sets_jax_options(jax_cache_config, monkeypatch, tmp_path):
    monkeypatch.setenv(_cache.ENV, str(tmp_path / "c"))
    folder = _cache.enable_compile_cache()
    assert folder == tmp_path / "c" and folder.is_dir() and not list(folder.iterdir())  # the probe is gone
    assert jax.config.jax_compilation_cache_dir == str(folder)
    assert jax.config.jax_persistent_cache_min_compile_time_secs == _cache.MIN_COMPILE_TIME_S <= 0.5
    monkeypatch.setenv(_cache.ENV, "0")
    jax.config.update("jax_compilation_cache_dir", None)
    assert _cache.enable_compile_cache() is None
    assert jax.config.jax_compilation_cache_dir is None


def test_unwritable_folder_warns_once(jax_cache_config, tmp_path, capsys):
    blocker = tmp_path / "a_file"
    blocker.write_text("")  # a file where a parent folder should be: mkdir fails (also as root)
    assert _cache.enable_compile_cache(blocker / "cache") is None
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "warning" in err[0] and "compilation cache off" in err[0], err
    assert jax.config.jax_compilation_cache_dir is None


def test_fly_uses_env_folder(jax_cache_config, flown, monkeypatch, tmp_path):
    monkeypatch.setenv(_cache.ENV, str(tmp_path / "cache"))
    with pytest.raises(_Flew):
        cli.main(["fly", "--small", "--out", str(tmp_path / "out")])
    assert flown == [str(tmp_path / "cache")]


def test_fly_no_compile_cache_flag(jax_cache_config, flown, monkeypatch, tmp_path):
    monkeypatch.setenv(_cache.ENV, str(tmp_path / "cache"))
    with pytest.raises(_Flew):
        cli.main(["fly", "--small", "--no-compile-cache", "--out", str(tmp_path / "out")])
    assert flown == [None] and not (tmp_path / "cache").exists()


def test_fly_env_disables(jax_cache_config, flown, monkeypatch, tmp_path):
    monkeypatch.setenv(_cache.ENV, "0")
    with pytest.raises(_Flew):
        cli.main(["fly", "--small", "--out", str(tmp_path / "out")])
    assert flown == [None]


def test_fly_unwritable_cache_still_flies(jax_cache_config, flown, monkeypatch, tmp_path, capsys):
    (tmp_path / "a_file").write_text("")
    monkeypatch.setenv(_cache.ENV, str(tmp_path / "a_file" / "cache"))
    with pytest.raises(_Flew):  # the flight starts (the stub), without a cache
        cli.main(["fly", "--small", "--out", str(tmp_path / "out")])
    assert flown == [None]
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "compilation cache off" in err[0], err


def test_help_documents_the_cache(capsys):
    with pytest.raises(SystemExit):
        cli.build_parser().parse_args(["fly", "--help"])
    out = " ".join(capsys.readouterr().out.split())
    assert "--no-compile-cache" in out and "JAXGUIDE_COMPILE_CACHE=0" in out


_CHILD = """
import jax, jax.numpy as jnp
from jaxguide._cache import enable_compile_cache
folder = enable_compile_cache()
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0)  # this function compiles in ms
events = []
jax.monitoring.register_event_listener(lambda name, **kw: events.append(name))
f = jax.jit(lambda x: jnp.sin(x) * 2.0 + jnp.cos(x) ** 2)
f(jnp.arange(5.0)).block_until_ready()
print(folder, events.count("/jax/compilation_cache/cache_hits"))
"""


def test_second_process_reads_the_cache(tmp_path):
    cache = tmp_path / "cache"
    env = dict(os.environ, JAX_PLATFORMS="cpu", PYTHONPATH=str(ROOT), **{_cache.ENV: str(cache)})
    env.pop("JAX_COMPILATION_CACHE_DIR", None)

    def run():
        p = subprocess.run([sys.executable, "-c", _CHILD], env=env, capture_output=True, text=True, timeout=60)
        assert p.returncode == 0, p.stderr
        folder, hits = p.stdout.split()
        assert pathlib.Path(folder) == cache
        return int(hits), sorted(f.name for f in cache.rglob("*") if f.is_file())

    hits1, files1 = run()
    assert hits1 == 0 and files1, files1  # the first process compiled and wrote the cache
    hits2, files2 = run()
    assert hits2 >= 1, "the second process compiled again instead of reading the cache"
    assert files2 == files1
