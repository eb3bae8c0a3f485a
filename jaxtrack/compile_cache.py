"""JAX's persistent compilation cache for the command-line programs, so a program that was
compiled once (by any earlier run on this machine) is read from disk instead of compiled again
(docs/PERFORMANCE.md, "Compilation").

One setting, the environment variable ``JAXTRACK_COMPILE_CACHE``:

* unset or empty: the cache lives in ``$XDG_CACHE_HOME/jaxtrack/xla`` (``$HOME/.cache/jaxtrack/xla``
  when ``XDG_CACHE_HOME`` is unset);
* a path: the cache lives there;
* ``off`` (or ``0``, ``false``, ``no``): no persistent cache.

A cache directory the user set for JAX itself (``JAX_COMPILATION_CACHE_DIR`` or
``jax.config.update("jax_compilation_cache_dir", ...)``) wins over all of these.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Mapping
from pathlib import Path

#: The environment variable that moves or turns off the cache.
ENV = "JAXTRACK_COMPILE_CACHE"
#: Values of :data:`ENV` that turn the cache off.
OFF = frozenset({"off", "0", "false", "no"})
#: Programs that compile faster than this are not written (JAX's own threshold is 1 s).
MIN_COMPILE_SECONDS = 0.5


def cache_directory(environ: Mapping[str, str] | None = None) -> Path | None:
    """The directory :func:`enable` would use, or None when :data:`ENV` turns it off."""
    environ = os.environ if environ is None else environ
    value = environ.get(ENV, "").strip()
    if value.lower() in OFF:
        return None
    if value:
        return Path(value).expanduser()
    base = environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "jaxtrack" / "xla"


def enable(environ: Mapping[str, str] | None = None) -> Path | None:
    """Point JAX's persistent compilation cache at :func:`cache_directory` and return the
    directory in use (None when off). A directory that cannot be created turns the cache off
    for this process with one line on stderr; the program runs as before, compiling."""
    import jax

    already = jax.config.jax_compilation_cache_dir
    if already:
        return Path(already)
    directory = cache_directory(environ)
    if directory is None:
        return None
    try:
        directory.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        reason = error.strerror or str(error)
        print(
            f"note: no compilation cache ({directory}: {reason}); set {ENV} to a writable "
            f"directory, or to off.",
            file=sys.stderr,
        )
        return None
    jax.config.update("jax_compilation_cache_dir", str(directory))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", MIN_COMPILE_SECONDS)
    return directory
