"""Derivatives of the equilibrium (implicit function theorem) against finite differences of the C settle."""
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from tensegrax import assets, robot
from tensegrax.sim.implicit import ImplicitEquilibrium
from tensegrax.sim.mujoco_c import MujocoSettler

LO, HI = robot.paper_bounds()
BEND = np.where(np.arange(40) % 2 == 0, HI, LO)  # one side of every layer high, the other low
# half of every layer at full pressure, half vented: cylinders on their end stops, struts touching
STOPS = np.where(np.arange(40) % 8 < 4, 0.6, 0.0)


def _settler(contact: bool = False, **kw):
    xml = assets.model_xml()
    return MujocoSettler(xml=xml if contact else assets.without_strut_contact(xml), nthread=2, tol=1e-10,
                         max_iter=200, **kw)


def _fd_tip_jacobian(s, u, q, h=1e-4):
    """Central differences [B, 3, 40] of the C settle's tip, warm-started at q, one-sided on a valve bound."""
    J = np.zeros((len(u), 3, 40))
    for b in range(len(u)):
        for c in range(40):
            up, um = u[b].copy(), u[b].copy()
            up[c], um[c] = min(u[b, c] + h, 0.6), max(u[b, c] - h, 0.0)
            tp = s.settle(up, qpos0=q[b]).tip[0]
            tm = s.settle(um, qpos0=q[b]).tip[0]
            J[b, :, c] = (tp - tm) / (up[c] - um[c])
    return J


def _active(s, q):
    """(cylinders on an end stop, strut contacts) at each equilibrium qpos."""
    m, d = s.model, mujoco.MjData(s.model)
    out = []
    for qi in q:
        d.qpos[:] = qi
        mujoco.mj_fwdPosition(m, d)
        lim = m.tendon_limited.astype(bool)
        stops = lim & ((d.ten_length < m.tendon_range[:, 0]) | (d.ten_length > m.tendon_range[:, 1]))
        out.append((int(stops.sum()), int(d.ncon)))
    return out


@pytest.mark.parametrize("contact", [False, True], ids=["no-contact", "contact"])
def test_tip_jacobian_matches_central_differences(contact):
    s = _settler(contact)
    ie = ImplicitEquilibrium(s)
    u = np.vstack([robot.sample_uniform(np.random.default_rng(3), 2), BEND, STOPS])
    eq, q = s.settle(u, return_qpos=True)
    assert eq.converged.all()
    stops, contacts = zip(*_active(s, q))
    assert stops[3] > 0  # the STOPS case really has cylinders on their end stops
    if contact:
        assert contacts[3] > 0  # ... and touching struts
    J = ie.tip_jacobian(q, u)
    Jfd = _fd_tip_jacobian(s, u, q)
    rel = np.linalg.norm(J - Jfd, axis=(1, 2)) / np.linalg.norm(Jfd, axis=(1, 2))
    assert np.all(rel <= 1e-3), rel


@pytest.mark.slow
def test_jax_grad_and_jacfwd_through_the_settle():
    s = _settler()
    ie = ImplicitEquilibrium(s)
    u = np.vstack([robot.sample_uniform(np.random.default_rng(4), 1), BEND])
    _, q = s.settle(u, return_qpos=True)
    J = ie.tip_jacobian(q, u)
    tip = lambda v: ie.tip(ie.settle(v)[0])  # noqa: E731
    uj = jnp.asarray(u, jnp.float32)
    g = jax.jit(jax.grad(lambda v: tip(v)[:, 2].sum()))(uj)
    np.testing.assert_allclose(np.asarray(g), J[:, 2], rtol=1e-4, atol=1e-5)
    Jf = np.asarray(jax.jit(jax.jacfwd(tip))(uj))[np.arange(2), :, np.arange(2)]
    np.testing.assert_allclose(Jf, J, rtol=1e-4, atol=1e-5)
    # vmap over single samples gives the same as the batch
    gv = jax.vmap(jax.grad(lambda v: tip(v[None])[0, 0]))(uj)
    np.testing.assert_allclose(np.asarray(gv), J[:, 0], rtol=1e-4, atol=1e-5)


