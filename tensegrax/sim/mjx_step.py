"""The MJX settle's iteration (:meth:`~tensegrax.sim.mjx.MjxSettler._iterate`): fresh stiffness factorisations for
the samples that ask (:mod:`tensegrax.sim.mjx_chunks`), then the step trial: a damped chord or Newton step from
each sample's kept factorisation, capped to ``max_step`` and scaled down after refusals, accepted where the
residual norm falls.

With ``halve_ahead`` = m > 1 a sample that halves a refused step along the stiffness taken at its state tries
m step lengths in one iteration (its scale s, s / 2, ..., s / 2^(m-1)) and takes the largest that lowers the
residual norm: the step the serial halvings would have reached, found in one loop iteration instead of up to
m. The extra m - 1 trials are residuals of those samples only (gathered as the others), so a batch pays for
them only where samples halve.
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from .mjx_chunks import relinearise, residuals
from .newton import after, broyden_inverse_update, newton_direction


def iterate(solver, s, u: jax.Array, active: jax.Array, n_slots: int, check: jax.Array, resid, res_chunk=None):
    """One damped chord/Newton iteration of solver state s of pressures u [B] (``solver``: the settler) for the
    samples with ``active`` [B]; the others are frozen.

    ``check`` [B] (converged, frozen samples whose stability is not known yet) take Jacobian slots
    too: their tangent stiffness at q is tested for positive definiteness (``stable``, ``chk``).
    Returns (new state, whether any sample asked for a Jacobian)."""
    newton = solver.jacobian_mode == "newton"
    need = (s["stale"] & active) | check
    no = jnp.zeros_like(need)
    by_step = solver.check_stability and solver.check_at == "step"

    def factor(J, mask, at):
        """(factorisations, PD verdicts) of the Jacobians J of samples ``at``: the Newton step with the
        residual at their state (factor "direction"), the Cholesky factor's own, else a Cholesky on
        iterations where a checked sample (mask) holds a slot (every one with ``check_at="step"``), and
        the factorisation after it (newton.after: never two LAPACK kernels at once)."""
        if solver.factor == "direction":
            return newton_direction(J, s["r"][at], solver.lu_gather, solver.shifts or (), solver.shift_rows)
        if solver.factor == "cholesky":
            f = solver._factor(J)
            return f, f[1]
        no_pd = lambda: jnp.zeros(J.shape[0], bool)  # noqa: E731
        pd = solver._is_pd(J) if by_step else jax.lax.cond(jnp.any(mask), lambda: solver._is_pd(J), no_pd)
        return solver._factor(after(J, pd) if solver.linalg == "lapack" else J), pd

    def serve():
        return relinearise(solver, s, u, need, check, n_slots, factor)

    # In Newton mode nearly every iteration has askers, and relinearise runs no chunk when none asks: there
    # the conditional would only cost its predicate's wait for the host (a device-to-host copy on a GPU).
    Kf, served, pd = serve() if newton else jax.lax.cond(jnp.any(need), serve, lambda: (s["Kf"], no, no))
    t = trial(solver, s, u, active, Kf, resid, res_chunk)
    ok = t.ok
    rmax_new = jnp.max(jnp.abs(t.r), axis=-1)
    # stability verdicts: the frozen converged samples served a Jacobian at their state, and with
    # check_at="step" those that converge on a step taken with this iteration's Jacobian
    converging = ok & (rmax_new < solver.tol) if by_step else False
    checked = served & (check | converging)
    sel = lambda a, b: jnp.where(ok.reshape((-1,) + (1,) * (a.ndim - 1)), a, b)
    if solver.broyden:  # the secant (dx, dr) was measured at q, also when the step is refused
        Kf = broyden_inverse_update(Kf, t.dx, t.r - s["r"], active & t.finite)  # factor "inverse" (resolved)
    q, r = sel(t.q, s["q"]), sel(t.r, s["r"])
    # Re-linearise after a failed step or a contraction slower than refresh_ratio, unless the stiffness
    # was taken at q (a refused step leaves q where it was: the same Jacobian again would be wasted).
    fresh = (s["fresh"] | served) & ~ok & (not solver.broyden)  # Broyden has changed Kf since
    waiting = need & ~served  # its chord step with the old stiffness may still help; a failed
    stale = active & ~fresh & (newton | ~ok | (t.n_new > solver.refresh_ratio * t.n_old) | waiting)
    # one does not halve its step: that waits for the fresh stiffness
    scale = jnp.where(active & ~ok, jnp.where(waiting, s["scale"], t.shrink * s["scale"]),
                      jnp.where(active, 1.0, s["scale"]))
    return dict(q=q, r=r, rmax=jnp.where(ok, rmax_new, s["rmax"]), Kf=Kf, stale=stale, fresh=fresh, scale=scale,
                it=s["it"] + active.astype(jnp.int32),
                wait=jnp.where(waiting, s["wait"] + 1, 0),
                chk=s["chk"] | checked, stable=jnp.where(checked, pd, s["stable"]), warm=s["warm"]), jnp.any(need)


class Trial(NamedTuple):
    """A step trial of B samples (:func:`trial`): the tried state q [B, nq] (the accepted candidate, else the
    first), its residual r [B, nk] (meaningful where active), its tangent step dx [B, nk], whether it was
    accepted (ok [B], never where not active), the factor a refused sample's scale shrinks by (shrink [B]), the
    residual norms before (n_old) and after (n_new) and whether r is finite (finite [B])."""

    q: jax.Array
    r: jax.Array
    dx: jax.Array
    ok: jax.Array
    shrink: jax.Array
    n_old: jax.Array
    n_new: jax.Array
    finite: jax.Array


def trial(solver, s, u: jax.Array, active: jax.Array, Kf, resid, res_chunk=None) -> Trial:
    """The step of solver state s of pressures u [B] (``solver``: the settler) for the ``active`` [B] samples
    with factorisations Kf, on ``resid``."""
    dx = -solver._chord(Kf, s["r"])
    smax = jnp.max(jnp.abs(dx), axis=-1)
    cap = jnp.minimum(1.0, solver.max_step / jnp.maximum(smax, 1e-30)) * s["scale"]
    dx = jnp.where(jnp.isfinite(dx), dx, 0.0) * cap[:, None]
    size = res_chunk or solver.res_chunk
    q_new = jax.vmap(solver.integrate)(s["q"], dx)
    r_new = residuals(resid, q_new, u, active, s["r"], size, solver.tail_chunks)
    n_old = jnp.linalg.norm(s["r"], axis=-1)
    n_new, fin = jnp.linalg.norm(r_new, axis=-1), jnp.all(jnp.isfinite(r_new), axis=-1)
    ok = active & (n_new < n_old) & fin
    m = solver.halve_ahead
    if m == 1:
        return Trial(q_new, r_new, dx, ok, jnp.full_like(s["scale"], 0.5), n_old, n_new, fin)
    ahead = active & s["fresh"] & (s["scale"] < 1.0)  # halving a step along the stiffness taken at q
    tile = lambda a: jnp.tile(a, (m - 1,) + (1,) * (a.ndim - 1))  # noqa: E731  [(m - 1) B, ...], candidate-major
    dxs = (2.0 ** -jnp.arange(1, m, dtype=dx.dtype))[:, None, None] * dx[None]  # [m - 1, B, nk]
    qs = jax.vmap(solver.integrate)(tile(s["q"]), dxs.reshape(-1, dx.shape[-1]))
    more = lambda: residuals(resid, qs, tile(u), tile(ahead), tile(s["r"]), size, solver.tail_chunks)  # noqa: E731
    # above ``size`` rows, residuals gathers the halving rows and runs no chunk when there are none; a
    # conditional would only add its predicate's wait for the host (a device-to-host copy on a GPU)
    rs = more() if (m - 1) * u.shape[0] > size else jax.lax.cond(jnp.any(ahead), more, lambda: tile(s["r"]))
    ns, fins = jnp.linalg.norm(rs, axis=-1), jnp.all(jnp.isfinite(rs), axis=-1)
    B = u.shape[0]
    oks = jnp.concatenate([ok[None], (tile(ahead) & (ns < tile(n_old)) & fins).reshape(m - 1, B)])  # largest step first
    j = jnp.argmax(oks, axis=0)  # the first accepted; 0 where none is

    def pick(first, rest):
        stack = jnp.concatenate([first[None], rest.reshape((m - 1,) + first.shape)])
        return jnp.take_along_axis(stack, j.reshape((1, B) + (1,) * (first.ndim - 1)), axis=0)[0]

    shrink = jnp.where(ahead, 2.0 ** -m, 0.5).astype(s["scale"].dtype)
    return Trial(pick(q_new, qs), pick(r_new, rs), pick(dx, dxs), jnp.any(oks, axis=0), shrink, n_old,
                 pick(n_new, ns), pick(fin, fins))
