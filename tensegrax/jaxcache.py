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

XLA's cache starts after tracing and lowering, which a new process runs again (the MJX settle of 8,192 inputs
traces in ~4 s on the 2-core dev box, ~9 s on the H100 machine's host). :class:`Stored` keeps such a program's
traced and lowered form beside XLA's entries (``jax.export``), keyed by everything the trace reads, so a rerun
reads it back in a fraction of a second and goes straight to XLA's cache (~2 MB a program, a new file whenever the
package's source changes; deleting them is as safe).
"""
from __future__ import annotations

import functools
import hashlib
import json
import os
import pathlib
import pickle
import sys
import threading
import time
import warnings

MIN_COMPILE_S = 1.0


def cache_dir_setting() -> str:
    """``$TENSEGRAX_COMPILE_CACHE`` as set ("off" in any case reads "off"; "" when unset)."""
    v = os.environ.get("TENSEGRAX_COMPILE_CACHE", "").strip()
    return "off" if v.lower() == "off" else v


def cache_dir() -> pathlib.Path | None:
    """The folder the command line caches compiled programs in, or None (turned off or set by the user)."""
    if os.environ.get("JAX_COMPILATION_CACHE_DIR"):
        return None
    v = cache_dir_setting()
    if v == "off":
        return None
    if v:
        return pathlib.Path(v).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return pathlib.Path(base) / "tensegrax" / "jax"


def enable() -> pathlib.Path | None:
    """Point JAX's persistent cache at :func:`cache_dir`, and keep traced programs beside it
    (:func:`keep_programs`; in the user's own ``JAX_COMPILATION_CACHE_DIR`` where that is set); a folder that
    can't be made or written leaves the cache off (compiling as before is never an error). Returns the folder
    in use, or None."""
    path = cache_dir()
    if path is None:
        users = os.environ.get("JAX_COMPILATION_CACHE_DIR")
        keep_programs(pathlib.Path(users) / PROGRAMS if users and cache_dir_setting() != "off" else None)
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
    keep_programs(path / PROGRAMS)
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


# ------------------------------------------------------------------------------ traced programs kept on disk
#: the folder inside XLA's cache folder that :class:`Stored` keeps its programs in
PROGRAMS = "tensegrax-programs"
_programs: list = [None]


def keep_programs(path) -> None:
    """Keep :class:`Stored` programs in ``path`` from now on in this process (None: keep none, the default of a
    library call; the command line keeps them beside XLA's cache, :func:`enable`)."""
    _programs[0] = None if path is None else pathlib.Path(path)


def programs_dir() -> pathlib.Path | None:
    """Where :class:`Stored` keeps programs (:func:`keep_programs`), or None (nothing kept)."""
    return _programs[0]


@functools.cache
def source_digest() -> str:
    """SHA-256 of every module of the package (paths and bytes): a stored program is stale once any changes."""
    h = hashlib.sha256()
    root = pathlib.Path(__file__).parent
    for f in sorted(root.rglob("*.py")):
        h.update(str(f.relative_to(root)).encode() + b"\0" + f.read_bytes() + b"\0")
    return h.hexdigest()


def _versions() -> dict:
    import jax
    import jaxlib
    import numpy

    mods = {"jax": jax, "jaxlib": jaxlib, "numpy": numpy}
    out = {k: getattr(m, "__version__", "?") for k, m in mods.items()}
    mujoco = sys.modules.get("mujoco")
    out["mujoco"] = getattr(mujoco, "__version__", None)
    out["python"] = sys.version.split()[0]
    out["x64"] = bool(jax.config.jax_enable_x64)
    return out


class Stored:
    """A jitted function's program for fixed argument shapes, traced and lowered once per machine.

    ``Stored(fn, specs, name, key)``: ``fn`` a ``jax.jit`` function of positional arrays, ``specs`` their
    ``jax.ShapeDtypeStruct`` (shardings included), ``key`` a JSON-able dict of everything else the trace reads
    (model, options). The file's name digests that key with the package's source, the jax / jaxlib / numpy /
    mujoco versions and the devices, so a stale file is never read. The first use exports the program
    (``jax.export``: trace and lower, as a call would) and writes it; later processes read it back. Either way
    the calls run the exported program, whose XLA compile the persistent cache then keeps. Where no programs are
    kept (:func:`keep_programs`), or export, the write or the read fails (a warning says why), it runs ``fn``.
    ``stored.lower(*specs)`` gives the program's ``Lowered`` (to compile ahead) as ``fn.lower`` does.
    """

    def __init__(self, fn, specs, name: str, key: dict):
        self.fn, self.specs, self.name = fn, tuple(specs), name
        self._key = key
        self._call = None  # (jitted exported call, output tree), made on first use
        self._lock = threading.Lock()

    def path(self) -> pathlib.Path | None:
        import jax

        folder = programs_dir()
        if folder is None:
            return None
        ident = {"name": self.name, "key": self._key, "source": source_digest(), "versions": _versions(),
                 "devices": [(d.platform, d.device_kind) for d in jax.devices()],
                 "args": [(tuple(s.shape), str(s.dtype), str(getattr(s, "sharding", None))) for s in self.specs]}
        digest = hashlib.sha256(json.dumps(ident, sort_keys=True, default=str).encode()).hexdigest()[:32]
        return folder / f"{self.name}-{digest}.pkl"

    def _program(self):
        with self._lock:
            if self._call is None:
                self._call = self._load()
            return self._call

    def _load(self):
        import jax
        from jax import export

        path = self.path()
        if path is None or path.with_suffix(".failed").exists():  # an export failed here before: not again
            return False
        blob = None
        if path.exists():
            try:
                blob = pickle.loads(path.read_bytes())
            except Exception:  # damaged (a crash mid-write leaves only a .tmp file, but disks fail): made again
                path.unlink(missing_ok=True)
        try:
            if blob is None:
                blob = self._export()
                path.parent.mkdir(parents=True, exist_ok=True)
                tmp = path.with_suffix(f".tmp{os.getpid()}")
                tmp.write_bytes(pickle.dumps(blob))
                os.replace(tmp, path)
            return jax.jit(export.deserialize(bytearray(blob["exported"])).call), blob["tree"]
        except Exception as e:  # a program kept on disk saves time; never an error
            why = f"{type(e).__name__}: {str(e)[:200]}"
            try:
                path.parent.mkdir(parents=True, exist_ok=True)
                path.with_suffix(".failed").write_text(why + "\n")
            except OSError:
                pass
            warnings.warn(f"{self.name}: traced program not kept ({why}); tracing it in each process",
                          RuntimeWarning, stacklevel=4)
            return False

    def _export(self) -> dict:
        """The program exported (traced and lowered) and serialised, with its output's tree structure. Custom
        calls (LAPACK, cuSOLVER) are let through: the file is only read by the same versions on the same kind
        of device, so export's cross-version stability check does not apply."""
        import jax
        from jax import export

        tree = []

        def flat(*args):
            leaves, t = jax.tree_util.tree_flatten(self.fn(*args))
            tree.append(t)
            return tuple(leaves)

        exp = export.export(jax.jit(flat), disabled_checks=[export.DisabledSafetyCheck.custom_call("ALL")])(
            *self.specs)
        return {"exported": bytes(exp.serialize()), "tree": tree[0]}

    def __call__(self, *args):
        prog = self._program()
        if not prog:
            return self.fn(*args)
        import jax

        call, tree = prog
        return jax.tree_util.tree_unflatten(tree, list(call(*args)))

    def lower(self, *specs):
        prog = self._program()
        return self.fn.lower(*specs) if not prog else prog[0].lower(*specs)
