"""Shared, expensive fixtures: one settler and one batch of random equilibria per session."""
import atexit
import os
import shutil
import tempfile

import numpy as np
import pytest

from tensegrax import formfind
from tensegrax import geometry as geo
from tensegrax import robot
from tensegrax.sim.mujoco_c import MujocoSettler

# The command line's compilation cache (tensegrax/jaxcache.py), in-process and in the CLI subprocesses, goes to
# a folder of this session's, not the user's ~/.cache.
if "TENSEGRAX_COMPILE_CACHE" not in os.environ:
    os.environ["TENSEGRAX_COMPILE_CACHE"] = _CACHE = tempfile.mkdtemp(prefix="tensegrax-jax-")
    atexit.register(shutil.rmtree, _CACHE, ignore_errors=True)


@pytest.fixture(scope="session")
def params():
    return geo.TowerParams()


@pytest.fixture(scope="session")
def topo():
    return geo.build_topology()


@pytest.fixture(scope="session")
def formfound(params, topo):
    return formfind.form_find(params, topo)


@pytest.fixture(scope="session")
def coordinated(formfound, topo):
    """[8, 40] MPa: one side of the tower at max pressure and the opposite side at min, for 8 azimuths
    (the one-sided bends that reach the periphery, where active learning acquires its points)."""
    mid = 0.5 * (formfound.nodes[topo.cylinders[:, 0]] + formfound.nodes[topo.cylinders[:, 1]])
    az = np.arctan2(mid[:, 1], mid[:, 0])
    lo, hi = robot.paper_bounds()
    return np.array([np.where(np.cos(az - phi) > 0, hi, lo) for phi in np.radians(np.arange(0, 360, 45))])


@pytest.fixture(scope="session")
def settler():
    return MujocoSettler(nthread=2)


@pytest.fixture(scope="session")
def free_settler():
    """The contact-free model's settler (``--no-strut-contact``), for comparisons."""
    from tensegrax import assets

    return MujocoSettler(xml=assets.without_strut_contact(assets.model_xml()), nthread=2)


@pytest.fixture(scope="session")
def random_batch(settler):
    """1,000 uniform paper-range inputs and their equilibria."""
    u = robot.sample_uniform(np.random.default_rng(2024), 1000)
    return u, settler.settle(u)


@pytest.fixture
def compiles():
    """The programs XLA compiles while the test runs: their names, in order (jax.monitoring's backend-compile
    events, from every thread)."""
    import jax

    seen = []

    def on(event, seconds, **kw):
        if event == "/jax/core/compile/backend_compile_duration":
            seen.append(kw.get("fun_name"))

    jax.monitoring.register_event_duration_secs_listener(on)
    yield seen
    jax.monitoring.unregister_event_duration_listener(on)


@pytest.fixture(autouse=True)
def _no_program_store_between_tests():
    """A test that runs the command line in this process turns on the traced-program store
    (``jaxcache.enable``); the next test starts without it, as a library caller does."""
    yield
    from tensegrax import jaxcache

    jaxcache.keep_programs(None)
