"""The assembled tangent stiffness (tensegrax.sim.stiffness) against forward mode of the closed-form rest force."""
import functools

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from tensegrax import assets, robot
from tensegrax.sim.mjx_physics import contact_pairs
from tensegrax.sim.newton import Layout, integrate
from tensegrax.sim.options import MjxOptions
from tensegrax.sim.statics import ClosedFormStatics
from tensegrax.sim.stiffness import SLOTS, AssembledStiffness, strut_slots


def _parts(xml, dtype):
    m = mujoco.MjModel.from_xml_string(xml)
    pairs = contact_pairs(m)
    L = Layout(m, pairs)
    st = ClosedFormStatics(m, functools.partial(integrate, L), L.nk, contact_pairs=pairs, dtype=dtype)
    return m, L, st, AssembledStiffness(m, st, L.keep)


def _forward_mode(L, st, q, u):
    """The symmetrised jacfwd of the closed-form rest force over the reduced tangent."""
    J = jax.jacfwd(lambda x: st.residual(integrate(L, q, x), u))(jnp.zeros(L.nk, q.dtype))
    return 0.5 * (J + J.T)


@pytest.fixture(scope="module")
def states(settler, coordinated):
    """C MuJoCo's equilibria of the mid pose and four one-sided bends (struts touching), the same moved
    off equilibrium by ~1 cm / 0.01 rad (deeper contact, cylinders into their end stops), and their u."""
    lo, hi = robot.paper_bounds()
    u = np.concatenate([((lo + hi) / 2)[None], coordinated[::2]])
    eq, q = settler.settle(u, return_qpos=True)
    assert eq.converged.all() and np.all(eq.clearance[1:] < 0)  # touching (MuJoCo's soft contact)
    m = settler.model
    moved = q.copy()
    rng = np.random.default_rng(0)
    for i in range(len(q)):
        v = np.zeros(m.nv)
        v[settler.keep] = rng.normal(0, 0.01, settler.keep.size)
        mujoco.mj_integratePos(m, moved[i], v, 1.0)
    return np.concatenate([q, moved]), np.concatenate([u, u])


@pytest.mark.parametrize("contact", [True, pytest.param(False, marks=pytest.mark.slow)], ids=["contact", "contact-free"])
def test_assembled_stiffness_is_the_closed_forms_jacobian_in_float64(states, contact):
    """In float64 the element-by-element Hessian equals forward mode of the rest force to round-off, at
    equilibria with struts touching and far from them (contacts, end stops, large residuals)."""
    xml = assets.model_xml() if contact else assets.without_strut_contact(assets.model_xml())
    q, u = states
    with jax.enable_x64(True):
        m, L, st, K = _parts(xml, jnp.float64)
        qj, uj = jnp.asarray(q), jnp.asarray(u)
        Ka, Kf = (np.asarray(jax.jit(jax.vmap(f))(qj, uj)) for f in (K, functools.partial(_forward_mode, L, st)))
        pos, quat, _ = jax.vmap(st.frames)(qj)
        force = np.asarray(jax.vmap(lambda p, r: st.contact_force(st.gaps(p, r)))(pos, quat)) if contact else None
        r = np.asarray(jax.jit(jax.vmap(st.residual))(qj, uj))
    assert Ka.dtype == np.float64 and Ka.shape == (len(q), L.nk, L.nk)
    if contact:  # the contact terms are exercised: pairs pressed at the bends, harder off equilibrium
        assert np.all(force[1:5].max(axis=1) > 10.0) and np.all(force[6:].max(axis=1) > 0.0)
    assert np.abs(r[5:]).max() > 100.0  # the moved states are far from equilibrium
    scale = np.abs(Kf).max(axis=(1, 2))
    assert np.all(np.abs(Ka - Kf).max(axis=(1, 2)) < 1e-11 * scale)
    np.testing.assert_array_equal(Ka, Ka.transpose(0, 2, 1))


def test_strut_slots_cover_the_reduced_tangent_once():
    m, L, st, K = _parts(assets.model_xml(), jnp.float32)
    slots = strut_slots(m, st, L.keep)
    assert slots.shape == (len(st.ball), SLOTS)
    np.testing.assert_array_equal(np.sort(slots[slots >= 0]), np.arange(L.nk))
    # the bottom struts ride on one slider (1 slide + 2 bends), the others on 3 slides (+ 2 bends)
    assert sorted(np.sum(slots >= 0, axis=1).tolist()) == [3] * 4 + [5] * 16
    with pytest.raises(ValueError, match="reduced tangent"):
        strut_slots(m, st, L.keep[:-1])


@pytest.mark.slow  # ~20 s on 2 cores
def test_float32_assembled_stiffness_is_as_close_to_float64_as_forward_mode(states):
    """The settle's default Jacobian (float32, full matmul precision) is as far from the float64 one as forward
    mode in float32 is: measured 0.8e-6-1.7e-5 of the largest entry for both at the bends and off equilibrium.
    At the mid pose three tendons sit within 2e-12 m of the edge of their spring's dead band, where the
    stiffness jumps by the spring's k, and float32 puts them on the other side: both are 4.7e-3 off there."""
    assert MjxOptions().stiffness == "assembled"
    q, u = states
    with jax.enable_x64(True):
        _, _, _, K64 = _parts(assets.model_xml(), jnp.float64)
        ref = np.asarray(jax.jit(jax.vmap(K64))(jnp.asarray(q), jnp.asarray(u)))
    m, L, st, K32 = _parts(assets.model_xml(), jnp.float32)
    with jax.default_matmul_precision("highest"):
        qj, uj = jnp.asarray(q, jnp.float32), jnp.asarray(u, jnp.float32)
        Ka = np.asarray(jax.jit(jax.vmap(K32))(qj, uj), float)
        Kf = np.asarray(jax.jit(jax.vmap(functools.partial(_forward_mode, L, st)))(qj, uj), float)
    scale = np.abs(ref).max(axis=(1, 2))
    err_a, err_f = (np.abs(K - ref).max(axis=(1, 2)) / scale for K in (Ka, Kf))
    assert err_a[1:].max() < 1e-4 and err_a[0] < 1e-2
    assert np.all(err_a < 1.5 * err_f + 1e-5)
