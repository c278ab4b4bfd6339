"""Where an MJX settle's time goes: each stage of a Newton iteration timed alone on B states, then the settle.

    python scripts/profile_settle.py --batch 8192 --out runs/profile_settle.json

Stages, each one jitted program vmapped over B states (float32 at full matmul precision, as in the settle;
the best of --repeat timed calls after the compiling one): MJX's residual (the one that judges convergence),
the closed-form residual, the Jacobian (the settler's: by default the closed form's assembled Hessian, and the
closed form's 40 coloured JVPs, in the settler's chunks), the inverse of
B stiffness matrices (jnp.linalg: LAPACK / cuSOLVER, and the plain-JAX Gauss-Jordan), the alternatives to a
stored inverse (an LU or Cholesky factorisation and one solve with it), the Cholesky stability check, the
chord step's matrix-vector product and the tangent update; then one whole loop iteration without Jacobians
(chord step, residuals, acceptance) with all B samples stepping and with only 1 and 64 of them (a batch's
tail), whose cost the residual's gather (``res_chunk``) sets. States: the reference pose moved by N(0, --spread)
per tangent coordinate under random paper-range pressures.

Then the settle of B fresh random inputs (a second call; --pool streams it) with its iterations and loop
iterations with Jacobians, and for the batch loop its floor from the stage times: iterations max x one loop
iteration with a single sample stepping (what every loop iteration pays until the slowest sample is done);
the rest of the measured time is the iterations with more samples stepping, the Jacobians (only the chunks
of samples that ask) and their inverses.
Prints a table, writes JSON.
"""
from __future__ import annotations

import argparse
import json
import pathlib
import time

import jax
import jax.numpy as jnp
import numpy as np

from tensegrax import assets, robot
from tensegrax.benchmeta import run_meta
from tensegrax.sim.mjx import MjxSettler
from tensegrax.sim.newton import inv_gauss_jordan, newton_direction


def _timed(f, args, repeat: int) -> tuple[float, float]:
    """(first call s, best of ``repeat`` later calls s) of jitted f on args."""
    t = time.perf_counter()
    jax.block_until_ready(f(*args))
    first = time.perf_counter() - t
    best = float("inf")
    for _ in range(repeat):
        t = time.perf_counter()
        jax.block_until_ready(f(*args))
        best = min(best, time.perf_counter() - t)
    return first, best


def _highest(f):
    """f jitted, traced at full float32 matmul precision (as MjxSettler.solve_batch)."""
    def g(*a):
        with jax.default_matmul_precision("highest"):
            return f(*a)
    return jax.jit(g)


def _stages(s: MjxSettler, q, u, r, A):
    """{name: (jitted function, its arguments)} of one iteration's parts on B states."""
    lu = lambda A: jax.vmap(jax.scipy.linalg.lu_factor)(A)
    cho = lambda A: jax.vmap(lambda a: jax.scipy.linalg.cho_factor(a)[0])(A)
    return {
        "residual, MJX": (jax.vmap(s.residual), (q, u)),
        "residual, closed form": (jax.vmap(s.statics.residual), (q, u)),
        f"Jacobian, {s.stiffness} (chunks of {s.jac_chunk})": (s._jac_batched, (q, u)),
        **({f"Jacobian, closed_form's forward mode (chunks of {s.jac_chunk})":
            (lambda q, u: s._jac_batched(q, u, "closed_form"), (q, u))} if s.stiffness != "closed_form" else {}),
        "inverse, jnp.linalg.inv": (jnp.linalg.inv, (A,)),
        "inverse, Gauss-Jordan (plain JAX)": (jax.vmap(inv_gauss_jordan), (A,)),
        "stability check, Cholesky": (jnp.linalg.cholesky, (A,)),
        "LU factorisation": (lu, (A,)),
        "LU solve, one right-hand side": (jax.vmap(jax.scipy.linalg.lu_solve), (jax.jit(lu)(A), r)),
        "Cholesky factorisation": (cho, (A,)),
        "Cholesky solve, one right-hand side": (jax.vmap(lambda c, b: jax.scipy.linalg.cho_solve((c, False), b)),
                                                (jax.jit(cho)(A), r)),
        "chord step, K^-1 r": (lambda K, r: -jnp.einsum("bij,bj->bi", K, r), (A, r)),
        "Newton direction (factor direction: Cholesky, LU where indefinite)": (newton_direction, (A, r)),
        "tangent update (integrate)": (jax.vmap(s.integrate), (q, 1e-3 * r)),
    }


def _iteration_stages(s: MjxSettler, q, u, r) -> dict:
    """{name: (function, args)}: one loop iteration (``MjxSettler._iterate``, no sample asking for a
    Jacobian) with all B, 1 and 64 of the B samples stepping."""
    B = u.shape[0]
    c = {**s._start(s.const, u), "q": q, "r": r, "rmax": jnp.max(jnp.abs(r), axis=-1), "fresh": jnp.zeros(B, bool)}
    c["stale"] = jnp.zeros(B, bool)
    none = jnp.zeros(B, bool)
    it = lambda active: s._iterate(c, u, active, s._n_slots(B), none, s.residual)[0]["r"]
    out = {f"iteration, all {B} stepping (res chunk {s.res_chunk})": (it, (jnp.ones(B, bool),))}
    for n in (1, 64):
        if n < B:
            out[f"iteration, {n} of {B} stepping"] = (it, (jnp.arange(B) < n,))
    return out


