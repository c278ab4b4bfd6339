"""Convergence of the MJX settle on N random paper-range inputs (issue: >= 99.5 % of 4,096).

    python scripts/check_convergence.py --n 4096 --jac-chunk 256 --out runs/convergence.json

One call of ``MjxSettler.settle`` on the whole batch (one while loop, the batch stops when every
sample has converged or the iteration budget is spent; with ``--pool P`` a work queue of P slots).
Prints and writes: converged fraction, residual quantiles, iteration histogram, and the
non-converged samples (flagged, with why: residual above tolerance or an indefinite tangent stiffness).
"""
from __future__ import annotations

import argparse
import json
import pathlib
import time

import numpy as np

from tensegrax import robot
from tensegrax.benchmeta import run_meta
from tensegrax.sim.mjx import MjxSettler


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=4096)
    ap.add_argument("--seed", type=int, default=4096)
    ap.add_argument("--jac-chunk", type=int, default=None,
                    help="samples per Jacobian evaluation (default: MjxSettler's)")
    ap.add_argument("--relin-frac", type=float, default=0.375)
    ap.add_argument("--pool", type=int, default=0, help="0: one batch loop; P: stream through P slots per device")
    ap.add_argument("--broyden", action="store_true", help="rank-1 Broyden updates of the stored inverses")
    ap.add_argument("--out", default="runs/convergence.json")
    a = ap.parse_args()
    meta = {**run_meta(), "n": a.n, "seed": a.seed, "jac_chunk": a.jac_chunk, "relin_frac": a.relin_frac, "pool": a.pool,
            "broyden": a.broyden}
    print(meta, flush=True)
    s = MjxSettler(jac_chunk=a.jac_chunk, relin_frac=a.relin_frac, pool=a.pool or None, broyden=a.broyden)
    u = robot.sample_uniform(np.random.default_rng(a.seed), a.n)
    t = time.perf_counter()
    eq = s.settle(u)
    dt = time.perf_counter() - t
    bad = np.flatnonzero(~eq.converged)
    it = np.bincount(eq.iterations, minlength=s.max_iter + 1)
    res = {
        "meta": meta, "seconds_incl_compile": dt, "tol": s.tol, "max_iter": s.max_iter,
        "converged_frac": float(eq.converged.mean()), "n_not_converged": int(bad.size),
        "residual_quantiles": {q: float(np.quantile(eq.residual, float(q))) for q in ("0.5", "0.9", "0.99", "1.0")},
        "iterations_hist": {int(k): int(v) for k, v in enumerate(it) if v},
        "not_converged": [{"index": int(i), "residual": float(eq.residual[i]), "iterations": int(eq.iterations[i]),
                           "why": "residual" if eq.residual[i] >= s.tol else "indefinite stiffness"}
                          for i in bad],
    }
    print(f"{a.n} random inputs: {res['converged_frac']:.2%} converged ({bad.size} flagged) in {dt:.0f} s "
          f"incl. compile; iterations mean {eq.iterations.mean():.1f} max {eq.iterations.max()}; "
          f"residual p99 {res['residual_quantiles']['0.99']:.2e}", flush=True)
    out = pathlib.Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(res, indent=2))


if __name__ == "__main__":
    main()
