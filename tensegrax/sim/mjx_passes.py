"""The MJX settle's passes around its one loop (:meth:`~tensegrax.sim.mjx.MjxSettler._loop`).

* :func:`race` (``MjxOptions.race_starts``): a settle from given starts runs every sample that starts away
  from the reference pose (a warm start from a neighbour's equilibrium, a refinement step's predicted pose)
  twice in one loop, from its start and from the reference pose; the first of the two copies to settle
  (converged with a positive-definite stiffness) answers, and its twin stops there. A start near the answer
  settles in a few iterations, but now and then one does not settle at all (it runs to the iteration budget
  or stalls), and a batch's loop lasts as long as its slowest sample: a second settle of those samples from
  the reference pose, after the loop, doubled that time. Raced, a sample is done after min(start, reference)
  iterations, so a batch of starts never runs more loop iterations than from the reference pose (up to
  float32 round-off, which differs with the batch's shape). On an accelerator, where a settle of a few
  hundred samples is latency-bound, the twins' rows cost little; residuals and Jacobians are gathered for
  the rows that step or ask (:mod:`tensegrax.sim.mjx_chunks`), so on a CPU a twin costs the iterations it runs.
* :func:`verify` (``step_residual="closed_form"``): MJX's residual at the results of steps on the closed
  form, and MJX-residual iterations for the samples it does not accept.
* :func:`restart` (``MjxOptions.restart``): a sample from a given start still stepping after ``restart``
  iterations, or stalled, moved back to the reference pose; after every iteration of a batch loop or the work queue.
* :func:`loop`: the loop itself (:meth:`~tensegrax.sim.mjx.MjxSettler._loop`), with ``compact`` its tail of
  stragglers gathered into a batch of its own.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from .newton import Const, no_factor


def race(solver, const: Const, u: jax.Array, q0: jax.Array, resid):
    """The race of :meth:`MjxSettler.solve_batch` from starts q0 [B, nq] under u [B, 40] MPa (``solver``: the
    settler), stepping on ``resid``: the solver state of the answering copy of each sample [B] and the loop's
    iterations with a re-linearisation. A row whose start is the reference pose runs once (its twin idles).
    A sample's ``it`` is its answer's: the iterations the loop ran until it was settled (or gave up)."""
    B = u.shape[0]
    warm = jnp.any(q0 != const.qpos_ref, axis=-1)
    twin = jnp.concatenate([jnp.arange(B, 2 * B), jnp.arange(B)])
    runs = jnp.concatenate([jnp.ones(B, bool), warm])
    cold = solver._start(const, u)  # the reference pose's stiffness, factorised once for both copies
    c = jax.tree.map(lambda a, b: jnp.concatenate([a, b]), solver._start_at(cold, const, u, q0), cold)
    c, nj = solver._loop(jnp.concatenate([u, u]), c, resid, idle=lambda c: ~runs | solver._settled(c)[twin])
    first = solver._settled(c)[:B] | ~warm  # the start answers where it settled (also when both did)
    pick = lambda a: jnp.where(first.reshape((-1,) + (1,) * (a.ndim - 1)), a[:B], a[B:])
    return jax.tree.map(pick, c), nj


def restart(solver, const: Const, c, u: jax.Array):
    """Solver state c of pressures u [B] (``solver``: the settler) with every warm-started sample that is still
    stepping after ``restart`` iterations, or has stalled, moved back to the reference pose (its residual there,
    a Jacobian asked for, a full step); ``it`` runs on. The identity without ``restart``."""
    if solver.restart is None:
        return c
    go = c["warm"] & (c["rmax"] >= solver.tol) & ((c["it"] >= solver.restart) | solver._stalled(c))
    r = jnp.where(go[:, None], solver.start_residual(const, u), c["r"])
    return {**c, "q": jnp.where(go[:, None], const.qpos_ref, c["q"]), "r": r, "rmax": jnp.max(jnp.abs(r), axis=-1),
            "stale": c["stale"] | go, "fresh": c["fresh"] & ~go, "scale": jnp.where(go, 1.0, c["scale"]),
            "wait": jnp.where(go, 0, c["wait"]), "warm": c["warm"] & ~go}


def verify(solver, u: jax.Array, out, Kf, F: int):
    """MJX's residual at results ``out`` (q, rmax, it, stable of pressures u [N]) of steps on the closed
    form: the F worst samples at or above ``tol`` iterate on MJX's residual from where they are (with
    their stiffness factorisations Kf [N] of :meth:`MjxSettler._factor`, else a fresh Jacobian); returns (out with
    MJX's max |r|, iterations with a re-linearisation)."""
    N = u.shape[0]
    Kf = None if solver.factor == "direction" else Kf  # a kept step was solved with the closed form's residual
    r = jax.vmap(solver.residual)(out["q"], u)
    rmax = jnp.max(jnp.abs(r), axis=-1)
    bad = rmax >= solver.tol
    idx = slice(None) if F >= N else jax.lax.top_k(jnp.where(bad, rmax, -1.0), F)[1]  # every row: no gather
    b = bad[idx]
    nk, n = r.shape[-1], min(F, N)
    c = dict(q=out["q"][idx], r=r[idx], rmax=rmax[idx], scale=jnp.ones(n),
             Kf=no_factor(n, nk, r.dtype, solver.factor) if Kf is None else jax.tree.map(lambda a: a[idx], Kf),
             stale=b if Kf is None else jnp.zeros_like(b), fresh=jnp.zeros_like(b), it=out["it"][idx], wait=jnp.zeros_like(out["it"][idx]),
             chk=~b | (not solver.check_stability), stable=out["stable"][idx], warm=jnp.zeros_like(b))
    c, nj = solver._loop(u[idx], c, solver.residual)
    keep = lambda a, v: jnp.where(b.reshape((-1,) + (1,) * (a.ndim - 1)), v, a[idx])  # noqa: E731
    put = keep if F >= N else lambda a, v: a.at[idx].set(keep(a, v))
    return dict(q=put(out["q"], c["q"]), rmax=put(rmax, c["rmax"]), it=put(out["it"], c["it"]),
                stable=put(out["stable"], c["stable"])), nj


def loop(solver, u: jax.Array, c, resid, idle=None, after_step=None):
    """:meth:`MjxSettler._loop` (``solver``: the settler): iterate solver state c of pressures u [B] on ``resid``.

    With ``compact`` (and no ``idle``), once at most B // compact samples are still busy they are gathered into
    a batch of that many rows that iterates on alone (:func:`run`, residuals in chunks of a quarter of it), so
    the last stragglers no longer pay for the whole batch's state every iteration; their rows are put back
    after. ``after_step(c, u)`` (optional, e.g. :func:`restart`) follows every iteration. Returns (state, iterations with a re-linearisation)."""
    B = u.shape[0]
    k_max = solver.max_iter + -(-B // solver._n_slots(B)) + 1  # a guard only: the checks after the last step
    small = B // solver.compact if solver.compact and idle is None else 0
    c, nj, k = run(solver, u, c, resid, idle, jnp.int32(0), jnp.int32(0), k_max, small, after_step=after_step)
    if not small:
        return c, nj

    def tail():
        active, check = masks(solver, c, k, idle)
        idx = jnp.nonzero(active | check, size=small, fill_value=B)[0]
        at = jnp.minimum(idx, B - 1)  # fill rows copy row B - 1 and are dropped when put back
        sub, nj2, _ = run(solver, u[at], jax.tree.map(lambda a: a[at], c), resid, None, nj, k, k_max, 0,
                          res_chunk=max(1, small // 4), after_step=after_step)
        return jax.tree.map(lambda a, b: a.at[idx].set(b, mode="drop"), c, sub), nj2

    return jax.lax.cond(k < k_max, tail, lambda: (c, nj))


def masks(solver, c, k, idle=None):
    """(stepping, waiting for the stability check) [B] of solver state c at loop iteration k."""
    free = True if idle is None else ~idle(c)
    return solver._stepping(c) & (k < solver.max_iter) & free, solver._unchecked(c) & free


def run(solver, u, c, resid, idle, nj, k, k_max: int, stop: int, res_chunk=None, after_step=None):
    """The loop of :func:`loop` from iteration k until no sample is busy, k reaches k_max, or (``stop`` > 0) at
    most ``stop`` samples are busy; returns (state, nj + iterations with a re-linearisation, k)."""
    n_slots = solver._n_slots(u.shape[0])

    def cond(s):
        active, check = masks(solver, s["c"], s["k"], idle)
        return (s["k"] < k_max) & (jnp.sum(active | check) > stop)

    def body(s):
        active, check = masks(solver, s["c"], s["k"], idle)
        c, asked = solver._iterate(s["c"], u, active, n_slots, check, resid, res_chunk)
        c = c if after_step is None else after_step(c, u)
        return dict(c=c, nj=s["nj"] + asked.astype(jnp.int32), k=s["k"] + 1)

    s = jax.lax.while_loop(cond, body, dict(c=c, nj=nj, k=k))
    return s["c"], s["nj"], s["k"]