def _settle_row(s: MjxSettler, B: int, rng, stage_s: dict) -> dict:
    """The settle of B random inputs (second call) and, for the batch loop, the stage cost model."""
    jax.block_until_ready(s.settle(np.broadcast_to(s.u_mid, (B, s.u_mid.shape[0]))).tip)
    u = robot.sample_uniform(rng, B)
    t = time.perf_counter()
    eq = s.settle(u)
    dt = time.perf_counter() - t
    row = {"batch": B, "pool": s.pool, "relin_frac": s.relin_frac, "seconds": dt,
           "converged_frac": float(eq.converged.mean()), "eq_per_s": float(eq.converged.sum() / dt),
           "iters_mean": float(eq.iterations.mean()), "iters_max": int(eq.iterations.max()),
           "jacobian_iterations": int(np.sum(s.last_jacobians))}
    if s.pool is None and B <= (s.batch_sizes or (B,))[-1]:
        per_iter = stage_s.get(f"iteration, 1 of {B} stepping", stage_s[f"iteration, all {B} stepping "
                                                                      f"(res chunk {s.res_chunk})"])
        row.update(jacobian_slots=s._n_slots(s.padded_size(B)), floor_s=row["iters_max"] * per_iter)
    return row


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--batch", type=int, default=8192)
    ap.add_argument("--contact", choices=("on", "off"), default="on",
                    help="the committed asset (strut contact) or the contact-free model")
    ap.add_argument("--relin-frac", type=float, default=None, help="MjxSettler.relin_frac (default: its own)")
    ap.add_argument("--jac-chunk", type=int, default=None, help="MjxSettler.jac_chunk (default: its own)")
    ap.add_argument("--res-chunk", type=int, default=None, help="MjxSettler.res_chunk (default: its own)")
    ap.add_argument("--pool", type=int, default=0, help="settle row: stream through P slots (0: the batch loop)")
    ap.add_argument("--spread", type=float, default=0.005, help="std of the states' tangent offsets")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="runs/profile_settle.json")
    a = ap.parse_args()
    if a.batch < 1 or a.repeat < 1 or a.spread < 0:
        raise SystemExit("profile_settle: --batch and --repeat must be positive and --spread not negative")
    kw = {k: v for k, v in (("relin_frac", a.relin_frac), ("jac_chunk", a.jac_chunk),
                                                ("res_chunk", a.res_chunk)) if v is not None}
    s = MjxSettler(xml=assets.sim_xml(strut_contact=a.contact == "on"), pool=a.pool or None, **kw)
    rng = np.random.default_rng(a.seed)
    B, nk = a.batch, s.layout.nk
    dx = a.spread * jax.random.normal(jax.random.PRNGKey(a.seed), (B, nk))
    q = jax.jit(jax.vmap(s.integrate, in_axes=(None, 0)))(s.const.qpos_ref, dx)
    u = jnp.asarray(robot.sample_uniform(rng, B), jnp.float32)
    r = _highest(jax.vmap(s.residual))(q, u)
    A = _highest(s._jac_batched)(q, u)
    meta = {**run_meta(), "batch": B, "contact": a.contact, "spread": a.spread, "nk": nk,
            "jac_chunk": s.jac_chunk, "res_chunk": s.res_chunk, "linalg": s.linalg}
    out = pathlib.Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    stages, stage_s = [], {}
    dump = lambda settle=None: out.write_text(json.dumps({"meta": meta, "stages": stages, "settle": settle}, indent=2))
    print(f"{'stage':<48} {'first s':>8} {'ms / call':>10} {'us / sample':>12}", flush=True)
    for name, (f, args) in {**_stages(s, q, u, r, A), **_iteration_stages(s, q, u, r)}.items():
        first, best = _timed(_highest(f), args, a.repeat)
        stage_s[name] = best
        stages.append({"stage": name, "first_call_s": first, "seconds": best, "us_per_sample": 1e6 * best / B})
        print(f"{name:<48} {first:>8.2f} {1e3 * best:>10.2f} {1e6 * best / B:>12.2f}", flush=True)
        dump()
    row = _settle_row(s, B, rng, stage_s)
    dump(row)
    print(f"settle of {B} (pool {a.pool or 'none'}, relin {s.relin_frac:g}): {row['seconds']:.2f} s, "
          f"{row['eq_per_s']:.0f} eq/s, iterations mean {row['iters_mean']:.1f} max {row['iters_max']}, "
          f"{row['jacobian_iterations']} with Jacobians", flush=True)
    if "floor_s" in row:
        print(f"floor: {row['iters_max']} loop iterations x one with 1 of {B} stepping (no Jacobian) = "
              f"{row['floor_s']:.2f} s of the {row['seconds']:.2f} s measured")


if __name__ == "__main__":
    main()
