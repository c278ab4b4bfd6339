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

import functools
import os
import pathlib
import threading
import time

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


# ------------------------------------------------------------------------------ where compile time goes
#: JAX's duration events and the names :class:`CompileClock` gives them: tracing to a jaxpr, lowering it to
#: MLIR, and XLA's compile (or the read back from the persistent cache, which the same event times)
_EVENTS = {"/jax/core/compile/jaxpr_trace_duration": "trace",
           "/jax/core/compile/jaxpr_to_mlir_module_duration": "lower",
           "/jax/core/compile/backend_compile_duration": "compile"}
_totals: dict = {}
_lock = threading.Lock()


def _listen(event: str, seconds: float, **_) -> None:
    name = _EVENTS.get(event)
    if name is not None:
        key = (threading.current_thread() is threading.main_thread(), name)
        with _lock:
            _totals[key] = _totals.get(key, 0.0) + seconds


@functools.cache
def _register() -> None:
    import jax.monitoring

    jax.monitoring.register_event_duration_secs_listener(_listen)


class CompileClock:
    """Seconds the main thread spent tracing, lowering and compiling (XLA, or reading a program back from the
    persistent cache) between laps: what a phase waited on besides its work. Compiles in other threads
    (:class:`~tensegrax.background.Background`) do not count: they overlap the work. One listener a process,
    registered on the first clock; eager operations count too (each compiles on its first shape)."""

    def __init__(self):
        _register()
        self._last = self._now()

    @staticmethod
    def _now() -> dict:
        with _lock:
            return {name: _totals.get((True, name), 0.0) for name in _EVENTS.values()}

    def lap(self) -> dict:
        """{"trace", "lower", "compile": seconds} since the last lap (or the clock's start), rounded to 0.01 s."""
        now = self._now()
        out = {k: round(now[k] - self._last[k], 2) for k in now}
        self._last = now
        return out


class Laps:
    """Named stages one after another: ``laps(name)`` ends the stage ``name`` (begun at the last call, or at
    construction); ``seconds`` and ``compile_s`` ({name: :meth:`CompileClock.lap`}) say where the time went."""

    def __init__(self):
        self.seconds, self.compile_s, self._clock, self._t = {}, {}, CompileClock(), time.perf_counter()

    def __call__(self, name: str) -> None:
        now = time.perf_counter()
        self.seconds[name], self.compile_s[name], self._t = round(now - self._t, 2), self._clock.lap(), now
