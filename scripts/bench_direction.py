"""The settle's Newton direction on one chunk of stiffnesses (``tensegrax.sim.newton.newton_direction``), timed alone.

    python scripts/bench_direction.py --rows 64,512 --indefinite 0.5 --out results/bench/bench_direction_cpu.json

Each chunk holds --rows symmetric 92 x 92 matrices of known spectra (condition ~1e6, as the tower's tangent
stiffnesses near equilibrium), a share --indefinite of them with one negative eigenvalue, -eps x the largest,
eps log-uniform in [1e-8, 4e-3] (the range of the indefinite stiffnesses met from learned starts on the 2-core
box, median 5e-6, which the shift ladder (1e-5, 1e-3, 1e-1) mends by its first rung for most of them). The
direction is compiled once a chunk size, then called --reps times; prints the median and writes JSON. Run it
in two trees (PYTHONPATH) to compare implementations on the same matrices: the seed fixes them.
"""
from __future__ import annotations

import argparse
import json
import pathlib
import time

import jax
import jax.numpy as jnp
import numpy as np

from tensegrax.benchmeta import run_meta
from tensegrax.sim import newton

N = 92


def stiffnesses(rng, rows: int, indefinite: float) -> tuple[np.ndarray, np.ndarray]:
    """(A [rows, N, N] float32, indefinite [rows]): the chunk of the module's docstring."""
    Q = np.linalg.qr(rng.normal(size=(rows, N, N)))[0]
    lam = np.tile(np.logspace(0.0, 6.0, N), (rows, 1))
    bad = rng.permutation(rows) < round(indefinite * rows)
    lam[bad, 0] = -10.0 ** rng.uniform(-8.0, np.log10(4e-3), size=int(bad.sum())) * lam[bad, -1]
    return np.einsum("bij,bj,bkj->bik", Q, lam, Q).astype(np.float32), bad


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rows", default="64,512", help="comma list of chunk sizes")
    ap.add_argument("--indefinite", type=float, default=0.5, help="share of indefinite matrices in a chunk, in [0, 1]")
    ap.add_argument("--shifts", default="1e-5/1e-3/1e-1", help="the shift ladder, a/b/c ('none': LU for indefinite rows)")
    ap.add_argument("--reps", type=int, default=9)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="runs/bench_direction.json")
    a = ap.parse_args()
    if not 0.0 <= a.indefinite <= 1.0 or a.reps < 1:
        raise SystemExit(f"--indefinite must lie in [0, 1] and --reps be >= 1; got {a.indefinite}, {a.reps}")
    try:
        rows = [int(r) for r in a.rows.split(",")]
        shifts = () if a.shifts == "none" else tuple(float(t) for t in a.shifts.split("/"))
    except ValueError:
        raise SystemExit(f"--rows takes integers a,b and --shifts numbers a/b/c; got {a.rows!r}, {a.shifts!r}") from None
    if any(r < 1 for r in rows):
        raise SystemExit(f"--rows must be positive; got {a.rows!r}")
    meta = run_meta()
    print(meta, flush=True)
    res = {"meta": meta, "indefinite": a.indefinite, "shifts": list(shifts), "rows": []}
    direction = jax.jit(lambda A, r: newton.newton_direction(A, r, True, shifts))
    print(f"{'rows':>6} {'median ms':>10} {'min ms':>8} {'us a row':>9} {'verdicts right':>15}")
    for B in rows:
        rng = np.random.default_rng(a.seed + B)
        A, bad = stiffnesses(rng, B, a.indefinite)
        A, r = jnp.asarray(A), jnp.asarray(rng.normal(size=(B, N)), jnp.float32)
        x, pd = jax.block_until_ready(direction(A, r))  # compiles
        times = []
        for _ in range(a.reps):
            t = time.perf_counter()
            jax.block_until_ready(direction(A, r))
            times.append(time.perf_counter() - t)
        med = float(np.median(times))
        row = {"rows": B, "median_s": med, "min_s": float(np.min(times)), "reps": a.reps,
               "verdicts_right": int(np.sum(np.asarray(pd) == ~bad)), "finite": int(np.isfinite(np.asarray(x)).all(1).sum())}
        res["rows"].append(row)
        print(f"{B:>6} {1e3 * med:>10.2f} {1e3 * row['min_s']:>8.2f} {1e6 * med / B:>9.1f} {row['verdicts_right']:>15}", flush=True)
    out = pathlib.Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
