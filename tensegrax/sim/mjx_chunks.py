"""The MJX settle's gathers: per iteration, Jacobians and residuals only for the samples that need them.

A batch's tail is a few stragglers, and a pool drains the same way, so an iteration evaluates the
samples that ask (Jacobians) or still step (residuals), gathered to the front and evaluated in equal
chunks inside a ``lax.while_loop`` that runs as many chunks as there are such samples. The chunks are
equal (n rows as k = ceil(n / size) chunks of ceil(n / k)), so each function is traced once.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp


def chunks(n: int, size: int) -> tuple[int, int]:
    """(k, c): n rows as k = ceil(n / size) equal chunks of c = ceil(n / k) rows (k * c - n < k)."""
    k = -(-n // size)
    return k, -(-n // k)


def relinearise(solver, s, u, need, check, n_slots: int, factor):
    """Fresh stiffness inverses for at most ``n_slots`` of the samples that ask (``need`` [B]), longest wait
    first, then largest residual; their Jacobians (``solver.jacobian``) in equal chunks of <= ``solver.jac_chunk``,
    only as many chunks as there are askers. ``factor(J, mask)`` gives (inverses, PD verdicts) of a chunk.
    Returns (inverses [B], served [B], PD verdicts [B] of the served ones)."""
    B = u.shape[0]
    k, c = chunks(n_slots, solver.jac_chunk)  # k * c >= n_slots rows; rows past B are padding, never served
    prio = jnp.where(need, s["wait"].astype(jnp.float32) + s["rmax"] / (1.0 + s["rmax"]), -1.0)
    prio = jnp.concatenate([prio, jnp.full(k * c - B, -2.0, prio.dtype)]) if k * c > B else prio
    order = jax.lax.top_k(prio, k * c)[1]  # the askers first
    n_serve = jnp.minimum(jnp.sum(need), n_slots)
    no = jnp.zeros(B, bool)

    def chunk(carry):
        i, Kinv, served, pd = carry
        idx = jax.lax.dynamic_slice(order, (i * c,), (c,))
        take = i * c + jnp.arange(c) < n_serve
        at = jnp.minimum(idx, B - 1)
        inv, ok = factor(jax.vmap(solver.jacobian)(s["q"][at], u[at]), take & check[at])
        w = jnp.where(take, idx, B)  # rows not served are dropped from the scatters
        return (i + 1, Kinv.at[w].set(inv, mode="drop"), served.at[w].set(True, mode="drop"),
                pd.at[w].set(ok, mode="drop"))

    _, Kinv, served, pd = jax.lax.while_loop(lambda cr: cr[0] * c < n_serve, chunk,
                                             (jnp.int32(0), s["Kinv"], no, no))
    return Kinv, served, pd


def residuals(resid, q, u, active, r_old, size: int):
    """``resid`` [B, nk] at states q [B, nq] under u [B, 40] for the ``active`` [B] samples, in equal
    chunks of <= ``size`` (as many chunks as there are active samples); the others keep r_old [B, nk].
    A batch of at most ``size`` is one vmap over all of it, as a settle without the gather."""
    B = u.shape[0]
    if B <= size:
        return jax.vmap(resid)(q, u)
    k, c = chunks(B, size)
    idx = jnp.nonzero(active, size=k * c, fill_value=B)[0]  # the active rows first, in order; then B
    n = jnp.sum(active)

    def chunk(carry):
        i, r = carry
        ix = jax.lax.dynamic_slice(idx, (i * c,), (c,))
        at = jnp.minimum(ix, B - 1)
        return i + 1, r.at[ix].set(jax.vmap(resid)(q[at], u[at]), mode="drop")

    return jax.lax.while_loop(lambda cr: cr[0] * c < n, chunk, (jnp.int32(0), r_old))[1]
