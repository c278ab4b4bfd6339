"""Derivatives of the equilibrium: time of dy/du for a batch (table + JSON), both settle backends.

    python scripts/bench_grad.py [--batch 256] [--backend mujoco,mjx]

Rows: the direct IFT tip Jacobian at known equilibria (``ImplicitEquilibrium.tip_jacobian``), and
``jax.jit(jax.jacrev(tip(settle(u))))`` end to end (settle included), second call timed.
"""
import argparse
import json
import pathlib
import sys
import time

import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent.parent))
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

from tensegrax import robot  # noqa: E402
from tensegrax.benchmeta import run_meta  # noqa: E402
from tensegrax.sim import make_settler  # noqa: E402
from tensegrax.sim.implicit import ImplicitEquilibrium  # noqa: E402


def timed(f, *a):
    f(*a)
    t = time.perf_counter()
    out = f(*a)
    jax.block_until_ready(out)
    return time.perf_counter() - t, out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--batch", type=int, default=256)
    ap.add_argument("--backend", default="mujoco,mjx")
    ap.add_argument("--out", default="results/bench/bench_grad.json")
    a = ap.parse_args()
    u = robot.sample_uniform(np.random.default_rng(0), a.batch)
    rows = []
    for backend in a.backend.split(","):
        s = make_settler(backend)
        ie = ImplicitEquilibrium(s)
        eq, q = s.settle(u, return_qpos=True)
        dt, J = timed(ie.tip_jacobian, q, u)
        rows.append({"backend": backend, "what": "tip_jacobian at known equilibria", "batch": a.batch,
                     "seconds": round(dt, 3), "per_sample_ms": round(1e3 * dt / a.batch, 3)})
        # samples are independent: the batch's Jacobians are three reverse passes (one a task coordinate)
        tip = lambda w: ie.tip(ie.settle(w)[0])  # noqa: E731
        jac = jax.jit(lambda v: jnp.moveaxis(jax.vmap(lambda e: jax.grad(lambda w: (tip(w) * e).sum())(v))(jnp.eye(3)), 0, 1))
        uj = jnp.asarray(u, jnp.float32)
        if backend == "mujoco" or a.batch <= 4096:
            dt2, J2 = timed(jac, uj)
            ok = np.asarray(eq.converged)
            rel = float(np.nanmax(np.linalg.norm(np.asarray(J2)[ok] - J[ok], axis=(1, 2))
                                  / np.linalg.norm(J[ok], axis=(1, 2))))
            rows.append({"backend": backend, "what": "jit(jacrev(tip(settle(u)))) incl. settle", "batch": a.batch,
                         "seconds": round(dt2, 3), "per_sample_ms": round(1e3 * dt2 / a.batch, 3),
                         "max_rel_diff_to_direct": rel})
    print(f"{'backend':>8} {'what':<45} {'batch':>6} {'s':>8} {'ms/sample':>10}")
    for r in rows:
        print(f"{r['backend']:>8} {r['what']:<45} {r['batch']:>6} {r['seconds']:>8.3f} {r['per_sample_ms']:>10.3f}")
    out = pathlib.Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"bench": "grad", "rows": rows, "meta": run_meta()}, indent=1))


if __name__ == "__main__":
    main()
