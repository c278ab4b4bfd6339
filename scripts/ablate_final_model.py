"""Why the active model loses accuracy between the axis and 0.6 m: the final model trained on other data or in
other ways, side by side, on a finished reproduce folder (its D_0, D_T, replaced rows and reference set).

Variants (``--variants``, comma list): the data (``DT``: Algorithm 1's online set; ``all``: D_0 and every
adopted point; ``D0``: the random data), then options joined by ``+``: ``wide`` (hidden widths doubled),
``long`` (twice the epochs), ``ynormD0`` (y normalised by D_0's tips, not the training set's), ``cap``
(widths x4), ``g<gamma>`` (the KL weight of eq. 7, e.g. ``g0.9``; the preset's is 1). ``all+ynormD0`` is the
all-measured model ``tensegrax reproduce`` trains (``scratch.Y_NORM``). Each variant trains
``--seeds`` models in one vmapped run with reproduce's keys and is evaluated like the report: error of the
mean reached tip at the report's 16 targets (centre, periphery z) and by ring, z* from the encoder-mean
normal, ``--samples`` a target, settled by ``--backend``, for the paper's decoding and projected onto the
learned forward model (``--project`` steps); active units, the null-space sweep of the most active unit
at the first centre target (projected decoding: tip drift and mid-body motion) and the null-space unit (of
the 8 most active, the one that moves the mid-body most with the tip within 10 mm). Prints a table, writes JSON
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

OPTIONS = ("wide", "long", "ynormD0", "cap", "g<gamma>")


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
    """(data key, VAEConfig, TrainConfig, epochs, y normalised by D_0) of a variant name such as ``all+wide``."""
    data, *opts = name.split("+")
    gammas = [o for o in opts if o.startswith("g") and _number(o[1:]) is not None]
    bad = [o for o in opts if o not in OPTIONS and o not in gammas]
    if data not in ("D0", "DT", "all") or bad or len(gammas) > 1:
        raise SystemExit(f"unknown variant {name!r}: data D0, DT or all, then +{'/+'.join(OPTIONS)}")
    cfg, tc = P.vae, P.train
    for o, k in (("wide", 2), ("cap", 4)):
        if o in opts:
            cfg = dataclasses.replace(cfg, hidden=tuple(k * h for h in cfg.hidden))
    if gammas:
        tc = dataclasses.replace(tc, gamma=_number(gammas[0][1:]))
    return data, cfg, tc, P.initial_epochs * (2 if "long" in opts else 1), "ynormD0" in opts


def _number(s: str):
    try:
        v = float(s)
    except ValueError:
        return None
    return v if v >= 0 else None


def _errors(cfg, params, u, targets, periph, rings, settler, bounds, samples, seed, steps):
    inv = evaluate.vae_inverse_fn(cfg, params, u, n_samples=samples, project_steps=steps)
    t = np.concatenate([targets, rings[1]])
    e = evaluate.feedforward_ik(inv, t, settler, bounds, jax.random.PRNGKey(seed + 11))
    rep, rk = e["error_mm"][: len(targets)], e["error_mm"][len(targets):]
    z = np.abs(e["error_xyz_mm"][: len(targets), 2])
    return {"centre_error_mm": float(np.nanmean(rep[~periph])), "periphery_z_error_mm": float(np.nanmean(z[periph])),
            "ring_error_mm": [float(np.nanmean(rk[rings[2] == i])) for i in range(len(rings[0]))]}


def _evaluate(cfg, params, m, u, ev: dict, steps: int) -> dict:
    """Both decodings' errors, the active units, the projected sweep of the most active unit and the null-space
    unit: of the (up to 8) most active units, the one whose sweep moves the mid-body most with the tip kept
    within evaluate.NULL_DRIFT_MM (NaN where none does)."""
    kl = np.asarray(m["kl_units"])[-1]
    a = (ev["targets"], ev["periph"], ev["rings"], ev["settler"], ev["bounds"], ev["samples"], ev["seed"])
    row = {**_errors(cfg, params, u, *a, 0), "active_units": evaluate.active_units(kl), "final_loss": float(m["loss"][-1])}
    if steps:
        row["projected"] = _errors(cfg, params, u, *a, steps)
    sws, j = evaluate.null_space_search(cfg, params, ev["targets"][0], ev["settler"], ev["bounds"], kl,
                                        ev["mid_nodes"], steps)
    row["sweep"] = evaluate.sweep_brief(sws[0], kl)
    row["null_unit"] = evaluate.sweep_brief(sws[j], kl) if j is not None else {k: float("nan") for k in row["sweep"]}
    return row


def _seedwise(per: list[dict]) -> dict:
    """Per-seed rows -> one dict of lists (nested dicts alike)."""
    return {k: (_seedwise([p[k] for p in per]) if isinstance(per[0][k], dict) else [p[k] for p in per]) for k in per[0]}


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--run", default="runs/reproduce_paper", help="a finished tensegrax reproduce folder")
    ap.add_argument("--preset", default="paper")
    ap.add_argument("--variants", default="DT,all,all+wide,all+long,all+ynormD0")
    ap.add_argument("--seeds", type=int, default=2)
    ap.add_argument("--samples", type=int, default=None, help="z* draws a target (default: the preset's)")
    ap.add_argument("--backend", default="auto", choices=["auto", "mjx", "mujoco"])
    ap.add_argument("--seed", type=int, default=0, help="the reproduction's seed (keys, ring draw)")
    ap.add_argument("--project", type=int, default=None, help="projection steps (default: the preset's)")
    ap.add_argument("--epochs", type=int, default=None, help="training epochs (default: the preset's; x2 for +long)")
    ap.add_argument("--out", default="results/bench/ablate_final_model.json")
    a = ap.parse_args()
    P = presets.get_preset(a.preset)
    if a.epochs is not None:
        P = dataclasses.replace(P, initial_epochs=a.epochs)
    run = pathlib.Path(a.run)
    sets = _data(run / "active")
    with np.load(run / "eval" / "reference.npz") as d:  # built by the reproduction (any key)
        ref = load_reference(run / "eval" / "reference.npz", str(d["key"]))
    targets, _, periph = evaluate.ik_targets(ref)
    rings = evaluate.ring_targets(ref, np.random.default_rng(a.seed + 17), P.rings, P.ring_targets)
    robot = SimRobot(a.backend)
    bounds = tuple(np.asarray(b, float) for b in robot.bounds)
    steps = P.ik_projection if a.project is None else a.project
    z_ref = np.asarray(robot.settler.settle(0.5 * (bounds[0] + bounds[1])[None]).nodes[0])[:, 2]
    ev = {"targets": targets, "periph": periph, "rings": rings, "settler": robot.settler, "bounds": bounds,
          "samples": a.samples or P.ik_samples, "seed": a.seed,
          "mid_nodes": np.nonzero((z_ref > 0.35 * z_ref.max()) & (z_ref < 0.65 * z_ref.max()))[0]}
    rng = jax.random.PRNGKey(a.seed + 101)
    keys = [rng if k == 0 else jax.random.fold_in(rng, k) for k in range(a.seeds)]
    out, rows = pathlib.Path(a.out), []
    out.parent.mkdir(parents=True, exist_ok=True)
    meta = {**run_meta(), "run": str(run), "preset": a.preset, "rings": rings[0].round(4).tolist(), "project": steps,
            "all_measured_missing": sets["missing"], "tips_by_ring": _tips_by_ring(sets, rings[0])}
    print("training tips by ring:", json.dumps(meta["tips_by_ring"]))
    print(f"{'variant':<18} {'n':>6} {'train s':>7} {'units':>5} {'centre':>7} {'periph z':>8}  ring errors [mm], "
          "paper decoding | projected (mean over seeds); sweep drift / mid-body [mm], most active unit | null-space unit")
    for name in a.variants.split(","):
        data, cfg, tc, epochs, ynorm = _variant(name, P)
        u, y = sets[data]
        t = time.perf_counter()
        models = train.fit_seeds(cfg, tc, bounds, u, y, keys, epochs, y_norm=sets["D0"][1] if ynorm else None)
        dt = time.perf_counter() - t
        row = {"variant": name, "n_train": int(len(u)), "epochs": epochs, "hidden": list(cfg.hidden), "gamma": tc.gamma,
               "train_s": dt, "seeds": a.seeds, **_seedwise([_evaluate(cfg, p, m, u, ev, steps) for p, m in models])}
        rows.append(row)
        ring = lambda d: " ".join(f"{v:5.1f}" for v in np.nanmean(np.asarray(d["ring_error_mm"]), axis=0))
        best = row.get("projected", row)
        print(f"{name:<18} {len(u):>6} {dt:>7.1f} {np.mean(row['active_units']):>5.1f} {np.mean(best['centre_error_mm']):>7.1f} "
              f"{np.mean(best['periphery_z_error_mm']):>8.1f}  {ring(row)} | {ring(best)}; "
              f"{np.mean(row['sweep']['tip_drift_mm']):.0f} / {np.mean(row['sweep']['posture_change_mm']):.0f} | "
              f"{np.nanmean(row['null_unit']['tip_drift_mm']):.0f} / {np.nanmean(row['null_unit']['posture_change_mm']):.0f}",
              flush=True)
        out.write_text(json.dumps({"meta": meta, "rows": rows}, indent=1))


if __name__ == "__main__":
    main()
