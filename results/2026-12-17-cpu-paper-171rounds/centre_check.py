"""Centre-error check of this run (2026-12-18): retrain the active model on D_171, optionally plus the D_0 tips
within RADIUS m of a centre target that the rounds replaced, with training seed SEED; evaluate IK at all 16
targets as reproduce does. As run: from a git worktree of b669417 (this run's code and asset), against
/tmp/rp171, the 2026-12-18 rerun of this run (PROVENANCE.md):

    python centre_check.py RADIUS SEED      # RADIUS 0 adds nothing; runs: (0, 0), (0, 1), (0.05, 0)
"""
import json, sys, time
import jax, numpy as np
from tensegrax import evaluate, pipeline, robot, train

t0 = time.time()
r = json.load(open('/work/main/results/2026-12-17-cpu-paper-171rounds/results.json'))
T = np.array(r['targets']); per = np.array(r['periphery'])
d0 = np.load('/tmp/rp171/active/initial.npz'); dt = np.load('/tmp/rp171/active/final.npz')
ok0 = d0['settled'] & np.all(np.isfinite(d0['y']), axis=1)
u0, y0 = d0['u'][ok0], d0['y'][ok0]
uT, yT = dt['u'], dt['y']
near = (np.linalg.norm(y0[None] - T[~per][:, None], axis=-1) <= float(sys.argv[1])).any(0)
# D_0 rows not in D_T (replaced): match on u
inT = {row.tobytes() for row in uT}
gone = np.array([row.tobytes() not in inT for row in u0.astype(uT.dtype)])
add = near & gone
u = np.concatenate([uT, u0[add]]); y = np.concatenate([yT, y0[add]])
print('added back', int(add.sum()), 'of', int(near.sum()), 'near; dataset', len(u), flush=True)
preset = pipeline.get_preset('paper'); seed = int(sys.argv[2]) if len(sys.argv) > 2 else 0
rob = robot.SimRobot(backend='mujoco')
bounds = tuple(np.asarray(b, float) for b in rob.bounds)
params, m = train.fit_from_scratch(preset.vae, preset.train, bounds, u, y, jax.random.PRNGKey(seed + 101),
                                   preset.initial_epochs)
print('trained', round(time.time() - t0), 's', flush=True)
inv = evaluate.vae_inverse_fn(preset.vae, params, u, n_samples=preset.ik_samples)
ik = evaluate.feedforward_ik(inv, T, rob.settler, bounds, jax.random.PRNGKey(seed + 11))
e = ik['error_mm']
res = {'added_back': int(add.sum()), 'n_train': len(u), 'radius_m': float(sys.argv[1]),
       'centre_error_mm': float(np.nanmean(e[~per])), 'periphery_error_mm': float(np.nanmean(e[per])),
       'periphery_z_error_mm': float(np.nanmean(np.abs(ik['error_xyz_mm'][per, 2]))),
       'error_mm': e.tolist(), 'seconds': round(time.time() - t0, 1)}
print(json.dumps(res)); json.dump(res, open(f'/tmp/centre_exp_r{sys.argv[1]}_s{seed}.json', 'w'), indent=1)
