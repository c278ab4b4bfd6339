"""Why a settle from a learned start still takes ~8-10 Newton iterations: C MuJoCo (float64) on the CPU.

    python scripts/trace_starts.py --n 4096 --test 256 --newton 96

Fits the learned-start map (tensegrax.sim.starts) on --n random C MuJoCo equilibria (untimed), then on --test
fresh random inputs compares the learned start with the reference pose:

* the residual there (median max |r|, with strut contact and with the contact-free model), and how many learned
  starts put two struts into each other by more than 0.5 mm;
* C MuJoCo's own settle (``MujocoSettler.settle``, to its 1e-6 N) from either start: mean iterations, split by
  the learned start's contact state;
* a plain Newton loop on the first --newton inputs (a fresh Jacobian every step, the step scaled down to a
  max-norm cap, residual-norm halvings, to 1e-2 N as the MJX settle) for several caps: iterations and how many
  of the steps the cap shortened.

Prints a table a part and writes JSON (default runs/trace_starts.json).
"""
from __future__ import annotations

import argparse
import json
import pathlib

import mujoco
import numpy as np

from tensegrax import robot
from tensegrax.benchmeta import run_meta
from tensegrax.sim import starts
from tensegrax.sim.mujoco_c import MujocoSettler, _force

OVERLAP_M = 5e-4  # an overlap deeper than this counts as struts passing into each other (docs/model.md)


def _at_start(c: MujocoSettler, u, q0):
    """Per row: max |r| [N] with contact and without, and the deepest strut overlap [m] (0 if none)."""
    d, df = mujoco.MjData(c.model), mujoco.MjData(c._free)
    out = np.zeros((len(u), 3))
    for i in range(len(u)):
        d.qpos[:], d.ctrl[:] = q0[i], u[i]
        r = c.residual(d)[c.keep]
        df.qpos[:], df.ctrl[:] = q0[i], u[i]
        rf = _force(c._free, df)[c.keep]
        gap = min((d.contact[k].dist for k in range(d.ncon)), default=0.0)
        out[i] = np.abs(r).max(), np.abs(rf).max(), max(-gap, 0.0)
    return out


def _newton(c: MujocoSettler, u, q0, cap: float, tol: float = 1e-2, max_iter: int = 150):
    """(iterations, converged, steps the cap shortened) of a plain Newton loop from q0 under u."""
    m, d = c.model, mujoco.MjData(c.model)
    K, keep = np.zeros((m.nv, m.nv)), c.keep
    d.qpos[:], d.ctrl[:] = q0, u
    r = c.residual(d)
    it = capped = 0
    while np.abs(r[keep]).max() >= tol and it < max_iter:
        it += 1
        dq = np.zeros(m.nv)
        dq[keep] = -np.linalg.solve(c.tangent_stiffness(d, K), r[keep])
        s = np.abs(dq).max()
        if not np.isfinite(s):
            break
        if s > cap:
            dq *= cap / s
            capped += 1
        q_old, n_old = d.qpos.copy(), np.linalg.norm(r[keep])
        for k in range(12):
            d.qpos[:] = q_old
            mujoco.mj_integratePos(m, d.qpos, dq, 0.5 ** k)
            r = c.residual(d)
            if np.linalg.norm(r[keep]) < n_old:
                break
    return it, bool(np.abs(r[keep]).max() < tol), capped


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=4096, help="random equilibria the map is fitted on")
    ap.add_argument("--test", type=int, default=256, help="fresh random inputs compared")
    ap.add_argument("--newton", type=int, default=96, help="of those, the inputs of the plain Newton loop (0: skip)")
    ap.add_argument("--caps", default="0.05,0.2,0.5", help="comma list of step caps [m or rad] (0.05: the settles')")
    ap.add_argument("--threads", type=int, default=None, help="C MuJoCo threads (default: all cores)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="runs/trace_starts.json")
    a = ap.parse_args()
    if a.n < starts.MIN_ROWS or a.test < 1 or not 0 <= a.newton <= a.test:
        raise SystemExit(f"need --n >= {starts.MIN_ROWS}, --test >= 1 and 0 <= --newton <= --test")
    caps = [float(x) for x in a.caps.split(",")]
    rng = np.random.default_rng(a.seed)
    res = {"meta": run_meta(), "n_fit": a.n, "test": a.test}
    print(res["meta"], flush=True)
    c = MujocoSettler(nthread=a.threads)
    u = robot.sample_uniform(rng, a.n)
    eq, q = c.settle(u, return_qpos=True)
    sm = starts.fit_for(c.model, u[eq.converged], q[eq.converged])
    res["fitted_on"] = int(eq.converged.sum())
    ut = robot.sample_uniform(rng, a.test)
    learned = np.asarray(starts.predict_starts(sm, ut), float)
    reference = np.tile(c.qpos_ref, (a.test, 1))
    rows = []
    for name, q0 in (("learned", learned), ("reference pose", reference)):
        st = _at_start(c, ut, q0)
        e = c.settle(ut, qpos0=q0 if name == "learned" else None)
        rows.append({"start": name, "rmax_median_N": float(np.median(st[:, 0])),
                     "rmax_free_median_N": float(np.median(st[:, 1])),
                     "overlapping": int((st[:, 2] > OVERLAP_M).sum()), "converged": int(e.converged.sum()),
                     "iters_mean": float(e.iterations.mean()), "_overlap": st[:, 2] > OVERLAP_M, "_it": e.iterations})
    over = rows[0].pop("_overlap")
    rows[1].pop("_overlap")
    for r in rows:
        it = r.pop("_it")
        r["iters_mean_where_learned_overlaps"] = float(it[over].mean()) if over.any() else None
        r["iters_mean_elsewhere"] = float(it[~over].mean()) if (~over).any() else None
    res["starts"] = rows
    print(f"{'start':15} {'max|r| [N]':>11} {'no contact':>11} {'overlaps':>8} {'conv':>5} {'iters':>6} "
          f"{'overlapping':>12} {'elsewhere':>10}")
    for r in rows:
        f = lambda v: "-" if v is None else f"{v:.1f}"  # noqa: E731
        print(f"{r['start']:15} {r['rmax_median_N']:11.0f} {r['rmax_free_median_N']:11.0f} {r['overlapping']:8d} "
              f"{r['converged']:5d} {r['iters_mean']:6.1f} {f(r['iters_mean_where_learned_overlaps']):>12} "
              f"{f(r['iters_mean_elsewhere']):>10}")
    res["newton"] = []
    for name, q0 in (("learned", learned), ("reference pose", reference)):
        for cap in caps if a.newton else []:
            out = np.array([_newton(c, ut[i], q0[i], cap) for i in range(a.newton)])
            row = {"start": name, "cap": cap, "n": a.newton, "converged": int(out[:, 1].sum()),
                   "iters_mean": float(out[:, 0].mean()), "capped_mean": float(out[:, 2].mean())}
            res["newton"].append(row)
            print(f"plain Newton, {name:14} cap {cap:5.2f}: {row['iters_mean']:5.1f} iterations, "
                  f"{row['capped_mean']:4.1f} capped, {row['converged']} of {a.newton} converged", flush=True)
    out = pathlib.Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(res, indent=1))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
