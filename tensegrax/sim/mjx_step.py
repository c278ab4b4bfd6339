"""The MJX settle's step trial (:meth:`~tensegrax.sim.mjx.MjxSettler._iterate`): a damped chord or Newton step
from each sample's kept factorisation, capped to ``max_step`` and scaled down after refusals, accepted where
the residual norm falls.

With ``halve_ahead`` = m > 1 a sample that halves a refused step along the stiffness taken at its state tries
m step lengths in one iteration (its scale s, s / 2, ..., s / 2^(m-1)) and takes the largest that lowers the
residual norm: the step the serial halvings would have reached, found in one loop iteration instead of up to
m. The extra m - 1 trials are residuals of those samples only (gathered as the others), so a batch pays for
them only where samples halve.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from .mjx_chunks import residuals


def trial(solver, s, u: jax.Array, active: jax.Array, Kf, resid, res_chunk=None):
    """The step of solver state s of pressures u [B] (``solver``: the settler) for the ``active`` [B] samples
    with factorisations Kf, on ``resid``. Returns (q_new [B, nq], r_new [B, nk], dx [B, nk], ok [B], shrink [B]):
    the tried state (the accepted candidate, else the first), its residual (meaningful where active), its
    tangent step, whether it was accepted (never where not active), and the factor a refused sample's scale
    shrinks by."""
    dx = -solver._chord(Kf, s["r"])
    smax = jnp.max(jnp.abs(dx), axis=-1)
    cap = jnp.minimum(1.0, solver.max_step / jnp.maximum(smax, 1e-30)) * s["scale"]
    dx = jnp.where(jnp.isfinite(dx), dx, 0.0) * cap[:, None]
    size = res_chunk or solver.res_chunk
    q_new = jax.vmap(solver.integrate)(s["q"], dx)
    r_new = residuals(resid, q_new, u, active, s["r"], size, solver.tail_chunks)
    n_old = jnp.linalg.norm(s["r"], axis=-1)
    accepts = lambda r, mask, n0: mask & (jnp.linalg.norm(r, axis=-1) < n0) & jnp.all(jnp.isfinite(r), axis=-1)  # noqa: E731
    ok = accepts(r_new, active, n_old)
    m = solver.halve_ahead
    if m == 1:
        return q_new, r_new, dx, ok, jnp.full_like(s["scale"], 0.5)
    ahead = active & s["fresh"] & (s["scale"] < 1.0)  # halving a step along the stiffness taken at q
    tile = lambda a: jnp.tile(a, (m - 1,) + (1,) * (a.ndim - 1))  # noqa: E731  [(m - 1) B, ...], candidate-major
    dxs = (2.0 ** -jnp.arange(1, m, dtype=dx.dtype))[:, None, None] * dx[None]  # [m - 1, B, nk]
    qs = jax.vmap(solver.integrate)(tile(s["q"]), dxs.reshape(-1, dx.shape[-1]))
    more = lambda: residuals(resid, qs, tile(u), tile(ahead), tile(s["r"]), size, solver.tail_chunks)  # noqa: E731
    # above ``size`` rows, residuals gathers the halving rows and runs no chunk when there are none; a
    # conditional would only add its predicate's wait for the host (a device-to-host copy on a GPU)
    rs = more() if (m - 1) * u.shape[0] > size else jax.lax.cond(jnp.any(ahead), more, lambda: tile(s["r"]))
    B = u.shape[0]
    oks = jnp.concatenate([ok[None], accepts(rs, tile(ahead), tile(n_old)).reshape(m - 1, B)])  # [m, B], largest step first
    j = jnp.argmax(oks, axis=0)  # the first accepted; 0 where none is
    pick = lambda first, rest: jnp.take_along_axis(  # noqa: E731
        jnp.concatenate([first[None], rest.reshape((m - 1,) + first.shape)]), j[None, :, None], axis=0)[0]
    shrink = jnp.where(ahead, 2.0 ** -m, 0.5).astype(s["scale"].dtype)
    return pick(q_new, qs), pick(r_new, rs), pick(dx, dxs), jnp.any(oks, axis=0), shrink
