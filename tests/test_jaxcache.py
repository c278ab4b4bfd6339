"""The command line's persistent compilation cache: where it goes, when it is off, and that a rerun reads it."""
import json
import os
import subprocess
import sys

from tensegrax import jaxcache

_PROBE = """
import json, sys, jax
from tensegrax import jaxcache
path = jaxcache.enable()
programs = jaxcache.programs_dir()
print(json.dumps({"path": None if path is None else str(path), "dir": jax.config.jax_compilation_cache_dir,
                  "programs": None if programs is None else str(programs)}))
"""


def _probe(env):
    env = {k: v for k, v in os.environ.items() if k not in ("TENSEGRAX_COMPILE_CACHE", "JAX_COMPILATION_CACHE_DIR",
                                                            "XDG_CACHE_HOME")} | env
    out = subprocess.run([sys.executable, "-c", _PROBE], env=env, capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_cache_folder_follows_the_environment(tmp_path):
    mine = tmp_path / "mine"
    assert _probe({"TENSEGRAX_COMPILE_CACHE": str(mine)}) == {
        "path": str(mine), "dir": str(mine), "programs": str(mine / jaxcache.PROGRAMS)} and mine.is_dir()
    xdg = tmp_path / "xdg"
    assert _probe({"XDG_CACHE_HOME": str(xdg)})["dir"] == str(xdg / "tensegrax" / "jax")
    off = _probe({"TENSEGRAX_COMPILE_CACHE": "off"})
    assert off["path"] is None and not off["dir"] and off["programs"] is None
    users = _probe({"JAX_COMPILATION_CACHE_DIR": str(tmp_path / "users")})  # the user's own setting wins
    assert users["path"] is None and users["dir"] == str(tmp_path / "users")
    assert users["programs"] == str(tmp_path / "users" / jaxcache.PROGRAMS)  # programs kept beside it


def test_an_unwritable_cache_folder_leaves_the_cache_off(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    got = _probe({"TENSEGRAX_COMPILE_CACHE": str(blocker / "jax")})
    assert got["path"] is None and not got["dir"] and got["programs"] is None


def test_a_rerun_reads_the_compiled_program_back(tmp_path):
    """A program above the size threshold is written on the first run and read back on the second."""
    prog = """
import logging, jax, jax.numpy as jnp
from tensegrax import jaxcache
jaxcache.enable()
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
logging.basicConfig(level=logging.DEBUG, format="%(message)s")
f = jax.jit(lambda x: jnp.cumsum(jnp.sin(x) @ x.T, axis=0))
print(float(f(jnp.ones((16, 16))).sum()))
"""
    env = {k: v for k, v in os.environ.items() if k != "JAX_COMPILATION_CACHE_DIR"} | {
        "TENSEGRAX_COMPILE_CACHE": str(tmp_path / "c")}
    runs = [subprocess.run([sys.executable, "-c", prog], env=env, capture_output=True, text=True, check=True)
            for _ in range(2)]
    assert any((tmp_path / "c").iterdir())
    assert runs[0].stdout == runs[1].stdout
    assert "Persistent compilation cache hit" not in runs[0].stderr
    assert "Persistent compilation cache hit" in runs[1].stderr


def test_defaults_are_sane():
    assert jaxcache.MIN_COMPILE_S >= 0.5


def test_compile_clock_counts_the_main_threads_compiles_only():
    """CompileClock's laps: a first call of a new program traces, lowers and compiles; its second call and a
    compile in another thread add nothing."""
    import threading

    import jax
    import jax.numpy as jnp

    clock = jaxcache.CompileClock()
    f = jax.jit(lambda x: jnp.tanh(x) @ x.T + 7.0)
    f(jnp.ones((5, 5)))
    first = clock.lap()
    assert set(first) == {"trace", "lower", "compile"} and first["compile"] > 0
    f(jnp.ones((5, 5)))
    t = threading.Thread(target=lambda: jax.jit(lambda x: jnp.cos(x) * 3.0)(jnp.ones(9)).block_until_ready())
    t.start()
    t.join()
    assert clock.lap() == {"trace": 0.0, "lower": 0.0, "compile": 0.0}


# ------------------------------------------------------------------------------ traced programs kept on disk
import contextlib  # noqa: E402

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
from jax import export  # noqa: E402


@contextlib.contextmanager
def _cache_at(path):
    jaxcache.keep_programs(None if path is None else path / jaxcache.PROGRAMS)
    try:
        yield
    finally:
        jaxcache.keep_programs(None)


def _fn():
    return jax.jit(lambda x, y: {"s": jnp.sin(x) @ y, "parts": (x.sum(), jnp.cos(y))})


SPECS = (jax.ShapeDtypeStruct((3, 4), jnp.float32), jax.ShapeDtypeStruct((4, 2), jnp.float32))


def _args():
    rng = np.random.default_rng(0)
    return jnp.asarray(rng.normal(size=(3, 4)), jnp.float32), jnp.asarray(rng.normal(size=(4, 2)), jnp.float32)


def _close(a, b):
    jax.tree_util.tree_map(lambda p, q: np.testing.assert_allclose(np.asarray(p), np.asarray(q), rtol=1e-6), a, b)


def test_a_stored_program_is_written_once_and_read_back_without_tracing(tmp_path, monkeypatch):
    """The first Stored call exports (traces and lowers) and writes the program; a second Stored of the same key,
    as in a new process, reads it and gives the same pytree without tracing (export would raise); another key
    is another file."""
    x, y = _args()
    want = _fn()(x, y)
    with _cache_at(tmp_path):
        first = jaxcache.Stored(_fn(), SPECS, "toy", {"k": 1})
        _close(first(x, y), want)
        files = list((tmp_path / jaxcache.PROGRAMS).iterdir())
        assert [f.name for f in files] == [first.path().name] and first.path().name.startswith("toy-")
        monkeypatch.setattr(export, "export", lambda *a, **k: pytest.fail("traced again"))
        again = jaxcache.Stored(_fn(), SPECS, "toy", {"k": 1})
        _close(again(x, y), want)
        again.lower(*SPECS).compile()
        assert jaxcache.Stored(_fn(), SPECS, "toy", {"k": 2}).path() != first.path()
        path = first.path()
        monkeypatch.setattr(jaxcache, "source_digest", lambda: "another source")
        assert jaxcache.Stored(_fn(), SPECS, "toy", {"k": 1}).path() != path  # the package changed


def test_without_a_cache_folder_nothing_is_kept(tmp_path):
    x, y = _args()
    with _cache_at(None):
        s = jaxcache.Stored(_fn(), SPECS, "toy", {})
        assert s.path() is None
        _close(s(x, y), _fn()(x, y))
        s.lower(*SPECS).compile()


def test_a_damaged_file_is_made_again_and_a_failed_export_runs_the_function(tmp_path, monkeypatch):
    x, y = _args()
    want = _fn()(x, y)
    with _cache_at(tmp_path):
        s = jaxcache.Stored(_fn(), SPECS, "toy", {})
        s.path().parent.mkdir(parents=True)
        s.path().write_bytes(b"not a pickle")
        _close(s(x, y), want)
        assert s.path().stat().st_size > 100  # exported and written again
        other = jaxcache.Stored(_fn(), SPECS, "toy", {"k": "fails"})
        monkeypatch.setattr(export, "export", lambda *a, **k: (_ for _ in ()).throw(RuntimeError("no export")))
        with pytest.warns(RuntimeWarning, match="toy: traced program not kept .RuntimeError: no export."):
            _close(other(x, y), want)
        assert not other.path().exists()
        assert other.path().with_suffix(".failed").read_text() == "RuntimeError: no export\n"
        monkeypatch.undo()  # export works again, but a failure here is not retried: the function runs
        import warnings
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            _close(jaxcache.Stored(_fn(), SPECS, "toy", {"k": "fails"})(x, y), want)
        assert not other.path().exists()


def test_the_source_digest_covers_every_module():
    import pathlib

    import tensegrax

    d = jaxcache.source_digest()
    assert len(d) == 64 and d == jaxcache.source_digest()
    assert len(list(pathlib.Path(tensegrax.__file__).parent.rglob("*.py"))) > 30


def test_a_stored_program_compiled_ahead_is_not_compiled_again_by_its_call(tmp_path):
    x, y = _args()
    with _cache_at(tmp_path):
        s = jaxcache.Stored(_fn(), SPECS, "toy", {"ahead": True})
        s.lower(*SPECS).compile()
        clock = jaxcache.CompileClock()
        s(x, y)
        assert clock.lap()["compile"] == 0.0
