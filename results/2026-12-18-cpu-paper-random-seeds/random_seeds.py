"""The random model's training-seed spread on the paper preset (2026-12-18): train it on D_0 with training
seeds 0..N-1 exactly as `tensegrax reproduce --model-seeds N` does (seed 0: PRNGKey(101); seed k: that key
folded with k), and run feedforward IK at the 16 targets of the 171-round CPU report with the same z* draws
(PRNGKey(11)) and the C MuJoCo settle. One JSON line per seed is appended to OUT as each one ends.

    python random_seeds.py INITIAL.npz N OUT.jsonl
"""
import json
import pathlib
import sys
import time

import jax
import numpy as np

from tensegrax import evaluate, pipeline, robot, train

here = pathlib.Path(__file__).resolve().parent
r = json.loads((here.parent / "2026-12-17-cpu-paper-171rounds" / "results.json").read_text())
targets, periph = np.array(r["targets"]), np.array(r["periphery"])
d0 = np.load(sys.argv[1])
ok = d0["settled"] & np.all(np.isfinite(d0["y"]), axis=1)
u, y = d0["u"][ok], d0["y"][ok]
preset = pipeline.get_preset("paper")
rob = robot.SimRobot(backend="mujoco")
bounds = tuple(np.asarray(b, float) for b in rob.bounds)
out = pathlib.Path(sys.argv[3])
done = {json.loads(x)["model_seed"] for x in out.read_text().splitlines()} if out.exists() else set()
for k in range(int(sys.argv[2])):
    if k in done:  # a rerun carries on after the last seed that ended
        continue
    t0 = time.time()
    key = jax.random.PRNGKey(101)
    params, m = train.fit_from_scratch(preset.vae, preset.train, bounds, u, y,
                                       key if k == 0 else jax.random.fold_in(key, k), preset.initial_epochs)
    t_train = time.time() - t0
    inv = evaluate.vae_inverse_fn(preset.vae, params, u, n_samples=preset.ik_samples)
    ik = evaluate.feedforward_ik(inv, targets, rob.settler, bounds, jax.random.PRNGKey(11))
    row = {"model_seed": k, "n_train": int(len(u)), **pipeline._ik_errors(ik, periph),
           "active_units": evaluate.active_units(np.asarray(m["kl_units"])[-1]),
           "error_mm": ik["error_mm"].round(2).tolist(), "train_s": round(t_train, 1),
           "seconds": round(time.time() - t0, 1)}
    print(json.dumps(row), flush=True)
    with out.open("a") as f:
        f.write(json.dumps(row) + "\n")
