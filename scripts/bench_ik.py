"""Refined IK time: T targets x K postures from a run's model, C MuJoCo settle (table + JSON).

    python scripts/bench_ik.py --model runs/reproduce [--targets 100] [--postures 8] [--backend mujoco]

Targets: tips of settled random inputs (two thirds) and one-sided bends (a third). Each row's first call (on
--warmup targets) compiles; the second is timed.
"""
import argparse
import json
import pathlib
import sys
import time

import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent.parent))
from tensegrax import evaluate, ik, robot  # noqa: E402
from tensegrax import geometry as geo  # noqa: E402
from tensegrax.benchmeta import run_meta  # noqa: E402
from tensegrax.sim import make_settler  # noqa: E402


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--model", required=True)
    ap.add_argument("--targets", type=int, default=100)
    ap.add_argument("--postures", type=int, default=8)
    ap.add_argument("--backend", default="mujoco")
    ap.add_argument("--warmup", type=int, default=2, help="targets of the untimed first call of each row (its "
                    "compiles; on an accelerator as many as --targets, so the timed call meets no new shape)")
    ap.add_argument("--project", default=f"0,{ik.PROJECT_STEPS}", help="comma list: steps of each decoded posture "
                    "onto the learned forward model (0: the paper's decoding), one feedforward row each; the "
                    "refined row starts from the last")
    ap.add_argument("--starts", default="on", help="comma list of on / off, one refined row each: trials settled "
                    "from their predicted poses (RefineConfig.predicted_starts) or from the reference pose")
    ap.add_argument("--race", default="default", choices=["default", "on", "off"],
                    help="MJX: MjxOptions.race_starts (a settle from starts raced against the reference pose)")
    ap.add_argument("--out", default="results/bench/bench_ik.json")
    a = ap.parse_args()
    if a.race != "default" and a.backend != "mjx":
        raise SystemExit("--race is an MJX option: pass --backend mjx")
    s = make_settler(a.backend, **({} if a.race == "default" else {"race_starts": a.race == "on"}))
    lo, hi = robot.paper_bounds()
    rng = np.random.default_rng(0)
    mid = s.settle(0.5 * (lo + hi)[None])
    az = evaluate.cylinder_azimuths(mid.nodes[0], geo.build_topology().cylinders)
    n_b = a.targets // 3
    u = np.vstack([robot.sample_uniform(rng, a.targets - n_b),
                   evaluate.coordinated_pressures(rng.uniform(0, 2 * np.pi, n_b), rng.uniform(0.3, 1.0, n_b), (lo, hi), az)])
    eq = s.settle(u)
    targets = eq.tip[eq.converged]
    rows = []
    steps = [int(k) for k in a.project.split(",")]
    starts = a.starts.split(",")
    if not starts or any(x not in ("on", "off") for x in starts):
        raise SystemExit(f"--starts: comma list of on / off; got {a.starts!r}")
    for refine, project, start in [(False, k, None) for k in steps] + [(True, steps[-1], x) for x in starts]:
        rc = ik.RefineConfig(predicted_starts=start == "on") if refine else None  # each row timed on a second call
        ie = ik.ImplicitEquilibrium(s)  # one instance: the timed call reuses the warm-up's compiles
        ik.solve(a.model, targets[:a.warmup], a.postures, rc, implicit=ie, project=project)
        t0 = time.perf_counter()
        res = ik.solve(a.model, targets, a.postures, rc, implicit=ie, project=project)
        dt = time.perf_counter() - t0
        e = res["error_mm"]
        rows.append({"refine": refine, "project": project, "predicted_starts": start, "targets": int(len(targets)), "postures": a.postures, "seconds": round(dt, 2),
                     "best_error_mm_median": float(np.nanmedian(e[:, 0])), "best_error_mm_max": float(np.nanmax(e[:, 0])),
                     "targets_within_1mm": float(np.mean(e[:, 0] < 1.0)), "postures_within_1mm": float(np.mean(e < 1.0))})
    print(f"{'refine':>7} {'project':>7} {'starts':>6} {'targets':>7} {'K':>3} {'s':>7} {'best med mm':>11} {'best max mm':>11} "
          f"{'tgt<1mm':>8} {'post<1mm':>8}")
    for r in rows:
        print(f"{str(r['refine']):>7} {r['project']:>7} {r['predicted_starts'] or '-':>6} {r['targets']:>7} {r['postures']:>3} "
              f"{r['seconds']:>7.2f} {r['best_error_mm_median']:>11.3f} "
              f"{r['best_error_mm_max']:>11.3f} {r['targets_within_1mm']:>8.3f} {r['postures_within_1mm']:>8.3f}")
    out = pathlib.Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"bench": "ik", "model": a.model, "backend": a.backend, "race": a.race, "rows": rows, "meta": run_meta()}, indent=1))


if __name__ == "__main__":
    main()
