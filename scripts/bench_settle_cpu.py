"""CPU cost of the C-MuJoCo Newton settle per converged random equilibrium (one core by default).

Prints a table and writes JSON (default runs/bench_settle_cpu.json): the committed asset (strut contact) and,
on the same inputs in the same run, the contact-free model (``assets.without_strut_contact``), with their
ratio and how far their tips lie apart. ``--jacobian mujoco,coloured --threads 1,16`` adds a row for each
way of taking the tangent stiffness (``MujocoSettler(jacobian=...)``) and thread count, on the same inputs.
"""
import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # one core: no BLAS threads
os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse
import json
import pathlib
import time

import numpy as np

from tensegrax import assets, robot
from tensegrax.benchmeta import run_meta
from tensegrax.sim.common import PENETRATION_TOL
from tensegrax.sim.mujoco_c import MujocoSettler


def main():
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--n", type=int, default=200)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--jacobian", default="auto", help="comma list of MujocoSettler jacobian values")
    ap.add_argument("--threads", default="1", help="comma list of thread counts")
    ap.add_argument("--out", default="runs/bench_settle_cpu.json")
    a = ap.parse_args()
    runs = [(j, int(t)) for j in a.jacobian.split(",") for t in a.threads.split(",")]
    u = robot.sample_uniform(np.random.default_rng(a.seed), a.n)
    xml = assets.model_xml()
    models = [("strut contact", xml), ("contact-free", assets.without_strut_contact(xml))]
    rows, tips = [], []
    print(f"{'model':>14} {'jacobian':>9} {'threads':>7} {'n':>6} {'converged':>9} {'cpu ms/eq':>10} {'wall ms/eq':>10} "
          f"{'eq/s':>7} {'iters mean':>10} {'iters max':>9}")
    # the contact-free model once (the first jacobian and thread count), the strut-contact one in every way
    for name, x, jac, nth in [(models[0][0], models[0][1], j, t) for j, t in runs] + [(*models[1], *runs[0])]:
        s = MujocoSettler(xml=x, nthread=nth, jacobian=jac)
        s.settle(u[:2])  # warm-up
        c0, w0 = time.process_time(), time.perf_counter()
        eq = s.settle(u)
        cpu, wall = time.process_time() - c0, time.perf_counter() - w0
        nconv = int(eq.converged.sum())
        tips.append((eq.tip, eq.converged))
        row = {
            "model": name, "jacobian": s.jacobian, "threads": nth, "n": a.n, "converged": nconv,
            "converged_eq_per_s": nconv / wall,
            "cpu_ms_per_converged_eq": 1e3 * cpu / max(nconv, 1), "wall_ms_per_eq": 1e3 * wall / a.n,
            "newton_iterations_mean": float(eq.iterations.mean()), "newton_iterations_max": int(eq.iterations.max()),
            "clearance_negative_fraction": float(np.mean(eq.clearance[eq.converged] < 0)),
            "interpenetrating_fraction": float(np.mean(eq.clearance[eq.converged] < -PENETRATION_TOL)),
            "touching_fraction": float(np.mean(eq.contact_force[eq.converged] > 0)),
        }
        rows.append(row)
        print(f"{name:>14} {s.jacobian:>9} {nth:>7} {a.n:>6} {nconv:>9} {row['cpu_ms_per_converged_eq']:>10.1f} "
              f"{row['wall_ms_per_eq']:>10.1f} {row['converged_eq_per_s']:>7.1f} {row['newton_iterations_mean']:>10.1f} "
              f"{row['newton_iterations_max']:>9}", flush=True)
    ratio = rows[0]["cpu_ms_per_converged_eq"] / rows[-1]["cpu_ms_per_converged_eq"]
    both = tips[0][1] & tips[-1][1]
    shift = np.linalg.norm(tips[0][0] - tips[-1][0], axis=1)[both] * 1e3
    for r, (tip, conv) in zip(rows[1:-1], tips[1:-1]):  # the same model taken another way: the same equilibria
        ok = conv & tips[0][1]
        r["tip_vs_first_mm_max"] = float(np.linalg.norm(tip - tips[0][0], axis=1)[ok].max(initial=0) * 1e3)
    print(f"contact / contact-free cost: {ratio:.2f}x; interpenetrating: {rows[0]['interpenetrating_fraction']:.1%} "
          f"with contact, {rows[-1]['interpenetrating_fraction']:.1%} without; contact moves the tip by "
          f"{np.median(shift):.2f} mm (median), {np.max(shift):.2f} mm (max)")
    out = pathlib.Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({**run_meta(), "models": rows, "contact_cost_ratio": ratio,
                               "tip_shift_mm_median": float(np.median(shift)), "tip_shift_mm_max": float(np.max(shift))},
                              indent=2))


if __name__ == "__main__":
    main()
