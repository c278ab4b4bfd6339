"""Warm starts of the settle (tensegrax.sim.warm): iterations, time and agreement, warm against cold.

    python scripts/bench_warm.py --run runs/reproduce_paper/active --backend mujoco,mjx \
        --out results/bench/bench_warm_cpu.json

Takes the online dataset of an active-learning run (``final.npz``: D_T, the bent postures the rounds
acquired) and random paper-range inputs (D_0's kind). Kept equilibria (settled with C MuJoCo, float64):
``--bank-random`` random inputs and ``--bank-run`` rows of D_T; test inputs: ``--test`` of each kind, none
of them kept. Each backend settles every test input from the reference pose (cold) and from the nearest
kept equilibrium (warm, whatever its tip; ``SimRobot`` warm-starts only those whose neighbour is near and
its tip beyond ``WARM_RADIUS``: ``simrobot_rule`` counts what that rule costs). MJX's programs are
compiled by a first call of each kind, so its seconds are the second call's. Prints iterations by the
tip's distance from the axis and the tip agreement (with C MuJoCo's cold settle); writes JSON.
Iteration counts do not depend on what else runs on the machine; the seconds do (absolute times only
from a GPU run).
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
from tensegrax.sim import make_settler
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
    ap.add_argument("--backend", default="mujoco", help="comma list of mujoco, mjx")
    ap.add_argument("--out", default="results/bench/bench_warm_cpu.json")
    a = ap.parse_args()
    backends = a.backend.split(",")
    if not backends or any(b not in ("mujoco", "mjx") for b in backends):
        raise SystemExit(f"bench_warm: --backend is a comma list of mujoco, mjx; got {a.backend!r}")
    path = pathlib.Path(a.run) / "final.npz"
    if not path.exists():
        raise SystemExit(f"bench_warm: no {path}; give --run an active-learning run folder")
    u_run = np.load(path)["u"].astype(float)
    rng = np.random.default_rng(a.seed)
    pick = rng.choice(len(u_run), a.bank_run + a.test, replace=False)
    bank_u = np.r_[sample_uniform(rng, a.bank_random), u_run[pick[:a.bank_run]]]
    test = np.r_[sample_uniform(rng, a.test), u_run[pick[a.bank_run:]]]
    kind = np.r_[np.zeros(a.test, int), np.ones(a.test, int)]
    c = MujocoSettler(nthread=a.threads)
    eq, q = c.settle(bank_u, return_qpos=True)
    bank = WarmStarts(*paper_bounds(), c.model.nq)
    bank.add(bank_u[eq.converged], q[eq.converged], eq.tip[eq.converged])
    q0, tip_nn, dist = bank.nearest(test)
    reference, t_ref = _timed(lambda: c.settle(test))  # the agreement's reference: C MuJoCo from the reference pose
    res = {**run_meta(), "run": str(a.run), "bank": int(len(bank)), "test": int(len(test)), "backends": {}}
    for name in backends:
        s = c if name == "mujoco" else make_settler(name)
        if name != "mujoco":  # compile both programs first
            s.settle(test), s.settle(test, qpos0=q0)
        cold, t_cold = (reference, t_ref) if name == "mujoco" else _timed(lambda: s.settle(test))  # C's cold is the reference
        warm, t_warm = _timed(lambda: s.settle(test, qpos0=q0))
        res["backends"][name] = _compare(a, cold, warm, t_cold, t_warm, reference, kind, dist, tip_nn)
    print(f"{'backend':<7} {'tip radius [m]':<14} {'n':>4} {'run':>4} {'cold it':>8} {'warm it':>8} {'nn dist':>8}")
    for name, b in res["backends"].items():
        for w in b["by_radius"]:
            lo, hi = w["tip_radius_m"]
            print(f"{name:<7} {lo:.2f}-{hi:.2f}{'':<5} {w['n']:>4} {w['run_inputs']:>4} {w['cold_iterations']:>8.1f} "
                  f"{w['warm_iterations']:>8.1f} {w['neighbour_distance_median']:>8.2f}")
    for name, b in res["backends"].items():
        sr = b["simrobot_rule"]
        print(f"{name}: cold {b['cold_s']:.2f} s, warm {b['warm_s']:.2f} s; converged {b['cold_converged']:.3f} / "
              f"{b['warm_converged']:.3f}; tips {b['tip_to_c_mm_max']['cold']:.3f} / {b['tip_to_c_mm_max']['warm']:.3f}"
              f" mm from C MuJoCo's cold at most; SimRobot's rule warm-starts {sr['warm_started']} of {len(test)}: "
              f"{sr['iterations']:.0f} iterations against {sr['cold_iterations']:.0f}")
    out = pathlib.Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(res, indent=2))


def _timed(f):
    t = time.perf_counter()
    out = f()
    return out, time.perf_counter() - t


def _compare(a, cold, warm, t_cold, t_warm, ref, kind, dist, tip_nn) -> dict:
    """One backend's cold and warm settles of the test inputs, by tip radius; ref: C MuJoCo's cold settle."""
    r = evaluate.radial(ref.tip)
    rows = []
    for b in np.array_split(np.argsort(r), a.bins):
        rows.append({"tip_radius_m": [float(r[b].min()), float(r[b].max())], "n": int(len(b)),
                     "run_inputs": int(kind[b].sum()), "cold_iterations": float(cold.iterations[b].mean()),
                     "warm_iterations": float(warm.iterations[b].mean()),
                     "neighbour_distance_median": float(np.median(dist[b]))})
    to_c = {}
    for name, eq in (("cold", cold), ("warm", warm)):
        ok = eq.converged & ref.converged
        to_c[name] = float(1e3 * np.linalg.norm(eq.tip - ref.tip, axis=1)[ok].max())
    both = cold.converged & warm.converged
    use = use_warm(tip_nn, dist)
    return {"cold_s": t_cold, "warm_s": t_warm, "cold_converged": float(cold.converged.mean()),
            "warm_converged": float(warm.converged.mean()), "tip_to_c_mm_max": to_c,
            "tip_warm_to_cold_mm_max": float(1e3 * np.linalg.norm(warm.tip - cold.tip, axis=1)[both].max()),
            "by_radius": rows,
            "simrobot_rule": {"warm_radius_m": WARM_RADIUS, "warm_distance": WARM_DISTANCE,
                              "warm_started": int(use.sum()), "cold_iterations": float(cold.iterations.sum()),
                              "iterations": float(np.where(use, warm.iterations, cold.iterations).sum())}}


if __name__ == "__main__":
    main()