@pytest.mark.slow
def test_unconverged_samples_carry_nan_gradients():
    s = _settler()
    ie = ImplicitEquilibrium(s)
    u = np.vstack([BEND, np.zeros(40)])  # all vented: the C settle finds no stable rest
    tip = lambda v: ie.tip(ie.settle(v)[0])  # noqa: E731
    q, conv = ie.settle(jnp.asarray(u, jnp.float32))
    assert list(np.asarray(conv)) == [True, False]
    g = np.asarray(jax.grad(lambda v: tip(v)[:, 2].sum())(jnp.asarray(u, jnp.float32)))
    assert np.all(np.isfinite(g[0])) and np.all(np.isnan(g[1]))


def test_tip_jacobian_compiles_once():
    s = _settler()
    ie = ImplicitEquilibrium(s)
    u = robot.sample_uniform(np.random.default_rng(5), 6)
    _, q = s.settle(u, return_qpos=True)
    ie.tip_jacobian(q[:3], u[:3])
    n = ie._jac._cache_size()
    ie.tip_jacobian(q[3:], u[3:])
    assert ie._jac._cache_size() == n == 1


def test_precompile_compiles_the_jacobians_a_call_runs(compiles):
    """``precompile(B)`` compiles the batched Jacobians of B samples without running them (the reproduction
    does it in a thread while its models train): the call then compiles nothing."""
    s = _settler()
    ie = ImplicitEquilibrium(s)
    compiles.clear()  # what building it compiled
    ie.precompile(3)
    assert "jit(_jacobians_one)" in compiles and ie._jac._cache_size() == 0
    compiles.clear()
    u = robot.sample_uniform(np.random.default_rng(3), 3)
    eq, q = s.settle(u, return_qpos=True)
    dn, dx = ie.jacobians(q, u)
    assert "jit(_jacobians_one)" not in compiles and dn.shape == (3, 40, 3, 40) and np.all(np.isfinite(dx))


def test_stored_jacobians_equal_the_traced_ones(tmp_path):
    """Where traced programs are kept (the command line), the Jacobians (float64 inside) run exported
    (jaxcache.Stored) and equal the directly traced program's; a second instance reads the file back."""
    from tensegrax import jaxcache

    s = _settler()
    u = robot.sample_uniform(np.random.default_rng(8), 3)
    _, q = s.settle(u, return_qpos=True)
    want = ImplicitEquilibrium(s).jacobians(q, u)
    jaxcache.keep_programs(tmp_path)
    try:
        got = ImplicitEquilibrium(s).jacobians(q, u)
        assert [f.name.split("-")[0] for f in tmp_path.iterdir()] == ["ift"]
        again = ImplicitEquilibrium(s).jacobians(q, u)
    finally:
        jaxcache.keep_programs(None)
    for a, b, c in zip(want, got, again):
        assert a.dtype == b.dtype
        np.testing.assert_allclose(b, a, rtol=1e-6, atol=1e-9)
        np.testing.assert_array_equal(c, b)


def test_predict_pads_its_rows_so_shrinking_batches_compile_one_shape():
    """``predict`` pads to 8 x a power of four: refinement's shrinking sets of trial samples compile one program
    for 1..8 rows, and each row moves as it would alone."""
    s = _settler()
    ie = ImplicitEquilibrium(s)
    u = robot.sample_uniform(np.random.default_rng(6), 7)
    _, q = s.settle(u, return_qpos=True)
    dx = 1e-3 * np.random.default_rng(7).standard_normal((7, ie.layout.nk))
    full = ie.predict(q, dx)
    for n in (1, 3, 5, 7):
        np.testing.assert_allclose(ie.predict(q[:n], dx[:n]), full[:n], rtol=0, atol=1e-12)
    assert ie._move._cache_size() == 1
    assert not np.allclose(full, q)  # the steps moved the poses
    assert ie.predict(q[:0], dx[:0]).shape == (0, q.shape[1])
