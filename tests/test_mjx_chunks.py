"""The settle's gathers (tensegrax.sim.mjx_chunks) on a stand-in residual: which rows are evaluated, in how
many chunks, and what the others keep."""
import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tensegrax.sim import mjx_chunks


@pytest.mark.parametrize("n, size, want", [(7, 3, (3, 3)), (8, 3, (3, 3)), (9, 3, (3, 3)), (10, 3, (4, 3)),
                                           (8192, 2048, (4, 2048)), (8193, 2048, (5, 1639)), (5, 8, (1, 5))])
def test_chunks_are_equal_and_cover_the_rows(n, size, want):
    k, c = mjx_chunks.chunks(n, size)
    assert (k, c) == want and c <= size and k * c >= n and k * c - n < k


def _counted(rows):
    """A stand-in residual (q, u) -> [2], and the same one recording each evaluation at run time (the
    callback takes no batched argument, so under vmap it runs once a chunk)."""
    def resid(q, u):
        return jnp.stack([q.sum() * u[0], q[0] - u[1]])

    def counted(q, u):
        jax.debug.callback(lambda: rows.append(1))
        return resid(q, u)
    return resid, counted


def test_only_the_active_rows_are_evaluated_in_as_many_chunks_as_they_need():
    """7 samples of which 4 are active, chunks of 3: two chunks run (not the batch's three), the active rows
    get the residual at their q, the others keep their old one; with none active no chunk runs."""
    B = 7
    key = jax.random.PRNGKey(3)
    q = jax.random.normal(key, (B, 4))
    u = jax.random.normal(jax.random.fold_in(key, 1), (B, 2))
    r_old = jnp.full((B, 2), -7.0)
    rows = []
    resid, counted = _counted(rows)
    want = np.asarray(jax.vmap(resid)(q, u))
    f = jax.jit(lambda active: mjx_chunks.residuals(counted, q, u, active, r_old, 3))

    active = np.array([1, 0, 1, 1, 0, 0, 1], bool)
    r = np.asarray(f(jnp.asarray(active)))
    jax.effects_barrier()
    assert len(rows) == 2  # two chunks of 3 rows for the 4 active samples, not the batch's three
    np.testing.assert_allclose(r[active], want[active], rtol=1e-6)
    assert np.all(r[~active] == -7.0)

    rows.clear()
    r = np.asarray(f(jnp.zeros(B, bool)))
    jax.effects_barrier()
    assert rows == [] and np.all(r == -7.0)

    rows.clear()
    r = np.asarray(f(jnp.ones(B, bool)))
    jax.effects_barrier()
    assert len(rows) == 3  # all 7: three equal chunks of 3 (two rows of padding, dropped)
    np.testing.assert_allclose(r, want, rtol=1e-6)


def test_a_batch_within_one_chunk_is_one_vmap_over_all_rows():
    """B <= size: every row is evaluated (the frozen ones too), exactly as one vmap: the settle without the gather."""
    B = 5
    q = jnp.arange(B * 4, dtype=jnp.float32).reshape(B, 4) / 10
    u = jnp.ones((B, 2))
    resid, _ = _counted([])
    r = mjx_chunks.residuals(resid, q, u, jnp.zeros(B, bool), jnp.zeros((B, 2)), 8)
    np.testing.assert_array_equal(np.asarray(r), np.asarray(jax.vmap(resid)(q, u)))


def test_a_tail_of_stragglers_is_one_small_chunk():
    """B = 128, chunks of 64: a tail of at most 64 // TAIL = 2 active samples is evaluated as one chunk of 2
    rows, not of 64; 3 active take a whole chunk of 64 again, as does 1 with tail=False; the results are the
    same either way."""
    B, size = 128, 64
    assert size // mjx_chunks.TAIL == 2
    q = jax.random.normal(jax.random.PRNGKey(5), (B, 4))
    u = jnp.ones((B, 2))
    r_old = jnp.full((B, 2), -7.0)
    resid, _ = _counted([])
    rows = []

    def per_row(q, u):  # a batched argument: under vmap the callback runs once a row
        jax.debug.callback(lambda x: rows.append(1), q[0])
        return resid(q, u)
    want = np.asarray(jax.vmap(resid)(q, u))
    f = jax.jit(lambda active: mjx_chunks.residuals(per_row, q, u, active, r_old, size))
    whole = jax.jit(lambda active: mjx_chunks.residuals(per_row, q, u, active, r_old, size, tail=False))
    for on, n_rows, g in (([5], 2, f), ([5, 90], 2, f), ([5, 90, 127], 64, f), ([], 0, f), ([5], 64, whole)):
        active = np.zeros(B, bool)
        active[on] = True
        rows.clear()
        r = np.asarray(g(jnp.asarray(active)))
        jax.effects_barrier()
        assert len(rows) == n_rows, on
        np.testing.assert_allclose(r[active], want[active], rtol=1e-6)
        assert np.all(r[~active] == -7.0)


def test_a_tail_of_askers_gets_its_jacobians_in_one_small_chunk():
    """relinearise on a stand-in solver (Jacobian = q q^T + u), B = 128, jac_chunk 64 (tail 2): two askers are
    served by one chunk of 2 rows, five by one chunk of 64, seventy by two; each asker gets its own Jacobian,
    the others keep their factorisation."""
    B, nk = 128, 3
    solver = types.SimpleNamespace(jac_chunk=64, tail_chunks=True, jacobian=lambda q, u: jnp.outer(q, q) + u[0])
    q = jax.random.normal(jax.random.PRNGKey(6), (B, nk))
    u = jnp.zeros((B, 1))
    st = dict(q=q, rmax=jnp.full(B, 0.5), wait=jnp.zeros(B, jnp.int32), Kf=jnp.full((B, nk, nk), -1.0))
    chunk_rows = []

    def factor(J, mask, at):
        jax.debug.callback(lambda m: chunk_rows.append(m.shape[0]), mask)
        return J, mask
    f = jax.jit(lambda need: mjx_chunks.relinearise(solver, st, u, need, jnp.zeros(B, bool), B, factor))
    want = np.asarray(jax.vmap(solver.jacobian)(q, u))
    for on, ran in (([3, 70], [2]), ([0, 3, 40, 70, 127], [64]), (list(range(70)), [64, 64])):
        need = np.zeros(B, bool)
        need[on] = True
        chunk_rows.clear()
        Kf, served, _ = (np.asarray(a) for a in f(jnp.asarray(need)))
        jax.effects_barrier()
        assert chunk_rows == ran and np.array_equal(served, need)
        np.testing.assert_allclose(Kf[need], want[need], rtol=1e-6)
        assert np.all(Kf[~need] == -1.0)
