"""The MJX settle's work queue (``MjxSettler(pool=P)``): P slots per device that take the next inputs as
samples finish, so a large batch does not run as long as its slowest member.

The slots iterate together (:meth:`~tensegrax.sim.mjx.MjxSettler._iterate`); a sample leaves its slot when
it has converged (and its stability is checked), stalled or spent ``max_iter`` iterations, and up to ceil(P / 8)
empty slots per iteration take the next inputs, started as in the batch path (the reference pose's
stiffness K0 + u.Kc, or a given start). Each iteration's residuals and Jacobians go to samples that still
need them.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from .mjx_passes import restart
from .newton import Const


def work_queue(solver, const: Const, U: jax.Array, pool: int, Q0: jax.Array | None, resid):
    """The work queue of :meth:`MjxSettler.solve_stream` (``solver``: the settler) stepping on ``resid``;
    returns the final (q [N, nq], max |r| [N], iterations [N], stable [N]) and the iterations with a
    re-linearisation."""
    N, B = U.shape[0], int(pool)
    if N < B:
        raise ValueError(f"stream of {N} inputs is shorter than its pool of {B}")
    n_slots, n_fill = solver._n_slots(B), max(1, -(-B // 8))
    q_ref = const.qpos_ref
    out = dict(q=jnp.broadcast_to(q_ref, (N,) + q_ref.shape), rmax=jnp.full(N, jnp.inf, jnp.float32),
               it=jnp.zeros(N, jnp.int32), stable=jnp.zeros(N, bool))
    starts = (lambda i: None) if Q0 is None else (lambda i: Q0[i])
    state = dict(c=solver._start(const, U[:B], starts(jnp.arange(B))), idx=jnp.arange(B, dtype=jnp.int32),
                 nxt=jnp.int32(B), out=out, nj=jnp.int32(0), k=jnp.int32(0))
    # a guard only: every input needs <= max_iter iterations plus <= ceil(B / n_fill) waiting for a slot
    # and <= ceil(B / n_slots) waiting for its stability check
    k_max = (solver.max_iter + -(-B // n_fill) + -(-B // n_slots) + 1) * -(-N // B)

    def write(out, c, mask, idx):
        w = jnp.where(mask, idx, N)  # out-of-range rows are dropped
        return {k: out[k].at[w].set(c[k], mode="drop") for k in out}

    def cond(s):
        return (s["k"] < k_max) & (jnp.any(s["idx"] < N) | (s["nxt"] < N))

    def body(s):
        c, idx = s["c"], s["idx"]
        live = idx < N
        u = U[jnp.minimum(idx, N - 1)]
        active = live & solver._stepping(c)  # a slot that spent max_iter or stalled was emptied last iteration
        c, asked = solver._iterate(c, u, active, n_slots, live & solver._unchecked(c), resid)
        c = restart(solver, const, c, u)
        conv = c["rmax"] < solver.tol
        done = live & ((conv & c["chk"]) | (~conv & ((c["it"] >= solver.max_iter) | solver._stalled(c))))
        out = write(s["out"], c, done, idx)
        idx = jnp.where(done, N, idx)
        # refill: the first n_fill empty slots (top_k keeps index order among ties) take the next inputs
        empty = idx >= N
        _, p = jax.lax.top_k(empty.astype(jnp.float32), n_fill)
        new = s["nxt"] + jnp.arange(n_fill, dtype=jnp.int32)
        take = empty[p] & (new < N)
        newc = jnp.minimum(new, N - 1)

        def fill():
            fresh = solver._start(const, U[newc], starts(newc))
            put = lambda a, b: a.at[p].set(jnp.where(take.reshape((-1,) + (1,) * (a.ndim - 1)), b, a[p]))
            return jax.tree.map(put, c, fresh)

        c = jax.lax.cond(jnp.any(take), fill, lambda: c)
        idx = idx.at[p].set(jnp.where(take, new, idx[p]))
        return dict(c=c, idx=idx, nxt=s["nxt"] + jnp.sum(take, dtype=jnp.int32), out=out,
                    nj=s["nj"] + asked.astype(jnp.int32), k=s["k"] + 1)

    s = jax.lax.while_loop(cond, body, state)
    out = write(s["out"], s["c"], s["idx"] < N, s["idx"])  # only if the guard stopped the loop
    return out, s["nj"]
