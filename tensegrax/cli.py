"""The ``tensegrax`` command line."""
from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np


def _collect(a) -> int:
    from tqdm import tqdm

    from . import assets, data, robot
    from .sim import make_settler

    if a.n <= 0:
        raise SystemExit(f"--n must be positive, got {a.n}")
    xml = assets.model_xml()
    settler = make_settler(a.backend, nthread=a.threads)
    rng = np.random.default_rng(a.seed)
    u = robot.sample_uniform(rng, a.n)
    config = {"command": "collect", "n": a.n, "seed": a.seed, "backend": a.backend,
              "sampling": "uniform, paper layer ranges", "chunk": a.chunk}
    mh = assets.model_hash(xml)
    partial = a.out + ".partial.npz"
    done = 0
    parts = {k: [] for k in ("y", "nodes", "converged", "residual")}
    if os.path.exists(partial):
        prev = data.load_dataset(partial)
        if prev["config"] == config and prev["model_hash"] == mh and np.array_equal(prev["u"], u[: len(prev["u"])]):
            done = len(prev["u"])
            for k in parts:
                parts[k].append(prev[k])
            print(f"resuming from {partial}: {done}/{a.n} done", file=sys.stderr)
    t0 = time.time()
    with tqdm(total=a.n, initial=done, unit="eq", desc="settle", disable=a.quiet) as bar:
        while done < a.n:
            sl = slice(done, min(done + a.chunk, a.n))
            eq = settler.settle(u[sl])
            parts["y"].append(np.where(eq.converged[:, None], eq.tip, np.nan))
            parts["nodes"].append(eq.nodes)
            parts["converged"].append(eq.converged)
            parts["residual"].append(eq.residual)
            done = sl.stop
            cat = {k: np.concatenate(v) for k, v in parts.items()}
            data.save_dataset(partial, u[:done], config=config, model_hash=mh, **cat)
            bar.update(sl.stop - sl.start)
    cat = {k: np.concatenate(v) for k, v in parts.items()}
    data.save_dataset(a.out, u, config=config, model_hash=mh, **cat)
    os.unlink(partial)
    conv = cat["converged"].mean()
    print(json.dumps({"out": a.out, "n": a.n, "converged_fraction": float(conv),
                      "seconds": round(time.time() - t0, 2)}))
    return 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="tensegrax", description=__doc__)
    sub = ap.add_subparsers(dest="cmd", required=True)
    c = sub.add_parser("collect", help="settle N random paper-range pressure vectors and save a dataset")
    c.add_argument("--n", type=int, default=200)
    c.add_argument("--seed", type=int, default=0)
    c.add_argument("--out", default="runs/collect.npz")
    c.add_argument("--backend", default="auto", choices=["auto", "mujoco"])
    c.add_argument("--threads", type=int, default=None)
    c.add_argument("--chunk", type=int, default=64)
    c.add_argument("--quiet", action="store_true")
    c.set_defaults(func=_collect)
    a = ap.parse_args(argv)
    return a.func(a)


if __name__ == "__main__":
    sys.exit(main())
