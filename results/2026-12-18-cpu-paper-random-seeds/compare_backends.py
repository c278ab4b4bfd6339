"""MJX vs C MuJoCo on D_0 (2026-12-18): re-settle 512 random rows of the MJX-made D_0 with the C settle and
compare the tips. As run: python compare_backends.py, with the D_0 at /tmp/initial_mjx.npz."""
import json, time, numpy as np
from tensegrax import robot
d = np.load('/tmp/initial_mjx.npz')
idx = np.random.default_rng(1).choice(len(d['u']), 512, replace=False)
rob = robot.SimRobot(backend='mujoco')
t = time.time(); m = rob.measure(d['u'][idx]); t = time.time() - t
ok = np.asarray(m.settled) & d['settled'][idx]
dy = np.linalg.norm(np.asarray(m.y)[ok] - d['y'][idx][ok], axis=1) * 1e3
res = {'n': 512, 'both_settled': int(ok.sum()), 'c_settled': int(np.sum(m.settled)), 'mjx_settled': int(d['settled'][idx].sum()),
       'tip_diff_mm_median': float(np.median(dy)), 'tip_diff_mm_p99': float(np.percentile(dy, 99)), 'tip_diff_mm_max': float(dy.max()), 'seconds': round(t, 1)}
print(json.dumps(res)); json.dump(res, open('/tmp/cmp_backends.json', 'w'))
