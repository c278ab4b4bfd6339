"""XLA's persistent compilation cache for the command line: a rerun on the same machine reads its compiled
programs back from disk instead of compiling them again.

A paper reproduction on one H100 spends ~110 s of its ~510 s compiling (the settle, the round, each training,
the evaluation; BENCHMARKS.md); the next run of the same shapes (another seed, a resumed run, the next
``tensegrax ik`` on a model) finds them in the cache. JAX keys each entry by the program, the device and the
jax / jaxlib versions, so a stale entry is never used.

Where: ``$TENSEGRAX_COMPILE_CACHE`` if set (``off`` turns the cache off), else
``$XDG_CACHE_HOME/tensegrax/jax`` (``~/.cache/tensegrax/jax``). A ``JAX_COMPILATION_CACHE_DIR`` of the user's
own is left alone. Programs that compile in under a second are not stored. The folder is not pruned (JAX's
size bound needs the ``filelock`` package); a paper reproduction adds a few hundred MB at most, and deleting
the folder is always safe.
"""
from __future__ import annotations

import os
import pathlib

MIN_COMPILE_S = 1.0


def cache_dir() -> pathlib.Path | None:
    """The folder the command line caches compiled programs in, or None (turned off or set by the user)."""
    if os.environ.get("JAX_COMPILATION_CACHE_DIR"):
        return None
    v = os.environ.get("TENSEGRAX_COMPILE_CACHE", "").strip()
    if v.lower() == "off":
        return None
    if v:
        return pathlib.Path(v).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return pathlib.Path(base) / "tensegrax" / "jax"


def enable() -> pathlib.Path | None:
    """Point JAX's persistent cache at :func:`cache_dir`; a folder that can't be made or written leaves the
    cache off (compiling as before is never an error). Returns the folder in use, or None."""
    path = cache_dir()
    if path is None:
        return None
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError:
        return None
    if not os.access(path, os.W_OK | os.X_OK):
        return None
    import jax

    jax.config.update("jax_compilation_cache_dir", str(path))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", MIN_COMPILE_S)
    return path
