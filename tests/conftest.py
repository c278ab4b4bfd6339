"""Shared, expensive fixtures: one settler and one batch of random equilibria per session."""
import numpy as np
import pytest

from tensegrax import geometry as geo
from tensegrax import robot
from tensegrax.sim.mujoco_c import MujocoSettler


@pytest.fixture(scope="session")
def params():
    return geo.TowerParams()


@pytest.fixture(scope="session")
def topo():
    return geo.build_topology()


@pytest.fixture(scope="session")
def formfound(params, topo):
    return geo.form_find(params, topo)


@pytest.fixture(scope="session")
def settler():
    return MujocoSettler(nthread=2)


@pytest.fixture(scope="session")
def random_batch(settler):
    """1,000 uniform paper-range inputs and their equilibria."""
    u = robot.sample_uniform(np.random.default_rng(2024), 1000)
    return u, settler.settle(u)
