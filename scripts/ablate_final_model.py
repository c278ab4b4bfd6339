"""Why the active model loses accuracy between the axis and 0.6 m: the final model trained on other data or in
other ways, side by side, on a finished reproduce folder (its D_0, D_T, replaced rows and reference set).

Variants (``--variants``, comma list): the data (``DT``: Algorithm 1's online set; ``all``: D_0 and every
adopted point; ``D0``: the random data), then options joined by ``+``: ``wide`` (hidden widths doubled),
``long`` (twice the epochs), ``ynormD0`` (y normalised by D_0's tips, not the training set's), ``cap``
(widths x4). Each variant trains ``--seeds`` models in one vmapped run with reproduce's keys and is evaluated
like the report: error of the mean reached tip at the report's 16 targets (centre, periphery z) and by ring,
z* from the encoder-mean normal, ``--samples`` a target, settled by ``--backend``. Prints a table, writes JSON
(after every variant: a run cut short keeps what it measured).

    python scripts/ablate_final_model.py --run runs/reproduce_paper --variants DT,all,all+wide,all+long
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import pathlib
import time

import jax
import numpy as np

from tensegrax import evaluate, presets, train
from tensegrax.benchmeta import run_meta
from tensegrax.data import measured
from tensegrax.robot import SimRobot
from tensegrax.store import load_reference

OPTIONS = ("wide", "long", "ynormD0", "cap")


def _data(al: pathlib.Path) -> dict:
    d0, dT = np.load(al / "initial.npz"), np.load(al / "final.npz")
    ok = d0["settled"] & np.all(np.isfinite(d0["y"]), axis=1)
    u_all, y_all, missing = measured(al)
    return {"D0": (d0["u"][ok], d0["y"][ok]), "DT": (dT["u"], dT["y"]), "all": (u_all, y_all), "missing": missing}


def _tips_by_ring(sets: dict, edges) -> dict:
    """Training tips a ring of D_0, D_T, all measured, and of D_0's rows that Algorithm 1 replaced."""
    r = {k: evaluate.radial(sets[k][1]) for k in ("D0", "DT", "all")}
    in_dt = {row.tobytes() for row in sets["DT"][0].astype(np.float32)}
    gone = np.array([row.tobytes() not in in_dt for row in sets["D0"][0].astype(np.float32)])
    r["D0_replaced"] = r["D0"][gone]
    return {k: [int(np.sum((v >= lo) & (v < hi))) for lo, hi in edges] for k, v in r.items()}


def _variant(name: str, P: presets.Preset):
    """(data key, VAEConfig, epochs, y normalised by D_0) of a variant name such as ``all+wide``."""
    data, *opts = name.split("+")
    bad = [o for o in opts if o not in OPTIONS]
    if data not in ("D0", "DT", "all") or bad:
        raise SystemExit(f"unknown variant {name!r}: data D0, DT or all, then +{'/+'.join(OPTIONS)}")
    cfg = P.vae
    for o, k in (("wide", 2), ("cap", 4)):
        if o in opts:
            cfg = dataclasses.replace(cfg, hidden=tuple(k * h for h in cfg.hidden))
    return data, cfg, P.initial_epochs * (2 if "long" in opts else 1), "ynormD0" in opts


def _errors(P, cfg, params, u, targets, periph, rings, settler, bounds, samples, seed):
    inv = evaluate.vae_inverse_fn(cfg, params, u, n_samples=samples)
    t = np.concatenate([targets, rings[1]])
    e = evaluate.feedforward_ik(inv, t, settler, bounds, jax.random.PRNGKey(seed + 11))
    rep, rk = e["error_mm"][: len(targets)], e["error_mm"][len(targets):]
    z = np.abs(e["error_xyz_mm"][: len(targets), 2])
    return {"centre_error_mm": float(np.nanmean(rep[~periph])), "periphery_z_error_mm": float(np.nanmean(z[periph])),
            "ring_error_mm": [float(np.nanmean(rk[rings[2] == i])) for i in range(len(rings[0]))]}


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--run", default="runs/reproduce_paper", help="a finished tensegrax reproduce folder")
    ap.add_argument("--preset", default="paper")
    ap.add_argument("--variants", default="DT,all,all+wide,all+long,all+ynormD0")
    ap.add_argument("--seeds", type=int, default=2)
    ap.add_argument("--samples", type=int, default=None, help="z* draws a target (default: the preset's)")
    ap.add_argument("--backend", default="auto", choices=["auto", "mjx", "mujoco"])
    ap.add_argument("--seed", type=int, default=0, help="the reproduction's seed (keys, ring draw)")
    ap.add_argument("--out", default="results/bench/ablate_final_model.json")
    a = ap.parse_args()
    P = presets.get_preset(a.preset)
    run = pathlib.Path(a.run)
    sets = _data(run / "active")
    with np.load(run / "eval" / "reference.npz") as d:  # built by the reproduction (any key)
        ref = load_reference(run / "eval" / "reference.npz", str(d["key"]))
    targets, _, periph = evaluate.ik_targets(ref)
    rings = evaluate.ring_targets(ref, np.random.default_rng(a.seed + 17), P.rings, P.ring_targets)
    robot = SimRobot(a.backend)
    bounds = tuple(np.asarray(b, float) for b in robot.bounds)
    rng = jax.random.PRNGKey(a.seed + 101)
    keys = [rng if k == 0 else jax.random.fold_in(rng, k) for k in range(a.seeds)]
    out, rows = pathlib.Path(a.out), []
    out.parent.mkdir(parents=True, exist_ok=True)
    meta = {**run_meta(), "run": str(run), "preset": a.preset, "rings": rings[0].round(4).tolist(),
            "all_measured_missing": sets["missing"], "tips_by_ring": _tips_by_ring(sets, rings[0])}
    print("training tips by ring:", json.dumps(meta["tips_by_ring"]))
    print(f"{'variant':<18} {'n':>6} {'train s':>7} {'centre':>7} {'periph z':>8}  ring errors [mm] (mean over seeds)")
    for name in a.variants.split(","):
        data, cfg, epochs, ynorm = _variant(name, P)
        u, y = sets[data]
        t = time.perf_counter()
        models = train.fit_seeds(cfg, P.train, bounds, u, y, keys, epochs, y_norm=sets["D0"][1] if ynorm else None)
        dt = time.perf_counter() - t
        per = [_errors(P, cfg, p, u, targets, periph, rings, robot.settler, bounds, a.samples or P.ik_samples, a.seed)
               for p, _ in models]
        units = [evaluate.active_units(np.asarray(m["kl_units"])[-1]) for _, m in models]
        row = {"variant": name, "n_train": int(len(u)), "epochs": epochs, "hidden": list(cfg.hidden), "train_s": dt,
               "seeds": a.seeds, "active_units": units, "final_loss": [float(m["loss"][-1]) for _, m in models],
               **{k: [p[k] for p in per] for k in per[0]}}
        rows.append(row)
        ring = np.nanmean(np.asarray(row["ring_error_mm"]), axis=0)
        print(f"{name:<18} {len(u):>6} {dt:>7.1f} {np.mean(row['centre_error_mm']):>7.1f} "
              f"{np.mean(row['periphery_z_error_mm']):>8.1f}  " + " ".join(f"{v:6.1f}" for v in ring), flush=True)
        out.write_text(json.dumps({"meta": meta, "rows": rows}, indent=1))


if __name__ == "__main__":
    main()
