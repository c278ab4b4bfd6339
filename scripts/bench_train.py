"""VAE training time: E epochs over N points at batch B (paper: 500 epochs, 40,000 points, batch 100).

Times the compiled epoch loop after a warm-up compile; the data are random paper-range pressures with
a smooth synthetic 3-D map (speed does not depend on the data). ``--unroll 1,8`` times one row per
unroll factor of the minibatch loop (TrainConfig.unroll) on the same data and key. Prints a table,
writes JSON (a list of rows).
"""
from __future__ import annotations

import argparse
import json
import pathlib
import time

import jax
import numpy as np

from tensegrax import robot, train, vae
from tensegrax.benchmeta import run_meta


def main():
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--n", type=int, default=40000)
    ap.add_argument("--epochs", type=int, default=500)
    ap.add_argument("--batch-size", type=int, default=100)
    ap.add_argument("--unroll", default="1", help="comma list of minibatch-loop unroll factors")
    ap.add_argument("--flat", default="0", help="comma list of 0/1: Adam per parameter array / on one flat "
                    "vector (TrainConfig.flat_optimizer)")
    ap.add_argument("--out", default="runs/bench_train.json")
    a = ap.parse_args()
    unrolls = [int(x) for x in a.unroll.split(",")]
    flats = [bool(int(x)) for x in a.flat.split(",")]
    rng = np.random.default_rng(0)
    u = robot.sample_uniform(rng, a.n)
    y = np.stack([np.sin(u[:, :10].sum(1)), np.cos(u[:, 10:20].sum(1)), u[:, 20:].mean(1)], 1)
    cfg = vae.VAEConfig()
    p = vae.init(cfg, jax.random.PRNGKey(0), robot.paper_bounds(), y)
    ds = train.make_dataset(u, y)
    steps = a.epochs * -(-a.n // a.batch_size)
    meta, rows = run_meta(), []
    out = pathlib.Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    print(f"{'device':<26} {'N':>7} {'epochs':>6} {'batch':>5} {'unroll':>6} {'flat':>4} {'compile s':>9} "
          f"{'train s':>8} {'us/step':>8}")
    for flat, k in [(f, k) for f in flats for k in unrolls]:
        tc = train.TrainConfig(epochs=a.epochs, batch_size=a.batch_size, unroll=k, flat_optimizer=flat)
        o = train.init_opt_state(tc, p)
        fn = jax.jit(train.make_train_fn(cfg, tc))
        t = time.perf_counter()
        compiled = fn.lower(p, o, ds, jax.random.PRNGKey(1)).compile()
        comp = time.perf_counter() - t
        t = time.perf_counter()
        p2, _, m = compiled(p, o, ds, jax.random.PRNGKey(1))  # the compiled executable itself: no second compile
        jax.block_until_ready(m["loss"])
        dt = time.perf_counter() - t
        rows.append({**meta, "n": a.n, "epochs": a.epochs, "batch_size": a.batch_size, "unroll": k, "flat_optimizer": flat,
                     "steps": steps,
                     "compile_s": comp, "train_s": dt, "us_per_step": 1e6 * dt / steps,
                     "final_loss": float(m["loss"][-1]), "hidden": list(cfg.hidden)})
        r = rows[-1]
        print(f"{r['device']:<26} {a.n:>7} {a.epochs:>6} {a.batch_size:>5} {k:>6} {int(flat):>4} {comp:>9.1f} {dt:>8.1f} "
              f"{r['us_per_step']:>8.1f}", flush=True)
        out.write_text(json.dumps(rows, indent=2))  # after every row: a run cut short keeps what it measured


if __name__ == "__main__":
    main()
