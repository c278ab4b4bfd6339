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
print(json.dumps({"path": None if path is None else str(path), "dir": jax.config.jax_compilation_cache_dir}))
"""


def _probe(env):
    env = {k: v for k, v in os.environ.items() if k not in ("TENSEGRAX_COMPILE_CACHE", "JAX_COMPILATION_CACHE_DIR",
                                                            "XDG_CACHE_HOME")} | env
    out = subprocess.run([sys.executable, "-c", _PROBE], env=env, capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_cache_folder_follows_the_environment(tmp_path):
    mine = tmp_path / "mine"
    assert _probe({"TENSEGRAX_COMPILE_CACHE": str(mine)}) == {"path": str(mine), "dir": str(mine)} and mine.is_dir()
    xdg = tmp_path / "xdg"
    assert _probe({"XDG_CACHE_HOME": str(xdg)})["dir"] == str(xdg / "tensegrax" / "jax")
    off = _probe({"TENSEGRAX_COMPILE_CACHE": "off"})
    assert off["path"] is None and not off["dir"]
    users = _probe({"JAX_COMPILATION_CACHE_DIR": str(tmp_path / "users")})  # the user's own setting wins
    assert users["path"] is None and users["dir"] == str(tmp_path / "users")


def test_an_unwritable_cache_folder_leaves_the_cache_off(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    got = _probe({"TENSEGRAX_COMPILE_CACHE": str(blocker / "jax")})
    assert got["path"] is None and not got["dir"]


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
