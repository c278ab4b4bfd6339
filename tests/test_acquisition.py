"""CEM, eq. 9 and Algorithm 1's acceptance and replacement on cases with known answers."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tensegrax import acquisition as acq
from tensegrax import toy, vae


def test_cem_finds_the_global_maximum_of_a_multimodal_function():
    # 4-D: a tall narrow peak at c1, a lower broad one at c2, ripples everywhere
    c1, c2 = jnp.array([0.6, -0.4, 0.3, 0.8]), jnp.array([-0.7, 0.5, -0.5, -0.6])
    def f(x):
        r1 = ((x - c1) ** 2).sum(-1)
        r2 = ((x - c2) ** 2).sum(-1)
        return 2.0 * jnp.exp(-r1 / 0.02) + 1.0 * jnp.exp(-r2 / 0.3) + 0.05 * jnp.cos(8 * x).sum(-1)
    lo, hi = -jnp.ones(4), jnp.ones(4)
    ac = acq.AcqConfig(populations=32, samples=128, elites=12, iterations=25)
    x, fx = jax.jit(lambda k: acq.cem(k, f, lo, hi, ac, L=8))(jax.random.PRNGKey(0))
    assert np.linalg.norm(np.asarray(x[0]) - np.asarray(c1)) < 0.05
    assert float(fx[0]) > 1.9 and np.all(np.diff(np.asarray(fx)) <= 0)


def test_greedy_acceptance_respects_distance_and_capacity():
    rng = np.random.default_rng(0)
    cand = jnp.asarray(rng.uniform(-1, 1, (200, 3)), jnp.float32)
    existing = jnp.asarray(rng.uniform(-1, 1, (50, 3)), jnp.float32)
    emask = jnp.asarray(np.arange(50) < 40)  # the last 10 are padding and must be ignored
    a = 0.35
    new, m = jax.jit(acq.greedy_accept, static_argnums=(4, 5))(cand, jnp.ones(200, bool), existing, emask, a, 12)
    new, m = np.asarray(new)[np.asarray(m)], np.asarray(m)
    assert 0 < len(new) <= 12
    dn = np.linalg.norm(new[:, None] - new[None], axis=-1) + np.eye(len(new)) * 9
    assert dn.min() > a
    assert np.linalg.norm(new[:, None] - np.asarray(existing)[:40][None], axis=-1).min() > a
    # greedy order: the first accepted is the first candidate that is far from the existing points
    d0 = np.linalg.norm(np.asarray(cand)[:, None] - np.asarray(existing)[:40][None], axis=-1).min(1)
    np.testing.assert_array_equal(new[0], np.asarray(cand)[np.argmax(d0 > a)])


def test_replace_lowest_removes_exactly_the_smallest_F():
    rng = np.random.default_rng(1)
    F = jnp.asarray(rng.normal(size=30), jnp.float32)
    mask = jnp.asarray(np.arange(30) < 25)
    rem = np.asarray(acq.replace_lowest(F, mask, 6))
    assert rem.sum() == 6 and not rem[25:].any()
    np.testing.assert_array_equal(np.sort(np.nonzero(rem)[0]), np.sort(np.argsort(np.asarray(F)[:25])[:6]))


def test_acquisition_shape_and_weights():
    cfg = vae.VAEConfig(n_u=3, n_y=2, n_z=3, hidden=(16, 16))
    u, y = toy.sample(np.random.default_rng(0), 32)
    p = vae.init(cfg, jax.random.PRNGKey(0), toy.BOUNDS, y)
    uj = jnp.asarray(u, jnp.float32)
    F = acq.acquisition(cfg, p, uj, acq.AcqConfig())
    Fy = acq.acquisition(cfg, p, uj, acq.AcqConfig(Kz=0.0, Ku=0.0))
    Fz = acq.acquisition(cfg, p, uj, acq.AcqConfig(Ky=0.0, Ku=0.0))
    Fu = acq.acquisition(cfg, p, uj, acq.AcqConfig(Ky=0.0, Kz=0.0))
    assert F.shape == (32,)
    np.testing.assert_allclose(np.asarray(F), np.asarray(Fy + Fz + Fu), rtol=1e-5)
    _, sy, _, sz = vae.encode_n(cfg, p, vae.norm_u(p, uj))
    np.testing.assert_allclose(np.asarray(Fy), np.asarray(sy.mean(-1)), rtol=1e-5)
    np.testing.assert_allclose(np.asarray(Fz), np.asarray(sz.mean(-1)), rtol=1e-5)


def test_calibrate_divides_each_term_by_its_mean_over_the_valid_rows(monkeypatch):
    traces = []
    real = acq.sigma_terms
    monkeypatch.setattr(acq, "sigma_terms", lambda *a: traces.append(1) or real(*a))  # runs once per trace
    cfg = vae.VAEConfig(n_u=3, n_y=2, n_z=3, hidden=(16, 16))
    u, y = toy.sample(np.random.default_rng(0), 40)
    p = vae.init(cfg, jax.random.PRNGKey(0), toy.BOUNDS, y)
    uj = jnp.asarray(u, jnp.float32)
    mask = np.arange(40) < 30
    u_pad = np.asarray(u).copy()
    u_pad[30:] = 0.0  # padding rows must not enter the means
    ac = acq.calibrate(cfg, p, u_pad, mask, acq.AcqConfig(), chunk=16)  # three chunks, the last partial
    assert len(traces) == 1  # the ragged last chunk is padded: one shape, one compile
    monkeypatch.setattr(acq, "sigma_terms", real)
    sy, sz, su = (np.asarray(t) for t in acq.sigma_terms(cfg, p, uj))
    np.testing.assert_allclose([ac.scale_y, ac.scale_z, ac.scale_u],
                               [sy[:30].mean(), sz[:30].mean(), su[:30].mean()], rtol=1e-5)
    F = np.asarray(acq.acquisition(cfg, p, uj, ac))
    np.testing.assert_allclose(F, sy / ac.scale_y + sz / ac.scale_z + su / ac.scale_u, rtol=1e-5)
    np.testing.assert_allclose(F[:30].mean(), 3.0, rtol=1e-5)  # each relative term averages 1 on D_0
    assert acq.calibrate(cfg, p, u, mask, acq.AcqConfig(relative=False)) == acq.AcqConfig(relative=False)
    with pytest.raises(ValueError, match="valid row"):
        acq.calibrate(cfg, p, u, np.zeros(40, bool), acq.AcqConfig())
