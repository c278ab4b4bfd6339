"""Learned starts (tensegrax.sim.starts) on the CPU: how well the quadratic map predicts held-out equilibria
for a few fit sizes, C MuJoCo's settle from its predictions against the reference pose (alternated, the same
inputs), and D_0 collected through SimRobot in the paper preset's chunks with and without learned starts.

    python scripts/bench_starts.py --n 4096 --c-samples 512 --collect 16384

The equilibria are C MuJoCo's (float64), settled here first (--n random inputs, untimed). Prints a table a
part and writes JSON (default runs/bench_starts.json). MJX's settle from learned starts is timed by
scripts/bench_settle.py --starts reference,model.
"""
from __future__ import annotations

import argparse
import json
import pathlib
import time

import mujoco
import numpy as np

from tensegrax import robot
from tensegrax.benchmeta import run_meta
from tensegrax.presets import PRESETS
from tensegrax.sim import starts
from tensegrax.sim.mujoco_c import MujocoSettler


def _angle_deg(qa, qb, ball_q):
    """Largest rotation [deg] between the ball joints' quaternions of two poses, a row."""
    worst = np.zeros(len(qa))
    for idx in ball_q:
        dot = np.abs(np.sum(qa[:, idx] * qb[:, idx], axis=1)).clip(0.0, 1.0)
        worst = np.maximum(worst, np.degrees(2.0 * np.arccos(dot)))
    return worst


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=4096, help="random equilibria settled to fit on (the last 512 held out)")
    ap.add_argument("--fits", default="1024,2048,all", help="comma list of fit sizes (all: --n minus the held-out 512)")
    ap.add_argument("--c-samples", type=int, default=512, help="inputs of the C MuJoCo comparison (two alternated pairs)")
    ap.add_argument("--collect", type=int, default=16384, help="D_0 size collected through SimRobot (0: skip)")
    ap.add_argument("--threads", type=int, default=None, help="C MuJoCo threads (default: all cores)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="runs/bench_starts.json")
    a = ap.parse_args()
    if a.n < 512 + starts.MIN_ROWS:
        raise SystemExit(f"--n must be at least {512 + starts.MIN_ROWS} (512 are held out); got {a.n}")
    rng = np.random.default_rng(a.seed)
    meta = run_meta()
    print(meta, flush=True)
    out = pathlib.Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    res = {"meta": meta, "accuracy": [], "c_mujoco": [], "collect": []}
    dump = lambda: out.write_text(json.dumps(res, indent=1))  # noqa: E731 - after every part

    c = MujocoSettler(nthread=a.threads)
    u = robot.sample_uniform(rng, a.n)
    t = time.perf_counter()
    eq, q = c.settle(u, return_qpos=True)
    res["settle_fit_s"] = time.perf_counter() - t
    ok = eq.converged
    train, test = slice(0, a.n - 512), slice(a.n - 512, a.n)
    ut, qt = u[test][ok[test]], q[test][ok[test]]
    ball = starts.ball_addresses(c.model)
    slides = [adr for adr, typ in zip(c.model.jnt_qposadr, c.model.jnt_type) if typ == mujoco.mjtJoint.mjJNT_SLIDE]
    ref_err = np.abs(c.qpos_ref - qt)[:, slides].max(axis=1)
    res["reference_pose"] = {"slide_mm_median": 1e3 * float(np.median(ref_err)),
                             "angle_deg_median": float(np.median(_angle_deg(np.broadcast_to(c.qpos_ref, qt.shape), qt, ball)))}
    model = None
    for f in a.fits.split(","):
        n = a.n - 512 if f == "all" else int(f)
        uf, qf = u[train][:n][ok[train][:n]], q[train][:n][ok[train][:n]]
        t = time.perf_counter()
        model = starts.fit_for(c.model, uf, qf)
        fit_s = time.perf_counter() - t
        p = np.asarray(starts.predict_starts(model, ut), float)
        err = np.abs(p - qt)[:, slides].max(axis=1)
        ang = _angle_deg(p, qt, ball)
        res["accuracy"].append({"fitted_on": len(uf), "fit_s": fit_s, "slide_mm_median": 1e3 * float(np.median(err)),
                                "slide_mm_p90": 1e3 * float(np.percentile(err, 90)),
                                "angle_deg_median": float(np.median(ang)), "angle_deg_p90": float(np.percentile(ang, 90))})
        print(res["accuracy"][-1], flush=True)
    dump()

    # C MuJoCo from the last (largest) fit's predictions against the reference pose: two pairs, alternated
    for rep in range(2):
        uc = robot.sample_uniform(rng, a.c_samples)
        q0 = np.asarray(starts.predict_starts(model, uc), float)
        for learned in (False, True):
            t = time.perf_counter()
            e = c.settle(uc, qpos0=q0 if learned else None)
            dt = time.perf_counter() - t
            res["c_mujoco"].append({"pair": rep, "starts": "learned" if learned else "reference", "seconds": dt,
                                    "converged_frac": float(e.converged.mean()), "eq_per_s": float(e.converged.sum() / dt),
                                    "iters_mean": float(e.iterations.mean()), "iters_max": int(e.iterations.max())})
            print(res["c_mujoco"][-1], flush=True)
            dump()

    # D_0 through the robot in the paper preset's chunks: warm starts (C MuJoCo's default) with and without learned
    if a.collect:
        chunk = PRESETS["paper"].chunk
        ud = robot.sample_uniform(rng, a.collect)
        for learned in (False, True):
            r = robot.SimRobot("mujoco", nthread=a.threads, learned_starts=learned)
            t, conv, its = time.perf_counter(), 0, 0
            for i in range(0, a.collect, chunk):
                e = r.settle(ud[i:i + chunk])
                conv, its = conv + int(e.converged.sum()), its + int(e.iterations.sum())
            dt = time.perf_counter() - t
            res["collect"].append({"n": a.collect, "chunk": chunk, "learned_starts": learned, "seconds": dt,
                                   "converged": conv, "iters_mean": its / a.collect, "eq_per_s": conv / dt})
            print(res["collect"][-1], flush=True)
            dump()

    print(f"\nreference pose as the start: slides {res['reference_pose']['slide_mm_median']:.1f} mm, "
          f"{res['reference_pose']['angle_deg_median']:.2f} deg from the equilibrium (median)")
    print(f"{'fitted on':>9} {'slide mm median / p90':>22} {'deg median / p90':>17} {'fit s':>6}")
    for r in res["accuracy"]:
        print(f"{r['fitted_on']:>9} {r['slide_mm_median']:>11.1f} / {r['slide_mm_p90']:<8.1f} "
              f"{r['angle_deg_median']:>8.2f} / {r['angle_deg_p90']:<6.2f} {r['fit_s']:>6.2f}")
    print(f"\n{'C MuJoCo':<22} {'s':>7} {'conv %':>7} {'eq/s':>7} {'iters':>6} {'max':>4}")
    for r in res["c_mujoco"]:
        print(f"{r['starts'] + ' (pair ' + str(r['pair']) + ')':<22} {r['seconds']:>7.2f} {100 * r['converged_frac']:>7.2f} "
              f"{r['eq_per_s']:>7.1f} {r['iters_mean']:>6.1f} {r['iters_max']:>4}")
    if res["collect"]:
        print(f"\n{'D_0 through SimRobot':<28} {'s':>7} {'settled':>8} {'eq/s':>7} {'iters':>6}")
        for r in res["collect"]:
            print(f"{'warm + learned' if r['learned_starts'] else 'warm (the default)':<28} {r['seconds']:>7.1f} "
                  f"{r['converged']:>8} {r['eq_per_s']:>7.1f} {r['iters_mean']:>6.1f}")
    dump()


if __name__ == "__main__":
    main()
