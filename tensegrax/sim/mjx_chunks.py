"""The MJX settle's gathers: per iteration, Jacobians and residuals only for the samples that need them.

A batch's tail is a few stragglers, and a pool drains the same way, so an iteration evaluates the
samples that ask (Jacobians) or still step (residuals), gathered to the front and evaluated in equal
chunks inside a ``lax.while_loop`` that runs as many chunks as there are such samples. The chunks are
equal (n rows as k = ceil(n / size) chunks of ceil(n / k)), so each function is traced once per chunk shape.
With ``tail``, at most ``c // TAIL`` such samples (c a chunk's rows) are one small chunk of that many rows
instead, so the last stragglers of a batch do not pay for a whole chunk each iteration.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp


TAIL = 32  # a tail chunk holds c // TAIL rows of a chunk of c (no tail chunk when c < TAIL)


def chunks(n: int, size: int) -> tuple[int, int]:
    """(k, c): n rows as k = ceil(n / size) equal chunks of c = ceil(n / k) rows (k * c - n < k)."""
    k = -(-n // size)
    return k, -(-n // k)


def over_chunks(order, n, c: int, step, init, tail: bool = True):
    """Fold ``step(acc, rows [m], take [m])`` over the first ``n`` (traced) entries of ``order``: nothing
    when n == 0, with ``tail`` one chunk of ``c // TAIL`` rows when n fits it, else ceil(n / c) chunks of
    ``c`` rows in a ``lax.while_loop``. ``take`` marks the rows within the first n; ``order`` holds >= c
    entries."""
    def chunked():
        def body(cr):
            i, acc = cr
            rows = jax.lax.dynamic_slice(order, (i * c,), (c,))
            return i + 1, step(acc, rows, i * c + jnp.arange(c) < n)
        return jax.lax.while_loop(lambda cr: cr[0] * c < n, body, (jnp.int32(0), init))[1]

    tail = c // TAIL if tail else 0
    if tail < 1:
        return chunked()  # runs no chunk when n == 0
    few = lambda: step(init, order[:tail], jnp.arange(tail) < n)
    return jax.lax.switch(jnp.minimum(n, 1) + (n > tail), [lambda: init, few, chunked])


def relinearise(solver, s, u, need, check, n_slots: int, factor):
    """Fresh stiffness factorisations for at most ``n_slots`` of the samples that ask (``need`` [B]), longest wait
    first, then largest residual; their Jacobians (``solver.jacobian``) in equal chunks of <= ``solver.jac_chunk``,
    only as many chunks as there are askers (a tail in one small chunk with ``solver.tail_chunks``).
    ``factor(J, mask, rows)`` gives (factorisations, a pytree of [chunk, ...] arrays, and PD verdicts) of a chunk
    (the Jacobians J of samples ``rows``; mask: the rows whose verdict is asked for).
    Returns (factorisations [B], served [B], PD verdicts [B] of the served ones)."""
    B = u.shape[0]
    k, c = chunks(n_slots, solver.jac_chunk)  # k * c >= n_slots rows; rows past B are padding, never served
    prio = jnp.where(need, s["wait"].astype(jnp.float32) + s["rmax"] / (1.0 + s["rmax"]), -1.0)
    prio = jnp.concatenate([prio, jnp.full(k * c - B, -2.0, prio.dtype)]) if k * c > B else prio
    order = jax.lax.top_k(prio, k * c)[1]  # the askers first
    n_serve = jnp.minimum(jnp.sum(need), n_slots)
    no = jnp.zeros(B, bool)

    def step(acc, idx, take):
        Kf, served, pd = acc
        at = jnp.minimum(idx, B - 1)
        f, ok = factor(jax.vmap(solver.jacobian)(s["q"][at], u[at]), take & check[at], at)
        w = jnp.where(take, idx, B)  # rows not served are dropped from the scatters
        return (jax.tree.map(lambda a, b: a.at[w].set(b, mode="drop"), Kf, f), served.at[w].set(True, mode="drop"),
                pd.at[w].set(ok, mode="drop"))

    return over_chunks(order, n_serve, c, step, (s["Kf"], no, no), solver.tail_chunks)


def residuals(resid, q, u, active, r_old, size: int, tail: bool = True):
    """``resid`` [B, nk] at states q [B, nq] under u [B, 40] for the ``active`` [B] samples, in equal
    chunks of <= ``size`` (as many chunks as there are active samples); the others keep r_old [B, nk].
    A batch of at most ``size`` is one vmap over all of it, as a settle without the gather."""
    B = u.shape[0]
    if B <= size:
        return jax.vmap(resid)(q, u)
    k, c = chunks(B, size)
    idx = jnp.nonzero(active, size=k * c, fill_value=B)[0]  # the active rows first, in order; then B

    def step(r, ix, take):  # rows past the active ones are B (the fill), dropped from the scatter
        at = jnp.minimum(ix, B - 1)
        return r.at[ix].set(jax.vmap(resid)(q[at], u[at]), mode="drop")

    return over_chunks(idx, jnp.sum(active), c, step, r_old, tail)
