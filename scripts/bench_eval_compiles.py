"""What the evaluation's first calls spend compiling, before and after in one run (paper-preset model shapes).

    python scripts/bench_eval_compiles.py --out results/bench/bench_eval_compiles_cpu.json

* the z* prior of a model over 40,000 then 70,000 rows (the reproduction's random / active and all-measured
  sets): encoded eagerly (each operation compiled again for each new row count, as the evaluation did) against
  :func:`tensegrax.vae.fit_z_prior`'s compiled chunks;
* refinement's first-order predicted poses at the shrinking trial counts of one refinement (128 down to 3):
  unpadded (a program each count) against :meth:`ImplicitEquilibrium.predict`'s padding (8 x a power of four).

Each row: seconds of each call and what the main thread spent compiling in it
(:class:`tensegrax.jaxcache.CompileClock`). Prints a table and writes JSON.
"""
from __future__ import annotations

import argparse
import json
import pathlib
import time

import jax
import jax.numpy as jnp
import numpy as np

from tensegrax import robot, vae
from tensegrax.benchmeta import run_meta
from tensegrax.jaxcache import CompileClock
from tensegrax.presets import get_preset
from tensegrax.sim.implicit import ImplicitEquilibrium
from tensegrax.sim.mujoco_c import MujocoSettler


def eager_prior(cfg, params, u):
    """The z* prior as the evaluation computed it before: one eager encoding of all rows."""
    _, _, mz, _ = vae.encode(cfg, params, jnp.asarray(u, jnp.float32))
    mean = mz.mean(0)
    dz = mz - mean
    return mean, dz.T @ dz / (len(u) - 1.0)


def timed(clock, f, *args) -> dict:
    clock.lap()
    t = time.perf_counter()
    jax.block_until_ready(f(*args))
    return {"s": round(time.perf_counter() - t, 3), **{f"{k}_s": v for k, v in clock.lap().items()}}


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="results/bench/bench_eval_compiles_cpu.json")
    a = ap.parse_args()
    cfg, clock, rows = get_preset("paper").vae, CompileClock(), []
    lo, hi = robot.paper_bounds()
    rng = np.random.default_rng(0)
    params = vae.init(cfg, jax.random.PRNGKey(0), (lo, hi), rng.normal([0, 0, 1.2], 0.1, (500, 3)))
    sets = {n: robot.sample_uniform(rng, n) for n in (40_000, 70_000)}
    for name, f in (("eager (before)", lambda u: eager_prior(cfg, params, u)),
                    ("compiled chunks", lambda u: vae.fit_z_prior(cfg, params, u))):
        for n, u in sets.items():
            rows.append({"what": "z* prior", "how": name, "rows": n, **timed(clock, f, u)})
    s = MujocoSettler(nthread=2)
    ie = ImplicitEquilibrium(s)
    u = robot.sample_uniform(rng, 128)
    _, q = s.settle(u, return_qpos=True)
    dx = 1e-3 * rng.standard_normal((128, ie.layout.nk))
    counts = (128, 97, 64, 41, 23, 11, 5, 3)
    unpadded = lambda n: np.asarray(ie._move(jnp.asarray(q[:n], jnp.float64), jnp.asarray(dx[:n], jnp.float64)))
    with jax.enable_x64(True):
        before = [timed(clock, unpadded, n) for n in counts]
    fresh = ImplicitEquilibrium(s)  # programs of its own: none of the counts above compiled for it
    after = [timed(clock, fresh.predict, q[:n], dx[:n]) for n in counts]
    for name, r in (("a program each count (before)", before), ("padded to 8, 32, 128", after)):
        rows.append({"what": "predicted poses", "how": name, "rows": list(counts),
                     **{k: round(sum(x[k] for x in r), 3) for k in r[0]}})
    print("| what | how | rows | s | trace s | lower s | compile s |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        n = r["rows"] if isinstance(r["rows"], int) else f"{len(r['rows'])} counts, 128 to 3"
        print(f"| {r['what']} | {r['how']} | {n} | {r['s']:.2f} | {r['trace_s']:.2f} | {r['lower_s']:.2f} | "
              f"{r['compile_s']:.2f} |")
    out = pathlib.Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"meta": run_meta(), "rows": rows}, indent=1))


if __name__ == "__main__":
    main()
