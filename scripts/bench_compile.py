"""Compile times of the active-learning round, traced whole and in its parts (paper preset sizes).

    python scripts/bench_compile.py --out runs/bench_compile.json

Lowers and compiles (no run) the MJX settle of S inputs (the traced robot), Algorithm 1's
``propose``, the per-round training and the whole traced ``al_step``, on a synthetic dataset of the
preset's size. Prints a table and writes JSON. The question it answers: is the traced round's
compile the sum of its parts (on the H100 it took over 190 s while a settle compiles in ~35 s)?
"""
from __future__ import annotations

import argparse
import json
import pathlib
import time

import jax
import jax.numpy as jnp
import numpy as np

from tensegrax import active, pipeline, robot, train, vae
from tensegrax.benchmeta import run_meta
from tensegrax.sim.mjx import MjxSettler


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", default="paper", choices=sorted(pipeline.PRESETS))
    ap.add_argument("--out", default="runs/bench_compile.json")
    a = ap.parse_args()
    P = pipeline.get_preset(a.preset)
    cfg, tc, ac, al = P.vae, P.train, P.acq, P.al
    rng = np.random.default_rng(0)
    lo, hi = robot.paper_bounds()
    u = robot.sample_uniform(rng, P.n_initial)
    y = np.array([0.0, 0.0, 1.2]) + 0.1 * rng.normal(size=(P.n_initial, 3))  # tip-like, synthetic
    params = vae.init(cfg, jax.random.PRNGKey(0), (lo, hi), y)
    opt = train.init_opt_state(tc, params)
    data = train.make_dataset(u, y)
    settler = MjxSettler()
    robot_fn = settler.measure_fn()
    state = settler.replicate(active.init_state(params, opt, data, jax.random.PRNGKey(1)))
    u_new = jnp.full((al.new_per_round, cfg.n_u), 0.35, jnp.float32)
    parts = [
        (f"settle of S = {al.new_per_round} (traced robot)", jax.jit(robot_fn), (u_new,)),
        ("propose (Algorithm 1)", jax.jit(lambda p, d, k: active.propose(cfg, ac, al, p, d, k)),
         (params, data, jax.random.PRNGKey(2))),
        (f"train {al.epochs_per_round} epochs", jax.jit(train.make_train_fn(cfg, tc, epochs=al.epochs_per_round)),
         (params, opt, data, jax.random.PRNGKey(3))),
        ("al_step, traced (all of the above)", jax.jit(active.make_al_step(cfg, tc, ac, al, robot_fn)), (state,)),
    ]
    rows = []
    out = pathlib.Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    meta = {**run_meta(), "preset": a.preset, "n": P.n_initial, "S": al.new_per_round}
    print(f"{'part':<40} {'compile s':>9}")
    for name, f, args in parts:
        t = time.perf_counter()
        f.lower(*args).compile()
        rows.append({"part": name, "compile_s": time.perf_counter() - t})
        print(f"{name:<40} {rows[-1]['compile_s']:>9.1f}", flush=True)
        out.write_text(json.dumps({"meta": meta, "rows": rows}, indent=2))  # a run cut short keeps its rows
    total = sum(r["compile_s"] for r in rows[:-1])
    print(f"{'sum of the parts':<40} {total:>9.1f}")
    out.write_text(json.dumps({"meta": meta, "rows": rows, "sum_of_parts_s": total}, indent=2))


if __name__ == "__main__":
    main()
