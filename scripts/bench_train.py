"""VAE training time: E epochs over N points at batch B (paper: 500 epochs, 40,000 points, batch 100).

Times the compiled epoch loop after a warm-up compile; the data are random paper-range pressures with
a smooth synthetic 3-D map (speed does not depend on the data). ``--unroll 1,8`` times one row per
unroll factor of the minibatch loop (TrainConfig.unroll) on the same data and key, ``--row-align 1,16`` one per
minibatch row alignment (TrainConfig.row_align; "auto" is the config's default on this backend); ``--seeds 1,3`` one row per
count K of models trained together in one vmapped run (train.fit_seeds' program: K training seeds, the
report's seed spread), whose ``train_s`` is the time of all K. ``--sets 39956,39956,70010`` (the paper
reproduction's random, active and all-measured sets) adds, on data of those sizes, one row a set trained alone
(``mode`` "alone"), one a set vmapped over one model (``mode`` "vmap1", how ``reproduce`` trained each set
before), and one of all of them in one vmapped run padded to the largest (``mode`` "sets", train.fit_sets'
program). Prints a table, writes JSON (a list of rows).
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
    ap.add_argument("--unroll", default="auto", help="comma list of minibatch-loop unroll factors (auto: "
                    "TrainConfig's default for this backend)")
    ap.add_argument("--row-align", default="auto", help="comma list of TrainConfig.row_align (auto: its default)")
    ap.add_argument("--flat", default="0", help="comma list of 0/1: Adam per parameter array / on one flat "
                    "vector (TrainConfig.flat_optimizer)")
    ap.add_argument("--seeds", default="1", help="comma list of K: models trained together, vmapped")
    ap.add_argument("--sets", default="", help="comma list of dataset sizes: rows of those sets trained alone, "
                    "vmapped over one model, and together in one vmapped run (train.fit_sets)")
    ap.add_argument("--out", default="runs/bench_train.json")
    a = ap.parse_args()
    auto = lambda v: None if v == "auto" else int(v)
    unrolls = [auto(x) for x in a.unroll.split(",")]
    aligns = [auto(x) for x in a.row_align.split(",")]
    flats = [bool(int(x)) for x in a.flat.split(",")]
    seeds = [int(x) for x in a.seeds.split(",")]
    cfg = vae.VAEConfig()
    u, y = _data(a.n)
    p = vae.init(cfg, jax.random.PRNGKey(0), robot.paper_bounds(), y)
    ds = train.make_dataset(u, y)
    meta, rows = run_meta(), []
    out = pathlib.Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    print(f"{'device':<26} {'mode':>6} {'N':>13} {'epochs':>6} {'batch':>5} {'unroll':>6} {'align':>5} {'flat':>4} {'K':>3} "
          f"{'compile s':>9} {'train s':>8} {'us/step':>8}")

    def row(mode, n, tc, K, fn, args):
        k, al = tc.loop_shape()
        steps = a.epochs * -(-max(n) // a.batch_size)
        t = time.perf_counter()
        compiled = fn.lower(*args).compile()
        comp = time.perf_counter() - t
        t = time.perf_counter()
        p2, _, m = compiled(*args)  # the compiled executable itself: no second compile
        jax.block_until_ready(m["loss"])
        dt = time.perf_counter() - t
        rows.append({**meta, "mode": mode, "n": n[0] if len(n) == 1 else n, "epochs": a.epochs, "batch_size": a.batch_size,
                     "unroll": k, "row_align": al, "flat_optimizer": tc.flat_optimizer, "seeds": K, "steps": steps,
                     "compile_s": comp, "train_s": dt, "us_per_step": 1e6 * dt / steps,
                     "final_loss": np.asarray(m["loss"])[..., -1].round(4).tolist(), "hidden": list(cfg.hidden)})
        print(f"{meta['device']:<26} {mode:>6} {'/'.join(map(str, n)):>13} {a.epochs:>6} {a.batch_size:>5} {k:>6} {al:>5} "
              f"{int(tc.flat_optimizer):>4} {K:>3} {comp:>9.1f} {dt:>8.1f} {rows[-1]['us_per_step']:>8.1f}", flush=True)
        out.write_text(json.dumps(rows, indent=2))  # after every row: a run cut short keeps what it measured

    for flat, k, al, K in [(f, k, al, K) for f in flats for k in unrolls for al in aligns for K in seeds]:
        tc = train.TrainConfig(epochs=a.epochs, batch_size=a.batch_size, unroll=k, row_align=al, flat_optimizer=flat)
        row("seeds", [a.n], tc, K, *_program(cfg, tc, p, ds, K))
    if a.sets:
        tc = train.TrainConfig(epochs=a.epochs, batch_size=a.batch_size, unroll=unrolls[0], row_align=aligns[0],
                               flat_optimizer=flats[0])
        sizes = [int(x) for x in a.sets.split(",")]
        data = [_data(n, seed=i) for i, n in enumerate(sizes)]
        for n, (us, ys) in zip(sizes, data):
            row("alone", [n], tc, 1, *_program(cfg, tc, p, train.make_dataset(us, ys), 1))
        for n, (us, ys) in zip(sizes, data):
            row("vmap1", [n], tc, 1, *_program(cfg, tc, p, train.make_dataset(us, ys), 1, vmap=True))
        row("sets", sizes, tc, len(sizes), *_sets_program(cfg, tc, p, data))


def _data(n: int, seed: int = 0):
    """n random paper-range pressures and a smooth synthetic 3-D map of them."""
    u = robot.sample_uniform(np.random.default_rng(seed), n)
    return u, np.stack([np.sin(u[:, :10].sum(1)), np.cos(u[:, 10:20].sum(1)), u[:, 20:].mean(1)], 1)


def _program(cfg, tc, p, ds, K: int, vmap: bool = False):
    """(jitted train, its arguments): one model, or K models on the same data vmapped (train.fit_seeds'; with
    ``vmap`` also for K = 1)."""
    o = train.init_opt_state(tc, p)
    fn = train.make_train_fn(cfg, tc)
    if K == 1 and not vmap:
        return jax.jit(fn), (p, o, ds, jax.random.PRNGKey(1))
    stack = lambda t: jax.tree_util.tree_map(lambda a: jax.numpy.stack([a] * K), t)
    keys = jax.random.split(jax.random.PRNGKey(1), K) if K > 1 else jax.random.PRNGKey(1)[None]  # K = 1: alone's key
    return jax.jit(jax.vmap(fn, in_axes=(0, 0, None, 0))), (stack(p), stack(o), ds, keys)


def _sets_program(cfg, tc, p, data):
    """(jitted train, its arguments): a model a dataset, all padded to the largest, vmapped (train.fit_sets'),
    each with the key a set trains with alone: a model's final loss is the "alone" row's, up to float rounding."""
    K, cap = len(data), max(len(u) for u, _ in data)
    stack = lambda trees: jax.tree_util.tree_map(lambda *a: jax.numpy.stack(a), *trees)
    ds = stack([train.make_dataset(u, y, capacity=cap) for u, y in data])
    keys = jax.numpy.stack([jax.random.PRNGKey(1)] * K)
    return (jax.jit(jax.vmap(train.make_train_fn(cfg, tc), in_axes=(0, 0, 0, 0))),
            (stack([p] * K), stack([train.init_opt_state(tc, p)] * K), ds, keys))


if __name__ == "__main__":
    main()
