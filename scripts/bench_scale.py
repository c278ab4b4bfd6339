"""Scaling over the local devices: converged equilibria per second and active-learning round time on
1, 2, 4, 8 devices (those the machine has), the batch sharded with ``shard_map``, the model replicated.

    python scripts/bench_scale.py --per-device 32768 --al-rounds 4 --out runs/bench_scale.json
    # code-path check on CPU:
    XLA_FLAGS=--xla_force_host_platform_device_count=4 python scripts/bench_scale.py --per-device 8 --al-rounds 0

Settle: a fixed batch per device (weak scaling), timed on a second call with fresh inputs; efficiency
= rate(N) / (N x rate(1)); the first per-device slice of every N-device run is compared with the
one-device result (max tip difference, mm). Active learning: the paper preset's round (S = 176 split
over the devices) with a smaller D0 (--al-initial), through the real driver. Prints a table, writes JSON.
"""
from __future__ import annotations

import argparse
import json
import pathlib
import shutil
import tempfile
import time

import jax
import numpy as np

from tensegrax import pipeline, robot
from tensegrax.benchmeta import run_meta
from tensegrax.sim.mjx import MjxSettler


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--per-device", type=int, default=32768)
    ap.add_argument("--al-rounds", type=int, default=4)
    ap.add_argument("--al-initial", type=int, default=8192)
    ap.add_argument("--out", default="runs/bench_scale.json")
    a = ap.parse_args()
    devs = jax.local_devices()
    counts = [n for n in (1, 2, 4, 8) if n <= len(devs)]
    rng = np.random.default_rng(0)
    u_all = robot.sample_uniform(rng, a.per_device * counts[-1])
    u_warm = robot.sample_uniform(rng, a.per_device * counts[-1])
    rows, base_tip, out = [], None, pathlib.Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    meta = run_meta()
    for n in counts:
        s = MjxSettler(devices=devs[:n])
        B = n * a.per_device
        t = time.perf_counter()
        s.settle(u_warm[:B])
        first = time.perf_counter() - t
        t = time.perf_counter()
        eq = s.settle(u_all[:B])
        dt = time.perf_counter() - t
        if base_tip is None:
            base_tip = eq.tip[: a.per_device]
        diff = float(1e3 * np.abs(eq.tip[: a.per_device] - base_tip).max())
        rate = float(eq.converged.sum() / dt)
        row = {"devices": n, "batch": B, "seconds": dt, "first_call_s": first, "eq_per_s": rate,
               "converged_frac": float(eq.converged.mean()), "tip_diff_vs_1_mm": diff, "linalg": s.linalg}
        if a.al_rounds > 0:
            scratch = pathlib.Path(tempfile.mkdtemp(prefix="bench_scale_"))
            try:
                p = pipeline.get_preset("paper", n_initial=a.al_initial, max_rounds=a.al_rounds)
                rob = robot.SimRobot(backend="mjx", devices=devs[:n])
                summ = pipeline.run_active_learning(scratch / "run", p, rob, progress=False)
                rt = [json.loads(x)["round_s"] for x in (scratch / "run" / "rounds.jsonl").read_text().splitlines()]
                row.update(al_mode=summ["mode"], al_first_round_s=rt[0],
                           al_round_s=float(np.mean(rt[1:])) if len(rt) > 1 else rt[0])
            finally:
                shutil.rmtree(scratch, ignore_errors=True)
        rows.append(row)
        print(row, flush=True)
        out.write_text(json.dumps({"meta": meta, "rows": rows}, indent=2))
    r1 = rows[0]["eq_per_s"]
    for r in rows:
        r["efficiency"] = r["eq_per_s"] / (r["devices"] * r1)
    print(f"{'devices':>7} {'batch':>8} {'eq/s':>10} {'eff':>5} {'tip diff mm':>11} {'AL round s':>10}")
    for r in rows:
        print(f"{r['devices']:>7} {r['batch']:>8} {r['eq_per_s']:>10.0f} {r['efficiency']:>5.2f} "
              f"{r['tip_diff_vs_1_mm']:>11.4f} {r.get('al_round_s', float('nan')):>10.3f}")
    out.write_text(json.dumps({"meta": meta, "rows": rows}, indent=2))


if __name__ == "__main__":
    main()
