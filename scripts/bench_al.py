"""Active-learning round time: the paper preset (or another) for R rounds, projected to the full run.

    python scripts/bench_al.py --preset paper --rounds 6 --backend mjx --out runs/bench_al_gpu.json

Runs the real driver (``pipeline.run_active_learning``: D0 through the robot, model 0, rounds with
checkpoints) into a scratch folder and reads its per-round log. The first round includes compiling
the round; the projection is collect + initial training + first round + (rounds_full - 1) x the mean
of the later rounds. Prints a table and writes JSON.

``--warm-start on,off`` runs the same benchmark with the simulated robot's warm starts on and off, one after
the other in one process (:mod:`tensegrax.sim.warm`; with MJX, warm starts make the rounds host rounds):
round and measurement times side by side. ``--precompile on,off`` runs it with round 1's model-independent
programs compiled while D_0 is collected and model 0 trains (the default), and with them left to round 1
(every combination with the warm-start list). ``--race on,off`` (MJX) runs it with a settle from starts
racing each start against the reference pose and with the start only (``MjxOptions.race_starts``); each
round's settle iterations (mean, and max: what a latency-bound GPU settle lasts) are in the JSON.
"""
from __future__ import annotations

import argparse
import itertools
import json
import pathlib
import shutil
import tempfile

import numpy as np

from tensegrax import active, pipeline, robot
from tensegrax.benchmeta import run_meta


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", default="paper", choices=sorted(pipeline.PRESETS))
    ap.add_argument("--rounds", type=int, default=6)
    ap.add_argument("--n-initial", type=int, default=None)
    ap.add_argument("--backend", default="auto", choices=["auto", "mjx", "mujoco"])
    ap.add_argument("--rounds-mode", default="auto", choices=["auto", "traced", "host"],
                    help="traced: the settle inside the compiled al_step (MJX only); host: compiled propose / "
                         "host measure / compiled update; auto: traced where the robot allows it")
    ap.add_argument("--full-rounds", type=int, default=176, help="rounds of the full run to project to")
    ap.add_argument("--out", default="runs/bench_al.json")
    ap.add_argument("--warm-start", default="default",
                    help="comma list of on / off / default (the robot's default: on for C MuJoCo, off for MJX)")
    ap.add_argument("--race", default="default", help="comma list of on/off/default: MjxOptions.race_starts (MJX)")
    ap.add_argument("--precompile", default="default",
                    help="comma list of on / off / default: round 1's programs compiled ahead (run_active_learning's "
                         "precompile) or in round 1; default: ahead on an accelerator only")
    a = ap.parse_args()
    over = {"max_rounds": a.rounds, **({"n_initial": a.n_initial} if a.n_initial else {})}
    preset = pipeline.get_preset(a.preset, **over)
    warms = a.warm_start.split(",")
    if not warms or any(w not in WARM for w in warms):
        raise SystemExit(f"--warm-start: comma list of {sorted(WARM)}; got {a.warm_start!r}")
    pres = a.precompile.split(",")
    if not pres or any(p not in WARM for p in pres):
        raise SystemExit(f"--precompile: comma list of {sorted(WARM)}; got {a.precompile!r}")
    races = a.race.split(",")
    if any(r not in WARM for r in races) or (races != ["default"] and a.backend == "mujoco"):
        raise SystemExit(f"--race: comma list of {sorted(WARM)}, with an MJX backend; got {a.race!r}")
    runs = [_run(a, preset, w, p, r) for w, p, r in itertools.product(warms, pres, races)]
    print(f"{'preset':<7} {'mode':<7} {'warm':<7} {'ahead':<6} {'race':<7} {'collect s':>9} {'train0 s':>8} "
          f"{'round1 s':>8} {'round s':>8} {'measure s':>9} {'its max':>7} {'added/rd':>8} {'full run (proj) s':>17}")
    for r in runs:
        s = r["summary"]
        print(f"{a.preset:<7} {s['mode']:<7} {r['warm_start']:<7} {r['precompile']:<6} {r['race']:<7} "
              f"{s['collect_s']:>9.1f} {s['initial_train_s']:>8.1f} "
              f"{r['round_s'][0]:>8.2f} {r['later_round_mean_s']:>8.3f} {r['later_measure_mean_s']:>9.3f} "
              f"{np.mean(r['settle_iterations_max'][1:] or [np.nan]):>7.1f} "
              f"{np.mean(r['added']):>8.1f} {r['projected_full_run_s']:>17.1f}")
    out = pathlib.Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    res = {**run_meta(), "preset": a.preset, "n_initial": preset.n_initial, "new_per_round": preset.al.new_per_round,
           "epochs_per_round": preset.al.epochs_per_round, "full_rounds": a.full_rounds, "runs": runs}
    out.write_text(json.dumps(res, indent=2))


WARM = {"default": None, "on": True, "off": False}  # (and --precompile's)


def _run(a, preset, warm: str, precompile: str, race: str) -> dict:
    """One benchmark run in a scratch folder: its summary, per-round times and the projection."""
    scratch = pathlib.Path(tempfile.mkdtemp(prefix="bench_al_"))
    kw = {} if WARM[race] is None else {"race_starts": WARM[race]}
    try:  # a settler of its own: it compiles afresh
        rob = robot.SimRobot(backend=a.backend, warm_start=WARM[warm], **kw)
        active.round_trainer.cache_clear()  # and so does the rounds' training (model 0's program is the process's)
        s = pipeline.run_active_learning(scratch / "run", preset, rob, robot_name=f"sim:{a.backend}", progress=True,
                                         traced={"auto": None, "traced": True, "host": False}[a.rounds_mode],
                                         precompile=WARM[precompile])
        rows = [json.loads(x) for x in (scratch / "run" / "rounds.jsonl").read_text().splitlines()]
    finally:
        shutil.rmtree(scratch, ignore_errors=True)
    rt = np.array([r["round_s"] for r in rows])
    mt = np.array([r.get("measure_s", np.nan) for r in rows])
    later = float(rt[1:].mean()) if len(rt) > 1 else float(rt[0])
    proj = s["collect_s"] + s["initial_train_s"] + float(rt[0]) + (a.full_rounds - 1) * later
    its = {k: [r.get(k, np.nan) for r in rows] for k in ("settle_iterations_mean", "settle_iterations_max")}
    return {"warm_start": "on" if rob.warm is not None else "off", "precompile": precompile, "race": race,
            "summary": s, "round_s": rt.tolist(), **its,
            "measure_s": mt.tolist(), "added": [r["added"] for r in rows], "later_round_mean_s": later,
            "later_measure_mean_s": float(mt[1:].mean()) if len(mt) > 1 else float(mt[0]),
            "projected_full_run_s": proj}

if __name__ == "__main__":
    main()
