"""Active z units at gamma = 1 vs the shape of the null space, on a linear robot whose null space is known.

Why the paper-preset models have 0 active units at gamma = 1 (docs/learning.md, "Null space and gamma"): for a
Gaussian-decoder VAE near the linear regime, encoding a null direction of spread s against a residual
noise floor n gains 0.5 log(s^2 / n^2) nats of reconstruction and costs gamma x a KL of the same size,
so at gamma = 1 a unit pays only for directions that stand out above the others; an isotropic null
space (uniform random pressures: all 37 directions alike) leaves none active. This script tests that
with the paper's VAE, training and sizes (n_u 40, n_y 3, n_z 37, 512-256-128, batch 100) on synthetic
data (``toy.linear_robot``): control coordinates uniform in an orthonormal basis [3 task | 37 null
directions], the first --strong null directions at full spread and the other 37 - strong scaled by
--weak; y is linear in the 3 task coordinates. weak = 1 is the isotropic case. Predicted KL of a
strong unit: 0.5 log(1 / weak^2) = |log weak| nats.

  python scripts/null_space_structure.py --weak 1,0.8,0.5,0.2 --strong 8 --epochs 30 --n 8000
"""
import argparse
import dataclasses
import json
import pathlib
import time

import jax
import numpy as np

from tensegrax import evaluate, pipeline, robot, toy, train
from tensegrax.benchmeta import run_meta


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--weak", default="1,0.8,0.5,0.2", help="comma list: spread of the other null directions")
    ap.add_argument("--strong", type=int, default=8, help="null directions at full spread (0-37)")
    ap.add_argument("--gamma", type=float, default=1.0)
    ap.add_argument("--n", type=int, default=8000)
    ap.add_argument("--epochs", type=int, default=30)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="runs/null_space_structure.json")
    a = ap.parse_args()
    weaks = [float(w) for w in a.weak.split(",")]
    if not 0 <= a.strong <= 37 or a.n < 100 or a.epochs < 1 or min(weaks) <= 0 or max(weaks) > 1:
        raise SystemExit("need 0 <= --strong <= 37, --n >= 100, --epochs >= 1, 0 < --weak <= 1")
    P = pipeline.get_preset("paper")
    tc = dataclasses.replace(P.train, gamma=a.gamma)
    bounds = robot.paper_bounds()
    rows = []
    print(f"{'weak':>5} {'active':>6} {'predicted KL':>12} {'seconds':>7}  largest per-unit KL [nats]")
    for w in weaks:
        u, y = toy.linear_robot(np.random.default_rng(a.seed), a.n, bounds, strong=a.strong, weak=w)
        t = time.time()
        _, m = train.fit_from_scratch(P.vae, tc, bounds, u, y, jax.random.PRNGKey(a.seed + 101), a.epochs)
        kl = np.asarray(m["kl_units"])[-1]
        # a strong unit's KL if the floor is the weak directions' spread: 0.5 log(1 / weak^2)
        row = {"weak": w, "strong": a.strong, "gamma": a.gamma, "n": a.n, "epochs": a.epochs,
               "active_units": evaluate.active_units(kl), "predicted_kl": round(abs(float(np.log(w))), 4),
               "kl_final": kl.round(4).tolist(), "seconds": round(time.time() - t, 1)}
        rows.append(row)
        print(f"{w:>5.2f} {row['active_units']:>6} {row['predicted_kl']:>12.3f} {row['seconds']:>7.0f}  "
              f"{[round(float(v), 3) for v in np.sort(kl)[::-1][:a.strong + 2]]}", flush=True)
    out = pathlib.Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({**run_meta(), "rows": rows}, indent=1))


if __name__ == "__main__":
    main()
