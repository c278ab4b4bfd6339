"""Active z units vs the KL weight gamma (eq. 7) on one dataset, the paper preset's network and batch.

Trains from scratch for --epochs at each gamma (same seed) and prints, per gamma, the final loss, the
count of active units (KL > 0.1 nats) and the largest per-unit KLs; writes JSON. Example (the paper
preset's D_0 as cached by a run):
  python scripts/gamma_sweep.py --data runs/reproduce_paper_cpu/active/initial.npz --epochs 30 --gammas 1,0.85,0.7,0.5
"""
import argparse
import dataclasses
import json
import pathlib
import time

import jax
import numpy as np

from tensegrax import evaluate, pipeline, robot, train
from tensegrax.benchmeta import run_meta


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", required=True, help=".npz with u [N, 40], y [N, 3] and optionally settled [N]")
    ap.add_argument("--epochs", type=int, default=30)
    ap.add_argument("--gammas", default="1.0,0.85,0.7,0.5,0.3,0.1")
    ap.add_argument("--seed", type=int, default=101)
    ap.add_argument("--out", default="runs/gamma_sweep.json")
    a = ap.parse_args()
    gammas = [float(g) for g in a.gammas.split(",")]
    if a.epochs < 1 or not gammas or min(gammas) < 0:
        raise SystemExit("--epochs must be >= 1 and --gammas non-negative numbers")
    d = np.load(a.data)
    ok = d["settled"] if "settled" in d.files else np.all(np.isfinite(d["y"]), axis=1)
    u, y = d["u"][ok], d["y"][ok]
    P = pipeline.get_preset("paper")
    rows = []
    print(f"{'gamma':>6} {'loss':>9} {'active':>6} {'seconds':>7}  largest per-unit KL [nats]")
    for g in gammas:
        tc = dataclasses.replace(P.train, gamma=g)
        t = time.time()
        _, m = train.fit_from_scratch(P.vae, tc, robot.paper_bounds(), u, y, jax.random.PRNGKey(a.seed), a.epochs)
        kl = np.asarray(m["kl_units"])[-1]
        row = {"gamma": g, "epochs": a.epochs, "n": int(len(u)), "seconds": round(time.time() - t, 1),
               "loss": float(np.asarray(m["loss"])[-1]), "active_units": evaluate.active_units(kl),
               "kl_final": kl.round(4).tolist()}
        rows.append(row)
        print(f"{g:>6.2f} {row['loss']:>9.3f} {row['active_units']:>6} {row['seconds']:>7.0f}  "
              f"{np.sort(kl)[::-1][:5].round(3).tolist()}", flush=True)
    out = pathlib.Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({**run_meta(), "data": a.data, "rows": rows}, indent=1))


if __name__ == "__main__":
    main()
