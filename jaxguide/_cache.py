"""JAX's persistent compilation cache for the console script's subcommands that run JAX.

``jaxguide fly`` compiles the same chunk and MPC programs on every run (about half of its wall time);
with the cache the second and later runs load them from disk.  :func:`enable_compile_cache` turns it on
(call it before the first JAX computation: JAX checks the cache setting once, at the first compile).

The folder, first match wins:

1. the ``path`` argument;
2. ``JAXGUIDE_COMPILE_CACHE=/some/folder``; ``JAXGUIDE_COMPILE_CACHE=0`` (or ``off``, ``false``,
   ``no``) disables the cache;
3. a folder already set through JAX's own ``JAX_COMPILATION_CACHE_DIR`` (kept, not overridden);
4. ``$XDG_CACHE_HOME/jaxguide/jax``, else ``~/.cache/jaxguide/jax`` (``platformdirs``' user cache
   folder where that package is installed, which is the same folder on Linux).

A folder that cannot be created or written gives one warning line on stderr and no cache (never an
error).  The cache is trusted code (JAX's warning): the default folder is created private (mode 0700).
"""

from __future__ import annotations

import os
import pathlib
import sys
import tempfile

#: the environment variable: a folder, or one of _OFF to disable the cache
ENV = "JAXGUIDE_COMPILE_CACHE"
_OFF = ("0", "off", "false", "no")
#: compiles shorter than this are not written (JAX's default, 1 s, would leave out some of the
#: flight's smaller programs; a cache hit costs a few ms)
MIN_COMPILE_TIME_S = 0.5


def default_cache_dir() -> pathlib.Path:
    """``<user cache folder>/jaxguide/jax``: ``$XDG_CACHE_HOME`` or ``~/.cache`` (or platformdirs')."""
    try:
        import platformdirs
    except ImportError:
        xdg = os.environ.get("XDG_CACHE_HOME")
        base = pathlib.Path(xdg) if xdg and os.path.isabs(xdg) else pathlib.Path.home() / ".cache"
        return base / "jaxguide" / "jax"
    return pathlib.Path(platformdirs.user_cache_dir("jaxguide", appauthor=False)) / "jax"


def cache_dir_setting(path=None, environ=None) -> pathlib.Path | None:
    """The folder :func:`enable_compile_cache` would use (None: disabled), without touching JAX or disk."""
    if path is not None:
        return pathlib.Path(path).expanduser()
    env = (os.environ if environ is None else environ).get(ENV, "").strip()
    if env.lower() in _OFF:
        return None
    if env:
        return pathlib.Path(env).expanduser()
    import jax

    if jax.config.jax_compilation_cache_dir:
        return pathlib.Path(jax.config.jax_compilation_cache_dir)
    return default_cache_dir()


def enable_compile_cache(path=None) -> pathlib.Path | None:
    """Turn on JAX's persistent compilation cache; returns its folder, or None when it stays off.

    Args:
        path: the cache folder; None = ``$JAXGUIDE_COMPILE_CACHE``, else JAX's own setting, else the
            user cache folder (see the module docstring).

    Returns:
        The folder (created if needed), or None: disabled by ``JAXGUIDE_COMPILE_CACHE=0``, or the
        folder is not writable (one warning line on stderr; JAX then compiles as without a cache).
    """
    folder = cache_dir_setting(path)
    if folder is None:
        return None
    try:
        folder.mkdir(mode=0o700, parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=folder, prefix=".jaxguide_probe_"):
            pass
    except OSError as e:
        print(f"jaxguide: warning: compilation cache off: {str(folder)!r} is not a writable folder "
              f"({e.strerror or e})", file=sys.stderr)  # fmt: skip
        return None
    import jax

    jax.config.update("jax_compilation_cache_dir", str(folder))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", MIN_COMPILE_TIME_S)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    return folder
