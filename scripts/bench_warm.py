"""Warm starts of the C-MuJoCo settle (tensegrax.sim.warm): iterations and agreement, warm against cold.

    python scripts/bench_warm.py --run runs/reproduce_paper/active --out results/bench/bench_warm_cpu.json

Takes the online dataset of an active-learning run (``final.npz``: D_T, the bent postures the rounds
acquired) and random paper-range inputs (D_0's kind). Kept equilibria: ``--bank-random`` random inputs and
``--bank-run`` rows of D_T; test inputs: ``--test`` of each kind, none of them kept. Each test input is
settled from the reference pose (cold) and from the nearest kept equilibrium (warm, whatever its tip;
``SimRobot`` warm-starts only those whose neighbour's tip is beyond ``WARM_RADIUS``). Prints iterations by
the tip's distance from the axis and the tip agreement; writes JSON. Iteration counts do not depend on
what else runs on the machine; the seconds do.
"""
from __future__ import annotations

import argparse
import json
import pathlib
import time

import numpy as np

from tensegrax import evaluate
from tensegrax.benchmeta import run_meta
from tensegrax.robot import paper_bounds, sample_uniform
from tensegrax.sim.mujoco_c import MujocoSettler
from tensegrax.sim.warm import WARM_DISTANCE, WARM_RADIUS, WarmStarts, use_warm


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--run", required=True, help="an active-learning run folder (its final.npz)")
    ap.add_argument("--bank-random", type=int, default=1500)
    ap.add_argument("--bank-run", type=int, default=1000)
    ap.add_argument("--test", type=int, default=100, help="test inputs of each kind (random, the run's)")
    ap.add_argument("--bins", type=int, default=8)
    ap.add_argument("--seed", type=int, default=5)
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--out", default="results/bench/bench_warm_cpu.json")
    a = ap.parse_args()
    path = pathlib.Path(a.run) / "final.npz"
    if not path.exists():
        raise SystemExit(f"bench_warm: no {path}; give --run an active-learning run folder")
    u_run = np.load(path)["u"].astype(float)
    rng = np.random.default_rng(a.seed)
    pick = rng.choice(len(u_run), a.bank_run + a.test, replace=False)
    bank_u = np.r_[sample_uniform(rng, a.bank_random), u_run[pick[:a.bank_run]]]
    test = np.r_[sample_uniform(rng, a.test), u_run[pick[a.bank_run:]]]
    kind = np.r_[np.zeros(a.test, int), np.ones(a.test, int)]
    s = MujocoSettler(nthread=a.threads)
    eq, q = s.settle(bank_u, return_qpos=True)
    bank = WarmStarts(*paper_bounds(), s.model.nq)
    bank.add(bank_u[eq.converged], q[eq.converged], eq.tip[eq.converged])
    t = time.perf_counter()
    cold = s.settle(test)
    t_cold = time.perf_counter() - t
    q0, tip_nn, dist = bank.nearest(test)
    t = time.perf_counter()
    warm = s.settle(test, qpos0=q0)
    t_warm = time.perf_counter() - t
    both = cold.converged & warm.converged
    diff_mm = 1e3 * np.linalg.norm(warm.tip - cold.tip, axis=1)[both]
    r = evaluate.radial(cold.tip)
    rows = []
    for b in np.array_split(np.argsort(r), a.bins):
        rows.append({"tip_radius_m": [float(r[b].min()), float(r[b].max())], "n": int(len(b)),
                     "run_inputs": int(kind[b].sum()), "cold_iterations": float(cold.iterations[b].mean()),
                     "warm_iterations": float(warm.iterations[b].mean()),
                     "neighbour_distance_median": float(np.median(dist[b]))})
    use = use_warm(tip_nn, dist)
    res = {**run_meta(), "run": str(a.run), "bank": int(len(bank)), "test": int(len(test)),
           "cold_s": t_cold, "warm_s": t_warm, "cold_converged": float(cold.converged.mean()),
           "warm_converged": float(warm.converged.mean()), "tip_difference_mm_max": float(diff_mm.max()),
           "tip_difference_mm_over_1": int((diff_mm > 1.0).sum()), "by_radius": rows,
           "simrobot_rule": {"warm_radius_m": WARM_RADIUS, "warm_distance": WARM_DISTANCE,
                             "warm_started": int(use.sum()),
                             "cold_iterations": float(cold.iterations.sum()),
                             "iterations": float(np.where(use, warm.iterations, cold.iterations).sum())}}
    print(f"{'tip radius [m]':<14} {'n':>4} {'run':>4} {'cold it':>8} {'warm it':>8} {'nn dist':>8}")
    for w in rows:
        lo, hi = w["tip_radius_m"]
        print(f"{lo:.2f}-{hi:.2f}{'':<5} {w['n']:>4} {w['run_inputs']:>4} {w['cold_iterations']:>8.1f} "
              f"{w['warm_iterations']:>8.1f} {w['neighbour_distance_median']:>8.2f}")
    sr = res["simrobot_rule"]
    print(f"cold {t_cold:.1f} s, warm {t_warm:.1f} s; converged {res['cold_converged']:.3f} / {res['warm_converged']:.3f};"
          f" tips differ by {res['tip_difference_mm_max']:.2e} mm at most; SimRobot's rule warm-starts "
          f"{sr['warm_started']} of {len(test)}: {sr['iterations']:.0f} iterations against {sr['cold_iterations']:.0f}")
    out = pathlib.Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(res, indent=2))


if __name__ == "__main__":
    main()
