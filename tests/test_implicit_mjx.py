"""The differentiable equilibrium with the MJX settle traced in (compiles the settle: slow on CPU)."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tensegrax import assets, robot
from tensegrax.sim.implicit import ImplicitEquilibrium
from tensegrax.sim.mjx import MjxSettler
from tensegrax.sim.mujoco_c import MujocoSettler

LO, HI = robot.paper_bounds()


@pytest.mark.slow
def test_mjx_traced_settle_has_the_c_settles_derivatives():
    """The derivative through the traced MJX settle is the C settle's (tol 1e-10) within 5e-4, the MJX settle
    at tol 2e-3 (near float32's floor of ~1e-3 N without contact): the derivative is taken where the settle
    stopped, so it carries that point's error, which this test keeps small. At the default tol 1e-2 the
    settle stops up to ~7e-3 N short and these four inputs differ by up to 2.2e-3 (measured on CPU)."""
    u = np.vstack([robot.sample_uniform(np.random.default_rng(4), 3), np.where(np.arange(40) % 2 == 0, HI, LO)])
    # the contact-free model (the C derivative's contact cases are in test_implicit.py)
    free = assets.without_strut_contact(assets.model_xml())
    ie = ImplicitEquilibrium(MjxSettler(xml=free, tol=2e-3))
    tip = lambda v: ie.tip(ie.settle(v)[0])  # noqa: E731
    J = np.asarray(jax.jit(jax.jacrev(tip))(jnp.asarray(u, jnp.float32)))[np.arange(4), :, np.arange(4)]
    c = MujocoSettler(xml=free, nthread=2, tol=1e-10)
    _, q = c.settle(u, return_qpos=True)
    Jc = ImplicitEquilibrium(c).tip_jacobian(q, u)
    rel = np.linalg.norm(J - Jc, axis=(1, 2)) / np.linalg.norm(Jc, axis=(1, 2))
    assert np.all(rel <= 5e-4), rel  # float32 equilibrium, float64 stiffness solve (measured <= 1.6e-4)
